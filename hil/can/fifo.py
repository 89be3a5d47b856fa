"""Receiving Zenoh samples without Python on Zenoh's threads: a FIFO read by the thread that needs them.

zenoh-python's channel handlers (``FifoChannel``, ``RingChannel``) hold samples on the Rust side; ``recv()``
waits with the GIL released but has no timeout. A ``Callback`` handler instead runs Python on Zenoh's receive
thread for every sample, which then contends for the GIL with the thread that works: measured on loopback
(``python benchmarks/zenoh_transport.py``), a FIFO read by the working thread takes about a quarter less CPU
and latency per round trip than a callback feeding a ``queue.Queue``.

``SampleFifo.recv(timeout)`` gives the timeout: it blocks in Zenoh, and one daemon thread per FIFO wakes it
at its deadline (to ``TICK_S``) by putting a wake-up sample to this session only; timeouts shorter than
two ticks poll instead. No per-call signalling between threads: the receiving loop costs one FFI call when
a sample is waiting. ``wake()`` (e.g. at shutdown, or from a signal handler's thread) ends a blocked wait.
"""

from __future__ import annotations

import threading
import time

import zenoh

TICK_S = 0.01
_NEVER = object()                     # a recv blocked without a deadline (ended by a sample or wake())


class SampleFifo:
    """A subscriber on ``key`` whose samples wait in Zenoh until ``recv`` / ``try_recv`` take them.

    :param session: the Zenoh session
    :param key: the key expression subscribed to
    :param wake_key: a concrete key inside ``key`` for the wake-up samples (default ``key`` itself)
    :param wake_payload: their payload; a sample on ``wake_key`` with it is never returned
    :param capacity: samples held; when full, ``ring=False`` makes Zenoh's link wait (nothing is lost: the
        lockstep semantics), ``ring=True`` drops the oldest (a realtime reader wants the newest)
    :param origin: a ``zenoh.Locality`` for the samples taken (the wake-ups are local: not ``REMOTE``)
    """

    def __init__(self, session, key: str, *, wake_key: str | None = None, wake_payload: bytes = b"",
                 capacity: int = 4096, ring: bool = False, origin=None):
        self._zenoh = zenoh
        self.session = session
        self.key = key
        self.wake_key = wake_key if wake_key is not None else key
        self.wake_payload = bytes(wake_payload)
        self._wake_len = len(self.wake_payload)
        self._same_key = self.wake_key == key
        handler = zenoh.handlers.RingChannel(capacity) if ring else zenoh.handlers.FifoChannel(capacity)
        self._sub = session.declare_subscriber(key, handler,
                                               allowed_origin=origin if origin is not None else zenoh.Locality.ANY)
        self._deadline = None
        self.closed = False
        self._waker_thread = threading.Thread(target=self._waker, name=f"zenoh-fifo-waker {key}", daemon=True)
        self._waker_thread.start()

    def _is_wake(self, sample) -> bool:
        p = sample.payload
        if len(p) != self._wake_len:                          # the cheap test first: most samples are not
            return False
        return p.to_bytes() == self.wake_payload and (self._same_key or str(sample.key_expr) == self.wake_key)

    def try_recv(self):
        """The next sample waiting, or None (never blocks)."""
        while True:
            s = self._sub.try_recv()
            if s is None or not self._is_wake(s):
                return s

    def recv(self, timeout: float | None = None):
        """The next sample; None when ``timeout`` (seconds; None: no limit) passes or after ``close()``."""
        deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
        sub = self._sub
        while not self.closed:
            s = sub.try_recv()
            if s is None:
                if deadline is not None:
                    left = deadline - time.monotonic()
                    if left <= 0.0:
                        return None
                    if left < 2 * TICK_S:
                        time.sleep(min(left, 2e-4))
                        continue
                self._deadline = deadline if deadline is not None else _NEVER
                try:
                    s = sub.recv()
                except Exception:                            # the subscriber went away (closed)
                    if self.closed:
                        return None
                    raise
                finally:
                    self._deadline = None
            if not self._is_wake(s):
                return s
        return None

    def wake(self) -> None:
        """End a ``recv`` blocked now (a wake-up sample to this session only)."""
        try:
            self.session.put(self.wake_key, self.wake_payload,
                             allowed_destination=self._zenoh.Locality.SESSION_LOCAL)
        except Exception:                                     # pragma: no cover - the session is closing
            pass

    def _waker(self) -> None:
        while not self.closed:
            d = self._deadline
            armed = d is not None and d is not _NEVER
            if armed and time.monotonic() >= d:
                self._deadline = None
                self.wake()
            time.sleep(TICK_S if armed else 4 * TICK_S)

    def close(self) -> None:
        """Wake a blocked reader and undeclare the subscriber (before the session closes)."""
        if self.closed:
            return
        self.closed = True
        self.wake()
        if threading.current_thread() is not self._waker_thread:   # no put of the waker's while the session closes
            self._waker_thread.join(1.0)
        try:
            self._sub.undeclare()
        except Exception:                                     # pragma: no cover
            pass

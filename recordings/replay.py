"""Playing a recording back, paced by the clock, with play controls; the transport it plays to is the
caller's (``hil.replay``: Zenoh and the virtual CAN bus, ``hil replay RUN.mcap``).

* ``Player``: the scheduling. Messages come from a *source* (``source(start_ns, end_ns)`` -> iterator of
  ``recordings.Message`` in log-time order, ties in recorded order: ``FileSource`` for a file,
  ``list_source`` for a list) and go to ``publish(batch)``; a batch is the messages of one log time (or the
  single message of a ``step``). The target wall time of a message is ``anchor_wall + (log_time -
  anchor_log) / rate``, computed from the anchor for every message (sleeps never accumulate, so a late message
  does not delay the ones after it). The anchor is set at the start (``anchor_log`` = the first message, or
  ``start_ns``) and moved only by resume, seek and a rate change (re-anchoring: the playback position maps to
  now). ``pause() resume() toggle() step() seek(t_s) seek_by(dt_s) set_rate(r) quit()`` may be called from
  any thread (the playing thread carries them out; ``settle()`` waits for that); ``status()`` reads the
  state. Clock and sleep are injectable (the tests run on a fake clock).
* ``CanFrames``: '/can/raw' payloads -> ``can.Message``; ``select_topics``: what to replay.

'/can/decoded' is what a recorder derives from the frames: it is not republished when '/can/raw' is (a
recorder on the replay would otherwise record it twice). Every frame goes to the one bus channel, whatever
its recorded ``bus`` index.
"""

from __future__ import annotations

import bisect
import collections
import math
import queue
import re
import struct
import sys
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterable, Iterator

import can

from recordings import channels as C

from .reader import Message, Reader

CAN_RAW = "/can/raw"
CAN_DECODED = "/can/decoded"
_U32 = struct.Struct("<I")


@dataclass(frozen=True)
class Status:
    """Where the playback is: ``position_s`` after the origin (the recording's first message)."""
    position_s: float
    rate: float
    paused: bool
    published: int
    loops: int
    finished: bool


def list_source(messages: Iterable[Message]) -> Callable[[int | None, int | None], Iterator[Message]]:
    """A source over messages in memory: log-time order, ties in the given order; start inclusive, end exclusive."""
    ordered = sorted(messages, key=lambda m: m.log_time_ns)
    times = [m.log_time_ns for m in ordered]

    def source(start_ns: int | None, end_ns: int | None) -> Iterator[Message]:
        i = 0 if start_ns is None else bisect.bisect_left(times, start_ns)
        j = len(times) if end_ns is None else bisect.bisect_left(times, end_ns)
        return iter(ordered[i:j])

    return source


class _Prefetch:
    """An iterator read ahead by a thread, so that decompressing a chunk never holds up a due message."""

    _END = object()

    def __init__(self, it: Iterator[Message], depth: int, block: int):
        self._q: queue.Queue = queue.Queue(depth)
        self._stop = threading.Event()
        self._buf: collections.deque = collections.deque()
        self._done = False
        self._thread = threading.Thread(target=self._fill, args=(it, block), name="replay-read", daemon=True)
        self._thread.start()

    def _put(self, item) -> bool:
        while not self._stop.is_set():
            try:
                self._q.put(item, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def _fill(self, it: Iterator[Message], block: int) -> None:
        buf: list = []
        try:
            for m in it:
                buf.append(m)
                if len(buf) >= block:
                    if not self._put(buf):
                        return
                    buf = []
            if buf and not self._put(buf):
                return
            self._put(self._END)
        except BaseException as exc:
            self._put(exc)
        finally:
            close = getattr(it, "close", None)
            if close is not None:
                close()

    def __iter__(self):
        return self

    def __next__(self) -> Message:
        while not self._buf:
            if self._done:
                raise StopIteration
            item = self._q.get()
            if item is self._END:
                self._done = True
            elif isinstance(item, BaseException):
                self._done = True
                raise item
            else:
                self._buf.extend(item)
        return self._buf.popleft()

    def close(self) -> None:
        self._stop.set()
        while self._thread.is_alive():
            try:
                self._q.get(timeout=0.05)
            except queue.Empty:
                pass
        self._thread.join()
        self._done = True
        self._buf.clear()


class FileSource:
    """A source over a recording's selected topics (raw payloads), read ahead by a thread.

    One iterator at a time (a new call closes the previous one: they share the file). While the reading thread
    runs, the interpreter's switch interval is lowered to 0.2 ms so that the publishing thread gets the GIL
    back within that time; ``close()`` restores it."""

    def __init__(self, reader: Reader, topics: Iterable[str], depth: int = 64, block: int = 256):
        self.reader = reader
        self.topics = list(topics)
        self.depth, self.block = depth, block
        self._current: _Prefetch | None = None
        self._switch: float | None = None

    def __call__(self, start_ns: int | None, end_ns: int | None) -> Iterator[Message]:
        self._close_current()
        if self._switch is None:
            self._switch = sys.getswitchinterval()
            sys.setswitchinterval(min(self._switch, 2e-4))
        self._current = _Prefetch(self.reader.messages(self.topics, start_ns, end_ns, raw=True), self.depth,
                                  self.block)
        return self._current

    def _close_current(self) -> None:
        if self._current is not None:
            self._current.close()
            self._current = None

    def close(self) -> None:
        self._close_current()
        if self._switch is not None:
            sys.setswitchinterval(self._switch)
            self._switch = None


class Player:
    """Plays a source into ``publish`` paced against a fixed anchor (see the module docstring).

    :param origin_ns: the log time ``seek`` and ``status`` count from (default: where playback starts)
    :param start_ns, end_ns: the window (log time, start inclusive, end exclusive); playback is paced from
        ``start_ns`` if given, else from the first message
    :param clock: seconds, monotonic (default ``time.monotonic``)
    :param sleep: ``sleep(seconds)``; default: a wait that commands cut short
    """

    MAX_WAIT_S = 0.1

    def __init__(self, source, publish: Callable[[list], None], *, origin_ns: int | None = None,
                 start_ns: int | None = None, end_ns: int | None = None, rate: float = 1.0, loop: bool = False,
                 paused: bool = False, clock: Callable[[], float] = time.monotonic,
                 sleep: Callable[[float], object] | None = None):
        _check_rate(rate)
        if start_ns is not None and end_ns is not None and start_ns > end_ns:
            raise ValueError(f"start {start_ns} ns is after end {end_ns} ns")
        self._source, self._publish = source, publish
        self.origin_ns, self.start_ns, self.end_ns, self.loop = origin_ns, start_ns, end_ns, bool(loop)
        self._clock = clock
        self._wake = threading.Event()
        self._sleep = sleep if sleep is not None else self._wake.wait
        self._cmds: collections.deque = collections.deque()
        self._cv = threading.Condition()
        self._issued = self._handled = 0
        self._rate = float(rate)
        self._paused = bool(paused)
        self._it: Iterator[Message] | None = None
        self._ahead: Message | None = None
        self._tick: collections.deque = collections.deque()
        self._next_ns: int | None = None
        self._anchor = (0.0, 0)
        self._pos = 0
        self._t0: int | None = None
        self._pass_published = 0
        self._quit = False
        self._finished = False
        self.published = 0
        self.loops = 0

    # ------------------------------------------------------------------ commands (any thread)
    def _command(self, *cmd) -> None:
        with self._cv:
            self._issued += 1
            self._cmds.append(cmd)
        self._wake.set()

    def settle(self, timeout: float = 1.0) -> bool:
        """Wait until the commands given so far are carried out (or playback ended); False on timeout."""
        with self._cv:
            target = self._issued
            return self._cv.wait_for(lambda: self._handled >= target or self._finished, timeout)

    def pause(self) -> None:
        self._command("pause")

    def resume(self) -> None:
        self._command("resume")

    def toggle(self) -> None:
        self._command("toggle")

    def step(self) -> None:
        """Publish the next message (while paused; ignored while playing). Paused at the end, the player
        waits (for a seek, a resume that ends it, or quit)."""
        self._command("step")

    def seek(self, t_s: float) -> None:
        """Jump to ``t_s`` after the origin (clamped to the window)."""
        self._command("seek", float(t_s))

    def seek_by(self, dt_s: float) -> None:
        self._command("seek_by", float(dt_s))

    def set_rate(self, rate: float) -> None:
        _check_rate(rate)
        self._command("rate", float(rate))

    def quit(self) -> None:
        self._command("quit")

    def status(self) -> Status:
        origin = self.origin_ns if self.origin_ns is not None else (self._t0 or 0)
        return Status((self._position(self._clock()) - origin) / 1e9, self._rate, self._paused, self.published,
                      self.loops, self._finished)

    # ------------------------------------------------------------------ the playing thread
    def _position(self, now: float) -> int:
        if self._paused or self._finished or self._t0 is None:
            return self._pos
        wall, log = self._anchor
        p = log + int(round((now - wall) * self._rate * 1e9))
        nxt = self._next_ns
        if nxt is not None:
            return min(p, nxt)
        return min(p, self.end_ns) if self.end_ns is not None else p

    def _reanchor(self, log_ns: int) -> None:
        self._anchor = (self._clock(), log_ns)

    def _open(self, start_ns: int | None) -> None:
        self._close_it()
        self._it = iter(self._source(start_ns, self.end_ns))
        self._tick.clear()
        self._ahead = next(self._it, None)
        self._fill_tick()

    def _close_it(self) -> None:
        close = getattr(self._it, "close", None)
        if close is not None:
            close()
        self._it = None

    def _fill_tick(self) -> None:
        if not self._tick and self._ahead is not None:
            lt = self._ahead.log_time_ns
            while self._ahead is not None and self._ahead.log_time_ns == lt:
                self._tick.append(self._ahead)
                self._ahead = next(self._it, None)
        self._next_ns = self._tick[0].log_time_ns if self._tick else None

    def _exhausted(self) -> bool:
        return not self._tick and self._ahead is None

    def _emit(self, batch: list) -> None:
        self._publish(batch)
        self.published += len(batch)
        self._pass_published += len(batch)

    def _restart(self) -> None:
        self.loops += 1
        self._pass_published = 0
        self._open(self._t0)
        self._pos = self._t0
        self._reanchor(self._t0)

    def _clamp(self, t_ns: int) -> int:
        t_ns = max(t_ns, self._t0)
        return min(t_ns, self.end_ns) if self.end_ns is not None else t_ns

    def _handle(self, cmd: tuple) -> None:
        name = cmd[0]
        if name == "toggle":
            name = "resume" if self._paused else "pause"
        if name == "quit":
            self._quit = True
        elif name == "pause" and not self._paused:
            self._pos = self._position(self._clock())
            self._paused = True
        elif name == "resume" and self._paused:
            self._paused = False
            self._reanchor(self._pos)
        elif name == "step" and self._paused:
            if self._exhausted() and self.loop and self._pass_published:
                self._restart()
            self._fill_tick()
            if self._tick:
                m = self._tick.popleft()
                self._emit([m])
                self._pos = m.log_time_ns
                self._fill_tick()
        elif name in ("seek", "seek_by"):
            origin = self.origin_ns if self.origin_ns is not None else self._t0
            base = origin if name == "seek" else self._position(self._clock())
            target = self._clamp(base + int(round(cmd[1] * 1e9)))
            self._open(target)
            self._pos = target
            self._reanchor(target)
        elif name == "rate":
            pos = self._position(self._clock())
            self._rate = cmd[1]
            if self._paused:
                self._pos = pos
            else:
                self._reanchor(pos)

    def run(self) -> Status:
        """Play until the end of the window (with ``loop``: until ``quit``); returns the final status."""
        try:
            self._open(self.start_ns)
            if self._exhausted():
                return self._finish()
            self._t0 = self.start_ns if self.start_ns is not None else self._next_ns
            if self.origin_ns is None:
                self.origin_ns = self._t0
            self._pos = self._t0
            self._reanchor(self._t0)
            while True:
                self._wake.clear()
                while self._cmds:
                    self._handle(self._cmds.popleft())
                    with self._cv:
                        self._handled += 1
                        self._cv.notify_all()
                if self._quit:
                    break
                if self._paused:
                    self._sleep(self.MAX_WAIT_S)
                    continue
                if self._exhausted():
                    if self.loop and self._pass_published:
                        self._restart()
                        continue
                    break
                wall, log = self._anchor
                target = wall + (self._next_ns - log) / (1e9 * self._rate)
                now = self._clock()
                if now < target:
                    self._sleep(min(target - now, self.MAX_WAIT_S))
                    continue
                batch = list(self._tick)
                self._tick.clear()
                self._emit(batch)
                self._fill_tick()
        finally:
            self._close_it()
            if not self._finished:
                self._finish()
        return self.status()

    def _finish(self) -> Status:
        if self._t0 is not None:
            self._pos = self._position(self._clock())
        with self._cv:
            self._finished = True
            self._cv.notify_all()
        return self.status()


def _check_rate(rate: float) -> None:
    if not (isinstance(rate, (int, float)) and math.isfinite(rate) and rate > 0):
        raise ValueError(f"rate must be a positive number, got {rate!r}")


# ---------------------------------------------------------------------- publishing
class CanFrames:
    """'/can/raw' payloads (the bench's CanFrame layout, ``recordings.channels``) -> ``can.Message``."""

    def __init__(self, layout=None):
        layout = layout if layout is not None else C.STANDARD[CAN_RAW].layout
        want = {"can_id": ("u4", 1), "dlc": ("u1", 1), "flags": ("u1", 1), "data": ("u1", C.CAN_MAX_DATA)}
        fields = {f.name: f for f in layout.fields}
        for name, (code, count) in want.items():
            f = fields.get(name)
            if f is None or f.code != code or f.count != count:
                raise ValueError(f"'/can/raw' is not the bench's CanFrame layout (field {name!r})")
        self._id, self._dlc = 4 + fields["can_id"].offset, 4 + fields["dlc"].offset
        self._flags, self._data = 4 + fields["flags"].offset, 4 + fields["data"].offset
        self._size = layout.message_size
        self._C = C

    def message(self, data: bytes):
        if len(data) < self._size:
            raise ValueError(f"a '/can/raw' message of {len(data)} bytes (the layout has {self._size})")
        C = self._C
        aid = _U32.unpack_from(data, self._id)[0]
        n, fl = data[self._dlc], data[self._flags]
        remote = bool(fl & C.CAN_FLAG_REMOTE)
        return can.Message(arbitration_id=aid, is_extended_id=bool(fl & C.CAN_FLAG_EXTENDED),
                           is_remote_frame=remote, is_error_frame=bool(fl & C.CAN_FLAG_ERROR),
                           is_fd=bool(fl & C.CAN_FLAG_FD), bitrate_switch=bool(fl & C.CAN_FLAG_BRS),
                           error_state_indicator=bool(fl & C.CAN_FLAG_ESI), dlc=n,
                           data=b"" if remote else bytes(data[self._data:self._data + n]), check=False)


def select_topics(reader: Reader, topics: str | None = None, exclude: str | None = None) -> list[str]:
    """The recording's topics (with messages) to replay: ``topics`` and ``exclude`` are regexes matched against
    whole topic names; '/can/decoded' is dropped when '/can/raw' is in, '/log' when '/events' is in (both
    derived: the recorder writes them again from what it receives; re.error for a bad regex)."""
    inc = re.compile(topics) if topics is not None else None
    exc = re.compile(exclude) if exclude is not None else None
    sel = [t for t, c in reader.channels.items() if c.message_count
           and (inc is None or inc.fullmatch(t)) and not (exc is not None and exc.fullmatch(t))]
    if CAN_RAW in sel and CAN_DECODED in sel:
        sel.remove(CAN_DECODED)
    if C.EVENTS in sel and C.LOG in sel:
        sel.remove(C.LOG)
    return sel

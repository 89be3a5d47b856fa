"""The CAN link: the driver interfaces on the bench bus (a python-can bus, normally ``ZenohBus``).

``BoardIO(CanLink(bus))``: exactly as ``drivers.memory.MemoryLink``, but the raw frame comes from the bus and
commands go to it:

* ``receive()`` gives the latest complete sensor frame received (the three measurement frames of one I/O
  period, assembled and decoded into a ``plant_rt.sensors.RawFrame`` by ``machine.can.codec``); it first takes the
  frames waiting on the bus, so "latest" means latest at the call. ``with io.link.snapshot():`` holds one
  frame for a whole control step (realtime mode: frames keep coming while a step reads its sensors);
* ``send`` sends the command frames of the parts given at once (``batch=True``: they are queued and sent with
  ``flush()`` / ``sync()`` in one transport message).

Decoding and estimation are the interfaces' (drivers/base.py): the same raw frames give the same readings as
in memory. Frames that are not in the catalogue or malformed are counted in ``errors`` and ignored; frames
for the board (commands of another controller, a log replayed into the bus) are counted in ``ignored``.

Lockstep (``lockstep=True``): ``sync(period)`` after the commands of a period, then ``wait_frame(after_seq)``
for the board's frame of that period (or its ``SyncAck`` when the frame was lost: the last frame then stays);
frames are read up to that ``SyncAck`` and no further, and getters never read the bus, so what the controllers
see in a period does not depend on what else has arrived by then. Bus faults: ``tx_filter``
(``hil.can.netem.CanFaultFilter``) acts on every frame sent but ``Sync``. Liveness: ``heartbeat()`` every
10 ms; ``frame_age()`` and ``board_heartbeat`` say whether the board is there; ``wait_frame`` raises
``BoardTimeout`` (a ``TimeoutError``) with a clear message.
"""

from __future__ import annotations

import time
from collections import Counter

from drivers import base
from drivers.base import DHPMS, SPEED, SPOOL, VALVES
from machine.can.codec import (
    FrameError,
    Heartbeat,
    SensorAssembler,
    batch_reader,
    default_codec,
    fd_sender,
    read_until,
    send_frames,
)

RUNNING, STOPPING, FAULT = 1, 2, 3


class BoardTimeout(TimeoutError):
    """No sensor frame from the board in time."""


def _newer(seq: int, than: int) -> bool:
    """``seq`` comes after ``than`` (32-bit sequence numbers that wrap)."""
    d = (int(seq) - int(than)) & 0xFFFFFFFF
    return 0 < d < 0x80000000


class CanLink(base.BoardLink):
    """The link over ``bus`` (an open python-can bus, ``can.Bus(interface="zenoh", ...)``): the latest decoded
    sensor frame, the command frames sent. ``own_bus``: ``close()`` also shuts the bus down."""

    def __init__(self, bus, codec=None, *, first_frame_timeout: float = 5.0, batch: bool = False,
                 lockstep: bool = False, own_bus: bool = False):
        self.bus = bus
        self.own_bus = own_bus
        self.codec = codec if codec is not None else default_codec()
        self._send_frames = send_frames
        self._send_fd = fd_sender(bus, self.codec)        # ZenohBus: (id, data) pairs, no can.Message
        self._ids = self.codec.ids
        self._read_until = read_until
        self.errors: Counter = Counter()
        self.ignored: Counter = Counter()
        self.sensors = SensorAssembler(self.codec, self.errors)
        self._FrameError, self._Heartbeat, self._parts = FrameError, Heartbeat, frozenset(SensorAssembler.PARTS)
        self._part_of = self.codec.meas.part_of
        self.first_frame_timeout = float(first_frame_timeout)
        self.batch = bool(batch)
        self.raw = None
        self.raw_time: float | None = None          # time.monotonic() when the latest frame completed
        self.frames_received = 0
        self._board_heartbeat = None
        self.board_heartbeat_time: float | None = None
        self._pending = getattr(bus, "pending", None)
        self._batch = batch_reader(bus)                        # ZenohBus: a transport sample's frames per call
        # lockstep: the controllers see the board's frames period by period, each period's up to its SyncAck and
        # never a later one that has already arrived (what arrived when is wall-clock timing: with frames delayed
        # by a bus fault, reading "what is there" made runs differ)
        self.lockstep = bool(lockstep) and self._batch is not None
        self._out: list = []
        self._held = 0
        self._pinned = None                         # the frame a snapshot holds (None: the latest)
        self.recent: dict[int, object] = {}         # the last complete frames by seq (lockstep picks by period)
        self.dh_update = 0
        self.acked_seq: int | None = None           # lockstep: the board's last SyncAck
        self.tx_filter = None                       # hil.can.netem.CanFaultFilter on what the controllers send
        self.filter_clock = time.time
        self._hb = 0

    # ------------------------------------------------------------------ receiving
    def _dispatch(self, msg) -> None:
        self.frames_received += 1
        part = self._part_of.get(msg.arbitration_id)
        try:
            if part is not None and not (msg.is_extended_id or msg.is_remote_frame or msg.is_error_frame):
                name, raw = None, self.sensors.feed_frame(part, msg.data)     # a measurement frame: bytes to RawFrame
            else:
                name, vals = self.codec.decode(msg)
                raw = self.sensors.feed(name, vals) if name in self._parts else None
        except self._FrameError as exc:
            self.errors[exc.kind] += 1
            return
        if name is None or name in self._parts:
            if raw is not None:
                self.raw = raw
                self.raw_time = time.monotonic()
                recent = self.recent
                recent[raw.seq] = raw
                if len(recent) > 16:
                    del recent[next(iter(recent))]
        elif name == "SyncAck":
            self.acked_seq = vals[0]
        elif name == "BoardHeartbeat":
            self._board_heartbeat = self._Heartbeat(*vals)
            self.board_heartbeat_time = time.monotonic()
        else:
            self.ignored[name] += 1

    def drain(self) -> None:
        """Take every frame waiting on the bus (lockstep: nothing; ``wait_frame`` reads up to the SyncAck)."""
        if self.lockstep:
            return
        batch = self._batch
        if batch is not None:
            while msgs := batch(0.0):
                for m in msgs:
                    self._dispatch(m)
            return
        if self._pending is not None and self._pending() == 0:
            return
        recv = self.bus.recv
        while True:
            m = recv(0.0)
            if m is None:
                return
            self._dispatch(m)

    def receive(self):
        if self._pinned is not None:
            return self._pinned
        if not self._held:
            self.drain()
        if self.raw is None:
            self.wait_frame(None, self.first_frame_timeout)
        return self.raw

    def wait_frame(self, after_seq: int | None = None, timeout: float = 1.0):
        """The first complete sensor frame with ``seq`` after ``after_seq`` (None: any, if there is none yet;
        else one newer than the latest). Raises BoardTimeout."""
        self.flush()
        if after_seq is None and self.raw is not None:
            after_seq = self.raw.seq
        end = time.monotonic() + timeout

        def done():
            if after_seq is not None and self.acked_seq is not None and _newer(self.acked_seq, after_seq):
                return True                          # the board completed the period (its frame may be lost)
            return self.raw is not None and (after_seq is None or _newer(self.raw.seq, after_seq))

        lockstep = self.lockstep
        at_boundary = False                          # lockstep: stopped right after the board's SyncAck
        ack = self.codec.SYNC_ACK_ID

        def take(m):
            self._dispatch(m)
            return True if lockstep and m.arbitration_id == ack and done() else None

        if not lockstep:
            self.drain()
        while not (done() and (at_boundary or not lockstep)):
            left = end - time.monotonic()
            if left <= 0.0:
                what = "sensor frame" if after_seq is None else f"sensor frame after period {after_seq}"
                seen = ("none received yet" if self.raw is None else
                        f"the last (period {self.raw.seq}) came {time.monotonic() - self.raw_time:.3f} s ago")
                raise BoardTimeout(f"no {what} from the I/O board within {timeout:g} s on "
                                   f"{getattr(self.bus, 'channel_info', self.bus)}; {seen}")
            if self._batch is not None:                  # lockstep: the board's next period is not seen before it
                at_boundary = self._read_until(self.bus, left, take, self._batch) is not None
                continue
            m = self.bus.recv(left)
            if m is not None:
                self._dispatch(m)
        return self.raw

    def snapshot(self, seq: int | None = None) -> "_Snapshot":
        """``with link.snapshot():`` takes the frames waiting now and gives only that sensor frame inside the
        block. ``seq``: the frame of that I/O period instead of the latest (lockstep, where the board may
        already have sent the next one), or the newest before it when it was lost. (A class, not a generator:
        every period enters one.)"""
        return _Snapshot(self, seq)

    def _pin(self, seq: int | None):
        """Enter a snapshot: the frame it holds (None: none yet)."""
        if not self._held:
            self.drain()
        pinned = None
        if seq is not None and not self._held:
            pinned = self.recent.get(seq)
            if pinned is None:
                older = [s for s in self.recent if _newer(seq, s)]
                pinned = self.recent[max(older, key=lambda s: (s - seq) & 0xFFFFFFFF)] if older else self.raw
            self._pinned = pinned
        self._held += 1
        return pinned

    def frame_age(self) -> float:
        """Seconds since the latest sensor frame completed (inf before the first)."""
        t = self.raw_time
        return float("inf") if t is None else time.monotonic() - t

    @property
    def board_heartbeat(self):
        """The latest ``BoardHeartbeat`` (counter, state 0 running / 1 safe state, watchdog trips, rx errors)."""
        self.drain()
        return self._board_heartbeat

    # ------------------------------------------------------------------ sending
    def send(self, commands, parts: int) -> None:
        """The command frames of ``parts``: ValveCommand, PropCommand, the DhpmsWindows frames (with a new
        update counter), SpeedSetpoint (if a setpoint is set)."""
        codec, ids = self.codec, self._ids
        out = self._out if self.batch else []
        if parts & VALVES:
            out.append((ids["ValveCommand"], codec.valves_data(commands.valves_on)))
        if parts & SPOOL:
            out.append((ids["PropCommand"], codec.prop_data(commands.spool)))
        if parts & DHPMS:
            self.dh_update = (self.dh_update + 1) & 0xFF
            d0, d1 = codec.dhpms_data(commands.dhpms_mode, commands.dhpms_on, commands.dhpms_off, self.dh_update)
            out += ((ids["DhpmsWindows0"], d0), (ids["DhpmsWindows1"], d1))
        if parts & SPEED and commands.speed_ref is not None:
            out.append((ids["SpeedSetpoint"], codec.speed_data(commands.speed_ref)))
        if not self.batch:
            self._send(out)

    def _put(self, frame: tuple[int, bytes]) -> None:
        if self.batch:
            self._out.append(frame)
        else:
            self._send([frame])

    def _send(self, frames) -> None:
        """Send (id, data) pairs of catalogue frames: as they are on a bus that takes them (``fd_sender``),
        else as ``can.Message``s (and through ``tx_filter``, which acts on messages)."""
        if self.tx_filter is None and self._send_fd is not None:
            if frames:
                self._send_fd(frames)
            return
        msgs = [self.codec.data_message(i, d) for i, d in frames]
        if self.tx_filter is not None:
            sync = [m for m in msgs if m.arbitration_id == self.codec.SYNC_ID]
            msgs = self.tx_filter.process([m for m in msgs if m.arbitration_id != self.codec.SYNC_ID],
                                          self.filter_clock()) + sync
        if msgs:
            self._send_frames(self.bus, msgs)

    def pump(self) -> None:
        """Send the frames a bus fault has held back whose time has come (call once per period)."""
        if self.tx_filter is not None:
            due = self.tx_filter.release(self.filter_clock())
            if due:
                self._send_frames(self.bus, due)

    @property
    def queued(self) -> bool:
        """Frames wait for ``flush`` (``batch=True``)."""
        return bool(self._out)

    def flush(self) -> None:
        """Send the frames queued with ``batch=True``."""
        if self._out:
            out, self._out = self._out, []
            self._send(out)

    def sync(self, period: int) -> None:
        """Lockstep: the commands of ``period`` are all sent; the board may advance through it."""
        self._put((self.codec.SYNC_ID, self.codec.sync_data(period)))
        self.flush()

    def heartbeat(self, state: int = RUNNING, first: bool = False) -> None:
        """Send the controller heartbeat (every 10 ms: the board's watchdog trips after 50 ms without).
        ``first``: ahead of the frames queued (``batch=True``), as the board applies commands only after it."""
        self._hb = (self._hb + 1) & 0xFFFFFFFF
        frame = (self.codec.HEARTBEAT_ID, self.codec.controller_heartbeat_data(self._hb, state))
        if first and self.batch:
            self._out.insert(0, frame)
        else:
            self._put(frame)

    def close(self) -> None:
        try:
            self.flush()
        finally:
            if self.own_bus:
                self.bus.shutdown()


class _Snapshot:
    """The context of ``CanLink.snapshot``."""

    __slots__ = ("link", "seq", "pinned")

    def __init__(self, link: CanLink, seq: int | None):
        self.link, self.seq, self.pinned = link, seq, None

    def __enter__(self):
        self.pinned = self.link._pin(self.seq)
        return self.pinned if self.pinned is not None else self.link.raw

    def __exit__(self, *exc) -> bool:
        link = self.link
        link._held -= 1
        if self.pinned is not None:
            link._pinned = None
        return False


__all__ = ["CanLink", "BoardTimeout", "RUNNING", "STOPPING", "FAULT"]



"""The CAN backend: every driver interface on the bench bus (a python-can bus, normally ``ZenohBus``).

Exactly as ``drivers.memory.InMemoryIO``, but the raw frame comes from the bus and commands go to it:

* reads take the latest complete sensor frame received (the three measurement frames of one I/O period,
  assembled and decoded into a ``plant_rt.sensors.RawFrame`` by ``machine.can.codec``); every getter first takes
  the frames waiting on the bus, so "latest" means latest at the call. ``with io.snapshot():`` holds one frame
  for a whole control step (realtime mode: frames keep coming while a step reads its sensors);
* writes send the interface's command frame at once (``batch=True``: they are queued and sent with
  ``flush()`` / ``sync()`` in one transport message).

Decoding and estimation are the interfaces' (drivers/base.py): the same raw frames give the same readings as
in memory. Frames that are not in the catalogue or malformed are counted in ``errors`` and ignored; frames
for the board (commands of another controller, a log replayed into the bus) are counted in ``ignored``.

Lockstep (``lockstep=True``): ``sync(period)`` after the commands of a period, then ``wait_frame(after_seq)``
for the board's frame of that period (or its ``SyncAck`` when the frame was lost: the last frame then stays);
frames are read up to that ``SyncAck`` and no further, and getters never read the bus, so what the controllers
see in a period does not depend on what else has arrived by then. Bus faults:
``link.tx_filter`` (``hil.can.netem.CanFaultFilter``) acts on every frame sent but ``Sync``. Liveness: ``heartbeat()`` every 10 ms; ``frame_age()`` and ``board_heartbeat`` say
whether the board is there; ``wait_frame`` raises ``BoardTimeout`` (a ``TimeoutError``) with a clear message.
"""

from __future__ import annotations

import contextlib
import time
from collections import Counter

import numpy as np

from drivers import base

RUNNING, STOPPING, FAULT = 1, 2, 3


class BoardTimeout(TimeoutError):
    """No sensor frame from the board in time."""


def _newer(seq: int, than: int) -> bool:
    """``seq`` comes after ``than`` (32-bit sequence numbers that wrap)."""
    d = (int(seq) - int(than)) & 0xFFFFFFFF
    return 0 < d < 0x80000000


class CanLink:
    """The bus, the latest decoded sensor frame, and the command sender shared by one CanIO's interfaces."""

    def __init__(self, bus, codec=None, *, first_frame_timeout: float = 5.0, batch: bool = False,
                 lockstep: bool = False):
        from machine.can.codec import (FrameError, Heartbeat, SensorAssembler, batch_reader, default_codec, read_until,
                                   send_frames)

        self.bus = bus
        self.codec = codec if codec is not None else default_codec()
        self._send_frames = send_frames
        self._read_until = read_until
        self.errors: Counter = Counter()
        self.ignored: Counter = Counter()
        self.sensors = SensorAssembler(self.codec, self.errors)
        self._FrameError, self._Heartbeat, self._parts = FrameError, Heartbeat, frozenset(SensorAssembler.PARTS)
        self.first_frame_timeout = float(first_frame_timeout)
        self.batch = bool(batch)
        self.raw = None
        self.raw_time: float | None = None          # time.monotonic() when the latest frame completed
        self.frames_received = 0
        self.board_heartbeat = None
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

    # ------------------------------------------------------------------ receiving
    def _dispatch(self, msg) -> None:
        self.frames_received += 1
        try:
            name, vals = self.codec.decode(msg)
        except self._FrameError as exc:
            self.errors[exc.kind] += 1
            return
        if name in self._parts:
            raw = self.sensors.feed(name, vals)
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
            self.board_heartbeat = self._Heartbeat(*vals)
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

    def frame(self):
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
                at_boundary = self._read_until(self.bus, left, take) is not None
                continue
            m = self.bus.recv(left)
            if m is not None:
                self._dispatch(m)
        return self.raw

    # ------------------------------------------------------------------ sending
    def send(self, msgs) -> None:
        if self.batch:
            self._out.extend(msgs)
        else:
            self._send(msgs)

    def _send(self, msgs) -> None:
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

    def flush(self) -> None:
        if self._out:
            out, self._out = self._out, []
            self._send(out)


class _Reader:
    def __init__(self, link: CanLink, datasheet):
        super().__init__(datasheet)
        self._link = link


class CanPressureTransducers(_Reader, base.PressureTransducers):
    def _read_codes(self):
        f = self._link.frame()
        return f.t_us, f.pressure_code


class CanEncoders(_Reader, base.Encoders):
    def _read_counters(self):
        f = self._link.frame()
        return f.t_us, f.encoder_count, f.encoder_edge_us


class CanTorqueSpeedSensor(_Reader, base.TorqueSpeedSensor):
    def _read_raw(self):
        f = self._link.frame()
        return (f.t_us, int(f.torque_code), int(f.shaft_count), int(f.shaft_edge_us), int(f.shaft_index_count),
                int(f.shaft_index_us))


class CanFlowMeters(_Reader, base.FlowMeters):
    def _read_counters(self):
        f = self._link.frame()
        return f.t_us, f.flow_count, f.flow_edge_us


class CanThermometers(_Reader, base.Thermometers):
    def _read_codes(self):
        f = self._link.frame()
        return f.t_us, f.temperature_code


class CanValveDrivers(_Reader, base.ValveDrivers):
    def _write_on(self, on):
        self._link.send([self._link.codec.encode_valves(on)])

    def _read_currents(self):
        f = self._link.frame()
        return f.t_us, f.coil_code


class CanPropAmplifiers(base.PropAmplifiers):
    def __init__(self, link: CanLink):
        super().__init__()
        self._link = link

    def _write(self, command):
        self._link.send([self._link.codec.encode_prop(command)])


class CanDHPMSPortDrive(base.DHPMSPortDrive):
    def __init__(self, link: CanLink):
        super().__init__()
        self._link = link
        self._mode[2::3] = self.OPEN            # what the board holds after power-up: pistons open to tank

    def _write(self, mode, on, off):
        link = self._link
        link.dh_update = (link.dh_update + 1) & 0xFF
        link.send(link.codec.encode_dhpms(mode, on, off, link.dh_update))


class CanPrimeMover(base.PrimeMover):
    def __init__(self, link: CanLink):
        super().__init__()
        self._link = link

    def _write_speed(self, rad_s):
        self._link.send([self._link.codec.encode_speed(rad_s)])


class CanIO(base.BoardIO):
    """All interfaces on the bench bus. ``bus``: an open python-can bus (``can.Bus(interface="zenoh", ...)``);
    ``datasheet``: the sensors table to decode with (default: machine/data/sensors.toml, the calibration sheet the
    board's sensors are built from). ``own_bus``: ``close()`` also shuts the bus down."""

    def __init__(self, bus, datasheet=None, *, codec=None, first_frame_timeout: float = 5.0, batch: bool = False,
                 own_bus: bool = False, lockstep: bool = False):
        if datasheet is None:
            from machine import params

            datasheet = params.load()["sensors"]
        cal = base._calibration(datasheet)
        self.bus = bus
        self.own_bus = own_bus
        self.link = link = CanLink(bus, codec, first_frame_timeout=first_frame_timeout, batch=batch,
                                   lockstep=lockstep)
        self.pressures = CanPressureTransducers(link, cal)
        self.encoders = CanEncoders(link, cal)
        self.torque_speed = CanTorqueSpeedSensor(link, cal)
        self.flow = CanFlowMeters(link, cal)
        self.thermometers = CanThermometers(link, cal)
        self.valves = CanValveDrivers(link, cal)
        self.prop = CanPropAmplifiers(link)
        self.dhpms = CanDHPMSPortDrive(link)
        self.prime_mover = CanPrimeMover(link)
        self._hb = 0

    # ------------------------------------------------------------------ reading
    def poll(self) -> None:
        with self.snapshot():
            super().poll()

    @contextlib.contextmanager
    def snapshot(self, seq: int | None = None):
        """Take the frames waiting now and read only that sensor frame inside the block. ``seq``: read the
        frame of that I/O period instead of the latest (lockstep, where the board may already have sent the
        next one), or the newest before it when it was lost."""
        link = self.link
        if not link._held:
            link.drain()
        pinned = None
        if seq is not None and not link._held:
            pinned = link.recent.get(seq)
            if pinned is None:
                older = [s for s in link.recent if _newer(seq, s)]
                pinned = link.recent[max(older, key=lambda s: (s - seq) & 0xFFFFFFFF)] if older else link.raw
            link._pinned = pinned
        link._held += 1
        try:
            yield pinned if pinned is not None else link.raw
        finally:
            link._held -= 1
            if pinned is not None:
                link._pinned = None

    @property
    def raw(self):
        """The latest complete sensor frame received (None before the first)."""
        return self.link.raw

    def wait_frame(self, after_seq: int | None = None, timeout: float = 1.0):
        """Block until the board's frame after period ``after_seq`` (default: a newer one) is here."""
        return self.link.wait_frame(after_seq, timeout)

    def frame_age(self) -> float:
        """Seconds since the latest sensor frame completed (inf before the first)."""
        t = self.link.raw_time
        return float("inf") if t is None else time.monotonic() - t

    @property
    def board_heartbeat(self):
        """The latest ``BoardHeartbeat`` (counter, state 0 running / 1 safe state, watchdog trips, rx errors)."""
        self.link.drain()
        return self.link.board_heartbeat

    @property
    def errors(self) -> Counter:
        """Frames received and ignored, by kind (unknown_id, bad_length, bad_value, not_data, incomplete)."""
        return self.link.errors

    # ------------------------------------------------------------------ sending
    def sync(self, period: int) -> None:
        """Lockstep: the commands of ``period`` are all sent; the board may advance through it."""
        self.link.send([self.link.codec.encode_sync(period)])
        self.link.flush()

    def heartbeat(self, state: int = RUNNING) -> None:
        """Send the controller heartbeat (every 10 ms: the board's watchdog trips after 50 ms without)."""
        self._hb = (self._hb + 1) & 0xFFFFFFFF
        self.link.send([self.link.codec.encode_controller_heartbeat(self._hb, state)])

    def flush(self) -> None:
        """Send the commands queued with ``batch=True``."""
        self.link.flush()

    def resend_commands(self) -> None:
        """Send every interface's last command again (a board that restarted has lost them)."""
        link = self.link
        msgs = [link.codec.encode_valves(self.valves.command), link.codec.encode_prop(self.prop.command)]
        mode, on, off = self.dhpms.windows
        link.dh_update = (link.dh_update + 1) & 0xFF
        msgs += link.codec.encode_dhpms(mode, on, off, link.dh_update)
        if not np.isnan(self.prime_mover.setpoint):
            msgs.append(link.codec.encode_speed(self.prime_mover.setpoint))
        link.send(msgs)

    def close(self) -> None:
        try:
            self.link.flush()
        finally:
            if self.own_bus:
                self.bus.shutdown()


__all__ = ["CanIO", "CanLink", "BoardTimeout", "RUNNING", "STOPPING", "FAULT"]

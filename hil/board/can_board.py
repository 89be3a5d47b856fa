"""The mock I/O board on the bench bus: a ``MockIOBoard`` whose commands come from CAN frames and whose sensor
frame of each I/O period goes out as CAN frames (catalogue: machine/can/catalogue.dbc, docs/bus.md).

No process management and no timing here (the plant process's supervisor owns the loop):

* ``poll()``: take every frame waiting, apply the command frames (once, as one ``board.apply``); returns the
  lockstep sync periods seen;
* ``wait_sync(timeout)``: lockstep; take frames in order up to the next ``Sync``, apply the commands before
  it, return its period (the commands sent after it stay on the bus for the next period);
* ``publish()`` / ``step()``: send the board's latest raw frame (three measurement frames, plus the board
  heartbeat every ``heartbeat_every`` periods, in one transport message); ``step`` advances the board first.

Bus faults: ``tx_filter`` (a ``hil.can.netem.CanFaultFilter``) acts on every frame the board sends, on
``clock``. Lockstep: ``lockstep_ack`` sends ``SyncAck`` after each period's frames, never filtered (it is
the bench's own protocol, as ``Sync``), so a controller waiting for a lost frame goes on.

Realtime latency: set ``command_stamps`` to a list and the sender timestamps of the command frames taken
are appended to it. ``rx_tap``: a callable given every frame the board takes, in the order taken (the plant
records a foreign controller's frames so, at the period they act in).

Watchdog primitives: ``heartbeat_age()`` (since the last ``ControllerHeartbeat``, on ``clock``: pass the
plant's simulated time in lockstep, ``time.monotonic`` in realtime), ``watchdog(limit_s)`` trips the board
into its safe state once the heartbeat has been missing for longer than ``limit_s`` (armed by the first
heartbeat); in the safe state, commands are counted in ``ignored['safe_state']`` and not applied until
``resume()``. Malformed and unknown frames are counted in ``errors`` and ignored.
"""

from __future__ import annotations

import time
from collections import Counter

import numpy as np

from machine.can.codec import (
    CommandAssembler,
    FrameError,
    batch_reader,
    default_codec,
    fd_sender,
    read_until,
    send_frames,
)
from machine.frames import ActuatorCommands
from plant_rt.board import MockIOBoard

RUNNING, SAFE_STATE = 0, 1


class CanBoard:
    """A MockIOBoard on a python-can bus (normally ``can.Bus(interface="zenoh", ...)``)."""

    def __init__(self, board: MockIOBoard, bus, *, codec=None, heartbeat_every: int = 10, clock=time.monotonic):
        self.board = board
        self.bus = bus
        self.codec = codec if codec is not None else default_codec()
        self.heartbeat_every = int(heartbeat_every)
        self.clock = clock
        self.errors: Counter = Counter()
        self.ignored: Counter = Counter()
        self.commands = CommandAssembler(self.codec, self.errors)
        self.state = RUNNING
        self.watchdog_trips = 0
        self.frames_received = 0
        self.commands_applied = 0
        self.controller_heartbeat: tuple[int, int] | None = None   # (counter, state)
        self.controller_heartbeat_time: float | None = None
        self.last_sync: int | None = None
        self._hb = 0
        self._fields: set[str] = set()
        self._pending = getattr(bus, "pending", None)
        self._batch = batch_reader(bus)                   # ZenohBus: a transport sample's frames per call
        self._send_fd = fd_sender(bus, self.codec)        # ZenohBus: (id, data) pairs, no can.Message
        self.command_stamps: list | None = None           # a list: the sender stamps of command frames taken
        self.lockstep_ack = False                         # send SyncAck after each period's frames (lockstep)
        self.tx_filter = None                             # hil.can.netem.CanFaultFilter on what the board sends
        self.rx_tap = None                                # callable(can.Message): every frame taken

    # ------------------------------------------------------------------ receiving
    def _take(self, msg) -> int | None:
        """One received frame; returns the period of a Sync frame, else None."""
        self.frames_received += 1
        if self.rx_tap is not None:
            self.rx_tap(msg)
        try:
            name, vals = self.codec.decode(msg)
            if name == "Sync":
                self.last_sync = vals[0]
                return vals[0]
            if name == "ControllerHeartbeat":
                self.controller_heartbeat = (vals[0], vals[1])
                self.controller_heartbeat_time = self.clock()
                return None
            if name in ("ValveCommand", "PropCommand", "SpeedSetpoint", "DhpmsWindows0", "DhpmsWindows1"):
                if self.state == SAFE_STATE:
                    self.ignored["safe_state"] += 1
                    return None
                self._fields.update(self.commands.feed(name, vals))
                if self.command_stamps is not None:
                    self.command_stamps.append(msg.timestamp)
                return None
            self.ignored[name] += 1                       # the board's own kinds of frame, from someone else
        except FrameError as exc:
            self.errors[exc.kind] += 1
        return None

    def _apply(self) -> None:
        if not self._fields:
            return
        old = self.board.commands
        cmd = ActuatorCommands(valves_on=old.valves_on.copy(), spool=np.array(old.spool, dtype=float),
                               dhpms_mode=np.array(old.dhpms_mode, dtype=float),
                               dhpms_on=np.array(old.dhpms_on, dtype=float),
                               dhpms_off=np.array(old.dhpms_off, dtype=float), speed_ref=old.speed_ref)
        self.commands.apply_to(cmd, self._fields)
        self._fields.clear()
        self.board.apply(cmd)
        self.commands_applied += 1

    def poll(self) -> list[int]:
        """Take every frame waiting, apply the commands; the Sync periods seen, in order."""
        syncs = []
        batch = self._batch
        if batch is not None:
            while msgs := batch(0.0):
                for m in msgs:
                    p = self._take(m)
                    if p is not None:
                        syncs.append(p)
        elif self._pending is None or self._pending() > 0:
            recv = self.bus.recv
            while True:
                m = recv(0.0)
                if m is None:
                    break
                p = self._take(m)
                if p is not None:
                    syncs.append(p)
        self._apply()
        return syncs

    def wait_sync(self, timeout: float | None = None) -> int:
        """Lockstep: frames in order up to the next Sync; applies the commands before it; returns its period.
        Raises TimeoutError when no Sync comes within ``timeout`` seconds (None: wait for ever)."""
        end = None if timeout is None else time.monotonic() + timeout
        batch = self._batch
        try:
            while True:
                left = None if end is None else end - time.monotonic()
                if left is not None and left <= 0.0:
                    raise TimeoutError(f"no lockstep sync from the controllers within {timeout:g} s on "
                                       f"{getattr(self.bus, 'channel_info', self.bus)} (last: period "
                                       f"{self.last_sync})")
                if batch is not None:                      # the next period's commands stay on the bus
                    p = read_until(self.bus, left if left is None else max(left, 0.0), self._take, batch)
                    if p is not None:
                        return p
                    continue
                m = self.bus.recv(left if left is None else max(left, 0.0))
                if m is None:
                    continue
                p = self._take(m)
                if p is not None:
                    return p
        finally:
            self._apply()

    # ------------------------------------------------------------------ sending
    def publish(self, raw=None) -> None:
        """Send the sensor frame of the latest I/O period (and the heartbeat when it is due)."""
        raw = self.board.raw if raw is None else raw
        if raw is None:
            raise RuntimeError("the board has no sensor board: build it as MockIOBoard(plant, SensorBoard(P, seed))")
        if self._send_fd is not None and self.tx_filter is None:     # the same frames, as (id, data) pairs
            codec = self.codec
            frames = list(zip(codec.meas.ids, codec.encode_raw_data(raw)))
            if self.heartbeat_every > 0 and raw.seq % self.heartbeat_every == 0:
                hb = self._heartbeat_frame()
                frames.append((hb.arbitration_id, hb.data))
            if self.lockstep_ack:
                frames.append(codec.frame("SyncAck", [int(raw.seq) & 0xFFFFFFFF]))
            self._send_fd(frames)
            return
        msgs = self.codec.encode_raw(raw)
        if self.heartbeat_every > 0 and raw.seq % self.heartbeat_every == 0:
            msgs.append(self._heartbeat_frame())
        if self.tx_filter is not None:
            msgs = self.tx_filter.process(msgs, self.clock())
        if self.lockstep_ack:
            msgs.append(self.codec.encode_sync_ack(raw.seq))
        self._send(msgs)

    def step(self):
        """Advance the board one I/O period and publish its frame; returns the RawFrame."""
        raw = self.board.step()
        self.publish(raw)
        return raw

    def send_heartbeat(self) -> None:
        self._send([self._heartbeat_frame()])

    def _heartbeat_frame(self):
        self._hb = (self._hb + 1) & 0xFFFFFFFF
        return self.codec.encode_board_heartbeat(self._hb, self.state, self.watchdog_trips,
                                                 sum(self.errors.values()))

    def _send(self, msgs) -> None:
        send_frames(self.bus, msgs)

    # ------------------------------------------------------------------ watchdog
    def heartbeat_age(self, now: float | None = None) -> float:
        """Time since the last controller heartbeat on ``clock`` (inf before the first)."""
        if self.controller_heartbeat_time is None:
            return float("inf")
        return (self.clock() if now is None else now) - self.controller_heartbeat_time

    def watchdog(self, limit_s: float = 0.05, now: float | None = None) -> bool:
        """Trip into the safe state if the heartbeat (once seen) is missing for longer than ``limit_s``;
        True if it tripped now."""
        if self.state == SAFE_STATE or self.controller_heartbeat_time is None:
            return False
        if self.heartbeat_age(now) > limit_s:
            self.safe_state()
            return True
        return False

    def safe_state(self) -> None:
        """All valves closed, spools centred, DHPMS open to tank; commands are ignored until ``resume()``."""
        self._fields.clear()
        self.board.safe_state()
        if self.state != SAFE_STATE:
            self.watchdog_trips += 1
        self.state = SAFE_STATE
        self.send_heartbeat()

    def resume(self) -> None:
        """Accept commands again (after a safe state)."""
        self.state = RUNNING
        self.controller_heartbeat_time = None              # re-armed by the next heartbeat

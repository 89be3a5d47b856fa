"""A controller that knows the bench only by its bus: python-can, cantools, numpy and the DBC file.

It imports nothing of the bench (docs/controller-protocol.md is all it relies on) and stands for a controller
written in any language or running on another computer. It holds the boom against its load: every DVS valve
closed (the trapped oil locks both cylinders; the board's closed valves do not leak), the heartbeat kept,
the encoders and pressure transducers decoded to millimetres and megapascals to watch the hold.

    hil run circle --external controller --out runs/foreign --set run.duration_s=5 --set trajectory.hold_s=6
    python examples/foreign_controller.py runs/foreign/run.json         # in another terminal, or elsewhere

It reads the run's endpoint, bus, time mode and length from ``DIR/run.json`` (``--connect`` gives another
endpoint, e.g. the bench machine's address) and the DBC from ``--dbc`` or from the checkout it sits in
(``machine/can/catalogue.dbc``). It joins as the protocol says: ControllerHeartbeat frames until the board's
power-up frame arrives (the first valid heartbeat makes it the run's controller), then lockstep (per I/O
period: the period's measurements, commands, ``Sync(k)``; the board's ``SyncAck(k+1)``; at the end
``Sync(n)``) or realtime (its own 1 ms timer on the latest measurements; a STOPPING heartbeat ends the run).
At the end it prints one JSON line: periods, the largest drift of each cylinder from its start, the last
pressures, what the board's heartbeat said, frames dropped for a bad CRC.
"""

from __future__ import annotations

import argparse
import binascii
import json
import pathlib
import sys
import time

import can
import cantools
import numpy as np

STARTING, RUNNING, STOPPING = 0, 1, 2               # ControllerHeartbeat State
MOTION_EVERY = 20                                   # periods between valve commands (the thesis's 20 ms step)
# The sensor data sheet (machine/data/sensors.toml), as the protocol document restates it
ADC_BITS, ADC_V = 16, (-10.0, 10.0)                 # pressure ADC: two's complement, +-10 V
PRESSURE_PA_PER_V = 25.0e6 / 10.0                   # 0..250 bar gauge on 0..10 V
ENCODER_M_PER_COUNT = 0.2 / (2500 * 4)              # 200 mm of wire per turn, 2500 pulses, 4 edges: 20 um
PRESSURES = ("P_line_A", "P_line_B", "P_lift_A", "P_lift_B", "P_tilt_A", "P_tilt_B", "P_tank")


def pressure_pa(code) -> np.ndarray:
    """ADC code -> gauge pressure [Pa]."""
    volts = (np.asarray(code, dtype=float) + 2 ** (ADC_BITS - 1)) * (ADC_V[1] - ADC_V[0]) / 2 ** ADC_BITS + ADC_V[0]
    return volts * PRESSURE_PA_PER_V


def count_delta(count: int, start: int) -> int:
    """Counts moved since ``start`` (32-bit registers that wrap)."""
    d = (int(count) - int(start)) & 0xFFFFFFFF
    return d - (1 << 32) if d >= 1 << 31 else d


class Frames:
    """The DBC's frames with the end-to-end CRC (CRC-16/CCITT-FALSE over the id, 2 bytes little-endian, and
    every byte before the ``Crc`` signal)."""

    def __init__(self, dbc: pathlib.Path):
        self.db = cantools.database.load_file(str(dbc))
        self.by_id = {m.frame_id: m for m in self.db.messages}
        self.bad_crc = 0

    def _crc(self, m, data: bytes) -> int:
        end = m.get_signal_by_name("Crc").start // 8
        return binascii.crc_hqx(bytes(data[:end]), binascii.crc_hqx(m.frame_id.to_bytes(2, "little"), 0xFFFF))

    def encode(self, name: str, **signals) -> can.Message:
        m = self.db.get_message_by_name(name)
        data = bytearray(m.encode({**signals, "Crc": 0}, scaling=True, strict=True))
        data += bytes(m.length - len(data))
        at = m.get_signal_by_name("Crc").start // 8
        data[at:at + 2] = self._crc(m, data).to_bytes(2, "little")
        return can.Message(arbitration_id=m.frame_id, data=bytes(data), is_fd=True, bitrate_switch=True,
                           is_extended_id=False)

    def decode(self, msg: can.Message):
        """(name, signals) of a catalogue frame with a good CRC, else None (a bad CRC is counted)."""
        m = self.by_id.get(msg.arbitration_id)
        if m is None or msg.is_extended_id or len(msg.data) != m.length:
            return None
        data = bytes(msg.data)
        at = m.get_signal_by_name("Crc").start // 8
        if int.from_bytes(data[at:at + 2], "little") != self._crc(m, data):
            self.bad_crc += 1
            return None
        return m.name, m.decode(data, decode_choices=False, scaling=True)


class HoldController:
    """Every DVS valve closed; watches the cylinders (encoders) and the pressures."""

    def __init__(self, frames: Frames, bus):
        self.frames, self.bus = frames, bus
        self.meas: dict[int, dict] = {}            # MeasPressCount by Seq (lockstep reads period k's)
        self.latest: dict | None = None
        self.acked = -1                            # the board's last SyncAck
        self.board: dict | None = None             # its last BoardHeartbeat
        self.start: tuple[int, int] | None = None  # encoder counts at the first frame
        self.drift_mm = np.zeros(2)
        self.p_MPa = np.zeros(len(PRESSURES))
        self.hb = 0
        self.closed = {s.name: 0 for s in frames.db.get_message_by_name("ValveCommand").signals if s.name != "Crc"}

    # --------------------------------------------------------------- the bus
    def take(self, timeout: float) -> bool:
        """One frame from the bus into the state; False on timeout."""
        msg = self.bus.recv(timeout)
        if msg is None:
            return False
        got = self.frames.decode(msg)
        if got is None:
            return True
        name, sig = got
        if name == "MeasPressCount":
            self.meas[int(sig["Seq"])] = self.latest = sig
            if len(self.meas) > 64:
                del self.meas[min(self.meas)]
        elif name == "SyncAck":
            self.acked = int(sig["Period"])
        elif name == "BoardHeartbeat":
            self.board = sig
        return True

    def heartbeat(self, state: int) -> None:
        self.hb = (self.hb + 1) & 0xFFFFFFFF
        self.bus.send(self.frames.encode("ControllerHeartbeat", Counter=self.hb, State=state))

    def join(self, timeout: float) -> None:
        """Heartbeats (STARTING) every 10 ms until the board's power-up frame (Seq 0) is here."""
        end = time.monotonic() + timeout
        while 0 not in self.meas:
            if time.monotonic() > end:
                raise TimeoutError(f"no power-up frame from the board within {timeout:g} s")
            self.heartbeat(STARTING)
            until = time.monotonic() + 0.01
            while (left := until - time.monotonic()) > 0 and 0 not in self.meas:
                self.take(left)

    # --------------------------------------------------------------- the control law
    def period(self, k: int, meas: dict) -> None:
        """Period k on its measurements: watch, and every motion step command all valves closed."""
        counts = (int(meas["EncCount_lift"]), int(meas["EncCount_tilt"]))
        if self.start is None:
            self.start = counts
        moved = np.array([count_delta(c, s) for c, s in zip(counts, self.start)]) * ENCODER_M_PER_COUNT * 1e3
        self.drift_mm = np.maximum(self.drift_mm, np.abs(moved))
        self.p_MPa = pressure_pa([meas[n] for n in PRESSURES]) / 1e6
        if k % MOTION_EVERY == 0:
            self.bus.send(self.frames.encode("ValveCommand", **self.closed))

    # --------------------------------------------------------------- the two time modes
    def lockstep(self, n: int, hb_every: int, first_s: float, wait_s: float) -> None:
        for k in range(n):
            end = time.monotonic() + (first_s if k <= 1 else wait_s)
            while k > 0 and self.acked < k:                    # the board completed period k (SyncAck k)
                if not self.take(max(end - time.monotonic(), 0.0)) and time.monotonic() > end:
                    raise TimeoutError(f"no SyncAck({k}) from the board")
            meas = self.meas.get(k) or self.latest             # a frame lost on the bus: the last one
            self.period(k, meas)
            if k % hb_every == 0:
                self.heartbeat(RUNNING)
            self.bus.send(self.frames.encode("Sync", Period=k))
        self.heartbeat(STOPPING)
        self.bus.send(self.frames.encode("Sync", Period=n))

    def realtime(self, n: int, dt: float, hb_every: int, limit_s: float) -> None:
        """Its own timer for n periods and on until the board's frame n is here (the board's clock started
        after ours), then the STOPPING heartbeat that ends the run."""
        t0 = time.monotonic()
        k = 0
        while k < n or int(self.latest["Seq"]) < n:
            while (left := t0 + k * dt - time.monotonic()) > 0:
                self.take(left)
            while self.take(0.0):
                pass
            if k >= n + limit_s / dt:
                raise TimeoutError(f"the board's frames stopped at period {int(self.latest['Seq'])} of {n}")
            self.period(k, self.latest)
            if k % hb_every == 0:
                self.heartbeat(RUNNING)
            k += 1
        self.heartbeat(STOPPING)

    def report(self, n: int) -> dict:
        return {"periods": n, "drift_mm": {"lift": float(self.drift_mm[0]), "tilt": float(self.drift_mm[1])},
                "pressure_MPa": dict(zip(PRESSURES, np.round(self.p_MPa, 3).tolist())),
                "board": {"state": int(self.board["State"]), "watchdog_trips": int(self.board["WatchdogTrips"])}
                if self.board else None, "bad_crc": self.frames.bad_crc}


def default_dbc() -> pathlib.Path:
    return pathlib.Path(__file__).resolve().parent.parent / "machine" / "can" / "catalogue.dbc"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("run_json", type=pathlib.Path, help="the run's DIR/run.json (endpoint, bus, time mode, length)")
    ap.add_argument("--dbc", type=pathlib.Path, default=None, help="the bench's DBC (default: the checkout's)")
    ap.add_argument("--connect", help="the Zenoh endpoint to connect to (default: run.json's)")
    a = ap.parse_args(argv)
    run = json.loads(a.run_json.read_text())
    dbc = a.dbc or default_dbc()
    if not dbc.exists():
        print(f"foreign_controller: no DBC at {dbc}; give --dbc PATH", file=sys.stderr)
        return 2
    frames = Frames(dbc)
    dt = float(run["io_period_s"])
    n = round(float(run["duration_s"]) / dt)
    hb_every = max(1, round(float(run["heartbeat_s"]) / dt))
    links = {"mode": "peer", "gossip": True} if run.get("links", "direct") == "direct" else {"mode": "client"}
    with can.Bus(interface="zenoh", channel=run["channel"], connect=a.connect or run["endpoint"], **links) as bus:
        ctl = HoldController(frames, bus)
        ctl.join(float(run["startup_timeout_s"]))
        if run["time"] == "lockstep":
            ctl.lockstep(n, hb_every, float(run["startup_timeout_s"]), float(run["stall_limit_s"]))
        else:
            ctl.realtime(n, dt, hb_every, float(run["frame_timeout_s"]))
        print(json.dumps(ctl.report(n)), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

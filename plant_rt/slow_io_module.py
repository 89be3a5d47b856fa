"""The mock I/O board's slow-I/O module: PT100 oil temperatures, the prime mover drive (enable, speed setpoint,
status), the board's identity (REFERENCE section 4: the oil temperature is "slow"; thesis 4.4), as a register
image without transport (the register map: ``machine.modbus``; the Modbus TCP server on it:
``hil.board.modbus_server``).

``SlowIOModule(board)``: a register image per table and the drive's logic. ``read`` / ``write`` come from any
thread (a write is checked and stored, ``SlowIORefused`` if the board refuses it); ``update(now_s)``, called by
the plant loop, applies what was written to the board and refreshes the input image. Everything under one lock.

The drive (dhpms.shaft: a speed-controlled electric drive following its reference at max_accel_rad_s2): its
speed reference is the plant input ``shaft_speed_ref``, the one CAN SpeedSetpoint writes (``board.apply`` with
``commands.speed_ref``). Enabled, it commands speed_setpoint when that or the enable is written (a later CAN
setpoint then wins: status bit external_setpoint); disabled or faulted, it holds the reference at 0 at every
update, whoever wrote it, and the shaft coasts down at the rate limit. At power-up it is enabled at the speed the
plant starts with. The communication watchdog (heartbeat_timeout_ms > 0) faults an enabled drive whose
heartbeat register has not changed for that long (plant time, seen at updates).

The PT100 module reports degrees: it linearises the board's RTD converter codes with the IEC 60751
calibration of ``machine.calibration`` (one implementation of the formula), from the board's datasheet.
"""

from __future__ import annotations

import copy
import threading

from machine import layout as L
from machine.calibration import Calibration
from machine.catalogue import TEMPERATURE_NAMES
from machine.modbus import (
    BIT_KINDS,
    ILLEGAL_ADDRESS,
    ILLEGAL_VALUE,
    KINDS,
    STATUS_BITS,
    WRITABLE,
    RegisterMap,
    SlowIORefused,
)

_INPUTS = {"board_id", "firmware_version", "serial_number", "io_period_us", "uptime_ms", "update_interval_ms",
           "drive_state", "shaft_speed", "speed_reference", "shaft_torque", "watchdog_trips"}
_HOLDING = ("drive_enable", "speed_setpoint", "heartbeat_timeout_ms", "heartbeat")
_COILS = ("fault_reset",)


def _check(regmap: RegisterMap) -> None:
    """The map names exactly what the module serves (a register added to the TOML alone would read 0)."""
    inputs = {r.name for r in regmap.table("input") if r.channel is None}
    problems = []
    if inputs != _INPUTS:
        problems.append(f"input registers {sorted(inputs ^ _INPUTS)}")
    if tuple(r.name for r in regmap.table("holding")) != _HOLDING:
        problems.append(f"holding registers must be {_HOLDING}")
    if tuple(r.name for r in regmap.table("coil")) != _COILS:
        problems.append(f"coils must be {_COILS}")
    if tuple(r.name for r in regmap.table("discrete")) != STATUS_BITS or regmap["drive_state"].bits != STATUS_BITS:
        problems.append(f"discrete inputs and drive_state bits must be {STATUS_BITS}")
    if problems:
        raise ValueError("machine/data/modbus.toml does not match plant_rt/slow_io_module.py: " + "; ".join(problems))


class SlowIOModule:
    """Register image and drive logic of the board's slow I/O (no transport); thread-safe."""

    def __init__(self, board, regmap: RegisterMap | None = None):
        if board.sensors is None or board.raw is None:
            raise RuntimeError("the board has no sensor board: build it as MockIOBoard(plant, SensorBoard(P, seed))")
        self.board = board
        self.map = m = regmap if regmap is not None else RegisterMap(board.plant.P["modbus"])
        _check(m)
        self._rtd = Calibration.from_datasheet(board.sensors.datasheet).rtd
        self._temps = [(r, TEMPERATURE_NAMES.index(r.channel)) for r in m.table("input") if r.channel is not None]
        d = m.drive
        self._running_thr = float(d["running_threshold_rad_s"])
        self._at_speed_tol = float(d["at_speed_tolerance_rad_s"])
        ident = m.identity
        major, minor = ident["firmware"]
        self._fixed = {"board_id": int(ident["board_id"]), "firmware_version": int(major) * 256 + int(minor),
                       "serial_number": int(ident["serial_number"]),
                       "io_period_us": round(board.plant.io_period * 1e6)}
        self._lock = threading.Lock()
        self._image = {k: [0] * m.size(k) for k in KINDS}
        self._written: set[str] = set()
        self._fault = False
        self._trips = 0
        self._t_last = self._t_hb = None
        self._interval = 0.0
        ref = float(board.plant.inputs.shaft_speed_ref)
        self._applied = ref                              # the reference this drive last commanded
        sp = m["speed_setpoint"]
        self._set_holding("drive_enable", 1 if ref > 0.0 else 0)
        self._set_holding("speed_setpoint", min(max(ref, sp.minimum), sp.maximum))
        self._set_holding("heartbeat_timeout_ms", d["heartbeat_timeout_ms"])
        self._refresh()

    # ------------------------------------------------------------------ register access (any thread)
    def _span(self, kind: str, address: int, count: int) -> None:
        if kind not in KINDS:
            raise SlowIORefused(ILLEGAL_ADDRESS, f"no register table {kind!r}")
        if count < 1 or address < 0 or address + count > len(self._image[kind]):
            raise SlowIORefused(ILLEGAL_ADDRESS, f"{kind} {address}..{address + count - 1} is outside the map "
                                                 f"(0..{len(self._image[kind]) - 1})")

    def read(self, kind: str, address: int, count: int) -> list[int]:
        """Raw words (bits as 0/1) of ``count`` registers from ``address``."""
        with self._lock:
            self._span(kind, address, count)
            return self._image[kind][address:address + count]

    def image(self, kind: str) -> list[int]:
        """A copy of a whole table."""
        with self._lock:
            return list(self._image[kind])

    def write(self, kind: str, address: int, values) -> None:
        """Check and store a client's write (all or nothing); it acts at the next ``update``."""
        values = [int(v) for v in values]
        with self._lock:
            if kind not in WRITABLE:
                raise SlowIORefused(ILLEGAL_ADDRESS, f"{kind} registers are read-only")
            self._span(kind, address, len(values))
            end = address + len(values)
            hit = [r for r in self.map.table(kind) if r.address < end and r.address + r.size > address]
            for r in hit:
                if r.address < address or r.address + r.size > end:
                    raise SlowIORefused(ILLEGAL_ADDRESS, f"{r.name} takes {r.size} registers from {r.address}: "
                                                         "write all of them")
                words = values[r.address - address:r.address - address + r.size]
                raw = words[0] if kind in BIT_KINDS else r.decode_raw(words)
                if not r.accepts(raw):
                    raise SlowIORefused(ILLEGAL_VALUE, f"{r.name} = {raw * r.scale:g}{' ' + r.unit if r.unit else ''}"
                                                       f" is outside [{r.minimum:g}, {r.maximum:g}]")
                if r.name == "drive_enable" and raw == 1 and self._fault:
                    raise SlowIORefused(ILLEGAL_VALUE, "the drive is faulted: write fault_reset first")
            img = self._image[kind]
            for r in hit:
                new = values[r.address - address:r.address - address + r.size]
                if kind == "coil" and new == [0]:
                    continue                              # a reset request stays until update has done it
                if r.name == "heartbeat" and new == img[r.address:r.address + r.size]:
                    continue                              # the same heartbeat again does not feed the watchdog
                img[r.address:r.address + r.size] = new
                self._written.add(r.name)

    # ------------------------------------------------------------------ the plant loop's side
    def _value(self, name: str):
        r = self.map[name]
        return r.decode(self._image[r.kind][r.address:r.address + r.size])

    def _set_holding(self, name: str, value: float) -> None:
        r = self.map[name]
        self._image[r.kind][r.address:r.address + r.size] = r.encode(value, saturate=True)

    def _command_speed(self, rad_s: float) -> None:
        cmd = copy.deepcopy(self.board.commands)
        cmd.speed_ref = float(rad_s)
        self.board.apply(cmd)
        self._applied = float(rad_s)

    def update(self, now_s: float) -> None:
        """Apply what clients wrote since the last call to the board, run the watchdog, refresh the inputs.

        ``now_s``: the plant's time (lockstep) or any monotonic clock in seconds; the watchdog runs on it.
        """
        with self._lock:
            written, self._written = self._written, set()
            if self._t_last is not None and now_s > self._t_last:
                self._interval = now_s - self._t_last
            self._t_last = now_s
            if "fault_reset" in written:
                self._fault = False
                self._image["coil"][self.map["fault_reset"].address] = 0
            enabled = self._value("drive_enable") == 1
            if self._t_hb is None or written & {"heartbeat", "heartbeat_timeout_ms", "drive_enable"}:
                self._t_hb = now_s
            if written & {"drive_enable", "speed_setpoint"}:
                self._command_speed(self._value("speed_setpoint") if enabled else 0.0)
            timeout = self._value("heartbeat_timeout_ms") * 1e-3
            if enabled and timeout > 0.0 and now_s - self._t_hb > timeout:
                self._fault = True
                self._trips = min(self._trips + 1, 0xFFFF)
                self._set_holding("drive_enable", 0)
                enabled = False
            if not enabled and self.board.plant.inputs.shaft_speed_ref != 0.0:
                self._command_speed(0.0)
            self._refresh()

    def _refresh(self) -> None:
        """The input and discrete images from the board (lock held)."""
        plant, raw = self.board.plant, self.board.raw
        omega = float(plant.s[L.S_OMEGA])
        ref = float(plant.inputs.shaft_speed_ref)
        enabled = self._value("drive_enable") == 1 and not self._fault
        flags = {"ready": not self._fault, "enabled": enabled, "running": abs(omega) > self._running_thr,
                 "at_speed": enabled and abs(omega - ref) <= self._at_speed_tol, "fault": self._fault,
                 "external_setpoint": ref != self._applied}
        values = dict(self._fixed, uptime_ms=raw.t_us // 1000, update_interval_ms=self._interval * 1e3,
                      drive_state=sum(1 << i for i, b in enumerate(STATUS_BITS) if flags[b]),
                      shaft_speed=omega, speed_reference=ref, shaft_torque=float(plant.s[L.S_TORQUE]),
                      watchdog_trips=self._trips)
        celsius = self._rtd.celsius(raw.temperature_code)
        for r, i in self._temps:
            values[r.name] = float(celsius[i])
        img = self._image["input"]
        for r in self.map.table("input"):
            img[r.address:r.address + r.size] = r.encode(values[r.name], saturate=True)
        self._image["discrete"] = [int(flags[r.name]) for r in self.map.table("discrete")]

    @property
    def watchdog_trips(self) -> int:
        return self._trips

    @property
    def fault(self) -> bool:
        return self._fault

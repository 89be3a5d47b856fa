"""Slow I/O of the lab's boards: PT100 oil temperatures and the prime mover drive (REFERENCE section 4: the oil
temperature is a "slow" signal; thesis 4.4, Table 1), as registers on Modbus TCP (map: ``machine.modbus``).

* ``SlowIO``: the board-style interface in physical units and channel names (``machine.catalogue``).
  A backend implements two register hooks, ``_read`` and ``_write``; the decoding lives here, so the in-memory
  backend and the Modbus backend give the same readings from the same registers.
* ``MemorySlowIO(module, clock)``: in-process backend on the board's slow-I/O module (the register image the
  Modbus server serves, ``plant_rt.slow_io_module.SlowIOModule``), updated at ``clock()`` at every call, so
  writes act at once, as in ``drivers.memory``. ``drivers.modbus_backend.ModbusSlowIO`` is the Modbus TCP backend.

A write the board refuses (outside a holding register's [min, max], enabling a faulted drive, an address
that does not exist) raises ``machine.modbus.SlowIORefused`` with the Modbus exception code.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass

from machine import catalogue as ch
from machine.modbus import BIT_KINDS, RegisterMap


@dataclass(frozen=True)
class DriveStatus:
    """The prime mover drive's status (input registers drive_state .. watchdog_trips)."""

    ready: bool                 # no fault: can be enabled
    enabled: bool
    running: bool               # shaft turning
    at_speed: bool              # enabled and at its reference
    fault: bool                 # communication watchdog tripped
    external_setpoint: bool     # following a reference written after speed_setpoint (CAN SpeedSetpoint)
    speed_rad_s: float          # actual shaft speed
    reference_rad_s: float      # speed reference followed now
    torque_Nm: float
    watchdog_trips: int
    word: int                   # the raw status word


class SlowIO(ABC):
    """PT100 temperatures, the prime mover drive's enable / setpoint / status, and the board's identity.

    Backends implement ``_read(kind, address, count)`` (raw 16-bit words, or 0/1 for bits) and
    ``_write(kind, address, values)``; both raise ``SlowIORefused`` when the board refuses.
    """

    def __init__(self, regmap: RegisterMap | None = None):
        self.map = regmap if regmap is not None else RegisterMap.load()
        self._heartbeat = 0

    @abstractmethod
    def _read(self, kind: str, address: int, count: int) -> list[int]:
        """Raw words (or bits as 0/1) of ``count`` registers of table ``kind`` from ``address``."""

    @abstractmethod
    def _write(self, kind: str, address: int, values: list[int]) -> None:
        """Write raw words (holding) or 0/1 bits (coil) from ``address``."""

    # ---- reading
    def read_table(self, kind: str) -> dict[str, float | int]:
        """Every register of one table in one request, decoded."""
        return self.map.decode(kind, self._read(kind, 0, self.map.size(kind)))

    def _read_span(self, kind: str, first: str, last: str) -> dict[str, float | int]:
        a, b = self.map[first], self.map[last]
        return self.map.decode(kind, self._read(kind, a.address, b.address + b.size - a.address), a.address)

    def temperatures(self) -> dict[str, float]:
        """Oil temperatures [degC] by channel ('temperature.oil.tank', 'temperature.oil.return')."""
        regs = [r for r in self.map.table("input") if r.channel is not None]
        v = self._read_span("input", regs[0].name, regs[-1].name)
        return {r.channel: float(v[r.name]) for r in regs}

    def temperature(self, name: str) -> float:
        return self.temperatures()[ch.TEMPERATURE_NAMES[ch.lookup(name, ch.TEMPERATURE_NAMES, "temperature.oil.")]]

    def drive_status(self) -> DriveStatus:
        v = self._read_span("input", "drive_state", "watchdog_trips")
        word = int(v["drive_state"])
        flags = {b: bool(word >> i & 1) for i, b in enumerate(self.map["drive_state"].bits)}
        return DriveStatus(**flags, speed_rad_s=float(v["shaft_speed"]), reference_rad_s=float(v["speed_reference"]),
                           torque_Nm=float(v["shaft_torque"]), watchdog_trips=int(v["watchdog_trips"]), word=word)

    def identity(self) -> dict:
        """Board id, firmware, serial number, I/O period, uptime and update interval of the board."""
        v = self._read_span("input", "board_id", "update_interval_ms")
        fw = int(v["firmware_version"])
        return {"board_id": int(v["board_id"]), "firmware": f"{fw >> 8}.{fw & 0xFF}",
                "serial_number": int(v["serial_number"]), "io_period_s": v["io_period_us"] * 1e-6,
                "uptime_s": v["uptime_ms"] * 1e-3, "update_interval_s": v["update_interval_ms"] * 1e-3}

    def settings(self) -> dict[str, float | int]:
        """The holding registers read back (drive_enable, speed_setpoint [rad/s], heartbeat_timeout_ms, ...)."""
        return self.read_table("holding")

    # ---- writing
    def _put(self, name: str, value: float) -> None:
        r = self.map[name]
        self._write(r.kind, r.address, [int(value)] if r.kind in BIT_KINDS else r.encode(value))

    def enable_drive(self, on: bool) -> None:
        """Enable (follow the speed setpoint) or disable (speed reference 0) the prime mover drive."""
        self._put("drive_enable", 1 if on else 0)

    def set_speed(self, rad_s: float) -> None:
        """Speed setpoint [rad/s]; the board refuses values beyond its range (``SlowIORefused``)."""
        self._put("speed_setpoint", rad_s)

    def set_rpm(self, rpm: float) -> None:
        self.set_speed(rpm * 2.0 * math.pi / 60.0)

    def set_heartbeat_timeout(self, seconds: float) -> None:
        """Arm (> 0) or disarm (0) the drive's communication watchdog; then call ``heartbeat()`` more often."""
        self._put("heartbeat_timeout_ms", seconds * 1e3)

    def heartbeat(self) -> None:
        """Change the heartbeat register (keeps the drive's communication watchdog from tripping)."""
        self._heartbeat = (self._heartbeat + 1) & 0xFFFF
        self._put("heartbeat", self._heartbeat)

    def reset_fault(self) -> None:
        """Clear a drive fault (it acts at the board's next register update); then enable again."""
        self._put("fault_reset", 1)

    def close(self) -> None:
        """Release the backend (nothing to do in memory)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class MemorySlowIO(SlowIO):
    """In-process backend: the board's slow-I/O module (``read``, ``write``, ``update(now_s)``, ``map``; the Modbus
    server's register image, no transport), updated at ``clock()`` (the board's time) at every call."""

    def __init__(self, module, clock):
        self.module = module
        super().__init__(module.map)
        self._clock = clock

    def _read(self, kind, address, count):
        self.module.update(self._clock())
        return self.module.read(kind, address, count)

    def _write(self, kind, address, values):
        self.module.write(kind, address, values)
        self.module.update(self._clock())

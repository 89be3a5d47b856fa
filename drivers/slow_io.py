"""Slow I/O of the lab's boards: PT100 oil temperatures and the prime mover drive (REFERENCE section 4: the oil
temperature is a "slow" signal; thesis 4.4, Table 1), as a register map on Modbus TCP.

* ``RegisterMap``: hil/data/modbus.toml parsed and checked, with each register's encoding (value = raw * scale,
  32-bit values high word first). Both ends use it: the board (plant_rt/modbus_board.py) and the drivers. It
  imports nothing from the plant, so a controller process needs no plant code.
* ``SlowIO``: the board-style interface in physical units and channel names (``drivers.channels``).
  A backend implements two register hooks, ``_read`` and ``_write``; the decoding lives here, so the in-memory
  backend and the Modbus backend give the same readings from the same registers.
* ``MemorySlowIO(board)``: in-process backend on a ``MockIOBoard``, through the same register image the Modbus
  server serves (``plant_rt.modbus_board.SlowIOModule``); writes act at once, as in ``drivers.memory``.
  ``drivers.modbus_backend.ModbusSlowIO`` is the Modbus TCP backend.

A write the board refuses (outside a holding register's [min, max], enabling a faulted drive, an address
that does not exist) raises ``SlowIORefused`` with the Modbus exception code.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Mapping

from drivers import channels as ch
from hil import params

KINDS = ("input", "holding", "coil", "discrete")
BIT_KINDS = ("coil", "discrete")
WRITABLE = ("holding", "coil")
#: format -> (registers, lowest raw value, highest raw value)
FORMATS = {"uint16": (1, 0, 0xFFFF), "int16": (1, -0x8000, 0x7FFF), "uint32": (2, 0, 0xFFFFFFFF),
           "int32": (2, -0x80000000, 0x7FFFFFFF), "bit": (1, 0, 1)}
#: Modbus exception codes used by the board
ILLEGAL_FUNCTION, ILLEGAL_ADDRESS, ILLEGAL_VALUE = 1, 2, 3
EXCEPTION_NAMES = {1: "illegal function", 2: "illegal data address", 3: "illegal data value",
                   4: "server device failure", 6: "server device busy", 11: "gateway target failed to respond"}


class SlowIORefused(ValueError):
    """The board refused a request; ``code`` is the Modbus exception code."""

    def __init__(self, code: int, message: str):
        super().__init__(f"{message} (Modbus exception {code}: {EXCEPTION_NAMES.get(code, 'unknown')})")
        self.code = int(code)


@dataclass(frozen=True)
class Register:
    """One entry of the register map (hil/data/modbus.toml ``[[register]]``)."""

    kind: str                   # input | holding | coil | discrete
    address: int                # 0-based protocol address
    name: str
    format: str                 # FORMATS
    what: str
    unit: str = ""
    scale: float = 1.0          # value = raw * scale
    minimum: float | None = None
    maximum: float | None = None
    channel: str | None = None  # the sensor channel a temperature register carries
    bits: tuple[str, ...] = ()  # names of a status word's bits, bit 0 first

    @property
    def size(self) -> int:
        return FORMATS[self.format][0]

    def raw(self, value: float, saturate: bool = False) -> int:
        """The raw integer of ``value``; out of the format's range: clipped if ``saturate``, else ValueError."""
        if not math.isfinite(value):
            raise ValueError(f"{self.name}: value must be finite, got {value}")
        r = round(value / self.scale)
        _, lo, hi = FORMATS[self.format]
        if lo <= r <= hi:
            return r
        if saturate:
            return min(max(r, lo), hi)
        raise ValueError(f"{self.name}: {value} {self.unit} does not fit {self.format} with scale {self.scale:g}")

    def encode(self, value: float, saturate: bool = False) -> list[int]:
        """Register words of ``value`` (16-bit, unsigned, high word first)."""
        r = self.raw(value, saturate) & ((1 << (16 * self.size)) - 1)
        return [(r >> (16 * (self.size - 1 - i))) & 0xFFFF for i in range(self.size)]

    def decode_raw(self, words) -> int:
        """The raw integer from the register words (sign applied for int formats)."""
        r = 0
        for w in words:
            r = (r << 16) | (int(w) & 0xFFFF)
        if self.format.startswith("int") and r >= 1 << (16 * self.size - 1):
            r -= 1 << (16 * self.size)
        return r

    def decode(self, words) -> float | int:
        """The value of the register words: an int for scale 1, else a float in ``unit``."""
        r = self.decode_raw(words)
        return r if self.scale == 1 else r * self.scale

    def accepts(self, raw: int) -> bool:
        """Whether a write of ``raw`` is within [min, max] (holding registers)."""
        v = raw * self.scale
        eps = 1e-9 * max(1.0, abs(v))
        return ((self.minimum is None or v >= self.minimum - eps)
                and (self.maximum is None or v <= self.maximum + eps))


class RegisterMap:
    """The register map: ``map['speed_setpoint']``, ``map.table('input')`` (address order), ``map.size(kind)``.

    Checked on load: known kinds and formats, unique names, each table contiguous from address 0 (one request
    reads a whole table), bits only in coil / discrete tables, temperature channels that exist.
    """

    def __init__(self, tree: Mapping):
        self.server = dict(tree["server"])
        self.identity = dict(tree["identity"])
        self.drive = dict(tree["drive"])
        regs = []
        for e in tree["register"]:
            kind, fmt = e["type"], e["format"]
            if kind not in KINDS or fmt not in FORMATS or ((fmt == "bit") != (kind in BIT_KINDS)):
                raise ValueError(f"register {e.get('name')!r}: type {kind!r} with format {fmt!r} is not allowed")
            if e.get("channel") is not None and e["channel"] not in ch.TEMPERATURE_NAMES:
                raise ValueError(f"register {e['name']!r}: unknown channel {e['channel']!r}")
            regs.append(Register(kind, int(e["address"]), e["name"], fmt, e["what"], e.get("unit", ""),
                                 float(e.get("scale", 1.0)), e.get("min"), e.get("max"), e.get("channel"),
                                 tuple(e.get("bits", ()))))
        self._by_name = {r.name: r for r in regs}
        if len(self._by_name) != len(regs):
            raise ValueError("register names must be unique")
        self._tables = {}
        for kind in KINDS:
            table = tuple(sorted((r for r in regs if r.kind == kind), key=lambda r: r.address))
            nxt = 0
            for r in table:
                if r.address != nxt:
                    raise ValueError(f"{kind} table: {r.name} at {r.address}, expected {nxt} (contiguous from 0)")
                nxt += r.size
            self._tables[kind] = table

    @classmethod
    def load(cls) -> "RegisterMap":
        """The map of hil/data/modbus.toml."""
        return cls(params.load()["modbus"])

    def __getitem__(self, name: str) -> Register:
        try:
            return self._by_name[name]
        except KeyError:
            raise KeyError(f"no register {name!r}; registers: {', '.join(self._by_name)}") from None

    def __iter__(self):
        return (r for kind in KINDS for r in self._tables[kind])

    def table(self, kind: str) -> tuple[Register, ...]:
        return self._tables[kind]

    def size(self, kind: str) -> int:
        """Registers (or bits) in a table."""
        t = self._tables[kind]
        return t[-1].address + t[-1].size if t else 0

    def decode(self, kind: str, words, start: int = 0) -> dict[str, float | int]:
        """Values of the registers of ``kind`` fully inside ``words`` read from address ``start``."""
        out = {}
        for r in self._tables[kind]:
            i = r.address - start
            if i >= 0 and i + r.size <= len(words):
                out[r.name] = r.decode(words[i:i + r.size])
        return out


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
    """In-process backend: a ``SlowIOModule`` on the board (the Modbus server's register image, no transport),
    updated at every call at the board's time, so writes reach ``board.commands`` at once."""

    def __init__(self, board, regmap: RegisterMap | None = None):
        from plant_rt.modbus_board import SlowIOModule   # here, not at the top: ModbusSlowIO needs no plant code
        self.module = SlowIOModule(board, regmap)
        super().__init__(self.module.map)
        self._board = board

    def _read(self, kind, address, count):
        self.module.update(self._board.plant.t)
        return self.module.read(kind, address, count)

    def _write(self, kind, address, values):
        self.module.write(kind, address, values)
        self.module.update(self._board.plant.t)

"""The slow I/O's register map on Modbus TCP (PT100 oil temperatures, the prime mover drive, the board's identity;
thesis 4.4, REFERENCE section 4): machine/data/modbus.toml parsed and checked, with each register's encoding
(value = raw * scale, 32-bit values high word first).

Both ends use it: the board's slow-I/O module (``plant_rt.slow_io_module``) and its Modbus server, and the
drivers (``drivers.slow_io``). docs/modbus.md is generated from it (``python -m machine.modbus docs/modbus.md``).
A write the board refuses raises ``SlowIORefused`` with the Modbus exception code.
"""

from __future__ import annotations

import math
import sys
from dataclasses import dataclass
from typing import Mapping

from machine import params
from machine.catalogue import TEMPERATURE_NAMES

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
    """One entry of the register map (machine/data/modbus.toml ``[[register]]``)."""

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
            if e.get("channel") is not None and e["channel"] not in TEMPERATURE_NAMES:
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
        """The map of machine/data/modbus.toml."""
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


#: the drive's status bits, bit 0 first (input register drive_state and the discrete inputs)
STATUS_BITS = ("ready", "enabled", "running", "at_speed", "fault", "external_setpoint")


# ---- documentation ------------------------------------------------------------------------------------------
DOC_BEGIN = "<!-- register map: generated from machine/data/modbus.toml by machine.modbus.register_map_markdown() -->"
DOC_END = "<!-- end of the generated register map -->"
_TITLES = {"input": "Input registers (function 4, read)", "holding": "Holding registers (functions 3, 6, 16)",
           "coil": "Coils (functions 1, 5, 15)", "discrete": "Discrete inputs (function 2, read)"}


def register_map_markdown(regmap: RegisterMap | None = None) -> str:
    """The register map as Markdown tables, one per table (docs/modbus.md holds this between DOC_BEGIN/END)."""
    m = regmap if regmap is not None else RegisterMap.load()
    out = []
    for kind in ("input", "holding", "coil", "discrete"):
        out += [f"### {_TITLES[kind]}", "", "| address | name | format | unit | scale | range | what |",
                "|---|---|---|---|---|---|---|"]
        for r in m.table(kind):
            addr = str(r.address) if r.size == 1 else f"{r.address}-{r.address + r.size - 1}"
            rng = "" if r.minimum is None and r.maximum is None else f"{r.minimum:g} .. {r.maximum:g}"
            scale = "" if r.format == "bit" else f"{r.scale:g}"
            what = r.what + (f"; bits: {', '.join(f'{i} {b}' for i, b in enumerate(r.bits))}" if r.bits else "")
            what = what.replace("|", "\\|")
            out.append(f"| {addr} | `{r.name}` | {r.format} | {r.unit} | {scale} | {rng} | {what} |")
        out.append("")
    return "\n".join(out).rstrip("\n") + "\n"


def _write_doc(path: str) -> None:
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    head, rest = text.split(DOC_BEGIN, 1)
    _, tail = rest.split(DOC_END, 1)
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(f"{head}{DOC_BEGIN}\n{register_map_markdown()}{DOC_END}{tail}")


if __name__ == "__main__":
    # python -m machine.modbus [docs/modbus.md]: print the tables, or rewrite them in that file
    if len(sys.argv) > 1:
        _write_doc(sys.argv[1])
    else:
        print(register_map_markdown(), end="")

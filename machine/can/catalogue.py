"""The bench bus's message catalogue: one table of frames, written out as ``machine/can/catalogue.dbc``.

The DBC file is what every process reads (``load()``, cantools) and what python-can tools, cantools and any
CAN analyser decode the bus with; ``machine.can.codec`` compiles its fast packers from that file. This module holds
the table the DBC file is generated from, so that the layout is written once:

    python -m machine.can.catalogue            # rewrite machine/can/catalogue.dbc from the table
    python -m machine.can.catalogue --check    # exit 1 if the file differs from the table (tests do this)
    python -m machine.can.catalogue --table    # the frame table with rates and bus load (docs/bus.md)

Layout rules (the codec relies on them): little-endian (Intel) signals laid out one after the other from
bit 0 in table order, the last one of every frame a 16-bit end-to-end CRC (``Crc``, AUTOSAR E2E profile 5); all frames CAN FD with bit rate switching (``VFrameFormat`` StandardCAN_FD), 11-bit
identifiers, lengths padded to a valid CAN FD length with zero bytes. Measurement frames carry raw codes and
counts (scale 1): decoding to physical units is the drivers' job (``machine.calibration``), exactly as with
the in-memory backend. Commands carry physical values with the scale given here.

Identifier order is priority order on a real bus: lockstep sync, heartbeats, commands, then measurements.
"""

from __future__ import annotations

import functools
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path

from machine.can.timing import frame_bits
from machine.catalogue import ACTUATORS, BITS, DFCUS, PORTS
from machine.usage import ArgumentParser

CATALOGUE_PATH = Path(__file__).with_name("catalogue.dbc")

PRESSURES = ("line_A", "line_B", "lift_A", "lift_B", "tilt_A", "tilt_B", "tank")
NO_EDGE = 0xFFFFFFFF          # edge-age value: no edge yet (or older than 2^32 - 2 us, 71.6 min)
ANGLE_LSB = 2.0 * math.pi / 65536.0
SPOOL_LSB = 1.0 / 32767.0
SPEED_LSB = 1.0e-4


@dataclass(frozen=True)
class Sig:
    name: str
    bits: int
    signed: bool = False
    scale: float = 1.0
    offset: float = 0.0
    unit: str = ""
    comment: str = ""
    choices: tuple[tuple[int, str], ...] = ()

    @property
    def minimum(self) -> float:
        lo = -(1 << (self.bits - 1)) if self.signed else 0
        return lo * self.scale + self.offset

    @property
    def maximum(self) -> float:
        hi = (1 << (self.bits - 1)) - 1 if self.signed else (1 << self.bits) - 1
        return hi * self.scale + self.offset


@dataclass(frozen=True)
class Frame:
    frame_id: int
    name: str
    length: int                      # bytes on the bus (a valid CAN FD length)
    sender: str
    receivers: tuple[str, ...]
    period_ms: float | None          # cyclic period; None: sent on event
    rate_note: str                   # how often it is sent, in words
    signals: tuple[Sig, ...]
    comment: str = ""
    per_s: float = field(default=0.0)  # frames per second used for the load budget (worst regular case)

    @property
    def payload_bits(self) -> int:
        return sum(s.bits for s in self.signals)


def _coil_names(prefix: str, actuators=ACTUATORS) -> list[str]:
    return [f"{prefix}_{a}_{d}_{k}" for a in actuators for d in DFCUS for k in range(BITS)]


def _ports(pistons) -> list[str]:
    return [f"P{i}_{p}" for i in pistons for p in PORTS]


_ON_OFF = ((0, "OFF"), (1, "ON"))
_MODES = ((0, "CLOSED"), (1, "OPEN"), (2, "WINDOW"))
_NO_EDGE = ((NO_EDGE, "NO_EDGE"),)
_CTRL_STATE = ((0, "STARTING"), (1, "RUNNING"), (2, "STOPPING"), (3, "FAULT"))
_BOARD_STATE = ((0, "RUNNING"), (1, "SAFE_STATE"))


def _windows(frame_id: int, part: int) -> Frame:
    ports = _ports(range(3 * part, 3 * part + 3))
    sigs = [Sig("Update", 8, comment="update counter (mod 256): the board applies a window set when both "
                                     "DhpmsWindows frames with the same counter have arrived")]
    sigs += [Sig(f"Mode_{p}", 8, choices=_MODES, comment=f"port valve {p}: 0 closed, 1 open, 2 open inside "
                                                         "the window [On, Off)") for p in ports]
    sigs += [Sig(f"On_{p}", 16, scale=ANGLE_LSB, unit="rad", comment="shaft angle the valve opens at")
             for p in ports]
    sigs += [Sig(f"Off_{p}", 16, scale=ANGLE_LSB, unit="rad", comment="shaft angle the valve closes at")
             for p in ports]
    return Frame(frame_id, f"DhpmsWindows{part}", 48, "Controller", ("Board",), None,
                 "on change: ~100 sets/s at 1000 rpm (6 decisions a revolution), at most one set a ms",
                 tuple(sigs),
                 f"DHPMS port valve modes and windows, pistons {3 * part}..{3 * part + 2} "
                 "(valve i*3+j: piston i, port j = A, B, T)", per_s=100.0)


_TABLE: tuple[Frame, ...] = (
    Frame(0x010, "Sync", 4, "Controller", ("Board",), 1.0, "1 ms in lockstep (one per I/O period); not sent "
          "in realtime", (Sig("Period", 32, comment="I/O period the plant is to advance through; sent after "
                                                    "the commands of that period"),),
          "Lockstep sync: advance the plant one I/O period", per_s=1000.0),
    Frame(0x011, "SyncAck", 4, "Board", ("Controller",), 1.0, "1 ms in lockstep, after the measurement frames of "
          "the period; not sent in realtime",
          (Sig("Period", 32, comment="the sequence number of the board's measurement frames of the period just "
                                     "completed"),),
          "Lockstep: the board has completed the period (sent even when its measurement frames are lost, so a "
          "controller waiting in lockstep goes on with the last frame it has, as on its timer)", per_s=1000.0),
    Frame(0x020, "ControllerHeartbeat", 5, "Controller", ("Board",), 10.0, "10 ms",
          (Sig("Counter", 32, comment="increments by one per heartbeat"),
           Sig("State", 8, choices=_CTRL_STATE)),
          "Controller side alive; the board goes to its safe state when it misses them for 50 ms", per_s=100.0),
    Frame(0x021, "BoardHeartbeat", 8, "Board", ("Controller",), 10.0, "10 ms (every 10th I/O period)",
          (Sig("Counter", 32, comment="increments by one per heartbeat"),
           Sig("State", 8, choices=_BOARD_STATE),
           Sig("WatchdogTrips", 8, comment="times the board went to its safe state (saturates at 255)"),
           Sig("RxErrors", 16, comment="malformed or unknown frames the board ignored (saturates)")),
          "Board alive and its state", per_s=100.0),
    Frame(0x100, "ValveCommand", 6, "Controller", ("Board",), None, "every valve command: budgeted at 1 ms "
          "(the thesis's motion control: 20 ms)",
          tuple(Sig(n, 1, choices=_ON_OFF) for n in _coil_names("V")),
          "DVS on/off commands, valve a*24 + d*6 + k (actuator, DFCU PA/AT/PB/BT, bit); the board's driver "
          "stage does boost and hold", per_s=1000.0),
    Frame(0x101, "PropCommand", 4, "Controller", ("Board",), None, "every command: budgeted at 1 ms "
          "(the thesis's motion control: 20 ms)",
          tuple(Sig(f"Spool_{a}", 16, signed=True, scale=SPOOL_LSB, unit="1",
                    comment="amplifier command -1..1") for a in ACTUATORS),
          "Proportional valve amplifier commands", per_s=1000.0),
    Frame(0x102, "SpeedSetpoint", 4, "Controller", ("Board",), None, "on change",
          (Sig("Speed", 32, scale=SPEED_LSB, unit="rad/s", comment="prime mover speed setpoint"),),
          "Prime mover speed setpoint (the drive enable and status are on Modbus)", per_s=10.0),
    _windows(0x110, 0),
    _windows(0x111, 1),
    Frame(0x200, "MeasPressCount", 64, "Board", ("Controller",), 1.0, "1 ms (every I/O period)",
          (Sig("Seq", 32, comment="I/O period number since the board started (0 = power-up frame)"),
           Sig("BoardTime", 64, unit="us", comment="board time at the end of the period"),
           *(Sig(f"P_{n}", 16, signed=True, unit="code", comment="pressure transducer ADC code (16 bit, +-10 V)")
             for n in PRESSURES),
           Sig("Torque", 16, signed=True, unit="code", comment="torque flange ADC code (16 bit, +-10 V)"),
           *(Sig(f"EncCount_{a}", 32, unit="count", comment="pull-wire encoder count register (wraps)")
             for a in ACTUATORS),
           *(Sig(f"EncEdgeAge_{a}", 32, unit="us", choices=_NO_EDGE, comment="BoardTime minus the time of the "
                 "last count edge") for a in ACTUATORS),
           Sig("ShaftCount", 32, unit="count", comment="speed pick-up count register (wraps)"),
           Sig("ShaftEdgeAge", 32, unit="us", choices=_NO_EDGE, comment="BoardTime minus its last edge time"),
           Sig("ShaftIndexCount", 32, unit="count", comment="ShaftCount latched at the last reference pulse"),
           Sig("ShaftIndexAge", 32, unit="us", choices=_NO_EDGE, comment="BoardTime minus the time of the last "
               "reference pulse")),
          "Sensor frame 1 of 3 of one I/O period: board time, pressures, torque, encoders, shaft", per_s=1000.0),
    Frame(0x201, "MeasFlowTempCoilLift", 64, "Board", ("Controller",), 1.0, "1 ms (every I/O period)",
          (Sig("Seq", 32, comment="I/O period number (matches MeasPressCount.Seq)"),
           *(Sig(f"FlowCount_{l}", 32, unit="count", comment="flow meter count register (wraps)") for l in "AB"),
           *(Sig(f"FlowEdgeAge_{l}", 32, unit="us", choices=_NO_EDGE, comment="BoardTime minus the time of the "
                 "last count edge") for l in "AB"),
           *(Sig(f"Temp_{n}", 16, unit="code", comment="RTD converter code (R / R_ref * 2^15)")
             for n in ("tank", "return")),
           *(Sig(n, 12, unit="code", comment="coil current ADC code (12 bit, 0..5 A)")
             for n in _coil_names("I", ("lift",)))),
          "Sensor frame 2 of 3: flow meters, oil temperatures, lift coil currents", per_s=1000.0),
    Frame(0x202, "MeasCoilTilt", 48, "Board", ("Controller",), 1.0, "1 ms (every I/O period)",
          (Sig("Seq", 32, comment="I/O period number (matches MeasPressCount.Seq)"),
           *(Sig(n, 12, unit="code", comment="coil current ADC code (12 bit, 0..5 A)")
             for n in _coil_names("I", ("tilt",)))),
          "Sensor frame 3 of 3: tilt coil currents", per_s=1000.0),
)

# ---- end-to-end protection (AUTOSAR E2E profile 5's CRC) ------------------------------------------------------
E2E_SIGNAL = "Crc"
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def _protected(f: Frame) -> Frame:
    """The frame with its last signal ``Crc`` (16 bits, right after the others), the length grown to the next
    valid CAN FD length where it does not fit. A real bus's CRC guards the link; this one guards the payload
    from its sender to its receiver (a faulty transmitter, a gateway, a bit flipped in software)."""
    need = (f.payload_bits + 16 + 7) // 8
    length = next(n for n in FD_LENGTHS if n >= max(need, f.length))
    crc = Sig(E2E_SIGNAL, 16, comment="CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF) over the frame id "
                                      "(2 bytes, little-endian) and every byte before this signal (AUTOSAR E2E "
                                      "profile 5); a frame whose CRC does not match is dropped and counted")
    return Frame(f.frame_id, f.name, length, f.sender, f.receivers, f.period_ms, f.rate_note, (*f.signals, crc),
                 f.comment, f.per_s)


FRAMES: tuple[Frame, ...] = tuple(_protected(f) for f in _TABLE)

BY_NAME = {f.name: f for f in FRAMES}
BY_ID = {f.frame_id: f for f in FRAMES}

_FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def _check_table() -> None:
    ids = [f.frame_id for f in FRAMES]
    assert len(set(ids)) == len(ids), "duplicate frame ids"
    for f in FRAMES:
        assert f.length in _FD_LENGTHS, f"{f.name}: {f.length} is not a CAN FD length"
        assert f.payload_bits <= 8 * f.length, f"{f.name}: {f.payload_bits} bits do not fit {f.length} bytes"
        names = [s.name for s in f.signals]
        assert len(set(names)) == len(names), f"{f.name}: duplicate signal names"


_check_table()


# ---- DBC -----------------------------------------------------------------------------------------------------
def _num(x: float) -> str:
    if float(x).is_integer() and abs(x) < 1e15:
        return str(int(x))
    return repr(float(x))


def _q(text: str) -> str:
    return text.replace('"', "'")


def dbc_text() -> str:
    """The catalogue as DBC text (deterministic: the committed file is exactly this)."""
    out = ['VERSION "dh-hil-bench bench bus 1"', "", "", "NS_ :", "\tCM_", "\tBA_DEF_", "\tBA_", "\tVAL_",
           "\tBA_DEF_DEF_", "", "BS_:", "", "BU_: Controller Board", "", ""]
    for f in FRAMES:
        out.append(f"BO_ {f.frame_id} {f.name}: {f.length} {f.sender}")
        start = 0
        for s in f.signals:
            sign = "-" if s.signed else "+"
            out.append(f' SG_ {s.name} : {start}|{s.bits}@1{sign} ({_num(s.scale)},{_num(s.offset)}) '
                       f'[{_num(s.minimum)}|{_num(s.maximum)}] "{s.unit}" {",".join(f.receivers)}')
            start += s.bits
        out.append("")
    out.append("")
    out.append('CM_ "Bench bus of dh-hil-bench: controllers <-> mock I/O board, CAN FD 1 Mbit/s arbitration, '
               '5 Mbit/s data, carried over Eclipse Zenoh (hil/can/zenoh_bus.py). Generated by '
               'python -m machine.can.catalogue; see docs/bus.md.";')
    for f in FRAMES:
        out.append(f'CM_ BO_ {f.frame_id} "{_q(f.comment)}. Sent: {_q(f.rate_note)}.";')
        for s in f.signals:
            if s.comment:
                out.append(f'CM_ SG_ {f.frame_id} {s.name} "{_q(s.comment)}";')
    out += ['BA_DEF_ BO_ "VFrameFormat" ENUM "StandardCAN","ExtendedCAN","reserved","J1939PG","reserved",'
            '"reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved","reserved",'
            '"StandardCAN_FD","ExtendedCAN_FD";',
            'BA_DEF_ BO_ "CANFD_BRS" ENUM "0","1";',
            'BA_DEF_ BO_ "GenMsgCycleTime" INT 0 65535;',
            'BA_DEF_ BO_ "GenMsgSendType" ENUM "Cyclic","OnEvent";',
            'BA_DEF_ "BusType" STRING ;',
            'BA_DEF_ "Baudrate" INT 1000 1000000;',
            'BA_DEF_ "BaudRateCANFD" INT 1000 8000000;',
            'BA_DEF_DEF_ "VFrameFormat" "StandardCAN";',
            'BA_DEF_DEF_ "CANFD_BRS" "1";',
            'BA_DEF_DEF_ "GenMsgCycleTime" 0;',
            'BA_DEF_DEF_ "GenMsgSendType" "OnEvent";',
            'BA_DEF_DEF_ "BusType" "CAN FD";',
            'BA_DEF_DEF_ "Baudrate" 1000000;',
            'BA_DEF_DEF_ "BaudRateCANFD" 5000000;',
            'BA_ "BusType" "CAN FD";',
            'BA_ "Baudrate" 1000000;',
            'BA_ "BaudRateCANFD" 5000000;']
    for f in FRAMES:
        out.append(f'BA_ "VFrameFormat" BO_ {f.frame_id} 14;')
        out.append(f'BA_ "CANFD_BRS" BO_ {f.frame_id} 1;')
        if f.period_ms is not None:
            out.append(f'BA_ "GenMsgCycleTime" BO_ {f.frame_id} {int(round(f.period_ms))};')
            out.append(f'BA_ "GenMsgSendType" BO_ {f.frame_id} 0;')
        else:
            out.append(f'BA_ "GenMsgSendType" BO_ {f.frame_id} 1;')
    for f in FRAMES:
        for s in f.signals:
            if s.choices:
                vals = " ".join(f'{v} "{t}"' for v, t in sorted(s.choices, reverse=True))
                out.append(f"VAL_ {f.frame_id} {s.name} {vals} ;")
    out.append("")
    return "\n".join(out)


@functools.lru_cache(maxsize=None)
def load(path: str | None = None):
    """The catalogue as a cantools database (read from ``catalogue.dbc``)."""
    import cantools  # 0.2 s to import: only where the DBC file is read (the frame table serves fault targets, docs)

    return cantools.database.load_file(str(path or CATALOGUE_PATH), database_format="dbc", strict=True)


# ---- bus load table ------------------------------------------------------------------------------------------
def load_table(bitrate: float = 1e6, data_bitrate: float = 5e6) -> list[dict]:
    """Per frame: bits on the bus (no dynamic stuffing / worst case), frames per second, load share."""
    rows = []
    for f in FRAMES:
        nb, db, nbw, dbw = frame_bits(f.length, extended=False, fd=True, brs=True)
        t = nb / bitrate + db / data_bitrate
        tw = nbw / bitrate + dbw / data_bitrate
        rows.append({"id": f.frame_id, "name": f.name, "length": f.length, "sender": f.sender,
                     "rate": f.rate_note, "per_s": f.per_s, "time_us": t * 1e6, "time_worst_us": tw * 1e6,
                     "load": t * f.per_s, "load_worst": tw * f.per_s,
                     "bytes_per_s": f.length * f.per_s})
    return rows


def _markdown_table() -> str:
    rows = load_table()
    lines = ["| id | frame | bytes | from | sent | frame time us (worst) | frames/s budgeted | load % (worst) |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| 0x{r['id']:03X} | {r['name']} | {r['length']} | {r['sender']} | {r['rate']} | "
                     f"{r['time_us']:.1f} ({r['time_worst_us']:.1f}) | {r['per_s']:g} | "
                     f"{100 * r['load']:.1f} ({100 * r['load_worst']:.1f}) |")
    groups = {"measurements (board, 1 ms)": [r for r in rows if r["name"].startswith("Meas")],
              "board heartbeat": [r for r in rows if r["name"] == "BoardHeartbeat"],
              "controller: sync + heartbeat + valves + prop + speed": [
                  r for r in rows if r["sender"] == "Controller" and not r["name"].startswith("Dhpms")],
              "controller: DHPMS windows (100 sets/s)": [r for r in rows if r["name"].startswith("Dhpms")]}
    lines.append("")
    for k, rs in groups.items():
        lines.append(f"- {k}: {100 * sum(r['load'] for r in rs):.1f} % "
                     f"({100 * sum(r['load_worst'] for r in rs):.1f} % worst-case stuffing), "
                     f"{sum(r['bytes_per_s'] for r in rs) / 1e3:.1f} kB/s")
    lines.append(f"- all frames at their budgeted rates: {100 * sum(r['load'] for r in rows):.1f} % "
                 f"({100 * sum(r['load_worst'] for r in rows):.1f} % worst-case stuffing)")
    dh = [r for r in rows if r["name"].startswith("Dhpms")]
    extra = sum(r["time_us"] for r in dh) * 1e-6 * 1000 - sum(r["load"] for r in dh)
    extra_w = sum(r["time_worst_us"] for r in dh) * 1e-6 * 1000 - sum(r["load_worst"] for r in dh)
    lines.append(f"- the same with a DHPMS window set every 1 ms (the most the driver sends): "
                 f"{100 * (sum(r['load'] for r in rows) + extra):.1f} % "
                 f"({100 * (sum(r['load_worst'] for r in rows) + extra_w):.1f} % worst-case stuffing)")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = ArgumentParser(prog="python -m machine.can.catalogue", description=__doc__.splitlines()[0])
    ap.add_argument("--check", action="store_true", help="exit 1 if catalogue.dbc differs from the table")
    ap.add_argument("--table", action="store_true", help="print the frame table (markdown)")
    args = ap.parse_args(argv)
    if args.table:
        print(_markdown_table())
        return 0
    text = dbc_text()
    if args.check:
        same = CATALOGUE_PATH.exists() and CATALOGUE_PATH.read_text() == text
        print(f"{CATALOGUE_PATH}: {'up to date' if same else 'differs from the table in machine/can/catalogue.py'}")
        return 0 if same else 1
    CATALOGUE_PATH.write_text(text)
    print(f"wrote {CATALOGUE_PATH} ({len(FRAMES)} frames)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

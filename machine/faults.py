"""Fault injection: the fault kinds, their parsing from scenarios and the command line, and timing faults.

A fault is injected where it happens in reality, never by editing controller code. ``KindSpec.where`` says
who applies it:

* ``plant``  — ``plant_rt.faults.FaultInjector`` on the plant's inputs (valve stuck / slow, load, leak, tank);
* ``board``  — the same injector, on the I/O board's coil driver stage;
* ``sensor`` — the same injector, through ``plant_rt.sensors.SensorBoard.inject`` (raw codes and counts);
* ``bus``    — ``hil.can.netem.CanFaultFilter``, on whichever side of the bus the runner puts it;
* ``timing`` — ``TimingFaults`` (here), asked by the controller runner before each step.

Scenario form, one table per fault (parameters sit next to kind and target)::

    [[faults]]
    kind = "valve_slow"
    target = "lift.PA.3"
    at_s = 2.0
    until_s = 5.0            # optional: active to the end of the run
    extra_delay_ms = 20.0

Command-line form (``--fault``), the same fields in one word::

    KIND[:TARGET]@AT[-UNTIL][,NAME=VALUE...]

    valve_stuck_closed:lift.PA.3@2.0-5.0
    valve_slow:dhpms.2.A@1,extra_delay_ms=3
    can_delay:0x200@2-4,delay_ms=2,jitter_ms=0.5
    sensor_spike:pressure.lift.A@0,amplitude=2e6,every_s=0.5
    load_change@3,mass_kg=250                  (TARGET left out: the kind's default target)

Values are numbers (``1``, ``2.5``, ``1e-3``) or words (``line_leak@1,line=tilt,flow_l_min=2,at_Pa=10e6``).
``at_s``/``until_s`` are run time [s] (simulated time in lockstep); a fault is active for at_s <= t < until_s.
Errors are ``FaultError`` (a ``machine.params.ParameterError``, exit 2 in the CLI) naming the field path.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass, field
from typing import Any, Callable, Iterable, Mapping

import numpy as np

from machine import catalogue as _cat
from machine.can import catalogue
from machine.catalogue import DVS_VALVE_NAMES, VALVE_NAMES
from machine.params import ParameterError, did_you_mean

WHERE = ("plant", "board", "sensor", "bus", "timing")
#: tolerance on fault times: a fault due at 2.0 s starts in the period that begins at 1.9999999999 s
T_EPS = 1e-9


class FaultError(ParameterError):
    """A fault table or ``--fault`` text that names a kind, target or parameter that does not exist or fits."""


# ---- targets -----------------------------------------------------------------------------------------------
LINE_NAMES = ("line.A", "line.B")
_LINE_ALIASES = {"a": "line.A", "1": "line.A", "lift": "line.A", "b": "line.B", "2": "line.B", "tilt": "line.B"}
LOOP_NAMES = ("motion", "io")
ALL_FRAMES = "*"
#: the lockstep protocol's own frames: never faulted (docs/bus.md), so not a fault target
PROTOCOL_FRAMES = ("Sync", "SyncAck")
#: the largest bias, noise, spike or drift rate a sensor fault may give, by the measurand's unit (SENSOR_UNITS):
#: a hundred times the largest measurand of the machine, beyond which every transducer and converter clips
SENSOR_FAULT_LIMITS = {"Pa": 1.0e8, "m": 10.0, "m^3/s": 1.0, "N m": 1.0e4, "rad/s": 1.0e4, "degC": 1.0e3, "A": 100.0}


@functools.lru_cache(maxsize=1)
def can_messages() -> tuple[tuple[str, int], ...]:
    """(name, arbitration id) of every frame in the bus catalogue (machine/can/catalogue.dbc, read with cantools)."""

    return tuple((m.name, int(m.frame_id)) for m in catalogue.load().messages)


@dataclass(frozen=True)
class TargetKind:
    """What a fault can act on: the valid names, how they are listed in errors, the default if any."""

    name: str
    noun: str
    form: str
    names: Callable[[], tuple[str, ...]]
    default: str | None = None


def _sensor_form() -> str:
    plain = [n for n in _cat.SENSOR_NAMES if not n.startswith("coil.")]
    return ", ".join(plain) + ", coil.lift.PA.0 .. coil.tilt.BT.5"


def _can_form() -> str:
    return (", ".join(f"{n} (0x{i:03X})" for n, i in can_messages() if n not in PROTOCOL_FRAMES)
            + ", * (every frame)")


TARGET_KINDS: dict[str, TargetKind] = {t.name: t for t in (
    TargetKind("valve", "valve", "lift.PA.0 .. tilt.BT.5, dhpms.1.A .. dhpms.6.T", lambda: VALVE_NAMES),
    TargetKind("dvs_valve", "DVS valve", "lift.PA.0 .. tilt.BT.5 (actuator.DFCU.bit, bit 0 = smallest orifice)",
               lambda: DVS_VALVE_NAMES),
    TargetKind("sensor", "sensor", "", lambda: _cat.SENSOR_NAMES),
    TargetKind("counter", "counter input", ", ".join(_cat.COUNTER_NAMES), lambda: _cat.COUNTER_NAMES),
    TargetKind("can", "CAN message", "",
               lambda: (ALL_FRAMES,) + tuple(n for n, _ in can_messages() if n not in PROTOCOL_FRAMES)),
    TargetKind("loop", "controller loop", "motion (the motion-control step), io (the I/O-period cycle)",
               lambda: LOOP_NAMES, default="motion"),
    TargetKind("load", "load", "load (the boom's tip load)", lambda: ("load",), default="load"),
    TargetKind("line", "supply line", "line.A, line.B (also A|B, 1|2, lift|tilt)", lambda: LINE_NAMES),
    TargetKind("tank", "tank line", "tank", lambda: ("tank",), default="tank"),
)}


def _form(tk: TargetKind) -> str:
    if tk.name == "sensor":
        return _sensor_form()
    if tk.name == "can":
        return _can_form()
    return tk.form


def targets() -> dict[str, tuple[str, ...]]:
    """The valid targets per target kind (``TARGET_KINDS``), canonical spellings."""
    return {k: tk.names() for k, tk in TARGET_KINDS.items()}


def resolve_target(target_kind: str, raw: Any, where: str) -> str:
    """The canonical name of ``raw`` for ``target_kind``; CAN messages also by id (``256``, ``0x100``)."""
    tk = TARGET_KINDS[target_kind]
    names = tk.names()
    text = str(raw).strip()
    if text in names:
        return text
    if target_kind == "can":
        try:
            ident = int(text, 0)
        except ValueError:
            ident = None
        for n, i in can_messages():
            if ident == i or text.lower() == n.lower():
                if n in PROTOCOL_FRAMES:
                    raise FaultError(f"{where}: {n} is the lockstep protocol's own frame, never faulted (docs/bus.md); "
                                     f"{tk.noun}s: {_form(tk)}")
                return n
    if target_kind == "line" and text.lower() in _LINE_ALIASES:
        return _LINE_ALIASES[text.lower()]
    raise FaultError(f"{where}: unknown {tk.noun} {text!r}; {tk.noun}s: {_form(tk)}{did_you_mean(text, names)}")


def can_id(target: str) -> int | None:
    """Arbitration id of a canonical CAN target; None for every frame (``*``)."""
    if target == ALL_FRAMES:
        return None
    return dict(can_messages())[target]


# ---- kinds -------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Param:
    """One parameter of a fault kind: type, default (None: required, or one of an alternative), range."""

    name: str
    type: type = float
    default: Any = None
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    unit: str = ""
    doc: str = ""

    def range_text(self) -> str:
        lo = "" if self.lo is None else f"{self.lo:g} {'<' if self.lo_open else '<='} "
        hi = "" if self.hi is None else f" <= {self.hi:g}"
        return f"{lo}{self.name}{hi}" if (lo or hi) else ""


@dataclass(frozen=True)
class KindSpec:
    """A fault kind: where it acts, what it targets, its parameters, and what it does physically.

    ``one_of``: groups of parameters of which exactly one group must be given (e.g. every_s or probability).
    """

    name: str
    where: str
    target: str
    doc: str
    params: tuple[Param, ...] = ()
    one_of: tuple[tuple[str, ...], ...] = ()

    def param(self, name: str) -> Param:
        return next(p for p in self.params if p.name == name)


_UNIT = "sensor unit"
_P1 = dict(lo=0.0, hi=1.0, lo_open=True)


def _prob(default=None, doc="probability per frame"):
    return Param("probability", float, default, unit="", doc=doc, **_P1)


KINDS: dict[str, KindSpec] = {k.name: k for k in (
    # valves (plant inputs valve_stuck / valve_extra_delay)
    KindSpec("valve_stuck_closed", "plant", "valve",
             "the poppet stays closed (opening 0) whatever the coil current or shaft-angle window commands"),
    KindSpec("valve_stuck_open", "plant", "valve",
             "the poppet stays fully open (opening 1): flow at every pressure difference; the plant's relief "
             "valves bound the pressures"),
    KindSpec("valve_slow", "plant", "valve", "every switching (opening and closing) starts later by extra_delay_ms "
             "(contaminated or worn valve)",
             (Param("extra_delay_ms", float, None, 0.0, 1000.0, True, "ms", "added to the switching delay"),)),
    # the valve driver stage (plant_rt.coil_drive)
    KindSpec("coil_no_boost", "board", "dvs_valve", "the driver gives the 12 V hold only: the current stays "
             "below the pull-in current and the valve never opens"),
    KindSpec("coil_hold_lost", "board", "dvs_valve", "the driver gives the 48 V boost, then nothing: the valve "
             "opens, then drops out once the current falls below the drop-out current"),
    # sensors (plant_rt.sensors.SensorBoard)
    KindSpec("sensor_bias", "sensor", "sensor", "measurand + bias, before the sensor's own dynamics",
             (Param("bias", float, None, unit=_UNIT, doc="offset added to the measurand"),)),
    KindSpec("sensor_gain", "sensor", "sensor", "gain x measurand (encoders: gain x travel since the board started)",
             (Param("gain", float, None, -100.0, 100.0, unit="1", doc="factor on the measurand"),)),
    KindSpec("sensor_noise", "sensor", "sensor", "extra Gaussian noise on the sensor output, every sample",
             (Param("sigma", float, None, 0.0, None, True, _UNIT, "standard deviation"),)),
    KindSpec("sensor_stuck", "sensor", "sensor", "the output freezes at its value when the fault starts (a counter "
             "stops counting; the counts it misses are lost)"),
    KindSpec("sensor_dropout", "sensor", "sensor",
             "no signal: a voltage or current channel reads 0 at the converter (0...10 V transducer: 0 V = code "
             "of 0 bar gauge; a 4...20 mA one would read 0 mA, below range), an open PT100 reads full scale, "
             "a counter input (encoder, flow meter, speed pick-up) freezes its count and loses the counts"),
    KindSpec("sensor_spike", "sensor", "sensor", "a one-sample spike of amplitude on the output (interference), "
             "every every_s from the start or with a probability per sample",
             (Param("amplitude", float, None, unit=_UNIT, doc="added for one sample"),
              Param("every_s", float, None, 0.0, None, True, "s", "period of the spikes, the first at the start"),
              _prob(doc="probability per 1 ms sample")),
             one_of=(("every_s",), ("probability",))),
    KindSpec("sensor_drift", "sensor", "sensor", "an offset growing at rate per second from the start of the fault",
             (Param("rate", float, None, unit=_UNIT + " per s", doc="drift rate"),)),
    KindSpec("encoder_missed_counts", "sensor", "counter", "each count edge is lost with the probability (noise on "
             "the line, an edge rate above the input's limit); what is lost stays lost",
             (_prob(doc="probability that a count edge is missed"),)),
    # the bus (hil.can.netem)
    KindSpec("can_drop", "bus", "can", "each frame of the message is lost with the probability",
             (_prob(1.0),)),
    KindSpec("can_burst_loss", "bus", "can", "every frame of the message is lost for burst_s (or for the next "
             "frames frames) from the start, and again every every_s",
             (Param("burst_s", float, None, 0.0, None, True, "s", "length of a burst"),
              Param("frames", int, None, 1, None, False, "", "frames lost per burst"),
              Param("every_s", float, 0.0, 0.0, None, False, "s", "burst period; 0: one burst")),
             one_of=(("burst_s",), ("frames",))),
    KindSpec("can_delay", "bus", "can", "each frame is held for delay_ms +- jitter_ms (uniform); order is kept",
             (Param("delay_ms", float, None, 0.0, 10000.0, True, "ms", "mean delay"),
              Param("jitter_ms", float, 0.0, 0.0, 10000.0, False, "ms",
                    "half-width of the uniform jitter, <= delay_ms"))),
    KindSpec("can_duplicate", "bus", "can", "each frame is sent twice with the probability (the copy right after)",
             (_prob(1.0),)),
    KindSpec("can_reorder", "bus", "can", "with the probability a frame is held back and sent after the next gap "
             "frames of the same message (or when the fault ends)",
             (_prob(), Param("gap", int, 1, 1, 1000, False, "frames", "later frames that overtake it"))),
    KindSpec("can_corrupt", "bus", "can", "with the probability, one bit flipped in each of bytes random payload "
             "bytes before the CRC is computed (a faulty transmitter): the receiver's checks must catch it",
             (_prob(1.0), Param("bytes", int, 1, 1, 64, False, "", "bytes with a flipped bit"))),
    # controller host timing (TimingFaults)
    KindSpec("timing_jitter", "timing", "loop", "each step starts late by |N(0, sigma_us)| (scheduling jitter; "
             "realtime runner)",
             (Param("sigma_us", float, None, 0.0, 1e6, True, "us", "standard deviation of the start time"),)),
    KindSpec("late_step", "timing", "loop", "the first step at or after at_s (and every every_s) starts late_ms late "
             "(realtime runner)",
             (Param("late_ms", float, None, 0.0, 10000.0, True, "ms", "lateness"),
              Param("every_s", float, 0.0, 0.0, None, False, "s", "repeat period; 0: once"))),
    KindSpec("skipped_step", "timing", "loop", "the next count steps at or after at_s (and every every_s) do not "
             "run; the board holds the last commands (lockstep runner)",
             (Param("count", int, 1, 1, 100000, False, "steps", "consecutive steps skipped"),
              Param("every_s", float, 0.0, 0.0, None, False, "s", "repeat period; 0: once"))),
    # plant events
    KindSpec("load_change", "plant", "load", "the tip load becomes mass_kg (a load dropped or picked up); "
             "until_s restores the load before the fault",
             (Param("mass_kg", float, None, 0.0, 300.0, False, "kg", "new tip load"),)),
    KindSpec("line_leak", "plant", "line", "a leak from the supply line to tank, Q = conductance x (p_line - p_tank) "
             "(common supply: both names are the one line)",
             (Param("conductance_m3_s_Pa", float, None, 0.0, 1e-8, True, "m^3/(s Pa)", "leak conductance"),
              Param("flow_l_min", float, None, 0.0, 1000.0, True, "l/min", "leak flow at at_Pa"),
              Param("at_Pa", float, None, 0.0, 50e6, True, "Pa", "line-to-tank pressure of flow_l_min")),
             one_of=(("conductance_m3_s_Pa",), ("flow_l_min", "at_Pa"))),
    KindSpec("tank_pressure", "plant", "tank", "the tank line's gauge pressure becomes gauge_Pa (the tank notch "
             "parameter set stays the one chosen at start)",
             (Param("gauge_Pa", float, None, 0.0, 5e6, False, "Pa", "tank line gauge pressure"),)),
)}


def leak_conductance(params: Mapping[str, float]) -> float:
    """Conductance [m^3/(s Pa)] of a line_leak fault's parameters (given, or flow_l_min at at_Pa)."""
    if params.get("conductance_m3_s_Pa") is not None:
        return float(params["conductance_m3_s_Pa"])
    return float(params["flow_l_min"]) / 60000.0 / float(params["at_Pa"])


# ---- faults ------------------------------------------------------------------------------------------------
def _num(x: float) -> str:
    """Shortest text that reads back as the same number."""
    return repr(x) if isinstance(x, int) or float(f"{x:g}") != x else f"{x:g}"


@dataclass(frozen=True)
class Fault:
    """One scheduled fault: active for at_s <= t < until_s (None: to the end); params checked and completed."""

    kind: str
    target: str
    at_s: float
    until_s: float | None = None
    params: Mapping[str, Any] = field(default_factory=dict)
    index: int = 0

    @property
    def spec(self) -> KindSpec:
        return KINDS[self.kind]

    @property
    def where(self) -> str:
        return KINDS[self.kind].where

    def active(self, t: float) -> bool:
        return t >= self.at_s - T_EPS and (self.until_s is None or t < self.until_s - T_EPS)

    def to_table(self) -> dict:
        """The fault as a scenario ``[[faults]]`` table (``parse`` reads it back)."""
        table = {"kind": self.kind, "target": self.target, "at_s": self.at_s}
        if self.until_s is not None:
            table["until_s"] = self.until_s
        return {**table, **self.params}

    def __str__(self) -> str:
        """The fault as ``--fault`` text (``parse_cli`` reads it back)."""
        text = f"{self.kind}:{self.target}@{_num(self.at_s)}"
        if self.until_s is not None:
            text += f"-{_num(self.until_s)}"
        return text + "".join(f",{k}={_num(v)}" for k, v in self.params.items())


@dataclass(frozen=True)
class FaultEvent:
    """A fault's start or end as it took effect, for the '/events' channel (``fault_start``/``fault_end``)."""

    kind: str
    target: str
    edge: str               # "start" | "end"
    t: float                # run time it took effect [s]
    details: Mapping[str, Any] = field(default_factory=dict)
    index: int = 0

    @property
    def event_kind(self) -> str:
        return f"fault_{self.edge}"

    @property
    def t_ns(self) -> int:
        return int(round(self.t * 1e9))

    def fields(self) -> dict:
        """Fields for ``Recorder.event(ev.event_kind, ev.t_ns, **ev.fields())``."""
        return {"fault": self.kind, "target": self.target, "index": self.index, "where": KINDS[self.kind].where,
                "details": dict(self.details)}


_INDEX = re.compile(r"\[(\d+)\]$")
_RESERVED = ("kind", "target", "at_s", "until_s")


def _time(value: Any, path: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise FaultError(f"{path}: must be a time in seconds (a number); got {value!r}")
    if value < 0.0:
        raise FaultError(f"{path}: must be >= 0 s; got {value!r}")
    return float(value)


def _value(p: Param, value: Any, path: str) -> Any:
    if p.type is int:
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise FaultError(f"{path}: must be an integer; got {value!r}")
    else:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise FaultError(f"{path}: must be a finite number; got {value!r}")
        value = float(value)
    low_bad = p.lo is not None and (value <= p.lo if p.lo_open else value < p.lo)
    if low_bad or (p.hi is not None and value > p.hi):
        unit = f" {p.unit}" if p.unit and p.unit != _UNIT else ""
        raise FaultError(f"{path}: must be within {p.range_text()}{unit}; got {value!r}")
    return value


def parse(table: Mapping[str, Any], where: str = "faults[0]", index: int | None = None, sep: str = ".") -> Fault:
    """Check one fault table (``kind``, ``target``, ``at_s``, ``until_s``, parameters) and return the ``Fault``.

    ``where`` is the field path used in the messages (``faults[2]`` -> ``faults[2].target: ...``), joined to
    the field by ``sep``; ``index`` defaults to the ``[n]`` of ``where``.
    """
    if not isinstance(table, Mapping):
        raise FaultError(f"{where}: a fault must be a table (kind, target, at_s, ...); got {table!r}")
    if index is None:
        m = _INDEX.search(where)
        index = int(m.group(1)) if m else 0
    kind = table.get("kind")
    if kind is None:
        raise FaultError(f"{where}{sep}kind: missing; kinds: {', '.join(KINDS)}")
    if not isinstance(kind, str) or kind not in KINDS:
        raise FaultError(f"{where}{sep}kind: unknown fault kind {kind!r}{did_you_mean(kind, KINDS)}; "
                         f"kinds: {', '.join(KINDS)}")
    spec = KINDS[kind]
    tk = TARGET_KINDS[spec.target]
    rest = dict(table)
    raw_target = rest.get("target")
    if raw_target is None and spec.target == "line" and "line" in rest:
        raw_target = rest.pop("line")
    if raw_target is None:
        raw_target = tk.default
    if raw_target is None:
        raise FaultError(f"{where}{sep}target: missing; {kind} acts on a {tk.noun}: {_form(tk)}")
    target = resolve_target(spec.target, raw_target, f"{where}{sep}target")
    if "at_s" not in rest:
        raise FaultError(f"{where}{sep}at_s: missing (when the fault starts, s)")
    at_s = _time(rest["at_s"], f"{where}{sep}at_s")
    until_s = rest.get("until_s")
    if until_s is not None:
        until_s = _time(until_s, f"{where}{sep}until_s")
        if until_s <= at_s:
            raise FaultError(f"{where}{sep}until_s: must be after at_s = {at_s:g} s; got {until_s:g}")
    names = [p.name for p in spec.params]
    params: dict[str, Any] = {}
    for key in rest:
        if key in _RESERVED:
            continue
        if key not in names:
            have = f"parameters: {', '.join(names)}" if names else "it has no parameters"
            raise FaultError(f"{where}{sep}{key}: not a parameter of {kind}; {have}{did_you_mean(key, names)}")
    grouped = {n for g in spec.one_of for n in g}
    for p in spec.params:
        path = f"{where}{sep}{p.name}"
        if p.name in rest:
            params[p.name] = _value(p, rest[p.name], path)
        elif p.default is not None:
            params[p.name] = p.default
        elif p.name not in grouped:
            raise FaultError(f"{path}: missing; {kind} needs it ({p.doc}{', ' + p.unit if p.unit else ''})")
    if spec.one_of:
        given = [g for g in spec.one_of if any(n in rest for n in g)]
        options = " or ".join("+".join(g) for g in spec.one_of)
        if len(given) != 1:
            raise FaultError(f"{where}: {kind} needs exactly one of {options}; got "
                             f"{', '.join('+'.join(g) for g in given) or 'none'}")
        missing = [n for n in given[0] if n not in rest]
        if missing:
            raise FaultError(f"{where}{sep}{missing[0]}: missing; {kind} needs {'+'.join(given[0])} together")
    if spec.target == "sensor":
        _check_sensor_magnitudes(spec, target, params, where, sep)
    if kind == "can_delay" and params["jitter_ms"] > params["delay_ms"]:
        raise FaultError(f"{where}{sep}jitter_ms: must be <= delay_ms = {params['delay_ms']:g} ms; "
                         f"got {params['jitter_ms']:g}")
    return Fault(kind, target, at_s, until_s, params, index)


def _check_sensor_magnitudes(spec: KindSpec, target: str, params: dict, where: str, sep: str) -> None:
    """A bias, noise, spike or drift beyond ``SENSOR_FAULT_LIMITS`` of the target's measurand is refused."""
    unit = _cat.SENSOR_UNITS[target].split(" (", 1)[0]
    limit = SENSOR_FAULT_LIMITS[unit]
    for p in spec.params:
        if p.unit.startswith(_UNIT) and p.name in params and abs(params[p.name]) > limit:
            per = " per s" if p.unit.endswith("per s") else ""
            raise FaultError(f"{where}{sep}{p.name}: must be within +-{limit:g} {unit}{per} for {target} (beyond "
                             f"it every transducer clips); got {params[p.name]!r}")


def check_in_run(faults: Iterable[Fault], duration_s: float, where: str = "faults") -> None:
    """A fault that starts at or after the end of the run would never act: ``FaultError`` naming it."""
    for f in faults:
        if f.at_s >= duration_s - T_EPS:
            raise FaultError(f"{where}[{f.index}].at_s: {f.at_s:g} s is not inside the run (0 .. {duration_s:g} s): "
                             f"{f.kind} would never act")


def validate(table: Mapping[str, Any], where: str) -> None:
    """The scenario loader's hook: raise ``FaultError`` if the fault table at ``where`` is not valid."""
    parse(table, where)


_NUM = r"(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_CLI = re.compile(rf"^(?P<kind>[A-Za-z_][A-Za-z0-9_]*)(?::(?P<target>[^@]+))?@(?P<at>{_NUM})(?:-(?P<until>{_NUM}))?"
                  r"(?P<params>(?:,.*)?)$")


def _cli_value(text: str) -> Any:
    text = text.strip()
    for conv in (int, float):
        try:
            return conv(text, 0) if conv is int else conv(text)
        except ValueError:
            pass
    return text


def parse_cli(text: str, index: int = 0, where: str | None = None) -> Fault:
    """Parse ``KIND[:TARGET]@AT[-UNTIL][,NAME=VALUE...]`` (the module doc) into a checked ``Fault``."""
    where = where or f"--fault {text!r}"
    sep = ": "
    m = _CLI.match(text.strip())
    if not m:
        raise FaultError(f"{where}: expected KIND[:TARGET]@AT[-UNTIL][,NAME=VALUE...], "
                         "e.g. valve_stuck_closed:lift.PA.3@2.0-5.0")
    table: dict[str, Any] = {"kind": m["kind"]}
    if m["target"] is not None:
        table["target"] = m["target"].strip()
    table["at_s"] = float(m["at"])
    if m["until"] is not None:
        table["until_s"] = float(m["until"])
    for item in filter(None, (s.strip() for s in m["params"].split(","))):
        if "=" not in item:
            raise FaultError(f"{where}: parameter {item!r} must be NAME=VALUE")
        key, raw = (s.strip() for s in item.split("=", 1))
        if key in _RESERVED:
            raise FaultError(f"{where}: {key} goes in the KIND:TARGET@AT-UNTIL part, not as a parameter")
        table[key] = _cli_value(raw)
    return parse(table, where, index, sep)


def parse_all(tables: Iterable[Mapping[str, Any]] = (), cli: Iterable[str] = (), where: str = "faults") -> list[Fault]:
    """A scenario's ``[[faults]]`` tables then the ``--fault`` texts, indexed in that order."""
    out = [parse(t, f"{where}[{i}]", i) for i, t in enumerate(tables)]
    for text in cli:
        out.append(parse_cli(text, len(out)))
    return out


def describe_kinds() -> str:
    """The ``hil faults`` text: each kind, where it acts, its target, its parameters with defaults."""
    lines = ["Fault kinds. Scenario: [[faults]] kind, target, at_s, until_s (optional), parameters.",
             "Command line: --fault KIND[:TARGET]@AT[-UNTIL][,NAME=VALUE...]  e.g. valve_slow:lift.PA.3@2-5,"
             "extra_delay_ms=20", ""]
    for k in KINDS.values():
        tk = TARGET_KINDS[k.target]
        default = f" (default {tk.default})" if tk.default else ""
        lines.append(f"{k.name}  [{k.where}]  target: {tk.noun}{default}")
        lines.append(f"    {k.doc}")
        for p in k.params:
            need = ("one of " + " | ".join("+".join(g) for g in k.one_of)) if any(p.name in g for g in k.one_of) \
                else ("required" if p.default is None else f"default {_num(p.default)}")
            rng = p.range_text()
            unit = f" [{p.unit}]" if p.unit else ""
            lines.append(f"    {p.name}{unit}: {p.doc}; {need}{'; ' + rng if rng else ''}")
    lines += ["", "Targets:"]
    for tk in TARGET_KINDS.values():
        lines.append(f"  {tk.noun}: {_form(tk)}")
    lines += ["", "Sensor units (bias, noise sigma, spike amplitude, drift rate per s):"]
    lines += [f"  {n}: {u}" for n, u in _cat.SENSOR_UNITS.items() if not n.startswith("coil.")]
    lines.append("  coil.*: A (coil current)")
    return "\n".join(lines)


# ---- schedule and timing faults ----------------------------------------------------------------------------
class Schedule:
    """Which faults start and end as run time passes (each once, in time order)."""

    def __init__(self, faults: Iterable[Fault]):
        self._pending = sorted(faults, key=lambda f: (f.at_s, f.index))
        self._active: list[Fault] = []
        self.started_at: dict[int, float] = {}

    def update(self, t: float) -> tuple[list[Fault], list[Fault]]:
        """(started, ended) since the last update, for time ``t``; a fault may do both in one update."""
        started = []
        while self._pending and self._pending[0].at_s - T_EPS <= t:
            f = self._pending.pop(0)
            started.append(f)
            self._active.append(f)
            self.started_at[f.index] = t
        ended = [f for f in self._active if f.until_s is not None and t >= f.until_s - T_EPS]
        if ended:
            self._active = [f for f in self._active if f not in ended]
        self._active.sort(key=lambda f: f.index)
        return started, ended

    @property
    def active(self) -> list[Fault]:
        return list(self._active)

    def add(self, fault: Fault) -> None:
        """A fault given during the run (hil/live): it starts at the first update at or after its at_s."""
        self._pending.append(fault)
        self._pending.sort(key=lambda f: (f.at_s, f.index))


def fault_rng(seed: int, fault: Fault) -> np.random.Generator:
    """The random stream of one fault: depends on the run's seed and the fault's index only."""
    return np.random.default_rng(np.random.SeedSequence([int(seed), 0xFA17, int(fault.index)]))


class TimingFaults:
    """Controller-host timing faults of one loop (``motion`` or ``io``), asked by the runner before each step.

    ``skip_step(t)``: the step due at ``t`` does not run (skipped_step). ``delay_s(t)``: how late it starts
    (timing_jitter + late_step). Both may be called for the same step, in any order; ``take_events()`` drains
    the start/end events.
    """

    def __init__(self, faults: Iterable[Fault], seed: int = 0, loop: str = "motion"):
        if loop not in LOOP_NAMES:
            raise FaultError(f"unknown controller loop {loop!r}; loops: {', '.join(LOOP_NAMES)}")
        self.faults = [f for f in faults if f.where == "timing" and f.target == loop]
        self.loop = loop
        self._schedule = Schedule(self.faults)
        self._rng = {f.index: fault_rng(seed, f) for f in self.faults}
        self._next: dict[int, float] = {}          # next due time of a late or skipped step
        self._left: dict[int, int] = {}            # steps still to skip of the current skip
        self.counts = {f.index: 0 for f in self.faults}
        self._events: list[FaultEvent] = []
        self._t: float | None = None
        self._now = (False, 0.0)

    def _step(self, t: float) -> tuple[bool, float]:
        if t == self._t:
            return self._now
        self._t = t
        started, ended = self._schedule.update(t)
        for f in started:
            self._next[f.index] = f.at_s
            self._events.append(FaultEvent(f.kind, f.target, "start", t, dict(f.params), f.index))
        skip, delay = False, 0.0
        for f in self._schedule.active:
            p, i = f.params, f.index
            if f.kind == "timing_jitter":
                delay += abs(float(self._rng[i].normal(0.0, p["sigma_us"] * 1e-6)))
                self.counts[i] += 1
            elif i in self._next and t >= self._next[i] - T_EPS:
                if f.kind == "late_step":
                    delay += p["late_ms"] * 1e-3
                    self.counts[i] += 1
                    self._advance(i, p, t)
                elif f.kind == "skipped_step":
                    self._left[i] = self._left.get(i, 0) or p["count"]
                    skip = True
                    self.counts[i] += 1
                    self._left[i] -= 1
                    if self._left[i] == 0:
                        self._advance(i, p, t)
        for f in ended:
            self._events.append(FaultEvent(f.kind, f.target, "end", t, {"steps": self.counts[f.index]}, f.index))
        self._now = (skip, delay)
        return self._now

    def _advance(self, i: int, p: Mapping[str, Any], t: float) -> None:
        every = p["every_s"]
        if every <= 0.0:
            self._next.pop(i)
            return
        nxt = self._next[i]
        while nxt <= t + T_EPS:
            nxt += every
        self._next[i] = nxt

    def skip_step(self, t: float) -> bool:
        return self._step(t)[0]

    def delay_s(self, t: float) -> float:
        return self._step(t)[1]

    def take_events(self) -> list[FaultEvent]:
        ev, self._events = self._events, []
        return ev

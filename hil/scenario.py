"""Scenario files for ``hil run SCENARIO``: what machine, which reference, which load, how the bench runs.

A scenario is a TOML file (schema below; the built-ins are ``hil/scenarios/*.toml``). Every field has the
default of the built-in ``circle``; a file may ``extends`` a built-in name or a path (relative to itself),
deep-merged with this file winning (tables merge, lists such as ``faults`` are replaced), and ``--set
SECTION.FIELD=VALUE`` strings come last. Each layer is checked on its own, so an error names the file or
the ``--set`` it comes from, the field path and what is allowed.

    description = "..."        extends = "circle"
    [system]     valves, supply, controller   (controller: a registered name, package.module:Name or fmu:PATH,
                 controllers.registry; valves follow a controller set in a later layer than them)
    [controller] the controller's parameters, checked against its schema (those set in a layer before the
                 one that names another controller are left out: they were that one's)
    [trajectory] kind, direction, speed, period_s, hold_s, point, actuator, step_mm, t_step_s,
                 stroke_mm, velocity_mm_s, ramp_s
    [load]       mass_kg
    [run]        seed, time, duration_s, motion_dt_s
    [plant]      tank_gauge_Pa
    [bench]      watchdog_ms, heartbeat_ms, frame_timeout_s
    [params]     dotted overrides of machine/data ("mbc.dp.target_Pa" = 1.6e6); or params = "FILE" / ["FILE", ...]:
                 parameter overlay files (machine.params.read_overlay, e.g. from hil calibrate), relative to
                 the file, applied right after it
    [[faults]]   kind, target, at_s, until_s, ... (plain tables; kinds are checked by a caller's hook)
    [[checks]]   name, metric | signal + reduce (+ from_s, to_s, from_fault), max, min (hil.verdict)
"""

from __future__ import annotations

import copy
import functools
import json
import math
import os
import re
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable, Sequence

from controllers import registry
from controllers.base import ControllerError
from controllers.trajectory import DIRECTIONS, SPEEDS, Circle, Kinematics, Steps, Trapezoid
from hil import verdict
from hil.lockstep import RunSpec
from machine import faults, params
from machine.catalogue import ACTUATORS, SUPPLY_TYPES, VALVE_TYPES
from machine.params import did_you_mean

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

DEFAULT = "circle"
MOTION_DTS = (0.02, 0.04)       # thesis 5.3: motion control every 20 ms (simulation) or 40 ms (measurements)
MOTION_WORKERS = ("process", "thread")     # realtime: where the controller's slower tasks run (controllers.base.SlowTask)
TIME_MODES = ("lockstep", "realtime")
COMMAND_DELAYS = (0, 1)         # I/O periods between a sensor sample and the commands computed from it acting
KINDS = ("circle", "steps", "trapezoid")
TOP_FIELDS = ("description", "extends")
FAULT_FIELDS = ("kind", "target", "at_s", "until_s")
STEPS_SETTLE_S = 3.0            # a steps run lasts until this long after the step (the 4 s of Steps' default)
MAX_DURATION_S = 3600.0         # the longest run (one hour of machine time: a recording of ~3 GB)
MAX_TANK_GAUGE_PA = 5.0e6       # the tank line's pressure at most: its return filter and coolers are rated for it

FaultHook = Callable[[dict, str], None]


class ScenarioError(params.ParameterError):
    """A scenario file, extends chain or --set that is not valid; the message names where and what."""


class _Invalid(Exception):
    """A field value that a checker refuses (message without the field path)."""


# ---------------------------------------------------------------------------------------------- schema
def _choice(options: Sequence[Any]) -> Callable[[Any], Any]:
    numeric = all(isinstance(o, (int, float)) and not isinstance(o, bool) for o in options)

    def check(v):
        if numeric and isinstance(v, (int, float)) and not isinstance(v, bool):
            for o in options:
                if math.isclose(v, o, rel_tol=1e-9):
                    return o
        elif not numeric and isinstance(v, str) and v in options:
            return v
        raise _Invalid(f"must be one of {', '.join(map(str, options))}; got {v!r}{did_you_mean(v, options)}")
    return check


def _number(lo: float | None = None, hi: float | None = None, lo_open: bool = False,
            nonzero: bool = False) -> Callable[[Any], float]:
    if lo is not None and hi is not None:
        what = f"a number > {lo:g} and <= {hi:g}" if lo_open else f"a number in {lo:g}..{hi:g}"
    elif lo is not None:
        what = f"a number {'>' if lo_open else '>='} {lo:g}"
    else:
        what = "a non-zero number" if nonzero else "a number"

    def check(v):
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (lo is None or (v > lo if lo_open else v >= lo)) and (hi is None or v <= hi)
        if not ok or (nonzero and v == 0):
            raise _Invalid(f"must be {what}, got {v!r}")
        return float(v)
    return check


def _integer(lo: int) -> Callable[[Any], int]:
    def check(v):
        if not isinstance(v, int) or isinstance(v, bool) or v < lo:
            raise _Invalid(f"must be an integer >= {lo}, got {v!r}")
        return v
    return check


def _text(v):
    if not isinstance(v, str):
        raise _Invalid(f"must be a string, got {v!r}")
    return v


def _controller(v):
    """A name ``controllers.registry`` resolves (the controller's module is imported later, at resolution)."""
    try:
        registry.resolve(v)
    except ControllerError as e:
        raise _Invalid(str(e)) from None
    return v


@dataclass(frozen=True)
class _Field:
    check: Callable[[Any], Any]
    optional: bool = False      # no default: None unless set


@functools.cache
def _schema() -> dict[str, dict[str, _Field]]:
    """The sections and their fields, in file order."""

    points = tuple(k[:-2] for k in params.load()["boom"]["test_points"] if k.endswith("_m"))
    seconds = _number(0.0, MAX_DURATION_S)
    return {
        "system": {"valves": _Field(_choice(VALVE_TYPES)), "supply": _Field(_choice(SUPPLY_TYPES)),
                   "controller": _Field(_controller)},
        "trajectory": {"kind": _Field(_choice(KINDS)), "direction": _Field(_choice(DIRECTIONS)),
                       "speed": _Field(_choice(SPEEDS)),
                       "period_s": _Field(_number(0.0, MAX_DURATION_S, lo_open=True), optional=True),
                       "hold_s": _Field(seconds), "point": _Field(_choice(points)),
                       "actuator": _Field(_choice(ACTUATORS)), "step_mm": _Field(_number(-1000.0, 1000.0)),
                       "t_step_s": _Field(seconds), "stroke_mm": _Field(_number(-1000.0, 1000.0, nonzero=True)),
                       "velocity_mm_s": _Field(_number(0.0, 1000.0, lo_open=True)),
                       "ramp_s": _Field(_number(0.0, 60.0, lo_open=True))},
        "load": {"mass_kg": _Field(_number(0.0, 300.0))},
        "run": {"seed": _Field(_integer(0)), "time": _Field(_choice(TIME_MODES)),
                "duration_s": _Field(_number(0.0, MAX_DURATION_S, lo_open=True), optional=True),
                "motion_dt_s": _Field(_choice(MOTION_DTS)),
                "command_delay_periods": _Field(_choice(COMMAND_DELAYS))},
        "plant": {"tank_gauge_Pa": _Field(_number(0.0, MAX_TANK_GAUGE_PA), optional=True)},
        "bench": {"watchdog_ms": _Field(_number(2.0, 10000.0)), "heartbeat_ms": _Field(_number(1.0, 10000.0)),
                  "frame_timeout_s": _Field(_number(0.05, 600.0)), "motion_worker": _Field(_choice(MOTION_WORKERS))},
    }


def _sections() -> tuple[str, ...]:
    return (*_schema(), "controller", "params", "faults", "checks")


# ---------------------------------------------------------------------------------------------- sources
def _builtin_dir():
    return resources.files("hil").joinpath("scenarios")


def builtin_names() -> list[str]:
    """Names of the built-in scenarios (``hil/scenarios/NAME.toml``)."""
    return sorted(f.name[:-5] for f in _builtin_dir().iterdir() if f.name.endswith(".toml"))


def list_builtin() -> list[tuple[str, str]]:
    """(name, description) of every built-in, for ``hil scenarios``."""
    return [(name, load(name).data["description"]) for name in builtin_names()]


@dataclass(frozen=True)
class _Source:
    """A scenario file: a built-in (``builtin`` name) or a path; ``key`` identifies it for cycle checks."""

    builtin: str | None = None
    path: Path | None = None

    @property
    def key(self) -> str:
        return f"builtin:{self.builtin}" if self.builtin else str(self.path.resolve())

    @property
    def label(self) -> str:
        return f"{self.builtin} (built-in)" if self.builtin else str(self.path)

    @property
    def prefix(self) -> str:
        return f"scenario {self.label}: "

    def read(self) -> dict:
        if self.builtin:
            raw = _builtin_dir().joinpath(f"{self.builtin}.toml").read_bytes()
        else:
            try:
                raw = self.path.read_bytes()
            except OSError as e:
                raise ScenarioError(f"{self.prefix}cannot read: {e.strerror or e}") from None
        try:
            text = raw.decode("utf-8")
        except UnicodeDecodeError as e:
            raise ScenarioError(f"{self.prefix}not UTF-8 text (byte {e.start}: {raw[e.start:e.start + 1]!r}); "
                                f"TOML files are UTF-8") from None
        try:
            return tomllib.loads(text)
        except tomllib.TOMLDecodeError as e:
            raise ScenarioError(f"{self.prefix}TOML syntax error: {e}") from None
        except RecursionError:
            raise ScenarioError(f"{self.prefix}tables or arrays nested too deep to read") from None

    def resolve(self, ref: str) -> "_Source":
        """The scenario that ``extends = ref`` names: a built-in name, else a path relative to this file."""
        if _looks_like_path(ref):
            base = Path(str(_builtin_dir())) if self.builtin else self.path.parent
            path = base / ref
            if not path.is_file():
                raise ScenarioError(f"{self.prefix}extends: no such file {ref!r} (looked for {path})")
            return _Source(path=path)
        names = builtin_names()
        if ref not in names:
            raise ScenarioError(f"{self.prefix}extends: no built-in scenario {ref!r}; built-ins: "
                                f"{', '.join(names)}{did_you_mean(ref, names)}")
        return _Source(builtin=ref)


def _looks_like_path(ref: str) -> bool:
    return ref.endswith(".toml") or "/" in ref or os.sep in ref


def _source_of(source: str | os.PathLike) -> _Source:
    if not isinstance(source, str):
        return _Source(path=Path(source))
    if source in builtin_names():
        return _Source(builtin=source)
    if _looks_like_path(source) or Path(source).is_file():
        path = Path(source)
        if not path.is_file():
            raise ScenarioError(f"scenario {source}: no such file")
        return _Source(path=path)
    names = builtin_names()
    raise ScenarioError(f"unknown scenario {source!r}: not a built-in and not a .toml file; built-ins: "
                        f"{', '.join(names)}{did_you_mean(source, names)}")


# ---------------------------------------------------------------------------------------------- layers
@dataclass
class _Layer:
    """One file's or one --set's checked values; ``prefix`` starts the messages of errors it causes."""

    prefix: str
    data: dict


def _check_plain(value: Any, path: str) -> Any:
    """Refuse TOML dates and times: a scenario holds strings, numbers, booleans, arrays and tables."""
    if isinstance(value, dict):
        return {k: _check_plain(v, f"{path}.{k}") for k, v in value.items()}
    if isinstance(value, list):
        return [_check_plain(v, f"{path}[{i}]") for i, v in enumerate(value)]
    if not isinstance(value, (str, bool, int, float)):
        raise _Invalid(f"{path}: must be a string, number, boolean, array or table, got {value!r}")
    return value


def _check_fault(fault: Any, path: str) -> dict:
    if not isinstance(fault, dict):
        raise _Invalid(f"{path}: must be a table with kind, target, at_s (and optional until_s), got {fault!r}")
    for name in ("kind", "target", "at_s"):
        if name not in fault:
            raise _Invalid(f"{path}: missing {name}; a fault needs kind (str), target (str), at_s (number >= 0)")
    out = _check_plain(fault, path)
    for name in ("kind", "target"):
        if not isinstance(out[name], str) or not out[name]:
            raise _Invalid(f"{path}.{name}: must be a non-empty string, got {out[name]!r}")
    try:
        out["at_s"] = _number(0.0)(out["at_s"])
    except _Invalid as e:
        raise _Invalid(f"{path}.at_s: {e}") from None
    if "until_s" in out:
        until = out["until_s"]
        if not (isinstance(until, (int, float)) and not isinstance(until, bool) and until > out["at_s"]):
            raise _Invalid(f"{path}.until_s: must be a number > at_s ({out['at_s']:g}), got {until!r}")
        out["until_s"] = float(until)
    return out


def _check_layer(raw: dict, prefix: str) -> _Layer:
    """Check one layer's sections and fields (not yet the cross-field rules) and normalise its values."""
    schema = _schema()
    sections = _sections()
    out: dict = {}
    try:
        for key, value in raw.items():
            if key in TOP_FIELDS:
                out[key] = _check_field(key, value, _text)
            elif key in schema:
                if not isinstance(value, dict):
                    raise _Invalid(f"{key}: must be a table [{key}], got {value!r}")
                fields = schema[key]
                sec = out[key] = {}
                for name, v in value.items():
                    if name not in fields:
                        raise _Invalid(f"{key}.{name}: unknown field; fields of [{key}]: {', '.join(fields)}"
                                       f"{did_you_mean(name, list(fields))}")
                    sec[name] = _check_field(f"{key}.{name}", v, fields[name].check)
            elif key == "controller":
                if not isinstance(value, dict):
                    raise _Invalid(f"controller: must be a table [controller] of the controller's parameters, "
                                   f"got {value!r}")
                out[key] = _check_plain(value, "controller")
            elif key == "params":
                if not isinstance(value, dict):
                    raise _Invalid(f"params: must be a table of dotted parameter keys, got {value!r}")
                try:
                    flat = params.flatten(value)
                except params.ParameterError as e:
                    raise _Invalid(f"params: {e}") from None
                out[key] = _check_plain(flat, "params")
            elif key == "faults":
                if not isinstance(value, list):
                    raise _Invalid(f"faults: must be an array of tables ([[faults]]), got {value!r}")
                out[key] = [_check_fault(f, f"faults[{i}]") for i, f in enumerate(value)]
            elif key == "checks":
                try:
                    out[key] = verdict.check_tables(_check_plain(value, "checks"))
                except verdict.CheckError as e:
                    raise _Invalid(str(e)) from None
            elif isinstance(value, dict):
                raise _Invalid(f"[{key}]: unknown section; sections: {', '.join(sections)}"
                               f"{did_you_mean(key, sections)}")
            else:
                raise _Invalid(f"{key}: unknown field; top-level fields: {', '.join(TOP_FIELDS)}; sections: "
                               f"{', '.join(sections)}{did_you_mean(key, TOP_FIELDS + sections)}")
    except _Invalid as e:
        raise ScenarioError(f"{prefix}{e}") from None
    return _Layer(prefix, out)


def _check_field(path: str, value: Any, check: Callable[[Any], Any]) -> Any:
    try:
        return check(value)
    except _Invalid as e:
        raise _Invalid(f"{path}: {e}") from None


def _parse_value(raw: str) -> Any:
    """A --set value: a TOML value when it parses as one (numbers, booleans, quoted strings, arrays)."""
    if "\n" not in raw:
        try:
            parsed = tomllib.loads(f"v = {raw}")
        except tomllib.TOMLDecodeError:
            parsed = {}
        if list(parsed) == ["v"]:
            return parsed["v"]
    return raw


def _set_layer(text: str) -> _Layer:
    """One ``--set KEY=VALUE`` as a layer: ``SECTION.FIELD``, ``params.DOTTED.KEY``, ``description``, ``faults``."""
    if "=" not in text:
        raise ScenarioError(f"--set {text!r}: expected KEY=VALUE, e.g. load.mass_kg=150")
    key, raw = (s.strip() for s in text.split("=", 1))
    prefix = "--set "
    parts = key.split(".")
    if not key or not all(parts):
        raise ScenarioError(f"--set {text!r}: expected KEY=VALUE with KEY like load.mass_kg or params.mbc.dp.target_Pa")
    value = _parse_value(raw)
    if parts[0] == "extends":
        raise ScenarioError("--set extends: cannot be set; write a scenario file with extends instead")
    if parts[0] == "params":
        if len(parts) < 2:
            raise ScenarioError("--set params: name a parameter, e.g. params.mbc.dp.target_Pa=1.6e6")
        return _check_layer({"params": {".".join(parts[1:]): value}}, prefix)
    if len(parts) == 1:
        return _check_layer({key: value}, prefix)
    if parts[0] in _schema() and len(parts) > 2:
        raise ScenarioError(f"--set {key}: not a field; fields are SECTION.FIELD, e.g. {parts[0]}.{parts[1]}")
    return _check_layer({parts[0]: {".".join(parts[1:]): value}}, prefix)


def overlay_layer(path: str | os.PathLike, prefix: str = "--params ") -> _Layer:
    """A parameter overlay file (``machine.params.read_overlay``) as a layer of [params] overrides."""
    try:
        flat = params.read_overlay(path)
    except params.ParameterError as e:
        raise ScenarioError(f"{prefix}{e}") from None
    return _Layer(prefix, {"params": flat})


def _overlay_files(src: _Source, raw: dict) -> list[_Layer]:
    """``params = "FILE"`` or ``params = ["FILE", ...]`` of a scenario file: its overlay files (relative to the
    file; later files win), taken out of ``raw``. A ``[params]`` table stays in ``raw``."""
    given = raw.get("params")
    if isinstance(given, dict) or given is None:
        return []
    files = [given] if isinstance(given, str) else given
    if not isinstance(files, list) or not files or not all(isinstance(f, str) and f for f in files):
        raise ScenarioError(f"{src.prefix}params: must be a table of dotted parameter keys, an overlay file name "
                            f"or an array of them, got {given!r}")
    del raw["params"]
    base = Path(str(_builtin_dir())) if src.builtin else src.path.parent
    return [overlay_layer(base / f, f"{src.prefix}params: ") for f in files]


def _chain(src: _Source, seen: tuple[_Source, ...]) -> list[_Layer]:
    """The layers of ``src`` and everything it extends, lowest priority first (a file's overlay files right
    after it)."""
    raw = src.read()
    overlays = _overlay_files(src, raw)
    layer = _check_layer(raw, src.prefix)
    ref = layer.data.pop("extends", None)
    if ref is None:
        return [layer, *overlays]
    parent = src.resolve(ref)
    if any(parent.key == s.key for s in seen):
        path = " -> ".join(s.label for s in (*seen, parent))
        raise ScenarioError(f"{src.prefix}extends: cycle {path}")
    return _chain(parent, (*seen, parent)) + [layer, *overlays]


# ---------------------------------------------------------------------------------------------- resolution
def _merge(layers: list[_Layer]) -> tuple[dict, dict]:
    """Deep-merge the layers; returns the data and, per field path, the index of the layer that set it last."""
    data: dict = {"controller": {}, "params": {}, "faults": [], "checks": []}
    setter: dict[str, int] = {}
    for i, layer in enumerate(layers):
        for key, value in layer.data.items():
            if isinstance(value, dict):
                data.setdefault(key, {}).update(value)
                setter.update({f"{key}.{k}": i for k in value})
            else:
                data[key] = value
            setter[key] = i
    return data, setter


def _resolve(layers: list[_Layer], validate_fault: FaultHook | None) -> dict:
    merged, setter = _merge(layers)
    data: dict = {"description": merged.get("description", "")}
    for section, fields in _schema().items():
        given = merged.get(section, {})
        sec = data[section] = {}
        for name, f in fields.items():
            if name not in given and not f.optional:
                raise ScenarioError(f"scenario {DEFAULT} (built-in): {section}.{name}: missing; the default "
                                    f"scenario must give every field")
            sec[name] = given.get(name)
    data["params"] = dict(merged["params"])
    data["faults"] = copy.deepcopy(merged["faults"])
    data["checks"] = copy.deepcopy(merged["checks"])

    system = data["system"]
    ic = setter["system.controller"]
    data["controller"] = _controller_params(layers, setter, merged, system["controller"])
    entry = registry.resolve(system["controller"])
    try:
        want = entry.valves(data["controller"])
    except ControllerError as e:
        raise ScenarioError(f"{layers[ic].prefix}system.controller: {e}") from None
    if system["valves"] != want:
        iv = setter["system.valves"]
        if iv >= ic:
            raise ScenarioError(
                f"{layers[iv].prefix}system.valves: {system['valves']!r} does not fit system.controller "
                f"{system['controller']!r}, which drives {want} valves (hil controllers lists each "
                f"controller's valves)")
        system["valves"] = want

    tr = data["trajectory"]
    if tr["kind"] == "trapezoid" and tr["ramp_s"] > abs(tr["stroke_mm"]) / tr["velocity_mm_s"]:
        where = layers[max(setter.get(f"trajectory.{k}", 0) for k in ("ramp_s", "stroke_mm", "velocity_mm_s"))]
        raise ScenarioError(f"{where.prefix}trajectory.ramp_s: must be at most |stroke_mm| / velocity_mm_s = "
                            f"{abs(tr['stroke_mm']) / tr['velocity_mm_s']:g} s, got {tr['ramp_s']:g}")
    bench = data["bench"]
    if bench["heartbeat_ms"] >= bench["watchdog_ms"]:
        where = layers[max(setter["bench.heartbeat_ms"], setter["bench.watchdog_ms"])]
        raise ScenarioError(f"{where.prefix}bench.heartbeat_ms: must be below bench.watchdog_ms "
                            f"({bench['watchdog_ms']:g}), got {bench['heartbeat_ms']:g}")

    _check_params(data["params"], lambda key: layers[setter[f"params.{key}"]].prefix)
    if validate_fault is not None:
        prefix = layers[setter.get("faults", -1)].prefix
        for i, fault in enumerate(data["faults"]):
            try:
                validate_fault(fault, f"faults[{i}]")
            except ScenarioError:
                raise
            except ValueError as e:
                raise ScenarioError(f"{prefix}{e}") from None
    return data


def _controller_params(layers: list[_Layer], setter: dict, merged: dict, name: str) -> dict:
    """The [controller] table of the controller ``name``: the fields set in a layer where it is the named
    controller, checked against its schema with its defaults filled in; an error names the field's layer."""
    named = []                                     # the controller named at each layer
    for layer in layers:
        named.append(layer.data.get("system", {}).get("controller", named[-1] if named else None))
    given = {k: v for k, v in merged.get("controller", {}).items() if named[setter[f"controller.{k}"]] == name}
    entry = registry.resolve(name)
    try:
        return entry.params(given)
    except ControllerError as e:
        if e.field is None:
            raise ScenarioError(f"{layers[setter['system.controller']].prefix}system.controller: {e}") from None
        raise ScenarioError(f"{layers[setter[f'controller.{e.field}']].prefix}{e}") from None


def _check_params(overrides: dict, prefix_of: Callable[[str], str]) -> None:
    if not overrides:
        return
    P = params.load()
    for key, value in overrides.items():
        try:
            params.set_dotted(P, key, value)
        except params.ParameterError as e:
            raise ScenarioError(f"{prefix_of(key)}params.{key}: {e}") from None


def load(source: str | os.PathLike = DEFAULT, sets: Sequence[str] = (),
         validate_fault: FaultHook | None = None, param_files: Sequence[str | os.PathLike] = ()) -> "Scenario":
    """Read a scenario (built-in name or .toml path), resolve its extends chain, apply the parameter overlay
    files ``param_files`` (``--params``), then ``sets``, and check it.

    ``validate_fault(fault, "faults[i]")`` is called on each resolved fault when given; it raises
    (ScenarioError, or a ValueError whose message names the path) for a kind or target it does not know.
    """
    src = _source_of(source)
    layers = _chain(_Source(builtin=DEFAULT), (_Source(builtin=DEFAULT),))
    layers += _chain(src, (src,))
    layers += [overlay_layer(f) for f in param_files]
    layers += [_set_layer(s) for s in sets]
    data = _resolve(layers, validate_fault)
    name = src.builtin or src.path.stem
    return Scenario(data=data, name=name, source=src.builtin or str(src.path), sets=tuple(sets))


# ---------------------------------------------------------------------------------------------- scenario
@dataclass
class Scenario:
    """A resolved scenario: ``data`` is the full nested dict (every field, None for unset optional ones)."""

    data: dict
    name: str
    source: str
    sets: tuple[str, ...] = field(default=())

    def to_dict(self) -> dict:
        """JSON-serialisable record of the scenario (summary.json "scenario")."""
        return {"name": self.name, "source": self.source, "sets": list(self.sets), **copy.deepcopy(self.data)}

    def params_overrides(self) -> dict:
        """Dotted-key overrides for ``machine.params.load``, checked against the parameter files."""
        overrides = dict(self.data["params"])
        _check_params(overrides, lambda key: f"scenario {self.name}: ")
        return overrides

    def trajectory(self, P: dict):
        """The reference of [trajectory]: a Circle, Steps or Trapezoid on the boom of ``P``."""

        tr = self.data["trajectory"]
        if tr["kind"] == "circle":
            return Circle.from_params(P, tr["speed"], tr["direction"], tr["period_s"], tr["hold_s"], tr["hold_s"])
        kin = Kinematics(P)
        point = tuple(P["boom"]["test_points"][f"{tr['point']}_m"])
        actuator = ACTUATORS.index(tr["actuator"])
        if tr["kind"] == "steps":
            duration = self.data["run"]["duration_s"] or tr["t_step_s"] + STEPS_SETTLE_S
            return Steps(kin, point, actuator, tr["step_mm"] * 1e-3, tr["t_step_s"], duration)
        return Trapezoid(kin, point, actuator, tr["stroke_mm"] * 1e-3, tr["velocity_mm_s"] * 1e-3, tr["ramp_s"])

    def run_spec(self, P: dict | None = None):
        """The lockstep ``RunSpec`` of this scenario; ``P`` defaults to the parameters with [params] applied."""

        if P is None:
            P = params.load(self.params_overrides())
        d = self.data
        tr, run = d["trajectory"], d["run"]
        spec = RunSpec(controller=d["system"]["controller"], controller_params=dict(d["controller"]),
                       supply=d["system"]["supply"],
                       load_kg=d["load"]["mass_kg"], speed=tr["speed"], direction=tr["direction"],
                       period_s=tr["period_s"], hold_s=tr["hold_s"], seed=run["seed"],
                       motion_dt=run["motion_dt_s"], tank_gauge_Pa=d["plant"]["tank_gauge_Pa"],
                       trajectory=self.trajectory(P), duration_s=run["duration_s"],
                       command_delay_periods=run["command_delay_periods"])
        duration = spec.duration_s or spec.trajectory.duration
        if duration > MAX_DURATION_S:
            raise ScenarioError(f"scenario {self.name}: the run lasts {duration:g} s; at most {MAX_DURATION_S:g} s "
                                f"(run.duration_s, or the trajectory's periods and holds)")
        try:
            faults.check_in_run(faults.parse_all(d["faults"]), duration)
        except faults.FaultError as e:
            raise ScenarioError(f"scenario {self.name}: {e}") from None
        return spec

    def dumps(self) -> str:
        """The resolved scenario as TOML; ``load`` of it gives the same ``data``."""
        d = self.data
        lines = [f"# scenario {self.name} resolved from {self.source}"
                 + (f" with --set {' '.join(self.sets)}".replace("\n", " ") if self.sets else ""),
                 f"description = {_toml_value(d['description'])}"]
        for section in _schema():
            lines += ["", f"[{section}]"]
            lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in d[section].items() if v is not None]
        if d["controller"]:
            lines += ["", "[controller]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in d["controller"].items()]
        if d["params"]:
            lines += ["", "[params]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in d["params"].items()]
        for fault in d["faults"]:
            lines += ["", "[[faults]]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in fault.items()]
        for check in d["checks"]:
            lines += ["", "[[checks]]"] + [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in check.items()]
        return "\n".join(lines) + "\n"


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        return repr(v) if math.isfinite(v) else ("inf" if v > 0 else "-inf")
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML form for {v!r}")

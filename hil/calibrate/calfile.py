"""A calibration file: which parameters ``hil calibrate`` fits, to which measured figures, on which cases.

A calibration file is TOML (built-ins: ``hil/calibrations/*.toml``)::

    description = "..."
    campaign = "thesis-table7"       # the campaign whose runs give the bench's figures (built-in or path)
    measured = "thesis-table7"       # the thesis's Table 7 (machine/data/thesis_results.toml), or a CSV path
    figures = ["E_PM", "E_IN"]       # the figures in the cost: relative errors per case and figure; E_LOSS is
                                     # E_PM - E_IN (the DHPMS and the lines: the shaft's energy not delivered)
    bench = "measured"               # measured: from the bench's sensors (as the thesis measured) | plant
    cases = ["trajectory.speed", "trajectory.direction", "load.mass_kg", "system.controller", "system.supply"]
    max_evaluations = 6              # with rerun parameters: least_squares' max_nfev, the values tried; each is a
                                     # campaign evaluation, each accepted one one more per parameter (its Jacobian)
    params = ["base.toml"]           # optional overlay files under every run (relative to this file)

    [fit]                            # the fit set: case selectors, scenario field path -> values
    "trajectory.direction" = ["cw"]
    [validate]                       # the validation set: never in the cost
    "trajectory.direction" = ["ccw"]

    [parameters."dhpms.losses.friction_torque_Nm"]
    bounds = [0.0, 2.0]              # within the key's declared range (machine/data KEY_range, or its unit's)
    start = 1.12                     # optional: default the parameter file's value
    step = 0.2                       # rerun parameters: the finite-difference step, relative to the value

A measured CSV has one row per case: the ``cases`` columns (scenario field paths) and ``FIGURE_kJ`` per figure
(E_LOSS from E_PM_kJ and E_IN_kJ). The reports show E_PM, E_IN, E_LOSS and E_OUT where measured, fitted or not.
A case is the tuple of its ``cases`` field values; the campaign's runs of one case (repeats, seeds) are averaged.
"""

from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from machine import params
from machine.params import ParameterError, did_you_mean

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

TOP_FIELDS = ("description", "campaign", "measured", "figures", "bench", "cases", "max_evaluations", "params",
              "fit", "validate", "parameters", "simulation")
PARAM_FIELDS = ("bounds", "start", "step")
FIGURES = ("E_PM", "E_IN", "E_OUT", "E_LOSS")      # E_LOSS = E_PM - E_IN: the losses upstream of the valves
SHOWN = ("E_PM", "E_IN", "E_LOSS", "E_OUT")
BENCH = ("measured", "plant")
BUILTIN_MEASURED = ("thesis-table7",)
DEFAULT_CASES = ("trajectory.speed", "trajectory.direction", "load.mass_kg", "system.controller", "system.supply")
TABLE7_SYSTEMS = {"prop_1pS": ("proportional", "common"), "prop_2pS": ("proportional", "independent"),
                  "dvs_1pS": ("mbc_orig", "common"), "dvs_2pS": ("mbc_orig", "independent")}


class CalibrationError(ParameterError):
    """A calibration file or option that is not valid; the message names where and what."""


@dataclass(frozen=True)
class Parameter:
    """One open parameter: its dotted key, bounds, start value and finite-difference step (relative)."""

    key: str
    lo: float
    hi: float
    start: float
    step: float = 0.2


@dataclass
class Calibration:
    name: str
    source: str
    description: str
    campaign: str
    measured_source: str
    measured: dict[tuple, dict[str, float]]     # case -> figure -> kJ
    figures: tuple[str, ...]
    bench: str
    cases: tuple[str, ...]
    fit: dict[str, tuple[str, ...]]
    validate: dict[str, tuple[str, ...]]
    parameters: list[Parameter]
    max_evaluations: int = 6
    param_files: tuple[str, ...] = ()
    simulation: dict = field(default_factory=dict)
    text: str = ""

    @property
    def shown(self) -> tuple[str, ...]:
        """The figures the reports show: those in the cost, then E_PM, E_IN, E_LOSS, E_OUT where measured."""
        have = set(next(iter(self.measured.values()))) if self.measured else set()
        return tuple(dict.fromkeys([*self.figures, *(f for f in SHOWN if f in have)]))

    def selects(self, selector: dict[str, tuple[str, ...]], case: tuple) -> bool:
        """Whether ``case`` matches every field of ``selector``."""
        return all(case[self.cases.index(k)] in vs for k, vs in selector.items())

    def fit_cases(self) -> list[tuple]:
        return [c for c in self.measured if self.selects(self.fit, c)]

    def validation_cases(self) -> list[tuple]:
        return [c for c in self.measured if self.validate and self.selects(self.validate, c)]


def norm(v: Any) -> str:
    """A case value as text: numbers as %g (0, 0.0 and "0" are one case), strings as they are."""
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, (int, float)):
        return f"{float(v):g}"
    try:
        return f"{float(v):g}"
    except (TypeError, ValueError):
        return str(v)


def _builtin_dir():
    return resources.files("hil").joinpath("calibrations")


def builtin_names() -> list[str]:
    return sorted(f.name[:-5] for f in _builtin_dir().iterdir() if f.name.endswith(".toml"))


def _read(source: str | os.PathLike) -> tuple[str, str, Path]:
    if isinstance(source, str) and source in builtin_names():
        return source, _builtin_dir().joinpath(f"{source}.toml").read_text(encoding="utf-8"), Path(str(_builtin_dir()))
    path = Path(source)
    if not path.is_file():
        names = builtin_names()
        raise CalibrationError(f"unknown calibration {str(source)!r}: not a built-in and not a file; built-ins: "
                               f"{', '.join(names)}{did_you_mean(source, names)}")
    return path.stem, path.read_text(encoding="utf-8"), path.parent


def table7_measured(cases: tuple[str, ...]) -> dict[tuple, dict[str, float]]:
    """The thesis's Table 7 (7.3, machine/data/thesis_results.toml) as measured cases: DVS is MBC_Orig."""
    need = set(DEFAULT_CASES)
    if set(cases) != need:
        raise CalibrationError(f"measured = \"thesis-table7\" has the cases {', '.join(DEFAULT_CASES)}; "
                               f"cases is {', '.join(cases)}")
    T = params.load()["thesis_results"]
    out = {}
    for speed in ("fast", "medium", "slow"):
        for d in ("cw", "ccw"):
            for load, systems in T[speed][d].items():
                for sys_, (e_pm, e_in, e_out) in systems.items():
                    ctrl, supply = TABLE7_SYSTEMS[sys_]
                    values = {"trajectory.speed": speed, "trajectory.direction": d, "load.mass_kg": norm(load),
                              "system.controller": ctrl, "system.supply": supply}
                    out[tuple(values[k] for k in cases)] = {"E_PM": e_pm, "E_IN": e_in, "E_OUT": e_out,
                                                            "E_LOSS": e_pm - e_in}
    return out


def csv_measured(path: Path, cases: tuple[str, ...], figures: tuple[str, ...]) -> dict[tuple, dict[str, float]]:
    """A user's measured figures: one row per case, the ``cases`` columns and ``FIGURE_kJ`` columns."""
    try:
        with open(path, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except OSError as e:
        raise CalibrationError(f"measured {path}: cannot read: {e.strerror or e}") from None
    stored = sorted({g for f in figures for g in (("E_PM", "E_IN") if f == "E_LOSS" else (f,))})
    cols = [*cases, *(f"{f}_kJ" for f in stored)]
    have = list(rows[0]) if rows else []
    for c in cols:
        if c not in have:
            raise CalibrationError(f"measured {path}: no column {c!r}; columns: {', '.join(have)}"
                                   f"{did_you_mean(c, have)}")
    out = {}
    for i, r in enumerate(rows, start=2):
        key = tuple(norm(r[c]) for c in cases)
        if key in out:
            raise CalibrationError(f"measured {path}: line {i}: case {key} twice")
        try:
            out[key] = {f: float(r[f"{f}_kJ"]) for f in stored}
            if "E_PM" in out[key] and "E_IN" in out[key]:
                out[key]["E_LOSS"] = out[key]["E_PM"] - out[key]["E_IN"]
        except ValueError:
            raise CalibrationError(f"measured {path}: line {i}: a figure is not a number") from None
        if not all(math.isfinite(v) and v > 0 for v in out[key].values()):
            raise CalibrationError(f"measured {path}: line {i}: figures must be positive numbers")
    return out


def _selector(raw: Any, where: str, cases: tuple[str, ...]) -> dict[str, tuple[str, ...]]:
    if not isinstance(raw, dict) or not raw:
        raise CalibrationError(f"[{where}]: must be a table of case selectors (field path -> values), got {raw!r}")
    out = {}
    for k, vs in params.flatten(raw).items():
        if k not in cases:
            raise CalibrationError(f"{where}.{k}: not a case field; cases: {', '.join(cases)}{did_you_mean(k, cases)}")
        vs = vs if isinstance(vs, list) else [vs]
        out[k] = tuple(norm(v) for v in vs)
    return out


def _parameter(key: str, raw: Any, P: dict) -> Parameter:
    where = f"parameters.{key}"
    if not isinstance(raw, dict):
        raise CalibrationError(f"{where}: must be a table with bounds (and start, step), got {raw!r}")
    for k in raw:
        if k not in PARAM_FIELDS:
            raise CalibrationError(f"{where}.{k}: unknown field; fields: {', '.join(PARAM_FIELDS)}"
                                   f"{did_you_mean(k, PARAM_FIELDS)}")
    flat = params.flatten(P)
    if key not in flat:
        try:
            params.set_dotted(params.load(), key, 0.0)
        except ParameterError as e:
            raise CalibrationError(f"{where}: {e}") from None
    node = flat[key]
    if isinstance(node, bool) or not isinstance(node, float):
        raise CalibrationError(f"{where}: a fitted parameter is a number (float), {key} is {node!r}")
    b = raw.get("bounds")
    if not (isinstance(b, list) and len(b) == 2 and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                         for x in b) and b[0] < b[1]):
        raise CalibrationError(f"{where}.bounds: must be [low, high] with low < high, got {b!r}")
    lo, hi, what = params.range_of(key)
    if b[0] < lo or b[1] > hi:
        raise CalibrationError(f"{where}.bounds: {b!r} leaves the parameter's range: {what}, {lo:g} .. {hi:g}")
    start = raw.get("start", node)
    if not isinstance(start, (int, float)) or isinstance(start, bool) or not b[0] <= start <= b[1]:
        raise CalibrationError(f"{where}.start: must be a number within bounds {b!r}, got {start!r}")
    step = raw.get("step", 0.2)
    if not isinstance(step, (int, float)) or isinstance(step, bool) or not 0 < step <= 1:
        raise CalibrationError(f"{where}.step: must be a number in (0, 1] (relative), got {step!r}")
    return Parameter(key, float(b[0]), float(b[1]), float(start), float(step))


def load(source: str | os.PathLike) -> Calibration:
    """Read and check a calibration file (built-in name or path)."""
    name, text, folder = _read(source)
    label = f"{name} (built-in)" if isinstance(source, str) and source in builtin_names() else str(source)
    try:
        return _load(name, text, folder, label)
    except ParameterError as e:
        raise CalibrationError(f"calibration {label}: {e}") from None


def _load(name: str, text: str, folder: Path, label: str) -> Calibration:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CalibrationError(f"TOML syntax error: {e}") from None
    for k in raw:
        if k not in TOP_FIELDS:
            raise CalibrationError(f"{k}: unknown field; fields: {', '.join(TOP_FIELDS)}{did_you_mean(k, TOP_FIELDS)}")
    for k in ("campaign", "measured"):
        if not isinstance(raw.get(k), str):
            raise CalibrationError(f"{k}: missing or not a string")
    figures = tuple(raw.get("figures", ["E_PM", "E_IN"]))
    for f in figures:
        if f not in FIGURES:
            raise CalibrationError(f"figures: {f!r} is not a figure; figures: {', '.join(FIGURES)}"
                                   f"{did_you_mean(f, FIGURES)}")
    bench = raw.get("bench", "measured")
    if bench not in BENCH:
        raise CalibrationError(f"bench: must be one of {', '.join(BENCH)}, got {bench!r}{did_you_mean(bench, BENCH)}")
    cases = tuple(raw.get("cases", DEFAULT_CASES))
    if not cases or not all(isinstance(c, str) for c in cases):
        raise CalibrationError(f"cases: must be an array of scenario field paths, got {raw.get('cases')!r}")
    measured_src = raw["measured"]
    if measured_src in BUILTIN_MEASURED:
        measured = table7_measured(cases)
    else:
        measured = csv_measured(folder / measured_src, cases, figures)
    campaign = raw["campaign"]
    from hil.campaign import spec
    if campaign not in spec.builtin_names():
        campaign = str((folder / campaign).resolve())
    files = raw.get("params", [])
    files = [files] if isinstance(files, str) else files
    if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
        raise CalibrationError(f"params: must be an overlay file name or an array of them, got {files!r}")
    files = tuple(str((folder / f).resolve()) for f in files)
    base = {}
    for f in files:
        base.update(params.read_overlay(f))
    P = params.load(base)
    ptab = raw.get("parameters")
    if not isinstance(ptab, dict) or not ptab:
        raise CalibrationError("[parameters]: name at least one parameter: [parameters.\"dotted.key\"] bounds = [lo, hi]")
    parameters = [_parameter(k, v, P) for k, v in ptab.items()]
    fit = _selector(raw.get("fit"), "fit", cases)
    validate = _selector(raw.get("validate"), "validate", cases) if "validate" in raw else {}
    cal = Calibration(name, label, str(raw.get("description", "")), campaign, measured_src, measured, figures,
                      bench, cases, fit, validate, parameters, param_files=files, text=text)
    n = raw.get("max_evaluations", 6)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise CalibrationError(f"max_evaluations: must be an integer >= 1, got {n!r}")
    cal.max_evaluations = n
    sim = raw.get("simulation", {})
    ok = isinstance(sim, dict) and (not sim or (isinstance(sim.get("campaign"), str)
                                                and set(sim) <= {"campaign", "only", "apply_fit"}
                                                and isinstance(sim.get("only", []), list)
                                                and isinstance(sim.get("apply_fit", True), bool)))
    if not ok:
        raise CalibrationError(f"[simulation]: a table with campaign (a name or path), only = [\"AXIS=VALUE,...\"] "
                               f"and apply_fit = true|false, got {sim!r}")
    if sim and sim["campaign"] not in spec.builtin_names():
        sim["campaign"] = str((folder / sim["campaign"]).resolve())
    cal.simulation = dict(sim)
    fc, vc = cal.fit_cases(), cal.validation_cases()
    if not fc:
        raise CalibrationError(f"[fit]: selects none of the {len(measured)} measured cases")
    if len(fc) < len(parameters):
        raise CalibrationError(f"[fit]: {len(fc)} cases for {len(parameters)} parameters; need at least as many")
    both = set(fc) & set(vc)
    if both:
        raise CalibrationError(f"[fit] and [validate] share {len(both)} cases, e.g. {min(both)}: "
                               f"validation cases must stay out of the fit")
    return cal

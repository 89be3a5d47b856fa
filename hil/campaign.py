"""``hil campaign CAMPAIGN``: a matrix of scenario runs, in parallel, resumable, with results and a report.

A campaign is a TOML file (built-ins: ``hil/campaigns/*.toml``, ``hil campaign --list``)::

    description = "..."
    scenario = "circle"          # the base scenario: a built-in name or a .toml path (relative to this file)
    runner = "inprocess"         # inprocess (hil.lockstep, one process) | bench (hil run's process stack)
    report = "runs"              # runs | table7 | simulation | faults (default: faults if [[faults]], else runs)
    repeats = 1                  # runs per combination (lockstep is deterministic: a repeat reproduces)
    seeds = [0, 1]               # optional: every combination once per run.seed
    reference = true             # with [[faults]]: also the healthy run (no fault) of each combination

    [set]                        # overrides of every run: scenario field paths as for --set
    "run.duration_s" = 4.0

    [matrix]                     # the cartesian product of its axes, in file order
    "load.mass_kg" = [0, 100]    # a field axis: field path -> values
    [[matrix.system]]            # a named axis: override sets (a name, field paths, optional faults)
    name = "prop_1pS"
    "system.controller" = "proportional"
    "system.supply" = "common"

    [[runs]]                     # one more axis of override sets, as a named matrix axis
    [[faults]]                   # one more axis: one run per fault (and per target of targets = [...])
    kind = "valve_stuck_closed"
    targets = ["lift.PA.5", "tilt.PA.5"]
    at_s = 2.0
    set = { "run.time" = "realtime" }   # optional overrides of this fault's runs

Every combination is a run: its overrides and faults on the base scenario, resolved and checked before
anything runs (a bad field, value or fault is exit 2 with one line naming it). Its id is a readable name and a
hash of the resolved scenario, the runner and the repeat: DIR/runs/<id>/ holds scenario.toml, run.mcap and
summary.json (hil run's, plus a ``campaign`` entry). A run whose summary.json says ok is not run again;
a failed one only with ``--retry-failed``. Realtime runs go after the others, one at a time (a realtime run
keeps the clock only with the cores to itself). DIR/results.csv has one row per run, DIR/report.md the report.

Executors: ``local`` (``-j N`` worker processes; ``-j 1`` runs in this process) or ``dask://HOST:PORT``, an
existing Dask distributed scheduler whose workers run the same function; DIR must be on a file system the
workers share, and the workers need this package installed (``pip install 'dh-hil-bench[dask]'``).
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import itertools
import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Callable

from machine.params import ParameterError, flatten

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

RUNNERS = ("inprocess", "bench")
REPORTS = ("runs", "table7", "simulation", "faults")
TOP_FIELDS = ("description", "scenario", "runner", "report", "repeats", "seeds", "reference", "set", "matrix",
              "runs", "faults")
FAULT_ENTRY = ("name", "targets", "set")
HEALTHY = "healthy"

COLUMNS = ("id", "name", "status", "failure", "runner", "overrides", "faults", "seed", "repeat",
           "controller", "supply", "load_kg", "speed", "direction", "period_s",
           "E_PM_kJ", "E_IN_kJ", "E_OUT_kJ", "E_PM_measured_kJ", "E_IN_measured_kJ", "E_OUT_measured_kJ",
           "lift_rms_mm", "tilt_rms_mm", "lift_max_mm", "tilt_max_mm", "p_max_MPa", "p_min_chamber_MPa",
           "cavitation_lift_s", "cavitation_tilt_s", "watchdog_trips", "watchdog_first_s", "relief_events",
           "relief_volume_l",
           "sim_s", "wall_s", "rtf", "fault_kind", "fault_target", "fault_p_max_MPa", "fault_relief_events",
           "fault_watchdog_trips", "lift_rms_before_mm", "lift_rms_during_mm", "tilt_rms_before_mm",
           "tilt_rms_during_mm")


class CampaignError(ParameterError):
    """A campaign file, override or option that is not valid; the message names where and what."""


# ---------------------------------------------------------------------------------------------- the file
def _builtin_dir():
    return resources.files("hil").joinpath("campaigns")


def builtin_names() -> list[str]:
    """Names of the built-in campaigns (``hil/campaigns/NAME.toml``)."""
    return sorted(f.name[:-5] for f in _builtin_dir().iterdir() if f.name.endswith(".toml"))


def _did_you_mean(word: str, options) -> str:
    import difflib

    close = difflib.get_close_matches(str(word), list(options), n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _num(x: Any) -> str:
    return f"{x:g}" if isinstance(x, float) else str(x)


def _value_text(v: Any) -> str:
    """A value as --set text (TOML)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (int, float)):
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_value_text(x) for x in v) + "]"
    raise TypeError(f"no --set form for {v!r}")


def _label(key: str, v: Any) -> str:
    """A short readable name of one field value: strings as they are, numbers with the field's unit."""
    if isinstance(v, str):
        return v
    last = key.rsplit(".", 1)[-1]
    if isinstance(v, bool):
        return f"{last}-{str(v).lower()}"
    unit = last.rsplit("_", 1)[-1] if "_" in last else ""
    return f"{_num(v)}{unit}" if unit else f"{last}{_num(v)}"


@dataclass(frozen=True)
class _Element:
    """One value of an axis: a label for the run's name, --set overrides, fault tables."""

    label: str
    sets: tuple[str, ...] = ()
    faults: tuple[dict, ...] = ()
    fault_axis: bool = False
    repeat: int | None = None


@dataclass(frozen=True)
class RunPlan:
    """One run of a campaign: its id, name, overrides and faults, and the resolved scenario as TOML."""

    id: str
    name: str
    sets: tuple[str, ...]
    faults: tuple[dict, ...]
    repeat: int
    group: str                          # the name without the fault axis: its healthy reference's group
    realtime: bool
    scenario_toml: str = field(repr=False)


@dataclass
class Campaign:
    """A campaign file expanded into its checked runs; ``text`` is the file as read."""

    name: str
    source: str
    description: str
    scenario: str
    runner: str
    report: str
    runs: list[RunPlan]
    text: str


def _sets_of(table: dict, where: str) -> tuple[str, ...]:
    out = []
    for key, v in flatten(table).items():
        try:
            out.append(f"{key}={_value_text(v)}")
        except TypeError:
            raise CampaignError(f"{where}.{key}: must be a string, number, boolean or array, got {v!r}") from None
    return tuple(out)


def _fault_tables(raw: Any, where: str) -> tuple[dict, ...]:
    from machine import faults as F

    if not isinstance(raw, list):
        raise CampaignError(f"{where}: must be an array of fault tables, got {raw!r}")
    return tuple(F.parse(t, f"{where}[{i}]").to_table() for i, t in enumerate(raw))


def _named_axis(raw: list, where: str) -> list[_Element]:
    out = []
    for i, entry in enumerate(raw):
        w = f"{where}[{i}]"
        if not isinstance(entry, dict):
            raise CampaignError(f"{w}: must be a table of overrides, got {entry!r}")
        entry = dict(entry)
        name = entry.pop("name", None)
        faults = _fault_tables(entry.pop("faults"), f"{w}.faults") if "faults" in entry else ()
        sets = _sets_of(entry, w)
        label = str(name) if name is not None else "-".join(_label(s.split("=", 1)[0], _parse_toml(s)) for s in sets)
        out.append(_Element(label or f"run{i}", sets, faults))
    return out


def _parse_toml(set_text: str) -> Any:
    return tomllib.loads(f"v = {set_text.split('=', 1)[1]}")["v"]


def _fault_axis(raw: Any, reference: bool) -> list[_Element]:
    from machine import faults as F

    if not isinstance(raw, list):
        raise CampaignError(f"faults: must be an array of tables ([[faults]]), got {raw!r}")
    out = [_Element(HEALTHY, fault_axis=True)] if reference else []
    for i, entry in enumerate(raw):
        w = f"faults[{i}]"
        if not isinstance(entry, dict):
            raise CampaignError(f"{w}: must be a fault table (kind, target or targets, at_s, ...), got {entry!r}")
        entry = dict(entry)
        name = entry.pop("name", None)
        over = entry.pop("set", {})
        if not isinstance(over, dict):
            raise CampaignError(f"{w}.set: must be a table of overrides, got {over!r}")
        sets = _sets_of(over, f"{w}.set")
        targets = entry.pop("targets", None)
        if targets is not None and "target" in entry:
            raise CampaignError(f"{w}: give target or targets, not both")
        if targets is not None and (not isinstance(targets, list) or not targets):
            raise CampaignError(f"{w}.targets: must be a non-empty array of targets, got {targets!r}")
        for j, target in enumerate(targets if targets is not None else [entry.get("target")]):
            table = dict(entry) if target is None else {**entry, "target": target}
            fault = F.parse(table, w if targets is None else f"{w}.targets[{j}]")
            label = f"{name}-{fault.target}" if name and targets else name or f"{fault.kind}-{fault.target}"
            out.append(_Element(str(label), sets, (fault.to_table(),), fault_axis=True))
    return out


def _check_int(raw: dict, key: str, default: int, lo: int) -> int:
    v = raw.get(key, default)
    if not isinstance(v, int) or isinstance(v, bool) or v < lo:
        raise CampaignError(f"{key}: must be an integer >= {lo}, got {v!r}")
    return v


def _slug(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+-]+", "-", text).strip("-")[:60] or "run"


def _digest(scenario_data: dict, runner: str, repeat: int) -> str:
    key = json.dumps({"scenario": scenario_data, "runner": runner, "repeat": repeat}, sort_keys=True, default=str)
    return hashlib.sha1(key.encode()).hexdigest()[:8]


def _axes(raw: dict) -> list[list[_Element]]:
    axes: list[list[_Element]] = []
    matrix = raw.get("matrix", {})
    if not isinstance(matrix, dict):
        raise CampaignError(f"matrix: must be a table [matrix], got {matrix!r}")

    def walk(tree: dict, prefix: str):
        for key, values in tree.items():
            path = f"{prefix}{key}"
            if isinstance(values, dict):
                walk(values, f"{path}.")
            elif isinstance(values, list) and values and all(isinstance(v, dict) for v in values):
                axes.append(_named_axis(values, f"matrix.{path}"))
            elif isinstance(values, list) and values:
                axes.append([_Element(_label(path, v), _sets_of({path: v}, "matrix")) for v in values])
            else:
                raise CampaignError(f"matrix.{path}: must be a non-empty array of values or of override tables, "
                                    f"got {values!r}")
    walk(matrix, "")
    if "runs" in raw:
        if not isinstance(raw["runs"], list) or not raw["runs"]:
            raise CampaignError(f"runs: must be an array of tables ([[runs]]), got {raw['runs']!r}")
        axes.append(_named_axis(raw["runs"], "runs"))
    if "faults" in raw:
        reference = raw.get("reference", True)
        if not isinstance(reference, bool):
            raise CampaignError(f"reference: must be true or false, got {reference!r}")
        axes.append(_fault_axis(raw["faults"], reference))
    if "seeds" in raw:
        seeds = raw["seeds"]
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                               and s >= 0 for s in seeds):
            raise CampaignError(f"seeds: must be a non-empty array of integers >= 0, got {seeds!r}")
        axes.append([_Element(f"seed{s}", (f"run.seed={s}",)) for s in seeds])
    return axes


def _read(source: str | os.PathLike) -> tuple[str, str, Path | None]:
    """(name, text, directory of a file) of a built-in name or a path."""
    if isinstance(source, str) and source in builtin_names():
        return source, _builtin_dir().joinpath(f"{source}.toml").read_text(encoding="utf-8"), None
    path = Path(source)
    if not path.is_file():
        names = builtin_names()
        raise CampaignError(f"unknown campaign {str(source)!r}: not a built-in and not a file; built-ins: "
                            f"{', '.join(names)}{_did_you_mean(str(source), names)}")
    try:
        return path.stem, path.read_text(encoding="utf-8"), path.parent
    except OSError as e:
        raise CampaignError(f"campaign {path}: cannot read: {e.strerror or e}") from None


def load(source: str | os.PathLike) -> Campaign:
    """Read a campaign (built-in name or .toml path), expand it into runs and check every run's scenario."""
    name, text, folder = _read(source)
    label = f"{name} (built-in)" if folder is None else str(source)
    try:
        return _load(name, text, folder, label)
    except ParameterError as e:
        raise CampaignError(f"campaign {label}: {e}") from None


def _load(name: str, text: str, folder: Path | None, label: str) -> Campaign:
    from machine import faults as F
    from hil import scenario as scn_mod

    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CampaignError(f"TOML syntax error: {e}") from None
    for key in raw:
        if key not in TOP_FIELDS:
            raise CampaignError(f"{key}: unknown field; fields: {', '.join(TOP_FIELDS)}"
                                f"{_did_you_mean(key, TOP_FIELDS)}")
    description = raw.get("description", "")
    base = raw.get("scenario", scn_mod.DEFAULT)
    for key, v in (("description", description), ("scenario", base)):
        if not isinstance(v, str):
            raise CampaignError(f"{key}: must be a string, got {v!r}")
    if folder is not None and base not in scn_mod.builtin_names():
        base = str((folder / base).resolve())
    runner = raw.get("runner", "inprocess")
    if runner not in RUNNERS:
        raise CampaignError(f"runner: must be one of {', '.join(RUNNERS)}, got {runner!r}"
                            f"{_did_you_mean(runner, RUNNERS)}")
    report = raw.get("report", "faults" if "faults" in raw else "runs")
    if report not in REPORTS:
        raise CampaignError(f"report: must be one of {', '.join(REPORTS)}, got {report!r}"
                            f"{_did_you_mean(report, REPORTS)}")
    repeats = _check_int(raw, "repeats", 1, 1)
    common = raw.get("set", {})
    if not isinstance(common, dict):
        raise CampaignError(f"set: must be a table [set] of overrides, got {common!r}")
    common_sets = _sets_of(common, "set")
    axes = _axes(raw)
    if repeats > 1:
        axes.append([_Element(f"r{i}", repeat=i) for i in range(repeats)])
    runs, seen = [], {}
    for combo in itertools.product(*axes) if axes else [()]:
        sets = common_sets + tuple(s for e in combo for s in e.sets)
        faults = tuple(f for e in combo for f in e.faults)
        run_name = "-".join(e.label for e in combo) or name
        group = "-".join(e.label for e in combo if not e.fault_axis)
        repeat = next((e.repeat for e in combo if e.repeat is not None), 0)
        try:
            scn = scn_mod.load(base, sets, validate_fault=F.validate)
        except ParameterError as e:
            raise CampaignError(f"run {run_name}: {e}") from None
        scn.data["faults"] = list(scn.data["faults"]) + [dict(f) for f in faults]
        parsed = F.parse_all(scn.data["faults"])
        bus = [str(f) for f in parsed if f.where == "bus"]
        if runner == "inprocess" and bus:
            raise CampaignError(f"run {run_name}: the inprocess runner has no bus for the bus faults "
                                f"{', '.join(bus)}; use runner = \"bench\"")
        if runner == "inprocess" and scn.data["run"]["time"] == "realtime":
            raise CampaignError(f"run {run_name}: run.time = realtime needs runner = \"bench\"")
        scn.name = run_name
        digest = _digest(scn.data, runner, repeat)
        if digest in seen:
            raise CampaignError(f"runs {seen[digest]} and {run_name} are the same run (same resolved scenario)")
        seen[digest] = run_name
        rid = f"{_slug(run_name)}-{digest}"
        runs.append(RunPlan(rid, run_name, sets, faults, repeat, group, scn.data["run"]["time"] == "realtime",
                            scn.dumps()))
    return Campaign(name, label, description, base, runner, report, runs, text)


def list_builtin() -> list[tuple[str, str, int, str]]:
    """(name, description, number of runs, runner) of every built-in campaign."""
    out = []
    for n in builtin_names():
        c = load(n)
        out.append((n, c.description, len(c.runs), c.runner))
    return out


# ---------------------------------------------------------------------------------------------- one run
def _task(c: Campaign, plan: RunPlan, out: Path) -> dict:
    return {"id": plan.id, "name": plan.name, "campaign": c.name, "runner": c.runner, "sets": list(plan.sets),
            "faults": [dict(f) for f in plan.faults], "repeat": plan.repeat, "group": plan.group,
            "scenario_toml": plan.scenario_toml, "out": str(out / "runs" / plan.id),
            "realtime": plan.realtime}


class _Probe:
    """What the plant process measures in ``hil run``, for an in-process loop: relief events, the true peak
    and lowest chamber pressure, and per fault window (``hil.run.faulting.WindowStats``); it wraps the
    board's ``step``."""

    def __init__(self, loop):
        from hil.run import faulting
        from machine import layout as L

        self.s, self.L = loop.plant.s, L
        self.windows = faulting.WindowStats()
        self.relief_events, self._open = 0, False
        self._relief = self.s[L.S_RELIEF:L.S_RELIEF + 3].copy()
        self.p_max, self.p_min = -math.inf, math.inf
        self._seen = 0
        step = loop.board.step

        def stepped():
            events = loop.fault_events
            for ev in events[self._seen:]:
                self.windows.on_event(ev, self.relief_events, 0)
            self._seen = len(events)
            step()
            self._after()
        loop.board.step = stepped

    def _after(self) -> None:
        s, L = self.s, self.L
        rel = s[L.S_RELIEF:L.S_RELIEF + 3]
        opened = bool((rel > self._relief).any())
        self._relief[:] = rel
        if opened and not self._open:
            self.relief_events += 1
        self._open = opened
        p_cyl = s[L.S_P_CYL:L.S_P_CYL + 4]
        p = max(float(p_cyl.max()), float(s[L.S_P_LINE:L.S_P_LINE + 2].max()))
        self.p_max = max(self.p_max, p)
        self.p_min = min(self.p_min, float(p_cyl.min()))
        if self.windows.active:
            self.windows.sample(p / 1e6)


def _run_inprocess(scn, out: Path) -> dict:
    """The run on hil.lockstep, with the bench summary's fields (truth pressures, reliefs, fault effects)."""
    from machine import faults as F
    from machine import params
    from hil.lockstep import ClosedLoop, summary, write_recording
    from hil.run import faulting
    from machine import layout as L

    P = params.load(scn.params_overrides())
    faults = F.parse_all(scn.data["faults"])
    loop = ClosedLoop(scn.run_spec(P), P, faults=faults)
    probe = _Probe(loop)
    r = loop.run()
    write_recording(r, out / "run.mcap")
    s = {"status": "ok", "failure": None, **summary(r)}
    dt = float(r.t[1] - r.t[0]) if len(r.t) > 1 else loop.plant.io_period
    s["pressure_MPa"] = {"max": probe.p_max / 1e6, "min_chamber": probe.p_min / 1e6}
    s["safety"] = {"watchdog_trips": 0, "relief_events": probe.relief_events,
                   "relief_volume_l": (loop.plant.s[L.S_RELIEF:L.S_RELIEF + 3] * 1e3).tolist()}
    s["faults"] = faulting.merge(faults, probe.windows.finish(probe.relief_events, 0),
                                 faulting.tracking_effects(faults, r.log, dt), [])
    s["events"] = [faulting.event_record(ev, "plant") for ev in r.extra["fault_events"]]
    s["scenario"] = scn.to_dict()
    return s


def _run_bench(scn, out: Path) -> dict:
    from hil.run.supervisor import RunFailure, Supervisor

    try:
        return Supervisor(scn, out, progress=None, stream=io.StringIO()).run()
    except RunFailure as e:
        try:
            return json.loads((out / "summary.json").read_text())
        except (OSError, ValueError):
            return {"status": "failed", "failure": str(e)}


def run_one(task: dict) -> dict:
    """Run one campaign run (a ``_task`` dict) into its directory; returns its results.csv row. Picklable, for
    worker processes and Dask workers; a failing run gives a failed row, never an exception."""
    from machine import faults as F
    from hil import scenario as scn_mod

    out = Path(task["out"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").unlink(missing_ok=True)
    (out / "scenario.toml").write_text(task["scenario_toml"])
    t0 = time.perf_counter()
    try:
        scn = scn_mod.load(out / "scenario.toml", validate_fault=F.validate)
        scn.name = task["name"]
        s = _run_bench(scn, out) if task["runner"] == "bench" else _run_inprocess(scn, out)
    except KeyboardInterrupt:
        raise
    except Exception as e:                      # noqa: BLE001 - a run's failure is its row, not the campaign's
        s = {"status": "failed", "failure": f"{type(e).__name__}: {e}"}
    s["campaign"] = {k: task[k] for k in ("campaign", "id", "name", "runner", "sets", "faults", "repeat", "group")}
    s["campaign"]["wall_s"] = time.perf_counter() - t0
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(s, indent=1, default=float))
    tmp.replace(out / "summary.json")
    return row_of(s)


def _finished(run_dir: Path, rid: str) -> dict | None:
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return s if (s.get("campaign") or {}).get("id") == rid else None


# ---------------------------------------------------------------------------------------------- results
def _get(d: Any, *keys) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def row_of(s: dict) -> dict:
    """The results.csv row of a run's summary."""
    c, scn = s.get("campaign", {}), s.get("scenario") or {}
    faults = s.get("faults") or []
    first = faults[0] if faults else {}
    row = {"id": c.get("id"), "name": c.get("name"), "status": s.get("status"), "failure": s.get("failure") or "",
           "runner": c.get("runner"), "overrides": " ".join(c.get("sets") or []),
           "faults": " ".join(_fault_text(f) for f in (c.get("faults") or [])), "seed": _get(scn, "run", "seed"),
           "repeat": c.get("repeat"), "group": c.get("group"), "controller": _get(scn, "system", "controller"),
           "supply": _get(scn, "system", "supply"), "load_kg": _get(scn, "load", "mass_kg"),
           "speed": _get(scn, "trajectory", "speed"), "direction": _get(scn, "trajectory", "direction"),
           "period_s": _get(scn, "trajectory", "period_s")}
    for k in ("E_PM", "E_IN", "E_OUT"):
        row[f"{k}_kJ"] = _get(s, "energy_kJ", k)
        row[f"{k}_measured_kJ"] = _get(s, "energy_measured_kJ", k)
    for k in ("lift_rms_mm", "tilt_rms_mm", "lift_max_mm", "tilt_max_mm"):
        row[k] = _get(s, "tracking", k)
    row["p_max_MPa"], row["p_min_chamber_MPa"] = _get(s, "pressure_MPa", "max"), _get(s, "pressure_MPa", "min_chamber")
    for a in ("lift", "tilt"):
        row[f"cavitation_{a}_s"] = _get(s, "cavitation_s", a)
    row["watchdog_trips"], row["relief_events"] = (_get(s, "safety", k) for k in ("watchdog_trips", "relief_events"))
    trips = [e.get("t_s") for e in s.get("events") or [] if e.get("kind") == "watchdog_trip"]
    row["watchdog_first_s"] = min(trips) if trips else None
    vol = _get(s, "safety", "relief_volume_l")
    row["relief_volume_l"] = sum(vol) if vol else None
    row["sim_s"], row["rtf"] = _get(s, "timing", "sim_s"), _get(s, "timing", "rtf")
    row["wall_s"] = c.get("wall_s")
    row["fault_kind"], row["fault_target"] = first.get("kind"), first.get("target")
    row["fault_p_max_MPa"] = first.get("p_max_MPa")
    row["fault_relief_events"], row["fault_watchdog_trips"] = first.get("relief_events"), first.get("watchdog_trips")
    for a in ("lift", "tilt"):
        row[f"{a}_rms_before_mm"] = _get(first, "tracking_before_mm", f"{a}_rms_mm")
        row[f"{a}_rms_during_mm"] = _get(first, "tracking_during_mm", f"{a}_rms_mm")
    return row


def _fault_text(table: dict) -> str:
    from machine import faults as F

    try:
        return str(F.parse(table))
    except ParameterError:
        return json.dumps(table)


def write_csv(rows: list[dict], path: Path) -> None:
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ---------------------------------------------------------------------------------------------- report
def _ok(rows):
    return [r for r in rows if r["status"] == "ok"]


def _mean(xs):
    xs = [x for x in xs if isinstance(x, (int, float))]
    return sum(xs) / len(xs) if xs else float("nan")


def _system(r: dict) -> str:
    return f"{r['controller']}_{'1pS' if r['supply'] == 'common' else '2pS'}"


def _table7_markdown(rows: list[dict]) -> str:
    from machine import params
    from hil import report

    groups: dict = {}
    for r in _ok(rows):
        sys_ = ("prop" if r["controller"] == "proportional" else "dvs") + _system(r)[-4:]
        key = (r["speed"], r["direction"], str(int(round(r["load_kg"]))), sys_)
        groups.setdefault(key, []).append([r[f"{k}_measured_kJ"] for k in ("E_PM", "E_IN", "E_OUT")])
    table: dict = {}
    for (sp, d, ld, sys_), es in groups.items():
        table.setdefault(sp, {}).setdefault(d, {}).setdefault(ld, {})[sys_] = [_mean(col) for col in zip(*es)]
    cases = [b for sp in table.values() for d in sp.values() for b in d.values()
             if all(s in b for s in report.SYSTEMS)]
    order = sum(report.ordering_ok(b) for b in cases)
    head = (f"Energies from the sensors as the thesis measured them (7.3), mean over repeats and seeds. The thesis's "
            f"ordering (DVS 2 pS lowest E_PM, proportional 1 pS highest) holds in {order} of {len(cases)} cases.\n\n")
    return head + report.markdown(table, params.load()["thesis_results"])


def _simulation_markdown(rows: list[dict]) -> str:
    from hil import experiment
    from machine import params

    table: dict = {}
    for r in _ok(rows):
        key = (r["load_kg"], r["period_s"], r["seed"], r["repeat"])
        table.setdefault(_system(r), {})[key] = {"energy": {k: r[f"{k}_kJ"] * 1e3 for k in ("E_PM", "E_IN", "E_OUT")}}
    text = experiment.simulation_markdown(table)
    tot = {s: sum(v["energy"]["E_PM"] for v in rows_.values()) for s, rows_ in table.items()}
    head = params.load()["thesis_results"]["headline"]

    def cut(a, b):
        return 100 * (tot[a] - tot[b]) / tot[a] if a in tot and b in tot else float("nan")
    supply = _mean([cut("emulated_prop_1pS", "emulated_prop_2pS"), cut("mbc_orig_1pS", "mbc_orig_2pS")])
    both = cut("emulated_prop_1pS", "mbc_orig_2pS")
    text += ("\n| reduction of E_PM (totals) | bench | thesis (6, 8) |\n|---|---|---|\n"
             f"| independent supply pressures: 2 pS against 1 pS, mean of emulated proportional and MBC_Orig | "
             f"{supply:.1f} % | {head['simulation_independent_supply_pct']:.0f} % |\n"
             f"| both: MBC_Orig 2 pS against emulated proportional 1 pS | {both:.1f} % | "
             f"{head['simulation_both_pct']:.0f} % |\n")
    return text


def _f(v, fmt=".2f") -> str:
    return format(v, fmt) if isinstance(v, (int, float)) and math.isfinite(v) else "-"


def _verdict(r: dict, ref: dict | None) -> str:
    """A one-phrase outcome of a fault run: failure, safe state, relief, degraded tracking, energy, or none."""
    if r["status"] != "ok":
        return "run failed"
    parts = []
    if (r["watchdog_trips"] or 0) > 0:
        first = r.get("watchdog_first_s")
        before = isinstance(first, float) and _fault_at(r) is not None and first < _fault_at(r)
        parts.append(f"watchdog: safe state at {_f(first, '.2f')} s{' (before the fault)' if before else ''}")
    if (r["fault_relief_events"] or 0) > 0:
        parts.append("relief opened")
    for a in ("lift", "tilt"):
        b, d = r[f"{a}_rms_before_mm"], r[f"{a}_rms_during_mm"]
        if isinstance(b, (int, float)) and isinstance(d, (int, float)) and d > 1.5 * b + 0.5:
            parts.append(f"{a} tracking x{d / b:.1f}" if 0 < b and d < 100 * b else f"{a} tracking x>100")
    if ref and isinstance(ref.get("E_PM_kJ"), (int, float)) and isinstance(r["E_PM_kJ"], (int, float)):
        de = 100 * (r["E_PM_kJ"] - ref["E_PM_kJ"]) / ref["E_PM_kJ"]
        if abs(de) >= 5.0:
            parts.append(f"E_PM {de:+.0f} %")
    return ", ".join(parts) or "no clear effect"


def _fault_at(r: dict) -> float | None:
    m = re.search(r"@([0-9.eE+-]+?)(?:-|,|$)", r["faults"] or "")
    return float(m[1]) if m else None


def _faults_markdown(rows: list[dict]) -> str:
    from machine import faults as F

    refs = {r["group"]: r for r in rows if not r["faults"] and r["status"] == "ok"}
    ref_of = {r["id"]: refs.get(r["group"]) for r in rows}
    lines = ["Per fault run: the peak pressure, relief events and watchdog trips while the fault was active (as the "
             "plant measures them: `-` for faults the controller process applies, on the frames it sends or on its "
             "own timing); the tracking error (RMS, as the controller measures it) in the second before the fault "
             "and while it was active; E_PM and E_IN of the whole run against the healthy reference run of the same "
             "combination. Outcome: watchdog trips (and when), relief events, tracking during > 1.5 x before + "
             "0.5 mm, |E_PM change| >= 5 %.", ""]
    for r in rows:
        if not r["faults"]:
            lines.append(f"Healthy reference `{r['name']}`: {r['status']}, E_PM {_f(r['E_PM_kJ'])} kJ, E_IN "
                         f"{_f(r['E_IN_kJ'])} kJ, p_max {_f(r['p_max_MPa'])} MPa, tracking RMS lift "
                         f"{_f(r['lift_rms_mm'])} / tilt {_f(r['tilt_rms_mm'])} mm, relief events "
                         f"{r['relief_events']}, watchdog trips {r['watchdog_trips']}.")
    head = ("| run | fault | status | p_max [MPa] | relief | watchdog | lift RMS before / during [mm] | "
            "tilt RMS before / during [mm] | E_PM [kJ] (vs healthy) | E_IN [kJ] | outcome |")
    for where in F.WHERE:
        sel = [r for r in rows if r["faults"] and getattr(F.KINDS.get(r["fault_kind"]), "where", F.WHERE[0]) == where]
        if not sel:
            continue
        lines += ["", f"### {where} faults", "", head, "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in sorted(sel, key=lambda r: (list(F.KINDS).index(r["fault_kind"]) if r["fault_kind"] in F.KINDS
                                            else 99, r["fault_target"] or "", r["name"])):
            ref = ref_of.get(r["id"])
            de = (f" ({100 * (r['E_PM_kJ'] - ref['E_PM_kJ']) / ref['E_PM_kJ']:+.1f} %)"
                  if ref and isinstance(r["E_PM_kJ"], (int, float)) else "")
            lines.append(f"| {r['name']} | `{r['faults']}` | {r['status']} | {_f(r['fault_p_max_MPa'])} | "
                         f"{_f(r['fault_relief_events'], 'd')} | {_f(r['fault_watchdog_trips'], 'd')} | "
                         f"{_f(r['lift_rms_before_mm'])} / {_f(r['lift_rms_during_mm'])} | "
                         f"{_f(r['tilt_rms_before_mm'])} / {_f(r['tilt_rms_during_mm'])} | "
                         f"{_f(r['E_PM_kJ'])}{de} | {_f(r['E_IN_kJ'])} | {_verdict(r, ref)} |")
    return "\n".join(lines) + "\n"


def _runs_markdown(rows: list[dict]) -> str:
    lines = ["| run | status | E_PM [kJ] | E_IN [kJ] | E_OUT [kJ] | lift RMS [mm] | tilt RMS [mm] | p_max [MPa] | "
             "relief | wall [s] |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['name']} | {r['status']} | {_f(r['E_PM_kJ'])} | {_f(r['E_IN_kJ'])} | {_f(r['E_OUT_kJ'])} | "
                     f"{_f(r['lift_rms_mm'])} | {_f(r['tilt_rms_mm'])} | {_f(r['p_max_MPa'])} | "
                     f"{r['relief_events'] if r['relief_events'] is not None else '-'} | {_f(r['wall_s'], '.1f')} |")
    return "\n".join(lines) + "\n"


def report_markdown(c: Campaign, rows: list[dict], note: str = "") -> str:
    """DIR/report.md: the campaign's report (``c.report``) and the failed runs."""
    ok = len(_ok(rows))
    lines = [f"# Campaign {c.name}", "", c.description, "",
             f"{len(rows)} runs ({ok} ok, {len(rows) - ok} failed), runner {c.runner}, base scenario "
             f"`{Path(c.scenario).name if os.sep in c.scenario else c.scenario}`. {note}".rstrip(), ""]
    body = {"table7": _table7_markdown, "simulation": _simulation_markdown, "faults": _faults_markdown,
            "runs": _runs_markdown}[c.report](rows)
    lines.append(body)
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += ["## Failed runs", "", "| run | failure |", "|---|---|"]
        lines += [f"| {r['name']} | {str(r['failure']).replace('|', '/')} |" for r in failed]
    return "\n".join(lines).rstrip() + "\n"


# ---------------------------------------------------------------------------------------------- executors
class Progress:
    """Runs done / total with the elapsed time and an ETA from the runs executed so far (one line per run when
    the stream is not a terminal)."""

    def __init__(self, total: int, skipped: int, stream=sys.stderr, quiet: bool = False):
        self.total, self.done, self.failed, self.todo = total, skipped, 0, total - skipped
        self.ran, self.t0, self.stream, self.quiet = 0, time.perf_counter(), stream, quiet
        self.tty = hasattr(stream, "isatty") and stream.isatty()

    def update(self, row: dict) -> None:
        self.done += 1
        self.ran += 1
        self.failed += row["status"] != "ok"
        if self.quiet:
            return
        el = time.perf_counter() - self.t0
        eta = el / self.ran * (self.todo - self.ran)
        text = (f"{self.done}/{self.total} runs, {self.failed} failed, {_clock(el)} elapsed, ETA {_clock(eta)}")
        if self.tty:
            n = int(30 * self.done / self.total)
            print(f"\r  [{'#' * n}{'.' * (30 - n)}] {text}  ", end="", file=self.stream, flush=True)
        else:
            print(f"  {text}: {row['name']} {row['status']}", file=self.stream, flush=True)

    def close(self) -> None:
        if self.tty and not self.quiet and self.ran:
            print(file=self.stream)


def _clock(s: float) -> str:
    s = int(round(s))
    return f"{s // 60}:{s % 60:02d}"


def _failed_row(task: dict, why: str) -> dict:
    return {**{k: None for k in COLUMNS}, "id": task["id"], "name": task["name"], "status": "failed",
            "failure": why, "runner": task["runner"], "overrides": " ".join(task["sets"]),
            "faults": " ".join(_fault_text(f) for f in task["faults"]), "repeat": task["repeat"],
            "group": task["group"]}


def _run_local(tasks: list[dict], jobs: int, done: Callable[[dict], None]) -> None:
    if jobs == 1:
        for t in tasks:
            done(run_one(t))
        return
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor, as_completed

    with ProcessPoolExecutor(max_workers=jobs, mp_context=mp.get_context("spawn")) as pool:
        futures = {pool.submit(run_one, t): t for t in tasks}
        try:
            for fut in as_completed(futures):
                try:
                    done(fut.result())
                except Exception as e:          # noqa: BLE001 - a lost worker fails its run only
                    done(_failed_row(futures[fut], f"worker lost: {type(e).__name__}: {e}"))
        except KeyboardInterrupt:
            for fut in futures:
                fut.cancel()
            raise


def _run_dask(tasks: list[dict], address: str, done: Callable[[dict], None]) -> None:
    try:
        from distributed import Client, as_completed
    except ImportError:
        raise CampaignError("--executor dask:// needs Dask distributed: pip install 'dh-hil-bench[dask]'") from None
    try:
        client = Client(address, timeout=30)
    except (OSError, TimeoutError) as e:
        raise CampaignError(f"--executor: no Dask scheduler at {address}: {e}") from None
    with client:
        futures = {client.submit(run_one, t, pure=False): t for t in tasks}
        try:
            for fut in as_completed(list(futures)):
                try:
                    done(fut.result())
                except Exception as e:          # noqa: BLE001 - a lost worker fails its run only
                    done(_failed_row(futures[fut], f"dask: {type(e).__name__}: {e}"))
        except KeyboardInterrupt:
            client.cancel(list(futures))
            raise


def _address(executor: str) -> str | None:
    """None for local, the scheduler's tcp:// address for dask://HOST:PORT."""
    if executor == "local":
        return None
    m = re.fullmatch(r"dask://([^:/\s]+):(\d+)/?", executor)
    if not m:
        raise CampaignError(f"--executor: expected local or dask://HOST:PORT, got {executor!r}")
    return f"tcp://{m[1]}:{m[2]}"


def run(c: Campaign, out: Path, jobs: int = 1, executor: str = "local", retry_failed: bool = False,
        stream=sys.stderr, quiet: bool = False) -> list[dict]:
    """Run the campaign's runs not yet finished into ``out``; write results.csv and report.md; the rows."""
    address = _address(executor)
    if jobs < 1:
        raise CampaignError(f"-j: must be >= 1, got {jobs}")
    out = out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "campaign.toml").write_text(c.text)
    (out / "plan.json").write_text(json.dumps([{"id": p.id, "name": p.name, "sets": p.sets, "faults": p.faults,
                                                "repeat": p.repeat} for p in c.runs], indent=1))
    rows: dict[str, dict] = {}
    tasks = []
    for p in c.runs:
        task = _task(c, p, out)
        s = _finished(Path(task["out"]), p.id)
        if s is not None and (s.get("status") == "ok" or not retry_failed):
            rows[p.id] = row_of(s)
        else:
            tasks.append(task)
    prog = Progress(len(c.runs), len(rows), stream, quiet)
    if not quiet:
        where = "this process" if address is None and jobs == 1 else (f"{jobs} local processes" if address is None
                                                                     else f"Dask scheduler {address}")
        print(f"hil campaign {c.name}: {len(c.runs)} runs, {len(rows)} already finished, {len(tasks)} to run on "
              f"{where}; out {out}", file=stream, flush=True)
    t0, start = time.perf_counter(), time.time()

    def done(row):
        rows[row["id"]] = row
        prog.update(row)
    shared = [t for t in tasks if not t["realtime"]]
    alone = [t for t in tasks if t["realtime"]]
    try:
        if shared:
            (_run_local(shared, jobs, done) if address is None else _run_dask(shared, address, done))
        for t in alone:                 # a realtime run keeps the clock only with the cores to itself
            (_run_local([t], 1, done) if address is None else _run_dask([t], address, done))
    finally:
        prog.close()
        ordered = [rows[p.id] for p in c.runs if p.id in rows]
        write_csv(ordered, out / "results.csv")
        log = out / "invocations.jsonl"
        if prog.ran:
            with open(log, "a") as fh:
                fh.write(json.dumps({"start": time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(start)),
                                     "ran": prog.ran, "failed": prog.failed, "wall_s": time.perf_counter() - t0,
                                     "executor": f"-j {jobs}" if address is None else f"Dask {address}"}) + "\n")
        (out / "report.md").write_text(report_markdown(c, ordered, _invocations(log, ordered)))
    return ordered


def _invocations(log: Path, rows: list[dict]) -> str:
    """The report's line on how the runs were run: each invocation that ran some (DIR/invocations.jsonl)."""
    try:
        done = [json.loads(line) for line in log.read_text().splitlines() if line.strip()]
    except (OSError, ValueError):
        done = []
    ran = "; ".join(f"{d['start']}: {d['ran']} runs in {d['wall_s']:.0f} s wall ({d['executor']})" for d in done)
    own = f"the runs' own wall times add up to {sum(r['wall_s'] or 0.0 for r in rows):.0f} s."
    return f"Invocations that ran runs: {ran}; {own}" if done else own[0].upper() + own[1:]


# ---------------------------------------------------------------------------------------------- command
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="hil campaign", description="Run a campaign: a matrix of scenario runs in "
                                 "parallel, resumable, each with its recording; DIR/results.csv and DIR/report.md.")
    ap.add_argument("campaign", nargs="?", help="a built-in name (--list) or a campaign TOML file")
    ap.add_argument("--out", help="campaign directory (default runs/campaign-<name>); rerunning resumes it")
    ap.add_argument("-j", "--jobs", type=int, default=1, help="local worker processes (default 1)")
    ap.add_argument("--executor", default="local", help="local (default) or dask://HOST:PORT")
    ap.add_argument("--retry-failed", action="store_true", help="run failed runs again (default: keep them)")
    ap.add_argument("--list", action="store_true", help="list the built-in campaigns")
    ap.add_argument("--dry-run", action="store_true", help="print the runs (id, overrides, faults), run nothing")
    ap.add_argument("-q", "--quiet", action="store_true")
    try:
        a = ap.parse_args(argv)
    except SystemExit as exc:
        return 2 if exc.code else 0
    try:
        if a.list:
            rows = list_builtin()
            w = max(len(n) for n, *_ in rows)
            for name, text, n, runner in rows:
                print(f"{name:<{w}}  {n:3d} runs ({runner})  {text}")
            return 0
        if not a.campaign:
            print("hil campaign: name a campaign (hil campaign --list) or a campaign file", file=sys.stderr)
            return 2
        c = load(a.campaign)
        if a.dry_run:
            for p in c.runs:
                faults = " ".join(_fault_text(f) for f in p.faults)
                print(f"{p.id}  {' '.join(p.sets)}{'  faults: ' + faults if faults else ''}")
            print(f"{len(c.runs)} runs ({c.runner})")
            return 0
        out = Path(a.out) if a.out else Path("runs") / f"campaign-{c.name}"
        rows = run(c, out, a.jobs, a.executor, a.retry_failed, quiet=a.quiet)
    except ParameterError as exc:
        print(f"hil campaign: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("\nhil campaign: interrupted; finished runs are kept, run the same command to resume", file=sys.stderr)
        return 130
    failed = [r for r in rows if r["status"] != "ok"]
    if not a.quiet:
        print(f"wrote {out / 'results.csv'} and {out / 'report.md'}; {len(rows) - len(failed)} ok, "
              f"{len(failed)} failed", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())

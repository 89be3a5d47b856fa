"""A campaign file: its schema, its checks, and its expansion into runs.

A campaign is a TOML file (built-ins: ``hil/campaigns/*.toml``, ``hil campaign --list``)::

    description = "..."
    scenario = "circle"          # the base scenario: a built-in name or a .toml path (relative to this file)
    runner = "inprocess"         # inprocess (hil.lockstep, one process) | bench (hil run's process stack)
    report = "runs"              # runs | table7 | simulation | faults (default: faults if [[faults]], else runs)
    repeats = 1                  # runs per combination (lockstep is deterministic: a repeat reproduces)
    seeds = [0, 1]               # optional: every combination once per run.seed
    reference = true             # with [[faults]]: also the healthy run (no fault) of each combination

    params_files = ["simulation"]   # parameter overlays of every run, before [set]: machine/data/overlays/NAME.toml
                                 # or a .toml path (relative to this file), each a table of dotted parameter keys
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
anything runs (a bad field, value or fault is exit 2 with one line naming it). ``load`` also takes the
command line's ``--set`` (overrides of every run, after the file's) and ``--only AXIS=VALUE,...`` (a subset of
an axis: a field axis by its path and values, a named axis by its path and names, ``runs``, ``faults`` and
``seeds`` by their names; a subset's runs keep the ids they have in the whole campaign) and ``param_files``
(``--params``: overlay files after the file's ``params_files``, e.g. ``hil calibrate``'s).
"""

from __future__ import annotations

import itertools
import json
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Sequence

from hil import scenario as scn_mod
from hil import verdict
from hil.campaign.runner import run_id, run_key
from machine import faults as F
from machine import params
from machine.params import ParameterError, did_you_mean, flatten, read_overlay

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

RUNNERS = ("inprocess", "bench")
REPORTS = ("runs", "table7", "simulation", "faults")
TOP_FIELDS = ("description", "scenario", "runner", "report", "repeats", "seeds", "reference", "params_files", "set",
              "matrix", "runs", "faults")
HEALTHY = "healthy"


class CampaignError(ParameterError):
    """A campaign file, override or option that is not valid; the message names where and what."""


# ---------------------------------------------------------------------------------------------- the file
def _builtin_dir():
    return resources.files("hil").joinpath("campaigns")


def builtin_names() -> list[str]:
    """Names of the built-in campaigns (``hil/campaigns/NAME.toml``)."""
    return sorted(f.name[:-5] for f in _builtin_dir().iterdir() if f.name.endswith(".toml"))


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
    """One value of an axis: a label for the run's name, --set overrides, fault tables; ``value`` the field
    value of a field axis (``--only`` picks it by value)."""

    label: str
    sets: tuple[str, ...] = ()
    faults: tuple[dict, ...] = ()
    fault_axis: bool = False
    repeat: int | None = None
    value: Any = None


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
    axes: tuple[tuple[str, str], ...] = ()  # (axis, value) per axis of the campaign: the report counts verdicts by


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
    options: tuple[str, ...] = ()       # the command line's --set and --only, as given


def _sets_of(table: dict, where: str) -> tuple[str, ...]:
    out = []
    for key, v in flatten(table).items():
        try:
            out.append(f"{key}={_value_text(v)}")
        except TypeError:
            raise CampaignError(f"{where}.{key}: must be a string, number, boolean or array, got {v!r}") from None
    return tuple(out)


def _overlay_sets(raw: Any, folder: Path | None, cli_files: tuple = ()) -> tuple[str, ...]:
    """``params_files`` (each machine/data/overlays/NAME.toml, or a .toml path relative to the campaign file),
    then ``cli_files`` (``--params`` paths): every overlay's keys and values checked
    (``machine.params.read_overlay``), as ``params.KEY=VALUE`` overrides in file order."""
    if not isinstance(raw, list) or not all(isinstance(x, str) for x in raw):
        raise CampaignError(f"params_files: must be an array of overlay names or .toml paths, got {raw!r}")
    overlays = resources.files("machine.data").joinpath("overlays")
    paths = []
    for name in raw:
        if name.endswith(".toml"):
            paths.append(Path(name) if folder is None or Path(name).is_absolute() else folder / name)
        else:
            path = overlays.joinpath(f"{name}.toml")
            if not path.is_file():
                names = sorted(f.name[:-5] for f in overlays.iterdir() if f.name.endswith(".toml"))
                raise CampaignError(f"params_files: no overlay {name!r}; machine/data/overlays has "
                                    f"{', '.join(names)}{did_you_mean(name, names)}")
            paths.append(path)
    out = []
    for path in [*paths, *(Path(f) for f in cli_files)]:
        out += [f"params.{k}={_value_text(v)}" for k, v in read_overlay(path).items()]
    return tuple(out)


def _fault_tables(raw: Any, where: str) -> tuple[dict, ...]:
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


def _axes(raw: dict) -> list[tuple[str, list[_Element]]]:
    """The campaign's axes in file order, each with the name ``--only`` knows it by."""
    axes: list[tuple[str, list[_Element]]] = []
    matrix = raw.get("matrix", {})
    if not isinstance(matrix, dict):
        raise CampaignError(f"matrix: must be a table [matrix], got {matrix!r}")

    def walk(tree: dict, prefix: str):
        for key, values in tree.items():
            path = f"{prefix}{key}"
            if isinstance(values, dict):
                walk(values, f"{path}.")
            elif isinstance(values, list) and values and all(isinstance(v, dict) for v in values):
                axes.append((path, _named_axis(values, f"matrix.{path}")))
            elif isinstance(values, list) and values:
                axes.append((path, [_Element(_label(path, v), _sets_of({path: v}, "matrix"), value=v)
                                    for v in values]))
            else:
                raise CampaignError(f"matrix.{path}: must be a non-empty array of values or of override tables, "
                                    f"got {values!r}")
    walk(matrix, "")
    if "runs" in raw:
        if not isinstance(raw["runs"], list) or not raw["runs"]:
            raise CampaignError(f"runs: must be an array of tables ([[runs]]), got {raw['runs']!r}")
        axes.append(("runs", _named_axis(raw["runs"], "runs")))
    if "faults" in raw:
        reference = raw.get("reference", True)
        if not isinstance(reference, bool):
            raise CampaignError(f"reference: must be true or false, got {reference!r}")
        axes.append(("faults", _fault_axis(raw["faults"], reference)))
    if "seeds" in raw:
        seeds = raw["seeds"]
        if not isinstance(seeds, list) or not seeds or not all(isinstance(s, int) and not isinstance(s, bool)
                                                               and s >= 0 for s in seeds):
            raise CampaignError(f"seeds: must be a non-empty array of integers >= 0, got {seeds!r}")
        axes.append(("seeds", [_Element(f"seed{s}", (f"run.seed={s}",), value=s) for s in seeds]))
    return axes


def _shown(e: _Element) -> str:
    """An axis value as ``--only`` takes it."""
    if e.value is None or isinstance(e.value, str):
        return e.label if e.value is None else e.value
    return _value_text(e.value) if isinstance(e.value, bool) else _num(e.value)


def _same(a: Any, b: Any) -> bool:
    return a == b and isinstance(a, bool) == isinstance(b, bool)


def _select(axes: list[tuple[str, list[_Element]]], only: list[str]) -> list[tuple[str, list[_Element]]]:
    """The axes cut to the values of ``--only AXIS=VALUE,...`` (repeated for other axes), in file order."""
    names = [n for n, _ in axes]
    keep: dict[str, list[_Element]] = {}
    for text in only:
        axis, sep, values = (p.strip() for p in text.partition("="))
        if not sep or not axis or not values:
            raise CampaignError(f"--only {text!r}: expected AXIS=VALUE[,VALUE...]")
        if axis not in names:
            raise CampaignError(f"--only {axis}: not an axis of this campaign; axes: {', '.join(names)}"
                                f"{did_you_mean(axis, names)}")
        elements = dict(axes)[axis]
        for v in (v.strip() for v in values.split(",")):
            try:
                value = tomllib.loads(f"v = {v}")["v"]
            except tomllib.TOMLDecodeError:
                value = v
            match = [e for e in elements if _shown(e) == v or (e.value is not None and _same(e.value, value))]
            if not match:
                shown = [_shown(e) for e in elements]
                hint = did_you_mean(v, shown) if isinstance(value, str) else ""
                raise CampaignError(f"--only {axis}: {v!r} is not on the axis; values: {', '.join(shown)}{hint}")
            keep.setdefault(axis, []).extend(match)
    return [(n, [e for e in es if e in keep[n]] if n in keep else es) for n, es in axes]


def _read(source: str | os.PathLike) -> tuple[str, str, Path | None]:
    """(name, text, directory of a file) of a built-in name or a path."""
    if isinstance(source, str) and source in builtin_names():
        return source, _builtin_dir().joinpath(f"{source}.toml").read_text(encoding="utf-8"), None
    path = Path(source)
    if not path.is_file():
        names = builtin_names()
        raise CampaignError(f"unknown campaign {str(source)!r}: not a built-in and not a file; built-ins: "
                            f"{', '.join(names)}{did_you_mean(source, names)}")
    try:
        return path.stem, path.read_text(encoding="utf-8"), path.parent
    except OSError as e:
        raise CampaignError(f"campaign {path}: cannot read: {e.strerror or e}") from None


def load(source: str | os.PathLike, sets: Sequence[str] = (), only: Sequence[str] = (),
         param_files: Sequence[str | os.PathLike] = ()) -> Campaign:
    """Read a campaign (built-in name or .toml path), expand it into runs and check every run's scenario;
    ``sets`` are overrides of every run (``--set``), ``only`` subsets of axes (``--only``), ``param_files``
    parameter overlay files on every run (``--params``, after the file's own ``params``)."""
    name, text, folder = _read(source)
    label = f"{name} (built-in)" if folder is None else str(source)
    try:
        return _load(name, text, folder, label, tuple(sets), list(only), tuple(param_files))
    except ParameterError as e:
        raise CampaignError(f"campaign {label}: {e}") from None


def _load(name: str, text: str, folder: Path | None, label: str, cli_sets: tuple[str, ...],
          only: list[str], cli_files: tuple = ()) -> Campaign:
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise CampaignError(f"TOML syntax error: {e}") from None
    for key in raw:
        if key not in TOP_FIELDS:
            raise CampaignError(f"{key}: unknown field; fields: {', '.join(TOP_FIELDS)}"
                                f"{did_you_mean(key, TOP_FIELDS)}")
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
                            f"{did_you_mean(runner, RUNNERS)}")
    report = raw.get("report", "faults" if "faults" in raw else "runs")
    if report not in REPORTS:
        raise CampaignError(f"report: must be one of {', '.join(REPORTS)}, got {report!r}"
                            f"{did_you_mean(report, REPORTS)}")
    repeats = _check_int(raw, "repeats", 1, 1)
    common = raw.get("set", {})
    if not isinstance(common, dict):
        raise CampaignError(f"set: must be a table [set] of overrides, got {common!r}")
    common_sets = _overlay_sets(raw.get("params_files", []), folder, cli_files) + _sets_of(common, "set")
    selected = _select(_axes(raw), only)
    names = [n for n, _ in selected]
    axes = [es for _, es in selected]
    if repeats > 1:
        names.append("repeats")
        axes.append([_Element(f"r{i}", repeat=i) for i in range(repeats)])
    runs, seen = [], {}
    for combo in itertools.product(*axes) if axes else [()]:
        sets = common_sets + tuple(s for e in combo for s in e.sets) + cli_sets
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
        verdict.check_run(scn.data["checks"], len(parsed), True, f"run {run_name}: ")
        scn.name = run_name
        key = run_key(scn.data, runner, repeat, params.load(scn.params_overrides()))
        if key in seen:
            raise CampaignError(f"runs {seen[key]} and {run_name} are the same run (same resolved scenario)")
        seen[key] = run_name
        realtime = scn.data["run"]["time"] == "realtime"
        runs.append(RunPlan(run_id(run_name, key), run_name, sets, faults, repeat, group, realtime, scn.dumps(),
                            tuple(zip(names, (e.label for e in combo)))))
    options = (tuple(f"--params {f}" for f in cli_files) + tuple(f"--set {s}" for s in cli_sets)
               + tuple(f"--only {o}" for o in only))
    return Campaign(name, label, description, base, runner, report, runs, text, options)


def list_builtin() -> list[tuple[str, str, int, str]]:
    """(name, description, number of runs, runner) of every built-in campaign."""
    out = []
    for n in builtin_names():
        c = load(n)
        out.append((n, c.description, len(c.runs), c.runner))
    return out



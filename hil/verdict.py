"""Verdicts: a scenario's ``[[checks]]`` on a finished run, summary.json's ``checks`` and ``verdict``, JUnit XML.

A check bounds one number of the run, either a figure of summary.json or a reduction of a recorded signal::

    [[checks]]
    name = "lift follows"             # optional (default: what it checks); names differ within a scenario
    metric = "tracking.lift_max_mm"   # a dotted path into summary.json; a list's item as [i]: faults[0].p_max_MPa
    max = 10.0                        # max and/or min: the allowed range, limits included

    [[checks]]
    name = "lift rod side keeps pressure after the fault"
    signal = "/loop.pB[0]"            # a recorded channel's field; an array field's element as [i]
    reduce = "min"                    # max | min | rms | final, over the window
    from_fault = 0                    # optional: the window counts from the start of the run's faults[0]
    from_s = 0.5                      # optional window from_s <= t < to_s [s] (run time, or from the fault)
    to_s = 1.5
    min = 0.3e6                       # a signal is in its channel's units (SI: Pa, m, m/s)

A metric path whose section or field summary.json never has is refused before the run (``check_table``:
sections and fields of ``SUMMARY_FIELDS``; sections with run-dependent keys, ``OPEN_SECTIONS``, are looked up
after it); so is a signal on a standard channel (``recordings.channels``) without that field or element.
What can only be known after the run (a channel the recording lacks, a fault that never started, an empty
window, a figure the runner did not give) is that check's error: it fails, with the reason.

Signal times: a lockstep recording is in simulated time (log time); a realtime one takes a channel's ``t``
field where it has one, else the time since the channel's first sample. ``evaluate`` gives summary.json's
``checks`` (name, what, limit, value, passed, and error when it could not be evaluated) and ``verdict``:
``pass`` (every check passed), ``fail`` (one did not, or the run itself failed), ``none`` (no checks).
``hil run`` exits ``EXIT_CHECK_FAILED`` (4) on ``fail`` after a run that itself went well.
"""

from __future__ import annotations

import math
import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from machine.params import ParameterError, did_you_mean
from recordings import channels as C
from recordings.mcap_file import RecordingError
from recordings.reader import Reader

EXIT_CHECK_FAILED = 4           # hil run's (and hil campaign's) exit status when a check failed
REDUCTIONS = ("max", "min", "rms", "final")
FIELDS = ("name", "metric", "signal", "reduce", "from_s", "to_s", "from_fault", "max", "min")
T_EPS = 1e-9                    # [s] a sample at a window's edge belongs to it despite float rounding

#: summary.json's sections of fixed fields (a metric outside them is refused before the run)
SUMMARY_FIELDS = {
    "energy_kJ": ("E_PM", "E_IN", "E_OUT", "E_IN_lines", "E_OUT_cylinders"),
    "energy_measured_kJ": ("E_PM", "E_IN", "E_OUT"),
    "tracking": ("lift_rms_mm", "tilt_rms_mm", "lift_max_mm", "tilt_max_mm"),
    "pressure_MPa": ("max", "min_chamber"),
    "cavitation_s": ("lift", "tilt"),
    "safety": ("watchdog_trips", "relief_events", "relief_volume_l", "foreign_command_frames", "violations",
               "violation_count"),
}
#: sections whose keys depend on the run (the runner, the faults, the processes): looked up after it
OPEN_SECTIONS = ("energy_kJ_detail", "losses_kJ", "modes", "timing", "faults", "events", "bus", "processes",
                 "process_status", "controller")

_STEP = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)$")
_SIGNAL = re.compile(r"(/[A-Za-z0-9_/]*[A-Za-z0-9_])\.([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?$")


class CheckError(ParameterError):
    """A check table that is not valid; the message names the field and what is allowed."""


# ---------------------------------------------------------------------------------------------- the tables
def _path_steps(path: str) -> list[str | int] | None:
    """``faults[0].p_max_MPa`` -> ['faults', 0, 'p_max_MPa']; None when it is no such path."""
    steps: list[str | int] = []
    for part in path.split("."):
        m = _STEP.match(part)
        if not m:
            return None
        steps.append(m[1])
        steps += [int(i) for i in re.findall(r"\[(\d+)\]", m[2])]
    return steps


def _check_metric(path: Any, where: str) -> None:
    if not isinstance(path, str) or _path_steps(path) is None:
        raise CheckError(f"{where}.metric: must be a dotted path into summary.json such as tracking.lift_max_mm "
                         f"(a list's item as [i]), got {path!r}")
    steps = _path_steps(path)
    section = steps[0]
    sections = (*SUMMARY_FIELDS, *OPEN_SECTIONS)
    if section not in sections:
        raise CheckError(f"{where}.metric: {path!r}: summary.json has no section {section!r}; sections: "
                         f"{', '.join(sections)}{did_you_mean(section, sections)}")
    if section in SUMMARY_FIELDS:
        fields = SUMMARY_FIELDS[section]
        if len(steps) < 2:
            raise CheckError(f"{where}.metric: {path!r} is a table; name one of its fields: {', '.join(fields)}")
        if steps[1] not in fields:
            raise CheckError(f"{where}.metric: {path!r}: [{section}] of summary.json has no {steps[1]!r}; fields: "
                             f"{', '.join(fields)}{did_you_mean(steps[1], fields)}")


def _check_signal(text: Any, where: str) -> None:
    m = _SIGNAL.match(text) if isinstance(text, str) else None
    if not m:
        raise CheckError(f"{where}.signal: must be a channel's field such as /loop.pA[0] (TOPIC.FIELD, an array "
                         f"field's element as [i]), got {text!r}")
    topic, name, index = m[1], m[2], m[3]
    spec = C.STANDARD.get(topic)
    if spec is None:
        return                                  # a controller's own channel: known only in the recording
    if spec.kind != "packed":
        packed = [t for t, s in C.STANDARD.items() if s.kind == "packed"]
        raise CheckError(f"{where}.signal: {topic} holds no samples to reduce; channels of samples: "
                         f"{', '.join(packed)}")
    if name not in spec.fields:
        raise CheckError(f"{where}.signal: {topic} has no field {name!r}; fields: {', '.join(spec.fields)}"
                         f"{did_you_mean(name, list(spec.fields))}")
    n = C.field_slices(spec.fields)[name]
    size = n.stop - n.start
    if "[" in spec.fields[name] and index is None:
        raise CheckError(f"{where}.signal: {topic}.{name} is an array of {size}; name an element, e.g. "
                         f"{topic}.{name}[0]")
    if index is not None and "[" not in spec.fields[name]:
        raise CheckError(f"{where}.signal: {topic}.{name} is one number, not an array; drop [{index}]")
    if index is not None and int(index) >= size:
        raise CheckError(f"{where}.signal: {topic}.{name}[{index}]: the array has {size} elements (0..{size - 1})")


def _number(table: dict, key: str, where: str, lo: float | None = None) -> None:
    v = table.get(key)
    if v is None:
        return
    if not (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)) or \
            (lo is not None and v < lo):
        what = "a number" if lo is None else f"a number >= {lo:g}"
        raise CheckError(f"{where}.{key}: must be {what}, got {v!r}")
    table[key] = float(v)


def check_table(raw: Any, where: str) -> dict:
    """One ``[[checks]]`` table, checked and normalised (numbers as floats, the default name filled in);
    ``where`` (``checks[i]``) starts the message of a ``CheckError``."""
    if not isinstance(raw, dict):
        raise CheckError(f"{where}: must be a table with a metric or a signal and max and/or min, got {raw!r}")
    for key in raw:
        if key not in FIELDS:
            raise CheckError(f"{where}.{key}: unknown field; fields of a check: {', '.join(FIELDS)}"
                             f"{did_you_mean(key, FIELDS)}")
    t = dict(raw)
    if ("metric" in t) == ("signal" in t):
        raise CheckError(f"{where}: give either metric (a path into summary.json) or signal (a channel's field), "
                         f"{'not both' if 'metric' in t else 'got neither'}")
    if "metric" in t:
        _check_metric(t["metric"], where)
        for key in ("reduce", "from_s", "to_s", "from_fault"):
            if key in t:
                raise CheckError(f"{where}.{key}: only for a signal; a metric is one number of summary.json")
    else:
        _check_signal(t["signal"], where)
        if "reduce" not in t:
            raise CheckError(f"{where}.reduce: missing; a signal is reduced by one of {', '.join(REDUCTIONS)}")
        if t["reduce"] not in REDUCTIONS:
            raise CheckError(f"{where}.reduce: must be one of {', '.join(REDUCTIONS)}, got {t['reduce']!r}"
                             f"{did_you_mean(t['reduce'], REDUCTIONS)}")
        ff = t.get("from_fault")
        if ff is not None and (not isinstance(ff, int) or isinstance(ff, bool) or ff < 0):
            raise CheckError(f"{where}.from_fault: must be a fault's index (an integer >= 0), got {ff!r}")
        lo = None if ff is not None else 0.0            # before a fault's start: negative
        _number(t, "from_s", where, lo)
        _number(t, "to_s", where, lo)
        if t.get("from_s") is not None and t.get("to_s") is not None and t["to_s"] <= t["from_s"]:
            raise CheckError(f"{where}.to_s: must be after from_s ({t['from_s']:g}), got {t['to_s']:g}")
    _number(t, "max", where)
    _number(t, "min", where)
    if "max" not in t and "min" not in t:
        raise CheckError(f"{where}: give max and/or min, the limits of the value")
    if "max" in t and "min" in t and t["min"] > t["max"]:
        raise CheckError(f"{where}.min: must be at most max ({t['max']:g}), got {t['min']:g}")
    if "name" in t and (not isinstance(t["name"], str) or not t["name"].strip()):
        raise CheckError(f"{where}.name: must be a non-empty string, got {t['name']!r}")
    t.setdefault("name", t.get("metric") or f"{t['reduce']} {t['signal']}")
    return {k: t[k] for k in FIELDS if k in t}


def check_tables(raw: Any, where: str = "checks") -> list[dict]:
    """The ``[[checks]]`` array, each table checked, names distinct."""
    if not isinstance(raw, list):
        raise CheckError(f"{where}: must be an array of tables ([[checks]]), got {raw!r}")
    out = [check_table(t, f"{where}[{i}]") for i, t in enumerate(raw)]
    seen: dict[str, int] = {}
    for i, t in enumerate(out):
        if t["name"] in seen:
            raise CheckError(f"{where}[{i}].name: {t['name']!r} is also {where}[{seen[t['name']]}]'s name; "
                             f"give each check its own name")
        seen[t["name"]] = i
    return out


def check_run(checks: Sequence[dict], n_faults: int, record: bool, where: str = "") -> None:
    """What the run must give the checks, before it starts: the faults ``from_fault`` names, the recording."""
    for i, t in enumerate(checks):
        ff = t.get("from_fault")
        if ff is not None and ff >= n_faults:
            have = f"faults 0..{n_faults - 1}" if n_faults else "no faults"
            raise CheckError(f"{where}checks[{i}].from_fault: the run has {have}, got {ff}")
        if "signal" in t and not record:
            raise CheckError(f"{where}checks[{i}].signal: needs the run's recording; run without --no-record")


# ---------------------------------------------------------------------------------------------- evaluation
class _NoValue(Exception):
    """A check that cannot be evaluated on this run (its error)."""


def _limit(t: dict) -> dict:
    return {k: t[k] for k in ("min", "max") if k in t}


def _limit_text(limit: dict) -> str:
    if "min" in limit and "max" in limit:
        return f"{limit['min']:.6g}..{limit['max']:.6g}"
    return f">= {limit['min']:.6g}" if "min" in limit else f"<= {limit['max']:.6g}"


def _metric(summary: dict, path: str) -> float:
    v: Any = summary
    for step in _path_steps(path):
        if isinstance(step, int):
            if not isinstance(v, list) or step >= len(v):
                raise _NoValue(f"summary.json has no item [{step}] on the way to {path}")
        elif not isinstance(v, dict) or step not in v:
            raise _NoValue(f"summary.json has no {step!r} on the way to {path}")
        v = v[step]
    if v is None:
        raise _NoValue(f"{path} has no value in this run (n/a)")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise _NoValue(f"{path} is not a number: {v!r}")
    return float(v)


def _fault_start(summary: dict, index: int) -> float:
    faults = summary.get("faults") or []
    if index >= len(faults):
        raise _NoValue(f"the run has no faults[{index}]")
    f = faults[index]
    start = f.get("started_s", f.get("at_s"))
    if start is None:
        raise _NoValue(f"faults[{index}] did not start in this run")
    return float(start)


def _times(reader: Reader, cols: dict, n: int) -> np.ndarray:
    if reader.epoch == "sim":
        return cols["_log_time_ns"].astype(np.float64) / 1e9
    if "t" in cols and cols["t"].ndim == 1:
        return cols["t"].astype(np.float64)
    lt = cols["_log_time_ns"].astype(np.int64)
    return (lt - lt[0]).astype(np.float64) / 1e9 if n else np.zeros(0)


def _signal(t: dict, summary: dict, reader: Reader | None, columns: dict) -> tuple[float, str]:
    topic, name, index = _SIGNAL.match(t["signal"]).groups()
    start = _fault_start(summary, t["from_fault"]) if t.get("from_fault") is not None else 0.0
    lo = start + t["from_s"] if t.get("from_s") is not None else (start if t.get("from_fault") is not None else None)
    hi = start + t["to_s"] if t.get("to_s") is not None else None
    window = ""
    if lo is not None or hi is not None:
        window = f" over {lo if lo is not None else 0.0:.6g}..{f'{hi:.6g}' if hi is not None else 'end'} s"
        if t.get("from_fault") is not None:
            window += f" (faults[{t['from_fault']}] from {start:.6g} s)"
    what = f"{t['reduce']} of {t['signal']}{window}"
    if reader is None:
        raise _NoValue("the run has no recording")
    if topic not in columns:
        try:
            columns[topic] = reader.to_arrays(topic)
        except KeyError:
            raise _NoValue(f"the recording has no channel {topic}") from None
        except RecordingError as e:
            raise _NoValue(f"channel {topic} cannot be read: {e}") from None
    cols = columns[topic]
    if name not in cols:
        raise _NoValue(f"channel {topic} has no field {name!r}; fields: "
                       f"{', '.join(k for k in cols if not k.startswith('_'))}")
    x = np.asarray(cols[name])
    if x.dtype == object:
        raise _NoValue(f"{topic}.{name} holds no numbers")
    if x.ndim > 1:
        if index is None:
            raise _NoValue(f"{topic}.{name} is an array of {x.shape[1]}; name an element, e.g. {topic}.{name}[0]")
        if int(index) >= x.shape[1]:
            raise _NoValue(f"{topic}.{name} has {x.shape[1]} elements, not [{index}]")
        x = x[:, int(index)]
    elif index is not None:
        raise _NoValue(f"{topic}.{name} is one number per sample, not an array")
    x = x.astype(np.float64)
    times = _times(reader, cols, len(x))
    keep = np.ones(len(x), bool)
    if lo is not None:
        keep &= times >= lo - T_EPS
    if hi is not None:
        keep &= times < hi - T_EPS
    x = x[keep]
    if not len(x):
        raise _NoValue(f"no samples of {t['signal']}{window or ' in the recording'}")
    red = t["reduce"]
    value = {"max": np.max, "min": np.min, "final": lambda a: a[-1],
             "rms": lambda a: np.sqrt(np.mean(a * a))}[red](x)
    return float(value), what


def evaluate(checks: Iterable[dict], summary: dict, recording: str | Path | None) -> list[dict]:
    """summary.json's ``checks``: each check table on the run's summary and recording (None: no recording)."""
    checks = list(checks)
    reader, columns, opened = None, {}, None
    if recording is not None and any("signal" in t for t in checks):
        try:
            reader = Reader(recording, warn=False)
        except (OSError, RecordingError) as e:
            opened = f"the recording {recording} cannot be read: {e}"
    out = []
    try:
        for t in checks:
            row = {"name": t["name"], "what": t.get("metric") or f"{t['reduce']} of {t['signal']}",
                   "limit": _limit(t), "value": None, "passed": False}
            try:
                if "metric" in t:
                    row["value"] = _metric(summary, t["metric"])
                elif opened:
                    raise _NoValue(opened)
                else:
                    row["value"], row["what"] = _signal(t, summary, reader, columns)
            except _NoValue as e:
                row["error"] = str(e)
            else:
                v, lim = row["value"], row["limit"]
                row["passed"] = bool(math.isfinite(v) and v >= lim.get("min", -math.inf)
                                     and v <= lim.get("max", math.inf))
            out.append(row)
    finally:
        if reader is not None:
            reader.close()
    return out


def verdict_of(checks: Sequence[dict], status: str | None) -> str:
    """``none`` without checks; ``pass`` when the run went well and every check passed; else ``fail``."""
    if not checks:
        return "none"
    return "pass" if status == "ok" and all(c["passed"] for c in checks) else "fail"


def apply(summary: dict, recording: str | Path | None) -> dict:
    """Evaluate the checks of the summary's scenario into the summary (``checks``, ``verdict``); returns it."""
    tables = (summary.get("scenario") or {}).get("checks") or []
    summary["checks"] = evaluate(tables, summary, recording)
    summary["verdict"] = verdict_of(summary["checks"], summary.get("status"))
    return summary


def exit_status(summary: dict) -> int:
    """``hil run``'s exit status of a finished run's summary: 0 pass (or no checks), 1 the run failed,
    ``EXIT_CHECK_FAILED`` a check failed (5, stopped by a signal, is the supervisor's)."""
    if summary.get("status") != "ok":
        return 1
    return EXIT_CHECK_FAILED if summary.get("verdict") == "fail" else 0


# ---------------------------------------------------------------------------------------------- reports
def check_text(c: dict) -> str:
    """One check's outcome: name, what = value, its limit (or its error)."""
    if c.get("error"):
        return f"{c['name']}: {c['what']}: {c['error']} (limit {_limit_text(c['limit'])})"
    return f"{c['name']}: {c['what']} = {c['value']:.6g}, limit {_limit_text(c['limit'])}"


def check_line(c: dict) -> str:
    """One check as a line: pass/FAIL, then ``check_text``."""
    return f"{'pass' if c['passed'] else 'FAIL'}  {check_text(c)}"


def print_checks(summary: dict, stream) -> None:
    """The end-of-run lines of the checks (nothing without checks)."""
    checks = summary.get("checks") or []
    if not checks:
        return
    failed = sum(not c["passed"] for c in checks)
    print(f"checks: {summary.get('verdict')} ({len(checks) - failed} of {len(checks)} passed)", file=stream)
    for c in checks:
        print(f"  {check_line(c)}", file=stream)


def junit_case(summary: dict, name: str, classname: str, time_s: float | None = None,
               properties: dict | None = None) -> ET.Element:
    """One run as a JUnit ``testcase``: its checks as properties, the failed ones as its failure (each with
    value and limit), a run that did not finish as its error."""
    wall = time_s if time_s is not None else (summary.get("timing") or {}).get("wall_s")
    case = ET.Element("testcase", name=name, classname=classname, time=f"{float(wall or 0.0):.3f}")
    props = ET.SubElement(case, "properties")
    for key, value in {"status": summary.get("status"), "verdict": summary.get("verdict", "none"),
                       **(properties or {})}.items():
        ET.SubElement(props, "property", name=key, value=str(value))
    checks = summary.get("checks") or []
    for c in checks:
        value = c.get("error") or f"{c['value']:.6g}"
        ET.SubElement(props, "property", name=f"check {c['name']}",
                      value=f"{'pass' if c['passed'] else 'FAIL'}: {c['what']} = {value}, limit "
                            f"{_limit_text(c['limit'])}")
    if summary.get("status") != "ok":
        why = summary.get("failure") or summary.get("stopped_by") or summary.get("status") or "no summary"
        err = ET.SubElement(case, "error", message=f"the run {summary.get('status') or 'failed'}: {why}",
                            type="run")
        err.text = str(why)
    failed = [c for c in checks if not c["passed"]]
    if failed and summary.get("status") == "ok":
        fail = ET.SubElement(case, "failure", type="check",
                             message="; ".join(check_text(c) for c in failed))
        fail.text = "\n".join(check_line(c) for c in failed)
    if not len(props):
        case.remove(props)
    return case


def write_junit(path: str | Path, suite: str, cases: Sequence[ET.Element]) -> None:
    """A JUnit XML file of one test suite (``testsuites`` > ``testsuite`` > ``testcase``), as CI servers read."""
    counts = {"tests": len(cases), "failures": sum(c.find("failure") is not None for c in cases),
              "errors": sum(c.find("error") is not None for c in cases), "skipped": 0}
    time_s = sum(float(c.get("time") or 0.0) for c in cases)
    attrs = {k: str(v) for k, v in counts.items()}
    root = ET.Element("testsuites", name=suite, time=f"{time_s:.3f}", **attrs)
    ts = ET.SubElement(root, "testsuite", name=suite, time=f"{time_s:.3f}", **attrs)
    ts.extend(cases)
    ET.indent(root)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    ET.ElementTree(root).write(path, encoding="utf-8", xml_declaration=True)

"""``hil inspect RUN.mcap``: what a recording holds, as text.

File, size, epoch and duration; whether it is complete (the recorder's ``recording_status`` metadata and
the Reader's own complete/truncated flags: a killed run is read up to its last complete chunk); every
channel with its schema, message count and mean rate; the events (kinds with counts, faults with their
times); the key figures of the '/summary' message when there is one (energies E_PM/E_IN/E_OUT of 7.3,
tracking, timing, safety). Also the helpers ``hil plot`` shares: the run's scenario, time origin and fault
windows.
"""

from __future__ import annotations

import json
import math
import os
import sys
from dataclasses import dataclass
from typing import Any

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

import datetime as dt

from controllers.mbc.variants import get_variant

from .reader import Reader, RecordingError

SCENARIO_ATTACHMENT = "scenario.toml"
STATUS_METADATA = "recording_status"


class UnreadableRecording(Exception):
    """The path is missing, unreadable or not an MCAP file (the commands exit 2 with this one line)."""


def open_reader(path: str | os.PathLike) -> Reader:
    """A Reader on ``path`` without the truncation warning (the commands report it themselves)."""
    p = os.fspath(path)
    if not os.path.exists(p):
        raise UnreadableRecording(f"{p}: no such file")
    if os.path.isdir(p):
        raise UnreadableRecording(f"{p}: is a directory, not a recording")
    try:
        return Reader(p, warn=False)
    except (OSError, RecordingError) as e:
        msg = str(e.strerror if isinstance(e, OSError) and e.strerror else e)
        raise UnreadableRecording(msg if msg.startswith(p) else f"{p}: {msg}") from None
    except Exception as e:  # a damaged header or schema the mcap library refuses
        raise UnreadableRecording(f"{p}: not a readable recording ({type(e).__name__}: {e})") from None


# ---- what the recording says about its run -------------------------------------------------------------
def scenario_of(reader: Reader) -> dict[str, Any]:
    """The run's scenario: the 'scenario.toml' attachment of ``hil run`` recordings, else the flat 'scenario'
    metadata of ``hil loop`` ones, as ``{"system": {...}, "plant": {...}, "params": {...}, ...}``."""
    for a in reader.attachments():
        if a.name == SCENARIO_ATTACHMENT:
            try:
                return tomllib.loads(bytes(a.data).decode("utf-8"))
            except (UnicodeDecodeError, tomllib.TOMLDecodeError):
                break
    flat = reader.metadata.get("scenario", {})
    if not flat:
        return {}
    system = {k: flat[k] for k in ("controller", "supply") if k in flat}
    out: dict[str, Any] = {"system": system}
    tank = flat.get("tank_gauge_Pa")
    if tank not in (None, "", "None"):
        out["plant"] = {"tank_gauge_Pa": float(tank)}
    if "load_kg" in flat:
        out["load"] = {"mass_kg": float(flat["load_kg"])}
    return out


def controller_of(scenario: dict) -> str:
    return str(scenario.get("system", {}).get("controller", ""))


def variant_of(scenario: dict):
    """The MBC variant of the run's controller (its mode numbering, Table 3), or None (no DVS modes)."""

    ctl = controller_of(scenario)
    if not ctl.startswith("mbc_"):
        return None
    try:
        return get_variant(ctl[len("mbc_"):])
    except ValueError:
        return None


def time_origin_ns(reader: Reader) -> int:
    """Time zero of the plots: the recording's first message (simulated 0 for lockstep runs)."""
    return int(reader.start_ns or 0)


def describe_epoch(reader: Reader) -> str:
    ep = reader.epoch or "?"
    if ep == "sim":
        return "sim (simulated time, lockstep)"
    if ep == "unix":
        start = reader.start_ns
        if start is None:
            return "unix"
        when = dt.datetime.fromtimestamp(start / 1e9, dt.timezone.utc).isoformat(timespec="milliseconds")
        return f"unix (wall clock; starts {when})"
    return ep


@dataclass
class FaultWindow:
    """One fault as the '/events' show it: start and end [s from the time origin]; end None = still on
    when the recording ended."""

    label: str
    start_s: float | None
    end_s: float | None
    source: str = ""


def _event_s(ev: dict, t0_ns: int) -> float:
    return (int(ev.get("t_ns", ev.get("log_time_ns", t0_ns))) - t0_ns) / 1e9


def fault_windows(events: list[dict], t0_ns: int) -> list[FaultWindow]:
    """fault_start/fault_end pairs, by the fault's index (else its kind and target), in start order."""
    open_: dict[Any, FaultWindow] = {}
    out: list[FaultWindow] = []
    for ev in events:
        kind = ev.get("kind")
        if kind not in ("fault_start", "fault_end"):
            continue
        key = ev.get("index", (ev.get("fault"), ev.get("target")))
        label = " ".join(str(x) for x in (ev.get("fault"), ev.get("target")) if x) or "fault"
        t = _event_s(ev, t0_ns)
        if kind == "fault_start":
            w = FaultWindow(label, t, None, str(ev.get("source", "")))
            open_[key] = w
            out.append(w)
        else:
            w = open_.pop(key, None)
            if w is None:           # its start is not in the file
                out.append(FaultWindow(label, None, t, str(ev.get("source", ""))))
            else:
                w.end_s = t
    return sorted(out, key=lambda w: -math.inf if w.start_s is None else w.start_s)


# ---- the text ------------------------------------------------------------------------------------------
def _size(n: int) -> str:
    for unit, k in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n >= k:
            return f"{n / k:.2f} {unit}"
    return f"{n} B"


def _status(reader: Reader) -> list[str]:
    lines = []
    if reader.complete:
        lines.append("complete" + (", indexed" if reader.indexed else " (read by scanning)"))
    else:
        lines.append(f"TRUNCATED: {reader.note}")
    rs = reader.metadata.get(STATUS_METADATA)
    if rs is None:
        lines.append("recorder status: none recorded" + ("" if reader.complete else " (the recorder did not finish)"))
    else:
        parts = [f"complete {rs.get('complete', '?')}"]
        parts += [f"{k} {rs[k]}" for k in ("plant", "controller", "can_frames", "decode_errors") if k in rs]
        if rs.get("unknown_topics") not in (None, "{}"):
            parts.append(f"unknown topics {rs['unknown_topics']}")
        lines.append("recorder status: " + ", ".join(parts))
    if "recovered" in reader.metadata:
        lines.append(f"recovered copy: {reader.metadata['recovered'].get('note', '')}")
    return lines


def _fmt(v: Any, nd: int = 2) -> str:
    if isinstance(v, bool) or v is None:
        return str(v)
    if isinstance(v, (int, float)):
        return f"{v:.{nd}f}" if isinstance(v, float) else str(v)
    return str(v)


def summary_lines(s: dict) -> list[str]:
    """The key figures of a '/summary' message (summary.json)."""
    out = []
    if s.get("status"):
        out.append(f"  status        {s['status']}" + (f" ({s['failure']})" if s.get("failure") else ""))
    for key, label in (("energy_kJ", "energy [kJ]"), ("energy_measured_kJ", "measured [kJ]")):
        e = s.get(key)
        if isinstance(e, dict):
            out.append(f"  {label:<13} " + "  ".join(f"{k} {_fmt(e[k])}" for k in ("E_PM", "E_IN", "E_OUT") if k in e))
    tr = s.get("tracking")
    if isinstance(tr, dict):
        parts = [f"{a} RMS {_fmt(tr[f'{a}_rms_mm'])} max {_fmt(tr[f'{a}_max_mm'])}" for a in ("lift", "tilt")
                 if f"{a}_rms_mm" in tr and f"{a}_max_mm" in tr]
        out.append("  tracking [mm] " + ", ".join(parts))
    tm = s.get("timing")
    if isinstance(tm, dict):
        head = []
        if "mode" in tm:
            head.append(str(tm["mode"]))
        if isinstance(tm.get("sim_s"), (int, float)) and isinstance(tm.get("wall_s"), (int, float)):
            head.append(f"{tm['sim_s']:.1f} s simulated in {tm['wall_s']:.1f} s wall")
        if isinstance(tm.get("rtf"), (int, float)):
            head.append(f"rtf {tm['rtf']:.2f}")
        rest = [f"{k} {_fmt(v, 1)}" for k, v in tm.items()
                if k not in ("mode", "sim_s", "wall_s", "rtf") and v is not None and not isinstance(v, (dict, list))]
        out.append("  timing        " + ", ".join(head + rest))
    sf = s.get("safety")
    if isinstance(sf, dict):
        out.append("  safety        " + ", ".join(f"{k.replace('_', ' ')} {_fmt(v, 1)}" for k, v in sf.items()
                                                  if not isinstance(v, (dict, list))))
    return out


def text(reader: Reader) -> str:
    """The whole ``hil inspect`` text of one recording."""
    L: list[str] = []
    t0 = time_origin_ns(reader)
    start, end = reader.start_ns, reader.end_ns
    duration = (end - start) / 1e9 if start is not None and end is not None else 0.0
    L.append(f"file        {reader.path}")
    L.append(f"size        {_size(reader.file_bytes)} ({reader.file_bytes} bytes, {len(reader.file.index.chunks)} chunks"
             + ("" if reader.complete else f", {reader.valid_bytes} readable") + ")")
    st = _status(reader)
    L.append(f"status      {st[0]}")
    L += [f"            {x}" for x in st[1:]]
    L.append(f"epoch       {describe_epoch(reader)}")
    L.append(f"duration    {duration:.3f} s" + (f" (log time {start / 1e9:.3f} .. {end / 1e9:.3f} s)"
                                                  if start is not None and reader.epoch == "sim" else ""))
    scn = scenario_of(reader)
    if scn:
        sysd = scn.get("system", {})
        desc = scn.get("description", "")
        L.append("scenario    " + ", ".join(f"{k} {sysd[k]}" for k in ("controller", "supply", "valves") if k in sysd)
                 + (f": {desc}" if desc else ""))
    atts = reader.attachments()
    if atts:
        L.append("attachments " + ", ".join(f"{a.name} ({_size(len(a.data))})" for a in atts))
    chans = sorted(reader.channels.values(), key=lambda c: c.topic)
    L.append("")
    L.append(f"channels ({len(chans)}, {reader.message_count} messages)")
    wt = max([len(c.topic) for c in chans] + [5])
    ws = max([len(c.schema_name) for c in chans] + [6])
    L.append(f"  {'topic':<{wt}}  {'schema':<{ws}}  {'kind':<6}  {'messages':>8}  {'rate':>10}")
    for c in chans:
        rate = f"{c.message_count / duration:8.1f} Hz" if c.message_count > 1 and duration > 0 else f"{'-':>10}"
        L.append(f"  {c.topic:<{wt}}  {c.schema_name:<{ws}}  {c.kind:<6}  {c.message_count:>8}  {rate}")
    events = reader.events()
    L.append("")
    kinds: dict[str, int] = {}
    for e in events:
        kinds[str(e.get("kind", "?"))] = kinds.get(str(e.get("kind", "?")), 0) + 1
    L.append(f"events ({len(events)})" + (": " + ", ".join(f"{k} {n}" for k, n in kinds.items()) if kinds else ""))
    for w in fault_windows(events, t0):
        a = "?" if w.start_s is None else f"{w.start_s:.3f} s"
        b = "(no end recorded)" if w.end_s is None else f"{w.end_s:.3f} s"
        span = f" ({w.end_s - w.start_s:.3f} s)" if w.start_s is not None and w.end_s is not None else ""
        L.append(f"  fault {w.label}: {a} -> {b}{span}" + (f" [{w.source}]" if w.source else ""))
    for e in events:
        if e.get("kind") in ("watchdog_trip", "safe_state", "frame_timeout", "process_exit"):
            L.append(f"  {e['kind']} at {_event_s(e, t0):.3f} s" + (f": {e['message']}" if e.get("message") else ""))
    summ = None
    if "/summary" in reader.channels and reader.channels["/summary"].message_count:
        for m in reader.messages(["/summary"]):
            summ = m.data
    L.append("")
    if isinstance(summ, dict):
        L.append("summary")
        L += summary_lines(summ)
    else:
        L.append("summary     none recorded" + ("" if reader.complete else " (lost with the end of the file)"))
    return "\n".join(L)


def arguments(ap) -> None:
    ap.description = ("What a bench recording holds: file, status, epoch, channels (schema, count, rate), events "
                      "and faults, summary figures.")
    ap.add_argument("path", help="the recording (run.mcap; a killed run's file is read up to its last chunk)")
    ap.add_argument("--json", action="store_true", help="the Reader's summary as JSON instead of the text")


def command(a) -> int:
    """``hil inspect RUN.mcap [--json]``."""
    try:
        reader = open_reader(a.path)
    except UnreadableRecording as e:
        print(f"hil inspect: {e}", file=sys.stderr)
        return 2
    with reader:
        if a.json:
            print(json.dumps(reader.summary(), indent=1, default=str))
        else:
            print(text(reader))
    return 0

"""``hil report RUN``: one self-contained HTML page of a run, to attach to a ticket.

RUN is a run directory (``run.mcap`` and ``summary.json`` in it) or a recording. The page holds, with no
external asset (the figures are PNGs embedded as base64 ``data:`` URIs, the style is inline):

* the run: scenario, controller, status, the recording's state, and the verdict with the exit status
  ``hil run`` gave (``hil.verdict``);
* the summary: energies (plant truth and measured, 7.3), the largest losses, tracking RMS and max, time per
  mode, pressures, cavitation, safety counts, timing;
* the checks of the scenario's ``[[checks]]`` (what, value, limit, passed) and the run as the JUnit test case
  ``--junit`` writes;
* the faults (summary.json's rows and the windows '/events' shows);
* the figures of ``hil plot`` (``recordings.plot``);
* every event as its '/log' line, and the counts (messages per channel, events per kind).

summary.json is read when it is next to the recording (it has the checks, evaluated after the recording is
closed); else the recording's '/summary'. Every figure of the summary tables carries its exact value in a
``data-value`` attribute, the text shows it rounded.
"""

from __future__ import annotations

import base64
import html
import io
import json
import math
import os
import pathlib
import sys
import xml.etree.ElementTree as ET
from typing import Any

from hil import verdict
from recordings import channels as C
from recordings import plot as P
from recordings.eventlog import LEVELS, log_text
from recordings.inspect import UnreadableRecording, fault_windows, open_reader, scenario_of, time_origin_ns
from recordings.schemas import LOG_INFO

LEVEL_NAMES = ("UNKNOWN", "DEBUG", "INFO", "WARNING", "ERROR", "FATAL")
FIGURE_DPI = 80
CSS = """
body{font:14px/1.45 system-ui,-apple-system,'Segoe UI',Roboto,sans-serif;margin:24px auto;max-width:1180px;
color:#1d232a;padding:0 16px}
h1{font-size:22px;margin:0 0 4px}h2{font-size:17px;margin:28px 0 8px;border-bottom:1px solid #d0d7de;
padding-bottom:4px}h3{font-size:14px;margin:16px 0 6px}
.sub{color:#57606a;margin-bottom:12px}
table{border-collapse:collapse;margin:4px 0 10px;font-size:13px}
th,td{border:1px solid #d0d7de;padding:3px 8px;text-align:left;vertical-align:top}
th{background:#f6f8fa;font-weight:600}td.n{text-align:right;font-variant-numeric:tabular-nums}
.badge{display:inline-block;padding:2px 10px;border-radius:12px;font-weight:700;color:#fff;font-size:13px}
.pass{background:#1a7f37}.fail{background:#cf222e}.none{background:#6e7781}
tr.failed td{background:#ffebe9}.lv3{background:#fff8c5}.lv4,.lv5{background:#ffebe9}
.grid{columns:3 320px;column-gap:24px}.grid>div{break-inside:avoid}
figure{margin:12px 0 20px}figure img{max-width:100%;border:1px solid #d0d7de}
figcaption{color:#57606a;font-size:12px}
details pre{background:#f6f8fa;padding:8px;overflow:auto;font-size:12px}
.note{color:#57606a;font-size:12px}
"""


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _num(v: Any, nd: int | str = 3, key: str = "") -> str:
    """A table cell of one figure: rounded text (``nd`` decimals, or a format such as '.6g'), the exact value
    in data-value (and its key in data-key)."""
    attrs = f' data-key="{_e(key)}"' if key else ""
    if isinstance(v, bool) or v is None or not isinstance(v, (int, float)):
        return f"<td{attrs}>{_e('-' if v is None else v)}</td>"
    spec = nd if isinstance(nd, str) else f".{nd}f"
    text = str(v) if isinstance(v, int) else (format(v, spec) if math.isfinite(v) else str(v))
    return f'<td class="n"{attrs} data-value="{_e(repr(v))}">{_e(text)}</td>'


def _table(head: list[str], rows: list[str], cls: str = "") -> str:
    h = "".join(f"<th>{_e(x)}</th>" for x in head)
    return f'<table class="{cls}"><thead><tr>{h}</tr></thead><tbody>{"".join(rows)}</tbody></table>'


def _png(fig) -> str:
    _, Canvas = P._mpl()
    buf = io.BytesIO()
    Canvas(fig).print_png(buf)
    return base64.b64encode(buf.getvalue()).decode("ascii")


def locate(run: str | os.PathLike) -> tuple[pathlib.Path, pathlib.Path | None]:
    """(the recording, summary.json or None) of a run directory or a recording."""
    p = pathlib.Path(run)
    if p.is_dir():
        rec = p / "run.mcap"
        if not rec.exists():
            raise UnreadableRecording(f"{p}: no run.mcap in this directory")
        s = p / "summary.json"
        return rec, s if s.exists() else None
    s = p.with_name("summary.json")
    return p, s if s.exists() else None


def _summary(reader, summary_path: pathlib.Path | None) -> tuple[dict | None, str]:
    if summary_path is not None:
        try:
            return json.loads(summary_path.read_text()), str(summary_path.name)
        except (OSError, ValueError):
            pass
    s = None
    if C.SUMMARY in reader.channels and reader.channels[C.SUMMARY].message_count:
        for m in reader.messages([C.SUMMARY]):
            s = m.data if isinstance(m.data, dict) else None
    return s, "the recording's /summary" if s is not None else "none"


# ---- sections -----------------------------------------------------------------------------------------
def _head(reader, s: dict | None, source: str) -> str:
    scn = scenario_of(reader)
    sysd = scn.get("system", {}) if scn else {}
    name = (s or {}).get("scenario", {}).get("name") or scn.get("name") or os.path.basename(reader.path)
    desc = (s or {}).get("scenario", {}).get("description") or scn.get("description", "")
    ver = (s or {}).get("verdict", "none") if s else "none"
    status = (s or {}).get("status", "unknown") if s else "no summary"
    exit_code = verdict.exit_status(s) if s else None
    ctl = (s or {}).get("controller") or {}
    ctl_text = " ".join(str(ctl[k]) for k in ("name", "version") if ctl.get(k)) or sysd.get("controller", "")
    if ctl.get("source_hash"):
        ctl_text += f" (src {ctl['source_hash']})"
    rows = [("scenario", f"{name}" + (f": {desc}" if desc else "")), ("controller", ctl_text),
            ("system", ", ".join(f"{k} {sysd[k]}" for k in ("valves", "supply") if k in sysd)),
            ("status", status + (f" ({s['failure']})" if s and s.get("failure") else "")),
            ("recording", f"{reader.path} ({'complete' if reader.complete else 'TRUNCATED: ' + reader.note}, "
                          f"{reader.message_count} messages, epoch {reader.epoch})"),
            ("summary from", source)]
    body = "".join(f"<tr><th>{_e(k)}</th><td>{_e(v)}</td></tr>" for k, v in rows if v)
    badge = f'<span class="badge {_e(ver)}" id="verdict" data-verdict="{_e(ver)}">verdict: {_e(ver)}</span>'
    ex = f' <span class="note">hil run exit status {exit_code}</span>' if exit_code is not None else ""
    return (f"<h1>{_e(name)}</h1><div class='sub'>{badge}{ex}</div>"
            f"<table>{body}</table>")


def _figures_table(s: dict) -> str:
    out = []
    rows = []
    for key, label in (("energy_kJ", "plant truth"), ("energy_measured_kJ", "measured (7.3)")):
        e = s.get(key)
        if isinstance(e, dict):
            rows.append(f"<tr><th>{_e(label)}</th>" + "".join(_num(e.get(k), 3, f"{key}.{k}")
                                                               for k in ("E_PM", "E_IN", "E_OUT")) + "</tr>")
    if rows:
        out.append("<div><h3>energy [kJ]</h3>" + _table(["", "E_PM", "E_IN", "E_OUT"], rows) + "</div>")
    tr = s.get("tracking")
    if isinstance(tr, dict):
        rows = [f"<tr><th>{a}</th>" + _num(tr.get(f"{a}_rms_mm"), 3, f"tracking.{a}_rms_mm")
                + _num(tr.get(f"{a}_max_mm"), 3, f"tracking.{a}_max_mm") + "</tr>" for a in ("lift", "tilt")]
        out.append("<div><h3>tracking error while moving [mm]</h3>" + _table(["", "RMS", "max"], rows) + "</div>")
    losses = s.get("losses_kJ")
    if isinstance(losses, dict) and losses:
        top = sorted(((k, v) for k, v in losses.items() if isinstance(v, (int, float))), key=lambda kv: -kv[1])[:8]
        rows = [f"<tr><th>{_e(k)}</th>{_num(v, 3, f'losses_kJ.{k}')}</tr>" for k, v in top]
        out.append("<div><h3>largest losses [kJ]</h3>" + _table(["place", "kJ"], rows) + "</div>")
    modes = s.get("modes")
    if isinstance(modes, dict) and modes:
        rows = []
        for act, per in modes.items():
            if isinstance(per, dict):
                rows += [f"<tr><th>{_e(act)}</th><td>{_e(m)}</td>{_num(t, 2, f'modes.{act}.{m}')}</tr>"
                         for m, t in per.items()]
        out.append("<div><h3>time per actual mode [s]</h3>" + _table(["actuator", "mode", "s"], rows) + "</div>")
    rows = []
    for sec, keys in (("pressure_MPa", ("max", "min_chamber")), ("cavitation_s", ("lift", "tilt")),
                      ("safety", ("watchdog_trips", "relief_events", "violation_count"))):
        d = s.get(sec)
        if isinstance(d, dict):
            rows += [f"<tr><th>{_e(sec)}.{_e(k)}</th>{_num(d.get(k), 3, f'{sec}.{k}')}</tr>" for k in keys if k in d]
    tm = s.get("timing")
    if isinstance(tm, dict):
        rows += [f"<tr><th>timing.{_e(k)}</th>{_num(v, 3, f'timing.{k}')}</tr>" for k, v in tm.items()
                 if v is not None and not isinstance(v, (dict, list))]
    if rows:
        out.append("<div><h3>pressures, cavitation, safety, timing</h3>" + _table(["figure", "value"], rows) + "</div>")
    return "<h2>Summary</h2><div class='grid'>" + "".join(out) + "</div>"


def _counts(reader, events: list[dict]) -> str:
    rows = [f"<tr><td>{_e(c.topic)}</td><td>{_e(c.schema_name)}</td>{_num(c.message_count)}</tr>"
            for c in sorted(reader.channels.values(), key=lambda c: c.topic)]
    kinds: dict[str, int] = {}
    for e in events:
        kinds[str(e.get("kind", "?"))] = kinds.get(str(e.get("kind", "?")), 0) + 1
    krows = [f"<tr><td>{_e(k)}</td>{_num(n, key=f'events.{k}')}</tr>" for k, n in sorted(kinds.items())]
    return ("<h2>Counts</h2><div class='grid'><div><h3>channels</h3>"
            + _table(["topic", "schema", "messages"], rows) + "</div><div><h3>events</h3>"
            + _table(["kind", "count"], krows) + "</div></div>")


def _checks(s: dict | None) -> str:
    checks = (s or {}).get("checks") or []
    if not checks:
        return "<h2>Checks</h2><p class='note'>The scenario has no [[checks]]: verdict none.</p>"
    rows = []
    for c in checks:
        lim = c.get("limit") or {}
        lim = " and ".join(f"{'>=' if k == 'min' else '<='} {lim[k]:.6g}" for k in ("min", "max") if k in lim)
        val = c.get("error") or c.get("value")
        rows.append(f"<tr class='{'passed' if c['passed'] else 'failed'}'><td>{'pass' if c['passed'] else 'FAIL'}"
                    f"</td><td>{_e(c['name'])}</td><td>{_e(c['what'])}</td>"
                    + (f"<td>{_e(val)}</td>" if c.get("error") else _num(val, ".6g"))
                    + f"<td>{_e(lim)}</td></tr>")
    failed = sum(not c["passed"] for c in checks)
    junit = verdict.junit_case(s, (s.get("scenario") or {}).get("name", "run"), "hil.run")
    ET.indent(junit)
    xml = ET.tostring(junit, encoding="unicode")
    return (f"<h2>Checks</h2><p>{len(checks) - failed} of {len(checks)} passed: verdict "
            f"<b>{_e(s.get('verdict'))}</b>.</p>"
            + _table(["", "check", "what", "value", "limit"], rows, "checks")
            + f"<details><summary>the run as a JUnit test case (hil run --junit)</summary><pre>{_e(xml)}</pre>"
              "</details>")


def _faults(reader, s: dict | None, events: list[dict]) -> str:
    out = ["<h2>Faults</h2>"]
    rows = []
    for f in (s or {}).get("faults") or []:
        rows.append(f"<tr><td>{_e(f.get('index'))}</td><td>{_e(f.get('kind'))}</td><td>{_e(f.get('target'))}</td>"
                    + _num(f.get("at_s"), 3) + _num(f.get("until_s"), 3) + _num(f.get("p_max_MPa"), 2)
                    + _num(f.get("relief_events")) + _num(f.get("watchdog_trips")) + "</tr>")
    if rows:
        out.append(_table(["#", "kind", "target", "from [s]", "until [s]", "p max during [MPa]", "relief events",
                           "watchdog trips"], rows))
    wins = fault_windows(events, time_origin_ns(reader))
    if wins:
        wrows = [f"<tr><td>{_e(w.label)}</td>" + _num(w.start_s, 3) + _num(w.end_s, 3)
                 + f"<td>{_e(w.source)}</td></tr>" for w in wins]
        out.append("<h3>as the recording's /events show them</h3>"
                   + _table(["fault", "start [s]", "end [s] (- : still on at the end)", "source"], wrows))
    if len(out) == 1:
        out.append("<p class='note'>No fault in this run.</p>")
    return "".join(out)


def _events(reader, events: list[dict], limit: int = 500) -> str:
    t0 = time_origin_ns(reader)
    rows = []
    for e in events[:limit]:
        kind = str(e.get("kind", "?"))
        fields = {k: v for k, v in e.items() if k not in ("kind", "t_ns", "timestamp", "log_time_ns")}
        lv = LEVELS.get(kind, LOG_INFO)
        t = (int(e.get("t_ns", e.get("log_time_ns", t0))) - t0) / 1e9
        rows.append(f"<tr class='lv{lv}'>{_num(t, 3)}<td>{LEVEL_NAMES[lv]}</td><td>{_e(fields.get('source', ''))}"
                    f"</td><td>{_e(log_text(kind, fields))}</td></tr>")
    more = f"<p class='note'>{len(events) - limit} more events not shown.</p>" if len(events) > limit else ""
    return ("<h2>Events</h2>" + (_table(["t [s]", "level", "source", "event"], rows, "events") if rows
                                 else "<p class='note'>No events recorded.</p>") + more)


def _figures(reader) -> str:
    figs, run = P.figures(reader, P.Options(dpi=FIGURE_DPI))
    parts = ["<h2>Figures</h2>"]
    skipped = []
    for name, fig in figs.items():
        if isinstance(fig, str):
            skipped.append(f"<li>{_e(name)}: {_e(fig)}</li>")
            continue
        doc = (P.FIGURES[name].__doc__ or "").strip().split("\n")[0]
        parts.append(f"<figure id='fig-{_e(name)}'><img alt='{_e(name)}' src='data:image/png;base64,{_png(fig)}'>"
                     f"<figcaption>{_e(name)}: {_e(doc)}</figcaption></figure>")
    if skipped:
        parts.append("<p class='note'>Not drawn:</p><ul class='note'>" + "".join(skipped) + "</ul>")
    if run.notes:
        parts.append("<ul class='note'>" + "".join(f"<li>{_e(n)}</li>" for n in run.notes) + "</ul>")
    return "".join(parts)


def render(run: str | os.PathLike, figures: bool = True) -> str:
    """The HTML page of a run directory or recording (``figures=False``: without the figures)."""
    rec_path, summary_path = locate(run)
    with open_reader(rec_path) as reader:
        s, source = _summary(reader, summary_path)
        events = reader.events()
        body = [_head(reader, s, source)]
        body.append(_figures_table(s) if s else "<h2>Summary</h2><p class='note'>No summary: the run did not "
                                                "finish, or the recording lost its end.</p>")
        body += [_checks(s), _faults(reader, s, events)]
        if figures:
            body.append(_figures(reader))
        body += [_events(reader, events), _counts(reader, events)]
        title = (s or {}).get("scenario", {}).get("name") or os.path.basename(str(rec_path))
    return (f"<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'><title>hil report: {_e(title)}</title>"
            f"<style>{CSS}</style></head><body>{''.join(body)}"
            f"<p class='note'>Written by hil report from {_e(rec_path)}.</p></body></html>\n")


def write(run: str | os.PathLike, out: str | os.PathLike | None = None) -> pathlib.Path:
    """Write the page (default: report.html next to the recording); returns its path."""
    rec_path, _ = locate(run)
    dest = pathlib.Path(out) if out is not None else rec_path.with_name("report.html")
    page = render(run)
    dest.parent.mkdir(parents=True, exist_ok=True)
    dest.write_text(page, encoding="utf-8")
    return dest


def arguments(ap) -> None:
    ap.description = ("One self-contained HTML page of a run (summary, checks and verdict, faults, events, the "
                      "figures of hil plot) to attach to a ticket.")
    ap.add_argument("run", help="the run directory (run.mcap, summary.json) or a recording")
    ap.add_argument("--out", help="the HTML file (default: report.html next to the recording)")


def command(a) -> int:
    """``hil report RUN [--out FILE]``."""
    try:
        dest = write(a.run, a.out)
    except UnreadableRecording as e:
        print(f"hil report: {e}", file=sys.stderr)
        return 2
    print(f"wrote {dest} ({dest.stat().st_size / 1e3:.0f} kB)")
    return 0

"""A campaign's report.md, and the thesis's Tables 7-10 (section 7.3) next to the thesis's own numbers.

Table 7: E_PM, E_IN, E_OUT per case. Table 8: reduction of E_PM by independent metering (DVS against
proportional valves at the same supply). Table 9: by independent supply pressures (2 pS against 1 pS with
the same valves). Table 10: by both (DVS 2 pS against proportional 1 pS, the state-of-the-art reference).
The 6.1.9 simulation study's report: totals per system (Fig. 49) and its reductions next to the thesis's.
Every report of runs with checks (``[[checks]]`` of the scenario, ``hil.verdict``) counts their verdicts per
value of each axis.
"""

from __future__ import annotations

import math
import os
import re
from pathlib import Path

import numpy as np

from hil.campaign.spec import Campaign
from machine import faults as F
from machine import params

SYSTEMS = ("prop_1pS", "prop_2pS", "dvs_1pS", "dvs_2pS")
SPEEDS = ("fast", "medium", "slow")
DIRS = ("cw", "ccw")
LOADS = ("0", "100", "200")


def reductions(table: dict) -> dict:
    """Table 8-10 percentages from a Table-7-shaped dict table[speed][dir][load][system] = [E_PM, E_IN, E_OUT].

    Cases missing from ``table`` are skipped; returns per case and the grand averages.
    """
    out = {"metering": {}, "supply": {}, "both": {}}
    for sp in SPEEDS:
        for d in DIRS:
            for ld in LOADS:
                r = table.get(sp, {}).get(d, {}).get(ld)
                if not r or any(s not in r for s in SYSTEMS):
                    continue
                e = {s: r[s][0] for s in SYSTEMS}
                key = (sp, d, ld)
                out["metering"][key] = (100 * (e["prop_1pS"] - e["dvs_1pS"]) / e["prop_1pS"],
                                        100 * (e["prop_2pS"] - e["dvs_2pS"]) / e["prop_2pS"])
                out["supply"][key] = (100 * (e["dvs_1pS"] - e["dvs_2pS"]) / e["dvs_1pS"],
                                      100 * (e["prop_1pS"] - e["prop_2pS"]) / e["prop_1pS"])
                out["both"][key] = (100 * (e["prop_1pS"] - e["dvs_2pS"]) / e["prop_1pS"],)
    out["average"] = {k: float(np.mean([x for v in out[k].values() for x in v])) if out[k] else float("nan")
                      for k in ("metering", "supply", "both")}
    return out


def ordering_ok(r: dict) -> bool:
    """The thesis's ordering: DVS 2 pS lowest E_PM and proportional 1 pS highest."""
    e = {s: r[s][0] for s in SYSTEMS}
    return min(e, key=e.get) == "dvs_2pS" and max(e, key=e.get) == "prop_1pS"


def tables_7_to_10(bench: dict, thesis: dict) -> str:
    """Tables 7-10, bench next to thesis, as Markdown."""
    lines = ["## Table 7: energies [kJ], bench / thesis", "",
             "| case | load | " + " | ".join(f"{s} E_PM" for s in SYSTEMS) + " | " +
             " | ".join(f"{s} E_IN" for s in SYSTEMS) + " | order ok |",
             "|---|---|" + "---|" * (2 * len(SYSTEMS) + 1)]
    for sp in SPEEDS:
        for d in DIRS:
            for ld in LOADS:
                b = bench.get(sp, {}).get(d, {}).get(ld)
                t = thesis[sp][d][ld]
                if not b or any(s not in b for s in SYSTEMS):
                    continue
                pm = " | ".join(f"{b[s][0]:.2f} / {t[s][0]:.2f}" for s in SYSTEMS)
                ein = " | ".join(f"{b[s][1]:.2f} / {t[s][1]:.2f}" for s in SYSTEMS)
                lines.append(f"| {sp} {d.upper()} | {ld} kg | {pm} | {ein} | {'yes' if ordering_ok(b) else 'NO'} |")
    rb, rt = reductions(bench), reductions(thesis)
    names = {"metering": "Table 8: independent metering", "supply": "Table 9: independent supply pressures",
             "both": "Table 10: both"}
    for k, title in names.items():
        lines += ["", f"## {title}: reduction of E_PM [%], bench / thesis", "", "| case | load | values |",
                  "|---|---|---|"]
        for key, vals in rb[k].items():
            tv = rt[k].get(key, ())
            pairs = ", ".join(f"{a:.1f} / {b:.1f}" for a, b in zip(vals, tv))
            lines.append(f"| {key[0]} {key[1].upper()} | {key[2]} kg | {pairs} |")
        lines.append(f"| **average** | | **{rb['average'][k]:.1f} / {rt['average'][k]:.1f}** |")
    return "\n".join(lines) + "\n"


def _ok(rows):
    return [r for r in rows if r["status"] == "ok"]


def _mean(xs):
    xs = [x for x in xs if isinstance(x, (int, float))]
    return sum(xs) / len(xs) if xs else float("nan")


def _system(r: dict) -> str:
    return f"{r['controller']}_{'1pS' if r['supply'] == 'common' else '2pS'}"


def _table7_markdown(rows: list[dict]) -> str:
    groups: dict = {}
    for r in _ok(rows):
        sys_ = ("prop" if r["controller"] == "proportional" else "dvs") + _system(r)[-4:]
        key = (r["speed"], r["direction"], str(int(round(r["load_kg"]))), sys_)
        groups.setdefault(key, []).append([r[f"{k}_measured_kJ"] for k in ("E_PM", "E_IN", "E_OUT")])
    table: dict = {}
    for (sp, d, ld, sys_), es in groups.items():
        table.setdefault(sp, {}).setdefault(d, {}).setdefault(ld, {})[sys_] = [_mean(col) for col in zip(*es)]
    cases = [b for sp in table.values() for d in sp.values() for b in d.values() if all(s in b for s in SYSTEMS)]
    order = sum(ordering_ok(b) for b in cases)
    head = (f"Energies from the sensors as the thesis measured them (7.3), mean over repeats and seeds. The thesis's "
            f"ordering (DVS 2 pS lowest E_PM, proportional 1 pS highest) holds in {order} of {len(cases)} cases.\n\n")
    return head + tables_7_to_10(table, params.load()["thesis_results"])


def _simulation_markdown(rows: list[dict]) -> str:
    """6.1.9: totals over the cases per system (the bars of Fig. 49), E_PM, E_IN (E_DHPMS), E_OUT [kJ] from the
    plant, and the reductions of E_PM next to the thesis's."""
    cases: dict = {}
    for r in _ok(rows):
        key = (r["load_kg"], r["period_s"], r["seed"], r["repeat"])
        cases.setdefault(_system(r), {})[key] = [r[f"{k}_kJ"] for k in ("E_PM", "E_IN", "E_OUT")]
    tot = {s: [sum(col) for col in zip(*es.values())] for s, es in cases.items()}
    lines = ["## 6.1.9 simulation study on the bench: totals over all cases [kJ]", "",
             "| system | cases | E_PM | E_IN | E_OUT | saving of E_PM vs emulated proportional 1 pS |",
             "|---|---|---|---|---|---|"]
    ref = tot.get("emulated_prop_1pS", [float("nan")])[0]
    for s, (pm, ein, eout) in tot.items():
        lines.append(f"| {s} | {len(cases[s])} | {pm:.1f} | {ein:.1f} | {eout:.1f} | {100 * (ref - pm) / ref:.1f} % |")
    head = params.load()["thesis_results"]["headline"]

    def cut(a, b):
        return 100 * (tot[a][0] - tot[b][0]) / tot[a][0] if a in tot and b in tot else float("nan")
    supply = _mean([cut("emulated_prop_1pS", "emulated_prop_2pS"), cut("mbc_orig_1pS", "mbc_orig_2pS")])
    both = cut("emulated_prop_1pS", "mbc_orig_2pS")
    lines += ["", "| reduction of E_PM (totals) | bench | thesis (6, 8) |", "|---|---|---|",
              f"| independent supply pressures: 2 pS against 1 pS, mean of emulated proportional and MBC_Orig | "
              f"{supply:.1f} % | {head['simulation_independent_supply_pct']:.0f} % |",
              f"| both: MBC_Orig 2 pS against emulated proportional 1 pS | {both:.1f} % | "
              f"{head['simulation_both_pct']:.0f} % |"]
    return "\n".join(lines) + "\n"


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


def verdict_counts(c: Campaign, rows: list[dict]) -> dict[str, dict[str, dict[str, int]]]:
    """Per axis and value of the campaign: how many runs passed their checks, failed one, had none, failed to
    run (``{axis: {value: {"pass": n, "fail": n, "none": n, "run failed": n}}}``), over the runs of ``rows``."""
    plans = {p.id: p for p in c.runs}
    out: dict[str, dict[str, dict[str, int]]] = {}
    for r in rows:
        plan = plans.get(r["id"])
        outcome = "run failed" if r["status"] != "ok" else (r.get("verdict") or "none")
        for axis, value in (plan.axes if plan is not None else ()):
            n = out.setdefault(axis, {}).setdefault(value, dict.fromkeys(("pass", "fail", "none", "run failed"), 0))
            n[outcome] += 1
    return out


def _verdicts_markdown(c: Campaign, rows: list[dict]) -> str:
    """The checks' verdicts: the totals and the counts per axis value (empty when no run has checks)."""
    if not any(r.get("verdict") in ("pass", "fail") for r in rows):
        return ""
    total = {k: sum(1 for r in rows if (r.get("verdict") or "none") == k and r["status"] == "ok")
             for k in ("pass", "fail", "none")}
    lines = ["## Checks", "", f"Runs passing their checks: {total['pass']}; failing one: {total['fail']}; without "
             f"checks: {total['none']}; failed to run: {len(rows) - sum(total.values())}.", "",
             "| axis | value | pass | fail | no checks | run failed |", "|---|---|---|---|---|---|"]
    for axis, values in verdict_counts(c, rows).items():
        for value, n in values.items():
            lines.append(f"| {axis} | {value} | {n['pass']} | {n['fail']} | {n['none']} | {n['run failed']} |")
    failed = [r for r in rows if r["status"] == "ok" and r.get("verdict") == "fail"]
    if failed:
        lines += ["", "| run | failed checks |", "|---|---|"]
        lines += [f"| {r['name']} | {str(r.get('checks_failed')).replace('|', '/')} |" for r in failed]
    return "\n".join(lines) + "\n"


def report_markdown(c: Campaign, rows: list[dict], note: str = "") -> str:
    """DIR/report.md: the campaign's report (``c.report``), the checks' verdicts per axis, the failed runs."""
    ok = len(_ok(rows))
    lines = [f"# Campaign {c.name}", "", c.description, "",
             f"{len(rows)} runs ({ok} ok, {len(rows) - ok} failed), runner {c.runner}, base scenario "
             f"`{Path(c.scenario).name if os.sep in c.scenario else c.scenario}`"
             + (f", options `{' '.join(c.options)}`" if c.options else "") + f". {note}".rstrip(), ""]
    body = {"table7": _table7_markdown, "simulation": _simulation_markdown, "faults": _faults_markdown,
            "runs": _runs_markdown}[c.report](rows)
    lines.append(body)
    checks = _verdicts_markdown(c, rows)
    if checks:
        lines.append(checks)
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines += ["## Failed runs", "", "| run | failure |", "|---|---|"]
        lines += [f"| {r['name']} | {str(r['failure']).replace('|', '/')} |" for r in failed]
    return "\n".join(lines).rstrip() + "\n"

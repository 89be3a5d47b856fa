"""Tables 7-10 of the thesis (section 7.3) for the bench, next to the thesis's own numbers.

Table 7: E_PM, E_IN, E_OUT per case. Table 8: reduction of E_PM by independent metering (DVS against
proportional valves at the same supply). Table 9: by independent supply pressures (2 pS against 1 pS with
the same valves). Table 10: by both (DVS 2 pS against proportional 1 pS, the state-of-the-art reference).
"""

from __future__ import annotations

import numpy as np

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


def markdown(bench: dict, thesis: dict) -> str:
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

"""What ``hil calibrate`` writes: the parameter overlay file, calibration.md, and the fidelity page (the bench
against the thesis's Table 7 per cell, per set, the headline savings of Tables 8-10 and the simulation study's).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from hil.calibrate.calfile import TABLE7_SYSTEMS, Calibration
from hil.calibrate.fit import FitResult
from hil.campaign.report import reductions
from machine import params


def sig(v: float, digits: int = 3) -> float:
    """``v`` to ``digits`` significant digits: the fitted values as written (their standard errors are larger)."""
    return float(f"{v:.{digits}g}") if v != 0 and math.isfinite(v) else v


def write_overlay(path: Path, cal: Calibration, fit: FitResult | None, values: dict[str, float], command: str) -> None:
    """The parameter overlay: one dotted key per fitted parameter, with its standard error and bounds."""
    lines = [f"# Parameter overlay written by `{command}` (calibration {cal.source}).",
             f"# Fit set: {_sel(cal.fit)}; validation set: {_sel(cal.validate) or 'none'}. Apply it with",
             "# `hil run --params FILE`, a scenario's `params = \"FILE\"` or a campaign's `params_files = [\"FILE\"]`."]
    for k, v in values.items():
        if fit is not None:
            lo, hi = fit.bounds[k]
            lines.append(f"# {k}: start {fit.start[k]:.6g}, standard error {fit.stderr[k]:.2g}, bounds [{lo:g}, {hi:g}]"
                         + (" (at a bound)" if fit.at_bound[k] else ""))
        lines.append(f'"{k}" = {v!r}')
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")


def _sel(selector: dict) -> str:
    return ", ".join(f"{k} = {'/'.join(v)}" for k, v in selector.items())


def errors(cal: Calibration, figures: dict[tuple, dict[str, float]], cases: list[tuple]) -> dict[tuple, dict[str, float]]:
    """Relative errors [%] of the bench's figures against the measured, per case and figure."""
    return {c: {f: 100 * (figures[c][f] - cal.measured[c][f]) / cal.measured[c][f] for f in cal.shown}
            for c in cases}


def rms(errs: dict[tuple, dict[str, float]], figure: str) -> float:
    xs = [e[figure] for e in errs.values()]
    return float(np.sqrt(np.mean(np.square(xs)))) if xs else math.nan


def _case_text(cal: Calibration, c: tuple) -> str:
    return " ".join(str(v) for v in c)


def fit_markdown(cal: Calibration, fit: FitResult | None, values: dict[str, float]) -> list[str]:
    lines = []
    if fit is None:
        lines += ["No fit (--no-fit): the parameters at their start values.", "",
                  "| parameter | value |", "|---|---|"] + [f"| `{k}` | {v:.6g} |" for k, v in values.items()]
        return lines
    lines += [(f"Least squares (scipy trf, bounds) over {len(fit.residuals_model)} fit cases x {len(cal.figures)} "
               f"figures: cost (half the sum of squared relative errors) {fit.cost_start:.4g} at the start, "
               f"{fit.cost:.4g} fitted; {fit.nfev} residual evaluations, {fit.evaluations} campaign evaluations; "
               f"{fit.message}"), "",
              "| parameter | start | fitted | standard error | bounds | cost change for +10 % |",
              "|---|---|---|---|---|---|"]
    for k in fit.keys:
        lo, hi = fit.bounds[k]
        lines.append(f"| `{k}` | {fit.start[k]:.4g} | {values[k]:.4g}{' (at bound)' if fit.at_bound[k] else ''} | "
                     f"{fit.stderr[k]:.2g} | [{lo:g}, {hi:g}] | {100 * fit.cost_change_10pct[k]:+.1f} % |")
    if len(fit.keys) > 1:
        lines += ["", "Correlation of the fitted values: " + "; ".join(
            f"{a.rsplit('.', 1)[-1]} / {b.rsplit('.', 1)[-1]} {fit.correlation[i, j]:+.2f}"
            for i, a in enumerate(fit.keys) for j, b in enumerate(fit.keys) if j > i)]
    return lines


def residual_markdown(cal: Calibration, figures: dict, fit_cases: list, val_cases: list) -> list[str]:
    lines = []
    for title, cases in (("fit set", fit_cases), ("validation set", val_cases)):
        if not cases:
            continue
        errs = errors(cal, figures, cases)
        lines += ["", f"### {title}: {_sel(cal.fit if title == 'fit set' else cal.validate)}, {len(cases)} cases", "",
                  "| case | " + " | ".join(f"{f} bench / measured [kJ] | error" for f in cal.shown) + " |",
                  "|---|" + "---|---|" * len(cal.shown)]
        for c in cases:
            lines.append(f"| {_case_text(cal, c)} | " + " | ".join(
                f"{figures[c][f]:.2f} / {cal.measured[c][f]:.2f} | {errs[c][f]:+.1f} %" for f in cal.shown) + " |")
        lines.append("| **RMS** | " + " | ".join(f" | **{rms(errs, f):.1f} %**" for f in cal.shown) + " |")
    return lines


def table7(cal: Calibration, figures: dict[tuple, dict[str, float]]) -> dict:
    """The bench's figures as a Table-7-shaped dict (hil.campaign.report.reductions takes it)."""
    systems = {v: k for k, v in TABLE7_SYSTEMS.items()}
    idx = {k: cal.cases.index(k) for k in cal.cases}
    out: dict = {}
    for c, f in figures.items():
        sys_ = systems.get((c[idx["system.controller"]], c[idx["system.supply"]]))
        if sys_ is None:
            continue
        out.setdefault(c[idx["trajectory.speed"]], {}).setdefault(c[idx["trajectory.direction"]], {}).setdefault(
            c[idx["load.mass_kg"]], {})[sys_] = [f["E_PM"], f["E_IN"], f["E_OUT"]]
    return out


def savings_markdown(cal: Calibration, figures: dict, simulation_both: float | None) -> list[str]:
    """Tables 8-10's grand averages (the headline savings) of the bench next to the thesis's."""
    bench = reductions(table7(cal, figures))
    thesis = reductions(params.load()["thesis_results"])
    head = params.load()["thesis_results"]["headline"]
    n = len(bench["both"])
    lines = ["", (f"## Headline savings of E_PM: Tables 8-10's grand averages over the {n} cases of both directions "
                  f"({2 * n} comparisons in Tables 8 and 9, {n} in Table 10)"), "",
             "| saving | bench | thesis | bench - thesis |", "|---|---|---|---|"]
    for k, text, printed in (("metering", "independent metering (Table 8: DVS against proportional, both supplies)",
                              head["independent_metering_pct"]),
                             ("supply", "independent supply pressures (Table 9: 2 pS against 1 pS, both valves)",
                              head["independent_supply_pct"]),
                             ("both", "both (Table 10: DVS 2 pS against proportional 1 pS)", head["both_pct"])):
        b, t = bench["average"][k], thesis["average"][k]
        lines.append(f"| {text} | {b:.1f} % | {t:.1f} % (printed {printed:g} %) | {b - t:+.1f} points |")
    if simulation_both is not None:
        s = head["simulation_both_pct"]
        lines.append(f"| simulation study 6.1.9, both (MBC_Orig 2 pS against emulated proportional 1 pS, totals) | "
                     f"{simulation_both:.1f} % | {s:g} % | {simulation_both - s:+.1f} points |")
    return lines


def ratio(figures: dict, cases: list) -> float:
    """E_IN / E_PM over ``cases``: the share of the shaft's energy that reaches the supply lines (the DHPMS's
    efficiency over the runs, idle included; its total efficiency pumping is 70-85 %, 4.1, 6.2)."""
    return sum(figures[c]["E_IN"] for c in cases) / sum(figures[c]["E_PM"] for c in cases)


def by_system(cal: Calibration, figures: dict, cases: list) -> list[str]:
    """Mean error per system and E_PM - E_IN (the losses upstream of the valves) per system, bench / measured."""
    if "system.controller" not in cal.cases or "E_IN" not in cal.shown or "E_PM" not in cal.shown:
        return []
    systems = {v: k for k, v in TABLE7_SYSTEMS.items()}
    ic, isup = cal.cases.index("system.controller"), cal.cases.index("system.supply")
    groups: dict = {}
    for c in cases:
        groups.setdefault(systems.get((c[ic], c[isup]), f"{c[ic]} {c[isup]}"), []).append(c)
    lines = ["", ("| system | cases | mean E_PM error | mean E_IN error | E_PM - E_IN bench / measured [kJ] | "
                  "E_IN / E_PM bench / measured |"), "|---|---|---|---|---|---|"]
    for s, cs in groups.items():
        e = errors(cal, figures, cs)
        dl = np.mean([figures[c]["E_PM"] - figures[c]["E_IN"] for c in cs])
        dm = np.mean([cal.measured[c]["E_PM"] - cal.measured[c]["E_IN"] for c in cs])
        lines.append(f"| {s} | {len(cs)} | {np.mean([x['E_PM'] for x in e.values()]):+.1f} % | "
                     f"{np.mean([x['E_IN'] for x in e.values()]):+.1f} % | {dl:.2f} / {dm:.2f} | "
                     f"{100 * ratio(figures, cs):.0f} % / {100 * ratio(cal.measured, cs):.0f} % |")
    return lines


def load_sensitivity(cal: Calibration, figures: dict, cases: list) -> dict[str, dict]:
    """Per system: the mean over speeds and directions of E(heaviest load) - E(lightest load) [kJ] for E_IN and
    E_PM, bench and measured: how fast the energies grow with the load (the boom geometry's load pressure per
    kg, 7.3), and for E_OUT where measured (the cylinders' friction, which grows with the load). A case counts
    where the same speed and direction has both loads. Returns per system ``{"loads": (light, heavy), "pairs":
    n, "E_IN": (bench, measured), "E_PM": (bench, measured)}`` (and "E_OUT")."""
    need = ("load.mass_kg", "system.controller", "system.supply")
    if not all(k in cal.cases for k in need) or not {"E_IN", "E_PM"} <= set(cal.shown):
        return {}
    systems = {v: k for k, v in TABLE7_SYSTEMS.items()}
    il, ic, isup = (cal.cases.index(k) for k in need)
    loads = sorted({c[il] for c in cases}, key=float)
    if len(loads) < 2:
        return {}
    light, heavy = loads[0], loads[-1]
    figs = ("E_IN", "E_PM", "E_OUT") if "E_OUT" in cal.shown else ("E_IN", "E_PM")
    by_case = set(cases)
    diffs: dict[str, list] = {}
    for c in cases:
        if c[il] != light:
            continue
        h = c[:il] + (heavy,) + c[il + 1:]
        if h not in by_case:
            continue
        s = systems.get((c[ic], c[isup]), f"{c[ic]} {c[isup]}")
        diffs.setdefault(s, []).append({f: (figures[h][f] - figures[c][f], cal.measured[h][f] - cal.measured[c][f])
                                        for f in figs})
    return {s: {"loads": (light, heavy), "pairs": len(ds),
                **{f: (float(np.mean([d[f][0] for d in ds])), float(np.mean([d[f][1] for d in ds])))
                   for f in figs}} for s, ds in diffs.items()}


def load_sensitivity_markdown(cal: Calibration, figures: dict, cases: list) -> list[str]:
    """The table of ``load_sensitivity``: the differences bench / measured and their ratio."""
    sens = load_sensitivity(cal, figures, cases)
    if not sens:
        return []
    light, heavy = next(iter(sens.values()))["loads"]
    figs = [f for f in ("E_IN", "E_PM", "E_OUT") if f in next(iter(sens.values()))]
    lines = ["", "## Load sensitivity per system", "",
             (f"Mean over the speeds and directions of E({heavy} kg) - E({light} kg): how fast the energies grow "
              f"with the load on the bench and in the thesis's measurements. E_IN's follows the load pressure per "
              f"kg (the boom geometry) and how each valve system meets it; the proportional valves' LS margin "
              f"and compensator setting add to every load alike (hil/calibrations/thesis-prop.toml), the DHPMS's "
              f"pressure-dependent friction adds to E_PM's, the cylinders' load-dependent friction to E_OUT's "
              f"(hil/calibrations/thesis-friction.toml) and, through what the valves and the DHPMS pass on, to "
              f"E_IN's and E_PM's."), "",
             "| system | pairs | " + " | ".join(f"{f}({heavy} kg) - {f}({light} kg) bench / measured [kJ] | "
                                               f"bench / measured" for f in figs) + " |",
             "|---|---|" + "---|---|" * len(figs)]
    for s, v in sens.items():
        cells = []
        for f in figs:
            b, m = v[f]
            cells.append(f"{b:.2f} / {m:.2f} | {b / m:.2f}" if m != 0 else f"{b:.2f} / {m:.2f} | -")
        lines.append(f"| {s} | {v['pairs']} | " + " | ".join(cells) + " |")
    return lines

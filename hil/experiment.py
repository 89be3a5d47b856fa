"""The thesis's experiments on the bench: Table 7 (section 7.3) and the simulation study of 6.1.9.

``table7()`` runs the measured matrix, 3 speeds x CW/CCW x 0/100/200 kg x {proportional, DVS} x {1 pS,
2 pS}, one lockstep closed loop per case (the bench is deterministic; ``seeds`` repeats with other sensor
noise), in parallel processes, and returns a Table-7-shaped dict for ``hil.report``. ``simulation_study()``
runs 6.1.9's matrix: emulated proportional, MBC_Orig, MBC_TwoActMod, MBC_PresTankMod with 1 and 2 pS.

    hil experiment table7 [--jobs 2] [--out table7.md] [--dvs-common mbc_two_act]
    hil experiment simulation [--loads 0,75,150,225,300] [--periods 10,15,20,25,30] [--out sim.md]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor

from machine import params
from hil import report
from hil.lockstep import ClosedLoop, RunSpec

SYSTEMS = {"prop_1pS": ("proportional", "common"), "prop_2pS": ("proportional", "independent"),
           "dvs_1pS": ("mbc_orig", "common"), "dvs_2pS": ("mbc_orig", "independent")}
SIM_SYSTEMS = {"emulated_prop_1pS": ("emulated_prop", "common"), "emulated_prop_2pS": ("emulated_prop", "independent"),
               "mbc_orig_1pS": ("mbc_orig", "common"), "mbc_orig_2pS": ("mbc_orig", "independent"),
               "mbc_two_act_1pS": ("mbc_two_act", "common"),
               "mbc_pres_tank_1pS": ("mbc_pres_tank", "common"), "mbc_pres_tank_2pS": ("mbc_pres_tank", "independent")}


def run_case(case: dict) -> dict:
    """One closed-loop run; returns the figures of the report (picklable)."""
    spec = RunSpec(**case)
    r = ClosedLoop(spec).run()
    return {"case": case, "energy": r.energy, "energy_measured": r.energy_measured, "tracking": r.tracking(),
            "losses": r.losses, "wall_s": r.wall_s, "cavitation_s": r.extra["cavitation_s"],
            "modes_lift": _mode_seconds(r, 0), "modes_tilt": _mode_seconds(r, 1)}


def _mode_seconds(r, a) -> dict:
    modes = r.log["mode_a"][:, a]
    dt = r.t[1] - r.t[0] if len(r.t) > 1 else 0.0
    return {str(int(m)): float((modes == m).sum() * dt) for m in sorted(set(modes.tolist()))}


def _run_all(cases, jobs, progress):
    results = []
    if jobs <= 1:
        for i, c in enumerate(cases):
            results.append(run_case(c))
            progress(i + 1, len(cases))
        return results
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for i, res in enumerate(pool.map(run_case, cases)):
            results.append(res)
            progress(i + 1, len(cases))
    return results


def table7(speeds=report.SPEEDS, directions=report.DIRS, loads=(0, 100, 200), systems=tuple(SYSTEMS), jobs=2,
           tank_gauge_Pa=None, dvs_common="mbc_orig", progress=lambda i, n: None) -> tuple[dict, list]:
    """``dvs_common``: the MBC variant of the DVS 1 pS cases (the thesis measured with MBC_Orig, 6.1.6)."""
    cases = []
    for sp, d, ld, sys_ in itertools.product(speeds, directions, loads, systems):
        ctl, sup = SYSTEMS[sys_]
        if sys_ == "dvs_1pS":
            ctl = dvs_common
        cases.append(dict(controller=ctl, supply=sup, load_kg=float(ld), speed=sp, direction=d,
                          tank_gauge_Pa=tank_gauge_Pa))
    results = _run_all(cases, jobs, progress)
    table: dict = {}
    for (sp, d, ld, sys_), res in zip(itertools.product(speeds, directions, loads, systems), results):
        e = res["energy_measured"]
        table.setdefault(sp, {}).setdefault(d, {}).setdefault(str(ld), {})[sys_] = [
            e["E_PM"] / 1e3, e["E_IN"] / 1e3, e["E_OUT"] / 1e3]
    return table, results


def simulation_study(loads=(0, 75, 150, 225, 300), periods=(10, 15, 20, 25, 30), systems=tuple(SIM_SYSTEMS), jobs=2,
                     pres_tank_gauge_Pa=1e6, progress=lambda i, n: None) -> tuple[dict, list]:
    """6.1.9: 5 loads x 5 trajectory times x {emulated proportional, MBC_Orig, MBC_TwoActMod, MBC_PresTankMod}
    x {1, 2 pS} (TwoActMod only 1 pS), with the thesis's throttling-only DHPMS (6.2: no friction or leakage) and
    its 1 MPa tank line (App. C) for PresTankMod. Returns {system: {(load, period): figures}}."""
    cases, keys = [], []
    for sys_, ld, per in itertools.product(systems, loads, periods):
        ctl, sup = SIM_SYSTEMS[sys_]
        cases.append(dict(controller=ctl, supply=sup, load_kg=float(ld), period_s=float(per), speed="medium",
                          direction="cw", dhpms_losses=False,
                          tank_gauge_Pa=pres_tank_gauge_Pa if ctl == "mbc_pres_tank" else None))
        keys.append((sys_, ld, per))
    results = _run_all(cases, jobs, progress)
    table: dict = {}
    for (sys_, ld, per), res in zip(keys, results):
        table.setdefault(sys_, {})[(ld, per)] = res
    return table, results


def simulation_markdown(table: dict) -> str:
    """Totals over the cases per system (the bars of Fig. 49): E_PM, E_IN (E_DHPMS), E_OUT [kJ]."""
    lines = ["## 6.1.9 simulation study on the bench: totals over all cases [kJ]", "",
             "| system | cases | E_PM | E_IN | E_OUT | saving of E_PM vs emulated proportional 1 pS |", "|---|---|---|---|---|---|"]
    tot = {s: [sum(r["energy"][k] for r in rows.values()) / 1e3 for k in ("E_PM", "E_IN", "E_OUT")]
           for s, rows in table.items()}
    ref = tot.get("emulated_prop_1pS", [float("nan")])[0]
    for s, (pm, ein, eout) in tot.items():
        lines.append(f"| {s} | {len(table[s])} | {pm:.1f} | {ein:.1f} | {eout:.1f} | {100 * (ref - pm) / ref:.1f} % |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.experiment", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("which", choices=("table7", "simulation"))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="table7.md")
    ap.add_argument("--speeds", default=",".join(report.SPEEDS))
    ap.add_argument("--loads", default="0,100,200")
    ap.add_argument("--periods", default="10,15,20,25,30", help="simulation: trajectory times [s]")
    ap.add_argument("--dvs-common", choices=("mbc_orig", "mbc_two_act"), default="mbc_orig",
                    help="MBC variant of the DVS 1 pS cases (the thesis measured MBC_Orig)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()

    def progress(i, n):
        print(f"\r{i}/{n} runs, {time.perf_counter() - t0:.0f} s", end="", file=sys.stderr, flush=True)

    if a.which == "simulation":
        loads = [int(x) for x in (a.loads if a.loads != "0,100,200" else "0,75,150,225,300").split(",")]
        table, results = simulation_study(loads=loads, periods=[float(x) for x in a.periods.split(",")], jobs=a.jobs,
                                          progress=progress)
        print(file=sys.stderr)
        text = simulation_markdown(table)
    else:
        table, results = table7(speeds=a.speeds.split(","), loads=[int(x) for x in a.loads.split(",")], jobs=a.jobs,
                                dvs_common=a.dvs_common, progress=progress)
        print(file=sys.stderr)
        text = report.markdown(table, params.load()["thesis_results"])
    with open(a.out, "w") as fh:
        fh.write(text)
    with open(a.out.rsplit(".", 1)[0] + ".json", "w") as fh:
        json.dump(results, fh, indent=1, default=str)
    print(text)
    print(f"{len(results)} runs in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

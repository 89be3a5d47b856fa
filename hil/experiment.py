"""The thesis's experiments on the bench: Table 7 (section 7.3) and the simulation study of 6.1.9.

``table7()`` runs the measured matrix, 3 speeds x CW/CCW x 0/100/200 kg x {proportional, DVS} x {1 pS,
2 pS}, one lockstep closed loop per case (the bench is deterministic; ``seeds`` repeats with other sensor
noise), in parallel processes, and returns a Table-7-shaped dict for ``hil.report``. ``simulation_study()``
runs 6.1.9's matrix: emulated proportional, MBC_Orig, MBC_TwoActMod, MBC_PresTankMod with 1 and 2 pS.

    python -m hil.experiment table7 [--jobs 2] [--out report.md]
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from concurrent.futures import ProcessPoolExecutor

from hil import params, report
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m hil.experiment", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("which", choices=("table7",))
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--out", default="table7.md")
    ap.add_argument("--speeds", default=",".join(report.SPEEDS))
    ap.add_argument("--loads", default="0,100,200")
    ap.add_argument("--dvs-common", choices=("mbc_orig", "mbc_two_act"), default="mbc_orig",
                    help="MBC variant of the DVS 1 pS cases (the thesis measured MBC_Orig)")
    a = ap.parse_args(argv)
    t0 = time.perf_counter()

    def progress(i, n):
        print(f"\r{i}/{n} runs, {time.perf_counter() - t0:.0f} s", end="", file=sys.stderr, flush=True)

    table, results = table7(speeds=a.speeds.split(","), loads=[int(x) for x in a.loads.split(",")], jobs=a.jobs,
                            dvs_common=a.dvs_common, progress=progress)
    print(file=sys.stderr)
    thesis = params.load()["thesis_results"]
    text = report.markdown(table, thesis)
    with open(a.out, "w") as fh:
        fh.write(text)
    with open(a.out.rsplit(".", 1)[0] + ".json", "w") as fh:
        json.dump(results, fh, indent=1, default=str)
    print(text)
    print(f"{len(results)} runs in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

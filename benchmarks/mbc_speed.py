"""Speed of the MBC: one motion-control step of both actuators, and one 1 ms signal-processing call.

    python benchmarks/mbc_speed.py [--variant MBC_Orig] [--supply independent] [--steps 2000]

Synthetic but representative inputs: sinusoidal velocity references on both actuators (motion enabled
most of the time, both directions, mode changes), chamber pressures consistent with a slowly varying load
force, supply pressures near the controller's own references. The 20 process() calls between steps
(20 ms at 1 ms) are timed separately. Prints median and p99 in microseconds, of wall-clock time and of
the thread's CPU time (on a shared machine the wall-clock tail shows preemption by other processes).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import numpy as np  # noqa: E402

from controllers.mbc import ActuatorMeasurement, MBCController  # noqa: E402
from machine import params  # noqa: E402


def run(variant: str, supply: str, steps: int, tank_Pa: float) -> dict:
    P = params.load({"supply.tank.gauge_Pa": tank_Pa} if tank_Pa else None)
    c = MBCController(P, variant, supply)
    AA, AB = c.cfg.A_A, c.cfg.A_B
    n_sub = int(round(c.motion_dt / c.signal_dt))
    pS = [5e6, 5e6]
    t_step, c_step, t_proc = [], [], []
    modes = set()
    k = 0
    for s in range(steps + 50):
        t = s * c.motion_dt
        F = (12e3 + 6e3 * math.sin(0.5 * t), -2e3 + 8e3 * math.sin(0.8 * t + 1.0))
        v = (0.05 * math.sin(0.7 * t), 0.04 * math.cos(0.9 * t))
        for _ in range(n_sub):
            meas = []
            for i in range(2):
                pB = 2e6 + 0.2e6 * math.sin(600 * k * 1e-3 + i)
                pA = (F[i] + pB * AB) / AA
                meas.append(ActuatorMeasurement(pS[i], tank_Pa, pA, pB, v[i]))
            t0 = time.perf_counter()
            c.process(meas, k * 1e-3)
            t_proc.append(time.perf_counter() - t0)
            k += 1
        t0, c0 = time.perf_counter(), time.thread_time()
        out = c.step(v, t)
        dt, dc = time.perf_counter() - t0, time.thread_time() - c0
        if s >= 50:  # after the numba compile / warm-up
            t_step.append(dt)
            c_step.append(dc)
        pS = [0.7 * pS[i] + 0.3 * out.pS_ref_line[i] for i in range(2)]
        modes.add((out.lift.mode_actual_name, out.tilt.mode_actual_name))
    ts = np.array(t_step) * 1e6
    cs = np.array(c_step) * 1e6
    tp = np.array(t_proc[50 * n_sub:]) * 1e6
    return {"step_median_us": float(np.median(ts)), "step_p99_us": float(np.percentile(ts, 99)),
            "step_cpu_median_us": float(np.median(cs)), "step_cpu_p99_us": float(np.percentile(cs, 99)),
            "process_median_us": float(np.median(tp)), "process_p99_us": float(np.percentile(tp, 99)),
            "modes": sorted(modes)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--variant", default="all", help="MBC_Orig | MBC_TwoActMod | MBC_PresTankMod | all")
    ap.add_argument("--supply", default="independent", choices=["independent", "common"])
    ap.add_argument("--steps", type=int, default=2000)
    args = ap.parse_args(argv)
    variants = ["MBC_Orig", "MBC_TwoActMod", "MBC_PresTankMod"] if args.variant == "all" else [args.variant]
    for var in variants:
        supply = "common" if var == "MBC_TwoActMod" else args.supply
        tank = 1e6 if var == "MBC_PresTankMod" else 0.0
        r = run(var, supply, args.steps, tank)
        print(f"{var:16s} supply={supply:11s} step of both actuators: wall median {r['step_median_us']:6.1f} us,"
              f" p99 {r['step_p99_us']:7.1f} us; CPU median {r['step_cpu_median_us']:6.1f} us,"
              f" p99 {r['step_cpu_p99_us']:6.1f} us | process(): median {r['process_median_us']:5.1f} us,"
              f" p99 {r['process_p99_us']:6.1f} us | {len(r['modes'])} mode pairs")


if __name__ == "__main__":
    main()

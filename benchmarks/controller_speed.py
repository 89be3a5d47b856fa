"""Compute time of the controllers and wall time of a full lockstep circle (issue 3 section 4).

Prints the MBC's time per motion-control step for both actuators together (median and p99 over a circle
run, measured inside the closed loop so the states and pressures are realistic), and the wall time of one
lockstep 15 s medium circle (plus its 1 s holds) for the DVS and the proportional system.

    python benchmarks/controller_speed.py
"""

from __future__ import annotations

import time

import numpy as np

from hil.lockstep import ClosedLoop, RunSpec


def main() -> None:
    loop = ClosedLoop(RunSpec(controller="mbc_orig", supply="independent", load_kg=100.0, speed="medium"))
    ctl = loop.valve_ctl
    times = []
    step = ctl.step

    def timed(*a, **k):
        t0 = time.perf_counter()
        out = step(*a, **k)
        times.append(time.perf_counter() - t0)
        return out

    ctl.step = timed
    loop.run()                                         # warm-up: JIT, caches
    times.clear()
    loop = ClosedLoop(RunSpec(controller="mbc_orig", supply="independent", load_kg=100.0, speed="medium"))
    loop.valve_ctl.step = timed
    step = loop.valve_ctl.__class__.step.__get__(loop.valve_ctl)
    r = loop.run()
    t = np.array(times) * 1e3
    print(f"MBC step, both actuators: median {np.median(t):.3f} ms, p99 {np.percentile(t, 99):.3f} ms, "
          f"max {t.max():.3f} ms over {t.size} steps (goal <= 2 ms per 20 ms step)")
    print(f"lockstep medium circle, DVS/MBC_Orig 2 pS: {r.t[-1] + 1e-3:.1f} s simulated in {r.wall_s:.2f} s wall "
          f"(15 s circle + holds; goal <= 5 s for the circle)")
    r2 = ClosedLoop(RunSpec(controller="proportional", supply="common", load_kg=100.0, speed="medium")).run()
    print(f"lockstep medium circle, proportional 1 pS: {r2.wall_s:.2f} s wall")
    print(f"circle_wall_s={r.wall_s * 15.0 / (r.t[-1] + 1e-3):.2f}")


if __name__ == "__main__":
    main()

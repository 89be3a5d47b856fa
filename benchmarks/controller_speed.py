"""Compute time of the controllers and wall time of a full lockstep circle.

Prints the MBC's time per motion-control step for both actuators together (median and p99 over a circle
run, measured inside the closed loop so the states and pressures are realistic), and the wall time of one
lockstep 15 s medium circle (plus its 1 s holds) for the DVS and the proportional system.

    python benchmarks/controller_speed.py
"""

from __future__ import annotations

import time

import numpy as np

from hil.lockstep import ClosedLoop, RunSpec


def timed_loop(times: list) -> ClosedLoop:
    """A medium circle closed loop whose MBC step records its compute time into ``times``."""
    loop = ClosedLoop(RunSpec(controller="mbc_orig", supply="independent", load_kg=100.0, speed="medium"))
    step = loop.valve_ctl.step

    def timed(*a, **k):
        t0 = time.perf_counter()
        out = step(*a, **k)
        times.append(time.perf_counter() - t0)
        return out

    loop.valve_ctl.step = timed
    return loop


def main() -> None:
    warm: list = []
    timed_loop(warm).run()                             # warm-up: JIT, caches
    times: list = []
    loop = timed_loop(times)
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

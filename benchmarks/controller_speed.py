"""Compute time of the controllers and wall time of a full lockstep circle.

Prints the MBC's time per motion-control step for both actuators together (median and p99 over a circle
run, measured inside the closed loop so the states and pressures are realistic), the wall time of one
lockstep 15 s medium circle (plus its 1 s holds) for the DVS and the proportional system, and per thesis
controller the compute time of its 1 ms path alone (signal processing, DHPMS controller, applying the motion
result) per period and of its motion step alone (reference, position control, valve controller) per step:
what the realtime controller process runs in its 1 ms period and in the motion step's worker beside it.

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


def split_times(controller: str, supply: str) -> tuple[np.ndarray, np.ndarray]:
    """Per period the compute time of a thesis controller's 1 ms path alone (its ``period`` less the motion
    step run inline in it) and per motion step the step's time [us], over a medium circle in-process: the
    thread's CPU time, so that what else runs on a shared machine does not count."""
    loop = ClosedLoop(RunSpec(controller=controller, supply=supply, load_kg=100.0, speed="medium"))
    ctl = loop.stack.controller
    period, step = ctl.period, ctl.motion.step
    fast, steps = [], []

    def timed_step(t, snapshot):
        t0 = time.thread_time()
        out = step(t, snapshot)
        steps.append(time.thread_time() - t0)
        return out

    def timed_period(k):
        n = len(steps)
        t0 = time.thread_time()
        period(k)
        fast.append(time.thread_time() - t0 - (steps[-1] if len(steps) > n else 0.0))

    ctl.motion.step, ctl.period = timed_step, timed_period
    loop.run()
    return np.array(fast) * 1e6, np.array(steps) * 1e6


def print_split() -> None:
    """The 1 ms path and the motion step of the five thesis controllers, p50 / p99 of the CPU time [us]."""
    for controller, supply in (("mbc_orig", "independent"), ("mbc_two_act", "common"),
                               ("mbc_pres_tank", "independent"), ("emulated_prop", "independent"),
                               ("proportional", "common")):
        fast, steps = split_times(controller, supply)
        print(f"{controller:<14} CPU: 1 ms path per period p50 {np.median(fast):5.0f} us, p99 {np.percentile(fast, 99):5.0f} "
              f"us; motion step p50 {np.median(steps):5.0f} us, p99 {np.percentile(steps, 99):5.0f} us "
              f"({steps.size} steps)")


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
    print_split()


if __name__ == "__main__":
    main()

"""Per-period cost of the plant side of a closed loop: ``board.step()`` + ``board.commit()`` split into parts.

Runs the default lockstep closed loop (``hil.lockstep.ClosedLoop``: the circle, mbc_orig) and times, per 1 ms
I/O period, the board's step and commit (the plant process's work once a command has arrived), split into
the coil driver stage (``coils.voltages``), the compiled kernel (``plant.step``), the sensor sampling
(``sensors.sample``) and the rest (commands, the board's own Python). The controller stack runs too but is
not timed. Prints the mean and median wall time per period [us] of each part and the thread CPU time of the
whole step; with ``--profile`` also a cProfile of the step (the profiler's overhead inflates every figure).

    python benchmarks/plant_period.py [--seconds 17] [--profile]

The last line is ``step_us=<mean wall us per period>``. The machine may be shared: compare two versions side
by side in one run, alternating (run this script with each version's PYTHONPATH).
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import time

import numpy as np


def _timed(fn, acc: list):
    """``fn`` wrapped so that each call adds its wall time [ns] to ``acc[0]``."""
    clock = time.perf_counter_ns

    def wrapper(*a, **k):
        t0 = clock()
        r = fn(*a, **k)
        acc[0] += clock() - t0
        return r
    return wrapper


def run(seconds: float | None, profile: bool) -> dict:
    from hil.lockstep import ClosedLoop, RunSpec

    loop = ClosedLoop(RunSpec())
    stack, board, plant = loop.stack, loop.board, loop.plant
    n = stack.n_periods if seconds is None else min(stack.n_periods, int(round(seconds / plant.io_period)))
    parts = {"coils": [0], "kernel": [0], "sensors": [0]}
    board.coils.voltages = _timed(board.coils.voltages, parts["coils"])
    plant.step = _timed(plant.step, parts["kernel"])
    board.sensors.sample = _timed(board.sensors.sample, parts["sensors"])
    wall = np.empty(n, dtype=np.int64)
    cpu = np.empty(n, dtype=np.int64)
    per = {k: np.empty(n, dtype=np.int64) for k in parts}
    prof = cProfile.Profile() if profile else None
    clock, tclock = time.perf_counter_ns, time.thread_time_ns
    skip = min(n // 10, 500)                     # the first periods compile and settle: not timed
    for k in range(n):
        stack.period(k)
        before = {p: v[0] for p, v in parts.items()}
        profiling = prof is not None and k >= skip
        if profiling:
            prof.enable()
        c0, t0 = tclock(), clock()
        board.step()
        board.commit()
        t1, c1 = clock(), tclock()
        if profiling:
            prof.disable()
        wall[k], cpu[k] = t1 - t0, c1 - c0
        for p, v in parts.items():
            per[p][k] = v[0] - before[p]
    stack.close()
    out = {"periods": n - skip, "step": wall[skip:], "cpu": cpu[skip:]}
    out.update({p: v[skip:] for p, v in per.items()})
    out["rest"] = out["step"] - sum(out[p] for p in parts)
    if prof is not None:
        s = io.StringIO()
        pstats.Stats(prof, stream=s).sort_stats("tottime").print_stats(18)
        out["profile"] = s.getvalue()
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=None, help="simulated seconds (default: the whole circle)")
    ap.add_argument("--profile", action="store_true", help="also print a cProfile of board.step + commit")
    a = ap.parse_args(argv)
    r = run(a.seconds, a.profile)
    print(f"{r['periods']} periods timed (board.step + commit), us per period:")
    print(f"{'part':<10}{'mean':>9}{'median':>9}")
    for p in ("kernel", "sensors", "coils", "rest", "step", "cpu"):
        v = r[p] / 1e3
        print(f"{p:<10}{v.mean():9.1f}{np.median(v):9.1f}")
    if "profile" in r:
        print(r["profile"])
    print(f"step_us={r['step'].mean() / 1e3:.2f}")


if __name__ == "__main__":
    main()

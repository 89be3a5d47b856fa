"""Where a realtime controller's 1 ms cycles go, from a recording's '/controller/timing'.

    python benchmarks/controller_cycles.py RUN.mcap [--every N]

Prints the compute time per cycle (drained frames to sent commands) as mean, p50, p99 and max, the overruns
(a cycle that ends more than one period after its deadline), and the mean and p99 compute time at each phase
of the motion-control period (``--every`` cycles; default: the run's ``run.motion_dt_s``, else the machine's
``control.rates.motion_s``, over the machine's I/O period): the phases that carry a motion step's submission, its result or a DHPMS decision stand out.
"""
import argparse
import sys
import tomllib

import numpy as np

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
from machine import params
from recordings.reader import Reader


def motion_every(r: Reader) -> int:
    """Cycles per motion step of the recorded run: its scenario's run.motion_dt_s over the machine's I/O period."""
    P = params.load()
    dt = P["control"]["rates"]["motion_s"]
    for a in r.attachments():
        if a.name == "scenario.toml":
            dt = tomllib.loads(a.data.decode()).get("run", {}).get("motion_dt_s", dt)
    return max(1, round(dt / P["simulation"]["integration"]["io_period_s"]))


def phases(d: dict, every: int) -> list[tuple[int, float, float, int]]:
    """Per phase of the ``every``-cycle motion period, of '/controller/timing' columns ``d``: (phase, mean
    compute [us], p99 compute [us], overruns)."""
    c, k, ov = d["compute_us"], d["cycle"].astype(int) % every, d["overrun"].astype(bool)
    return [(i, float(c[k == i].mean()), float(np.percentile(c[k == i], 99)), int(ov[k == i].sum()))
            for i in range(every) if (k == i).any()]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mcap")
    ap.add_argument("--every", type=int, default=None, help="cycles per motion step (default: the run's)")
    a = ap.parse_args(argv)
    with Reader(a.mcap, warn=False) as r:
        if "/controller/timing" not in r.channels:
            print(f"{a.mcap}: no '/controller/timing' (a lockstep run, or recorded before the channel existed)")
            return 1
        d = r.to_arrays("/controller/timing")
        every = a.every or motion_every(r)
    c, ov = d["compute_us"], d["overrun"].astype(bool)
    print(f"{len(c)} cycles: compute mean {c.mean():.0f} us, p50 {np.percentile(c, 50):.0f}, "
          f"p99 {np.percentile(c, 99):.0f}, max {c.max():.0f}; overruns {int(ov.sum())}; "
          f"start jitter p99 {np.percentile(np.abs(d['jitter_us']), 99):.0f} us")
    print(f"by phase of the {every}-cycle motion period (phase: mean / p99 compute [us], overruns):")
    for i, mean, p99, n in phases(d, every):
        print(f"  {i:3d}: {mean:6.0f} / {p99:6.0f}  {n:5d}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

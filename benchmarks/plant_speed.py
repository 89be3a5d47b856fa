"""Real-time factor of the full plant at its production step, and its start-up time.

The plant runs the fixed exercise of ``plant_rt.exercise``: all 66 valves switching, both cylinders
moving, the DHPMS pumping to both lines and motoring from one. Prints the RTF (simulated s per wall s,
best of several repeats: the machine is shared), the RTF at other steps side by side, and the start-up
time of a fresh process with a cold and a warm JIT cache. The last line is ``rtf=<number>``.

    python benchmarks/plant_speed.py [--seconds 5] [--repeats 5] [--production-only]

``--production-only`` skips the start-up times and the other steps (for side-by-side comparisons of two
versions of the kernel on a shared machine). The time is the process's CPU time with
``--cpu-time`` (less sensitive to other processes on the machine than the wall clock).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time

import numpy as np

STARTUP = "import time; t=time.perf_counter(); from plant_rt.plant import Plant; p=Plant(); p.step(); " \
          "print(time.perf_counter()-t)"


def measure(step_s: float | None, seconds: float, repeats: int, clock=time.perf_counter) -> tuple[float, float]:
    from plant_rt import kernel
    from plant_rt.exercise import Exercise
    from plant_rt.plant import Plant, PlantConfig

    plant = Plant(PlantConfig(step_s=step_s, line_gauge_Pa=8e6))
    ex = Exercise(plant)
    for _ in range(300):                      # warm-up: JIT, transients
        ex.step()
    periods = int(seconds / plant.io_period)
    # record the exercise's input sequence once, so that the timed loop is the plant alone
    start = plant.s.copy()
    inputs = np.empty((periods, plant.u.size))
    for k in range(periods):
        ex.step()
        inputs[k] = plant.u
    best = float("inf")
    for _ in range(repeats):
        plant.s[:] = start
        t0 = clock()
        for k in range(periods):
            plant.u[:] = inputs[k]
            kernel.advance(plant.s, plant.u, plant.prm, plant.rows, plant.geometry)
        best = min(best, clock() - t0)
    t0 = time.perf_counter()
    plant.s[:] = start
    for _ in range(periods):
        ex.step()
    driven = time.perf_counter() - t0
    return periods * plant.io_period / best, periods * plant.io_period / driven


def startup(cache_dir: str) -> float:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache_dir)
    out = subprocess.run([sys.executable, "-c", STARTUP], env=env, capture_output=True, text=True, check=True)
    return float(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--production-only", action="store_true", help="only the production step's rtf")
    ap.add_argument("--cpu-time", action="store_true", help="time the plant by the process's CPU time")
    a = ap.parse_args()
    from machine import params
    prod = params.load()["simulation"]["integration"]["step_s"]
    clock = time.process_time if a.cpu_time else time.perf_counter
    if a.production_only:
        rtf, _ = measure(None, a.seconds, a.repeats, clock)
        print(f"production step {prod * 1e6:.0f} us: {1e3 / rtf:.2f} us per 1 ms I/O period")
        print(f"rtf={rtf:.1f}")
        return
    with tempfile.TemporaryDirectory() as cache:
        cold = startup(cache)
        warm = startup(cache)
    print(f"start-up to the first I/O period: cold JIT cache {cold:.2f} s, warm cache {warm:.2f} s")
    for h in (50e-6, 100e-6, 125e-6, 200e-6):
        rtf, rtf_driven = measure(h, a.seconds / 2, max(1, a.repeats // 2))
        tag = " (production)" if abs(h - prod) < 1e-12 else ""
        print(f"step {h * 1e6:5.0f} us: rtf {rtf:6.1f} plant alone, {rtf_driven:6.1f} with the Python exercise "
              f"driver{tag}")
    rtf, rtf_driven = measure(None, a.seconds, a.repeats, clock)
    print(f"production step {prod * 1e6:.0f} us, full plant, all 66 valves switching: rtf {rtf:.1f} "
          f"(with the Python exercise driver {rtf_driven:.1f})")
    print(f"rtf={rtf:.1f}")


if __name__ == "__main__":
    main()

"""The bench's cost: the full process stack against the in-process loop, and realtime timing health.

    python benchmarks/bench_speed.py [--seconds S] [--realtime-seconds S] [--no-record] [--live]

0. the plant alone at its production step (benchmarks/plant_speed.py), its real-time factor (goal >= 50);
1. lockstep, the 15 s medium circle (17 s with the holds) of the default scenario, measured side by side:
   in one process (``hil.lockstep.ClosedLoop``: plant + in-memory drivers + controllers) and through the full
   stack (``hil run``: plant, controller and recorder processes over the Zenoh CAN bus, every signal to MCAP),
   with and without the recorder; the ratio is loop wall time to loop wall time (start-up printed apart).
   Goal: the full stack within 2x of in-process.
2. realtime, a 60 s run: the plant's period jitter (start of each 1 ms cycle against its deadline), the
   command latency (a controller frame's send time to its application at a plant period start), overruns.
   Goals: p99 jitter <= 100 us, 0 overruns, p99 latency <= 1 ms, the processes' CPU per second of realtime
   <= 0.7 core, no sample lost by the recorder. Side by side, what the machine itself allows: a bare 1 ms
   sleep loop alone in a process (SCHED_FIFO where allowed, 1 us timer slack), just before; and from the
   controller's /controller/timing, the phases of the motion period whose cycles are heavy, with their overruns.
3. the table: every figure above in one summary with its goal. CPU per second of realtime is given twice: the
   whole processes' (start-up included) and the steady state (the slope of the processes' CPU time, sampled
   from /proc every 0.5 s, over the middle of the run): the table's goal is on the steady state.
4. with ``--live``: realtime runs without and with the Foxglove live server, without and with a connected
   client, side by side (benchmarks/live_cost.py).
No assertions: the figures vary with the machine's load (2 shared cores); the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import numpy as np

import controller_cycles  # benchmarks/controller_cycles.py


def in_process(duration: float | None) -> float:
    from hil import scenario
    from hil.lockstep import ClosedLoop

    sets = [f"run.duration_s={duration}"] if duration else []
    loop = ClosedLoop(scenario.load("circle", sets).run_spec())
    cpu = os.times()
    wall = loop.run().wall_s
    now = os.times()
    return wall, now.user + now.system - cpu.user - cpu.system


class CpuSampler:
    """The CPU time of a run's plant, controller and recorder processes (their ``/proc/PID/stat``, found by the
    run directory on their command lines), sampled every ``every_s`` in a thread."""

    def __init__(self, run_dir: pathlib.Path, every_s: float = 0.5):
        import threading

        self.key = str(run_dir).encode()
        self.every_s = every_s
        self.samples: list[tuple[float, dict[str, float]]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, daemon=True)
        self._tick = os.sysconf("SC_CLK_TCK")

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def _pids(self) -> dict[str, list[int]]:
        """Each role's processes: the process started as ``hil.run.ROLE`` and any it forked (the controller's
        motion worker has its command line)."""
        out: dict[str, list[int]] = {}
        for pid in os.listdir("/proc"):
            if not pid.isdigit():
                continue
            try:
                cmd = pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
            except OSError:
                continue
            if any(self.key in c for c in cmd):
                for role in ("plant", "controller", "recorder"):
                    if f"hil.run.{role}".encode() in cmd:
                        out.setdefault(role, []).append(int(pid))
        return out

    def _loop(self) -> None:
        import time

        while not self._stop.wait(self.every_s):
            cpu = {}
            for role, pids in self._pids().items():
                total, seen = 0.0, False
                for pid in pids:
                    try:
                        f = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                    except OSError:
                        continue
                    total += (int(f[11]) + int(f[12])) / self._tick
                    seen = True
                if seen:
                    cpu[role] = total
            if cpu:
                self.samples.append((time.monotonic(), cpu))

    def steady(self, first: float = 0.25, last: float = 0.9) -> dict[str, float]:
        """CPU seconds per second of each process over the [first, last] part of the samples in which all
        three processes were seen."""
        full = [(t, c) for t, c in self.samples if len(c) == 3]
        if len(full) < 4:
            return {}
        a, b = full[int(first * (len(full) - 1))], full[int(last * (len(full) - 1))]
        span = b[0] - a[0]
        return {r: (b[1][r] - a[1][r]) / span for r in ("plant", "controller", "recorder")} if span > 0 else {}


def full_stack(duration: float | None, realtime: bool = False, record: bool = True) -> dict:
    import json

    from hil import scenario
    from hil.run.supervisor import Supervisor

    sets = [f"run.duration_s={duration}"] if duration else []
    with tempfile.TemporaryDirectory() as d:
        run = pathlib.Path(d) / "run"
        with CpuSampler(run) as cpu:
            s = Supervisor(scenario.load("circle", sets), run, realtime=realtime, record=record).run()
        s["cpu_steady"] = cpu.steady()
        s["controller_timing"] = json.loads((run / "controller.json").read_text()).get("timing", {})
        size = (run / "run.mcap").stat().st_size if record else 0
        if record:
            from recordings.reader import Reader

            s["timing"]["cpu_s"]["recorder"] = json.loads((run / "recorder.json").read_text()).get("cpu_s")
            r = Reader(run / "run.mcap", warn=False)
            status = r.metadata.get("recording_status", {})
            s["lost_samples"] = json.loads(status.get("lost_samples", "{}"))
            if realtime and "/controller/timing" in r.channels:
                s["controller_cycles"] = r.to_arrays("/controller/timing")
                s["motion_every"] = controller_cycles.motion_every(r)
    s["mcap_MB"] = size / 1e6
    return s


def _split(ct: dict) -> tuple[float | None, float | None]:
    """The controller's 1 ms path (its period thread's compute) and its motion step in the slow task's worker
    (wall time), p99 [us], from its timing in controller.json; None where it has none (no slow task)."""
    return ct.get("compute_us_p99"), ct.get("motion_step_us_p99")


def summary_table(rows) -> str:
    """``rows``: (figure, value text, goal text, met: True/False/None)."""
    w0 = max(len("figure"), *(len(r[0]) for r in rows))
    w1 = max(len("measured"), *(len(r[1]) for r in rows))
    w2 = max(len("goal"), *(len(r[2]) for r in rows))
    out = [f"  {'figure':<{w0}}  {'measured':>{w1}}  {'goal':<{w2}}  met",
           f"  {'-' * w0}  {'-' * w1}  {'-' * w2}  ---"]
    for name, value, goal, met in rows:
        out.append(f"  {name:<{w0}}  {value:>{w1}}  {goal:<{w2}}  {'-' if met is None else ('yes' if met else 'NO')}")
    return "\n".join(out)


_BARE_LOOP = """
import ctypes, json, os, sys, time
ctypes.CDLL(None).prctl(29, 1000, 0, 0, 0)
try:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(50))
    fifo = True
except (AttributeError, PermissionError, OSError):
    fifo = False
n = int(float(sys.argv[1]) * 1000)
t0 = time.monotonic() + 0.01
late = []
for k in range(n):
    d = t0 + k * 1e-3
    while (left := d - time.monotonic()) > 0:
        time.sleep(left)
    late.append(time.monotonic() - d)
late.sort()
print(json.dumps({"fifo": fifo, "p50_us": late[n // 2] * 1e6, "p99_us": late[int(n * 0.99)] * 1e6,
                  "max_us": late[-1] * 1e6, "late_pct": 100.0 * sum(x > 1e-3 for x in late) / n}))
"""


def bare_loop(seconds: float) -> dict:
    """A bare 1 ms loop's lateness on this machine now (another process, nothing else in it)."""
    import json
    import subprocess

    out = subprocess.run([sys.executable, "-c", _BARE_LOOP, str(seconds)], capture_output=True, text=True,
                         check=True).stdout
    return json.loads(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=None, help="lockstep run length (default: the whole circle)")
    ap.add_argument("--realtime-seconds", type=float, default=60.0, help="0: skip the realtime part")
    ap.add_argument("--no-record", action="store_true", help="skip the run with the recorder")
    ap.add_argument("--live", action="store_true", help="also the live server's cost (benchmarks/live_cost.py)")
    a = ap.parse_args(argv)
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores)")
    from plant_speed import measure  # benchmarks/plant_speed.py: the plant alone at 100 us

    rtf, _ = measure(None, 5.0, 3)
    print(f"plant alone at the production step (100 us): rtf {rtf:.1f} (best of 3, 5 s each)")
    t_mem, c_mem = in_process(a.seconds)
    runs = [("full stack, recorder off", full_stack(a.seconds, record=False))]
    if not a.no_record:
        runs.append(("full stack, every signal to MCAP", full_stack(a.seconds)))
    t_mem2, c_mem2 = in_process(a.seconds)         # again after, to see the machine's drift
    mem, cmem = min(t_mem, t_mem2), min(c_mem, c_mem2)
    sim = runs[0][1]["timing"]["sim_s"]
    print(f"lockstep {sim:.1f} s circle (default scenario):")
    print(f"  in one process:                    {mem:6.2f} s loop wall  ({sim / mem:5.2f}x real time; "
          f"before/after {t_mem:.2f}/{t_mem2:.2f} s); CPU {cmem:.2f} s = {cmem / sim:.2f} core per second of "
          f"machine time")
    ratios = []
    for name, s in runs:
        tm = s["timing"]
        ratios.append(tm["loop_wall_s"] / mem)
        lw = tm["loop_wall_s"]
        cpu = {k: v for k, v in tm["cpu_s"].items() if v is not None}
        print(f"  {name:<34} {lw:6.2f} s loop wall  ({sim / lw:5.2f}x real time) = x{lw / mem:.2f} of in-process; "
              f"{tm['wall_s']:.1f} s with start-up" + (f"; {s['mcap_MB']:.1f} MB MCAP" if s["mcap_MB"] else ""))
        print(f"  {'':<34} CPU (whole processes, start-up included): "
              + ", ".join(f"{k} {v:.2f} s" for k, v in cpu.items()) + f"; sum x{sum(cpu.values()) / cmem:.2f}")
    rows = [("plant alone rtf (100 us step)", f"{rtf:.1f}", ">= 50", rtf >= 50.0),
            ("in-process loop CPU [core per s of machine time]", f"{cmem / sim:.2f}", "(reference)", None),
            ("lockstep full stack / in-process, recorder off", f"x{ratios[0]:.2f}", "<= x1.5", ratios[0] <= 1.5)]
    if len(ratios) > 1:
        rows.append(("lockstep full stack / in-process, all to MCAP", f"x{ratios[1]:.2f}", "<= x2.0",
                     ratios[1] <= 2.0))
    if a.realtime_seconds > 0:
        b = bare_loop(min(a.realtime_seconds, 20.0))
        print(f"bare 1 ms sleep loop ({'SCHED_FIFO' if b['fifo'] else 'normal scheduling'}), "
              f"{min(a.realtime_seconds, 20.0):.0f} s: lateness p50 {b['p50_us']:.0f} us, p99 {b['p99_us']:.0f} us, "
              f"max {b['max_us'] / 1e3:.1f} ms, {b['late_pct']:.1f} % of periods more than 1 ms late")
        s = full_stack(a.realtime_seconds, realtime=True)
        tm = s["timing"]
        print(f"realtime {tm['sim_s']:.1f} s run: plant period jitter p99 {tm['period_jitter_us_p99']:.0f} us, "
              f"command latency p50 {tm['latency_us_p50']:.0f} us / p99 {tm['latency_us_p99']:.0f} us, "
              f"plant overruns {tm['overruns']}; controller jitter p99 {tm['controller_jitter_us_p99']:.0f} us, "
              f"compute p99 {tm['controller_compute_us_p99']:.0f} us, overruns {tm['controller_overruns']}")
        print(f"  tracking: lift RMS {s['tracking']['lift_rms_mm']:.2f} mm, tilt RMS {s['tracking']['tilt_rms_mm']:.2f} mm; "
              f"watchdog trips {s['safety']['watchdog_trips']}; CPU " +
              ", ".join(f"{k} {v:.1f} s" for k, v in tm["cpu_s"].items() if v is not None))
        cpu = {k: v for k, v in tm["cpu_s"].items() if v is not None}
        lost = s.get("lost_samples", {})
        print("  CPU per second of realtime, whole processes: " +
              " + ".join(f"{k} {v / tm['sim_s']:.2f}" for k, v in cpu.items())
              + f" = {sum(cpu.values()) / tm['sim_s']:.2f} core; recording lost samples: "
              + (", ".join(f"{k} {n}" for k, n in lost.items()) or "none"))
        steady = s["cpu_steady"]
        if steady:
            print("  CPU per second of realtime, steady state: " + " + ".join(f"{k} {v:.2f}" for k, v in steady.items())
                  + f" = {sum(steady.values()):.2f} core")
        if "controller_cycles" in s:                  # where the controller's cycles go (/controller/timing)
            d, every = s["controller_cycles"], s["motion_every"]
            base = float(np.median(d["compute_us"]))
            heavy = [h for h in controller_cycles.phases(d, every) if h[1] > 1.5 * base]
            print(f"  controller cycles: compute p50 {base:.0f} us; overruns {int(d['overrun'].sum())}, of which in "
                  f"the phases of the {every}-cycle motion period whose mean compute exceeds 1.5 x p50: "
                  f"{sum(h[3] for h in heavy)}" + "".join(f"; phase {i}: mean {m:.0f} us, {n} overruns"
                                                         for i, m, _, n in heavy)
                  + " (benchmarks/controller_cycles.py reads a run's recording)")
        io_p99, motion_p99 = _split(s["controller_timing"])
        n_lost = sum(lost.values())
        jit, lat50, lat99 = tm["period_jitter_us_p99"], tm["latency_us_p50"], tm["latency_us_p99"]
        comp = tm["controller_compute_us_p99"]
        rows[1:1] = [
            ("bare 1 ms loop lateness p99 [us]", f"{b['p99_us']:.0f}", "(the machine)", None),
            ("bare 1 ms loop periods > 1 ms late [%]", f"{b['late_pct']:.1f}", "(the machine)", None)]
        rows += [
            (f"realtime {tm['sim_s']:.0f} s: plant period jitter p99 [us]", f"{jit:.0f}", "<= 100", jit <= 100.0),
            ("realtime: overruns plant / controller", f"{tm['overruns']} / {tm['controller_overruns']}", "0 / 0",
             tm["overruns"] == 0 and tm["controller_overruns"] == 0),
            ("realtime: command latency p50 / p99 [us]", f"{lat50:.0f} / {lat99:.0f}", "p99 <= 1000", lat99 <= 1000.0),
            ("realtime: controller compute p99 per period [us]", f"{comp:.0f}", "<= 300", comp <= 300.0),
            ("  of it the 1 ms path p99 [us]", "n/a" if io_p99 is None else f"{io_p99:.0f}",
             "(motion-step split)", None),
            ("  the motion step beside it, p99 wall [us]", "n/a" if motion_p99 is None else f"{motion_p99:.0f}",
             "(motion-step split)", None)]
        whole = {k: v / tm["sim_s"] for k, v in cpu.items()}
        for role in ("plant", "controller", "recorder"):
            rows.append((f"realtime CPU {role} [core], steady (whole process)",
                         f"{steady.get(role, float('nan')):.2f} ({whole.get(role, float('nan')):.2f})", "", None))
        tot = sum(steady.values()) if steady else float("nan")
        rows += [("realtime CPU plant+controller+recorder [core], steady (whole)",
                  f"{tot:.2f} ({sum(whole.values()):.2f})", "<= 0.7", tot <= 0.7 if steady else None),
                 ("realtime: samples lost by the recorder", f"{n_lost}", "0", n_lost == 0)]
    if a.live:
        from live_cost import table  # benchmarks/live_cost.py: realtime with and without hil run --live

        table(min(a.realtime_seconds, 20.0) if a.realtime_seconds > 0 else 20.0)
    print(f"load average after: {os.getloadavg()[0]:.2f} (2 cores, shared: wall-time figures are noisy)")
    print("summary:")
    print(summary_table(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""What the tests of ``hil run`` with real processes share: starting a run, reading its progress, finding its
processes."""

from __future__ import annotations

import subprocess
import sys
import time

HIL = [sys.executable, "-m", "hil.cli"]


def start_run(out, *args):
    """``hil run circle --out OUT ARGS...`` in the background, its output piped."""
    return subprocess.Popen([*HIL, "run", "circle", "--out", str(out), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def wait_for_progress(proc_out, t_min: float, timeout: float = 180.0) -> None:
    """Read the run's progress lines (``T/TOTAL s``) until simulated time ``t_min`` is reached."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        line = proc_out.readline()
        if not line:
            time.sleep(0.05)
            continue
        parts = line.split()
        if parts and "/" in parts[0]:
            try:
                if float(parts[0].split("/")[0]) >= t_min:
                    return
            except ValueError:
                pass
    raise AssertionError("the run did not get going")


def processes_of(out, role: str = "[a-z]+") -> list[int]:
    """The pids of the run's processes (``python -m hil.run.<role> OUT/run.json``)."""
    p = subprocess.run(["pgrep", "-f", f"hil.run.{role} {out}/run.json"], capture_output=True, text=True)
    return [int(x) for x in p.stdout.split()]


def pid_of(role: str, out) -> int:
    """The pid of one of the run's processes, waiting up to 5 s for it to appear."""
    for _ in range(100):
        pids = processes_of(out, role)
        if pids:
            return pids[0]
        time.sleep(0.05)
    raise AssertionError(f"no {role} process")

"""Controller-host timing faults in a realtime run (``timing_jitter``, ``late_step``: machine/faults.py, injected by
the controller process, hil/run/faulting.py): with the bench keeping real time they act as faults of their
own, not as a stall that trips the plant's watchdog. The run completes, the faults' start and end are in the
recording, the watchdog never trips, and the controller's own bookkeeping counts every step each fault
delayed: one per 1 ms I/O period inside the jitter's window, one motion step for the single late step.
No timed assertion: what the delays did to the timing depends on the machine's load; the counts do not.
"""

from __future__ import annotations

import json
import subprocess

from bench_runs import HIL

from recordings.reader import Reader

JITTER_FROM, JITTER_TO = 0.5, 2.5                     # s
IO_PERIOD = 1e-3                                       # s, machine/data: simulation.integration.io_period_s


def test_a_realtime_run_with_timing_faults_completes_and_counts_them(tmp_path):
    out = tmp_path / "rt"
    p = subprocess.run([*HIL, "run", "circle", "--out", str(out), "-q", "--realtime", "--set", "run.duration_s=3",
                        "--fault", f"timing_jitter:io@{JITTER_FROM}-{JITTER_TO},sigma_us=150",
                        "--fault", "late_step:motion@1.5,late_ms=4"], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["timing"]["mode"] == "realtime"
    assert s["safety"]["watchdog_trips"] == 0
    # the controller's bookkeeping: every I/O step in the jitter's window started late, one motion step late
    steps = json.loads((out / "controller.json").read_text())["timing_fault_steps"]
    assert abs(steps["0"] - round((JITTER_TO - JITTER_FROM) / IO_PERIOD)) <= 1
    assert steps["1"] == 1
    # the recording: each fault's start and end, from the controller that injected it
    r = Reader(out / "run.mcap")
    faults = [(m.data["kind"], m.data["fault"], m.data["source"]) for m in r.messages("/events")
              if m.data["kind"] in ("fault_start", "fault_end")]
    assert ("fault_start", "timing_jitter", "controller") in faults
    assert ("fault_end", "timing_jitter", "controller") in faults
    assert ("fault_start", "late_step", "controller") in faults
    assert not [m for m in r.messages("/events") if m.data["kind"] == "watchdog_trip"]
    assert json.loads(r.metadata["recording_status"]["lost_samples"]) == {}

"""Stopping a run, with real processes and real signals: SIGTERM / SIGHUP on ``hil run`` stop the processes in
order and write a summary that says so (exit 5); SIGKILL of ``hil run`` leaves no process behind (each notices
its parent's death and writes its own record of the stop); a recording says truthfully whether the run went to
its end; a run directory belongs to one run at a time."""

from __future__ import annotations

import _thread
import json
import os
import signal
import subprocess
import time

import pytest
from bench_runs import HIL, processes_of, start_run, wait_for_progress

from hil import scenario
from hil.run.supervisor import EXIT_STOPPED, RunDirError, Stopped, Supervisor, claim_run_dir
from recordings.reader import Reader


def _start(out):
    return start_run(out, "--set", "run.duration_s=30")


def _gone_within(out, seconds: float) -> bool:
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        if not processes_of(out):
            return True
        time.sleep(0.1)
    return False


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_a_signal_stops_the_run_in_order_with_a_summary(tmp_path, sig):
    out = tmp_path / "run"
    sup = _start(out)
    wait_for_progress(sup.stdout, 1.0)
    sup.send_signal(sig)
    _, err = sup.communicate(timeout=120)
    assert sup.returncode == EXIT_STOPPED, err
    assert f"stopped by {sig.name}" in err and "Traceback" not in err
    assert _gone_within(out, 5.0)
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "stopped" and s["stopped_by"] == sig.name
    assert s["process_status"] == {"plant": "stopped by SIGTERM", "controller": "stopped by SIGTERM"}
    assert 1.0 <= s["timing"]["sim_s"] < 30.0
    for role in ("plant", "controller"):
        assert "Traceback" not in (out / f"{role}.log").read_text()
    r = Reader(out / "run.mcap")                           # readable, and honest: the run was cut short
    st = r.metadata["recording_status"]
    assert st["complete"] == "false" and json.loads(st["ran_to_end"]) == {"plant": False, "controller": False}
    assert len(r.to_arrays("/plant/truth")["t"]) > 500


def test_killing_hil_run_leaves_no_process_behind(tmp_path):
    out = tmp_path / "run"
    sup = _start(out)
    wait_for_progress(sup.stdout, 1.0)
    assert len(processes_of(out)) == 3
    sup.kill()
    sup.communicate(timeout=30)
    assert _gone_within(out, 5.0), f"left behind: {processes_of(out)}"
    for role in ("plant", "controller"):                  # the processes' own record of the stop
        res = json.loads((out / f"{role}.json").read_text())
        assert res["status"] == "stopped by SIGTERM", res["status"]
    assert (out / "recorder.json").exists()
    assert Reader(out / "run.mcap").metadata["recording_status"]["complete"] == "false"


def test_a_run_directory_belongs_to_one_run(tmp_path):
    out = tmp_path / "run"
    held = claim_run_dir(out)
    try:
        with pytest.raises(RunDirError, match=rf"another run \(pid {os.getpid()}\) is using it"):
            claim_run_dir(out)
        p = subprocess.run([*HIL, "run", "circle", "--out", str(out), "-q"], capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 2 and f"another run (pid {os.getpid()}) is using it" in p.stderr
        assert p.stderr.count("\n") == 1
    finally:
        held.close()
    (out / "summary.json").write_text("{}")               # a finished run's directory
    with pytest.raises(RunDirError, match=r"holds an earlier run \(summary.json\); --force replaces it"):
        claim_run_dir(out)
    claim_run_dir(out, force=True).close()
    assert not (out / "summary.json").exists()


def test_a_run_stopped_in_process_gives_the_callers_signal_handlers_back(tmp_path):
    # an ignored SIGINT left behind would be inherited by every process the caller starts afterwards
    outer = signal.signal(signal.SIGINT, signal.default_int_handler)   # also where the suite runs with it ignored
    before = {sig: signal.getsignal(sig) for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)}

    def interrupt(t, total):                           # Ctrl-C in the caller's main thread, mid-run
        if t > 0.0:
            _thread.interrupt_main()

    sup = Supervisor(scenario.load("circle", ["run.duration_s=5"]), tmp_path / "run", record=False, modbus=False,
                     progress=interrupt)
    try:
        with pytest.raises(Stopped):
            sup.run()
    finally:
        after = {sig: signal.getsignal(sig) for sig in before}
        signal.signal(signal.SIGINT, outer)
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["stopped_by"] == "SIGINT"
    assert after == before


"""``hil run``: real processes (supervisor, plant, controller, recorder) on a real Zenoh session on loopback.

What is checked: a lockstep run is the in-process closed loop carried over the bus (same physics, same
controllers: energies and tracking agree with ``hil.lockstep`` to the bus's command quantisation); a rerun
gives an identical recording; killing the controller trips the plant's watchdog into its safe state, which the
recording shows; killing the plant stops the controller with a clear error; malformed frames on the bus are
counted and ignored; a bad scenario is exit 2 with one line; realtime mode measures its timing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from bench_runs import HIL, pid_of, start_run, wait_for_progress

from recordings.reader import Reader


def hil_run(out, *args, timeout=240):
    return subprocess.run([*HIL, "run", "circle", "--out", str(out), "-q", *args], capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("run") / "a"
    p = hil_run(out, "--set", "run.duration_s=2.5")
    assert p.returncode == 0, p.stderr
    return out


def test_lockstep_run_is_the_closed_loop_over_the_bus(lockstep_run):
    from hil import scenario
    from hil.lockstep import ClosedLoop

    s = json.loads((lockstep_run / "summary.json").read_text())
    assert s["status"] == "ok" and s["timing"]["mode"] == "lockstep"
    assert s["timing"]["sim_s"] == pytest.approx(2.5, abs=1e-6)
    for key in ("energy_kJ", "energy_measured_kJ", "losses_kJ", "tracking", "modes", "pressure_MPa",
                "cavitation_s", "timing", "processes", "faults", "safety", "scenario"):
        assert key in s
    pids = s["processes"]
    assert len({pids["plant_pid"], pids["controller_pid"], pids["recorder_pid"], os.getpid()}) == 4
    assert s["safety"]["watchdog_trips"] == 0
    # the same run in one process: the bus quantises the commands (window angles 96 urad, spool 1/32767),
    # so the two are close, not bit-identical
    scn = scenario.load(str(lockstep_run / "scenario.toml"))
    r = ClosedLoop(scn.run_spec()).run()
    e = s["energy_kJ"]
    assert e["E_PM"] == pytest.approx(r.energy["E_PM"] / 1e3, rel=0.03)
    assert e["E_IN"] == pytest.approx(r.energy["E_IN"] / 1e3, rel=0.03)
    tr = r.tracking()
    assert s["tracking"]["lift_rms_mm"] == pytest.approx(tr["lift_rms_mm"], rel=0.1, abs=0.1)
    assert s["tracking"]["tilt_rms_mm"] == pytest.approx(tr["tilt_rms_mm"], rel=0.1, abs=0.1)
    # energy measured from the sensors as the thesis did (7.3) against the plant's truth
    m = s["energy_measured_kJ"]
    assert m["E_PM"] == pytest.approx(e["E_PM"], rel=0.03)
    assert m["E_IN"] == pytest.approx(e["E_IN"], rel=0.05)


def test_recording_has_every_channel_and_frame(lockstep_run):
    r = Reader(lockstep_run / "run.mcap")
    assert r.complete and r.epoch == "sim"
    counts = {t: r.channels[t].message_count if t in r.channels else 0 for t in ("/plant/truth", "/loop", "/can/raw", "/can/decoded", "/timing",
                                             "/controller/mbc", "/controller/dhpms", "/events", "/summary")}
    n = 2500
    assert counts["/loop"] == n
    assert counts["/plant/truth"] == n + 1              # the power-up sample and one per period
    assert counts["/controller/mbc"] == n // 20         # one per 20 ms motion-control step
    assert counts["/summary"] == 1
    status = r.metadata["recording_status"]
    assert status["complete"] == "true"
    # every frame: per period the board's three measurement frames + SyncAck, the controller's Sync; plus
    # heartbeats every 10 ms both ways, valve commands every 20 ms, the DHPMS windows as decided
    assert counts["/can/raw"] >= n * 5 + 2 * n // 10 + n // 20
    truth = r.to_arrays("/plant/truth")
    e_pm = truth["E_PM"][-1] / 1e3
    s = json.loads((lockstep_run / "summary.json").read_text())
    assert e_pm == pytest.approx(s["energy_kJ"]["E_PM"], rel=1e-9)
    kinds = [e["kind"] for e in r.events()]
    assert kinds[0] == "run_start" and "run_end" in kinds


def _channel_bytes(path, skip=("/timing", "/summary")):
    out = {}
    r = Reader(path)
    for m in r.messages(raw=True):
        if m.topic in skip:
            continue
        out.setdefault(m.topic, []).append((m.log_time_ns, m.publish_time_ns, bytes(m.data)))
    return out


def test_rerun_gives_an_identical_recording(lockstep_run, tmp_path):
    again = tmp_path / "b"
    p = hil_run(again, "--set", "run.duration_s=2.5")
    assert p.returncode == 0, p.stderr
    a, b = _channel_bytes(lockstep_run / "run.mcap"), _channel_bytes(again / "run.mcap")
    assert set(a) == set(b)
    for topic in a:                          # '/timing' holds wall-clock figures; everything else is exact
        assert a[topic] == b[topic], topic


def test_a_run_with_delayed_frames_is_repeatable_too(tmp_path):
    """A bus fault that delays the board's frames (they then arrive in later transport samples): the
    controllers read each period's frames up to its SyncAck and never what has already arrived after it,
    so two runs still give the same recording (reading "what is there" made the runs differ)."""
    fault = ("--fault", "can_delay:MeasPressCount@0.5,delay_ms=5,jitter_ms=2", "--set", "run.duration_s=1.5")
    recs = []
    for name in ("a", "b"):
        p = hil_run(tmp_path / name, *fault)
        assert p.returncode == 0, p.stderr
        recs.append(_channel_bytes(tmp_path / name / "run.mcap"))
    a, b = recs
    assert a["/can/raw"] and set(a) == set(b)
    for topic in a:
        assert a[topic] == b[topic], topic


def test_killing_the_controller_trips_the_watchdog_into_the_safe_state(tmp_path):
    out = tmp_path / "k"
    sup = start_run(out, "--set", "run.duration_s=30")
    wait_for_progress(sup.stdout, 3.0)
    os.kill(pid_of("controller", out), signal.SIGKILL)
    _, err = sup.communicate(timeout=120)
    assert sup.returncode == 1
    assert "controller process failed (killed by SIGKILL)" in err
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["safety"]["watchdog_trips"] == 1
    assert s["process_status"]["plant"] == "controller lost"
    r = Reader(out / "run.mcap")
    trip = [e for e in r.events() if e["kind"] == "watchdog_trip"]
    assert len(trip) == 1
    t_trip = trip[0]["t_ns"] / 1e9
    truth = r.to_arrays("/plant/truth")
    after = truth["t"] > t_trip + 0.05                     # valves take ~10-20 ms to close
    assert after.sum() >= 100                              # the plant ran on in its safe state, recorded
    dvs = truth["valve_opening"][after][:, :48]
    assert dvs.max() == 0.0                                # every DVS valve closed
    x = truth["x_cyl"][after]
    # held by closed valves: the oil spring stops the boom, each piston swinging at most v / omega_n either way
    # from where it was when its valves closed (omega_n >= 2 pi 2.7 Hz, v its speed then: a few mm at the
    # circle's tens of mm/s, wherever on the circle the controller died); the closed seat valves do not leak
    # (tests/test_leakage_creep.py): what still moves is the boom ringing on its oil springs, dying out
    closing = (truth["t"] >= t_trip) & ~after
    v_close = np.abs(truth["v_cyl"][closing]).max(axis=0)
    assert (np.ptp(x, axis=0) <= 2.0 * v_close / (2.0 * np.pi * 2.7) + 0.3e-3).all()
    last = truth["t"][after] > truth["t"][after][-1] - 0.2
    assert np.abs(truth["v_cyl"][after][last].mean(axis=0)).max() < 5e-3


def test_killing_the_plant_stops_the_controller_with_a_clear_error(tmp_path):
    out = tmp_path / "p"
    sup = start_run(out, "--set", "run.duration_s=30")
    wait_for_progress(sup.stdout, 2.0)
    os.kill(pid_of("plant", out), signal.SIGKILL)
    _, err = sup.communicate(timeout=120)
    assert sup.returncode == 1
    assert "plant process failed (killed by SIGKILL)" in err
    log = (out / "controller.log").read_text()
    assert "BoardTimeout: no sensor frame" in log and "from the I/O board within 2 s" in log
    s = json.loads((out / "summary.json").read_text())
    assert s["processes"]["controller_exit"] == 1
    r = Reader(out / "run.mcap")                            # readable; the controller's part is complete
    assert r.channels["/loop"].message_count > 1000
    truth = r.to_arrays("/plant/truth")                     # the dead plant's pressures: from what was recorded
    expected = max(truth["p_line"].max(), truth["p_cyl"].max()) / 1e6
    assert s["pressure_MPa"]["max"] == pytest.approx(expected) and "recording" in s["pressure_MPa"]["from"]


def test_malformed_frames_are_counted_and_ignored(tmp_path):
    import can

    out = tmp_path / "m"
    sup = subprocess.Popen([*HIL, "run", "circle", "--out", str(out), "--set", "run.duration_s=4"],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for_progress(sup.stdout, 0.0)
    cfg = json.loads((out / "run.json").read_text())
    with can.Bus(interface="zenoh", channel=cfg["channel"], connect=cfg["endpoint"], mode="client") as bus:
        for i in range(50):
            bus.send(can.Message(arbitration_id=0x100, data=b"\x01", is_extended_id=False, is_fd=True))   # short
            bus.send(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False))               # unknown
        # a python-can node of its own on the bench bus (as can.logger is) sees the run's frames
        seen = set()
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            m = bus.recv(0.1)
            if m is not None:
                seen.add(m.arbitration_id)
    assert {0x010, 0x011, 0x200, 0x201, 0x202} <= seen      # Sync, SyncAck and the measurement frames
    _, err = sup.communicate(timeout=180)
    assert sup.returncode == 0, err
    s = json.loads((out / "summary.json").read_text())
    errors = s["bus"]["plant"]["errors"]
    assert errors.get("unknown_id", 0) == 50                  # the short command frames: not the controller's
    assert list(s["safety"]["foreign_command_frames"].values()) == [50]
    assert s["safety"]["watchdog_trips"] == 0


def test_bad_scenario_is_exit_2_with_one_line(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('extends = "circle"\n[trajectory]\nkind = "circel"\n')
    p = subprocess.run([*HIL, "run", str(bad), "--out", str(tmp_path / "x")], capture_output=True, text=True,
                       timeout=60)
    assert p.returncode == 2
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "trajectory.kind" in lines[0] and "circle, steps, trapezoid" in lines[0]
    assert "Traceback" not in p.stderr
    assert not (tmp_path / "x").exists()                  # nothing started, nothing written


def test_realtime_run_measures_its_timing(tmp_path):
    out = tmp_path / "rt"
    p = hil_run(out, "--realtime", "--set", "run.duration_s=2")
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    tm = s["timing"]
    assert tm["mode"] == "realtime"
    assert 0.0 <= tm["period_jitter_us_p99"] < 1e6
    assert 0.0 < tm["latency_us_p99"] < 1e6               # commands sent -> applied at a period start
    assert isinstance(tm["overruns"], int)
    r = Reader(out / "run.mcap")
    assert r.epoch == "unix"
    truth = [(m.publish_time_ns, m.data["t"]) for m in r.messages("/plant/truth")]
    assert len(truth) >= 1900
    # paced against one anchor: simulated time keeps up with the clock (a late cycle is caught up, not lost)
    wall = (truth[-1][0] - truth[1][0]) / 1e9
    sim = truth[-1][1] - truth[1][1]
    assert sim == pytest.approx(wall, abs=0.05)
    # the controller's own cycles: one record per period, in order; an overrun is a cycle that ended more than a
    # period after its deadline; its count is the controller's
    ct = r.to_arrays("/controller/timing")
    ctl = json.loads((out / "controller.json").read_text())
    assert ct["cycle"].tolist() == list(range(ctl["periods"]))
    assert (ct["compute_us"] > 0.0).all() and (ct["jitter_us"] >= 0.0).all()
    assert (ct["overrun"] == (ct["jitter_us"] + ct["compute_us"] > 1000.0)).mean() > 0.999   # float rounding
    assert int(ct["overrun"].sum()) == ctl["timing"]["overruns"]
    assert not ct["lockstep"].any()


def test_a_process_started_elsewhere_joins_the_run(tmp_path):
    """The distributed case on one machine: the supervisor starts the controller and the recorder and waits
    for a plant started by hand with a copy of run.json in another directory (another machine's disk):
    the plant finds the run through the hub's endpoint and reports its result over Zenoh."""
    out, elsewhere = tmp_path / "run", tmp_path / "other_machine"
    sup = subprocess.Popen([*HIL, "run", "circle", "--out", str(out), "--external", "plant", "-q",
                            "--set", "run.duration_s=1.5"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for _ in range(200):
        if (out / "run.json").exists():
            break
        time.sleep(0.05)
    cfg = json.loads((out / "run.json").read_text())
    cfg["out_dir"], cfg["scenario_path"] = str(elsewhere), str(elsewhere / "missing.toml")
    elsewhere.mkdir()
    (elsewhere / "run.json").write_text(json.dumps(cfg))
    plant = subprocess.run([sys.executable, "-m", "hil.run.plant", str(elsewhere / "run.json")], cwd=elsewhere,
                           capture_output=True, text=True, timeout=240)
    _, err = sup.communicate(timeout=120)
    assert plant.returncode == 0, plant.stderr
    assert sup.returncode == 0, err
    s = json.loads((out / "summary.json").read_text())
    assert not (out / "plant.json").exists() and (elsewhere / "plant.json").exists()
    assert s["energy_kJ"]["E_PM"] > 0 and s["timing"]["sim_s"] == pytest.approx(1.5)
    assert s["processes"]["plant_pid"] not in (None, s["processes"]["controller_pid"])


def test_a_killed_recorder_leaves_a_readable_recording(tmp_path):
    """The MCAP file is written in chunks flushed every 0.5 s: killing the recorder loses at most the last
    ones and what it had not received yet (in lockstep it may lag the SCHED_FIFO plant and controller); the
    run is a failure (exit 1, naming the recorder), and what is on disk reads."""
    out = tmp_path / "r"
    sup = start_run(out, "--set", "run.duration_s=30")
    wait_for_progress(sup.stdout, 6.0)
    time.sleep(1.0)
    os.kill(pid_of("recorder", out), signal.SIGKILL)
    _, err = sup.communicate(timeout=120)
    assert sup.returncode == 1 and "recorder process failed (killed by SIGKILL)" in err
    r = Reader(out / "run.mcap")
    assert not r.complete                                  # no summary section: cut short
    loop = r.to_arrays("/loop")
    assert len(loop["x"]) >= 1000                          # the first seconds are all there
    t = np.array([m.log_time_ns for m in r.messages("/loop")])
    assert (np.diff(t) == 1_000_000).all()                 # and nothing in them is missing

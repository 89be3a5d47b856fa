"""``hil rerun``: the controllers open loop on a lockstep recording, compared signal by signal.

What is checked: rerunning unchanged code on a lockstep recording gives zero differences (exit 0); a changed
position-control feedforward gain gives exit 3 and a report naming the valve commands and '/loop' v_cst, first
different after the start of motion; a realtime recording is exit 2 with the reason; a bad --set is exit 2;
the replay bus captures what is sent and refuses to wait for frames nobody will feed.
"""

from __future__ import annotations

import json
import subprocess
import sys

import can
import pytest

from drivers.replay_backend import ReplayBus, ReplayExhausted
from hil import cli

HIL = [sys.executable, "-m", "hil.cli", "run", "circle", "-q"]
HOLD_S = 1.0                                   # the circle scenario's hold before the motion starts


def _record(out, *args):
    p = subprocess.run([*HIL, "--out", str(out), *args], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr
    return out / "run.mcap"


@pytest.fixture(scope="module")
def lockstep_mcap(tmp_path_factory):
    return _record(tmp_path_factory.mktemp("rerun") / "a", "--set", "run.duration_s=1.5")


def test_unchanged_rerun_is_identical(lockstep_mcap, tmp_path, capsys):
    out = tmp_path / "report.json"
    assert cli.main(["rerun", str(lockstep_mcap), "--report", str(out)]) == 0
    assert "identical: 1500 periods" in capsys.readouterr().out
    rep = json.loads(out.read_text())
    assert rep["identical"] and rep["exit_code"] == 0 and rep["differences"] == []
    assert rep["periods"] == 1500 and rep["frames"] > 1500 and rep["signals"] > 100 and rep["loop_fields"] == 23


def test_changed_gain_reports_where_outputs_differ(lockstep_mcap, tmp_path, capsys):
    out = tmp_path / "report.json"
    code = cli.main(["rerun", str(lockstep_mcap), "--set", "params.control.position.feedforward_gain=0.8",
                       "--report", str(out)])
    assert code == 3
    text = capsys.readouterr().out
    assert "DIFFERENT:" in text and "/loop.v_cst[0]" in text
    rep = json.loads(out.read_text())
    diffs = {d["signal"]: d for d in rep["differences"]}
    assert {"/loop.v_cst[0]", "/loop.v_cst[1]"} <= set(diffs)
    assert any(s.startswith("ValveCommand.V_") for s in diffs)
    assert all(HOLD_S < d["first_t_s"] < 1.5 and d["count"] > 0 and d["max_abs"] > 0 for d in diffs.values())
    assert not any(s.startswith(("/loop.x", "/loop.pA", "/loop.pB")) for s in diffs)   # open loop: same sensors


def test_realtime_recording_is_refused(tmp_path, capsys):
    mcap = _record(tmp_path / "rt", "--realtime", "--set", "run.duration_s=0.3")
    assert cli.main(["rerun", str(mcap)]) == 2
    assert "needs a lockstep recording" in capsys.readouterr().err


def test_bad_set_and_bad_file_are_exit_2(lockstep_mcap, tmp_path, capsys):
    assert cli.main(["rerun", str(lockstep_mcap), "--set", "params.control.position.no_such_gain=1"]) == 2
    assert "no_such_gain" in capsys.readouterr().err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file")
    assert cli.main(["rerun", str(bad)]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_replay_bus_captures_sends_and_never_waits():
    t = [0.0]
    bus = ReplayBus(clock=lambda: t[0])
    bus.feed([can.Message(arbitration_id=0x11, data=b"\0\0\0\0")])
    assert bus.recv(1.0).arbitration_id == 0x11
    assert bus.recv(0.0) is None
    with pytest.raises(ReplayExhausted):
        bus.recv(1.0)
    t[0] = 0.007
    bus.send(can.Message(arbitration_id=0x10, data=b"\1\0\0\0"))
    sent = bus.take_sent()
    assert [(m.arbitration_id, m.timestamp) for m in sent] == [(0x10, 0.007)] and bus.take_sent() == []
    bus.shutdown()

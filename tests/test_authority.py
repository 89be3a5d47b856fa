"""Command authority: the board obeys the run's controller only. Another Zenoh session on the run's bus
sending well-formed, correct-CRC "all valves open" commands has none applied; they are counted per sender,
raise an event (recorded in lockstep too) and make the summary report a safety violation."""

from __future__ import annotations

import json
import time

import can
import numpy as np
from bench_runs import start_run, wait_for_progress

from machine.can.codec import default_codec
from recordings.reader import Reader


def test_a_rogue_nodes_correct_commands_are_not_applied_and_are_reported(tmp_path):
    out = tmp_path / "run"
    sup = start_run(out, "--set", "run.duration_s=5")
    wait_for_progress(sup.stdout, 0.0)
    cfg = json.loads((out / "run.json").read_text())
    codec = default_codec()
    open_all = codec.encode_valves(np.ones(48, dtype=bool))             # a frame the codec itself accepts
    assert codec.decode(open_all)[0] == "ValveCommand"
    sent = 0
    with can.Bus(interface="zenoh", channel=cfg["channel"], connect=cfg["endpoint"], mode="client") as bus:
        rogue = bus.zid
        end = time.monotonic() + 1.5
        while time.monotonic() < end:
            bus.send(open_all)
            sent += 1
            time.sleep(0.002)
        bus.send(can.Message(arbitration_id=0x7AB, data=bytes(8), is_extended_id=False))   # unknown: not a command
    _, err = sup.communicate(timeout=240)
    assert sup.returncode == 0, err
    s = json.loads((out / "summary.json").read_text())
    safety = s["safety"]
    assert safety["foreign_command_frames"] == {rogue: sent}
    assert len(safety["violations"]) == 1 and rogue in safety["violations"][0] and safety["violation_count"] == 1
    assert s["bus"]["plant"]["errors"].get("unknown_id") == 1
    # the boom never saw them: the healthy circle's (lift max 12.8 mm, 13.0 MPa); 48 open valves short the lines
    assert s["tracking"]["lift_max_mm"] < 15.0 and s["pressure_MPa"]["max"] < 14.0
    events = [e for e in Reader(out / "run.mcap").events() if e["kind"] == "foreign_command"]
    assert events and events[0]["sender"] == rogue and events[0]["frame"] == "ValveCommand"
    assert events[0]["why"] == "not the run's controller"

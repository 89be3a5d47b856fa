"""A foreign controller on the bus (docs/controller-protocol.md): a node that speaks CAN only joins a run started
with ``--external controller`` by its first ControllerHeartbeat (trust on first use), and the board obeys it
alone from then on.

What is checked: the bus admits the first session whose sample holds a valid heartbeat and sets every other
session's command frames aside, before and after the claim; ``examples/foreign_controller.py`` imports
nothing of the bench; run end to end in lockstep it holds the boom (status ok, no watchdog trip, the boom
within a few mm of its start, its frames counted as the controller's and recorded, no safety violation, a
complete recording); in realtime a rogue session's heartbeat and commands during such a run are refused and
reported.
"""

from __future__ import annotations

import ast
import json
import pathlib
import subprocess
import sys
import threading
import time

import can
import numpy as np
from bench_runs import HIL
from conftest import bus_pair

from machine.can.catalogue import FRAMES
from machine.can.codec import FrameError, default_codec
from recordings.reader import Reader

EXAMPLE = pathlib.Path(__file__).resolve().parent.parent / "examples" / "foreign_controller.py"
CONTROLLER_IDS = [f.frame_id for f in FRAMES if f.sender == "Controller"]
HOLD = ("--set", "run.duration_s=2", "--set", "trajectory.hold_s=3")     # the reference holds still


def _is_heartbeat(aid: int, data: bytes) -> bool:
    try:
        return default_codec().decode(can.Message(arbitration_id=aid, data=data, is_fd=True, is_extended_id=False))[0] == \
            "ControllerHeartbeat"
    except FrameError:
        return False


def _read(bus, until, got: list, timeout: float = 5.0) -> None:
    """Frames the bus takes onto ``got`` until ``until()`` holds."""
    end = time.monotonic() + timeout
    while not until():
        assert time.monotonic() < end, "the bus did not get there"
        m = bus.recv(0.05)
        if m is not None:
            got.append(m)


def test_the_first_session_with_a_valid_heartbeat_claims_the_commands():
    codec = default_codec()
    open_all = codec.encode_valves(np.ones(48, dtype=bool))
    with bus_pair("test/claim") as (board, ctl, endpoint), \
            can.Bus(interface="zenoh", channel="test/claim", connect=endpoint) as rogue:
        assert rogue.wait_for_peers(5.0)
        board.admit_first(CONTROLLER_IDS, _is_heartbeat)
        bad = codec.encode_controller_heartbeat(1, 0)
        bad.data = bytes(bad.data[:-1]) + bytes((bad.data[-1] ^ 1,))           # a wrong CRC claims nothing
        taken: list = []
        rogue.send(open_all)
        rogue.send(bad)
        _read(board, lambda: len(board.foreign) == 2, taken)
        assert board.admitted is None
        ctl.send_batch([codec.encode_controller_heartbeat(1, 0), codec.encode_valves(np.zeros(48, dtype=bool))])
        _read(board, lambda: board.admitted is not None, taken)
        assert board.admitted == ctl.zid
        rogue.send_batch([codec.encode_controller_heartbeat(7, 1), open_all])
        _read(board, lambda: len(board.foreign) == 4, taken)
        ctl.send(codec.encode_sync(0))
        _read(board, lambda: any(m.arbitration_id == codec.SYNC_ID for m in taken), taken)
        refused = board.take_foreign()
    assert [m.arbitration_id for m in taken] == [0x020, 0x100, codec.SYNC_ID]
    assert [(who, why.split(" ")[0]) for who, why, _ in refused] == [(rogue.zid, "before")] * 2 + \
        [(rogue.zid, "not")] * 2


def test_the_example_imports_nothing_of_the_bench():
    tree = ast.parse(EXAMPLE.read_text())
    names = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    names |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert names - set(sys.stdlib_module_names) == {"can", "cantools", "numpy"}


def _run_with_example(out, *args, during=None):
    """``hil run circle --external controller ARGS`` with the example as its controller; ``during(run_json)``
    runs beside them. (supervisor, example) completed processes."""
    sup = subprocess.Popen([*HIL, "run", "circle", "--out", str(out), "-q", "--external", "controller", *args],
                           stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    for _ in range(600):
        if (out / "run.json").exists():
            break
        time.sleep(0.05)
    side = threading.Thread(target=during, args=(json.loads((out / "run.json").read_text()),)) if during else None
    if side is not None:
        side.start()
    ctl = subprocess.run([sys.executable, str(EXAMPLE), str(out / "run.json")], capture_output=True, text=True,
                         timeout=300, check=False)
    _, err = sup.communicate(timeout=120)
    if side is not None:
        side.join(30)
    assert ctl.returncode == 0, ctl.stderr
    assert sup.returncode == 0, err
    return json.loads((out / "summary.json").read_text()), json.loads(ctl.stdout.splitlines()[-1])


def test_a_foreign_controller_holds_the_boom_in_lockstep(tmp_path):
    s, own = _run_with_example(tmp_path / "run", *HOLD)
    assert s["status"] == "ok" and s["failure"] is None
    assert s["safety"]["watchdog_trips"] == 0
    assert s["safety"]["violations"] == [] and s["safety"]["foreign_command_frames"] == {}
    c = s["controller"]
    assert c["node"] == "foreign" and "ControllerHeartbeat" in c["admitted"] and "modes" in c["unknown"]
    frames = c["frames"]
    assert frames["Sync"] == 2001 and frames["ValveCommand"] == 100      # Sync 0 .. 2000, a command per 20 ms
    assert frames["ControllerHeartbeat"] >= 201
    tr = s["tracking"]
    assert tr["lift_max_mm"] < 2.0 and tr["tilt_max_mm"] < 2.0          # held still against the 100 kg
    assert own["drift_mm"]["lift"] < 2.0 and own["board"] == {"state": 0, "watchdog_trips": 0}
    assert own["pressure_MPa"]["P_lift_B"] > 1.0                         # the rod side carries the pulling load
    assert s["modes"] == {} and s["energy_measured_kJ"] == {}           # unknown, not failed
    r = Reader(tmp_path / "run" / "run.mcap")
    assert r.metadata["recording_status"]["complete"] in (True, "true")
    ids = [m.data["can_id"] for m in r.messages("/can/raw")]
    assert ids.count(0x010) == 2001 and ids.count(0x100) == 100        # its frames, in the plant's stream
    assert [e["session"] for e in r.events() if e["kind"] == "controller_admitted"] == [c["session"]]


def test_a_rogue_session_is_refused_while_a_foreign_controller_runs_in_realtime(tmp_path):
    codec = default_codec()
    rogue = {}

    def attack(cfg):
        with can.Bus(interface="zenoh", channel=cfg["channel"], connect=cfg["endpoint"], mode="client") as bus:
            rogue["zid"] = bus.zid
            seq = -1
            while seq < 200:                                             # the run is under way: claimed
                m = bus.recv(1.0)
                if m is not None and m.arbitration_id == 0x200:
                    seq = int.from_bytes(bytes(m.data[:4]), "little")
            bus.send(codec.encode_controller_heartbeat(1, 1))           # a claim too late
            for _ in range(50):
                bus.send(codec.encode_valves(np.ones(48, dtype=bool)))
                time.sleep(0.002)
            rogue["sent"] = 51

    s, own = _run_with_example(tmp_path / "run", "--realtime", *HOLD, during=attack)
    assert s["status"] == "ok" and s["timing"]["mode"] == "realtime"
    assert s["controller"]["node"] == "foreign" and s["controller"]["session"] != rogue["zid"]
    assert s["safety"]["foreign_command_frames"] == {rogue["zid"]: rogue["sent"]}
    assert len(s["safety"]["violations"]) == 1 and rogue["zid"] in s["safety"]["violations"][0]
    assert s["tracking"]["lift_max_mm"] < 2.0 and s["tracking"]["tilt_max_mm"] < 2.0
    assert s["pressure_MPa"]["max"] < 12.0                              # the valves never opened
    assert own["periods"] == 2000

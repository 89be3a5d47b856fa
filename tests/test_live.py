"""hil run --live: the run served to a Foxglove WebSocket client, steered from it, the boom's scene.

One lockstep run (3 s of the circle) with a client of the protocol (``hil.live.client`` on ``websockets``):
serverInfo, advertise with the MCAP's schemas, subscribe, binary message data decoded with the advertised
schemas; a parameter set that changes the controller's output from the recorded period on, a bad value
refused with its reason, and a rerun that gives the same outputs only with the recorded change applied.
"""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading

import numpy as np
import pytest

from controllers.base import Controller, ControllerError, Param
from hil import scenario
from hil.live.address import parse_address
from hil.live.client import FoxgloveClient
from hil.rerun import rerun
from hil.run.supervisor import Supervisor
from machine import boom, params
from machine.params import ParameterError
from recordings import scene
from recordings.reader import Reader

LIMIT = 0.01            # position.v_max_m_s set from the client [m/s]: the circle asks for 0.03 m/s by t = 1.3 s
SET_AFTER_S = 1.3


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ------------------------------------------------------------------------------ the scene, pure
def test_scene_tip_frame_is_the_kinematics_tip():
    """Over the circle, the tip frame composed from the transforms of the piston positions is the tip point the
    cylinders were placed for (inverse kinematics -> piston positions -> scene), within 1 mm."""
    P = params.load()
    g = boom.geometry_vector(P)
    s = scene.BoomScene(P, 200.0)
    for x_tip, y_tip in boom.circle_points(P, 24):
        q1, q2 = boom.tip_inverse(g, float(x_tip), float(y_tip))
        x1, _, x2, _ = boom.cylinder_positions(g, q1, q2)
        px, py, pz = scene.frame_position(s.transforms(0, (x1, x2)), "tip")
        assert abs(px - x_tip) < 1e-3 and abs(pz - y_tip) < 1e-3 and py == 0.0
        sc = s.scene(0, (x1, x2), (x1, x2))
        lift = next(e for e in sc["entities"] if e["id"] == "lift_cylinder")
        barrel, rod = lift["cylinders"]
        # pin to pin: the retracted length (barrel) plus the stroke x (rod out of it)
        assert barrel["size"]["z"] == pytest.approx(P["cylinders"]["lift"]["min_length_m"])
        assert rod["size"]["z"] == pytest.approx(x1, abs=1e-9)


def test_scene_rate_is_50_hz_of_message_time():
    s = scene.BoomScene(params.load())
    due = [k for k in range(1000) if s.due(k * 1_000_000)]
    assert due == list(range(0, 1000, 20))


# ------------------------------------------------------------------------------ checks without a run
def test_live_address():
    assert parse_address(None) == ("127.0.0.1", 8765)
    assert parse_address("9000") == ("127.0.0.1", 9000)
    assert parse_address("0.0.0.0:9001") == ("0.0.0.0", 9001)
    with pytest.raises(ParameterError, match="port 0..65535"):
        parse_address("host:70000")


class _Gain(Controller):
    live_params = {"kp": Param("number", 1.0, lo=0.0, lo_open=True, hi=10.0, doc="gain")}

    def period(self, k):
        pass


def test_set_param_is_checked_like_a_scenario_value():
    class Ctx:
        io = None
        params = {"kp": 1.0}

    c = _Gain(Ctx())
    assert c.set_param("kp", 2) == 2.0 and c.param_value("kp") == 2.0
    with pytest.raises(ControllerError, match=r"kp: must be a number > 0 and <= 10, got 11"):
        c.set_param("kp", 11)
    with pytest.raises(ControllerError, match="did you mean 'kp'"):
        c.set_param("kpp", 1.0)
    assert c.param_value("kp") == 2.0


# ------------------------------------------------------------------------------ a live run
@pytest.fixture(scope="module")
def live_run(tmp_path_factory):
    """A 3 s lockstep circle served live; the client subscribes, decodes, sets position.v_max_m_s once the
    run is past SET_AFTER_S, and tries a bad value first."""
    out = tmp_path_factory.mktemp("live") / "run"
    port = _free_port()
    sup = Supervisor(scenario.load("circle", ["run.duration_s=3"]), out, modbus=False, live=f"127.0.0.1:{port}")
    done: dict = {}

    def run():
        try:
            done["summary"] = sup.run()
        except Exception as exc:                       # the test reports it
            done["error"] = exc

    th = threading.Thread(target=run, daemon=True)
    th.start()
    c = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=300)
    got = {"info": c.info, "loop": [], "scene": [], "transforms": []}
    try:
        c.wait_channels(["/loop", "/boom/scene", "/boom/transforms"], 300)
        got["advertised"] = dict(c.channels)
        c.subscribe(["/loop", "/boom/scene", "/boom/transforms"])
        dec = {t: c.decoder(t) for t in ("/loop", "/boom/scene", "/boom/transforms")}
        while True:
            m = c.recv(300)
            assert m is not None, "no message from the live server"
            if m[0] != "data":
                continue
            _, topic, t_ns, payload = m
            got[{"/loop": "loop", "/boom/scene": "scene", "/boom/transforms": "transforms"}[topic]].append(
                (t_ns, dec[topic](payload)))
            if topic == "/loop" and t_ns >= SET_AFTER_S * 1e9 and got["scene"]:
                break
        got["before"] = c.get_parameters()
        got["bad"] = c.set_parameters({"position.v_max_m_s": 5.0})
        got["good"] = c.set_parameters({"position.v_max_m_s": LIMIT})
        got["statuses"] = [d for d in c.texts if d.get("op") == "status"]
    finally:
        c.close()
    th.join(600)
    assert "error" not in done, done.get("error")
    return out, done["summary"], got


def test_live_run_is_served_with_the_recordings_schemas(live_run):
    out, summary, got = live_run
    assert got["info"]["op"] == "serverInfo" and "parameters" in got["info"]["capabilities"]
    with Reader(out / "run.mcap") as r:
        for topic in ("/loop", "/boom/scene", "/boom/transforms", "/plant/truth", "/events"):
            ch, adv = r.channels[topic], got["advertised"][topic]
            assert (adv["schemaName"], adv["schemaEncoding"], adv["schema"], adv["encoding"]) == \
                   (ch.schema_name, ch.schema_encoding, ch.schema_text, ch.message_encoding)
        loop = r.to_arrays("/loop")
    # decoded with the advertised omgidl schema: the recorded '/loop' row of the same period, at 50 Hz
    t_rec = loop["_publish_time_ns"]
    times = [t for t, _ in got["loop"]]
    assert len(times) >= 10 and all(b - a == 20_000_000 for a, b in zip(times, times[1:]))
    for t, row in got["loop"][-5:]:
        i = int(np.searchsorted(t_rec, t))
        assert t_rec[i] == t and np.array_equal(row["x"], loop["x"][i])
    # the scene decoded as foxglove.SceneUpdate JSON: the boom's entities in the frames the layout names
    _, sc = got["scene"][-1]
    assert {e["id"] for e in sc["entities"]} >= {"lift_arm", "tilt_arm", "lift_cylinder", "tilt_cylinder", "load",
                                                   "trace", "reference"}
    assert {e["frame_id"] for e in sc["entities"]} <= set(scene.FRAMES)
    live = summary["live"]
    assert live["lost"] == {} and live["served"]["/loop"] < live["received"]["/loop"]
    n = live["received"]["/loop"]
    assert live["decimated"]["/loop"] + live["unsubscribed"]["/loop"] == n - live["served"]["/loop"]
    assert live["decimated"]["/loop"] == live["received"]["/loop"] - math.ceil(live["received"]["/loop"] / 20)


def test_recorded_scene_tip_is_the_plant_truth_tip(live_run):
    out, _, _ = live_run
    with Reader(out / "run.mcap") as r:
        truth = r.to_arrays("/plant/truth")
        tfs = [(m.publish_time_ns, m.data) for m in r.messages(["/boom/transforms"])]
    assert len(tfs) == 150                              # 3 s at 50 Hz
    t_truth = np.round(truth["t"] * 1e9).astype(np.int64)
    worst = 0.0
    for t, tf in tfs:
        i = int(np.searchsorted(t_truth, t))
        x, _, z = scene.frame_position(tf, "tip")
        worst = max(worst, abs(x - truth["tip"][i, 0]), abs(z - truth["tip"][i, 1]))
    assert worst < 1e-3


def test_parameter_set_acts_from_the_recorded_period(live_run):
    out, summary, got = live_run
    assert got["before"]["position.v_max_m_s"] == pytest.approx(0.25)
    assert got["bad"]["position.v_max_m_s"] == pytest.approx(0.25)           # refused: unchanged
    assert any("position.v_max_m_s" in s["message"] and "must be a number > 0 and <= 1" in s["message"]
               for s in got["statuses"])
    assert got["good"]["position.v_max_m_s"] == pytest.approx(LIMIT)
    with Reader(out / "run.mcap") as r:
        ev = [e for e in r.events() if e["kind"] == "param_set"]
        loop = r.to_arrays("/loop")
    assert len(ev) == 1 and ev[0]["name"] == "position.v_max_m_s"
    assert ev[0]["old"] == pytest.approx(0.25) and ev[0]["new"] == pytest.approx(LIMIT)
    k = ev[0]["period"]
    assert ev[0]["t_ns"] == k * 1_000_000 and k >= SET_AFTER_S * 1000
    v = np.abs(loop["v_cst"])
    step = math.ceil(k / 20) * 20                       # the first motion-control step (20 ms) from period k
    d = round(params.load()["control"]["rates"]["motion_latency_s"] / 1e-3)   # its result applied d periods on
    assert v[:k].max() > 2 * LIMIT                       # the circle asked for more before
    assert v[step + d:].max() <= LIMIT + 1e-12 and v[step + d:].max() == pytest.approx(LIMIT)
    assert summary["live"]["parameter_sets"] == 1 and summary["live"]["parameter_refusals"] == 1


def test_rerun_applies_the_recorded_change(live_run):
    out, _, _ = live_run
    rep = rerun(out / "run.mcap")
    assert rep.identical, rep.text()


def test_replay_is_served_live(live_run):
    """hil replay --live: the recorded scene passes as recorded, '/loop' at 50 Hz, with the recording's schemas."""
    out, _, _ = live_run
    port = _free_port()
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "replay", str(out / "run.mcap"), "--rate", "2", "-q",
                             "--topics", "/loop|/boom/.*|/events", "--live", f"127.0.0.1:{port}", "--wait", "0"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got: dict = {"/loop": [], "/boom/scene": []}
    try:
        c = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=120)
        c.wait_channels(list(got), 60)
        c.subscribe(list(got))
        dec = {t: c.decoder(t) for t in got}
        while min(len(v) for v in got.values()) < 5:
            m = c.recv(60)
            assert m is not None, "no message from the replay's live server"
            if m[0] == "data":
                got[m[1]].append((m[2], dec[m[1]](m[3])))
        c.close()
    finally:
        proc.terminate()
        proc.wait(30)
    with Reader(out / "run.mcap") as r:
        recorded = {m.publish_time_ns: m.data for m in r.messages(["/boom/scene"])}
        assert c.channels["/loop"]["schema"] == r.channels["/loop"].schema_text
    for t, sc in got["/boom/scene"]:
        assert sc == recorded[t]
    assert all(t % 20_000_000 == 0 for t, _ in got["/loop"])


def test_fault_started_from_the_client_in_a_realtime_run(tmp_path):
    """A realtime run: the client's fault service starts a load change now (recorded as the plant's fault_start,
    its mass in the plant from then on, and in the run's faults table); a bus fault and a bad parameter are
    refused with the reason."""
    port = _free_port()
    out = tmp_path / "run"
    sup = Supervisor(scenario.load("circle", ["run.duration_s=4"]), out, realtime=True, modbus=False,
                     live=f"127.0.0.1:{port}")
    done: dict = {}
    th = threading.Thread(target=lambda: done.update(summary=sup.run()), daemon=True)
    th.start()
    c = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=300)
    try:
        c.wait_channels(["/loop"], 300)
        c.subscribe(["/loop"])
        while (m := c.recv(300)) is not None and m[0] != "data":
            pass
        with pytest.raises(RuntimeError, match="starts from the scenario only"):
            c.call_service("fault", {"fault": "can_drop:0x200,probability=0.5"})
        with pytest.raises(RuntimeError, match="mass_kg"):
            c.call_service("fault", {"fault": "load_change,mass_kg=900"})
        ans = c.call_service("fault", {"fault": "load_change,mass_kg=290", "duration_s": 1.0})
    finally:
        c.close()
    th.join(600)
    assert ans["ok"] and ans["kind"] == "load_change" and ans["until_s"] == pytest.approx(ans["at_s"] + 1.0)
    with Reader(out / "run.mcap") as r:
        ev = {e["kind"]: e for e in r.events() if e.get("fault") == "load_change"}
    assert ev["fault_start"]["index"] == ans["index"] and ev["fault_start"]["details"]["now"] == 290.0
    assert ev["fault_start"]["t_s"] == pytest.approx(ans["at_s"], abs=2e-3)
    assert ev["fault_end"]["t_s"] == pytest.approx(ans["until_s"], abs=2e-3)
    assert done["summary"]["live"]["faults_started"][0]["index"] == ans["index"]
    assert done["summary"]["live"]["fault_refusals"] == 2
    row, = [f for f in done["summary"]["faults"] if f["index"] == ans["index"]]       # in the run's faults table
    assert row["kind"] == "load_change" and row["started_by"] == "live"
    assert row["started_s"] == pytest.approx(ans["at_s"], abs=2e-3) and row["ended_s"] == pytest.approx(ans["until_s"], abs=2e-3)


def test_live_port_taken_is_refused_before_the_run(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        with pytest.raises(ParameterError, match=f"--live 127.0.0.1:{port}: cannot listen there"):
            Supervisor(scenario.load("circle", ["run.duration_s=1"]), tmp_path / "run", modbus=False,
                       live=f"127.0.0.1:{port}")


def test_a_client_that_lags_loses_the_oldest_and_the_server_says_so():
    """The server never waits for a client: one that does not read while 2000 messages of 20 kB go out gets the
    newest that fit its outbox, and the SDK's notice of the full outbox is counted."""
    from hil.live.server import LiveServer

    live = LiveServer("127.0.0.1", _free_port(), backlog=8)
    try:
        live.advertise("/x", "hil.X", "jsonschema", json.dumps({"type": "object"}), "json", decimate=False)
        c = FoxgloveClient(f"ws://127.0.0.1:{live.port}")
        c.wait_channels(["/x"])
        c.subscribe(["/x"])
        while not live.wanted("/x"):
            c.recv(0.05)
        payload = json.dumps({"a": "x" * 20000}).encode()
        for i in range(2000):
            live.take("/x", i, payload)
        got = []
        while (m := c.recv(1.0)) is not None:
            if m[0] == "data":
                got.append(m[2])
        c.close()
    finally:
        live.close()
    assert live.stats()["served"]["/x"] == 2000
    assert 0 < len(got) < 2000 and got[-1] == 1999 and got == sorted(got)
    assert live.stats()["client_outbox_full_notices"] >= 1

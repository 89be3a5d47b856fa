"""The recordings in Foxglove's conventions and the run's report.

What is checked: every event is also a foxglove.Log line on '/log' (Foxglove's schema, the level of its kind,
the event's text) while '/events' stays as the bench's tools read it; '/sensors' holds the drivers' measured
frame of every period (the very values '/loop' and the measured energies of 7.3 are made of: E_IN summed
again from its pressures and counted volumes is the summary's); the Foxglove layout's topics and message
paths exist in a bench recording; ``hil report`` writes one self-contained page whose figures are the
summary's and whose verdict is the checks'.
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from bench_runs import HIL

from recordings import channels as C
from recordings import eventlog
from recordings import schemas as S
from recordings.reader import Reader
from recordings.writer import Recorder

ROOT = Path(__file__).resolve().parents[1]
LAYOUT = ROOT / "docs" / "foxglove" / "bench-layout.json"
SCENE_TOPICS = {"/boom/scene": "foxglove.SceneUpdate", "/boom/transforms": "foxglove.FrameTransforms"}   # recordings/scene.py
SCENE_FRAMES = {"base", "lift_arm", "tilt_arm", "tip"}


# ---- /log -------------------------------------------------------------------------------------------------
def test_every_event_is_a_foxglove_log_line_and_events_stay_structured(tmp_path):
    path = tmp_path / "e.mcap"
    with Recorder(path, epoch="sim") as rec:
        rec.event("run_start", 0, log_time_ns=0, source="plant", message="plant lockstep")
        rec.event("mode_switch", 1_240_000_000, log_time_ns=1_240_000_000, source="controller", actuator="lift",
                  **{"from": "STOP", "to": "PPe"}, target="PPe")
        rec.event("fault_start", 3_000_000_000, log_time_ns=3_000_000_000, source="plant", fault="valve_stuck_closed",
                  target="lift.PA.3", index=0, details={"was": -1.0, "now": 0.0})
        rec.event("watchdog_trip", 3_500_000_001, log_time_ns=3_500_000_001, source="plant", message="no heartbeat")
    with Reader(path) as r:
        info = r.channels[C.LOG]
        assert (info.schema_name, info.schema_encoding, info.message_encoding) == ("foxglove.Log", "jsonschema", "json")
        schema = json.loads(info.schema_text)
        assert set(schema["properties"]) == {"timestamp", "level", "message", "name", "file", "line"}
        assert [o["const"] for o in schema["properties"]["level"]["oneOf"]] == [0, 1, 2, 3, 4, 5]
        logs = [m.data for m in r.messages([C.LOG])]
        events = r.events()
    assert [e["kind"] for e in events] == ["run_start", "mode_switch", "fault_start", "watchdog_trip"]
    assert events[2]["details"] == {"was": -1.0, "now": 0.0}            # the structured fields as they were
    assert [m["level"] for m in logs] == [S.LOG_INFO, S.LOG_INFO, S.LOG_WARNING, S.LOG_ERROR]
    assert [m["name"] for m in logs] == ["plant", "controller", "plant", "plant"]
    assert [m["timestamp"] for m in logs] == [e["timestamp"] for e in events]
    assert logs[3]["timestamp"] == {"sec": 3, "nsec": 500_000_001}
    assert logs[1]["message"] == "mode_switch: lift STOP -> PPe; target=PPe"
    assert logs[2]["message"].startswith("fault_start: valve_stuck_closed lift.PA.3")
    assert logs[3]["message"] == "watchdog_trip: no heartbeat"
    assert all(m["file"] == "" and m["line"] == 0 for m in logs)


def test_a_log_level_outside_foxglove_s_is_refused():
    with pytest.raises(ValueError, match="0..5"):
        S.foxglove_log(0, 6, "x", "bench")
    assert eventlog.LEVELS["watchdog_trip"] == S.LOG_ERROR


# ---- /sensors in process ---------------------------------------------------------------------------------
def test_the_in_process_recording_has_the_measured_frames_the_energies_are_made_of(tmp_path):
    from hil.lockstep import ClosedLoop, RunSpec, write_recording

    loop = ClosedLoop(RunSpec(controller="mbc_orig", load_kg=100.0, duration_s=0.4), sensors=True)
    r = loop.run()
    write_recording(r, tmp_path / "run.mcap")
    with Reader(tmp_path / "run.mcap") as rd:
        units = json.loads(rd.channels[C.SENSORS].metadata["units"])
        s, lp = rd.to_arrays(C.SENSORS), rd.to_arrays(C.LOOP)
        kinds = [e["kind"] for e in rd.events()]
        n_log = rd.channels[C.LOG].message_count
    assert units["p_cyl"] == "Pa" and units["shaft_angle"] == "rad" and units["torque"] == "N m"
    assert len(s["t"]) == len(lp["x"]) == 400
    assert np.array_equal(s["seq"], np.arange(400))                         # every board frame, in order
    assert np.allclose(s["t"], np.arange(400) * 1e-3, atol=1e-9)
    assert np.array_equal(s["x_cyl"], lp["x"]) and np.array_equal(s["v_cyl"], lp["v"])
    assert np.array_equal(s["p_cyl"][:, 0::2], lp["pA"]) and np.array_equal(s["p_cyl"][:, 1::2], lp["pB"])
    assert np.array_equal(s["p_line"], lp["p_line"]) and np.array_equal(s["q_flow"], lp["q_line"])
    # the measured energies of 7.3 again from the recorded frames: E_IN = sum p dV, E_PM = sum torque speed dt
    e_in = float((s["p_line"][1:] * np.diff(s["volume"], axis=0)).sum())
    e_pm = float((s["torque"] * s["shaft_speed"]).sum() * 1e-3)
    assert e_in == pytest.approx(r.energy_measured["E_IN"], rel=1e-12)
    assert e_pm == pytest.approx(r.energy_measured["E_PM"], rel=1e-12)
    assert e_pm > 100.0                                                   # the prime mover turns: ~0.3 kW
    assert kinds[0] == "run_start" and kinds[-1] == "run_end" and n_log == len(kinds)


# ---- a bench run: /sensors, the layout, the report ---------------------------------------------------------
SCENARIO = """extends = "circle"

[run]
duration_s = 1.5

[[checks]]
name = "no watchdog trip"
metric = "safety.watchdog_trips"
max = 0

[[checks]]
name = "supply line A below the relief"
signal = "/sensors.p_line[0]"
reduce = "max"
max = 25e6

[[checks]]
name = "lift within a micrometre"
metric = "tracking.lift_max_mm"
max = 0.001
"""


@pytest.fixture(scope="module")
def bench_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("fox")
    (d / "scenario.toml").write_text(SCENARIO)
    out = d / "run"
    p = subprocess.run([*HIL, "run", str(d / "scenario.toml"), "--out", str(out), "-q"], capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 4, p.stdout + p.stderr                            # the third check fails
    return out


def test_the_bench_recording_has_sensors_and_log(bench_run):
    with Reader(bench_run / "run.mcap") as r:
        s, lp = r.to_arrays(C.SENSORS), r.to_arrays(C.LOOP)
        n_events, n_log = r.channels[C.EVENTS].message_count, r.channels[C.LOG].message_count
    assert len(s["t"]) == len(lp["x"]) == 1500
    assert np.array_equal(s["x_cyl"], lp["x"]) and np.array_equal(s["p_cyl"][:, 1::2], lp["pB"])
    assert np.array_equal(np.diff(s["seq"]), np.ones(1499))
    assert n_log == n_events >= 2


def _leaves(node, panels):
    if isinstance(node, str):
        yield node
        for tab in panels.get(node, {}).get("tabs", []):
            yield from _leaves(tab["layout"], panels)
    else:
        yield from _leaves(node["first"], panels)
        yield from _leaves(node["second"], panels)


_PATH = re.compile(r"(?P<field>[A-Za-z_][A-Za-z0-9_]*)(?:\[(?P<index>\d+)\])?(?P<mods>(?:\.@[a-z]+)*)\Z")


def _check_path(value: str, reader) -> None:
    """A Foxglove message path 'TOPIC.field[i]' (optionally '.@modifier'): the topic is in the recording, the
    field in its schema, the index within the array."""
    topic = max((t for t in reader.channels if value.startswith(t + ".")), key=len, default=None)
    assert topic is not None, f"{value}: no such topic in the recording"
    m = _PATH.match(value[len(topic) + 1:])
    assert m, f"{value}: not a field path"
    info = reader.channels[topic]
    assert info.kind == "packed", value
    fields = {f.name: f for f in info.layout.fields}
    f = fields.get(m["field"])
    assert f is not None, f"{value}: {topic} has no field {m['field']!r} ({sorted(fields)})"
    if m["index"] is not None:
        assert f.is_array and int(m["index"]) < f.count, f"{value}: index out of {f.name}[{f.count}]"
    else:
        assert not f.is_array, f"{value}: an array needs an index"
    assert m["mods"] in ("", ".@derivative"), value


def test_the_foxglove_layout_opens_on_a_bench_recording(bench_run):
    layout = json.loads(LAYOUT.read_text())
    panels = layout["configById"]
    leaves = list(_leaves(layout["layout"], panels))
    assert len(leaves) == len(set(leaves)) and set(leaves) == set(panels)
    kinds = {p.split("!")[0] for p in panels}
    assert {"3D", "Plot", "StateTransitions", "RosOut", "Tab"} <= kinds
    three_d = panels["3D!boom"]
    assert set(three_d["topics"]) == set(SCENE_TOPICS) and three_d["followTf"] in SCENE_FRAMES
    assert {k.split(":", 1)[1] for k in three_d["transforms"]} == SCENE_FRAMES
    paths = [p["value"] for cfg in panels.values() for p in cfg.get("paths", [])]
    with Reader(bench_run / "run.mcap") as r:
        for value in paths:
            _check_path(value, r)
        log_topic = panels["RosOut!log"]["topicToRender"]
        assert r.channels[log_topic].schema_name == "foxglove.Log"
        for topic, schema in SCENE_TOPICS.items():
            assert r.channels[topic].schema_name == schema
    plotted = set(paths)
    for i in (0, 1):                                                       # what the layout is for
        assert {f"/loop.x_ref[{i}]", f"/loop.x[{i}]", f"/loop.p_line[{i}]", f"/loop.p_ref[{i}]",
                f"/loop.mode_t[{i}]", f"/loop.mode_a[{i}]"} <= plotted
    assert {f"/controller/mbc.dfcu_state[{k}]" for k in range(8)} <= plotted
    assert {"/plant/truth.E_PM", "/plant/truth.E_PM.@derivative"} <= plotted


def test_hil_report_is_one_self_contained_page_of_the_summary_and_verdict(bench_run):
    p = subprocess.run([*HIL, "report", str(bench_run)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    page = (bench_run / "report.html").read_text()
    assert not re.search(r"""(?:src|href)\s*=\s*["']?\s*(?:https?:)?//""", page, re.I)
    assert not re.search(r"<(?:script|link|iframe)\b", page, re.I)
    summary = json.loads((bench_run / "summary.json").read_text())
    cells = re.findall(r'data-key="([^"]+)" data-value="([^"]+)"', page)
    assert len(cells) > 30
    for key, value in cells:
        if key.startswith("events."):
            continue
        v = summary
        for step in key.split("."):
            v = v[step]
        assert float(value) == v, key
    shown = {k for k, _ in cells}
    for key in ("energy_kJ.E_PM", "energy_kJ.E_IN", "energy_kJ.E_OUT", "energy_measured_kJ.E_IN",
                "tracking.lift_rms_mm", "tracking.tilt_max_mm", "safety.watchdog_trips"):
        assert key in shown
    assert summary["verdict"] == "fail"
    assert re.search(r'id="verdict" data-verdict="fail"', page) and "exit status 4" in page
    for c in summary["checks"]:
        assert re.search(rf"<td>{'pass' if c['passed'] else 'FAIL'}</td><td>{re.escape(c['name'])}</td>", page)
    assert [c["passed"] for c in summary["checks"]] == [True, True, False]
    assert "&lt;testcase" in page                                          # the JUnit test case
    n_img = len(re.findall(r"<img [^>]*src='data:image/png;base64,", page))
    assert n_img >= 6 and n_img == page.count("<img ")


@pytest.mark.skipif(shutil.which("chromium") is None, reason="no chromium on this machine (Debian package chromium)")
def test_the_report_renders_in_headless_chromium(bench_run, tmp_path):
    page = bench_run / "report.html"
    if not page.exists():
        subprocess.run([*HIL, "report", str(bench_run)], check=True, capture_output=True, timeout=300)
    shot = tmp_path / "report.png"
    subprocess.run(["chromium", "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", f"--screenshot={shot}", "--window-size=1280,2400",
                    page.as_uri()], capture_output=True, timeout=120, check=True)
    from matplotlib import image

    img = image.imread(str(shot))
    assert img.shape[:2] == (2400, 1280)
    assert img[..., :3].std() > 0.05                                     # not a blank page

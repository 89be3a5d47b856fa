"""Controllers as plug-ins (controllers.base, controllers.registry, docs/controllers.md).

What is checked: the registry finds a controller by its entry point and by package.module:Name, lists what
is installed, and refuses an unknown name with the known ones (exit 2); a bad controller parameter is exit 2
naming the field; a plug-in runs through ``hil run`` in both time modes (its identity in the run header,
summary.json and the recording's metadata, its own channel recorded and seen by ``hil inspect`` and
``hil plot``) and through
a campaign with an axis over controllers (identity in results.csv; a changed controller is a new run, the
others are kept); ``hil rerun`` of a changed controller on a recording of the old one names both; a
controller that raises ends the run with exit 1, its traceback in controller.log, the plant in its safe
state and the recording readable; the two worked examples next to docs/controllers.md do what they say.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from bench_runs import HIL

from controllers import registry
from hil import cli
from hil import scenario as S
from hil.campaign.results import read_csv
from hil.lockstep import ClosedLoop, summary
from machine import params
from recordings.reader import Reader

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "docs" / "examples"
FLOW_MATCH = ROOT / "examples" / "flow_match"

MINE = '''
import numpy as np
from controllers.base import Controller, Param


class Mine(Controller):
    """Holds every valve closed; raises at period ``fail_at`` when that is >= 0."""
    params_schema = {{"fail_at": Param("integer", -1, lo=-1)}}

    def __init__(self, ctx):
        super().__init__(ctx)
        self.fail_at = ctx.params["fail_at"]
        self.out = ctx.channel("out", {{"k": "u4", "x": "f8[2]"}}, units={{"x": "m"}})

    def period(self, k):
        self.io.valves.close_all()
        self.out.write([k, *self.io.encoders.positions()])
        if k == self.fail_at:
            raise RuntimeError("the plug-in's own bug at period %d" % k)
        {extra}
'''


@pytest.fixture
def plugin_path(tmp_path, monkeypatch):
    """A folder on sys.path and PYTHONPATH (the run's processes import from it) with ``mine.py``, the two
    worked examples' folder and the example package's root on the path too."""
    d = tmp_path / "plugins"
    d.mkdir()
    (d / "mine.py").write_text(MINE.format(extra="pass"))
    paths = [str(d), str(EXAMPLES), str(FLOW_MATCH)]
    for p in paths:
        monkeypatch.syspath_prepend(p)
    monkeypatch.delitem(sys.modules, "mine", raising=False)          # another test's mine.py
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([*paths, str(ROOT), os.environ.get("PYTHONPATH", "")]))
    return d


def hil(*args, timeout=300):
    return subprocess.run([*HIL, *args], capture_output=True, text=True, timeout=timeout)


# ---------------------------------------------------------------------------------------------- the registry
def test_the_thesis_controllers_are_registered_by_entry_point_and_listed(capsys):
    known = registry.installed()
    assert {"mbc_orig", "mbc_two_act", "mbc_pres_tank", "emulated_prop", "proportional"} <= set(known)
    assert known["mbc_orig"].target == "controllers.thesis:MbcOrig"
    assert known["proportional"].valves({}) == "proportional" and known["mbc_orig"].valves({}) == "dvs"
    assert known["emulated_prop"].dvs_compensator() and not known["mbc_orig"].dvs_compensator()
    assert cli.main(["controllers"]) == 0
    lines = capsys.readouterr().out.splitlines()
    line = next(ln for ln in lines if ln.startswith("proportional "))
    assert line.split() == ["proportional", "controllers.thesis:Proportional", "dh-hil-bench",
                            known["proportional"].version, "proportional"]


def test_an_installed_distributions_entry_point_is_found(tmp_path, monkeypatch, capsys):
    (tmp_path / "acme_ctl.py").write_text("from controllers.base import Controller\n\n"
                                          "class Acme(Controller):\n    valves = 'proportional'\n\n"
                                          "    def period(self, k):\n        pass\n")
    dist = tmp_path / "acme_ctl-2.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: acme-ctl\nVersion: 2.1\n")
    (dist / "entry_points.txt").write_text("[dh_hil.controllers]\nacme = acme_ctl:Acme\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    registry.installed.cache_clear()
    try:
        e = registry.resolve("acme")
        assert (e.target, e.distribution, e.version, e.valves({})) == ("acme_ctl:Acme", "acme-ctl", "2.1",
                                                                       "proportional")
        ident = registry.identity(e)
        assert ident["version"] == "2.1" and len(ident["source_hash"]) == 12
        assert cli.main(["controllers"]) == 0
        assert any(ln.split() == ["acme", "acme_ctl:Acme", "acme-ctl", "2.1", "proportional"]
                   for ln in capsys.readouterr().out.splitlines())
        # the scenario takes the controller's valves
        assert S.load("circle", ["system.controller=acme"]).data["system"]["valves"] == "proportional"
    finally:
        registry.installed.cache_clear()


def test_a_module_name_resolves_and_its_identity_follows_its_source(plugin_path):
    e = registry.resolve("mine:Mine")
    assert e.target == "mine:Mine" and e.slug == "mine"
    before = registry.identity(e)
    assert before["name"] == "mine:Mine" and before["version"] == ""
    (plugin_path / "mine.py").write_text(MINE.format(extra="self.v_cst = np.zeros(2)"))
    assert registry.identity(e)["source_hash"] != before["source_hash"]


@pytest.mark.parametrize("sets, where", [
    (["system.controller=mbc_orgi"], "--set system.controller: unknown controller 'mbc_orgi'; installed: "),
    (["system.controller=nowhere.at_all:Ctl"], "--set system.controller: 'nowhere.at_all:Ctl': cannot import"),
    (["system.controller=flow_match:FlowMatch", "controller.kp=-1"],
     "--set controller.kp: must be a number > 0, got -1"),
    (["system.controller=flow_match:FlowMatch", "controller.kpp=1"],
     "--set controller.kpp: unknown parameter of flow_match:FlowMatch; its parameters: kp, ki"),
])
def test_a_bad_controller_or_parameter_is_exit_2_naming_the_field(plugin_path, tmp_path, capsys, sets, where):
    args = [a for s in sets for a in ("--set", s)]
    assert cli.main(["run", "circle", "--out", str(tmp_path / "r"), *args]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and where in err
    if "mbc_orgi" in sets[0]:
        assert "(did you mean 'mbc_orig'?)" in err
    assert not (tmp_path / "r" / "run.json").exists()               # refused before anything started


def test_controller_parameters_belong_to_the_controller_named_with_them(plugin_path):
    scn = S.load("circle", ["system.controller=flow_match:FlowMatch", "controller.kp=6"])
    assert scn.data["controller"]["kp"] == 6.0 and scn.data["controller"]["ki"] == 2.0       # defaults filled
    assert scn.run_spec().controller_params == scn.data["controller"]
    path = plugin_path / "fm.toml"
    path.write_text(scn.dumps())
    assert S.load(path).data == scn.data
    # another controller named later: flow_match's parameters are left out, not refused
    assert S.load(path, ["system.controller=mbc_orig"]).data["controller"] == {}


# ---------------------------------------------------------------------------------------------- hil run
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
def test_a_plugin_runs_through_hil_run(plugin_path, tmp_path, mode):
    out = tmp_path / mode
    p = hil("run", "circle", "--out", str(out), "--set", "system.controller=flow_match:FlowMatch",
            "--set", "run.duration_s=1.5", "--set", "controller.kp=5", *(["--realtime"] if mode == "realtime" else []))
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    ident = s["controller"]
    assert ident["name"] == "flow_match:FlowMatch" and ident["target"] == "flow_match:FlowMatch"
    assert ident["source_hash"] == registry.identity(registry.resolve("flow_match:FlowMatch"))["source_hash"]
    assert p.stdout.splitlines()[0].startswith(f"hil run circle: {registry.describe(ident)}, independent supply")
    assert f"(src {ident['source_hash']})" in p.stdout.splitlines()[0]
    assert s["status"] == "ok" and s["timing"]["mode"] == mode and s["scenario"]["controller"]["kp"] == 5.0
    assert s["tracking"]["lift_max_mm"] < 20 and s["safety"]["watchdog_trips"] == 0
    r = Reader(out / "run.mcap")
    assert r.metadata["controller"]["source_hash"] == ident["source_hash"]
    pi = r.to_arrays("/controller/flowmatch/pi")
    assert len(pi["e"]) == r.channels["/controller/flowmatch/pi"].message_count >= 70       # 1.5 s / 20 ms
    loop = r.to_arrays("/loop")
    if mode == "lockstep":                    # every motion step's error is the '/loop' reference - position
        assert len(pi["e"]) == 75
        k = np.round(pi["_publish_time_ns"] / 1e6).astype(int)
        assert np.allclose(pi["e"], loop["x_ref"][k] - loop["x"][k], atol=1e-9)
    assert "/controller/flowmatch/pi" in hil("inspect", str(out / "run.mcap")).stdout
    if mode == "lockstep":
        plot = hil("plot", str(out / "run.mcap"), "--out", str(tmp_path / "plots"), "--only", "8_controller")
        assert plot.returncode == 0 and (tmp_path / "plots" / "8_controller.png").stat().st_size > 10_000


def test_rerun_of_a_changed_controller_on_a_recording_of_the_old_one(plugin_path, tmp_path):
    out = tmp_path / "old"
    p = hil("run", "circle", "--out", str(out), "-q", "--set", "system.controller=mine:Mine",
            "--set", "run.duration_s=0.5")
    assert p.returncode == 0, p.stderr
    same = hil("rerun", str(out / "run.mcap"))
    assert same.returncode == 0, same.stdout + same.stderr
    old = json.loads((out / "summary.json").read_text())["controller"]
    (plugin_path / "mine.py").write_text(MINE.format(extra="self.io.valves.set(0, k > 200)"))
    new = registry.identity(registry.resolve("mine:Mine"))
    changed = hil("rerun", str(out / "run.mcap"))
    assert changed.returncode == 3, changed.stdout + changed.stderr
    assert (f"note: controller: recorded mine:Mine (src {old['source_hash']}), rerun mine:Mine "
            f"(src {new['source_hash']})") in changed.stdout
    assert "ValveCommand" in changed.stdout and "DIFFERENT" in changed.stdout


def test_a_controller_that_raises_fails_the_run_with_its_traceback_and_the_plant_safe(plugin_path, tmp_path):
    out = tmp_path / "raises"
    p = hil("run", "circle", "--out", str(out), "-q", "--set", "system.controller=mine:Mine",
            "--set", "controller.fail_at=300", "--set", "run.duration_s=2")
    assert p.returncode == 1
    assert "controller process failed (exit status 1): controller: RuntimeError: the plug-in's own bug at " \
           "period 300" in p.stderr
    log = (out / "controller.log").read_text()
    assert "Traceback (most recent call last)" in log and 'mine.py", line' in log
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "failed" and s["safety"]["watchdog_trips"] == 1
    r = Reader(out / "run.mcap")
    assert r.channels["/loop"].message_count == 300                       # periods 0..299 ran
    assert [e["kind"] for e in r.events() if e["kind"] == "watchdog_trip"] == ["watchdog_trip"]
    truth = r.to_arrays("/plant/truth")
    assert truth["t"][-1] > 0.5 and truth["valve_opening"][-1][:48].max() == 0.0


# ---------------------------------------------------------------------------------------------- campaigns
CAMPAIGN = """
description = "two controllers, 0.5 s each"
scenario = "circle"
runner = "inprocess"

[set]
"run.duration_s" = 0.5

[matrix]
"system.controller" = ["mbc_orig", "mine:Mine"]
"""


def test_a_campaign_over_controllers_and_a_changed_controller_is_a_new_run(plugin_path, tmp_path):
    src = tmp_path / "two.toml"
    src.write_text(CAMPAIGN)
    out = tmp_path / "out"
    assert cli.main(["campaign", str(src), "--out", str(out), "-q"]) == 0
    rows = {r["controller"]: r for r in read_csv(out / "results.csv")}
    assert set(rows) == {"mbc_orig", "mine:Mine"} and all(r["status"] == "ok" for r in rows.values())
    for name, r in rows.items():
        ident = registry.identity(registry.resolve(name))
        assert (r["controller_hash"], r["controller_version"]) == (ident["source_hash"], ident["version"])
        assert json.loads((out / "runs" / r["id"] / "summary.json").read_text())["controller"] == ident
    kept = (out / "runs" / rows["mbc_orig"]["id"] / "summary.json").stat().st_mtime_ns
    (plugin_path / "mine.py").write_text(MINE.format(extra="self.v_cst = np.ones(2)"))
    assert cli.main(["campaign", str(src), "--out", str(out), "-q"]) == 0
    again = {r["controller"]: r for r in read_csv(out / "results.csv")}
    assert again["mbc_orig"]["id"] == rows["mbc_orig"]["id"]
    assert (out / "runs" / rows["mbc_orig"]["id"] / "summary.json").stat().st_mtime_ns == kept
    assert again["mine:Mine"]["id"] != rows["mine:Mine"]["id"]
    assert again["mine:Mine"]["controller_hash"] != rows["mine:Mine"]["controller_hash"]
    rec = Reader(out / "runs" / again["mine:Mine"]["id"] / "run.mcap")
    assert rec.channels["/controller/mine/out"].message_count == 500


# ---------------------------------------------------------------------------------------------- worked examples
def _loop(scenario: str, controller: str, *sets):
    scn = S.load(scenario, [f"system.controller={controller}", *sets])
    P = params.load(scn.params_overrides())
    return summary(ClosedLoop(scn.run_spec(P), P).run())


def test_the_hold_still_example_holds_the_boom(plugin_path):
    s = _loop("steps-low", "hold_still:HoldStill", "trajectory.step_mm=0", "load.mass_kg=200")
    assert s["tracking"]["lift_max_mm"] < 0.5 and s["tracking"]["tilt_max_mm"] < 0.5
    assert s["energy_kJ"]["E_IN"] == pytest.approx(0.0, abs=1e-3)          # the lines are not pumped up


def test_the_lift_position_example_follows_the_lift_trapezoid(plugin_path):
    s = _loop("trapezoid-lift", "lift_position:LiftPosition")
    held = _loop("trapezoid-lift", "hold_still:HoldStill")
    # 13.3 against 59 mm: a DFCU state per mm of error, without a velocity estimate or a flow feedforward to the
    # supply manager, is sensitive to the line's pressure ripple and lags against the measured machine's
    # friction (cylinders.toml; 9.3 mm with App. C's)
    assert s["tracking"]["lift_rms_mm"] < 0.25 * held["tracking"]["lift_rms_mm"]
    # the tilt, held on closed valves, moves only on its oil springs as the lift's motion loads it
    assert s["tracking"]["lift_max_mm"] < 35 and s["tracking"]["tilt_max_mm"] < 8

"""Verdicts (hil/verdict.py): a scenario's [[checks]] on a run's summary and recording, summary.json's checks
and verdict, ``hil run``'s exit 4 and ``--junit``, a campaign's pass and fail counts per axis, the Python API
and the pytest plugin (through pytester).

What is checked: metric and signal checks give the value of their summary figure or their reduction of the
recorded samples in their window (a ramp whose values are known), also relative to a fault's start; what
cannot be evaluated is the check's error; bad check tables are exit 2 naming the field, before anything runs;
a campaign with a passing and a failing run counts them per axis and exits 4; ``hil run`` with a failing
check exits 4 and its JUnit file parses back with the failure's value and limit; a user's test file runs the
bench through the ``hil_bench`` fixture.
"""

from __future__ import annotations

import importlib.metadata
import json
import math
import os
import subprocess
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from bench_runs import HIL

from hil import api, cli, verdict
from hil import scenario as S
from hil.campaign.results import read_csv
from recordings import channels as C
from recordings.reader import Reader
from recordings.writer import Recorder

N = 3000                                     # samples of the synthetic '/loop': 1 ms apart, 0 .. 2.999 s
RAMP = 1e6                                   # its pA[0] = RAMP * t [Pa]
ROOT = Path(__file__).resolve().parents[1]


def write(path, text):
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def ramp(tmp_path_factory):
    """A lockstep-style recording ('/loop' in simulated time) whose pA[0] rises as RAMP * t."""
    path = tmp_path_factory.mktemp("ramp") / "run.mcap"
    slices = C.field_slices(C.LOOP_FIELDS)
    row = np.zeros(slices["moving"].stop)
    with Recorder(path, epoch="sim") as rec:
        h = C.STANDARD[C.LOOP].declare(rec)
        for k in range(N):
            row[slices["pA"].start] = RAMP * k * 1e-3
            rec.write(h, k * 1_000_000, row, log_time_ns=k * 1_000_000)
    return path


SUMMARY = {"status": "ok", "tracking": {"lift_max_mm": 3.0}, "timing": {"rtf": None},
           "faults": [{"index": 0, "kind": "load_change", "at_s": 1.5}]}


def checks(*tables):
    return verdict.check_tables(list(tables))


def one(table, summary=SUMMARY, recording=None):
    (c,) = verdict.evaluate(checks(table), summary, recording)
    return c


def test_a_metric_check_takes_its_figure_of_the_summary():
    c = one({"name": "lift", "metric": "tracking.lift_max_mm", "max": 5.0})
    assert c == {"name": "lift", "what": "tracking.lift_max_mm", "limit": {"max": 5.0}, "value": 3.0, "passed": True}
    assert not one({"metric": "tracking.lift_max_mm", "min": 1.0, "max": 2.5})["passed"]
    assert one({"metric": "tracking.lift_max_mm", "min": 3.0, "max": 3.0})["passed"]      # limits included


@pytest.mark.parametrize("table, value", [
    ({"reduce": "max"}, RAMP * 2.999),
    ({"reduce": "min"}, 0.0),
    ({"reduce": "final"}, RAMP * 2.999),
    ({"reduce": "rms"}, RAMP * 1e-3 * math.sqrt((N - 1) * (2 * N - 1) / 6)),         # sqrt(mean(k^2)) ms
    ({"reduce": "max", "from_s": 1.0, "to_s": 2.0}, RAMP * 1.999),           # from_s <= t < to_s
    ({"reduce": "min", "from_s": 1.0, "to_s": 2.0}, RAMP * 1.0),
    ({"reduce": "final", "to_s": 0.5}, RAMP * 0.499),
    ({"reduce": "min", "from_s": 2.5}, RAMP * 2.5),
])
def test_a_signal_check_reduces_the_recorded_samples_in_its_window(ramp, table, value):
    c = one({"signal": "/loop.pA[0]", "max": 1e9, **table}, recording=ramp)
    assert c["value"] == pytest.approx(value, rel=1e-9, abs=1e-6) and c["passed"], c


def test_a_window_relative_to_a_fault_counts_from_its_start(ramp):
    # faults[0] starts at 1.5 s: from -0.5 s to +0.5 s of it is 1.0 <= t < 2.0
    lo = one({"signal": "/loop.pA[0]", "reduce": "min", "from_fault": 0, "from_s": -0.5, "to_s": 0.5, "min": 0.0},
             recording=ramp)
    hi = one({"signal": "/loop.pA[0]", "reduce": "max", "from_fault": 0, "to_s": 0.5, "max": 1.9e6}, recording=ramp)
    assert lo["value"] == pytest.approx(RAMP * 1.0) and lo["passed"]
    assert hi["value"] == pytest.approx(RAMP * 1.999) and not hi["passed"]
    assert "1.5..2 s" in hi["what"] and "faults[0] from 1.5 s" in hi["what"]
    # the plant's measured start of the fault wins over its scheduled one
    later = {**SUMMARY, "faults": [{"index": 0, "at_s": 1.5, "started_s": 2.0}]}
    c = one({"signal": "/loop.pA[0]", "reduce": "min", "from_fault": 0, "min": 0.0}, later, ramp)
    assert c["value"] == pytest.approx(RAMP * 2.0)


@pytest.mark.parametrize("table, error", [
    ({"signal": "/controller/mine.x", "reduce": "max"}, "the recording has no channel /controller/mine"),
    ({"signal": "/loop.pA[0]", "reduce": "max", "from_s": 5.0}, "no samples of /loop.pA[0] over 5..end s"),
    ({"metric": "faults[3].p_max_MPa"}, "no item [3]"),
    ({"metric": "timing.rtf"}, "timing.rtf has no value in this run"),
    ({"metric": "modes.lift"}, "no 'modes'"),
])
def test_what_cannot_be_evaluated_is_the_check_s_error_and_fails_it(ramp, table, error):
    c = one({**table, "max": 1.0}, recording=ramp)
    assert not c["passed"] and c["value"] is None and error in c["error"], c


def test_the_verdict_is_pass_fail_or_none():
    ok = {"metric": "tracking.lift_max_mm", "max": 5.0}
    bad = {"name": "tight", "metric": "tracking.lift_max_mm", "max": 1.0}
    assert verdict.apply({**SUMMARY, "scenario": {"checks": checks(ok)}}, None)["verdict"] == "pass"
    assert verdict.apply({**SUMMARY, "scenario": {"checks": checks(ok, bad)}}, None)["verdict"] == "fail"
    assert verdict.apply({**SUMMARY, "scenario": {"checks": []}}, None)["verdict"] == "none"
    failed_run = verdict.apply({**SUMMARY, "status": "failed", "scenario": {"checks": checks(ok)}}, None)
    assert failed_run["checks"][0]["passed"] and failed_run["verdict"] == "fail"
    assert verdict.exit_status(failed_run) == 1


# ------------------------------------------------------------------------------------------ bad tables
@pytest.mark.parametrize("check, where", [
    ('{metric="trackng.lift_max_mm", max=1}', "checks[0].metric: 'trackng.lift_max_mm': summary.json has no "
                                              "section 'trackng'"),
    ('{metric="tracking.lift_mx_mm", max=1}', "(did you mean 'lift_max_mm'?)"),
    ('{metric="tracking.lift_max_mm"}', "checks[0]: give max and/or min"),
    ('{metric="tracking.lift_max_mm", max=1, min=2}', "checks[0].min: must be at most max (1), got 2"),
    ('{metric="tracking.lift_max_mm", max=1, reduce="max"}', "checks[0].reduce: only for a signal"),
    ('{metric="tracking.lift_max_mm", signal="/loop.x[0]", max=1}', "either metric"),
    ('{signal="/loop.pA", reduce="max", max=1}', "checks[0].signal: /loop.pA is an array of 2"),
    ('{signal="/loop.pA[2]", reduce="max", max=1}', "the array has 2 elements"),
    ('{signal="/loop.pressure[0]", reduce="max", max=1}', "checks[0].signal: /loop has no field 'pressure'"),
    ('{signal="/loop.pA[0]", max=1}', "checks[0].reduce: missing"),
    ('{signal="/loop.pA[0]", reduce="mean", max=1}', "checks[0].reduce: must be one of max, min, rms, final"),
    ('{signal="/loop.pA[0]", reduce="max", from_s=-1, max=1}', "checks[0].from_s: must be a number >= 0"),
    ('{signal="/loop.pA[0]", reduce="max", from_s=2, to_s=1, max=1}', "checks[0].to_s: must be after from_s"),
    ('{signal="/loop.pA[0]", reduce="max", from_fault=0, max=1}', "checks[0].from_fault: the run has no faults"),
    ('{metric="tracking.lift_max_mm", max=1, limit=2}', "checks[0].limit: unknown field"),
    ('{metric="tracking.lift_max_mm", max="1"}', "checks[0].max: must be a number"),
])
def test_a_bad_check_is_exit_2_naming_the_field(check, where, capsys, tmp_path):
    rc = cli.main(["run", "circle", "--out", str(tmp_path / "x"), "--set", f"checks=[{check}]"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and where in err and "\n" not in err, err
    assert not (tmp_path / "x").exists()                    # refused before anything started


def test_a_bad_check_in_a_file_names_the_file_and_names_must_differ(tmp_path, capsys):
    f = tmp_path / "mine.toml"
    f.write_text('extends = "circle"\n[[checks]]\nmetric = "tracking.lift_max_mm"\nmax = 1\n'
                 '[[checks]]\nmetric = "tracking.lift_max_mm"\nmin = 0\n')
    with pytest.raises(S.ScenarioError, match=rf"scenario {f}: checks\[1\].name: 'tracking.lift_max_mm' is also "
                                              r"checks\[0\]'s name"):
        S.load(f)
    assert cli.main(["run", "circle", "--no-record", "--set",
                     'checks=[{signal="/loop.pA[0]", reduce="max", max=1}]']) == 2
    assert "checks[0].signal: needs the run's recording" in capsys.readouterr().err


def test_checks_round_trip_through_the_resolved_scenario(tmp_path):
    scn = S.load("circle", ['checks=[{name="p", signal="/loop.pB[1]", reduce="rms", from_fault=0, from_s=-0.5, '
                            'max=2e7}, {metric="safety.watchdog_trips", max=0}]'])
    again = S.load(write(tmp_path / "r.toml", scn.dumps()))
    assert again.data["checks"] == scn.data["checks"]
    assert [c["name"] for c in scn.data["checks"]] == ["p", "safety.watchdog_trips"]


# ------------------------------------------------------------------------------------------ a campaign
CHECKED = """
description = "a short fast circle, the load changed at 1 s, with checks"
extends = "circle-fast"

[run]
duration_s = 2.0

[trajectory]
hold_s = 0.3
direction = "ccw"             # the tip frame's clockwise sense, the one the checks' bounds are set on

[[faults]]
kind = "load_change"
target = "load"
at_s = 1.0
mass_kg = 250.0

[[checks]]
name = "lift follows"
metric = "tracking.lift_max_mm"
max = 50.0

[[checks]]
name = "lift rod side after the load change"
signal = "/loop.pB[0]"
reduce = "max"
from_fault = 0
from_s = 0.2
to_s = 0.8
max = 18e6
"""

CAMPAIGN = """
description = "the checked scenario at two loads"
scenario = "checked.toml"

[matrix]
"load.mass_kg" = [0, 200]
"""


def test_a_campaign_counts_passes_and_fails_per_axis_and_exits_4(tmp_path, capsys):
    write(tmp_path / "checked.toml", CHECKED)
    src = write(tmp_path / "camp.toml", CAMPAIGN)
    out, junit = tmp_path / "out", tmp_path / "reports" / "campaign.xml"
    assert cli.main(["campaign", str(src), "--out", str(out), "--junit", str(junit)]) == verdict.EXIT_CHECK_FAILED
    assert "checks: 1 passed, 1 failed" in capsys.readouterr().err
    rows = {r["name"]: r for r in read_csv(out / "results.csv")}
    # with no load the lift's rod side carries the load change's step alone: its pressure peaks higher
    assert rows["0kg"]["verdict"] == "fail" and rows["0kg"]["checks_failed"] == "lift rod side after the load change"
    assert rows["200kg"]["verdict"] == "pass" and rows["200kg"]["checks_failed"] == ""
    report = (out / "report.md").read_text()
    assert "Runs passing their checks: 1; failing one: 1; without checks: 0; failed to run: 0." in report
    assert "| load.mass_kg | 0kg | 0 | 1 | 0 | 0 |" in report and "| load.mass_kg | 200kg | 1 | 0 | 0 | 0 |" in report
    # the signal check's value is the recorded rod-side pressure's peak from 0.2 s to 0.8 s after the fault
    s = json.loads((out / "runs" / rows["0kg"]["id"] / "summary.json").read_text())
    loop = Reader(out / "runs" / rows["0kg"]["id"] / "run.mcap").to_arrays("/loop")
    t = loop["_log_time_ns"] / 1e9
    peak = loop["pB"][(t >= 1.2 - 1e-9) & (t < 1.8 - 1e-9), 0].max()
    check = s["checks"][1]
    assert check["value"] == pytest.approx(peak, rel=1e-12) and check["value"] > 18e6 and not check["passed"]
    # the JUnit file: a test case per run, the failed check as the failure with its value and limit
    suite = ET.parse(junit).getroot().find("testsuite")
    assert suite.get("tests") == "2" and suite.get("failures") == "1" and suite.get("errors") == "0"
    cases = {c.get("name"): c for c in suite.findall("testcase")}
    assert cases["200kg"].find("failure") is None
    failure = cases["0kg"].find("failure")
    assert f"= {check['value']:.6g}, limit <= 1.8e+07" in failure.get("message")
    props = {p.get("name"): p.get("value") for p in cases["200kg"].find("properties")}
    assert props["verdict"] == "pass" and props["check lift follows"].startswith("pass: tracking.lift_max_mm = ")


# ------------------------------------------------------------------------------------------ hil run
def test_hil_run_with_a_failing_check_exits_4_and_writes_junit(tmp_path):
    junit = tmp_path / "out.xml"
    p = subprocess.run([*HIL, "run", "circle", "--out", str(tmp_path / "run"), "--junit", str(junit),
                        "--set", "run.duration_s=2",
                        "--set", 'checks=[{name="lift follows", metric="tracking.lift_max_mm", max=50}, '
                                 '{name="no watchdog trip", metric="safety.watchdog_trips", max=0}, '
                                 '{name="low supply", signal="/loop.p_line[0]", reduce="max", from_s=1, max=1e5}]'],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 4, p.stderr
    assert "checks: fail (2 of 3 passed)" in p.stdout
    assert "pass  lift follows: tracking.lift_max_mm = " in p.stdout
    assert "FAIL  low supply: max of /loop.p_line[0] over 1..end s = " in p.stdout
    s = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert s["status"] == "ok" and s["verdict"] == "fail"
    low = s["checks"][2]
    assert low["value"] > 1e6 and low["limit"] == {"max": 1e5} and not low["passed"]   # the supply is pressurised
    suite = ET.parse(junit).getroot().find("testsuite")
    assert (suite.get("tests"), suite.get("failures"), suite.get("errors")) == ("1", "1", "0")
    (case,) = suite.findall("testcase")
    assert case.get("name") == "circle" and float(case.get("time")) > 0
    assert f"low supply: max of /loop.p_line[0] over 1..end s = {low['value']:.6g}, limit <= 100000" in \
        case.find("failure").get("message")
    props = {q.get("name"): q.get("value") for q in case.find("properties")}
    assert props["check no watchdog trip"] == "pass: safety.watchdog_trips = 0, limit <= 0"


# ------------------------------------------------------------------------------------------ the pytest plugin
USER_TESTS = '''
import pytest


def test_my_controller_holds_the_load_change(hil_bench):
    r = hil_bench("mine.toml", sets=["load.mass_kg=150"], faults=["load_change:load@1,mass_kg=200"],
                  controller="mbc_two_act")
    r.assert_passed()
    assert r.verdict == "pass" and r.exit_status == 0
    assert r.summary["scenario"]["system"]["controller"] == "mbc_two_act"
    assert r.summary["scenario"]["load"]["mass_kg"] == 150
    assert [f["kind"] for f in r.summary["faults"]] == ["load_change"]
    assert r.recording.is_file() and r.recording.parent.parent.name.startswith("test_my_controller")


def test_a_tight_limit_fails(hil_bench):
    r = hil_bench("mine.toml", sets=['checks=[{name="too tight", metric="tracking.lift_max_mm", max=0.001}]'])
    assert r.status == "ok" and r.verdict == "fail" and r.exit_status == 4
    with pytest.raises(AssertionError, match="1 of 1 checks failed: too tight: tracking.lift_max_mm = "):
        r.assert_passed()
'''

MINE = """
extends = "circle"

[run]
duration_s = 2.0

[[checks]]
name = "lift follows"
metric = "tracking.lift_max_mm"
max = 50.0

[[checks]]
name = "rod side pressure after the load change"
signal = "/loop.pB[0]"
reduce = "max"
from_fault = 0
max = 25e6
"""


def test_the_pytest_plugin_runs_a_user_s_tests_on_the_bench(pytester, monkeypatch):
    pytester.makepyfile(test_mine=USER_TESTS)
    pytester.makefile(".toml", mine=MINE)
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join(filter(None, (str(ROOT), os.environ.get("PYTHONPATH")))))
    installed = any(ep.value == "hil.pytest_plugin" for ep in importlib.metadata.entry_points(group="pytest11"))
    args = ([] if installed else ["-p", "hil.pytest_plugin"]) + ["-p", "no:cacheprovider", "--junitxml=user.xml"]
    result = pytester.runpytest_subprocess(*args, timeout=600)
    result.assert_outcomes(passed=2)
    # each check is a property of its test in pytest's own JUnit report
    cases = {c.get("name"): c for c in ET.parse(pytester.path / "user.xml").getroot().iter("testcase")}
    props = {p.get("name"): p.get("value") for p in cases["test_my_controller_holds_the_load_change"].iter("property")}
    assert props["hil check lift follows"] == "pass"
    assert props["hil check rod side pressure after the load change"] == "pass"


def test_the_api_loads_a_run_s_recording(ramp):
    assert api.load_recording(ramp).to_arrays("/loop")["pA"].shape == (N, 2)
    assert api.load_recording(ramp.parent).channels.keys() >= {"/loop"}

"""``hil campaign``: a tiny campaign end to end (results.csv, report.md, a recording and a summary per run),
resuming, --retry-failed, bad campaign files and options (exit 2, one line), the Dask executor on a local
cluster giving the local executor's results, one run on the full process stack, the built-in campaigns'
matrices, --only subsets and --set, and the thesis's simulation study on a part of its matrix."""

from __future__ import annotations

import copy
import json
import math
import pathlib
import tomllib

import pytest

from hil import cli
from hil import scenario as S
from hil.campaign import spec
from hil.campaign.results import COLUMNS, read_csv
from machine import faults as F
from machine import params
from recordings.reader import Reader

TINY = """
description = "tiny: a healthy run and two faults, 1.5 s each"
scenario = "circle-fast"
runner = "{runner}"

[set]
"run.duration_s" = 1.5
"trajectory.hold_s" = 0.3

[[faults]]
kind = "valve_stuck_open"
target = "lift.BT.5"
at_s = 0.8

[[faults]]
kind = "load_change"
at_s = 0.8
mass_kg = 250.0
"""


def campaign(args):
    return cli.main(["campaign", *args])


def write(tmp_path, text, name="tiny.toml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    d = tmp_path_factory.mktemp("campaign")
    src = write(d, TINY.format(runner="inprocess"))
    out = d / "out"
    assert campaign([src, "--out", str(out), "-q"]) == 0
    return src, out


def summaries(out):
    return {p.parent.name: json.loads(p.read_text()) for p in (out / "runs").glob("*/summary.json")}


def test_a_campaign_writes_a_row_a_recording_and_a_summary_per_run_and_the_report(tiny):
    _, out = tiny
    rows = read_csv(out / "results.csv")
    assert [r["name"] for r in rows] == ["healthy", "valve_stuck_open-lift.BT.5", "load_change-load"]
    assert all(r["status"] == "ok" and float(r["sim_s"]) == pytest.approx(1.5) for r in rows)
    assert rows[1]["faults"] == "valve_stuck_open:lift.BT.5@0.8" and rows[1]["fault_kind"] == "valve_stuck_open"
    for r in rows:
        run = out / "runs" / r["id"]
        rec = Reader(run / "run.mcap")
        assert rec.complete and rec.channels["/loop"].message_count == 1500
        assert json.loads((run / "summary.json").read_text())["campaign"]["id"] == r["id"]
    # the rod side B carries the pulling lift's load (7.2): with B open to tank the load runs away
    assert float(rows[1]["lift_rms_during_mm"]) > 5 * float(rows[1]["lift_rms_before_mm"])
    report = (out / "report.md").read_text()
    assert "# Campaign tiny" in report and "### plant faults" in report
    assert "| valve_stuck_open-lift.BT.5 | `valve_stuck_open:lift.BT.5@0.8` | ok |" in report
    assert "Healthy reference `healthy`: ok" in report


def test_a_finished_run_is_not_run_again_and_a_missing_one_is(tiny):
    src, out = tiny
    before = {k: (out / "runs" / k / "summary.json").stat().st_mtime_ns for k in summaries(out)}
    assert campaign([src, "--out", str(out), "-q"]) == 0
    assert {k: (out / "runs" / k / "summary.json").stat().st_mtime_ns for k in before} == before
    lost = sorted(before)[0]
    (out / "runs" / lost / "summary.json").unlink()
    assert campaign([src, "--out", str(out), "-q"]) == 0
    after = {k: (out / "runs" / k / "summary.json").stat().st_mtime_ns for k in before}
    assert [k for k in before if after[k] != before[k]] == [lost]
    assert len(read_csv(out / "results.csv")) == 3


def test_a_failed_run_is_kept_unless_retried(tiny):
    src, out = tiny
    rid = read_csv(out / "results.csv")[2]["id"]
    path = out / "runs" / rid / "summary.json"
    s = json.loads(path.read_text())
    path.write_text(json.dumps({**s, "status": "failed", "failure": "made up"}))
    assert campaign([src, "--out", str(out), "-q"]) == 1
    assert read_csv(out / "results.csv")[2]["failure"] == "made up"
    assert "## Failed runs" in (out / "report.md").read_text()
    assert campaign([src, "--out", str(out), "-q", "--retry-failed"]) == 0
    assert read_csv(out / "results.csv")[2]["status"] == "ok"


@pytest.mark.parametrize("text, where", [
    ('scenario = "circle"\nrepeat = 2\n', "repeat: unknown field"),
    ('[matrix]\n"load.mas_kg" = [0, 100]\n', "load.mas_kg"),
    ('[matrix]\n"load.mass_kg" = [0, 400]\n', "load.mass_kg"),
    ('runner = "cluster"\n', "runner: must be one of"),
    ('[[faults]]\nkind = "can_drop"\ntarget = "ValveCommand"\nat_s = 1\n', "inprocess runner has no bus"),
    ('[[faults]]\nkind = "valve_stuck_closed"\ntargets = ["lift.PA.9"]\nat_s = 1\n', "faults[0].targets[0].target"),
])
def test_a_bad_campaign_is_exit_2_with_one_line(tmp_path, capsys, text, where):
    assert campaign([write(tmp_path, text), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("hil campaign: error: campaign ") and where in err
    assert not (tmp_path / "out").exists()


def test_the_dask_executor_gives_the_local_results(tiny, tmp_path):
    distributed = pytest.importorskip("distributed")
    src, out = tiny
    with distributed.LocalCluster(n_workers=2, processes=True, threads_per_worker=1,
                                  dashboard_address=None) as cluster:
        address = cluster.scheduler_address.replace("tcp://", "dask://")
        assert campaign([src, "--out", str(tmp_path / "dask"), "--executor", address, "-q"]) == 0
    local, remote = read_csv(out / "results.csv"), read_csv(tmp_path / "dask" / "results.csv")
    figures = [k for k in COLUMNS if k not in ("wall_s", "rtf")]
    assert [{k: r[k] for k in figures} for r in remote] == [{k: r[k] for k in figures} for r in local]
    assert campaign([src, "--out", str(tmp_path / "x"), "--executor", "dask://nowhere"]) == 2


def test_a_bench_run_goes_through_the_process_stack(tmp_path):
    src = write(tmp_path, TINY.format(runner="bench").split("[[faults]]")[0] + '[[runs]]\nname = "one"\n')
    assert campaign([src, "--out", str(tmp_path / "out"), "-q"]) == 0
    (row,) = read_csv(tmp_path / "out" / "results.csv")
    s = json.loads((tmp_path / "out" / "runs" / row["id"] / "summary.json").read_text())
    assert s["status"] == "ok" and s["timing"]["mode"] == "lockstep" and s["processes"]["plant_pid"]
    assert Reader(tmp_path / "out" / "runs" / row["id"] / "run.mcap").channels["/can/raw"].message_count > 0


def test_the_built_in_campaigns(capsys):
    assert campaign(["--list"]) == 0
    listed = capsys.readouterr().out
    assert all(n in listed for n in ("thesis-table7", "thesis-simulation", "fault-sweep"))
    t7 = spec.load("thesis-table7")
    assert len(t7.runs) == 72 and t7.runner == "inprocess" and t7.report == "table7"
    assert len(spec.load("thesis-simulation").runs) == 7 * 25
    sweep = spec.load("fault-sweep")
    assert sweep.runner == "bench" and sum(not r.faults for r in sweep.runs) == 1
    done = {(f["kind"], f["target"]) for r in sweep.runs for f in r.faults}
    assert {k for k, _ in done} == set(F.KINDS)
    actuated = [k for k, spec in F.KINDS.items() if spec.target in ("valve", "dvs_valve", "sensor", "counter")]
    for kind in actuated:                      # every kind that acts on an actuator's part, on both actuators
        parts = {p for k, t in done if k == kind for p in t.split(".")}
        assert {"lift", "tilt"} <= parts, kind
    buses = {t for k, t in done if F.KINDS[k].where == "bus"}
    assert buses == {"ValveCommand", "MeasPressCount"}      # controller -> board and board -> controller


def test_every_fault_kind_has_a_built_in_scenario():
    for kind in F.KINDS:
        scn = S.load(f"fault-{kind.replace('_', '-')}", validate_fault=F.validate)
        (fault,) = F.parse_all(scn.data["faults"])
        assert fault.kind == kind
        scn.run_spec()


def test_the_table7_variant_with_two_act_shares_the_other_runs():
    t7 = {p.id for p in spec.load("thesis-table7").runs}
    two_act = spec.load("thesis-table7-two-act")
    assert len(two_act.runs) == 72 and two_act.report == "table7"
    new = [p for p in two_act.runs if p.id not in t7]
    assert len(new) == 18 and all('system.controller="mbc_two_act"' in p.sets and 'system.supply="common"' in p.sets
                                  for p in new)


def test_only_runs_a_subset_with_the_ids_of_the_whole_campaign():
    whole = {p.id for p in spec.load("thesis-simulation").runs}
    part = spec.load("thesis-simulation", only=["load.mass_kg=0,150,300", "trajectory.period_s=10,20,30"])
    assert len(part.runs) == 7 * 9 and {p.id for p in part.runs} <= whole
    assert part.options == ("--only load.mass_kg=0,150,300", "--only trajectory.period_s=10,20,30")
    named = spec.load("thesis-simulation", only=["system=mbc_orig_2pS,mbc_orig_1pS", "load.mass_kg=300"])
    assert [p.name for p in named.runs[:2]] == ["300kg-10s-mbc_orig_1pS", "300kg-10s-mbc_orig_2pS"]
    assert len(named.runs) == 2 * 5


def test_set_overrides_every_run_and_changes_its_id():
    whole = {p.id for p in spec.load("thesis-table7").runs}
    zero = spec.load("thesis-table7", sets=["run.command_delay_periods=0"])
    assert len(zero.runs) == 72 and not {p.id for p in zero.runs} & whole
    assert all("command_delay_periods = 0" in p.scenario_toml for p in zero.runs)


def test_an_edited_machine_data_file_makes_every_run_a_new_one(monkeypatch):
    whole = {p.id for p in spec.load("thesis-table7").runs}
    load = params.load

    def edited(*args, **kwargs):                       # machine/data/dhpms.toml with another friction
        P = copy.deepcopy(load(*args, **kwargs))
        P["dhpms"]["losses"]["pressure_friction"] *= 1.01
        return P

    monkeypatch.setattr(params, "load", edited)
    again = {p.id for p in spec.load("thesis-table7").runs}
    assert len(again) == 72 and not again & whole


@pytest.mark.parametrize("args, where", [
    (["--only", "load.mass=0"], "--only load.mass: not an axis of this campaign; axes: load.mass_kg, "
                                "trajectory.period_s, system (did you mean 'load.mass_kg'?)"),
    (["--only", "load.mass_kg=50"], "--only load.mass_kg: '50' is not on the axis; values: 0, 75, 150, 225, 300"),
    (["--only", "system"], "--only 'system': expected AXIS=VALUE[,VALUE...]"),
    (["--set", "system.supply=common"], "are the same run"),
    (["--set", "load.mas_kg=50"], "load.mas_kg"),
])
def test_a_bad_option_is_exit_2_with_one_line(tmp_path, capsys, args, where):
    assert campaign(["thesis-simulation", *args, "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith("hil campaign: error: ") and where in err
    assert not (tmp_path / "out").exists()


def test_the_simulation_study_on_part_of_its_matrix(tmp_path):
    out = tmp_path / "sim"
    assert campaign(["thesis-simulation", "--only", "load.mass_kg=0", "--only", "trajectory.period_s=10",
                     "--only", "system=emulated_prop_1pS,mbc_orig_2pS", "--out", str(out), "-q"]) == 0
    rows = read_csv(out / "results.csv")
    assert [r["name"] for r in rows] == ["0kg-10s-emulated_prop_1pS", "0kg-10s-mbc_orig_2pS"]
    for r in rows:
        assert "params.dhpms.losses.enabled=false" in r["overrides"]          # 6.2: throttling-only DHPMS
        # the simulation model's tank line is at 1 MPa (App. C): the DHPMS sucks from it, so the lines can get
        # more than the shaft gives, by at most p_T times the pistons' displacement over the run (30 cm^3/rev)
        tank = 1e6 * 6 * math.pi / 4 * 0.02 ** 2 * 0.016 * 1000 / 60 * float(r["sim_s"]) / 1e3
        assert float(r["E_PM_kJ"]) > 0.0 and 0.0 < float(r["E_IN_kJ"]) < float(r["E_PM_kJ"]) + tank
    report = (out / "report.md").read_text()
    assert "options `--only load.mass_kg=0 --only trajectory.period_s=10" in report
    assert "| emulated_prop_1pS | 1 |" in report and "| 0.0 % |" in report


def test_a_campaign_takes_parameter_overlays_before_its_set(tmp_path):
    # thesis-simulation: params_files = ["simulation"], the thesis's simulation model (6.1) for every run;
    # the table7 matrix runs the measured system at its 40 ms motion step (4.4)
    sim = spec.load("thesis-simulation")
    overlay = tomllib.loads((pathlib.Path(spec.__file__).parents[2] / "machine/data/overlays/simulation.toml")
                            .read_text())
    for p in sim.runs[:3]:
        assert 'params.supply.tank.gauge_Pa=1000000.0' in p.sets and 'params.mbc.filters.load_force_filter="linear"' in p.sets
        assert sum(s.startswith("params.valves.") for s in p.sets) == sum(k.startswith("valves.") for k in overlay)
    assert all("run.motion_dt_s=0.04" in p.sets for p in spec.load("thesis-table7").runs)
    bad = tmp_path / "bad.toml"
    bad.write_text('scenario = "circle"\nparams_files = ["simulatoin"]\n')
    with pytest.raises(spec.CampaignError, match="no overlay 'simulatoin'.*did you mean 'simulation'"):
        spec.load(str(bad))
    own = tmp_path / "own.toml"
    (tmp_path / "tank.toml").write_text('"supply.tank.gauge_Pa" = 2.0e6\n')
    own.write_text('scenario = "circle"\nparams_files = ["tank.toml"]\n')
    assert spec.load(str(own)).runs[0].sets[0] == "params.supply.tank.gauge_Pa=2000000.0"

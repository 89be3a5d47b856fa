"""Scenario files (hil/scenario.py): built-ins, extends, --set, the error messages and the TOML round trip."""

import json

import numpy as np
import pytest

from hil import scenario as S
from hil.lockstep import RunSpec
from machine import boom, params
from plant_rt.plant import Plant, PlantConfig

P = params.load()


def write(path, text):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def error(source, sets=(), **kw) -> str:
    with pytest.raises(S.ScenarioError) as e:
        S.load(source, sets, **kw)
    assert "\n" not in str(e.value)
    return str(e.value)


# ------------------------------------------------------------------------------------------ built-ins
EXPECTED = {"circle", "circle-ccw", "circle-fast", "circle-slow", "circle-common", "circle-proportional",
            "circle-emulated-prop", "circle-two-act", "circle-pres-tank", "steps-high", "steps-low",
            "trapezoid-lift"}


def test_the_built_ins_are_there_each_with_its_own_description():
    from machine.faults import KINDS

    per_fault = {"fault-" + kind.replace("_", "-") for kind in KINDS}   # one built-in per fault kind
    assert set(S.builtin_names()) == EXPECTED | per_fault
    listed = dict(S.list_builtin())
    assert set(listed) == EXPECTED | per_fault
    assert len(set(listed.values())) == len(listed)        # none inherits its parent's description


@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_every_built_in_builds_a_run_whose_reference_stays_inside_the_strokes(name):
    sc = S.load(name)
    spec = sc.run_spec(P)
    assert isinstance(spec, RunSpec) and spec.valves == sc.data["system"]["valves"]
    traj = spec.trajectory
    duration = spec.duration_s or traj.duration
    assert duration > 0
    # the start pose as hil.lockstep.ClosedLoop builds the plant: Plant refuses one outside the strokes
    g = boom.geometry_vector(P)
    x0 = traj(0.0)
    tip0 = boom.tip_position(g, *boom.joints_from_cylinders(g, x0[0], x0[1]))
    Plant(PlantConfig(valves=spec.valves, supply=spec.supply, load_kg=spec.load_kg,
                      tank_gauge_Pa=spec.tank_gauge_Pa, tip_m=tip0), P)
    x = np.array([traj(t) for t in np.linspace(0.0, duration, 400)])
    strokes = np.array([P["cylinders"]["lift"]["stroke_m"], P["cylinders"]["tilt"]["stroke_m"]])
    assert (x > 0.0).all() and (x < strokes).all()


def test_built_ins_mean_what_their_names_say():
    base = S.load("circle").run_spec(P)
    assert (base.controller, base.supply, base.load_kg, base.speed, base.direction) == \
        ("mbc_orig", "independent", 100.0, "medium", "cw")
    prop = S.load("circle-proportional").data["system"]
    assert prop == {"valves": "proportional", "supply": "common", "controller": "proportional"}
    assert S.load("circle-two-act").run_spec(P).supply == "common"
    assert S.load("circle-pres-tank").run_spec(P).tank_gauge_Pa == 1e6
    assert S.load("circle-fast").run_spec(P).trajectory.period == P["boom"]["circle"]["fast_period_s"]
    high = S.load("steps-high").run_spec(P).trajectory
    goal = high.kin.cylinders_from_tip(*P["boom"]["test_points"]["high_frequency_m"])
    assert high(0.5)[0] - goal[0] == pytest.approx(0.004) and high(1.5) == pytest.approx(goal)
    low = S.load("steps-low").run_spec(P).trajectory
    assert (low.actuator, low.offset, low.point) == (1, -0.004, (2.0, 0.8))


# ------------------------------------------------------------------------------------------ layering
def test_extends_chain_and_override_order(tmp_path):
    write(tmp_path / "lib" / "base.toml", 'extends = "steps-low"\n[load]\nmass_kg = 250\n[run]\nseed = 3\n')
    top = write(tmp_path / "top.toml", 'description = "top"\nextends = "lib/base.toml"\n[run]\nseed = 7\n')
    sc = S.load(top)
    assert sc.name == "top" and sc.data["description"] == "top"
    assert sc.data["trajectory"]["actuator"] == "tilt"        # from steps-low
    assert sc.data["load"]["mass_kg"] == 250.0                # base over steps-low's 200
    assert sc.data["run"]["seed"] == 7                        # top over base
    assert sc.data["bench"]["watchdog_ms"] == 50.0            # default from circle
    assert "extends" not in sc.data
    sc = S.load(top, ["run.seed=9", "load.mass_kg=10", "run.seed=11"])
    assert sc.data["run"]["seed"] == 11 and sc.data["load"]["mass_kg"] == 10.0   # --set last, in order


def test_faults_lists_are_replaced_and_params_merged_by_key(tmp_path):
    write(tmp_path / "a.toml", '[params]\n"mbc.dp.target_Pa" = 1.6e6\n"control.position.damping" = 0.6\n'
                               '[[faults]]\nkind = "sensor_stuck"\ntarget = "p.lift.A"\nat_s = 2\n')
    b = write(tmp_path / "b.toml", 'extends = "a.toml"\n[params.control.position]\ndamping = 0.8\n'
                                   '[[faults]]\nkind = "valve_stuck"\ntarget = "dvs.lift.PA.0"\n'
                                   'at_s = 1\nuntil_s = 3\n')
    sc = S.load(b)
    assert sc.data["params"] == {"mbc.dp.target_Pa": 1.6e6, "control.position.damping": 0.8}
    assert sc.data["faults"] == [{"kind": "valve_stuck", "target": "dvs.lift.PA.0", "at_s": 1.0, "until_s": 3.0}]


def test_valves_follow_the_controller_unless_set_explicitly(tmp_path):
    assert S.load("circle", ["system.controller=proportional"]).data["system"]["valves"] == "proportional"
    assert S.load("circle-proportional", ["system.controller=mbc_orig"]).data["system"]["valves"] == "dvs"
    msg = error("circle", ["system.controller=proportional", "system.valves=dvs"])
    assert msg.startswith("--set system.valves: 'dvs' does not fit system.controller 'proportional'")
    bad = write(tmp_path / "bad.toml", '[system]\nvalves = "proportional"\n')
    assert "bad.toml: system.valves: 'proportional' does not fit system.controller 'mbc_orig'" in error(bad)


# ------------------------------------------------------------------------------------------ --set
def test_set_values_parse_as_toml_else_as_bare_strings():
    sc = S.load("circle", ["load.mass_kg=150",                    # integer into a float field
                           "trajectory.period_s=12.5",             # float
                           "trajectory.direction=ccw",             # bare string
                           'description="a b = c"',                # quoted string, '=' in the value
                           "params.dhpms.losses.enabled=false",    # boolean
                           "params.boom.circle.centre_m=[1.3, -0.7]",  # array
                           'faults=[{kind = "valve_slow", target = "lift.PA.5", at_s = 1, extra_delay_ms = 5}]'])
    d = sc.data
    assert d["load"]["mass_kg"] == 150.0 and isinstance(d["load"]["mass_kg"], float)
    assert d["trajectory"]["period_s"] == 12.5 and d["trajectory"]["direction"] == "ccw"
    assert d["description"] == "a b = c"
    assert sc.params_overrides() == {"dhpms.losses.enabled": False, "boom.circle.centre_m": [1.3, -0.7]}
    assert d["faults"] == [{"kind": "valve_slow", "target": "lift.PA.5", "at_s": 1.0, "extra_delay_ms": 5}]
    spec = sc.run_spec()                                           # P from the scenario's own [params]
    assert spec.trajectory.centre == (1.3, -0.7) and spec.trajectory.period == 12.5


def test_params_overrides_reach_the_parameters():
    sc = S.load("circle", ["params.mbc.dp.target_Pa=1.6e6"])
    assert params.load(sc.params_overrides())["mbc"]["dp"]["target_Pa"] == 1.6e6


# ------------------------------------------------------------------------------------------ errors
def test_unknown_section(tmp_path):
    msg = error(write(tmp_path / "s.toml", "[lod]\nmass_kg = 1\n"))
    assert "s.toml: [lod]: unknown section; sections: system, trajectory, load" in msg
    assert "did you mean 'load'?" in msg


def test_unknown_field_names_the_allowed_ones(tmp_path):
    msg = error(write(tmp_path / "circle_typo.toml", '[trajectory]\nkindd = "steps"\n'))
    assert msg.startswith("scenario ") and msg.endswith("(did you mean 'kind'?)")
    assert "circle_typo.toml: trajectory.kindd: unknown field; fields of [trajectory]: kind, direction, speed" in msg
    assert error("circle", ["load.mas_kg=1"]) == ("--set load.mas_kg: unknown field; fields of [load]: mass_kg "
                                                  "(did you mean 'mass_kg'?)")


def test_bad_choice_lists_the_allowed_values_and_suggests():
    assert error("circle", ["trajectory.kind=circel"]) == \
        "--set trajectory.kind: must be one of circle, steps, trapezoid; got 'circel' (did you mean 'circle'?)"
    msg = error("circle", ["run.motion_dt_s=0.03"])
    assert "run.motion_dt_s: must be one of 0.02, 0.04; got 0.03" in msg
    assert "must be one of high_frequency, low_frequency" in error("circle", ["trajectory.point=middle"])


def test_out_of_range_and_wrong_type(tmp_path):
    assert error("circle", ["load.mass_kg=301"]) == "--set load.mass_kg: must be a number in 0..300, got 301"
    assert error("circle", ["load.mass_kg=heavy"]) == "--set load.mass_kg: must be a number in 0..300, got 'heavy'"
    assert "run.seed: must be an integer >= 0, got 1.5" in error("circle", ["run.seed=1.5"])
    assert "trajectory.period_s: must be a number > 0 and <= 3600, got -1" in error("circle", ["trajectory.period_s=-1"])
    assert "system.supply: must be one of independent, common; got 2" in error("circle", ["system.supply=2"])
    msg = error(write(tmp_path / "t.toml", "system = 3\n"))
    assert "t.toml: system: must be a table [system], got 3" in msg
    msg = error("circle", ["bench.heartbeat_ms=60"])
    assert "bench.heartbeat_ms: must be below bench.watchdog_ms (50), got 60" in msg


def test_every_value_has_a_physical_range_checked_before_a_run():
    assert "plant.tank_gauge_Pa: must be a number in 0..5e+06, got 1e+300" in \
        error("circle", ["plant.tank_gauge_Pa=1e300"])
    assert "run.duration_s: must be a number > 0 and <= 3600, got 1e+300" in error("circle", ["run.duration_s=1e300"])
    assert "bench.frame_timeout_s: must be a number in 0.05..600, got 1e-09" in \
        error("circle", ["bench.frame_timeout_s=1e-9"])
    assert "parameter 'mbc.dp.target_Pa' must be a finite number, got nan" in \
        error("circle", ["params.mbc.dp.target_Pa=nan"])
    assert "parameter 'fluid.oil.bulk_modulus_Pa' = -1.0 is out of range: a bulk modulus" in \
        error("circle", ["params.fluid.oil.bulk_modulus_Pa=-1.0"])
    assert "'dhpms.shaft.speed_rpm' = 5000.0 is out of range: its declared range, 0 .. 2000" in \
        error("circle", ["params.dhpms.shaft.speed_rpm=5000.0"])


def test_a_fault_outside_the_run_is_refused_before_it_starts():
    sc = S.load("circle", ["run.duration_s=1", 'faults=[{kind = "valve_stuck_closed", target = "lift.PA.5", at_s = 100}]'])
    with pytest.raises(S.ScenarioError, match=r"faults\[0\]\.at_s: 100 s is not inside the run \(0 .. 1 s\)"):
        sc.run_spec()
    S.load("circle", ["run.duration_s=1", 'faults=[{kind = "valve_stuck_closed", target = "lift.PA.5", at_s = 0.5}]']
           ).run_spec()


def test_bad_faults_are_refused_and_the_hook_sees_each_with_its_path(tmp_path):
    assert "faults[0]: missing at_s" in error("circle", ['faults=[{kind = "k", target = "t"}]'])
    assert "faults[0].until_s: must be a number > at_s (2), got 1" in \
        error("circle", ['faults=[{kind = "k", target = "t", at_s = 2, until_s = 1}]'])
    seen = []

    def hook(fault, path):
        seen.append((path, fault["kind"]))
        if fault["kind"] != "known":
            raise ValueError(f"{path}.kind: unknown fault kind {fault['kind']!r}")

    f = write(tmp_path / "f.toml", '[[faults]]\nkind = "known"\ntarget = "a"\nat_s = 0\n'
                                   '[[faults]]\nkind = "nope"\ntarget = "b"\nat_s = 1\n')
    msg = error(f, validate_fault=hook)
    assert seen == [("faults[0]", "known"), ("faults[1]", "nope")]
    assert "f.toml: faults[1].kind: unknown fault kind 'nope'" in msg and isinstance(msg, str)


def test_extends_cycle_and_missing_target(tmp_path):
    write(tmp_path / "a.toml", 'extends = "b.toml"\n')
    write(tmp_path / "b.toml", 'extends = "a.toml"\n')
    msg = error(tmp_path / "a.toml")
    assert "extends: cycle" in msg and msg.count("a.toml") >= 2 and "b.toml" in msg
    msg = error(write(tmp_path / "c.toml", 'extends = "circle-fats"\n'))
    assert "c.toml: extends: no built-in scenario 'circle-fats'; built-ins: circle, circle-ccw" in msg
    assert "did you mean 'circle-fast'?" in msg
    assert "extends: no such file 'gone.toml'" in error(write(tmp_path / "d.toml", 'extends = "gone.toml"\n'))
    assert "unknown scenario 'circel'" in error("circel") and "did you mean 'circle'?" in error("circel")


def test_toml_syntax_error_names_the_file_and_line(tmp_path):
    f = write(tmp_path / "broken.toml", '[load]\nmass_kg = 100\n\n[run\nseed = 1\n')
    msg = error(f)
    assert msg.startswith(f"scenario {f}: TOML syntax error") and "line 4" in msg


def test_bad_set_syntax():
    assert error("circle", ["load.mass_kg"]) == "--set 'load.mass_kg': expected KEY=VALUE, e.g. load.mass_kg=150"
    assert "expected KEY=VALUE" in error("circle", ["=3"])
    assert "--set extends: cannot be set" in error("circle", ["extends=circle-fast"])


def test_unknown_params_key_names_it_and_what_exists(tmp_path):
    msg = error("circle", ["params.mbc.dp.tagret_Pa=1.6e6"])
    assert msg.startswith("--set params.mbc.dp.tagret_Pa: unknown parameter") and "target_Pa" in msg
    f = write(tmp_path / "p.toml", '[params]\n"mbc.dp.target_Pa" = "high"\n')
    assert "p.toml: params.mbc.dp.target_Pa: parameter 'mbc.dp.target_Pa' must be a number" in error(f)


# ------------------------------------------------------------------------------------------ output
@pytest.mark.parametrize("name", ["circle", "circle-proportional", "steps-low", "trapezoid-lift"])
def test_dumps_round_trips_through_load(name, tmp_path):
    sc = S.load(name, ["params.mbc.dp.target_Pa=1.6e6", 'description="quote \\" and ü"',
                       'faults=[{kind = "k", target = "t", at_s = 0.5, args = {level = [1, 2.5]}}]'])
    text = sc.dumps()
    again = S.load(write(tmp_path / f"{name}.toml", text))
    assert again.data == sc.data
    assert '"mbc.dp.target_Pa" = 1600000.0' in text


def test_to_dict_is_json_and_names_the_source():
    d = json.loads(json.dumps(S.load("circle-fast", ["run.seed=4"]).to_dict()))
    assert (d["name"], d["source"], d["sets"]) == ("circle-fast", "circle-fast", ["run.seed=4"])
    assert d["trajectory"]["speed"] == "fast" and d["run"]["seed"] == 4 and d["run"]["duration_s"] is None


def test_unreadable_files_are_one_line_errors(tmp_path):
    bad = tmp_path / "latin1.toml"
    bad.write_bytes(b'description = "Kr\xe4ftig"\n')
    assert "latin1.toml: not UTF-8 text (byte 17: b'\\xe4')" in error(bad)
    deep = tmp_path / "deep.toml"
    deep.write_text("x = " + "[" * 100_000 + "]" * 100_000 + "\n")
    assert "deep.toml: tables or arrays nested too deep to read" in error(deep)
    nested = tmp_path / "nested.toml"
    nested.write_text("[params]\na = " + "{b = " * 40 + "1" + "}" * 40 + "\n")
    assert "tables nested deeper than 16; no parameter is" in error(nested)

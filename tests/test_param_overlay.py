"""Parameter overlay files (machine.params.read_overlay): applied by scenarios (``params = "FILE"``), by
``hil run --params`` (scenario.load's param_files) and by campaigns (``params = [FILE...]``, ``--params``);
a mistyped key or a value out of its range is refused with the name, the closest key and the range."""

import pytest

from hil import scenario as scn
from hil.campaign import spec
from machine import params

KEY = "dhpms.losses.friction_torque_Nm"


def _write(path, text):
    path.write_text(text, encoding="utf-8")
    return path


def test_overlay_reads_dotted_keys_and_nested_tables(tmp_path):
    f = _write(tmp_path / "ov.toml", f'"{KEY}" = 0.8\n[dhpms.losses]\npressure_friction = 0.03\n')
    assert params.read_overlay(f) == {KEY: 0.8, "dhpms.losses.pressure_friction": 0.03}


def test_overlay_refuses_a_mistyped_key_naming_the_closest_and_the_allowed(tmp_path):
    f = _write(tmp_path / "bad.toml", '"dhpms.losses.friction_torqe_Nm" = 0.8\n')
    with pytest.raises(params.ParameterError) as e:
        params.read_overlay(f)
    msg = str(e.value)
    assert "bad.toml" in msg and "did you mean 'friction_torque_Nm'" in msg and "piston_leak_m3_s_Pa" in msg


def test_overlay_refuses_a_value_outside_its_declared_range(tmp_path):
    f = _write(tmp_path / "fast.toml", '"dhpms.shaft.speed_rpm" = 5000.0\n')
    with pytest.raises(params.ParameterError, match=r"out of range: its declared range, 0 \.\. 2000"):
        params.read_overlay(f)


def test_scenario_file_params_field_applies_overlays_in_order(tmp_path):
    _write(tmp_path / "a.toml", f'"{KEY}" = 0.8\n"dhpms.losses.pressure_friction" = 0.03\n')
    _write(tmp_path / "b.toml", f'"{KEY}" = 0.6\n')
    s = scn.load(_write(tmp_path / "s.toml", 'extends = "circle"\nparams = ["a.toml", "b.toml"]\n'))
    P = params.load(s.params_overrides())
    assert P["dhpms"]["losses"]["friction_torque_Nm"] == 0.6          # the later file wins
    assert P["dhpms"]["losses"]["pressure_friction"] == 0.03


def test_cli_overlay_comes_after_the_file_and_before_set(tmp_path):
    f = _write(tmp_path / "ov.toml", f'"{KEY}" = 0.8\n')
    assert scn.load("circle", param_files=[f]).data["params"][KEY] == 0.8
    assert scn.load("circle", [f"params.{KEY}=0.5"], param_files=[f]).data["params"][KEY] == 0.5


def test_scenario_overlay_error_names_the_scenario_and_the_file(tmp_path):
    _write(tmp_path / "bad.toml", '"dhpms.losses.friction_torqe_Nm" = 0.8\n')
    s = _write(tmp_path / "s.toml", 'params = "bad.toml"\n')
    with pytest.raises(scn.ScenarioError, match=r"s\.toml: params: parameter overlay .*bad\.toml.*did you mean"):
        scn.load(s)


def test_campaign_applies_its_overlay_files_to_every_run(tmp_path):
    _write(tmp_path / "ov.toml", f'"{KEY}" = 0.7\n')
    c = _write(tmp_path / "c.toml", 'scenario = "circle"\nparams_files = ["ov.toml"]\n[matrix]\n"load.mass_kg" = [0, 100]\n')
    runs = spec.load(c).runs
    assert len(runs) == 2
    assert all(scn.tomllib.loads(r.scenario_toml)["params"][KEY] == 0.7 for r in runs)
    other = _write(tmp_path / "ov2.toml", f'"{KEY}" = 0.4\n')
    runs = spec.load(c, param_files=[other]).runs
    assert all(scn.tomllib.loads(r.scenario_toml)["params"][KEY] == 0.4 for r in runs)


def test_campaign_refuses_a_bad_overlay_entry(tmp_path):
    c = _write(tmp_path / "c.toml", 'scenario = "circle"\nparams_files = [1]\n')
    with pytest.raises(spec.CampaignError, match="params_files: must be an array of overlay names"):
        spec.load(c)

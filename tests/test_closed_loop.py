"""The closed loop in one process: controllers only through the drivers, deterministic."""

import numpy as np
import pytest

from controllers.trajectory import Kinematics, Steps
from hil.lockstep import ClosedLoop, RunSpec
from machine import params

P = params.load()


@pytest.fixture(scope="module")
def circle_run():
    return ClosedLoop(RunSpec(controller="mbc_orig", supply="independent", load_kg=100.0, speed="fast",
                              hold_s=0.5), P).run()


def test_mbc_tracks_the_circle_and_the_sensors_see_the_plants_energies(circle_run):
    r = circle_run
    tr = r.tracking()
    assert tr["lift_rms_mm"] < 10.0 and tr["tilt_rms_mm"] < 10.0, tr
    e, m = r.energy, r.energy_measured
    # 7.3: E_PM from torque x speed, E_IN from line pressure x counted flow, E_OUT from chamber
    # pressures x encoder velocity: the measured chain agrees with the plant's truth
    assert m["E_PM"] == pytest.approx(e["E_PM"], rel=0.01)
    assert m["E_IN"] == pytest.approx(e["E_IN"], rel=0.02)
    assert m["E_OUT"] == pytest.approx(e["E_OUT"], rel=0.05)
    assert e["E_PM"] > e["E_IN"] > e["E_OUT"] > 0.0
    # the DHPMS follows the MBC's supply pressure references on both lines
    ref, line = r.log["p_ref"][r.log["moving"]], r.log["p_line"][r.log["moving"]]
    assert np.median(np.abs(ref - line)) < 0.5e6


def test_closed_loop_is_deterministic(circle_run):
    again = ClosedLoop(RunSpec(controller="mbc_orig", supply="independent", load_kg=100.0, speed="fast",
                               hold_s=0.5), P).run()
    assert np.array_equal(again.log["x"], circle_run.log["x"])
    assert again.energy == circle_run.energy


@pytest.mark.parametrize("actuator,offset", [(0, 0.016), (1, -0.008)])
def test_mbc_step_response_settles_inside_the_hysteresis_band(actuator, offset):
    # 7.1: 200 kg, steps towards the high-frequency test point; motion stops below 2 mm/s, i.e. within
    # 2 mm/s / Kp ~ 0.5 mm, and restarts above 4 mm/s ~ 0.95 mm: the residual error lies inside that band
    kin = Kinematics(P)
    pt = tuple(P["boom"]["test_points"]["high_frequency_m"])
    tr = Steps(kin, pt, actuator, offset, t_step=0.5, duration=3.0)
    r = ClosedLoop(RunSpec(controller="mbc_orig", load_kg=200.0, trajectory=tr, duration_s=3.0), P).run()
    e = (r.log["x_ref"] - r.log["x"])[:, actuator]
    assert abs(e[-1]) < 0.95e-3
    assert np.abs(e[-500:]).max() < 0.95e-3                 # settled: no sustained oscillation
    assert np.abs(e[600:]).max() <= abs(offset) * 1.1       # no large overshoot


def test_a_run_is_recorded_to_mcap_and_summarised(circle_run, tmp_path):
    from hil.lockstep import summary, write_recording
    from recordings.reader import Reader

    write_recording(circle_run, tmp_path / "run.mcap")
    rd = Reader(tmp_path / "run.mcap")
    assert rd.complete
    arr = rd.to_arrays("/loop")
    assert np.array_equal(arr["x"], circle_run.log["x"]) and np.array_equal(arr["p_ref"], circle_run.log["p_ref"])
    assert np.array_equal(arr["_publish_time_ns"], np.round(circle_run.t * 1e9).astype(np.int64))
    s = summary(circle_run)
    for key in ("energy_kJ", "energy_measured_kJ", "losses_kJ", "tracking", "modes", "pressure_MPa", "cavitation_s",
                "timing", "scenario"):
        assert key in s
    assert s["energy_kJ"]["E_PM"] == pytest.approx(circle_run.energy["E_PM"] / 1e3)
    assert sum(s["modes"]["lift"].values()) == pytest.approx(s["timing"]["sim_s"], rel=1e-6)

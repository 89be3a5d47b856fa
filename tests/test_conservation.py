"""Mass and energy over whole runs with every part active, and determinism."""

import numpy as np
import pytest

from plant_rt.exercise import Exercise
from plant_rt.plant import Plant, PlantConfig

BALANCE_TOL = 5e-4          # of E_PM: the energy balance closes to within 0.05 % (README, "The plant in one page")


def exercised(valves="dvs", supply="independent", periods=1500, **kw):
    p = Plant(PlantConfig(valves=valves, supply=supply, line_gauge_Pa=8e6, **kw))
    ex = Exercise(p)
    p.oil_at_start = p.oil_volume()
    if valves == "proportional":
        for k in range(periods):
            p.inputs.spool_command = [np.sin(2 * np.pi * p.t / 1.5), -np.sin(2 * np.pi * p.t / 1.1)]
            ex.step()
    else:
        for _ in range(periods):
            ex.step()
    return p


def balance(p):
    e, st = p.energy(), p.stored_energy()
    stored = sum(st.values()) - sum(p.initial_stored.values())
    losses = sum(e["losses"].values())
    residual = e["E_PM"] - e["E_tank"] - e["E_load_change"] - stored - losses
    return residual, e, losses


@pytest.mark.parametrize("valves,supply", [("dvs", "independent"), ("dvs", "common"),
                                           ("proportional", "independent"), ("proportional", "common")])
def test_energy_balance_closes_and_oil_is_conserved(valves, supply):
    p = exercised(valves, supply)
    oil0 = p.oil_at_start
    residual, e, losses = balance(p)
    # every part was active: DHPMS pumping and motoring, valves throttling, cylinders moving
    assert e["E_PM"] > 1e3 and losses > 1e3
    assert e["losses"]["dhpms_valves_A"] > 0 and e["losses"]["lift_friction"] > 0
    assert abs(e["E_OUT"]).sum() > 0
    assert abs(residual) < BALANCE_TOL * e["E_PM"], f"residual {residual:.2f} J of E_PM {e['E_PM']:.0f} J"
    assert p.oil_volume() == pytest.approx(oil0, rel=1e-12, abs=1e-15)


def test_two_runs_are_bit_identical():
    a = exercised(periods=700)
    b = exercised(periods=700)
    assert np.array_equal(a.s, b.s)


def test_load_change_takes_its_energy_away():
    p = Plant(PlantConfig(load_kg=200.0, line_gauge_Pa=8e6))
    ex = Exercise(p)
    for _ in range(300):
        ex.step()
    p.set_load(50.0)
    for _ in range(300):
        ex.step()
    residual, e, _ = balance(p)
    assert e["E_load_change"] != 0.0
    assert abs(residual) < BALANCE_TOL * e["E_PM"]

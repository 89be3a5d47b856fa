"""Creep of the loaded lift in the board's safe state, computed by hand from the leakage the model has.

After a watchdog trip (``MockIOBoard.safe_state``: every DVS valve closed, spools centred, DHPMS to tank) a
chamber's oil W (reference volume, plant_rt/fluid.py) changes only by the flows that still reach it:

    dW/dt = Q_leak_in - Q_leak_out,   W = (V + k p)(1 + p/B),   V_B = V_dead + A_B (stroke - x)

so with dV_B/dt = -A_B v the lift's creep is v = (Q_out - Q_in + C dp/dt) / (A_B (1 + p/B)), C = dW/dp.

* DVS: the on/off valves are normally closed KSDER seat valves (thesis 4.2; machine/data/dvs.toml [check]: they
  block both ways, no anti-cavitation checks) and Appendix B gives flow parameters of open valves only. A
  closed valve (opening 0) has no flow in plant_rt/kernel.py, and the cylinders have no internal or external
  leakage: Q = 0, so the trapped oil holds the load and the steady creep is zero. Whatever moves after a trip
  is the boom ringing on its oil springs, damped by eq. 6 friction, and it dies out.
* Proportional valves: the spool's laminar land leakage (machine/data/proportional.toml spool.leak_m3_s_Pa;
  the "some leakage" of thesis 7.1): Q_in = g (p_s - p), Q_out = g (p - p_T) per chamber, so the rod side of
  the pulling lift empties at g (2 p_B - p_s - p_T) and the lift extends at that flow over A_B.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from machine import layout as L
from machine import params
from plant_rt.board import MockIOBoard
from plant_rt.plant import Plant, PlantConfig

P = params.load()
CY = P["cylinders"]["common"]
A_A = math.pi / 4.0 * CY["bore_m"] ** 2
A_B = A_A - math.pi / 4.0 * CY["rod_m"] ** 2
B_OIL = P["fluid"]["oil"]["bulk_modulus_Pa"]
K_HOSE = CY["hose_volume_m3"] * (1.0 / CY["hose_bulk_modulus_Pa"] - 1.0 / B_OIL)
P_T = P["supply"]["tank"]["gauge_Pa"]
LIFT_VALVES = slice(L.S_DV_Y, L.S_DV_Y + 24)            # lift's PA, AT, PB, BT DFCUs, 6 valves each
LIFT_OIL = slice(L.S_W_CYL, L.S_W_CYL + 2)              # lift A and B chamber oil


def tripped(valves: str, load_kg: float):
    plant = Plant(PlantConfig(valves=valves, load_kg=load_kg), P)   # at rest, holding the load (circle start)
    board = MockIOBoard(plant)
    board.safe_state()
    return plant, board


def rod_side_compliance(x: float, p: float) -> float:
    """dW/dp of the lift's B chamber (plant_rt/fluid.oil_for_pressure with V_B at piston position x)."""
    v = CY["dead_volume_m3"] + CY["hose_volume_m3"] + A_B * (P["cylinders"]["lift"]["stroke_m"] - x)
    return K_HOSE * (1.0 + p / B_OIL) + (v + K_HOSE * p) / B_OIL


@pytest.mark.parametrize("load_kg", [200.0, 300.0])
def test_closed_dvs_valves_hold_the_loaded_lift_without_creep(load_kg):
    plant, board = tripped("dvs", load_kg)
    c0, w0 = plant.cylinders(), plant.s[LIFT_OIL].copy()
    assert c0["pB"][0] > 10e6                                 # the rod side carries the load
    for _ in range(2000):
        board.step()
    c1 = plant.cylinders()
    assert plant.s[LIFT_VALVES].max() == 0.0
    # no leakage path: the trapped oil is conserved, so neither pressure nor position moves. A leak of only
    # 1e-15 m^3/(s Pa) per closed valve (12 on the rod side) would move it 2 s x 12 x 1e-15 x p_B / A_B > 0.1 mm
    np.testing.assert_allclose(plant.s[LIFT_OIL], w0, rtol=0.0, atol=1e-15)
    assert abs(c1["x"][0] - c0["x"][0]) < 1e-6
    assert abs(c1["pB"][0] - c0["pB"][0]) < 1e3


def test_after_a_trip_from_the_circle_the_lift_rings_down_instead_of_creeping():
    from hil.lockstep import ClosedLoop, RunSpec

    loop = ClosedLoop(RunSpec(controller="mbc_orig", load_kg=200.0, speed="medium"), P)
    stack, plant, board = loop.stack, loop.plant, loop.board
    for k in range(int(round(4.0 / plant.io_period))):       # into the circle, both cylinders moving
        stack.period(k)
        board.step()
        board.commit()
    assert abs(plant.cylinders()["v"][1]) > 0.02
    board.safe_state()
    w_closed = None
    v = []
    for _ in range(3000):
        board.step()
        if w_closed is None and plant.s[LIFT_VALVES].max() == 0.0:
            w_closed = plant.s[LIFT_OIL].copy()
        v.append(plant.cylinders()["v"][0])
    c = plant.cylinders()
    assert w_closed is not None and c["pB"][0] > 6e6       # the weight on the rod side, less what friction holds
    # from the moment its valves are shut, the lift's oil is conserved: nothing leaks ...
    np.testing.assert_allclose(plant.s[LIFT_OIL], w_closed, rtol=0.0, atol=1e-15)
    # ... so the motion after the trip is the boom ringing down, not a creep: the last 0.5 s average (the boom
    # still settling on its oil springs against the viscous friction, ~0.02 mm/s) is far below the ~2 mm/s a
    # leak at 12 MPa would give
    assert abs(np.mean(v[-500:])) < 1e-4


@pytest.mark.parametrize("load_kg", [200.0, 300.0])
def test_proportional_spool_leakage_creep_matches_the_hand_computation(load_kg):
    plant, board = tripped("proportional", load_kg)
    for _ in range(2000):                                     # let the valve dynamics and ringing settle
        board.step()
    c0, t0 = plant.cylinders(), plant.t
    p_b, p_s = [], []
    for _ in range(1000):
        board.step()
        p_b.append(plant.cylinders()["pB"][0])
        p_s.append(plant.state.p_line[0])
    c1 = plant.cylinders()
    dt = plant.t - t0
    v_sim = (c1["x"][0] - c0["x"][0]) / dt
    pb, ps = float(np.mean(p_b)), float(np.mean(p_s))
    assert pb > 9e6 and v_sim > 0.0                           # the pulling lift extends
    g = P["proportional"]["spool"]["leak_m3_s_Pa"]
    q_net = g * (pb - P_T) - g * (ps - pb)                    # out to tank minus in from the line
    dpdt = (c1["pB"][0] - c0["pB"][0]) / dt
    x = 0.5 * (c0["x"][0] + c1["x"][0])
    v_hand = (q_net + rod_side_compliance(x, pb) * dpdt) / (A_B * (1.0 + pb / B_OIL))
    assert v_sim == pytest.approx(v_hand, rel=0.01)
    # the plain estimate leak flow / area is within several percent (the compressibility terms are small; the rod
    # side's pressure still settles under the load-dependent friction, cylinders.toml)
    assert v_sim == pytest.approx(q_net / A_B, rel=0.08)

"""Proportional valves with hydro-mechanical pressure compensators (sections 4.3, 5.2, 7.2)."""

import math

import pytest
from scipy.optimize import brentq

from machine import boom, params
from machine import layout as L
from plant_rt.plant import Plant, PlantConfig
from tests.test_cylinder import AA, hold_line

P = params.load()
SP, CP = P["proportional"]["spool"], P["proportional"]["compensator"]
RHO = P["fluid"]["oil"]["density_kg_m3"]


def run(spool_lift, ps, load_kg=100.0, periods=2000):
    p = Plant(PlantConfig(valves="proportional", load_kg=load_kg))
    p.set_pose(*boom.joints_from_cylinders(p.geometry, 0.40, 0.35))   # mid-stroke
    for _ in range(periods):
        p.inputs.spool_command = [spool_lift, 0.0]
        p.step()
        hold_line(p, 0, ps)
        hold_line(p, 1, ps)
    return p


def notch_dp(dp_total, kv_in):
    """Steady meter-in notch dp of the pre-compensator: its spool balance z = 1 - (dp_n - dp_set)/band and the
    series orifices dp_n = dp_total kc^2 / (kc^2 + kv^2), kc = z kc_max, solved together."""
    kc_max = SP["discharge_coefficient"] * CP["area_max_m2"] * math.sqrt(2 / RHO)

    def err(dpn):
        z = min(1.0, max(0.0, 1 - (dpn - CP["dp_set_Pa"]) / CP["dp_band_Pa"]))
        kc = z * kc_max
        return dp_total * kc ** 2 / (kc ** 2 + kv_in ** 2) - dpn
    return brentq(err, 1.0, dp_total)


def restrictive_direction(load_kg):
    """+1 if the lift's load resists extension at the mid-stroke pose (it pushes), -1 if it pulls."""
    p = Plant(PlantConfig(valves="proportional", load_kg=load_kg))
    p.set_pose(*boom.joints_from_cylinders(p.geometry, 0.40, 0.35))
    return 1.0 if boom.static_cylinder_forces(P, p.s[L.S_Q], p.s[L.S_Q + 1], load_kg)[0] > 0 else -1.0


@pytest.mark.parametrize("ps,load", [(8e6, 100.0), (12e6, 100.0), (12e6, 250.0)])
def test_compensator_makes_the_flow_load_and_supply_independent(ps, load):
    sign = restrictive_direction(load)
    spool = 0.6
    p = run(sign * spool, ps, load_kg=load)
    c = p.cylinders()
    p_in = c["pA"][0] if sign > 0 else c["pB"][0]
    area_in = AA if sign > 0 else AA - math.pi / 4 * 0.036 ** 2
    # meter-in P->A (or P->B): Q = Cd A(s) sqrt(2 dp_n / rho), A(s) from the spool law, dp_n from the compensator
    u = (spool - SP["overlap"]) / (1 - SP["overlap"])
    area = SP["area_PA_m2" if sign > 0 else "area_PB_m2"]
    kv_in = SP["discharge_coefficient"] * area * u ** SP["shape"] * math.sqrt(2 / RHO)
    dpn = notch_dp(ps - p_in, kv_in)
    assert CP["dp_set_Pa"] <= dpn <= CP["dp_set_Pa"] + CP["dp_band_Pa"]
    leak = SP["leak_m3_s_Pa"] * (ps - p_in)
    v_expected = (kv_in * math.sqrt(dpn) + leak) / area_in
    v = sign * c["v"][0]
    assert v == pytest.approx(v_expected, rel=0.02), f"v {v * 1e3:.2f} vs {v_expected * 1e3:.2f} mm/s"
    assert 0.0 < p.s[L.S_COMP] < 1.0                                   # compensator throttling
    assert p.energy()["losses"]["lift_compensator"] > 0.0
    # load independence: within the compensator band of the flow at dp_set
    v_set = kv_in * math.sqrt(CP["dp_set_Pa"]) / area_in
    v_notch = v - leak / area_in                                         # the land leakage comes on top
    assert v_set <= v_notch * (1 + 1e-3) <= v_set * math.sqrt(1 + CP["dp_band_Pa"] / CP["dp_set_Pa"]) * 1.01


def test_closed_spool_leaks_a_little():
    p = run(0.0, 10e6, periods=500)
    assert abs(p.cylinders()["v"][0]) < 1e-3


def test_anti_cavitation_feeds_a_chamber_from_the_return_line():
    # the tilt moves with its load (overrunning) with the spool wide open on a low supply pressure: the
    # inflow side cannot follow and the make-up check valve opens
    p = Plant(PlantConfig(valves="proportional", load_kg=300.0))
    p.set_pose(*boom.joints_from_cylinders(p.geometry, 0.5, 0.35))
    f_tilt = boom.static_cylinder_forces(P, p.s[L.S_Q], p.s[L.S_Q + 1], 300.0)[1]
    direction = -1.0 if f_tilt > 0 else 1.0           # compression load: retracting overruns; tension: extending
    inflow = 3 if direction < 0 else 2                # chamber fed when retracting: B; extending: A
    for _ in range(400):
        p.inputs.spool_command = [0.0, direction]
        p.step()
        hold_line(p, 0, 1.5e6)
        hold_line(p, 1, 1.5e6)
    c = p.cylinders()
    assert c["v"][1] * direction > 0.02                                  # the load drives it
    assert p.s[L.S_P_CYL + inflow] >= P["fluid"]["ambient"]["p_vapour_abs_Pa"] - P["fluid"]["ambient"]["p_atm_Pa"]
    assert p.energy()["losses"]["anti_cavitation"] > 0.0                 # make-up flow from the return line

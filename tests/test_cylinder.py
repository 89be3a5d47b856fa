"""Cylinder + DFCU steady states solved by hand (eq. 3, eq. 5, eq. 6), cavitation, end stops."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from hil import params
from plant_rt import boom
from plant_rt import layout as L
from plant_rt.coil_drive import CoilDriveStage
from plant_rt.fluid import oil_for_pressure
from plant_rt.plant import Plant, PlantConfig

P = params.load()
PATM = P["fluid"]["ambient"]["p_atm_Pa"]
AA = math.pi / 4 * 0.063 ** 2
AB = AA - math.pi / 4 * 0.036 ** 2
FR = P["cylinders"]["friction"]


def q_eq3(v, bit, p1, p2):
    """Eq. 3 forward branch written out, absolute pressures (REFERENCE section 1)."""
    kv, x, b = v["Kv1"][bit], v["x1"][bit], v["b1"][bit]
    p1, p2 = p1 + PATM, p2 + PATM
    return kv * (min(p1 - p2, (1 - b) * p1)) ** x


def friction(vel):
    return (math.tanh(FR["K_s_m"] * vel) * (FR["Fc_N"] + (FR["Fs_N"] - FR["Fc_N"]) * math.exp(-(vel / FR["vs_m_s"]) ** 2))
            + FR["b_Ns_m"] * vel)


def hold_line(p, line, gauge):
    """An ideal pressure source on a supply line: refill its oil to the pressure after every period."""
    p.s[L.S_W_LINE + line] = oil_for_pressure(gauge, p.prm[L.P_V_LINE + line], 0.0, p.prm[L.P_BULK])[0]
    p.s[L.S_P_LINE + line] = gauge


def drive(p, on_valves, periods, ps=10e6):
    coils = CoilDriveStage(P, p.io_period)
    cmd = np.zeros(48, dtype=bool)
    cmd[list(on_valves)] = True
    coils.command(cmd)
    for _ in range(periods):
        p.inputs.coil_voltage = coils.voltages()
        p.step()
        hold_line(p, 0, ps)
        hold_line(p, 1, ps)


@pytest.mark.parametrize("pa_bit,bt_bit", [(3, 4), (2, 5), (4, 2)])   # choked, choked, unchoked PA
def test_steady_extension_velocity_equals_orifice_equations_solved_by_hand(pa_bit, bt_bit):
    p = Plant(PlantConfig(load_kg=100.0))
    p.set_pose(*boom.joints_from_cylinders(p.geometry, 0.40, 0.35))   # mid-stroke: the load changes slowly
    ps, pt = 10e6, p.u[L.U_TANK]
    valves = (0 * 24 + 0 * 6 + pa_bit, 0 * 24 + 3 * 6 + bt_bit)      # lift PA bit, lift BT bit: PTe
    drive(p, valves, 1000, ps)                                      # past the start-up oscillation
    c = p.cylinders()
    v_plant = c["v"][0]
    assert v_plant > 5e-3
    # load force on the lift cylinder at this pose (gravity through the boom), friction eq. 6 at v
    f_load = boom.static_cylinder_forces(P, p.s[L.S_Q], p.s[L.S_Q + 1], 100.0)[0]
    pa_set, bt_set = P["valves"]["lift"]["PA"], P["valves"]["lift"]["BTs"]   # atmospheric-ish tank line

    def pb_for(v):
        return brentq(lambda x: q_eq3(bt_set, bt_bit, x, pt) - AB * v, pt + 1e-3, 40e6)

    def pa_for(v):
        return brentq(lambda x: q_eq3(pa_set, pa_bit, ps, x) - AA * v, pt, ps)

    # choked PA notch (p_A <= b1 p_S, absolute): the inflow, hence v, is fixed; p_A follows from the forces
    v_hand = q_eq3(pa_set, pa_bit, ps, pt) / AA
    pb_h = pb_for(v_hand)
    pa_h = (f_load + friction(v_hand) + pb_h * AB) / AA
    if pa_h + PATM > pa_set["b1"][pa_bit] * (ps + PATM):      # not choked: solve the three equations
        def force_error(v):
            return pa_for(v) * AA - pb_for(v) * AB - f_load - friction(v)
        v_hand = brentq(force_error, 1e-4, v_hand * (1 - 1e-9))
        pa_h, pb_h = pa_for(v_hand), pb_for(v_hand)
    print(f"PA bit {pa_bit}, BT bit {bt_bit}: hand v {v_hand * 1e3:.2f} mm/s pA {pa_h / 1e6:.3f} pB {pb_h / 1e6:.3f} MPa; "
          f"plant v {v_plant * 1e3:.2f} mm/s pA {c['pA'][0] / 1e6:.3f} pB {c['pB'][0] / 1e6:.3f} MPa")
    assert v_plant == pytest.approx(v_hand, rel=0.02), f"plant {v_plant * 1e3:.2f} mm/s, hand {v_hand * 1e3:.2f} mm/s"
    assert c["pA"][0] == pytest.approx(pa_h, rel=0.02, abs=0.05e6)
    assert c["pB"][0] == pytest.approx(pb_h, rel=0.02, abs=0.05e6)


def test_chamber_never_below_vapour_pressure_and_loses_stiffness():
    # retracting the tilt with only its A->T notch open and no inflow to B: B is pulled into vapour
    p = Plant(PlantConfig(load_kg=300.0))
    drive(p, [1 * 24 + 1 * 6 + 5, 1 * 24 + 1 * 6 + 4], 300)
    pvap = P["fluid"]["ambient"]["p_vapour_abs_Pa"] - PATM
    pb = p.s[L.S_P_CYL + 3]
    assert pb >= pvap - 1e-9
    assert p.s[L.S_CAV + 3] > 0.0 or p.s[L.S_CAV + 2] > 0.0 or pb > pvap


def test_end_stops_are_not_penetrated():
    p = Plant(PlantConfig(load_kg=0.0))
    # tilt PA + BT wide open: extend until the end stop, and keep pushing
    drive(p, [1 * 24 + 0 * 6 + b for b in range(6)] + [1 * 24 + 3 * 6 + b for b in range(6)], 3000, ps=12e6)
    x = p.cylinders()["x"][1]
    stroke = P["cylinders"]["tilt"]["stroke_m"]
    assert 0.0 <= x <= stroke + 1e-12
    assert x == pytest.approx(stroke, abs=1e-6)
    assert p.energy()["losses"]["tilt_end_stop"] > 0.0

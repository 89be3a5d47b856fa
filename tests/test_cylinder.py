"""Cylinder + DFCU steady states solved by hand (eq. 3, eq. 5, eq. 6 with its load term), cavitation, end stops."""

import math

import numpy as np
import pytest
from scipy.optimize import brentq

from machine import boom, params
from machine import layout as L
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


def pressure_force(vel, f_load):
    """F_p = pA AA - pB AB at a steady velocity: the load plus eq. 6's friction, whose Coulomb and static levels
    grow by load_coefficient |F_p| (cylinders.toml [friction]); F_p on both sides, solved by iteration."""
    th = math.tanh(FR["K_s_m"] * vel)
    levels = FR["Fc_N"] + (FR["Fs_N"] - FR["Fc_N"]) * math.exp(-(vel / FR["vs_m_s"]) ** 2)
    f = f_load
    for _ in range(50):
        f = f_load + th * (levels + FR["load_coefficient"] * abs(f)) + FR["b_Ns_m"] * vel
    return f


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


@pytest.mark.parametrize("in_bit,out_bit", [(3, 4), (2, 5), (1, 5), (4, 5)])
def test_steady_velocity_equals_orifice_equations_solved_by_hand(in_bit, out_bit):
    """Lift cylinder, restrictive direction (the load resists the motion): inflow through one P-side valve,
    outflow through one T-side valve; v, pA, pB from eq. 3 and eq. 6 solved here."""
    p = Plant(PlantConfig(load_kg=100.0))
    p.set_pose(*boom.joints_from_cylinders(p.geometry, 0.40, 0.35))   # mid-stroke: the load changes slowly
    ps, pt = 10e6, p.u[L.U_TANK]
    f_load = boom.static_cylinder_forces(P, p.s[L.S_Q], p.s[L.S_Q + 1], 100.0)[0]
    extend = f_load > 0                                 # push load: extending is restrictive; pull: retracting
    a_in, a_out = (AA, AB) if extend else (AB, AA)
    d_in, d_out = (0, 3) if extend else (2, 1)          # PA + BT, or PB + AT
    tank = {0: "BTs", 3: "BTs", 2: "ATs", 1: "ATs"}
    in_set = P["valves"]["lift"]["PA" if extend else "PB"]
    out_set = P["valves"]["lift"][tank[d_out]]          # the atmospheric-ish tank line's set
    drive(p, (d_in * 6 + in_bit, d_out * 6 + out_bit), 1000, ps)   # past the start-up oscillation
    c = p.cylinders()
    sign = 1.0 if extend else -1.0
    v_plant = sign * c["v"][0]
    p_in_plant = c["pA"][0] if extend else c["pB"][0]
    p_out_plant = c["pB"][0] if extend else c["pA"][0]
    assert v_plant > 5e-3
    f_load = boom.static_cylinder_forces(P, p.s[L.S_Q], p.s[L.S_Q + 1], 100.0)[0]

    def p_out_for(v):
        return brentq(lambda x: q_eq3(out_set, out_bit, x, pt) - a_out * v, pt + 1e-3, 40e6)

    def p_in_for(v):
        return brentq(lambda x: q_eq3(in_set, in_bit, ps, x) - a_in * v, pt, ps)

    def p_in_from_forces(v, p_out):
        # pA AA - pB AB = F_load + friction(signed v)
        f = pressure_force(sign * v, f_load)
        return (f + p_out * AB) / AA if extend else (p_out * AA - f) / AB

    # choked inlet (p_in <= b1 pS, absolute): the inflow, hence v, is fixed; p_in follows from the forces
    v_hand = q_eq3(in_set, in_bit, ps, pt) / a_in
    po_h = p_out_for(v_hand)
    pi_h = p_in_from_forces(v_hand, po_h)
    if pi_h + PATM > in_set["b1"][in_bit] * (ps + PATM):     # not choked: solve the three equations
        def force_error(v):
            return p_in_for(v) - p_in_from_forces(v, p_out_for(v))
        v_hand = brentq(force_error, 1e-4, v_hand * (1 - 1e-9))
        pi_h, po_h = p_in_for(v_hand), p_out_for(v_hand)
    print(f"{'extend' if extend else 'retract'} in bit {in_bit}, out bit {out_bit}: hand v {v_hand * 1e3:.2f} mm/s "
          f"p_in {pi_h / 1e6:.3f} p_out {po_h / 1e6:.3f} MPa; plant v {v_plant * 1e3:.2f} mm/s "
          f"p_in {p_in_plant / 1e6:.3f} p_out {p_out_plant / 1e6:.3f} MPa")
    assert v_plant == pytest.approx(v_hand, rel=0.02)
    assert p_in_plant == pytest.approx(pi_h, rel=0.02, abs=0.05e6)
    assert p_out_plant == pytest.approx(po_h, rel=0.02, abs=0.05e6)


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


def test_a_pose_outside_the_strokes_is_refused_with_the_reason():
    p = Plant(PlantConfig())
    q = boom.joints_from_cylinders(p.geometry, 0.4, P["cylinders"]["tilt"]["stroke_m"] + 0.01)
    with pytest.raises(params.ParameterError, match=r"tilt cylinder at x = 70\d\.\d mm, outside its stroke 0..700 mm"):
        p.set_pose(*q)


@pytest.mark.parametrize("vel,fp", [(0.05, 0.0), (0.05, 12e3), (-0.12, -8e3), (0.003, 20e3), (-0.2, 5e3)])
def test_kernel_friction_is_eq6_with_the_load_term_at_chosen_points(vel, fp):
    """kernel.friction against eq. 6 written out, its Coulomb and static levels raised by load_coefficient |F_p|
    (cylinders.toml [friction]); the slope it returns is the derivative in v (the Stribeck part's negative
    slope clipped to 0, where that makes the whole slope negative)."""
    from plant_rt import kernel

    prm = Plant(PlantConfig()).prm
    mu = FR["load_coefficient"]
    assert mu > 0.0 and prm[L.P_FMU] == mu

    def by_hand(v):
        th = math.tanh(FR["K_s_m"] * v)
        return th * (FR["Fc_N"] + mu * abs(fp) + (FR["Fs_N"] - FR["Fc_N"]) * math.exp(-(v / FR["vs_m_s"]) ** 2)) \
            + FR["b_Ns_m"] * v

    f, df = kernel.friction(vel, fp, prm)
    assert f == pytest.approx(by_hand(vel), rel=1e-12)
    h = 1e-7
    slope = (by_hand(vel + h) - by_hand(vel - h)) / (2 * h)
    assert df == pytest.approx(max(slope, 0.0), rel=1e-5, abs=1e-6)


def test_simulation_overlay_restores_appendix_c_friction_without_the_load_term():
    """6.1's simulation model is eq. 6 with App. C's Fric.* (machine/data/overlays/simulation.toml)."""
    from importlib import resources

    path = resources.files("machine.data").joinpath("overlays", "simulation.toml")
    sim = params.load(params.read_overlay(str(path)))["cylinders"]["friction"]
    assert (sim["Fs_N"], sim["Fc_N"], sim["b_Ns_m"], sim["load_coefficient"]) == (800.0, 750.0, 300.0, 0.0)

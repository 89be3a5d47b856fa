"""DHPMS controller (section 5.5, eq. 4, Table 4) on the plant: pumping, motoring, transforming."""

import math

import numpy as np
import pytest

from controllers.dhpms import COMBINATIONS, DHPMSController
from machine import layout as L
from machine import params
from plant_rt.plant import Plant, PlantConfig

P = params.load()
V_DISP = math.pi / 4 * 0.02 ** 2 * 0.016
C_H = P["supply"]["lines"]["volume_m3"] / P["fluid"]["oil"]["bulk_modulus_Pa"]
STROKE_DP = V_DISP / C_H                       # 0.76 MPa: one stroke into a line


def run(refs, p0=(8.9e6, 6.0e6), periods=600, leak=(0.0, 0.0), change_at=150, common=False):
    p = Plant(PlantConfig(supply="common" if common else "independent", line_gauge_Pa=p0[0], dhpms_losses=False))
    if not common:
        p.s[L.S_P_LINE + 1] = p0[1]
        from plant_rt.fluid import oil_for_pressure
        p.s[L.S_W_LINE + 1] = oil_for_pressure(p0[1], p.prm[L.P_V_LINE + 1], 0.0, p.prm[L.P_BULK])[0]
    p.inputs.line_leak = list(leak)
    ctl = DHPMSController(P, common_supply=common)
    ref = np.array(p0, float)
    trace = []
    for k in range(periods):
        if k == change_at:
            ref = np.array(refs, float)
        s = p.s
        if ctl.update(s[L.S_THETA], s[L.S_OMEGA], s[L.S_P_LINE:L.S_P_LINE + 2], ref, np.zeros(2), p.u[L.U_TANK]):
            p.inputs.dhpms_mode, p.inputs.dhpms_on_angle, p.inputs.dhpms_off_angle = ctl.cmd.mode, ctl.cmd.on, ctl.cmd.off
        p.step()
        trace.append(s[L.S_P_LINE:L.S_P_LINE + 2].copy())
    return np.array(trace), p, ctl


def test_table4_has_seven_combinations_without_pumping_and_sucking_one_line():
    assert len(COMBINATIONS) == 7
    assert all(not (pump == suck and pump != 2) for pump, suck in COMBINATIONS)


@pytest.mark.parametrize("refs", [(4.1e6, 6.0e6), (12.0e6, 3.0e6), (10.0e6, 9.0e6)])
def test_reference_steps_settle_within_half_a_stroke_without_overshoot(refs):
    tr, p, _ = run(refs)
    after = tr[150:]
    final = tr[-100:]
    for line in range(2):
        target, start = refs[line], (8.9e6, 6.0e6)[line]
        assert np.abs(final[:, line] - target).max() <= 0.5 * STROKE_DP + 0.05e6
        lo, hi = min(target, start), max(target, start)
        assert after[:, line].min() >= lo - 0.5 * STROKE_DP - 0.05e6, "undershoot"
        assert after[:, line].max() <= hi + 0.5 * STROKE_DP + 0.05e6, "overshoot"


def test_holds_a_line_against_a_consumer():
    # a consumer draws 7.2 l/min from line B at 6 MPa: the controller keeps pumping into B, within a stroke
    tr, p, ctl = run((6e6, 6e6), p0=(6e6, 6e6), periods=800, leak=(0.0, 1.2e-4 / 6e6), change_at=0)
    final = tr[-300:]
    assert np.abs(final[:, 1] - 6e6).max() < STROKE_DP
    assert p.energy()["E_IN"][1] > 0.0                  # energy delivered into line B
    assert ctl.decisions > 50


def test_common_supply_holds_the_joined_lines():
    tr, p, ctl = run((7e6, 7e6), p0=(4e6, 4e6), common=True, periods=500, leak=(1e-4 / 7e6, 0.0))
    # half a stroke on twice the capacitance, and the consumer the controller does not know, which drains
    # the line over the decision lead (taken before the dead centre for the pre-compression angles)
    unknown = 1e-4 * ctl.decision_lead / (1000 * math.pi / 30) / (2 * C_H)
    assert np.abs(tr[-100:, 0] - 7e6).max() <= 0.5 * STROKE_DP * 0.5 + unknown + 0.1e6
    assert np.array_equal(tr[:, 0], tr[:, 1])


def motoring(release: bool, revolutions: int = 5, p_line: float = 10e6):
    """Every piston motoring from line A (held at p_line by a large volume) to the tank; the DHPMS valve
    loss accounts [J] over ``revolutions`` after two revolutions of settling, and the plant."""
    from plant_rt.fluid import oil_for_pressure
    p = Plant(PlantConfig(line_gauge_Pa=p_line, dhpms_losses=False))
    p.prm[L.P_V_LINE] = 1e3 * P["supply"]["lines"]["volume_m3"]
    p.s[L.S_W_LINE] = oil_for_pressure(p_line, p.prm[L.P_V_LINE], 0.0, p.prm[L.P_BULK])[0]
    ctl = DHPMSController(P, common_supply=False)
    ctl.pressure_release = release
    # the ports of a passage without release at least the valve movement (3 deg) + 1 deg apart: no cross-flow
    ctl.min_gap = max(ctl.min_gap, p.prm[L.P_DH_MOVE] * p.s[L.S_OMEGA] + math.radians(1.0))
    ref = np.array([0.5 * p_line, p_line])                 # A far above its reference: motor from it
    per_rev = round(60.0 / P["dhpms"]["shaft"]["speed_rpm"] / p.io_period)
    start = None
    for k in range((2 + revolutions) * per_rev):
        if k == 2 * per_rev:
            start = p.energy()["losses"]
        s = p.s
        if ctl.update(s[L.S_THETA], s[L.S_OMEGA], s[L.S_P_LINE:L.S_P_LINE + 2], ref, np.zeros(2), p.u[L.U_TANK]):
            p.inputs.dhpms_mode, p.inputs.dhpms_on_angle, p.inputs.dhpms_off_angle = ctl.cmd.mode, ctl.cmd.on, ctl.cmd.off
        p.step()
    end = p.energy()["losses"]
    assert ctl.last_modes == (2, 0)                        # pumping to T, suction from A
    return {k: end[k] - start[k] for k in ("dhpms_valves_A", "dhpms_valves_T", "dhpms_valves_B")}, p


def test_pressure_release_saves_the_compressed_oil_of_a_motoring_stroke():
    # Motoring from A: a chamber fills from A (TDC -> BDC) and empties to the tank (BDC -> TDC). Without
    # release the tank valve opens at BDC on V0 + V_disp of oil at p_A, and the A valve at TDC on V0 of oil
    # at p_T: each throttles the oil's compression energy V dp^2 / (2 B), booked at that port. With
    # release the A valve closes before BDC and the T valve before TDC, and the piston does the change.
    n_rev = 5
    plain, plant = motoring(False, n_rev)
    released, _ = motoring(True, n_rev)
    bulk = P["fluid"]["oil"]["bulk_modulus_Pa"]
    dp = 10e6 - plant.u[L.U_TANK]
    v0 = P["dhpms"]["pistons"]["dead_volume_m3"]
    per_piston_rev = {"dhpms_valves_T": (v0 + V_DISP) * dp ** 2 / (2 * bulk), "dhpms_valves_A": v0 * dp ** 2 / (2 * bulk)}
    for place, e in per_piston_rev.items():
        saved = plain[place] - released[place]
        expected = 6 * n_rev * e                            # 35 J at T and 28 J at A for 9.7 MPa
        assert saved == pytest.approx(expected, rel=0.08), place
    assert plain["dhpms_valves_B"] == released["dhpms_valves_B"] == 0.0

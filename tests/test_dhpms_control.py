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
    tr, p, _ = run((7e6, 7e6), p0=(4e6, 4e6), common=True, periods=500, leak=(1e-4 / 7e6, 0.0))
    assert np.abs(tr[-100:, 0] - 7e6).max() <= 0.5 * STROKE_DP * 0.5 + 0.1e6    # twice the capacitance
    assert np.array_equal(tr[:, 0], tr[:, 1])

"""DHPMS physics (thesis 4.1, 5.5, 6.1.3, eq. 8, App. C): expectations computed here from the geometry."""

import math

import numpy as np
import pytest

from machine import layout as L
from machine import params
from plant_rt.exercise import dhpms_windows
from plant_rt.plant import Plant, PlantConfig

P = params.load()
PIS = P["dhpms"]["pistons"]
V_DISP = math.pi / 4 * PIS["diameter_m"] ** 2 * PIS["stroke_m"]           # 5.03 cm^3
OMEGA = P["dhpms"]["shaft"]["speed_rpm"] * 2 * math.pi / 60
BULK = P["fluid"]["oil"]["bulk_modulus_Pa"]
C_LINE = P["supply"]["lines"]["volume_m3"] / BULK                         # 6.6 dm^3 / 1000 MPa


def idle_plant(line_gauge=5e6, losses=False):
    p = Plant(PlantConfig(line_gauge_Pa=line_gauge, dhpms_losses=losses))
    p.dhpms_idle()
    return p


def periods_for(angle_rad):
    return int(math.ceil(angle_rad / OMEGA / 1e-3))


def precompression_deg(dp):
    """Crank angle after BDC over which the piston compresses the chamber's oil by dp (eq. 8 geometry)."""
    dv = (PIS["dead_volume_m3"] + V_DISP) / BULK * dp
    return math.degrees(math.acos(1 - 2 * dv / V_DISP))


def test_one_stroke_into_a_closed_line_raises_it_by_vdisp_over_ch():
    p = idle_plant(line_gauge=5e6)
    pt = p.u[L.U_TANK]
    p.step(20)
    pa0, pb0 = p.s[L.S_P_LINE], p.s[L.S_P_LINE + 1]
    # piston 0 delivers one stroke to line A, then idles; all others stay open to tank
    theta = p.s[L.S_THETA] % (2 * math.pi)
    bdc = 1.5 * math.pi
    wait = (bdc - math.radians(30) - theta) % (2 * math.pi)
    p.step(periods_for(wait))
    strokes = [(2, 2)] * 6
    strokes[0] = (0, 2)
    dhpms_windows(p, strokes, precompression_deg=precompression_deg(pa0 - pt), lead_deg=7.5)
    p.step(periods_for(math.pi + math.radians(40)))
    p.dhpms_idle()
    p.step(periods_for(math.radians(60)))
    dpa = p.s[L.S_P_LINE] - pa0
    expected = V_DISP / C_LINE                                # section 6.1.3: 0.76 MPa a stroke
    assert dpa == pytest.approx(expected, rel=0.05), f"dp {dpa / 1e6:.3f} MPa vs V_disp/C_h {expected / 1e6:.3f}"
    assert p.s[L.S_P_LINE + 1] == pytest.approx(pb0, abs=1e3)   # line B untouched


def test_full_pumping_flow_is_pistons_times_displacement_times_speed():
    p = idle_plant(line_gauge=2e6)
    ideal = PIS["count"] * V_DISP * OMEGA / (2 * math.pi)
    p.inputs.line_leak = [ideal / 2e6, 0.0]         # a consumer that takes the full flow at 2 MPa from line A
    pre = precompression_deg(2e6 - p.u[L.U_TANK])
    dhpms_windows(p, [(0, 2)] * 6, precompression_deg=pre, lead_deg=7.5)
    p.step(200)
    w0 = p.s[L.S_W_LINE]
    t0 = p.t
    q = []
    for _ in range(600):                            # 10 revolutions
        p.step()
        q.append(p.s[L.S_QL_DH])
    # less the oil left compressed in the dead volume at top dead centre: V0 (p_line - p_T) / B a stroke
    dead = PIS["count"] * PIS["dead_volume_m3"] * (2e6 - p.u[L.U_TANK]) / BULK * OMEGA / (2 * math.pi)
    mean = float(np.mean(q))
    assert ideal == pytest.approx(30.16 / 6e4, rel=1e-3)     # 6 x 5.03 cm^3 x 1000 rpm
    assert mean == pytest.approx(ideal - dead, rel=0.01), f"{mean * 6e4:.2f} l/min vs {ideal * 6e4:.2f} l/min"
    assert p.s[L.S_P_LINE] - p.u[L.U_TANK] == pytest.approx(2e6, rel=0.05)
    assert p.t - t0 == pytest.approx(0.6)
    assert w0 > 0


def _idle_power(losses: bool) -> float:
    p = idle_plant(line_gauge=0.0, losses=losses)
    p.step(100)
    e0 = p.energy()["E_PM"]
    p.step(1000)
    return p.energy()["E_PM"] - e0            # J over 1 s


def test_idle_power_of_the_prototype_loss_model_is_throttling_plus_friction():
    """Idle at 1000 rpm, every chamber open to tank: the port valves' throttling (the throttling-only model's
    idle) plus the friction torque T_c + b w + k_p |T_p| at the shaft speed, whose pressure torque at idle is the
    throttling's. The calibrated model (machine/data/dhpms.toml [losses], fitted to Table 7) idles at 0.2-0.45 kW;
    the thesis reads about 0.4 kW off Fig. 53 (7.2)."""
    throttling = _idle_power(False)
    L = P["dhpms"]["losses"]
    friction = (L["friction_torque_Nm"] + L["viscous_Nm_s_rad"] * OMEGA) * OMEGA
    power = _idle_power(True)
    assert 100 < throttling < 250, f"port valve throttling at idle {throttling:.0f} W"
    assert power == pytest.approx(throttling * (1 + L["pressure_friction"]) + friction, rel=0.02)
    assert 200 < power < 450, f"idle power {power:.0f} W (thesis 7.2: about 0.4 kW)"


def test_throttling_only_model_has_no_friction_or_leakage():
    p = idle_plant(line_gauge=8e6, losses=False)
    p.step(300)
    losses = p.energy()["losses"]
    assert losses["dhpms_friction"] == 0.0 and losses["dhpms_leakage"] == 0.0
    assert p.s[L.S_P_LINE] == pytest.approx(8e6, rel=1e-6)   # a closed line keeps its oil exactly


def test_shaft_torque_is_the_pressure_torque_of_the_pistons():
    p = idle_plant(line_gauge=6e6, losses=False)
    dhpms_windows(p, [(0, 2), (1, 2), (0, 2), (1, 2), (0, 2), (1, 2)], precompression_deg=25, lead_deg=7.5)
    p.step(57)
    s = p.s
    torque = 0.0
    for i in range(6):
        phase = s[L.S_THETA] + 2 * math.pi * i / 6
        torque += s[L.S_P_CH + i] * math.pi / 4 * PIS["diameter_m"] ** 2 * PIS["stroke_m"] / 2 * math.cos(phase)
    assert s[L.S_TORQUE] == pytest.approx(torque, rel=1e-9, abs=1e-6)

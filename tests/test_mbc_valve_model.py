"""Eq. 3 (section 5.4.1) of the MBC valve model against hand calculations.

Expected values are computed here from eq. 3 written out by hand (absolute pressures,
laminar join below laminar_dp), with the Appendix B parameters read from the parameter file.
"""

import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from controllers.mbc.config import ValveParams, tank_notch_names  # noqa: E402
from controllers.mbc.valve_model import ValveModel, dfcu_nb, orifice_flow, orifice_nb  # noqa: E402
from machine import params  # noqa: E402

P = params.load()
PATM = P["fluid"]["ambient"]["p_atm_Pa"]
DT = P["fluid"]["orifice"]["laminar_dp_Pa"]


def valve(act, notch, bit):
    v = P["valves"][act][notch]
    return {k: v[k][bit] for k in ("Kv1", "Kv2", "x1", "x2", "b1", "b2")}


def model(v, p1g, p2g):
    return float(orifice_flow(p1g, p2g, v["Kv1"], v["Kv2"], v["x1"], v["x2"], v["b1"], v["b2"], PATM, DT))


def model_nb(v, p1g, p2g):
    return orifice_nb(p1g, p2g, v["Kv1"], v["Kv2"], v["x1"], v["x2"], v["b1"], v["b2"], PATM, DT)


# (actuator, notch, bit): a spread of Appendix B valves, with and without choking parameters
VALVES = [("lift", "PA", 3), ("tilt", "BT", 2), ("lift", "PB", 0), ("tilt", "PA", 5), ("lift", "ATs", 0)]


@pytest.mark.parametrize("act,notch,bit", VALVES)
def test_forward_unchoked(act, notch, bit):
    v = valve(act, notch, bit)
    p1, p2 = 10e6, 8e6  # gauge; absolute 10.101325 / 8.101325 MPa, b1 p1 < p2 for every b1 < 0.8
    assert v["b1"] * (p1 + PATM) < p2 + PATM
    expected = v["Kv1"] * (2e6) ** v["x1"]
    assert model(v, p1, p2) == pytest.approx(expected, rel=1e-12)
    assert model_nb(v, p1, p2)[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("act,notch,bit", VALVES)
def test_forward_choked(act, notch, bit):
    v = valve(act, notch, bit)
    p1, p2 = 10e6, 1e6
    p1a, p2a = p1 + PATM, p2 + PATM
    if v["b1"] * p1a >= p2a:  # choked: flow set by the upstream pressure only
        expected = v["Kv1"] * ((1 - v["b1"]) * p1a) ** v["x1"]
        # and independent of the downstream pressure inside the choked region
        assert model(v, p1, p2 - 0.5e6) == pytest.approx(expected, rel=1e-12)
    else:  # b = 0 (ATs/BTs sets): never choked
        expected = v["Kv1"] * (p1a - p2a) ** v["x1"]
    assert model(v, p1, p2) == pytest.approx(expected, rel=1e-12)
    assert model_nb(v, p1, p2)[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("act,notch,bit", VALVES)
def test_reverse_unchoked(act, notch, bit):
    v = valve(act, notch, bit)
    p1, p2 = 5e6, 6e6
    assert v["b2"] * (p2 + PATM) < p1 + PATM
    expected = -v["Kv2"] * (1e6) ** v["x2"]
    assert model(v, p1, p2) == pytest.approx(expected, rel=1e-12)
    assert model_nb(v, p1, p2)[0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize("act,notch,bit", VALVES)
def test_reverse_choked(act, notch, bit):
    v = valve(act, notch, bit)
    p1, p2 = 0.5e6, 12e6
    p1a, p2a = p1 + PATM, p2 + PATM
    if v["b2"] * p2a >= p1a:
        expected = -v["Kv2"] * ((1 - v["b2"]) * p2a) ** v["x2"]
    else:
        expected = -v["Kv2"] * (p2a - p1a) ** v["x2"]
    assert model(v, p1, p2) == pytest.approx(expected, rel=1e-12)
    assert model_nb(v, p1, p2)[0] == pytest.approx(expected, rel=1e-12)


def test_choking_uses_absolute_pressure():
    # lift PA bit 0: b1 = 0.3. p1 = 1 MPa, p2 = 0.25 MPa gauge. Absolute: 0.3*1.101325 = 0.3304 MPa
    # < 0.351325 MPa -> NOT choked, Q = Kv1 (0.75 MPa)^x1. A gauge evaluation would choke at 0.7 MPa.
    v = valve("lift", "PA", 0)
    assert v["b1"] == pytest.approx(0.3)
    expected = v["Kv1"] * (0.75e6) ** v["x1"]
    assert model(v, 1e6, 0.25e6) == pytest.approx(expected, rel=1e-12)
    gauge_choked = v["Kv1"] * (0.7e6) ** v["x1"]
    assert abs(model(v, 1e6, 0.25e6) - gauge_choked) > 1e-3 * expected


@pytest.mark.parametrize("act,notch,bit", VALVES)
def test_laminar_join_by_hand(act, notch, bit):
    v = valve(act, notch, bit)
    for dp in (0.2 * DT, 0.5 * DT, 0.9 * DT):
        x = v["x1"]
        u = dp / DT
        expected = v["Kv1"] * DT**x * ((3 - x) / 2 * u + (x - 1) / 2 * u**3)
        assert model(v, 3e6 + dp, 3e6) == pytest.approx(expected, rel=1e-10)
        x = v["x2"]
        expected = -v["Kv2"] * DT**x * ((3 - x) / 2 * u + (x - 1) / 2 * u**3)
        assert model(v, 3e6, 3e6 + dp) == pytest.approx(expected, rel=1e-10)
    assert model(v, 3e6, 3e6) == 0.0


@pytest.mark.parametrize("act,notch,bit", VALVES)
def test_laminar_join_value_and_slope_continuous(act, notch, bit):
    v = valve(act, notch, bit)
    p2 = 2e6
    eps = 1e-3  # Pa
    lo, hi = model(v, p2 + DT - eps, p2), model(v, p2 + DT + eps, p2)
    assert hi == pytest.approx(lo, rel=1e-6)
    # slope just inside and just outside the join
    h = 1.0
    s_in = (model(v, p2 + DT - 2, p2) - model(v, p2 + DT - 2 - h, p2)) / h
    s_out = (model(v, p2 + DT + 2 + h, p2) - model(v, p2 + DT + 2, p2)) / h
    assert s_in == pytest.approx(s_out, rel=1e-3)


@pytest.mark.parametrize("p1,p2", [(10e6, 8e6), (10e6, 1e6), (5e6, 6e6), (0.5e6, 12e6), (3e6 + 5e3, 3e6),
                                   (2e6, 0.0), (0.0, 3e3), (-0.2e6, 1e6)])
def test_numba_derivatives_match_finite_differences(p1, p2):
    v = valve("lift", "PA", 3)
    q, d1, d2 = model_nb(v, p1, p2)
    h = 1.0
    fd1 = (model_nb(v, p1 + h, p2)[0] - model_nb(v, p1 - h, p2)[0]) / (2 * h)
    fd2 = (model_nb(v, p1, p2 + h)[0] - model_nb(v, p1, p2 - h)[0]) / (2 * h)
    scale = abs(fd1) + abs(fd2) + 1e-18
    assert abs(d1 - fd1) <= 1e-3 * scale + 1e-16
    assert abs(d2 - fd2) <= 1e-3 * scale + 1e-16
    assert q == pytest.approx(model(v, p1, p2), rel=1e-12, abs=1e-20)


def test_dfcu_flow_is_sum_of_open_valves():
    vp = ValveParams.from_params(P, "tilt")
    vm = ValveModel(vp, PATM, DT)
    state = 0b101001  # valves 0, 3, 5
    expected = sum(model(valve("tilt", "PA", k), 9e6, 4e6) for k in (0, 3, 5))
    assert vm.flow(0, state, 9e6, 4e6) == pytest.approx(expected, rel=1e-12)
    q, _, _ = dfcu_nb(state, 9e6, 4e6, vp.kv1[0], vp.kv2[0], vp.x1[0], vp.x2[0], vp.b1[0], vp.b2[0], PATM, DT)
    assert q == pytest.approx(expected, rel=1e-12)
    assert vm.flow(0, 0, 9e6, 4e6) == 0.0


def test_tank_notch_set_rule():
    # supply.toml: zero-pressure tank line -> ATs/BTs (5.4.2); pressurised -> AT/BT
    assert tank_notch_names(P) == ("ATs", "BTs")
    Pp = params.load({"supply.tank.gauge_Pa": 1e6})
    assert tank_notch_names(Pp) == ("AT", "BT")
    vp = ValveParams.from_params(Pp, "lift")
    assert vp.sets == ("PA", "AT", "PB", "BT")
    assert vp.kv1[1][0] == pytest.approx(P["valves"]["lift"]["AT"]["Kv1"][0])
    vz = ValveParams.from_params(P, "lift")
    assert vz.kv1[1][0] == pytest.approx(P["valves"]["lift"]["ATs"]["Kv1"][0])


def test_vacuum_floor_no_nan():
    v = valve("lift", "PB", 2)
    for p1, p2 in [(-0.5e6, 2e6), (2e6, -0.5e6), (-1e6, -1e6)]:
        q = model(v, p1, p2)
        assert math.isfinite(q)
        assert all(math.isfinite(z) for z in model_nb(v, p1, p2))
    assert np.isfinite(orifice_flow(np.linspace(-1e6, 1e6, 11), 0.0, 1e-8, 1e-8, 0.5, 0.5, 0.3, 0.3, PATM, DT)).all()


def test_model_error_scales_the_models_flow_and_leaves_the_plants():
    # mbc.model_error: Kv x flow_factor x sqrt(fit density / assumed density); eq. 3 is linear in Kv, so a
    # DFCU's modelled flow scales by the same factor at every pressure, and the plant's valves stay Appendix B
    Pe = params.load({"mbc.model_error.flow_factor": 0.8, "mbc.model_error.density_kg_m3": 960.0})
    factor = 0.8 * math.sqrt(870.0 / 960.0)                  # 0.762
    exact, off = ValveParams.from_params(P, "tilt"), ValveParams.from_params(Pe, "tilt")
    assert np.allclose(off.kv1, exact.kv1 * factor) and np.allclose(off.kv2, exact.kv2 * factor)
    q_exact = ValveModel(exact, PATM, DT).flow(0, 63, 9e6, 4e6)
    q_off = ValveModel(off, PATM, DT).flow(0, 63, 9e6, 4e6)
    assert q_off == pytest.approx(factor * q_exact, rel=1e-12)
    assert Pe["valves"] == P["valves"]
    with pytest.raises(params.ParameterError, match="mbc.model_error.flow_factor"):
        params.load({"mbc.model_error.flow_factor": 3.0})

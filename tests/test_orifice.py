"""Eq. 3 (section 5.4.1) and eq. 7 at chosen points, computed here by hand from Appendix B's numbers."""

import math

import pytest

from machine import params
from plant_rt.orifice import eq3, sqrt_orifice, valve_rows

P = params.load()
DT = P["fluid"]["orifice"]["laminar_dp_Pa"]
MPA = 1e6


def row(act, notch, bit):
    v = P["valves"][act][notch]
    return valve_rows([v["Kv1"][bit]], [v["x1"][bit]], [v["b1"][bit]],
                      [v["Kv2"][bit]], [v["x2"][bit]], [v["b2"][bit]], DT)


@pytest.mark.parametrize("act,notch,bit,kv1,x1,b1", [
    # Appendix B as printed: DFCU1_PA bit 3 (Kv1 2.7998e-8, x1 0.57, b1 0.36)
    ("lift", "PA", 3, 2.7998e-08, 0.57, 0.36),
    # DFCU2_PB bit 2: 1.7654e-8 * 1.1 (the appendix's in-line multiplier), x1 0.56, b1 0.30
    ("tilt", "PB", 2, 1.7654e-08 * 1.1, 0.56, 0.30),
    # DFCU1_BT bit 5: 9.0070e-8 * 1.05, x1 0.54, b1 0.16
    ("lift", "BT", 5, 9.0070e-08 * 1.05, 0.54, 0.16),
])
def test_eq3_forward_unchoked_and_choked(act, notch, bit, kv1, x1, b1):
    r = row(act, notch, bit)
    p1 = 10 * MPA
    # unchoked: p2 above b1 p1
    p2 = 8 * MPA
    assert p2 > b1 * p1
    q, dq1, dq2 = eq3(p1, p2, r, 0, DT)
    assert q == pytest.approx(kv1 * (p1 - p2) ** x1, rel=1e-9)
    assert dq2 == pytest.approx(-x1 * kv1 * (p1 - p2) ** (x1 - 1), rel=1e-9)
    # choked: p2 below b1 p1 gives the flow at (1 - b1) p1, independent of p2
    for p2 in (0.2 * b1 * p1, 0.9 * b1 * p1):
        q, dq1, dq2 = eq3(p1, p2, r, 0, DT)
        assert q == pytest.approx(kv1 * ((1 - b1) * p1) ** x1, rel=1e-9)
        assert dq2 == 0.0
    # continuity at the choking boundary
    qa = eq3(p1, b1 * p1 * (1 + 1e-9), r, 0, DT)[0]
    qb = eq3(p1, b1 * p1 * (1 - 1e-9), r, 0, DT)[0]
    assert qa == pytest.approx(qb, rel=1e-6)


def test_eq3_reverse_uses_second_parameter_set():
    # DFCU1_PA bit 2 reverse: Kv2 = 2.4700e-8 * 1.1, x2 0.54, b2 0.29 (Appendix B)
    r = row("lift", "PA", 2)
    kv2, x2, b2 = 2.47e-08 * 1.1, 0.54, 0.29
    p1, p2 = 6 * MPA, 9 * MPA            # flow A -> P (p2 > p1)
    q, _, _ = eq3(p1, p2, r, 0, DT)
    assert q == pytest.approx(-kv2 * (p2 - p1) ** x2, rel=1e-9)
    p1 = 0.1 * b2 * p2                    # choked reverse: p1 <= b2 p2
    q, _, _ = eq3(p1, p2, r, 0, DT)
    assert q == pytest.approx(-kv2 * ((1 - b2) * p2) ** x2, rel=1e-9)


def test_eq3_square_root_special_case():
    # x = 0.5, b = 0 is the square-root model (section 5.4.1)
    r = valve_rows([1e-7], [0.5], [0.0], [1e-7], [0.5], [0.0], DT)
    q, _, _ = eq3(5 * MPA, 1 * MPA, r, 0, DT)
    assert q == pytest.approx(1e-7 * math.sqrt(4 * MPA), rel=1e-12)
    assert sqrt_orifice(5 * MPA, 1 * MPA, 1e-7, DT)[0] == pytest.approx(q, rel=1e-12)


def test_laminar_joint_is_continuous_monotone_and_passes_zero():
    r = row("tilt", "AT", 4)
    qs = [eq3(1 * MPA + d, 1 * MPA, r, 0, DT)[0] for d in (-2 * DT, -DT, -0.5 * DT, 0.0, 0.5 * DT, DT, 2 * DT)]
    assert qs[3] == 0.0
    assert all(a < b for a, b in zip(qs, qs[1:]))
    below = eq3(1 * MPA + DT * (1 - 1e-9), 1 * MPA, r, 0, DT)
    above = eq3(1 * MPA + DT * (1 + 1e-9), 1 * MPA, r, 0, DT)
    assert below[0] == pytest.approx(above[0], rel=1e-6)
    assert below[2] == pytest.approx(above[2], rel=1e-5)


def test_dhpms_port_valve_nominal_point():
    # App. C: 55 l/min at 3 MPa, square-root orifice
    kv = P["dhpms"]["port_valves"]["nominal_flow_m3_s"] / math.sqrt(3e6)
    q, _ = sqrt_orifice(3.5e6, 0.5e6, kv, DT)
    assert q * 6e4 == pytest.approx(55.0, rel=1e-9)

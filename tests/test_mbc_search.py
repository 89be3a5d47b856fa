"""DFCU state search of the MBC (5.3.3): phase 1 candidates, final choice, velocity estimate."""

import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from controllers.mbc import MBCController  # noqa: E402
from controllers.mbc.config import MBCConfig, ValveParams  # noqa: E402
from controllers.mbc.search import StateSearch  # noqa: E402
from controllers.mbc.valve_model import reduced_series  # noqa: E402
from machine import params  # noqa: E402

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
from test_mbc_newton import AA, AB, dfcu, residuals  # noqa: E402

P = params.load()
S = P["mbc"]["search"]
W_V = 1.0 / S["velocity_scale_m_s"] ** 2
W_P = 1.0 / S["power_scale_W"]
SERIES = [int(s) for s in reduced_series(P["mbc"]["series"])]


def meas(F, pS, p_low=1.0e6):
    pA = (F + p_low * AB) / AA
    pB = p_low
    if pA < p_low:
        pA = p_low
        pB = (pA * AA - F) / AB
    return (pS, 0.0, pA, pB, 0.0)


def at_reference(act, F, v, variant="MBC_Orig"):
    """Controller with the actuator's supply at its own reference (two passes), after one step."""
    other = (0.0, 3e6, 1e6, 1e6, 0.0)
    vv = (v, 0.0) if act == "lift" else (0.0, v)
    c = MBCController(P, variant, "independent")
    for k in range(3000):
        c.process((meas(F, 6e6), other) if act == "lift" else (other, meas(F, 6e6)), k * 1e-3)
    ref = c.step(vv, 3.0)[act].pS_ref
    c = MBCController(P, variant, "independent")
    for k in range(3000):
        c.process((meas(F, ref), other) if act == "lift" else (other, meas(F, ref)), k * 1e-3)
    return c, c.step(vv, 3.0)[act]


REQUESTS = [("lift", 5e3, 0.01), ("lift", 5e3, 0.05), ("lift", 12e3, 0.08), ("lift", 2e3, 0.02),
            ("lift", -6e3, 0.04), ("lift", 20e3, -0.02), ("lift", 15e3, -0.1), ("lift", -5e3, -0.03),
            ("tilt", 4e3, 0.03), ("tilt", -3e3, -0.06), ("tilt", 18e3, -0.04), ("tilt", 8e3, 0.06)]


@pytest.mark.parametrize("act,F,v", REQUESTS)
def test_velocity_estimate_close_to_request(act, F, v):
    c, o = at_reference(act, F, v)
    assert o.mode_actual != 0
    # within the flow resolution of the pre-reduced series (a fraction of the 5 mm/s smallest-valve step)
    assert o.v_est == pytest.approx(v, abs=max(2e-3, 0.04 * abs(v)))
    # every state is a member of the pre-reduced series (the current state was all closed)
    assert all(u in SERIES for u in o.states)
    # the estimate is the steady state of the chosen states (independent equations)
    pS, pT = o.pS_f, o.pT_f
    rA, rB, rF = residuals(act, o.states, pS, pT, o.F_load, o.pA_est, o.pB_est, o.v_est)
    assert abs(rA) < 1e-8 and abs(rB) < 1e-8 and abs(rF) < 1e-3
    # the estimated chamber pressures stay near the references (within one resolution step)
    assert abs(o.pA_est - o.pA_ref) < 2.0e6 and abs(o.pB_est - o.pB_ref) < 2.0e6
    # Q_est is the flow drawn from the supply by the chosen states at the estimated pressures
    q = dfcu(act, "PA", o.uPA, pS, o.pA_est) + dfcu(act, "PB", o.uPB, pS, o.pB_est)
    assert o.Q_est == pytest.approx(q, rel=1e-9, abs=1e-12)


def _phase1_by_brute_force(act, pS, pT, pA_ref, pB_ref, v_ref, a_on_S, b_on_S, n_best):
    """All 27 x 27 costs of each side with the test's own eq. 3; the n_best cheapest (i, j)."""
    QPA = [dfcu(act, "PA", s, pS, pA_ref) for s in SERIES]
    QAT = [dfcu(act, "AT", s, pA_ref, pT) for s in SERIES]
    QPB = [dfcu(act, "PB", s, pS, pB_ref) for s in SERIES]
    QBT = [dfcu(act, "BT", s, pB_ref, pT) for s in SERIES]
    dpl = abs(pS - pT)
    ca, cb = {}, {}
    for i in range(27):
        for j in range(27):
            v = (QPA[i] - QAT[j]) / AA
            sec = QAT[j] if a_on_S else QPA[i]
            ca[(i, j)] = W_V * (v - v_ref) ** 2 + W_P * abs(sec) * dpl
            v = -(QPB[i] - QBT[j]) / AB
            sec = QBT[j] if b_on_S else QPB[i]
            cb[(i, j)] = W_V * (v - v_ref) ** 2 + W_P * abs(sec) * dpl
    best = lambda d: sorted(d, key=d.get)[:n_best]  # noqa: E731
    return best(ca), best(cb), ca, cb


@pytest.mark.parametrize("a_on_S,b_on_S,pA_ref,pB_ref,v_ref", [
    (True, False, 6e6, 2e6, 0.03),  # PTe
    (True, True, 8e6, 10e6, 0.02),  # PPe
    (False, True, 2e6, 5e6, -0.04),  # TPr
    (True, True, 11e6, 7e6, -0.05),  # PPr
])
def test_phase1_keeps_the_five_cheapest_per_side(a_on_S, b_on_S, pA_ref, pB_ref, v_ref):
    cfg = MBCConfig.from_params(P)
    s = StateSearch(cfg, ValveParams.from_params(P, "lift"))
    pS, pT = 9e6, 0.0
    ia, ja, ca, ib, jb, cb = s.sides(pS, pT, pA_ref, pB_ref, v_ref, a_on_S, b_on_S)
    assert cfg.n_best == S["candidates_per_side"] == 5
    want_a, want_b, all_a, all_b = _phase1_by_brute_force("lift", pS, pT, pA_ref, pB_ref, v_ref, a_on_S,
                                                          b_on_S, 5)
    got_a = list(zip(ia.tolist(), ja.tolist()))
    got_b = list(zip(ib.tolist(), jb.tolist()))
    # same costs (ties may order differently), ascending
    np.testing.assert_allclose(ca, [all_a[k] for k in want_a], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(cb, [all_b[k] for k in want_b], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(ca, [all_a[k] for k in got_a], rtol=1e-9, atol=1e-12)
    assert list(ca) == sorted(ca) and list(cb) == sorted(cb)


def test_final_choice_is_cheapest_of_26_candidates():
    """Recompute the 25 + current candidates and their phase-2 cost independently."""
    act, F, v = "lift", 10e3, 0.035          # PPe would need > 15 MPa in B: PTe
    c, o = at_reference(act, F, v)
    a = c[act]
    cfg = a.cfg
    pS, pT = o.pS_f, o.pT_f
    m_a_S, m_b_S = True, False  # PTe
    assert o.mode_actual_name == "PTe"
    want_a, want_b, _, _ = _phase1_by_brute_force(act, pS, pT, o.pA_ref, o.pB_ref, v, m_a_S, m_b_S, 5)
    cands = [(0, 0, 0, 0)] + [(SERIES[i], SERIES[j], SERIES[k], SERIES[m]) for (i, j) in want_a
                              for (k, m) in want_b]
    assert len(cands) == 26
    costs = []
    for st in cands:
        pA, pB, vv, qPA, qAT, qPB, qBT, _ = a.search.steady_state(st, pS, pT, o.F_load, o.pA_ref)
        if st == (0, 0, 0, 0):
            vv = 0.0
        cost = W_V * (vv - v) ** 2 + W_P * (abs(qAT) + abs(qPB)) * abs(pS - pT)
        costs.append(cost)
    k = int(np.argmin(costs))
    assert o.states == cands[k]
    assert o.cost == pytest.approx(costs[k], rel=1e-9)


def test_current_state_is_a_candidate_and_wins_ties():
    act, F, v = "lift", 6e3, 0.035
    c, o1 = at_reference(act, F, v)
    o2 = c.step((v, 0.0), 3.02)[act]  # same inputs: the current state is as good as it gets
    assert o2.states == o1.states


def test_stop_closes_all_valves_and_reports_nan():
    c, o = at_reference("lift", 6e3, 0.035)
    o = c.step((0.001, 0.0), 3.02).lift  # below the stop threshold
    assert not o.motion_enabled and o.mode_actual == 0 and o.mode_target == 0
    assert o.states == (0, 0, 0, 0)
    assert math.isnan(o.v_est) and math.isnan(o.pA_est) and o.Q_est == 0.0
    assert o.pS_ref == P["mbc"]["pressure"]["supply_standby_Pa"]


def test_cross_flow_is_minor():
    # 7.2: "minor utilization of cross flow": over the requests, the secondary DFCUs carry little flow
    total, cross = 0.0, 0.0
    for act, F, v in REQUESTS:
        c, o = at_reference(act, F, v)
        m = o.mode_actual_name
        pS = o.pS_f
        a_S, b_S = m[0] == "P", m[1] == "P"
        qPA, qAT = dfcu(act, "PA", o.uPA, pS, o.pA_est), dfcu(act, "AT", o.uAT, o.pA_est, 0.0)
        qPB, qBT = dfcu(act, "PB", o.uPB, pS, o.pB_est), dfcu(act, "BT", o.uBT, o.pB_est, 0.0)
        cross += abs(qAT if a_S else qPA) + abs(qBT if b_S else qPB)
        total += abs(qPA) + abs(qAT) + abs(qPB) + abs(qBT)
    assert cross < 0.1 * total

"""DFCU state search of the MBC (sections 5.3.3 and 5.4.3), compiled with numba.

Phase 1, direct (each side alone, chamber pressure at its reference): for the A side every combination
of the pre-reduced PA and AT states (27 x 27), flow into A from eq. 3 at the measured pS, pT and pA_ref,
velocity v = q_A / A_A; for the B side (PB, BT) v = -q_B / A_B at pB_ref. Cost
    J = w_v (v - v_ref)^2 + w_p P_cross,
P_cross = |Q_secondary| |pS - pT|: the secondary DFCU of a side is the one to the line the mode does not
use for that chamber (A on the supply: AT; A on the tank line: PA; likewise PB/BT for B). Its flow is
either cross-flow (line -> chamber -> other line) or flow sent to the wrong line, and in both cases it
costs |Q| |pS - pT| more than using the primary DFCU alone (the "power loss via secondary DFCUs").
The n_best (5) cheapest of each side are kept.

Phase 2, indirect: the 5 x 5 combinations plus the current state (26 candidates, the current first so
that it wins ties) are solved for the steady state
    q_A(pA) = A_A v,   q_B(pB) = -A_B v,   pA A_A - pB A_B = F   (F = filtered load force).
Newton-Raphson on this 3x3 system: the two linear equations are eliminated exactly
(pB = (pA A_A - F)/A_B, v = q_A/A_A), which leaves the scalar residual
    g(pA) = q_A(pA)/A_A + q_B(pB(pA))/A_B   (velocity mismatch of the two sides, m/s),
monotone non-increasing in pA. Newton steps are safeguarded by a bracket [lo, hi] with g(lo) >= 0 >= g(hi)
(at lo both chambers are at or below both lines, at hi at or above), and a step leaving the bracket is
replaced by bisection. A candidate with both sides closed has v = 0 and keeps the reference pressures.
The cost of phase 2 is the same J at the solved pressures, plus limit_penalty if a solved chamber
pressure leaves [estimate_min, estimate_max]. The cheapest candidate is the new DVS state.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from .valve_model import dfcu_nb, orifice_nb

# result vector layout
R_PA, R_PB, R_V, R_QS, R_QT, R_COST, R_ITER, R_NCAND, R_VERR = range(9)
N_RESULT = 9


@njit(cache=True, nogil=True)
def state_flows(series, row, p_up, p_down, kv1, kv2, x1, x2, b1, b2, p_atm, dt):
    """Flows of all series states of one DFCU (row) at fixed pressures."""
    qv = np.empty(6)
    for k in range(6):
        qv[k] = orifice_nb(p_up, p_down, kv1[row, k], kv2[row, k], x1[row, k], x2[row, k],
                           b1[row, k], b2[row, k], p_atm, dt)[0]
    n = series.shape[0]
    out = np.zeros(n)
    for i in range(n):
        s = series[i]
        acc = 0.0
        for k in range(6):
            if (s >> k) & 1:
                acc += qv[k]
        out[i] = acc
    return out


@njit(cache=True, nogil=True)
def _insert(best_c, best_i, best_j, c, i, j):
    n = best_c.shape[0]
    if c >= best_c[n - 1]:
        return
    k = n - 1
    while k > 0 and best_c[k - 1] > c:
        best_c[k] = best_c[k - 1]
        best_i[k] = best_i[k - 1]
        best_j[k] = best_j[k - 1]
        k -= 1
    best_c[k] = c
    best_i[k] = i
    best_j[k] = j


@njit(cache=True, nogil=True)
def _residual(pA, u0, u1, u2, u3, pS, pT, F, AA, AB, kv1, kv2, x1, x2, b1, b2, p_atm, dt):
    pB = (pA * AA - F) / AB
    qPA, _, dPA = dfcu_nb(u0, pS, pA, kv1[0], kv2[0], x1[0], x2[0], b1[0], b2[0], p_atm, dt)
    qAT, dAT, _ = dfcu_nb(u1, pA, pT, kv1[1], kv2[1], x1[1], x2[1], b1[1], b2[1], p_atm, dt)
    qPB, _, dPB = dfcu_nb(u2, pS, pB, kv1[2], kv2[2], x1[2], x2[2], b1[2], b2[2], p_atm, dt)
    qBT, dBT, _ = dfcu_nb(u3, pB, pT, kv1[3], kv2[3], x1[3], x2[3], b1[3], b2[3], p_atm, dt)
    qA = qPA - qAT
    qB = qPB - qBT
    g = qA / AA + qB / AB
    dg = (dPA - dAT) / AA + (dPB - dBT) * (AA / AB) / AB
    return g, dg, pB, qA, qB, qPA, qAT, qPB, qBT


@njit(cache=True, nogil=True)
def steady_state(u0, u1, u2, u3, pS, pT, F, pA0, AA, AB, kv1, kv2, x1, x2, b1, b2, p_atm, dt,
                 tol_v, tol_p, max_iter):
    """Steady state (pA, pB, v) of a DVS state; returns (pA, pB, v, qPA, qAT, qPB, qBT, iterations).

    Safeguarded Newton (Numerical Recipes' rtsafe): a bisection step replaces the Newton step when
    that would leave the bracket or would not halve the step before it (no ping-pong in kinks).
    """
    p_low = min(pS, pT)
    p_high = max(pS, pT)
    lo = min(p_low, (p_low * AB + F) / AA)
    hi = max(p_high, (p_high * AB + F) / AA)
    x = min(max(pA0, lo), hi)
    dx_old = hi - lo
    dx = dx_old
    it = 0
    g, dg, pB, qA, qB, qPA, qAT, qPB, qBT = _residual(x, u0, u1, u2, u3, pS, pT, F, AA, AB,
                                                      kv1, kv2, x1, x2, b1, b2, p_atm, dt)
    for it in range(1, max_iter + 1):
        if abs(g) <= tol_v:
            break
        if g > 0.0:
            lo = x
        else:
            hi = x
        if dg >= 0.0 or ((x - hi) * dg - g) * ((x - lo) * dg - g) > 0.0 or abs(2.0 * g) > abs(dx_old * dg):
            dx_old = dx
            dx = 0.5 * (hi - lo)
            x = lo + dx
        else:
            dx_old = dx
            dx = g / dg
            x = x - dx
        g, dg, pB, qA, qB, qPA, qAT, qPB, qBT = _residual(x, u0, u1, u2, u3, pS, pT, F, AA, AB,
                                                          kv1, kv2, x1, x2, b1, b2, p_atm, dt)
        if abs(dx) <= tol_p:
            break
    v = 0.5 * (qA / AA - qB / AB)
    return x, pB, v, qPA, qAT, qPB, qBT, it


@njit(cache=True, nogil=True)
def search(pS, pT, pA_ref, pB_ref, F, v_ref, a_on_S, b_on_S, cur, series,
           kv1, kv2, x1, x2, b1, b2, AA, AB, p_atm, dt,
           w_v, w_p, n_best, est_min, est_max, penalty, tol_v, tol_p, max_iter):
    """Full 5.3.3 search for one actuator. Returns (states int64[4], result float64[N_RESULT])."""
    dpl = abs(pS - pT)
    ia, ja, ca, ib, jb, cb = side_candidates(pS, pT, pA_ref, pB_ref, v_ref, a_on_S, b_on_S, series,
                                             kv1, kv2, x1, x2, b1, b2, AA, AB, p_atm, dt, w_v, w_p,
                                             n_best)
    ncand = 1 + n_best * n_best
    cand = np.empty((ncand, 4), dtype=np.int64)
    cand[0, :] = cur
    k = 1
    for a in range(n_best):
        for b in range(n_best):
            cand[k, 0] = series[ia[a]]
            cand[k, 1] = series[ja[a]]
            cand[k, 2] = series[ib[b]]
            cand[k, 3] = series[jb[b]]
            k += 1
    best = -1
    best_cost = np.inf
    res = np.full(N_RESULT, np.nan)
    max_it = 0
    for c in range(ncand):
        u0, u1, u2, u3 = cand[c, 0], cand[c, 1], cand[c, 2], cand[c, 3]
        pA, pB, v, qPA, qAT, qPB, qBT, it = steady_state(u0, u1, u2, u3, pS, pT, F, pA_ref, AA, AB,
                                                         kv1, kv2, x1, x2, b1, b2, p_atm, dt,
                                                         tol_v, tol_p, max_iter)
        if u0 == 0 and u1 == 0 and u2 == 0 and u3 == 0:
            pA, pB, v = pA_ref, pB_ref, 0.0
        if it > max_it:
            max_it = it
        secA = qAT if a_on_S else qPA
        secB = qBT if b_on_S else qPB
        cost = w_v * (v - v_ref) ** 2 + w_p * (abs(secA) + abs(secB)) * dpl
        viol = max(0.0, est_min - pA) + max(0.0, est_min - pB) + max(0.0, pA - est_max) \
            + max(0.0, pB - est_max)
        if viol > 0.0:
            cost += penalty * (1.0 + viol / 1e6)
        if cost < best_cost:
            best_cost = cost
            best = c
            res[R_PA] = pA
            res[R_PB] = pB
            res[R_V] = v
            res[R_QS] = qPA + qPB
            res[R_QT] = qAT + qBT
            res[R_COST] = cost
            res[R_VERR] = v - v_ref
    res[R_ITER] = max_it
    res[R_NCAND] = ncand
    states = cand[best].copy()
    return states, res


@njit(cache=True, nogil=True)
def side_candidates(pS, pT, pA_ref, pB_ref, v_ref, a_on_S, b_on_S, series,
                    kv1, kv2, x1, x2, b1, b2, AA, AB, p_atm, dt, w_v, w_p, n_best):
    """Phase 1 alone (for tests and diagnostics): ((iA, jA, cA), (iB, jB, cB)) series indices and costs."""
    dpl = abs(pS - pT)
    n = series.shape[0]
    QPA = state_flows(series, 0, pS, pA_ref, kv1, kv2, x1, x2, b1, b2, p_atm, dt)
    QAT = state_flows(series, 1, pA_ref, pT, kv1, kv2, x1, x2, b1, b2, p_atm, dt)
    QPB = state_flows(series, 2, pS, pB_ref, kv1, kv2, x1, x2, b1, b2, p_atm, dt)
    QBT = state_flows(series, 3, pB_ref, pT, kv1, kv2, x1, x2, b1, b2, p_atm, dt)
    ca = np.full(n_best, np.inf)
    ia = np.zeros(n_best, dtype=np.int64)
    ja = np.zeros(n_best, dtype=np.int64)
    cb = np.full(n_best, np.inf)
    ib = np.zeros(n_best, dtype=np.int64)
    jb = np.zeros(n_best, dtype=np.int64)
    for i in range(n):
        for j in range(n):
            v = (QPA[i] - QAT[j]) / AA
            sec = QAT[j] if a_on_S else QPA[i]
            _insert(ca, ia, ja, w_v * (v - v_ref) ** 2 + w_p * abs(sec) * dpl, i, j)
            v = -(QPB[i] - QBT[j]) / AB
            sec = QBT[j] if b_on_S else QPB[i]
            _insert(cb, ib, jb, w_v * (v - v_ref) ** 2 + w_p * abs(sec) * dpl, i, j)
    return ia, ja, ca, ib, jb, cb


class StateSearch:
    """Python front end of the search for one actuator (holds the arrays numba needs)."""

    def __init__(self, cfg, valves):
        self.cfg = cfg
        self.v = valves
        self.series = np.ascontiguousarray(cfg.series, dtype=np.int64)

    def run(self, pS, pT, pA_ref, pB_ref, F, v_ref, a_on_S, b_on_S, current):
        c, v = self.cfg, self.v
        cur = np.asarray(current, dtype=np.int64)
        return search(float(pS), float(pT), float(pA_ref), float(pB_ref), float(F), float(v_ref),
                      bool(a_on_S), bool(b_on_S), cur, self.series,
                      v.kv1, v.kv2, v.x1, v.x2, v.b1, v.b2, c.A_A, c.A_B, c.p_atm, c.laminar_dp,
                      c.w_v, c.w_p, c.n_best, c.est_min, c.est_max, c.limit_penalty,
                      c.tol_v, c.tol_p, c.max_iter)

    def steady_state(self, states, pS, pT, F, pA0=None):
        """(pA, pB, v, qPA, qAT, qPB, qBT, iterations) of given DFCU states (6-bit ints)."""
        c, v = self.cfg, self.v
        u = [int(s) for s in states]
        p0 = 0.5 * (pS + pT) if pA0 is None else pA0
        return steady_state(u[0], u[1], u[2], u[3], float(pS), float(pT), float(F), float(p0),
                            c.A_A, c.A_B, v.kv1, v.kv2, v.x1, v.x2, v.b1, v.b2, c.p_atm,
                            c.laminar_dp, c.tol_v, c.tol_p, c.max_iter)

    def sides(self, pS, pT, pA_ref, pB_ref, v_ref, a_on_S, b_on_S):
        c, v = self.cfg, self.v
        return side_candidates(float(pS), float(pT), float(pA_ref), float(pB_ref), float(v_ref),
                               bool(a_on_S), bool(b_on_S), self.series, v.kv1, v.kv2, v.x1, v.x2,
                               v.b1, v.b2, c.A_A, c.A_B, c.p_atm, c.laminar_dp, c.w_v, c.w_p,
                               c.n_best)

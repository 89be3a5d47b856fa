"""Valve flow model of the MBC: eq. 3 (section 5.4.1) per on/off valve, DFCU sums, the flow series.

Eq. 3, p1 = pressure on the notch's nominal upstream side (supply P for PA and PB, chamber A for AT,
chamber B for BT), p2 the other side, both ABSOLUTE (gauge + p_atm, the plant's convention):

    Q =  Kv1 (p1 - p2)^x1          for b1 p1 <  p2 <= p1
    Q =  Kv1 ((1 - b1) p1)^x1      for p2 <= b1 p1                (cavitation choking)
    Q = -Kv2 (p2 - p1)^x2          for b2 p2 <  p1 <  p2
    Q = -Kv2 ((1 - b2) p2)^x2      for p1 <= b2 p2                (choking, reverse)

Laminar join (same as the plant, fluid.toml [orifice]): with dp_e the effective pressure difference of
the active branch (p1 - p2, or (1 - b) p_upstream when choked) and dt = laminar_dp_Pa, for dp_e < dt
    Q = Kv dt^x (a u + b u^3),  u = dp_e / dt,  a = (3 - x)/2,  b = (x - 1)/2
which meets the turbulent law with equal value and slope at dp_e = dt. Absolute pressures below zero
(which only a trial point of the steady-state solver can produce) are evaluated at zero.

A DFCU state is a 6-bit integer, bit k = valve k (0 = smallest orifice); its flow is the sum over the
open valves. Gauge pressures in, m^3/s out.
"""

from __future__ import annotations

import numpy as np
from numba import njit


# --------------------------------------------------------------------------------------------- eq. 3
def orifice_flow(p1, p2, Kv1, Kv2, x1, x2, b1, b2, p_atm, laminar_dp):
    """Eq. 3 with the laminar join, vectorised (numpy broadcasting). Gauge pressures in [Pa].

    Returns Q [m^3/s], positive in the notch's nominal direction (p1 -> p2).
    """
    p1 = np.maximum(np.asarray(p1, dtype=float) + p_atm, 0.0)
    p2 = np.maximum(np.asarray(p2, dtype=float) + p_atm, 0.0)
    fwd = p1 >= p2
    pu = np.where(fwd, p1, p2)
    pd = np.where(fwd, p2, p1)
    kv = np.where(fwd, Kv1, Kv2)
    x = np.where(fwd, x1, x2)
    b = np.where(fwd, b1, b2)
    choked = pd <= b * pu
    dpe = np.where(choked, (1.0 - b) * pu, pu - pd)
    lam = dpe < laminar_dp
    with np.errstate(divide="ignore", invalid="ignore"):
        turb = kv * np.power(np.where(lam, 1.0, dpe), x)
    u = dpe / laminar_dp
    lamq = kv * laminar_dp**x * ((3.0 - x) / 2.0 * u + (x - 1.0) / 2.0 * u**3)
    q = np.where(lam, lamq, turb)
    return np.where(fwd, q, -q)


@njit(cache=True, nogil=True, fastmath=False)
def orifice_nb(p1g, p2g, kv1, kv2, x1, x2, b1, b2, p_atm, dt):
    """Scalar eq. 3 with laminar join: returns (Q, dQ/dp1, dQ/dp2). Gauge pressures in."""
    p1 = p1g + p_atm
    d1 = 1.0
    if p1 < 0.0:
        p1 = 0.0
        d1 = 0.0
    p2 = p2g + p_atm
    d2 = 1.0
    if p2 < 0.0:
        p2 = 0.0
        d2 = 0.0
    if p1 >= p2:
        kv, x, b, pu, pd = kv1, x1, b1, p1, p2
    else:
        kv, x, b, pu, pd = kv2, x2, b2, p2, p1
    if pd <= b * pu:
        dpe = (1.0 - b) * pu
        e_u = 1.0 - b
        e_d = 0.0
    else:
        dpe = pu - pd
        e_u = 1.0
        e_d = -1.0
    if dpe >= dt:
        q = kv * dpe**x
        dq = x * q / dpe
    else:
        u = dpe / dt
        c = kv * dt**x
        a = 0.5 * (3.0 - x)
        bb = 0.5 * (x - 1.0)
        q = c * (a * u + bb * u * u * u)
        dq = c * (a + 3.0 * bb * u * u) / dt
    if p1 >= p2:
        return q, dq * e_u * d1, dq * e_d * d2
    return -q, -dq * e_d * d1, -dq * e_u * d2


@njit(cache=True, nogil=True)
def dfcu_nb(state, p_up, p_down, kv1, kv2, x1, x2, b1, b2, p_atm, dt):
    """DFCU flow of a 6-bit state (row arrays of 6): (Q, dQ/dp_up, dQ/dp_down)."""
    q = 0.0
    du = 0.0
    dd = 0.0
    for k in range(6):
        if (state >> k) & 1:
            qk, duk, ddk = orifice_nb(p_up, p_down, kv1[k], kv2[k], x1[k], x2[k], b1[k], b2[k], p_atm, dt)
            q += qk
            du += duk
            dd += ddk
    return q, du, dd


# ---------------------------------------------------------------------------------- flow series 5.4.3
def series_levels(count: int = 27, bit0_from: int = 13, bit1_from: int = 22) -> list[int]:
    """Flow levels of the pre-reduced series: L_i = smallest level > L_(i-1) whose fixed bits are set."""
    levels = [0]
    for i in range(1, count):
        fixed = (1 if i >= bit0_from else 0) | (2 if i >= bit1_from else 0)
        L = levels[-1] + 1
        while L & fixed != fixed:
            L += 1
        levels.append(L)
    return levels


def level_to_state(level: int, weights=(1, 2, 4, 8, 16, 16), sixteen_bit: int = 5) -> int:
    """Valve vector (6-bit) of a semi-binary flow level; the first weight-16 unit is ``sixteen_bit``."""
    w = list(weights)
    if w[:4] != [1, 2, 4, 8] or w[4] != w[5]:
        raise ValueError(f"semi-binary weights expected as [1,2,4,8,W,W], got {w}")
    if not 0 <= level <= sum(w):
        raise ValueError(f"level {level} outside 0..{sum(w)}")
    bits = 0
    big = w[4]
    if level >= 2 * big:
        bits |= 0b110000
        level -= 2 * big
    elif level >= big:
        bits |= 1 << sixteen_bit
        level -= big
    if level >= 16:
        raise ValueError("level not representable")
    return bits | level


def reduced_series(cfg: dict | None = None) -> np.ndarray:
    """The 27 pre-reduced DFCU states (6-bit valve vectors, index = state number) of 5.4.3.

    ``cfg`` is mbc.toml [series]. The last state must be all-open (Fig. 41 note).
    """
    cfg = cfg or {}
    count = int(cfg.get("count", 27))
    levels = series_levels(count, int(cfg.get("bit0_fixed_from", 13)), int(cfg.get("bit1_fixed_from", 22)))
    weights = tuple(cfg.get("weights", (1, 2, 4, 8, 16, 16)))
    sixteen = int(cfg.get("sixteen_bit", 5))
    if sixteen not in (4, 5):
        raise ValueError("series.sixteen_bit must be 4 or 5")
    states = np.array([level_to_state(L, weights, sixteen) for L in levels], dtype=np.int64)
    if states[-1] != 0b111111:
        raise ValueError(f"series must end at all-open (Fig. 41 note), ends at {states[-1]:#08b}")
    return states


def state_bits(state: int) -> np.ndarray:
    """0/1 vector of a 6-bit state, bit 0 first."""
    return np.array([(int(state) >> k) & 1 for k in range(6)], dtype=float)


class ValveModel:
    """Eq. 3 of the four DFCUs (PA, AT, PB, BT) of one actuator, gauge pressures in.

    ``flow(dfcu, state, p_up, p_down)``: dfcu 0..3 (PA, AT, PB, BT); p_up is the nominal upstream side
    (supply for PA/PB, the chamber for AT/BT).
    """

    def __init__(self, valves, p_atm: float, laminar_dp: float):
        self.v = valves
        self.p_atm = float(p_atm)
        self.laminar_dp = float(laminar_dp)

    def valve_flows(self, dfcu: int, p_up, p_down) -> np.ndarray:
        """Flows of the six valves of a DFCU, each fully open, shape (..., 6)."""
        v = self.v
        pu = np.asarray(p_up, dtype=float)[..., None]
        pd = np.asarray(p_down, dtype=float)[..., None]
        return orifice_flow(pu, pd, v.kv1[dfcu], v.kv2[dfcu], v.x1[dfcu], v.x2[dfcu], v.b1[dfcu],
                            v.b2[dfcu], self.p_atm, self.laminar_dp)

    def flow(self, dfcu: int, state: int, p_up, p_down):
        """DFCU flow of a 6-bit state."""
        return self.valve_flows(dfcu, p_up, p_down) @ state_bits(state)

    def chamber_flows(self, states, pS, pT, pA, pB):
        """Net flows into chamber A and chamber B for states (uPA, uAT, uPB, uBT)."""
        uPA, uAT, uPB, uBT = states
        qA = self.flow(0, uPA, pS, pA) - self.flow(1, uAT, pA, pT)
        qB = self.flow(2, uPB, pS, pB) - self.flow(3, uBT, pB, pT)
        return qA, qB

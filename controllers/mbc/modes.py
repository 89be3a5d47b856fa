"""Mode logic of the MBC: target mode and actual mode (sections 5.3.2, 6.1.6-6.1.8, Table 3).

Modes (Table 3). The name is <line of chamber A><line of chamber B><e|r>: P = supply line (S), T = tank
line. Extending: A is the inlet chamber, B the outlet; retracting: B inlet, A outlet.

    PTe  P->A, B->T  inflow-outflow          TPr  A->T, P->B  inflow-outflow
    PPe  P->A, B->P  differential            PPr  A->P, P->B  recuperative differential
    TPe  T->A, B->P  recuperative in-out *   PTr  A->P, T->B  recuperative in-out *
    TTe  T->A, B->T  differential *          TTr  A->T, T->B  recuperative differential *
    (* needs a pressurised tank line, 6.1.8)

Force balance F = pA A_A - pB A_B (F = filtered load force, positive pushes the piston out). With the
inlet chamber (area a_in) and the outlet chamber (a_out) and G = +F extending, -F retracting:
p_out a_out = p_in a_in - G (G > 0: restrictive load, G < 0: overrunning).

Chamber pressures of a mode (the rule of MBC_Orig, 6.1.6, applied to every mode): the inlet notch keeps
the target dp, p_in = p_source - dp_in, the outlet chamber follows from the force balance; any pressure
the load does not need is throttled at the outlet notch. The outlet notch must keep at least dp_out
(p_out >= p_sink + dp_out), no chamber may exceed p_max and the inlet chamber may not go below
p_chamber_min (p_chamber_min_tank when it is fed from a pressurised tank line). If p_out would exceed
p_max it is held at p_max and the inlet dp grows instead.

Supply interval. These linear constraints give, for a mode, load force and tank pressure, the interval
[lo, hi] of supply pressures at which the mode is feasible (empty: infeasible). Its supply pressure
reference is lo if the mode draws flow from the supply (PTe, PPe, TPr), hi if it returns flow to it
(PPr, TPe, PTr: the highest pressure recovers the most power), and lo (= supply minimum) if it does not
use the supply (TTe, TTr).

Target mode (5.3.2, Fig. 31; thesis silent on the details, project rule): among the variant's modes of
the commanded direction, the feasible ones (pressures within p_max - enter_margin with the target dp; the
current target, if the actuator is running in it (actual = target), only needs p_max and the minimum
allowed dp: switching hysteresis on the limits; a target kept only by that hysteresis gets the middle of
its feasible interval as reference. A target the actuator is not yet in must be enterable, or a
reference it could never reach would leave the actual mode waiting for ever) are
ranked by the estimated supply power p_S,ref Q_S + p_T Q_T + flow_penalty |Q_S| (Q at |v_ref|); the
current target is kept unless another mode is cheaper by max(hysteresis_W, hysteresis_rel |cost|).
No feasible mode: target = stop (the load cannot be handled within the limits).

Actual mode (5.3.2, Fig. 32; project rule): candidates are the target, then its fallbacks (the less
efficient modes of the same direction, ending with the inflow-outflow mode). The first candidate that is
feasible at the MEASURED (filtered) supply pressure is taken, by the physical constraints only (no
reference range: a tank-side mode accepts any supply pressure): the current actual mode with the minimum
allowed dp and p_max, a new one with target dp - reach_tolerance and p_max - enter_margin. A target that returns
flow to the supply is entered only when the measured supply is within recuperation_enter_band of the
line reference. If no candidate is feasible, the actual mode is stop: it waits for the supply pressure.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .config import Limits


@dataclass(frozen=True)
class ModeSpec:
    name: str
    direction: int  # +1 extending, -1 retracting, 0 stop
    a_on_supply: bool  # chamber A connected to the supply line (else tank line)
    b_on_supply: bool

    @property
    def is_stop(self) -> bool:
        return self.direction == 0


STOP = ModeSpec("STOP", 0, False, False)
MODES = {
    "STOP": STOP,
    "PTe": ModeSpec("PTe", +1, True, False),
    "PPe": ModeSpec("PPe", +1, True, True),
    "TPe": ModeSpec("TPe", +1, False, True),
    "TTe": ModeSpec("TTe", +1, False, False),
    "TPr": ModeSpec("TPr", -1, False, True),
    "PPr": ModeSpec("PPr", -1, True, True),
    "PTr": ModeSpec("PTr", -1, True, False),
    "TTr": ModeSpec("TTr", -1, False, False),
}


def _sides(m: ModeSpec, A_A: float, A_B: float):
    """(a_in, a_out, src_is_S, snk_is_S) of a moving mode."""
    if m.direction > 0:
        return A_A, A_B, m.a_on_supply, m.b_on_supply
    return A_B, A_A, m.b_on_supply, m.a_on_supply


def supply_flows(m: ModeSpec, speed: float, A_A: float, A_B: float) -> tuple[float, float]:
    """(Q_S, Q_T): flow drawn from the supply and from the tank line at |v| = speed (negative = returned)."""
    if m.is_stop:
        return 0.0, 0.0
    a_in, a_out, src_S, snk_S = _sides(m, A_A, A_B)
    qs = (a_in if src_S else 0.0) - (a_out if snk_S else 0.0)
    qt = (0.0 if src_S else a_in) - (0.0 if snk_S else a_out)
    return qs * speed, qt * speed


def supply_interval(m: ModeSpec, F: float, pT: float, lim: Limits, A_A: float, A_B: float,
                    reference: bool = True):
    """Interval (lo, hi) of feasible supply pressures of mode m, or None if infeasible.

    Constraints on the inlet pressure p_in, max(L1, L2) <= min(U1, U2):
      L1 = p_chamber_min (tank-fed inlet: p_chamber_min_tank),
      L2 = ((p_sink + dp_out) a_out + G)/a_in                       (outlet notch keeps dp_out)
      U1 = p_source - dp_in,  U2 = (p_max a_out + G)/a_in             (outlet chamber <= p_max)
    each pair written as c1 pS + c0 <= 0. With ``reference`` (choosing a supply reference) also
    pS_min <= pS <= pS_max; without it (checking a measured supply pressure) only the physical
    constraints count, so a mode that does not use the supply (TTe, TTr) accepts any supply pressure.
    """
    if m.is_stop:
        return (lim.pS_min, lim.pS_max) if reference else (-math.inf, math.inf)
    a_in, a_out, src_S, snk_S = _sides(m, A_A, A_B)
    G = F if m.direction > 0 else -F
    dp_in = lim.dp_in_supply if src_S else lim.dp_in_tank
    pmin = lim.p_chamber_min if src_S else lim.p_chamber_min_tank
    ss, ts = (1.0, 0.0) if src_S else (0.0, pT)  # p_src = ss pS + ts
    sk, tk = (1.0, 0.0) if snk_S else (0.0, pT)  # p_snk = sk pS + tk
    r = a_out / a_in
    U2 = (lim.p_max * a_out + G) / a_in
    lo, hi = (lim.pS_min, lim.pS_max) if reference else (-math.inf, math.inf)
    cons = (
        (-ss, pmin + dp_in - ts),  # L1 <= U1
        (0.0, pmin - U2),  # L1 <= U2
        (sk * r - ss, (tk + lim.dp_out) * r + G / a_in + dp_in - ts),  # L2 <= U1
        (sk, tk + lim.dp_out - lim.p_max),  # L2 <= U2
    )
    for c1, c0 in cons:
        if c1 > 1e-12:
            hi = min(hi, -c0 / c1)
        elif c1 < -1e-12:
            lo = max(lo, -c0 / c1)
        elif c0 > 0.0:
            return None
    if lo > hi:
        return None
    return (lo, hi)


def chamber_refs(m: ModeSpec, F: float, pS: float, pT: float, lim: Limits, A_A: float, A_B: float):
    """Chamber pressure references (pA_ref, pB_ref) of mode m at supply pS (the MBC_Orig rule).

    p_in = p_source - dp_in, but not above the value that puts the outlet chamber at p_max, and not
    below max(p_chamber_min (tank-fed: p_chamber_min_tank), the value that leaves dp_out over the outlet
    notch); the p_max bound wins.
    """
    a_in, a_out, src_S, snk_S = _sides(m, A_A, A_B)
    G = F if m.direction > 0 else -F
    p_src = pS if src_S else pT
    p_snk = pS if snk_S else pT
    dp_in = lim.dp_in_supply if src_S else lim.dp_in_tank
    U2 = (lim.p_max * a_out + G) / a_in
    L2 = ((p_snk + lim.dp_out) * a_out + G) / a_in
    p_in = min(p_src - dp_in, U2)
    p_in = max(p_in, lim.p_chamber_min if src_S else lim.p_chamber_min_tank, L2)
    p_in = min(p_in, U2)
    p_out = (p_in * a_in - G) / a_out
    if m.direction > 0:
        return p_in, p_out
    return p_out, p_in


def reference_supply(m: ModeSpec, interval, A_A: float, A_B: float) -> float:
    """Supply reference of a mode from its interval: lo if it draws supply flow, hi if it returns flow."""
    qs, _ = supply_flows(m, 1.0, A_A, A_B)
    return interval[1] if qs < 0.0 else interval[0]


@dataclass
class ModeEval:
    """A moving mode evaluated for the target choice."""

    mode: ModeSpec
    interval: tuple  # feasibility interval used for the choice (enter or stay limits)
    ref_interval: tuple  # interval with the reference limits (target dp, hard p_max), or = interval
    pS_ref: float
    Q_S: float
    Q_T: float
    cost: float


def evaluate_modes(names, staying: str | None, F: float, pT: float, speed: float, cfg) -> list[ModeEval]:
    """Feasible modes among ``names`` with their supply reference and cost; the mode ``staying`` (the
    one the actuator runs in) is checked with the stay limits, the others with the enter limits."""
    out = []
    for name in names:
        m = MODES[name]
        lim = cfg.lim_stay if name == staying else cfg.lim_enter
        iv = supply_interval(m, F, pT, lim, cfg.A_A, cfg.A_B)
        if iv is None:
            continue
        riv = supply_interval(m, F, pT, cfg.lim_ref, cfg.A_A, cfg.A_B)
        if riv is None:
            # kept only by the hysteresis (target dp no longer possible): the middle of the feasible
            # interval shares the margin between the inlet and the outlet notch
            mid = 0.5 * (iv[0] + iv[1])
            riv = (mid, mid)
        pS_ref = reference_supply(m, riv, cfg.A_A, cfg.A_B)
        qs, qt = supply_flows(m, speed, cfg.A_A, cfg.A_B)
        cost = pS_ref * qs + pT * qt + cfg.flow_penalty * abs(qs)
        out.append(ModeEval(m, iv, riv, pS_ref, qs, qt, cost))
    return out


def hysteresis_pick(costs: dict, current, cfg):
    """Key of the least cost, but keep ``current`` unless beaten by the hysteresis margin."""
    best = min(costs, key=costs.get)
    if current in costs and best != current:
        c = costs[current]
        if costs[best] > c - max(cfg.hyst_W, cfg.hyst_rel * abs(c)):
            return current
    return best


class TargetModeLogic:
    """Target mode of one actuator (5.3.2): the cheapest feasible mode with switching hysteresis."""

    def __init__(self, cfg, modes_ext, modes_ret):
        self.cfg = cfg
        self.modes = {+1: tuple(modes_ext), -1: tuple(modes_ret)}
        self.current = "STOP"
        self.pS_ref = cfg.pS_standby
        self.evals: list[ModeEval] = []

    def candidates(self, direction: int, F: float, pT: float, speed: float, in_mode: bool) -> list[ModeEval]:
        """ModeEvals of the direction's modes; ``in_mode``: the actual mode equals the current target."""
        staying = self.current if in_mode else None
        return evaluate_modes(self.modes[direction], staying, F, pT, speed, self.cfg)

    def update(self, enabled: bool, direction: int, F: float, pT: float, speed: float, in_mode: bool):
        if not enabled or direction == 0:
            self.current, self.pS_ref, self.evals = "STOP", self.cfg.pS_standby, []
            return self.current, self.pS_ref
        self.evals = self.candidates(direction, F, pT, speed, in_mode)
        if not self.evals:
            self.current, self.pS_ref = "STOP", self.cfg.pS_standby
            return self.current, self.pS_ref
        by = {e.mode.name: e for e in self.evals}
        name = hysteresis_pick({k: e.cost for k, e in by.items()}, self.current, self.cfg)
        self.current, self.pS_ref = name, by[name].pS_ref
        return self.current, self.pS_ref

    def force(self, name: str, pS_ref: float):
        """Set the target from outside (MBC_TwoActMod chooses the pair)."""
        self.current, self.pS_ref = name, pS_ref


def choose_pair(lists, currents, pT: tuple, cfg):
    """MBC_TwoActMod (6.1.7): the mode pair of two actuators on one supply with the least estimated power.

    ``lists[i]``: the ModeEval list of actuator i (enter/stay limits already applied), or None for an
    actuator that does not move (mode STOP, no constraint, no flow). Every pair of feasible modes (at most
    4 x 4 = 16 combinations of the four modes) gets the common supply interval (intersection), the common
    reference lo (net supply flow drawn) or hi (net flow returned), kept inside the intersection of the
    reference intervals when that is not empty (else the middle of the feasible intersection), and the
    cost p_S Q_S + sum p_T Q_T + flow_penalty |Q_S|.
    Returns (names, pS_common, table) or (None, None, table) when no pair is feasible.
    """
    opts = [lst if lst is not None else [None] for lst in lists]
    table = {}
    for e0 in opts[0]:
        for e1 in opts[1]:
            es = [e for e in (e0, e1) if e is not None]
            if not es:
                continue
            lo = max(e.interval[0] for e in es)
            hi = min(e.interval[1] for e in es)
            if lo > hi:
                continue
            rlo = max(lo, max(e.ref_interval[0] for e in es))
            rhi = min(hi, min(e.ref_interval[1] for e in es))
            qs = sum(e.Q_S for e in es)
            if rlo <= rhi:
                pS = rhi if qs < 0.0 else rlo
            else:  # no common pressure with the target dp everywhere: middle of the feasible one
                pS = 0.5 * (lo + hi)
            cost = pS * qs + sum(pT[i] * e.Q_T for i, e in enumerate((e0, e1)) if e is not None)
            cost += cfg.flow_penalty * abs(qs)
            key = (e0.mode.name if e0 else "STOP", e1.mode.name if e1 else "STOP")
            table[key] = (cost, pS)
    if not table:
        return None, None, table
    key = hysteresis_pick({k: v[0] for k, v in table.items()}, tuple(currents), cfg)
    return key, table[key][1], table


class ActualModeLogic:
    """Actual mode of one actuator (5.3.2, Fig. 32): the target if the measured supply allows it, else a
    feasible fallback of the same direction, else stop (waiting for the supply pressure)."""

    def __init__(self, cfg, fallbacks: dict):
        self.cfg = cfg
        self.fallbacks = fallbacks
        self.current = "STOP"

    def feasible(self, name: str, F: float, pS: float, pT: float) -> bool:
        cfg = self.cfg
        lim = cfg.lim_stay if name == self.current else cfg.lim_reach
        iv = supply_interval(MODES[name], F, pT, lim, cfg.A_A, cfg.A_B, reference=False)
        return iv is not None and iv[0] <= pS <= iv[1]

    def update(self, target: str, pS_line_ref: float, F: float, pS: float, pT: float) -> str:
        cfg = self.cfg
        if target == "STOP":
            self.current = "STOP"
            return self.current
        for name in (target,) + tuple(self.fallbacks.get(target, ())):
            if not self.feasible(name, F, pS, pT):
                continue
            if name == target and name != self.current:
                qs, _ = supply_flows(MODES[name], 1.0, cfg.A_A, cfg.A_B)
                if qs < 0.0 and pS < pS_line_ref - cfg.recup_band:
                    continue
            self.current = name
            return name
        self.current = "STOP"
        return self.current


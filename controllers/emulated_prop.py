"""Emulated proportional DVS controller (thesis section 6.1.5, eq. 9, Table 5).

Each control notch gets a proportional law of the position error e = x_ref - x, like the land of a
single-spool proportional valve:

    u_PA =  K_PA e,   u_AT = -K_AT e,   u_PB = -K_PB e,   u_BT =  K_BT e,   0 <= u <= 2^n - 1 (= 63)

K [1/m] is "the state used if the position error is one meter" (Table 5: lift 220/180/180/86, tilt
220/180/180/180). The control value u is an index into the notch's 64 states ordered by flow ("the
flows of the states at a certain pressure differential can be calculated and the states put in order. A
selector block is used to find the row that corresponds to the control value"): the DFCU state sent to
the valves is row u of that table. Extending (e > 0) opens PA and BT, retracting AT and PB.

What this controller assumes (the compensator is the plant's, not ours): the plant models an ideal
pressure compensator that holds ``compensator_dp`` over the meter-in notch (PA extending, PB
retracting), so the flow of a row depends only on the row: the rows are ordered by Kv1 dp^x1 of the
Appendix B valves at that dp (nominal direction, no choking: the compensator sets the dp, not the
absolute level). The tank notches use the set the tank-line rule picks (supply.toml [tank]).
The supply reference is load-sensing: the inflow chamber pressure + the compensator dp (1, Fig. 2: the
highest load pressure plus the offset that keeps the dp over the main spools; 3, Fig. 17: the compensator
of that actuator fully open), clipped to [supply_min, supply_max], standby when both inlets are closed.
Choices of the project (mbc.toml [emulated_prop]): u = floor(K e) (Simulink's default integer rounding;
|e| < 1/K keeps a notch closed); the flow estimate is the meter-in row's flow at the compensator dp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import numpy as np

from controllers.mbc.config import ValveParams
from controllers.mbc.controller import _act_meas, _pair
from machine import params
from machine.catalogue import ACTUATORS, DFCUS

N_STATES = 64


def flow_ordered_states(valves: ValveParams, row: int, dp: float) -> tuple[np.ndarray, np.ndarray]:
    """All 64 states of a DFCU sorted by flow Kv1 dp^x1 (stable); returns (states, flows)."""
    q = valves.kv1[row] * dp ** valves.x1[row]
    states = np.arange(N_STATES)
    bits = (states[:, None] >> np.arange(6)) & 1
    flows = bits @ q
    order = np.argsort(flows, kind="stable")
    return states[order].astype(np.int64), flows[order]


@dataclass(frozen=True)
class EmulatedPropActuatorOutput:
    uPA: int  # DFCU states (6-bit valve vectors)
    uAT: int
    uPB: int
    uBT: int
    cPA: int  # control values of eq. 9 (row indices 0..63)
    cAT: int
    cPB: int
    cBT: int
    error: float
    pS_ref: float
    Q_est: float

    @property
    def states(self):
        return (self.uPA, self.uAT, self.uPB, self.uBT)


@dataclass(frozen=True)
class EmulatedPropOutput:
    t: float
    lift: EmulatedPropActuatorOutput
    tilt: EmulatedPropActuatorOutput
    pS_ref_line: tuple[float, float]
    Q_est_line: tuple[float, float]
    supply: str

    def __getitem__(self, name):
        return getattr(self, name)

    def to_record(self) -> dict:
        rec = {"t": self.t}
        for a in ACTUATORS:
            o = getattr(self, a)
            for f in fields(o):
                rec[f"{a}.{f.name}"] = getattr(o, f.name)
        rec["line.pS_ref_A"], rec["line.pS_ref_B"] = self.pS_ref_line
        rec["line.Q_est_A"], rec["line.Q_est_B"] = self.Q_est_line
        return rec


class EmulatedPropController:
    """Eq. 9 for both actuators. ``step(x_ref, x, t)`` at the motion-control rate; ``process`` (1 ms)
    only keeps the latest chamber pressures for the load-sensing supply reference."""

    def __init__(self, P: dict | None = None, supply: str = "independent"):
        if P is None:
            P = params.load()
        if supply not in ("independent", "common"):
            raise ValueError(f"supply must be 'independent' or 'common', got {supply!r}")
        self.supply = supply
        e = P["mbc"]["emulated_prop"]
        pr = P["mbc"]["pressure"]
        if e["rounding"] not in ("floor", "round"):
            raise ValueError("mbc.emulated_prop.rounding must be 'floor' or 'round'")
        self._round = math.floor if e["rounding"] == "floor" else (lambda z: math.floor(z + 0.5))
        self.dp = float(e["compensator_dp_Pa"])
        self.pS_min, self.pS_max = pr["supply_min_Pa"], pr["supply_max_Pa"]
        self.pS_standby = pr["supply_standby_Pa"]
        self.gains = {a: np.array([e[f"{a}_K_{d}"] for d in DFCUS], dtype=float) for a in ACTUATORS}
        self.valves = {a: ValveParams.from_params(P, a) for a in ACTUATORS}
        self.tables = {}
        for a in ACTUATORS:
            rows = [flow_ordered_states(self.valves[a], r, self.dp) for r in range(4)]
            self.tables[a] = (np.array([s for s, _ in rows]), np.array([q for _, q in rows]))
        self.pressures = {a: (0.0, 0.0) for a in ACTUATORS}  # latest (pA, pB)
        self.last = None

    def process(self, measurement, t: float = float("nan")):
        ml, mt = _pair(measurement, "measurement")
        for a, m in zip(ACTUATORS, (ml, mt)):
            m = _act_meas(m)
            self.pressures[a] = (m.pA, m.pB)

    def control_values(self, actuator: str, error: float) -> tuple[int, int, int, int]:
        """Eq. 9 with clipping to [0, 63]: (c_PA, c_AT, c_PB, c_BT)."""
        K = self.gains[actuator]
        signs = (1.0, -1.0, -1.0, 1.0)
        out = []
        for k, s in zip(K, signs):
            c = self._round(k * s * error)
            out.append(int(min(max(c, 0), N_STATES - 1)))
        return tuple(out)

    def _actuator(self, a: str, x_ref: float, x: float) -> EmulatedPropActuatorOutput:
        e = float(x_ref) - float(x)
        c = self.control_values(a, e)
        states, flows = self.tables[a]
        u = tuple(int(states[r, c[r]]) for r in range(4))
        pA, pB = self.pressures[a]
        if c[0] > 0:
            p_load, q = pA, float(flows[0, c[0]])
        elif c[2] > 0:
            p_load, q = pB, float(flows[2, c[2]])
        else:
            p_load, q = None, 0.0
        if p_load is None:
            pS_ref = self.pS_standby
        else:
            pS_ref = min(max(p_load + self.dp, self.pS_min), self.pS_max)
        return EmulatedPropActuatorOutput(*u, *c, e, pS_ref, q)

    def step(self, x_ref, x, t: float = float("nan")) -> EmulatedPropOutput:
        """One step: x_ref, x = (lift, tilt) cylinder position reference and measurement [m]."""
        rl, rt = _pair(x_ref, "x_ref")
        xl, xt = _pair(x, "x")
        lo, ti = self._actuator("lift", rl, xl), self._actuator("tilt", rt, xt)
        if self.supply == "common":
            r = max(lo.pS_ref, ti.pS_ref)
            refs, q = (r, r), (lo.Q_est + ti.Q_est, 0.0)
        else:
            refs, q = (lo.pS_ref, ti.pS_ref), (lo.Q_est, ti.Q_est)
        self.last = EmulatedPropOutput(float(t), lo, ti, refs, q, self.supply)
        return self.last

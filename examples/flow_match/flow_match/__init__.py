"""Meter-in/meter-out flow matching of the DVS with a PI position loop and one fixed supply pressure.

A plug-in controller of the dh-hil-bench (docs/controllers.md), simpler than the thesis's MBC: per
control step (the scenario's motion step, asked of the bench) and actuator

    v_cmd = v_ref + kp (x_ref - x) + ki integral(x_ref - x)

then the direction's two DFCUs: extending, PA feeds the piston side A and BT lets the rod side B out;
retracting, PB feeds B and AT lets A out. Each DFCU gets the state (of its 64 valve combinations) whose
flow at the measured pressure difference is closest to the flow the velocity needs (A_in |v| into the inflow
chamber times ``in_margin``, so that an overrunning load, which the meter-out holds back, does not
cavitate the inflow chamber; A_out |v| out of the outflow chamber): the valves' measured parameters of eq. 3
in the nominal direction without choking, ``Q = sum_k Kv1_k dp^x1_k`` (the bench's machine parameters, thesis
Appendix B).
A meter-in DFCU stays closed when the supply is not ``dp_min_Pa`` above its chamber (it would let oil back
into the supply). Below ``deadband_m_s`` both stay closed (the load is held on closed seat valves). The
supply: both lines held at ``p_supply_Pa`` by the thesis's DHPMS controller (the bench's supply manager),
with the meter-in flows as its feedforward.
"""

from __future__ import annotations

import numpy as np

from controllers.base import Controller, Param

PA, AT, PB, BT = range(4)
STATES = ((np.arange(64)[:, None] >> np.arange(6)) & 1).astype(float)      # state -> its six valve bits


def dfcu_flows(kv: np.ndarray, x: np.ndarray, dp: float) -> np.ndarray:
    """The flow [m^3/s] of each of a DFCU's 64 states at the pressure difference ``dp`` [Pa] (>= 0)."""
    return STATES @ (kv * max(dp, 0.0) ** x)


def best_state(kv: np.ndarray, x: np.ndarray, dp: float, q: float) -> int:
    """The DFCU state whose flow at ``dp`` is closest to ``q`` [m^3/s]."""
    return int(np.argmin(np.abs(dfcu_flows(kv, x, dp) - q)))


class FlowMatch(Controller):
    """Flow matching of both DVS actuators (see the module doc)."""

    valves = "dvs"
    params_schema = {
        "kp": Param("number", 4.0, lo=0.0, lo_open=True, unit="1/s", doc="position gain"),
        "ki": Param("number", 2.0, lo=0.0, unit="1/s^2", doc="integral gain"),
        "p_supply_Pa": Param("number", 14.0e6, lo=2.0e6, hi=19.0e6, unit="Pa", doc="both supply lines"),
        "deadband_m_s": Param("number", 0.002, lo=0.0, unit="m/s", doc="below it the valves stay closed"),
        "dp_min_Pa": Param("number", 0.3e6, lo=0.0, unit="Pa", doc="least supply margin for a meter-in"),
        "v_max_m_s": Param("number", 0.15, lo=0.0, lo_open=True, unit="m/s", doc="velocity command limit"),
        "in_margin": Param("number", 1.5, lo=1.0, doc="meter-in flow over the flow the velocity needs"),
    }

    def __init__(self, ctx):
        super().__init__(ctx)
        prm, P = ctx.params, ctx.machine
        self.kp, self.ki = prm["kp"], prm["ki"]
        self.p_s, self.dead, self.dp_min, self.v_max, self.margin = (
            prm[k] for k in ("p_supply_Pa", "deadband_m_s", "dp_min_Pa", "v_max_m_s", "in_margin"))
        bore, rod = P["cylinders"]["common"]["bore_m"], P["cylinders"]["common"]["rod_m"]
        self.area_a = np.pi / 4 * bore ** 2
        self.area_b = self.area_a - np.pi / 4 * rod ** 2
        self.kv = {(a, n): (np.array(P["valves"][a][n]["Kv1"]), np.array(P["valves"][a][n]["x1"]))
                   for a in ("lift", "tilt") for n in ("PA", "AT", "PB", "BT", "ATs", "BTs")}
        self.every = max(1, int(round(ctx.motion_dt_s / ctx.dt_s)))
        self.ts = self.every * ctx.dt_s
        self.integral = np.zeros(2)
        self.q_in = np.zeros(2)
        self.states = np.zeros(8, dtype=int)
        self.p_ref = np.full(2, self.p_s)
        self.supply = ctx.supply_manager()
        self.log = ctx.channel("pi", {"e": "f8[2]", "v_cmd": "f8[2]", "q_in": "f8[2]", "dfcu": "i4[8]"},
                               units={"e": "m", "v_cmd": "m/s", "q_in": "m^3/s"},
                               description="position error, velocity command, meter-in flows, DFCU states a*4+d")

    def period(self, k: int) -> None:
        t = k * self.ctx.dt_s
        if k % self.every == 0 and self.ctx.take_step(t):
            self._step(t)
        lines = self.q_in if not self.ctx.common_supply else np.array([self.q_in.sum(), 0.0])
        self.supply.period(self.p_ref, lines)

    def _step(self, t: float) -> None:
        io = self.ctx.io
        x_ref, v_ref = self.ctx.reference(t)
        x, p = io.encoders.positions(), io.pressures.read_array()
        p_line = (p[0], p[0] if self.ctx.common_supply else p[1])
        p_t = p[6]
        zero_tank = p_t < 0.5e6                        # Appendix B's notches for a zero-pressure tank line
        e = x_ref - x
        self.integral = np.clip(self.integral + e * self.ts, -0.02, 0.02)
        v = np.clip(v_ref + self.kp * e + self.ki * self.integral, -self.v_max, self.v_max)
        on = np.zeros(48, dtype=bool)
        for a, name in enumerate(("lift", "tilt")):
            p_a, p_b = p[2 + 2 * a], p[3 + 2 * a]
            states = [0, 0, 0, 0]
            self.q_in[a] = 0.0
            if abs(v[a]) >= self.dead:
                if v[a] > 0:                           # extend: supply -> A, B -> tank
                    d_in, d_out, p_in, p_out, a_in, a_out = PA, BT, p_a, p_b, self.area_a, self.area_b
                else:                                  # retract: supply -> B, A -> tank
                    d_in, d_out, p_in, p_out, a_in, a_out = PB, AT, p_b, p_a, self.area_b, self.area_a
                out_set = ("ATs" if d_out == AT else "BTs") if zero_tank else ("AT" if d_out == AT else "BT")
                q_out = a_out * abs(v[a])
                states[d_out] = best_state(*self.kv[name, out_set], p_out - p_t, q_out)
                if p_line[a] - p_in > self.dp_min:
                    q_in = self.margin * a_in * abs(v[a])
                    states[d_in] = best_state(*self.kv[name, ("PA", "AT", "PB", "BT")[d_in]], p_line[a] - p_in, q_in)
                    self.q_in[a] = q_in
            for d, s in enumerate(states):
                on[a * 24 + d * 6:a * 24 + d * 6 + 6] = STATES[s] > 0
            self.states[a * 4:a * 4 + 4] = states
        io.valves.set_all(on)
        self.v_cst = v
        self.log.write({"e": e, "v_cmd": v, "q_in": self.q_in, "dfcu": self.states})

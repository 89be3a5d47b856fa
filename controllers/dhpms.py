"""DHPMS pressure controller (thesis section 5.5, Fig. 37, Table 4, eq. 4; Heikkilä et al. 2010).

Six decision instants per revolution: at each, one piston starts its pumping (delivery) stroke at bottom
dead centre and the opposite one its suction stroke at top dead centre. For that pair the controller
picks one of the seven mode combinations of Table 4 (pumping to T, A or B; suction from T, A or B; never
both to and from the same line) minimising the predicted supply line pressure error of eq. 4:

    |p_err| = | p_ref - p - (dV_est + dV_mode) / C_h |

where dV_est holds the volumes of the strokes still in progress (linear in shaft angle) and the
actuator flow estimate (from the valve controllers: the feedforward) over the new stroke. The chosen
modes become port valve windows in shaft angle: the line valve of a pumping stroke opens once the
chamber is pre-compressed to the line pressure, the suction valve once it is decompressed, and every
edge is advanced by the valve delay (section 5.5: "correct valve timing ... pre-compression and pressure
release ... compensate for valve delays"). The windows are what the DHPMS board executes (50 us board
in the lab, 4.4); this module is a pure algorithm: no I/O.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

TWO_PI = 2.0 * math.pi
T, A, B = 2, 0, 1                      # port index of a piston's valves: line A, line B, tank
PORT_NAME = {A: "A", B: "B", T: "T"}
#: Table 4: (pumping, suction) combinations allowed; AA and BB are not used
COMBINATIONS = ((T, T), (A, T), (B, T), (T, A), (B, A), (T, B), (A, B))


@dataclass
class PortCommand:
    """Port valve commands for the board: per valve (piston*3 + port) a mode and a shaft-angle window."""

    mode: np.ndarray = field(default_factory=lambda: np.zeros(18))   # 0 closed, 1 open, 2 window
    on: np.ndarray = field(default_factory=lambda: np.zeros(18))
    off: np.ndarray = field(default_factory=lambda: np.zeros(18))


class DHPMSController:
    """Mode choice by eq. 4 at the 6 decision instants per revolution, and valve timing in shaft angle."""

    def __init__(self, P: dict, common_supply: bool):
        dh, cfg = P["dhpms"], P["dhpms_control"]
        pis, pv = dh["pistons"], dh["port_valves"]
        self.n = pis["count"]
        self.v_disp = math.pi / 4.0 * pis["diameter_m"] ** 2 * pis["stroke_m"]
        self.v0 = pis["dead_volume_m3"]
        self.bulk = P["fluid"]["oil"]["bulk_modulus_Pa"]
        vline = P["supply"]["lines"]["volume_m3"]
        self.common = common_supply
        self.c_h = np.array([vline, vline]) / self.bulk           # supply line capacitances, 6.1.3
        if common_supply:
            self.c_h[:] = 2.0 * vline / self.bulk
        self.t_lead = pv["delay_s"] + 0.5 * pv["move_s"]          # valve delay compensation
        self.decision_lead = math.radians(cfg["decision_lead_deg"])
        self.min_gap = math.radians(cfg["min_gap_deg"])
        self.phase = TWO_PI * np.arange(self.n) / self.n          # eq. 8 phase shifts
        self.cmd = PortCommand()
        # each piston: (port of the stroke in progress, shaft angle where it started, 'pump'|'suck')
        self.stroke_port = np.full(self.n, T)
        self.stroke_kind = np.array(["pump" if i % 2 else "suck" for i in range(self.n)], dtype=object)
        self.stroke_start = np.zeros(self.n)
        self.deliver = np.full(self.n, T)                        # port of each piston's delivery stroke
        self.suck = np.full(self.n, T)                           # port of its suction stroke
        self.t_x = np.zeros(self.n)                               # pre-compression angle after BDC
        self.t_s = np.zeros(self.n)                               # decompression angle after TDC
        self._last_theta: float | None = None
        self.decisions = 0
        self.last_modes: tuple[int, int] = (T, T)
        for i in range(self.n):                                   # start idle: all open to tank
            self.cmd.mode[3 * i + T] = 1.0

    # ---------------------------------------------------------------- geometry
    def bdc(self, i: int) -> float:
        """Shaft angle of piston i's bottom dead centre (eq. 8: sin(theta + phase) = -1)."""
        return (1.5 * math.pi - self.phase[i]) % TWO_PI

    def _precompression_angle(self, dp: float, volume: float) -> float:
        """Crank angle from a dead centre over which the piston displaces C dp (pressure change dp)."""
        dv = volume / self.bulk * dp
        ratio = 1.0 - 2.0 * dv / self.v_disp
        if ratio <= -1.0:
            return math.pi
        return math.acos(max(-1.0, min(1.0, ratio)))

    # ---------------------------------------------------------------- control law
    def choose(self, p: np.ndarray, p_ref: np.ndarray, q_est: np.ndarray, theta: float, omega: float) -> tuple[int, int]:
        """Eq. 4 over the seven combinations of Table 4; returns (pumping port, suction port)."""
        dv_est = np.zeros(2)
        for i in range(self.n):                                    # strokes in progress, linear extrapolation
            port = self.stroke_port[i]
            if port == T:
                continue
            done = ((theta - self.stroke_start[i]) % TWO_PI) / math.pi
            remaining = max(0.0, 1.0 - done) * self.v_disp
            dv_est[port] += remaining if self.stroke_kind[i] == "pump" else -remaining
        t_stroke = math.pi / max(omega, 1e-6)
        dv_est -= q_est * t_stroke                                 # actuator flow until the stroke ends
        best, best_err = (T, T), math.inf
        for pump, suck in COMBINATIONS:
            dv_mode = np.zeros(2)
            if pump != T:
                dv_mode[pump] += self.v_disp
            if suck != T:
                dv_mode[suck] -= self.v_disp
            if self.common:
                total = dv_est.sum() + dv_mode.sum()
                err = abs(p_ref[0] - p[0] - total / self.c_h[0])
            else:
                err = float(np.linalg.norm(p_ref - p - (dv_est + dv_mode) / self.c_h))
            if err < best_err - 1e-9:
                best, best_err = (pump, suck), err
        return best

    def update(self, theta: float, omega: float, p_line: np.ndarray, p_ref: np.ndarray, q_est: np.ndarray,
               p_tank: float) -> bool:
        """Call at the measurement rate with the shaft angle [rad] and speed [rad/s], gauge line pressures,
        their references and the actuator flow estimates [m^3/s]. Returns True when the windows changed."""
        theta = theta % TWO_PI
        last = self._last_theta
        self._last_theta = theta
        if last is None or omega <= 0.0:
            return False
        changed = False
        swept = (theta - last) % TWO_PI
        for i in range(self.n):
            decide_at = (self.bdc(i) - self.decision_lead) % TWO_PI
            if 0.0 < (decide_at - last) % TWO_PI <= swept:
                pumping, suction = i, (i + self.n // 2) % self.n
                pump, suck = self.choose(np.asarray(p_line, float), np.asarray(p_ref, float),
                                         np.asarray(q_est, float), theta, omega)
                self._schedule(pumping, pump, "pump", p_line, p_tank, omega)
                self._schedule(suction, suck, "suck", p_line, p_tank, omega)
                self.last_modes = (pump, suck)
                self.decisions += 1
                changed = True
        return changed

    def _schedule(self, i: int, port: int, kind: str, p_line, p_tank: float, omega: float) -> None:
        """Plan piston i's stroke that starts at its next dead centre and rewrite its three valve windows.

        A piston's revolution is a delivery stroke [BDC, TDC) on port X and a suction stroke [TDC, BDC) on
        port S. X opens once the chamber is pre-compressed from p_S to p_X (only possible if p_X > p_S: the
        volume falls), S once it is decompressed from p_X to p_S (only if p_S < p_X); both close at the
        dead centre; every edge is advanced by the valve delay. X == S keeps that valve open throughout.
        """
        pressure = {A: p_line[0], B: p_line[0] if self.common else p_line[1], T: p_tank}
        bdc = self.bdc(i)
        tdc = (bdc + math.pi) % TWO_PI
        if kind == "pump":
            self.deliver[i] = port
            dp = pressure[port] - pressure[self.suck[i]]
            self.t_x[i] = self._precompression_angle(dp, self.v0 + self.v_disp) if dp > 0 else 0.0
            start = bdc
        else:
            self.suck[i] = port
            dp = pressure[self.deliver[i]] - pressure[port]
            self.t_s[i] = self._precompression_angle(dp, self.v0) if dp > 0 else 0.0
            start = tdc
        lead = omega * self.t_lead
        m = self.cmd
        x, sp = self.deliver[i], self.suck[i]
        for j in (A, B, T):
            m.mode[3 * i + j] = 0.0
        if x == sp:
            m.mode[3 * i + x] = 1.0
        else:
            m.mode[3 * i + x] = 2.0
            m.on[3 * i + x] = (bdc + max(self.t_x[i], self.min_gap) - lead) % TWO_PI
            m.off[3 * i + x] = (tdc - lead) % TWO_PI
            m.mode[3 * i + sp] = 2.0
            m.on[3 * i + sp] = (tdc + max(self.t_s[i], self.min_gap) - lead) % TWO_PI
            m.off[3 * i + sp] = (bdc - lead) % TWO_PI
        self.stroke_port[i] = port
        self.stroke_kind[i] = kind
        self.stroke_start[i] = start

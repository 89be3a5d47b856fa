"""DHPMS pressure controller (thesis section 5.5, Fig. 37, Table 4, eq. 4; Heikkilä et al. 2010).

Six decision instants per revolution: at each, one piston starts its pumping (delivery) stroke at bottom
dead centre and the opposite one its suction stroke at top dead centre. For that pair the controller
picks one of the seven mode combinations of Table 4 (pumping to T, A or B; suction from T, A or B; never
both to and from the same line) minimising the predicted supply line pressure error of eq. 4:

    |p_err| = | p_ref - p - (dV_est + dV_mode) / C_h |

where dV_est holds the volumes of the strokes still in progress (linear in shaft angle) and the
actuator flow estimate (from the valve controllers: the feedforward) until the new stroke ends. The
chosen modes become port valve windows in shaft angle (section 5.5: "correct valve timing ... to optimize
pre-compression and pressure release times and to compensate for valve delays"). At every dead centre
the chamber passes from the port of the ending stroke to the port of the next one, and the piston itself
brings it to the next port's pressure, so that no compressed oil is throttled:

* the pressure must change the way the piston moves after the dead centre (rise after BDC, fall after
  TDC): the next port opens late, once the chamber is pre-compressed (or decompressed) to its pressure;
* it must change the other way (fall at BDC: motoring, or transforming from a high line to a low one;
  rise at TDC): the ending stroke's port closes early, so that the chamber is released (or
  pre-compressed) by the piston's motion before the dead centre, and the next port opens at it.

Both angles come from eq. 8 and the oil's density law (``plant_rt.fluid``: W = V (1 + p/B) per node) with
the dead volume and bulk modulus of machine/data; every edge is advanced by the valve delay. The windows
are what the DHPMS board executes (50 us board in the lab, 4.4); this module is a pure algorithm: no I/O.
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
        self.min_gap = math.radians(cfg["min_gap_deg"])
        self.pressure_release = bool(cfg["pressure_release"])
        strokes = cfg["priority_band_strokes"]
        if not strokes >= 0.0:
            raise ValueError(f"dhpms_control.priority_band_strokes must be >= 0 (0: eq. 4 alone); got {strokes}")
        self.band = strokes * self.v_disp / self.c_h[0] if strokes > 0.0 else math.inf
        # a decision comes early enough for the widest timing angle a line can need (at its relief pressure)
        p_top = P["supply"]["relief"]["crack_Pa"]
        self.timing_reserve = max(self.transition_angle(p_top, 0.0, "bdc"), self.transition_angle(0.0, p_top, "tdc"))
        self.decision_lead = math.radians(cfg["decision_lead_deg"]) + self.timing_reserve
        if self.decision_lead >= TWO_PI / self.n:
            raise ValueError(f"dhpms_control.decision_lead_deg: {cfg['decision_lead_deg']} deg + the "
                             f"{math.degrees(self.timing_reserve):.1f} deg of pre-compression at the relief "
                             f"pressure must stay below the {360 / self.n:.0f} deg between decisions")
        self.phase = TWO_PI * np.arange(self.n) / self.n          # eq. 8 phase shifts
        self.decide_at = [(self.bdc(i) - self.decision_lead) % TWO_PI for i in range(self.n)]
        self.cmd = PortCommand()
        # each piston: (port of the stroke in progress, shaft angle where it started, 'pump'|'suck')
        # (lists: read and written per decision in scalars)
        self.stroke_port = [T] * self.n
        self.stroke_kind = ["pump" if i % 2 else "suck" for i in range(self.n)]
        self.stroke_start = [0.0] * self.n
        self.deliver = [T] * self.n                              # port of each piston's delivery stroke
        self.suck = [T] * self.n                                 # port of its suction stroke
        # per piston and dead centre: the ending port closes `close` before it, the next opens `open` after
        self.bdc_close = np.zeros(self.n)
        self.bdc_open = np.zeros(self.n)
        self.tdc_close = np.zeros(self.n)
        self.tdc_open = np.zeros(self.n)
        self._last_theta: float | None = None
        self.decisions = 0
        self.last_modes: tuple[int, int] = (T, T)
        for i in range(self.n):                                   # start idle: all open to tank
            self.cmd.mode[3 * i + T] = 1.0

    # ---------------------------------------------------------------- geometry
    def bdc(self, i: int) -> float:
        """Shaft angle of piston i's bottom dead centre (eq. 8: sin(theta + phase) = -1)."""
        return (1.5 * math.pi - self.phase[i]) % TWO_PI

    def transition_angle(self, p_from: float, p_to: float, dead_centre: str) -> float:
        """Crank angle [rad] over which the piston alone takes the closed chamber from p_from (the ending
        stroke's port) to p_to (the next one's) at a dead centre ('bdc' or 'tdc'), gauge pressures [Pa].

        The chamber holds W = V (1 + p/B) (plant_rt.fluid); at the dead centre its volume is V_dc (V0 + V_disp
        at BDC, V0 at TDC), and eq. 8 displaces V_disp (1 - cos a)/2 over an angle a either side of it.
        On either side, the chamber at the dead centre holds the low pressure at BDC (its largest volume)
        and the high one at TDC, so the volume to displace is V_dc |p_dc - p_away| / (B + p_away).
        """
        if dead_centre == "bdc":
            v_dc, p_dc, p_away = self.v0 + self.v_disp, min(p_from, p_to), max(p_from, p_to)
        else:
            v_dc, p_dc, p_away = self.v0, max(p_from, p_to), min(p_from, p_to)
        dv = v_dc * abs(p_dc - p_away) / (self.bulk + p_away)
        ratio = 1.0 - 2.0 * dv / self.v_disp
        if ratio <= -1.0:
            return math.pi
        return math.acos(min(1.0, ratio))

    def _edges(self, p_from: float, p_to: float, dead_centre: str) -> tuple[float, float]:
        """(close before, open after) the dead centre [rad] for the passage from p_from to p_to.

        After BDC the volume falls, after TDC it grows: a change that way is made after the dead centre by
        opening the next port late (pre-compression, decompression); a change the other way before it, by
        closing the ending port early (pressure release at BDC, pre-compression at TDC). The two edges
        are at least ``min_gap`` apart (no cross-flow between ports).
        """
        rising = p_to > p_from
        angle = self.transition_angle(p_from, p_to, dead_centre)
        after = rising if dead_centre == "bdc" else not rising
        if after or not self.pressure_release:
            close, open_ = 0.0, (angle if after else 0.0)
        else:
            close, open_ = angle, 0.0
        if close + open_ < self.min_gap:
            open_ = self.min_gap - close
        return close, open_

    # ---------------------------------------------------------------- control law
    def choose(self, p: np.ndarray, p_ref: np.ndarray, q_est: np.ndarray, theta: float, omega: float,
               horizon: float | None = None) -> tuple[int, int]:
        """Eq. 4 over the seven combinations of Table 4; returns (pumping port, suction port). ``horizon``:
        the shaft angle from ``theta`` to the end of the strokes being decided (default half a turn).

        Two lines: eq. 4 first on the predicted errors limited to +-``band`` (``priority_band_strokes``
        strokes' pressure step), then on the full errors among the combinations that tie. A line within
        the band of its reference is so held before the strokes go to a line further off (a reference
        step of 11 MPa is 14 strokes of charging): the norm alone gives every stroke to the line with
        the largest error, and a line whose reference is below that error is starved meanwhile.
        """
        dv0 = dv1 = 0.0
        v_disp, n = self.v_disp, self.n
        for i in range(n):                                         # strokes in progress, linear extrapolation
            port = self.stroke_port[i]
            if port == T:
                continue
            done = ((theta - self.stroke_start[i]) % TWO_PI) / math.pi
            remaining = max(0.0, 1.0 - done) * v_disp
            if self.stroke_kind[i] != "pump":
                remaining = -remaining
            if port == A:
                dv0 += remaining
            else:
                dv1 += remaining
        t_stroke = (math.pi if horizon is None else horizon) / max(omega, 1e-6)
        dv0 -= float(q_est[0]) * t_stroke                          # actuator flow until the stroke ends
        dv1 -= float(q_est[1]) * t_stroke
        c0, c1 = float(self.c_h[0]), float(self.c_h[1])
        r0 = float(p_ref[0]) - float(p[0])
        r1 = float(p_ref[1]) - float(p[1])
        band = self.band
        best, best_cost = (T, T), (math.inf, math.inf)
        for pump, suck in COMBINATIONS:
            m0 = m1 = 0.0
            if pump == A:
                m0 += v_disp
            elif pump == B:
                m1 += v_disp
            if suck == A:
                m0 -= v_disp
            elif suck == B:
                m1 -= v_disp
            if self.common:
                err = abs(r0 - (dv0 + dv1 + m0 + m1) / c0)
                cost = (err, err)
            else:
                e0 = r0 - (dv0 + m0) / c0
                e1 = r1 - (dv1 + m1) / c1
                b0 = min(max(e0, -band), band)
                b1 = min(max(e1, -band), band)
                cost = (math.sqrt(b0 * b0 + b1 * b1), math.sqrt(e0 * e0 + e1 * e1))
            if cost[0] < best_cost[0] - 1.0 or (cost[0] <= best_cost[0] + 1.0 and cost[1] < best_cost[1] - 1.0):
                best, best_cost = (pump, suck), cost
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
        for i, decide_at in enumerate(self.decide_at):
            if 0.0 < (decide_at - last) % TWO_PI <= swept:
                pumping, suction = i, (i + self.n // 2) % self.n
                to_bdc = (self.bdc(i) - theta) % TWO_PI
                pump, suck = self.choose(p_line, p_ref, q_est, theta, omega, horizon=to_bdc + math.pi)
                self._schedule(pumping, pump, "pump", p_line, p_tank, omega)
                self._schedule(suction, suck, "suck", p_line, p_tank, omega)
                self.last_modes = (pump, suck)
                self.decisions += 1
                changed = True
        return changed

    def _schedule(self, i: int, port: int, kind: str, p_line, p_tank: float, omega: float) -> None:
        """Plan piston i's stroke that starts at its next dead centre and rewrite its three valve windows.

        A piston's revolution is a delivery stroke [BDC, TDC) on port X and a suction stroke [TDC, BDC) on
        port S. At BDC the chamber passes from p_S to p_X, at TDC from p_X to p_S (``_edges``); the passage
        at the coming dead centre uses the new port, the one at the following dead centre the port of
        the stroke after it as far as it is known (the same as the present one; the next decision
        rewrites it). Every edge is advanced by the valve delay. X == S keeps that valve open throughout.
        """
        p_a = float(p_line[0])
        pressure = (p_a, p_a if self.common else float(p_line[1]), float(p_tank))    # indexed by A, B, T
        bdc = self.bdc(i)
        tdc = (bdc + math.pi) % TWO_PI
        if kind == "pump":
            self.deliver[i] = port
            start = bdc
        else:
            self.suck[i] = port
            start = tdc
        x, sp = self.deliver[i], self.suck[i]
        self.bdc_close[i], self.bdc_open[i] = self._edges(pressure[sp], pressure[x], "bdc")
        self.tdc_close[i], self.tdc_open[i] = self._edges(pressure[x], pressure[sp], "tdc")
        lead = omega * self.t_lead
        m = self.cmd
        for j in (A, B, T):
            m.mode[3 * i + j] = 0.0
        if x == sp:
            m.mode[3 * i + x] = 1.0
        else:
            m.mode[3 * i + x] = 2.0
            m.on[3 * i + x] = (bdc + self.bdc_open[i] - lead) % TWO_PI
            m.off[3 * i + x] = (tdc - self.tdc_close[i] - lead) % TWO_PI
            m.mode[3 * i + sp] = 2.0
            m.on[3 * i + sp] = (tdc + self.tdc_open[i] - lead) % TWO_PI
            m.off[3 * i + sp] = (bdc - self.bdc_close[i] - lead) % TWO_PI
        self.stroke_port[i] = port
        self.stroke_kind[i] = kind
        self.stroke_start[i] = start

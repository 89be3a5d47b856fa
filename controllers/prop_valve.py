"""Proportional valve controller (thesis section 5.2, Fig. 26; flow sharing 7.2).

v_cst -> spool command through the inverse of velocity maps measured in situ (the command/velocity
charts of Fig. 26: "roughly the inverse of the spool geometry", no internal model); the flow estimate
purely from v_cst and the cylinder areas; flow sharing that scales both actuators' references together
when the DHPMS would saturate; and the electronic load-sensing pressure reference for the DHPMS (the
inflow chamber's pressure plus a margin).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass
class VelocityMap:
    """Measured steady velocity against spool command for one actuator, both directions (Fig. 26)."""

    commands: np.ndarray          # ascending commands in [-1, 1]
    velocities: np.ndarray        # measured velocities [m/s] at those commands

    def command_for(self, v: float) -> float:
        """Inverse map by linear interpolation over the monotone part (0 at v = 0)."""
        c = np.concatenate([self.commands, [0.0]])
        w = np.concatenate([self.velocities, [0.0]])
        order = np.argsort(w)
        w, c = w[order], c[order]
        return float(np.interp(v, w, c))


@dataclass
class PropOutput:
    spool: np.ndarray
    pS_ref: np.ndarray
    Q_est: np.ndarray
    v_cmd: np.ndarray
    flow_share: float = 1.0


@dataclass
class ProportionalValveController:
    maps: list[VelocityMap]
    area_a: float
    area_b: float
    q_max: float
    common: bool
    ls_margin: float
    standby: float
    p_max: float
    share_limit: float
    deadband: float
    last: PropOutput | None = field(default=None, init=False)

    @classmethod
    def from_params(cls, P: dict, maps: list[VelocityMap], common: bool) -> "ProportionalValveController":
        c = P["control"]["proportional"]
        cy, dh = P["cylinders"]["common"], P["dhpms"]
        aa = math.pi / 4 * cy["bore_m"] ** 2
        ab = aa - math.pi / 4 * cy["rod_m"] ** 2
        pis = dh["pistons"]
        q_max = pis["count"] * math.pi / 4 * pis["diameter_m"] ** 2 * pis["stroke_m"] * dh["shaft"]["speed_rpm"] / 60
        return cls(maps, aa, ab, q_max, common, c["ls_margin_Pa"], c["standby_Pa"], c["max_pressure_Pa"],
                   c["flow_share_limit"], c["deadband_m_s"])

    def step(self, v_cst, p_a, p_b) -> PropOutput:
        """Spool commands, pressure references and flow estimates from v_cst [m/s] and the measured
        chamber pressures (gauge Pa) of both actuators."""
        v = np.where(np.abs(v_cst) < self.deadband, 0.0, np.asarray(v_cst, float))
        q = np.where(v >= 0.0, v * self.area_a, -v * self.area_b)
        share = 1.0
        if q.sum() > self.share_limit * self.q_max:
            share = self.share_limit * self.q_max / q.sum()
        v = v * share
        q = q * share
        spool = np.array([self.maps[a].command_for(v[a]) if v[a] != 0.0 else 0.0 for a in range(2)])
        load = np.where(v > 0.0, p_a, np.where(v < 0.0, p_b, 0.0))
        ref = np.clip(np.asarray(load, float) + self.ls_margin, self.standby, self.p_max)
        ref = np.where(v == 0.0, self.standby, ref)
        if self.common:
            ref[:] = ref.max()
        self.last = PropOutput(spool, ref, q, v, share)
        return self.last

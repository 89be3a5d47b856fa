"""Upper level position control (thesis section 5.1, Fig. 25, eq. 1).

For each actuator: P feedback through a first-order lag (PT1, discretised with Tustin's approximation)
plus velocity feedforward (gain 0.6) of the reference's numerical derivative; the output is the core
level's velocity reference v_cst. Following Linjama (1998), the gain is set from the lowest natural
frequency of the system and a target damping by eq. 1,

    Kp = 1 / (4 xi^2 (2 / omega_min)),

which is the damping condition of the loop P -> PT1 -> integrating actuator when the PT1 time constant
is tau = 2/omega_min (characteristic tau s^2 + s + Kp = 0, xi = 1/(2 sqrt(Kp tau))): the lag's pole sits
at half the lowest natural frequency. With xi = 0.7 and omega_min = 17 rad/s, Kp = 4.22 1/s.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def gain_eq1(omega_min: float, xi: float) -> float:
    """Eq. 1: Kp = 1 / (4 xi^2 (2 / omega_min))."""
    return 1.0 / (4.0 * xi * xi * (2.0 / omega_min))


@dataclass
class PositionController:
    """Two-actuator PT1-filtered P control with velocity feedforward at the motion-control step ts."""

    kp: float
    tau: float
    ts: float
    kff: float = 0.6
    v_max: float | None = None

    def __post_init__(self):
        # Tustin: y/u = 1/(tau s + 1), s = 2/ts (z-1)/(z+1) -> y_k = a y_{k-1} + b (u_k + u_{k-1})
        self._a = (2.0 * self.tau - self.ts) / (2.0 * self.tau + self.ts)
        self._b = self.ts / (2.0 * self.tau + self.ts)
        self.reset()

    @classmethod
    def from_params(cls, P: dict, omega_min: float | None = None, ts: float | None = None) -> "PositionController":
        c = P["control"]["position"]
        w = omega_min or c["omega_min_rad_s"]
        return cls(kp=gain_eq1(w, c["damping"]), tau=2.0 / w, ts=ts or P["control"]["rates"]["motion_s"],
                   kff=c["feedforward_gain"], v_max=c["v_max_m_s"])

    def reset(self, x: np.ndarray | None = None) -> None:
        self._u_prev = np.zeros(2)
        self._y = np.zeros(2)
        self._ref_prev: np.ndarray | None = None

    def step(self, x_ref, x) -> np.ndarray:
        """New v_cst [m/s] from the position references and the measured positions [m]."""
        x_ref = np.asarray(x_ref, float)
        u = self.kp * (x_ref - np.asarray(x, float))
        self._y = self._a * self._y + self._b * (u + self._u_prev)
        self._u_prev = u
        ff = np.zeros(2) if self._ref_prev is None else (x_ref - self._ref_prev) / self.ts
        self._ref_prev = x_ref
        v = self._y + self.kff * ff
        if self.v_max is not None:
            v = np.clip(v, -self.v_max, self.v_max)
        return v

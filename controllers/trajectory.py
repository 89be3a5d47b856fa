"""Reference trajectories of the thesis and inverse kinematics to cylinder position references.

Sections 5 (Fig. 23: look-up tables of tip x, y; inverse kinematics), 6.1.9 (circle at constant peripheral
velocity, no start/end smoothing), 7.1 (steps of +-2/4/8/16 mm in actuator space towards the two test
points; trapezoids), 7.3 (circle CW and CCW at three speeds, Fig. 58). A trajectory is a function of time
returning the two cylinder position references [m]; the geometry is the boom's (machine/data/boom.toml), the
same one the machine is built to.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from machine import boom

SPEEDS = ("fast", "medium", "slow")
DIRECTIONS = ("cw", "ccw")


class Kinematics:
    """Tip (x, y) <-> joints <-> cylinder piston positions of the boom geometry."""

    def __init__(self, P: dict):
        self.g = boom.geometry_vector(P)

    def cylinders_from_tip(self, x: float, y: float) -> tuple[float, float]:
        q1, q2 = boom.tip_inverse(self.g, x, y)
        x1, _, x2, _ = boom.cylinder_positions(self.g, q1, q2)
        return x1, x2

    def tip_from_cylinders(self, x1: float, x2: float) -> tuple[float, float]:
        q1, q2 = boom.joints_from_cylinders(self.g, x1, x2)
        return boom.tip_position(self.g, q1, q2)


@dataclass
class Circle:
    """Circular tip path at constant peripheral velocity (6.1.9), the thesis's CW or CCW (7.3; in the tip frame
    the senses machine/data/boom.toml [circle] thesis_cw_sense gives), starting at start_angle."""

    kin: Kinematics
    centre: tuple[float, float]
    radius: float
    period: float
    direction: str = "cw"
    start_angle: float = 0.0
    hold_before: float = 1.0
    hold_after: float = 1.0
    sense: float = -1.0           # the tip frame's sense of the thesis's CW: -1 clockwise, +1 counter-clockwise

    @classmethod
    def from_params(cls, P: dict, speed: str = "medium", direction: str = "cw", period: float | None = None,
                    hold_before: float = 1.0, hold_after: float = 1.0) -> "Circle":
        if speed not in SPEEDS:
            raise ValueError(f"trajectory speed must be one of {', '.join(SPEEDS)}; got {speed!r}")
        if direction not in DIRECTIONS:
            raise ValueError(f"trajectory.direction must be one of {', '.join(DIRECTIONS)}; got {direction!r}")
        c = P["boom"]["circle"]
        senses = {"cw": -1.0, "ccw": 1.0}
        if c["thesis_cw_sense"] not in senses:
            raise ValueError(f"boom.circle.thesis_cw_sense must be 'cw' or 'ccw'; got {c['thesis_cw_sense']!r}")
        return cls(Kinematics(P), tuple(c["centre_m"]), c["radius_m"], period or c[f"{speed}_period_s"], direction,
                   math.radians(c["start_angle_deg"]), hold_before, hold_after, senses[c["thesis_cw_sense"]])

    @property
    def duration(self) -> float:
        return self.hold_before + self.period + self.hold_after

    def tip(self, t: float) -> tuple[float, float]:
        s = min(max(t - self.hold_before, 0.0), self.period) / self.period
        sign = self.sense if self.direction == "cw" else -self.sense
        a = self.start_angle + sign * 2.0 * math.pi * s
        return self.centre[0] + self.radius * math.cos(a), self.centre[1] + self.radius * math.sin(a)

    def __call__(self, t: float) -> tuple[float, float]:
        return self.kin.cylinders_from_tip(*self.tip(t))


@dataclass
class Steps:
    """Position steps in actuator space towards a test point (7.1): one actuator at a time.

    The reference of ``actuator`` (0 lift, 1 tilt) starts ``offset`` [m] away from the point's cylinder
    position and steps onto it at ``t_step``; the other actuator holds the point.
    """

    kin: Kinematics
    point: tuple[float, float]
    actuator: int
    offset: float
    t_step: float = 1.0
    duration: float = 4.0

    def __call__(self, t: float) -> tuple[float, float]:
        ref = list(self.kin.cylinders_from_tip(*self.point))
        if t < self.t_step:
            ref[self.actuator] += self.offset
        return ref[0], ref[1]


@dataclass
class Trapezoid:
    """Trapezoidal velocity profile of one actuator from a test point (7.1, Fig. 51): out and back."""

    kin: Kinematics
    point: tuple[float, float]
    actuator: int
    stroke: float = 0.1
    velocity: float = 0.05
    ramp: float = 0.5
    t_start: float = 1.0
    pause: float = 1.0

    @property
    def duration(self) -> float:
        return self.t_start + 2 * self._move_time() + self.pause + 1.0

    def _move_time(self) -> float:
        return abs(self.stroke) / self.velocity + self.ramp

    def _profile(self, tau: float) -> float:
        """Distance travelled after tau into one move of |stroke| at |velocity| with linear ramps."""
        T = self._move_time()
        v, r = self.velocity, self.ramp
        tau = min(max(tau, 0.0), T)
        if tau < r:
            return 0.5 * v / r * tau * tau
        if tau < T - r:
            return 0.5 * v * r + v * (tau - r)
        return abs(self.stroke) - 0.5 * v / r * (T - tau) ** 2

    def __call__(self, t: float) -> tuple[float, float]:
        ref = list(self.kin.cylinders_from_tip(*self.point))
        T = self._move_time()
        sign = 1.0 if self.stroke >= 0 else -1.0
        tau = t - self.t_start
        d = self._profile(tau) if tau < T + self.pause else abs(self.stroke) - self._profile(tau - T - self.pause)
        ref[self.actuator] += sign * d
        return ref[0], ref[1]


def step_offsets(P: dict) -> list[float]:
    """The step sizes of 7.1: +-2, 4, 8, 16 mm."""
    return [s * 1e-3 * sign for s in (2, 4, 8, 16) for sign in (1, -1)]


def numerical_derivative(previous: np.ndarray | None, current: np.ndarray, dt: float) -> np.ndarray:
    """Backward difference of a reference, the velocity feedforward of 5.1."""
    if previous is None:
        return np.zeros_like(current)
    return (current - previous) / dt

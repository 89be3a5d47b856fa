"""Step responses of 7.1 with the MBC at both test points (200 kg): stable, settling inside the velocity
hysteresis band, no large overshoot, the other actuator held.

Why the band: the MBC stops an actuator when its velocity reference falls below 2 mm/s and restarts it above
4 mm/s (5.3.2, velocity hysteresis); with the position gain Kp of eq. 1 (~4.2 1/s) a residual error of
2 mm/s / Kp ~ 0.5 mm to 4 mm/s / Kp ~ 0.95 mm is where the motion stops.
"""

from __future__ import annotations

import numpy as np
import pytest

from controllers.trajectory import Kinematics, Steps
from hil.lockstep import ClosedLoop, RunSpec
from machine import params

P = params.load()
CASES = [("low_frequency_m", 0, 0.004), ("low_frequency_m", 0, -0.004), ("low_frequency_m", 0, 0.016),
         ("low_frequency_m", 1, -0.008), ("low_frequency_m", 1, 0.004),
         ("high_frequency_m", 0, -0.004), ("high_frequency_m", 1, -0.004), ("high_frequency_m", 1, 0.004)]


@pytest.mark.parametrize("point,actuator,offset", CASES)
def test_step_settles_inside_the_hysteresis_band(point, actuator, offset):
    kin = Kinematics(P)
    pt = tuple(P["boom"]["test_points"][point])
    # 4 s after the step: with the measured machine's viscous friction (cylinders.toml) the 16 mm lift step at
    # the low-frequency point comes within 1.2 mm in 2 s and within 0.4 mm in 3.5 s
    tr = Steps(kin, pt, actuator, offset, t_step=0.5, duration=4.5)
    r = ClosedLoop(RunSpec(controller="mbc_orig", load_kg=200.0, trajectory=tr, duration_s=4.5), P).run()
    err = r.log["x_ref"] - r.log["x"]
    e, other = err[:, actuator], err[:, 1 - actuator]
    after = e[500:]                                        # from the step on (the reference jumps by -offset)
    assert np.abs(e[-500:]).max() < 0.95e-3                # settled in the band, no limit cycle
    overshoot = np.max(np.sign(offset) * after)            # error of the step's own sign: beyond the point
    # the DVS system has the lower damping (7.1, Fig. 50-51: "seen from the overshoot"): at the low-frequency
    # point a 4 mm tilt step overshoots 1.9 mm with the motion step applied in its own period, 2.3-2.4 mm with it
    # applied 1-5 ms later (control.rates.motion_latency_s)
    assert overshoot < 0.6 * abs(offset) + 0.95e-3
    assert np.abs(other[500:]).max() < 2e-3                # the other actuator stays at its point

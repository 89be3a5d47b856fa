"""Two supply lines on one DHPMS (5.5, 7.2 Figs. 52-53): a reference step on one line leaves the other held."""

import math

import numpy as np

from hil.lockstep import ClosedLoop, RunSpec
from machine import params

P = params.load()
X0 = (0.8046, 0.5087)          # the fast CW circle's pose where the lift reverses (200 kg, t = 2.8 s)
T_LIFT = 0.8                   # the lift starts retracting (TPr on its 200 kg load, ~12 MPa) at this time


class Restart:
    """The tilt retracts at 110 mm/s (after a 0.3 s ramp) while the lift holds, then the lift retracts too
    (ramp to 60 mm/s over 0.3 s from T_LIFT): the lift's line steps from the standby to its TPr pressure."""

    duration = 1.6

    @staticmethod
    def _ramp(t: float, t0: float, v: float, rise: float = 0.3) -> float:
        if t <= t0:
            return 0.0
        if t < t0 + rise:
            return 0.5 * v * (t - t0) ** 2 / rise
        return v * (t - t0 - 0.5 * rise)

    def __call__(self, t: float) -> tuple[float, float]:
        return X0[0] + self._ramp(t, T_LIFT, -0.06), X0[1] + self._ramp(t, 0.1, -0.11)


def test_the_tilt_line_is_held_while_the_lift_line_charges_its_restart():
    loop = ClosedLoop(RunSpec(controller="mbc_orig", supply="independent", load_kg=200.0, trajectory=Restart(),
                              duration_s=Restart.duration), P)
    r = loop.run()
    t, ref, line = r.t, r.log["p_ref"], r.log["p_line"]
    stroke = loop.stack.controller.dhpms.v_disp / loop.stack.controller.dhpms.c_h[0]     # 0.76 MPa
    jump = np.flatnonzero((ref[1:, 0] - ref[:-1, 0]) > 5e6)
    assert jump.size, "the lift's line reference steps up to its TPr pressure"
    k0 = jump[0] + 1
    assert ref[k0, 0] > 9e6 and line[k0, 0] < 3e6
    # Band: eq. 4 holds a line within half a stroke's pressure step of its reference, and the actuator flow
    # the controller's flow estimate misses over a decision's horizon (a third of a turn, 20 ms at 1000 rpm:
    # 15 l/min for 20 ms is 0.76 MPa on the line) adds up to another stroke: the tilt line stays within
    # 1.5 strokes (1.1 MPa) of its reference from the lift's step for the 0.3 s of charging and after.
    held = slice(k0, k0 + 300)
    off = np.abs(ref[held, 1] - line[held, 1]).max()
    assert off < 1.5 * stroke, f"tilt line {off / 1e6:.2f} MPa off its reference while the lift line charges"
    # the lift line reaches its band: the DHPMS's 30 l/min less the tilt's ~15 l/min charge 11 MPa on 6.6 dm^3
    # (73 cm^3) in 0.3 s, the margin for the lift's own flow once it moves
    reached = np.flatnonzero(np.abs(ref[k0:, 0] - line[k0:, 0]) < stroke)
    assert reached.size and t[k0 + reached[0]] - t[k0] < 0.45
    assert math.isfinite(r.tracking()["tilt_max_mm"])

"""On/off valve actuation: the DVS coil and the armature's delay and rate-limited movement.

Section 6.1.4 / App. C model a valve as a delay plus a rate limiter (open 6 + 4 ms, close 10 + 5 ms for the
DVS; 1 + 0.5 ms for the DHPMS port valves). Section 4.2 adds the drive: a 4 ms 48 V boost, then 12 V hold.
The coil here is a first-order R-L circuit whose current pulls the armature in above ``i_pull`` and lets
it drop below ``i_drop``; the electrical time to those thresholds is part of the delays above (see
machine/data/dvs.toml), so a nominal drive reproduces the thesis's switching times while a missing boost or a
lost hold are real faults. Event times are resolved inside an integration step, so the valve's motion
does not depend on the step size.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def ramp(y, target, dt, rate_open, rate_close):
    """Armature opening after moving for dt toward target (1 open, 0 closed) at the rate limits."""
    if dt <= 0.0:
        return y
    if target > 0.5:
        y += rate_open * dt
        return 1.0 if y > 1.0 else y
    y -= rate_close * dt
    return 0.0 if y < 0.0 else y


@njit(cache=True, inline="always")
def armature_step(y, target, pending, timer, h, rate_open, rate_close):
    """Move the armature over one step h; a running delay (timer > 0) ends inside the step at t = timer.

    Returns (y, target, timer).
    """
    if timer > 0.0:
        if timer <= h:
            y = ramp(y, target, timer, rate_open, rate_close)
            target = pending
            y = ramp(y, target, h - timer, rate_open, rate_close)
            return y, target, 0.0
        return ramp(y, target, h, rate_open, rate_close), target, timer - h
    return ramp(y, target, h, rate_open, rate_close), target, timer


@njit(cache=True, inline="always")
def coil_step(i0, volts, decay, resistance, flyback):
    """Coil current after one step with the driver's voltage held: the exact exponential of
    L di/dt = V - R i, ``decay`` = exp(-h R / L). With the driver off the current decays through the
    flyback clamp to zero. Returns (i1, i_inf).
    """
    if volts > 0.0:
        i_inf = volts / resistance
    elif i0 > 0.0:
        i_inf = -flyback / resistance
    else:
        return 0.0, 0.0
    i1 = i_inf + (i0 - i_inf) * decay
    if volts <= 0.0 and i1 < 0.0:
        i1 = 0.0
    return i1, i_inf


@njit(cache=True)
def crossing_time(i0, i_inf, level, tau):
    """Time for the coil current to go from i0 to level on its way to i_inf."""
    ratio = (level - i_inf) / (i0 - i_inf)
    if ratio <= 0.0 or ratio >= 1.0:
        return 0.0
    return -tau * math.log(ratio)

"""Where a valve's flow is computed: the orifice laws of the thesis, compiled.

* eq. 3 (section 5.4.1): the six-parameter on/off valve model with cavitation choking, both directions,
  used for every DVS valve with its own Appendix B parameters;
* eq. 7 (section 6.1.2): the square-root orifice, the special case x = 0.5, b = 0, used for the DHPMS
  port valves, the proportional spool notches and the check valves.

Pressures are absolute [Pa]: then b is the critical pressure ratio of cavitation and the b = 0 sets
(ATs/BTs) mean "no choking" (the thesis does not say absolute or gauge; in the working range the
difference is below 0.1 MPa). Below ``dt`` (``fluid.orifice.laminar_dp_Pa``) every law is joined to a
laminar one, value and slope continuous, so that the chamber equations stay solvable at dp -> 0.

Flows are in m^3/s, positive in the notch's nominal direction p1 -> p2.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# Columns of a valve parameter row (see ``valve_rows``)
KV1, X1, B1, KV2, X2, B2, KD1, KS1, KD2, KS2 = range(10)
N_VALVE_COLS = 10


def valve_rows(kv1, x1, b1, kv2, x2, b2, dt: float) -> np.ndarray:
    """Pack eq. 3 parameters into rows [Kv1, x1, b1, Kv2, x2, b2, Kv1 dt^x1, Kv1 dt^(x1-1), Kv2 dt^x2, Kv2 dt^(x2-1)].

    The last four are the laminar-joint constants, computed once here so that the compiled loop needs
    no power function inside the laminar band.
    """
    kv1, x1, b1, kv2, x2, b2 = (np.asarray(a, dtype=np.float64) for a in (kv1, x1, b1, kv2, x2, b2))
    rows = np.empty((kv1.size, N_VALVE_COLS))
    rows[:, KV1], rows[:, X1], rows[:, B1] = kv1, x1, b1
    rows[:, KV2], rows[:, X2], rows[:, B2] = kv2, x2, b2
    rows[:, KD1] = kv1 * dt**x1
    rows[:, KS1] = kv1 * dt ** (x1 - 1.0)
    rows[:, KD2] = kv2 * dt**x2
    rows[:, KS2] = kv2 * dt ** (x2 - 1.0)
    return rows


@njit(cache=True, inline="always")
def power_law(d, kv, x, kd, ks, dt):
    """Kv d^x for d >= dt, joined below dt by Kv dt^x (a u + b u^3), u = d/dt; returns (Q, dQ/dd).

    a = (3 - x)/2 and b = (x - 1)/2 make value and slope continuous at d = dt; monotone for 0 < x < 3.
    """
    if d >= dt:
        q = kv * math.exp(x * math.log(d))
        return q, x * q / d
    u = d / dt
    a = 0.5 * (3.0 - x)
    b = 0.5 * (x - 1.0)
    return kd * (a * u + b * u * u * u), ks * (a + 3.0 * b * u * u)


@njit(cache=True, inline="always")
def eq3(p1, p2, rows, i, dt):
    """Eq. 3 flow p1 -> p2 of valve ``rows[i]``, fully open; returns (Q, dQ/dp1, dQ/dp2).

    Forward (p1 >= p2): Q = Kv1 (p1 - p2)^x1, choked at Kv1 ((1 - b1) p1)^x1 once p2 <= b1 p1.
    Reverse: Q = -Kv2 (p2 - p1)^x2, choked at -Kv2 ((1 - b2) p2)^x2 once p1 <= b2 p2.
    Choking is the same law evaluated at min(dp, (1 - b) p_upstream), which keeps Q continuous.
    (The row index is passed rather than a row view: it keeps the compiled inner loop free of views.)
    """
    if p1 >= p2:
        d = p1 - p2
        dc = (1.0 - rows[i, B1]) * p1
        if d <= dc:
            q, dq = power_law(d, rows[i, KV1], rows[i, X1], rows[i, KD1], rows[i, KS1], dt)
            return q, dq, -dq
        q, dq = power_law(dc, rows[i, KV1], rows[i, X1], rows[i, KD1], rows[i, KS1], dt)
        return q, dq * (1.0 - rows[i, B1]), 0.0
    d = p2 - p1
    dc = (1.0 - rows[i, B2]) * p2
    if d <= dc:
        q, dq = power_law(d, rows[i, KV2], rows[i, X2], rows[i, KD2], rows[i, KS2], dt)
        return -q, dq, -dq
    q, dq = power_law(dc, rows[i, KV2], rows[i, X2], rows[i, KD2], rows[i, KS2], dt)
    return -q, 0.0, -dq * (1.0 - rows[i, B2])


@njit(cache=True, inline="always")
def sqrt_orifice(p1, p2, kv, dt):
    """Eq. 7 square-root orifice p1 -> p2 (both directions, laminar joint below dt); (Q, dQ/dp1).

    dQ/dp2 = -dQ/dp1.
    """
    d = p1 - p2
    ad = abs(d)
    if ad >= dt:
        q = kv * math.sqrt(ad)
        dq = 0.5 * q / ad
    else:
        u = ad / dt
        sdt = math.sqrt(dt)
        q = kv * sdt * (1.25 * u - 0.25 * u * u * u)
        dq = kv / sdt * (1.25 - 0.75 * u * u)
    if d < 0.0:
        q = -q
    return q, dq

"""The oil in a hydraulic node (chamber, line): mass, pressure, stored energy.

Eq. 5 (section 6.1.2), dp/dt = B/V (sum Q - dV/dt), is the small-strain form of mass conservation. The
plant integrates the mass itself, so oil is conserved exactly (integrating eq. 5 with a moving piston
loses p/B dV per stroke: about 1 % of the DHPMS throughput at 10 MPa). The state of a node is its oil
"reference volume" W = mass / rho0 and its container volume V; the oil has the linear density law
rho = rho0 (1 + p/B), so W = V_oil (1 + p/B) and the node's capacitance dW/dp = V/B is eq. 5's.

A hose adds wall compliance k (the hose's effective bulk modulus, App. C ``Cyl.Hose_B``, is lower than
the oil's): the oil then fills V + k p. Below the vapour pressure a node holds p_vap and the missing oil
is a vapour volume: its bulk modulus is zero (section 6.2, after eq. 10).

With this law, oil carries the energy h(p) = B ln(1 + p/B) per unit W (its pressure work, ~ p), the
node stores E(W, V) with dE = h dW - p dV exactly, and a valve dissipates Q (h1 - h2). All pressures
here are gauge, p = p_abs - p_atm.
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True, inline="always")
def oil_for_pressure(p, v, k, bulk):
    """Reference volume W of oil that fills container V (wall compliance k) at gauge pressure p, and dW/dp."""
    vo = v + k * p
    w = vo * (1.0 + p / bulk)
    return w, k * (1.0 + p / bulk) + vo / bulk


@njit(cache=True, inline="always")
def pressure_of(w, v, k, bulk, p_vap):
    """Gauge pressure of W in container V: the root of (V + k p)(1 + p/B) = W, floored at p_vap."""
    if k == 0.0:
        p = bulk * (w / v - 1.0)
    else:
        a = k / bulk
        b = k + v / bulk
        c = v - w
        p = -2.0 * c / (b + math.sqrt(b * b - 4.0 * a * c))
    if p < p_vap:
        return p_vap
    return p


@njit(cache=True, inline="always")
def enthalpy(p, bulk):
    """Energy carried per unit reference volume of oil at gauge pressure p: B ln(1 + p/B) [J/m^3].

    Evaluated by its series to the 4th power of p/B (relative error < 1e-8 below 40 MPa), which is
    cheaper than the logarithm in the compiled loop.
    """
    e = p / bulk
    return p * (1.0 - e * (0.5 - e * (1.0 / 3.0 - 0.25 * e)))


@njit(cache=True)
def stored_energy(w, v, k, bulk, p_vap):
    """Energy stored in a node [J]: oil compression W u(r), r = 1 + p/B, u = B (ln r + 1/r - 1),
    hose wall 1/2 k p^2, and against the atmosphere for a vapour volume (-p_vap V_vap)."""
    p = pressure_of(w, v, k, bulk, p_vap)
    r = 1.0 + p / bulk
    e = w * bulk * (math.log(r) + 1.0 / r - 1.0) + 0.5 * k * p * p
    v_vap = v + k * p - w / r
    if v_vap > 0.0:
        e -= p * v_vap
    return e

"""Newton-Raphson steady state of the state search (5.3.3) against its equations and scipy fsolve.

The equations, written here independently of the controller:
    q_A(pA) = Q_PA(pS -> pA) - Q_AT(pA -> pT) = A_A v
    q_B(pB) = Q_PB(pS -> pB) - Q_BT(pB -> pT) = -A_B v
    pA A_A - pB A_B = F
with eq. 3 per valve at absolute pressures, laminar join below laminar_dp.
"""

import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy.optimize import fsolve  # noqa: E402

from controllers.mbc.config import MBCConfig, ValveParams  # noqa: E402
from controllers.mbc.search import StateSearch  # noqa: E402
from machine import params  # noqa: E402

P = params.load()
PATM = P["fluid"]["ambient"]["p_atm_Pa"]
DT = P["fluid"]["orifice"]["laminar_dp_Pa"]
CYL = P["cylinders"]["common"]
AA = math.pi / 4 * CYL["bore_m"] ** 2
AB = AA - math.pi / 4 * CYL["rod_m"] ** 2
NOTCH = {"PA": "PA", "AT": "ATs", "PB": "PB", "BT": "BTs"}  # zero-pressure tank line (supply.toml)


def eq3(p1g, p2g, Kv1, Kv2, x1, x2, b1, b2):
    p1 = max(p1g + PATM, 0.0)
    p2 = max(p2g + PATM, 0.0)
    if p1 >= p2:
        Kv, x, dp = Kv1, x1, (p1 - p2 if p2 > b1 * p1 else (1 - b1) * p1)
        sign = 1.0
    else:
        Kv, x, dp = Kv2, x2, (p2 - p1 if p1 > b2 * p2 else (1 - b2) * p2)
        sign = -1.0
    if dp >= DT:
        q = Kv * dp**x
    else:
        u = dp / DT
        q = Kv * DT**x * ((3 - x) / 2 * u + (x - 1) / 2 * u**3)
    return sign * q


def dfcu(act, notch, state, p_up, p_down):
    v = P["valves"][act][NOTCH[notch]]
    return sum(eq3(p_up, p_down, v["Kv1"][k], v["Kv2"][k], v["x1"][k], v["x2"][k], v["b1"][k], v["b2"][k])
               for k in range(6) if (state >> k) & 1)


def residuals(act, states, pS, pT, F, pA, pB, v):
    uPA, uAT, uPB, uBT = states
    qA = dfcu(act, "PA", uPA, pS, pA) - dfcu(act, "AT", uAT, pA, pT)
    qB = dfcu(act, "PB", uPB, pS, pB) - dfcu(act, "BT", uBT, pB, pT)
    return qA - AA * v, qB + AB * v, pA * AA - pB * AB - F


def solve_fsolve(act, states, pS, pT, F, guess):
    def f(z):
        pA, pB, v = z[0] * 1e6, z[1] * 1e6, z[2] * 1e-2
        r = residuals(act, states, pS, pT, F, pA, pB, v)
        return [r[0] * 1e5, r[1] * 1e5, r[2] * 1e-3]

    z, info, ier, msg = fsolve(f, [guess[0] / 1e6, guess[1] / 1e6, guess[2] / 1e-2], full_output=True,
                               xtol=1e-13)
    assert ier == 1, msg
    return z[0] * 1e6, z[1] * 1e6, z[2] * 1e-2


CASES = [
    # actuator, (uPA, uAT, uPB, uBT), pS, pT, F   -- PTe, PPe, TPr, PPr, cross-flow, choking cases
    ("lift", (12, 0, 0, 9), 9e6, 0.0, 15e3),
    ("lift", (20, 1, 0, 31), 12e6, 0.0, 20e3),
    ("tilt", (9, 0, 15, 0), 8e6, 0.0, 5e3),
    ("tilt", (0, 7, 11, 0), 6e6, 0.0, -4e3),
    ("lift", (0, 0, 5, 0), 4e6, 0.0, 9e3),  # A side closed: v = 0
    ("lift", (3, 0, 4, 0), 7e6, 0.0, 14e3),  # PPr with a compressive load
    ("tilt", (63, 0, 0, 63), 10e6, 0.0, 2e3),  # fully open
    ("lift", (1, 1, 1, 1), 5e6, 1e6, 3e3),  # cross-flow on both sides, pressurised tank line
]


@pytest.fixture(scope="module")
def searches():
    cfg = MBCConfig.from_params(P)
    return {a: StateSearch(cfg, ValveParams.from_params(P, a)) for a in ("lift", "tilt")}


@pytest.mark.parametrize("act,states,pS,pT,F", CASES)
def test_newton_satisfies_equations(searches, act, states, pS, pT, F):
    pA, pB, v, *_ , it = searches[act].steady_state(states, pS, pT, F)
    rA, rB, rF = residuals(act, states, pS, pT, F, pA, pB, v)
    # flow residuals well below the flow of the smallest valve at 1 kPa; force to 1 mN
    assert abs(rA) < 1e-9 and abs(rB) < 1e-9, (rA, rB)
    assert abs(rF) < 1e-3
    assert it < 80


@pytest.mark.parametrize("act,states,pS,pT,F", CASES)
def test_newton_matches_fsolve(searches, act, states, pS, pT, F):
    pA, pB, v, *_ = searches[act].steady_state(states, pS, pT, F)
    guess = ((pS + pT) / 2, (pS + pT) / 2 * AA / AB - F / AB, 0.0)
    if states[0] == states[1] == 0:  # A side closed: the fsolve Jacobian is singular in v; fix v = 0
        assert v == pytest.approx(0.0, abs=1e-8)
        return
    fA, fB, fv = solve_fsolve(act, states, pS, pT, F, guess)
    assert pA == pytest.approx(fA, abs=50.0)
    assert pB == pytest.approx(fB, abs=50.0)
    assert v == pytest.approx(fv, abs=1e-6)


def test_newton_physical_direction(searches):
    # PTe with a moderate load extends, TPr retracts; more opening gives more speed
    s = searches["lift"]
    v1 = s.steady_state((6, 0, 0, 6), 10e6, 0.0, 8e3)[2]
    v2 = s.steady_state((12, 0, 0, 12), 10e6, 0.0, 8e3)[2]
    v3 = s.steady_state((0, 6, 6, 0), 10e6, 0.0, 8e3)[2]
    assert 0 < v1 < v2
    assert v3 < 0


def test_newton_robust_random(searches):
    rng = np.random.default_rng(3)
    s = searches["tilt"]
    for _ in range(200):
        states = tuple(int(x) for x in rng.integers(0, 64, 4))
        pS = float(rng.uniform(0.5e6, 15e6))
        F = float(rng.uniform(-20e3, 30e3))
        pA, pB, v, *_ = s.steady_state(states, pS, 0.0, F)
        assert all(np.isfinite([pA, pB, v]))
        if states[0] | states[1] and states[2] | states[3]:
            rA, rB, rF = residuals("tilt", states, pS, 0.0, F, pA, pB, v)
            scale = max(abs(AA * v), 1e-6)
            assert abs(rA) < 1e-6 * scale + 1e-9 and abs(rB) < 1e-6 * scale + 1e-9
            assert abs(rF) < 1e-3

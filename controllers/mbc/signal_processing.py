"""Signal processing of the MBC at the 1 ms measurement rate (section 5.3.1, Table 2, Appendix A).

* ``SecondOrderLowPass``: wn^2 / (s^2 + 2 zeta wn s + wn^2), Tustin-discretised, for the measured
  pressures and the velocity (10 rad/s, damping 0.7, 1 ms). Works on a vector of signals at once.
* ``NonlinearLoadForceFilter``: the window filter of Appendix A, transcribed line by line (including its
  initial window [-1, 1] N and its unbounded rate growth while the direction does not change).
* ``VelocityHysteresis``: motion enabled when |v_ref| > v_start, kept until |v_ref| < v_stop (5.4, 7.1).
* ``ActuatorSignals``: the per-actuator bundle: load force from the RAW chamber pressures,
  F = pA A_A - pB A_B, NL-filtered; pS, pT, pA, pB, v low-pass filtered.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class SecondOrderLowPass:
    """Tustin-discretised 2nd-order low-pass, direct form II transposed, one state per signal.

    With K = 2/T: H(z) = wn^2 (1 + 2 z^-1 + z^-2) / (a0 + a1 z^-1 + a2 z^-2),
    a0 = K^2 + 2 zeta wn K + wn^2, a1 = 2 wn^2 - 2 K^2, a2 = K^2 - 2 zeta wn K + wn^2.
    """

    def __init__(self, wn: float, zeta: float, dt: float, n: int = 1, start_at_first: bool = True):
        K = 2.0 / dt
        a0 = K * K + 2.0 * zeta * wn * K + wn * wn
        self.b = np.array([wn * wn, 2.0 * wn * wn, wn * wn]) / a0
        self.a = np.array([1.0, (2.0 * wn * wn - 2.0 * K * K) / a0, (K * K - 2.0 * zeta * wn * K + wn * wn) / a0])
        self._b = tuple(float(v) for v in self.b)
        self._a = (float(self.a[1]), float(self.a[2]))
        self.n = n
        self.start_at_first = start_at_first
        self._z1 = [0.0] * n                 # the two states per signal, floats (update's 1 ms path)
        self._z2 = [0.0] * n
        self.y = np.zeros(n)
        self.started = False

    def reset(self, x0=None):
        """Set the state to steady state at ``x0`` (or zero)."""
        x0 = np.zeros(self.n) if x0 is None else np.asarray(x0, dtype=float).reshape(self.n)
        b0, b1, b2 = self.b
        _, a1, a2 = self.a
        # steady state y = x: z2 = (b2 - a2) x, z1 = (b1 - a1) x + z2
        z2 = (b2 - a2) * x0
        self._z1, self._z2 = ((b1 - a1) * x0 + z2).tolist(), z2.tolist()
        self.y = x0.copy()
        self.started = True

    def update(self, x) -> np.ndarray:
        if not self.started:
            x = np.asarray(x, dtype=float).reshape(self.n)
            if self.start_at_first:
                self.reset(x)
                return self.y.copy()
            self.started = True
        # per signal in floats (the 1 ms path: 5 signals are faster as floats than as small arrays; the same
        # IEEE operations in the same order as the vector form)
        b0, b1, b2 = self._b
        a1, a2 = self._a
        xs = x if type(x) is list else np.asarray(x, dtype=float).reshape(self.n).tolist()
        z1, z2 = self._z1, self._z2
        y = [b0 * xi + z1i for xi, z1i in zip(xs, z1)]
        self._z1 = [b1 * xi - a1 * yi + z2i for xi, yi, z2i in zip(xs, y, z2)]
        self._z2 = [b2 * xi - a2 * yi for xi, yi in zip(xs, y)]
        self.y = out = np.array(y)
        return out


class NonlinearLoadForceFilter:
    """Appendix A nonlinear load-force filter (Huova, Karvonen, Luomaranta 2013), one sample per call.

    Transcription of the MATLAB function (persistent F_high, F_low, rate_, dir_):
    direction +1 when F crosses the upper boundary, -1 when it crosses the lower one; the rate grows by
    ``increase_rate`` every sample the direction is unchanged and resets to ``rate`` when it changes; a
    crossed boundary follows F directly, the other approaches F by first-order filtering with that rate;
    the output is the window mean.
    """

    def __init__(self, rate: float, increase_rate: float, high0: float = 1.0, low0: float = -1.0):
        self.rate = float(rate)
        self.increase_rate = float(increase_rate)
        self._high0 = float(high0)
        self._low0 = float(low0)
        self.reset()

    def reset(self):
        # "Initialization at first run": F_high = 1; F_low = -1; rate_ = rate; dir_ = 1
        self.high = self._high0
        self.low = self._low0
        self.rate_ = self.rate
        self.dir_ = 1
        self.out = 0.5 * (self.high + self.low)

    def update(self, F: float) -> float:
        d = self.dir_
        if F > self.high:
            d = 1
        elif F < self.low:
            d = -1
        if d == self.dir_:
            self.rate_ = self.rate_ + self.increase_rate
        else:
            self.rate_ = self.rate
        if F > self.high:
            self.high = F
        else:
            self.high = self.high - (self.high - F) * self.rate_
        if F < self.low:
            self.low = F
        else:
            self.low = self.low + (F - self.low) * self.rate_
        self.out = 0.5 * (self.high + self.low)
        self.dir_ = d
        return self.out


class VelocityHysteresis:
    """Motion enable: on when |v| > v_start, off when |v| < v_stop (v_stop < v_start)."""

    def __init__(self, v_start: float, v_stop: float):
        if not v_stop < v_start:
            raise ValueError("v_stop must be below v_start")
        self.v_start = v_start
        self.v_stop = v_stop
        self.enabled = False

    def update(self, v: float) -> bool:
        a = abs(v)
        if not self.enabled and a > self.v_start:
            self.enabled = True
        elif self.enabled and a < self.v_stop:
            self.enabled = False
        return self.enabled


# order of the low-pass filtered signals
SIGNALS = ("pS", "pT", "pA", "pB", "v")


class SignalValues(NamedTuple):
    """An actuator's processed signals at one instant: what a motion step reads of them (5.3.1), a plain tuple
    that a worker process receives cheaply."""

    pS: float
    pT: float
    pA: float
    pB: float
    v: float
    F: float


class ActuatorSignals:
    """1 ms signal processing of one actuator: low-pass of pS, pT, pA, pB, v; the load force through the NL filter
    of Appendix A, or from the low-pass pressures (mbc.filters.load_force_filter = "linear", 6.1)."""

    def __init__(self, cfg):
        self.cfg = cfg
        self.lp = SecondOrderLowPass(cfg.lp_wn, cfg.lp_zeta, cfg.signal_dt, n=len(SIGNALS),
                                     start_at_first=cfg.lp_start_at_first)
        self.nl = NonlinearLoadForceFilter(cfg.nl_rate, cfg.nl_increase_rate, cfg.nl_high0, cfg.nl_low0)
        self.F_raw = 0.0
        self.F = self.nl.out
        self.filtered = np.zeros(len(SIGNALS))
        self.raw = np.zeros(len(SIGNALS))
        self.n = 0
        self.t = float("nan")

    def update(self, pS, pT, pA, pB, v, t=float("nan")):
        x = [float(pS), float(pT), float(pA), float(pB), float(v)]
        self.raw[:] = x
        self.filtered = self.lp.update(x)
        self.F_raw = x[2] * self.cfg.A_A - x[3] * self.cfg.A_B
        if self.cfg.nl_force:
            self.F = self.nl.update(self.F_raw)
        else:
            self.F = self.filtered[2] * self.cfg.A_A - self.filtered[3] * self.cfg.A_B
        self.n += 1
        self.t = t

    def values(self) -> SignalValues:
        """The signals now, apart from later updates (a motion step's snapshot)."""
        f = self.filtered
        return SignalValues(float(f[0]), float(f[1]), float(f[2]), float(f[3]), float(f[4]), float(self.F))

    @property
    def pS(self):
        return float(self.filtered[0])

    @property
    def pT(self):
        return float(self.filtered[1])

    @property
    def pA(self):
        return float(self.filtered[2])

    @property
    def pB(self):
        return float(self.filtered[3])

    @property
    def v(self):
        return float(self.filtered[4])

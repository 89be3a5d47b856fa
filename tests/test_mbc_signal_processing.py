"""Signal processing of the MBC (5.3.1, Table 2, Appendix A) and the velocity hysteresis (5.4, 7.1)."""

import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402
from scipy import signal  # noqa: E402

from controllers.mbc import MBCController  # noqa: E402
from controllers.mbc.signal_processing import NonlinearLoadForceFilter, SecondOrderLowPass, VelocityHysteresis  # noqa: E402
from machine import params  # noqa: E402

P = params.load()


def matlab_nlf(Fs, rate, increase_rate):
    """Independent transcription of Appendix A's MATLAB function, persistent state in a closure."""
    st = {}
    out = []
    for F in Fs:
        if not st:  # isempty(F_high)
            st = {"F_high": 1.0, "F_low": -1.0, "rate_": rate, "dir_": 1}
        dir = st["dir_"]
        if F > st["F_high"]:
            dir = 1
        elif F < st["F_low"]:
            dir = -1
        if dir == st["dir_"]:
            st["rate_"] = st["rate_"] + increase_rate
        else:
            st["rate_"] = rate
        if F > st["F_high"]:
            st["F_high"] = F
        else:
            st["F_high"] = st["F_high"] - ((st["F_high"] - F) * st["rate_"])
        if F < st["F_low"]:
            st["F_low"] = F
        else:
            st["F_low"] = st["F_low"] + ((F - st["F_low"]) * st["rate_"])
        F_out = (st["F_high"] + st["F_low"]) / 2
        st["dir_"] = dir
        out.append((F_out, st["F_high"], st["F_low"], st["rate_"]))
    return np.array(out)


def make_signal():
    # load-force like test signal at 1 ms: steps (5 s, 6.25 s as in Fig. 28), a damped oscillation,
    # a slow sine and noise
    t = np.arange(0, 10, 1e-3)
    rng = np.random.default_rng(7)
    F = 8e3 + 4e3 * (t > 5) - 6e3 * (t > 6.25)
    F += 1.5e3 * np.exp(-1.5 * np.maximum(t - 5, 0)) * np.sin(2 * np.pi * 2.6 * t) * (t > 5)
    F += 500 * np.sin(0.7 * t) + 80 * rng.standard_normal(t.size)
    return F


def test_nl_filter_matches_appendix_a_transcription():
    f = P["mbc"]["filters"]
    rate, inc = f["nl_rate"], f["nl_increase_rate"]
    assert (rate, inc) == (1e-4, 3e-5)  # Table 2
    F = make_signal()
    ref = matlab_nlf(F, rate, inc)
    nl = NonlinearLoadForceFilter(rate, inc, f["nl_initial_high_N"], f["nl_initial_low_N"])
    got = []
    for x in F:
        y = nl.update(float(x))
        got.append((y, nl.high, nl.low, nl.rate_))
    got = np.array(got)
    np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)


def test_nl_filter_window_properties():
    nl = NonlinearLoadForceFilter(1e-4, 3e-5)
    # first sample above the initial window: the upper boundary follows it
    nl.update(5000.0)
    assert nl.high == 5000.0 and nl.low < 0.0
    for _ in range(3000):
        nl.update(5000.0)
    assert nl.out == pytest.approx(5000.0, abs=1e-6)
    # a step down: the crossed (lower) boundary follows the input at once
    nl.update(1000.0)
    assert nl.low == 1000.0 and nl.dir_ == -1 and nl.rate_ == 1e-4


def test_lowpass_matches_scipy_tustin():
    wn, z, dt = 10.0, 0.7, 1e-3
    b, a = signal.bilinear([wn**2], [1, 2 * z * wn, wn**2], fs=1 / dt)
    lp = SecondOrderLowPass(wn, z, dt, n=1, start_at_first=False)
    np.testing.assert_allclose(lp.b, b / a[0], rtol=1e-12)
    np.testing.assert_allclose(lp.a, a / a[0], rtol=1e-12)
    x = make_signal()
    ref = signal.lfilter(b, a, x)
    got = np.array([lp.update(v)[0] for v in x])
    np.testing.assert_allclose(got, ref, rtol=1e-9, atol=1e-6)


def test_lowpass_dc_gain_bandwidth_and_start():
    lp = SecondOrderLowPass(10.0, 0.7, 1e-3, n=2, start_at_first=True)
    y = lp.update([5e6, -3.0])
    np.testing.assert_allclose(y, [5e6, -3.0])  # starts at steady state
    for _ in range(3000):
        y = lp.update([5e6, -3.0])
    np.testing.assert_allclose(y, [5e6, -3.0], rtol=1e-10)
    # amplitude at wn: |H| = 1/(2 zeta)
    lp = SecondOrderLowPass(10.0, 0.7, 1e-3, start_at_first=False)
    t = np.arange(0, 12, 1e-3)
    ys = np.array([lp.update(math.sin(10.0 * tt))[0] for tt in t])
    amp = np.abs(ys[t > 6]).max()
    assert amp == pytest.approx(1 / 1.4, rel=0.01)


def test_velocity_hysteresis_4_and_2_mm_s():
    m = P["mbc"]["motion"]
    h = VelocityHysteresis(m["v_start_m_s"], m["v_stop_m_s"])
    seq = [0.0, 0.003, 0.0039, 0.0041, 0.003, 0.0021, 0.0019, 0.003, 0.0041, -0.0025, -0.0015, -0.0045]
    want = [False, False, False, True, True, True, False, False, True, True, False, True]
    assert [h.update(v) for v in seq] == want


def test_controller_load_force_from_raw_pressures():
    c = MBCController(P)
    cyl = P["cylinders"]["common"]
    AA = math.pi / 4 * cyl["bore_m"] ** 2
    AB = AA - math.pi / 4 * cyl["rod_m"] ** 2
    pA, pB = 7e6, 3e6
    c.process([(5e6, 0.0, pA, pB, 0.0), (5e6, 0.0, pB, pA, 0.0)], 0.0)
    s = c["lift"].signals
    assert s.F_raw == pytest.approx(pA * AA - pB * AB)
    assert c["tilt"].signals.F_raw == pytest.approx(pB * AA - pA * AB)
    # NL filter output after one sample, from Appendix A with the initial window [-1, 1]
    ref = matlab_nlf([pA * AA - pB * AB], 1e-4, 3e-5)[0, 0]
    assert s.F == pytest.approx(ref)


def test_the_linear_load_force_of_the_simulation_model():
    # mbc.filters.load_force_filter = "linear" (6.1): F = A_A pA - A_B pB of the low-pass filtered pressures
    from controllers.mbc.config import MBCConfig
    from controllers.mbc.signal_processing import ActuatorSignals
    cfg = MBCConfig.from_params(params.load({"mbc.filters.load_force_filter": "linear"}))
    nl = ActuatorSignals(MBCConfig.from_params(params.load()))
    lin = ActuatorSignals(cfg)
    for k in range(200):
        pa, pb = 8e6 + 1e6 * math.sin(0.05 * k), 3e6
        lin.update(10e6, 0.3e6, pa, pb, 0.0)
        nl.update(10e6, 0.3e6, pa, pb, 0.0)
    assert lin.F == pytest.approx(cfg.A_A * lin.pA - cfg.A_B * lin.pB, rel=1e-12)
    assert abs(nl.F - lin.F) > 1.0                       # the Appendix A filter gives another force
    with pytest.raises(ValueError, match="load_force_filter"):
        MBCConfig.from_params(params.load({"mbc.filters.load_force_filter": "median"}))

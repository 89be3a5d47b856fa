"""The pre-reduced DFCU flow series of section 5.4.3."""

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from controllers.mbc.valve_model import reduced_series  # noqa: E402
from machine import params  # noqa: E402

P = params.load()
SERIES = reduced_series(P["mbc"]["series"])
DFCU_SETS = ["PA", "AT", "ATs", "PB", "BT", "BTs"]


def test_series_has_27_distinct_states():
    assert len(SERIES) == 27
    assert len(set(int(s) for s in SERIES)) == 27
    assert all(0 <= s < 64 for s in SERIES)


def test_series_rule_of_5_4_3():
    assert SERIES[0] == 0  # all closed
    assert SERIES[26] == 0b111111  # Fig. 41 note: state 26 = all open
    for i, s in enumerate(SERIES):
        if i >= 13:
            assert s & 1, f"state {i}: smallest valve must stay open from state 13 on"
        if i >= 22:
            assert s & 2, f"state {i}: second smallest valve must stay open from state 22 on"
    # below 13 the series is plain binary counting (full resolution at small flows)
    assert [int(s) for s in SERIES[:13]] == list(range(13))
    # state 12 does not have the smallest valve open, state 21 does not have the second smallest
    assert not SERIES[12] & 1 and not SERIES[21] & 2


def _flows(act, notch, dp, direction=1):
    v = P["valves"][act][notch]
    kv, x = (v["Kv1"], v["x1"]) if direction > 0 else (v["Kv2"], v["x2"])
    q = np.array(kv) * dp ** np.array(x)
    return np.array([sum(q[k] for k in range(6) if (int(s) >> k) & 1) for s in SERIES])


@pytest.mark.parametrize("act", ["lift", "tilt"])
@pytest.mark.parametrize("notch", DFCU_SETS)
def test_series_flow_monotone_at_2MPa(act, notch):
    # Fig. 36 shows the series at 2 MPa; every Appendix B DFCU, nominal direction
    q = _flows(act, notch, 2e6)
    assert np.all(np.diff(q) > 0), np.where(np.diff(q) <= 0)


@pytest.mark.parametrize("act", ["lift", "tilt"])
@pytest.mark.parametrize("notch", DFCU_SETS)
@pytest.mark.parametrize("dp", [0.3e6, 1e6, 3e6])
def test_series_flow_monotone_in_metering_range(act, notch, dp):
    q = _flows(act, notch, dp)
    assert np.all(np.diff(q) > 0)


def test_series_covers_range_with_reduced_resolution():
    # the step size grows after states 13 and 22 (Fig. 36 lower plot): mean step above 22 is larger
    q = _flows("lift", "PA", 2e6)
    steps = np.diff(q)
    assert steps[22:].mean() > steps[13:21].mean() > steps[:12].mean()
    # all-open is the maximum flow of all 64 combinations
    v = P["valves"]["lift"]["PA"]
    assert q[-1] == pytest.approx(sum(np.array(v["Kv1"]) * 2e6 ** np.array(v["x1"])))

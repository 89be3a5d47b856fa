"""Emulated proportional DVS controller (6.1.5, eq. 9, Table 5)."""

import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from controllers.emulated_prop import EmulatedPropController  # noqa: E402
from machine import params  # noqa: E402

P = params.load()
E = P["mbc"]["emulated_prop"]
TABLE5 = {"lift": (220, 180, 180, 86), "tilt": (220, 180, 180, 180)}
NOTCH = {"PA": "PA", "AT": "ATs", "PB": "PB", "BT": "BTs"}


def test_table5_gains_in_parameters():
    for a, gains in TABLE5.items():
        assert tuple(E[f"{a}_K_{d}"] for d in ("PA", "AT", "PB", "BT")) == gains


def ordered(act, notch):
    """All 64 states sorted by Kv1 dp^x1 at the compensator dp, by hand."""
    v = P["valves"][act][NOTCH[notch]]
    dp = E["compensator_dp_Pa"]
    q = [sum(v["Kv1"][k] * dp ** v["x1"][k] for k in range(6) if (s >> k) & 1) for s in range(64)]
    return sorted(range(64), key=lambda s: (q[s], s)), q


@pytest.mark.parametrize("act", ["lift", "tilt"])
@pytest.mark.parametrize("e", [0.0, 0.001, 0.004, 0.05, 0.1, 0.2873, 0.5, 2.0, -0.003, -0.05, -0.2, -1.0])
def test_eq9_with_clipping(act, e):
    c = EmulatedPropController(P)
    x = 0.4
    o = c.step((x + e, 0.3), (x, 0.3)) if act == "lift" else c.step((0.3, x + e), (0.3, x))
    o = o[act]
    KPA, KAT, KPB, KBT = TABLE5[act]

    def clip(u):
        return int(min(max(math.floor(u), 0), 63))

    err = o.error
    assert err == pytest.approx(e, abs=1e-12)
    want = (clip(KPA * err), clip(-KAT * err), clip(-KPB * err), clip(KBT * err))
    assert (o.cPA, o.cAT, o.cPB, o.cBT) == want
    # extending opens PA and BT only, retracting AT and PB only
    if e > 0:
        assert o.cAT == o.cPB == 0
    if e < 0:
        assert o.cPA == o.cBT == 0
    # the DFCU state is the row of the flow-ordered table
    for notch, cval, u in zip(("PA", "AT", "PB", "BT"), (o.cPA, o.cAT, o.cPB, o.cBT), o.states):
        order, _ = ordered(act, notch)
        assert u == order[cval]


@pytest.mark.parametrize("act", ["lift", "tilt"])
@pytest.mark.parametrize("notch", ["PA", "AT", "PB", "BT"])
def test_flow_ordered_table(act, notch):
    c = EmulatedPropController(P)
    states, flows = c.tables[act]
    row = ("PA", "AT", "PB", "BT").index(notch)
    order, q = ordered(act, notch)
    assert sorted(states[row].tolist()) == list(range(64))
    assert states[row][0] == 0 and states[row][63] == 63  # closed .. all open
    assert np.all(np.diff(flows[row]) >= 0)
    np.testing.assert_allclose(flows[row], [q[s] for s in order], rtol=1e-12)


def test_full_error_saturates_all_open():
    c = EmulatedPropController(P)
    o = c.step((1.0, -1.0), (0.0, 0.0))
    assert (o.lift.uPA, o.lift.uBT, o.lift.uAT, o.lift.uPB) == (63, 63, 0, 0)
    assert (o.tilt.uAT, o.tilt.uPB, o.tilt.uPA, o.tilt.uBT) == (63, 63, 0, 0)


def test_ls_supply_reference_and_flow_estimate():
    """The LS supply reference is the inflow chamber pressure plus the compensator dp and no more (1, Fig. 2:
    "the supply pressure being the highest load pressure plus a certain offset", the offset that keeps the dp
    over the main spools; 3, Fig. 17: the compensator "is fully open (= no throttle) if the pressure level is
    correctly set for the actuator"): on its own line the inflow notch sees the compensator's dp unthrottled."""
    c = EmulatedPropController(P, supply="common")
    pr = P["mbc"]["pressure"]
    c.process([(5e6, 0.0, 6e6, 2e6, 0.0), (5e6, 0.0, 3e6, 4e6, 0.0)], 0.0)
    o = c.step((0.45, 0.25), (0.4, 0.3))  # lift extends (inflow A), tilt retracts (inflow B)
    dp = E["compensator_dp_Pa"]
    assert o.lift.pS_ref == pytest.approx(6e6 + dp)
    assert o.tilt.pS_ref == pytest.approx(4e6 + dp)
    assert o.pS_ref_line == (o.lift.pS_ref, o.lift.pS_ref)  # highest wins on one line
    order, q = ordered("lift", "PA")
    assert o.lift.Q_est == pytest.approx(q[order[o.lift.cPA]], rel=1e-12)
    assert o.Q_est_line == (pytest.approx(o.lift.Q_est + o.tilt.Q_est), 0.0)
    o = c.step((0.4, 0.3), (0.4, 0.3))  # no error: closed, standby
    assert o.lift.states == (0, 0, 0, 0) and o.lift.pS_ref == pr["supply_standby_Pa"]
    c = EmulatedPropController(P, supply="independent")
    c.process([(5e6, 0.0, 12.5e6, 2e6, 0.0), (5e6, 0.0, 0.2e6, 0.1e6, 0.0)], 0.0)
    o = c.step((0.45, 0.35), (0.4, 0.3))  # both extend: a load near the limit, a light one near the floor
    assert o.lift.pS_ref == pytest.approx(min(12.5e6 + dp, pr["supply_max_Pa"]))
    assert o.tilt.pS_ref == pytest.approx(max(0.2e6 + dp, pr["supply_min_Pa"]))
    assert o.pS_ref_line == (o.lift.pS_ref, o.tilt.pS_ref)


def test_circle_tracking_is_the_lag_of_eq9():
    """Eq. 9 has no velocity feedforward: to move at v the inflow notch needs the row r whose flow (at the
    compensator dp) is v * A_inflow, which it gets only at the error r/K. The circle's largest error (medium
    circle, 100 kg, 2 pS) therefore lies below that ramp lag at the reference's peak velocity (+1 row for
    the truncation), and close to it (the reference's velocity varies, so the loop never quite settles on a
    ramp): tens of millimetres with Table 5's gains, by hand from the flow-ordered table."""
    from hil.lockstep import ClosedLoop, RunSpec
    from hil.stack import trajectory_of

    spec = RunSpec(controller="emulated_prop", supply="independent", load_kg=100.0, speed="medium", hold_s=0.5)
    r = ClosedLoop(spec, P).run()
    traj = trajectory_of(spec, P)
    t = np.arange(0.0, traj.duration, 1e-3)
    x_ref = np.array([traj(ti) for ti in t])
    v_ref = np.gradient(x_ref, 1e-3, axis=0)
    c = EmulatedPropController(P)
    cyl = P["cylinders"]["common"]
    A_A = math.pi * cyl["bore_m"] ** 2 / 4
    A_B = A_A - math.pi * cyl["rod_m"] ** 2 / 4
    for a, act in enumerate(("lift", "tilt")):
        _, flows = c.tables[act]
        K = c.gains[act]
        e = r.log["x_ref"][:, a] - r.log["x"][:, a]
        for notch, v, area, e_max in ((0, v_ref[:, a].max(), A_A, e.max()), (2, -v_ref[:, a].min(), A_B, -e.min())):
            row = int(np.searchsorted(flows[notch], v * area))
            lag = row / K[notch]
            assert 0.02 < lag < 0.3, (act, notch, lag)
            assert 0.6 * lag < e_max <= (row + 1) / K[notch], (act, notch, e_max, lag)

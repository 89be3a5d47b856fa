"""The flow-matching controller: its DFCU choice by hand, its registration, and a closed loop on the bench."""

import importlib.metadata as md

import numpy as np
import pytest
from flow_match import STATES, FlowMatch, best_state, dfcu_flows

from controllers import registry
from hil import scenario
from hil.lockstep import ClosedLoop, summary
from machine import params

P = params.load()
KV = np.array(P["valves"]["lift"]["PA"]["Kv1"])
X = np.array(P["valves"]["lift"]["PA"]["x1"])


def test_a_dfcu_state_flows_the_sum_of_its_open_valves():
    dp = 2.0e6
    q = dfcu_flows(KV, X, dp)
    assert q[0] == 0.0 and q[0b000101] == pytest.approx(KV[0] * dp ** X[0] + KV[2] * dp ** X[2])
    assert q[63] == pytest.approx(float(np.sum(KV * dp ** X)))
    assert STATES[0b100001].tolist() == [1, 0, 0, 0, 0, 1]


def test_the_state_chosen_is_the_closest_flow():
    dp = 3.0e6
    q = dfcu_flows(KV, X, dp)
    for target in (0.0, q[17] * 1.01, q[40] * 0.99, 2 * q[63]):
        s = best_state(KV, X, dp, target)
        assert abs(q[s] - target) == np.abs(q - target).min()
    assert best_state(KV, X, 0.0, 1e-4) == 0                   # no pressure difference: no flow anyway


def test_it_is_registered_for_the_bench():
    eps = {ep.name: ep.value for ep in md.entry_points(group="dh_hil.controllers")}
    assert eps["flow_match"] == "flow_match:FlowMatch"
    e = registry.resolve("flow_match")
    assert e.load() is FlowMatch and e.valves(e.params({})) == "dvs"


def test_a_bad_gain_is_refused_naming_it():
    with pytest.raises(params.ParameterError, match=r"--set controller.kp: must be a number > 0, got 0"):
        scenario.load("circle", ["system.controller=flow_match", "controller.kp=0"])


def test_it_follows_the_circle_on_the_bench():
    scn = scenario.load("circle", ["system.controller=flow_match", "load.mass_kg=200", "run.duration_s=6"])
    s = summary(ClosedLoop(scn.run_spec(P), P).run())
    assert s["tracking"]["lift_rms_mm"] < 3 and s["tracking"]["tilt_rms_mm"] < 3
    # the meter-in's margin keeps the inflow chambers filled behind the overrunning loads
    assert s["cavitation_s"]["lift"] < 1.0 and s["cavitation_s"]["tilt"] < 0.1
    assert s["controller"]["name"] == "flow_match"

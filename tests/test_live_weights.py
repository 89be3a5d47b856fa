"""The MBC's cost weights as live parameters (``controllers.thesis.MBC_LIVE_PARAMS``): a change reaches every
part of the MBC that holds its config and changes the valve commands from the next motion step on, not
before; a value outside its range, or a weight on a controller without an MBC, is refused with the reason."""

import numpy as np
import pytest

from controllers.base import ControllerError
from hil import scenario
from hil.lockstep import ClosedLoop

K_SET = 1500                                   # after the 1 s hold, with the boom moving


def run(change=None):
    loop = ClosedLoop(scenario.load("circle", ["run.duration_s=2.0"]).run_spec())
    k = [0]

    def after_step():
        if change is not None and k[0] == K_SET:
            change(loop.stack.controller)
        k[0] += 1

    return loop, loop.run(after_step=after_step)


def test_a_cross_flow_weight_set_during_the_run_acts_from_the_next_motion_step():
    _, base = run()
    loop, changed = run(lambda c: c.set_param("mbc.power_scale_W", 0.2))
    mbc = loop.stack.controller.valve_ctl
    assert mbc.cfg.w_p == pytest.approx(1 / 0.2)
    for act in mbc.acts.values():
        assert act.search.cfg is mbc.cfg and act.target.cfg is mbc.cfg and act.actual.cfg is mbc.cfg
    assert loop.stack.controller.param_value("mbc.power_scale_W") == 0.2
    np.testing.assert_array_equal(base.log["x"][:K_SET + 1], changed.log["x"][:K_SET + 1])
    assert not np.array_equal(base.log["x"][K_SET + 1:], changed.log["x"][K_SET + 1:])


def test_a_weight_out_of_range_is_refused_and_changes_nothing():
    loop = ClosedLoop(scenario.load("circle", ["run.duration_s=0.1"]).run_spec())
    ctl = loop.stack.controller
    w_p = ctl.valve_ctl.cfg.w_p
    with pytest.raises(ControllerError, match=r"mbc.power_scale_W: must be a number > 0"):
        ctl.set_param("mbc.power_scale_W", 0.0)
    assert ctl.valve_ctl.cfg.w_p == w_p


def test_a_controller_without_an_mbc_has_no_mbc_weights():
    spec = scenario.load("circle", ["run.duration_s=0.1", "system.controller=proportional",
                                    "system.valves=proportional"]).run_spec()
    ctl = ClosedLoop(spec).stack.controller
    assert not any(n.startswith("mbc.") for n in ctl.live_params)
    with pytest.raises(ControllerError, match="not a live parameter"):
        ctl.set_param("mbc.power_scale_W", 10.0)

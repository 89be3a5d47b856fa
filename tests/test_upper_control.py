"""Upper level position control (5.1, eq. 1), trajectories and inverse kinematics (5, 6.1.9, 7.1)."""

import math

import numpy as np
import pytest

from controllers.position import PositionController, gain_eq1
from controllers.prop_valve import ProportionalValveController, VelocityMap
from controllers.trajectory import Circle, Kinematics, Steps, Trapezoid, step_offsets
from machine import params

P = params.load()


def test_eq1_gives_the_thesis_gain():
    # section 5.1: xi = 0.7 and "about 2.6 Hz (17 rad/s)" give 4.22; 4.22 is exactly 2.63 Hz (16.5 rad/s)
    assert gain_eq1(2 * math.pi * 2.632, 0.7) == pytest.approx(4.22, abs=0.005)
    assert gain_eq1(17.0, 0.7) == pytest.approx(17.0 / (8 * 0.49))


def test_pt1_is_the_tustin_image_of_the_continuous_lag():
    # Tustin maps s -> (2/ts)(z-1)/(z+1): at input frequency w the discrete lag has the gain of the
    # continuous 1/(tau s + 1) at the prewarped frequency (2/ts) tan(w ts/2)
    ts, tau, kp = 0.02, 0.118, 4.22
    for w in (2.0, 10.0, 40.0):
        c = PositionController(kp=kp, tau=tau, ts=ts, kff=0.0)
        t = ts * np.arange(4000)
        e = 0.001 * np.sin(w * t)
        y = np.array([c.step([ek, 0.0], [0.0, 0.0])[0] for ek in e])
        amp = np.abs(y[2000:]).max() / (kp * 0.001)
        ww = 2 / ts * math.tan(w * ts / 2)
        assert amp == pytest.approx(1 / math.hypot(1, tau * ww), rel=0.01)
    c = PositionController(kp=kp, tau=tau, ts=ts, kff=0.0)
    out = [c.step([0.01, 0.0], [0.0, 0.0])[0] for _ in range(200)]
    assert out[-1] == pytest.approx(kp * 0.01, rel=1e-6)               # unit DC gain


def test_closed_loop_with_an_ideal_actuator_has_the_design_damping():
    # x' = v_cst: characteristic tau s^2 + s + Kp = 0 with tau = 2/w gives xi = 0.7 at Kp from eq. 1
    w, xi = 17.0, 0.7
    kp, tau = gain_eq1(w, xi), 2.0 / w
    assert 1.0 / (2.0 * math.sqrt(kp * tau)) == pytest.approx(xi, rel=1e-9)
    ts = 1e-3
    c = PositionController(kp=kp, tau=tau, ts=ts, kff=0.0)
    x, xs = 0.0, []
    for _ in range(3000):
        x += ts * c.step([0.01, 0.0], [x, 0.0])[0]
        xs.append(x)
    overshoot = (max(xs) - 0.01) / 0.01
    assert overshoot == pytest.approx(math.exp(-math.pi * xi / math.sqrt(1 - xi * xi)), abs=0.01)   # 4.6 %


def test_feedforward_follows_a_ramp_with_gain_0p6():
    c = PositionController(kp=0.0, tau=0.1, ts=0.02, kff=0.6)
    v = [c.step([0.05 * k * 0.02, 0.0], [0.0, 0.0])[0] for k in range(10)]
    assert v[-1] == pytest.approx(0.6 * 0.05)


def test_circle_is_round_at_constant_speed_and_turns_the_thesis_way():
    circ = Circle.from_params(P, "medium", "cw", hold_before=0.0, hold_after=0.0)
    c = P["boom"]["circle"]
    t = np.linspace(0, circ.period, 301)
    pts = np.array([circ.tip(ti) for ti in t])
    r = np.hypot(pts[:, 0] - c["centre_m"][0], pts[:, 1] - c["centre_m"][1])
    assert np.allclose(r, c["radius_m"], rtol=1e-12)
    speed = np.hypot(*np.diff(pts, axis=0).T) / np.diff(t)
    assert np.allclose(speed, 2 * math.pi * c["radius_m"] / circ.period, rtol=1e-3)
    def cross(a, b):
        return a[0] * b[1] - a[1] * b[0]
    # the thesis's CW runs counter-clockwise in the tip frame (boom.toml [circle] thesis_cw_sense = "ccw")
    assert c["thesis_cw_sense"] == "ccw"
    assert cross(pts[1] - c["centre_m"], pts[2] - c["centre_m"]) > 0
    ccw = Circle.from_params(P, "medium", "ccw", hold_before=0.0, hold_after=0.0)
    assert cross(np.subtract(ccw.tip(0.1), c["centre_m"]), np.subtract(ccw.tip(0.2), c["centre_m"])) < 0
    mirrored = {**P, "boom": {**P["boom"], "circle": {**c, "thesis_cw_sense": "cw"}}}
    cw_frame = Circle.from_params(mirrored, "medium", "cw", hold_before=0.0, hold_after=0.0)
    assert np.allclose(cw_frame.tip(0.3), ccw.tip(0.3))                 # the same path, named from the other side
    with pytest.raises(ValueError, match="thesis_cw_sense"):
        Circle.from_params({**P, "boom": {**P["boom"], "circle": {**c, "thesis_cw_sense": "left"}}}, "medium")
    assert circ.period == c["medium_period_s"]
    with pytest.raises(ValueError, match="direction"):
        Circle.from_params(P, "medium", "up")


def test_inverse_kinematics_round_trip_on_the_circle():
    kin = Kinematics(P)
    circ = Circle.from_params(P, "fast", "ccw")
    for t in np.linspace(0, circ.duration, 17):
        x, y = circ.tip(t)
        assert kin.tip_from_cylinders(*circ(t)) == pytest.approx((x, y), abs=1e-9)


def test_steps_and_trapezoid_references():
    kin = Kinematics(P)
    pt = tuple(P["boom"]["test_points"]["low_frequency_m"])
    assert step_offsets(P) == pytest.approx([0.002, -0.002, 0.004, -0.004, 0.008, -0.008, 0.016, -0.016])
    st = Steps(kin, pt, actuator=1, offset=0.008)
    goal = kin.cylinders_from_tip(*pt)
    assert st(0.5)[1] - goal[1] == pytest.approx(0.008) and st(2.0) == pytest.approx(goal)
    tr = Trapezoid(kin, pt, actuator=0, stroke=0.1, velocity=0.05)
    ts = np.arange(0, tr.duration, 1e-3)
    x = np.array([tr(t)[0] for t in ts]) - goal[0]
    assert x.max() == pytest.approx(0.1, abs=1e-6) and abs(x[-1]) < 1e-6
    assert np.abs(np.diff(x) / 1e-3).max() == pytest.approx(0.05, rel=0.01)


def test_proportional_controller_maps_flow_sharing_and_load_sensing():
    m = VelocityMap(np.array([-1.0, -0.5, 0.5, 1.0]), np.array([-0.2, -0.08, 0.1, 0.25]))
    c = ProportionalValveController.from_params(P, [m, m], common=False)
    assert m.command_for(0.1) == pytest.approx(0.5) and m.command_for(-0.14) == pytest.approx(-0.75)
    out = c.step([0.05, -0.05], p_a=[6e6, 3e6], p_b=[1e6, 4e6])
    assert out.Q_est[0] == pytest.approx(0.05 * c.area_a) and out.Q_est[1] == pytest.approx(0.05 * c.area_b)
    assert out.pS_ref[0] == pytest.approx(6e6 + c.ls_margin) and out.pS_ref[1] == pytest.approx(4e6 + c.ls_margin)
    big = c.step([0.2, 0.2], p_a=[6e6, 6e6], p_b=[1e6, 1e6])          # 2 x 37 l/min > 30 l/min DHPMS
    assert big.Q_est.sum() == pytest.approx(c.share_limit * c.q_max)
    assert big.v_cmd[0] / big.v_cmd[1] == pytest.approx(1.0)
    common = ProportionalValveController.from_params(P, [m, m], common=True)
    o = common.step([0.05, -0.05], p_a=[6e6, 3e6], p_b=[1e6, 4e6])
    assert o.pS_ref[0] == o.pS_ref[1] == pytest.approx(6e6 + c.ls_margin)

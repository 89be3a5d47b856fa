"""Tests of the boom model (machine/boom.py) and of the chosen geometry (machine/data/boom.toml).

Expectations are computed here from the TOML values with plain vector geometry and textbook mechanics,
not with the module's own formulas. The design constraints are those of REFERENCE 1 and thesis 5.1,
6.1.9, 7.1 and 7.2.
"""

import math

import numpy as np
import pytest

from machine import boom, params

P = params.load()
B = P["boom"]
G = boom.geometry_vector(P)
GRAV = B["bodies"]["gravity_m_s2"]
L1 = B["links"]["lift_length_m"]
L2 = B["links"]["tilt_length_m"]
O = np.array(B["links"]["base_joint_m"])
M1, M2 = B["bodies"]["lift_mass_kg"], B["bodies"]["tilt_mass_kg"]
ROD_D = B["bodies"]["rod_diameter_m"]
CYL = P["cylinders"]
AREA_A = math.pi / 4 * CYL["common"]["bore_m"] ** 2
AREA_B = AREA_A - math.pi / 4 * CYL["common"]["rod_m"] ** 2
STROKE = (CYL["lift"]["stroke_m"], CYL["tilt"]["stroke_m"])
LMIN = (CYL["lift"]["min_length_m"], CYL["tilt"]["min_length_m"])
HIGH = np.array(B["test_points"]["high_frequency_m"])
LOW = np.array(B["test_points"]["low_frequency_m"])
D = B["design"]

POSES = [(0.3, -1.2), (0.8, -0.4), (-0.2, -2.0), (1.1, -0.9)]
LOADS = [0.0, 120.0, 300.0]


def e(a):
    return np.array([math.cos(a), math.sin(a)])


def rot(a, v):
    c, s = math.cos(a), math.sin(a)
    return np.array([c * v[0] - s * v[1], s * v[0] + c * v[1]])


def bodies(q1, q2):
    """Positions of the tilt joint, the tip and both centres of mass (uniform rods)."""
    joint = O + L1 * e(q1)
    return joint, joint + L2 * e(q1 + q2), O + 0.5 * L1 * e(q1), joint + 0.5 * L2 * e(q1 + q2)


def cylinder_lengths(q1, q2):
    """Pin-to-pin lengths from the attachment points of boom.toml, by vector geometry."""
    joint = O + L1 * e(q1)
    lift = np.linalg.norm(O + rot(q1, B["lift_cylinder"]["link_point_m"]) - (O + B["lift_cylinder"]["base_point_m"]))
    tilt = np.linalg.norm(joint + rot(q1 + q2, B["tilt_cylinder"]["tilt_link_point_m"])
                          - (joint + rot(q1, B["tilt_cylinder"]["lift_link_point_m"])))
    return lift, tilt


def rod_inertia(m, length):
    return m * (length**2 / 12 + (ROD_D / 2) ** 2 / 4)


def kinetic_energy(q, qd, m_load, h=1e-6):
    """Kinetic energy from the body velocities (central differences of positions along qd)."""
    plus, minus = bodies(*(q + h * qd)), bodies(*(q - h * qd))
    v_tip, v_c1, v_c2 = ((plus[i] - minus[i]) / (2 * h) for i in (1, 2, 3))
    w1, w2 = qd[0], qd[0] + qd[1]
    return 0.5 * (M1 * v_c1 @ v_c1 + M2 * v_c2 @ v_c2 + m_load * v_tip @ v_tip
                  + rod_inertia(M1, L1) * w1**2 + rod_inertia(M2, L2) * w2**2)


def mass(q1, q2, m_load):
    m11, m12, m22 = boom.mass_matrix(G, q2, m_load)
    return np.array([[m11, m12], [m12, m22]])


def chamber_stiffness(x, stroke):
    """Eq. 10 with the hose in series with the oil of each chamber (App. C volumes and moduli)."""
    c = CYL["common"]
    total = 0.0
    for area, length in ((AREA_A, x), (AREA_B, stroke - x)):
        v_oil = length * area + c["dead_volume_m3"]
        compliance = v_oil / P["fluid"]["oil"]["bulk_modulus_Pa"] + c["hose_volume_m3"] / c["hose_bulk_modulus_Pa"]
        b_eff = (v_oil + c["hose_volume_m3"]) / compliance
        total += area**2 * b_eff / (v_oil + c["hose_volume_m3"])
    return total


def circle(n, theta0=0.0):
    c = B["circle"]
    th = theta0 + 2 * math.pi * np.arange(n) / n
    return np.column_stack([c["centre_m"][0] + c["radius_m"] * np.cos(th),
                            c["centre_m"][1] + c["radius_m"] * np.sin(th)])


def design_points(n=180):
    return np.vstack([circle(n), HIGH, LOW])


# --- mechanics -------------------------------------------------------------------------------------------

@pytest.mark.parametrize("m_load", LOADS)
@pytest.mark.parametrize("q", POSES)
def test_static_gravity_torques(q, m_load):
    joint, tip, c1, c2 = bodies(*q)
    tau1 = GRAV * (M1 * (c1[0] - O[0]) + M2 * (c2[0] - O[0]) + m_load * (tip[0] - O[0]))
    tau2 = GRAV * (M2 * (c2[0] - joint[0]) + m_load * (tip[0] - joint[0]))
    h1, h2 = boom.bias_torques(G, q[0], q[1], 0.0, 0.0, m_load)
    assert h1 == pytest.approx(tau1, rel=1e-12, abs=1e-9)
    assert h2 == pytest.approx(tau2, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("m_load", LOADS)
@pytest.mark.parametrize("q", POSES)
def test_mass_matrix_from_kinetic_energy(q, m_load):
    q = np.array(q)
    t10 = kinetic_energy(q, np.array([1.0, 0.0]), m_load)
    t01 = kinetic_energy(q, np.array([0.0, 1.0]), m_load)
    t11 = kinetic_energy(q, np.array([1.0, 1.0]), m_load)
    expected = np.array([[2 * t10, t11 - t10 - t01], [t11 - t10 - t01, 2 * t01]])
    got = mass(q[0], q[1], m_load)
    np.testing.assert_allclose(got, expected, rtol=1e-7)
    assert np.all(np.linalg.eigvalsh(got) > 0.0)


def test_potential_energy_is_gravity():
    for q1, q2 in POSES:
        for m_load in LOADS:
            _, tip, c1, c2 = bodies(q1, q2)
            _, tip0, c10, c20 = bodies(0.0, 0.0)
            expected = GRAV * (M1 * (c1[1] - c10[1]) + M2 * (c2[1] - c20[1]) + m_load * (tip[1] - tip0[1]))
            assert boom.potential_energy(G, q1, q2, m_load) == pytest.approx(expected, rel=1e-12, abs=1e-9)


@pytest.mark.parametrize("m_load", [0.0, 200.0])
def test_free_swing_conserves_energy(m_load):
    def rate(s):
        m = mass(s[0], s[1], m_load)
        h = np.array(boom.bias_torques(G, s[0], s[1], s[2], s[3], m_load))
        return np.concatenate([s[2:], np.linalg.solve(m, -h)])

    def energy(s):
        return 0.5 * s[2:] @ mass(s[0], s[1], m_load) @ s[2:] + boom.potential_energy(G, s[0], s[1], m_load)

    s = np.array([0.4, -0.9, 0.5, -1.5])
    dt, e0 = 5e-4, energy(s)
    swing = 0.0
    for _ in range(2000):
        k1 = rate(s)
        k2 = rate(s + 0.5 * dt * k1)
        k3 = rate(s + 0.5 * dt * k2)
        k4 = rate(s + dt * k3)
        s = s + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        swing = max(swing, 0.5 * s[2:] @ mass(s[0], s[1], m_load) @ s[2:])
    assert swing > 100.0, "the swing must exchange kinetic and potential energy"
    assert abs(energy(s) - e0) < 1e-6 * swing, f"energy drift {energy(s) - e0:.3e} J of {swing:.1f} J"


# --- kinematics ------------------------------------------------------------------------------------------

def working_poses():
    return [boom.tip_inverse(G, *p) for p in design_points(36)]


def test_piston_positions_from_attachment_points():
    for q1, q2 in working_poses() + POSES[:2]:
        l1, l2 = cylinder_lengths(q1, q2)
        x1, _, x2, _ = boom.cylinder_positions(G, q1, q2)
        assert x1 == pytest.approx(l1 - LMIN[0], abs=1e-12)
        assert x2 == pytest.approx(l2 - LMIN[1], abs=1e-12)


def test_moment_arms_are_length_derivatives():
    h = 1e-6
    for q1, q2 in working_poses():
        _, r1, _, r2 = boom.cylinder_positions(G, q1, q2)
        d1 = (cylinder_lengths(q1 + h, q2)[0] - cylinder_lengths(q1 - h, q2)[0]) / (2 * h)
        d2 = (cylinder_lengths(q1, q2 + h)[1] - cylinder_lengths(q1, q2 - h)[1]) / (2 * h)
        assert r1 == pytest.approx(d1, rel=1e-7, abs=1e-9)
        assert r2 == pytest.approx(d2, rel=1e-7, abs=1e-9)
        # the lift length does not depend on q2, the tilt length not on q1
        assert cylinder_lengths(q1, q2 + 0.1)[0] == pytest.approx(cylinder_lengths(q1, q2)[0], abs=1e-12)
        assert cylinder_lengths(q1 + 0.1, q2)[1] == pytest.approx(cylinder_lengths(q1, q2)[1], abs=1e-12)


def test_joints_from_cylinders_inverts_over_the_whole_stroke():
    for x1 in np.linspace(0.0, STROKE[0], 11):
        for x2 in np.linspace(0.0, STROKE[1], 11):
            q1, q2 = boom.joints_from_cylinders(G, x1, x2)
            y1, r1, y2, r2 = boom.cylinder_positions(G, q1, q2)
            assert (y1, y2) == pytest.approx((x1, x2), abs=1e-9)
            assert r1 != 0.0 and r2 != 0.0
    for q1, q2 in working_poses():
        x1, _, x2, _ = boom.cylinder_positions(G, q1, q2)
        assert boom.joints_from_cylinders(G, x1, x2) == pytest.approx((q1, q2), abs=1e-9)


def test_whole_strokes_keep_one_branch():
    """From end stop to end stop: moment arms keep their sign, joint angles change monotonically (no toggle,
    no wrap of the inverse) and the tilt joint never straightens or folds onto the lift link."""
    s = np.linspace(0.0, 1.0, 201)
    q = np.array([boom.joints_from_cylinders(G, u * STROKE[0], u * STROKE[1]) for u in s])
    arms = np.array([boom.cylinder_positions(G, *qq) for qq in q])[:, [1, 3]]
    assert np.all(arms[:, 0] < 0.0), "the lift cylinder retracts as the lift link rises (it pulls, 7.2 a)"
    assert np.all(np.sign(arms[:, 1]) == np.sign(arms[0, 1]))
    assert np.all(np.diff(q[:, 0]) < 0.0)
    assert np.all(np.sign(np.diff(q[:, 1])) == np.sign(arms[0, 1]))
    assert np.all(np.sign(q[:, 1]) == B["links"]["elbow"]) and np.all(np.abs(q[:, 1]) < math.radians(175.0)), \
        f"q2 over the tilt stroke {np.degrees(q[[0, -1], 1])} deg"


def test_tip_inverse_inverts_tip_position():
    for p in design_points(36):
        q1, q2 = boom.tip_inverse(G, *p)
        _, tip, _, _ = bodies(q1, q2)
        np.testing.assert_allclose(tip, p, atol=1e-12)
        assert boom.tip_position(G, q1, q2) == pytest.approx(tuple(p), abs=1e-12)
        assert np.sign(q2) == B["links"]["elbow"]


def test_circle_points():
    np.testing.assert_allclose(boom.circle_points(P, 24), circle(24, math.radians(B["circle"]["start_angle_deg"])),
                               atol=1e-12)


def test_natural_frequencies_from_eq10():
    q1, q2 = boom.tip_inverse(G, *LOW)
    h = 1e-6
    k = []
    for i in (0, 1):
        dq = np.eye(2)[i] * h
        r = (cylinder_lengths(*(np.array([q1, q2]) + dq))[i] - cylinder_lengths(*(np.array([q1, q2]) - dq))[i]) / (2 * h)
        k.append(chamber_stiffness(cylinder_lengths(q1, q2)[i] - LMIN[i], STROKE[i]) * r * r)
    # textbook two-link mass matrix, tilt link + load lumped
    m2 = M2 + 200.0
    first = M2 * L2 / 2 + 200.0 * L2
    i2 = rod_inertia(M2, L2) + M2 * (L2 / 2) ** 2 + 200.0 * L2**2
    m22 = i2
    m12 = i2 + L1 * first * math.cos(q2)
    m11 = rod_inertia(M1, L1) + M1 * (L1 / 2) ** 2 + m2 * L1**2 + i2 + 2 * L1 * first * math.cos(q2)
    mm = np.array([[m11, m12], [m12, m22]])
    w2 = np.sort(np.real(np.linalg.eigvals(np.linalg.solve(mm, np.diag(k)))))
    np.testing.assert_allclose(boom.natural_frequencies(P, q1, q2, 200.0), np.sqrt(w2), rtol=1e-6)


# --- design constraints (REFERENCE 1; thesis 5.1, 6.1.9, 7.1, 7.2) --------------------------------------

def test_1_points_inside_strokes_and_reachable():
    margin = D["stroke_margin_m"]
    x = []
    for p in design_points():
        r = np.linalg.norm(p - O)
        assert abs(L1 - L2) + 0.05 < r < L1 + L2 - 0.05, f"point {p} at {r:.3f} m from O is not reachable"
        q1, q2 = boom.tip_inverse(G, *p)
        assert np.sign(q2) == B["links"]["elbow"] and abs(math.sin(q2)) > math.sin(math.radians(10.0))
        l1, l2 = cylinder_lengths(q1, q2)
        x.append((l1 - LMIN[0], l2 - LMIN[1]))
    x = np.array(x)
    for i, name in enumerate(("lift", "tilt")):
        lo, hi = x[:, i].min(), STROKE[i] - x[:, i].max()
        assert min(lo, hi) >= margin, f"{name}: margins {lo * 1e3:.1f} mm / {hi * 1e3:.1f} mm from the ends"


def lowest_frequency_hz(p, m_load=None):
    q1, q2 = boom.tip_inverse(G, *p)
    return boom.natural_frequencies(P, q1, q2, D["frequency_load_kg"] if m_load is None else m_load)[0] / (2 * math.pi)


def test_2_natural_frequencies():
    f_low, f_high = lowest_frequency_hz(LOW), lowest_frequency_hz(HIGH)
    f_circle = np.array([lowest_frequency_hz(p) for p in circle(180)])
    lo, hi = D["frequency_band_hz"]
    assert lo <= f_low <= hi, f"lowest frequency at {LOW.tolist()} is {f_low:.3f} Hz, not in [{lo}, {hi}]"
    assert f_low <= f_circle.min(), f"circle goes down to {f_circle.min():.3f} Hz, below {f_low:.3f} Hz at {LOW}"
    assert f_high >= f_circle.max(), f"circle reaches {f_circle.max():.3f} Hz, above {f_high:.3f} Hz at {HIGH}"
    assert f_high > 2 * f_low, f"{f_high:.2f} Hz at {HIGH.tolist()} vs {f_low:.2f} Hz at {LOW.tolist()}"


def test_3_static_pressures_within_limit():
    worst = (0.0, None)
    for p in design_points():
        q1, q2 = boom.tip_inverse(G, *p)
        for m_load in (D["max_load_kg"], 0.0):
            for pressure in boom.static_pressures(P, q1, q2, m_load):
                worst = max(worst, (pressure, tuple(np.round(p, 3))), key=lambda t: t[0])
    assert worst[0] <= D["static_pressure_max_Pa"] < D["pressure_limit_Pa"], \
        f"static {worst[0] / 1e6:.2f} MPa at {worst[1]} with {D['max_load_kg']} kg"


def test_static_forces_balance_gravity():
    for p in design_points(12):
        q1, q2 = boom.tip_inverse(G, *p)
        f1, f2 = boom.static_cylinder_forces(P, q1, q2, 250.0)
        _, r1, _, r2 = boom.cylinder_positions(G, q1, q2)
        assert (f1 * r1, f2 * r2) == pytest.approx(boom.bias_torques(G, q1, q2, 0.0, 0.0, 250.0), rel=1e-12)
        p1, p2 = boom.static_pressures(P, q1, q2, 250.0)
        assert p1 == pytest.approx(f1 / AREA_A if f1 > 0 else -f1 / AREA_B)
        assert p2 == pytest.approx(f2 / AREA_A if f2 > 0 else -f2 / AREA_B)


def test_4_thesis_loading():
    """7.2 a: the lift cylinder's load always overruns its extension, i.e. it pulls (rod side loaded) on the
    circle and at both test points for every load; 7.2 b: the tilt load changes direction over the circle,
    compression and tension, as the tip swings like a pendulum under the tilt joint."""
    for m in (0.0, D["max_load_kg"]):
        for p in list(circle(180)) + [HIGH, LOW]:
            f1 = boom.static_cylinder_forces(P, *boom.tip_inverse(G, *p), m)[0]
            assert f1 < 0.0, f"lift cylinder pushes ({f1:.0f} N) at {np.round(p, 3)} with {m} kg"
    f2 = np.array([boom.static_cylinder_forces(P, *boom.tip_inverse(G, *p), D["tilt_sign_load_kg"])[1]
                   for p in circle(180)])
    f_min = D["tilt_force_min_N"]
    assert f2.min() <= -f_min and f2.max() >= f_min, \
        f"tilt force {f2.min():.0f}..{f2.max():.0f} N with {D['tilt_sign_load_kg']} kg, not beyond +-{f_min:.0f} N"
    offsets = []
    for p in circle(180):
        joint, tip, _, _ = bodies(*boom.tip_inverse(G, *p))
        offsets.append(tip - joint)
    offsets = np.array(offsets)
    crossings = [k for k in range(len(offsets)) if (offsets[k, 0] < 0.0) != (offsets[k - 1, 0] < 0.0)]
    assert crossings, "the tip must pass under the tilt joint"
    for k in crossings:
        assert max(offsets[k, 1], offsets[k - 1, 1]) < 0.0, "the tip passes the tilt joint's vertical above it"


def test_5_fast_circle_needs_the_dhpms_flow():
    pist = P["dhpms"]["pistons"]
    q_max = pist["count"] * math.pi / 4 * pist["diameter_m"] ** 2 * pist["stroke_m"] * P["dhpms"]["shaft"]["speed_rpm"] / 60
    c = B["circle"]
    assert c["fast_period_s"] < c["medium_period_s"] < c["slow_period_s"]
    omega = 2 * math.pi / c["fast_period_s"]
    n, h = 360, 1e-5

    def pistons(theta):
        p = np.array(c["centre_m"]) + c["radius_m"] * e(theta)
        l1, l2 = cylinder_lengths(*boom.tip_inverse(G, *p))
        return np.array([l1, l2])

    peak = 0.0
    for theta in 2 * math.pi * np.arange(n) / n:
        v = (pistons(theta + h) - pistons(theta - h)) / (2 * h) * omega
        for sign in (1.0, -1.0):  # counter-clockwise and clockwise
            inflow = sum(AREA_A * u if u > 0 else -AREA_B * u for u in sign * v)
            peak = max(peak, inflow)
    assert 0.8 * q_max <= peak <= q_max, f"peak inflow {peak * 6e4:.2f} l/min, DHPMS {q_max * 6e4:.2f} l/min"


def ppr_entry_force():
    """Smallest load force at which the MBC can enter PPr (A->P, P->B): bisection on the mode logic's own
    feasibility test with its entering limits (controllers/mbc/modes.py, Table 3)."""
    from controllers.mbc import modes
    from controllers.mbc.config import MBCConfig

    cfg = MBCConfig.from_params(P)
    lo, hi = 0.0, 50e3
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        if modes.supply_interval(modes.MODES["PPr"], mid, 0.0, cfg.lim_enter, cfg.A_A, cfg.A_B) is None:
            lo = mid
        else:
            hi = mid
    return hi


def test_6_tilt_load_allows_recuperation():
    """7.2 b, Fig. 52-53: where the tilt retracts on the circle its load compresses it enough for the MBC's
    recuperative PPr mode, with the friction of the retraction on top (eq. 6), over the design arc."""
    from plant_rt import boom_design

    fr = CYL["friction"]
    needed = ppr_entry_force() * (1.0 + fr["load_coefficient"]) + fr["Fc_N"]
    assert boom_design.ppr_force(P) == pytest.approx(needed, rel=1e-9)
    sense = {"ccw": 1.0, "cw": -1.0}[D["recuperation_direction"]]
    c = B["circle"]
    n, h = 360, 1e-6
    arc = 0.0
    for theta in 2 * math.pi * np.arange(n) / n:
        p = np.array(c["centre_m"]) + c["radius_m"] * e(theta)
        ahead = np.array(c["centre_m"]) + c["radius_m"] * e(theta + sense * h)
        retracting = cylinder_lengths(*boom.tip_inverse(G, *ahead))[1] < cylinder_lengths(*boom.tip_inverse(G, *p))[1]
        f2 = boom.static_cylinder_forces(P, *boom.tip_inverse(G, *p), D["recuperation_load_kg"])[1]
        if retracting and f2 >= needed:
            arc += 360.0 / n
    assert arc >= D["recuperation_arc_deg"], \
        f"tilt compressed by >= {needed:.0f} N while retracting over {arc:.0f} deg, need {D['recuperation_arc_deg']}"

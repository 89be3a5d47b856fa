"""Design of the boom geometry that the thesis leaves open (REFERENCE 1; thesis 5.1, 6.1.9, 7.1, 7.2).

App. C's dimensioned figure of the mechanism is missing, so the link lengths, the base joint, the four
cylinder attachment points and the circle are chosen here to meet the thesis's observable facts:

  1. both step-test points and the whole circle inside both strokes, one elbow branch;
  2. with 200 kg the lowest natural frequency (eq. 10) is ~2.6 Hz at [2.0, 0.8] m, the lowest of the
     circle and the test points, and highest near [0.9, -1.1] m (5.1, Fig. 24, 7.1);
  3. 300 kg held statically below 14 MPa in the loaded chamber (15 MPa limit of 7.2, margin for dynamics);
  4. the loading of 7.2 (numbered list after Fig. 52): the lift cylinder's load "constantly overruns towards
     the extending direction", so it pulls (rod side B carries the weight; retracting raises the boom) on
     the circle and at both test points for 0-300 kg; the tilt load "changes in both magnitude and
     direction": with 100 kg the tilt force over the circle reaches both compression and tension, the tip
     swinging like a pendulum under the tilt joint;
  5. the fast circle needs peak cylinder inflow below the DHPMS's maximum flow (6.1.9);
  6. the tilt recuperates (7.2 b, Fig. 52-53): where it retracts on the circle (in the [design]
     direction), its load compresses it strongly enough for the MBC's PPr mode (:func:`ppr_force`) over
     an arc, with the [design] recuperation load.

Besides, the whole strokes must be usable (no toggle, no elbow or wrap change from end stop to end stop),
the circle stays above the lower test point and the lift cylinder's base pin above the floor.

``python -m plant_rt.boom_design`` prints the figures of the geometry in ``machine/data/boom.toml`` (the
comment block there). ``--optimise`` runs a differential-evolution search followed by Nelder-Mead and
prints the geometry it finds; ``--from-toml`` puts the stored geometry into the initial population.
``--recuperation`` runs a local search from the stored geometry for the largest tilt recuperation force
(6) with every hard constraint met. The stored geometry came from a chain of such runs, each started
from the previous result, rounded to 1 mm.
"""

from __future__ import annotations

import copy
import math
import textwrap

import numba
import numpy as np
import scipy.optimize

from machine import boom, params
from machine.usage import ArgumentParser

LPM = 6e4  # (l/min) per (m^3/s)

# Margins the search keeps beyond the constraints (project choices, so that rounding the result to
# millimetres and the tests' looser limits both hold).
STROKE_MARGIN_FACTOR = 1.1    # x the [design] stroke margin
PRESSURE_FACTOR = 0.99        # x the [design] static pressure limit
FREQUENCY_MARGIN_HZ = (0.1, 0.01)  # f_low inside the [design] band by these at its low and high end
FREQUENCY_ORDER_HZ = 0.02     # test points lowest / highest by at least this
FLOW_TARGET, FLOW_MIN, FLOW_MAX = 0.88, 0.82, 0.90   # peak inflow of the fast circle / DHPMS maximum flow (0.98
#                               left the DHPMS saturated on the fast circle, the other line starved)
REACH_DEG = 15.0              # elbow angle kept this far from straight and from folded at all points
REACH_SLACK_M = 0.055         # every point this far inside the annulus |L1 - L2| .. L1 + L2 around O
TOGGLE_COS = 0.9992           # |cos| of a cylinder's included angle at its stroke ends (no toggle, 2.3 deg)
ARM_MIN_M = 0.06              # smallest moment arm at a design point
LIFT_PULL_MIN_N = 500.0       # lift cylinder pull (tension) for 0 and max_load_kg, everywhere
TILT_FORCE_FACTOR = 1.1       # x the [design] tilt_force_min_N each way over the circle
RECUPERATION_FACTOR = 1.0     # x the PPr force (ppr_force) over the [design] recuperation arc
RECUPERATION_GOAL = 1.2       # soft target of the same (more is better)
TILT_DROP_M = 0.3             # where the tip passes the tilt joint's vertical it is this far below it
LIFT_Q_MAX_DEG = 150.0        # |q1| over the whole lift stroke (no wrap of the inverse)
TILT_Q_DEG = (10.0, 170.0)    # |q2| over the whole tilt stroke: never straight, never folded onto the lift link

# Relative weights of the hard constraints' violations (1 unless given): if not all can be met, the
# search gives way on the static pressure first, keeping the loading signs and the frequency (7.2, 5.1).
WEIGHTS = {"pressure": 0.1, "frequency_band": 10.0, "arm_size": 0.1, "full_stroke": 0.3}

# Search variables: name, (low, high). Points as in boom.toml: lift base point in the fixed frame from O,
# lift link point in the lift-link frame from O, tilt points in their link frames from the tilt joint.
VARIABLES = [
    ("lift_length_m", (1.2, 2.8)),
    ("tilt_length_m", (0.6, 1.8)),
    ("base_x", (-1.2, 1.0)),
    ("base_y", (-1.19, 0.8)),
    ("lift_base_x", (-0.8, 0.8)),
    ("lift_base_y", (-0.9, 1.6)),
    ("lift_link_s", (-0.6, 1.8)),
    ("lift_link_n", (-0.5, 0.5)),
    ("tilt_lift_s", (-1.3, 0.3)),
    ("tilt_lift_n", (-0.5, 0.5)),
    ("tilt_tilt_s", (-0.5, 0.5)),
    ("tilt_tilt_n", (-0.5, 0.5)),
    ("centre_x", (1.0, 2.2)),
    ("centre_y", (-0.7, 0.4)),
    ("radius", (0.4, 1.0)),
]


def with_design(P: dict, z) -> dict:
    """A copy of P whose ``boom`` geometry is the search vector z (see VARIABLES)."""
    Q = dict(P)
    Q["boom"] = b = copy.deepcopy(P["boom"])
    v = dict(zip((name for name, _ in VARIABLES), (float(t) for t in z)))
    b["links"]["lift_length_m"] = v["lift_length_m"]
    b["links"]["tilt_length_m"] = v["tilt_length_m"]
    b["links"]["base_joint_m"] = [v["base_x"], v["base_y"]]
    b["lift_cylinder"]["base_point_m"] = [v["lift_base_x"], v["lift_base_y"]]
    b["lift_cylinder"]["link_point_m"] = [v["lift_link_s"], v["lift_link_n"]]
    b["tilt_cylinder"]["lift_link_point_m"] = [v["tilt_lift_s"], v["tilt_lift_n"]]
    b["tilt_cylinder"]["tilt_link_point_m"] = [v["tilt_tilt_s"], v["tilt_tilt_n"]]
    b["circle"]["centre_m"] = [v["centre_x"], v["centre_y"]]
    b["circle"]["radius_m"] = v["radius"]
    return Q


def design_vector(P: dict) -> np.ndarray:
    """The search vector z of the geometry in P (inverse of :func:`with_design`)."""
    b = P["boom"]
    return np.array([
        b["links"]["lift_length_m"], b["links"]["tilt_length_m"], *b["links"]["base_joint_m"],
        *b["lift_cylinder"]["base_point_m"], *b["lift_cylinder"]["link_point_m"],
        *b["tilt_cylinder"]["lift_link_point_m"], *b["tilt_cylinder"]["tilt_link_point_m"],
        *b["circle"]["centre_m"], b["circle"]["radius_m"],
    ])


@numba.njit(cache=True)
def _pose_figures(g, pts, hyd, m_freq, m_max, m_tilt, m_rec, omega_circle, n_circle, cx, cy):
    """Per tip point: cos q2, x1, r1, x2, r2, f_low [Hz] (m_freq), p1, p2 [Pa] (m_max), F1 (no load) [N],
    horizontal offset of the tip from the tilt joint [m], for circle points the peak inflow [m^3/s] of
    the two directions at the circle's angular speed omega_circle, F2 (m_max) [N], F1 (m_max) [N],
    F2 (m_tilt) [N], vertical offset of the tip from the tilt joint [m], for circle points the tilt piston
    velocity [m/s] on the counter-clockwise circle, F2 (m_rec) [N]."""
    stroke1, stroke2, area_a, area_b, v_dead, v_hose, b_oil, b_hose = hyd
    out = np.empty((pts.shape[0], 17))
    for k in range(pts.shape[0]):
        x, y = pts[k, 0], pts[k, 1]
        dx, dy = x - g[boom.OX], y - g[boom.OY]
        out[k, 0] = (dx * dx + dy * dy - g[boom.L1] ** 2 - g[boom.L2] ** 2) / (2.0 * g[boom.L1] * g[boom.L2])
        q1, q2 = boom.tip_inverse(g, x, y)
        x1, r1, x2, r2 = boom.cylinder_positions(g, q1, q2)
        out[k, 1], out[k, 2], out[k, 3], out[k, 4] = x1, r1, x2, r2
        k1 = boom.cylinder_stiffness(x1, stroke1, area_a, area_b, v_dead, v_hose, b_oil, b_hose) * r1 * r1
        k2 = boom.cylinder_stiffness(x2, stroke2, area_a, area_b, v_dead, v_hose, b_oil, b_hose) * r2 * r2
        m11, m12, m22 = boom.mass_matrix(g, q2, m_freq)
        a = m11 * m22 - m12 * m12
        b = k1 * m22 + k2 * m11
        lam = (b - math.sqrt(max(b * b - 4.0 * a * k1 * k2, 0.0))) / (2.0 * a)
        out[k, 5] = math.sqrt(max(lam, 0.0)) / (2.0 * math.pi)
        h1, h2 = boom.bias_torques(g, q1, q2, 0.0, 0.0, m_max)
        f1, f2 = h1 / r1, h2 / r2
        out[k, 6] = f1 / area_a if f1 >= 0.0 else -f1 / area_b
        out[k, 7] = f2 / area_a if f2 >= 0.0 else -f2 / area_b
        out[k, 11] = f2
        out[k, 12] = f1
        h1, h2 = boom.bias_torques(g, q1, q2, 0.0, 0.0, m_tilt)
        out[k, 13] = h2 / r2
        h1, h2 = boom.bias_torques(g, q1, q2, 0.0, 0.0, m_rec)
        out[k, 16] = h2 / r2
        h1, h2 = boom.bias_torques(g, q1, q2, 0.0, 0.0, 0.0)
        out[k, 8] = h1 / r1
        out[k, 9] = g[boom.L2] * math.cos(q1 + q2)
        out[k, 14] = g[boom.L2] * math.sin(q1 + q2)
        out[k, 10] = 0.0
        out[k, 15] = 0.0
        if k < n_circle:
            vx, vy = -omega_circle * (y - cy), omega_circle * (x - cx)
            s1, c1, s12, c12 = math.sin(q1), math.cos(q1), math.sin(q1 + q2), math.cos(q1 + q2)
            j11, j12 = -g[boom.L1] * s1 - g[boom.L2] * s12, -g[boom.L2] * s12
            j21, j22 = g[boom.L1] * c1 + g[boom.L2] * c12, g[boom.L2] * c12
            det = j11 * j22 - j12 * j21
            qd1, qd2 = (j22 * vx - j12 * vy) / det, (-j21 * vx + j11 * vy) / det
            peak = 0.0
            for sgn in (1.0, -1.0):
                q = 0.0
                for xd in (sgn * r1 * qd1, sgn * r2 * qd2):
                    q += area_a * xd if xd >= 0.0 else -area_b * xd
                peak = max(peak, q)
            out[k, 10] = peak
            out[k, 15] = r2 * qd2
    return out


def _drop_at_crossing(offset, drop) -> float:
    """Highest vertical offset of the tip from the tilt joint where the circle's tip crosses the joint's
    vertical (interpolated between the neighbouring points; 1 m if it never crosses)."""
    worst = None
    n = len(offset)
    for k in range(n):
        a, b = offset[k], offset[(k + 1) % n]
        if (a < 0.0) != (b < 0.0):
            u = a / (a - b)
            y = float(drop[k] + u * (drop[(k + 1) % n] - drop[k]))
            worst = y if worst is None else max(worst, y)
    return 1.0 if worst is None else worst


def _hyd(P: dict) -> np.ndarray:
    c = P["cylinders"]
    area_a, area_b = boom.cylinder_areas(P)
    return np.array([c["lift"]["stroke_m"], c["tilt"]["stroke_m"], area_a, area_b,
                     c["common"]["dead_volume_m3"], c["common"]["hose_volume_m3"],
                     P["fluid"]["oil"]["bulk_modulus_Pa"], c["common"]["hose_bulk_modulus_Pa"]])


def dhpms_max_flow(P: dict) -> float:
    """Geometric maximum flow of the DHPMS [m^3/s]: N pistons x displacement x shaft speed (4.1, App. C)."""
    p = P["dhpms"]["pistons"]
    disp = math.pi / 4.0 * p["diameter_m"] ** 2 * p["stroke_m"]
    return p["count"] * disp * P["dhpms"]["shaft"]["speed_rpm"] / 60.0


def ppr_force(P: dict) -> float:
    """Smallest tilt load force [N] at which the MBC can enter PPr (A->P, P->B, retracting), plus the
    Coulomb friction that the retraction must overcome (5.3.2, Table 3; mbc.toml, eq. 6 with its load term:
    Fc + load_coefficient |F|, F the pressure force).

    Inlet B at p_S - dp_in, outlet A at p_S + dp_out, inlet not below p_chamber_min, so p_S >=
    p_chamber_min + dp_in and F = p_A A_A - p_B A_B >= p_chamber_min (A_A - A_B) + (dp_in + dp_out) A_A.
    """
    m = P["mbc"]
    area_a, area_b = boom.cylinder_areas(P)
    dp_in, dp_out = m["dp"]["target_Pa"], m["dp"]["outflow_target_Pa"]
    force = m["pressure"]["chamber_min_Pa"] * (area_a - area_b) + (dp_in + dp_out) * area_a
    fr = P["cylinders"]["friction"]
    return force * (1.0 + fr["load_coefficient"]) + fr["Fc_N"]


def _recuperation(velocity, force, arc_deg: float, needed: float) -> tuple[float, float]:
    """(force exceeded over arc_deg of the circle while the tilt retracts, arc [deg] with force >= needed)."""
    n = len(force)
    candidates = np.sort(np.where(velocity < 0.0, force, -np.inf))[::-1]
    k = max(1, int(math.ceil(arc_deg / 360.0 * n)))
    return float(candidates[k - 1]), float(360.0 / n * np.count_nonzero(candidates >= needed))


def figures(P: dict, n_circle: int = 180) -> dict:
    """The design's achieved figures for constraints 1-5 (see the module docstring)."""
    b = P["boom"]
    g = boom.geometry_vector(P)
    pts = np.vstack([boom.circle_points(P, n_circle), b["test_points"]["high_frequency_m"],
                     b["test_points"]["low_frequency_m"]])
    d = b["design"]
    omega = 2.0 * math.pi / b["circle"]["fast_period_s"]
    cx, cy = b["circle"]["centre_m"]
    t = _pose_figures(g, pts, _hyd(P), d["frequency_load_kg"], d["max_load_kg"], d["tilt_sign_load_kg"],
                      d["recuperation_load_kg"], omega, n_circle, cx, cy)
    needed = ppr_force(P)
    sense = {"ccw": 1.0, "cw": -1.0}[d["recuperation_direction"]]
    f_rec, arc_rec = _recuperation(sense * t[:n_circle, 15], t[:n_circle, 16], d["recuperation_arc_deg"], needed)
    c = P["cylinders"]
    s1, s2 = c["lift"]["stroke_m"], c["tilt"]["stroke_m"]
    lengths = []
    for ia, ib, lmin, stroke in ((boom.LIFT_A, boom.LIFT_B, c["lift"]["min_length_m"], s1),
                                 (boom.TILT_A, boom.TILT_B, c["tilt"]["min_length_m"], s2)):
        a, r = g[ia], g[ib]
        lengths.append([float((a * a + r * r - l * l) / (2 * a * r)) for l in (lmin, lmin + stroke)])
    f = t[:, 5]
    ends = [boom.joints_from_cylinders(g, x1, x2) for x1, x2 in ((0.0, 0.0), (s1, s2))]
    return {
        "q1_full_stroke_deg": tuple(float(math.degrees(q[0])) for q in ends),
        "q2_full_stroke_deg": tuple(float(math.degrees(q[1])) for q in ends),
        "cos_q2_max": float(np.max(np.abs(t[:, 0]))),
        "reach_slack_m": float(min(np.min(g[boom.L1] + g[boom.L2] - np.hypot(*(pts - [g[boom.OX], g[boom.OY]]).T)),
                                   np.min(np.hypot(*(pts - [g[boom.OX], g[boom.OY]]).T) - abs(g[boom.L1] - g[boom.L2])))),
        "lift_margin_m": float(min(t[:, 1].min(), s1 - t[:, 1].max())),
        "tilt_margin_m": float(min(t[:, 3].min(), s2 - t[:, 3].max())),
        "lift_x_range_m": (float(t[:, 1].min()), float(t[:, 1].max())),
        "tilt_x_range_m": (float(t[:, 3].min()), float(t[:, 3].max())),
        "lift_arm_range_m": (float(t[:, 2].min()), float(t[:, 2].max())),
        "tilt_arm_range_m": (float(t[:, 4].min()), float(t[:, 4].max())),
        "full_stroke_cos": lengths,
        "f_low_hz": float(f[-1]),
        "f_high_hz": float(f[-2]),
        "f_circle_range_hz": (float(f[:n_circle].min()), float(f[:n_circle].max())),
        "f_min_point": pts[int(np.argmin(f))].tolist(),
        "f_max_point": pts[int(np.argmax(f))].tolist(),
        "p_lift_max_Pa": float(t[:, 6].max()),
        "p_tilt_max_Pa": float(t[:, 7].max()),
        "F_lift_max_N": float(max(t[:, 8].max(), t[:, 12].max())),
        "F_lift_range_N": (float(min(t[:, 8].min(), t[:, 12].min())), float(max(t[:, 8].max(), t[:, 12].max()))),
        "tilt_offset_range_m": (float(t[:n_circle, 9].min()), float(t[:n_circle, 9].max())),
        "tilt_drop_at_crossing_m": _drop_at_crossing(t[:n_circle, 9], t[:n_circle, 14]),
        "F_tilt_range_N": (float(t[:n_circle, 11].min()), float(t[:n_circle, 11].max())),
        "F_tilt_sign_load_range_N": (float(t[:n_circle, 13].min()), float(t[:n_circle, 13].max())),
        "peak_inflow_lpm": float(t[:n_circle, 10].max() * LPM),
        "F_tilt_recuperation_N": f_rec,
        "tilt_recuperation_arc_deg": arc_rec,
        "F_ppr_N": needed,
        "circle_bottom_m": b["circle"]["centre_m"][1] - b["circle"]["radius_m"],
        "lower_test_point_y_m": b["test_points"]["high_frequency_m"][1],
        "lift_base_pivot_y_m": b["links"]["base_joint_m"][1] + b["lift_cylinder"]["base_point_m"][1],
        "dhpms_max_lpm": dhpms_max_flow(P) * LPM,
    }


def shortfalls(fig: dict, P: dict) -> dict:
    """Scaled violations of the hard design constraints (each <= 0 when met, with the search's margin)."""
    d = P["boom"]["design"]
    margin = STROKE_MARGIN_FACTOR * d["stroke_margin_m"]
    lo_arm = min(abs(v) for v in fig["lift_arm_range_m"] + fig["tilt_arm_range_m"])
    lo, hi = d["frequency_band_hz"]
    tilt_min = TILT_FORCE_FACTOR * d["tilt_force_min_N"]
    out = {
        "frequency_band": max(lo + FREQUENCY_MARGIN_HZ[0] - fig["f_low_hz"], fig["f_low_hz"] - hi + FREQUENCY_MARGIN_HZ[1])
        / 0.1,
        "lowest_at_low_point": (fig["f_low_hz"] + FREQUENCY_ORDER_HZ - fig["f_circle_range_hz"][0]) / 0.01,
        "highest_at_high_point": (fig["f_circle_range_hz"][1] + FREQUENCY_ORDER_HZ - fig["f_high_hz"]) / 0.01,
        "reach": (fig["cos_q2_max"] - math.cos(math.radians(REACH_DEG))) / 0.01,
        "reach_distance": (REACH_SLACK_M - fig["reach_slack_m"]) / 0.005,
        "lift_stroke": (margin - fig["lift_margin_m"]) / 0.005,
        "tilt_stroke": (margin - fig["tilt_margin_m"]) / 0.005,
        "full_stroke": (max(abs(c) for pair in fig["full_stroke_cos"] for c in pair) - TOGGLE_COS) / 0.002,
        "arm_size": (ARM_MIN_M - lo_arm) / 0.01,
        "lift_arm_sign": -fig["lift_arm_range_m"][0] * fig["lift_arm_range_m"][1] / 1e-4,
        "tilt_arm_sign": -fig["tilt_arm_range_m"][0] * fig["tilt_arm_range_m"][1] / 1e-4,
        "pressure": (max(fig["p_lift_max_Pa"], fig["p_tilt_max_Pa"]) - PRESSURE_FACTOR * d["static_pressure_max_Pa"])
        / 0.1e6,
        "lift_pulls": (fig["F_lift_max_N"] + LIFT_PULL_MIN_N) / 200.0,
        "tilt_tension": (fig["F_tilt_sign_load_range_N"][0] + tilt_min) / 100.0,
        "tilt_compression": (tilt_min - fig["F_tilt_sign_load_range_N"][1]) / 100.0,
        "tilt_recuperation": (RECUPERATION_FACTOR * fig["F_ppr_N"] - fig["F_tilt_recuperation_N"]) / 200.0,
        "tilt_pendulum": (fig["tilt_drop_at_crossing_m"] + TILT_DROP_M) / 0.02,
        "circle_above_lower_point": (fig["lower_test_point_y_m"] - fig["circle_bottom_m"]) / 0.01,
        "lift_pivot_above_floor": (d["floor_y_m"] - fig["lift_base_pivot_y_m"]) / 0.01,
        "lift_range": max(abs(q) for q in fig["q1_full_stroke_deg"]) - LIFT_Q_MAX_DEG,
        "tilt_range": max(abs(abs(q) - 0.5 * sum(TILT_Q_DEG)) for q in fig["q2_full_stroke_deg"])
        - 0.5 * (TILT_Q_DEG[1] - TILT_Q_DEG[0]),
        "tilt_branch": -min(q * P["boom"]["links"]["elbow"] for q in fig["q2_full_stroke_deg"]),
        "flow": (fig["peak_inflow_lpm"] / fig["dhpms_max_lpm"] - FLOW_MAX) / 0.005,
        "flow_min": (FLOW_MIN - fig["peak_inflow_lpm"] / fig["dhpms_max_lpm"]) / 0.005,
    }
    return out


def penalty(fig: dict, P: dict) -> float:
    """Heavily weighted squared constraint violations plus soft targets (2.6 Hz, 88 % of the DHPMS flow,
    tilt recuperation force)."""
    hard = sum(WEIGHTS.get(k, 1.0) * max(0.0, v) ** 2 for k, v in shortfalls(fig, P).items())
    soft = ((fig["f_low_hz"] - P["boom"]["design"]["target_frequency_hz"]) / 0.05) ** 2
    soft += sum(max(0.0, 0.1 - fig[k]) / 0.05 for k in ("lift_margin_m", "tilt_margin_m")) ** 2
    soft += ((fig["peak_inflow_lpm"] / fig["dhpms_max_lpm"] - FLOW_TARGET) / 0.02) ** 2
    soft += (max(0.0, RECUPERATION_GOAL * fig["F_ppr_N"] - fig["F_tilt_recuperation_N"]) / 1000.0) ** 2
    return 100.0 * hard + soft


def _search_figures(z, P):
    """(design P of z, its figures on 72 circle points) or None where the geometry breaks down."""
    Q = with_design(P, z)
    try:
        fig = figures(Q, n_circle=72)
    except (ValueError, ZeroDivisionError):
        return None
    if not all(np.isfinite(v).all() for v in map(np.asarray, fig.values())):
        return None
    return Q, fig


def _objective(z, P):
    found = _search_figures(z, P)
    return 1e9 if found is None else penalty(found[1], found[0])


def _extra_geometry_penalty(z) -> float:
    v = dict(zip((name for name, _ in VARIABLES), z))
    # The lift cylinder's link point must lie on the lift link.
    return (max(0.0, v["lift_link_s"] - (v["lift_length_m"] - 0.1)) / 0.01) ** 2


def optimise(P: dict, seed: int = 1, maxiter: int = 400, x0=None) -> np.ndarray:
    """Differential-evolution search of the VARIABLES minimising :func:`penalty` (x0: a start member)."""
    def cost(z):
        return _objective(z, P) + _extra_geometry_penalty(z)

    res = scipy.optimize.differential_evolution(cost, [b for _, b in VARIABLES], seed=seed, maxiter=maxiter,
                                                popsize=40, tol=1e-10, polish=False, workers=1, x0=x0)
    res = scipy.optimize.minimize(cost, res.x, method="Nelder-Mead", bounds=[b for _, b in VARIABLES],
                                  options={"maxiter": 20000, "xatol": 1e-5, "fatol": 1e-8})
    return res.x


def maximise_recuperation(P: dict, x0, weights=(1.0, 10.0, 100.0, 1000.0), rounds: int = 3) -> np.ndarray:
    """Local search from x0 for the largest tilt recuperation force (constraint 6) with every other hard
    constraint of :func:`shortfalls` met: exterior quadratic penalty with growing weights, Nelder-Mead."""
    bounds = [b for _, b in VARIABLES]

    def cost(z, weight):
        found = _search_figures(z, P)
        if found is None:
            return 1e9
        Q, fig = found
        miss = sum(max(0.0, v) ** 2 for k, v in shortfalls(fig, Q).items() if k != "tilt_recuperation")
        return -fig["F_tilt_recuperation_N"] / 1000.0 + weight * (miss + _extra_geometry_penalty(z))

    z = np.asarray(x0, dtype=float)
    for weight in weights:
        for _ in range(rounds):
            z = scipy.optimize.minimize(cost, z, args=(weight,), method="Nelder-Mead", bounds=bounds,
                                        options={"maxfev": 25000, "xatol": 1e-7, "fatol": 1e-10,
                                                 "adaptive": True}).x
    return z


def report(P: dict) -> str:
    """The achieved figures of the geometry in P, as the comment block of boom.toml."""
    fig = figures(P)
    c, b = P["cylinders"], P["boom"]
    flows = [fig["peak_inflow_lpm"] * b["circle"]["fast_period_s"] / b["circle"][f"{k}_period_s"]
             for k in ("fast", "medium", "slow")]
    lines = [
        "1. piston positions over the circle and both test points: lift {:.3f}..{:.3f} m of {:.1f} m, "
        "tilt {:.3f}..{:.3f} m of {:.1f} m".format(*fig["lift_x_range_m"], c["lift"]["stroke_m"],
                                                     *fig["tilt_x_range_m"], c["tilt"]["stroke_m"]),
        "   smallest margin to an end: lift {:.0f} mm, tilt {:.0f} mm".format(
            1e3 * fig["lift_margin_m"], 1e3 * fig["tilt_margin_m"]),
        "   elbow angle |q2| at least {:.0f} deg from straight and from folded (|cos q2| <= {:.3f})".format(
            math.degrees(math.acos(fig["cos_q2_max"])), fig["cos_q2_max"]),
        "   whole strokes: q1 {:.1f}..{:.1f} deg, q2 {:.1f}..{:.1f} deg (x = 0 .. stroke); moment arms "
        "on the design points lift {:.3f}..{:.3f} m, tilt {:.3f}..{:.3f} m".format(
            *fig["q1_full_stroke_deg"], *fig["q2_full_stroke_deg"], *fig["lift_arm_range_m"],
            *fig["tilt_arm_range_m"]),
        "2. lowest natural frequency, {:.0f} kg: {:.3f} Hz ({:.1f} rad/s) at {}, {:.3f} Hz at {}; "
        "circle {:.3f}..{:.3f} Hz".format(b["design"]["frequency_load_kg"], fig["f_low_hz"],
                                          2 * math.pi * fig["f_low_hz"], b["test_points"]["low_frequency_m"],
                                          fig["f_high_hz"], b["test_points"]["high_frequency_m"],
                                          *fig["f_circle_range_hz"]),
        "3. static pressure of the loaded chamber, {:.0f} kg: lift {:.2f} MPa, tilt {:.2f} MPa (max over "
        "circle and test points)".format(b["design"]["max_load_kg"], fig["p_lift_max_Pa"] / 1e6,
                                        fig["p_tilt_max_Pa"] / 1e6),
        "4. lift force (0..{:.0f} kg, circle and test points) {:.0f}..{:.0f} N (pull); tilt force over the "
        "circle {:.0f}..{:.0f} N with {:.0f} kg, {:.0f}..{:.0f} N with {:.0f} kg; tip {:.3f}..{:.3f} m "
        "horizontally from the tilt joint, {:.3f} m below it where it passes under it".format(
            b["design"]["max_load_kg"], *fig["F_lift_range_N"], *fig["F_tilt_sign_load_range_N"],
            b["design"]["tilt_sign_load_kg"], *fig["F_tilt_range_N"], b["design"]["max_load_kg"],
            *fig["tilt_offset_range_m"], -fig["tilt_drop_at_crossing_m"]),
        "5. peak cylinder inflow: fast {:.2f}, medium {:.2f}, slow {:.2f} l/min; DHPMS maximum {:.2f} l/min".format(
            *flows, fig["dhpms_max_lpm"]),
        "6. tilt retracting on the tip frame's {} circle (the thesis's {}) with {:.0f} kg: compression above {:.0f} N "
        "over {:.0f} deg; above the PPr force {:.0f} N over {:.0f} deg".format(
            b["design"]["recuperation_direction"].upper(),
            "CW" if b["design"]["recuperation_direction"] == b["circle"]["thesis_cw_sense"] else "CCW",
            b["design"]["recuperation_load_kg"],
            fig["F_tilt_recuperation_N"], b["design"]["recuperation_arc_deg"], fig["F_ppr_N"],
            fig["tilt_recuperation_arc_deg"]),
    ]
    out = [w for line in lines for w in textwrap.wrap(line, 104, subsequent_indent="   ")]
    return "\n".join("# " + s for s in out)


def main(argv=None) -> None:
    parser = ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--optimise", action="store_true", help="search a geometry from scratch")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--maxiter", type=int, default=400)
    parser.add_argument("--from-toml", action="store_true", help="start the search from boom.toml's geometry")
    parser.add_argument("--recuperation", action="store_true",
                        help="local search from boom.toml's geometry for the largest tilt recuperation force")
    args = parser.parse_args(argv)
    P = params.load()
    if args.optimise or args.recuperation:
        if args.recuperation:
            z = maximise_recuperation(P, design_vector(P))
        else:
            z = optimise(P, args.seed, args.maxiter, design_vector(P) if args.from_toml else None)
        for (name, _), value in zip(VARIABLES, z):
            print(f"{name} = {value:.4f}")
        P = with_design(P, z)
        print("penalty", penalty(figures(P), P))
        print({k: round(v, 3) for k, v in shortfalls(figures(P), P).items() if v > 0})
    print(report(P))


if __name__ == "__main__":
    main()

"""Rigid-body model of the two-cylinder boom (thesis 6.1.1, App. C; geometry: ``machine/data/boom.toml``).

A planar 2-DOF arm: the lift link turns about the base joint O, the tilt link about the tilt joint at the
end of the lift link; a point load mass sits at the tip of the tilt link. Gravity is -y. The cylinders are
massless force elements between attachment points (6.1.1), so they enter only through their lengths and
moment arms.

Conventions (all SI):
  - q1 is the absolute angle of the lift link from +x, q2 the angle of the tilt link relative to the lift
    link, both counter-clockwise positive. Tip = O + L1 e(q1) + L2 e(q1 + q2), e(a) = (cos a, sin a).
  - Piston position x = pin-to-pin length - minimum length (0 = fully retracted).
  - Moment arm r_i = dx_i/dq_i (signed). A cylinder force F_i, positive when it pushes (extends), gives the
    joint torque tau_i = F_i r_i; the equations of motion are M(q) qdd + h(q, qd) = tau.
  - The lift cylinder's length depends on q1 only, the tilt cylinder's on q2 only, so the Jacobian
    from joint rates to piston rates is diag(r1, r2).

The ``@njit`` functions take the float64 geometry vector ``g`` of :func:`geometry_vector` and scalars and
return floats or tuples of floats, so that they compile into the plant's integration loop. The plain
Python helpers below them (frequencies, static forces, circle) serve design, tests and controllers.
"""

from __future__ import annotations

import math

import numba
import numpy as np

# Layout of the geometry vector g.
L1, L2, OX, OY, ELBOW = 0, 1, 2, 3, 4
# Each cylinder: radius of its moving point from its joint (a), of its fixed point (b), angle offset
# between them (delta), branch sign of the included angle (sign), minimum pin-to-pin length.
LIFT_A, LIFT_B, LIFT_DELTA, LIFT_SIGN, LIFT_LMIN = 5, 6, 7, 8, 9
TILT_A, TILT_B, TILT_DELTA, TILT_SIGN, TILT_LMIN = 10, 11, 12, 13, 14
M1, M2, C1, C2, I1, I2, GRAV = 15, 16, 17, 18, 19, 20, 21
G_SIZE = 22


def _polar(point) -> tuple[float, float]:
    return math.hypot(point[0], point[1]), math.atan2(point[1], point[0])


def geometry_vector(P: dict) -> np.ndarray:
    """Pack ``P['boom']`` and the cylinders' minimum lengths (``P['cylinders']``) into the vector ``g``.

    A cylinder between a point rotating with a joint (radius a, angle alpha_a in its link frame) and a
    point fixed to the other side of the joint (radius b, angle alpha_b) has the length
    l^2 = a^2 + b^2 - 2 a b cos(q + alpha_a - alpha_b); ``g`` holds a, b and delta = alpha_a - alpha_b.
    The sign of sin(q + delta) fixes which of the two mirror-image branches the working range uses
    (needed by :func:`joints_from_cylinders`); it is taken at the pose of the circle's centre.
    """
    b = P["boom"]
    links, bodies = b["links"], b["bodies"]
    g = np.zeros(G_SIZE)
    g[L1] = links["lift_length_m"]
    g[L2] = links["tilt_length_m"]
    g[OX], g[OY] = links["base_joint_m"]
    g[ELBOW] = links["elbow"]
    # Lift: link point in the lift-link frame from O, base point in the fixed frame from O.
    a, alpha_a = _polar(b["lift_cylinder"]["link_point_m"])
    r, alpha_b = _polar(b["lift_cylinder"]["base_point_m"])
    g[LIFT_A], g[LIFT_B], g[LIFT_DELTA] = a, r, alpha_a - alpha_b
    g[LIFT_LMIN] = P["cylinders"]["lift"]["min_length_m"]
    # Tilt: tilt-link point in the tilt-link frame, lift-link point in the lift-link frame, both from the
    # tilt joint.
    a, alpha_a = _polar(b["tilt_cylinder"]["tilt_link_point_m"])
    r, alpha_b = _polar(b["tilt_cylinder"]["lift_link_point_m"])
    g[TILT_A], g[TILT_B], g[TILT_DELTA] = a, r, alpha_a - alpha_b
    g[TILT_LMIN] = P["cylinders"]["tilt"]["min_length_m"]
    # Bodies: uniform solid rods (App. C), centre of mass at mid-length, inertia about it m (L^2/12 + R^2/4).
    radius = 0.5 * bodies["rod_diameter_m"]
    g[M1], g[M2] = bodies["lift_mass_kg"], bodies["tilt_mass_kg"]
    g[C1], g[C2] = 0.5 * g[L1], 0.5 * g[L2]
    g[I1] = g[M1] * (g[L1] ** 2 / 12.0 + radius**2 / 4.0)
    g[I2] = g[M2] * (g[L2] ** 2 / 12.0 + radius**2 / 4.0)
    g[GRAV] = bodies["gravity_m_s2"]
    cx, cy = b["circle"]["centre_m"]
    q1, q2 = tip_inverse(g, cx, cy)
    g[LIFT_SIGN] = 1.0 if math.sin(q1 + g[LIFT_DELTA]) >= 0.0 else -1.0
    g[TILT_SIGN] = 1.0 if math.sin(q2 + g[TILT_DELTA]) >= 0.0 else -1.0
    return g


@numba.njit(cache=True)
def _length_and_arm(a, b, delta, q):
    phi = q + delta
    length = math.sqrt(a * a + b * b - 2.0 * a * b * math.cos(phi))
    return length, a * b * math.sin(phi) / length


@numba.njit(cache=True)
def _joint_from_length(a, b, delta, sign, length):
    c = (a * a + b * b - length * length) / (2.0 * a * b)
    c = min(1.0, max(-1.0, c))
    q = sign * math.acos(c) - delta
    return math.atan2(math.sin(q), math.cos(q))


@numba.njit(cache=True)
def cylinder_positions(g, q1, q2):
    """Piston positions from fully retracted [m] and moment arms dx/dq [m/rad]: (x1, dx1_dq1, x2, dx2_dq2).

    The lift cylinder spans the base point and the lift link (depends on q1), the tilt cylinder the lift
    and tilt links (depends on q2 only), 6.1.1.
    """
    l1, r1 = _length_and_arm(g[LIFT_A], g[LIFT_B], g[LIFT_DELTA], q1)
    l2, r2 = _length_and_arm(g[TILT_A], g[TILT_B], g[TILT_DELTA], q2)
    return l1 - g[LIFT_LMIN], r1, l2 - g[TILT_LMIN], r2


@numba.njit(cache=True)
def joints_from_cylinders(g, x1, x2):
    """Joint angles (q1, q2) from piston positions, the inverse of :func:`cylinder_positions` (closed form).

    Used for the measured-position side (encoders on the pistons, 4.4) and for initial conditions.
    """
    q1 = _joint_from_length(g[LIFT_A], g[LIFT_B], g[LIFT_DELTA], g[LIFT_SIGN], x1 + g[LIFT_LMIN])
    q2 = _joint_from_length(g[TILT_A], g[TILT_B], g[TILT_DELTA], g[TILT_SIGN], x2 + g[TILT_LMIN])
    return q1, q2


@numba.njit(cache=True)
def _load_terms(g, m_load):
    """Tilt link + tip load lumped: first moment about the tilt joint and inertia about it."""
    m2c2 = g[M2] * g[C2] + m_load * g[L2]
    i2j = g[I2] + g[M2] * g[C2] * g[C2] + m_load * g[L2] * g[L2]
    return m2c2, i2j


@numba.njit(cache=True)
def mass_matrix(g, q2, m_load):
    """Joint-space mass matrix (M11, M12, M22) of the two rods and the tip point mass (6.1.1, App. C)."""
    m2c2, i2j = _load_terms(g, m_load)
    beta = g[L1] * m2c2 * math.cos(q2)
    m11 = g[I1] + g[M1] * g[C1] * g[C1] + (g[M2] + m_load) * g[L1] * g[L1] + i2j + 2.0 * beta
    return m11, i2j + beta, i2j


@numba.njit(cache=True)
def bias_torques(g, q1, q2, qd1, qd2, m_load):
    """Coriolis, centrifugal and gravity torques (h1, h2) such that M(q) qdd + h = tau."""
    m2c2, _ = _load_terms(g, m_load)
    s = g[L1] * m2c2 * math.sin(q2)
    grav = g[GRAV]
    c12 = math.cos(q1 + q2)
    g1 = grav * ((g[M1] * g[C1] + (g[M2] + m_load) * g[L1]) * math.cos(q1) + m2c2 * c12)
    g2 = grav * m2c2 * c12
    return g1 - s * (2.0 * qd1 * qd2 + qd2 * qd2), g2 + s * qd1 * qd1


@numba.njit(cache=True)
def potential_energy(g, q1, q2, m_load):
    """Gravitational potential energy [J], zero at q = 0 (the gradient of its gravity part is in h)."""
    m2c2, _ = _load_terms(g, m_load)
    return g[GRAV] * ((g[M1] * g[C1] + (g[M2] + m_load) * g[L1]) * math.sin(q1) + m2c2 * math.sin(q1 + q2))


@numba.njit(cache=True)
def tip_position(g, q1, q2):
    """Tip (load) position (x, y) in the tip coordinate frame of thesis 7.1."""
    a = q1 + q2
    return (
        g[OX] + g[L1] * math.cos(q1) + g[L2] * math.cos(a),
        g[OY] + g[L1] * math.sin(q1) + g[L2] * math.sin(a),
    )


@numba.njit(cache=True)
def tip_inverse(g, x, y):
    """Joint angles (q1, q2) of a tip point on the design's elbow branch (sign of q2 = g[ELBOW]), 5."""
    dx = x - g[OX]
    dy = y - g[OY]
    c2 = (dx * dx + dy * dy - g[L1] * g[L1] - g[L2] * g[L2]) / (2.0 * g[L1] * g[L2])
    c2 = min(1.0, max(-1.0, c2))
    q2 = g[ELBOW] * math.acos(c2)
    q1 = math.atan2(dy, dx) - math.atan2(g[L2] * math.sin(q2), g[L1] + g[L2] * math.cos(q2))
    return math.atan2(math.sin(q1), math.cos(q1)), q2


@numba.njit(cache=True)
def cylinder_stiffness(x, stroke, area_a, area_b, v_dead, v_hose, b_oil, b_hose):
    """Hydraulic spring constant Kh [N/m] of a cylinder with both chambers closed (eq. 10, 6.2).

    Each chamber's oil (x A + dead volume) and hose volume are springs in series, C = V_oil/B_oil +
    V_hose/B_hose, so A^2 B_eff / V = A^2 / C.
    """
    c_a = (x * area_a + v_dead) / b_oil + v_hose / b_hose
    c_b = ((stroke - x) * area_b + v_dead) / b_oil + v_hose / b_hose
    return area_a * area_a / c_a + area_b * area_b / c_b


def cylinder_areas(P: dict) -> tuple[float, float]:
    """Piston-side (A) and rod-side (B) areas [m^2] of the boom cylinders (App. C Cyl.Dd)."""
    c = P["cylinders"]["common"]
    area_a = math.pi / 4.0 * c["bore_m"] ** 2
    return area_a, area_a - math.pi / 4.0 * c["rod_m"] ** 2


def hydraulic_stiffness(P: dict, x1: float, x2: float) -> tuple[float, float]:
    """Kh of the lift and tilt cylinders at piston positions x1, x2 (eq. 10, App. C volumes)."""
    c = P["cylinders"]
    area_a, area_b = cylinder_areas(P)
    common = (area_a, area_b, c["common"]["dead_volume_m3"], c["common"]["hose_volume_m3"],
              P["fluid"]["oil"]["bulk_modulus_Pa"], c["common"]["hose_bulk_modulus_Pa"])
    return (cylinder_stiffness(x1, c["lift"]["stroke_m"], *common),
            cylinder_stiffness(x2, c["tilt"]["stroke_m"], *common))


def natural_frequencies(P: dict, q1: float, q2: float, m_load: float) -> np.ndarray:
    """The two undamped natural frequencies [rad/s], ascending, of the boom linearised at (q1, q2).

    Joint stiffness K = J^T diag(Kh1, Kh2) J with J = diag(r1, r2) and Kh from eq. 10; gravity's
    geometric stiffness is neglected, as in the thesis's design of the position controller (5.1).
    """
    g = geometry_vector(P)
    x1, r1, x2, r2 = cylinder_positions(g, q1, q2)
    k1, k2 = hydraulic_stiffness(P, x1, x2)
    m11, m12, m22 = mass_matrix(g, q2, m_load)
    import scipy.linalg  # here, not at import: it costs the plant's start-up 0.3 s

    w2 = scipy.linalg.eigh(np.diag([k1 * r1 * r1, k2 * r2 * r2]), np.array([[m11, m12], [m12, m22]]),
                           eigvals_only=True)
    return np.sqrt(np.sort(w2))


def static_cylinder_forces(P: dict, q1: float, q2: float, m_load: float) -> tuple[float, float]:
    """Cylinder forces (F1, F2) [N] that hold the boom still at (q1, q2); push (extension) positive."""
    g = geometry_vector(P)
    _, r1, _, r2 = cylinder_positions(g, q1, q2)
    h1, h2 = bias_torques(g, q1, q2, 0.0, 0.0, m_load)
    return h1 / r1, h2 / r2


def static_pressures(P: dict, q1: float, q2: float, m_load: float) -> tuple[float, float]:
    """Gauge pressures [Pa] of the loaded chambers (A if pushing, B if pulling) holding the boom still.

    The other chamber is at tank, 0 gauge, as in the measured system (7.2); friction is not included.
    """
    area_a, area_b = cylinder_areas(P)
    return tuple(f / area_a if f >= 0.0 else -f / area_b for f in static_cylinder_forces(P, q1, q2, m_load))


def circle_points(P: dict, n: int) -> np.ndarray:
    """n tip points (n, 2) of the circular trajectory (7.3, Fig. 58), counter-clockwise from its start angle."""
    c = P["boom"]["circle"]
    theta = math.radians(c["start_angle_deg"]) + 2.0 * math.pi * np.arange(n) / n
    return np.column_stack([c["centre_m"][0] + c["radius_m"] * np.cos(theta),
                            c["centre_m"][1] + c["radius_m"] * np.sin(theta)])

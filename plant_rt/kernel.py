"""The compiled plant: one call advances the whole machine by one I/O period (many fixed steps).

Integration scheme (fixed step h, ``simulation.integration.step_s``), per step:
 1. shaft speed follows its set point (rate-limited drive), angle advances; piston volumes from eq. 8;
 2. valve actuation: DVS coil currents, armature delays and rate limits; DHPMS port valves from their
    shaft-angle windows; proportional spools and compensators;
 3. boom: semi-implicit Euler of M(q) qdd + h(q, qd) = J^T (F_p - F_fric), friction eq. 6 linearised
    implicitly (it is stiff: dF/dv ~ K Fc = 3e6 N s/m), hard end stops as inelastic impulses;
 4. every DHPMS and cylinder chamber: backward Euler of its oil mass with its neighbours (lines, tank)
    held, a scalar monotone equation solved by safeguarded Newton (chambers are the stiff nodes: a
    DHPMS chamber's time constant through an open port valve is a few microseconds). The residual
    r(p) = W0 + h Q(p) - W(p) falls monotonically in p, so the root lies between the lowest and the
    highest neighbour/free pressure; Newton steps that leave the bracket are replaced by bisection, and
    it stops when the residual over its slope (the Newton correction it implies) is below
    ``newton_tol_Pa``. If even the vapour floor leaves too little oil, the chamber sits at the floor
    with a vapour volume. The chambers are independent within a step, so their iterations run side by
    side, one round for every chamber at a time: the processor overlaps their chains of square roots,
    powers and divisions;
 5. supply lines: explicit mass balance with the flows of step 4 (their time constants are >= 1 ms);
 6. energy: every flow's work booked with the nodes' mid-step pressures, so that the balance closes.
Mass is conserved exactly: every flow leaves one node's oil and enters another's.

Pressures in the state are gauge [Pa]; eq. 3 gets absolute ones. Knows nothing of CAN, Zenoh or MCAP.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from machine import boom
from machine.layout import *  # noqa: F401,F403  (index constants)
from plant_rt.fluid import enthalpy, oil_for_pressure, pressure_of
from plant_rt.orifice import eq3, sqrt_orifice
from plant_rt.valves import armature_step, coil_step, crossing_time

TWO_PI = 2.0 * math.pi
# columns of the DHPMS chambers' Newton work array in ``advance``
NW_W0, NW_V, NW_OLD, NW_Y0, NW_Y1, NW_Y2, NW_DX, NW_P, NW_LO, NW_HI, NW_QN, NW_ACTIVE = range(12)
NW_SIZE = 12
CW_W0, CW_V, CW_PS, CW_P, CW_LO, CW_HI, CW_QN, CW_ACTIVE = range(8)
CW_SIZE = 8
# offsets of the work arrays in ``advance``'s one buffer
WK_QDH_ACC = 0
WK_QACT_ACC = WK_QDH_ACC + 2
WK_P_CH_OLD = WK_QACT_ACC + 2
WK_NW = WK_P_CH_OLD + N_PIST
WK_CW = WK_NW + N_PIST * NW_SIZE
WK_Q_CH = WK_CW + N_CYL_CH * CW_SIZE
WK_P_CYL_OLD = WK_Q_CH + N_PIST * 5
WK_Q_CY = WK_P_CYL_OLD + N_CYL_CH
WK_Q_ACT = WK_Q_CY + N_CYL_CH * 7
WK_Q_REL_L = WK_Q_ACT + 2
WK_Q_LEAK_L = WK_Q_REL_L + 2
WK_V_PIST = WK_Q_LEAK_L + 2
WK_SIZE = WK_V_PIST + N_PIST


@njit(cache=True, inline="always")
def friction(v, fp, prm):
    """Cylinder friction eq. 6 and its slope dF/dv (negative Stribeck slope clipped to 0 for stability). ``fp``:
    the chamber pressures' net force [N]; the Coulomb and static levels grow by ``P_FMU`` |fp| (the measured
    machine's load-dependent friction, cylinders.toml [friction]; 0 is eq. 6 as printed)."""
    K = prm[P_FK]
    th = math.tanh(K * v)
    e = math.exp(-(v / prm[P_FVS]) ** 2)
    fcs = prm[P_FC] + prm[P_FMU] * abs(fp) + (prm[P_FS] - prm[P_FC]) * e
    f = th * fcs + prm[P_FB] * v
    df = K * (1.0 - th * th) * fcs + th * (prm[P_FS] - prm[P_FC]) * e * (-2.0 * v / prm[P_FVS] ** 2) + prm[P_FB]
    return f, (df if df > 0.0 else 0.0)


@njit(cache=True, inline="always")
def dh_flows(p, pa, pb, pt, y0, y1, y2, kv, dt, gcl, gpl, rcrack, rgrad):
    """Flows of a DHPMS chamber at gauge pressure p: (net inflow, its slope dQ/dp, from line A, from line B,
    from tank, piston leak out, relief out). kv: port flow coefficient, gcl/gpl: closed-port and piston leak
    conductances (zero without losses), rcrack/rgrad: chamber relief."""
    qa = qb = qt = da = db = dtk = 0.0
    if y0 > 0.0:
        qa, da = sqrt_orifice(pa, p, y0 * kv, dt)
    if y1 > 0.0:
        qb, db = sqrt_orifice(pb, p, y1 * kv, dt)
    if y2 > 0.0:
        qt, dtk = sqrt_orifice(pt, p, y2 * kv, dt)
    qa += gcl * (1.0 - y0) * (pa - p)
    qb += gcl * (1.0 - y1) * (pb - p)
    qt += gcl * (1.0 - y2) * (pt - p)
    ql = gpl * (p - pt)
    dq = -(da + db + dtk) - gcl * (3.0 - y0 - y1 - y2) - gpl
    qr = 0.0
    if p > rcrack:
        qr = rgrad * (p - rcrack)
        dq -= rgrad
    return qa + qb + qt - ql - qr, dq, qa, qb, qt, ql, qr


@njit(cache=True, inline="always")
def spool_kv(spool, c, prm):
    """Flow coefficients (Cd A sqrt(2/rho)) of the P-side and T-side notches of chamber c at a spool position."""
    ov = prm[P_SP_OVL]
    open_ = (abs(spool) - ov) / (1.0 - ov)
    if open_ <= 0.0:
        return 0.0, 0.0
    f = math.exp(prm[P_SP_SHAPE] * math.log(open_))
    extend = spool > 0.0
    if c == 0:
        return (prm[P_SP_KV + 0] * f, 0.0) if extend else (0.0, prm[P_SP_KV + 1] * f)
    return (0.0, prm[P_SP_KV + 3] * f) if extend else (prm[P_SP_KV + 2] * f, 0.0)


@njit(cache=True)
def compensator_step(z0, dp_total, kv_in, h, prm):
    """Pre-compensator spool opening after one step (backward Euler).

    The spring (preload dp_set, rate dp_band over the travel) balances the meter-in notch dp, and the
    spool lags its balance by the time constant: dz/dt = (z_eq(z) - z)/tau, z_eq = 1 - (dp_n(z) - dp_set)
    / dp_band, with dp_n(z) = dp_total kc^2/(kc^2 + kv^2), kc = z kc_max (series orifices). The loop gain
    is in the hundreds, so its closed-loop time constant is microseconds: hence implicit. g(z) =
    z - z0 - h/tau (z_eq(z) - z) rises monotonically on [0, 1]; bisection to 1e-9.
    """
    a = h / prm[P_CP_TAU]
    kcm = prm[P_CP_KV]
    lo = 0.0
    hi = 1.0
    for _ in range(40):
        z = 0.5 * (lo + hi)
        dpn = dp_total
        if kv_in > 0.0 and dp_total > 0.0:
            kc = z * kcm
            dpn = dp_total * kc * kc / (kc * kc + kv_in * kv_in)
        z_eq = 1.0 - (dpn - prm[P_CP_DP]) / prm[P_CP_BAND]
        z_eq = 1.0 if z_eq > 1.0 else (0.0 if z_eq < 0.0 else z_eq)
        if z - z0 - a * (z_eq - z) > 0.0:
            hi = z
        else:
            lo = z
        if hi - lo < 1e-9:
            break
    return 0.5 * (lo + hi)


@njit(cache=True, inline="always")
def cyl_flows(p, ps, pt, a, c, s, rows, prm):
    """Flows of cylinder chamber c (0 A, 1 B) of actuator a at gauge pressure p.

    Returns (net inflow, its slope dQ/dp, q_in, q_out, q_leak_in, q_leak_out, q_anticav, q_relief, p_comp).
    q_in comes
    from the supply line through the P-side notch (DFCU PA/PB or spool P->A/P->B with its compensator),
    q_out goes to tank through the T-side notch (DFCU AT/BT or spool A->T/B->T), leaks are the spool's
    laminar land leakage (line->chamber, chamber->tank), q_anticav the make-up check valve from tank and
    q_relief the port relief. p_comp is the pressure between compensator and notch (proportional).
    """
    patm = prm[P_PATM]
    dt = prm[P_DT]
    q_in = 0.0
    q_out = 0.0
    dq = 0.0
    p_comp = ps
    ql_in = 0.0
    ql_out = 0.0
    q_ac = 0.0
    if prm[P_VALVES] == 0.0:
        base_in = a * 24 + (2 * c) * 6        # PA (c=0) or PB (c=1)
        base_out = a * 24 + (2 * c + 1) * 6   # AT or BT
        # optional ideal pressure compensator ahead of the P-side DFCU (6.1.5, the emulated proportional
        # valve): it throttles the supply down to p + dp_comp, so the DFCU sees a load-independent dp
        comp = prm[P_DVS_COMP]
        p_up = ps
        if comp > 0.0 and ps > p + comp:
            p_up = p + comp
            p_comp = p_up
        for k in range(6):
            y = s[S_DV_Y + base_in + k]
            if y > 0.0:
                q, d1, d2 = eq3(p_up + patm, p + patm, rows, base_in + k, dt)
                q_in += y * q
                dq += y * (d2 + d1 if p_up != ps else d2)
            y = s[S_DV_Y + base_out + k]
            if y > 0.0:
                q, d1, d2 = eq3(p + patm, pt + patm, rows, base_out + k, dt)
                q_out += y * q
                dq -= y * d1
        if prm[P_ANTICAV_DVS] > 0.0 and pt - p > prm[P_AC_CRACK]:
            qa_, da_ = sqrt_orifice(pt - prm[P_AC_CRACK], p, prm[P_AC_KV], dt)
            q_ac = qa_
            dq -= da_
    else:
        kv_in, kv_out = spool_kv(s[S_SPOOL + a], c, prm)
        if kv_in > 0.0 and ps > p:
            kc = prm[P_CP_KV] * s[S_COMP + a]
            if kc > 0.0:
                keq = kc * kv_in / math.sqrt(kc * kc + kv_in * kv_in)
                q_in, d1 = sqrt_orifice(ps, p, keq, dt)
                dq -= d1
                p_comp = p + (ps - p) * kc * kc / (kc * kc + kv_in * kv_in)
        if kv_out > 0.0:
            q_out, d1 = sqrt_orifice(p, pt, kv_out, dt)
            dq -= d1
        gl = prm[P_SP_LEAK]
        ql_in = gl * (ps - p)
        ql_out = gl * (p - pt)
        dq -= 2.0 * gl
        if pt - p > prm[P_AC_CRACK]:
            qa_, da_ = sqrt_orifice(pt - prm[P_AC_CRACK], p, prm[P_AC_KV], dt)
            q_ac = qa_
            dq -= da_
    q_rel = 0.0
    if p > prm[P_C_RCRACK]:
        q_rel = prm[P_C_RGRAD] * (p - prm[P_C_RCRACK])
        dq -= prm[P_C_RGRAD]
    return q_in - q_out + ql_in - ql_out + q_ac - q_rel, dq, q_in, q_out, ql_in, ql_out, q_ac, q_rel, p_comp


@njit(cache=True, inline="always")
def dh_guess(w0, v, h, pa, pb, pt, y0, y1, y2, kv, bulk, p_old):
    """Start for a DHPMS chamber's Newton: the closed-form backward-Euler pressure with only its most open
    port valve (a quadratic in z = sqrt|dp|, LIBRARY-NOTES: Newton must not start across the square-root
    singularity). A chamber moves by megapascals in one step when a valve opens; p_old is then useless."""
    best = 0.0
    pl = 0.0
    if y0 > best:
        best = y0
        pl = pa
    if y1 > best:
        best = y1
        pl = pb
    if y2 > best:
        best = y2
        pl = pt
    if best <= 0.0:
        return p_old
    kvb = best * kv
    a = v / bulk
    hk = h * kvb
    excess = w0 - v * (1.0 + pl / bulk)
    z = (-hk + math.sqrt(hk * hk + 4.0 * a * abs(excess))) / (2.0 * a)
    return pl + z * z if excess > 0.0 else pl - z * z


@njit(cache=True, inline="always")
def piston_volume(theta, i, prm):
    """DHPMS chamber i volume (eq. 8: x = s/2 sin(theta + 2 pi i / N) + s/2, V = V0 + A (s - x)) and dx/dtheta."""
    ph = theta + TWO_PI * i / N_PIST
    half = 0.5 * prm[P_STROKE]
    x = half * math.sin(ph) + half
    return prm[P_V0] + prm[P_AP] * (prm[P_STROKE] - x), half * math.cos(ph)


@njit(cache=True, inline="always")
def dh_command(theta_mod, mode, on, off):
    """Port valve command (0/1) from its mode: 0 closed, 1 open, 2 open inside the window [on, off)."""
    if mode < 0.5:
        return 0.0
    if mode < 1.5:
        return 1.0
    if on <= off:
        return 1.0 if (theta_mod >= on and theta_mod < off) else 0.0
    return 1.0 if (theta_mod >= on or theta_mod < off) else 0.0


@njit(cache=True)
def mechanical_energy(g, q1, q2, qd1, qd2, m):
    """Kinetic + potential energy of the boom and its load [J]."""
    m11, m12, m22 = boom.mass_matrix(g, q2, m)
    ke = 0.5 * (m11 * qd1 * qd1 + 2.0 * m12 * qd1 * qd2 + m22 * qd2 * qd2)
    return ke + boom.potential_energy(g, q1, q2, m)


@njit(cache=True)
def advance(s, u, prm, rows, g):
    """Advance the plant state ``s`` by one I/O period with the inputs ``u`` held (see module doc)."""
    h = prm[P_H]
    nstep = int(prm[P_NSTEP])
    bulk = prm[P_BULK]
    pvap = prm[P_PVAP]
    common = prm[P_COMMON] > 0.5
    lp = prm[P_LOSSES]
    aa = prm[P_AA]
    ab = prm[P_AB]
    vdead = prm[P_VDEAD]
    khose = prm[P_KHOSE]
    pt = u[U_TANK]
    ht = enthalpy(pt, bulk)

    # a load change takes (or brings) the load's mechanical energy with it
    m_new = u[U_MASS]
    if m_new != s[S_MASS]:
        e_old = mechanical_energy(g, s[S_Q], s[S_Q + 1], s[S_QD], s[S_QD + 1], s[S_MASS])
        e_new = mechanical_energy(g, s[S_Q], s[S_Q + 1], s[S_QD], s[S_QD + 1], m_new)
        s[S_E_LOAD] += e_old - e_new
        s[S_MASS] = m_new
    m = s[S_MASS]

    tol = prm[P_TOL]
    maxit = int(prm[P_MAXIT])
    kv_port = prm[P_KV_PORT]
    dt_lam = prm[P_DT]
    gcl = prm[P_DH_LEAK] * prm[P_LOSSES]
    gpl = prm[P_PLEAK] * prm[P_LOSSES]
    dh_rcrack = prm[P_DH_RCRACK]
    dh_rgrad = prm[P_DH_RGRAD]
    # the period's work arrays: views into one buffer (one allocation per period); nw and cw hold each
    # chamber's Newton inputs and iterate, q_ch the DHPMS chambers' flows (from A, from B, from T, leak out,
    # relief out), q_cy the cylinder chambers' (in, out, leak in, leak out, anticav, relief, p_comp)
    wk = np.zeros(WK_SIZE)
    qdh_acc = wk[WK_QDH_ACC:WK_QDH_ACC + 2]
    qact_acc = wk[WK_QACT_ACC:WK_QACT_ACC + 2]
    p_ch_old = wk[WK_P_CH_OLD:WK_P_CH_OLD + N_PIST]
    nw = wk[WK_NW:WK_NW + N_PIST * NW_SIZE].reshape((N_PIST, NW_SIZE))
    cw = wk[WK_CW:WK_CW + N_CYL_CH * CW_SIZE].reshape((N_CYL_CH, CW_SIZE))
    q_ch = wk[WK_Q_CH:WK_Q_CH + N_PIST * 5].reshape((N_PIST, 5))
    p_cyl_old = wk[WK_P_CYL_OLD:WK_P_CYL_OLD + N_CYL_CH]
    q_cy = wk[WK_Q_CY:WK_Q_CY + N_CYL_CH * 7].reshape((N_CYL_CH, 7))
    q_act = wk[WK_Q_ACT:WK_Q_ACT + 2]
    q_rel_l = wk[WK_Q_REL_L:WK_Q_REL_L + 2]
    q_leak_l = wk[WK_Q_LEAK_L:WK_Q_LEAK_L + 2]
    nlines = 1 if common else 2
    decay = math.exp(-h / prm[P_TAU_COIL])
    v_pist = wk[WK_V_PIST:WK_V_PIST + N_PIST]
    for i in range(N_PIST):
        v_pist[i], _ = piston_volume(s[S_THETA], i, prm)
    rate_o = prm[P_DV_ROPEN]
    rate_c = prm[P_DV_RCLOSE]
    dh_rate = 1.0 / prm[P_DH_MOVE]
    torque = 0.0
    # piston positions and moment arms at the step's start: the previous step's end positions, recomputed
    # only after an end stop (which puts the piston on the stop)
    x1, j1, x2, j2 = boom.cylinder_positions(g, s[S_Q], s[S_Q + 1])
    stopped = False
    # the DVS valves that can move in this period: a de-energised, closed valve at rest stays so while the
    # inputs are held
    live = np.empty(N_DVS, dtype=np.int64)
    n_live = 0
    for v in range(N_DVS):
        if not (u[U_COIL_V + v] == 0.0 and s[S_COIL_I + v] == 0.0 and s[S_DV_TIMER + v] <= 0.0
                and s[S_DV_Y + v] == 0.0 and u[U_STUCK + v] < 0.0):
            live[n_live] = v
            n_live += 1

    for step in range(nstep):
        # ---------------- 1. shaft ----------------
        w0 = s[S_OMEGA]
        dw = u[U_SPEED] - w0
        amax = prm[P_ACC_MAX] * h
        if dw > amax:
            dw = amax
        elif dw < -amax:
            dw = -amax
        w1 = w0 + dw
        wm = 0.5 * (w0 + w1)
        th0 = s[S_THETA]
        th1 = th0 + wm * h
        s[S_THETA] = th1
        s[S_OMEGA] = w1
        s[S_T] += h
        thm = th1 % TWO_PI

        # ---------------- 2. valve actuation ----------------
        for k_live in range(n_live):
            v = live[k_live]
            if (u[U_COIL_V + v] == 0.0 and s[S_COIL_I + v] == 0.0 and s[S_DV_TIMER + v] <= 0.0
                    and s[S_DV_Y + v] == 0.0 and u[U_STUCK + v] < 0.0):
                continue                                    # closed, de-energised, at rest
            y, tgt, timer = armature_step(s[S_DV_Y + v], s[S_DV_TGT + v], s[S_DV_PEND + v], s[S_DV_TIMER + v],
                                          h, rate_o, rate_c)
            i0 = s[S_COIL_I + v]
            i1, i_inf = coil_step(i0, u[U_COIL_V + v], decay, prm[P_R_COIL], prm[P_V_FLYBACK])
            s[S_COIL_I + v] = i1
            latched = s[S_LATCH + v]
            if latched < 0.5 and i1 >= prm[P_I_PULL]:
                s[S_LATCH + v] = 1.0
                s[S_DV_PEND + v] = 1.0
                t_since = h - crossing_time(i0, i_inf, prm[P_I_PULL], prm[P_TAU_COIL])
                timer = prm[P_DV_DOPEN] + u[U_XDELAY + v] - t_since
            elif latched > 0.5 and i1 < prm[P_I_DROP]:
                s[S_LATCH + v] = 0.0
                s[S_DV_PEND + v] = 0.0
                t_since = h - crossing_time(i0, i_inf, prm[P_I_DROP], prm[P_TAU_COIL])
                timer = prm[P_DV_DCLOSE] + u[U_XDELAY + v] - t_since
            stuck = u[U_STUCK + v]
            if stuck >= 0.0:
                y = stuck
            s[S_DV_Y + v] = y
            s[S_DV_TGT + v] = tgt
            s[S_DV_TIMER + v] = timer

        for j in range(N_DHV):
            y, tgt, timer = armature_step(s[S_DH_Y + j], s[S_DH_TGT + j], s[S_DH_PEND + j], s[S_DH_TIMER + j],
                                          h, dh_rate, dh_rate)
            mode = u[U_DH_MODE + j]
            cmd = dh_command(thm, mode, u[U_DH_ON + j], u[U_DH_OFF + j])
            if cmd != s[S_DH_CMD + j]:
                s[S_DH_CMD + j] = cmd
                s[S_DH_PEND + j] = cmd
                if mode > 1.5 and w1 > 0.0:
                    edge = u[U_DH_ON + j] if cmd > 0.5 else u[U_DH_OFF + j]
                    t_since = ((thm - edge) % TWO_PI) / wm
                    if t_since > h:
                        t_since = h
                else:
                    t_since = h if step == 0 else 0.0
                timer = prm[P_DH_DELAY] + u[U_XDELAY + N_DVS + j] - t_since
            stuck = u[U_STUCK + N_DVS + j]
            if stuck >= 0.0:
                y = stuck
            s[S_DH_Y + j] = y
            s[S_DH_TGT + j] = tgt
            s[S_DH_TIMER + j] = timer

        if prm[P_VALVES] == 1.0:
            wn = prm[P_SP_WN]
            for a in range(N_ACT):
                sp = s[S_SPOOL + a]
                sv = s[S_SPOOL_V + a]
                cmd = u[U_SPOOL + a]
                if cmd > 1.0:
                    cmd = 1.0
                elif cmd < -1.0:
                    cmd = -1.0
                acc = wn * wn * (cmd - sp) - 2.0 * prm[P_SP_ZETA] * wn * sv
                sv += h * acc
                if sv > prm[P_SP_RATE]:
                    sv = prm[P_SP_RATE]
                elif sv < -prm[P_SP_RATE]:
                    sv = -prm[P_SP_RATE]
                sp += h * sv
                if sp > 1.0:
                    sp, sv = 1.0, 0.0
                elif sp < -1.0:
                    sp, sv = -1.0, 0.0
                s[S_SPOOL + a] = sp
                s[S_SPOOL_V + a] = sv
                c_in = 0 if sp > 0.0 else 1
                kv_in, kv_out = spool_kv(sp, c_in, prm)
                dp_total = s[S_P_LINE + (0 if common else a)] - s[S_P_CYL + 2 * a + c_in]
                s[S_COMP + a] = compensator_step(s[S_COMP + a], dp_total, kv_in, h, prm)

        # ---------------- 3. boom ----------------
        q1, q2 = s[S_Q], s[S_Q + 1]
        qd1, qd2 = s[S_QD], s[S_QD + 1]
        if stopped:
            x1, j1, x2, j2 = boom.cylinder_positions(g, q1, q2)
        v1, v2 = j1 * qd1, j2 * qd2
        f1 = s[S_P_CYL + 0] * aa - s[S_P_CYL + 1] * ab
        f2 = s[S_P_CYL + 2] * aa - s[S_P_CYL + 3] * ab
        ff1, c1 = friction(v1, f1, prm)
        ff2, c2 = friction(v2, f2, prm)
        m11, m12, m22 = boom.mass_matrix(g, q2, m)
        hb1, hb2 = boom.bias_torques(g, q1, q2, qd1, qd2, m)
        r1 = m11 * qd1 + m12 * qd2 + h * (j1 * (f1 - ff1 + c1 * v1) - hb1)
        r2 = m12 * qd1 + m22 * qd2 + h * (j2 * (f2 - ff2 + c2 * v2) - hb2)
        a11 = m11 + h * j1 * j1 * c1
        a22 = m22 + h * j2 * j2 * c2
        det = a11 * a22 - m12 * m12
        nqd1 = (a22 * r1 - m12 * r2) / det
        nqd2 = (a11 * r2 - m12 * r1) / det
        nq1 = q1 + h * nqd1
        nq2 = q2 + h * nqd2
        nx1, nj1, nx2, nj2 = boom.cylinder_positions(g, nq1, nq2)
        stopped = False
        # hard end stops: inelastic impulse along the blocked joint, then put the piston on the stop
        for a in range(N_ACT):
            xa = nx1 if a == 0 else nx2
            ja = nj1 if a == 0 else nj2
            lim = -1.0
            if xa < 0.0:
                lim = 0.0
            elif xa > prm[P_CSTROKE + a]:
                lim = prm[P_CSTROKE + a]
            if lim >= 0.0:
                stopped = True
                qda = nqd1 if a == 0 else nqd2
                into = ja * qda * (xa - lim) > 0.0
                if into:
                    m11n, m12n, m22n = boom.mass_matrix(g, nq2, m)
                    ke0 = 0.5 * (m11n * nqd1 * nqd1 + 2.0 * m12n * nqd1 * nqd2 + m22n * nqd2 * nqd2)
                    dn = m11n * m22n - m12n * m12n
                    if a == 0:
                        c_a, c_b = m22n / dn, -m12n / dn
                        lam = nqd1 / c_a
                        nqd1 -= c_a * lam
                        nqd2 -= c_b * lam
                    else:
                        c_a, c_b = m11n / dn, -m12n / dn
                        lam = nqd2 / c_a
                        nqd2 -= c_a * lam
                        nqd1 -= c_b * lam
                    ke1 = 0.5 * (m11n * nqd1 * nqd1 + 2.0 * m12n * nqd1 * nqd2 + m22n * nqd2 * nqd2)
                    s[S_LOSS + L_STOP + a] += ke0 - ke1
                    nq1 = q1 + h * nqd1
                    nq2 = q2 + h * nqd2
                    nx1, nj1, nx2, nj2 = boom.cylinder_positions(g, nq1, nq2)
                for _ in range(3):
                    if a == 0:
                        nq1 -= (nx1 - lim) / nj1
                    else:
                        nq2 -= (nx2 - lim) / nj2
                    nx1, nj1, nx2, nj2 = boom.cylinder_positions(g, nq1, nq2)
                if a == 0:
                    nx1 = lim
                else:
                    nx2 = lim
        s[S_Q], s[S_Q + 1] = nq1, nq2
        s[S_QD], s[S_QD + 1] = nqd1, nqd2
        dx1 = nx1 - x1
        dx2 = nx2 - x2
        x1, j1, x2, j2 = nx1, nj1, nx2, nj2
        # friction as applied (linearised about v), times the piston's travel
        s[S_LOSS + L_FRIC + 0] += (ff1 + c1 * (nj1 * nqd1 - v1)) * dx1
        s[S_LOSS + L_FRIC + 1] += (ff2 + c2 * (nj2 * nqd2 - v2)) * dx2

        # ---------------- 4. DHPMS chambers ----------------
        pl0 = s[S_P_LINE]
        pl1 = s[S_P_LINE] if common else s[S_P_LINE + 1]
        tq_p = 0.0
        e_piston = 0.0
        for i in range(N_PIST):
            v_old = v_pist[i]
            v_new, dxdth = piston_volume(th1, i, prm)
            v_pist[i] = v_new
            w_old = s[S_W_CH + i]
            p0 = s[S_P_CH + i]
            p_ch_old[i] = p0
            y0 = s[S_DH_Y + 3 * i]
            y1 = s[S_DH_Y + 3 * i + 1]
            y2 = s[S_DH_Y + 3 * i + 2]
            p_free = pressure_of(w_old, v_new, 0.0, bulk, pvap)
            lo = min(min(pl0, pl1), min(pt, p_free))
            hi = max(max(pl0, pl1), max(pt, p_free))
            nw[i, NW_W0], nw[i, NW_V], nw[i, NW_OLD] = w_old, v_new, v_old
            nw[i, NW_Y0], nw[i, NW_Y1], nw[i, NW_Y2], nw[i, NW_DX] = y0, y1, y2, dxdth
            nw[i, NW_QN] = 0.0
            nw[i, NW_ACTIVE] = 1.0
            if lo <= pvap:
                lo = pvap
                qn, dq, qa, qb, qt, ql, qr = dh_flows(pvap, pl0, pl1, pt, y0, y1, y2, kv_port, dt_lam, gcl, gpl,
                                                      dh_rcrack, dh_rgrad)
                q_ch[i, 0], q_ch[i, 1], q_ch[i, 2], q_ch[i, 3], q_ch[i, 4] = qa, qb, qt, ql, qr
                nw[i, NW_QN] = qn
                wv, dw = oil_for_pressure(pvap, v_new, 0.0, bulk)
                if w_old + h * qn - wv <= 0.0:
                    nw[i, NW_ACTIVE] = 0.0
                    continue
            p_guess = dh_guess(w_old, v_new, h, pl0, pl1, pt, y0, y1, y2, kv_port, bulk, p0)
            nw[i, NW_P] = min(max(p_guess, lo), hi)
            nw[i, NW_LO], nw[i, NW_HI] = lo, hi
            nw[i, NW_QN] = 0.0
        # the six Newton iterations side by side, one round each: the chambers are independent (their
        # neighbours are held), so the processor overlaps their chains of square roots and divisions
        for _ in range(maxit):
            running = False
            for i in range(N_PIST):
                if nw[i, NW_ACTIVE] == 0.0:
                    continue
                running = True
                p, lo, hi = nw[i, NW_P], nw[i, NW_LO], nw[i, NW_HI]
                wc0, v_new = nw[i, NW_W0], nw[i, NW_V]
                y0, y1, y2 = nw[i, NW_Y0], nw[i, NW_Y1], nw[i, NW_Y2]
                qn, dq, qa, qb, qt, ql, qr = dh_flows(p, pl0, pl1, pt, y0, y1, y2, kv_port, dt_lam, gcl, gpl,
                                                      dh_rcrack, dh_rgrad)
                w, dw = oil_for_pressure(p, v_new, 0.0, bulk)
                r = wc0 + h * qn - w
                step_p = r / (dw - h * dq)
                if abs(step_p) < tol:
                    nw[i, NW_ACTIVE] = 0.0
                else:
                    if r > 0.0:
                        lo = p
                    else:
                        hi = p
                    pn = p + step_p
                    if pn < lo or pn > hi:
                        pn = 0.5 * (lo + hi)
                    if hi - lo < 1e-9 * (1.0 + abs(p)):
                        qn, dq, qa, qb, qt, ql, qr = dh_flows(pn, pl0, pl1, pt, y0, y1, y2, kv_port, dt_lam, gcl,
                                                              gpl, dh_rcrack, dh_rgrad)
                        nw[i, NW_ACTIVE] = 0.0
                    else:
                        nw[i, NW_P], nw[i, NW_LO], nw[i, NW_HI] = pn, lo, hi
                nw[i, NW_QN] = qn
                q_ch[i, 0], q_ch[i, 1], q_ch[i, 2], q_ch[i, 3], q_ch[i, 4] = qa, qb, qt, ql, qr
            if not running:
                break
        for i in range(N_PIST):
            w_old, v_new, v_old, dxdth, qn = nw[i, NW_W0], nw[i, NW_V], nw[i, NW_OLD], nw[i, NW_DX], nw[i, NW_QN]
            p0 = p_ch_old[i]
            w_new = w_old + h * qn
            s[S_W_CH + i] = w_new
            p_new = pressure_of(w_new, v_new, 0.0, bulk, pvap)
            s[S_P_CH + i] = p_new
            pm = 0.5 * (p0 + p_new)
            e_piston -= pm * (v_new - v_old)
            tq_p += p_new * prm[P_AP] * dxdth

        # ---------------- 5. cylinder chambers ----------------
        for a in range(N_ACT):
            li = 0 if common else a
            ps = s[S_P_LINE + li]
            xa = nx1 if a == 0 else nx2
            for c in range(2):
                n = 2 * a + c
                vol = vdead + (aa * xa if c == 0 else ab * (prm[P_CSTROKE + a] - xa))
                w_old = s[S_W_CYL + n]
                p0 = s[S_P_CYL + n]
                p_cyl_old[n] = p0
                p_free = pressure_of(w_old, vol, khose, bulk, pvap)
                lo = min(min(ps, pt), p_free)
                hi = max(max(ps, pt), p_free)
                cw[n, CW_W0], cw[n, CW_V], cw[n, CW_PS] = w_old, vol, ps
                cw[n, CW_QN] = 0.0
                cw[n, CW_ACTIVE] = 1.0
                if lo <= pvap:
                    lo = pvap
                    qn, dq, q0, q1_, q2_, q3, q4, q5, q6 = cyl_flows(pvap, ps, pt, a, c, s, rows, prm)
                    q_cy[n, 0], q_cy[n, 1], q_cy[n, 2], q_cy[n, 3], q_cy[n, 4], q_cy[n, 5], q_cy[n, 6] = (
                        q0, q1_, q2_, q3, q4, q5, q6)
                    cw[n, CW_QN] = qn
                    wv, dw = oil_for_pressure(pvap, vol, khose, bulk)
                    if w_old + h * qn - wv <= 0.0:
                        cw[n, CW_ACTIVE] = 0.0
                        continue
                cw[n, CW_P] = min(max(p0, lo), hi)
                cw[n, CW_LO], cw[n, CW_HI] = lo, hi
                cw[n, CW_QN] = 0.0
        # the four Newton iterations side by side, as the DHPMS chambers'
        for _ in range(maxit):
            running = False
            for n in range(N_CYL_CH):
                if cw[n, CW_ACTIVE] == 0.0:
                    continue
                running = True
                a = n // 2
                c = n - 2 * a
                p, lo, hi = cw[n, CW_P], cw[n, CW_LO], cw[n, CW_HI]
                wc0, vol, ps = cw[n, CW_W0], cw[n, CW_V], cw[n, CW_PS]
                qn, dq, q0, q1_, q2_, q3, q4, q5, q6 = cyl_flows(p, ps, pt, a, c, s, rows, prm)
                w, dw = oil_for_pressure(p, vol, khose, bulk)
                r = wc0 + h * qn - w
                step_p = r / (dw - h * dq)
                if abs(step_p) < tol:
                    cw[n, CW_ACTIVE] = 0.0
                else:
                    if r > 0.0:
                        lo = p
                    else:
                        hi = p
                    pn = p + step_p
                    if pn < lo or pn > hi:
                        pn = 0.5 * (lo + hi)
                    if hi - lo < 1e-9 * (1.0 + abs(p)):
                        qn, dq, q0, q1_, q2_, q3, q4, q5, q6 = cyl_flows(pn, ps, pt, a, c, s, rows, prm)
                        cw[n, CW_ACTIVE] = 0.0
                    else:
                        cw[n, CW_P], cw[n, CW_LO], cw[n, CW_HI] = pn, lo, hi
                cw[n, CW_QN] = qn
                q_cy[n, 0], q_cy[n, 1], q_cy[n, 2], q_cy[n, 3], q_cy[n, 4], q_cy[n, 5], q_cy[n, 6] = (
                    q0, q1_, q2_, q3, q4, q5, q6)
            if not running:
                break
        for n in range(N_CYL_CH):
            w_old, vol, qn = cw[n, CW_W0], cw[n, CW_V], cw[n, CW_QN]
            w_new = w_old + h * qn
            s[S_W_CYL + n] = w_new
            p_new = pressure_of(w_new, vol, khose, bulk, pvap)
            s[S_P_CYL + n] = p_new
            if p_new <= pvap:
                s[S_CAV + n] += h

        # ---------------- 6. supply lines ----------------
        pl_old0 = s[S_P_LINE]
        pl_old1 = s[S_P_LINE + 1]
        q_to_line0 = 0.0
        q_to_line1 = 0.0
        for i in range(N_PIST):
            q_to_line0 -= q_ch[i, 0]
            if common:
                q_to_line0 -= q_ch[i, 1]
            else:
                q_to_line1 -= q_ch[i, 1]
        for a in range(N_ACT):
            q_act[a] = q_cy[2 * a, 0] + q_cy[2 * a + 1, 0] + q_cy[2 * a, 2] + q_cy[2 * a + 1, 2]
        q_rel_l[0] = q_rel_l[1] = q_leak_l[0] = q_leak_l[1] = 0.0
        for li in range(nlines):
            pl = s[S_P_LINE + li]
            qin = q_to_line0 if li == 0 else q_to_line1
            qout = 0.0
            for a in range(N_ACT):
                if (0 if common else a) == li:
                    qout += q_act[a]
            if pl > prm[P_L_RCRACK]:
                q_rel_l[li] = prm[P_L_RGRAD] * (pl - prm[P_L_RCRACK])
            q_leak_l[li] = u[U_LEAK + li] * (pl - pt)
            w_new = s[S_W_LINE + li] + h * (qin - qout - q_rel_l[li] - q_leak_l[li])
            s[S_W_LINE + li] = w_new
            s[S_P_LINE + li] = pressure_of(w_new, prm[P_V_LINE + li], 0.0, bulk, pvap)
        if common:
            s[S_P_LINE + 1] = s[S_P_LINE]
        qdh_acc[0] += q_to_line0
        qdh_acc[1] += q_to_line1
        qact_acc[0] += q_act[0]
        qact_acc[1] += q_act[1]

        # ---------------- 7. energy ----------------
        plm0 = 0.5 * (pl_old0 + s[S_P_LINE])
        plm1 = plm0 if common else 0.5 * (pl_old1 + s[S_P_LINE + 1])
        hl0 = enthalpy(plm0, bulk)
        hl1 = enthalpy(plm1, bulk)
        # DHPMS: shaft power = piston work + friction + shaft inertia
        tq_f = 0.0
        if lp > 0.0:
            tq_f = prm[P_TF_C] * (1.0 if wm > 0.0 else (-1.0 if wm < 0.0 else 0.0)) + prm[P_TF_V] * wm
            tq_f += prm[P_TF_P] * abs(tq_p)
        e_fric = tq_f * wm * h
        e_kin = 0.5 * prm[P_J_SHAFT] * (w1 * w1 - w0 * w0)
        s[S_E_PM] += e_piston + e_fric + e_kin
        s[S_LOSS + L_DH_FRIC] += e_fric
        torque = tq_p + tq_f + prm[P_J_SHAFT] * (w1 - w0) / h
        for i in range(N_PIST):
            hc = enthalpy(0.5 * (p_ch_old[i] + s[S_P_CH + i]), bulk)
            qa, qb, qt, ql, qr = q_ch[i, 0], q_ch[i, 1], q_ch[i, 2], q_ch[i, 3], q_ch[i, 4]
            s[S_LOSS + L_DHV + 0] += h * qa * (hl0 - hc)
            s[S_LOSS + L_DHV + 1] += h * qb * (hl1 - hc)
            s[S_LOSS + L_DHV + 2] += h * qt * (ht - hc)
            s[S_LOSS + L_DH_LEAK] += h * ql * (hc - ht)
            s[S_LOSS + L_DH_RELIEF] += h * qr * (hc - ht)
            s[S_E_IN + 0] -= h * qa * plm0
            if common:
                s[S_E_IN + 0] -= h * qb * plm0
            else:
                s[S_E_IN + 1] -= h * qb * plm1
            s[S_W_TANK] += h * (ql + qr - qt)
            s[S_E_TANK] += h * (ql + qr - qt) * ht
            s[S_RELIEF + 0] += h * qr
        for a in range(N_ACT):
            hs = hl0 if (common or a == 0) else hl1
            dxa = dx1 if a == 0 else dx2
            pma = 0.5 * (p_cyl_old[2 * a] + s[S_P_CYL + 2 * a])
            pmb = 0.5 * (p_cyl_old[2 * a + 1] + s[S_P_CYL + 2 * a + 1])
            s[S_E_OUT + a] += (pma * aa - pmb * ab) * dxa
            for c in range(2):
                n = 2 * a + c
                hc = enthalpy(0.5 * (p_cyl_old[n] + s[S_P_CYL + n]), bulk)
                q_in, q_out, ql_in, ql_out, q_ac, q_rel = (q_cy[n, 0], q_cy[n, 1], q_cy[n, 2], q_cy[n, 3],
                                                           q_cy[n, 4], q_cy[n, 5])
                d_in = L_NOTCH + 4 * a + 2 * c
                if q_in != 0.0 and q_cy[n, 6] != s[S_P_LINE + (0 if common else a)]:
                    hcp = enthalpy(q_cy[n, 6], bulk)
                    s[S_LOSS + L_COMP + a] += h * q_in * (hs - hcp)
                    s[S_LOSS + d_in] += h * q_in * (hcp - hc)
                else:
                    s[S_LOSS + d_in] += h * q_in * (hs - hc)
                s[S_LOSS + d_in + 1] += h * q_out * (hc - ht)
                s[S_LOSS + L_VALVE_LEAK] += h * (ql_in * (hs - hc) + ql_out * (hc - ht))
                s[S_LOSS + L_ANTICAV] += h * q_ac * (ht - hc)
                s[S_LOSS + L_CYL_RELIEF] += h * q_rel * (hc - ht)
                s[S_W_TANK] += h * (q_out + ql_out + q_rel - q_ac)
                s[S_E_TANK] += h * (q_out + ql_out + q_rel - q_ac) * ht
                s[S_RELIEF + 1] += h * q_rel
        for li in range(nlines):
            hli = hl0 if li == 0 else hl1
            s[S_LOSS + L_LINE_RELIEF] += h * q_rel_l[li] * (hli - ht)
            s[S_LOSS + L_LINE_LEAK] += h * q_leak_l[li] * (hli - ht)
            s[S_W_TANK] += h * q_rel_l[li]
            s[S_E_TANK] += h * (q_rel_l[li] + q_leak_l[li]) * ht
            s[S_W_LEAK] += h * q_leak_l[li]
            s[S_RELIEF + 2] += h * q_rel_l[li]

    period = h * nstep
    s[S_QL_DH] = qdh_acc[0] * h / period
    s[S_QL_DH + 1] = qdh_acc[1] * h / period
    s[S_QL_ACT] = qact_acc[0] * h / period
    s[S_QL_ACT + 1] = qact_acc[1] * h / period
    s[S_TORQUE] = torque

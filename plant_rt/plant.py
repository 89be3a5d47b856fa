"""The emulated machine as a system with explicit inputs, state and outputs (in the manner of Drake).

``Plant`` builds the compiled kernel's arrays from the parameter files (``machine.params``), advances one I/O
period per ``step()`` and exposes the true physical state and sensor-level truth by name. It knows
nothing of CAN, Zenoh or MCAP: the mock I/O board and the in-memory drivers sit on top of it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from machine import boom, catalogue, params
from machine import layout as L
from machine.catalogue import SUPPLY_TYPES, VALVE_TYPES
from plant_rt import kernel
from plant_rt.fluid import oil_for_pressure, stored_energy
from plant_rt.orifice import valve_rows


def _choice(name: str, value: str, allowed: tuple[str, ...]) -> str:
    if value not in allowed:
        raise params.ParameterError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")
    return value


@dataclass(frozen=True)
class PlantConfig:
    """What kind of machine: the choices a scenario makes (the numbers live in the TOML files)."""

    valves: str = "dvs"                 # dvs | proportional
    supply: str = "independent"         # independent (2 pS) | common (1 pS)
    load_kg: float = 100.0
    tank_gauge_Pa: float | None = None  # None: supply.tank.gauge_Pa
    dhpms_losses: bool | None = None    # None: dhpms.losses.enabled
    step_s: float | None = None         # None: simulation.integration.step_s
    line_gauge_Pa: float | None = None  # initial supply line pressure; None: supply.lines.initial_gauge_Pa
    tip_m: tuple[float, float] | None = None  # initial tip position; None: first point of the circle
    dvs_compensator_dp_Pa: float = 0.0  # > 0: ideal pressure compensator ahead of the DVS P-side DFCUs (6.1.5)


class _View:
    """Named numpy views into a flat array, laid out by ``machine.layout``."""

    def __init__(self, array: np.ndarray, fields: dict[str, tuple[int, int]]):
        object.__setattr__(self, "_a", array)
        object.__setattr__(self, "_f", fields)

    def __getattr__(self, name):
        try:
            start, size = self._f[name]
        except KeyError:
            raise AttributeError(f"no field {name!r}; fields: {', '.join(self._f)}") from None
        return self._a[start] if size == 1 else self._a[start:start + size]

    def __setattr__(self, name, value):
        start, size = self._f[name]
        self._a[start:start + size] = value

    def fields(self):
        return list(self._f)


class Plant:
    """DHPMS + supply lines + two cylinders with DVS or proportional valves + the 2-DOF boom."""

    def __init__(self, config: PlantConfig | None = None, P: dict | None = None):
        self.config = cfg = config or PlantConfig()
        _choice("system.valves", cfg.valves, VALVE_TYPES)
        _choice("system.supply", cfg.supply, SUPPLY_TYPES)
        if not 0.0 <= cfg.load_kg <= 300.0:
            raise params.ParameterError(f"load.mass_kg must be within 0..300 kg (section 6.1.9); got {cfg.load_kg}")
        self.P = P = P if P is not None else params.load()
        self.geometry = boom.geometry_vector(P)
        self.prm = self._parameters(P, cfg)
        self.rows = self._valve_rows(P, cfg)
        self.s = np.zeros(L.N_STATE)
        self.u = np.zeros(L.N_INPUT)
        self.state = _View(self.s, L.STATE_FIELDS)
        self.inputs = _View(self.u, L.INPUT_FIELDS)
        self._initial_state(P, cfg)
        self.initial_stored = self.stored_energy()

    # ------------------------------------------------------------------ construction
    @staticmethod
    def _parameters(P: dict, cfg: PlantConfig) -> np.ndarray:
        prm = np.zeros(L.N_PARAM)
        fl, cy, su, dv, dh, pr, si = (P[k] for k in ("fluid", "cylinders", "supply", "dvs", "dhpms",
                                                       "proportional", "simulation"))
        integ = si["integration"]
        h = cfg.step_s or integ["step_s"]
        nstep = integ["io_period_s"] / h
        if abs(nstep - round(nstep)) > 1e-9 or nstep < 1:
            raise params.ParameterError(
                f"simulation.integration.step_s must divide the I/O period {integ['io_period_s']} s; got {h}")
        bulk = fl["oil"]["bulk_modulus_Pa"]
        patm = fl["ambient"]["p_atm_Pa"]
        prm[L.P_H] = h
        prm[L.P_NSTEP] = round(nstep)
        prm[L.P_PATM] = patm
        prm[L.P_PVAP] = fl["ambient"]["p_vapour_abs_Pa"] - patm
        prm[L.P_BULK] = bulk
        prm[L.P_DT] = fl["orifice"]["laminar_dp_Pa"]
        prm[L.P_TOL] = integ["newton_tol_Pa"]
        prm[L.P_MAXIT] = integ["newton_max_iter"]
        prm[L.P_COMMON] = 1.0 if cfg.supply == "common" else 0.0
        prm[L.P_VALVES] = 1.0 if cfg.valves == "proportional" else 0.0
        losses = dh["losses"]["enabled"] if cfg.dhpms_losses is None else cfg.dhpms_losses
        prm[L.P_LOSSES] = 1.0 if losses else 0.0
        pi_, pv = dh["pistons"], dh["port_valves"]
        prm[L.P_AP] = math.pi / 4.0 * pi_["diameter_m"] ** 2
        prm[L.P_STROKE] = pi_["stroke_m"]
        prm[L.P_V0] = pi_["dead_volume_m3"]
        prm[L.P_KV_PORT] = pv["nominal_flow_m3_s"] / math.sqrt(pv["nominal_dp_Pa"])
        prm[L.P_DH_DELAY] = pv["delay_s"]
        prm[L.P_DH_MOVE] = pv["move_s"]
        prm[L.P_DH_LEAK] = pv["closed_leak_m3_s_Pa"]
        prm[L.P_DH_RCRACK] = dh["relief"]["crack_Pa"]
        prm[L.P_DH_RGRAD] = dh["relief"]["gradient_m3_s_Pa"]
        prm[L.P_J_SHAFT] = dh["shaft"]["inertia_kg_m2"]
        prm[L.P_ACC_MAX] = dh["shaft"]["max_accel_rad_s2"]
        prm[L.P_TF_C] = dh["losses"]["friction_torque_Nm"]
        prm[L.P_TF_V] = dh["losses"]["viscous_Nm_s_rad"]
        prm[L.P_TF_P] = dh["losses"]["pressure_friction"]
        prm[L.P_PLEAK] = dh["losses"]["piston_leak_m3_s_Pa"]
        vline = su["lines"]["volume_m3"]
        prm[L.P_V_LINE] = 2.0 * vline if cfg.supply == "common" else vline
        prm[L.P_V_LINE + 1] = vline
        prm[L.P_L_RCRACK] = su["relief"]["crack_Pa"]
        prm[L.P_L_RGRAD] = su["relief"]["gradient_m3_s_Pa"]
        cc = cy["common"]
        prm[L.P_AA] = math.pi / 4.0 * cc["bore_m"] ** 2
        prm[L.P_AB] = prm[L.P_AA] - math.pi / 4.0 * cc["rod_m"] ** 2
        prm[L.P_CSTROKE] = cy["lift"]["stroke_m"]
        prm[L.P_CSTROKE + 1] = cy["tilt"]["stroke_m"]
        prm[L.P_VDEAD] = cc["dead_volume_m3"] + cc["hose_volume_m3"]
        prm[L.P_KHOSE] = cc["hose_volume_m3"] * (1.0 / cc["hose_bulk_modulus_Pa"] - 1.0 / bulk)
        fr = cy["friction"]
        prm[L.P_FS], prm[L.P_FC], prm[L.P_FB] = fr["Fs_N"], fr["Fc_N"], fr["b_Ns_m"]
        prm[L.P_FVS], prm[L.P_FK] = fr["vs_m_s"], fr["K_s_m"]
        prm[L.P_FMU] = fr["load_coefficient"]
        prm[L.P_C_RCRACK] = cy["relief"]["crack_Pa"]
        prm[L.P_C_RGRAD] = cy["relief"]["gradient_m3_s_Pa"]
        coil, dyn = dv["coil"], dv["dynamics"]
        r, ind = coil["resistance_ohm"], coil["inductance_H"]
        tau = ind / r
        prm[L.P_R_COIL] = r
        prm[L.P_TAU_COIL] = tau
        prm[L.P_I_PULL] = coil["i_pull_A"]
        prm[L.P_I_DROP] = coil["i_drop_A"]
        prm[L.P_V_FLYBACK] = coil["flyback_V"]
        t_pull, t_drop = coil_times(coil)
        prm[L.P_DV_DOPEN] = dyn["delay_open_s"] - t_pull
        prm[L.P_DV_DCLOSE] = dyn["delay_close_s"] - t_drop
        prm[L.P_DV_ROPEN] = 1.0 / dyn["move_open_s"]
        prm[L.P_DV_RCLOSE] = 1.0 / dyn["move_close_s"]
        prm[L.P_ANTICAV_DVS] = 1.0 if dv["check"]["anti_cavitation"] else 0.0
        prm[L.P_DVS_COMP] = cfg.dvs_compensator_dp_Pa
        sp, cp, ac = pr["spool"], pr["compensator"], pr["anti_cavitation"]
        rho = fl["oil"]["density_kg_m3"]
        k = sp["discharge_coefficient"] * math.sqrt(2.0 / rho)
        prm[L.P_SP_OVL] = sp["overlap"]
        prm[L.P_SP_SHAPE] = sp["shape"]
        for i, notch in enumerate(("PA", "AT", "PB", "BT")):
            prm[L.P_SP_KV + i] = k * sp[f"area_{notch}_m2"]
        prm[L.P_SP_WN] = sp["natural_frequency_rad_s"]
        prm[L.P_SP_ZETA] = sp["damping"]
        prm[L.P_SP_RATE] = sp["max_rate_per_s"]
        prm[L.P_SP_LEAK] = sp["leak_m3_s_Pa"]
        prm[L.P_CP_DP] = cp["dp_set_Pa"]
        prm[L.P_CP_BAND] = cp["dp_band_Pa"]
        prm[L.P_CP_KV] = k * cp["area_max_m2"]
        prm[L.P_CP_TAU] = cp["time_constant_s"]
        prm[L.P_AC_CRACK] = ac["crack_Pa"]
        prm[L.P_AC_KV] = ac["flow_coefficient"]
        return prm

    @staticmethod
    def tank_notch_sets(P: dict, tank_gauge: float) -> tuple[str, str]:
        """Appendix B sets of the tank notches: ATs/BTs for a zero-pressure tank line (section 5.4.2)."""
        t = P["supply"]["tank"]
        rule = _choice("supply.tank.notch_set", t["notch_set"], ("auto", "zero_pressure", "pressurized"))
        zero = rule == "zero_pressure" or (rule == "auto" and tank_gauge < t["zero_pressure_below_Pa"])
        return ("ATs", "BTs") if zero else ("AT", "BT")

    def _valve_rows(self, P: dict, cfg: PlantConfig) -> np.ndarray:
        dt = P["fluid"]["orifice"]["laminar_dp_Pa"]
        at, bt = self.tank_notch_sets(P, self.tank_gauge)
        rows = []
        for act in catalogue.ACTUATORS:
            for notch in ("PA", at, "PB", bt):
                v = P["valves"][act][notch]
                rows.append(valve_rows(v["Kv1"], v["x1"], v["b1"], v["Kv2"], v["x2"], v["b2"], dt))
        return np.ascontiguousarray(np.vstack(rows))

    @property
    def tank_gauge(self) -> float:
        c = self.config
        return self.P["supply"]["tank"]["gauge_Pa"] if c.tank_gauge_Pa is None else c.tank_gauge_Pa

    def _initial_state(self, P: dict, cfg: PlantConfig) -> None:
        s, u, prm = self.s, self.u, self.prm
        bulk = prm[L.P_BULK]
        u[L.U_STUCK:L.U_STUCK + L.N_DVS + L.N_DHV] = -1.0
        u[L.U_MASS] = s[L.S_MASS] = cfg.load_kg
        u[L.U_TANK] = self.tank_gauge
        omega = P["dhpms"]["shaft"]["speed_rpm"] * 2.0 * math.pi / 60.0
        u[L.U_SPEED] = s[L.S_OMEGA] = omega
        # DHPMS chambers open to tank (idle), lines at their initial pressure
        self.dhpms_idle()
        pl = P["supply"]["lines"]["initial_gauge_Pa"] if cfg.line_gauge_Pa is None else cfg.line_gauge_Pa
        for i in range(L.N_PIST):
            v, _ = kernel.piston_volume(0.0, i, prm)
            s[L.S_P_CH + i] = self.tank_gauge
            s[L.S_W_CH + i] = oil_for_pressure(self.tank_gauge, v, 0.0, bulk)[0]
            s[L.S_DH_Y + 3 * i + 2] = s[L.S_DH_TGT + 3 * i + 2] = s[L.S_DH_CMD + 3 * i + 2] = 1.0
        for li in range(L.N_LINES):
            s[L.S_P_LINE + li] = pl
            s[L.S_W_LINE + li] = oil_for_pressure(pl, prm[L.P_V_LINE + li], 0.0, bulk)[0]
        # boom at rest, chambers at the pressures that hold it (B side preloaded to the tank + 1 MPa)
        tip = cfg.tip_m if cfg.tip_m is not None else tuple(boom.circle_points(P, 1)[0])
        q1, q2 = boom.tip_inverse(self.geometry, float(tip[0]), float(tip[1]))
        self.set_pose(q1, q2)

    def set_pose(self, q1: float, q2: float, preload_Pa: float = 1.0e6) -> None:
        """Put the boom at rest at joint angles (q1, q2) with chamber pressures that hold the load."""
        s, prm = self.s, self.prm
        x = boom.cylinder_positions(self.geometry, q1, q2)
        for a, xa in ((0, x[0]), (1, x[2])):
            stroke = prm[L.P_CSTROKE + a]
            if not (0.0 <= xa <= stroke) or not math.isfinite(xa):
                raise params.ParameterError(
                    f"the pose puts the {catalogue.ACTUATORS[a]} cylinder at x = {xa * 1e3:.1f} mm, outside its stroke "
                    f"0..{stroke * 1e3:.0f} mm")
        s[L.S_Q], s[L.S_Q + 1] = q1, q2
        s[L.S_QD:L.S_QD + 2] = 0.0
        forces = boom.static_cylinder_forces(self.P, q1, q2, s[L.S_MASS])
        x = boom.cylinder_positions(self.geometry, q1, q2)
        aa, ab = prm[L.P_AA], prm[L.P_AB]
        for a in range(L.N_ACT):
            f = forces[a]
            pb = self.tank_gauge + preload_Pa
            pa = (f + pb * ab) / aa
            if pa < self.tank_gauge + preload_Pa:
                pa = self.tank_gauge + preload_Pa
                pb = (pa * aa - f) / ab
            xa = x[0] if a == 0 else x[2]
            for c, p in ((0, pa), (1, pb)):
                vol = self._cyl_volume(a, c, xa)
                s[L.S_P_CYL + 2 * a + c] = p
                s[L.S_W_CYL + 2 * a + c] = oil_for_pressure(p, vol, prm[L.P_KHOSE], prm[L.P_BULK])[0]

    def _cyl_volume(self, a: int, c: int, x: float) -> float:
        prm = self.prm
        return prm[L.P_VDEAD] + (prm[L.P_AA] * x if c == 0 else prm[L.P_AB] * (prm[L.P_CSTROKE + a] - x))

    # ------------------------------------------------------------------ inputs
    def dhpms_idle(self) -> None:
        """Safe DHPMS command: every piston open to tank, line valves closed."""
        u = self.u
        for i in range(L.N_PIST):
            for j in range(L.N_PORT):
                u[L.U_DH_MODE + 3 * i + j] = 1.0 if j == 2 else 0.0

    def set_load(self, mass_kg: float) -> None:
        """Tip load for the next periods (a load change during a run is a plant event)."""
        if not 0.0 <= mass_kg <= 300.0:
            raise params.ParameterError(f"load mass must be within 0..300 kg; got {mass_kg}")
        self.u[L.U_MASS] = mass_kg

    # ------------------------------------------------------------------ running
    def step(self, n: int = 1) -> None:
        """Advance n I/O periods with the current inputs."""
        for _ in range(n):
            kernel.advance(self.s, self.u, self.prm, self.rows, self.geometry)

    @property
    def t(self) -> float:
        return float(self.s[L.S_T])

    @property
    def io_period(self) -> float:
        return float(self.prm[L.P_H] * self.prm[L.P_NSTEP])

    # ------------------------------------------------------------------ outputs
    def cylinders(self) -> dict:
        """Piston positions x [m], velocities v [m/s] and gauge chamber pressures [Pa] of both cylinders."""
        s, g = self.s, self.geometry
        x1, j1, x2, j2 = boom.cylinder_positions(g, s[L.S_Q], s[L.S_Q + 1])
        return {"x": np.array([x1, x2]), "v": np.array([j1 * s[L.S_QD], j2 * s[L.S_QD + 1]]),
                "pA": s[[L.S_P_CYL, L.S_P_CYL + 2]].copy(), "pB": s[[L.S_P_CYL + 1, L.S_P_CYL + 3]].copy()}

    def piston_positions(self) -> tuple[float, float]:
        """Piston positions x [m] of the lift and tilt cylinders (what the encoders measure, 4.4)."""
        return _piston_positions(self.geometry, self.s)

    def tip(self) -> tuple[float, float]:
        return boom.tip_position(self.geometry, self.s[L.S_Q], self.s[L.S_Q + 1])

    def stored_energy(self) -> dict:
        """Energy stored now [J]: fluid compression by place, boom potential and kinetic, shaft kinetic."""
        s, prm = self.s, self.prm
        bulk, pvap = prm[L.P_BULK], prm[L.P_PVAP]
        e_ch = sum(stored_energy(s[L.S_W_CH + i], kernel.piston_volume(s[L.S_THETA], i, prm)[0], 0.0, bulk, pvap)
                   for i in range(L.N_PIST))
        nlines = 1 if prm[L.P_COMMON] > 0.5 else 2
        e_line = sum(stored_energy(s[L.S_W_LINE + li], prm[L.P_V_LINE + li], 0.0, bulk, pvap) for li in range(nlines))
        x = self.cylinders()["x"]
        e_cyl = sum(stored_energy(s[L.S_W_CYL + 2 * a + c], self._cyl_volume(a, c, x[a]), prm[L.P_KHOSE], bulk, pvap)
                    for a in range(L.N_ACT) for c in range(2))
        g, m = self.geometry, s[L.S_MASS]
        q1, q2, qd1, qd2 = s[L.S_Q], s[L.S_Q + 1], s[L.S_QD], s[L.S_QD + 1]
        pe = boom.potential_energy(g, q1, q2, m)
        ke = kernel.mechanical_energy(g, q1, q2, qd1, qd2, m) - pe
        return {"fluid_dhpms": e_ch, "fluid_lines": e_line, "fluid_cylinders": e_cyl, "potential": pe,
                "kinetic": ke, "shaft": 0.5 * prm[L.P_J_SHAFT] * s[L.S_OMEGA] ** 2}

    def oil_volume(self) -> float:
        """All oil in the machine plus what went to the tank line and leaks [m^3 at 0 gauge]: constant."""
        s = self.s
        nlines = 1 if self.prm[L.P_COMMON] > 0.5 else 2
        return float(s[L.S_W_CH:L.S_W_CH + L.N_PIST].sum() + s[L.S_W_LINE:L.S_W_LINE + nlines].sum()
                     + s[L.S_W_CYL:L.S_W_CYL + L.N_CYL_CH].sum() + s[L.S_W_TANK] + s[L.S_W_LEAK])

    def energy(self) -> dict:
        """Energy accounts [J] since the start: E_PM, E_IN per line, E_OUT per cylinder, losses by place."""
        s = self.s
        return {"E_PM": float(s[L.S_E_PM]), "E_IN": s[L.S_E_IN:L.S_E_IN + 2].copy(),
                "E_OUT": s[L.S_E_OUT:L.S_E_OUT + 2].copy(), "E_tank": float(s[L.S_E_TANK]),
                "E_load_change": float(s[L.S_E_LOAD]),
                "losses": dict(zip(catalogue.LOSS_NAMES, s[L.S_LOSS:L.S_LOSS + L.N_LOSS].tolist()))}


def coil_times(coil: dict) -> tuple[float, float]:
    """Electrical part of the DVS switching delays with the nominal drive (machine/data/dvs.toml [coil]).

    Opening: time for the boost to raise the current from 0 to i_pull. Closing: time for the current to
    fall from the hold level to i_drop through the flyback clamp.
    """
    r, tau = coil["resistance_ohm"], coil["inductance_H"] / coil["resistance_ohm"]
    i_boost, i_hold = coil["boost_V"] / r, coil["hold_V"] / r
    if not (i_hold < coil["i_pull_A"] < i_boost and coil["i_drop_A"] < i_hold):
        raise params.ParameterError("dvs.coil: need hold current < i_pull < boost current and i_drop < hold current")
    t_pull = -tau * math.log(1.0 - coil["i_pull_A"] / i_boost)
    if t_pull >= coil["boost_s"]:
        raise params.ParameterError("dvs.coil: the boost must reach i_pull before it ends")
    i_fb = -coil["flyback_V"] / r
    t_drop = -tau * math.log((coil["i_drop_A"] - i_fb) / (i_hold - i_fb))
    return t_pull, t_drop


@numba.njit(cache=True)
def _piston_positions(g, s):
    x1, _, x2, _ = boom.cylinder_positions(g, s[L.S_Q], s[L.S_Q + 1])
    return x1, x2

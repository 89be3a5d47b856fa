"""Typed, validated view of the parameters the MBC uses.

Everything comes from ``machine.params.load()``: ``P['mbc']`` (machine/data/mbc.toml), ``P['valves']``
(Appendix B), ``P['cylinders']``, ``P['fluid']`` and ``P['supply']['tank']``. The controller never reads
the plant's internals: only these shared parameter files, which describe the same physical machine.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from machine.catalogue import BITS

from .valve_model import reduced_series

PA, AT, PB, BT = 0, 1, 2, 3            # DFCU indices, machine.catalogue.DFCUS order


class ConfigError(ValueError):
    """A parameter the MBC cannot work with."""


def tank_notch_names(P: dict) -> tuple[str, str]:
    """Appendix B parameter sets for the tank notches: ``('ATs', 'BTs')`` or ``('AT', 'BT')``.

    Same rule as the plant (supply.toml [tank]): ``notch_set = "auto"`` takes the ATs/BTs sets (fitted
    from p1-ramps into a zero-pressure line, 5.4.2) when the tank line gauge pressure is below
    ``zero_pressure_below_Pa``, else AT/BT. ``"zero_pressure"`` / ``"pressurized"`` force one of them
    (the plant's names, plant_rt/plant.py; "pressurised" is accepted too).
    """
    tank = P["supply"]["tank"]
    rule = tank["notch_set"]
    if rule == "auto":
        zero = tank["gauge_Pa"] < tank["zero_pressure_below_Pa"]
    elif rule == "zero_pressure":
        zero = True
    elif rule in ("pressurized", "pressurised"):
        zero = False
    else:
        raise ConfigError(
            f"supply.tank.notch_set = {rule!r}: allowed 'auto', 'zero_pressure', 'pressurized'"
        )
    return ("ATs", "BTs") if zero else ("AT", "BT")


def model_error_factor(P: dict) -> float:
    """Factor on the model's Kv1, Kv2 against Appendix B (mbc.toml [model_error], 5.4.2 Fig. 35):
    ``flow_factor * sqrt(fit_density / density)``; 1.0 is the exact model of the plant's valves."""
    me = P["mbc"]["model_error"]
    f, rho, rho_fit = me["flow_factor"], me["density_kg_m3"], me["fit_density_kg_m3"]
    for name, v in (("flow_factor", f), ("density_kg_m3", rho), ("fit_density_kg_m3", rho_fit)):
        if not (math.isfinite(v) and v > 0.0):
            raise ConfigError(f"mbc.model_error.{name} must be a positive number; got {v!r}")
    return float(f * math.sqrt(rho_fit / rho))


@dataclass(frozen=True)
class ValveParams:
    """Eq. 3 parameters of the four DFCUs of one actuator, rows PA, AT, PB, BT; columns bit 0..5."""

    kv1: np.ndarray
    kv2: np.ndarray
    x1: np.ndarray
    x2: np.ndarray
    b1: np.ndarray
    b2: np.ndarray
    sets: tuple[str, str, str, str]  # Appendix B set used per row, e.g. ('PA','ATs','PB','BTs')

    @classmethod
    def from_params(cls, P: dict, actuator: str) -> "ValveParams":
        at, bt = tank_notch_names(P)
        sets = ("PA", at, "PB", bt)
        v = P["valves"][actuator]
        arr = {}
        for key in ("Kv1", "Kv2", "x1", "x2", "b1", "b2"):
            rows = []
            for name in sets:
                row = [float(a) for a in v[name][key]]
                if len(row) != BITS:
                    raise ConfigError(f"valves.{actuator}.{name}.{key} has {len(row)} values, need 6")
                rows.append(row)
            arr[key.lower()] = np.ascontiguousarray(rows, dtype=np.float64)
        if np.any(arr["kv1"] <= 0) or np.any(arr["kv2"] <= 0):
            raise ConfigError(f"valves.{actuator}: Kv must be positive")
        factor = model_error_factor(P)
        arr["kv1"] = arr["kv1"] * factor
        arr["kv2"] = arr["kv2"] * factor
        if np.any((arr["b1"] < 0) | (arr["b1"] >= 1) | (arr["b2"] < 0) | (arr["b2"] >= 1)):
            raise ConfigError(f"valves.{actuator}: b must be in [0, 1)")
        return cls(arr["kv1"], arr["kv2"], arr["x1"], arr["x2"], arr["b1"], arr["b2"], sets)


@dataclass(frozen=True)
class Limits:
    """Pressure limits of one feasibility check (gauge Pa)."""

    dp_in_supply: float  # supply -> chamber notch
    dp_in_tank: float  # tank -> chamber notch (pressurised tank line)
    dp_out: float  # chamber -> supply or tank notch
    p_max: float  # chamber pressure limit
    p_chamber_min: float  # inlet chamber fed from the supply
    p_chamber_min_tank: float  # inlet chamber fed from a (pressurised) tank line
    pS_min: float
    pS_max: float


@dataclass(frozen=True)
class MBCConfig:
    """All numbers of the MBC, read once (no dict look-ups in the hot path)."""

    A_A: float
    A_B: float
    p_atm: float
    laminar_dp: float
    # rates
    signal_dt: float
    motion_dt: float
    # filters
    lp_wn: float
    lp_zeta: float
    lp_start_at_first: bool
    nl_rate: float
    nl_increase_rate: float
    nl_high0: float
    nl_low0: float
    nl_force: bool  # the Appendix A load-force filter (else the linear low-pass force)
    # motion
    v_start: float
    v_stop: float
    # mode limits
    lim_ref: Limits  # references: target dp, hard p_max
    lim_enter: Limits  # entering a target mode: target dp, p_max - margin
    lim_stay: Limits  # keeping a mode: minimum allowed dp, hard p_max
    lim_reach: Limits  # entering an actual mode: target dp - reach tolerance, p_max - margin
    pS_standby: float
    flow_penalty: float
    hyst_W: float
    hyst_rel: float
    recup_band: float
    # search
    n_best: int
    w_v: float
    w_p: float
    est_min: float
    est_max: float
    limit_penalty: float
    tol_v: float
    tol_p: float
    max_iter: int
    # series
    series: np.ndarray  # int64[27] six-bit valve vectors
    use_pm4: bool

    @classmethod
    def from_params(cls, P: dict, motion_dt: float | None = None) -> "MBCConfig":
        m = P["mbc"]
        cyl = P["cylinders"]["common"]
        A_A = math.pi / 4 * cyl["bore_m"] ** 2
        A_B = A_A - math.pi / 4 * cyl["rod_m"] ** 2
        rates = m["rates"]
        dt = rates["motion_step_s"] if motion_dt is None else float(motion_dt)
        if not any(abs(dt - a) < 1e-12 for a in rates["allowed_motion_steps_s"]):
            raise ConfigError(
                f"motion step {dt} s not allowed; allowed: {rates['allowed_motion_steps_s']} (mbc.rates)"
            )
        f = m["filters"]
        if f["load_force_filter"] not in ("nonlinear", "linear"):
            raise ConfigError(f"mbc.filters.load_force_filter = {f['load_force_filter']!r}: allowed 'nonlinear', "
                              "'linear'")
        if f["lowpass_discretisation"] != "tustin":
            raise ConfigError("mbc.filters.lowpass_discretisation: only 'tustin' is implemented")
        pr, dp, mc, s = m["pressure"], m["dp"], m["mode_choice"], m["search"]
        if m["motion"]["v_stop_m_s"] >= m["motion"]["v_start_m_s"]:
            raise ConfigError("mbc.motion: v_stop must be below v_start (hysteresis, 5.3.2)")
        if not dp["min_allowed_Pa"] <= dp["target_Pa"] - dp["reach_tolerance_Pa"]:
            raise ConfigError("mbc.dp: need min_allowed <= target - reach_tolerance")

        def lim(dp_s, dp_t, dp_o, pmax):
            return Limits(dp_s, dp_t, dp_o, pmax, pr["chamber_min_Pa"], pr["chamber_min_tank_fed_Pa"],
                          pr["supply_min_Pa"], min(pr["supply_max_Pa"], pmax))

        tgt, tgt_t, tgt_o = dp["target_Pa"], dp["tank_inflow_target_Pa"], dp["outflow_target_Pa"]
        mn, mn_t, mn_o = dp["min_allowed_Pa"], dp["tank_inflow_min_allowed_Pa"], dp["outflow_min_allowed_Pa"]
        if not mn_o <= tgt_o:
            raise ConfigError("mbc.dp: need outflow_min_allowed <= outflow_target")
        reach = dp["reach_tolerance_Pa"]
        pmax, margin = pr["p_max_Pa"], pr["enter_margin_Pa"]
        return cls(
            A_A=A_A, A_B=A_B,
            p_atm=float(P["fluid"]["ambient"]["p_atm_Pa"]),
            laminar_dp=float(P["fluid"]["orifice"]["laminar_dp_Pa"]),
            signal_dt=rates["signal_step_s"], motion_dt=dt,
            lp_wn=f["lowpass_natural_frequency_rad_s"], lp_zeta=f["lowpass_damping"],
            lp_start_at_first=f["lowpass_start_at_first_sample"],
            nl_rate=f["nl_rate"], nl_increase_rate=f["nl_increase_rate"],
            nl_high0=f["nl_initial_high_N"], nl_low0=f["nl_initial_low_N"],
            nl_force=f["load_force_filter"] == "nonlinear",
            v_start=m["motion"]["v_start_m_s"], v_stop=m["motion"]["v_stop_m_s"],
            lim_ref=lim(tgt, tgt_t, tgt_o, pmax),
            lim_enter=lim(tgt, tgt_t, tgt_o, pmax - margin),
            lim_stay=lim(mn, mn_t, mn_o, pmax),
            lim_reach=lim(tgt - reach, max(tgt_t - reach, mn_t), max(tgt_o - reach, mn_o), pmax - margin),
            pS_standby=pr["supply_standby_Pa"],
            flow_penalty=mc["flow_penalty_Pa"], hyst_W=mc["hysteresis_W"],
            hyst_rel=mc["hysteresis_rel"], recup_band=mc["recuperation_enter_band_Pa"],
            n_best=int(s["candidates_per_side"]),
            w_v=1.0 / s["velocity_scale_m_s"] ** 2, w_p=1.0 / s["power_scale_W"],
            est_min=s["estimate_min_Pa"], est_max=s["estimate_max_Pa"],
            limit_penalty=s["limit_penalty"],
            tol_v=s["newton_tol_v_m_s"], tol_p=s["newton_tol_p_Pa"], max_iter=int(s["newton_max_iter"]),
            series=reduced_series(m["series"]),
            use_pm4=bool(m["pres_tank"]["use_pressure_side_differential"]),
        )

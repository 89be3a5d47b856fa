"""The Model-Based DVS Controller (MBC, section 5.3) of the two-cylinder boom, as a pure algorithm.

A runner calls ``process(measurement, t)`` every 1 ms (signal processing, 5.3.1) and ``step(v_cst, t)``
at the motion-control rate (20 ms, or 40 ms as measured; mbc.toml [rates]). ``step`` returns an
``MBCOutput`` with, per actuator, the DFCU states uPA, uAT, uPB, uBT (6-bit integers, bit 0 = smallest
valve), the target and actual mode (numbered as the variant numbers them), the supply pressure reference,
the chamber pressure references, the steady-state estimates pA_est, pB_est, v_est and the supply flow
estimate Q_est, and per supply line the reference and flow estimate for the DHPMS controller.

Per actuator and step (Fig. 27): velocity hysteresis on v_cst -> target mode and supply reference from
the NL-filtered load force -> actual mode at the filtered measured supply pressure -> chamber pressure
references at that pressure -> DFCU state search (phase 1 per side at the references, phase 2 Newton
steady states of 26 candidates). In stop (actual mode 0) all valves are closed, v_est and the pressure
estimates are NaN (7.1: "the velocity estimate ... is NaN while motion is not enabled") and Q_est = 0.

Inputs are gauge pressures [Pa], velocity [m/s] positive extending, as the lab transducers report.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace
from typing import Mapping, Sequence

import numpy as np

from machine import params
from machine.catalogue import ACTUATORS

from .config import MBCConfig, ValveParams
from .modes import MODES, ActualModeLogic, TargetModeLogic, chamber_refs, choose_pair
from .search import R_COST, R_PA, R_PB, R_QS, R_QT, R_V, StateSearch
from .signal_processing import ActuatorSignals, VelocityHysteresis
from .variants import Variant, get_variant

NAN = float("nan")
SUPPLY_MODES = ("independent", "common")


@dataclass
class ActuatorMeasurement:
    """One actuator's measured signals (gauge Pa, m/s): supply, tank and chamber pressures, velocity."""

    pS: float
    pT: float
    pA: float
    pB: float
    v: float = 0.0
    x: float = NAN


@dataclass
class Measurement:
    lift: ActuatorMeasurement
    tilt: ActuatorMeasurement


@dataclass(frozen=True)
class ActuatorOutput:
    uPA: int
    uAT: int
    uPB: int
    uBT: int
    mode_target: int
    mode_actual: int
    motion_enabled: bool
    v_ref: float
    pS_ref: float
    pA_ref: float
    pB_ref: float
    pA_est: float
    pB_est: float
    v_est: float
    Q_est: float  # flow drawn from the supply line [m^3/s] (negative: returned, recuperation)
    QT_est: float  # flow into the tank line [m^3/s]
    F_load: float  # NL-filtered load force [N]
    pS_f: float  # filtered supply pressure used by the controller
    pT_f: float
    pA_f: float
    pB_f: float
    v_f: float
    cost: float
    mode_target_name: str
    mode_actual_name: str

    @property
    def states(self) -> tuple[int, int, int, int]:
        return (self.uPA, self.uAT, self.uPB, self.uBT)

    def __reduce__(self):
        """Pickled by its fields in order (a motion step's result crosses to the I/O period's process)."""
        return (ActuatorOutput, tuple(getattr(self, f) for f in _FIELDS))


_NUMERIC = tuple(f.name for f in fields(ActuatorOutput) if not f.name.endswith("_name"))
_FIELDS = tuple(f.name for f in fields(ActuatorOutput))


@dataclass(frozen=True)
class MBCOutput:
    t: float
    lift: ActuatorOutput
    tilt: ActuatorOutput
    pS_ref_line: tuple[float, float]  # supply lines A (lift) and B (tilt)
    Q_est_line: tuple[float, float]  # common supply: all flow on line A (7.3)
    variant: str
    supply: str

    def __getitem__(self, name: str) -> ActuatorOutput:
        return getattr(self, name)

    def __reduce__(self):
        return (MBCOutput, (self.t, self.lift, self.tilt, self.pS_ref_line, self.Q_est_line, self.variant, self.supply))

    def to_record(self) -> dict:
        """Flat {name: number} for a recorder: 't', 'lift.uPA', ..., 'line.pS_ref_A', ..."""
        rec = {"t": self.t}
        for act in ACTUATORS:
            o = getattr(self, act)
            for name in _NUMERIC:
                val = getattr(o, name)
                rec[f"{act}.{name}"] = int(val) if isinstance(val, (bool, np.bool_)) else val
        rec["line.pS_ref_A"], rec["line.pS_ref_B"] = self.pS_ref_line
        rec["line.Q_est_A"], rec["line.Q_est_B"] = self.Q_est_line
        return rec


def _act_meas(m) -> ActuatorMeasurement:
    if isinstance(m, ActuatorMeasurement):
        return m
    if isinstance(m, Mapping):
        return ActuatorMeasurement(**m)
    return ActuatorMeasurement(*m)


def _pair(x, what):
    if isinstance(x, Mapping):
        return x["lift"], x["tilt"]
    if hasattr(x, "lift") and hasattr(x, "tilt"):
        return x.lift, x.tilt
    if isinstance(x, Sequence) or isinstance(x, np.ndarray):
        if len(x) != 2:
            raise ValueError(f"{what}: need (lift, tilt), got {len(x)} values")
        return x[0], x[1]
    raise TypeError(f"{what}: need (lift, tilt) values, got {type(x).__name__}")


class ActuatorMBC:
    """The MBC of one actuator: signal processing, hysteresis, target/actual mode, state search."""

    def __init__(self, cfg: MBCConfig, valves: ValveParams, variant: Variant, name: str):
        self.cfg = cfg
        self.name = name
        self.variant = variant
        self.valves = valves
        self.signals = ActuatorSignals(cfg)
        self.hyst = VelocityHysteresis(cfg.v_start, cfg.v_stop)
        self.target = TargetModeLogic(cfg, variant.modes_ext, variant.modes_ret)
        self.actual = ActualModeLogic(cfg, variant.fallbacks)
        self.search = StateSearch(cfg, valves)
        self.states = np.zeros(4, dtype=np.int64)
        self.enabled = False
        self.direction = 0
        self.v_ref = 0.0

    def process(self, m: ActuatorMeasurement, t: float = NAN):
        self.signals.update(m.pS, m.pT, m.pA, m.pB, m.v, t)

    @property
    def in_target_mode(self) -> bool:
        """The actuator runs in its target mode (the target's stay hysteresis applies)."""
        return self.actual.current == self.target.current and self.target.current != "STOP"

    def motion(self, v_cst: float):
        """Velocity hysteresis (5.4, 7.1); returns (enabled, direction, speed)."""
        self.v_ref = float(v_cst)
        self.enabled = self.hyst.update(self.v_ref)
        self.direction = (1 if self.v_ref > 0 else -1) if self.enabled else 0
        return self.enabled, self.direction, abs(self.v_ref)

    def finish(self, pS_line_ref: float) -> ActuatorOutput:
        """Actual mode, chamber references and state search after the target is set."""
        cfg, s = self.cfg, self.signals
        F, pS, pT = s.F, s.pS, s.pT
        target = self.target.current
        actual = self.actual.update(target, pS_line_ref, F, pS, pT)
        if actual == "STOP":
            self.states[:] = 0
            pA_ref = pB_ref = pA_est = pB_est = v_est = cost = NAN
            Q_est = QT_est = 0.0
        else:
            m = MODES[actual]
            pA_ref, pB_ref = chamber_refs(m, F, pS, pT, cfg.lim_ref, cfg.A_A, cfg.A_B)
            states, res = self.search.run(pS, pT, pA_ref, pB_ref, F, self.v_ref, m.a_on_supply,
                                          m.b_on_supply, self.states)
            self.states[:] = states
            pA_est, pB_est, v_est = float(res[R_PA]), float(res[R_PB]), float(res[R_V])
            Q_est, QT_est, cost = float(res[R_QS]), float(res[R_QT]), float(res[R_COST])
        u = self.states
        num = self.variant.numbering
        return ActuatorOutput(
            int(u[0]), int(u[1]), int(u[2]), int(u[3]), num[target], num[actual], self.enabled,
            self.v_ref, self.target.pS_ref, pA_ref, pB_ref, pA_est, pB_est, v_est, Q_est, QT_est,
            s.F, pS, pT, s.pA, s.pB, s.v, cost, target, actual)


class MBCController:
    """MBC of both actuators (lift, tilt) with one of the variants of 6.1.6-6.1.8.

    ``variant``: 'MBC_Orig' | 'MBC_TwoActMod' | 'MBC_PresTankMod'; ``supply``: 'independent' (2 pS) or
    'common' (1 pS). ``P`` is ``machine.params.load()`` (loaded if omitted). ``motion_dt`` overrides
    mbc.rates.motion_step_s (20 ms or 40 ms).
    """

    def __init__(self, P: dict | None = None, variant: str = "MBC_Orig", supply: str = "independent",
                 motion_dt: float | None = None):
        if P is None:
            P = params.load()
        if supply not in SUPPLY_MODES:
            raise ValueError(f"supply must be one of {SUPPLY_MODES}, got {supply!r}")
        self.P = P
        self.cfg = MBCConfig.from_params(P, motion_dt)
        self.variant = get_variant(variant, self.cfg.use_pm4)
        self.supply = supply
        self.acts = {a: ActuatorMBC(self.cfg, ValveParams.from_params(P, a), self.variant, a)
                     for a in ACTUATORS}
        self.last: MBCOutput | None = None

    @property
    def motion_dt(self) -> float:
        return self.cfg.motion_dt

    @property
    def signal_dt(self) -> float:
        return self.cfg.signal_dt

    def __getitem__(self, name: str) -> ActuatorMBC:
        return self.acts[name]

    def process(self, measurement, t: float = NAN):
        """1 ms signal processing. ``measurement``: Measurement, {'lift': ..., 'tilt': ...} or a pair;
        each actuator an ActuatorMeasurement, a mapping or a tuple (pS, pT, pA, pB[, v[, x]])."""
        ml, mt = _pair(measurement, "measurement")
        self.acts["lift"].process(_act_meas(ml), t)
        self.acts["tilt"].process(_act_meas(mt), t)

    def step(self, v_cst, t: float = NAN) -> MBCOutput:
        """One motion-control step. ``v_cst``: velocity references (lift, tilt) [m/s]."""
        cfg = self.cfg
        vl, vt = _pair(v_cst, "v_cst")
        acts = (self.acts["lift"], self.acts["tilt"])
        mot = [acts[0].motion(vl), acts[1].motion(vt)]
        common = self.supply == "common"
        if self.variant.pair_choice and common:
            lists = []
            for a, (en, d, sp) in zip(acts, mot):
                if not en:
                    lists.append(None)
                    continue
                lst = a.target.candidates(d, a.signals.F, a.signals.pT, sp, a.in_target_mode)
                lists.append(lst if lst else None)
            key, pS_c, _ = choose_pair(lists, [a.target.current for a in acts],
                                       (acts[0].signals.pT, acts[1].signals.pT), cfg)
            if key is None:
                key, pS_c = ("STOP", "STOP"), cfg.pS_standby
            for a, name in zip(acts, key):
                a.target.force(name, pS_c if name != "STOP" else cfg.pS_standby)
            line = pS_c
            refs = (line, line)
        else:
            for a, (en, d, sp) in zip(acts, mot):
                a.target.update(en, d, a.signals.F, a.signals.pT, sp, a.in_target_mode)
            own = (acts[0].target.pS_ref, acts[1].target.pS_ref)
            refs = (max(own), max(own)) if common else own
        outs = [a.finish(r) for a, r in zip(acts, refs)]
        if common:
            q_line = (outs[0].Q_est + outs[1].Q_est, 0.0)
        else:
            q_line = (outs[0].Q_est, outs[1].Q_est)
        out = MBCOutput(float(t), outs[0], outs[1], (float(refs[0]), float(refs[1])), q_line,
                        self.variant.name, self.supply)
        self.last = out
        return out

    def retune(self, **changes) -> None:
        """New values of ``MBCConfig`` fields (the cost weights of the state search and the mode choice,
        5.3.2-5.3.3) from the next motion step: one new frozen config for every part that holds it."""
        cfg = self.cfg = replace(self.cfg, **changes)
        for act in self.acts.values():
            act.cfg = act.search.cfg = act.target.cfg = act.actual.cfg = cfg

    def reset(self):
        """Back to the initial state (filters, hysteresis, modes, valve states)."""
        for a in ACTUATORS:
            self.acts[a] = ActuatorMBC(self.cfg, self.acts[a].valves, self.variant, a)
        self.last = None


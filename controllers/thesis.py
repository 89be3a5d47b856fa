"""The thesis's controllers composed per I/O period behind one ``Controller`` (controllers.base), and the five
the bench registers (pyproject.toml, entry points ``dh_hil.controllers``): mbc_orig, mbc_two_act,
mbc_pres_tank (the MBC variants of 5.3, 6.1.6-6.1.8), emulated_prop (6.1.5), proportional (5.2).

Per I/O period (``period(k)``, t = k dt), on the sensor frame the drivers hold: DHPMS controller (5.5) on
the measured shaft angle and line pressures with the valve controller's supply pressure references and flow
estimates; the motion step's result due in the period applied (valve commands, supply pressure references,
flow estimates, modes). Once the period's commands are sent (``after_send(k)``): valve controller signal
processing (5.3.1) and, every motion-control step (20 ms, or 40 ms), the motion step submitted, a
``controllers.base.SlowTask`` beside the I/O period (the thesis's motion controller, 4.4), on the
measurements of its period: the reference (trajectory after inverse kinematics) ->
upper-level position control (5.1) -> valve controller (MBC 5.3, emulated proportional 6.1.5 or proportional
5.2) -> valve commands, applied control.rates.motion_latency_s later.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controllers.base import Context, Controller, Param
from controllers.dhpms import A, B
from controllers.emulated_prop import EmulatedPropController
from controllers.mbc.controller import ActuatorMeasurement, MBCController
from controllers.position import PositionController, gain_eq1
from controllers.prop_valve import ProportionalValveController
from machine import boom, catalogue


def lowest_natural_frequency(P: dict, m_load: float = 200.0) -> float:
    """Lowest natural frequency [rad/s] of the boom with 200 kg over the circle and the test points
    (the controller design point of 5.1, from the eq. 10 linearised model)."""
    g = boom.geometry_vector(P)
    pts = list(boom.circle_points(P, 36)) + [P["boom"]["test_points"]["high_frequency_m"],
                                               P["boom"]["test_points"]["low_frequency_m"]]
    return min(float(boom.natural_frequencies(P, *boom.tip_inverse(g, float(x), float(y)), m_load)[0])
               for x, y in pts)


@dataclass(frozen=True)
class MotionResult:
    """What a motion step hands the I/O period: the step's time, the position reference it tracked and the
    measured positions and velocities it ran on, the position controller's velocity command, the valve
    controller's output and from it the valve commands (``on``: the 48 DVS valves; ``spool``: the
    proportional valves), the supply pressure references and flow estimates of the lines, the target and
    actual modes; ``record``: its '/controller/mbc' values (``mbc_record``). ``out`` does not cross to the
    controller process from a worker (None there): what the bench records of it is in ``record``."""

    t: float
    x_ref: np.ndarray
    x: np.ndarray
    v: np.ndarray
    v_cst: np.ndarray
    out: object
    on: np.ndarray | None
    spool: np.ndarray | None
    p_ref: np.ndarray
    q_est: np.ndarray
    mode_target: tuple
    mode_actual: tuple
    record: list | None = None

    def __post_init__(self):
        if self.record is None:
            object.__setattr__(self, "record", mbc_record(self))

    def __reduce__(self):
        """Pickled as plain lists, the record for the output (a worker process sends one per motion step: lists
        load 4x faster than arrays, and the MBC's output objects 20x slower than its record)."""
        return (_motion_result, (self.t, *(None if a is None else (a.dtype.str, a.tolist()) for a in
                                           (self.x_ref, self.x, self.v, self.v_cst)),
                                 *(None if a is None else (a.dtype.str, a.tolist()) for a in
                                   (self.on, self.spool, self.p_ref, self.q_est)), self.mode_target, self.mode_actual,
                                 self.record))


def _motion_result(t, x_ref, x, v, v_cst, on, spool, p_ref, q_est, mode_target, mode_actual, record) -> MotionResult:
    def a(packed):
        return None if packed is None else np.array(packed[1], dtype=packed[0])

    return MotionResult(t, a(x_ref), a(x), a(v), a(v_cst), None, a(on), a(spool), a(p_ref), a(q_est), mode_target,
                        mode_actual, record)


def mbc_record(r: MotionResult) -> list:
    """'/controller/mbc' fields (recordings.channels.CONTROLLER_MBC_FIELDS) of a motion step's result, plain
    Python numbers: 't' the time of the measurements it ran on; what a controller does not have is NaN (0 for
    integers)."""
    out = r.out
    acts = (out["lift"], out["tilt"]) if not hasattr(out, "spool") else (None, None)

    def g(o, name, default=math.nan):
        return float(getattr(o, name, default)) if o is not None else default

    vec = [float(r.t)]
    vec += [int(g(o, "mode_target", 0)) for o in acts] + [int(g(o, "mode_actual", 0)) for o in acts]
    vec += r.x_ref.tolist() + [g(o, "v_ref", c) for o, c in zip(acts, r.v_cst.tolist())]
    vec += r.x.tolist() + r.v.tolist()
    for o in acts:
        vec += [g(o, "pA_est"), g(o, "pB_est")]
    vec += r.p_ref.tolist()
    vec += [math.nan, math.nan]                                     # no flow reference as such (5.3)
    vec += [g(o, "Q_est") for o in acts]
    for o in acts:
        vec += [int(u) for u in o.states] if o is not None else [0, 0, 0, 0]
    vec += [g(o, "cost") for o in acts] + [0, 0]
    return vec


#: the MBC's cost weights a client may change during a run (5.3.2 mode choice, 5.3.3 state search):
#: live name -> (MBCConfig field, value -> field value); their values at the start are mbc.toml's
MBC_WEIGHTS = {
    "mbc.velocity_scale_m_s": ("w_v", lambda s: 1.0 / s ** 2),
    "mbc.power_scale_W": ("w_p", lambda s: 1.0 / s),
    "mbc.flow_penalty_Pa": ("flow_penalty", float),
    "mbc.hysteresis_W": ("hyst_W", float),
}
MBC_LIVE_PARAMS = {
    "mbc.velocity_scale_m_s": Param("number", None, lo=0.0, lo_open=True, hi=0.1, unit="m/s",
                                    doc="state search: the velocity error worth power_scale_W of cross-flow"),
    "mbc.power_scale_W": Param("number", None, lo=0.0, lo_open=True, hi=1e4, unit="W",
                               doc="state search: the cross-flow loss worth velocity_scale_m_s of error"),
    "mbc.flow_penalty_Pa": Param("number", None, lo=0.0, hi=5e6, unit="Pa",
                                 doc="mode choice: the DHPMS's flow-proportional loss per supply flow"),
    "mbc.hysteresis_W": Param("number", None, lo=0.0, hi=1e4, unit="W",
                              doc="mode choice: a new target mode must be this much cheaper"),
}


class ThesisController(Controller):
    """Position control, valve controller and DHPMS controller of the thesis on the context's ``io``.

    A subclass names its ``kind`` and, for an MBC, its ``variant`` (5.3). Per I/O period the valve
    controller's signal processing, the DHPMS controller (``ctx.supply_manager``) and the motion result due;
    per motion-control step (``ctx.motion_dt_s``) the motion step (``motion``, a ``ctx.slow_task``) on a
    snapshot of the period's measurements: the reference, position control (5.1), the valve controller.
    The MBC's filtered signals (5.3.1) are updated every period on the controller's own ``signals`` and
    handed to the step as a copy. 'proportional' takes the bench's velocity maps of the valves
    (``ctx.velocity_maps``). ``position``, ``valve_ctl``, ``supply`` (``dhpms`` its algorithm) are its parts,
    ``out`` the valve controller's last applied output (None when it came from a worker process).
    """

    kind = ""
    variant: str | None = None
    #: what a client may change during a run (hil/live): the upper-level position control of 5.1
    live_params = {
        "position.feedforward_gain": Param("number", 0.6, lo=0.0, hi=1.5, doc="velocity feedforward gain (5.1: 0.6)"),
        "position.damping": Param("number", 0.7, lo=0.1, hi=2.0, doc="target damping of eq. 1; the gain Kp follows"),
        "position.v_max_m_s": Param("number", 0.25, lo=0.0, lo_open=True, hi=1.0, unit="m/s", doc="v_cst limit"),
    }

    def __init__(self, ctx: Context):
        super().__init__(ctx)
        P = self.P = ctx.machine
        self.dt = ctx.dt_s
        self.motion_dt = ctx.motion_dt_s
        self.reference = ctx.reference
        self.common = ctx.common_supply
        self.supply = ctx.supply_manager()
        self.dhpms = self.supply.dhpms
        omega_min = P["control"]["position"]["omega_min_rad_s"] or lowest_natural_frequency(P)
        self.position = PositionController.from_params(P, omega_min=omega_min, ts=self.motion_dt)
        self._omega_min, self._damping = omega_min, P["control"]["position"]["damping"]
        self.signals = None
        if self.variant:
            self.valve_ctl = MBCController(P, self.variant, ctx.supply, motion_dt=self.motion_dt)
            self.signals = {a: self.valve_ctl[a].signals for a in catalogue.ACTUATORS}
        elif self.kind == "emulated_prop":
            self.valve_ctl = EmulatedPropController(P, ctx.supply)
        else:
            self.valve_ctl = ProportionalValveController.from_params(P, ctx.velocity_maps(), self.common)
        if self.variant:                    # the MBC's cost weights, live too (machine/data/mbc.toml)
            self._weights = {"mbc.velocity_scale_m_s": P["mbc"]["search"]["velocity_scale_m_s"],
                             "mbc.power_scale_W": P["mbc"]["search"]["power_scale_W"],
                             "mbc.flow_penalty_Pa": P["mbc"]["mode_choice"]["flow_penalty_Pa"],
                             "mbc.hysteresis_W": P["mbc"]["mode_choice"]["hysteresis_W"]}
            self.live_params = {**type(self).live_params, **MBC_LIVE_PARAMS}
        self.motion = ctx.slow_task(self._motion_step)
        self.every = self.motion.every
        self._inline = self.motion.delay == 0
        self.p_ref = np.full(2, P["mbc"]["pressure"]["supply_standby_Pa"])
        self.q_est = np.zeros(2)
        self.x_ref = self.reference.position(0.0)
        self.out = None
        self.applied: MotionResult | None = None
        self._applied_at = -1
        self._measured = (np.zeros(2), np.zeros(2), np.zeros(2), math.nan)   # x, v, p_line, shaft angle
        self._decisions = 0

    def param_value(self, name: str):
        pc = self.position
        if name in MBC_WEIGHTS:
            return self._weights[name]
        return {"position.feedforward_gain": pc.kff, "position.damping": self._damping,
                "position.v_max_m_s": pc.v_max}[name]

    def apply_param(self, name: str, value) -> None:
        """A live parameter of the position control (eq. 1 for the gain) or of the MBC's cost weights, from
        the next motion-control step."""
        pc = self.position
        if name in MBC_WEIGHTS:
            self._weights[name] = value
            field, to_config = MBC_WEIGHTS[name]
            self.valve_ctl.retune(**{field: to_config(value)})
        elif name == "position.feedforward_gain":
            pc.kff = value
        elif name == "position.damping":
            self._damping = value
            pc.kp = gain_eq1(self._omega_min, value)
        else:
            pc.v_max = value

    def mode_name(self, number: int) -> str:
        """The name of an actual-mode number (Table 3; the proportional controllers have no modes)."""
        variant = getattr(self.valve_ctl, "variant", None)
        if variant is None or not hasattr(variant, "name_of"):
            return "none"
        return variant.name_of(number)

    def period(self, k: int) -> None:
        """The commands of period ``k``: the DHPMS controller's, the motion result due. With a motion latency
        of 0 the step runs in its own period, so the filters and the submission come first; else they wait
        for ``after_send``, which gives the motion step the same measurements."""
        if self._inline:
            self._filters_and_step(k)
        self.supply.period(self.p_ref, self.q_est)
        result = self.motion.due(k)
        if result is not None:
            self._apply(result, k)

    def after_send(self, k: int) -> None:
        if not self._inline:
            self._filters_and_step(k)

    def _filters_and_step(self, k: int) -> None:
        """The valve controller's signal processing (5.3.1) on the period's frame, the motion step submitted
        when it starts (its reference sampled at t, a snapshot of the measurements)."""
        io, t = self.io, k * self.dt
        p = io.pressures.read_array()
        x = io.encoders.positions()
        v = io.encoders.velocities()
        p_line = p[0:2]
        self._measured = (x, v, p_line, io.torque_speed.angle())
        if self.signals is not None:
            s, pt = self.signals, p[6]
            s["lift"].update(p_line[0], pt, p[2], p[3], v[0], t)
            s["tilt"].update(p_line[0] if self.common else p_line[1], pt, p[4], p[5], v[1], t)
        if self.motion.starts(k):
            self.x_ref = self.reference.position(t)
            sig = None if self.signals is None else {a: s.values() for a, s in self.signals.items()}
            # lists: cheap to pickle for the worker process
            self.motion.submit(k, (self.x_ref.tolist(), x.tolist(), v.tolist(), p.tolist(), sig))

    def _motion_step(self, t: float, snapshot) -> MotionResult:
        """The motion step (in the bench's worker in realtime): the reference sampled at ``t``, position
        control (5.1) and the valve controller on the snapshot's measurements; the valve commands."""
        x_ref, x, v, p = (np.array(a, float) for a in snapshot[:4])
        signals = snapshot[4]
        v_cst = self.position.step(x_ref, x)
        ctl = self.valve_ctl
        if self.kind == "proportional":
            out = ctl.step(v_cst, p_a=(p[2], p[4]), p_b=(p[3], p[5]))
            q = out.Q_est
            return MotionResult(t, x_ref, x, v, v_cst, out, None, np.array(out.spool, float), out.pS_ref.copy(),
                                np.array([q.sum(), 0.0]) if self.common else q.copy(), (0, 0), (0, 0))
        if self.kind == "emulated_prop":
            p_line, pt = p[0:2], p[6]
            ctl.process((ActuatorMeasurement(p_line[0], pt, p[2], p[3], v[0], x[0]),
                         ActuatorMeasurement(p_line[0] if self.common else p_line[1], pt, p[4], p[5], v[1], x[1])), t)
            out = ctl.step(x_ref, x, t)
        else:
            for a, s in signals.items():
                ctl[a].signals = s
            out = ctl.step(v_cst, t)
        on = np.zeros(catalogue.N_DVS, dtype=bool)
        for a, name in enumerate(catalogue.ACTUATORS):
            for d, u in enumerate(out[name].states):
                for b in range(catalogue.BITS):
                    on[a * 24 + d * 6 + b] = bool((int(u) >> b) & 1)
        modes = getattr(out["lift"], "mode_target", 0), getattr(out["tilt"], "mode_target", 0)
        actual = getattr(out["lift"], "mode_actual", 0), getattr(out["tilt"], "mode_actual", 0)
        return MotionResult(t, x_ref, x, v, v_cst, out, on, None, np.array(out.pS_ref_line, float),
                            np.array(out.Q_est_line, float), modes, actual)

    def _apply(self, r: MotionResult, k: int) -> None:
        """The motion step's result in period ``k``: the valve commands out, the DHPMS controller's
        references from the next period, the reported signals."""
        if r.spool is not None:
            self.io.prop.set_all(r.spool)
        else:
            self.io.valves.set_all(r.on)
        self.v_cst, self.out, self.p_ref, self.q_est = r.v_cst, r.out, r.p_ref, r.q_est
        self.mode_target, self.mode_actual = r.mode_target, r.mode_actual
        self.applied, self._applied_at = r, k

    def records(self, k: int) -> dict[str, list]:
        """'/controller/mbc' in each period a motion step's result is applied (its time, reference,
        measurements and output), '/controller/dhpms' after each new DHPMS decision (on the measurements of
        the last period run)."""
        out = {}
        if self._applied_at == k:
            out["/controller/mbc"] = self.applied.record
        if self.dhpms.decisions != self._decisions:
            self._decisions = self.dhpms.decisions
            out["/controller/dhpms"] = self._dhpms_vector(k * self.dt)
        return out

    def _dhpms_vector(self, t: float) -> list:
        """'/controller/dhpms' fields (CONTROLLER_DHPMS_FIELDS): per piston its current stroke's line (+1/+2
        pumping into line A/B, -1/-2 motoring from it, 0 tank), the port valve windows' modes, references
        and measurements."""
        d = self.dhpms
        p_line, angle = self._measured[2:]
        modes = []
        for i in range(d.n):
            port = d.stroke_port[i]
            sign = 1 if d.stroke_kind[i] == "pump" else -1
            modes.append(sign * (1 if port == A else 2) if port in (A, B) else 0)
        return [t, *modes, *(np.asarray(d.cmd.mode) > 0), *self.p_ref, *p_line, *self.q_est,
                *self.q_est, math.nan, angle]


class MbcOrig(ThesisController):
    """MBC_Orig (5.3, 6.1.6): the model-based DVS controller of the thesis."""
    kind, variant = "mbc_orig", "MBC_Orig"


class MbcTwoAct(ThesisController):
    """MBC_TwoActMod (6.1.7): the MBC with both actuators' modes chosen together."""
    kind, variant = "mbc_two_act", "MBC_TwoActMod"


class MbcPresTank(ThesisController):
    """MBC_PresTankMod (6.1.8): the MBC for a pressurised tank line."""
    kind, variant = "mbc_pres_tank", "MBC_PresTankMod"


class EmulatedProp(ThesisController):
    """The DVS as an emulated proportional valve behind the plant's ideal pressure compensators (6.1.5)."""
    kind, dvs_compensator = "emulated_prop", True


class Proportional(ThesisController):
    """Proportional valves with pressure compensators (5.2, 7.3)."""
    kind, valves = "proportional", "proportional"

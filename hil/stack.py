"""The controller stack: the thesis's controllers composed per I/O period behind the driver interfaces.

One object, the same in every runner (in-process lockstep, the controller process of ``hil run``): it sees
a ``drivers.base.BoardIO`` and nothing else (on a MemoryLink to a board in this process, a CanLink on the
bench bus). Per 1 ms I/O period (``period(k)``): poll the drivers; valve controller signal processing
(5.3.1); DHPMS controller (5.5) on the measured shaft angle and line pressures with the valve controller's
references and flow estimates; every motion-control step (20 ms, or 40 ms): trajectory -> inverse
kinematics -> upper-level position control (5.1) -> valve controller (MBC 5.3, emulated proportional
6.1.5 or proportional 5.2) -> valve commands. The energies of 7.3 are integrated from the sensors.
"""

from __future__ import annotations

import math

import numpy as np

from controllers.dhpms import DHPMSController
from controllers.emulated_prop import EmulatedPropController
from controllers.mbc.controller import ActuatorMeasurement, MBCController
from controllers.position import PositionController
from controllers.prop_valve import ProportionalValveController
from controllers.trajectory import Circle
from machine import params
from machine import boom
from machine import catalogue
from machine import layout as L

CONTROLLERS = {"mbc_orig": "MBC_Orig", "mbc_two_act": "MBC_TwoActMod", "mbc_pres_tank": "MBC_PresTankMod",
               "emulated_prop": None, "proportional": None}
VALVES_OF = {"mbc_orig": "dvs", "mbc_two_act": "dvs", "mbc_pres_tank": "dvs", "emulated_prop": "dvs",
             "proportional": "proportional"}

# one period's record: name -> width (all float64); the '/loop' channel and Result.log use this order
LOOP_SIGNALS = (("x_ref", 2), ("x", 2), ("v", 2), ("v_cst", 2), ("pA", 2), ("pB", 2), ("p_line", 2),
                ("p_ref", 2), ("q_line", 2), ("mode_t", 2), ("mode_a", 2), ("moving", 1))
LOOP_SLICES = {}
_pos = 0
for _name, _n in LOOP_SIGNALS:
    LOOP_SLICES[_name] = slice(_pos, _pos + _n)
    _pos += _n
LOOP_WIDTH = _pos


def lowest_natural_frequency(P: dict, m_load: float = 200.0) -> float:
    """Lowest natural frequency [rad/s] of the boom with 200 kg over the circle and the test points
    (the controller design point of 5.1, from the eq. 10 linearised model)."""
    g = boom.geometry_vector(P)
    pts = list(boom.circle_points(P, 36)) + [P["boom"]["test_points"]["high_frequency_m"],
                                               P["boom"]["test_points"]["low_frequency_m"]]
    return min(float(boom.natural_frequencies(P, *boom.tip_inverse(g, float(x), float(y)), m_load)[0])
               for x, y in pts)


def trajectory_of(spec, P: dict):
    """The spec's reference (its own trajectory, else the thesis's circle of 7.3)."""
    return spec.trajectory or Circle.from_params(P, spec.speed, spec.direction, spec.period_s, spec.hold_s,
                                                 spec.hold_s)


class ControllerStack:
    """Trajectory, position control, valve controller and DHPMS controller on one ``BoardIO``.

    ``spec``: a ``hil.lockstep.RunSpec`` (controller, supply, motion rate, trajectory); ``io``: the drivers;
    ``home``: the cylinder positions the pull-wire encoders are referenced to (the start pose, as the lab
    references them once); ``step_hook(t) -> bool``: called before each motion-control step, False skips
    that step (a controller-host timing fault); ``io_period``: the drivers' sampling period [s].
    """

    def __init__(self, spec, P: dict, io, home=None, prop_maps=None, io_period: float | None = None,
                 step_hook=None):
        if spec.controller not in CONTROLLERS:
            raise params.ParameterError(f"system.controller must be one of {', '.join(CONTROLLERS)}; "
                                        f"got {spec.controller!r}")
        self.spec, self.P, self.io = spec, P, io
        rates = P["control"]["rates"]
        self.dt = float(io_period or P["simulation"]["integration"]["io_period_s"])
        self.motion_dt = spec.motion_dt or rates["motion_s"]
        self.every = max(1, int(round(self.motion_dt / self.dt)))
        self.traj = trajectory_of(spec, P)
        self.duration = spec.duration_s or self.traj.duration
        self.n_periods = int(round(self.duration / self.dt))
        self.step_hook = step_hook
        if home is None:
            home = self.traj(0.0)
        for name, x in zip(("encoder.lift", "encoder.tilt"), home):
            io.encoders.set_reference(name, float(x))
        self.common = spec.supply == "common"
        self.dhpms = DHPMSController(P, common_supply=self.common)
        omega_min = P["control"]["position"]["omega_min_rad_s"] or lowest_natural_frequency(P)
        self.position = PositionController.from_params(P, omega_min=omega_min, ts=self.motion_dt)
        self.kind = spec.controller
        if CONTROLLERS[spec.controller]:
            self.valve_ctl = MBCController(P, CONTROLLERS[spec.controller], spec.supply, motion_dt=self.motion_dt)
        elif spec.controller == "emulated_prop":
            self.valve_ctl = EmulatedPropController(P, spec.supply)
        else:
            if prop_maps is None:
                from hil.calibration import velocity_maps
                prop_maps = velocity_maps(P)
            self.valve_ctl = ProportionalValveController.from_params(P, prop_maps, self.common)
        self.p_ref = np.full(2, P["mbc"]["pressure"]["supply_standby_Pa"])
        self.q_est = np.zeros(2)
        aa = math.pi / 4 * P["cylinders"]["common"]["bore_m"] ** 2
        self.areas = (aa, aa - math.pi / 4 * P["cylinders"]["common"]["rod_m"] ** 2)
        self.e_meas = {"E_PM": 0.0, "E_IN": np.zeros(2), "E_OUT": np.zeros(2)}
        self._vol_prev = None
        self.x_ref = np.array(self.traj(0.0), float)
        self.v_cst = np.zeros(2)
        self.modes_t = self.modes_a = (0, 0)
        self.hold = getattr(self.traj, "hold_before", 0.0)
        self.t_end_move = self.hold + getattr(self.traj, "period", self.duration)
        self.motion_steps = self.skipped_steps = 0
        self.out = None                                    # the valve controller's last output
        self.row = np.zeros(LOOP_WIDTH)
        self.shaft = (0.0, math.nan)                       # measured shaft speed and angle of the last period

    def mode_name(self, number: int) -> str:
        """The name of an actual-mode number (Table 3; the proportional controllers have no modes)."""
        variant = getattr(self.valve_ctl, "variant", None)
        if variant is None or not hasattr(variant, "name_of"):
            return "none"
        return variant.name_of(number)

    def period(self, k: int) -> np.ndarray:
        """Run I/O period ``k`` (t = k dt) on the sensor frame the drivers hold now; commands go to the
        drivers. Returns this period's record (``LOOP_SIGNALS`` order; reused: copy it to keep it)."""
        io, t, dt = self.io, k * self.dt, self.dt
        io.poll()
        p = io.pressures.read_array()
        x = io.encoders.positions()
        v = io.encoders.velocities()
        speed = io.torque_speed.speed()
        angle = io.torque_speed.angle()
        flows = io.flow.flows()
        volumes = io.flow.volumes()
        torque = io.torque_speed.torque()
        self.shaft = (speed, angle)
        p_line = p[0:2]
        pt = p[6]
        if self.kind != "proportional":
            meas = (ActuatorMeasurement(p_line[0], pt, p[2], p[3], v[0], x[0]),
                    ActuatorMeasurement(p_line[0] if self.common else p_line[1], pt, p[4], p[5], v[1], x[1]))
            self.valve_ctl.process(meas, t)
        if not math.isnan(angle):
            if self.dhpms.update(angle, speed, p_line, self.p_ref, self.q_est, pt):
                io.dhpms.set_windows(self.dhpms.cmd.mode, self.dhpms.cmd.on, self.dhpms.cmd.off)
        if k % self.every == 0:
            if self.step_hook is None or self.step_hook(t):
                self.x_ref = np.array(self.traj(t), float)
                self.v_cst = self.position.step(self.x_ref, x)
                self.modes_t, self.modes_a = self._valve_step(self.v_cst, self.x_ref, x, p, t)
                self.motion_steps += 1
            else:
                self.skipped_steps += 1
        e = self.e_meas                                   # measured energies (7.3) from the sensors at 1 ms
        e["E_PM"] += torque * speed * dt
        if self._vol_prev is not None:                    # counted volume: exact to one pulse count
            e["E_IN"] += p_line * (volumes - self._vol_prev)
        self._vol_prev = volumes
        force = np.array([p[2] * self.areas[0] - p[3] * self.areas[1], p[4] * self.areas[0] - p[5] * self.areas[1]])
        e["E_OUT"] += force * v * dt
        r, s = self.row, LOOP_SLICES
        r[s["x_ref"]], r[s["x"]], r[s["v"]], r[s["v_cst"]] = self.x_ref, x, v, self.v_cst
        r[s["pA"]] = (p[2], p[4])
        r[s["pB"]] = (p[3], p[5])
        r[s["p_line"]], r[s["p_ref"]], r[s["q_line"]] = p_line, self.p_ref, flows
        r[s["mode_t"]], r[s["mode_a"]] = self.modes_t, self.modes_a
        r[s["moving"]] = float(self.hold <= t <= self.t_end_move)
        return r

    def energy_measured(self) -> dict:
        e = self.e_meas
        return {"E_PM": e["E_PM"], "E_IN": float(e["E_IN"].sum()), "E_OUT": float(e["E_OUT"].sum())}

    def _valve_step(self, v_cst, x_ref, x, p, t):
        io = self.io
        if self.kind == "proportional":
            out = self.valve_ctl.step(v_cst, p_a=(p[2], p[4]), p_b=(p[3], p[5]))
            io.prop.set_all(out.spool)
            self.p_ref = out.pS_ref.copy()
            q = out.Q_est
            self.q_est = np.array([q.sum(), 0.0]) if self.common else q.copy()
            self.out = out
            return (0, 0), (0, 0)
        if self.kind == "emulated_prop":
            out = self.valve_ctl.step(x_ref, x, t)
        else:
            out = self.valve_ctl.step(v_cst, t)
        self.out = out
        on = np.zeros(L.N_DVS, dtype=bool)
        for a, name in enumerate(catalogue.ACTUATORS):
            for d, u in enumerate(out[name].states):
                for b in range(catalogue.BITS):
                    on[a * 24 + d * 6 + b] = bool((int(u) >> b) & 1)
        io.valves.set_all(on)
        self.p_ref = np.array(out.pS_ref_line, float)
        self.q_est = np.array(out.Q_est_line, float)
        modes = getattr(out["lift"], "mode_target", 0), getattr(out["tilt"], "mode_target", 0)
        actual = getattr(out["lift"], "mode_actual", 0), getattr(out["tilt"], "mode_actual", 0)
        return modes, actual


def log_of(rows: np.ndarray) -> dict:
    """Result.log from a (n, LOOP_WIDTH) record array: name -> (n, 2) arrays, 'moving' boolean."""
    log = {name: rows[:, LOOP_SLICES[name]] for name, _ in LOOP_SIGNALS if name != "moving"}
    log["moving"] = rows[:, LOOP_SLICES["moving"]][:, 0] > 0.5
    return log


def tracking(log: dict) -> dict:
    """RMS and max position error of each actuator while the reference moves [mm]."""
    err = log["x_ref"] - log["x"]
    moving = log["moving"]
    e = err[moving] if moving.any() else err
    return {"lift_rms_mm": float(np.sqrt(np.mean(e[:, 0] ** 2)) * 1e3),
            "tilt_rms_mm": float(np.sqrt(np.mean(e[:, 1] ** 2)) * 1e3),
            "lift_max_mm": float(np.abs(e[:, 0]).max() * 1e3), "tilt_max_mm": float(np.abs(e[:, 1]).max() * 1e3)}


def mode_times(log: dict, dt: float, name_of=None) -> dict:
    """Seconds spent in each actual mode, per actuator; ``name_of(number)`` names the mode (the MBC
    variant's numbering of Table 3), else the number is the key."""
    out = {}
    for a, name in enumerate(catalogue.ACTUATORS):
        m = log["mode_a"][:, a]
        out[name] = {(name_of(int(k)) if name_of else str(int(k))): float((m == k).sum() * dt)
                     for k in np.unique(m)}
    return out

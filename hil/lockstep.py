"""Closed loop in one process: plant + mock board + in-memory drivers + the thesis's controllers, lockstep.

Per 1 ms I/O period: poll the drivers; valve controller signal processing (5.3.1); DHPMS controller
(5.5) on the measured shaft angle and line pressures with the valve controller's references and flow
estimates; every motion-control step (20 ms): trajectory -> inverse kinematics -> upper-level position
control (5.1) -> valve controller (MBC 5.3, emulated proportional 6.1.5 or proportional 5.2) -> valve
commands; then the board advances the plant one period. The controllers see only the drivers.
Deterministic: the same spec and seed give bit-identical results.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from controllers.dhpms import DHPMSController
from controllers.emulated_prop import EmulatedPropController
from controllers.mbc.controller import ActuatorMeasurement, MBCController
from controllers.position import PositionController
from controllers.prop_valve import ProportionalValveController
from controllers.trajectory import Circle
from drivers.memory import InMemoryIO
from hil import params
from plant_rt import boom
from plant_rt import layout as L
from plant_rt.board import MockIOBoard
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard

CONTROLLERS = {"mbc_orig": "MBC_Orig", "mbc_two_act": "MBC_TwoActMod", "mbc_pres_tank": "MBC_PresTankMod",
               "emulated_prop": None, "proportional": None}
VALVES_OF = {"mbc_orig": "dvs", "mbc_two_act": "dvs", "mbc_pres_tank": "dvs", "emulated_prop": "dvs",
             "proportional": "proportional"}


@dataclass
class RunSpec:
    """One closed-loop run: the system and the reference."""

    controller: str = "mbc_orig"
    supply: str = "independent"
    load_kg: float = 100.0
    speed: str = "medium"
    direction: str = "cw"
    period_s: float | None = None
    hold_s: float = 1.0
    seed: int = 0
    motion_dt: float | None = None
    tank_gauge_Pa: float | None = None
    dhpms_losses: bool | None = None
    trajectory: object | None = None          # any callable t -> (x1_ref, x2_ref) with .duration
    duration_s: float | None = None

    @property
    def valves(self) -> str:
        return VALVES_OF[self.controller]


@dataclass
class Result:
    spec: RunSpec
    t: np.ndarray
    log: dict
    energy: dict
    energy_measured: dict
    losses: dict
    wall_s: float
    extra: dict = field(default_factory=dict)

    def tracking(self) -> dict:
        """RMS and max position error of each actuator while the reference moves [mm]."""
        err = self.log["x_ref"] - self.log["x"]
        moving = self.log["moving"]
        e = err[moving] if moving.any() else err
        return {"lift_rms_mm": float(np.sqrt(np.mean(e[:, 0] ** 2)) * 1e3),
                "tilt_rms_mm": float(np.sqrt(np.mean(e[:, 1] ** 2)) * 1e3),
                "lift_max_mm": float(np.abs(e[:, 0]).max() * 1e3), "tilt_max_mm": float(np.abs(e[:, 1]).max() * 1e3)}


class ClosedLoop:
    """Build and run one closed loop (see module doc)."""

    def __init__(self, spec: RunSpec, P: dict | None = None, prop_maps=None):
        if spec.controller not in CONTROLLERS:
            raise params.ParameterError(f"system.controller must be one of {', '.join(CONTROLLERS)}; "
                                        f"got {spec.controller!r}")
        self.spec = spec
        self.P = P = P if P is not None else params.load()
        rates = P["control"]["rates"]
        self.motion_dt = spec.motion_dt or rates["motion_s"]
        self.traj = spec.trajectory or Circle.from_params(P, spec.speed, spec.direction, spec.period_s,
                                                          spec.hold_s, spec.hold_s)
        self.duration = spec.duration_s or self.traj.duration
        x0 = self.traj(0.0)
        comp = P["mbc"]["emulated_prop"]["compensator_dp_Pa"] if spec.controller == "emulated_prop" else 0.0
        g = boom.geometry_vector(P)
        q0 = boom.joints_from_cylinders(g, x0[0], x0[1])
        tip0 = boom.tip_position(g, *q0)
        self.plant = Plant(PlantConfig(valves=spec.valves, supply=spec.supply, load_kg=spec.load_kg,
                                       tank_gauge_Pa=spec.tank_gauge_Pa, dhpms_losses=spec.dhpms_losses,
                                       tip_m=tip0, dvs_compensator_dp_Pa=comp), P)
        self.board = MockIOBoard(self.plant, SensorBoard(P, spec.seed))
        self.io = InMemoryIO(self.board)
        # homing: the pull-wire encoders are referenced at the start pose (the lab references them once)
        xs = self.plant.cylinders()["x"]
        for name, x in zip(("encoder.lift", "encoder.tilt"), xs):
            self.io.encoders.set_reference(name, float(x))
        common = spec.supply == "common"
        self.common = common
        self.dhpms = DHPMSController(P, common_supply=common)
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
            self.valve_ctl = ProportionalValveController.from_params(P, prop_maps, common)
        self.p_ref = np.full(2, P["mbc"]["pressure"]["supply_standby_Pa"])
        self.q_est = np.zeros(2)
        aa = math.pi / 4 * P["cylinders"]["common"]["bore_m"] ** 2
        self.areas = (aa, aa - math.pi / 4 * P["cylinders"]["common"]["rod_m"] ** 2)

    # ------------------------------------------------------------------ one run
    def run(self, progress=None) -> Result:
        spec, io, plant = self.spec, self.io, self.plant
        n = int(round(self.duration / plant.io_period))
        every = max(1, int(round(self.motion_dt / plant.io_period)))
        rec = {k: np.zeros((n, 2)) for k in ("x_ref", "x", "v", "v_cst", "pA", "pB", "p_line", "p_ref", "q_line",
                                             "mode_t", "mode_a")}
        rec["moving"] = np.zeros(n, dtype=bool)
        e_meas = {"E_PM": 0.0, "E_IN": np.zeros(2), "E_OUT": np.zeros(2)}
        vol_prev = None
        x_ref = np.array(self.traj(0.0))
        v_cst = np.zeros(2)
        modes_t = modes_a = (0, 0)
        wall = time.perf_counter()
        dt = plant.io_period
        hold = getattr(self.traj, "hold_before", 0.0)
        t_end_move = hold + getattr(self.traj, "period", self.duration)
        for k in range(n):
            t = k * dt
            io.poll()
            p = io.pressures.read_array()
            x = io.encoders.positions()
            v = io.encoders.velocities()
            speed = io.torque_speed.speed()
            angle = io.torque_speed.angle()
            flows = io.flow.flows()
            volumes = io.flow.volumes()
            torque = io.torque_speed.torque()
            p_line = p[0:2]
            pt = p[6]
            if self.kind != "proportional":
                meas = (ActuatorMeasurement(p_line[0], pt, p[2], p[3], v[0], x[0]),
                        ActuatorMeasurement(p_line[0] if self.common else p_line[1], pt, p[4], p[5], v[1], x[1]))
                self.valve_ctl.process(meas, t)
            if not math.isnan(angle):
                if self.dhpms.update(angle, speed, p_line, self.p_ref, self.q_est, pt):
                    io.dhpms.set_windows(self.dhpms.cmd.mode, self.dhpms.cmd.on, self.dhpms.cmd.off)
            if k % every == 0:
                x_ref = np.array(self.traj(t))
                v_cst = self.position.step(x_ref, x)
                modes_t, modes_a = self._valve_step(v_cst, x_ref, x, p, t)
            # measured energies (7.3) from the sensors at 1 ms
            e_meas["E_PM"] += torque * speed * dt
            if vol_prev is not None:                     # counted volume: exact to one pulse count
                e_meas["E_IN"] += p_line * (volumes - vol_prev)
            vol_prev = volumes
            force = np.array([p[2] * self.areas[0] - p[3] * self.areas[1], p[4] * self.areas[0] - p[5] * self.areas[1]])
            e_meas["E_OUT"] += force * v * dt
            self.board.step()
            rec["x_ref"][k], rec["x"][k], rec["v"][k], rec["v_cst"][k] = x_ref, x, v, v_cst
            rec["pA"][k] = (p[2], p[4])
            rec["pB"][k] = (p[3], p[5])
            rec["p_line"][k], rec["p_ref"][k], rec["q_line"][k] = p_line, self.p_ref, flows
            rec["mode_t"][k], rec["mode_a"][k] = modes_t, modes_a
            rec["moving"][k] = hold <= t <= t_end_move
            if progress is not None and k % 500 == 0:
                progress(t, self.duration)
        wall = time.perf_counter() - wall
        e = plant.energy()
        energy = {"E_PM": e["E_PM"], "E_IN": float(e["E_IN"].sum()), "E_OUT": float(e["E_OUT"].sum()),
                  "E_IN_lines": e["E_IN"].tolist(), "E_OUT_cylinders": e["E_OUT"].tolist()}
        em = {"E_PM": e_meas["E_PM"], "E_IN": float(e_meas["E_IN"].sum()), "E_OUT": float(e_meas["E_OUT"].sum())}
        return Result(spec, np.arange(n) * dt, rec, energy, em, e["losses"], wall,
                      {"cavitation_s": plant.s[L.S_CAV:L.S_CAV + 4].tolist()})

    def _valve_step(self, v_cst, x_ref, x, p, t):
        io = self.io
        if self.kind == "proportional":
            out = self.valve_ctl.step(v_cst, p_a=(p[2], p[4]), p_b=(p[3], p[5]))
            io.prop.set_all(out.spool)
            self.p_ref = out.pS_ref.copy()
            q = out.Q_est
            self.q_est = np.array([q.sum(), 0.0]) if self.common else q.copy()
            return (0, 0), (0, 0)
        if self.kind == "emulated_prop":
            out = self.valve_ctl.step(x_ref, x, t)
        else:
            out = self.valve_ctl.step(v_cst, t)
        on = np.zeros(L.N_DVS, dtype=bool)
        for a, name in enumerate(L.ACTUATORS):
            states = out[name].states
            for d, u in enumerate(states):
                for b in range(L.N_BITS):
                    on[a * 24 + d * 6 + b] = bool((int(u) >> b) & 1)
        io.valves.set_all(on)
        self.p_ref = np.array(out.pS_ref_line, float)
        self.q_est = np.array(out.Q_est_line, float)
        modes = getattr(out["lift"], "mode_target", 0), getattr(out["tilt"], "mode_target", 0)
        actual = getattr(out["lift"], "mode_actual", 0), getattr(out["tilt"], "mode_actual", 0)
        return modes, actual


def lowest_natural_frequency(P: dict, m_load: float = 200.0) -> float:
    """Lowest natural frequency [rad/s] of the boom with 200 kg over the circle and the test points
    (the controller design point of 5.1, from the eq. 10 linearised model)."""
    g = boom.geometry_vector(P)
    pts = list(boom.circle_points(P, 36)) + [P["boom"]["test_points"]["high_frequency_m"],
                                               P["boom"]["test_points"]["low_frequency_m"]]
    return min(float(boom.natural_frequencies(P, *boom.tip_inverse(g, float(x), float(y)), m_load)[0])
               for x, y in pts)


LOOP_FIELDS = {name: "f8[2]" for name in ("x_ref", "x", "v", "v_cst", "pA", "pB", "p_line", "p_ref", "q_line",
                                          "mode_t", "mode_a")}


def summary(result: Result) -> dict:
    """The run's figures (energies, losses, tracking, modes, pressures, cavitation, timing, scenario)."""
    r = result
    dt = float(r.t[1] - r.t[0]) if len(r.t) > 1 else 0.0
    modes = {}
    for a, name in enumerate(L.ACTUATORS):
        m = r.log["mode_a"][:, a]
        modes[name] = {str(int(k)): float((m == k).sum() * dt) for k in np.unique(m)}
    p_ch = np.concatenate([r.log["pA"], r.log["pB"]], axis=1)
    cav = r.extra["cavitation_s"]
    sim_s = float(len(r.t) * dt)
    return {
        "energy_kJ": {k: r.energy[k] / 1e3 for k in ("E_PM", "E_IN", "E_OUT")},
        "energy_measured_kJ": {k: r.energy_measured[k] / 1e3 for k in ("E_PM", "E_IN", "E_OUT")},
        "losses_kJ": {k: v / 1e3 for k, v in r.losses.items()},
        "tracking": r.tracking(),
        "modes": modes,
        "pressure_MPa": {"max": float(max(p_ch.max(), r.log["p_line"].max()) / 1e6), "min_chamber": float(p_ch.min() / 1e6)},
        "cavitation_s": {"lift": cav[0] + cav[1], "tilt": cav[2] + cav[3]},
        "timing": {"mode": "lockstep-in-process", "sim_s": sim_s, "wall_s": r.wall_s, "rtf": sim_s / r.wall_s},
        "scenario": {k: v for k, v in vars(r.spec).items() if k != "trajectory"},
    }


def write_recording(result: Result, path) -> None:
    """Write a finished run to MCAP: the 1 kHz loop signals as one packed channel '/loop' (sample time =
    log time: lockstep runs are recorded in simulated time), the summary on '/summary' and the scenario as
    metadata."""
    from recordings.writer import Recorder

    s = summary(result)
    with Recorder(path, epoch="sim") as rec:
        rec.metadata("scenario", {k: str(v) for k, v in s["scenario"].items()})
        h = rec.channel("/loop", fields=LOOP_FIELDS, kind="packed",
                        description="closed-loop signals per I/O period: references, measurements, modes")
        names = list(LOOP_FIELDS)
        for k, t in enumerate(result.t):
            t_ns = int(round(t * 1e9))
            rec.write(h, t_ns, np.concatenate([result.log[n][k] for n in names]), log_time_ns=t_ns)
        end = int(round(s["timing"]["sim_s"] * 1e9))
        hs = rec.channel("/summary", json_schema={"type": "object"}, kind="json")
        rec.write(hs, end, s, log_time_ns=end)
        rec.event("run_end", end, log_time_ns=end, message="lockstep run finished")

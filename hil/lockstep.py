"""Closed loop in one process: plant + mock board + in-memory drivers + the controller stack, lockstep.

Per 1 ms I/O period the controller stack (``hil.stack``: the controller under test behind the drivers, then
the bench's meter) runs on the board's latest sensor frame, then the board advances the plant one period. The
controllers see only the drivers. Deterministic: the same spec and seed give bit-identical results. Plant,
board, sensor and controller-timing faults (``faults=``, ``machine.faults.Fault``s) act as in ``hil run``; bus
faults need the bench bus. The same stack runs in the controller process of ``hil run`` with the CAN backend
instead (``hil.run``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from controllers import registry
from controllers.thesis import lowest_natural_frequency
from drivers.base import BoardIO
from drivers.memory import MemoryLink
from hil import meter
from hil.stack import ControllerStack, trajectory_of
from machine import boom, params
from machine import layout as L
from machine.faults import FaultError, TimingFaults
from plant_rt.board import MockIOBoard
from plant_rt.faults import FaultInjector
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard
from recordings import channels as C
from recordings.writer import Recorder

__all__ = ["RunSpec", "Result", "ClosedLoop", "lowest_natural_frequency", "summary",
           "write_recording", "build_plant"]


@dataclass
class RunSpec:
    """One closed-loop run: the system and the reference. ``controller``: a name of ``controllers.registry``
    (a registered name, package.module:Name or fmu:PATH), ``controller_params`` its [controller] table."""

    controller: str = "mbc_orig"
    controller_params: dict = field(default_factory=dict)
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
    command_delay_periods: int = 0            # 1: commands act one I/O period after their sample (latched)

    @property
    def entry(self) -> registry.Entry:
        return registry.resolve(self.controller)

    @property
    def valves(self) -> str:
        """The valves the controller drives (its declaration)."""
        entry = self.entry
        return entry.valves(entry.params(self.controller_params))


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
        return meter.tracking(self.log)


def build_plant(spec: RunSpec, P: dict, x0) -> Plant:
    """The plant of a run, at the start pose of cylinder positions ``x0`` (the trajectory's start)."""
    comp = P["mbc"]["emulated_prop"]["compensator_dp_Pa"] if spec.entry.dvs_compensator() else 0.0
    g = boom.geometry_vector(P)
    q0 = boom.joints_from_cylinders(g, x0[0], x0[1])
    tip0 = boom.tip_position(g, *q0)
    return Plant(PlantConfig(valves=spec.valves, supply=spec.supply, load_kg=spec.load_kg,
                             tank_gauge_Pa=spec.tank_gauge_Pa, dhpms_losses=spec.dhpms_losses,
                             tip_m=tip0, dvs_compensator_dp_Pa=comp), P)


class ClosedLoop:
    """Build and run one closed loop (see module doc)."""

    def __init__(self, spec: RunSpec, P: dict | None = None, prop_maps=None, faults=(), sensors: bool = False):
        self.spec = spec
        self.P = P = P if P is not None else params.load()
        x0 = trajectory_of(spec, P)(0.0)
        self.plant = build_plant(spec, P, x0)
        self.board = MockIOBoard(self.plant, SensorBoard(P, spec.seed))
        self.board.latch_outputs = spec.command_delay_periods == 1
        self.io = BoardIO(MemoryLink(self.board))
        self.faults = list(faults)
        self.injector = self.timing = None
        self.fault_events: list = []
        if self.faults:
            bus = [str(f) for f in self.faults if f.where == "bus"]
            if bus:
                raise FaultError(f"bus faults need the bench bus (hil run): {', '.join(bus)}")
            self.injector = FaultInjector(self.faults, self.plant, self.board, seed=spec.seed)
            self.timing = TimingFaults(self.faults, spec.seed, loop="motion")
        hook = (lambda t: not self.timing.skip_step(t)) if self.timing is not None and self.timing.faults else None
        self.channels: dict[str, dict] = {}
        self.stack = ControllerStack(spec, P, self.io, home=x0, prop_maps=prop_maps,
                                     io_period=self.plant.io_period, step_hook=hook, declare=self._declare)
        self.traj, self.duration = self.stack.traj, self.stack.duration
        self.motion_dt = self.stack.ctx.motion_dt_s
        self.identity = registry.identity(self.stack.entry, self.stack.ctx.params)
        if sensors:                                         # '/sensors' of every period, for write_recording
            self.stack.meter.sensors = meter.SensorFrame(self.io)

    def _declare(self, topic: str, fields: dict, units: dict, description: str):
        """A controller's own channel, kept in memory for ``write_recording``: (t_ns, values) per write."""
        ch = self.channels[topic] = {"fields": fields, "units": units, "description": description, "messages": []}
        return lambda t_ns, values: ch["messages"].append((t_ns, values if isinstance(values, dict) else
                                                           np.array(values, float)))

    @property
    def valve_ctl(self):
        """The thesis controller's valve controller (benchmarks/controller_speed.py times it)."""
        return self.stack.controller.valve_ctl

    # ------------------------------------------------------------------ one run
    def run(self, progress=None, after_step=None) -> Result:
        """The whole run; ``progress(t, total)`` every 0.5 s simulated; ``after_step()`` after every period's
        plant step, before the board latches the controllers' outputs (measurements on the plant's state)."""
        stack, plant, board = self.stack, self.plant, self.board
        n = stack.n_periods
        rows = np.zeros((n, meter.LOOP_WIDTH))
        wall = time.perf_counter()
        inj, timing, events = self.injector, self.timing, self.fault_events
        frame = stack.meter.sensors
        frames: list[bytes] = []
        for k in range(n):
            rows[k] = stack.period(k)
            if frame is not None:
                frames.append(frame.message())
            if inj is not None:
                events += inj.before_period()
                events += timing.take_events()
            board.step()
            if after_step is not None:
                after_step()
            board.commit()
            if progress is not None and k % 500 == 0:
                progress(k * plant.io_period, self.duration)
        wall = time.perf_counter() - wall
        stack.close()
        e = plant.energy()
        energy = {"E_PM": e["E_PM"], "E_IN": float(e["E_IN"].sum()), "E_OUT": float(e["E_OUT"].sum()),
                  "E_IN_lines": e["E_IN"].tolist(), "E_OUT_cylinders": e["E_OUT"].tolist()}
        return Result(self.spec, np.arange(n) * plant.io_period, meter.log_of(rows), energy,
                      stack.meter.energy(), e["losses"], wall,
                      {"cavitation_s": plant.s[L.S_CAV:L.S_CAV + 4].tolist(),
                       "mode_name": stack.controller.mode_name,
                       "fault_events": list(events), "controller": self.identity,
                       "channels": self.channels, "counts": stack.counts(), "sensors": frames})


def summary(result: Result) -> dict:
    """The run's figures (energies, losses, tracking, modes, pressures, cavitation, timing, scenario)."""
    r = result
    dt = float(r.t[1] - r.t[0]) if len(r.t) > 1 else 0.0
    modes = meter.mode_times(r.log, dt, r.extra.get("mode_name"))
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
        "controller": r.extra.get("controller"),
        "scenario": {k: v for k, v in vars(r.spec).items() if k != "trajectory"},
    }


def write_recording(result: Result, path) -> None:
    """Write a finished run to MCAP: the 1 kHz loop signals as one packed channel '/loop' (sample time =
    log time: lockstep runs are recorded in simulated time), the drivers' measured frames on '/sensors' (a
    ``ClosedLoop(sensors=True)`` run), the controller's own channels ('/controller/<name>/...'), the summary on
    '/summary', the run's start and end, its mode switches and fault events on '/events' (and '/log'), the
    scenario and the controller's identity as metadata."""

    s = summary(result)
    log = result.log
    rows = np.concatenate([log[n] if n != "moving" else log[n][:, None].astype(float)
                           for n, _ in meter.LOOP_SIGNALS], axis=1)
    with Recorder(path, epoch="sim") as rec:
        rec.metadata("scenario", {k: str(v) for k, v in s["scenario"].items()})
        if s["controller"]:
            rec.metadata("controller", s["controller"])
        rec.event("run_start", 0, log_time_ns=0, source="bench", message="lockstep run in process")
        h = C.STANDARD[C.LOOP].declare(rec)
        for k, t in enumerate(result.t):
            t_ns = int(round(t * 1e9))
            rec.write(h, t_ns, rows[k], log_time_ns=t_ns)
        frames = result.extra.get("sensors") or []
        if frames:
            hs = C.STANDARD[C.SENSORS].declare(rec)
            for t, data in zip(result.t, frames):
                t_ns = int(round(t * 1e9))
                rec.write_raw(hs, t_ns, data, log_time_ns=t_ns)
        for t_ns, kind, fields in _events_of(result):
            rec.event(kind, t_ns, log_time_ns=t_ns, **fields)
        for topic, ch in result.extra.get("channels", {}).items():
            hc = rec.channel(topic, ch["fields"], kind="packed", units=ch["units"] or None,
                             description=ch["description"] or None)
            for t_ns, values in ch["messages"]:
                rec.write(hc, t_ns, values, log_time_ns=t_ns)
        end = int(round(s["timing"]["sim_s"] * 1e9))
        hs = rec.channel("/summary", json_schema={"type": "object"}, kind="json")
        rec.write(hs, end, s, log_time_ns=end)
        rec.event("run_end", end, log_time_ns=end, source="bench", message="lockstep run finished")


def _events_of(result: Result) -> list[tuple[int, str, dict]]:
    """The run's mode switches (actual and target modes of each actuator, Table 3 names) and fault events, in
    time order: (t_ns, kind, fields)."""
    out = []
    name_of = result.extra.get("mode_name") or str
    t = result.t
    for kind, key in (("mode_switch", "mode_a"), ("mode_target", "mode_t")):
        m = result.log[key]
        for a, act in enumerate(("lift", "tilt")):
            for k in np.flatnonzero(m[1:, a] != m[:-1, a]) + 1:
                fields = {"t_s": float(t[k]), "source": "controller", "actuator": act,
                          "from": name_of(int(m[k - 1, a])), "to": name_of(int(m[k, a]))}
                if kind == "mode_switch":
                    fields["target"] = name_of(int(result.log["mode_t"][k, a]))
                out.append((int(round(t[k] * 1e9)), kind, fields))
    for ev in result.extra.get("fault_events", []):
        out.append((int(round(ev.t * 1e9)), ev.event_kind, {"t_s": ev.t, "source": "plant", **ev.fields()}))
    out.sort(key=lambda e: e[0])
    return out

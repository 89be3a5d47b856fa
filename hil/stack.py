"""The loop body of every runner: poll the drivers, the controller under test's period, the bench's measuring.

One object, the same in every runner (in-process lockstep, the controller process of ``hil run``, ``hil
rerun``): it sees a ``drivers.base.BoardIO`` and nothing else (on a MemoryLink to a board in this process,
a CanLink on the bench bus, a ReplayLink on a recording). The bench's set-up: the scenario's reference, the
encoders referenced at the start pose, the controller the scenario names (``controllers.registry``) built
with its ``controllers.base.Context``. Per 1 ms I/O period (``period(k)``): the controller's
``period(k)`` (``command(k)``: what makes the period's commands; the drivers it reads take the frame), then,
once they are sent, ``io.poll()`` (every other driver takes it), the controller's ``after_send(k)`` and the
meter's ``period(k)`` (``hil.meter``: energies, the '/loop' record) on the same sensor frame
(``measure(k)``).
"""

from __future__ import annotations

from controllers import registry
from controllers.base import Context, ControllerError, Reference
from controllers.trajectory import Circle
from hil.valve_maps import velocity_maps
from hil.meter import Meter
from recordings.schemas import PackedLayout, SchemaError


def trajectory_of(spec, P: dict):
    """The spec's reference (its own trajectory, else the thesis's circle of 7.3)."""
    return spec.trajectory or Circle.from_params(P, spec.speed, spec.direction, spec.period_s, spec.hold_s,
                                                 spec.hold_s)


class ControllerStack:
    """The controller under test and the bench's meter on one ``BoardIO``.

    ``spec``: a ``hil.lockstep.RunSpec`` (controller and its parameters, supply, motion rate, trajectory);
    ``io``: the drivers; ``home``: the cylinder positions the pull-wire encoders are referenced to (the start
    pose, as the lab references them once; None: the reference's start); ``prop_maps``: the proportional
    valves' velocity maps (None: ``hil.valve_maps.velocity_maps`` when a controller asks); ``step_hook(t) ->
    bool``: asked before each of the controller's slower control steps, False skips it (a controller-host
    timing fault); ``io_period``: the drivers' sampling period [s]; ``declare(topic, fields, units,
    description) -> send(t_ns, values)``: how the run records a controller's own channel (None: not
    recorded); ``threaded``: the controller's slower tasks (``controllers.base.SlowTask``) run in a worker
    beside the periods (realtime), else inline, each result applied at its fixed period; ``worker``: that
    worker, a "process" (forked by ``ctx.start_tasks()``) or a "thread"; ``step_delay(t) -> s``: how late
    a slower step starts (realtime timing faults), waited in the worker. ``controller`` and ``meter`` are the two halves, ``entry`` the registry's entry.
    """

    def __init__(self, spec, P: dict, io, home=None, prop_maps=None, io_period: float | None = None,
                 step_hook=None, declare=None, threaded: bool = False, worker: str = "process",
                 step_delay=None):
        self.io = io
        self.dt = float(io_period or P["simulation"]["integration"]["io_period_s"])
        self.traj = trajectory_of(spec, P)
        self.duration = spec.duration_s or self.traj.duration
        self.n_periods = int(round(self.duration / self.dt))
        if home is None:
            home = self.traj(0.0)
        for name, x in zip(("encoder.lift", "encoder.tilt"), home):
            io.encoders.set_reference(name, float(x))
        self.entry = registry.resolve(spec.controller)
        self._declare = declare
        self._t_ns = 0
        self.ctx = Context(name=spec.controller, io=io, params=self.entry.params(spec.controller_params),
                           dt_s=self.dt, reference=Reference(self.traj), machine=P, supply=spec.supply,
                           motion_dt_s=spec.motion_dt or P["control"]["rates"]["motion_s"],
                           duration_s=self.duration, slug=self.entry.slug,
                           declare=self._channel if declare is not None else None, step_hook=step_hook,
                           threaded=threaded, worker=worker, step_delay=step_delay, maps=lambda: prop_maps if prop_maps is not None else velocity_maps(P))
        self.controller = self.entry.load()(self.ctx)
        hold = getattr(self.traj, "hold_before", 0.0)
        self.meter = Meter(io, P, self.dt, (hold, hold + getattr(self.traj, "period", self.duration)),
                           self.ctx.reference)
        self.row = self.meter.row                          # the record before the first period: zeros

    def _channel(self, topic: str, fields: dict, units: dict, description: str):
        try:
            PackedLayout("ControllerChannel", fields)
        except SchemaError as e:
            raise ControllerError(f"controller {self.ctx.name}: channel {topic}: {e}") from None
        unknown = sorted(set(units) - set(fields))
        if unknown:
            raise ControllerError(f"controller {self.ctx.name}: channel {topic}: units of unknown fields {unknown}")
        send = self._declare(topic, fields, units, description)
        return lambda values: send(self._t_ns, values)

    def period(self, k: int):
        """Run I/O period ``k`` (t = k dt) on the sensor frame the drivers hold now: ``command(k)``, then
        ``measure(k)``. Returns this period's record (``hil.meter.LOOP_SIGNALS`` order; reused: copy it to
        keep it)."""
        self.command(k)
        return self.measure(k)

    def command(self, k: int) -> None:
        """The part of period ``k`` that makes its commands: the controller's ``period(k)`` (every getter it
        calls takes the frame first); a runner whose link queues the commands sends them after it."""
        self._t_ns = int(round(k * self.dt * 1e9))
        self.controller.period(k)

    def measure(self, k: int):
        """The rest of period ``k``, on the same sensor frame once its commands are sent: every driver takes
        the frame (those ``period(k)`` did not read: their estimators see every frame), the controller's
        ``after_send(k)``, the meter; the period's record."""
        self.io.poll()
        self.controller.after_send(k)
        return self.meter.period(k, self.controller)

    def counts(self) -> dict[str, int]:
        """The run's counters: the bench's control steps taken and skipped, and the controller's own."""
        return {**self.ctx.steps, **self.controller.counts()}

    def close(self) -> None:
        try:
            self.controller.close()
        finally:
            self.ctx.close_tasks()

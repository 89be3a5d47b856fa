"""The loop body of every runner: poll the drivers, the controller under test's period, the bench's measuring.

One object, the same in every runner (in-process lockstep, the controller process of ``hil run``, ``hil
rerun``): it sees a ``drivers.base.BoardIO`` and nothing else (on a MemoryLink to a board in this process,
a CanLink on the bench bus, a ReplayLink on a recording). The bench's set-up: the scenario's reference, the encoders
referenced at the start pose, the proportional valves' maps measured on the machine. Per 1 ms I/O period
(``period(k)``): ``io.poll()``, the controller's ``period(k)`` (``controllers.thesis.ThesisController``
behind ``controllers.base.Controller``), the meter's ``period(k)`` (``hil.meter``: energies, the '/loop'
record) on the same sensor frame.
"""

from __future__ import annotations

from controllers.thesis import VALVES_OF, ThesisController
from controllers.trajectory import Circle
from hil.calibration import velocity_maps
from hil.meter import Meter


def trajectory_of(spec, P: dict):
    """The spec's reference (its own trajectory, else the thesis's circle of 7.3)."""
    return spec.trajectory or Circle.from_params(P, spec.speed, spec.direction, spec.period_s, spec.hold_s,
                                                 spec.hold_s)


class ControllerStack:
    """The controller under test and the bench's meter on one ``BoardIO``.

    ``spec``: a ``hil.lockstep.RunSpec`` (controller, supply, motion rate, trajectory); ``io``: the drivers;
    ``home``: the cylinder positions the pull-wire encoders are referenced to (the start pose, as the lab
    references them once; None: the reference's start); ``prop_maps``: the proportional valves' velocity maps
    (None: ``hil.calibration.velocity_maps``); ``step_hook(t) -> bool``: called before each motion-control
    step, False skips that step (a controller-host timing fault); ``io_period``: the drivers' sampling
    period [s]. ``controller`` and ``meter`` are the two halves.
    """

    def __init__(self, spec, P: dict, io, home=None, prop_maps=None, io_period: float | None = None,
                 step_hook=None):
        self.io = io
        self.dt = float(io_period or P["simulation"]["integration"]["io_period_s"])
        self.traj = trajectory_of(spec, P)
        self.duration = spec.duration_s or self.traj.duration
        self.n_periods = int(round(self.duration / self.dt))
        if home is None:
            home = self.traj(0.0)
        for name, x in zip(("encoder.lift", "encoder.tilt"), home):
            io.encoders.set_reference(name, float(x))
        if prop_maps is None and VALVES_OF.get(spec.controller) == "proportional":
            prop_maps = velocity_maps(P)
        self.controller = ThesisController(io, P, spec.controller, spec.supply, self.traj, self.dt,
                                           motion_dt=spec.motion_dt, prop_maps=prop_maps, step_hook=step_hook)
        hold = getattr(self.traj, "hold_before", 0.0)
        self.meter = Meter(io, P, self.dt, (hold, hold + getattr(self.traj, "period", self.duration)))
        self.row = self.meter.row                          # the record before the first period: zeros

    def period(self, k: int):
        """Run I/O period ``k`` (t = k dt) on the sensor frame the drivers hold now; the controller's commands
        go to the drivers. Returns this period's record (``hil.meter.LOOP_SIGNALS`` order; reused: copy it
        to keep it)."""
        self.io.poll()
        self.controller.period(k)
        return self.meter.period(k, self.controller)

    def close(self) -> None:
        self.controller.close()

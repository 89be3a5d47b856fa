"""The controller under test, as the bench sees it: the plug-in API (docs/controllers.md).

A controller is a ``Controller`` built by the bench with one ``Context``: ``io`` (the run's
``drivers.base.BoardIO``, duck-typed: a controller imports no driver; its only way to the machine),
``params`` (the scenario's ``[controller]`` table, checked against the controller's ``params_schema``),
``dt_s`` (the I/O period), ``reference`` (the scenario's trajectory: positions and velocities of both
actuators), ``machine`` (the parameter dict), ``supply``, and the bench's services: ``channel`` (the
controller's own recorded signals, '/controller/<name>/<channel>'), ``take_step`` (the bench's say on each
slower control step: controller-timing faults act there), ``slow_task`` (a slower task beside the I/O period,
``SlowTask``), ``supply_manager`` (the thesis's DHPMS controller, 5.5, as a component) and ``velocity_maps``
(the proportional valves' maps the bench measures on the machine).

Per I/O period the bench calls ``period(k)`` (t = k dt_s; every driver getter takes the period's sensor
frame), sends its commands, then polls the other drivers, calls ``after_send(k)`` and measures on the same
frame (``hil.meter``); ``close()`` at the end. The bench owns the timing of these calls. For the bench's
'/loop' record a controller reports a few signals, attributes held between its updates (defaults:
none reported); ``mode_name``, ``records`` and ``counts`` add what the bench's records and result show of it.
"""

from __future__ import annotations

import math
import queue
import re
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import numpy as np

from controllers.dhpms import DHPMSController
from controllers.slow_worker import WorkerProcess
from machine import params as machine_params

VALVES = ("dvs", "proportional")
CHANNEL_NAME = re.compile(r"[A-Za-z][A-Za-z0-9_]*")


class ControllerError(machine_params.ParameterError):
    """A controller that cannot be found, built or given its parameters; the message names what (exit 2),
    ``field`` the parameter it is about (None: the controller itself)."""

    def __init__(self, message: str, field: str | None = None):
        super().__init__(message)
        self.field = field


# ---------------------------------------------------------------------------------------------- parameters
@dataclass(frozen=True)
class Param:
    """One parameter of a controller's ``params_schema``: its kind, default, allowed values, unit and doc.

    ``kind``: 'number' (with ``lo`` / ``hi``, ``lo_open``: > lo), 'integer' (>= ``lo``), 'bool', 'text',
    'choice' (one of ``choices``) or 'table' (any TOML table, e.g. a port map). ``default`` None: required.
    """

    kind: str = "number"
    default: Any = None
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple = ()
    unit: str = ""
    doc: str = ""

    def what(self) -> str:
        """What the parameter must be, as the error message says it."""
        if self.kind == "number":
            if self.lo is not None and self.hi is not None:
                return f"a number {'>' if self.lo_open else '>='} {self.lo:g} and <= {self.hi:g}"
            if self.lo is not None:
                return f"a number {'>' if self.lo_open else '>='} {self.lo:g}"
            return f"a number <= {self.hi:g}" if self.hi is not None else "a number"
        if self.kind == "integer":
            return f"an integer >= {self.lo:g}" if self.lo is not None else "an integer"
        return {"bool": "true or false", "text": "a string", "table": "a table",
                "choice": f"one of {', '.join(map(str, self.choices))}"}[self.kind]

    def check(self, v: Any) -> Any:
        """The value, normalised; ValueError('must be ..., got ...') when it is not allowed."""
        k = self.kind
        number = isinstance(v, (int, float)) and not isinstance(v, bool)
        if k == "number":
            ok = number and math.isfinite(v) and (self.lo is None or (v > self.lo if self.lo_open else v >= self.lo))
            ok = ok and (self.hi is None or v <= self.hi)
            v = float(v) if ok else v
        elif k == "integer":
            ok = isinstance(v, int) and not isinstance(v, bool) and (self.lo is None or v >= self.lo)
        elif k == "bool":
            ok = isinstance(v, bool)
        elif k == "text":
            ok = isinstance(v, str)
        elif k == "choice":
            ok = v in self.choices
        elif k == "table":
            ok = isinstance(v, dict)
        else:
            raise ValueError(f"unknown parameter kind {k!r}; kinds: number, integer, bool, text, choice, table")
        if not ok:
            extra = machine_params.did_you_mean(v, self.choices) if k == "choice" else ""
            raise ValueError(f"must be {self.what()}, got {v!r}{extra}")
        return v


def check_params(schema: Mapping[str, Param] | None, given: Mapping[str, Any], prefix: str = "controller.",
                 owner: str = "the controller") -> dict:
    """The parameters a controller (``owner``) is built with: ``given`` checked against ``schema`` with the
    defaults filled in (a schema of None takes any table unchecked). ControllerError names the field."""
    if schema is None:
        return dict(given)
    out = {}
    for name, value in given.items():
        if name not in schema:
            known = ", ".join(schema) or "none"
            raise ControllerError(f"{prefix}{name}: unknown parameter of {owner}; its parameters: {known}"
                                  f"{machine_params.did_you_mean(name, schema)}", name)
        try:
            out[name] = schema[name].check(value)
        except ValueError as e:
            raise ControllerError(f"{prefix}{name}: {e}", name) from None
    for name, p in schema.items():
        if name not in out:
            if p.default is None:
                raise ControllerError(f"{prefix}{name}: missing; must be {p.what()}")
            out[name] = p.default
    return out


# ---------------------------------------------------------------------------------------------- reference
class Reference:
    """The scenario's reference: ``ref(t) -> (x, v)``, cylinder positions [m] and velocities [m/s] of lift and
    tilt (arrays of 2). The velocity is the central difference over +-``h`` s (a step's is one spike)."""

    def __init__(self, trajectory: Callable[[float], tuple[float, float]], h: float = 5e-4):
        self.trajectory, self.h = trajectory, h
        self.duration = float(getattr(trajectory, "duration", math.inf))

    def position(self, t: float) -> np.ndarray:
        return np.array(self.trajectory(t), float)

    def velocity(self, t: float) -> np.ndarray:
        return (self.position(t + self.h) - self.position(t - self.h)) / (2.0 * self.h)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.position(t), self.velocity(t)


# ---------------------------------------------------------------------------------------------- services
class SupplyManager:
    """The thesis's DHPMS controller (5.5) as a component: per I/O period ``period(p_ref, q_est)`` with the
    supply line pressure references [Pa] and the actuators' flow estimates [m^3/s] (its feedforward) of
    lines A and B; it reads the shaft angle and speed and the line and tank pressures from ``io`` and sends
    new port valve windows to ``io.dhpms`` at its decision instants. ``dhpms`` is the algorithm."""

    def __init__(self, io, P: dict, common_supply: bool):
        self.io = io
        self.dhpms = DHPMSController(P, common_supply=common_supply)

    def period(self, p_ref, q_est) -> bool:
        """One I/O period; True when the windows changed (a decision was taken)."""
        io = self.io
        angle = io.torque_speed.angle()
        if math.isnan(angle):                     # before the shaft's first reference pulse
            return False
        p = io.pressures.read_array()
        if not self.dhpms.update(angle, io.torque_speed.speed(), p[0:2], p_ref, q_est, p[6]):
            return False
        cmd = self.dhpms.cmd
        io.dhpms.set_windows(cmd.mode, cmd.on, cmd.off)
        return True


class Channel:
    """A controller's own recorded signals: ``write(values)`` once per period it has them (a flat sequence
    in field order, arrays expanded, or a dict by field name), stamped with the current period's time."""

    def __init__(self, topic: str, fields: dict, write: Callable[[Any], None]):
        self.topic, self.fields = topic, fields
        self._write = write

    def write(self, values) -> None:
        self._write(values)


class _Job:
    """One submitted step of a ``SlowTask``: period ``k``, its time ``t``, the period it is due at, the result."""

    __slots__ = ("done", "due", "error", "k", "ran", "result", "snapshot", "t")

    def __init__(self, k: int, t: float, snapshot: Any, due: int):
        self.k, self.t, self.snapshot, self.due = k, t, snapshot, due
        self.done = self.ran = False
        self.result = self.error = None


class SlowTask:
    """A slower task of a controller beside its 1 ms I/O period, as the thesis's motion control (reference,
    position control 5.1, valve controller 5.3) ran every 40 ms on the motion controller while its
    measurements ran every 1 ms (4.4: dSpace DS1103, "Meas. 1 ms, motion control 40 ms").

    Made by ``ctx.slow_task(step)``. In ``period(k)``, when ``starts(k)`` (k a multiple of ``every``), the
    controller calls ``submit(k, snapshot)`` with copies of the measurements of period k the step needs;
    ``step(t, snapshot) -> result`` (t = k dt) computes from them alone: it runs beside the later periods,
    so it touches neither ``io`` nor anything ``period`` changes. ``due(k)``, called in every period after
    ``submit``, gives the result to apply in period k (None: none). The result of the step of period k is due
    at period k + ``delay``, ``delay`` = latency / dt periods (0 <= delay <= every; the latency is the
    machine's control.rates.motion_latency_s unless given).

    The bench runs the step (``Context.threaded``, ``Context.worker``). Inline (lockstep, in-process, ``hil
    rerun``): computed at ``submit`` and held until period k + delay, so the run is deterministic and applies
    every result at the period a realtime run aims at. Beside the periods (the realtime controller process):
    the bench hands the submitted step to the worker when its period's work is done (``Context.release_tasks``);
    its result is applied at k + delay or, when it is not ready by then, at the first period after it is,
    counted as a late step (``late_motion_steps`` in the run's counts). The worker is a process
    (``controllers.slow_worker``, the default: it shares no interpreter lock with the 1 ms loop; it is forked
    by ``Context.start_tasks`` and from then on holds the step's state, and ``Context.forward`` repeats there
    the calls the step depends on, such as live parameters) or a thread (the GIL is shared: a period waking
    during a step waits for the Python stretches of the step). delay 0 is inline in every runner (the step
    blocks its period, as on one processor).

    Before each step ``ctx.plan_step(t)`` decides whether it runs (the bench's controller-timing faults): a
    skipped step gives no result (nothing is applied at k + delay), a late one (realtime) starts late in the
    worker. A step that raises raises from ``submit`` (inline) or from the ``due``/``close`` after it
    (worker; from a process with the worker's traceback as a note). ``compute_s``: the wall time of each
    step [s].
    """

    def __init__(self, ctx: Context, step: Callable[[float, Any], Any], every: int, delay: int, name: str):
        self.ctx, self.step, self.every, self.delay, self.name = ctx, step, every, delay, name
        self.threaded = ctx.threaded and delay > 0
        self.compute_s: list[float] = []
        self._pending: deque[_Job] = deque()
        self._held: list[_Job] = []
        ctx.steps.setdefault("late_motion_steps", 0)
        self.thread = None
        self.process: WorkerProcess | None = None
        self.in_process = self.threaded and ctx.worker == "process"
        if self.threaded and not self.in_process:
            self._jobs: queue.SimpleQueue = queue.SimpleQueue()
            self.thread = threading.Thread(target=self._work, name=f"{ctx.slug}-{name}", daemon=True)
            self.thread.start()

    def start(self) -> None:
        """Fork the worker process (the bench, once the controller is built; else at the first step)."""
        if self.in_process and self.process is None:
            self.process = WorkerProcess(self.step)

    def starts(self, k: int) -> bool:
        """A step starts at period ``k``."""
        return k % self.every == 0

    def submit(self, k: int, snapshot: Any) -> None:
        """The step of period ``k`` on ``snapshot`` (the measurements it needs, copied)."""
        job = _Job(k, k * self.ctx.dt_s, snapshot, k + self.delay)
        self._pending.append(job)
        if self.threaded:
            self._held.append(job)
            return
        self._run(job)
        if job.error is not None:
            self._pending.pop()
            raise job.error

    def release(self) -> None:
        """The steps submitted since the last call to the worker, and the worker's results ready now (the bench,
        after its period's work: receiving and unpickling a result then keeps it off the period it is due in)."""
        if self.in_process:
            self.start()
            for job in self._held:
                ok, delay = self.ctx.plan_step(job.t)
                if ok:
                    self.process.submit(job.k, job.t, job.snapshot, delay)
                else:
                    job.done = True
                job.snapshot = None
            self._held.clear()
            if any(not job.done for job in self._pending):
                self._collect(self.process.results())
            return
        for job in self._held:
            self._jobs.put(job)
        self._held.clear()

    def settle(self, timeout_s: float = 10.0) -> bool:
        """Wait until every step handed to the worker is done (benches and tests that keep the worker on time);
        False if one is still running after ``timeout_s``."""
        end = time.monotonic() + timeout_s
        while any(not j.done for j in self._pending if j not in self._held):
            if time.monotonic() > end:
                return False
            if self.process is not None:
                self._collect(self.process.results())
            time.sleep(1e-4)
        return True

    def forward(self, method: str, *args) -> None:
        """``method(*args)`` of the step's owner (the controller) in the worker process too."""
        if self.process is not None:
            self.process.call(method, *args)

    def _collect(self, results) -> None:
        jobs = {job.k: job for job in self._pending}
        for k, result, compute_s, error in results:
            job = jobs.get(k)
            if job is None:
                continue
            if error is None:
                job.result, job.ran = result, True
                self.compute_s.append(compute_s)
            job.error = error
            job.done = True

    def due(self, k: int):
        """The result to apply in period ``k``: the newest ready one due by then (None: none)."""
        out = None
        pending = self._pending
        if self.process is not None and pending and pending[0].due <= k and not pending[0].done:
            self._collect(self.process.results())
        while pending and pending[0].due <= k and pending[0].done:
            job = pending.popleft()
            if job.error is not None:
                raise job.error
            if job.ran:
                if k > job.due:
                    self.ctx.steps["late_motion_steps"] += 1
                out = job.result
        return out

    def _run(self, job: _Job) -> None:
        try:
            if self.ctx.take_step(job.t):
                t0 = time.perf_counter()
                job.result = self.step(job.t, job.snapshot)
                self.compute_s.append(time.perf_counter() - t0)
                job.ran = True
        except Exception as exc:                # noqa: BLE001 - the step's error raises in the period
            job.error = exc
        job.snapshot = None
        job.done = True

    def _work(self) -> None:
        while (job := self._jobs.get()) is not None:
            self._run(job)

    def close(self) -> None:
        """Stop the worker (after the step it runs); a step's error not raised yet by ``due`` raises here."""
        if self.thread is not None:
            self.release()
            self._jobs.put(None)
            self.thread.join()
            self.thread = None
        if self.in_process and (self.process is not None or self._held):
            self.release()
            self._collect(self.process.close())
            self.process = None
        errors = [j.error for j in self._pending if j.error is not None]
        self._pending.clear()
        if errors:
            raise errors[0]


@dataclass
class Context:
    """What the bench builds a controller with (see the module doc). ``name``: the controller as the scenario
    names it; ``slug``: its part of the recorded topics; ``motion_dt_s``: the scenario's motion-control step
    (run.motion_dt_s) for a controller with a slower loop; ``duration_s``: the run's length; ``threaded``:
    the bench runs the controller's ``slow_task`` steps in a worker thread (realtime), else inline."""

    name: str
    io: Any
    params: dict
    dt_s: float
    reference: Reference
    machine: dict
    supply: str
    motion_dt_s: float
    duration_s: float
    slug: str = "controller"
    declare: Callable[..., Callable[[Any], None]] | None = None      # the bench's recording of channels
    step_hook: Callable[[float], bool] | None = None                 # the bench's timing faults of a step
    step_delay: Callable[[float], float] | None = None               # realtime: how late a step starts [s]
    maps: Callable[[], Any] | None = None                            # the bench's proportional valve maps
    steps: dict = field(default_factory=lambda: {"motion_steps": 0, "skipped_steps": 0})
    threaded: bool = False
    worker: str = "process"                                          # threaded: "process" or "thread"
    tasks: list = field(default_factory=list)
    _channels: dict = field(default_factory=dict)

    @property
    def common_supply(self) -> bool:
        return self.supply == "common"

    def channel(self, name: str, fields: Mapping[str, str], units: Mapping[str, str] | None = None,
                description: str = "") -> Channel:
        """Declare a recorded channel '/controller/<slug>/<name>' (call in ``__init__``): ``fields`` name ->
        type ('f8', 'i4', 'u1', 'bool', 'f8[2]', ...), ``units`` field -> unit. Runs without a recording
        take the writes and drop them."""
        if not CHANNEL_NAME.fullmatch(name or ""):
            raise ControllerError(f"controller {self.name}: channel name {name!r}: letters, digits and _ only, "
                                  "starting with a letter")
        topic = f"/controller/{self.slug}/{name}"
        if topic in self._channels:
            raise ControllerError(f"controller {self.name}: channel {name!r} is declared twice")
        write = self.declare(topic, dict(fields), dict(units or {}), description) if self.declare else (
            lambda values: None)
        ch = self._channels[topic] = Channel(topic, dict(fields), write)
        return ch

    def take_step(self, t: float) -> bool:
        """Ask before each step of a slower control loop (e.g. every ``motion_dt_s``) due at ``t`` [s]: False
        when a controller-timing fault skips it (skipped_step); in realtime a late_step or timing_jitter
        fault delays it here. Counted in the run's result (motion_steps, skipped_steps)."""
        ok, delay = self.plan_step(t)
        if delay > 0.0:
            time.sleep(delay)
        return ok

    def plan_step(self, t: float) -> tuple[bool, float]:
        """``take_step`` without the wait: whether the step at ``t`` runs and how late it starts [s] (counted)."""
        ok = self.step_hook is None or self.step_hook(t)
        self.steps["motion_steps" if ok else "skipped_steps"] += 1
        delay = self.step_delay(t) if ok and self.step_delay is not None else 0.0
        return ok, delay

    def slow_task(self, step: Callable[[float, Any], Any], every_s: float | None = None,
                  latency_s: float | None = None, name: str = "motion") -> SlowTask:
        """A slower task beside the I/O period (``SlowTask``; call in ``__init__``): ``step(t, snapshot) ->
        result`` every ``every_s`` (default ``motion_dt_s``), its result applied ``latency_s`` later (default
        the machine's control.rates.motion_latency_s), both whole I/O periods."""
        every_s = self.motion_dt_s if every_s is None else every_s
        what = "latency_s" if latency_s is not None else "control.rates.motion_latency_s"
        latency_s = self.machine["control"]["rates"]["motion_latency_s"] if latency_s is None else latency_s
        every = round(every_s / self.dt_s)
        if not (every >= 1 and abs(every * self.dt_s - every_s) < 1e-9):
            raise ControllerError(f"every_s: must be a whole number of I/O periods ({self.dt_s:g} s) (controller "
                                  f"{self.name}, slow task {name!r}), got {every_s!r}")
        delay = round(latency_s / self.dt_s) if math.isfinite(latency_s) else -1
        if not (0 <= delay <= every and abs(delay * self.dt_s - latency_s) < 1e-9):
            raise ControllerError(f"{what}: must be a whole number of I/O periods ({self.dt_s:g} s) from 0 to the "
                                  f"task's period {every_s:g} s (controller {self.name}, slow task {name!r}), "
                                  f"got {latency_s!r}", "motion_latency_s")
        task = SlowTask(self, step, every, delay, name)
        self.tasks.append(task)
        return task

    def start_tasks(self) -> None:
        """Fork the slow tasks' worker processes (the bench, once the controller is built, before its loop)."""
        if self.worker not in ("process", "thread"):
            raise ControllerError(f"worker: must be 'process' or 'thread', got {self.worker!r}")
        for task in self.tasks:
            task.start()

    def forward(self, method: str, *args) -> None:
        """The controller's ``method(*args)``, just called in the bench's process, also in the slow tasks'
        worker processes, which hold the steps' copy of the controller (no-op inline and in threads)."""
        for task in self.tasks:
            task.forward(method, *args)

    def release_tasks(self) -> None:
        """Hand the steps submitted in this period to the slow tasks' workers (the bench, after the period)."""
        for task in self.tasks:
            if task.threaded:
                task.release()

    def close_tasks(self) -> None:
        """Stop the slow tasks' workers (the bench, at the end of the run)."""
        errors = []
        for task in self.tasks:
            try:
                task.close()
            except Exception as exc:            # noqa: BLE001 - every task stopped, then the first error
                errors.append(exc)
        if errors:
            raise errors[0]

    def supply_manager(self) -> SupplyManager:
        """The thesis's DHPMS controller (5.5) on this run's ``io`` and supply (see ``SupplyManager``)."""
        return SupplyManager(self.io, self.machine, self.common_supply)

    def velocity_maps(self):
        """The proportional valves' command-to-velocity maps (``controllers.prop_valve.VelocityMap`` per
        actuator), measured on the machine by the bench."""
        if self.maps is None:
            raise ControllerError(f"controller {self.name}: the bench offers no velocity maps here")
        return self.maps()


# ---------------------------------------------------------------------------------------------- controller
class Controller(ABC):
    """The interface between the bench and a controller under test (see the module doc).

    Declarations (class attributes): ``valves`` the valves it drives ('dvs' or 'proportional'; a controller
    whose valves follow its parameters overrides ``valves_for``), ``dvs_compensator`` True when it needs
    the plant's ideal pressure compensators ahead of the DVS (the emulated proportional valve of 6.1.5),
    ``params_schema`` its parameters (name -> ``Param``; None: any table, unchecked), ``live_params`` those
    a client may change during a run (``set_param``; hil/live). A slower step beside the I/O period (the
    thesis's motion control) is a ``ctx.slow_task`` (``SlowTask``).

    Reported signals (two actuators, lift and tilt), for the '/loop' record: ``x_ref`` the position
    reference it tracks [m] (None: the scenario's reference at t, which the bench then measures tracking
    against), ``v_cst`` its velocity command [m/s], ``p_ref`` its supply pressure references of the two lines
    [Pa], ``mode_target`` and ``mode_actual`` its target and actual mode numbers (0 without modes).
    """

    valves: str = "dvs"
    dvs_compensator: bool = False
    params_schema: Mapping[str, Param] | None = {}
    live_params: Mapping[str, Param] = {}

    def __init__(self, ctx: Context):
        self.ctx = ctx
        self.io = ctx.io
        self.x_ref = None
        self.v_cst = np.zeros(2)
        self.p_ref = np.zeros(2)
        self.mode_target = self.mode_actual = (0, 0)

    @classmethod
    def valves_for(cls, params: Mapping[str, Any]) -> str:
        """The valves this controller drives with these parameters."""
        return cls.valves

    @abstractmethod
    def period(self, k: int) -> None:
        """I/O period ``k``: read the sensor frame the drivers hold, send the commands."""

    def after_send(self, k: int) -> None:
        """The work of period ``k`` that makes none of its commands (filters, a slower task's submission): the
        bench calls it once the period's commands are on their way, on the same sensor frame, so that it does
        not delay them (default: nothing)."""

    def close(self) -> None:
        """The run is over (the bench stops calling ``period``)."""

    def mode_name(self, number: int) -> str:
        """The name of a mode number of ``mode_actual`` / ``mode_target``."""
        return "none"

    def records(self, k: int) -> dict[str, list]:
        """The bench's standard controller records due after period ``k`` ('/controller/mbc',
        '/controller/dhpms': topic -> one message's values, flat in the order of the channel's fields,
        ``recordings.channels``); empty when none is due. A plug-in records its own through ``ctx.channel``."""
        return {}

    def counts(self) -> dict[str, int]:
        """Counters of the run for the bench's result, besides the bench's own (motion_steps, skipped_steps,
        late_motion_steps with a ``SlowTask``)."""
        return {}

    def param_value(self, name: str) -> Any:
        """The value of a live parameter now (default: ``ctx.params``)."""
        return self.ctx.params.get(name)

    def set_param(self, name: str, value: Any) -> Any:
        """Change a live parameter during the run, checked against ``live_params`` like a scenario value;
        returns the value set. ControllerError (naming the parameter and what it must be) changes nothing."""
        p = self.live_params.get(name)
        if p is None:
            raise ControllerError(f"{name}: not a live parameter of the controller; its live parameters: "
                                  f"{', '.join(self.live_params) or 'none'}"
                                  f"{machine_params.did_you_mean(name, self.live_params)}", name)
        try:
            value = p.check(value)
        except ValueError as e:
            raise ControllerError(f"{name}: {e}", name) from None
        self.apply_param(name, value)
        forward = getattr(self.ctx, "forward", None)        # the worker process's copy too (a bench Context)
        if forward is not None:
            forward("apply_param", name, value)
        return value

    def apply_param(self, name: str, value: Any) -> None:
        """Act on a checked live parameter (default: ``ctx.params[name] = value``, for a controller that reads
        its parameters there each step; one that keeps them elsewhere overrides this)."""
        self.ctx.params[name] = value

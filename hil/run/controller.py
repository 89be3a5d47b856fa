"""The controller process of ``hil run``: the controller stack behind the CAN backend of the drivers.

``python -m hil.run.controller DIR/run.json``. The same ``hil.stack.ControllerStack`` as the in-process loop,
on ``drivers.can_backend.CanLink`` (nothing of the controllers changes; only the drivers' link):

* lockstep: per I/O period, run the stack's command part on the board's frame of the period, send the
  commands, the heartbeat (every ``heartbeat_s`` of simulated time) and ``Sync(k)`` in one transport message,
  measure the period (``ControllerStack.measure``, beside the plant's next step), wait for the board's next
  frame; frames are stamped with simulated time, so a rerun sends identical frames;
* realtime: the stack runs on its own 1 ms timer on the latest frame received, the period's commands go in
  one sample as soon as they are made, then the period is measured; the heartbeat with every period that
  sends commands, else every ``heartbeat_s``; period jitter, compute time (frames drained to commands sent)
  and overruns are measured. The controller's
  slower task (the thesis controllers' motion step, ``controllers.base.SlowTask``) runs in a worker process
  beside the 1 ms periods, one SCHED_FIFO priority below them; its compute time and late steps are counted.

The controller stops with a clear error (exit 1) when the board's frames stop for ``frame_timeout_s`` (lockstep:
and the plant process is gone, or silent for ``stall_limit_s``).
Records '/loop' (references, measurements, modes per period), '/sensors' (the drivers' measured frame of
every period, SI units, ``hil.meter.SensorFrame``), the thesis controllers' '/controller/mbc' (per
motion step) and '/controller/dhpms' (per DHPMS decision), a plug-in's own '/controller/<name>/...' channels
(declared to the recorder first, ``topics.DECLARE``); prints ``progress T TOTAL`` lines. A controller that
raises ends the process (exit 1, its traceback in DIR/controller.log): its heartbeat stops, and the plant's
watchdog puts the machine in its safe state.
"""

from __future__ import annotations

import math
import os
import sys
import threading
import time

import numpy as np

from drivers.base import BoardIO
from drivers.can_backend import BoardTimeout, CanLink
from drivers.modbus_backend import ModbusSlowIO
from hil import meter
from hil.can.netem import CanFaultFilter
from hil.live.steer import ParamPort
from hil.meter import LOOP_SLICES
from hil.run import faulting, topics
from hil.run.config import RunConfig, realtime_priority, write_result
from hil.run.process import Node, node_main, realtime_loop, stopped_by, wait_until, while_alive, wrap_up_s
from hil.stack import ControllerStack, trajectory_of
from machine.faults import TimingFaults
from recordings import channels as C
from recordings.schemas import PackedLayout

RUNNING, STOPPING = 1, 2
_MODES = slice(LOOP_SLICES["mode_t"].start, LOOP_SLICES["mode_a"].stop)
if LOOP_SLICES["mode_t"].stop != LOOP_SLICES["mode_a"].start or _MODES.stop - _MODES.start != 4:
    raise AssertionError("hil.meter LOOP_SIGNALS: mode_t and mode_a (two each) must be adjacent")


def lockstep_period(io, stack, k: int, rows, io_faults, hb_every: int, seq: int | None = None):
    """One lockstep I/O period of the controllers on ``io`` (on a CanLink or the rerun's ReplayLink): the stack
    on the board's frame (``seq``: of that period; None: the latest), the heartbeat when due, the frames a bus
    fault held back, ``Sync(k)``. An I/O timing fault may skip the step (the row of period k-1 stays).
    The one loop body of the controller process and of ``hil rerun``."""
    link = io.link
    if io_faults.faults and io_faults.skip_step(k * stack.dt):
        row = rows[k] = rows[k - 1] if k else stack.row
        _close_period(link, k, hb_every)
        return row
    with link.snapshot(seq=seq):                        # frame k, even if frame k+1 is already here
        stack.command(k)
        _close_period(link, k, hb_every)                # the board may step on while the period is measured
        rows[k] = row = stack.measure(k)
    return row


def _close_period(link, k: int, hb_every: int) -> None:
    if k % hb_every == 0:
        link.heartbeat(RUNNING)
    link.pump()
    link.sync(k)


class ControllerNode(Node):
    role = "controller"

    def __init__(self, cfg: RunConfig):
        self.k = 0
        clock = (lambda: self.k * self.dt) if cfg.time == "lockstep" else time.time
        self._join(cfg, clock)
        P, spec = self.P, self.spec
        self.dt = float(P["simulation"]["integration"]["io_period_s"])
        self.io = BoardIO(CanLink(self.bus, batch=self.lockstep, lockstep=self.lockstep,
                                  first_frame_timeout=cfg.frame_timeout_s))
        self.identity_token = topics.declare_identity(self.session, "controller")
        self.token = topics.declare_alive(self.session, "controller")
        want = {"plant"} | ({"recorder"} if cfg.record else set())
        topics.wait_for(self.session, want, cfg.startup_timeout_s, "controller")
        self.io.link.wait_frame(None, cfg.startup_timeout_s)     # the board's frame at power-up

        self.faults = faulting.scenario_faults(self.scn)
        ctl_faults = faulting.bus_faults(self.faults, "Controller")
        if ctl_faults:
            self.io.link.tx_filter = CanFaultFilter(ctl_faults, spec.seed)
            self.io.link.filter_clock = clock
        self.timing_faults = TimingFaults(self.faults, spec.seed, loop="motion")
        self.io_faults = TimingFaults(self.faults, spec.seed, loop="io")
        self.events: list[dict] = []
        self.mode_switches = 0
        self._timing_lock = threading.Lock()            # the motion hook runs in the slow task's worker thread
        self._step_delay = 0.0
        self.stack = ControllerStack(spec, P, self.io, home=trajectory_of(spec, P)(0.0), io_period=self.dt,
                                     step_hook=self._motion_hook, step_delay=lambda t: self._step_delay,
                                     declare=self._declare, threaded=not self.lockstep, worker=cfg.motion_worker)
        if cfg.record:                                     # '/sensors': the frame the controller saw, every period
            self.stack.meter.sensors = meter.SensorFrame(self.io)
        self.n = self.stack.n_periods
        # hil run --live: the controller's live parameters, changed from period k + 1 after period k's records
        self.live = ParamPort(self.session, self.stack.controller, self._param_event, self.dt) \
            if cfg.extra.get("live") else None
        self.hb_every = max(1, int(round(cfg.heartbeat_s / self.dt)))
        self.loop_layout = C.STANDARD[C.LOOP].layout
        self.record_layouts = {topic: C.STANDARD[topic].layout for topic in (C.CONTROLLER_MBC, C.CONTROLLER_DHPMS)}
        self.timing_layout = C.STANDARD[C.CONTROLLER_TIMING].layout
        self.rows = np.zeros((self.n, meter.LOOP_WIDTH))
        self.timing = {"jitter_us": [], "compute_us": [], "wait_us": [], "overruns": 0}
        self.status = "ok"
        self._progress_out = True
        self.slow_io = None

    def _declare(self, topic: str, fields: dict, units: dict, description: str):
        """A controller's own channel: declared to the recorder, then its records stamped as '/loop'."""
        layout = PackedLayout("ControllerChannel", fields)
        self.rec.publish_json(topics.DECLARE, self._stamp(self.k), {"topic": topic, "fields": fields,
                                                                    "units": units, "description": description})
        return lambda t_ns, values: self.rec.publish(topic, self._stamp(self.k), layout.encode(values))

    def _motion_hook(self, t: float) -> bool:
        """Controller-host timing faults of the motion-control step: skipped (both modes), late (realtime: the
        delay ``step_delay`` gives right after, waited where the step runs)."""
        tf = self.timing_faults
        if not tf.faults:
            return True
        with self._timing_lock:
            self._step_delay = 0.0 if self.lockstep else tf.delay_s(t)
            skip = tf.skip_step(t)
        return not skip

    def _fault_events(self) -> None:
        with self._timing_lock:
            evs = self.timing_faults.take_events() + self.io_faults.take_events()
        flt = self.io.link.tx_filter
        if flt is not None:
            evs += flt.take_events()
        for ev in evs:
            rec = faulting.event_record(ev, "controller")
            self.events.append(rec)
            self.rec.publish_json("/events", self._stamp(self.k), rec)

    def _param_event(self, k: int, rec: dict) -> None:
        self.events.append(rec)
        self.rec.publish_json("/events", self._stamp(k), rec)

    def _stamp(self, k: int) -> int:
        return int(round(k * self.dt * 1e9)) if self.lockstep else time.time_ns()

    def _mode_events(self, k: int, row) -> None:
        """A 'mode_switch' event when an actuator's actual mode changes, a 'mode_target' event when its target
        mode does (Table 3 names)."""
        now = row[_MODES].tolist()                     # mode_t, mode_a: most periods, as the last period's
        if now == getattr(self, "_mode_values", None):
            return
        self._mode_values = now
        modes = (tuple(map(int, now[2:4])), tuple(map(int, now[0:2])))
        prev = getattr(self, "_modes", None)
        self._modes = modes
        if prev is None or prev == modes:
            return
        name_of = self.stack.controller.mode_name
        for kind, now, before in (("mode_switch", modes[0], prev[0]), ("mode_target", modes[1], prev[1])):
            for a, name in enumerate(("lift", "tilt")):
                if now[a] != before[a]:
                    ev = {"kind": kind, "t_s": k * self.dt, "source": "controller", "actuator": name,
                          "from": name_of(before[a]), "to": name_of(now[a])}
                    if kind == "mode_switch":
                        ev["target"] = name_of(modes[1][a])
                        self.mode_switches += 1
                    self.rec.publish_json("/events", self._stamp(k), ev)

    def _publish(self, k: int, row, timing=None) -> None:
        """Period ``k``'s records; ``timing`` (realtime): its '/controller/timing' values."""
        if self.live is not None:
            self.live.poll(k + 1)
        self._fault_events()
        self._mode_events(k, row)
        t = self._stamp(k)
        if not self.cfg.record:
            return
        self.rec.publish("/loop", t, self.loop_layout.encode(row))
        if self.stack.meter.sensors is not None:
            self.rec.publish("/sensors", t, self.stack.meter.sensors.message())
        for topic, values in self.stack.controller.records(k).items():   # '/controller/mbc', '/controller/dhpms'
            self.rec.publish(topic, t, self.record_layouts[topic].encode(values))
        if timing is not None:
            self.rec.publish(C.CONTROLLER_TIMING, t, self.timing_layout.encode(timing))
        self.rec.end_period()                              # the records (and events) go out in batches

    def run(self) -> None:
        try:
            self._slow_io_start()
            print("ready", flush=True)
            wall = time.perf_counter()
            try:
                if self.lockstep:
                    self._lockstep()
                else:
                    self.scheduling = realtime_priority(self.cfg.fifo_priority("controller"))
                    self.stack.ctx.start_tasks()
                    self._slow_tasks_below()
                    with realtime_loop():
                        self._realtime()
            finally:
                self.loop_wall_s = time.perf_counter() - wall
        except BaseException as exc:
            # a stop signal may surface as another exception (numba's SystemError when it came inside a compiled call)
            self.status = f"stopped by {stopped_by()}" if stopped_by() else f"{type(exc).__name__}: {exc}"
            raise
        finally:
            self.finish()

    def _slow_tasks_below(self) -> None:
        """The slow tasks' workers (processes or threads) one SCHED_FIFO priority below the 1 ms loop (when it
        has SCHED_FIFO): a motion step never preempts a period."""
        try:
            if os.sched_getscheduler(0) != os.SCHED_FIFO:
                return
            prio = os.sched_getparam(0).sched_priority
            for task in self.stack.ctx.tasks:
                worker = task.thread.native_id if task.thread is not None else \
                    task.process.pid if task.process is not None else None
                if worker is not None:
                    os.sched_setscheduler(worker, os.SCHED_FIFO, os.sched_param(max(1, prio - 1)))
        except (AttributeError, OSError):
            return

    def _slow_io_start(self) -> None:
        """Board identification and the prime mover drive's status on the Modbus slow I/O, when the board has
        it. Nothing is written: the drive runs from power-up (a write would act at a plant period set by the
        network's timing, and a lockstep rerun would not be identical)."""
        if self.cfg.modbus_port is None:
            return

        port = self.cfg.modbus_port or topics.service_port(self.session, "modbus")   # 0: the plant's announced port
        self.slow_io = ModbusSlowIO(self.cfg.modbus_host, port)
        self.identity = self.slow_io.identity()
        st = self.slow_io.drive_status()
        self.drive = {"enabled": st.enabled, "running": st.running, "speed_rad_s": st.speed_rad_s}
        self.temperatures = self.slow_io.temperatures()

    def _progress(self, k: int) -> None:
        if k % 500 == 0 and self._progress_out:
            try:
                print(f"progress {k * self.dt:.3f} {self.n * self.dt:.3f}", flush=True)
            except OSError:                 # the supervisor (the pipe's reader) is gone: its death stops us
                self._progress_out = False

    def _lockstep(self) -> None:
        io, stack, cfg = self.io, self.stack, self.cfg
        tm = self.timing
        clock = time.perf_counter
        for k in range(self.n):
            self.k = k
            t0 = clock()
            row = lockstep_period(io, stack, k, self.rows, self.io_faults, self.hb_every, seq=k)
            self._publish(k, row)
            self._progress(k)
            t1 = clock()
            # the board's frame after period k (or its SyncAck); the plant may be slow (first steps on a cold
            # numba cache), not lost, while its process is alive
            while_alive(lambda t: io.link.wait_frame(k, t), cfg.frame_timeout_s, self.session, "plant",
                        cfg.stall_limit_s)
            tm["compute_us"].append((t1 - t0) * 1e6)
            tm["wait_us"].append((clock() - t1) * 1e6)
            if k == 0 and cfg.fifo_priority("controller"):   # after the first period (a cold cache compiles the MBC)
                self.scheduling = realtime_priority(cfg.fifo_priority("controller"))
        self.k = self.n
        io.link.heartbeat(STOPPING)
        io.link.sync(self.n)

    def _realtime(self) -> None:
        io = self.io
        io.link.drain()                           # the frames the board sent while this process set up: not in period 0
        io.link.batch = True                      # a period's command frames and heartbeat go in one sample
        try:
            self._realtime_periods(time.monotonic() + 0.002)
        finally:
            io.link.batch = False
            io.link.flush()
        self.k = self.n
        io.link.heartbeat(STOPPING)

    def _realtime_periods(self, t0: float) -> None:
        io, stack, cfg, dt = self.io, self.stack, self.cfg, self.dt
        tm = self.timing
        last_start, last_hb = t0 - dt, -self.hb_every
        for k in range(self.n):
            self.k = k
            deadline = t0 + k * dt
            wait_until(deadline)
            start = time.monotonic()
            if io.link.frame_age() > cfg.frame_timeout_s:
                raise BoardTimeout(f"no sensor frame from the I/O board for {io.link.frame_age():.2f} s "
                                   f"(limit {cfg.frame_timeout_s:g} s) on {self.bus.channel_info}")
            if self.io_faults.faults:
                delay = self.io_faults.delay_s(k * dt)
                if delay > 0.0:
                    time.sleep(delay)
            skip = self.io_faults.faults and self.io_faults.skip_step(k * dt)
            with io.link.snapshot():
                if not skip:
                    stack.command(k)
                if io.link.queued or k - last_hb >= self.hb_every:   # with the period's commands, else every 10 ms
                    io.link.heartbeat(RUNNING, first=True)
                    last_hb = k
                io.link.flush()
                io.link.pump()
                end = time.monotonic()
                row = self.rows[k] = (self.rows[k - 1] if k else stack.row) if skip else stack.measure(k)
            jitter_us, compute_us, overrun = (start - deadline) * 1e6, (end - start) * 1e6, end > deadline + dt
            tm["jitter_us"].append(jitter_us)
            tm["compute_us"].append(compute_us)
            tm["overruns"] += overrun
            hb = io.link.board_heartbeat_time
            self._publish(k, row, (k, (start - last_start) * 1e6, jitter_us, math.nan, compute_us, overrun,
                                   (end - hb) * 1e3 if hb is not None else -1.0, False))
            last_start = start
            self._progress(k)
            stack.ctx.release_tasks()             # a motion step submitted in this period starts here

    def result(self) -> dict:
        done = self.rows[:max(self.k, 1)]
        log = meter.log_of(done)
        tm = self.timing

        def p99(x):
            return float(np.percentile(np.abs(x), 99)) if len(x) else None

        steps = [c * 1e6 for task in self.stack.ctx.tasks for c in task.compute_s]

        return {
            "status": self.status, "periods": int(self.k), "sim_s": self.k * self.dt,
            "loop_wall_s": getattr(self, "loop_wall_s", None),
            "scheduling": getattr(self, "scheduling", "normal scheduling"),
            "tracking": meter.tracking(log), "modes": meter.mode_times(log, self.dt, self.stack.controller.mode_name),
            "energy_measured_kJ": {k: v / 1e3 for k, v in self.stack.meter.energy().items()},
            **self.stack.counts(), "mode_switches": self.mode_switches,
            "bus": {"errors": dict(self.io.link.errors), "frames_received": self.io.link.frames_received,
                    "samples_sent": getattr(self.bus, "samples_sent", None)},
            "timing": {"period_jitter_us_p99": p99(tm["jitter_us"]), "compute_us_p99": p99(tm["compute_us"]),
                       "compute_us_mean": float(np.mean(tm["compute_us"])) if tm["compute_us"] else None,
                       "wait_us_mean": float(np.mean(tm["wait_us"])) if tm["wait_us"] else None,
                       "wait_us_p99": p99(tm["wait_us"]), "overruns": tm["overruns"],
                       "motion_step_us_p50": float(np.median(steps)) if steps else None,
                       "motion_step_us_p99": p99(steps)},
            "board": getattr(self, "identity", None),
            "slow_io": {"drive": getattr(self, "drive", None), "temperatures_C": getattr(self, "temperatures", None)},
            "events": self.events,
            "fault_effects": faulting.tracking_effects(self.faults, log, self.dt),
            "netem": self.io.link.tx_filter.stats() if self.io.link.tx_filter is not None else [],
            "timing_fault_steps": {**self.timing_faults.counts, **self.io_faults.counts},
            "param_changes": self.live.changes if self.live is not None else [],
        }

    def finish(self) -> None:
        try:
            try:
                self.stack.ctx.close_tasks()             # the worker's last step done before the result
            except Exception as exc:                     # noqa: BLE001 - a motion step's error is the run's
                if self.status == "ok":
                    self.status = f"{type(exc).__name__}: {exc}"
            write_result(self.cfg, "controller", self.result(), self.session, wrap_up_s(2.0))
            ran_to_end = self.k >= self.n and self.status == "ok"
            if not self.rec.finish(wrap_up_s(10.0 if self.lockstep else 2.0), ran_to_end):
                print("controller: the recorder did not acknowledge the end of the recording", file=sys.stderr)
        finally:
            if self.slow_io is not None:
                self.slow_io.close()
            self.close()

    def close(self) -> None:
        self.stack.close()
        self.token.undeclare()
        self.io.close()
        self.bus.shutdown()


def main(argv=None) -> int:
    return node_main("controller", ControllerNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())

"""The plant process of ``hil run``: the emulated machine and its mock I/O board on the bench bus.

``python -m hil.run.plant DIR/run.json`` (the supervisor starts it; by hand it runs a plant for a controller
process started elsewhere). Builds the plant, the sensor board and ``CanBoard`` on a ZenohBus client of the
run's hub, optionally the Modbus TCP slow I/O, waits for the controller (and the recorder), then:

* lockstep: per I/O period, wait for the controllers' ``Sync`` (commands before it apply), advance one
  period, publish the sensor frames; simulated time is the clock of the frames and the watchdog. With
  ``run.command_delay_periods = 1`` (the default) step k runs on the commands of period k-1 while the
  controllers compute period k: the two processes work side by side;
* realtime: paced by the monotonic clock at the I/O period (sleep, then spin for the last 0.3 ms); commands
  are applied as they are at the period's start; period jitter, command latency (frame sent -> applied) and
  overruns are measured every cycle.

Watchdog: no controller heartbeat for ``watchdog_s`` (on the frames' clock) -> safe state (all valves
closed, DHPMS to tank), recorded; lockstep also trips when no ``Sync`` comes for ``frame_timeout_s`` of wall
time and the controller process is gone (its liveliness token; a live one may be slow for ``stall_limit_s``),
and then runs ``safe_run_s`` on in safe state so the recording shows the machine coming to rest. Everything goes to the recorder: '/plant/truth', '/timing', '/events'.

The run's controller (command authority): the session of the bench controller process that announced itself
(``hil/node/controller/<zid>``); with ``--external controller`` (``controller_admission = "first_heartbeat"``)
that, or else the first session to send a valid ``ControllerHeartbeat``: a foreign node that speaks CAN only
(docs/controller-protocol.md). For a foreign controller the plant also records the frames it takes from it
(lockstep: in its own stream, at the period they act in), counts them, and measures the tracking from its
truth against the scenario's reference, since no controller process reports them.
"""

from __future__ import annotations

import math
import sys
import time
from collections import Counter

import can
import numpy as np

from hil.board.can_board import CanBoard
from hil.board.modbus_server import ModbusBoardServer
from hil.board.truth import TruthSampler
from hil.can.netem import CanFaultFilter
from hil.can.zenoh_bus import VERSION, pack_frame
from hil.live.faults import FaultPort
from hil.lockstep import build_plant
from hil.run import faulting, topics
from hil.run.config import RunConfig, realtime_priority, write_result
from hil.run.process import Node, node_main, realtime_loop, stopped_by, taps_can, wait_until, while_alive, wrap_up_s
from hil.stack import trajectory_of
from machine import boom
from machine import layout as L
from machine.can.catalogue import BY_ID, FRAMES
from machine.can.codec import FrameError
from plant_rt.board import MockIOBoard
from plant_rt.faults import FaultInjector
from plant_rt.sensors import SensorBoard
from recordings import channels as C

STOPPING = 2
HEARTBEAT_ID = next(f.frame_id for f in FRAMES if f.name == "ControllerHeartbeat")


def _has_nan(values) -> bool:
    return any(map(math.isnan, values))


def _max(values) -> float:
    """numpy's max of a few floats (NaN if any is), on a list."""
    return math.nan if _has_nan(values) else max(values)


class PlantNode(Node):
    role = "plant"

    def __init__(self, cfg: RunConfig):
        self._join(cfg, (lambda: self.plant.t) if cfg.time == "lockstep" else time.time)
        P, spec = self.P, self.spec
        self.traj = traj = trajectory_of(spec, P)
        self.plant = plant = build_plant(spec, P, traj(0.0))
        self.dt = plant.io_period
        self.duration = spec.duration_s or traj.duration
        self.n = int(round(self.duration / self.dt))
        self.board = MockIOBoard(plant, SensorBoard(P, spec.seed))
        self.cb = CanBoard(self.board, self.bus, heartbeat_every=10,
                           clock=(lambda: plant.t) if self.lockstep else time.monotonic)

        self.faults = faulting.scenario_faults(self.scn)
        self.injector = FaultInjector(self.faults, plant, self.board, seed=spec.seed)
        # hil run --realtime --live: faults a client starts, from the next period (hil/live/faults.py)
        self.live_faults = FaultPort(self.session, self.injector, len(self.faults)) \
            if cfg.extra.get("live") and not self.lockstep else None
        board_faults = faulting.bus_faults(self.faults, "Board")
        if board_faults:
            self.cb.tx_filter = CanFaultFilter(board_faults, spec.seed)
        self.cb.lockstep_ack = self.lockstep
        self.windows = faulting.WindowStats()
        self.truth = TruthSampler(plant)
        self.truth_layout = C.STANDARD[C.PLANT_TRUTH].layout
        self.timing_layout = C.STANDARD[C.TIMING].layout
        self.modbus = None
        if cfg.modbus_port is not None:
            self.modbus = ModbusBoardServer(self.board, host=cfg.modbus_host, port=cfg.modbus_port)
        self.events: list[dict] = []
        self.timing = {"period_us": [], "jitter_us": [], "latency_us": [], "overruns": 0}
        self.p_max = -np.inf
        self.p_min_chamber = np.inf
        self.status = "ok"
        self.periods_run = 0
        self.foreign: dict[str, int] = {}
        self.controller_ids = frozenset(f.frame_id for f in FRAMES if f.sender == "Controller")
        self.controller_info: dict = {}
        self.foreign_controller = False                   # the controller is a node on the bus, no process of ours
        self.taken: list = []                             # frames the board took since the last period (foreign)
        self.controller_frames: Counter = Counter()
        self.joints: list[tuple[float, float, float]] = []   # (t, q1, q2) per period (foreign: truth tracking)

    # ------------------------------------------------------------------ helpers
    def t_ns(self) -> int:
        """The recording's time of now: simulated in lockstep, the Unix clock in realtime."""
        return int(round(self.plant.t * 1e9)) if self.lockstep else time.time_ns()

    def event(self, kind: str, **fields) -> None:
        ev = {"kind": kind, "t_s": self.plant.t, "source": "plant", **fields}
        self.events.append(ev)
        self.rec.publish_json("/events", self.t_ns(), ev)

    def _fault_event(self, ev) -> None:
        self.windows.on_event(ev, self.truth.relief_events, self.cb.watchdog_trips)
        rec = faulting.event_record(ev, "plant")
        self.events.append(rec)
        self.rec.publish_json("/events", self.t_ns(), rec)

    def _admit_controller(self) -> None:
        """Command authority: the board takes the controller's frames (catalogue sender Controller) from the run's
        controller's session only (``ZenohBus.admit_only``): the one that announced itself, or, with
        ``controller_admission = "first_heartbeat"``, the first to send a valid ControllerHeartbeat
        (``ZenohBus.admit_first``). Waits up to ``startup_timeout_s`` for either."""
        cfg, ids = self.cfg, self.controller_ids
        if cfg.controller_admission == "announced":
            self._admit_announced(topics.identity_of(self.session, "controller", cfg.startup_timeout_s))
            return
        if cfg.controller_admission != "first_heartbeat":
            raise ValueError(f"controller_admission must be 'announced' or 'first_heartbeat', "
                             f"got {cfg.controller_admission!r}")
        self.bus.admit_first(ids, self._claims)
        self.cb.rx_tap = self.taken.append
        end = time.monotonic() + cfg.startup_timeout_s
        look = 0.0
        while (zid := self.bus.admitted) is None:
            self.cb.poll()                                 # heartbeats before the power-up frame (no Sync yet)
            now = time.monotonic()
            if now >= look:                                # a bench controller process started elsewhere
                announced = topics.identities(self.session, "controller", 0.05)
                if len(announced) > 1:
                    raise ValueError(f"{len(announced)} sessions announce themselves as the run's controller: "
                                     f"{', '.join(sorted(announced))}")
                if announced:
                    self.cb.rx_tap = None
                    self.taken.clear()
                    self._admit_announced(announced.pop())
                    return
                look = now + 0.5
            if now >= end:
                raise TimeoutError(f"no controller on bus {cfg.channel} within {cfg.startup_timeout_s:g} s: a "
                                   f"controller joins by sending ControllerHeartbeat frames "
                                   f"(docs/controller-protocol.md) or as python -m hil.run.controller run.json")
            time.sleep(0.005)
        self.foreign_controller = True
        self.controller_info = {"node": "foreign", "session": zid,
                                "admitted": "claimed the role with its first ControllerHeartbeat"}
        self.event("controller_admitted", session=zid, node="foreign",
                   message=f"the run's controller: session {zid}, a node on the bus (its first ControllerHeartbeat)")
        if cfg.record and not topics.announce_foreign(self.session, "controller", zid):
            print("plant: the recorder did not acknowledge the foreign controller", file=sys.stderr)

    def _admit_announced(self, zid: str) -> None:
        self.bus.admit_only(self.controller_ids, zid)
        self.controller_info = {"node": "bench process", "session": zid,
                                "admitted": "announced itself (hil/node/controller/<zid>)"}

    def _claims(self, aid: int, data: bytes) -> bool:
        """A frame that claims the controller's role: a ControllerHeartbeat of the right length and CRC."""
        if aid != HEARTBEAT_ID:
            return False
        try:
            msg = can.Message(arbitration_id=aid, data=data, is_fd=True, is_extended_id=False, check=False)
            return self.cb.codec.decode(msg)[0] == "ControllerHeartbeat"
        except FrameError:
            return False

    def _take_controller_frames(self) -> None:
        """A foreign controller's frames the board took in the last period: counted by frame and (lockstep, the
        nodes recording their CAN samples) recorded in the plant's stream at the period they act in."""
        taken = self.taken
        if not taken:
            return
        ids = self.controller_ids
        for m in taken:
            if m.arbitration_id in ids:
                self.controller_frames[BY_ID[m.arbitration_id].name] += 1
        if self._record_taken:
            t = self.plant.t
            self.rec.publish(topics.CAN_SAMPLE, self.t_ns(), bytes((VERSION,)) + b"".join(pack_frame(m, t) for m in taken))
        taken.clear()

    def _take_foreign(self) -> None:
        """Frames the bus set aside (another session's, replayed): counted per sender, an event at the first and
        at every 1000th; none is applied."""
        for sender, why, msg in self.bus.take_foreign():
            n = self.foreign[sender] = self.foreign.get(sender, 0) + 1
            if n == 1 or n % 1000 == 0:
                frame = BY_ID.get(msg.arbitration_id)
                self.event("foreign_command", sender=sender, why=why, count=n,
                           frame=frame.name if frame else f"0x{msg.arbitration_id:03X}",
                           message=f"{n} command frame(s) from session {sender} not applied: {why}")

    def _step(self) -> None:
        """Faults whose time has come, then one I/O period of the board (frames published)."""
        self._take_foreign()
        if self.foreign_controller:
            self._take_controller_frames()
        if self.live_faults is not None:
            self.live_faults.poll(self.plant.t)
        for ev in self.injector.before_period():
            self._fault_event(ev)
        self.cb.step()
        self.periods_run += 1
        flt = self.cb.tx_filter
        if flt is not None:
            for ev in flt.take_events():
                self._fault_event(ev)

    def _record(self, period_us: float, jitter_us: float, latency_us: float, compute_us: float, overrun: bool):
        s = self.plant.s
        if self.cfg.record:
            vec = self.truth.sample(self.plant)
        else:
            self.truth.relief(self.plant)                  # the relief events count in any case
        p_cyl = s[L.S_P_CYL:L.S_P_CYL + 4].tolist()
        p_now = max(_max(p_cyl), _max(s[L.S_P_LINE:L.S_P_LINE + 2].tolist()))
        self.p_max = max(self.p_max, p_now)
        self.p_min_chamber = min(self.p_min_chamber, math.nan if _has_nan(p_cyl) else min(p_cyl))
        if self.windows.active:
            self.windows.sample(p_now / 1e6)
        if self.foreign_controller:
            self.joints.append((self.plant.t, float(s[L.S_Q]), float(s[L.S_Q + 1])))
        if not self.cfg.record:
            return
        t = self.t_ns()
        self.rec.publish("/plant/truth", t, self.truth_layout.encode(vec))
        age = self.cb.heartbeat_age()
        self.rec.publish("/timing", t, self.timing_layout.encode(
            [self.periods_run, period_us, jitter_us, latency_us, compute_us, overrun,
             age * 1e3 if math.isfinite(age) else -1.0, self.lockstep]))
        self.rec.end_period()                              # the records (and events) go out in batches

    def _watchdog(self) -> None:
        if self.cb.watchdog(self.cfg.watchdog_s):
            self.event("watchdog_trip", message=f"no controller heartbeat for more than "
                       f"{self.cfg.watchdog_s * 1e3:.0f} ms: safe state (valves closed, DHPMS to tank)")

    # ------------------------------------------------------------------ loops
    def run(self) -> None:
        cfg = self.cfg
        service = None
        if self.modbus is not None:                       # before the token: the controller connects on seeing it
            service = topics.declare_service(self.session, "modbus", self.modbus.start())
        token = topics.declare_alive(self.session, "plant")
        try:
            want = ({"controller"} if cfg.controller_admission == "announced" else set()) | \
                ({"recorder"} if cfg.record else set())
            topics.wait_for(self.session, want, cfg.startup_timeout_s, "plant")
            self._record_taken = cfg.record and taps_can(cfg)
            self._admit_controller()
            print("ready", flush=True)
            self.event("run_start", message=f"plant {cfg.time}, {self.n} periods of {self.dt * 1e3:g} ms")
            self._record(0.0, 0.0, float("nan"), 0.0, False)
            self.cb.publish()
            if self.lockstep:
                self._lockstep()
            else:
                self.scheduling = realtime_priority(cfg.fifo_priority("plant"))
                with realtime_loop():
                    self._realtime()
        finally:
            if service is not None:
                service.undeclare()
            self.finish(token)

    def _lockstep(self) -> None:
        cfg, cb = self.cfg, self.cb
        wall = time.perf_counter()
        # command delay 1: step k runs with the commands of period k-1 (the controllers compute period k
        # meanwhile, on frame k); 0: step k waits for the commands of period k
        lag = self.spec.command_delay_periods
        for k in range(self.n):
            if k >= lag:
                try:                                       # the first sync may take the controllers' set-up
                    period = self._wait_sync(cfg.frame_timeout_s if k > lag else cfg.startup_timeout_s)
                except TimeoutError as exc:
                    self.status = "controller lost"
                    if cb.state == 0:
                        cb.safe_state()
                    self.event("watchdog_trip", message=f"{exc}: safe state (valves closed, DHPMS to tank)")
                    self._run_free(cfg.safe_run_s)
                    return
                if period != k - lag:
                    self.event("sync_mismatch", message=f"sync for period {period} while at period {k - lag}")
            self._watchdog()
            if self.modbus is not None and k % 20 == 0:
                self.modbus.update(self.plant.t)
            t0 = time.perf_counter()
            self._step()
            now = time.perf_counter()
            self._record((now - wall) * 1e6, 0.0, float("nan"), (now - t0) * 1e6, False)
            wall = now
            if k == 0 and cfg.fifo_priority("plant"):     # after the first step (a cold numba cache compiles it)
                self.scheduling = realtime_priority(cfg.fifo_priority("plant"))
        try:
            for _ in range(lag + 1):                       # the controller's last syncs: it has every frame
                self._wait_sync(cfg.frame_timeout_s)
        except TimeoutError:
            self.status = "no final sync from the controller"

    def _wait_sync(self, timeout: float) -> int:
        """The controller's next Sync. A bench controller process may be slow for ``stall_limit_s`` while its
        token says it is alive; a foreign node has no token: silence for ``timeout`` is a lost controller."""
        if self.foreign_controller:
            return self.cb.wait_sync(timeout)
        return while_alive(self.cb.wait_sync, timeout, self.session, "controller", self.cfg.stall_limit_s)

    def _run_free(self, seconds: float) -> None:
        """Keep advancing without a controller (safe state) for ``seconds`` of plant time."""
        for _ in range(int(round(seconds / self.dt))):
            self._step()
            self._record(0.0, 0.0, float("nan"), 0.0, False)

    def _realtime(self) -> None:
        cfg, cb, dt = self.cfg, self.cb, self.dt
        tm = self.timing
        limit = self.n + int(round(2.0 / dt))               # the controller says when it stops; 2 s of grace
        t0 = time.monotonic() + 0.01
        k = 0
        last_start = None
        while k < limit:
            deadline = t0 + k * dt
            wait_until(deadline)
            start = time.monotonic()
            stamps = []
            cb.command_stamps = stamps
            cb.poll()
            now_wall = time.time()
            lat = (now_wall - max(stamps)) * 1e6 if stamps else float("nan")
            self._watchdog()
            if self.modbus is not None and k % 20 == 0:
                self.modbus.update(self.plant.t)
            self._step()
            end = time.monotonic()
            jitter = (start - deadline) * 1e6
            period = (start - last_start) * 1e6 if last_start is not None else dt * 1e6
            last_start = start
            overrun = end > deadline + dt
            tm["jitter_us"].append(jitter)
            tm["period_us"].append(period)
            if stamps:
                tm["latency_us"].append(lat)
            if overrun:
                tm["overruns"] += 1
            self._record(period, jitter, lat, (end - start) * 1e6, overrun)
            hb = cb.controller_heartbeat
            if hb is not None and hb[1] == STOPPING:
                break
            if cb.state == 1 and cb.controller_heartbeat_time is not None and \
                    time.monotonic() - cb.controller_heartbeat_time > cfg.frame_timeout_s:
                self.status = "controller lost"
                self._run_free_realtime(k, t0)
                return
            k += 1                                          # late: the next deadline has passed, run at once

    def _run_free_realtime(self, k: int, t0: float) -> None:
        for j in range(int(round(self.cfg.safe_run_s / self.dt))):
            wait_until(t0 + (k + 1 + j) * self.dt)
            self._step()
            self._record(0.0, 0.0, float("nan"), 0.0, False)

    # ------------------------------------------------------------------ end
    def result(self) -> dict:

        e = self.plant.energy()
        s = self.plant.s
        tm = self.timing

        def p99(x):
            return float(np.percentile(np.abs(x), 99)) if len(x) else None

        return {
            "status": self.status, "sim_s": self.plant.t, "periods": self.periods_run,
            "scheduling": getattr(self, "scheduling", "normal scheduling"),
            "energy_kJ": {"E_PM": e["E_PM"] / 1e3, "E_IN": float(e["E_IN"].sum()) / 1e3,
                          "E_OUT": float(e["E_OUT"].sum()) / 1e3, "E_IN_lines": (e["E_IN"] / 1e3).tolist(),
                          "E_OUT_cylinders": (e["E_OUT"] / 1e3).tolist()},
            "losses_kJ": {k: v / 1e3 for k, v in e["losses"].items()},
            "pressure_MPa": {"max": self.p_max / 1e6, "min_chamber": self.p_min_chamber / 1e6},
            "cavitation_s": {"lift": float(s[L.S_CAV] + s[L.S_CAV + 1]), "tilt": float(s[L.S_CAV + 2] + s[L.S_CAV + 3])},
            "safety": {"watchdog_trips": self.cb.watchdog_trips, "relief_events": self.truth.relief_events,
                       "relief_volume_l": (s[L.S_RELIEF:L.S_RELIEF + 3] * 1e3).tolist(),
                       "foreign_command_frames": dict(self.foreign),
                       "violations": [f"{n} command frames from session {who} (not the run's controller or out "
                                      f"of sequence), none applied" for who, n in self.foreign.items()],
                       "violation_count": len(self.foreign)},
            "bus": {"errors": dict(self.cb.errors), "ignored": dict(self.cb.ignored),
                    "frames_received": self.cb.frames_received,
                    "samples_sent": getattr(self.bus, "samples_sent", None)},
            "timing": {"period_jitter_us_p99": p99(tm["jitter_us"]), "latency_us_p99": p99(tm["latency_us"]),
                       "latency_us_p50": float(np.median(tm["latency_us"])) if tm["latency_us"] else None,
                       "overruns": tm["overruns"]},
            "events": self.events,
            "fault_windows": self.windows.finish(self.truth.relief_events, self.cb.watchdog_trips),
            "live_faults": self.live_faults.started if self.live_faults is not None else [],
            "netem": self.cb.tx_filter.stats() if self.cb.tx_filter is not None else [],
            "controller": {**self.controller_info,
                           **({"frames": dict(self.controller_frames)} if self.foreign_controller else {})},
            **({"tracking_truth": self._truth_tracking()} if self.foreign_controller else {}),
        }

    def _truth_tracking(self) -> dict:
        """The cylinders' truth against the scenario's reference over the whole run [mm] (a foreign controller:
        the bench's own measure of the tracking, as no controller process reports one)."""
        if not self.joints:
            return {}
        g = self.plant.geometry
        err = []
        for t, q1, q2 in self.joints:
            x1, _, x2, _ = boom.cylinder_positions(g, q1, q2)
            r1, r2 = self.traj(t)
            err.append((r1 - x1, r2 - x2))
        e = np.array(err) * 1e3
        return {"lift_rms_mm": float(np.sqrt(np.mean(e[:, 0] ** 2))), "tilt_rms_mm": float(np.sqrt(np.mean(e[:, 1] ** 2))),
                "lift_max_mm": float(np.abs(e[:, 0]).max()), "tilt_max_mm": float(np.abs(e[:, 1]).max()),
                "from": "the plant's truth against the scenario's reference, every period of the run"}

    def finish(self, token) -> None:
        try:
            if stopped_by() is not None:
                self.status = f"stopped by {stopped_by()}"
            if self.foreign_controller:
                self._take_controller_frames()             # its last Syncs and its STOPPING heartbeat
            self.event("run_end", message=f"plant: {self.status}, {self.periods_run} periods")
            write_result(self.cfg, "plant", self.result(), self.session, wrap_up_s(2.0))
            ran_to_end = self.periods_run >= self.n and self.status == "ok"
            if not self.rec.finish(wrap_up_s(10.0 if self.lockstep else 2.0), ran_to_end):
                print("plant: the recorder did not acknowledge the end of the recording", file=sys.stderr)
        finally:
            if self.modbus is not None:
                self.modbus.stop()
            token.undeclare()
            self.bus.shutdown()


def main(argv=None) -> int:
    return node_main("plant", PlantNode, argv)


if __name__ == "__main__":
    raise SystemExit(main())

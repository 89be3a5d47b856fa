"""``hil run SCENARIO``: the plant, the controllers and the recorder as separate OS processes, supervised.

The supervisor resolves the scenario (a bad one is exit 2 before anything starts), writes DIR/scenario.toml
(the fully resolved scenario) and DIR/run.json (``hil.run.config.RunConfig``), opens the run's Zenoh hub (a
peer listening on a free loopback port: every process connects to it as a client, so any one of them may
die without cutting the others off), and starts the recorder, the plant and the controller process, each in
its own session with its stderr in DIR/<role>.log. It shows the controller's progress, and when a process
dies it lets the others react (the plant's watchdog puts the machine in its safe state, the controller
stops on missing frames), then stops what is left: SIGTERM, SIGKILL after a grace period. Ctrl-C does
the same. At the end it merges the processes' results into DIR/summary.json (also recorded as '/summary'),
and once the recording is closed it evaluates the scenario's ``[[checks]]`` on both into its ``checks`` and
``verdict`` (``hil.verdict``).

Exit status: 0 success, 1 a run failure (which process and why), 2 a bad scenario or option, 4 a check
failed, 5 stopped by a signal.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import fcntl
import json
import os
import pathlib
import signal
import subprocess
import sys
import threading
import time

import numpy as np

from controllers import registry
from hil import scenario as scn_mod
from hil import verdict
from hil.can import config as zcfg
from hil.live.address import DEFAULT_LIVE, check_free, parse_address
from hil.progress import Progress
from hil.run import faulting, topics
from hil.run.config import RunConfig, read_result
from hil.run.process import SUPERVISOR_PID_ENV
from machine import params
from machine.faults import parse_cli, validate
from machine.params import ParameterError
from recordings.reader import Reader, RecordingError

ROLES = ("recorder", "plant", "controller")


EXIT_STOPPED = 5                 # hil run's exit status when a signal (Ctrl-C, SIGTERM, SIGHUP) stopped the run
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)
LOCK_FILE = ".run.lock"
#: what a run writes into its directory: an earlier run's files are replaced only with ``force``
RUN_FILES = ("run.mcap", "summary.json", "run.json", *(f"{r}.{x}" for r in ("recorder", "plant", "controller")
                                                     for x in ("json", "log", "prof")), "live.json", "live.log")
LIVE_MODULE = "hil.live.node"    # hil run --live: the Foxglove WebSocket server process


class RunFailure(RuntimeError):
    """A process of the run failed; the message says which and why."""


class Stopped(Exception):
    """A signal stopped the run (its name is the message); the processes were stopped in order."""


class RunDirError(ParameterError):
    """The run directory is another live run's, or holds an earlier run and ``force`` was not given."""


def claim_run_dir(out: pathlib.Path, force: bool = False):
    """Take the run directory for this process: an exclusive lock (``flock`` on ``DIR/.run.lock``, held until the
    returned file is closed or the process dies, even by SIGKILL) holding its pid. Refused, naming the holder's
    pid, while another live run holds it; an earlier run's files are refused without ``force`` and removed
    with it, so nothing of an earlier run mixes into this one."""
    out.mkdir(parents=True, exist_ok=True)
    fh = open(out / LOCK_FILE, "a+")
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        fh.seek(0)
        holder = fh.read().strip() or "?"
        fh.close()
        raise RunDirError(f"--out {out}: another run (pid {holder}) is using it; give another --out") from None
    earlier = [n for n in RUN_FILES if (out / n).exists()]
    if earlier and not force:
        fh.close()
        raise RunDirError(f"--out {out}: holds an earlier run ({', '.join(earlier)}); --force replaces it, or give "
                          f"another --out")
    for name in earlier:
        (out / name).unlink()
    fh.seek(0)
    fh.truncate()
    fh.write(f"{os.getpid()}\n")
    fh.flush()
    return fh


def _last_line(path: pathlib.Path) -> str:
    try:
        lines = [ln.strip() for ln in path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    return lines[-1] if lines else ""


def _describe_exit(rc: int) -> str:
    if rc < 0:
        try:
            return f"killed by {signal.Signals(-rc).name}"
        except ValueError:
            return f"killed by signal {-rc}"
    return f"exit status {rc}"


class Supervisor:
    def __init__(self, scn, out_dir: pathlib.Path, *, realtime: bool = False, record: bool = True,
                 modbus: bool = True, progress=None, stream=sys.stdout, hub: str | None = None,
                 connect: str | None = None, external=(), force: bool = False, live: str | None = None):
        """``live``: 'HOST:PORT' of a Foxglove WebSocket server of the run (``hil.live``), None: none."""
        self.scn = scn
        live_at = None
        if live is not None:
            live_host, live_port = parse_address(live)
            check_free(live_host, live_port)
            live_at = f"{live_host}:{live_port}"
        self.out = out_dir
        self.stream = stream
        self.progress = progress
        self._lock = claim_run_dir(self.out, force)
        bench = scn.data["bench"]
        time_mode = "realtime" if realtime else scn.data["run"]["time"]
        scn.data["run"]["time"] = time_mode
        (self.out / "scenario.toml").write_text(scn.dumps())
        self.external = tuple(external)
        unknown = set(self.external) - set(ROLES)
        if unknown:
            raise ValueError(f"--external: unknown process {sorted(unknown)[0]!r}; processes: {', '.join(ROLES)}")
        self.hub_listen = hub or zcfg.endpoint(zcfg.free_port())
        self._hub_picked = hub is None and connect is None and not external
        endpoint = connect or self.hub_listen.replace("0.0.0.0", "127.0.0.1")
        if {"plant", "controller"} & set(self.external):
            modbus = False                 # the slow I/O server binds the plant machine's loopback
        P = params.load(scn.params_overrides())
        spec = scn.run_spec(P)
        system = scn.data["system"]
        self.controller = registry.identity(registry.resolve(system["controller"]), scn.data["controller"])
        self.cfg = RunConfig(out_dir=str(self.out), scenario_path=str(self.out / "scenario.toml"),
                             scenario_text=(self.out / "scenario.toml").read_text(),
                             endpoint=endpoint, time=time_mode, record=record,
                             # realtime with a process started by hand: the recorder takes its frames off the
                             # bus (lockstep: the plant records what it received in its stream)
                             record_can="bus" if self.external and time_mode == "realtime" else "nodes",
                             modbus_port=0 if modbus else None,
                             watchdog_s=bench["watchdog_ms"] / 1e3, heartbeat_s=bench["heartbeat_ms"] / 1e3,
                             frame_timeout_s=bench["frame_timeout_s"], motion_worker=bench["motion_worker"],
                             controller_admission="first_heartbeat" if "controller" in self.external else "announced",
                             duration_s=float(spec.duration_s or spec.trajectory.duration),
                             io_period_s=float(P["simulation"]["integration"]["io_period_s"]),
                             extra={"controller": self.controller, **({"live": live_at} if live_at else {})})
        self.cfg.dump(self.out / "run.json")
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, object] = {}
        self.sim = (0.0, 0.0)
        self.hub = None
        self.results: dict[str, dict] = {}

    # ------------------------------------------------------------------ processes
    def _start(self, role: str, module: str | None = None) -> subprocess.Popen:
        log = open(self.out / f"{role}.log", "w")
        self.logs[role] = log
        env = dict(os.environ, PYTHONUNBUFFERED="1", **{SUPERVISOR_PID_ENV: str(os.getpid())})
        p = subprocess.Popen([sys.executable, "-m", module or f"hil.run.{role}", str(self.out / "run.json")],
                             stdout=subprocess.PIPE, stderr=log, text=True, env=env, start_new_session=True)
        self.procs[role] = p
        threading.Thread(target=self._read_stdout, args=(role, p), daemon=True).start()
        return p

    def _read_stdout(self, role: str, p: subprocess.Popen) -> None:
        for line in p.stdout:
            parts = line.split()
            if role == "controller" and len(parts) == 3 and parts[0] == "progress":
                self.sim = (float(parts[1]), float(parts[2]))
                if self.progress is not None:
                    self.progress(*self.sim)

    def _open_hub(self):
        for attempt in range(5):
            plan = zcfg.resolve(mode="peer", listen=self.hub_listen, gossip=self.cfg.links == "direct")
            try:
                self.hub, _ = zcfg.open_session(plan)
                break
            except Exception:
                # the free port picked at set-up was taken meanwhile (parallel runs of a campaign): another one,
                # unless the user gave the hub's endpoint
                if not self._hub_picked or attempt == 4:
                    raise
                self.hub_listen = zcfg.endpoint(zcfg.free_port())
                self.cfg.endpoint = self.hub_listen
                self.cfg.dump(self.out / "run.json")
        self._result_sub = self.hub.declare_subscriber(f"{topics.RESULT}/*", topics.callback(self._on_result))
        self._token = topics.declare_alive(self.hub, "supervisor")   # the run's processes stop when it goes

    def _on_result(self, sample) -> None:
        role = str(sample.key_expr).rsplit("/", 1)[-1]
        try:
            self.results[role] = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        self.hub.put(f"{topics.RESULT}/ack/{role}", b"1")

    def _result(self, role: str) -> dict:
        return self.results.get(role) or read_result(self.cfg, role) or {}

    def _stop(self, role: str, grace: float = 5.0) -> None:
        p = self.procs.get(role)
        if p is None or p.poll() is not None:
            return
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(grace)
        except subprocess.TimeoutExpired:
            p.kill()
            try:
                p.wait(30.0)
            except subprocess.TimeoutExpired:               # the summary is written all the same
                print(f"hil run: the {role} process (pid {p.pid}) has not ended 30 s after SIGKILL",
                      file=sys.stderr, flush=True)

    def run(self) -> dict:
        """Run to the end; returns the summary. Raises RunFailure, or Stopped when a signal (KeyboardInterrupt,
        or ``Stopped`` raised by the caller's handler of SIGTERM / SIGHUP) stopped it; the summary is written
        first either way."""
        cfg = self.cfg
        wall0 = time.perf_counter()
        failure = stopped = None
        held = {}
        try:
            self._open_hub()
            if cfg.extra.get("live"):
                self._start("live", LIVE_MODULE)
            for role in ROLES:
                if role == "recorder" and not cfg.record:
                    continue
                if role == "controller" and role in self.external:
                    print(f"hil run: waiting for the controller: python -m hil.run.controller run.json, or any node "
                          f"on bus {cfg.channel} at {cfg.endpoint} that sends a ControllerHeartbeat "
                          f"(docs/controller-protocol.md; the run is in {self.out / 'run.json'})",
                          file=self.stream, flush=True)
                elif role in self.external:
                    print(f"hil run: waiting for the {role} process started elsewhere: python -m hil.run.{role} "
                          f"run.json (a copy of {self.out / 'run.json'}; it connects to {cfg.endpoint})",
                          file=self.stream, flush=True)
                else:
                    self._start(role)
            failure = self._supervise()
        except (KeyboardInterrupt, Stopped) as exc:
            stopped = str(exc) if isinstance(exc, Stopped) else "SIGINT"
            failure = f"stopped by {stopped}"
            held = _hold_signals()                            # the stop itself runs to its end
        finally:
            for role in ("controller", "plant", "live"):
                self._stop(role)
            wall = time.perf_counter() - wall0
            summary = self.summary(wall, failure, stopped)
            (self.out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
            if cfg.record:
                self._stop("recorder", grace=60.0)
                if not (summary.get("pressure_MPa") or {}).get("max"):
                    self._pressures_from_recording(summary)
            verdict.apply(summary, self.out / "run.mcap" if cfg.record else None)
            (self.out / "summary.json").write_text(json.dumps(summary, indent=1, default=float))
            for log in self.logs.values():
                log.close()
            if self.hub is not None:
                self.hub.close()
            self._lock.close()
            for sig, handler in held.items():
                signal.signal(sig, handler)
        if stopped:
            raise Stopped(stopped)
        if failure:
            raise RunFailure(failure)
        return summary

    def _supervise(self) -> str | None:
        """Wait for the plant and the controller; the first failure's description, or None."""
        cfg = self.cfg
        grace = cfg.frame_timeout_s + cfg.safe_run_s + 10.0
        failure, failed_at = None, None
        while True:
            running = [r for r in ("plant", "controller") if
                       (r in self.procs and self.procs[r].poll() is None) or (r not in self.procs and r not in self.results)]
            if "controller" in running and self._foreign_controller() is not None:
                running.remove("controller")               # a node on the bus only: no process, no result
            rec = self.procs.get("recorder")
            if rec is not None and rec.poll() is not None and failure is None:
                failure = f"recorder process failed ({_describe_exit(rec.returncode)}): " \
                          f"{_last_line(self.out / 'recorder.log') or 'no message'}"
                for r in running:                          # a run nobody records is stopped at once
                    self._stop(r)
                return failure
            for r in ("plant", "controller"):
                p = self.procs.get(r)
                if p is None:
                    res = self.results.get(r)
                    if res is not None and res.get("status") != "ok" and failure is None:
                        failure = f"{r} process (elsewhere) failed: {res.get('status')}"
                        failed_at = time.monotonic()
                    continue
                if p.poll() is not None and p.returncode != 0 and failure is None:
                    failure = f"{r} process failed ({_describe_exit(p.returncode)}): " \
                              f"{_last_line(self.out / f'{r}.log') or 'no message'}"
                    failed_at = time.monotonic()
            if not running:
                foreign = self._foreign_controller()
                status = self._result("plant").get("status")
                if failure is None and foreign is not None and status != "ok":
                    failure = f"plant process: {status} (the foreign controller, session {foreign.get('session')})"
                return failure
            if failed_at is not None and time.monotonic() - failed_at > grace:
                for r in running:
                    self._stop(r)
                return failure
            time.sleep(0.05)

    def _foreign_controller(self) -> dict | None:
        """The plant's account of the run's controller once the plant is done, when that controller was a foreign
        node (admitted on its first heartbeat, not a bench controller process): no result will come from it."""
        if "controller" not in self.external:
            return None
        p = self.procs.get("plant")
        if p is not None and p.poll() is None:
            return None
        info = self._result("plant").get("controller") or {}
        return info if info.get("node") == "foreign" else None

    def _pressures_from_recording(self, summary: dict) -> None:
        """A plant that died gave no result: its pressure extremes from the truth the recorder kept (the
        summary in the MCAP keeps the plant's figures, none; ``summary.json`` gets these, marked so)."""
        try:
            truth = Reader(self.out / "run.mcap", warn=False).to_arrays("/plant/truth")
        except (OSError, RecordingError, KeyError):
            return
        if not len(truth.get("p_line", ())):
            return
        p = np.concatenate([truth["p_line"], truth["p_cyl"]], axis=1)      # as the plant takes them
        summary["pressure_MPa"] = {"max": float(p.max()) / 1e6, "min_chamber": float(truth["p_cyl"].min()) / 1e6,
                                   "from": "the recording's /plant/truth (the plant gave no result)"}

    # ------------------------------------------------------------------ the summary
    def summary(self, wall_s: float, failure: str | None, stopped: str | None = None) -> dict:
        cfg = self.cfg
        plant = self._result("plant")
        ctl = self._result("controller")
        sim_s = float(plant.get("sim_s", ctl.get("sim_s", 0.0)) or 0.0)
        pt, ct = plant.get("timing", {}), ctl.get("timing", {})
        events = sorted(plant.get("events", []) + ctl.get("events", []), key=lambda e: e.get("t_s", 0.0))

        foreign = self._foreign_controller()
        tracking = ctl.get("tracking", {})
        if foreign is not None:
            tracking = plant.get("tracking_truth", {})
        faults = faulting.merge(faulting.scenario_faults(self.scn), plant.get("fault_windows"),
                                ctl.get("fault_effects"), (plant.get("netem") or []) + (ctl.get("netem") or []),
                                plant.get("live_faults"))
        return {
            "status": "stopped" if stopped else ("ok" if failure is None else "failed"),
            "failure": failure,
            "stopped_by": stopped,
            "energy_kJ": {k: plant.get("energy_kJ", {}).get(k) for k in ("E_PM", "E_IN", "E_OUT")},
            "energy_kJ_detail": plant.get("energy_kJ", {}),
            "energy_measured_kJ": ctl.get("energy_measured_kJ", {}),
            "losses_kJ": plant.get("losses_kJ", {}),
            "tracking": tracking,
            "modes": ctl.get("modes", {}),
            "pressure_MPa": plant.get("pressure_MPa", {}),
            "cavitation_s": plant.get("cavitation_s", {}),
            "timing": {"mode": cfg.time, "sim_s": sim_s, "wall_s": wall_s, "loop_wall_s": ctl.get("loop_wall_s"),
                       "rtf": sim_s / wall_s if wall_s > 0 else None,
                       "period_jitter_us_p99": pt.get("period_jitter_us_p99"),
                       "latency_us_p99": pt.get("latency_us_p99"), "latency_us_p50": pt.get("latency_us_p50"),
                       "overruns": pt.get("overruns", 0),
                       "controller_jitter_us_p99": ct.get("period_jitter_us_p99"),
                       "controller_compute_us_p99": ct.get("compute_us_p99"),
                       "controller_motion_step_us_p99": ct.get("motion_step_us_p99"),
                       "late_motion_steps": ctl.get("late_motion_steps"),
                       "controller_overruns": ct.get("overruns", 0),
                       "scheduling": {"plant": plant.get("scheduling"), "controller": ctl.get("scheduling")},
                       "cpu_s": {r: self._result(r).get("cpu_s") for r in ROLES}},
            "processes": {f"{r}_pid": (self.procs[r].pid if r in self.procs else self._result(r).get("pid"))
                          for r in ROLES}
            | {f"{r}_host": self._result(r).get("host") for r in ("plant", "controller")}
            | {f"{r}_exit": (self.procs[r].returncode if r in self.procs else None) for r in ROLES},
            "process_status": {"plant": plant.get("status"), "controller": ctl.get("status")},
            "controller": {**self._controller_summary(plant, foreign), **self.controller},
            "faults": faults,
            "events": events,
            "safety": plant.get("safety", {"watchdog_trips": None, "relief_events": None}),
            "bus": {"plant": plant.get("bus", {}), "controller": ctl.get("bus", {})},
            "scenario": self.scn.to_dict(),
            **({"live": self._live_result()} if cfg.extra.get("live") else {}),
        }


    def _live_result(self) -> dict:
        """The live server's result, or why there is none (e.g. its port was taken: DIR/live.log)."""
        res = self._result("live")
        if res:
            return res
        p = self.procs.get("live")
        how = _describe_exit(p.returncode) if p is not None and p.returncode is not None else "no result"
        return {"status": f"failed ({how}): {_last_line(self.out / 'live.log') or 'no message'}"}

    def _controller_summary(self, plant: dict, foreign: dict | None) -> dict:
        """The plant's account of the controller session it obeyed and, for a foreign node, what the summary
        cannot know without a controller process (the summary's ``controller`` adds the identity to it)."""
        info = dict(plant.get("controller") or {})
        if foreign is not None:
            info["unknown"] = ["energy_measured_kJ", "modes", "the controller's own timing and bus figures"]
            info["note"] = ("a foreign controller on the bus: no controller process, so nothing from its side; "
                            "tracking is the plant's truth against the scenario's reference over the whole run")
        return info


# ---------------------------------------------------------------------- the command
def default_out_dir(name: str) -> pathlib.Path:
    """``runs/<name>-<time>``, with ``-2``, ``-3``, ... when a run of the same second has it."""
    stamp = _dt.datetime.now().strftime("%Y%m%d-%H%M%S")
    base = pathlib.Path("runs") / f"{pathlib.Path(name).stem}-{stamp}"
    out, n = base, 1
    while out.exists():
        n += 1
        out = base.with_name(f"{base.name}-{n}")
    return out


def print_summary(s: dict, stream=sys.stdout) -> None:
    e, m, tr, tm = s["energy_kJ"], s["energy_measured_kJ"], s["tracking"], s["timing"]

    def f(v, fmt="6.2f"):
        return format(v, fmt) if isinstance(v, (int, float)) else "  n/a"

    print(f"energy [kJ]   plant truth: E_PM {f(e.get('E_PM'))}  E_IN {f(e.get('E_IN'))}  E_OUT {f(e.get('E_OUT'))}",
          file=stream)
    print(f"             from sensors: E_PM {f(m.get('E_PM'))}  E_IN {f(m.get('E_IN'))}  E_OUT {f(m.get('E_OUT'))}",
          file=stream)
    if tr:
        print(f"tracking [mm]: lift RMS {tr['lift_rms_mm']:.2f} max {tr['lift_max_mm']:.2f}, "
              f"tilt RMS {tr['tilt_rms_mm']:.2f} max {tr['tilt_max_mm']:.2f}", file=stream)
    modes = {a: d for a, d in (s.get("modes") or {}).items() if set(d) != {"none"}}
    if modes:
        print("modes [s]: " + "; ".join(f"{a} " + ", ".join(f"{k} {v:.1f}" for k, v in sorted(d.items()))
                                        for a, d in modes.items()), file=stream)
    line = f"timing: {tm['mode']}, {f(tm['sim_s'], '.1f')} s simulated in {f(tm['wall_s'], '.1f')} s wall"
    if tm.get("rtf"):
        line += f" ({tm['rtf']:.2f}x real time)"
    if tm["mode"] == "realtime":
        line += (f"; period jitter p99 {f(tm.get('period_jitter_us_p99'), '.0f')} us, command latency p99 "
                 f"{f(tm.get('latency_us_p99'), '.0f')} us, overruns {tm.get('overruns')}")
    print(line, file=stream)
    c = s.get("controller") or {}
    if c.get("node") == "foreign":
        frames = c.get("frames") or {}
        print(f"controller: a foreign node on the bus, session {c.get('session')} ({c.get('admitted')}); "
              f"{sum(frames.values())} frames taken from it; unknown without a controller process: "
              f"{', '.join(c.get('unknown') or [])}", file=stream)
    sf = s.get("safety") or {}
    print(f"safety: watchdog trips {sf.get('watchdog_trips')}, relief events {sf.get('relief_events')}; "
          f"faults {len(s.get('faults') or [])}", file=stream)
    for v in sf.get("violations") or []:
        print(f"safety violation: {v}", file=stream)
    lv = s.get("live")
    if lv:
        if lv.get("status") != "ok":
            print(f"live: {lv.get('status')}", file=stream)
        else:
            print(f"live: {lv.get('address')}: {sum((lv.get('served') or {}).values())} messages to clients, lost "
                  f"{sum((lv.get('lost') or {}).values())}, client outbox full {lv.get('client_outbox_full_notices')} "
                  f"times; parameter sets {lv.get('parameter_sets')} (refused {lv.get('parameter_refusals')}), "
                  f"faults started {len(lv.get('faults_started') or [])}", file=stream)
    verdict.print_checks(s, stream)


def arguments(ap) -> None:
    ap.description = ("Run a scenario on the bench: plant, controllers and recorder as separate processes over "
                      "the virtual CAN bus (Zenoh).")
    ap.add_argument("scenario", nargs="?", default="circle", help="a built-in name (hil scenarios) or a TOML file")
    ap.add_argument("--out", help="run directory (default runs/<scenario>-<time>)")
    ap.add_argument("--realtime", action="store_true", help="pace the plant by the clock (default: lockstep)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario field")
    ap.add_argument("--params", action="append", default=[], metavar="FILE",
                    help="a parameter overlay file (TOML of dotted machine/data keys, e.g. from hil calibrate), "
                         "after the scenario's [params] and before --set; repeat for more (later wins)")
    ap.add_argument("--fault", action="append", default=[], metavar="SPEC", help="add a fault (hil faults)")
    ap.add_argument("--no-record", action="store_true", help="no recorder process (no run.mcap)")
    ap.add_argument("--no-modbus", action="store_true", help="no Modbus TCP slow I/O")
    ap.add_argument("--hub", metavar="ENDPOINT", help="where the run's Zenoh hub listens (default: a free port on "
                    "127.0.0.1; e.g. tcp/0.0.0.0:7447 for processes on other machines)")
    ap.add_argument("--connect", metavar="ENDPOINT", help="the endpoint the processes connect to (default: the "
                    "hub's; give the hub machine's address when a process runs elsewhere)")
    ap.add_argument("--external", action="append", default=[], choices=ROLES,
                    help="do not start this process: it is started elsewhere with the run's run.json")
    ap.add_argument("--force", action="store_true", help="replace an earlier run in --out (default: refuse it)")
    ap.add_argument("--junit", metavar="FILE", help="write the run and its checks as JUnit XML (for CI servers)")
    ap.add_argument("--live", nargs="?", const=DEFAULT_LIVE, metavar="HOST:PORT",
                    help="serve the run to Foxglove (WebSocket, default 127.0.0.1:8765): its channels at 50 Hz, the "
                         "boom in 3D, the controller's live parameters (docs/live.md)")
    ap.add_argument("-q", "--quiet", action="store_true")


def _raise_stopped(signum, frame):
    raise Stopped(signal.Signals(signum).name)


def _hold_signals() -> dict:
    """Once a stop has begun, further stop signals wait: the processes are stopped in order and the summary and
    the recording are written (SIGKILL still ends everything; the run's processes then stop on their own).
    Returns the handlers it replaced, which the stop puts back when it is done (an ignored SIGINT would be
    inherited by every process the caller starts afterwards)."""
    return {sig: signal.signal(sig, signal.SIG_IGN) for sig in STOP_SIGNALS}


@contextlib.contextmanager
def stop_on_signals():
    """SIGINT, SIGTERM and SIGHUP (Ctrl-C, ``timeout``, CI runners, systemd, a closed terminal) stop the run the
    same way: ``Stopped`` in the main thread, where ``Supervisor.run`` stops the processes in order."""
    old = {sig: signal.signal(sig, _raise_stopped) for sig in STOP_SIGNALS}
    try:
        yield
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def resolve_scenario(source, sets=(), faults=(), controller: str | None = None, record: bool = True,
                     param_files=()):
    """The scenario of a run, checked before anything starts: a built-in name, a TOML file or a resolved
    ``Scenario``; ``param_files`` (``--params`` overlays), ``sets`` (``--set``), ``faults`` (``--fault`` specs) and ``controller`` (``system.controller``,
    last) on it; its run (duration, faults) and its checks (the faults they name, ``record`` for signals).
    Raises ``ParameterError`` (exit 2) naming the field."""
    if isinstance(source, scn_mod.Scenario):
        scn = source
    else:
        sets = [*sets, *([f"system.controller={json.dumps(controller)}"] if controller is not None else [])]
        scn = scn_mod.load(source, sets, validate_fault=validate, param_files=param_files)
    if faults:
        scn = _with_cli_faults(scn, faults)
    scn.run_spec(params.load(scn.params_overrides()))
    verdict.check_run(scn.data["checks"], len(scn.data["faults"]), record, f"scenario {scn.name}: ")
    return scn


def _write_junit(path: str | None, out: pathlib.Path, name: str) -> None:
    """``--junit FILE``: the run as one JUnit test case (its summary.json, or a failed run without one)."""
    if not path:
        return
    try:
        s = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        s = {"status": "failed", "failure": f"no summary.json in {out}"}
    case = verdict.junit_case(s, name, f"hil.run.{name}", properties={"run_dir": out})
    verdict.write_junit(path, "hil run", [case])


def command(a) -> int:
    """``hil run``: 0 success, 1 a run failure, 2 a bad scenario or option (``ParameterError``, one line),
    4 (``hil.verdict.EXIT_CHECK_FAILED``) a check failed, 5 (EXIT_STOPPED) stopped by a signal."""
    scn = resolve_scenario(a.scenario, a.set, a.fault, record=not a.no_record, param_files=a.params)
    if a.junit and pathlib.Path(a.junit).is_dir():
        raise ParameterError(f"--junit {a.junit}: is a directory; give a file name such as junit.xml")
    out = pathlib.Path(a.out) if a.out else default_out_dir(scn.name)
    display = Progress(sys.stdout, quiet=a.quiet)
    with stop_on_signals():
        sup = Supervisor(scn, out, realtime=a.realtime, record=not a.no_record, modbus=not a.no_modbus,
                         progress=lambda t, total: display.show(t / total if total else 0.0,
                                                                f"{t:5.1f}/{total:.1f} s"),
                         hub=a.hub, connect=a.connect, external=a.external, force=a.force, live=a.live)
        d = scn.data
        if not a.quiet:
            who = "the external controller" if "controller" in a.external else registry.describe(sup.controller)
            print(f"hil run {scn.name}: {who}, {d['system']['supply']} supply, "
                  f"{d['load']['mass_kg']:g} kg, {d['trajectory']['kind']}; {sup.cfg.time}; out {out}", flush=True)
            if sup.cfg.extra.get("live"):
                at = sup.cfg.extra["live"]
                where = f"a free port of {at.rsplit(':', 1)[0]} (live.log names it)" if at.endswith(":0") \
                    else f"ws://{at}"
                print(f"hil run: live on {where} (Foxglove: open a connection, Foxglove WebSocket; docs/live.md)",
                      flush=True)
        try:
            s = sup.run()
        except RunFailure as exc:
            display.finish()
            print(f"hil run: {exc}", file=sys.stderr)
            print(f"hil run: logs in {out}/*.log; what was recorded is in {out}/run.mcap", file=sys.stderr)
            _write_junit(a.junit, out, scn.name)
            return 1
        except Stopped as exc:
            display.finish()
            print(f"hil run: stopped by {exc}; processes stopped, summary in {out}/summary.json, what was recorded "
                  f"in {out}/run.mcap", file=sys.stderr)
            _write_junit(a.junit, out, scn.name)
            return EXIT_STOPPED
    display.finish()
    _write_junit(a.junit, out, scn.name)
    if not a.quiet:
        print_summary(s)
        print(f"wrote {out / 'run.mcap'} and {out / 'summary.json'}" + (f"; {a.junit}" if a.junit else ""))
    elif s["verdict"] == "fail":
        verdict.print_checks(s, sys.stderr)
    return verdict.exit_status(s)


def _with_cli_faults(scn, specs):
    scn.data["faults"] = list(scn.data.get("faults") or []) + [parse_cli(s).to_table() for s in specs]
    return scn

"""What the supervisor hands every process of a run (``DIR/run.json``), and what each hands back
(``DIR/<role>.json``). Plain JSON so a process started by hand on another machine can take the same file."""

from __future__ import annotations

import json
import os
import pathlib
import socket
from dataclasses import asdict, dataclass, field

from hil.run import topics

TIME_MODES = ("lockstep", "realtime")


@dataclass
class RunConfig:
    out_dir: str
    scenario_path: str                    # the fully resolved scenario (DIR/scenario.toml)
    endpoint: str                         # the hub's Zenoh endpoint every process connects to
    channel: str = "hil/can0"
    time: str = "lockstep"
    record: bool = True
    # where '/can/raw' comes from: "nodes" (the plant and the controller put every sample they send into their
    # recording batches, so the recorder does not receive the 1 kHz bus) or "bus" (the recorder subscribes to
    # the bus: every frame of anyone, e.g. a process started by hand (--external) or a replay being re-recorded)
    record_can: str = "nodes"
    modbus_port: int | None = None        # the plant's Modbus TCP server (None: none; 0: a port the OS picks, the
    #                                       plant announces it on hil/service/modbus/<port>)
    modbus_host: str = "127.0.0.1"
    watchdog_s: float = 0.05
    heartbeat_s: float = 0.01
    frame_timeout_s: float = 2.0
    stall_limit_s: float = 300.0          # lockstep: how long a peer whose process is alive may be silent
    startup_timeout_s: float = 180.0      # a cold numba cache compiles the plant for ~40-60 s
    safe_run_s: float = 0.5               # after a watchdog trip the plant keeps running this long in safe state
    rt_priority: int = 50                 # SCHED_FIFO priority of the plant (controller: 10 less; lockstep: from period 1), 0: off
    motion_worker: str = "process"        # realtime: the controller's slower tasks in a forked "process" or a "thread"
    scenario_text: str = ""               # the same scenario, carried along for a process on another machine
    links: str = "direct"                 # direct: peers that find each other through the hub (gossip) and
    #                                       link plant <-> controller directly; hub: clients routed by the hub
    # how the board finds the run's controller: "announced" (a bench controller process: the session of its
    # hil/node/controller/<zid> token) or "first_heartbeat" (--external controller: that, or else the first
    # session to send a valid ControllerHeartbeat, trust on first use; a foreign node speaks CAN only,
    # docs/controller-protocol.md)
    controller_admission: str = "announced"
    duration_s: float | None = None       # the run's simulated length and I/O period: what a foreign
    io_period_s: float = 1e-3             # controller needs of the scenario (lockstep: Sync 0 .. n, n = duration / period)
    extra: dict = field(default_factory=dict)

    def zenoh_kwargs(self) -> dict:
        """How a process's session joins the run (``hil.can.config.resolve`` arguments besides connect)."""
        if self.links == "direct":
            return {"mode": "peer", "gossip": True}
        if self.links == "hub":
            return {"mode": "client"}
        raise ValueError(f"links must be 'direct' or 'hub', got {self.links!r}")

    def dump(self, path) -> None:
        pathlib.Path(path).write_text(json.dumps(asdict(self), indent=1))

    @classmethod
    def load(cls, path) -> "RunConfig":
        return cls(**json.loads(pathlib.Path(path).read_text()))

    def scenario_file(self) -> str:
        """The resolved scenario's path; on another machine (no such file) it is written from the text."""
        path = pathlib.Path(self.scenario_path)
        if not path.exists() and self.scenario_text:
            path = pathlib.Path(self.out_dir) / "scenario.toml"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(self.scenario_text)
        return str(path)

    def result_path(self, role: str) -> pathlib.Path:
        return pathlib.Path(self.out_dir) / f"{role}.json"

    def fifo_priority(self, role: str) -> int:
        """The SCHED_FIFO priority of ``role``'s loop, 0 for normal scheduling: the plant ``rt_priority``, the
        controller 10 below it. Lockstep with --live: 0, as the live node keeps pace with the run only when the
        plant and controller ping-pong does not run ahead of it."""
        if self.time == "lockstep" and self.extra.get("live"):
            return 0
        return max(0, self.rt_priority - (10 if role == "controller" else 0))


def _schedule_threads(policy: int, priority: int) -> int:
    """Every thread of this process (Zenoh's I/O threads carry the frames and heartbeats) under ``policy`` at
    ``priority``; the number of threads set. OSError (e.g. PermissionError) when the kernel refuses."""
    threads = 0
    for tid in sorted(int(t) for t in os.listdir("/proc/self/task")):
        try:
            os.sched_setscheduler(tid, policy, os.sched_param(priority))
            threads += 1
        except ProcessLookupError:                 # a thread that ended meanwhile
            continue
    return threads


def realtime_priority(priority: int) -> str:
    """Run this process under SCHED_FIFO at ``priority`` (Linux; needs CAP_SYS_NICE): what a HIL bench's
    real-time tasks get, so that the recorder and the rest of the machine cannot delay a 1 ms period (realtime)
    or a wake-up of the lockstep ping-pong between plant and controller.
    Returns what was done, for the result."""
    if priority <= 0:
        return "normal scheduling (rt_priority 0)"
    try:
        threads = _schedule_threads(os.SCHED_FIFO, priority)
    except (AttributeError, OSError) as exc:
        return f"normal scheduling: SCHED_FIFO refused ({exc})"
    return f"SCHED_FIFO priority {priority} ({threads} threads)"


def normal_priority() -> None:
    """Every thread of this process back to normal scheduling: a node that is done with its loop does not
    keep SCHED_FIFO while it closes its sessions (a thread that spun there would starve the recorder and
    the supervisor)."""
    try:
        _schedule_threads(os.SCHED_OTHER, 0)
    except (AttributeError, OSError):
        return


def cpu_seconds() -> float:
    """CPU time this process has used (user + system, all threads, and its children waited for: the
    controller's motion worker process): the cost of a run that does not depend on what else the machine is
    doing."""
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


def write_result(cfg: RunConfig, role: str, result: dict, session=None, deliver_s: float = 2.0) -> None:
    """A process's result: to the run directory (written atomically: a reader never sees half of it) and,
    with ``session``, to the supervisor over Zenoh (``hil/result/<role>``, acknowledged), which is how a
    process started on another machine reports."""

    body = json.dumps({"pid": os.getpid(), "host": socket.gethostname(), "cpu_s": cpu_seconds(), **result},
                      indent=1, default=float)
    path = cfg.result_path(role)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(body)
    os.replace(tmp, path)
    if session is not None:
        topics.deliver(session, f"{topics.RESULT}/{role}", body.encode(), f"{topics.RESULT}/ack/{role}", deliver_s)


def read_result(cfg: RunConfig, role: str) -> dict | None:
    path = cfg.result_path(role)
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None

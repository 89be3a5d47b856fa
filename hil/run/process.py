"""What the plant and the controller processes of a run share: their set-up from ``run.json``, their bus,
signals, pacing and their ``main``."""

from __future__ import annotations

import contextlib
import cProfile
import ctypes
import gc
import os
import signal
import sys
import time
import traceback

import can

from hil import scenario as scn_mod
from hil.can import zenoh_bus
from hil.run import topics
from hil.run.config import RunConfig, normal_priority
from machine import params

SUPERVISOR_PID_ENV = "HIL_SUPERVISOR_PID"
_PR_SET_PDEATHSIG = 1
_stopped_by: str | None = None


class Stop(Exception):
    """SIGINT / SIGTERM / SIGHUP: from the supervisor, or this process's own when the supervisor died."""


def _on_signal(signum, frame):
    global _stopped_by
    if _stopped_by is not None:         # a stop is under way (the supervisor's SIGTERM and its death both come):
        return                          # it runs to its end
    _stopped_by = signal.Signals(signum).name
    raise Stop(_stopped_by)


def stopped_by() -> str | None:
    """The signal that stopped this process, None while it runs on."""
    return _stopped_by


def wrap_up_s(normal_s: float) -> float:
    """How long a node waits for an acknowledgement while it finishes: ``normal_s``, or 0.5 s when a signal stops
    it (the supervisor or the recorder may be gone: a stopped node ends within a second)."""
    return 0.5 if _stopped_by is not None else normal_s


def die_with_supervisor() -> None:
    """SIGTERM to this process when the supervisor that started it dies, even by SIGKILL (Linux:
    prctl(PR_SET_PDEATHSIG)); the supervisor names itself in ``HIL_SUPERVISOR_PID``. A node started by hand
    (``--external``) has none: it watches the supervisor's liveliness token instead (``Node._join``)."""
    pid = int(os.environ.get(SUPERVISOR_PID_ENV) or 0)
    if not pid:
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
    except (OSError, AttributeError):
        pass
    if os.getppid() != pid:                              # it died before the prctl took
        os.kill(os.getpid(), signal.SIGTERM)


def wait_until(deadline: float) -> None:
    """Sleep until the monotonic ``deadline``. No spin: under ``realtime_loop`` the timer slack is 1 us and
    SCHED_FIFO threads wake on time, while a spinning process takes the CPU the others need (2 cores, 3
    processes: with a 0.3 ms spin the realtime plant used 16.3 s of CPU for 17 s, without 11.2 s; plant period
    jitter p99 118 -> 52 ms, overruns 3816 -> 2126)."""
    while (left := deadline - time.monotonic()) > 0.0:
        time.sleep(left)


def while_alive(wait, timeout: float, session, peer: str, limit_s: float):
    """Lockstep: ``wait(timeout)`` again as long as the ``peer`` process is alive (its liveliness token) and
    silent for less than ``limit_s`` in all. In lockstep a slow peer is not a lost one: a cold numba cache
    compiles the plant's kernel at its first step and the MBC's at its first motion step (~1 min on a new
    machine). Re-raises the wait's TimeoutError, saying which, when the peer is gone or past the limit."""
    start = time.monotonic()
    while True:
        try:
            return wait(timeout)
        except TimeoutError as exc:
            silent = time.monotonic() - start
            gone = peer not in topics.present(session, 0.5)
            if gone or silent >= limit_s:
                why = (f"the {peer} process is gone" if gone else
                       f"the {peer} process is alive but silent for {silent:.0f} s")
                raise type(exc)(f"{exc}; {why}") from None


@contextlib.contextmanager
def realtime_loop():
    """What a 1 ms loop wants from CPython and Linux: the cyclic garbage collector off (everything allocated
    so far frozen; the loops free their objects by reference counting), a 1 us timer slack (sleeps end on
    time without spinning). Restored afterwards."""
    gc.collect()
    gc.freeze()
    was = gc.isenabled()
    gc.disable()
    _timer_slack_ns(1000)
    try:
        yield
    finally:
        if was:
            gc.enable()
        gc.unfreeze()


def _timer_slack_ns(ns: int) -> bool:
    """prctl(PR_SET_TIMERSLACK) for this thread (Linux); False where it is not available."""
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(29, int(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


class Node:
    """A run's process: the resolved scenario, its parameters and RunSpec, the bench bus (a ZenohBus on the
    run's hub, stamped with ``clock``: simulated time in lockstep) and its link to the recorder."""

    role = ""

    def _join(self, cfg: RunConfig, clock) -> None:
        self.cfg = cfg
        self.lockstep = cfg.time == "lockstep"
        self.scn = scn_mod.load(cfg.scenario_file())
        self.P = params.load(self.scn.params_overrides())
        self.spec = self.scn.run_spec(self.P)
        # lockstep: nothing is lost, a slow node slows the run; realtime: a congested link drops
        congestion = "block" if self.lockstep else "drop"
        self.bus = can.Bus(interface="zenoh", channel=cfg.channel, connect=cfg.endpoint, **cfg.zenoh_kwargs(),
                           congestion=congestion, clock=clock, connect_timeout=30.0)
        self.session = self.bus.session
        self._supervisor_watch = topics.watch_supervisor(self.session, lambda: os.kill(os.getpid(), signal.SIGTERM))
        self.rec = topics.RecordingLink(self.session, self.role, cfg.record, drop=not self.lockstep)
        if cfg.record and taps_can(cfg):
            rec = self.rec
            self.bus.tap = lambda sample, ts: rec.publish(topics.CAN_SAMPLE, int(round(ts * 1e9)), sample)


def taps_can(cfg: RunConfig) -> bool:
    """Whether the nodes record the CAN samples they send (``RunConfig.record_can``): they go with the node's
    records of the period, and the recorder does not receive the 1 kHz bus (in realtime their log time is the
    batch's arrival, at most a period after the bus's)."""
    if cfg.record_can not in ("nodes", "bus"):
        raise ValueError(f"record_can must be 'nodes' or 'bus', got {cfg.record_can!r}")
    return cfg.record_can == "nodes"


def _run(role: str, node) -> None:
    """``node.run()``; with ``HIL_PROFILE_DIR=DIR`` (developers) under cProfile, written to DIR/<role>.prof."""
    prof_dir = os.environ.get("HIL_PROFILE_DIR")
    if not prof_dir:
        node.run()
        return
    prof = cProfile.Profile()
    try:
        prof.runcall(node.run)
    finally:
        os.makedirs(prof_dir, exist_ok=True)
        prof.dump_stats(os.path.join(prof_dir, f"{role}.prof"))


def cooperative_main(role: str, make, stop, argv=None) -> int:
    """``python -m <module> DIR/run.json`` of a node that ends its own loop (the recorder, the live server):
    SIGTERM, SIGINT and SIGHUP call ``stop(node)``, and ``node.run()`` returns once it has closed what it
    writes. 0 done, 1 failed (the reason on the last stderr line), 2 bad usage. ``HIL_PROFILE_DIR=DIR``
    writes a cProfile of the loop to DIR/<role>.prof."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(f"usage: python -m {make.__module__} DIR/run.json", file=sys.stderr)
        return 2
    die_with_supervisor()
    cfg = RunConfig.load(argv[0])
    try:
        node = make(cfg)
    except Exception as exc:
        traceback.print_exc()
        print(f"{role}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, lambda signum, frame: stop(node))
    try:
        _run(role, node)
    except Exception as exc:
        traceback.print_exc()
        print(f"{role}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0


def node_main(role: str, make, argv=None) -> int:
    """``python -m hil.run.<role> DIR/run.json``: 0 done, 1 failed (the reason on the last stderr line),
    2 bad usage, 130 stopped by a signal (the supervisor's SIGTERM, or its death). ``HIL_PROFILE_DIR=DIR`` writes a cProfile of the run to
    DIR/<role>.prof."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(f"usage: python -m hil.run.{role} DIR/run.json", file=sys.stderr)
        return 2
    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, _on_signal)
    die_with_supervisor()
    cfg = RunConfig.load(argv[0])
    try:
        node = make(cfg)
        _run(role, node)
    except Stop as exc:
        print(f"{role}: stopped by {exc}", file=sys.stderr)
        return 130
    except Exception as exc:
        if _stopped_by is not None:                      # the Stop surfaced as another exception, e.g. numba's
            print(f"{role}: stopped by {_stopped_by}", file=sys.stderr)     # SystemError when it came mid-call
            return 130
        if not isinstance(exc, TimeoutError):            # a timeout's message says all there is
            traceback.print_exc()
        print(f"{role}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:                                             # a node that failed before closing its bus
        normal_priority()
        zenoh_bus.shutdown_all()
    return 0

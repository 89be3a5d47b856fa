"""What the plant and the controller processes of a run share: their set-up from ``run.json``, their bus,
signals, pacing and their ``main``."""

from __future__ import annotations

import os
import signal
import sys
import time
import traceback

from hil.run import topics
from hil.run.config import RunConfig


class Stop(Exception):
    """SIGINT / SIGTERM from the supervisor."""


def _on_signal(signum, frame):
    raise Stop(signal.Signals(signum).name)


def wait_until(deadline: float, spin_s: float = 3e-4) -> None:
    """Sleep until ``spin_s`` before the monotonic ``deadline``, then spin (sleep alone overshoots ~0.1 ms)."""
    while True:
        left = deadline - time.monotonic()
        if left <= 0.0:
            return
        if left > spin_s:
            time.sleep(left - spin_s)


class Node:
    """A run's process: the resolved scenario, its parameters and RunSpec, the bench bus (a ZenohBus on the
    run's hub, stamped with ``clock``: simulated time in lockstep) and its link to the recorder."""

    role = ""

    def _join(self, cfg: RunConfig, clock) -> None:
        import can

        from hil import params
        from hil import scenario as scn_mod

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
        self.rec = topics.RecordingLink(self.session, self.role, cfg.record, drop=not self.lockstep)


def node_main(role: str, make, argv=None) -> int:
    """``python -m hil.run.<role> DIR/run.json``: 0 done, 1 failed (the reason on the last stderr line),
    2 bad usage, 130 stopped by a signal. ``HIL_PROFILE_DIR=DIR`` writes a cProfile of the run to
    DIR/<role>.prof."""
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 1:
        print(f"usage: python -m hil.run.{role} DIR/run.json", file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    cfg = RunConfig.load(argv[0])
    try:
        node = make(cfg)
        prof_dir = os.environ.get("HIL_PROFILE_DIR")
        if prof_dir:                                     # developers: cProfile of the node's loop
            import cProfile

            prof = cProfile.Profile()
            try:
                prof.runcall(node.run)
            finally:
                prof.dump_stats(os.path.join(prof_dir, f"{role}.prof"))
        else:
            node.run()
    except Stop as exc:
        print(f"{role}: stopped by {exc}", file=sys.stderr)
        return 130
    except Exception as exc:
        if not isinstance(exc, TimeoutError):            # a timeout's message says all there is
            traceback.print_exc()
        print(f"{role}: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    return 0

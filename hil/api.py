"""The bench from Python: run a scenario on it and get its figures, its checks and its verdict.

    from hil import api

    r = api.run("circle", sets=["run.duration_s=4", "load.mass_kg=200"],
                faults=["valve_stuck_closed:lift.PA.5@2-3"], controller="mbc_two_act")
    r.verdict, r.summary["tracking"]["lift_max_mm"], r.checks     # 'pass' | 'fail' | 'none'
    r.assert_passed()                                              # AssertionError listing the failed checks
    loop = api.load_recording(r.recording).to_arrays("/loop")      # the recorded signals as arrays

``run`` is ``hil run`` without the command line: the same scenario resolution and checks before anything
starts (``hil.run.supervisor.resolve_scenario``: a bad field raises ``ParameterError`` naming it), the same
process stack (``hil.run.supervisor.Supervisor``: plant, controller, recorder), the same summary.json with
its ``checks`` and ``verdict`` (``hil.verdict``). A run that fails (a process died) gives a result with
``status == "failed"`` and the reason in ``failure``; a signal that stops it (Ctrl-C) raises
``hil.run.supervisor.Stopped`` after the processes are stopped. The pytest fixture ``hil_bench``
(``hil.pytest_plugin``) is built on it.
"""

from __future__ import annotations

import json
import os
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from hil import verdict
from hil.run.supervisor import RunFailure, Supervisor, default_out_dir, resolve_scenario
from recordings.reader import Reader

__all__ = ["RunResult", "load_recording", "run"]


@dataclass
class RunResult:
    """A finished run: its directory, summary.json as a dict, the checks and the verdict."""

    out: Path
    summary: dict = field(repr=False)

    @property
    def status(self) -> str:
        """``ok``, ``failed`` or ``stopped``."""
        return self.summary.get("status") or "failed"

    @property
    def failure(self) -> str | None:
        """Why the run failed (which process and why), None when it did not."""
        return self.summary.get("failure")

    @property
    def checks(self) -> list[dict]:
        """The scenario's checks on this run: name, what, limit, value, passed (and error)."""
        return self.summary.get("checks") or []

    @property
    def verdict(self) -> str:
        """``pass``, ``fail`` or ``none`` (no checks)."""
        return self.summary.get("verdict") or "none"

    @property
    def recording(self) -> Path | None:
        """The run's MCAP recording (None for a run without one)."""
        path = self.out / "run.mcap"
        return path if path.is_file() else None

    @property
    def passed(self) -> bool:
        """The run went well and no check failed."""
        return self.status == "ok" and self.verdict != "fail"

    @property
    def exit_status(self) -> int:
        """What ``hil run`` would exit with: 0, 1 (the run failed) or 4 (a check failed)."""
        return verdict.exit_status(self.summary)

    def check(self, name: str) -> dict:
        """One check by its name (KeyError naming the checks there are)."""
        for c in self.checks:
            if c["name"] == name:
                return c
        raise KeyError(f"no check {name!r}; checks: {', '.join(c['name'] for c in self.checks) or 'none'}")

    def assert_passed(self) -> None:
        """Raise AssertionError saying why unless the run went well and every check passed."""
        if self.status != "ok":
            raise AssertionError(f"the run {self.status}: {self.failure or self.summary.get('stopped_by')} "
                                 f"(logs in {self.out})")
        failed = [verdict.check_text(c) for c in self.checks if not c["passed"]]
        if failed:
            raise AssertionError(f"{len(failed)} of {len(self.checks)} checks failed: " + "; ".join(failed))

    @classmethod
    def of(cls, out: str | os.PathLike) -> RunResult:
        """The result of a run directory from its summary.json (a run without one: failed)."""
        out = Path(out)
        try:
            summary = json.loads((out / "summary.json").read_text())
        except (OSError, ValueError):
            summary = {"status": "failed", "failure": f"no summary.json in {out}"}
        return cls(out, summary)


def run(scenario="circle", *, sets: Sequence[str] = (), faults: Sequence[str] = (), controller: str | None = None,
        out: str | os.PathLike | None = None, realtime: bool = False, record: bool = True, force: bool = False,
        progress=None, stream=None, **bench) -> RunResult:
    """Run ``scenario`` on the bench and return its result.

    ``scenario``: a built-in name, a TOML file or a ``hil.scenario.Scenario``; ``sets``: ``--set`` overrides
    (``"load.mass_kg=200"``); ``faults``: ``--fault`` specs (``"sensor_bias:p.lift.A@1-2,bias_Pa=5e5"``);
    ``controller``: the controller under test (``system.controller``, after the overrides); ``out``: the run
    directory (default ``runs/<scenario>-<time>``; an earlier run there is replaced only with ``force``);
    ``realtime``: the plant paced by the clock; ``record``: write run.mcap (signal checks need it);
    ``progress(t, total)``: called as the run goes on; ``stream``: where the supervisor's notes go (default
    stdout); ``bench``: further ``Supervisor`` options (``modbus``, ``hub``, ``connect``, ``external``).
    """
    scn = resolve_scenario(scenario, sets, faults, controller, record)
    out = Path(out) if out is not None else default_out_dir(scn.name)
    sup = Supervisor(scn, out, realtime=realtime, record=record, progress=progress,
                     stream=sys.stdout if stream is None else stream, force=force, **bench)
    try:
        sup.run()
    except RunFailure:
        pass                                  # summary.json says how it failed
    return RunResult.of(out)


def load_recording(path: str | os.PathLike) -> Reader:
    """A run's recording (``run.mcap``, or its run directory) as a ``recordings.reader.Reader``: channels,
    ``to_arrays(topic)`` (a channel's fields as arrays), ``events()``, ``summary()``, ``metadata``."""
    path = Path(path)
    return Reader(path / "run.mcap" if path.is_dir() else path)

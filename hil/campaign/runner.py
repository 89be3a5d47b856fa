"""One campaign run: its key and id, and the run itself on the in-process loop or on ``hil run``'s processes.

``run_one`` is what a worker process or a Dask worker calls; it writes DIR/runs/<id>/scenario.toml, run.mcap
and summary.json (``hil run``'s summary with the scenario's checks and verdict, plus a ``campaign`` entry) and
returns the run's results.csv row.
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import re
import time
from pathlib import Path

from controllers import registry
from hil import scenario as scn_mod
from hil import verdict
from hil.campaign.results import row_of
from hil.lockstep import ClosedLoop, summary, write_recording
from hil.run import faulting
from hil.run.supervisor import RunFailure, Stopped, Supervisor
from machine import faults as F
from machine import layout as L
from machine import params


def run_key(scenario_data: dict, runner: str, repeat: int, machine: dict) -> str:
    """What decides a run's figures, hashed: the resolved scenario, the machine's resolved parameters
    (``machine``: machine/data with the run's overlays and overrides, so an edited data file is a new run),
    the controller's identity (its version and source hash: a changed controller is a new run), the runner
    and the repeat."""
    ident = registry.identity(registry.resolve(scenario_data["system"]["controller"]), scenario_data["controller"])
    key = json.dumps({"scenario": scenario_data, "machine": machine,
                      "controller": {k: ident[k] for k in ("version", "source_hash")},
                      "runner": runner, "repeat": repeat}, sort_keys=True, default=str)
    return hashlib.sha1(key.encode()).hexdigest()[:8]


def run_id(name: str, key: str) -> str:
    """The run's directory name: its readable name and its key."""
    return f"{re.sub(r'[^A-Za-z0-9.+-]+', '-', name).strip('-')[:60] or 'run'}-{key}"


class Probe:
    """What the plant process measures in ``hil run``, for an in-process loop: relief events, the true peak
    and lowest chamber pressure, and per fault window (``hil.run.faulting.WindowStats``). ``after_step`` is
    the loop's ``ClosedLoop.run(after_step=...)``."""

    def __init__(self, loop):
        self.loop, self.s, self.L = loop, loop.plant.s, L
        self.windows = faulting.WindowStats()
        self.relief_events, self._open = 0, False
        self._relief = self.s[L.S_RELIEF:L.S_RELIEF + 3].copy()
        self.p_max, self.p_min = -math.inf, math.inf
        self._seen = 0

    def after_step(self) -> None:
        events = self.loop.fault_events
        for ev in events[self._seen:]:          # the faults that started or ended with this period
            self.windows.on_event(ev, self.relief_events, 0)
        self._seen = len(events)
        s, L = self.s, self.L
        rel = s[L.S_RELIEF:L.S_RELIEF + 3]
        opened = bool((rel > self._relief).any())
        self._relief[:] = rel
        if opened and not self._open:
            self.relief_events += 1
        self._open = opened
        p_cyl = s[L.S_P_CYL:L.S_P_CYL + 4]
        p = max(float(p_cyl.max()), float(s[L.S_P_LINE:L.S_P_LINE + 2].max()))
        self.p_max = max(self.p_max, p)
        self.p_min = min(self.p_min, float(p_cyl.min()))
        if self.windows.active:
            self.windows.sample(p / 1e6)


def _run_inprocess(scn, out: Path) -> dict:
    """The run on hil.lockstep, with the bench summary's fields (truth pressures, reliefs, fault effects) and the
    scenario's checks on it and on the recording it writes."""

    P = params.load(scn.params_overrides())
    faults = F.parse_all(scn.data["faults"])
    loop = ClosedLoop(scn.run_spec(P), P, faults=faults, sensors=True)
    probe = Probe(loop)
    r = loop.run(after_step=probe.after_step)
    write_recording(r, out / "run.mcap")
    s = {"status": "ok", "failure": None, **summary(r)}
    dt = float(r.t[1] - r.t[0]) if len(r.t) > 1 else loop.plant.io_period
    s["pressure_MPa"] = {"max": probe.p_max / 1e6, "min_chamber": probe.p_min / 1e6}
    s["safety"] = {"watchdog_trips": 0, "relief_events": probe.relief_events, "foreign_command_frames": {},
                   "violations": [], "violation_count": 0,                  # one process: no bus, no foreign node
                   "relief_volume_l": (loop.plant.s[L.S_RELIEF:L.S_RELIEF + 3] * 1e3).tolist()}
    s["faults"] = faulting.merge(faults, probe.windows.finish(probe.relief_events, 0),
                                 faulting.tracking_effects(faults, r.log, dt), [])
    s["events"] = [faulting.event_record(ev, "plant") for ev in r.extra["fault_events"]]
    s["scenario"] = scn.to_dict()
    return verdict.apply(s, out / "run.mcap")


def _run_bench(scn, out: Path) -> dict:
    try:                                        # force: the campaign owns its run directories (a rerun replaces)
        return Supervisor(scn, out, progress=None, stream=io.StringIO(), force=True).run()
    except Stopped:
        raise KeyboardInterrupt from None
    except RunFailure as e:
        try:
            return json.loads((out / "summary.json").read_text())
        except (OSError, ValueError):
            return {"status": "failed", "failure": str(e)}


def run_one(task: dict) -> dict:
    """Run one campaign run (a ``executors.task`` dict) into its directory; returns its results.csv row.
    Picklable, for worker processes and Dask workers; a failing run gives a failed row, never an exception."""
    out = Path(task["out"])
    out.mkdir(parents=True, exist_ok=True)
    (out / "summary.json").unlink(missing_ok=True)
    (out / "scenario.toml").write_text(task["scenario_toml"])
    t0 = time.perf_counter()
    try:
        scn = scn_mod.load(out / "scenario.toml", validate_fault=F.validate)
        scn.name = task["name"]
        s = _run_bench(scn, out) if task["runner"] == "bench" else _run_inprocess(scn, out)
    except KeyboardInterrupt:
        raise
    except Exception as e:                      # noqa: BLE001 - a run's failure is its row, not the campaign's
        s = {"status": "failed", "failure": f"{type(e).__name__}: {e}"}
    s["campaign"] = {k: task[k] for k in ("campaign", "id", "name", "runner", "sets", "faults", "repeat", "group")}
    s["campaign"]["wall_s"] = time.perf_counter() - t0
    tmp = out / "summary.json.tmp"
    tmp.write_text(json.dumps(s, indent=1, default=float))
    tmp.replace(out / "summary.json")
    return row_of(s)


def finished(run_dir: Path, rid: str) -> dict | None:
    """The summary of a run that ran before into ``run_dir`` (None if it did not, or another run did)."""
    try:
        s = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    return s if (s.get("campaign") or {}).get("id") == rid else None

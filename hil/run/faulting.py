"""Which process injects which fault of a run, and what a fault did.

Faults act where they happen: the plant process injects plant, board and sensor faults
(``plant_rt.faults.FaultInjector``) and the bus faults on frames the board sends; the controller process
the bus faults on frames the controllers send and the controller host's timing faults
(``machine.faults.TimingFaults``). A CAN fault on every frame (``*``) acts on both sides. ``Sync``/``SyncAck``,
the lockstep protocol of the bench, are never faulted.
"""

from __future__ import annotations

import math

import numpy as np

from hil.meter import tracking
from machine import faults as F
from machine.can.catalogue import FRAMES


def scenario_faults(scn) -> list:
    return F.parse_all(scn.data.get("faults") or [])


def _sender(fault) -> str:
    ident = F.can_id(fault.target)
    if ident is None:
        return "*"
    return next(f.sender for f in FRAMES if f.frame_id == ident)


def bus_faults(faults, side: str) -> list:
    """The CAN faults acting on frames ``side`` ('Board' or 'Controller') sends."""
    return [f for f in faults if f.where == "bus" and _sender(f) in (side, "*")]


def event_record(ev, source: str) -> dict:
    """A FaultEvent as an '/events' record (and a row of a process's result)."""
    return {"kind": ev.event_kind, "t_s": ev.t, "source": source, **ev.fields()}


class WindowStats:
    """Per fault, what the plant did while it was active: peak pressure, relief events, watchdog trips."""

    def __init__(self):
        self.rows: dict[int, dict] = {}
        self.active: set[int] = set()

    def on_event(self, ev, relief_events: int, watchdog_trips: int) -> None:
        row = self.rows.setdefault(ev.index, {"index": ev.index, "kind": ev.kind, "target": ev.target,
                                              "p_max_MPa": -math.inf})
        if ev.edge == "start":
            row["started_s"] = ev.t
            row["_relief0"], row["_wd0"] = relief_events, watchdog_trips
            self.active.add(ev.index)
        else:
            row["ended_s"] = ev.t
            self._close(row, relief_events, watchdog_trips)
            self.active.discard(ev.index)

    def _close(self, row, relief_events, watchdog_trips) -> None:
        if "_relief0" in row:
            row["relief_events"] = relief_events - row.pop("_relief0")
            row["watchdog_trips"] = watchdog_trips - row.pop("_wd0")

    def sample(self, p_max: float) -> None:
        for i in self.active:
            r = self.rows[i]
            if p_max > r["p_max_MPa"]:
                r["p_max_MPa"] = p_max

    def finish(self, relief_events: int, watchdog_trips: int) -> list[dict]:
        for i in list(self.active):
            self._close(self.rows[i], relief_events, watchdog_trips)
        out = []
        for r in self.rows.values():
            r = dict(r)
            if not math.isfinite(r["p_max_MPa"]):
                r["p_max_MPa"] = None
            out.append(r)
        return sorted(out, key=lambda r: r["index"])


def tracking_effects(faults, log: dict, dt: float) -> list[dict]:
    """Per fault, the tracking error while it was active against the second before it [mm]."""

    n = len(log["x"])
    t = np.arange(n) * dt
    out = []
    for f in faults:
        end = f.until_s if f.until_s is not None else t[-1] + dt if n else 0.0
        during = (t >= f.at_s) & (t < end)
        before = (t >= f.at_s - 1.0) & (t < f.at_s)
        row = {"index": f.index}
        for name, mask in (("during", during), ("before", before)):
            if mask.any():
                sub = {k: (v[mask] if k != "moving" else np.ones(mask.sum(), bool)) for k, v in log.items()}
                row[f"tracking_{name}_mm"] = tracking(sub)
        out.append(row)
    return out


def merge(faults, plant_rows, controller_rows, netem_stats, live_started=()) -> list[dict]:
    """summary.json 'faults': one row per fault with what it did: the scenario's, then those started during the
    run from a live client (``live_started``: the plant's rows of them, "started_by": "live")."""
    by = {}
    for f in faults:
        by[f.index] = {"index": f.index, "kind": f.kind, "target": f.target, "at_s": f.at_s, "until_s": f.until_s,
                       "where": f.where, "params": dict(f.params)}
    for r in live_started or []:
        by.setdefault(r["index"], {**r, "where": "plant", "started_by": "live"})
    for rows in (plant_rows, controller_rows, netem_stats):
        for r in rows or []:
            if r.get("index") in by:
                by[r["index"]].update({k: v for k, v in r.items() if k not in ("index", "kind", "target")})
    return [by[i] for i in sorted(by)]

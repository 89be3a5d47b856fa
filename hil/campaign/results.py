"""A campaign's results: the results.csv row of a run's summary.json, and the file."""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any

from machine import faults as F
from machine.params import ParameterError

COLUMNS = ("id", "name", "status", "verdict", "failure", "checks_failed", "runner", "overrides", "faults", "seed",
           "repeat", "controller", "controller_version", "controller_hash", "supply", "load_kg", "speed", "direction",
           "period_s",
           "E_PM_kJ", "E_IN_kJ", "E_OUT_kJ", "E_PM_measured_kJ", "E_IN_measured_kJ", "E_OUT_measured_kJ",
           "lift_rms_mm", "tilt_rms_mm", "lift_max_mm", "tilt_max_mm", "p_max_MPa", "p_min_chamber_MPa",
           "cavitation_lift_s", "cavitation_tilt_s", "watchdog_trips", "watchdog_first_s", "relief_events",
           "relief_volume_l",
           "sim_s", "wall_s", "rtf", "fault_kind", "fault_target", "fault_p_max_MPa", "fault_relief_events",
           "fault_watchdog_trips", "lift_rms_before_mm", "lift_rms_during_mm", "tilt_rms_before_mm",
           "tilt_rms_during_mm")


def _get(d: Any, *keys) -> Any:
    for k in keys:
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def row_of(s: dict) -> dict:
    """The results.csv row of a run's summary."""
    c, scn = s.get("campaign", {}), s.get("scenario") or {}
    faults = s.get("faults") or []
    first = faults[0] if faults else {}
    row = {"id": c.get("id"), "name": c.get("name"), "status": s.get("status"),
           "verdict": s.get("verdict") or "none", "failure": s.get("failure") or "",
           "checks_failed": "; ".join(k["name"] for k in s.get("checks") or [] if not k.get("passed")),
           "runner": c.get("runner"), "overrides": " ".join(c.get("sets") or []),
           "faults": " ".join(fault_text(f) for f in (c.get("faults") or [])), "seed": _get(scn, "run", "seed"),
           "repeat": c.get("repeat"), "group": c.get("group"), "controller": _get(scn, "system", "controller"),
           "controller_version": _get(s, "controller", "version"),
           "controller_hash": _get(s, "controller", "source_hash"),
           "supply": _get(scn, "system", "supply"), "load_kg": _get(scn, "load", "mass_kg"),
           "speed": _get(scn, "trajectory", "speed"), "direction": _get(scn, "trajectory", "direction"),
           "period_s": _get(scn, "trajectory", "period_s")}
    for k in ("E_PM", "E_IN", "E_OUT"):
        row[f"{k}_kJ"] = _get(s, "energy_kJ", k)
        row[f"{k}_measured_kJ"] = _get(s, "energy_measured_kJ", k)
    for k in ("lift_rms_mm", "tilt_rms_mm", "lift_max_mm", "tilt_max_mm"):
        row[k] = _get(s, "tracking", k)
    row["p_max_MPa"], row["p_min_chamber_MPa"] = _get(s, "pressure_MPa", "max"), _get(s, "pressure_MPa", "min_chamber")
    for a in ("lift", "tilt"):
        row[f"cavitation_{a}_s"] = _get(s, "cavitation_s", a)
    row["watchdog_trips"], row["relief_events"] = (_get(s, "safety", k) for k in ("watchdog_trips", "relief_events"))
    trips = [e.get("t_s") for e in s.get("events") or [] if e.get("kind") == "watchdog_trip"]
    row["watchdog_first_s"] = min(trips) if trips else None
    vol = _get(s, "safety", "relief_volume_l")
    row["relief_volume_l"] = sum(vol) if vol else None
    row["sim_s"], row["rtf"] = _get(s, "timing", "sim_s"), _get(s, "timing", "rtf")
    row["wall_s"] = c.get("wall_s")
    row["fault_kind"], row["fault_target"] = first.get("kind"), first.get("target")
    row["fault_p_max_MPa"] = first.get("p_max_MPa")
    row["fault_relief_events"], row["fault_watchdog_trips"] = first.get("relief_events"), first.get("watchdog_trips")
    for a in ("lift", "tilt"):
        row[f"{a}_rms_before_mm"] = _get(first, "tracking_before_mm", f"{a}_rms_mm")
        row[f"{a}_rms_during_mm"] = _get(first, "tracking_during_mm", f"{a}_rms_mm")
    return row


def fault_text(table: dict) -> str:
    """A fault table as one line, as ``hil run --fault`` takes it."""
    try:
        return str(F.parse(table))
    except ParameterError:
        return json.dumps(table)


def write_csv(rows: list[dict], path: Path) -> None:
    """DIR/results.csv: one row per run, the ``COLUMNS`` (empty for None)."""
    with open(path, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=COLUMNS, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: ("" if r.get(k) is None else r.get(k)) for k in COLUMNS})


def read_csv(path: Path) -> list[dict]:
    """The rows of a results.csv, as text."""
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))

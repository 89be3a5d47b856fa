"""Plant-side fault injection: valve, coil driver, sensor and plant-event faults, applied where they happen.

``FaultInjector`` is called by the plant process once per I/O period, before the board steps:

* valves (``valve_stuck_closed``/``_open``, ``valve_slow``): the kernel inputs ``valve_stuck`` and
  ``valve_extra_delay`` (``machine.layout``); the coil and the shaft-angle windows keep working, the poppet
  does not follow (or follows late);
* coil drivers (``coil_no_boost``, ``coil_hold_lost``): the board's driver stage (``plant_rt.coil_drive``);
* sensors: ``SensorBoard.inject`` (raw codes and counts; the drivers decode them as usual);
* plant events: the tip load (``Plant.set_load``), a line leak (input ``line_leak``), the tank pressure.

Several faults on one place combine in index order (the later one wins a field it sets); when the last ends,
the value the place had before the first started is restored. Bus and timing faults are not the plant's:
they are ignored here (``hil.can.netem``, ``machine.faults.TimingFaults``).
"""

from __future__ import annotations

from dataclasses import asdict, replace
from typing import Any, Iterable

from machine import layout as L
from machine.faults import VALVE_NAMES, Fault, FaultError, FaultEvent, Schedule, fault_rng, leak_conductance
from plant_rt.sensors import SensorFault

PLANT_SIDE = ("plant", "board", "sensor")

_SENSOR_FIELDS = {
    "sensor_bias": lambda p: {"bias": p["bias"]},
    "sensor_gain": lambda p: {"gain": p["gain"]},
    "sensor_noise": lambda p: {"noise": p["sigma"]},
    "sensor_stuck": lambda p: {"stuck": True},
    "sensor_dropout": lambda p: {"dropout": True},
    "sensor_spike": lambda p: {"spike": p["amplitude"], "spike_every_s": p.get("every_s") or 0.0,
                               "spike_probability": p.get("probability") or 0.0},
    "sensor_drift": lambda p: {"drift": p["rate"]},
    "encoder_missed_counts": lambda p: {"missed_counts": p["probability"]},
}
_RANDOM_SENSOR_KINDS = ("sensor_spike", "encoder_missed_counts")


class FaultInjector:
    """Starts and ends the plant, board and sensor faults of a run; ``before_period(t)`` once per I/O period.

    ``board`` is needed for coil faults, ``sensors`` (the board's ``SensorBoard`` by default) for sensor
    faults; ``seed`` seeds the random sensor faults (one stream per fault, ``machine.faults.fault_rng``).
    """

    def __init__(self, faults: Iterable[Fault], plant, board=None, sensors=None, seed: int = 0):
        self.faults = [f for f in faults if f.where in PLANT_SIDE]
        self.plant, self.board = plant, board
        self.sensors = sensors if sensors is not None else getattr(board, "sensors", None)
        self.seed = seed
        self.common = plant.prm[L.P_COMMON] > 0.5
        for f in self.faults:
            self._check(f)
        self._schedule = Schedule(self.faults)
        self._healthy: dict[tuple, Any] = {}        # place -> its value before the first fault on it

    def _check(self, f: Fault) -> None:
        dvs = f.where == "board" or (f.kind.startswith("valve_") and not f.target.startswith("dhpms."))
        if f.where == "board" and self.board is None:
            raise FaultError(f"fault {f}: coil driver faults need the I/O board")
        if f.where == "sensor" and self.sensors is None:
            raise FaultError(f"fault {f}: sensor faults need the sensor board")
        if self.plant.config.valves == "proportional" and dvs:
            raise FaultError(f"fault {f}: the plant has proportional valves, no DVS valve {f.target}")

    def add(self, f: Fault) -> None:
        """A fault given during the run (a client's, hil/live): checked as the scenario's, then scheduled."""
        if f.where not in PLANT_SIDE:
            raise FaultError(f"fault {f}: a {f.where} fault is not the plant's")
        self._check(f)
        self.faults.append(f)
        self._schedule.add(f)

    # ------------------------------------------------------------------ places
    def _place(self, f: Fault) -> tuple:
        k = f.kind
        if k in ("valve_stuck_closed", "valve_stuck_open"):
            return ("stuck", VALVE_NAMES.index(f.target))
        if k == "valve_slow":
            return ("delay", VALVE_NAMES.index(f.target))
        if k in ("coil_no_boost", "coil_hold_lost"):
            return (k, VALVE_NAMES.index(f.target))
        if k == "load_change":
            return ("load",)
        if k == "line_leak":
            return ("leak", 0 if self.common else int(f.target == "line.B"))
        if k == "tank_pressure":
            return ("tank",)
        return ("sensor", f.target)

    def _get(self, place: tuple) -> Any:
        u, what = self.plant.u, place[0]
        if what == "stuck":
            return float(u[L.U_STUCK + place[1]])
        if what == "delay":
            return float(u[L.U_XDELAY + place[1]])
        if what == "coil_no_boost":
            return bool(self.board.coils.no_boost[place[1]])
        if what == "coil_hold_lost":
            return bool(self.board.coils.hold_lost[place[1]])
        if what == "load":
            return float(u[L.U_MASS])
        if what == "leak":
            return float(u[L.U_LEAK + place[1]])
        if what == "tank":
            return float(u[L.U_TANK])
        return self.sensors.faults[place[1]]

    def _set(self, place: tuple, value: Any) -> None:
        u, what = self.plant.u, place[0]
        if what == "stuck":
            u[L.U_STUCK + place[1]] = value
        elif what == "delay":
            u[L.U_XDELAY + place[1]] = value
        elif what == "coil_no_boost":
            self.board.coils.no_boost[place[1]] = value
        elif what == "coil_hold_lost":
            self.board.coils.hold_lost[place[1]] = value
        elif what == "load":
            self.plant.set_load(value)
        elif what == "leak":
            u[L.U_LEAK + place[1]] = value
        elif what == "tank":
            u[L.U_TANK] = value
        elif value != self.sensors.faults[place[1]]:
            self.sensors.inject(place[1], **asdict(value))

    @staticmethod
    def _value(f: Fault, current: Any) -> Any:
        """The place's value with fault ``f`` on top of ``current``."""
        k, p = f.kind, f.params
        if k == "valve_stuck_closed":
            return 0.0
        if k == "valve_stuck_open":
            return 1.0
        if k == "valve_slow":
            return p["extra_delay_ms"] * 1e-3
        if k in ("coil_no_boost", "coil_hold_lost"):
            return True
        if k == "load_change":
            return p["mass_kg"]
        if k == "line_leak":
            return leak_conductance(p)
        if k == "tank_pressure":
            return p["gauge_Pa"]
        return replace(current, **_SENSOR_FIELDS[k](p))

    # ------------------------------------------------------------------ running
    def before_period(self, t: float | None = None) -> list[FaultEvent]:
        """Start and end the faults due at ``t`` (default: the plant's time, the start of the coming period);
        returns their events: ends of running faults, then starts (a fault that starts and ends in one
        period gives both, in that order)."""
        t = self.plant.t if t is None else t
        started, ended = self._schedule.update(t)
        if not (started or ended):
            return []
        events = []
        touched: dict[tuple, None] = {}
        for f in ended:
            touched[self._place(f)] = None
        for f in started:
            place = self._place(f)
            touched[place] = None
            if place not in self._healthy:
                self._healthy[place] = self._get(place)
            if f.kind in _RANDOM_SENSOR_KINDS:
                self.sensors.set_fault_rng(f.target, fault_rng(self.seed, f))
        before = {place: self._get(place) for place in touched}
        active = self._schedule.active
        for place in touched:
            on = [f for f in active if self._place(f) == place]
            value = self._healthy[place]
            for f in on:
                value = self._value(f, value)
            self._set(place, value)
            if not on:
                del self._healthy[place]
        new = {f.index for f in started}
        for f in [f for f in ended if f.index not in new]:
            events.append(self._end_event(f, t))
        for f in started:
            place = self._place(f)
            details = {**f.params, "was": _plain(before[place]), "now": _plain(self._get(place))}
            if f.kind == "line_leak":
                details["conductance_m3_s_Pa"] = leak_conductance(f.params)
            events.append(FaultEvent(f.kind, f.target, "start", t, details, f.index))
        for f in [f for f in ended if f.index in new]:
            events.append(self._end_event(f, t))
        return events

    def _end_event(self, f: Fault, t: float) -> FaultEvent:
        return FaultEvent(f.kind, f.target, "end", t, {"active_s": t - self._schedule.started_at[f.index],
                                                        "now": _plain(self._get(self._place(f)))}, f.index)

    def active(self) -> list[Fault]:
        """The faults acting now, in index order."""
        return self._schedule.active


def _plain(value: Any) -> Any:
    """A place's value as JSON-friendly data (a SensorFault as its non-default fields)."""
    if isinstance(value, SensorFault):
        healthy = SensorFault()
        return {k: v for k, v in asdict(value).items() if v != getattr(healthy, k)}
    return value

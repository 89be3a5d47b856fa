"""Board-style driver interfaces: one interface per kind of I/O, many backends (as python-can's ``BusABC``).

Each interface is an abstract base class whose public methods speak physical units and channel names
(``machine.catalogue``). A backend implements only the small protected hooks (``_read_*`` returns raw codes,
counts and board timestamps; ``_write_*`` takes commands) — the decoding from raw codes (``Calibration``) and
the estimation (M/T velocity, valve state) live here, so the in-memory backend and the CAN backend give the
same readings from the same raw data. No plant type appears in an interface.

Reads poll: every getter first takes the backend's latest raw sample if it is newer than the last one seen.
Velocity, speed and flow estimates are best when polled every I/O period, but stay correct at any poll rate
thanks to the boards' edge-time capture.

``BoardIO`` bundles one of each (in the manner of OpenHTF plugs): ``io.pressures.read('pressure.lift.A')``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from enum import IntEnum
from typing import Mapping

import numpy as np

from machine import catalogue as ch
from machine.calibration import Calibration
from drivers.estimators import CounterUnwrap, EdgeRate

TWO_PI = 2.0 * math.pi


def _calibration(datasheet) -> Calibration:
    return datasheet if isinstance(datasheet, Calibration) else Calibration.from_datasheet(datasheet)


def _linear(decode) -> tuple[float, float]:
    """(k, c) of a linear code -> value decoding, value = k * code + c (a precomputed fast path)."""
    v0, v1 = (float(np.asarray(decode(np.array([c], dtype=float)))[0]) for c in (0.0, 1.0))
    return v1 - v0, v0


class _Polled(ABC):
    """Keeps the board time of the last raw sample taken."""

    def __init__(self, datasheet: Mapping | Calibration):
        self.cal = _calibration(datasheet)
        self.t_us: int | None = None

    @property
    def timestamp(self) -> float:
        """Board time of the latest sample used [s] (nan before the first)."""
        return math.nan if self.t_us is None else self.t_us * 1e-6

    # counter channels (encoders, flow meters): unwrapped counts and M/T rates from the edge times
    def _init_counters(self, n: int, window) -> None:
        self._unwrap = [CounterUnwrap(self.cal.counter_bits) for _ in range(n)]
        self._rate = [EdgeRate(window.window_s, window.timeout_s) for _ in range(n)]
        self._count = np.zeros(n, dtype=np.int64)

    def _poll_counters(self) -> np.ndarray | None:
        """Take a newer sample of ``_read_counters``; returns the rates [counts/s], or None if nothing new."""
        t_us, raw, edge = self._read_counters()
        if t_us == self.t_us:
            return None
        self.t_us = t_us
        rates = np.empty(len(self._rate))
        for i in range(len(self._rate)):
            c = self._unwrap[i].update(int(raw[i]))
            self._count[i] = c
            e = int(edge[i])
            rates[i] = self._rate[i].update(c, e * 1e-6 if e >= 0 else None, t_us * 1e-6)
        return rates


# ---- sensors -----------------------------------------------------------------------------------------------
class PressureTransducers(_Polled):
    """The 7 pressure channels, gauge Pa (``channels.PRESSURE_NAMES``; short names like 'lift.A' work)."""

    channels = ch.PRESSURE_NAMES

    def __init__(self, datasheet):
        super().__init__(datasheet)
        self._p = np.full(len(self.channels), np.nan)
        self._k, self._c = _linear(lambda code: self.cal.pressure.value(self.cal.pressure_adc.volts(code)))

    @abstractmethod
    def _read_codes(self) -> tuple[int, np.ndarray]:
        """(board time [us], ADC codes in ``channels`` order)."""

    def poll(self) -> None:
        t_us, codes = self._read_codes()
        if t_us != self.t_us:
            self.t_us = t_us
            self._p = self._k * np.asarray(codes, dtype=float) + self._c

    def read_array(self) -> np.ndarray:
        self.poll()
        return self._p.copy()

    def read(self, name: str | int) -> float:
        self.poll()
        return float(self._p[ch.lookup(name, self.channels, "pressure.")])

    def read_all(self) -> dict[str, float]:
        self.poll()
        return dict(zip(self.channels, self._p.tolist()))


class Encoders(_Polled):
    """Cylinder positions [m] from pull-wire encoder counts and velocities [m/s] by the M/T method.

    Incremental: a position is known relative to a reference. ``set_reference(name, x)`` says that the
    cylinder is at ``x`` now (homing); before it, ``position`` is the travel since the board started.
    """

    channels = ch.ENCODER_NAMES

    def __init__(self, datasheet):
        super().__init__(datasheet)
        n = len(self.channels)
        self._init_counters(n, self.cal.encoder_window)
        self._v = np.zeros(n)
        self._ref_count = np.zeros(n, dtype=np.int64)
        self._ref_x = np.zeros(n)
        self._referenced = np.zeros(n, dtype=bool)
        self._dir = np.asarray(self.cal.encoder_direction, dtype=float)

    @abstractmethod
    def _read_counters(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(board time [us], counter registers, last edge times [us] (-1: none yet)) in ``channels`` order."""

    def poll(self) -> None:
        rates = self._poll_counters()
        if rates is not None:
            self._v = self._dir * rates * self.cal.encoder_m_per_count

    def _i(self, name) -> int:
        return ch.lookup(name, self.channels, "encoder.")

    def counts(self, name) -> int:
        """Unwrapped count since the board started."""
        self.poll()
        return int(self._count[self._i(name)])

    def set_reference(self, name, position_m: float) -> None:
        i = self._i(name)
        self.poll()
        self._ref_count[i] = self._count[i]
        self._ref_x[i] = position_m
        self._referenced[i] = True

    def is_referenced(self, name) -> bool:
        return bool(self._referenced[self._i(name)])

    def positions(self) -> np.ndarray:
        self.poll()
        return self._ref_x + self._dir * (self._count - self._ref_count) * self.cal.encoder_m_per_count

    def position(self, name) -> float:
        return float(self.positions()[self._i(name)])

    def velocities(self, window_s: float | None = None) -> np.ndarray:
        """M/T velocities [m/s] over the configured window, or over ``window_s``."""
        self.poll()
        if window_s is None:
            return self._v.copy()
        return np.array([d * r.estimate(window_s) * self.cal.encoder_m_per_count for d, r in zip(self._dir, self._rate)])

    def velocity(self, name, window_s: float | None = None) -> float:
        return float(self.velocities(window_s)[self._i(name)])


class TorqueSpeedSensor(_Polled):
    """The T40B torque flange: torque [N m] (voltage output), speed [rad/s] and shaft angle [rad] from its
    speed pick-up count and reference pulse."""

    def __init__(self, datasheet):
        super().__init__(datasheet)
        w = self.cal.speed_window
        self._unwrap = CounterUnwrap(self.cal.counter_bits)
        self._rate = EdgeRate(w.window_s, w.timeout_s)
        self._torque = math.nan
        self._speed = 0.0
        self._k, self._c = _linear(lambda code: self.cal.torque.value(self.cal.torque_adc.volts(code)))
        self._count = 0
        self._index = None          # unwrapped count at the last reference pulse

    @abstractmethod
    def _read_raw(self) -> tuple[int, int, int, int, int, int]:
        """(board time [us], torque ADC code, pulse counter register, last edge [us], counter register
        latched at the last reference pulse, time of that pulse [us] (-1: none yet))."""

    def poll(self) -> None:
        t_us, code, raw, edge, raw_index, index_us = self._read_raw()
        if t_us == self.t_us:
            return
        self.t_us = t_us
        cal = self.cal
        self._torque = self._k * code + self._c
        c = self._unwrap.update(raw)
        self._count = c
        rate = self._rate.update(c, edge * 1e-6 if edge >= 0 else None, t_us * 1e-6)
        self._speed = rate * cal.shaft_rad_per_count
        self._index = None if index_us < 0 else c - self._unwrap.delta(raw, raw_index)

    def torque(self) -> float:
        self.poll()
        return self._torque

    def speed(self, window_s: float | None = None) -> float:
        """M/T shaft speed [rad/s] over the configured window, or over ``window_s``."""
        self.poll()
        if window_s is None:
            return self._speed
        return self._rate.estimate(window_s) * self.cal.shaft_rad_per_count

    def angle_unwrapped(self) -> float:
        """Shaft angle [rad] continuing over turns, referenced to the reference pulse (nan before the first)."""
        self.poll()
        if self._index is None:
            return math.nan
        return self.cal.index_angle_rad + (self._count - self._index) * self.cal.shaft_rad_per_count

    def angle(self) -> float:
        """Shaft angle in [0, 2 pi) (nan before the first reference pulse)."""
        a = self.angle_unwrapped()
        return a if math.isnan(a) else a % TWO_PI

    def travelled(self) -> float:
        """Angle turned since the board started [rad] (needs no reference pulse)."""
        self.poll()
        return self._count * self.cal.shaft_rad_per_count


class FlowMeters(_Polled):
    """Supply line flows [m^3/s] (M/T over a window) and volumes [m^3] from the meters' pulse counts."""

    channels = ch.FLOW_NAMES

    def __init__(self, datasheet):
        super().__init__(datasheet)
        n = len(self.channels)
        self._init_counters(n, self.cal.flow_window)
        self._origin = np.zeros(n, dtype=np.int64)
        self._q = np.zeros(n)

    @abstractmethod
    def _read_counters(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(board time [us], counter registers, last edge times [us] (-1: none yet)) in ``channels`` order."""

    def poll(self) -> None:
        rates = self._poll_counters()
        if rates is not None:
            self._q = rates * self.cal.flow_m3_per_count

    def _i(self, name) -> int:
        return ch.lookup(name, self.channels, "flow.line.")

    def flows(self, window_s: float | None = None) -> np.ndarray:
        """M/T flows [m^3/s] over the configured window, or over ``window_s`` (up to 2 s: a mean flow).

        A DHPMS line flow pulses and pauses; a short window stretches over the pauses, so the time average
        of the short-window flow is not the mean flow. Energy integrals (E_IN = sum p dV) take volume
        increments (``volumes``), exact to one count, or a long window.
        """
        self.poll()
        if window_s is None:
            return self._q.copy()
        return np.array([r.estimate(window_s) * self.cal.flow_m3_per_count for r in self._rate])

    def flow(self, name, window_s: float | None = None) -> float:
        return float(self.flows(window_s)[self._i(name)])

    def volumes(self) -> np.ndarray:
        """Volume through each meter since the board started or the last ``reset_volume`` [m^3]."""
        self.poll()
        return (self._count - self._origin) * self.cal.flow_m3_per_count

    def volume(self, name) -> float:
        return float(self.volumes()[self._i(name)])

    def counts(self, name) -> int:
        self.poll()
        return int(self._count[self._i(name)])

    def reset_volume(self, name=None) -> None:
        self.poll()
        idx = range(len(self.channels)) if name is None else [self._i(name)]
        for i in idx:
            self._origin[i] = self._count[i]


class Thermometers(_Polled):
    """PT100 oil temperatures [degC]."""

    channels = ch.TEMPERATURE_NAMES

    def __init__(self, datasheet):
        super().__init__(datasheet)
        self._T = np.full(len(self.channels), np.nan)

    @abstractmethod
    def _read_codes(self) -> tuple[int, np.ndarray]:
        """(board time [us], RTD converter codes in ``channels`` order)."""

    def poll(self) -> None:
        t_us, codes = self._read_codes()
        if t_us != self.t_us:
            self.t_us = t_us
            key = tuple(int(c) for c in codes)
            if key != getattr(self, "_key", None):       # a converter result every 20 ms: decode only news
                self._key = key
                self._T = self.cal.rtd.celsius(codes)

    def temperatures(self) -> np.ndarray:
        self.poll()
        return self._T.copy()

    def temperature(self, name) -> float:
        return float(self.temperatures()[ch.lookup(name, self.channels, "temperature.oil.")])


# ---- actuators ---------------------------------------------------------------------------------------------
class ValveState(IntEnum):
    OFF = 0
    BOOST = 1
    HOLD = 2
    FAULT = 3


class ValveDrivers(_Polled):
    """The 48 DVS coil drivers: on/off commands (the board does boost and hold), current readback [A] and the
    state derived from both: OFF, BOOST (boost_s from an on command), HOLD, FAULT (machine/data/sensors.toml
    [diagnosis.coil]). A missing boost shows only if the driver is polled during the boost; a lost hold or a
    current in an off coil show at any poll rate."""

    channels = ch.COIL_NAMES

    def __init__(self, datasheet):
        super().__init__(datasheet)
        n = ch.N_DVS
        self._on = np.zeros(n, dtype=bool)
        self._t_on = np.full(n, -(1 << 62), dtype=np.int64)
        self._t_off = np.full(n, -(1 << 62), dtype=np.int64)
        self._peak = np.zeros(n)
        self._seen_boost = np.zeros(n, dtype=bool)
        self._checked = np.zeros(n, dtype=bool)
        self._no_pull_in = np.zeros(n, dtype=bool)
        self._pending = False                # valves whose boost is still to be checked
        self._i = np.zeros(n)
        self._ik, self._ic = _linear(self.cal.coil_adc.volts)

    @abstractmethod
    def _write_on(self, on: np.ndarray) -> None:
        """Send the on/off command of every valve (bool[48])."""

    @abstractmethod
    def _read_currents(self) -> tuple[int, np.ndarray]:
        """(board time [us], coil current ADC codes in valve order)."""

    def poll(self) -> None:
        t_us, codes = self._read_currents()
        if t_us == self.t_us:
            return
        self.t_us = t_us
        self._i = self._ik * np.asarray(codes, dtype=float) + self._ic
        if not self._pending:
            return
        d = self.cal.coil
        age = t_us - self._t_on
        boost_us = round(d.boost_s * 1e6)
        in_boost = self._on & (age > 0) & (age <= boost_us)
        self._peak = np.where(in_boost, np.maximum(self._peak, self._i), self._peak)
        self._seen_boost |= in_boost
        judge = self._on & (age > boost_us) & self._seen_boost & ~self._checked
        self._no_pull_in |= judge & (self._peak < d.pull_in_min_A)
        self._checked |= judge
        self._pending = bool(np.any(self._on & ~self._checked & (age <= boost_us)))

    # commands
    def set_all(self, on) -> None:
        """New on/off command for all 48 valves (held until the next)."""
        on = np.asarray(on, dtype=bool).reshape(-1)
        if on.size != ch.N_DVS:
            raise ValueError(f"need {ch.N_DVS} valve commands, got {on.size}")
        self.poll()
        now = self.t_us if self.t_us is not None else 0
        rising, falling = on & ~self._on, ~on & self._on
        self._t_on[rising] = now
        self._t_off[falling] = now
        for a in (self._peak, self._seen_boost, self._checked, self._no_pull_in):
            a[rising] = 0
        self._pending = self._pending or bool(rising.any())
        self._on = on.copy()
        self._write_on(on.copy())

    def set(self, valve, on: bool) -> None:
        """One valve by name ('coil.lift.PA.3' or 'lift.PA.3') or number; the others keep their command."""
        cmd = self._on.copy()
        cmd[ch.lookup(valve, self.channels, "coil.")] = bool(on)
        self.set_all(cmd)

    def close_all(self) -> None:
        self.set_all(np.zeros(ch.N_DVS, dtype=bool))

    @property
    def command(self) -> np.ndarray:
        return self._on.copy()

    # readback
    def currents(self) -> np.ndarray:
        self.poll()
        return self._i.copy()

    def current(self, valve) -> float:
        return float(self.currents()[ch.lookup(valve, self.channels, "coil.")])

    def states(self) -> np.ndarray:
        """ValveState of every valve (int array)."""
        self.poll()
        d, i, now = self.cal.coil, self._i, (self.t_us if self.t_us is not None else 0)
        age_on, age_off = now - self._t_on, now - self._t_off
        boost_us, settle_us, off_us = (round(x * 1e6) for x in (d.boost_s, d.settle_s, d.off_settle_s))
        fault_on = self._no_pull_in | (i < d.hold_min_A) | ((age_on > settle_us) & (i > d.hold_max_A))
        on_state = np.where(age_on <= boost_us, ValveState.BOOST,
                            np.where(fault_on, ValveState.FAULT, ValveState.HOLD))
        off_state = np.where((age_off > off_us) & (i > d.off_max_A), ValveState.FAULT, ValveState.OFF)
        return np.where(self._on, on_state, off_state).astype(np.int64)

    def state(self, valve) -> ValveState:
        return ValveState(int(self.states()[ch.lookup(valve, self.channels, "coil.")]))


class PropAmplifiers(ABC):
    """The proportional valves' amplifiers (Rexroth RC module as a V/I stage): command -1..1 per valve."""

    channels = ch.ACTUATORS

    def __init__(self):
        self._cmd = np.zeros(len(self.channels))

    @abstractmethod
    def _write(self, command: np.ndarray) -> None:
        """Send the commands (float[2], lift, tilt, within -1..1)."""

    def set_all(self, command) -> None:
        c = np.clip(np.asarray(command, dtype=float).reshape(-1), -1.0, 1.0)
        if c.size != len(self.channels) or not np.all(np.isfinite(c)):
            raise ValueError(f"need {len(self.channels)} finite commands, got {command!r}")
        self._cmd = c
        self._write(c.copy())

    def set(self, name, command: float) -> None:
        c = self._cmd.copy()
        c[ch.lookup(name, self.channels)] = command
        self.set_all(c)

    def centre(self) -> None:
        self.set_all(np.zeros(len(self.channels)))

    @property
    def command(self) -> np.ndarray:
        return self._cmd.copy()


class DHPMSPortDrive(ABC):
    """The DHPMS board's 18 port valves (valve ``piston*3 + port``): per valve a mode (CLOSED, OPEN, or
    WINDOW: open while the shaft angle is inside [on, off), angles in [0, 2 pi)); the board executes the
    windows against the shaft angle itself (50 us, section 4.4)."""

    CLOSED, OPEN, WINDOW = 0, 1, 2
    n = ch.N_PORT_VALVES

    def __init__(self):
        self._mode = np.zeros(self.n)
        self._on = np.zeros(self.n)
        self._off = np.zeros(self.n)

    @abstractmethod
    def _write(self, mode: np.ndarray, on: np.ndarray, off: np.ndarray) -> None:
        """Send the 18 modes and window angles [rad]."""

    def set_windows(self, mode, on=None, off=None) -> None:
        mode = np.asarray(mode, dtype=float).reshape(-1)
        on = np.zeros(self.n) if on is None else np.asarray(on, dtype=float).reshape(-1)
        off = np.zeros(self.n) if off is None else np.asarray(off, dtype=float).reshape(-1)
        if not (mode.size == on.size == off.size == self.n):
            raise ValueError(f"need {self.n} modes and window angles")
        if not np.all(np.isin(mode, (self.CLOSED, self.OPEN, self.WINDOW))):
            raise ValueError(f"modes must be {self.CLOSED} closed, {self.OPEN} open or {self.WINDOW} window; got {mode}")
        if not (np.all(np.isfinite(on)) and np.all(np.isfinite(off))):
            raise ValueError("window angles must be finite")
        self._mode, self._on, self._off = mode.copy(), on % TWO_PI, off % TWO_PI
        self._write(self._mode.copy(), self._on.copy(), self._off.copy())

    def idle(self) -> None:
        """Every piston open to tank, the line valves closed (the safe DHPMS command)."""
        mode = np.zeros(self.n)
        mode[2::3] = self.OPEN
        self.set_windows(mode)

    @property
    def windows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self._mode.copy(), self._on.copy(), self._off.copy()


class PrimeMover(ABC):
    """The electric prime mover's speed setpoint."""

    def __init__(self):
        self._ref = math.nan

    @abstractmethod
    def _write_speed(self, rad_s: float) -> None:
        """Send the speed setpoint [rad/s]."""

    def set_speed(self, rad_s: float) -> None:
        if not (math.isfinite(rad_s) and rad_s >= 0.0):
            raise ValueError(f"speed setpoint must be finite and >= 0 rad/s; got {rad_s}")
        self._ref = float(rad_s)
        self._write_speed(self._ref)

    def set_rpm(self, rpm: float) -> None:
        self.set_speed(rpm * TWO_PI / 60.0)

    @property
    def setpoint(self) -> float:
        """Last setpoint sent [rad/s] (nan before the first)."""
        return self._ref


class BoardIO(ABC):
    """One of each interface: what a controller process is given."""

    pressures: PressureTransducers
    encoders: Encoders
    torque_speed: TorqueSpeedSensor
    flow: FlowMeters
    thermometers: Thermometers
    valves: ValveDrivers
    prop: PropAmplifiers
    dhpms: DHPMSPortDrive
    prime_mover: PrimeMover

    def poll(self) -> None:
        """Take the latest sample on every sensor interface (call once per I/O period for the best estimates)."""
        for dev in (self.pressures, self.encoders, self.torque_speed, self.flow, self.thermometers, self.valves):
            dev.poll()

    def close(self) -> None:
        """Release the backend (nothing to do in memory)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

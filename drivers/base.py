"""Board-style driver interfaces: one interface per kind of I/O, built once over any backend's link.

As python-can's ``BusABC`` (one abstract class; a backend implements ``_recv_internal`` and ``send``), a
backend is a ``BoardLink`` and supplies only two things: ``receive()``, the board's latest raw frame (a
``RawFrame``: codes, counts, edge times, board time), and ``send(commands, parts)``, the new parts of the
``ActuatorCommands``. The interfaces are concrete classes whose public methods speak physical units and
channel names (``machine.catalogue``); the decoding from raw codes (``Calibration``) and the estimation (M/T
velocity, valve state) live here, so every link (in memory, CAN, replay) gives the same readings from the
same raw data.

Reads poll: every getter first takes the link's latest raw frame if it is newer than the last one taken.
Velocity, speed and flow estimates are best when polled every I/O period, but stay correct at any poll rate
thanks to the boards' edge-time capture.

``BoardIO(link)`` bundles one of each (in the manner of OpenHTF plugs): ``io.pressures.read('pressure.lift.A')``;
what only one backend has (the CAN link's lockstep ``sync``, heartbeat, snapshots) is on ``io.link``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from enum import IntEnum
from typing import Mapping

import numpy as np

from drivers.estimators import CounterUnwrap, EdgeRate
from machine import catalogue as ch
from machine import params
from machine.calibration import Calibration
from machine.frames import ActuatorCommands, RawFrame

TWO_PI = 2.0 * math.pi

#: the parts of ``ActuatorCommands`` (bits of ``BoardLink.send``'s ``parts``): valves_on; spool; dhpms_mode,
#: dhpms_on and dhpms_off; speed_ref
VALVES, SPOOL, DHPMS, SPEED = 1, 2, 4, 8
ALL_PARTS = VALVES | SPOOL | DHPMS | SPEED


class BoardLink(ABC):
    """What a backend supplies: the board's latest raw frame, and the way to its actuators."""

    @abstractmethod
    def receive(self) -> RawFrame | None:
        """The board's latest raw frame (None: none yet). Every getter calls it: it must be cheap."""

    @abstractmethod
    def send(self, commands: ActuatorCommands, parts: int) -> None:
        """Pass the ``parts`` of ``commands`` on to the board (the others stay as the board holds them).
        ``commands`` stays the interfaces' (later writes replace its fields): copy what is kept."""

    @property
    def datasheet(self) -> Mapping:
        """The sensors table the board's codes follow (default: machine/data/sensors.toml, the calibration
        sheet the bench's sensors are built from)."""
        return params.load()["sensors"]

    def close(self) -> None:
        """Release the link (default: nothing to release)."""


def _calibration(datasheet) -> Calibration:
    return datasheet if isinstance(datasheet, Calibration) else Calibration.from_datasheet(datasheet)


def _linear(decode) -> tuple[float, float]:
    """(k, c) of a linear code -> value decoding, value = k * code + c (a precomputed fast path)."""
    v0, v1 = (float(np.asarray(decode(np.array([c], dtype=float)))[0]) for c in (0.0, 1.0))
    return v1 - v0, v0


class _Polled(ABC):
    """Takes the link's raw frames; keeps the board time of the last one taken."""

    def __init__(self, link: BoardLink, datasheet: Mapping | Calibration):
        self._link = link
        self.cal = _calibration(datasheet)
        self.t_us: int | None = None

    def poll(self) -> None:
        """Take the link's latest frame if it is newer than the last one taken."""
        self._use(self._link.receive())

    def _use(self, frame: RawFrame | None) -> None:
        if frame is not None and frame.t_us != self.t_us:
            self.t_us = frame.t_us
            self._decode(frame)

    @abstractmethod
    def _decode(self, frame: RawFrame) -> None:
        """Take a newer frame's codes of this interface."""

    @property
    def timestamp(self) -> float:
        """Board time of the latest sample used [s] (nan before the first)."""
        return math.nan if self.t_us is None else self.t_us * 1e-6

    # counter channels (encoders, flow meters): unwrapped counts and M/T rates from the edge times
    def _init_counters(self, n: int, window) -> None:
        self._unwrap = [CounterUnwrap(self.cal.counter_bits) for _ in range(n)]
        self._rate = [EdgeRate(window.window_s, window.timeout_s) for _ in range(n)]
        self._count = [0] * n                       # unwrapped counts (Python ints: two channels, every period)

    def _rates(self, t_us: int, raw: np.ndarray, edge: np.ndarray) -> list[float]:
        """Unwrap a frame's counter registers (last edge times [us], -1: none yet); returns the rates [counts/s]."""
        self._count = counts = [u.update(r) for u, r in zip(self._unwrap, raw.tolist())]
        now = t_us * 1e-6
        return [r.update(c, e * 1e-6 if e >= 0 else None, now) for r, c, e in zip(self._rate, counts, edge.tolist())]


# ---- sensors -----------------------------------------------------------------------------------------------
class PressureTransducers(_Polled):
    """The 7 pressure channels, gauge Pa (``channels.PRESSURE_NAMES``; short names like 'lift.A' work)."""

    channels = ch.PRESSURE_NAMES

    def __init__(self, link, datasheet):
        super().__init__(link, datasheet)
        self._p = [math.nan] * len(self.channels)          # Python floats: seven channels, every period
        self._k, self._c = _linear(lambda code: self.cal.pressure.value(self.cal.pressure_adc.volts(code)))

    def _decode(self, frame) -> None:
        k, c = self._k, self._c
        self._p = [k * x + c for x in frame.pressure_code.tolist()]

    def read_array(self) -> np.ndarray:
        self.poll()
        return np.array(self._p)

    def read(self, name: str | int) -> float:
        self.poll()
        return float(self._p[ch.lookup(name, self.channels, "pressure.")])

    def read_all(self) -> dict[str, float]:
        self.poll()
        return dict(zip(self.channels, self._p))


class Encoders(_Polled):
    """Cylinder positions [m] from pull-wire encoder counts and velocities [m/s] by the M/T method.

    Incremental: a position is known relative to a reference. ``set_reference(name, x)`` says that the
    cylinder is at ``x`` now (homing); before it, ``position`` is the travel since the board started.
    """

    channels = ch.ENCODER_NAMES

    def __init__(self, link, datasheet):
        super().__init__(link, datasheet)
        n = len(self.channels)
        self._init_counters(n, self.cal.encoder_window)
        self._v = [0.0] * n
        self._ref_count = [0] * n
        self._ref_x = [0.0] * n
        self._referenced = np.zeros(n, dtype=bool)
        self._dir = np.asarray(self.cal.encoder_direction, dtype=float)
        self._dirs = self._dir.tolist()

    def _decode(self, frame) -> None:
        rates = self._rates(frame.t_us, frame.encoder_count, frame.encoder_edge_us)
        m = self.cal.encoder_m_per_count
        self._v = [d * r * m for d, r in zip(self._dirs, rates)]

    def _i(self, name) -> int:
        return ch.lookup(name, self.channels, "encoder.")

    def counts(self, name) -> int:
        """Unwrapped count since the board started."""
        self.poll()
        return self._count[self._i(name)]

    def set_reference(self, name, position_m: float) -> None:
        i = self._i(name)
        self.poll()
        self._ref_count[i] = self._count[i]
        self._ref_x[i] = float(position_m)
        self._referenced[i] = True

    def is_referenced(self, name) -> bool:
        return bool(self._referenced[self._i(name)])

    def positions(self) -> np.ndarray:
        self.poll()
        m = self.cal.encoder_m_per_count
        return np.array([x + d * (c - c0) * m for x, d, c, c0 in zip(self._ref_x, self._dirs, self._count, self._ref_count)])

    def position(self, name) -> float:
        return float(self.positions()[self._i(name)])

    def velocities(self, window_s: float | None = None) -> np.ndarray:
        """M/T velocities [m/s] over the configured window, or over ``window_s``."""
        self.poll()
        if window_s is None:
            return np.array(self._v)
        return np.array([d * r.estimate(window_s) * self.cal.encoder_m_per_count for d, r in zip(self._dir, self._rate)])

    def velocity(self, name, window_s: float | None = None) -> float:
        return float(self.velocities(window_s)[self._i(name)])


class TorqueSpeedSensor(_Polled):
    """The T40B torque flange: torque [N m] (voltage output), speed [rad/s] and shaft angle [rad] from its
    speed pick-up count and reference pulse."""

    def __init__(self, link, datasheet):
        super().__init__(link, datasheet)
        w = self.cal.speed_window
        self._unwrap = CounterUnwrap(self.cal.counter_bits)
        self._rate = EdgeRate(w.window_s, w.timeout_s)
        self._torque = math.nan
        self._speed = 0.0
        self._k, self._c = _linear(lambda code: self.cal.torque.value(self.cal.torque_adc.volts(code)))
        self._count = 0
        self._index = None          # unwrapped count at the last reference pulse

    def _decode(self, frame) -> None:
        """The torque code, the pulse counter register and its last edge [us], the register latched at the
        last reference pulse and the time of that pulse [us] (-1: none yet)."""
        raw, edge = int(frame.shaft_count), int(frame.shaft_edge_us)
        self._torque = self._k * int(frame.torque_code) + self._c
        c = self._unwrap.update(raw)
        self._count = c
        rate = self._rate.update(c, edge * 1e-6 if edge >= 0 else None, frame.t_us * 1e-6)
        self._speed = rate * self.cal.shaft_rad_per_count
        self._index = (None if int(frame.shaft_index_us) < 0 else
                       c - self._unwrap.delta(raw, int(frame.shaft_index_count)))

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

    def __init__(self, link, datasheet):
        super().__init__(link, datasheet)
        n = len(self.channels)
        self._init_counters(n, self.cal.flow_window)
        self._origin = [0] * n
        self._q = [0.0] * n

    def _decode(self, frame) -> None:
        m = self.cal.flow_m3_per_count
        self._q = [r * m for r in self._rates(frame.t_us, frame.flow_count, frame.flow_edge_us)]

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
            return np.array(self._q)
        return np.array([r.estimate(window_s) * self.cal.flow_m3_per_count for r in self._rate])

    def flow(self, name, window_s: float | None = None) -> float:
        return float(self.flows(window_s)[self._i(name)])

    def volumes(self) -> np.ndarray:
        """Volume through each meter since the board started or the last ``reset_volume`` [m^3]."""
        self.poll()
        m = self.cal.flow_m3_per_count
        return np.array([(c - c0) * m for c, c0 in zip(self._count, self._origin)])

    def volume(self, name) -> float:
        return float(self.volumes()[self._i(name)])

    def counts(self, name) -> int:
        self.poll()
        return self._count[self._i(name)]

    def reset_volume(self, name=None) -> None:
        self.poll()
        idx = range(len(self.channels)) if name is None else [self._i(name)]
        for i in idx:
            self._origin[i] = self._count[i]


class Thermometers(_Polled):
    """PT100 oil temperatures [degC]."""

    channels = ch.TEMPERATURE_NAMES

    def __init__(self, link, datasheet):
        super().__init__(link, datasheet)
        self._T = np.full(len(self.channels), np.nan)
        self._key = None

    def _decode(self, frame) -> None:
        codes = frame.temperature_code
        key = tuple(codes.tolist())
        if key != self._key:                             # a converter result every 20 ms: decode only news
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

    def __init__(self, link, datasheet, commands: ActuatorCommands):
        super().__init__(link, datasheet)
        self._cmd = commands
        n = ch.N_DVS
        self._t_on = np.full(n, -(1 << 62), dtype=np.int64)
        self._t_off = np.full(n, -(1 << 62), dtype=np.int64)
        self._peak = np.zeros(n)
        self._seen_boost = np.zeros(n, dtype=bool)
        self._checked = np.zeros(n, dtype=bool)
        self._no_pull_in = np.zeros(n, dtype=bool)
        self._pending = False                # valves whose boost is still to be checked
        self._watch: list[int] = []          # the valves switched on and not judged yet (the others stay as they are)
        self._i = np.zeros(n)
        self._ik, self._ic = _linear(self.cal.coil_adc.volts)
        self._boost_us = round(self.cal.coil.boost_s * 1e6)

    def _decode(self, frame) -> None:
        t_us = frame.t_us
        self._i = self._ik * frame.coil_code + self._ic           # uint16 codes: exact in float64
        if not self._pending:
            return
        # per valve switched on: its peak current while in boost (age in (0, boost]), then once after the boost
        # whether the peak reached the pull-in current; pending while one is on, not judged and in its boost
        on, i, peak, seen, checked, t_on = self._cmd.valves_on, self._i, self._peak, self._seen_boost, \
            self._checked, self._t_on
        boost_us, pull_in, pending, watch = self._boost_us, self.cal.coil.pull_in_min_A, False, []
        for j in self._watch:
            if not on[j]:                    # off: nothing to judge until it is switched on again
                continue
            age = t_us - int(t_on[j])
            if 0 < age <= boost_us:
                p, x = peak[j], i[j]
                peak[j] = p if p >= x or math.isnan(p) else x     # np.maximum (NaN wins)
                seen[j] = True
            elif age > boost_us and seen[j] and not checked[j]:
                if peak[j] < pull_in:
                    self._no_pull_in[j] = True
                checked[j] = True
            if not checked[j]:
                watch.append(j)
                pending = pending or age <= boost_us
        self._watch = watch
        self._pending = pending

    # commands
    def set_all(self, on) -> None:
        """New on/off command for all 48 valves (held until the next)."""
        on = np.asarray(on, dtype=bool).reshape(-1)
        if on.size != ch.N_DVS:
            raise ValueError(f"need {ch.N_DVS} valve commands, got {on.size}")
        self.poll()
        now = self.t_us if self.t_us is not None else 0
        old = self._cmd.valves_on
        rising, falling = on & ~old, ~on & old
        self._t_on[rising] = now
        self._t_off[falling] = now
        for a in (self._peak, self._seen_boost, self._checked, self._no_pull_in):
            a[rising] = 0
        switched = np.flatnonzero(rising).tolist()
        self._watch += [j for j in switched if j not in self._watch]
        self._pending = self._pending or bool(switched)
        self._cmd.valves_on = on.copy()
        self._link.send(self._cmd, VALVES)

    def set(self, valve, on: bool) -> None:
        """One valve by name ('coil.lift.PA.3' or 'lift.PA.3') or number; the others keep their command."""
        cmd = self._cmd.valves_on.copy()
        cmd[ch.lookup(valve, self.channels, "coil.")] = bool(on)
        self.set_all(cmd)

    def close_all(self) -> None:
        self.set_all(np.zeros(ch.N_DVS, dtype=bool))

    @property
    def command(self) -> np.ndarray:
        return self._cmd.valves_on.copy()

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
        return np.where(self._cmd.valves_on, on_state, off_state).astype(np.int64)

    def state(self, valve) -> ValveState:
        return ValveState(int(self.states()[ch.lookup(valve, self.channels, "coil.")]))


class PropAmplifiers:
    """The proportional valves' amplifiers (Rexroth RC module as a V/I stage): command -1..1 per valve."""

    channels = ch.ACTUATORS

    def __init__(self, link: BoardLink, commands: ActuatorCommands):
        self._link = link
        self._cmd = commands

    def set_all(self, command) -> None:
        c = np.clip(np.asarray(command, dtype=float).reshape(-1), -1.0, 1.0)
        if c.size != len(self.channels) or not np.all(np.isfinite(c)):
            raise ValueError(f"need {len(self.channels)} finite commands, got {command!r}")
        self._cmd.spool = c
        self._link.send(self._cmd, SPOOL)

    def set(self, name, command: float) -> None:
        c = self._cmd.spool.copy()
        c[ch.lookup(name, self.channels)] = command
        self.set_all(c)

    def centre(self) -> None:
        self.set_all(np.zeros(len(self.channels)))

    @property
    def command(self) -> np.ndarray:
        return self._cmd.spool.copy()


class DHPMSPortDrive:
    """The DHPMS board's 18 port valves (valve ``piston*3 + port``): per valve a mode (CLOSED, OPEN, or
    WINDOW: open while the shaft angle is inside [on, off), angles in [0, 2 pi)); the board executes the
    windows against the shaft angle itself (50 us, section 4.4)."""

    CLOSED, OPEN, WINDOW = 0, 1, 2
    n = ch.N_PORT_VALVES

    def __init__(self, link: BoardLink, commands: ActuatorCommands):
        self._link = link
        self._cmd = commands

    def set_windows(self, mode, on=None, off=None) -> None:
        n = self.n
        m = np.asarray(mode, dtype=float).reshape(-1).tolist()       # checked on lists: 18 values, every period
        a = [0.0] * n if on is None else np.asarray(on, dtype=float).reshape(-1).tolist()
        b = [0.0] * n if off is None else np.asarray(off, dtype=float).reshape(-1).tolist()
        if not (len(m) == len(a) == len(b) == n):
            raise ValueError(f"need {n} modes and window angles")
        if not all(x == 0.0 or x == 1.0 or x == 2.0 for x in m):
            raise ValueError(f"modes must be {self.CLOSED} closed, {self.OPEN} open or {self.WINDOW} window; "
                             f"got {np.asarray(m)}")
        if not (all(map(math.isfinite, a)) and all(map(math.isfinite, b))):
            raise ValueError("window angles must be finite")
        cmd = self._cmd
        cmd.dhpms_mode = np.array(m)
        cmd.dhpms_on = np.array([x % TWO_PI for x in a])           # Python's float % is numpy's remainder
        cmd.dhpms_off = np.array([x % TWO_PI for x in b])
        self._link.send(cmd, DHPMS)

    def idle(self) -> None:
        """Every piston open to tank, the line valves closed (the safe DHPMS command)."""
        mode = np.zeros(self.n)
        mode[2::3] = self.OPEN
        self.set_windows(mode)

    @property
    def windows(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        cmd = self._cmd
        return cmd.dhpms_mode.copy(), cmd.dhpms_on.copy(), cmd.dhpms_off.copy()


class PrimeMover:
    """The electric prime mover's speed setpoint."""

    def __init__(self, link: BoardLink, commands: ActuatorCommands):
        self._link = link
        self._cmd = commands

    def set_speed(self, rad_s: float) -> None:
        if not (math.isfinite(rad_s) and rad_s >= 0.0):
            raise ValueError(f"speed setpoint must be finite and >= 0 rad/s; got {rad_s}")
        self._cmd.speed_ref = float(rad_s)
        self._link.send(self._cmd, SPEED)

    def set_rpm(self, rpm: float) -> None:
        self.set_speed(rpm * TWO_PI / 60.0)

    @property
    def setpoint(self) -> float:
        """Last setpoint sent [rad/s] (nan before the first)."""
        ref = self._cmd.speed_ref
        return math.nan if ref is None else ref


class BoardIO:
    """One of each interface over ``link``: what a controller process is given. ``datasheet``: the sensors
    table to decode with (default: the link's, ``link.datasheet``).

    ``commands`` holds the last command of every interface (before the first: the board's power-up command,
    valves off, spools centred, the DHPMS idle); every write sends the part it changes.
    """

    def __init__(self, link: BoardLink, datasheet: Mapping | Calibration | None = None):
        cal = _calibration(link.datasheet if datasheet is None else datasheet)
        self.link = link
        self.commands = commands = ActuatorCommands()
        commands.dhpms_mode[2::3] = DHPMSPortDrive.OPEN
        self.pressures = PressureTransducers(link, cal)
        self.encoders = Encoders(link, cal)
        self.torque_speed = TorqueSpeedSensor(link, cal)
        self.flow = FlowMeters(link, cal)
        self.thermometers = Thermometers(link, cal)
        self.valves = ValveDrivers(link, cal, commands)
        self.prop = PropAmplifiers(link, commands)
        self.dhpms = DHPMSPortDrive(link, commands)
        self.prime_mover = PrimeMover(link, commands)
        self._sensors = (self.pressures, self.encoders, self.torque_speed, self.flow, self.thermometers,
                         self.valves)

    def poll(self) -> None:
        """Take the link's latest frame on every sensor interface (call once per I/O period for the best
        estimates)."""
        frame = self.link.receive()
        for dev in self._sensors:
            dev._use(frame)

    def resend_commands(self) -> None:
        """Send every interface's last command again (a board that restarted has lost them)."""
        self.link.send(self.commands, ALL_PARTS)

    def close(self) -> None:
        """Release the link."""
        self.link.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

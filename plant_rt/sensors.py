"""The sensor side of the lab's boards: what the sensors and converters output, as raw codes, once per I/O period.

Thesis section 4.4 (Table 1) names the chain; hil/data/sensors.toml holds its numbers and their sources.
``SensorBoard.sample(plant)`` turns the plant's truth at the end of a 1 ms period into a ``RawFrame``:

* analogue channels (7 Trafag NAH pressures, the T40B torque, 48 coil currents, 2 PT100 temperatures):
  fault hooks (gain, bias) on the measurand -> first-order bandwidth, discretised exactly for an input that
  moves linearly over the period (first-order hold: the board only sees the plant at period ends) ->
  seeded Gaussian noise -> transducer output and its limits -> converter code (quantisation, clipping);
* counters (2 RVI58N pull-wire encoders, 2 VC 1 flow meters, the T40B speed pick-up with its reference
  pulse): integer quadrature counts of the measurand, 32-bit registers that wrap, and the 1 us time of the
  last count edge (interpolated inside the period: the motion over one period is taken as linear).

Faults are injected per named sensor (``SENSOR_NAMES``) with ``inject(name, bias=..., gain=..., stuck=...,
noise=...)``; ``SENSOR_UNITS`` says what each acts on. Drift, spikes and dropouts have their fields in
``SensorFault`` already and are refused until implemented. Noise comes from numpy Generators spawned from the
seed, one per sensor group, and is drawn whether or not it is used: a run is reproducible, and an injected
fault does not change the noise of the other sensors.

The board never decodes: calibration (codes -> physical units) is the drivers' job (drivers/).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields, replace
from types import MappingProxyType

import numpy as np

from plant_rt import layout as L

# ---- the sensor catalogue --------------------------------------------------------------------------------
PRESSURE_NAMES = ("pressure.line.A", "pressure.line.B", "pressure.lift.A", "pressure.lift.B",
                  "pressure.tilt.A", "pressure.tilt.B", "pressure.tank")
ENCODER_NAMES = ("encoder.lift", "encoder.tilt")
FLOW_NAMES = ("flow.line.A", "flow.line.B")
TORQUE_NAME = "torque.shaft"
SPEED_NAME = "speed.shaft"
TEMPERATURE_NAMES = ("temperature.oil.tank", "temperature.oil.return")
#: coil a*24 + d*6 + k of plant_rt.layout: actuator a, DFCU d (PA, AT, PB, BT), bit k
COIL_NAMES = tuple(f"coil.{a}.{d}.{k}" for a in L.ACTUATORS for d in L.DFCUS for k in range(L.N_BITS))
SENSOR_NAMES = (PRESSURE_NAMES + ENCODER_NAMES + FLOW_NAMES + (TORQUE_NAME, SPEED_NAME)
                + TEMPERATURE_NAMES + COIL_NAMES)

#: what a fault's bias / noise acts on, per sensor (gain is a factor on the same measurand)
SENSOR_UNITS = {
    **{n: "Pa (gauge pressure)" for n in PRESSURE_NAMES},
    **{n: "m (cylinder position; gain scales the travel since the board started)" for n in ENCODER_NAMES},
    **{n: "m^3/s (flow, integrated by the meter)" for n in FLOW_NAMES},
    TORQUE_NAME: "N m",
    SPEED_NAME: "rad/s (shaft speed, integrated into the pulse count; gain scales the angle increments)",
    **{n: "degC" for n in TEMPERATURE_NAMES},
    **{n: "A (coil current)" for n in COIL_NAMES},
}


@dataclass(frozen=True)
class SensorFault:
    """What is wrong with one sensor (healthy by default). Units: ``SENSOR_UNITS``.

    bias, gain: measurand -> gain * measurand + bias, before the sensor's own dynamics.
    stuck: the output freezes at its value when the fault is injected (an analogue code holds; a counter stops
    counting and the counts it misses are lost for good, as with a real incremental input).
    noise: extra Gaussian noise, standard deviation in the measurand's unit (counters: on position / rate).
    drift, spike, spike_rate_hz, dropout_rate_hz: reserved for the fault-injection issue; refused for now.
    """

    bias: float = 0.0
    gain: float = 1.0
    stuck: bool = False
    noise: float = 0.0
    drift: float = 0.0
    spike: float = 0.0
    spike_rate_hz: float = 0.0
    dropout_rate_hz: float = 0.0


_NOT_YET = ("drift", "spike", "spike_rate_hz", "dropout_rate_hz")


@dataclass(frozen=True)
class RawFrame:
    """One I/O period of the boards' raw outputs. Arrays are read-only; orders follow the catalogue."""

    seq: int                        # frame number since the board started (0 = power-up frame)
    t_us: int                       # board timestamp at the end of the period [us]
    pressure_code: np.ndarray       # int16[7] ADC codes, PRESSURE_NAMES order
    encoder_count: np.ndarray       # uint32[2] quadrature counts (32-bit, wrap), ENCODER_NAMES order
    encoder_edge_us: np.ndarray     # int64[2] board time of the last count edge [us]; -1 before the first
    flow_count: np.ndarray          # uint32[2] flow meter quadrature counts, FLOW_NAMES order
    flow_edge_us: np.ndarray        # int64[2]
    torque_code: int                # int16 ADC code of the torque flange's voltage output
    shaft_count: int                # uint32 speed pick-up quadrature count
    shaft_edge_us: int              # board time of its last edge [us]; -1 before the first
    shaft_index_count: int          # uint32 shaft_count latched at the last reference pulse
    shaft_index_us: int             # board time of the last reference pulse [us]; -1 before the first
    temperature_code: np.ndarray    # uint16[2] RTD converter codes (R / R_ref * 2^bits), TEMPERATURE_NAMES order
    coil_code: np.ndarray           # uint16[48] coil current ADC codes, COIL_NAMES order


# ---- channel models ----------------------------------------------------------------------------------------
class _Faults:
    """Fault parameters of a group of channels as arrays (rebuilt when a fault changes)."""

    def __init__(self, n: int):
        self.gain = np.ones(n)
        self.bias = np.zeros(n)
        self.extra = np.zeros(n)
        self.stuck = np.zeros(n, dtype=bool)

    def set(self, i: int, f: SensorFault) -> None:
        self.gain[i], self.bias[i], self.extra[i], self.stuck[i] = f.gain, f.bias, f.noise, f.stuck


class _Analog:
    """First-order sensor + noise on a group of analogue channels (physical units; codes are made outside)."""

    def __init__(self, n: int, tau_s, sigma, rng: np.random.Generator):
        self.tau = np.broadcast_to(np.asarray(tau_s, dtype=float), (n,)).copy()
        self.sigma = np.broadcast_to(np.asarray(sigma, dtype=float), (n,)).copy()
        self.f = _Faults(n)
        self.rng = rng
        self.y = None
        self.u = None
        self.held = None

    def measure(self, truth: np.ndarray, dt: float) -> np.ndarray:
        u = self.f.gain * truth + self.f.bias
        if self.y is None:
            self.y = u.copy()                       # a sensor powered up long ago: settled
        elif dt > 0.0:
            # exact response of tau y' = u - y to u moving linearly from the last input to this one
            with np.errstate(divide="ignore", invalid="ignore"):
                a = np.where(self.tau > 0.0, np.exp(-dt / self.tau), 0.0)
                slope = (u - self.u) / dt
                self.y = a * self.y + (1.0 - a) * u + slope * (a * dt - self.tau * (1.0 - a))
        self.u = u
        noise = self.rng.standard_normal(self.y.shape)
        return self.y + np.sqrt(self.sigma ** 2 + self.f.extra ** 2) * noise

    def hold(self, codes: np.ndarray) -> np.ndarray:
        """Stuck channels keep the code they had when they stuck."""
        if self.held is None:
            self.held = codes.copy()
        stuck = self.f.stuck
        codes = np.where(stuck, self.held, codes)
        self.held = codes.copy()
        return codes


class _Counter:
    """Quadrature counters with last-edge time capture. The measurand m (in counting direction) is relative
    to its value at power-up; the count is floor(m / resolution + phase), phase a seeded fraction."""

    def __init__(self, resolution, phase: np.ndarray):
        self.res = np.asarray(resolution, dtype=float)
        self.phase = np.asarray(phase, dtype=float)
        n = self.phase.size
        self.f = _Faults(n)
        self.count = np.zeros(n, dtype=np.int64)
        self.lost = np.zeros(n, dtype=np.int64)         # counts missed while stuck
        self.edge_us = np.full(n, -1, dtype=np.int64)
        self.z = None                                   # m / res + phase at the last sample

    def advance(self, m: np.ndarray, t0_s: float, dt: float) -> np.ndarray:
        """New measurand at the end of a period that started at t0_s; returns z = m / res + phase."""
        z = m / self.res + self.phase
        level = np.floor(z).astype(np.int64)
        if self.z is None:
            self.z = z
            self.count = level + self.lost
            return z
        stuck = self.f.stuck
        # while stuck the register does not count: the counts missed are lost when it recovers
        self.lost = np.where(stuck, self.count - level, self.lost)
        new = level + self.lost
        changed = (new != self.count) & ~stuck
        if changed.any():
            dz = z - self.z
            up = dz > 0.0
            boundary = np.where(up, level, level + 1).astype(float)   # the last integer z crossed
            with np.errstate(divide="ignore", invalid="ignore"):
                frac = np.where(dz != 0.0, (boundary - self.z) / dz, 1.0)
            frac = np.clip(frac, 0.0, 1.0)
            t_edge = np.rint((t0_s + frac * dt) * 1e6).astype(np.int64)
            self.edge_us = np.where(changed, t_edge, self.edge_us)
        self.count = np.where(stuck, self.count, new)
        self.z = z
        return z


def _wrap(count, bits: int):
    return np.asarray(count, dtype=np.int64) & ((1 << bits) - 1)


class SensorBoard:
    """The lab's sensors and converter boards, sampled once per I/O period: ``sample(plant) -> RawFrame``.

    ``P`` is the parameter tree of ``hil.params.load()`` (``P['sensors']`` is hil/data/sensors.toml);
    ``seed`` makes the noise and the encoders' initial phases reproducible. ``datasheet`` is the sensors
    table as a lab's calibration sheet: what the drivers decode with (faults do not change it).
    """

    def __init__(self, P: dict, seed: int = 0):
        self.datasheet = ds = copy.deepcopy(P["sensors"])
        self.seed = seed
        self.counter_bits = int(ds["board"]["counter_bits"])
        rng = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(8)]
        pr, tq, tp, cc = ds["pressure"], ds["torque"], ds["temperature"], ds["coil_current"]
        self._pressure = _Analog(len(PRESSURE_NAMES), pr["time_constant_s"], pr["noise_sigma_Pa"], rng[0])
        self._torque = _Analog(1, tq["time_constant_s"], tq["noise_sigma_Nm"], rng[1])
        self._temp = _Analog(len(TEMPERATURE_NAMES), tp["time_constant_s"], tp["noise_sigma_C"], rng[2])
        self._coil = _Analog(len(COIL_NAMES), cc["time_constant_s"], cc["noise_sigma_A"], rng[3])
        en, fl, sp = ds["encoder"], ds["flow"], ds["speed"]
        self.encoder_resolution_m = en["drum_circumference_m"] / (en["pulses_per_rev"] * en["edges_per_pulse"])
        self.flow_resolution_m3 = fl["pulse_volume_m3"] / fl["edges_per_pulse"]
        self.shaft_resolution_rad = 2.0 * math.pi / (sp["pulses_per_rev"] * sp["edges_per_pulse"])
        phases = rng[4].random(len(ENCODER_NAMES) + len(FLOW_NAMES) + 1)   # where each counter starts in its count
        self._enc = _Counter(self.encoder_resolution_m, phases[0:2])
        self._flow = _Counter(self.flow_resolution_m3, phases[2:4])
        self._shaft = _Counter(self.shaft_resolution_rad, phases[4:5])
        self._enc_dir = np.asarray(en["direction"], dtype=float)
        self._rng_enc, self._rng_flow, self._rng_shaft = rng[5], rng[6], rng[7]
        self._enc_sigma = float(en["noise_sigma_m"])
        self._flow_sigma = float(fl["noise_sigma_m3_s"])
        self._shaft_sigma = float(sp["noise_sigma_rad_s"])
        self._index_angle = float(sp["index_angle_rad"])
        self._x0 = None             # cylinder positions at power-up
        self._volume = np.zeros(len(FLOW_NAMES))
        self._theta0 = None         # true shaft angle at power-up
        self._theta_meas = 0.0      # measured angle travelled since power-up
        self._theta_prev = None
        self._index_count = 0
        self._index_us = -1
        self._temp_code = None
        self._temp_next = None
        self._t = None
        self._seq = -1
        self._frame = None
        self._faults = {n: SensorFault() for n in SENSOR_NAMES}
        self.faults = MappingProxyType(self._faults)      # read-only view; change with inject() / clear()

    # ------------------------------------------------------------------ faults
    def inject(self, name: str, **changes) -> SensorFault:
        """Change the fault state of sensor ``name`` (``SENSOR_NAMES``); unnamed fields keep their values."""
        if name not in self._faults:
            raise KeyError(f"unknown sensor {name!r}; sensors: {', '.join(SENSOR_NAMES[:17])}, coil.<a>.<d>.<k>")
        allowed = {f.name for f in fields(SensorFault)}
        unknown = set(changes) - allowed
        if unknown:
            raise TypeError(f"unknown fault field(s) {sorted(unknown)}; fields: {', '.join(sorted(allowed))}")
        f = replace(self._faults[name], **changes)
        for k in _NOT_YET:
            if getattr(f, k) != getattr(SensorFault(), k):
                raise NotImplementedError(f"fault '{k}' is reserved for the fault-injection issue")
        if not (math.isfinite(f.gain) and math.isfinite(f.bias) and f.noise >= 0.0):
            raise ValueError(f"fault of {name}: gain and bias must be finite and noise >= 0; got {f}")
        self._faults[name] = f
        self._apply(name, f)
        return f

    def clear(self, name: str | None = None) -> None:
        """Heal one sensor, or all of them."""
        for n in ([name] if name is not None else list(self._faults)):
            if n not in self._faults:
                raise KeyError(f"unknown sensor {n!r}")
            self._faults[n] = SensorFault()
            self._apply(n, self._faults[n])

    def _apply(self, name: str, f: SensorFault) -> None:
        for names, group in ((PRESSURE_NAMES, self._pressure.f), ((TORQUE_NAME,), self._torque.f),
                             (TEMPERATURE_NAMES, self._temp.f), (COIL_NAMES, self._coil.f),
                             (ENCODER_NAMES, self._enc.f), (FLOW_NAMES, self._flow.f),
                             ((SPEED_NAME,), self._shaft.f)):
            if name in names:
                group.set(names.index(name), f)
                return

    # ------------------------------------------------------------------ sampling
    def sample(self, plant) -> RawFrame:
        """The raw frame at the end of the period the plant has just completed.

        Reads only the plant's public truth: ``plant.t``, ``plant.s`` / ``plant.u`` by ``plant_rt.layout``
        and ``plant.cylinders()``. Sampling twice at the same time returns the same frame.
        """
        t = float(plant.t)
        if self._t is not None and t == self._t:
            return self._frame
        dt = 0.0 if self._t is None else t - self._t
        t0 = t if self._t is None else self._t
        s, u, ds = plant.s, plant.u, self.datasheet
        self._seq += 1
        t_us = int(round(t * 1e6))

        # pressures -> Trafag output voltage -> DS1103 ADC
        p = np.array([s[L.S_P_LINE], s[L.S_P_LINE + 1], s[L.S_P_CYL], s[L.S_P_CYL + 1], s[L.S_P_CYL + 2],
                      s[L.S_P_CYL + 3], u[L.U_TANK]])
        pr = ds["pressure"]
        (p_lo, p_hi), (v0, v1) = pr["range_Pa"], pr["output_V"]
        volts = v0 + (self._pressure.measure(p, dt) - p_lo) * (v1 - v0) / (p_hi - p_lo)
        volts = np.clip(volts, *pr["output_limits_V"])
        p_code = self._pressure.hold(self._adc(volts)).astype(np.int16)

        # torque flange voltage output -> ADC
        tq = ds["torque"]
        tv = self._torque.measure(np.array([s[L.S_TORQUE]]), dt) * tq["output_V_at_nominal"] / tq["nominal_Nm"]
        t_code = int(self._torque.hold(self._adc(np.clip(tv, *tq["output_limits_V"])))[0])

        # coil currents -> shunt amplifier -> 12-bit ADC
        cc = ds["coil_current"]
        i_lo, i_hi = cc["range_A"]
        lsb = (i_hi - i_lo) / 2 ** cc["bits"]
        amps = self._coil.measure(s[L.S_COIL_I:L.S_COIL_I + L.N_DVS].astype(float), dt)
        c_code = np.clip(np.rint((amps - i_lo) / lsb), 0, 2 ** cc["bits"] - 1).astype(np.int64)
        c_code = self._coil.hold(c_code).astype(np.uint16)

        # PT100s: sensor lag every period, a converter result every update_period_s
        tp = ds["temperature"]
        temp = self._temp.measure(np.asarray(tp["oil_C"], dtype=float), dt)
        if self._temp_next is None or t >= self._temp_next - 1e-9:
            r = self.pt100_resistance(temp)
            code = np.clip(np.rint(r / tp["reference_ohm"] * 2 ** tp["code_bits"]), 0, 2 ** tp["code_bits"] - 1)
            self._temp_code = code.astype(np.int64)
            self._temp_next = t + tp["update_period_s"] if self._temp_next is None else self._temp_next + tp["update_period_s"]
        temp_code = self._temp.hold(self._temp_code).astype(np.uint16)

        # pull-wire encoders
        x = np.asarray(plant.cylinders()["x"], dtype=float)
        if self._x0 is None:
            self._x0 = x.copy()
        fe = self._enc.f
        travel = fe.gain * (x - self._x0) + fe.bias
        travel = travel + np.sqrt(self._enc_sigma ** 2 + fe.extra ** 2) * self._rng_enc.standard_normal(x.shape)
        self._enc.advance(self._enc_dir * travel, t0, dt)

        # flow meters: the DHPMS -> line flow of the period, integrated
        ff = self._flow.f
        q = s[L.S_QL_DH:L.S_QL_DH + L.N_LINES].astype(float)
        q = ff.gain * q + ff.bias + np.sqrt(self._flow_sigma ** 2 + ff.extra ** 2) * self._rng_flow.standard_normal(q.shape)
        self._volume = self._volume + q * dt
        self._flow.advance(self._volume, t0, dt)

        # speed pick-up and reference pulse
        theta = float(s[L.S_THETA])
        fs = self._shaft.f
        if self._theta0 is None:
            self._theta0 = self._theta_prev = theta
        d_theta = theta - self._theta_prev
        noise = math.sqrt(self._shaft_sigma ** 2 + fs.extra[0] ** 2) * self._rng_shaft.standard_normal()
        self._theta_meas += fs.gain[0] * d_theta + (fs.bias[0] + noise) * dt
        z_prev = None if self._shaft.z is None else float(self._shaft.z[0])
        z = float(self._shaft.advance(np.array([self._theta_meas]), t0, dt)[0])
        self._reference_pulse(self._theta_prev, theta, z_prev, z, t0, dt)
        self._theta_prev = theta

        self._t = t
        bits = self.counter_bits
        frame = RawFrame(
            seq=self._seq, t_us=t_us, pressure_code=p_code,
            encoder_count=_wrap(self._enc.count, bits).astype(np.uint32), encoder_edge_us=self._enc.edge_us.copy(),
            flow_count=_wrap(self._flow.count, bits).astype(np.uint32), flow_edge_us=self._flow.edge_us.copy(),
            torque_code=t_code,
            shaft_count=int(_wrap(self._shaft.count[0], bits)), shaft_edge_us=int(self._shaft.edge_us[0]),
            shaft_index_count=int(_wrap(self._index_count, bits)), shaft_index_us=self._index_us,
            temperature_code=temp_code, coil_code=c_code)
        for f in fields(RawFrame):
            v = getattr(frame, f.name)
            if isinstance(v, np.ndarray):
                v.setflags(write=False)
        self._frame = frame
        return frame

    def _reference_pulse(self, th0: float, th1: float, z0, z1: float, t0: float, dt: float) -> None:
        """Latch the count when the true shaft angle passes the reference mark (index_angle + 2 pi k)."""
        if z0 is None or self._shaft.f.stuck[0]:
            return
        two_pi = 2.0 * math.pi
        k0 = math.floor((th0 - self._index_angle) / two_pi)
        k1 = math.floor((th1 - self._index_angle) / two_pi)
        if k1 == k0:
            return
        mark = self._index_angle + two_pi * (k1 if k1 > k0 else k0)
        frac = min(1.0, max(0.0, (mark - th0) / (th1 - th0)))
        z = z0 + frac * (z1 - z0)
        self._index_count = int(math.floor(z)) + int(self._shaft.lost[0])
        self._index_us = int(round((t0 + frac * dt) * 1e6))

    def _adc(self, volts: np.ndarray) -> np.ndarray:
        """DS1103 converter: code of each voltage (rounded, clipped to the code range)."""
        a = self.datasheet["adc"]
        v_lo, v_hi = a["range_V"]
        n = 2 ** a["bits"]
        code = np.clip(np.rint((np.asarray(volts, dtype=float) - v_lo) / ((v_hi - v_lo) / n)), 0, n - 1)
        return code.astype(np.int64) - (n // 2 if a["signed"] else 0)

    def pt100_resistance(self, celsius):
        """IEC 60751 (Callendar-Van Dusen) resistance of the PT100 at ``celsius``."""
        tp = self.datasheet["temperature"]
        T = np.asarray(celsius, dtype=float)
        r = 1.0 + tp["A"] * T + tp["B"] * T ** 2
        r = r + np.where(T < 0.0, tp["C"] * (T - 100.0) * T ** 3, 0.0)
        return tp["R0_ohm"] * r

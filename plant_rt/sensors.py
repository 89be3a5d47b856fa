"""The sensor side of the lab's boards: what the sensors and converters output, as raw codes, once per I/O period.

Thesis section 4.4 (Table 1) names the chain; machine/data/sensors.toml holds its numbers and their sources.
``SensorBoard.sample(plant)`` turns the plant's truth at the end of a 1 ms period into a ``RawFrame``:

* analogue channels (7 Trafag NAH pressures, the T40B torque, 48 coil currents, 2 PT100 temperatures):
  fault hooks (gain, bias) on the measurand -> first-order bandwidth, discretised exactly for an input that
  moves linearly over the period (first-order hold: the board only sees the plant at period ends) ->
  seeded Gaussian noise -> transducer output and its limits -> converter code (quantisation, clipping);
* counters (2 RVI58N pull-wire encoders, 2 VC 1 flow meters, the T40B speed pick-up with its reference
  pulse): integer quadrature counts of the measurand, 32-bit registers that wrap, and the 1 us time of the
  last count edge (interpolated inside the period: the motion over one period is taken as linear).

Faults are injected per named sensor (``SENSOR_NAMES``) with ``inject(name, bias=..., gain=..., stuck=...,
noise=..., drift=..., spike=..., dropout=..., missed_counts=...)`` (``SensorFault``); ``SENSOR_UNITS`` says
what each acts on. Noise comes from numpy Generators spawned from the seed (analogue channels, counters,
counter phases), and every channel draws its sample whether or not it is used: a run is reproducible, and an
injected fault does not change the noise of the other sensors. Random faults (spikes with a probability,
missed counts) draw from a generator of their own sensor (``set_fault_rng``; by default spawned from the seed
for that sensor), so that they too leave every other sensor's samples unchanged.

The board never decodes: calibration (codes -> physical units) is the drivers' job (drivers/).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields, replace
from types import MappingProxyType

import numpy as np

from machine import layout as L
from machine.catalogue import COIL_NAMES, COUNTER_NAMES, PRESSURE_NAMES, SENSOR_NAMES, TEMPERATURE_NAMES, TORQUE_NAME
from machine.frames import RawFrame


@dataclass(frozen=True)
class SensorFault:
    """What is wrong with one sensor (healthy by default). Units: ``SENSOR_UNITS``.

    bias, gain: measurand -> gain * measurand + bias, before the sensor's own dynamics.
    stuck: the output freezes at its value when the fault is injected (an analogue code holds; a counter stops
    counting and the counts it misses are lost for good, as with a real incremental input).
    noise: extra Gaussian noise, standard deviation in the measurand's unit (counters: on position / rate).
    drift: an offset growing at this rate [unit/s] from the sample the drift was set (a new rate restarts it
    from zero), added where the bias is.
    spike: amplitude added to the output for one sample (with the noise), every ``spike_every_s`` from the
    sample it was set or with ``spike_probability`` per sample.
    dropout: no signal. Voltage/current channels read 0 at the converter input (the 0...10 V transducers:
    the code of 0 V, i.e. 0 bar; coil read-back 0 A; torque 0 N m), an open PT100 reads the converter's full
    scale, a counter input freezes (no edges) and the counts it misses are lost, as when stuck.
    missed_counts: counters only; each count edge is lost with this probability (lost for good).
    """

    bias: float = 0.0
    gain: float = 1.0
    stuck: bool = False
    noise: float = 0.0
    drift: float = 0.0
    spike: float = 0.0
    spike_every_s: float = 0.0
    spike_probability: float = 0.0
    dropout: bool = False
    missed_counts: float = 0.0


# ---- the board ---------------------------------------------------------------------------------------------
#: analogue channels in one vector: the linear ones (pressures, torque, coil currents), then the PT100s
ANALOG_NAMES = PRESSURE_NAMES + (TORQUE_NAME,) + COIL_NAMES + TEMPERATURE_NAMES
_NP, _NC = len(PRESSURE_NAMES), len(COIL_NAMES)
_TQ = _NP                           # torque index in the analogue vector
_CO = slice(_NP + 1, _NP + 1 + _NC)  # coil currents
_NLIN = _NP + 1 + _NC               # channels coded linearly
_TE = slice(_NLIN, _NLIN + len(TEMPERATURE_NAMES))
_ENC, _FLOW, _SHAFT = slice(0, 2), slice(2, 4), 4
_ARRAY_FIELDS = ("pressure_code", "encoder_count", "encoder_edge_us", "flow_count", "flow_edge_us",
                 "temperature_code", "coil_code")


class SensorBoard:
    """The lab's sensors and converter boards, sampled once per I/O period: ``sample(plant) -> RawFrame``.

    ``P`` is the parameter tree of ``machine.params.load()`` (``P['sensors']`` is machine/data/sensors.toml);
    ``seed`` makes the noise and the counters' initial phases reproducible. ``datasheet`` is the sensors
    table as a lab's calibration sheet: what the drivers decode with (faults do not change it).

    Internally all analogue channels form one vector (``ANALOG_NAMES``) and all counters another
    (``COUNTER_NAMES``), so that a sample costs a few vector operations.
    """

    def __init__(self, P: dict, seed: int = 0):
        self.datasheet = ds = copy.deepcopy(P["sensors"])
        self.seed = seed
        self.counter_bits = bits = int(ds["board"]["counter_bits"])
        self._mask = (1 << bits) - 1
        rng_analog, rng_counter, rng_phase = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
        self._rng_a, self._rng_c = rng_analog, rng_counter
        pr, tq, tp, cc, adc = ds["pressure"], ds["torque"], ds["temperature"], ds["coil_current"], ds["adc"]
        na = len(ANALOG_NAMES)
        self._tau = np.empty(na)
        self._sigma = np.empty(na)
        for sl, tau, sig in ((slice(0, _NP), pr["time_constant_s"], pr["noise_sigma_Pa"]),
                             (slice(_TQ, _TQ + 1), tq["time_constant_s"], tq["noise_sigma_Nm"]),
                             (_CO, cc["time_constant_s"], cc["noise_sigma_A"]),
                             (_TE, tp["time_constant_s"], tp["noise_sigma_C"])):
            self._tau[sl], self._sigma[sl] = tau, sig
        # linear coding of the first _NLIN channels: volts = offset + scale * value, clipped, then a converter
        n_adc = 2 ** adc["bits"]
        (p_lo, p_hi), (v0, v1) = pr["range_Pa"], pr["output_V"]
        k_p = (v1 - v0) / (p_hi - p_lo)
        i_lo, i_hi = cc["range_A"]
        n_coil = 2 ** cc["bits"]
        big = 1e300
        spec = [(k_p, v0 - p_lo * k_p, *pr["output_limits_V"], adc["range_V"][0],
                 n_adc / (adc["range_V"][1] - adc["range_V"][0]), n_adc - 1, n_adc // 2 if adc["signed"] else 0)] * _NP
        spec += [(tq["output_V_at_nominal"] / tq["nominal_Nm"], 0.0, *tq["output_limits_V"], adc["range_V"][0],
                  n_adc / (adc["range_V"][1] - adc["range_V"][0]), n_adc - 1, n_adc // 2 if adc["signed"] else 0)]
        spec += [(1.0, 0.0, -big, big, i_lo, n_coil / (i_hi - i_lo), n_coil - 1, 0)] * _NC
        (self._scale, self._offset, self._v_lo, self._v_hi, self._adc_lo, self._inv_lsb, self._n_max,
         self._code_off) = (np.array(col, dtype=float) for col in zip(*spec))
        # no signal: 0 at every linear converter's input; an open PT100 reads full scale
        self._drop_code = (np.minimum(np.maximum(np.rint(-self._adc_lo * self._inv_lsb), 0.0), self._n_max)
                           - self._code_off)
        self._drop_temp_code = float(2 ** tp["code_bits"] - 1)
        self._oil = np.asarray(tp["oil_C"], dtype=float)
        en, fl, sp = ds["encoder"], ds["flow"], ds["speed"]
        self.encoder_resolution_m = en["drum_circumference_m"] / (en["pulses_per_rev"] * en["edges_per_pulse"])
        self.flow_resolution_m3 = fl["pulse_volume_m3"] / fl["edges_per_pulse"]
        self.shaft_resolution_rad = 2.0 * math.pi / (sp["pulses_per_rev"] * sp["edges_per_pulse"])
        self._inv_res = 1.0 / np.array([self.encoder_resolution_m] * 2 + [self.flow_resolution_m3] * 2
                                       + [self.shaft_resolution_rad])
        self._phase = rng_phase.random(len(COUNTER_NAMES))    # where each counter starts inside its first count
        self._csigma = np.array([en["noise_sigma_m"]] * 2 + [fl["noise_sigma_m3_s"]] * 2 + [sp["noise_sigma_rad_s"]])
        self._enc_dir = np.asarray(en["direction"], dtype=float)
        self._index_angle = float(sp["index_angle_rad"])
        self._temp_period = float(tp["update_period_s"])
        # fault arrays (healthy), per vector
        self._a_gain, self._a_bias = np.ones(na), np.zeros(na)
        self._a_extra, self._a_stuck = np.zeros(na), np.zeros(na, dtype=bool)
        nc = len(COUNTER_NAMES)
        self._c_gain, self._c_bias = np.ones(nc), np.zeros(nc)
        self._c_extra, self._c_stuck = np.zeros(nc), np.zeros(nc, dtype=bool)
        self._a_drift, self._a_doff, self._a_drop = np.zeros(na), np.zeros(na), np.zeros(na, dtype=bool)
        self._c_drift, self._c_doff, self._c_drop = np.zeros(nc), np.zeros(nc), np.zeros(nc, dtype=bool)
        self._c_miss = np.zeros(nc)
        self._spikes: dict[str, list] = {}      # name -> [analogue?, index, amplitude, every_s, probability, next_t]
        self._fault_rngs: dict[str, np.random.Generator] = {}
        self._refresh()
        # state
        self._y = self._u = None            # analogue sensor outputs and inputs
        self._dt = None                     # the period the filter coefficients are for
        self._codes = None                  # last linear codes (held when stuck)
        self._temp_code = None
        self._temp_next = None
        self._x0 = None                     # cylinder positions at power-up
        self._m = np.zeros(nc)              # counter measurands since power-up (counting direction)
        self._z = None                      # m * inv_res + phase at the last sample
        self._count = np.zeros(nc)          # counts (integers held as floats: exact below 2^53)
        self._lost = np.zeros(nc)           # counts missed (stuck, dropout, missed counts)
        self._edge_us = np.full(nc, -1, dtype=np.int64)
        self._theta_prev = None
        self._index_count = 0
        self._index_us = -1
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
        finite = all(math.isfinite(x) for x in (f.gain, f.bias, f.noise, f.drift, f.spike, f.spike_every_s))
        if not (finite and f.noise >= 0.0 and f.spike_every_s >= 0.0 and 0.0 <= f.spike_probability <= 1.0
                and 0.0 <= f.missed_counts <= 1.0):
            raise ValueError(f"fault of {name}: values must be finite, noise and spike_every_s >= 0, "
                             f"probabilities within 0..1; got {f}")
        if f.spike_every_s > 0.0 and f.spike_probability > 0.0:
            raise ValueError(f"fault of {name}: spikes either every spike_every_s or with a probability, not both")
        if f.missed_counts > 0.0 and name not in COUNTER_NAMES:
            raise ValueError(f"fault of {name}: missed counts exist on counter inputs only "
                             f"({', '.join(COUNTER_NAMES)})")
        self._faults[name] = f
        self._set(name, f)
        return f

    def set_fault_rng(self, name: str, rng: np.random.Generator) -> None:
        """The generator sensor ``name``'s random faults (spikes by probability, missed counts) draw from."""
        if name not in self._faults:
            raise KeyError(f"unknown sensor {name!r}")
        self._fault_rngs[name] = rng

    def _fault_rng(self, name: str) -> np.random.Generator:
        rng = self._fault_rngs.get(name)
        if rng is None:
            key = (3, SENSOR_NAMES.index(name))          # spawn keys (0,)..(2,) are the noise and phase streams
            rng = self._fault_rngs[name] = np.random.default_rng(np.random.SeedSequence(self.seed, spawn_key=key))
        return rng

    def clear(self, name: str | None = None) -> None:
        """Heal one sensor, or all of them."""
        for n in ([name] if name is not None else list(self._faults)):
            if n not in self._faults:
                raise KeyError(f"unknown sensor {n!r}")
            self._faults[n] = SensorFault()
            self._set(n, self._faults[n])

    def _set(self, name: str, f: SensorFault) -> None:
        analog = name in ANALOG_NAMES
        if analog:
            i = ANALOG_NAMES.index(name)
            self._a_gain[i], self._a_bias[i], self._a_extra[i], self._a_stuck[i] = f.gain, f.bias, f.noise, f.stuck
            drift, doff, self._a_drop[i] = self._a_drift, self._a_doff, f.dropout
        else:
            i = COUNTER_NAMES.index(name)
            self._c_gain[i], self._c_bias[i], self._c_extra[i], self._c_stuck[i] = f.gain, f.bias, f.noise, f.stuck
            drift, doff, self._c_drop[i], self._c_miss[i] = self._c_drift, self._c_doff, f.dropout, f.missed_counts
        if drift[i] != f.drift:
            drift[i], doff[i] = f.drift, 0.0
        old = self._spikes.get(name)
        spec = [analog, i, f.spike, f.spike_every_s, f.spike_probability]
        if f.spike == 0.0 or (f.spike_every_s == 0.0 and f.spike_probability == 0.0):
            self._spikes.pop(name, None)
        elif old is None or old[:5] != spec:
            self._spikes[name] = spec + [None]
        self._refresh()

    def _refresh(self) -> None:
        self._a_sig = np.sqrt(self._sigma ** 2 + self._a_extra ** 2)
        self._c_sig = np.sqrt(self._csigma ** 2 + self._c_extra ** 2)
        self._a_any_stuck = bool(self._a_stuck.any())
        self._c_frozen = self._c_stuck | self._c_drop
        self._c_any_frozen = bool(self._c_frozen.any())
        self._a_any_drift = bool(self._a_drift.any())
        self._c_any_drift = bool(self._c_drift.any())
        self._a_any_drop = bool(self._a_drop.any())
        self._c_any_miss = bool(self._c_miss.any())

    def _spike_values(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """This sample's spikes on the analogue and counter vectors."""
        a, c = np.zeros(len(ANALOG_NAMES)), np.zeros(len(COUNTER_NAMES))
        for name, sp in self._spikes.items():
            analog, i, amp, every, prob, nxt = sp
            if every > 0.0:
                if nxt is None:
                    nxt = t
                fire = t >= nxt - 1e-9
                while nxt <= t + 1e-9:
                    nxt += every
                sp[5] = nxt
            else:
                fire = self._fault_rng(name).random() < prob
            if fire:
                (a if analog else c)[i] += amp
        return a, c

    # ------------------------------------------------------------------ sampling
    def sample(self, plant) -> RawFrame:
        """The raw frame at the end of the period the plant has just completed.

        Reads only the plant's public truth: ``plant.t``, ``plant.s`` / ``plant.u`` by ``machine.layout``
        and ``plant.cylinders()``. Sampling twice at the same time returns the same frame.
        """
        t = float(plant.t)
        if self._t is not None and t == self._t:
            return self._frame
        first = self._t is None
        dt = 0.0 if first else t - self._t
        t0 = t if first else self._t
        s, u = plant.s, plant.u
        self._seq += 1

        # ---- analogue: truth -> gain/bias -> first-order lag -> noise -----------------------------------
        truth = np.empty(len(ANALOG_NAMES))
        truth[0:2] = s[L.S_P_LINE:L.S_P_LINE + 2]
        truth[2:6] = s[L.S_P_CYL:L.S_P_CYL + 4]
        truth[6] = u[L.U_TANK]
        truth[_TQ] = s[L.S_TORQUE]
        truth[_CO] = s[L.S_COIL_I:L.S_COIL_I + L.N_DVS]
        truth[_TE] = self._oil
        x_in = self._a_gain * truth + self._a_bias
        if self._a_any_drift:
            self._a_doff += self._a_drift * dt
            x_in = x_in + self._a_doff
        spike_a = spike_c = None
        if self._spikes:
            spike_a, spike_c = self._spike_values(t)
        if first:
            self._y = x_in.copy()                       # sensors powered up long ago: settled
        elif dt > 0.0:
            if dt != self._dt:
                # exact response of tau y' = x - y to an input moving linearly over the period
                tau = self._tau
                with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                    a = np.where(tau > 0.0, np.exp(-dt / np.where(tau > 0.0, tau, 1.0)), 0.0)
                self._fa, self._fb, self._fc = a, 1.0 - a, (a * dt - tau * (1.0 - a)) / dt
                self._dt = dt
            self._y = self._fa * self._y + self._fb * x_in + self._fc * (x_in - self._u)
        self._u = x_in
        y = self._y + self._a_sig * self._rng_a.standard_normal(len(ANALOG_NAMES))
        if spike_a is not None:
            y = y + spike_a

        # ---- linear channels -> output voltage (limits) -> converter codes -------------------------------
        volts = np.minimum(np.maximum(self._offset + self._scale * y[:_NLIN], self._v_lo), self._v_hi)
        codes = np.minimum(np.maximum(np.rint((volts - self._adc_lo) * self._inv_lsb), 0.0), self._n_max) - self._code_off
        if self._a_any_stuck and self._codes is not None:
            codes = np.where(self._a_stuck[:_NLIN], self._codes, codes)
        self._codes = codes
        if self._a_any_drop:
            codes = np.where(self._a_drop[:_NLIN], self._drop_code, codes)

        # ---- PT100s: a converter result every update period ----------------------------------------------
        if self._temp_next is None or t >= self._temp_next - 1e-9:
            tp = self.datasheet["temperature"]
            r = self.pt100_resistance(y[_TE])
            n = 2 ** tp["code_bits"]
            code = np.clip(np.rint(r / tp["reference_ohm"] * n), 0, n - 1)
            if self._a_any_stuck and self._temp_code is not None:
                code = np.where(self._a_stuck[_TE], self._temp_code, code)
            if self._a_any_drop:
                code = np.where(self._a_drop[_TE], self._drop_temp_code, code)
            self._temp_code = code
            self._temp_next = t + self._temp_period if self._temp_next is None else self._temp_next + self._temp_period

        # ---- counters: encoders (position), flow meters and speed pick-up (integrated rates) -------------
        noise = self._c_sig * self._rng_c.standard_normal(len(COUNTER_NAMES))
        g, b = self._c_gain, self._c_bias
        if self._c_any_drift:
            self._c_doff += self._c_drift * dt
            b = b + self._c_doff
        if spike_c is not None:
            noise = noise + spike_c
        x = plant.cylinders()["x"]
        if self._x0 is None:
            self._x0 = np.array(x, dtype=float)
        m = self._m
        m[_ENC] = self._enc_dir * (g[_ENC] * (x - self._x0) + b[_ENC] + noise[_ENC])
        m[_FLOW] += (g[_FLOW] * s[L.S_QL_DH:L.S_QL_DH + L.N_LINES] + b[_FLOW] + noise[_FLOW]) * dt
        theta = float(s[L.S_THETA])
        if self._theta_prev is None:
            self._theta_prev = theta
        m[_SHAFT] += g[_SHAFT] * (theta - self._theta_prev) + (b[_SHAFT] + noise[_SHAFT]) * dt
        z_prev = self._z
        self._advance(m * self._inv_res + self._phase, t0, dt)
        if z_prev is not None:
            self._reference_pulse(self._theta_prev, theta, float(z_prev[_SHAFT]), float(self._z[_SHAFT]), t0, dt)
        self._theta_prev = theta

        self._t = t
        mask = self._mask
        cnt = self._count.astype(np.int64) & mask
        frame = RawFrame(
            seq=self._seq, t_us=int(round(t * 1e6)),
            pressure_code=codes[:_NP].astype(np.int16),
            encoder_count=cnt[_ENC].astype(np.uint32), encoder_edge_us=self._edge_us[_ENC].copy(),
            flow_count=cnt[_FLOW].astype(np.uint32), flow_edge_us=self._edge_us[_FLOW].copy(),
            torque_code=int(codes[_TQ]),
            shaft_count=int(cnt[_SHAFT]), shaft_edge_us=int(self._edge_us[_SHAFT]),
            shaft_index_count=self._index_count & mask, shaft_index_us=self._index_us,
            temperature_code=self._temp_code.astype(np.uint16), coil_code=codes[_CO].astype(np.uint16))
        for name in _ARRAY_FIELDS:
            getattr(frame, name).setflags(write=False)
        self._frame = frame
        return frame

    def _advance(self, z: np.ndarray, t0: float, dt: float) -> None:
        """Counts floor(z) of the new counter positions; the time of each counter's last edge, with the
        motion over the period taken as linear. A stuck or dropped-out counter does not count, and a counter
        with missed counts loses each edge with its probability: what is missed is lost."""
        level = np.floor(z)
        if self._z is None:
            self._z = z
            self._count = level + self._lost
            return
        if self._c_any_frozen:
            frozen = self._c_frozen
            self._lost = np.where(frozen, self._count - level, self._lost)
            new = level + self._lost
            changed = (new != self._count) & ~frozen
        else:
            new = level + self._lost
            changed = new != self._count
        if self._c_any_miss and changed.any():
            for i in np.nonzero(changed & (self._c_miss > 0.0))[0]:
                d = new[i] - self._count[i]
                k = float(self._fault_rng(COUNTER_NAMES[i]).binomial(int(abs(d)), self._c_miss[i]))
                k = math.copysign(k, d)
                self._lost[i] -= k
                new[i] -= k
                changed[i] = new[i] != self._count[i]
        if changed.any():
            dz = z - self._z
            boundary = np.where(dz > 0.0, level, level + 1.0)     # the last integer the counter crossed
            frac = np.divide(boundary - self._z, dz, out=np.ones_like(dz), where=dz != 0.0)
            frac = np.minimum(np.maximum(frac, 0.0), 1.0)
            t_edge = np.rint((t0 + frac * dt) * 1e6).astype(np.int64)
            self._edge_us = np.where(changed, t_edge, self._edge_us)
            self._count = np.where(changed, new, self._count)
        self._z = z

    def _reference_pulse(self, th0: float, th1: float, z0: float, z1: float, t0: float, dt: float) -> None:
        """Latch the count when the true shaft angle passes the reference mark (index_angle + 2 pi k)."""
        if self._c_frozen[_SHAFT]:
            return
        two_pi = 2.0 * math.pi
        k0 = math.floor((th0 - self._index_angle) / two_pi)
        k1 = math.floor((th1 - self._index_angle) / two_pi)
        if k1 == k0:
            return
        mark = self._index_angle + two_pi * (k1 if k1 > k0 else k0)
        frac = min(1.0, max(0.0, (mark - th0) / (th1 - th0)))
        z = z0 + frac * (z1 - z0)
        self._index_count = int(math.floor(z) + self._lost[_SHAFT])
        self._index_us = int(round((t0 + frac * dt) * 1e6))

    def pt100_resistance(self, celsius):
        """IEC 60751 (Callendar-Van Dusen) resistance of the PT100 at ``celsius``."""
        tp = self.datasheet["temperature"]
        T = np.asarray(celsius, dtype=float)
        r = 1.0 + tp["A"] * T + tp["B"] * T ** 2
        r = r + np.where(T < 0.0, tp["C"] * (T - 100.0) * T ** 3, 0.0)
        return tp["R0_ohm"] * r

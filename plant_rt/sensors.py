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
injected fault does not change the noise of the other sensors. The noise of ``NOISE_BLOCK`` periods is drawn
at once (the same draws in the same order as period by period). Random faults (spikes with a probability,
missed counts) draw from a generator of their own sensor (``set_fault_rng``; by default spawned from the seed
for that sensor), so that they too leave every other sensor's samples unchanged.

The board never decodes: calibration (codes -> physical units) is the drivers' job (drivers/).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, fields, replace
from types import MappingProxyType

import numba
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
_NA, _NCNT = len(ANALOG_NAMES), len(COUNTER_NAMES)
_NP, _NC = len(PRESSURE_NAMES), len(COIL_NAMES)
_TQ = _NP                           # torque index in the analogue vector
_CO = slice(_NP + 1, _NP + 1 + _NC)  # coil currents
_NLIN = _NP + 1 + _NC               # channels coded linearly
_TE = slice(_NLIN, _NLIN + len(TEMPERATURE_NAMES))
_ENC, _FLOW, _SHAFT = slice(0, 2), slice(2, 4), 4

# Rows of the analogue matrix (one column per channel of ANALOG_NAMES): faults, filter state, this sample's
# spikes, and the linear coding (its rows are used for the first _NLIN channels only).
(_A_GAIN, _A_BIAS, _A_SIG, _A_DRIFT, _A_DOFF, _A_STUCK, _A_DROP, _A_FA, _A_FB, _A_FC, _A_Y, _A_U, _A_OUT,
 _A_SPIKE, _A_TRUTH, _A_SCALE, _A_OFFSET, _A_VLO, _A_VHI, _A_ADC_LO, _A_INV_LSB, _A_NMAX, _A_CODE_OFF,
 _A_DROP_CODE, _A_CODES) = range(25)
# Rows of the counter matrix (one column per counter of COUNTER_NAMES).
(_C_GAIN, _C_BIAS, _C_SIG, _C_DRIFT, _C_DOFF, _C_FROZEN, _C_INV_RES, _C_PHASE, _C_DIR, _C_X0, _C_M, _C_Z,
 _C_ZNEW, _C_LEVEL, _C_NEW, _C_CHANGED, _C_COUNT, _C_LOST, _C_SPIKE) = range(19)
# The integer state and outputs: edge times of the counters, the reference pulse's latched count and time, the
# torque code; they open the frame buffer, followed by the counter registers and the coil and pressure codes.
_E_INDEX_COUNT, _E_INDEX_US, _E_TORQUE = _NCNT, _NCNT + 1, _NCNT + 2
_I64, _U32, _U16, _I16 = (np.dtype(d) for d in (np.int64, np.uint32, np.uint16, np.int16))
_FRAME_LAYOUT = (("int", _I64, _NCNT + 3), ("counts", _U32, _NCNT), ("coil", _U16, _NC), ("pressure", _I16, _NP))
_OFFSET = dict(zip([n for n, _, _ in _FRAME_LAYOUT],
                   np.cumsum([0] + [d.itemsize * k for _, d, k in _FRAME_LAYOUT[:-1]]).tolist()))
_FRAME_BYTES = sum(d.itemsize * k for _, d, k in _FRAME_LAYOUT)
_OFF_ENC_US, _OFF_FLOW_US = _OFFSET["int"], _OFFSET["int"] + 16
_OFF_ENC, _OFF_FLOW = _OFFSET["counts"], _OFFSET["counts"] + 8
#: periods of noise drawn at once: the same draws in the same order as one period at a time
NOISE_BLOCK = 64
# What one sample does (flags of the compiled steps).
_FIRST, _A_DRIFTING, _C_DRIFTING, _SPIKES = 1, 2, 4, 8


class SensorBoard:
    """The lab's sensors and converter boards, sampled once per I/O period: ``sample(plant) -> RawFrame``.

    ``P`` is the parameter tree of ``machine.params.load()`` (``P['sensors']`` is machine/data/sensors.toml);
    ``seed`` makes the noise and the counters' initial phases reproducible. ``datasheet`` is the sensors
    table as a lab's calibration sheet: what the drivers decode with (faults do not change it).

    Internally all analogue channels are the columns of one matrix (``ANALOG_NAMES``) and all counters of
    another (``COUNTER_NAMES``), whose rows hold the per-channel constants, fault values and state; a sample
    runs compiled over them, with the random draws on the numpy Generators (a period costs a few us).
    """

    def __init__(self, P: dict, seed: int = 0):
        self.datasheet = ds = copy.deepcopy(P["sensors"])
        self.seed = seed
        self.counter_bits = bits = int(ds["board"]["counter_bits"])
        self._mask = (1 << bits) - 1
        rng_analog, rng_counter, rng_phase = (np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(3))
        self._rng_a, self._rng_c = rng_analog, rng_counter
        self._noise_a, self._noise_c = np.empty((NOISE_BLOCK, _NA)), np.empty((NOISE_BLOCK, _NCNT))
        self._k_noise = NOISE_BLOCK                 # the row of the noise blocks this sample takes
        pr, tq, tp, cc, adc = ds["pressure"], ds["torque"], ds["temperature"], ds["coil_current"], ds["adc"]
        na, nc = _NA, _NCNT
        self._A = A = np.zeros((25, na))
        self._C = C = np.zeros((19, nc))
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
        A[_A_SCALE:_A_CODE_OFF + 1, :_NLIN] = np.array(spec, dtype=float).T
        # no signal: 0 at every linear converter's input; an open PT100 reads full scale
        A[_A_DROP_CODE, :_NLIN] = (np.minimum(np.maximum(np.rint(-A[_A_ADC_LO, :_NLIN] * A[_A_INV_LSB, :_NLIN]), 0.0),
                                              A[_A_NMAX, :_NLIN]) - A[_A_CODE_OFF, :_NLIN])
        self._drop_temp_code = float(2 ** tp["code_bits"] - 1)
        A[_A_TRUTH, _TE] = tp["oil_C"]
        en, fl, sp = ds["encoder"], ds["flow"], ds["speed"]
        self.encoder_resolution_m = en["drum_circumference_m"] / (en["pulses_per_rev"] * en["edges_per_pulse"])
        self.flow_resolution_m3 = fl["pulse_volume_m3"] / fl["edges_per_pulse"]
        self.shaft_resolution_rad = 2.0 * math.pi / (sp["pulses_per_rev"] * sp["edges_per_pulse"])
        C[_C_INV_RES] = 1.0 / np.array([self.encoder_resolution_m] * 2 + [self.flow_resolution_m3] * 2
                                       + [self.shaft_resolution_rad])
        C[_C_PHASE] = rng_phase.random(nc)          # where each counter starts inside its first count
        self._csigma = np.array([en["noise_sigma_m"]] * 2 + [fl["noise_sigma_m3_s"]] * 2 + [sp["noise_sigma_rad_s"]])
        C[_C_DIR, _ENC] = en["direction"]
        self._index_angle = float(sp["index_angle_rad"])
        self._temp_period = float(tp["update_period_s"])
        # fault rows (healthy)
        A[_A_GAIN] = 1.0
        C[_C_GAIN] = 1.0
        self._a_extra, self._c_extra = np.zeros(na), np.zeros(nc)
        self._c_stuck, self._c_drop = np.zeros(nc, dtype=bool), np.zeros(nc, dtype=bool)
        self._c_miss = np.zeros(nc)
        self._spikes: dict[str, list] = {}      # name -> [analogue?, index, amplitude, every_s, probability, next_t]
        self._fault_rngs: dict[str, np.random.Generator] = {}
        self._refresh()
        # state: the matrices' state rows, the counters' edge times and reference pulse, the frame's codes
        self._dt = None                     # the period the filter coefficients are for
        self._filters: dict[float, tuple] = {}
        # the frame buffer: each frame's arrays are read-only views of a bytes copy of it
        self._frame_buf = buf = np.zeros(_FRAME_BYTES, dtype=np.uint8)
        self._E, self._counts, self._coil_out, self._pressure_out = (
            buf[_OFFSET[n]:_OFFSET[n] + d.itemsize * k].view(d) for n, d, k in _FRAME_LAYOUT)
        self._E[:_NCNT + 2] = -1
        self._E[_E_INDEX_COUNT] = 0
        self._theta = np.zeros(1)           # the shaft angle at the last sample
        self._temp_code = None
        self._temp_out = None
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
            i, M, r = ANALOG_NAMES.index(name), self._A, _A_GAIN
            self._a_extra[i] = f.noise
            M[_A_STUCK, i], M[_A_DROP, i] = f.stuck, f.dropout
        else:
            i, M, r = COUNTER_NAMES.index(name), self._C, _C_GAIN
            self._c_extra[i], self._c_stuck[i], self._c_drop[i], self._c_miss[i] = f.noise, f.stuck, f.dropout, \
                f.missed_counts
        gain, bias, _, drift, doff = r, r + 1, r + 2, r + 3, r + 4     # the same first rows in both matrices
        M[gain, i], M[bias, i] = f.gain, f.bias
        if M[drift, i] != f.drift:
            M[drift, i], M[doff, i] = f.drift, 0.0
        old = self._spikes.get(name)
        spec = [analog, i, f.spike, f.spike_every_s, f.spike_probability]
        if f.spike == 0.0 or (f.spike_every_s == 0.0 and f.spike_probability == 0.0):
            self._spikes.pop(name, None)
        elif old is None or old[:5] != spec:
            self._spikes[name] = spec + [None]
        self._refresh()

    def _refresh(self) -> None:
        A, C = self._A, self._C
        A[_A_SIG] = np.sqrt(self._sigma ** 2 + self._a_extra ** 2)
        C[_C_SIG] = np.sqrt(self._csigma ** 2 + self._c_extra ** 2)
        C[_C_FROZEN] = self._c_stuck | self._c_drop
        self._a_any_stuck = bool(A[_A_STUCK].any())
        self._a_any_drop = bool(A[_A_DROP].any())
        self._c_any_miss = bool(self._c_miss.any())
        self._flags = ((_A_DRIFTING if A[_A_DRIFT].any() else 0) | (_C_DRIFTING if C[_C_DRIFT].any() else 0)
                       | (_SPIKES if self._spikes else 0))

    def _spike_values(self, t: float) -> None:
        """This sample's spikes, into the spike rows of the analogue and counter matrices."""
        a, c = self._A[_A_SPIKE], self._C[_C_SPIKE]
        a[:] = 0.0
        c[:] = 0.0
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

    # ------------------------------------------------------------------ sampling
    def sample(self, plant) -> RawFrame:
        """The raw frame at the end of the period the plant has just completed.

        Reads only the plant's public truth: ``plant.t``, ``plant.s`` / ``plant.u`` by ``machine.layout``
        and ``plant.piston_positions()``. Sampling twice at the same time returns the same frame.

        The channel arithmetic runs compiled (``_sample_analog``, ``_sample_counters``, ``_count_edges``) on
        the board's matrices; the random draws stay here, on the numpy Generators, in a fixed order.
        """
        t = float(plant.t)
        if t == self._t:
            return self._frame
        first = self._t is None
        dt = 0.0 if first else t - self._t
        t0 = t if first else self._t
        self._seq += 1
        A, C = self._A, self._C
        flags = self._flags | (_FIRST if first else 0)
        if not first and dt > 0.0 and dt != self._dt:
            self._filter(dt)
        if flags & _SPIKES:
            self._spike_values(t)
        k = self._k_noise
        if k == NOISE_BLOCK:
            self._rng_a.standard_normal(out=self._noise_a)
            self._rng_c.standard_normal(out=self._noise_c)
            k = 0
        self._k_noise = k + 1
        s = plant.s
        x1, x2 = plant.piston_positions()
        _sample_analog(s, plant.u, A, self._noise_a, k, flags, dt, self._pressure_out, self._coil_out, self._E)
        if self._c_any_miss and not first:
            if _sample_counters(s, C, self._noise_c, k, flags, dt, x1, x2, self._theta):
                self._miss_counts()
            _count_edges(s, C, self._E, self._counts, t0, dt, self._theta, self._index_angle, self._mask)
        else:
            _sample_and_count(s, C, self._noise_c, k, self._E, self._counts, flags, t0, dt, x1, x2,
                              self._theta, self._index_angle, self._mask)

        # ---- PT100s: a converter result every update period ----------------------------------------------
        if self._temp_next is None or t >= self._temp_next - 1e-9:
            tp = self.datasheet["temperature"]
            r = self.pt100_resistance(A[_A_OUT, _TE])
            n = 2 ** tp["code_bits"]
            code = np.minimum(np.maximum(np.rint(r / tp["reference_ohm"] * n), 0.0), n - 1.0)
            if self._a_any_stuck and self._temp_code is not None:
                code = np.where(A[_A_STUCK, _TE] != 0.0, self._temp_code, code)
            if self._a_any_drop:
                code = np.where(A[_A_DROP, _TE] != 0.0, self._drop_temp_code, code)
            self._temp_code = code
            self._temp_out = code.astype(np.uint16)             # shared by the frames until the next result
            self._temp_out.setflags(write=False)
            self._temp_next = t + self._temp_period if self._temp_next is None else self._temp_next + self._temp_period

        self._t = t
        E, by, fb = self._E.tolist(), self._frame_buf.tobytes(), np.frombuffer
        frame = RawFrame(
            seq=self._seq, t_us=int(round(t * 1e6)), pressure_code=fb(by, _I16, _NP, _OFFSET["pressure"]),
            encoder_count=fb(by, _U32, 2, _OFF_ENC), encoder_edge_us=fb(by, _I64, 2, _OFF_ENC_US),
            flow_count=fb(by, _U32, 2, _OFF_FLOW), flow_edge_us=fb(by, _I64, 2, _OFF_FLOW_US),
            torque_code=E[_E_TORQUE], shaft_count=int(self._counts[_SHAFT]), shaft_edge_us=E[_SHAFT],
            shaft_index_count=E[_E_INDEX_COUNT] & self._mask, shaft_index_us=E[_E_INDEX_US],
            temperature_code=self._temp_out, coil_code=fb(by, _U16, _NC, _OFFSET["coil"]))
        self._frame = frame
        return frame

    def _filter(self, dt: float) -> None:
        """The first-order lags' coefficients for a period dt: the exact response of tau y' = x - y to an input
        moving linearly over the period (first-order hold), kept per period length."""
        coef = self._filters.get(dt)
        if coef is None:
            tau = self._tau
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                a = np.where(tau > 0.0, np.exp(-dt / np.where(tau > 0.0, tau, 1.0)), 0.0)
            if len(self._filters) >= 64:            # periods of a varying length: keep the recent ones
                self._filters.clear()
            coef = self._filters[dt] = np.stack((a, 1.0 - a, (a * dt - tau * (1.0 - a)) / dt))
        self._A[_A_FA:_A_FC + 1] = coef
        self._dt = dt

    def _miss_counts(self) -> None:
        """Counters with missed counts lose each new edge with their probability: what is missed is lost."""
        C = self._C
        new, count, lost, changed = C[_C_NEW], C[_C_COUNT], C[_C_LOST], C[_C_CHANGED]
        for i in np.nonzero((changed != 0.0) & (self._c_miss > 0.0))[0]:
            d = new[i] - count[i]
            k = float(self._fault_rng(COUNTER_NAMES[i]).binomial(int(abs(d)), self._c_miss[i]))
            k = math.copysign(k, d)
            lost[i] -= k
            new[i] -= k
            changed[i] = new[i] != count[i]

    def pt100_resistance(self, celsius):
        """IEC 60751 (Callendar-Van Dusen) resistance of the PT100 at ``celsius``."""
        tp = self.datasheet["temperature"]
        T = np.asarray(celsius, dtype=float)
        r = 1.0 + tp["A"] * T + tp["B"] * T ** 2
        below = T < 0.0
        if below.any():                                     # the C term exists below 0 degC only
            r = r + np.where(below, tp["C"] * (T - 100.0) * T ** 3, 0.0)
        return tp["R0_ohm"] * r


# ---- the compiled steps of a sample (numpy's element-wise arithmetic, in the same order) -------------------
@numba.njit(cache=True)
def _clip(x, lo, hi):
    """np.minimum(np.maximum(x, lo), hi) (NaN stays NaN)."""
    if x < lo:
        x = lo
    if x > hi:
        x = hi
    return x


@numba.njit(cache=True)
def _sample_analog(s, u, A, noise, k, flags, dt, pressure_out, coil_out, E):
    """Analogue channels: truth -> gain/bias (+ drift) -> first-order lag -> noise (+ spike) -> the linear
    channels' output voltage (limits) and converter code (held when stuck, the no-signal code at dropout)."""
    first = flags & _FIRST
    for i in range(_NP):
        A[_A_TRUTH, i] = s[L.S_P_LINE + i] if i < 2 else (s[L.S_P_CYL + i - 2] if i < 6 else u[L.U_TANK])
    A[_A_TRUTH, _TQ] = s[L.S_TORQUE]
    for i in range(_NC):
        A[_A_TRUTH, _TQ + 1 + i] = s[L.S_COIL_I + i]
    for i in range(A.shape[1]):
        x = A[_A_GAIN, i] * A[_A_TRUTH, i] + A[_A_BIAS, i]
        if flags & _A_DRIFTING:
            A[_A_DOFF, i] += A[_A_DRIFT, i] * dt
            x = x + A[_A_DOFF, i]
        if first:
            A[_A_Y, i] = x
        elif dt > 0.0:
            A[_A_Y, i] = A[_A_FA, i] * A[_A_Y, i] + A[_A_FB, i] * x + A[_A_FC, i] * (x - A[_A_U, i])
        A[_A_U, i] = x
        y = A[_A_Y, i] + A[_A_SIG, i] * noise[k, i]
        if flags & _SPIKES:
            y = y + A[_A_SPIKE, i]
        A[_A_OUT, i] = y
        if i >= _NLIN:
            continue
        volts = _clip(A[_A_OFFSET, i] + A[_A_SCALE, i] * y, A[_A_VLO, i], A[_A_VHI, i])
        code = _clip(np.rint((volts - A[_A_ADC_LO, i]) * A[_A_INV_LSB, i]), 0.0, A[_A_NMAX, i]) - A[_A_CODE_OFF, i]
        if not first and A[_A_STUCK, i] != 0.0:
            code = A[_A_CODES, i]
        A[_A_CODES, i] = code
        if A[_A_DROP, i] != 0.0:
            code = A[_A_DROP_CODE, i]
        if i < _NP:
            pressure_out[i] = np.int16(code)
        elif i == _TQ:
            E[_E_TORQUE] = np.int64(code)
        else:
            coil_out[i - _TQ - 1] = np.uint16(code)


@numba.njit(cache=True)
def _sample_counters(s, C, noise_c, k, flags, dt, x1, x2, theta_prev):
    """Counter measurands since power-up (encoders: position; flow meters and speed pick-up: integrated rates,
    with gain/bias, drift, noise and spikes), their positions z in counts and the counts they reach (a frozen
    counter loses what it does not count). Returns whether any count changes."""
    first = flags & _FIRST
    theta = s[L.S_THETA]
    if first:
        C[_C_X0, 0], C[_C_X0, 1] = x1, x2
        theta_prev[0] = theta
    any_changed = False
    for i in range(C.shape[1]):
        noise = C[_C_SIG, i] * noise_c[k, i]
        if flags & _SPIKES:
            noise = noise + C[_C_SPIKE, i]
        g, b = C[_C_GAIN, i], C[_C_BIAS, i]
        if flags & _C_DRIFTING:
            C[_C_DOFF, i] += C[_C_DRIFT, i] * dt
            b = b + C[_C_DOFF, i]
        if i < 2:
            C[_C_M, i] = C[_C_DIR, i] * (g * ((x1 if i == 0 else x2) - C[_C_X0, i]) + b + noise)
        elif i < 4:
            C[_C_M, i] += (g * s[L.S_QL_DH + i - 2] + b + noise) * dt
        else:
            C[_C_M, i] += g * (theta - theta_prev[0]) + (b + noise) * dt
        z = C[_C_M, i] * C[_C_INV_RES, i] + C[_C_PHASE, i]
        level = np.floor(z)
        C[_C_LEVEL, i] = level
        if first:
            C[_C_Z, i] = z
            C[_C_COUNT, i] = level + C[_C_LOST, i]
            continue
        frozen = C[_C_FROZEN, i] != 0.0
        if frozen:
            C[_C_LOST, i] = C[_C_COUNT, i] - level
        new = level + C[_C_LOST, i]
        C[_C_NEW, i] = new
        changed = new != C[_C_COUNT, i] and not frozen
        C[_C_CHANGED, i] = 1.0 if changed else 0.0
        any_changed |= changed
        C[_C_ZNEW, i] = z
    return any_changed


@numba.njit(cache=True)
def _count_edges(s, C, E, counts, t0, dt, theta_prev, index_angle, mask):
    """The new counts, the 1 us time of each counter's last edge (the motion over the period taken as linear),
    the shaft's reference pulse (the count latched where the true angle passes the mark) and the masked
    counter registers."""
    theta = s[L.S_THETA]
    z_shaft0 = C[_C_Z, _SHAFT]
    for i in range(C.shape[1]):
        z, z_old = C[_C_ZNEW, i], C[_C_Z, i]
        if C[_C_CHANGED, i] != 0.0:
            dz = z - z_old
            level = C[_C_LEVEL, i]
            boundary = level if dz > 0.0 else level + 1.0       # the last integer the counter crossed
            frac = (boundary - z_old) / dz if dz != 0.0 else 1.0
            frac = _clip(frac, 0.0, 1.0)
            E[i] = np.int64(np.rint((t0 + frac * dt) * 1e6))
            C[_C_COUNT, i] = C[_C_NEW, i]
        C[_C_Z, i] = z
    if C[_C_FROZEN, _SHAFT] == 0.0:
        th0, th1 = theta_prev[0], theta
        two_pi = 2.0 * np.pi
        k0 = np.floor((th0 - index_angle) / two_pi)
        k1 = np.floor((th1 - index_angle) / two_pi)
        if k1 != k0:
            mark = index_angle + two_pi * (k1 if k1 > k0 else k0)
            frac = (mark - th0) / (th1 - th0)
            frac = frac if frac > 0.0 else 0.0                  # min(1.0, max(0.0, frac)), Python's order
            frac = frac if frac < 1.0 else 1.0
            z = z_shaft0 + frac * (C[_C_Z, _SHAFT] - z_shaft0)
            E[_E_INDEX_COUNT] = np.int64(np.floor(z) + C[_C_LOST, _SHAFT])
            E[_E_INDEX_US] = np.int64(np.rint((t0 + frac * dt) * 1e6))
    theta_prev[0] = theta
    for i in range(C.shape[1]):
        counts[i] = np.uint32(np.int64(C[_C_COUNT, i]) & mask)


@numba.njit(cache=True)
def _sample_and_count(s, C, noise_c, k, E, counts, flags, t0, dt, x1, x2, theta_prev, index_angle, mask):
    """``_sample_counters`` then ``_count_edges`` (no missed-count draws in between); on the first sample the
    counters only take their positions."""
    _sample_counters(s, C, noise_c, k, flags, dt, x1, x2, theta_prev)
    if flags & _FIRST:
        for i in range(C.shape[1]):
            counts[i] = np.uint32(np.int64(C[_C_COUNT, i]) & mask)
        return
    _count_edges(s, C, E, counts, t0, dt, theta_prev, index_angle, mask)

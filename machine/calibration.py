"""Raw codes to physical units: the calibration the drivers apply, built from the sensors' data sheet.

The data sheet is the ``sensors`` table (machine/data/sensors.toml, or whatever a backend reads it from): ranges,
output spans, converter resolutions, pulse counts. Decoding lives here, in the driver layer, so that every
backend (in memory, CAN) hands the interfaces the same raw codes and gets the same readings.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np


@dataclass(frozen=True)
class Adc:
    """A converter: ``bits`` over ``v_min..v_max``; two's-complement codes if ``signed``."""

    bits: int
    v_min: float
    v_max: float
    signed: bool

    @property
    def lsb(self) -> float:
        return (self.v_max - self.v_min) / 2 ** self.bits

    def volts(self, code) -> np.ndarray:
        offset = 2 ** (self.bits - 1) if self.signed else 0
        return (np.asarray(code, dtype=float) + offset) * self.lsb + self.v_min


@dataclass(frozen=True)
class Linear:
    """A transducer's linear output: physical ``x_lo..x_hi`` maps to ``v_lo..v_hi`` volts."""

    x_lo: float
    x_hi: float
    v_lo: float
    v_hi: float

    def value(self, volts) -> np.ndarray:
        return self.x_lo + (np.asarray(volts, dtype=float) - self.v_lo) * (self.x_hi - self.x_lo) / (self.v_hi - self.v_lo)

    def per_volt(self) -> float:
        return (self.x_hi - self.x_lo) / (self.v_hi - self.v_lo)


@dataclass(frozen=True)
class Rtd:
    """PT100 (IEC 60751) read by a ratiometric converter: code = R / R_ref * 2^bits."""

    R0: float
    A: float
    B: float
    C: float
    R_ref: float
    bits: int

    def resistance(self, code) -> np.ndarray:
        return np.asarray(code, dtype=float) / 2 ** self.bits * self.R_ref

    def celsius(self, code) -> np.ndarray:
        r = self.resistance(code) / self.R0
        # T >= 0: the quadratic of Callendar-Van Dusen solved exactly
        t = (-self.A + np.sqrt(np.maximum(self.A ** 2 - 4.0 * self.B * (1.0 - r), 0.0))) / (2.0 * self.B)
        cold = r < 1.0
        if np.any(cold):                       # below 0 C: Newton on the full equation from the quadratic root
            tc = np.where(cold, t, 0.0)
            for _ in range(8):
                f = 1.0 + self.A * tc + self.B * tc ** 2 + self.C * (tc - 100.0) * tc ** 3 - r
                df = self.A + 2.0 * self.B * tc + self.C * (4.0 * tc ** 3 - 300.0 * tc ** 2)
                tc = tc - f / df
            t = np.where(cold, tc, t)
        return t


@dataclass(frozen=True)
class Window:
    """Settings of an M/T rate estimate (drivers.estimators.EdgeRate)."""

    window_s: float
    timeout_s: float


@dataclass(frozen=True)
class CoilDiagnosis:
    boost_s: float
    pull_in_min_A: float
    hold_min_A: float
    hold_max_A: float
    settle_s: float
    off_max_A: float
    off_settle_s: float


@dataclass(frozen=True)
class Calibration:
    """Everything the drivers need to decode a board's raw frame."""

    counter_bits: int
    pressure_adc: Adc
    pressure: Linear
    encoder_m_per_count: float
    encoder_direction: tuple[int, ...]
    flow_m3_per_count: float
    torque_adc: Adc
    torque: Linear
    shaft_rad_per_count: float
    index_angle_rad: float
    rtd: Rtd
    coil_adc: Adc                     # amperes on its "volt" axis: range_A over bits
    encoder_window: Window
    speed_window: Window
    flow_window: Window
    coil: CoilDiagnosis

    @classmethod
    def from_datasheet(cls, ds: Mapping) -> "Calibration":
        a = ds["adc"]
        adc = Adc(int(a["bits"]), float(a["range_V"][0]), float(a["range_V"][1]), bool(a["signed"]))
        pr, en, fl, tq, sp, tp, cc = (ds[k] for k in ("pressure", "encoder", "flow", "torque", "speed",
                                                       "temperature", "coil_current"))
        est, dg = ds["estimation"], ds["diagnosis"]["coil"]
        vn = float(tq["output_V_at_nominal"])
        return cls(
            counter_bits=int(ds["board"]["counter_bits"]),
            pressure_adc=adc,
            pressure=Linear(*map(float, pr["range_Pa"]), *map(float, pr["output_V"])),
            encoder_m_per_count=en["drum_circumference_m"] / (en["pulses_per_rev"] * en["edges_per_pulse"]),
            encoder_direction=tuple(int(d) for d in en["direction"]),
            flow_m3_per_count=fl["pulse_volume_m3"] / fl["edges_per_pulse"],
            torque_adc=adc,
            torque=Linear(-float(tq["nominal_Nm"]), float(tq["nominal_Nm"]), -vn, vn),
            shaft_rad_per_count=2.0 * math.pi / (sp["pulses_per_rev"] * sp["edges_per_pulse"]),
            index_angle_rad=float(sp["index_angle_rad"]),
            rtd=Rtd(tp["R0_ohm"], tp["A"], tp["B"], tp["C"], tp["reference_ohm"], int(tp["code_bits"])),
            coil_adc=Adc(int(cc["bits"]), float(cc["range_A"][0]), float(cc["range_A"][1]), False),
            encoder_window=Window(est["encoder"]["window_s"], est["encoder"]["timeout_s"]),
            speed_window=Window(est["speed"]["window_s"], est["speed"]["timeout_s"]),
            flow_window=Window(est["flow"]["window_s"], est["flow"]["timeout_s"]),
            coil=CoilDiagnosis(dg["boost_s"], dg["pull_in_min_A"], dg["hold_band_A"][0], dg["hold_band_A"][1],
                               dg["settle_s"], dg["off_max_A"], dg["off_settle_s"]),
        )

    @property
    def pressure_step_Pa(self) -> float:
        """One ADC code in pascals."""
        return self.pressure_adc.lsb * self.pressure.per_volt()

"""The board's frame types: what crosses the mock I/O board each I/O period (thesis 4.4, REFERENCE section 4).

``RawFrame``: the boards' raw sensor outputs of one period (converter codes, counts, edge times), in the
orders of ``machine.catalogue``; ``ActuatorCommands``: everything the boards accept from the controllers. Both
sides use these types: the plant's board produces frames and takes commands, the CAN codec carries them, the
drivers decode and encode them.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields

import numpy as np

from machine.catalogue import N_ACT, N_DVS, N_PORT_VALVES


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


RAW_FIELDS = tuple(f.name for f in fields(RawFrame))


def raw_frame(values: dict) -> RawFrame:
    """A ``RawFrame`` from a dict of all its fields (``RAW_FIELDS``, none else: the caller's duty), the object
    the dataclass builds, without its frozen per-field ``__setattr__`` calls (a third of the time: a receiver
    builds one every I/O period)."""
    frame = object.__new__(RawFrame)
    frame.__dict__.update(values)
    return frame


@dataclass
class ActuatorCommands:
    """Everything the boards accept from the controllers, held until replaced."""

    valves_on: np.ndarray = field(default_factory=lambda: np.zeros(N_DVS, dtype=bool))
    spool: np.ndarray = field(default_factory=lambda: np.zeros(N_ACT))          # amplifier command -1..1
    dhpms_mode: np.ndarray = field(default_factory=lambda: np.zeros(N_PORT_VALVES))
    dhpms_on: np.ndarray = field(default_factory=lambda: np.zeros(N_PORT_VALVES))
    dhpms_off: np.ndarray = field(default_factory=lambda: np.zeros(N_PORT_VALVES))
    speed_ref: float | None = None                                              # rad/s; None: keep

"""The bench's standard recording channels: topic names, kinds and field lists.

Plain data, no coupling to the plant or controller code: the processes that own the values fill them in
this order. Sizes, array orders and names follow the machine's catalogue (``machine.catalogue``: 48 DVS valves
then 18 DHPMS port valves in ``valve_opening``, spelled as ``machine.catalogue.VALVE_NAMES``; 6 DHPMS
chambers, 2 supply lines, 4 cylinder chambers, 2 joints). DFCU state codes: the 6-bit valve pattern of a DFCU
(bit k = valve k open), ``a*4 + d``.

Units: SI (Pa, m, m/s, rad, rad/s, N m, m^3/s, A, J); times in the message times (ns), ``t`` in s.
Use ``declare(rec)`` to declare them all on a ``Recorder`` and get the handles.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

from machine.catalogue import N_ACT, N_CYL_CH, N_DFCU, N_DVS, N_LINES, N_LOSS, N_ON_OFF, N_PORT_VALVES, PISTONS

from . import schemas as S
from .writer import _struct_name_for

# ---- topics ------------------------------------------------------------------------------------------
PLANT_TRUTH = "/plant/truth"
SENSORS = "/sensors"
CAN_RAW = "/can/raw"
CAN_DECODED = "/can/decoded"
CONTROLLER_MBC = "/controller/mbc"
CONTROLLER_DHPMS = "/controller/dhpms"
TIMING = "/timing"
EVENTS = "/events"
LOG = "/log"
SUMMARY = "/summary"
LOOP = "/loop"
CONTROLLER_TIMING = "/controller/timing"

# '/can/raw' flags (bit field)
CAN_FLAG_EXTENDED = 1 << 0
CAN_FLAG_FD = 1 << 1
CAN_FLAG_BRS = 1 << 2
CAN_FLAG_ESI = 1 << 3
CAN_FLAG_ERROR = 1 << 4
CAN_FLAG_REMOTE = 1 << 5
CAN_FLAG_RX = 1 << 6        # received by the recording node (0: sent by it)
CAN_MAX_DATA = 64

# event kinds the bench uses on '/events' (free text is allowed; these are the stable names)
EVENT_KINDS = ("run_start", "run_end", "fault_start", "fault_end", "watchdog_trip", "safe_state", "mode_switch",
               "relief_open", "relief_close", "cavitation", "overrun", "frame_timeout", "process_exit", "foreign_command",
               "mode_target", "note")


@dataclass(frozen=True)
class ChannelSpec:
    topic: str
    kind: str                                        # "packed" | "json"
    fields: Mapping[str, str] | None = None          # packed
    json_schema: Mapping[str, Any] | None = None     # json
    schema_name: str | None = None
    rate_hz: float | None = None                     # nominal rate (None: on events)
    description: str = ""
    units: Mapping[str, str] = field(default_factory=dict)

    def declare(self, rec) -> Any:
        if self.kind == "packed":
            return rec.channel(self.topic, dict(self.fields), kind="packed", schema_name=self.schema_name,
                               units=dict(self.units) or None, description=self.description)
        return rec.channel(self.topic, json_schema=dict(self.json_schema), kind="json",
                           schema_name=self.schema_name, description=self.description)

    @property
    def layout(self) -> S.PackedLayout | None:
        if self.kind != "packed":
            return None
        name = self.schema_name or _struct_name_for(self.topic)
        module = S.DEFAULT_MODULE
        if "::" in name:
            module, name = name.rsplit("::", 1)
        return S.PackedLayout(name, dict(self.fields), module=module)

    @property
    def bytes_per_message(self) -> int:
        lay = self.layout
        return lay.message_size if lay is not None else 0


def _arr(code: str, n: int) -> str:
    return f"{code}[{n}]"


PLANT_TRUTH_FIELDS: dict[str, str] = {
    "t": "f8",                                   # plant time of the sample [s]
    "theta": "f8", "omega": "f8", "torque": "f8",  # DHPMS shaft angle [rad], speed [rad/s], torque [N m]
    "p_chamber": _arr("f8", PISTONS),         # DHPMS chamber pressures [Pa]
    "p_line": _arr("f8", N_LINES),               # supply line pressures [Pa]
    "p_cyl": _arr("f8", N_CYL_CH),               # cylinder chamber pressures [Pa]
    "q": _arr("f8", 2), "qd": _arr("f8", 2),     # boom joint angles [rad] and rates [rad/s]
    "x_cyl": _arr("f8", N_ACT), "v_cyl": _arr("f8", N_ACT),  # piston positions [m], velocities [m/s]
    "tip": _arr("f8", 2),                        # tip position x, y [m]
    "q_line": _arr("f8", N_LINES),               # DHPMS flow into each line [m^3/s]
    "q_cyl": _arr("f8", N_CYL_CH),               # flow into each cylinder chamber [m^3/s]
    "valve_opening": _arr("f8", N_ON_OFF),       # 0..1, 48 DVS then 18 DHPMS port valves
    "coil_current": _arr("f8", N_DVS),           # DVS coil currents [A]
    "E_PM": "f8", "E_IN": _arr("f8", N_LINES), "E_OUT": _arr("f8", N_ACT),  # energies since start [J]
    "losses": _arr("f8", N_LOSS),                # dissipated energy by place (LOSS_NAMES) [J]
    "stored": "f8",                              # stored energy (oil + boom) [J]
    "cavitating": _arr("bool", N_CYL_CH + PISTONS),
    "relief_open": _arr("bool", 4),              # DHPMS, lines, cylinder reliefs
}

# the drivers' measured frame of one I/O period, what the controller sees (hil.meter.SensorFrame; Table 1's
# sensors, machine.catalogue's names): the float64 fields first, contiguous, then the frame's number
SENSORS_FIELDS: dict[str, str] = {
    "t": "f8",                                   # board time of the frame [s]
    "p_line": _arr("f8", N_LINES),               # pressure.line.A/B [Pa, gauge]
    "p_cyl": _arr("f8", N_CYL_CH),               # pressure.lift.A/B, pressure.tilt.A/B [Pa, gauge]
    "p_tank": "f8",                              # pressure.tank [Pa, gauge]
    "x_cyl": _arr("f8", N_ACT), "v_cyl": _arr("f8", N_ACT),  # encoder.lift/tilt: positions [m], M/T velocities [m/s]
    "shaft_speed": "f8",                         # speed.shaft, M/T [rad/s]
    "shaft_angle": "f8",                         # shaft angle from the reference pulse [rad, 0..2 pi; nan before it]
    "torque": "f8",                              # torque.shaft [N m]
    "q_flow": _arr("f8", N_LINES),               # flow.line.A/B, M/T [m^3/s]
    "volume": _arr("f8", N_LINES),               # flow.line.A/B, counted volume since the start [m^3]
    "oil_temp": _arr("f8", 2),                   # temperature.oil.tank/return [degC]
    "coil_current": _arr("f8", N_DVS),           # coil current read-back of the 48 DVS valves [A]
    "seq": "u4",                                 # the board's frame number
}
SENSORS_UNITS = {"t": "s", "p_line": "Pa", "p_cyl": "Pa", "p_tank": "Pa", "x_cyl": "m", "v_cyl": "m/s",
                 "shaft_speed": "rad/s", "shaft_angle": "rad", "torque": "N m", "q_flow": "m^3/s", "volume": "m^3",
                 "oil_temp": "degC", "coil_current": "A"}

CAN_RAW_FIELDS: dict[str, str] = {
    "can_id": "u4",                    # arbitration id (11 or 29 bits; CAN_FLAG_EXTENDED says which)
    "dlc": "u1",                       # payload length in bytes (0..64), not the DLC code
    "flags": "u1",                     # CAN_FLAG_* bits
    "bus": "u1",                       # bus index (0: hil/can0)
    "data": _arr("u1", CAN_MAX_DATA),  # payload, zero padded to 64 bytes
}

CONTROLLER_MBC_FIELDS: dict[str, str] = {
    "t": "f8",
    "mode_target": _arr("i4", N_ACT), "mode_actual": _arr("i4", N_ACT),
    "x_ref": _arr("f8", N_ACT), "v_ref": _arr("f8", N_ACT),
    "x_est": _arr("f8", N_ACT), "v_est": _arr("f8", N_ACT),
    "p_est": _arr("f8", N_CYL_CH), "p_supply_ref": _arr("f8", N_LINES),
    "q_ref": _arr("f8", N_ACT), "q_est": _arr("f8", N_ACT),
    "dfcu_state": _arr("i4", N_ACT * N_DFCU),     # 6-bit open pattern per DFCU, a*4 + d
    "cost": _arr("f8", N_ACT),
    "search_evals": _arr("i4", N_ACT),
}

CONTROLLER_DHPMS_FIELDS: dict[str, str] = {
    "t": "f8",
    "piston_mode": _arr("i4", PISTONS),            # per piston: 0 idle, 1 pump A, 2 pump B, -1 motor A, -2 motor B
    "port_cmd": _arr("bool", N_PORT_VALVES),              # i*3 + j
    "p_ref": _arr("f8", N_LINES), "p_meas": _arr("f8", N_LINES),
    "q_demand": _arr("f8", N_LINES), "q_est": _arr("f8", N_LINES),
    "shaft_speed_ref": "f8", "shaft_angle": "f8",
}

TIMING_FIELDS: dict[str, str] = {
    "cycle": "u4",
    "period_us": "f8",                  # measured period of this cycle
    "jitter_us": "f8",                  # period minus nominal
    "latency_us": "f8",                 # controller command -> plant application
    "compute_us": "f8",                 # time spent computing the cycle
    "overrun": "bool",                  # the cycle missed its deadline
    "heartbeat_age_ms": "f8",           # age of the controllers' last heartbeat at the plant
    "lockstep": "bool",
}

# the controller stack's record of every I/O period (hil.meter.LOOP_SIGNALS): references, measurements, modes
LOOP_FIELDS: dict[str, str] = {
    "x_ref": _arr("f8", 2), "x": _arr("f8", 2), "v": _arr("f8", 2), "v_cst": _arr("f8", 2),
    "pA": _arr("f8", 2), "pB": _arr("f8", 2), "p_line": _arr("f8", 2), "p_ref": _arr("f8", 2),
    "q_line": _arr("f8", 2), "mode_t": _arr("f8", 2), "mode_a": _arr("f8", 2), "moving": "f8",
}

CAN_DECODED_SCHEMA = S.json_object_schema(
    "hil.CanDecoded",
    {"can_id": "integer", "name": "string", "signals": {"type": "object"}},
    required=("can_id", "name", "signals"),
    description="A CAN frame decoded with the bench catalogue (low-rate frames; 1 kHz measurements go to "
                "'/sensors' packed).")

SUMMARY_SCHEMA = S.json_object_schema(
    "hil.Summary",
    {"energy_kJ": "object", "energy_measured_kJ": "object", "losses_kJ": "object", "tracking": "object",
     "modes": "object", "pressure_MPa": "object", "cavitation_s": "object", "timing": "object",
     "processes": "object", "faults": "array", "safety": "object", "scenario": "object"},
    description="The run's summary.json, recorded once at the end.")

STANDARD: dict[str, ChannelSpec] = {s.topic: s for s in (
    ChannelSpec(PLANT_TRUTH, "packed", PLANT_TRUTH_FIELDS, schema_name="PlantTruth", rate_hz=1000.0,
                description="plant truth at every I/O period"),
    ChannelSpec(SENSORS, "packed", SENSORS_FIELDS, schema_name="Sensors", rate_hz=1000.0,
                description="the drivers' measured frame of every I/O period, as the controller sees it (SI units)",
                units=SENSORS_UNITS),
    ChannelSpec(CAN_RAW, "packed", CAN_RAW_FIELDS, schema_name="CanFrame", rate_hz=None,
                description="every CAN frame, raw; publish_time = frame timestamp"),
    ChannelSpec(CAN_DECODED, "json", json_schema=CAN_DECODED_SCHEMA, rate_hz=None,
                description="decoded CAN frames (low rate)"),
    ChannelSpec(CONTROLLER_MBC, "packed", CONTROLLER_MBC_FIELDS, schema_name="ControllerMbc", rate_hz=1000.0,
                description="motion controller internals"),
    ChannelSpec(CONTROLLER_DHPMS, "packed", CONTROLLER_DHPMS_FIELDS, schema_name="ControllerDhpms",
                rate_hz=1000.0, description="DHPMS controller internals"),
    ChannelSpec(TIMING, "packed", TIMING_FIELDS, schema_name="Timing", rate_hz=1000.0,
                description="timing health per cycle"),
    ChannelSpec(LOOP, "packed", LOOP_FIELDS, schema_name="Loop", rate_hz=1000.0,
                description="controller stack per I/O period: references, measured positions, velocities, "
                            "pressures, supply references, flows, target and actual modes"),
    ChannelSpec(CONTROLLER_TIMING, "packed", TIMING_FIELDS, schema_name="ControllerTiming", rate_hz=1000.0,
                description="controller cycle timing (realtime): its 1 ms period, jitter, compute time and overrun; "
                            "latency NaN (the plant's '/timing' has the command latency); heartbeat_age_ms: the "
                            "board's heartbeat, as the controller last saw it"),
    ChannelSpec(EVENTS, "json", json_schema=None, rate_hz=None,
                description="faults, watchdog, mode switches: Recorder.event()"),
    ChannelSpec(LOG, "json", json_schema=S.FOXGLOVE_LOG_SCHEMA, rate_hz=None,
                description="the events as Foxglove log lines (derived from /events)"),
    ChannelSpec(SUMMARY, "json", json_schema=SUMMARY_SCHEMA, rate_hz=None, description="end-of-run summary"),
)}


def declare(rec, topics=None) -> dict[str, Any]:
    """Declare the standard channels (all, or the given topics) on ``rec``; returns {topic: handle}.
    '/events' is the recorder's own events channel."""
    out = {}
    for topic in (topics or STANDARD):
        spec = STANDARD[topic]
        out[topic] = rec.events_channel if topic == EVENTS else spec.declare(rec)
    return out


def field_slices(spec_fields: Mapping[str, str]) -> dict[str, slice]:
    """{field: slice into the flat value vector} for a packed field list (arrays expanded in place)."""
    out, pos = {}, 0
    for name, t in spec_fields.items():
        _, n, _ = S.parse_field_spec(t)
        out[name] = slice(pos, pos + n)
        pos += n
    return out


def budget(can_frames_per_s: float = 5000.0) -> dict[str, float]:
    """Nominal recorder load of the standard channels: messages/s and bytes/s (before compression)."""
    msgs = 0.0
    nbytes = 0.0
    for s in STANDARD.values():
        if s.kind == "packed":
            rate = s.rate_hz if s.rate_hz is not None else (can_frames_per_s if s.topic == CAN_RAW else 0.0)
            msgs += rate
            nbytes += rate * (s.bytes_per_message + 31)
    return {"messages_per_s": msgs, "bytes_per_s": nbytes}

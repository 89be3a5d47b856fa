"""What the bench measures and records of a run, apart from the controller under test.

Per I/O period, after the controller's period and on the same sensor frame (``Meter.period``): the energies
of 7.3 integrated from the sensors (E_PM = sum torque speed dt at the prime mover, E_IN = sum p dV of the
supply lines from the flow meters' counted volumes, E_OUT = sum F v dt of the cylinders) and the '/loop'
record: the controller's reported signals (``controllers.base.Controller``: x_ref, v_cst, p_ref, its modes;
x_ref the scenario's reference at t where the controller reports none) beside the measurements. ``log_of``,
``tracking`` and ``mode_times`` turn the records into the run's figures.
"""

from __future__ import annotations

import math
import struct

import numpy as np

from machine import catalogue
from recordings import channels as C
from recordings.schemas import CDR_LE_HEADER

# one period's record: name -> width (all float64); the '/loop' channel and Result.log use this order
LOOP_SIGNALS = (("x_ref", 2), ("x", 2), ("v", 2), ("v_cst", 2), ("pA", 2), ("pB", 2), ("p_line", 2),
                ("p_ref", 2), ("q_line", 2), ("mode_t", 2), ("mode_a", 2), ("moving", 1))
LOOP_SLICES = {}
_pos = 0
for _name, _n in LOOP_SIGNALS:
    LOOP_SLICES[_name] = slice(_pos, _pos + _n)
    _pos += _n
LOOP_WIDTH = _pos
_U4 = struct.Struct("<I")


class Meter:
    """The bench's measurements on one ``BoardIO``: energies and the '/loop' record.

    ``dt``: the I/O period [s]; ``moving``: the (start, end) times [s] of the reference's motion (the
    record's 'moving' flag, over which ``tracking`` is taken); ``reference``: the scenario's
    (``controllers.base.Reference``), the record's x_ref when the controller reports none.
    """

    def __init__(self, io, P: dict, dt: float, moving: tuple[float, float], reference):
        self.io, self.dt, self.reference = io, dt, reference
        self.hold, self.t_end_move = moving
        aa = math.pi / 4 * P["cylinders"]["common"]["bore_m"] ** 2
        self.areas = (aa, aa - math.pi / 4 * P["cylinders"]["common"]["rod_m"] ** 2)
        self._e_pm = 0.0                                  # Python floats: a few products a period, no numpy calls
        self._e_in = [0.0, 0.0]
        self._e_out = [0.0, 0.0]
        self._vol_prev = None
        self.row = np.zeros(LOOP_WIDTH)
        self.sensors: SensorFrame | None = None           # set to record '/sensors' (a recording run)

    @property
    def e_meas(self) -> dict:
        """The energies so far per line and cylinder [J]: E_PM, E_IN and E_OUT (arrays of two)."""
        return {"E_PM": self._e_pm, "E_IN": np.array(self._e_in), "E_OUT": np.array(self._e_out)}

    def period(self, k: int, ctl) -> np.ndarray:
        """Measure I/O period ``k`` after the controller ``ctl`` ran it; returns its record (``LOOP_SIGNALS``
        order; reused: copy it to keep it)."""
        io, t, dt = self.io, k * self.dt, self.dt
        p = io.pressures.read_array().tolist()
        x = io.encoders.positions().tolist()
        v = io.encoders.velocities().tolist()
        speed = io.torque_speed.speed()
        flows = io.flow.flows().tolist()
        volumes = io.flow.volumes().tolist()
        torque = io.torque_speed.torque()
        self._e_pm += torque * speed * dt
        prev, e_in, e_out = self._vol_prev, self._e_in, self._e_out
        if prev is not None:                              # counted volume: exact to one pulse count
            e_in[0] += p[0] * (volumes[0] - prev[0])
            e_in[1] += p[1] * (volumes[1] - prev[1])
        self._vol_prev = volumes
        a_a, a_b = self.areas
        e_out[0] += (p[2] * a_a - p[3] * a_b) * v[0] * dt
        e_out[1] += (p[4] * a_a - p[5] * a_b) * v[1] * dt
        x_ref = ctl.x_ref if ctl.x_ref is not None else self.reference.position(t)
        theirs = (x_ref, ctl.v_cst, ctl.p_ref, ctl.mode_target, ctl.mode_actual)
        moving = float(self.hold <= t <= self.t_end_move)
        r = self.row
        if _pairs(theirs):                                # the record in one assignment
            r[:] = (*x_ref, *x, *v, *theirs[1], p[2], p[4], p[3], p[5], p[0], p[1], *theirs[2], *flows, *theirs[3],
                    *theirs[4], moving)
        else:                                             # a controller's own kinds of value: numpy's broadcasting
            s = LOOP_SLICES
            r[s["x_ref"]], r[s["x"]], r[s["v"]], r[s["v_cst"]] = x_ref, x, v, ctl.v_cst
            r[s["pA"]], r[s["pB"]] = (p[2], p[4]), (p[3], p[5])
            r[s["p_line"]], r[s["p_ref"]], r[s["q_line"]] = p[0:2], ctl.p_ref, flows
            r[s["mode_t"]], r[s["mode_a"]] = ctl.mode_target, ctl.mode_actual
            r[s["moving"]] = moving
        if self.sensors is not None:
            self.sensors.take(p, x, v, speed, torque, flows, volumes)
        return r

    def energy(self) -> dict:
        """The measured energies so far [J]: E_PM, E_IN (both lines), E_OUT (both cylinders)."""
        return {"E_PM": self._e_pm, "E_IN": self._e_in[0] + self._e_in[1], "E_OUT": self._e_out[0] + self._e_out[1]}


def _pairs(values) -> bool:
    """Every value is a sequence of two (what the thesis controllers report)."""
    try:
        return all(len(a) == 2 for a in values)
    except TypeError:
        return False


class SensorFrame:
    """The drivers' measured frame of one I/O period as a '/sensors' message (``recordings.channels``
    SENSORS_FIELDS, SI units): what the controller saw, taken by ``Meter.period`` on the same frame.

    The float64 fields lie back to back from the start of the CDR body in the order the drivers give them
    (the 7 pressures in catalogue order are p_line, p_cyl, p_tank), then 'seq', the board's frame number: the
    message is the header, one concatenated float64 vector's bytes and the frame number."""

    ORDER = (("t", 1), ("p_line", 2), ("p_cyl", 4), ("p_tank", 1), ("x_cyl", 2), ("v_cyl", 2), ("shaft_speed", 1),
             ("shaft_angle", 1), ("torque", 1), ("q_flow", 2), ("volume", 2), ("oil_temp", 2),
             ("coil_current", catalogue.N_DVS), ("seq", 1))

    def __init__(self, io):
        self.io = io
        fields = C.STANDARD[C.SENSORS].layout.fields
        if tuple((f.name, f.count) for f in fields) != self.ORDER or any(f.code != "f8" for f in fields[:-1]):
            raise AssertionError("recordings.channels SENSORS_FIELDS and SensorFrame.ORDER differ")
        self.values = np.zeros(sum(n for _, n in self.ORDER[:-1]))
        self.seq = 0

    def take(self, p, x, v, speed: float, torque: float, flows, volumes) -> None:
        """This period's frame: the values ``Meter.period`` read (sequences), and the rest read here (in the
        order of ORDER)."""
        io, val = self.io, self.values
        frame = io.link.receive()
        self.seq = frame.seq if frame is not None else 0
        val[:21] = (io.pressures.timestamp, *p, *x, *v, speed, io.torque_speed.angle(), torque, *flows, *volumes,
                    *io.thermometers.temperatures().tolist())
        val[21:] = io.valves.currents()

    def message(self) -> bytes:
        """The last frame taken, as the '/sensors' CDR message."""
        return CDR_LE_HEADER + self.values.tobytes() + _U4.pack(self.seq)


def log_of(rows: np.ndarray) -> dict:
    """Result.log from a (n, LOOP_WIDTH) record array: name -> (n, 2) arrays, 'moving' boolean."""
    log = {name: rows[:, LOOP_SLICES[name]] for name, _ in LOOP_SIGNALS if name != "moving"}
    log["moving"] = rows[:, LOOP_SLICES["moving"]][:, 0] > 0.5
    return log


def tracking(log: dict) -> dict:
    """RMS and max position error of each actuator while the reference moves [mm]."""
    err = log["x_ref"] - log["x"]
    moving = log["moving"]
    e = err[moving] if moving.any() else err
    return {"lift_rms_mm": float(np.sqrt(np.mean(e[:, 0] ** 2)) * 1e3),
            "tilt_rms_mm": float(np.sqrt(np.mean(e[:, 1] ** 2)) * 1e3),
            "lift_max_mm": float(np.abs(e[:, 0]).max() * 1e3), "tilt_max_mm": float(np.abs(e[:, 1]).max() * 1e3)}


def mode_times(log: dict, dt: float, name_of=None) -> dict:
    """Seconds spent in each actual mode, per actuator; ``name_of(number)`` names the mode (the MBC
    variant's numbering of Table 3), else the number is the key."""
    out = {}
    for a, name in enumerate(catalogue.ACTUATORS):
        m = log["mode_a"][:, a]
        out[name] = {(name_of(int(k)) if name_of else str(int(k))): float((m == k).sum() * dt)
                     for k in np.unique(m)}
    return out

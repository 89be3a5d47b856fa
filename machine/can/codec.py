"""Bench bus frames <-> the board's data: ``machine.frames.RawFrame`` and ``machine.frames.ActuatorCommands``.

The packers are compiled from ``machine/can/catalogue.dbc`` (read with cantools at import): byte-aligned integer
signals become one precompiled ``struct`` format per frame, runs of other widths (the 12-bit coil currents, the
1-bit valve commands) are packed with integer shifts. tests/test_can_codec.py checks them against cantools on random
data. Everything here works on raw integers as the DBC defines them; scaling is applied only to the command
signals (spool, angles, speed) with the DBC's own factors.

Received frames that are not in the catalogue, have the wrong length or carry values outside their range
raise ``FrameError`` (with a ``kind`` the receivers count); nothing is applied from them.

Measurement frames are assembled per I/O period: a ``RawFrame`` is complete when its three frames with the
same ``Seq`` have arrived (``SensorAssembler``). They are what every period sends and receives, so they also
go a way of their own (``MeasurementFrames``): bytes straight to the ``RawFrame``'s arrays and back, checked
against the per-signal path on random frames by tests/test_can_codec.py. DHPMS windows are applied as one set when both
``DhpmsWindows`` frames with the same ``Update`` counter have arrived (``CommandAssembler``).

Quantisation of the commands on the bus: window angles 2 pi / 65536 rad (96 urad), spool commands 1/32767,
speed setpoint 1e-4 rad/s. Measurements are carried exactly (edge times as ages relative to the board time,
exact while an edge is less than 71.6 min old; older or none: -1).
"""

from __future__ import annotations

import binascii
import math
import struct
from collections import Counter
from dataclasses import dataclass

import can
import numpy as np

from machine.can import catalogue as cat
from machine.catalogue import N_DVS, N_PORT_VALVES
from machine.frames import ActuatorCommands, RawFrame, raw_frame

TWO_PI = 2.0 * math.pi


class FrameError(ValueError):
    """A received frame that is not applied. ``kind``: unknown_id, bad_length, bad_crc, bad_value, not_data."""

    def __init__(self, kind: str, text: str):
        super().__init__(text)
        self.kind = kind


# ---- compiled layouts ----------------------------------------------------------------------------------------
_STRUCT_CHARS = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h", (32, False): "I",
                 (32, True): "i", (64, False): "Q", (64, True): "q"}


class Layout:
    """Fast pack/unpack of one DBC message: all signal values as raw integers, in start-bit order."""

    def __init__(self, message):
        self.name = message.name
        self.frame_id = message.frame_id
        self.length = message.length
        self.is_extended = message.is_extended_frame
        self.is_fd = message.is_fd
        sigs = sorted(message.signals, key=lambda s: s.start)
        crc = sigs[-1] if sigs and sigs[-1].name == cat.E2E_SIGNAL else None
        if crc is not None and (crc.length != 16 or crc.start % 8):
            raise ValueError(f"{self.name}: the end-to-end CRC must be a byte-aligned 16-bit signal")
        self.crc_byte = crc.start // 8 if crc is not None else None
        self._crc_seed = binascii.crc_hqx(int(self.frame_id).to_bytes(2, "little"), 0xFFFF)
        self.signals = sigs[:-1] if crc is not None else sigs      # what the encoders give and decoders get
        self.names = [s.name for s in self.signals]
        self.index = {n: i for i, n in enumerate(self.names)}
        fmt = "<"
        pos = 0
        self._items: list[tuple] = []          # ("s", n) scalars or ("p", count, bits, signed) packed runs
        i = 0
        while i < len(sigs):
            s = sigs[i]
            if s.byte_order != "little_endian" or s.is_float or s.is_multiplexer or s.multiplexer_ids:
                raise ValueError(f"{self.name}.{s.name}: only little-endian integer signals are supported")
            if s.start < pos:
                raise ValueError(f"{self.name}.{s.name}: overlapping signals")
            if s.start > pos:
                if pos % 8 or s.start % 8:
                    raise ValueError(f"{self.name}.{s.name}: gaps must be whole bytes")
                fmt += "x" * ((s.start - pos) // 8)
                pos = s.start
            key = (s.length, bool(s.is_signed))
            if key in _STRUCT_CHARS and pos % 8 == 0:
                n = 0
                while i + n < len(sigs) and (sigs[i + n].length, bool(sigs[i + n].is_signed)) == key and \
                        sigs[i + n].start == pos + n * s.length and sigs[i + n].byte_order == "little_endian":
                    n += 1
                fmt += (str(n) if n > 1 else "") + _STRUCT_CHARS[key]
                self._items.append(("s", n))
            else:
                n = 0
                while i + n < len(sigs) and (sigs[i + n].length, bool(sigs[i + n].is_signed)) == key and \
                        sigs[i + n].start == pos + n * s.length and sigs[i + n].byte_order == "little_endian":
                    n += 1
                if pos % 8 or (n * s.length) % 8:
                    raise ValueError(f"{self.name}: a run of {n} x {s.length}-bit signals from bit {pos} "
                                     "must start and end on a byte boundary")
                fmt += f"{n * s.length // 8}s"
                self._items.append(("p", n, s.length, bool(s.is_signed)))
            pos += n * s.length
            i += n
        if pos > 8 * self.length:
            raise ValueError(f"{self.name}: signals do not fit {self.length} bytes")
        fmt += "x" * (self.length - (pos + 7) // 8)
        self.struct = struct.Struct(fmt)
        assert self.struct.size == self.length, (self.name, fmt)
        self.n = len(self.signals)
        self._simple = all(it[0] == "s" for it in self._items)
        # where each signal's value is in ``struct.unpack``'s tuple (a packed run: its bytes)
        self.pos: dict[str, int] = {}
        k = j = 0
        for it in self._items:
            for m in range(it[1]):
                self.pos[sigs[j + m].name] = k + m if it[0] == "s" else k
            k += it[1] if it[0] == "s" else 1
            j += it[1]
        self.item_at = [it for it in self._items for _ in range(it[1] if it[0] == "s" else 1)]
        self.scale = {s.name: float(s.scale) for s in self.signals}
        # physical values as cantools reads them (decode_choices=False): in the DBC's signal order
        at = {s.name: i for i, s in enumerate(sigs)}
        self._physical = [(s.name, at[s.name], s.conversion.scale, s.conversion.offset) for s in message.signals]
        if any(s.conversion.is_float for s in message.signals):
            raise ValueError(f"{self.name}: only integer signals are supported")

    def physical(self, data) -> dict:
        """Every signal's physical value (the CRC's raw value included), as cantools'
        ``decode(data, decode_choices=False)`` gives it, without checking the CRC (a recorder writes what was
        on the bus)."""
        v = self.values(data)
        return {name: v[i] * a + b for name, i, a, b in self._physical}

    def values(self, data) -> list[int]:
        """Raw values of all signals, the CRC included (start-bit order), without checking the CRC."""
        vals = self.struct.unpack(data)
        if self._simple:
            return list(vals)
        out: list = []
        k = 0
        for it in self._items:
            if it[0] == "s":
                out.extend(vals[k:k + it[1]])
                k += it[1]
            else:
                out.extend(_unpack_bits(vals[k], it[1], it[2], it[3]))
                k += 1
        return out

    def crc(self, data) -> int:
        """The frame's end-to-end CRC over its id and the bytes before the CRC signal."""
        return binascii.crc_hqx(bytes(data[:self.crc_byte]), self._crc_seed)

    def slice(self, first: str, count: int) -> slice:
        i = self.index[first]
        return slice(i, i + count)

    def unpack(self, data) -> list[int]:
        """Raw values of all signals but the CRC (start-bit order). ``data`` must be ``length`` bytes;
        FrameError('bad_crc') when the end-to-end CRC does not match."""
        vals = self.struct.unpack(data)
        if self.crc_byte is not None:
            if vals[-1] != binascii.crc_hqx(data[:self.crc_byte], self._crc_seed):    # the CRC: the last field
                raise FrameError("bad_crc", f"{self.name}: end-to-end CRC mismatch")
            vals = vals[:-1]
        if self._simple:
            return list(vals)
        out: list = []
        k = 0
        for it in self._items:
            if it[0] == "s":
                out.extend(vals[k:k + it[1]])
                k += it[1]
            else:
                out.extend(_unpack_bits(vals[k], it[1], it[2], it[3]))
                k += 1
        return out

    def pack(self, values) -> bytes:
        """``length`` bytes from raw values of all signals but the CRC (start-bit order), the CRC filled in;
        ValueError if out of range."""
        if len(values) != self.n:
            raise ValueError(f"{self.name}: need {self.n} values, got {len(values)}")
        if self.crc_byte is not None:
            vals = values.tolist() if hasattr(values, "tolist") else list(values)
            vals.append(0)
            return self._sealed(self._pack(vals))
        return self._pack(values)

    def _sealed(self, data: bytes) -> bytes:
        b = self.crc_byte
        crc = binascii.crc_hqx(data[:b], self._crc_seed)
        if b + 2 == len(data):                     # the CRC ends the frame (every frame of the catalogue)
            return data[:b] + _CRC_BYTES.pack(crc)
        return data[:b] + _CRC_BYTES.pack(crc) + data[b + 2:]

    def _pack(self, values) -> bytes:
        if self._simple:
            try:
                return self.struct.pack(*values)
            except struct.error as exc:
                raise ValueError(f"{self.name}: {exc}") from None
        args: list = []
        k = 0
        for it in self._items:
            if it[0] == "s":
                args.extend(values[k:k + it[1]])
                k += it[1]
            else:
                args.append(_pack_bits(values[k:k + it[1]], it[1], it[2], it[3], self.name))
                k += it[1]
        try:
            return self.struct.pack(*args)
        except struct.error as exc:
            raise ValueError(f"{self.name}: {exc}") from None


_CRC_BYTES = struct.Struct("<H")
_SHIFTS: dict[tuple[int, int], list[int]] = {}


def _shifts(count: int, bits: int) -> list[int]:
    sh = _SHIFTS.get((count, bits))
    if sh is None:
        sh = _SHIFTS[(count, bits)] = [bits * i for i in range(count)]
    return sh


def _unpack_bits(blob: bytes, count: int, bits: int, signed: bool) -> list[int]:
    """A run of ``count`` little-endian ``bits``-bit fields (Python ints: faster than numpy for a frame)."""
    x = int.from_bytes(blob, "little")
    mask = (1 << bits) - 1
    v = [(x >> s) & mask for s in _shifts(count, bits)]
    if signed:
        half, full = 1 << (bits - 1), 1 << bits
        v = [a - full if a >= half else a for a in v]
    return v


def _pack_bits(values, count: int, bits: int, signed: bool, name: str) -> bytes:
    v = values if isinstance(values, list) else [int(a) for a in values]
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)
    if len(v) != count or (v and (min(v) < lo or max(v) > hi)):
        raise ValueError(f"{name}: {count} values of {bits} bits in [{lo}, {hi}] needed")
    mask = (1 << bits) - 1
    x = 0
    for a, s in zip(v, _shifts(count, bits)):
        x |= (a & mask) << s
    return x.to_bytes(count * bits // 8, "little")


# ---- the catalogue's frames ----------------------------------------------------------------------------------
@dataclass
class Heartbeat:
    counter: int
    state: int
    watchdog_trips: int = 0
    rx_errors: int = 0


class Codec:
    """All frames of the catalogue; ``encode_*`` make ``can.Message``s, ``decode`` checks and unpacks."""

    def __init__(self, db=None):
        db = cat.load() if db is None else db
        self.db = db
        self.layouts = {m.name: Layout(m) for m in db.messages}
        self.by_id = {(lay.frame_id, lay.is_extended): lay for lay in self.layouts.values()}
        L = self.layouts
        for name in ("Sync", "SyncAck", "ControllerHeartbeat", "BoardHeartbeat", "ValveCommand", "PropCommand",
                     "SpeedSetpoint", "DhpmsWindows0", "DhpmsWindows1", "MeasPressCount", "MeasFlowTempCoilLift",
                     "MeasCoilTilt"):
            if name not in L:
                raise ValueError(f"the catalogue has no frame {name}")
        a, b, c = L["MeasPressCount"], L["MeasFlowTempCoilLift"], L["MeasCoilTilt"]
        self._a = (a.slice("P_line_A", 7), a.index["Torque"], a.slice("EncCount_lift", 2),
                   a.slice("EncEdgeAge_lift", 2), a.index["ShaftCount"], a.index["ShaftEdgeAge"],
                   a.index["ShaftIndexCount"], a.index["ShaftIndexAge"], a.index["Seq"], a.index["BoardTime"])
        self._b = (b.index["Seq"], b.slice("FlowCount_A", 2), b.slice("FlowEdgeAge_A", 2), b.slice("Temp_tank", 2),
                   b.slice("I_lift_PA_0", 24))
        self._c = (c.index["Seq"], c.slice("I_tilt_PA_0", 24))
        self._check_layouts()
        self.meas = MeasurementFrames(self)
        v = L["ValveCommand"]
        self._valve_bits = v._items[0] == ("p", N_DVS, 1, False) and v.struct.format.startswith(f"<{N_DVS // 8}s")
        w = L["DhpmsWindows0"]
        self.angle_lsb = w.scale["On_P0_A"]
        self.spool_lsb = L["PropCommand"].scale["Spool_lift"]
        self.speed_lsb = L["SpeedSetpoint"].scale["Speed"]
        self.SYNC_ID = L["Sync"].frame_id
        self.HEARTBEAT_ID = L["ControllerHeartbeat"].frame_id
        self.ids = {name: lay.frame_id for name, lay in L.items()}
        # every frame CAN FD with bit rate switching and an 11-bit id: (id, data) pairs say it all (fd_sender)
        self.all_fd = all(lay.is_fd and not lay.is_extended for lay in L.values())
        self.SYNC_ACK_ID = L["SyncAck"].frame_id

    def _check_layouts(self) -> None:
        """The field order the encoders below rely on (the DBC may move signals, not reorder these)."""
        a, b, c = (self.layouts[n] for n in ("MeasPressCount", "MeasFlowTempCoilLift", "MeasCoilTilt"))
        exp_a = (["Seq", "BoardTime"] + [f"P_{n}" for n in cat.PRESSURES] + ["Torque", "EncCount_lift",
                 "EncCount_tilt", "EncEdgeAge_lift", "EncEdgeAge_tilt", "ShaftCount", "ShaftEdgeAge",
                 "ShaftIndexCount", "ShaftIndexAge"])
        exp_b = (["Seq", "FlowCount_A", "FlowCount_B", "FlowEdgeAge_A", "FlowEdgeAge_B", "Temp_tank", "Temp_return"]
                 + cat._coil_names("I", ("lift",)))
        exp_c = ["Seq"] + cat._coil_names("I", ("tilt",))
        exp_v = cat._coil_names("V")
        for lay, exp in ((a, exp_a), (b, exp_b), (c, exp_c), (self.layouts["ValveCommand"], exp_v)):
            if lay.names != exp:
                raise ValueError(f"{lay.name}: signal order {lay.names} differs from what the codec packs")
        for part in (0, 1):
            lay = self.layouts[f"DhpmsWindows{part}"]
            ports = cat._ports(range(3 * part, 3 * part + 3))
            exp = ["Update"] + [f"{k}_{p}" for k in ("Mode", "On", "Off") for p in ports]
            if lay.names != exp:
                raise ValueError(f"{lay.name}: signal order differs from what the codec packs")

    # ------------------------------------------------------------------ generic
    def message(self, name: str, values) -> can.Message:
        return _message(self.layouts[name], self.layouts[name].pack(values))

    def frame(self, name: str, values) -> tuple[int, bytes]:
        """(arbitration id, data) of a frame: what ``fd_sender`` sends."""
        lay = self.layouts[name]
        return lay.frame_id, lay.pack(values)

    def data_message(self, frame_id: int, data: bytes) -> can.Message:
        """The ``can.Message`` of a catalogue frame's (id, data) pair."""
        return _message(self.by_id[(frame_id, False)], data)

    def decode(self, msg: can.Message) -> tuple[str, list[int]]:
        """(frame name, raw values) of a received frame; FrameError if it is not a valid catalogue frame."""
        if msg.is_error_frame or msg.is_remote_frame:
            raise FrameError("not_data", f"{'error' if msg.is_error_frame else 'remote'} frame 0x{msg.arbitration_id:X}")
        lay = self.by_id.get((msg.arbitration_id, bool(msg.is_extended_id)))
        if lay is None:
            raise FrameError("unknown_id", f"unknown frame id 0x{msg.arbitration_id:X}")
        data = msg.data
        if len(data) != lay.length:
            raise FrameError("bad_length", f"{lay.name}: {len(data)} bytes, expected {lay.length}")
        return lay.name, lay.unpack(data if type(data) is bytes else bytes(data))

    # ------------------------------------------------------------------ measurements
    def encode_raw(self, raw) -> list[can.Message]:
        """The three measurement frames of one ``RawFrame``."""
        return [_message(lay, data) for lay, data in zip(self.meas.layouts, self.encode_raw_data(raw))]

    def encode_raw_data(self, raw) -> tuple[bytes, bytes, bytes]:
        """The bytes of the three measurement frames of one ``RawFrame`` (``MeasurementFrames``; values it
        does not take go the per-signal way, ``raw_values``, which raises the ValueError naming them)."""
        data = self.meas.encode(raw)
        if data is None:
            data = tuple(lay.pack(v) for lay, v in zip(self.meas.layouts, self.raw_values(raw)))
        return data

    def raw_values(self, raw) -> tuple[list, list, list]:
        """The raw signal values (CRC aside) of the three measurement frames of one ``RawFrame``."""
        va, vb, coils = _raw_scalars(raw)
        coils = coils.tolist() if hasattr(coils, "tolist") else list(coils)
        return va, vb + coils[:24], [va[0], *coils[24:]]

    # ------------------------------------------------------------------ commands
    def encode_valves(self, on) -> can.Message:
        return _message(self.layouts["ValveCommand"], self.valves_data(on))

    def valves_data(self, on) -> bytes:
        """The ValveCommand frame's bytes (``encode_valves``'s data)."""
        on = np.asarray(on, dtype=bool).reshape(-1)
        if on.size != N_DVS:
            raise ValueError(f"need {N_DVS} valve commands, got {on.size}")
        lay = self.layouts["ValveCommand"]
        if self._valve_bits:                    # the 48 1-bit signals from bit 0: numpy packs them, LSB first
            return lay._sealed(lay.struct.pack(np.packbits(on, bitorder="little").tobytes(), 0))
        return lay.pack(on.astype(np.int64))

    def encode_prop(self, spool) -> can.Message:
        return _message(self.layouts["PropCommand"], self.prop_data(spool))

    def prop_data(self, spool) -> bytes:
        """The PropCommand frame's bytes (``encode_prop``'s data): the commands clipped to -1..1, as np.clip."""
        s = [min(max(x, -1.0), 1.0) for x in np.asarray(spool, dtype=float).reshape(-1).tolist()]
        if len(s) != 2 or not all(map(math.isfinite, s)):
            raise ValueError(f"need 2 finite spool commands, got {spool!r}")
        return self.layouts["PropCommand"].pack([round(x / self.spool_lsb) for x in s])

    def encode_speed(self, rad_s: float) -> can.Message:
        return self.message("SpeedSetpoint", self._speed_values(rad_s))

    def _speed_values(self, rad_s: float) -> list[int]:
        if not (math.isfinite(rad_s) and rad_s >= 0.0):
            raise ValueError(f"speed setpoint must be finite and >= 0, got {rad_s}")
        return [int(round(rad_s / self.speed_lsb))]

    def speed_data(self, rad_s: float) -> bytes:
        return self.layouts["SpeedSetpoint"].pack(self._speed_values(rad_s))

    def angle_code(self, angle) -> np.ndarray:
        a = np.asarray(angle, dtype=float) % TWO_PI
        return np.rint(a / self.angle_lsb).astype(np.int64) % 65536

    def encode_dhpms(self, mode, on, off, update: int = 0) -> list[can.Message]:
        return [_message(self.layouts[f"DhpmsWindows{part}"], d)
                for part, d in enumerate(self.dhpms_data(mode, on, off, update))]

    def dhpms_data(self, mode, on, off, update: int = 0) -> tuple[bytes, bytes]:
        """The two DhpmsWindows frames' bytes (``encode_dhpms``'s data). The angle codes as ``angle_code``
        gives them (Python's float % and round are numpy's remainder and rint), on lists."""
        m = np.asarray(mode, dtype=float).reshape(-1).tolist()
        on = np.asarray(on, dtype=float).reshape(-1).tolist()
        off = np.asarray(off, dtype=float).reshape(-1).tolist()
        if not (len(m) == len(on) == len(off) == N_PORT_VALVES):
            raise ValueError(f"need {N_PORT_VALVES} modes and window angles")
        if not all(x == 0.0 or x == 1.0 or x == 2.0 for x in m):
            raise ValueError(f"modes must be 0, 1 or 2; got {np.asarray(m)}")
        if not (all(map(math.isfinite, on)) and all(map(math.isfinite, off))):
            raise ValueError("window angles must be finite")
        lsb = self.angle_lsb
        m = [int(x) for x in m]
        a_on = [round((x % TWO_PI) / lsb) % 65536 for x in on]
        a_off = [round((x % TWO_PI) / lsb) % 65536 for x in off]
        u = int(update) & 0xFF
        return tuple(self.layouts[f"DhpmsWindows{part}"].pack([u, *m[9 * part:9 * part + 9], *a_on[9 * part:9 * part + 9],
                                                              *a_off[9 * part:9 * part + 9]]) for part in (0, 1))

    def encode_commands(self, cmd, update: int = 0) -> list[can.Message]:
        """Every command frame of an ``ActuatorCommands`` (the speed setpoint only if it is set)."""
        msgs = [self.encode_valves(cmd.valves_on), self.encode_prop(cmd.spool),
                *self.encode_dhpms(cmd.dhpms_mode, cmd.dhpms_on, cmd.dhpms_off, update)]
        if cmd.speed_ref is not None:
            msgs.append(self.encode_speed(cmd.speed_ref))
        return msgs

    def encode_sync(self, period: int) -> can.Message:
        return self.message("Sync", [int(period) & 0xFFFFFFFF])

    def sync_data(self, period: int) -> bytes:
        return self.layouts["Sync"].pack([int(period) & 0xFFFFFFFF])

    def controller_heartbeat_data(self, counter: int, state: int = 1) -> bytes:
        return self.layouts["ControllerHeartbeat"].pack([int(counter) & 0xFFFFFFFF, int(state)])

    def encode_sync_ack(self, seq: int) -> can.Message:
        return self.message("SyncAck", [int(seq) & 0xFFFFFFFF])

    def encode_controller_heartbeat(self, counter: int, state: int = 1) -> can.Message:
        return self.message("ControllerHeartbeat", [int(counter) & 0xFFFFFFFF, int(state)])

    def encode_board_heartbeat(self, counter: int, state: int = 0, watchdog_trips: int = 0,
                               rx_errors: int = 0) -> can.Message:
        return self.message("BoardHeartbeat", [int(counter) & 0xFFFFFFFF, int(state), min(int(watchdog_trips), 255),
                                               min(int(rx_errors), 0xFFFF)])


def _message(lay: Layout, data: bytes) -> can.Message:
    return can.Message(arbitration_id=lay.frame_id, is_extended_id=lay.is_extended, is_fd=lay.is_fd,
                       bitrate_switch=lay.is_fd, data=data, check=False)


def _raw_scalars(raw) -> tuple[list, list, object]:
    """A RawFrame's values of MeasPressCount, of MeasFlowTempCoilLift before its coil currents, and its coil
    codes (the order ``Codec._check_layouts`` pins)."""
    seq = int(raw.seq) & 0xFFFFFFFF
    t = int(raw.t_us)
    ea, fa = raw.encoder_edge_us.tolist(), raw.flow_edge_us.tolist()
    ages = _ages(t, (int(ea[0]), int(ea[1]), int(raw.shaft_edge_us), int(raw.shaft_index_us), int(fa[0]), int(fa[1])))
    va = [seq, t, *raw.pressure_code.tolist(), int(raw.torque_code), *raw.encoder_count.tolist(), ages[0], ages[1],
          int(raw.shaft_count) & 0xFFFFFFFF, ages[2], int(raw.shaft_index_count) & 0xFFFFFFFF, ages[3]]
    vb = [seq, *raw.flow_count.tolist(), ages[4], ages[5], *raw.temperature_code.tolist()]
    return va, vb, raw.coil_code


def _ages(t_us: int, edges) -> list[int]:
    """Edge times -> ages relative to the board time (NO_EDGE: none, or too old to carry)."""
    out = []
    for e in edges:
        if e < 0:
            out.append(cat.NO_EDGE)
        else:
            out.append(min(max(t_us - e, 0), cat.NO_EDGE))
    return out


def _edge(t_us: int, age: int) -> int:
    return -1 if age == cat.NO_EDGE else t_us - age


_EDGES = struct.Struct("<4q")
_U16 = np.dtype("<u2")
# two 12-bit codes (3 bytes) <-> one 32-bit word of two 16-bit slots, for all 24 words of a RawFrame at once
_LO12 = int.from_bytes(bytes.fromhex("ff0f0000") * 24, "little")      # the first code, in its slot
_HI12 = int.from_bytes(bytes.fromhex("00f0ff00") * 24, "little")      # the second code, 4 bits low of its slot
_HI16 = int.from_bytes(bytes.fromhex("0000ff0f") * 24, "little")      # the second code in its slot
_OVER12 = int.from_bytes(bytes.fromhex("00f000f0") * 24, "little")    # bits above 12 in either slot


def _coils_of(blob: bytes) -> np.ndarray:
    """48 12-bit codes packed in 72 bytes -> a read-only uint16 array. With Python's big integers: a few C
    calls in all, fewer than numpy's per-element ways take (this runs every I/O period)."""
    w = bytearray(96)                                 # each 3 bytes to a 32-bit word
    w[0::4], w[1::4], w[2::4] = blob[0::3], blob[1::3], blob[2::3]
    z = int.from_bytes(w, "little")
    return np.frombuffer(((z & _LO12) | ((z & _HI12) << 4)).to_bytes(96, "little"), _U16)


def _coil_bytes(coil: np.ndarray) -> bytes | None:
    """The reverse of ``_coils_of`` for a uint16 array; None if a code does not fit 12 bits."""
    z = int.from_bytes(coil.astype(_U16, copy=False).tobytes(), "little")
    if z & _OVER12:
        return None
    w = bytearray(((z & _LO12) | ((z & _HI16) >> 4)).to_bytes(96, "little"))
    del w[3::4]
    return bytes(w)


class MeasurementFrames:
    """The three measurement frames <-> ``RawFrame`` without per-signal work (every I/O period's sending and
    receiving): one ``struct`` call per frame for the scalars, the byte-aligned runs read as arrays over the
    received bytes (read-only, as a RawFrame's arrays are), the two runs of 24 12-bit coil currents as one
    big integer (``_coils_of``, ``_coil_bytes``). Offsets and formats are the compiled layouts';
    ``Codec._check_layouts`` pins the field order."""

    PARTS = ("MeasPressCount", "MeasFlowTempCoilLift", "MeasCoilTilt")

    def __init__(self, codec: Codec):
        a, b, c = self.layouts = tuple(codec.layouts[n] for n in self.PARTS)
        for lay in self.layouts:
            if lay.is_extended or not lay.is_fd or lay.crc_byte is None or lay.pos["Seq"] != 0:
                raise ValueError(f"{lay.name}: a measurement frame is CAN FD, 11-bit, starts with Seq and has a CRC")
        self.ids = tuple(lay.frame_id for lay in self.layouts)
        self.part_of = {i: k for k, i in enumerate(self.ids)}                    # 11-bit id -> part
        pa, pb, pc = a.pos, b.pos, c.pos
        self._a = (pa["BoardTime"], pa["Torque"], pa["EncEdgeAge_lift"], pa["EncEdgeAge_tilt"], pa["ShaftCount"],
                   pa["ShaftEdgeAge"], pa["ShaftIndexCount"], pa["ShaftIndexAge"])
        self._b = (pb["FlowEdgeAge_A"], pb["FlowEdgeAge_B"], pb["I_lift_PA_0"])
        self._c = pc["I_tilt_PA_0"]
        self._arrays = (_run(a, "P_line_A", 7, 16, True), _run(a, "EncCount_lift", 2, 32, False),
                        _run(b, "FlowCount_A", 2, 32, False), _run(b, "Temp_tank", 2, 16, False))
        for lay, first in ((b, "I_lift_PA_0"), (c, "I_tilt_PA_0")):
            i = lay.index[first]
            if lay.item_at[lay.pos[first]] != ("p", 24, 12, False) or lay.pos[lay.names[i + 23]] != lay.pos[first]:
                raise ValueError(f"{lay.name}: the coil currents must be one run of 24 unsigned 12-bit signals")

    def build(self, va: tuple, a: bytes, vb: tuple, b: bytes, vc: tuple) -> RawFrame:
        """The RawFrame of three checked frames (their ``struct`` values, the CRC last, and the bytes of the
        first two: ``SensorAssembler.feed_frame``)."""
        it, itq, iea0, iea1, isc, isa, iic, iia = self._a
        ifa0, ifa1, ibc = self._b
        (op, oe, of, ot), fb = self._arrays, np.frombuffer
        t = va[it]
        no = cat.NO_EDGE
        sa, ia = va[isa], va[iia]
        try:
            edges = _EDGES.pack(*(-1 if age == no else t - age for age in (va[iea0], va[iea1], vb[ifa0], vb[ifa1])))
        except struct.error:
            raise FrameError("bad_value", f"board time {t} us out of range") from None
        coil = _coils_of(vb[ibc] + vc[self._c])
        return raw_frame({
            "seq": va[0], "t_us": t, "pressure_code": fb(a, op[0], 7, op[1]), "encoder_count": fb(a, oe[0], 2, oe[1]),
            "encoder_edge_us": fb(edges, np.int64, 2, 0), "flow_count": fb(b, of[0], 2, of[1]),
            "flow_edge_us": fb(edges, np.int64, 2, 16), "torque_code": va[itq], "shaft_count": va[isc],
            "shaft_edge_us": -1 if sa == no else t - sa, "shaft_index_count": va[iic],
            "shaft_index_us": -1 if ia == no else t - ia, "temperature_code": fb(b, ot[0], 2, ot[1]),
            "coil_code": coil})

    def encode(self, raw) -> tuple[bytes, bytes, bytes] | None:
        """The three frames' bytes; None where a value is not what a RawFrame holds (the caller then goes the
        per-signal way, whose error names it)."""
        coil = raw.coil_code
        if type(coil) is not np.ndarray or coil.dtype != np.uint16 or coil.shape != (48,):
            return None
        blob = _coil_bytes(coil)
        if blob is None:
            return None
        a, b, c = self.layouts
        va, vb, _ = _raw_scalars(raw)
        try:
            return (a._sealed(a.struct.pack(*va, 0)), b._sealed(b.struct.pack(*vb, blob[:36], 0)),
                    c._sealed(c.struct.pack(va[0], blob[36:], 0)))
        except struct.error:
            return None


def _run(lay: Layout, first: str, count: int, bits: int, signed: bool) -> tuple[np.dtype, int]:
    """(little-endian dtype, byte offset) of a byte-aligned run of ``count`` signals from ``first``."""
    i = lay.index[first]
    sigs = lay.signals[i:i + count]
    if any(s.length != bits or bool(s.is_signed) != signed or s.start != sigs[0].start + k * bits
           for k, s in enumerate(sigs)) or sigs[0].start % 8 or len(sigs) != count:
        raise ValueError(f"{lay.name}: {count} {'' if signed else 'un'}signed {bits}-bit signals from {first} expected")
    return np.dtype(f"<{'i' if signed else 'u'}{bits // 8}"), sigs[0].start // 8


class SensorAssembler:
    """Measurement frames -> ``RawFrame``s: complete when the three frames of one ``Seq`` have arrived."""

    PARTS = MeasurementFrames.PARTS

    def __init__(self, codec: Codec, errors: Counter | None = None, max_pending: int = 8):
        self.codec = codec
        self.errors = Counter() if errors is None else errors
        self.max_pending = max_pending
        self._meas = codec.meas
        self._part = {name: i for i, name in enumerate(self.PARTS)}
        self._pending: dict[int, list] = {}        # seq -> [the three parts' values (or bytes), parts there]

    def feed(self, name: str, values: list[int]):
        """Take one decoded measurement frame; returns the RawFrame it completes, or None."""
        c = self.codec
        seq = values[c._a[8] if name == "MeasPressCount" else (c._b[0] if name == "MeasFlowTempCoilLift" else c._c[0])]
        return self._put(seq, self._part[name], values)

    def feed_frame(self, part: int, data) -> RawFrame | None:
        """Take one received measurement frame's bytes (``part``: its index in ``PARTS``), checked as
        ``Codec.decode`` checks them (FrameError); returns the RawFrame it completes, or None. The receivers'
        way: ``MeasurementFrames``, with no per-signal work."""
        if type(data) is not bytes:
            data = bytes(data)
        lay = self._meas.layouts[part]                   # the checks of Codec.decode
        if len(data) != lay.length:
            raise FrameError("bad_length", f"{lay.name}: {len(data)} bytes, expected {lay.length}")
        vals = lay.struct.unpack(data)
        if vals[-1] != binascii.crc_hqx(data[:lay.crc_byte], lay._crc_seed):
            raise FrameError("bad_crc", f"{lay.name}: end-to-end CRC mismatch")
        return self._put(vals[0], part, (vals, data))

    def _put(self, seq: int, part: int, item):
        parts = self._pending.get(seq)
        if parts is None:
            parts = self._pending[seq] = [None, None, None, 0]
        if parts[part] is None:
            parts[3] += 1
        parts[part] = item
        if parts[3] < 3:
            if len(self._pending) > self.max_pending:
                oldest = next(iter(self._pending))
                del self._pending[oldest]
                self.errors["incomplete"] += 1
            return None
        for k in list(self._pending):             # everything that came before this period is stale
            if k == seq:
                break
            del self._pending[k]
            self.errors["incomplete"] += 1
        del self._pending[seq]
        a, b, c = parts[:3]
        if type(a) is tuple and type(b) is tuple and type(c) is tuple:
            return self._meas.build(a[0], a[1], b[0], b[1], c[0])
        va, vb, vc = (lay.values(p[1])[:-1] if type(p) is tuple else p for lay, p in zip(self._meas.layouts, parts))
        return self.build(va, vb, vc)

    def build(self, va, vb, vc):
        """The RawFrame of three frames' decoded values (the per-signal way)."""

        sp, itq, se, sea, isc, isa, iic, iia, iseq, it = self.codec._a
        bseq, sf, sfa, stemp, sci = self.codec._b
        cseq, scc = self.codec._c
        t = va[it]
        ea = va[sea]
        fa = vb[sfa]
        try:
            edges = (np.array([_edge(t, ea[0]), _edge(t, ea[1])], dtype=np.int64),
                     np.array([_edge(t, fa[0]), _edge(t, fa[1])], dtype=np.int64))
        except OverflowError:
            raise FrameError("bad_value", f"board time {t} us out of range") from None
        frame = RawFrame(
            seq=va[iseq], t_us=t,
            pressure_code=np.array(va[sp], dtype=np.int16),
            encoder_count=np.array(va[se], dtype=np.uint32),
            encoder_edge_us=edges[0],
            flow_count=np.array(vb[sf], dtype=np.uint32),
            flow_edge_us=edges[1],
            torque_code=va[itq], shaft_count=va[isc], shaft_edge_us=_edge(t, va[isa]),
            shaft_index_count=va[iic], shaft_index_us=_edge(t, va[iia]),
            temperature_code=np.array(vb[stemp], dtype=np.uint16),
            coil_code=np.array(vb[sci] + vc[scc], dtype=np.uint16))
        for arr in (frame.pressure_code, frame.encoder_count, frame.encoder_edge_us, frame.flow_count,
                    frame.flow_edge_us, frame.temperature_code, frame.coil_code):
            arr.setflags(write=False)
        return frame


class CommandAssembler:
    """Command frames -> the board's held commands (the fields an ``ActuatorCommands`` has).

    ``feed`` returns the names of the fields a frame changed (empty if none or not yet complete); it raises
    FrameError for values the board must not apply (an unknown DHPMS mode).
    """

    def __init__(self, codec: Codec, errors: Counter | None = None):
        self.codec = codec
        self.errors = Counter() if errors is None else errors
        self.valves_on: np.ndarray | None = None
        self.spool: np.ndarray | None = None
        self.speed_ref: float | None = None
        self.dhpms: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None
        self._half: dict[int, tuple[int, list[int]]] = {}      # part -> (update, values)

    def feed(self, name: str, values: list[int]) -> tuple[str, ...]:
        c = self.codec
        if name == "ValveCommand":
            self.valves_on = np.array(values, dtype=bool)
            return ("valves_on",)
        if name == "PropCommand":
            self.spool = np.clip(np.array(values, dtype=float) * c.spool_lsb, -1.0, 1.0)
            return ("spool",)
        if name == "SpeedSetpoint":
            self.speed_ref = values[0] * c.speed_lsb
            return ("speed_ref",)
        if name in ("DhpmsWindows0", "DhpmsWindows1"):
            if max(values[1:10]) > 2:
                raise FrameError("bad_value", f"{name}: DHPMS mode {max(values[1:10])} (0, 1 or 2 allowed)")
            part = 0 if name == "DhpmsWindows0" else 1
            update = values[0]
            old = self._half.get(part)
            if old is not None and old[0] != update:
                self.errors["incomplete"] += 1                      # a half that never found its other half
            self._half[part] = (update, values)
            other = self._half.get(1 - part)
            if other is None or other[0] != update:
                return ()
            v0, v1 = self._half.pop(0)[1], self._half.pop(1)[1]
            mode = np.array(v0[1:10] + v1[1:10], dtype=float)
            on = np.array(v0[10:19] + v1[10:19], dtype=float) * c.angle_lsb
            off = np.array(v0[19:28] + v1[19:28], dtype=float) * c.angle_lsb
            self.dhpms = (mode, on, off)
            return ("dhpms",)
        return ()

    def apply_to(self, cmd, fields) -> None:
        """Set the ``fields`` (from ``feed``) of an ActuatorCommands."""
        for f in fields:
            if f == "valves_on":
                cmd.valves_on = self.valves_on.copy()
            elif f == "spool":
                cmd.spool = self.spool.copy()
            elif f == "speed_ref":
                cmd.speed_ref = self.speed_ref
            elif f == "dhpms":
                cmd.dhpms_mode, cmd.dhpms_on, cmd.dhpms_off = (a.copy() for a in self.dhpms)


def decode_commands(codec: Codec, msgs, base=None):
    """An ``ActuatorCommands`` from command frames (applied in order over ``base`` or the defaults)."""

    cmd = ActuatorCommands() if base is None else base
    asm = CommandAssembler(codec)
    for m in msgs:
        name, vals = codec.decode(m)
        asm.apply_to(cmd, asm.feed(name, vals))
    return cmd


def decode_raw(codec: Codec, msgs):
    """The RawFrame completed by ``msgs`` (the last one completed), or None."""
    asm = SensorAssembler(codec)
    out = None
    for m in msgs:
        name, vals = codec.decode(m)
        if name in SensorAssembler.PARTS:
            out = asm.feed(name, vals) or out
    return out


_default: Codec | None = None


def default_codec() -> Codec:
    """The codec of the installed catalogue (built once per process)."""
    global _default
    if _default is None:
        _default = Codec()
    return _default


def batch_reader(bus):
    """The reader of a bus that gives a transport sample's frames in one call and can put frames back
    (``ZenohBus.recv_frames``, or ``recv_batch``, and ``unread``): the I/O loops' reading path; None for any
    other python-can bus. Its frames have ``can.Message``'s attributes (id, flags, data, timestamp)."""
    if not hasattr(bus, "unread"):
        return None
    return getattr(bus, "recv_frames", None) or getattr(bus, "recv_batch", None)


def read_until(bus, timeout: float | None, take, read=None):
    """The frames of the next transport sample (``read``: the bus's ``batch_reader``) through ``take``
    (frame -> None to go on, or a value at the frame that ends what the reader wants); the frames after that
    one are put back on the bus, for the next reader. Returns that value, or None (all taken, or nothing
    within ``timeout``)."""
    msgs = (read or batch_reader(bus))(timeout)
    for i, m in enumerate(msgs):
        r = take(m)
        if r is not None:
            if i + 1 < len(msgs):
                bus.unread(msgs[i + 1:])
            return r
    return None


def fd_sender(bus, codec: Codec):
    """The bus's way to send (id, data) pairs of the catalogue's frames in one transport sample without
    ``can.Message``s (``ZenohBus.send_fd``: CAN FD, bit rate switching, 11-bit ids, as every frame of the
    codec's catalogue must then be); None for any other bus or catalogue."""
    return getattr(bus, "send_fd", None) if codec.all_fd else None


def send_frames(bus, msgs) -> None:
    """Send one I/O period's frames: in one Zenoh sample where the bus can (``ZenohBus.send_batch``), else one
    by one (any other python-can bus)."""
    batch = getattr(bus, "send_batch", None)
    if batch is not None:
        batch(msgs)
    else:
        for m in msgs:
            bus.send(m)

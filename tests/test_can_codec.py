"""The bench bus catalogue (machine/can/catalogue.dbc) and the codec (machine/can/codec.py), checked against cantools.

cantools is the reference reading of the DBC file: every frame the codec packs must decode with cantools to the
same values, on random data, and the codec must read what cantools encodes. The board's data round trip
(RawFrame -> frames -> RawFrame, ActuatorCommands -> frames -> ActuatorCommands) is exact for measurements and
within the documented quantisation for commands.
"""

import binascii
import dataclasses
import math
import zlib

import can
import numpy as np
import pytest

from machine import params
from machine.can import catalogue as cat
from machine.can.codec import Codec, CommandAssembler, FrameError, SensorAssembler, decode_commands, decode_raw
from machine.can.timing import frame_bits, frame_time
from machine.frames import ActuatorCommands, RawFrame
from plant_rt.board import MockIOBoard
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard

C = Codec()
DB = cat.load()
RAW_FIELDS = ("seq", "t_us", "pressure_code", "encoder_count", "encoder_edge_us", "flow_count", "flow_edge_us",
              "torque_code", "shaft_count", "shaft_edge_us", "shaft_index_count", "shaft_index_us",
              "temperature_code", "coil_code")


def assert_raw_equal(a: RawFrame, b: RawFrame):
    for f in RAW_FIELDS:
        x, y = getattr(a, f), getattr(b, f)
        if isinstance(x, np.ndarray):
            assert x.dtype == y.dtype and np.array_equal(x, y), f
        else:
            assert int(x) == int(y), f


def random_raw(rng, seq=None) -> RawFrame:
    t = int(rng.integers(0, 2 ** 40))

    def edge(n):
        e = t - rng.integers(0, 2 ** 32 - 1, size=n)            # up to 71 min old ...
        return np.where(rng.random(n) < 0.2, -1, np.maximum(e, 0)).astype(np.int64)   # ... or none yet

    return RawFrame(
        seq=int(rng.integers(0, 2 ** 32)) if seq is None else seq, t_us=t,
        pressure_code=rng.integers(-32768, 32768, 7).astype(np.int16),
        encoder_count=rng.integers(0, 2 ** 32, 2).astype(np.uint32), encoder_edge_us=edge(2),
        flow_count=rng.integers(0, 2 ** 32, 2).astype(np.uint32), flow_edge_us=edge(2),
        torque_code=int(rng.integers(-32768, 32768)), shaft_count=int(rng.integers(0, 2 ** 32)),
        shaft_edge_us=int(edge(1)[0]), shaft_index_count=int(rng.integers(0, 2 ** 32)),
        shaft_index_us=int(edge(1)[0]), temperature_code=rng.integers(0, 2 ** 15, 2).astype(np.uint16),
        coil_code=rng.integers(0, 4096, 48).astype(np.uint16))


def random_value(rng, sig) -> int:
    if sig.is_signed:
        return int(rng.integers(-(1 << (sig.length - 1)), 1 << (sig.length - 1)))
    return int(rng.integers(0, 1 << sig.length, dtype=np.uint64)) if sig.length < 64 else \
        int(rng.integers(0, 2 ** 63)) * 2 + int(rng.integers(0, 2))


# ---- the catalogue -------------------------------------------------------------------------------------------
def test_the_dbc_file_is_generated_from_the_table():
    assert cat.CATALOGUE_PATH.read_text() == cat.dbc_text(), "run: python -m machine.can.catalogue"


def test_cantools_reads_every_frame_as_can_fd_with_its_rate():
    assert {m.name for m in DB.messages} == {f.name for f in cat.FRAMES}
    for f in cat.FRAMES:
        m = DB.get_message_by_frame_id(f.frame_id)
        assert m.name == f.name and m.is_fd and not m.is_extended_frame and m.length == f.length
        assert m.length in (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
        assert m.cycle_time == (None if f.period_ms is None else int(f.period_ms))
        assert m.senders == [f.sender]
    meas = [DB.get_message_by_name(n) for n in SensorAssembler.PARTS]
    assert all(m.cycle_time == 1 for m in meas)
    assert sum(len(m.signals) for m in meas) == 3 + 1 + 7 + 1 + 4 + 4 + 4 + 2 + 48 + 3  # seqs, time, codes, counts, CRCs
    for f in cat.FRAMES:                                   # every frame ends with its end-to-end CRC
        last = max(DB.get_message_by_name(f.name).signals, key=lambda s: s.start)
        assert last.name == "Crc" and last.length == 16 and last.start % 8 == 0
    assert [s.length for s in DB.get_message_by_name("MeasCoilTilt").signals if s.name.startswith("I_")] == [12] * 24


@pytest.mark.parametrize("name", [f.name for f in cat.FRAMES])
def test_compiled_layouts_agree_with_cantools_on_random_data(name):
    rng = np.random.default_rng(zlib.crc32(name.encode()))
    lay, m = C.layouts[name], DB.get_message_by_name(name)
    for _ in range(150):
        vals = [random_value(rng, s) for s in lay.signals]
        data = lay.pack(vals)
        assert len(data) == m.length
        d = m.decode(data, decode_choices=False, scaling=False)
        assert [d[n] for n in lay.names] == vals
        assert d["Crc"] == binascii.crc_hqx(m.frame_id.to_bytes(2, "little") + data[:lay.crc_byte], 0xFFFF)
        enc = m.encode({**dict(zip(lay.names, vals)), "Crc": d["Crc"]}, scaling=False, strict=False)
        assert lay.unpack(enc) == vals and enc == data
        # the recorder's '/can/decoded' reading: cantools' physical values, their types and order, any bytes
        noise = bytes(rng.integers(0, 256, lay.length, dtype=np.uint8))
        for blob in (data, noise):
            want, got = m.decode(blob, decode_choices=False), lay.physical(blob)
            assert list(got.items()) == list(want.items())
            assert [type(v) for v in got.values()] == [type(v) for v in want.values()]
    bad = [random_value(rng, s) for s in lay.signals]
    bad[-1] = (1 << lay.signals[-1].length) + 5
    with pytest.raises(ValueError):
        lay.pack(bad)


def test_a_flipped_bit_anywhere_before_the_crc_is_caught():
    rng = np.random.default_rng(11)
    for name in ("MeasPressCount", "ValveCommand", "DhpmsWindows0", "Sync"):
        lay = C.layouts[name]
        data = lay.pack([random_value(rng, s) for s in lay.signals])
        for bit in range(8 * (lay.crc_byte + 2)):
            bad = bytearray(data)
            bad[bit // 8] ^= 1 << (bit % 8)
            with pytest.raises(FrameError) as exc:
                lay.unpack(bytes(bad))
            assert exc.value.kind == "bad_crc"
        msg = can.Message(arbitration_id=lay.frame_id, data=data, is_fd=True, is_extended_id=False)
        assert C.decode(msg)[0] == name                    # intact: decodes


# ---- measurements --------------------------------------------------------------------------------------------
def test_raw_frame_round_trip_and_cantools_reading_of_it():
    rng = np.random.default_rng(7)
    for k in range(200):
        raw = random_raw(rng)
        msgs = C.encode_raw(raw)
        assert [m.arbitration_id for m in msgs] == [0x200, 0x201, 0x202]
        assert all(m.is_fd and m.bitrate_switch and not m.is_extended_id for m in msgs)
        assert_raw_equal(decode_raw(C, msgs), raw)
        a, b, c = (DB.decode_message(m.arbitration_id, m.data, decode_choices=False) for m in msgs)
        assert a["Seq"] == b["Seq"] == c["Seq"] == raw.seq and a["BoardTime"] == raw.t_us
        assert [a[f"P_{n}"] for n in cat.PRESSURES] == raw.pressure_code.tolist()
        assert a["Torque"] == raw.torque_code and a["ShaftCount"] == raw.shaft_count
        assert [a["EncCount_lift"], a["EncCount_tilt"]] == raw.encoder_count.tolist()
        for age, edge in ((a["EncEdgeAge_lift"], raw.encoder_edge_us[0]), (a["ShaftIndexAge"], raw.shaft_index_us),
                          (b["FlowEdgeAge_B"], raw.flow_edge_us[1])):
            assert age == (cat.NO_EDGE if edge < 0 else raw.t_us - edge)
        assert [b["Temp_tank"], b["Temp_return"]] == raw.temperature_code.tolist()
        coils = [b[n] for n in cat._coil_names("I", ("lift",))] + [c[n] for n in cat._coil_names("I", ("tilt",))]
        assert coils == raw.coil_code.tolist()


def test_frames_of_a_real_sensor_board_round_trip():
    P = params.load()
    plant = Plant(PlantConfig(load_kg=100.0), P)
    board = MockIOBoard(plant, SensorBoard(P, 5))
    asm = SensorAssembler(C)
    for _ in range(30):
        raw = board.step()
        out = None
        for m in C.encode_raw(raw):
            out = asm.feed(*C.decode(m)) or out
        assert_raw_equal(out, raw)
    assert not asm.errors


def test_a_frame_is_complete_only_with_all_three_parts_of_one_period():
    rng = np.random.default_rng(3)
    r1, r2 = random_raw(rng, seq=10), random_raw(rng, seq=11)
    m1, m2 = C.encode_raw(r1), C.encode_raw(r2)
    asm = SensorAssembler(C)
    assert asm.feed(*C.decode(m1[0])) is None and asm.feed(*C.decode(m1[1])) is None   # period 10: 2 of 3
    assert asm.feed(*C.decode(m2[0])) is None and asm.feed(*C.decode(m2[1])) is None
    assert_raw_equal(asm.feed(*C.decode(m2[2])), r2)
    assert asm.errors["incomplete"] == 1                  # period 10 never completed


def _sealed_noise(rng, lay) -> bytes:
    """Random bytes of a frame's length with a valid CRC (what a board with any register contents sends)."""
    return lay._sealed(bytes(rng.integers(0, 256, lay.length, dtype=np.uint8)))


def _generic_raw(parts) -> RawFrame:
    """The per-signal way: Codec.decode of each frame, SensorAssembler.feed."""
    asm = SensorAssembler(C)
    out = None
    for lay, data in zip(C.meas.layouts, parts):
        out = asm.feed(*C.decode(can.Message(arbitration_id=lay.frame_id, data=data, is_fd=True,
                                                      is_extended_id=False))) or out
    return out


def _fast_raw(parts) -> RawFrame:
    asm = SensorAssembler(C)
    out = None
    for i, data in enumerate(parts):
        out = asm.feed_frame(i, data) or out
    return out


def test_the_fast_measurement_path_agrees_with_the_per_signal_one_on_random_frames():
    """MeasurementFrames (what every period sends and receives) against Layout.pack / Codec.decode: the same
    bytes from random RawFrames, the same RawFrame (dtypes, read-only arrays) from them and from random
    frame contents with a valid CRC."""
    rng = np.random.default_rng(21)
    for k in range(300):
        raw = random_raw(rng)
        data = C.encode_raw_data(raw)
        assert data == tuple(lay.pack(v) for lay, v in zip(C.meas.layouts, C.raw_values(raw)))
        assert [bytes(m.data) for m in C.encode_raw(raw)] == list(data)
        fast, generic = _fast_raw(data), _generic_raw(data)
        assert_raw_equal(fast, raw)
        assert_raw_equal(fast, generic)
        assert list(vars(fast)) == list(vars(generic))
        assert all(not getattr(fast, f).flags.writeable for f in RAW_FIELDS if isinstance(getattr(fast, f), np.ndarray))
        noise = [_sealed_noise(rng, lay) for lay in C.meas.layouts]
        noise = [lay._sealed(noise[0][:4] + d[4:]) for lay, d in zip(C.meas.layouts, noise)]   # one Seq, CRCs anew
        try:
            want = _generic_raw(noise)
        except FrameError as exc:                                        # a board time beyond int64 edge times
            with pytest.raises(FrameError) as got:
                _fast_raw(noise)
            assert got.value.kind == exc.kind == "bad_value"
            continue
        assert_raw_equal(_fast_raw(noise), want)


def test_the_fast_measurement_path_checks_frames_as_decode_does_and_leaves_odd_values_to_the_generic_one():
    rng = np.random.default_rng(22)
    raw = random_raw(rng)
    data = C.encode_raw_data(raw)
    asm = SensorAssembler(C)
    for part, bad, kind in ((0, data[0][:48], "bad_length"), (1, data[1][:10] + bytes([data[1][10] ^ 1]) + data[1][11:],
                                                               "bad_crc")):
        with pytest.raises(FrameError) as exc:
            asm.feed_frame(part, bad)
        assert exc.value.kind == kind
    assert_raw_equal(_fast_raw([bytearray(d) for d in data]), raw)       # python-can's bytearray data
    coil = raw.coil_code.copy()
    coil[47] = 4096                                                       # 13 bits: the per-signal error
    with pytest.raises(ValueError, match="12 bits"):
        C.encode_raw_data(dataclasses.replace(raw, coil_code=coil))
    wide = dataclasses.replace(raw, coil_code=raw.coil_code.astype(np.int64))   # not the RawFrame dtype
    assert C.encode_raw_data(wide) == data


# ---- commands ------------------------------------------------------------------------------------------------
def random_commands(rng, on_grid: bool) -> ActuatorCommands:
    ang = lambda: (rng.integers(0, 65536, 18) * cat.ANGLE_LSB) if on_grid else rng.uniform(-10, 20, 18)
    return ActuatorCommands(valves_on=rng.random(48) < 0.5,
                            spool=(rng.integers(-32767, 32768, 2) / 32767.0) if on_grid else rng.uniform(-1.2, 1.2, 2),
                            dhpms_mode=rng.integers(0, 3, 18).astype(float), dhpms_on=ang(), dhpms_off=ang(),
                            speed_ref=(int(rng.integers(0, 2_000_000)) * 1e-4) if on_grid else float(rng.uniform(0, 200)))


def test_actuator_commands_round_trip_within_the_quantisation():
    rng = np.random.default_rng(11)
    for k in range(100):
        for on_grid in (True, False):
            cmd = random_commands(rng, on_grid)
            msgs = C.encode_commands(cmd, update=k)
            got = decode_commands(C, msgs)
            assert np.array_equal(got.valves_on, cmd.valves_on) and np.array_equal(got.dhpms_mode, cmd.dhpms_mode)
            spool = np.clip(cmd.spool, -1, 1)
            if on_grid:
                assert np.allclose(got.spool, spool, rtol=0, atol=1e-12)
                assert np.allclose(got.dhpms_on, cmd.dhpms_on, atol=1e-12)
                assert np.allclose(got.dhpms_off, cmd.dhpms_off, atol=1e-12)
                assert got.speed_ref == pytest.approx(cmd.speed_ref, abs=1e-9)
            else:
                assert np.all(np.abs(got.spool - spool) <= 0.5 / 32767 + 1e-12)
                for g, c in ((got.dhpms_on, cmd.dhpms_on), (got.dhpms_off, cmd.dhpms_off)):
                    err = (g - c + math.pi) % (2 * math.pi) - math.pi
                    assert np.all(np.abs(err) <= 0.5 * cat.ANGLE_LSB + 1e-9) and np.all((g >= 0) & (g < 2 * math.pi))
                assert abs(got.speed_ref - cmd.speed_ref) <= 0.5e-4 + 1e-9
            # cantools reads the physical values the board applies
            phys = {m.arbitration_id: DB.decode_message(m.arbitration_id, m.data, decode_choices=False) for m in msgs}
            assert [phys[0x100][n] for n in cat._coil_names("V")] == got.valves_on.astype(int).tolist()
            assert [phys[0x101]["Spool_lift"], phys[0x101]["Spool_tilt"]] == pytest.approx(got.spool.tolist())
            dh = [phys[0x110], phys[0x111]]
            ports = cat._ports(range(6))
            assert [dh[i // 9][f"Mode_{p}"] for i, p in enumerate(ports)] == got.dhpms_mode.tolist()
            assert [dh[i // 9][f"On_{p}"] for i, p in enumerate(ports)] == pytest.approx(got.dhpms_on.tolist())
            assert [dh[i // 9][f"Off_{p}"] for i, p in enumerate(ports)] == pytest.approx(got.dhpms_off.tolist())
            assert phys[0x102]["Speed"] == pytest.approx(got.speed_ref)
            assert dh[0]["Update"] == dh[1]["Update"] == k % 256


def test_command_frames_are_the_per_signal_packing_of_the_numpy_codes():
    """valves_data, prop_data, dhpms_data (on lists, numpy's packbits) against the codes taken with numpy
    (np.clip, angle_code's remainder and rint) and packed signal by signal, on random commands: angles far
    out of [0, 2 pi), negative, on the half-LSB boundaries; spools beyond the limits, -0.0."""
    rng = np.random.default_rng(31)
    lsb = C.angle_lsb
    for k in range(300):
        on = rng.random(48) < 0.5
        assert C.valves_data(on) == C.layouts["ValveCommand"].pack(on.astype(np.int64))
        spool = rng.choice([rng.uniform(-3, 3), -0.0, 1.0, -1.0, (rng.integers(-32767, 32768) + 0.5) / 32767.0], 2)
        want = [round(x / C.spool_lsb) for x in np.clip(spool, -1.0, 1.0)]
        assert C.prop_data(spool) == C.layouts["PropCommand"].pack(want)
        ang = lambda: np.where(rng.random(18) < 0.3, (rng.integers(-200000, 200000, 18) + 0.5) * lsb,
                               rng.uniform(-1e4, 1e4, 18) * rng.choice([1e-3, 1.0, 1e3], 18))
        mode, a_on, a_off = rng.integers(0, 3, 18).astype(float), ang(), ang()
        m, c_on, c_off = mode.astype(np.int64).tolist(), C.angle_code(a_on).tolist(), C.angle_code(a_off).tolist()
        want = tuple(C.layouts[f"DhpmsWindows{p}"].pack([k % 256, *m[9 * p:9 * p + 9], *c_on[9 * p:9 * p + 9],
                                                         *c_off[9 * p:9 * p + 9]]) for p in (0, 1))
        assert C.dhpms_data(mode, a_on, a_off, k) == want
    for bad in ([np.nan, 0.0], [0.1], [np.inf, np.nan]):
        with pytest.raises(ValueError, match="2 finite spool"):
            C.prop_data(bad)
    with pytest.raises(ValueError, match="modes must be 0, 1 or 2"):
        C.dhpms_data(np.full(18, 0.5), np.zeros(18), np.zeros(18))
    with pytest.raises(ValueError, match="finite"):
        C.dhpms_data(np.zeros(18), np.full(18, np.inf), np.zeros(18))


def test_dhpms_windows_apply_only_as_a_complete_set():
    asm = CommandAssembler(C)
    a = C.encode_dhpms(np.full(18, 2.0), np.full(18, 1.0), np.full(18, 2.0), update=1)
    b = C.encode_dhpms(np.ones(18), np.zeros(18), np.zeros(18), update=2)
    assert asm.feed(*C.decode(a[0])) == ()
    assert asm.feed(*C.decode(b[1])) == ()                 # the other half of another set: not applied
    assert asm.dhpms is None
    assert asm.feed(*C.decode(b[0])) == ("dhpms",)
    assert np.array_equal(asm.dhpms[0], np.ones(18))
    assert asm.errors["incomplete"] == 1


# ---- malformed -----------------------------------------------------------------------------------------------
def test_malformed_frames_raise_frame_errors_with_a_kind():
    good = C.encode_raw(random_raw(np.random.default_rng(1)))[0]
    cases = {
        "bad_length": [can.Message(arbitration_id=0x200, is_extended_id=False, is_fd=True, data=bytes(48)),
                       can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(6))],
        "bad_crc": [can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(8)),
                    can.Message(arbitration_id=0x200, is_extended_id=False, is_fd=True,
                                data=bytes(good.data[:10]) + bytes([good.data[10] ^ 4]) + bytes(good.data[11:]))],
        "unknown_id": [can.Message(arbitration_id=0x555, is_extended_id=False, is_fd=True, data=bytes(8)),
                       can.Message(arbitration_id=0x200, is_extended_id=True, is_fd=True, data=bytes(good.data))],
        "not_data": [can.Message(arbitration_id=0x200, is_extended_id=False, is_remote_frame=True, dlc=8),
                     can.Message(arbitration_id=0x200, is_extended_id=False, is_error_frame=True)],
    }
    for kind, msgs in cases.items():
        for m in msgs:
            with pytest.raises(FrameError) as exc:
                C.decode(m)
            assert exc.value.kind == kind
    frames = C.encode_dhpms(np.zeros(18), np.zeros(18), np.zeros(18))
    data = bytearray(frames[0].data)
    data[1] = 7                                             # mode 7 of port valve P0_A, sent with a valid CRC
    data = C.layouts["DhpmsWindows0"]._sealed(bytes(data))
    asm = CommandAssembler(C)
    with pytest.raises(FrameError) as exc:
        asm.feed(*C.decode(can.Message(arbitration_id=0x110, is_extended_id=False, is_fd=True, data=data)))
    assert exc.value.kind == "bad_value" and asm.dhpms is None


# ---- bus load ------------------------------------------------------------------------------------------------
def test_frame_bit_counts_by_hand():
    # classic base frame, 8 bytes: 47 + 64 = 111 bits without stuffing (ISO 11898-1)
    assert frame_bits(8, extended=False, fd=False)[0] == 111
    assert frame_bits(8, extended=True, fd=False)[0] == 131
    # FD base frame, 64 bytes, BRS: arbitration 17 + end 12 nominal bits; data 1+4+512+4+21+7+1 = 550 bits
    assert frame_bits(64, fd=True, brs=True)[:2] == (29, 550)
    assert frame_bits(8, fd=True, brs=True)[:2] == (29, 1 + 4 + 64 + 4 + 17 + 6 + 1)
    assert frame_time(64) == pytest.approx(29e-6 + 550 / 5e6)
    rows = cat.load_table()
    meas = sum(r["load"] for r in rows if r["name"].startswith("Meas"))
    assert 0.3 < meas < 0.45                               # the 1 ms measurements: ~39 % of a 1/5 Mbit/s bus
    lockstep_only = ("Sync", "SyncAck")                    # the bench's protocol: not on the bus in realtime
    assert sum(r["load_worst"] for r in rows if r["name"] not in lockstep_only) < 0.7   # at budgeted rates

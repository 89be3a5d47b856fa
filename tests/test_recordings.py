"""The recording layer (recordings/): MCAP writer and reader, packed CDR and JSON channels, crash tolerance.

The mcap library's own reader is the reference for the file format and the message order; an independent
struct-based CDR decoder written here (from the IDL text in the file, with the CDR alignment rules) checks
that the packed encoder's bytes are what the omgidl schema says they are.
"""

import json
import math
import os
import re
import signal
import struct
import subprocess
import sys
import textwrap
import time
import warnings

import numpy as np
import pytest
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Message as McapMessage
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType

from machine import catalogue as cat
from recordings import (
    PackedLayout,
    Reader,
    Recorder,
    RecorderClosed,
    SchemaError,
    TruncatedRecordingWarning,
    parse_idl,
    recover,
)
from recordings import channels as C
from recordings.schemas import CDR_LE_HEADER

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
MIXED = {"a": "u1", "b": "f8", "c": "i4", "d": "bool", "e": "u2[3]", "f": "f8[4]", "g": "i8", "h": "u4",
         "k": "f4", "m": "i1", "n": "bool[3]", "p": "u8", "q": "i2"}


def mixed_values(i: int) -> dict:
    return {"a": i % 256, "b": i * 0.1 - 3.0, "c": -i * 1000 - 7, "d": bool(i % 2), "e": [i % 65536, 1, 65535],
            "f": [math.pi * i, -0.0, float("inf"), float("nan")], "g": -(2 ** 62) + i, "h": 2 ** 32 - 1 - i,
            "k": 1.5 * i, "m": -128 + i % 256, "n": [True, False, bool(i % 3)], "p": 2 ** 64 - 1 - i, "q": -i}


def flat(values: dict, layout: PackedLayout) -> list:
    out = []
    for f in layout.fields:
        v = values[f.name]
        out.extend(v if f.is_array else [v])
    return out


# ---- an independent decoder: IDL text -> offsets by the CDR rules -> struct.unpack ------------------------
_IDL_SIZES = {"double": ("d", 8), "float": ("f", 4), "int8": ("b", 1), "uint8": ("B", 1), "int16": ("h", 2),
              "uint16": ("H", 2), "int32": ("i", 4), "uint32": ("I", 4), "int64": ("q", 8), "uint64": ("Q", 8),
              "boolean": ("?", 1)}


def independent_cdr_decode(idl_text: str, data: bytes) -> dict:
    assert data[:4] == b"\x00\x01\x00\x00", "CDR_LE encapsulation header"
    body = re.search(r"struct\s+\w+\s*\{(.*?)\};", idl_text, re.S).group(1)
    out, pos = {}, 0  # alignment origin: first byte after the encapsulation header
    for m in re.finditer(r"(\w+)\s+(\w+)\s*(?:\[(\d+)\])?\s*;", body):
        code, size = _IDL_SIZES[m.group(1)]
        n = int(m.group(3) or 1)
        pos = (pos + size - 1) // size * size
        vals = struct.unpack_from("<" + code * n, data, 4 + pos)
        out[m.group(2)] = list(vals) if m.group(3) else vals[0]
        pos += size * n
    assert 4 + pos == len(data), "no trailing bytes"
    return out


def same_bits(a, b) -> bool:
    """Bit-identical comparison of scalars/arrays (NaN == NaN, -0.0 != 0.0)."""
    a, b = np.asarray(a), np.asarray(b)
    if a.shape != b.shape:
        return False
    if a.dtype.kind == "f" or b.dtype.kind == "f":
        return np.array_equal(a.astype(np.float64).view(np.uint64), b.astype(np.float64).view(np.uint64))
    return np.array_equal(a, b)


# ---- round trips ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize("compression", ["zstd", "lz4", None])
def test_packed_round_trip_bit_identical(tmp_path, compression):
    path = tmp_path / "p.mcap"
    with Recorder(path, compression=compression, chunk_size=4096, epoch="sim") as rec:
        h = rec.channel("/test/mixed", MIXED)
        lay = h.layout
        for i in range(300):
            v = mixed_values(i)
            form = i % 4
            if form == 0:
                rec.write(h, i * 1000, v, log_time_ns=i * 1000 + 1)               # dict
            elif form == 1:
                rec.write(h, i * 1000, flat(v, lay), log_time_ns=i * 1000 + 1)    # flat sequence
            elif form == 2:
                rec.write(h, i * 1000, [v[n] for n in lay.names], log_time_ns=i * 1000 + 1)  # per field
            else:
                r = h.new_record()
                for n in lay.names:
                    r[n] = v[n]
                rec.write(h, i * 1000, r, log_time_ns=i * 1000 + 1)               # structured record
    with Reader(path) as r:
        assert r.complete and not r.truncated
        msgs = list(r.messages())
        assert len(msgs) == 300
        arrays = r.to_arrays("/test/mixed")
        for i, m in enumerate(msgs):
            v = mixed_values(i)
            assert m.topic == "/test/mixed" and m.publish_time_ns == i * 1000 and m.log_time_ns == i * 1000 + 1
            for name in MIXED:
                expect = np.asarray(v[name], dtype=lay.dtype.fields[name][0].base)
                assert same_bits(m.data[name], expect), (i, name)
                assert same_bits(arrays[name][i], expect), (i, name)
        assert arrays["f"].shape == (300, 4) and arrays["e"].dtype == np.uint16
        assert arrays["p"].dtype == np.uint64 and arrays["p"][0] == 2 ** 64 - 1


def test_packed_float64_array_input_is_bit_exact(tmp_path):
    path = tmp_path / "f.mcap"
    rng = np.random.default_rng(7)
    data = rng.standard_normal((50, 10))
    data[3, 4], data[5, 5], data[6, 6] = np.nan, -0.0, np.inf
    data[7, 7] = np.frombuffer(struct.pack("<Q", 0x7FF8_0000_DEAD_BEEF), "<f8")[0]  # a NaN with a payload
    with Recorder(path, epoch="sim") as rec:
        h = rec.channel("/v", {"x": "f8[6]", "y": "f8", "z": "f8[3]"})
        for i, row in enumerate(data):
            rec.write(h, i, row, log_time_ns=i)
    with Reader(path) as r:
        a = r.to_arrays("/v")
        got = np.column_stack([a["x"], a["y"], a["z"]])
        assert got.view(np.uint64).tobytes() == data.view(np.uint64).tobytes()


def test_json_round_trip(tmp_path):
    path = tmp_path / "j.mcap"
    schema = {"type": "object", "title": "test.Mode", "properties": {"mode": {"type": "integer"}}}
    docs = [{"mode": i, "name": "lift", "big": 2 ** 63 + i, "x": 0.1 * i, "nested": {"a": [1, 2, {"b": "ü€"}]},
             "np": np.float64(1.25), "arr": np.arange(3), "ok": True, "none": None} for i in range(20)]
    with Recorder(path, epoch="sim") as rec:
        h = rec.channel("/modes", json_schema=schema, kind="json")
        for i, d in enumerate(docs):
            rec.write(h, i, d, log_time_ns=100 + i)
        rec.write(h, 99, {"mode": -1, "bad": float("nan"), "inf": [float("inf"), 1.0]}, log_time_ns=200)
    with Reader(path) as r:
        got = [m.data for m in r.messages("/modes")]
        for d, g in zip(docs, got):
            expect = dict(d, np=1.25, arr=[0, 1, 2])
            assert g == expect
            assert repr(g["x"]) == repr(d["x"])          # floats exact through repr
        assert got[-1] == {"mode": -1, "bad": None, "inf": [None, 1.0]}   # JSON has no NaN: null
        cols = r.to_arrays("/modes")
        assert cols["mode"][:20].tolist() == list(range(20)) and cols["mode"].dtype.kind == "i"
        assert cols["_publish_time_ns"][:3].tolist() == [0, 1, 2]
        info = r.channels["/modes"]
        assert info.kind == "json" and info.json_schema["title"] == "test.Mode"


# ---- time ---------------------------------------------------------------------------------------------------
def test_publish_and_log_time_kept_and_explicit(tmp_path):
    path = tmp_path / "t.mcap"
    with Recorder(path) as rec:                       # epoch unix: log time defaults to time.time_ns()
        h = rec.channel("/a", {"x": "f8"})
        before = time.time_ns()
        rec.write(h, 123, [1.0])
        after = time.time_ns()
        rec.write(h, 2 ** 63 + 5, [2.0], log_time_ns=2 ** 64 - 1)   # the whole u64 range
        with pytest.raises(ValueError):
            rec.write(h, -1, [1.0])
        with pytest.raises(TypeError):
            rec.write(h, 1.5, [1.0])
    with open(path, "rb") as f:
        msgs = [m for _, _, m in make_reader(f).iter_messages(log_time_order=False)]
    assert msgs[0].publish_time == 123 and before <= msgs[0].log_time <= after
    assert msgs[1].publish_time == 2 ** 63 + 5 and msgs[1].log_time == 2 ** 64 - 1
    with Reader(path) as r:
        assert r.epoch == "unix"
        assert r.metadata["recording"]["log_time"].startswith("time the recorder received")

    with Recorder(tmp_path / "sim.mcap", epoch="sim") as rec:   # no wall clock in a simulated epoch
        h = rec.channel("/a", {"x": "f8"})
        with pytest.raises(ValueError, match="log_time_ns explicitly"):
            rec.write(h, 1, [1.0])
        rec.write(h, 1, [1.0], log_time_ns=2)
    with Recorder(tmp_path / "clk.mcap", epoch="sim", clock=lambda: 777) as rec:
        h = rec.channel("/a", {"x": "f8"})
        rec.write(h, 1, [1.0])
    with Reader(tmp_path / "clk.mcap") as r:
        m = next(r.messages("/a"))
        assert (m.log_time_ns, m.publish_time_ns) == (777, 1) and r.epoch == "sim"


def test_order_by_log_time_ties_in_write_order_matches_mcap(tmp_path):
    path = tmp_path / "o.mcap"
    rng = np.random.default_rng(3)
    written = []
    with Recorder(path, chunk_size=600, epoch="sim") as rec:
        hs = [rec.channel(f"/c{k}", {"i": "u4", "k": "u1"}) for k in range(3)]
        for i in range(2000):
            k = int(rng.integers(3))
            lt = int(rng.integers(0, 300))                 # many ties, not monotonic, spread over chunks
            rec.write(hs[k], 5_000 - i, [i, k], log_time_ns=lt)
            written.append((f"/c{k}", lt, i))
        rec.event("note", 150, log_time_ns=150, text="tie with the packed ones")
        written += [("/events", 150, None), ("/log", 150, None)]     # the event, then its log line
    expect = sorted(written, key=lambda w: w[1])           # stable: ties keep write order
    with Reader(path) as r:
        assert len(r.file.index.chunks) > 20
        got = [(m.topic, m.log_time_ns, m.data["i"] if m.topic.startswith("/c") else None) for m in r.messages()]
    assert got == expect
    with open(path, "rb") as f:                            # the mcap library agrees
        ref = [(c.topic, m.log_time) for _, c, m in make_reader(f).iter_messages(log_time_order=True)]
    assert ref == [(t, lt) for t, lt, _ in expect]
    with Reader(path, recover=True) as r:                  # the scanning path orders the same way
        assert [(m.topic, m.log_time_ns) for m in r.messages()] == ref
        arr = r.to_arrays("/c1")
        sub = [w[2] for w in expect if w[0] == "/c1"]
        assert arr["i"].tolist() == sub


def test_time_range_and_topic_selection(tmp_path):
    path = tmp_path / "r.mcap"
    with Recorder(path, chunk_size=500, epoch="sim") as rec:
        a = rec.channel("/plant/truth", {"x": "f8"})
        b = rec.channel("/plant/other", {"x": "f8"})
        c = rec.channel("/timing", {"x": "f8"})
        for i in range(1000):
            rec.write((a, b, c)[i % 3], i, [float(i)], log_time_ns=i)
    with Reader(path) as r, open(path, "rb") as f:
        ref = [(ch.topic, m.log_time) for _, ch, m in
               make_reader(f).iter_messages(starting_at=100, ending_before=400, log_time_order=True)]
        got = [(m.topic, m.log_time_ns) for m in r.messages(start_ns=100, end_ns=400)]
        assert got == ref and got[0][1] == 100 and got[-1][1] == 399
        assert {m.topic for m in r.messages("/plant/.*")} == {"/plant/truth", "/plant/other"}
        assert {m.topic for m in r.messages(["/timing"])} == {"/timing"}
        assert {m.topic for m in r.messages("/plant/.*", exclude=".*other")} == {"/plant/truth"}
        assert list(r.messages("/nothing")) == []
        t = r.to_arrays("/plant/truth", start_ns=300, end_ns=600)
        assert t["_log_time_ns"].tolist() == [i for i in range(300, 600) if i % 3 == 0]
        assert t["x"].tolist() == [float(i) for i in range(300, 600) if i % 3 == 0]
        raw = next(r.messages("/timing", raw=True))
        assert isinstance(raw.data, bytes) and raw.data[:4] == CDR_LE_HEADER


# ---- schemas -------------------------------------------------------------------------------------------------
def test_schemas_present_parseable_and_foxglove_conventions(tmp_path):
    path = tmp_path / "s.mcap"
    with Recorder(path, epoch="sim") as rec:
        hs = C.declare(rec)
        rec.write(hs[C.TIMING], 1, {"cycle": 1, "period_us": 1000.0, "jitter_us": 0.5, "latency_us": 80.0,
                                    "compute_us": 30.0, "overrun": False, "heartbeat_age_ms": 1.0,
                                    "lockstep": True}, log_time_ns=1)
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.chunk_indexes, "always indexed"
    by_topic = {ch.topic: (ch, summary.schemas[ch.schema_id]) for ch in summary.channels.values()}
    assert set(by_topic) == set(C.STANDARD)
    for topic, spec in C.STANDARD.items():
        ch, sc = by_topic[topic]
        assert sc.data, f"{topic} has schema text"
        if spec.kind == "packed":
            assert (sc.encoding, ch.message_encoding) == ("omgidl", "cdr")
            assert sc.name.startswith("hil::") and "::" in sc.name
            text = sc.data.decode()
            assert re.search(r"module hil \{\s*.*struct " + sc.name.split("::")[1] + r" \{", text, re.S)
            layout = parse_idl(text, sc.name)
            assert layout == spec.layout and layout.field_list() == spec.layout.field_list()
            assert not re.search(r"\bsequence\b|\bstring\b", text)
        else:
            assert (sc.encoding, ch.message_encoding) == ("jsonschema", "json")
            js = json.loads(sc.data)
            assert js["type"] == "object" and "$ref" not in sc.data.decode()
    ev = json.loads(by_topic["/events"][1].data)
    assert ev["properties"]["timestamp"]["properties"].keys() == {"sec", "nsec"}
    with Reader(path) as r:
        for topic, info in r.channels.items():
            assert info.kind == C.STANDARD[topic].kind


def test_cdr_layout_matches_schema_independent_decoder(tmp_path):
    lay = PackedLayout("Mixed", MIXED)
    # hand-checked offsets (alignment counted from the first byte after the 4-byte header)
    offsets = {f.name: f.offset for f in lay.fields}
    assert offsets == {"a": 0, "b": 8, "c": 16, "d": 20, "e": 22, "f": 32, "g": 64, "h": 72, "k": 76, "m": 80,
                       "n": 81, "p": 88, "q": 96}
    assert lay.body_size == 98 and lay.message_size == 102
    data = lay.encode(mixed_values(5))
    assert data[:4] == b"\x00\x01\x00\x00"
    assert data[4 + 1:4 + 8] == b"\x00" * 7                      # padding before the double is zero
    assert data[4:5] == b"\x05" and struct.unpack_from("<d", data, 4 + 8)[0] == 5 * 0.1 - 3.0
    ind = independent_cdr_decode(lay.idl, data)
    own = lay.decode(data)
    v = mixed_values(5)
    for name in MIXED:
        base = lay.dtype.fields[name][0].base
        assert same_bits(np.asarray(ind[name], dtype=base), np.asarray(v[name], dtype=base)), name
        assert same_bits(own[name], np.asarray(v[name], dtype=base)), name
    # every standard packed channel: schema text and encoder agree, by the independent decoder
    for spec in C.STANDARD.values():
        if spec.kind != "packed":
            continue
        L = spec.layout
        rng = np.random.default_rng(len(L.names))
        vals = []
        for code in L._slot_codes:
            vals.append(bool(rng.integers(2)) if code == "bool" else
                        int(rng.integers(0, 200)) if code[0] in "iu" else float(rng.standard_normal()))
        msg = L.encode(vals)
        assert len(msg) == L.message_size
        ind = independent_cdr_decode(L.idl, msg)
        flat_ind = []
        for f in L.fields:
            flat_ind.extend(ind[f.name] if f.is_array else [ind[f.name]])
        assert flat_ind == vals, spec.topic
        assert list(L.decode_flat(msg)) == vals


def test_a_float_vector_of_floats_then_flags_encodes_as_its_scalars_do():
    """The '/plant/truth' way (float64 fields, then bool ones, from one float vector): the bytes struct packs
    from the vector's scalars, for any float in a flag's place (NaN and -0.0 too)."""
    lay = C.STANDARD[C.PLANT_TRUTH].layout
    nf = lay._f8_then_bool
    assert nf is not None and 0 < nf < lay.n_scalars
    rng = np.random.default_rng(4)
    odd = np.array([0.0, -0.0, 1.0, 2.0, -1.5, np.nan, np.inf, 1e-300])
    for _ in range(50):
        v = rng.standard_normal(lay.n_scalars)
        v[rng.random(lay.n_scalars) < 0.1] = np.nan
        v[nf:] = rng.choice(odd, lay.n_scalars - nf)
        assert lay.encode(v) == CDR_LE_HEADER + lay.struct.pack(*v.tolist()) == lay.encode(v.tolist())
    assert C.STANDARD[C.LOOP].layout._f8_then_bool is None               # all floats: its own way
    timing = C.STANDARD[C.TIMING].layout
    assert timing._f8_then_bool is None and timing.encode((1, 2.0, 3.0, 4.0, 5.0, True, 6.0, False)) == \
        timing.encode([1, 2.0, 3.0, 4.0, 5.0, True, 6.0, False]) == timing.encode(np.array([1, 2, 3, 4, 5, 1, 6, 0.0]))


def test_idl_parser_reads_classic_spellings_and_rejects_the_rest():
    text = """
    // comment
    module a { module b {
      struct S { unsigned long long big; long i; unsigned short u; octet o; boolean flag; double d[3]; };
    }; };
    """
    lay = parse_idl(text)
    assert lay.schema_name == "a::b::S"
    assert lay.field_list() == [("big", "u8"), ("i", "i4"), ("u", "u2"), ("o", "u1"), ("flag", "bool"),
                                ("d", "f8[3]")]
    for bad in ["module m { struct S { string s; }; };", "module m { struct S { sequence<double> s; }; };",
                "struct S { T x; };", "module m { struct S { double x; };", "nothing here"]:
        with pytest.raises(SchemaError):
            parse_idl(bad)


def test_channel_declaration_rules(tmp_path):
    with Recorder(tmp_path / "d.mcap", epoch="sim") as rec:
        h1 = rec.channel("/x", {"a": "f8", "b": "i4[2]"})
        assert rec.channel("/x", {"a": "f8", "b": "i4[2]"}) is h1           # declared once
        with pytest.raises(ValueError, match="another schema"):
            rec.channel("/x", {"a": "f8"})
        for bad in ({"long": "f8"}, {"_a": "f8"}, {"a b": "f8"}, {"a": "f8", "A": "f8"}, {"a": "complex"},
                    {"a": "f8[0]"}, {}):
            with pytest.raises(SchemaError):
                rec.channel("/bad", bad)
        with pytest.raises(SchemaError):
            rec.channel("/badjson", json_schema={"type": "array"}, kind="json")
        with pytest.raises(ValueError):
            rec.write(h1, 1, [1.0, 2, 3, 4], log_time_ns=1)             # wrong count
        with pytest.raises(ValueError):
            rec.write(h1, 1, [1.0, 2.5, 3], log_time_ns=1)              # non-integer for i4
        with pytest.raises(ValueError):
            rec.write(h1, 1, {"a": 1.0, "b": [2 ** 31, 0]}, log_time_ns=1)   # out of range
        with pytest.raises(ValueError):
            rec.write(h1, 1, {"a": 1.0}, log_time_ns=1)                 # missing field
        with pytest.raises(TypeError):
            rec.write(rec.events_channel, 1, [1, 2], log_time_ns=1)     # JSON takes dicts
        with pytest.raises(ValueError, match="reserved"):
            rec.event("x", 1, log_time_ns=1, timestamp="y")
        rec.write(h1, 1, [1.0, 2.0, 3.0], log_time_ns=1)               # integral floats are fine for i4
        with Recorder(tmp_path / "other.mcap", epoch="sim") as other:
            with pytest.raises(ValueError, match="another recorder"):
                other.write(h1, 1, [1.0, 2, 3], log_time_ns=1)
    with pytest.raises(RecorderClosed):
        rec.write(h1, 1, [1.0, 2, 3], log_time_ns=1)
    rec.close()                                                          # idempotent


# ---- summary, metadata, attachments ----------------------------------------------------------------------------
def test_summary_metadata_events_attachments(tmp_path):
    path = tmp_path / "sum.mcap"
    with Recorder(path, epoch="sim", metadata={"scenario": {"name": "circle", "mass_kg": 100}}) as rec:
        rec.metadata("versions", {"controller": "mbc_orig"})
        rec.attach("scenario.toml", b'name = "circle"\n', "application/toml", log_time_ns=0)
        h = rec.channel("/plant/truth", {"t": "f8"})
        for i in range(1001):
            rec.write(h, i * 1_000_000, [i * 1e-3], log_time_ns=i * 1_000_000 + 10)
        rec.event("mode_switch", 5_000_000, log_time_ns=5_000_010, actuator="lift", to=3)
        rec.event("fault_start", 7_000_000, log_time_ns=7_000_010, target="lift.PA.3")
        rec.event("mode_switch", 9_000_000, log_time_ns=9_000_010, actuator="tilt", to=1)
    with Reader(path) as r:
        s = r.summary()
    assert s["complete"] and not s["truncated"] and s["profile"] == "hil"
    assert s["duration_s"] == pytest.approx(1.0)
    assert s["channels"]["/plant/truth"]["count"] == 1001 and s["channels"]["/events"]["count"] == 3
    assert s["event_counts"] == {"mode_switch": 2, "fault_start": 1}
    assert [e["kind"] for e in s["events"]] == ["mode_switch", "fault_start", "mode_switch"]
    assert s["events"][0]["timestamp"] == {"sec": 0, "nsec": 5_000_000} and s["events"][0]["t_ns"] == 5_000_000
    assert s["metadata"]["scenario"] == {"name": "circle", "mass_kg": "100"}
    assert s["metadata"]["versions"] == {"controller": "mbc_orig"}
    assert "version.mcap" in s["metadata"]["recording"] and s["metadata"]["recording"]["epoch"] == "sim"
    assert s["attachments"] == ["scenario.toml"]
    json.dumps(s)                                            # the summary is plain JSON data


def test_context_manager_closes_on_exception(tmp_path):
    path = tmp_path / "e.mcap"
    with pytest.raises(RuntimeError):
        with Recorder(path, epoch="sim") as rec:
            h = rec.channel("/a", {"x": "f8"})
            rec.write(h, 1, [1.0], log_time_ns=1)
            raise RuntimeError("boom")
    with Reader(path) as r:
        assert r.complete and r.message_count == 1


def test_standard_channels_fill_and_read(tmp_path):
    path = tmp_path / "std.mcap"
    with Recorder(path, epoch="sim") as rec:
        hs = C.declare(rec)
        truth = hs[C.PLANT_TRUTH].new_record()
        truth["valve_opening"][cat.VALVE_NAMES.index("dhpms.6.T")] = 1.0
        truth["p_line"] = [20e6, 10e6]
        rec.write(hs[C.PLANT_TRUTH], 1_000_000, truth, log_time_ns=1_000_000)
        frame = hs[C.CAN_RAW].new_record()
        frame["can_id"], frame["dlc"], frame["flags"] = 0x18FF0010, 12, C.CAN_FLAG_EXTENDED | C.CAN_FLAG_FD
        frame["data"][:12] = np.arange(12)
        rec.write(hs[C.CAN_RAW], 1_000_100, frame, log_time_ns=1_000_200)
        rec.write(hs[C.CAN_DECODED], 1_000_100, {"can_id": 0x100, "name": "Pressures", "signals": {"pA": 1.0}},
                  log_time_ns=1_000_300)
        rec.write(hs[C.SUMMARY], 2_000_000, {"energy_kJ": {"E_PM": 1.0}, "faults": []}, log_time_ns=2_000_000)
    with Reader(path) as r:
        t = r.to_arrays(C.PLANT_TRUTH)
        assert t["valve_opening"].shape == (1, cat.N_ON_OFF) and t["valve_opening"][0, 65] == 1.0
        assert t["p_line"].tolist() == [[20e6, 10e6]]
        f = r.to_arrays(C.CAN_RAW)
        assert f["can_id"][0] == 0x18FF0010 and f["data"][0, :12].tolist() == list(range(12))
        assert f["_publish_time_ns"][0] == 1_000_100 and f["_log_time_ns"][0] == 1_000_200
        assert [m.topic for m in r.messages()] == [C.PLANT_TRUTH, C.CAN_RAW, C.CAN_DECODED, C.SUMMARY]
    assert len(cat.VALVE_NAMES) == 66 and cat.VALVE_NAMES[0] == "lift.PA.0" and cat.VALVE_NAMES[47] == "tilt.BT.5"
    assert cat.VALVE_NAMES[48] == "dhpms.1.A"
    sl = C.field_slices(C.PLANT_TRUTH_FIELDS)
    assert sl["t"] == slice(0, 1) and sl["valve_opening"].stop - sl["valve_opening"].start == 66


# ---- crash tolerance -------------------------------------------------------------------------------------------
def _full_and_chunks(path):
    """Reference facts about a complete file from the mcap library: messages in write order per chunk."""
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        chunks = []
        for ci in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            f.seek(ci.chunk_start_offset + 9)
            from mcap.data_stream import ReadDataStream
            from mcap.records import Chunk
            chunk = Chunk.read(ReadDataStream(f))
            msgs = [r for r in breakup_chunk(chunk) if isinstance(r, McapMessage)]
            chunks.append((ci.chunk_start_offset + ci.chunk_length, [(m.channel_id, m.log_time, m.data) for m in msgs]))
    return chunks


def test_truncated_at_any_byte_reads_complete_chunks_and_never_raises(tmp_path):
    path = tmp_path / "full.mcap"
    with Recorder(path, chunk_size=1500, epoch="sim", compression="zstd") as rec:
        a = rec.channel("/a", {"i": "u4", "x": "f8[4]"})
        b = rec.channel("/b", json_schema={"type": "object"}, kind="json")
        for i in range(600):
            rec.write(a, i, [i, i, -i, 0.5 * i, 1.0], log_time_ns=i)
            if i % 10 == 0:
                rec.write(b, i, {"i": i}, log_time_ns=i)
        rec.metadata("late", {"k": "v"})
    data = path.read_bytes()
    chunks = _full_and_chunks(path)
    assert len(chunks) > 15
    full = [(cid, lt, d) for _, ms in chunks for cid, lt, d in ms]
    rng = np.random.default_rng(11)
    ends = [e for e, _ in chunks]
    cuts = sorted(set([0, 1, 7, 8, 9, 20, len(data) - 1, len(data) - 8, len(data) - 9]
                      + [e + k for e in ends for k in (-1, 0, 1)]
                      + rng.integers(0, len(data), 250).tolist()))
    cut_path = tmp_path / "cut.mcap"
    for cut in cuts:
        cut_path.write_bytes(data[:cut])
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            try:
                r = Reader(cut_path)
            except Exception as e:
                if cut < 8:   # nothing but (part of) the magic: an empty truncated file
                    raise AssertionError(f"cut {cut}: {e!r}")
                raise
        with r:
            assert r.truncated and not r.complete, cut
            assert any(issubclass(w.category, TruncatedRecordingWarning) for w in caught)
            assert "truncated" in r.note
            expect = [m for e, ms in chunks if e <= cut for m in ms]
            got_a = r.to_arrays("/a")["i"].tolist() if "/a" in r.channels else []
            assert got_a == [int(struct.unpack_from("<I", d, 4)[0]) for cid, lt, d in expect if cid == a.id], cut
            got = [(m.log_time_ns, m.topic) for m in r.messages()]
            assert len(got) == len(expect) and r.message_count == len(expect), cut
            assert got == [(lt, "/a" if cid == a.id else "/b") for cid, lt, _ in expect], cut
            s = r.summary()
            assert s["truncated"] and s["message_count"] == len(expect)
    assert len(full) == 660


def test_recover_rewrites_a_truncated_file(tmp_path):
    path = tmp_path / "full.mcap"
    with Recorder(path, chunk_size=2000, epoch="sim", metadata={"scenario": {"name": "circle"}}) as rec:
        h = rec.channel("/a", {"i": "u4"})
        for i in range(500):
            rec.write(h, i + 7, [i], log_time_ns=i)
        rec.event("note", 3, log_time_ns=3)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) * 2 // 3])
    with Reader(cut, warn=False) as r:
        n = r.message_count
        before = [(m.topic, m.log_time_ns, m.publish_time_ns, m.data) for m in r.messages()]
    assert 0 < n < 501
    fixed = tmp_path / "fixed.mcap"
    report = recover(cut, fixed)
    assert report["messages"] == n and report["source_truncated"]
    with open(fixed, "rb") as f:                            # a complete, indexed file for any MCAP tool
        rd = make_reader(f)
        assert rd.get_summary().statistics.message_count == n
        assert {m.name for m in rd.iter_metadata()} >= {"recording", "scenario", "recovered"}
    with Reader(fixed) as r:
        assert r.complete and r.indexed
        assert [(m.topic, m.log_time_ns, m.publish_time_ns, m.data) for m in r.messages()] == before


def test_background_flush_bounds_what_a_kill_loses(tmp_path):
    path = tmp_path / "bg.mcap"
    flushed = []
    rec = Recorder(path, epoch="sim", chunk_size=1 << 20, flush_interval_s=0.1, on_flush=flushed.append)
    h = rec.channel("/a", {"x": "f8"})
    for i in range(5):
        rec.write(h, i, [float(i)], log_time_ns=i)
    deadline = time.monotonic() + 5
    while not flushed and time.monotonic() < deadline:
        time.sleep(0.02)
    assert flushed == [5] and rec.messages_durable == 5
    with Reader(path, warn=False) as r:                     # the file as a kill would leave it now
        assert r.truncated and r.message_count == 5
    rec.close()
    with Reader(path) as r:
        assert r.complete and r.message_count == 5


CHILD = textwrap.dedent("""
    import sys, time
    import numpy as np
    sys.path.insert(0, {root!r})
    from recordings import Recorder
    from recordings import channels as C

    def durable(n):
        print("DURABLE", n, flush=True)

    rec = Recorder({path!r}, chunk_size=32 * 1024, flush_interval_s=0.2, epoch="sim", on_flush=durable)
    hs = C.declare(rec, [C.PLANT_TRUTH, C.CAN_RAW, C.EVENTS])
    truth, frame = hs[C.PLANT_TRUTH].new_record(), hs[C.CAN_RAW].new_record()
    print("READY", flush=True)
    t0 = time.monotonic()
    i = 0
    while True:                                   # 1 kHz until killed
        t_ns = i * 1_000_000
        truth["t"] = i * 1e-3
        truth["valve_opening"] = (np.arange(66) + i) % 7 / 7.0
        truth["p_line"] = [i, -i]
        rec.write(hs[C.PLANT_TRUTH], t_ns, truth, log_time_ns=t_ns + 1)
        frame["can_id"], frame["dlc"] = i % 0x800, 8
        frame["data"][:8] = (np.arange(8) + i) % 256
        rec.write(hs[C.CAN_RAW], t_ns, frame, log_time_ns=t_ns + 2)
        if i % 100 == 0:
            rec.event("note", t_ns, log_time_ns=t_ns + 3, i=i)
        i += 1
        delay = t0 + i * 1e-3 - time.monotonic()
        if delay > 0:
            time.sleep(delay)
""")


def test_sigkill_mid_write_leaves_everything_up_to_the_last_chunk(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD.format(root=ROOT, path=str(path))],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    durable = []
    try:
        assert proc.stdout.readline().strip() == "READY"
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:          # let it run ~1.2 s of 1 kHz and several chunks
            line = proc.stdout.readline()
            if not line:
                break
            durable.append(int(line.split()[1]))
            if durable[-1] >= 2400 and len(durable) >= 5:
                break
        time.sleep(0.013)                           # kill somewhere inside a chunk
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
        rest = proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read()
    durable += [int(line.split()[1]) for line in rest.splitlines() if line.startswith("DURABLE")]
    assert len(durable) >= 5, "the child flushed chunks while running"

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", TruncatedRecordingWarning)
        r = Reader(path)
    with r:
        assert r.truncated and not r.complete
        n = r.message_count
        # everything that was durable is there, and exactly the messages in write order up to a chunk boundary
        assert n >= durable[-1]
        assert n in durable or n > durable[-1]
        truth = r.to_arrays(C.PLANT_TRUTH)
        k = len(truth["t"])
        assert k > 1000
        i = np.arange(k)
        assert np.array_equal(truth["t"], i * 1e-3)
        assert np.array_equal(truth["valve_opening"], (np.arange(66)[None, :] + i[:, None]) % 7 / 7.0)
        assert np.array_equal(truth["p_line"], np.column_stack([i, -i]).astype(float))
        assert np.array_equal(truth["_publish_time_ns"], i * 1_000_000)
        assert np.array_equal(truth["_log_time_ns"], i * 1_000_000 + 1)
        can = r.to_arrays(C.CAN_RAW)
        j = np.arange(len(can["can_id"]))
        assert len(j) in (k, k - 1)                  # the pair truth/frame may straddle the chunk boundary
        assert np.array_equal(can["can_id"], j % 0x800)
        assert np.array_equal(can["data"][:, :8], (np.arange(8)[None, :] + j[:, None]) % 256)
        ev = r.events()
        assert [e["i"] for e in ev] == list(range(0, 100 * len(ev), 100)) and len(ev) >= (k - 1) // 100
        logs = r.to_arrays("/log")["_log_time_ns"] if "/log" in r.channels else []
        assert len(logs) in (len(ev), len(ev) - 1)       # an event and its log line may straddle the boundary
        assert n == k + len(j) + len(ev) + len(logs)
        order = [m.log_time_ns for m in r.messages()]
        assert order == sorted(order) and len(order) == n
        assert r.summary()["truncated"]

    # the mcap library's streaming reader gets the same complete chunks, then fails on the cut-off one
    got = 0
    with open(path, "rb") as f:
        try:
            for _ in NonSeekingReader(f).iter_messages(log_time_order=False):
                got += 1
        except Exception:
            pass
    assert got >= n

    fixed = tmp_path / "fixed.mcap"
    assert recover(path, fixed)["messages"] == n
    with open(fixed, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == n


def test_empty_recording_and_not_mcap(tmp_path):
    Recorder(tmp_path / "empty.mcap").close()
    with Reader(tmp_path / "empty.mcap") as r:
        assert r.complete and r.message_count == 0 and list(r.channels) == ["/events"]
        assert list(r.messages()) == [] and r.summary()["duration_s"] == 0.0
    (tmp_path / "x.mcap").write_bytes(b"definitely not an mcap file")
    from recordings import RecordingError
    with pytest.raises(RecordingError, match="not an MCAP"):
        Reader(tmp_path / "x.mcap")


@pytest.mark.skipif(not hasattr(os, "fork"), reason="needs fork")
def test_forked_child_does_not_finish_the_parents_file(tmp_path):
    from recordings.writer import _close_open_recorders
    path = tmp_path / "fork.mcap"
    rec = Recorder(path, epoch="sim", chunk_size=100)
    h = rec.channel("/a", {"i": "u4"})
    for i in range(50):
        rec.write(h, i, [i], log_time_ns=i)
    pid = os.fork()
    if pid == 0:                                    # child: what its interpreter exit would do
        try:
            _close_open_recorders()
            rec.write(h, 999, [999], log_time_ns=999)
        except RecorderClosed:
            os._exit(0)
        os._exit(1)
    _, status = os.waitpid(pid, 0)
    assert os.WEXITSTATUS(status) == 0
    for i in range(50, 100):
        rec.write(h, i, [i], log_time_ns=i)
    rec.close()
    with Reader(path) as r:
        assert r.complete and r.to_arrays("/a")["i"].tolist() == list(range(100))


def test_bench_script_runs(tmp_path, capsys):
    from recordings import bench
    bench.main(["--seconds", "0.02", "--out", str(tmp_path)])
    out = capsys.readouterr().out
    assert "packed /plant/truth" in out and "json event" in out and "to_arrays" in out


def test_reader_cli(tmp_path, capsys):
    from recordings.reader import main
    path = tmp_path / "c.mcap"
    with Recorder(path, epoch="sim") as rec:
        rec.event("note", 1, log_time_ns=1)
    assert main([str(path), "--events"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["complete"] and s["event_counts"] == {"note": 1}
    assert main([str(tmp_path / "missing.mcap")]) == 2


def test_the_recorders_fast_can_frame_encoding_is_the_channels_own():
    import struct

    from hil.run import recorder as R
    from recordings import channels as C

    lay = C.STANDARD[C.CAN_RAW].layout
    for aid, n, flags, data in ((0x200, 64, 3, bytes(range(64))), (0x10, 6, 2, bytes(6)), (0x7FF, 0, 0, b"")):
        fast = R._CAN_RAW.pack(R._CDR_LE, aid, n, flags, 0, data)
        assert fast == lay.encode([aid, n, flags, 0, *data.ljust(64, b"\0")])
        assert lay.decode(fast)["can_id"] == aid
    assert isinstance(R._CAN_RAW, struct.Struct)


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.NONE])
def test_fast_message_path_writes_the_library_s_bytes(compression):
    """The recorder's one-pack message path (recordings.writer._Writer.add_message_fast) gives the same file
    as mcap's own add_message: records, chunk indexes, statistics, summary (several channels, out-of-order
    log times, several chunks)."""
    import io

    from mcap.writer import IndexType

    from recordings.writer import _Writer

    def write(fast) -> bytes:
        f = io.BytesIO()
        w = _Writer(f, chunk_size=1 << 62, compression=compression, index_types=IndexType.ALL,
                    repeat_channels=True, repeat_schemas=True, use_chunking=True, use_statistics=True,
                    use_summary_offsets=True, enable_crcs=True)
        w.start(profile="", library="test")
        assert w._fast
        sid = w.register_schema("s", "jsonschema", b"{}")
        ch = [w.register_channel(f"/c{i}", "json", sid) for i in range(3)]
        rng = np.random.default_rng(1)
        k = 0
        while k < 2000:                      # runs of 1-4 messages of one channel ("many": in one call)
            c = ch[k % 3]
            run = []
            for _ in range(int(rng.integers(1, 5))):
                lt = 5_000_000 + 1_000_000 * k + int(rng.integers(-3_000_000, 3_000_000))
                run.append((lt, lt + 7, bytes(rng.integers(0, 256, int(rng.integers(0, 80)), dtype=np.uint8))))
                k += 1
            seq = (k - len(run)) & 0xFFFF
            if fast == "many":
                assert w.add_messages_fast(c, run, seq) == (seq + len(run)) & 0xFFFFFFFF
            for i, (lt, pt, data) in enumerate(run if fast != "many" else ()):
                if fast:
                    w.add_message_fast(c, lt, data, pt, seq + i)
                else:
                    w.add_message(channel_id=c, log_time=lt, data=data, publish_time=pt, sequence=seq + i)
            if k // 700 != (k - len(run)) // 700:
                w._Writer__finalize_chunk()
        w.finish()
        return f.getvalue()

    one, many, lib = write(True), write("many"), write(False)
    assert len(lib) > 100_000 and one == lib and many == lib

"""Recorder throughput on this machine: packed CDR vs JSON, per compression, and reading back.

    python -m recordings.bench [--seconds 1.5] [--out DIR]

Prints messages/s (and MB/s of payload) for:
* packed '/plant/truth' (191 values, 1434 B) written from a flat list, a float64 array and a record,
* packed '/can/raw' frames (74 B),
* JSON: a small event-like dict, and '/plant/truth' as a JSON object (the cost of "JSON for everything"),
* the bare mcap Writer with the same bytes (the floor), and
* reading: ``Reader.messages()`` (decoded) and ``Reader.to_arrays()``.
No assertions: numbers vary with load (2 shared cores).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

import numpy as np
from mcap.writer import CompressionType, Writer

from machine.usage import ArgumentParser

from . import channels as C
from .reader import Reader
from .schemas import json_encode
from .writer import Recorder


def _rate(n: int, dt: float) -> float:
    return n / dt if dt > 0 else float("inf")


def _timed_write(path, compression, topic_fields, make_values, seconds, json_schema=None):
    with Recorder(path, compression=compression, epoch="sim", background_flush=False) as rec:
        if json_schema is not None:
            h = rec.channel(topic_fields, json_schema=json_schema, kind="json")
        else:
            spec = C.STANDARD[topic_fields]
            h = spec.declare(rec)
        variants = make_values(h)
        if not isinstance(variants, list) or not variants or not isinstance(variants[0], (list, dict, np.ndarray)):
            variants = [variants]
        nv = len(variants)
        n, t0 = 0, time.perf_counter()
        deadline = t0 + seconds
        write = rec.write
        while True:
            for _ in range(500):
                t = n * 1_000_000
                write(h, t, variants[n % nv], t)
                n += 1
            if time.perf_counter() >= deadline:
                break
        dt = time.perf_counter() - t0
    return n, dt, os.path.getsize(path)


def main(argv=None) -> None:
    ap = ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=1.5, help="time per case")
    ap.add_argument("--out", default=None, help="directory for the files (default: a temporary one)")
    args = ap.parse_args(argv)
    if args.out is None:
        with tempfile.TemporaryDirectory(prefix="recbench-") as tmp:  # the files are large: removed after
            _run(args.seconds, tmp)
    else:
        os.makedirs(args.out, exist_ok=True)
        _run(args.seconds, args.out)


def _run(seconds: float, out: str) -> None:
    args = argparse.Namespace(seconds=seconds)
    truth = C.STANDARD[C.PLANT_TRUTH].layout
    rng = np.random.default_rng(1)
    NV = 64  # rotate through 64 random value sets: compression sees changing data, not one repeated message
    bool_slots = np.array([c == "bool" for c in truth._slot_codes])
    flat_arrs = []
    for _ in range(NV):
        a = rng.standard_normal(truth.n_scalars) * 1e6
        a[bool_slots] = rng.integers(0, 2, bool_slots.sum())
        flat_arrs.append(a)
    flat_lists = [[bool(x) if c == "bool" else float(x) for x, c in zip(a.tolist(), truth._slot_codes)]
                  for a in flat_arrs]
    records = [np.frombuffer(truth.encode(lst)[4:], dtype=truth.dtype).reshape(()).copy() for lst in flat_lists]
    can = C.STANDARD[C.CAN_RAW].layout
    frames = []
    for k in range(NV):
        fr = can.new_record()
        fr["can_id"], fr["dlc"], fr["data"][:8] = 0x100 + k, 8, rng.integers(0, 256, 8)
        frames.append(fr)
    events = [{"kind": "mode_switch", "t_ns": 123456789 + k, "timestamp": {"sec": 0, "nsec": 123456789 + k},
               "actuator": "lift", "mode_from": k % 7, "mode_to": (k + 3) % 7, "reason": "velocity error"}
              for k in range(NV)]
    truth_jsons = [{n: r[n].tolist() for n in truth.names} for r in records]
    truth_json_schema = {"type": "object", "title": "hil.PlantTruthJson"}

    print(f"recorder throughput, {args.seconds:.1f} s per case, files in {out}")
    print(f"{'case':46s} {'compr':>5s} {'msg/s':>10s} {'payload MB/s':>12s} {'file MB/s':>10s}")
    cases = [
        ("packed /plant/truth, flat list", C.PLANT_TRUTH, lambda h: flat_lists, None),
        ("packed /plant/truth, float64 array", C.PLANT_TRUTH, lambda h: flat_arrs, None),
        ("packed /plant/truth, record", C.PLANT_TRUTH, lambda h: records, None),
        ("packed /can/raw frame (record)", C.CAN_RAW, lambda h: frames, None),
        ("json event (8 keys)", "/bench/event", lambda h: events, {"type": "object", "title": "hil.Event"}),
        ("json /plant/truth as JSON (191 values)", "/bench/truth_json", lambda h: truth_jsons, truth_json_schema),
    ]
    results = {}
    for label, topic, make, js in cases:
        for comp in (["zstd", "lz4", None] if label.startswith("packed /plant/truth, record") else ["zstd"]):
            path = os.path.join(out, f"w_{len(results)}.mcap")
            n, dt, size = _timed_write(path, comp, topic, make, args.seconds, js)
            with Recorder(os.path.join(out, "probe.mcap"), epoch="sim") as rec:
                h = (rec.channel(topic, json_schema=js, kind="json") if js else C.STANDARD[topic].declare(rec))
                payload = len(json_encode(make(h)[0])) if js else h.layout.message_size
            rate = _rate(n, dt)
            results[(label, comp)] = (rate, path, topic)
            print(f"{label:46s} {str(comp):>5s} {rate:10.0f} {rate * payload / 1e6:12.1f} "
                  f"{size / dt / 1e6:10.1f}")

    # the floor: mcap's Writer alone with the same bytes
    datas = [truth.encode(r) for r in records]
    path = os.path.join(out, "bare.mcap")
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start("hil", "bench")
        sid = w.register_schema(truth.schema_name, "omgidl", truth.idl.encode())
        cid = w.register_channel("/plant/truth", "cdr", sid)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < args.seconds:
            for _ in range(500):
                w.add_message(cid, n, datas[n % NV], n)
                n += 1
        dt = time.perf_counter() - t0
        w.finish()
    print(f"{'bare mcap Writer.add_message, same payloads':46s} {'zstd':>5s} {_rate(n, dt):10.0f}")

    # reading back
    rate, path, topic = results[("packed /plant/truth, record", "zstd")]
    with Reader(path) as r:
        n_msgs = r.message_count
        t0 = time.perf_counter()
        k = sum(1 for _ in r.messages())
        dt = time.perf_counter() - t0
        print(f"{'read messages() decoded, packed':46s} {'zstd':>5s} {_rate(k, dt):10.0f}")
        t0 = time.perf_counter()
        k = sum(1 for _ in r.messages(raw=True))
        dt = time.perf_counter() - t0
        print(f"{'read messages(raw=True), packed':46s} {'zstd':>5s} {_rate(k, dt):10.0f}")
        t0 = time.perf_counter()
        arrays = r.to_arrays(topic)
        dt = time.perf_counter() - t0
        print(f"{'read to_arrays(), packed':46s} {'zstd':>5s} {_rate(len(arrays['t']), dt):10.0f}"
              f"   ({n_msgs} messages)")
    rate, path, topic = results[("json event (8 keys)", "zstd")]
    with Reader(path) as r:
        t0 = time.perf_counter()
        k = sum(1 for _ in r.messages(topic))
        dt = time.perf_counter() - t0
        print(f"{'read messages() decoded, json event':46s} {'zstd':>5s} {_rate(k, dt):10.0f}")
    b = C.budget()
    print(f"standard channels' nominal load (5 kHz CAN frames): {b['messages_per_s']:.0f} msg/s, "
          f"{b['bytes_per_s'] / 1e6:.1f} MB/s before compression")


if __name__ == "__main__":
    main()

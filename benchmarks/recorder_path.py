"""The recorder's CPU per I/O period, without transport: what ``hil run``'s recorder does with one period's samples.

    python benchmarks/recorder_path.py [PERIODS]

One period of a lockstep circle as the recorder gets it: the plant's CAN sample (the three measurement frames,
SyncAck, a BoardHeartbeat every 10th period) and the controller's (Sync, a ControllerHeartbeat every 10th, a
command frame every 4th), '/plant/truth', '/timing' and '/loop' records. Written to MCAP (zstd, as a run) two
ways, period by period and interleaved so that the machine's load hits both alike:

* ``recorder``: the recorder's own path (``hil.run.recorder.RecorderNode._write_can``: the frames of a sample in
  one ``Recorder.write_raw_many``, '/can/decoded' read by the codec's compiled layouts);
* ``per frame``: the same messages with the public per-message calls (``Recorder.write_raw`` per frame,
  cantools' ``Message.decode`` for '/can/decoded').

Prints thread CPU per period for each, and the recorder's share of a core at 1 kHz. No assertions.
"""

from __future__ import annotations

import os
import pathlib
import sys
import tempfile
import time
import types

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))


def workload(n: int):
    """Per period: [(topic, payload)] as the recorder receives them (CAN samples in the bus's layout)."""
    from hil import scenario
    from hil.can.zenoh_bus import VERSION, pack_frame
    from hil.lockstep import build_plant
    from hil.stack import trajectory_of
    from machine import params
    from machine.can.codec import default_codec
    from machine.frames import ActuatorCommands
    from plant_rt.board import MockIOBoard
    from plant_rt.sensors import SensorBoard
    from recordings import channels as C

    spec = scenario.load("circle", []).run_spec()
    P = params.load()
    plant = build_plant(spec, P, trajectory_of(spec, P)(0.0))
    board = MockIOBoard(plant, SensorBoard(P, spec.seed))
    codec = default_codec()
    cmd = ActuatorCommands()
    cmd_frames = codec.encode_commands(cmd, 1)
    truth, timing, loop = (C.STANDARD[t].layout.encode(C.STANDARD[t].layout.new_record())
                           for t in (C.PLANT_TRUTH, C.TIMING, C.LOOP))
    out = []
    for k in range(n):
        raw = board.step()
        t = k * 1e-3
        plant_msgs = codec.encode_raw(raw) + [codec.encode_sync_ack(k)]
        ctl_msgs = [codec.encode_sync(k)]
        if k % 10 == 0:
            plant_msgs.append(codec.encode_board_heartbeat(k // 10))
            ctl_msgs.append(codec.encode_controller_heartbeat(k // 10))
        if k % 4 == 0:
            ctl_msgs.append(cmd_frames[k // 4 % len(cmd_frames)])
        sample = [bytes((VERSION,)) + b"".join(pack_frame(m, t) for m in msgs) for msgs in (plant_msgs, ctl_msgs)]
        out.append((int(round(t * 1e9)), sample, [("/plant/truth", truth), ("/timing", timing), ("/loop", loop)]))
    return out


def main(n: int = 3000) -> int:
    from hil.can.zenoh_bus import unpack_frames
    from hil.run import recorder as R
    from machine.can.catalogue import load
    from machine.can.codec import default_codec
    from recordings import channels as C
    from recordings.writer import Recorder

    periods = workload(n)
    db = load()
    by_id = {m.frame_id: m for m in db.messages}
    skip = set(R._SKIP_DECODE)
    tt = time.thread_time_ns
    cpu = {"recorder": 0, "per frame": 0}
    with tempfile.TemporaryDirectory() as d:
        recs = {name: Recorder(pathlib.Path(d) / f"{i}.mcap", epoch="sim") for i, name in enumerate(cpu)}
        handles = {name: C.declare(rec, list(C.STANDARD)) for name, rec in recs.items()}
        node = types.SimpleNamespace(
            lockstep=True, rec=recs["recorder"], handles=handles["recorder"], frames=0, decode_errors=0,
            _decode_layouts={lay.frame_id: lay for lay in default_codec().layouts.values()
                             if lay.name not in skip and not lay.is_extended})
        rec_pf, h_pf = recs["per frame"], handles["per frame"]

        def per_frame(payload):
            for flags, length, aid, ts, data in unpack_frames(payload):
                t = int(round(ts * 1e9))
                rec_pf.write_raw(h_pf[C.CAN_RAW], t, R._CAN_RAW.pack(R._CDR_LE, aid, length, R._FLAGS[flags & 63], 0,
                                                                    data), log_time_ns=t)
                m = by_id.get(aid)
                if m is not None and m.name not in skip:
                    rec_pf.write(h_pf[C.CAN_DECODED], t, {"can_id": aid, "name": m.name,
                                                          "signals": m.decode(data, decode_choices=False)},
                                 log_time_ns=t)

        for t_ns, samples, records in periods:
            a = tt()
            for s in samples:
                R.RecorderNode._write_can(node, s, 0)
            for topic, payload in records:
                node.rec.write_raw(node.handles[topic], t_ns, payload, log_time_ns=t_ns)
            b = tt()
            for s in samples:
                per_frame(s)
            for topic, payload in records:
                rec_pf.write_raw(h_pf[topic], t_ns, payload, log_time_ns=t_ns)
            c = tt()
            cpu["recorder"] += b - a
            cpu["per frame"] += c - b
        for rec in recs.values():
            rec.close()
    print(f"recorder thread CPU per I/O period over {n} periods ({node.frames} frames; load average "
          f"{os.getloadavg()[0]:.2f}, 2 cores):")
    for name, ns in cpu.items():
        us = ns / n / 1e3
        print(f"  {name:<10} {us:6.1f} us  = {us / 1e3:.3f} core at 1 kHz")
    print(f"  ratio per frame / recorder: x{cpu['per frame'] / cpu['recorder']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main(int(sys.argv[1]) if len(sys.argv) > 1 else 3000))

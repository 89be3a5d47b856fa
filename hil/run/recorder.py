"""The recorder process of ``hil run``: every CAN frame and every node's signals into one MCAP file.

``python -m hil.run.recorder DIR/run.json``. A Zenoh client of the run's hub subscribing to the CAN bus
(every frame to '/can/raw'; the low-rate frames, i.e. all but ``Sync``/``SyncAck`` and the 1 kHz measurements,
also decoded with the DBC to '/can/decoded') and to ``hil/rec/**`` (the nodes' channels, already encoded, one
sample per node and period: '/plant/truth', '/timing', '/loop', '/sensors', '/controller/...', '/events'; each
event also as a foxglove.Log line on '/log'). Samples wait
in a Zenoh FIFO (``hil.can.fifo``; one for both when the bus is under ``hil/``) and the main thread writes
them (``recordings.writer.Recorder``: chunked, indexed, flushed every 0.5 s, so a killed run keeps all but
its last half second). Times: lockstep runs are recorded in simulated time (log time = sample time: a
rerun gives the same recording); realtime runs on the Unix epoch, log time = time received.

Lockstep recordings are written in a deterministic order: the plant's and the controller's streams (each
in order: one session, one priority) are merged by log time, the plant first on a tie (the causal order of a
lockstep period), whatever order the two links delivered them in. The source of a CAN sample is the sender
of its frames in the catalogue; frames of anyone else (a tool on the bus) are written as they come.

A role held by a foreign node on the bus (the plant says so on ``hil/rec/foreign/<role>``: a controller that
speaks CAN only) sends no stream: the merge does not wait for it, the recording is complete without its end
marker, and the metadata ``recording_status.foreign`` names its session (its frames are in the plant's stream,
lockstep, or on the bus, realtime). A producer's end marker is acknowledged once all its samples are in; SIGTERM/SIGINT (from the supervisor)
ends the recording after the samples already received are written, with DIR/summary.json as '/summary' if it is there.
"""

from __future__ import annotations

import collections
import json
import pathlib
import struct
import threading
import time
from collections import Counter

from hil import scenario as scn_mod
from hil.can import config as zcfg
from hil.can.fifo import SampleFifo
from hil.can.zenoh_bus import unpack_frames
from hil.run import topics
from hil.run.config import RunConfig, write_result
from hil.run.process import cooperative_main, taps_can
from machine import params
from machine.can.catalogue import CATALOGUE_PATH, FRAMES
from machine.can.codec import default_codec
from recordings import channels as C
from recordings import scene as boom_scene
from recordings.writer import Recorder

# ZenohBus flag bits -> recordings.channels CAN_FLAG_* bits
_FLAG_MAP = ((1, 1 << 0), (2, 1 << 1), (4, 1 << 2), (8, 1 << 3), (32, 1 << 4), (16, 1 << 5))
_FLAGS = tuple(sum(dst for src, dst in _FLAG_MAP if f & src) for f in range(64))
_SKIP_DECODE = ("Sync", "SyncAck", "MeasPressCount", "MeasFlowTempCoilLift", "MeasCoilTilt")
_FIRST = struct.Struct("<BBId")             # a ZenohBus sample's first frame header, after the version byte
_CAN_RAW = struct.Struct("<4sIBBB64s")       # '/can/raw' as CDR: header, can_id u4, dlc, flags, bus u1, data u1[64]
_CDR_LE = b"\x00\x01\x00\x00"
SOURCES = ("plant", "controller")
_TOPIC_SOURCE = {"/plant/truth": "plant", "/timing": "plant", "/loop": "controller",
                 "/controller/mbc": "controller", "/controller/dhpms": "controller",
                 "/controller/timing": "controller", "/sensors": "controller"}


class RecorderNode:
    def __init__(self, cfg: RunConfig):
        self.cfg = cfg
        self.lockstep = cfg.time == "lockstep"
        out = pathlib.Path(cfg.out_dir)
        self.path = out / "run.mcap"
        plan = zcfg.resolve(connect=cfg.endpoint, connect_timeout=30.0, **cfg.zenoh_kwargs())
        self.session, _ = zcfg.open_session(plan)
        scenario_text = pathlib.Path(cfg.scenario_file()).read_text()
        meta = {"run": {"time": cfg.time, "channel": cfg.channel, "endpoint": cfg.endpoint}}
        if cfg.extra.get("controller"):                        # the controller's identity (controllers.registry)
            meta["controller"] = cfg.extra["controller"]
        self.rec = Recorder(self.path, epoch="sim" if self.lockstep else "unix", metadata=meta)
        self.rec.attach("scenario.toml", scenario_text.encode(), "application/toml")
        self.rec.attach("catalogue.dbc", CATALOGUE_PATH.read_bytes(), "text/plain")
        # the channels a run writes ('/controller/timing': realtime, the controller's own cycle timing); '/log'
        # is written with every event (Recorder.event)
        skip = (C.LOG, C.CONTROLLER_TIMING) if self.lockstep else (C.LOG,)
        self.handles = C.declare(self.rec, [t for t in C.STANDARD if t not in skip])
        self.raw_layout = C.STANDARD[C.CAN_RAW].layout
        # the boom in 3D at 50 Hz from '/loop' (recordings/scene.py)
        self.handles.update(boom_scene.declare(self.rec))
        self.scene = boom_scene.LoopScene(*_machine_and_load(cfg))
        # the frames written to '/can/decoded' too, by id: their compiled layouts read them as cantools does
        self._decode_layouts = {lay.frame_id: lay for lay in default_codec().layouts.values()
                                if lay.name not in _SKIP_DECODE and not lay.is_extended}

        self._id_source = {f.frame_id: ("plant" if f.sender == "Board" else "controller") for f in FRAMES}
        self.streams = {src: collections.deque() for src in SOURCES}
        self.ended: set[str] = set()
        self.ran_to_end: dict[str, bool] = {}
        self.received: Counter = Counter()
        self.expected: dict[str, dict] = {}
        self.acked: set[str] = set()
        self.foreign: dict[str, str] = {}                      # role -> session of the foreign node holding it
        self.stop = threading.Event()
        self._supervisor_watch = topics.watch_supervisor(self.session, self.stop.set)
        self.frames = 0
        self._bus_sn: dict[tuple, int] = {}                    # bus sender -> sequence number of its last sample
        self.lost_bus_samples = 0
        self.unknown_topics: Counter = Counter()
        self.decode_errors = 0
        # one FIFO for the bus and the recording topics when the bus is under hil/ (one blocking wait), else two
        self.channel = cfg.channel
        rec_prefix = topics.REC + "/"
        self._rec_prefix = rec_prefix

        self.taps = taps_can(cfg)
        if self.taps:                                          # the nodes send their CAN samples with their records
            self.fifos = [SampleFifo(self.session, f"{topics.REC}/**", wake_key=f"{topics.REC}/_wake",
                                     wake_payload=b"wake", capacity=1 << 16)]
        elif cfg.channel.startswith("hil/"):
            self.fifos = [SampleFifo(self.session, "hil/**", wake_key="hil/_wake", wake_payload=b"wake",
                                     ring=not self.lockstep, capacity=1 << 16)]
        else:
            self.fifos = [SampleFifo(self.session, cfg.channel, wake_payload=bytes((1,)), ring=not self.lockstep,
                                     capacity=1 << 16),
                          SampleFifo(self.session, f"{topics.REC}/**", wake_key=f"{topics.REC}/_wake",
                                     wake_payload=b"wake", ring=not self.lockstep, capacity=1 << 16)]

    # ------------------------------------------------------------------ samples in
    def _sample(self, sample) -> None:
        """One sample of the bus or of the recording topics (in the order each producer sent them)."""
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        now = time.time_ns()
        if key == self.channel:
            if len(data) > 1:                                  # not a frameless (wake-up) sample
                self._count_bus_sample(sample.source_info)
                self._take_can(data, now)
            return
        if not key.startswith(self._rec_prefix):
            return                                             # results, wake-ups: not for the recording
        rest = key[len(self._rec_prefix):]
        if rest.startswith("batch/"):
            role = rest[6:]
            try:
                records = topics.unpack_batch(data)
            except ValueError:
                self.decode_errors += 1
                return
            src = role if role in SOURCES else None
            for topic, t, payload in records:
                self.received[topic] += 1
                self._take(src, "can" if topic == topics.CAN_SAMPLE else topic, t, payload, now)
        elif rest.startswith("end/"):
            role = rest[4:]
            end = json.loads(data)
            self.expected[role] = end["counts"]
            self.ran_to_end[role] = bool(end.get("ran_to_end", True))
            self.ended.add(role)
        elif rest.startswith("foreign/"):
            role = rest[8:]
            self.foreign[role] = json.loads(data).get("session", "?")
            self.ended.add(role)                               # no stream will come: the merge goes on without
            self.session.put(f"{topics.REC}/ack/foreign/{role}", b"1")
        elif rest.startswith("ack/") or rest.startswith("_"):
            return
        else:                                                  # one record (hil replay republishes so)
            topic = "/" + rest
            self.received[topic] += 1
            try:
                t, payload = topics.unpack(data)
            except ValueError:
                self.decode_errors += 1
                return
            self._take(self._source_of_topic(topic, payload), topic, t, payload, now)
        if self.expected:
            self._check_ends()
        self._merge(final=False)

    def _count_bus_sample(self, info) -> None:
        """Bus samples that never arrived (realtime: the FIFO is a ring, a congested link drops): each sender's
        samples carry a sequence number counting up by one (``ZenohBus``), so a gap is a loss."""
        if info is None:
            return
        sid = info.source_id
        who = (str(sid.zid), sid.eid)
        sn = info.source_sn
        last = self._bus_sn.get(who)
        if last is not None and sn > last + 1:
            self.lost_bus_samples += sn - last - 1
        self._bus_sn[who] = sn

    def _source_of_topic(self, topic: str, payload: bytes) -> str | None:
        src = _TOPIC_SOURCE.get(topic)
        if src is None and topic == "/events":
            try:
                src = json.loads(payload).get("source")
            except ValueError:
                src = None
        return src if src in SOURCES else None

    def _check_ends(self) -> None:
        done = [r for r, counts in self.expected.items() if r not in self.acked
                and all(self.received[t] >= n for t, n in counts.items())]
        self.acked.update(done)
        for role in done:
            self.session.put(f"{topics.REC}/ack/{role}", b"1")

    # ------------------------------------------------------------------ the writer thread (main)
    def _write_can(self, payload: bytes, recv_ns: int) -> None:
        try:
            frames = unpack_frames(payload)
        except ValueError:
            self.decode_errors += 1
            return
        lockstep, pack, flag_bits, layouts = self.lockstep, _CAN_RAW.pack, _FLAGS, self._decode_layouts
        rows, decoded = [], []
        for flags, n, aid, ts, data in frames:
            t = int(round(ts * 1e9))
            log_t = t if lockstep else recv_ns
            rows.append((t, log_t, pack(_CDR_LE, aid, n, flag_bits[flags & 63], 0, data)))
            lay = layouts.get(aid)
            if lay is not None:
                decoded.append((t, log_t, aid, lay, data))
        self.rec.write_raw_many(self.handles["/can/raw"], rows)
        self.frames += len(rows)
        h_dec = self.handles["/can/decoded"]
        for t, log_t, aid, lay, data in decoded:
            if len(data) != lay.length:
                self.decode_errors += 1
                continue
            self.rec.write(h_dec, t, {"can_id": aid, "name": lay.name, "signals": lay.physical(data)},
                           log_time_ns=log_t)

    def _write_topic(self, topic: str, t: int, payload: bytes, recv_ns: int) -> None:
        h = self.handles.get(topic)
        if h is None and topic != topics.DECLARE:
            self.unknown_topics[topic] += 1
            return
        log_t = t if self.lockstep else recv_ns
        if topic == topics.DECLARE:                            # a controller's own channel, before its records
            d = json.loads(payload)
            self.handles[d["topic"]] = self.rec.channel(d["topic"], d["fields"], kind="packed",
                                                        units=d.get("units") or None,
                                                        description=d.get("description") or None)
        elif topic == "/events":
            ev = json.loads(payload)
            kind = ev.pop("kind", "event")
            ev.pop("t_ns", None)
            ev.pop("timestamp", None)
            self.scene.event({"kind": kind, **ev})
            self.rec.event(kind, t, log_time_ns=log_t, **ev)
        else:
            self.rec.write_raw(h, t, payload, log_time_ns=log_t)
            if topic == C.LOOP:
                self._write_scene(t, payload, log_t)

    def _write_scene(self, t: int, payload: bytes, log_t: int) -> None:
        out = self.scene.take(t, payload)
        if out is not None:
            self.rec.write(self.handles[boom_scene.SCENE], t, out[0], log_time_ns=log_t)
            self.rec.write(self.handles[boom_scene.TRANSFORMS], t, out[1], log_time_ns=log_t)

    def _write(self, topic: str, t: int, payload: bytes, recv_ns: int) -> None:
        if topic == "can":
            self._write_can(payload, recv_ns)
        else:
            self._write_topic(topic, t, payload, recv_ns)

    def _take_can(self, data: bytes, recv_ns: int) -> None:
        """A bus sample: its source and log time are its first frame's sender (catalogue) and stamp."""
        src, t = None, 0
        if self.lockstep:
            try:
                _, _, aid, ts = _FIRST.unpack_from(data, 1)
                src, t = self._id_source.get(aid), int(round(ts * 1e9))
            except struct.error:
                pass
        self._take(src, "can", t, data, recv_ns)

    def _take(self, src: str | None, topic: str, t: int, payload: bytes, recv_ns: int) -> None:
        if not self.lockstep or src is None:
            self._write(topic, t, payload, recv_ns)
        else:
            self.streams[src].append((t, topic, payload, recv_ns))

    def _merge(self, final: bool) -> None:
        """Write the merged streams as far as both are known (all of them when ``final``)."""
        a, b = self.streams["plant"], self.streams["controller"]
        while a or b:
            if a and b:
                q = a if a[0][0] <= b[0][0] else b
            elif a and (final or "controller" in self.ended):
                q = a
            elif b and (final or "plant" in self.ended):
                q = b
            else:
                return
            t, topic, payload, recv_ns = q.popleft()
            self._write(topic, t, payload, recv_ns)

    def run(self) -> None:
        token = topics.declare_alive(self.session, "recorder")
        print("ready", flush=True)
        fifos = self.fifos
        try:
            while not self.stop.is_set():
                if len(fifos) == 1:
                    s = fifos[0].recv(0.1)                    # wakes for SIGTERM within ~0.1 s
                    if s is not None:
                        self._sample(s)
                        while (s := fifos[0].try_recv()) is not None:
                            self._sample(s)
                else:
                    got = False
                    for f in fifos:
                        while (s := f.try_recv()) is not None:
                            self._sample(s)
                            got = True
                    if not got:
                        time.sleep(2e-4)
            for f in fifos:                                   # what is already here
                while (s := f.try_recv()) is not None:
                    self._sample(s)
            self._merge(final=True)
        finally:
            token.undeclare()
            self.close()

    def close(self) -> None:
        summary = pathlib.Path(self.cfg.out_dir) / "summary.json"
        end_ns = 0
        try:
            if summary.exists():
                s = json.loads(summary.read_text())
                end_ns = int(round(float(s.get("timing", {}).get("sim_s", 0.0)) * 1e9)) if self.lockstep \
                    else time.time_ns()
                self.rec.write(self.handles["/summary"], end_ns, s, log_time_ns=end_ns)
            producers = [r for r in ("plant", "controller") if r not in self.foreign]
            complete = {r: r in self.acked for r in producers}
            ran_to_end = {r: self.ran_to_end.get(r, False) for r in producers}
            lost = {t: n - self.received[t] for counts in self.expected.values() for t, n in counts.items()
                    if n > self.received[t]}
            if self.lost_bus_samples:
                lost["bus samples"] = self.lost_bus_samples
            # complete: both producers' records all in, and the run went to its end (not cut short by a stop)
            self.rec.metadata("recording_status", {"complete": all(complete.values()) and all(ran_to_end.values()),
                                                   **complete, "ran_to_end": ran_to_end,
                                                   "lost_samples": lost, "foreign": dict(self.foreign),
                                                   "can_frames": self.frames, "decode_errors": self.decode_errors,
                                                   "unknown_topics": dict(self.unknown_topics)})
        finally:
            self.rec.close()
            for f in self.fifos:
                f.close()
            self.session.close()
        write_result(self.cfg, "recorder", {"path": str(self.path), "messages": self.rec.messages_written,
                                            "can_frames": self.frames, "acked": sorted(self.acked),
                                            "decode_errors": self.decode_errors,
                                            "lost_bus_samples": self.lost_bus_samples})


def _machine_and_load(cfg: RunConfig) -> tuple[dict, float]:
    """The run's machine parameters and tip load (its scenario), for the boom's scene."""
    scn = scn_mod.load(cfg.scenario_file())
    return params.load(scn.params_overrides()), float(scn.data["load"]["mass_kg"])


def main(argv=None) -> int:
    return cooperative_main("recorder", RecorderNode, lambda node: node.stop.set(), argv)


if __name__ == "__main__":
    raise SystemExit(main())

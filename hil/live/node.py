"""The live process of ``hil run --live``: the run's channels on a Foxglove WebSocket server, and steering.

``python -m hil.live.node DIR/run.json`` (the supervisor starts it; the address is ``run.json``'s
``extra.live``). A Zenoh client of the run's hub like the recorder, subscribing to the nodes' recording
streams (``hil/rec/**``: '/plant/truth', '/timing', '/loop', '/controller/...', '/events', a plug-in's
declared channels; ``hil replay``'s single records too). Nothing of the plant's or the controller's 1 ms
path waits for it: its samples wait in a ring (the newest kept; what the ring lost is counted), and the
server drops the oldest messages of a client that lags (``hil.live.server``). It serves the channels
decimated to 50 Hz, and the boom's '/boom/scene' and '/boom/transforms' (``recordings.scene``) from '/loop'.
The controller's live parameters are Foxglove parameters (``hil.live.steer``). Its result (DIR/live.json,
the summary's ``live``): what it received, served, decimated and lost (the producers' end markers' counts
against what arrived), the clients' lag notices, the parameter sets and refusals.
"""

from __future__ import annotations

import json
import pathlib
import sys
import tempfile
import threading
import time
from collections import Counter

from hil import scenario as scn_mod
from hil.can import config as zcfg
from hil.can.fifo import SampleFifo
from hil.live.address import parse_address
from hil.live.faults import REQUEST_SCHEMA, FaultService
from hil.live.server import LiveServer, schema_of
from hil.live.steer import ParamBridge
from hil.run import topics
from hil.run.config import RunConfig, cpu_seconds, write_result
from hil.run.process import cooperative_main
from machine import params
from recordings import channels as C
from recordings import scene as boom_scene
from recordings.schemas import json_encode, time_object

RING = 1 << 14                               # samples held for the server (~10 s of a lockstep run's batches)
_LIVE_TOPICS = [t for t in C.STANDARD if t not in (C.CAN_RAW, C.CAN_DECODED)]   # the bus is not served


class Feed:
    """Records (topic, time, payload as recorded) into a ``LiveServer``: the events as the recorder writes them,
    a plug-in's declared channels, the boom's scene from '/loop' (unless the source has its own: a replay)."""

    def __init__(self, live: LiveServer, P: dict | None, load_kg: float):
        self.live = live
        self.scene = boom_scene.LoopScene(P, load_kg) if P is not None else None
        self.recorded_scene = False
        for topic, schema in ((boom_scene.SCENE, boom_scene.SCENE_SCHEMA),
                              (boom_scene.TRANSFORMS, boom_scene.TRANSFORMS_SCHEMA)):
            live.advertise(topic, schema["title"], "jsonschema", json_encode(schema).decode(), "json", decimate=False)

    def take(self, topic: str, t_ns: int, payload: bytes) -> None:
        live = self.live
        if topic == topics.DECLARE:
            d = json.loads(payload)
            live.advertise(d["topic"], *schema_of(d["topic"], "packed", fields=d["fields"]))
            return
        if topic == C.EVENTS:
            ev = json.loads(payload)
            if self.scene is not None:
                self.scene.event(ev)
            if "t_ns" not in ev:                           # a node's record: as the recorder writes it
                kind = ev.pop("kind", "event")
                ev = {"kind": kind, "t_ns": int(t_ns), "timestamp": time_object(t_ns), **ev}
                payload = json_encode(ev)
        elif topic == boom_scene.SCENE:
            self.recorded_scene = True
        live.take(topic, t_ns, payload)
        if topic == C.LOOP and self.scene is not None and not self.recorded_scene \
                and (live.wanted(boom_scene.SCENE) or live.wanted(boom_scene.TRANSFORMS)):
            out = self.scene.take(t_ns, payload)
            if out is not None:
                live.take(boom_scene.SCENE, t_ns, json_encode(out[0]))
                live.take(boom_scene.TRANSFORMS, t_ns, json_encode(out[1]))


class LiveNode:
    def __init__(self, cfg: RunConfig):
        self.cfg = cfg
        self.lockstep = cfg.time == "lockstep"
        host, port = parse_address(cfg.extra.get("live"))
        scn = scn_mod.load(cfg.scenario_file())
        P = params.load(scn.params_overrides())
        plan = zcfg.resolve(connect=cfg.endpoint, connect_timeout=30.0, **cfg.zenoh_kwargs())
        self.session, _ = zcfg.open_session(plan)
        self.params = ParamBridge(self.session)
        self.faults = None if self.lockstep else FaultService(self.session)     # realtime: faults start now
        services = {"fault": (REQUEST_SCHEMA, self.faults.start)} if self.faults is not None else None
        self.live = LiveServer(host, port, params=self.params, services=services)
        self.live.advertise_standard(_LIVE_TOPICS)
        self.feed = Feed(self.live, P, float(scn.data["load"]["mass_kg"]))
        self.fifo = SampleFifo(self.session, f"{topics.REC}/**", wake_key=f"{topics.REC}/_wake/live",
                               wake_payload=b"wake", ring=True, capacity=RING)
        self.stop = threading.Event()
        self._watch = topics.watch_supervisor(self.session, self.stop.set)
        self.batches = self.decode_errors = 0
        self.records: Counter = Counter()                # records that arrived, per topic
        self.expected: dict[str, dict] = {}              # a producer's end marker: records it sent, per topic
        self._prefix = topics.REC + "/"

    def _sample(self, sample) -> None:
        key = str(sample.key_expr)
        if not key.startswith(self._prefix):
            return
        rest = key[len(self._prefix):]
        data = sample.payload.to_bytes()
        try:
            if rest.startswith("batch/"):
                self.batches += 1
                for topic, t, payload in topics.unpack_batch(data):
                    self.records[topic] += 1
                    if topic != topics.CAN_SAMPLE:
                        self.feed.take(topic, t, payload)
            elif rest.startswith("end/"):
                self.expected[rest[4:]] = json.loads(data).get("counts", {})
            elif not rest.startswith(("ack/", "foreign/", "_")):
                t, payload = topics.unpack(data)
                self.feed.take("/" + rest, t, payload)
        except ValueError:
            self.decode_errors += 1

    def run(self) -> None:
        token = topics.declare_alive(self.session, "live")
        print(f"live: serving on ws://{self.live.host}:{self.live.port}", file=sys.stderr, flush=True)
        next_refresh = 0.0
        self._cpu0 = cpu_seconds()
        try:
            while not self.stop.is_set():
                s = self.fifo.recv(0.1)
                if s is not None:
                    self._sample(s)
                    while (s := self.fifo.try_recv()) is not None:
                        self._sample(s)
                now = time.monotonic()
                if not self.params.answered and now >= next_refresh:      # the controller's parameters, once
                    next_refresh = now + 1.0
                    if self.params.refresh(0.2):
                        self.live.server.publish_parameter_values(self.live.parameters())
            while (s := self.fifo.try_recv()) is not None:          # what is already here
                self._sample(s)
        finally:
            token.undeclare()
            self.close()

    def result(self) -> dict:
        stats = self.live.stats()
        lost = {t: n - self.records[t] for counts in self.expected.values() for t, n in counts.items()
                if n > self.records[t]}
        return {"status": "ok", **stats, "loop_cpu_s": cpu_seconds() - getattr(self, "_cpu0", cpu_seconds()),
                "batches": self.batches, "decode_errors": self.decode_errors,
                "lost": lost, "ends_seen": sorted(self.expected), "parameter_sets": self.params.sets,
                "parameter_refusals": self.params.refused,
                "faults_started": self.faults.started if self.faults is not None else [],
                "fault_refusals": self.faults.refused if self.faults is not None else 0}

    def close(self) -> None:
        try:
            write_result(self.cfg, "live", self.result())
        finally:
            self.live.close()
            self.fifo.close()
            self.session.close()


def _stop(node: "LiveNode") -> None:
    node.stop.set()
    node.fifo.wake()


def main(argv=None) -> int:
    return cooperative_main("live", LiveNode, _stop, argv)


if __name__ == "__main__":
    raise SystemExit(main())


def serve_recording(reader, address: str | None):
    """``hil replay --live``: a ``LiveServer`` with the recording's channels (its own schemas; '/can/*' left
    out) and the function that serves a replayed batch (``recordings.replay.Player`` messages). A recording
    without '/boom/scene' gets it from its '/loop' with its attached scenario's machine."""
    host, port = parse_address(address)
    live = LiveServer(host, port, name="dh-hil-bench replay")
    for topic, ch in reader.channels.items():
        if not topic.startswith("/can/"):
            live.advertise(topic, ch.schema_name, ch.schema_encoding, ch.schema_text, ch.message_encoding)
    P, load_kg = None, 0.0
    if boom_scene.SCENE not in reader.channels and C.LOOP in reader.channels:
        text = next((a.data for a in reader.attachments() if a.name == "scenario.toml"), None)
        if text is not None:
            with tempfile.TemporaryDirectory() as d:
                path = pathlib.Path(d) / "scenario.toml"
                path.write_bytes(text)
                scn = scn_mod.load(str(path))
            P, load_kg = params.load(scn.params_overrides()), float(scn.data["load"]["mass_kg"])
    feed = Feed(live, P, load_kg)

    def serve(batch) -> None:
        for m in batch:
            feed.take(m.topic, m.publish_time_ns, m.data)

    return live, serve

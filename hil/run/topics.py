"""What the bench's processes say to each other besides the CAN bus: recording topics, presence, the end.

Every node of a run opens one Zenoh session (the bus's, ``ZenohBus.session``) and, next to the CAN frames:

* ``hil/rec/batch/<role>``: a producer's records of ``PERIODS_PER_BATCH`` I/O periods in one sample (each
  Zenoh sample costs tens of microseconds of CPU on both sides: benchmarks/zenoh_transport.py, so a node
  sends one per 10 ms instead of several per period); per record ``u8`` topic length,
  the topic, ``<q publish_time_ns``, ``<I`` payload length, the payload already encoded for its MCAP channel
  (packed CDR, or JSON);
  a record of topic ``/can/sample`` is a CAN bus sample the node sent, as it went on the bus (lockstep:
  the recorder then need not receive the 1 kHz bus, ``RunConfig.record_can``); a record of topic
  ``/_declare`` (JSON: topic, fields, units, description) declares a packed channel the recorder does not
  know (a controller's own, '/controller/<name>/...'), before the channel's first record;
* ``hil/rec/<topic>``: one record, ``<q publish_time_ns`` + the payload; e.g. ``hil/rec/plant/truth`` is the
  '/plant/truth' channel (``hil replay`` republishes recorded channels this way);
* ``hil/alive/<role>``: a liveliness token per process (plant, controller, recorder, supervisor): who is there;
* ``hil/node/<role>/<zid>``: which Zenoh session speaks for a role (the controller's: the board's command authority);
* ``hil/service/<name>/<port>``: a liveliness token per service a process offers, e.g. the plant's Modbus TCP
  server on the port the OS gave it (no port chosen in advance that another run could take meanwhile);
* ``hil/result/<role>``: a process's result (JSON) for the supervisor, acknowledged on
  ``hil/result/ack/<role>``;
* ``hil/rec/foreign/<role>`` (JSON ``{"session": zid}``): the plant's word to the recorder that the role is
  held by a foreign node on the bus (``--external controller``, a session that claimed it with its first
  ControllerHeartbeat): no records, end marker or result will come from it; acknowledged on
  ``hil/rec/ack/foreign/<role>``;
* ``hil/rec/end/<role>`` (JSON ``{"counts": {topic: n}}``): a producer's last sample, the number it sent per
  topic; the recorder answers on ``hil/rec/ack/<role>`` once it has them all, and only then does the producer
  close its session (a session closed right after a burst can lose its tail).

All publishers are reliable with congestion control BLOCK in lockstep: nothing is dropped, a slow recorder slows
the run. In realtime the recording topics and the bus use DROP: a recorder that cannot keep up loses samples
(counted: the end marker's counts against what arrived, in the recording's metadata) instead of stalling the
plant's 1 ms period through backpressure; the batches then go at priority DATA, queued apart from the bus's
REAL_TIME frames.
"""

from __future__ import annotations

import json
import struct
import threading
import time
from collections import Counter

import zenoh

from recordings.schemas import json_encode

REC = "hil/rec"
ALIVE = "hil/alive"
NODE = "hil/node"
SERVICE = "hil/service"
RESULT = "hil/result"
_T = struct.Struct("<q")
_REC_HDR = struct.Struct("<qI")              # batch record, after u8 length + topic: publish time [ns], length
BATCH = REC + "/batch"
FOREIGN = REC + "/foreign"                   # a role held by a foreign node on the bus (no stream from it)
CAN_SAMPLE = "/can/sample"                   # a batch record holding a bus sample as sent (ZenohBus layout)
DECLARE = "/_declare"                        # a batch record declaring a packed channel (JSON)
MAX_BATCH = 256                              # records staged before a sample goes out anyway
PERIODS_PER_BATCH = 10                       # end_period() calls per batch sample (10 ms of 1 ms periods)
ROLES = ("plant", "controller", "recorder")


def rec_key(topic: str) -> str:
    """Zenoh key of a recording topic: '/plant/truth' -> 'hil/rec/plant/truth'."""
    return REC + "/" + topic.lstrip("/")


def topic_of(key: str) -> str:
    return "/" + str(key)[len(REC) + 1:]


def pack(t_ns: int, payload: bytes) -> bytes:
    return _T.pack(int(t_ns)) + payload


def unpack(data: bytes) -> tuple[int, bytes]:
    if len(data) < _T.size:
        raise ValueError("recording sample shorter than its time stamp")
    return _T.unpack_from(data)[0], data[_T.size:]


def pack_record(topic: str, t_ns: int, payload: bytes) -> bytes:
    """One record of a batch sample."""
    head = _TOPIC_HEAD.get(topic)
    if head is None:
        name = topic.encode()
        head = _TOPIC_HEAD[topic] = bytes((len(name),)) + name
    return head + _REC_HDR.pack(int(t_ns), len(payload)) + payload


_TOPIC_HEAD: dict[str, bytes] = {}           # topic -> its record's first bytes (length, name)


def unpack_batch(data: bytes) -> list[tuple[str, int, bytes]]:
    """(topic, publish time [ns], payload) of every record of a batch; ValueError if it does not parse."""
    out = []
    pos, end, size = 0, len(data), _REC_HDR.size
    while pos < end:
        n = data[pos]
        h = pos + 1 + n
        if h + size > end:
            raise ValueError("truncated recording batch")
        t, m = _REC_HDR.unpack_from(data, h)
        body = h + size
        if body + m > end:
            raise ValueError("truncated recording batch payload")
        out.append((data[pos + 1:h].decode(), t, data[body:body + m]))
        pos = body + m
    return out


class RecordingLink:
    """A producer's side: publishers per topic, counts, and the end handshake with the recorder.
    ``enabled=False`` (no recorder in the run) makes every call a no-op."""

    def __init__(self, session, role: str, enabled: bool = True, drop: bool = False):
        self.session, self.role, self.enabled = session, role, enabled
        self.counts: Counter = Counter()
        self._zenoh = zenoh
        self._ack = threading.Event()
        self._ack_sub = None
        self._staged: list[bytes] = []
        self._periods = 0
        if enabled:
            self._ack_sub = session.declare_subscriber(f"{REC}/ack/{role}", callback(lambda s: self._ack.set()))
            # realtime (drop): the batches queue apart from the bus (priority DATA, not the bus's REAL_TIME) and may
            # share a transport batch (not express), so that a burst neither delays bus frames nor finds a full
            # real-time queue and is dropped
            self._pub = session.declare_publisher(
                f"{BATCH}/{role}", reliability=zenoh.Reliability.RELIABLE,
                priority=zenoh.Priority.DATA if drop else zenoh.Priority.REAL_TIME, express=not drop,
                congestion_control=zenoh.CongestionControl.DROP if drop else zenoh.CongestionControl.BLOCK)

    def publish(self, topic: str, t_ns: int, payload: bytes) -> None:
        """Stage a record; it goes out with a batch (``end_period``, ``flush``, ``finish``)."""
        if not self.enabled:
            return
        self._staged.append(pack_record(topic, t_ns, payload))
        self.counts[topic] += 1
        if len(self._staged) >= MAX_BATCH:
            self.flush()

    def end_period(self) -> None:
        """The node's I/O period is over: every ``PERIODS_PER_BATCH`` periods the staged records go out."""
        self._periods += 1
        if self._periods >= PERIODS_PER_BATCH:
            self.flush()

    def flush(self) -> None:
        """Send the staged records in one sample."""
        self._periods = 0
        if self._staged:
            self._pub.put(b"".join(self._staged))
            self._staged.clear()

    def publish_json(self, topic: str, t_ns: int, obj) -> None:
        self.publish(topic, t_ns, json_encode(obj))

    def finish(self, timeout: float = 10.0, ran_to_end: bool = True) -> bool:
        """Send the end marker (with whether this node's run went to its end) and wait for the recorder's
        acknowledgement (True when it came)."""
        if not self.enabled:
            return True
        self.flush()
        z = self._zenoh
        pub = self.session.declare_publisher(f"{REC}/end/{self.role}", congestion_control=z.CongestionControl.BLOCK,
                                             reliability=z.Reliability.RELIABLE, priority=z.Priority.REAL_TIME)
        end = time.monotonic() + timeout
        body = json.dumps({"counts": dict(self.counts), "ran_to_end": bool(ran_to_end)}).encode()
        while time.monotonic() < end:
            pub.put(body)
            if self._ack.wait(0.2):
                return True
        return False


def deliver(session, key: str, payload: bytes, ack_key: str, timeout: float) -> bool:
    """Put ``payload`` on ``key`` until an acknowledgement comes on ``ack_key`` (True) or ``timeout``."""

    got = threading.Event()
    sub = session.declare_subscriber(ack_key, callback(lambda s: got.set()))
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                    reliability=zenoh.Reliability.RELIABLE)
    try:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            pub.put(payload)
            if got.wait(0.1):
                return True
        return False
    finally:
        pub.undeclare()
        sub.undeclare()


def callback(fn):
    """A Zenoh subscriber handler that runs ``fn`` on the Zenoh thread itself (no Python thread of
    zenoh-python's own: that one is not a daemon and would keep a failed process from exiting)."""

    return zenoh.handlers.Callback(fn, indirect=False)


def watch_supervisor(session, on_gone):
    """Call ``on_gone()`` (on a Zenoh thread) when the run's supervisor's liveliness token goes: how a node
    started elsewhere (``--external``), with no parent process to die with, learns that the run is over."""
    def seen(sample):
        if sample.kind == zenoh.SampleKind.DELETE:
            on_gone()
    return session.liveliness().declare_subscriber(f"{ALIVE}/supervisor", seen)


def declare_alive(session, role: str):
    """This process's liveliness token (undeclared when the session closes or the process dies)."""
    return session.liveliness().declare_token(f"{ALIVE}/{role}")


def declare_identity(session, role: str):
    """Announce which Zenoh session speaks for ``role`` (``hil/node/<role>/<zid>``): the board obeys the command
    frames of the controller's session only (``ZenohBus.admit_only``)."""
    return session.liveliness().declare_token(f"{NODE}/{role}/{session.zid()}")


def identity_of(session, role: str, timeout: float = 5.0) -> str:
    """The zid of the session that announced ``role``; TimeoutError when none did within ``timeout``, ValueError
    when more than one did (two controllers on one run)."""
    end = time.monotonic() + timeout
    while True:
        zids = _token_leaves(session, f"{NODE}/{role}/*", 0.3)
        if len(zids) > 1:
            raise ValueError(f"{len(zids)} sessions announce themselves as the run's {role}: {', '.join(sorted(zids))}")
        if zids:
            return zids.pop()
        if time.monotonic() >= end:
            raise TimeoutError(f"no {role} announced its session on the bench within {timeout:g} s")
        time.sleep(0.05)


def identities(session, role: str, timeout: float = 0.3) -> set[str]:
    """The zids of the sessions announcing ``role`` now (``declare_identity``), without waiting for one."""
    return _token_leaves(session, f"{NODE}/{role}/*", timeout)


def announce_foreign(session, role: str, zid: str, timeout: float = 5.0) -> bool:
    """Tell the recorder that ``role`` is a foreign node's (session ``zid``): it expects no stream from it.
    True when the recorder acknowledged."""
    return deliver(session, f"{FOREIGN}/{role}", json.dumps({"session": zid}).encode(), f"{REC}/ack/foreign/{role}",
                   timeout)


def declare_service(session, name: str, port: int):
    """Announce a service of this process on ``port`` (undeclared with the session, as the alive token)."""
    return session.liveliness().declare_token(f"{SERVICE}/{name}/{int(port)}")


def service_port(session, name: str, timeout: float = 5.0) -> int:
    """The port a process announced for ``name``; TimeoutError when none is seen within ``timeout``."""
    end = time.monotonic() + timeout
    while True:
        ports = _token_leaves(session, f"{SERVICE}/{name}/*", 0.3)
        if ports:
            return min(int(p) for p in ports)
        if time.monotonic() >= end:
            raise TimeoutError(f"no {name} service announced on the bench within {timeout:g} s")
        time.sleep(0.05)


def _token_leaves(session, pattern: str, timeout: float) -> set[str]:
    """The last key chunks of the liveliness tokens matching ``pattern`` seen now."""
    return {str(rep.ok.key_expr).rsplit("/", 1)[-1]
            for rep in session.liveliness().get(pattern, timeout=timeout) if rep.ok is not None}


def present(session, timeout: float = 0.5) -> set[str]:
    """The roles whose liveliness tokens are seen now."""
    return _token_leaves(session, f"{ALIVE}/*", timeout)


def wait_for(session, roles, timeout: float, what: str = "") -> None:
    """Wait until every role in ``roles`` is present; TimeoutError naming the missing ones."""
    want = set(roles)
    end = time.monotonic() + timeout
    while True:
        have = present(session, 0.3)
        if want <= have:
            return
        if time.monotonic() >= end:
            raise TimeoutError(f"{what or 'waiting'}: no {', '.join(sorted(want - have))} process on the bench "
                               f"after {timeout:g} s")
        time.sleep(0.05)

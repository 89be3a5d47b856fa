"""A small Foxglove WebSocket client (the ``websockets`` package): what the tests and the benchmark connect
with to a live run, speaking the protocol as the Foxglove app does.

Text messages are JSON with an ``op`` (serverInfo, advertise, advertiseServices, parameterValues, status,
serviceCallFailure, ...); binary ones start with an opcode byte: from the server 1 message data (``u32``
subscription id, ``u64`` log time [ns], the message as the channel encodes it), 2 time, 3 a service call's
response (``u32`` service id, ``u32`` call id, ``u32`` length + the encoding, the payload); from the client 2 a
service call request (the same layout). ``decoder(topic)`` decodes a channel's messages with the schema the server
advertised: omgidl (packed CDR, ``recordings.schemas.parse_idl``) or jsonschema (JSON).
"""

from __future__ import annotations

import itertools
import json
import struct
import time

from websockets.sync.client import connect

from recordings.schemas import parse_idl

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")      # the SDK's, then the protocol's older name
_DATA = struct.Struct("<IQ")


class FoxgloveClient:
    """``FoxgloveClient("ws://127.0.0.1:8765")``: connected, with the server's ``info`` (serverInfo)."""

    def __init__(self, url: str, timeout: float = 30.0):
        end = time.monotonic() + timeout
        while True:
            try:
                self._conn = connect(url, subprotocols=list(SUBPROTOCOLS), max_size=None, open_timeout=5.0)
                self.ws = self._conn.__enter__()
                break
            except OSError:
                if time.monotonic() >= end:
                    raise
                time.sleep(0.2)
        self.channels: dict[str, dict] = {}
        self.services: dict[str, dict] = {}
        self.subscriptions: dict[int, str] = {}
        self.texts: list[dict] = []
        self._ids = itertools.count(1)
        self.info = self._next_text(timeout, "serverInfo")

    def close(self) -> None:
        self._conn.__exit__(None, None, None)

    def recv(self, timeout: float):
        """The next message: ('text', dict), ('data', topic, log_time_ns, payload), ('time', t_ns), or None
        after ``timeout``; advertisements are taken into ``channels`` on the way."""
        try:
            m = self.ws.recv(timeout=timeout)
        except TimeoutError:
            return None
        if isinstance(m, str):
            d = json.loads(m)
            if d.get("op") == "advertise":
                for c in d["channels"]:
                    self.channels[c["topic"]] = c
            elif d.get("op") == "advertiseServices":
                for sv in d["services"]:
                    self.services[sv["name"]] = sv
            self.texts.append(d)
            return "text", d
        if m[0] == 1:
            sid, t = _DATA.unpack_from(m, 1)
            return "data", self.subscriptions.get(sid), t, m[1 + _DATA.size:]
        if m[0] == 2:
            return "time", struct.unpack_from("<Q", m, 1)[0]
        if m[0] == 3:
            sid, cid, n = struct.unpack_from("<III", m, 1)
            return "service", sid, cid, m[13 + n:]
        return "binary", m[0], m[1:]

    def _next_text(self, timeout: float, op: str, **match) -> dict:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            got = self.recv(max(0.01, end - time.monotonic()))
            if got and got[0] == "text" and got[1].get("op") == op \
                    and all(got[1].get(k) == v for k, v in match.items()):
                return got[1]
        raise TimeoutError(f"no {op} from the server within {timeout:g} s")

    def wait_channels(self, topics, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while not set(topics) <= set(self.channels):
            if time.monotonic() >= end:
                raise TimeoutError(f"not advertised within {timeout:g} s: {sorted(set(topics) - set(self.channels))}")
            self.recv(0.1)

    def subscribe(self, topics) -> None:
        subs = []
        for topic in topics:
            sid = next(self._ids)
            self.subscriptions[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def decoder(self, topic: str):
        """payload -> dict, by the advertised schema of ``topic``."""
        c = self.channels[topic]
        if c["encoding"] == "cdr" and c.get("schemaEncoding") == "omgidl":
            layout = parse_idl(c["schema"], c["schemaName"])
            return layout.decode
        if c["encoding"] == "json":
            return json.loads
        raise ValueError(f"{topic}: no decoder for {c['encoding']} / {c.get('schemaEncoding')}")

    def get_parameters(self, names=(), timeout: float = 10.0) -> dict:
        rid = f"get-{next(self._ids)}"
        self.ws.send(json.dumps({"op": "getParameters", "parameterNames": list(names), "id": rid}))
        reply = self._next_text(timeout, "parameterValues", id=rid)
        return {p["name"]: p.get("value") for p in reply["parameters"]}

    def set_parameters(self, values: dict, timeout: float = 10.0) -> dict:
        """Set and return the values the server answers with (the applied or the unchanged ones)."""
        rid = f"set-{next(self._ids)}"
        params = [{"name": n, "value": v, **({"type": "float64"} if isinstance(v, float) else {})}
                  for n, v in values.items()]
        self.ws.send(json.dumps({"op": "setParameters", "parameters": params, "id": rid}))
        reply = self._next_text(timeout, "parameterValues", id=rid)
        return {p["name"]: p.get("value") for p in reply["parameters"]}

    def call_service(self, name: str, request: dict, timeout: float = 10.0) -> dict:
        """Call a service with a JSON request: its JSON response, or RuntimeError with the server's failure."""
        end = time.monotonic() + timeout
        while name not in self.services:
            if time.monotonic() >= end:
                raise TimeoutError(f"service {name!r} not advertised within {timeout:g} s")
            self.recv(0.1)
        sid, cid = self.services[name]["id"], next(self._ids)
        enc = b"json"
        self.ws.send(struct.pack("<BIII", 2, sid, cid, len(enc)) + enc + json.dumps(request).encode())
        while time.monotonic() < end:
            got = self.recv(max(0.01, end - time.monotonic()))
            if not got:
                continue
            if got[0] == "service" and got[1:3] == (sid, cid):
                return json.loads(got[3])
            if got[0] == "text" and got[1].get("op") == "serviceCallFailure" and got[1].get("callId") == cid:
                raise RuntimeError(got[1].get("message"))
        raise TimeoutError(f"service {name!r}: no response within {timeout:g} s")

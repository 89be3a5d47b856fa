"""A run's channels on the Foxglove WebSocket protocol (foxglove-sdk's server), decimated for a browser.

``LiveServer.take(topic, t_ns, payload)`` serves one record as recorded (the MCAP's message bytes: packed CDR
with its omgidl schema, or JSON with its jsonschema, the same schema names and texts as the recording,
``schema_of``). Packed channels (the 1 kHz signals) are decimated to ``rate_hz`` (50 Hz, the motion-control
step: one record per 20 ms slot of message time, the first of the slot); JSON channels (events, the summary,
the boom's scene at its own 50 Hz) pass whole; a channel no client subscribes to is not sent (``served``
counts what went to the clients). Nothing waits for a client: the SDK keeps at most ``backlog``
messages per client and drops the oldest of a client that lags; those drops are counted from the SDK's own
notices ("outbox for client ... full", at most one a second per client: a lower bound of the episodes, not of
the messages).

Steering: ``params`` (``ParamBridge``: the controller's live parameters) become Foxglove parameters; a set is
checked, sent on, and answered with the value the controller applied, or the unchanged value and an error
status naming the reason. ``services``: name -> (request schema, handler(dict) -> dict), e.g. the fault
service of realtime runs; a handler's ValueError is the call's failure with its message.
"""

from __future__ import annotations

import json
import logging
import threading
from collections import Counter

import foxglove
from foxglove import Capability, Parameter, ParameterType, StatusLevel

from recordings import channels as C
from recordings import schemas as S
from recordings.writer import EVENT_SCHEMA, _struct_name_for

RATE_HZ = 50.0                   # packed channels to the browser: the motion-control step of 20 ms
BACKLOG = 512                    # messages held per client (~1 s of every channel) before the oldest go
TIME_EVERY_NS = 50_000_000       # the server's time to the clients every 50 ms of message time
_LAG_NOTICE = "outbox for client"


def schema_of(topic: str, kind: str, *, fields=None, json_schema=None, schema_name: str | None = None):
    """(schema name, schema encoding, schema text, message encoding) of a channel, as
    ``recordings.writer.Recorder.channel`` writes it into the MCAP."""
    if kind == "packed":
        name = schema_name or _struct_name_for(topic)
        module = S.DEFAULT_MODULE
        if "::" in name:
            module, name = name.rsplit("::", 1)
        layout = S.PackedLayout(name, fields, module=module)
        return layout.schema_name, S.SCHEMA_ENCODING_OMGIDL, layout.idl, S.MESSAGE_ENCODING_CDR
    js = S.check_json_schema(json_schema)
    name = schema_name or js.get("title") or ("hil." + _struct_name_for(topic))
    return name, S.SCHEMA_ENCODING_JSONSCHEMA, S.json_encode(js).decode(), S.MESSAGE_ENCODING_JSON


def standard_schema(topic: str):
    """``schema_of`` a standard channel (recordings.channels), '/events' with the recorder's event schema."""
    spec = C.STANDARD[topic]
    if topic == C.EVENTS:
        return schema_of(topic, "json", json_schema=EVENT_SCHEMA)
    return schema_of(topic, spec.kind, fields=spec.fields, json_schema=spec.json_schema,
                     schema_name=spec.schema_name)


class _LagCounter(logging.Handler):
    """Counts the SDK's notices that a client's outbox was full (its oldest messages dropped)."""

    def __init__(self):
        super().__init__(logging.INFO)
        self.count = 0

    def emit(self, record) -> None:
        if _LAG_NOTICE in record.getMessage():
            self.count += 1


_lag = _LagCounter()


def _sdk_logging() -> None:
    """Route the SDK's log through Python logging once (its lag notices are counted; the rest is shown at
    WARNING and above)."""
    root = logging.getLogger()
    if _lag not in root.handlers:
        if not root.handlers:
            h = logging.StreamHandler()
            h.setLevel(logging.WARNING)
            root.addHandler(h)
        root.addHandler(_lag)
        root.setLevel(min(root.level or logging.INFO, logging.INFO))
        foxglove.set_log_level("INFO")


class LiveServer:
    """The Foxglove WebSocket server of a run or a replay (see the module doc). ``host``/``port``: where it
    listens (port 0: one the OS picks, ``port`` tells which)."""

    def __init__(self, host: str = "127.0.0.1", port: int = 8765, *, name: str = "dh-hil-bench",
                 rate_hz: float = RATE_HZ, params=None, services=None, backlog: int = BACKLOG):
        _sdk_logging()
        self.ctx = foxglove.Context()
        self.period_ns = int(round(1e9 / rate_hz))
        self.rate_hz = rate_hz
        self.params = params
        self.channels: dict[str, tuple[foxglove.Channel, bool]] = {}
        self._next: dict[str, int] = {}
        self.received: Counter = Counter()
        self.served: Counter = Counter()
        self.decimated: Counter = Counter()
        self.unwanted: Counter = Counter()               # records of channels no client subscribed to
        self.subscribers: Counter = Counter()
        self._time_next = 0
        self._lock = threading.Lock()
        caps = [Capability.Time]
        if params is not None:
            caps.append(Capability.Parameters)
        svc = [self._service(n, schema, fn) for n, (schema, fn) in (services or {}).items()]
        if svc:
            caps.append(Capability.Services)
        self.server = foxglove.start_server(name=name, host=host, port=port, capabilities=caps,
                                            server_listener=_Listener(self), supported_encodings=["json"],
                                            services=svc or None, context=self.ctx, message_backlog_size=backlog)
        self.host = host
        self.port = self.server.port
        self._lag0 = _lag.count

    # ------------------------------------------------------------------ channels
    def advertise(self, topic: str, schema_name: str, schema_encoding: str, schema_text: str,
                  message_encoding: str, decimate: bool | None = None) -> None:
        """A channel for clients (once per topic); ``decimate`` None: packed (cdr) channels are."""
        if topic in self.channels:
            return
        schema = foxglove.Schema(name=schema_name, encoding=schema_encoding, data=schema_text.encode())
        ch = foxglove.Channel(topic, schema=schema, message_encoding=message_encoding, context=self.ctx)
        self.channels[topic] = (ch, message_encoding == S.MESSAGE_ENCODING_CDR if decimate is None else decimate)

    def advertise_standard(self, topics=None) -> None:
        for topic in topics or C.STANDARD:
            self.advertise(topic, *standard_schema(topic))

    def take(self, topic: str, t_ns: int, payload: bytes) -> bool:
        """One record of ``topic`` at message time ``t_ns``: served unless decimated; True when served."""
        entry = self.channels.get(topic)
        if entry is None:
            return False
        self.received[topic] += 1
        ch, decimate = entry
        if decimate:
            nxt = self._next.get(topic)
            if nxt is not None and t_ns < nxt:
                self.decimated[topic] += 1
                return False
            self._next[topic] = (t_ns // self.period_ns + 1) * self.period_ns
        if not ch.has_sinks():                           # no client subscribed: nothing to send
            self.unwanted[topic] += 1
            return False
        ch.log(payload, log_time=int(t_ns))
        self.served[topic] += 1
        if t_ns >= self._time_next:
            self._time_next = t_ns + TIME_EVERY_NS
            self.server.broadcast_time(int(t_ns))
        return True

    def wanted(self, topic: str) -> bool:
        """Whether a client is subscribed to ``topic`` (what is not wanted is not built)."""
        entry = self.channels.get(topic)
        return entry is not None and entry[0].has_sinks()

    def status(self, message: str, error: bool = False) -> None:
        self.server.publish_status(message, StatusLevel.Error if error else StatusLevel.Info)

    def stats(self) -> dict:
        """What the server took, served (decimated), and the clients' lag (see the module doc)."""
        return {"address": f"{self.host}:{self.port}", "rate_hz": self.rate_hz,
                "received": dict(self.received), "served": dict(self.served),
                "decimated": dict(self.decimated), "unsubscribed": dict(self.unwanted),
                "subscriptions": dict(self.subscribers),
                "client_outbox_full_notices": _lag.count - self._lag0}

    def close(self) -> None:
        self.server.stop()

    # ------------------------------------------------------------------ parameters and services
    def _service(self, name: str, request_schema: dict, fn):
        def handler(req):
            try:
                body = json.loads(req.payload or b"{}")
            except ValueError as exc:
                raise ValueError(f"{name}: the request is not JSON: {exc}") from None
            return json.dumps(fn(body)).encode()

        js = foxglove.Schema(name=request_schema.get("title", name), encoding="jsonschema",
                             data=json.dumps(request_schema).encode())
        schema = foxglove.ServiceSchema(name=request_schema.get("title", name),
                                        request=foxglove.MessageSchema(encoding="json", schema=js))
        return foxglove.Service(name, schema=schema, handler=handler)

    def parameters(self, names=None) -> list[Parameter]:
        """The controller's live parameters; asked of it first if it has not answered yet (a client that asks
        before the node's own once-a-second refresh got through)."""
        if self.params is not None and not self.params.answered:
            self.params.refresh(self.params.timeout_s)
        values = self.params.values() if self.params is not None else {}
        kinds = self.params.kinds() if self.params is not None else {}
        return [_parameter(n, v, kinds.get(n)) for n, v in values.items() if not names or n in names]

    def set_parameters(self, parameters) -> list[Parameter]:
        out = []
        for p in parameters:
            name, value = p.name, p.get_value()
            ok, applied, reason = self.params.set(name, value)
            if not ok:
                self.status(f"parameter {name} = {value!r} refused: {reason}", error=True)
            out.append(_parameter(name, applied, self.params.kinds().get(name)))
        if out:
            self.server.publish_parameter_values(out)
        return out


def _parameter(name: str, value, kind: str | None) -> Parameter:
    if kind == "number" and isinstance(value, (int, float)) and not isinstance(value, bool):
        return Parameter(name, value=float(value), type=ParameterType.Float64)
    return Parameter(name, value=value)


class _Listener(foxglove.ServerListener):
    def __init__(self, live: LiveServer):
        self.live = live

    def on_subscribe(self, client, channel) -> None:
        self.live.subscribers[channel.topic] += 1

    def on_unsubscribe(self, client, channel) -> None:
        self.live.subscribers[channel.topic] -= 1

    def on_get_parameters(self, client, param_names, request_id=None):
        return self.live.parameters(param_names)

    def on_set_parameters(self, client, parameters, request_id=None):
        return self.live.set_parameters(parameters)

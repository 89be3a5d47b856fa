"""Where the bench bus's Zenoh sessions listen and connect (docs/bus.md, "Endpoints").

Every ``ZenohBus`` opens its own Zenoh session. Multicast scouting is always off (nothing leaves the machine
unless an endpoint says so). A peer does not forward between two other peers, so the topology is one
listening peer and the others connecting to it, normally as clients (routed through the listener), or with
``gossip`` as peers that then also connect to each other directly. ``lowlatency`` selects Zenoh's low-latency
unicast transport (opt-in: ~1/6 less CPU per sample, no QoS priorities; gossiping peers sometimes fail to link).

Resolution, for each setting the first that is given: the constructor argument
(``can.Bus(interface="zenoh", listen=..., connect=..., mode=...)``, ``--bus-kwargs`` of python-can's tools),
then the environment (``HIL_CAN_MODE``, ``HIL_CAN_LISTEN``, ``HIL_CAN_CONNECT``, ``HIL_CAN_GOSSIP``,
``HIL_CAN_LOWLATENCY``, ``HIL_ZENOH_CONFIG``), then the defaults:

* nothing given (mode ``auto``): listen as a peer on ``tcp/127.0.0.1:7447``; if that port is taken, connect
  to it as a client. So the first process on a machine (the plant) becomes the listener and every later one
  (controllers, recorder, ``python -m can.logger -i zenoh``) joins it with no configuration at all;
* ``listen`` only: a peer listening there; ``connect`` only: a client connecting there (mode ``auto``);
* ``mode="peer"`` / ``"client"`` force the mode; ``gossip=True`` makes connecting peers listen on
  ``tcp/127.0.0.1:0`` (or ``listen``) and discover the other peers through the one they connect to;
* a connecting session waits up to ``connect_timeout`` (``HIL_CAN_CONNECT_TIMEOUT``, default 10 s) for the
  listener, so processes may start in any order; it reconnects by itself when the listener restarts.

Endpoints are Zenoh locators (``tcp/HOST:PORT``, ``udp/...``, ``tls/...``); several are comma-separated in
strings. ``HIL_ZENOH_CONFIG`` (or ``zenoh_config=``) names a Zenoh JSON5 config file the settings above are
applied on top of (for TLS, interfaces, buffer sizes ...).
"""

from __future__ import annotations

import json
import os
import socket
from dataclasses import dataclass

import zenoh

DEFAULT_CHANNEL = "hil/can0"
DEFAULT_PORT = 7447
DEFAULT_ENDPOINT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
MODES = ("auto", "peer", "client")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free on ``host`` now (for tests and for a supervisor choosing a run's endpoint)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def endpoint(port: int, host: str = "127.0.0.1", proto: str = "tcp") -> str:
    return f"{proto}/{host}:{int(port)}"


def _endpoints(value) -> tuple[str, ...] | None:
    if value is None:
        return None
    if isinstance(value, str):
        return tuple(v.strip() for v in value.split(",") if v.strip())
    return tuple(str(v) for v in value)


def _flag(value, name: str) -> bool | None:
    if value is None or isinstance(value, bool):
        return value
    s = str(value).strip().lower()
    if s in ("1", "true", "yes", "on"):
        return True
    if s in ("0", "false", "no", "off", ""):
        return False
    raise ValueError(f"{name} must be true or false, got {value!r}")


@dataclass(frozen=True)
class Endpoints:
    """A resolved session plan: ``mode`` peer or client, where it listens and connects; ``fallback``: the
    client plan to use if listening fails (mode ``auto`` with nothing given)."""

    mode: str
    listen: tuple[str, ...]
    connect: tuple[str, ...]
    gossip: bool = False
    zenoh_config: str | None = None
    connect_timeout: float = 10.0
    lowlatency: bool = False
    fallback: "Endpoints | None" = None

    def describe(self) -> str:
        parts = [self.mode]
        if self.listen:
            parts.append("listen " + ",".join(self.listen))
        if self.connect:
            parts.append("connect " + ",".join(self.connect))
        if self.gossip:
            parts.append("gossip")
        if self.lowlatency:
            parts.append("low-latency transport")
        return ", ".join(parts)

    def zenoh(self):
        """The ``zenoh.Config`` of this plan."""

        cfg = zenoh.Config.from_file(self.zenoh_config) if self.zenoh_config else zenoh.Config()
        cfg.insert_json5("mode", json.dumps(self.mode))
        cfg.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        cfg.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        # wait for the listener when it is not up yet (processes start in any order), retry often, and
        # reconnect quickly when it comes back (a bench restarts its plant process)
        cfg.insert_json5("connect/timeout_ms", json.dumps(int(round(self.connect_timeout * 1000))))
        cfg.insert_json5("connect/retry", json.dumps({"period_init_ms": 50, "period_max_ms": 500,
                                                     "period_increase_factor": 1.5}))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        cfg.insert_json5("scouting/gossip/enabled", json.dumps(bool(self.gossip)))
        if self.lowlatency:
            # a sample is written to the link by the thread that puts it (no batching pipeline, no QoS
            # priorities): ~1/6 less CPU per round trip on loopback (benchmarks/zenoh_transport.py);
            # a peer without it still connects (the link falls back to the normal transport)
            cfg.insert_json5("transport/unicast/lowlatency", "true")
            cfg.insert_json5("transport/unicast/qos/enabled", "false")
        return cfg


def resolve(mode: str | None = None, listen=None, connect=None, gossip=None, zenoh_config: str | None = None,
            connect_timeout: float | None = None, env: dict | None = None, lowlatency=None) -> Endpoints:
    """The session plan from arguments, then ``HIL_CAN_*`` environment variables, then the defaults."""
    env = os.environ if env is None else env
    mode = (mode if mode is not None else env.get("HIL_CAN_MODE") or "auto").strip().lower()
    if mode not in MODES:
        raise ValueError(f"zenoh bus mode must be one of {', '.join(MODES)}; got {mode!r}")
    listen = _endpoints(listen if listen is not None else env.get("HIL_CAN_LISTEN"))
    connect = _endpoints(connect if connect is not None else env.get("HIL_CAN_CONNECT"))
    gossip = _flag(gossip if gossip is not None else env.get("HIL_CAN_GOSSIP"), "gossip") or False
    lowlatency = _flag(lowlatency if lowlatency is not None else env.get("HIL_CAN_LOWLATENCY"), "lowlatency") or False
    zenoh_config = zenoh_config if zenoh_config is not None else (env.get("HIL_ZENOH_CONFIG") or None)
    connect_timeout = float(connect_timeout if connect_timeout is not None else
                            env.get("HIL_CAN_CONNECT_TIMEOUT") or 10.0)
    if not connect_timeout >= 0.0:
        raise ValueError(f"connect_timeout must be >= 0 s, got {connect_timeout}")
    kw = {"gossip": gossip, "zenoh_config": zenoh_config, "connect_timeout": connect_timeout,
          "lowlatency": lowlatency}

    if mode == "client":
        if listen:
            raise ValueError("a zenoh client does not listen: give connect= only, or mode='peer'")
        return Endpoints("client", (), connect or (DEFAULT_ENDPOINT,), **kw)
    if gossip:
        # a gossiping peer must be reachable by the others it learns about
        return Endpoints("peer", listen or ("tcp/127.0.0.1:0",), connect or (), **kw)
    if mode == "peer":
        if not listen and not connect:
            listen = (DEFAULT_ENDPOINT,)
        return Endpoints("peer", listen or (), connect or (), **kw)
    # auto
    if listen and connect:
        return Endpoints("peer", listen, connect, **kw)
    if listen:
        return Endpoints("peer", listen, (), **kw)
    if connect:
        return Endpoints("client", (), connect, **kw)
    return Endpoints("peer", (DEFAULT_ENDPOINT,), (), fallback=Endpoints("client", (), (DEFAULT_ENDPOINT,), **kw),
                     **kw)


def open_session(plan: Endpoints):
    """Open the Zenoh session of ``plan``; returns (session, the plan actually used)."""

    try:
        return zenoh.open(plan.zenoh()), plan
    except zenoh.ZError as exc:
        if plan.fallback is None or "listener" not in str(exc).lower():
            raise
    return zenoh.open(plan.fallback.zenoh()), plan.fallback

"""A request over Zenoh answered by one acknowledgement carrying the request's id: how the live server asks the
plant to start a fault and the controller to set a live parameter (``hil.live.faults``, ``hil.live.steer``)."""

from __future__ import annotations

import itertools
import json
import threading

from hil.run import topics


class Requests:
    """Requests put on ``publisher``, answered on ``ack_key`` with a JSON object holding the request's "id"."""

    def __init__(self, session, publisher, ack_key: str):
        self._pub = publisher
        self._ids = itertools.count(1)
        self._waiting: dict[int, tuple[threading.Event, list]] = {}
        self._sub = session.declare_subscriber(ack_key, topics.callback(self._on_ack))

    def _on_ack(self, sample) -> None:
        try:
            ans = json.loads(sample.payload.to_bytes())
        except ValueError:
            return
        w = self._waiting.get(ans.get("id")) if isinstance(ans, dict) else None
        if w is not None:
            w[1].append(ans)
            w[0].set()

    def ask(self, request: dict, timeout_s: float) -> dict | None:
        """Put ``request`` with a new id; its answer, or None when none came within ``timeout_s``."""
        i = next(self._ids)
        got = threading.Event()
        self._waiting[i] = (got, [])
        try:
            self._pub.put(json.dumps({"id": i, **request}))
            if not got.wait(timeout_s):
                return None
            return self._waiting[i][1][0]
        finally:
            self._waiting.pop(i, None)

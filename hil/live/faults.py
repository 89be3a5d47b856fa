"""Faults started from a Foxglove client in a realtime run (the live server's ``fault`` service).

The request (JSON): ``{"fault": "KIND[:TARGET][,NAME=VALUE...]", "duration_s": D}`` (``hil faults``; the
``--fault`` form without its ``@AT-UNTIL``: the fault starts at the plant's next I/O period and lasts D s,
to the end of the run without D). Plant, board and sensor faults only (the plant process injects them,
``plant_rt.faults.FaultInjector``); bus and controller-timing faults act in the controller process and start
from the scenario only. The fault is checked before it is sent (``machine.faults.parse_cli``: kind, target,
parameters and their ranges); a bad one is the call's failure with the reason. Over Zenoh:

* ``hil/live/fault/start`` (JSON ``{"id", "fault", "duration_s"}``): the plant takes what has come once per
  I/O period, before the period's faults (``FaultPort.poll``), gives the fault the next index after the
  scenario's, and its start and end are ``fault_start`` / ``fault_end`` events of the recording as any fault's;
* ``hil/live/fault/ack`` (JSON ``{"id", "ok", "index", "at_s", "until_s", "reason"}``): the answer.
"""

from __future__ import annotations

import itertools
import json

import zenoh

from hil.live.request import Requests
from machine import faults as F

FAULT = "hil/live/fault"
START, ACK = FAULT + "/start", FAULT + "/ack"
PLANT_SIDE = ("plant", "board", "sensor")
REQUEST_SCHEMA = {
    "title": "hil.LiveFault", "type": "object",
    "description": "a plant, board or sensor fault started now (hil faults): KIND[:TARGET][,NAME=VALUE...]",
    "properties": {"fault": {"type": "string", "description": "e.g. valve_stuck_closed:lift.PA.3"},
                   "duration_s": {"type": "number", "minimum": 0, "description": "how long; none: to the end"}},
    "required": ["fault"],
}


def parse(text: str, at_s: float, duration_s: float | None, index: int = 0) -> F.Fault:
    """The fault of a request, starting at ``at_s``; FaultError (its reason) when it is not allowed."""
    if not isinstance(text, str) or not text.strip() or "@" in text:
        raise F.FaultError(f"fault {text!r}: KIND[:TARGET][,NAME=VALUE...] without @AT (it starts now), e.g. "
                           "valve_stuck_closed:lift.PA.3")
    if duration_s is not None and not (isinstance(duration_s, (int, float)) and duration_s > 0):
        raise F.FaultError(f"duration_s: a number > 0 [s], got {duration_s!r}")
    head, sep, rest = text.strip().partition(",")
    until = f"-{at_s + duration_s!r}" if duration_s is not None else ""
    f = F.parse_cli(f"{head}@{at_s!r}{until}{sep}{rest}", index, where=f"fault {text!r}")
    if f.where not in PLANT_SIDE:
        raise F.FaultError(f"fault {text!r}: a {f.where} fault starts from the scenario only; live: the plant, "
                           "board and sensor faults (hil faults)")
    return f


class FaultPort:
    """The plant process's side: ``poll(t)`` once per I/O period adds the faults that came to ``injector``."""

    def __init__(self, session, injector, first_index: int):
        self.injector = injector
        self._index = itertools.count(first_index)
        self.started: list[dict] = []
        self._sub = session.declare_subscriber(START, zenoh.handlers.FifoChannel(64))
        self._ack = session.declare_publisher(ACK, reliability=zenoh.Reliability.RELIABLE,
                                              congestion_control=zenoh.CongestionControl.BLOCK)

    def poll(self, t: float) -> None:
        while (s := self._sub.try_recv()) is not None:
            try:
                ask = json.loads(s.payload.to_bytes())
            except ValueError:
                continue
            ans = {"id": ask.get("id")}
            try:
                f = parse(ask.get("fault"), t, ask.get("duration_s"), next(self._index))
                self.injector.add(f)
            except F.FaultError as exc:
                ans.update(ok=False, reason=str(exc))
            else:
                row = {"index": f.index, "kind": f.kind, "target": f.target, "at_s": f.at_s, "until_s": f.until_s,
                       "params": dict(f.params)}
                self.started.append(row)
                ans.update(ok=True, reason="", **row)
            self._ack.put(json.dumps(ans))


class FaultService:
    """The live server's side: the ``fault`` service's handler (``start``), answered with the plant's ack."""

    def __init__(self, session, timeout_s: float = 2.0):
        self.timeout_s = timeout_s
        self._requests = Requests(session, session.declare_publisher(
            START, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK), ACK)
        self.started: list[dict] = []
        self.refused = 0

    def start(self, request: dict) -> dict:
        """The service call: the fault started (index, at_s, until_s), or ValueError with the reason."""
        text, duration = request.get("fault"), request.get("duration_s")
        try:
            parse(text, 0.0, duration)
        except F.FaultError as exc:
            self.refused += 1
            raise ValueError(str(exc)) from None
        ans = self._requests.ask({"fault": text, "duration_s": duration}, self.timeout_s)
        if ans is None:
            self.refused += 1
            raise ValueError(f"the plant did not answer within {self.timeout_s:g} s")
        if not ans.get("ok"):
            self.refused += 1
            raise ValueError(ans.get("reason") or "refused")
        self.started.append(ans)
        return ans

"""Steering a run from a Foxglove client: the controller's live parameters over Zenoh.

Keys (besides ``hil.run.topics``):

* ``hil/live/param/list``: the controller process's queryable; its reply (JSON) is name -> the parameter's
  declaration (``controllers.base.Param``: kind, lo, hi, lo_open, choices, unit, doc) and ``value``;
* ``hil/live/param/set`` (JSON ``{"id", "name", "value"}``): a change asked for; the controller process
  takes what has come once per I/O period, before the period's controller step (``ParamPort.poll(k)``), so a
  change acts from period k on (a controller with a slower step: from its next step at or after k);
* ``hil/live/param/ack`` (JSON ``{"id", "ok", "name", "old", "new", "reason", "period", "t_s"}``): the answer.

A change that is applied is an event of the recording: ``param_set`` on '/events' with its period, time, name,
old and new value, and a row of the controller's result (``param_changes``); ``hil rerun`` applies the
recorded changes at the same periods (``recorded_changes``). A refused one (unknown name, a value outside the
parameter's range) changes nothing and is answered with the reason.
"""

from __future__ import annotations

import dataclasses
import json
import threading

import zenoh

from controllers.base import ControllerError, Param
from hil.live.request import Requests
from hil.run import topics

PARAM = "hil/live/param"
LIST, SET, ACK = PARAM + "/list", PARAM + "/set", PARAM + "/ack"
EVENT = "param_set"


def declaration(p: Param, value) -> dict:
    d = dataclasses.asdict(p)
    d["choices"] = list(d["choices"])
    d["value"] = value
    return d


class ParamPort:
    """The controller process's side: ``poll(k)`` once per I/O period applies the changes that came
    (``controller.set_param``), records each (``publish_event(k, record)``) and answers."""

    def __init__(self, session, controller, publish_event, dt: float):
        self.ctl, self.publish_event, self.dt = controller, publish_event, dt
        self.changes: list[dict] = []
        self.refused = 0
        self._sub = session.declare_subscriber(SET, zenoh.handlers.FifoChannel(256))
        self._ack = session.declare_publisher(ACK, reliability=zenoh.Reliability.RELIABLE,
                                              congestion_control=zenoh.CongestionControl.BLOCK)
        self._list = session.declare_queryable(LIST, topics.callback(self._reply))
        self._lock = threading.Lock()

    def _declarations(self) -> dict:
        with self._lock:
            return {n: declaration(p, self.ctl.param_value(n)) for n, p in self.ctl.live_params.items()}

    def _reply(self, query) -> None:
        query.reply(LIST, json.dumps(self._declarations()))

    def poll(self, k: int) -> None:
        while (s := self._sub.try_recv()) is not None:
            try:
                ask = json.loads(s.payload.to_bytes())
                name, value = ask["name"], ask["value"]
            except (ValueError, KeyError, TypeError):
                continue
            ans = {"id": ask.get("id"), "name": name, "period": k, "t_s": k * self.dt}
            with self._lock:
                try:
                    old = self.ctl.param_value(name) if name in self.ctl.live_params else None
                    new = self.ctl.set_param(name, value)
                except ControllerError as exc:
                    self.refused += 1
                    ans.update(ok=False, reason=str(exc), old=None, new=None)
                else:
                    ans.update(ok=True, old=old, new=new, reason="")
            if ans["ok"]:
                ev = {"kind": EVENT, "t_s": k * self.dt, "period": k, "source": "controller", "name": name,
                      "old": ans["old"], "new": ans["new"]}
                self.changes.append(ev)
                self.publish_event(k, ev)
            self._ack.put(json.dumps(ans))

    def close(self) -> None:
        for x in (self._sub, self._ack, self._list):
            try:
                x.undeclare()
            except Exception:
                pass


class ParamBridge:
    """The live server's side: the controller's parameters (asked of ``hil/live/param/list``), a change checked
    here first (the declared range) and then by the controller, answered with what it applied."""

    def __init__(self, session, timeout_s: float = 2.0):
        self.session, self.timeout_s = session, timeout_s
        self._decl: dict[str, dict] = {}
        self._requests = Requests(session, session.declare_publisher(
            SET, reliability=zenoh.Reliability.RELIABLE, congestion_control=zenoh.CongestionControl.BLOCK), ACK)
        self.sets = self.refused = 0
        self.answered = False

    def refresh(self, timeout: float = 0.5) -> bool:
        """Ask the controller for its parameters; True when it answered."""
        for rep in self.session.get(LIST, timeout=timeout):
            if rep.ok is not None:
                try:
                    self._decl = json.loads(rep.ok.payload.to_bytes())
                except ValueError:
                    continue
                self.answered = True
                return True
        return False

    def kinds(self) -> dict[str, str]:
        return {n: d["kind"] for n, d in self._decl.items()}

    def values(self) -> dict:
        return {n: d["value"] for n, d in self._decl.items()}

    def set(self, name: str, value) -> tuple[bool, object, str]:
        """(applied, the value it has now, the reason of a refusal)."""
        if not self._decl:
            self.refresh()
        d = self._decl.get(name)
        if d is None:
            self.refused += 1
            return False, None, f"no live parameter {name!r}; the controller's: {', '.join(self._decl) or 'none'}"
        spec = {k: v for k, v in d.items() if k != "value"}
        spec["choices"] = tuple(spec.get("choices") or ())
        try:
            value = Param(**spec).check(value)
        except ValueError as exc:
            self.refused += 1
            return False, d["value"], f"{name}: {exc}"
        ans = self._requests.ask({"name": name, "value": value}, self.timeout_s)
        if ans is None:
            self.refused += 1
            return False, d["value"], f"{name}: the controller did not answer within {self.timeout_s:g} s"
        if not ans.get("ok"):
            self.refused += 1
            return False, d["value"], ans.get("reason", "refused")
        d["value"] = ans["new"]
        self.sets += 1
        return True, ans["new"], ""


def recorded_changes(events) -> dict[int, list[tuple[str, object]]]:
    """Period -> [(name, new value)] of a recording's ``param_set`` events (``Reader.events()``)."""
    out: dict[int, list] = {}
    for ev in events:
        if ev.get("kind") == EVENT:
            out.setdefault(int(ev["period"]), []).append((ev["name"], ev["new"]))
    return out

"""Bus faults in the manner of Linux netem, per CAN message: drop, burst loss, duplicate, corrupt, reorder, delay.

``CanFaultFilter`` sits where a node hands its frames to the bus (the board's output or the controller's; the
runner decides): ``process(msgs, now_s)`` returns what goes on the bus now, ``release(now_s)`` what held frames
are due when there is nothing new to send. A frame passes the active faults of its message in netem's order —
loss (``can_drop``, ``can_burst_loss``), ``can_duplicate``, ``can_corrupt``, ``can_reorder``, ``can_delay`` —
and, for several faults of one kind, in index order. Delayed frames keep their order (netem with a rate: a
frame never overtakes an earlier one of the same fault), so each is held within [delay - jitter, delay +
jitter] of its scheduled time; a frame is released by the first call at or after that time. Reorder holds a
frame until ``gap`` later frames of the same message have passed, or until the fault ends. Frames already
delayed when their fault ends are still delivered on time (they are on the wire).

Deterministic: every fault draws from its own generator (``machine.faults.fault_rng(seed, fault)``), so adding a
fault does not change what another one does. ``counts`` / ``stats()`` give per-fault figures for the summary;
``take_events()`` drains the start/end events.
"""

from __future__ import annotations

import bisect
import copy
from collections import Counter
from typing import Iterable

import can

from machine.faults import T_EPS, Fault, FaultEvent, Schedule, can_id, fault_rng

ORDER = ("can_drop", "can_burst_loss", "can_duplicate", "can_corrupt", "can_reorder", "can_delay")


class CanFaultFilter:
    """netem-like faults of the bus faults in ``faults`` (others are ignored), seeded by ``seed``."""

    def __init__(self, faults: Iterable[Fault], seed: int = 0):
        self.faults = sorted((f for f in faults if f.where == "bus"), key=lambda f: (ORDER.index(f.kind), f.index))
        self._schedule = Schedule(self.faults)
        self._rng = {f.index: fault_rng(seed, f) for f in self.faults}
        self._id = {f.index: can_id(f.target) for f in self.faults}
        self.counts: dict[int, Counter] = {f.index: Counter() for f in self.faults}
        self._order = {f.index: k for k, f in enumerate(self.faults)}
        self._active: list[Fault] = []
        self._burst: dict[int, list] = {}           # index -> [next burst start, burst end time, frames left]
        self._held: dict[int, list] = {}            # reorder: index -> [[msg, frames still to overtake it]]
        self._last_release: dict[int, float] = {}   # delay: latest release time given by each fault
        self._delayed: list[tuple[float, int, can.Message, int]] = []   # (release, seq, frame, stage)
        self._seq = 0
        self._events: list[FaultEvent] = []

    # ------------------------------------------------------------------ public
    def process(self, msgs: Iterable[can.Message], now_s: float) -> list[can.Message]:
        """The frames to put on the bus at ``now_s``: due delayed frames first, then what ``msgs`` become."""
        out = self._update(now_s)
        out += self._due(now_s)
        if not self._active:
            out.extend(msgs)
            return out
        for msg in msgs:
            out += self._pass(msg, now_s)
        return out

    def release(self, now_s: float) -> list[can.Message]:
        """Held frames due at ``now_s`` (nothing new to send)."""
        out = self._update(now_s)
        return out + self._due(now_s)

    @property
    def pending(self) -> int:
        """Frames held now (delayed or waiting to be overtaken)."""
        return len(self._delayed) + sum(len(h) for h in self._held.values())

    def stats(self) -> list[dict]:
        """Per fault: kind, target, index and its counts (frames seen, dropped, duplicated, ...)."""
        return [{"index": f.index, "kind": f.kind, "target": f.target, **self.counts[f.index]} for f in
                sorted(self.faults, key=lambda f: f.index)]

    def take_events(self) -> list[FaultEvent]:
        ev, self._events = self._events, []
        return ev

    # ------------------------------------------------------------------ faults
    def _update(self, now_s: float) -> list[can.Message]:
        """Start and end faults; frames a reorder fault still held go on when it ends."""
        started, ended = self._schedule.update(now_s)
        if not (started or ended):
            return []
        out: list[can.Message] = []
        for f in started:
            if f.kind == "can_burst_loss":
                self._burst[f.index] = [f.at_s, -1.0, 0]
            self._events.append(FaultEvent(f.kind, f.target, "start", now_s, dict(f.params), f.index))
        self._active = sorted(self._schedule.active, key=lambda f: self._order[f.index])
        for f in ended:
            for msg, _ in self._held.pop(f.index, []):
                out += self._pass(msg, now_s, after=self._order[f.index])
            self._events.append(FaultEvent(f.kind, f.target, "end", now_s, dict(self.counts[f.index]), f.index))
        return out

    def _due(self, now_s: float) -> list[can.Message]:
        """Delayed frames due now, through the faults after the one that delayed them."""
        if not self._delayed or self._delayed[0][0] > now_s + T_EPS:
            return []
        k = bisect.bisect_right(self._delayed, (now_s + T_EPS, float("inf")), key=lambda e: (e[0], e[1]))
        due, self._delayed = self._delayed[:k], self._delayed[k:]
        return [g for _, _, m, stage in due for g in self._pass(m, now_s, after=stage)]

    def _pass(self, msg: can.Message, now_s: float, after: int = -1) -> list[can.Message]:
        """``msg`` through the active faults of its id (those ordered after ``after``)."""
        frames = [msg]
        for f in self._active:
            if self._order[f.index] <= after:
                continue
            ident = self._id[f.index]
            if ident is not None and ident != msg.arbitration_id:
                continue
            frames = [g for m in frames for g in self._apply(f, m, now_s)]
            if not frames:
                break
        return frames

    def _apply(self, f: Fault, msg: can.Message, now_s: float) -> list[can.Message]:
        p, c, rng = f.params, self.counts[f.index], self._rng[f.index]
        c["frames"] += 1
        k = f.kind
        if k == "can_drop":
            if rng.random() < p["probability"]:
                c["dropped"] += 1
                return []
            return [msg]
        if k == "can_burst_loss":
            return self._burst_loss(f, msg, now_s)
        if k == "can_duplicate":
            if rng.random() < p["probability"]:
                c["duplicated"] += 1
                return [msg, copy.copy(msg)]
            return [msg]
        if k == "can_corrupt":
            if len(msg.data) and rng.random() < p["probability"]:
                data = bytearray(msg.data)
                for pos in rng.choice(len(data), size=min(p["bytes"], len(data)), replace=False):
                    data[pos] ^= 1 << int(rng.integers(8))
                bad = copy.copy(msg)
                bad.data = data
                c["corrupted"] += 1
                return [bad]
            return [msg]
        if k == "can_reorder":
            return self._reorder(f, msg, rng)
        return self._delay(f, msg, now_s, rng)

    def _burst_loss(self, f: Fault, msg: can.Message, now_s: float) -> list[can.Message]:
        st, p, c = self._burst[f.index], f.params, self.counts[f.index]
        if now_s >= st[0] - T_EPS:                           # a burst has started (the latest one due)
            every = p["every_s"]
            start = st[0] + (every * int((now_s + T_EPS - st[0]) // every) if every > 0.0 else 0.0)
            st[1] = start + p["burst_s"] if p.get("burst_s") else -1.0
            st[2] = p.get("frames") or 0
            st[0] = start + every if every > 0.0 else float("inf")
            c["bursts"] += 1
        if st[2] > 0 or now_s < st[1] - T_EPS:
            st[2] = max(0, st[2] - 1)
            c["dropped"] += 1
            return []
        return [msg]

    def _reorder(self, f: Fault, msg: can.Message, rng) -> list[can.Message]:
        held = self._held.setdefault(f.index, [])
        out: list[can.Message] = []
        if rng.random() < f.params["probability"]:
            held.append([msg, f.params["gap"]])
            self.counts[f.index]["reordered"] += 1
        else:
            out.append(msg)
        keep = []
        for entry in held:
            if entry[0] is msg:
                keep.append(entry)
                continue
            if entry[0].arbitration_id == msg.arbitration_id:
                entry[1] -= 1
            (out.append(entry[0]) if entry[1] <= 0 else keep.append(entry))
        self._held[f.index] = keep
        return out

    def _delay(self, f: Fault, msg: can.Message, now_s: float, rng) -> list[can.Message]:
        p = f.params
        d = p["delay_ms"] * 1e-3
        if p["jitter_ms"] > 0.0:
            d += float(rng.uniform(-p["jitter_ms"], p["jitter_ms"])) * 1e-3
        t = max(now_s + d, self._last_release.get(f.index, -float("inf")))
        self._last_release[f.index] = t
        self.counts[f.index]["delayed"] += 1
        bisect.insort_right(self._delayed, (t, self._seq, msg, self._order[f.index]), key=lambda e: (e[0], e[1]))
        self._seq += 1
        return []

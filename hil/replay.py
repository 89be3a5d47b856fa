"""``hil replay RUN.mcap``: republish a recorded session on Zenoh and the virtual CAN bus, paced by the clock.

* ``ZenohPublisher``: ``publish(batch)`` for a ``recordings.replay.Player``: '/can/raw' frames go out on a
  ``ZenohBus`` as CAN frames (the recorded id, flags and payload; consecutive frames of one log time and publish
  time in one ``send_batch``, stamped with the recorded publish time); every other topic on ``hil/rec/<topic>``
  as ``<q publish_time_ns`` + the recorded payload (``hil.run.topics``), which is what ``hil.run.recorder``
  records (a recorder for a replay takes the bus itself: ``record_can = "bus"`` in its run.json, or a realtime
  one; a lockstep run's recorder gets the CAN frames from the plant and the controller instead).
  ``rebase=True`` stamps both with the time of sending instead.
* ``main``: the command (``hil replay -h``); terminal controls in ``hil.replay_tty``.
"""

from __future__ import annotations

import math
import os
import re
import signal
import sys
import threading
import time
from collections import Counter
from typing import Iterable

import can
import zenoh

from hil import replay_tty
from hil.live.address import DEFAULT_LIVE, parse_address
from hil.live.node import serve_recording
from hil.run.topics import pack, rec_key
from machine.params import ParameterError
from recordings.reader import Reader, RecordingError
from recordings.replay import CAN_RAW, CanFrames, FileSource, Player, select_topics


class ZenohPublisher:
    """``publish(batch)`` for a ``Player``: frames on ``bus`` (a ``ZenohBus``; its ``clock`` is replaced by
    the recorded stamps), the rest on ``hil/rec/<topic>`` of the bus's session (reliable, congestion control
    BLOCK and priority as ``hil.run.topics.RecordingLink``; ``express`` by default: no batching delay)."""

    def __init__(self, bus, *, rebase: bool = False, can_layout=None, express: bool = True):
        self.bus, self.session, self.rebase = bus, bus.session, bool(rebase)
        self._express = bool(express)
        self._z = zenoh
        self._stamp = 0.0
        bus.clock = time.time if self.rebase else (lambda: self._stamp)
        self._frames = CanFrames(can_layout)
        self._pubs: dict = {}
        self.counts: Counter = Counter()
        self.frames = 0
        self._last = 0.0

    def _pub(self, topic: str):
        pub = self._pubs.get(topic)
        if pub is None:
            z = self._z
            pub = self._pubs[topic] = self.session.declare_publisher(
                rec_key(topic), congestion_control=z.CongestionControl.BLOCK, reliability=z.Reliability.RELIABLE,
                priority=z.Priority.REAL_TIME, express=self._express)
        return pub

    def wait_for_subscribers(self, topics: Iterable[str], timeout: float) -> list[str]:
        """Declare the topics' publishers and wait up to ``timeout`` s until each has a subscriber; returns
        the topics that still have none."""
        topics = list(topics)
        end = time.monotonic() + timeout
        while True:
            missing = [t for t in topics if not (self.bus.peers_present() if t == CAN_RAW
                                                 else self._pub(t).matching_status.matching)]
            if not missing or time.monotonic() >= end:
                return missing
            time.sleep(0.01)

    def __call__(self, batch: list) -> None:
        i, n = 0, len(batch)
        while i < n:
            m = batch[i]
            if m.topic == CAN_RAW:
                j = i + 1
                while j < n and batch[j].topic == CAN_RAW and batch[j].publish_time_ns == m.publish_time_ns:
                    j += 1
                self._stamp = m.publish_time_ns / 1e9
                self.bus.send_batch([self._frames.message(x.data) for x in batch[i:j]])
                self.frames += j - i
                self.counts[CAN_RAW] += j - i
                i = j
            else:
                self._pub(m.topic).put(pack(time.time_ns() if self.rebase else m.publish_time_ns, m.data))
                self.counts[m.topic] += 1
                i += 1
        self._last = time.monotonic()

    def close(self, linger_s: float = 0.5) -> None:
        """Wait ``linger_s`` after the last message (a session closed right after a burst can lose its tail),
        then undeclare the publishers (the bus stays open)."""
        wait = linger_s - (time.monotonic() - self._last)
        if self._last and wait > 0:
            time.sleep(wait)
        for pub in self._pubs.values():
            try:
                pub.undeclare()
            except Exception:
                pass
        self._pubs.clear()


# ---------------------------------------------------------------------- the command
def arguments(ap) -> None:
    ap.description = ("Republish a recorded session on Zenoh (hil/rec/<topic>) and the virtual CAN bus, paced "
                      "by the clock. Keys on a terminal: space pause/resume, s step, left/right or -/+ seek 5 s, "
                      "q quit; otherwise commands by lines on stdin: pause, resume, step, seek T, seek +D, "
                      "rate R, status, quit.")
    ap.add_argument("path", metavar="RUN.mcap")
    ap.add_argument("--rate", type=float, default=1.0, help="playback speed (default 1)")
    ap.add_argument("--start", type=float, metavar="S", help="start S s after the recording's first message")
    ap.add_argument("--end", type=float, metavar="E", help="stop at E s after the recording's first message")
    ap.add_argument("--topics", metavar="REGEX", help="replay only topics matching (whole name, e.g. '/can/.*')")
    ap.add_argument("--exclude", metavar="REGEX", help="leave out topics matching")
    ap.add_argument("--loop", action="store_true", help="start again at the end")
    ap.add_argument("--paused", action="store_true", help="start paused")
    ap.add_argument("--rebase", action="store_true", help="stamp publish times (and frame timestamps) with now")
    ap.add_argument("--wait", type=float, default=0.0, metavar="S",
                    help="wait up to S s for a subscriber on every replayed topic before starting (default 0)")
    ap.add_argument("--channel", default=None, help="CAN bus key expression (default hil/can0)")
    ap.add_argument("--mode", choices=("auto", "peer", "client"), help="Zenoh mode (hil.can.config)")
    ap.add_argument("--listen", metavar="ENDPOINTS", help="Zenoh endpoints to listen on")
    ap.add_argument("--connect", metavar="ENDPOINTS", help="Zenoh endpoints to connect to")
    ap.add_argument("--live", nargs="?", const=DEFAULT_LIVE, metavar="HOST:PORT",
                    help="also serve the replay to Foxglove (WebSocket, default 127.0.0.1:8765; docs/live.md)")
    ap.add_argument("-q", "--quiet", action="store_true", help="no status line")


def command(a) -> int:
    """``hil replay RUN.mcap [options]``: 0 done, 1 a failure while replaying; a bad argument or file is a
    ``ParameterError`` (exit 2 at the front door)."""
    for name in ("start", "end", "wait"):
        v = getattr(a, name)
        if v is not None and not (math.isfinite(v) and v >= 0):
            raise ParameterError(f"--{name} must be >= 0 s, got {v:g}")
    if not (math.isfinite(a.rate) and a.rate > 0):
        raise ParameterError(f"--rate must be > 0, got {a.rate:g}")
    if a.start is not None and a.end is not None and a.start > a.end:
        raise ParameterError(f"--start {a.start:g} s is after --end {a.end:g} s")
    for name in ("topics", "exclude"):
        pat = getattr(a, name)
        if pat is not None:
            try:
                re.compile(pat)
            except re.error as exc:
                raise ParameterError(f"bad --{name} regex {pat!r}: {exc}") from None
    if a.live is not None:
        parse_address(a.live)
    if not os.path.exists(a.path):
        raise ParameterError(f"no such file: {a.path}")
    try:
        reader = Reader(a.path, warn=False)
    except (OSError, RecordingError) as exc:
        raise ParameterError(f"cannot read {a.path}: {exc}") from None
    try:
        return _replay(a, reader)
    finally:
        reader.close()


def _replay(a, reader: Reader) -> int:
    sel = select_topics(reader, a.topics, a.exclude)
    counts = {t: reader.channels[t].message_count for t in sel}
    if not sel or not sum(counts.values()):
        given = "".join(f" --{k} {v!r}" for k, v in (("topics", a.topics), ("exclude", a.exclude)) if v)
        raise ParameterError(f"no messages to replay{' with' + given if given else ''}; the recording's topics: "
                             f"{', '.join(sorted(reader.channels)) or '(none)'}")
    origin, last = reader.start_ns, reader.end_ns
    duration = (last - origin) / 1e9
    if a.start is not None and a.start > duration:
        raise ParameterError(f"--start {a.start:g} s is past the end of the recording ({duration:.3f} s)")
    can_layout = None
    if CAN_RAW in sel:
        can_layout = reader.channels[CAN_RAW].layout
        if can_layout is None:
            raise ParameterError(f"{a.path}: '/can/raw' has no packed schema")
        try:
            CanFrames(can_layout)
        except ValueError as exc:
            raise ParameterError(f"{a.path}: {exc}") from None
    start_ns = origin + int(round(a.start * 1e9)) if a.start is not None else None
    end_ns = min(origin + int(round(a.end * 1e9)), last + 1) if a.end is not None else last + 1
    total_s = min(duration, a.end) if a.end is not None else duration

    try:
        bus = can.Bus(interface="zenoh", channel=a.channel, mode=a.mode, listen=a.listen, connect=a.connect)
    except (can.CanError, ValueError) as exc:
        print(f"hil replay: cannot open the bus: {exc}", file=sys.stderr)
        return 1
    out = sys.stdout
    source = FileSource(reader, sel)
    pub = ZenohPublisher(bus, rebase=a.rebase, can_layout=can_layout)
    live, publish = None, pub
    if a.live is not None:
        live, serve = serve_recording(reader, a.live)

        def publish_and_serve(batch):
            pub(batch)
            serve(batch)

        publish = publish_and_serve

        print(f"hil replay: live on ws://{live.host}:{live.port} (Foxglove WebSocket; docs/live.md)", file=out,
              flush=True)
    player = Player(source, publish, origin_ns=origin, start_ns=start_ns, end_ns=end_ns, rate=a.rate, loop=a.loop,
                    paused=a.paused)
    # the handler runs on the main thread, which may hold the player's or an Event's lock just then (a quit taken
    # there waited for ever on that lock): quit from a thread of its own, which takes them once the main thread
    # lets go
    old_term = signal.signal(signal.SIGTERM, lambda *_: threading.Thread(target=player.quit, daemon=True).start())
    try:
        if reader.truncated:
            print(f"hil replay: {reader.note}", file=sys.stderr)
        if not a.quiet:
            print(f"hil replay {a.path}: {len(sel)} topics, {sum(counts.values())} messages, {duration:.3f} s "
                  f"({reader.epoch or '?'} epoch); {bus.channel_info}; rate {a.rate:g}x"
                  + (", paused" if a.paused else "") + (", loop" if a.loop else ""), file=out, flush=True)
        if a.wait > 0:
            missing = pub.wait_for_subscribers(sel, a.wait)
            if missing and not a.quiet:
                print(f"hil replay: no subscriber after {a.wait:g} s for {', '.join(missing)}; starting anyway",
                      file=sys.stderr)
        t_wall = time.monotonic()
        with replay_tty.controls(player, total_s=total_s, quiet=a.quiet):
            st = player.run()
        wall = time.monotonic() - t_wall
    except KeyboardInterrupt:
        print("\nhil replay: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        print(f"hil replay: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 1
    finally:
        signal.signal(signal.SIGTERM, old_term)
        source.close()
        if live is not None:
            live.close()
        try:
            pub.close()
        finally:
            bus.shutdown()
    if not a.quiet:
        print(f"replayed {st.published} messages ({pub.frames} CAN frames) in {wall:.2f} s"
              + (f", {st.loops} loops" if st.loops else ""), file=out)
    return 0

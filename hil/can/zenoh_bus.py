"""A python-can interface carried over Eclipse Zenoh: ``can.Bus(interface="zenoh", channel="hil/can0")``.

Registered by the entry point ``[project.entry-points."can.interface"] zenoh = "hil.can.zenoh_bus:ZenohBus"``,
so python-can's tools work on the bench bus from any process::

    python -m can.logger -i zenoh -c hil/can0 -f run.blf
    python -m can.viewer -i zenoh -c hil/can0
    python -m can.player -i zenoh -c hil/can0 run.blf
    # elsewhere than the defaults:  --bus-kwargs connect=tcp/192.168.1.10:7447

A channel is a Zenoh key expression; every node of a channel sees every frame the others send (a bus), not
its own ones (``receive_own_messages=True`` to get them back, as with SocketCAN's loopback). Frames are CAN FD
(up to 64 bytes, ``dlc`` is the byte length; payloads are zero-padded to the next valid CAN FD length) or
classic CAN (up to 8 bytes). Every frame carries the sender's wall-clock time of sending (``time.time()``,
python-can's timestamp convention); ``timestamps="receiver"`` stamps at reception instead. Where the
endpoints are: ``hil.can.config`` (defaults: loopback, multicast scouting off).

Transport: all frames of a bus go through one Zenoh publisher (reliable, congestion control BLOCK unless
``congestion="drop"``, one priority), so they arrive complete and in the order sent. A Zenoh sample holds one
or more frames (``send_batch`` puts a whole I/O period's frames in one sample). Sample layout (little-endian)::

    u8 version (1), then per frame: u8 flags, u8 length, u32 arbitration id, f64 timestamp [s], length bytes
    flags: 1 extended id, 2 FD, 4 bit rate switch, 8 error state indicator, 16 remote, 32 error frame

Samples that do not parse are counted (``statistics().malformed``) and dropped. Every sample carries its
publisher's Zenoh source information (the publisher's global id, whose ``zid`` is the sending session, and a
sequence number counting the samples it sent); ``admit_only(ids, zid)`` makes the bus take the frames of those
arbitration ids from that session only, in sequence: the others (another session's, a sample without source
information, a replayed or duplicated one) are set aside on ``take_foreign()`` with their sender;
``admit_first(ids, claims)`` does the same for the first session whose sample carries a frame ``claims``
accepts (trust on first use: how a node that speaks CAN only claims the controller's role with its first
heartbeat). ``statistics()`` gives frames
and bytes per second and the load the frames would make on a real CAN FD bus (``hil.can.stats``).

Close buses (``shutdown()``, a ``with`` block, python-can's tools do it): the session is closed there; any
bus still open at interpreter exit is shut down by an ``atexit`` hook.

Receiving: samples wait in a Zenoh FIFO (no Python runs on Zenoh's threads) and are parsed by the thread that
reads (``hil.can.fifo``) into ``RxFrame`` records (a named tuple with ``can.Message``'s attribute names), which
python-can's ``recv`` and ``recv_batch`` turn into ``can.Message``s and the I/O loops take as they are
(``recv_frames``); a blocked ``recv`` waits inside Zenoh with the GIL released and is woken by the next
sample, at its timeout (to ~10 ms; shorter ones poll) or by ``shutdown``. With ``congestion="drop"`` the FIFO
keeps the newest samples. Sending: ``send_fd`` puts (id, data) pairs in a sample without building messages.
"""

from __future__ import annotations

import atexit
import collections
import logging
import struct
import threading
import time
import weakref
from typing import Iterable, NamedTuple

import can
import zenoh
from can.bus import CanProtocol
from can.util import dlc2len, len2dlc

from hil.can import config as _config
from hil.can.fifo import SampleFifo
from hil.can.stats import DATA_BITRATE, NOMINAL_BITRATE, BusStatistics, StatisticsCounter

log = logging.getLogger(__name__)

VERSION = 1
_REC = struct.Struct("<BBId")
F_EXT, F_FD, F_BRS, F_ESI, F_RTR, F_ERR = 1, 2, 4, 8, 16, 32
_FLAG_BITS = tuple((bool(f & F_EXT), bool(f & F_FD), bool(f & F_BRS), bool(f & F_RTR), bool(f & F_ERR),
                    bool(f & F_ESI)) for f in range(64))     # flags -> (ext, fd, brs, rtr, err, esi): RxFrame's order
_FD_OK = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
_PRIORITIES = ("real_time", "interactive_high", "interactive_low", "data_high", "data", "data_low", "background")
_HEADER = bytes((VERSION,))          # a sample's first byte
_WAKE = _HEADER                      # a sample of no frames: wakes a blocked reader (hil.can.fifo), nothing else
_FIFO_SAMPLES = 4096                 # samples (periods) Zenoh holds for a reader; full: the link waits (block)
_CONGESTION = {"block": lambda z: z.CongestionControl.BLOCK, "drop": lambda z: z.CongestionControl.DROP}
_open_buses: "weakref.WeakSet[ZenohBus]" = weakref.WeakSet()


class RxFrame(NamedTuple):
    """A received frame as the I/O loops read it (``recv_frames``): ``can.Message``'s attribute names, so the
    codec, the board and ``pack_frame`` take either; ``data`` is bytes."""

    arbitration_id: int
    data: bytes
    is_extended_id: bool
    is_fd: bool
    bitrate_switch: bool
    is_remote_frame: bool
    is_error_frame: bool
    error_state_indicator: bool
    dlc: int
    timestamp: float


_new_tuple = tuple.__new__


def fd_length(n: int) -> int:
    """The CAN FD frame length a payload of ``n`` bytes is padded to."""
    if not 0 <= n <= 64:
        raise ValueError(f"a CAN FD frame holds at most 64 bytes, got {n}")
    return dlc2len(len2dlc(n))


def pack_frame(msg: can.Message, timestamp: float) -> bytes:
    """One frame record of the sample layout (without the version byte)."""
    data = bytes(msg.data) if msg.data is not None else b""
    flags = (F_EXT if msg.is_extended_id else 0) | (F_RTR if msg.is_remote_frame else 0) | \
        (F_ERR if msg.is_error_frame else 0)
    if msg.is_fd:
        flags |= F_FD | (F_BRS if msg.bitrate_switch else 0) | (F_ESI if msg.error_state_indicator else 0)
        n = len(data)
        if n not in _FD_OK:
            m = fd_length(n)
            data += bytes(m - n)
    elif len(data) > 8:
        raise ValueError(f"a classic CAN frame holds at most 8 bytes, got {len(data)} (set is_fd=True)")
    aid = int(msg.arbitration_id)
    if not 0 <= aid < (1 << 29 if msg.is_extended_id else 1 << 11):
        raise ValueError(f"arbitration id 0x{aid:X} out of range for a "
                         f"{'29' if msg.is_extended_id else '11'}-bit identifier")
    if msg.is_remote_frame:
        return _REC.pack(flags, int(msg.dlc), aid, timestamp)
    return _REC.pack(flags, len(data), aid, timestamp) + data


_CLASSIC_OK = frozenset(range(9))
# flags -> (lengths allowed, identifiers below, remote) for the known flags, None for the others
_RULES = tuple(None if f & ~(F_EXT | F_FD | F_BRS | F_ESI | F_RTR | F_ERR) else
               (_FD_OK if f & F_FD else _CLASSIC_OK, 1 << 29 if f & F_EXT else 1 << 11, bool(f & F_RTR))
               for f in range(256))


def unpack_frames(payload: bytes) -> list[tuple[int, int, int, float, bytes]]:
    """Records of a sample: (flags, length, id, timestamp, data). Raises ValueError if it does not parse."""
    if not payload or payload[0] != VERSION:
        raise ValueError("not a bench CAN sample (version byte)")
    out = []
    pos, end = 1, len(payload)
    size, unpack, rules = _REC.size, _REC.unpack_from, _RULES
    while pos < end:
        if end - pos < size:
            raise ValueError("truncated frame header")
        flags, n, aid, _ = rec = unpack(payload, pos)
        pos += size
        rule = rules[flags]
        if rule is None:
            raise ValueError("unknown flags")
        lengths, id_end, remote = rule
        if n not in lengths:
            raise ValueError(f"invalid CAN FD length {n}" if flags & F_FD else f"classic frame of {n} bytes")
        if aid >= id_end:
            raise ValueError("identifier out of range")
        if remote:
            out.append(rec + (b"",))
        elif end - pos < n:
            raise ValueError("truncated frame data")
        else:
            out.append(rec + (payload[pos:pos + n],))
            pos += n
    return out


class ZenohBus(can.BusABC):
    """A CAN (FD) bus on a Zenoh key expression. See the module docstring; endpoint arguments: ``hil.can.config``.

    :param channel: the key expression of the bus (default ``hil/can0``)
    :param mode, listen, connect, gossip, zenoh_config, connect_timeout: where the session listens and
        connects, and how long it waits for the listener (``hil.can.config``)
    :param receive_own_messages: also receive the frames this bus sends
    :param fd: the bus is CAN FD (default); with ``fd=False`` sending an FD frame is an error
    :param bitrate, data_bitrate: the nominal CAN FD rates the load statistics are computed for
    :param express: send every sample at once instead of letting Zenoh batch them (lower latency)
    :param priority: Zenoh priority of all frames (``real_time`` ... ``background``)
    :param timestamps: ``sender`` (the sender's clock at sending) or ``receiver`` (this clock at reception)
    :param queue_size: received frames held until read; more are dropped and counted as overruns
    :param linger_s: at shutdown, wait up to this long after the last send so that it leaves the machine
    :param congestion: ``block`` (default: a slow receiver slows the sender, nothing is lost) or ``drop`` (a
        congested link loses frames: a real-time sender never waits for a slow node, e.g. a recorder)
    :param clock: the sender's clock stamped on every frame (default ``time.time``; a lockstep node passes
        its simulated time so that a rerun sends bit-identical frames)
    """

    def __init__(self, channel: str | None = None, can_filters=None, *, mode: str | None = None, listen=None,
                 connect=None, gossip=None, zenoh_config: str | None = None, connect_timeout: float | None = None,
                 receive_own_messages: bool = False,
                 fd: bool = True, bitrate: float | None = None, data_bitrate: float | None = None,
                 express: bool = True, priority: str = "real_time", timestamps: str = "sender",
                 queue_size: int = 100_000, linger_s: float = 0.05, clock=None, congestion: str = "block",
                 lowlatency=None, **kwargs):
        ignored = set(kwargs) - {"single_handle", "timing", "app_name", "serial", "poll_interval"}
        if ignored:
            log.warning("ZenohBus ignores the unknown argument(s) %s", ", ".join(sorted(ignored)))
        key = str(channel) if channel not in (None, "") else _config.DEFAULT_CHANNEL
        if any(c in key for c in "*$?#"):
            raise can.CanInitializationError(f"channel {key!r}: a bus is one key expression, without wildcards")
        try:
            zenoh.KeyExpr(key)
        except Exception as exc:
            raise can.CanInitializationError(f"channel {key!r} is not a Zenoh key expression: {exc}") from exc
        if congestion not in _CONGESTION:
            raise ValueError(f"congestion must be 'block' or 'drop', got {congestion!r}")
        if timestamps not in ("sender", "receiver"):
            raise ValueError(f"timestamps must be 'sender' or 'receiver', got {timestamps!r}")
        prio = str(priority).lower()
        if prio not in _PRIORITIES:
            raise ValueError(f"priority must be one of {', '.join(_PRIORITIES)}; got {priority!r}")
        try:
            plan = _config.resolve(mode, listen, connect, gossip, zenoh_config, connect_timeout, lowlatency=lowlatency)
            self._session, self.endpoints = _config.open_session(plan)
        except (ValueError, zenoh.ZError) as exc:
            raise can.CanInitializationError(f"zenoh bus {key!r}: {exc}") from exc

        self.channel = key
        self.channel_info = f"Zenoh bus '{key}' ({self.endpoints.describe()})"
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._fd = bool(fd)
        self._receiver_time = timestamps == "receiver"
        self._own = bool(receive_own_messages)
        self._linger = float(linger_s)
        self.clock = clock if clock is not None else time.time
        self._last_tx = 0.0
        self._frames: collections.deque = collections.deque()
        self._queue_size = int(queue_size)
        self._rx_lock = threading.Lock()
        self.tap = None            # callable(sample bytes, send time): every sample this bus sends (a recorder link)
        self._stats = StatisticsCounter(float(bitrate or NOMINAL_BITRATE), float(data_bitrate or DATA_BITRATE))
        self._send_lock = threading.Lock()
        self._closed = False
        self._sn = 0
        self._guard_ids: frozenset | None = None
        self._guard_zid: str | None = ""
        self._guard_sn = -1
        self._claims = None
        self.foreign: collections.deque = collections.deque(maxlen=100_000)
        where = zenoh.Locality.ANY if self._own else zenoh.Locality.REMOTE
        try:
            self._pub = self._session.declare_publisher(
                key, congestion_control=_CONGESTION[congestion](zenoh), priority=getattr(zenoh.Priority, prio.upper()),
                express=bool(express), reliability=zenoh.Reliability.RELIABLE, allowed_destination=where)
            # samples wait in Zenoh's own FIFO and are parsed by the reading thread: no Python on Zenoh's threads
            # (a callback there contends for the GIL with the reader every sample); origin ANY for the wake-ups
            # (own frames do not come back: the publisher sends to remote sessions only)
            self._fifo = SampleFifo(self._session, key, wake_payload=_WAKE, capacity=_FIFO_SAMPLES,
                                    ring=congestion == "drop")
        except Exception:
            self._session.close()
            raise
        self._pub_id = self._pub.id
        self.zid = str(self._session.zid())
        _open_buses.add(self)
        super().__init__(channel=key, can_filters=can_filters, **kwargs)

    # ------------------------------------------------------------------ receiving
    def _take_sample(self, sample) -> None:
        """A sample from the FIFO -> its frames on ``_frames``."""
        data = sample.payload.to_bytes()
        now = time.time()
        try:
            records = unpack_frames(data)
        except ValueError:
            self._stats.count_malformed()
            return
        out, stats, ch, rx_time = self._frames, self._stats, self.channel, self._receiver_time
        guard = self._guard_ids
        if guard is not None:
            sender, why = self._admitted(sample.source_info, records)
        counted, lat = [], []
        bits, new, rx = _FLAG_BITS, _new_tuple, RxFrame
        for flags, n, aid, ts, payload in records:
            b = bits[flags]
            ext, fd, brs = b[0], b[1], b[2]
            if guard is not None and why and aid in guard:
                self.foreign.append((sender, why, can.Message(
                    timestamp=now, arbitration_id=aid, is_extended_id=ext, is_fd=fd, bitrate_switch=brs, dlc=n,
                    data=payload, channel=ch, is_rx=True, check=False)))
                continue
            out.append(new(rx, (aid, payload) + b + (n, now if rx_time else ts)))
            counted.append((n, ext, fd, brs))
            lat.append(now - ts)
        if counted:
            stats.count_many(False, counted, lat)
        if len(out) > self._queue_size:
            for _ in range(len(out) - self._queue_size):
                out.popleft()
                stats.count_overrun()

    def admit_only(self, ids, zid: str) -> None:
        """Take frames with these arbitration ids only from the session ``zid``, its samples in sequence; the
        others go to ``foreign`` (``take_foreign``). The board's command authority: it obeys its controller."""
        self._guard_ids = frozenset(int(i) for i in ids)
        self._guard_zid = str(zid)
        self._guard_sn = -1
        self._claims = None

    def admit_first(self, ids, claims) -> None:
        """As ``admit_only``, for the session not known yet: the first whose sample holds a frame for which
        ``claims(arbitration_id, data)`` is true (the controller's first valid heartbeat) is admitted from that
        sample on; until then every sample with frames of ``ids`` goes to ``foreign``. Trust on first use, as a
        CAN node claims its role on a bus: ``admitted`` says who did."""
        self._guard_ids = frozenset(int(i) for i in ids)
        self._guard_zid = None
        self._guard_sn = -1
        self._claims = claims

    @property
    def admitted(self) -> str | None:
        """The session whose command frames are taken (None: no guard, or nobody has claimed it yet)."""
        return self._guard_zid if self._guard_ids is not None and self._guard_zid else None

    def _admitted(self, info, records) -> tuple[str, str]:
        """(sender, "") for a sample of the admitted session in sequence, else (sender, why not)."""
        if info is None:
            return "unidentified", "no source information"
        sid = info.source_id
        sender = str(sid.zid)
        if self._guard_zid is None:
            if not any(self._claims(aid, data) for flags, _, aid, _, data in records
                       if not flags & (F_EXT | F_RTR | F_ERR)):
                return sender, "before any session claimed the controller's role with a ControllerHeartbeat"
            self._guard_zid = sender
        elif sender != self._guard_zid:
            return sender, "not the run's controller"
        sn = info.source_sn
        if sn <= self._guard_sn:
            return sender, "replayed or duplicated sample"
        self._guard_sn = sn
        return sender, ""

    def take_foreign(self) -> list:
        """The frames set aside since the last call: (sender zid, why, can.Message)."""
        out = []
        foreign = self.foreign
        while foreign:
            out.append(foreign.popleft())
        return out

    def _drain(self) -> None:
        """Every sample waiting in the FIFO -> frames (never blocks)."""
        try_recv = self._fifo.try_recv
        with self._rx_lock:
            while True:
                s = try_recv()
                if s is None:
                    return
                self._take_sample(s)

    def _fill(self, timeout: float | None) -> bool:
        """Frames waiting, or else the next sample's parsed (``hil.can.fifo``); False on timeout."""
        frames = self._frames
        if frames:
            return True
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        deadline = None if timeout is None else time.monotonic() + max(timeout, 0.0)
        while not frames:
            left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            s = self._fifo.recv(left)                          # takes a waiting sample at once
            if self._closed:
                raise can.CanOperationError(f"{self.channel_info} is shut down")
            if s is None:
                return False
            with self._rx_lock:
                self._take_sample(s)
        return True

    def _message(self, f) -> can.Message:
        """A frame of ``_frames`` (an RxFrame, or a message put back by ``unread``) as a ``can.Message``."""
        if type(f) is not RxFrame:
            return f
        return can.Message(timestamp=f.timestamp, arbitration_id=f.arbitration_id, is_extended_id=f.is_extended_id,
                           is_remote_frame=f.is_remote_frame, is_error_frame=f.is_error_frame, is_fd=f.is_fd,
                           bitrate_switch=f.bitrate_switch, error_state_indicator=f.error_state_indicator,
                           dlc=f.dlc, data=f.data, channel=self.channel, is_rx=True, check=False)

    def _recv_internal(self, timeout: float | None):
        if self._fill(timeout):
            return self._message(self._frames.popleft()), False
        return None, False

    def recv_frames(self, timeout: float | None = None) -> list:
        """Every frame received and not read yet, or else the frames of the next sample, waiting up to
        ``timeout`` (None: no limit); [] on timeout. The I/O loops' reading path: one call per transport
        sample instead of one ``recv`` per frame, ``RxFrame`` records instead of ``can.Message``s (no software
        filters are applied here)."""
        frames = self._frames
        if not self._fill(timeout):
            return []
        self._drain()
        out = list(frames)
        frames.clear()
        return out

    def recv_batch(self, timeout: float | None = None) -> list[can.Message]:
        """``recv_frames`` as ``can.Message``s."""
        return [self._message(f) for f in self.recv_frames(timeout)]

    def unread(self, msgs) -> None:
        """Put frames back in front of the ones waiting (a reader that took a batch and stops at a frame)."""
        self._frames.extendleft(reversed(list(msgs)))

    @property
    def session(self):
        """The bus's Zenoh session (for a node's other topics: same transport, same ordering)."""
        return self._session

    def pending(self) -> int:
        """Frames received and not read yet."""
        self._drain()
        return len(self._frames)

    # ------------------------------------------------------------------ sending
    def _record(self, msg: can.Message, ts: float) -> bytes:
        if msg.is_fd and not self._fd:
            raise can.CanOperationError("CAN FD frame on a bus opened with fd=False")
        try:
            return pack_frame(msg, ts)
        except ValueError as exc:
            raise can.CanOperationError(str(exc)) from exc

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Send one frame (``timeout`` is not used: the transport is reliable and blocks when congested)."""
        self.send_batch((msg,))

    def send_batch(self, msgs: Iterable[can.Message]) -> None:
        """Send frames in one Zenoh sample: they arrive together and in this order (one I/O period's frames)."""
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        ts = self.clock()
        parts = [_HEADER]
        counted = []
        for m in msgs:
            rec = self._record(m, ts)
            parts.append(rec)
            counted.append((len(rec) - _REC.size if not m.is_remote_frame else int(m.dlc), bool(m.is_extended_id),
                            bool(m.is_fd), bool(m.bitrate_switch)))
        if not counted:
            return
        self._put(b"".join(parts), ts, counted)

    @property
    def samples_sent(self) -> int:
        """Zenoh samples this bus has sent (each carries one or more frames): the transport's count, which
        costs CPU per sample on both sides, not per frame."""
        return self._sn

    def send_fd(self, frames) -> None:
        """``send_batch`` for (arbitration id, data) pairs of CAN FD frames with bit rate switching and 11-bit
        ids (every frame of the bench's catalogue), without building ``can.Message``s: the same sample."""
        if self._closed:
            raise can.CanOperationError(f"{self.channel_info} is shut down")
        if not self._fd:
            raise can.CanOperationError("CAN FD frame on a bus opened with fd=False")
        ts = self.clock()
        parts = [_HEADER]
        counted = []
        pack, flags = _REC.pack, F_FD | F_BRS
        for aid, data in frames:
            n = len(data)
            if n not in _FD_OK:
                data = bytes(data) + bytes(fd_length(n) - n)
                n = len(data)
            if not 0 <= aid < 1 << 11:
                raise can.CanOperationError(f"arbitration id 0x{aid:X} out of range for a 11-bit identifier")
            parts.append(pack(flags, n, aid, ts))
            parts.append(data)
            counted.append((n, False, True, True))
        if not counted:
            return
        self._put(b"".join(parts), ts, counted)

    def _put(self, sample: bytes, ts: float, counted: list) -> None:
        with self._send_lock:
            self._sn += 1
            self._pub.put(sample, source_info=zenoh.SourceInfo(self._pub_id, self._sn))
            self._last_tx = time.monotonic()
        self._stats.count_many(True, counted)
        if self.tap is not None:
            self.tap(sample, ts)

    def flush_tx_buffer(self) -> None:
        """Nothing is buffered here (Zenoh sends at once with ``express``)."""

    # ------------------------------------------------------------------ status
    def statistics(self, window_s: float = 1.0) -> BusStatistics:
        """Frames, bytes and bus load over the last ``window_s`` (and totals): see ``hil.can.stats``."""
        if not self._closed:
            self._drain()
        return self._stats.snapshot(window_s)

    def peers_present(self) -> bool:
        """Whether another node subscribes to this bus (Zenoh matching status of the publisher)."""
        return bool(self._pub.matching_status.matching)

    def wait_for_peers(self, timeout: float = 5.0) -> bool:
        """Wait until another node subscribes to this bus; False on timeout. (A node being there is not the
        node you want being there: use heartbeats for that.)"""
        end = time.monotonic() + timeout
        while True:
            if self.peers_present():
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.005)

    @staticmethod
    def _detect_available_configs():
        return [{"interface": "zenoh", "channel": _config.DEFAULT_CHANNEL}]

    def shutdown(self) -> None:
        if self._is_shutdown:
            return
        super().shutdown()
        self._closed = True
        try:
            wait = self._linger - (time.monotonic() - self._last_tx)
            if self._last_tx and wait > 0:
                time.sleep(wait)
            self._fifo.close()                                # a reader blocked in recv sees the shutdown
            try:
                self._pub.undeclare()
            except Exception:                                 # pragma: no cover
                pass
            self._session.close()
        finally:
            _open_buses.discard(self)


@atexit.register
def shutdown_all() -> None:
    """Shut down every bus still open (at interpreter exit; and by a process that fails before it closed its
    own: an open Zenoh session's threads would keep the interpreter from exiting, and a process that hangs in
    its exit keeps its liveliness token, so its peers would wait for it)."""
    for bus in list(_open_buses):
        try:
            bus.shutdown()
        except Exception:                                     # pragma: no cover
            pass

"""The bench's MCAP writer: always chunked and indexed, crash-tolerant, explicit about time.

Time
----
Every message has two nanosecond times in ONE epoch, named in the file's ``recording`` metadata record:

* ``publish_time`` = the sample time: the instant the values describe (plant time of the sample, CAN frame
  timestamp, controller step time);
* ``log_time`` = the time the recording process received the message (defaults to ``clock()``, i.e.
  ``time.time_ns()`` for ``epoch="unix"``). Readers order by log time, ties in recorded order.

With another epoch (``epoch="sim"`` for a lockstep run whose times are simulated nanoseconds) there is no
default clock: pass ``log_time_ns`` explicitly, or a ``clock`` of that epoch.

What a killed process leaves
----------------------------
Messages collect in an in-memory chunk. A chunk is written out (compressed, then its message indexes) and
handed to the OS (``flush``) when it holds ``chunk_size`` bytes, when ``flush_interval_s`` has passed since
the last one (checked on every write and by a background thread), on ``flush()`` and on ``close()``. A
SIGKILL therefore loses only the open chunk: at most ``chunk_size`` bytes of messages or
``flush_interval_s`` of time, whichever comes first. The file then lacks its summary section and footer;
``recordings.Reader`` reads every complete chunk of it (and says the file is truncated), and
``recordings.recover()`` rewrites it as a complete, indexed MCAP. Metadata and attachments are written
outside chunks, immediately. Data handed to the OS survives the death of the process, not a power loss: use
``fsync=True`` for that (one fsync per chunk).
"""

from __future__ import annotations

import atexit
import os
import platform
import re
import struct
import threading
import time
import weakref
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from itertools import chain
from typing import Any, Callable, Mapping

import numpy as np
from mcap.opcode import Opcode
from mcap.records import MessageIndex
from mcap.writer import CompressionType, IndexType, Writer

from . import eventlog
from . import schemas as S

FORMAT_VERSION = "hil-recording/1"
EVENTS_TOPIC = "/events"
RECORDING_METADATA = "recording"
_U64 = 1 << 64
_MESSAGE_HEADER = struct.Struct("<BQHIQQ")   # opcode 0x05, record length, channel id, sequence, log, publish
_MESSAGE_RECORD_OVERHEAD = _MESSAGE_HEADER.size
_MESSAGE_BODY_HEADER = _MESSAGE_HEADER.size - 9    # what the record length counts before the data


class _Writer(Writer):
    """mcap's ``Writer`` with a message path that packs the record in one go: the library's ``add_message``
    builds a ``Message`` and writes it field by field (most of a recorder's CPU at ~10 k messages/s). The
    bytes, statistics and indexes are the same (tests/test_recordings.py compares the files byte for byte);
    when this mcap version's internals are not the expected ones it uses ``add_message``."""

    def start(self, *args, **kwargs):
        super().start(*args, **kwargs)
        cb = getattr(self, "_Writer__chunk_builder", None)
        self._fast = (cb is not None and hasattr(self, "_Writer__statistics")
                      and hasattr(self, "_Writer__maybe_finalize_chunk")
                      and hasattr(getattr(cb, "record_writer", None), "_buffer")
                      and isinstance(getattr(cb, "message_indices", None), dict))

    def add_message_fast(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int):
        if not self._fast:
            self.add_message(channel_id=channel_id, log_time=log_time, data=data, publish_time=publish_time,
                             sequence=sequence)
            return
        st = self._Writer__statistics
        if st.message_count == 0 or log_time < st.message_start_time:
            st.message_start_time = log_time
        if log_time > st.message_end_time:
            st.message_end_time = log_time
        st.channel_message_counts[channel_id] += 1
        st.message_count += 1
        cb = self._Writer__chunk_builder
        if cb.num_messages == 0 or log_time < cb.message_start_time:
            cb.message_start_time = log_time
        if log_time > cb.message_end_time:
            cb.message_end_time = log_time
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
        buf = cb.record_writer._buffer
        index.records.append((log_time, buf.tell()))
        cb.num_messages += 1
        buf.write(_MESSAGE_HEADER.pack(0x05, _MESSAGE_BODY_HEADER + len(data), channel_id, sequence, log_time,
                                       publish_time))
        buf.write(data)
        self._Writer__maybe_finalize_chunk()

    def add_messages_fast(self, channel_id: int, messages, sequence: int) -> int:
        """``add_message_fast`` for several messages of one channel at once: ``messages`` (log time, publish
        time, data), sequence numbers counting up from ``sequence``; returns the next sequence number. One write
        into the chunk and one extension of its index (the recorder's path for the frames of a CAN sample)."""
        if not self._fast:
            for lt, pt, data in messages:
                self.add_message(channel_id=channel_id, log_time=lt, data=data, publish_time=pt, sequence=sequence)
                sequence = (sequence + 1) & 0xFFFFFFFF
            return sequence
        n = len(messages)
        if not n:
            return sequence
        lts = [m[0] for m in messages]
        lo, hi = min(lts), max(lts)
        st = self._Writer__statistics
        if st.message_count == 0 or lo < st.message_start_time:
            st.message_start_time = lo
        if hi > st.message_end_time:
            st.message_end_time = hi
        st.channel_message_counts[channel_id] += n
        st.message_count += n
        cb = self._Writer__chunk_builder
        if cb.num_messages == 0 or lo < cb.message_start_time:
            cb.message_start_time = lo
        if hi > cb.message_end_time:
            cb.message_end_time = hi
        index = cb.message_indices.get(channel_id)
        if index is None:
            index = cb.message_indices[channel_id] = _MessageIndex(channel_id=channel_id, records=[])
        buf = cb.record_writer._buffer
        pos = buf.tell()
        parts, offsets = [], []
        pack = _MESSAGE_HEADER.pack
        for lt, pt, data in messages:
            offsets.append(pos)
            parts.append(pack(0x05, _MESSAGE_BODY_HEADER + len(data), channel_id, sequence, lt, pt))
            parts.append(data)
            pos += _MESSAGE_RECORD_OVERHEAD + len(data)
            sequence = (sequence + 1) & 0xFFFFFFFF
        index.records.extend(zip(lts, offsets))
        cb.num_messages += n
        buf.write(b"".join(parts))
        self._Writer__maybe_finalize_chunk()
        return sequence


class _MessageIndex(MessageIndex):
    """mcap's message index record written in one pack (the library writes two fields per message)."""

    def write(self, stream) -> None:
        recs = self.records
        stream.start_record(Opcode.MESSAGE_INDEX)
        stream.write2(self.channel_id)
        stream.write4(len(recs) * 16)
        stream.write(struct.pack(f"<{2 * len(recs)}Q", *chain.from_iterable(recs)))
        stream.finish_record()

EVENT_SCHEMA = S.json_object_schema(
    "hil.Event",
    {"kind": {"type": "string", "description": "fault_start, fault_end, watchdog_trip, mode_switch, ..."},
     "t_ns": {"type": "integer", "description": "event time, ns in the recording's epoch (exact)"},
     "timestamp": "time",
     "source": "string",
     "message": "string"},
    required=("kind", "t_ns", "timestamp"),
    description="A bench event; further fields depend on the kind.")

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE,
                "none": CompressionType.NONE, "": CompressionType.NONE}


class RecorderClosed(RuntimeError):
    pass


@dataclass(frozen=True)
class ChannelHandle:
    """What ``Recorder.channel`` returns; pass it to ``Recorder.write``."""
    id: int
    topic: str
    kind: str                                   # "packed" | "json"
    schema_name: str
    schema_encoding: str
    message_encoding: str
    schema_text: str
    layout: S.PackedLayout | None = None        # packed channels
    json_schema: dict | None = None             # JSON channels
    metadata: Mapping[str, str] = field(default_factory=dict)
    recorder_token: int = 0

    @property
    def fields(self) -> tuple[str, ...]:
        if self.layout is not None:
            return self.layout.names
        return tuple((self.json_schema or {}).get("properties", {}))

    @property
    def dtype(self) -> np.dtype | None:
        return self.layout.dtype if self.layout is not None else None

    def new_record(self) -> np.ndarray:
        if self.layout is None:
            raise TypeError(f"{self.topic} is a JSON channel")
        return self.layout.new_record()


def _struct_name_for(topic: str) -> str:
    parts = [p for p in re.split(r"[^A-Za-z0-9]+", topic) if p]
    name = "".join(p[:1].upper() + p[1:] for p in parts) or "Message"
    if not name[0].isalpha():
        name = "T" + name
    return name


def _check_time(t: Any, what: str) -> int:
    try:
        ti = int(t)
    except (TypeError, ValueError):
        raise TypeError(f"{what} must be an integer number of nanoseconds, got {t!r}") from None
    if ti != t:
        raise TypeError(f"{what} must be an integer number of nanoseconds, got {t!r}")
    if not 0 <= ti < _U64:
        raise ValueError(f"{what} = {ti} is outside 0 .. 2**64-1 ns")
    return ti


def _versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("mcap", "numpy", "dh-hil-bench", "zstandard", "lz4"):
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            pass
    return out


class Recorder:
    """An always-indexed, chunked MCAP writer with packed CDR and JSON channels.

    >>> with Recorder("run.mcap", epoch="sim") as rec:
    ...     truth = rec.channel("/plant/truth", {"t": "f8", "p": "f8[4]", "mode": "i4"})
    ...     rec.write(truth, 1_000_000, [0.001, 1e6, 2e6, 3e6, 4e6, 2], log_time_ns=1_000_000)
    ...     rec.event("mode_switch", 1_000_000, actuator="lift", mode=3)
    """

    def __init__(self, path: str | os.PathLike, profile: str = "hil", compression: str | None = "zstd",
                 chunk_size: int = 256 * 1024, *, flush_interval_s: float | None = 0.5, epoch: str = "unix",
                 clock: Callable[[], int] | None = None, fsync: bool = False, background_flush: bool = True,
                 on_flush: Callable[[int], None] | None = None, library: str | None = None,
                 metadata: Mapping[str, Mapping[str, Any]] | None = None):
        if compression not in _COMPRESSION:
            raise ValueError(f"compression must be 'zstd', 'lz4' or None, got {compression!r}")
        if not isinstance(chunk_size, int) or chunk_size < 1:
            raise ValueError("chunk_size must be a positive number of bytes")
        if flush_interval_s is not None and not flush_interval_s > 0:
            raise ValueError("flush_interval_s must be positive or None")
        if clock is None:
            if epoch == "unix":
                clock = time.time_ns
        self.path = os.fspath(path)
        self.profile = profile
        self.compression = compression if compression not in ("none", "") else None
        self.chunk_size = chunk_size
        self.flush_interval_s = flush_interval_s
        self.epoch = epoch
        self.clock = clock
        self.fsync = fsync
        self.on_flush = on_flush
        self._lock = threading.RLock()
        self._file = open(self.path, "wb")
        # The mcap Writer never closes a chunk by itself (huge chunk_size): this class decides when, so it
        # always knows which messages are on disk.
        self._writer = _Writer(self._file, chunk_size=1 << 62, compression=_COMPRESSION[compression],
                              index_types=IndexType.ALL, repeat_channels=True, repeat_schemas=True,
                              use_chunking=True, use_statistics=True, use_summary_offsets=True,
                              enable_crcs=True)
        lib = library or f"dh-hil-bench recordings ({FORMAT_VERSION}); mcap-python"
        self._writer.start(profile=profile, library=lib)
        self._file.flush()
        self._channels: dict[str, ChannelHandle] = {}
        self._schemas: dict[tuple[str, str, str], int] = {}
        self._seq: dict[int, int] = {}
        self._token = id(self)
        self._closed = False
        self.messages_written = 0
        self.messages_durable = 0      # messages in chunks already handed to the OS
        self.chunks_written = 0
        self._pending_bytes = 0
        self._pending_messages = 0
        self._interval_ns = int(flush_interval_s * 1e9) if flush_interval_s else None
        self._last_flush_mono = time.monotonic_ns()
        self.metadata(RECORDING_METADATA, {
            "format": FORMAT_VERSION, "epoch": epoch, "time_unit": "ns",
            "log_time": "time the recorder received the message", "publish_time": "sample time",
            "compression": self.compression or "none", "chunk_size": str(chunk_size),
            "flush_interval_s": str(flush_interval_s), "created_unix_ns": str(time.time_ns()),
            "host": platform.node(), "pid": str(os.getpid()),
            **{f"version.{k}": v for k, v in _versions().items()},
        })
        for name, data in (metadata or {}).items():
            self.metadata(name, data)
        self.events_channel = self.channel(EVENTS_TOPIC, json_schema=EVENT_SCHEMA, kind="json")
        self._log_channel: ChannelHandle | None = None
        self._stop = threading.Event()
        self._thread = None
        if background_flush and self._interval_ns:
            self._thread = threading.Thread(target=_background_flush, args=(weakref.ref(self), self._stop,
                                                                            flush_interval_s / 2),
                                            name="recorder-flush", daemon=True)
            self._thread.start()
        _open_recorders.add(self)

    # ---- channels ------------------------------------------------------------------------------
    def channel(self, topic: str, fields: Mapping[str, Any] | None = None, json_schema: Mapping | None = None,
                kind: str | None = None, *, schema_name: str | None = None,
                metadata: Mapping[str, str] | None = None, units: Mapping[str, str] | None = None,
                description: str | None = None) -> ChannelHandle:
        """Declare a channel once; declaring the same topic again with the same schema returns the same handle.

        * ``kind="packed"`` with ``fields={name: 'f8'|'f4'|'i4'|'u4'|'i8'|'u8'|'i2'|'u2'|'i1'|'u1'|'bool'
          (optionally 'f8[N]')}``: CDR + omgidl; ``schema_name`` is the IDL struct name (default from the
          topic, e.g. '/plant/truth' -> 'PlantTruth'), optionally 'module::Struct' (default module 'hil').
        * ``kind="json"`` with ``json_schema`` (an object schema): JSON + jsonschema.
        ``units`` (field -> unit) and ``description`` go to the channel's metadata.
        """
        if kind is None:
            kind = "packed" if fields is not None else "json"
        if kind not in ("packed", "json"):
            raise ValueError(f"kind must be 'packed' or 'json', got {kind!r}")
        if not isinstance(topic, str) or not topic:
            raise ValueError("topic must be a non-empty string")
        meta = {str(k): str(v) for k, v in (metadata or {}).items()}
        meta["hil.kind"] = kind
        if description:
            meta["description"] = description
        if units:
            meta["units"] = S.json_encode(dict(units)).decode()
        if kind == "packed":
            if fields is None or json_schema is not None:
                raise ValueError("a packed channel takes fields= (and no json_schema)")
            name = schema_name or _struct_name_for(topic)
            module = S.DEFAULT_MODULE
            if "::" in name:
                module, name = name.rsplit("::", 1)
            layout = S.PackedLayout(name, fields, module=module)
            if units:
                unknown = set(units) - set(layout.names)
                if unknown:
                    raise ValueError(f"units for unknown fields {sorted(unknown)}")
            handle_args = dict(kind="packed", schema_name=layout.schema_name,
                               schema_encoding=S.SCHEMA_ENCODING_OMGIDL, message_encoding=S.MESSAGE_ENCODING_CDR,
                               schema_text=layout.idl, layout=layout)
        else:
            if json_schema is None or fields is not None:
                raise ValueError("a JSON channel takes json_schema= (and no fields)")
            js = S.check_json_schema(json_schema)
            name = schema_name or js.get("title") or ("hil." + _struct_name_for(topic))
            handle_args = dict(kind="json", schema_name=name, schema_encoding=S.SCHEMA_ENCODING_JSONSCHEMA,
                               message_encoding=S.MESSAGE_ENCODING_JSON,
                               schema_text=S.json_encode(js).decode(), json_schema=js)
        with self._lock:
            self._check_open()
            old = self._channels.get(topic)
            if old is not None:
                if (old.kind, old.schema_name, old.schema_text) != (handle_args["kind"], handle_args["schema_name"],
                                                                   handle_args["schema_text"]):
                    raise ValueError(f"channel {topic!r} is already declared with another schema")
                return old
            key = (handle_args["schema_name"], handle_args["schema_encoding"], handle_args["schema_text"])
            schema_id = self._schemas.get(key)
            if schema_id is None:
                schema_id = self._writer.register_schema(key[0], key[1], key[2].encode("utf-8"))
                self._schemas[key] = schema_id
            cid = self._writer.register_channel(topic, handle_args["message_encoding"], schema_id, meta)
            h = ChannelHandle(id=cid, topic=topic, metadata=meta, recorder_token=self._token, **handle_args)
            self._channels[topic] = h
            self._seq[cid] = 0
            return h

    @property
    def channels(self) -> dict[str, ChannelHandle]:
        return dict(self._channels)

    # ---- messages ------------------------------------------------------------------------------
    def write(self, handle: ChannelHandle, publish_time_ns: int, values: Any, log_time_ns: int | None = None) -> None:
        """Record one message. ``values``: for a packed channel a flat sequence/array of every scalar in
        field order (arrays expanded in place), a sequence of per-field values, a record from
        ``handle.new_record()``, or a dict; for a JSON channel a dict (JSON object)."""
        if handle.kind == "packed":
            data = handle.layout.encode(values)
        else:
            if not isinstance(values, Mapping):
                raise TypeError(f"{handle.topic}: a JSON channel records dicts, got {type(values).__name__}")
            data = S.json_encode(values)
        self.write_raw(handle, publish_time_ns, data, log_time_ns)

    def write_raw(self, handle: ChannelHandle, publish_time_ns: int, data: bytes, log_time_ns: int | None = None) -> None:
        """Record already-encoded message bytes (e.g. re-recording what a Reader gave with ``raw=True``)."""
        if handle.recorder_token != self._token:
            raise ValueError(f"channel handle {handle.topic!r} belongs to another recorder")
        pt = _check_time(publish_time_ns, "publish_time_ns")
        if log_time_ns is None:
            if self.clock is None:
                raise ValueError(f"epoch {self.epoch!r} has no default clock: pass log_time_ns explicitly")
            lt = int(self.clock())
        else:
            lt = _check_time(log_time_ns, "log_time_ns")
        with self._lock:
            self._check_open()
            cid = handle.id
            seq = self._seq[cid]
            self._seq[cid] = (seq + 1) & 0xFFFFFFFF
            self._writer.add_message_fast(cid, lt, data, pt, seq)
            self.messages_written += 1
            self._pending_messages += 1
            self._pending_bytes += _MESSAGE_RECORD_OVERHEAD + len(data)
            if self._pending_bytes >= self.chunk_size:
                self._flush_locked()
            elif self._interval_ns is not None and time.monotonic_ns() - self._last_flush_mono >= self._interval_ns:
                self._flush_locked()

    def write_raw_many(self, handle: ChannelHandle, messages) -> None:
        """Record already-encoded messages of one channel: ``messages`` a list of (publish_time_ns, log_time_ns,
        data), integer nanoseconds (the recorder's path for the frames of one CAN sample: one lock, one write)."""
        if handle.recorder_token != self._token:
            raise ValueError(f"channel handle {handle.topic!r} belongs to another recorder")
        if not messages:
            return
        rows = []
        size = 0
        for pt, lt, data in messages:
            if type(pt) is not int or not 0 <= pt < _U64:
                pt = _check_time(pt, "publish_time_ns")
            if type(lt) is not int or not 0 <= lt < _U64:
                lt = _check_time(lt, "log_time_ns")
            rows.append((lt, pt, data))
            size += _MESSAGE_RECORD_OVERHEAD + len(data)
        with self._lock:
            self._check_open()
            cid = handle.id
            self._seq[cid] = self._writer.add_messages_fast(cid, rows, self._seq[cid])
            self.messages_written += len(rows)
            self._pending_messages += len(rows)
            self._pending_bytes += size
            if self._pending_bytes >= self.chunk_size:
                self._flush_locked()
            elif self._interval_ns is not None and time.monotonic_ns() - self._last_flush_mono >= self._interval_ns:
                self._flush_locked()

    def event(self, kind: str, t_ns: int, log_time_ns: int | None = None, **fields: Any) -> None:
        """An event on the standard '/events' JSON channel: {"kind", "t_ns", "timestamp": {sec, nsec}, **fields};
        publish_time = t_ns. The same event as a foxglove.Log line on '/log' (``recordings.eventlog``; the
        channel is declared with the first event)."""
        if not isinstance(kind, str) or not kind:
            raise ValueError("event kind must be a non-empty string")
        t = _check_time(t_ns, "t_ns")
        for reserved in ("kind", "t_ns", "timestamp"):
            if reserved in fields:
                raise ValueError(f"event field {reserved!r} is reserved")
        msg = {"kind": kind, "t_ns": t, "timestamp": S.time_object(t), **fields}
        self.write(self.events_channel, t, msg, log_time_ns=log_time_ns)
        if self._log_channel is None:
            self._log_channel = self.channel(eventlog.LOG_TOPIC, json_schema=S.FOXGLOVE_LOG_SCHEMA, kind="json",
                                             description="the events as Foxglove log lines (derived from /events)")
        self.write(self._log_channel, t, eventlog.log_message(kind, t, fields), log_time_ns=log_time_ns)

    # ---- records outside chunks ------------------------------------------------------------------
    def metadata(self, name: str, data: Mapping[str, Any]) -> None:
        """A metadata record (name -> {str: str}); non-string values are stored as their JSON text."""
        if not isinstance(name, str) or not name:
            raise ValueError("metadata name must be a non-empty string")
        clean = {str(k): (v if isinstance(v, str) else S.json_encode(v).decode()) for k, v in data.items()}
        with self._lock:
            self._check_open()
            self._writer.add_metadata(name, clean)
            self._file.flush()

    def attach(self, name: str, data: bytes, media_type: str = "application/octet-stream",
               log_time_ns: int | None = None, create_time_ns: int = 0) -> None:
        """An attachment (e.g. the scenario TOML, the DBC file)."""
        lt = _check_time(log_time_ns if log_time_ns is not None else (self.clock() if self.clock else 0), "log_time_ns")
        with self._lock:
            self._check_open()
            self._writer.add_attachment(create_time=_check_time(create_time_ns, "create_time_ns"), log_time=lt,
                                        name=name, media_type=media_type, data=bytes(data))
            self._file.flush()

    # ---- durability --------------------------------------------------------------------------------
    def flush(self) -> None:
        """Close the open chunk (if it has messages) and hand everything to the OS."""
        with self._lock:
            self._check_open()
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._last_flush_mono = time.monotonic_ns()
        if self._pending_messages == 0:
            return
        if hasattr(self._writer, "flush"):
            self._writer.flush()
        else:  # mcap < 1.3
            self._writer._Writer__finalize_chunk()  # noqa: SLF001
            self._file.flush()
        if self.fsync:
            os.fsync(self._file.fileno())
        self.chunks_written += 1
        self.messages_durable = self.messages_written
        self._pending_messages = 0
        self._pending_bytes = 0
        if self.on_flush is not None:
            self.on_flush(self.messages_durable)

    def _maybe_flush_stale(self) -> None:
        with self._lock:
            if (not self._closed and self._pending_messages
                    and time.monotonic_ns() - self._last_flush_mono >= self._interval_ns):
                self._flush_locked()

    # ---- closing ---------------------------------------------------------------------------------
    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self) -> None:
        if self._closed:
            raise RecorderClosed(f"recorder {self.path} is closed")

    def close(self) -> None:
        """Write the last chunk, the summary (schemas, channels, statistics, chunk/metadata/attachment
        indexes) and the footer. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._stop.set()
            try:
                self._writer.finish()
                self.messages_durable = self.messages_written
                if self.fsync:
                    self._file.flush()
                    os.fsync(self._file.fileno())
            finally:
                self._file.close()
                _open_recorders.discard(self)
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout=2)

    def __enter__(self) -> "Recorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else "open"
        return f"Recorder({self.path!r}, {state}, {len(self._channels)} channels, {self.messages_written} messages)"


def _background_flush(ref: "weakref.ref[Recorder]", stop: threading.Event, period: float) -> None:
    while not stop.wait(period):
        rec = ref()
        if rec is None:
            return
        try:
            rec._maybe_flush_stale()
        except Exception:  # never kill the host process from the flush thread
            return
        del rec


_open_recorders: "weakref.WeakSet[Recorder]" = weakref.WeakSet()


def _forget_after_fork() -> None:
    # A forked child must never finish its parent's file (its atexit would write a second summary into the
    # shared file): the child's copies are closed to it, without writing anything.
    for rec in list(_open_recorders):
        rec._closed = True
    _open_recorders.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_after_fork)


@atexit.register
def _close_open_recorders() -> None:
    # a normal interpreter exit (not a kill) still gets complete files
    for rec in list(_open_recorders):
        try:
            rec.close()
        except Exception:
            pass

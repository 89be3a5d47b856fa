"""Reading bench recordings: complete files through their index, killed-process files by a scan.

A complete file (summary + footer) is read through its chunk index (the summary as parsed by the mcap
library). A file without a valid footer -- the recorder was killed, the disk filled -- is scanned from the
start: every record whose full length is in the file is used; a chunk is used when it is complete,
decompresses and its CRC matches; the scan stops at the first record that is cut off or damaged. What was
written before the last complete chunk is all there; the open chunk of the killed writer is lost.
``Reader.complete`` / ``Reader.truncated`` / ``Reader.note`` say which case it was, and a
``TruncatedRecordingWarning`` is issued for a truncated file. ``recover()`` rewrites such a file as a
complete, indexed MCAP (as the ``mcap recover`` CLI does).

Messages come in log-time order, ties in recorded (write) order -- the same order as the mcap library's
``iter_messages(log_time_order=True)`` -- with ``start_ns`` inclusive and ``end_ns`` exclusive (the mcap
library's ``starting_at`` / ``ending_before``).
"""

from __future__ import annotations

import heapq
import io
import json
import os
import re
import struct
import warnings
import zlib
from dataclasses import dataclass, field
from typing import Any, Iterable, Iterator, NamedTuple

import numpy as np

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Header, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE

from . import schemas as S
from .writer import EVENTS_TOPIC, RECORDING_METADATA

MAGIC = b"\x89MCAP0\r\n"
_REC = struct.Struct("<BQ")
_MSG = struct.Struct("<BQHIQQ")          # opcode, length, channel id, sequence, log time, publish time
_MSG_HDR = _MSG.size                     # 31
_CHUNK_HDR = struct.Struct("<QQQI")      # start, end, uncompressed size, uncompressed crc
OP_MESSAGE = int(Opcode.MESSAGE)
_CDR_LE_U32 = struct.unpack("<I", S.CDR_LE_HEADER)[0]


class RecordingError(Exception):
    """The file is not an MCAP file, or a chunk of a complete file is damaged."""


class TruncatedRecordingWarning(UserWarning):
    pass


class Message(NamedTuple):
    topic: str
    log_time_ns: int
    publish_time_ns: int
    data: Any               # decoded (dict for packed and JSON channels), or bytes with raw=True


@dataclass
class ChannelInfo:
    id: int
    topic: str
    message_encoding: str
    schema_id: int
    schema_name: str
    schema_encoding: str
    schema_text: str
    metadata: dict[str, str]
    kind: str = "raw"                       # "packed" | "json" | "raw"
    layout: S.PackedLayout | None = None
    json_schema: dict | None = None
    schema_error: str | None = None
    message_count: int = 0

    @property
    def fields(self) -> tuple[str, ...]:
        if self.layout is not None:
            return self.layout.names
        return tuple((self.json_schema or {}).get("properties", {}))

    def decode(self, data: bytes) -> Any:
        if self.kind == "packed":
            return self.layout.decode(data)
        if self.kind == "json":
            return json.loads(data)
        return bytes(data)


@dataclass
class _Chunk:
    offset: int                 # file offset of the chunk record
    length: int                 # whole record incl. opcode and length fields
    start: int
    end: int
    channel_ids: frozenset | None   # None: unknown (read the chunk to know)
    message_count: int = -1
    index_offsets: dict | None = None   # channel id -> file offset of its MessageIndex record (indexed files)
    msg_offsets: dict | None = None     # channel id -> offsets of its message records in the chunk (scanned)


@dataclass
class _Scan:
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[_Chunk] = field(default_factory=list)
    loose: list[tuple[int, int, int, int, int, bytes]] = field(default_factory=list)  # unchunked messages
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    counts: dict[int, int] = field(default_factory=dict)
    start: int | None = None
    end: int | None = None
    valid_bytes: int = 0
    reached_footer: bool = False
    stop_reason: str = ""


_ZSTD = None


def _zstd():
    global _ZSTD
    if _ZSTD is None:
        import zstandard
        _ZSTD = zstandard.ZstdDecompressor()
    return _ZSTD


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    if compression == "zstd":
        return _zstd().decompress(data, max_output_size=size)
    if compression == "lz4":
        import lz4.frame
        return lz4.frame.decompress(data)
    raise RecordingError(f"unsupported chunk compression {compression!r}")


def _parse_chunk_body(body: bytes, validate_crc: bool) -> tuple[int, int, bytes]:
    """Chunk record body -> (start, end, uncompressed records)."""
    start, end, usize, crc = _CHUNK_HDR.unpack_from(body, 0)
    pos = _CHUNK_HDR.size
    (clen,) = struct.unpack_from("<I", body, pos)
    pos += 4
    compression = body[pos:pos + clen].decode("utf-8")
    pos += clen
    (dlen,) = struct.unpack_from("<Q", body, pos)
    pos += 8
    if pos + dlen > len(body):
        raise RecordingError("chunk data runs past its record")
    data = _decompress(compression, body[pos:pos + dlen], usize)
    if len(data) != usize:
        raise RecordingError(f"chunk decompressed to {len(data)} bytes, header says {usize}")
    if validate_crc and crc != 0 and zlib.crc32(data) != crc:
        raise RecordingError("chunk CRC mismatch")
    return start, end, data


def _walk(buf: bytes):
    """Records inside a chunk: yields (opcode, start, end) of each record body; raises if one is cut."""
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 9 > n:
            raise RecordingError("record header cut inside chunk")
        op, length = _REC.unpack_from(buf, pos)
        end = pos + 9 + length
        if end > n:
            raise RecordingError("record cut inside chunk")
        yield op, pos, end
        pos = end


def _read_schema(body: bytes) -> Schema:
    return Schema.read(ReadDataStream(io.BytesIO(body)))


def _read_channel(body: bytes) -> Channel:
    return Channel.read(ReadDataStream(io.BytesIO(body)))


class Reader:
    """Read a recording. ``Reader(path)``; ``recover=True`` forces the scan even on a complete file."""

    def __init__(self, path: str | os.PathLike, *, validate_crcs: bool = True, recover: bool = False,
                 warn: bool = True):
        self.path = os.fspath(path)
        self.validate_crcs = validate_crcs
        self._f = open(self.path, "rb")
        self.file_bytes = os.fstat(self._f.fileno()).st_size
        self.complete = False
        self.truncated = False
        self.indexed = False
        self.note = ""
        self._statistics = None
        try:
            scan = None
            if not recover:
                scan = self._open_indexed()
            if scan is None:
                scan = self._scan()
            self._s = scan
            self._build_channels()
        except BaseException:
            self._f.close()
            raise
        if self.truncated and warn:
            warnings.warn(f"{self.path}: {self.note}", TruncatedRecordingWarning, stacklevel=2)

    # ---- opening -----------------------------------------------------------------------------------
    def _open_indexed(self) -> _Scan | None:
        """The normal path: footer, summary and chunk index. None if the file has no usable index."""
        f, size = self._f, self.file_bytes
        if size < 2 * MAGIC_SIZE + 9 + 20:
            return None
        f.seek(size - MAGIC_SIZE)
        if f.read(MAGIC_SIZE) != MAGIC:
            return None
        try:
            f.seek(0)
            r = SeekingReader(f, validate_crcs=False)
            summary = r.get_summary()
            if summary is None:
                return None
            if not summary.chunk_indexes and (summary.statistics is None or summary.statistics.message_count):
                return None  # messages outside chunks (another writer): scan
            header = r.get_header()
            metadata = list(r.iter_metadata())
            attachments = list(r.iter_attachments())
        except Exception:
            return None
        s = _Scan(header=header, schemas=dict(summary.schemas), channels=dict(summary.channels))
        for ci in summary.chunk_indexes:
            if ci.chunk_start_offset + ci.chunk_length > size:
                return None
            ids = frozenset(ci.message_index_offsets) if ci.message_index_offsets else None
            s.chunks.append(_Chunk(ci.chunk_start_offset, ci.chunk_length, ci.message_start_time,
                                   ci.message_end_time, ids, index_offsets=dict(ci.message_index_offsets)))
        s.metadata, s.attachments = metadata, attachments
        st = summary.statistics
        if st is not None:
            self._statistics = st
            s.counts = dict(st.channel_message_counts)
            if st.message_count:
                s.start, s.end = st.message_start_time, st.message_end_time
        else:
            s.counts = {}
        s.valid_bytes = size
        s.reached_footer = True
        self.complete = True
        self.indexed = True
        self.note = "complete, indexed"
        return s

    def _scan(self) -> _Scan:
        """Linear scan: everything complete up to the first cut or damaged record."""
        f, size = self._f, self.file_bytes
        s = _Scan()
        f.seek(0)
        head = f.read(MAGIC_SIZE)
        if head != MAGIC[:len(head)]:
            raise RecordingError(f"{self.path}: not an MCAP file (magic {head!r})")
        if len(head) < MAGIC_SIZE:
            s.stop_reason = "file ends inside the magic bytes"
            self._finish_scan(s, len(head))
            return s
        pos = MAGIC_SIZE
        while True:
            if pos + 9 > size:
                s.stop_reason = "file ends inside a record header" if pos < size else "file ends after a record"
                break
            f.seek(pos)
            op, length = _REC.unpack(f.read(9))
            end = pos + 9 + length
            if end > size:
                s.stop_reason = f"file ends inside a {_opname(op)} record ({size - pos} of {9 + length} bytes)"
                break
            body = f.read(length)
            try:
                stop = self._scan_record(s, op, body, pos, end)
            except Exception as e:  # damaged record: stop here, keep what came before
                s.stop_reason = f"damaged {_opname(op)} record at byte {pos}: {e}"
                break
            pos = end
            if stop:
                break
        self._finish_scan(s, pos)
        return s

    def _scan_record(self, s: _Scan, op: int, body: bytes, pos: int, end: int) -> bool:
        if op == Opcode.HEADER:
            s.header = Header.read(ReadDataStream(io.BytesIO(body)))
        elif op == Opcode.CHUNK:
            start, stop, data = _parse_chunk_body(body, self.validate_crcs)
            ids, n = set(), 0
            pending_schemas, pending_channels = {}, {}
            counts: dict[int, int] = {}
            offsets: dict[int, list[int]] = {}
            lo = hi = None
            for rop, a, b in _walk(data):
                if rop == OP_MESSAGE:
                    _, _, cid, _, lt, _ = _MSG.unpack_from(data, a)
                    if cid not in s.channels and cid not in pending_channels:
                        raise RecordingError(f"message on undeclared channel {cid}")
                    ids.add(cid)
                    counts[cid] = counts.get(cid, 0) + 1
                    offsets.setdefault(cid, []).append(a)
                    n += 1
                    lo = lt if lo is None or lt < lo else lo
                    hi = lt if hi is None or lt > hi else hi
                elif rop == Opcode.SCHEMA:
                    sc = _read_schema(data[a + 9:b])
                    pending_schemas[sc.id] = sc
                elif rop == Opcode.CHANNEL:
                    ch = _read_channel(data[a + 9:b])
                    pending_channels[ch.id] = ch
            # the chunk is good: commit what it declared and counted
            s.schemas.update(pending_schemas)
            s.channels.update(pending_channels)
            for cid, c in counts.items():
                s.counts[cid] = s.counts.get(cid, 0) + c
            if n:
                s.start = lo if s.start is None else min(s.start, lo)
                s.end = hi if s.end is None else max(s.end, hi)
                s.chunks.append(_Chunk(pos, end - pos, start, stop, frozenset(ids), n, msg_offsets=offsets))
        elif op == Opcode.MESSAGE:  # unchunked writers
            cid, seq, lt, pt = struct.unpack_from("<HIQQ", body, 0)
            s.loose.append((lt, pos, cid, seq, pt, body[22:]))
            s.counts[cid] = s.counts.get(cid, 0) + 1
            s.start = lt if s.start is None else min(s.start, lt)
            s.end = lt if s.end is None else max(s.end, lt)
        elif op == Opcode.SCHEMA:
            sc = _read_schema(body)
            s.schemas[sc.id] = sc
        elif op == Opcode.CHANNEL:
            ch = _read_channel(body)
            s.channels[ch.id] = ch
        elif op == Opcode.METADATA:
            s.metadata.append(Metadata.read(ReadDataStream(io.BytesIO(body))))
        elif op == Opcode.ATTACHMENT:
            s.attachments.append(Attachment.read(ReadDataStream(io.BytesIO(body))))
        elif op == Opcode.DATA_END:
            s.stop_reason = "data section complete"
            s.valid_bytes = end
            # the summary that follows is not needed for reading; a footer + magic means the file is whole
            return self._check_tail(s, end)
        elif op == Opcode.FOOTER:
            s.reached_footer = True
            return True
        return False

    def _check_tail(self, s: _Scan, data_end: int) -> bool:
        f, size = self._f, self.file_bytes
        f.seek(size - MAGIC_SIZE)
        tail_ok = size - data_end >= 9 + 20 + MAGIC_SIZE and f.read(MAGIC_SIZE) == MAGIC
        s.reached_footer = tail_ok
        if not tail_ok:
            s.stop_reason = "data section complete; summary or footer cut off"
        return True

    def _finish_scan(self, s: _Scan, pos: int) -> None:
        s.valid_bytes = max(s.valid_bytes, pos)
        self.indexed = False
        if s.reached_footer:
            self.complete = True
            self.note = "complete (read by scanning, not through the index)"
        else:
            self.truncated = True
            chunk_end = max((c.offset + c.length for c in s.chunks), default=0)
            n = sum(s.counts.values())
            self.note = (f"truncated recording ({s.stop_reason}): read {n} messages in {len(s.chunks)} complete "
                         f"chunks, up to byte {max(chunk_end, 0)} of {self.file_bytes}; the writer's open chunk "
                         f"and the summary are lost")

    def _build_channels(self) -> None:
        s = self._s
        self._by_id: dict[int, ChannelInfo] = {}
        for cid, ch in sorted(s.channels.items()):
            sc = s.schemas.get(ch.schema_id)
            info = ChannelInfo(id=cid, topic=ch.topic, message_encoding=ch.message_encoding, schema_id=ch.schema_id,
                               schema_name=sc.name if sc else "", schema_encoding=sc.encoding if sc else "",
                               schema_text=sc.data.decode("utf-8", "replace") if sc else "",
                               metadata=dict(ch.metadata), message_count=s.counts.get(cid, 0))
            try:
                if ch.message_encoding == S.MESSAGE_ENCODING_CDR and info.schema_encoding == S.SCHEMA_ENCODING_OMGIDL:
                    info.layout = S.parse_idl(info.schema_text, info.schema_name)
                    info.kind = "packed"
                elif ch.message_encoding == S.MESSAGE_ENCODING_JSON:
                    info.kind = "json"
                    if info.schema_encoding == S.SCHEMA_ENCODING_JSONSCHEMA:
                        info.json_schema = json.loads(info.schema_text)
            except (S.SchemaError, ValueError) as e:
                info.kind, info.layout, info.schema_error = "raw", None, str(e)
            self._by_id[cid] = info
        self.channels: dict[str, ChannelInfo] = {}
        for info in self._by_id.values():
            self.channels.setdefault(info.topic, info)

    # ---- plain facts ---------------------------------------------------------------------------------
    @property
    def profile(self) -> str:
        return self._s.header.profile if self._s.header else ""

    @property
    def library(self) -> str:
        return self._s.header.library if self._s.header else ""

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        out: dict[str, dict[str, str]] = {}
        for m in self._s.metadata:
            out.setdefault(m.name, dict(m.metadata))
        return out

    @property
    def epoch(self) -> str:
        return self.metadata.get(RECORDING_METADATA, {}).get("epoch", "")

    def attachments(self) -> list[Attachment]:
        return list(self._s.attachments)

    @property
    def message_count(self) -> int:
        return sum(self._s.counts.values())

    @property
    def start_ns(self) -> int | None:
        return self._s.start

    @property
    def end_ns(self) -> int | None:
        return self._s.end

    @property
    def valid_bytes(self) -> int:
        return self._s.valid_bytes

    # ---- messages ------------------------------------------------------------------------------------
    def _select(self, topics, exclude) -> set[int]:
        if topics is None:
            ids = set(self._by_id)
        elif isinstance(topics, (str, re.Pattern)):
            pat = re.compile(topics)
            ids = {cid for cid, c in self._by_id.items() if pat.fullmatch(c.topic)}
        else:
            wanted = set(topics)
            ids = {cid for cid, c in self._by_id.items() if c.topic in wanted}
        if exclude is not None:
            pat = re.compile(exclude)
            ids = {cid for cid in ids if not pat.fullmatch(self._by_id[cid].topic)}
        return ids

    def _load(self, c: _Chunk) -> bytes:
        self._f.seek(c.offset)
        rec = self._f.read(c.length)
        if len(rec) != c.length or rec[0] != Opcode.CHUNK:
            raise RecordingError(f"{self.path}: no chunk record at byte {c.offset}")
        return _parse_chunk_body(rec[9:], self.validate_crcs)[2]

    def messages(self, topics: str | re.Pattern | Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, *, exclude: str | re.Pattern | None = None,
                 raw: bool = False) -> Iterator[Message]:
        """(topic, log_time_ns, publish_time_ns, decoded) in log-time order, ties in recorded order.

        ``topics``: None (all), a regex matched against the whole topic name, or an iterable of exact topic
        names; ``exclude``: a regex of topics to leave out; ``start_ns`` inclusive, ``end_ns`` exclusive
        (log time); ``raw=True`` yields the message bytes undecoded."""
        ids = self._select(topics, exclude)
        if not ids:
            return
        by_id = self._by_id
        heap: list = []
        for c in self._s.chunks:
            if start_ns is not None and c.end < start_ns:
                continue
            if end_ns is not None and c.start >= end_ns:
                continue
            if c.channel_ids is not None and not (c.channel_ids & ids):
                continue
            heap.append((c.start, c.offset, -1, c))
        for lt, pos, cid, seq, pt, data in self._s.loose:
            if cid in ids and (start_ns is None or lt >= start_ns) and (end_ns is None or lt < end_ns):
                heap.append((lt, pos, 0, (cid, pt, data)))
        heapq.heapify(heap)
        unpack = _MSG.unpack_from
        while heap:
            lt, off, idx, item = heapq.heappop(heap)
            if idx == -1:
                buf = self._load(item)
                k = 0
                for op, a, b in _walk(buf):
                    if op != OP_MESSAGE:
                        continue
                    k += 1
                    _, _, cid, _, mlt, mpt = unpack(buf, a)
                    if cid not in ids:
                        continue
                    if (start_ns is not None and mlt < start_ns) or (end_ns is not None and mlt >= end_ns):
                        continue
                    heapq.heappush(heap, (mlt, off, k, (cid, mpt, buf[a + _MSG_HDR:b])))
                continue
            cid, pt, data = item
            info = by_id[cid]
            yield Message(info.topic, lt, pt, data if raw else info.decode(data))

    def events(self) -> list[dict]:
        """The '/events' channel's messages (decoded dicts, with their log time as ``log_time_ns``)."""
        if EVENTS_TOPIC not in self.channels:
            return []
        return [dict(m.data, log_time_ns=m.log_time_ns) for m in self.messages([EVENTS_TOPIC])]

    def to_arrays(self, topic: str, start_ns: int | None = None, end_ns: int | None = None) -> dict[str, np.ndarray]:
        """One channel as columns: {field: array (n,) or (n, N) for array fields, '_log_time_ns',
        '_publish_time_ns'} in log-time order (ties in recorded order). Packed channels decode with one
        ``np.frombuffer`` per call; JSON channels decode message by message (top-level keys; missing -> None)."""
        info = self.channels.get(topic)
        if info is None:
            raise KeyError(f"no channel {topic!r} (have {sorted(self.channels)})")
        if info.kind == "packed":
            return self._packed_arrays(info, start_ns, end_ns)
        cid = info.id
        lts: list[int] = []
        pts: list[int] = []
        parts: list[bytes] = []
        unpack = _MSG.unpack_from
        for c in self._chunks_with(cid, start_ns, end_ns):
            buf = self._load(c)
            for op, a, b in _walk(buf):
                if op != OP_MESSAGE:
                    continue
                _, _, mcid, _, mlt, mpt = unpack(buf, a)
                if mcid != cid:
                    continue
                if (start_ns is not None and mlt < start_ns) or (end_ns is not None and mlt >= end_ns):
                    continue
                lts.append(mlt)
                pts.append(mpt)
                parts.append(buf[a + _MSG_HDR:b])
        for lt, pos, mcid, seq, pt, data in self._s.loose:
            if mcid == cid and (start_ns is None or lt >= start_ns) and (end_ns is None or lt < end_ns):
                lts.append(lt)
                pts.append(pt)
                parts.append(data)
        lt_a = np.array(lts, dtype=np.int64)
        pt_a = np.array(pts, dtype=np.int64)
        order = None
        if lt_a.size > 1 and np.any(np.diff(lt_a) < 0):
            order = np.argsort(lt_a, kind="stable")
        out: dict[str, np.ndarray] = {}
        if info.kind == "json":
            dicts = [json.loads(p) for p in parts]
            if order is not None:
                dicts = [dicts[i] for i in order]
            keys: dict[str, None] = {k: None for k in info.fields}
            for d in dicts:
                for k in d:
                    keys.setdefault(k, None)
            for k in keys:
                out[k] = _column([d.get(k) for d in dicts])
        else:
            arr = np.empty(len(parts), dtype=object)
            arr[:] = parts
            out["data"] = arr if order is None else arr[order]
        out["_log_time_ns"] = lt_a if order is None else lt_a[order]
        out["_publish_time_ns"] = pt_a if order is None else pt_a[order]
        return out

    def _chunks_with(self, cid: int, start_ns, end_ns) -> list[_Chunk]:
        out = []
        for c in sorted(self._s.chunks, key=lambda c: c.offset):
            if c.channel_ids is not None and cid not in c.channel_ids:
                continue
            if start_ns is not None and c.end < start_ns:
                continue
            if end_ns is not None and c.start >= end_ns:
                continue
            out.append(c)
        return out

    def _message_offsets(self, c: _Chunk, cid: int, buf: bytes) -> list[int]:
        """Offsets (in the uncompressed chunk) of channel ``cid``'s message records, in recorded order."""
        if c.msg_offsets is not None:
            return c.msg_offsets.get(cid, [])
        if c.index_offsets and cid in c.index_offsets:
            self._f.seek(c.index_offsets[cid])
            op, length = _REC.unpack(self._f.read(9))
            body = self._f.read(length)
            if op == Opcode.MESSAGE_INDEX and len(body) == length >= 6:
                mcid, rlen = struct.unpack_from("<HI", body, 0)
                if mcid == cid and 6 + rlen <= len(body) and rlen % 16 == 0:
                    pairs = np.frombuffer(body, dtype="<u8", count=rlen // 8, offset=6).reshape(-1, 2)
                    return np.sort(pairs[:, 1]).tolist()
        offs = []
        for op, a, b in _walk(buf):
            if op == OP_MESSAGE and struct.unpack_from("<H", buf, a + 9)[0] == cid:
                offs.append(a)
        return offs

    def _packed_arrays(self, info: ChannelInfo, start_ns, end_ns) -> dict[str, np.ndarray]:
        """Fixed-size packed messages: join whole message records per chunk, one np.frombuffer for all."""
        lay = info.layout
        rec_len = _MSG_HDR + lay.message_size
        fields = [("_op", "u1", 0), ("_len", "<u8", 1), ("_cid", "<u2", 9), ("_log", "<u8", 15),
                  ("_pub", "<u8", 23), ("_enc", "<u4", 31)]
        names = [f[0] for f in fields] + list(lay.dtype.names)
        formats = [f[1] for f in fields] + [lay.dtype.fields[n][0] for n in lay.dtype.names]
        offsets = [f[2] for f in fields] + [_MSG_HDR + 4 + lay.dtype.fields[n][1] for n in lay.dtype.names]
        rdt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": rec_len})
        names_body = lay.dtype.names
        loose = [(lt, pt, data) for lt, pos, mcid, seq, pt, data in self._s.loose if mcid == info.id]
        cap = max(info.message_count, 0) + len(loose)

        def alloc(n):
            out = {f: np.empty((n,) + lay.dtype.fields[f][0].shape, lay.dtype.fields[f][0].base) for f in names_body}
            out["_log"] = np.empty(n, np.uint64)
            out["_pub"] = np.empty(n, np.uint64)
            return out

        cols = alloc(cap)
        pos = 0

        def put(src: dict, m: int):
            nonlocal cols, cap, pos
            if pos + m > cap:  # counts were not known exactly: grow
                cap = max(2 * cap, pos + m)
                new = alloc(cap)
                for f in cols:
                    new[f][:pos] = cols[f][:pos]
                cols = new
            for f in cols:
                cols[f][pos:pos + m] = src[f]
            pos += m

        for c in self._chunks_with(info.id, start_ns, end_ns):
            buf = self._load(c)
            offs = self._message_offsets(c, info.id, buf)
            if not offs:
                continue
            if offs[-1] + rec_len > len(buf):
                raise S.SchemaError(f"{info.topic}: a message is shorter than its schema's {lay.message_size} B")
            rec = np.frombuffer(b"".join([buf[o:o + rec_len] for o in offs]), dtype=rdt)
            if (np.any(rec["_op"] != OP_MESSAGE) or np.any(rec["_len"] != 22 + lay.message_size)
                    or np.any(rec["_cid"] != info.id) or np.any(rec["_enc"] != _CDR_LE_U32)):
                raise S.SchemaError(f"{info.topic}: messages do not all match the channel's "
                                    f"{lay.message_size}-byte layout")
            put(rec, len(rec))
        if loose:  # unchunked files (not written by this package)
            extra = np.frombuffer(b"".join(d[4:4 + lay.body_size] for _, _, d in loose), dtype=lay.dtype)
            src = {f: extra[f] for f in names_body}
            src["_log"] = np.array([x[0] for x in loose], dtype=np.uint64)
            src["_pub"] = np.array([x[1] for x in loose], dtype=np.uint64)
            put(src, len(loose))
        cols = {f: v[:pos] for f, v in cols.items()}
        lt = cols.pop("_log").astype(np.int64)
        pt = cols.pop("_pub").astype(np.int64)
        body = cols
        keep = None
        if start_ns is not None or end_ns is not None:
            keep = np.ones(lt.shape, dtype=bool)
            if start_ns is not None:
                keep &= lt >= start_ns
            if end_ns is not None:
                keep &= lt < end_ns
            if keep.all():
                keep = None
        idx = None
        if keep is not None:
            idx = np.flatnonzero(keep)
        if lt.size > 1:
            sub = lt if idx is None else lt[idx]
            if np.any(np.diff(sub) < 0):
                o = np.argsort(sub, kind="stable")
                idx = o if idx is None else idx[o]
        out: dict[str, np.ndarray] = {}
        for f in lay.dtype.names:
            out[f] = body[f] if idx is None else body[f][idx]
        out["_log_time_ns"] = lt if idx is None else lt[idx]
        out["_publish_time_ns"] = pt if idx is None else pt[idx]
        return out

    # ---- summary -------------------------------------------------------------------------------------
    def summary(self) -> dict[str, Any]:
        ev = self.events()
        kinds: dict[str, int] = {}
        for e in ev:
            kinds[e.get("kind", "?")] = kinds.get(e.get("kind", "?"), 0) + 1
        start, end = self.start_ns, self.end_ns
        return {
            "path": self.path,
            "complete": self.complete,
            "truncated": self.truncated,
            "indexed": self.indexed,
            "note": self.note,
            "profile": self.profile,
            "library": self.library,
            "epoch": self.epoch,
            "file_bytes": self.file_bytes,
            "valid_bytes": self.valid_bytes,
            "chunks": len(self._s.chunks),
            "message_count": self.message_count,
            "start_ns": start,
            "end_ns": end,
            "duration_s": (end - start) / 1e9 if start is not None and end is not None else 0.0,
            "channels": {c.topic: {"count": c.message_count, "kind": c.kind, "schema": c.schema_name,
                                   "schema_encoding": c.schema_encoding, "message_encoding": c.message_encoding}
                         for c in self._by_id.values()},
            "events": ev,
            "event_counts": kinds,
            "metadata": self.metadata,
            "attachments": [a.name for a in self._s.attachments],
        }

    # ---- closing ---------------------------------------------------------------------------------------
    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "Reader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "complete" if self.complete else "TRUNCATED"
        return f"Reader({self.path!r}, {state}, {len(self.channels)} channels, {self.message_count} messages)"


def _column(col: list) -> np.ndarray:
    """A JSON field across messages -> a numeric/string array when it is one, else an object array."""
    if col and all(v is not None for v in col):
        try:
            arr = np.array(col)
            if arr.dtype.kind in "biufU" and arr.shape[0] == len(col):
                return arr
        except (ValueError, OverflowError):
            pass
    arr = np.empty(len(col), dtype=object)
    arr[:] = col
    return arr


def _opname(op: int) -> str:
    try:
        return Opcode(op).name.lower()
    except ValueError:
        return f"unknown (0x{op:02x})"


def recover(src: str | os.PathLike, dst: str | os.PathLike, compression: str | None = "zstd",
            chunk_size: int = 1 << 20) -> dict[str, Any]:
    """Rewrite a (possibly truncated) recording as a complete, indexed MCAP with everything readable in it:
    same schemas, channels (ids, metadata), messages (times, sequence numbers, bytes, recorded order),
    metadata and attachments; plus a metadata record ``recovered`` saying what was lost."""
    from mcap.writer import CompressionType, IndexType, Writer
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE}[compression]
    with Reader(src, warn=False) as r, open(dst, "wb") as out:
        w = Writer(out, chunk_size=chunk_size, compression=comp, index_types=IndexType.ALL)
        w.start(profile=r.profile, library=r.library or "dh-hil-bench recordings (recovered)")
        sid_map: dict[int, int] = {}
        cid_map: dict[int, int] = {}
        for sid, sc in sorted(r._s.schemas.items()):
            sid_map[sid] = w.register_schema(sc.name, sc.encoding, sc.data)
        for cid, ch in sorted(r._s.channels.items()):
            cid_map[cid] = w.register_channel(ch.topic, ch.message_encoding, sid_map.get(ch.schema_id, 0),
                                              dict(ch.metadata))
        for m in r._s.metadata:
            w.add_metadata(m.name, dict(m.metadata))
        for a in r._s.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        n = 0
        for c in sorted(r._s.chunks, key=lambda c: c.offset):
            buf = r._load(c)
            for op, a, b in _walk(buf):
                if op != OP_MESSAGE:
                    continue
                _, _, cid, seq, lt, pt = _MSG.unpack_from(buf, a)
                w.add_message(cid_map[cid], lt, buf[a + _MSG_HDR:b], pt, seq)
                n += 1
        for lt, pos, cid, seq, pt, data in r._s.loose:
            w.add_message(cid_map[cid], lt, data, pt, seq)
            n += 1
        w.add_metadata("recovered", {"source": os.fspath(src), "source_complete": str(r.complete).lower(),
                                     "note": r.note, "messages": str(n)})
        w.finish()
        return {"messages": n, "chunks_read": len(r._s.chunks), "source_complete": r.complete,
                "source_truncated": r.truncated, "note": r.note}


def main(argv=None) -> int:
    """``python -m recordings.reader RUN.mcap [--recover OUT.mcap]``: print the summary (JSON)."""
    from hil.params import ArgumentParser

    ap = ArgumentParser(prog="python -m recordings.reader", description=main.__doc__)
    ap.add_argument("path")
    ap.add_argument("--recover", metavar="OUT", help="rewrite the (truncated) file as a complete MCAP")
    ap.add_argument("--events", action="store_true", help="include the events in the output")
    args = ap.parse_args(argv)
    try:
        with Reader(args.path, warn=False) as r:
            s = r.summary()
    except (OSError, RecordingError) as e:
        print(f"error: {e}")
        return 2
    if not args.events:
        s.pop("events")
    print(json.dumps(s, indent=2, default=str))
    if args.recover:
        print(json.dumps(recover(args.path, args.recover), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

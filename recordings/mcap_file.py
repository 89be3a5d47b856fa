"""An MCAP file's records: complete files through their chunk index, killed-process files by a scan.

A complete file (summary + footer) is read through its chunk index (the summary as parsed by the mcap
library). A file without a valid footer -- the recorder was killed, the disk filled -- is scanned from the
start: every record whose full length is in the file is used; a chunk is used when it is complete,
decompresses and its CRC matches; the scan stops at the first record that is cut off or damaged. What was
written before the last complete chunk is all there; the open chunk of the killed writer is lost.
``McapFile.complete`` / ``truncated`` / ``note`` say which case it was. ``recover()`` rewrites such a file
as a complete, indexed MCAP (as the ``mcap recover`` CLI does).

Records come undecoded (message bytes); ``recordings.decoding`` gives them their channel's meaning.
"""

from __future__ import annotations

import heapq
import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from typing import Any, Iterator

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Header, Metadata, Schema
from mcap.stream_reader import MAGIC_SIZE
from mcap.writer import CompressionType, IndexType, Writer

MAGIC = b"\x89MCAP0\r\n"
REC = struct.Struct("<BQ")              # opcode, length
MSG = struct.Struct("<BQHIQQ")          # opcode, length, channel id, sequence, log time, publish time
MSG_HDR = MSG.size                      # 31
_CHUNK_HDR = struct.Struct("<QQQI")     # start, end, uncompressed size, uncompressed crc
OP_MESSAGE = int(Opcode.MESSAGE)


class RecordingError(Exception):
    """The file is not an MCAP file, or a chunk of a complete file is damaged."""


@dataclass
class Chunk:
    offset: int                 # file offset of the chunk record
    length: int                 # whole record incl. opcode and length fields
    start: int
    end: int
    channel_ids: frozenset | None   # None: unknown (read the chunk to know)
    message_count: int = -1
    index_offsets: dict | None = None   # channel id -> file offset of its MessageIndex record (indexed files)
    msg_offsets: dict | None = None     # channel id -> offsets of its message records in the chunk (scanned)


@dataclass
class FileIndex:
    """What the file holds and where: from its summary (indexed) or from a scan."""
    header: Header | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[Chunk] = field(default_factory=list)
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
        import zstandard  # with the first compressed chunk: a file without one needs no decompressor
        _ZSTD = zstandard.ZstdDecompressor()
    return _ZSTD


def _decompress(compression: str, data: bytes, size: int) -> bytes:
    if compression == "":
        return data
    try:
        if compression == "zstd":
            return _zstd().decompress(data, max_output_size=size)
        if compression == "lz4":
            import lz4.frame  # optional: only for lz4 files (the bench writes zstd)
            return lz4.frame.decompress(data)
    except Exception as e:              # zstandard.ZstdError, lz4's RuntimeError: the bytes are damaged
        raise RecordingError(f"corrupt chunk data ({e})") from None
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


def walk(buf: bytes):
    """Records inside a chunk: yields (opcode, start, end) of each record body; raises if one is cut."""
    pos, n = 0, len(buf)
    while pos < n:
        if pos + 9 > n:
            raise RecordingError("record header cut inside chunk")
        op, length = REC.unpack_from(buf, pos)
        end = pos + 9 + length
        if end > n:
            raise RecordingError("record cut inside chunk")
        yield op, pos, end
        pos = end


def _read_schema(body: bytes) -> Schema:
    return Schema.read(ReadDataStream(io.BytesIO(body)))


def _read_channel(body: bytes) -> Channel:
    return Channel.read(ReadDataStream(io.BytesIO(body)))


def _opname(op: int) -> str:
    try:
        return Opcode(op).name.lower()
    except ValueError:
        return f"unknown (0x{op:02x})"


class McapFile:
    """One recording's records. ``recover=True`` forces the scan even on a complete file."""

    def __init__(self, path: str | os.PathLike, *, validate_crcs: bool = True, recover: bool = False):
        self.path = os.fspath(path)
        self.validate_crcs = validate_crcs
        self._f = open(self.path, "rb")
        self.file_bytes = os.fstat(self._f.fileno()).st_size
        self.complete = False
        self.truncated = False
        self.indexed = False
        self.note = ""
        self.corrupt_at: int | None = None     # byte offset of the first damaged chunk met while reading
        try:
            index = None
            if not recover:
                index = self._open_indexed()
            if index is None:
                index = self._scan()
            self.index = index
        except BaseException:
            self._f.close()
            raise

    # ---- opening -----------------------------------------------------------------------------------
    def _open_indexed(self) -> FileIndex | None:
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
        s = FileIndex(header=header, schemas=dict(summary.schemas), channels=dict(summary.channels))
        for ci in summary.chunk_indexes:
            if ci.chunk_start_offset + ci.chunk_length > size:
                return None
            ids = frozenset(ci.message_index_offsets) if ci.message_index_offsets else None
            s.chunks.append(Chunk(ci.chunk_start_offset, ci.chunk_length, ci.message_start_time,
                                  ci.message_end_time, ids, index_offsets=dict(ci.message_index_offsets)))
        s.metadata, s.attachments = metadata, attachments
        st = summary.statistics
        if st is not None:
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

    def _scan(self) -> FileIndex:
        """Linear scan: everything complete up to the first cut or damaged record."""
        f, size = self._f, self.file_bytes
        s = FileIndex()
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
            op, length = REC.unpack(f.read(9))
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

    def _scan_record(self, s: FileIndex, op: int, body: bytes, pos: int, end: int) -> bool:
        if op == Opcode.HEADER:
            s.header = Header.read(ReadDataStream(io.BytesIO(body)))
        elif op == Opcode.CHUNK:
            start, stop, data = _parse_chunk_body(body, self.validate_crcs)
            ids, n = set(), 0
            pending_schemas, pending_channels = {}, {}
            counts: dict[int, int] = {}
            offsets: dict[int, list[int]] = {}
            lo = hi = None
            for rop, a, b in walk(data):
                if rop == OP_MESSAGE:
                    _, _, cid, _, lt, _ = MSG.unpack_from(data, a)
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
                s.chunks.append(Chunk(pos, end - pos, start, stop, frozenset(ids), n, msg_offsets=offsets))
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

    def _check_tail(self, s: FileIndex, data_end: int) -> bool:
        f, size = self._f, self.file_bytes
        f.seek(size - MAGIC_SIZE)
        tail_ok = size - data_end >= 9 + 20 + MAGIC_SIZE and f.read(MAGIC_SIZE) == MAGIC
        s.reached_footer = tail_ok
        if not tail_ok:
            s.stop_reason = "data section complete; summary or footer cut off"
        return True

    def _finish_scan(self, s: FileIndex, pos: int) -> None:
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

    # ---- file facts --------------------------------------------------------------------------------
    @property
    def profile(self) -> str:
        return self.index.header.profile if self.index.header else ""

    @property
    def library(self) -> str:
        return self.index.header.library if self.index.header else ""

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        """Metadata records by name (the first of a name)."""
        out: dict[str, dict[str, str]] = {}
        for m in self.index.metadata:
            out.setdefault(m.name, dict(m.metadata))
        return out

    # ---- reading -----------------------------------------------------------------------------------
    def load(self, c: Chunk) -> bytes:
        """A chunk's uncompressed records. Reading stops at a damaged chunk (data that does not decompress, a
        CRC mismatch): it and every chunk after it in the file read as empty, and the file is marked
        ``truncated`` with the reason in ``note``, as for a file that ends early."""
        if self.corrupt_at is not None and c.offset >= self.corrupt_at:
            return b""
        self._f.seek(c.offset)
        rec = self._f.read(c.length)
        try:
            if len(rec) != c.length or rec[0] != Opcode.CHUNK:
                raise RecordingError(f"no chunk record at byte {c.offset}")
            return _parse_chunk_body(rec[9:], self.validate_crcs)[2]
        except (RecordingError, struct.error) as e:
            self.corrupt_at = c.offset
            self.truncated, self.complete = True, False
            good = sum(1 for x in self.index.chunks if x.offset < c.offset)
            self.note = (f"damaged chunk at byte {c.offset} ({e}): read up to it ({good} of "
                         f"{len(self.index.chunks)} chunks)")
            return b""

    def records(self, ids: set[int], start_ns: int | None = None,
                end_ns: int | None = None) -> Iterator[tuple[int, int, int, bytes]]:
        """(channel id, log time, publish time, message bytes) of channels ``ids`` in log-time order, ties
        in recorded order; ``start_ns`` inclusive, ``end_ns`` exclusive. Chunks are read as the merge
        reaches their start time."""
        heap: list = []
        for c in self.index.chunks:
            if start_ns is not None and c.end < start_ns:
                continue
            if end_ns is not None and c.start >= end_ns:
                continue
            if c.channel_ids is not None and not (c.channel_ids & ids):
                continue
            heap.append((c.start, c.offset, -1, c))
        for lt, pos, cid, seq, pt, data in self.index.loose:
            if cid in ids and (start_ns is None or lt >= start_ns) and (end_ns is None or lt < end_ns):
                heap.append((lt, pos, 0, (cid, pt, data)))
        heapq.heapify(heap)
        unpack = MSG.unpack_from
        while heap:
            lt, off, idx, item = heapq.heappop(heap)
            if idx == -1:
                buf = self.load(item)
                k = 0
                for op, a, b in walk(buf):
                    if op != OP_MESSAGE:
                        continue
                    k += 1
                    _, _, cid, _, mlt, mpt = unpack(buf, a)
                    if cid not in ids:
                        continue
                    if (start_ns is not None and mlt < start_ns) or (end_ns is not None and mlt >= end_ns):
                        continue
                    heapq.heappush(heap, (mlt, off, k, (cid, mpt, buf[a + MSG_HDR:b])))
                continue
            cid, pt, data = item
            yield cid, lt, pt, data

    def channel_records(self, cid: int, start_ns: int | None = None,
                        end_ns: int | None = None) -> Iterator[tuple[int, int, bytes]]:
        """(log time, publish time, message bytes) of one channel in recorded order (chunks, then
        unchunked messages); ``start_ns`` inclusive, ``end_ns`` exclusive."""
        unpack = MSG.unpack_from
        for c in self.chunks_with(cid, start_ns, end_ns):
            buf = self.load(c)
            for op, a, b in walk(buf):
                if op != OP_MESSAGE:
                    continue
                _, _, mcid, _, mlt, mpt = unpack(buf, a)
                if mcid != cid:
                    continue
                if (start_ns is not None and mlt < start_ns) or (end_ns is not None and mlt >= end_ns):
                    continue
                yield mlt, mpt, buf[a + MSG_HDR:b]
        for lt, pos, mcid, seq, pt, data in self.index.loose:
            if mcid == cid and (start_ns is None or lt >= start_ns) and (end_ns is None or lt < end_ns):
                yield lt, pt, data

    def chunks_with(self, cid: int, start_ns: int | None, end_ns: int | None) -> list[Chunk]:
        """The chunks that may hold channel ``cid``'s messages in [start_ns, end_ns), in file order."""
        out = []
        for c in sorted(self.index.chunks, key=lambda c: c.offset):
            if c.channel_ids is not None and cid not in c.channel_ids:
                continue
            if start_ns is not None and c.end < start_ns:
                continue
            if end_ns is not None and c.start >= end_ns:
                continue
            out.append(c)
        return out

    def message_offsets(self, c: Chunk, cid: int, buf: bytes) -> list[int]:
        """Offsets (in the uncompressed chunk) of channel ``cid``'s message records, in recorded order."""
        if not buf:                                      # a damaged chunk, or one after it (``load``)
            return []
        if c.msg_offsets is not None:
            return c.msg_offsets.get(cid, [])
        if c.index_offsets and cid in c.index_offsets:
            self._f.seek(c.index_offsets[cid])
            op, length = REC.unpack(self._f.read(9))
            body = self._f.read(length)
            if op == Opcode.MESSAGE_INDEX and len(body) == length >= 6:
                mcid, rlen = struct.unpack_from("<HI", body, 0)
                if mcid == cid and 6 + rlen <= len(body) and rlen % 16 == 0:
                    pairs = np.frombuffer(body, dtype="<u8", count=rlen // 8, offset=6).reshape(-1, 2)
                    return np.sort(pairs[:, 1]).tolist()
        offs = []
        for op, a, b in walk(buf):
            if op == OP_MESSAGE and struct.unpack_from("<H", buf, a + 9)[0] == cid:
                offs.append(a)
        return offs

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> "McapFile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def recover(src: str | os.PathLike, dst: str | os.PathLike, compression: str | None = "zstd",
            chunk_size: int = 1 << 20) -> dict[str, Any]:
    """Rewrite a (possibly truncated) recording as a complete, indexed MCAP with everything readable in it:
    same schemas, channels (ids, metadata), messages (times, sequence numbers, bytes, recorded order),
    metadata and attachments; plus a metadata record ``recovered`` saying what was lost."""
    comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, None: CompressionType.NONE}[compression]
    with McapFile(src) as f, open(dst, "wb") as out:
        s = f.index
        w = Writer(out, chunk_size=chunk_size, compression=comp, index_types=IndexType.ALL)
        w.start(profile=f.profile, library=f.library or "dh-hil-bench recordings (recovered)")
        sid_map: dict[int, int] = {}
        cid_map: dict[int, int] = {}
        for sid, sc in sorted(s.schemas.items()):
            sid_map[sid] = w.register_schema(sc.name, sc.encoding, sc.data)
        for cid, ch in sorted(s.channels.items()):
            cid_map[cid] = w.register_channel(ch.topic, ch.message_encoding, sid_map.get(ch.schema_id, 0),
                                              dict(ch.metadata))
        for m in s.metadata:
            w.add_metadata(m.name, dict(m.metadata))
        for a in s.attachments:
            w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
        n = 0
        for c in sorted(s.chunks, key=lambda c: c.offset):
            buf = f.load(c)
            for op, a, b in walk(buf):
                if op != OP_MESSAGE:
                    continue
                _, _, cid, seq, lt, pt = MSG.unpack_from(buf, a)
                w.add_message(cid_map[cid], lt, buf[a + MSG_HDR:b], pt, seq)
                n += 1
        for lt, pos, cid, seq, pt, data in s.loose:
            w.add_message(cid_map[cid], lt, data, pt, seq)
            n += 1
        w.add_metadata("recovered", {"source": os.fspath(src), "source_complete": str(f.complete).lower(),
                                     "note": f.note, "messages": str(n)})
        w.finish()
    return {"messages": n, "chunks_read": len(s.chunks), "source_complete": f.complete,
            "source_truncated": f.truncated, "note": f.note}

"""One channel of a recording as columns: ``{field: array, '_log_time_ns', '_publish_time_ns'}``.

Packed channels join their fixed-size message records per chunk and decode with one ``np.frombuffer``;
JSON channels decode message by message (top-level keys; missing -> None); other channels give their
message bytes as ``data``. Rows are in log-time order, ties in recorded order.
"""

from __future__ import annotations

import json
import struct

import numpy as np

from . import schemas as S
from .decoding import ChannelInfo
from .mcap_file import MSG_HDR, OP_MESSAGE, McapFile

_CDR_LE_U32 = struct.unpack("<I", S.CDR_LE_HEADER)[0]


def channel_arrays(f: McapFile, info: ChannelInfo, start_ns: int | None = None,
                   end_ns: int | None = None) -> dict[str, np.ndarray]:
    """Channel ``info`` of ``f`` as columns, messages with log time in [start_ns, end_ns)."""
    if info.kind == "packed":
        return _packed_arrays(f, info, start_ns, end_ns)
    lts: list[int] = []
    pts: list[int] = []
    parts: list[bytes] = []
    for lt, pt, data in f.channel_records(info.id, start_ns, end_ns):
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


def _packed_arrays(f: McapFile, info: ChannelInfo, start_ns, end_ns) -> dict[str, np.ndarray]:
    """Fixed-size packed messages: join whole message records per chunk, one np.frombuffer for all."""
    lay = info.layout
    rec_len = MSG_HDR + lay.message_size
    fields = [("_op", "u1", 0), ("_len", "<u8", 1), ("_cid", "<u2", 9), ("_log", "<u8", 15),
              ("_pub", "<u8", 23), ("_enc", "<u4", 31)]
    names = [x[0] for x in fields] + list(lay.dtype.names)
    formats = [x[1] for x in fields] + [lay.dtype.fields[n][0] for n in lay.dtype.names]
    offsets = [x[2] for x in fields] + [MSG_HDR + 4 + lay.dtype.fields[n][1] for n in lay.dtype.names]
    rdt = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": rec_len})
    names_body = lay.dtype.names
    loose = [(lt, pt, data) for lt, pos, mcid, seq, pt, data in f.index.loose if mcid == info.id]
    cap = max(info.message_count, 0) + len(loose)

    def alloc(n):
        out = {k: np.empty((n,) + lay.dtype.fields[k][0].shape, lay.dtype.fields[k][0].base) for k in names_body}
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
            for k in cols:
                new[k][:pos] = cols[k][:pos]
            cols = new
        for k in cols:
            cols[k][pos:pos + m] = src[k]
        pos += m

    for c in f.chunks_with(info.id, start_ns, end_ns):
        buf = f.load(c)
        offs = f.message_offsets(c, info.id, buf)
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
        src = {k: extra[k] for k in names_body}
        src["_log"] = np.array([x[0] for x in loose], dtype=np.uint64)
        src["_pub"] = np.array([x[1] for x in loose], dtype=np.uint64)
        put(src, len(loose))
    cols = {k: v[:pos] for k, v in cols.items()}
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
    for k in lay.dtype.names:
        out[k] = body[k] if idx is None else body[k][idx]
    out["_log_time_ns"] = lt if idx is None else lt[idx]
    out["_publish_time_ns"] = pt if idx is None else pt[idx]
    return out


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

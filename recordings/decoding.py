"""What a recording's channels mean: each channel's schema parsed once, its messages decoded by it.

Packed CDR channels (omgidl schema) decode to dicts through their ``PackedLayout``; JSON channels through
``json.loads``; anything else (or a schema that does not parse: ``schema_error`` says why) stays bytes.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Any, Iterable, NamedTuple

from . import schemas as S
from .mcap_file import FileIndex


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


def channel_infos(index: FileIndex) -> dict[int, ChannelInfo]:
    """Every channel of the file by id, in id order, with its schema parsed and its message count."""
    out: dict[int, ChannelInfo] = {}
    for cid, ch in sorted(index.channels.items()):
        sc = index.schemas.get(ch.schema_id)
        info = ChannelInfo(id=cid, topic=ch.topic, message_encoding=ch.message_encoding, schema_id=ch.schema_id,
                           schema_name=sc.name if sc else "", schema_encoding=sc.encoding if sc else "",
                           schema_text=sc.data.decode("utf-8", "replace") if sc else "",
                           metadata=dict(ch.metadata), message_count=index.counts.get(cid, 0))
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
        out[cid] = info
    return out


def select(by_id: dict[int, ChannelInfo], topics: str | re.Pattern | Iterable[str] | None,
           exclude: str | re.Pattern | None) -> set[int]:
    """The ids of the channels ``topics`` names (None: all; a regex matched against the whole topic name;
    an iterable of exact names), less those whose topic matches the regex ``exclude``."""
    if topics is None:
        ids = set(by_id)
    elif isinstance(topics, (str, re.Pattern)):
        pat = re.compile(topics)
        ids = {cid for cid, c in by_id.items() if pat.fullmatch(c.topic)}
    else:
        wanted = set(topics)
        ids = {cid for cid, c in by_id.items() if c.topic in wanted}
    if exclude is not None:
        pat = re.compile(exclude)
        ids = {cid for cid in ids if not pat.fullmatch(by_id[cid].topic)}
    return ids

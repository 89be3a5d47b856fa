"""What a recording is, in one dict: state, header, size, time range, channels, events, metadata.

``Reader.summary()``, ``python -m recordings.reader`` and ``hil inspect --json`` print it.
"""

from __future__ import annotations

from typing import Any


def event_counts(events: list[dict]) -> dict[str, int]:
    """How many events of each kind ('?' for an event without one)."""
    kinds: dict[str, int] = {}
    for e in events:
        kinds[e.get("kind", "?")] = kinds.get(e.get("kind", "?"), 0) + 1
    return kinds


def summary(reader) -> dict[str, Any]:
    """The summary of an open ``recordings.Reader``."""
    ev = reader.events()
    start, end = reader.start_ns, reader.end_ns
    return {
        "path": reader.path,
        "complete": reader.complete,
        "truncated": reader.truncated,
        "indexed": reader.indexed,
        "note": reader.note,
        "profile": reader.profile,
        "library": reader.library,
        "epoch": reader.epoch,
        "file_bytes": reader.file_bytes,
        "valid_bytes": reader.valid_bytes,
        "chunks": len(reader.file.index.chunks),
        "message_count": reader.message_count,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) / 1e9 if start is not None and end is not None else 0.0,
        "channels": {c.topic: {"count": c.message_count, "kind": c.kind, "schema": c.schema_name,
                               "schema_encoding": c.schema_encoding, "message_encoding": c.message_encoding}
                     for c in reader.channels_by_id.values()},
        "events": ev,
        "event_counts": event_counts(ev),
        "metadata": reader.metadata,
        "attachments": [a.name for a in reader.attachments()],
    }

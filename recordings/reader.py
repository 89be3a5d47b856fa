"""Reading bench recordings: ``Reader(path)`` -- channels, messages in log-time order, columns, summary.

The layers under it, each its own module: ``mcap_file`` reads the file's records (complete files through
their chunk index, a killed process's file by a scan up to its last complete chunk; ``recover()``),
``decoding`` gives each channel its schema and decodes its messages, ``arrays`` assembles one channel as
columns, ``summary`` says what the recording is. ``Reader.complete`` / ``Reader.truncated`` /
``Reader.note`` say how the file was read, and a ``TruncatedRecordingWarning`` is issued for a truncated
file.

Messages come in log-time order, ties in recorded (write) order -- the same order as the mcap library's
``iter_messages(log_time_order=True)`` -- with ``start_ns`` inclusive and ``end_ns`` exclusive (the mcap
library's ``starting_at`` / ``ending_before``).
"""

from __future__ import annotations

import json
import os
import re
import warnings
from typing import Any, Iterable, Iterator

import numpy as np
from mcap.records import Attachment

from machine.usage import ArgumentParser

from . import arrays, summary
from .decoding import ChannelInfo, Message, channel_infos, select
from .mcap_file import McapFile, RecordingError, recover
from .writer import EVENTS_TOPIC, RECORDING_METADATA


class TruncatedRecordingWarning(UserWarning):
    pass


class Reader:
    """Read a recording. ``Reader(path)``; ``recover=True`` forces the scan even on a complete file."""

    def __init__(self, path: str | os.PathLike, *, validate_crcs: bool = True, recover: bool = False,
                 warn: bool = True):
        self.file = McapFile(path, validate_crcs=validate_crcs, recover=recover)
        try:
            self.channels_by_id: dict[int, ChannelInfo] = channel_infos(self.file.index)
        except BaseException:
            self.file.close()
            raise
        self.channels: dict[str, ChannelInfo] = {}
        for info in self.channels_by_id.values():
            self.channels.setdefault(info.topic, info)
        if self.truncated and warn:
            warnings.warn(f"{self.path}: {self.note}", TruncatedRecordingWarning, stacklevel=2)

    # ---- plain facts ---------------------------------------------------------------------------------
    @property
    def path(self) -> str:
        return self.file.path

    @property
    def validate_crcs(self) -> bool:
        return self.file.validate_crcs

    @property
    def file_bytes(self) -> int:
        return self.file.file_bytes

    @property
    def complete(self) -> bool:
        return self.file.complete

    @property
    def truncated(self) -> bool:
        return self.file.truncated

    @property
    def indexed(self) -> bool:
        return self.file.indexed

    @property
    def note(self) -> str:
        return self.file.note

    @property
    def profile(self) -> str:
        return self.file.profile

    @property
    def library(self) -> str:
        return self.file.library

    @property
    def metadata(self) -> dict[str, dict[str, str]]:
        return self.file.metadata

    @property
    def epoch(self) -> str:
        return self.metadata.get(RECORDING_METADATA, {}).get("epoch", "")

    def attachments(self) -> list[Attachment]:
        return list(self.file.index.attachments)

    @property
    def message_count(self) -> int:
        return sum(self.file.index.counts.values())

    @property
    def start_ns(self) -> int | None:
        return self.file.index.start

    @property
    def end_ns(self) -> int | None:
        return self.file.index.end

    @property
    def valid_bytes(self) -> int:
        return self.file.index.valid_bytes

    # ---- messages ------------------------------------------------------------------------------------
    def messages(self, topics: str | re.Pattern | Iterable[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, *, exclude: str | re.Pattern | None = None,
                 raw: bool = False) -> Iterator[Message]:
        """(topic, log_time_ns, publish_time_ns, decoded) in log-time order, ties in recorded order.

        ``topics``: None (all), a regex matched against the whole topic name, or an iterable of exact topic
        names; ``exclude``: a regex of topics to leave out; ``start_ns`` inclusive, ``end_ns`` exclusive
        (log time); ``raw=True`` yields the message bytes undecoded."""
        ids = select(self.channels_by_id, topics, exclude)
        if not ids:
            return
        by_id = self.channels_by_id
        for cid, lt, pt, data in self.file.records(ids, start_ns, end_ns):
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
        return arrays.channel_arrays(self.file, info, start_ns, end_ns)

    def summary(self) -> dict[str, Any]:
        """What the recording is (``recordings.summary``)."""
        return summary.summary(self)

    # ---- closing ---------------------------------------------------------------------------------------
    def close(self) -> None:
        self.file.close()

    def __enter__(self) -> "Reader":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "complete" if self.complete else "TRUNCATED"
        return f"Reader({self.path!r}, {state}, {len(self.channels)} channels, {self.message_count} messages)"


def main(argv=None) -> int:
    """``python -m recordings.reader RUN.mcap [--recover OUT.mcap]``: print the summary (JSON)."""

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

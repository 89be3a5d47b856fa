"""MCAP recording of the bench: one file per run, every channel with a schema Foxglove opens.

* ``Recorder`` -- always-indexed, chunked writer; packed CDR channels (omgidl schema) for the 1 kHz bulk
  signals, JSON channels (jsonschema) for low-rate data, ``event()`` on '/events', metadata, attachments.
* ``Reader`` -- channels, ``messages()`` in log-time order, ``to_arrays()``, ``summary()``; reads a killed
  process's file up to its last complete chunk. ``recover()`` rewrites such a file as a complete one.
* ``recordings.channels`` -- the standard topics and their field lists.
"""

from .reader import ChannelInfo, Message, Reader, RecordingError, TruncatedRecordingWarning, recover
from .schemas import PackedLayout, SchemaError, parse_idl
from .writer import EVENTS_TOPIC, ChannelHandle, Recorder, RecorderClosed

__all__ = ["Recorder", "ChannelHandle", "RecorderClosed", "Reader", "ChannelInfo", "Message", "RecordingError",
           "TruncatedRecordingWarning", "recover", "PackedLayout", "SchemaError", "parse_idl", "EVENTS_TOPIC"]

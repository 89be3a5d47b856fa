"""The bench's events as Foxglove log lines: '/log' in ``foxglove.Log`` beside the structured '/events'.

Every ``Recorder.event`` writes both: '/events' (``hil.Event``: the kind and its fields, which the bench's own
tools read: ``hil inspect``, ``hil plot``, replay, rerun, the verdict's fault windows, campaign results) and one
'/log' line that Foxglove's Log panel lists (level, the node's name, a one-line message). Two channels, not one
parsed from the other: the structured fields keep their types (nested ``details``, numbers) and no reader has
to parse a message text back, and '/log' is derived (replay leaves it out when '/events' is replayed, as it
leaves out '/can/decoded').
"""

from __future__ import annotations

import json
from typing import Any, Mapping

from . import schemas as S

LOG_TOPIC = "/log"

#: the Log panel's level of each event kind (others: INFO)
LEVELS = {
    "watchdog_trip": S.LOG_ERROR, "safe_state": S.LOG_ERROR, "frame_timeout": S.LOG_ERROR,
    "process_exit": S.LOG_ERROR, "foreign_command": S.LOG_ERROR, "sync_mismatch": S.LOG_ERROR,
    "fault_start": S.LOG_WARNING, "fault_end": S.LOG_WARNING, "relief_open": S.LOG_WARNING,
    "cavitation": S.LOG_WARNING, "overrun": S.LOG_WARNING,
    "mode_target": S.LOG_DEBUG,
}
_NOT_IN_TEXT = ("source", "t_s", "message", "kind")


def _value(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.6g}"
    if isinstance(v, (dict, list)):
        return json.dumps(v, separators=(",", ":"), default=str)
    return str(v)


def log_text(kind: str, fields: Mapping[str, Any]) -> str:
    """One line: the kind, the event's own message, then its other fields as key=value (mode switches as
    'lift STOP -> PPe')."""
    parts = [kind]
    if kind in ("mode_switch", "mode_target") and {"actuator", "from", "to"} <= set(fields):
        parts.append(f"{fields['actuator']} {fields['from']} -> {fields['to']}")
        rest = {k: v for k, v in fields.items() if k not in ("actuator", "from", "to")}
    elif kind.startswith("fault_") and "fault" in fields:
        parts.append(f"{fields['fault']} {fields.get('target', '')}".strip())
        rest = {k: v for k, v in fields.items() if k not in ("fault", "target")}
    else:
        rest = dict(fields)
    msg = fields.get("message")
    if msg:
        parts.append(str(msg))
    extra = " ".join(f"{k}={_value(v)}" for k, v in rest.items() if k not in _NOT_IN_TEXT)
    if extra:
        parts.append(extra)
    return ": ".join(parts[:2]) + ("; " + "; ".join(parts[2:]) if len(parts) > 2 else "")


def log_message(kind: str, t_ns: int, fields: Mapping[str, Any]) -> dict:
    """The foxglove.Log message of one event: its level by kind, its source as the node name."""
    return S.foxglove_log(t_ns, LEVELS.get(kind, S.LOG_INFO), log_text(kind, fields),
                          str(fields.get("source") or "bench"))

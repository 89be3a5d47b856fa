"""The replay link: the CAN link of the drivers fed from recorded frames, in one process.

``ReplayLink`` is a ``drivers.can_backend.CanLink`` on a ``ReplayBus`` (``BoardIO(ReplayLink())``): the
same link decodes the frames with the same ``machine.can.codec``, so the controllers read exactly what the
controller process read from the bench bus. ``feed(frames)`` puts frames on the bus (the board's frames of a
recording: ``message_of`` rebuilds a ``can.Message`` from a '/can/raw' record); what the controllers send is
captured, stamped with ``clock``, and taken with ``take_sent()``.

Nothing else feeds the bus: a receive that would block with no frame waiting raises ``ReplayExhausted``
(a ``BoardTimeout``) at once instead of waiting.
"""

from __future__ import annotations

import collections
import copy

import can

from drivers.can_backend import BoardTimeout, CanLink

# '/can/raw' flag bits (recordings.channels CAN_FLAG_*)
_EXTENDED, _FD, _BRS, _ESI, _ERROR, _REMOTE = (1 << i for i in range(6))


class ReplayExhausted(BoardTimeout):
    """A blocking receive on the replay bus with no frame fed."""


def message_of(can_id: int, dlc: int, flags: int, data, timestamp: float = 0.0) -> can.Message:
    """A ``can.Message`` from the fields of a '/can/raw' record (``data`` zero padded to 64 bytes)."""
    return can.Message(timestamp=timestamp, arbitration_id=int(can_id), is_extended_id=bool(flags & _EXTENDED),
                       is_fd=bool(flags & _FD), bitrate_switch=bool(flags & _BRS),
                       error_state_indicator=bool(flags & _ESI), is_error_frame=bool(flags & _ERROR),
                       is_remote_frame=bool(flags & _REMOTE), dlc=int(dlc),
                       data=b"" if flags & _REMOTE else bytes(data[:int(dlc)]), is_rx=True, check=False)


class ReplayBus(can.BusABC):
    """A python-can bus held in memory: receives the frames ``feed`` gives, captures the frames sent.

    ``clock()``: the time [s] stamped on the frames sent (as ``ZenohBus``'s sender clock; default 0).
    """

    def __init__(self, channel: str = "replay", *, clock=None, **kwargs):
        self._rx: collections.deque = collections.deque()
        self.sent: list[can.Message] = []
        self.clock = clock if clock is not None else (lambda: 0.0)
        self.channel_info = f"replay bus '{channel}'"
        super().__init__(channel=channel, **kwargs)

    def feed(self, msgs) -> None:
        """Frames to receive, in order."""
        self._rx.extend(msgs)

    def pending(self) -> int:
        """Frames fed and not received yet."""
        return len(self._rx)

    def _recv_internal(self, timeout):
        if self._rx:
            return self._rx.popleft(), False
        if timeout is None or timeout > 0:
            raise ReplayExhausted(f"{self.channel_info}: no recorded frame left to receive")
        return None, False

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self.send_batch((msg,))

    def send_batch(self, msgs) -> None:
        """Capture frames sent together (one period's), all stamped with the same ``clock()``."""
        ts = float(self.clock())
        for m in msgs:
            c = copy.copy(m)
            c.timestamp = ts
            c.is_rx = False
            self.sent.append(c)

    def take_sent(self) -> list[can.Message]:
        """The frames sent since the last call, in order."""
        out, self.sent = self.sent, []
        return out


class ReplayLink(CanLink):
    """A ``CanLink`` on its own ``ReplayBus`` (``clock``: the bus's; ``batch=True``: lockstep sending)."""

    def __init__(self, *, clock=None, codec=None, batch: bool = True):
        super().__init__(ReplayBus(clock=clock), codec, batch=batch, own_bus=True, first_frame_timeout=0.0)

    def feed(self, msgs) -> None:
        """Frames the board sent, in order (received by the next read)."""
        self.bus.feed(msgs)

    def take_sent(self) -> list[can.Message]:
        """The frames the controllers sent since the last call."""
        return self.bus.take_sent()


__all__ = ["ReplayBus", "ReplayLink", "ReplayExhausted", "message_of"]

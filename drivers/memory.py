"""The in-memory link: the driver interfaces on a mock I/O board in this process (``BoardIO(MemoryLink(board))``).

The board is taken duck-typed (a ``plant_rt.board.MockIOBoard``): ``board.raw``, its latest raw frame;
``board.commands``, the ``ActuatorCommands`` it holds; ``board.apply(commands)``, new commands;
``board.sensors.datasheet``, the sensors table its frames are coded with. Sending is a read-modify-write of
``board.commands``: the parts sent replace the board's, the rest stays as the board holds it. Nothing here
touches the plant: decoding and estimation are the interfaces' (drivers/base.py), exactly as on the CAN link.
"""

from __future__ import annotations

import numpy as np

from drivers import base
from machine.frames import ActuatorCommands


class MemoryLink(base.BoardLink):
    """The link to ``board`` (see the module doc)."""

    def __init__(self, board):
        self.board = board

    def receive(self):
        raw = self.board.raw
        if raw is None:
            raise RuntimeError("the board has no sensor board: build it as MockIOBoard(plant, SensorBoard(P, seed))")
        return raw

    def send(self, commands: ActuatorCommands, parts: int) -> None:
        old = self.board.commands
        v = commands if parts & base.VALVES else old
        s = commands if parts & base.SPOOL else old
        d = commands if parts & base.DHPMS else old
        speed = commands.speed_ref if parts & base.SPEED and commands.speed_ref is not None else old.speed_ref
        self.board.apply(ActuatorCommands(valves_on=v.valves_on.copy(), spool=np.array(s.spool, dtype=float),
                                          dhpms_mode=np.array(d.dhpms_mode, dtype=float),
                                          dhpms_on=np.array(d.dhpms_on, dtype=float),
                                          dhpms_off=np.array(d.dhpms_off, dtype=float), speed_ref=speed))

    @property
    def datasheet(self):
        """The table the board's sensors were built from (the lab's calibration sheet)."""
        if self.board.sensors is None:
            raise RuntimeError("the board has no sensor board, and no datasheet was given")
        return self.board.sensors.datasheet

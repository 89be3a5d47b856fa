"""The controller under test, as the bench sees it: one small interface.

A controller is built on the run's ``io`` (a ``drivers.base.BoardIO``, duck-typed: a controller imports no
driver) and reads the sensors and writes the commands through it only. Per I/O period the bench polls the
drivers, calls ``period(k)`` (t = k dt), then measures on the same sensor frame (``hil.meter``). For the
bench's '/loop' record the controller reports a few signals, attributes held between its updates;
``mode_name``, ``records`` and ``counts`` add what the bench's records and result show of it.
"""

from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np


class Controller(ABC):
    """The interface between the bench and a controller under test (see the module doc).

    Reported signals (two actuators, lift and tilt): ``x_ref`` the position reference it tracks [m],
    ``v_cst`` its velocity command [m/s], ``p_ref`` its supply pressure references of the two lines [Pa],
    ``mode_target`` and ``mode_actual`` its target and actual mode numbers (0 without modes).
    """

    def __init__(self, io):
        self.io = io
        self.x_ref = np.zeros(2)
        self.v_cst = np.zeros(2)
        self.p_ref = np.zeros(2)
        self.mode_target = self.mode_actual = (0, 0)

    @abstractmethod
    def period(self, k: int) -> None:
        """I/O period ``k``: read the sensor frame the drivers hold, send the commands."""

    def close(self) -> None:
        """The run is over (the bench stops calling ``period``)."""

    def mode_name(self, number: int) -> str:
        """The name of a mode number of ``mode_actual`` / ``mode_target``."""
        return "none"

    def records(self, k: int) -> dict[str, list]:
        """The controller's own records due after period ``k``: topic -> one message's values, flat in the
        order of the channel's fields (``recordings.channels``); empty when none is due."""
        return {}

    def counts(self) -> dict[str, int]:
        """Counters of the run for the bench's result (e.g. control steps taken and skipped)."""
        return {}

"""The valve driver stage of the I/O board: on/off coil commands to coil voltages with boost and hold.

Section 4.2: each DVS valve is driven with a 4 ms 48 V boost, then 12 V hold. The stage works on the
board's I/O period (1 ms), so the boost lasts a whole number of periods. Driver faults are injected here,
where they happen: ``no_boost`` (the hold voltage only: the valve never pulls in) and ``hold_lost``
(the boost, then nothing: the valve drops out).
"""

from __future__ import annotations

import numpy as np


class CoilDriveStage:
    """48 boost/hold drivers for the DVS coils (valve numbering of ``machine.layout``)."""

    def __init__(self, P: dict, io_period_s: float, n: int = 48):
        coil = P["dvs"]["coil"]
        self.boost_V = coil["boost_V"]
        self.hold_V = coil["hold_V"]
        self.boost_periods = max(1, int(round(coil["boost_s"] / io_period_s)))
        self.on = np.zeros(n, dtype=bool)
        self.periods_on = np.zeros(n, dtype=np.int64)
        self.no_boost = np.zeros(n, dtype=bool)
        self.hold_lost = np.zeros(n, dtype=bool)

    def command(self, on) -> None:
        """New on/off command for every valve (held until the next command)."""
        on = np.asarray(on, dtype=bool)
        self.periods_on[~on] = 0
        self.on = on.copy()

    def voltages(self) -> np.ndarray:
        """Coil voltages for the coming I/O period; advances the boost timers by one period."""
        boosting = self.on & (self.periods_on < self.boost_periods)
        v = np.where(boosting, self.boost_V, np.where(self.on, self.hold_V, 0.0))
        v = np.where(self.on & self.no_boost, self.hold_V, v)
        v = np.where(self.on & ~boosting & self.hold_lost, 0.0, v)
        self.periods_on[self.on] += 1
        return v

"""The valve driver stage of the I/O board: on/off coil commands to coil voltages with boost and hold.

Section 4.2: each DVS valve is driven with a 4 ms 48 V boost, then 12 V hold. The stage works on the
board's I/O period (1 ms), so the boost lasts a whole number of periods. Driver faults are injected here,
where they happen: ``no_boost`` (the hold voltage only: the valve never pulls in) and ``hold_lost``
(the boost, then nothing: the valve drops out).
"""

from __future__ import annotations

import numba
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

    def voltages(self, out: np.ndarray | None = None) -> np.ndarray:
        """Coil voltages for the coming I/O period (into ``out`` if given); advances the boost timers by one
        period."""
        if out is None:
            out = np.empty(self.on.size)
        _drive(self.on, self.periods_on, self.no_boost, self.hold_lost, self.boost_periods,
               float(self.boost_V), float(self.hold_V), out)
        return out


@numba.njit(cache=True)
def _drive(on, periods_on, no_boost, hold_lost, boost_periods, boost_V, hold_V, out):
    """Per driver: off 0 V; on, the boost for its first boost_periods, then the hold voltage; no_boost holds
    from the start, hold_lost gives 0 V after the boost."""
    for i in range(on.size):
        if not on[i]:
            out[i] = 0.0
            continue
        boosting = periods_on[i] < boost_periods
        if no_boost[i]:
            v = hold_V
        else:
            v = boost_V if boosting else hold_V
        if not boosting and hold_lost[i]:
            v = 0.0
        out[i] = v
        periods_on[i] += 1

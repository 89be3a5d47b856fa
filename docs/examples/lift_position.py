"""A position controller of one cylinder, the lift (docs/controllers.md, the second worked example).

Every 20 ms (the scenario's motion step, asked of the bench so that its timing faults act here): the lift's
position error e = x_ref - x. Beyond ``tolerance_m`` it opens one DFCU pair with a state that grows with
|e|: extending (the load pulls the lift out: lowering) PA and BT, retracting (raising: the rod side B
carries the load) PB and AT. The supply lines are held at ``p_supply_Pa`` by the bench's supply manager (the
thesis's DHPMS controller). The tilt is held: its valves stay closed.
"""

import numpy as np

from controllers.base import Controller, Param

PA, AT, PB, BT = 0, 6, 12, 18            # the first valve of each lift DFCU (valve a*24 + d*6 + bit)


class LiftPosition(Controller):
    valves = "dvs"
    params_schema = {
        "gain_per_mm": Param("number", 4.0, lo=0.0, lo_open=True, doc="DFCU state per mm of error"),
        "tolerance_m": Param("number", 0.001, lo=0.0, unit="m"),
        "p_supply_Pa": Param("number", 12.0e6, lo=2.0e6, hi=19.0e6, unit="Pa"),
    }

    def __init__(self, ctx):
        super().__init__(ctx)
        self.gain, self.tol, p_s = (ctx.params[k] for k in ("gain_per_mm", "tolerance_m", "p_supply_Pa"))
        self.every = max(1, round(ctx.motion_dt_s / ctx.dt_s))
        self.p_ref = np.full(2, p_s)
        self.supply = ctx.supply_manager()
        self.errors = ctx.channel("lift", {"e": "f8", "state": "i4"}, units={"e": "m"})

    def period(self, k):
        t = k * self.ctx.dt_s
        if k % self.every == 0 and self.ctx.take_step(t):
            e = self.ctx.reference.position(t)[0] - self.io.encoders.positions()[0]
            state = min(63, int(self.gain * abs(e) * 1e3)) if abs(e) > self.tol else 0
            on = np.zeros(48, dtype=bool)
            bits = [bool(state >> b & 1) for b in range(6)]
            for first in ((PA, BT) if e > 0 else (PB, AT)):
                on[first:first + 6] = bits
            self.io.valves.set_all(on)
            self.errors.write([e, state])
        self.supply.period(self.p_ref, np.zeros(2))

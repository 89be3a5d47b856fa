"""Hold still: every DVS valve closed, the DHPMS idle (docs/controllers.md, the first worked example).

The seat valves of a closed DVS hold the cylinders' oil, so the boom stays where it starts (it creeps
only by the valves' leakage): on a reference that holds (``trajectory.kind = "steps"``, ``step_mm = 0``) the
bench measures the creep as its tracking error. ``system.controller = "hold_still:HoldStill"`` with this
folder on PYTHONPATH.
"""

from controllers.base import Controller


class HoldStill(Controller):
    valves = "dvs"

    def period(self, k):
        if k == 0:
            self.io.valves.close_all()
            self.io.dhpms.idle()                       # every piston open to tank: the lines are not pumped up

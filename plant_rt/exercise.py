"""A fixed, pressure-independent exercise of the whole plant, for benchmarks and accuracy checks.

Every valve switches on a fixed time table (no feedback), so that runs at different integration steps
see the same valve events (a pressure-dependent switching rule would amplify round-off into different
trajectories). Port valves follow shaft-angle windows; the cylinders move back and forth on DFCU patterns that cycle every valve.
The DHPMS pumps to line A with pistons 0, 2, 4, to line B with 1 and 3, and motors from line A with 5.
"""

from __future__ import annotations

import math

import numpy as np

from machine import boom
from machine import layout as L
from plant_rt.coil_drive import CoilDriveStage
from plant_rt.plant import Plant

TWO_PI = 2.0 * math.pi


#: per piston: (port during the delivery stroke, port during the suction stroke); 0 A, 1 B, 2 T
STROKES = ((0, 2), (1, 2), (0, 2), (1, 2), (0, 2), (2, 0))


def dhpms_windows(plant: Plant, strokes=STROKES, precompression_deg=25.0, lead_deg=8.0) -> None:
    """Fixed port valve windows: each piston delivers to one port and fills from another, the line valves
    opening a fixed pre-compression (or decompression) angle after the dead centre."""
    u = plant.u
    pre, lead = math.radians(precompression_deg), math.radians(lead_deg)
    for i, (deliver, fill) in enumerate(strokes):
        bdc = (1.5 * math.pi - TWO_PI * i / L.N_PIST) % TWO_PI
        tdc = (bdc + math.pi) % TWO_PI
        k = 3 * i
        u[L.U_DH_MODE + k:L.U_DH_MODE + k + 3] = 0.0
        for port, start, end in ((deliver, bdc, tdc), (fill, tdc, bdc)):
            delay = 0.0 if port == 2 and deliver == fill else pre
            u[L.U_DH_MODE + k + port] = 2.0
            u[L.U_DH_ON + k + port] = (start + delay - lead) % TWO_PI
            u[L.U_DH_OFF + k + port] = (end - lead) % TWO_PI


def dvs_pattern(t: float) -> np.ndarray:
    """On/off command of all 48 DVS valves at time t: each cylinder goes out and back every 2 s, cycling
    through the DFCU bits, with some cross-flow so that every valve switches."""
    on = np.zeros(L.N_DVS, dtype=bool)
    phase = (t % 2.0) / 2.0
    extend = phase < 0.5
    for a in range(L.N_ACT):
        k = int(t / 0.25 + a) % 6
        bits = (k,)
        if (a == 0) == extend:
            pa, bt, cross = 0, 3, 2      # PA + BT, a little PB cross-flow
        else:
            pa, bt, cross = 2, 1, 0      # PB + AT, a little PA cross-flow
        for b in bits:
            on[a * 24 + pa * 6 + b] = True
            on[a * 24 + bt * 6 + (b + 3) % 6] = True       # outlet bit shifted: every valve switches, speeds stay moderate
        on[a * 24 + cross * 6 + (int(t / 0.5) % 2)] = True
    return on


class Exercise:
    """Drives a plant through the fixed exercise, one I/O period per ``step()``."""

    def __init__(self, plant: Plant):
        self.plant = plant
        # from mid-stroke, so that the exercise stays clear of the end stops whatever the geometry
        mid = [0.5 * plant.prm[L.P_CSTROKE + a] for a in range(L.N_ACT)]
        plant.set_pose(*boom.joints_from_cylinders(plant.geometry, mid[0], mid[1]))
        plant.initial_stored = plant.stored_energy()
        self.coils = CoilDriveStage(plant.P, plant.io_period)
        dhpms_windows(plant)
        self._last = None

    def step(self) -> None:
        p = self.plant
        cmd = dvs_pattern(p.t)
        if self._last is None or (cmd != self._last).any():
            self.coils.command(cmd)
            self._last = cmd
        p.inputs.coil_voltage = self.coils.voltages()
        p.step()

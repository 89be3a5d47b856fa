"""The plant's truth at the end of an I/O period as one flat vector (the '/plant/truth' channel's fields,
recordings.channels.PLANT_TRUTH_FIELDS, in order): what the recorder keeps next to what the sensors said.
Reads only the plant's public state (``plant.s`` by ``machine.layout``), never changes it."""

from __future__ import annotations

import numpy as np

from machine import layout as L
from recordings import channels as C

SLICES = C.field_slices(C.PLANT_TRUTH_FIELDS)
WIDTH = max(s.stop for s in SLICES.values())


class TruthSampler:
    """``sample(plant) -> np.ndarray`` (reused buffer). ``relief_open``: oil went through the relief valves
    (DHPMS, cylinders, lines) during the period; the fourth flag is any of them."""

    def __init__(self, plant):
        self.buf = np.zeros(WIDTH)
        self._relief_prev = plant.s[L.S_RELIEF:L.S_RELIEF + 3].copy()
        self._pvap = float(plant.prm[L.P_PVAP])
        self.relief_events = 0
        self._was_open = False

    def sample(self, plant) -> np.ndarray:
        s, b, S = plant.s, self.buf, SLICES
        b[S["t"]] = s[L.S_T]
        b[S["theta"]], b[S["omega"]], b[S["torque"]] = s[L.S_THETA], s[L.S_OMEGA], s[L.S_TORQUE]
        b[S["p_chamber"]] = s[L.S_P_CH:L.S_P_CH + L.N_PIST]
        b[S["p_line"]] = s[L.S_P_LINE:L.S_P_LINE + 2]
        p_cyl = s[L.S_P_CYL:L.S_P_CYL + 4]
        b[S["p_cyl"]] = p_cyl
        b[S["q"]], b[S["qd"]] = s[L.S_Q:L.S_Q + 2], s[L.S_QD:L.S_QD + 2]
        cyl = plant.cylinders()
        b[S["x_cyl"]], b[S["v_cyl"]] = cyl["x"], cyl["v"]
        b[S["tip"]] = plant.tip()
        b[S["q_line"]] = s[L.S_QL_DH:L.S_QL_DH + 2]
        b[S["q_cyl"]] = np.nan                       # not integrated per chamber by the kernel
        b[S["valve_opening"]] = np.concatenate([s[L.S_DV_Y:L.S_DV_Y + L.N_DVS], s[L.S_DH_Y:L.S_DH_Y + L.N_DHV]])
        b[S["coil_current"]] = s[L.S_COIL_I:L.S_COIL_I + L.N_DVS]
        b[S["E_PM"]] = s[L.S_E_PM]
        b[S["E_IN"]], b[S["E_OUT"]] = s[L.S_E_IN:L.S_E_IN + 2], s[L.S_E_OUT:L.S_E_OUT + 2]
        b[S["losses"]] = s[L.S_LOSS:L.S_LOSS + L.N_LOSS]
        b[S["stored"]] = np.nan                      # the stored-energy sum costs more than a period: at the end
        b[S["cavitating"]] = np.concatenate([p_cyl <= self._pvap + 1.0,
                                             s[L.S_P_CH:L.S_P_CH + L.N_PIST] <= self._pvap + 1.0])
        opened, any_open = self.relief(plant)
        b[S["relief_open"]] = (*opened, any_open)
        return b

    def relief(self, plant) -> tuple[np.ndarray, bool]:
        """Which relief valves passed oil during the period (DHPMS, cylinders, lines) and whether any did;
        counts the events (a relief opening after a period without)."""
        rel = plant.s[L.S_RELIEF:L.S_RELIEF + 3]
        opened = rel > self._relief_prev
        self._relief_prev = rel.copy()
        any_open = bool(opened.any())
        if any_open and not self._was_open:
            self.relief_events += 1
        self._was_open = any_open
        return opened, any_open

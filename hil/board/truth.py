"""The plant's truth at the end of an I/O period as one flat vector (the '/plant/truth' channel's fields,
recordings.channels.PLANT_TRUTH_FIELDS, in order): what the recorder keeps next to what the sensors said.
Reads only the plant's public state (``plant.s`` by ``machine.layout``), never changes it."""

from __future__ import annotations

import numpy as np

from machine import boom
from machine import layout as L
from recordings import channels as C

SLICES = C.field_slices(C.PLANT_TRUTH_FIELDS)
WIDTH = max(s.stop for s in SLICES.values())


class TruthSampler:
    """``sample(plant) -> np.ndarray`` (reused buffer). ``relief_open``: oil went through the relief valves
    (DHPMS, cylinders, lines) during the period; the fourth flag is any of them. The fields that are state
    entries are gathered with one precomputed index and the rest set in one assignment (this runs every I/O
    period in the plant process)."""

    def __init__(self, plant):
        self.buf = np.zeros(WIDTH)
        self._relief_prev = plant.s[L.S_RELIEF:L.S_RELIEF + 3].tolist()
        self._pvap = float(plant.prm[L.P_PVAP])
        self.relief_events = 0
        self._was_open = False
        S = SLICES
        pairs = [("t", L.S_T, 1), ("theta", L.S_THETA, 1), ("omega", L.S_OMEGA, 1), ("torque", L.S_TORQUE, 1),
                 ("p_chamber", L.S_P_CH, L.N_PIST), ("p_line", L.S_P_LINE, 2), ("p_cyl", L.S_P_CYL, 4),
                 ("q", L.S_Q, 2), ("qd", L.S_QD, 2), ("q_line", L.S_QL_DH, 2), ("coil_current", L.S_COIL_I, L.N_DVS),
                 ("E_PM", L.S_E_PM, 1), ("E_IN", L.S_E_IN, 2), ("E_OUT", L.S_E_OUT, 2), ("losses", L.S_LOSS, L.N_LOSS)]
        dst, src = [], []
        for name, first, n in pairs:
            sl = S[name]
            if sl.stop - sl.start != n:
                raise ValueError(f"/plant/truth field {name}: {sl.stop - sl.start} values, the state has {n}")
            dst += range(sl.start, sl.stop)
            src += range(first, first + n)
        vo = S["valve_opening"]
        dst += range(vo.start, vo.stop)
        src += [*range(L.S_DV_Y, L.S_DV_Y + L.N_DVS), *range(L.S_DH_Y, L.S_DH_Y + L.N_DHV)]
        # one gather over all the float fields (the ones that are no state entry take entry 0, then ``_rest``)
        cav = S["cavitating"]
        self._n_state = cav.start
        if sorted(dst) != [i for i in range(cav.start) if i not in self._computed(S)] or \
                S["relief_open"].start != cav.stop or WIDTH != S["relief_open"].stop:
            raise ValueError("/plant/truth fields: the floats first, then cavitating and relief_open")
        self._src = np.zeros(cav.start, dtype=np.intp)
        self._src[dst] = src
        self._cav = cav
        self._cav_src = np.array([*range(L.S_P_CYL, L.S_P_CYL + 4), *range(L.S_P_CH, L.S_P_CH + L.N_PIST)])
        # x_cyl, v_cyl, tip (computed), q_cyl (not integrated per chamber by the kernel), stored (its sum costs
        # more than a period: at the end) and relief_open, in one assignment
        self._rest = np.array([*range(S["x_cyl"].start, S["x_cyl"].stop), *range(S["v_cyl"].start, S["v_cyl"].stop),
                               *range(S["tip"].start, S["tip"].stop), *range(S["q_cyl"].start, S["q_cyl"].stop),
                               S["stored"].start, *range(S["relief_open"].start, S["relief_open"].stop)])
        self._nan = (np.nan,) * (S["q_cyl"].stop - S["q_cyl"].start + 1)
        self.buf[S["q_cyl"]] = np.nan
        self.buf[S["stored"]] = np.nan

    @staticmethod
    def _computed(S) -> set:
        return {i for name in ("x_cyl", "v_cyl", "tip", "q_cyl", "stored") for i in range(S[name].start, S[name].stop)}

    def sample(self, plant) -> np.ndarray:
        s, b = plant.s, self.buf
        np.take(s, self._src, out=b[:self._n_state], mode="clip")
        q1, q2 = s[L.S_Q], s[L.S_Q + 1]
        g = plant.geometry
        x1, j1, x2, j2 = boom.cylinder_positions(g, q1, q2)
        tip = boom.tip_position(g, q1, q2)
        b[self._cav] = s.take(self._cav_src) <= self._pvap + 1.0
        opened, any_open = self.relief(plant)
        b[self._rest] = np.array((x1, x2, j1 * s[L.S_QD], j2 * s[L.S_QD + 1], *tip, *self._nan, *opened, any_open),
                                 dtype=np.float64)
        return b

    def relief(self, plant) -> tuple[list[bool], bool]:
        """Which relief valves passed oil during the period (DHPMS, cylinders, lines) and whether any did;
        counts the events (a relief opening after a period without)."""
        rel = plant.s[L.S_RELIEF:L.S_RELIEF + 3].tolist()
        opened = [r > r0 for r, r0 in zip(rel, self._relief_prev)]
        self._relief_prev = rel
        any_open = any(opened)
        if any_open and not self._was_open:
            self.relief_events += 1
        self._was_open = any_open
        return opened, any_open

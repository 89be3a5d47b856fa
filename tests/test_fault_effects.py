"""Faults have their physical consequences in the closed loop (hil.lockstep, the in-process runner).

Medium circle, 100 kg, the first 4 s: a 1 s hold, then the lift extends (P->A through the PA valves, B->T)
while the tilt retracts; CCW the tilt retracts against a load that makes it draw from the supply through
both sides. The lift pulls (7.2): its rod side B carries the load, the piston side A stays near tank
pressure. Each fault is compared with the healthy run of the same path.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hil import scenario as S
from hil.lockstep import ClosedLoop
from machine import boom, params
from machine import faults as F
from machine import layout as L

P = params.load()
MOVING = 1.0                     # the reference starts moving after the 1 s hold


@functools.lru_cache(maxsize=None)
def run(faults: tuple[str, ...] = (), direction: str = "ccw", duration: float = 4.0):
    scn = S.load("circle", ["load.mass_kg=100", f"run.duration_s={duration}", f'trajectory.direction="{direction}"'])
    loop = ClosedLoop(scn.run_spec(P), P, faults=[F.parse_cli(f, i) for i, f in enumerate(faults)])
    return loop, loop.run()


def after(r, t0=MOVING):
    return r.t >= t0


def test_a_stuck_closed_pa_valve_lowers_the_reachable_extension_velocity():
    # lift.PA.3 is the largest PA valve the MBC opens on this path (bits 4 and 5 are not opened at these flows);
    # without it the remaining PA orifices pass less oil into A at the same line pressure, so the lift cannot
    # extend as fast; the MBC does not know the valve is stuck and keeps choosing states that need it
    _, healthy = run()
    _, stuck = run(("valve_stuck_closed:lift.PA.3@0",))
    v_h = healthy.log["v"][after(healthy), 0].max()
    v_s = stuck.log["v"][after(stuck), 0].max()
    assert v_s < 0.85 * v_h, (v_s, v_h)
    assert stuck.tracking()["lift_rms_mm"] > healthy.tracking()["lift_rms_mm"]


def test_a_stuck_open_at_valve_costs_the_chamber_pressure_and_energy():
    # lift extending: AT.5 open drains the A chamber the MBC fills from P, so A falls towards tank pressure
    # and P->A->T cross-flow is supplied for nothing (small here: the pulling lift keeps A at low pressure)
    _, healthy = run()
    _, stuck = run(("valve_stuck_open:lift.AT.5@1",))
    window = after(healthy, 1.5)
    assert stuck.log["pA"][window, 0].mean() < healthy.log["pA"][window, 0].mean() - 0.1e6
    assert stuck.energy["E_PM"] > healthy.energy["E_PM"]
    # CW the tilt's A chamber is supplied while it moves: with AT.5 open the cross-flow P->A->T at supply
    # pressure costs a large part of the DHPMS's work, and the tilt loses its track
    _, healthy_ccw = run(direction="cw")
    _, tilt = run(("valve_stuck_open:tilt.AT.5@1",), "cw")
    assert tilt.energy["E_PM"] > 1.3 * healthy_ccw.energy["E_PM"]
    assert tilt.energy["E_IN"] > 1.5 * healthy_ccw.energy["E_IN"]          # the extra work leaves through the line
    assert tilt.tracking()["tilt_rms_mm"] > 2 * healthy_ccw.tracking()["tilt_rms_mm"]


def test_a_stuck_open_bt_valve_lets_the_pulling_lift_run_away():
    # B holds the load: open to tank it loses its pressure and the load pulls the lift out whatever the MBC
    # commands; the position error grows to tens of mm and the DHPMS works against the leak
    _, healthy = run()
    _, stuck = run(("valve_stuck_open:lift.BT.5@1",))
    window = after(healthy, 1.5)
    # pB falls only as far as the flow out through BT.5 needs (Q = v A_B at the runaway velocity), so the
    # velocity is the clearer sign: the lift extends several times faster than its reference asks
    assert stuck.log["pB"][window, 0].mean() < healthy.log["pB"][window, 0].mean() - 0.5e6
    assert stuck.log["v"][window, 0].max() > 3 * healthy.log["v"][window, 0].max()
    assert stuck.tracking()["lift_max_mm"] > 50.0 > 5 * healthy.tracking()["lift_max_mm"]
    assert stuck.energy["E_PM"] > 1.5 * healthy.energy["E_PM"]


def test_a_load_change_raises_the_lift_rod_side_pressure_by_the_static_force_over_the_area():
    # during the hold the lift is locked by its closed valves: the extra 150 kg pulls on the oil, and the
    # chamber pressures carry the change of the static cylinder force (within friction, averaged over the
    # boom's oscillation): B rises, A (a small oil volume behind a rod pulled out by a mm) falls towards tank
    loop, healthy = run(duration=1.0)
    _, heavy = run(("load_change@0.2,mass_kg=250",), duration=1.0)
    window = healthy.t >= 0.5
    g = boom.geometry_vector(P)
    q1, q2 = boom.joints_from_cylinders(g, *loop.traj(0.0))
    dF = boom.static_cylinder_forces(P, q1, q2, 250.0)[0] - boom.static_cylinder_forces(P, q1, q2, 100.0)[0]
    a_a, a_b = loop.plant.prm[L.P_AA], loop.plant.prm[L.P_AB]

    def force(r):
        return (r.log["pA"][window, 0] * a_a - r.log["pB"][window, 0] * a_b).mean()
    assert dF < 0.0                                                           # more load, more pull
    # within static friction (eq. 6's Fs and its load term on the heavier pull), plus 10 % for an average over a
    # window that is not a whole number of the boom's oscillation periods (the load change sets it ringing at
    # its ~3 Hz)
    fr = P["cylinders"]["friction"]
    stick = fr["Fs_N"] + fr["load_coefficient"] * abs(force(heavy))
    assert force(heavy) - force(healthy) == pytest.approx(dF, abs=stick + 0.1 * abs(dF))
    dp_b = heavy.log["pB"][window, 0].mean() - healthy.log["pB"][window, 0].mean()
    assert 0.6 * -dF / a_b < dp_b < -dF / a_b
    assert np.abs(heavy.log["x"][window, 0] - healthy.log["x"][window, 0]).max() < 2e-3   # held in place

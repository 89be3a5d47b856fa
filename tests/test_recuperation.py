"""Recuperation and transformation on the closed loop (thesis 7.2, Fig. 52-53; 6.2).

With independent supply pressures the tilt DVS runs the recuperative PPr mode (A->P, P->B) while its load
compresses it during a retraction, and the DHPMS motors from the tilt line while it pumps into the lift
line at another pressure: power is transformed from one actuator line to the other. With a common supply
the mode logic proposes PPr but the lift's higher pressure makes it infeasible (6.2). The DVS needs less
supply flow than proportional valves on the same circle thanks to its differential modes (7.2).

The plant's own accounts are the truth here: the mean DHPMS-to-line flow of each I/O period and the
hydraulic energy fed to each line (p Q at the DHPMS ports), recorded after every board step.
"""

import math

import numpy as np
import pytest

from controllers.mbc.variants import MBC_ORIG
from hil.lockstep import ClosedLoop, RunSpec
from machine import layout as L
from machine import params

P = params.load()
PPR = MBC_ORIG.number("PPr")
# 200 kg (the heaviest load of Table 7) on the medium CW circle: the tilt starts retracting under the
# compression of plant_rt/boom_design.py's constraint 6
CASE = dict(load_kg=200.0, speed="medium", direction="cw", hold_s=0.5)


def run_with_plant_accounts(spec):
    """Closed loop; returns the result, the plant's DHPMS-to-line flows [m^3/s] and the per-period
    increments of the energy fed to each line [J], one row per I/O period like ``Result.log``."""
    loop = ClosedLoop(spec, P)
    flows, energy = [], []
    step = loop.board.step

    def step_and_book():
        raw = step()
        s = loop.plant.s
        flows.append(s[L.S_QL_DH:L.S_QL_DH + 2].copy())
        energy.append(s[L.S_E_IN:L.S_E_IN + 2].copy())
        return raw

    loop.board.step = step_and_book
    r = loop.run()
    e = np.array(energy)
    return r, np.array(flows), np.diff(np.vstack([np.zeros((1, 2)), e]), axis=0)


@pytest.fixture(scope="module")
def dvs_2ps():
    return run_with_plant_accounts(RunSpec(controller="mbc_orig", supply="independent", **CASE))


def test_tilt_recuperates_in_ppr_while_the_dhpms_transforms_into_the_lift_line(dvs_2ps):
    r, q, de = dvs_2ps
    dt = r.t[1] - r.t[0]
    ppr = r.log["mode_a"][:, 1] == PPR
    assert ppr.sum() * dt > 0.5, f"tilt in PPr for {ppr.sum() * dt:.2f} s"
    assert not np.any(r.log["mode_a"][:, 0] == PPR), "7.2 a: the lift retracts in TPr, never in PPr"
    # during PPr the tilt returns oil to its line: the DHPMS motors from line 2 and the line gives energy
    # to the pistons, while it pumps into line 1 at a higher pressure (transformation)
    q_ppr, p_ppr = q[ppr].mean(axis=0), r.log["p_line"][ppr].mean(axis=0)
    assert q_ppr[1] < 0.0 < q_ppr[0], f"DHPMS flow into the lines during PPr {q_ppr * 6e4} l/min"
    assert de[ppr, 1].sum() < 0.0 < de[ppr, 0].sum(), f"energy into the lines during PPr {de[ppr].sum(axis=0)} J"
    assert p_ppr[0] > p_ppr[1] + 1e6, f"line pressures during PPr {p_ppr / 1e6} MPa"
    # the flow meters see the same direction of flow as the plant (7.3 measurement chain)
    measured = r.log["q_line"][ppr].mean(axis=0)
    assert measured[1] < 0.0 < measured[0]
    # the meters' flow is a 10 ms window of counted volume: at each edge of a PPr interval the window holds
    # up to one DHPMS stroke (5 cm^3) of the flow outside it, against the ~1 l/min mean of the motoring line
    edges = int(np.abs(np.diff(ppr.astype(int))).sum())
    pis = P["dhpms"]["pistons"]
    stroke = math.pi / 4 * pis["diameter_m"] ** 2 * pis["stroke_m"]
    assert measured == pytest.approx(q_ppr, rel=0.1, abs=edges * stroke / (ppr.sum() * dt))


def test_common_supply_proposes_ppr_but_cannot_use_it():
    # 6.2: "With only one supply pressure, the mode-choosing logic proposes the regenerative differential
    # mode. Because the supply pressure is too high, by the demand of the other actuator the mode cannot be
    # chosen as the actual one."
    r = ClosedLoop(RunSpec(controller="mbc_orig", supply="common", **CASE), P).run()
    dt = r.t[1] - r.t[0]
    target, actual = r.log["mode_t"][:, 1] == PPR, r.log["mode_a"][:, 1] == PPR
    assert target.sum() * dt > 0.5
    assert actual.sum() < 0.1 * target.sum()


def test_dvs_needs_less_supply_flow_than_proportional_valves(dvs_2ps):
    # 7.2: "The DVS is utilizing differential modes, which require less flow than the inflow-outflow modes
    # used constantly by the proportional valves." Same circle, load and independent supplies.
    r_dvs, q_dvs, _ = dvs_2ps
    r_prop, q_prop, _ = run_with_plant_accounts(RunSpec(controller="proportional", supply="independent", **CASE))
    dt = r_dvs.t[1] - r_dvs.t[0]
    v_dvs, v_prop = q_dvs.sum() * dt, q_prop.sum() * dt
    assert v_dvs < 0.8 * v_prop, f"net DHPMS delivery: DVS {v_dvs * 1e3:.2f} dm^3, proportional {v_prop * 1e3:.2f} dm^3"
    differential = np.isin(r_dvs.log["mode_a"], [MBC_ORIG.number("PPe"), PPR])
    assert differential.any(axis=0).all(), "both DVSs use a differential mode"

"""DVS valve actuation (sections 4.2, 6.1.4): coil drive, delays and movement times, driver faults."""

import numpy as np
import pytest

from machine import layout as L
from machine import params
from plant_rt.coil_drive import CoilDriveStage
from plant_rt.plant import Plant, PlantConfig

P = params.load()
DYN = P["dvs"]["dynamics"]
V = 5                                     # lift PA, bit 5


def run_valve(on_ms, total_ms, no_boost=False, hold_lost=False):
    p = Plant(PlantConfig())
    coils = CoilDriveStage(P, p.io_period)
    coils.no_boost[V] = no_boost
    coils.hold_lost[V] = hold_lost
    y, cur = [], []
    for k in range(total_ms):
        cmd = np.zeros(48, dtype=bool)
        cmd[V] = k < on_ms
        coils.command(cmd)
        p.inputs.coil_voltage = coils.voltages()
        p.step()
        y.append(p.s[L.S_DV_Y + V])
        cur.append(p.s[L.S_COIL_I + V])
    return np.array(y), np.array(cur)


def first_time(mask):
    return (np.argmax(mask) + 1) * 1e-3 if mask.any() else None


def test_nominal_drive_switches_with_the_thesis_times():
    y, cur = run_valve(on_ms=40, total_ms=80)
    t_start = first_time(y > 0)               # end of the opening delay (within one 1 ms sample)
    t_open = first_time(y > 1.0 - 1e-3)
    assert t_open - 1e-3 < DYN["delay_open_s"] + DYN["move_open_s"] <= t_open + 1e-9
    assert DYN["delay_open_s"] <= t_start <= DYN["delay_open_s"] + 1e-3
    closing = y[40:]
    t_close_start = first_time(closing < 1.0)
    t_closed = first_time(closing < 1e-3)
    assert DYN["delay_close_s"] <= t_close_start <= DYN["delay_close_s"] + 1e-3
    assert t_closed - 1e-3 < DYN["delay_close_s"] + DYN["move_close_s"] <= t_closed + 1e-9
    coil = P["dvs"]["coil"]
    # 12 V hold current R = 12 ohm -> 1 A steady state while held
    assert cur[39] == pytest.approx(coil["hold_V"] / coil["resistance_ohm"], rel=1e-3)


def test_no_boost_never_opens():
    y, cur = run_valve(on_ms=40, total_ms=60, no_boost=True)
    assert y.max() == 0.0
    assert cur.max() < P["dvs"]["coil"]["i_pull_A"]


def test_hold_lost_drops_out_after_the_boost():
    y, cur = run_valve(on_ms=60, total_ms=60, hold_lost=True)
    coil = P["dvs"]["coil"]
    assert cur.max() >= coil["i_pull_A"]         # the boost pulled the armature in ...
    assert cur[-1] < coil["i_drop_A"]            # ... without hold the current fell below drop-out ...
    assert y[-1] == 0.0                          # ... and the valve is closed


def test_stuck_and_slow_valve_inputs():
    p = Plant(PlantConfig())
    coils = CoilDriveStage(P, p.io_period)
    p.inputs.valve_stuck[V + 1] = 1.0          # lift PA bit ... stuck open
    p.u[L.U_XDELAY + V] = 5e-3                 # bit 5 slow by 5 ms
    cmd = np.zeros(48, dtype=bool)
    cmd[V] = True
    coils.command(cmd)
    ys = []
    for _ in range(30):
        p.inputs.coil_voltage = coils.voltages()
        p.step()
        ys.append(p.s[L.S_DV_Y + V])
    assert p.s[L.S_DV_Y + V + 1] == 1.0
    assert DYN["delay_open_s"] + 5e-3 <= first_time(np.array(ys) > 0) <= DYN["delay_open_s"] + 6e-3

"""The production step is accurate: fixed valve events, compared with a 1 us reference run."""

import numpy as np
import pytest

from machine import layout as L
from machine import params
from plant_rt.exercise import Exercise
from plant_rt.plant import Plant, PlantConfig

STEP = params.load()["simulation"]["integration"]["step_s"]


def trace(step_s, seconds=0.8):
    p = Plant(PlantConfig(step_s=step_s, line_gauge_Pa=8e6))
    ex = Exercise(p)
    rows = []
    for _ in range(int(seconds / p.io_period)):
        ex.step()
        s = p.s
        rows.append(np.concatenate([s[L.S_P_LINE:L.S_P_LINE + 2], s[L.S_P_CYL:L.S_P_CYL + 4],
                                    s[L.S_P_CH:L.S_P_CH + 6], p.cylinders()["x"]]))
    return np.array(rows)


@pytest.fixture(scope="module")
def reference():
    return trace(1e-6)


def rms(a):
    return np.sqrt((a ** 2).mean(axis=0))


def test_production_step_against_1us_reference(reference):
    run = trace(STEP)
    d = run - reference
    lines, cyl, dhpms, x = rms(d[:, 0:2]), rms(d[:, 2:6]), rms(d[:, 6:12]), np.abs(d[:, 12:14]).max(axis=0)
    msg = (f"step {STEP * 1e6:.0f} us: lines {lines.max() / 1e6:.4f}, cylinder chambers {cyl.max() / 1e6:.4f}, "
           f"DHPMS chambers {dhpms.max() / 1e6:.4f} MPa RMS, positions {x.max() * 1e3:.4f} mm max")
    print(msg)
    assert lines.max() < 0.1e6, msg
    assert cyl.max() < 0.1e6, msg
    assert dhpms.max() < 0.3e6, msg
    assert x.max() < 0.1e-3, msg
    # the run moved: pressures and positions really changed
    assert np.ptp(reference[:, 12:14], axis=0).min() > 5e-3
    assert np.ptp(reference[:, 6:12]) > 5e6

"""In-situ calibration of the proportional valves' command-to-velocity maps (thesis 5.2, Fig. 26).

As in the lab, the maps are measured on the machine itself rather than on a valve test bench: with the
DHPMS holding the supply line at a fixed pressure, each actuator is driven at a series of spool commands in
both directions from mid-stroke, and its steady velocity is read from the encoder driver. The result is
what the proportional valve controller inverts.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from controllers.dhpms import DHPMSController
from controllers.prop_valve import VelocityMap
from drivers.memory import InMemoryIO
from hil import params
from plant_rt import boom
from plant_rt.board import MockIOBoard
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard


def measure_velocity(P: dict, actuator: int, command: float, load_kg: float = 100.0, seed: int = 0) -> float:
    """Steady velocity [m/s] of one actuator at one spool command, the other valve centred."""
    c = P["control"]["proportional"]
    plant = Plant(PlantConfig(valves="proportional", supply="independent", load_kg=load_kg), P)
    g = plant.geometry
    mid = [0.5 * P["cylinders"]["lift"]["stroke_m"], 0.5 * P["cylinders"]["tilt"]["stroke_m"]]
    start = list(mid)
    start[actuator] += -0.2 * math.copysign(1.0, command) * (P["cylinders"]["lift"]["stroke_m"] if actuator == 0
                                                             else P["cylinders"]["tilt"]["stroke_m"])
    plant.set_pose(*boom.joints_from_cylinders(g, start[0], start[1]))
    board = MockIOBoard(plant, SensorBoard(P, seed))
    io = InMemoryIO(board)
    for name, x in zip(("encoder.lift", "encoder.tilt"), plant.cylinders()["x"]):
        io.encoders.set_reference(name, float(x))
    dh = DHPMSController(P, common_supply=False)
    ref = np.full(2, c["map_supply_gauge_Pa"])
    n_settle = int(c["map_settle_s"] / plant.io_period)
    n_meas = int(c["map_measure_s"] / plant.io_period)
    x_start = None
    cmd = np.zeros(2)
    for k in range(int(0.3 / plant.io_period) + n_settle + n_meas):
        io.poll()
        p = io.pressures.read_array()
        angle = io.torque_speed.angle()
        if not math.isnan(angle) and dh.update(angle, io.torque_speed.speed(), p[0:2], ref, np.zeros(2), p[6]):
            io.dhpms.set_windows(dh.cmd.mode, dh.cmd.on, dh.cmd.off)
        if k == int(0.3 / plant.io_period):          # the lines are up: open the valve
            cmd[actuator] = command
            io.prop.set_all(cmd)
        if k == int(0.3 / plant.io_period) + n_settle:
            x_start = io.encoders.positions()[actuator]
        board.step()
    return (io.encoders.positions()[actuator] - x_start) / (n_meas * plant.io_period)


@functools.lru_cache(maxsize=4)
def _maps_cached(key: str) -> tuple:
    P = params.load()
    cmds = P["control"]["proportional"]["map_commands"]
    maps = []
    for a in range(2):
        c = np.array(sorted([-u for u in cmds] + list(cmds)))
        v = np.array([measure_velocity(P, a, float(u)) for u in c])
        maps.append(VelocityMap(c, v))
    return tuple(maps)


def velocity_maps(P: dict | None = None) -> list[VelocityMap]:
    """The maps of both actuators, measured once per process for the default parameters."""
    if P is not None and P != params.load():
        cmds = P["control"]["proportional"]["map_commands"]
        maps = []
        for a in range(2):
            c = np.array(sorted([-u for u in cmds] + list(cmds)))
            maps.append(VelocityMap(c, np.array([measure_velocity(P, a, float(u)) for u in c])))
        return maps
    return list(_maps_cached("default"))

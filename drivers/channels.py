"""The channel catalogue the drivers are written against: names, orders and numbering of the boards' I/O.

This is the drivers' copy of the boards' interface contract (as a DBC file is for a CAN bus): it imports
nothing from the plant, so a driver process needs no plant code. ``plant_rt.sensors`` builds the same lists
from ``plant_rt.layout``; tests/test_drivers.py checks that both ends agree.

Valve numbering: DVS valve ``a*24 + d*6 + k`` (actuator a: 0 lift, 1 tilt; DFCU d: 0 PA, 1 AT, 2 PB, 3 BT;
bit k, 0 = smallest orifice). DHPMS port valve ``i*3 + j`` (piston i 0..5; port j: 0 line A, 1 line B, 2 tank).
"""

from __future__ import annotations

ACTUATORS = ("lift", "tilt")
DFCUS = ("PA", "AT", "PB", "BT")
BITS = 6
N_VALVES = len(ACTUATORS) * len(DFCUS) * BITS        # 48
PISTONS = 6
PORTS = ("A", "B", "T")
N_PORT_VALVES = PISTONS * len(PORTS)                # 18

PRESSURE_NAMES = ("pressure.line.A", "pressure.line.B", "pressure.lift.A", "pressure.lift.B",
                  "pressure.tilt.A", "pressure.tilt.B", "pressure.tank")
ENCODER_NAMES = ("encoder.lift", "encoder.tilt")
FLOW_NAMES = ("flow.line.A", "flow.line.B")
TORQUE_NAME = "torque.shaft"
SPEED_NAME = "speed.shaft"
TEMPERATURE_NAMES = ("temperature.oil.tank", "temperature.oil.return")
COIL_NAMES = tuple(f"coil.{a}.{d}.{k}" for a in ACTUATORS for d in DFCUS for k in range(BITS))
SENSOR_NAMES = (PRESSURE_NAMES + ENCODER_NAMES + FLOW_NAMES + (TORQUE_NAME, SPEED_NAME)
                + TEMPERATURE_NAMES + COIL_NAMES)


def valve_index(actuator: str | int, dfcu: str | int, bit: int) -> int:
    """DVS valve number of (actuator, DFCU, bit); names or indices."""
    a = ACTUATORS.index(actuator) if isinstance(actuator, str) else int(actuator)
    d = DFCUS.index(dfcu) if isinstance(dfcu, str) else int(dfcu)
    if not (0 <= a < len(ACTUATORS) and 0 <= d < len(DFCUS) and 0 <= bit < BITS):
        raise IndexError(f"no DVS valve ({actuator}, {dfcu}, {bit})")
    return a * len(DFCUS) * BITS + d * BITS + bit


def port_index(piston: int, port: str | int) -> int:
    """DHPMS port valve number of (piston, port); port 'A', 'B', 'T' or 0..2."""
    j = PORTS.index(port) if isinstance(port, str) else int(port)
    if not (0 <= piston < PISTONS and 0 <= j < len(PORTS)):
        raise IndexError(f"no DHPMS port valve ({piston}, {port})")
    return piston * len(PORTS) + j


def lookup(name: str | int, names: tuple[str, ...], prefix: str = "") -> int:
    """Index of a channel by full name, short name (without ``prefix``) or index."""
    if isinstance(name, (int,)) and not isinstance(name, bool):
        if not 0 <= name < len(names):
            raise IndexError(f"channel index {name} out of range 0..{len(names) - 1}")
        return name
    for candidate in (name, prefix + name):
        if candidate in names:
            return names.index(candidate)
    raise KeyError(f"unknown channel {name!r}; channels: {', '.join(names)}")

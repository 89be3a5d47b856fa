"""The machine's catalogue: every actuator, DFCU, valve, piston, port, line, sensor and loss place, once.

The contract both sides of the board are written against (thesis 4.2-4.4, Fig. 19-20; REFERENCE section 4):
the plant's arrays, the CAN frames, the drivers, the recordings and the fault targets all take their names,
orders and sizes from here.

Valve numbering: DVS valve ``a*24 + d*6 + k`` (actuator a: 0 lift, 1 tilt; DFCU d: 0 PA, 1 AT, 2 PB, 3 BT;
bit k, 0 = smallest orifice). DHPMS port valve ``i*3 + j`` (piston i 0..5 = pistons 1..6; port j: 0 line A,
1 line B, 2 tank); in arrays of all 66 on/off valves the port valves follow the 48 DVS valves. Cylinder chambers
``2*a + c`` (c = 0 A side, 1 B side); supply lines 0 = A, 1 = B.
"""

from __future__ import annotations

# ---- the hydraulic circuit ---------------------------------------------------------------------------------
ACTUATORS = ("lift", "tilt")
DFCUS = ("PA", "AT", "PB", "BT")          # the DVS's four DFCUs: supply->A, A->tank, supply->B, B->tank
BITS = 6                                  # on/off valves per DFCU (Appendix B)
PISTONS = 6                               # DHPMS pistons (4.1)
PORTS = ("A", "B", "T")                   # DHPMS port valves per piston: line A, line B, tank
LINES = ("A", "B")                        # the two independent supply lines
N_ACT = len(ACTUATORS)
N_DFCU = len(DFCUS)
N_DVS = N_ACT * N_DFCU * BITS             # 48 DVS valves
N_PORT_VALVES = PISTONS * len(PORTS)      # 18 DHPMS port valves
N_ON_OFF = N_DVS + N_PORT_VALVES          # 66 on/off valves
N_LINES = len(LINES)
N_CYL_CH = 2 * N_ACT                      # cylinder chambers
VALVE_TYPES = ("dvs", "proportional")     # the two valve systems (DVS 4.3, proportional valves 6.1.5 / 7.3)
SUPPLY_TYPES = ("independent", "common")  # two independent supply lines, or both actuators on line A (7.3)

#: every on/off valve, as the fault targets and the recordings spell them
DVS_VALVE_NAMES = tuple(f"{a}.{d}.{k}" for a in ACTUATORS for d in DFCUS for k in range(BITS))
PORT_VALVE_NAMES = tuple(f"dhpms.{i + 1}.{p}" for i in range(PISTONS) for p in PORTS)
VALVE_NAMES = DVS_VALVE_NAMES + PORT_VALVE_NAMES

# ---- where energy is dissipated (J), booked per place by the plant -----------------------------------------
LOSS_NAMES = (
    "dhpms_valves_A", "dhpms_valves_B", "dhpms_valves_T", "dhpms_relief", "dhpms_leakage", "dhpms_friction",
    "lift_PA", "lift_AT", "lift_PB", "lift_BT", "tilt_PA", "tilt_AT", "tilt_PB", "tilt_BT",
    "lift_compensator", "tilt_compensator", "valve_leakage", "anti_cavitation", "cylinder_relief",
    "line_relief", "line_leak", "lift_friction", "tilt_friction", "lift_end_stop", "tilt_end_stop",
)
N_LOSS = len(LOSS_NAMES)

# ---- the boards' sensor channels (Table 1) -----------------------------------------------------------------
PRESSURE_NAMES = ("pressure.line.A", "pressure.line.B", "pressure.lift.A", "pressure.lift.B",
                  "pressure.tilt.A", "pressure.tilt.B", "pressure.tank")
ENCODER_NAMES = ("encoder.lift", "encoder.tilt")
FLOW_NAMES = ("flow.line.A", "flow.line.B")
TORQUE_NAME = "torque.shaft"
SPEED_NAME = "speed.shaft"
TEMPERATURE_NAMES = ("temperature.oil.tank", "temperature.oil.return")
#: coil current read-back of DVS valve a*24 + d*6 + k
COIL_NAMES = tuple(f"coil.{v}" for v in DVS_VALVE_NAMES)
SENSOR_NAMES = (PRESSURE_NAMES + ENCODER_NAMES + FLOW_NAMES + (TORQUE_NAME, SPEED_NAME)
                + TEMPERATURE_NAMES + COIL_NAMES)
#: counter inputs (quadrature counts with edge times): encoders, flow meters, the speed pick-up
COUNTER_NAMES = ENCODER_NAMES + FLOW_NAMES + (SPEED_NAME,)

#: what a sensor fault's bias / noise acts on, per sensor (gain is a factor on the same measurand)
SENSOR_UNITS = {
    **{n: "Pa (gauge pressure)" for n in PRESSURE_NAMES},
    **{n: "m (cylinder position; gain scales the travel since the board started)" for n in ENCODER_NAMES},
    **{n: "m^3/s (flow, integrated by the meter)" for n in FLOW_NAMES},
    TORQUE_NAME: "N m",
    SPEED_NAME: "rad/s (shaft speed, integrated into the pulse count; gain scales the angle increments)",
    **{n: "degC" for n in TEMPERATURE_NAMES},
    **{n: "A (coil current)" for n in COIL_NAMES},
}


def valve_index(actuator: str | int, dfcu: str | int, bit: int) -> int:
    """DVS valve number of (actuator, DFCU, bit); names or indices."""
    a = ACTUATORS.index(actuator) if isinstance(actuator, str) else int(actuator)
    d = DFCUS.index(dfcu) if isinstance(dfcu, str) else int(dfcu)
    if not (0 <= a < N_ACT and 0 <= d < N_DFCU and 0 <= bit < BITS):
        raise IndexError(f"no DVS valve ({actuator}, {dfcu}, {bit})")
    return a * N_DFCU * BITS + d * BITS + bit


def port_index(piston: int, port: str | int) -> int:
    """DHPMS port valve number of (piston, port); port 'A', 'B', 'T' or 0..2."""
    j = PORTS.index(port) if isinstance(port, str) else int(port)
    if not (0 <= piston < PISTONS and 0 <= j < len(PORTS)):
        raise IndexError(f"no DHPMS port valve ({piston}, {port})")
    return piston * len(PORTS) + j


def lookup(name: str | int, names: tuple[str, ...], prefix: str = "") -> int:
    """Index of a channel by full name, short name (without ``prefix``) or index."""
    if isinstance(name, int) and not isinstance(name, bool):
        if not 0 <= name < len(names):
            raise IndexError(f"channel index {name} out of range 0..{len(names) - 1}")
        return name
    for candidate in (name, prefix + name):
        if candidate in names:
            return names.index(candidate)
    raise KeyError(f"unknown channel {name!r}; channels: {', '.join(names)}")

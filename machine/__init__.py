"""The contract of the bench: what the emulated machine, its boards, the drivers, the controllers and the
recordings agree on, and nothing else of the project.

* ``params`` and ``data/*.toml``: every parameter of the thesis's machine, with its section named;
* ``catalogue``: the machine's actuators, DFCUs, valves, sensors and loss places, with their numbering;
* ``layout``: the plant's flat state / input / output arrays (named slots);
* ``frames``: the board's frame types (``RawFrame`` sensors out, ``ActuatorCommands`` in);
* ``boom``: the boom's geometry, kinematics and rigid-body model (thesis 6.1.1, eq. 10);
* ``calibration``: the transducers' datasheets, raw codes <-> physical units;
* ``can``: the bus catalogue (``catalogue.dbc``) and its codec; ``modbus``: the slow I/O's register map;
* ``faults``: the fault specification (kinds, targets, parameters, schedules).

Imports nothing of the project: everything else stands on it (the import-linter contracts in pyproject.toml).
"""

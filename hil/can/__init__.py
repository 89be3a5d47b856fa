"""The bench bus's transport: CAN FD frames of the bus catalogue (``machine.can``) carried over Eclipse Zenoh.

* ``hil.can.zenoh_bus.ZenohBus``: the python-can interface ``zenoh`` (``can.Bus(interface="zenoh")``);
* ``hil.can.config``: where sessions listen and connect (loopback by default);
* ``hil.can.stats``: bus statistics and the load of a run's frames on a real CAN FD bus;
* ``hil.can.netem``: bus faults (drop, delay, corrupt, ...).

See docs/bus.md. Importing this package imports neither Zenoh nor python-can.
"""

DEFAULT_CHANNEL = "hil/can0"

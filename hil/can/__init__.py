"""The bench bus: CAN FD frames of one catalogue (``catalogue.dbc``) carried over Eclipse Zenoh.

* ``hil.can.zenoh_bus.ZenohBus``: the python-can interface ``zenoh`` (``can.Bus(interface="zenoh")``);
* ``hil.can.config``: where sessions listen and connect (loopback by default);
* ``hil.can.catalogue``: the frame table the DBC file is generated from; ``load()`` reads the DBC;
* ``hil.can.codec``: frames <-> ``RawFrame`` / ``ActuatorCommands``;
* ``hil.can.stats``: bus load of CAN FD frames.

See docs/bus.md. Importing this package imports neither Zenoh nor python-can.
"""

DEFAULT_CHANNEL = "hil/can0"

"""The bench bus's catalogue: the frame table, the DBC file written from it, the codec both ends use, and a
frame's time on the bus. Transport (Zenoh) is in ``hil.can``."""

"""The mock I/O board on its transports: the CAN board (``can_board``), the Modbus TCP server of the slow I/O
(``modbus_server``) and the plant truth sampled for the recording (``truth``)."""

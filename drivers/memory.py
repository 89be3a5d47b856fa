"""The in-memory backend: every driver interface bound to a ``plant_rt.board.MockIOBoard`` in this process.

Reads take the board's latest raw frame (``board.raw``, a ``plant_rt.sensors.RawFrame``); writes change the
board's held commands (read-modify-write of ``board.commands``) through ``board.apply``. Nothing here touches
the plant: decoding and estimation are the interfaces' (drivers/base.py), exactly as for the CAN backend.
"""

from __future__ import annotations

import copy

import numpy as np

from drivers import base
from machine.frames import ActuatorCommands


class _Link:
    """The board, its latest frame, and the command writer shared by the backends of one InMemoryIO."""

    def __init__(self, board):
        self.board = board

    def frame(self):
        raw = self.board.raw
        if raw is None:
            raise RuntimeError("the board has no sensor board: build it as MockIOBoard(plant, SensorBoard(P, seed))")
        return raw

    def write(self, **fields) -> None:
        old = self.board.commands
        cmd = ActuatorCommands(valves_on=old.valves_on.copy(), spool=np.array(old.spool, dtype=float),
                               dhpms_mode=np.array(old.dhpms_mode, dtype=float),
                               dhpms_on=np.array(old.dhpms_on, dtype=float),
                               dhpms_off=np.array(old.dhpms_off, dtype=float), speed_ref=old.speed_ref)
        for k, v in fields.items():
            setattr(cmd, k, copy.copy(v))
        self.board.apply(cmd)


class MemoryPressureTransducers(base.PressureTransducers):
    def __init__(self, link: _Link, datasheet):
        super().__init__(datasheet)
        self._link = link

    def _read_codes(self):
        f = self._link.frame()
        return f.t_us, f.pressure_code


class MemoryEncoders(base.Encoders):
    def __init__(self, link: _Link, datasheet):
        super().__init__(datasheet)
        self._link = link

    def _read_counters(self):
        f = self._link.frame()
        return f.t_us, f.encoder_count, f.encoder_edge_us


class MemoryTorqueSpeedSensor(base.TorqueSpeedSensor):
    def __init__(self, link: _Link, datasheet):
        super().__init__(datasheet)
        self._link = link

    def _read_raw(self):
        f = self._link.frame()
        return (f.t_us, int(f.torque_code), int(f.shaft_count), int(f.shaft_edge_us), int(f.shaft_index_count),
                int(f.shaft_index_us))


class MemoryFlowMeters(base.FlowMeters):
    def __init__(self, link: _Link, datasheet):
        super().__init__(datasheet)
        self._link = link

    def _read_counters(self):
        f = self._link.frame()
        return f.t_us, f.flow_count, f.flow_edge_us


class MemoryThermometers(base.Thermometers):
    def __init__(self, link: _Link, datasheet):
        super().__init__(datasheet)
        self._link = link

    def _read_codes(self):
        f = self._link.frame()
        return f.t_us, f.temperature_code


class MemoryValveDrivers(base.ValveDrivers):
    def __init__(self, link: _Link, datasheet):
        super().__init__(datasheet)
        self._link = link

    def _write_on(self, on):
        self._link.write(valves_on=on)

    def _read_currents(self):
        f = self._link.frame()
        return f.t_us, f.coil_code


class MemoryPropAmplifiers(base.PropAmplifiers):
    def __init__(self, link: _Link):
        super().__init__()
        self._link = link

    def _write(self, command):
        self._link.write(spool=command)


class MemoryDHPMSPortDrive(base.DHPMSPortDrive):
    def __init__(self, link: _Link):
        super().__init__()
        self._link = link
        cmd = link.board.commands                       # start from what the board holds (idle after power-up)
        self._mode = np.array(cmd.dhpms_mode, dtype=float)
        self._on = np.array(cmd.dhpms_on, dtype=float)
        self._off = np.array(cmd.dhpms_off, dtype=float)

    def _write(self, mode, on, off):
        self._link.write(dhpms_mode=mode, dhpms_on=on, dhpms_off=off)


class MemoryPrimeMover(base.PrimeMover):
    def __init__(self, link: _Link):
        super().__init__()
        self._link = link

    def _write_speed(self, rad_s):
        self._link.write(speed_ref=rad_s)


class InMemoryIO(base.BoardIO):
    """All interfaces on one MockIOBoard. ``datasheet``: the sensors table to decode with; by default the one
    the board's sensors were built from (``board.sensors.datasheet``, the lab's calibration sheet)."""

    def __init__(self, board, datasheet=None):
        if datasheet is None:
            if board.sensors is None:
                raise RuntimeError("the board has no sensor board, and no datasheet was given")
            datasheet = board.sensors.datasheet
        cal = base._calibration(datasheet)
        self.board = board
        link = _Link(board)
        self.pressures = MemoryPressureTransducers(link, cal)
        self.encoders = MemoryEncoders(link, cal)
        self.torque_speed = MemoryTorqueSpeedSensor(link, cal)
        self.flow = MemoryFlowMeters(link, cal)
        self.thermometers = MemoryThermometers(link, cal)
        self.valves = MemoryValveDrivers(link, cal)
        self.prop = MemoryPropAmplifiers(link)
        self.dhpms = MemoryDHPMSPortDrive(link)
        self.prime_mover = MemoryPrimeMover(link)

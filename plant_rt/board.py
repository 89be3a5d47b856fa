"""The mock I/O board: the plant seen as the lab's boards present it (thesis 4.4, REFERENCE section 4).

Actuator side: on/off commands to the DVS valve drivers (executed with boost/hold by the driver stage),
proportional valve amplifier commands, DHPMS port valve windows (the DHPMS board's 50 us execution is the
plant kernel's angle-window logic), the prime mover's speed setpoint. Sensor side: raw codes sampled
once per I/O period by ``plant_rt.sensors``. The controllers never see this object: drivers do, through a
backend (in memory here, CAN over Zenoh in the bench).
"""

from __future__ import annotations

import numpy as np

from machine import layout as L
from machine.frames import ActuatorCommands
from plant_rt.coil_drive import CoilDriveStage
from plant_rt.plant import Plant


class MockIOBoard:
    """Plant + valve driver stage + sensor sampling, advanced one I/O period at a time."""

    def __init__(self, plant: Plant, sensors=None):
        self.plant = plant
        self.coils = CoilDriveStage(plant.P, plant.io_period)
        self.sensors = sensors
        self.commands = ActuatorCommands()
        self.latch_outputs = False
        self._latched = None
        self._coil_voltage = plant.u[L.U_COIL_V:L.U_COIL_V + L.N_DVS]      # the kernel input the drivers set
        plant.dhpms_idle()
        self.commands.dhpms_mode[:] = plant.u[L.U_DH_MODE:L.U_DH_MODE + L.N_DHV]
        self.raw = sensors.sample(plant) if sensors is not None else None

    def apply(self, cmd: ActuatorCommands) -> None:
        """Take new commands; they act from the next I/O period on (with ``latch_outputs``: from the period
        after the next ``commit()``, as a controller board whose outputs are latched at the period boundary
        acts one period after the sample it computed them from)."""
        self.commands = cmd
        if self.latch_outputs:
            self._latched = cmd
            return
        self._output(cmd)

    def commit(self) -> None:
        """Latched outputs: the commands taken since the last commit act from now on."""
        cmd, self._latched = self._latched, None
        if cmd is not None:
            self._output(cmd)

    def _output(self, cmd: ActuatorCommands) -> None:
        self.coils.command(cmd.valves_on)
        u = self.plant.inputs
        u.spool_command = np.clip(cmd.spool, -1.0, 1.0)
        u.dhpms_mode = cmd.dhpms_mode
        u.dhpms_on_angle = cmd.dhpms_on
        u.dhpms_off_angle = cmd.dhpms_off
        if cmd.speed_ref is not None:
            u.shaft_speed_ref = cmd.speed_ref

    def safe_state(self) -> None:
        """All valves closed, spools centred, DHPMS open to tank (the watchdog's action)."""
        cmd = ActuatorCommands()
        self.plant.dhpms_idle()
        cmd.dhpms_mode[:] = self.plant.u[L.U_DH_MODE:L.U_DH_MODE + L.N_DHV]
        self.commands, self._latched = cmd, None
        self._output(cmd)

    def step(self):
        """Advance one I/O period; returns the raw sensor frame sampled at its end."""
        self.coils.voltages(out=self._coil_voltage)
        self.plant.step()
        if self.sensors is not None:
            self.raw = self.sensors.sample(self.plant)
        return self.raw

"""Plant demonstration: the DHPMS pumps both supply lines to their references while the boom is moved by
a fixed DVS valve schedule; prints pressures, positions and the energy accounts (thesis 6.1.9 terms).

The plant alone, in one process and without controllers (``hil demo``): a look at the machine's physics.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from controllers.dhpms import DHPMSController
from machine import layout as L
from machine import params
from machine.catalogue import valve_index
from plant_rt.coil_drive import CoilDriveStage
from plant_rt.plant import Plant, PlantConfig

MPA = 1e6

#: (start s, end s, {valve name: open}) -- DFCU bits to open in each phase of the fixed schedule
SCHEDULE = (
    (1.0, 3.0, {"lift.PA": (2, 3), "lift.BT": (3, 4), "tilt.PB": (2, 3), "tilt.AT": (3, 4)}),
    (3.5, 5.5, {"lift.PB": (2, 3), "lift.AT": (3, 4), "tilt.PA": (2, 3), "tilt.BT": (3, 4)}),
)


def schedule_command(t: float) -> np.ndarray:
    on = np.zeros(L.N_DVS, dtype=bool)
    for start, end, valves in SCHEDULE:
        if start <= t < end:
            for name, bits in valves.items():
                act, dfcu = name.split(".")
                for b in bits:
                    on[valve_index(act, dfcu, b)] = True
    return on


def run(seconds: float = 6.0, supply: str = "independent", load_kg: float = 100.0,
        p_ref=(10 * MPA, 7 * MPA), out=sys.stdout) -> Plant:
    P = params.load()
    plant = Plant(PlantConfig(supply=supply, load_kg=load_kg), P)
    common = supply == "common"
    dhpms = DHPMSController(P, common_supply=common)
    coils = CoilDriveStage(P, plant.io_period)
    p_ref = np.array([p_ref[0], p_ref[0] if common else p_ref[1]])
    s, u = plant.s, plant.u
    n = int(round(seconds / plant.io_period))
    print(f"DHPMS + DVS plant demo: {supply} supply, {load_kg:.0f} kg, {seconds:.1f} s, "
          f"line references {p_ref[0] / MPA:.1f} / {p_ref[1] / MPA:.1f} MPa", file=out)
    print(f"{'t [s]':>6} {'pS_A':>6} {'pS_B':>6} {'x_lift':>7} {'x_tilt':>7} {'pA_lift':>7} {'pB_lift':>7} "
          f"{'pA_tilt':>7} {'pB_tilt':>7} {'T [Nm]':>7} {'E_PM':>7} {'E_IN':>6}", file=out)
    print(f"{'':>6} {'[MPa]':>6} {'[MPa]':>6} {'[mm]':>7} {'[mm]':>7} {'[MPa]':>7} {'[MPa]':>7} {'[MPa]':>7} "
          f"{'[MPa]':>7} {'':>7} {'[kJ]':>7} {'[kJ]':>6}", file=out)
    wall = time.perf_counter()
    last_cmd = None
    for k in range(n + 1):
        t = plant.t
        if dhpms.update(s[L.S_THETA], s[L.S_OMEGA], s[L.S_P_LINE:L.S_P_LINE + 2], p_ref, np.zeros(2), u[L.U_TANK]):
            plant.inputs.dhpms_mode = dhpms.cmd.mode
            plant.inputs.dhpms_on_angle = dhpms.cmd.on
            plant.inputs.dhpms_off_angle = dhpms.cmd.off
        cmd = schedule_command(t)
        if last_cmd is None or (cmd != last_cmd).any():
            coils.command(cmd)
            last_cmd = cmd
        plant.inputs.coil_voltage = coils.voltages()
        if k % 500 == 0:
            c = plant.cylinders()
            e = plant.energy()
            print(f"{t:6.2f} {s[L.S_P_LINE] / MPA:6.2f} {s[L.S_P_LINE + 1] / MPA:6.2f} {c['x'][0] * 1e3:7.1f} "
                  f"{c['x'][1] * 1e3:7.1f} {c['pA'][0] / MPA:7.2f} {c['pB'][0] / MPA:7.2f} {c['pA'][1] / MPA:7.2f} "
                  f"{c['pB'][1] / MPA:7.2f} {s[L.S_TORQUE]:7.1f} {e['E_PM'] / 1e3:7.2f} {e['E_IN'].sum() / 1e3:6.2f}",
                  file=out)
        if k < n:
            plant.step()
    wall = time.perf_counter() - wall
    e = plant.energy()
    st = plant.stored_energy()
    losses = sum(e["losses"].values())
    stored = sum(st.values()) - sum(plant.initial_stored.values())
    residual = e["E_PM"] - losses - stored - e["E_tank"] - e["E_load_change"]
    print(f"\nenergy [kJ]: E_PM {e['E_PM'] / 1e3:.3f}, E_IN {e['E_IN'][0] / 1e3:.3f} + {e['E_IN'][1] / 1e3:.3f}, "
          f"E_OUT {e['E_OUT'][0] / 1e3:.3f} + {e['E_OUT'][1] / 1e3:.3f}", file=out)
    top = sorted(e["losses"].items(), key=lambda kv: -kv[1])[:6]
    print("largest losses [kJ]: " + ", ".join(f"{k} {v / 1e3:.3f}" for k, v in top), file=out)
    print(f"energy balance residual: {residual:.2f} J = {100 * residual / max(e['E_PM'], 1e-9):.3f} % of E_PM; "
          f"{seconds:.1f} s simulated in {wall:.2f} s wall ({seconds / wall:.1f}x real time)", file=out)
    return plant


def arguments(ap) -> None:
    ap.description = __doc__
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--supply", choices=("independent", "common"), default="independent")
    ap.add_argument("--load", type=float, default=100.0, help="tip load [kg], 0-300")


def command(a) -> int:
    run(a.seconds, a.supply, a.load, out=sys.stdout)
    return 0

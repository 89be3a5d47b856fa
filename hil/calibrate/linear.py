"""Parameters whose figures are linear in them: the derivative from one run's booked loss accounts.

The DHPMS's shaft friction torque (machine/data/dhpms.toml [losses], thesis 4.1, 6.2, 7.2) is
``T_f = T_c sign(w) + b w + k_p |T_p|`` (plant_rt/kernel.py). The prime mover is speed controlled and starts
at the set speed (plant_rt/plant.py), so the friction neither changes the shaft speed nor the pistons' pressure
torque ``T_p``: the hydraulics of a run do not depend on these three coefficients, and E_PM is linear in each,
``dE_PM/dT_c = w t``, ``dE_PM/db = w^2 t`` and ``dE_PM/dk_p`` the run's booked ``dhpms_friction`` less the
first two parts, over ``k_p``. E_IN and E_OUT (line and cylinder side) do not depend on them.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from machine.params import ParameterError

Derivative = Callable[[dict, dict], dict]   # (summary.json, parameters) -> figure -> d figure / d value [kJ per unit]


def _omega(P: dict) -> float:
    return P["dhpms"]["shaft"]["speed_rpm"] * 2.0 * math.pi / 60.0


def _on(P: dict) -> float:
    return 1.0 if P["dhpms"]["losses"]["enabled"] else 0.0


def coulomb(s: dict, P: dict) -> dict:
    return {"E_PM": _on(P) * _omega(P) * s["timing"]["sim_s"] / 1e3}


def viscous(s: dict, P: dict) -> dict:
    return {"E_PM": _on(P) * _omega(P) ** 2 * s["timing"]["sim_s"] / 1e3}


def pressure(s: dict, P: dict) -> dict:
    L = P["dhpms"]["losses"]
    if not L["enabled"]:
        return {"E_PM": 0.0}
    kp = L["pressure_friction"]
    if kp <= 0.0:
        raise ParameterError("dhpms.losses.pressure_friction: its part of the friction is found from runs with "
                             "it > 0; give a start > 0")
    rest = s["losses_kJ"]["dhpms_friction"] - (coulomb(s, P)["E_PM"] * L["friction_torque_Nm"]
                                               + viscous(s, P)["E_PM"] * L["viscous_Nm_s_rad"])
    return {"E_PM": rest / kp}


LINEAR: dict[str, Derivative] = {
    "dhpms.losses.friction_torque_Nm": coulomb,
    "dhpms.losses.viscous_Nm_s_rad": viscous,
    "dhpms.losses.pressure_friction": pressure,
}

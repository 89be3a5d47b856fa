"""Model-Based DVS Controller (MBC) of Karvonen 2016, section 5.3, with the variants of 6.1.6-6.1.8.

Pure algorithm: no I/O, no plant internals. Modules:

* ``config``            typed parameters from machine/data (mbc.toml, Appendix B, cylinders, fluid, supply)
* ``valve_model``       eq. 3 with laminar join, DFCU flows, the 27-state pre-reduced series (5.4.3)
* ``signal_processing`` 2nd-order low-pass, Appendix A nonlinear load-force filter, velocity hysteresis
* ``modes``             target and actual mode logic, chamber pressure references (5.3.2)
* ``search``            DFCU state search and Newton-Raphson steady state (5.3.3), numba
* ``variants``          MBC_Orig, MBC_TwoActMod, MBC_PresTankMod (6.1.6-6.1.8)
* ``controller``        ``MBCController`` (both actuators): ``process(measurement, t)``, ``step(v_cst, t)``
"""

from .config import MBCConfig, ValveParams
from .controller import ActuatorMBC, ActuatorMeasurement, ActuatorOutput, MBCController, MBCOutput, Measurement
from .variants import MBC_ORIG, MBC_TWOACTMOD, VARIANT_NAMES, Variant, get_variant

__all__ = [
    "MBCConfig", "ValveParams", "ActuatorMBC", "ActuatorMeasurement",
    "ActuatorOutput", "MBCController", "MBCOutput", "Measurement", "MBC_ORIG", "MBC_TWOACTMOD",
    "VARIANT_NAMES", "Variant", "get_variant",
]

"""The three mode-choosing variants of the MBC (sections 6.1.6-6.1.8).

* ``MBC_Orig`` (6.1.6, used in the measurements): modes 0 stop, 1 PTe, 2 TPr, 3 PPe, 4 PPr. Each actuator
  chooses its own target and supply reference. Independent supplies use them as they are; on a common
  line the highest reference wins and the other actuator meters with the higher pressure (its inlet
  notch keeps the target dp, the surplus is throttled at its outlet notch; modes.chamber_refs).
* ``MBC_TwoActMod`` (6.1.7): the same four modes; on a common supply the pair of modes (16 combinations)
  and the common reference are chosen together for the least estimated power (modes.choose_pair). With
  independent supplies the problem separates and it is MBC_Orig (the thesis says so too).
* ``MBC_PresTankMod`` (6.1.8, pressurised tank line): modes 4 PPe, 3 TPe, 2 TTe, 1 PTe, 0 stop, -1 TPr,
  -2 TTr, -3 PTr, -4 PPr; 4 and -4 are not used (mbc.toml [pres_tank] can enable them).

Fallbacks of the actual-mode logic (project rule, see modes.py): a target that is not feasible at the
measured supply pressure is replaced by the next less efficient mode of the same direction, down to the
inflow-outflow mode; for PresTankMod the tank-side differential comes before inflow-outflow because it
needs no supply pressure at all (TPe -> TTe -> PTe, PTr -> TTr -> TPr).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Mapping


@dataclass(frozen=True)
class Variant:
    name: str
    numbering: Mapping[str, int]
    modes_ext: tuple[str, ...]
    modes_ret: tuple[str, ...]
    fallbacks: Mapping[str, tuple[str, ...]]
    pair_choice: bool = False
    description: str = field(default="", compare=False)

    def number(self, mode: str) -> int:
        return self.numbering[mode]

    def name_of(self, number: int) -> str:
        for k, v in self.numbering.items():
            if v == number:
                return k
        raise KeyError(number)


_ORIG_NUMBERS = MappingProxyType({"STOP": 0, "PTe": 1, "TPr": 2, "PPe": 3, "PPr": 4})
_ORIG_FALLBACKS = MappingProxyType({"PPe": ("PTe",), "PPr": ("TPr",)})

MBC_ORIG = Variant("MBC_Orig", _ORIG_NUMBERS, ("PTe", "PPe"), ("TPr", "PPr"), _ORIG_FALLBACKS, False,
                   "6.1.6: per actuator, highest reference wins on a common line")
MBC_TWOACTMOD = Variant("MBC_TwoActMod", _ORIG_NUMBERS, ("PTe", "PPe"), ("TPr", "PPr"), _ORIG_FALLBACKS,
                        True, "6.1.7: 16 mode pairs on one supply, least estimated power")

_PT_NUMBERS = MappingProxyType({"PPe": 4, "TPe": 3, "TTe": 2, "PTe": 1, "STOP": 0,
                                "TPr": -1, "TTr": -2, "PTr": -3, "PPr": -4})
_PT_FALLBACKS = MappingProxyType({"TPe": ("TTe", "PTe"), "TTe": ("PTe",), "PPe": ("PTe",),
                                  "PTr": ("TTr", "TPr"), "TTr": ("TPr",), "PPr": ("TPr",)})


def pres_tank_variant(use_pressure_side_differential: bool = False) -> Variant:
    ext = ("PTe", "TTe", "TPe") + (("PPe",) if use_pressure_side_differential else ())
    ret = ("TPr", "TTr", "PTr") + (("PPr",) if use_pressure_side_differential else ())
    return Variant("MBC_PresTankMod", _PT_NUMBERS, ext, ret, _PT_FALLBACKS, False,
                   "6.1.8: pressurised tank line, modes -4..4 (+-4 not used)")


ALIASES = {
    "mbc_orig": "MBC_Orig", "orig": "MBC_Orig",
    "mbc_twoactmod": "MBC_TwoActMod", "twoactmod": "MBC_TwoActMod", "two_act": "MBC_TwoActMod",
    "mbc_prestankmod": "MBC_PresTankMod", "prestankmod": "MBC_PresTankMod", "pres_tank": "MBC_PresTankMod",
}
VARIANT_NAMES = ("MBC_Orig", "MBC_TwoActMod", "MBC_PresTankMod")


def get_variant(name: str, use_pressure_side_differential: bool = False) -> Variant:
    canon = ALIASES.get(name.lower())
    if canon is None:
        raise ValueError(f"unknown MBC variant {name!r}; allowed: {', '.join(VARIANT_NAMES)}")
    if canon == "MBC_Orig":
        return MBC_ORIG
    if canon == "MBC_TwoActMod":
        return MBC_TWOACTMOD
    return pres_tank_variant(use_pressure_side_differential)

"""The bench's parameters: one source of truth, the TOML files in ``machine/data``.

Each file names the thesis section its values come from, or says that a value is a project choice and
why. Code reads them here and nowhere else; overrides use dotted keys (``dhpms.shaft.speed_rpm``) and
are checked against the files, so a typo names the key and what exists instead of being ignored.

Every overridden number must be finite and within its range: a file declares a value's range next to it
(``speed_rpm_range = [0.0, 3000.0]`` beside ``speed_rpm``; the loader takes these keys out of the tree), and
a value whose file declares none is held to the range of its unit (``UNIT_RANGES``, by the key's unit suffix).
"""

from __future__ import annotations

import copy
import difflib
import functools
import math
import os
from importlib import resources
from typing import Any, Iterable, Mapping

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

VALVE_FILE = "appendix_b_valves"


class ParameterError(ValueError):
    """A parameter key or value that does not exist or is not allowed."""


def did_you_mean(word: Any, names: Iterable[Any]) -> str:
    """`` (did you mean 'x'?)`` for the name closest to a mistyped ``word``, or "" when none is close."""
    close = difflib.get_close_matches(str(word), [str(n) for n in names], n=1, cutoff=0.6)
    return f" (did you mean {close[0]!r}?)" if close else ""


RANGE_SUFFIX = "_range"

#: the range of a value by the unit its key ends with, where its file declares none: (suffix, low, high, what).
#: The first suffix that matches applies; rates (``_m_s``, ``_rad_s``, ...) are no times.
UNIT_RANGES = (
    ("bulk_modulus_Pa", 1.0e7, 1.0e11, "a bulk modulus [Pa]"),
    ("_Pa", -1.0e5, 1.0e8, "a gauge pressure [Pa]: vacuum .. 100 MPa"),
    ("_m_s", -math.inf, math.inf, "a velocity"),
    ("_mm_s", -math.inf, math.inf, "a velocity"),
    ("_rad_s", -math.inf, math.inf, "a rate"),
    ("_m3_s", -math.inf, math.inf, "a flow"),
    ("_per_s", -math.inf, math.inf, "a rate"),
    ("_s", 0.0, 3600.0, "a time [s]: 0 .. 1 h"),
    ("_kg", 0.0, 1.0e4, "a mass [kg]: 0 .. 10 t"),
)


def _read(name: str) -> dict:
    with resources.files("machine.data").joinpath(f"{name}.toml").open("rb") as fh:
        tree = tomllib.load(fh)
    _take_ranges(tree, f"{name}.", {})
    return tree


def _take_ranges(tree: dict, prefix: str, ranges: dict) -> dict:
    """Move every ``KEY_range = [low, high]`` of ``tree`` (beside ``KEY``) into ``ranges[prefix + KEY]``."""
    for key in list(tree):
        value = tree[key]
        if isinstance(value, dict):
            _take_ranges(value, f"{prefix}{key}.", ranges)
        elif key.endswith(RANGE_SUFFIX) and key[:-len(RANGE_SUFFIX)] in tree:
            ok = (isinstance(value, list) and len(value) == 2
                  and all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)
                  and value[0] <= value[1])
            if not ok:
                raise ParameterError(f"{prefix}{key}: a range is [low, high], got {value!r}")
            ranges[prefix + key[:-len(RANGE_SUFFIX)]] = (float(value[0]), float(value[1]))
            del tree[key]
    return ranges


@functools.cache
def ranges() -> dict[str, tuple[float, float]]:
    """The ranges the parameter files declare, by dotted key."""
    out: dict = {}
    for name in files():
        with resources.files("machine.data").joinpath(f"{name}.toml").open("rb") as fh:
            _take_ranges(tomllib.load(fh), f"{name}.", out)
    return out


def range_of(key: str) -> tuple[float, float, str]:
    """(low, high, what) for a dotted parameter key (list elements ``key[i]`` share their list's range)."""
    base = key.split("[", 1)[0]
    declared = ranges().get(base)
    if declared is not None:
        return declared[0], declared[1], "its declared range"
    last = base.rsplit(".", 1)[-1]
    for suffix, lo, hi, what in UNIT_RANGES:
        if last.endswith(suffix):
            return lo, hi, what
    return -math.inf, math.inf, "a finite number"


def load_valves() -> dict:
    """Appendix B per-valve flow parameters of eq. 3: ``{'lift': {'PA': {'Kv1': [...], ...}}, ...}``."""
    return _read(VALVE_FILE)


def files() -> list[str]:
    """Names of the parameter files (``machine/data/NAME.toml``); each is the first part of a dotted key."""
    names = [f.name[:-5] for f in resources.files("machine.data").iterdir() if f.name.endswith(".toml")]
    return sorted(n for n in names if n != VALVE_FILE)


def load(overrides: Mapping[str, Any] | None = None) -> dict:
    """All parameter files as one nested dict, with dotted-key ``overrides`` applied and checked.

    ``params['valves']`` holds Appendix B; every other file ``machine/data/NAME.toml`` is ``params[NAME]``.
    """
    params = {name: _read(name) for name in files()}
    params["valves"] = load_valves()
    for key, value in (overrides or {}).items():
        set_dotted(params, key, value)
    return params


MAX_DEPTH = 16                  # the deepest nesting of tables a parameter key can have (the files have 4)


def flatten(tree: Mapping, prefix: str = "", _depth: int = 0) -> dict:
    """Nested tables as dotted keys ({"a": {"b": 1}} -> {"a.b": 1}): the form ``load(overrides)`` takes.
    Tables nested deeper than ``MAX_DEPTH`` are a ``ParameterError`` (no key of the files is that deep)."""
    if _depth > MAX_DEPTH:
        raise ParameterError(f"'{prefix.rstrip('.')}': tables nested deeper than {MAX_DEPTH}; no parameter is")
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}.", _depth + 1))
        else:
            out[f"{prefix}{k}"] = v
    return out


def set_dotted(tree: dict, key: str, value: Any) -> None:
    """Set ``tree['a']['b']['c'] = value`` for ``key = 'a.b.c'``; the key must already exist.

    The new value must have the type of the old one (ints are accepted for floats, lists keep their
    length), so that an override cannot silently change the meaning of a parameter.
    """
    parts = key.split(".")
    node = tree
    for depth, part in enumerate(parts):
        if not isinstance(node, dict) or part not in node:
            where = ".".join(parts[:depth]) or "<top>"
            allowed = ", ".join(sorted(node)) if isinstance(node, dict) else "(not a table)"
            hint = did_you_mean(part, node) if isinstance(node, dict) else ""
            raise ParameterError(f"unknown parameter '{key}': '{part}' is not in {where}{hint}; allowed: {allowed}")
        if depth < len(parts) - 1:
            node = node[part]
    old = node[parts[-1]]
    node[parts[-1]] = _coerce(key, old, value)


def _coerce(key: str, old: Any, value: Any) -> Any:
    if isinstance(old, dict):
        raise ParameterError(f"parameter '{key}' is a table; set one of its keys: {', '.join(sorted(old))}")
    if isinstance(old, bool):
        if isinstance(value, bool):
            return value
        raise ParameterError(f"parameter '{key}' must be true or false, got {value!r}")
    if isinstance(old, float):
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            return _in_range(key, float(value))
        raise ParameterError(f"parameter '{key}' must be a number, got {value!r}")
    if isinstance(old, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return int(_in_range(key, value))
        raise ParameterError(f"parameter '{key}' must be an integer, got {value!r}")
    if isinstance(old, list):
        if not isinstance(value, list) or len(value) != len(old):
            raise ParameterError(f"parameter '{key}' must be a list of {len(old)} values, got {value!r}")
        return [_coerce(f"{key}[{i}]", o, v) for i, (o, v) in enumerate(zip(old, value))]
    if isinstance(old, str):
        if isinstance(value, str):
            return value
        raise ParameterError(f"parameter '{key}' must be a string, got {value!r}")
    return copy.deepcopy(value)


def _in_range(key: str, value: float) -> float:
    if not math.isfinite(value):
        raise ParameterError(f"parameter '{key}' must be a finite number, got {value!r}")
    lo, hi, what = range_of(key)
    if not lo <= value <= hi:
        raise ParameterError(f"parameter '{key}' = {value!r} is out of range: {what}, {lo:g} .. {hi:g}")
    return value


def read_overlay(path: str | os.PathLike) -> dict:
    """A parameter overlay file: TOML of dotted keys (``"dhpms.losses.friction_torque_Nm" = 0.9``, or the same
    keys as nested tables), as flat dotted overrides for ``load``. Every key must exist in the parameter files
    and every value must have its type and lie in its range; the error names the file, the key and what is
    allowed. ``hil calibrate`` writes these files; ``hil run --params``, scenarios and campaigns apply them."""
    where = f"parameter overlay {path}"
    try:
        with open(path, "rb") as fh:
            raw = tomllib.load(fh)
    except OSError as e:
        raise ParameterError(f"{where}: cannot read: {e.strerror or e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ParameterError(f"{where}: TOML syntax error: {e}") from None
    try:
        flat = flatten(raw)
        check_overrides(flat)
    except ParameterError as e:
        raise ParameterError(f"{where}: {e}") from None
    return flat


def check_overrides(overrides: Mapping[str, Any]) -> None:
    """Refuse an unknown dotted key (naming the closest key and the keys beside it) or a value out of type or
    range (naming the range)."""
    tree = load()
    for key, value in overrides.items():
        set_dotted(tree, key, value)

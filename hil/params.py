"""The bench's parameters: one source of truth, the TOML files in ``hil/data``.

Each file names the thesis section its values come from, or says that a value is a project choice and
why. Code reads them here and nowhere else; overrides use dotted keys (``dhpms.shaft.speed_rpm``) and
are checked against the files, so a typo names the key and what exists instead of being ignored.
"""

from __future__ import annotations

import argparse
import copy
import difflib
import sys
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


class ArgumentParser(argparse.ArgumentParser):
    """The command-line parser of every command: a bad option or value is one line ``PROG: error: MESSAGE``
    on stderr and exit status 2 (argparse's usage block is left to ``-h``)."""

    def error(self, message: str):
        print(f"{self.prog}: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _read(name: str) -> dict:
    with resources.files("hil.data").joinpath(f"{name}.toml").open("rb") as fh:
        return tomllib.load(fh)


def load_valves() -> dict:
    """Appendix B per-valve flow parameters of eq. 3: ``{'lift': {'PA': {'Kv1': [...], ...}}, ...}``."""
    return _read(VALVE_FILE)


def files() -> list[str]:
    """Names of the parameter files (``hil/data/NAME.toml``); each is the first part of a dotted key."""
    names = [f.name[:-5] for f in resources.files("hil.data").iterdir() if f.name.endswith(".toml")]
    return sorted(n for n in names if n != VALVE_FILE)


def load(overrides: Mapping[str, Any] | None = None) -> dict:
    """All parameter files as one nested dict, with dotted-key ``overrides`` applied and checked.

    ``params['valves']`` holds Appendix B; every other file ``hil/data/NAME.toml`` is ``params[NAME]``.
    """
    params = {name: _read(name) for name in files()}
    params["valves"] = load_valves()
    for key, value in (overrides or {}).items():
        set_dotted(params, key, value)
    return params


def flatten(tree: Mapping, prefix: str = "") -> dict:
    """Nested tables as dotted keys ({"a": {"b": 1}} -> {"a.b": 1}): the form ``load(overrides)`` takes."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, Mapping):
            out.update(flatten(v, f"{prefix}{k}."))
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
            raise ParameterError(f"unknown parameter '{key}': '{part}' is not in {where}; allowed: {allowed}")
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
            return float(value)
        raise ParameterError(f"parameter '{key}' must be a number, got {value!r}")
    if isinstance(old, int):
        if isinstance(value, int) and not isinstance(value, bool):
            return value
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

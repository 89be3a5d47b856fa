"""Which controller a scenario names: the registry of controllers and their identity.

``system.controller`` is a name registered in the entry-point group ``dh_hil.controllers`` (the thesis's
five are registered so in the bench's own pyproject.toml; a plug-in package registers its own), an
importable ``package.module:Name``, or ``fmu:PATH`` (``controllers.fmu:FmuController`` with ``path`` in its
parameters). What it names is a ``controllers.base.Controller`` subclass, or any callable ``(ctx) ->
Controller`` carrying the same declarations (``valves``, ``dvs_compensator``, ``params_schema``) as
attributes.

A controller's identity (``identity``): its name, where it comes from, its distribution's version and a hash
of its source (every .py file of its top-level package, or its module's file; an FMU's file too), so that a
changed controller is never taken for the old one (summary.json, the recording, campaign run keys).
"""

from __future__ import annotations

import functools
import hashlib
import importlib
import importlib.metadata as md
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from controllers.base import ControllerError, Param, check_params
from machine.params import did_you_mean

try:  # Python >= 3.11
    import tomllib
except ModuleNotFoundError:  # pragma: no cover
    import tomli as tomllib

GROUP = "dh_hil.controllers"
FMU_PREFIX = "fmu:"
FMU_TARGET = "controllers.fmu:FmuController"
BENCH_DISTRIBUTION = "dh-hil-bench"
_TARGET = re.compile(r"[A-Za-z_][\w.]*:[A-Za-z_][\w.]*")


@dataclass(frozen=True)
class Entry:
    """One controller a scenario may name: ``name`` as named, ``target`` 'module:attr', ``distribution`` the
    installed distribution that registers it ('' for a module:Name or an FMU)."""

    name: str
    target: str
    distribution: str = ""
    version: str = ""

    @property
    def slug(self) -> str:
        """The controller's part of its recorded topics ('/controller/<slug>/...')."""
        if self.name.startswith(FMU_PREFIX):
            base = Path(self.name[len(FMU_PREFIX):]).stem
        else:
            base = self.name.rsplit(":", 1)[-1]
        return re.sub(r"[^A-Za-z0-9_]+", "_", base).strip("_").lower() or "controller"

    def load(self):
        """The class or factory the target names; ControllerError naming the scenario field when it cannot."""
        module, _, attr = self.target.partition(":")
        try:
            obj = importlib.import_module(module)
        except Exception as e:  # noqa: BLE001 - any import failure of a user's module is a bad controller
            raise ControllerError(f"{self.name!r}: cannot import {module!r} ({type(e).__name__}: {e})") from None
        for part in attr.split("."):
            if not hasattr(obj, part):
                raise ControllerError(f"{self.name!r}: module {module!r} has no {attr!r}")
            obj = getattr(obj, part)
        if not callable(obj):
            raise ControllerError(f"{self.name!r}: {self.target} is not a class or factory")
        return obj

    def schema(self) -> dict[str, Param] | None:
        schema = getattr(self.load(), "params_schema", None)
        if self.name.startswith(FMU_PREFIX) and schema is not None:
            schema = {**schema, "path": Param("text", doc="the FMU file")}
        return schema

    def params(self, given: dict, prefix: str = "controller.") -> dict:
        """The [controller] table checked against the controller's schema, defaults filled in (an FMU's
        ``path`` from its name)."""
        given = dict(given)
        if self.name.startswith(FMU_PREFIX):
            given["path"] = self.name[len(FMU_PREFIX):]
        return check_params(self.schema(), given, prefix, self.name)

    def valves(self, params: dict) -> str:
        obj = self.load()
        how = getattr(obj, "valves_for", None)
        valves = how(params) if how is not None else getattr(obj, "valves", "dvs")
        if valves not in ("dvs", "proportional"):
            raise ControllerError(f"{self.name!r} declares valves {valves!r}; valves are 'dvs' or 'proportional'")
        return valves

    def dvs_compensator(self) -> bool:
        return bool(getattr(self.load(), "dvs_compensator", False))


def _own_entry_points() -> dict[str, str] | None:
    """The bench's own registrations from its source tree's pyproject.toml (None when it runs installed):
    a checkout sees the controllers its code declares even when its installed metadata is older."""
    path = Path(__file__).resolve().parents[1] / "pyproject.toml"
    try:
        project = tomllib.loads(path.read_text())["project"]
    except (OSError, KeyError, tomllib.TOMLDecodeError):
        return None
    if project.get("name") != BENCH_DISTRIBUTION:
        return None
    return dict(project.get("entry-points", {}).get(GROUP, {}))


def _bench_version() -> str:
    try:
        return md.version(BENCH_DISTRIBUTION)
    except md.PackageNotFoundError:
        return ""


@functools.cache
def installed() -> dict[str, Entry]:
    """Every registered controller: name -> Entry, sorted by name (read once per process;
    ``installed.cache_clear()`` reads them again)."""
    out: dict[str, Entry] = {}
    own = _own_entry_points()
    for ep in md.entry_points(group=GROUP):
        dist = ep.dist.metadata["Name"] if ep.dist is not None else ""
        if own is not None and dist == BENCH_DISTRIBUTION:
            continue
        out.setdefault(ep.name, Entry(ep.name, ep.value, dist, ep.dist.version if ep.dist is not None else ""))
    for name, target in (own or {}).items():
        out[name] = Entry(name, target, BENCH_DISTRIBUTION, _bench_version())
    return dict(sorted(out.items()))


def resolve(name: str) -> Entry:
    """The Entry a scenario's ``system.controller`` names; ControllerError with the known names when none (the
    messages of this module's errors leave the field to the caller: 'system.controller: ' + message)."""
    if not isinstance(name, str) or not name:
        raise ControllerError(f"must be a registered name, package.module:Name or fmu:PATH; got {name!r}")
    if name.startswith(FMU_PREFIX):
        if not name[len(FMU_PREFIX):]:
            raise ControllerError("fmu: needs the FMU's path, e.g. fmu:controllers/pi.fmu")
        return Entry(name, FMU_TARGET)
    if ":" in name:
        if not _TARGET.fullmatch(name):
            raise ControllerError(f"{name!r} is not package.module:Name")
        return Entry(name, name)
    known = installed()
    if name not in known:
        raise ControllerError(f"unknown controller {name!r}; installed: {', '.join(known)} "
                              f"(or package.module:Name, fmu:PATH; hil controllers lists them)"
                              f"{did_you_mean(name, known)}")
    return known[name]


# ---------------------------------------------------------------------------------------------- identity
def _source_files(obj) -> list[tuple[str, Path]]:
    """The files of a controller's source, named relative to their package: its top-level package's .py
    files, or its module's file."""
    module = sys.modules.get(getattr(obj, "__module__", ""), None)
    if module is None:
        return []
    top = sys.modules.get(module.__name__.split(".")[0])
    roots = [Path(p) for p in getattr(top, "__path__", [])]
    if roots:
        return sorted({(f.relative_to(r.parent).as_posix(), f) for r in roots for f in r.rglob("*.py")
                       if "__pycache__" not in f.parts})
    file = getattr(module, "__file__", None)
    return [(Path(file).name, Path(file))] if file else []


@functools.lru_cache(maxsize=64)
def _hash_files(files: tuple[tuple[str, Path], ...], stamp: tuple) -> str:
    h = hashlib.sha256()
    for name, f in files:
        h.update(name.encode() + b"\0")
        try:
            h.update(f.read_bytes())
        except OSError:
            h.update(b"<unreadable>")
        h.update(b"\0")
    return h.hexdigest()[:12]


def _version_of(obj, entry: Entry) -> str:
    if entry.version:
        return entry.version
    top = getattr(obj, "__module__", "").split(".")[0]
    for dist in md.packages_distributions().get(top, []):
        try:
            return md.version(dist)
        except md.PackageNotFoundError:
            continue
    return ""


def identity(entry: Entry, params: dict | None = None) -> dict[str, Any]:
    """The controller's identity: name, target, distribution, version and ``source_hash`` (the files of its
    source and, for an FMU, the FMU file; a changed file changes it)."""
    obj = entry.load()
    files = _source_files(obj)
    path = (params or {}).get("path") if entry.name.startswith(FMU_PREFIX) else None
    if path:
        files.append((Path(path).name, Path(path)))
    files = tuple(sorted(set(files)))
    stamp = tuple((f.stat().st_mtime_ns, f.stat().st_size) if f.exists() else None for _, f in files)
    return {"name": entry.name, "target": entry.target, "distribution": entry.distribution,
            "version": _version_of(obj, entry), "source_hash": _hash_files(files, stamp)}


def describe(ident: dict) -> str:
    """One line of an identity: 'name version (src HASH)'."""
    version = f" {ident['version']}" if ident.get("version") else ""
    return f"{ident['name']}{version} (src {ident['source_hash']})"

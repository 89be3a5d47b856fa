"""In-situ calibration of the proportional valves' command-to-velocity maps (thesis 5.2, Fig. 26).

As in the lab, the maps are measured on the machine itself rather than on a valve test bench: with the
DHPMS holding the supply line at a fixed pressure, each actuator is driven at a series of spool commands in
both directions from mid-stroke, and its steady velocity is read from the encoder driver. The result is
what the proportional valve controller inverts.

Measuring takes about 10 s, so the maps are kept like a lab's calibration sheet: once per process (an
in-process LRU cache) and on disk, one small JSON file per key, until the "hardware" changes. The key is
the sha256 of the full parameter dict ``P`` as canonical JSON (sorted keys) together with
``CALIBRATION_VERSION`` and the source of the code the measurement runs (machine/, plant_rt/, drivers/, the DHPMS
controller, this file); any parameter change, relevant or not, measures anew. The directory is
``$HIL_CACHE_DIR`` if set and non-empty, else ``$XDG_CACHE_HOME/dh-hil``, else ``~/.cache/dh-hil``;
``HIL_CACHE_DIR=off`` disables the disk cache (an empty value counts as unset). Files are written
atomically (temp file + ``os.replace``), so concurrent processes never read half a file; a file that does
not parse or has the wrong shape is ignored and rewritten, and an unwritable directory only costs the
measurement. ``velocity_maps(P)`` is the only entry point.
"""

from __future__ import annotations

import datetime
import functools
import hashlib
import json
import logging
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from controllers.dhpms import DHPMSController
from controllers.prop_valve import VelocityMap
from drivers.base import BoardIO
from drivers.memory import MemoryLink
from machine import boom, params
from machine.catalogue import ACTUATORS
from plant_rt.board import MockIOBoard
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard

log = logging.getLogger(__name__)

# Part of the disk cache's key, with the source of the code the measurement runs (_code_digest: this file,
# machine/, plant_rt/, drivers/, controllers/dhpms.py): bump it for what that does not see, e.g. a dependency upgrade
# that changes the numbers. Old files are then simply never read again.
CALIBRATION_VERSION = 1
_ROOT = Path(__file__).resolve().parents[1]
_CODE = ("hil/valve_maps.py", "machine", "plant_rt", "drivers", "controllers/dhpms.py")


@functools.lru_cache(maxsize=1)
def _code_digest() -> str:
    """sha256 of the source files the maps come from (a changed plant or driver measures anew)."""
    h = hashlib.sha256()
    for part in _CODE:
        path = _ROOT / part
        for f in sorted(path.rglob("*.py")) if path.is_dir() else [path]:
            h.update(str(f.relative_to(_ROOT)).encode())
            h.update(f.read_bytes())
    return h.hexdigest()

CACHE_ENV = "HIL_CACHE_DIR"
CACHE_OFF = "off"


def measure_velocity(P: dict, actuator: int, command: float, load_kg: float = 100.0, seed: int = 0) -> float:
    """Steady velocity [m/s] of one actuator at one spool command, the other valve centred."""
    c = P["control"]["proportional"]
    plant = Plant(PlantConfig(valves="proportional", supply="independent", load_kg=load_kg), P)
    g = plant.geometry
    mid = [0.5 * P["cylinders"]["lift"]["stroke_m"], 0.5 * P["cylinders"]["tilt"]["stroke_m"]]
    start = list(mid)
    start[actuator] += -0.2 * math.copysign(1.0, command) * (P["cylinders"]["lift"]["stroke_m"] if actuator == 0
                                                             else P["cylinders"]["tilt"]["stroke_m"])
    plant.set_pose(*boom.joints_from_cylinders(g, start[0], start[1]))
    board = MockIOBoard(plant, SensorBoard(P, seed))
    io = BoardIO(MemoryLink(board))
    for name, x in zip(("encoder.lift", "encoder.tilt"), plant.cylinders()["x"]):
        io.encoders.set_reference(name, float(x))
    dh = DHPMSController(P, common_supply=False)
    ref = np.full(2, c["map_supply_gauge_Pa"])
    n_settle = int(c["map_settle_s"] / plant.io_period)
    n_meas = int(c["map_measure_s"] / plant.io_period)
    x_start = None
    cmd = np.zeros(2)
    for k in range(int(0.3 / plant.io_period) + n_settle + n_meas):
        io.poll()
        p = io.pressures.read_array()
        angle = io.torque_speed.angle()
        if not math.isnan(angle) and dh.update(angle, io.torque_speed.speed(), p[0:2], ref, np.zeros(2), p[6]):
            io.dhpms.set_windows(dh.cmd.mode, dh.cmd.on, dh.cmd.off)
        if k == int(0.3 / plant.io_period):          # the lines are up: open the valve
            cmd[actuator] = command
            io.prop.set_all(cmd)
        if k == int(0.3 / plant.io_period) + n_settle:
            x_start = io.encoders.positions()[actuator]
        board.step()
    return (io.encoders.positions()[actuator] - x_start) / (n_meas * plant.io_period)


def _map_commands(P: dict) -> np.ndarray:
    """The commands a map is measured at: ``map_commands`` in both directions, ascending."""
    cmds = P["control"]["proportional"]["map_commands"]
    return np.array(sorted([-u for u in cmds] + list(cmds)))


def _measure_maps(P: dict) -> tuple:
    maps = []
    for a in range(2):
        c = _map_commands(P)
        maps.append(VelocityMap(c, np.array([measure_velocity(P, a, float(u)) for u in c])))
    return tuple(maps)


# ---- the disk cache --------------------------------------------------------------------------------------

def _jsonable(x):
    """numpy scalars and arrays (and tuples/sets reaching ``default``) as plain JSON values."""
    if isinstance(x, np.ndarray):
        return x.tolist()
    if isinstance(x, np.generic):
        return x.item()
    if isinstance(x, (set, frozenset)):
        return sorted(x)
    raise TypeError(f"parameter value of type {type(x).__name__} cannot be part of the calibration key")


def cache_key(P: dict) -> str:
    """sha256 of everything the maps depend on: the whole of ``P`` (canonical JSON), the code's version and
    its source."""
    text = json.dumps({"calibration_version": CALIBRATION_VERSION, "code": _code_digest(), "params": P},
                      sort_keys=True,
                      separators=(",", ":"), default=_jsonable, allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def cache_dir() -> Path | None:
    """Where the maps are kept, or None when ``HIL_CACHE_DIR=off``."""
    env = os.environ.get(CACHE_ENV, "")
    if env.strip().lower() == CACHE_OFF:
        return None
    if env:
        return Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME", "")
    base = Path(xdg) if xdg and os.path.isabs(xdg) else Path.home() / ".cache"
    return base / "dh-hil"


def cache_file(P: dict, key: str | None = None) -> Path | None:
    d = cache_dir()
    return None if d is None else d / f"velocity-maps-{key or cache_key(P)}.json"


def _load(path: Path, key: str, P: dict) -> tuple | None:
    """The maps in ``path`` if it is a complete file of this key with the expected shape, else None."""
    try:
        with open(path, encoding="utf-8") as fh:
            doc = json.load(fh)
        if doc["key"] != key or doc["calibration_version"] != CALIBRATION_VERSION:
            return None
        expected = _map_commands(P)
        maps = []
        for a, name in enumerate(ACTUATORS):
            m = doc["maps"][a]
            if m["actuator"] != name:
                return None
            c = np.array(m["commands"], dtype=float)
            v = np.array(m["velocities"], dtype=float)
            if (c.shape != expected.shape or v.shape != expected.shape or not np.array_equal(c, expected)
                    or not np.all(np.isfinite(v))):
                return None
            maps.append(VelocityMap(c, v))
        if len(doc["maps"]) != len(ACTUATORS):
            return None
        return tuple(maps)
    except FileNotFoundError:
        return None
    except (OSError, ValueError, TypeError, KeyError, IndexError, AttributeError) as e:
        log.warning("calibration cache %s unreadable (%s: %s): measuring anew", path, type(e).__name__, e)
        return None


def _store(path: Path, key: str, maps: tuple, measure_s: float) -> None:
    """Write atomically: a temp file in the same directory, then ``os.replace``. Failures only warn."""
    doc = {
        "what": "proportional valves' command-to-velocity maps, measured in situ (hil/valve_maps.py)",
        "key": key,
        "calibration_version": CALIBRATION_VERSION,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "measure_s": round(measure_s, 3),
        "maps": [{"actuator": name, "commands": m.commands.tolist(), "velocities": m.velocities.tolist()}
                 for name, m in zip(ACTUATORS, maps)],
    }
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".tmp")
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            json.dump(doc, fh, indent=1)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
        tmp = None
    except OSError as e:
        log.warning("calibration cache %s not written (%s)", path, e)
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:
                pass


_MEMO: dict[str, tuple] = {}          # key -> maps measured or loaded in this process


def _load_or_measure(key: str, P: dict) -> tuple:
    path = cache_file(P, key)
    if path is not None:
        maps = _load(path, key, P)
        if maps is not None:
            log.debug("velocity maps from %s", path)
            return maps
    t0 = time.perf_counter()
    maps = _measure_maps(P)
    if path is not None and all(np.all(np.isfinite(m.velocities)) for m in maps):
        _store(path, key, maps, time.perf_counter() - t0)
    return maps


def velocity_maps(P: dict | None = None) -> list[VelocityMap]:
    """The maps of both actuators for parameters ``P`` (default: ``params.load()``).

    Measured once per parameter set: kept in-process and on disk (see the module docstring).
    """
    if P is None:
        P = params.load()
    key = cache_key(P)
    maps = _MEMO.get(key)
    if maps is None:
        maps = _MEMO[key] = _load_or_measure(key, P)
    return list(maps)

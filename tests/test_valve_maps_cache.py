"""The disk cache of the proportional valves' velocity maps (hil/valve_maps.py): a miss measures and writes
one file, a hit in a new process loads it without measuring, any parameter change misses, a corrupt file is
ignored and replaced, ``HIL_CACHE_DIR=off`` writes nothing. One test checks a real cached map against a fresh
measurement for the default parameters (~10 s)."""

import json

import numpy as np
import pytest

from hil import valve_maps as cal
from machine import params


@pytest.fixture
def cache(tmp_path, monkeypatch):
    d = tmp_path / "cache"
    monkeypatch.setenv("HIL_CACHE_DIR", str(d))
    cal._MEMO.clear()                   # the in-process cache would hide the disk (a new process has none)
    yield d
    cal._MEMO.clear()


@pytest.fixture
def calls(monkeypatch):
    """measure_velocity replaced by a cheap deterministic function that counts its calls."""
    n = []

    def fake(P, actuator, command, load_kg=100.0, seed=0):
        n.append((actuator, command))
        return (0.1 + 0.05 * actuator) * command + 1e-3 * P["control"]["proportional"]["deadband_m_s"]

    monkeypatch.setattr(cal, "measure_velocity", fake)
    return n


def new_process():
    cal._MEMO.clear()


def files(d):
    return sorted(d.glob("*.json")) if d.exists() else []


def same(a, b):
    return all(np.array_equal(x.commands, y.commands) and np.array_equal(x.velocities, y.velocities)
               for x, y in zip(a, b)) and len(a) == len(b) == 2


def test_a_miss_measures_and_writes_one_file(cache, calls):
    P = params.load()
    maps = cal.velocity_maps(P)
    n = 2 * 2 * len(P["control"]["proportional"]["map_commands"])
    assert len(calls) == n
    (f,) = files(cache)
    assert f == cal.cache_file(P) and cal.cache_key(P) in f.name
    doc = json.loads(f.read_text())
    assert doc["calibration_version"] == cal.CALIBRATION_VERSION and doc["created"]
    assert [m["actuator"] for m in doc["maps"]] == ["lift", "tilt"]
    assert doc["maps"][1]["velocities"] == maps[1].velocities.tolist()
    assert not list(cache.glob(".*"))                     # no temp file left behind


def test_a_hit_in_a_new_process_returns_identical_maps_without_measuring(cache, calls):
    first = cal.velocity_maps()                           # default parameters: P=None
    n = len(calls)
    new_process()
    second = cal.velocity_maps(params.load())
    assert len(calls) == n and same(first, second)
    assert len(files(cache)) == 1
    cal.velocity_maps()                                   # and in-process after that
    assert len(calls) == n


def test_a_changed_parameter_misses_and_non_default_parameters_are_cached_too(cache, calls):
    cal.velocity_maps(params.load())
    n = len(calls)
    Q = params.load({"cylinders.common.rod_m": params.load()["cylinders"]["common"]["rod_m"] * 1.01})
    assert cal.cache_key(Q) != cal.cache_key(params.load())
    cal.velocity_maps(Q)
    assert len(calls) == 2 * n and len(files(cache)) == 2
    new_process()
    cal.velocity_maps(Q)
    assert len(calls) == 2 * n


def test_the_key_is_canonical_and_takes_numpy_values():
    P = params.load()
    shuffled = {k: P[k] for k in reversed(list(P))}
    assert cal.cache_key(shuffled) == cal.cache_key(P)
    Q = params.load()
    Q["control"]["proportional"]["map_commands"] = np.array(Q["control"]["proportional"]["map_commands"])
    Q["control"]["proportional"]["deadband_m_s"] = np.float64(Q["control"]["proportional"]["deadband_m_s"])
    assert cal.cache_key(Q) == cal.cache_key(P)


@pytest.mark.parametrize("content", ["", '{"key": "trunc', "[]", "null", '{"maps": 3}',
                                     "SHAPE", "NAN", b"\xff\xfe\x00binary"])
def test_a_corrupt_file_is_ignored_and_replaced(cache, calls, content):
    P = params.load()
    good = cal.velocity_maps(P)
    n = len(calls)
    f = cal.cache_file(P)
    doc = json.loads(f.read_text())
    if content == "SHAPE":
        doc["maps"][0]["velocities"] = doc["maps"][0]["velocities"][:-1]
        f.write_text(json.dumps(doc))
    elif content == "NAN":
        doc["maps"][1]["velocities"][0] = None
        f.write_text(json.dumps(doc))
    elif isinstance(content, bytes):
        f.write_bytes(content)
    else:
        f.write_text(content)
    new_process()
    again = cal.velocity_maps(P)                          # no crash: measured anew
    assert len(calls) == 2 * n and same(good, again)
    new_process()
    cal.velocity_maps(P)                                  # and the file was rewritten
    assert len(calls) == 2 * n
    assert json.loads(f.read_text())["key"] == cal.cache_key(P)


def test_off_disables_the_disk_cache(tmp_path, monkeypatch, calls):
    monkeypatch.setenv("HIL_CACHE_DIR", "off")
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    new_process()
    try:
        assert cal.cache_dir() is None
        cal.velocity_maps()
        n = len(calls)
        new_process()
        cal.velocity_maps()
        assert len(calls) == 2 * n                        # measured again: nothing on disk
        assert not any(p.is_file() for p in tmp_path.rglob("*"))
    finally:
        new_process()


def test_where_the_cache_lives(tmp_path, monkeypatch):
    monkeypatch.setenv("HIL_CACHE_DIR", str(tmp_path / "a"))
    assert cal.cache_dir() == tmp_path / "a"
    monkeypatch.setenv("HIL_CACHE_DIR", "")               # empty = unset
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cal.cache_dir() == tmp_path / "xdg" / "dh-hil"
    monkeypatch.delenv("HIL_CACHE_DIR")
    monkeypatch.delenv("XDG_CACHE_HOME")
    monkeypatch.setenv("HOME", str(tmp_path / "home"))
    assert cal.cache_dir() == tmp_path / "home" / ".cache" / "dh-hil"


def test_an_unwritable_cache_directory_only_costs_the_measurement(tmp_path, monkeypatch, calls):
    blocker = tmp_path / "file"
    blocker.write_text("not a directory")
    monkeypatch.setenv("HIL_CACHE_DIR", str(blocker / "cache"))
    new_process()
    try:
        assert len(cal.velocity_maps()) == 2 and calls
    finally:
        new_process()


def test_a_real_cached_map_equals_a_fresh_measurement(cache):
    """The real measurement for the default parameters (~10 s), then the file read back by a new process."""
    P = params.load()
    fresh = cal.velocity_maps(P)
    assert len(files(cache)) == 1
    new_process()
    real = cal.measure_velocity
    try:
        cal.measure_velocity = None                       # a hit must not measure
        cached = cal.velocity_maps(P)
    finally:
        cal.measure_velocity = real
    assert same(fresh, cached)
    assert all(np.all(np.diff(m.velocities) > 0) for m in cached)   # monotone: a plausible map

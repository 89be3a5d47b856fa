"""Suite-wide fixtures and helpers."""

import contextlib
import os

import pytest

pytest_plugins = ("pytester",)      # pytest's own plugin for testing plugins (tests/test_verdict.py: hil_bench)


@contextlib.contextmanager
def bus_pair(channel: str):
    """Two ZenohBus nodes of ``channel`` on a free loopback port (one listens, one connects), both seeing the
    other: (listener, connector, endpoint). Both are shut down after."""
    import can

    from hil.can import config

    e = config.endpoint(config.free_port())
    a = can.Bus(interface="zenoh", channel=channel, listen=e)
    b = can.Bus(interface="zenoh", channel=channel, connect=e)
    try:
        assert a.wait_for_peers(5.0) and b.wait_for_peers(5.0)
        yield a, b, e
    finally:
        b.shutdown()
        a.shutdown()


@pytest.fixture(scope="session", autouse=True)
def _session_calibration_cache(tmp_path_factory):
    """The proportional valves' calibration cache (hil/valve_maps.py) in a fresh directory per session:
    no maps from ~/.cache or an earlier run hide a failure, and the processes the tests start (inheriting
    the environment) measure once per session instead of once each."""
    old = os.environ.get("HIL_CACHE_DIR")
    os.environ["HIL_CACHE_DIR"] = str(tmp_path_factory.mktemp("hil-cache"))
    yield
    if old is None:
        os.environ.pop("HIL_CACHE_DIR", None)
    else:
        os.environ["HIL_CACHE_DIR"] = old

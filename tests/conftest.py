"""Suite-wide fixtures."""

import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def _session_calibration_cache(tmp_path_factory):
    """The proportional valves' calibration cache (hil/calibration.py) in a fresh directory per session:
    no maps from ~/.cache or an earlier run hide a failure, and the processes the tests start (inheriting
    the environment) measure once per session instead of once each."""
    old = os.environ.get("HIL_CACHE_DIR")
    os.environ["HIL_CACHE_DIR"] = str(tmp_path_factory.mktemp("hil-cache"))
    yield
    if old is None:
        os.environ.pop("HIL_CACHE_DIR", None)
    else:
        os.environ["HIL_CACHE_DIR"] = old

"""A pytest plugin: validate a controller on the bench from a test suite (registered as ``pytest11``: the
fixture is there wherever this package is installed).

    def test_my_controller_holds_the_boom(hil_bench):
        r = hil_bench("my-scenario.toml", sets=["run.duration_s=4"], faults=["load_change:load@2,mass_kg=250"],
                      controller="mypkg.ctl:MyController")
        r.assert_passed()                               # the run went well and every [[checks]] passed
        assert r.summary["tracking"]["lift_max_mm"] < 5.0

``hil_bench(scenario, *, sets, faults, controller, realtime, record)`` is ``hil.api.run`` into a fresh
directory under the test's ``tmp_path`` (``hil-run-1``, ``hil-run-2``, ...) and returns its
``hil.api.RunResult``. Each check also becomes a property of the test (``record_property``: pytest's
``--junitxml`` report shows it). A bad scenario raises ``machine.params.ParameterError`` naming the field;
Ctrl-C during a run stops the processes and then the test session.
"""

from __future__ import annotations

import io

import pytest


@pytest.fixture
def hil_bench(tmp_path, record_property):
    """Run a scenario on the bench: ``hil_bench(scenario="circle", *, sets=(), faults=(), controller=None,
    realtime=False, record=True) -> hil.api.RunResult``."""
    # the bench (processes, Zenoh, numba) is imported when a test uses it, not in every pytest session
    from hil import api
    from hil.run.supervisor import Stopped

    count = 0

    def run(scenario="circle", *, sets=(), faults=(), controller=None, realtime=False, record=True):
        nonlocal count
        count += 1
        out = tmp_path / f"hil-run-{count}"
        try:
            result = api.run(scenario, sets=sets, faults=faults, controller=controller, out=out, realtime=realtime,
                             record=record, stream=io.StringIO())   # its notes are for a terminal
        except Stopped as exc:
            raise KeyboardInterrupt(f"hil run stopped by {exc}") from None
        record_property(f"hil run {count}", f"{result.status}, verdict {result.verdict}, {out}")
        for c in result.checks:
            outcome = "pass" if c["passed"] else f"FAIL: {c.get('error') or c['value']}"
            record_property(f"hil check {c['name']}", outcome)
        return result

    return run


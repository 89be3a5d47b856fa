"""A controller's slower task beside its I/O period (``controllers.base.SlowTask``): the step of period k runs on
the snapshot of period k and its result is due at period k + d, inline (lockstep) as in the worker thread
(realtime), where a result not ready by k + d is applied at the first period after it is and counted late;
the bench's ``take_step`` skips a step; a step's error reaches the period; bad latencies are refused."""

import copy
import threading

import numpy as np
import pytest

from controllers.base import Context, ControllerError, Reference
from hil.lockstep import ClosedLoop, RunSpec
from hil.stack import ControllerStack
from machine import params

P = params.load()
DT, EVERY_S = 1e-3, 0.02


def context(threaded=False, hook=None, latency_s=None):
    P_ = P
    if latency_s is not None:
        P_ = copy.deepcopy(P)
        P_["control"]["rates"]["motion_latency_s"] = latency_s
    return Context("test", None, {}, DT, Reference(lambda t: (0.4, 0.3)), P_, "independent", EVERY_S, 1.0,
                   step_hook=hook, threaded=threaded)


def test_the_result_of_period_k_is_due_at_k_plus_the_latency_and_computed_on_period_ks_snapshot():
    ctx = context()
    task = ctx.slow_task(lambda t, snap: (t, snap * 2))
    assert (task.every, task.delay, task.threaded) == (20, 5, False)     # control.rates: 20 ms, 5 ms
    got = {}
    for k in range(60):
        if task.starts(k):
            task.submit(k, k + 0.5)
        r = task.due(k)
        if r is not None:
            got[k] = r
    assert got == {5: (0.0, 1.0), 25: (0.02, 41.0), 45: (0.04, 81.0)}
    assert ctx.steps == {"motion_steps": 3, "skipped_steps": 0, "late_motion_steps": 0}


def test_a_skipped_step_gives_nothing_to_apply_and_is_counted():
    ctx = context(hook=lambda t: abs(t - 0.02) > 1e-9)                 # the step at 20 ms is skipped
    task = ctx.slow_task(lambda t, snap: t)
    due = []
    for k in range(60):
        if task.starts(k):
            task.submit(k, None)
        if task.due(k) is not None:
            due.append(k)
    assert due == [5, 45]
    assert ctx.steps == {"motion_steps": 2, "skipped_steps": 1, "late_motion_steps": 0}


def test_latency_zero_applies_in_the_steps_own_period_and_a_full_period_at_the_next_step():
    for latency, first in ((0.0, 0), (EVERY_S, 20)):
        task = context(latency_s=latency).slow_task(lambda t, snap: snap)
        due = []
        for k in range(41):
            if task.starts(k):
                task.submit(k, k)
            if (r := task.due(k)) is not None:
                due.append((k, r))
        assert due[:2] == [(first, 0), (first + 20, 20)]


@pytest.mark.parametrize("latency", [-1e-3, 2.5e-3 + 1e-4, 0.021, float("nan")])
def test_a_latency_outside_whole_periods_up_to_the_step_is_refused_naming_the_parameter(latency):
    with pytest.raises(ControllerError, match=r"control\.rates\.motion_latency_s: must be a whole number of I/O "
                                              r"periods .* from 0 to the task's period 0\.02 s"):
        context(latency_s=latency).slow_task(lambda t, snap: snap)


def test_in_the_worker_a_result_ready_in_time_is_applied_at_k_plus_d_and_a_late_one_when_ready():
    ctx = context(threaded=True)
    release, finished = threading.Event(), threading.Event()

    def step(t, snap):
        if snap == "held":
            release.wait()
        finished.set()
        return snap

    task = ctx.slow_task(step)
    assert task.threaded and task.thread.is_alive()
    task.submit(0, "on time")
    assert task.due(0) is None and not finished.is_set()                     # held until the period is done
    ctx.release_tasks()
    finished.wait()
    assert [task.due(k) for k in range(6)] == [None] * 5 + ["on time"]
    finished.clear()
    task.submit(20, "held")
    ctx.release_tasks()
    assert [task.due(k) for k in range(20, 30)] == [None] * 10               # due at 25, still computing
    release.set()
    finished.wait()
    while task._pending[0].done is False:                                     # the worker stores the result
        threading.Event().wait(1e-3)
    assert task.due(30) == "held"
    assert ctx.steps == {"motion_steps": 2, "skipped_steps": 0, "late_motion_steps": 1}
    task.close()
    assert task.thread is None


def test_a_steps_error_reaches_the_period_inline_and_from_the_worker():
    def step(t, snap):
        raise ValueError(f"no solution at {t:g} s")

    with pytest.raises(ValueError, match="no solution at 0 s"):
        context().slow_task(step).submit(0, None)
    task = context(threaded=True).slow_task(step)
    task.submit(0, None)
    with pytest.raises(ValueError, match="no solution at 0 s"):
        task.close()


def test_the_thesis_controllers_valve_commands_follow_each_motion_step_d_periods_later():
    loop = ClosedLoop(RunSpec(controller="mbc_orig", load_kg=100.0, duration_s=1.6), P)
    stack, board = loop.stack, loop.board
    ctl = stack.controller
    d = ctl.motion.delay
    changed, before = [], board.commands.valves_on.copy()
    for k in range(stack.n_periods):
        stack.period(k)
        now = board.commands.valves_on.copy()
        if ctl._applied_at == k:
            assert np.array_equal(now, ctl.applied.on) and ctl.applied.t == (k - d) * stack.dt
        if not np.array_equal(now, before):
            changed.append(k)
        before = now
        board.step()
        board.commit()
    assert changed and all(k % ctl.every == d for k in changed)       # the DVS switch only d after a step
    assert ctl._applied_at == stack.n_periods - ctl.every + d


def test_a_worker_that_is_never_late_gives_the_inline_run_bit_for_bit():
    spec = RunSpec(controller="mbc_orig", load_kg=100.0, duration_s=1.5)

    def run(threaded):
        loop = ClosedLoop(spec, P)
        stack = ControllerStack(spec, P, loop.io, home=loop.traj(0.0), io_period=loop.plant.io_period,
                                threaded=threaded)
        task = stack.controller.motion
        assert task.threaded == threaded
        rows = []
        for k in range(stack.n_periods):
            rows.append(stack.period(k).copy())
            stack.ctx.release_tasks()
            while threaded and task._pending and not task._pending[-1].done:   # the worker keeps up
                threading.Event().wait(1e-4)
            loop.board.step()
            loop.board.commit()
        stack.close()
        return np.array(rows), stack.counts()

    inline, worker = run(False), run(True)
    assert np.array_equal(inline[0], worker[0])
    assert inline[1] == worker[1] == {"motion_steps": 75, "skipped_steps": 0, "late_motion_steps": 0}

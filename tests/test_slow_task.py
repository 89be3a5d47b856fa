"""A controller's slower task beside its I/O period (``controllers.base.SlowTask``): the step of period k runs on
the snapshot of period k and its result is due at period k + d, inline (lockstep) as in the worker process or
thread (realtime), where a result not ready by k + d is applied at the first period after it is and counted
late; the bench's ``take_step`` skips a step; a step's error reaches the period; bad latencies are refused;
the worker process gets the calls forwarded to it (live parameters) before its next step."""

import copy
import multiprocessing
import os
import threading

import numpy as np
import pytest

from controllers.base import Context, ControllerError, Reference
from hil.lockstep import ClosedLoop, RunSpec
from hil.stack import ControllerStack
from machine import params

P = params.load()
DT, EVERY_S = 1e-3, 0.02


def context(threaded=False, hook=None, latency_s=None, worker="process"):
    P_ = P
    if latency_s is not None:
        P_ = copy.deepcopy(P)
        P_["control"]["rates"]["motion_latency_s"] = latency_s
    return Context("test", None, {}, DT, Reference(lambda t: (0.4, 0.3)), P_, "independent", EVERY_S, 1.0,
                   step_hook=hook, threaded=threaded, worker=worker)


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


@pytest.mark.parametrize("worker", ["thread", "process"])
def test_in_the_worker_a_result_ready_in_time_is_applied_at_k_plus_d_and_a_late_one_when_ready(worker):
    ctx = context(threaded=True, worker=worker)
    events = multiprocessing if worker == "process" else threading   # Events shared with a forked worker
    release, finished = events.Event(), events.Event()

    def step(t, snap):
        if snap == "held":
            release.wait()
        finished.set()
        return snap

    task = ctx.slow_task(step)
    if worker == "thread":
        assert task.threaded and task.thread.is_alive()
    else:
        ctx.start_tasks()
        assert task.threaded and task.thread is None and task.process.pid != os.getpid()
    task.submit(0, "on time")
    assert task.due(0) is None and not finished.is_set()                     # held until the period is done
    ctx.release_tasks()
    finished.wait()
    assert task.settle()
    assert [task.due(k) for k in range(6)] == [None] * 5 + ["on time"]
    finished.clear()
    task.submit(20, "held")
    ctx.release_tasks()
    assert [task.due(k) for k in range(20, 30)] == [None] * 10               # due at 25, still computing
    release.set()
    finished.wait()
    assert task.settle()                                                       # the worker's result is in
    assert task.due(30) == "held"
    assert ctx.steps == {"motion_steps": 2, "skipped_steps": 0, "late_motion_steps": 1}
    assert len(task.compute_s) == 2
    task.close()
    assert task.thread is None and task.process is None


class Gain:
    """A step's owner with a live parameter: the worker process holds its own copy."""

    def __init__(self):
        self.gain, self.pid = 2.0, os.getpid()

    def step(self, t, snap):
        return snap * self.gain, os.getpid()

    def apply_param(self, name, value):
        setattr(self, name, value)


def test_the_worker_process_runs_the_step_on_its_copy_and_gets_forwarded_calls_before_its_next_step():
    ctx = context(threaded=True)
    owner = Gain()
    task = ctx.slow_task(owner.step)
    ctx.start_tasks()
    got = []
    for k in range(60):
        if task.starts(k):
            task.submit(k, float(k))
        if k == 30:                                     # a live parameter set after period 30's records
            owner.apply_param("gain", 3.0)
            ctx.forward("apply_param", "gain", 3.0)
        ctx.release_tasks()
        assert task.settle()
        if (r := task.due(k)) is not None:
            got.append((k, r[0]))
            assert r[1] == task.process.pid != os.getpid()              # computed in the worker
    assert got == [(5, 0.0), (25, 40.0), (45, 120.0)]
    task.close()


def test_a_skipped_step_in_the_worker_process_is_never_sent_and_gives_nothing():
    ctx = context(threaded=True, hook=lambda t: abs(t - 0.02) > 1e-9)
    task = ctx.slow_task(lambda t, snap: t)
    due = []
    for k in range(60):
        if task.starts(k):
            task.submit(k, None)
        ctx.release_tasks()
        assert task.settle()
        if task.due(k) is not None:
            due.append(k)
    task.close()
    assert due == [5, 45] and len(task.compute_s) == 2
    assert ctx.steps == {"motion_steps": 2, "skipped_steps": 1, "late_motion_steps": 0}


def test_a_steps_error_reaches_the_period_inline_and_from_the_worker():
    def step(t, snap):
        raise ValueError(f"no solution at {t:g} s")

    with pytest.raises(ValueError, match="no solution at 0 s"):
        context().slow_task(step).submit(0, None)
    for worker in ("thread", "process"):
        task = context(threaded=True, worker=worker).slow_task(step)
        task.submit(0, None)
        with pytest.raises(ValueError, match="no solution at 0 s") as err:
            task.close()
        if worker == "process":                          # with the worker's traceback
            assert "in the slow task's worker process" in "".join(err.value.__notes__)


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

    def run(threaded, worker="process"):
        loop = ClosedLoop(spec, P)
        stack = ControllerStack(spec, P, loop.io, home=loop.traj(0.0), io_period=loop.plant.io_period,
                                threaded=threaded, worker=worker)
        task = stack.controller.motion
        assert task.threaded == threaded
        stack.ctx.start_tasks()
        rows = []
        for k in range(stack.n_periods):
            rows.append(stack.period(k).copy())
            stack.ctx.release_tasks()
            assert task.settle()                                            # the worker keeps up
            loop.board.step()
            loop.board.commit()
        stack.close()
        return np.array(rows), stack.counts()

    inline = run(False)
    for worker in ("thread", "process"):
        beside = run(True, worker)
        assert np.array_equal(inline[0], beside[0]), worker
        assert inline[1] == beside[1] == {"motion_steps": 75, "skipped_steps": 0, "late_motion_steps": 0}

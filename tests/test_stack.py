"""The stack's two halves: the controller under test behind ``controllers.base.Controller`` and the bench's
``hil.meter.Meter`` on the same sensor frame."""

import numpy as np
import pytest

from controllers.base import Context, Controller, Reference
from drivers.base import BoardIO
from drivers.memory import MemoryLink
from hil.lockstep import ClosedLoop, RunSpec, build_plant
from hil.meter import LOOP_SLICES, Meter
from machine import params
from plant_rt.board import MockIOBoard
from plant_rt.sensors import SensorBoard
from recordings import channels as C

P = params.load()


class ClosedValves(Controller):
    """A controller under test that keeps every valve closed and reports fixed signals."""

    def __init__(self, ctx):
        super().__init__(ctx)
        self.x_ref = np.array([0.41, 0.36])
        self.v_cst = np.array([0.01, -0.02])
        self.p_ref = np.array([5e6, 6e6])
        self.mode_target, self.mode_actual = (3, 4), (1, 2)
        self.periods = 0

    def period(self, k):
        self.io.valves.close_all()
        self.periods += 1


def test_the_meter_records_the_controllers_signals_beside_its_measurements_and_integrates_the_energies():
    spec = RunSpec(controller="mbc_orig")
    plant = build_plant(spec, P, (0.40, 0.35))
    board = MockIOBoard(plant, SensorBoard(P, 3))
    io = BoardIO(MemoryLink(board))
    ref = Reference(lambda t: (0.40, 0.35))
    ctx = Context("closed_valves", io, {}, plant.io_period, ref, P, "independent", 0.02, 0.04)
    ctl, meter = ClosedValves(ctx), Meter(io, P, plant.io_period, (0.01, 0.02), ref)
    e_pm = 0.0
    for k in range(40):
        io.poll()
        ctl.period(k)
        row = meter.period(k, ctl).copy()
        e_pm += io.torque_speed.torque() * io.torque_speed.speed() * plant.io_period
        for name in ("x_ref", "v_cst", "p_ref"):
            assert np.array_equal(row[LOOP_SLICES[name]], getattr(ctl, name))
        assert tuple(row[LOOP_SLICES["mode_t"]]) == (3, 4) and tuple(row[LOOP_SLICES["mode_a"]]) == (1, 2)
        assert np.array_equal(row[LOOP_SLICES["x"]], io.encoders.positions())
        assert np.array_equal(row[LOOP_SLICES["p_line"]], io.pressures.read_array()[0:2])
        assert row[LOOP_SLICES["moving"]][0] == float(10 <= k <= 20)
        board.step()
        board.commit()
    assert ctl.periods == 40
    assert e_pm != 0.0 and meter.energy()["E_PM"] == e_pm


def test_the_meter_s_energies_are_7_3_s_sums_on_the_drivers_arrays_exactly():
    """A moving boom under the MBC: E_IN = sum p_line dV and E_OUT = sum F v dt, taken here with numpy on the
    drivers' arrays, equal the meter's to the last bit."""
    loop = ClosedLoop(RunSpec(controller="mbc_orig", duration_s=1.5), P)
    stack, io = loop.stack, loop.stack.io
    aa, ab = stack.meter.areas
    e_in, e_out, vol_prev = np.zeros(2), np.zeros(2), None
    for k in range(stack.n_periods):
        stack.period(k)
        p, vol = io.pressures.read_array(), io.flow.volumes()
        if vol_prev is not None:
            e_in += p[0:2] * (vol - vol_prev)
        vol_prev = vol
        e_out += np.array([p[2] * aa - p[3] * ab, p[4] * aa - p[5] * ab]) * io.encoders.velocities() * stack.dt
        loop.board.step()
        loop.board.commit()
    e = stack.meter.energy()
    assert e_in.all() and e_out.all()
    assert e["E_IN"] == float(e_in.sum()) and e["E_OUT"] == float(e_out.sum())
    assert np.array_equal(stack.meter.e_meas["E_IN"], e_in) and np.array_equal(stack.meter.e_meas["E_OUT"], e_out)


def test_the_meter_records_what_numpy_broadcasts_of_a_controller_s_own_kinds_of_value():
    spec = RunSpec(controller="mbc_orig")
    plant = build_plant(spec, P, (0.40, 0.35))
    io = BoardIO(MemoryLink(MockIOBoard(plant, SensorBoard(P, 3))))
    ref = Reference(lambda t: (0.40, 0.35))
    ctx = Context("closed_valves", io, {}, plant.io_period, ref, P, "independent", 0.02, 0.04)
    ctl, meter = ClosedValves(ctx), Meter(io, P, plant.io_period, (0.01, 0.02), ref)
    ctl.x_ref, ctl.v_cst, ctl.mode_target = 0.5, np.float64(0.25), np.array(7)     # one value for both actuators
    io.poll()
    row = meter.period(0, ctl)
    assert row[LOOP_SLICES["x_ref"]].tolist() == [0.5, 0.5] and row[LOOP_SLICES["v_cst"]].tolist() == [0.25, 0.25]
    assert row[LOOP_SLICES["mode_t"]].tolist() == [7, 7] and row[LOOP_SLICES["p_ref"]].tolist() == [5e6, 6e6]
    assert np.array_equal(row[LOOP_SLICES["x"]], io.encoders.positions())


@pytest.mark.parametrize("controller", ["mbc_orig", "proportional"])
def test_the_thesis_controllers_records_are_each_applied_motion_step_and_each_new_dhpms_decision(controller):
    loop = ClosedLoop(RunSpec(controller=controller, load_kg=100.0, duration_s=0.5), P)
    stack = loop.stack
    ctl = stack.controller
    d = ctl.motion.delay
    assert d == round(P["control"]["rates"]["motion_latency_s"] / stack.dt) > 0
    layouts = {t: C.STANDARD[t].layout for t in (C.CONTROLLER_MBC, C.CONTROLLER_DHPMS)}
    rows, mbc_at, dhpms = [], [], 0
    for k in range(stack.n_periods):
        rows.append(row := stack.period(k).copy())
        loop.board.step()
        loop.board.commit()
        for topic, values in ctl.records(k).items():
            layouts[topic].encode(values)                     # the channel's fields, in order
            if topic == C.CONTROLLER_MBC:                     # the step of period k - d, applied in period k
                mbc_at.append(k)
                sampled = rows[k - d]
                assert values[0] == (k - d) * stack.dt
                assert values[5:7] == list(sampled[LOOP_SLICES["x_ref"]]) == list(row[LOOP_SLICES["x_ref"]])
                assert values[9:13] == list(sampled[LOOP_SLICES["x"]]) + list(sampled[LOOP_SLICES["v"]])
                assert list(row[LOOP_SLICES["v_cst"]]) == list(ctl.applied.v_cst)
            else:
                dhpms += 1
                assert values[-10:-8] == list(row[LOOP_SLICES["p_ref"]])
                assert values[-8:-6] == list(row[LOOP_SLICES["p_line"]])
    assert mbc_at == list(range(d, stack.n_periods, ctl.every))
    assert 0 < dhpms <= ctl.dhpms.decisions
    assert stack.counts() == {"motion_steps": len(mbc_at), "skipped_steps": 0, "late_motion_steps": 0}
    assert C.CONTROLLER_DHPMS not in ctl.records(stack.n_periods - 1)   # no new decision since the last call


def test_a_lockstep_period_sends_its_commands_and_sync_before_the_period_is_measured_on_the_same_frame():
    """The controller process's lockstep period (also ``hil rerun``'s): the command part, the heartbeat and
    ``Sync(k)`` (the board may step on), then ``measure(k)``, all inside the snapshot of frame k."""
    import contextlib
    import types

    from hil.run.controller import lockstep_period
    from machine.faults import TimingFaults

    log = []

    class Link:
        @contextlib.contextmanager
        def snapshot(self, seq=None):
            log.append(f"frame {seq}")
            yield
            log.append("frame released")

        def heartbeat(self, state):
            log.append("heartbeat")

        def pump(self):
            log.append("pump")

        def sync(self, k):
            log.append(f"sync {k}")

    class Stack:
        dt, row = 1e-3, np.zeros(3)

        def command(self, k):
            log.append("command")

        def measure(self, k):
            log.append("measure")
            return np.full(3, float(k))

    rows = np.zeros((20, 3))
    io = types.SimpleNamespace(link=Link())
    for k in (9, 10):
        log.clear()
        lockstep_period(io, Stack(), k, rows, TimingFaults([], 1, loop="io"), 10, seq=k)
        beat = ["heartbeat"] if k == 10 else []
        assert log == [f"frame {k}", "command", *beat, "pump", f"sync {k}", "measure", "frame released"]
        assert rows[k].tolist() == [k, k, k]


@pytest.mark.parametrize("latency_s, submitted_in", [(5e-3, "measure"), (0.0, "command")])
def test_the_thesis_controller_submits_its_motion_step_after_the_period_s_commands_unless_it_runs_inline(
        latency_s, submitted_in):
    """With a motion latency the MBC's filters and its step's submission wait for ``after_send`` (off the
    commands' path); with latency 0 the step's result is due in its own period, so both come first."""
    p = params.load()
    p["control"]["rates"]["motion_latency_s"] = latency_s
    loop = ClosedLoop(RunSpec(controller="mbc_orig", duration_s=0.1), p)
    stack, ctl = loop.stack, loop.stack.controller
    steps = stack.ctx.steps                      # inline (lockstep, in process): a step runs at its submission
    for k in range(2 * ctl.every + 1):
        before = steps["motion_steps"]
        stack.command(k)
        in_command = steps["motion_steps"] - before
        stack.measure(k)
        in_measure = steps["motion_steps"] - before - in_command
        starts = k % ctl.every == 0
        assert (in_command, in_measure) == ((starts, 0) if submitted_in == "command" else (0, starts))
        loop.board.step()
        loop.board.commit()
    assert steps["motion_steps"] == 3


@pytest.mark.parametrize("controller", ["mbc_orig", "proportional"])
def test_a_motion_result_crosses_from_the_worker_with_its_commands_and_record_intact(controller):
    """What the worker process sends per motion step (pickled) gives the controller process the same
    commands, references and '/controller/mbc' values as the result in hand; the valve controller's output
    objects stay behind."""
    import pickle

    loop = ClosedLoop(RunSpec(controller=controller, load_kg=100.0, duration_s=0.1), P)
    stack = loop.stack
    for k in range(3 * stack.controller.every):
        stack.period(k)
        loop.board.step()
        loop.board.commit()
    r = stack.controller.applied
    back = pickle.loads(pickle.dumps(r, protocol=pickle.HIGHEST_PROTOCOL))
    assert r.out is not None and back.out is None
    for name in ("x_ref", "x", "v", "v_cst", "on", "spool", "p_ref", "q_est"):
        a, b = getattr(r, name), getattr(back, name)
        assert (a is None and b is None) or (a.dtype == b.dtype and np.array_equal(a, b)), name
    assert (back.t, back.mode_target, back.mode_actual) == (r.t, r.mode_target, r.mode_actual)
    layout = C.STANDARD[C.CONTROLLER_MBC].layout
    assert all(type(x) in (int, float) for x in r.record)                  # plain numbers: cheap to pickle
    assert layout.encode(back.record) == layout.encode(r.record)          # the bytes recorded (NaN included)

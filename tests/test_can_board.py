"""The CAN backend (drivers/can_backend.py) and the board side (hil/board/can_board.py) over a real Zenoh bus.

One process, two buses (the controller's and the board's sessions) on loopback. The same MockIOBoard is read
through a MemoryLink and through a CanLink + CanBoard: every reading must be identical, period by period,
because the frames carry the raw data exactly and the interfaces do the decoding.
"""

import math
import time

import can
import numpy as np
import pytest
from conftest import bus_pair

from drivers.base import BoardIO
from drivers.can_backend import BoardTimeout, CanLink
from drivers.memory import MemoryLink
from hil.board.can_board import SAFE_STATE, CanBoard
from machine import boom, params
from machine import layout as L
from machine.can.codec import Codec
from plant_rt.board import MockIOBoard
from plant_rt.fluid import oil_for_pressure
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard

P = params.load()
C = Codec()


def hold_lines(p, gauge=10e6):
    for line in (0, 1):
        p.s[L.S_W_LINE + line] = oil_for_pressure(gauge, p.prm[L.P_V_LINE + line], 0.0, p.prm[L.P_BULK])[0]
        p.s[L.S_P_LINE + line] = gauge


@pytest.fixture
def bench():
    with bus_pair("hil/test-board") as (board_bus, ctrl_bus, e):
        plant = Plant(PlantConfig(load_kg=100.0), P)
        plant.set_pose(*boom.joints_from_cylinders(plant.geometry, 0.40, 0.35))
        board = MockIOBoard(plant, SensorBoard(P, 2))
        cb = CanBoard(board, board_bus)
        io = BoardIO(CanLink(ctrl_bus), board.sensors.datasheet)
        cb.publish()                                        # the power-up frame the controller side waits for
        assert io.link.wait_frame(timeout=2.0).seq == 0
        yield plant, board, cb, io, ctrl_bus, e


def readings(io):
    ts = io.torque_speed
    return [io.pressures.read_array(), io.encoders.positions(), io.encoders.velocities(), io.flow.flows(),
            io.flow.volumes(), io.thermometers.temperatures(), io.valves.currents(), io.valves.states(),
            np.array([ts.torque(), ts.speed(), ts.angle(), ts.travelled()]),
            np.array([io.encoders.counts("lift"), io.flow.counts("A")])]


def test_can_io_reproduces_in_memory_readings_over_a_real_bus(bench):
    plant, board, cb, io, _, _ = bench
    mem = BoardIO(MemoryLink(board))
    for name, x in zip(("encoder.lift", "encoder.tilt"), plant.cylinders()["x"]):
        io.encoders.set_reference(name, float(x))
        mem.encoders.set_reference(name, float(x))
    for k in range(300):
        for drv in (io, mem):                               # the same commands to both drivers' states
            if k == 20:                                     # extend lift (PA + BT); io's go through the bus
                drv.valves.set("lift.PA.3", True)
                drv.valves.set("lift.BT.4", True)
            if k == 200:
                drv.valves.close_all()
        io.link.sync(k)
        assert cb.wait_sync(2.0) == k
        cb.step()
        hold_lines(plant)
        f = io.link.wait_frame(after_seq=k, timeout=2.0)
        assert f.seq == board.raw.seq == k + 1
        mem.poll()
        io.poll()
        for a, b in zip(readings(mem), readings(io)):
            assert np.array_equal(a, b, equal_nan=True), k
    assert board.commands.valves_on.sum() == 0 and cb.commands_applied == 2     # two syncs with commands
    x = plant.cylinders()["x"][0]
    assert io.encoders.position("lift") == pytest.approx(x, abs=2e-5) and x > 0.40 + 1e-3     # it moved
    assert not io.link.errors and not cb.errors


def test_commands_reach_the_board_as_sent(bench):
    plant, board, cb, io, _, _ = bench
    rng = np.random.default_rng(4)
    on = rng.random(48) < 0.5
    io.valves.set_all(on)
    io.prop.set_all([0.5, -0.25])
    mode = rng.integers(0, 3, 18)
    a_on, a_off = rng.uniform(0, 2 * math.pi, 18), rng.uniform(0, 2 * math.pi, 18)
    io.dhpms.set_windows(mode, a_on, a_off)
    io.prime_mover.set_rpm(1200.0)
    io.link.sync(0)
    assert cb.wait_sync(2.0) == 0
    cmd = board.commands
    assert np.array_equal(cmd.valves_on, on)
    assert np.allclose(cmd.spool, [0.5, -0.25], atol=1 / 32767)
    assert np.array_equal(cmd.dhpms_mode, mode)
    q = 2 * math.pi / 65536
    for got, want in ((cmd.dhpms_on, a_on), (cmd.dhpms_off, a_off)):
        assert np.all(np.abs((got - want + math.pi) % (2 * math.pi) - math.pi) <= q / 2 + 1e-12)
    assert cmd.speed_ref == pytest.approx(1200.0 * 2 * math.pi / 60, abs=1e-4)
    u = plant.inputs
    assert np.array_equal(u.dhpms_mode, mode) and u.shaft_speed_ref == pytest.approx(cmd.speed_ref)
    assert np.array_equal(board.coils.on, on)
    # commands sent after a sync are applied with the next one
    io.link.sync(1)
    io.valves.close_all()
    io.link.sync(2)
    assert cb.wait_sync(2.0) == 1 and np.array_equal(board.commands.valves_on, on)
    assert cb.wait_sync(2.0) == 2 and board.commands.valves_on.sum() == 0
    # batch mode: commands are queued and sent with the sync
    io.link.batch = True
    io.valves.set("tilt.PB.5", True)
    time.sleep(0.1)                                          # time enough for a frame, had one been sent
    assert cb.poll() == [] and board.commands.valves_on.sum() == 0       # nothing was sent
    io.link.sync(3)
    assert cb.wait_sync(2.0) == 3 and board.commands.valves_on[1 * 24 + 2 * 6 + 5]


def test_malformed_and_foreign_frames_are_counted_and_ignored(bench):
    plant, board, cb, io, _, e = bench
    with can.Bus(interface="zenoh", channel="hil/test-board", connect=e) as rogue:
        assert rogue.wait_for_peers(5.0)
        good = C.encode_raw(board.raw)
        bad_mode = bytearray(C.encode_dhpms(np.zeros(18), np.zeros(18), np.zeros(18))[0].data)
        bad_mode[3] = 9                                     # an invalid mode, with a valid end-to-end CRC
        bad_mode = C.layouts["DhpmsWindows0"]._sealed(bytes(bad_mode))
        rogue.send_batch([
            can.Message(arbitration_id=0x200, is_extended_id=False, is_fd=True, data=bytes(good[0].data[:32])),
            can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(6)),
            can.Message(arbitration_id=0x100, is_extended_id=False, is_fd=True, data=bytes(8)),   # CRC wrong
            can.Message(arbitration_id=0x3FF, is_extended_id=False, is_fd=True, data=bytes(64)),
            can.Message(arbitration_id=0x100, is_extended_id=True, is_fd=True, data=bytes(6)),
            can.Message(arbitration_id=0x110, is_extended_id=False, is_fd=True, data=bytes(bad_mode)),
            can.Message(arbitration_id=0x200, is_extended_id=False, is_remote_frame=True, dlc=8),
            C.encode_sync(7),
        ])
        before = board.commands
        assert cb.wait_sync(2.0) == 7
        assert board.commands is before                     # nothing applied
        assert cb.errors == {"bad_length": 2, "bad_crc": 1, "unknown_id": 2, "bad_value": 1, "not_data": 1}
        cb.step()
        f = io.link.wait_frame(timeout=2.0)                 # the board's frames still come through
        assert f.seq == board.raw.seq
        # frames of two senders have no order between them (the rogue's are routed through the board's
        # session): wait for the rogue's to reach the driver side too
        deadline = time.monotonic() + 3.0
        while sum(io.link.errors.values()) < 6 and time.monotonic() < deadline:
            time.sleep(0.01)
            io.link.drain()
        assert io.link.errors == {"bad_length": 2, "bad_crc": 1, "unknown_id": 2, "not_data": 1}
        assert io.link.ignored == {"DhpmsWindows0": 1, "Sync": 1}      # the board's frames: not for us
        assert np.all(np.isfinite(io.pressures.read_array()))


def test_watchdog_safe_state_and_board_timeout(bench):
    plant, board, cb, io, _, _ = bench
    t = [0.0]
    cb.clock = lambda: t[0]                                  # simulated time, as in lockstep
    assert not cb.watchdog(0.05)                             # not armed before the first heartbeat
    io.valves.set("lift.PA.0", True)
    io.link.heartbeat()
    io.link.sync(0)
    cb.wait_sync(2.0)
    assert board.commands.valves_on[0] and cb.heartbeat_age() == 0.0
    t[0] = 0.04
    assert not cb.watchdog(0.05)
    t[0] = 0.051
    assert cb.watchdog(0.05) and cb.state == SAFE_STATE and cb.watchdog_trips == 1
    assert not board.commands.valves_on.any()
    io.valves.set("lift.PA.1", True)                         # ignored while in the safe state
    io.link.sync(1)
    cb.wait_sync(2.0)
    assert not board.commands.valves_on.any() and cb.ignored["safe_state"] == 1
    cb.step()
    io.link.wait_frame(timeout=2.0)                          # the heartbeat sent by safe_state() came before it
    assert io.link.board_heartbeat.state == SAFE_STATE and io.link.board_heartbeat.watchdog_trips == 1
    cb.resume()
    assert cb.state == 0
    with pytest.raises(BoardTimeout, match=r"no sensor frame after period 1 from the I/O board within 0.2 s"):
        io.link.wait_frame(timeout=0.2)

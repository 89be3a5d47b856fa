"""The slow I/O on Modbus TCP (hil/board/modbus_server.py, drivers/slow_io.py, drivers/modbus_backend.py).

A real pymodbus server on 127.0.0.1 (a free port) on a real MockIOBoard, read by the real sync client through
``ModbusSlowIO`` (and by a bare pymodbus client where the wire format itself is the point). The register map
is machine/data/modbus.toml; docs/modbus.md must show it as generated.
"""

import pathlib
import socket
import threading

import numpy as np
import pytest
from pymodbus.client import ModbusTcpClient

from drivers.base import BoardIO
from drivers.memory import MemoryLink
from drivers.modbus_backend import ModbusSlowIO, SlowIOUnavailable
from drivers.slow_io import MemorySlowIO
from hil.board.modbus_server import ModbusBoardServer
from machine import layout as L
from machine import params
from machine.calibration import Calibration
from machine.modbus import (
    DOC_BEGIN,
    DOC_END,
    ILLEGAL_ADDRESS,
    ILLEGAL_VALUE,
    RegisterMap,
    SlowIORefused,
    register_map_markdown,
)
from plant_rt.board import MockIOBoard
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard
from plant_rt.slow_io_module import SlowIOModule

P = params.load()
MAP = RegisterMap(P["modbus"])
DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "modbus.md"


def make_board(seed=3):
    board = MockIOBoard(Plant(PlantConfig(load_kg=100.0), P), SensorBoard(P, seed))
    for _ in range(25):                      # past the RTD converter's first 20 ms conversion
        board.step()
    return board


@pytest.fixture
def bench():
    board = make_board()
    srv = ModbusBoardServer(board, "127.0.0.1", 0)
    port = srv.start()
    io = ModbusSlowIO("127.0.0.1", port, timeout=2.0)
    try:
        yield board, srv, io, port
    finally:
        io.close()
        srv.stop()


def advance(board, srv, periods):
    for _ in range(periods):
        board.step()
    srv.update(board.plant.t)


def test_doc_shows_the_register_map():
    text = DOC.read_text(encoding="utf-8")
    generated = text.split(DOC_BEGIN, 1)[1].split(DOC_END, 1)[0]
    assert generated.strip() == register_map_markdown(MAP).strip(), \
        "docs/modbus.md is stale: python -m machine.modbus docs/modbus.md"


def test_map_is_contiguous_and_refuses_gaps():
    assert [MAP.size(k) for k in ("input", "holding", "coil", "discrete")] == [15, 4, 1, 6]
    tree = {**P["modbus"], "register": [dict(r) for r in P["modbus"]["register"]]}
    tree["register"][1]["address"] = 2
    with pytest.raises(ValueError, match="contiguous"):
        RegisterMap(tree)


def test_identity_and_word_order(bench):
    board, srv, io, port = bench
    ident = io.identity()
    assert ident["board_id"] == 0x4448 and ident["firmware"] == "1.0" and ident["serial_number"] == 20160001
    assert ident["io_period_s"] == pytest.approx(1e-3)
    assert ident["uptime_s"] == pytest.approx(board.raw.t_us * 1e-6)
    c = ModbusTcpClient("127.0.0.1", port=port)
    try:
        regs = c.read_input_registers(2, count=2, device_id=1).registers
        assert regs == [20160001 >> 16, 20160001 & 0xFFFF]                  # high word first
        assert c.convert_from_registers(regs, c.DATATYPE.UINT32, word_order="big") == 20160001
        info = c.read_device_information(device_id=1).information
        assert info[0] == b"dh-hil-bench" and info[1] == b"0x4448"
    finally:
        c.close()


def test_temperatures_are_the_boards_decoded_values(bench):
    board, srv, io, port = bench
    rtd = Calibration.from_datasheet(board.sensors.datasheet).rtd
    board.sensors.inject("temperature.oil.return", bias=-40.0)             # a cold reading through the filter
    for _ in range(4):
        advance(board, srv, 300)
        truth = dict(zip(("temperature.oil.tank", "temperature.oil.return"), rtd.celsius(board.raw.temperature_code)))
        got = io.temperatures()
        assert set(got) == set(truth)
        for name in truth:
            assert abs(got[name] - truth[name]) <= 0.005 + 1e-9            # half a 0.01 degC step
    assert got["temperature.oil.return"] < got["temperature.oil.tank"] - 5.0
    assert io.temperature("tank") == got["temperature.oil.tank"]


def test_power_up_status(bench):
    board, srv, io, port = bench
    st = io.drive_status()
    w0 = board.plant.inputs.shaft_speed_ref
    assert (st.ready, st.enabled, st.running, st.at_speed, st.fault, st.external_setpoint) == \
        (True, True, True, True, False, False)
    assert st.word == 0b1111
    assert st.speed_rad_s == pytest.approx(board.plant.s[L.S_OMEGA], abs=0.005)
    assert st.reference_rad_s == pytest.approx(w0, abs=0.005)
    assert st.torque_Nm == pytest.approx(board.plant.s[L.S_TORQUE], abs=0.005)
    assert io.settings() == {"drive_enable": 1, "speed_setpoint": pytest.approx(w0, abs=0.005),
                             "heartbeat_timeout_ms": 0, "heartbeat": 0}
    assert io.read_table("discrete") == {"ready": 1, "enabled": 1, "running": 1, "at_speed": 1, "fault": 0,
                                         "external_setpoint": 0}


def test_setpoint_and_enable_reach_the_board_at_update(bench):
    board, srv, io, port = bench
    io.set_speed(50.0)
    assert board.commands.speed_ref is None                                 # nothing acts before update()
    srv.update(board.plant.t)
    assert board.commands.speed_ref == pytest.approx(50.0)
    assert board.plant.inputs.shaft_speed_ref == pytest.approx(50.0)
    advance(board, srv, 400)                                                # 200 rad/s^2: 0.27 s to get there
    st = io.drive_status()
    assert st.at_speed and st.speed_rad_s == pytest.approx(50.0, abs=0.02)

    io.enable_drive(False)
    srv.update(board.plant.t)
    assert board.commands.speed_ref == 0.0
    st = io.drive_status()
    assert not st.enabled and not st.at_speed and st.running and st.reference_rad_s == 0.0
    io.set_speed(60.0)                                                      # stored, not applied while disabled
    advance(board, srv, 300)
    assert board.commands.speed_ref == 0.0
    st = io.drive_status()
    assert not st.running and abs(st.speed_rad_s) < 1.0 and io.settings()["speed_setpoint"] == pytest.approx(60.0)

    io.enable_drive(True)
    srv.update(board.plant.t)
    assert board.commands.speed_ref == pytest.approx(60.0)
    assert io.drive_status().enabled


def test_can_setpoint_wins_while_enabled_and_not_while_disabled(bench):
    board, srv, io, port = bench
    can_side = BoardIO(MemoryLink(board)).prime_mover                       # writes speed_ref as CAN SpeedSetpoint does
    can_side.set_speed(80.0)
    srv.update(board.plant.t)
    st = io.drive_status()
    assert st.external_setpoint and st.reference_rad_s == pytest.approx(80.0)
    io.enable_drive(False)
    srv.update(board.plant.t)
    can_side.set_speed(90.0)
    srv.update(board.plant.t)
    assert board.plant.inputs.shaft_speed_ref == 0.0                        # a disabled drive holds 0
    assert not io.drive_status().external_setpoint


def test_out_of_range_writes_are_refused(bench):
    board, srv, io, port = bench
    with pytest.raises(SlowIORefused) as exc:
        io.set_speed(200.0)                                                 # beyond 157.08 rad/s
    assert exc.value.code == ILLEGAL_VALUE
    with pytest.raises(ValueError):
        io.set_speed(-1.0)                                                  # not even encodable
    c = ModbusTcpClient("127.0.0.1", port=port)
    try:
        rr = c.write_register(0, 2, device_id=1)                            # drive_enable is 0 or 1
        assert rr.isError() and rr.exception_code == ILLEGAL_VALUE
        rr = c.write_registers(1, [5000, 60001], device_id=1)               # all or nothing
        assert rr.isError() and rr.exception_code == ILLEGAL_VALUE
        rr = c.read_input_registers(14, count=2, device_id=1)               # past the table
        assert rr.isError() and rr.exception_code == ILLEGAL_ADDRESS
    finally:
        c.close()
    srv.update(board.plant.t)
    assert board.commands.speed_ref is None
    assert io.settings()["speed_setpoint"] == pytest.approx(board.plant.inputs.shaft_speed_ref, abs=0.005)


def test_watchdog_trips_and_reset(bench):
    board, srv, io, port = bench
    t = 10.0
    srv.update(t)
    io.set_heartbeat_timeout(0.05)
    srv.update(t)
    for _ in range(5):                                                      # fed every 40 ms: no trip
        t += 0.04
        io.heartbeat()
        srv.update(t)
    assert not io.drive_status().fault
    c = ModbusTcpClient("127.0.0.1", port=port)
    try:
        assert not c.write_register(MAP["heartbeat"].address, io.settings()["heartbeat"], device_id=1).isError()
    finally:
        c.close()                                                           # the same value again: not a heartbeat
    srv.update(t + 0.06)
    st = io.drive_status()
    assert st.fault and not st.ready and not st.enabled and st.watchdog_trips == 1
    assert board.plant.inputs.shaft_speed_ref == 0.0 and io.settings()["drive_enable"] == 0
    with pytest.raises(SlowIORefused, match="drive_enable"):
        io.enable_drive(True)
    io.reset_fault()
    assert io.read_table("coil") == {"fault_reset": 1}
    srv.update(t + 0.07)
    assert io.read_table("coil") == {"fault_reset": 0} and io.drive_status().ready
    io.set_heartbeat_timeout(0.0)
    io.enable_drive(True)
    srv.update(t + 1.0)
    st = io.drive_status()
    assert st.enabled and not st.fault and st.watchdog_trips == 1
    assert board.plant.inputs.shaft_speed_ref == pytest.approx(io.settings()["speed_setpoint"])


def test_reads_while_the_plant_updates(bench):
    board, srv, io, port = bench
    errors, seen = [], []

    def reader():
        try:
            with ModbusSlowIO("127.0.0.1", port) as other:
                for _ in range(150):
                    seen.append(other.identity()["uptime_s"])
        except Exception as exc:                                            # noqa: BLE001 (reported below)
            errors.append(exc)

    th = threading.Thread(target=reader)
    th.start()
    while th.is_alive():
        advance(board, srv, 5)
    th.join()
    assert not errors and len(seen) == 150
    assert np.all(np.diff(seen) >= 0.0)                                     # board time never runs back


def test_memory_backend_reads_the_same(bench):
    board, srv, io, port = bench
    mem = MemorySlowIO(SlowIOModule(board), lambda: board.plant.t)
    assert mem.temperatures() == io.temperatures()
    assert mem.drive_status() == io.drive_status()
    mem.set_speed(40.0)                                                     # in memory: acts at once
    assert board.commands.speed_ref == pytest.approx(40.0)
    with pytest.raises(SlowIORefused):
        mem.set_speed(158.0)


def test_client_errors_without_a_server():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with pytest.raises(SlowIOUnavailable, match=f"127.0.0.1:{port}") as exc:
        ModbusSlowIO("127.0.0.1", port, timeout=0.5)
    assert isinstance(exc.value, ConnectionError)

    board = make_board()
    srv = ModbusBoardServer(board, "127.0.0.1", 0)
    port = srv.start()
    io = ModbusSlowIO("127.0.0.1", port, timeout=0.5)
    io.temperatures()
    srv.stop()
    with pytest.raises(SlowIOUnavailable, match=f"127.0.0.1:{port}"):
        io.temperatures()
    io.close()

"""Receiving without Python on Zenoh's threads (hil/can/fifo.py, ZenohBus's receive path) and the recording
batches (hil/run/topics.py): real Zenoh sessions on loopback."""

import gc
import threading
import time

import can
import pytest
from conftest import bus_pair

from hil.can import config
from hil.can.fifo import TICK_S, SampleFifo
from hil.run import topics
from hil.run.process import realtime_loop


@pytest.fixture
def pair():
    with bus_pair("hil/test-fifo") as (a, b, _):
        yield a, b


def fd(aid, data=b"\x00"):
    return can.Message(arbitration_id=aid, data=data, is_fd=True, bitrate_switch=True, is_extended_id=False)


@pytest.mark.parametrize("timeout", [0.005, 0.3])
def test_recv_times_out_on_time(pair, timeout):
    """Short timeouts poll, long ones block in Zenoh and are woken by the waker thread: either way recv
    returns None after the timeout, and not much later (the waker's tick)."""
    a, _ = pair
    t0 = time.monotonic()
    assert a.recv(timeout) is None
    took = time.monotonic() - t0
    assert timeout <= took < timeout + 4 * TICK_S + 0.05


def test_a_blocked_reader_gets_the_frame_and_shutdown_releases_it(pair):
    a, b = pair
    got, errors = [], []

    def reader():
        try:
            while True:
                got.append(a.recv())                     # no timeout: blocked inside Zenoh
        except can.CanOperationError as exc:
            errors.append(str(exc))

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    time.sleep(0.2)
    b.send(fd(0x123, b"hi"))
    end = time.monotonic() + 5
    while not got and time.monotonic() < end:
        time.sleep(0.01)
    assert [m.arbitration_id for m in got] == [0x123] and bytes(got[0].data) == b"hi"
    a.shutdown()
    t.join(2.0)
    assert not t.is_alive() and errors and "shut down" in errors[0]


def test_recv_batch_gives_a_sample_s_frames_and_unread_puts_them_back(pair):
    a, b = pair
    b.send_batch([fd(0x10), fd(0x11), fd(0x12)])
    frames = a.recv_batch(5.0)
    assert [m.arbitration_id for m in frames] == [0x10, 0x11, 0x12]
    a.unread(frames[1:])
    assert [m.arbitration_id for m in a.recv_batch(0.0)] == [0x11, 0x12]
    assert a.recv_batch(0.05) == []
    st = a.statistics()
    assert st.rx_frames == 3 and st.tx_frames == 0 and b.statistics().tx_frames == 3


def test_recv_frames_and_send_fd_carry_what_messages_carry(pair):
    """The I/O loops' ways: RxFrame records (recv_frames) hold what recv_batch's messages hold; send_fd's
    (id, data) pairs make the sample send_batch makes of the same CAN FD frames (payloads padded alike)."""
    a, b = pair
    samples = []
    b.tap = lambda sample, ts: samples.append(sample)
    b.clock = lambda: 12.5
    pairs = [(0x200, bytes(range(64))), (0x11, b"\x01\x02\x03\x04\x05\x06"), (0x21, bytes(9))]
    b.send_batch([fd(i, d) for i, d in pairs])
    got = a.recv_batch(5.0)                       # as can.Messages
    b.send_fd(pairs)
    assert samples[0] == samples[1]
    frames = a.recv_frames(5.0)                   # as RxFrames
    assert len(got) == len(frames) == 3
    for m, f in zip(got, frames):
        assert (m.arbitration_id, bytes(m.data), m.is_extended_id, m.is_fd, m.bitrate_switch, m.is_remote_frame,
                m.is_error_frame, m.error_state_indicator, m.dlc, m.timestamp) == tuple(f)
    assert [f.arbitration_id for f in frames] == [0x200, 0x11, 0x21]
    assert len(frames[2].data) == 12 and type(frames[0].data) is bytes
    a.unread(got)
    assert a.recv_frames(0.0) == got              # put back: the same messages
    st = b.statistics()
    assert st.tx_frames == 6 and st.tx_bytes == 2 * (64 + 6 + 12)


def test_lockstep_board_stops_at_the_sync_and_keeps_the_next_period_s_commands():
    """Two periods' commands in one transport sample: wait_sync applies the first period's and returns its
    Sync; the rest stays on the bus for the next call (ZenohBus.unread)."""
    import numpy as np

    from hil.board.can_board import CanBoard
    from machine import params
    from machine.can.codec import Codec
    from plant_rt.board import MockIOBoard
    from plant_rt.plant import Plant, PlantConfig
    from plant_rt.sensors import SensorBoard

    P = params.load()
    codec = Codec()
    with bus_pair("hil/test-unread") as (board_bus, ctrl, _):
        board = MockIOBoard(Plant(PlantConfig(load_kg=100.0), P), SensorBoard(P, 1))
        cb = CanBoard(board, board_bus)
        first, second = np.zeros(48, bool), np.zeros(48, bool)
        first[3], second[7] = True, True
        ctrl.send_batch([codec.encode_valves(first), codec.encode_sync(0), codec.encode_valves(second),
                         codec.encode_sync(1)])
        assert cb.wait_sync(5.0) == 0
        assert np.flatnonzero(board.commands.valves_on).tolist() == [3]
        assert cb.wait_sync(5.0) == 1
        assert np.flatnonzero(board.commands.valves_on).tolist() == [7]


def test_sample_fifo_wake_ends_a_blocked_recv_and_is_never_returned():
    import zenoh

    s = zenoh.open(config.resolve(listen=config.endpoint(config.free_port()), env={}).zenoh())
    try:
        f = SampleFifo(s, "hil/test/**", wake_key="hil/test/_wake", wake_payload=b"w")
        out = []
        t = threading.Thread(target=lambda: out.append(f.recv()), daemon=True)
        t.start()
        time.sleep(0.1)
        f.wake()                                     # a wake-up, not a sample: the reader goes on waiting
        time.sleep(0.1)
        assert t.is_alive() and not out
        s.put("hil/test/x", b"data", allowed_destination=zenoh.Locality.SESSION_LOCAL)
        t.join(2.0)
        assert out and out[0].payload.to_bytes() == b"data"
        f.close()
        assert f.recv(None) is None                  # closed: nothing blocks any more
    finally:
        s.close()


def test_recording_batches_round_trip_and_reject_truncation():
    recs = [("/plant/truth", 1_000_000, bytes(range(200))), ("/events", 2, b'{"kind": "x"}'), ("/can/sample", 3, b"")]
    blob = b"".join(topics.pack_record(*r) for r in recs)
    assert topics.unpack_batch(blob) == recs
    for cut in (1, 5, len(blob) - 1):
        with pytest.raises(ValueError):
            topics.unpack_batch(blob[:cut])


def test_a_recording_link_sends_one_sample_per_batch_of_periods():
    """RecordingLink stages records and puts them in one sample every PERIODS_PER_BATCH periods (and on
    flush / finish); the counts it reports at the end are per record."""
    import zenoh

    e = config.endpoint(config.free_port())
    s1 = zenoh.open(config.resolve(listen=e, env={}).zenoh())
    s2 = zenoh.open(config.resolve(connect=e, env={}).zenoh())
    try:
        sub = s2.declare_subscriber(f"{topics.BATCH}/plant", zenoh.handlers.FifoChannel(100))
        link = topics.RecordingLink(s1, "plant")
        time.sleep(0.5)
        n = 3 * topics.PERIODS_PER_BATCH + 4
        for k in range(n):
            link.publish("/timing", k, b"t%d" % k)
            link.end_period()
        link.flush()
        samples = []
        end = time.monotonic() + 5
        while len(samples) < 4 and time.monotonic() < end:
            x = sub.try_recv()
            if x is None:
                time.sleep(0.01)
            else:
                samples.append(topics.unpack_batch(x.payload.to_bytes()))
        assert [len(b) for b in samples] == [topics.PERIODS_PER_BATCH] * 3 + [4]
        assert [r[1] for b in samples for r in b] == list(range(n)) and link.counts["/timing"] == n
    finally:
        s2.close()
        s1.close()


def test_realtime_loop_turns_the_cyclic_gc_off_and_back_on():
    assert gc.isenabled()
    with realtime_loop():
        assert not gc.isenabled() and gc.get_freeze_count() > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0


def test_a_service_port_is_announced_and_found():
    """The plant announces its Modbus server's port (bound by the OS) with a liveliness token; the controller
    finds it, or fails with a clear TimeoutError when there is none."""
    import zenoh

    e = config.endpoint(config.free_port())
    s1 = zenoh.open(config.resolve(listen=e, env={}).zenoh())
    s2 = zenoh.open(config.resolve(connect=e, env={}).zenoh())
    try:
        with pytest.raises(TimeoutError, match="no modbus service"):
            topics.service_port(s2, "modbus", timeout=0.3)
        token = topics.declare_service(s1, "modbus", 40123)
        assert topics.service_port(s2, "modbus", timeout=5.0) == 40123
        token.undeclare()
    finally:
        s2.close()
        s1.close()


def test_the_supervisor_s_hub_takes_another_port_when_its_own_was_taken(tmp_path, monkeypatch):
    """The hub's free port is picked when the run is set up and bound later; a parallel run can take it in
    between: the hub then picks another and rewrites run.json (processes start after it)."""
    import json
    import socket

    from hil import scenario
    from hil.run.supervisor import Supervisor

    taken = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    busy = taken.getsockname()[1]
    real = config.free_port
    ports = iter([busy])
    monkeypatch.setattr(config, "free_port", lambda host="127.0.0.1": next(ports, None) or real(host))
    try:
        sup = Supervisor(scenario.load("circle", []), tmp_path / "run", modbus=False)
        assert sup.hub_listen.endswith(f":{busy}")
        sup._open_hub()
        try:
            endpoint = json.loads((tmp_path / "run" / "run.json").read_text())["endpoint"]
            assert not endpoint.endswith(f":{busy}") and endpoint == sup.hub_listen
        finally:
            sup.hub.close()
    finally:
        taken.close()


def test_lockstep_waits_for_a_slow_peer_while_its_process_is_alive():
    """while_alive: a wait that times out is repeated while the peer's liveliness token is there (a cold numba
    cache makes the first steps take ~1 min), and fails saying why when the peer is gone or past the limit."""
    import zenoh

    from hil.run.process import while_alive

    e = config.endpoint(config.free_port())
    s1 = zenoh.open(config.resolve(listen=e, env={}).zenoh())
    s2 = zenoh.open(config.resolve(connect=e, env={}).zenoh())
    try:
        calls = []

        def slow(timeout, answer_on=3):
            calls.append(timeout)
            if len(calls) < answer_on:
                raise TimeoutError("no sync within 0.01 s")
            return "sync"

        with pytest.raises(TimeoutError, match="the plant process is gone"):
            while_alive(slow, 0.01, s2, "plant", limit_s=60.0)
        assert len(calls) == 1
        token = topics.declare_alive(s1, "plant")
        time.sleep(0.3)
        calls.clear()
        assert while_alive(slow, 0.01, s2, "plant", limit_s=60.0) == "sync" and len(calls) == 3
        calls.clear()
        with pytest.raises(TimeoutError, match="alive but silent"):
            while_alive(lambda t: slow(t, answer_on=10 ** 9), 0.01, s2, "plant", limit_s=0.5)
        token.undeclare()
    finally:
        s2.close()
        s1.close()

"""The python-can interface over Zenoh (hil/can/zenoh_bus.py): real sessions on loopback, real processes.

Every test picks free ports (``hil.can.config.free_port``), never the default 7447, and closes its buses.
"""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import can
import pytest
from conftest import bus_pair

from hil.can import config
from hil.can.zenoh_bus import ZenohBus, fd_length

PY = sys.executable
#: wall-clock readings of two threads (or one that moved between cores) of this VM disagree by up to ~0.3 ms
SLACK = 2e-3
LENGTHS = (0, 1, 5, 8, 9, 13, 20, 33, 48, 64)          # 9, 13, 20 (valid), 33: padded to 12, 16, 20, 48


def ep():
    return config.endpoint(config.free_port())


def fd(aid, data, ext=False):
    return can.Message(arbitration_id=aid, data=data, is_fd=True, bitrate_switch=True, is_extended_id=ext)


def _recv_all(bus, n, timeout=5.0):
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        m = bus.recv(0.2)
        if m is not None:
            out.append(m)
    return out


@pytest.fixture
def pair():
    with bus_pair("hil/test-pair") as (a, b, _):
        yield a, b


ECHO = textwrap.dedent("""
    import json, sys, time, can
    bus = can.Bus(interface="zenoh", channel=sys.argv[1], connect=sys.argv[2])
    seen = []
    try:
        while True:
            m = bus.recv(10.0)
            if m is None or m.arbitration_id == 0x7FF:
                break
            seen.append([m.arbitration_id, m.is_extended_id, m.is_fd, m.bitrate_switch, m.dlc, m.data.hex(),
                         m.timestamp, time.time()])
            bus.send(can.Message(arbitration_id=m.arbitration_id | 0x400, data=m.data, is_fd=m.is_fd,
                                 bitrate_switch=m.bitrate_switch, is_extended_id=m.is_extended_id))
        late = bus.recv(0.2)                       # nothing of its own comes back
        print(json.dumps({"seen": seen, "own": late is not None and late.arbitration_id & 0x400 != 0,
                          "info": bus.channel_info, "stats": bus.statistics(5.0).as_dict()}), flush=True)
    finally:
        bus.shutdown()
""")


def test_two_processes_exchange_fd_frames_with_timestamps_and_no_self_reception():
    e = ep()
    with can.Bus(interface="zenoh", channel="hil/test-echo", listen=e) as bus:
        assert isinstance(bus, ZenohBus) and bus.protocol == can.CanProtocol.CAN_FD
        child = subprocess.Popen([PY, "-c", ECHO, "hil/test-echo", e], stdout=subprocess.PIPE, text=True)
        try:
            assert bus.wait_for_peers(15.0), "the echo process did not join"
            sent = []
            for i, n in enumerate(LENGTHS):
                ext = i % 3 == 2
                m = fd(0x100 + i if not ext else 0x1ABC0000 + i, bytes((i * 7 + k) & 0xFF for k in range(n)), ext)
                t0 = time.time()
                bus.send(m)
                sent.append((m, t0, time.time()))
            echoes = _recv_all(bus, len(LENGTHS))
            t_end = time.time()
            bus.send(can.Message(arbitration_id=0x7FF, is_extended_id=False))
            out, _ = child.communicate(timeout=15)
        finally:
            if child.poll() is None:
                child.kill()
        assert child.returncode == 0
        rep = json.loads(out)
        assert "client" in rep["info"] and not rep["own"]
        assert len(echoes) == len(LENGTHS) and len(rep["seen"]) == len(LENGTHS)
        for (m, t0, t1), seen, echo in zip(sent, rep["seen"], echoes):
            aid, ext, isfd, brs, dlc, data_hex, ts, t_rx = seen
            n = fd_length(len(m.data))
            assert (aid, ext, isfd, brs, dlc) == (m.arbitration_id, m.is_extended_id, True, True, n)
            assert bytes.fromhex(data_hex) == bytes(m.data) + bytes(n - len(m.data))   # zero padding
            assert t0 - SLACK <= ts <= t1 + SLACK and ts <= t_rx + SLACK   # the sender's clock at sending
            assert echo.arbitration_id == m.arbitration_id | 0x400 and echo.dlc == n and echo.is_rx
            assert echo.is_fd and echo.channel == "hil/test-echo"
            assert ts - SLACK <= echo.timestamp <= t_end + SLACK   # the echo's own sending time
        assert all(e.arbitration_id & 0x400 for e in echoes)  # none of our own frames came back
        assert bus.recv(0.1) is None
        st = bus.statistics(5.0)
        assert st.tx_frames == len(LENGTHS) + 1 and st.rx_frames == len(LENGTHS) and st.malformed == 0
        assert st.tx_bytes == sum(fd_length(n) for n in LENGTHS)
        assert rep["stats"]["rx_frames"] == len(LENGTHS) + 1 and rep["stats"]["tx_frames"] == len(LENGTHS)


def _sigint_default():
    """Ctrl-C as a terminal gives it, also where the suite runs with SIGINT ignored (a background job of a
    non-interactive shell): a Python started with SIGINT ignored has no KeyboardInterrupt."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def test_can_logger_records_the_bench_bus(tmp_path):
    e = ep()
    log = tmp_path / "bus.blf"
    with can.Bus(interface="zenoh", channel="hil/test-log", listen=e) as bus:
        proc = subprocess.Popen([PY, "-m", "can.logger", "-i", "zenoh", "-c", "hil/test-log", "-f", str(log),
                                 "--bus-kwargs", f"connect={e}"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                text=True, preexec_fn=_sigint_default)
        try:
            assert bus.wait_for_peers(15.0), "can.logger did not join the bus"
            sent = []
            for i in range(40):
                n = LENGTHS[i % len(LENGTHS)]
                m = fd(0x200 + i, bytes((i + k) & 0xFF for k in range(n)))
                bus.send(m)
                sent.append((m, time.time()))
            bus.send(can.Message(arbitration_id=0x123, data=b"\x01\x02", is_extended_id=False))   # classic CAN
            time.sleep(0.5)                                   # let the logger take them before it stops
            proc.send_signal(signal.SIGINT)
            out, _ = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                proc.kill()
    assert "Zenoh bus 'hil/test-log'" in out, out
    got = list(can.LogReader(str(log)))
    assert len(got) == 41, out
    for (m, t), r in zip(sent, got):
        n = fd_length(len(m.data))
        assert r.arbitration_id == m.arbitration_id and r.is_fd and r.bitrate_switch and r.dlc == n
        assert bytes(r.data) == bytes(m.data) + bytes(n - len(m.data))
        assert abs(r.timestamp - t) < 0.05
    assert not got[-1].is_fd and bytes(got[-1].data) == b"\x01\x02"


def test_malformed_transport_samples_are_counted_and_ignored(pair):
    import zenoh

    a, b = pair
    e = a.endpoints.listen[0]
    cfg = config.resolve(connect=e).zenoh()
    s = zenoh.open(cfg)
    try:
        pub = s.declare_publisher("hil/test-pair")
        deadline = time.monotonic() + 5
        while not pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        for junk in (b"", b"\x02garbage", b"\x01\x02\x40" + bytes(20), b"\x01" + bytes(13), b"\x01\x00\x09" + bytes(30)):
            pub.put(junk)
        b.send(fd(0x10, b"ok"))
        m = a.recv(5.0)
        assert m is not None and m.arbitration_id == 0x10 and bytes(m.data) == b"ok"
        deadline = time.monotonic() + 2
        while a.statistics().malformed < 5 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert a.statistics().malformed == 5 and a.recv(0.05) is None
    finally:
        s.close()


def test_statistics_and_own_messages(pair):
    a, b = pair
    for i in range(100):
        a.send_batch([fd(0x200, bytes(64)), fd(0x201, bytes(48))])
    got = _recv_all(b, 200)
    assert len(got) == 200 and [m.arbitration_id for m in got[:4]] == [0x200, 0x201, 0x200, 0x201]
    st = b.statistics(10.0)
    assert st.rx_frames == 200 and st.rx_bytes == 100 * (64 + 48)
    assert st.frames_per_s > 0 and st.load > 0 and st.load_worst > st.load
    assert st.latency_us_p50 > 0 and st.latency_us_p99 >= st.latency_us_p50
    assert a.recv(0.05) is None                          # no self-reception ...
    e = a.endpoints.listen[0]
    with can.Bus(interface="zenoh", channel="hil/test-pair", connect=e, receive_own_messages=True) as c:
        assert c.wait_for_peers(5.0)
        c.send(fd(0x42, b"me"))
        mine = c.recv(5.0)                                # ... unless asked for
        assert mine is not None and mine.arbitration_id == 0x42
        assert a.recv(5.0).arbitration_id == 0x42        # the listener routes between its clients
        assert b.recv(5.0).arbitration_id == 0x42


def test_invalid_frames_and_arguments_are_refused(pair):
    a, _ = pair
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x1, data=bytes(9), is_fd=False, is_extended_id=False, check=False))
    with pytest.raises(can.CanOperationError):
        a.send(can.Message(arbitration_id=0x800, data=b"", is_fd=True, is_extended_id=False, check=False))
    with pytest.raises(can.CanInitializationError):
        can.Bus(interface="zenoh", channel="hil/*", connect=ep())
    with pytest.raises(ValueError):
        config.resolve(mode="router")


def test_endpoint_resolution_and_the_auto_fallback(monkeypatch):
    assert config.resolve(env={}).mode == "peer" and config.resolve(env={}).listen == (config.DEFAULT_ENDPOINT,)
    assert config.resolve(env={}).fallback.mode == "client"
    assert config.resolve(connect="tcp/10.0.0.2:7447", env={}).mode == "client"
    assert config.resolve(env={"HIL_CAN_CONNECT": "tcp/a:1,tcp/b:2"}).connect == ("tcp/a:1", "tcp/b:2")
    g = config.resolve(connect="tcp/127.0.0.1:9", gossip=True, env={})
    assert g.mode == "peer" and g.listen == ("tcp/127.0.0.1:0",) and g.gossip
    # auto: the first bus on an endpoint listens, the next one finds the port taken and connects to it
    e = ep()
    monkeypatch.setattr(config, "DEFAULT_ENDPOINT", e)
    with can.Bus(interface="zenoh", channel="hil/test-auto") as first, \
            can.Bus(interface="zenoh", channel="hil/test-auto") as second:
        assert first.endpoints.mode == "peer" and second.endpoints.mode == "client"
        assert second.wait_for_peers(5.0)
        second.send(fd(0x77, b"auto"))
        assert first.recv(5.0).arbitration_id == 0x77


def test_a_client_waits_for_a_listener_that_starts_later():
    import threading

    e = ep()
    started = []

    def listener():
        time.sleep(0.3)
        started.append(can.Bus(interface="zenoh", channel="hil/test-late", listen=e))

    t = threading.Thread(target=listener)
    t.start()
    try:
        with can.Bus(interface="zenoh", channel="hil/test-late", connect=e, connect_timeout=10.0) as late:
            t.join()
            assert late.wait_for_peers(5.0)
            late.send(fd(0x55, b"hi"))
            assert started[0].recv(5.0).arbitration_id == 0x55
    finally:
        t.join()
        for b in started:
            b.shutdown()
    t0 = time.monotonic()
    with pytest.raises(can.CanInitializationError, match="Unable to connect"):
        can.Bus(interface="zenoh", channel="hil/test-late", connect=ep(), connect_timeout=0.3)
    assert time.monotonic() - t0 < 3.0


def test_shutdown_wakes_a_blocked_reader_and_closes_the_session():
    import threading

    e = ep()
    bus = can.Bus(interface="zenoh", channel="hil/test-close", listen=e)
    errors = []

    def reader():
        try:
            bus.recv()                                    # blocks: no timeout
        except can.CanOperationError as exc:
            errors.append(exc)

    t = threading.Thread(target=reader)
    t.start()
    time.sleep(0.1)
    bus.shutdown()
    t.join(2.0)
    assert not t.is_alive() and errors
    assert bus._session.is_closed()
    bus.shutdown()                                        # twice is fine
    with pytest.raises(can.CanOperationError):
        bus.send(fd(0x1, b""))


def test_a_process_exits_cleanly_with_a_bus_left_open():
    code = "import can; b = can.Bus(interface='zenoh', channel='hil/test-exit', listen=%r); print('ok')" % ep()
    r = subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=20,
                       env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr

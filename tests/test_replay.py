"""``hil replay`` (recordings/replay.py, replay_tty.py): the scheduling on a fake clock, the controls, the
command's errors, and one real replay onto Zenoh on loopback. No timing assertions on the real clock."""

import io
import os
import signal
import subprocess
import sys
import time

import pytest
import zenoh

from hil import cli
from hil import replay as HR
from hil import replay_tty as T
from hil.can import config
from hil.can.zenoh_bus import ZenohBus
from hil.run import topics
from recordings import Message, Reader, Recorder
from recordings import channels as C
from recordings import replay as R

S = 1_000_000_000


class FakeTime:
    """A clock that moves only when slept on; actions fire at their time (and cut the sleep short, as a
    command wakes the real wait)."""

    def __init__(self, t=100.0):
        self.t0 = self.t = t
        self.actions = []

    def clock(self):
        return self.t

    def at(self, t, fn):
        self.actions.append((self.t0 + t, fn))
        self.actions.sort(key=lambda a: a[0])

    def sleep(self, dt):
        end = self.t + dt
        if self.actions and self.actions[0][0] <= end:
            t, fn = self.actions.pop(0)
            self.t = max(self.t, t)
            fn()
            return
        self.t = end


def msg(topic, t_s, data=b""):
    ns = int(round(t_s * S))
    return Message(topic, ns, ns, data)


def play(msgs, ft=None, script=(), publish_cost=None, source=None, **kw):
    """Run a Player on a fake clock; returns ([(wall s after start, [(topic, log s)])], player)."""
    ft = ft or FakeTime()
    out = []

    def publish(batch):
        out.append((round(ft.t - ft.t0, 9), [(m.topic, m.log_time_ns / S) for m in batch]))
        if publish_cost:
            ft.t += publish_cost(batch)

    p = R.Player(source or R.list_source(msgs), publish, clock=ft.clock, sleep=ft.sleep, **kw)
    for t, fn in script:
        ft.at(t, (lambda f: (lambda: f(p)))(fn))
    p.run()
    return out, p


def times(out):
    return [w for w, _ in out]


def logs(out):
    return [[t for _, t in b] for _, b in out]


# ---------------------------------------------------------------------- scheduling
def test_log_time_order_ties_in_recorded_order_one_batch_per_log_time():
    msgs = [msg("/c", 2.0), msg("/a", 0.0), msg("/b", 1.0), msg("/d", 1.0), msg("/e", 0.0)]
    out, p = play(msgs)
    assert out == [(0.0, [("/a", 0.0), ("/e", 0.0)]), (1.0, [("/b", 1.0), ("/d", 1.0)]), (2.0, [("/c", 2.0)])]
    st = p.status()
    assert st.finished and st.published == 5 and st.position_s == pytest.approx(2.0)


def test_times_count_from_the_first_message_and_rate_2_halves_the_gaps():
    msgs = [msg("/x", t) for t in (10.0, 10.4, 11.0, 13.0)]
    assert times(play(msgs)[0]) == pytest.approx([0.0, 0.4, 1.0, 3.0])
    assert times(play(msgs, rate=2.0)[0]) == pytest.approx([0.0, 0.2, 0.5, 1.5])
    assert times(play(msgs, rate=0.5)[0]) == pytest.approx([0.0, 0.8, 2.0, 6.0])


def test_start_end_window_paced_from_start():
    msgs = [msg("/x", t) for t in (0.0, 1.0, 2.0, 2.5, 3.0, 4.0)]
    out, p = play(msgs, origin_ns=0, start_ns=int(1.5 * S), end_ns=3 * S)
    assert logs(out) == [[2.0], [2.5]]                     # start inclusive, end exclusive
    assert times(out) == pytest.approx([0.5, 1.0])           # from the start point, not the first message
    assert p.status().position_s == pytest.approx(2.5)       # counted from the origin


def test_a_late_message_does_not_delay_the_next_ones():
    msgs = [msg("/x", t) for t in (0.0, 1.0, 2.0, 3.0)]
    out, _ = play(msgs, publish_cost=lambda b: 1.5 if b[0].log_time_ns == S else 0.0)
    # the 1 s message takes 1.5 s to publish: the 2 s one goes at once (2.5 s), the 3 s one on time
    assert times(out) == pytest.approx([0.0, 1.0, 2.5, 3.0])


def test_pause_and_resume_re_anchor_without_drift():
    msgs = [msg("/x", t) for t in range(6)]
    out, _ = play(msgs, script=[(1.5, lambda p: p.pause()), (4.5, lambda p: p.resume())])
    # 3 s paused: everything after the pause is exactly 3 s later, the 0.5 s left before message 2 kept
    assert times(out) == pytest.approx([0.0, 1.0, 5.0, 6.0, 7.0, 8.0])
    out, _ = play(msgs, script=[(0.5, lambda p: p.toggle()), (1.0, lambda p: p.toggle()),
                                (2.5, lambda p: p.pause()), (3.0, lambda p: p.resume())])
    assert times(out) == pytest.approx([0.0, 1.5, 3.0, 4.0, 5.0, 6.0])


def test_step_publishes_one_message_while_paused():
    msgs = [msg("/a", 0.0), msg("/b", 0.0), msg("/c", 1.0), msg("/d", 2.0)]
    out, p = play(msgs, paused=True, script=[(1.0, lambda p: p.step()), (2.0, lambda p: p.step()),
                                             (3.0, lambda p: p.resume()), (4.5, lambda p: p.step())])
    assert out[:2] == [(1.0, [("/a", 0.0)]), (2.0, [("/b", 0.0)])]      # one message each, even of a tie
    assert out[2:] == [(4.0, [("/c", 1.0)]), (5.0, [("/d", 2.0)])]      # resumed from the stepped position
    assert p.published == 4                                             # the step while playing did nothing


def test_paused_at_the_end_waits_and_a_step_with_loop_starts_again():
    ft = FakeTime()
    out, p = play([msg("/a", 0.0), msg("/b", 5.0)], ft, paused=True,
                  script=[(1.0, lambda p: p.step()), (2.0, lambda p: p.step()), (3.0, lambda p: p.step()),
                          (9.0, lambda p: p.resume())])
    assert out == [(1.0, [("/a", 0.0)]), (2.0, [("/b", 5.0)])]         # the third step: nothing left
    assert p.status().finished and ft.t - ft.t0 == pytest.approx(9.0)  # ended by the resume, not before
    out, p = play([msg("/a", 0.0), msg("/b", 5.0)], paused=True, loop=True,
                  script=[(1.0, lambda p: p.step()), (2.0, lambda p: p.step()), (3.0, lambda p: p.step()),
                          (4.0, lambda p: p.quit())])
    assert logs(out) == [[0.0], [5.0], [0.0]] and p.loops == 1


def test_seek_jumps_and_re_anchors():
    msgs = [msg("/x", t) for t in range(10)]
    out, _ = play(msgs, origin_ns=0, script=[(1.5, lambda p: p.seek(6.0)), (3.2, lambda p: p.seek_by(-5.0))])
    assert logs(out) == [[0.0], [1.0], [6.0], [7.0], [3.0], [4.0], [5.0], [6.0], [7.0], [8.0], [9.0]]
    # at 1.5 s to 6.0 (due at once); at 3.2 s the position is 7.7, back 5 s to 2.7: message 3 0.3 s later
    assert times(out) == pytest.approx([0.0, 1.0, 1.5, 2.5, 3.5, 4.5, 5.5, 6.5, 7.5, 8.5, 9.5])


def test_seek_while_paused_stays_paused_and_clamps_to_the_window():
    msgs = [msg("/x", t) for t in range(5)]
    out, p = play(msgs, origin_ns=0, paused=True,
                  script=[(1.0, lambda p: p.seek(-3.0)), (2.0, lambda p: p.step()),
                          (3.0, lambda p: p.seek(3.0)), (4.0, lambda p: p.resume()),
                          (4.5, lambda p: p.seek(99.0))], end_ns=10 * S)
    assert out == [(2.0, [("/x", 0.0)]), (4.0, [("/x", 3.0)])]   # before the start -> the start; past the end: done
    st = p.status()
    assert st.finished and st.position_s == pytest.approx(10.0)  # clamped to the end of the window


def test_rate_change_re_anchors_at_the_current_position():
    msgs = [msg("/x", t) for t in range(6)]
    out, _ = play(msgs, script=[(2.5, lambda p: p.set_rate(2.0))])
    assert times(out) == pytest.approx([0.0, 1.0, 2.0, 2.75, 3.25, 3.75])
    with pytest.raises(ValueError):
        R.Player(R.list_source(msgs), print).set_rate(0.0)
    with pytest.raises(ValueError):
        R.Player(R.list_source(msgs), print, rate=-1)


def test_loop_restarts_until_quit():
    msgs = [msg("/a", 0.0), msg("/b", 1.0)]
    out, p = play(msgs, loop=True, script=[(3.5, lambda p: p.quit())])
    assert logs(out) == [[0.0], [1.0], [0.0], [1.0], [0.0], [1.0], [0.0]]
    assert times(out) == pytest.approx([0.0, 1.0, 1.0, 2.0, 2.0, 3.0, 3.0])
    assert p.loops == 3 and p.status().loops == 3


def test_empty_window_publishes_nothing():
    out, p = play([msg("/a", 0.0)], start_ns=S, loop=True)
    assert out == [] and p.status().finished


# ---------------------------------------------------------------------- files and filters
def _record(path, epoch="sim"):
    """A small bench-like recording: 1 kHz '/loop', CAN frames (classic, FD, extended, remote) in batches,
    events and a JSON channel; some messages written out of log-time order."""
    frames = []
    with Recorder(path, epoch=epoch) as rec:
        hs = C.declare(rec, [C.LOOP, C.CAN_RAW, C.CAN_DECODED])
        js = rec.channel("/my/json", json_schema={"type": "object", "title": "my.Thing"}, kind="json")
        for k in range(60):
            t = k * 1_000_000
            for i, (aid, data, flags) in enumerate((
                    (0x10, bytes([k, 1, 2]), 0),
                    (0x200 + k % 3, bytes(range(k % 5, k % 5 + 64)), C.CAN_FLAG_FD | C.CAN_FLAG_BRS),
                    (0x1ABCDE0 + k, bytes([k] * 12), C.CAN_FLAG_FD | C.CAN_FLAG_EXTENDED),
                    (0x123, b"", C.CAN_FLAG_REMOTE))):
                if i == 3 and k % 10:
                    continue
                n = 4 if flags & C.CAN_FLAG_REMOTE else len(data)
                rec.write(hs[C.CAN_RAW], t, [aid, n, flags, 0, *data.ljust(64, b"\0")], log_time_ns=t)
                frames.append((aid, n, flags, data, t))
            rec.write(hs[C.CAN_DECODED], t, {"can_id": 0x10, "name": "Sync", "signals": {}}, log_time_ns=t)
            rec.write(hs[C.LOOP], t, [float(k)] * 22 + [1.0], log_time_ns=t)
            if k % 7 == 0:
                rec.event("note", t, log_time_ns=t, message=f"k={k}")
                rec.write(js, t, {"k": k}, log_time_ns=t + 500_000)   # between two periods
        rec.write(js, 0, {"late": True}, log_time_ns=30_000_000)        # written late, plays at 30 ms
    return frames


def test_file_source_order_and_topic_selection(tmp_path):
    path = tmp_path / "r.mcap"
    _record(path)
    with Reader(path) as r:
        assert R.select_topics(r) == ["/events", "/loop", "/can/raw", "/my/json"]       # no /can/decoded
        assert R.select_topics(r, "/can/.*") == ["/can/raw"]
        assert R.select_topics(r, "/can/decoded") == ["/can/decoded"]                   # alone: replayed
        assert R.select_topics(r, exclude="/can/raw|/events") == ["/loop", "/can/decoded", "/my/json", "/log"]
        assert R.select_topics(r, "/can") == []                                          # whole names
        src = R.FileSource(r, ["/my/json", "/loop"])
        out, _ = play(None, source=src)
        src.close()
        got = [t for _, b in out for t in b]
        assert len(got) == 60 + 9 + 1 and got == sorted(got, key=lambda x: x[1])
        assert [b for _, b in out if b[0][1] == 0.030] == [[("/loop", 0.030), ("/my/json", 0.030)]]
        # a seek mid-file closes the first reading thread and starts another
        src = R.FileSource(r, ["/loop"])
        it = src(None, None)
        assert next(it).log_time_ns == 0
        assert [m.log_time_ns for m in src(57_000_000, 59_000_000)] == [57_000_000, 58_000_000]
        src.close()


def test_can_frames_from_recorded_payloads(tmp_path):
    path = tmp_path / "r.mcap"
    frames = _record(path)
    conv = R.CanFrames()
    with Reader(path) as r:
        msgs = [conv.message(m.data) for m in r.messages(["/can/raw"], raw=True)]
    assert len(msgs) == len(frames)
    for m, (aid, n, flags, data, _) in zip(msgs, frames):
        assert (m.arbitration_id, m.dlc, m.is_fd, m.bitrate_switch, m.is_extended_id, m.is_remote_frame) == \
            (aid, n, bool(flags & C.CAN_FLAG_FD), bool(flags & C.CAN_FLAG_BRS), bool(flags & C.CAN_FLAG_EXTENDED),
             bool(flags & C.CAN_FLAG_REMOTE))
        assert bytes(m.data) == (b"" if m.is_remote_frame else data)
    with pytest.raises(ValueError):
        R.CanFrames(C.STANDARD[C.LOOP].layout)


class FakeBus:
    """What ZenohPublisher uses of a ZenohBus: send_batch (stamped by ``clock``) and the session's publishers."""

    def __init__(self):
        self.clock, self.batches, self.puts = None, [], []
        self.session = self

    def declare_publisher(self, key, **qos):
        return type("Pub", (), {"put": lambda _, data: self.puts.append((key, data))})()

    def send_batch(self, msgs):
        self.batches.append((self.clock(), [m.arbitration_id for m in msgs]))


def _frame(t_ns, aid, pub_ns=None):
    data = C.STANDARD[C.CAN_RAW].layout.encode([aid, 1, 0, 0, 7] + [0] * 63)
    return Message(C.CAN_RAW, t_ns, t_ns if pub_ns is None else pub_ns, data)


def test_publisher_batches_frames_and_keeps_or_rebases_the_stamps():
    loop = Message(C.LOOP, 5, 4, b"xyz")
    tick = [_frame(5, 1), _frame(5, 2), loop, _frame(5, 3), _frame(5, 4, pub_ns=6)]
    bus = FakeBus()
    HR.ZenohPublisher(bus)(tick)
    assert bus.batches == [(5e-9, [1, 2]), (5e-9, [3]), (6e-9, [4])]     # runs of one publish time, in order
    assert bus.puts == [("hil/rec/loop", topics.pack(4, b"xyz"))]
    bus = FakeBus()
    t = time.time()
    HR.ZenohPublisher(bus, rebase=True)(tick)
    assert [ids for _, ids in bus.batches] == [[1, 2], [3], [4]]
    assert all(ts >= t for ts, _ in bus.batches) and topics.unpack(bus.puts[0][1])[0] >= t * 1e9


# ---------------------------------------------------------------------- controls
def test_keys_and_lines_parse():
    cmds, rest = T.parse_keys(b" s+-\x1b[C\x1b[Dxq\x1b[")
    assert cmds == [("toggle",), ("step",), ("seek_by", 5.0), ("seek_by", -5.0), ("seek_by", 5.0),
                    ("seek_by", -5.0), ("quit",)] and rest == b"\x1b["
    assert T.parse_keys(rest + b"C")[0] == [("seek_by", 5.0)]
    assert T.parse_line("seek 12.5") == ("seek", 12.5)
    assert T.parse_line(" seek -5 ") == ("seek_by", -5.0)
    assert T.parse_line("rate 2") == ("rate", 2.0)
    assert [T.parse_line(w) for w in ("pause", "resume", "step", "quit", "status", "")] == \
        [("pause",), ("resume",), ("step",), ("quit",), ("status",), None]
    for bad in ("rate 0", "seek", "seek x", "jump 3", "pause now"):
        with pytest.raises(ValueError):
            T.parse_line(bad)


class StubPlayer:
    def __init__(self):
        self.calls = []

    def __getattr__(self, name):
        if name in ("pause", "resume", "toggle", "step", "seek", "seek_by", "set_rate", "quit"):
            return lambda *a: self.calls.append((name, *a))
        raise AttributeError(name)

    def status(self):
        return R.Status(1.5, 2.0, True, 7, 0, False)

    def settle(self, timeout=1.0):
        return True


def _wait_for(cond, timeout=5.0):
    end = time.monotonic() + timeout
    while not cond() and time.monotonic() < end:
        time.sleep(0.01)
    return cond()


def test_line_commands_from_a_pipe():
    p, out, err = StubPlayer(), io.StringIO(), io.StringIO()
    with T.controls(p, stdin=io.StringIO("pause\nseek 12.5\nrate 2\nbogus\nstatus\nquit\n"), stdout=out,
                    stderr=err):
        assert _wait_for(lambda: ("quit",) in p.calls)
    assert p.calls == [("pause",), ("seek", 12.5), ("set_rate", 2.0), ("quit",)]
    assert "unknown command 'bogus'" in err.getvalue() and "paused" in out.getvalue()


def test_terminal_keys_in_cbreak_mode_and_the_terminal_restored():
    termios = pytest.importorskip("termios")
    import pty

    master, slave = pty.openpty()
    stdin = os.fdopen(slave, "r")
    try:
        before = termios.tcgetattr(slave)
        p, out = StubPlayer(), io.StringIO()
        with T.controls(p, stdin=stdin, stdout=out, total_s=10.0):
            assert not termios.tcgetattr(slave)[3] & termios.ICANON
            os.write(master, b" s\x1b[Cq")
            assert _wait_for(lambda: ("quit",) in p.calls)
        assert p.calls == [("toggle",), ("step",), ("seek_by", 5.0), ("quit",)]
        assert termios.tcgetattr(slave) == before
        assert "1.500 / 10.000 s  rate 2x  paused" in out.getvalue()
    finally:
        stdin.close()
        os.close(master)


# ---------------------------------------------------------------------- the command
@pytest.mark.parametrize("args, what", [
    (["nope.mcap"], "no such file"),
    (["{path}", "--topics", "(["], "bad --topics regex"),
    (["{path}", "--exclude", "*"], "bad --exclude regex"),
    (["{path}", "--start", "3", "--end", "2"], "--start 3 s is after --end 2 s"),
    (["{path}", "--rate", "0"], "--rate must be > 0"),
    (["{path}", "--start", "9"], "past the end"),
    (["{path}", "--topics", "/none"], "no messages to replay"),
    (["{path}", "--bogus"], "unrecognized arguments"),
])
def test_errors_exit_2_with_one_line(tmp_path, capsys, args, what):
    path = tmp_path / "r.mcap"
    _record(path)
    assert cli.main(["replay", *(a.format(path=path) for a in args)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("hil replay: ") and what in err


# ---------------------------------------------------------------------- a real replay on Zenoh
def test_replay_onto_zenoh_delivers_every_message_in_order(tmp_path):
    path = tmp_path / "r.mcap"
    _record(path)
    channel = "hil/test-replay"
    ep = config.endpoint(config.free_port())
    rx = ZenohBus(channel=channel, mode="peer", listen=ep)
    got = []
    sub = rx.session.declare_subscriber(f"{topics.REC}/**", zenoh.handlers.Callback(
        lambda s: got.append((str(s.key_expr), s.payload.to_bytes())), indirect=False))
    tx = ZenohBus(channel=channel, mode="peer", connect=ep)
    try:
        with Reader(path) as r:
            sel = R.select_topics(r)
            expected = list(r.messages(sel, raw=True))
            src = R.FileSource(r, sel)
            pub = HR.ZenohPublisher(tx)
            assert pub.wait_for_subscribers(sel, 10.0) == []
            st = R.Player(src, pub, origin_ns=r.start_ns, rate=1000.0).run()
            src.close()
        want_rec = [(topics.rec_key(m.topic), topics.pack(m.publish_time_ns, m.data))
                    for m in expected if m.topic != C.CAN_RAW]
        want_can = [m for m in expected if m.topic == C.CAN_RAW]
        frames = []

        def arrived():
            while True:
                f = rx.recv(0)
                if f is None:
                    break
                frames.append(f)
            return len(got) >= len(want_rec) and len(frames) >= len(want_can)

        assert _wait_for(arrived, 20.0), (len(got), len(want_rec), len(frames), len(want_can))
        assert st.published == len(expected) and pub.frames == len(want_can)
        assert got == want_rec                                  # every sample, in order, identical bytes
        conv = R.CanFrames()
        for f, m in zip(frames, want_can):
            ref = conv.message(m.data)
            assert (f.arbitration_id, f.dlc, bytes(f.data), f.is_fd, f.bitrate_switch, f.is_extended_id,
                    f.is_remote_frame) == (ref.arbitration_id, ref.dlc, bytes(ref.data), ref.is_fd,
                                           ref.bitrate_switch, ref.is_extended_id, ref.is_remote_frame)
            assert f.timestamp == m.publish_time_ns / S      # the recorded time stamp, not the replay's
        assert len(frames) == len(want_can)
        pub.close(0.0)
    finally:
        sub.undeclare()
        tx.shutdown()
        rx.shutdown()


def test_sigterm_stops_a_replay_whatever_it_is_doing(tmp_path):
    """SIGTERM (a CI runner, systemd, a test's terminate()) ends a looping replay: its handler quits from a thread
    of its own, so a signal that lands while the player's main thread holds one of its locks cannot deadlock."""
    path = tmp_path / "r.mcap"
    _record(path)
    proc = subprocess.Popen([sys.executable, "-m", "hil.cli", "replay", str(path), "--loop", "--rate", "20", "-q",
                             "--wait", "0"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(2.0)                                  # playing: started, looping over the 60 ms recording
        assert proc.poll() is None, proc.stderr.read()
        for _ in range(5):                               # several signals in a row, at random points of its work
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.003)
        proc.wait(20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode in (0, -signal.SIGTERM)       # quit and done, or a later signal after the handler went

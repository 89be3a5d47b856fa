"""Timing of ``hil replay`` at rate 1: does a replay keep the recorded timing within 1 ms over 60 s?

    python benchmarks/replay_timing.py [--seconds 60] [--frames 4] [--rate 1]

Writes a synthetic session with ``recordings.Recorder`` (1 kHz '/loop' packed messages and, in the same
periods, ``--frames`` CAN frames on '/can/raw'; simulated-time epoch), replays it with ``recordings.replay``
(``Player`` + ``FileSource`` + ``ZenohPublisher``) to a subscriber in another process (a Zenoh peer on
loopback, subscribed to the bus channel and ``hil/rec/**``) that stamps every sample on arrival. For each
sample: deviation = (arrival - first arrival) - (log time - first log time) / rate. Prints its median, p99
and max, its spread around the median (which leaves out the first sample's own latency), the final drift
(median deviation of the last second minus that of the first second) and the same figures on the publishing
side (when ``publish`` was called: the scheduling alone, without the transport); first, how late a bare
1 kHz sleep loop wakes on the machine at the moment (a shared VM stalls a process now and then for tens of
milliseconds: no replay can be more punctual than that).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

CHANNEL = "hil/bench-replay"


def make_recording(path: pathlib.Path, seconds: float, frames: int) -> int:
    """The synthetic session; returns the number of messages."""
    from recordings import Recorder
    from recordings import channels as C

    n = 0
    with Recorder(path, epoch="sim") as rec:
        hs = C.declare(rec, [C.LOOP, C.CAN_RAW])
        values = [0.0] * 23
        for k in range(int(round(seconds * 1000))):
            t = k * 1_000_000
            for i in range(frames):
                data = bytes([(k + i) & 0xFF]) * 16
                rec.write(hs[C.CAN_RAW], t, [0x200 + i, len(data), C.CAN_FLAG_FD | C.CAN_FLAG_BRS, 0,
                                             *data.ljust(64, b"\0")], log_time_ns=t)
            values[0] = k * 1e-3
            rec.write(hs[C.LOOP], t, values, log_time_ns=t)
            n += frames + 1
    return n


def subscriber(endpoint: str, n_samples: int, out: str, timeout: float) -> int:
    """The receiving process: stamps every sample (CAN sample: the log time is its first frame's time stamp;
    recording sample: its publish time, equal to the log time here) and saves them when all are in."""
    import threading

    import zenoh

    from hil.can import config

    stamps = np.zeros(n_samples + 16, np.int64)
    logs = np.zeros(n_samples + 16, np.int64)
    count = [0]
    lock = threading.Lock()
    done = threading.Event()
    first = struct.Struct("<d")

    def stamp(arrival_ns: int, log_ns: int) -> None:
        with lock:
            i = count[0]
            if i < len(stamps):
                stamps[i], logs[i] = arrival_ns, log_ns
            count[0] = i + 1
        if i + 1 >= n_samples:
            done.set()

    def on_can(sample):
        t = time.perf_counter_ns()
        stamp(t, int(round(first.unpack_from(sample.payload.to_bytes(), 7)[0] * 1e9)))

    def on_rec(sample):
        t = time.perf_counter_ns()
        stamp(t, struct.unpack_from("<q", sample.payload.to_bytes())[0])

    session, _ = config.open_session(config.resolve(mode="peer", listen=endpoint))
    subs = [session.declare_subscriber(CHANNEL, zenoh.handlers.Callback(on_can, indirect=False)),
            session.declare_subscriber("hil/rec/**", zenoh.handlers.Callback(on_rec, indirect=False))]
    print("ready", flush=True)
    done.wait(timeout)
    for s in subs:
        s.undeclare()
    session.close()
    n = min(count[0], len(stamps))
    np.savez(out, arrival_ns=stamps[:n], log_ns=logs[:n])
    return 0 if count[0] >= n_samples else 1


def baseline(seconds: float = 2.0) -> str:
    """How late a bare 1 kHz sleep loop wakes on this machine now (a replay cannot be more punctual)."""
    t0 = time.monotonic()
    late = np.empty(int(seconds * 1000))
    for k in range(len(late)):
        target = t0 + k * 1e-3
        while (now := time.monotonic()) < target:
            time.sleep(target - now)
        late[k] = (now - target) * 1e3
    return (f"median {np.median(late):.3f} ms, p99 {np.percentile(late, 99):.3f} ms, max {late.max():.3f} ms, "
            f"{np.mean(late > 1.0) * 100:.2f} % beyond 1 ms")


def deviations(wall_ns: np.ndarray, log_ns: np.ndarray, rate: float) -> np.ndarray:
    order = np.argsort(wall_ns, kind="stable")
    w, lg = wall_ns[order], log_ns[order]
    return ((w - w[0]) - (lg - lg[0]) / rate) / 1e6, lg


def figures(dev_ms: np.ndarray, log_ns: np.ndarray) -> str:
    a = np.abs(dev_ms)
    span = log_ns - log_ns[0]
    head = np.median(dev_ms[span < 1e9])
    tail = np.median(dev_ms[span > span[-1] - 1e9])
    med = np.median(dev_ms)
    return (f"median {med:+.3f} ms, p99 {np.percentile(dev_ms, 99):+.3f} ms, max |dev| {a.max():.3f} ms, "
            f"final drift {tail - head:+.3f} ms; around the median: p99 {np.percentile(np.abs(dev_ms - med), 99):.3f}"
            f" ms, max {np.abs(dev_ms - med).max():.3f} ms")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python benchmarks/replay_timing.py", description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the synthetic session (default 60)")
    ap.add_argument("--frames", type=int, default=4, help="CAN frames per 1 ms period (default 4)")
    ap.add_argument("--rate", type=float, default=1.0)
    ap.add_argument("--subscriber", nargs=4, metavar=("ENDPOINT", "N", "OUT", "TIMEOUT"), help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.subscriber:
        ep, n, out, timeout = a.subscriber
        return subscriber(ep, int(n), out, float(timeout))

    import can

    from hil.can import config
    from hil.replay import ZenohPublisher
    from recordings import Reader
    from recordings.replay import FileSource, Player, select_topics

    with tempfile.TemporaryDirectory() as tmp:
        path = pathlib.Path(tmp) / "session.mcap"
        t = time.perf_counter()
        n_msgs = make_recording(path, a.seconds, a.frames)
        periods = int(round(a.seconds * 1000))
        n_samples = periods * (2 if a.frames else 1)
        print(f"synthetic session: {a.seconds:g} s, {n_msgs} messages ({periods} '/loop', {periods * a.frames} "
              f"CAN frames in {periods if a.frames else 0} samples), written in {time.perf_counter() - t:.1f} s")
        print(f"machine: a bare 1 kHz sleep loop wakes late by {baseline()}")
        ep = config.endpoint(config.free_port())
        out = pathlib.Path(tmp) / "arrivals.npz"
        wait = a.seconds / a.rate + 60.0
        sub = subprocess.Popen([sys.executable, __file__, "--subscriber", ep, str(n_samples), str(out), str(wait)],
                               stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONUNBUFFERED="1"))
        try:
            if sub.stdout.readline().strip() != "ready":
                print("subscriber did not start", file=sys.stderr)
                return 1
            bus = can.Bus(interface="zenoh", channel=CHANNEL, mode="peer", connect=ep)
            sent_wall, sent_log = [], []
            try:
                with Reader(path) as r:
                    sel = select_topics(r)
                    pub = ZenohPublisher(bus)
                    missing = pub.wait_for_subscribers(sel, 10.0)
                    if missing:
                        print(f"no subscriber for {missing}", file=sys.stderr)
                        return 1

                    def publish(batch):
                        sent_wall.append(time.perf_counter_ns())
                        sent_log.append(batch[0].log_time_ns)
                        pub(batch)

                    src = FileSource(r, sel)
                    t, cpu = time.perf_counter(), time.process_time()
                    st = Player(src, publish, rate=a.rate).run()
                    wall, cpu = time.perf_counter() - t, time.process_time() - cpu
                    src.close()
                    pub.close()
            finally:
                bus.shutdown()
            rc = sub.wait(wait)
        finally:
            if sub.poll() is None:
                sub.kill()
                sub.wait()
        d = np.load(out)
        print(f"replayed {st.published} messages at rate {a.rate:g} in {wall:.3f} s "
              f"(session {a.seconds / a.rate:.3f} s) using {cpu / wall * 100:.0f} % of a core; "
              f"{len(d['arrival_ns'])} of {n_samples} samples arrived"
              + ("" if rc == 0 else " (INCOMPLETE)"))
        dev, lg = deviations(d["arrival_ns"], d["log_ns"], a.rate)
        pdev, plg = deviations(np.array(sent_wall, np.int64), np.array(sent_log, np.int64), a.rate)
        print(f"arrival vs recorded timing:  {figures(dev, lg)}")
        print(f"publish calls (scheduling):  {figures(pdev, plg)}")
        worst = np.abs(dev).max()
        print(f"goal (within 1 ms over the session): {'met' if worst <= 1.0 else 'NOT met'} "
              f"(max |dev| {worst:.3f} ms; {np.mean(np.abs(dev) > 1.0) * 100:.3f} % of samples beyond 1 ms, "
              f"{np.mean(np.abs(dev - np.median(dev)) > 1.0) * 100:.3f} % beyond 1 ms of the median)")
        return 0 if rc == 0 else 1


if __name__ == "__main__":
    raise SystemExit(main())

"""What one Zenoh sample costs between two processes on loopback, by receive path and transport.

    python benchmarks/zenoh_transport.py [--round-trips N] [--size BYTES]

Two processes play ping-pong (one sample each way per round trip, BLOCK, express, the bench bus's settings);
printed per configuration: round-trip time (median over the run) and the CPU both processes spend per round
trip. Receive paths: ``callback`` (a Python callback on Zenoh's thread feeding a ``queue.Queue``) and
``fifo`` (Zenoh's FIFO read by the working thread: ``hil.can.fifo``, the bench bus's receive path);
transports: Zenoh's default unicast, its low-latency mode (``hil.can.config`` ``lowlatency``) and shared memory
(``transport/shared_memory/enabled``, every payload written into a buffer of a ``zenoh.shm.ShmProvider``: the
receiver maps it instead of reading it from the socket; the sample's header still goes over TCP).
No assertions: the figures depend on the machine's load (the load average is printed).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import subprocess
import sys
import time

CONFIGS = [("callback", "default"), ("fifo", "default"), ("callback", "low-latency"), ("fifo", "low-latency"),
           ("fifo", "shm")]


def _session(port: int, listen: bool, transport: str):
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"] if listen else []))
    if not listen:
        conf.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    if transport == "low-latency":
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(transport == "shm"))
    return zenoh.open(conf)


def _shm_payload(size: int):
    """A function giving a payload of ``size`` bytes in a new shared-memory buffer (None: no SHM here)."""
    from zenoh import shm

    provider = shm.ShmProvider.default_backend(1 << 22)
    policy = shm.BlockOn(shm.GarbageCollect())
    data = bytes(size)

    def make():
        buf = provider.alloc(size, policy)
        buf[:] = data
        return buf
    return make


def player(role: str, path: str, port: int, transport: str, n: int, size: int) -> None:
    """One side of the ping-pong ('a' measures, 'b' answers); prints a JSON line."""
    import zenoh

    s = _session(port, role == "a", transport)
    me, other = ("bench/ping", "bench/pong") if role == "a" else ("bench/pong", "bench/ping")
    pub = s.declare_publisher(me, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
    if path == "callback":
        q: queue.Queue = queue.Queue()
        sub = s.declare_subscriber(other, zenoh.handlers.Callback(lambda x: q.put(x.payload.to_bytes()),
                                                                  indirect=False))
        get = lambda: q.get(timeout=10)                       # noqa: E731
    else:
        sub = s.declare_subscriber(other, zenoh.handlers.FifoChannel(1024))
        get = lambda: sub.recv().payload.to_bytes()           # noqa: E731
    while not pub.matching_status.matching:
        time.sleep(0.01)
    time.sleep(0.3)
    make = _shm_payload(size) if transport == "shm" else (lambda b=bytes(size): b)
    if role == "a":
        for _ in range(200):                                  # warm up
            pub.put(make())
            get()
        rtt = []
        c0 = time.process_time()
        for _ in range(n):
            t0 = time.perf_counter()
            pub.put(make())
            get()
            rtt.append(time.perf_counter() - t0)
        cpu = time.process_time() - c0
        pub.put(b"end")
        rtt.sort()
        print(json.dumps({"rtt_us": rtt[len(rtt) // 2] * 1e6, "cpu_us": cpu / n * 1e6}), flush=True)
    else:
        count, c0 = 0, None
        while True:
            d = get()
            if d == b"end":
                break
            count += 1
            if count == 200:
                c0 = time.process_time()
            pub.put(make())
        print(json.dumps({"cpu_us": (time.process_time() - c0) / max(count - 200, 1) * 1e6}), flush=True)
    time.sleep(0.2)
    sub.undeclare()
    s.close()


def measure(path: str, transport: str, n: int, size: int) -> dict:
    from hil.can.config import free_port

    port = free_port()
    args = [sys.executable, __file__, "--player"]
    a = subprocess.Popen([*args, "a", path, str(port), transport, str(n), str(size)],
                         stdout=subprocess.PIPE, text=True)
    time.sleep(0.3)
    b = subprocess.Popen([*args, "b", path, str(port), transport, str(n), str(size)],
                         stdout=subprocess.PIPE, text=True)
    ra, rb = json.loads(a.communicate(timeout=120)[0]), json.loads(b.communicate(timeout=120)[0])
    return {"rtt_us": ra["rtt_us"], "cpu_us": ra["cpu_us"] + rb["cpu_us"]}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--player":
        r, path, port, transport, n, size = argv[1:]
        player(r, path, int(port), transport, int(n), int(size))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--round-trips", type=int, default=5000)
    ap.add_argument("--size", type=int, default=200, help="payload bytes (a period's frames: ~200)")
    a = ap.parse_args(argv)
    print(f"load average before: {os.getloadavg()[0]:.2f} (2 cores); {a.round_trips} round trips of "
          f"{a.size} B each way")
    print(f"  {'receive path':<10} {'transport':<12} {'RTT median':>11} {'CPU per round trip (both)':>27}")
    for path, transport in CONFIGS:
        r = measure(path, transport, a.round_trips, a.size)
        print(f"  {path:<10} {transport:<12} {r['rtt_us']:8.0f} us {r['cpu_us']:24.0f} us")
    print(f"load average after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
    raise SystemExit(main())

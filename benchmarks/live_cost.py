"""What serving a run live to Foxglove costs the realtime timing: the same realtime circle side by side
without ``--live``, with the live server and no client, and with a client subscribed to every channel.

    python benchmarks/live_cost.py [--seconds S] [--repeat N]

Per run: the plant's period jitter p99, command latency p99, overruns, the controller's jitter p99 and
overruns, the CPU of each process per second of realtime (whole processes, start-up included; the live
process's while serving, start-up excluded), what the client received
and what the server counted (served, lost between the nodes and the server, the SDK's notices of a full
client outbox). ``benchmarks/bench_speed.py --live`` prints the same table. No assertions: the figures vary
with the machine's load (2 shared cores); the load average is printed.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import socket
import sys
import tempfile
import threading

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _client(port: int, stop: threading.Event, got: dict) -> None:
    from websockets.exceptions import ConnectionClosed

    from hil.live.client import FoxgloveClient

    c = FoxgloveClient(f"ws://127.0.0.1:{port}", timeout=300)
    try:
        while not c.channels and not stop.is_set():
            c.recv(0.1)
        c.recv(0.5)                                       # the rest of the advertisements
        c.subscribe(list(c.channels))
        while not stop.is_set():
            m = c.recv(0.2)
            if m and m[0] == "data":
                got[m[1]] = got.get(m[1], 0) + 1
    except ConnectionClosed:                              # the run is over: its server stopped
        pass
    finally:
        c.close()


def run(seconds: float, live: bool, client: bool) -> dict:
    """One realtime circle of ``seconds``; its summary, with the client's counts under ``client``."""
    from hil import scenario
    from hil.run.supervisor import RunFailure, Supervisor

    port = _free_port()
    got: dict = {}
    stop = threading.Event()
    th = None
    if client:
        th = threading.Thread(target=_client, args=(port, stop, got), daemon=True)
        th.start()
    with tempfile.TemporaryDirectory() as d:
        try:
            s = Supervisor(scenario.load("circle", [f"run.duration_s={seconds}"]), pathlib.Path(d) / "run",
                           realtime=True, live=f"127.0.0.1:{port}" if live else None).run()
        except RunFailure as exc:                         # the table says so and goes on
            s = {"failure": str(exc)}
    stop.set()
    if th is not None:
        th.join(10)
    s["client"] = got
    return s


def table(seconds: float, repeat: int = 1, stream=sys.stdout) -> list[tuple[str, dict]]:
    """Run the three cases (``repeat`` times each, interleaved) and print them side by side."""
    cases = (("no --live", False, False), ("--live, no client", True, False), ("--live, client on all", True, True))
    rows = [(name, run(seconds, live, client)) for _ in range(repeat) for name, live, client in cases]
    print(f"realtime circle, {seconds:g} s per run; load average {os.getloadavg()[0]:.2f} (2 shared cores)",
          file=stream)
    print(f"{'':<22} {'plant jitter p99':>16} {'latency p99':>11} {'overruns':>8} {'ctl jitter p99':>14} "
          f"{'ctl overruns':>12}  CPU per s of realtime", file=stream)
    for name, s in rows:
        if "timing" not in s:
            print(f"{name:<22} run failed: {s['failure']}", file=stream)
            continue
        tm = s["timing"]
        cpu = {k: v for k, v in tm["cpu_s"].items() if v is not None}
        live = s.get("live") or {}
        if live.get("loop_cpu_s") is not None:
            cpu["live (serving)"] = live["loop_cpu_s"]
        sim = tm["sim_s"] or 1.0
        print(f"{name:<22} {tm['period_jitter_us_p99']:>13.0f} us {tm['latency_us_p99']:>8.0f} us "
              f"{tm['overruns']:>8} {tm['controller_jitter_us_p99']:>11.0f} us {tm['controller_overruns']:>12}  "
              + ", ".join(f"{k} {v / sim:.2f}" for k, v in cpu.items()), file=stream)
        if live:
            print(f"{'':<22} served {sum(live.get('served', {}).values())} messages, client received "
                  f"{sum(s['client'].values())}; lost before the server {sum(live.get('lost', {}).values())}; "
                  f"client outbox full notices {live.get('client_outbox_full_notices')}", file=stream)
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="realtime run length (default 20 s)")
    ap.add_argument("--repeat", type=int, default=1, help="runs of each case, interleaved")
    a = ap.parse_args(argv)
    table(a.seconds, a.repeat)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

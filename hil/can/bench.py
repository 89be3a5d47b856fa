"""What the bench bus costs a lockstep I/O period: ``python -m hil.can.bench [--periods N] [--batch]``.

Runs the mock I/O board (plant + sensors) in a child process on a ZenohBus and the driver side (CanIO) here;
each period: commands + ``Sync`` -> the board applies them, steps, publishes its three measurement frames ->
the driver waits for them and polls every interface. Compared with the same board stepped and read in one
process through InMemoryIO. Prints microseconds per period and the bus statistics.
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

from hil.params import ArgumentParser


def _board_process(endpoint: str, channel: str, periods: int, seed: int) -> None:
    import can

    from hil import params
    from plant_rt.board import MockIOBoard
    from plant_rt.can_board import CanBoard
    from plant_rt.plant import Plant, PlantConfig
    from plant_rt.sensors import SensorBoard

    P = params.load()
    board = MockIOBoard(Plant(PlantConfig(load_kg=100.0), P), SensorBoard(P, seed))
    with can.Bus(interface="zenoh", channel=channel, listen=endpoint) as bus:
        cb = CanBoard(board, bus)
        bus.wait_for_peers(30.0)
        cb.publish()
        for _ in range(periods):
            cb.wait_sync(30.0)
            cb.step()
        cb.wait_sync(30.0)                  # the driver's last sync: it has everything


def _in_process(periods: int, seed: int) -> float:
    from drivers.memory import InMemoryIO
    from hil import params
    from plant_rt.board import MockIOBoard
    from plant_rt.plant import Plant, PlantConfig
    from plant_rt.sensors import SensorBoard

    P = params.load()
    board = MockIOBoard(Plant(PlantConfig(load_kg=100.0), P), SensorBoard(P, seed))
    io = InMemoryIO(board)
    on = np.zeros(48, dtype=bool)
    t = time.perf_counter()
    for k in range(periods):
        on[k % 48] = not on[k % 48]
        io.valves.set_all(on)
        board.step()
        io.poll()
    return (time.perf_counter() - t) / periods


def main(argv=None) -> int:
    ap = ArgumentParser(prog="python -m hil.can.bench", description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=3000)
    ap.add_argument("--batch", action="store_true", help="send each period's commands with its Sync")
    args = ap.parse_args(argv)
    import can

    from drivers.can_backend import CanIO
    from hil.can import config

    n, seed = args.periods, 1
    t_mem = _in_process(n, seed)
    ep, channel = config.endpoint(config.free_port()), "hil/bench"
    child = mp.get_context("spawn").Process(target=_board_process, args=(ep, channel, n, seed), daemon=True)
    child.start()
    try:
        with can.Bus(interface="zenoh", channel=channel, connect=ep) as bus:
            io = CanIO(bus, batch=args.batch, first_frame_timeout=60.0)
            io.wait_frame(None, 60.0)
            on = np.zeros(48, dtype=bool)
            lat = np.empty(n)
            t0 = time.perf_counter()
            for k in range(n):
                t = time.perf_counter()
                on[k % 48] = not on[k % 48]
                io.valves.set_all(on)
                io.sync(k)
                io.wait_frame(k, 10.0)
                io.poll()
                lat[k] = time.perf_counter() - t
            t_can = (time.perf_counter() - t0) / n
            st = bus.statistics(1.0)
            io.sync(n)
        child.join(30.0)
    finally:
        if child.is_alive():
            child.terminate()
    us = lat * 1e6
    print(f"in-process (InMemoryIO):            {t_mem * 1e6:8.1f} us / period")
    print(f"lockstep over ZenohBus (2 procs):   {t_can * 1e6:8.1f} us / period  (x{t_can / t_mem:.2f}); "
          f"p50 {np.percentile(us, 50):.0f}, p99 {np.percentile(us, 99):.0f}, max {us.max():.0f} us")
    print(f"bus seen by the driver: {st.frames_per_s:.0f} frames/s, {st.bytes_per_s / 1e3:.0f} kB/s, "
          f"load at {st.bitrate / 1e6:g}/{st.data_bitrate / 1e6:g} Mbit/s {100 * st.load:.0f} % "
          f"(simulated time runs {1e-3 / t_can:.2f}x real time, so a real bus would see {100 * st.load * t_can / 1e-3:.0f} %); "
          f"one-way latency p50 {st.latency_us_p50:.0f} us, p99 {st.latency_us_p99:.0f} us")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

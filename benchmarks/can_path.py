"""The Python cost of the bench's CAN path, without transport and without other processes.

    python benchmarks/can_path.py [PERIODS]

In one thread, period by period and interleaved (so that the machine's drift hits both alike): the in-process
loop (``hil.lockstep.ClosedLoop``: stack + board) and the same stack and board with the CAN path between them
(``drivers.can_backend.CanLink`` <-> ``hil.board.can_board.CanBoard`` on two ``ZenohBus`` objects whose Zenoh
publisher and FIFO are replaced by a direct hand-over of the sample bytes): everything the processes do per
period but the transport. Prints thread CPU time per period and where the CAN path's share goes.
"""
import collections
import sys
import threading
import time

sys.path.insert(0, str(__import__("pathlib").Path(__file__).resolve().parents[1]))
from hil.can.stats import StatisticsCounter
from hil.can.zenoh_bus import ZenohBus


class _Payload:                      # the parts of a zenoh.Sample the bus reads
    def __init__(self, b): self.b = b
    def to_bytes(self): return self.b
    def __len__(self): return len(self.b)
class _Sample:
    def __init__(self, b): self.payload = _Payload(b)
class _Fifo:
    def __init__(self): self.q = collections.deque()
    def try_recv(self): return self.q.popleft() if self.q else None
    def recv(self, timeout=None): return self.try_recv()
    def close(self): pass
class _Pub:
    def __init__(self): self.peer = None
    def put(self, b, **kw): self.peer._fifo.q.append(_Sample(b))

def _global_id():
    """A real publisher id for the samples' source information (a session of no network)."""
    import zenoh
    conf = zenoh.Config()
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", "[]")
    s = zenoh.open(conf)
    return s, s.declare_publisher("hil/fake").id


_SESSION, _ID = _global_id()


def fake_bus(clock):
    """A ZenohBus without a session: what it puts goes to its peer's FIFO."""
    b = ZenohBus.__new__(ZenohBus)
    b.channel = "hil/fake"; b.channel_info = "fake"; b._fd = True; b._receiver_time = False; b._own = False
    b._linger = 0.0; b.clock = clock; b._last_tx = 0.0; b._frames = collections.deque(); b._queue_size = 100000
    b._rx_lock = threading.Lock(); b._stats = StatisticsCounter(1e6, 5e6); b._send_lock = threading.Lock()
    b._closed = False; b._fifo = _Fifo(); b._pub = _Pub(); b._is_shutdown = True; b._filters = None; b.tap = None
    b._sn = 0; b._guard_ids = None; b.foreign = collections.deque()
    b._pub_id = _ID
    return b

def main(n=6000):
    from drivers.base import BoardIO
    from drivers.can_backend import CanLink
    from hil import scenario
    from hil.board.can_board import CanBoard
    from hil.lockstep import ClosedLoop, build_plant
    from hil.stack import ControllerStack, trajectory_of
    from plant_rt.board import MockIOBoard
    from plant_rt.sensors import SensorBoard
    scn = scenario.load("circle", [])
    spec = scn.run_spec()
    # in-process reference
    loop = ClosedLoop(spec)
    tt = time.thread_time_ns
    ref_ns = 0
    # over the fake CAN pair
    P = loop.P
    traj = trajectory_of(spec, P)
    plant = build_plant(spec, P, traj(0.0))
    board = MockIOBoard(plant, SensorBoard(P, spec.seed))
    kk = [0]
    pb = fake_bus(lambda: plant.t); cbus = fake_bus(lambda: kk[0] * 1e-3)
    pb._pub.peer = cbus; cbus._pub.peer = pb
    cb = CanBoard(board, pb, heartbeat_every=10, clock=lambda: plant.t); cb.lockstep_ack = True
    io = BoardIO(CanLink(cbus, batch=True))
    cb.publish()
    io.link.wait_frame(None, 1.0)
    stack = ControllerStack(spec, P, io, home=traj(0.0), io_period=plant.io_period)
    T = collections.Counter()
    tot_ns = 0
    for k in range(n):
        r0 = tt()
        loop.stack.period(k); rm = tt(); loop.board.step(); loop.board.commit()
        r1 = tt(); ref_ns += r1 - r0; T["ref stack.period"] += rm - r0; T["ref board.step"] += r1 - rm
        kk[0] = k
        a = tt()
        with io.link.snapshot(seq=k):
            stack.period(k)
        b = tt()
        if k % 10 == 0: io.link.heartbeat(1)
        io.link.pump(); io.link.sync(k)
        c = tt()
        if k >= 1:
            cb.wait_sync(1.0)
        d = tt()
        board.step(); e = tt()
        cb.publish(); f = tt()
        io.link.wait_frame(k, 1.0); g = tt()
        T["ctl period"] += b - a; T["ctl send"] += c - b; T["plant wait_sync"] += d - c
        T["plant board.step"] += e - d; T["plant publish"] += f - e; T["ctl wait_frame"] += g - f
        tot_ns += g - a
    tot, ref = tot_ns / n / 1e3, ref_ns / n / 1e3
    print(f"thread CPU per I/O period over the first {n} periods of the circle (load average "
          f"{__import__('os').getloadavg()[0]:.2f}):")
    print(f"  in-process (stack + board) {ref:6.1f} us;  with the CAN path {tot:6.1f} us  (x{tot / ref:.2f}, "
          f"+{tot - ref:.1f} us)")
    for k, v in T.items():
        print(f"   {k:<18} {v / n / 1e3:6.1f} us")

if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 6000)

"""The Python cost of the bench's CAN path, without transport and without other processes.

    python benchmarks/can_path.py [PERIODS]

In one thread, period by period and interleaved (so that the machine's drift hits both alike): the in-process
loop (``hil.lockstep.ClosedLoop``: stack + board) and the same stack and board with the CAN path between them
(``drivers.can_backend.CanLink`` <-> ``hil.board.can_board.CanBoard`` on two ``ZenohBus`` objects whose Zenoh
publisher and FIFO are replaced by a direct hand-over of the sample bytes): everything the processes do per
period but the transport, with the cyclic garbage collector off as in the nodes' loops
(``hil.run.process.realtime_loop``). Prints thread CPU time per period and where the CAN path's share goes: the
controller's period split into ``io.poll()``, the controller and the meter (``hil.meter.Meter.period`` with the
'/sensors' frame of a recording run), and apart from the totals what a recording run adds per period: the
controller node's ``_publish`` and the plant node's ``_record`` (records encoded and staged, nothing sent).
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

class _Staged:                       # a recording link's publisher: the batches are dropped
    def put(self, b): pass


def fake_recorder(role):
    """A ``RecordingLink`` that stages and batches records as in a run, without a session."""
    from hil.run.topics import RecordingLink
    rec = RecordingLink.__new__(RecordingLink)
    rec.session, rec.role, rec.enabled = None, role, True
    rec.counts = collections.Counter(); rec._staged = []; rec._periods = 0; rec._pub = _Staged()
    return rec


def recording_nodes(spec, P, stack, plant, cb, dt):
    """(controller publish, plant record): the nodes' per-period recording methods on fake recorders."""
    import types
    from hil.board.truth import TruthSampler
    from hil.run import faulting
    from hil.run.controller import ControllerNode
    from hil.run.plant import PlantNode
    from machine.faults import TimingFaults
    from recordings import channels as C
    import threading
    import numpy as np
    c = ControllerNode.__new__(ControllerNode)
    c.live = None; c.timing_faults = TimingFaults([], spec.seed, "motion")
    c.io_faults = TimingFaults([], spec.seed, "io")
    c._timing_lock = threading.Lock(); c.io = stack.io; c.events = []; c.rec = fake_recorder("controller")
    c.stack = stack; c.dt = dt; c.mode_switches = 0; c.lockstep = True; c.k = 0
    c.cfg = types.SimpleNamespace(record=True)
    c.loop_layout = C.STANDARD[C.LOOP].layout
    c.record_layouts = {t: C.STANDARD[t].layout for t in (C.CONTROLLER_MBC, C.CONTROLLER_DHPMS)}
    n = PlantNode.__new__(PlantNode)
    n.plant = plant; n.cfg = types.SimpleNamespace(record=True); n.truth = TruthSampler(plant)
    n.truth_layout = C.STANDARD[C.PLANT_TRUTH].layout; n.timing_layout = C.STANDARD[C.TIMING].layout
    n.p_max = -np.inf; n.p_min_chamber = np.inf; n.windows = faulting.WindowStats(); n.foreign_controller = False
    n.joints = []; n.rec = fake_recorder("plant"); n.cb = cb; n.periods_run = 0; n.lockstep = True
    return c, n


def main(n=6000):
    from drivers.base import BoardIO
    from drivers.can_backend import CanLink
    from hil import scenario
    from hil.board.can_board import CanBoard
    from hil.lockstep import ClosedLoop, build_plant
    from hil.stack import ControllerStack, trajectory_of
    from plant_rt.board import MockIOBoard
    from plant_rt.sensors import SensorBoard
    from hil.meter import SensorFrame
    from hil.run.process import realtime_loop
    scn = scenario.load("circle", [])
    spec = scn.run_spec()
    # in-process reference
    loop = ClosedLoop(spec)
    loop.stack.meter.sensors = SensorFrame(loop.stack.io)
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
    stack.meter.sensors = SensorFrame(io)
    cnode, pnode = recording_nodes(spec, P, stack, plant, cb, plant.io_period)
    ctl, meter = stack.controller, stack.meter
    T = collections.Counter()
    R = collections.Counter()
    with realtime_loop():                           # as the nodes' 1 ms loops run: no cyclic GC
        _periods(n, loop, io, stack, ctl, meter, cb, board, cnode, pnode, kk, T, R)
    ref_ns, tot_ns = T.pop("ref"), T.pop("total")
    tot, ref = tot_ns / n / 1e3, ref_ns / n / 1e3
    print(f"thread CPU per I/O period over the first {n} periods of the circle (load average "
          f"{__import__('os').getloadavg()[0]:.2f}):")
    print(f"  in-process (stack + board) {ref:6.1f} us;  with the CAN path {tot:6.1f} us  (x{tot / ref:.2f}, "
          f"+{tot - ref:.1f} us)")
    for k, v in T.items():
        print(f"   {k:<18} {v / n / 1e3:6.1f} us")
    print("  recording (a recording run's records, encoded and staged; not in the totals above):")
    for k, v in R.items():
        print(f"   {k:<18} {v / n / 1e3:6.1f} us")


def _periods(n, loop, io, stack, ctl, meter, cb, board, cnode, pnode, kk, T, R):
    tt = time.thread_time_ns
    for k in range(n):
        r0 = tt()
        loop.stack.period(k); rm = tt(); loop.board.step(); loop.board.commit()
        r1 = tt(); T["ref"] += r1 - r0; T["ref stack.period"] += rm - r0; T["ref board.step"] += r1 - rm
        kk[0] = k
        a = tt()
        with io.link.snapshot(seq=k):                # stack.period(k), timed by part
            stack._t_ns = int(round(k * stack.dt * 1e9))
            io.poll(); a1 = tt()
            ctl.period(k); a2 = tt()
            row = meter.period(k, ctl)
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
        cnode.k = k; cnode._publish(k, row); h = tt()
        pnode.periods_run = k + 1; pnode._record(0.0, 0.0, float("nan"), 0.0, False); i = tt()
        R["ctl _publish"] += h - g; R["plant _record"] += i - h
        T["ctl io.poll"] += a1 - a; T["ctl controller"] += a2 - a1; T["ctl meter"] += b - a2; T["ctl send"] += c - b
        T["plant wait_sync"] += d - c
        T["plant board.step"] += e - d; T["plant publish"] += f - e; T["ctl wait_frame"] += g - f
        T["total"] += g - a

if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 6000)

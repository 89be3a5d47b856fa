"""``hil rerun RUN.mcap [--set ...]``: the controllers, open loop, on a lockstep recording's sensor frames.

The regression check for a changed controller. The recording's attached scenario (with ``--set`` on top, e.g.
``--set system.controller=NAME`` for another controller) gives the parameters, the ``RunSpec``, the seed and
the faults; the report notes the recorded controller's identity beside the rerun's when they differ (a
changed source, version or name: ``controllers.registry.identity``); the controller stack is built as the
controller process of ``hil run`` builds it (hil/run/controller.py: same home, I/O period, controller-side
bus fault filter and timing faults, seeded) on ``drivers.replay_backend.ReplayLink``, so the recorded
frames are decoded by the same ``CanLink``. Per I/O period k it is fed the board's frames the controller
process received before period k, runs the period (``stack.period(k)``, heartbeat, ``Sync(k)``) and its
frames are compared with the recorded controller frames of period k, and its record with the recorded '/loop'.

Matching, from the lockstep protocol: the board's frames are grouped in their recorded order, each group
ending with the board's ``SyncAck(k)`` (the measurement frames of Seq k, the heartbeat sent with them,
frames a bus fault delayed until then); the controller's frames likewise, each group ending with its
``Sync(k)`` (the frames of period k, stamped k dt); the final group (STOPPING heartbeat, ``Sync(n)``) too.
'/loop' messages are matched by their time k dt.

Compared: every signal of every controller frame, decoded with the DBC (physical values), frame by frame
in the order of each message within the period, and how many frames of each message a period has
(``ValveCommand (frames)``); every '/loop' field. The rolling counters ``Sync.Period``,
``ControllerHeartbeat.Counter`` and ``DhpmsWindows*.Update`` are left out unless ``--counters``: they are
deterministic, but follow from the frame schedule that is compared already, and one extra DHPMS update
would make every later ``Update`` differ. Values must be equal (NaN equals NaN).

Exit status: 0 identical, 3 different (with the report), 2 a bad file, a bad ``--set``, or a realtime
recording (its frames carry the wall clock: periods cannot be matched).
"""

from __future__ import annotations

import json
import math
import os
import sys
import tempfile
from dataclasses import asdict, dataclass, field

import numpy as np

from controllers import registry
from controllers.base import ControllerError
from drivers.base import BoardIO
from drivers.can_backend import STOPPING, BoardTimeout
from drivers.replay_backend import ReplayLink, message_of
from hil import scenario as scn_mod
from hil.can.netem import CanFaultFilter
from hil.live.steer import recorded_changes
from hil.meter import LOOP_SIGNALS, LOOP_WIDTH
from hil.run import faulting
from hil.run.controller import lockstep_period
from hil.stack import ControllerStack, trajectory_of
from machine import faults, params
from machine.can.codec import FrameError, default_codec
from machine.faults import TimingFaults
from recordings.reader import Reader, RecordingError

EXIT_IDENTICAL, EXIT_ERROR, EXIT_DIFFERENT = 0, 2, 3
COUNTERS = frozenset({"Sync.Period", "ControllerHeartbeat.Counter", "DhpmsWindows0.Update",
                      "DhpmsWindows1.Update"})
SCENARIO_ATTACHMENT = "scenario.toml"


class RerunError(Exception):
    """The recording cannot be rerun (exit 2)."""


@dataclass
class SignalDiff:
    """Where one signal differs: first time, periods (frames) that differ, largest |recorded - rerun|."""

    signal: str
    first_t_s: float
    count: int = 0
    max_abs: float = 0.0
    recorded: float | None = None          # the values at the first difference
    rerun: float | None = None


@dataclass
class Report:
    recording: str
    sets: list[str]
    dt_s: float
    periods: int
    frames: int                             # recorded controller frames compared
    signals: int                            # CAN signals compared
    loop_fields: int
    differences: list[SignalDiff] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    @property
    def identical(self) -> bool:
        return not self.differences

    @property
    def exit_code(self) -> int:
        return EXIT_IDENTICAL if self.identical else EXIT_DIFFERENT

    def summary_line(self) -> str:
        span = f"{self.periods} periods ({self.periods * self.dt_s:.3f} s)"
        if self.identical:
            return (f"identical: {span}, {self.frames} controller frames, {self.signals} CAN signals and "
                    f"{self.loop_fields} /loop fields compared, 0 differences")
        d = self.differences[0]
        return (f"DIFFERENT: {len(self.differences)} signals differ over {span}, first at {d.first_t_s:.3f} s "
                f"({d.signal})")

    def text(self, limit: int = 50) -> str:
        lines = [f"hil rerun {self.recording}" + "".join(f" --set {s}" for s in self.sets)]
        lines += [f"  note: {n}" for n in self.notes]
        if self.differences:
            w = max(28, *(len(d.signal) for d in self.differences[:limit]))
            lines.append(f"  {'signal':<{w}}  {'first [s]':>9}  {'count':>6}  {'max |diff|':>11}  "
                         "recorded -> rerun (first)")
            for d in self.differences[:limit]:
                lines.append(f"  {d.signal:<{w}}  {d.first_t_s:9.3f}  {d.count:6d}  {d.max_abs:11.4g}  "
                             f"{_fmt(d.recorded)} -> {_fmt(d.rerun)}")
            if len(self.differences) > limit:
                lines.append(f"  ... and {len(self.differences) - limit} more (--report FILE has them all)")
        lines.append(self.summary_line())
        return "\n".join(lines)

    def to_dict(self) -> dict:
        d = asdict(self)
        d["identical"] = self.identical
        d["exit_code"] = self.exit_code
        d["summary"] = self.summary_line()
        return _json_safe(d)


def _fmt(v) -> str:
    return "-" if v is None else f"{v:.6g}"


def _json_safe(v):
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    if isinstance(v, dict):
        return {k: _json_safe(x) for k, x in v.items()}
    if isinstance(v, list):
        return [_json_safe(x) for x in v]
    return v


# ---------------------------------------------------------------------------------------------- the recording
@dataclass
class Recording:
    """What a rerun needs of a lockstep recording."""

    scenario_text: str
    board: dict[int, list]                  # period k -> the board's frames received before period k
    controller: dict[int, list]             # period k -> the controller's frames of period k (to Sync(k))
    loop_t_ns: np.ndarray                   # '/loop' message times
    loop: np.ndarray                        # '/loop' rows (hil.meter.LOOP_SIGNALS order)
    notes: list[str]
    identity: dict = field(default_factory=dict)     # the recorded controller's identity (none: older recordings)
    param_changes: dict = field(default_factory=dict)   # period -> [(name, value)]: live changes (hil.live.steer)

    @property
    def periods(self) -> int:
        """Periods the controller ran (one '/loop' message each)."""
        return len(self.loop_t_ns)

    def loop_rows(self, dt: float) -> dict[int, np.ndarray]:
        """Period k -> the recorded '/loop' row of period k (sent at k dt)."""
        return {int(round(t * 1e-9 / dt)): row for t, row in zip(self.loop_t_ns.tolist(), self.loop)}


def read_recording(path, codec=None) -> Recording:
    """The scenario, the frames grouped by period and the '/loop' rows of ``path``; RerunError if it is not a
    readable lockstep recording of ``hil run``."""

    codec = codec or default_codec()
    try:
        r = Reader(path, warn=False)
    except (OSError, RecordingError) as exc:
        raise RerunError(f"cannot read {path}: {exc}") from None
    notes = []
    with r:
        run = r.metadata.get("run", {})
        identity = dict(r.metadata.get("controller", {}))
        if run.get("time") == "realtime" or r.epoch == "unix":
            raise RerunError(f"{path} is a realtime recording: rerun needs a lockstep recording (hil run without "
                             "--realtime), whose frames carry the simulated time of their I/O period; a realtime "
                             "run's frames carry the wall clock and cannot be matched to the controllers' periods")
        text = next((a.data for a in r.attachments() if a.name == SCENARIO_ATTACHMENT), None)
        if text is None:
            raise RerunError(f"{path}: no {SCENARIO_ATTACHMENT} attached: not a recording of hil run")
        for topic in ("/can/raw", "/loop"):
            if topic not in r.channels or not r.channels[topic].message_count:
                raise RerunError(f"{path}: no {topic} messages: not a recording of hil run")
        if r.truncated:
            notes.append(f"the recording is truncated ({r.note}): compared what it holds")
        try:
            raw = r.to_arrays("/can/raw")
            loop = r.to_arrays("/loop")
            changes = recorded_changes(r.events())
        except Exception as exc:
            raise RerunError(f"{path}: {type(exc).__name__}: {exc}") from None
    senders = {m.frame_id: (m.senders or ["?"])[0] for m in codec.db.messages}
    board: dict[int, list] = {}
    controller: dict[int, list] = {}
    pend_b: list = []
    pend_c: list = []
    unknown = 0
    for aid, dlc, flags, data in zip(raw["can_id"].tolist(), raw["dlc"].tolist(), raw["flags"].tolist(),
                                     raw["data"]):
        who = senders.get(aid)
        if who is None:
            unknown += 1
            continue
        msg = message_of(aid, dlc, flags, data)
        pend = pend_b if who == "Board" else pend_c
        pend.append(msg)
        if aid in (codec.SYNC_ACK_ID, codec.SYNC_ID):
            try:
                k = codec.decode(msg)[1][0]
            except FrameError:
                continue
            (board if aid == codec.SYNC_ACK_ID else controller).setdefault(k, []).extend(pend)
            pend.clear()
    if unknown:
        notes.append(f"{unknown} recorded frames of ids not in the catalogue were left out")
    t_ns = loop["_publish_time_ns"]
    try:
        rows = np.column_stack([np.asarray(loop[name], float).reshape(len(t_ns), -1) for name, _ in LOOP_SIGNALS])
    except KeyError as exc:
        raise RerunError(f"{path}: '/loop' has no field {exc}: recorded by another version of the stack") from None
    if rows.shape[1] != LOOP_WIDTH:
        raise RerunError(f"{path}: '/loop' rows of {rows.shape[1]} values, the stack's have {LOOP_WIDTH}")
    return Recording(text.decode() if isinstance(text, bytes) else str(text), board, controller, t_ns, rows, notes,
                     identity, changes)


# ---------------------------------------------------------------------------------------------- comparison
class _Compare:
    """Accumulates the differences, signal by signal."""

    def __init__(self, codec, dt: float, counters: bool):
        self.codec, self.dt = codec, dt
        self.skip = frozenset() if counters else COUNTERS
        self.diffs: dict[str, SignalDiff] = {}
        self.signals: set[str] = set()
        self.frames = 0
        self._meta = {}
        for name, lay in codec.layouts.items():
            self._meta[name] = ([f"{name}.{s.name}" for s in lay.signals], [float(s.scale) for s in lay.signals],
                                [float(s.offset) for s in lay.signals])

    def add(self, signal: str, k: int, a, b) -> None:
        a, b = float(a), float(b)
        if a == b or (math.isnan(a) and math.isnan(b)):
            return
        diff = abs(a - b) if not (math.isnan(a) or math.isnan(b)) else math.inf
        d = self.diffs.get(signal)
        if d is None:
            d = self.diffs[signal] = SignalDiff(signal, k * self.dt, recorded=a, rerun=b)
        d.count += 1
        d.max_abs = max(d.max_abs, diff)

    def _group(self, msgs) -> dict[str, list]:
        out: dict[str, list] = {}
        for m in msgs:
            try:
                name, vals = self.codec.decode(m)
            except FrameError:
                name, vals = f"0x{m.arbitration_id:03X}", None
            out.setdefault(name, []).append((bytes(m.data), vals))
        return out

    def frames_of(self, k: int, recorded, rerun) -> None:
        ra, rb = self._group(recorded), self._group(rerun)
        for name in sorted(ra.keys() | rb.keys()):
            a, b = ra.get(name, []), rb.get(name, [])
            self.frames += len(a)
            if len(a) != len(b):
                self.add(f"{name} (frames)", k, len(a), len(b))
            meta = self._meta.get(name)
            if meta is not None:
                self.signals.update(s for s in meta[0] if s not in self.skip)
            for (da, va), (db, vb) in zip(a, b):
                if da == db:
                    continue
                if meta is None or va is None or vb is None:
                    self.add(f"{name} (bytes)", k, 0, 1)
                    continue
                for s, sc, off, x, y in zip(*meta, va, vb):
                    if x != y and s not in self.skip:
                        self.add(s, k, x * sc + off, y * sc + off)

    def loop(self, recorded: dict, rows: np.ndarray) -> int:
        """'/loop' rows of the rerun against the recorded ones; returns the number of fields compared."""

        names = []
        for name, width in LOOP_SIGNALS:
            names += [f"/loop.{name}[{i}]" for i in range(width)] if width > 1 else [f"/loop.{name}"]
        ks = [k for k in range(len(rows)) if k in recorded]
        if not ks:
            return 0
        a = np.array([recorded[k] for k in ks])
        b = rows[ks]
        same = (a == b) | (np.isnan(a) & np.isnan(b))
        for j in np.flatnonzero(~same.all(axis=0)):
            for i in np.flatnonzero(~same[:, j]):
                self.add(names[j], ks[i], a[i, j], b[i, j])
        return len(names)

    def result(self) -> list[SignalDiff]:
        return sorted(self.diffs.values(), key=lambda d: (d.first_t_s, d.signal))


# ---------------------------------------------------------------------------------------------- the rerun
def _scenario(text: str, sets):
    with tempfile.NamedTemporaryFile("w", suffix=".toml", prefix="rerun-scenario-", delete=False) as f:
        f.write(text)
    try:
        return scn_mod.load(f.name, list(sets), validate_fault=faults.validate)
    finally:
        os.unlink(f.name)


def rerun(path, sets=(), *, counters: bool = False) -> Report:
    """Rerun the controllers on the recording ``path`` (``--set`` strings ``sets`` over its scenario) and
    compare; raises RerunError (bad file, realtime recording) or ParameterError (bad ``--set``)."""

    codec = default_codec()
    rec = read_recording(path, codec)
    dt0 = float(params.load(_scenario(rec.scenario_text, ()).params_overrides())
                ["simulation"]["integration"]["io_period_s"])
    scn = _scenario(rec.scenario_text, sets)
    P = params.load(scn.params_overrides())
    spec = scn.run_spec(P)
    dt = float(P["simulation"]["integration"]["io_period_s"])
    if dt != dt0:
        raise RerunError(f"the recording's I/O period is {dt0 * 1e3:g} ms; --set makes it {dt * 1e3:g} ms: "
                         "the recorded frames cannot be fed period by period")
    now = [0]

    def clock():
        return now[0] * dt

    io = BoardIO(ReplayLink(clock=clock, codec=codec))
    faults = faulting.scenario_faults(scn)
    ctl_faults = faulting.bus_faults(faults, "Controller")
    if ctl_faults:
        io.link.tx_filter = CanFaultFilter(ctl_faults, spec.seed)
        io.link.filter_clock = clock
    timing_faults = TimingFaults(faults, spec.seed, loop="motion")
    io_faults = TimingFaults(faults, spec.seed, loop="io")

    def motion_hook(t: float) -> bool:
        return True if not timing_faults.faults else not timing_faults.skip_step(t)

    io.link.feed(rec.board.get(0, ()))
    try:
        io.link.wait_frame(None, 0.0)
    except BoardTimeout:
        raise RerunError(f"{path}: no sensor frame of period 0 from the board in the recording") from None
    stack = ControllerStack(spec, P, io, home=trajectory_of(spec, P)(0.0), io_period=dt, step_hook=motion_hook)
    hb_every = max(1, int(round(scn.data["bench"]["heartbeat_ms"] * 1e-3 / dt)))
    notes = list(rec.notes)
    now_id = registry.identity(stack.entry, stack.ctx.params)
    if rec.identity and any(rec.identity.get(k) != now_id[k] for k in ("name", "version", "source_hash")):
        notes.append(f"controller: recorded {registry.describe(rec.identity)}, rerun {registry.describe(now_id)}")
    n = min(stack.n_periods, rec.periods)
    if stack.n_periods != rec.periods:
        notes.append(f"the rerun has {stack.n_periods} periods, the recording {rec.periods}: compared the first {n}")
    missing = [k for k in range(1, n) if k not in rec.board]
    if missing:
        notes.append(f"{len(missing)} periods have no board frames in the recording (first {missing[0]})")
    cmp = _Compare(codec, dt, counters)
    rows = np.zeros((n, LOOP_WIDTH))
    for k in range(n):
        now[0] = k
        if k:
            io.link.feed(rec.board.get(k, ()))
        for name, value in rec.param_changes.get(k, ()):      # a live change, at the period it acted from
            try:
                stack.controller.set_param(name, value)
            except ControllerError as exc:
                notes.append(f"the recorded live change at period {k} is not applied: {exc}")
        lockstep_period(io, stack, k, rows, io_faults, hb_every)
        cmp.frames_of(k, rec.controller.get(k, ()), io.link.take_sent())
    if n == stack.n_periods == rec.periods:
        now[0] = n
        io.link.heartbeat(STOPPING)
        io.link.sync(n)
        cmp.frames_of(n, rec.controller.get(n, ()), io.link.take_sent())
    loop_fields = cmp.loop(rec.loop_rows(dt), rows)
    stack.close()
    io.close()
    return Report(recording=os.fspath(path), sets=list(sets), dt_s=dt, periods=n, frames=cmp.frames,
                  signals=len(cmp.signals), loop_fields=loop_fields, differences=cmp.result(), notes=notes)


def arguments(ap) -> None:
    ap.description = ("Feed a lockstep recording's sensor frames to the controllers (open loop) and report, signal "
                      "by signal, where their outputs differ from the recorded ones. Exit 0 identical, 3 different, "
                      "2 error.")
    ap.add_argument("recording", metavar="RUN.mcap")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="override a field of the recorded scenario, e.g. "
                         "params.control.position.feedforward_gain=0.8")
    ap.add_argument("--report", metavar="FILE", help="also write the report as JSON")
    ap.add_argument("--counters", action="store_true",
                    help="also compare the rolling counters (Sync.Period, ControllerHeartbeat.Counter, "
                         "DhpmsWindows*.Update)")


def command(a) -> int:
    """``hil rerun``; a bad ``--set`` is a ``ParameterError`` (exit 2 at the front door)."""
    try:
        report = rerun(a.recording, a.set, counters=a.counters)
    except RerunError as exc:
        print(f"hil rerun: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print(report.text())
    if a.report:
        try:
            with open(a.report, "w") as f:
                json.dump(report.to_dict(), f, indent=1)
        except OSError as exc:
            print(f"hil rerun: cannot write {a.report}: {exc}", file=sys.stderr)
            return EXIT_ERROR
    return report.exit_code

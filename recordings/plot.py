"""``hil plot RUN.mcap [--out DIR]``: one recording as PNG figures in the manner of the thesis's Fig. 52-53.

Fig. 52 (7.2) shows a run row by row: velocities and references, target and actual modes, DFCU states,
pressures and their references, flows and their estimates; Fig. 53 the power flows (prime mover, hydraulic
into the lines, out of the cylinders). Here each subject is one figure with both actuators:

  1_tracking   positions, velocities and references (/loop x_ref, x, v, v_cst), tracking error
  2_modes      target and actual modes (/loop mode_t, mode_a) named by the MBC variant of the run (Table 3)
  3_dfcu       the 8 DFCU states (/controller/mbc dfcu_state, 6-bit open patterns)
  4_pressures  supply lines and references (/loop p_line, p_ref), chambers (/plant/truth p_cyl, MBC
               estimates), tank (measured from the raw CAN frames, else the configured gauge)
  5_flows      line flows (/plant/truth q_line), flow meters (/loop q_line), DHPMS flow reference
               (/controller/dhpms q_est: the DVS controller's estimate, 5.5); one line on a common supply
  6_power      P_PM = torque * speed, P_IN = p_line * q_line, P_OUT = force * velocity, and their integrals
               E_PM, E_IN, E_OUT (7.3) next to the plant's booked energies
  7_timeline   run, faults (fault_start..fault_end), watchdog trips and other events as bars and marks

A figure whose channels the recording lacks (no /plant/truth in a ``hil loop`` recording, no DFCUs with
proportional valves) is skipped with a note. Time is in seconds from the recording's first message:
simulated time for lockstep runs (epoch 'sim'), the wall clock for realtime ones (epoch 'unix'). A killed
run's file is plotted up to its last complete chunk. matplotlib (Agg, no pyplot) is imported on use (0.6 s).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import sys
from dataclasses import dataclass, field
from typing import Any, Callable

import cantools
import numpy as np

from machine import catalogue as cat
from machine import params
from machine.calibration import Calibration

from . import channels as C
from .inspect import (
    UnreadableRecording,
    controller_of,
    fault_windows,
    open_reader,
    scenario_of,
    time_origin_ns,
    variant_of,
)
from .reader import Reader

DPI = 100
WIDTH_IN = 12.0
ROW_IN = 2.3                 # height of one row of axes [in]
HEAD_IN = 0.9                # title and time axis [in]
MM, MPA, LPM, KW, KJ = 1e3, 1e-6, 6e4, 1e-3, 1e-3
LINE_NAMES = ("A", "B")
FAULT_COLOR = "tab:red"
NOT_MARKED = ("run_start", "run_end", "fault_start", "fault_end", "mode_switch", "mode_target",
              "relief_close")   # bars or too many
SAFETY_EVENTS = ("watchdog_trip", "safe_state", "frame_timeout", "process_exit")


class Skip(Exception):
    """A figure the recording has no data for (the reason is the note)."""


def _mpl():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError as e:  # pragma: no cover
        raise ImportError("hil plot needs matplotlib (a dependency of the bench): pip install matplotlib") from e
    return Figure, FigureCanvasAgg


class Run:
    """The channels of one recording, decoded once, with times in seconds from the time origin."""

    def __init__(self, reader: Reader):
        self.reader = reader
        self.name = os.path.basename(reader.path)
        self.t0_ns = time_origin_ns(reader)
        self.t_end = ((reader.end_ns or self.t0_ns) - self.t0_ns) / 1e9
        self.scenario = scenario_of(reader)
        self.controller = controller_of(self.scenario)
        system = self.scenario.get("system", {})
        self.supply = str(system.get("supply", ""))
        self.common = self.supply == "common"
        self.valves = str(system.get("valves", "proportional" if self.controller == "proportional" else ""))
        self.variant = variant_of(self.scenario)
        self.events = reader.events()
        self.faults = fault_windows(self.events, self.t0_ns)
        self.notes: list[str] = []
        self._cols: dict[str, dict | None] = {}
        self._params = None
        self._summary: Any = False

    @property
    def summary(self) -> dict | None:
        """The '/summary' message (summary.json), or None."""
        if self._summary is False:
            self._summary = None
            info = self.reader.channels.get(C.SUMMARY)
            if info is not None and info.message_count:
                for m in self.reader.messages([C.SUMMARY]):
                    self._summary = m.data if isinstance(m.data, dict) else None
        return self._summary

    def get(self, topic: str) -> dict[str, np.ndarray] | None:
        """The channel's columns plus '_t' [s], or None when it is not recorded or has no messages."""
        if topic not in self._cols:
            info = self.reader.channels.get(topic)
            cols = None
            if info is not None and info.message_count > 0 and info.kind == "packed":
                cols = self.reader.to_arrays(topic)
                if len(cols["_publish_time_ns"]):
                    cols["_t"] = (cols["_publish_time_ns"] - self.t0_ns) / 1e9
                else:
                    cols = None
            self._cols[topic] = cols
        return self._cols[topic]

    def line_of(self, a: int) -> int:
        """The supply line of actuator ``a`` (one line feeds both on a common supply)."""
        return 0 if self.common else a

    def line_title(self, a: int) -> str:
        act = cat.ACTUATORS[a]
        return f"{act}: common line A" if self.common else f"{act}: line {LINE_NAMES[a]}"

    @property
    def params(self) -> dict:
        """The parameters of the run: machine/data with the scenario's overrides (their defaults if those fail)."""
        if self._params is None:
            try:
                self._params = params.load(params.flatten(self.scenario.get("params", {})))
            except Exception as e:
                self.notes.append(f"scenario parameter overrides not applied ({e}); defaults used")
                self._params = params.load()
        return self._params

    def areas(self) -> tuple[float, float]:
        """Piston (A side) and annulus (B side) areas [m^2] (App. C, cylinders.toml)."""
        c = self.params["cylinders"]["common"]
        aa = math.pi / 4 * c["bore_m"] ** 2
        return aa, aa - math.pi / 4 * c["rod_m"] ** 2

    def title(self, subject: str) -> str:
        what = ", ".join(x for x in (self.controller, f"{self.supply} supply" if self.supply else "") if x)
        state = "" if self.reader.complete else " [truncated recording]"
        return f"{subject} - {self.name}" + (f" ({what})" if what else "") + state

    def time_label(self) -> str:
        if self.reader.epoch == "sim":
            return "simulated time [s]"
        return "time from the recording start [s]" + (" (wall clock)" if self.reader.epoch == "unix" else "")


# ---- figure helpers -------------------------------------------------------------------------------------
@dataclass
class Options:
    dpi: int = DPI
    width_in: float = WIDTH_IN


def _figure(run: Run, opts: Options, subject: str, nrows: int, ncols: int):
    Figure, _ = _mpl()
    fig = Figure(figsize=(opts.width_in, ROW_IN * nrows + HEAD_IN), dpi=opts.dpi, layout="constrained")
    axes = fig.subplots(nrows, ncols, sharex=True, squeeze=False)
    fig.suptitle(run.title(subject), fontsize=11)
    return fig, axes


def _shade_faults(run: Run, ax) -> None:
    for w in run.faults:
        a = 0.0 if w.start_s is None else w.start_s
        b = run.t_end if w.end_s is None else w.end_s
        ax.axvspan(a, b, color=FAULT_COLOR, alpha=0.08, lw=0)


def _finish(run: Run, axes) -> None:
    for ax in axes.flat:
        _shade_faults(run, ax)
        ax.grid(True, alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=7, loc="best")
    for ax in axes[-1]:
        ax.set_xlabel(run.time_label())
    if run.faults:
        axes.flat[0].text(0.0, 1.02, "shaded: fault active", transform=axes.flat[0].transAxes, fontsize=7,
                          color=FAULT_COLOR, va="bottom")


def _finite(a: np.ndarray) -> bool:
    return a.size > 0 and bool(np.isfinite(a).any())


def _need(run: Run, *topics: str) -> dict:
    for t in topics:
        c = run.get(t)
        if c is not None:
            return c
    raise Skip(f"no {' or '.join(topics)} messages in the recording")


# ---- 1 positions, velocities, tracking ------------------------------------------------------------------
def fig_tracking(run: Run, opts: Options):
    """Fig. 52 row 1: positions, velocities and their references; the tracking error x_ref - x."""
    lp = _need(run, C.LOOP)
    t = lp["_t"]
    moving = lp["moving"] > 0.5
    fig, axes = _figure(run, opts, "positions, velocities and tracking", 3, 2)
    for a, act in enumerate(cat.ACTUATORS):
        ax = axes[0, a]
        ax.plot(t, lp["x_ref"][:, a] * MM, "k--", lw=1.0, label="x_ref")
        ax.plot(t, lp["x"][:, a] * MM, lw=1.0, label="x (encoder)")
        ax.set_title(act)
        ax.set_ylabel("position [mm]")
        ax = axes[1, a]
        ax.plot(t, lp["v_cst"][:, a] * MM, "k--", lw=1.0, label="v_cst (position control, 5.1)")
        ax.plot(t, lp["v"][:, a] * MM, lw=0.8, label="v (encoder)")
        ax.set_ylabel("velocity [mm/s]")
        err = (lp["x_ref"][:, a] - lp["x"][:, a]) * MM
        e = err[moving] if moving.any() else err
        ax = axes[2, a]
        ax.plot(t, err, lw=0.8, color="tab:red")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_ylabel("error x_ref - x [mm]")
        if e.size:
            ax.set_title(f"RMS {np.sqrt(np.mean(e ** 2)):.2f} mm, max {np.abs(e).max():.2f} mm"
                         + (" while moving" if moving.any() else ""), fontsize=9)
    _finish(run, axes)
    return fig


# ---- 2 modes ----------------------------------------------------------------------------------------------
def mode_names(run: Run, numbers) -> dict[int, str]:
    """Mode number -> name by the run's MBC variant (Table 3 numbering); numbers as text otherwise."""
    v = run.variant
    out = {}
    if v is not None:
        out.update({int(n): name for name, n in v.numbering.items()})
    for n in numbers:
        out.setdefault(int(n), str(int(n)))
    return out


def fig_modes(run: Run, opts: Options):
    """Fig. 52 row 2: target and actual DVS modes of each actuator, named."""
    if run.variant is None and run.controller:
        raise Skip(f"controller {run.controller!r} chooses no DVS modes (the MBC variants of 6.1.6-6.1.8 do)")
    lp = _need(run, C.LOOP)
    t = lp["_t"]
    mt, ma = np.rint(lp["mode_t"]).astype(int), np.rint(lp["mode_a"]).astype(int)
    names = mode_names(run, np.unique(np.concatenate([mt.ravel(), ma.ravel()])))
    ticks = sorted(names)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    fig, axes = _figure(run, opts, f"target and actual modes ({run.variant.name if run.variant else 'mode numbers'})",
                        1, 2)
    for a, act in enumerate(cat.ACTUATORS):
        ax = axes[0, a]
        ax.step(t, mt[:, a], where="post", color="k", ls="--", lw=1.6, alpha=0.6, label="target")
        ax.step(t, ma[:, a], where="post", color="tab:blue", lw=1.0, label="actual")
        ax.set_yticks(ticks, [names[n] for n in ticks])
        ax.set_ylim(min(ticks) - 0.5, max(ticks) + 0.5)
        share = {names[k]: (ma[:, a] == k).sum() * dt for k in np.unique(ma[:, a])}
        ax.set_title(f"{act}: " + ", ".join(f"{k} {s:.1f} s" for k, s in sorted(share.items(), key=lambda kv: -kv[1])),
                     fontsize=9)
        ax.set_ylabel("mode")
    _finish(run, axes)
    return fig


# ---- 3 DFCU states ----------------------------------------------------------------------------------------
def fig_dfcu(run: Run, opts: Options):
    """Fig. 52 row 3: the 8 DFCU states (6-bit open patterns: bit k = valve k open) at each motion step."""
    if run.valves == "proportional":
        raise Skip("proportional valves: the run has no DFCUs")
    mb = _need(run, C.CONTROLLER_MBC)
    t = mb["_t"]
    u = mb["dfcu_state"]
    fig, axes = _figure(run, opts, "DFCU states", cat.N_DFCU, 2)
    full = 2 ** cat.BITS - 1
    for a, act in enumerate(cat.ACTUATORS):
        for d, dn in enumerate(cat.DFCUS):
            ax = axes[d, a]
            ax.step(t, u[:, a * cat.N_DFCU + d], where="post", lw=1.0)
            ax.set_ylim(-3, full + 3)
            ax.set_yticks([0, 16, 32, 48, full])
            ax.set_ylabel(f"{dn} state")
        axes[0, a].set_title(act)
    _finish(run, axes)
    return fig


# ---- 4 pressures ------------------------------------------------------------------------------------------
def _bits(data: np.ndarray, start: int, length: int, signed: bool) -> np.ndarray:
    """A little-endian (Intel) signal from (n, 64) payload bytes, vectorised."""
    b0, shift = start // 8, start % 8
    nb = (shift + length + 7) // 8
    raw = np.zeros(len(data), dtype=np.uint64)
    for i in range(nb):
        raw |= data[:, b0 + i].astype(np.uint64) << np.uint64(8 * i)
    raw = (raw >> np.uint64(shift)) & np.uint64((1 << length) - 1)
    v = raw.astype(np.int64)
    if signed:
        v = np.where(v >= 1 << (length - 1), v - (1 << length), v)
    return v


def tank_pressure(run: Run) -> tuple[np.ndarray, np.ndarray, str] | None:
    """The tank transducer's reading (P_tank of 'MeasPressCount' in the recorded '/can/raw' frames, decoded
    with the recording's own catalogue.dbc and the sensors' calibration), or None."""
    raw = run.get(C.CAN_RAW)
    dbc = next((a for a in run.reader.attachments() if a.name == "catalogue.dbc"), None)
    if raw is None or dbc is None:
        return None

    try:
        db = cantools.database.load_string(bytes(dbc.data).decode("utf-8"), "dbc")
        msg = db.get_message_by_name("MeasPressCount")
        sig = msg.get_signal_by_name("P_tank")
    except Exception:
        return None
    sel = raw["can_id"] == msg.frame_id
    if not sel.any():
        return None
    data = raw["data"][sel]
    if sig.byte_order == "little_endian":
        code = _bits(data, sig.start, sig.length, sig.is_signed)
    else:
        code = np.array([msg.decode(bytes(row), decode_choices=False)["P_tank"] for row in data])

    cal = Calibration.from_datasheet(run.params["sensors"])
    p = cal.pressure.value(cal.pressure_adc.volts(code * sig.scale + sig.offset))
    return raw["_t"][sel], p, "tank (transducer, CAN)"


def configured_tank(run: Run) -> float:
    plant = run.scenario.get("plant", {})
    if plant.get("tank_gauge_Pa") is not None:
        return float(plant["tank_gauge_Pa"])
    return float(run.params["supply"]["tank"]["gauge_Pa"])


def fig_pressures(run: Run, opts: Options):
    """Fig. 52 row 4: supply pressures and their references; chamber pressures, MBC estimates and tank."""
    lp, tr, mb = run.get(C.LOOP), run.get(C.PLANT_TRUTH), run.get(C.CONTROLLER_MBC)
    if lp is None and tr is None:
        raise Skip("no /loop or /plant/truth messages in the recording")
    tank = tank_pressure(run)
    fig, axes = _figure(run, opts, "pressures", 2, 2)
    for a, act in enumerate(cat.ACTUATORS):
        li = run.line_of(a)
        ax = axes[0, a]
        if lp is not None:
            ax.plot(lp["_t"], lp["p_line"][:, li] * MPA, lw=1.0, label="p_line (transducer)")
            ax.step(lp["_t"], lp["p_ref"][:, li] * MPA, "k--", where="post", lw=1.0, label="p_ref (supply reference)")
        else:
            ax.plot(tr["_t"], tr["p_line"][:, li] * MPA, lw=1.0, label="p_line (truth)")
        ax.set_title(run.line_title(a))
        ax.set_ylabel("supply [MPa]")
        ax = axes[1, a]
        if tr is not None:
            src, t, pa, pb = "truth", tr["_t"], tr["p_cyl"][:, 2 * a], tr["p_cyl"][:, 2 * a + 1]
        else:
            src, t, pa, pb = "transducer", lp["_t"], lp["pA"][:, a], lp["pB"][:, a]
        ax.plot(t, pa * MPA, color="tab:blue", lw=1.0, label=f"p_A ({src})")
        ax.plot(t, pb * MPA, color="tab:orange", lw=1.0, label=f"p_B ({src})")
        if mb is not None:
            for c, side, color in ((0, "A", "tab:blue"), (1, "B", "tab:orange")):
                est = mb["p_est"][:, 2 * a + c]
                if _finite(est):
                    ax.step(mb["_t"], est * MPA, where="post", ls="--", color=color, lw=0.9,
                            label=f"p_{side} estimate (MBC)")
        if tank is not None:
            ax.plot(tank[0], tank[1] * MPA, color="0.4", lw=0.8, label=tank[2])
        else:
            ax.axhline(configured_tank(run) * MPA, color="0.4", ls=":", lw=1.0, label="tank (configured)")
        ax.set_title(f"{act} chambers")
        ax.set_ylabel("chamber [MPa]")
    _finish(run, axes)
    return fig


# ---- 5 flows ----------------------------------------------------------------------------------------------
def fig_flows(run: Run, opts: Options):
    """Fig. 52 row 5: supply line flows, flow meters and the DHPMS flow reference (the DVS estimate, 5.5)."""
    lp, tr = run.get(C.LOOP), run.get(C.PLANT_TRUTH)
    dh, mb = run.get(C.CONTROLLER_DHPMS), run.get(C.CONTROLLER_MBC)
    if lp is None and tr is None and dh is None:
        raise Skip("no /plant/truth, /loop or /controller/dhpms messages in the recording")
    lines = (0,) if run.common else (0, 1)
    fig, axes = _figure(run, opts, "flows and estimates", 1, len(lines))
    for li in lines:
        ax = axes[0, li]
        if tr is not None:
            ax.plot(tr["_t"], tr["q_line"][:, li] * LPM, lw=1.0, label="DHPMS flow into the line (truth)")
        if lp is not None:
            ax.plot(lp["_t"], lp["q_line"][:, li] * LPM, lw=0.8, alpha=0.8, label="flow meter")
        if dh is not None:
            ax.step(dh["_t"], dh["q_est"][:, li] * LPM, "k--", where="post", lw=1.0,
                    label="flow reference of the DHPMS (DVS estimate)")
        if run.common and mb is not None:
            for a, act in enumerate(cat.ACTUATORS):
                if _finite(mb["q_est"][:, a]):
                    ax.step(mb["_t"], mb["q_est"][:, a] * LPM, where="post", ls=":", lw=1.0,
                            label=f"{act} DVS estimate")
        ax.axhline(0.0, color="k", lw=0.5)
        ax.set_title("common line A (lift + tilt)" if run.common else run.line_title(li))
        ax.set_ylabel("flow [l/min]")
    _finish(run, axes)
    return fig


# ---- 6 powers and energies --------------------------------------------------------------------------------
def _cumulative(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Running trapezoid integral of ``p`` over ``t`` (0 at the first sample)."""
    out = np.zeros_like(p, dtype=float)
    if t.size > 1:
        out[1:] = np.cumsum(0.5 * (p[1:] + p[:-1]) * np.diff(t)[(...,) + (None,) * (p.ndim - 1)], axis=0)
    return out


def powers(run: Run) -> dict[str, Any]:
    """Powers [W] of 7.3: P_PM (prime mover), P_IN per line, P_OUT per cylinder, from the plant truth, else
    from the measurements in '/loop' (no shaft torque there: no P_PM)."""
    tr, lp = run.get(C.PLANT_TRUTH), run.get(C.LOOP)
    aa, ab = run.areas()
    if tr is not None:
        t = tr["_t"]
        force = tr["p_cyl"][:, 0::2] * aa - tr["p_cyl"][:, 1::2] * ab
        booked = {"E_PM": tr["E_PM"] - tr["E_PM"][0], "E_IN": (tr["E_IN"] - tr["E_IN"][0]).sum(axis=1),
                  "E_OUT": (tr["E_OUT"] - tr["E_OUT"][0]).sum(axis=1)}
        return {"source": "plant truth", "t": t, "P_PM": tr["torque"] * tr["omega"],
                "P_IN": tr["p_line"] * tr["q_line"], "P_OUT": force * tr["v_cyl"], "booked": booked}
    if lp is not None:
        force = lp["pA"] * aa - lp["pB"] * ab
        return {"source": "measured (/loop)", "t": lp["_t"], "P_PM": None,
                "P_IN": lp["p_line"] * lp["q_line"], "P_OUT": force * lp["v"], "booked": None}
    raise Skip("no /plant/truth or /loop messages in the recording")


def fig_power(run: Run, opts: Options):
    """Fig. 53: prime mover, hydraulic and cylinder powers, and their energies E_PM, E_IN, E_OUT (7.3)."""
    pw = powers(run)
    t = pw["t"]
    fig, axes = _figure(run, opts, f"powers and energies ({pw['source']})", 3, 1)
    ax0, ax1, ax2 = axes[:, 0]
    p_in, p_out = pw["P_IN"], pw["P_OUT"]
    lines = (0,) if run.common else (0, 1)
    totals = {"P_IN": p_in[:, list(lines)].sum(axis=1), "P_OUT": p_out.sum(axis=1)}
    if pw["P_PM"] is not None:
        totals = {"P_PM": pw["P_PM"], **totals}
    for k, v in totals.items():
        ax0.plot(t, v * KW, lw=1.0, label=k)
    ax0.set_ylabel("power [kW]")
    ax0.set_title("prime mover (torque * speed), into the supply lines (p * q), out of the cylinders (F * v)"
                  if pw["P_PM"] is not None else "no shaft torque recorded: hydraulic and cylinder powers "
                  "from the transducers", fontsize=9)
    for li in lines:
        ax1.plot(t, p_in[:, li] * KW, lw=0.9, label=f"P_IN line {LINE_NAMES[li]}")
    for a, act in enumerate(cat.ACTUATORS):
        ax1.plot(t, p_out[:, a] * KW, lw=0.9, ls="--", label=f"P_OUT {act}")
    ax1.axhline(0.0, color="k", lw=0.5)
    ax1.set_ylabel("power [kW]")
    ax1.set_title("per line and per cylinder (negative: recuperation)", fontsize=9)
    for k, v in totals.items():
        e = _cumulative(t, v)
        name = "E" + k[1:]
        ax2.plot(t, e * KJ, lw=1.2, label=f"{name} {e[-1] * KJ:.2f} kJ")
    if pw["booked"] is not None:
        for k, v in pw["booked"].items():
            if "P" + k[1:] in totals:
                ax2.plot(t, v * KJ, color="k", ls=":", lw=0.8, label=f"{k} booked by the plant {v[-1] * KJ:.2f} kJ")
    ax2.set_ylabel("energy [kJ]")
    e_sum = (run.summary or {}).get("energy_kJ")
    if isinstance(e_sum, dict):
        figs = [f"{k} {e_sum[k]:.2f} kJ" for k in ("E_PM", "E_IN", "E_OUT") if isinstance(e_sum.get(k), (int, float))]
        ax2.set_title("run summary (plant truth): " + ", ".join(figs), fontsize=9)
    _finish(run, axes)
    return fig


# ---- 7 timeline -------------------------------------------------------------------------------------------
def fig_timeline(run: Run, opts: Options):
    """Run, faults and safety events as horizontal bars and marks on the recording's time axis."""
    ev = run.events
    if not ev:
        raise Skip("no /events messages in the recording")
    t0 = run.t0_ns

    def ts(e):
        return (int(e.get("t_ns", e.get("log_time_ns", t0))) - t0) / 1e9

    rows: list[tuple[str, float, float, dict]] = [
        ("recording" + ("" if run.reader.complete else " (truncated)"), 0.0, run.t_end,
         {"color": "0.75", "hatch": "" if run.reader.complete else "//"})]
    starts = [ts(e) for e in ev if e.get("kind") == "run_start"]
    ends = [ts(e) for e in ev if e.get("kind") == "run_end"]
    if starts or ends:
        a = starts[0] if starts else 0.0
        b = ends[-1] if ends else run.t_end
        rows.append(("run" + ("" if ends else " (no run_end)"), a, b, {"color": "tab:green"}))
    for w in run.faults:
        a = 0.0 if w.start_s is None else w.start_s
        b = run.t_end if w.end_s is None else w.end_s
        label = w.label + (" (no end recorded)" if w.end_s is None else "")
        label += " (start lost)" if w.start_s is None else ""
        rows.append((label, a, b, {"color": FAULT_COLOR, "hatch": "//" if w.end_s is None else ""}))
    marks: dict[str, list[float]] = {}
    for e in ev:
        if e.get("kind") not in NOT_MARKED:
            marks.setdefault(str(e.get("kind")), []).append(ts(e))
    n = len(rows) + len(marks)
    Figure, _ = _mpl()
    fig = Figure(figsize=(opts.width_in, max(2.0, 0.45 * n + 1.4)), dpi=opts.dpi, layout="constrained")
    ax = fig.subplots()
    fig.suptitle(run.title("timeline: run, faults, events"), fontsize=11)
    labels = []
    for i, (label, a, b, style) in enumerate(rows):
        y = n - 1 - i
        ax.barh(y, b - a, left=a, height=0.6, color=style["color"], hatch=style.get("hatch", ""),
                edgecolor="k", lw=0.5, alpha=0.85, gid=f"bar:{label}")
        ax.text(b, y, f"  {a:.3f} - {b:.3f} s", va="center", fontsize=7)
        labels.append((y, label))
    for j, (kind, times) in enumerate(sorted(marks.items())):
        y = n - 1 - len(rows) - j
        color = "tab:red" if kind in SAFETY_EVENTS else "tab:purple"
        ax.plot(times, [y] * len(times), "|", ms=16, mew=2, color=color, gid=f"marks:{kind}")
        for x in times:
            ax.axvline(x, color=color, lw=0.6, ls=":", alpha=0.7)
        labels.append((y, f"{kind} ({len(times)})"))
    ax.set_yticks([y for y, _ in labels], [lab for _, lab in labels])
    ax.set_ylim(-0.7, n - 0.3)
    ax.set_xlim(min(0.0, *(r[1] for r in rows)), max(run.t_end, *(r[2] for r in rows)) * 1.12 + 1e-3)
    ax.set_xlabel(run.time_label())
    ax.grid(True, axis="x", alpha=0.3)
    return fig


def fig_controller(run: Run, opts: Options):
    """The controller's own channels ('/controller/<name>/<channel>', declared by a plug-in through its
    context): one panel per field (arrays element by element) against time."""
    own = [t for t, info in sorted(run.reader.channels.items()) if t.count("/") >= 3
           and t.startswith("/controller/") and info.message_count and info.kind == "packed"]
    if not own:
        raise Skip("no controller channels of its own ('/controller/<name>/...') in the recording")
    panels = [(topic, name) for topic in own for name in run.get(topic) if not name.startswith("_")]
    fig, axes = _figure(run, opts, "controller signals", len(panels), 1)
    for ax, (topic, name) in zip(axes[:, 0], panels):
        cols = run.get(topic)
        unit = json.loads(run.reader.channels[topic].metadata.get("units", "{}")).get(name)
        v = np.asarray(cols[name], float).reshape(len(cols["_t"]), -1)
        for i in range(v.shape[1]):
            ax.plot(cols["_t"], v[:, i], lw=0.9, label=name if v.shape[1] == 1 else f"{name}[{i}]")
        ax.set_ylabel(f"{name} [{unit}]" if unit else name, fontsize=8)
        ax.set_title(f"{topic}.{name}", fontsize=9)
    _finish(run, axes)
    return fig


FIGURES: dict[str, Callable] = {
    "1_tracking": fig_tracking,
    "2_modes": fig_modes,
    "3_dfcu": fig_dfcu,
    "4_pressures": fig_pressures,
    "5_flows": fig_flows,
    "6_power": fig_power,
    "7_timeline": fig_timeline,
    "8_controller": fig_controller,
}


@dataclass
class PlotReport:
    """What ``plot`` did: the PNG files written (name -> path, pixel size) and the figures skipped (why)."""

    out_dir: pathlib.Path
    written: dict[str, pathlib.Path] = field(default_factory=dict)
    sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    skipped: dict[str, str] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


def figures(reader: Reader, opts: Options | None = None, only=None) -> tuple[dict[str, Any], Run]:
    """Build the figures of an open recording: {name: matplotlib Figure, or the reason it was skipped}."""
    opts = opts or Options()
    run = Run(reader)
    out: dict[str, Any] = {}
    for name, fn in FIGURES.items():
        if only and name not in only and name.split("_", 1)[1] not in only:
            continue
        try:
            out[name] = fn(run, opts)
        except Skip as s:
            out[name] = str(s)
    return out, run


def default_out_dir(path: str | os.PathLike) -> pathlib.Path:
    p = pathlib.Path(path)
    return p.with_name(p.stem + "_plots")


def plot(path: str | os.PathLike, out_dir: str | os.PathLike | None = None, *, dpi: int = DPI,
         width_in: float = WIDTH_IN, only=None) -> PlotReport:
    """Write the figures of the recording at ``path`` as ``OUT/<name>.png`` (default OUT: RUN_plots next to
    the file). Raises ``UnreadableRecording`` for a missing or non-MCAP file."""
    _, Canvas = _mpl()
    out = pathlib.Path(out_dir) if out_dir is not None else default_out_dir(path)
    report = PlotReport(out)
    with open_reader(path) as reader:
        if not reader.complete:
            report.notes.append(f"plotting what is there: {reader.note}")
        figs, run = figures(reader, Options(dpi, width_in), only)
        out.mkdir(parents=True, exist_ok=True)
        for name, fig in figs.items():
            if isinstance(fig, str):
                report.skipped[name] = fig
                continue
            dest = out / f"{name}.png"
            Canvas(fig).print_png(str(dest))
            report.written[name] = dest
            w, h = fig.get_size_inches() * fig.dpi
            report.sizes[name] = (int(round(w)), int(round(h)))
        report.notes += run.notes
        if reader.file.corrupt_at is not None:            # met while plotting: the figures end there
            report.notes.append(f"plotted what is there: {reader.note}")
    return report


def arguments(ap) -> None:
    ap.description = ("A recording as PNG figures in the manner of the thesis's Fig. 52-53: tracking, modes, DFCU "
                      "states, pressures, flows, powers, fault timeline.")
    ap.add_argument("path", help="the recording (run.mcap; a killed run's file is plotted up to its last chunk)")
    ap.add_argument("--out", help="directory for the PNG files (default: RUN_plots next to the recording)")
    ap.add_argument("--dpi", type=int, default=DPI, help=f"resolution (default {DPI})")
    ap.add_argument("--width", type=float, default=WIDTH_IN, help=f"figure width [in] (default {WIDTH_IN:g})")
    ap.add_argument("--only", help="comma-separated figures: " + ", ".join(FIGURES))


def command(a) -> int:
    """``hil plot RUN.mcap [--out DIR] [--dpi N] [--width IN] [--only NAMES]``."""
    only = [s.strip() for s in a.only.split(",")] if a.only else None
    try:
        report = plot(a.path, a.out, dpi=a.dpi, width_in=a.width, only=only)
    except UnreadableRecording as e:
        print(f"hil plot: {e}", file=sys.stderr)
        return 2
    except ImportError as e:
        print(f"hil plot: {e}", file=sys.stderr)
        return 2
    for n in report.notes:
        print(f"note: {n}")
    for name, p in report.written.items():
        w, h = report.sizes[name]
        print(f"wrote {p} ({w}x{h} px)")
    for name, why in report.skipped.items():
        print(f"skipped {name}: {why}")
    if not report.written:
        print("hil plot: nothing to plot in this recording", file=sys.stderr)
        return 1
    return 0

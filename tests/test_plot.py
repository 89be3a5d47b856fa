"""``hil plot`` and ``hil inspect`` (recordings/plot.py, recordings/inspect.py) on recordings with known content.

A synthetic recording written with the standard channels (known modes, DFCU states, powers, fault times)
lets the figures' content be checked exactly; a short real lockstep run checks them on what the bench
writes; a copy cut at half its size checks that a killed run's file still plots and inspects.
"""

import math
import struct

import numpy as np
import pytest

from hil import cli
from recordings import Reader, Recorder
from recordings import channels as C
from recordings import inspect as I
from recordings import plot as P

N = 500                     # 0.5 s at 1 kHz
T_END = (N - 1) * 1e-3
FAULT = ("valve_stuck_closed", "lift.PA.5", 0.1, 0.3)
OPEN_FAULT = ("sensor_drift", "pressure.lift.A", 0.45)
WATCHDOG_S = 0.4
SCENARIO = b'[system]\nvalves = "dvs"\nsupply = "independent"\ncontroller = "mbc_orig"\n'
MBC_EVERY = 20


def _ns(t: float) -> int:
    return int(round(t * 1e9))


def _write_synthetic(path, scenario=SCENARIO, with_plant=True):
    """0.5 s of every channel the plots use, in time order, with known values (module docstring)."""
    with Recorder(path, epoch="sim", chunk_size=8 * 1024, background_flush=False) as rec:
        if scenario is not None:
            rec.attach("scenario.toml", scenario, "application/toml", log_time_ns=0)
        else:
            rec.metadata("scenario", {"controller": "proportional", "supply": "common"})
        hs = C.declare(rec, [C.LOOP, C.PLANT_TRUTH, C.CONTROLLER_MBC, C.CONTROLLER_DHPMS, C.EVENTS, C.SUMMARY])
        rec.event("run_start", 0, log_time_ns=0, source="plant")
        for k in range(N):
            t = k * 1e-3
            ns = _ns(t)
            if ns == _ns(FAULT[2]):
                rec.event("fault_start", ns, log_time_ns=ns, fault=FAULT[0], target=FAULT[1], index=0, source="plant")
            if ns == _ns(FAULT[3]):
                rec.event("fault_end", ns, log_time_ns=ns, fault=FAULT[0], target=FAULT[1], index=0, source="plant")
            if ns == _ns(WATCHDOG_S):
                rec.event("watchdog_trip", ns, log_time_ns=ns, source="plant", message="no heartbeat")
            if ns == _ns(OPEN_FAULT[2]):
                rec.event("fault_start", ns, log_time_ns=ns, fault=OPEN_FAULT[0], target=OPEN_FAULT[1], index=1)
            lp = hs[C.LOOP].new_record()
            lp["x_ref"] = [0.5 + 0.1 * t, 0.3]
            lp["x"] = [0.498 + 0.1 * t, 0.299]
            lp["v"] = lp["v_cst"] = [0.1, 0.0]
            lp["pA"], lp["pB"] = [2e6, 1e6], [1e6, 0.5e6]
            lp["p_line"] = lp["p_ref"] = [5e6, 4e6]
            lp["q_line"] = [1e-4, 0.0]
            lp["mode_t"] = [3 if t >= 0.2 else 0, 2]
            lp["mode_a"] = [3 if t >= 0.21 else 0, 2]
            lp["moving"] = 1.0
            rec.write(hs[C.LOOP], ns, lp, log_time_ns=ns)
            if with_plant:
                tr = hs[C.PLANT_TRUTH].new_record()
                tr["t"], tr["torque"], tr["omega"] = t, 10.0, 100.0            # P_PM = 1 kW
                tr["p_line"], tr["q_line"] = [5e6, 4e6], [1e-4, 0.0]            # P_IN line A = 0.5 kW
                tr["p_cyl"] = [2e6, 1e6, 1e6, 0.5e6]
                tr["v_cyl"] = [0.1, 0.0]
                tr["E_PM"] = 1000.0 * t
                tr["E_IN"] = [500.0 * t, 0.0]
                rec.write(hs[C.PLANT_TRUTH], ns, tr, log_time_ns=ns)
            if k % MBC_EVERY == 0:
                mb = hs[C.CONTROLLER_MBC].new_record()
                mb["t"] = t
                mb["dfcu_state"] = [5, 0, 0, 3 + k // MBC_EVERY, 0, 9, 12, 0]
                mb["p_est"] = [2e6, 1e6, 1e6, 0.5e6]
                mb["q_est"] = [1e-4, 0.0]
                rec.write(hs[C.CONTROLLER_MBC], ns, mb, log_time_ns=ns)
            if k % 10 == 0:
                dh = hs[C.CONTROLLER_DHPMS].new_record()
                dh["t"], dh["q_est"], dh["p_ref"] = t, [1e-4, 0.0], [5e6, 4e6]
                rec.write(hs[C.CONTROLLER_DHPMS], ns, dh, log_time_ns=ns)
        end = _ns(T_END)
        rec.event("run_end", end, log_time_ns=end, source="plant")
        rec.write(hs[C.SUMMARY], end, {"energy_kJ": {"E_PM": 0.499, "E_IN": 0.2495, "E_OUT": 0.01},
                                       "tracking": {"lift_rms_mm": 2.0, "lift_max_mm": 2.0, "tilt_rms_mm": 1.0,
                                                    "tilt_max_mm": 1.0},
                                       "safety": {"watchdog_trips": 1}}, log_time_ns=end)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    path = tmp_path_factory.mktemp("plot") / "run.mcap"
    _write_synthetic(path)
    return path


@pytest.fixture(scope="module")
def synthetic_figures(synthetic):
    with I.open_reader(synthetic) as r:
        figs, run = P.figures(r)
        yield figs, run


@pytest.fixture(scope="module")
def lockstep_run(tmp_path_factory):
    from hil.lockstep import ClosedLoop, RunSpec, write_recording

    path = tmp_path_factory.mktemp("loop") / "run.mcap"
    write_recording(ClosedLoop(RunSpec(duration_s=1.0)).run(), path)
    return path


def png_size(path) -> tuple[int, int]:
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n" and head[12:16] == b"IHDR", f"{path} is not a PNG"
    return struct.unpack(">II", head[16:24])


def test_every_figure_of_a_full_recording_is_built(synthetic_figures):
    figs, _ = synthetic_figures
    assert list(figs) == list(P.FIGURES)
    skipped = {k: f for k, f in figs.items() if isinstance(f, str)}
    assert list(skipped) == ["8_controller"], skipped          # the thesis's controllers have no channels of their own


def test_timeline_bars_start_and_end_at_the_recorded_fault_times(synthetic_figures):
    figs, run = synthetic_figures
    ax = figs["7_timeline"].axes[0]
    bars = {p.get_gid(): p for p in ax.patches if p.get_gid()}
    closed = bars[f"bar:{FAULT[0]} {FAULT[1]}"]
    assert closed.get_x() == pytest.approx(FAULT[2], abs=1e-9)
    assert closed.get_x() + closed.get_width() == pytest.approx(FAULT[3], abs=1e-9)
    still_on = bars[f"bar:{OPEN_FAULT[0]} {OPEN_FAULT[1]} (no end recorded)"]
    assert still_on.get_x() == pytest.approx(OPEN_FAULT[2], abs=1e-9)
    assert still_on.get_x() + still_on.get_width() == pytest.approx(T_END, abs=1e-9)   # on till the end
    run_bar = bars["bar:run"]
    assert (run_bar.get_x(), run_bar.get_width()) == pytest.approx((0.0, T_END), abs=1e-9)
    marks = {ln.get_gid(): ln for ln in ax.lines if ln.get_gid()}
    assert list(marks["marks:watchdog_trip"].get_xdata()) == pytest.approx([WATCHDOG_S], abs=1e-9)
    assert "watchdog_trip (1)" in [t.get_text() for t in ax.get_yticklabels()]


def test_mode_plot_names_the_modes_by_the_runs_mbc_variant(synthetic_figures):
    figs, run = synthetic_figures
    assert run.variant.name == "MBC_Orig"
    lift, tilt = figs["2_modes"].axes
    assert [t.get_text() for t in lift.get_yticklabels()] == ["STOP", "PTe", "TPr", "PPe", "PPr"]
    assert lift.get_title() == "lift: PPe 0.3 s, STOP 0.2 s"
    assert "TPr 0.5 s" in tilt.get_title()
    target, actual = lift.lines[:2]
    assert set(np.asarray(target.get_ydata()).tolist()) == {0, 3}


def test_dfcu_figure_shows_the_recorded_states(synthetic_figures):
    figs, _ = synthetic_figures
    axes = figs["3_dfcu"].axes                       # 4 rows x 2 columns, row-major
    lift_pa, tilt_at, lift_bt = axes[0], axes[3], axes[6]
    assert set(np.asarray(lift_pa.lines[0].get_ydata()).tolist()) == {5}
    assert set(np.asarray(tilt_at.lines[0].get_ydata()).tolist()) == {9}
    assert list(lift_bt.lines[0].get_ydata()) == [3 + i for i in range(N // MBC_EVERY)]


def test_power_figure_integrates_the_recorded_powers_to_the_booked_energies(synthetic_figures):
    figs, _ = synthetic_figures
    energy_ax = figs["6_power"].axes[2]
    curves = {ln.get_label().split()[0] + (" booked" if "booked" in ln.get_label() else ""): ln
              for ln in energy_ax.lines}
    assert curves["E_PM"].get_ydata()[-1] == pytest.approx(1.0 * T_END)        # 1 kW over the run [kJ]
    assert curves["E_IN"].get_ydata()[-1] == pytest.approx(0.5 * T_END)
    assert curves["E_PM booked"].get_ydata()[-1] == pytest.approx(1.0 * T_END)
    from machine import params

    cyl = params.load()["cylinders"]["common"]
    aa = math.pi / 4 * cyl["bore_m"] ** 2
    ab = aa - math.pi / 4 * cyl["rod_m"] ** 2
    assert curves["E_OUT"].get_ydata()[-1] == pytest.approx((2e6 * aa - 1e6 * ab) * 0.1 * T_END * 1e-3)
    assert "E_PM 0.50 kJ" in energy_ax.get_title()


def test_pngs_are_written_with_the_stated_size(synthetic, tmp_path):
    rep = P.plot(synthetic, tmp_path / "figs", dpi=50, width_in=8.0)
    assert set(rep.written) == set(P.FIGURES) - {"8_controller"} and list(rep.skipped) == ["8_controller"]
    for name, path in rep.written.items():
        assert path == tmp_path / "figs" / f"{name}.png"
        assert png_size(path) == rep.sizes[name]
        assert rep.sizes[name][0] == 400
    assert rep.sizes["1_tracking"][1] == round((3 * P.ROW_IN + P.HEAD_IN) * 50)


def test_inspect_prints_the_channels_events_and_summary(synthetic, capsys):
    assert cli.main(["inspect", str(synthetic)]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith("  /")}
    assert rows["/loop"][1:4] == ["hil::Loop", "packed", str(N)]
    assert rows["/plant/truth"][3] == str(N)
    assert rows["/controller/mbc"][3] == str(N // MBC_EVERY)
    assert rows["/events"][3] == "6"
    assert rows["/loop"][4] == "1002.0"                   # 500 messages over 0.499 s
    assert "status      complete, indexed" in out
    assert "epoch       sim" in out
    assert "fault_start 2" in out and "watchdog_trip 1" in out
    assert f"fault {FAULT[0]} {FAULT[1]}: 0.100 s -> 0.300 s (0.200 s)" in out
    assert f"fault {OPEN_FAULT[0]} {OPEN_FAULT[1]}: 0.450 s -> (no end recorded)" in out
    assert "watchdog_trip at 0.400 s: no heartbeat" in out
    assert "E_PM 0.50  E_IN 0.25  E_OUT 0.01" in out
    assert "lift RMS 2.00 max 2.00" in out


def test_a_recording_cut_at_half_its_size_still_plots_and_inspects(synthetic, tmp_path, capsys):
    cut = tmp_path / "killed.mcap"
    data = synthetic.read_bytes()
    cut.write_bytes(data[:len(data) // 2])
    assert cli.main(["inspect", str(cut)]) == 0
    out = capsys.readouterr().out
    assert "TRUNCATED" in out and "summary     none recorded" in out
    assert f"fault {FAULT[0]} {FAULT[1]}: 0.100 s" in out
    assert cli.main(["plot", str(cut), "--out", str(tmp_path / "figs"), "--only", "tracking,timeline,power"]) == 0
    out = capsys.readouterr().out
    assert "note: plotting what is there: truncated recording" in out
    for name in ("1_tracking", "6_power", "7_timeline"):
        assert png_size(tmp_path / "figs" / f"{name}.png")[0] == 1200


def test_a_recording_with_a_damaged_chunk_plots_up_to_it(lockstep_run, tmp_path, capsys):
    from mcap.reader import make_reader

    from recordings.mcap_file import recover

    src = tmp_path / "chunked.mcap"
    recover(lockstep_run, src, chunk_size=16 * 1024)            # the same run in many small chunks
    with open(src, "rb") as fh:
        chunks = sorted(make_reader(fh).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    data = bytearray(src.read_bytes())
    bad = chunks[len(chunks) // 2].chunk_start_offset
    for i in range(bad + 100, bad + 164):                      # inside the chunk's compressed data
        data[i] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    assert cli.main(["plot", str(damaged), "--out", str(tmp_path / "figs"), "--only", "tracking"]) == 0
    out = capsys.readouterr().out
    assert f"note: plotted what is there: damaged chunk at byte {bad}" in out
    assert f"read up to it ({len(chunks) // 2} of {len(chunks)} chunks)" in out
    r = Reader(damaged)
    n = len(r.to_arrays("/loop")["_log_time_ns"])
    assert r.truncated and 0 < n < len(Reader(src).to_arrays("/loop")["_log_time_ns"])


def test_missing_data_is_skipped_with_a_note(tmp_path):
    path = tmp_path / "prop.mcap"
    _write_synthetic(path, scenario=None, with_plant=False)
    with I.open_reader(path) as r:
        figs, run = P.figures(r)
    assert run.controller == "proportional" and run.common
    assert "chooses no DVS modes" in figs["2_modes"]
    assert "no DFCUs" in figs["3_dfcu"]
    power = figs["6_power"]
    assert "no shaft torque recorded" in power.axes[0].get_title()
    assert [ln.get_label() for ln in power.axes[0].lines] == ["P_IN", "P_OUT"]
    assert not isinstance(figs["1_tracking"], str) and not isinstance(figs["7_timeline"], str)


@pytest.mark.parametrize("cmd", ["plot", "inspect"])
def test_a_missing_or_unreadable_file_exits_2_naming_it(cmd, tmp_path, capsys):
    missing = tmp_path / "nowhere.mcap"
    assert cli.main([cmd, str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(missing) in err[0]
    junk = tmp_path / "junk.mcap"
    junk.write_text("not a recording")
    assert cli.main([cmd, str(junk)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(junk) in err[0] and "not an MCAP file" in err[0]


def test_a_lockstep_run_plots_and_inspects(lockstep_run, tmp_path, capsys):
    rep = P.plot(lockstep_run, tmp_path / "figs")
    assert set(rep.written) == set(P.FIGURES) - {"3_dfcu", "8_controller"}
    assert "/controller/mbc" in rep.skipped["3_dfcu"]
    for name, path in rep.written.items():
        assert png_size(path) == rep.sizes[name]
    assert cli.main(["inspect", str(lockstep_run)]) == 0
    out = capsys.readouterr().out
    rows = {line.split()[0]: line.split() for line in out.splitlines() if line.startswith("  /")}
    assert rows["/loop"][3] == "1000" and rows["/summary"][3] == "1"
    assert "scenario    controller mbc_orig, supply independent" in out
    assert not math.isnan(float(rows["/loop"][4]))

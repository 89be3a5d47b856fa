"""``hil calibrate CALFILE``: fit open parameters so that the bench's campaign figures match measured ones.

Exit status: 0 fitted (and evaluated), 1 a run failed, 2 a bad calibration file or option, 130 interrupted.
"""

from __future__ import annotations

import shlex
import sys
from pathlib import Path

import numpy as np

from hil.calibrate import calfile, plot, report
from hil.calibrate import fit as fit_mod
from hil.campaign import executors, spec


def arguments(ap) -> None:
    ap.description = ("Fit open parameters (dotted machine/data keys, with bounds) by least squares so that a "
                      "campaign's figures match measured ones (the thesis's Table 7, or a CSV) on a fit set of "
                      "cases; report the fitted values with their standard errors, the residuals on the fit and "
                      "validation sets, and write a parameter overlay file (hil run --params FILE). Built-ins: "
                      + ", ".join(calfile.builtin_names()))
    ap.add_argument("calibration", help="a built-in name or a calibration TOML file")
    ap.add_argument("--out", help="directory of the runs (resumable) and calibration.md "
                    "(default runs/calibrate-<name>)")
    ap.add_argument("--write", metavar="FILE", help="the parameter overlay file (default OUT/params.toml)")
    ap.add_argument("-j", "--jobs", type=int, default=1, help="local worker processes per evaluation (default 1)")
    ap.add_argument("--no-fit", action="store_true", help="no fit: evaluate and report at the start values")
    ap.add_argument("--fidelity", metavar="FILE", help="also write the fidelity page (docs/results/fidelity.md): "
                    "errors per cell and set, the headline savings, the simulation study's")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress of the runs")


def _command_line(a) -> str:
    """The command that gives these figures (the run directory ``--out`` and ``-q`` change none of them)."""
    parts = ["hil", "calibrate", a.calibration] + \
        (["--write", a.write] if a.write else []) + (["-j", str(a.jobs)] if a.jobs != 1 else []) + \
        (["--no-fit"] if a.no_fit else []) + (["--fidelity", a.fidelity] if a.fidelity else [])
    return " ".join(shlex.quote(p) for p in parts)


def simulation_both(cal: calfile.Calibration, bench: fit_mod.Bench, values: dict, jobs: int, out: Path,
                    quiet: bool) -> float | None:
    """The 6.1.9 study's saving by both (MBC_Orig 2 pS against emulated proportional 1 pS, E_PM totals) on the
    calibration's simulation campaign, with the fitted values."""
    sim = cal.simulation
    if not sim:
        return None
    c = spec.load(sim["campaign"], bench.sets(values if sim.get("apply_fit", True) else {}), sim.get("only", []))
    rows = executors.run(c, out / "simulation", jobs, quiet=quiet)
    tot: dict[str, float] = {}
    for r in rows:
        if r["status"] == "ok":
            name = f"{r['controller']}_{'1pS' if r['supply'] == 'common' else '2pS'}"
            tot[name] = tot.get(name, 0.0) + r["E_PM_kJ"]
    a, b = tot.get("emulated_prop_1pS"), tot.get("mbc_orig_2pS")
    return 100 * (a - b) / a if a and b else None


def command(a) -> int:
    cal = calfile.load(a.calibration)
    if a.jobs < 1:
        raise calfile.CalibrationError(f"-j: must be >= 1, got {a.jobs}")
    out = Path(a.out) if a.out else Path("runs") / f"calibrate-{cal.name}"
    out.mkdir(parents=True, exist_ok=True)
    bench = fit_mod.Bench(cal, out, a.jobs, quiet=a.quiet)
    fit_cases, val_cases = sorted(cal.fit_cases()), sorted(cal.validation_cases())
    cmd = _command_line(a)
    try:
        fitter = fit_mod.Fitter(cal, bench)
        if a.no_fit:
            result = None
            values = {p.key: p.start for p in cal.parameters}
        else:
            result = fitter.run()
            values = {k: result.bounds[k][0 if v - result.bounds[k][0] < result.bounds[k][1] - v else 1]
                      if result.at_bound[k] else report.sig(v) for k, v in result.values.items()}
        theta = np.array([values[k] for k in fitter.keys])
        if fitter.rerun:
            final = bench.evaluate(values, fit_cases + val_cases, "fitted values, fit and validation sets").figures
            how = "runs at the fitted values"
        else:
            final = fitter.case_figures(theta, fit_cases + val_cases, "start values, fit and validation sets")
            how = ("runs at the start values, rescaled to the fitted values by the derivatives their loss accounts "
                   "book (hil.calibrate.linear: exact for these parameters)")
        sim = simulation_both(cal, bench, values, a.jobs, out, a.quiet) if a.fidelity else None
    except KeyboardInterrupt:
        print("\nhil calibrate: interrupted; finished runs are kept, run the same command to resume", file=sys.stderr)
        return 130
    overlay = Path(a.write) if a.write else out / "params.toml"
    report.write_overlay(overlay, cal, result, values, cmd)
    lines = [f"# Calibration {cal.source}: `{cmd}`", "", cal.description, "",
             (f"Campaign {cal.campaign}, measured {cal.measured_source}, figures {', '.join(cal.figures)} "
              f"({cal.bench}); the runs in {out / 'campaign'}. Overlay: {overlay}."), ""]
    lines += report.fit_markdown(cal, result, values)
    lines += ["", f"## Residuals at the fitted values ({how})"]
    lines += report.residual_markdown(cal, final, fit_cases, val_cases)
    text = "\n".join(lines) + "\n"
    (out / "calibration.md").write_text(text, encoding="utf-8")
    plot.parity_plot(out / "calibration.png", cal, final, fit_cases, val_cases, f"{cal.name}: bench against measured")
    print(text)
    if a.fidelity:
        write_fidelity(Path(a.fidelity), cmd, cal, result, values, final, fit_cases, val_cases, sim, how)
        print(f"wrote {a.fidelity}", file=sys.stderr)
    print(f"wrote {overlay} and {out / 'calibration.md'}", file=sys.stderr)
    return 0


def write_fidelity(path: Path, cmd: str, cal, result, values, figures, fit_cases, val_cases, sim, how) -> None:
    fe = report.errors(cal, figures, fit_cases)
    ve = report.errors(cal, figures, val_cases)
    lines = [f"# Bench fidelity against the thesis's measurements: `{cmd}`", "",
             f"{cal.description}; the bench's figures: {how}.", "",
             "| set | cases | " + " | ".join(f"{f} RMS error" for f in cal.shown) + " |",
             "|---|---|" + "---|" * len(cal.shown),
             f"| fit: {report._sel(cal.fit)} | {len(fit_cases)} | " + " | ".join(
                 f"{report.rms(fe, f):.1f} %" for f in cal.shown) + " |",
             f"| validation: {report._sel(cal.validate)} | {len(val_cases)} | " + " | ".join(
                 f"{report.rms(ve, f):.1f} %" for f in cal.shown) + " |"]
    image = plot.parity_plot(path.with_suffix(".png"), cal, figures, fit_cases, val_cases,
                             "bench against measured per case: fit set (circles), validation set (triangles)")
    lines += ["", f"![bench against measured per case, the ±5 % band]({image.name})"]
    lines += report.savings_markdown(cal, figures, sim)
    lines += ["", "## Fitted parameters", ""] + report.fit_markdown(cal, result, values)
    lines += ["", "## Per system: mean errors and the losses upstream of the valves"]
    lines += report.by_system(cal, figures, fit_cases + val_cases)
    lines += report.load_sensitivity_markdown(cal, figures, fit_cases + val_cases)
    lines += ["", "## Per cell"] + report.residual_markdown(cal, figures, fit_cases, val_cases)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")

"""hil calibrate on small problems whose answer is known: measured figures made by the bench itself at known
parameter values on short runs, which the fit must recover from other start values; the validation set never
moves the fit; bad calibration files are refused naming the field."""

import csv

import pytest

from hil.calibrate import calfile
from hil.calibrate.fit import Bench, Fitter
from hil.campaign import executors, spec
from machine import params

FRICTION = "dhpms.losses.friction_torque_Nm"
PRESSURE = "dhpms.losses.pressure_friction"
LEAK = "dhpms.losses.piston_leak_m3_s_Pa"
CASES = ("trajectory.direction", "load.mass_kg")


def _campaign(d, duration=3.0):
    f = d / "short.toml"
    f.write_text(f'scenario = "circle"\nrunner = "inprocess"\n[set]\n"run.duration_s" = {duration}\n'
                 '"trajectory.speed" = "fast"\n"system.controller" = "mbc_orig"\n'
                 '[matrix]\n"trajectory.direction" = ["cw", "ccw"]\n"load.mass_kg" = [0, 200]\n')
    return f


def _measure(d, camp, truth: dict, only=()):
    """The bench's own figures at the ``truth`` values, as a measured CSV of the campaign's cases."""
    c = spec.load(camp, [f"params.{k}={v!r}" for k, v in truth.items()], only)
    rows = executors.run(c, d / "truth", 1, quiet=True)
    path = d / "measured.csv"
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow([*CASES, "E_PM_kJ", "E_IN_kJ"])
        for r in rows:
            w.writerow([r["direction"], r["load_kg"], r["E_PM_kJ"], r["E_IN_kJ"]])
    return path


def _calfile(d, parameters: str, extra: str = "", validate: bool = True):
    f = d / "cal.toml"
    f.write_text('campaign = "short.toml"\nmeasured = "measured.csv"\nbench = "plant"\nfigures = ["E_PM", "E_IN"]\n'
                 f'cases = ["trajectory.direction", "load.mass_kg"]\n{extra}\n'
                 '[fit]\n"trajectory.direction" = ["cw"]\n'
                 + ('[validate]\n"trajectory.direction" = ["ccw"]\n' if validate else "") + parameters)
    return f


LINEAR_PARAMS = (f'[parameters."{FRICTION}"]\nbounds = [0.0, 3.0]\n'
                 f'[parameters."{PRESSURE}"]\nbounds = [0.001, 0.3]\n')


@pytest.fixture(scope="module")
def linear_problem(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal")
    camp = _campaign(d)
    _measure(d, camp, {FRICTION: 0.7, PRESSURE: 0.08})
    return d


def test_fit_recovers_the_linear_friction_coefficients_without_rerunning(linear_problem):
    d = linear_problem
    cal = calfile.load(_calfile(d, LINEAR_PARAMS))
    P = params.load()["dhpms"]["losses"]
    assert cal.parameters[0].start == P["friction_torque_Nm"] != 0.7      # the fit starts elsewhere
    bench = Bench(cal, d / "out", quiet=True)
    fit = Fitter(cal, bench).run()
    assert fit.values[FRICTION] == pytest.approx(0.7, rel=2e-3)
    assert fit.values[PRESSURE] == pytest.approx(0.08, rel=2e-3)
    assert fit.cost < 1e-6 < fit.cost_start
    assert bench.evaluations == 1            # the start runs only: the rest is rescaled from their loss accounts
    assert all(se < 0.05 * fit.values[k] for k, se in fit.stderr.items())


def test_rescaled_figures_equal_a_rerun_at_the_fitted_values(linear_problem):
    """The linear rescale against runs made at the values (the validation cases, never in the fit)."""
    d = linear_problem
    cal = calfile.load(_calfile(d, LINEAR_PARAMS))
    bench = Bench(cal, d / "out", quiet=True)
    fitter = Fitter(cal, bench)
    import numpy as np
    theta = np.array([0.7, 0.08])
    val = sorted(cal.validation_cases())
    rescaled = fitter.case_figures(theta, val)
    rerun = bench.evaluate({FRICTION: 0.7, PRESSURE: 0.08}, val).figures
    for c in val:
        assert rescaled[c]["E_PM"] == pytest.approx(rerun[c]["E_PM"], rel=1e-4)
        assert rescaled[c]["E_IN"] == pytest.approx(rerun[c]["E_IN"], rel=1e-9)


def test_validation_figures_never_move_the_fit(linear_problem):
    d = linear_problem
    fits = []
    for scale in (1.0, 1.5):
        with open(d / "measured.csv", newline="") as fh:
            rows = list(csv.DictReader(fh))
        for r in rows:
            if r["trajectory.direction"] == "ccw":
                r["E_PM_kJ"] = str(float(r["E_PM_kJ"]) * scale)
        m = d / f"measured_{scale}.csv"
        with open(m, "w", newline="") as fh:
            w = csv.DictWriter(fh, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        cal = calfile.load(_calfile(d, LINEAR_PARAMS).rename(d / f"cal_{scale}.toml"))
        cal.measured = calfile.csv_measured(m, CASES, cal.figures)
        fits.append(Fitter(cal, Bench(cal, d / "out", quiet=True)).run())
    assert fits[0].values == fits[1].values
    assert fits[0].cost == fits[1].cost


def test_fit_recovers_a_rerun_parameter_by_finite_differences(tmp_path):
    """The pistons' leakage changes the hydraulics: every value is a campaign evaluation."""
    camp = _campaign(tmp_path, duration=2.5)
    _measure(tmp_path, camp, {LEAK: 9e-13}, only=["trajectory.direction=cw", "load.mass_kg=200"])
    cal = calfile.load(_calfile(tmp_path, f'[parameters."{LEAK}"]\nbounds = [0.0, 2.0e-12]\nstep = 0.2\n',
                                extra="max_evaluations = 6", validate=False))
    cal.fit = {"trajectory.direction": ("cw",), "load.mass_kg": ("200",)}
    fit = Fitter(cal, Bench(cal, tmp_path / "out", quiet=True)).run()
    assert cal.parameters[0].start == pytest.approx(4.4e-13)
    assert fit.values[LEAK] == pytest.approx(9e-13, rel=0.05)


@pytest.mark.parametrize("body, match", [
    ('[parameters."dhpms.losses.friction_torqe_Nm"]\nbounds = [0.0, 1.0]\n', "did you mean 'friction_torque_Nm'"),
    ('[parameters."dhpms.shaft.speed_rpm"]\nbounds = [0.0, 5000.0]\n', r"leaves the parameter's range: .*0 \.\. 2000"),
    (f'[parameters."{FRICTION}"]\nbounds = [0.0, 1.0]\nstart = 2.0\n', r"start: must be a number within bounds"),
    (f'[parameters."{FRICTION}"]\nbonds = [0.0, 1.0]\n', "did you mean 'bounds'"),
    ('[parameters."dhpms.losses.enabled"]\nbounds = [0.0, 1.0]\n', "a fitted parameter is a number"),
])
def test_bad_parameters_are_refused_naming_the_field(tmp_path, body, match):
    _campaign(tmp_path)
    (tmp_path / "measured.csv").write_text("trajectory.direction,load.mass_kg,E_PM_kJ,E_IN_kJ\ncw,0,5,3\nccw,0,5,3\n")
    with pytest.raises(calfile.CalibrationError, match=match):
        calfile.load(_calfile(tmp_path, body))


def test_fit_and_validation_sets_must_not_share_cases(tmp_path):
    _campaign(tmp_path)
    (tmp_path / "measured.csv").write_text("trajectory.direction,load.mass_kg,E_PM_kJ,E_IN_kJ\ncw,0,5,3\nccw,0,5,3\n")
    f = tmp_path / "cal.toml"
    f.write_text('campaign = "short.toml"\nmeasured = "measured.csv"\ncases = ["trajectory.direction", '
                 '"load.mass_kg"]\n[fit]\n"load.mass_kg" = [0]\n[validate]\n"trajectory.direction" = ["ccw"]\n'
                 f'[parameters."{FRICTION}"]\nbounds = [0.0, 3.0]\n')
    with pytest.raises(calfile.CalibrationError, match="validation cases must stay out of the fit"):
        calfile.load(f)


def test_builtin_thesis_calibration_reads_table7():
    cal = calfile.load("thesis")
    assert len(cal.fit_cases()) == len(cal.validation_cases()) == 36
    fast_cw_0_dvs_1ps = ("fast", "cw", "0", "mbc_orig", "common")
    assert cal.measured[fast_cw_0_dvs_1ps]["E_PM"] == 14.03          # thesis Table 7


def test_command_writes_an_overlay_that_runs_apply(linear_problem, capsys):
    from hil import cli, scenario

    d = linear_problem
    cal = _calfile(d, LINEAR_PARAMS)
    overlay = d / "fitted.toml"
    assert cli.main(["calibrate", str(cal), "--out", str(d / "out"), "--write", str(overlay), "-q"]) == 0
    values = params.read_overlay(overlay)
    assert values[FRICTION] == pytest.approx(0.7, rel=5e-3) and values[PRESSURE] == pytest.approx(0.08, rel=5e-3)
    text = (d / "out" / "calibration.md").read_text()
    assert "### fit set" in text and "### validation set" in text and "standard error" in text
    s = scenario.load("circle", param_files=[overlay])
    assert params.load(s.params_overrides())["dhpms"]["losses"]["friction_torque_Nm"] == values[FRICTION]


def test_loss_figure_is_the_shaft_energy_not_delivered_to_the_lines():
    cal = calfile.load("thesis")
    assert cal.figures == ("E_LOSS",) and cal.shown == ("E_LOSS", "E_PM", "E_IN", "E_OUT")
    m = cal.measured[("slow", "ccw", "200", "proportional", "independent")]
    assert m["E_LOSS"] == pytest.approx(22.56 - 12.46)                  # thesis Table 7


def test_every_run_names_every_open_parameter_value(linear_problem):
    """A run's key is its resolved scenario: a value equal to the parameter file's is named all the same, so a
    run made before the file changed is not taken for one at the values."""
    cal = calfile.load(_calfile(linear_problem, LINEAR_PARAMS))
    file_value = params.load()["dhpms"]["losses"]["friction_torque_Nm"]
    sets = Bench(cal, linear_problem / "out", quiet=True).sets({FRICTION: file_value, PRESSURE: 0.08})
    assert f"params.{FRICTION}={file_value!r}" in sets and f"params.{PRESSURE}=0.08" in sets


def test_parity_plot_shows_every_case_of_both_sets_by_system(tmp_path):
    from matplotlib.image import imread

    from hil.calibrate import plot

    cal = calfile.load("thesis")
    fit, val = sorted(cal.fit_cases()), sorted(cal.validation_cases())
    figures = {c: {f: v * 1.1 for f, v in cal.measured[c].items()} for c in fit + val}    # the bench 10 % high
    assert plot.system_of(cal, ("fast", "cw", "0", "proportional", "common")) == "prop_1pS"
    assert {plot.system_of(cal, c) for c in fit} == {"prop_1pS", "prop_2pS", "dvs_1pS", "dvs_2pS"}
    png = plot.parity_plot(tmp_path / "p.png", cal, figures, fit, val, "test")
    img = imread(png)
    assert img.shape[1] > 2 * img.shape[0] and img.std() > 0.05      # three panels side by side, drawn on


def test_builtin_prop_calibration_fits_the_proportional_cells_cw_and_validates_ccw():
    cal = calfile.load("thesis-prop")
    fit, val = cal.fit_cases(), cal.validation_cases()
    assert len(fit) == len(val) == 18                  # 3 speeds x 3 loads x 1 pS / 2 pS, per direction
    ic, idir = cal.cases.index("system.controller"), cal.cases.index("trajectory.direction")
    assert {c[ic] for c in fit + val} == {"proportional"}
    assert {c[idir] for c in fit} == {"cw"} and {c[idir] for c in val} == {"ccw"}
    assert cal.figures == ("E_IN",)
    for p in cal.parameters:                           # every bound within the key's declared range
        lo, hi, what = params.range_of(p.key)
        assert what == "its declared range" and lo <= p.lo < p.hi <= hi
    bounds = {p.key: (p.lo, p.hi) for p in cal.parameters}
    # the LS margin's least value leaves the compensator its largest setting plus 0.8 MPa (hoses, DHPMS ripple)
    assert bounds["control.proportional.ls_margin_Pa"][0] >= bounds["proportional.compensator.dp_set_Pa"][1] + 0.8e6


def test_builtin_friction_calibration_fits_e_out_of_every_system_cw_and_validates_ccw():
    cal = calfile.load("thesis-friction")
    fit, val = cal.fit_cases(), cal.validation_cases()
    assert len(fit) == len(val) == 36                  # 3 speeds x 3 loads x 2 valve systems x 2 supplies
    idir = cal.cases.index("trajectory.direction")
    assert {c[idir] for c in fit} == {"cw"} and {c[idir] for c in val} == {"ccw"}
    assert cal.figures == ("E_OUT",) and "E_OUT" in cal.shown
    assert cal.measured[("fast", "cw", "200", "mbc_orig", "common")]["E_OUT"] == pytest.approx(2.07)   # Table 7
    keys = {p.key for p in cal.parameters}
    assert keys == {"cylinders.friction.Fc_N", "cylinders.friction.b_Ns_m", "cylinders.friction.load_coefficient"}
    for p in cal.parameters:
        lo, hi, what = params.range_of(p.key)
        assert what == "its declared range" and lo <= p.lo < p.hi <= hi


def test_load_sensitivity_is_the_mean_heavy_minus_light_difference_per_system():
    from hil.calibrate import report

    cases = [(s, d, m, "proportional", "common") for s in ("fast",) for d in ("cw", "ccw") for m in ("0", "200")]
    cases.append(("slow", "cw", "0", "proportional", "common"))          # no 200 kg partner: left out
    measured = {c: {"E_IN": e_in, "E_PM": e_pm} for c, e_in, e_pm in
                zip(cases, (10.0, 14.0, 12.0, 14.0, 11.0), (20.0, 26.0, 22.0, 26.0, 21.0))}
    bench = {c: {"E_IN": e_in, "E_PM": e_pm} for c, e_in, e_pm in
             zip(cases, (9.0, 15.0, 11.0, 15.0, 99.0), (18.0, 28.0, 20.0, 26.0, 99.0))}
    cal = calfile.Calibration("t", "t", "", "c", "m", measured, ("E_IN",), "measured", calfile.DEFAULT_CASES,
                              {}, {}, [])
    sens = report.load_sensitivity(cal, bench, cases)
    s = sens["prop_1pS"]
    assert s["loads"] == ("0", "200") and s["pairs"] == 2
    assert s["E_IN"] == pytest.approx(((15 - 9 + 15 - 11) / 2, (14 - 10 + 14 - 12) / 2))     # (5, 3)
    assert s["E_PM"] == pytest.approx(((28 - 18 + 26 - 20) / 2, (26 - 20 + 26 - 22) / 2))   # (8, 5)
    text = "\n".join(report.load_sensitivity_markdown(cal, bench, cases))
    assert "| prop_1pS | 2 | 5.00 / 3.00 | 1.67 | 8.00 / 5.00 | 1.60 |" in text

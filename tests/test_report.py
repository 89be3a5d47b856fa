"""Tables 7-10 (section 7.3): the report's derivation reproduces the thesis's own printed averages, and a
campaign's Table 7 report puts the bench next to the thesis."""

import pytest

from hil.campaign import report, spec
from machine import params

T = params.load()["thesis_results"]


def test_thesis_table7_gives_the_printed_averages_of_tables_8_to_10():
    r = report.reductions(T)
    h = T["headline"]
    assert r["average"]["metering"] == pytest.approx(h["independent_metering_pct"], abs=0.1)   # Table 8: 24.4
    assert r["average"]["supply"] == pytest.approx(h["independent_supply_pct"], abs=0.01)      # Table 9: 21.31
    assert r["average"]["both"] == pytest.approx(h["both_pct"], abs=0.01)                      # Table 10: 40.73
    # one case by hand: fast CW 0 kg, Table 8 first cell 33.8 % = (21.21 - 14.03) / 21.21
    assert r["metering"][("fast", "cw", "0")][0] == pytest.approx(100 * (21.21 - 14.03) / 21.21)


def test_thesis_ordering_holds_in_every_measured_case():
    for sp in report.SPEEDS:
        for d in report.DIRS:
            for ld in report.LOADS:
                assert report.ordering_ok(T[sp][d][ld]), (sp, d, ld)


def test_tables_put_bench_next_to_thesis():
    bench = {"fast": {"cw": {"0": {s: [10.0, 5.0, 1.0] for s in report.SYSTEMS}}}}
    text = report.tables_7_to_10(bench, T)
    assert "| fast CW | 0 kg | 10.00 / 21.21 |" in text
    assert "Table 10" in text


def test_a_table7_campaign_report_groups_its_runs_into_the_thesis_systems():
    c = spec.load("thesis-table7", only=["trajectory.speed=fast", "trajectory.direction=cw", "load.mass_kg=0"])
    e_pm = {("proportional", "common"): 20.0, ("proportional", "independent"): 16.0,
            ("mbc_orig", "common"): 15.0, ("mbc_orig", "independent"): 12.0}
    rows = [{"name": name, "status": "ok", "failure": "", "speed": "fast", "direction": "cw", "load_kg": 0.0,
             "controller": ctl, "supply": sup, "E_PM_measured_kJ": pm, "E_IN_measured_kJ": pm / 2,
             "E_OUT_measured_kJ": 1.0}
            for name, ((ctl, sup), pm) in zip("abcd", e_pm.items())]
    text = report.report_markdown(c, rows)
    assert "holds in 1 of 1 cases" in text
    assert "| fast CW | 0 kg | 20.00 / 21.21 | 16.00 / " in text and "| yes |" in text
    # Table 8, independent metering: (20 - 15) / 20 on the common line, (16 - 12) / 16 on two
    assert "| fast CW | 0 kg | 25.0 / 33.9, 25.0 / 26.0 |" in text

"""Tables 7-10 (section 7.3): the report's derivation reproduces the thesis's own printed averages."""

import pytest

from machine import params
from hil import report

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


def test_markdown_puts_bench_next_to_thesis():
    bench = {"fast": {"cw": {"0": {s: [10.0, 5.0, 1.0] for s in report.SYSTEMS}}}}
    text = report.markdown(bench, T)
    assert "| fast CW | 0 kg | 10.00 / 21.21 |" in text
    assert "Table 10" in text


def test_simulation_study_runs_its_systems_and_reports_totals():
    from hil.experiment import simulation_markdown, simulation_study

    table, results = simulation_study(loads=(0,), periods=(10,), systems=("emulated_prop_1pS", "mbc_orig_2pS"), jobs=1)
    assert set(table) == {"emulated_prop_1pS", "mbc_orig_2pS"} and len(results) == 2
    for r in results:
        assert r["case"]["dhpms_losses"] is False                     # 6.2: throttling-only DHPMS model
        assert r["energy"]["E_PM"] > r["energy"]["E_IN"] > 0.0
    text = simulation_markdown(table)
    assert "| emulated_prop_1pS | 1 |" in text and "0.0 %" in text

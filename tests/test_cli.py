"""The front door: the ``hil`` command's exit codes and output."""

import subprocess
import sys

from hil import cli


def test_no_command_prints_usage_and_exits_2(capsys):
    assert cli.main([]) == 2
    assert "hil loop" in capsys.readouterr().out


def test_unknown_command_names_the_commands(capsys):
    assert cli.main(["lop"]) == 2
    err = capsys.readouterr().err
    assert "unknown command 'lop'" in err and "loop" in err


def test_demo_runs_and_reports_the_energy_balance(capsys):
    assert cli.main(["demo", "--seconds", "1.5"]) == 0
    out = capsys.readouterr().out
    assert "energy balance residual" in out and "E_PM" in out


def test_loop_rejects_a_bad_choice_with_the_allowed_values():
    r = subprocess.run([sys.executable, "-m", "hil.cli", "loop", "--supply", "comon"], capture_output=True, text=True)
    assert r.returncode == 2
    assert "invalid choice: 'comon'" in r.stderr and "independent" in r.stderr and "Traceback" not in r.stderr

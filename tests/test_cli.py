"""The front door: the ``hil`` command's registry, exit codes and output; the one did-you-mean, the one
exit-2 parser and the one progress display every command uses."""

import io
import subprocess
import sys

import pytest

from hil import cli
from hil.progress import Progress
from machine.params import did_you_mean
from machine.usage import ArgumentParser


def test_no_command_prints_usage_and_exits_2(capsys):
    assert cli.main([]) == 2
    out = capsys.readouterr().out
    assert all(f"hil {name} " in out for name in cli.COMMANDS)


def test_unknown_command_names_the_commands(capsys):
    assert cli.main(["lop"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("hil: error: unknown command 'lop' (did you mean 'loop'?)")
    assert "loop" in err.split("commands: ")[1]


@pytest.mark.parametrize("name", list(cli.COMMANDS))
def test_every_command_has_its_usage(name, capsys):
    assert cli.main([name, "-h"]) == 0
    assert capsys.readouterr().out.startswith(f"usage: hil {name} ")


def test_a_bad_option_is_one_line_and_exit_2(capsys):
    assert cli.main(["run", "circle", "--bogus"]) == 2
    assert capsys.readouterr().err == "hil run: error: unrecognized arguments: --bogus\n"


def test_a_command_s_parameter_error_is_one_line_and_exit_2(capsys):
    assert cli.main(["run", "circle", "--set", "load.mass_kg=400"]) == 2
    assert capsys.readouterr().err == "hil run: error: --set load.mass_kg: must be a number in 0..300, got 400\n"


def test_demo_runs_and_reports_the_energy_balance(capsys):
    assert cli.main(["demo", "--seconds", "1.5"]) == 0
    out = capsys.readouterr().out
    assert "energy balance residual" in out and "E_PM" in out


def test_loop_rejects_a_bad_choice_with_the_allowed_values():
    r = subprocess.run([sys.executable, "-m", "hil.cli", "loop", "--supply", "comon"], capture_output=True, text=True)
    assert r.returncode == 2
    assert r.stderr.startswith("hil loop: error: argument --supply: invalid choice: 'comon'")
    assert r.stderr.count("\n") == 1 and "independent" in r.stderr


def test_did_you_mean_names_the_closest_only_when_close():
    assert did_you_mean("circel", ["circle", "steps"]) == " (did you mean 'circle'?)"
    assert did_you_mean(3, [1, 30]) == " (did you mean '30'?)"
    assert did_you_mean("xyz", ["circle", "steps"]) == ""


def test_the_parser_error_is_one_line_with_the_program(capsys):
    ap = ArgumentParser(prog="python -m x")
    ap.add_argument("--n", type=int)
    with pytest.raises(SystemExit) as exc:
        ap.parse_args(["--n", "two"])
    assert exc.value.code == 2
    assert capsys.readouterr().err == "python -m x: error: argument --n: invalid int value: 'two'\n"


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_off_a_terminal_is_a_line_per_step():
    out = io.StringIO()
    p = Progress(out, every=0.25)
    for i in range(11):
        p.show(i / 10, f"{i}/10")
    p.finish()
    assert out.getvalue().splitlines() == ["  0/10", "  3/10", "  5/10", "  8/10", "  10/10"]
    out = io.StringIO()
    p = Progress(out, every=0)
    p.show(0.5, "1/2", line="1/2: a ok")
    p.show(1.0, "2/2", line="2/2: b ok")
    assert out.getvalue() == "  1/2: a ok\n  2/2: b ok\n"


def test_progress_on_a_terminal_rewrites_its_line():
    out = _Tty()
    p = Progress(out)
    p.show(0.5, "half")
    p.show(1.0, "all")
    p.finish()
    assert out.getvalue() == (f"\r  [{'#' * 15}{'.' * 15}] half\x1b[K\r  [{'#' * 30}] all\x1b[K\n")


class _GoneReader(io.StringIO):
    def write(self, text):
        raise BrokenPipeError(32, "Broken pipe")


def test_progress_on_a_closed_pipe_or_stream_goes_quiet():
    p = Progress(_GoneReader(), every=0)
    p.show(0.5, "half")
    p.show(1.0, "all")
    p.finish()
    assert p.quiet
    closed = io.StringIO()
    closed.close()
    p = Progress(closed, every=0)
    p.show(0.5, "half")
    assert p.quiet and not p.tty


def test_quiet_progress_writes_nothing():
    out = _Tty()
    p = Progress(out, quiet=True)
    p.show(0.5, "half")
    p.finish()
    assert out.getvalue() == ""


def test_a_closed_stdout_ends_the_command_without_a_traceback():
    p = subprocess.Popen([sys.executable, "-m", "hil.cli", "faults"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    p.stdout.close()                        # the reader goes away before the command writes (hil faults | head)
    err = p.stderr.read()
    assert p.wait(timeout=60) == 1 and err == ""

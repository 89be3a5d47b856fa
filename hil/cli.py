"""The ``hil`` command: the bench's front door.

Every subcommand is registered once in ``COMMANDS``: its name, one line of help, a function that adds its
arguments to its parser and a function that runs it and returns the exit status. The command list, the
dispatch and each command's usage (``hil COMMAND -h``) come from there; a command's module is imported only
when it runs. A bad option or value, and a ``ParameterError`` a command raises, is one line
``hil COMMAND: error: ...`` and exit status 2 (``machine.params.ArgumentParser``); a closed stdout (``| head``)
ends the command with status 1 and no traceback.
"""

from __future__ import annotations

import importlib
import json
import os
import pathlib
import sys
import time
from dataclasses import dataclass
from typing import Callable

from hil.progress import Progress
from machine.params import ParameterError, did_you_mean
from machine.usage import ArgumentParser


@dataclass(frozen=True)
class Command:
    """One ``hil`` subcommand."""

    name: str
    help: str
    arguments: Callable[[ArgumentParser], None]
    run: Callable[[object], int]


def _in(module: str) -> tuple[Callable, Callable]:
    """The ``arguments(ap)`` and ``command(args)`` of ``module``, imported when the command is used: each
    command's module loads numba, Zenoh or matplotlib (0.6-0.8 s to import, against 0.04 s for this one), so a
    command pays only for its own; the commands below import inside their functions for the same reason."""
    def arguments(ap):
        importlib.import_module(module).arguments(ap)

    def run(a):
        return importlib.import_module(module).command(a)
    return arguments, run


def _none(ap) -> None:
    """A command without options."""


def _scenarios(a) -> int:
    from hil import scenario

    rows = scenario.list_builtin()
    w = max(len(n) for n, _ in rows)
    for name, text in rows:
        print(f"{name:<{w}}  {text}")
    return 0


def _faults(a) -> int:
    from machine import faults

    print(faults.describe_kinds())
    return 0


def _params(a) -> int:
    from machine import params

    for name in params.files():
        print(name)
    return 0


def _controllers(a) -> int:
    from controllers import registry
    from controllers.base import ControllerError

    rows = []
    for name, e in registry.installed().items():
        try:
            try:
                params = e.params({})
            except ControllerError:             # required parameters: the valves of the schema's defaults
                params = {}
            valves = e.valves(params)
        except ControllerError as exc:
            valves = f"cannot load: {exc}"
        rows.append((name, e.target, f"{e.distribution} {e.version}".strip() or "-", valves))
    rows.append(("fmu:PATH", registry.FMU_TARGET, "(an FMU file)", "from its port map"))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for r in rows:
        print("  ".join(f"{c:<{w}}" for c, w in zip(r, widths)) + f"  {r[3]}")
    return 0


def _loop_arguments(ap) -> None:
    from controllers.trajectory import DIRECTIONS, SPEEDS

    ap.description = ("Closed-loop circle (thesis 7.3) in one process: plant + board + in-memory drivers + "
                      "the controller under test, lockstep.")
    ap.add_argument("--controller", default="mbc_orig",
                    help="a name of hil controllers, package.module:Name or fmu:PATH (default mbc_orig)")
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a parameter of the controller (its [controller] table in a scenario)")
    ap.add_argument("--supply", choices=("independent", "common"), default="independent")
    ap.add_argument("--load", type=float, default=100.0, help="tip load [kg], 0-300 (default 100)")
    ap.add_argument("--speed", choices=SPEEDS, default="medium")
    ap.add_argument("--direction", choices=DIRECTIONS, default="cw")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="directory for run.mcap (all loop signals) and summary.json")


def _controller_params(entry, texts) -> dict:
    """``--param NAME=VALUE`` strings as the controller's checked parameters (a value as in TOML)."""
    from controllers.base import ControllerError
    from hil.scenario import _parse_value

    given = {}
    for text in texts:
        name, eq, value = text.partition("=")
        if not eq or not name.strip():
            raise ParameterError(f"--param {text!r}: expected NAME=VALUE, e.g. kp=2.0")
        given[name.strip()] = _parse_value(value.strip())
    try:
        return entry.params(given, prefix="--param ")
    except ControllerError as e:
        raise ParameterError(str(e)) from None


def _loop(a) -> int:
    from controllers import registry
    from controllers.base import ControllerError
    from hil.lockstep import ClosedLoop, RunSpec, summary, write_recording

    try:
        entry = registry.resolve(a.controller)
        entry.load()
    except ControllerError as e:
        raise ParameterError(f"--controller: {e}") from None
    spec = RunSpec(controller=a.controller, controller_params=_controller_params(entry, a.param), supply=a.supply,
                   load_kg=a.load, speed=a.speed, direction=a.direction, seed=a.seed)
    t0 = time.perf_counter()
    loop = ClosedLoop(spec, sensors=bool(a.out))
    print(f"closed loop: {registry.describe(loop.identity)}, {a.supply} supply, {a.load:.0f} kg, {a.speed} "
          f"{a.direction.upper()} circle ({loop.duration:.1f} s)", flush=True)
    display = Progress(sys.stdout)
    r = loop.run(progress=lambda t, total: display.show(t / total, f"{t:5.1f}/{total:.1f} s"))
    display.finish()
    print(f"  done: {r.t[-1] + 1e-3:.1f} s simulated in {r.wall_s:.1f} s wall "
          f"({(r.t[-1] + 1e-3) / r.wall_s:.1f}x real time; set-up {time.perf_counter() - t0 - r.wall_s:.1f} s)")
    e, m, tr = r.energy, r.energy_measured, r.tracking()
    print(f"energy [kJ]     plant truth: E_PM {e['E_PM'] / 1e3:6.2f}  E_IN {e['E_IN'] / 1e3:6.2f}  "
          f"E_OUT {e['E_OUT'] / 1e3:5.2f}")
    print(f"             from sensors: E_PM {m['E_PM'] / 1e3:6.2f}  E_IN {m['E_IN'] / 1e3:6.2f}  "
          f"E_OUT {m['E_OUT'] / 1e3:5.2f}")
    top = sorted(r.losses.items(), key=lambda kv: -kv[1])[:5]
    print("largest losses [kJ]: " + ", ".join(f"{k} {v / 1e3:.2f}" for k, v in top))
    print(f"tracking [mm]: lift RMS {tr['lift_rms_mm']:.2f} max {tr['lift_max_mm']:.2f}, "
          f"tilt RMS {tr['tilt_rms_mm']:.2f} max {tr['tilt_max_mm']:.2f}")
    if a.out:
        out = pathlib.Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        write_recording(r, out / "run.mcap")
        (out / "summary.json").write_text(json.dumps(summary(r), indent=1))
        print(f"wrote {out / 'run.mcap'} and {out / 'summary.json'}")
    return 0


COMMANDS = {c.name: c for c in (
    Command("run", "run a scenario on the bench: plant, controllers, recorder as processes over Zenoh CAN",
            *_in("hil.run.supervisor")),
    Command("scenarios", "the built-in scenarios", _none, _scenarios),
    Command("faults", "the fault kinds a scenario can inject, with their parameters", _none, _faults),
    Command("rerun", "the controllers open loop on a lockstep recording's sensor frames: where their outputs "
            "differ", *_in("hil.rerun")),
    Command("replay", "a recording back on Zenoh and the CAN bus, paced, with pause/step/seek",
            *_in("hil.replay")),
    Command("campaign", "a matrix of runs in parallel (local or Dask), e.g. the thesis's Table 7: results.csv "
            "and report.md", *_in("hil.campaign.cli")),
    Command("calibrate", "fit open parameters (with bounds) to measured figures over campaign runs, e.g. the "
            "DHPMS losses to Table 7: fitted values, residuals, a parameter overlay file", *_in("hil.calibrate.cli")),
    Command("plot", "figures of a recording (thesis Fig. 52-53: tracking, modes, DFCUs, pressures, flows, "
            "powers)", *_in("recordings.plot")),
    Command("report", "one self-contained HTML page of a run: summary, checks and verdict, faults, events, "
            "figures", *_in("hil.report")),
    Command("inspect", "what a recording holds: channels, counts, events, faults, summary",
            *_in("recordings.inspect")),
    Command("loop", "closed loop in one process: a circle with any controller, energy and tracking",
            _loop_arguments, _loop),
    Command("controllers", "the controllers installed (entry points dh_hil.controllers): name, where from, "
            "which valves", _none, _controllers),
    Command("demo", "plant demonstration: DHPMS pumping, a fixed DVS valve schedule, energy accounts",
            *_in("hil.demo")),
    Command("params", "the parameter files", _none, _params),
)}


def usage() -> str:
    """The command list of ``hil`` and ``hil -h``."""
    w = max(len(n) for n in COMMANDS)
    return "\n".join(["usage: hil COMMAND [OPTIONS]   (hil COMMAND -h: its options)", ""]
                     + [f"    hil {c.name:<{w}}  {c.help}" for c in COMMANDS.values()])


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    try:
        if name not in COMMANDS:
            ArgumentParser(prog="hil").error(f"unknown command {name!r}{did_you_mean(name, COMMANDS)}; commands: "
                                             f"{', '.join(COMMANDS)}")
        cmd = COMMANDS[name]
        ap = ArgumentParser(prog=f"hil {name}", description=cmd.help)
        cmd.arguments(ap)
        a = ap.parse_args(rest)
        try:
            return cmd.run(a)
        except ParameterError as exc:
            ap.error(str(exc))
        except BrokenPipeError:     # the reader of stdout went away (hil ... | head): end without a traceback
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
            return 1
    except SystemExit as exc:       # -h (0), or the one line of a bad option or value (2)
        return 0 if exc.code is None else exc.code


if __name__ == "__main__":
    raise SystemExit(main())

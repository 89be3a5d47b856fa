"""The ``hil`` command: the bench's front door.

    hil run         run a scenario on the bench: plant, controllers, recorder as processes over Zenoh CAN
    hil scenarios   the built-in scenarios
    hil faults      the fault kinds a scenario can inject, with their parameters
    hil rerun       the controllers open loop on a lockstep recording's sensor frames: where their outputs differ
    hil replay      a recording back on Zenoh and the CAN bus, paced, with pause/step/seek
    hil campaign    a matrix of runs in parallel (local or Dask): results.csv and report.md
    hil plot        figures of a recording (thesis Fig. 52-53: tracking, modes, DFCUs, pressures, flows, powers)
    hil inspect     what a recording holds: channels, counts, events, faults, summary
    hil loop        closed loop in one process: a circle with the thesis's controllers, energy and tracking
    hil demo        plant demonstration: DHPMS pumping, a fixed DVS valve schedule, energy accounts
    hil experiment  the thesis's Table 7 matrix on the bench, with Tables 7-10 next to the thesis
    hil params      the parameter files
"""

from __future__ import annotations

import argparse
import sys
import time

from machine.params import ParameterError

COMMANDS = {"run": "run a scenario on the bench (separate processes over the virtual CAN bus)",
            "scenarios": "list the built-in scenarios",
            "faults": "list the fault kinds and their parameters",
            "rerun": "rerun the controllers on a lockstep recording (open loop); report where outputs differ",
            "replay": "republish a recording on Zenoh and the CAN bus",
            "campaign": "run a matrix of scenarios; results.csv and report.md",
            "plot": "PNG figures of a recording",
            "inspect": "channels, counts, events and summary of a recording",
            "loop": "closed-loop circle with the thesis's controllers (in one process)",
            "demo": "plant demonstration: DHPMS pumping, fixed DVS valve schedule, energies",
            "experiment": "the thesis's Table 7 matrix; Tables 7-10 next to the thesis's numbers",
            "params": "list the parameter files"}


def loop_main(argv) -> int:
    from controllers.trajectory import DIRECTIONS, SPEEDS
    from hil.lockstep import CONTROLLERS, ClosedLoop, RunSpec

    ap = argparse.ArgumentParser(prog="hil loop", description="Closed-loop circle (thesis 7.3) in one process: "
                                 "plant + board + in-memory drivers + controllers, lockstep.")
    ap.add_argument("--controller", choices=tuple(CONTROLLERS), default="mbc_orig")
    ap.add_argument("--supply", choices=("independent", "common"), default="independent")
    ap.add_argument("--load", type=float, default=100.0, help="tip load [kg], 0-300 (default 100)")
    ap.add_argument("--speed", choices=SPEEDS, default="medium")
    ap.add_argument("--direction", choices=DIRECTIONS, default="cw")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="directory for run.mcap (all loop signals) and summary.json")
    a = ap.parse_args(argv)
    spec = RunSpec(controller=a.controller, supply=a.supply, load_kg=a.load, speed=a.speed,
                   direction=a.direction, seed=a.seed)
    t0 = time.perf_counter()
    loop = ClosedLoop(spec)
    print(f"closed loop: {a.controller}, {a.supply} supply, {a.load:.0f} kg, {a.speed} {a.direction.upper()} "
          f"circle ({loop.duration:.1f} s)", flush=True)

    def progress(t, total):
        bar = int(30 * t / total)
        print(f"\r  [{'#' * bar}{'.' * (30 - bar)}] {t:5.1f}/{total:.1f} s", end="", flush=True)

    r = loop.run(progress=progress)
    print(f"\r  done: {r.t[-1] + 1e-3:.1f} s simulated in {r.wall_s:.1f} s wall "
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
        import json
        import pathlib

        from hil.lockstep import summary, write_recording
        out = pathlib.Path(a.out)
        out.mkdir(parents=True, exist_ok=True)
        write_recording(r, out / "run.mcap")
        (out / "summary.json").write_text(json.dumps(summary(r), indent=1))
        print(f"wrote {out / 'run.mcap'} and {out / 'summary.json'}")
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        print(__doc__.strip())
        if argv and argv[0] not in ("-h", "--help"):
            print(f"\nhil: unknown command {argv[0]!r}; commands: {', '.join(COMMANDS)}", file=sys.stderr)
            return 2
        return 0 if argv else 2
    cmd, rest = argv[0], argv[1:]
    try:
        if cmd == "run":
            from hil.run import supervisor
            return supervisor.main(rest)
        if cmd == "scenarios":
            from hil import scenario
            rows = scenario.list_builtin()
            w = max(len(n) for n, _ in rows)
            for name, text in rows:
                print(f"{name:<{w}}  {text}")
            return 0
        if cmd == "faults":
            from machine import faults
            print(faults.describe_kinds())
            return 0
        if cmd == "rerun":
            from hil import rerun
            return rerun.main(rest)
        if cmd == "replay":
            from hil import replay
            return replay.main(rest)
        if cmd == "campaign":
            from hil import campaign
            return campaign.main(rest)
        if cmd == "plot":
            from recordings import plot
            return plot.main(rest)
        if cmd == "inspect":
            from recordings import inspect
            return inspect.main(rest)
        if cmd == "loop":
            return loop_main(rest)
        if cmd == "demo":
            from hil import demo
            return demo.main(rest)
        if cmd == "experiment":
            from hil import experiment
            return experiment.main(rest)
        if cmd == "params":
            from machine import params
            for name in params.files():
                print(name)
            return 0
    except ParameterError as exc:
        print(f"hil: {exc}", file=sys.stderr)
        return 2
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

"""A controller as an FMU (controllers.fmu): a small FMU built here from C sources (tests/fmu/), FMI 2.0 and 3.0,
run on the bench in process as the controller under test, and its port map checked against its model
description."""

import re
import subprocess
import zipfile
from dataclasses import dataclass
from pathlib import Path

import fmpy
import numpy as np
import pytest

from controllers.fmu import FmuController
from drivers.base import BoardIO
from drivers.memory import MemoryLink
from hil.lockstep import RunSpec, build_plant
from hil.meter import LOOP_SLICES, Meter
from hil.stack import trajectory_of
from machine import params
from machine.params import ParameterError
from plant_rt.board import MockIOBoard
from plant_rt.sensors import SensorBoard

P = params.load()
SOURCES = Path(__file__).parent / "fmu"
TYPEDEF = re.compile(r"typedef\s+((?:const\s+)?\w+\s*\*?)\s*(fmi[23]\w+)TYPE\s*\(([^;]*?)\)\s*;", re.DOTALL)
DEFINED = re.compile(r"^[\w ]+\*?\s*(fmi[23][A-Z]\w*)\s*\(", re.MULTILINE)
LIFT = {"inputs": {"x_lift": "encoder.lift", "x_ref_lift": "reference.lift"},
        "outputs": {"u_PA": "valve.lift.PA", "u_AT": "valve.lift.AT", "u_PB": "valve.lift.PB",
                    "u_BT": "valve.lift.BT", "p_ref": "supply.line.A"}}


def build_fmu(version: int, dest: Path) -> Path:
    """lift_position.c as an FMI ``version`` co-simulation FMU, compiled with gcc against fmpy's FMI headers;
    the FMI functions the source does not define become stubs that return an error."""
    headers = Path(fmpy.__file__).parent / "c-code"
    work = dest / f"fmi{version}"
    source = SOURCES / "lift_position.c"
    defined = set(DEFINED.findall(source.read_text()))
    stubs = [f'#include "fmi{version}Functions.h"']
    for ret, name, args in TYPEDEF.findall((headers / f"fmi{version}FunctionTypes.h").read_text()):
        if name not in defined:
            ret = ret.strip()
            body = ("" if ret == "void" else " return NULL;" if ret.endswith(("*", "Instance", "Component"))
                    else f" return fmi{version}Error;")
            stubs.append(f"{ret} {name}({args}) {{{body} }}")
    work.mkdir(parents=True)
    (work / "stubs.c").write_text("\n".join(stubs) + "\n")
    platform = fmpy.platform if version == 2 else fmpy.platform_tuple
    binary = Path("binaries", platform, "lift_position" + fmpy.sharedLibraryExtension)
    (work / binary).parent.mkdir(parents=True)
    subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-Wall", "-Werror", *(["-DFMI3"] if version == 3 else []),
                    f"-I{headers}", "-o", str(work / binary), str(source), str(work / "stubs.c"), "-lm"], check=True)
    fmu = dest / f"lift_position_fmi{version}.fmu"
    with zipfile.ZipFile(fmu, "w") as z:
        z.write(SOURCES / f"lift_position_fmi{version}.xml", "modelDescription.xml")
        z.write(work / binary, binary.as_posix())
    return fmu


@pytest.fixture(scope="module")
def fmus(tmp_path_factory):
    dest = tmp_path_factory.mktemp("fmu")
    return {v: build_fmu(v, dest) for v in (2, 3)}


@dataclass
class Context:
    """The bench's controller context, the fields an FMU controller uses."""

    io: object
    params: dict
    dt_s: float
    reference: object


class Bench:
    """The plant at the circle's start pose, its board and the drivers, the encoders referenced there."""

    def __init__(self, load_kg=100.0):
        spec = RunSpec(controller="mbc_orig", load_kg=load_kg)
        self.x0 = np.array(trajectory_of(spec, P)(0.0))
        self.plant = build_plant(spec, P, self.x0)
        self.board = MockIOBoard(self.plant, SensorBoard(P, 0))
        self.io = BoardIO(MemoryLink(self.board))
        for name, x in zip(("encoder.lift", "encoder.tilt"), self.x0):
            self.io.encoders.set_reference(name, float(x))
        self.dt = self.plant.io_period

    def controller(self, table, reference=None):
        reference = reference or (lambda t: (self.x0, np.zeros(2)))
        return FmuController(Context(self.io, table, self.dt, reference))

    def run(self, ctl, periods, meter=None, each=None):
        for k in range(periods):
            self.io.poll()
            ctl.period(k)
            if meter is not None:
                meter.period(k, ctl)
            if each is not None:
                each(k)
            self.board.step()
            self.board.commit()


@pytest.fixture(scope="module")
def bench():
    return Bench()


@pytest.mark.parametrize("version, step_mm", [(2, 10.0), (3, -10.0)])
def test_an_fmu_controller_moves_the_lift_to_its_reference_and_holds_the_tilt(fmus, version, step_mm):
    b = Bench()
    target = b.x0 + [step_mm * 1e-3, 0.0]
    ref = lambda t: (target if t >= 0.2 else b.x0, np.zeros(2))      # noqa: E731
    ctl = b.controller({"path": str(fmus[version]), **LIFT}, ref)
    assert [(p.var, p.a) for p in ctl.inputs] == [("x_lift", 1000.0), ("x_ref_lift", 1000.0)]   # mm
    assert ctl.outputs[-1].var == "p_ref" and ctl.outputs[-1].a == 1e-6                          # MPa
    meter = Meter(b.io, P, b.dt, (0.2, 2.0), lambda t: ref(t)[0])
    p_line = []
    b.run(ctl, 2000, meter, lambda k: p_line.append(b.io.pressures.read("line.A")) if k >= 1500 else None)
    x = b.io.encoders.positions()
    ctl.close()
    assert abs(x[0] - target[0]) < 1e-3                       # within the FMU's 0.5 mm deadband and the creep
    assert abs(x[1] - b.x0[1]) < 1.5e-3                       # the tilt's valves stay closed
    assert abs(np.mean(p_line) - 10e6) < 1e6                  # the DHPMS keeps line A at the FMU's 10 MPa
    assert ctl.counts() == {"fmu_steps": 2000}
    assert np.array_equal(meter.row[LOOP_SLICES["x_ref"]], target)


def test_a_slower_communication_step_changes_the_valve_commands_only_at_its_instants(fmus):
    b = Bench()
    target = b.x0 + [0.01, 0.0]
    ctl = b.controller({"path": str(fmus[2]), "step_s": 0.005, **LIFT}, lambda t: (target, np.zeros(2)))
    changes, last = [], b.io.valves.command

    def watch(k):
        nonlocal last
        if not np.array_equal(b.io.valves.command, last):
            changes.append(k)
            last = b.io.valves.command

    b.run(ctl, 300, each=watch)
    ctl.close()
    assert changes and all(k % 5 == 0 for k in changes)
    assert ctl.counts() == {"fmu_steps": 60}


def test_an_explicit_scale_replaces_the_declared_unit(fmus, bench):
    ctl = bench.controller({"path": str(fmus[3]), "inputs": {"x_lift": {"channel": "encoder.lift", "scale": 1e4}},
                            "parameters": {"Kp": 2.0}})
    ctl.close()
    assert ctl.inputs[0].a == 1e4


@pytest.mark.parametrize("table, message", [
    ({"inputs": {"x_lfit": "encoder.lift"}},
     "controller.inputs.x_lfit: lift_position_fmi2.fmu has no variable 'x_lfit' (did you mean 'x_lift'?)"),
    ({"inputs": {"u_PA": "encoder.lift"}},
     "controller.inputs.u_PA: lift_position_fmi2.fmu declares 'u_PA' with causality 'output'"),
    ({"outputs": {"u_PA": "valve.lift.PX"}}, "controller.outputs.u_PA: unknown channel 'valve.lift.PX'"),
    ({"inputs": {"x_lift": "pressure.lift.A"}}, "controller.inputs.x_lift: 'x_lift' is in 'mm', not a unit of pressure"),
    ({"outputs": {"u_PA": "valve.lift.PA", "u_AT": "valve.lift.PA.3"}},
     "controller.outputs.u_AT: valve.lift.PA.3 is also driven by 'u_PA'"),
    ({"inputs": {"x_lift": {"channel": "encoder.lift", "scale": 0}}}, "controller.inputs.x_lift.scale: a finite"),
    ({"parameters": {"Kp": "high"}}, "controller.parameters.Kp: 'Kp' is of type Real; got 'high'"),
    ({"parameters": {"x_lift": 1.0}}, "controller.parameters.x_lift: 'x_lift' is no parameter"),
    ({"step_s": 0.0015}, "controller.step_s: 0.0015 s is not a whole number of I/O periods"),
    ({"supply_Pa": 30e6}, "controller.supply_Pa: a pressure or one per line"),
    ({"gain": 1.0}, "controller.gain: not a field of an FMU controller"),
    ({"path": "missing.fmu"}, "system.controller: no FMU file 'missing.fmu'"),
])
def test_a_port_map_that_does_not_fit_the_fmu_is_one_line_naming_the_field(fmus, bench, table, message):
    with pytest.raises(ParameterError) as e:
        bench.controller({"path": str(fmus[2]), **table})
    assert str(e.value).startswith(message) and "\n" not in str(e.value)


def test_an_fmu_is_the_controller_of_a_bench_run_named_in_its_scenario(fmus, tmp_path):
    """``system.controller = "fmu:PATH"`` through the front door: the process bench, the registry, the port map
    of the scenario's [controller] table; the FMU holds the boom at the circle's start pose over its 1 s hold."""
    import json
    import sys

    scn = tmp_path / "fmu.toml"
    ports = "\n".join(f'{k} = "{v}"' for k, v in LIFT["inputs"].items())
    outs = "\n".join(f'{k} = "{v}"' for k, v in LIFT["outputs"].items())
    scn.write_text(f'extends = "circle"\n[system]\ncontroller = "fmu:{fmus[2]}"\n[run]\nduration_s = 1.0\n'
                   f"[controller.inputs]\n{ports}\n[controller.outputs]\n{outs}\n")
    out = tmp_path / "run"
    p = subprocess.run([sys.executable, "-m", "hil.cli", "run", str(scn), "--out", str(out), "-q"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    s = json.loads((out / "summary.json").read_text())
    assert s["status"] == "ok" and s["safety"]["watchdog_trips"] == 0
    ident = s["controller"]["identity"] if "identity" in s["controller"] else s["controller"]
    assert "fmu" in json.dumps(ident) and len(json.dumps(ident)) > 20
    assert s["tracking"]["lift_max_mm"] < 2.0                  # held within the FMU's deadband and the creep

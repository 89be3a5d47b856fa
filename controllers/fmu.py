"""A co-simulation FMU (FMI 2.0 or 3.0) as the controller under test, run with fmpy.

Controller engineers who work in Simulink or Modelica export their controller as an FMU; the scenario names it
(``system.controller = "fmu:PATH.fmu"``) and maps its variables to the bench's channels in its
``[controller]`` table (docs/fmu.md):

    inputs = { x_lift = "encoder.lift", p_lift_A = "pressure.lift.A", x_ref_lift = "reference.lift" }
    outputs = { u_lift_PA = "valve.lift.PA", p_ref_A = "supply.line.A" }
    parameters = { Kp = 4.0 }
    step_s = 0.005

The map is checked against the FMU's model description when the controller is built: every name a variable
of the right causality, every channel one of ``INPUT_CHANNELS`` / ``OUTPUT_CHANNELS``, every unit convertible.
Units: a port may give ``{ channel = ..., scale = k }`` (FMU value = k x bench value); without it the FMU's
declared unit converts (its UnitDefinitions' base unit, else a known unit name such as mm, MPa, bar, l/min),
and a variable without a unit is in the bench's SI units. Per communication step (every ``step_s``, a
multiple of the I/O period; default the FMU's default experiment step, else the I/O period) the inputs are
set at t, ``doStep(t, step)`` runs, and the outputs act at once. Valves no output drives stay closed. The
supply is the bench's service: the thesis's DHPMS controller (5.5) keeps the two lines at the FMU's
``supply.line.*`` outputs, or at ``supply_Pa``, with its ``supply.flow.line.*`` outputs as the feedforward.
"""

from __future__ import annotations

import math
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controllers.base import Controller
from controllers.dhpms import DHPMSController
from machine import catalogue as ch
from machine import params
from machine.params import ParameterError, did_you_mean

# fmpy is an optional dependency (extra 'fmu'): the bench runs without it, and a scenario that names an FMU
# is told what to install.
try:
    import fmpy
    from fmpy.fmi2 import FMU2Slave
    from fmpy.fmi3 import FMU3Slave
except ImportError:                                          # pragma: no cover - the extra is in 'test'
    fmpy = None

#: a physical quantity: its SI base-unit exponents (kg, m, s, A, K, mol, cd; rad counts as 1) and unit names an
#: FMU may declare without a definition, each with (factor, offset) to SI: SI = factor x value + offset
QUANTITIES = {
    "length": ((0, 1, 0, 0, 0, 0, 0), {"m": (1.0, 0.0), "mm": (1e-3, 0.0), "cm": (1e-2, 0.0)}),
    "velocity": ((0, 1, -1, 0, 0, 0, 0), {"m/s": (1.0, 0.0), "mm/s": (1e-3, 0.0)}),
    "pressure": ((1, -1, -2, 0, 0, 0, 0), {"Pa": (1.0, 0.0), "kPa": (1e3, 0.0), "MPa": (1e6, 0.0),
                                           "bar": (1e5, 0.0)}),
    "flow": ((0, 3, -1, 0, 0, 0, 0), {"m3/s": (1.0, 0.0), "l/min": (1e-3 / 60, 0.0), "L/min": (1e-3 / 60, 0.0)}),
    "torque": ((1, 2, -2, 0, 0, 0, 0), {"N.m": (1.0, 0.0), "N*m": (1.0, 0.0), "Nm": (1.0, 0.0)}),
    "angular velocity": ((0, 0, -1, 0, 0, 0, 0), {"rad/s": (1.0, 0.0), "rpm": (math.pi / 30, 0.0),
                                                  "1/min": (math.pi / 30, 0.0)}),
    "angle": ((0, 0, 0, 0, 0, 0, 0), {"rad": (1.0, 0.0), "deg": (math.pi / 180, 0.0)}),
    "temperature": ((0, 0, 0, 0, 1, 0, 0), {"K": (1.0, 0.0), "degC": (1.0, 273.15)}),
    "current": ((0, 0, 0, 1, 0, 0, 0), {"A": (1.0, 0.0), "mA": (1e-3, 0.0)}),
    "time": ((0, 0, 1, 0, 0, 0, 0), {"s": (1.0, 0.0), "ms": (1e-3, 0.0)}),
    "one": ((0, 0, 0, 0, 0, 0, 0), {"1": (1.0, 0.0)}),
}
#: the bench's unit of each quantity (what the drivers give), as (factor, offset) to SI: degC for temperatures
BENCH_UNIT = {"temperature": (1.0, 273.15)}


@dataclass(frozen=True)
class Channel:
    """A bench channel of the port map: what it reads or drives (``group``, index ``i``) and its quantity."""

    group: str
    i: int
    quantity: str


#: FMU inputs: the drivers' readings (machine.catalogue's sensor channels; velocities by the M/T method),
#: the scenario's reference and the time, in the drivers' units (SI, temperatures in degC)
INPUT_CHANNELS = {
    **{n: Channel("pressure", i, "pressure") for i, n in enumerate(ch.PRESSURE_NAMES)},
    **{n: Channel("position", i, "length") for i, n in enumerate(ch.ENCODER_NAMES)},
    **{f"velocity.{a}": Channel("velocity", i, "velocity") for i, a in enumerate(ch.ACTUATORS)},
    **{n: Channel("flow", i, "flow") for i, n in enumerate(ch.FLOW_NAMES)},
    ch.TORQUE_NAME: Channel("torque", 0, "torque"),
    ch.SPEED_NAME: Channel("speed", 0, "angular velocity"),
    "angle.shaft": Channel("angle", 0, "angle"),
    **{n: Channel("temperature", i, "temperature") for i, n in enumerate(ch.TEMPERATURE_NAMES)},
    **{n: Channel("current", i, "current") for i, n in enumerate(ch.COIL_NAMES)},
    **{f"reference.{a}": Channel("reference", i, "length") for i, a in enumerate(ch.ACTUATORS)},
    **{f"reference.velocity.{a}": Channel("reference_velocity", i, "velocity") for i, a in enumerate(ch.ACTUATORS)},
    "time": Channel("time", 0, "time"),
}

#: FMU outputs: a DFCU's state 0..63 (bit k drives valve k, 0 the smallest), one DVS valve (on at >= 0.5), a
#: proportional valve's command -1..1, a supply line's pressure reference and flow estimate for the DHPMS
OUTPUT_CHANNELS = {
    **{f"valve.{a}.{d}": Channel("dfcu", ch.valve_index(a, d, 0), "one") for a in ch.ACTUATORS for d in ch.DFCUS},
    **{f"valve.{v}": Channel("valve", i, "one") for i, v in enumerate(ch.DVS_VALVE_NAMES)},
    **{f"spool.{a}": Channel("spool", i, "one") for i, a in enumerate(ch.ACTUATORS)},
    **{f"supply.line.{n}": Channel("p_ref", i, "pressure") for i, n in enumerate(ch.LINES)},
    **{f"supply.flow.line.{n}": Channel("q_est", i, "flow") for i, n in enumerate(ch.LINES)},
}

FIELDS = ("path", "inputs", "outputs", "parameters", "step_s", "supply_Pa")
FLOAT_TYPES = ("Real", "Float64", "Float32")
INT_TYPES = ("Integer", "Int8", "UInt8", "Int16", "UInt16", "Int32", "UInt32", "Int64", "UInt64")
BOOL_TYPES = ("Boolean",)


@dataclass
class Port:
    """One mapped FMU variable: ``fmu = a x bench + b`` (inputs; outputs the inverse)."""

    var: str
    vr: int
    type: str
    channel: str
    a: float
    b: float


def _claims(channel: Channel) -> list[tuple[str, int]]:
    """What an output drives (two outputs may not drive the same valve, spool or reference)."""
    if channel.group == "dfcu":
        return [("valve", channel.i + k) for k in range(ch.BITS)]
    return [(channel.group, channel.i)]


class FmuController(Controller):
    """The FMU of ``ctx.params['path']`` behind ``controllers.base.Controller`` (see the module doc).

    ``ctx``: the bench's controller context: ``io`` (the run's ``drivers.base.BoardIO``), ``params`` (the
    scenario's ``[controller]`` table with ``path``), ``dt_s`` (the I/O period [s]) and ``reference(t) ->
    (positions, velocities)`` of lift and tilt [m, m/s]. A bad table or an FMU that does not fit it raises
    ``ParameterError`` naming the field.
    """

    params_schema = None                # the table is checked here, against the FMU's model description

    @classmethod
    def valves_for(cls, params) -> str:
        """Proportional valves when the port map drives spools, else the DVS."""
        outs = dict(params.get("outputs") or {})
        chans = [v.get("channel", "") if isinstance(v, dict) else str(v) for v in outs.values()]
        return "proportional" if any(c.startswith("spool.") for c in chans) else "dvs"

    def __init__(self, ctx):
        super().__init__(ctx)
        if fmpy is None:
            raise ParameterError("system.controller: an FMU controller needs fmpy: pip install 'dh-hil-bench[fmu]'")
        self.ctx, self.dt = ctx, float(ctx.dt_s)
        table = dict(ctx.params)
        for key in table:
            if key not in FIELDS:
                raise ParameterError(f"controller.{key}: not a field of an FMU controller{did_you_mean(key, FIELDS)};"
                                     f" fields: {', '.join(FIELDS)}")
        self.path = Path(table.get("path", ""))
        if not self.path.is_file():
            raise ParameterError(f"system.controller: no FMU file {str(self.path)!r}")
        self.name = self.path.name
        try:
            md = fmpy.read_model_description(self.path)
        except Exception as exc:
            raise ParameterError(f"system.controller: {self.name} is no readable FMU: {_one_line(exc)}") from exc
        if md.fmiVersion not in ("2.0", "3.0") or md.coSimulation is None:
            raise ParameterError(f"system.controller: {self.name} is FMI {md.fmiVersion}"
                                 f"{'' if md.coSimulation else ' without co-simulation'}; the bench runs FMI 2.0 and"
                                 " 3.0 co-simulation FMUs")
        self.md, self.fmi3 = md, md.fmiVersion == "3.0"
        self._vars = {v.name: v for v in md.modelVariables}
        self._units = {u.name: u for u in md.unitDefinitions}
        self.inputs = self._ports(table.get("inputs", {}), "inputs", "input", INPUT_CHANNELS,
                                  FLOAT_TYPES + INT_TYPES)
        self.outputs = self._ports(table.get("outputs", {}), "outputs", "output", OUTPUT_CHANNELS,
                                   FLOAT_TYPES + INT_TYPES + BOOL_TYPES)
        self._check_claims()
        self.every = self._step_periods(table.get("step_s"))
        P = getattr(ctx, "machine", None) or params.load()
        self.p_max = float(P["control"]["proportional"]["max_pressure_Pa"])
        self.p_ref = self._supply(table.get("supply_Pa", P["mbc"]["pressure"]["supply_standby_Pa"]))
        self.q_est = np.zeros(ch.N_LINES)
        self.dhpms = DHPMSController(P, common_supply=getattr(ctx, "supply", "independent") == "common")
        self._on = np.zeros(ch.N_DVS, dtype=bool)
        self._spool = np.zeros(ch.N_ACT)
        kinds = {OUTPUT_CHANNELS[p.channel].group for p in self.outputs}
        self._drives_valves, self._drives_spools = bool(kinds & {"dfcu", "valve"}), "spool" in kinds
        self._groups = {INPUT_CHANNELS[p.channel].group for p in self.inputs}
        io = ctx.io
        self._read = {"pressure": io.pressures.read_array, "position": io.encoders.positions,
                      "velocity": io.encoders.velocities, "flow": io.flow.flows,
                      "torque": lambda: [io.torque_speed.torque()], "speed": lambda: [io.torque_speed.speed()],
                      "angle": lambda: [io.torque_speed.angle()], "temperature": io.thermometers.temperatures,
                      "current": io.valves.currents, "reference": lambda: self._ref[0],
                      "reference_velocity": lambda: self._ref[1], "time": lambda: [self._t]}
        self._ref, self._t = (np.zeros(ch.N_ACT), np.zeros(ch.N_ACT)), 0.0
        self.steps = 0
        self._started = self._closed = False
        settings = self._parameters(table.get("parameters", {}))
        self._dir = fmpy.extract(self.path)
        self.fmu = None
        try:
            self._instantiate(settings)
        except BaseException:
            self._free()
            raise

    # ---- the port map ------------------------------------------------------------------------------------------
    def _ports(self, table, field: str, causality: str, channels: dict, types: tuple) -> list[Port]:
        if not isinstance(table, dict):
            raise ParameterError(f"controller.{field}: a table of FMU variable = channel; got {table!r}")
        ports = []
        for var, spec in table.items():
            where = f"controller.{field}.{var}"
            v = self._variable(where, var)
            if v.causality != causality:
                raise ParameterError(f"{where}: {self.name} declares {var!r} with causality {v.causality!r}; "
                                     f"{field} take its variables of causality {causality!r}")
            if v.type not in types:
                raise ParameterError(f"{where}: {var!r} is of type {v.type}; {field} take {', '.join(types)}")
            if isinstance(spec, str):
                channel, scale = spec, None
            elif isinstance(spec, dict) and set(spec) <= {"channel", "scale"} and "channel" in spec:
                channel, scale = spec["channel"], spec.get("scale")
            else:
                raise ParameterError(f"{where}: a channel name or {{ channel = NAME, scale = K }}; got {spec!r}")
            if channel not in channels:
                raise ParameterError(f"{where}: unknown channel {channel!r}{did_you_mean(channel, channels)}; "
                                     "the channels are listed in docs/fmu.md")
            a, b = self._conversion(where, v, channels[channel].quantity, scale)
            ports.append(Port(var, int(v.valueReference), v.type, channel, a, b))
        return ports

    def _variable(self, where: str, var: str):
        if var not in self._vars:
            raise ParameterError(f"{where}: {self.name} has no variable {var!r}{did_you_mean(var, self._vars)}")
        return self._vars[var]

    def _conversion(self, where: str, v, quantity: str, scale) -> tuple[float, float]:
        """(a, b) of fmu = a x bench + b: an explicit scale, else the FMU's declared unit, else SI."""
        if scale is not None:
            if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not math.isfinite(scale) or not scale:
                raise ParameterError(f"{where}.scale: a finite non-zero number (FMU value = scale x bench value); "
                                     f"got {scale!r}")
            return float(scale), 0.0
        unit = v.unit or (v.declaredType.unit if v.declaredType is not None else None)
        if not unit:
            return 1.0, 0.0
        dims, known = QUANTITIES[quantity]
        base = self._units.get(unit) and self._units[unit].baseUnit
        if base is not None:
            got = (base.kg, base.m, base.s, base.A, base.K, base.mol, base.cd)
            if tuple(int(e) for e in got) != dims:
                raise ParameterError(f"{where}: {v.name!r} is in {unit!r}, not a unit of {quantity}")
            factor, offset = float(base.factor), float(base.offset)
        elif unit in known:
            factor, offset = known[unit]
        else:
            raise ParameterError(f"{where}: {v.name!r} is in {unit!r}, a unit the bench does not know for {quantity} "
                                 f"(known: {', '.join(known)}); give the port a scale")
        bench_factor, bench_offset = BENCH_UNIT.get(quantity, (1.0, 0.0))
        return bench_factor / factor, (bench_offset - offset) / factor

    def _check_claims(self) -> None:
        owner = {}
        for p in self.outputs:
            for claim in _claims(OUTPUT_CHANNELS[p.channel]):
                if claim in owner:
                    raise ParameterError(f"controller.outputs.{p.var}: {p.channel} is also driven by "
                                         f"{owner[claim]!r}")
                owner[claim] = p.var

    def _step_periods(self, step_s) -> int:
        """I/O periods per communication step: ``step_s``, else the FMU's default step, else one."""
        default = self.md.defaultExperiment.stepSize if self.md.defaultExperiment else None
        if step_s is None:
            if default is None:
                return 1
            step_s, field = float(default), f"the default experiment step of {self.name}"
        else:
            field = "controller.step_s"
            if isinstance(step_s, bool) or not isinstance(step_s, (int, float)):
                raise ParameterError(f"controller.step_s: a time [s]; got {step_s!r}")
        n = round(step_s / self.dt)
        if n < 1 or not math.isclose(n * self.dt, step_s, rel_tol=1e-9, abs_tol=1e-12):
            raise ParameterError(f"{field}: {step_s!r} s is not a whole number of I/O periods of {self.dt} s")
        return n

    def _supply(self, value) -> np.ndarray:
        values = value if isinstance(value, list) else [value] * ch.N_LINES
        if len(values) != ch.N_LINES or not all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                 and 0.0 <= x <= self.p_max for x in values):
            raise ParameterError(f"controller.supply_Pa: a pressure or one per line [A, B], 0 .. {self.p_max:g} Pa;"
                                 f" got {value!r}")
        return np.array(values, float)

    # ---- the FMU -----------------------------------------------------------------------------------------------
    def _parameters(self, table) -> list[tuple[str, int, object]]:
        """The FMU parameters to set, (type, value reference, value), checked against the model description."""
        if not isinstance(table, dict):
            raise ParameterError(f"controller.parameters: a table of FMU parameter = value; got {table!r}")
        settings = []
        for var, value in table.items():
            where = f"controller.parameters.{var}"
            v = self._variable(where, var)
            if v.causality != "parameter" or v.variability not in ("fixed", "tunable"):
                raise ParameterError(f"{where}: {var!r} is no parameter of {self.name} (causality {v.causality!r})")
            number = isinstance(value, (int, float)) and math.isfinite(value)
            if (not number or isinstance(value, bool) != (v.type in BOOL_TYPES) or v.type not in FLOAT_TYPES
                    + INT_TYPES + BOOL_TYPES or (v.type in INT_TYPES and value != int(value))):
                raise ParameterError(f"{where}: {var!r} is of type {v.type}; got {value!r}")
            settings.append((v.type, int(v.valueReference), value))
        return settings

    def _instantiate(self, settings) -> None:
        cls = FMU3Slave if self.fmi3 else FMU2Slave
        try:
            self.fmu = cls(guid=self.md.guid, unzipDirectory=self._dir,
                           modelIdentifier=self.md.coSimulation.modelIdentifier, instanceName="controller")
        except Exception as exc:
            raise ParameterError(f"system.controller: {self.name} has no binary that runs here "
                                 f"({fmpy.platform_tuple if self.fmi3 else fmpy.platform}): {_one_line(exc)}") from exc
        try:
            self.fmu.instantiate()
        except Exception as exc:
            raise ParameterError(f"system.controller: {self.name} does not instantiate: {_one_line(exc)}") from exc
        if not self.fmi3:
            self.fmu.setupExperiment(startTime=0.0)
        for type_, vr, value in settings:
            self._set(type_, [vr], [value])

    def _set(self, type_: str, vrs: list[int], values: list) -> None:
        if type_ in INT_TYPES:
            values = [round(x) for x in values]
        elif type_ in FLOAT_TYPES:
            values = [float(x) for x in values]
        getattr(self.fmu, "set" + type_)(vrs, values)

    def _start(self, t: float) -> None:
        if self.fmi3:
            self.fmu.enterInitializationMode(startTime=t)
        else:
            self.fmu.enterInitializationMode()
        self._set_inputs()
        self.fmu.exitInitializationMode()
        self._started = True

    def _set_inputs(self) -> None:
        values = {g: self._read[g]() for g in self._groups}
        by_type: dict[str, tuple[list, list]] = {}
        for p in self.inputs:
            c = INPUT_CHANNELS[p.channel]
            vrs, vals = by_type.setdefault(p.type, ([], []))
            vrs.append(p.vr)
            vals.append(p.a * float(values[c.group][c.i]) + p.b)
        for type_, (vrs, vals) in by_type.items():
            self._set(type_, vrs, vals)

    def _apply_outputs(self, t: float) -> None:
        by_type: dict[str, list[Port]] = {}
        for p in self.outputs:
            by_type.setdefault(p.type, []).append(p)
        for type_, ports in by_type.items():
            for p, raw in zip(ports, getattr(self.fmu, "get" + type_)([p.vr for p in ports])):
                self._drive(p, (float(raw) - p.b) / p.a, t)
        if self._drives_valves:
            self.io.valves.set_all(self._on)
        if self._drives_spools:
            self.io.prop.set_all(self._spool)

    def _drive(self, p: Port, value: float, t: float) -> None:
        c = OUTPUT_CHANNELS[p.channel]
        if not math.isfinite(value):
            raise RuntimeError(f"{self.name}: output {p.var} = {value} for {p.channel} at t = {t:.3f} s")
        if c.group == "dfcu":
            state = round(value)
            if not 0 <= state < 1 << ch.BITS:
                raise RuntimeError(f"{self.name}: output {p.var} = {value:g} for {p.channel} at t = {t:.3f} s; a DFCU "
                                   f"state is 0 .. {(1 << ch.BITS) - 1}")
            self._on[c.i:c.i + ch.BITS] = [(state >> k) & 1 for k in range(ch.BITS)]
        elif c.group == "valve":
            self._on[c.i] = value >= 0.5
        elif c.group == "spool":
            self._spool[c.i] = value
        elif c.group == "p_ref":
            self.p_ref[c.i] = min(max(value, 0.0), self.p_max)
        else:
            self.q_est[c.i] = value

    # ---- the bench's calls -------------------------------------------------------------------------------------
    def period(self, k: int) -> None:
        """Every communication step: the FMU's inputs at t, its step to t + step, its outputs to the drivers;
        every period: the DHPMS controller (5.5) on the supply references."""
        t = k * self.dt
        if k % self.every == 0:
            x_ref, v_ref = self.ctx.reference(t)
            self._ref, self._t = (np.asarray(x_ref, float), np.asarray(v_ref, float)), t
            self.x_ref = self._ref[0]
            try:
                if self._started:
                    self._set_inputs()
                else:
                    self._start(t)
                done = self.fmu.doStep(t, self.every * self.dt)
            except Exception as exc:
                raise RuntimeError(f"{self.name} at t = {t:.3f} s: {_one_line(exc)}") from exc
            if self.fmi3 and done[1]:
                raise RuntimeError(f"{self.name} at t = {t:.3f} s: the FMU asks to terminate the run")
            self.steps += 1
            self._apply_outputs(t)
        io = self.io
        angle = io.torque_speed.angle()
        if not math.isnan(angle):
            p = io.pressures.read_array()
            if self.dhpms.update(angle, io.torque_speed.speed(), p[0:2], self.p_ref, self.q_est, p[6]):
                io.dhpms.set_windows(self.dhpms.cmd.mode, self.dhpms.cmd.on, self.dhpms.cmd.off)

    def counts(self) -> dict[str, int]:
        return {"fmu_steps": self.steps}

    def close(self) -> None:
        """Terminate and free the FMU, remove its extracted files."""
        if self._closed:
            return
        self._closed = True
        try:
            if self._started:
                self.fmu.terminate()
        finally:
            self._free()

    def _free(self) -> None:
        try:
            if getattr(self.fmu, "component", None):
                self.fmu.freeInstance()
            elif self.fmu is not None:
                self.fmu.freeLibrary()
        finally:
            self.fmu = None
            shutil.rmtree(self._dir, ignore_errors=True)


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split()) or type(exc).__name__

"""The drivers (drivers/): decoding and estimation checked against the plant's truth and hand calculations.

A real Plant + MockIOBoard + SensorBoard + MemoryLink where motion is needed, links with frames set by hand
elsewhere; the plant's truth is read only
by the tests, never by the drivers. Supply lines are held at a pressure by refilling their oil after each
period (an ideal source, as in tests/test_cylinder.py) where a test needs a steady supply.
"""

import copy
import math
import types

import numpy as np
import pytest

from drivers import base
from drivers.estimators import CounterUnwrap, EdgeRate
from drivers.memory import MemoryLink
from machine import boom, params
from machine import catalogue as ch
from machine import layout as L
from machine.calibration import Calibration
from machine.frames import ActuatorCommands
from plant_rt.board import MockIOBoard
from plant_rt.exercise import dhpms_windows
from plant_rt.fluid import oil_for_pressure
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard

P = params.load()
S = P["sensors"]
T = P["simulation"]["integration"]["io_period_s"]
QUIET = params.load({"sensors.pressure.noise_sigma_Pa": 0.0, "sensors.torque.noise_sigma_Nm": 0.0,
                     "sensors.temperature.noise_sigma_C": 0.0, "sensors.coil_current.noise_sigma_A": 0.0})
ENC_RES = 0.2 / (2500 * 4)                   # m per count: 200 mm drum, 2500 ppr, 4-fold
FLOW_RES = 1e-6 / 4                          # m^3 per count: VC 1, 4-fold
SHAFT_RES = 2 * math.pi / (1024 * 4)         # rad per count


def hold_line(p, line, gauge):
    p.s[L.S_W_LINE + line] = oil_for_pressure(gauge, p.prm[L.P_V_LINE + line], 0.0, p.prm[L.P_BULK])[0]
    p.s[L.S_P_LINE + line] = gauge


def rig(seed=1, Pz=P, pose=(0.40, 0.35), **cfg):
    plant = Plant(PlantConfig(**{"load_kg": 100.0, **cfg}))
    if pose is not None:
        plant.set_pose(*boom.joints_from_cylinders(plant.geometry, *pose))
    board = MockIOBoard(plant, SensorBoard(Pz, seed))
    return plant, board, base.BoardIO(MemoryLink(board))


def run(plant, board, io, n, ps=10e6, each=None):
    for _ in range(n):
        board.step()
        if ps is not None:
            hold_line(plant, 0, ps)
            hold_line(plant, 1, ps)
        io.poll()
        if each is not None:
            each()


def extend_lift(io):
    io.valves.set("lift.PA.3", True)       # PA + BT: the PTe extension of tests/test_cylinder.py (choked PA)
    io.valves.set("lift.BT.4", True)


# ---- the contract ------------------------------------------------------------------------------------------
def test_the_catalogue_numbers_valves_as_the_plant_arrays():
    assert ch.valve_index("tilt", "PB", 5) == 1 * 24 + 2 * 6 + 5 and ch.port_index(4, "T") == 4 * 3 + 2
    assert ch.VALVE_NAMES[ch.valve_index("tilt", "PB", 5)] == "tilt.PB.5"
    assert ch.VALVE_NAMES[ch.N_DVS + ch.port_index(4, "T")] == "dhpms.5.T"
    assert ch.COIL_NAMES[ch.valve_index("lift", "AT", 2)] == "coil.lift.AT.2"
    with pytest.raises(IndexError):
        ch.valve_index("lift", "PA", ch.BITS)


class FrameLink(base.BoardLink):
    """A link without a board: ``frame`` is what it receives (None: no frame yet); what is sent is kept."""

    def __init__(self, frame=None):
        self.frame = frame
        self.sent = []

    def receive(self):
        return self.frame

    def send(self, commands, parts):
        self.sent.append((parts, copy.deepcopy(commands)))


class CodeLink(base.BoardLink):
    """Pressure codes handed in directly (what the CAN link unpacks from a frame), a new frame on every receive."""

    def __init__(self, codes):
        self.codes = codes
        self.t = 0

    def receive(self):
        self.t += 1000
        return types.SimpleNamespace(t_us=self.t, pressure_code=np.asarray(self.codes))

    def send(self, commands, parts):
        raise AssertionError("nothing is sent")


def test_before_the_first_frame_readings_are_unknown_then_taken_once_per_frame():
    link = FrameLink()
    io = base.BoardIO(link, S)
    io.poll()
    assert np.all(np.isnan(io.pressures.read_array())) and math.isnan(io.pressures.timestamp)
    assert np.all(np.isnan(io.thermometers.temperatures())) and math.isnan(io.torque_speed.torque())
    link.frame = SensorBoard(QUIET, seed=1).sample(Mover([0.0, 0.0]))
    io.poll()
    assert np.all(np.isfinite(io.pressures.read_array())) and io.pressures.timestamp == link.frame.t_us * 1e-6
    assert all(dev.t_us == link.frame.t_us for dev in (io.pressures, io.encoders, io.torque_speed, io.flow,
                                                       io.thermometers, io.valves))


def by_hand_code(p):
    lsb = 20.0 / 2 ** 16
    return int(min(max(round((min(max(p / 25e6 * 10.0, 0.0), 10.5) + 10.0) / lsb), 0), 65535)) - 32768


def test_pressure_adc_round_trip_and_step():
    q = 25e6 / 2 ** 15                                   # 10 V of the +-10 V 16-bit ADC span 250 bar
    assert Calibration.from_datasheet(S).pressure_step_Pa == pytest.approx(q)
    ps = np.linspace(0.0, 24.99e6, 7)
    link = CodeLink([by_hand_code(p) for p in ps])
    drv = base.PressureTransducers(link, S)
    assert np.all(np.abs(drv.read_array() - ps) <= q / 2 + 1e-6)
    link.codes = [0, 1, 2, 13107, 13108, 32766, 32767]
    got = drv.read_array()
    assert got[:3] == pytest.approx([0.0, q, 2 * q])
    assert got[4] - got[3] == pytest.approx(q) and got[6] - got[5] == pytest.approx(q)
    assert drv.read("lift.A") == got[2] == drv.read("pressure.lift.A") == drv.read_all()["pressure.lift.A"]
    with pytest.raises(KeyError):
        drv.read("boom.A")


def test_pressures_through_the_memory_backend_match_the_plant():
    plant, board, io = rig(seed=2)
    run(plant, board, io, 5)
    c = plant.cylinders()
    truth = np.array([plant.s[L.S_P_LINE], plant.s[L.S_P_LINE + 1], c["pA"][0], c["pB"][0], c["pA"][1],
                      c["pB"][1], plant.u[L.U_TANK]])
    tol = 5 * S["pressure"]["noise_sigma_Pa"] + 25e6 / 2 ** 15
    assert np.all(np.abs(io.pressures.read_array() - truth) < tol)
    assert io.pressures.timestamp == pytest.approx(plant.t)


# ---- encoders ----------------------------------------------------------------------------------------------
def test_encoder_position_is_counts_times_scale_from_the_reference():
    plant, board, io = rig(seed=3)
    x0 = plant.cylinders()["x"]
    assert not io.encoders.is_referenced("lift")
    io.encoders.set_reference("lift", x0[0])            # homing: the cylinder is at x0 now
    io.encoders.set_reference("encoder.tilt", x0[1])
    c0 = io.encoders.counts("lift")
    extend_lift(io)
    run(plant, board, io, 400)
    x = plant.cylinders()["x"]
    dc = io.encoders.counts("lift") - c0
    assert x[0] - x0[0] > 0.01 and isinstance(dc, int)
    assert io.encoders.position("lift") == pytest.approx(x0[0] + dc * ENC_RES, abs=1e-12)
    assert abs(io.encoders.position("lift") - x[0]) <= ENC_RES
    assert abs(io.encoders.position("tilt") - x[1]) <= ENC_RES


def test_encoder_velocity_at_constant_speed_within_1_percent():
    plant, board, io = rig(seed=4)
    extend_lift(io)
    run(plant, board, io, 600)                           # past the start-up transient
    errors = []

    def check():
        v = plant.cylinders()["v"][0]
        errors.append(io.encoders.velocity("lift") / v - 1.0)

    run(plant, board, io, 300, each=check)
    assert plant.cylinders()["v"][0] > 0.05
    assert np.max(np.abs(errors)) < 0.01


class Mover:
    def __init__(self, v):
        self.s = np.zeros(L.N_STATE)
        self.u = np.zeros(L.N_INPUT)
        self.v = np.asarray(v, dtype=float)

    @property
    def t(self):
        return float(self.s[L.S_T])

    def piston_positions(self):
        x = np.array([0.3, 0.2]) + self.v * self.t
        return float(x[0]), float(x[1])


@pytest.mark.parametrize("v", [0.5e-3, 3e-3, 0.02, 0.4])
def test_encoder_velocity_window_widens_at_low_speed(v):
    """From 0.5 mm/s (a count every 40 ms, 8 windows) to 0.4 m/s (20 counts per period): within 1 %.
    The encoders read a SensorBoard's frames directly (no MockIOBoard): a stub plant moves exactly."""
    mover, board, link = Mover([v, -v]), SensorBoard(P, seed=5), FrameLink()
    enc = base.Encoders(link, S)
    got = []
    for k in range(600):
        link.frame = board.sample(mover)
        enc.poll()
        if k >= 300:
            got.append(enc.velocities())
        mover.s[L.S_T] += T
    got = np.array(got)
    assert np.max(np.abs(got[:, 0] / v - 1.0)) < 0.01 and np.max(np.abs(got[:, 1] / -v - 1.0)) < 0.01


def test_encoder_velocity_decays_and_is_zero_after_the_timeout_at_rest():
    plant, board, io = rig(seed=6)
    extend_lift(io)
    run(plant, board, io, 400)
    io.valves.close_all()
    ring = []

    def bound():                                         # while no edge comes: at most 1 count / time since it
        since = plant.t - board.raw.encoder_edge_us[0] * 1e-6
        ring.append(abs(io.encoders.velocity("lift")) * since <= ENC_RES * (1 + 1e-9) or since == 0.0)

    run(plant, board, io, 1000, each=bound)              # the boom rings down and comes to rest
    assert all(ring)
    assert abs(plant.cylinders()["v"][0]) < 1e-4
    last = io.encoders.counts("lift")
    trace = []
    run(plant, board, io, 1000, each=lambda: trace.append((io.encoders.counts("lift"), io.encoders.velocity("lift"))))
    counts, vel = np.array(trace).T
    wait = round(S["estimation"]["encoder"]["timeout_s"] / T)
    # the boom still creeps by single counts (friction's tanh law, eq. 6): every quiet stretch longer
    # than the timeout reads zero from the timeout to the next count
    edges = np.nonzero(np.diff(np.concatenate([[last], counts])) != 0)[0]
    quiet = [(a + 1, b) for a, b in zip(np.concatenate([[-1], edges]), np.concatenate([edges, [len(vel)]]))
             if b - a > wait + 1]
    assert quiet, f"no stretch of {wait} samples without a count: edges at {edges.tolist()}"
    for a, b in quiet:
        assert np.all(vel[a + wait + 1:b] == 0.0)
    # just after the valves close the estimate follows the stopping cylinder down (no held value)


# ---- flow meters -------------------------------------------------------------------------------------------
def pumping_rig(seed=7):
    plant, board, io = rig(seed=seed, pose=None, line_gauge_Pa=10e6)
    w = types.SimpleNamespace(u=np.zeros(L.N_INPUT))
    dhpms_windows(w)                                     # fixed port valve windows: pump into both lines
    k = slice(L.U_DH_MODE, L.U_DH_MODE + 18)
    io.dhpms.set_windows(w.u[k], w.u[L.U_DH_ON:L.U_DH_ON + 18], w.u[L.U_DH_OFF:L.U_DH_OFF + 18])
    return plant, board, io


def test_flow_meter_mean_over_one_second_equals_the_true_mean_flow():
    plant, board, io = pumping_rig()
    times, volume = [plant.t], [np.zeros(2)]

    def add():                                           # true volume: the mean DHPMS -> line flow of each period
        times.append(plant.t)
        volume.append(volume[-1] + plant.s[L.S_QL_DH:L.S_QL_DH + 2] * T)

    run(plant, board, io, 200, each=add)
    v0, w0 = io.flow.volumes(), volume[-1].copy()
    run(plant, board, io, 1000, each=add)
    truth = (volume[-1] - w0) / 1.0
    assert np.all(truth > 5.0 / 60000)                  # more than 5 l/min through each meter
    mean_counts = (io.flow.volumes() - v0) / 1.0
    assert np.all(np.abs(mean_counts - truth) < FLOW_RES / 1.0)          # within one count per second
    # the M/T flow over a 1 s window: the mean of the second before each meter's last edge (raw frame)
    times, volume = np.array(times), np.array(volume)
    for i in range(2):
        t_last = board.raw.flow_edge_us[i] * 1e-6
        v = np.interp([t_last - 1.0, t_last], times, volume[:, i])
        assert io.flow.flows(window_s=1.0)[i] == pytest.approx(v[1] - v[0], abs=2 * FLOW_RES / 1.0)
    assert io.flow.flow("A") == pytest.approx(io.flow.flows()[0])


# ---- torque flange -----------------------------------------------------------------------------------------
def test_torque_speed_and_shaft_angle_decode():
    plant, board, io = rig(seed=8, pose=None)
    assert math.isnan(io.torque_speed.angle())           # no reference pulse yet
    seen_nan = []
    run(plant, board, io, 70, ps=None, each=lambda: seen_nan.append(math.isnan(io.torque_speed.angle())))
    assert all(seen_nan[:59]) and not seen_nan[-1]       # the first mark comes after one turn (60 ms)
    torque, truth, speed, angle_err = [], [], [], []

    def check():
        torque.append(io.torque_speed.torque())
        truth.append(plant.s[L.S_TORQUE])
        speed.append(io.torque_speed.speed() / plant.s[L.S_OMEGA] - 1.0)
        d = (io.torque_speed.angle() - plant.s[L.S_THETA]) % (2 * math.pi)
        angle_err.append(min(d, 2 * math.pi - d))

    run(plant, board, io, 300, ps=None, each=check)
    assert abs(np.mean(torque) - np.mean(truth)) < 0.03                    # noise 0.1 N m, 300 samples
    assert np.std(np.array(torque) - np.array(truth)) < 2 * S["torque"]["noise_sigma_Nm"]
    assert np.max(np.abs(speed)) < 1e-3
    assert np.max(angle_err) <= SHAFT_RES + 1e-9
    assert io.torque_speed.travelled() == pytest.approx(plant.s[L.S_THETA], abs=SHAFT_RES)


def test_torque_code_decodes_by_hand():
    frame = types.SimpleNamespace(t_us=1, torque_code=16384, shaft_count=0, shaft_edge_us=-1, shaft_index_count=0,
                                  shaft_index_us=-1)            # a quarter of the ADC span: 5 V = 100 N m
    assert base.TorqueSpeedSensor(FrameLink(frame), S).torque() == pytest.approx(5.0 / 10.0 * 200.0)


# ---- thermometers ------------------------------------------------------------------------------------------
def test_thermometers_read_the_oil_temperature():
    plant, board, io = rig(seed=9, Pz=QUIET, pose=None)
    run(plant, board, io, 3, ps=None)
    res_C = 400.0 / 2 ** 15 / (100.0 * 3.9083e-3)        # one code in kelvin, near 28 C
    assert io.thermometers.temperatures() == pytest.approx([28.0, 28.0], abs=res_C)
    assert io.thermometers.temperature("tank") == io.thermometers.temperatures()[0]


# ---- valve drivers -----------------------------------------------------------------------------------------
def test_valve_driver_reads_back_boost_then_hold():
    plant, board, io = rig(seed=10)
    valve = "lift.PA.3"
    io.valves.set(valve, True)
    states, amps = [], []
    run(plant, board, io, 40, each=lambda: (states.append(io.valves.state(valve)), amps.append(io.valves.current(valve))))
    boost = round(P["dvs"]["coil"]["boost_s"] / T)
    assert states[:boost] == [base.ValveState.BOOST] * boost
    assert states[boost:] == [base.ValveState.HOLD] * (40 - boost)
    tau, r = 0.030 / 12.0, 12.0                          # R-L coil of machine/data/dvs.toml: 2.5 ms
    i_boost_end = 48.0 / r * (1 - math.exp(-boost * T / tau))
    assert amps[boost - 1] == pytest.approx(i_boost_end, abs=0.06)                 # ~3.2 A, above i_pull
    assert np.all(np.diff(amps[:boost]) > 0) and amps[boost - 1] > P["dvs"]["coil"]["i_pull_A"]
    assert amps[-1] == pytest.approx(12.0 / r, abs=0.03)                             # 1 A hold
    others = np.delete(io.valves.states(), ch.valve_index("lift", "PA", 3))
    assert np.all(others == base.ValveState.OFF)
    io.valves.set(valve, False)
    run(plant, board, io, 10)
    assert io.valves.state(valve) == base.ValveState.OFF and io.valves.current(valve) < 0.05


class _NumpyValveDrivers(base.ValveDrivers):
    """The boost check written on the 48-valve arrays at once: the reference for ValveDrivers' per-valve one."""

    def _decode(self, frame):
        self._i = self._ik * np.asarray(frame.coil_code, dtype=float) + self._ic
        if not self._pending:
            return
        d, on = self.cal.coil, self._cmd.valves_on
        age = frame.t_us - self._t_on
        boost_us = round(d.boost_s * 1e6)
        in_boost = on & (age > 0) & (age <= boost_us)
        self._peak = np.where(in_boost, np.maximum(self._peak, self._i), self._peak)
        self._seen_boost |= in_boost
        judge = on & (age > boost_us) & self._seen_boost & ~self._checked
        self._no_pull_in |= judge & (self._peak < d.pull_in_min_A)
        self._checked |= judge
        self._pending = bool(np.any(on & ~self._checked & (age <= boost_us)))


def test_valve_driver_boost_check_is_the_array_formulation_exactly():
    """Random valve commands, poll gaps and coil currents around the pull-in current: the states and the
    no-pull-in verdicts of ValveDrivers equal the array formulation's every period."""
    rng = np.random.default_rng(12)
    cal = Calibration.from_datasheet(S)
    links = FrameLink(), FrameLink()
    drivers = [cls(link, cal, ActuatorCommands()) for cls, link in zip((base.ValveDrivers, _NumpyValveDrivers), links)]
    ik, ic = drivers[0]._ik, drivers[0]._ic
    code_of = lambda amps: np.clip(np.rint((amps - ic) / ik), 0, 4095)
    t = 0
    for k in range(3000):
        t += 1000 * int(rng.choice([1, 1, 1, 2, 7]))                 # poll gaps: some boosts go unseen
        amps = rng.uniform(0.0, 5.0, 48)
        frame = types.SimpleNamespace(t_us=t, coil_code=code_of(amps).astype(np.uint16))
        for link in links:
            link.frame = frame
        if rng.random() < 0.08:                                        # a new command: some valves switch
            on = drivers[0].command
            flip = rng.random(48) < rng.choice([0.05, 0.5])
            for d in drivers:
                d.set_all(on ^ flip)
        got, want = (d.states() for d in drivers)
        assert np.array_equal(got, want), k
        assert np.array_equal(drivers[0]._no_pull_in, drivers[1]._no_pull_in)
        assert np.array_equal(drivers[0]._checked, drivers[1]._checked)
        assert drivers[0]._pending == drivers[1]._pending
    assert drivers[1]._no_pull_in.any() and drivers[1]._checked.sum() > drivers[1]._no_pull_in.sum()


@pytest.mark.parametrize("fault", ["no_boost", "hold_lost"])
def test_valve_driver_reports_driver_stage_faults(fault):
    plant, board, io = rig(seed=11)
    k = ch.valve_index("tilt", "AT", 2)
    getattr(board.coils, fault)[k] = True               # a fault of the board's driver stage
    io.valves.set(k, True)
    states = []
    run(plant, board, io, 30, each=lambda: states.append(io.valves.state(k)))
    assert states[:4] == [base.ValveState.BOOST] * 4
    assert states[-1] == base.ValveState.FAULT
    assert io.valves.state("tilt.AT.3") == base.ValveState.OFF


# ---- fault injection seen through the drivers --------------------------------------------------------------
def test_injected_bias_gain_and_stuck_change_the_readings_as_specified():
    plant, board, io = rig(seed=12, Pz=QUIET)
    q = 25e6 / 2 ** 15
    run(plant, board, io, 20)
    p_true = plant.cylinders()["pA"][0]
    assert io.pressures.read("lift.A") == pytest.approx(p_true, abs=q)
    board.sensors.inject("pressure.lift.A", bias=2e5, gain=1.05)
    run(plant, board, io, 10)
    p_true = plant.cylinders()["pA"][0]
    assert io.pressures.read("lift.A") == pytest.approx(1.05 * p_true + 2e5, abs=q)
    board.sensors.inject("pressure.lift.A", stuck=True)
    held = io.pressures.read("lift.A")
    extend_lift(io)
    run(plant, board, io, 200)
    assert abs(plant.cylinders()["pA"][0] - p_true) > 1e5        # the chamber pressure moved...
    assert io.pressures.read("lift.A") == held                   # ...the reading did not
    board.sensors.clear()
    io.valves.close_all()
    run(plant, board, io, 300)
    # a 0-250 bar gauge transducer reads 0 bar at the vapour floor (a cavitating chamber)
    assert io.pressures.read("lift.A") == pytest.approx(max(plant.cylinders()["pA"][0], 0.0), abs=q)
    board.sensors.inject("encoder.lift", bias=1e-3)             # a 1 mm jump in the wire reading
    x_before = io.encoders.position("lift")
    board.step()
    assert io.encoders.position("lift") - x_before == pytest.approx(1e-3 + plant.cylinders()["v"][0] * T, abs=2 * ENC_RES)


# ---- actuator writes ---------------------------------------------------------------------------------------
def test_actuator_commands_reach_the_board():
    plant, board, io = rig(seed=13, pose=None)
    io.prop.set("tilt", -0.4)
    io.prop.set_all([2.0, 0.25])                         # clipped to -1..1
    assert board.commands.spool.tolist() == [1.0, 0.25]
    assert plant.u[L.U_SPOOL:L.U_SPOOL + 2].tolist() == [1.0, 0.25]
    mode = np.full(18, base.DHPMSPortDrive.WINDOW)
    on, off = np.linspace(0, 7.0, 18), np.linspace(1, 8.0, 18)
    io.dhpms.set_windows(mode, on, off)
    assert np.allclose(plant.u[L.U_DH_ON:L.U_DH_ON + 18], on % (2 * math.pi))
    assert np.all(plant.u[L.U_DH_MODE:L.U_DH_MODE + 18] == 2.0)
    io.dhpms.idle()
    assert plant.u[L.U_DH_MODE:L.U_DH_MODE + 18].tolist() == [0.0, 0.0, 1.0] * 6
    io.prime_mover.set_rpm(750.0)
    assert plant.u[L.U_SPEED] == pytest.approx(750 * 2 * math.pi / 60) == io.prime_mover.setpoint
    assert board.commands.spool.tolist() == [1.0, 0.25]   # one write keeps the other commands
    io.valves.set("coil.tilt.BT.5", True)
    assert board.commands.valves_on.nonzero()[0].tolist() == [47]
    with pytest.raises(ValueError):
        io.dhpms.set_windows(np.full(18, 3.0))
    with pytest.raises(ValueError):
        io.valves.set_all(np.zeros(47, dtype=bool))
    with pytest.raises(ValueError):
        io.prime_mover.set_speed(-1.0)


def test_every_write_sends_its_part_of_the_commands_and_resend_sends_all():
    link = FrameLink()
    io = base.BoardIO(link, S)
    assert io.dhpms.windows[0].tolist() == [0.0, 0.0, 1.0] * 6        # the board's power-up command
    assert math.isnan(io.prime_mover.setpoint)
    io.valves.set("lift.PA.3", True)
    io.prop.set("tilt", -0.4)
    io.dhpms.idle()
    io.prime_mover.set_speed(50.0)
    io.resend_commands()
    assert [parts for parts, _ in link.sent] == [base.VALVES, base.SPOOL, base.DHPMS, base.SPEED, base.ALL_PARTS]
    assert link.sent[0][1].valves_on.nonzero()[0].tolist() == [3]
    assert link.sent[1][1].spool.tolist() == [0.0, -0.4]
    last = link.sent[-1][1]
    assert (last.valves_on.nonzero()[0].tolist(), last.spool.tolist(), last.speed_ref) == ([3], [0.0, -0.4], 50.0)
    assert last.dhpms_mode.tolist() == [0.0, 0.0, 1.0] * 6


def test_memory_resend_restores_the_interfaces_commands_and_keeps_what_others_set():
    plant, board, io = rig(seed=13, pose=None)
    io.valves.set("lift.PA.3", True)
    io.prop.set_all([0.5, 0.25])
    board.safe_state()                                   # the board lost them
    base.BoardIO(MemoryLink(board)).prime_mover.set_speed(40.0)      # another writer's setpoint
    io.resend_commands()
    cmd = board.commands
    assert (cmd.valves_on.nonzero()[0].tolist(), cmd.spool.tolist(), cmd.speed_ref) == ([3], [0.5, 0.25], 40.0)
    assert plant.u[L.U_SPOOL:L.U_SPOOL + 2].tolist() == [0.5, 0.25]


# ---- counter processing ------------------------------------------------------------------------------------
def test_counter_unwrap_across_the_32_bit_wrap():
    u = CounterUnwrap(32)
    assert u.update(2 ** 32 - 3) == -3                  # a register that went below 0 at power-up
    assert u.update(5) == 5
    assert u.update(2 ** 32 - 1) == -1
    u2 = CounterUnwrap(32)
    u2.update(2 ** 31 - 10)
    assert u2.update((2 ** 31 + 20) % 2 ** 32) == 2 ** 31 + 20


def _window_rate(edges, now, w, timeout):
    """The M/T estimate of drivers/estimators.py written plainly, with indices: the reference for EdgeRate."""
    e = list(edges)
    if len(e) < 2 or now - e[-1][0] > timeout:
        return 0.0
    t_last, c_last = e[-1]
    t_start = t_last - w
    j = max([i for i in range(len(e) - 1) if e[i][0] <= t_start], default=-1)
    if j < 0:
        rate = (c_last - e[0][1]) / (t_last - e[0][0]) if t_last > e[0][0] else 0.0
    elif e[j + 1][0] - e[j][0] > timeout:
        rate = (c_last - e[j + 1][1]) / (t_last - e[j + 1][0]) if t_last > e[j + 1][0] else 0.0
    else:
        (t_a, c_a), (t_b, c_b) = e[j], e[j + 1]
        rate = (c_last - (c_a + (c_b - c_a) * (t_start - t_a) / (t_b - t_a))) / w
    since = now - t_last
    return (1.0 if rate > 0 else -1.0) / since if since > 0.0 and abs(rate) * since > 1.0 else rate


def test_edge_rate_is_the_plain_estimate_exactly_on_random_edges():
    """Random counters (bursts, rests longer than the timeout, repeated edge times, restarts): every update
    and any window give exactly the plain indexed formula's value. Half the trials on a binary time grid,
    where window starts fall exactly on edge times; a quarter with a short history limit."""
    rng = np.random.default_rng(5)
    for trial in range(20):
        dt, us = (1e-3, 1e-6) if trial % 2 else (2.0 ** -10, 2.0 ** -12)
        r = EdgeRate(window_s=5 * dt, timeout_s=50 * dt, history_s=200 * dt, max_history=7 if trial % 4 == 1 else 8192)
        count, t_edge, now = 0, None, 0.0
        for k in range(600 if trial else 3000):              # trial 0: long enough to drop old records
            if trial == 0 and k == 2999:                      # ~1500 edges, the forgotten ones dropped on the way
                assert len(r._t) < 1000 and r._lo < 1024
            now += dt
            u = rng.random()
            if u < 0.5:                                       # counts in this period, the last edge inside it
                count += int(rng.integers(-3, 8))
                t_edge = now - float(rng.integers(0, 4 if trial % 2 == 0 else 1000)) * us
            elif u < 0.52 and t_edge is not None:             # another count at the same edge time
                count += 1
            elif u < 0.53 and trial:                          # the board restarts: edge times start over
                now, t_edge = dt, None
            elif u < 0.58:                                    # a rest longer than the timeout
                now += 60 * dt
            got = r.update(count, t_edge, now)
            assert got == _window_rate(r.edges, now, 5 * dt, 50 * dt)
            w = float(rng.choice([1, 4, 5, 20, 300])) * dt
            assert r.estimate(w) == _window_rate(r.edges, now, w, 50 * dt)


def test_edge_rate_by_hand():
    r = EdgeRate(window_s=5e-3, timeout_s=0.2)
    assert r.update(0, None, 0.0) == 0.0                 # no edge yet
    assert r.update(1, 0.0105, 0.011) == 0.0             # a single edge gives no rate
    assert r.update(2, 0.0205, 0.021) == pytest.approx(1 / 0.010)     # one count per 10 ms
    assert r.update(2, 0.0205, 0.041) == pytest.approx(1 / (0.041 - 0.0205))   # bounded while no edge
    assert r.update(2, 0.0205, 0.25) == 0.0              # timeout
    r.reset()
    for k in range(1, 40):                               # 7 counts per ms, edges just before each frame
        r.update(7 * k, k * 1e-3 - 3e-6, k * 1e-3)
    assert r.rate == pytest.approx(7000.0)
    assert r.estimate(window_s=0.02) == pytest.approx(7000.0)

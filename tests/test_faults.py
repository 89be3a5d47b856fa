"""Fault injection (machine/faults.py, plant_rt/faults.py, the sensor faults of plant_rt/sensors.py).

Parsing and its messages; then every plant, board and sensor kind applied to a real Plant / MockIOBoard /
SensorBoard with its physical consequence checked (sensor faults on the drivers' decoded readings); then the
controller timing faults.
"""

import math

import numpy as np
import pytest

from drivers.base import BoardIO
from drivers.memory import MemoryLink
from machine import boom, params
from machine import faults as F
from machine import layout as L
from machine.can import catalogue
from machine.catalogue import COUNTER_NAMES, SENSOR_NAMES, VALVE_NAMES
from machine.frames import ActuatorCommands
from plant_rt.board import MockIOBoard
from plant_rt.faults import FaultInjector
from plant_rt.plant import Plant, PlantConfig
from plant_rt.sensors import SensorBoard, SensorFault

P = params.load()
EXPECTED_KINDS = ("valve_stuck_closed valve_stuck_open valve_slow coil_no_boost coil_hold_lost sensor_bias sensor_gain "
               "sensor_noise sensor_stuck sensor_dropout sensor_spike sensor_drift encoder_missed_counts can_drop "
               "can_burst_loss can_delay can_duplicate can_reorder can_corrupt timing_jitter late_step skipped_step "
               "load_change line_leak tank_pressure").split()


def error(text_or_table, where="faults[2]"):
    with pytest.raises(F.FaultError) as exc:
        if isinstance(text_or_table, str):
            F.parse_cli(text_or_table)
        else:
            F.parse(text_or_table, where)
    assert isinstance(exc.value, params.ParameterError) and "\n" not in str(exc.value)
    return str(exc.value)


# ---- registry and parsing ----------------------------------------------------------------------------------
def test_faults_that_could_never_act_are_refused():
    with pytest.raises(F.FaultError, match="Sync is the lockstep protocol's own frame, never faulted"):
        F.parse_cli("can_drop:Sync@1")
    with pytest.raises(F.FaultError, match=r"bias: must be within \+-1e\+08 Pa for pressure.lift.A"):
        F.parse_cli("sensor_bias:pressure.lift.A@1,bias=1e300")
    with pytest.raises(F.FaultError, match=r"at_s: 100 s is not inside the run \(0 .. 1 s\)"):
        F.check_in_run([F.parse_cli("valve_stuck_closed:lift.PA.5@100")], 1.0)
    assert F.parse_cli("sensor_bias:pressure.lift.A@1,bias=1e6").params["bias"] == 1e6
    F.check_in_run([F.parse_cli("valve_stuck_closed:lift.PA.5@0.5")], 1.0)


def test_the_registry_has_the_25_kinds_and_their_targets():
    assert list(F.KINDS) == EXPECTED_KINDS
    for k in F.KINDS.values():
        assert k.where in F.WHERE and k.target in F.TARGET_KINDS and k.doc
        for group in k.one_of:
            assert all(any(p.name == n for p in k.params) for n in group)
    t = F.targets()
    assert t["valve"] == VALVE_NAMES and len(t["valve"]) == 66
    assert t["valve"][3] == "lift.PA.3" and t["valve"][47] == "tilt.BT.5" and t["valve"][48] == "dhpms.1.A"
    assert t["dvs_valve"] == VALVE_NAMES[:48]
    assert t["sensor"] == SENSOR_NAMES and t["counter"] == COUNTER_NAMES
    assert set(t["can"]) == {"*"} | {f.name for f in catalogue.FRAMES} - {"Sync", "SyncAck"}
    text = F.describe_kinds()
    for k in F.KINDS.values():
        assert f"\n{k.name}  [{k.where}]" in text
        assert all(f"    {p.name}" in text for p in k.params)
    assert "pressure.lift.A: Pa" in text and "MeasPressCount (0x200)" in text


def test_a_table_is_checked_and_completed():
    f = F.parse({"kind": "valve_slow", "target": "dhpms.6.T", "at_s": 2, "until_s": 5.5, "extra_delay_ms": 3},
                "faults[4]")
    assert (f.kind, f.target, f.at_s, f.until_s, dict(f.params), f.index) == \
        ("valve_slow", "dhpms.6.T", 2.0, 5.5, {"extra_delay_ms": 3.0}, 4)
    assert F.parse({"kind": "can_drop", "target": 256, "at_s": 0}).target == "ValveCommand"
    assert F.parse({"kind": "can_drop", "target": "0x201", "at_s": 0}).params == {"probability": 1.0}
    assert F.parse({"kind": "load_change", "at_s": 1, "mass_kg": 0}).target == "load"
    assert F.parse({"kind": "skipped_step", "at_s": 1}).target == "motion"
    assert F.parse({"kind": "line_leak", "line": 2, "at_s": 1, "conductance_m3_s_Pa": 1e-11}).target == "line.B"
    assert F.parse({"kind": "line_leak", "target": "lift", "at_s": 1, "conductance_m3_s_Pa": 1e-11}).target == "line.A"
    assert F.validate({"kind": "sensor_stuck", "target": "encoder.tilt", "at_s": 0}, "faults[0]") is None


def test_error_messages_name_the_field_and_what_exists():
    msg = error({"kind": "valve_stuck_closed", "target": "lift.PA.7", "at_s": 1})
    assert msg.startswith("faults[2].target: unknown valve 'lift.PA.7'; valves: lift.PA.0 .. tilt.BT.5, "
                          "dhpms.1.A .. dhpms.6.T (did you mean 'lift.PA.")
    msg = error({"kind": "valve_stuck_closd", "target": "lift.PA.1", "at_s": 1})
    assert msg.startswith("faults[2].kind: unknown fault kind 'valve_stuck_closd' (did you mean "
                          "'valve_stuck_closed'?); kinds: valve_stuck_closed, ") and "tank_pressure" in msg
    msg = error({"kind": "sensor_bias", "target": "pressure.lft.A", "at_s": 1, "bias": 1.0})
    assert "unknown sensor 'pressure.lft.A'" in msg and "coil.lift.PA.0 .. coil.tilt.BT.5" in msg
    assert "did you mean 'pressure.lift.A'" in msg
    msg = error({"kind": "can_drop", "target": "ValveComand", "at_s": 1})
    assert "unknown CAN message 'ValveComand'" in msg and "ValveCommand (0x100)" in msg and "did you mean" in msg
    assert "unknown CAN message '0x7ff'" in error({"kind": "can_drop", "target": "0x7ff", "at_s": 1})
    assert "unknown DVS valve 'dhpms.1.A'" in error({"kind": "coil_no_boost", "target": "dhpms.1.A", "at_s": 1})
    assert error({"kind": "valve_slow", "target": "lift.PA.1", "at_s": 1, "extra_delay": 5}) == (
        "faults[2].extra_delay: not a parameter of valve_slow; parameters: extra_delay_ms "
        "(did you mean 'extra_delay_ms'?)")
    assert error({"kind": "valve_slow", "target": "lift.PA.1", "at_s": 1}).startswith(
        "faults[2].extra_delay_ms: missing")
    assert error({"kind": "valve_slow", "target": "lift.PA.1", "at_s": 1, "extra_delay_ms": -2}) == (
        "faults[2].extra_delay_ms: must be within 0 < extra_delay_ms <= 1000 ms; got -2.0")
    assert "must be a finite number; got 'fast'" in error(
        {"kind": "valve_slow", "target": "lift.PA.1", "at_s": 1, "extra_delay_ms": "fast"})
    assert "must be an integer" in error({"kind": "can_corrupt", "target": "ValveCommand", "at_s": 1, "bytes": 1.5})
    assert error({"kind": "valve_stuck_open", "target": "lift.PA.1", "at_s": 5, "until_s": 2}) == (
        "faults[2].until_s: must be after at_s = 5 s; got 2")
    assert "faults[2].at_s: must be >= 0 s" in error({"kind": "valve_stuck_open", "target": "lift.PA.1", "at_s": -1})
    assert "faults[2].at_s: missing" in error({"kind": "valve_stuck_open", "target": "lift.PA.1"})
    assert "faults[2].target: missing; line_leak acts on a supply line" in error(
        {"kind": "line_leak", "at_s": 1, "conductance_m3_s_Pa": 1e-11})
    assert "needs exactly one of every_s or probability; got none" in error(
        {"kind": "sensor_spike", "target": "torque.shaft", "at_s": 1, "amplitude": 5.0})
    assert "got every_s, probability" in error({"kind": "sensor_spike", "target": "torque.shaft", "at_s": 1,
                                                "amplitude": 5.0, "every_s": 1, "probability": 0.1})
    assert "faults[2].at_Pa: missing; line_leak needs flow_l_min+at_Pa together" in error(
        {"kind": "line_leak", "target": "line.A", "at_s": 1, "flow_l_min": 2})
    assert "faults[2].jitter_ms: must be <= delay_ms" in error(
        {"kind": "can_delay", "target": "ValveCommand", "at_s": 1, "delay_ms": 1, "jitter_ms": 2})
    assert "faults[2]: a fault must be a table" in error(["valve_slow"])


def test_command_line_syntax():
    f = F.parse_cli("valve_stuck_closed:lift.PA.3@2.0-5.0", index=7)
    assert (f.kind, f.target, f.at_s, f.until_s, f.index) == ("valve_stuck_closed", "lift.PA.3", 2.0, 5.0, 7)
    f = F.parse_cli("can_delay:0x200@2e-3-4,delay_ms=2,jitter_ms=0.5")
    assert (f.target, f.at_s, f.until_s, dict(f.params)) == ("MeasPressCount", 0.002, 4.0,
                                                             {"delay_ms": 2.0, "jitter_ms": 0.5})
    f = F.parse_cli("load_change@3,mass_kg=250")
    assert (f.target, f.until_s, f.params["mass_kg"]) == ("load", None, 250.0)
    f = F.parse_cli("line_leak@1,line=tilt,flow_l_min=2,at_Pa=10e6")
    assert f.target == "line.B" and F.leak_conductance(f.params) == pytest.approx(2 / 60000 / 10e6)
    f = F.parse_cli("can_burst_loss:*@1,frames=3,every_s=0.25")
    assert f.params == {"frames": 3, "every_s": 0.25}
    for text in ("valve_slow:dhpms.2.A@1.25,extra_delay_ms=3", "sensor_spike:pressure.lift.A@0.001-2,amplitude=2e6,"
                 "probability=0.01", "skipped_step:io@4.02,count=2,every_s=1",
                 "can_drop:ValveCommand@0-1,probability=0.123456789"):
        f = F.parse_cli(text)
        assert F.parse_cli(str(f)) == f                       # str(fault) is its --fault text ...
        assert F.parse(f.to_table()) == f                     # ... and to_table() its scenario table
    assert error("valve_stuck_closed:lift.PA.7@2").startswith(
        "--fault 'valve_stuck_closed:lift.PA.7@2': target: unknown valve 'lift.PA.7'; valves: lift.PA.0 .. tilt.BT.5")
    assert "expected KIND[:TARGET]@AT[-UNTIL][,NAME=VALUE...]" in error("valve_stuck_closed lift.PA.3 at 2")
    assert "expected KIND" in error("valve_stuck_closed:lift.PA.3@soon")
    assert "parameter 'extra' must be NAME=VALUE" in error("valve_slow:lift.PA.3@2,extra")
    assert "until_s goes in the KIND:TARGET@AT-UNTIL part" in error("valve_stuck_open:lift.PA.3@2,until_s=3")
    assert "until_s: must be after at_s" in error("valve_stuck_open:lift.PA.3@2-1")
    faults = F.parse_all([{"kind": "sensor_stuck", "target": "encoder.lift", "at_s": 0}],
                         ["tank_pressure@1,gauge_Pa=1e6"])
    assert [f.index for f in faults] == [0, 1] and faults[1].target == "tank"
    assert "faults[0].kind: missing" in error({"target": "x"}, "faults[0]")


# ---- the plant side ----------------------------------------------------------------------------------------
def board_of(load_kg=100.0, seed=1, **config):
    return MockIOBoard(Plant(PlantConfig(load_kg=load_kg, **config), P), SensorBoard(P, seed))


def command(board, on=(), dhpms_mode=None):
    cmd = ActuatorCommands()
    cmd.valves_on[[F.VALVE_NAMES.index(v) for v in on]] = True
    cmd.dhpms_mode[:] = board.commands.dhpms_mode if dhpms_mode is None else dhpms_mode
    board.apply(cmd)


def run(board, injector, periods, each=None):
    """Step ``periods`` I/O periods with the injector; returns the events and ``each(k)``'s values."""
    events, values = [], []
    for k in range(periods):
        events += injector.before_period()
        board.step()
        if each is not None:
            values.append(each(k))
    return events, np.array(values)


def opening(board, name):
    i = F.VALVE_NAMES.index(name)
    return board.plant.s[L.S_DV_Y + i] if i < L.N_DVS else board.plant.s[L.S_DH_Y + i - L.N_DVS]


def test_stuck_valves_ignore_their_commands_and_heal():
    b = board_of()
    faults = F.parse_all(cli=["valve_stuck_closed:lift.PA.3@0-0.05", "valve_stuck_open:lift.PB.2@0-0.05",
                              "valve_stuck_closed:dhpms.1.T@0-0.05", "valve_stuck_open:dhpms.2.A@0-0.05"])
    inj = FaultInjector(faults, b.plant, b)
    command(b, on=["lift.PA.3"])                            # PA.3 on, PB.2 off; DHPMS idle: T open, A closed
    names = ("lift.PA.3", "lift.PB.2", "dhpms.1.T", "dhpms.2.A")
    events, y = run(b, inj, 80, lambda k: [opening(b, n) for n in names])
    assert [(e.kind, e.edge) for e in events[:4]] == [(f.kind, "start") for f in faults]
    assert np.all(y[:50] == [0.0, 1.0, 0.0, 1.0])             # while the faults last
    assert np.all(y[-1] == [1.0, 0.0, 1.0, 0.0])              # healed: the commands act again
    assert [e.edge for e in events[4:]] == ["end"] * 4 and events[4].t == pytest.approx(0.05)
    assert np.all(b.plant.u[L.U_STUCK:L.U_STUCK + 66] == -1.0) and inj.active() == []


def test_a_slow_valve_switches_later_by_the_extra_delay():
    def first_open(spec):
        b = board_of()
        inj = FaultInjector([F.parse_cli(spec)] if spec else [], b.plant, b)
        command(b, on=["tilt.BT.0"])
        _, y = run(b, inj, 40, lambda k: opening(b, "tilt.BT.0"))
        return np.argmax(y > 0.0), np.argmax(y >= 1.0)

    healthy, slow = first_open(None), first_open("valve_slow:tilt.BT.0@0,extra_delay_ms=7")
    assert slow[0] - healthy[0] in (7, 8) and slow[1] - healthy[1] in (6, 7, 8)


def test_coil_driver_faults():
    b = board_of()
    inj = FaultInjector(F.parse_all(cli=["coil_no_boost:lift.AT.1@0", "coil_hold_lost:lift.AT.2@0.03"]), b.plant, b)
    command(b, on=["lift.AT.1", "lift.AT.2"])
    io = BoardIO(MemoryLink(b))
    i1, i2 = F.VALVE_NAMES.index("lift.AT.1"), F.VALVE_NAMES.index("lift.AT.2")
    _, rec = run(b, inj, 60, lambda k: [opening(b, "lift.AT.1"), opening(b, "lift.AT.2"),
                                        io.valves.currents()[i1], b.plant.s[L.S_LATCH + i2]])
    coil = P["dvs"]["coil"]
    assert rec[:, 0].max() == 0.0 and rec[:, 2].max() < coil["i_pull_A"]        # no boost: never opens
    assert rec[25, 1] == 1.0 and rec[-1, 1] == 0.0 and rec[-1, 3] == 0.0         # open and held, then dropped out
    assert b.coils.no_boost[i1] and b.coils.hold_lost[i2]


def test_a_stuck_open_valve_under_300_kg_is_survived_with_the_reliefs():
    crack = max(P["cylinders"]["relief"]["crack_Pa"], P["supply"]["relief"]["crack_Pa"])
    for valve, relief in (("lift.AT.5", False), ("lift.PA.5", True)):
        b = board_of(load_kg=300.0, line_gauge_Pa=14e6)
        inj = FaultInjector([F.parse_cli(f"valve_stuck_open:{valve}@0.1")], b.plant, b)

        def peak(k):
            c = b.plant.cylinders()
            return max(c["pA"].max(), c["pB"].max(), b.plant.s[L.S_P_LINE:L.S_P_LINE + 2].max())

        _, p = run(b, inj, 2500, peak)
        assert np.isfinite(b.plant.s).all() and np.isfinite(p).all()
        assert p.max() < 1.1 * crack                                             # the reliefs bound it
        assert (b.plant.s[L.S_RELIEF + 1] > 0.0) == relief
        assert opening(b, valve) == 1.0


def test_load_change_moves_the_holding_pressure_and_is_restored():
    b = board_of(load_kg=100.0)
    inj = FaultInjector([F.parse_cli("load_change@0.1-1.6,mass_kg=250")], b.plant, b)
    aa, ab = b.plant.prm[L.P_AA], b.plant.prm[L.P_AB]

    def force(k):
        c = b.plant.cylinders()
        return [c["pA"][0] * aa - c["pB"][0] * ab, b.plant.state.load_mass]

    events, rec = run(b, inj, 2000, force)
    s = b.plant.s
    static = [boom.static_cylinder_forces(P, s[L.S_Q], s[L.S_Q + 1], m)[0] for m in (100.0, 250.0)]
    fr = P["cylinders"]["friction"]
    fs = [fr["Fs_N"] + fr["load_coefficient"] * abs(f) for f in static]       # static friction, eq. 6 + load term
    assert rec[50, 1] == 100.0 and rec[1000, 1] == 250.0 and rec[-1, 1] == 100.0
    assert abs(rec[1000:1550, 0].mean() - static[1]) < fs[1]                  # the pull grew by 150 kg's share
    assert abs(rec[50:99, 0].mean() - static[0]) < fs[0]
    assert events[0].details["was"] == 100.0 and events[0].details["now"] == 250.0
    assert events[1].edge == "end" and events[1].details["now"] == 100.0


def test_a_line_leak_loses_conductance_times_pressure():
    for supply, line in (("independent", 1), ("common", 0)):
        healthy, b = (board_of(line_gauge_Pa=10e6, supply=supply) for _ in range(2))
        inj = FaultInjector([F.parse_cli("line_leak:line.B@0.02,flow_l_min=2,at_Pa=10e6")], b.plant, b)
        g = 2.0 / 60000.0 / 10e6
        run(b, inj, 20)
        healthy.plant.step(20)
        w0, wh0, leaked0 = b.plant.s[L.S_W_LINE + line], healthy.plant.s[L.S_W_LINE + line], b.plant.s[L.S_W_LEAK]
        _, dp = run(b, inj, 50, lambda k: b.plant.s[L.S_P_LINE + line] - b.plant.u[L.U_TANK])
        healthy.plant.step(50)
        expected = g * dp.mean() * 0.05
        assert b.plant.s[L.S_W_LEAK] - leaked0 == pytest.approx(expected, rel=0.01)
        lost = (wh0 - healthy.plant.s[L.S_W_LINE + line]) - (w0 - b.plant.s[L.S_W_LINE + line])
        assert -lost == pytest.approx(expected, rel=0.01)                       # the line's oil went to the leak
        assert b.plant.energy()["losses"]["line_leak"] > 0.0
        assert b.plant.u[L.U_LEAK + line] == pytest.approx(g) and b.plant.u[L.U_LEAK + 1 - line] == 0.0


def test_tank_pressure_change_is_read_by_the_tank_transducer():
    b = board_of()
    io = BoardIO(MemoryLink(b))
    inj = FaultInjector([F.parse_cli("tank_pressure@0.01-0.03,gauge_Pa=1.5e6")], b.plant, b)
    _, p = run(b, inj, 40, lambda k: io.pressures.read("pressure.tank"))
    tank = P["supply"]["tank"]["gauge_Pa"]
    assert abs(p[5] - tank) < 20e3 and abs(p[25] - 1.5e6) < 20e3 and abs(p[-1] - tank) < 20e3


# ---- sensor faults on the drivers' readings ----------------------------------------------------------------
class Twin:
    """Two sensor boards (same seed) on one plant: the faulted one in the board, a healthy one beside it."""

    def __init__(self, faults, load_kg=100.0, moving=False, seed=3, **board_kw):
        """``moving``: lift B opened to tank, so that the load pulls the lift cylinder out slowly."""
        self.board = board_of(load_kg=load_kg, seed=seed, **board_kw)
        self.healthy = MockIOBoard(self.board.plant, SensorBoard(P, seed))
        self.io, self.io_h = BoardIO(MemoryLink(self.board)), BoardIO(MemoryLink(self.healthy))
        self.inj = FaultInjector(faults, self.board.plant, self.board, seed=5)
        if moving:
            command(self.board, on=["lift.BT.1"])

    def run(self, periods, read):
        out = []
        for _ in range(periods):
            self.inj.before_period()
            self.board.step()
            self.healthy.raw = self.healthy.sensors.sample(self.board.plant)
            out.append((read(self.io), read(self.io_h)))
        return np.array(out)


def test_pressure_bias_gain_noise_stuck_drift_and_dropout():
    faults = F.parse_all(cli=["sensor_bias:pressure.tilt.A@0.01,bias=2e5", "sensor_gain:pressure.lift.B@0.01,gain=1.1",
                              "sensor_noise:pressure.tank@0.01,sigma=1e5", "sensor_stuck:pressure.lift.A@0.01",
                              "sensor_drift:pressure.line.A@0.01,rate=1e6", "sensor_dropout:pressure.line.B@0.01-0.3"])
    tw = Twin(faults, moving=True, line_gauge_Pa=10e6)
    r = tw.run(400, lambda io: io.pressures.read_array())
    bad, ok = r[:, 0], r[:, 1]
    d = bad - ok
    q = 25e6 / 2 ** 15                                                    # one ADC code in Pa
    assert np.array_equal(d[:9], np.zeros((9, 7)))                       # nothing before 10 ms
    assert np.all(np.abs(d[20:, 4] - 2e5) <= q)                           # bias
    assert np.allclose(bad[20:, 3], 1.1 * ok[20:, 3], atol=4e3)           # gain (x the 5 kPa noise too), lift B moving
    assert np.std(d[20:, 6]) == pytest.approx(1e5, rel=0.12)             # noise
    assert np.all(bad[20:, 2] == bad[12, 2]) and ok[12, 2] > 1e6 and ok[-1, 2] < 0.1e6   # stuck while the truth moves
    t = (np.arange(400) + 1) * 1e-3
    assert np.allclose(d[50:, 0], 1e6 * (t[50:] - t[10]), atol=2 * q)    # drift: 1 MPa/s from the start
    assert np.all(bad[12:299, 1] == 0.0) and ok[12:299, 1].min() > 9e6   # no signal: 0 V = 0 bar ...
    assert np.array_equal(d[305:, 1], np.zeros(95))                       # ... then the signal is back
    assert np.array_equal(d[:, 5], np.zeros(400))                         # tilt B is healthy


def test_dropout_of_a_pt100_a_torque_flange_and_the_speed_pick_up():
    faults = F.parse_all(cli=["sensor_dropout:temperature.oil.tank@0.01", "sensor_dropout:torque.shaft@0.01",
                              "sensor_dropout:speed.shaft@0.01"])
    tw = Twin(faults)
    r = tw.run(60, lambda io: [io.thermometers.temperature("temperature.oil.tank"), io.torque_speed.torque(),
                               io.torque_speed.travelled()])
    bad, ok = r[:, 0], r[:, 1]
    assert abs(ok[-1, 0] - 28.0) < 0.5 and bad[-1, 0] > 800.0          # open RTD: full-scale code (400 ohm)
    assert np.all(bad[12:, 1] == 0.0) and abs(ok[-1, 1]) > 1.0        # 0 V: 0 N m
    assert np.all(bad[12:, 2] == bad[11, 2]) and ok[-1, 2] > ok[11, 2]  # no pulses: the count stands


def test_spikes_every_period_and_by_probability():
    faults = F.parse_all(cli=["sensor_spike:torque.shaft@0.005,amplitude=50,every_s=0.1",
                              "sensor_spike:pressure.tank@0,amplitude=-2e5,probability=0.05"])
    tw = Twin(faults)
    r = tw.run(1000, lambda io: [io.torque_speed.torque(), io.pressures.read("pressure.tank")])
    d = r[:, 0] - r[:, 1]
    spikes = np.nonzero(np.abs(d[:, 0]) > 25)[0]
    assert list(spikes) == [5 + 100 * k for k in range(10)]              # at 5 ms, then every 100 ms
    assert np.all(np.abs(d[spikes, 0] - 50) < 1) and np.all(np.abs(np.delete(d[:, 0], spikes)) < 1e-9)
    n = np.count_nonzero(np.abs(d[:, 1] + 2e5) < 1e3)
    assert np.count_nonzero(np.abs(d[:, 1]) > 1e3) == n and 25 <= n <= 80   # 5 % of 1000 samples
    again = Twin(faults).run(1000, lambda io: io.pressures.read("pressure.tank"))
    assert np.array_equal(again[:, 0], r[:, 0, 1])                       # seeded: the same spikes


def test_encoder_dropout_freezes_the_count_and_missed_counts_lose_a_fraction():
    faults = F.parse_all(cli=["sensor_dropout:encoder.lift@0.1-0.2",
                              "encoder_missed_counts:encoder.tilt@0,probability=0.25"])
    tw = Twin(faults, load_kg=300.0)
    command(tw.board, on=["lift.BT.1", "tilt.AT.5", "tilt.PB.5"])   # lift pulled out by the load, tilt retracts
    r = tw.run(400, lambda io: [io.encoders.counts("encoder.lift"), io.encoders.counts("encoder.tilt")])
    bad, ok = r[:, 0, 0], r[:, 1, 0]
    assert np.array_equal(bad[:100], ok[:100])
    assert np.all(bad[100:200] == bad[99]) and ok[199] - ok[99] > 50          # frozen while the cylinder moves
    assert np.array_equal(bad[200:], ok[200:] - (ok[199] - ok[99]))           # counts again; the missed stay lost
    tilt_bad, tilt_ok = -r[-1, 0, 1], -r[-1, 1, 1]
    lost = tilt_ok - tilt_bad
    assert tilt_ok > 500 and abs(lost - 0.25 * tilt_ok) < 4 * math.sqrt(tilt_ok * 0.25 * 0.75)


def test_overlapping_faults_combine_and_restore_the_healthy_state():
    b = board_of()
    faults = F.parse_all(cli=["sensor_bias:pressure.lift.A@0-0.02,bias=1e5",
                              "sensor_gain:pressure.lift.A@0.01-0.03,gain=2",
                              "valve_stuck_open:lift.AT.0@0-0.02", "valve_stuck_closed:lift.AT.0@0.01-0.03"])
    inj = FaultInjector(faults, b.plant, b)
    seen = []
    for k in range(40):
        inj.before_period()
        seen.append((b.sensors.faults["pressure.lift.A"], b.plant.u[L.U_STUCK + 6]))
        b.step()
    assert seen[5] == (SensorFault(bias=1e5), 1.0)
    assert seen[15] == (SensorFault(bias=1e5, gain=2.0), 0.0)            # the later fault wins the valve
    assert seen[25] == (SensorFault(gain=2.0), 0.0)
    assert seen[35] == (SensorFault(), -1.0)


def test_faults_are_checked_against_the_machine():
    b = board_of(valves="proportional")
    with pytest.raises(F.FaultError, match="proportional valves"):
        FaultInjector([F.parse_cli("valve_stuck_open:lift.PA.1@0")], b.plant, b)
    FaultInjector([F.parse_cli("valve_stuck_open:dhpms.1.A@0")], b.plant, b)
    with pytest.raises(F.FaultError, match="need the I/O board"):
        FaultInjector([F.parse_cli("coil_no_boost:lift.PA.1@0")], b.plant)
    inj = FaultInjector(F.parse_all(cli=["can_drop:ValveCommand@0", "skipped_step@0"]), b.plant, b)
    assert inj.faults == [] and inj.before_period() == []


def test_sensor_board_fault_fields_are_checked():
    board = SensorBoard(P, seed=0)
    with pytest.raises(ValueError, match="counter inputs only"):
        board.inject("pressure.tank", missed_counts=0.1)
    with pytest.raises(ValueError):
        board.inject("pressure.tank", spike=1.0, spike_every_s=0.1, spike_probability=0.1)
    with pytest.raises(ValueError):
        board.inject("encoder.lift", missed_counts=1.5)
    assert board.inject("encoder.lift", missed_counts=0.5).missed_counts == 0.5


# ---- controller timing -------------------------------------------------------------------------------------
def steps(tf, n=200, dt=0.02):
    return [(k * dt, tf.skip_step(k * dt), tf.delay_s(k * dt)) for k in range(n)]


def test_skipped_and_late_steps():
    faults = F.parse_all(cli=["skipped_step@1.0-3.0,count=2,every_s=1", "late_step@0.5,late_ms=4",
                              "skipped_step:io@0,count=5"])
    tf = F.TimingFaults(faults, seed=0)
    out = steps(tf)
    skipped = [round(t, 3) for t, s, _ in out if s]
    assert skipped == [1.0, 1.02, 2.0, 2.02]                  # 2 steps every second, inside [1, 3)
    late = [(round(t, 3), d) for t, _, d in out if d > 0]
    assert late == [(0.5, pytest.approx(4e-3))]
    ev = tf.take_events()
    assert [(e.kind, e.edge, round(e.t, 2)) for e in ev] == [
        ("late_step", "start", 0.5), ("skipped_step", "start", 1.0), ("skipped_step", "end", 3.0)]
    assert ev[-1].details == {"steps": 4} and tf.take_events() == []
    io = F.TimingFaults(faults, loop="io")
    assert [io.skip_step(k * 1e-3) for k in range(7)] == [True] * 5 + [False] * 2


def test_timing_jitter_is_half_normal_and_seeded():
    faults = [F.parse_cli("timing_jitter@1-3,sigma_us=200")]
    d = np.array([x[2] for x in steps(F.TimingFaults(faults, seed=4), n=5000, dt=1e-3)])
    assert np.all(d[:1000] == 0.0) and np.all(d[3000:] == 0.0) and np.all(d[1000:3000] > 0.0)
    assert d[1000:3000].mean() == pytest.approx(200e-6 * math.sqrt(2 / math.pi), rel=0.06)
    again = np.array([x[2] for x in steps(F.TimingFaults(faults, seed=4), n=5000, dt=1e-3)])
    other = np.array([x[2] for x in steps(F.TimingFaults(faults, seed=5), n=5000, dt=1e-3)])
    assert np.array_equal(d, again) and not np.array_equal(d, other)
    with pytest.raises(F.FaultError, match="loops: motion, io"):
        F.TimingFaults(faults, loop="dhpms")

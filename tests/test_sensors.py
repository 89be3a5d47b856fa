"""The sensor board (plant_rt/sensors.py): raw codes computed by hand from machine/data/sensors.toml.

A stub plant (time, state and input arrays, cylinder positions) drives the board where exact inputs are
needed; the real plant is used in tests/test_drivers.py.
"""

import math
from dataclasses import fields

import numpy as np
import pytest
from scipy import signal

from machine import layout as L
from machine import params
from machine.catalogue import COIL_NAMES, SENSOR_NAMES, SENSOR_UNITS
from machine.frames import RawFrame
from plant_rt.sensors import SensorBoard, SensorFault

P = params.load()
S = P["sensors"]
T = P["simulation"]["integration"]["io_period_s"]
LSB_V = 20.0 / 2 ** 16                      # DS1103: 16 bits over -10..+10 V
Q_PA = LSB_V * 25e6 / 10.0                  # one code in Pa: 250 bar over 10 V -> 250 bar / 2^15


class StubPlant:
    """Just what the board reads: t, s, u (machine.layout) and piston_positions()."""

    def __init__(self):
        self.s = np.zeros(L.N_STATE)
        self.u = np.zeros(L.N_INPUT)
        self.x = np.array([0.30, 0.20])

    @property
    def t(self):
        return float(self.s[L.S_T])

    def piston_positions(self):
        return float(self.x[0]), float(self.x[1])

    def tick(self, dt=T):
        self.s[L.S_T] += dt


def quiet(**more):
    """Parameters without noise (plus overrides)."""
    o = {"sensors.pressure.noise_sigma_Pa": 0.0, "sensors.torque.noise_sigma_Nm": 0.0,
         "sensors.temperature.noise_sigma_C": 0.0, "sensors.coil_current.noise_sigma_A": 0.0}
    o.update(more)
    return params.load(o)


def pressure_code(p):
    """Trafag 0..250 bar -> 0..10 V (clamped 0..10.5 V) -> DS1103 16-bit two's complement, by hand."""
    v = min(max(p / 25e6 * 10.0, 0.0), 10.5)
    return int(min(max(round((v + 10.0) / LSB_V), 0), 65535)) - 32768


def set_pressures(plant, values):
    plant.s[L.S_P_LINE:L.S_P_LINE + 2] = values[0:2]
    plant.s[L.S_P_CYL:L.S_P_CYL + 4] = values[2:6]
    plant.u[L.U_TANK] = values[6]


def test_catalogue_names_and_order():
    assert len(SENSOR_NAMES) == 7 + 2 + 2 + 2 + 2 + 48 == len(set(SENSOR_NAMES))
    assert SENSOR_NAMES[:17] == ("pressure.line.A", "pressure.line.B", "pressure.lift.A", "pressure.lift.B",
                                 "pressure.tilt.A", "pressure.tilt.B", "pressure.tank", "encoder.lift",
                                 "encoder.tilt", "flow.line.A", "flow.line.B", "torque.shaft", "speed.shaft",
                                 "temperature.oil.tank", "temperature.oil.return", "coil.lift.PA.0", "coil.lift.PA.1")
    for a, act in enumerate(("lift", "tilt")):
        for d, dfcu in enumerate(("PA", "AT", "PB", "BT")):
            for k in range(6):
                assert COIL_NAMES[a * 24 + d * 6 + k] == f"coil.{act}.{dfcu}.{k}"
    assert set(SENSOR_UNITS) == set(SENSOR_NAMES)


def test_datasheet_consistent_with_the_driver_stage():
    assert S["diagnosis"]["coil"]["boost_s"] == P["dvs"]["coil"]["boost_s"]
    assert S["diagnosis"]["coil"]["pull_in_min_A"] == P["dvs"]["coil"]["i_pull_A"]
    assert max(S["temperature"]["oil_C"]) <= 30.0 and min(S["temperature"]["oil_C"]) >= 25.0   # section 5.4.2


def test_pressure_codes_by_hand_including_saturation():
    plant, board = StubPlant(), SensorBoard(quiet(), seed=0)
    values = [10e6, 0.0, 12.345e6, 24.99e6, -0.9e5, 30e6, 0.3e6]   # cavitation reads 0 V, > FS saturates
    set_pressures(plant, values)
    f = board.sample(plant)
    assert isinstance(f, RawFrame) and f.pressure_code.dtype == np.int16
    assert f.pressure_code.tolist() == [pressure_code(p) for p in values]
    assert f.pressure_code[4] == 0 and f.pressure_code[5] == 32767     # 0 V; the +-10 V ADC clips at 10 V
    assert f.t_us == 0 and f.seq == 0


def test_one_code_is_250_bar_over_2_to_15():
    plant, board = StubPlant(), SensorBoard(quiet(), seed=0)
    assert Q_PA == pytest.approx(25e6 / 2 ** 15)
    base = 1000.5 * Q_PA                              # mid-code: the next code lies exactly one step up
    codes = []
    for k in range(4):
        set_pressures(plant, [base + k * Q_PA] * 7)
        codes.append(int(board.sample(plant).pressure_code[0]))
        plant.tick()
    assert np.diff(codes).tolist() == [1, 1, 1]


def run_constant(seed, n, p=10e6, board=None):
    plant = StubPlant()
    board = board or SensorBoard(P, seed=seed)
    set_pressures(plant, [p] * 7)
    out = np.empty((n, 7))
    for k in range(n):
        out[k] = board.sample(plant).pressure_code
        plant.tick()
    return out


def test_pressure_noise_is_seeded_and_has_the_datasheet_sigma():
    a, b, c = run_constant(7, 200), run_constant(7, 200), run_constant(8, 200)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    n = 20000
    codes = run_constant(3, n)
    p = (codes + 32768) * LSB_V * 25e6 / 10.0 - 10.0 * 25e6 / 10.0
    sigma = S["pressure"]["noise_sigma_Pa"]
    expected = math.sqrt(sigma ** 2 + Q_PA ** 2 / 12.0)             # noise + uniform quantisation error
    assert np.std(p, axis=0) == pytest.approx(np.full(7, expected), rel=0.025)
    assert np.all(np.abs(p.mean(axis=0) - 10e6) < 4 * expected / math.sqrt(n) + Q_PA / 2)
    lag1 = [np.corrcoef(p[1:, i], p[:-1, i])[0, 1] for i in range(7)]
    assert np.all(np.abs(lag1) < 0.05)                                # white: added after the sensor's lag


@pytest.mark.parametrize("tau", [S["pressure"]["time_constant_s"], 5e-3])
def test_pressure_step_settles_with_the_configured_time_constant(tau):
    Pq = quiet(**{"sensors.pressure.time_constant_s": tau})
    plant, board = StubPlant(), SensorBoard(Pq, seed=0)
    n0, n, step = 5, 40, 10e6
    truth = np.where(np.arange(n) >= n0, step, 0.0)
    codes = []
    for k in range(n):
        set_pressures(plant, [truth[k]] * 7)
        codes.append(int(board.sample(plant).pressure_code[2]))
        plant.tick()
    # independent: the continuous first-order lag driven by the samples joined by straight lines
    t_fine = np.linspace(0.0, (n - 1) * T, (n - 1) * 100 + 1)
    u_fine = np.interp(t_fine, np.arange(n) * T, truth)
    _, y, _ = signal.lsim(([1.0], [tau, 1.0]), u_fine, t_fine)
    expected = [pressure_code(v) for v in y[::100]]
    assert np.max(np.abs(np.array(codes) - expected)) <= 1
    # after the step: the error decays by a = exp(-T / tau) per period (to within a code each)
    err = step - (np.array(codes[n0:n0 + 6]) * LSB_V) * 25e6 / 10.0
    a = math.exp(-T / tau)
    assert np.all(np.abs(err[2:] - a * err[1:-1]) <= (1 + a) * Q_PA / 2 + 1e-6)
    assert err[1] > 100 * Q_PA                      # a real lag, not lost in the quantisation


def test_encoder_counts_step_in_integers_and_follow_the_travel():
    plant, board = StubPlant(), SensorBoard(P, seed=4)
    res = S["encoder"]["drum_circumference_m"] / (S["encoder"]["pulses_per_rev"] * S["encoder"]["edges_per_pulse"])
    assert res == pytest.approx(20e-6)
    v = np.array([0.0137, -0.0041])                   # m/s; tilt retracts
    counts, edges, times = [], [], []
    for k in range(400):
        plant.x = np.array([0.30, 0.20]) + v * plant.t
        f = board.sample(plant)
        counts.append(f.encoder_count.astype(np.int64))
        edges.append(f.encoder_edge_us.copy())
        times.append(f.t_us)
        plant.tick()
    counts = np.array(counts)
    assert board.sample(plant).encoder_count.dtype == np.uint32
    signed = np.where(counts >= 2 ** 31, counts - 2 ** 32, counts)     # the tilt register wraps below 0
    assert counts[-1, 1] > 2 ** 31 and signed[-1, 1] < 0
    steps = np.diff(signed, axis=0)
    per_period = np.abs(v) * T / res
    assert np.all(np.abs(steps) >= np.floor(per_period)) and np.all(np.abs(steps) <= np.ceil(per_period))
    assert np.all(np.sign(steps[np.abs(steps) > 0]) == np.sign(v)[np.nonzero(np.abs(steps) > 0)[1]])
    travel = v * (len(counts) - 1) * T
    assert np.all(np.abs(signed[-1] * res - travel) < res)            # counts x scale = travel, within a count
    edges, times = np.array(edges), np.array(times)
    moved = np.diff(signed, axis=0) != 0
    assert np.all((edges[1:][moved] > times[:-1, None].repeat(2, 1)[moved] - 1)
                  & (edges[1:][moved] <= times[1:, None].repeat(2, 1)[moved]))


def test_flow_counts_integrate_the_dhpms_flow():
    plant, board = StubPlant(), SensorBoard(P, seed=5)
    res = S["flow"]["pulse_volume_m3"] / S["flow"]["edges_per_pulse"]
    q = np.array([20.0 / 60000.0, -3.0 / 60000.0])     # 20 l/min into line A, 3 l/min back from line B
    plant.s[L.S_QL_DH:L.S_QL_DH + 2] = q
    board.sample(plant)
    for _ in range(1000):
        plant.tick()
        f = board.sample(plant)
    c = f.flow_count.astype(np.int64)
    c = np.where(c >= 2 ** 31, c - 2 ** 32, c)
    assert np.all(np.abs(c * res - q * 1.0) < res)


def test_shaft_counts_and_reference_pulse():
    plant, board = StubPlant(), SensorBoard(P, seed=6)
    res = 2 * math.pi / (S["speed"]["pulses_per_rev"] * S["speed"]["edges_per_pulse"])
    omega = 1000 * 2 * math.pi / 60
    idx_seen = []
    for k in range(130):
        plant.s[L.S_THETA] = omega * plant.t
        f = board.sample(plant)
        if f.shaft_index_us >= 0:
            idx_seen.append((f.t_us, f.shaft_index_us, f.shaft_index_count, f.shaft_count))
        plant.tick()
    assert abs(f.shaft_count * res - omega * f.t_us * 1e-6) < res
    assert idx_seen and idx_seen[0][0] >= 60000                       # first mark after one turn (60 ms)
    t_mark = 2 * math.pi / omega                                     # the mark at index_angle 0 + 2 pi
    first = [s for s in idx_seen if s[1] < 100000][0]
    assert abs(first[1] * 1e-6 - t_mark) < 1e-6
    assert abs(first[2] * res - 2 * math.pi) < res
    last = idx_seen[-1]
    assert abs(last[1] * 1e-6 - 2 * t_mark) < 1e-6                   # the second turn's mark, 120 ms


def pt100(T):
    return 100.0 * (1 + 3.9083e-3 * T - 5.775e-7 * T ** 2)


def test_temperature_codes_of_the_pt100_at_28_C_update_every_20_ms():
    plant, board = StubPlant(), SensorBoard(quiet(), seed=0)
    f = board.sample(plant)
    assert f.temperature_code.tolist() == [round(pt100(28.0) / 400.0 * 2 ** 15)] * 2
    board = SensorBoard(P, seed=1)                                   # with noise: changes only every 20 ms
    codes = []
    for _ in range(100):
        codes.append(board.sample(plant).temperature_code.copy())
        plant.tick()
    change = np.nonzero(np.any(np.diff(np.array(codes), axis=0) != 0, axis=1))[0] + 1
    assert len(change) > 0 and np.all(change % 20 == 0)


def test_coil_current_codes():
    plant, board = StubPlant(), SensorBoard(quiet(), seed=0)
    plant.s[L.S_COIL_I:L.S_COIL_I + 48] = np.linspace(0.0, 4.0, 48)
    f = board.sample(plant)
    lsb = 5.0 / 4096
    assert f.coil_code.tolist() == [round(i / lsb) for i in np.linspace(0.0, 4.0, 48)]


def test_bias_gain_stuck_and_noise_faults_on_a_pressure():
    plant, board = StubPlant(), SensorBoard(quiet(), seed=0)
    set_pressures(plant, [10e6] * 7)
    assert board.sample(plant).pressure_code[2] == pressure_code(10e6)
    board.inject("pressure.lift.A", bias=0.5e6)            # acts on the measurand: through the lag
    for _ in range(5):
        plant.tick()
        f = board.sample(plant)
    assert f.pressure_code[2] == pressure_code(10.5e6)
    board.inject("pressure.lift.A", gain=1.1)                          # keeps the bias
    for _ in range(5):                                                   # the transducer's lag settles
        plant.tick()
        f = board.sample(plant)
    assert f.pressure_code[2] == pressure_code(11.5e6)
    assert f.pressure_code[3] == pressure_code(10e6)                    # the others are healthy
    board.inject("pressure.lift.A", stuck=True)
    set_pressures(plant, [5e6] * 7)
    for _ in range(5):
        plant.tick()
        f = board.sample(plant)
    assert f.pressure_code[2] == pressure_code(11.5e6) and f.pressure_code[3] == pressure_code(5e6)
    board.clear("pressure.lift.A")
    for _ in range(5):
        plant.tick()
        f = board.sample(plant)
    assert f.pressure_code[2] == pressure_code(5e6)
    assert board.faults["pressure.lift.A"] == SensorFault()
    board.inject("pressure.tank", noise=20e3)
    vals = []
    for _ in range(4000):
        plant.tick()
        vals.append(board.sample(plant).pressure_code.astype(float))
    vals = np.array(vals) * Q_PA
    assert np.std(vals[:, 6]) == pytest.approx(20e3, rel=0.05)
    assert np.std(vals[:, 0]) == 0.0


def test_an_injected_fault_leaves_the_other_sensors_noise_unchanged():
    a = SensorBoard(P, seed=11)
    b = SensorBoard(P, seed=11)
    b.inject("pressure.line.B", noise=1e5)
    ra, rb = run_constant(0, 50, board=a), run_constant(0, 50, board=b)
    others = [i for i in range(7) if i != 1]
    assert np.array_equal(ra[:, others], rb[:, others]) and not np.array_equal(ra[:, 1], rb[:, 1])


def test_a_stuck_encoder_loses_the_counts_it_missed():
    plant, board = StubPlant(), SensorBoard(P, seed=2)
    res = 20e-6
    v = 0.05

    def run(n):
        for _ in range(n):
            plant.tick()
            plant.x = np.array([0.30 + v * plant.t, 0.20])
            f = board.sample(plant)
        return int(f.encoder_count[0])

    board.sample(plant)
    c1 = run(100)
    board.inject("encoder.lift", stuck=True)
    assert run(100) == c1                                          # frozen
    board.clear("encoder.lift")
    c3 = run(100)
    missed = round(v * 0.1 / res)                                 # 100 ms of travel never counted
    assert abs(c3 - (round(v * 0.3 / res) - missed)) <= 1


class FixedLoss:
    """A fault generator whose binomial draw loses none (or all) of a counter's new edges."""

    def __init__(self, lose_all):
        self.lose_all, self.calls = lose_all, 0

    def binomial(self, n, p):
        self.calls += 1
        return n if self.lose_all else 0


def moving_frames(board, n=400):
    """Frames of a plant whose cylinders, flows and shaft all move (the shaft passes its reference mark)."""
    plant = StubPlant()
    frames = [board.sample(plant)]
    for _ in range(n):
        plant.tick()
        plant.x = np.array([0.30 + 0.05 * plant.t, 0.20 - 0.03 * plant.t])
        plant.s[L.S_QL_DH:L.S_QL_DH + 2] = (2e-4, -1e-4)
        plant.s[L.S_THETA] += 157.0 * T
        frames.append(board.sample(plant))
    return frames


def same_frames(fa, fb):
    return all(all(np.array_equal(getattr(a, k.name), getattr(b, k.name)) for k in fields(RawFrame))
               for a, b in zip(fa, fb))


@pytest.mark.parametrize("lose_all", [False, True])
def test_missed_counts_lose_exactly_the_edges_drawn(lose_all):
    # no edge lost: the healthy board's frames; every edge lost: the encoder reads as if stuck
    ref, board = SensorBoard(P, seed=8), SensorBoard(P, seed=8)
    ref.inject("encoder.lift", stuck=lose_all)
    rngs = {}
    for name in ("encoder.lift", "flow.line.A", "speed.shaft") if not lose_all else ("encoder.lift",):
        board.inject(name, missed_counts=0.5)
        board.set_fault_rng(name, rngs.setdefault(name, FixedLoss(lose_all)))
    fa, fb = moving_frames(ref), moving_frames(board)
    assert all(r.calls > 50 for r in rngs.values())
    assert same_frames(fa, fb)
    assert fb[-1].shaft_index_us > 0                                  # the shaft passed its reference mark
    moved = int(fb[-1].encoder_count[0]) - int(fb[0].encoder_count[0])
    assert moved == 0 if lose_all else abs(moved - 0.05 * 400 * T / 20e-6) <= 1   # 20 um per count


def test_encoder_bias_and_gain_act_on_the_position():
    plant, board = StubPlant(), SensorBoard(P, seed=2)
    board.sample(plant)
    board.inject("encoder.tilt", bias=1e-3)                         # the wire reads 1 mm longer
    plant.tick()
    c = int(board.sample(plant).encoder_count[1])
    assert abs(c - 50) <= 1
    board.inject("encoder.tilt", bias=0.0, gain=1.01)               # 1 % scale error on the travel
    plant.x = np.array([0.30, 0.30])
    plant.tick()
    c = int(board.sample(plant).encoder_count[1])
    assert abs(c - 0.1 * 1.01 / 20e-6) <= 1


def test_fault_requests_are_checked():
    board = SensorBoard(P, seed=0)
    with pytest.raises(KeyError):
        board.inject("pressure.boom.A", bias=1.0)
    with pytest.raises(TypeError):
        board.inject("pressure.tank", offset=1.0)
    with pytest.raises(ValueError):
        board.inject("pressure.tank", missed_counts=0.1)      # missed counts exist on counters only
    with pytest.raises(ValueError):
        board.inject("pressure.tank", noise=-1.0)
    with pytest.raises(TypeError):
        board.faults["pressure.tank"] = SensorFault(bias=1.0)       # read-only: go through inject()

"""Public API of the MBC: rates, inputs, outputs, variants, parameters."""

import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import pytest  # noqa: E402

from controllers.mbc import ActuatorMeasurement, MBCController, MBCOutput, Measurement, get_variant  # noqa: E402
from controllers.mbc.config import ConfigError  # noqa: E402
from machine import params  # noqa: E402

P = params.load()
CYL = P["cylinders"]["common"]
AA = math.pi / 4 * CYL["bore_m"] ** 2
AB = AA - math.pi / 4 * CYL["rod_m"] ** 2


def test_parameters_documented_values():
    m = P["mbc"]
    assert m["pressure"]["p_max_Pa"] == 15e6  # 7.2
    assert m["motion"]["v_start_m_s"] == 4e-3 and m["motion"]["v_stop_m_s"] == 2e-3  # 5.4, 7.1
    f = m["filters"]
    assert (f["lowpass_natural_frequency_rad_s"], f["lowpass_damping"]) == (10.0, 0.7)  # Table 2
    assert (f["nl_rate"], f["nl_increase_rate"]) == (1e-4, 3e-5)
    assert m["rates"]["signal_step_s"] == 1e-3 and m["rates"]["motion_step_s"] == 20e-3
    assert m["search"]["candidates_per_side"] == 5


def test_rates_20_and_40_ms_selectable():
    assert MBCController(P).motion_dt == 0.02
    assert MBCController(P, motion_dt=0.04).motion_dt == 0.04
    with pytest.raises(ConfigError):
        MBCController(P, motion_dt=0.03)
    assert MBCController(P).signal_dt == 1e-3


def test_variants_and_supply_names():
    for name, numbers in (("MBC_Orig", {"STOP": 0, "PTe": 1, "TPr": 2, "PPe": 3, "PPr": 4}),
                          ("MBC_TwoActMod", {"STOP": 0, "PTe": 1, "TPr": 2, "PPe": 3, "PPr": 4})):
        assert dict(get_variant(name).numbering) == numbers
    pt = get_variant("MBC_PresTankMod")
    assert dict(pt.numbering) == {"PPe": 4, "TPe": 3, "TTe": 2, "PTe": 1, "STOP": 0, "TPr": -1,
                                  "TTr": -2, "PTr": -3, "PPr": -4}
    assert "PPe" not in pt.modes_ext and "PPr" not in pt.modes_ret  # 6.1.8: +-4 not used
    with pytest.raises(ValueError):
        MBCController(P, "MBC_Other")
    with pytest.raises(ValueError):
        MBCController(P, supply="both")


def test_inputs_accepted_forms_and_output_record():
    c = MBCController(P)
    m = ActuatorMeasurement(pS=5e6, pT=0.0, pA=4e6, pB=1e6, v=0.0)
    c.process(Measurement(m, m), 0.0)
    c.process({"lift": m, "tilt": (5e6, 0.0, 4e6, 1e6)}, 0.001)
    c.process([{"pS": 5e6, "pT": 0.0, "pA": 4e6, "pB": 1e6}, m], 0.002)
    o = c.step({"lift": 0.0, "tilt": 0.0}, 0.02)
    assert isinstance(o, MBCOutput) and o.t == 0.02
    assert o.lift.states == (0, 0, 0, 0)
    rec = o.to_record()
    for key in ("t", "lift.uPA", "lift.uAT", "lift.uPB", "lift.uBT", "tilt.mode_target", "tilt.mode_actual",
                "lift.pS_ref", "lift.pA_ref", "lift.pB_ref", "lift.pA_est", "lift.pB_est", "lift.v_est",
                "lift.Q_est", "line.pS_ref_A", "line.Q_est_B", "lift.F_load", "lift.motion_enabled"):
        assert key in rec
    assert all(isinstance(v, (int, float)) for v in rec.values())
    assert o["tilt"] is o.tilt


def test_hysteresis_enables_motion_through_step():
    c = MBCController(P)
    for k in range(2000):
        c.process([(6e6, 0.0, 4e6, 1e6, 0.0)] * 2, k * 1e-3)
    seq = [0.003, 0.0045, 0.0025, 0.0015]
    en = [c.step((v, 0.0), 2.0 + 0.02 * i).lift.motion_enabled for i, v in enumerate(seq)]
    assert en == [False, True, True, False]


def test_reset_restores_initial_state():
    c = MBCController(P)
    for k in range(2000):
        c.process([(6e6, 0.0, 4e6, 1e6, 0.0)] * 2, k * 1e-3)
    c.step((0.03, 0.03), 2.0)
    c.reset()
    assert c["lift"].signals.n == 0 and c["lift"].states.tolist() == [0, 0, 0, 0]
    assert c["lift"].target.current == "STOP"


def test_outputs_finite_over_a_sweep():
    # no NaN/inf in references or estimates while moving, for every variant
    for variant, supply, pT in (("MBC_Orig", "independent", 0.0), ("MBC_Orig", "common", 0.0),
                                ("MBC_TwoActMod", "common", 0.0), ("MBC_PresTankMod", "independent", 1e6)):
        Pv = params.load({"supply.tank.gauge_Pa": pT}) if pT else P
        c = MBCController(Pv, variant, supply)
        pS = [6e6, 6e6]
        for s in range(150):
            t = s * 0.02
            F = (12e3 * math.sin(0.9 * t) + 4e3, -8e3 * math.cos(0.7 * t))
            for k in range(20):
                meas = []
                for i in range(2):
                    pB = 1.5e6
                    pA = max((F[i] + pB * AB) / AA, 0.5e6)
                    meas.append((pS[i], pT, pA, pB, 0.0))
                c.process(meas, t + k * 1e-3)
            o = c.step((0.04 * math.sin(1.3 * t), 0.03 * math.cos(1.1 * t)), t)
            for a in (o.lift, o.tilt):
                assert math.isfinite(a.pS_ref) and 0 < a.pS_ref <= P["mbc"]["pressure"]["supply_max_Pa"]
                if a.mode_actual != 0:
                    assert all(math.isfinite(x) for x in (a.pA_ref, a.pB_ref, a.pA_est, a.pB_est, a.v_est,
                                                          a.Q_est))
                    assert all(0 <= u < 64 for u in a.states)
            pS = [0.5 * pS[i] + 0.5 * o.pS_ref_line[i] for i in range(2)]

"""Mode logic of the MBC (5.3.2, 6.1.6-6.1.8) on hand-worked cases.

Each case writes the force balance of the modes out by hand (closed forms for the specific modes),
with the limits read from mbc.toml and the areas from cylinders.toml.
"""

import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from controllers.mbc import MBCController  # noqa: E402
from controllers.mbc.config import MBCConfig  # noqa: E402
from controllers.mbc.modes import MODES, chamber_refs, supply_interval  # noqa: E402
from machine import params  # noqa: E402

P = params.load()
M = P["mbc"]
CYL = P["cylinders"]["common"]
AA = math.pi / 4 * CYL["bore_m"] ** 2
AB = AA - math.pi / 4 * CYL["rod_m"] ** 2
AR = AA - AB
DP = M["dp"]["target_Pa"]                   # inlet notch (supply -> chamber)
DPO = M["dp"]["outflow_target_Pa"]          # outlet notch (chamber -> supply or tank)
DPT = M["dp"]["tank_inflow_target_Pa"]
PMAX = M["pressure"]["p_max_Pa"]
PMAX_E = PMAX - M["pressure"]["enter_margin_Pa"]
PCH = M["pressure"]["chamber_min_Pa"]
PSMIN = M["pressure"]["supply_min_Pa"]
PSMAX = M["pressure"]["supply_max_Pa"]
FLOWPEN = M["mode_choice"]["flow_penalty_Pa"]
BAND = M["mode_choice"]["recuperation_enter_band_Pa"]


def meas(F, pS, pT=0.0, p_low=1.0e6):
    """Chamber pressures with load force F (the lower one at p_low), as a measurement tuple."""
    pA = (F + p_low * AB) / AA
    pB = p_low
    if pA < p_low:
        pA = p_low
        pB = (pA * AA - F) / AB
    return (pS, pT, pA, pB, 0.0)


def settle(c, ml, mt, n=3000):
    """Constant measurements for 3 s: the NL force filter and the low-pass filters converge."""
    for k in range(n):
        c.process((ml, mt), k * 1e-3)


# ------------------------------------------------------------------ closed forms of the four modes
def ppr_hi(F, dp=DP, dpo=DPO, pmax=PMAX_E):
    # A->P, P->B: pB = pS - dp, pA = (F + pB AB)/AA >= pS + dpo  <=>  pS <= (F - dpo AA - dp AB)/AR
    return min(PSMAX, (F - dpo * AA - dp * AB) / AR, pmax - dpo)


def ppe_lo(F, dp=DP, dpo=DPO):
    # P->A, B->P: pA = pS - dp, pB = (pA AA - F)/AB >= pS + dpo  <=>  pS >= (F + dp AA + dpo AB)/AR
    return max(PSMIN, PCH + dp, (F + dp * AA + dpo * AB) / AR)


def pte_lo(F, pT=0.0, dp=DP, dpo=DPO):
    # P->A, B->T: pB = pT + dpo (lowest), pA = (F + pB AB)/AA, not below PCH; pS = pA + dp
    pA = max(PCH, (F + (pT + dpo) * AB) / AA)
    return max(PSMIN, pA + dp)


def tpr_lo(F, pT=0.0, dp=DP, dpo=DPO):
    # A->T, P->B: pA = pT + dpo (lowest), pB = (pA AA - F)/AB, not below PCH; pS = pB + dp
    pB = max(PCH, ((pT + dpo) * AA - F) / AB)
    return max(PSMIN, pB + dp)


# ------------------------------------------------------------------------------------- cases
def test_large_compressive_load_retracting_chooses_PPr():
    F, v = 14e3, -0.03
    ref = ppr_hi(F)
    assert ref > tpr_lo(F)  # feasible by hand: 9.4 MPa
    # cost by hand: PPr returns AR|v| at ref, TPr draws AB|v| at its minimum pressure
    cost_ppr = -ref * AR * abs(v) + FLOWPEN * AR * abs(v)
    cost_tpr = tpr_lo(F) * AB * abs(v) + FLOWPEN * AB * abs(v)
    assert cost_ppr < cost_tpr
    c = MBCController(P, "MBC_Orig", "independent")
    settle(c, meas(F, ref), meas(0.0, 3e6))
    o = c.step((v, 0.0), 3.0).lift
    assert (o.mode_target, o.mode_actual) == (4, 4)  # 6.1.6: mode 4 = PPr
    assert o.pS_ref == pytest.approx(ref, rel=1e-6)
    # chamber references at the measured supply: B inlet at target dp, A from the force balance
    pB = ref - DP
    assert o.pB_ref == pytest.approx(pB, rel=1e-6)
    assert o.pA_ref == pytest.approx((F + pB * AB) / AA, rel=1e-6)
    assert o.pA_ref == pytest.approx(ref + DPO, rel=1e-4)  # outlet A->P at its (outflow) target dp
    assert o.Q_est < 0  # recuperation: flow returned to the supply line


def test_same_load_with_too_low_supply_falls_back_to_TPr():
    F, v = 14e3, -0.03
    ref = ppr_hi(F)
    pS = 4e6  # far below the PPr reference (the line has not come up yet)
    assert pS < ref - BAND and pS > tpr_lo(F)
    c = MBCController(P, "MBC_Orig", "independent")
    settle(c, meas(F, pS), meas(0.0, 3e6))
    o = c.step((v, 0.0), 3.0).lift
    assert o.mode_target == 4 and o.mode_actual == 2  # target PPr, actual TPr
    assert o.pS_ref == pytest.approx(ref, rel=1e-6)  # the DHPMS is still asked for the PPr pressure
    # TPr at the measured supply: B inlet at pS - dp, A from the force balance
    assert o.pB_ref == pytest.approx(pS - DP, rel=1e-6)
    assert o.pA_ref == pytest.approx((F + (pS - DP) * AB) / AA, rel=1e-6)
    # once the supply has reached the reference, the actual mode follows the target
    settle(c, meas(F, ref), meas(0.0, 3e6), n=2000)
    assert c.step((v, 0.0), 5.0).lift.mode_actual == 4


def test_too_high_supply_on_common_line_makes_PPr_infeasible():
    # 6.2: "Because the supply pressure is too high, by the demand of the other actuator the mode cannot
    # be chosen as the actual one"
    F, v = 14e3, -0.03
    pS = 12e6
    reach = M["dp"]["reach_tolerance_Pa"]
    assert pS > ppr_hi(F, dp=DP - reach, dpo=max(DPO - reach, M["dp"]["outflow_min_allowed_Pa"]))
    c = MBCController(P, "MBC_Orig", "common")
    settle(c, meas(F, pS), meas(0.0, pS))
    o = c.step((v, 0.0), 3.0).lift
    assert (o.mode_target, o.mode_actual) == (4, 2)


def test_stop_waits_for_supply_pressure():
    F, v = 5e3, 0.03  # extending, restrictive: PTe needs pte_lo
    lo = pte_lo(F)
    c = MBCController(P, "MBC_Orig", "independent")
    settle(c, meas(F, 1e6), meas(0.0, 1e6))  # supply at 1 MPa: nothing feasible yet
    o = c.step((v, 0.0), 3.0).lift
    assert o.mode_actual == 0 and o.mode_target in (1, 3)
    assert o.states == (0, 0, 0, 0) and math.isnan(o.v_est) and o.Q_est == 0.0
    assert o.pS_ref >= lo - 1.0


def test_pressure_limit_chooses_PTe_over_PPe():
    # 7.2: "when the cylinder cannot generate enough force at the maximum pressure in the PPe mode,
    # the mode is set to PTe"
    F, v = 12e3, 0.03
    assert ppe_lo(F) + DPO > PMAX_E  # PPe would put B above the limit
    c = MBCController(P, "MBC_Orig", "independent")
    settle(c, meas(F, pte_lo(F)), meas(0.0, 3e6))
    o = c.step((v, 0.0), 3.0).lift
    assert (o.mode_target, o.mode_actual) == (1, 1)
    assert o.pS_ref == pytest.approx(pte_lo(F), rel=1e-6)


def test_small_load_extending_prefers_differential_PPe():
    F, v = 2e3, 0.03
    assert ppe_lo(F) + DPO <= PMAX_E
    cost_ppe = (ppe_lo(F) + FLOWPEN) * AR * v
    cost_pte = (pte_lo(F) + FLOWPEN) * AA * v
    assert cost_ppe < cost_pte
    c = MBCController(P, "MBC_Orig", "independent")
    settle(c, meas(F, ppe_lo(F)), meas(0.0, 3e6))
    o = c.step((v, 0.0), 3.0).lift
    assert o.mode_target == 3 and o.mode_actual == 3
    assert o.pS_ref == pytest.approx(ppe_lo(F), rel=1e-6)


def test_target_hysteresis_keeps_current_mode():
    # PTe is current; PPe is cheaper by less than the hysteresis margin -> stays PTe
    F, v = 2e3, 0.03
    cost_ppe = (ppe_lo(F) + FLOWPEN) * AR * v
    cost_pte = (pte_lo(F) + FLOWPEN) * AA * v
    margin = max(M["mode_choice"]["hysteresis_W"], M["mode_choice"]["hysteresis_rel"] * abs(cost_pte))
    assert 0 < cost_pte - cost_ppe < margin
    c = MBCController(P, "MBC_Orig", "independent")
    settle(c, meas(F, pte_lo(F)), meas(0.0, 3e6))
    c["lift"].target.current = "PTe"
    c["lift"].hyst.enabled = True
    assert c.step((v, 0.0), 3.0).lift.mode_target == 1


def test_common_line_takes_the_highest_reference():
    Fl, Ft, v = 5e3, 1e3, 0.03
    c = MBCController(P, "MBC_Orig", "common")
    settle(c, meas(Fl, 8e6), meas(Ft, 8e6))
    o = c.step((v, v), 3.0)
    refs = (o.lift.pS_ref, o.tilt.pS_ref)
    assert refs[0] != pytest.approx(refs[1])
    assert o.pS_ref_line == (max(refs), max(refs))
    assert o.Q_est_line[0] == pytest.approx(o.lift.Q_est + o.tilt.Q_est) and o.Q_est_line[1] == 0.0
    ci = MBCController(P, "MBC_Orig", "independent")
    settle(ci, meas(Fl, 8e6), meas(Ft, 8e6))
    oi = ci.step((v, v), 3.0)
    assert oi.pS_ref_line == pytest.approx(refs)
    assert oi.Q_est_line == (oi.lift.Q_est, oi.tilt.Q_est)


def test_common_line_surplus_is_throttled_at_outlet():
    # 6.1.6: the inlet notch keeps the target dp, the unnecessary pressure is throttled at the outlet
    F, v, pS = 10e3, 0.03, 9e6
    c = MBCController(P, "MBC_Orig", "common")
    settle(c, meas(F, pS), meas(0.0, pS))
    assert ppe_lo(F) + DPO > PMAX_E  # PPe not feasible: PTe is the mode
    o = c.step((v, 0.0), 3.0).lift
    assert (o.mode_target, o.mode_actual) == (1, 1)
    assert pS > pte_lo(F) + 2e6  # the line is well above what this actuator needs
    assert o.pA_ref == pytest.approx(pS - DP, rel=1e-6)
    assert o.pB_ref == pytest.approx(((pS - DP) * AA - F) / AB, rel=1e-6)
    assert o.pB_ref > DP + 2e6  # the outlet B->T takes the surplus
    # the search meters it: the estimate follows the references and the requested velocity
    assert o.v_est == pytest.approx(v, abs=1.5e-3)


def test_two_act_mod_chooses_least_power_pair():
    # lift extends with a small load (PPe alone would be its choice at ~12 MPa); tilt retracts with a
    # large compressive load (PPr needs the supply BELOW ~5.5 MPa). The four pairs by hand:
    Fl, Ft, v = 2e3, 10e3, 0.03
    lo_pte, lo_ppe, lo_tpr, hi_ppr = pte_lo(Fl), ppe_lo(Fl), tpr_lo(Ft), ppr_hi(Ft)
    hi_ppe = PMAX_E - DPO
    pairs = {}
    # (PTe, TPr): both draw flow, pS = max of the minima
    q = (AA + AB) * v
    pairs[("PTe", "TPr")] = max(lo_pte, lo_tpr) * q + FLOWPEN * q
    # (PTe, PPr): net flow drawn, pS = lowest common = max(lo_pte, PPr minimum)
    q = (AA - AR) * v
    pairs[("PTe", "PPr")] = max(lo_pte, PCH + DP) * q + FLOWPEN * abs(q)
    # (PPe, TPr)
    q = (AR + AB) * v
    pairs[("PPe", "TPr")] = max(lo_ppe, lo_tpr) * q + FLOWPEN * q
    # (PPe, PPr): [lo_ppe, hi_ppe] and [., hi_ppr] do not intersect
    assert lo_ppe > hi_ppr and lo_ppe <= hi_ppe
    best = min(pairs, key=pairs.get)
    assert best == ("PTe", "PPr")
    c = MBCController(P, "MBC_TwoActMod", "common")
    settle(c, meas(Fl, 5e6), meas(Ft, 5e6))
    o = c.step((v, -v), 3.0)
    assert (o.lift.mode_target, o.tilt.mode_target) == (1, 4)
    assert o.pS_ref_line[0] == pytest.approx(max(lo_pte, PCH + DP), rel=1e-6)
    # MBC_Orig on the same common line: lift PPe, tilt PPr, the line at the PPe pressure
    c2 = MBCController(P, "MBC_Orig", "common")
    settle(c2, meas(Fl, 5e6), meas(Ft, 5e6))
    o2 = c2.step((v, -v), 3.0)
    assert (o2.lift.mode_target, o2.tilt.mode_target) == (3, 4)
    assert o2.pS_ref_line[0] == pytest.approx(lo_ppe, rel=1e-6)


def test_pres_tank_mod_overrunning_extension_uses_TPe():
    pT = 1e6
    Pp = params.load({"supply.tank.gauge_Pa": pT})
    F, v = -8e3, 0.03
    # TPe: A fed from the tank at pT - dp_tank, B -> P: pB = (pA AA - F)/AB >= pS + dp
    pA = pT - DPT
    hi_tpe = min(PSMAX, (pA * AA - F) / AB - DPO)
    cost_tpe = -hi_tpe * AB * v + pT * AA * v + FLOWPEN * AB * v
    cost_tte = pT * (AA - AB) * v
    cost_pte = (pte_lo(F, pT) * AA * v - pT * AB * v + FLOWPEN * AA * v)
    assert cost_tpe < cost_tte < cost_pte
    c = MBCController(Pp, "MBC_PresTankMod", "independent")
    settle(c, meas(F, hi_tpe, pT), meas(0.0, 3e6, pT))
    o = c.step((v, 0.0), 3.0).lift
    assert (o.mode_target, o.mode_actual) == (3, 3)  # 6.1.8: mode 3 = TPe
    assert o.pS_ref == pytest.approx(hi_tpe, rel=1e-6)
    assert o.pA_ref == pytest.approx(pA, rel=1e-6)
    # with a higher (common) supply, TPe is not feasible: the tank-side differential TTe (2) takes over
    c2 = MBCController(Pp, "MBC_PresTankMod", "independent")
    settle(c2, meas(F, 8e6, pT), meas(0.0, 3e6, pT))
    o2 = c2.step((v, 0.0), 3.0).lift
    assert (o2.mode_target, o2.mode_actual) == (3, 2)


def test_pres_tank_mod_retracting_modes_numbered_negative():
    pT = 1e6
    Pp = params.load({"supply.tank.gauge_Pa": pT})
    c = MBCController(Pp, "MBC_PresTankMod", "independent")
    settle(c, meas(-6e3, 6e6, pT), meas(20e3, 6e6, pT))
    o = c.step((-0.03, -0.03), 3.0)
    assert o.lift.mode_target == -1  # restrictive retraction: TPr
    assert o.tilt.mode_target in (-2, -3)  # overrunning retraction: a recuperative tank mode
    assert c.variant.numbering["PPr"] == -4 and "PPr" not in c.variant.modes_ret  # +-4 not used


def test_supply_interval_against_brute_force():
    """supply_interval against a direct scan: at each pS, does some inlet pressure satisfy all limits?"""
    cfg = MBCConfig.from_params(P)
    lim = cfg.lim_enter
    rng = np.random.default_rng(11)
    for name in ("PTe", "PPe", "TPr", "PPr", "TPe", "TTe", "PTr", "TTr"):
        m = MODES[name]
        for _ in range(25):
            F = float(rng.uniform(-25e3, 35e3))
            pT = float(rng.choice([0.0, 1e6]))
            iv = supply_interval(m, F, pT, lim, AA, AB)
            for pS in np.linspace(0.5e6, 15.5e6, 61):
                ok = _feasible_scan(m, F, pS, pT, lim)
                inside = iv is not None and iv[0] - 1.0 <= pS <= iv[1] + 1.0
                edge = iv is not None and min(abs(pS - iv[0]), abs(pS - iv[1])) < 1e3
                assert ok == inside or edge, (name, F, pT, pS, iv)


def _feasible_scan(m, F, pS, pT, lim):
    if not (lim.pS_min <= pS <= lim.pS_max):
        return False
    src_on_S = m.a_on_supply if m.direction > 0 else m.b_on_supply  # inlet chamber's line
    snk_on_S = m.b_on_supply if m.direction > 0 else m.a_on_supply  # outlet chamber's line
    src, snk = (pS if src_on_S else pT), (pS if snk_on_S else pT)
    dp_in = lim.dp_in_supply if src_on_S else lim.dp_in_tank
    p_min = lim.p_chamber_min if src_on_S else lim.p_chamber_min_tank
    for p_in in np.linspace(-1e6, 16e6, 3401):
        if m.direction > 0:
            p_out = (p_in * AA - F) / AB  # B
        else:
            p_out = (F + p_in * AB) / AA  # A
        if p_min <= p_in <= src - dp_in and snk + lim.dp_out <= p_out <= lim.p_max:
            return True
    return False


def test_chamber_refs_satisfy_force_balance():
    cfg = MBCConfig.from_params(P)
    rng = np.random.default_rng(5)
    for name in ("PTe", "PPe", "TPr", "PPr", "TPe", "TTe", "PTr", "TTr"):
        for _ in range(20):
            F = float(rng.uniform(-20e3, 30e3))
            pA, pB = chamber_refs(MODES[name], F, float(rng.uniform(1e6, 15e6)), 1e6, cfg.lim_ref, AA, AB)
            assert pA * AA - pB * AB == pytest.approx(F, abs=1e-6)

"""Index layout of the plant's flat arrays: state, inputs, outputs and scalar parameters.

The compiled loop works on flat float64 arrays; these module-level ints (compile-time constants for
numba) name their slots. ``plant_rt.plant`` wraps them in named views for Python users.

Sizes, names and the numbering of valves, chambers and lines are the machine's catalogue
(``machine.catalogue``).
"""

from machine.catalogue import N_ACT, N_CYL_CH, N_DVS, N_LINES, N_LOSS, PORTS
from machine.catalogue import N_PORT_VALVES as N_DHV
from machine.catalogue import PISTONS as N_PIST

N_PORT = len(PORTS)

# Loss places (energy dissipated, J): offsets into LOSS_NAMES
L_DHV = 0            # + port
L_DH_RELIEF = 3
L_DH_LEAK = 4
L_DH_FRIC = 5
L_NOTCH = 6          # + 4 * actuator + dfcu
L_COMP = 14          # + actuator
L_VALVE_LEAK = 16
L_ANTICAV = 17
L_CYL_RELIEF = 18
L_LINE_RELIEF = 19
L_LINE_LEAK = 20
L_FRIC = 21          # + actuator
L_STOP = 23          # + actuator


class _Alloc:
    def __init__(self):
        self.n = 0
        self.names: dict[str, tuple[int, int]] = {}

    def __call__(self, name: str, size: int = 1) -> int:
        start = self.n
        self.names[name] = (start, size)
        self.n += size
        return start


# ---- state -------------------------------------------------------------------------------------
_s = _Alloc()
S_T = _s("t")
S_THETA = _s("theta")                  # shaft angle [rad], unwrapped
S_OMEGA = _s("omega")                  # shaft speed [rad/s]
S_W_CH = _s("W_chamber", N_PIST)       # DHPMS chamber oil reference volumes [m^3]
S_P_CH = _s("p_chamber", N_PIST)       # DHPMS chamber gauge pressures [Pa]
S_W_LINE = _s("W_line", N_LINES)
S_P_LINE = _s("p_line", N_LINES)
S_W_CYL = _s("W_cyl", N_CYL_CH)
S_P_CYL = _s("p_cyl", N_CYL_CH)
S_Q = _s("q", 2)                       # boom joint angles [rad]
S_QD = _s("qd", 2)                     # joint rates [rad/s]
S_COIL_I = _s("coil_current", N_DVS)   # DVS coil currents [A]
S_LATCH = _s("armature_latched", N_DVS)  # 1 while the coil holds the armature
S_DV_PEND = _s("dvs_pending", N_DVS)   # target after the running delay
S_DV_TIMER = _s("dvs_timer", N_DVS)    # time left of the running delay [s] (<= 0: none)
S_DV_TGT = _s("dvs_target", N_DVS)     # where the armature moves now (0/1)
S_DV_Y = _s("dvs_opening", N_DVS)      # armature opening 0..1
S_DH_CMD = _s("dhpms_cmd", N_DHV)      # port valve command last seen
S_DH_PEND = _s("dhpms_pending", N_DHV)
S_DH_TIMER = _s("dhpms_timer", N_DHV)
S_DH_TGT = _s("dhpms_target", N_DHV)
S_DH_Y = _s("dhpms_opening", N_DHV)
S_SPOOL = _s("spool", N_ACT)           # proportional spool position -1..1
S_SPOOL_V = _s("spool_rate", N_ACT)
S_COMP = _s("compensator", N_ACT)      # pressure compensator opening 0..1
S_E_PM = _s("E_PM")                    # prime mover energy (torque flange) [J]
S_E_IN = _s("E_IN", N_LINES)           # hydraulic energy DHPMS -> line, p Q [J]
S_E_OUT = _s("E_OUT", N_ACT)           # cylinder force x velocity [J]
S_E_TANK = _s("E_tank")                # energy carried into the tank line [J]
S_LOSS = _s("losses", N_LOSS)
S_W_TANK = _s("W_to_tank")             # net oil volume into the tank line [m^3]
S_W_LEAK = _s("W_leaked")              # oil lost through a line leak (fault) [m^3]
S_E_LOAD = _s("E_load_change")         # mechanical energy taken away by load changes [J]
S_CAV = _s("cavitation_time", N_CYL_CH)  # time each cylinder chamber spent at the vapour floor [s]
S_RELIEF = _s("relief_volume", 3)      # oil through reliefs: DHPMS, cylinders, lines [m^3]
S_QL_DH = _s("Q_dhpms_to_line_avg", N_LINES)   # mean over the last I/O period [m^3/s]
S_QL_ACT = _s("Q_line_to_actuator_avg", N_ACT)
S_TORQUE = _s("shaft_torque")          # torque flange reading, instantaneous [N m]
S_MASS = _s("load_mass")               # tip load now [kg]
N_STATE = _s.n
STATE_FIELDS = dict(_s.names)

# ---- inputs (held over one I/O period) -----------------------------------------------------------
_u = _Alloc()
U_COIL_V = _u("coil_voltage", N_DVS)   # DVS coil voltages from the valve drivers [V]
U_SPOOL = _u("spool_command", N_ACT)   # proportional valve amplifier commands -1..1
U_DH_MODE = _u("dhpms_mode", N_DHV)    # 0 closed, 1 open, 2 open inside the shaft-angle window
U_DH_ON = _u("dhpms_on_angle", N_DHV)  # window start, shaft angle [rad] in [0, 2 pi)
U_DH_OFF = _u("dhpms_off_angle", N_DHV)
U_SPEED = _u("shaft_speed_ref")        # prime mover speed setpoint [rad/s]
U_MASS = _u("load_mass")               # tip load [kg]
U_TANK = _u("tank_gauge")              # tank line gauge pressure [Pa]
U_STUCK = _u("valve_stuck", N_DVS + N_DHV)      # -1 healthy, 0 stuck closed, 1 stuck open
U_XDELAY = _u("valve_extra_delay", N_DVS + N_DHV)  # added switching delay [s] (slow valve)
U_LEAK = _u("line_leak", N_LINES)      # leak conductance to tank of each line [m^3/(s Pa)]
N_INPUT = _u.n
INPUT_FIELDS = dict(_u.names)

# ---- scalar parameters -----------------------------------------------------------------------------
_p = _Alloc()
P_H = _p("step")
P_NSTEP = _p("steps_per_period")
P_PATM = _p("p_atm")
P_PVAP = _p("p_vap_gauge")
P_BULK = _p("bulk")
P_DT = _p("laminar_dp")
P_TOL = _p("newton_tol")
P_MAXIT = _p("newton_max_iter")
P_COMMON = _p("common_supply")
P_VALVES = _p("valve_type")            # 0 DVS, 1 proportional
P_LOSSES = _p("dhpms_losses")
# DHPMS
P_AP = _p("piston_area")
P_STROKE = _p("piston_stroke")
P_V0 = _p("piston_dead_volume")
P_KV_PORT = _p("port_kv")
P_DH_DELAY = _p("port_delay")
P_DH_MOVE = _p("port_move")
P_DH_LEAK = _p("port_closed_leak")
P_DH_RCRACK = _p("dhpms_relief_crack")
P_DH_RGRAD = _p("dhpms_relief_gradient")
P_J_SHAFT = _p("shaft_inertia")
P_ACC_MAX = _p("shaft_max_accel")
P_TF_C = _p("friction_torque")
P_TF_V = _p("friction_viscous")
P_TF_P = _p("friction_pressure")
P_PLEAK = _p("piston_leak")
# lines
P_V_LINE = _p("line_volume", N_LINES)
P_L_RCRACK = _p("line_relief_crack")
P_L_RGRAD = _p("line_relief_gradient")
# cylinders
P_AA = _p("area_A")
P_AB = _p("area_B")
P_CSTROKE = _p("cyl_stroke", N_ACT)
P_VDEAD = _p("cyl_dead_volume")        # dead + hose volume per chamber
P_KHOSE = _p("hose_wall_compliance")
P_FS = _p("fric_Fs")
P_FC = _p("fric_Fc")
P_FB = _p("fric_b")
P_FVS = _p("fric_vs")
P_FK = _p("fric_K")
P_FMU = _p("fric_load")          # Coulomb friction per newton of the pressure force
P_C_RCRACK = _p("cyl_relief_crack")
P_C_RGRAD = _p("cyl_relief_gradient")
# DVS coil and armature
P_R_COIL = _p("coil_R")
P_TAU_COIL = _p("coil_tau")
P_I_PULL = _p("coil_i_pull")
P_I_DROP = _p("coil_i_drop")
P_V_FLYBACK = _p("coil_flyback")
P_DV_DOPEN = _p("armature_delay_open")
P_DV_DCLOSE = _p("armature_delay_close")
P_DV_ROPEN = _p("armature_rate_open")
P_DV_RCLOSE = _p("armature_rate_close")
# proportional valves
P_SP_OVL = _p("spool_overlap")
P_SP_SHAPE = _p("spool_shape")
P_SP_KV = _p("spool_kv", 4)            # PA, AT, PB, BT: Cd A_max sqrt(2/rho)
P_SP_WN = _p("spool_wn")
P_SP_ZETA = _p("spool_zeta")
P_SP_RATE = _p("spool_rate")
P_SP_LEAK = _p("spool_leak")
P_CP_DP = _p("comp_dp_set")
P_CP_BAND = _p("comp_dp_band")
P_CP_KV = _p("comp_kv")
P_CP_TAU = _p("comp_tau")
P_AC_CRACK = _p("anticav_crack")
P_AC_KV = _p("anticav_kv")
P_ANTICAV_DVS = _p("dvs_anticav")
P_DVS_COMP = _p("dvs_ideal_compensator_dp")
N_PARAM = _p.n
PARAM_FIELDS = dict(_p.names)

"""The array layouts of the simulated flight stack: setpoint kinds and mask bits, the setpoint
vector, the gains vector and the controller memory. Shared by the compiled controller
(:mod:`sim_bridge.flight_control`), its numpy reference (:mod:`sim_bridge.flight_reference`) and
the Python side (:mod:`sim_bridge.flight_stack`); plain integers, so numba freezes them into the
kernel."""

import math

# --- setpoint kinds ------------------------------------------------------------------------
KIND_OFF = 0
KIND_IDLE = 1
KIND_TRAJECTORY = 2
KIND_ATTITUDE = 3
KIND_RATES = 4

# --- mask bits (set = field used) ----------------------------------------------------------
M_POS_XY = 1
M_POS_Z = 2
M_VEL_XY = 4
M_VEL_Z = 8
M_ACC_XY = 16
M_ACC_Z = 32
M_YAW = 64
M_YAW_RATE = 128
M_CLIMB_RATE_THRUST = 256

# --- setpoint value layout -----------------------------------------------------------------
SV_POS = 0  # (3) ENU position, m
SV_VEL = 3  # (3) ENU velocity (feed-forward with position), m/s
SV_ACC = 6  # (3) ENU acceleration (feed-forward), m/s^2
SV_YAW = 9  # ENU yaw, rad
SV_YAW_RATE = 10  # yaw rate about inertial z, rad/s
SV_QUAT = 11  # (4) attitude body -> ENU (w, x, y, z)
SV_RATES = 15  # (3) FLU body rates, rad/s
SV_THRUST = 18  # collective thrust 0..1
SV_VXY_MAX = 19  # optional horizontal speed limit, m/s
SV_VZ_UP_MAX = 20  # optional climb limit, m/s
SV_VZ_DN_MAX = 21  # optional descent limit, m/s
SP_DIM = 22

# --- gains array layout (per vehicle) ------------------------------------------------------
G_XY_P = 0
G_Z_P = 1
G_XY_VEL_P = 2
G_XY_VEL_I = 3
G_XY_VEL_D = 4
G_Z_VEL_P = 5
G_Z_VEL_I = 6
G_Z_VEL_D = 7
G_XY_VEL_MAX = 8
G_Z_VEL_UP = 9
G_Z_VEL_DN = 10
G_TILT_MAX = 11
G_THR_MIN = 12
G_THR_MAX = 13
G_THR_XY_MARG = 14
G_THR_HOVER = 15  # from the vehicle model
G_THR_IDLE = 16
G_VELD_LP = 17
G_ATT_P = 18  # (3) roll, pitch, yaw
G_YAW_WEIGHT = 21
G_RATE_MAX = 22  # (3)
G_RATE_P = 25  # (3)
G_RATE_I = 28  # (3)
G_RATE_D = 31  # (3)
G_RATE_FF = 34  # (3)
G_RATE_ILIM = 37  # (3)
G_DGYRO_LP = 40
G_TAU_SCALE = 41  # (3) N m per normalised torque, from the vehicle model
G_THRUST_MAX_N = 44  # from the vehicle model
GAINS_DIM = 45

# --- controller state layout (per vehicle) -------------------------------------------------
C_VEL_INT = 0  # (3) velocity integral, m/s^2
C_RATE_INT = 3  # (3) rate integral, normalised torque
C_VEL_PREV = 6  # (3)
C_VEL_DOT = 9  # (3) filtered velocity derivative, m/s^2
C_OMEGA_PREV = 12  # (3)
C_OMEGA_DOT = 15  # (3) filtered angular acceleration, rad/s^2
C_YAW_HOLD = 18  # yaw setpoint memory, rad
C_SAT = 19  # (6) mixer saturation flags: +x, -x, +y, -y, +z, -z
C_INIT = 25  # 1 once the filters are initialised
C_Q_SP = 26  # (4) output: attitude setpoint
C_THRUST_SP = 30  # output: collective thrust setpoint 0..1
C_RATE_SP = 31  # (3) output: body-rate setpoint, rad/s
C_TORQUE_SP = 34  # (3) output: normalised torque setpoint
C_ACC_SP = 37  # (3) output: acceleration setpoint (trajectory kind), m/s^2
C_VEL_SP = 40  # (3) output: velocity setpoint (trajectory kind), m/s
CTRL_DIM = 43

#: float32 epsilon, as PX4's matrix library uses
FLT_EPS = 1.1920929e-07
#: the rate integrator's weight falls to 0 at this rate error, rad/s (PX4's 400 deg/s)
I_FACTOR_RATE = math.radians(400.0)

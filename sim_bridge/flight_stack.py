"""PX4-style cascaded multicopter controllers for the simulated swarm, plus the 1 kHz kernel.

The chain, per vehicle, every physics step (PX4 ``mc_pos_control`` -> ``mc_att_control`` ->
``mc_rate_control`` -> control allocation)::

    position P  ->  velocity PID  ->  acceleration  ->  thrust vector (tilt limit, vertical
    priority with horizontal margin)  ->  attitude P (quaternion error, reduced yaw weight)
    ->  body-rate PID  ->  normalised torque  ->  mixer A^-1 (thrust/roll/pitch first, yaw
    last)  ->  motor speed commands

All vectors are ENU (inertial) or FLU (body), SI units; the MAVLink layer converts NED/FRD.
Normalised quantities follow PX4: collective thrust 0..1 is a fraction of the maximum thrust
``4 k_T w_max^2``; normalised torque 1 on an axis is that axis' full authority
(:attr:`sim_bridge.dynamics.VehicleModel.torque_scale_nm`).

Setpoints (one row per vehicle, see :class:`Setpoints`): ``kind`` selects the entry point, the
``mask`` bits say which fields of ``values`` are used (PX4's "NaN = not controlled"):

- ``KIND_OFF``: disarmed, motors stopped; ``KIND_IDLE``: armed on the ground, motor idle;
- ``KIND_TRAJECTORY``: any of position / velocity / acceleration per axis group (xy, z) plus
  yaw or yaw rate. Position with velocity (and acceleration) is position control with
  feed-forward; velocity alone is velocity control; acceleration alone is acceleration control;
- ``KIND_ATTITUDE``: quaternion (body -> ENU) + collective thrust 0..1 (or, ArduPilot style with
  ``M_CLIMB_RATE_THRUST``, thrust read as climb rate: 0.5 = hold, 0/1 = full descent/climb);
- ``KIND_RATES``: FLU body rates + collective thrust 0..1.

Optional per-setpoint speed limits (``SV_VXY_MAX``, ``SV_VZ_UP_MAX``, ``SV_VZ_DN_MAX``; NaN or
<= 0: the gains' limits) let the commander fly takeoff, landing and RTL at PX4's speeds.

Two implementations of the same arithmetic: the compiled kernel (:func:`step_many`, numba,
scalar code, dynamics RK4 + controllers + mixer in one call for any number of steps) and a
readable numpy reference (:func:`control_reference`, :func:`step_many_reference`) that the
tests compare against it.

Tuning (Table 2 vehicle, defaults of :class:`Gains`): see ``tests/test_flight_stack.py`` for the
measured step responses; the promised envelope is in :data:`PROMISED_RESPONSE`.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
from numba import njit

from companion.config import VehicleParams
from sim_bridge import dynamics as _dynamics_module
from sim_bridge.dynamics import (
    IX_QUAT,
    P_G,
    P_KT,
    P_WMAX,
    P_WMIN,
    STATE_DIM,
    SwarmState,
    VehicleModel,
    _ground_contact,
    _rk4_vehicle,
    ground_contact_reference,
    rk4_step_reference,
    rotation_matrix,
    stack_models,
    yaw_from_quat,
)
from sim_bridge.params import SimParams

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

_FLT_EPS = 1.1920929e-07  # float32 epsilon, as PX4's matrix library uses
_I_FACTOR_RATE = math.radians(400.0)

#: Step-response envelope of the default gains on the Table 2 vehicle, hovering, 1 kHz
#: (measured values in brackets; ``tests/test_flight_stack.py`` holds the code to the promise).
#: The position overshoot is PX4's own: MPC_XY_P 0.95 over MPC_XY_VEL_P_ACC 1.8 / I 0.4 / D 0.2
#: gives a closed-loop pole pair with damping ratio ~0.53.
PROMISED_RESPONSE = {
    "velocity_step_2mps_overshoot_frac": 0.10,  # east velocity 0 -> 2 m/s [0.061]
    "velocity_step_2mps_settle_s": 5.0,  # to within 5 % of the step [4.3 s]
    "position_step_5m_overshoot_m": 0.70,  # east position step 5 m [0.56 m]
    "position_step_5m_settle_s": 8.0,  # to within 0.1 m [6.5 s]
    "attitude_step_20deg_overshoot_frac": 0.05,  # roll 0 -> 20 deg [~0]
    "attitude_step_20deg_settle_s": 0.5,  # to within 1 deg [0.30 s]
}


@dataclass(frozen=True)
class Gains:
    """Controller gains and limits, PX4 semantics and names (``MPC_*``, ``MC_*``).

    Defaults are PX4's except the yaw-rate gains, which this airframe raises (see
    :mod:`sim_bridge.params`). Angles in radians here (PX4 parameters are in degrees).
    Rate gains act on *normalised* torque (1 = an axis' full authority), as PX4's do.
    """

    xy_p: float = 0.95  # MPC_XY_P, 1/s
    z_p: float = 1.0  # MPC_Z_P, 1/s
    xy_vel_p: float = 1.8  # MPC_XY_VEL_P_ACC, (m/s^2)/(m/s)
    xy_vel_i: float = 0.4  # MPC_XY_VEL_I_ACC
    xy_vel_d: float = 0.2  # MPC_XY_VEL_D_ACC
    z_vel_p: float = 4.0  # MPC_Z_VEL_P_ACC
    z_vel_i: float = 2.0  # MPC_Z_VEL_I_ACC
    z_vel_d: float = 0.0  # MPC_Z_VEL_D_ACC
    xy_vel_max: float = 12.0  # MPC_XY_VEL_MAX, m/s
    z_vel_max_up: float = 3.0  # MPC_Z_VEL_MAX_UP, m/s
    z_vel_max_dn: float = 1.5  # MPC_Z_VEL_MAX_DN, m/s
    tilt_max_rad: float = math.radians(45.0)  # MPC_TILTMAX_AIR
    thr_min: float = 0.12  # MPC_THR_MIN
    thr_max: float = 1.0  # MPC_THR_MAX
    thr_xy_margin: float = 0.3  # MPC_THR_XY_MARG
    thr_idle: float = 0.05  # SIM_THR_IDLE
    veld_lp_hz: float = 5.0  # MPC_VELD_LP
    roll_p: float = 6.5  # MC_ROLL_P, 1/s
    pitch_p: float = 6.5  # MC_PITCH_P
    yaw_p: float = 2.8  # MC_YAW_P
    yaw_weight: float = 0.4  # MC_YAW_WEIGHT
    rollrate_max_radps: float = math.radians(220.0)  # MC_ROLLRATE_MAX
    pitchrate_max_radps: float = math.radians(220.0)  # MC_PITCHRATE_MAX
    yawrate_max_radps: float = math.radians(200.0)  # MC_YAWRATE_MAX
    rollrate_p: float = 0.15  # MC_ROLLRATE_P
    rollrate_i: float = 0.2  # MC_ROLLRATE_I
    rollrate_d: float = 0.003  # MC_ROLLRATE_D
    rollrate_ff: float = 0.0  # MC_ROLLRATE_FF
    rollrate_int_lim: float = 0.3  # MC_RR_INT_LIM
    pitchrate_p: float = 0.15
    pitchrate_i: float = 0.2
    pitchrate_d: float = 0.003
    pitchrate_ff: float = 0.0
    pitchrate_int_lim: float = 0.3
    yawrate_p: float = 0.6  # MC_YAWRATE_P (airframe; PX4 generic 0.2)
    yawrate_i: float = 0.3  # MC_YAWRATE_I (airframe; PX4 generic 0.1)
    yawrate_d: float = 0.0
    yawrate_ff: float = 0.0
    yawrate_int_lim: float = 0.3  # MC_YR_INT_LIM
    dgyro_lp_hz: float = 30.0  # IMU_DGYRO_CUTOFF

    def to_array(self, model: VehicleModel) -> np.ndarray:
        """The (GAINS_DIM,) row the kernel takes (adds hover thrust and torque scale)."""
        g = np.zeros(GAINS_DIM)
        g[G_XY_P] = self.xy_p
        g[G_Z_P] = self.z_p
        g[G_XY_VEL_P] = self.xy_vel_p
        g[G_XY_VEL_I] = self.xy_vel_i
        g[G_XY_VEL_D] = self.xy_vel_d
        g[G_Z_VEL_P] = self.z_vel_p
        g[G_Z_VEL_I] = self.z_vel_i
        g[G_Z_VEL_D] = self.z_vel_d
        g[G_XY_VEL_MAX] = self.xy_vel_max
        g[G_Z_VEL_UP] = self.z_vel_max_up
        g[G_Z_VEL_DN] = self.z_vel_max_dn
        g[G_TILT_MAX] = self.tilt_max_rad
        g[G_THR_MIN] = self.thr_min
        g[G_THR_MAX] = self.thr_max
        g[G_THR_XY_MARG] = self.thr_xy_margin
        g[G_THR_HOVER] = model.hover_thrust_norm
        g[G_THR_IDLE] = self.thr_idle
        g[G_VELD_LP] = self.veld_lp_hz
        g[G_ATT_P : G_ATT_P + 3] = (self.roll_p, self.pitch_p, self.yaw_p)
        g[G_YAW_WEIGHT] = self.yaw_weight
        g[G_RATE_MAX : G_RATE_MAX + 3] = (
            self.rollrate_max_radps, self.pitchrate_max_radps, self.yawrate_max_radps)
        g[G_RATE_P : G_RATE_P + 3] = (self.rollrate_p, self.pitchrate_p, self.yawrate_p)
        g[G_RATE_I : G_RATE_I + 3] = (self.rollrate_i, self.pitchrate_i, self.yawrate_i)
        g[G_RATE_D : G_RATE_D + 3] = (self.rollrate_d, self.pitchrate_d, self.yawrate_d)
        g[G_RATE_FF : G_RATE_FF + 3] = (self.rollrate_ff, self.pitchrate_ff, self.yawrate_ff)
        g[G_RATE_ILIM : G_RATE_ILIM + 3] = (
            self.rollrate_int_lim, self.pitchrate_int_lim, self.yawrate_int_lim)
        g[G_DGYRO_LP] = self.dgyro_lp_hz
        g[G_TAU_SCALE : G_TAU_SCALE + 3] = model.torque_scale_nm
        g[G_THRUST_MAX_N] = model.max_thrust_n
        return g


#: PX4 parameter name -> (Gains field, converter) for gains_from_params.
_PX4_GAIN_PARAMS: dict[str, tuple[str, float]] = {
    "MPC_XY_P": ("xy_p", 1.0), "MPC_Z_P": ("z_p", 1.0),
    "MPC_XY_VEL_P_ACC": ("xy_vel_p", 1.0), "MPC_XY_VEL_I_ACC": ("xy_vel_i", 1.0),
    "MPC_XY_VEL_D_ACC": ("xy_vel_d", 1.0), "MPC_Z_VEL_P_ACC": ("z_vel_p", 1.0),
    "MPC_Z_VEL_I_ACC": ("z_vel_i", 1.0), "MPC_Z_VEL_D_ACC": ("z_vel_d", 1.0),
    "MPC_XY_VEL_MAX": ("xy_vel_max", 1.0), "MPC_Z_VEL_MAX_UP": ("z_vel_max_up", 1.0),
    "MPC_Z_VEL_MAX_DN": ("z_vel_max_dn", 1.0),
    "MPC_TILTMAX_AIR": ("tilt_max_rad", math.pi / 180.0),
    "MPC_THR_MIN": ("thr_min", 1.0), "MPC_THR_MAX": ("thr_max", 1.0),
    "MPC_THR_XY_MARG": ("thr_xy_margin", 1.0), "SIM_THR_IDLE": ("thr_idle", 1.0),
    "MPC_VELD_LP": ("veld_lp_hz", 1.0),
    "MC_ROLL_P": ("roll_p", 1.0), "MC_PITCH_P": ("pitch_p", 1.0), "MC_YAW_P": ("yaw_p", 1.0),
    "MC_YAW_WEIGHT": ("yaw_weight", 1.0),
    "MC_ROLLRATE_MAX": ("rollrate_max_radps", math.pi / 180.0),
    "MC_PITCHRATE_MAX": ("pitchrate_max_radps", math.pi / 180.0),
    "MC_YAWRATE_MAX": ("yawrate_max_radps", math.pi / 180.0),
    "MC_ROLLRATE_P": ("rollrate_p", 1.0), "MC_ROLLRATE_I": ("rollrate_i", 1.0),
    "MC_ROLLRATE_D": ("rollrate_d", 1.0), "MC_ROLLRATE_FF": ("rollrate_ff", 1.0),
    "MC_RR_INT_LIM": ("rollrate_int_lim", 1.0),
    "MC_PITCHRATE_P": ("pitchrate_p", 1.0), "MC_PITCHRATE_I": ("pitchrate_i", 1.0),
    "MC_PITCHRATE_D": ("pitchrate_d", 1.0), "MC_PITCHRATE_FF": ("pitchrate_ff", 1.0),
    "MC_PR_INT_LIM": ("pitchrate_int_lim", 1.0),
    "MC_YAWRATE_P": ("yawrate_p", 1.0), "MC_YAWRATE_I": ("yawrate_i", 1.0),
    "MC_YAWRATE_D": ("yawrate_d", 1.0), "MC_YAWRATE_FF": ("yawrate_ff", 1.0),
    "MC_YR_INT_LIM": ("yawrate_int_lim", 1.0),
    "IMU_DGYRO_CUTOFF": ("dgyro_lp_hz", 1.0),
}


def gains_from_params(params: SimParams) -> Gains:
    """The :class:`Gains` a vehicle's parameter set asks for.

    PX4 flavour: every ``MPC_*``/``MC_*`` gain and limit. ArduPilot flavour: the PX4-style
    default gains with ArduCopter's limits (``ANGLE_MAX`` cdeg, ``WPNAV_SPEED*`` cm/s).
    """
    if params.flavour == "px4":
        kw = {f: float(params[name]) * k for name, (f, k) in _PX4_GAIN_PARAMS.items()}
        return Gains(**kw)
    return replace(
        Gains(),
        tilt_max_rad=math.radians(params["ANGLE_MAX"] / 100.0),
        xy_vel_max=params["WPNAV_SPEED"] / 100.0,
        z_vel_max_up=params["WPNAV_SPEED_UP"] / 100.0,
        z_vel_max_dn=params["WPNAV_SPEED_DN"] / 100.0,
        thr_idle=float(params["SIM_THR_IDLE"]),
    )


# ==========================================================================================
# Setpoints
# ==========================================================================================
@dataclass(frozen=True)
class ControllerSetpoint:
    """One vehicle's setpoint for the kernel: ``kind``, ``mask`` bits, ``values`` (SP_DIM,).

    Fields whose mask bit is clear are ignored (they may hold NaN, PX4's convention).
    """

    kind: int
    mask: int
    values: np.ndarray

    @staticmethod
    def _blank() -> np.ndarray:
        return np.full(SP_DIM, np.nan)

    @classmethod
    def off(cls) -> ControllerSetpoint:
        return cls(KIND_OFF, 0, cls._blank())

    @classmethod
    def idle(cls) -> ControllerSetpoint:
        return cls(KIND_IDLE, 0, cls._blank())

    @classmethod
    def trajectory(
        cls,
        position_enu_m=None,
        velocity_enu_mps=None,
        acceleration_enu_mps2=None,
        yaw_rad: float | None = None,
        yaw_rate_radps: float | None = None,
        mask: int | None = None,
    ) -> ControllerSetpoint:
        """Position / velocity / acceleration (3-vectors, ENU) with optional yaw or yaw rate.

        Without ``mask`` every given vector is used on all axes; pass ``mask`` to use only some
        axis groups (e.g. ``M_VEL_XY | M_POS_Z``: horizontal velocity at a held altitude).
        """
        v = cls._blank()
        auto = 0
        if position_enu_m is not None:
            v[SV_POS : SV_POS + 3] = position_enu_m
            auto |= M_POS_XY | M_POS_Z
        if velocity_enu_mps is not None:
            v[SV_VEL : SV_VEL + 3] = velocity_enu_mps
            auto |= M_VEL_XY | M_VEL_Z
        if acceleration_enu_mps2 is not None:
            v[SV_ACC : SV_ACC + 3] = acceleration_enu_mps2
            auto |= M_ACC_XY | M_ACC_Z
        if yaw_rad is not None:
            v[SV_YAW] = yaw_rad
            auto |= M_YAW
        if yaw_rate_radps is not None:
            v[SV_YAW_RATE] = yaw_rate_radps
            auto |= M_YAW_RATE
        return cls(KIND_TRAJECTORY, auto if mask is None else int(mask), v)

    @classmethod
    def attitude(
        cls, quat_wxyz, thrust_norm: float, yaw_rate_radps: float | None = None,
        climb_rate_thrust: bool = False,
    ) -> ControllerSetpoint:
        """Attitude (body -> ENU quaternion) + collective thrust 0..1 (or climb-rate thrust)."""
        v = cls._blank()
        v[SV_QUAT : SV_QUAT + 4] = quat_wxyz
        v[SV_THRUST] = thrust_norm
        mask = M_CLIMB_RATE_THRUST if climb_rate_thrust else 0
        if yaw_rate_radps is not None:
            v[SV_YAW_RATE] = yaw_rate_radps
            mask |= M_YAW_RATE
        return cls(KIND_ATTITUDE, mask, v)

    @classmethod
    def body_rates(cls, rates_flu_radps, thrust_norm: float) -> ControllerSetpoint:
        v = cls._blank()
        v[SV_RATES : SV_RATES + 3] = rates_flu_radps
        v[SV_THRUST] = thrust_norm
        return cls(KIND_RATES, 0, v)

    def with_limits(
        self, vxy_max_mps: float | None = None, vz_up_max_mps: float | None = None,
        vz_dn_max_mps: float | None = None,
    ) -> ControllerSetpoint:
        """Copy with per-setpoint speed limits (m/s) replacing the gains' limits."""
        v = self.values.copy()
        for idx, val in ((SV_VXY_MAX, vxy_max_mps), (SV_VZ_UP_MAX, vz_up_max_mps),
                         (SV_VZ_DN_MAX, vz_dn_max_mps)):
            if val is not None:
                v[idx] = val
        return ControllerSetpoint(self.kind, self.mask, v)

    @property
    def position_enu_m(self) -> np.ndarray:
        return self.values[SV_POS : SV_POS + 3]

    @property
    def velocity_enu_mps(self) -> np.ndarray:
        return self.values[SV_VEL : SV_VEL + 3]

    @property
    def acceleration_enu_mps2(self) -> np.ndarray:
        return self.values[SV_ACC : SV_ACC + 3]

    @property
    def quat_wxyz(self) -> np.ndarray:
        return self.values[SV_QUAT : SV_QUAT + 4]

    @property
    def rates_flu_radps(self) -> np.ndarray:
        return self.values[SV_RATES : SV_RATES + 3]

    @property
    def thrust_norm(self) -> float:
        return float(self.values[SV_THRUST])


class Setpoints:
    """The kernel's setpoint arrays for N vehicles: ``kind`` (N,) int64, ``mask`` (N,) int64,
    ``values`` (N, SP_DIM) float64. Initially every vehicle is ``KIND_OFF``."""

    def __init__(self, n: int) -> None:
        self.kind = np.zeros(n, dtype=np.int64)
        self.mask = np.zeros(n, dtype=np.int64)
        self.values = np.full((n, SP_DIM), np.nan)

    @property
    def n(self) -> int:
        return self.kind.shape[0]

    def set(self, i: int, sp: ControllerSetpoint) -> None:
        self.kind[i] = sp.kind
        self.mask[i] = sp.mask
        self.values[i] = sp.values

    def get(self, i: int) -> ControllerSetpoint:
        return ControllerSetpoint(int(self.kind[i]), int(self.mask[i]), self.values[i].copy())

    def set_all(self, sp: ControllerSetpoint) -> None:
        for i in range(self.n):
            self.set(i, sp)


# ==========================================================================================
# Swarm: model arrays + physical state + controller state
# ==========================================================================================
class Swarm:
    """N simulated vehicles: their models, physical state, controller memory and gains.

    The arrays are laid out once, C-contiguous with fixed dtypes, so the compiled kernel is
    dispatched with a single signature.
    """

    def __init__(
        self,
        vehicle: VehicleParams | VehicleModel | list[VehicleModel],
        n: int | None = None,
        gains: Gains | list[Gains] | None = None,
        positions_enu_m: np.ndarray | None = None,
        yaw_rad: np.ndarray | float = 0.0,
        dt_s: float = 0.001,
    ) -> None:
        if isinstance(vehicle, list):
            models = vehicle
        else:
            model = vehicle if isinstance(vehicle, VehicleModel) else VehicleModel.from_params(
                vehicle)
            models = [model] * (n if n is not None else 1)
        n = len(models)
        if not 0.0 < dt_s <= 0.002:
            raise ValueError(f"dt_s={dt_s}: the model needs a step of at most 2 ms (>= 500 Hz)")
        self.models = models
        self.dt_s = float(dt_s)
        self.phys, self.alloc, self.alloc_inv = stack_models(models)
        if positions_enu_m is None:
            positions_enu_m = np.zeros((n, 3))
        self.state = SwarmState.at_rest(positions_enu_m, yaw_rad)
        if self.state.n != n:
            raise ValueError("positions_enu_m must have one row per vehicle")
        gl = gains if isinstance(gains, list) else [gains or Gains()] * n
        self.gains = list(gl)
        self.gains_array = np.ascontiguousarray(
            np.stack([g.to_array(m) for g, m in zip(self.gains, models, strict=True)]))
        self.ctrl = np.zeros((n, CTRL_DIM))
        self.motor_cmd = np.zeros((n, 4))
        self.setpoints = Setpoints(n)

    @property
    def n(self) -> int:
        return self.state.n

    def set_gains(self, i: int, gains: Gains) -> None:
        self.gains[i] = gains
        self.gains_array[i] = gains.to_array(self.models[i])

    def step(self, n_steps: int = 1) -> None:
        """Advance ``n_steps`` physics steps with :attr:`setpoints` (compiled)."""
        step_many(self, self.setpoints, self.dt_s, n_steps)

    def copy(self) -> Swarm:
        s = object.__new__(Swarm)
        s.models = list(self.models)
        s.dt_s = self.dt_s
        s.phys, s.alloc, s.alloc_inv = self.phys.copy(), self.alloc.copy(), self.alloc_inv.copy()
        s.state = self.state.copy()
        s.gains = list(self.gains)
        s.gains_array = self.gains_array.copy()
        s.ctrl = self.ctrl.copy()
        s.motor_cmd = self.motor_cmd.copy()
        s.setpoints = Setpoints(self.n)
        s.setpoints.kind[:] = self.setpoints.kind
        s.setpoints.mask[:] = self.setpoints.mask
        s.setpoints.values[:] = self.setpoints.values
        return s

    # --- controller telemetry (ATTITUDE_TARGET, POSITION_TARGET_LOCAL_NED) ----------------
    @property
    def attitude_setpoint_quat(self) -> np.ndarray:
        """(N, 4) attitude setpoint body -> ENU of the last step."""
        return self.ctrl[:, C_Q_SP : C_Q_SP + 4]

    @property
    def thrust_setpoint(self) -> np.ndarray:
        """(N,) collective thrust setpoint 0..1 of the last step."""
        return self.ctrl[:, C_THRUST_SP]

    @property
    def rate_setpoint(self) -> np.ndarray:
        """(N, 3) FLU body-rate setpoint of the last step, rad/s."""
        return self.ctrl[:, C_RATE_SP : C_RATE_SP + 3]

    @property
    def velocity_setpoint(self) -> np.ndarray:
        """(N, 3) ENU velocity setpoint (trajectory kind) of the last step, m/s."""
        return self.ctrl[:, C_VEL_SP : C_VEL_SP + 3]

    @property
    def acceleration_setpoint(self) -> np.ndarray:
        """(N, 3) ENU acceleration setpoint (trajectory kind) of the last step, m/s^2."""
        return self.ctrl[:, C_ACC_SP : C_ACC_SP + 3]


# ==========================================================================================
# Compiled controller (numba, scalar)
# ==========================================================================================
@njit(cache=False)  # compiled into (and cached with) the kernel
def _lp_alpha(dt, fc):  # pragma: no cover - compiled
    if fc <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * fc)
    return dt / (dt + rc)


@njit(cache=False)  # compiled into (and cached with) the kernel
def _qmul(aw, ax, ay, az, bw, bx, by, bz):  # pragma: no cover - compiled
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@njit(cache=False)  # compiled into (and cached with) the kernel
def _canon(w, x, y, z):  # pragma: no cover - compiled
    """PX4 Quaternion::canonical(): sign of the first component with |.| > FLT_EPSILON."""
    if abs(w) > _FLT_EPS:
        s = 1.0 if w > 0.0 else -1.0
    elif abs(x) > _FLT_EPS:
        s = 1.0 if x > 0.0 else -1.0
    elif abs(y) > _FLT_EPS:
        s = 1.0 if y > 0.0 else -1.0
    elif abs(z) > _FLT_EPS:
        s = 1.0 if z > 0.0 else -1.0
    else:
        s = 1.0
    return w * s, x * s, y * s, z * s


@njit(cache=False)  # compiled into (and cached with) the kernel
def _quat_from_dcm(r00, r01, r02, r10, r11, r12, r20, r21, r22):  # pragma: no cover
    """PX4 Quaternion(Dcm) (Shepperd)."""
    t = r00 + r11 + r22
    if t > 0.0:
        t = math.sqrt(1.0 + t)
        w = 0.5 * t
        t = 0.5 / t
        return w, (r21 - r12) * t, (r02 - r20) * t, (r10 - r01) * t
    if r00 > r11 and r00 > r22:
        t = math.sqrt(1.0 + r00 - r11 - r22)
        x = 0.5 * t
        t = 0.5 / t
        return (r21 - r12) * t, x, (r10 + r01) * t, (r02 + r20) * t
    if r11 > r22:
        t = math.sqrt(1.0 - r00 + r11 - r22)
        y = 0.5 * t
        t = 0.5 / t
        return (r02 - r20) * t, (r10 + r01) * t, y, (r21 + r12) * t
    t = math.sqrt(1.0 - r00 - r11 + r22)
    z = 0.5 * t
    t = 0.5 / t
    return (r10 - r01) * t, (r02 + r20) * t, (r21 + r12) * t, z


@njit(cache=False)  # compiled into (and cached with) the kernel
def _bodyz_to_attitude(bx, by, bz, yaw):  # pragma: no cover - compiled
    """PX4 ControlMath::bodyzToAttitude in ENU/FLU: body z along (bx, by, bz), heading yaw."""
    if bx * bx + by * by + bz * bz < _FLT_EPS:
        bz = 1.0
    n = math.sqrt(bx * bx + by * by + bz * bz)
    bx /= n
    by /= n
    bz /= n
    ycx = -math.sin(yaw)
    ycy = math.cos(yaw)
    # body_x = y_C x body_z  (y_C has no z component)
    xx = ycy * bz
    xy = -ycx * bz
    xz = ycx * by - ycy * bx
    if bz < 0.0:
        xx, xy, xz = -xx, -xy, -xz
    if abs(bz) < 1e-6:
        xx, xy, xz = 0.0, 0.0, 1.0
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx /= n
    xy /= n
    xz /= n
    # body_y = body_z x body_x
    yx = by * xz - bz * xy
    yy = bz * xx - bx * xz
    yz = bx * xy - by * xx
    return _quat_from_dcm(xx, yx, bx, xy, yy, by, xz, yz, bz)


@njit(cache=False)  # compiled into (and cached with) the kernel
def _attitude_control(qw, qx, qy, qz, dw, dx, dy, dz, yaw_rate_ff, g):  # pragma: no cover
    """PX4 AttitudeControl::update: body-rate setpoint (FLU, rad/s) from attitude error."""
    ezx = 2.0 * (qx * qz + qw * qy)
    ezy = 2.0 * (qy * qz - qw * qx)
    ezz = qw * qw - qx * qx - qy * qy + qz * qz
    dzx = 2.0 * (dx * dz + dw * dy)
    dzy = 2.0 * (dy * dz - dw * dx)
    dzz = dw * dw - dx * dx - dy * dy + dz * dz
    # quaternion rotating e_z onto e_z_d (matrix::Quaternion(src, dst))
    crx = ezy * dzz - ezz * dzy
    cry = ezz * dzx - ezx * dzz
    crz = ezx * dzy - ezy * dzx
    dot = ezx * dzx + ezy * dzy + ezz * dzz
    if math.sqrt(crx * crx + cry * cry + crz * crz) < 1e-5 and dot < 0.0:
        ax_ = abs(ezx)
        ay_ = abs(ezy)
        az_ = abs(ezz)
        if ax_ < ay_:
            if ax_ < az_:
                ux, uy, uz = 1.0, 0.0, 0.0
            else:
                ux, uy, uz = 0.0, 0.0, 1.0
        else:
            if ay_ < az_:
                ux, uy, uz = 0.0, 1.0, 0.0
            else:
                ux, uy, uz = 0.0, 0.0, 1.0
        rw = 0.0
        rx = ezy * uz - ezz * uy
        ry = ezz * ux - ezx * uz
        rz = ezx * uy - ezy * ux
    else:
        rw = dot + math.sqrt((ezx * ezx + ezy * ezy + ezz * ezz) * (dzx * dzx + dzy * dzy
                                                                     + dzz * dzz))
        rx, ry, rz = crx, cry, crz
    n = math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
    rw /= n
    rx /= n
    ry /= n
    rz /= n
    if abs(rx) > 1.0 - 1e-5 or abs(ry) > 1.0 - 1e-5:
        rw, rx, ry, rz = dw, dx, dy, dz
    else:
        rw, rx, ry, rz = _qmul(rw, rx, ry, rz, qw, qx, qy, qz)
    # mix full and reduced attitude: yaw part weighted by yaw_weight
    mw, mx, my, mz = _qmul(rw, -rx, -ry, -rz, dw, dx, dy, dz)
    mw, mx, my, mz = _canon(mw, mx, my, mz)
    mw = min(max(mw, -1.0), 1.0)
    mz = min(max(mz, -1.0), 1.0)
    yw = g[G_YAW_WEIGHT]
    fw, fx, fy, fz = _qmul(rw, rx, ry, rz, math.cos(yw * math.acos(mw)), 0.0, 0.0,
                           math.sin(yw * math.asin(mz)))
    # error quaternion q^-1 qd
    ew, ex, ey, ez = _qmul(qw, -qx, -qy, -qz, fw, fx, fy, fz)
    ew, ex, ey, ez = _canon(ew, ex, ey, ez)
    rp = 2.0 * ex * g[G_ATT_P]
    rq = 2.0 * ey * g[G_ATT_P + 1]
    rr = 2.0 * ez * g[G_ATT_P + 2]
    # yaw-rate feed-forward about inertial z, expressed in the body frame (third row of R)
    rp += 2.0 * (qx * qz - qw * qy) * yaw_rate_ff
    rq += 2.0 * (qy * qz + qw * qx) * yaw_rate_ff
    rr += (qw * qw - qx * qx - qy * qy + qz * qz) * yaw_rate_ff
    return _limit_rates(rp, rq, rr, g)


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _limit_rates(rp, rq, rr, g):  # pragma: no cover - compiled
    """A body-rate setpoint within ``MC_*RATE_MAX``."""
    lim = g[G_RATE_MAX]
    rp = min(max(rp, -lim), lim)
    lim = g[G_RATE_MAX + 1]
    rq = min(max(rq, -lim), lim)
    lim = g[G_RATE_MAX + 2]
    rr = min(max(rr, -lim), lim)
    return rp, rq, rr


@njit(cache=False)  # compiled into (and cached with) the kernel
def _wrap_pi(a):  # pragma: no cover - compiled
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _estimate_rates(s, c, g, dt, yaw):  # pragma: no cover - compiled
    """The estimators: filtered derivatives of velocity and body rates (seeded on the
    first call, when the yaw hold starts at the current yaw)."""
    if c[C_INIT] == 0.0:
        for j in range(3):
            c[C_VEL_PREV + j] = s[3 + j]
            c[C_VEL_DOT + j] = 0.0
            c[C_OMEGA_PREV + j] = s[10 + j]
            c[C_OMEGA_DOT + j] = 0.0
        c[C_YAW_HOLD] = yaw
        c[C_INIT] = 1.0
    av = _lp_alpha(dt, g[G_VELD_LP])
    ao = _lp_alpha(dt, g[G_DGYRO_LP])
    for j in range(3):
        raw = (s[3 + j] - c[C_VEL_PREV + j]) / dt
        c[C_VEL_DOT + j] += av * (raw - c[C_VEL_DOT + j])
        c[C_VEL_PREV + j] = s[3 + j]
        raw = (s[10 + j] - c[C_OMEGA_PREV + j]) / dt
        c[C_OMEGA_DOT + j] += ao * (raw - c[C_OMEGA_DOT + j])
        c[C_OMEGA_PREV + j] = s[10 + j]


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _stop_motors(s, c, kind, g, ph, yaw, wcmd):  # pragma: no cover - compiled
    """OFF (or anything unknown): motors stopped; IDLE: ground idle. Resets the loops."""
    wmin = ph[P_WMIN]
    wmax = ph[P_WMAX]
    for j in range(3):
        c[C_VEL_INT + j] = 0.0
        c[C_RATE_INT + j] = 0.0
        c[C_RATE_SP + j] = 0.0
        c[C_TORQUE_SP + j] = 0.0
    for j in range(6):
        c[C_SAT + j] = 0.0
    c[C_YAW_HOLD] = yaw
    c[C_Q_SP] = s[6]
    c[C_Q_SP + 1] = s[7]
    c[C_Q_SP + 2] = s[8]
    c[C_Q_SP + 3] = s[9]
    if kind == KIND_IDLE:
        thr = g[G_THR_IDLE]
        w = math.sqrt(thr * g[G_THRUST_MAX_N] / (4.0 * ph[P_KT]))
        w = min(max(w, wmin), wmax)
    else:
        thr = 0.0
        w = wmin
    c[C_THRUST_SP] = thr
    for j in range(4):
        wcmd[j] = w


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _velocity_setpoint(s, mask, sv, g, vup, vdn):  # pragma: no cover - compiled
    """The velocity setpoint of a trajectory setpoint: the position loop's P term plus the
    feed-forward velocity (whichever the mask uses), limited. Returns ``vsx, vsy, vsz,
    has_vxy, has_vz``."""
    vxy_max = sv[SV_VXY_MAX] if sv[SV_VXY_MAX] > 0.0 else g[G_XY_VEL_MAX]
    has_vxy = False
    has_vz = False
    vsx = 0.0
    vsy = 0.0
    vsz = 0.0
    if mask & M_POS_XY:
        vsx = g[G_XY_P] * (sv[SV_POS] - s[0])
        vsy = g[G_XY_P] * (sv[SV_POS + 1] - s[1])
        if mask & M_VEL_XY:
            vsx += sv[SV_VEL]
            vsy += sv[SV_VEL + 1]
        has_vxy = True
    elif mask & M_VEL_XY:
        vsx = sv[SV_VEL]
        vsy = sv[SV_VEL + 1]
        has_vxy = True
    if mask & M_POS_Z:
        vsz = g[G_Z_P] * (sv[SV_POS + 2] - s[2])
        if mask & M_VEL_Z:
            vsz += sv[SV_VEL + 2]
        has_vz = True
    elif mask & M_VEL_Z:
        vsz = sv[SV_VEL + 2]
        has_vz = True
    if has_vxy:
        nv = math.sqrt(vsx * vsx + vsy * vsy)
        if nv > vxy_max:
            vsx *= vxy_max / nv
            vsy *= vxy_max / nv
    if has_vz:
        vsz = min(max(vsz, -vdn), vup)
    return vsx, vsy, vsz, has_vxy, has_vz


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _thrust_vector(ax, ay, az, grav, hover, g):  # pragma: no cover - compiled
    """An acceleration setpoint as a normalised thrust vector ``tx, ty, tz``: tilt-limited,
    at least the minimum thrust, vertical priority with a horizontal margin."""
    # acceleration -> thrust direction (decoupled: vertical acceleration does not tilt)
    bx = ax
    by = ay
    bz = grav
    nb = math.sqrt(bx * bx + by * by + bz * bz)
    bx /= nb
    by /= nb
    bz /= nb
    tilt_max = g[G_TILT_MAX]
    if bz < math.cos(tilt_max):
        nh = math.sqrt(bx * bx + by * by)
        bx = bx / nh * math.sin(tilt_max)
        by = by / nh * math.sin(tilt_max)
        bz = math.cos(tilt_max)
    coll = (az + grav) * (hover / grav) / bz
    if coll < g[G_THR_MIN]:
        coll = g[G_THR_MIN]
    tx = bx * coll
    ty = by * coll
    tz = bz * coll
    # vertical priority, keeping a horizontal margin
    thr_max = g[G_THR_MAX]
    txy = math.sqrt(tx * tx + ty * ty)
    alloc_h = min(txy, g[G_THR_XY_MARG])
    tz_max2 = thr_max * thr_max - alloc_h * alloc_h
    tz_max = math.sqrt(tz_max2) if tz_max2 > 0.0 else 0.0
    if tz > tz_max:
        tz = tz_max
    txy_max2 = thr_max * thr_max - tz * tz
    txy_max = math.sqrt(txy_max2) if txy_max2 > 0.0 else 0.0
    if txy > txy_max:
        tx = tx / txy * txy_max
        ty = ty / txy * txy_max
    return tx, ty, tz


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _trajectory_control(s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt):  # pragma: no cover
    """Position, velocity and acceleration setpoints through the velocity loop (with its
    integrators) to an attitude and thrust: ``dw, dx, dy, dz, thrust, yaw_rate_ff``. Records
    the acceleration and velocity setpoints in ``c``."""
    vx = s[3]
    vy = s[4]
    vz = s[5]
    yaw_rate_ff = 0.0
    vsx, vsy, vsz, has_vxy, has_vz = _velocity_setpoint(s, mask, sv, g, vup, vdn)
    ax = 0.0
    ay = 0.0
    az = 0.0
    if mask & M_ACC_XY:
        ax = sv[SV_ACC]
        ay = sv[SV_ACC + 1]
    if mask & M_ACC_Z:
        az = sv[SV_ACC + 2]
    ex = 0.0
    ey = 0.0
    ez = 0.0
    if has_vxy:
        ex = vsx - vx
        ey = vsy - vy
        ax += g[G_XY_VEL_P] * ex + c[C_VEL_INT] - g[G_XY_VEL_D] * c[C_VEL_DOT]
        ay += g[G_XY_VEL_P] * ey + c[C_VEL_INT + 1] - g[G_XY_VEL_D] * c[C_VEL_DOT + 1]
    if has_vz:
        ez = vsz - vz
        az += g[G_Z_VEL_P] * ez + c[C_VEL_INT + 2] - g[G_Z_VEL_D] * c[C_VEL_DOT + 2]
    tx, ty, tz = _thrust_vector(ax, ay, az, grav, hover, g)
    thr_max = g[G_THR_MAX]
    # integrator anti-windup
    if (tz <= g[G_THR_MIN] and ez <= 0.0) or (tz >= thr_max and ez >= 0.0):
        ez = 0.0
    if has_vxy:
        apx = tx * grav / hover
        apy = ty * grav / hover
        if ax * ax + ay * ay > apx * apx + apy * apy:
            lx = apx
            ly = apy
        else:
            lx = ax
            ly = ay
        arw = 2.0 / g[G_XY_VEL_P]
        ex -= arw * (ax - lx)
        ey -= arw * (ay - ly)
    if not landed:
        if has_vxy:
            c[C_VEL_INT] += ex * g[G_XY_VEL_I] * dt
            c[C_VEL_INT + 1] += ey * g[G_XY_VEL_I] * dt
        if has_vz:
            iz = c[C_VEL_INT + 2] + ez * g[G_Z_VEL_I] * dt
            c[C_VEL_INT + 2] = min(max(iz, -grav), grav)
    # yaw
    if mask & M_YAW:
        yaw_sp = sv[SV_YAW]
        c[C_YAW_HOLD] = yaw_sp
    elif mask & M_YAW_RATE:
        c[C_YAW_HOLD] = _wrap_pi(c[C_YAW_HOLD] + sv[SV_YAW_RATE] * dt)
        yaw_sp = c[C_YAW_HOLD]
    else:
        yaw_sp = c[C_YAW_HOLD]
    if mask & M_YAW_RATE:
        yaw_rate_ff = sv[SV_YAW_RATE]
    dw, dx, dy, dz = _bodyz_to_attitude(tx, ty, tz, yaw_sp)
    thrust = math.sqrt(tx * tx + ty * ty + tz * tz)
    c[C_ACC_SP] = ax
    c[C_ACC_SP + 1] = ay
    c[C_ACC_SP + 2] = az
    c[C_VEL_SP] = vsx if has_vxy else 0.0
    c[C_VEL_SP + 1] = vsy if has_vxy else 0.0
    c[C_VEL_SP + 2] = vsz if has_vz else 0.0
    return dw, dx, dy, dz, thrust, yaw_rate_ff


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _attitude_setpoint(s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt):  # pragma: no cover
    """An attitude setpoint with a thrust, or with a climb rate through the vertical velocity
    loop (``M_CLIMB_RATE_THRUST``): ``dw, dx, dy, dz, thrust, yaw_rate_ff``."""
    vz = s[5]
    yaw_rate_ff = 0.0
    dw = sv[SV_QUAT]
    dx = sv[SV_QUAT + 1]
    dy = sv[SV_QUAT + 2]
    dz = sv[SV_QUAT + 3]
    nq = math.sqrt(dw * dw + dx * dx + dy * dy + dz * dz)
    dw /= nq
    dx /= nq
    dy /= nq
    dz /= nq
    if mask & M_CLIMB_RATE_THRUST:
        u = sv[SV_THRUST]
        vsz = (u - 0.5) * 2.0 * (vup if u >= 0.5 else vdn)
        ez = vsz - vz
        az = g[G_Z_VEL_P] * ez + c[C_VEL_INT + 2] - g[G_Z_VEL_D] * c[C_VEL_DOT + 2]
        r33 = dw * dw - dx * dx - dy * dy + dz * dz
        r33 = max(r33, math.cos(g[G_TILT_MAX]))
        thrust = (az + grav) * (hover / grav) / r33
        thrust = min(max(thrust, g[G_THR_MIN]), g[G_THR_MAX])
        if (thrust <= g[G_THR_MIN] and ez <= 0.0) or (thrust >= g[G_THR_MAX] and ez >= 0.0):
            ez = 0.0
        if not landed:
            iz = c[C_VEL_INT + 2] + ez * g[G_Z_VEL_I] * dt
            c[C_VEL_INT + 2] = min(max(iz, -grav), grav)
        c[C_ACC_SP + 2] = az
        c[C_VEL_SP + 2] = vsz
    else:
        thrust = min(max(sv[SV_THRUST], 0.0), 1.0)
    if mask & M_YAW_RATE:
        yaw_rate_ff = sv[SV_YAW_RATE]
    c[C_YAW_HOLD] = math.atan2(2.0 * (dw * dz + dx * dy), 1.0 - 2.0 * (dy * dy + dz * dz))
    return dw, dx, dy, dz, thrust, yaw_rate_ff


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _rate_control(s, landed, c, g, rsp_p, rsp_q, rsp_r, dt):  # pragma: no cover
    """The rate controller: normalised torques ``tau0, tau1, tau2`` for the body-rate
    setpoint; its integrators stop where the mixer saturated."""
    tau0 = 0.0
    tau1 = 0.0
    tau2 = 0.0
    for a in range(3):
        if a == 0:
            rsp = rsp_p
        elif a == 1:
            rsp = rsp_q
        else:
            rsp = rsp_r
        e = rsp - s[10 + a]
        t = (g[G_RATE_P + a] * e + c[C_RATE_INT + a] - g[G_RATE_D + a] * c[C_OMEGA_DOT + a]
             + g[G_RATE_FF + a] * rsp)
        if not landed:
            if c[C_SAT + 2 * a] > 0.0 and e > 0.0:
                e = 0.0
            if c[C_SAT + 2 * a + 1] > 0.0 and e < 0.0:
                e = 0.0
            fi = e / _I_FACTOR_RATE
            fi = max(0.0, 1.0 - fi * fi)
            ri = c[C_RATE_INT + a] + fi * g[G_RATE_I + a] * e * dt
            lim = g[G_RATE_ILIM + a]
            c[C_RATE_INT + a] = min(max(ri, -lim), lim)
        if a == 0:
            tau0 = t
        elif a == 1:
            tau1 = t
        else:
            tau2 = t
    return tau0, tau1, tau2


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _yaw_room(f0, f1, f2, f3, y0, y1, y2, y3, lo2, hi2):  # pragma: no cover - compiled
    """How much of the yaw part ``y`` fits on top of the motors' ``f`` within ``[lo2, hi2]``:
    the largest ``k <= 1`` (before clipping at 0)."""
    ks = 1.0
    for j in range(4):
        if j == 0:
            fj = f0
            yj = y0
        elif j == 1:
            fj = f1
            yj = y1
        elif j == 2:
            fj = f2
            yj = y2
        else:
            fj = f3
            yj = y3
        if yj > 0.0:
            ks = min(ks, (hi2 - fj) / yj)
        elif yj < 0.0:
            ks = min(ks, (lo2 - fj) / yj)
    return ks


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _mix(c, thrust, tau0, tau1, tau2, g, ainv, wmin, wmax, wcmd):  # pragma: no cover
    """The mixer: ``A^-1`` on ``[T, tau]``, thrust, roll and pitch first, yaw scaled into what
    is left; writes the motor speed commands ``wcmd`` and the saturation flags."""
    big_t = thrust * g[G_THRUST_MAX_N]
    t_x = tau0 * g[G_TAU_SCALE]
    t_y = tau1 * g[G_TAU_SCALE + 1]
    t_z = tau2 * g[G_TAU_SCALE + 2]
    lo2 = wmin * wmin
    hi2 = wmax * wmax
    f0 = ainv[0, 0] * big_t
    f1 = ainv[1, 0] * big_t
    f2 = ainv[2, 0] * big_t
    f3 = ainv[3, 0] * big_t
    r0 = ainv[0, 1] * t_x + ainv[0, 2] * t_y
    r1 = ainv[1, 1] * t_x + ainv[1, 2] * t_y
    r2 = ainv[2, 1] * t_x + ainv[2, 2] * t_y
    r3 = ainv[3, 1] * t_x + ainv[3, 2] * t_y
    y0 = ainv[0, 3] * t_z
    y1 = ainv[1, 3] * t_z
    y2 = ainv[2, 3] * t_z
    y3 = ainv[3, 3] * t_z
    for j in range(6):
        c[C_SAT + j] = 0.0
    span = max(max(r0, r1), max(r2, r3)) - min(min(r0, r1), min(r2, r3))
    if span > hi2 - lo2:
        k = (hi2 - lo2) / span
        r0 *= k
        r1 *= k
        r2 *= k
        r3 *= k
        if t_x > 0.0:
            c[C_SAT] = 1.0
        elif t_x < 0.0:
            c[C_SAT + 1] = 1.0
        if t_y > 0.0:
            c[C_SAT + 2] = 1.0
        elif t_y < 0.0:
            c[C_SAT + 3] = 1.0
    f0 += r0
    f1 += r1
    f2 += r2
    f3 += r3
    hi = max(max(f0, f1), max(f2, f3))
    lo = min(min(f0, f1), min(f2, f3))
    shift = 0.0
    if hi > hi2:
        shift = hi2 - hi
    elif lo < lo2:
        shift = lo2 - lo
    f0 += shift
    f1 += shift
    f2 += shift
    f3 += shift
    ks = _yaw_room(f0, f1, f2, f3, y0, y1, y2, y3, lo2, hi2)
    if ks < 0.0:
        ks = 0.0
    if ks < 1.0:
        if t_z > 0.0:
            c[C_SAT + 4] = 1.0
        elif t_z < 0.0:
            c[C_SAT + 5] = 1.0
    f0 += ks * y0
    f1 += ks * y1
    f2 += ks * y2
    f3 += ks * y3
    wcmd[0] = min(max(math.sqrt(max(f0, 0.0)), wmin), wmax)
    wcmd[1] = min(max(math.sqrt(max(f1, 0.0)), wmin), wmax)
    wcmd[2] = min(max(math.sqrt(max(f2, 0.0)), wmin), wmax)
    wcmd[3] = min(max(math.sqrt(max(f3, 0.0)), wmin), wmax)


@njit(cache=False)  # compiled into (and cached with) the kernel
def _control_vehicle(s, landed, c, kind, mask, sv, g, ph, ainv, dt, wcmd):  # pragma: no cover
    """One controller step for one vehicle: updates controller memory ``c`` and writes the
    motor speed commands ``wcmd`` (4,) rad/s. Mirrors :func:`_control_one_reference`."""
    qw = s[6]
    qx = s[7]
    qy = s[8]
    qz = s[9]
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    grav = ph[P_G]
    _estimate_rates(s, c, g, dt, yaw)
    for j in range(3):
        c[C_ACC_SP + j] = 0.0
        c[C_VEL_SP + j] = 0.0
    if kind != KIND_TRAJECTORY and kind != KIND_ATTITUDE and kind != KIND_RATES:
        _stop_motors(s, c, kind, g, ph, yaw, wcmd)
        return
    hover = g[G_THR_HOVER]
    vup = sv[SV_VZ_UP_MAX] if sv[SV_VZ_UP_MAX] > 0.0 else g[G_Z_VEL_UP]
    vdn = sv[SV_VZ_DN_MAX] if sv[SV_VZ_DN_MAX] > 0.0 else g[G_Z_VEL_DN]
    rsp_p = 0.0
    rsp_q = 0.0
    rsp_r = 0.0
    if kind == KIND_TRAJECTORY:
        dw, dx, dy, dz, thrust, yaw_rate_ff = _trajectory_control(
            s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt
        )
    elif kind == KIND_ATTITUDE:
        dw, dx, dy, dz, thrust, yaw_rate_ff = _attitude_setpoint(
            s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt
        )
    else:  # KIND_RATES: the attitude setpoint recorded is the current attitude
        dw = qw
        dx = qx
        dy = qy
        dz = qz
        yaw_rate_ff = 0.0
        rsp_p = sv[SV_RATES]
        rsp_q = sv[SV_RATES + 1]
        rsp_r = sv[SV_RATES + 2]
        thrust = min(max(sv[SV_THRUST], 0.0), 1.0)
        c[C_YAW_HOLD] = yaw
    if kind == KIND_RATES:
        rsp_p, rsp_q, rsp_r = _limit_rates(rsp_p, rsp_q, rsp_r, g)
    else:
        rsp_p, rsp_q, rsp_r = _attitude_control(qw, qx, qy, qz, dw, dx, dy, dz,
                                                yaw_rate_ff, g)
    tau0, tau1, tau2 = _rate_control(s, landed, c, g, rsp_p, rsp_q, rsp_r, dt)
    _mix(c, thrust, tau0, tau1, tau2, g, ainv, ph[P_WMIN], ph[P_WMAX], wcmd)
    c[C_Q_SP] = dw
    c[C_Q_SP + 1] = dx
    c[C_Q_SP + 2] = dy
    c[C_Q_SP + 3] = dz
    c[C_THRUST_SP] = thrust
    c[C_RATE_SP] = rsp_p
    c[C_RATE_SP + 1] = rsp_q
    c[C_RATE_SP + 2] = rsp_r
    c[C_TORQUE_SP] = tau0
    c[C_TORQUE_SP + 1] = tau1
    c[C_TORQUE_SP + 2] = tau2


def _dependency_digest() -> str:
    """sha256 of dynamics.py: the kernel inlines its functions and constants, and numba's cache
    only watches the file a cached function is defined in."""
    return hashlib.sha256(Path(_dynamics_module.__file__).read_bytes()).hexdigest()


def _build_step_kernel(deps_digest: str):
    """The compiled swarm step. ``deps_digest`` is a closure variable, so numba hashes it into
    the cache index key: an edit to dynamics.py recompiles the kernel instead of loading a
    stale one."""

    @njit(cache=True)
    def step_kernel(x, landed, ctrl, wcmd, sp_kind, sp_mask, sp_val, phys, alloc, alloc_inv,
                    gains, dt, n_steps):  # pragma: no cover - compiled
        if len(deps_digest) == 0:
            return
        n = x.shape[0]
        s = np.empty(STATE_DIM)
        k1 = np.empty(STATE_DIM)
        k2 = np.empty(STATE_DIM)
        k3 = np.empty(STATE_DIM)
        k4 = np.empty(STATE_DIM)
        tmp = np.empty(STATE_DIM)
        for _ in range(n_steps):
            for i in range(n):
                _control_vehicle(x[i], landed[i], ctrl[i], sp_kind[i], sp_mask[i], sp_val[i],
                                 gains[i], phys[i], alloc_inv[i], dt, wcmd[i])
                _rk4_vehicle(x, i, wcmd[i], phys[i], alloc[i], dt, s, k1, k2, k3, k4, tmp)
                landed[i] = _ground_contact(x[i], phys[i], alloc[i])

    return step_kernel


_step_kernel = _build_step_kernel(_dependency_digest())


def step_many(swarm: Swarm, commands: Setpoints, dt_s: float, n_steps: int) -> None:
    """Advance the whole swarm ``n_steps`` steps of ``dt_s`` (<= 2 ms) in one compiled call.

    Each step, for every vehicle: the controller cascade turns ``commands`` (held over the
    call) and the current state into motor speed commands, then RK4 advances the physics and
    the ground contact is applied. In place on ``swarm``; ``swarm.state.t_s`` advances.
    """
    if not 0.0 < dt_s <= 0.002:
        raise ValueError(f"dt_s={dt_s}: the model needs a step of at most 2 ms (>= 500 Hz)")
    st = swarm.state
    _step_kernel(st.x, st.landed, swarm.ctrl, swarm.motor_cmd, commands.kind, commands.mask,
                 commands.values, swarm.phys, swarm.alloc, swarm.alloc_inv, swarm.gains_array,
                 float(dt_s), int(n_steps))
    st.t_s += n_steps * dt_s


# ==========================================================================================
# Reference controller (readable numpy, one vehicle at a time)
# ==========================================================================================
def _q_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def _q_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _q_canonical(q: np.ndarray) -> np.ndarray:
    for v in q:
        if abs(v) > _FLT_EPS:
            return q * np.sign(v)
    return q


def _q_from_dcm(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> quaternion (Shepperd's method, branch on the largest diagonal)."""
    t = np.trace(r)
    if t > 0.0:
        w = 0.5 * np.sqrt(1.0 + t)
        return np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                         (r[1, 0] - r[0, 1]) / (4 * w)])
    if r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        x = 0.5 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        return np.array([(r[2, 1] - r[1, 2]) / (4 * x), x, (r[1, 0] + r[0, 1]) / (4 * x),
                         (r[0, 2] + r[2, 0]) / (4 * x)])
    if r[1, 1] > r[2, 2]:
        y = 0.5 * np.sqrt(1.0 - r[0, 0] + r[1, 1] - r[2, 2])
        return np.array([(r[0, 2] - r[2, 0]) / (4 * y), (r[1, 0] + r[0, 1]) / (4 * y), y,
                         (r[2, 1] + r[1, 2]) / (4 * y)])
    z = 0.5 * np.sqrt(1.0 - r[0, 0] - r[1, 1] + r[2, 2])
    return np.array([(r[1, 0] - r[0, 1]) / (4 * z), (r[0, 2] + r[2, 0]) / (4 * z),
                     (r[2, 1] + r[1, 2]) / (4 * z), z])


def _q_between(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Shortest-arc quaternion rotating ``src`` onto ``dst`` (matrix::Quaternion(src, dst))."""
    cr = np.cross(src, dst)
    dot = src @ dst
    if np.linalg.norm(cr) < 1e-5 and dot < 0.0:
        a = np.abs(src)
        if a[0] < a[1]:
            u = np.array([1.0, 0, 0]) if a[0] < a[2] else np.array([0, 0, 1.0])
        else:
            u = np.array([0, 1.0, 0]) if a[1] < a[2] else np.array([0, 0, 1.0])
        q = np.concatenate([[0.0], np.cross(src, u)])
    else:
        q = np.concatenate([[dot + np.sqrt((src @ src) * (dst @ dst))], cr])
    return q / np.linalg.norm(q)


def bodyz_to_attitude_reference(body_z: np.ndarray, yaw: float) -> np.ndarray:
    """Quaternion whose body z is ``body_z`` (ENU) with heading ``yaw`` (PX4 bodyzToAttitude)."""
    bz = np.array(body_z, dtype=float)
    if bz @ bz < _FLT_EPS:
        bz[2] = 1.0
    bz /= np.linalg.norm(bz)
    y_c = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    bx = np.cross(y_c, bz)
    if bz[2] < 0.0:
        bx = -bx
    if abs(bz[2]) < 1e-6:
        bx = np.array([0.0, 0.0, 1.0])
    bx /= np.linalg.norm(bx)
    by = np.cross(bz, bx)
    return _q_from_dcm(np.column_stack([bx, by, bz]))


def attitude_control_reference(q: np.ndarray, qd: np.ndarray, yaw_rate_ff: float,
                               g: np.ndarray) -> np.ndarray:
    """PX4 AttitudeControl::update (reduced attitude first, yaw weighted), FLU rates rad/s."""
    r = rotation_matrix(q)[0]
    e_z = r[:, 2]
    e_z_d = rotation_matrix(qd)[0][:, 2]
    qd_red = _q_between(e_z, e_z_d)
    if abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5:
        qd_red = qd.copy()
    else:
        qd_red = _q_mul(qd_red, q)
    q_mix = _q_canonical(_q_mul(_q_conj(qd_red), qd))
    mw = np.clip(q_mix[0], -1.0, 1.0)
    mz = np.clip(q_mix[3], -1.0, 1.0)
    w = g[G_YAW_WEIGHT]
    qd_full = _q_mul(qd_red, np.array([np.cos(w * np.arccos(mw)), 0, 0, np.sin(w * np.arcsin(mz))]))
    qe = _q_canonical(_q_mul(_q_conj(q), qd_full))
    rates = 2.0 * qe[1:] * g[G_ATT_P : G_ATT_P + 3]
    rates = rates + r[2, :] * yaw_rate_ff  # R^T e3: inertial z in the body frame
    lim = g[G_RATE_MAX : G_RATE_MAX + 3]
    return np.clip(rates, -lim, lim)


def _thrust_vector_reference(acc, grav, hover, g):
    """Reference of :func:`_thrust_vector`: the normalised thrust vector (3,) of an
    acceleration setpoint."""
    # acceleration -> thrust vector: tilt from horizontal acceleration only, tilt limited
    body_z = np.array([acc[0], acc[1], grav])
    body_z /= np.linalg.norm(body_z)
    tilt_max = g[G_TILT_MAX]
    if body_z[2] < np.cos(tilt_max):
        h = body_z[:2] / np.linalg.norm(body_z[:2])
        body_z = np.array([h[0] * np.sin(tilt_max), h[1] * np.sin(tilt_max),
                           np.cos(tilt_max)])
    coll = max((acc[2] + grav) * (hover / grav) / body_z[2], g[G_THR_MIN])
    thr = body_z * coll
    # saturate: vertical first, keeping MPC_THR_XY_MARG of horizontal thrust
    thr_max = g[G_THR_MAX]
    txy = np.hypot(thr[0], thr[1])
    alloc_h = min(txy, g[G_THR_XY_MARG])
    thr[2] = min(thr[2], np.sqrt(max(thr_max**2 - alloc_h**2, 0.0)))
    txy_max = np.sqrt(max(thr_max**2 - thr[2] ** 2, 0.0))
    if txy > txy_max:
        thr[:2] *= txy_max / txy
    return thr


def _trajectory_control_reference(s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt):
    """Reference of :func:`_trajectory_control`: ``qd, thrust, yaw_rate_ff``."""
    v = s[3:6]
    yaw_rate_ff = 0.0
    vel_int = c[C_VEL_INT : C_VEL_INT + 3]  # view: updated in place
    vel_dot = c[C_VEL_DOT : C_VEL_DOT + 3]
    vxy_max = sv[SV_VXY_MAX] if sv[SV_VXY_MAX] > 0.0 else g[G_XY_VEL_MAX]
    pos_sp, vel_ff, acc_ff = sv[SV_POS : SV_POS + 3], sv[SV_VEL : SV_VEL + 3], sv[SV_ACC :
                                                                                  SV_ACC + 3]
    vel_sp = np.zeros(3)
    has_xy = bool(mask & (M_POS_XY | M_VEL_XY))
    has_z = bool(mask & (M_POS_Z | M_VEL_Z))
    # position P (+ velocity feed-forward) -> velocity setpoint
    if mask & M_POS_XY:
        vel_sp[:2] = g[G_XY_P] * (pos_sp[:2] - s[:2]) + (vel_ff[:2] if mask & M_VEL_XY else 0)
    elif mask & M_VEL_XY:
        vel_sp[:2] = vel_ff[:2]
    if mask & M_POS_Z:
        vel_sp[2] = g[G_Z_P] * (pos_sp[2] - s[2]) + (vel_ff[2] if mask & M_VEL_Z else 0)
    elif mask & M_VEL_Z:
        vel_sp[2] = vel_ff[2]
    nxy = np.hypot(vel_sp[0], vel_sp[1])
    if has_xy and nxy > vxy_max:
        vel_sp[:2] *= vxy_max / nxy
    if has_z:
        vel_sp[2] = np.clip(vel_sp[2], -vdn, vup)
    # velocity PID -> acceleration setpoint (+ feed-forward)
    acc = np.zeros(3)
    if mask & M_ACC_XY:
        acc[:2] = acc_ff[:2]
    if mask & M_ACC_Z:
        acc[2] = acc_ff[2]
    err = np.zeros(3)
    if has_xy:
        err[:2] = vel_sp[:2] - v[:2]
        acc[:2] += g[G_XY_VEL_P] * err[:2] + vel_int[:2] - g[G_XY_VEL_D] * vel_dot[:2]
    if has_z:
        err[2] = vel_sp[2] - v[2]
        acc[2] += g[G_Z_VEL_P] * err[2] + vel_int[2] - g[G_Z_VEL_D] * vel_dot[2]
    thr = _thrust_vector_reference(acc, grav, hover, g)
    thr_max = g[G_THR_MAX]
    # anti-windup: vertical by saturation, horizontal by tracking (Rundqwist)
    if (thr[2] <= g[G_THR_MIN] and err[2] <= 0) or (thr[2] >= thr_max and err[2] >= 0):
        err[2] = 0.0
    if has_xy:
        produced = thr[:2] * grav / hover
        limited = produced if acc[:2] @ acc[:2] > produced @ produced else acc[:2]
        err[:2] -= (2.0 / g[G_XY_VEL_P]) * (acc[:2] - limited)
    if not landed:
        if has_xy:
            vel_int[:2] += err[:2] * g[G_XY_VEL_I] * dt
        if has_z:
            vel_int[2] = np.clip(vel_int[2] + err[2] * g[G_Z_VEL_I] * dt, -grav, grav)
    # yaw setpoint
    if mask & M_YAW:
        c[C_YAW_HOLD] = sv[SV_YAW]
    elif mask & M_YAW_RATE:
        c[C_YAW_HOLD] = (c[C_YAW_HOLD] + sv[SV_YAW_RATE] * dt + np.pi) % (2 * np.pi) - np.pi
    yaw_sp = c[C_YAW_HOLD]
    if mask & M_YAW_RATE:
        yaw_rate_ff = sv[SV_YAW_RATE]
    qd = bodyz_to_attitude_reference(thr, yaw_sp)
    thrust = float(np.linalg.norm(thr))
    c[C_ACC_SP : C_ACC_SP + 3] = acc
    c[C_VEL_SP : C_VEL_SP + 3] = [vel_sp[0] if has_xy else 0.0,
                                  vel_sp[1] if has_xy else 0.0,
                                  vel_sp[2] if has_z else 0.0]
    return qd, thrust, yaw_rate_ff


def _attitude_setpoint_reference(s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt):
    """Reference of :func:`_attitude_setpoint`: ``qd, thrust, yaw_rate_ff``."""
    v = s[3:6]
    yaw_rate_ff = 0.0
    vel_int = c[C_VEL_INT : C_VEL_INT + 3]  # view: updated in place
    vel_dot = c[C_VEL_DOT : C_VEL_DOT + 3]
    qd = sv[SV_QUAT : SV_QUAT + 4] / np.linalg.norm(sv[SV_QUAT : SV_QUAT + 4])
    if mask & M_CLIMB_RATE_THRUST:
        u = sv[SV_THRUST]
        vz_sp = (u - 0.5) * 2.0 * (vup if u >= 0.5 else vdn)
        ez = vz_sp - v[2]
        az = g[G_Z_VEL_P] * ez + vel_int[2] - g[G_Z_VEL_D] * vel_dot[2]
        r33 = max(rotation_matrix(qd)[0][2, 2], np.cos(g[G_TILT_MAX]))
        thrust = float(np.clip((az + grav) * (hover / grav) / r33, g[G_THR_MIN],
                               g[G_THR_MAX]))
        if (thrust <= g[G_THR_MIN] and ez <= 0) or (thrust >= g[G_THR_MAX] and ez >= 0):
            ez = 0.0
        if not landed:
            vel_int[2] = np.clip(vel_int[2] + ez * g[G_Z_VEL_I] * dt, -grav, grav)
        c[C_ACC_SP + 2] = az
        c[C_VEL_SP + 2] = vz_sp
    else:
        thrust = float(np.clip(sv[SV_THRUST], 0.0, 1.0))
    if mask & M_YAW_RATE:
        yaw_rate_ff = sv[SV_YAW_RATE]
    c[C_YAW_HOLD] = float(yaw_from_quat(qd)[0])
    return qd, thrust, yaw_rate_ff


def _rate_control_reference(s, landed, c, g, rate_sp, dt):
    """Reference of :func:`_rate_control`: the normalised torques (3,)."""
    om = s[10:13]
    err = rate_sp - om
    rate_int = c[C_RATE_INT : C_RATE_INT + 3]
    tau = (g[G_RATE_P : G_RATE_P + 3] * err + rate_int
           - g[G_RATE_D : G_RATE_D + 3] * c[C_OMEGA_DOT : C_OMEGA_DOT + 3]
           + g[G_RATE_FF : G_RATE_FF + 3] * rate_sp)
    if not landed:
        sat = c[C_SAT : C_SAT + 6]
        e_i = err.copy()
        e_i[(sat[0::2] > 0) & (e_i > 0)] = 0.0
        e_i[(sat[1::2] > 0) & (e_i < 0)] = 0.0
        i_factor = np.maximum(0.0, 1.0 - (e_i / _I_FACTOR_RATE) ** 2)
        ilim = g[G_RATE_ILIM : G_RATE_ILIM + 3]
        rate_int[:] = np.clip(rate_int + i_factor * g[G_RATE_I : G_RATE_I + 3] * e_i * dt,
                              -ilim, ilim)

    return tau


def _mix_reference(c, thrust, tau, g, ainv, wmin, wmax):
    """Reference of :func:`_mix`: the motor speed commands (4,); sets the saturation
    flags."""
    wrench_t = thrust * g[G_THRUST_MAX_N]
    torque = tau * g[G_TAU_SCALE : G_TAU_SCALE + 3]
    lo2, hi2 = wmin**2, wmax**2
    f_thrust = ainv[:, 0] * wrench_t
    f_rp = ainv[:, 1] * torque[0] + ainv[:, 2] * torque[1]
    f_yaw = ainv[:, 3] * torque[2]
    sat = np.zeros(6)
    span = f_rp.max() - f_rp.min()
    if span > hi2 - lo2:  # roll/pitch alone exceed the range: scale them down
        f_rp = f_rp * ((hi2 - lo2) / span)
        for axis in (0, 1):
            if torque[axis] > 0:
                sat[2 * axis] = 1.0
            elif torque[axis] < 0:
                sat[2 * axis + 1] = 1.0
    f = f_thrust + f_rp
    if f.max() > hi2:  # shift collective to fit (roll/pitch kept)
        f = f + (hi2 - f.max())
    elif f.min() < lo2:
        f = f + (lo2 - f.min())
    room = np.ones(4)
    pos, neg = f_yaw > 0, f_yaw < 0
    room[pos] = (hi2 - f[pos]) / f_yaw[pos]
    room[neg] = (lo2 - f[neg]) / f_yaw[neg]
    k_yaw = max(0.0, min(1.0, room.min()))
    if k_yaw < 1.0:
        if torque[2] > 0:
            sat[4] = 1.0
        elif torque[2] < 0:
            sat[5] = 1.0
    f = f + k_yaw * f_yaw
    c[C_SAT : C_SAT + 6] = sat
    wcmd = np.clip(np.sqrt(np.maximum(f, 0.0)), wmin, wmax)

    return wcmd


def _control_one_reference(s, landed, c, kind, mask, sv, g, ph, ainv, dt):
    """Reference of :func:`_control_vehicle` for one vehicle: returns motor commands (4,) and
    updates the controller memory ``c`` in place."""
    v = s[3:6]
    q = s[IX_QUAT : IX_QUAT + 4]
    om = s[10:13]
    yaw = float(yaw_from_quat(q)[0])
    grav = ph[P_G]
    if c[C_INIT] == 0.0:
        c[C_VEL_PREV : C_VEL_PREV + 3] = v
        c[C_VEL_DOT : C_VEL_DOT + 3] = 0.0
        c[C_OMEGA_PREV : C_OMEGA_PREV + 3] = om
        c[C_OMEGA_DOT : C_OMEGA_DOT + 3] = 0.0
        c[C_YAW_HOLD] = yaw
        c[C_INIT] = 1.0
    for prev, dot, val, fc in ((C_VEL_PREV, C_VEL_DOT, v, g[G_VELD_LP]),
                               (C_OMEGA_PREV, C_OMEGA_DOT, om, g[G_DGYRO_LP])):
        alpha = 1.0 if fc <= 0.0 else dt / (dt + 1.0 / (2.0 * np.pi * fc))
        raw = (val - c[prev : prev + 3]) / dt
        c[dot : dot + 3] += alpha * (raw - c[dot : dot + 3])
        c[prev : prev + 3] = val
    c[C_ACC_SP : C_ACC_SP + 3] = 0.0
    c[C_VEL_SP : C_VEL_SP + 3] = 0.0
    wmin, wmax = ph[P_WMIN], ph[P_WMAX]

    if kind not in (KIND_TRAJECTORY, KIND_ATTITUDE, KIND_RATES):
        c[C_VEL_INT : C_VEL_INT + 3] = 0.0
        c[C_RATE_INT : C_RATE_INT + 3] = 0.0
        c[C_RATE_SP : C_RATE_SP + 3] = 0.0
        c[C_TORQUE_SP : C_TORQUE_SP + 3] = 0.0
        c[C_SAT : C_SAT + 6] = 0.0
        c[C_YAW_HOLD] = yaw
        c[C_Q_SP : C_Q_SP + 4] = q
        if kind == KIND_IDLE:
            thr = g[G_THR_IDLE]
            w = np.clip(np.sqrt(thr * g[G_THRUST_MAX_N] / (4.0 * ph[P_KT])), wmin, wmax)
        else:
            thr, w = 0.0, wmin
        c[C_THRUST_SP] = thr
        return np.full(4, w)

    hover = g[G_THR_HOVER]
    vup = sv[SV_VZ_UP_MAX] if sv[SV_VZ_UP_MAX] > 0.0 else g[G_Z_VEL_UP]
    vdn = sv[SV_VZ_DN_MAX] if sv[SV_VZ_DN_MAX] > 0.0 else g[G_Z_VEL_DN]
    rate_sp = np.zeros(3)
    if kind == KIND_TRAJECTORY:
        qd, thrust, yaw_rate_ff = _trajectory_control_reference(
            s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt
        )
    elif kind == KIND_ATTITUDE:
        qd, thrust, yaw_rate_ff = _attitude_setpoint_reference(
            s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt
        )
    else:
        qd, yaw_rate_ff = q.copy(), 0.0
        rate_sp = sv[SV_RATES : SV_RATES + 3].copy()
        thrust = float(np.clip(sv[SV_THRUST], 0.0, 1.0))
        c[C_YAW_HOLD] = yaw

    lim = g[G_RATE_MAX : G_RATE_MAX + 3]
    if kind == KIND_RATES:
        rate_sp = np.clip(rate_sp, -lim, lim)
    else:
        rate_sp = attitude_control_reference(q, qd, yaw_rate_ff, g)

    tau = _rate_control_reference(s, landed, c, g, rate_sp, dt)
    wcmd = _mix_reference(c, thrust, tau, g, ainv, wmin, wmax)
    c[C_Q_SP : C_Q_SP + 4] = qd
    c[C_THRUST_SP] = thrust
    c[C_RATE_SP : C_RATE_SP + 3] = rate_sp
    c[C_TORQUE_SP : C_TORQUE_SP + 3] = tau
    return wcmd


def control_reference(swarm: Swarm, commands: Setpoints, dt_s: float) -> np.ndarray:
    """Reference controller for every vehicle: (N, 4) motor commands; updates ``swarm.ctrl``."""
    st = swarm.state
    out = np.empty((swarm.n, 4))
    for i in range(swarm.n):
        out[i] = _control_one_reference(
            st.x[i], bool(st.landed[i]), swarm.ctrl[i], int(commands.kind[i]),
            int(commands.mask[i]), commands.values[i], swarm.gains_array[i], swarm.phys[i],
            swarm.alloc_inv[i], dt_s)
    return out


def step_many_reference(swarm: Swarm, commands: Setpoints, dt_s: float, n_steps: int) -> None:
    """Numpy twin of :func:`step_many` (slow; for tests)."""
    st = swarm.state
    for _ in range(n_steps):
        swarm.motor_cmd[:] = control_reference(swarm, commands, dt_s)
        x_new = rk4_step_reference(st.x, swarm.motor_cmd, swarm.phys, swarm.alloc, dt_s)
        x_new, landed = ground_contact_reference(x_new, swarm.phys, swarm.alloc)
        st.x[:] = x_new
        st.landed[:] = landed
    st.t_s += n_steps * dt_s

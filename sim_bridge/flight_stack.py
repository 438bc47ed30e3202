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
scalar code, dynamics RK4 + controllers (:mod:`sim_bridge.flight_control`) + mixer in one call
for any number of steps) and a readable numpy reference (:mod:`sim_bridge.flight_reference`:
``control_reference``, ``step_many_reference``) that the tests compare against it. The array
layouts both use are in :mod:`sim_bridge.flight_layout`.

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
from sim_bridge import flight_control as _control_module
from sim_bridge import flight_layout as _layout_module
from sim_bridge.dynamics import (
    STATE_DIM,
    SwarmState,
    VehicleModel,
    _ground_contact,
    _rk4_vehicle,
    stack_models,
)
from sim_bridge.flight_control import control_vehicle
from sim_bridge.flight_layout import (
    C_ACC_SP,
    C_Q_SP,
    C_RATE_SP,
    C_THRUST_SP,
    C_VEL_SP,
    CTRL_DIM,
    G_ATT_P,
    G_DGYRO_LP,
    G_RATE_D,
    G_RATE_FF,
    G_RATE_I,
    G_RATE_ILIM,
    G_RATE_MAX,
    G_RATE_P,
    G_TAU_SCALE,
    G_THR_HOVER,
    G_THR_IDLE,
    G_THR_MAX,
    G_THR_MIN,
    G_THR_XY_MARG,
    G_THRUST_MAX_N,
    G_TILT_MAX,
    G_VELD_LP,
    G_XY_P,
    G_XY_VEL_D,
    G_XY_VEL_I,
    G_XY_VEL_MAX,
    G_XY_VEL_P,
    G_YAW_WEIGHT,
    G_Z_P,
    G_Z_VEL_D,
    G_Z_VEL_DN,
    G_Z_VEL_I,
    G_Z_VEL_P,
    G_Z_VEL_UP,
    GAINS_DIM,
    KIND_ATTITUDE,
    KIND_IDLE,
    KIND_OFF,
    KIND_RATES,
    KIND_TRAJECTORY,
    M_ACC_XY,
    M_ACC_Z,
    M_CLIMB_RATE_THRUST,
    M_POS_XY,
    M_POS_Z,
    M_VEL_XY,
    M_VEL_Z,
    M_YAW,
    M_YAW_RATE,
    SP_DIM,
    SV_ACC,
    SV_POS,
    SV_QUAT,
    SV_RATES,
    SV_THRUST,
    SV_VEL,
    SV_VXY_MAX,
    SV_VZ_DN_MAX,
    SV_VZ_UP_MAX,
    SV_YAW,
    SV_YAW_RATE,
)
from sim_bridge.flight_layout import C_INIT as C_INIT
from sim_bridge.flight_layout import C_OMEGA_DOT as C_OMEGA_DOT
from sim_bridge.flight_layout import C_OMEGA_PREV as C_OMEGA_PREV
from sim_bridge.flight_layout import C_RATE_INT as C_RATE_INT
from sim_bridge.flight_layout import C_SAT as C_SAT
from sim_bridge.flight_layout import C_TORQUE_SP as C_TORQUE_SP
from sim_bridge.flight_layout import C_VEL_DOT as C_VEL_DOT

# the other layouts, imported from here by the simulator's modules and tests (re-exported)
from sim_bridge.flight_layout import C_VEL_INT as C_VEL_INT
from sim_bridge.flight_layout import C_VEL_PREV as C_VEL_PREV
from sim_bridge.flight_layout import C_YAW_HOLD as C_YAW_HOLD
from sim_bridge.params import SimParams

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


def _dependency_digest() -> str:
    """sha256 of the modules the kernel inlines (dynamics, the controller and the layouts):
    numba's cache only watches the file a cached function is defined in."""
    digest = hashlib.sha256()
    for module in (_dynamics_module, _control_module, _layout_module):
        digest.update(Path(module.__file__).read_bytes())
    return digest.hexdigest()


def _build_step_kernel(deps_digest: str):
    """The compiled swarm step. ``deps_digest`` is a closure variable, so numba hashes it into
    the cache index key: an edit to a module it inlines recompiles the kernel instead of loading
    a stale one."""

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
                control_vehicle(x[i], landed[i], ctrl[i], sp_kind[i], sp_mask[i], sp_val[i],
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

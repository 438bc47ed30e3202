"""From the law's commanded force to the setpoint an autopilot takes (pure; ENU/FLU, SI).

Four setpoint modes, chosen in the scenario (``setpoints.mode``), each realising the same
``f_cmd`` through a different loop of a PX4-style flight stack:

* ``acceleration``: ``a_sp = f_cmd / m - g e3`` (limited), the autopilot's acceleration input;
* ``velocity``: ``v_sp = v + a_sp / K_v``: PX4's velocity loop produces ``a = K_v (v_sp - v)``,
  so with its P gain ``K_v`` (``MPC_XY_VEL_P_ACC``, ``MPC_Z_VEL_P_ACC``) it yields ``a_sp``;
* ``position_velocity`` (default): a one-period look-ahead of the vehicle under ``a_sp``:
  ``p_sp = r + v T + a_sp T^2 / 2``, ``v_sp = v + a_sp T``, with ``a_sp`` as feed-forward, so the
  position loop tracks the commanded motion while a lost companion leaves a position to hold;
* ``attitude_thrust``: the paper's thrust / pitch / roll mapping (``command.force_to_attitude_
  thrust``) as a quaternion and a normalised thrust 0..1.

The result is a :class:`SetpointBatch` of arrays over vehicles; the MAVLink layer converts a row to
NED and encodes it, the batch runner hands it to the simulated flight stack.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.guidance.command import (
    CommandLimits,
    force_to_acceleration_setpoint,
    force_to_attitude_thrust,
    normalized_thrust,
)

SETPOINT_MODES = ("position_velocity", "velocity", "acceleration", "attitude_thrust")


@dataclass(frozen=True)
class SetpointMapping:
    """How ``f_cmd`` becomes a setpoint.

    * ``mode``: one of :data:`SETPOINT_MODES`;
    * ``period_s``: setpoint stream period T (50 Hz default), the look-ahead of
      ``position_velocity``;
    * ``velocity_gain_xy``, ``velocity_gain_z`` (1/s): the autopilot's velocity P gains (PX4
      defaults ``MPC_XY_VEL_P_ACC`` 1.8, ``MPC_Z_VEL_P_ACC`` 4.0) for ``velocity`` mode;
    * ``limits``: tilt, thrust and acceleration limits applied to ``f_cmd`` first.
    """

    mode: str = "position_velocity"
    period_s: float = 0.02
    velocity_gain_xy: float = 1.8
    velocity_gain_z: float = 4.0
    limits: CommandLimits = field(default_factory=CommandLimits)

    def __post_init__(self) -> None:
        if self.mode not in SETPOINT_MODES:
            raise ValueError(f"setpoint mode must be one of {SETPOINT_MODES}, got {self.mode!r}")
        for name in ("period_s", "velocity_gain_xy", "velocity_gain_z"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"SetpointMapping.{name} must be > 0")


@dataclass(frozen=True, eq=False)
class SetpointBatch:
    """Setpoints of N vehicles (ENU, FLU, SI). Fields a mode does not use are NaN.

    ``position_m``, ``velocity_mps``, ``acceleration_mps2`` (N, 3); ``yaw_rad`` (N,) ENU yaw;
    ``quaternion_wxyz`` (N, 4) body (FLU) -> ENU; ``thrust_norm`` (N,) 0..1.
    """

    mode: str
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray
    yaw_rad: np.ndarray
    quaternion_wxyz: np.ndarray
    thrust_norm: np.ndarray

    def __len__(self) -> int:
        return int(self.yaw_rad.shape[0])


def setpoints_from_force(
    f_cmd: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    yaw_rad: np.ndarray | float,
    masses: np.ndarray,
    mapping: SetpointMapping,
    max_thrust_n: float,
    gravity_mps2: float = 9.81,
) -> SetpointBatch:
    """Setpoints (one per vehicle) that realise ``f_cmd`` (N, 3) for vehicles at ``positions``,
    ``velocities`` (N, 3), with the commanded yaw (rad, ENU)."""
    f = np.asarray(f_cmd, dtype=float)
    n = f.shape[0]
    nan3 = np.full((n, 3), np.nan)
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (n,)).copy()
    quat = np.full((n, 4), np.nan)
    thrust = np.full(n, np.nan)
    pos = vel = acc = nan3
    if mapping.mode == "attitude_thrust":
        cmd = force_to_attitude_thrust(f, yaw, masses, mapping.limits, g=gravity_mps2)
        quat = cmd.quaternion
        thrust = normalized_thrust(cmd.thrust_n, max_thrust_n)
    else:
        a_sp = force_to_acceleration_setpoint(f, masses, gravity_mps2, mapping.limits)
        if mapping.mode == "acceleration":
            acc = a_sp
        elif mapping.mode == "velocity":
            gains = np.array([mapping.velocity_gain_xy, mapping.velocity_gain_xy])
            gains = np.append(gains, mapping.velocity_gain_z)
            vel = velocities + a_sp / gains
        else:  # position_velocity
            t = mapping.period_s
            pos = positions + velocities * t + 0.5 * a_sp * t * t
            vel = velocities + a_sp * t
            acc = a_sp
    return SetpointBatch(mapping.mode, pos, vel, acc, yaw, quat, thrust)

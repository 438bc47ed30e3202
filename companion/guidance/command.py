"""Command synthesis: from the paper's force terms to an autopilot setpoint.

The paper (sec. II.C) sums four forces per vehicle, ``f_cmd = f_h + f_s + f_g + f_c`` [N], and
maps ``f_cmd`` to thrust and attitude (sec. II.D). This module builds ``f_s`` and ``f_g``, sums the
terms, and turns ``f_cmd`` into each setpoint a MAVLink autopilot takes: an acceleration, an
attitude + thrust, or a velocity. The live companion picks one (position + velocity setpoints need
no synthesis: they are the references themselves).

Conventions: inertial frame ENU z-up (the paper's), body frame FLU, quaternions scalar first,
body -> inertial (see :mod:`companion.guidance.rotations`). SI units. Arrays are per vehicle:
forces and vectors ``(N, 3)``; masses, yaws and per-vehicle gains ``(N,)`` or scalars. No loops
over vehicles.

Units of the paper's ``u``: the paper sets ``u_i = f_i,cmd`` (a force [N], since
``f_g = [0, 0, m g]``) and writes ``T_i = m_i u_i . z_B``, which would be N kg. The consistent
reading is ``u = f_cmd / m``, the commanded specific force [m/s^2], so ``T = m u . z_B =
f_cmd . z_B`` [N]. The attitude formulas are ratios and do not depend on that choice.

Limit policy (:func:`limit_force`, shared by the acceleration and the attitude modes), "vertical
priority" as in PX4's position controller: (1) the vertical component is clipped to the
vertical-acceleration limits ``m (g - a_down) <= f_z <= m (g + a_up)``, then to the thrust range
``[T_min, T_max]``; (2) the horizontal component is scaled down (direction kept) until the tilt
``atan(|f_xy| / f_z)`` is at most ``max_tilt`` and ``|f| <= T_max``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.guidance.rotations import euler_to_dcm, euler_to_quat, quat_to_dcm, wrap_angle

Array = NDArray[np.float64]

__all__ = [
    "STANDARD_GRAVITY_MPS2",
    "AttitudeThrustCommand",
    "CommandLimits",
    "clip_velocity",
    "commanded_body_z",
    "force_to_acceleration_setpoint",
    "force_to_attitude_thrust",
    "gravity_force",
    "limit_force",
    "normalized_thrust",
    "paper_attitude_angles",
    "paper_thrust",
    "slot_force",
    "total_command",
    "velocity_setpoint",
]

STANDARD_GRAVITY_MPS2 = 9.81


@dataclass(frozen=True)
class CommandLimits:
    """Envelope the synthesised commands respect (same limits for every vehicle).

    Attributes:
        max_tilt_rad: largest angle between body z (thrust) and inertial +z [rad] (0 < . < pi/2).
        max_thrust_n: largest total thrust [N] (``inf``: no limit).
        min_thrust_n: smallest total thrust [N] (>= 0; a small positive value keeps attitude
            authority on real vehicles).
        max_accel_up_mps2: largest upward acceleration [m/s^2] (gravity excluded).
        max_accel_down_mps2: largest downward acceleration [m/s^2] (gravity excluded).
        max_speed_xy_mps: largest horizontal speed of a velocity setpoint [m/s].
        max_climb_mps: largest climb rate of a velocity setpoint [m/s].
        max_descent_mps: largest descent rate of a velocity setpoint [m/s] (positive number).

    Defaults: 35 deg tilt; PX4's MPC_ACC_UP_MAX 4, MPC_ACC_DOWN_MAX 3, MPC_XY_VEL_MAX 12,
    MPC_Z_VEL_MAX_UP 3, MPC_Z_VEL_MAX_DN 1.5.
    """

    max_tilt_rad: float = math.radians(35.0)
    max_thrust_n: float = math.inf
    min_thrust_n: float = 0.0
    max_accel_up_mps2: float = 4.0
    max_accel_down_mps2: float = 3.0
    max_speed_xy_mps: float = 12.0
    max_climb_mps: float = 3.0
    max_descent_mps: float = 1.5

    def __post_init__(self) -> None:
        if not 0.0 < self.max_tilt_rad < math.pi / 2:
            raise ValueError(f"max_tilt_rad must be in (0, pi/2), got {self.max_tilt_rad}")
        if not 0.0 <= self.min_thrust_n < self.max_thrust_n:
            raise ValueError(
                f"need 0 <= min_thrust_n < max_thrust_n, got {self.min_thrust_n}, "
                f"{self.max_thrust_n}"
            )
        for name in (
            "max_accel_up_mps2",
            "max_accel_down_mps2",
            "max_speed_xy_mps",
            "max_climb_mps",
            "max_descent_mps",
        ):
            v = getattr(self, name)
            if not v >= 0.0:
                raise ValueError(f"{name} must be >= 0, got {v}")

    @classmethod
    def from_vehicle(cls, vehicle: Any, **overrides: float) -> CommandLimits:
        """Limits with ``max_thrust_n`` from a vehicle (anything with ``max_thrust_n``, e.g.
        :class:`companion.config.VehicleParams`), other fields default or from ``overrides``."""
        return replace(cls(max_thrust_n=float(vehicle.max_thrust_n)), **overrides)


class AttitudeThrustCommand(NamedTuple):
    """Attitude + thrust command per vehicle (what SET_ATTITUDE_TARGET carries, in ENU/FLU).

    Attributes:
        thrust_n: (N,) total thrust [N].
        roll: (N,) commanded roll phi [rad] (3-2-1, FLU body).
        pitch: (N,) commanded pitch theta [rad] (positive tilts thrust towards body +x).
        yaw: (N,) commanded yaw psi [rad], ENU, wrapped to [-pi, pi).
        quaternion: (N, 4) commanded attitude, scalar first, body (FLU) -> inertial (ENU).
    """

    thrust_n: Array
    roll: Array
    pitch: Array
    yaw: Array
    quaternion: Array


# --------------------------------------------------------------------------------------------
def _vectors(x: ArrayLike, name: str) -> Array:
    a = np.asarray(x, dtype=float)
    if a.ndim != 2 or a.shape[1] != 3:
        raise ValueError(f"{name} must be (N, 3), got {a.shape}")
    if not np.all(np.isfinite(a)):
        # A NaN must never reach a setpoint: fail loudly where it enters.
        raise ValueError(f"{name} has non-finite entries")
    return a


def _per_vehicle(x: ArrayLike, n: int, name: str) -> Array:
    """A scalar, (N,) or (N, 3) parameter as an array broadcastable against (N, 3)."""
    a = np.asarray(x, dtype=float)
    if a.ndim == 0:
        return a.reshape(1, 1)
    if a.shape == (n,):
        return a[:, None]
    if a.shape == (n, 3):
        return a
    raise ValueError(f"{name} must be a scalar, ({n},) or ({n}, 3), got {a.shape}")


def _masses(masses: ArrayLike, n: int) -> Array:
    m = np.asarray(masses, dtype=float)
    if m.shape != (n,):
        m = np.broadcast_to(m, (n,))
    if not (m > 0.0).all():
        raise ValueError("masses must be > 0")
    return m


# --------------------------------------------------------------------------------------------
def slot_force(
    positions: ArrayLike,
    velocities: ArrayLike,
    ref_positions: ArrayLike,
    ref_velocities: ArrayLike,
    ref_accels: ArrayLike,
    masses: ArrayLike,
    kp: ArrayLike,
    kd: ArrayLike,
) -> Array:
    """Slot-tracking force ``f_s = m (a_d + kp (r_d - r) + kd (v_d - v))`` [N], (N, 3).

    The paper leaves ``f_s = f(r, v, r_d, v_d)`` unspecified; this is a PD law with acceleration
    feed-forward. The gains are per unit mass: ``kp`` [1/s^2], ``kd`` [1/s], so the closed loop
    of a point mass is ``e'' + kd e' + kp e = 0`` whatever the mass (critically damped for
    ``kd = 2 sqrt(kp)``). Gains may be scalars, (N,) per vehicle or (N, 3) per axis.
    Note ``f_h`` (velocity tracking of the flow field) is added on top in ``f_cmd``; the ``kd``
    term here pulls the velocity towards ``v_d`` and so opposes the flow deflection.
    """
    r, v = _vectors(positions, "positions"), _vectors(velocities, "velocities")
    rd, vd = _vectors(ref_positions, "ref_positions"), _vectors(ref_velocities, "ref_velocities")
    ad = _vectors(ref_accels, "ref_accels")
    n = r.shape[0]
    m = _masses(masses, n)[:, None]
    return m * (ad + _per_vehicle(kp, n, "kp") * (rd - r) + _per_vehicle(kd, n, "kd") * (vd - v))


def gravity_force(masses: ArrayLike, g: float = STANDARD_GRAVITY_MPS2) -> Array:
    """Gravity compensation ``f_g = [0, 0, m g]`` [N] (ENU, z up), (N, 3) for masses (N,)."""
    m = np.atleast_1d(np.asarray(masses, dtype=float))
    if m.ndim != 1 or np.any(~(m > 0.0)):
        raise ValueError("masses must be a (N,) array of positive values")
    f = np.zeros((m.size, 3))
    f[:, 2] = m * g
    return f


def total_command(
    f_h: ArrayLike | None, f_s: ArrayLike, f_g: ArrayLike, f_c: ArrayLike | None = None
) -> Array:
    """``f_cmd = f_h + f_s + f_g + f_c`` [N], (N, 3) (paper sec. II.C, Algorithm 1).

    ``f_h`` (flow) and ``f_c`` (VRB constraint) may be ``None`` when absent (no obstacle in
    range, single vehicle).
    """
    fs, fg = _vectors(f_s, "f_s"), _vectors(f_g, "f_g")
    if fs.shape != fg.shape:
        raise ValueError(f"f_s {fs.shape} and f_g {fg.shape} differ in shape")
    out = fs + fg
    for name, f in (("f_h", f_h), ("f_c", f_c)):
        if f is not None:
            fa = _vectors(f, name)
            if fa.shape != out.shape:
                raise ValueError(f"{name} {fa.shape} does not match {out.shape}")
            out = out + fa
    return out


def limit_force(
    f_cmd: ArrayLike,
    masses: ArrayLike,
    limits: CommandLimits,
    g: float = STANDARD_GRAVITY_MPS2,
) -> Array:
    """Clip the commanded thrust vector ``f_cmd`` [N] (N, 3) to ``limits``, vertical priority.

    1. ``f_z`` to ``[m (g - a_down), m (g + a_up)]``, then to ``[T_min, T_max]``;
    2. ``f_xy`` scaled (direction kept) to at most ``f_z tan(max_tilt)`` and
       ``sqrt(T_max^2 - f_z^2)``.

    The result has tilt <= max_tilt, ``f_z >= T_min`` and ``|f| <= T_max``. A command asking to
    fall faster than the limits allow ends up at ``f_z = max(T_min, m (g - a_down))``; when that
    is 0 the horizontal part is 0 too (level attitude, zero thrust).
    """
    f = _vectors(f_cmd, "f_cmd")
    n = f.shape[0]
    m = _masses(masses, n)
    # np.minimum/np.maximum: the same as np.clip, without its per-call overhead (hot path)
    fz_lo, fz_hi = m * (g - limits.max_accel_down_mps2), m * (g + limits.max_accel_up_mps2)
    fz = np.minimum(np.maximum(f[:, 2], fz_lo), fz_hi)
    fz = np.minimum(np.maximum(fz, limits.min_thrust_n), limits.max_thrust_n)
    fxy = f[:, :2]
    h = np.hypot(fxy[:, 0], fxy[:, 1])
    with np.errstate(invalid="ignore"):
        margin = np.sqrt(np.maximum(limits.max_thrust_n**2 - fz**2, 0.0))
    h_max = np.minimum(fz * math.tan(limits.max_tilt_rad), margin)
    scale = np.where(h > h_max, h_max / np.where(h > 0.0, h, 1.0), 1.0)
    return np.column_stack([fxy * scale[:, None], fz])


def force_to_acceleration_setpoint(
    f_cmd: ArrayLike,
    masses: ArrayLike,
    g: float = STANDARD_GRAVITY_MPS2,
    limits: CommandLimits | None = None,
) -> Array:
    """Acceleration setpoint [m/s^2] (N, 3), ENU, gravity excluded: ``a_sp = f/m - [0, 0, g]``.

    MAVLink/PX4 acceleration setpoints (SET_POSITION_TARGET_LOCAL_NED with only AX..AZ) exclude
    gravity: a hover is ``a_sp = 0``. ``f`` is ``f_cmd`` after :func:`limit_force`, so
    ``-a_down <= a_z <= a_up`` and ``|a_xy| <= (g + a_z) tan(max_tilt)`` (and the thrust limits
    hold). ``limits=None`` uses :class:`CommandLimits` defaults. Convert to NED at the boundary.
    """
    limits = CommandLimits() if limits is None else limits
    f = limit_force(f_cmd, masses, limits, g)
    m = _masses(masses, f.shape[0])[:, None]
    return f / m - np.array([0.0, 0.0, g])


def paper_attitude_angles(u: ArrayLike, yaw_cmd: ArrayLike) -> tuple[Array, Array]:
    """The paper's roll and pitch commands, literally (sec. II.D), for checking only.

    ``theta = atan((u_x cos psi + u_y sin psi) / u_z)``,
    ``phi = asin((u_x sin psi - u_y cos psi) / |u|)``. ``u`` may be a force or an acceleration
    (ratios). Wrong for ``u_z <= 0`` (atan, not atan2): use :func:`force_to_attitude_thrust`.
    """
    u = _vectors(u, "u")
    psi = np.asarray(yaw_cmd, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    with np.errstate(divide="ignore", invalid="ignore"):
        pitch = np.arctan((u[:, 0] * c + u[:, 1] * s) / u[:, 2])
        roll = np.arcsin((u[:, 0] * s - u[:, 1] * c) / np.linalg.norm(u, axis=1))
    return roll, pitch


def paper_thrust(
    f_cmd: ArrayLike, masses: ArrayLike, roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike
) -> Array:
    """The paper's thrust ``T = m [u_x (...) + u_y (...) + u_z cos(theta) cos(phi)]`` [N], (N,).

    Written term by term as in sec. II.D with ``u = f_cmd / m`` and the vehicle's *current*
    Euler angles; it is ``f_cmd . z_B``, the command projected on the current body z axis.
    """
    f = _vectors(f_cmd, "f_cmd")
    m = _masses(masses, f.shape[0])
    u = f / m[:, None]
    ph, th, ps = (np.asarray(x, dtype=float) for x in (roll, pitch, yaw))
    sph, cph, sth, cth, sps, cps = (
        np.sin(ph),
        np.cos(ph),
        np.sin(th),
        np.cos(th),
        np.sin(ps),
        np.cos(ps),
    )
    return m * (
        u[:, 0] * (sth * cps * cph + sps * sph)
        + u[:, 1] * (sth * sps * cph - cps * sph)
        + u[:, 2] * cth * cph
    )


def force_to_attitude_thrust(
    f_cmd: ArrayLike,
    yaw_cmd: ArrayLike,
    masses: ArrayLike,
    limits: CommandLimits | None = None,
    current_attitude: ArrayLike | None = None,
    g: float = STANDARD_GRAVITY_MPS2,
) -> AttitudeThrustCommand:
    """Thrust and attitude that realise ``f_cmd`` [N] (N, 3) with the commanded yaw [rad].

    ``f_cmd`` is first limited (:func:`limit_force`). The commanded attitude aligns body z with
    the limited force: the paper's formulas with ``atan2`` (valid for every direction), in the
    frame yawed by ``psi`` (``u'_x = u_x cos psi + u_y sin psi``,
    ``u'_y = -u_x sin psi + u_y cos psi``)::

        theta = atan2(u'_x, u_z)             (paper: atan(u'_x / u_z))
        phi   = atan2(-u'_y, hypot(u'_x, u_z)) (paper: asin(-u'_y / |u|), the same angle)

    so ``R_z(psi) R_y(theta) R_x(phi) e_3 = f / |f|`` exactly and the yaw is ``psi``. With a FLU
    body and ENU frame, a +x force at yaw 0 gives a *positive* pitch (body z tilts to +x).

    Thrust: without ``current_attitude`` it is ``|f|`` (the thrust once the commanded attitude is
    reached, i.e. the paper's ``T = m u . z_B`` evaluated on the commanded attitude). With
    ``current_attitude`` (N, 4) it is the paper's ``T = f . z_B`` on the *current* body z axis
    (the vertical component is not over-produced while the vehicle is still rotating), clipped
    to ``[T_min, T_max]``. Use :func:`normalized_thrust` for MAVLink's 0..1 thrust.
    """
    limits = CommandLimits() if limits is None else limits
    f = limit_force(f_cmd, masses, limits, g)
    n = f.shape[0]
    psi = np.broadcast_to(np.asarray(yaw_cmd, dtype=float), (n,))
    c, s = np.cos(psi), np.sin(psi)
    ux = f[:, 0] * c + f[:, 1] * s
    uy = -f[:, 0] * s + f[:, 1] * c
    pitch = np.arctan2(ux, f[:, 2])
    roll = np.arctan2(-uy, np.hypot(ux, f[:, 2]))
    yaw = wrap_angle(psi)
    quat = euler_to_quat(np.stack([roll, pitch, yaw], axis=-1))
    if current_attitude is None:
        thrust = np.linalg.norm(f, axis=1)
    else:
        q = np.asarray(current_attitude, dtype=float)
        if q.shape != (n, 4):
            raise ValueError(f"current_attitude must be ({n}, 4), got {q.shape}")
        z_body = quat_to_dcm(q)[:, :, 2]
        thrust = np.einsum("ij,ij->i", f, z_body)
    thrust = np.clip(thrust, limits.min_thrust_n, limits.max_thrust_n)
    return AttitudeThrustCommand(thrust, roll, pitch, yaw, quat)


def commanded_body_z(cmd: AttitudeThrustCommand) -> Array:
    """Body z axis (N, 3), inertial, of a command's roll, pitch, yaw (for checks)."""
    return euler_to_dcm(np.stack([cmd.roll, cmd.pitch, cmd.yaw], axis=-1))[:, :, 2]


def normalized_thrust(thrust_n: ArrayLike, max_thrust_n: float) -> Array:
    """Thrust [N] as MAVLink SET_ATTITUDE_TARGET's normalised thrust 0..1 (linear in force).

    ``max_thrust_n`` is the vehicle's full thrust (e.g. ``VehicleParams.max_thrust_n``). PX4
    maps the 0..1 value to motor commands through its thrust curve (``THR_MDL_FAC``); the link
    adapter must use the same model as the vehicle.
    """
    if not max_thrust_n > 0.0 or not math.isfinite(max_thrust_n):
        raise ValueError(f"max_thrust_n must be finite and > 0, got {max_thrust_n}")
    return np.clip(np.asarray(thrust_n, dtype=float) / max_thrust_n, 0.0, 1.0)


def clip_velocity(v: ArrayLike, limits: CommandLimits) -> Array:
    """Velocity (N, 3) [m/s] clipped: horizontal norm scaled to ``max_speed_xy`` (direction
    kept), vertical clipped to ``[-max_descent, max_climb]``."""
    v = _vectors(v, "v")
    h = np.hypot(v[:, 0], v[:, 1])
    scale = np.where(
        h > limits.max_speed_xy_mps, limits.max_speed_xy_mps / np.maximum(h, 1e-300), 1
    )
    vz = np.clip(v[:, 2], -limits.max_descent_mps, limits.max_climb_mps)
    return np.column_stack([v[:, :2] * scale[:, None], vz])


def velocity_setpoint(
    positions: ArrayLike,
    ref_positions: ArrayLike,
    ref_velocities: ArrayLike,
    kp_v: ArrayLike,
    limits: CommandLimits | None = None,
    flow_velocities: ArrayLike | None = None,
    freestream_velocities: ArrayLike | None = None,
) -> Array:
    """Velocity setpoint [m/s] (N, 3), ENU, for the mode where the companion sends velocities.

    ``v_sp = v_d + kp_v (r_d - r) + (v_h - v_inf)``, then :func:`clip_velocity`.

    - ``v_d + kp_v (r_d - r)``: slot tracking, ``kp_v`` [1/s] (scalar, (N,) or (N, 3)); the
      autopilot's velocity loop closes the rest.
    - ``v_h - v_inf``: the deflection of the flow field, the flow velocity ``v_h`` minus the
      freestream ``v_inf`` it was computed from (default: ``ref_velocities``, the
      reference freestream). Zero where no obstacle acts (then pass ``v_h = v_inf`` or None).

    Near an obstacle ``v_sp = v_h + kp_v (r_d - r)``: the position term can pull a vehicle back
    towards its (blocked) slot; callers may lower ``kp_v`` for vehicles that are avoiding.
    ``limits=None`` uses :class:`CommandLimits` defaults.
    """
    limits = CommandLimits() if limits is None else limits
    r, rd = _vectors(positions, "positions"), _vectors(ref_positions, "ref_positions")
    vd = _vectors(ref_velocities, "ref_velocities")
    v = vd + _per_vehicle(kp_v, r.shape[0], "kp_v") * (rd - r)
    if flow_velocities is not None:
        vh = _vectors(flow_velocities, "flow_velocities")
        vinf = (
            vd if freestream_velocities is None else _vectors(freestream_velocities, "freestream")
        )
        v = v + (vh - vinf)
    return clip_velocity(v, limits)

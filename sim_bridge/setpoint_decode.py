"""Setpoint conversion (pure): SET_POSITION_TARGET_LOCAL_NED and SET_ATTITUDE_TARGET, with their
frames and type masks as PX4 and ArduCopter read them, to the flight stack's ENU setpoints."""

from __future__ import annotations

import math
import os
from collections.abc import Sequence

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # for any mavutil import after us: MAVLink 2 framing

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (after MAVLINK20)

from companion import frames  # noqa: E402
from companion.mavconst import (  # noqa: E402
    ATM_ATTITUDE,
    ATM_PITCH_RATE,
    ATM_ROLL_RATE,
    ATM_THROTTLE,
    ATM_THRUST_BODY,
    ATM_YAW_RATE,
    TM_AX,
    TM_AY,
    TM_AZ,
    TM_FORCE,
    TM_VX,
    TM_VY,
    TM_VZ,
    TM_X,
    TM_Y,
    TM_YAW,
    TM_YAW_RATE,
    TM_Z,
)
from sim_bridge.flight_stack import (  # noqa: E402
    KIND_TRAJECTORY,
    M_ACC_XY,
    M_ACC_Z,
    M_POS_XY,
    M_POS_Z,
    M_VEL_XY,
    M_VEL_Z,
    M_YAW,
    M_YAW_RATE,
    SP_DIM,
    SV_ACC,
    SV_POS,
    SV_VEL,
    SV_YAW,
    SV_YAW_RATE,
    ControllerSetpoint,
)

MAV = mavlink2

FRAME_LOCAL_NED = 1
FRAME_LOCAL_OFFSET_NED = 7
FRAME_BODY_NED = 8
FRAME_BODY_OFFSET_NED = 9

# ==========================================================================================
# Setpoint conversion (pure): SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET -> ENU
# ==========================================================================================
def _rot(q: np.ndarray) -> np.ndarray:
    w, x, y, z = (float(c) for c in q)
    return np.array(
        [
            [w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z],
        ]
    )


def _yaw_of(q: np.ndarray) -> float:
    w, x, y, z = (float(c) for c in q)
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _frame_supported(frame: int, px4: bool) -> bool:
    """PX4 reads LOCAL_NED and BODY_NED; ArduPilot also the two offset frames."""
    if px4:
        return frame in (FRAME_LOCAL_NED, FRAME_BODY_NED)
    return frame in (
        FRAME_LOCAL_NED,
        FRAME_LOCAL_OFFSET_NED,
        FRAME_BODY_NED,
        FRAME_BODY_OFFSET_NED,
    )


def _axes_used(m: int, px4: bool, body: bool) -> tuple[list[bool], list[bool], list[bool]]:
    """Per axis (x, y, z): whether the type mask ``m`` uses position, velocity and acceleration,
    as the flavour reads it (PX4 body frame: no position, velocity and acceleration whole or not at
    all; ArduPilot: each of the three whole or not at all)."""
    use_p = [not m & TM_X, not m & TM_Y, not m & TM_Z]
    use_v = [not m & TM_VX, not m & TM_VY, not m & TM_VZ]
    use_a = [not m & TM_AX, not m & TM_AY, not m & TM_AZ]
    if px4:
        if body:
            return [False] * 3, [all(use_v)] * 3, [all(use_a)] * 3
        return use_p, use_v, use_a
    return [all(use_p)] * 3, [all(use_v)] * 3, [all(use_a)] * 3


def _px4_body_to_ned(
    quat_enu_flu: np.ndarray,
    use_v: list[bool],
    use_a: list[bool],
    v_ned: np.ndarray,
    a_ned: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """PX4's BODY_NED: velocity and acceleration (FRD) rotated to NED by the full attitude."""
    r_ned_frd = frames.M_ENU_NED @ _rot(quat_enu_flu) @ frames.F_FRD_FLU
    return r_ned_frd @ np.where(use_v, v_ned, 0.0), r_ned_frd @ np.where(use_a, a_ned, 0.0)


def _ardupilot_to_local_ned(
    frame: int,
    body: bool,
    yaw_enu_now: float,
    p_ned: np.ndarray,
    v_ned: np.ndarray,
    a_ned: np.ndarray,
    position_enu: np.ndarray,
    origin_enu: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ArduPilot's frames to LOCAL_NED: body frames rotated by the current yaw only, offset frames
    shifted by the current position."""
    if body:  # rotate by yaw only (ArduPilot rotate_body_frame_to_NE)
        psi = float(frames.yaw_enu_to_ned(yaw_enu_now))
        c, s = math.cos(psi), math.sin(psi)
        rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        p_ned, v_ned, a_ned = rz @ p_ned, rz @ v_ned, rz @ a_ned
    if frame != FRAME_LOCAL_NED:  # offsets from the current position
        p_ned = p_ned + frames.enu_to_ned(position_enu - origin_enu)
    return p_ned, v_ned, a_ned


def _mask_problem(m: int, use_p: list[bool], use_v: list[bool], use_a: list[bool]) -> str:
    """Why the used fields make no setpoint the simulator can fly ("" when they do)."""
    if not (any(use_p) or any(use_v) or any(use_a)):
        return "no_setpoint"
    if any(use_a) and m & TM_FORCE:
        return "force_not_supported"
    if use_p[0] != use_p[1] or use_v[0] != use_v[1] or use_a[0] != use_a[1]:
        return "unsupported_type_mask"
    return ""


def _trajectory_values(
    use_p: list[bool],
    use_v: list[bool],
    use_a: list[bool],
    p_ned: np.ndarray,
    v_ned: np.ndarray,
    a_ned: np.ndarray,
    origin_enu: np.ndarray,
) -> tuple[int, np.ndarray]:
    """``(mask, values)`` of the used position, velocity and acceleration, in ENU (position from
    the vehicle's local origin ``origin_enu``); the other values NaN."""
    mask = 0
    v = np.full(SP_DIM, np.nan)
    # NED (x north, y east, z down) -> ENU (east, north, up), component-wise
    if use_p[0]:
        mask |= M_POS_XY
        v[SV_POS] = origin_enu[0] + p_ned[1]
        v[SV_POS + 1] = origin_enu[1] + p_ned[0]
    if use_p[2]:
        mask |= M_POS_Z
        v[SV_POS + 2] = origin_enu[2] - p_ned[2]
    if use_v[0]:
        mask |= M_VEL_XY
        v[SV_VEL], v[SV_VEL + 1] = v_ned[1], v_ned[0]
    if use_v[2]:
        mask |= M_VEL_Z
        v[SV_VEL + 2] = -v_ned[2]
    if use_a[0]:
        mask |= M_ACC_XY
        v[SV_ACC], v[SV_ACC + 1] = a_ned[1], a_ned[0]
    if use_a[2]:
        mask |= M_ACC_Z
        v[SV_ACC + 2] = -a_ned[2]
    return mask, v


def _yaw_values(
    m: int, yaw: float, yaw_rate: float, relative_to_enu: float | None, v: np.ndarray
) -> int:
    """Write the used yaw (NED, rad) and yaw rate (rad/s) into ``v`` as ENU; their mask bits.
    ``relative_to_enu``: the current ENU yaw that a relative yaw is from (None: yaw absolute)."""
    mask = 0
    if not m & TM_YAW:
        mask |= M_YAW
        y = float(yaw)
        if relative_to_enu is not None:  # ArduPilot: relative in body frames
            y += float(frames.yaw_enu_to_ned(relative_to_enu))
        v[SV_YAW] = float(frames.yaw_ned_to_enu(y)) if math.isfinite(y) else y
    if not m & TM_YAW_RATE:
        mask |= M_YAW_RATE
        v[SV_YAW_RATE] = -float(yaw_rate)
    return mask


def position_target_to_setpoint(
    frame: int,
    type_mask: int,
    pos: Sequence[float],
    vel: Sequence[float],
    acc: Sequence[float],
    yaw: float,
    yaw_rate: float,
    *,
    flavour: str,
    origin_enu: np.ndarray,
    position_enu: np.ndarray,
    quat_enu_flu: np.ndarray,
) -> tuple[ControllerSetpoint | None, str]:
    """SET_POSITION_TARGET_LOCAL_NED -> an ENU :class:`ControllerSetpoint`, or ``(None,
    reason)``.

    ``pos``/``vel``/``acc``: the message's NED fields; ``origin_enu``: the vehicle's local
    origin; ``position_enu``, ``quat_enu_flu``: its current pose (for body and offset frames).

    PX4 (``MavlinkReceiver::handle_message_set_position_target_local_ned``): frames LOCAL_NED
    and BODY_NED only (``unsupported_frame`` otherwise). BODY_NED ignores position and rotates
    velocity and acceleration by the full attitude; a velocity (acceleration) with any axis
    ignored is ignored whole there. Per-axis use otherwise; the simulator's controller groups
    x with y, so a mask that uses x but not y (or the reverse) is ``unsupported_type_mask``.
    FORCE with acceleration: ``force_not_supported``. Nothing used: ``no_setpoint``.

    ArduPilot (Copter ``handle_set_position_target_local_ned``): frames 1, 7, 8, 9; offset
    frames add the current position, body frames rotate position offsets, velocity and
    acceleration by the current yaw and make yaw relative; each of position/velocity/
    acceleration is used whole or not at all; position + acceleration without velocity is
    ``unsupported_type_mask``.
    """
    m = int(type_mask)
    px4 = flavour == "px4"
    if not _frame_supported(frame, px4):
        return None, "unsupported_frame"
    body = frame in (FRAME_BODY_NED, FRAME_BODY_OFFSET_NED)
    use_p, use_v, use_a = _axes_used(m, px4, body)
    p_ned, v_ned, a_ned = (np.array(x, dtype=float) for x in (pos, vel, acc))
    yaw_enu_now = _yaw_of(quat_enu_flu)
    if px4 and body:
        v_ned, a_ned = _px4_body_to_ned(quat_enu_flu, use_v, use_a, v_ned, a_ned)
    elif not px4:
        if use_p[0] and use_a[0] and not use_v[0]:
            return None, "unsupported_type_mask"
        p_ned, v_ned, a_ned = _ardupilot_to_local_ned(
            frame, body, yaw_enu_now, p_ned, v_ned, a_ned, position_enu, origin_enu
        )
    problem = _mask_problem(m, use_p, use_v, use_a)
    if problem:
        return None, problem
    mask, v = _trajectory_values(use_p, use_v, use_a, p_ned, v_ned, a_ned, origin_enu)
    mask |= _yaw_values(m, yaw, yaw_rate, None if px4 or not body else yaw_enu_now, v)
    return ControllerSetpoint(KIND_TRAJECTORY, mask, v), ""


def attitude_target_to_setpoint(
    type_mask: int,
    q_ned_frd: Sequence[float],
    body_rates_frd: Sequence[float],
    thrust: float,
    *,
    flavour: str,
    thrust_is_thrust: bool = False,
) -> tuple[ControllerSetpoint | None, str]:
    """SET_ATTITUDE_TARGET -> an ENU/FLU :class:`ControllerSetpoint`, or ``(None, reason)``.

    PX4 (``handle_message_set_attitude_target``): attitude when bit 128 is clear (the body yaw
    rate, unless ignored, is the heading-rate feed-forward), else body rates when roll and pitch
    rates are given (an ignored yaw rate is 0); thrust is collective 0..1 (``thrust_body z =
    -thrust``); THROTTLE ignored leaves PX4's thrust at 0, which is what the simulator flies.
    THRUST_BODY (bit 32) needs the ``thrust_body`` extension this dialect lacks:
    ``thrust_body_not_supported``. Neither attitude nor rates: ``no_setpoint``.

    ArduPilot (Copter ``handle_message_set_attitude_target``): thrust is read as climb rate
    (0.5 = hold, 1 = climb at ``WPNAV_SPEED_UP``, 0 = descend at ``WPNAV_SPEED_DN``, linear
    between), unless ``GUID_OPTIONS`` bit 3 (``thrust_is_thrust``) is set: then it is
    collective thrust 0..1 as in PX4; throttle ignored, or body rates only:
    ``unsupported_type_mask`` (ArduCopter drops to a position hold; the simulator keeps the
    last good setpoint).
    """
    m = int(type_mask)
    px4 = flavour == "px4"
    if m & ATM_THRUST_BODY:
        return None, "thrust_body_not_supported"
    thr = 0.0 if (m & ATM_THROTTLE) else float(thrust)
    if not m & ATM_ATTITUDE:
        if not px4 and m & ATM_THROTTLE:
            return None, "unsupported_type_mask"
        q_enu = frames.quat_ned_frd_to_enu_flu(np.asarray(q_ned_frd, dtype=float))
        yaw_rate = None
        if px4 and not m & ATM_YAW_RATE:
            yaw_rate = -float(body_rates_frd[2])
        sp = ControllerSetpoint.attitude(
            q_enu, thr, yaw_rate_radps=yaw_rate, climb_rate_thrust=not (px4 or thrust_is_thrust)
        )
        return sp, ""
    if not (m & ATM_ROLL_RATE) and not (m & ATM_PITCH_RATE):
        if not px4:
            return None, "unsupported_type_mask"
        rates = np.array(body_rates_frd, dtype=float)
        if m & ATM_YAW_RATE:
            rates[2] = 0.0
        return ControllerSetpoint.body_rates(frames.rates_frd_to_flu(rates), thr), ""
    return None, "no_setpoint"


def setpoint_reject_reason(commander_reason: str) -> str:
    """Counter key for a :meth:`Commander.on_setpoint` rejection text."""
    r = commander_reason
    if "not finite" in r:
        return "setpoint_not_finite"
    if "out of range" in r or "outside" in r:
        return "setpoint_out_of_range"
    if "quaternion" in r:
        return "setpoint_bad_quaternion"
    if "ignored" in r:
        return "setpoint_ignored_mode"
    if r.startswith("no "):
        return "setpoint_incomplete"
    return "setpoint_rejected"

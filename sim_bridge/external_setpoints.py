"""Setpoints from outside (SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET, already in
ENU): the ranges they must respect, and how the :class:`~sim_bridge.commander.Commander` checks
and keeps them."""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.commander_types import Mode, SetpointResult
from sim_bridge.flight_stack import (
    KIND_ATTITUDE,
    KIND_RATES,
    KIND_TRAJECTORY,
    M_ACC_XY,
    M_ACC_Z,
    M_POS_XY,
    M_POS_Z,
    M_VEL_XY,
    M_VEL_Z,
    M_YAW,
    M_YAW_RATE,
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
    ControllerSetpoint,
)

#: Ranges an external setpoint must respect (else it is rejected and the last good one kept).
SETPOINT_LIMITS = {
    "position_m": 1.0e5,  # |each component|
    "velocity_mps": 50.0,  # |vector|
    "acceleration_mps2": 50.0,  # |vector|
    "yaw_rate_radps": 10.0,
    "body_rate_radps": 20.0,  # |each component|
    "quat_norm_tol": 0.1,  # | |q| - 1 |
}


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class ExternalSetpoints:
    """Checks and stores the external setpoints of :class:`~sim_bridge.commander.Commander`
    (a mixin).

    Reads the Commander's ``_px4``, ``_mode`` and ``_landed``; writes ``_sp`` and ``_sp_t`` (the
    newest accepted setpoint and its time), ``_guided_hold``, ``_ap_takeoff_active`` and the
    counters ``rejected_setpoints``, ``ignored_setpoints`` and ``last_reject_reason``.
    """

    @staticmethod
    def validate_setpoint(sp: ControllerSetpoint) -> str:
        """Empty string if ``sp`` is usable, else the reason it is not."""
        v = np.asarray(sp.values, dtype=float)
        m = int(sp.mask)
        lim = SETPOINT_LIMITS

        def finite(idx: slice | int, what: str) -> str:
            return "" if np.all(np.isfinite(v[idx])) else f"{what} not finite"

        if sp.kind == KIND_TRAJECTORY:
            if not m & (M_POS_XY | M_VEL_XY | M_ACC_XY):
                return "no horizontal position, velocity or acceleration"
            if not m & (M_POS_Z | M_VEL_Z | M_ACC_Z):
                return "no vertical position, velocity or acceleration"
            checks = ((M_POS_XY, slice(SV_POS, SV_POS + 2), "position"),
                      (M_POS_Z, SV_POS + 2, "position z"),
                      (M_VEL_XY, slice(SV_VEL, SV_VEL + 2), "velocity"),
                      (M_VEL_Z, SV_VEL + 2, "velocity z"),
                      (M_ACC_XY, slice(SV_ACC, SV_ACC + 2), "acceleration"),
                      (M_ACC_Z, SV_ACC + 2, "acceleration z"),
                      (M_YAW, SV_YAW, "yaw"), (M_YAW_RATE, SV_YAW_RATE, "yaw rate"))
            for bit, idx, what in checks:
                if m & bit and (r := finite(idx, what)):
                    return r
            pos = np.where([m & M_POS_XY, m & M_POS_XY, m & M_POS_Z], v[SV_POS:SV_POS + 3], 0.0)
            if np.any(np.abs(pos) > lim["position_m"]):
                return "position out of range"
            vel = np.where([m & M_VEL_XY, m & M_VEL_XY, m & M_VEL_Z], v[SV_VEL:SV_VEL + 3], 0.0)
            if np.linalg.norm(vel) > lim["velocity_mps"]:
                return "velocity out of range"
            acc = np.where([m & M_ACC_XY, m & M_ACC_XY, m & M_ACC_Z], v[SV_ACC:SV_ACC + 3], 0.0)
            if np.linalg.norm(acc) > lim["acceleration_mps2"]:
                return "acceleration out of range"
        elif sp.kind == KIND_ATTITUDE:
            if r := finite(slice(SV_QUAT, SV_QUAT + 4), "quaternion"):
                return r
            if abs(np.linalg.norm(v[SV_QUAT:SV_QUAT + 4]) - 1.0) > lim["quat_norm_tol"]:
                return "quaternion not unit length"
            if m & M_YAW_RATE and (r := finite(SV_YAW_RATE, "yaw rate")):
                return r
        elif sp.kind == KIND_RATES:
            if r := finite(slice(SV_RATES, SV_RATES + 3), "body rates"):
                return r
            if np.any(np.abs(v[SV_RATES:SV_RATES + 3]) > lim["body_rate_radps"]):
                return "body rates out of range"
        else:
            return f"setpoint kind {sp.kind} cannot be commanded"
        if sp.kind in (KIND_ATTITUDE, KIND_RATES):
            if r := finite(SV_THRUST, "thrust"):
                return r
            if not 0.0 <= v[SV_THRUST] <= 1.0:
                return "thrust outside 0..1"
        if m & M_YAW_RATE and abs(v[SV_YAW_RATE]) > lim["yaw_rate_radps"]:
            return "yaw rate out of range"
        return ""

    def on_setpoint(self, t_s: float, setpoint: ControllerSetpoint) -> SetpointResult:
        """An external setpoint (SET_POSITION_TARGET_LOCAL_NED / SET_ATTITUDE_TARGET, already
        in ENU). Invalid ones are counted and dropped (the last good one stays and its age
        is not refreshed). PX4 records setpoints in every mode (they are the offboard proof of
        life); ArduPilot uses them only in GUIDED."""
        reason = self.validate_setpoint(setpoint)
        if reason:
            self.rejected_setpoints += 1
            self.last_reject_reason = reason
            return SetpointResult(False, reason)
        if not self._px4 and self._mode != Mode.GUIDED:
            self.ignored_setpoints += 1
            return SetpointResult(False, "ignored: not in GUIDED")
        v = np.array(setpoint.values, dtype=float)
        v[[SV_VXY_MAX, SV_VZ_UP_MAX, SV_VZ_DN_MAX]] = np.nan  # commander-only fields
        if setpoint.kind == KIND_ATTITUDE:
            v[SV_QUAT:SV_QUAT + 4] /= np.linalg.norm(v[SV_QUAT:SV_QUAT + 4])
        if setpoint.mask & M_YAW:
            v[SV_YAW] = _wrap_pi(v[SV_YAW])
        self._sp = ControllerSetpoint(int(setpoint.kind), int(setpoint.mask), v)
        self._sp_t = t_s
        if not self._px4:
            self._guided_hold = None
            if not self._landed:  # a new target in the air replaces the takeoff
                self._ap_takeoff_active = False
        return SetpointResult(True)

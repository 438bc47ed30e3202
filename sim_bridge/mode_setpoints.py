"""The kernel setpoint each mode of the :class:`~sim_bridge.commander.Commander` flies: Hold,
Takeoff, Land, Descend, Return, GUIDED and OFFBOARD (the external setpoint itself)."""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.commander_types import Mode
from sim_bridge.dynamics import VehicleStateView
from sim_bridge.flight_stack import (
    KIND_TRAJECTORY,
    M_ACC_XY,
    M_ACC_Z,
    M_POS_XY,
    M_POS_Z,
    M_VEL_XY,
    M_VEL_Z,
    M_YAW,
    SV_ACC,
    SV_POS,
    SV_VEL,
    ControllerSetpoint,
)


class ModeSetpoints:
    """Setpoint generation of :class:`~sim_bridge.commander.Commander` (a mixin):
    ``_setpoint`` returns what the current mode flies.

    Uses the Commander's ``params``, ``_px4``, ``_now``, ``_mode``, ``_landed``, ``_home``,
    ``position_valid`` and ``_start_px4_takeoff``; the mode targets ``_hold_pos``,
    ``_hold_yaw``, ``_takeoff_target``, ``_takeoff_yaw``, ``_ap_takeoff_active``, ``_land_xy``,
    ``_land_yaw``, ``_land_z``, ``_land_pause_until``, ``_rtl_phase``, ``_rtl_alt`` and
    ``_rtl_climb_xy``; the external setpoint ``_sp`` and its time ``_sp_t``. Writes ``_sp`` (a
    GUIDED setpoint that timed out is dropped) and ``_guided_hold``.
    """

    def _descent_speed(self, height_m: float) -> float:
        p = self.params
        if self._px4:
            slow = float(p["MPC_LAND_SPEED"])
            fast = max(float(p["MPC_Z_V_AUTO_DN"]), slow)
            alt1, alt2 = float(p["MPC_LAND_ALT1"]), float(p["MPC_LAND_ALT2"])
            if height_m <= alt2:
                return slow
            if height_m >= alt1 or alt1 <= alt2:
                return fast
            return slow + (fast - slow) * (height_m - alt2) / (alt1 - alt2)
        if height_m > float(p["LAND_ALT_LOW"]) / 100.0:
            return float(p["WPNAV_SPEED_DN"]) / 100.0
        return float(p["LAND_SPEED"]) / 100.0

    def _land_setpoint(self, vehicle: VehicleStateView) -> ControllerSetpoint:
        paused = self._now < self._land_pause_until  # ArduCopter: LAND after a failsafe waits
        if not self.position_valid:
            return self._descend_setpoint(vehicle, hold=paused)
        if paused:
            return self._hold_setpoint(np.array([*self._land_xy, self._land_z]), self._land_yaw)
        speed = self._descent_speed(vehicle.position_enu_m[2])
        return ControllerSetpoint.trajectory(
            position_enu_m=[self._land_xy[0], self._land_xy[1], np.nan],
            velocity_enu_mps=[np.nan, np.nan, -speed], yaw_rad=self._land_yaw,
            mask=M_POS_XY | M_VEL_Z | M_YAW,
        ).with_limits(vz_dn_max_mps=speed)

    def _descend_setpoint(self, vehicle: VehicleStateView,
                          hold: bool = False) -> ControllerSetpoint:
        """Blind descent: level at the held heading, no horizontal control, down at
        ``MPC_LAND_SPEED`` (PX4 Descend) or ArduCopter's landing speeds (thrust as climb rate:
        0 with the descent limit = that speed down; ``hold``: 0.5, no climb)."""
        half = 0.5 * self._land_yaw
        q_level = [math.cos(half), 0.0, 0.0, math.sin(half)]
        if hold:
            return ControllerSetpoint.attitude(q_level, 0.5, climb_rate_thrust=True)
        if self._px4:
            speed = float(self.params["MPC_LAND_SPEED"])
        else:
            speed = self._descent_speed(vehicle.position_enu_m[2])
        return ControllerSetpoint.attitude(q_level, 0.0, climb_rate_thrust=True).with_limits(
            vz_dn_max_mps=speed)

    def _hold_setpoint(self, pos: np.ndarray, yaw: float) -> ControllerSetpoint:
        return ControllerSetpoint.trajectory(position_enu_m=pos, yaw_rad=yaw)

    def _climb_speed(self) -> float:
        if self._px4:
            return float(self.params["MPC_TKO_SPEED"])
        return float(self.params["WPNAV_SPEED_UP"]) / 100.0

    def _offboard_wants_takeoff(self, sp: ControllerSetpoint, vehicle: VehicleStateView) -> bool:
        if sp.kind != KIND_TRAJECTORY:
            return True
        v = sp.values
        z = vehicle.position_enu_m[2]
        return bool((sp.mask & M_POS_Z and v[SV_POS + 2] > z)
                    or (sp.mask & M_VEL_Z and v[SV_VEL + 2] > 0.0)
                    or (sp.mask & M_ACC_Z and v[SV_ACC + 2] > 0.0))

    def _setpoint(self, t_s: float, vehicle: VehicleStateView) -> ControllerSetpoint:
        mode = self._mode
        on_ground = self._landed
        if mode == Mode.TAKEOFF:
            if self._takeoff_target is None:
                self._start_px4_takeoff(vehicle)
            if self._mode == Mode.TAKEOFF and self._takeoff_target is not None:
                return self._hold_setpoint(self._takeoff_target, self._takeoff_yaw).with_limits(
                    vz_up_max_mps=self._climb_speed())
            mode = self._mode
        if self._ap_takeoff_active and self._takeoff_target is not None:
            return self._hold_setpoint(self._takeoff_target, self._takeoff_yaw).with_limits(
                vz_up_max_mps=self._climb_speed())
        if mode == Mode.OFFBOARD and self._sp is not None:
            if on_ground and not self._offboard_wants_takeoff(self._sp, vehicle):
                return ControllerSetpoint.idle()
            return self._sp
        if on_ground:
            return ControllerSetpoint.idle()
        if mode == Mode.HOLD:
            return self._hold_setpoint(self._hold_pos, self._hold_yaw)
        if mode == Mode.LAND:
            return self._land_setpoint(vehicle)
        if mode == Mode.DESCEND:
            return self._descend_setpoint(vehicle)
        if mode == Mode.RTL:
            return self._rtl_setpoint(vehicle)
        if mode == Mode.GUIDED:
            return self._guided_setpoint(t_s, vehicle)
        # OFFBOARD without any setpoint (only possible right after a forced arm) or STABILIZE
        pos = self._stopping_point(vehicle)
        return self._hold_setpoint(pos, vehicle.yaw_rad)

    def _rtl_setpoint(self, vehicle: VehicleStateView) -> ControllerSetpoint:
        home = self._home if self._home is not None else vehicle.position_enu_m
        if self._rtl_phase == "climb":
            tgt = np.array([self._rtl_climb_xy[0], self._rtl_climb_xy[1], self._rtl_alt])
            up = (float(self.params["MPC_Z_V_AUTO_UP"]) if self._px4
                  else float(self.params["WPNAV_SPEED_UP"]) / 100.0)
            return self._hold_setpoint(tgt, self._hold_yaw).with_limits(vz_up_max_mps=up)
        if self._rtl_phase == "return":
            tgt = np.array([home[0], home[1], self._rtl_alt])
            cruise = (float(self.params["MPC_XY_CRUISE"]) if self._px4
                      else float(self.params["WPNAV_SPEED"]) / 100.0)
            return self._hold_setpoint(tgt, self._hold_yaw).with_limits(vxy_max_mps=cruise)
        return self._land_setpoint(vehicle)

    def _guided_setpoint(self, t_s: float, vehicle: VehicleStateView) -> ControllerSetpoint:
        sp = self._sp
        if sp is not None:
            times_out = sp.kind != KIND_TRAJECTORY or bool(
                sp.mask & (M_VEL_XY | M_VEL_Z | M_ACC_XY | M_ACC_Z))
            age = t_s - (self._sp_t if self._sp_t is not None else t_s)
            if not times_out or age <= float(self.params["GUID_TIMEOUT"]):
                return sp
            self._sp = None
            self._guided_hold = (self._stopping_point(vehicle), vehicle.yaw_rad)
        if self._guided_hold is None:
            self._guided_hold = (self._stopping_point(vehicle), vehicle.yaw_rad)
        return self._hold_setpoint(*self._guided_hold)

    def _stopping_point(self, vehicle: VehicleStateView) -> np.ndarray:
        p = vehicle.position_enu_m.copy()
        if self._landed:
            return p
        acc = (float(self.params["MPC_ACC_HOR"]) if self._px4
               else float(self.params["WPNAV_ACCEL"]) / 100.0)
        vxy = vehicle.velocity_enu_mps[:2]
        p[:2] += vxy * np.linalg.norm(vxy) / (2.0 * acc)
        return p

"""Setpoint messages of a simulated vehicle: SET_POSITION_TARGET_LOCAL_NED and
SET_ATTITUDE_TARGET, converted by :mod:`sim_bridge.setpoint_decode` and handed to its commander.
A setpoint that fails is dropped, counted and reported; the vehicle keeps its last good one."""

from __future__ import annotations

from typing import Any

from sim_bridge.flight_stack import ControllerSetpoint
from sim_bridge.mavlink_transport import SEVERITY_CRITICAL, Link
from sim_bridge.setpoint_decode import (
    attitude_target_to_setpoint,
    position_target_to_setpoint,
    setpoint_reject_reason,
)

#: ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust, not a climb rate.
GUID_OPTIONS_THRUST_AS_THRUST = 8


class SetpointHandlers:
    """The setpoint handlers of a vehicle's endpoint (mixed into
    :class:`~sim_bridge.mavlink_link.VehicleEndpoint`).

    Uses the endpoint's ``sim``, ``index``, ``flavour``, ``_px4``, ``params``, ``commander`` and
    ``_for_me``.
    """

    def _on_position_target(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        pos, quat = self.sim.pose_enu(self.index)
        sp, reason = position_target_to_setpoint(
            msg.coordinate_frame,
            msg.type_mask,
            (msg.x, msg.y, msg.z),
            (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz),
            msg.yaw,
            msg.yaw_rate,
            flavour=self.flavour,
            origin_enu=self.sim.origin_enu(self.index),
            position_enu=pos,
            quat_enu_flu=quat,
        )
        self._apply_setpoint(link, sp, reason, "SET_POSITION_TARGET_LOCAL_NED")

    def _on_attitude_target(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        sp, reason = attitude_target_to_setpoint(
            msg.type_mask,
            msg.q,
            (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
            msg.thrust,
            flavour=self.flavour,
            thrust_is_thrust=not self._px4
            and bool(int(self.params["GUID_OPTIONS"]) & GUID_OPTIONS_THRUST_AS_THRUST),
        )
        self._apply_setpoint(link, sp, reason, "SET_ATTITUDE_TARGET")

    def _apply_setpoint(
        self, link: Link, sp: ControllerSetpoint | None, reason: str, what: str
    ) -> None:
        if sp is None:
            link.reject(reason, what)
            link.statustext(f"{what} {reason}", SEVERITY_CRITICAL, key=reason)
            return
        res = self.commander.on_setpoint(self.sim.now_s(), sp)
        if res.accepted:
            link.stats["setpoints"] += 1
            return
        key = setpoint_reject_reason(res.reason)
        link.reject(key, res.reason)
        if key != "setpoint_ignored_mode":
            link.statustext(f"{what} {res.reason}", SEVERITY_CRITICAL, key=key)

"""Failsafes of the :class:`~sim_bridge.commander.Commander`: their inputs (GCS HEARTBEATs,
injected failures), the position estimate after a GPS loss, the checks run at every update
(offboard loss, battery, geofence, GCS link, position loss) and how a failsafe engages (delay,
mode, STATUSTEXT). The tables and texts they follow are in :mod:`sim_bridge.failsafe`."""

from __future__ import annotations

import math

import numpy as np

from sim_bridge.commander_types import MAV_TYPE_GCS, AckResult, FailureType, FailureUnit, Mode
from sim_bridge.dynamics import VehicleStateView
from sim_bridge.failsafe import (
    ARDUPILOT_EKF_CHECK_S,
    ARDUPILOT_LAND_PAUSE_S,
    CRITICAL,
    DELAYABLE,
    INFO,
    NOTICE,
    WARNING,
    Action,
    BatteryWarning,
    Cause,
    ardupilot_battery_action,
    ardupilot_ekf_action,
    ardupilot_failsafe_text,
    ardupilot_fence_action,
    ardupilot_gcs_loss_action,
    delayed_failsafe_text,
    failsafe_text,
    geofence_breach,
    px4_battery_action,
    px4_battery_warning_text,
    px4_gcs_loss_action,
    px4_geofence_action,
    px4_geofence_texts,
)

#: The mode each failsafe action flies.
_ACTION_MODES = {Action.HOLD: Mode.HOLD, Action.RTL: Mode.RTL, Action.LAND: Mode.LAND,
                 Action.DESCEND: Mode.DESCEND}
#: Battery warning level -> failsafe cause.
_BATTERY_CAUSES = {BatteryWarning.LOW: Cause.BATTERY_LOW,
                   BatteryWarning.CRITICAL: Cause.BATTERY_CRITICAL,
                   BatteryWarning.EMERGENCY: Cause.BATTERY_EMERGENCY}
#: ArduCopter's announce_failsafe() names (a fence breach announces "Fence Breached" only).
_ARDUPILOT_KINDS = {Cause.BATTERY_LOW: "Battery", Cause.BATTERY_CRITICAL: "Battery",
                    Cause.GCS_LOSS: "GCS", Cause.POSITION_LOSS: "EKF"}


class FailsafeChecks:
    """The failsafes of :class:`~sim_bridge.commander.Commander` (a mixin; the behaviour is
    described in :mod:`sim_bridge.commander`).

    Uses the Commander's ``params``, ``battery``, ``_px4``, ``_now``, ``_armed``, ``_landed``,
    ``_mode``, ``_home`` and its methods ``_ack``, ``_say``, ``_set_mode``, ``_enter_mode``,
    ``_do_disarm``, ``_needs_position`` and ``_mode_can_run``. Reads and writes the failsafe
    state (``_failsafe``, ``_failsafe_since``, ``_failsafe_cause``, ``_failsafe_action``,
    ``_pending``, ``_fallback_from``, ``_land_pause_until``, ``_entry_pending``) and that of the
    failsafe sources (``_bat_reported``, ``_bat_at_arming``, ``_fence_breached``,
    ``_gps_lost_since``, ``_ekf_bad_since``, ``_gcs_heard_t``, ``_gcs_lost``, ``_dll_engaged``,
    ``obstacle_sensor_off``).
    """

    # ======================================================================================
    # failsafe inputs
    # ======================================================================================
    def on_heartbeat(self, t_s: float, sysid: int, mav_type: int) -> None:
        """A client's HEARTBEAT. PX4 takes those of type GCS (6) as the GCS link (any system
        id); ArduCopter those of system ``SYSID_MYGCS`` (any type)."""
        if self._px4 and int(mav_type) != MAV_TYPE_GCS:
            return
        if not self._px4 and int(sysid) != int(self.params["SYSID_MYGCS"]):
            return
        self._gcs_heard_t = t_s
        if self._gcs_lost:
            self._gcs_lost = False
            if self._px4:
                self._say(INFO, "Data link regained")

    def inject_failure(self, t_s: float, unit: int, failure_type: int,
                       instance: int = 0) -> AckResult:
        """MAV_CMD_INJECT_FAILURE of a unit the vehicle simulates (``SYS_FAILURE_EN`` is the
        MAVLink layer's check). GPS, any instance (PX4 SITL's simulator): OFF stops the GPS
        (the position estimate dead-reckons, then is lost), OK restores it. Distance sensor,
        any instance: the simulator's obstacle sensor of this vehicle (OFF: it publishes no
        detection batch, not even the empty heartbeat ones; OK: it publishes again). Battery,
        instance 0 only (PX4's battery simulator): OFF forces it empty (remaining 0:
        emergency), OK restores the drain. Anything else: UNSUPPORTED, as PX4 answers a failure
        it handles but cannot simulate."""
        unit, failure_type = int(unit), int(failure_type)
        if unit == FailureUnit.SENSOR_DISTANCE_SENSOR and failure_type in (
                FailureType.OK, FailureType.OFF):
            self.obstacle_sensor_off = failure_type == FailureType.OFF
            return AckResult.ACCEPTED
        if unit == FailureUnit.SENSOR_GPS and failure_type == FailureType.OFF:
            if self._gps_lost_since is None:
                self._gps_lost_since = t_s
            return AckResult.ACCEPTED
        if unit == FailureUnit.SENSOR_GPS and failure_type == FailureType.OK:
            self._gps_lost_since = None
            return AckResult.ACCEPTED
        if unit == FailureUnit.SYSTEM_BATTERY and int(instance) == 0 and failure_type in (
                FailureType.OK, FailureType.OFF):
            self.battery.forced_empty = failure_type == FailureType.OFF
            return AckResult.ACCEPTED
        return self._ack(AckResult.UNSUPPORTED,
                         f"failure unit {unit} type {failure_type} is not simulated")

    # ======================================================================================
    # the position estimate
    # ======================================================================================
    @property
    def gps_ok(self) -> bool:
        """GPS data arrives (False after an injected GPS loss)."""
        return self._gps_lost_since is None

    @property
    def position_valid(self) -> bool:
        """The position estimate is valid at the latest :meth:`update`."""
        return self.position_valid_at(self._now)

    def position_valid_at(self, t_s: float) -> bool:
        """Valid until the dead-reckoning time after a GPS loss has passed (PX4
        ``EKF2_NOAID_TOUT``, ArduPilot ``SIM_POS_LOSS_T``)."""
        if self._gps_lost_since is None:
            return True
        return t_s - self._gps_lost_since < self._dead_reckoning_s()

    def _dead_reckoning_s(self) -> float:
        if self._px4:
            return int(self.params["EKF2_NOAID_TOUT"]) * 1e-6
        return float(self.params["SIM_POS_LOSS_T"])

    # ======================================================================================
    # failsafe episodes
    # ======================================================================================
    def _reset_failsafe_sources(self) -> None:
        """At arming: every failsafe source starts a new episode (PX4 ``updateArmingState``)."""
        self._bat_reported = BatteryWarning.NONE
        self._bat_at_arming = self.battery.level()
        self._fence_breached = False
        self._dll_engaged = False
        self._ekf_bad_since = None

    def _clear_failsafe(self) -> None:
        self._failsafe = False
        self._failsafe_since = None
        self._failsafe_cause = None
        self._failsafe_action = Action.NONE
        self._pending = None
        self._fallback_from = None
        self._land_pause_until = -math.inf

    # ======================================================================================
    # failsafe sources
    # ======================================================================================
    def _offboard_loss(self, t_s: float, vehicle: VehicleStateView) -> None:
        act = int(self.params["COM_OBL_RC_ACT"])
        action = {3: Action.RTL, 4: Action.LAND, 6: Action.TERMINATE,
                  7: Action.DISARM}.get(act, Action.HOLD)
        if action in (Action.TERMINATE, Action.DISARM):
            self._say(CRITICAL, failsafe_text(Cause.OFFBOARD_LOSS, action))
            self._do_disarm()
            return
        self._engage(t_s, vehicle, Cause.OFFBOARD_LOSS, action)

    def _failsafe_checks(self, t_s: float, vehicle: VehicleStateView) -> None:
        """Every failsafe source, then a due delayed action, then the position fallback."""
        self._check_battery(t_s, vehicle)
        self._check_geofence(t_s, vehicle)
        self._check_gcs_loss(t_s, vehicle)
        self._run_pending(t_s, vehicle)
        if self._armed:
            self._check_position(t_s, vehicle)

    def _check_battery(self, t_s: float, vehicle: VehicleStateView) -> None:
        level = self.battery.warning
        if level <= self._bat_reported:
            return
        self._bat_reported = level
        cause = _BATTERY_CAUSES[level]
        if self._px4:
            # PX4: a level already reached at arming only warns
            act = int(self.params["COM_LOW_BAT_ACT"]) if level > self._bat_at_arming else 0
            self._trigger(t_s, vehicle, cause, px4_battery_action(act, level))
            return
        v, used = self.battery.voltage_v, self.battery.capacity_mah - self.battery.remaining_mah
        word = "low" if level == BatteryWarning.LOW else "critical"
        self._say(WARNING, f"Battery 1 is {word} {v:.2f}V used {used:.0f} mAh")
        name = "BATT_FS_LOW_ACT" if level == BatteryWarning.LOW else "BATT_FS_CRT_ACT"
        self._trigger(t_s, vehicle, cause, ardupilot_battery_action(int(self.params[name])))

    def _fence_breach(self, pos: np.ndarray, home: np.ndarray) -> tuple[bool, bool]:
        p = self.params
        if self._px4:
            return geofence_breach(pos, home, float(p["GF_MAX_HOR_DIST"]),
                                   float(p["GF_MAX_VER_DIST"]))
        if not int(p["FENCE_ENABLE"]):
            return False, False
        kinds = int(p["FENCE_TYPE"])
        return geofence_breach(pos, home, float(p["FENCE_RADIUS"]) if kinds & 2 else 0.0,
                               float(p["FENCE_ALT_MAX"]) if kinds & 1 else 0.0)

    def _check_geofence(self, t_s: float, vehicle: VehicleStateView) -> None:
        """A new breach (home-centred fence, checked on the position estimate) engages the
        fence action once; back inside, the next breach engages it again."""
        if self._home is None or not self.position_valid_at(t_s):
            return
        horizontal, vertical = self._fence_breach(vehicle.position_enu_m, self._home)
        breached = horizontal or vertical
        if breached and not self._fence_breached:
            p = self.params
            if self._px4:
                for text in px4_geofence_texts(horizontal, vertical, float(p["GF_MAX_HOR_DIST"]),
                                               float(p["GF_MAX_VER_DIST"])):
                    self._say(CRITICAL, text)
                action = px4_geofence_action(int(p["GF_ACTION"]))
            else:
                self._say(NOTICE, "Fence Breached")
                action = ardupilot_fence_action(int(p["FENCE_ACTION"]))
            self._trigger(t_s, vehicle, Cause.GEOFENCE, action)
        self._fence_breached = breached

    def _monitor_gcs_link(self, t_s: float) -> None:
        """GCS link lost: no GCS HEARTBEAT for ``COM_DL_LOSS_T`` (``FS_GCS_TIMEOUT``), once a
        GCS has been heard at all (running without a GCS never loses one)."""
        if self._gcs_heard_t is None or self._gcs_lost:
            return
        timeout = float(self.params["COM_DL_LOSS_T" if self._px4 else "FS_GCS_TIMEOUT"])
        if t_s - self._gcs_heard_t > timeout:
            self._gcs_lost = True
            if self._px4:
                self._say(INFO, "Connection to ground station lost")

    def _dll_ignored(self) -> bool:
        """PX4: no GCS-loss action while landing or in a mode ``COM_DLL_EXCEPT`` excepts (bit 1
        Hold, bit 2 Offboard; bit 0 Mission: the simulator flies no missions)."""
        if not self._px4:
            return False
        bits = int(self.params["COM_DLL_EXCEPT"])
        return (self._mode in (Mode.LAND, Mode.DESCEND)
                or (self._mode == Mode.HOLD and bits & 2 != 0)
                or (self._mode == Mode.OFFBOARD and bits & 4 != 0))

    def _check_gcs_loss(self, t_s: float, vehicle: VehicleStateView) -> None:
        applies = self._gcs_lost and not self._dll_ignored()
        if applies and not self._dll_engaged:
            if self._px4:
                action = px4_gcs_loss_action(int(self.params["NAV_DLL_ACT"]))
            else:
                action = ardupilot_gcs_loss_action(int(self.params["FS_GCS_ENABLE"]))
            self._trigger(t_s, vehicle, Cause.GCS_LOSS, action)
        self._dll_engaged = applies

    def _check_position(self, t_s: float, vehicle: VehicleStateView) -> None:
        if self._px4:
            self._px4_position_fallback(t_s, vehicle)
        else:
            self._ardupilot_ekf_failsafe(t_s, vehicle)

    def _px4_position_fallback(self, t_s: float, vehicle: VehicleStateView) -> None:
        """PX4's mode fallback: a mode that cannot run without the position estimate becomes
        Descend, and comes back when the estimate does."""
        valid = self.position_valid_at(t_s)
        if not valid and self._needs_position(self._mode):
            self._fall_back_to_descend(t_s, vehicle, (self._mode, self._failsafe,
                                                      self._failsafe_cause,
                                                      self._failsafe_action))
        elif valid and self._fallback_from is not None and self._mode == Mode.DESCEND:
            mode, failsafe, cause, action = self._fallback_from
            self._set_mode(mode)
            self._enter_mode(t_s, vehicle)
            self._entry_pending = False
            self._failsafe, self._failsafe_cause, self._failsafe_action = failsafe, cause, action
            self._fallback_from = None

    def _fall_back_to_descend(self, t_s: float, vehicle: VehicleStateView,
                              back_to: tuple[Mode, bool, Cause | None, Action],
                              cause: Cause = Cause.POSITION_LOSS) -> None:
        """Descend instead of ``back_to`` (mode, failsafe, cause, action), which comes back
        with the position estimate."""
        if self._pending is not None:  # PX4 drops the Hold delay when Hold cannot run
            action, pending_cause, _ = self._pending
            back_to = (_ACTION_MODES[action], True, pending_cause, action)
            self._pending = None
        self._say(CRITICAL, failsafe_text(cause, Action.DESCEND))
        self._enter(t_s, vehicle, Mode.DESCEND, cause, Action.DESCEND)
        self._fallback_from = back_to

    def _ardupilot_ekf_failsafe(self, t_s: float, vehicle: VehicleStateView) -> None:
        """ArduCopter's EKF check: position lost for ``ARDUPILOT_EKF_CHECK_S`` (variance above a
        non-zero ``FS_EKF_THRESH``) in a mode that needs it -> ``FS_EKF_ACTION``."""
        if self.position_valid_at(t_s) or float(self.params["FS_EKF_THRESH"]) <= 0.0:
            self._ekf_bad_since = None
            return
        if self._ekf_bad_since is None:
            self._ekf_bad_since = t_s
        if t_s - self._ekf_bad_since >= ARDUPILOT_EKF_CHECK_S - 1e-9 and \
                self._needs_position(self._mode):
            action = ardupilot_ekf_action(int(self.params["FS_EKF_ACTION"]))
            self._trigger(t_s, vehicle, Cause.POSITION_LOSS, action)

    # ======================================================================================
    # engaging a failsafe
    # ======================================================================================
    def _run_pending(self, t_s: float, vehicle: VehicleStateView) -> None:
        """The Hold of ``COM_FAIL_ACT_T`` is over: the delayed action starts."""
        if self._pending is None or t_s < self._pending[2] - 1e-9:
            return
        action, cause, _ = self._pending
        self._pending = None
        self._engage(t_s, vehicle, cause, action)

    def _trigger(self, t_s: float, vehicle: VehicleStateView, cause: Cause,
                 action: Action) -> None:
        """A failsafe source calls for ``action``: warn, engage, delay or ignore it."""
        if action == Action.NONE or not self._armed:
            return
        if action == Action.WARN or self._redundant(action):
            self._warn(cause)
            return
        if not self._px4 and self._landed:  # ArduCopter: should_disarm_on_failsafe()
            self._announce_ardupilot(cause)
            self._do_disarm()
            return
        if action in (Action.DISARM, Action.TERMINATE):
            self._say(CRITICAL, failsafe_text(cause, action))
            self._do_disarm()
            return
        if self._pending is not None and action in DELAYABLE:
            # PX4 keeps the running delay (it starts only from zero) and flies the worse action
            # when it ends; the new cause is announced as a warning
            if action > self._pending[0]:
                self._pending = (action, cause, self._pending[2])
            self._warn(cause)
            return
        if self._fallback_from is not None:
            # descending without a position: the failsafe is flown once the estimate is back
            _, was_failsafe, _, was_action = self._fallback_from
            if not was_failsafe or action > was_action:
                self._fallback_from = (_ACTION_MODES[action], True, cause, action)
                self._say(CRITICAL, failsafe_text(cause, Action.DESCEND))
            return
        if self._failsafe and self._failsafe_action >= action:
            return  # a failsafe at least as severe is active already
        if self._delay_applies(action):
            delay = float(self.params["COM_FAIL_ACT_T"])
            self._say(CRITICAL, delayed_failsafe_text(cause, action, delay))
            self._enter(t_s, vehicle, Mode.HOLD, cause, Action.HOLD)
            self._pending = (action, cause, t_s + delay)
            return
        self._engage(t_s, vehicle, cause, action)

    def _redundant(self, action: Action) -> bool:
        """PX4: no Return while landing or returning already (it stays a warning); what counts
        is the intended mode, not a Descend fallback."""
        intended = self._fallback_from[0] if self._fallback_from is not None else self._mode
        return action == Action.RTL and intended in (Mode.LAND, Mode.RTL)

    def _delay_applies(self, action: Action) -> bool:
        """PX4 ``COM_FAIL_ACT_T``: not when off, for Hold/Disarm/Terminate, when a failsafe
        beyond Hold is active, or when Hold cannot run."""
        return (self._px4 and action in DELAYABLE
                and float(self.params["COM_FAIL_ACT_T"]) > 0.1
                and not (self._failsafe and self._failsafe_action > Action.HOLD)
                and self.position_valid_at(self._now))

    def _warn(self, cause: Cause) -> None:
        if self._px4 and cause in _BATTERY_CAUSES.values():
            level = {v: k for k, v in _BATTERY_CAUSES.items()}[cause]
            self._say(*px4_battery_warning_text(level))

    def _engage(self, t_s: float, vehicle: VehicleStateView, cause: Cause,
                action: Action) -> None:
        """Fly ``action``'s mode as a failsafe; without a position estimate PX4 descends
        instead (and flies the action once the estimate is back)."""
        mode = _ACTION_MODES[action] if self._px4 or action != Action.DESCEND else Mode.LAND
        if self._px4 and not self._mode_can_run(t_s, mode):
            self._fall_back_to_descend(t_s, vehicle, (mode, True, cause, action), cause)
            return
        if not self._px4 and not self._mode_can_run(t_s, mode):
            mode, action = Mode.LAND, Action.LAND  # "RTL or Land"
        if self._px4:
            self._say(CRITICAL, failsafe_text(cause, action))
        else:
            self._announce_ardupilot(cause)
        self._enter(t_s, vehicle, mode, cause, action)
        if not self._px4 and mode == Mode.LAND:
            self._land_pause_until = t_s + ARDUPILOT_LAND_PAUSE_S

    def _announce_ardupilot(self, cause: Cause) -> None:
        if cause in _ARDUPILOT_KINDS:
            self._say(WARNING, ardupilot_failsafe_text(_ARDUPILOT_KINDS[cause]))

    def _enter(self, t_s: float, vehicle: VehicleStateView, mode: Mode, cause: Cause,
               action: Action) -> None:
        """Switch to ``mode`` by the autopilot's own decision and mark the failsafe."""
        if mode != self._mode:
            self._set_mode(mode)
            self._enter_mode(t_s, vehicle)
            self._entry_pending = False
        self._failsafe = True
        self._failsafe_since = t_s
        self._failsafe_cause = cause
        self._failsafe_action = action

"""Modes, arming and failsafes of one simulated vehicle, as PX4 (or ArduCopter) does them.

Pure logic: no clock, no I/O. The caller passes simulated time ``t_s`` (seconds, monotonic) to
every call, feeds the vehicle's state to :meth:`Commander.update` at 50-100 Hz, and sends the
:class:`~sim_bridge.flight_stack.ControllerSetpoint` it returns to the flight-stack kernel. The
later MAVLink endpoint maps commands onto the methods here and turns each :class:`AckResult`
into a COMMAND_ACK (the values are MAVLink's ``MAV_RESULT``).

PX4 flavour (``autopilot=12``), as PX4 v1.14+ commander/navigator behave (``UserModeIntention``,
``Commander::handleAutoDisarm``, ``offboardCheck``, ``failsafe.cpp``):

- boot: disarmed, mode Hold (AUTO.LOITER, PX4's initial user intention);
- mode changes while disarmed are always accepted (PX4 "always allow mode change while
  disarmed"), including OFFBOARD without setpoints; arming then fails the mode check;
- while armed, OFFBOARD is refused (TEMPORARILY_REJECTED) unless the newest setpoint is
  *younger* than ``COM_OF_LOSS_T`` (an age test, not a rate test);
- ARM: ACCEPTED if already armed; DENIED if not landed (unless forced); TEMPORARILY_REJECTED if
  the mode prevents arming (Land, Return) or cannot run (OFFBOARD with stale setpoints).
  DISARM: DENIED in the air unless forced;
- NAV_TAKEOFF: mode AUTO.TAKEOFF (also while disarmed; the climb starts when armed), climb at
  ``MPC_TKO_SPEED`` to ``MIS_TAKEOFF_ALT`` (or the given altitude) above home (the arming point);
  within ``NAV_MC_ALT_RAD`` it switches to Hold at the takeoff point;
- NAV_LAND: AUTO.LAND, always accepted; descends at ``MPC_Z_V_AUTO_DN`` above ``MPC_LAND_ALT1``,
  ``MPC_LAND_SPEED`` below ``MPC_LAND_ALT2`` (linear between); landed after ground contact held
  ``LNDMC_TRIG_TIME``; auto-disarm ``COM_DISARM_LAND`` after landing, ``COM_DISARM_PRFLT`` after
  arming without a takeoff; after a disarm the mode returns to the last armable user mode;
- offboard loss (armed, OFFBOARD, newest setpoint older than ``COM_OF_LOSS_T``):
  ``COM_OBL_RC_ACT`` 0/1/2 (Position/Altitude/Stabilized, which need RC the simulator does not
  have) and 5: Hold; 3: Return; 4: Land; 6 Terminate and 7 Disarm: motors off. A Hold failsafe
  switches to Land after ``SIM_OBL_LAND_T`` (sim only; < 0 never). The mode stays what the
  failsafe chose when setpoints resume (PX4 changes the user intention);
- battery, geofence and GCS link failsafes (``COM_LOW_BAT_ACT``, ``GF_ACTION``,
  ``NAV_DLL_ACT``; see :mod:`sim_bridge.failsafe`): each engages once per episode (a warning
  level reached, a breach, a link loss while armed and not excepted by ``COM_DLL_EXCEPT`` or
  landing), only if worse than the failsafe already active; Return, Land and Descend first hold
  ``COM_FAIL_ACT_T``; a Return while landing or returning is only a warning. The failsafe's
  mode stays until the user changes mode or disarms (``ClearCondition::OnModeChangeOrDisarm``);
- position estimate: after a GPS loss (fault injection) the position stays valid for
  ``EKF2_NOAID_TOUT`` (EKF2 dead reckoning; the simulator flies on truth meanwhile), then every
  mode that needs it (Hold, Takeoff, Land, Return, and OFFBOARD flown with position, velocity
  or acceleration setpoints, which ``offboardCheck`` then counts as lost; attitude and rate
  setpoints fly on) falls back to Descend (level attitude, ``MPC_LAND_SPEED`` down; HEARTBEAT
  AUTO.LAND, PX4's "blind land": every fallback of a lost offboard signal ends there without a
  position); changes into such modes are TEMPORARILY_REJECTED, arming too. When the position
  comes back the vehicle returns to the mode it fell back from (a mode fallback clears with its
  condition, unlike the failsafes above);
- every failsafe queues a STATUSTEXT (:meth:`Commander.pop_messages`) and, while its mode is
  active, makes HEARTBEAT.system_status CRITICAL.

ArduCopter flavour (``autopilot=3``): boot STABILIZE(0), disarmed; modes GUIDED(4), LOITER(5),
RTL(6), LAND(9); unknown or unsupported mode numbers, failed arming/takeoff: FAILED (ArduPilot's
MAV_RESULT for these). Setpoints are used only in GUIDED (no proof of life needed); velocity,
acceleration and attitude setpoints time out after ``GUID_TIMEOUT`` (then hold the stopping
point). NAV_TAKEOFF needs GUIDED or LOITER, armed, landed and a positive altitude (param7,
relative). LAND and RTL disarm on landing; ``DISARM_DELAY`` disarms on the ground otherwise.
The simulator has no RC: STABILIZE in the air acts as a radio failsafe and switches to LAND.
Failsafes (``BATT_FS_LOW_ACT``/``BATT_FS_CRT_ACT`` on ``BATT_LOW_MAH``/``BATT_CRT_MAH``,
``FENCE_ENABLE``/``FENCE_TYPE``/``FENCE_ACTION``/``FENCE_ALT_MAX``/``FENCE_RADIUS``,
``FS_GCS_ENABLE``/``FS_GCS_TIMEOUT`` on HEARTBEATs from ``SYSID_MYGCS``, ``FS_EKF_ACTION``/
``FS_EKF_THRESH`` ``ARDUPILOT_EKF_CHECK_S`` after the position is lost, ``SIM_POS_LOSS_T``
after a GPS loss): a landed vehicle is disarmed instead; LAND after a failsafe pauses
``ARDUPILOT_LAND_PAUSE_S`` first; LAND flies without a position estimate (level, descending);
STATUSTEXT ``"<kind> Failsafe"`` as ArduCopter's ``announce_failsafe``. No ``COM_FAIL_ACT_T``.

Frames: ENU positions (m) relative to the simulator origin, the ground is ``z = 0``; yaw ENU.
"""

from __future__ import annotations

import math

import numpy as np

from companion.mavconst import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_RTL,
    PX4_SUB_AUTO_TAKEOFF,
)
from sim_bridge.commander_failsafes import FailsafeChecks
from sim_bridge.commander_status import ARDUPILOT_MODES, CommanderStatus
from sim_bridge.commander_types import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_TYPE_GCS,
    MAV_TYPE_QUADROTOR,
    AckResult,
    FailureType,
    FailureUnit,
    LandedState,
    Mode,
    SetpointResult,
    SystemStatus,
)
from sim_bridge.dynamics import VehicleStateView
from sim_bridge.external_setpoints import SETPOINT_LIMITS, ExternalSetpoints
from sim_bridge.failsafe import Action, BatteryWarning, Cause, SimBattery
from sim_bridge.flight_stack import KIND_TRAJECTORY, ControllerSetpoint
from sim_bridge.mode_setpoints import ModeSetpoints
from sim_bridge.params import SimParams

#: The public names (the small types are defined in :mod:`sim_bridge.commander_types`).
__all__ = ["ARDUPILOT_MODES", "ARDUPILOT_TAKEOFF_DONE_M", "MAV_AUTOPILOT_ARDUPILOTMEGA",
           "MAV_AUTOPILOT_PX4", "MAV_TYPE_GCS", "MAV_TYPE_QUADROTOR", "RTL_HOME_RADIUS_M",
           "SETPOINT_LIMITS", "AckResult", "Commander", "FailureType", "FailureUnit",
           "LandedState", "Mode", "SetpointResult", "SystemStatus"]

#: ArduCopter GUIDED takeoff counts as complete within this of the target altitude, m.
ARDUPILOT_TAKEOFF_DONE_M = 0.1
#: Return mode: horizontal distance to home at which the descent starts, m.
RTL_HOME_RADIUS_M = 1.0

#: Modes that need a position estimate (PX4 ``mode_requirements``; ArduCopter lands without).
_PX4_POSITION_MODES = frozenset({Mode.HOLD, Mode.TAKEOFF, Mode.LAND, Mode.RTL})
_ARDUPILOT_POSITION_MODES = frozenset({Mode.GUIDED, Mode.HOLD, Mode.RTL})


class Commander(CommanderStatus, FailsafeChecks, ExternalSetpoints, ModeSetpoints):
    """One vehicle's commander (PX4 or ArduCopter flavour). See the module docstring.

    Telemetry properties: :attr:`armed`, :attr:`custom_mode`, :attr:`base_mode`,
    :attr:`system_status`, :attr:`landed_state`, :attr:`mode_name`, :attr:`autopilot`,
    :attr:`home_position_enu_m`, :attr:`failsafe`, :attr:`failsafe_cause`, :attr:`battery`,
    :attr:`gps_ok`, :attr:`position_valid`; STATUSTEXTs from :meth:`pop_messages`; counters
    :attr:`rejected_setpoints`, :attr:`ignored_setpoints`, :attr:`rejected_commands`,
    :attr:`last_reject_reason`. Failsafe inputs: :meth:`on_heartbeat`, :meth:`inject_failure`.

    Parts of it live in mixins: the reported state
    (:class:`~sim_bridge.commander_status.CommanderStatus`), the failsafes
    (:class:`~sim_bridge.commander_failsafes.FailsafeChecks`), the external setpoints
    (:class:`~sim_bridge.external_setpoints.ExternalSetpoints`) and the setpoint each mode flies
    (:class:`~sim_bridge.mode_setpoints.ModeSetpoints`).
    """

    def __init__(self, params: SimParams | None = None, flavour: str | None = None) -> None:
        if params is None:
            params = SimParams(flavour or "px4")
        elif flavour is not None and flavour != params.flavour:
            raise ValueError(f"flavour {flavour!r} does not match params.flavour "
                             f"{params.flavour!r}")
        self.params = params
        self.flavour = params.flavour
        self._px4 = self.flavour == "px4"

        self._armed = False
        self._mode = Mode.HOLD if self._px4 else Mode.STABILIZE
        self._mode_after_disarm = self._mode
        self._entry_pending = True

        # land detector
        self._landed = True
        self._contact_since: float | None = None
        self._landed_since: float | None = None
        self._have_taken_off = False
        self._arm_time: float | None = None

        self._home: np.ndarray | None = None
        self._last_state: VehicleStateView | None = None

        # setpoints from outside
        self._sp: ControllerSetpoint | None = None
        self._sp_t: float | None = None

        # mode targets
        self._hold_pos = np.zeros(3)
        self._hold_yaw = 0.0
        self._takeoff_alt_m: float | None = None
        self._takeoff_target: np.ndarray | None = None
        self._takeoff_yaw = 0.0
        self._ap_takeoff_active = False
        self._land_xy = np.zeros(2)
        self._land_yaw = 0.0
        self._land_z = 0.0
        self._rtl_phase = "climb"
        self._rtl_alt = 0.0
        self._rtl_climb_xy = np.zeros(2)
        self._guided_hold: tuple[np.ndarray, float] | None = None

        self._failsafe = False
        self._failsafe_since: float | None = None
        self._failsafe_cause: Cause | None = None
        self._failsafe_action = Action.NONE
        self._pending: tuple[Action, Cause, float] | None = None  # delayed action, due time
        self._fallback_from: tuple[Mode, bool, Cause | None, Action] | None = None
        self._land_pause_until = -math.inf

        # failsafe sources
        self.battery = SimBattery(params)
        self._now = 0.0
        self._bat_reported = BatteryWarning.NONE
        self._bat_at_arming = BatteryWarning.NONE
        self._fence_breached = False
        self._gps_lost_since: float | None = None
        #: the obstacle sensor (the simulator's detections of this vehicle) switched off
        self.obstacle_sensor_off = False
        self._ekf_bad_since: float | None = None
        self._gcs_heard_t: float | None = None
        self._gcs_lost = False
        self._dll_engaged = False
        self._messages: list[tuple[int, str]] = []

        self.rejected_setpoints = 0
        self.ignored_setpoints = 0
        self.rejected_commands = 0
        self.last_reject_reason = ""

    # ======================================================================================
    # commands
    # ======================================================================================
    def _ack(self, result: AckResult, reason: str = "") -> AckResult:
        if result != AckResult.ACCEPTED:
            self.rejected_commands += 1
            self.last_reject_reason = reason
        return result

    def _offboard_fresh(self, t_s: float) -> bool:
        return self._sp_t is not None and (t_s - self._sp_t) < float(
            self.params["COM_OF_LOSS_T"])

    def _offboard_available(self, t_s: float) -> bool:
        """PX4 ``offboardCheck``: a fresh setpoint that the estimate can fly (trajectory
        setpoints need the position estimate, attitude and rate setpoints do not)."""
        return self._offboard_fresh(t_s) and self._mode_can_run(t_s, Mode.OFFBOARD)

    def _needs_position(self, mode: Mode) -> bool:
        if mode == Mode.OFFBOARD:
            return self._sp is None or self._sp.kind == KIND_TRAJECTORY
        return mode in (_PX4_POSITION_MODES if self._px4 else _ARDUPILOT_POSITION_MODES)

    def _mode_can_run(self, t_s: float, mode: Mode) -> bool:
        return self.position_valid_at(t_s) or not self._needs_position(mode)

    def _unavailable(self, t_s: float, mode: Mode) -> AckResult | None:
        """The rejection of a change into ``mode`` while armed without the estimate it needs
        (PX4 ``UserModeIntention::change`` -> TEMPORARILY_REJECTED; ArduCopter FAILED)."""
        if not self._armed or self._mode_can_run(t_s, mode):
            return None
        fail = AckResult.TEMPORARILY_REJECTED if self._px4 else AckResult.FAILED
        return self._ack(fail, f"Switching to {self._mode_label(mode)} is currently not "
                               "available")

    def arm(self, t_s: float, force: bool = False) -> AckResult:
        """MAV_CMD_COMPONENT_ARM_DISARM param1=1 (``force``: param2 = 21196)."""
        if self._armed:
            return AckResult.ACCEPTED
        if not force:
            if not self._landed:
                return self._ack(AckResult.DENIED if self._px4 else AckResult.FAILED,
                                 "arming denied: not landed")
            if self._px4:
                if self._mode in (Mode.LAND, Mode.RTL):
                    return self._ack(AckResult.TEMPORARILY_REJECTED,
                                     f"arming denied: {self.mode_name} prevents arming")
                if self._mode == Mode.OFFBOARD and not self._offboard_fresh(t_s):
                    return self._ack(AckResult.TEMPORARILY_REJECTED,
                                     "arming denied: offboard setpoints not fresh")
            elif self._mode not in (Mode.STABILIZE, Mode.GUIDED, Mode.HOLD):
                return self._ack(AckResult.FAILED,
                                 f"arming denied: mode {self.mode_name} not armable")
            if not self._mode_can_run(t_s, self._mode):
                fail = AckResult.TEMPORARILY_REJECTED if self._px4 else AckResult.FAILED
                return self._ack(fail, "arming denied: no position estimate")
            if self._px4 and self.battery.level() >= BatteryWarning.CRITICAL:
                return self._ack(AckResult.TEMPORARILY_REJECTED, "arming denied: low battery")
        self._armed = True
        self._reset_failsafe_sources()
        self._arm_time = t_s
        self._have_taken_off = not self._landed
        self._landed_since = t_s if self._landed else None
        self._failsafe = False
        self._home = None if self._last_state is None else self._last_state.position_enu_m.copy()
        self._takeoff_target = None
        self._entry_pending = True
        return AckResult.ACCEPTED

    def disarm(self, t_s: float, force: bool = False) -> AckResult:
        """MAV_CMD_COMPONENT_ARM_DISARM param1=0 (``force``: param2 = 21196)."""
        if not self._armed:
            return AckResult.ACCEPTED
        if not force and not self._landed:
            fail = AckResult.DENIED if self._px4 else AckResult.FAILED
            return self._ack(fail, "disarming denied: not landed")
        self._do_disarm()
        return AckResult.ACCEPTED

    def _do_disarm(self) -> None:
        self._armed = False
        self._clear_failsafe()
        self._takeoff_target = None
        self._takeoff_alt_m = None
        self._ap_takeoff_active = False
        if self._px4 and self._mode != self._mode_after_disarm:
            self._set_mode(self._mode_after_disarm)

    def takeoff(self, t_s: float, altitude_m: float | None = None) -> AckResult:
        """MAV_CMD_NAV_TAKEOFF. ``altitude_m``: height above home (PX4: None/NaN means
        ``MIS_TAKEOFF_ALT``; the MAVLink layer converts PX4's AMSL param7). ArduPilot: param7,
        relative; required."""
        alt = None if altitude_m is None or not math.isfinite(altitude_m) else float(altitude_m)
        if self._px4:
            if alt is not None and alt <= 0.0:
                return self._ack(AckResult.DENIED, "takeoff altitude must be above home")
            if (rejected := self._unavailable(t_s, Mode.TAKEOFF)) is not None:
                return rejected
            self._takeoff_alt_m = alt
            self._takeoff_target = None
            self._set_mode(Mode.TAKEOFF, user=True)
            return AckResult.ACCEPTED
        if not self._armed:
            return self._ack(AckResult.FAILED, "takeoff: not armed")
        if self._mode not in (Mode.GUIDED, Mode.HOLD):
            return self._ack(AckResult.FAILED, f"takeoff: not supported in {self.mode_name}")
        if not self._landed:
            return self._ack(AckResult.FAILED, "takeoff: already flying")
        if alt is None or alt <= 0.0:
            return self._ack(AckResult.FAILED, "takeoff: altitude must be above the vehicle")
        self._takeoff_alt_m = alt
        self._takeoff_target = None
        self._ap_takeoff_active = True
        self._sp = None
        return AckResult.ACCEPTED

    def land(self, t_s: float) -> AckResult:
        """MAV_CMD_NAV_LAND: Land mode at the current position (accepted unless PX4 has no
        position estimate: then it is already descending blind)."""
        if (rejected := self._unavailable(t_s, Mode.LAND)) is not None:
            return rejected
        self._set_mode(Mode.LAND, user=True)
        return AckResult.ACCEPTED

    def return_to_launch(self, t_s: float) -> AckResult:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH: Return mode (needs the position estimate)."""
        if (rejected := self._unavailable(t_s, Mode.RTL)) is not None:
            return rejected
        self._set_mode(Mode.RTL, user=True)
        return AckResult.ACCEPTED

    def set_mode_px4(self, t_s: float, main: int, sub: int = 0) -> AckResult:
        """MAV_CMD_DO_SET_MODE with CUSTOM_MODE_ENABLED: PX4 main/sub mode."""
        if not self._px4:
            return self._ack(AckResult.UNSUPPORTED, "not a PX4 vehicle")
        mode = None
        if main == PX4_MAIN_OFFBOARD:
            mode = Mode.OFFBOARD
        elif main == PX4_MAIN_AUTO:
            mode = {PX4_SUB_AUTO_LOITER: Mode.HOLD, PX4_SUB_AUTO_TAKEOFF: Mode.TAKEOFF,
                    PX4_SUB_AUTO_LAND: Mode.LAND, PX4_SUB_AUTO_RTL: Mode.RTL}.get(sub)
        if mode is None:
            # POSCTL/ALTCTL/MANUAL/ACRO/STABILIZED need RC, MISSION a mission, READY ... :
            # PX4 cannot run them here and rejects the change.
            return self._ack(AckResult.TEMPORARILY_REJECTED,
                             f"mode main={main} sub={sub} cannot run in the simulator")
        if self._armed and mode == Mode.OFFBOARD and not self._offboard_fresh(t_s):
            return self._ack(AckResult.TEMPORARILY_REJECTED,
                             "offboard refused: no setpoint younger than COM_OF_LOSS_T")
        if (rejected := self._unavailable(t_s, mode)) is not None:
            return rejected
        if mode == Mode.TAKEOFF and self._mode != Mode.TAKEOFF:
            self._takeoff_alt_m = None
            self._takeoff_target = None
        self._set_mode(mode, user=True)
        return AckResult.ACCEPTED

    def set_mode_ardupilot(self, t_s: float, mode_number: int) -> AckResult:
        """MAV_CMD_DO_SET_MODE / SET_MODE with an ArduCopter mode number."""
        if self._px4:
            return self._ack(AckResult.UNSUPPORTED, "not an ArduPilot vehicle")
        mode = ARDUPILOT_MODES.get(int(mode_number))
        if mode is None:
            return self._ack(AckResult.FAILED, f"mode {mode_number} not available")
        if (rejected := self._unavailable(t_s, mode)) is not None:
            return rejected
        self._set_mode(mode, user=True)
        return AckResult.ACCEPTED

    def _set_mode(self, mode: Mode, user: bool = False) -> None:
        if user:  # the user takes over: the failsafe, its delay and any fallback end
            self._clear_failsafe()
        if mode == self._mode and not (mode == Mode.TAKEOFF and self._takeoff_target is None):
            return
        self._mode = mode
        self._entry_pending = True
        if self._px4 and mode in (Mode.HOLD, Mode.TAKEOFF, Mode.OFFBOARD):
            self._mode_after_disarm = mode
        if not self._px4:
            self._ap_takeoff_active = False
            if mode == Mode.GUIDED:
                self._sp = None

    # ======================================================================================
    # the periodic update
    # ======================================================================================
    def update(self, t_s: float, vehicle: VehicleStateView) -> ControllerSetpoint:
        """Run detectors and transitions at time ``t_s``; return the kernel setpoint."""
        self._now = t_s
        self._last_state = vehicle
        self._update_land_detector(t_s, vehicle)
        self.battery.update(t_s, self._armed)
        self._monitor_gcs_link(t_s)
        if self._armed and self._home is None:
            self._home = vehicle.position_enu_m.copy()
        if self._entry_pending:
            self._entry_pending = False
            self._enter_mode(t_s, vehicle)
        if self._armed:
            self._auto_disarm(t_s)
        if self._armed:
            self._transitions(t_s, vehicle)
        if not self._armed:
            return ControllerSetpoint.off()
        return self._setpoint(t_s, vehicle)

    def _update_land_detector(self, t_s: float, vehicle: VehicleStateView) -> None:
        if vehicle.on_ground:
            if self._contact_since is None:
                self._contact_since = t_s
            if not self._landed and t_s - self._contact_since >= float(
                    self.params["LNDMC_TRIG_TIME"]) - 1e-9:
                self._landed = True
                self._landed_since = t_s
        else:
            self._contact_since = None
            if self._landed:
                self._landed = False
                self._landed_since = None
            if self._armed:
                self._have_taken_off = True

    def _enter_mode(self, t_s: float, vehicle: VehicleStateView) -> None:
        mode = self._mode
        if mode == Mode.HOLD:
            self._hold_pos = self._stopping_point(vehicle)
            self._hold_yaw = vehicle.yaw_rad
        elif mode == Mode.TAKEOFF:
            self._start_px4_takeoff(vehicle)
        elif mode in (Mode.LAND, Mode.DESCEND):
            self._land_xy = vehicle.position_enu_m[:2].copy()
            self._land_yaw = vehicle.yaw_rad
            self._land_z = vehicle.position_enu_m[2]
        elif mode == Mode.RTL:
            home = self._home if self._home is not None else vehicle.position_enu_m.copy()
            if self._px4:
                rtl_alt = home[2] + float(self.params["RTL_RETURN_ALT"])
            else:
                rtl_alt = home[2] + float(self.params["RTL_ALT"]) / 100.0
            self._rtl_alt = max(rtl_alt, vehicle.position_enu_m[2])
            self._rtl_climb_xy = self._stopping_point(vehicle)[:2]
            self._rtl_phase = "climb"
            self._hold_yaw = vehicle.yaw_rad
        elif mode == Mode.GUIDED:
            self._guided_hold = (self._stopping_point(vehicle), vehicle.yaw_rad)

    def _start_px4_takeoff(self, vehicle: VehicleStateView) -> None:
        if not self._armed:
            self._takeoff_target = None  # computed when armed
            return
        home = self._home if self._home is not None else vehicle.position_enu_m
        alt = self._takeoff_alt_m if self._takeoff_alt_m is not None else float(
            self.params["MIS_TAKEOFF_ALT"])
        target = vehicle.position_enu_m.copy()
        target[2] = home[2] + alt
        self._takeoff_yaw = vehicle.yaw_rad
        self._takeoff_target = target
        if not self._landed and vehicle.position_enu_m[2] >= target[2] - float(
                self.params["NAV_MC_ALT_RAD"]):
            self._hold_at(vehicle.position_enu_m.copy(), vehicle.yaw_rad)

    def _hold_at(self, pos: np.ndarray, yaw: float) -> None:
        self._set_mode(Mode.HOLD)
        self._entry_pending = False
        self._hold_pos = pos
        self._hold_yaw = yaw

    def _auto_disarm(self, t_s: float) -> None:
        p = self.params
        if self._px4:
            land_t = float(p["COM_DISARM_LAND"])
            prflt_t = float(p["COM_DISARM_PRFLT"])
            if land_t > 0 and self._have_taken_off:
                if self._landed and self._landed_since is not None and \
                        t_s - self._landed_since >= land_t - 1e-9:
                    self._do_disarm()
            elif prflt_t > 0 and not self._have_taken_off and self._arm_time is not None:
                if t_s - self._arm_time >= prflt_t - 1e-9:
                    self._do_disarm()
            return
        # ArduCopter: LAND / RTL disarm on landing; DISARM_DELAY on the ground otherwise
        if self._landed and self._have_taken_off and (
                self._mode == Mode.LAND or (self._mode == Mode.RTL and self._rtl_phase == "land")):
            self._do_disarm()
            return
        delay = int(p["DISARM_DELAY"])
        if delay > 0 and self._landed and not self._ap_takeoff_active:
            since = max(self._landed_since or -math.inf, self._arm_time or -math.inf)
            if t_s - since >= delay - 1e-9:
                self._do_disarm()

    def _transitions(self, t_s: float, vehicle: VehicleStateView) -> None:
        p = self.params
        pos = vehicle.position_enu_m
        self._failsafe_checks(t_s, vehicle)
        if not self._armed:
            return
        if self._px4:
            if self._mode == Mode.OFFBOARD and not self._offboard_available(t_s):
                self._offboard_loss(t_s, vehicle)
            if self._failsafe and self._mode == Mode.HOLD and \
                    self._failsafe_cause == Cause.OFFBOARD_LOSS:
                land_after = float(p["SIM_OBL_LAND_T"])
                if land_after >= 0 and self._failsafe_since is not None and \
                        t_s - self._failsafe_since >= land_after:
                    self._set_mode(Mode.LAND)
                    self._enter_mode(t_s, vehicle)
                    self._entry_pending = False
            if self._mode == Mode.TAKEOFF and self._takeoff_target is not None and \
                    pos[2] >= self._takeoff_target[2] - float(p["NAV_MC_ALT_RAD"]):
                self._hold_at(self._takeoff_target.copy(), self._takeoff_yaw)
        else:
            if self._mode == Mode.STABILIZE and not self._landed:
                self._set_mode(Mode.LAND)  # no RC in the simulator: radio failsafe
                self._enter_mode(t_s, vehicle)
                self._entry_pending = False
            if self._ap_takeoff_active:
                if self._takeoff_target is None:
                    home = self._home if self._home is not None else pos
                    self._takeoff_target = pos.copy()
                    self._takeoff_target[2] = home[2] + float(self._takeoff_alt_m or 0.0)
                    self._takeoff_yaw = vehicle.yaw_rad
                elif pos[2] >= self._takeoff_target[2] - ARDUPILOT_TAKEOFF_DONE_M:
                    self._ap_takeoff_active = False
                    tgt = (self._takeoff_target.copy(), self._takeoff_yaw)
                    if self._mode == Mode.GUIDED:
                        self._guided_hold = tgt
                    else:
                        self._hold_pos, self._hold_yaw = tgt
        if self._mode == Mode.RTL:
            self._rtl_transitions(vehicle)

    def _rtl_transitions(self, vehicle: VehicleStateView) -> None:
        pos = vehicle.position_enu_m
        home = self._home if self._home is not None else pos
        if self._rtl_phase == "climb":
            rad = float(self.params["NAV_MC_ALT_RAD"]) if self._px4 else 0.5
            if pos[2] >= self._rtl_alt - rad:
                self._rtl_phase = "return"
        elif self._rtl_phase == "return":
            if np.linalg.norm(pos[:2] - home[:2]) < RTL_HOME_RADIUS_M and \
                    np.linalg.norm(vehicle.velocity_enu_mps[:2]) < 0.5:
                self._rtl_phase = "land"
                self._land_xy = home[:2].copy()
                self._land_yaw = self._hold_yaw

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
from dataclasses import dataclass
from enum import Enum, IntEnum

import numpy as np

from companion.mavconst import (
    MAV_MODE_FLAG_AUTO_ENABLED,
    MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
    MAV_MODE_FLAG_GUIDED_ENABLED,
    MAV_MODE_FLAG_MANUAL_INPUT_ENABLED,
    MAV_MODE_FLAG_SAFETY_ARMED,
    MAV_MODE_FLAG_STABILIZE_ENABLED,
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_RTL,
    PX4_SUB_AUTO_TAKEOFF,
    px4_custom_mode,
)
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
    SimBattery,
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
from sim_bridge.params import SimParams


class AckResult(IntEnum):
    """MAVLink MAV_RESULT."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4
    IN_PROGRESS = 5


class LandedState(IntEnum):
    """MAVLink MAV_LANDED_STATE (EXTENDED_SYS_STATE.landed_state)."""

    UNDEFINED = 0
    ON_GROUND = 1
    IN_AIR = 2
    TAKEOFF = 3
    LANDING = 4


class SystemStatus(IntEnum):
    """MAVLink MAV_STATE (HEARTBEAT.system_status), the values the simulator uses."""

    STANDBY = 3
    ACTIVE = 4
    CRITICAL = 5


class Mode(Enum):
    """Navigation modes the simulator flies (both flavours map theirs onto these)."""

    HOLD = "hold"  # PX4 AUTO.LOITER / ArduCopter LOITER
    TAKEOFF = "takeoff"  # PX4 AUTO.TAKEOFF
    LAND = "land"
    RTL = "rtl"
    OFFBOARD = "offboard"  # PX4
    GUIDED = "guided"  # ArduCopter
    STABILIZE = "stabilize"  # ArduCopter
    DESCEND = "descend"  # PX4 failsafe without a position estimate (HEARTBEAT: AUTO.LAND)


class FailureUnit(IntEnum):
    """MAVLink FAILURE_UNIT (MAV_CMD_INJECT_FAILURE param1), the units the simulator knows."""

    SENSOR_GPS = 4
    SENSOR_DISTANCE_SENSOR = 7
    SYSTEM_BATTERY = 100
    SYSTEM_RC_SIGNAL = 104
    SYSTEM_MAVLINK_SIGNAL = 105


class FailureType(IntEnum):
    """MAVLink FAILURE_TYPE (MAV_CMD_INJECT_FAILURE param2)."""

    OK = 0
    OFF = 1
    STUCK = 2
    GARBAGE = 3
    WRONG = 4
    SLOW = 5
    DELAYED = 6
    INTERMITTENT = 7


MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2
MAV_TYPE_GCS = 6

_PX4_MODE_CODES: dict[Mode, tuple[int, int]] = {
    Mode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    Mode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    Mode.LAND: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
    Mode.RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
    Mode.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
    Mode.DESCEND: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),  # px4_custom_mode.h: Descend is AUTO.LAND
}
_PX4_MODE_NAMES = {Mode.HOLD: "AUTO.LOITER", Mode.TAKEOFF: "AUTO.TAKEOFF",
                   Mode.LAND: "AUTO.LAND", Mode.RTL: "AUTO.RTL", Mode.OFFBOARD: "OFFBOARD",
                   Mode.DESCEND: "DESCEND"}

ARDUPILOT_MODES: dict[int, Mode] = {0: Mode.STABILIZE, 4: Mode.GUIDED, 5: Mode.HOLD,
                                    6: Mode.RTL, 9: Mode.LAND}
_ARDUPILOT_NUMBERS = {m: n for n, m in ARDUPILOT_MODES.items()}
_ARDUPILOT_NAMES = {Mode.STABILIZE: "STABILIZE", Mode.GUIDED: "GUIDED", Mode.HOLD: "LOITER",
                    Mode.RTL: "RTL", Mode.LAND: "LAND"}

#: Ranges an external setpoint must respect (else it is rejected and the last good one kept).
SETPOINT_LIMITS = {
    "position_m": 1.0e5,  # |each component|
    "velocity_mps": 50.0,  # |vector|
    "acceleration_mps2": 50.0,  # |vector|
    "yaw_rate_radps": 10.0,
    "body_rate_radps": 20.0,  # |each component|
    "quat_norm_tol": 0.1,  # | |q| - 1 |
}

#: ArduCopter GUIDED takeoff counts as complete within this of the target altitude, m.
ARDUPILOT_TAKEOFF_DONE_M = 0.1
#: Return mode: horizontal distance to home at which the descent starts, m.
RTL_HOME_RADIUS_M = 1.0

#: Modes that need a position estimate (PX4 ``mode_requirements``; ArduCopter lands without).
_PX4_POSITION_MODES = frozenset({Mode.HOLD, Mode.TAKEOFF, Mode.LAND, Mode.RTL})
_ARDUPILOT_POSITION_MODES = frozenset({Mode.GUIDED, Mode.HOLD, Mode.RTL})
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


@dataclass(frozen=True)
class SetpointResult:
    """Outcome of :meth:`Commander.on_setpoint` (setpoints get no MAVLink ack)."""

    accepted: bool
    reason: str = ""


def _wrap_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


class Commander:
    """One vehicle's commander (PX4 or ArduCopter flavour). See the module docstring.

    Telemetry properties: :attr:`armed`, :attr:`custom_mode`, :attr:`base_mode`,
    :attr:`system_status`, :attr:`landed_state`, :attr:`mode_name`, :attr:`autopilot`,
    :attr:`home_position_enu_m`, :attr:`failsafe`, :attr:`failsafe_cause`, :attr:`battery`,
    :attr:`gps_ok`, :attr:`position_valid`; STATUSTEXTs from :meth:`pop_messages`; counters
    :attr:`rejected_setpoints`, :attr:`ignored_setpoints`, :attr:`rejected_commands`,
    :attr:`last_reject_reason`. Failsafe inputs: :meth:`on_heartbeat`, :meth:`inject_failure`.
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
    # telemetry
    # ======================================================================================
    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> Mode:
        return self._mode

    @property
    def failsafe(self) -> bool:
        """True while a failsafe chose the current mode (until a user mode change or disarm)."""
        return self._failsafe

    @property
    def failsafe_cause(self) -> Cause | None:
        """What engaged the active failsafe (None without one)."""
        return self._failsafe_cause if self._failsafe else None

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

    def pop_messages(self) -> list[tuple[int, str]]:
        """STATUSTEXTs queued since the last call: ``(MAV_SEVERITY, text)``."""
        out, self._messages = self._messages, []
        return out

    def _say(self, severity: int, text: str) -> None:
        self._messages.append((int(severity), text))

    @property
    def landed(self) -> bool:
        """Land detector output."""
        return self._landed

    @property
    def autopilot(self) -> int:
        return MAV_AUTOPILOT_PX4 if self._px4 else MAV_AUTOPILOT_ARDUPILOTMEGA

    @property
    def mav_type(self) -> int:
        return MAV_TYPE_QUADROTOR

    @property
    def custom_mode(self) -> int:
        if self._px4:
            return px4_custom_mode(*_PX4_MODE_CODES[self._mode])
        return _ARDUPILOT_NUMBERS[self._mode]

    @property
    def base_mode(self) -> int:
        """HEARTBEAT base_mode: PX4 sets CUSTOM | AUTO | GUIDED | STABILIZE in its auto and
        offboard modes; ArduCopter CUSTOM | STABILIZE | MANUAL_INPUT (+ GUIDED while position
        control runs); both + SAFETY_ARMED when armed."""
        b = MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if self._px4:
            b |= (MAV_MODE_FLAG_AUTO_ENABLED | MAV_MODE_FLAG_GUIDED_ENABLED
                  | MAV_MODE_FLAG_STABILIZE_ENABLED)
        else:
            b |= MAV_MODE_FLAG_STABILIZE_ENABLED | MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
            if self._armed and self._mode in (Mode.GUIDED, Mode.HOLD, Mode.RTL, Mode.LAND):
                b |= MAV_MODE_FLAG_GUIDED_ENABLED
        if self._armed:
            b |= MAV_MODE_FLAG_SAFETY_ARMED
        return b

    @property
    def system_status(self) -> SystemStatus:
        if not self._armed:
            return SystemStatus.STANDBY
        if self._px4 and self._failsafe:
            return SystemStatus.CRITICAL
        return SystemStatus.ACTIVE

    @property
    def landed_state(self) -> LandedState:
        if self._landed:
            return LandedState.ON_GROUND
        if (self._px4 and self._mode == Mode.TAKEOFF) or self._ap_takeoff_active:
            return LandedState.TAKEOFF
        if self._mode in (Mode.LAND, Mode.DESCEND) or (
                self._mode == Mode.RTL and self._rtl_phase == "land"):
            return LandedState.LANDING
        return LandedState.IN_AIR

    @property
    def mode_name(self) -> str:
        return (_PX4_MODE_NAMES if self._px4 else _ARDUPILOT_NAMES)[self._mode]

    @property
    def home_position_enu_m(self) -> np.ndarray | None:
        """Position at arming (PX4 and ArduPilot set home there), or None before."""
        return None if self._home is None else self._home.copy()

    def setpoint_age_s(self, t_s: float) -> float:
        """Age of the newest accepted external setpoint (inf if none)."""
        return math.inf if self._sp_t is None else t_s - self._sp_t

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

    def _mode_label(self, mode: Mode) -> str:
        return (_PX4_MODE_NAMES if self._px4 else _ARDUPILOT_NAMES).get(mode, mode.value)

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
    # setpoints
    # ======================================================================================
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

    def _stopping_point(self, vehicle: VehicleStateView) -> np.ndarray:
        p = vehicle.position_enu_m.copy()
        if self._landed:
            return p
        acc = (float(self.params["MPC_ACC_HOR"]) if self._px4
               else float(self.params["WPNAV_ACCEL"]) / 100.0)
        vxy = vehicle.velocity_enu_mps[:2]
        p[:2] += vxy * np.linalg.norm(vxy) / (2.0 * acc)
        return p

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

    def _offboard_loss(self, t_s: float, vehicle: VehicleStateView) -> None:
        act = int(self.params["COM_OBL_RC_ACT"])
        action = {3: Action.RTL, 4: Action.LAND, 6: Action.TERMINATE,
                  7: Action.DISARM}.get(act, Action.HOLD)
        if action in (Action.TERMINATE, Action.DISARM):
            self._say(CRITICAL, failsafe_text(Cause.OFFBOARD_LOSS, action))
            self._do_disarm()
            return
        self._engage(t_s, vehicle, Cause.OFFBOARD_LOSS, action)

    # --- failsafes -------------------------------------------------------------------------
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

    # ======================================================================================
    # setpoint generation
    # ======================================================================================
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

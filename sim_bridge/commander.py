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
  failsafe chose when setpoints resume (PX4 changes the user intention).

ArduCopter flavour (``autopilot=3``): boot STABILIZE(0), disarmed; modes GUIDED(4), LOITER(5),
RTL(6), LAND(9); unknown or unsupported mode numbers, failed arming/takeoff: FAILED (ArduPilot's
MAV_RESULT for these). Setpoints are used only in GUIDED (no proof of life needed); velocity,
acceleration and attitude setpoints time out after ``GUID_TIMEOUT`` (then hold the stopping
point). NAV_TAKEOFF needs GUIDED or LOITER, armed, landed and a positive altitude (param7,
relative). LAND and RTL disarm on landing; ``DISARM_DELAY`` disarms on the ground otherwise.
The simulator has no RC: STABILIZE in the air acts as a radio failsafe and switches to LAND.

Frames: ENU positions (m) relative to the simulator origin, the ground is ``z = 0``; yaw ENU.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import Enum, IntEnum

import numpy as np

from sim_bridge.dynamics import VehicleStateView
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


# MAV_MODE_FLAG bits
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128

MAV_AUTOPILOT_ARDUPILOTMEGA = 3
MAV_AUTOPILOT_PX4 = 12
MAV_TYPE_QUADROTOR = 2

# PX4 custom main modes and AUTO sub modes (px4_custom_mode.h)
PX4_MAIN_MANUAL = 1
PX4_MAIN_ALTCTL = 2
PX4_MAIN_POSCTL = 3
PX4_MAIN_AUTO = 4
PX4_MAIN_ACRO = 5
PX4_MAIN_OFFBOARD = 6
PX4_MAIN_STABILIZED = 7
PX4_SUB_AUTO_READY = 1
PX4_SUB_AUTO_TAKEOFF = 2
PX4_SUB_AUTO_LOITER = 3
PX4_SUB_AUTO_MISSION = 4
PX4_SUB_AUTO_RTL = 5
PX4_SUB_AUTO_LAND = 6


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 main/sub mode: ``(main << 16) | (sub << 24)``."""
    return (main << 16) | (sub << 24)


_PX4_MODE_CODES: dict[Mode, tuple[int, int]] = {
    Mode.HOLD: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER),
    Mode.TAKEOFF: (PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF),
    Mode.LAND: (PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND),
    Mode.RTL: (PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL),
    Mode.OFFBOARD: (PX4_MAIN_OFFBOARD, 0),
}
_PX4_MODE_NAMES = {Mode.HOLD: "AUTO.LOITER", Mode.TAKEOFF: "AUTO.TAKEOFF",
                   Mode.LAND: "AUTO.LAND", Mode.RTL: "AUTO.RTL", Mode.OFFBOARD: "OFFBOARD"}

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
    :attr:`home_position_enu_m`; counters :attr:`rejected_setpoints`,
    :attr:`ignored_setpoints`, :attr:`rejected_commands`, :attr:`last_reject_reason`.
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
        self._rtl_phase = "climb"
        self._rtl_alt = 0.0
        self._rtl_climb_xy = np.zeros(2)
        self._guided_hold: tuple[np.ndarray, float] | None = None

        self._failsafe = False
        self._failsafe_since: float | None = None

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
        if self._mode == Mode.LAND or (self._mode == Mode.RTL and self._rtl_phase == "land"):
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
        self._armed = True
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
        self._failsafe = False
        self._failsafe_since = None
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
        """MAV_CMD_NAV_LAND: Land mode at the current position (always accepted)."""
        self._set_mode(Mode.LAND, user=True)
        return AckResult.ACCEPTED

    def return_to_launch(self, t_s: float) -> AckResult:
        """MAV_CMD_NAV_RETURN_TO_LAUNCH: Return mode."""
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
        self._set_mode(mode, user=True)
        return AckResult.ACCEPTED

    def _set_mode(self, mode: Mode, user: bool = False) -> None:
        if user:
            self._failsafe = False
            self._failsafe_since = None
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
    # the periodic update
    # ======================================================================================
    def update(self, t_s: float, vehicle: VehicleStateView) -> ControllerSetpoint:
        """Run detectors and transitions at time ``t_s``; return the kernel setpoint."""
        self._last_state = vehicle
        self._update_land_detector(t_s, vehicle)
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
        elif mode == Mode.LAND:
            self._land_xy = vehicle.position_enu_m[:2].copy()
            self._land_yaw = vehicle.yaw_rad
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
        if self._px4:
            if self._mode == Mode.OFFBOARD and not self._offboard_fresh(t_s):
                self._offboard_loss(t_s, vehicle)
            if self._failsafe and self._mode == Mode.HOLD:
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
        if act in (6, 7):  # Terminate / Disarm
            self._do_disarm()
            return
        mode = {3: Mode.RTL, 4: Mode.LAND}.get(act, Mode.HOLD)
        self._set_mode(mode)
        self._enter_mode(t_s, vehicle)
        self._entry_pending = False
        self._failsafe = True
        self._failsafe_since = t_s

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
        speed = self._descent_speed(vehicle.position_enu_m[2])
        return ControllerSetpoint.trajectory(
            position_enu_m=[self._land_xy[0], self._land_xy[1], np.nan],
            velocity_enu_mps=[np.nan, np.nan, -speed], yaw_rad=self._land_yaw,
            mask=M_POS_XY | M_VEL_Z | M_YAW,
        ).with_limits(vz_dn_max_mps=speed)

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

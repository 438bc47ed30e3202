"""Small types and MAVLink numbers of the commander (:mod:`sim_bridge.commander` re-exports
them): command results, landed state, system status, navigation modes, failure injection and
the outcome of an external setpoint."""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum, IntEnum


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


@dataclass(frozen=True)
class SetpointResult:
    """Outcome of :meth:`Commander.on_setpoint` (setpoints get no MAVLink ack)."""

    accepted: bool
    reason: str = ""

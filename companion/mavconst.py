"""MAVLink numbers the companion and the simulator share: PX4's custom modes (main and AUTO sub
modes, ``px4_custom_mode.h``), ArduCopter's mode numbers, the names ground stations show for
them, HEARTBEAT mode flags and the setpoint type-mask bits. One definition for both sides."""

from __future__ import annotations

# HEARTBEAT base_mode bits (MAV_MODE_FLAG)
MAV_MODE_FLAG_CUSTOM_MODE_ENABLED = 1
MAV_MODE_FLAG_AUTO_ENABLED = 4
MAV_MODE_FLAG_GUIDED_ENABLED = 8
MAV_MODE_FLAG_STABILIZE_ENABLED = 16
MAV_MODE_FLAG_MANUAL_INPUT_ENABLED = 64
MAV_MODE_FLAG_SAFETY_ARMED = 128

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

# ArduCopter flight modes (the HEARTBEAT's custom_mode)
ARDU_STABILIZE, ARDU_GUIDED, ARDU_LOITER, ARDU_RTL, ARDU_LAND = 0, 4, 5, 6, 9

#: The names QGroundControl shows.
PX4_MAIN_MODES = {
    1: "MANUAL",
    2: "ALTCTL",
    3: "POSCTL",
    4: "AUTO",
    5: "ACRO",
    6: "OFFBOARD",
    7: "STABILIZED",
    8: "RATTITUDE",
}
PX4_AUTO_SUB_MODES = {
    1: "READY",
    2: "TAKEOFF",
    3: "LOITER",
    4: "MISSION",
    5: "RTL",
    6: "LAND",
    8: "FOLLOW_TARGET",
    9: "PRECLAND",
}
ARDUCOPTER_MODES = {
    0: "STABILIZE",
    1: "ACRO",
    2: "ALT_HOLD",
    3: "AUTO",
    4: "GUIDED",
    5: "LOITER",
    6: "RTL",
    7: "CIRCLE",
    9: "LAND",
    16: "POSHOLD",
    17: "BRAKE",
    21: "SMART_RTL",
}

# SET_POSITION_TARGET_LOCAL_NED type_mask bits (a set bit means "ignore")
TM_X, TM_Y, TM_Z = 1, 2, 4
TM_VX, TM_VY, TM_VZ = 8, 16, 32
TM_AX, TM_AY, TM_AZ = 64, 128, 256
TM_FORCE = 512
TM_YAW = 1024
TM_YAW_RATE = 2048
TM_POSITION = TM_X | TM_Y | TM_Z
TM_VELOCITY = TM_VX | TM_VY | TM_VZ
TM_ACCELERATION = TM_AX | TM_AY | TM_AZ
# SET_ATTITUDE_TARGET type_mask bits
ATM_ROLL_RATE, ATM_PITCH_RATE, ATM_YAW_RATE = 1, 2, 4
ATM_THRUST_BODY = 32
ATM_THROTTLE = 64
ATM_ATTITUDE = 128


def px4_custom_mode(main: int, sub: int = 0) -> int:
    """HEARTBEAT ``custom_mode`` of a PX4 main/sub mode: ``(main << 16) | (sub << 24)``."""
    return (main << 16) | (sub << 24)


def px4_main_sub(custom_mode: int) -> tuple[int, int]:
    """A PX4 HEARTBEAT ``custom_mode`` as (main mode, sub mode)."""
    return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF


def mode_name(flavour: str, custom_mode: int) -> str:
    """The autopilot's mode by the name its ground station shows (``AUTO.LOITER``, ``GUIDED``)."""
    if flavour == "ardupilot":
        return ARDUCOPTER_MODES.get(custom_mode, f"mode {custom_mode}")
    main, sub = px4_main_sub(custom_mode)
    name = PX4_MAIN_MODES.get(main, f"main {main}")
    if main == PX4_MAIN_AUTO:
        name += "." + PX4_AUTO_SUB_MODES.get(sub, str(sub))
    return name

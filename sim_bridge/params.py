"""The simulated autopilot's own parameters, with PX4 (or ArduPilot) names, types and defaults.

Each vehicle of the simulator owns one :class:`SimParams`. The later MAVLink parameter protocol
(PARAM_REQUEST_READ / PARAM_REQUEST_LIST / PARAM_SET / PARAM_VALUE) serves exactly this table:

- ``name``: at most 16 characters (MAVLink ``param_id``), PX4's name where PX4 has one;
- ``type``: the MAVLink ``MAV_PARAM_TYPE`` (REAL32 = 9, INT32 = 6, ...) PX4 declares for it;
- ``default``: PX4's default (checked against the PX4-Autopilot parameter YAML/C files), except
  where this airframe overrides it the way a PX4 airframe file does (marked "airframe" below);
- ``min``/``max``: PX4's metadata range; :meth:`SimParams.set` refuses values outside it.

REAL32 values are stored rounded to float32, so a client that writes a value and compares the
echoed PARAM_VALUE bit-for-bit (MAVSDK ``set_takeoff_altitude``) sees the same number.

Units follow PX4: metres, seconds, m/s, degrees where PX4 uses degrees (converted to radians by
:func:`sim_bridge.flight_stack.gains_from_params`). Frames: PX4's parameters are frame-free
magnitudes, so nothing here depends on NED vs ENU.

Parameters named ``SIM_*`` are this simulator's own (PX4 has no equivalent).
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from enum import IntEnum

import numpy as np


class ParamType(IntEnum):
    """MAVLink MAV_PARAM_TYPE values."""

    UINT8 = 1
    INT8 = 2
    UINT16 = 3
    INT16 = 4
    UINT32 = 5
    INT32 = 6
    REAL32 = 9


_INT_TYPES = {
    ParamType.UINT8: (0, 255),
    ParamType.INT8: (-128, 127),
    ParamType.UINT16: (0, 65535),
    ParamType.INT16: (-32768, 32767),
    ParamType.UINT32: (0, 2**32 - 1),
    ParamType.INT32: (-(2**31), 2**31 - 1),
}


class ParamError(ValueError):
    """Unknown parameter name, value of the wrong kind, or value outside the parameter's range."""


@dataclass(frozen=True)
class ParamSpec:
    """One parameter's metadata (the PX4 metadata fields the simulator honours)."""

    name: str
    type: ParamType
    default: float
    min: float
    max: float
    unit: str = ""
    description: str = ""

    @property
    def is_integer(self) -> bool:
        return self.type != ParamType.REAL32


def _f(name: str, default: float, lo: float, hi: float, unit: str, desc: str) -> ParamSpec:
    return ParamSpec(name, ParamType.REAL32, default, lo, hi, unit, desc)


def _i(
    name: str, default: int, lo: int, hi: int, unit: str, desc: str, t: ParamType = ParamType.INT32
) -> ParamSpec:
    return ParamSpec(name, t, default, lo, hi, unit, desc)


#: PX4 flavour. Order is the PARAM_REQUEST_LIST index order.
PX4_PARAM_SPECS: tuple[ParamSpec, ...] = (
    _i("MAV_SYS_ID", 1, 1, 250, "", "MAVLink system id (instance i uses i+1)"),
    # --- commander -------------------------------------------------------------------------
    _f("MIS_TAKEOFF_ALT", 2.5, 0.0, 80.0, "m", "Takeoff altitude above home (AUTO.TAKEOFF)"),
    _f(
        "NAV_MC_ALT_RAD",
        0.8,
        0.05,
        200.0,
        "m",
        "Altitude acceptance radius: takeoff counts as reached within it, then Hold",
    ),
    _f(
        "COM_OF_LOSS_T",
        1.0,
        0.0,
        60.0,
        "s",
        "Offboard is available while the newest setpoint is younger than this; loss after it",
    ),
    _i(
        "COM_OBL_RC_ACT",
        0,
        0,
        7,
        "",
        "Offboard loss action: 0 Position (no RC in sim: Hold), 1 Altitude (Hold), "
        "2 Stabilized (Hold), 3 Return, 4 Land, 5 Hold, 6 Terminate, 7 Disarm",
    ),
    _f(
        "COM_DISARM_LAND",
        2.0,
        -1.0,
        20.0,
        "s",
        "Auto-disarm this long after landing (<= 0 disables)",
    ),
    _f(
        "COM_DISARM_PRFLT",
        10.0,
        -1.0,
        20.0,
        "s",
        "Auto-disarm this long after arming without taking off (<= 0 disables)",
    ),
    _f(
        "LNDMC_TRIG_TIME",
        1.0,
        0.1,
        10.0,
        "s",
        "Land detector: ground contact held this long counts as landed",
    ),
    _f(
        "SIM_OBL_LAND_T",
        -1.0,
        -1.0,
        3600.0,
        "s",
        "Sim only: after an offboard-loss Hold failsafe, switch to Land after this long "
        "(< 0: hold until commanded, as PX4)",
    ),
    _f("RTL_RETURN_ALT", 60.0, 0.0, 150.0, "m", "Return mode: climb to this height above home"),
    # --- failsafes (sim_bridge.failsafe) ----------------------------------------------------
    _f(
        "COM_FAIL_ACT_T",
        5.0,
        0.0,
        25.0,
        "s",
        "Hold this long before a delayed failsafe action (Return/Land) starts (0: at once)",
    ),
    _i(
        "COM_LOW_BAT_ACT",
        0,
        0,
        3,
        "",
        "Battery failsafe: 0 Warning, 2 Land at critical, 3 Return at critical and Land at "
        "emergency (1: legacy Return, which PX4 still maps)",
    ),
    _f("BAT_LOW_THR", 0.15, 0.12, 0.5, "norm", "Battery low warning below this remaining"),
    _f("BAT_CRIT_THR", 0.07, 0.05, 0.25, "norm", "Battery critical below this remaining"),
    _f("BAT_EMERGEN_THR", 0.05, 0.03, 0.1, "norm", "Battery emergency below this remaining"),
    _f(
        "SIM_BAT_DRAIN",
        60.0,
        1.0,
        86400.0,
        "s",
        "Sim (PX4 SITL battery simulator): armed time to drain from full to empty",
    ),
    _f(
        "SIM_BAT_MIN_PCT",
        50.0,
        0.0,
        100.0,
        "%",
        "Sim (PX4 SITL battery simulator): the drain stops at this remaining charge",
    ),
    _i(
        "GF_ACTION",
        2,
        0,
        5,
        "",
        "Geofence action: 0 None, 1 Warning, 2 Hold, 3 Return, 4 Terminate, 5 Land",
    ),
    _f(
        "GF_MAX_HOR_DIST",
        0.0,
        0.0,
        10000.0,
        "m",
        "Geofence: horizontal distance from home (0: off)",
    ),
    _f("GF_MAX_VER_DIST", 0.0, 0.0, 10000.0, "m", "Geofence: height above home (0: off)"),
    _i(
        "NAV_DLL_ACT",
        0,
        0,
        6,
        "",
        "GCS link loss action: 0 Disabled, 1 Hold, 2 Return, 3 Land, 5 Terminate, 6 Disarm",
    ),
    _i("COM_DL_LOSS_T", 10, 5, 300, "s", "GCS link lost after this long without a GCS HEARTBEAT"),
    _i(
        "COM_DLL_EXCEPT",
        0,
        0,
        7,
        "",
        "GCS link loss ignored in: bit 0 Mission, bit 1 Hold, bit 2 Offboard",
    ),
    _i(
        "EKF2_NOAID_TOUT",
        5000000,
        500000,
        10000000,
        "us",
        "Dead reckoning after the last GPS fusion before the position estimate is invalid",
    ),
    _i(
        "SYS_FAILURE_EN",
        0,
        0,
        1,
        "",
        "Accept MAV_CMD_INJECT_FAILURE (0: DENIED). PX4 SITL's rcS sets 1; PX4's default is 0",
    ),
    # --- multicopter position control: limits ---------------------------------------------
    _f("MPC_XY_VEL_MAX", 12.0, 0.0, 20.0, "m/s", "Maximum horizontal velocity"),
    _f("MPC_Z_VEL_MAX_UP", 3.0, 0.5, 8.0, "m/s", "Maximum ascent velocity"),
    _f("MPC_Z_VEL_MAX_DN", 1.5, 0.5, 4.0, "m/s", "Maximum descent velocity"),
    _f("MPC_Z_V_AUTO_UP", 3.0, 0.5, 8.0, "m/s", "Ascent velocity in autonomous modes"),
    _f("MPC_Z_V_AUTO_DN", 1.5, 0.5, 4.0, "m/s", "Descent velocity in autonomous modes"),
    _f("MPC_XY_CRUISE", 5.0, 3.0, 20.0, "m/s", "Horizontal velocity in autonomous modes"),
    _f(
        "MPC_ACC_HOR",
        3.0,
        2.0,
        15.0,
        "m/s^2",
        "Horizontal acceleration in autonomous modes (Hold stopping point)",
    ),
    _f("MPC_TILTMAX_AIR", 45.0, 20.0, 89.0, "deg", "Maximum tilt angle in air"),
    _f("MPC_LAND_SPEED", 0.7, 0.6, 4.0, "m/s", "Landing descent rate (below MPC_LAND_ALT2)"),
    _f(
        "MPC_LAND_ALT1",
        10.0,
        0.0,
        122.0,
        "m",
        "Above this height landing descends at MPC_Z_V_AUTO_DN",
    ),
    _f(
        "MPC_LAND_ALT2",
        5.0,
        0.0,
        122.0,
        "m",
        "Below this height landing descends at MPC_LAND_SPEED",
    ),
    _f("MPC_TKO_SPEED", 1.5, 1.0, 5.0, "m/s", "Takeoff climb rate"),
    _f("MPC_THR_MIN", 0.12, 0.05, 0.5, "norm", "Minimum collective thrust in climb-rate modes"),
    _f("MPC_THR_MAX", 1.0, 0.0, 1.0, "norm", "Maximum collective thrust in climb-rate modes"),
    _f(
        "MPC_THR_XY_MARG",
        0.3,
        0.0,
        0.5,
        "norm",
        "Horizontal thrust margin kept when vertical thrust saturates",
    ),
    # --- multicopter position control: gains ----------------------------------------------
    _f("MPC_XY_P", 0.95, 0.0, 2.0, "1/s", "Horizontal position P gain"),
    _f("MPC_Z_P", 1.0, 0.1, 1.5, "1/s", "Vertical position P gain"),
    _f("MPC_XY_VEL_P_ACC", 1.8, 1.2, 5.0, "1/s", "Horizontal velocity P gain"),
    _f("MPC_XY_VEL_I_ACC", 0.4, 0.0, 60.0, "1/s^2", "Horizontal velocity I gain"),
    _f("MPC_XY_VEL_D_ACC", 0.2, 0.1, 2.0, "", "Horizontal velocity D gain"),
    _f("MPC_Z_VEL_P_ACC", 4.0, 2.0, 15.0, "1/s", "Vertical velocity P gain"),
    _f("MPC_Z_VEL_I_ACC", 2.0, 0.2, 3.0, "1/s^2", "Vertical velocity I gain"),
    _f("MPC_Z_VEL_D_ACC", 0.0, 0.0, 2.0, "", "Vertical velocity D gain"),
    _f("MPC_VELD_LP", 5.0, 0.0, 10.0, "Hz", "Velocity-derivative low-pass cutoff"),
    # --- multicopter attitude control -----------------------------------------------------
    _f("MC_ROLL_P", 6.5, 0.0, 12.0, "1/s", "Roll attitude P gain"),
    _f("MC_PITCH_P", 6.5, 0.0, 12.0, "1/s", "Pitch attitude P gain"),
    _f("MC_YAW_P", 2.8, 0.0, 5.0, "1/s", "Yaw attitude P gain"),
    _f("MC_YAW_WEIGHT", 0.4, 0.0, 1.0, "", "Yaw weight in the reduced-attitude error"),
    _f("MC_ROLLRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Maximum roll rate"),
    _f("MC_PITCHRATE_MAX", 220.0, 0.0, 1800.0, "deg/s", "Maximum pitch rate"),
    _f("MC_YAWRATE_MAX", 200.0, 0.0, 1800.0, "deg/s", "Maximum yaw rate"),
    # --- multicopter rate control (torque normalised: 1 = the axis' full authority) -------
    _f("MC_ROLLRATE_P", 0.15, 0.01, 0.5, "", "Roll rate P gain"),
    _f("MC_ROLLRATE_I", 0.2, 0.0, 1.5, "", "Roll rate I gain"),
    _f("MC_ROLLRATE_D", 0.003, 0.0, 0.01, "", "Roll rate D gain"),
    _f("MC_ROLLRATE_FF", 0.0, 0.0, 1.5, "", "Roll rate feed-forward"),
    _f("MC_RR_INT_LIM", 0.3, 0.0, 1.0, "", "Roll rate integrator limit"),
    _f("MC_PITCHRATE_P", 0.15, 0.01, 0.6, "", "Pitch rate P gain"),
    _f("MC_PITCHRATE_I", 0.2, 0.0, 1.5, "", "Pitch rate I gain"),
    _f("MC_PITCHRATE_D", 0.003, 0.0, 0.01, "", "Pitch rate D gain"),
    _f("MC_PITCHRATE_FF", 0.0, 0.0, 1.5, "", "Pitch rate feed-forward"),
    _f("MC_PR_INT_LIM", 0.3, 0.0, 1.0, "", "Pitch rate integrator limit"),
    # airframe: PX4's generic 0.2 / 0.1 leave this vehicle's yaw loop under-damped (its yaw
    # authority 2 k_d w_max^2 = 0.25 N m is small against Izz), so the airframe raises them.
    _f("MC_YAWRATE_P", 0.6, 0.0, 1.0, "", "Yaw rate P gain (airframe; PX4 generic 0.2)"),
    _f("MC_YAWRATE_I", 0.3, 0.0, 1.0, "", "Yaw rate I gain (airframe; PX4 generic 0.1)"),
    _f("MC_YAWRATE_D", 0.0, 0.0, 0.01, "", "Yaw rate D gain"),
    _f("MC_YAWRATE_FF", 0.0, 0.0, 1.5, "", "Yaw rate feed-forward"),
    _f("MC_YR_INT_LIM", 0.3, 0.0, 1.0, "", "Yaw rate integrator limit"),
    _f("IMU_DGYRO_CUTOFF", 30.0, 0.0, 1000.0, "Hz", "Angular-acceleration (D-term) low-pass"),
    _f(
        "SIM_THR_IDLE",
        0.05,
        0.0,
        0.3,
        "norm",
        "Sim only: collective thrust while armed on the ground (motor idle)",
    ),
)

#: ArduCopter flavour: the parameters its commander honours (ArduPilot names, types, units).
ARDUPILOT_PARAM_SPECS: tuple[ParamSpec, ...] = (
    _i("SYSID_THISMAV", 1, 1, 255, "", "MAVLink system id", ParamType.INT16),
    _f(
        "GUID_TIMEOUT",
        3.0,
        0.1,
        5.0,
        "s",
        "GUIDED: velocity/acceleration/attitude targets time out after this long (then hold)",
    ),
    _i(
        "DISARM_DELAY",
        10,
        0,
        127,
        "s",
        "Auto-disarm after this long on the ground with throttle low (0 disables)",
        ParamType.INT16,
    ),
    _i("RTL_ALT", 1500, 200, 300000, "cm", "RTL: return altitude above home"),
    _i("LAND_SPEED", 50, 30, 200, "cm/s", "LAND: final descent speed", ParamType.INT16),
    _i(
        "LAND_ALT_LOW",
        1000,
        100,
        10000,
        "cm",
        "LAND: above this height descend at WPNAV_SPEED_DN",
        ParamType.INT16,
    ),
    _i("ANGLE_MAX", 3000, 1000, 8000, "cdeg", "Maximum lean angle", ParamType.INT16),
    _f("WPNAV_SPEED", 1000.0, 10.0, 2000.0, "cm/s", "Horizontal speed in auto modes"),
    _f("WPNAV_SPEED_UP", 250.0, 10.0, 1000.0, "cm/s", "Climb speed in auto modes and takeoff"),
    _f("WPNAV_SPEED_DN", 150.0, 10.0, 500.0, "cm/s", "Descent speed in auto modes"),
    _f("WPNAV_ACCEL", 250.0, 50.0, 500.0, "cm/s^2", "Horizontal acceleration (stopping point)"),
    _f(
        "LNDMC_TRIG_TIME",
        1.0,
        0.1,
        10.0,
        "s",
        "Sim: land detector trigger time (ArduCopter's fixed LAND_DETECTOR_TRIGGER_SEC)",
    ),
    _i(
        "GUID_OPTIONS",
        0,
        0,
        255,
        "",
        "GUIDED options bitmask; bit 3 (8): SET_ATTITUDE_TARGET thrust is thrust, not climb rate",
    ),
    # --- failsafes (sim_bridge.failsafe) ----------------------------------------------------
    _i("BATT_CAPACITY", 3300, 0, 1000000, "mAh", "Battery capacity"),
    _f(
        "BATT_LOW_MAH",
        0.0,
        0.0,
        1000000.0,
        "mAh",
        "Battery low failsafe below this remaining capacity (0: off)",
    ),
    _f(
        "BATT_CRT_MAH",
        0.0,
        0.0,
        1000000.0,
        "mAh",
        "Battery critical failsafe below this remaining capacity (0: off)",
    ),
    _i(
        "BATT_FS_LOW_ACT",
        0,
        0,
        7,
        "",
        "Low battery action: 0 None, 1 Land, 2 RTL, 3 SmartRTL or RTL, 4 SmartRTL or Land, "
        "5 Terminate, 6 DO_LAND_START or RTL, 7 Brake or Land",
        ParamType.INT8,
    ),
    _i(
        "BATT_FS_CRT_ACT",
        0,
        0,
        7,
        "",
        "Critical battery action (values as BATT_FS_LOW_ACT)",
        ParamType.INT8,
    ),
    _f(
        "SIM_BAT_DRAIN",
        60.0,
        1.0,
        86400.0,
        "s",
        "Sim only: armed time to drain from full to empty (PX4 SITL's battery model)",
    ),
    _f("SIM_BAT_MIN_PCT", 50.0, 0.0, 100.0, "%", "Sim only: the drain stops at this charge"),
    _i("FENCE_ENABLE", 0, 0, 1, "", "Fence enabled", ParamType.INT8),
    _i(
        "FENCE_TYPE",
        7,
        0,
        15,
        "",
        "Fence types: bit 0 max altitude, bit 1 circle around home (2, 3: not simulated)",
        ParamType.INT8,
    ),
    _i(
        "FENCE_ACTION",
        1,
        0,
        5,
        "",
        "Fence action: 0 Report only, 1 RTL or Land, 2 Always Land, 3 SmartRTL or RTL or Land, "
        "4 Brake or Land, 5 SmartRTL or Land",
        ParamType.INT8,
    ),
    _f("FENCE_ALT_MAX", 100.0, 10.0, 1000.0, "m", "Fence: maximum height above home"),
    _f("FENCE_RADIUS", 300.0, 30.0, 10000.0, "m", "Fence: circle radius around home"),
    _i(
        "FS_GCS_ENABLE",
        0,
        0,
        7,
        "",
        "GCS failsafe: 0 Disabled, 1 RTL, 2 RTL or continue mission, 3 SmartRTL or RTL, "
        "4 SmartRTL or Land, 5 Land, 6 DO_LAND_START or RTL, 7 Brake or Land",
        ParamType.INT8,
    ),
    _f("FS_GCS_TIMEOUT", 5.0, 2.0, 120.0, "s", "GCS failsafe after this long without SYSID_MYGCS"),
    _i(
        "SYSID_MYGCS",
        255,
        1,
        255,
        "",
        "The GCS's system id (its HEARTBEATs count)",
        ParamType.INT16,
    ),
    _i(
        "FS_EKF_ACTION",
        1,
        1,
        3,
        "",
        "EKF failsafe: 1 Land, 2 AltHold, 3 Land even in Stabilize",
        ParamType.INT8,
    ),
    _f("FS_EKF_THRESH", 0.8, 0.0, 1.0, "", "EKF failsafe variance threshold (0: off)"),
    _f(
        "SIM_POS_LOSS_T",
        5.0,
        0.5,
        60.0,
        "s",
        "Sim only: dead reckoning after GPS loss before the EKF position is lost",
    ),
    _f("SIM_THR_IDLE", 0.05, 0.0, 0.3, "norm", "Sim only: collective thrust at ground idle"),
)

_TABLES = {"px4": PX4_PARAM_SPECS, "ardupilot": ARDUPILOT_PARAM_SPECS}


def _check_table(specs: tuple[ParamSpec, ...]) -> None:
    names = [s.name for s in specs]
    if len(set(names)) != len(names):
        raise AssertionError("duplicate parameter names")
    for s in specs:
        if len(s.name) > 16:
            raise AssertionError(f"{s.name}: longer than 16 characters")
        if not (s.min <= s.default <= s.max):
            raise AssertionError(f"{s.name}: default {s.default} outside [{s.min}, {s.max}]")


for _t in _TABLES.values():
    _check_table(_t)


def _as_float32(v: float) -> float:
    return float(np.float32(v))


class SimParams:
    """One vehicle's parameter set: typed, range-checked get/set by name or index.

    ``version`` increases on every successful :meth:`set`, so the flight stack can tell when to
    rebuild its gains.
    """

    def __init__(self, flavour: str = "px4", overrides: dict[str, float] | None = None) -> None:
        if flavour not in _TABLES:
            raise ParamError(f"unknown flavour {flavour!r}; expected one of {sorted(_TABLES)}")
        self.flavour = flavour
        self._specs = {s.name: s for s in _TABLES[flavour]}
        self._order = [s.name for s in _TABLES[flavour]]
        self._values: dict[str, float | int] = {
            s.name: (int(s.default) if s.is_integer else _as_float32(s.default))
            for s in _TABLES[flavour]
        }
        self.version = 0
        for k, v in (overrides or {}).items():
            self.set(k, v)

    # --- lookup --------------------------------------------------------------------------
    def __contains__(self, name: object) -> bool:
        return name in self._specs

    def __getitem__(self, name: str) -> float | int:
        return self.get(name)

    def __len__(self) -> int:
        return len(self._order)

    def __iter__(self) -> Iterator[str]:
        return iter(self._order)

    def names(self) -> list[str]:
        return list(self._order)

    def spec(self, name: str) -> ParamSpec:
        try:
            return self._specs[name]
        except KeyError:
            raise ParamError(f"unknown parameter {name!r}") from None

    def index(self, name: str) -> int:
        """PARAM_REQUEST_LIST index of ``name``."""
        self.spec(name)
        return self._order.index(name)

    def name_at(self, index: int) -> str:
        if not 0 <= index < len(self._order):
            raise ParamError(f"parameter index {index} out of range 0..{len(self._order) - 1}")
        return self._order[index]

    def get(self, name: str) -> float | int:
        """Value of ``name``: ``int`` for integer types, float32-rounded ``float`` for REAL32."""
        self.spec(name)
        return self._values[name]

    def set(self, name: str, value: float | int) -> float | int:
        """Set ``name`` after type and range checks; returns the stored value.

        Integer parameters accept integral floats (``3.0``) but not ``3.5``. Raises
        :class:`ParamError` (and leaves the value unchanged) on any violation.
        """
        s = self.spec(name)
        try:
            v = float(value)
        except (TypeError, ValueError) as exc:
            raise ParamError(f"{name}: value {value!r} is not a number") from exc
        if not np.isfinite(v):
            raise ParamError(f"{name}: value {v} is not finite")
        if s.is_integer:
            if v != round(v):
                raise ParamError(f"{name}: integer parameter, got {v}")
            v_int = int(round(v))
            lo, hi = _INT_TYPES[s.type]
            if not (lo <= v_int <= hi):
                raise ParamError(f"{name}: {v_int} does not fit {s.type.name}")
            stored: float | int = v_int
        else:
            stored = _as_float32(v)
        # range check on the stored value, with float32 slack on the bounds
        tol = 0.0 if s.is_integer else 1e-6 * max(1.0, abs(s.min), abs(s.max))
        if not (s.min - tol <= float(stored) <= s.max + tol):
            raise ParamError(
                f"{name}: {float(stored)} outside [{s.min}, {s.max}] {s.unit}".rstrip()
            )
        self._values[name] = stored
        self.version += 1
        return stored

    def items(self) -> list[tuple[str, float | int]]:
        return [(n, self._values[n]) for n in self._order]

    def as_dict(self) -> dict[str, float | int]:
        return dict(self.items())

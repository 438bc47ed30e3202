"""Failsafe sources of the simulated autopilot: battery, geofence, position estimate, GCS link.

Pure logic (no clock, no I/O): :class:`sim_bridge.commander.Commander` owns one
:class:`SimBattery` and asks the functions here which :class:`Action` a failsafe source calls
for; it then makes the mode change itself (a companion sees "someone else changed the mode").

PX4 flavour, as PX4 v1.14 does it (commander ``failsafe/failsafe.cpp`` and ``framework.cpp``,
navigator ``geofence.cpp``, the SITL ``battery_simulator``, EKF2):

- actions are ordered by severity as PX4's ``failsafe_action_t`` numbers them (None 0, Warn 1,
  Hold 5, Return 6, Land 7, Descend 8, Disarm 9, Terminate 10); a worse action replaces a
  milder one, never the reverse;
- battery: ``COM_LOW_BAT_ACT`` 0 Warning, 2 Land, 3 Return at critical then Land at emergency
  (1, a legacy Return, still maps to Return at both levels). Low is always only a warning.
  The warning level is remaining charge below ``BAT_LOW_THR`` / ``BAT_CRIT_THR`` /
  ``BAT_EMERGEN_THR`` (strictly below, as PX4's battery library) and, while armed, only rises;
- geofence: ``GF_ACTION`` 0 None, 1 Warning, 2 Hold, 3 Return, 4 Terminate, 5 Land (PX4's
  default 2), breached when the horizontal distance to home exceeds ``GF_MAX_HOR_DIST`` or the
  height above home exceeds ``GF_MAX_VER_DIST`` (0 switches either check off, PX4's default);
- GCS link: ``NAV_DLL_ACT`` 0 Disabled (PX4's default), 1 Hold, 2 Return, 3 Land, 5 Terminate,
  6 Disarm, after ``COM_DL_LOSS_T`` without a GCS HEARTBEAT, and only once a GCS has been heard;
- Return, Land and Descend chosen by the battery, geofence or GCS failsafes first hold for
  ``COM_FAIL_ACT_T`` (PX4's "Failsafe activated: entering Hold for N seconds"); Hold,
  Terminate, Disarm and the position-loss fallback act at once.

ArduCopter flavour (``BATT_FS_LOW_ACT`` / ``BATT_FS_CRT_ACT``, ``FENCE_ACTION``,
``FS_GCS_ENABLE``, ``FS_EKF_ACTION``): SmartRTL, Brake, AltHold and DO_LAND_START are not
simulated; "SmartRTL or RTL" and "DO_LAND_START or RTL" fly RTL, "SmartRTL or Land" flies RTL
(both return home), "Brake or Land" lands, AltHold (which needs the pilot's throttle the
simulator does not have) lands.

The battery model is PX4 SITL's: a constant drain per second of armed time, ``SIM_BAT_DRAIN``
seconds from full to empty, held at ``SIM_BAT_MIN_PCT``, full again when disarmed. Chosen over a
current-from-thrust model because it is what the PX4 SITL a companion is tested against does,
it is deterministic (a warning fires at a time a test can compute) and it does not couple the
battery to the flight stack's thrust model. PX4's defaults (60 s, 50 %) never reach
``BAT_LOW_THR``, so no default flight sees a battery failsafe. Cell voltages run linearly from
3.6 V (empty) to 4.05 V (full), 4 cells; PX4 SITL reports no current (-1).
"""

from __future__ import annotations

import math
from enum import Enum, IntEnum

import numpy as np

from sim_bridge.params import SimParams


class Action(IntEnum):
    """Failsafe actions in PX4's order of severity (``failsafe_action_t``)."""

    NONE = 0
    WARN = 1
    HOLD = 5
    RTL = 6
    LAND = 7
    DESCEND = 8
    DISARM = 9
    TERMINATE = 10


class Cause(Enum):
    """What triggered a failsafe (the first part of its STATUSTEXT)."""

    OFFBOARD_LOSS = "offboard lost"
    BATTERY_LOW = "battery low"
    BATTERY_CRITICAL = "battery critical"
    BATTERY_EMERGENCY = "battery emergency"
    GEOFENCE = "geofence breach"
    POSITION_LOSS = "position lost"
    GCS_LOSS = "GCS link lost"


class BatteryWarning(IntEnum):
    """PX4 ``battery_status.warning``."""

    NONE = 0
    LOW = 1
    CRITICAL = 2
    EMERGENCY = 3


#: MAVLink MAV_BATTERY_CHARGE_STATE of each warning level (BATTERY_STATUS.charge_state).
CHARGE_STATE = {
    BatteryWarning.NONE: 1,
    BatteryWarning.LOW: 2,
    BatteryWarning.CRITICAL: 3,
    BatteryWarning.EMERGENCY: 4,
}

#: Actions that PX4 delays by ``COM_FAIL_ACT_T`` (in Hold) when a battery, geofence or GCS
#: failsafe selects them (``action_can_be_delayed`` minus Hold itself).
DELAYABLE = frozenset({Action.RTL, Action.LAND, Action.DESCEND})

#: ArduCopter's LAND after a failsafe pauses this long before descending (LAND_WITH_DELAY_MS).
ARDUPILOT_LAND_PAUSE_S = 4.0
#: ArduCopter's EKF check: variance above FS_EKF_THRESH for this long (10 checks at 10 Hz).
ARDUPILOT_EKF_CHECK_S = 1.0

CELLS = 4
CELL_EMPTY_V = 3.6
CELL_FULL_V = 4.05

# MAVLink MAV_SEVERITY
EMERGENCY, CRITICAL, WARNING, NOTICE, INFO = 0, 2, 4, 5, 6

_ACTION_TEXT = {
    Action.HOLD: "Hold",
    Action.RTL: "Return",
    Action.LAND: "Land",
    Action.DESCEND: "Descend",
    Action.DISARM: "Disarm",
    Action.TERMINATE: "Terminate",
}


# ==========================================================================================
# PX4 parameter -> action
# ==========================================================================================
def px4_battery_action(com_low_bat_act: int, warning: BatteryWarning) -> Action:
    """PX4 ``Failsafe::fromBatteryWarningActParam``."""
    if warning == BatteryWarning.NONE:
        return Action.NONE
    if warning == BatteryWarning.LOW:
        return Action.WARN
    act = int(com_low_bat_act)
    if warning == BatteryWarning.CRITICAL:
        return {1: Action.RTL, 2: Action.LAND, 3: Action.RTL}.get(act, Action.WARN)
    return {1: Action.RTL, 2: Action.LAND, 3: Action.LAND}.get(act, Action.WARN)


def px4_geofence_action(gf_action: int) -> Action:
    """PX4 ``Failsafe::fromGfActParam`` (unknown values warn, as PX4)."""
    return {0: Action.NONE, 2: Action.HOLD, 3: Action.RTL, 4: Action.TERMINATE, 5: Action.LAND}.get(
        int(gf_action), Action.WARN
    )


def px4_gcs_loss_action(nav_dll_act: int) -> Action:
    """PX4 ``Failsafe::fromNavDllOrRclActParam`` (0 and unknown values: no action)."""
    return {
        1: Action.HOLD,
        2: Action.RTL,
        3: Action.LAND,
        5: Action.TERMINATE,
        6: Action.DISARM,
    }.get(int(nav_dll_act), Action.NONE)


# ==========================================================================================
# ArduCopter parameter -> action
# ==========================================================================================
def ardupilot_battery_action(batt_fs_act: int) -> Action:
    """``BATT_FS_LOW_ACT`` / ``BATT_FS_CRT_ACT`` (0 None still announces: a warning)."""
    return {0: Action.WARN, 1: Action.LAND, 5: Action.TERMINATE, 7: Action.LAND}.get(
        int(batt_fs_act), Action.RTL
    )


def ardupilot_fence_action(fence_action: int) -> Action:
    """``FENCE_ACTION`` (0 Report only: a warning)."""
    return {0: Action.WARN, 2: Action.LAND, 4: Action.LAND}.get(int(fence_action), Action.RTL)


def ardupilot_gcs_loss_action(fs_gcs_enable: int) -> Action:
    """``FS_GCS_ENABLE`` (0 Disabled: no action)."""
    return {0: Action.NONE, 5: Action.LAND, 7: Action.LAND}.get(int(fs_gcs_enable), Action.RTL)


def ardupilot_ekf_action(fs_ekf_action: int) -> Action:
    """``FS_EKF_ACTION``: Land (2 AltHold needs the pilot's throttle: the simulator lands)."""
    return Action.LAND


# ==========================================================================================
# geofence
# ==========================================================================================
def geofence_breach(
    position_enu_m: np.ndarray,
    home_enu_m: np.ndarray,
    max_horizontal_m: float,
    max_vertical_m: float,
) -> tuple[bool, bool]:
    """``(horizontal, vertical)`` breach of a home-centred fence; a limit <= 0 is off. PX4's
    ``isCloserThanMaxDistToHome`` / ``isBelowMaxAltitude`` (strictly beyond the limit)."""
    d = np.asarray(position_enu_m, dtype=float) - np.asarray(home_enu_m, dtype=float)
    horizontal = max_horizontal_m > 0.0 and math.hypot(d[0], d[1]) > max_horizontal_m
    vertical = max_vertical_m > 0.0 and d[2] > max_vertical_m
    return bool(horizontal), bool(vertical)


# ==========================================================================================
# STATUSTEXTs (at most 50 characters: one MAVLink STATUSTEXT)
# ==========================================================================================
def failsafe_text(cause: Cause, action: Action) -> str:
    """``Failsafe: <cause>: <action>``, PX4's event "<cause>: switching to <action>" shortened
    to one STATUSTEXT."""
    return f"Failsafe: {cause.value}: {_ACTION_TEXT[action]}"


def delayed_failsafe_text(cause: Cause, action: Action, delay_s: float) -> str:
    """PX4's "Failsafe activated: entering Hold for N seconds", with the action that follows."""
    return f"Failsafe: {cause.value}: Hold, {_ACTION_TEXT[action]} in {round(delay_s)} s"


def px4_battery_warning_text(warning: BatteryWarning) -> tuple[int, str]:
    """PX4's battery warnings (``commander_failsafe_enter_*_bat*`` events) and severities."""
    return {
        BatteryWarning.LOW: (WARNING, "Low battery level, return advised"),
        BatteryWarning.CRITICAL: (CRITICAL, "Critical battery level, land now"),
        BatteryWarning.EMERGENCY: (EMERGENCY, "Emergency battery level, land immediately"),
    }[warning]


def px4_geofence_texts(
    horizontal: bool, vertical: bool, max_horizontal_m: float, max_vertical_m: float
) -> list[str]:
    """PX4 navigator's breach messages (CRITICAL)."""
    out = []
    if horizontal:
        out.append(f"Maximum distance from home reached ({max_horizontal_m:.5f})")
    if vertical:
        out.append(f"Maximum altitude above home reached ({max_vertical_m:.5f})")
    return out


def ardupilot_failsafe_text(kind: str) -> str:
    """ArduCopter's ``announce_failsafe``: ``<kind> Failsafe`` (WARNING)."""
    return f"{kind} Failsafe"


# ==========================================================================================
# battery
# ==========================================================================================
class SimBattery:
    """PX4 SITL's simulated battery (see the module docstring) and both flavours' warning
    levels. Call :meth:`update` every commander update; read :attr:`remaining`,
    :attr:`voltage_v`, :attr:`cell_mv`, :attr:`warning` (latched: rises only while armed)."""

    def __init__(self, params: SimParams) -> None:
        self.params = params
        self._px4 = params.flavour == "px4"
        self.remaining = 1.0
        self.forced_empty = False
        self.warning = BatteryWarning.NONE
        self._armed_since: float | None = None

    def update(self, t_s: float, armed: bool) -> BatteryWarning:
        """Advance the drain to ``t_s``; return the (latched) warning level."""
        if armed and self._armed_since is None:
            self._armed_since = t_s
        elif not armed:
            self._armed_since = None
        self.remaining = self._charge(t_s)
        level = self.level()
        self.warning = max(self.warning, level) if armed else level
        return self.warning

    def _charge(self, t_s: float) -> float:
        if self.forced_empty:
            return 0.0
        if self._armed_since is None:
            return 1.0
        drained = 1.0 - (t_s - self._armed_since) / float(self.params["SIM_BAT_DRAIN"])
        return max(drained, float(self.params["SIM_BAT_MIN_PCT"]) / 100.0)

    def level(self) -> BatteryWarning:
        """Warning level of the charge now (not latched)."""
        return self._px4_level() if self._px4 else self._ardupilot_level()

    def _px4_level(self) -> BatteryWarning:
        p, r = self.params, self.remaining
        if r < float(p["BAT_EMERGEN_THR"]):
            return BatteryWarning.EMERGENCY
        if r < float(p["BAT_CRIT_THR"]):
            return BatteryWarning.CRITICAL
        if r < float(p["BAT_LOW_THR"]):
            return BatteryWarning.LOW
        return BatteryWarning.NONE

    def _ardupilot_level(self) -> BatteryWarning:
        p = self.params
        mah = self.remaining_mah
        crit, low = float(p["BATT_CRT_MAH"]), float(p["BATT_LOW_MAH"])
        if crit > 0.0 and mah < crit:
            return BatteryWarning.CRITICAL
        if low > 0.0 and mah < low:
            return BatteryWarning.LOW
        return BatteryWarning.NONE

    @property
    def capacity_mah(self) -> float:
        return float(self.params["BATT_CAPACITY"]) if not self._px4 else 0.0

    @property
    def remaining_mah(self) -> float:
        return self.remaining * self.capacity_mah

    @property
    def cell_v(self) -> float:
        return CELL_EMPTY_V + (CELL_FULL_V - CELL_EMPTY_V) * self.remaining

    @property
    def voltage_v(self) -> float:
        return CELLS * self.cell_v

    @property
    def cell_mv(self) -> tuple[int, ...]:
        """BATTERY_STATUS ``voltages``: the cells in mV, unused cells 65535."""
        return (int(round(self.cell_v * 1000.0)),) * CELLS + (65535,) * (10 - CELLS)

    @property
    def remaining_pct(self) -> int:
        """Remaining charge in %, rounded up as PX4's SYS_STATUS does."""
        return int(math.ceil(round(self.remaining * 100.0, 6)))

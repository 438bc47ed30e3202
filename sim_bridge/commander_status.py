"""What a :class:`~sim_bridge.commander.Commander` reports: the HEARTBEAT and
EXTENDED_SYS_STATE fields, the mode numbers and names of both flavours, the STATUSTEXT queue."""

from __future__ import annotations

import math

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
from sim_bridge.commander_types import (
    MAV_AUTOPILOT_ARDUPILOTMEGA,
    MAV_AUTOPILOT_PX4,
    MAV_TYPE_QUADROTOR,
    LandedState,
    Mode,
    SystemStatus,
)
from sim_bridge.failsafe import Cause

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


class CommanderStatus:
    """The reported state of :class:`~sim_bridge.commander.Commander` (a mixin): read-only
    properties and the queue of STATUSTEXTs.

    Reads the Commander's ``_px4``, ``_armed``, ``_mode``, ``_landed``, ``_failsafe``,
    ``_failsafe_cause``, ``_ap_takeoff_active``, ``_rtl_phase``, ``_home`` and ``_sp_t``;
    appends to and empties ``_messages``.
    """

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

    def _mode_label(self, mode: Mode) -> str:
        return (_PX4_MODE_NAMES if self._px4 else _ARDUPILOT_NAMES).get(mode, mode.value)

    @property
    def home_position_enu_m(self) -> np.ndarray | None:
        """Position at arming (PX4 and ArduPilot set home there), or None before."""
        return None if self._home is None else self._home.copy()

    def setpoint_age_s(self, t_s: float) -> float:
        """Age of the newest accepted external setpoint (inf if none)."""
        return math.inf if self._sp_t is None else t_s - self._sp_t

    # ======================================================================================
    # STATUSTEXT
    # ======================================================================================
    def pop_messages(self) -> list[tuple[int, str]]:
        """STATUSTEXTs queued since the last call: ``(MAV_SEVERITY, text)``."""
        out, self._messages = self._messages, []
        return out

    def _say(self, severity: int, text: str) -> None:
        self._messages.append((int(severity), text))

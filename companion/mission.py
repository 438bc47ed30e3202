"""The mission every companion flies, as pure functions of mission time (no I/O).

All companions and the simulator share one epoch (a wall-clock instant handed out by the launcher)
and the same scenario file, so each of them computes the same phase and the same formation
reference without talking: mission time ``tau = now - epoch``.

Timeline (``mission:`` section of a scenario; seconds of mission time):

* ``tau < takeoff_at_s``: connect, wait;
* ``takeoff_at_s``: arm and take off (PX4 AUTO.TAKEOFF; ArduPilot GUIDED + NAV_TAKEOFF);
* ``offboard_at_s``: stream setpoints, switch to OFFBOARD / GUIDED, form up: the formation
  reference holds at the trajectory's start (position and heading);
* ``trajectory_at_s``: the formation reference follows the trajectory; the obstacles' clock
  (``t`` of the scenario's obstacle motion) starts here: ``t_obstacles = tau - trajectory_at_s``;
* ``land_at_s`` (default ``trajectory_at_s + duration_s``): land (AUTO.LAND / LAND) and disarm.

Membership (who is in the formation) is decided from ids alone so that every companion gets the
same answer without negotiation: vehicle ``k`` always owns slot ``k`` of the formation; when peers
leave, the remaining vehicles keep their slots and the rigid graph is rebuilt over the remaining
slots in id order; a returning peer takes its slot back.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from companion.config import ConfigError
from companion.guidance.law import Formation, LawState
from companion.guidance.reference import FormationState, Trajectory


class Phase(Enum):
    WAIT = "wait"
    TAKEOFF = "takeoff"
    FORM_UP = "form_up"
    TRAJECTORY = "trajectory"
    LAND = "land"


@dataclass(frozen=True)
class MissionTimeline:
    """Phase start times in mission time (s); see the module docstring."""

    takeoff_at_s: float = 2.0
    offboard_at_s: float = 10.0
    trajectory_at_s: float = 30.0
    land_at_s: float = 70.0
    takeoff_altitude_m: float = 2.5  # PX4: MIS_TAKEOFF_ALT's default; ArduPilot: NAV_TAKEOFF

    def __post_init__(self) -> None:
        times = (self.takeoff_at_s, self.offboard_at_s, self.trajectory_at_s, self.land_at_s)
        if not all(np.isfinite(times)) or list(times) != sorted(times) or times[0] < 0:
            raise ValueError(f"mission times must be finite, >= 0 and in order, got {times}")

    @classmethod
    def from_dict(cls, d: dict[str, Any] | None, duration_s: float) -> MissionTimeline:
        d = dict(d or {})
        known = {"takeoff_at_s", "offboard_at_s", "trajectory_at_s", "land_at_s"}
        unknown = set(d) - known - {"takeoff_altitude_m"}
        if unknown:
            raise ConfigError(f"mission: unknown keys {sorted(unknown)}")
        traj_at = float(d.get("trajectory_at_s", cls.trajectory_at_s))
        d.setdefault("land_at_s", traj_at + duration_s)
        try:
            return cls(**{k: float(v) for k, v in d.items()})
        except ValueError as exc:
            raise ConfigError(f"mission: {exc}") from exc

    def phase(self, tau_s: float) -> Phase:
        if tau_s < self.takeoff_at_s:
            return Phase.WAIT
        if tau_s < self.offboard_at_s:
            return Phase.TAKEOFF
        if tau_s < self.trajectory_at_s:
            return Phase.FORM_UP
        if tau_s < self.land_at_s:
            return Phase.TRAJECTORY
        return Phase.LAND

    def obstacle_time(self, tau_s: float) -> float:
        """The scenario's obstacle clock at mission time ``tau_s`` (0 at trajectory start)."""
        return tau_s - self.trajectory_at_s


def formation_reference(trajectory: Trajectory, timeline: MissionTimeline, tau_s: float):
    """The formation reference at mission time ``tau_s``: the trajectory's start held still
    before ``trajectory_at_s`` (form-up), the trajectory itself after."""
    t = timeline.obstacle_time(tau_s)
    if t >= 0.0:
        return trajectory(t)
    start = trajectory(0.0)
    zero = np.zeros(3)
    return FormationState(
        t=np.asarray(t),
        position=start.position,
        velocity=zero,
        acceleration=zero,
        rotation=start.rotation,
        omega_local=zero,
        omega=zero,
        alpha=zero,
        yaw=start.yaw,
        yaw_rate=np.asarray(0.0),
        yaw_accel=np.asarray(0.0),
    )


class Membership:
    """The formation over whichever vehicles are present, decided from ids alone.

    ``slots_local_m`` (K, 3) are the scenario's slots; vehicle id ``k`` owns slot ``k``.
    :meth:`formation_for` returns the :class:`Formation` of a member set (cached) and the law
    state to use with it (reset when the member set changes: the edges change with it).
    """

    def __init__(self, slots_local_m: np.ndarray):
        self.slots = np.asarray(slots_local_m, dtype=float)
        self._cache: dict[tuple[int, ...], Formation] = {}
        self._members: tuple[int, ...] = ()
        self._state: LawState | None = None
        self.changes = 0

    @property
    def members(self) -> tuple[int, ...]:
        return self._members

    def formation_for(self, ids: tuple[int, ...] | list[int]) -> Formation:
        key = tuple(sorted(int(i) for i in ids))
        if any(i < 0 or i >= self.slots.shape[0] for i in key):
            raise ValueError(f"vehicle ids {key} outside 0..{self.slots.shape[0] - 1}")
        if key not in self._cache:
            self._cache[key] = Formation.from_slots(self.slots[list(key)])
        if key != self._members:
            self._members = key
            self._state = None
            self.changes += 1
        return self._cache[key]

    @property
    def law_state(self) -> LawState | None:
        return self._state

    @law_state.setter
    def law_state(self, state: LawState) -> None:
        self._state = state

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

Membership (who is in the formation) and slots are decided so that every companion gets the
same answer without negotiation:

* Slots are allocated once, at form-up, by :func:`takeoff_allocation`: the optimal assignment
  (:mod:`companion.guidance.slots`) of the vehicles' take-off points, as each vehicle published
  its own (:class:`companion.wire.TakeoffPoint`, latched on the ground and repeated), to the
  formation's slots at the trajectory's start. Every companion computes it from the same
  inputs: the same bytes of every take-off point, the scenario's slots and trajectory, the same
  elementwise arithmetic and a deterministic assignment; the vehicles whose point it did not
  hear (absent ones) get the slots left over, in id order. Before that, vehicle ``k`` owns slot
  ``k``.
* The allocation is kept for the rest of the flight: when peers leave, the remaining vehicles
  keep their slots and the rigid graph is rebuilt over the remaining slots in id order; a
  returning peer, or one that joins late, takes the slot it was given at form-up (every vehicle
  of the scenario has one). Re-allocating in the air would send vehicles across the formation
  to trade slots.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from companion.config import ConfigError
from companion.guidance.law import Formation, LawState
from companion.guidance.reference import FormationState, Trajectory
from companion.guidance.slots import assign_slots_world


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


def takeoff_allocation(
    points: dict[int, np.ndarray],
    slots_local_m: np.ndarray,
    reference: FormationState,
    lift_m: float,
) -> tuple[int, ...]:
    """The slot of each vehicle ``0..K-1`` (K slots), allocated from take-off points.

    ``points``: vehicle id -> its take-off point (3,), ENU; each is lifted by ``lift_m`` (the
    take-off altitude: where the vehicle starts to form up from) and the vehicles are assigned
    optimally to the slots placed at ``reference`` (the formation at the trajectory's start), as
    :meth:`Formation.allocate` does in a batch run, with the elementwise placement of
    :func:`assign_slots_world` (bit-reproducible). The vehicles without a point get the slots
    left over, both in ascending order."""
    slots = np.asarray(slots_local_m, dtype=float)
    k = slots.shape[0]
    if any(not 0 <= vid < k for vid in points):
        raise ValueError(f"take-off points of vehicles {sorted(points)} outside 0..{k - 1}")
    slot_of = dict.fromkeys(range(k), -1)
    if points:
        ids = sorted(points)
        pos = np.array([points[vid] for vid in ids], dtype=float) + np.array([0.0, 0.0, lift_m])
        taken = assign_slots_world(pos, slots, reference.position, reference.rotation)
        slot_of.update(zip(ids, (int(x) for x in taken), strict=True))
    free = iter(sorted(set(range(k)) - set(slot_of.values())))
    return tuple(s if s >= 0 else next(free) for _, s in sorted(slot_of.items()))


class Membership:
    """The formation over whichever vehicles are present, decided from ids alone.

    ``slots_local_m`` (K, 3) are the scenario's slots; vehicle id ``k`` owns slot ``k`` until
    :meth:`assign` gives the slots out (:func:`takeoff_allocation`). :meth:`formation_for`
    returns the :class:`Formation` of a member set (cached) and the law state to use with it
    (reset when the member set or the slots change: the edges change with them).
    """

    def __init__(self, slots_local_m: np.ndarray):
        self.slots = np.asarray(slots_local_m, dtype=float)
        self._cache: dict[tuple[int, ...], Formation] = {}
        self._members: tuple[int, ...] = ()
        self._state: LawState | None = None
        self.changes = 0
        #: the slot of each vehicle id (a permutation of the slots' indices)
        self.slot_of: tuple[int, ...] = tuple(range(self.slots.shape[0]))

    @property
    def members(self) -> tuple[int, ...]:
        return self._members

    def assign(self, slot_of: tuple[int, ...]) -> None:
        """Give vehicle ``i`` slot ``slot_of[i]`` (a permutation of ``0..K-1``)."""
        if sorted(slot_of) != list(range(self.slots.shape[0])):
            raise ValueError(f"{slot_of} is not a permutation of the {len(self.slots)} slots")
        if tuple(slot_of) != self.slot_of:
            self.slot_of = tuple(int(s) for s in slot_of)
            self._cache.clear()
            self._members = ()  # the next formation_for starts a new law state

    def formation_for(self, ids: tuple[int, ...] | list[int]) -> Formation:
        key = tuple(sorted(int(i) for i in ids))
        if any(i < 0 or i >= self.slots.shape[0] for i in key):
            raise ValueError(f"vehicle ids {key} outside 0..{self.slots.shape[0] - 1}")
        if key not in self._cache:
            self._cache[key] = Formation.from_slots(self.slots[[self.slot_of[i] for i in key]])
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

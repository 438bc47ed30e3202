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
  elementwise arithmetic and a deterministic assignment. Before that, vehicle ``k`` owns slot
  ``k``.
* From the trajectory's start on, the slots are re-allocated whenever the members change, by
  :func:`refill_allocation`, a pure function of the form-up allocation, the member set and the set
  of slots kept for absent vehicles: every companion that heard the same members flies the same
  allocation, and the form-up one again once everybody is back. The members fill the slots in the
  scenario's priority order (``formation.slot_priority``, default the slots' order: the leader
  first), by the assignment from their form-up slots of least total squared distance (straight
  moves that do not cross: a chain of neighbours each moving one slot up, rather than one vehicle
  flying across the formation). A vehicle that may still be in its slot keeps it: one last heard
  in the air (a silent peer under its autopilot's failsafe, one that yielded to the pilot or the
  GCS and hovers there) is avoided, not replaced. A slot is given to another vehicle only when its
  own was last heard on the ground, or never heard. Before the trajectory's start (take-off and
  form-up, when vehicles join one by one) nothing is re-allocated: the vacant slots stay vacant.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np

from companion.config import ConfigError
from companion.guidance.law import Formation, LawState
from companion.guidance.reference import FormationState, Trajectory
from companion.guidance.slots import assign_slots, assign_slots_world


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
    priority: tuple[int, ...] | None = None,
) -> tuple[int, ...]:
    """The slot of each vehicle ``0..K-1`` (K slots), allocated from take-off points.

    ``points``: vehicle id -> its take-off point (3,), ENU; each is lifted by ``lift_m`` (the
    take-off altitude: where the vehicle starts to form up from) and the vehicles are assigned
    optimally to the slots placed at ``reference`` (the formation at the trajectory's start), as
    :meth:`Formation.allocate` does in a batch run, with the elementwise placement of
    :func:`assign_slots_world` (bit-reproducible). The vehicles with a point fill the slots in
    ``priority`` order (default: the slots' order), the first ``len(points)`` of them; the
    vehicles without a point get the slots left over, both in ascending order."""
    slots = np.asarray(slots_local_m, dtype=float)
    k = slots.shape[0]
    if any(not 0 <= vid < k for vid in points):
        raise ValueError(f"take-off points of vehicles {sorted(points)} outside 0..{k - 1}")
    ids = sorted(points)
    open_ = list(range(k) if priority is None else priority)[: len(ids)]
    slot_of: dict[int, int] = {}
    if ids:
        pos = np.array([points[vid] for vid in ids], dtype=float) + np.array([0.0, 0.0, lift_m])
        taken = assign_slots_world(pos, slots[open_], reference.position, reference.rotation)
        slot_of.update((vid, open_[int(j)]) for vid, j in zip(ids, taken, strict=True))
    return _with_leftovers(slot_of, k)


def refill_allocation(
    formup: tuple[int, ...],
    members: tuple[int, ...],
    kept: frozenset[int],
    slots_local_m: np.ndarray,
    priority: tuple[int, ...],
) -> tuple[int, ...]:
    """The slot of each vehicle ``0..K-1`` when only ``members`` fly in the formation.

    ``formup``: the form-up allocation (vehicle id -> slot); ``kept``: absent vehicles whose
    form-up slot nobody else takes (they may still be there); ``priority``: the order in which
    slots are filled. The members take the first ``len(members)`` slots of ``priority`` that are
    not kept, assigned optimally from their form-up slots in the formation frame
    (:func:`assign_slots`, total squared distance: paths that do not cross); the kept keep
    theirs; the other absent vehicles get the slots left over in ascending order. With every
    vehicle a member it is ``formup`` itself."""
    slots = np.asarray(slots_local_m, dtype=float)
    k = len(formup)
    if set(members) & set(kept) or not set(members) | set(kept) <= set(range(k)):
        raise ValueError(f"members {members} and kept {sorted(kept)} must be disjoint ids < {k}")
    held = {formup[v] for v in kept}
    open_ = [s for s in priority if s not in held][: len(members)]
    ids = sorted(members)
    taken = assign_slots(slots[[formup[v] for v in ids]], slots[open_], squared=True)
    slot_of = {v: formup[v] for v in kept}
    slot_of.update((v, open_[int(j)]) for v, j in zip(ids, taken, strict=True))
    return _with_leftovers(slot_of, k)


def _with_leftovers(slot_of: dict[int, int], k: int) -> tuple[int, ...]:
    """``slot_of`` for every id ``0..K-1``: the ids without a slot get the unused slots, both
    in ascending order."""
    free = iter(sorted(set(range(k)) - set(slot_of.values())))
    return tuple(slot_of[v] if v in slot_of else next(free) for v in range(k))


class Membership:
    """The formation over whichever vehicles are present, decided from ids alone.

    ``slots_local_m`` (K, 3) are the scenario's slots; vehicle id ``k`` owns slot ``k`` until
    :meth:`assign` gives the slots out (:func:`takeoff_allocation`, the form-up allocation) and
    :meth:`refill` re-allocates them over the members (:func:`refill_allocation`).
    :meth:`formation_for` returns the :class:`Formation` of a member set (cached) and the law
    state to use with it (reset when the member set or their slots change: the edges change
    with them).
    """

    #: formations kept for member sets seen before (a few: a peer that comes and goes)
    CACHE_SIZE = 64

    def __init__(self, slots_local_m: np.ndarray, priority: tuple[int, ...] | None = None):
        self.slots = np.asarray(slots_local_m, dtype=float)
        k = self.slots.shape[0]
        self.priority = tuple(range(k)) if priority is None else tuple(priority)
        self._cache: dict[tuple[int, ...], Formation] = {}
        self._key: tuple = ()
        self._state: LawState | None = None
        self.changes = 0
        #: the form-up allocation, and the slot of each vehicle id now (permutations of 0..K-1)
        self.formup: tuple[int, ...] = tuple(range(k))
        self.slot_of: tuple[int, ...] = self.formup
        self._refilled: tuple | None = None  # the last refill's question

    @property
    def members(self) -> tuple[int, ...]:
        return self._key[0] if self._key else ()

    def assign(self, slot_of: tuple[int, ...]) -> None:
        """The form-up allocation: vehicle ``i`` takes slot ``slot_of[i]`` (a permutation of
        ``0..K-1``)."""
        if sorted(slot_of) != list(range(self.slots.shape[0])):
            raise ValueError(f"{slot_of} is not a permutation of the {len(self.slots)} slots")
        self.formup = self.slot_of = tuple(int(s) for s in slot_of)

    def refill(self, members: tuple[int, ...], kept: frozenset[int]) -> bool:
        """Re-allocate the slots over ``members`` (``kept``: absent vehicles whose slots stay
        theirs); whether the allocation changed."""
        key = (tuple(members), kept, self.formup)
        if key == self._refilled:
            return False  # (the same question: the same answer, and no tick pays for it)
        self._refilled = key
        new = refill_allocation(self.formup, members, kept, self.slots, self.priority)
        changed, self.slot_of = new != self.slot_of, new
        return changed

    def formation_for(self, ids: tuple[int, ...] | list[int]) -> Formation:
        members = tuple(sorted(int(i) for i in ids))
        if any(i < 0 or i >= self.slots.shape[0] for i in members):
            raise ValueError(f"vehicle ids {members} outside 0..{self.slots.shape[0] - 1}")
        taken = tuple(self.slot_of[i] for i in members)
        if taken not in self._cache:
            if len(self._cache) >= self.CACHE_SIZE:
                self._cache.clear()
            self._cache[taken] = Formation.from_slots(self.slots[list(taken)])
        if (members, taken) != self._key:
            self._key = (members, taken)
            self._state = None
            self.changes += 1
        return self._cache[taken]

    @property
    def law_state(self) -> LawState | None:
        return self._state

    @law_state.setter
    def law_state(self, state: LawState) -> None:
        self._state = state

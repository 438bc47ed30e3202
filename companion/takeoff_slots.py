"""One companion's part of the live slot allocation (:func:`companion.mission.takeoff_allocation`).

* **Its take-off point**: its position in the swarm frame the first time its own state is valid
  and fresh with the vehicle on the ground and disarmed, latched as a
  :class:`companion.wire.TakeoffPoint` and published every :data:`TAKEOFF_REPEAT_S` for the
  whole flight (a peer that starts late still hears it).
* **The allocation**, once, at the first guidance tick: the optimal assignment of every take-off
  point this companion holds (its own and the peers' as decoded from the bus: the same bytes on
  every companion) to the formation's slots at the trajectory's start.
* **Both saved** (``vehicle_<id>.slots.json``, written atomically, for this mission's epoch
  only): a companion restarted in the air keeps its point and its allocation instead of
  computing one from what it hears then.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from companion import wire
from companion.guidance.reference import FormationState
from companion.mission import takeoff_allocation
from companion.records import write_atomic

#: How often a companion repeats its take-off point (s of swarm time).
TAKEOFF_REPEAT_S = 1.0


class TakeoffSlots:
    """The take-off point and the slot allocation of vehicle ``vehicle_id`` in the mission of
    epoch ``mission`` (see the module notes), kept in ``path``."""

    def __init__(self, vehicle_id: int, path: Path, mission: float) -> None:
        self.vehicle_id = int(vehicle_id)
        self.path = Path(path)
        self.mission = float(mission)
        self.point: wire.TakeoffPoint | None = None
        #: the slot of each vehicle id, once allocated
        self.slot_of: tuple[int, ...] | None = None
        self._load()

    def _load(self) -> None:
        """A predecessor's point and allocation in the same mission (anything else: none)."""
        try:
            d = json.loads(self.path.read_text())
            if d["mission"] != self.mission:
                return
            if d["point"] is not None:
                t_s, *position = d["point"]
                self.point = wire.TakeoffPoint(self.vehicle_id, t_s, tuple(position))
            if d["slot_of"] is not None:
                self.slot_of = tuple(int(s) for s in d["slot_of"])
        except (OSError, ValueError, KeyError, TypeError, wire.WireError):
            self.point, self.slot_of = None, None

    def _save(self) -> None:
        p = self.point
        d = {
            "mission": self.mission,
            "point": None if p is None else [p.t_s, *p.position_enu_m],
            "slot_of": None if self.slot_of is None else list(self.slot_of),
        }
        write_atomic(self.path, json.dumps(d))

    def latch(self, position_enu_m: np.ndarray, t_s: float) -> wire.TakeoffPoint:
        """Take ``position_enu_m`` (swarm frame) at swarm time ``t_s`` as the take-off point."""
        self.point = wire.TakeoffPoint(self.vehicle_id, t_s, tuple(position_enu_m.tolist()))
        self._save()
        return self.point

    def allocate(
        self,
        peers: dict[int, wire.TakeoffPoint],
        slots_local_m: np.ndarray,
        reference: FormationState,
        lift_m: float,
        priority: tuple[int, ...] | None = None,
    ) -> tuple[int, ...]:
        """Allocate the slots from the peers' take-off points and the own (when latched), keep
        and save the result. Points of ids beyond the slots are left out (no such vehicle)."""
        k = len(slots_local_m)
        points = {vid: np.array(p.position_enu_m) for vid, p in peers.items() if vid < k}
        if self.point is not None:
            points[self.vehicle_id] = np.array(self.point.position_enu_m)
        self.slot_of = takeoff_allocation(points, slots_local_m, reference, lift_m, priority)
        self._save()
        return self.slot_of

"""Collisions found at the physics rate: vehicle-obstacle (the vehicle's radius reaching the
obstacle's surface) and vehicle-vehicle (centres closer than twice the arm length) contacts,
each a collision event when it begins. One implementation for the live simulator
(:class:`sim_bridge.server.SimServer`) and the batch runs (:mod:`sim_bridge.batch`).

A contact shorter than the 50 Hz record period (a fast obstacle grazing a vehicle) is found all
the same: over a stretch of physics, a conservative bound first says which pairs could touch at
all (their distance minus what their speeds and ``MAX_ACCEL_MPS2`` can close); when none can,
the stretch is stepped in one compiled call; otherwise it is stepped one physics step at a time
and the candidate pairs are checked after each step. Both give the same state (the steps are the
same arithmetic).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable

import numpy as np

from sim_bridge.world import ObstacleWorld, ellipsoid_surface_distance

log = logging.getLogger("sim_bridge")

#: Bound on any vehicle's acceleration for the pre-check, m/s^2 (thrust to weight of the
#: simulated airframes stays below 4 g).
MAX_ACCEL_MPS2 = 50.0

#: A collision event: (time s, "obstacle" | "vehicle", vehicle index, obstacle or vehicle
#: index, distance m: to the surface, or between the centres).
Collision = tuple[float, str, int, int, float]


def outside_inflated(point_body: np.ndarray, semi_axes: np.ndarray, margin_m: float) -> bool:
    """True if ``point_body`` (ellipsoid body axes) is certainly more than ``margin_m`` from
    the ellipsoid's surface: outside the ellipsoid with every semi-axis grown by ``s``.

    With ``c = a + s`` and the scaled norm ``|x|_c = sqrt(sum (x_k / c_k)^2)``, a point ``p``
    of the ellipsoid has ``|p|_c <= a_max / (a_max + s)`` and an offset ``u`` with ``|u| <=
    margin`` has ``|u|_c <= margin / (a_min + s)``; the two add up to at most 1 (the triangle
    inequality) when ``s^2 + (a_min - margin) s - margin a_max >= 0``, the ``s`` taken here.
    So every point within ``margin`` of the ellipsoid lies inside the grown one."""
    a_min, a_max = float(np.min(semi_axes)), float(np.max(semi_axes))
    b = a_min - margin_m
    s = 0.5 * (-b + math.sqrt(b * b + 4.0 * margin_m * a_max))
    return float(np.sum((point_body / (semi_axes + s)) ** 2)) > 1.0


class ContactMonitor:
    """The collision events of N vehicles among a world's obstacles.

    Args:
        world: the obstacles (their motion in obstacle time).
        radius_m: the vehicles' collision radius.
        separation_m: the centre distance below which two vehicles touch.
        obstacle_time: obstacle time of a simulation time (the identity by default).
    """

    def __init__(
        self,
        world: ObstacleWorld,
        radius_m: float,
        separation_m: float,
        obstacle_time: Callable[[float], float] = float,
    ) -> None:
        self.world = world
        self.radius_m = float(radius_m)
        self.separation_m = float(separation_m)
        self.obstacle_time = obstacle_time
        self.collisions: list[Collision] = []
        self._active: set[tuple[str, int, int]] = set()

    def advance(
        self,
        t0: float,
        pos: Callable[[], np.ndarray],
        vel: np.ndarray,
        dt_s: float,
        n_steps: int,
        step: Callable[[int], None],
        max_accel_mps2: float = MAX_ACCEL_MPS2,
    ) -> None:
        """Step the physics ``n_steps`` of ``dt_s`` from time ``t0`` with ``step(k)`` (k steps
        at once), checking for contacts after every step in which one is possible; ``pos()``
        reads the vehicles' positions (N, 3) and ``vel`` their velocities at ``t0``; no vehicle
        accelerates more than ``max_accel_mps2`` meanwhile."""
        horizon = n_steps * dt_s
        cand_obs, cand_veh = self.candidates(t0, pos(), vel, horizon, max_accel_mps2)
        if not cand_obs and not cand_veh:
            step(n_steps)
            self._active = set()
            return
        for k in range(n_steps):
            step(1)
            self.check(t0 + (k + 1) * dt_s, pos(), cand_obs, cand_veh)

    def candidates(
        self,
        t: float,
        pos: np.ndarray,
        vel: np.ndarray,
        horizon_s: float,
        max_accel_mps2: float = MAX_ACCEL_MPS2,
    ) -> tuple[list[tuple[int, int]], list[tuple[int, int]]]:
        """(vehicle, obstacle) and (vehicle, vehicle) pairs that may touch within
        ``horizon_s`` after ``t`` (obstacles: their bounding spheres)."""
        speed = np.linalg.norm(vel, axis=1)
        reach = speed * horizon_s + 0.5 * max_accel_mps2 * horizon_s**2  # (N,)
        obs: list[tuple[int, int]] = []
        if len(self.world):
            ost = self.world.states(self.obstacle_time(t))
            centre = np.linalg.norm(pos[:, None, :] - ost.position_m[None, :, :], axis=-1)
            o_reach = np.linalg.norm(ost.velocity_mps, axis=1) * horizon_s
            gap = centre - self.world.bounding_radius_m[None, :] - self.radius_m
            near = gap <= reach[:, None] + o_reach[None, :]
            obs = [(int(i), int(k)) for i, k in zip(*np.nonzero(near), strict=True)]
        veh: list[tuple[int, int]] = []
        if pos.shape[0] > 1:
            dd = np.linalg.norm(pos[:, None, :] - pos[None, :, :], axis=-1)
            near = np.triu(dd - self.separation_m <= reach[:, None] + reach[None, :], 1)
            veh = [(int(i), int(j)) for i, j in zip(*np.nonzero(near), strict=True)]
        return obs, veh

    def obstacle_clearance(
        self, t: float, pos: np.ndarray, pairs: list[tuple[int, int]]
    ) -> np.ndarray:
        """Surface distance (m) of each (vehicle, obstacle) pair; for an ellipsoid that is
        certainly farther than the vehicle radius, a lower bound above it (see
        :func:`outside_inflated`) instead of the exact distance."""
        st = self.world.states(self.obstacle_time(t))
        out = np.empty(len(pairs))
        for n_pair, (i, k) in enumerate(pairs):
            d = pos[i] - st.position_m[k]
            axes = st.semi_axes_m[k]
            if st.is_sphere[k]:
                out[n_pair] = float(np.linalg.norm(d)) - float(axes[0])
                continue
            body = st.rotation[k].T @ d
            if outside_inflated(body, axes, self.radius_m):
                out[n_pair] = self.radius_m  # no contact (the exact distance is larger)
                continue
            out[n_pair] = float(ellipsoid_surface_distance(body[None, :], axes[None, :])[0])
        return out

    def check(
        self,
        t: float,
        pos: np.ndarray,
        cand_obs: list[tuple[int, int]] | None = None,
        cand_veh: list[tuple[int, int]] | None = None,
    ) -> None:
        """Contacts at ``t`` among the candidate pairs (all pairs when None); a contact that
        was not there at the previous check is a collision event."""
        n = pos.shape[0]
        if cand_obs is None:
            cand_obs = [(i, k) for i in range(n) for k in range(len(self.world))]
        if cand_veh is None:
            cand_veh = [(i, j) for i in range(n) for j in range(i + 1, n)]
        now: set[tuple[str, int, int]] = set()
        dist: dict[tuple[str, int, int], float] = {}
        if cand_obs:
            clearance = self.obstacle_clearance(t, pos, cand_obs)
            for (i, k), d in zip(cand_obs, clearance, strict=True):
                if d < self.radius_m:
                    now.add(("obstacle", i, k))
                    dist[("obstacle", i, k)] = float(d)
        for i, j in cand_veh:
            dd = float(np.linalg.norm(pos[i] - pos[j]))
            if dd < self.separation_m:
                now.add(("vehicle", i, j))
                dist[("vehicle", i, j)] = dd
        for key in sorted(now - self._active):
            kind, a, b = key
            self.collisions.append((t, kind, a, b, dist[key]))
            what = f"obstacle {b}" if kind == "obstacle" else f"vehicle {b + 1}"
            log.warning(
                "t=%.2f s COLLISION: vehicle %d with %s (%.2f m)", t, a + 1, what, dist[key]
            )
        self._active = now

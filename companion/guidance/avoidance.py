"""Avoidance laws behind one interface: the paper's flow field and its rivals.

Every law maps the vehicles' states, the freestream each would fly without obstacles (the
formation reference velocity in the companion) and the obstacle estimates to a commanded
avoidance velocity ``v_h`` per vehicle, returned as a :class:`~companion.guidance.flow.FlowResult`
(``force = k_h (v_h - v_i)``, ``deflection = |v_h - v_inf|``), so that Algorithm 1
(:func:`companion.guidance.law.formation_command`) runs unchanged with any of them.

Pure: no I/O, no clocks; ENU, SI.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from companion.guidance.flow import FlowGains, FlowResult, ObstacleSet, induced_velocity

AVOIDANCE_LAWS: tuple[str, ...] = ("flow", "flow_sphere", "none")


def _no_avoidance(
    positions: np.ndarray, velocities: np.ndarray, freestreams: np.ndarray, m_obs: int, k_h: float
) -> FlowResult:
    n = positions.shape[0]
    v = freestreams.copy()
    return FlowResult(
        velocity=v,
        force=k_h * (v - velocities),
        active=np.zeros((n, m_obs), dtype=bool),
        inside=np.zeros((n, m_obs), dtype=bool),
        deflection=np.zeros(n),
        order=np.broadcast_to(np.arange(m_obs), (n, m_obs)).copy(),
    )


def bounding_spheres(obstacles: ObstacleSet) -> ObstacleSet:
    """The same obstacles as spheres of their bounding radius (largest semi-axis)."""
    if len(obstacles) == 0 or bool(obstacles.is_sphere.all()):
        return obstacles
    return ObstacleSet.spheres(
        obstacles.position, obstacles.velocity, obstacles.bounding_radius, ids=obstacles.ids
    )


def avoidance_field(
    law: str,
    positions: ArrayLike,
    velocities: ArrayLike,
    freestreams: ArrayLike | None,
    obstacles: ObstacleSet,
    gains: FlowGains | None = None,
) -> FlowResult:
    """``v_h`` of N vehicles past M obstacles by the avoidance law ``law`` (AVOIDANCE_LAWS)."""
    g = FlowGains() if gains is None else gains
    if law == "flow":
        return induced_velocity(positions, velocities, freestreams, obstacles, g)
    if law == "flow_sphere":
        return induced_velocity(positions, velocities, freestreams, bounding_spheres(obstacles), g)
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    vi = np.asarray(velocities, dtype=float).reshape(-1, 3)
    vinf = vi if freestreams is None else np.asarray(freestreams, dtype=float).reshape(-1, 3)
    if law == "none":
        return _no_avoidance(p, vi, vinf, len(obstacles), g.k_h)
    raise ValueError(f"unknown avoidance law {law!r} (known: {', '.join(AVOIDANCE_LAWS)})")

"""Avoidance laws behind one interface: the paper's flow field, and a registry for its rivals.

Every law maps the vehicles' states, the freestream each would fly without obstacles (the
formation reference velocity in the companion) and the obstacle estimates to a commanded
avoidance velocity ``v_h`` per vehicle, returned as a :class:`~companion.guidance.flow.FlowResult`
(``force = k_h (v_h - v_i)``, ``deflection = |v_h - v_inf|``), so that Algorithm 1
(:func:`companion.guidance.law.formation_command`) runs unchanged with any of them.

Laws (``AVOIDANCE_LAWS``)
-------------------------
* ``"flow"``: the paper's hydrodynamic flow (:func:`~companion.guidance.flow.induced_velocity`).
* ``"flow_sphere"``: the same on the obstacles' bounding spheres.
* ``"none"``: ``v_h = v_inf`` (no avoidance, the baseline).
* ``"apf"``, ``"orca"``, ``"cbf"``: the rivals the campaign compares (Khatib's artificial
  potential field, ORCA through RVO2-3D, a control-barrier-function safety filter solved with
  OSQP). They are the laboratory's (:mod:`flowswarm_lab.rivals`, which registers them with
  :func:`register_law` when imported): a vehicle flies the flow field and never loads their
  libraries.

Pure: no I/O, no clocks; ENU, SI.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from companion.guidance.flow import FlowGains, FlowResult, ObstacleSet, induced_velocity

__all__ = [
    "AVOIDANCE_LAWS",
    "FLOW_LAWS",
    "RIVAL_LAWS",
    "avoidance_field",
    "avoidance_result",
    "bounding_spheres",
    "no_avoidance",
    "register_law",
]

#: The laws of this module.
FLOW_LAWS: tuple[str, ...] = ("flow", "flow_sphere", "none")
#: The rivals, by name: flowswarm_lab.rivals implements and registers them.
RIVAL_LAWS: tuple[str, ...] = ("apf", "orca", "cbf")
AVOIDANCE_LAWS: tuple[str, ...] = FLOW_LAWS + RIVAL_LAWS

#: A rival: (positions, velocities, freestreams, obstacles, gains, params) -> FlowResult.
RivalField = Callable[[np.ndarray, np.ndarray, np.ndarray, ObstacleSet, FlowGains, Any], FlowResult]
_REGISTERED: dict[str, tuple[RivalField, Callable[[], Any]]] = {}


def register_law(name: str, field: RivalField, default_params: Callable[[], Any]) -> None:
    """Make the rival ``name`` (one of ``RIVAL_LAWS``) fly: ``field``, with ``default_params()``
    when the caller gives none."""
    if name not in RIVAL_LAWS:
        raise ValueError(f"{name!r} is not a rival law ({', '.join(RIVAL_LAWS)})")
    _REGISTERED[name] = (field, default_params)


def avoidance_result(
    v: np.ndarray,
    vi: np.ndarray,
    vinf: np.ndarray,
    active: np.ndarray,
    inside: np.ndarray,
    k_h: float,
) -> FlowResult:
    n, m = active.shape
    dv = v - vinf
    return FlowResult(
        velocity=v,
        force=k_h * (v - vi),
        active=active,
        inside=inside,
        deflection=np.sqrt(np.einsum("ij,ij->i", dv, dv)),
        order=np.broadcast_to(np.arange(m), (n, m)).copy(),
    )


def no_avoidance(
    positions: np.ndarray, velocities: np.ndarray, freestreams: np.ndarray, m_obs: int, k_h: float
) -> FlowResult:
    n = positions.shape[0]
    none = np.zeros((n, m_obs), dtype=bool)
    return avoidance_result(freestreams.copy(), velocities, freestreams, none, none.copy(), k_h)


def bounding_spheres(obstacles: ObstacleSet) -> ObstacleSet:
    """The same obstacles as spheres of their bounding radius (largest semi-axis)."""
    if len(obstacles) == 0 or bool(obstacles.is_sphere.all()):
        return obstacles
    return ObstacleSet.spheres(
        obstacles.position, obstacles.velocity, obstacles.bounding_radius, ids=obstacles.ids
    )


# ------------------------------------------------------------------------------------------------
# The interface
# ------------------------------------------------------------------------------------------------


def avoidance_field(
    law: str,
    positions: ArrayLike,
    velocities: ArrayLike,
    freestreams: ArrayLike | None,
    obstacles: ObstacleSet,
    gains: FlowGains | None = None,
    params: Any = None,
) -> FlowResult:
    """``v_h`` of N vehicles past M obstacles by the avoidance law ``law`` (AVOIDANCE_LAWS).

    ``freestreams=None`` means ``v_inf = v_i`` (Algorithm 1 literally). ``params`` are a rival
    law's parameters (default: the rival's own, :class:`flowswarm_lab.rivals.RivalParams`); the
    flow laws ignore them. A rival that is not registered is an error that says where it is.
    """
    g = FlowGains() if gains is None else gains
    if law == "flow":
        return induced_velocity(positions, velocities, freestreams, obstacles, g)
    if law == "flow_sphere":
        return induced_velocity(positions, velocities, freestreams, bounding_spheres(obstacles), g)
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    vi = np.asarray(velocities, dtype=float).reshape(-1, 3)
    vinf = vi if freestreams is None else np.asarray(freestreams, dtype=float).reshape(-1, 3)
    if law == "none":
        return no_avoidance(p, vi, vinf, len(obstacles), g.k_h)
    if law not in AVOIDANCE_LAWS:
        raise ValueError(f"unknown avoidance law {law!r} (known: {', '.join(AVOIDANCE_LAWS)})")
    if law not in _REGISTERED:
        raise ValueError(
            f"the {law!r} avoidance law is a rival of the laboratory's: import flowswarm_lab.rivals"
            " (pip install 'flowswarm[lab]') to fly it"
        )
    fn, default_params = _REGISTERED[law]
    return fn(p, vi, vinf, obstacles, g, default_params() if params is None else params)

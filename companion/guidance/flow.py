"""Hydrodynamic flow-field obstacle avoidance: the pure flow part of the guidance core.

Implements section II.A of Sato & Subbarao ("Three Dimensional Hydrodynamic Flow-Based Collision
Avoidance for UAV Formations Facing Emergent Dynamic Obstacles") and the flow part of their
Algorithm 1, with the paper's errors corrected (the README's "What the paper gets wrong": the
doublet's ``r^3``, the frame angles from inertial components with ``atan2``, the freestream).

Frames and units: the paper's z-up inertial frame (ENU); metres, seconds, m/s, newtons. Every
function is pure (no I/O, no clocks, no module state) and broadcasts over leading axes.

Contents
--------
* :func:`sphere_flow` - induced velocity of one doublet (sphere) obstacle, closed form.
* :func:`ellipsoid_flow` - exact flow past a triaxial ellipsoid (Lamb), re-exported from
  :mod:`companion.guidance.ellipsoid`; :func:`rankine_flow` - the paper's Rankine-body model.
* :class:`ObstacleSet`, :class:`FlowGains`, :class:`FlowResult` and :func:`induced_velocity` - the
  avoidance law for many vehicles and many obstacles (gates, buffer, sequential superposition).

Sphere model (paper note 4 (docs/paper-notes.md))
----------------------------
With ``U = v_inf - v_o``, ``d = r - r_o``, ``r = |d|``, ``n = d / r`` and the effective radius
``R = R_d + eps``::

    v_h = v_o + U + (R^3 / (2 r^3)) (U - 3 (U . n) n)            for r > R

This is exactly the paper's spherical-frame route (``T_I^D``, ``theta``, ``Phi``, ``T_E^D``,
``mu = -2 pi R^3 |U|``, with the corrected ``1/r^3`` theta term), without its singular angles.

Policies
--------
* ``|U| = 0`` (freestream equal to the obstacle velocity): the formula gives ``v_h = v_o``, no
  deflection, and that is what the flow functions return outside the body (the relative flow is
  linear in ``U``; the streamline geometry does not depend on ``|U|``). ``induced_velocity`` also
  skips an obstacle whose ``|U|`` is below ``FlowGains.min_freestream_mps`` (its direction is then
  noise-dominated), EXCEPT when the vehicle is inside the buffered body: the escape policy below
  always applies, with at least ``min_escape_speed_mps``.
* Inside or on the body (``r <= R``): a bounded command, continuous at ``r = R`` and with a
  strictly outward relative component for ``r < R``::

      w   = clip((1 - r/R) / escape_ramp, 0, 1)
      v_h = v_o + (1 - w) * 1.5 (U - (U.n) n) + w * max(|U|, min_escape_speed) * n

  ``1.5 (U - (U.n) n)`` is the surface flow at the radial projection of the point (so the command
  is continuous at ``r = R``). At ``r = 0`` the escape direction is inertial ``+z`` (climb),
  deterministic and independent of the flow. The same policy, with the ellipsoid's outward normal
  and ``s = sqrt(sum x^2/a^2)`` in place of ``r/R``, is used for ellipsoids.

  Consequence (paper note 17): the paper's formula used inside the buffer is unbounded there
  (a normal speed ``|U| (R^3/r^3 - 1)`` on the upstream half, 7 |U| at the ``R_d`` surface when
  ``eps = R_d``) and acts as a stiff barrier for a slow force-tracking loop. With the bounded
  policy and the paper's ``K_h = 0.3``, the scenario of paper note 17 at 2 m/s gets to -0.80 m
  (own-velocity freestream) / -0.66 m (reference freestream) of the ``R_d`` surface instead of
  -0.18 / +0.02 m:
  both collide or nearly do either way; with ``K_h = 3`` it keeps 0.90-1.42 m. Use a fast
  velocity loop (send ``v_h`` as a velocity setpoint) or a larger gain.
* Freestream (paper notes 5 and 17): the caller chooses ``v_inf``. The companion passes the
  formation reference velocity ``v_d``; Algorithm 1 literally uses the vehicle's own velocity
  ``v_i`` (``freestreams=None``), which feeds the tracking lag back into the flow.
* Gating, buffer and ordering of several obstacles: see :func:`induced_velocity` (sensing
  cylinder against the obstacle's bounding sphere, ``r_col < 0`` with the chain's current
  freestream, inside-the-buffer override; sequential superposition farthest first, nearest last).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.guidance.ellipsoid import (
    FloatArray,
    _dot,
    _matvec,
    ellipsoid_flow,
    ellipsoid_operator,
    lamb_alpha,
    rankine_body,
    rankine_flow,
)
from companion.guidance.kernels import sphere_chain

__all__ = [
    "FlowGains",
    "FlowResult",
    "ObstacleSet",
    "ellipsoid_flow",
    "induced_velocity",
    "lamb_alpha",
    "rankine_body",
    "rankine_flow",
    "sphere_flow",
    "sphere_operator",
]

_TINY = 1e-300
_CENTRE = 1e-24  # (r / R)^2 below which the point is "at the centre" (escape direction +z)
_UP = np.array([0.0, 0.0, 1.0])
_UP.setflags(write=False)
_EYE = np.eye(3)
_EYE.setflags(write=False)


# ------------------------------------------------------------------------------------------------
# Sphere (doublet)
# ------------------------------------------------------------------------------------------------


def _sphere_inside(
    v: FloatArray,
    d: FloatArray,
    u: FloatArray,
    vo: FloatArray,
    r2: FloatArray,
    R2: FloatArray,
    min_escape_speed: float,
    escape_ramp: float,
) -> FloatArray:
    """Apply the inside / on-surface escape blend to ``v`` in place (see module docstring)."""
    shape = v.shape[:-1]
    if d.shape != v.shape:
        d = np.broadcast_to(d, v.shape)
    if r2.shape != shape:
        r2 = np.broadcast_to(r2, shape)
    r = np.sqrt(r2)
    n = d / np.maximum(r, _TINY)[..., None]
    centre = r2 < _CENTRE * R2
    if centre.any():
        n[np.broadcast_to(centre, shape)] = _UP
    w = np.minimum(np.maximum((1.0 - r / np.sqrt(R2)) / escape_ramp, 0.0), 1.0)  # 0 outside
    n *= np.maximum(np.sqrt(_dot(u, u)), min_escape_speed)[..., None]
    n += vo
    n -= v
    n *= w[..., None]
    v += n
    return v


def sphere_flow(
    position: ArrayLike,
    freestream: ArrayLike,
    obstacle_position: ArrayLike,
    obstacle_velocity: ArrayLike,
    radius: ArrayLike,
    *,
    min_escape_speed: float = 0.5,
    escape_ramp: float = 0.25,
) -> FloatArray:
    """Absolute induced velocity ``v_h`` (m/s, inertial) of the doublet model of one sphere.

    ``v_h = v_o + U + (R^3 / (2 r^3)) (U - 3 (U . n) n)`` with
    ``U = freestream - obstacle_velocity``, ``d = position - obstacle_position``, ``n = d / |d|``.
    No gating.

    ``position``, ``obstacle_position`` (m) and ``freestream``, ``obstacle_velocity`` (m/s) are
    (..., 3) and broadcast together (e.g. vehicles (N, 1, 3) against obstacles (1, M, 3));
    ``radius`` (m, > 0) is the EFFECTIVE radius ``R_d + eps`` and broadcasts with the leading axes.
    Returns (..., 3).

    ``|U| = 0``: ``v_h = v_o`` outside (no deflection). Inside / on the sphere (``r <= R``,
    including ``r = 0``): the bounded outward blend of the module docstring
    (``min_escape_speed`` m/s, ``escape_ramp`` dimensionless in (0, 1]); continuous at ``r = R``,
    +z escape at ``r = 0``.
    """
    vo = np.asarray(obstacle_velocity, dtype=float)
    u = np.subtract(freestream, vo, dtype=float)
    d = np.subtract(position, obstacle_position, dtype=float)
    R2 = np.square(np.asarray(radius, dtype=float))
    r2 = _dot(d, d)
    # q = (R / max(r, R))^2, so k = R^3 / (2 r^3) = q^1.5 / 2 outside and 1/2 inside (the surface
    # flow at the radial projection, which the inside blend starts from).
    q = R2 / np.maximum(r2, R2)
    maybe_inside = q.max() >= 1.0  # some r <= R (NaN input compares False and passes through)
    k2 = q * np.sqrt(q)  # 2 k
    c = _dot(u, d)
    c *= k2
    c /= np.maximum(r2, _TINY) if maybe_inside else r2
    c *= -1.5  # c = -3 k (U . d) / r^2
    k2 *= 0.5
    k2 += 1.0  # 1 + k
    v = u * k2[..., None]
    v += c[..., None] * d
    v += vo
    if maybe_inside:
        if not 0.0 < escape_ramp <= 1.0:
            raise ValueError(f"escape_ramp must be in (0, 1], got {escape_ramp}")
        v = _sphere_inside(v, d, u, vo, r2, R2, min_escape_speed, escape_ramp)
    return v


def _sphere_operator_r2(
    d: FloatArray, r2: FloatArray, R2: FloatArray, escape_ramp: float
) -> tuple[FloatArray, FloatArray | None, NDArray[np.bool_]]:
    """:func:`sphere_operator` from precomputed ``r2 = |d|^2`` and ``R2 = R^2`` (same shape).

    Returns ``e = None`` when no point is inside (the escape term is then zero everywhere).
    """
    q = R2 / np.maximum(r2, R2)
    k = np.sqrt(q)
    k *= q
    k *= 0.5  # R^3 / (2 r^3), clipped to 1/2 inside
    n = d / np.sqrt(np.maximum(r2, _TINY))[..., None]
    inside = r2 < R2
    any_inside = bool(inside.any())
    if any_inside:
        centre = r2 < _CENTRE * R2
        if centre.any():
            n[centre] = _UP
    F = n[..., :, None] * n[..., None, :]
    F *= (-3.0 * k)[..., None, None]
    k += 1.0
    F += k[..., None, None] * _EYE
    if not any_inside:
        return F, None, inside
    w = np.sqrt(r2 / R2)
    np.subtract(1.0, w, out=w)
    w /= escape_ramp
    w = np.minimum(np.maximum(w, 0.0), 1.0)
    F *= (1.0 - w)[..., None, None]
    n *= w[..., None]
    return F, n, inside


def sphere_operator(
    offset: ArrayLike, radius: ArrayLike, *, escape_ramp: float = 0.25
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Geometry-only part of the sphere flow: ``(F, e, inside)``.

    With ``U = v_inf - v_o``: ``sphere_flow(...) = v_o + F @ U + max(|U|, min_escape_speed) * e``.
    ``offset`` (..., 3) is ``position - obstacle_position`` (m), ``radius`` the effective radius
    (m). ``F = (1 + k) I - 3 k n n^T`` (times ``1 - w`` inside), ``e = w n``, ``inside = r < R``.
    """
    if not 0.0 < escape_ramp <= 1.0:
        raise ValueError(f"escape_ramp must be in (0, 1], got {escape_ramp}")
    d = np.asarray(offset, dtype=float)
    r2 = _dot(d, d)
    r2, R2 = np.broadcast_arrays(r2, np.square(np.asarray(radius, dtype=float)))
    d = np.broadcast_to(d, (*r2.shape, 3))
    F, e, inside = _sphere_operator_r2(d, r2, R2, escape_ramp)
    return F, (np.zeros(d.shape) if e is None else e), inside


# ------------------------------------------------------------------------------------------------
# Obstacles, gains, result
# ------------------------------------------------------------------------------------------------


_EMPTY_SET: ObstacleSet | None = None  # (ObstacleSet.empty)


@dataclass(frozen=True, eq=False)
class ObstacleSet:
    """M obstacles as arrays (inertial frame, SI). Spheres and ellipsoids may be mixed.

    * ``position`` (M, 3) m, ``velocity`` (M, 3) m/s: centre and its velocity (e.g. KF estimate);
    * ``semi_axes`` (M, 3) m: PHYSICAL semi-axes (a sphere has three equal ones, ``R_d``); the flow
      uses ``semi_axes + FlowGains.buffer_m``;
    * ``rotation`` (M, 3, 3): body-to-inertial rotation of each ellipsoid (identity for spheres);
    * ``is_sphere`` (M,) bool: use the closed-form doublet (radius = largest semi-axis);
    * ``ids`` (M,) int64: caller's identifiers (default ``0..M-1``), carried along untouched.

    Build with :meth:`spheres`, :meth:`ellipsoids`, :meth:`empty`, :meth:`concat`.
    """

    position: FloatArray
    velocity: FloatArray
    semi_axes: FloatArray
    rotation: FloatArray
    is_sphere: NDArray[np.bool_]
    ids: NDArray[np.int64] = field(default=None)  # type: ignore[assignment]
    bounding_radius: FloatArray = field(init=False, repr=False)
    """Largest physical semi-axis (M,), m (derived)."""

    def __post_init__(self) -> None:
        pos = np.array(self.position, dtype=float).reshape(-1, 3)
        m = pos.shape[0]
        vel = np.array(self.velocity, dtype=float).reshape(m, 3)
        ax = np.array(self.semi_axes, dtype=float).reshape(m, 3)
        rot = np.array(self.rotation, dtype=float).reshape(m, 3, 3)
        sph = np.array(self.is_sphere, dtype=bool).reshape(m)
        ids = np.arange(m) if self.ids is None else np.array(self.ids).reshape(m)
        for name, val in (
            ("position", pos),
            ("velocity", vel),
            ("semi_axes", ax),
            ("rotation", rot),
            ("is_sphere", sph),
            ("ids", ids),
        ):
            object.__setattr__(self, name, val)
        object.__setattr__(self, "bounding_radius", ax.max(axis=1, initial=0.0))

    def __len__(self) -> int:
        return int(self.position.shape[0])

    @classmethod
    def owning(
        cls,
        position: FloatArray,
        velocity: FloatArray,
        semi_axes: FloatArray,
        rotation: FloatArray,
        is_sphere: NDArray[np.bool_],
        ids: NDArray[np.int64],
    ) -> ObstacleSet:
        """A set that takes arrays made for it as they are, without the copies and checks of
        the constructor (a guidance tick's own arrays): float (M, 3), (M, 3), (M, 3),
        (M, 3, 3), bool (M,) and int64 (M,), which nobody else writes to."""
        obj = object.__new__(cls)
        for name, val in (
            ("position", position),
            ("velocity", velocity),
            ("semi_axes", semi_axes),
            ("rotation", rotation),
            ("is_sphere", is_sphere),
            ("ids", ids),
            ("bounding_radius", semi_axes.max(axis=1, initial=0.0)),
        ):
            object.__setattr__(obj, name, val)
        return obj

    @classmethod
    def spheres(
        cls,
        positions: ArrayLike,
        velocities: ArrayLike,
        radii: ArrayLike,
        ids: ArrayLike | None = None,
    ) -> ObstacleSet:
        """Spheres of physical radius ``radii`` (m; scalar or (M,)) at ``positions`` (M, 3)."""
        pos = np.array(positions, dtype=float).reshape(-1, 3)
        m = pos.shape[0]
        r = np.broadcast_to(np.asarray(radii, dtype=float), (m,))
        return cls(
            position=pos,
            velocity=np.broadcast_to(np.asarray(velocities, dtype=float), (m, 3)),
            semi_axes=np.repeat(r[:, None], 3, axis=1),
            rotation=np.broadcast_to(np.eye(3), (m, 3, 3)),
            is_sphere=np.ones(m, dtype=bool),
            ids=ids,
        )

    @classmethod
    def ellipsoids(
        cls,
        positions: ArrayLike,
        velocities: ArrayLike,
        semi_axes: ArrayLike,
        rotations: ArrayLike | None = None,
        ids: ArrayLike | None = None,
    ) -> ObstacleSet:
        """Ellipsoids: semi-axes (M, 3) m, rotations (M, 3, 3) body-to-inertial (default I)."""
        pos = np.array(positions, dtype=float).reshape(-1, 3)
        m = pos.shape[0]
        rot = np.eye(3) if rotations is None else np.asarray(rotations, dtype=float)
        return cls(
            position=pos,
            velocity=np.broadcast_to(np.asarray(velocities, dtype=float), (m, 3)),
            semi_axes=np.broadcast_to(np.asarray(semi_axes, dtype=float), (m, 3)),
            rotation=np.broadcast_to(rot, (m, 3, 3)),
            is_sphere=np.zeros(m, dtype=bool),
            ids=ids,
        )

    @classmethod
    def empty(cls) -> ObstacleSet:
        """No obstacles (M = 0): one instance, built once (it has no element to change; a
        companion asks for it on every tick without obstacles)."""
        global _EMPTY_SET
        if _EMPTY_SET is None:
            _EMPTY_SET = cls(
                position=np.zeros((0, 3)),
                velocity=np.zeros((0, 3)),
                semi_axes=np.zeros((0, 3)),
                rotation=np.zeros((0, 3, 3)),
                is_sphere=np.zeros(0, dtype=bool),
            )
        return _EMPTY_SET

    @classmethod
    def concat(cls, *sets: ObstacleSet) -> ObstacleSet:
        """Concatenate sets (ids are kept as given); one set is returned as it is (a set owns
        copies of its arrays)."""
        if not sets:
            return cls.empty()
        if len(sets) == 1:
            return sets[0]
        return cls(
            position=np.concatenate([s.position for s in sets]),
            velocity=np.concatenate([s.velocity for s in sets]),
            semi_axes=np.concatenate([s.semi_axes for s in sets]),
            rotation=np.concatenate([s.rotation for s in sets]),
            is_sphere=np.concatenate([s.is_sphere for s in sets]),
            ids=np.concatenate([s.ids for s in sets]),
        )

    def take(self, index: ArrayLike) -> ObstacleSet:
        """Subset / permutation of the obstacles (ids follow their rows)."""
        i = np.asarray(index)
        return ObstacleSet(
            position=self.position[i],
            velocity=self.velocity[i],
            semi_axes=self.semi_axes[i],
            rotation=self.rotation[i],
            is_sphere=self.is_sphere[i],
            ids=self.ids[i],
        )


EllipsoidModel = Literal["lamb", "rankine"]


@dataclass(frozen=True)
class FlowGains:
    """Parameters of the avoidance law (defaults: paper Tables 2 and 3).

    * ``k_h`` (N s/m): velocity-tracking gain of ``f_h = k_h (v_h - v_i)`` (Table 3: 0.3; see
      paper note 17 - with ``m = 1.023 kg`` that is a 3.4 s lag and it collides at 2 m/s).
    * ``buffer_m`` (m): ``eps``, added to the radius / every semi-axis.
    * ``sensing_radius_m``, ``sensing_half_height_m`` (m): the vehicle's sensing cylinder.
    * ``min_freestream_mps`` (m/s): obstacles with ``|v_inf - v_o|`` below this are skipped
      (unless the vehicle is inside their buffered body).
    * ``min_escape_speed_mps`` (m/s, > 0): lower bound of the outward escape speed inside a body.
    * ``escape_ramp`` (-, in (0, 1]): depth fraction over which the escape blend reaches 1.
    * ``ellipsoid_model``: ``"lamb"`` (exact) or ``"rankine"`` (the paper's source-sink body).

    flowswarm's own law (each 0 = the paper's Algorithm 1; :data:`companion.guidance.law.PRESETS`
    switches them together):

    * ``gate_width`` (-, in [0, 1]): the collision-risk gate made smooth. The paper applies an
      obstacle while ``r_col = U . d < 0`` and drops it at once when ``r_col`` changes sign, where
      its flow differs from the freestream by up to ``0.5 |U|``. With ``c = U . d / (|U| |d|)``
      the obstacle's flow is blended in with ``smoothstep((gate_width - c) / (2 gate_width))``:
      all of it while ``c <= -gate_width``, none once ``c >= gate_width``.
    * ``miss_gate`` (-, 0 or > 1): the miss-distance gate. An obstacle is applied only to a vehicle
      whose straight relative path (along the chain's ``U``) would pass it closer than
      ``miss_gate R`` (``R`` its buffered radius), fully within ``R``:
      ``smoothstep((miss_gate R - rho) / ((miss_gate - 1) R))`` with ``rho`` the distance from
      the centre to that path. A vehicle that would miss the body is not deflected (the paper's
      doublet deflects every vehicle near it, and a formation pays for it in re-forming); one
      deflected out of the collision cylinder is let go at its edge. 0: off.
    * ``side_offset`` (-, in [0, 1]): a deterministic side choice on the stagnation line. With
      ``U0 = v_inf - v_o`` (the chain's first freestream) and ``rho`` the distance of the vehicle
      from the line through the centre along ``U0``, the flow is evaluated at the offset moved by
      ``rho0 (1 - rho^2/rho0^2)^2 min(1, (r - R) / rho0) (U0/|U0| x z)`` for ``rho < rho0 =
      side_offset R``: a vehicle on or near the line passes the obstacle on the right of its
      relative motion (every companion the same way, from the geometry alone) instead of
      stalling at the stagnation point. Zero inside and on the buffered body (the escape policy
      is untouched), never moving the evaluation point into it (the shift is at most ``r - R``).
    * ``peer_radius_m``, ``peer_buffer_m`` (m): peers as moving doublets. With ``peer_radius_m``
      > 0, every other vehicle of the call, at its position and with its velocity, is a sphere of
      radius ``peer_radius_m`` (the contact distance, twice the vehicle radius) and buffer
      ``peer_buffer_m`` in the same chain as the obstacles, so vehicles flow around each other.
      Formation mates flying their slots have ``|U| ~ 0`` and are skipped by the freestream gate.
    """

    k_h: float = 0.3
    buffer_m: float = 1.0
    sensing_radius_m: float = 10.0
    sensing_half_height_m: float = 3.0
    min_freestream_mps: float = 0.05
    min_escape_speed_mps: float = 0.5
    escape_ramp: float = 0.25
    ellipsoid_model: EllipsoidModel = "lamb"
    gate_width: float = 0.0
    miss_gate: float = 0.0
    side_offset: float = 0.0
    peer_radius_m: float = 0.0
    peer_buffer_m: float = 0.5

    def __post_init__(self) -> None:
        checks = (
            ("k_h", self.k_h >= 0.0),
            ("buffer_m", self.buffer_m >= 0.0),
            ("sensing_radius_m", self.sensing_radius_m > 0.0),
            ("sensing_half_height_m", self.sensing_half_height_m > 0.0),
            ("min_freestream_mps", self.min_freestream_mps >= 0.0),
            ("min_escape_speed_mps", self.min_escape_speed_mps > 0.0),
            ("escape_ramp", 0.0 < self.escape_ramp <= 1.0),
            ("ellipsoid_model", self.ellipsoid_model in ("lamb", "rankine")),
            ("gate_width", 0.0 <= self.gate_width <= 1.0),
            ("miss_gate", self.miss_gate == 0.0 or self.miss_gate > 1.0),
            ("side_offset", 0.0 <= self.side_offset <= 1.0),
            ("peer_radius_m", self.peer_radius_m >= 0.0),
            ("peer_buffer_m", self.peer_buffer_m >= 0.0),
        )
        for name, ok in checks:
            if not ok:  # also catches NaN, whose comparisons are False
                raise ValueError(f"FlowGains.{name} out of range: {getattr(self, name)!r}")


@dataclass(frozen=True, eq=False)
class FlowResult:
    """Output of :func:`induced_velocity` for N vehicles and M obstacles (inertial, SI).

    * ``velocity`` (N, 3) m/s: ``v_h``, the induced (commanded) velocity;
    * ``force`` (N, 3) N: ``f_h = k_h (v_h - v_i)``;
    * ``active`` (N, M) bool: obstacle ``j`` was applied to vehicle ``i`` (passed the gates);
    * ``inside`` (N, M) bool: vehicle ``i`` is inside obstacle ``j``'s buffered body;
    * ``deflection`` (N,) m/s: ``|v_h - v_inf|``;
    * ``order`` (N, M) int: obstacle indices in the order they were considered (irrelevant ones,
      i.e. neither sensed nor containing the vehicle, first; then farthest first, nearest last).
    """

    velocity: FloatArray
    force: FloatArray
    active: NDArray[np.bool_]
    inside: NDArray[np.bool_]
    deflection: FloatArray
    order: NDArray[np.intp]


# ------------------------------------------------------------------------------------------------
# The avoidance law
# ------------------------------------------------------------------------------------------------


def _ellipsoid_inside(d: FloatArray, semi_axes: FloatArray, rot: FloatArray) -> NDArray[np.bool_]:
    x = (np.swapaxes(rot, -1, -2) @ d[..., None])[..., 0]
    return ((x / semi_axes) ** 2).sum(axis=-1) < 1.0


def induced_velocity(
    positions: ArrayLike,
    velocities: ArrayLike,
    freestreams: ArrayLike | None,
    obstacles: ObstacleSet,
    gains: FlowGains | None = None,
    *,
    compiled: bool = True,
) -> FlowResult:
    """Induced velocity ``v_h`` and tracking force ``f_h`` for N vehicles and M obstacles.

    Algorithm 1 (flow part), vectorised. Arguments (inertial frame, SI):

    * ``positions`` (N, 3) m, ``velocities`` (N, 3) m/s: vehicle states ``r_i``, ``v_i``;
    * ``freestreams`` (N, 3) m/s: the uniform flow ``v_inf`` each vehicle starts from. The
      companion passes the formation reference velocity ``v_d`` (paper note 17: with a slow
      tracking loop, Algorithm 1's literal choice ``v_inf = v_i`` feeds the vehicle's own lag back
      into the flow and collides). ``None`` means Algorithm 1 literally: ``v_inf = v_i``;
    * ``obstacles``: an :class:`ObstacleSet` of M spheres / ellipsoids;
    * ``gains``: :class:`FlowGains` (default: the paper's values).

    Gates (per vehicle-obstacle pair):

    * sensing: the obstacle's physical bounding sphere (radius = largest semi-axis ``b``) must
      enter the vehicle's vertical sensing cylinder: ``hypot(dx, dy) - b <= sensing_radius_m`` and
      ``|dz| - b <= sensing_half_height_m`` (``d`` = vehicle minus obstacle centre);
    * collision risk: ``r_col = (v_inf - v_o) . (r_i - r_o) < 0`` (closing), evaluated with the
      CURRENT freestream of the sequential chain, and ``|v_inf - v_o| >= min_freestream_mps``;
    * override: a vehicle inside an obstacle's buffered body (``R_d + eps``, or semi-axes + eps)
      always gets that obstacle's escape command, whatever the other gates say.

    Sequential superposition (paper note 6): the active obstacles are applied one after another,
    each taking the previous result as its freestream, FARTHEST FIRST and NEAREST LAST (distance =
    centre distance minus the buffered bounding radius; exact ties broken by obstacle position, so
    the result does not depend on the input order). Tangency then holds exactly on the nearest,
    most dangerous obstacle. Obstacles neither sensed nor containing the vehicle are never applied.
    Vectorised over vehicles; the only Python loop is over the ranks of the chain.

    Spheres use the closed-form doublet; ellipsoids the exact Lamb flow (``ellipsoid_model =
    "lamb"``) or the paper's Rankine body (``"rankine"``; slower, and wrong for misaligned axes).
    Valid finite input never produces NaN (``r = 0`` and ``|U| = 0`` included); a NaN obstacle row
    fails every gate and so affects no vehicle.

    ``compiled``: when every obstacle is a sphere, the chain runs in the compiled kernel
    :func:`kernels.sphere_chain` (the same arithmetic in scalar loops, far less overhead for a
    companion's handful of obstacles); False forces the numpy implementation.
    """
    g = FlowGains() if gains is None else gains
    p = np.asarray(positions, dtype=float).reshape(-1, 3)
    vi = np.asarray(velocities, dtype=float).reshape(-1, 3)
    vinf = vi if freestreams is None else np.asarray(freestreams, dtype=float).reshape(-1, 3)
    n_veh = p.shape[0]
    m_obs = len(obstacles)
    cols = chain_columns(p, vi, obstacles, g)
    if cols.owner.shape[0] == 0 or n_veh == 0:
        v = vinf.copy()
        return FlowResult(
            velocity=v,
            force=g.k_h * (v - vi),
            active=np.zeros((n_veh, m_obs), dtype=bool),
            inside=np.zeros((n_veh, m_obs), dtype=bool),
            deflection=np.zeros(n_veh),
            order=np.broadcast_to(np.arange(m_obs), (n_veh, m_obs)).copy(),
        )

    if compiled and bool(obstacles.is_sphere.all()):
        v, active, inside, deflection, order = _compiled_spheres(p, vi, vinf, cols, g)
        active, inside, order = obstacle_columns(active, inside, order, m_obs)
        return FlowResult(v, g.k_h * (v - vi), active, inside, deflection, order)
    d, r2, sensed, F, e, inside, eff_bound = _flow_operators(p, vinf, obstacles, cols, g)
    relevant = sensed | inside
    if cols.peers:
        relevant[:, m_obs:] &= ~np.eye(n_veh, dtype=bool)  # a vehicle is not its own peer
    order = _chain_order(cols.position, r2, eff_bound, relevant)
    v, active = _apply_chain(p, vinf, obstacles, cols, g, d, sensed, F, e, inside, relevant, order)
    dv = v - vinf
    active, inside, order = obstacle_columns(active, inside, order, m_obs)
    return FlowResult(
        velocity=v,
        force=g.k_h * (v - vi),
        active=active,
        inside=inside,
        deflection=np.sqrt(_dot(dv, dv)),
        order=order,
    )


@dataclass(frozen=True, eq=False)
class ChainColumns:
    """The bodies of the chain as arrays: the M obstacles, then (peers as doublets, ``peers``)
    the N vehicles as spheres; ``owner[j]`` is the vehicle a column is (-1: an obstacle)."""

    position: FloatArray  # (M', 3)
    velocity: FloatArray  # (M', 3)
    bound: FloatArray  # (M',) physical bounding radius
    buffer: FloatArray  # (M',) buffer added to it (and to an ellipsoid's semi-axes)
    owner: NDArray[np.intp]  # (M',)
    peers: bool


def chain_columns(
    p: FloatArray, vi: FloatArray, obstacles: ObstacleSet, g: FlowGains
) -> ChainColumns:
    """The chain's columns for the vehicles at ``p`` with velocities ``vi`` (see
    :class:`ChainColumns`): the peers are appended when ``g.peer_radius_m > 0`` and there are at
    least two vehicles. The one construction both the numpy chain and the kernel use."""
    m = len(obstacles)
    n = p.shape[0]
    if g.peer_radius_m > 0.0 and n > 1:
        return ChainColumns(
            np.concatenate((obstacles.position, p)),
            np.concatenate((obstacles.velocity, vi)),
            np.concatenate((obstacles.bounding_radius, np.full(n, g.peer_radius_m))),
            np.concatenate((np.full(m, g.buffer_m), np.full(n, g.peer_buffer_m))),
            np.concatenate((np.full(m, -1, dtype=np.intp), np.arange(n, dtype=np.intp))),
            True,
        )
    return ChainColumns(
        obstacles.position, obstacles.velocity, obstacles.bounding_radius,
        np.full(m, g.buffer_m), np.full(m, -1, dtype=np.intp), False,
    )  # fmt: skip


def obstacle_columns(active, inside, order, m_obs: int):
    """``active``, ``inside`` and ``order`` of the obstacles alone (the peers' columns dropped;
    the order keeps the obstacles' relative order)."""
    if active.shape[1] == m_obs:
        return active, inside, order
    n = order.shape[0]
    return active[:, :m_obs], inside[:, :m_obs], order[order < m_obs].reshape(n, m_obs)


def _compiled_spheres(p, vi, vinf, cols: ChainColumns, g: FlowGains):
    """The chain past spheres only, by :func:`kernels.sphere_chain`: ``v, active, inside,
    deflection, order`` over the chain's columns."""
    return sphere_chain(
        np.ascontiguousarray(p),
        np.ascontiguousarray(vi),
        np.ascontiguousarray(vinf),
        np.ascontiguousarray(cols.position, dtype=float),
        np.ascontiguousarray(cols.velocity, dtype=float),
        np.ascontiguousarray(cols.bound, dtype=float),
        np.ascontiguousarray(cols.buffer, dtype=float),
        np.ascontiguousarray(cols.owner, dtype=np.intp),
        g.sensing_radius_m,
        g.sensing_half_height_m,
        g.min_freestream_mps**2,
        g.min_escape_speed_mps,
        g.escape_ramp,
        g.gate_width,
        g.miss_gate,
        g.side_offset,
    )


def side_shift(d: FloatArray, u0: FloatArray, big_r: FloatArray, side_offset: float) -> FloatArray:
    """The offset of the side choice (see ``FlowGains.side_offset``) for offsets ``d`` (..., 3),
    first freestreams ``u0`` (..., 3) and buffered radii ``big_r`` (...): the point the flow is
    evaluated at is ``d + side_shift(...)``."""
    uu = _dot(u0, u0)
    uhat = u0 / np.sqrt(np.maximum(uu, _TINY))[..., None]
    along = _dot(d, uhat)
    rho2 = _dot(d, d) - along * along
    rho0 = side_offset * big_r
    near = np.maximum(1.0 - rho2 / np.maximum(rho0 * rho0, _TINY), 0.0)
    fade = np.clip((np.sqrt(_dot(d, d)) - big_r) / np.maximum(rho0, _TINY), 0.0, 1.0)
    right = np.stack((uhat[..., 1], -uhat[..., 0], np.zeros_like(uu)), axis=-1)  # uhat x z
    return (rho0 * near * near * fade)[..., None] * right


def _flow_operators(p: FloatArray, vinf: FloatArray, obstacles: ObstacleSet, cols: ChainColumns,
                    g: FlowGains):  # fmt: skip
    """The geometry of every vehicle-column pair, before the chain: ``d`` (N, M', 3) vehicle
    minus centre, ``r2`` its square length, ``sensed`` (the sensing-cylinder gate), the
    operators ``F`` (N, M', 3, 3) and escape directions ``e`` (None: nobody inside) with
    ``v_h = v_o + F U + max(|U|, v_esc) e``, ``inside`` the buffered body, and the buffered
    bounding radii ``eff_bound`` (M',). Sphere operators are computed for every column (cheap)
    and replaced for ellipsoids (Lamb; Rankine bodies are evaluated in the chain itself). With
    the side choice, the operators are evaluated at the shifted offsets (the gates are not)."""
    d = p[:, None, :] - cols.position[None, :, :]  # (N, M', 3)
    r2 = _dot(d, d)
    bound = cols.bound  # (M',) physical
    sensed = np.hypot(d[..., 0], d[..., 1]) - bound <= g.sensing_radius_m
    sensed &= np.abs(d[..., 2]) - bound <= g.sensing_half_height_m
    eff_bound = bound + cols.buffer
    d_flow, r2_flow = d, r2
    if g.side_offset > 0.0:
        d_flow = d + side_shift(d, vinf[:, None, :] - cols.velocity[None, :, :], eff_bound,
                                g.side_offset)  # fmt: skip
        r2_flow = _dot(d_flow, d_flow)
    R2 = np.square(eff_bound)
    F, e, _ = _sphere_operator_r2(d_flow, r2_flow, R2, g.escape_ramp)
    inside = r2 < R2  # (the shift is zero there: d_flow = d)
    if not bool(obstacles.is_sphere.all()):
        ell = np.flatnonzero(~obstacles.is_sphere)
        eff = obstacles.semi_axes[ell] + g.buffer_m
        rot = obstacles.rotation[ell]
        if g.ellipsoid_model == "rankine":
            inside[:, ell] = _ellipsoid_inside(d[:, ell], eff, rot)
        else:
            F[:, ell], e_ell, inside[:, ell] = ellipsoid_operator(
                d_flow[:, ell], eff, rot, escape_ramp=g.escape_ramp
            )
            if e is None:
                e = np.zeros(d.shape)
            e[:, ell] = e_ell
    return d, r2, sensed, F, e, inside, eff_bound


def _chain_order(
    position: FloatArray, r2: FloatArray, eff_bound: FloatArray, relevant: NDArray[np.bool_]
) -> NDArray[np.intp]:
    """Each vehicle's columns in the order of the chain (N, M'): irrelevant pairs first (never
    applied), then farthest first, nearest last; exact ties broken by the body's position, so
    that the result does not depend on the input order."""
    keys = np.empty((4, *r2.shape))
    keys[0] = position[:, 2]
    keys[1] = position[:, 1]
    keys[2] = position[:, 0]
    np.subtract(eff_bound, np.sqrt(r2), out=keys[3])  # minus the clearance
    keys[3][~relevant] = -np.inf
    return np.lexsort(keys, axis=-1)


def risk_gate(u: FloatArray, d: FloatArray, uu: FloatArray, gate_width: float,
              miss_gate: float = 0.0, big_r: FloatArray | float = 1.0) -> FloatArray:  # fmt: skip
    """The collision-risk gate's weight in [0, 1] (N,) for relative freestreams ``u``, offsets
    ``d`` (N, 3) and buffered radii ``big_r``: the paper's ``U . d < 0`` (``gate_width = 0``) or
    its smooth version (``FlowGains.gate_width``), times the miss-distance gate
    (``FlowGains.miss_gate``)."""
    ud = _dot(u, d)
    if gate_width <= 0.0:
        w = (ud < 0.0).astype(float)
    else:
        c = ud / np.sqrt(np.maximum(uu * _dot(d, d), _TINY))
        s = np.clip((gate_width - c) / (2.0 * gate_width), 0.0, 1.0)
        w = s * s * (3.0 - 2.0 * s)
    if miss_gate > 0.0:
        rho = np.sqrt(np.maximum(_dot(d, d) - ud * ud / np.maximum(uu, _TINY), 0.0))
        s = np.clip((miss_gate * big_r - rho) / ((miss_gate - 1.0) * big_r), 0.0, 1.0)
        w *= s * s * (3.0 - 2.0 * s)
    return w


def _apply_chain(p, vinf, obstacles, cols, g, d, sensed, F, e, inside, relevant, order):
    """Sequential superposition along ``order``: each relevant column, when its gates pass
    with the chain's current freestream, replaces the velocity by its flow (blended by the
    smooth gate's weight). Returns ``v`` (N, 3) and ``active`` (N, M'). Vectorised over
    vehicles; the loop is over the ranks."""
    n_veh, m_cols = order.shape
    n_rank = int(relevant.sum(axis=1).max())
    v = vinf.copy()
    active = np.zeros(order.shape, dtype=bool)
    if not n_rank:
        return v, active
    m_obs = len(obstacles)
    sph = np.ones(m_cols, dtype=bool)
    sph[:m_obs] = obstacles.is_sphere
    use_rankine = g.ellipsoid_model == "rankine" and not bool(sph.all())
    # Gather each vehicle's last n_rank columns, rank-major so rank slices are contiguous.
    rows = np.arange(n_veh)[None, :]
    sel = order[:, m_cols - n_rank :].T  # (K, N)
    F_s = F[rows, sel]  # (K, N, 3, 3): [j, i] = F[i, sel[j, i]]
    d_s = d[rows, sel]
    vo_s = cols.velocity[sel]
    sensed_s = sensed[rows, sel]
    inside_s = inside[rows, sel]
    relevant_s = relevant[rows, sel]
    big_r_s = (cols.bound + cols.buffer)[sel]
    e_s = None if e is None else e[rows, sel]
    any_inside = inside_s.any(axis=1).tolist()
    ell_s = (~sph)[sel] if use_rankine else None
    act_s = np.zeros((n_rank, n_veh), dtype=bool)
    umin2 = g.min_freestream_mps**2
    vesc = g.min_escape_speed_mps
    dot, matvec = _dot, _matvec
    for j in range(n_rank):
        vo = vo_s[j]
        u = v - vo
        uu = dot(u, u)
        act = act_s[j]
        cand = sensed_s[j] & relevant_s[j]
        if umin2 > 0.0:
            cand &= uu >= umin2
        ins = inside_s[j] & relevant_s[j] if any_inside[j] else None
        if not (cand.any() or (ins is not None and ins.any())):
            continue  # (peers flying their slots, a rank nobody has: nothing changes)
        w = risk_gate(u, d_s[j], uu, g.gate_width, g.miss_gate, big_r_s[j])  # with the chain's U
        w[~cand] = 0.0
        if ins is not None:
            w[ins] = 1.0
        np.greater(w, 0.0, out=act)
        if not act.any():
            continue
        vn = matvec(F_s[j], u)
        vn += vo
        if any_inside[j] and e_s is not None:
            vn += np.maximum(np.sqrt(uu), vesc)[:, None] * e_s[j]
        if ell_s is not None:
            rk = act & ell_s[j]
            if rk.any():
                k = sel[j, rk]
                vn[rk] = rankine_flow(
                    p[rk],
                    v[rk],
                    obstacles.position[k],
                    obstacles.velocity[k],
                    obstacles.semi_axes[k] + g.buffer_m,
                    obstacles.rotation[k],
                    min_escape_speed=vesc,
                    escape_ramp=g.escape_ramp,
                )
        full = w >= 1.0
        np.copyto(v, vn, where=full[:, None])
        part = act & ~full
        if part.any():
            v[part] += w[part, None] * (vn[part] - v[part])
    active[rows, sel] = act_s
    return v, active

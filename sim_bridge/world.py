"""The obstacle world and simulated noisy sensing.

Pure functions of time: obstacles move at constant velocity or along waypoints (from the scenario
file), and each vehicle's sensor reports the obstacles whose surface enters its sensing cylinder
(radius x +-half-height, centred on the vehicle), with Gaussian position noise. ENU (z up), SI.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from companion.scenario import ObstacleSpec
from companion.wire import DetectionBatch


@dataclass(frozen=True)
class ObstacleStates:
    """True obstacle states at one instant, stacked over M obstacles."""

    ids: np.ndarray  # (M,) int, 0-based index in the scenario
    position_m: np.ndarray  # (M, 3)
    velocity_mps: np.ndarray  # (M, 3)
    semi_axes_m: np.ndarray  # (M, 3)
    rotation: np.ndarray  # (M, 3, 3) body -> inertial
    is_sphere: np.ndarray  # (M,) bool


@dataclass(frozen=True)
class Detections:
    """One vehicle's detections at one instant (K obstacles seen)."""

    t_s: float
    ids: np.ndarray  # (K,) int: the world's obstacle id (a sensor that cannot tell: -1)
    position_m: np.ndarray  # (K, 3) noisy measured centre
    semi_axes_m: np.ndarray  # (K, 3)
    rotation: np.ndarray  # (K, 3, 3)

    @classmethod
    def from_batch(cls, batch: DetectionBatch) -> Detections:
        """A batch off the swarm bus (:class:`companion.wire.DetectionBatch`, quaternions) as
        detections (rotation matrices)."""
        return cls(
            t_s=batch.t_s,
            ids=batch.ids.copy(),
            position_m=batch.position_enu_m.copy(),
            semi_axes_m=batch.semi_axes_m.copy(),
            rotation=batch.rotations(),
        )


class ObstacleWorld:
    """The scenario's obstacles, evaluated at any time (vectorised over obstacles)."""

    def __init__(self, obstacles: Sequence[ObstacleSpec]):
        self.specs = tuple(obstacles)
        m = len(self.specs)
        self._semi_axes = np.array([o.semi_axes_m for o in self.specs]).reshape(m, 3)
        self._rotation = np.array([o.rotation for o in self.specs]).reshape(m, 3, 3)
        self._is_sphere = np.array([o.shape == "sphere" for o in self.specs], dtype=bool)
        self._p0 = np.array([o.position_m for o in self.specs]).reshape(m, 3)
        self._v0 = np.array([o.velocity_mps for o in self.specs]).reshape(m, 3)
        self._linear = np.array([o.waypoints_m is None for o in self.specs], dtype=bool)

    def __len__(self) -> int:
        return len(self.specs)

    @property
    def bounding_radius_m(self) -> np.ndarray:
        return self._semi_axes.max(axis=1) if len(self) else np.zeros(0)

    def states(self, t_s: float) -> ObstacleStates:
        pos = self._p0 + self._v0 * t_s
        vel = self._v0.copy()
        for k in np.flatnonzero(~self._linear):  # waypoint obstacles (rare): per obstacle
            pos[k], vel[k] = self.specs[k].state_at(t_s)
        return ObstacleStates(
            ids=np.arange(len(self)),
            position_m=pos,
            velocity_mps=vel,
            semi_axes_m=self._semi_axes,
            rotation=self._rotation,
            is_sphere=self._is_sphere,
        )

    def surface_distance(self, points: np.ndarray, t_s: float) -> np.ndarray:
        """Signed Euclidean distance (m) from points (N, 3) to each obstacle's surface, (N, M):
        positive outside, negative inside. Exact for spheres; for ellipsoids see
        :func:`ellipsoid_surface_distance`."""
        st = self.states(t_s)
        d = points[:, None, :] - st.position_m[None, :, :]  # (N, M, 3)
        out = np.linalg.norm(d, axis=-1) - st.semi_axes_m[None, :, 0]  # exact for spheres
        ell = ~st.is_sphere
        if np.any(ell):
            body = np.einsum("mji,nmj->nmi", st.rotation[ell], d[:, ell])  # R^T d: body axes
            out[:, ell] = ellipsoid_surface_distance(body, st.semi_axes_m[None, ell, :])
        return out


def lo_start(a2min: np.ndarray) -> np.ndarray:
    return -a2min + 1e-12 * a2min


def ellipsoid_surface_distance(
    points_body: np.ndarray, semi_axes: np.ndarray, iterations: int = 80
) -> np.ndarray:
    """Signed Euclidean distance from points (body axes, ``[..., 3]``) to the ellipsoid
    ``sum (x_k / a_k)^2 = 1`` (``semi_axes`` broadcasts against ``points_body``).

    The closest surface point is ``x_k = a_k^2 y_k / (t + a_k^2)`` where ``t`` is the root of
    ``F(t) = sum (a_k y_k / (t + a_k^2))^2 - 1`` on ``t > -min a_k^2`` (Eberly, "Distance from a
    point to an ellipse, an ellipsoid or a hyperellipsoid"); ``F`` decreases there, so a vectorised
    bisection converges unconditionally. Points exactly at the centre return ``-min(a)``.
    """
    y = np.abs(points_body)
    a = np.broadcast_to(semi_axes, y.shape)
    a2 = a * a
    q = np.sum((y / a) ** 2, axis=-1)
    a2min = a2.min(axis=-1)
    lo = lo_start(a2min)
    hi = np.maximum(np.linalg.norm(y, axis=-1) * a.max(axis=-1), 0.0) + 1e-12
    lo = np.where(q >= 1.0, 0.0, lo)
    hi = np.where(q >= 1.0, hi, 0.0)
    for _ in range(iterations):
        mid = 0.5 * (lo + hi)
        f = np.sum((a * y / (mid[..., None] + a2)) ** 2, axis=-1) - 1.0
        pos = f > 0.0
        lo = np.where(pos, mid, lo)
        hi = np.where(pos, hi, mid)
    t = 0.5 * (lo + hi)
    x = a2 * y / (t[..., None] + a2)
    # Inside, with y ~ 0 along the smallest axis, F(-a_min^2) may be <= 0: then the closest point
    # is the degenerate one, t = -a_min^2, free along that axis (the "medial" branch).
    kmin = np.argmin(a, axis=-1)[..., None]
    onehot = np.arange(3) == kmin
    with np.errstate(divide="ignore", invalid="ignore"):
        xd = np.where(onehot, 0.0, a2 * y / (a2 - a2min[..., None]))
    xd = np.nan_to_num(xd, nan=0.0, posinf=0.0, neginf=0.0)  # equal axes: y = 0 there
    rest = 1.0 - np.sum(np.where(onehot, 0.0, (xd / a) ** 2), axis=-1)
    xd = np.where(onehot, (a * np.sqrt(np.clip(rest, 0.0, None))[..., None]), xd)
    f_lo = np.sum((a * y / (lo_start(a2min)[..., None] + a2)) ** 2, axis=-1) - 1.0
    degenerate = (q < 1.0) & (f_lo <= 0.0) & (rest >= 0.0)
    x = np.where(degenerate[..., None], xd, x)
    dist = np.linalg.norm(y - x, axis=-1)
    dist = np.where(q >= 1.0, dist, -dist)
    return dist


def in_sensing_region(
    vehicle_positions: np.ndarray,
    obstacle_positions: np.ndarray,
    bounding_radii: np.ndarray,
    radius_m: float,
    half_height_m: float,
) -> np.ndarray:
    """(N, M) bool: the obstacle's bounding sphere reaches into the vehicle's sensing cylinder.

    Exact for a sphere against a vertical solid cylinder: the distance from the sphere's centre to
    the cylinder is ``hypot(max(rho - radius, 0), max(|dz| - half_height, 0))``.
    """
    d = obstacle_positions[None, :, :] - vehicle_positions[:, None, :]
    rho = np.hypot(d[..., 0], d[..., 1])
    dh = np.maximum(rho - radius_m, 0.0)
    dv = np.maximum(np.abs(d[..., 2]) - half_height_m, 0.0)
    return np.hypot(dh, dv) <= bounding_radii[None, :]


def sense(
    world: ObstacleWorld,
    vehicle_positions: np.ndarray,
    t_s: float,
    rng: np.random.Generator,
    radius_m: float = 10.0,
    half_height_m: float = 3.0,
    noise_std_m: float = 0.05,
    report_ids: bool = True,
) -> list[Detections]:
    """Each vehicle's detections at ``t_s`` (one list entry per vehicle)."""
    st = world.states(t_s)
    seen = in_sensing_region(
        vehicle_positions, st.position_m, world.bounding_radius_m, radius_m, half_height_m
    )
    out = []
    for i in range(vehicle_positions.shape[0]):  # per vehicle: K_i differs
        k = np.flatnonzero(seen[i])
        noise = rng.normal(0.0, noise_std_m, size=(k.size, 3)) if noise_std_m > 0 else 0.0
        out.append(
            Detections(
                t_s=t_s,
                ids=st.ids[k] if report_ids else np.full(k.size, -1),
                position_m=st.position_m[k] + noise,
                semi_axes_m=st.semi_axes_m[k],
                rotation=st.rotation[k],
            )
        )
    return out


#: Rays cast per sector of the simulated range sensor: a sector reports the nearest return
#: within its width, as a LiDAR bin (PX4 Collision Prevention's bins) does.
RAYS_PER_SECTOR = 5


def range_scan(
    world: ObstacleWorld,
    positions: np.ndarray,
    yaws_enu: np.ndarray,
    t_s: float,
    rng: np.random.Generator,
    max_range_m: float,
    noise_std_m: float = 0.0,
    sectors: int = 72,
    increment_deg: float = 5.0,
) -> np.ndarray:
    """A 360 degree range sensor in each vehicle's horizontal plane: (N, sectors) distances,
    m, to the nearest obstacle surface in each sector (``inf`` where nothing is within
    ``max_range_m``), with Gaussian noise of ``noise_std_m``. Sector ``i`` covers
    ``[i - 1/2, i + 1/2] * increment_deg`` clockwise from the vehicle's nose (``yaws_enu``,
    rad), the layout of ``OBSTACLE_DISTANCE`` in ``MAV_FRAME_BODY_FRD``. Exact ray /
    ellipsoid intersections; a sensor inside an obstacle reads 0."""
    n = positions.shape[0]
    out = np.full((n, sectors), np.inf)
    if len(world) == 0 or n == 0:
        return out
    st = world.states(t_s)
    sub = (np.arange(RAYS_PER_SECTOR) + 0.5) / RAYS_PER_SECTOR - 0.5
    cw = np.radians((np.arange(sectors)[:, None] + sub[None, :]) * increment_deg).ravel()
    # ENU bearing of each ray: yaw (ENU, from east, counter-clockwise) minus the clockwise angle
    ang = yaws_enu[:, None] - cw[None, :]  # (N, R)
    u = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=-1)  # (N, R, 3)
    # body frame of each obstacle, scaled to the unit sphere: o + t d, |.| = 1
    rel = positions[:, None, :] - st.position_m[None, :, :]  # (N, M, 3)
    o = np.einsum("mji,nmj->nmi", st.rotation, rel) / st.semi_axes_m[None]  # (N, M, 3)
    d = np.einsum("mji,nrj->nrmi", st.rotation, u) / st.semi_axes_m[None, None]  # (N,R,M,3)
    a = np.sum(d * d, axis=-1)
    b = 2.0 * np.sum(d * o[:, None], axis=-1)
    c = np.sum(o * o, axis=-1)[:, None, :] - 1.0
    disc = b * b - 4.0 * a * c
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / (2.0 * a)
    t = np.where(c < 0.0, 0.0, t)  # inside: touching
    t = np.where((disc >= 0.0) & (t >= 0.0), t, np.inf)
    nearest = t.min(axis=-1).reshape(n, sectors, RAYS_PER_SECTOR).min(axis=-1)
    if noise_std_m > 0.0:
        nearest = nearest + rng.normal(0.0, noise_std_m, nearest.shape)
    return np.where(nearest <= max_range_m, np.maximum(nearest, 0.0), np.inf)

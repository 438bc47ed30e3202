"""Obstacle tracking: one constant-velocity Kalman filter per obstacle.

Paper section III (noise paragraph) and paper note 16 (``docs/paper-notes.md``): obstacle
positions are measured with zero-mean Gaussian noise of standard deviation 0.05 m and filtered
with a constant-velocity Kalman filter;
Algorithm 1 uses the estimates ``r_o_hat, v_o_hat``. Frame: the paper's z-up inertial frame (ENU);
units SI. Time is an argument (``t_s``, seconds on any monotonic clock), never read from a clock.

Model (per obstacle, state ``x = [p_x, p_y, p_z, v_x, v_y, v_z]``)::

    x(t + dt) = F(dt) x(t) + w,   F = [[I, dt I], [0, I]]
    Q(dt)     = q [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]]    (continuous white acceleration)
    z         = p + v_meas,        R = sigma_meas^2 I

``q`` is the white-acceleration power spectral density (m^2/s^3). Because ``Q(dt)`` is the exact
discretisation of the continuous model, predicting in two steps equals predicting in one, so tracks
can be predicted to any query time and coasted across missed detections consistently.

The filter itself is :func:`cv_predict` and :func:`cv_update`, over any number of tracks at once
and written out in 3 x 3 blocks (``H = [I 0]``), compiled (:mod:`kernels`); the update is
filterpy's Joseph form.
They are the only Kalman filter of the project (the batch campaign's tracker uses them too), held
equal to filterpy's ``KalmanFilter`` step for step by ``tests/test_tracking.py``: filterpy is the
readable reference, not a dependency of a flying companion.

Association, per update batch:

1. detections with an id (>= 0) go to the track with that id (a new id opens a new track);
2. the others are matched to the remaining tracks by global nearest neighbour: a
   ``linear_sum_assignment`` on the squared Mahalanobis distance ``y^T S^-1 y`` of the innovation
   (``S = H P H^T + R``), gated twice: ``y^T S^-1 y <= gate_chi2`` AND ``|y| <= gate_max_m``;
3. each unmatched detection opens a new track (position = detection, velocity 0 with a large
   variance); tracks not detected for more than ``coast_timeout_s`` are deleted.

Track ids: a detection's own id (>= 0) becomes its track's id; tracks opened by anonymous
detections get negative ids (-1, -2, ... never reused), so the two kinds never collide.

Size/shape (``semi_axes``, ``rotations``) is carried through unfiltered: the latest finite value
wins. Bad values never raise inside the tracker: non-finite detections, claimed sizes beyond
``max_obstacle_radius_m``, duplicate ids, batches stamped earlier than the latest accepted batch
or (given the caller's ``now``) beyond ``now + max_future_s`` are dropped and counted in
:attr:`rejected` (arrays of the wrong shape are a programming error and do raise). A batch should
hold at most one detection per obstacle: two anonymous detections of one obstacle in one batch
open a second track (several sensors seeing one obstacle at one instant: one batch each, same
``t_s``, is fine).

Bounded cost, whatever arrives: an update considers at most ``max_detections_per_update`` valid
detections (the rest: ``overflow``), and new tracks open only while there are fewer than
``max_identified_tracks`` (id >= 0) and ``max_anonymous_tracks`` (id -1) of each kind (the
detections refused one: ``track_limit``), so association is at most a (tracks x detections)
assignment of bounded size and the per-track work of an update is bounded too. The screening of
the input (finite, sizes, duplicate ids) is vectorised over every detection given.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

from companion.guidance.flow import ObstacleSet
from companion.guidance.kernels import cv_predict_steps, cv_update_steps, screen_detections

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.int64]

#: chi-square quantile for 3 degrees of freedom (the innovation is 3-D) at 1 - 1e-6.
CHI2_3DOF_1E6 = 30.665

_EYE3 = np.eye(3)
_NO_AXES, _NO_ROTATIONS = np.zeros((0, 3)), np.zeros((0, 3, 3))
#: The counts :func:`kernels.screen_detections` returns, in its order.
_SCREEN_REASONS = ("non_finite", "oversized", "non_finite_shape", "duplicate_id", "overflow")

#: Keys of :attr:`ObstacleTracker.rejected`.
REJECT_REASONS = (
    "non_finite",
    "non_finite_shape",
    "oversized",
    "duplicate_id",
    "overflow",
    "track_limit",
    "out_of_order",
    "future",
    "bad_time",
    "bad_velocity",
)


@dataclass(frozen=True)
class TrackerConfig:
    """Tuning of :class:`ObstacleTracker`.

    Attributes:
        measurement_std_m: position measurement noise standard deviation, m (paper note 16:
            the paper's "variance of sigma_meas = 0.05 m" read as a standard deviation).
        accel_psd_m2ps3: white-acceleration spectral density q, m^2/s^3 = (m/s^2)^2/Hz.
            Default 0.01, chosen for the paper's constant-velocity obstacles and the flow field's
            need for a clean obstacle velocity. With sigma = 0.05 m at 20 Hz the loop bandwidth
            is ~3 rad/s; the velocity error of a constant-velocity target is ~0.035 m/s per axis
            (0.06 m/s 3-D RMS, seeded Monte-Carlo), the filter's own 1-sigma ~0.07 m/s per axis,
            and the velocity lags an accelerating obstacle by ~0.47 s x its acceleration (0.24 m/s
            at 0.5 m/s^2). q = 0.5 would cut the lag to 0.18 s x a but raise the velocity noise to
            0.15 m/s per axis (0.26 m/s 3-D): a 20 deg wobble of a 0.75 m/s relative freestream.
        initial_velocity_std_mps: velocity standard deviation of a new track, m/s (obstacles
            in the paper move at 0.75 m/s; 2 m/s covers slow drones and birds).
        gate_chi2: Mahalanobis gate on the squared innovation distance (3 dof). Default 30.7,
            the 1 - 1e-6 quantile (~5.5 sigma): the 99.9 % gate (16.3) drops one valid detection
            in a thousand - at 20 Hz a spurious duplicate track every ~50 s per obstacle, which
            then competes for the obstacle's detections. The Euclidean gate bounds it anyway.
        gate_max_m: Euclidean gate on the innovation, m (caps the gate of uncertain tracks).
            It does not depend on the obstacles' claimed sizes; it must not exceed
            ``max_gate_m``.
        coast_timeout_s: a track without detections for longer than this is deleted, s.
        max_gate_m: the largest ``gate_max_m`` accepted, m. Default 6 m: the smallest extent of
            the default sensing cylinder (radius 10 m, half height 3 m: 6 m tall). A gate as
            large as the sensing region would let one track take any anonymous detection its
            sensor reports; a companion passes ``2 * min(radius_m, half_height_m)`` of its
            vehicle's sensing cylinder.
        max_future_s: with the caller's present time (``update(now=...)``), batches stamped
            more than this after it are rejected (``future``), s (default 0.5: the scenario's
            ``safety.max_future_s``).
        max_obstacle_radius_m: the largest semi-axis a detection may claim, m (the scenario's
            ``sensing.max_obstacle_radius_m``, default 10): larger claims, and semi-axes <= 0,
            drop the detection (``oversized``).
        max_detections_per_update: valid detections considered per update (in batch order;
            the rest are dropped as ``overflow``). Default 256: the busiest scenario has 4
            obstacles, seen by each near sensor; 256 is an order of magnitude over a swarm's
            shared view and bounds the assignment at ``(tracks x 256)``.
        max_identified_tracks: tracks of detections with an id (>= 0), at most. Default 64.
        max_obstacle_speed_mps: the fastest measured velocity a detection may claim, m/s
            (default 350: ADS-B traffic up to the speed of sound); a faster or non-finite one
            is ignored (``bad_velocity``) and the position kept.
        max_anonymous_tracks: tracks opened by anonymous detections (id -1), at most. Default
            16: 4x the obstacles of the busiest scenario (an anonymous obstacle may briefly
            hold two tracks); beyond it a flood of anonymous detections only costs the
            assignment, never more tracks. The two pools are separate, so a flood of one kind
            cannot keep the other out.
    """

    measurement_std_m: float = 0.05
    accel_psd_m2ps3: float = 0.01
    initial_velocity_std_mps: float = 2.0
    gate_chi2: float = CHI2_3DOF_1E6
    gate_max_m: float = 2.0
    coast_timeout_s: float = 1.0
    max_gate_m: float = 6.0
    max_future_s: float = 0.5
    max_obstacle_radius_m: float = 10.0
    max_detections_per_update: int = 256
    max_identified_tracks: int = 64
    max_anonymous_tracks: int = 16
    max_obstacle_speed_mps: float = 350.0

    def __post_init__(self) -> None:
        for name in (
            "measurement_std_m",
            "accel_psd_m2ps3",
            "initial_velocity_std_mps",
            "gate_chi2",
            "gate_max_m",
            "coast_timeout_s",
            "max_gate_m",
            "max_future_s",
            "max_obstacle_radius_m",
            "max_obstacle_speed_mps",
        ):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"TrackerConfig.{name} must be finite and > 0, got {value}")
        if self.gate_max_m > self.max_gate_m:
            raise ValueError(
                f"TrackerConfig.gate_max_m ({self.gate_max_m}) exceeds max_gate_m "
                f"({self.max_gate_m})"
            )
        for name in ("max_detections_per_update", "max_identified_tracks", "max_anonymous_tracks"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"TrackerConfig.{name} must be an integer >= 1, got {value}")


@dataclass(frozen=True)
class Detections:
    """One sensor batch of K obstacle detections (inertial frame, m).

    Attributes:
        positions: (K, 3) measured obstacle centres, m.
        ids: (K,) integer obstacle ids, or None. An id < 0 means "unknown" (nearest-neighbour
            association for that detection).
        semi_axes: (K, 3) ellipsoid semi-axes, m, or None (carried through to the track).
        rotations: (K, 3, 3) body-to-inertial rotations of the ellipsoids, or None.
        velocities: (K, 3) measured velocities, m/s, or None; a NaN row: not measured (an
            ADS-B report carries the aircraft's velocity, a range sensor does not).
        velocity_std_mps: (K,) or one standard deviation of the measured velocities, m/s.
    """

    positions: ArrayLike
    ids: ArrayLike | None = None
    semi_axes: ArrayLike | None = None
    rotations: ArrayLike | None = None
    velocities: ArrayLike | None = None
    velocity_std_mps: ArrayLike | float = 1.0


@dataclass(frozen=True)
class TrackSet:
    """All live tracks, predicted to ``t_s``, as stacked arrays (M tracks, ascending id).

    Attributes:
        t_s: the time the states refer to, s.
        ids: (M,) track ids (>= 0: the sensor's id; < 0: assigned by the tracker).
        positions: (M, 3) estimated positions, m.
        velocities: (M, 3) estimated velocities, m/s.
        semi_axes: (M, 3) latest semi-axes, m (NaN where never reported).
        rotations: (M, 3, 3) latest rotations (identity where never reported).
        has_shape: (M,) whether semi_axes / rotations were ever reported.
        position_covariances: (M, 3, 3) position covariance, m^2.
        position_cov_trace_m2: (M,) trace of the position covariance, m^2.
        velocity_cov_trace_m2ps2: (M,) trace of the velocity covariance, m^2/s^2.
        last_update_s: (M,) time of the last detection, s.
        n_updates: (M,) number of detections absorbed.
    """

    t_s: float
    ids: IntArray
    positions: FloatArray
    velocities: FloatArray
    semi_axes: FloatArray
    rotations: FloatArray
    has_shape: NDArray[np.bool_]
    position_covariances: FloatArray
    position_cov_trace_m2: FloatArray
    velocity_cov_trace_m2ps2: FloatArray
    last_update_s: FloatArray
    n_updates: IntArray

    def __len__(self) -> int:
        return int(self.ids.size)


class TrackStates(NamedTuple):
    """The live tracks' states at one time (M tracks, ascending id): :meth:`ObstacleTracker.
    states_at`. ``semi_axes`` are NaN where never reported, ``rotations`` identity there."""

    ids: IntArray
    positions: FloatArray
    velocities: FloatArray
    semi_axes: FloatArray
    rotations: FloatArray


def track_obstacles(tracks: TrackSet | TrackStates) -> ObstacleSet:
    """The tracks as the law's obstacles: a track whose three semi-axes are equal is a sphere,
    and one whose shape was never reported a sphere of 1 m."""
    axes = np.where(np.isfinite(tracks.semi_axes), tracks.semi_axes, 1.0)
    return ObstacleSet.owning(
        tracks.positions,
        tracks.velocities,
        axes,
        tracks.rotations,
        axes.max(axis=1) == axes.min(axis=1),
        tracks.ids,
    )


@dataclass
class _Track:
    id: int
    x: FloatArray  # (6,) state [p, v] at t_state_s
    p: FloatArray  # (6, 6) its covariance
    t_state_s: float
    last_update_s: float
    n_updates: int = 1
    semi_axes: FloatArray = field(default_factory=lambda: np.full(3, np.nan))
    rotation: FloatArray = field(default_factory=lambda: np.eye(3))
    has_shape: bool = False


def transition(dt_s: float) -> FloatArray:
    """Constant-velocity state transition ``F(dt)`` (6 x 6) for ``[p, v]``."""
    f = np.eye(6)
    f[0:3, 3:6] = dt_s * np.eye(3)
    return f


def process_noise(dt_s: float, accel_psd_m2ps3: float) -> FloatArray:
    """Discretised continuous white-acceleration noise ``Q(dt)`` (6 x 6) for ``[p, v]``, m^2.

    Equal to filterpy's ``Q_continuous_white_noise(dim=2, dt, q, block_size=3,
    order_by_dim=False)`` (tested), in closed form. A negative ``dt_s`` (backward extrapolation)
    uses ``|dt_s|``: covariance only grows.
    """
    return _process_noise_stacked(np.array([dt_s]), accel_psd_m2ps3)[0]


def _process_noise_stacked(dt_s: FloatArray, q: float) -> FloatArray:
    """``Q(dt)`` for every entry of ``dt_s`` (M,), shape (M, 6, 6)."""
    dt = np.abs(dt_s)[:, None, None]
    top = np.concatenate([dt**3 / 3.0 * _EYE3, dt**2 / 2.0 * _EYE3], axis=2)
    bottom = np.concatenate([dt**2 / 2.0 * _EYE3, dt * _EYE3], axis=2)
    return q * np.concatenate([top, bottom], axis=1)


def cv_predict(
    x: FloatArray, p: FloatArray, dt_s: FloatArray, q: float
) -> tuple[FloatArray, FloatArray]:
    """Predict M constant-velocity filters by ``dt_s`` (M,) s: ``x' = F x``,
    ``P' = F P F^T + Q(dt)`` for ``x`` (M, 6), ``P`` (M, 6, 6); new arrays. ``dt = 0`` leaves a
    filter unchanged; a negative ``dt`` extrapolates backwards with ``Q(|dt|)``. (Compiled:
    :func:`kernels.cv_predict_steps`.)"""
    dt = np.ascontiguousarray(dt_s, dtype=float).reshape(-1)
    return cv_predict_steps(
        np.ascontiguousarray(x, dtype=float), np.ascontiguousarray(p, dtype=float), dt, float(q)
    )


def cv_update(
    x: FloatArray, p: FloatArray, z: FloatArray, r_m2: FloatArray, block: int = 0
) -> tuple[FloatArray, FloatArray]:
    """Update M filters with measurements ``z`` (M, 3) of variance ``r_m2`` (M,) (``R = r I``)
    of their positions (``block`` 0: ``H = [I 0]``, m) or velocities (``block`` 3:
    ``H = [0 I]``, m/s): ``K = P H^T S^-1``, ``x += K (z - H x)``,
    ``P = (I - K H) P (I - K H)^T + K R K^T`` (Joseph form, as filterpy); new arrays.
    (Compiled: :func:`kernels.cv_update_steps`.)"""
    if block not in (0, 3):
        raise ValueError(f"block must be 0 (position) or 3 (velocity), got {block}")
    return cv_update_steps(
        np.ascontiguousarray(x, dtype=float),
        np.ascontiguousarray(p, dtype=float),
        np.ascontiguousarray(z, dtype=float).reshape(-1, 3),
        np.asarray(r_m2, dtype=float).reshape(-1).copy(),
        int(block),
    )


def cv_initial_covariance(r_m2: FloatArray, velocity_std_mps: float) -> FloatArray:
    """The covariance (M, 6, 6) of new tracks: ``r_m2`` (M,) on position (the detection's
    variance), ``velocity_std_mps^2`` on velocity (the velocity is unknown: 0)."""
    r = np.asarray(r_m2, dtype=float).reshape(-1)
    p = np.zeros((r.size, 6, 6))
    p[:, :3, :3] = r[:, None, None] * _EYE3
    p[:, 3:, 3:] = velocity_std_mps**2 * _EYE3
    return p


class ObstacleTracker:
    """Multi-obstacle tracker: a constant-velocity Kalman filter per obstacle.

    ``update(t_s, detections)`` absorbs one batch; ``tracks_at(t_s)`` (alias ``predict``)
    returns every live track predicted to ``t_s`` without changing the tracker.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config if config is not None else TrackerConfig()
        self._tracks: dict[int, _Track] = {}
        self._next_anon_id = 0  # anonymous tracks get -1, -2, ...
        self._t_latest_s: float | None = None
        self._rejected = dict.fromkeys(REJECT_REASONS, 0)
        self._r = self.config.measurement_std_m**2  # R = r I, m^2

    # ------------------------------------------------------------------ queries
    @property
    def rejected(self) -> dict[str, int]:
        """Counts of dropped input, by reason (a copy; keys :data:`REJECT_REASONS`). Per
        detection: ``non_finite`` (position), ``non_finite_shape`` (position kept, shape
        ignored), ``oversized`` (a semi-axis > ``max_obstacle_radius_m`` or <= 0: dropped),
        ``duplicate_id`` (later duplicates in one batch), ``overflow`` (beyond
        ``max_detections_per_update``), ``track_limit`` (would open a track beyond
        ``max_identified_tracks`` / ``max_anonymous_tracks``), ``out_of_order`` (batch older
        than the latest accepted one). Per batch (empty ones included): ``future`` (stamped
        beyond ``now + max_future_s``), ``bad_time`` (non-finite ``t_s`` or ``now``)."""
        return dict(self._rejected)

    @property
    def latest_time_s(self) -> float | None:
        """Time of the latest accepted batch, s (None before the first)."""
        return self._t_latest_s

    def __len__(self) -> int:
        return len(self._tracks)

    def tracks_at(self, t_s: float) -> TrackSet:
        """Live tracks predicted (coasted) to ``t_s``; the tracker is not modified.

        Tracks whose last detection is more than ``coast_timeout_s`` before ``t_s`` are left out.
        A ``t_s`` before a track's state time extrapolates backwards (covariance still grows).
        """
        t_s = float(t_s)
        live = [
            tr
            for _, tr in sorted(self._tracks.items())
            if t_s - tr.last_update_s <= self.config.coast_timeout_s
        ]
        m = len(live)
        xs, ps = cv_predict(
            np.array([tr.x for tr in live]).reshape(m, 6),
            np.array([tr.p for tr in live]).reshape(m, 6, 6),
            np.array([t_s - tr.t_state_s for tr in live], dtype=float),
            self.config.accel_psd_m2ps3,
        )
        return TrackSet(
            t_s=t_s,
            ids=np.array([tr.id for tr in live], dtype=np.int64),
            positions=xs[:, 0:3].copy(),
            velocities=xs[:, 3:6].copy(),
            semi_axes=np.array([tr.semi_axes for tr in live]).reshape(m, 3),
            rotations=np.array([tr.rotation for tr in live]).reshape(m, 3, 3),
            has_shape=np.array([tr.has_shape for tr in live], dtype=bool),
            position_covariances=ps[:, 0:3, 0:3].copy(),
            position_cov_trace_m2=np.trace(ps[:, 0:3, 0:3], axis1=1, axis2=2),
            velocity_cov_trace_m2ps2=np.trace(ps[:, 3:6, 3:6], axis1=1, axis2=2),
            last_update_s=np.array([tr.last_update_s for tr in live], dtype=float),
            n_updates=np.array([tr.n_updates for tr in live], dtype=np.int64),
        )

    predict = tracks_at

    def states_at(self, t_s: float) -> TrackStates:
        """What the guidance tick needs of :meth:`tracks_at` (the same tracks, the same
        positions and velocities to round-off, ``tests/test_tracking.py``), without the
        covariances: a constant-velocity step of each state, a few array operations."""
        t_s = float(t_s)
        timeout = self.config.coast_timeout_s
        live = [tr for _, tr in sorted(self._tracks.items()) if t_s - tr.last_update_s <= timeout]
        if not live:
            return TrackStates(
                np.zeros(0, dtype=np.int64), np.zeros((0, 3)), np.zeros((0, 3)),
                np.zeros((0, 3)), np.zeros((0, 3, 3)),
            )  # fmt: skip
        xs = np.array([tr.x for tr in live])
        dt = np.array([t_s - tr.t_state_s for tr in live])
        return TrackStates(
            ids=np.array([tr.id for tr in live], dtype=np.int64),
            positions=xs[:, :3] + dt[:, None] * xs[:, 3:],
            velocities=xs[:, 3:],
            semi_axes=np.array([tr.semi_axes for tr in live]),
            rotations=np.array([tr.rotation for tr in live]),
        )

    # ------------------------------------------------------------------ update
    def update(
        self,
        t_s: float,
        detections: Detections | ArrayLike,
        ids: ArrayLike | None = None,
        semi_axes: ArrayLike | None = None,
        rotations: ArrayLike | None = None,
        *,
        velocities: ArrayLike | None = None,
        velocity_std_mps: ArrayLike | float = 1.0,
        now: float | None = None,
        return_tracks: bool = True,
    ) -> TrackSet | None:
        """Absorb one batch of detections stamped ``t_s`` (s); return the tracks at ``t_s``
        (None with ``return_tracks=False``: a caller that predicts them to its own time anyway
        skips predicting them twice).

        ``detections`` is a :class:`Detections`, or a bare (K, 3) position array (m) with the
        optional ``ids`` (K,), ``semi_axes`` (K, 3) m, ``rotations`` (K, 3, 3), ``velocities``
        (K, 3) m/s and ``velocity_std_mps`` given as keywords. An empty batch (K = 0, a
        sensor's heartbeat) just advances time (coasting, deleting stale tracks). Several
        batches may carry the same ``t_s`` (e.g. one per vehicle's sensor); a batch stamped
        earlier than the latest accepted one is dropped whole (counted per detection as
        ``out_of_order``).

        ``now``: the caller's present time on the clock of ``t_s`` (a companion: its mission
        time). Given, a batch stamped after ``now + max_future_s`` is dropped whole (``future``),
        so the ordering above can lock out later batches by at most ``max_future_s``; and if the
        latest accepted time is itself beyond that bound (stamped before ``now`` was passed, or
        the caller's clock stepped back), the tracks updated beyond it are forgotten and ordering
        restarts from the rest. A NaN ``now`` drops the batch (``bad_time``). Without ``now``
        nothing bounds the future: a flying caller always passes it.
        """
        if isinstance(detections, Detections):
            det = detections
        else:
            det = Detections(
                detections,
                ids=ids,
                semi_axes=semi_axes,
                rotations=rotations,
                velocities=velocities,
                velocity_std_mps=velocity_std_mps,
            )
        z = np.asarray(det.positions, dtype=float).reshape(-1, 3)
        k = z.shape[0]
        t_s = float(t_s)
        now = None if now is None else float(now)
        if now is not None and math.isfinite(now):
            self._forget_beyond(now + self.config.max_future_s)
        reason = self._time_reason(t_s, now)
        if reason is not None:
            self._rejected[reason] += k if reason == "out_of_order" else 1
            return self._current() if return_tracks else None

        ids, axes, rots, shape_ok, keep = self._screen(det, z)
        vel, vel_var = self._velocities(det, keep)

        # Delete stale tracks before association, then predict the rest to t_s.
        timeout = self.config.coast_timeout_s
        for tid in [tid for tid, tr in self._tracks.items() if t_s - tr.last_update_s > timeout]:
            del self._tracks[tid]
        self._predict_all(t_s)

        matched = self._match(z, ids, keep)
        self._absorb(t_s, z, matched, np.flatnonzero(keep), axes, rots, shape_ok, vel, vel_var)
        self._t_latest_s = t_s
        return self.tracks_at(t_s) if return_tracks else None

    # ------------------------------------------------------------------ internals
    def _current(self) -> TrackSet:
        """The tracks at the latest accepted time (0 before any): what a dropped batch returns."""
        return self.tracks_at(self._t_latest_s if self._t_latest_s is not None else 0.0)

    def _time_reason(self, t_s: float, now: float | None) -> str | None:
        """Why a batch stamped ``t_s`` is dropped whole (a :data:`REJECT_REASONS` key), or None
        (``now``: the caller's present time, or None)."""
        if not math.isfinite(t_s) or (now is not None and not math.isfinite(now)):
            return "bad_time"
        if now is not None and t_s > now + self.config.max_future_s:
            return "future"
        if self._t_latest_s is not None and t_s < self._t_latest_s:
            return "out_of_order"
        return None

    def _forget_beyond(self, bound: float) -> None:
        """If the latest accepted time is after ``bound`` (it came from the future of the
        caller's present), delete the tracks updated after ``bound`` and take the latest time
        from the others, so that ordering is never held against a future stamp."""
        if self._t_latest_s is None or self._t_latest_s <= bound:
            return
        for tid in [tid for tid, tr in self._tracks.items() if tr.last_update_s > bound]:
            del self._tracks[tid]
        self._t_latest_s = max((tr.last_update_s for tr in self._tracks.values()), default=None)

    def _screen(
        self, det: Detections, z: FloatArray
    ) -> tuple[
        IntArray, FloatArray | None, FloatArray | None, NDArray[np.bool_], NDArray[np.bool_]
    ]:
        """Ids, shapes (None: not given) and the mask of the detections to use, every one
        counted (:func:`kernels.screen_detections`): finite position, a size within bounds,
        first of its id, within the per-update cap."""
        k = z.shape[0]
        ids = (
            np.full(k, -1, dtype=np.int64)
            if det.ids is None
            else np.ascontiguousarray(det.ids, dtype=np.int64).reshape(k)
        )
        axes = None if det.semi_axes is None else np.asarray(det.semi_axes, dtype=float)
        rots = None if det.rotations is None else np.asarray(det.rotations, dtype=float)
        axes = None if axes is None else np.ascontiguousarray(axes).reshape(k, 3)
        rots = None if rots is None else np.ascontiguousarray(rots).reshape(k, 3, 3)
        keep, shape_ok, counts = screen_detections(
            np.ascontiguousarray(z),
            ids,
            _NO_AXES if axes is None else axes,
            _NO_ROTATIONS if rots is None else rots,
            axes is not None,
            rots is not None,
            self.config.max_obstacle_radius_m,
            self.config.max_detections_per_update,
        )
        for reason, n in zip(_SCREEN_REASONS, counts.tolist(), strict=True):
            self._rejected[reason] += n
        return ids, axes, rots, shape_ok, keep

    def _velocities(
        self, det: Detections, keep: NDArray[np.bool_]
    ) -> tuple[FloatArray | None, FloatArray | None]:
        """Measured velocities (K, 3) with NaN rows where not measured (or None: none is) and
        their variances (K,); a non-finite or too fast one among the kept detections is
        ignored and counted (``bad_velocity``)."""
        if det.velocities is None:
            return None, None
        k = keep.size
        vel = np.array(det.velocities, dtype=float).reshape(k, 3)
        std = np.broadcast_to(np.asarray(det.velocity_std_mps, dtype=float), (k,))
        given = ~np.all(np.isnan(vel), axis=1)
        ok = np.all(np.isfinite(vel), axis=1) & np.isfinite(std) & (std > 0.0)
        speed = np.linalg.norm(np.where(ok[:, None], vel, 0.0), axis=1)
        ok &= speed <= self.config.max_obstacle_speed_mps
        self._rejected["bad_velocity"] += int(np.count_nonzero(given & ~ok & keep))
        vel[~ok] = np.nan
        return vel, np.where(ok, std**2, np.nan)

    def _match(self, z: FloatArray, ids: IntArray, keep: NDArray[np.bool_]) -> dict[int, int]:
        """Detection index -> track id: by id (a new id maps to a track not yet open), then
        the anonymous ones by gated global nearest neighbour among the remaining tracks."""
        known = ids >= 0
        matched = {int(d): int(ids[d]) for d in np.flatnonzero(keep & known)}
        anon = np.flatnonzero(keep & ~known)
        taken = set(matched.values())
        free_tracks = [tid for tid in sorted(self._tracks) if tid not in taken]
        if anon.size and free_tracks:
            for d, tid in self._associate(z[anon], free_tracks):
                matched[int(anon[d])] = tid
        return matched

    def _absorb(
        self,
        t_s: float,
        z: FloatArray,
        matched: dict[int, int],
        rows: IntArray,
        axes: FloatArray,
        rots: FloatArray,
        shape_ok: NDArray[np.bool_],
        vel: FloatArray | None = None,
        vel_var: FloatArray | None = None,
    ) -> None:
        """Each detection ``rows[i]`` updates its matched track, or opens a new one while its
        kind (anonymous or identified) has room (else ``track_limit``); a measured velocity
        (``vel`` row not NaN) updates the velocity too, or starts a new track's."""
        n_anon = sum(1 for tid in self._tracks if tid < 0)
        room = {
            True: self.config.max_anonymous_tracks - n_anon,
            False: self.config.max_identified_tracks - (len(self._tracks) - n_anon),
        }
        updated: list[tuple[_Track, int]] = []
        for d in rows.tolist():
            tid = matched.get(d)
            tr = self._tracks.get(tid) if tid is not None else None
            if tr is not None:
                updated.append((tr, d))
                tr.last_update_s = t_s
                tr.n_updates += 1
            elif room[tid is None] > 0:
                room[tid is None] -= 1
                tr = self._new_track(z[d], t_s, tid)
                if vel is not None and not np.isnan(vel[d, 0]):
                    tr.x[3:], tr.p[3:, 3:] = vel[d], vel_var[d] * _EYE3
            else:
                self._rejected["track_limit"] += 1
                continue
            if shape_ok[d]:
                rot = np.eye(3) if rots is None else rots[d].copy()
                tr.semi_axes, tr.rotation, tr.has_shape = axes[d].copy(), rot, True
        if updated:  # every matched track at once (each has at most one detection)
            tracks = [tr for tr, _ in updated]
            xs, ps = cv_update(
                np.array([tr.x for tr in tracks]),
                np.array([tr.p for tr in tracks]),
                z[[d for _, d in updated]],
                np.full(len(tracks), self._r),
            )
            if vel is not None:
                rows_v = [d for _, d in updated]
                with_v = ~np.isnan(vel[rows_v, 0])
                if with_v.any():
                    xs[with_v], ps[with_v] = cv_update(
                        xs[with_v],
                        ps[with_v],
                        vel[rows_v][with_v],
                        vel_var[rows_v][with_v],
                        block=3,
                    )
            for tr, x, p in zip(tracks, xs, ps, strict=True):
                tr.x, tr.p = x, p

    def _predict_all(self, t_s: float) -> None:
        """Every track's state to ``t_s`` (back to it only after ``_forget_beyond``)."""
        tracks = [tr for tr in self._tracks.values() if tr.t_state_s != t_s]
        if not tracks:
            return
        xs, ps = cv_predict(
            np.array([tr.x for tr in tracks]),
            np.array([tr.p for tr in tracks]),
            np.array([t_s - tr.t_state_s for tr in tracks]),
            self.config.accel_psd_m2ps3,
        )
        for tr, x, p in zip(tracks, xs, ps, strict=True):
            tr.x, tr.p, tr.t_state_s = x, p, t_s

    def _associate(self, z: FloatArray, track_ids: list[int]) -> list[tuple[int, int]]:
        """Gated global-nearest-neighbour pairs (detection row in z, track id)."""
        x = np.array([self._tracks[t].x[0:3] for t in track_ids])  # (T, 3)
        s = np.array([self._tracks[t].p[0:3, 0:3] for t in track_ids]) + self._r * _EYE3
        y = z[None, :, :] - x[:, None, :]  # (T, K, 3)
        d2 = np.einsum("tki,tij,tkj->tk", y, np.linalg.inv(s), y)
        dist = np.sqrt(np.einsum("tki,tki->tk", y, y))
        ok = (d2 <= self.config.gate_chi2) & (dist <= self.config.gate_max_m)
        if not np.any(ok):
            return []
        # Gated pairs cost more than any set of valid pairs: the number of matches comes first.
        big = 1.0 + self.config.gate_chi2 * (min(len(track_ids), z.shape[0]) + 1)
        rows, cols = linear_sum_assignment(np.where(ok, d2, big))
        return [(int(c), track_ids[r]) for r, c in zip(rows, cols, strict=True) if ok[r, c]]

    def _new_track(self, z: FloatArray, t_s: float, track_id: int | None) -> _Track:
        if track_id is None:
            self._next_anon_id -= 1
            track_id = self._next_anon_id
        tr = _Track(
            id=track_id,
            x=np.concatenate([z, np.zeros(3)]),
            p=cv_initial_covariance(np.array([self._r]), self.config.initial_velocity_std_mps)[0],
            t_state_s=t_s,
            last_update_s=t_s,
        )
        self._tracks[track_id] = tr
        return tr

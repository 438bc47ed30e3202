"""Obstacle tracker: constant-velocity Kalman filter accuracy, consistency, association, coasting,
deletion and input rejection. Noise 0.05 m (std), 20 Hz, obstacles at 0.75 m/s (paper Table 3).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.guidance import tracking
from companion.guidance.flow import ObstacleSet
from companion.guidance.tracking import (
    Detections,
    ObstacleTracker,
    TrackerConfig,
    cv_initial_covariance,
    cv_predict,
    cv_update,
    process_noise,
    track_obstacles,
    transition,
)

SIGMA = 0.05
RATE_HZ = 20.0


def fly_constant_velocity(seed, config=None, duration_s=6.0, v=(0.0, -0.75, 0.0), ids=True):
    """One obstacle from [14, 37, 20] m at v (m/s); returns (t, velocity error) after t >= 2 s."""
    rng = np.random.default_rng(seed)
    tr = ObstacleTracker(config)
    p0 = np.array([14.0, 37.0, 20.0])
    v = np.asarray(v)
    errs = []
    for k in range(int(duration_s * RATE_HZ) + 1):
        t = k / RATE_HZ
        z = (p0 + v * t)[None] + rng.normal(0.0, SIGMA, (1, 3))
        ts = tr.update(t, z, ids=[4] if ids else None)
        assert len(ts) == 1
        if t >= 2.0:
            errs.append(ts.velocities[0] - v)
    return np.array(errs)


def velocity_rms(config=None, runs=20):
    """RMS of the 3-D velocity-error norm, pooled over samples t in [2, 6] s of 20 seeded runs."""
    e = np.concatenate([fly_constant_velocity(s, config) for s in range(runs)])
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def test_constant_velocity_estimate_within_0p1_mps():
    """Paper-like obstacle (0.75 m/s, sigma 0.05 m, 20 Hz): 3-D velocity RMS < 0.1 m/s after 2 s.

    Measured 0.06 m/s with the default q = 0.01 m^2/s^3.
    """
    assert velocity_rms() < 0.1


def test_velocity_metric_detects_a_wrong_model(monkeypatch):
    """The metric above fails for a broken filter: F without the dt coupling, R 100x too small."""
    monkeypatch.setattr(
        tracking,
        "cv_predict",
        lambda x, p, dt, q: (x.copy(), p + tracking._process_noise_stacked(np.asarray(dt), q)),
    )
    assert velocity_rms(runs=3) > 0.5
    monkeypatch.undo()
    assert velocity_rms(TrackerConfig(measurement_std_m=SIGMA / 10.0), runs=5) > 0.1


def test_filter_is_consistent_nees():
    """Truth drawn from the filter's own model (white acceleration, q): the mean normalised
    estimation error squared over 30 runs x samples after 2 s is 6 +- 1 (6 states)."""
    q = 0.01
    dt = 1.0 / RATE_HZ
    f = transition(dt)
    chol = np.linalg.cholesky(process_noise(dt, q))
    nees = []
    for seed in range(30):
        rng = np.random.default_rng(seed)
        tr = ObstacleTracker(TrackerConfig(accel_psd_m2ps3=q))
        x = np.array([0.0, 0.0, 20.0, 0.5, -0.5, 0.0])
        for k in range(121):
            if k:
                x = f @ x + chol @ rng.normal(size=6)
            ts = tr.update(k * dt, x[None, :3] + rng.normal(0.0, SIGMA, (1, 3)), ids=[0])
            if k * dt >= 2.0:
                track = tr._tracks[0]
                e = track.x - x
                nees.append(e @ np.linalg.solve(track.p, e))
                # The public covariance summary matches the filter.
                assert ts.position_cov_trace_m2[0] == pytest.approx(np.trace(track.p[:3, :3]))
    assert 5.0 < np.mean(nees) < 7.0


def test_wrong_measurement_noise_breaks_consistency():
    """Same check with R off by 2x in std: NEES leaves the 6 +- 1 band (the test has teeth)."""
    dt = 1.0 / RATE_HZ
    f = transition(dt)
    chol = np.linalg.cholesky(process_noise(dt, 0.01))
    for std, low, high in ((SIGMA / 2, 7.0, np.inf), (SIGMA * 2, 0.0, 5.0)):
        nees = []
        for seed in range(10):
            rng = np.random.default_rng(seed)
            tr = ObstacleTracker(TrackerConfig(measurement_std_m=std))
            x = np.array([0.0, 0.0, 20.0, 0.5, -0.5, 0.0])
            for k in range(121):
                if k:
                    x = f @ x + chol @ rng.normal(size=6)
                tr.update(k * dt, x[None, :3] + rng.normal(0.0, SIGMA, (1, 3)), ids=[0])
                if k * dt >= 2.0:
                    track = tr._tracks[0]
                    e = track.x - x
                    nees.append(e @ np.linalg.solve(track.p, e))
        assert low < np.mean(nees) < high, std


@pytest.mark.parametrize("closest_m", [2.5, 1.0])
@pytest.mark.parametrize("seed", range(4))
def test_crossing_obstacles_keep_their_identities_without_ids(closest_m, seed):
    """Two obstacles (0.75 m/s) on perpendicular paths crossing with a vertical offset of
    ``closest_m`` (2.5 m: beyond the 2 m gate; 1.0 m: inside it), detections in random order,
    no ids: each keeps its track id for 20 s and no spurious track appears."""
    rng = np.random.default_rng(seed)
    tr = ObstacleTracker()
    speed = 0.75
    a0, va = np.array([-7.5, 0.0, 20.0]), np.array([speed, 0.0, 0.0])
    b0, vb = np.array([0.0, -7.5, 20.0 + closest_m]), np.array([0.0, speed, 0.0])
    id_a = id_b = None
    for k in range(401):
        t = k / RATE_HZ
        truth = np.array([a0 + va * t, b0 + vb * t])
        z = truth + rng.normal(0.0, SIGMA, (2, 3))
        ts = tr.update(t, z[rng.permutation(2)])
        assert len(ts) == 2
        near = np.argmin(np.linalg.norm(ts.positions[None] - truth[:, None], axis=-1), axis=1)
        ia, ib = ts.ids[near]
        if id_a is None:
            id_a, id_b = ia, ib
        assert (ia, ib) == (id_a, id_b)
        if t >= 1.0:
            assert np.max(np.linalg.norm(ts.positions[near] - truth, axis=1)) < 0.15
    assert id_a < 0 and id_b < 0 and id_a != id_b  # tracker-assigned ids
    assert sum(tr.rejected.values()) == 0


def test_association_by_id():
    """With ids, association ignores geometry: swapped order, and a jump far beyond the gate."""
    tr = ObstacleTracker()
    p = {7: np.array([0.0, 0.0, 20.0]), 3: np.array([5.0, 0.0, 20.0])}
    tr.update(0.0, Detections(np.array([p[7], p[3]]), ids=[7, 3]))
    tr.update(0.05, Detections(np.array([p[3], p[7]]), ids=[3, 7]))
    ts = tr.update(0.1, Detections(np.array([p[7] + [30.0, 0.0, 0.0]]), ids=[7]))
    assert ts.ids.tolist() == [3, 7]
    assert ts.n_updates.tolist() == [2, 3]
    # The id-7 filter took the 30 m jump (no new track, no gate).
    assert ts.positions[1, 0] > 10.0
    # A detection with an unknown id (-1) is associated by nearest neighbour.
    ts = tr.update(0.15, Detections(np.array([p[3] + [0.02, 0.0, 0.0]]), ids=[-1]))
    assert ts.ids.tolist() == [3, 7] and ts.n_updates.tolist() == [3, 3]
    # A new id opens a new track.
    ts = tr.update(0.2, Detections(np.array([[50.0, 50.0, 20.0]]), ids=[11]))
    assert ts.ids.tolist() == [3, 7, 11]


def establish(tracker, seed=0, duration_s=3.0, v=(0.75, 0.0, 0.0)):
    rng = np.random.default_rng(seed)
    p0 = np.array([0.0, 0.0, 20.0])
    v = np.asarray(v)
    t = 0.0
    for k in range(int(duration_s * RATE_HZ) + 1):
        t = k / RATE_HZ
        tracker.update(t, (p0 + v * t)[None] + rng.normal(0.0, SIGMA, (1, 3)))
    return t, p0, v


def test_coasting_continues_at_the_estimated_velocity():
    tr = ObstacleTracker()
    t_last, p0, v = establish(tr)
    now = tr.tracks_at(t_last)
    later = tr.tracks_at(t_last + 0.5)
    np.testing.assert_allclose(
        later.positions, now.positions + 0.5 * now.velocities, rtol=0, atol=1e-12
    )
    np.testing.assert_array_equal(later.velocities, now.velocities)
    # ... which is the truth to within the estimation error (< 0.1 m after 0.5 s).
    assert np.linalg.norm(later.positions[0] - (p0 + v * (t_last + 0.5))) < 0.1
    assert later.position_cov_trace_m2[0] > now.position_cov_trace_m2[0]
    # Coasting through empty batches equals one prediction (exact Q discretisation).
    for k in range(1, 11):
        tr.update(t_last + 0.05 * k, np.zeros((0, 3)))
    coasted = tr.tracks_at(t_last + 0.5)
    np.testing.assert_allclose(coasted.positions, later.positions, atol=1e-12)
    np.testing.assert_allclose(
        coasted.position_covariances, later.position_covariances, rtol=1e-10, atol=1e-15
    )


def test_tracks_at_does_not_modify_the_tracker():
    tr = ObstacleTracker()
    t_last, _, _ = establish(tr)
    before = tr.tracks_at(t_last)
    tr.tracks_at(t_last + 0.7)
    tr.predict(t_last + 0.2)
    after = tr.tracks_at(t_last)
    np.testing.assert_array_equal(after.positions, before.positions)
    np.testing.assert_array_equal(after.position_covariances, before.position_covariances)


def test_states_at_is_tracks_at_without_the_covariances():
    # Identified and anonymous tracks, one with a shape, one coasting, one past the timeout:
    # the tick's light query gives the same tracks, positions and velocities as the full one.
    rng = np.random.default_rng(3)
    tr = ObstacleTracker(TrackerConfig(coast_timeout_s=1.0))
    truth = np.array([[0.0, 0.0, 5.0], [10.0, 0.0, 5.0], [0.0, 10.0, 5.0]])
    axes = np.array([[1.0, 2.0, 1.0], [np.nan] * 3, [np.nan] * 3])
    for k in range(20):
        t = 0.05 * k
        seen = 3 if k < 12 else 2  # track 3 (the second row) coasts from t = 0.6
        rows = [0, 1, 2][:seen] if k < 12 else [0, 2]
        pos = truth[rows] + 0.3 * t + rng.normal(0, 0.05, (seen, 3))
        tr.update(t, pos, ids=np.array([7, 3, -1])[rows], semi_axes=axes[rows])
    for query in (0.95, 1.3, 1.61, 2.5):
        full, light = tr.tracks_at(query), tr.states_at(query)
        np.testing.assert_array_equal(light.ids, full.ids)
        np.testing.assert_allclose(light.positions, full.positions, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(light.velocities, full.velocities, rtol=1e-13, atol=1e-13)
        np.testing.assert_array_equal(light.semi_axes, full.semi_axes)
        np.testing.assert_array_equal(light.rotations, full.rotations)
    assert tr.states_at(1.3).ids.tolist() == [-1, 3, 7] and len(tr.states_at(2.5).ids) == 0
    # and as the law's obstacles (ObstacleSet.owning, no copies) they are the set the checked
    # constructor makes: the ellipsoid as one, the shapeless tracks as 1 m spheres
    light = tr.states_at(1.3)
    obs = track_obstacles(light)
    want = ObstacleSet(
        position=light.positions, velocity=light.velocities,
        semi_axes=[[1.0] * 3, [1.0] * 3, [1.0, 2.0, 1.0]], rotation=light.rotations,
        is_sphere=[True, True, False], ids=light.ids,
    )  # fmt: skip
    for name in ("position", "velocity", "semi_axes", "rotation", "is_sphere", "ids"):
        np.testing.assert_array_equal(getattr(obs, name), getattr(want, name))
        assert getattr(obs, name).dtype == getattr(want, name).dtype
    np.testing.assert_array_equal(obs.bounding_radius, [1.0, 1.0, 2.0])
    assert len(track_obstacles(tr.states_at(2.5))) == 0


def test_deletion_after_the_coast_timeout():
    tr = ObstacleTracker(TrackerConfig(coast_timeout_s=1.0))
    t_last, _, _ = establish(tr)
    assert len(tr.tracks_at(t_last + 1.0)) == 1  # exactly at the timeout: still alive
    assert len(tr.tracks_at(t_last + 1.01)) == 0  # query: left out
    assert len(tr) == 1  # ... but a query deletes nothing
    tr.update(t_last + 1.01, np.zeros((0, 3)))
    assert len(tr) == 0
    # A later detection at the old place opens a fresh track.
    ts = tr.update(t_last + 1.05, np.array([[2.25, 0.0, 20.0]]))
    assert len(ts) == 1 and ts.n_updates[0] == 1


def test_non_finite_detections_are_rejected_and_counted():
    tr = ObstacleTracker()
    z = np.array([[0.0, 0.0, 20.0], [np.nan, 1.0, 20.0], [5.0, np.inf, 20.0]])
    ts = tr.update(0.0, z)
    assert len(ts) == 1
    assert tr.rejected["non_finite"] == 2
    ts = tr.update(0.05, np.array([[0.01, 0.0, 20.0], [np.nan, np.nan, np.nan]]))
    assert len(ts) == 1 and ts.n_updates[0] == 2
    assert tr.rejected["non_finite"] == 3
    assert np.all(np.isfinite(ts.positions)) and np.all(np.isfinite(ts.velocities))
    # Non-finite time: the whole batch is dropped.
    tr.update(float("nan"), np.array([[0.0, 0.0, 20.0]]))
    assert tr.rejected["bad_time"] == 1 and tr.latest_time_s == 0.05


def test_out_of_order_batches_are_rejected_and_counted():
    tr = ObstacleTracker()
    t_last, _, _ = establish(tr)
    before = tr.tracks_at(t_last)
    ts = tr.update(t_last - 0.2, np.array([[100.0, 0.0, 20.0], [0.0, 0.0, 20.0]]))
    assert tr.rejected["out_of_order"] == 2
    assert len(ts) == 1 and tr.latest_time_s == t_last
    np.testing.assert_array_equal(tr.tracks_at(t_last).positions, before.positions)
    # Same-time batches (several sensors at one instant) are accepted.
    tr.update(t_last, np.array([before.positions[0] + 0.01]))
    assert tr.rejected["out_of_order"] == 2
    assert tr.tracks_at(t_last).n_updates[0] == before.n_updates[0] + 1


def test_unmatched_detection_beyond_the_gate_opens_a_new_track():
    tr = ObstacleTracker()
    t_last, _, _ = establish(tr)
    pos = tr.tracks_at(t_last + 0.05).positions[0]
    ts = tr.update(t_last + 0.05, np.array([pos + [0.0, 2.5, 0.0], pos + [0.01, 0.0, 0.0]]))
    assert len(ts) == 2
    assert ts.n_updates.tolist() == [1, int(RATE_HZ * 3.0) + 2]  # ids -2 (new), -1 (old)


def test_shape_is_carried_through_latest_wins():
    tr = ObstacleTracker()
    rot = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    tr.update(0.0, Detections(np.array([[0.0, 0.0, 20.0]]), ids=[1]))
    ts = tr.tracks_at(0.0)
    assert not ts.has_shape[0] and np.all(np.isnan(ts.semi_axes[0]))
    np.testing.assert_array_equal(ts.rotations[0], np.eye(3))
    z = np.array([[0.0, 0.0, 20.0]])
    tr.update(0.05, z, ids=[1], semi_axes=[[1.0, 2.0, 3.0]], rotations=rot[None])
    tr.update(0.1, np.array([[0.0, 0.0, 20.0]]), ids=[1], semi_axes=[[1.5, 1.5, 1.5]])
    ts = tr.tracks_at(0.1)
    assert ts.has_shape[0]
    np.testing.assert_array_equal(ts.semi_axes[0], [1.5, 1.5, 1.5])
    np.testing.assert_array_equal(ts.rotations[0], np.eye(3))  # latest batch: no rotation given
    # Non-finite shape: the position is used, the shape ignored and counted.
    ts = tr.update(0.15, np.array([[0.0, 0.0, 20.0]]), ids=[1], semi_axes=[[np.nan, 1.0, 1.0]])
    assert ts.n_updates[0] == 4 and tr.rejected["non_finite_shape"] == 1
    np.testing.assert_array_equal(ts.semi_axes[0], [1.5, 1.5, 1.5])


def test_duplicate_ids_in_one_batch():
    tr = ObstacleTracker()
    ts = tr.update(0.0, np.array([[0.0, 0.0, 20.0], [9.0, 0.0, 20.0]]), ids=[5, 5])
    assert len(ts) == 1 and tr.rejected["duplicate_id"] == 1
    np.testing.assert_array_equal(ts.positions[0], [0.0, 0.0, 20.0])


def test_outputs_are_stacked_arrays():
    tr = ObstacleTracker()
    empty = tr.tracks_at(0.0)
    assert empty.positions.shape == (0, 3) and empty.rotations.shape == (0, 3, 3)
    ts = tr.update(0.0, np.array([[0.0, 0.0, 20.0], [5.0, 0.0, 20.0], [0.0, 5.0, 20.0]]))
    assert ts.positions.shape == (3, 3) and ts.velocities.shape == (3, 3)
    assert ts.semi_axes.shape == (3, 3) and ts.rotations.shape == (3, 3, 3)
    assert ts.ids.shape == ts.position_cov_trace_m2.shape == ts.velocity_cov_trace_m2ps2.shape
    assert ts.position_covariances.shape == (3, 3, 3)
    assert ts.ids.tolist() == [-3, -2, -1]


def test_config_validation():
    with pytest.raises(ValueError):
        TrackerConfig(measurement_std_m=0.0)
    with pytest.raises(ValueError):
        TrackerConfig(coast_timeout_s=float("nan"))


@pytest.mark.parametrize("dt", [0.0, 0.05, 0.37, -0.2])
def test_process_noise_matches_filterpy(dt):
    from filterpy.common import Q_continuous_white_noise

    expected = Q_continuous_white_noise(
        dim=2, dt=abs(dt), spectral_density=0.3, block_size=3, order_by_dim=False
    )
    np.testing.assert_allclose(process_noise(dt, 0.3), expected, rtol=1e-14, atol=0.0)
    f = transition(dt)
    np.testing.assert_array_equal(f[:3, 3:], dt * np.eye(3))


def test_update_without_returning_tracks_changes_nothing_else():
    """``return_tracks=False`` (the companion's call) returns None; the tracker ends in the same
    state as with the default, bad batches included."""
    rng = np.random.default_rng(3)
    a, b = ObstacleTracker(), ObstacleTracker()
    for k in range(30):
        t = 0.05 * k if k != 17 else 0.0  # one batch out of order
        z = np.array([[1.0 + 0.1 * k, 2.0, 3.0], [5.0, -0.2 * k, 1.0]]) + rng.normal(
            0, 0.05, (2, 3)
        )
        ids = [3, -1] if k % 3 else [3, 4]
        assert isinstance(a.update(t, z, ids=ids), tracking.TrackSet)
        assert b.update(t, z, ids=ids, return_tracks=False) is None
    assert a.update(math.nan, np.zeros((1, 3))) is not None
    assert b.update(math.nan, np.zeros((1, 3)), return_tracks=False) is None
    ta, tb = a.tracks_at(2.0), b.tracks_at(2.0)
    np.testing.assert_array_equal(ta.ids, tb.ids)
    np.testing.assert_array_equal(ta.positions, tb.positions)
    np.testing.assert_array_equal(ta.position_covariances, tb.position_covariances)
    assert a.rejected == b.rejected and a.rejected["out_of_order"] == 2


# ----------------------------------------------------------------------------- time bounds
def track_genuine(tr, t0, n, dt=0.05, now_lead_s=0.0, p=(0.0, 0.0, 20.0)):
    """``n`` detections of obstacle 4 at rest at ``p``, stamped t0 + k dt, with ``now`` that
    time plus ``now_lead_s``; returns how many were absorbed (its n_updates grew)."""
    absorbed = 0
    for k in range(n):
        t = t0 + k * dt
        before = int(tr.tracks_at(t).n_updates[tr.tracks_at(t).ids == 4].sum())
        ts = tr.update(t, np.array([p]), ids=[4], now=t + now_lead_s)
        absorbed += int(ts.n_updates[ts.ids == 4].sum()) > before
    return absorbed


def test_a_future_stamped_batch_is_refused_and_tracking_goes_on():
    """Given a tracked obstacle, when one batch stamped 1000 s ahead of ``now`` arrives, then
    it is refused as ``future`` (no track, time unchanged) and every later genuine batch is
    absorbed; without ``now`` the same batch would have locked out the rest of the mission."""
    tr = ObstacleTracker()
    assert track_genuine(tr, 0.0, 10) == 10
    ts = tr.update(1000.0, np.array([[50.0, 0.0, 20.0]]), ids=[9], now=0.5)
    assert tr.rejected["future"] == 1 and ts.ids.tolist() == [4] and tr.latest_time_s == 0.45
    assert track_genuine(tr, 0.5, 40) == 40
    assert tr.rejected["out_of_order"] == 0
    legacy = ObstacleTracker()
    track_genuine(legacy, 0.0, 10)
    legacy.update(1000.0, np.array([[50.0, 0.0, 20.0]]), ids=[9])  # no now: accepted
    for k in range(10):
        legacy.update(0.5 + 0.05 * k, np.array([[0.0, 0.0, 20.0]]), ids=[4])
    assert legacy.rejected["out_of_order"] == 10


def test_a_stamp_within_the_future_bound_locks_out_at_most_max_future_s():
    """Given ``max_future_s`` 0.5, when a batch stamped 0.4 s ahead of ``now`` is accepted,
    then genuine batches stamped before it are out of order, and those after it are absorbed
    again: at most 0.4 s of them are lost."""
    tr = ObstacleTracker(TrackerConfig(max_future_s=0.5))
    track_genuine(tr, 0.0, 10)
    tr.update(0.9, np.array([[50.0, 0.0, 20.0]]), ids=[9], now=0.5)
    assert tr.rejected["future"] == 0 and tr.latest_time_s == 0.9
    absorbed = track_genuine(tr, 0.5, 20)  # stamped 0.5 .. 1.45
    lost = tr.rejected["out_of_order"]
    assert lost == 8 and absorbed == 12  # 0.5 .. 0.85 lost (0.4 s), 0.9 .. 1.45 absorbed


def test_future_stamps_accepted_without_now_are_forgotten_once_now_is_given():
    """Given a batch stamped 1e6 s accepted by a call without ``now`` (the genuine track went
    with it: stale at 1e6 s), when the next call passes ``now``, then the forged track is
    forgotten and the genuine batches are absorbed again."""
    tr = ObstacleTracker()
    track_genuine(tr, 0.0, 5)
    tr.update(1e6, np.array([[50.0, 0.0, 20.0]]), ids=[9])
    assert tr.latest_time_s == 1e6 and tr.tracks_at(1e6).ids.tolist() == [9]
    assert track_genuine(tr, 0.25, 5) == 5
    assert tr.tracks_at(0.45).ids.tolist() == [4] and len(tr) == 1
    assert tr.latest_time_s == 0.45 and tr.rejected["out_of_order"] == 0


def test_a_nan_now_drops_the_batch_as_bad_time():
    tr = ObstacleTracker()
    tr.update(0.0, np.array([[0.0, 0.0, 20.0]]), now=math.nan)
    assert tr.rejected["bad_time"] == 1 and len(tr) == 0 and tr.latest_time_s is None


def test_empty_batches_advance_time_cleanly():
    """Given a track, when only empty batches (the sensor's heartbeat, arrays of K = 0) come,
    with ``now``, then nothing is rejected, time advances and the track coasts out."""
    tr = ObstacleTracker(TrackerConfig(coast_timeout_s=1.0))
    track_genuine(tr, 0.0, 5)
    empty = dict(
        ids=np.zeros(0, np.int64), semi_axes=np.zeros((0, 3)), rotations=np.zeros((0, 3, 3))
    )
    for k in range(1, 25):
        t = 0.2 + 0.05 * k
        ts = tr.update(t, np.zeros((0, 3)), **empty, now=t, return_tracks=(k == 1))
        if k == 1:
            assert ts.ids.tolist() == [4]
    tr.update(1.5, Detections(np.zeros((0, 3)), **empty), now=1.5)  # the same, as Detections
    assert sum(tr.rejected.values()) == 0
    assert tr.latest_time_s == 1.5 and len(tr) == 0  # last detection at 0.2: deleted at 1.25


# ----------------------------------------------------------------------------- sizes and floods
def test_claimed_sizes_beyond_the_bound_or_not_positive_are_rejected():
    """Given max_obstacle_radius_m 10, when detections claim a 1 km, a 0 m and a negative
    semi-axis, then each is dropped as ``oversized`` (no track); a 10 m one is tracked."""
    tr = ObstacleTracker()
    z = np.array([[0.0, 0.0, 20.0], [30.0, 0.0, 20.0], [60.0, 0.0, 20.0], [90.0, 0.0, 20.0]])
    axes = [[1000.0, 1.0, 1.0], [1.0, 0.0, 1.0], [1.0, 1.0, -2.0], [10.0, 10.0, 10.0]]
    ts = tr.update(0.0, z, ids=[1, 2, 3, 4], semi_axes=axes)
    assert tr.rejected["oversized"] == 3 and ts.ids.tolist() == [4]
    np.testing.assert_array_equal(ts.semi_axes[0], [10.0, 10.0, 10.0])
    ts = tr.update(0.05, z[:1], semi_axes=axes[:1])  # anonymous: the same
    assert tr.rejected["oversized"] == 4 and ts.ids.tolist() == [4]
    small = ObstacleTracker(TrackerConfig(max_obstacle_radius_m=2.0))
    assert len(small.update(0.0, z[:1], semi_axes=[[3.0, 1.0, 1.0]])) == 0
    assert small.rejected["oversized"] == 1


def test_the_association_gate_does_not_grow_with_the_claimed_size():
    """Given a track, when an anonymous detection 3 m away claims a 9 m obstacle, then it opens
    a new track: the gate stays ``gate_max_m`` (2 m) whatever the size."""
    tr = ObstacleTracker()
    tr.update(0.0, np.array([[0.0, 0.0, 20.0]]), semi_axes=[[9.0, 9.0, 9.0]])
    ts = tr.update(0.05, np.array([[3.0, 0.0, 20.0]]), semi_axes=[[9.0, 9.0, 9.0]])
    assert len(ts) == 2 and ts.n_updates.tolist() == [1, 1]


def grid(n, spacing_m=3.0):
    """``n`` points on a square grid ``spacing_m`` apart (beyond the 2 m gate), z = 20 m."""
    side = math.ceil(math.sqrt(n))
    k = np.arange(n)
    return np.stack([spacing_m * (k % side), spacing_m * (k // side), np.full(n, 20.0)], axis=1)


def test_ten_thousand_anonymous_detections_cost_a_bounded_update():
    """Given a tracked obstacle with an id, when one batch brings it and 10,000 anonymous
    detections (twice), then at most ``max_anonymous_tracks`` anonymous tracks exist, the
    identified obstacle is still tracked, and every dropped detection is counted."""
    cfg = TrackerConfig()
    tr = ObstacleTracker(cfg)
    flood = grid(10_000) + [1000.0, 0.0, 0.0]
    z = np.concatenate([[[0.0, 0.0, 20.0]], flood])
    ids = np.concatenate([[4], np.full(10_000, -1)])
    cap, n_anon = cfg.max_detections_per_update, cfg.max_anonymous_tracks
    for k in range(2):
        ts = tr.update(0.05 * k, z, ids=ids, now=0.05 * k)
        assert len(tr) == len(ts) == 1 + n_anon and np.sum(ts.ids < 0) == n_anon
        assert tr.rejected["overflow"] == (k + 1) * (10_001 - cap)
        assert tr.rejected["track_limit"] == (k + 1) * (cap - 1 - n_anon)
    assert ts.n_updates[ts.ids == 4].tolist() == [2]
    assert ts.n_updates[ts.ids < 0].tolist() == [2] * n_anon  # the same 16, matched again


def test_identified_tracks_are_capped_and_the_pools_are_separate():
    """Given max_identified_tracks 8, when 20 new ids arrive, then 8 tracks open (12
    ``track_limit``), and an anonymous obstacle still gets its own track."""
    tr = ObstacleTracker(TrackerConfig(max_identified_tracks=8))
    z = np.concatenate([grid(20), [[-50.0, 0.0, 20.0]]])
    ts = tr.update(0.0, z, ids=[*range(20), -1])
    assert ts.ids.tolist() == [-1, *range(8)] and tr.rejected["track_limit"] == 12


def test_new_config_bounds_are_validated():
    with pytest.raises(ValueError):
        TrackerConfig(gate_max_m=7.0)  # beyond max_gate_m (6 m)
    assert TrackerConfig(gate_max_m=7.0, max_gate_m=8.0).gate_max_m == 7.0
    for bad in (
        dict(max_future_s=math.nan),
        dict(max_obstacle_radius_m=0.0),
        dict(max_detections_per_update=0),
        dict(max_anonymous_tracks=2.5),
        dict(max_identified_tracks=True),
    ):
        with pytest.raises(ValueError):
            TrackerConfig(**bad)


# --- the filter against filterpy, the readable reference -------------------------------------


def test_cv_filter_equals_filterpy_step_for_step():
    """cv_predict / cv_update (vectorised, 3 x 3 blocks) against filterpy's KalmanFilter with
    the full F, Q, H, R matrices: irregular steps (0, backwards, long), per-track noise levels,
    300 steps of 4 tracks at once."""
    from filterpy.common import Q_continuous_white_noise
    from filterpy.kalman import KalmanFilter

    rng = np.random.default_rng(11)
    q, m = 0.07, 4
    r = np.array([0.05, 0.2, 0.001, 1.0]) ** 2
    z0 = rng.uniform(-5, 5, (m, 3))
    ref = []
    for k in range(m):
        kf = KalmanFilter(dim_x=6, dim_z=3)
        kf.x = np.concatenate([z0[k], np.zeros(3)]).reshape(6, 1)
        kf.H = np.hstack([np.eye(3), np.zeros((3, 3))])
        kf.R = r[k] * np.eye(3)
        ref.append(kf)
    p0 = cv_initial_covariance(r, 2.0)
    for kf, p in zip(ref, p0, strict=True):
        kf.P = p.copy()
    x, p = np.concatenate([z0, np.zeros((m, 3))], axis=1), p0
    for step in range(300):
        dt = rng.choice([0.0, 0.02, 0.05, 0.4, -0.03], size=m)
        x, p = cv_predict(x, p, dt, q)
        z = rng.normal(0, 1, (m, 3)) + step * 0.01
        upd = rng.random(m) < 0.7
        if upd.any():
            x[upd], p[upd] = cv_update(x[upd], p[upd], z[upd], r[upd])
        for k, kf in enumerate(ref):
            qk = Q_continuous_white_noise(
                dim=2, dt=abs(dt[k]), spectral_density=q, block_size=3, order_by_dim=False
            )
            kf.predict(F=transition(dt[k]), Q=qk)
            if upd[k]:
                kf.update(z[k].reshape(3, 1))
            np.testing.assert_allclose(x[k], kf.x[:, 0], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(p[k], kf.P, rtol=1e-9, atol=1e-14)


def test_a_measured_velocity_starts_and_corrects_the_track():
    """ADS-B-like reports (position within 5 m, velocity within 0.1 m/s, at 1 Hz): the first
    report starts the track at the reported velocity (not 0), and the velocity error after 4
    reports is far below the position-only filter's; a velocity that is NaN, infinite or
    supersonic is ignored, counted, and the position still used."""
    v = np.array([12.0, -5.0, 1.0])
    cfg = TrackerConfig(measurement_std_m=5.0, gate_max_m=6.0)
    with_v, without = ObstacleTracker(cfg), ObstacleTracker(cfg)
    rng = np.random.default_rng(2)
    for k in range(4):
        t = float(k)
        z = (np.array([100.0, 50.0, 30.0]) + v * t)[None] + rng.normal(0, 5.0, (1, 3))
        a = with_v.update(
            t, z, ids=[7], velocities=(v + rng.normal(0, 0.1, 3))[None], velocity_std_mps=0.3
        )
        b = without.update(t, z, ids=[7])
        if k == 0:
            np.testing.assert_allclose(a.velocities[0], v, atol=0.5)
            assert np.all(b.velocities[0] == 0.0)
    assert np.linalg.norm(a.velocities[0] - v) < 0.3
    assert np.linalg.norm(b.velocities[0] - v) > 1.0
    assert with_v.rejected["bad_velocity"] == 0
    bad = np.array([[np.nan, 0.0, 0.0], [np.inf, 0.0, 0.0], [400.0, 0.0, 0.0]])
    tr = ObstacleTracker()
    ts = tr.update(0.0, [[0.0, 0, 0], [10.0, 0, 0], [20.0, 0, 0]], ids=[1, 2, 3], velocities=bad)
    assert len(ts) == 3 and np.all(ts.velocities == 0.0)
    assert tr.rejected["bad_velocity"] == 3
    # all-NaN rows mean "not measured": not counted
    tr.update(0.1, [[0.0, 0, 0]], ids=[1], velocities=np.full((1, 3), np.nan))
    assert tr.rejected["bad_velocity"] == 3

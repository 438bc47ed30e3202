"""Obstacle world and simulated sensing (sim_bridge.world)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from companion.scenario import ObstacleSpec
from sim_bridge.world import (
    ObstacleWorld,
    ellipsoid_surface_distance,
    in_sensing_region,
    sense,
)


def _sphere(pos, vel, r=1.0, name="s"):
    return ObstacleSpec(
        name=name,
        shape="sphere",
        semi_axes_m=np.full(3, r),
        rotation=np.eye(3),
        position_m=np.asarray(pos, float),
        velocity_mps=np.asarray(vel, float),
    )


def test_constant_velocity_and_waypoint_motion():
    wp = ObstacleSpec(
        name="w",
        shape="sphere",
        semi_axes_m=np.ones(3),
        rotation=np.eye(3),
        position_m=np.zeros(3),
        velocity_mps=np.zeros(3),
        waypoint_times_s=np.array([0.0, 10.0, 20.0]),
        waypoints_m=np.array([[0.0, 0, 0], [10.0, 0, 0], [10.0, 5.0, 0]]),
    )
    world = ObstacleWorld([_sphere([14, 37, 20], [0, -0.75, 0]), wp])
    st = world.states(4.0)
    np.testing.assert_allclose(st.position_m[0], [14, 34, 20], atol=1e-12)
    np.testing.assert_allclose(st.velocity_mps[0], [0, -0.75, 0], atol=1e-12)
    np.testing.assert_allclose(st.position_m[1], [4, 0, 0], atol=1e-12)
    np.testing.assert_allclose(st.velocity_mps[1], [1, 0, 0], atol=1e-12)
    st = world.states(15.0)
    np.testing.assert_allclose(st.position_m[1], [10, 2.5, 0], atol=1e-12)
    np.testing.assert_allclose(st.velocity_mps[1], [0, 0.5, 0], atol=1e-12)
    np.testing.assert_allclose(world.states(99.0).position_m[1], [10, 5, 0], atol=1e-12)


def test_sphere_surface_distance_is_exact():
    world = ObstacleWorld([_sphere([1, 2, 3], [0, 0, 0], r=1.5)])
    rng = np.random.default_rng(0)
    pts = rng.uniform(-6, 6, size=(200, 3))
    expected = np.linalg.norm(pts - [1, 2, 3], axis=1) - 1.5
    np.testing.assert_allclose(world.surface_distance(pts, 0.0)[:, 0], expected, atol=1e-9)


@pytest.mark.parametrize("axes", [(3.0, 2.0, 1.0), (2.0, 2.0, 1.0), (1.0, 2.0, 3.0), (1, 1, 1)])
def test_ellipsoid_distance_matches_dense_surface_sampling(axes):
    a = np.asarray(axes, float)
    rng = np.random.default_rng(1)
    u = rng.normal(size=(300_000, 3))
    surface = u / np.linalg.norm(u, axis=1)[:, None] * a
    pts = rng.uniform(-4, 4, size=(40, 3))
    pts[:10] *= 0.25  # some points inside
    d = ellipsoid_surface_distance(pts, a)
    brute = np.min(np.linalg.norm(pts[:, None] - surface[None], axis=-1), axis=1)
    inside = np.sum((pts / a) ** 2, axis=1) < 1
    assert np.all((d < 0) == inside)
    # 3e5 samples on at most 4 pi 3^2 = 113 m^2 are ~0.02 m apart: the sampled minimum is within
    # that of the true one, and never below it.
    np.testing.assert_allclose(np.abs(d), brute, atol=0.02)
    assert np.all(np.abs(d) <= brute + 1e-9)  # exact distance never exceeds a sampled one


def test_rotated_ellipsoid_distance_uses_body_axes():
    rot = Rotation.from_euler("ZYX", [90, 0, 0], degrees=True).as_matrix()
    spec = ObstacleSpec("e", "ellipsoid", np.array([3.0, 1.0, 1.0]), rot, np.zeros(3), np.zeros(3))
    world = ObstacleWorld([spec])
    # Long axis now along inertial y: a point 4 m north is 1 m out, 4 m east is 3 m out.
    d = world.surface_distance(np.array([[0, 4.0, 0], [4.0, 0, 0]]), 0.0)[:, 0]
    np.testing.assert_allclose(d, [1.0, 3.0], atol=1e-9)


def test_sensing_cylinder_gate_counts_the_surface():
    obs = np.array([[10.9, 0, 0], [11.1, 0, 0], [0, 0, 3.9], [0, 0, -4.1], [7.8, 7.8, 0]])
    seen = in_sensing_region(np.zeros((1, 3)), obs, np.ones(5), 10.0, 3.0)[0]
    # 10.9 m away with a 1 m radius reaches the 10 m cylinder; 11.1 m does not; likewise 3 m
    # half-height; the corner case at rho = 11.03 m is outside.
    assert seen.tolist() == [True, False, True, False, False]


def test_sense_reports_seen_obstacles_with_stated_noise():
    world = ObstacleWorld([_sphere([5, 0, 0], [0, 0, 0]), _sphere([30, 0, 0], [0, 0, 0])])
    rng = np.random.default_rng(3)
    errors = []
    for k in range(2000):
        (det,) = sense(world, np.zeros((1, 3)), 0.05 * k, rng, noise_std_m=0.05)
        assert det.ids.tolist() == [0]
        errors.append(det.position_m[0] - [5, 0, 0])
    errors = np.array(errors)
    # 2000 samples: the sample std is within 5 % of 0.05 m, the mean within 4 sigma/sqrt(n).
    np.testing.assert_allclose(errors.std(axis=0), 0.05, rtol=0.05)
    assert np.all(np.abs(errors.mean(axis=0)) < 4 * 0.05 / np.sqrt(2000))
    (det,) = sense(world, np.zeros((1, 3)), 0.0, rng, report_ids=False)
    assert det.ids.tolist() == [-1]

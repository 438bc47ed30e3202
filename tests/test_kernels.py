"""The compiled kernels give the numpy reference's numbers (companion.guidance.kernels)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.guidance import kernels, vrb
from companion.guidance.flow import FlowGains, ObstacleSet, induced_velocity
from companion.guidance.reference import trajectory_from_dict, vehicle_references

RTOL = 1e-12  # relative to the largest magnitude of each compared array (round-off only)


def _close(a: np.ndarray, b: np.ndarray, rtol: float = RTOL) -> None:
    scale = max(1.0, float(np.max(np.abs(b))) if b.size else 1.0)
    np.testing.assert_allclose(a, b, rtol=0.0, atol=rtol * scale)


def _flow_case(rng: np.random.Generator, n: int, m: int):
    p = rng.uniform(-8, 8, (n, 3)) * [1, 1, 0.4]
    vi = rng.normal(size=(n, 3))
    vinf = rng.normal(size=(n, 3)) * 1.5
    op = rng.uniform(-8, 8, (m, 3)) * [1, 1, 0.4]
    ov = rng.normal(size=(m, 3))
    radii = rng.uniform(0.3, 2.0, m)
    # Some vehicles inside a buffered body, one at an obstacle's centre, one with |U| = 0.
    if m and n > 3:
        p[0] = op[0] + rng.normal(size=3) * 0.3 * radii[0]
        p[1] = op[-1]
        vinf[2] = ov[0]
        p[2] = op[0] + [0.0, radii[0] + 1.5, 0.0]
    return p, vi, vinf, ObstacleSet.spheres(op, ov, radii)


@pytest.mark.parametrize("seed", range(40))
def test_sphere_chain_equals_numpy_induced_velocity(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(1, 12)), int(rng.integers(0, 12))
    p, vi, vinf, obs = _flow_case(rng, n, m)
    gains = FlowGains(
        k_h=float(rng.uniform(0.1, 3)),
        buffer_m=float(rng.uniform(0, 1.5)),
        min_freestream_mps=float(rng.choice([0.0, 0.05, 0.5])),
    )
    for freestream in (vinf, None):
        fast = induced_velocity(p, vi, freestream, obs, gains, compiled=True)
        ref = induced_velocity(p, vi, freestream, obs, gains, compiled=False)
        _close(fast.velocity, ref.velocity)
        _close(fast.force, ref.force)
        _close(fast.deflection, ref.deflection)
        np.testing.assert_array_equal(fast.active, ref.active)
        np.testing.assert_array_equal(fast.inside, ref.inside)
        np.testing.assert_array_equal(fast.order, ref.order)


def test_sphere_chain_tie_break_and_nan_rows() -> None:
    """Equal clearances are ordered by obstacle position as np.lexsort does; a NaN obstacle
    affects nobody, in both implementations."""
    p = np.array([[0.0, 0.0, 0.0], [0.5, -0.2, 0.1]])
    v = np.array([[0.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    op = np.array([[2.0, 3.0, 0.0], [-2.0, 3.0, 0.0], [2.0, -3.0, 0.0], [np.nan, 1.0, 0.0]])
    obs = ObstacleSet.spheres(op, np.zeros((4, 3)), 1.0)
    fast = induced_velocity(p, v, v, obs, compiled=True)
    ref = induced_velocity(p, v, v, obs, compiled=False)
    np.testing.assert_array_equal(fast.order[:, 1:], ref.order[:, 1:])  # NaN row sorts anywhere
    _close(fast.velocity, ref.velocity)
    assert not fast.active[:, 3].any() and not ref.active[:, 3].any()
    assert np.all(np.isfinite(fast.velocity))


def test_sphere_chain_not_used_for_ellipsoids() -> None:
    """Mixed sets take the numpy path: the result is the reference's exactly."""
    rng = np.random.default_rng(3)
    p, vi, vinf, sph = _flow_case(rng, 6, 3)
    ell = ObstacleSet.ellipsoids(
        [[0.0, 4.0, 0.0]], [[0.0, -1.0, 0.0]], [[2.0, 1.0, 0.7]], [np.eye(3)]
    )
    obs = ObstacleSet.concat(sph, ell)
    fast = induced_velocity(p, vi, vinf, obs, compiled=True)
    ref = induced_velocity(p, vi, vinf, obs, compiled=False)
    np.testing.assert_array_equal(fast.velocity, ref.velocity)


@pytest.mark.parametrize("seed", range(25))
def test_dense_kernel_equals_numpy_constraint_forces(seed: int) -> None:
    rng = np.random.default_rng(100 + seed)
    n = int(rng.integers(3, 14))
    slots = rng.uniform(-4, 4, (n, 3))
    edges = vrb.as_edge_array(vrb.rigid_edges_for_slots(slots))
    lengths = vrb.edge_lengths(slots, edges)
    r = slots + rng.normal(scale=0.3, size=slots.shape)
    v = rng.normal(size=(n, 3))
    f = rng.normal(size=(n, 3)) * 3
    masses = rng.uniform(0.5, 2.0, n)
    integral = rng.normal(size=edges.shape[0]) * 0.1
    weights = rng.uniform(0, 1, edges.shape[0]) if seed % 2 else None
    if seed % 5 == 0:  # a degenerate (zero-length) edge
        r[edges[0, 1]] = r[edges[0, 0]]
    args = (r, v, masses, edges, lengths, f, 1.0, 1.3, 0.2, integral)
    kw = dict(damping=10.0 ** rng.uniform(-6, -1), edge_weights=weights)
    fast = vrb.constraint_forces(*args, **kw, method="dense", compiled=True)
    ref = vrb.constraint_forces(*args, **kw, method="dense", compiled=False)
    _close(fast, ref, 1e-9)  # a linear solve: round-off relative to the condition number
    fc, c, c_dot = vrb.constraint_forces_with_errors(*args, **kw)
    c_ref, c_dot_ref = vrb.constraint_errors(r, v, edges, lengths)
    _close(fc, ref, 1e-9)
    _close(c, c_ref)
    _close(c_dot, c_dot_ref)


def test_constraint_forces_with_errors_large_n_takes_the_sparse_path() -> None:
    rng = np.random.default_rng(7)
    n = vrb.DENSE_MAX_VEHICLES + 8
    slots = rng.uniform(-20, 20, (n, 3))
    edges = vrb.as_edge_array(vrb.rigid_edges_for_slots(slots))
    lengths = vrb.edge_lengths(slots, edges)
    r = slots + rng.normal(scale=0.2, size=slots.shape)
    v, f = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    args = (r, v, np.ones(n), edges, lengths, f, 1.0, 1.0)
    fc, _, _ = vrb.constraint_forces_with_errors(*args, damping=1e-3)
    _close(fc, vrb.constraint_forces(*args, damping=1e-3), 1e-9)


def test_kernel_constants_match_the_reference() -> None:
    assert kernels.MIN_EDGE_LENGTH_M == vrb.MIN_EDGE_LENGTH_M


def test_vehicle_references_one_time_equals_batched() -> None:
    """The single-time fast path (skew matrices) equals the batched einsum/cross path."""
    traj = trajectory_from_dict(
        {
            "kind": "figure_eight",
            "centre_m": [0, 0, 10],
            "half_length_m": 8,
            "half_width_m": 4,
            "period_s": 20,
            "yaw_mode": "heading",
        }
    )
    slots = np.random.default_rng(1).uniform(-3, 3, (9, 3))
    for t in (0.0, 3.7, 11.2):
        one = vehicle_references(traj(t), slots)
        many = vehicle_references(traj(np.array([t])), slots)
        for a, b in zip(one, many, strict=True):
            _close(a, b[0])
    assert np.abs(vehicle_references(traj(3.7), slots)[2]).max() > 0.1  # the terms are not zero

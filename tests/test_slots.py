"""Slot allocation: exact optimum (vs brute force), rectangular case, determinism and ties."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from companion.guidance import slots as sl


def brute_force(p: np.ndarray, s: np.ndarray) -> float:
    """min over all injective maps vehicle -> slot of the total Euclidean distance."""
    d = np.linalg.norm(p[:, None, :] - s[None, :, :], axis=-1)
    rows = np.arange(p.shape[0])
    return min(
        float(d[rows, list(perm)].sum()) for perm in itertools.permutations(range(len(s)), len(p))
    )


def assert_valid(assignment: np.ndarray, n: int, k: int) -> None:
    assert assignment.shape == (n,)
    assert assignment.dtype == np.intp
    assert len(set(assignment.tolist())) == n
    assert np.all((assignment >= 0) & (assignment < k))


@pytest.mark.parametrize("n", list(range(1, 8)))
@pytest.mark.parametrize("seed", range(4))
def test_equals_brute_force(n, seed):
    rng = np.random.default_rng(100 * n + seed)
    p = rng.uniform(-8.0, 8.0, (n, 3))
    s = rng.uniform(-5.0, 5.0, (n, 3))
    a = sl.assign_slots(p, s)
    assert_valid(a, n, n)
    assert sl.total_distance(p, s, a) == pytest.approx(brute_force(p, s), abs=1e-12)


@pytest.mark.parametrize(("n", "k"), [(1, 3), (3, 5), (4, 6), (5, 7)])
def test_rectangular_equals_brute_force(n, k):
    """K > N: a peer has dropped out; every vehicle still gets a distinct slot, optimally."""
    rng = np.random.default_rng(10 * n + k)
    p = rng.uniform(-8.0, 8.0, (n, 3))
    s = rng.uniform(-5.0, 5.0, (k, 3))
    a = sl.assign_slots(p, s)
    assert_valid(a, n, k)
    assert sl.total_distance(p, s, a) == pytest.approx(brute_force(p, s), abs=1e-12)


def test_dropout_keeps_remaining_vehicles_in_their_slots():
    """8 vehicles sitting in their 8 slots; vehicle 5 leaves: the rest keep their slots."""
    rng = np.random.default_rng(3)
    s = rng.uniform(-6.0, 6.0, (8, 3))
    p = s + rng.normal(0.0, 0.05, (8, 3))
    present = np.array([0, 1, 2, 3, 4, 6, 7])
    a = sl.assign_slots(p[present], s)
    np.testing.assert_array_equal(a, present)


def test_large_n_runs_and_is_a_permutation():
    rng = np.random.default_rng(0)
    n = 1000
    p = rng.uniform(-100.0, 100.0, (n, 3))
    s = rng.uniform(-100.0, 100.0, (n, 3))
    a = sl.assign_slots(p, s)
    assert_valid(a, n, n)
    # Optimality certificate: no 2-swap improves the total (necessary condition), sampled.
    d = sl.distance_matrix(p, s)
    i, j = rng.integers(0, n, (2, 20000))
    gain = d[i, a[i]] + d[j, a[j]] - d[i, a[j]] - d[j, a[i]]
    assert np.all(gain <= 1e-9)


def test_all_vehicles_at_one_point_gives_identity():
    """Exact ties everywhere: the canonical answer vehicle i -> slot i, on every call."""
    rng = np.random.default_rng(1)
    s = rng.uniform(-5.0, 5.0, (9, 3))
    p = np.tile([1.0, -2.0, 20.0], (9, 1))
    for _ in range(3):
        np.testing.assert_array_equal(sl.assign_slots(p, s), np.arange(9))
    # -0.0 and +0.0 are the same position.
    p0 = np.zeros((4, 3))
    p0[1, 0] = -0.0
    np.testing.assert_array_equal(sl.assign_slots(p0, s[:4]), np.arange(4))


def test_identical_vehicles_get_ascending_slots():
    rng = np.random.default_rng(2)
    s = rng.uniform(-5.0, 5.0, (7, 3))
    p = rng.uniform(-5.0, 5.0, (7, 3))
    p[4] = p[1]
    p[6] = p[1]
    a = sl.assign_slots(p, s)
    assert_valid(a, 7, 7)
    assert a[1] < a[4] < a[6]
    assert sl.total_distance(p, s, a) == pytest.approx(brute_force(p, s), abs=1e-12)
    # Swapping the identical vehicles' rows changes nothing: same answer.
    q = p.copy()
    q[[1, 4, 6]] = q[[6, 1, 4]]
    np.testing.assert_array_equal(sl.assign_slots(q, s), a)


def test_duplicate_slots_go_in_ascending_order():
    rng = np.random.default_rng(4)
    s = rng.uniform(-5.0, 5.0, (6, 3))
    s[5] = s[2]
    p = rng.uniform(-5.0, 5.0, (6, 3))
    p[0] = s[2] + 0.01
    p[3] = s[2] - 0.01
    a = sl.assign_slots(p, s)
    assert_valid(a, 6, 6)
    assert (a[0], a[3]) == (2, 5)


def test_symmetric_tie_is_reproducible_and_layout_independent():
    """Two optimal allocations of equal cost: every call, every array layout, same answer."""
    p = np.array([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
    s = np.array([[0.0, 1.0, 0.0], [0.0, -1.0, 0.0]])
    first = sl.assign_slots(p, s)
    for _ in range(5):
        np.testing.assert_array_equal(sl.assign_slots(p, s), first)
    np.testing.assert_array_equal(sl.assign_slots(np.asfortranarray(p), s[::1].copy()), first)
    np.testing.assert_array_equal(sl.assign_slots(p.tolist(), s.tolist()), first)


def test_distance_matrix_is_exact_euclidean():
    rng = np.random.default_rng(5)
    a = rng.normal(size=(5, 3))
    b = rng.normal(size=(4, 3))
    np.testing.assert_allclose(
        sl.distance_matrix(a, b), np.linalg.norm(a[:, None] - b[None], axis=-1), rtol=1e-15
    )


def test_world_frame_convenience_matches_local_frame():
    """Absolute positions + centre + T_L^I == relative positions rotated into the local frame."""
    rng = np.random.default_rng(6)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if np.linalg.det(q) < 0:
        q[:, 0] *= -1
    slots_local = rng.uniform(-4.0, 4.0, (8, 3))
    centre = np.array([14.0, 3.0, 20.0])
    positions = centre + rng.uniform(-8.0, 8.0, (8, 3))
    a_world = sl.assign_slots_world(positions, slots_local, centre, q)
    a_local = sl.assign_slots((positions - centre) @ q, slots_local)
    np.testing.assert_array_equal(a_world, a_local)
    # Vehicles exactly in their (rotated) slots are recognised.
    perm = rng.permutation(8)
    placed = centre + slots_local[perm] @ q.T
    np.testing.assert_array_equal(sl.assign_slots_world(placed, slots_local, centre, q), perm)


def test_centroid():
    p = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 4.0, 0.0]])
    np.testing.assert_allclose(sl.centroid(p), [2 / 3, 4 / 3, 0.0])
    np.testing.assert_allclose(sl.centroid(p, [1.0, 1.0, 2.0]), [0.5, 2.0, 0.0])


def test_invalid_inputs():
    with pytest.raises(ValueError):
        sl.assign_slots(np.zeros((3, 3)), np.zeros((2, 3)))  # more vehicles than slots
    with pytest.raises(ValueError):
        sl.assign_slots(np.array([[np.nan, 0.0, 0.0]]), np.zeros((1, 3)))
    with pytest.raises(ValueError):
        sl.assign_slots(np.zeros((2, 2)), np.zeros((2, 2)))
    assert sl.assign_slots(np.zeros((0, 3)), np.zeros((3, 3))).shape == (0,)

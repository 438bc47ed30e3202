"""VRB formation: rigid edge sets, Baumgarte-stabilised constraint forces, form-up.

Tolerances are stated per test. Sign/term errors in J, Jdot rdot, the Baumgarte terms or the
solve break the instantaneous checks (finite differences along the trajectory, independent of
the implementation's Jacobian); a missing damping or wrong flat-case handling breaks the flat and
form-up tests.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.guidance import slots as slot_mod
from companion.guidance import vrb

# The repo's flat 8-vehicle delta (configs/formations.yaml, delta8), local frame, m.
DELTA8 = np.array(
    [
        [4.5, 0.0, 0.0],
        [2.25, 1.5, 0.0],
        [2.25, -1.5, 0.0],
        [0.0, 3.0, 0.0],
        [0.0, 0.0, 0.0],
        [0.0, -3.0, 0.0],
        [-2.25, 4.5, 0.0],
        [-2.25, -4.5, 0.0],
    ]
)
DELTA8 = DELTA8 - DELTA8.mean(axis=0)

# Paper section III.B, the 18 pairs (1-based) for N = 8.
PAPER_PAIRS_1BASED = [
    (1, 2), (1, 3), (1, 4), (2, 3), (2, 4), (2, 5), (3, 4), (3, 5), (3, 6),
    (4, 5), (4, 6), (4, 7), (5, 6), (5, 7), (5, 8), (6, 7), (6, 8), (7, 8),
]  # fmt: skip

G = 9.80665


def spaced_points(n: int, rng: np.random.Generator, flat: bool, spacing: float = 2.0) -> np.ndarray:
    """Random formation with at least ``spacing`` m between vehicles (like real slots)."""
    side = spacing * 1.6 * (n ** (1 / 2) if flat else n ** (1 / 3)) + spacing
    pts: list[np.ndarray] = []
    while len(pts) < n:
        p = rng.uniform(-side / 2, side / 2, 3)
        if flat:
            p[2] = 0.0
        if all(np.linalg.norm(p - q) >= spacing for q in pts):
            pts.append(p)
    return np.array(pts)


def random_state(n: int, seed: int, flat: bool = False):
    rng = np.random.default_rng(seed)
    slots = spaced_points(n, rng, flat)
    edges = np.array(vrb.rigid_edges(n), dtype=np.intp)
    lengths = vrb.edge_lengths(slots, edges)
    r = slots + rng.normal(0.0, 0.5, (n, 3))
    if flat:
        r[:, 2] = 0.0
    v = rng.normal(0.0, 1.0, (n, 3))
    if flat:
        v[:, 2] = 0.0
    m = rng.uniform(0.8, 1.5, n)
    f = rng.normal(0.0, 2.0, (n, 3))
    return r, v, m, edges, lengths, f


def jdot_v_reference(r, v, edges):
    """Jdot rdot by central differences of J(r + v t) rdot (independent of the module)."""
    h = 1e-5
    jp = vrb.rigidity_matrix(r + h * v, edges)
    jm = vrb.rigidity_matrix(r - h * v, edges)
    return (jp - jm) @ v.ravel() / (2 * h)


# --------------------------------------------------------------------------- edges
def test_rigid_edges_n8_is_the_papers_18_pairs():
    assert vrb.rigid_edges(8) == [(i - 1, j - 1) for i, j in PAPER_PAIRS_1BASED]


def test_rigid_edges_small_n():
    assert vrb.rigid_edges(0) == []
    assert vrb.rigid_edges(1) == []
    assert vrb.rigid_edges(2) == [(0, 1)]
    assert vrb.rigid_edges(3) == [(0, 1), (0, 2), (1, 2)]
    with pytest.raises(ValueError):
        vrb.rigid_edges(-1)


@pytest.mark.parametrize("n", list(range(3, 41)))
def test_rigid_edges_count_and_form(n):
    edges = vrb.rigid_edges(n)
    assert len(edges) == 3 * n - 6
    assert len(set(edges)) == len(edges)
    assert all(0 <= i < j < n for i, j in edges)
    assert edges == sorted(edges)


@pytest.mark.parametrize("n", list(range(3, 25)))
def test_generic_infinitesimal_rigidity(n):
    rng = np.random.default_rng(n)
    edges = vrb.rigid_edges(n)
    r = rng.normal(0.0, 3.0, (n, 3))
    assert np.linalg.matrix_rank(vrb.rigidity_matrix(r, edges)) == 3 * n - 6
    # Flat: rank drops to 2N - 3 (paper note 10), J M^-1 J^T singular for N > 3.
    r[:, 2] = 5.0
    assert np.linalg.matrix_rank(vrb.rigidity_matrix(r, edges)) == 2 * n - 3


def test_sparse_rigidity_matrix_equals_dense():
    rng = np.random.default_rng(3)
    r = rng.normal(size=(12, 3))
    edges = vrb.rigid_edges(12)
    dense = vrb.rigidity_matrix(r, edges)
    np.testing.assert_array_equal(vrb.rigidity_matrix(r, edges, sparse=True).toarray(), dense)


def fold_wing_tips(points: np.ndarray, angle: float) -> np.ndarray:
    """Rotate delta8 slots 6 and 7 about the line through slots 3, 4, 5 (parallel to y)."""
    c, s = np.cos(angle), np.sin(angle)
    rot = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
    axis_point = points[4]
    out = points.copy()
    out[6:] = (points[6:] - axis_point) @ rot.T + axis_point
    return out


def test_paper_edges_on_delta8_have_a_finite_mechanism():
    """Slots 3, 4, 5 of delta8 are collinear, so i -> i+1..i+3 leaves the wing tips free to fold."""
    edges = vrb.rigid_edges(8)
    d = vrb.edge_lengths(DELTA8, edges)
    folded = fold_wing_tips(DELTA8, 1.0)
    assert np.max(np.abs(vrb.edge_lengths(folded, edges) - d)) < 1e-12
    assert np.max(np.abs(folded[6:, 2])) > 1.5  # a genuinely different shape


def test_rigid_edges_for_slots_removes_the_mechanism():
    edges = vrb.rigid_edges_for_slots(DELTA8)
    assert len(edges) == 18 and len(set(edges)) == 18
    assert all(0 <= i < j < 8 for i, j in edges)
    assert np.linalg.matrix_rank(vrb.rigidity_matrix(DELTA8, edges)) == 2 * 8 - 3
    d = vrb.edge_lengths(DELTA8, edges)
    # Folding now stretches edges (second order in the angle: flat frames are infinitesimally
    # flexible out of plane, but no longer have a finite mechanism).
    for angle in (0.3, 1.0, 2.0):
        assert np.max(np.abs(vrb.edge_lengths(fold_wing_tips(DELTA8, angle), edges) - d)) > 0.03
    cube = np.array([[x, y, z] for x in (-1.5, 1.5) for y in (-1.5, 1.5) for z in (-1.5, 1.5)])
    ce = vrb.rigid_edges_for_slots(cube)
    assert len(ce) == 18 and np.linalg.matrix_rank(vrb.rigidity_matrix(cube, ce)) == 18


@pytest.mark.parametrize("n", [3, 4, 5, 9, 16, 30])
def test_rigid_edges_for_slots_random_3d_is_infinitesimally_rigid(n):
    slots = spaced_points(n, np.random.default_rng(40 + n), flat=False)
    edges = vrb.rigid_edges_for_slots(slots)
    assert len(edges) == 3 * n - 6 and len(set(edges)) == 3 * n - 6
    assert np.linalg.matrix_rank(vrb.rigidity_matrix(slots, edges)) == 3 * n - 6


def test_rigid_edges_for_slots_rejects_collinear():
    line = np.array([[float(i), 0.0, 0.0] for i in range(5)])
    with pytest.raises(ValueError):
        vrb.rigid_edges_for_slots(line)
    with pytest.raises(ValueError):
        vrb.rigid_edges_for_slots(np.zeros((4, 3)))


# --------------------------------------------------------------------------- helpers
def test_edge_lengths_errors_and_rms():
    r = np.array([[0.0, 0.0, 0.0], [3.0, 4.0, 0.0], [0.0, 0.0, 2.0]])
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    edges = [(0, 1), (0, 2), (1, 2)]
    np.testing.assert_allclose(vrb.edge_lengths(r, edges), [5.0, 2.0, np.sqrt(29.0)], rtol=1e-15)
    c, cdot = vrb.constraint_errors(r, v, edges, [4.0, 2.0, np.sqrt(29.0)])
    np.testing.assert_allclose(c, [1.0, 0.0, 0.0], atol=1e-15)
    # cdot_k = u_k . (v_i - v_j): edge (0,1): u = -(3,4,0)/5, v_0 - v_1 = (-1,0,0) -> 0.6.
    np.testing.assert_allclose(cdot, [0.6, 0.0, 3.0 / np.sqrt(29.0)], rtol=1e-14)
    assert vrb.formation_rms_error(r, edges, [4.0, 2.0, np.sqrt(29.0) + 1.0]) == pytest.approx(
        np.sqrt(2.0 / 3.0), rel=1e-14
    )
    assert vrb.formation_rms_error(r, [], []) == 0.0


def test_constraint_rate_matches_finite_difference():
    r, v, _, edges, lengths, _ = random_state(9, seed=1)
    h = 1e-6
    c_p, _ = vrb.constraint_errors(r + h * v, v, edges, lengths)
    c_m, _ = vrb.constraint_errors(r - h * v, v, edges, lengths)
    _, cdot = vrb.constraint_errors(r, v, edges, lengths)
    np.testing.assert_allclose(cdot, (c_p - c_m) / (2 * h), atol=1e-7)


# --------------------------------------------------------------------------- instantaneous
@pytest.mark.parametrize("n", [2, 3, 5, 8, 16, 33, 70])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_net_force_and_torque_are_zero(n, seed):
    r, v, m, edges, lengths, f = random_state(n, seed)
    fc = vrb.constraint_forces(r, v, m, edges, lengths, f, 1.0, 1.0)
    scale = np.sum(np.linalg.norm(fc, axis=1))
    assert scale > 0.0
    assert np.max(np.abs(fc.sum(axis=0))) <= 1e-9 * scale
    lever = np.max(np.linalg.norm(r, axis=1))
    assert np.max(np.abs(np.cross(r, fc).sum(axis=0))) <= 1e-9 * scale * lever


@pytest.mark.parametrize("n", [3, 4, 6, 8, 12])
@pytest.mark.parametrize("gamma", [0.0, 0.4])
def test_stabilised_acceleration_condition_holds(n, gamma):
    """J a + Jdot v = -2 alpha cdot - beta^2 c - gamma int c, a = M^-1 (f_applied + f_c)."""
    r, v, m, edges, lengths, f = random_state(n, seed=10 + n)
    alpha, beta = 0.8, 1.3
    integral = np.random.default_rng(n).normal(0.0, 0.5, len(edges))
    c, cdot = vrb.constraint_errors(r, v, edges, lengths)
    target = -2 * alpha * cdot - beta**2 * c - gamma * integral
    jac = vrb.rigidity_matrix(r, edges)
    a_mat = (jac / np.repeat(m, 3)) @ jac.T  # J M^-1 J^T
    eig = np.linalg.eigvalsh(a_mat)
    assert eig[0] > 1e-6 * eig[-1]  # non-flat: J M^-1 J^T invertible
    b_norm = np.linalg.norm(target - jac @ (f / m[:, None]).ravel() - jdot_v_reference(r, v, edges))
    scale = np.max(np.abs(target)) + np.max(np.abs(jac @ (f / m[:, None]).ravel()))
    for damping in (0.0, 1e-6):
        fc = vrb.constraint_forces(
            r, v, m, edges, lengths, f, alpha, beta, gamma, integral, damping=damping
        )
        a = (f + fc) / m[:, None]
        lhs = jac @ a.ravel() + jdot_v_reference(r, v, edges)
        # Exact solve: round-off (the reference Jdot v is a central difference, ~1e-9).
        # Damped: the residual is exactly -mu lambda, |.| <= mu |b| / (s_min + mu).
        mu = damping * np.trace(a_mat) / len(edges)
        bound = 1e-8 * scale + 1.01 * mu * b_norm / (eig[0] + mu)
        assert np.max(np.abs(lhs - target)) <= bound, damping


def test_constraint_acceleration_along_the_trajectory():
    """c(t) along r + v t + a t^2 / 2 has c'' = -2 alpha c' - beta^2 c at t = 0 (finite diff)."""
    r, v, m, edges, lengths, f = random_state(7, seed=5)
    alpha, beta = 1.0, 1.0
    fc = vrb.constraint_forces(r, v, m, edges, lengths, f, alpha, beta, damping=0.0)
    a = (f + fc) / m[:, None]
    h = 1e-4

    def c_at(t):
        return vrb.constraint_errors(r + v * t + 0.5 * a * t * t, v, edges, lengths)[0]

    cdd = (c_at(h) - 2 * c_at(0.0) + c_at(-h)) / h**2
    c, cdot = vrb.constraint_errors(r, v, edges, lengths)
    np.testing.assert_allclose(cdd, -2 * alpha * cdot - beta**2 * c, atol=1e-5)


@pytest.mark.parametrize("n", [20, 40, 100])
def test_dense_and_sparse_paths_agree(n):
    r, v, m, edges, lengths, f = random_state(n, seed=n)
    dense = vrb.constraint_forces(r, v, m, edges, lengths, f, 1.0, 1.0, method="dense")
    banded = vrb.constraint_forces(r, v, m, edges, lengths, f, 1.0, 1.0, method="sparse")
    scale = np.max(np.abs(dense))
    np.testing.assert_allclose(banded, dense, atol=1e-8 * scale)
    # Shuffled edge order: wide band -> the general sparse LU path.
    perm = np.random.default_rng(0).permutation(len(edges))
    lu = vrb.constraint_forces(r, v, m, edges[perm], lengths[perm], f, 1.0, 1.0, method="sparse")
    np.testing.assert_allclose(lu, dense, atol=1e-8 * scale)


def test_uniform_acceleration_field_never_reaches_the_constraint_force():
    """Gravity convention: adding m_i g to every vehicle (or leaving it out) changes nothing."""
    r, v, m, edges, lengths, f = random_state(10, seed=2)
    base = vrb.constraint_forces(r, v, m, edges, lengths, f, 1.0, 1.0)
    weight = m[:, None] * np.array([0.0, 0.0, -G])
    for applied in (f + weight, f - weight, f + weight + (-weight)):
        np.testing.assert_allclose(
            vrb.constraint_forces(r, v, m, edges, lengths, applied, 1.0, 1.0),
            base,
            atol=1e-9 * np.max(np.abs(base)),
        )
    # A non-uniform force does reach it.
    push = np.zeros_like(f)
    push[0] = [5.0, 0.0, 0.0]
    changed = vrb.constraint_forces(r, v, m, edges, lengths, f + push, 1.0, 1.0)
    assert np.max(np.abs(changed - base)) > 0.1


def test_rigid_motion_equivariance():
    r, v, m, edges, lengths, f = random_state(9, seed=4)
    base = vrb.constraint_forces(r, v, m, edges, lengths, f, 1.0, 1.0)
    q, _ = np.linalg.qr(np.random.default_rng(1).normal(size=(3, 3)))
    moved = vrb.constraint_forces(
        r @ q.T + [10.0, -3.0, 20.0], v @ q.T, m, edges, lengths, f @ q.T, 1.0, 1.0
    )
    np.testing.assert_allclose(moved, base @ q.T, atol=1e-9 * np.max(np.abs(base)))


@pytest.mark.parametrize("which", ["delta8", "random8", "random14"])
def test_flat_formation_least_squares(which):
    """J M^-1 J^T is singular (rank <= 2N-3): result finite and LS-optimal within range(J)."""
    if which == "delta8":
        rng = np.random.default_rng(0)
        slots = DELTA8
        n = 8
    else:
        n = int(which[6:])
        rng = np.random.default_rng(n)
        slots = spaced_points(n, rng, flat=True)
    edges = np.array(vrb.rigid_edges_for_slots(slots), dtype=np.intp)
    lengths = vrb.edge_lengths(slots, edges)
    r = slots + rng.normal(0.0, 0.3, (n, 3))
    r[:, 2] = 20.0  # exactly flat, at altitude
    v = rng.normal(0.0, 1.0, (n, 3))
    v[:, 2] = 0.0
    m = np.full(n, 1.023)
    f = rng.normal(0.0, 2.0, (n, 3))
    jac = vrb.rigidity_matrix(r, edges)
    assert np.linalg.matrix_rank(jac) <= 2 * n - 3 < len(edges)
    c, cdot = vrb.constraint_errors(r, v, edges, lengths)
    jdv = jdot_v_reference(r, v, edges)
    b = -jac @ (f / m[:, None]).ravel() - jdv - 2 * cdot - c
    ref = vrb.constraint_forces(r, v, m, edges, lengths, f, 1.0, 1.0, damping=0.0)
    for damping, tol in ((0.0, 1e-9), (1e-6, 1e-5)):
        fc = vrb.constraint_forces(r, v, m, edges, lengths, f, 1.0, 1.0, damping=damping)
        assert np.all(np.isfinite(fc))
        residual = jac @ (fc / m[:, None]).ravel() - b
        # Least squares: the residual is orthogonal to range(J), i.e. J^T residual = 0.
        assert np.max(np.abs(jac.T @ residual)) <= tol * np.max(np.abs(jac.T @ b)), damping
        # ... and it is the minimum-norm LS force.
        np.testing.assert_allclose(fc, ref, atol=1e-3 * np.max(np.abs(ref)))
    # The exact paper formula would need an inverse that does not exist: the residual is real.
    assert np.max(np.abs(residual)) > 1e-3


def test_degenerate_inputs():
    one = np.zeros((1, 3))
    assert vrb.constraint_forces(one, one, [1.0], [], [], one, 1.0, 1.0).shape == (1, 3)
    # Two coincident vehicles: that edge has no direction; forces stay finite.
    r = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [2.0, 0.0, 0.0]])
    zero = np.zeros((3, 3))
    fc = vrb.constraint_forces(
        r, zero, np.ones(3), vrb.rigid_edges(3), [1.0, 2.0, 2.0], zero, 1.0, 1.0
    )
    assert np.all(np.isfinite(fc))
    # Every vehicle at one point: no edge has a direction, f_c = 0 on both paths.
    for method in ("dense", "sparse"):
        fc = vrb.constraint_forces(
            zero,
            zero,
            np.ones(3),
            vrb.rigid_edges(3),
            [1.0, 2.0, 2.0],
            zero,
            1.0,
            1.0,
            method=method,
        )
        np.testing.assert_array_equal(fc, 0.0)
    for bad in ([(0, 0)], [(0, 3)], [(-1, 0)]):
        with pytest.raises(ValueError):
            vrb.constraint_forces(r, r, np.ones(3), bad, [1.0], r, 1.0, 1.0)
    with pytest.raises(ValueError):
        vrb.constraint_forces(r, r, np.ones(3), [(0, 1)], [1.0], r, 1.0, 1.0, damping=-1.0)
    with pytest.raises(ValueError):
        vrb.constraint_forces(r, r, np.ones(3), [(0, 1)], [1.0], r, 1.0, 1.0, method="magic")
    with pytest.raises(ValueError):
        vrb.constraint_forces(
            r, r, np.ones(3), [(0, 1)], [1.0], r, 1.0, 1.0, damping=0.0, method="sparse"
        )


# --------------------------------------------------------------------------- dynamics
def simulate(r, v, m, edges, lengths, extra_force, duration_s=15.0, dt_s=0.01, **kw):
    """Semi-implicit Euler under f_c (+ extra_force(r, v)); returns final r, v and peak |c|."""
    for _ in range(int(round(duration_s / dt_s))):
        f = extra_force(r, v)
        fc = vrb.constraint_forces(r, v, m, edges, lengths, f, 1.0, 1.0, **kw)
        v = v + dt_s * (f + fc) / m[:, None]
        r = r + dt_s * v
    return r, v


@pytest.mark.parametrize("n", list(range(4, 17)))
@pytest.mark.parametrize("kind", ["3d", "flat_target", "flat_in_plane"])
def test_constraint_forces_alone_form_up_from_perturbed_starts(n, kind):
    """Perturbations ~0.5 m (std per axis); alpha = beta = 1; max|c| < 1e-3 m after 15 s."""
    rng = np.random.default_rng(1000 + n)
    flat = kind != "3d"
    slots = spaced_points(n, rng, flat=flat)
    edges = np.array(vrb.rigid_edges(n), dtype=np.intp)
    lengths = vrb.edge_lengths(slots, edges)
    pert = rng.normal(0.0, 0.5, (n, 3))
    if kind == "flat_in_plane":
        pert[:, 2] = 0.0
    r0 = slots + pert
    m = np.full(n, 1.023)
    c0, _ = vrb.constraint_errors(r0, np.zeros((n, 3)), edges, lengths)
    assert np.max(np.abs(c0)) > 0.2  # a real perturbation

    def no_force(r, v):
        return np.zeros((n, 3))

    r, v = simulate(r0, np.zeros((n, 3)), m, edges, lengths, no_force)
    c, _ = vrb.constraint_errors(r, v, edges, lengths)
    assert np.all(np.isfinite(r))
    assert np.max(np.abs(c)) < 1e-3


def test_form_up_under_gravity_and_compensation():
    """Weight -m g plus compensation +m g (Algorithm 1's f_g): same convergence, no drift."""
    n = 8
    rng = np.random.default_rng(77)
    slots = spaced_points(n, rng, flat=False) + [0.0, 0.0, 20.0]
    edges = np.array(vrb.rigid_edges(n), dtype=np.intp)
    lengths = vrb.edge_lengths(slots, edges)
    m = rng.uniform(0.9, 1.2, n)

    def weight_and_compensation(r, v):
        return m[:, None] * np.array([0.0, 0.0, -G]) + m[:, None] * np.array([0.0, 0.0, G])

    r0 = slots + rng.normal(0.0, 0.5, (n, 3))
    r, v = simulate(r0, np.zeros((n, 3)), m, edges, lengths, weight_and_compensation)
    c, _ = vrb.constraint_errors(r, v, edges, lengths)
    assert np.max(np.abs(c)) < 1e-3
    # f_c has zero net force, so the centre of mass stays put (no gravity leak).
    com0 = (m[:, None] * r0).sum(0) / m.sum()
    com = (m[:, None] * r).sum(0) / m.sum()
    np.testing.assert_allclose(com, com0, atol=1e-9)


@pytest.mark.parametrize("seed", [0, 7, 19])
def test_delta8_forms_up_from_random_starts(seed):
    """The paper's scenario (III.B): 8 vehicles from random starts in a 16 x 16 x 4 m box.

    Slots allocated once (Algorithm 1), edges chosen for the slot geometry, slot tracking
    f_s = m (kp (r_d - r) - kd v) (kp = 0.5 1/s^2, kd = 1.2 1/s: configs/delta_formup.yaml) plus
    f_c. After 15 s: max|c| < 1e-3 m and every vehicle within 0.05 m of its slot.
    """
    rng = np.random.default_rng(seed)
    n = 8
    centre = np.array([0.0, 0.0, 20.0])
    r0 = centre + rng.uniform([-8.0, -8.0, -2.0], [8.0, 8.0, 2.0], (n, 3))
    m = np.full(n, 1.023)
    assignment = slot_mod.assign_slots_world(r0, DELTA8, slot_mod.centroid(r0), np.eye(3))
    mine = DELTA8[assignment]
    edges = np.array(vrb.rigid_edges_for_slots(mine), dtype=np.intp)
    lengths = vrb.edge_lengths(mine, edges)
    c0, _ = vrb.constraint_errors(r0, np.zeros((n, 3)), edges, lengths)
    assert np.max(np.abs(c0)) > 2.0

    def slot_tracking(r, v):
        return m[:, None] * (0.5 * (centre + mine - r) - 1.2 * v)

    r, v = simulate(r0, np.zeros((n, 3)), m, edges, lengths, slot_tracking)
    c, _ = vrb.constraint_errors(r, v, edges, lengths)
    assert np.max(np.abs(c)) < 1e-3
    assert vrb.formation_rms_error(r, edges, lengths) < 1e-3
    assert np.max(np.linalg.norm(r - (centre + mine), axis=1)) < 0.05


@pytest.mark.parametrize("seed", [1, 4])
def test_delta8_constraint_forces_alone_from_random_starts(seed):
    """Same random starts, no slot tracking: the shape (not the placement) is reached."""
    rng = np.random.default_rng(seed)
    n = 8
    r0 = rng.uniform([-8.0, -8.0, 18.0], [8.0, 8.0, 22.0], (n, 3))
    m = np.full(n, 1.023)
    assignment = slot_mod.assign_slots(r0 - r0.mean(axis=0), DELTA8)
    mine = DELTA8[assignment]
    edges = np.array(vrb.rigid_edges_for_slots(mine), dtype=np.intp)
    lengths = vrb.edge_lengths(mine, edges)
    r, v = simulate(r0, np.zeros((n, 3)), m, edges, lengths, lambda r, v: np.zeros((n, 3)))
    c, _ = vrb.constraint_errors(r, v, edges, lengths)
    assert np.max(np.abs(c)) < 1e-3

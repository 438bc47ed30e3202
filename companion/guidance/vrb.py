"""Virtual Rigid Body (VRB) formation: distance constraints and stabilised constraint forces.

Paper section II.B, eq. (fc_final), with its singular inverse replaced by damped least squares
and its rigidity claim checked per geometry (README, "What the paper gets wrong"). All vectors
are in the paper's z-up inertial frame (ENU), SI units (m, m/s, kg, N, s). Everything here is a
pure function of numpy arrays: no I/O, no clocks, no module state.

Notation (N vehicles, m edges):

* ``positions``  (N, 3) m, ``velocities`` (N, 3) m/s, ``masses`` (N,) kg.
* ``edges``      (m, 2) int vehicle-index pairs (i, j) (a list of tuples is accepted; pass an
  ``intp`` array in hot loops to skip the conversion).
* ``lengths``    (m,) m, the desired inter-vehicle distances d_k (see :func:`edge_lengths`).
* constraint ``c_k = |r_i - r_j| - d_k`` (m), ``cdot_k = u_k . (v_i - v_j)`` (m/s), with the unit
  vector ``u_k = (r_i - r_j) / |r_i - r_j|``.
* the rigidity Jacobian ``J = dc/dr`` is m x 3N; row k holds ``u_k`` in the columns of vehicle i
  and ``-u_k`` in those of vehicle j.

Constraint force (eq. fc_final, paper note 12 (docs/paper-notes.md))::

    f_c = J^T lambda,   [J M^-1 J^T] lambda = b,
    b   = -J M^-1 f_applied - Jdot rdot - 2 alpha cdot - beta^2 c - gamma int(c) dt

so that, whenever ``J M^-1 J^T`` is invertible, the closed loop obeys
``c'' + 2 alpha c' + beta^2 c + gamma int(c) dt = 0`` exactly, edge by edge.

Flat formations (paper note 10). If every vehicle lies in one plane, every ``u_k`` lies in that
plane, the rigidity matrix has rank <= 2N - 3 < 3N - 6 (N > 3) and ``J M^-1 J^T`` is singular:
the paper's inverse does not exist. Near-flat formations (a "flat" delta with centimetres of
altitude error) are the practical case: ``J M^-1 J^T`` is then invertible but its smallest
eigenvalue ``s`` goes like ``(dz / L)^2``, and the exact inverse turns any constraint demand that
needs out-of-plane motion into a force ~ ``|b| / sqrt(s)``. This module therefore solves in the
damped least-squares sense: ``(J M^-1 J^T + mu I) lambda = b`` with
``mu = damping * trace(J M^-1 J^T) / m``.

* ``f_c`` is unique (the part of lambda in the null space of ``J^T`` does not reach ``f_c``) and
  tends to the minimum-norm least-squares force ``J^T [J M^-1 J^T]^+ b`` as ``mu -> 0``.
* least-squares optimality holds to ``damping``: ``J^T (J M^-1 f_c - b) = -mu f_c``, i.e. the
  stabilised acceleration condition holds *within the range of J*; for a well-conditioned non-flat
  formation it holds outright, to a relative ~``mu / s``.
* a force is capped at ~``|b| / (2 sqrt(mu))`` per mode; a mode with ``s << mu`` (out-of-plane
  stiffness of a near-flat formation, the floppiest bending modes of long chains) is simply not
  driven by f_c; the slot-tracking force f_s has to hold it (it does in the form-up tests).
* default ``damping = 1e-6``. Measured (semi-implicit Euler, dt = 0.01 s, alpha = beta = 1): with
  1e-9 four of twenty random-start form-ups of the flat delta blow up on transits through
  near-singular configurations (f_c > 1e6 N); with 1e-6 all twenty converge (max|c| < 1e-4 m in
  15 s) and random 3-D / flat formations N = 4..16 converge from 0.5 m perturbations.
* ``damping = 0`` selects the exact dense pseudo-inverse (``lstsq``, relative cut-off 1e-10):
  the paper's formula where it exists, slow for large N; tests use it as the reference.

Applied forces and gravity. ``applied_forces`` is every force acting on the vehicles except the
constraint force, i.e. the paper's ``f_ext + f_u``:

* ``f_ext`` = gravity ``-m g e_z`` plus any modelled aerodynamic force,
* ``f_u = f_h + f_s + f_g`` with the gravity compensation ``f_g = +m g e_z`` (Algorithm 1).

For a formation whose weight is fully compensated the two gravity terms cancel, and the caller may
pass ``f_h + f_s`` (+ modelled aerodynamic forces) - exactly Algorithm 1's ``f_e = f_u - f_g``.
Including gravity on both sides, on neither side, or (inconsistently) only one of them gives the
*same* ``f_c``: any mass-proportional force field ``m_i a0`` accelerates every vehicle alike,
``J M^-1 (m a0) = 0``, so it never reaches the constraint force. What matters is that every
non-uniform force (f_h, f_s, modelled drag) is included.

Integral term. ``integral`` is the running integral of ``c`` (m s); callers update it once per
tick after computing the errors: ``integral += c * dt_s`` (see :func:`constraint_errors`).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import numpy as np
import scipy.linalg
import scipy.sparse
import scipy.sparse.linalg
from numpy.typing import ArrayLike, NDArray

from companion.guidance.kernels import dense_constraint_forces

FloatArray = NDArray[np.float64]
IntArray = NDArray[np.intp]

#: Edges shorter than this (m) are treated as degenerate: no direction, no force from them.
MIN_EDGE_LENGTH_M = 1e-9

#: Formations with at most this many vehicles use the dense solve under ``method="auto"``.
DENSE_MAX_VEHICLES = 32

#: Relative singular-value cut-off of the exact pseudo-inverse (``damping = 0``).
PINV_RCOND = 1e-10

#: Band (half-)width up to which the sparse path uses a banded Cholesky instead of sparse LU.
BANDED_MAX_HALF_WIDTH = 64

_EdgesLike = Sequence[tuple[int, int]] | ArrayLike


def rigid_edges(n: int) -> list[tuple[int, int]]:
    """Edges of a generically rigid 3-D framework on ``n`` vehicles (paper note 9).

    Vehicle ``i`` is connected to ``i+1``, ``i+2`` and ``i+3`` (0-based pairs ``(i, j)``, ``i < j``,
    sorted). Each vehicle from the fourth on is attached to three earlier ones (a 3-D Henneberg
    vertex addition), so the framework is generically (infinitesimally) rigid in 3-D.

    Counts: ``n <= 1`` -> no edge; ``n = 2`` -> one edge; ``n >= 3`` -> ``3n - 6`` edges
    (``n = 3`` is the triangle, ``n = 8`` the paper's 18 pairs).

    *Generically* rigid only: for a concrete formation in which ``v-3, v-2, v-1`` are collinear
    (e.g. a row of three slots) vehicle ``v`` can swing about that line with every distance exact.
    For actual slot positions use :func:`rigid_edges_for_slots`.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    return [(i, j) for i in range(n) for j in range(i + 1, min(i + 4, n))]


def _tri_quality(s: FloatArray, dist: FloatArray, a: IntArray, b: IntArray, c: IntArray):
    """Quality of the triangles ``(a, b, c)`` of slots ``s``: ``4 sqrt(3) area / sum(side^2)``
    (1 equilateral, 0 collinear); ``dist`` the slots' distance matrix."""
    area2 = np.linalg.norm(np.cross(s[b] - s[a], s[c] - s[a]), axis=-1)
    sides = dist[a, b] ** 2 + dist[b, c] ** 2 + dist[a, c] ** 2
    return 2.0 * np.sqrt(3.0) * area2 / sides


def _attach(
    s: FloatArray,
    dist: FloatArray,
    v: int,
    placed: IntArray,
    need_tet: bool,
    candidates: int,
    min_triangle_quality: float,
    min_tetrahedron_quality: float,
) -> tuple[int, ...] | None:
    """The placed slots that slot ``v`` is attached to in :func:`rigid_edges_for_slots` (one,
    two, or a well-shaped triple among its nearest), or None if no triple qualifies."""
    if placed.size == 1:
        return (int(placed[0]),)
    if placed.size == 2:
        q = _tri_quality(s, dist, placed[:1], placed[1:], np.array([v]))[0]
        return (int(placed[0]), int(placed[1])) if q >= min_triangle_quality else None
    near = placed[np.argsort(dist[v, placed], kind="stable")]
    for pool in (near[:candidates], near[: 4 * candidates]):
        k = pool.size
        a, b, c = pool[np.array(list(itertools.combinations(range(k), 3))).T]
        tri = np.stack([a, b, c], axis=1)
        units = (s[tri] - s[v]) / dist[v, tri][..., None]
        tet = np.abs(np.linalg.det(units))
        quality = _tri_quality(s, dist, a, b, c)
        ok = quality >= min_triangle_quality
        if need_tet:
            ok &= tet >= min_tetrahedron_quality
        if np.any(ok):
            score = quality * (0.25 + tet) / dist[v, tri].mean(axis=1)
            best = int(np.argmax(np.where(ok, score, -np.inf)))
            return int(a[best]), int(b[best]), int(c[best])
    return None


def _next_attachment(s, dist, order, placed, tets, candidates, min_tri, min_tet):
    """The first free slot in ``order`` that attaches to the placed ones, with its attachment:
    with a well-shaped tetrahedron if any can (``tets`` ``(True, False)``), else without one;
    None if none attaches."""
    for need_tet in tets:
        for v in order:
            got = _attach(s, dist, int(v), placed, need_tet, candidates, min_tri, min_tet)
            if got is not None:
                return int(v), got
    return None


def rigid_edges_for_slots(
    slots: ArrayLike,
    candidates: int = 8,
    min_triangle_quality: float = 0.05,
    min_tetrahedron_quality: float = 0.05,
) -> list[tuple[int, int]]:
    """A 3N-6 edge set that is rigid *for this slot geometry* (not only generically).

    :func:`rigid_edges` attaches vehicle ``v`` to ``v-1, v-2, v-3`` whatever their positions. If
    those three slots are collinear the framework has a finite mechanism: ``v`` can swing on a
    circle about their line while every constrained distance stays exact (the repo's flat
    ``delta8``, slots 3, 4, 5 on one row, lets the two wing tips fold up about that row); if the
    four are coplanar in a 3-D formation (a cube's face) it is infinitesimally flexible. This
    builds a Henneberg sequence on the actual geometry instead:

    * order: start at the slot nearest the centroid, then add slots nearest to the placed set
      first (ties: lowest index);
    * the 2nd slot is attached to the 1st, the 3rd to both (the three must be non-collinear);
    * every later slot is attached to a triple among its ``candidates`` nearest placed slots
      (then ``4 * candidates``) whose triangle has quality ``>= min_triangle_quality``
      (``4 sqrt(3) area / sum(side^2)``: 1 equilateral, 0 collinear) and - unless the whole
      formation is flat - whose tetrahedron with the new slot has quality
      ``|det(unit vectors)| >= min_tetrahedron_quality`` (1 orthogonal, 0 coplanar); among
      those, a well-shaped one with short edges.

    A slot attached to three non-collinear points is fixed up to a mirror image, so no continuous
    flex exists; for a non-flat formation every step is a non-degenerate 3-D Henneberg step, so
    the framework is infinitesimally rigid (rank 3N-6). A flat formation stays first-order
    flexible out of plane (paper note 10): that is geometry, not graph.

    Set-up code (runs once per formation), not the hot path. Deterministic: the same slots in the
    same order give the same edges on every machine. For the edges between *vehicles*, pass the
    vehicles' assigned slots: ``rigid_edges_for_slots(slots[assignment])``.

    Args:
        slots: (N, 3) slot positions, m (any frame).
        candidates: how many nearest placed slots to consider as attachments first.
        min_triangle_quality: lowest acceptable quality of an attachment triangle.
        min_tetrahedron_quality: lowest acceptable tetrahedron quality (non-flat formations).

    Returns:
        sorted (i, j), i < j pairs of slot indices; 3N-6 of them for N >= 3.

    Raises:
        ValueError: if slots coincide or are (nearly) collinear, or no well-shaped attachment
            exists for some slot.
    """
    s = np.asarray(slots, dtype=float)
    n = s.shape[0]
    if n <= 2:
        return rigid_edges(n)
    diff = s[:, None, :] - s[None, :, :]
    dist = np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))
    if np.min(dist[np.triu_indices(n, 1)]) <= MIN_EDGE_LENGTH_M:
        raise ValueError("coincident slots: no rigid formation")
    sv = np.linalg.svd(s - s.mean(axis=0), compute_uv=False)
    flat = sv[-1] <= 1e-6 * sv[0]

    placed = [int(np.argmin(np.sum((s - s.mean(axis=0)) ** 2, axis=1)))]
    free = np.ones(n, dtype=bool)
    free[placed[0]] = False
    edges: list[tuple[int, int]] = []
    while len(placed) < n:
        p = np.asarray(placed)
        cand = np.flatnonzero(free)
        order = cand[np.argsort(np.min(dist[np.ix_(cand, p)], axis=1), kind="stable")]
        tets = (True, False) if (not flat and len(placed) >= 3) else (False,)
        chosen = _next_attachment(s, dist, order, p, tets, candidates, min_triangle_quality,
                                  min_tetrahedron_quality)  # fmt: skip
        if chosen is None:
            raise ValueError("slots are (nearly) collinear: no rigid formation")
        v, att = chosen
        edges.extend((min(v, a), max(v, a)) for a in att)
        placed.append(v)
        free[v] = False
    return sorted(edges)


def as_edge_array(edges: _EdgesLike) -> IntArray:
    """``edges`` as a C-contiguous (m, 2) ``intp`` array (a no-op for such an array)."""
    arr = np.asarray(edges, dtype=np.intp)
    if arr.size == 0:
        return np.zeros((0, 2), dtype=np.intp)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"edges must have shape (m, 2), got {arr.shape}")
    return np.ascontiguousarray(arr)


def edge_lengths(positions: ArrayLike, edges: _EdgesLike) -> FloatArray:
    """Distances (m) ``|r_i - r_j|`` along each edge, shape (m,).

    With ``positions`` = the vehicles' assigned slot positions (any frame: distances are invariant)
    this gives the desired lengths ``d_k`` for :func:`constraint_forces`.
    """
    r = np.asarray(positions, dtype=float)
    e = as_edge_array(edges)
    d = r[e[:, 0]] - r[e[:, 1]]
    return np.sqrt(np.einsum("ij,ij->i", d, d))


def _edge_geometry(
    r: FloatArray, v: FloatArray, e: IntArray
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray]:
    """Per edge: unit vector u (m,3), length (m,), relative velocity v_ij (m,3), ok mask (m,)."""
    rij = r[e[:, 0]] - r[e[:, 1]]
    vij = v[e[:, 0]] - v[e[:, 1]]
    dist = np.sqrt(np.einsum("ij,ij->i", rij, rij))
    ok = dist > MIN_EDGE_LENGTH_M
    inv = np.divide(1.0, dist, out=np.zeros_like(dist), where=ok)
    u = rij * inv[:, None]
    return u, dist, vij, inv


def constraint_errors(
    positions: ArrayLike, velocities: ArrayLike, edges: _EdgesLike, lengths: ArrayLike
) -> tuple[FloatArray, FloatArray]:
    """Constraint errors ``c`` (m) and rates ``cdot = J rdot`` (m/s), each shape (m,).

    ``c_k = |r_i - r_j| - d_k``; ``cdot_k = u_k . (v_i - v_j)`` (0 for a degenerate, zero-length
    edge). For the PID-like Baumgarte term keep ``integral += c * dt_s`` (m s) per tick.
    """
    r = np.asarray(positions, dtype=float)
    v = np.asarray(velocities, dtype=float)
    e = as_edge_array(edges)
    u, dist, vij, _ = _edge_geometry(r, v, e)
    c = dist - np.asarray(lengths, dtype=float)
    cdot = np.einsum("ij,ij->i", u, vij)
    return c, cdot


def formation_rms_error(positions: ArrayLike, edges: _EdgesLike, lengths: ArrayLike) -> float:
    """RMS (m) of the distance errors ``c_k`` over the given edges (0.0 when there are none)."""
    e = as_edge_array(edges)
    if e.shape[0] == 0:
        return 0.0
    c = edge_lengths(positions, e) - np.asarray(lengths, dtype=float)
    return float(np.sqrt(np.mean(c * c)))


def rigidity_matrix(
    positions: ArrayLike, edges: _EdgesLike, sparse: bool = False
) -> FloatArray | scipy.sparse.csr_array:
    """The m x 3N rigidity Jacobian ``J = dc/dr`` (dimensionless), dense or CSR.

    Row k holds ``u_k`` in columns ``3i:3i+3`` and ``-u_k`` in ``3j:3j+3`` (a zero row for a
    degenerate edge). Generic rank: ``3N - 6`` for a rigid framework of N >= 3 vehicles in 3-D;
    ``<= 2N - 3`` for a flat one.
    """
    r = np.asarray(positions, dtype=float)
    e = as_edge_array(edges)
    n, m = r.shape[0], e.shape[0]
    u, _, _, _ = _edge_geometry(r, np.zeros_like(r), e)
    if sparse:
        return _sparse_jacobian(u, e, n)
    jac = np.zeros((m, n, 3))
    rows = np.arange(m)
    jac[rows, e[:, 0]] = u
    jac[rows, e[:, 1]] -= u
    return jac.reshape(m, 3 * n)


def _sparse_jacobian(u: FloatArray, e: IntArray, n: int) -> scipy.sparse.csr_array:
    m = e.shape[0]
    cols = (3 * e[:, :, None] + np.arange(3)).reshape(m, 6)
    data = np.concatenate([u, -u], axis=1)
    indptr = np.arange(0, 6 * m + 1, 6)
    return scipy.sparse.csr_array((data.ravel(), cols.ravel(), indptr), shape=(m, 3 * n))


def constraint_forces(
    positions: ArrayLike,
    velocities: ArrayLike,
    masses: ArrayLike,
    edges: _EdgesLike,
    lengths: ArrayLike,
    applied_forces: ArrayLike,
    alpha: float,
    beta: float,
    gamma: float = 0.0,
    integral: ArrayLike | None = None,
    damping: float = 1e-6,
    method: str = "auto",
    edge_weights: ArrayLike | None = None,
    compiled: bool = True,
) -> FloatArray:
    """Baumgarte-stabilised VRB constraint forces ``f_c`` (N), shape (N, 3) - eq. (fc_final).

    Args:
        positions: (N, 3) vehicle positions r_i, m (inertial, z-up).
        velocities: (N, 3) vehicle velocities v_i, m/s.
        masses: (N,) vehicle masses m_i, kg (> 0).
        edges: (m, 2) vehicle-index pairs of the distance constraints (e.g. :func:`rigid_edges`).
        lengths: (m,) desired distances d_k, m.
        applied_forces: (N, 3) every force on the vehicles except f_c, N: the paper's
            ``f_ext + f_u`` (gravity may be included on both sides or left out; see module doc).
        alpha: Baumgarte rate gain, 1/s (the ``2 alpha cdot`` term; paper Table 3: 1).
        beta: Baumgarte position gain, 1/s (the ``beta^2 c`` term; paper Table 3: 1).
        gamma: Baumgarte integral gain, 1/s^3 (``gamma int c dt``; paper Table 3: 0).
        integral: (m,) running ``int c dt``, m s, or None (treated as zero).
        damping: relative Tikhonov damping of ``J M^-1 J^T`` (dimensionless, >= 0); 0 selects
            the exact (slow, dense) pseudo-inverse.
        edge_weights: (m,) optional weights in [0, 1] that soften individual constraints: edge k
            gets the extra diagonal term ``mean_diag * (1 - w_k) / w_k`` (capped at 1e9 times the
            mean diagonal), so ``w_k = 1`` enforces it as usual, ``w_k = 0.5`` about half, and
            ``w_k -> 0`` releases it (its multiplier, hence its force, goes to zero). Continuous
            in ``w``: the guidance law hands an avoiding vehicle's edges over smoothly.
        method: ``"auto"`` (dense for N <= DENSE_MAX_VEHICLES, sparse/banded above),
            ``"dense"`` or ``"sparse"``. Both give the same result to round-off.
        compiled: the dense damped solve runs in the compiled kernel
            (:func:`kernels.dense_constraint_forces`, the same arithmetic); False forces numpy.

    Returns:
        (N, 3) constraint forces, N. They sum to zero and exert zero net torque about any point
        (each edge contributes an equal and opposite pair along the edge).
    """
    r = np.asarray(positions, dtype=float)
    v = np.asarray(velocities, dtype=float)
    f = np.asarray(applied_forces, dtype=float)
    w = 1.0 / np.asarray(masses, dtype=float)
    d = np.asarray(lengths, dtype=float)
    e = as_edge_array(edges)
    n, m = r.shape[0], e.shape[0]
    if damping < 0.0:
        raise ValueError(f"damping must be >= 0, got {damping}")
    if method == "auto":
        method = "dense" if (n <= DENSE_MAX_VEHICLES or damping == 0.0) else "sparse"
    if method not in ("dense", "sparse"):
        raise ValueError(f"unknown method {method!r}")
    if method == "sparse" and damping == 0.0:
        raise ValueError("method='sparse' needs damping > 0 (damping=0 is dense-only)")
    if m == 0:
        return np.zeros((n, 3))
    _check_edges(e, n)
    if method == "dense" and damping > 0.0 and compiled:
        fc = _dense_compiled(r, v, f, w, e, d, alpha, beta, gamma, integral, damping, edge_weights)
        return fc[0]
    return _constraint_forces_numpy(
        r, v, f, w, e, d, alpha, beta, gamma, integral, damping, method, edge_weights
    )


def _constraint_forces_numpy(r, v, f, w, e, d, alpha, beta, gamma, integral, damping, method,
                             edge_weights) -> FloatArray:  # fmt: skip
    """:func:`constraint_forces` in numpy, dense (with the signed incidence matrix) or sparse;
    the reference of :func:`kernels.dense_constraint_forces` in the dense damped case."""
    n, m = r.shape[0], e.shape[0]
    rows = np.arange(m)
    if method == "dense":
        # Signed incidence matrix B (m x N): edge differences and J^T products are matmuls.
        inc = np.zeros((m, n))
        inc[rows, e[:, 0]] = 1.0
        inc[rows, e[:, 1]] = -1.0
        rij, vij, aij = inc @ r, inc @ v, inc @ (f * w[:, None])
    else:
        i, j = e[:, 0], e[:, 1]
        a0 = f * w[:, None]
        rij, vij, aij = r[i] - r[j], v[i] - v[j], a0[i] - a0[j]
    u, b = _baumgarte_rhs(rij, vij, aij, d, alpha, beta, gamma, integral)
    soft = None if edge_weights is None else _softness(edge_weights, m)
    if method == "dense":
        # J M^-1 J^T = (B M^-1 B^T) o (U U^T)  (Hadamard product; U = the unit vectors, m x 3).
        a = ((inc * w) @ inc.T) * (u @ u.T)
        trace = float(np.trace(a))
        if soft is not None:
            a[rows, rows] += soft * (trace / m if trace > 0.0 else 1.0)
        if damping == 0.0:
            lam = np.linalg.lstsq(a, b, rcond=PINV_RCOND)[0]
        else:
            a[rows, rows] += _damping_mu(damping, trace, m)
            lam = np.linalg.solve(a, b)
        return inc.T @ (lam[:, None] * u)
    lam = _solve_sparse(u, e, n, w, b, damping, soft)
    # f_c = J^T lambda: +lambda u at vehicle i, -lambda u at vehicle j.
    lu = lam[:, None] * u
    idx = (3 * e.T[:, :, None] + np.arange(3)).ravel()
    fc = np.bincount(idx, weights=np.concatenate([lu, -lu]).ravel(), minlength=3 * n)
    return fc.reshape(n, 3)


def _baumgarte_rhs(rij, vij, aij, d, alpha, beta, gamma, integral) -> tuple[FloatArray, FloatArray]:
    """The unit edge vectors ``u`` (m, 3) and the right-hand side
    ``b = -J M^-1 f - Jdot rdot - 2 alpha cdot - beta^2 c - gamma int c`` (m,), with the closed
    form ``Jdot rdot_k = (|v_ij|^2 - (u_k . v_ij)^2) / |r_ij|`` of a distance constraint."""
    m = rij.shape[0]
    dist = np.sqrt(np.einsum("ij,ij->i", rij, rij))
    inv_dist = np.divide(1.0, dist, out=np.zeros(m), where=dist > MIN_EDGE_LENGTH_M)
    u = rij * inv_dist[:, None]
    u_v = np.einsum("ij,ij->i", u, vij)
    b = (
        -np.einsum("ij,ij->i", u, aij)
        - (np.einsum("ij,ij->i", vij, vij) - u_v * u_v) * inv_dist
        - 2.0 * alpha * u_v
        - beta * beta * (dist - d)
    )
    if gamma != 0.0 and integral is not None:
        b -= gamma * np.asarray(integral, dtype=float)
    return u, b


def constraint_forces_with_errors(
    positions: ArrayLike,
    velocities: ArrayLike,
    masses: ArrayLike,
    edges: _EdgesLike,
    lengths: ArrayLike,
    applied_forces: ArrayLike,
    alpha: float,
    beta: float,
    gamma: float = 0.0,
    integral: ArrayLike | None = None,
    damping: float = 1e-6,
    edge_weights: ArrayLike | None = None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """``(f_c, c, c_dot)``: :func:`constraint_forces` and :func:`constraint_errors` of one
    state, in one compiled pass when the dense damped solve applies (N <= DENSE_MAX_VEHICLES)."""
    r = np.asarray(positions, dtype=float)
    e = as_edge_array(edges)
    n, m = r.shape[0], e.shape[0]
    if n <= DENSE_MAX_VEHICLES and damping > 0.0 and m > 0:
        _check_edges(e, n)
        return _dense_compiled(
            r,
            np.asarray(velocities, dtype=float),
            np.asarray(applied_forces, dtype=float),
            1.0 / np.asarray(masses, dtype=float),
            e,
            np.asarray(lengths, dtype=float),
            alpha,
            beta,
            gamma,
            integral,
            damping,
            edge_weights,
        )
    fc = constraint_forces(
        r,
        velocities,
        masses,
        e,
        lengths,
        applied_forces,
        alpha,
        beta,
        gamma,
        integral,
        damping=damping,
        edge_weights=edge_weights,
    )
    c, c_dot = constraint_errors(r, velocities, e, lengths)
    return fc, c, c_dot


def _check_edges(e: IntArray, n: int) -> None:
    if np.any(e[:, 0] == e[:, 1]) or e.min() < 0 or e.max() >= n:
        raise ValueError("edges must join two distinct vehicles with indices in [0, N)")


def _dense_compiled(
    r: FloatArray,
    v: FloatArray,
    f: FloatArray,
    w: FloatArray,
    e: IntArray,
    d: FloatArray,
    alpha: float,
    beta: float,
    gamma: float,
    integral: ArrayLike | None,
    damping: float,
    edge_weights: ArrayLike | None,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The dense damped solve by the compiled kernel: ``(f_c, c, c_dot)``."""
    m = e.shape[0]
    empty = np.zeros(0)
    soft = empty if edge_weights is None else _softness(edge_weights, m)
    integ = empty if integral is None else np.ascontiguousarray(integral, dtype=float).reshape(m)
    return dense_constraint_forces(
        np.ascontiguousarray(r),
        np.ascontiguousarray(v),
        np.ascontiguousarray(f),
        np.ascontiguousarray(w),
        np.ascontiguousarray(e, dtype=np.intp),
        np.ascontiguousarray(d),
        float(alpha),
        float(beta),
        float(gamma),
        integ,
        float(damping),
        soft,
    )


def _softness(edge_weights: ArrayLike, m: int) -> FloatArray:
    """Extra relative diagonal ``(1 - w) / w`` per edge for weights ``w`` in [0, 1]."""
    wk = np.asarray(edge_weights, dtype=float).reshape(m)
    if not np.all((wk >= 0.0) & (wk <= 1.0)):
        raise ValueError("edge_weights must lie in [0, 1]")
    return np.minimum((1.0 - wk) / np.maximum(wk, 1e-9), 1e9)


def _damping_mu(damping: float, trace: float, m: int) -> float:
    """Tikhonov term mu (1/kg): ``damping`` times the mean diagonal of J M^-1 J^T (1/kg if that
    is zero, i.e. every edge is degenerate and f_c is zero anyway)."""
    return damping * (trace / m if trace > 0.0 else 1.0)


def _edge_pairs(e: IntArray, n: int) -> tuple[IntArray, IntArray, FloatArray, IntArray]:
    """All (k, l), k <= l, of edges sharing a vehicle: the sparsity of J M^-1 J^T.

    Returns k, l, the sign product s_k s_l of the two edge ends at the shared vehicle, and that
    vehicle. ``(J M^-1 J^T)_kl = sum over those entries of s w_v (u_k . u_l)``; the diagonal
    appears once per edge end (twice). Vectorised: group edge ends by vehicle and expand every
    group into all its ordered pairs.
    """
    m = e.shape[0]
    ends_v = e.T.ravel()
    ends_k = np.tile(np.arange(m), 2)
    ends_s = np.repeat([1.0, -1.0], m)
    order = np.argsort(ends_v, kind="stable")
    sv, sk, ss = ends_v[order], ends_k[order], ends_s[order]
    counts = np.bincount(sv, minlength=n)
    starts = np.cumsum(counts) - counts
    deg = counts[sv]
    p = np.repeat(np.arange(2 * m), deg)
    q = np.repeat(starts[sv] - (np.cumsum(deg) - deg), deg) + np.arange(p.size)
    k, l = sk[p], sk[q]
    keep = k <= l
    return k[keep], l[keep], (ss[p] * ss[q])[keep], sv[p][keep]


def _solve_sparse(
    u: FloatArray,
    e: IntArray,
    n: int,
    w: FloatArray,
    b: FloatArray,
    damping: float,
    soft: FloatArray | None = None,
) -> FloatArray:
    """Solve (J M^-1 J^T + mu I) lambda = b exploiting sparsity (banded Cholesky or sparse LU)."""
    m = e.shape[0]
    k, l, sign, vert = _edge_pairs(e, n)
    vals = sign * w[vert] * np.einsum("ij,ij->i", u[k], u[l])
    half_width = int(np.max(l - k))
    diag = k == l
    mu = _damping_mu(damping, vals[diag].sum(), m)
    if soft is not None:
        mean_diag = vals[diag].sum() / m if vals[diag].sum() > 0.0 else 1.0
        mu = mu + soft * mean_diag
    if half_width <= BANDED_MAX_HALF_WIDTH:
        # LAPACK upper banded storage: ab[hw + k - l, l] = A[k, l]  (k <= l).
        hw = half_width
        ab = np.bincount((hw + k - l) * m + l, weights=vals, minlength=(hw + 1) * m)
        ab = ab.reshape(hw + 1, m)
        ab[hw] += mu
        return scipy.linalg.solveh_banded(ab, b, check_finite=False)
    off = ~diag
    rr = np.concatenate([k, l[off], np.arange(m)])
    cc = np.concatenate([l, k[off], np.arange(m)])
    vv = np.concatenate([vals, vals[off], np.broadcast_to(mu, (m,))])
    a = scipy.sparse.csc_array((vv, (rr, cc)), shape=(m, m))
    return scipy.sparse.linalg.spsolve(a, b)

"""Optimal slot allocation for VRB formations (paper eq. total_min_slot_allocation; paper
note 11 in ``docs/paper-notes.md``).

Every vehicle ``i`` is given a slot ``pi(i)`` so that the total Euclidean distance
``sum_i |p_i - S_pi(i)|`` is minimal. That is a linear assignment problem; it is solved exactly by
``scipy.optimize.linear_sum_assignment`` (O(N^3)) instead of enumerating N! permutations.

What the caller passes. The paper compares ``r_i,cm`` - each vehicle's position relative to the
formation centre of mass - with the slots ``S`` of the formation's local frame (x forward, y left,
z up). Distances are invariant under a common rotation, so two equivalent inputs exist:

* :func:`assign_slots` on any two point sets in one common frame, e.g. ``r_i - r_cm`` rotated into
  the local frame (``T_L^I.T @ (r_i - r_cm)``) against the local slots, or both in the inertial
  frame;
* :func:`assign_slots_world`: absolute inertial positions, the formation centre ``r_f`` and the
  rotation ``T_L^I`` (local -> inertial); slots are placed at ``r_f + T_L^I s`` and compared with
  the positions. Algorithm 1 line 2 compares absolute ``r_i`` with slots (the text, with
  ``r_i,cm``); pass the formation reference centre as ``r_f`` for the former, the vehicles'
  centroid (:func:`centroid`) for the latter.

Determinism. Every companion computes the assignment independently, without negotiation, so the
result must be a pure function of the inputs' bits:

* the cost matrix is built from elementwise IEEE operations only (no reductions whose order could
  depend on the SIMD path), so it is bit-identical on every IEEE-754 machine;
* ``linear_sum_assignment`` is a deterministic shortest-augmenting-path algorithm that only adds,
  subtracts and compares, so equal inputs give equal outputs (pin the scipy version: how it breaks
  ties between equal-cost optima is its implementation's choice);
* exact ties from *identical rows* (vehicles at bit-identical positions) or *identical columns*
  (duplicate slots) are canonicalised here, independently of scipy: within each group of
  interchangeable vehicles, the group's slots go in ascending slot order to the vehicles in
  ascending index order. All vehicles at one point therefore get ``result[i] = i`` (square case).

Callers must feed every companion the same snapshot: the same vehicles in the same order (e.g. by
MAVLink system id) with the same positions (one shared, time-stamped telemetry set), and latch the
result (Algorithm 1 allocates once, "if pi* is empty"). Two companions whose position estimates
differ by a few millimetres can disagree when two allocations are within that margin of each other.

Drop-outs: with K >= N slots and N vehicles (a peer has left) the assignment is rectangular; each
vehicle still gets a distinct slot and ``K - N`` slots stay empty.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.optimize import linear_sum_assignment

IntArray = NDArray[np.intp]
FloatArray = NDArray[np.float64]


def distance_matrix(points_a: ArrayLike, points_b: ArrayLike) -> FloatArray:
    """Euclidean distances (m) ``|a_i - b_k|``, shape (N, K), bit-reproducible across machines."""
    a = np.asarray(points_a, dtype=float)
    b = np.asarray(points_b, dtype=float)
    dx = a[:, None, 0] - b[None, :, 0]
    dy = a[:, None, 1] - b[None, :, 1]
    dz = a[:, None, 2] - b[None, :, 2]
    return np.sqrt(dx * dx + dy * dy + dz * dz)


def assign_slots(positions: ArrayLike, slots: ArrayLike, squared: bool = False) -> IntArray:
    """Exact minimum-total-distance slot allocation (eq. total_min_slot_allocation).

    Args:
        positions: (N, 3) vehicle positions, m, in the same frame as ``slots``.
        slots: (K, 3) slot positions, m, K >= N.
        squared: minimise the total *squared* distance instead (the re-allocation in the air:
            vehicles flying straight from the old slots to the new ones at speeds that bring
            them there together never cross each other's paths, Turpin et al.'s CAPT; a
            chain of short moves along the formation's edge wins over one move across it).

    Returns:
        (N,) ``intp``: vehicle ``i`` takes slot ``result[i]``; all distinct, in ``[0, K)``.
        Deterministic, with canonical tie-breaking among identical vehicles / identical slots
        (see module docstring).

    Raises:
        ValueError: on wrong shapes, non-finite values, or more vehicles than slots.
    """
    p = np.asarray(positions, dtype=float)
    s = np.asarray(slots, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3 or s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"positions and slots must be (N, 3) and (K, 3), got {p.shape}, {s.shape}")
    n, k = p.shape[0], s.shape[0]
    if n > k:
        raise ValueError(f"{n} vehicles but only {k} slots")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(s))):
        raise ValueError("positions and slots must be finite")
    if n == 0:
        return np.zeros(0, dtype=np.intp)
    cost = distance_matrix(p, s)
    rows, cols = linear_sum_assignment(cost * cost if squared else cost)
    result = np.empty(n, dtype=np.intp)
    result[rows] = cols
    _canonicalise(p, result)
    _canonicalise_slots(s, result)
    return result


def _groups(points: FloatArray) -> tuple[IntArray, IntArray]:
    """Group ids of bit-identical rows (0 and -0 alike) and the row order sorted by group."""
    keyed = points + 0.0  # fold -0.0 into +0.0
    _, group = np.unique(keyed, axis=0, return_inverse=True)
    group = group.ravel()
    return group, np.lexsort((np.arange(points.shape[0]), group))


def _canonicalise(p: FloatArray, result: IntArray) -> None:
    """Within each group of identical vehicles: ascending slots to ascending vehicle indices."""
    group, order = _groups(p)
    if np.unique(group).size == p.shape[0]:
        return
    # order lists vehicles grouped, each group in ascending vehicle index; sort each group's slots.
    g = group[order]
    slots_sorted = result[order][np.lexsort((result[order], g))]
    result[order] = slots_sorted


def _canonicalise_slots(s: FloatArray, result: IntArray) -> None:
    """Within each group of identical slots used: ascending slot index to ascending vehicle."""
    group, _ = _groups(s)
    if np.unique(group).size == s.shape[0]:
        return
    g_of_vehicle = group[result]
    order = np.lexsort((np.arange(result.size), g_of_vehicle))  # vehicles grouped by slot group
    g = g_of_vehicle[order]
    result[order] = result[order][np.lexsort((result[order], g))]


def centroid(positions: ArrayLike, masses: ArrayLike | None = None) -> FloatArray:
    """Centre of mass (m) of the vehicles, shape (3,); equal masses if ``masses`` is None."""
    p = np.asarray(positions, dtype=float)
    if masses is None:
        return p.mean(axis=0)
    w = np.asarray(masses, dtype=float)
    return (w[:, None] * p).sum(axis=0) / w.sum()


def assign_slots_world(
    positions: ArrayLike,
    slots_local: ArrayLike,
    centre: ArrayLike,
    rotation_local_to_inertial: ArrayLike,
) -> IntArray:
    """Slot allocation from absolute positions.

    Args:
        positions: (N, 3) absolute vehicle positions, inertial frame (ENU), m.
        slots_local: (K, 3) slots in the formation's local frame, m.
        centre: (3,) formation centre ``r_f`` (reference) or the vehicles' centroid, inertial, m.
        rotation_local_to_inertial: (3, 3) ``T_L^I`` (maps local vectors to inertial ones).

    Returns:
        (N,) slot index per vehicle, as :func:`assign_slots` on ``positions`` vs
        ``centre + T_L^I s_k``.
    """
    s = np.asarray(slots_local, dtype=float)
    rot = np.asarray(rotation_local_to_inertial, dtype=float)
    c = np.asarray(centre, dtype=float)
    # Slot k in the inertial frame, written out elementwise (bit-reproducible, no BLAS).
    world = c + (
        s[:, None, 0] * rot[None, :, 0]
        + s[:, None, 1] * rot[None, :, 1]
        + s[:, None, 2] * rot[None, :, 2]
    )
    return assign_slots(positions, world)


def total_distance(positions: ArrayLike, slots: ArrayLike, assignment: ArrayLike) -> float:
    """The paper's objective ``sum_i |p_i - S_assignment(i)|`` (m) for a given assignment."""
    p = np.asarray(positions, dtype=float)
    s = np.asarray(slots, dtype=float)[np.asarray(assignment, dtype=np.intp)]
    return float(np.sum(np.sqrt(np.sum((p - s) ** 2, axis=1))))

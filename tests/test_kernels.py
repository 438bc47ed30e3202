"""The compiled kernels give the numpy reference's numbers (companion.guidance.kernels)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

import flowswarm_lab.rivals  # noqa: F401  (the APF rival flies in the random cases)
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
    flowswarm = seed % 2 == 1  # flowswarm's options: smooth gate, side choice, peers
    gains = FlowGains(
        k_h=float(rng.uniform(0.1, 3)),
        buffer_m=float(rng.uniform(0, 1.5)),
        min_freestream_mps=float(rng.choice([0.0, 0.05, 0.5])),
        gate_width=float(rng.uniform(0.05, 1.0)) if flowswarm else 0.0,
        miss_gate=float(rng.choice([0.0, 1.2, 2.0])) if flowswarm else 0.0,
        side_offset=float(rng.uniform(0.05, 1.0)) if flowswarm else 0.0,
        peer_radius_m=float(rng.choice([0.0, 0.44, 1.5])) if flowswarm else 0.0,
        peer_buffer_m=float(rng.uniform(0.0, 1.0)),
    )
    if flowswarm and n > 1:  # a vehicle inside a peer's buffer, one on an obstacle's axis
        p[-1] = p[0] + rng.normal(size=3) * 0.2
        if m:
            u0 = vinf[-2 % n] - obs.velocity[0]
            p[-2 % n] = obs.position[0] - 3.0 * u0 / max(np.linalg.norm(u0), 1e-9)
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


def _law_case(rng: np.random.Generator):
    from companion.guidance.law import Formation, LawState, preset_gains

    n = int(rng.integers(2, 11))
    slots = rng.uniform(-6, 6, (n, 3)) * [1, 1, 0.3]
    formation = Formation.from_slots(slots - slots.mean(axis=0))
    traj = trajectory_from_dict(
        {"kind": "line", "start_m": [0, 0, 20], "velocity_mps": list(rng.normal(size=3))}
    )
    ref = traj(float(rng.uniform(0, 5)))
    r_d, v_d, _ = vehicle_references(ref, formation.slots_local_m)
    pos = r_d + rng.normal(scale=float(rng.choice([0.05, 0.5, 2.0])), size=r_d.shape)
    vel = v_d + rng.normal(scale=0.5, size=v_d.shape)
    m_obs = int(rng.integers(0, 5))
    op = pos[rng.integers(0, n, m_obs)] + rng.normal(scale=2.0, size=(m_obs, 3))
    obs = ObstacleSet.spheres(op, rng.normal(size=(m_obs, 3)), rng.uniform(0.3, 1.5, m_obs))
    preset = str(rng.choice(["paper", "flowswarm"]))
    gains = preset_gains(
        preset,
        avoidance=str(rng.choice(["flow", "flow_sphere", "apf", "none"])),
        freestream=str(rng.choice(["reference", "vehicle"])),
        gamma=float(rng.choice([0.0, 0.3])),
        edge_hold_fraction=float(rng.uniform(0.3, 0.9)),
        vrb_damping=float(rng.choice([1e-3, 1e-2])),
        avoid_kd=float(rng.choice([0.0, 2.0])),
        miss_gate=float(rng.choice([0.0, 1.5])),
    )
    m_e = formation.edges.shape[0]
    state = LawState(rng.normal(scale=0.1, size=m_e), rng.uniform(0, 1, n), rng.uniform(0, 1, n))
    masses = rng.uniform(0.8, 1.5, n)
    return ref, pos, vel, masses, formation, obs, gains, state


@pytest.mark.parametrize("seed", range(30))
def test_compiled_law_tail_equals_numpy_formation_command(seed: int) -> None:
    """formation_command compiled (the whole tick in kernels.law_step for the flow law past
    spheres, else the compiled tail kernels.blend_tail after the field) gives the numpy code's
    references, flow, forces, errors, weights and next state, over ticks of random formations,
    obstacles (some vehicles inside), gains and carried states."""
    from companion.guidance import law
    from companion.guidance.law import formation_command

    rng = np.random.default_rng(100 + seed)
    ref, pos, vel, masses, formation, obs, gains, state = _law_case(rng)
    fast_state = ref_state = state
    for _ in range(3):
        dt = float(rng.uniform(0.0, 0.05))
        args = (ref, pos, vel, masses, formation, obs, gains, 9.81)
        fast = formation_command(*args, fast_state, dt, compiled=True)
        slow = formation_command(*args, ref_state, dt, compiled=False)
        whole = law._compiled_law(*args, fast_state, dt)
        assert (whole is not None) == (gains.avoidance == "flow")  # the one-call path ran
        for name in ("f_cmd", "f_h", "f_s", "f_g", "f_c", "c", "c_dot", "edge_weights",
                     "r_d", "v_d", "a_d"):  # fmt: skip
            _close(getattr(fast, name), getattr(slow, name))
        for name in ("velocity", "force", "deflection"):
            _close(getattr(fast.flow, name), getattr(slow.flow, name))
        for name in ("active", "inside", "order"):
            np.testing.assert_array_equal(getattr(fast.flow, name), getattr(slow.flow, name))
        for name in ("integral", "activity", "release"):
            _close(getattr(fast.state, name), getattr(slow.state, name))
        fast_state, ref_state = fast.state, slow.state
        pos = pos + vel * dt


def test_compiled_law_tail_falls_back_where_it_does_not_apply() -> None:
    """A NaN position still raises (the numpy code names it); a state of another formation,
    edge_hold_fraction 0 and a paper blending take the numpy code."""
    from companion.guidance.law import LawState, formation_command

    rng = np.random.default_rng(7)
    ref, pos, vel, masses, formation, obs, gains, state = _law_case(rng)
    bad = pos.copy()
    bad[0, 1] = np.nan
    messages = []
    for compiled in (True, False):
        with pytest.raises(ValueError) as info:
            formation_command(
                ref, bad, vel, masses, formation, obs, gains, 9.81, state, 0.02, compiled=compiled
            )
        messages.append(str(info.value))
    assert messages[0] == messages[1]
    other = LawState(np.zeros(formation.edges.shape[0] + 1), state.activity, state.release)
    with pytest.raises(ValueError):  # the numpy code's broadcasting error, not a bad read
        formation_command(ref, pos, vel, masses, formation, obs, gains, 9.81, other, 0.02)
    assert formation._compiled_graph is not None
    for changes in ({"edge_hold_fraction": 0.0}, {"blending": "paper"}):
        # (the kernel would divide by zero at hold 0; paper blending is another law)
        g = dataclasses.replace(gains, **({"blending": "blend"} | changes))
        with np.errstate(divide="ignore", invalid="ignore"):
            out = formation_command(ref, pos, vel, masses, formation, obs, g, 9.81, state, 0.02)
            ref_out = formation_command(
                ref, pos, vel, masses, formation, obs, g, 9.81, state, 0.02, compiled=False
            )
        _close(out.f_cmd, ref_out.f_cmd)
        _close(out.state.release, ref_out.state.release)


@pytest.mark.parametrize("seed", range(6))
def test_screen_merge_is_its_numpy_reference(seed):
    """kernels.screen_merge (the companion's detections each tick) against
    shared_sensing.screen_seen_reference: several sensors seeing the same ids, unknown ids,
    oversized and NaN shapes, detections beyond their sensor's cylinder, rotated ellipsoids."""
    from companion.shared_sensing import screen_seen_reference

    rng = np.random.default_rng(seed)
    k = int(rng.integers(1, 30))
    seers = rng.uniform(-10, 10, (4, 3))[rng.integers(0, 4, k)]
    pos = seers + rng.normal(0.0, 6.0, (k, 3)) * [1, 1, 0.3]
    ids = rng.integers(-1, 6, k).astype(np.int64)
    axes = rng.uniform(0.2, 3.0, (k, 3))
    spheres = rng.random(k) < 0.6
    axes[spheres] = axes[spheres, :1]
    axes[rng.random(k) < 0.1] = 50.0  # beyond max_radius
    axes[rng.random(k) < 0.05, 1] = np.nan
    quat = np.tile([1.0, 0.0, 0.0, 0.0], (k, 1))
    if seed % 2:
        q = rng.normal(size=(k, 4))
        quat[~spheres] = (q / np.linalg.norm(q, axis=1)[:, None])[~spheres]
    args = (pos, seers, ids, axes, quat, 8.0, 3.0, 20.0, 0.5)
    got, want = kernels.screen_merge(*args), screen_seen_reference(*args)
    for g, w in zip(got[:4], want[:4], strict=True):
        assert g.shape == w.shape
        _close(g, w)
    assert got[4:] == want[4:]
    assert want[5] == int(np.sum(~(np.nanmax(axes, axis=1) <= 20.0) | np.isnan(axes).any(axis=1)))

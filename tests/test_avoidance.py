"""The avoidance laws behind one interface (companion.guidance.avoidance): the paper's flow and its
rivals (APF, ORCA through RVO2-3D, CBF through OSQP; flowswarm_lab.rivals registers them).

Tolerances are stated per test. ORCA runs in float32 inside RVO2-3D, hence its 1e-5 tolerances.
Frame ENU, SI.
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.guidance.avoidance import AVOIDANCE_LAWS, avoidance_field
from companion.guidance.flow import FlowGains, ObstacleSet, induced_velocity
from companion.guidance.law import Formation, LawGains, formation_command
from companion.guidance.reference import trajectory_from_dict
from companion.scenario import load_formation
from flowswarm_lab.rivals import RivalParams

G = FlowGains()  # buffer 1 m, sensing 10 m x +-3 m, k_h 0.3
P = RivalParams()
RIVALS = ("apf", "orca", "cbf")


def _rot(axis: np.ndarray, angle: float) -> np.ndarray:
    a = np.asarray(axis, dtype=float) / np.linalg.norm(axis)
    K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K


def _random_case(seed: int):
    """5 vehicles, 2 spheres + 2 rotated ellipsoids; vehicle 0 at a sphere's centre, vehicle 1
    inside an ellipsoid, vehicle 2 with |U| = 0 against obstacle 0."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(-6, 6, size=(4, 3)) * [1, 1, 0.3]
    vel = rng.normal(scale=0.5, size=(4, 3))
    sph = ObstacleSet.spheres(pos[:2], vel[:2], rng.uniform(0.5, 1.5, size=2))
    rots = np.stack([_rot(rng.normal(size=3), rng.uniform(0, np.pi)) for _ in range(2)])
    ell = ObstacleSet.ellipsoids(pos[2:], vel[2:], rng.uniform(0.5, 2.0, size=(2, 3)), rots)
    obs = ObstacleSet.concat(sph, ell)
    p = rng.uniform(-8, 8, size=(5, 3)) * [1, 1, 0.3]
    p[0] = pos[0]
    p[1] = pos[2] + 0.3 * rots[0][:, 0]
    v = rng.normal(scale=1.0, size=(5, 3))
    vinf = rng.normal(scale=1.5, size=(5, 3))
    vinf[2] = vel[0]
    return (
        p,
        v,
        vinf,
        ObstacleSet(
            position=obs.position,
            velocity=obs.velocity,
            semi_axes=obs.semi_axes,
            rotation=obs.rotation,
            is_sphere=obs.is_sphere,
            ids=np.array([7, 3, 11, 5]),
        ),
    )


# --- the interface ----------------------------------------------------------------------------


@pytest.mark.parametrize("law", AVOIDANCE_LAWS)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_law_returns_finite_arrays_of_the_right_shapes(law, seed):
    p, v, vinf, obs = _random_case(seed)
    n = p.shape[0]
    ref = induced_velocity(p, v, vinf, obs, G)
    for o in (obs, ObstacleSet.empty()):
        for fs in (vinf, None, np.zeros_like(vinf)):  # |v_inf| = 0 for every vehicle too
            r = avoidance_field(law, p, v, fs, o, G)
            mo = len(o)
            assert r.velocity.shape == (n, 3) and np.isfinite(r.velocity).all()
            assert r.force.shape == (n, 3) and np.isfinite(r.force).all()
            assert r.active.shape == (n, mo) and r.active.dtype == bool
            assert r.inside.shape == (n, mo) and r.inside.dtype == bool
            assert r.deflection.shape == (n,) and np.isfinite(r.deflection).all()
            assert r.order.shape == (n, mo)
            np.testing.assert_array_equal(np.sort(r.order, axis=1), np.tile(np.arange(mo), (n, 1)))
            base = v if fs is None else fs
            np.testing.assert_allclose(r.force, G.k_h * (r.velocity - v), rtol=0, atol=1e-12)
            np.testing.assert_allclose(
                r.deflection, np.linalg.norm(r.velocity - base, axis=1), rtol=0, atol=1e-12
            )
            if mo and law in ("flow", *RIVALS):  # the flow's inside test, bit for bit
                np.testing.assert_array_equal(r.inside, ref.inside)
    assert ref.inside[0, 0] and ref.inside[1, 2]  # the crafted insides are there
    # ("none" is kept as it was: it reports no inside; "flow_sphere" uses bounding spheres.)


def test_unknown_law_and_bad_params_raise():
    with pytest.raises(ValueError, match="unknown avoidance law"):
        avoidance_field("vortex", np.zeros((1, 3)), np.zeros((1, 3)), None, ObstacleSet.empty())
    with pytest.raises(ValueError):
        RivalParams(max_speed_mps=0.0)
    with pytest.raises(ValueError):
        RivalParams(cbf_alpha=float("nan"))


def test_none_returns_the_freestream_exactly():
    p, v, vinf, obs = _random_case(3)
    r = avoidance_field("none", p, v, vinf, obs, G)
    np.testing.assert_array_equal(r.velocity, vinf)
    assert not r.active.any() and not r.inside.any()
    np.testing.assert_array_equal(r.deflection, 0.0)


def test_flow_laws_are_induced_velocity():
    p, v, vinf, obs = _random_case(4)
    flow = avoidance_field("flow", p, v, vinf, obs, G)
    ref = induced_velocity(p, v, vinf, obs, G)
    np.testing.assert_array_equal(flow.velocity, ref.velocity)
    np.testing.assert_array_equal(flow.active, ref.active)
    spheres = ObstacleSet.spheres(obs.position, obs.velocity, obs.bounding_radius, ids=obs.ids)
    fsph = avoidance_field("flow_sphere", p, v, vinf, obs, G)
    rsph = induced_velocity(p, v, vinf, spheres, G)
    np.testing.assert_array_equal(fsph.velocity, rsph.velocity)
    np.testing.assert_array_equal(fsph.inside, rsph.inside)
    assert not np.allclose(fsph.velocity, flow.velocity)  # the ellipsoids do matter here


# --- APF ---------------------------------------------------------------------------------------


def _apf_closed_form(rho: float) -> float:
    return P.apf_gain * (1.0 / rho - 1.0 / P.apf_influence_m) / rho**2


def test_apf_is_the_freestream_beyond_the_influence_distance():
    obs = ObstacleSet.spheres([[0.0, 0.0, 0.0]], [[0.3, 0.0, 0.0]], 1.0)  # buffered R = 2
    n = np.array([0.6, -0.8, 0.0])
    p = (2.0 + P.apf_influence_m + 1e-9) * n[None, :]  # rho just beyond rho0
    vinf = np.array([[-1.5, 0.2, 0.1]])
    r = avoidance_field("apf", p, vinf, vinf, obs, G)
    np.testing.assert_array_equal(r.velocity, vinf)
    assert not r.active.any()
    r = avoidance_field("apf", (2.0 + P.apf_influence_m - 1e-6) * n[None, :], vinf, vinf, obs, G)
    assert r.active.all() and r.deflection[0] > 0.0


@pytest.mark.parametrize("rho", [0.3, 0.5, 1.0, 2.0])
def test_apf_repulsion_matches_the_closed_form(rho):
    n = np.array([0.48, 0.6, 0.64])  # unit; |dz| = 0.64 (2 + rho) stays in the cylinder
    obs = ObstacleSet.spheres([[3.0, -2.0, 10.0]], [[0.0, 0.0, 0.0]], 1.0)
    p = obs.position + (2.0 + rho) * n
    vinf = np.array([[1.0, -0.5, 0.2]])
    r = avoidance_field("apf", p, vinf, vinf, obs, G, P)
    mag = min(_apf_closed_form(rho), P.max_speed_mps)
    np.testing.assert_allclose(r.velocity - vinf, mag * n[None, :], rtol=1e-12, atol=1e-14)
    assert (_apf_closed_form(rho) > P.max_speed_mps) == (rho == 0.3)  # one capped case


def test_apf_on_an_ellipsoid_axis_uses_the_exact_surface_distance():
    # On a principal axis the Sampson distance is exact: rho = |d| - (a_k + eps).
    rot = _rot([1.0, 2.0, 0.5], 0.7)
    obs = ObstacleSet.ellipsoids([[1.0, 2.0, 3.0]], [[0.0, 0.0, 0.0]], [[2.0, 1.0, 0.5]], rot)
    for k, a in enumerate((2.0, 1.0, 0.5)):
        axis = rot[:, k]
        p = obs.position + (a + 1.0 + 0.8) * axis
        vinf = np.zeros((1, 3))
        r = avoidance_field("apf", p, vinf, vinf, obs, G, P)
        np.testing.assert_allclose(r.velocity[0], _apf_closed_form(0.8) * axis, atol=1e-12)


def test_apf_head_on_has_no_lateral_component_and_stalls():
    """The known failure: dead-ahead obstacle, repulsion anti-parallel to v_inf, no symmetry
    breaking. In closed loop the vehicle stops where the repulsion equals |v_inf| and never
    passes."""
    obs = ObstacleSet.spheres([[10.0, 0.0, 5.0]], [[0.0, 0.0, 0.0]], 1.0)
    vinf = np.array([[1.5, 0.0, 0.0]])
    p = np.array([[0.0, 0.0, 5.0]])
    v = vinf.copy()
    for _ in range(400):  # 20 s at 0.05 s, velocity = v_h
        r = avoidance_field("apf", p, v, vinf, obs, G, P)
        lateral = r.velocity[0] - (r.velocity[0] @ [1, 0, 0]) * np.array([1.0, 0, 0])
        assert np.linalg.norm(lateral) < 1e-12
        v = r.velocity
        p = p + 0.05 * v
    assert np.abs(v).max() < 1e-3  # stalled
    # It stops where k (1/rho - 1/rho0) / rho^2 = 1.5: rho = 0.4823 m here (bisection below).
    lo, hi = 0.1, 2.0
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if _apf_closed_form(mid) > 1.5 else (lo, mid)
    np.testing.assert_allclose(10.0 - 2.0 - p[0, 0], lo, atol=1e-3)


# --- CBF ---------------------------------------------------------------------------------------


def _barrier(p, obs, eps=1.0):
    """h = d^T A d - 1 and grad h = 2 A d for every (vehicle, obstacle) pair, spheres on their
    bounding radius (independent re-derivation of the law's barrier)."""
    d = p[:, None, :] - obs.position[None]
    axes = np.where(obs.is_sphere[:, None], obs.bounding_radius[:, None] + eps, obs.semi_axes + eps)
    A = np.einsum("mik,mk,mjk->mij", obs.rotation, 1.0 / axes**2, obs.rotation)
    Ad = np.einsum("mij,nmj->nmi", A, d)
    return (d * Ad).sum(-1) - 1.0, 2.0 * Ad


def test_cbf_output_satisfies_every_barrier_constraint():
    rot = _rot([0.0, 0.3, 1.0], 0.9)
    obs = ObstacleSet.concat(
        ObstacleSet.spheres([[6.0, 0.5, 0.0], [4.0, -4.0, 0.5]], [[-0.5, 0, 0], [0, 0.75, 0]], 1.0),
        ObstacleSet.ellipsoids([[5.0, 3.0, -0.3]], [[0.0, -0.3, 0.0]], [[2.0, 0.8, 0.6]], rot),
    )
    p = np.array([[1.5, 0.0, 0.0], [2.0, -2.5, 0.0], [2.5, 2.0, 0.0], [3.0, 0.5, 0.2]])
    vinf = np.array([[1.5, 0.0, 0.0], [1.2, -1.0, 0.0], [1.5, 0.5, 0.0], [1.8, 0.0, 0.1]])
    r = avoidance_field("cbf", p, vinf, vinf, obs, G, P)
    h, gh = _barrier(p, obs)
    assert (h > 0).all()  # outside every body
    lhs = np.einsum("nmk,nmk->nm", gh, r.velocity[:, None, :] - obs.velocity[None])
    before = np.einsum("nmk,nmk->nm", gh, vinf[:, None, :] - obs.velocity[None])
    assert (before < -P.cbf_alpha * h - 1e-3).sum() >= 3  # v_inf violates several of them
    assert (lhs >= -P.cbf_alpha * h - 1e-4).all()  # raw form, grad h . (v - v_o) >= -alpha h
    unit = lhs / np.linalg.norm(gh, axis=-1)
    assert (unit >= -P.cbf_alpha * h / np.linalg.norm(gh, axis=-1) - 1e-4).all()  # in m/s
    assert np.abs(r.velocity).max() <= P.max_speed_mps + 1e-6  # the box
    assert r.active.any() and r.active.sum() <= (before < -P.cbf_alpha * h).sum() + 1


def test_cbf_leaves_a_safe_freestream_untouched():
    obs = ObstacleSet.spheres([[5.0, 0.0, 0.0], [0.0, 4.0, 0.0]], [[0.0, 0.0, 0.0]], 1.0)
    p = np.array([[0.0, 0.0, 0.0], [2.8, 0.0, 0.0], [3.5, 1.5, 0.0]])
    vinf = np.array([[-1.5, 0.0, 0.0], [0.1, 1.4, 0.0], [1.5, 0.0, 0.0]])  # third one unsafe
    r = avoidance_field("cbf", p, vinf, vinf, obs, G, P)
    np.testing.assert_allclose(r.velocity[:2], vinf[:2], rtol=0, atol=1e-5)
    assert not r.active[:2].any()
    assert r.deflection[2] > 0.1 and r.active[2, 0]


def test_cbf_one_active_constraint_is_the_half_space_projection():
    # One sphere (buffered R = 2), moving: v* = v_inf + max(0, b - n.v_inf) n with
    # b = n.v_o - alpha (r^2 - R^2) / (2 r), n = d / r.
    vo = np.array([0.2, -0.4, 0.1])
    obs = ObstacleSet.spheres([[4.0, 1.0, 0.5]], [vo], 1.0)
    d = np.array([-1.7, -0.6, -0.2])
    p = obs.position + d
    vinf = np.array([[1.4, 0.3, -0.2]])
    r_ = np.linalg.norm(d)
    n = d / r_
    b = n @ vo - P.cbf_alpha * (r_**2 - 4.0) / (2.0 * r_)
    assert n @ vinf[0] < b  # violated
    expect = vinf[0] + (b - n @ vinf[0]) * n
    r = avoidance_field("cbf", p[None, :], vinf, vinf, obs, G, P)
    np.testing.assert_allclose(r.velocity[0], expect, rtol=0, atol=1e-6)
    assert r.active[0, 0]


def test_cbf_infeasible_falls_back_without_nan_and_keeps_feasible_vehicles_exact():
    """Vehicle 0 sits at the centre of a body (h = -1, normal +z): the required outward speed
    is beyond the box, the hard QP is infeasible; the relaxed QP escapes at the bound (+z) and
    vehicle 1 (one constraint, feasible) keeps its exact projection."""
    obs = ObstacleSet.spheres([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 1.0)
    d = np.array([-2.5, 0.3, 0.0])
    p = np.array([[0.0, 0.0, 0.0], obs.position[1] + d])
    vinf = np.array([[1.0, 0.5, 0.0], [1.5, 0.0, 0.0]])
    r = avoidance_field("cbf", p, vinf, vinf, obs, G, P)
    assert np.isfinite(r.velocity).all() and r.inside[0, 0]
    np.testing.assert_allclose(r.velocity[0], [1.0, 0.5, P.max_speed_mps], atol=1e-5)
    r_ = np.linalg.norm(d)
    n = d / r_
    b = -P.cbf_alpha * (r_**2 - 4.0) / (2.0 * r_)
    np.testing.assert_allclose(r.velocity[1], vinf[1] + (b - n @ vinf[1]) * n, atol=1e-5)


def test_cbf_head_on_brakes_and_stops_short_of_the_buffer():
    obs = ObstacleSet.spheres([[10.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 1.0)
    vinf = np.array([[1.5, 0.0, 0.0]])
    p, v = np.zeros((1, 3)), vinf.copy()
    for _ in range(400):
        v = avoidance_field("cbf", p, v, vinf, obs, G, P).velocity
        assert abs(v[0, 1]) < 1e-9 and abs(v[0, 2]) < 1e-9  # pure braking: the CBF deadlock
        p = p + 0.05 * v
    assert 8.0 - 0.05 < p[0, 0] < 8.0  # at the buffered surface, never inside it


# --- ORCA --------------------------------------------------------------------------------------


def test_orca_without_obstacles_returns_the_preferred_velocity():
    p = np.array([[100.0, -50.0, 20.0]])
    v = np.array([[0.3, 1.0, 0.0]])
    vinf = np.array([[1.2, -0.7, 0.3]])
    r = avoidance_field("orca", p, v, vinf, ObstacleSet.empty(), G, P)
    np.testing.assert_allclose(r.velocity, vinf, rtol=0, atol=1e-6)
    far = ObstacleSet.spheres([[140.0, -50.0, 20.0]], [[0.0, 0.0, 0.0]], 1.0)  # not sensed
    r = avoidance_field("orca", p, v, vinf, far, G, P)
    np.testing.assert_allclose(r.velocity, vinf, rtol=0, atol=1e-6)
    assert not r.active.any()


def test_orca_head_on_gets_a_lateral_component():
    obs = ObstacleSet.spheres([[4.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 1.0)
    p, vinf = np.zeros((1, 3)), np.array([[1.5, 0.0, 0.0]])
    r = avoidance_field("orca", p, vinf, vinf, obs, G, P)
    assert np.hypot(r.velocity[0, 1], r.velocity[0, 2]) > 0.2 and r.active[0, 0]
    assert r.velocity[0, 1] < 0.0  # the tie-break passes to the right of the relative velocity
    # Without the tie-break, RVO2-3D's exact-head-on hole (NaN plane dropped): no avoidance.
    bare = avoidance_field("orca", p, vinf, vinf, obs, G, RivalParams(orca_tie_break_rad=0.0))
    np.testing.assert_allclose(bare.velocity, vinf, atol=1e-6)


def test_orca_vehicles_avoid_each_other_reciprocally():
    p = np.array([[0.0, 0.0, 0.0], [6.0, 0.2, 0.0]])
    vinf = np.array([[1.5, 0.0, 0.0], [-1.5, 0.0, 0.0]])
    r = avoidance_field("orca", p, vinf, vinf, ObstacleSet.empty(), G, P)
    dv = r.velocity - vinf
    assert np.linalg.norm(dv[0]) > 0.1
    np.testing.assert_allclose(dv[0], -dv[1], atol=1e-5)  # each takes half
    alone = avoidance_field(
        "orca", p, vinf, vinf, ObstacleSet.empty(), G, RivalParams(orca_vehicles_as_agents=False)
    )
    np.testing.assert_allclose(alone.velocity, vinf, atol=1e-6)


def _min_distance(d0, w, horizon):
    """Closest approach over [0, horizon] of d0 + w t."""
    t = np.clip(-(d0 @ w) / (w @ w), 0.0, horizon)
    return np.linalg.norm(d0 + w * t)


def test_orca_takes_only_half_the_avoidance_against_a_pinned_obstacle():
    """Reciprocity, the known failure. One call from v_i = v_inf: ORCA commands v_i + u/2, half of
    the smallest change u that clears the obstacle within the horizon (it expects the obstacle to
    take the other half). Held, that velocity enters the keep-out within tau; v_i + u grazes it.
    In closed loop (velocity = v_h, 20 Hz) the deficit is re-solved every tick and the vehicle
    keeps its keep-out here; the flow, in the same case, does too."""
    vo = np.array([-0.5, 0.0, 0.0])
    obs = ObstacleSet.spheres([[5.0, 0.4, 0.0]], [vo], 1.0)
    p, vinf = np.zeros((1, 3)), np.array([[1.5, 0.0, 0.0]])
    r = avoidance_field("orca", p, vinf, vinf, obs, G, P)
    keep_out = 1.0 + G.buffer_m  # b + eps, the same keep-out as every law
    d0 = p[0] - obs.position[0]
    tau = P.orca_time_horizon_s
    half = r.velocity[0] - vo
    full = vinf[0] + 2.0 * (r.velocity[0] - vinf[0]) - vo
    assert _min_distance(d0, vinf[0] - vo, tau) < keep_out - 1.0  # on a collision course
    assert _min_distance(d0, half, tau) < keep_out - 0.3  # half is not enough (1.19 m)
    np.testing.assert_allclose(_min_distance(d0, full, tau), keep_out, atol=1e-3)  # u grazes
    for law in ("orca", "flow"):
        q, v, po = p.copy(), vinf.copy(), obs.position.copy()
        clearance = np.inf
        for _ in range(200):  # 10 s
            o = ObstacleSet.spheres(po, [vo], 1.0)
            v = avoidance_field(law, q, v, vinf, o, G, P).velocity
            q, po = q + 0.05 * v, po + 0.05 * vo
            clearance = min(clearance, np.linalg.norm(q - po) - 1.0)
        assert clearance > 0.9, (law, clearance)  # measured: orca 1.50, flow 1.05


# --- closed loop, every law --------------------------------------------------------------------

# Measured minimum clearance to the PHYSICAL surface (R_d = 1 m; buffered surface at 1 m):
# flow 1.06, flow_sphere 1.06, apf 1.52, orca 1.50 (its keep-out: R_d + eps + vehicle radius),
# cbf 1.05, none -0.50 (it flies through).
CLEARS = {"flow": True, "flow_sphere": True, "cbf": True, "apf": True, "orca": True, "none": False}


@pytest.mark.parametrize("law", AVOIDANCE_LAWS)
def test_closed_loop_point_mass_past_a_sphere(law):
    obs = ObstacleSet.spheres([[10.0, 0.5, 0.0]], [[0.0, 0.0, 0.0]], 1.0)
    vinf = np.array([[1.5, 0.0, 0.0]])
    p, v = np.zeros((1, 3)), vinf.copy()
    clearance = np.inf
    for _ in range(400):  # 20 s at dt = 0.05, first order: velocity = v_h
        v = avoidance_field(law, p, v, vinf, obs, G, P).velocity
        p = p + 0.05 * v
        clearance = min(clearance, np.linalg.norm(p[0] - obs.position[0]) - 1.0)
    assert (clearance > 0.0) == CLEARS[law], clearance
    if law in ("flow", "flow_sphere", "cbf"):
        assert clearance > 1.0 - 0.01  # they also keep (almost) the buffer
    assert p[0, 0] > 20.0 or law == "none" or law == "apf"  # passed the obstacle
    if law == "apf":
        assert p[0, 0] > 20.0  # off the axis, APF does get round


@pytest.mark.parametrize("law", AVOIDANCE_LAWS)
def test_formation_command_runs_with_every_law(law):
    slots = load_formation("delta8")
    traj = trajectory_from_dict(
        {"kind": "line", "start_m": [0, 0, 20], "velocity_mps": [0, 1.5, 0]}
    )
    ref = traj(0.0)
    formation = Formation.from_slots(slots)
    rng = np.random.default_rng(2)
    r = ref.position + slots @ ref.rotation.T + rng.normal(scale=0.2, size=(8, 3))
    v = np.tile([0.0, 1.5, 0.0], (8, 1)) + rng.normal(scale=0.1, size=(8, 3))
    m = np.full(8, 1.023)
    obstacles = ObstacleSet.concat(
        ObstacleSet.spheres([[0.5, 7.0, 20.0]], [[0.0, -0.75, 0.0]], 1.0),
        ObstacleSet.ellipsoids([[-3.0, 9.0, 20.5]], [[0.3, 0.0, 0.0]], [[1.5, 0.8, 0.6]]),
    )
    for blending in ("paper", "blend"):
        gains = LawGains(avoidance=law, blending=blending)
        out = formation_command(ref, r, v, m, formation, obstacles, gains, 9.81, dt_s=0.05)
        assert np.isfinite(out.f_cmd).all() and out.f_cmd.shape == (8, 3)
        assert out.flow.velocity.shape == (8, 3) and out.flow.active.shape == (8, 2)
        np.testing.assert_allclose(out.f_h, 0.3 * (out.flow.velocity - v), atol=1e-12)
        if law != "none":
            assert out.flow.deflection.max() > 0.0  # the obstacles are seen


def test_a_rival_that_is_not_registered_says_where_it_is():
    # given a process with the guidance core only (as a companion has it)
    import subprocess
    import sys

    code = (
        "import numpy as np\n"
        "from companion.guidance.avoidance import avoidance_field\n"
        "from companion.guidance.flow import ObstacleSet\n"
        "z = np.zeros((1, 3))\n"
        "print(avoidance_field('flow', z, z, z, ObstacleSet.empty()).velocity.shape)\n"
        "try:\n"
        "    avoidance_field('orca', z, z, z, ObstacleSet.empty())\n"
        "except ValueError as exc:\n"
        "    print(exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    # then the flow flies, and a rival is a clear error naming the module that has it
    lines = out.stdout.splitlines()
    assert lines[0] == "(1, 3)"
    assert "flowswarm_lab.rivals" in lines[1] and "orca" in lines[1]

"""Tests of companion.guidance.flow: the doublet (sphere) model and the avoidance law.

Every tolerance is stated next to its assertion. Frames: z-up inertial (ENU), SI units.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.guidance.flow import (
    FlowGains,
    FlowResult,
    ObstacleSet,
    ellipsoid_flow,
    induced_velocity,
    rankine_flow,
    sphere_flow,
    sphere_operator,
)

RNG_SEED = 20240611


# ------------------------------------------------------------------------------------------------
# The paper's spherical-frame route (section II.A), as a reference implementation
# ------------------------------------------------------------------------------------------------


def paper_route(position, freestream, obstacle_position, obstacle_velocity, radius):
    """Eqs. (combined_flow_local), (streangth), (ItoD), (EtoD) and v_ih = v_o + T_D^I T_E^D v_c.

    With the corrections of paper notes 1-3 (docs/paper-notes.md): theta_EL / theta_AZ from the
    INERTIAL components of v_inf,o (point 2), atan2 for every azimuth (point 3),
    mu sin(theta) / (4 pi r^3) (point 1). Vectorised over a leading sample axis (K, 3); valid
    outside the sphere and for |U| > 0.
    """
    v_inf_o = freestream - obstacle_velocity
    speed = np.linalg.norm(v_inf_o, axis=-1)
    th_el = np.arccos(np.clip(v_inf_o[:, 2] / speed, -1.0, 1.0))
    th_az = np.arctan2(v_inf_o[:, 1], v_inf_o[:, 0])
    ce, se, ca, sa = np.cos(th_el), np.sin(th_el), np.cos(th_az), np.sin(th_az)
    zero, one = np.zeros_like(ce), np.ones_like(ce)
    t_el = np.stack(
        [
            np.stack([ce, zero, -se], -1),
            np.stack([zero, one, zero], -1),
            np.stack([se, zero, ce], -1),
        ],
        -2,
    )
    t_az = np.stack(
        [
            np.stack([ca, sa, zero], -1),
            np.stack([-sa, ca, zero], -1),
            np.stack([zero, zero, one], -1),
        ],
        -2,
    )
    t_i_d = t_el @ t_az
    r_io = position - obstacle_position
    r_d = (t_i_d @ r_io[..., None])[..., 0]
    r = np.linalg.norm(r_io, axis=-1)
    theta = np.arccos(np.clip(r_d[:, 2] / r, -1.0, 1.0))
    phi = np.arctan2(r_d[:, 1], r_d[:, 0])
    mu = -2.0 * np.pi * radius**3 * speed
    ct, stt, cp, sp = np.cos(theta), np.sin(theta), np.cos(phi), np.sin(phi)
    v_c_e = np.stack(
        [
            speed * ct + mu * ct / (2.0 * np.pi * r**3),
            -speed * stt + mu * stt / (4.0 * np.pi * r**3),
            zero,
        ],
        -1,
    )
    t_e_d = np.stack(
        [
            np.stack([stt * cp, ct * cp, -sp], -1),
            np.stack([stt * sp, ct * sp, cp], -1),
            np.stack([ct, -stt, zero], -1),
        ],
        -2,
    )
    v_d = (t_e_d @ v_c_e[..., None])[..., 0]
    return obstacle_velocity + (np.swapaxes(t_i_d, -1, -2) @ v_d[..., None])[..., 0]


def _random_outside(rng, k, radius, r_max_factor=20.0):
    n = rng.normal(size=(k, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    r = radius * np.exp(rng.uniform(np.log(1.0 + 1e-6), np.log(r_max_factor), size=(k, 1)))
    return n * r


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# ------------------------------------------------------------------------------------------------
# sphere_flow: closed form vs the paper, flow properties
# ------------------------------------------------------------------------------------------------


def test_closed_form_matches_paper_route_random():
    rng = np.random.default_rng(RNG_SEED)
    k = 4000
    radius = rng.uniform(0.5, 5.0, size=k)
    c = rng.normal(scale=30.0, size=(k, 3))
    p = c + _random_outside(rng, k, radius[:, None])
    vo = rng.normal(scale=2.0, size=(k, 3))
    vinf = vo + rng.normal(scale=3.0, size=(k, 3))
    # include freestreams exactly along +-z (theta_EL = 0 or pi) and points on the U axis
    vinf[:50] = vo[:50] + np.array([0.0, 0.0, 2.0])
    vinf[50:100] = vo[50:100] - np.array([0.0, 0.0, 1.5])
    ref = paper_route(p, vinf, c, vo, radius)
    got = sphere_flow(p, vinf, c, vo, radius)
    scale = np.linalg.norm(vinf - vo, axis=-1) + np.linalg.norm(vo, axis=-1)
    # Agreement to ~1e-12 of the velocity scale (the route has acos/atan2 round-off).
    assert np.all(np.abs(got - ref).max(axis=-1) <= 1e-12 * scale)


@settings(max_examples=60, deadline=None)
@given(
    st.lists(st.floats(-50, 50), min_size=3, max_size=3),
    st.lists(st.floats(-5, 5), min_size=3, max_size=3),
    st.lists(st.floats(-3, 3), min_size=3, max_size=3),
    st.floats(0.3, 4.0),
)
def test_closed_form_matches_paper_route_hypothesis(d, u, vo, radius):
    d, u, vo = np.array([d]), np.array([u]), np.array([vo])
    r = np.linalg.norm(d)
    speed = np.linalg.norm(u)
    if r <= radius * (1.0 + 1e-9) or speed < 1e-6:
        return  # the paper's route is undefined there (|U| = 0) or not the exterior flow
    c = np.array([[1.0, -2.0, 20.0]])
    ref = paper_route(c + d, vo + u, c, vo, radius)
    got = sphere_flow(c + d, vo + u, c, vo, radius)
    # The paper's acos is ill-conditioned near theta = 0, pi (and theta_EL = 0, pi): its angle
    # error is ~eps / sin(angle), up to ~1.5e-8 rad on the axis itself. The closed form has no
    # such angles; the tolerance is 1e-12 plus the reference's own conditioning error.
    sin_t = np.linalg.norm(np.cross(d[0], u[0])) / (r * speed)
    sin_el = np.hypot(u[0, 0], u[0, 1]) / speed
    cond = 1e-12 + 4e-16 / max(sin_t, 1e-8) + 4e-16 / max(sin_el, 1e-8)
    assert np.abs(got - ref).max() <= cond * (speed + np.linalg.norm(vo) + 1.0)


def test_tangency_on_the_sphere():
    rng = np.random.default_rng(1)
    k = 2000
    radius = rng.uniform(0.5, 5.0, size=(k, 1))
    n = _unit(rng.normal(size=(k, 3)))
    c = rng.normal(scale=10.0, size=(k, 3))
    vo = rng.normal(size=(k, 3))
    u = rng.normal(scale=3.0, size=(k, 3))
    v = sphere_flow(c + n * radius, vo + u, c, vo, radius[:, 0])
    normal = np.einsum("ki,ki->k", v - vo, n)
    # Flow tangency: normal relative velocity zero to 1e-12 |U|.
    assert np.all(np.abs(normal) <= 1e-12 * np.linalg.norm(u, axis=-1))


def test_far_field_tends_to_freestream_as_r_cubed():
    rng = np.random.default_rng(2)
    R = 2.0
    u = np.array([1.3, -0.4, 0.7])
    vo = np.array([0.2, 0.1, -0.3])
    n = _unit(rng.normal(size=(500, 3)))
    for factor in (10.0, 100.0, 1000.0):
        v = sphere_flow(n * R * factor, vo + u, 0.0, vo, R)
        err = np.linalg.norm(v - (vo + u), axis=-1)
        bound = np.linalg.norm(u) * factor**-3
        # |v - v_inf| = (R^3 / 2 r^3) |U| sqrt(1 + 3 cos^2 theta): between 0.5 and 1 times
        # |U| R^3 / r^3 (relative slack 1e-9 for round-off).
        assert np.all(err <= bound * (1.0 + 1e-9))
        assert np.all(err >= 0.5 * bound * (1.0 - 1e-9))


def _fd_jacobian(f, x, h):
    jac = np.empty((*x.shape, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        jac[..., j] = (f(x + e) - f(x - e)) / (2.0 * h)
    return jac  # jac[..., i, j] = d v_i / d x_j


def test_divergence_and_curl_free():
    rng = np.random.default_rng(3)
    R = 1.7
    u = np.array([0.8, 1.1, -0.5])
    vo = np.array([0.3, 0.0, 0.2])
    x = _random_outside(rng, 400, R, 6.0) * 1.05 + R * 0.05 * _unit(rng.normal(size=(400, 3)))
    x = x[np.linalg.norm(x, axis=-1) > 1.02 * R]
    jac = _fd_jacobian(lambda y: sphere_flow(y, vo + u, 0.0, vo, R), x, 1e-5)
    div = np.trace(jac, axis1=-2, axis2=-1)
    curl = np.stack(
        [jac[:, 2, 1] - jac[:, 1, 2], jac[:, 0, 2] - jac[:, 2, 0], jac[:, 1, 0] - jac[:, 0, 1]],
        -1,
    )
    # Central differences, h = 1e-5 m: truncation ~h^2 |U| / R^3, round-off ~1e-16 |U| / h.
    assert np.abs(div).max() <= 1e-7 * np.linalg.norm(u) / R
    assert np.abs(curl).max() <= 1e-7 * np.linalg.norm(u) / R

    # Control: a wrong exponent (R^3 / (2 r^2)) would not be divergence-free.
    def wrong(y):
        d = y
        r = np.linalg.norm(d, axis=-1, keepdims=True)
        n = d / r
        un = (n * u).sum(-1, keepdims=True)
        return vo + u + R**3 / (2 * r**2) * (u - 3 * un * n)

    jw = _fd_jacobian(wrong, x, 1e-5)
    assert np.abs(np.trace(jw, axis1=-2, axis2=-1)).max() > 1e-2


def test_stagnation_points_and_equator_speed():
    rng = np.random.default_rng(4)
    R = 2.0
    for _ in range(20):
        u = rng.normal(scale=2.0, size=3)
        vo = rng.normal(size=3)
        c = rng.normal(scale=5.0, size=3)
        uh = u / np.linalg.norm(u)
        for sgn in (+1.0, -1.0):
            v = sphere_flow(c + sgn * R * uh, vo + u, c, vo, R)
            # Stagnation points at +-R along U: zero relative velocity to 1e-12 |U|.
            assert np.linalg.norm(v - vo) <= 1e-12 * np.linalg.norm(u)
        # Equator (d perpendicular to U, |d| = R): |v_rel| = 1.5 |U| (1e-12 relative).
        perp = _unit(np.cross(uh, rng.normal(size=(50, 3))))
        v = sphere_flow(c + R * perp, vo + u, c, vo, R)
        speed = np.linalg.norm(v - vo, axis=-1)
        assert np.allclose(speed, 1.5 * np.linalg.norm(u), rtol=1e-12, atol=0)
        # ...and it is the maximum over the whole sphere surface.
        n = _unit(rng.normal(size=(2000, 3)))
        s_all = np.linalg.norm(sphere_flow(c + R * n, vo + u, c, vo, R) - vo, axis=-1)
        assert s_all.max() <= 1.5 * np.linalg.norm(u) * (1.0 + 1e-12)


def test_zero_relative_freestream_gives_no_deflection_outside():
    rng = np.random.default_rng(5)
    vo = rng.normal(size=(300, 3))
    c = rng.normal(size=(300, 3))
    p = c + _random_outside(rng, 300, 1.5)
    v = sphere_flow(p, vo, c, vo, 1.5)  # freestream == obstacle velocity
    assert np.array_equal(v, vo)  # exactly: the vehicle simply moves with the obstacle


# ------------------------------------------------------------------------------------------------
# sphere_flow: inside / on the body
# ------------------------------------------------------------------------------------------------


def test_inside_is_bounded_outward_and_finite_including_centre():
    rng = np.random.default_rng(6)
    R, vmin, ramp = 2.0, 0.5, 0.25
    k = 3000
    n = _unit(rng.normal(size=(k, 3)))
    r = rng.uniform(0.0, 1.0, size=(k, 1)) * R
    r[:10] = 0.0  # the exact centre
    d = n * r
    u = rng.normal(scale=2.0, size=(k, 3))
    u[10:20] = 0.0  # |U| = 0 inside
    vo = rng.normal(size=(k, 3))
    v = sphere_flow(d, vo + u, 0.0, vo, R, min_escape_speed=vmin, escape_ramp=ramp)
    assert np.all(np.isfinite(v))
    rel = v - vo
    speed_u = np.linalg.norm(u, axis=-1)
    # Bounded: |v_rel| <= max(1.5 |U|, max(|U|, v_min)) (tangential part <= 1.5 |U|).
    bound = np.maximum(1.5 * speed_u, np.maximum(speed_u, vmin))
    assert np.all(np.linalg.norm(rel, axis=-1) <= bound * (1 + 1e-12))
    # Outward: strictly positive normal component for r < R (normal = +z at r = 0).
    normal = np.where(r[:, 0] > 0, np.einsum("ki,ki->k", rel, n), rel[:, 2])
    assert np.all(normal[r[:, 0] < R] > 0.0)
    # At the centre: v_o + max(|U|, v_min) e_z exactly (deterministic escape upward).
    expect = vo[:10] + np.maximum(speed_u[:10], vmin)[:, None] * np.array([0, 0, 1.0])
    assert np.allclose(v[:10], expect, rtol=0, atol=1e-15)
    # Deeper than the ramp: pure escape along the normal at speed max(|U|, v_min).
    deep = (r[:, 0] > 0) & (r[:, 0] < (1 - ramp) * R)
    expect = vo + np.maximum(speed_u, vmin)[:, None] * n
    assert np.allclose(v[deep], expect[deep], rtol=0, atol=1e-13)


def test_inside_policy_is_continuous_at_the_surface():
    rng = np.random.default_rng(7)
    R = 2.0
    n = _unit(rng.normal(size=(500, 3)))
    u = rng.normal(scale=2.0, size=(500, 3))
    vo = rng.normal(size=(500, 3))
    delta = 1e-9
    v_in = sphere_flow(n * R * (1 - delta), vo + u, 0.0, vo, R)
    v_on = sphere_flow(n * R, vo + u, 0.0, vo, R)
    v_out = sphere_flow(n * R * (1 + delta), vo + u, 0.0, vo, R)
    scale = np.linalg.norm(u, axis=-1) + 0.5
    # A jump of the command at r = R would show as a difference O(|U|); allow 1e-6 of the scale.
    assert np.all(np.linalg.norm(v_in - v_on, axis=-1) <= 1e-6 * scale)
    assert np.all(np.linalg.norm(v_out - v_on, axis=-1) <= 1e-6 * scale)


def test_sphere_flow_broadcasts_vehicles_against_obstacles():
    rng = np.random.default_rng(8)
    P = rng.normal(scale=4.0, size=(8, 1, 3))
    V = rng.normal(size=(8, 1, 3))
    O = rng.normal(scale=4.0, size=(1, 10, 3))
    VO = rng.normal(size=(1, 10, 3))
    radii = rng.uniform(0.5, 3.0, size=(1, 10))
    got = sphere_flow(P, V, O, VO, radii)
    assert got.shape == (8, 10, 3)
    for i in range(8):
        for j in range(10):
            one = sphere_flow(P[i, 0], V[i, 0], O[0, j], VO[0, j], radii[0, j])
            assert np.allclose(got[i, j], one, rtol=0, atol=1e-14)
    # scalar radius
    assert sphere_flow(P, V, O, VO, 2.0).shape == (8, 10, 3)
    # operator form agrees with the direct form (inside points included)
    F, e, inside = sphere_operator(P - O, radii)
    u = V - VO
    speed = np.maximum(np.linalg.norm(u, axis=-1), 0.5)
    via_op = VO + (F @ u[..., None])[..., 0] + speed[..., None] * e
    assert inside.any()
    assert np.allclose(via_op, got, rtol=0, atol=1e-13)


def test_single_point_against_several_radii_inside_and_at_centre():
    # One position (3,) against radii (3,): the output takes the radii's shape (3, 3).
    v = sphere_flow([0.1, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 1, 3])
    assert v.shape == (3, 3)
    assert np.allclose(v, [[1.0, 0.0, 0.0]] * 3, rtol=0, atol=1e-15)  # deep inside: along +x
    v0 = sphere_flow([0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.5, 3])
    assert np.allclose(v0, [[0.0, 0.0, 1.0]] * 2, rtol=0, atol=1e-15)  # centre: straight up


def test_bad_escape_ramp_rejected():
    with pytest.raises(ValueError):
        sphere_flow([0.1, 0, 0], [1, 0, 0], [0, 0, 0], [0, 0, 0], 1.0, escape_ramp=0.0)


# ------------------------------------------------------------------------------------------------
# Obstacle sets and gains
# ------------------------------------------------------------------------------------------------


def test_obstacle_set_constructors():
    s = ObstacleSet.spheres([[0, 0, 0], [1, 2, 3]], [0, 0, 0], [1.0, 2.0])
    assert len(s) == 2 and s.is_sphere.all()
    assert np.array_equal(s.semi_axes, [[1, 1, 1], [2, 2, 2]])
    assert np.array_equal(s.bounding_radius, [1.0, 2.0])
    e = ObstacleSet.ellipsoids([[5, 0, 0]], [[0, 1, 0]], [[3, 2, 1]], ids=[7])
    assert len(e) == 1 and not e.is_sphere.any() and e.ids[0] == 7
    both = ObstacleSet.concat(s, e)
    assert len(both) == 3 and both.bounding_radius[2] == 3.0
    assert len(ObstacleSet.empty()) == 0
    perm = both.take([2, 0, 1])
    assert np.array_equal(perm.ids, both.ids[[2, 0, 1]])


def test_gains_validation():
    FlowGains()
    for bad in (
        {"k_h": -1.0},
        {"buffer_m": -0.1},
        {"sensing_radius_m": 0.0},
        {"escape_ramp": 1.5},
        {"min_escape_speed_mps": 0.0},
        {"ellipsoid_model": "potato"},
        {"k_h": float("nan")},
    ):
        with pytest.raises(ValueError):
            FlowGains(**bad)


# ------------------------------------------------------------------------------------------------
# induced_velocity
# ------------------------------------------------------------------------------------------------


def test_empty_obstacles_and_default_freestream():
    p = np.zeros((3, 3))
    v = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    vd = np.array([[2.0, 0, 0]] * 3)
    res = induced_velocity(p, v, vd, ObstacleSet.empty(), FlowGains(k_h=2.0))
    assert isinstance(res, FlowResult)
    assert np.array_equal(res.velocity, vd)
    assert np.allclose(res.force, 2.0 * (vd - v))
    assert res.active.shape == (3, 0)
    lit = induced_velocity(p, v, None, ObstacleSet.empty())
    assert np.array_equal(lit.velocity, v)  # Algorithm 1 literally: v_inf = v_i


def test_single_obstacle_equals_sphere_flow_and_force():
    rng = np.random.default_rng(9)
    gains = FlowGains(k_h=0.7)
    n_closing = 0
    for _ in range(60):
        c = rng.normal(scale=3.0, size=(1, 3))
        vo = rng.normal(size=(1, 3))
        p = c + _random_outside(rng, 1, 2.0, 2.0)  # 2 < r < 4: always inside the sensing range
        vd = rng.normal(scale=2.0, size=(1, 3))
        vi = rng.normal(size=(1, 3))
        res = induced_velocity(p, vi, vd, ObstacleSet.spheres(c, vo, 1.0), gains)
        closing = np.dot((vd - vo)[0], (p - c)[0]) < 0
        n_closing += closing
        expect = sphere_flow(p, vd, c, vo, 2.0) if closing else vd
        assert res.active[0, 0] == closing
        assert np.allclose(res.velocity, expect, rtol=0, atol=1e-13)
        assert np.allclose(res.force, 0.7 * (expect - vi), rtol=0, atol=1e-13)
        assert np.isclose(res.deflection[0], np.linalg.norm(expect - vd), rtol=0, atol=1e-13)
    assert 15 < n_closing < 45


def test_sensing_gate_horizontal_and_vertical():
    obs = ObstacleSet.spheres([[0.0, 0.0, 20.0]], [[0.0, 0.0, 0.0]], 1.0)
    vd = np.array([[-1.0, 0.0, 0.0]])  # closing on the obstacle from +x
    g = FlowGains()
    # Horizontal distance from the vehicle to the obstacle surface 9.5 m (in) vs 10.5 m (out).
    for surf, seen in ((9.5, True), (10.5, False)):
        p = np.array([[1.0 + surf, 0.3, 20.0]])
        res = induced_velocity(p, vd, vd, obs, g)
        assert res.active[0, 0] == seen
        if seen:
            assert res.deflection[0] > 1e-5  # a real (small) deflection: R^3/r^3 ~ 1e-2
        else:
            assert np.array_equal(res.velocity, vd)
    # Vertical distance beyond the surface 2.5 m (in) vs 3.5 m (out), horizontally close.
    vdz = np.array([[0.0, 0.0, -1.0]])
    for dz, seen in ((2.5, True), (3.5, False)):
        p = np.array([[0.5, 0.0, 20.0 + 1.0 + dz]])
        res = induced_velocity(p, vdz, vdz, obs, g)
        assert res.active[0, 0] == seen
        if seen:
            assert res.deflection[0] > 1e-3
        else:
            assert np.array_equal(res.velocity, vdz)


def test_receding_obstacle_has_no_effect():
    obs = ObstacleSet.spheres([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 1.0)
    p = np.array([[3.0, 0.5, 0.0]])
    vd = np.array([[1.0, 0.0, 0.0]])  # moving away: r_col = +3 > 0
    res = induced_velocity(p, vd, vd, obs, FlowGains())
    assert not res.active.any() and np.array_equal(res.velocity, vd)
    # An obstacle moving away faster than the vehicle approaches it is also receding.
    obs2 = ObstacleSet.spheres([[0.0, 0.0, 0.0]], [[-2.0, 0.0, 0.0]], 1.0)
    vd2 = np.array([[-1.0, 0.0, 0.0]])
    res = induced_velocity(p, vd2, vd2, obs2, FlowGains())
    assert not res.active.any() and np.array_equal(res.velocity, vd2)


def _random_scene(rng, n_veh, n_obs, ellipsoids=True):
    p = rng.uniform(-6, 6, size=(n_veh, 3))
    p[:, 2] = rng.uniform(-1, 1, size=n_veh)
    vd = np.tile([1.5, 0.0, 0.0], (n_veh, 1)) + rng.normal(scale=0.5, size=(n_veh, 3))
    vi = vd + rng.normal(scale=0.3, size=(n_veh, 3))
    n_sph = n_obs // 2 if ellipsoids else n_obs
    c = rng.uniform(-6, 6, size=(n_obs, 3))
    c[:, 2] = rng.uniform(-2, 2, size=n_obs)
    vo = rng.normal(scale=0.5, size=(n_obs, 3))
    sph = ObstacleSet.spheres(c[:n_sph], vo[:n_sph], rng.uniform(0.3, 1.5, size=n_sph))
    if not ellipsoids:
        return p, vi, vd, sph
    m = n_obs - n_sph
    ell = ObstacleSet.ellipsoids(
        c[n_sph:],
        vo[n_sph:],
        rng.uniform(0.3, 2.0, size=(m, 3)),
        Rotation.random(m, random_state=int(rng.integers(1 << 30))).as_matrix(),
        ids=np.arange(n_sph, n_obs),
    )
    return p, vi, vd, ObstacleSet.concat(sph, ell)


def reference_loop(p, vi, vd, obs, g):
    """Slow per-pair implementation of the documented law (independent of the vectorised code)."""
    n, m = len(p), len(obs)
    out = np.empty((n, 3))
    active = np.zeros((n, m), dtype=bool)
    for i in range(n):
        info = []
        for j in range(m):
            d = p[i] - obs.position[j]
            b = obs.semi_axes[j].max()
            sensed = (np.hypot(d[0], d[1]) - b <= g.sensing_radius_m) and (
                abs(d[2]) - b <= g.sensing_half_height_m
            )
            if obs.is_sphere[j]:
                inside = float(d @ d) < (b + g.buffer_m) ** 2
            else:
                x = obs.rotation[j].T @ d
                inside = float(((x / (obs.semi_axes[j] + g.buffer_m)) ** 2).sum()) < 1.0
            clearance = np.sqrt(d @ d) - (b + g.buffer_m)
            if sensed or inside:
                key = (-clearance, *obs.position[j][::-1])  # farthest first; ties by z, y, x
                info.append((key, j, sensed, inside))
        # lexsort order: primary -clearance ascending, then x, y, z ascending
        info.sort(key=lambda t: (t[0][0], t[0][3], t[0][2], t[0][1]))
        v = vd[i].copy()
        for _, j, sensed, inside in info:
            u = v - obs.velocity[j]
            d = p[i] - obs.position[j]
            ok = (sensed and u @ d < 0 and u @ u >= g.min_freestream_mps**2) or inside
            if not ok:
                continue
            active[i, j] = True
            kw = {"min_escape_speed": g.min_escape_speed_mps, "escape_ramp": g.escape_ramp}
            if obs.is_sphere[j]:
                R = obs.semi_axes[j, 0] + g.buffer_m
                r = np.sqrt(d @ d)
                if r > R:  # textbook formula, written out again
                    nn = d / r
                    v = obs.velocity[j] + u + R**3 / (2 * r**3) * (u - 3 * (u @ nn) * nn)
                else:
                    v = sphere_flow(p[i], v, obs.position[j], obs.velocity[j], R, **kw)
            elif g.ellipsoid_model == "lamb":
                v = ellipsoid_flow(
                    p[i],
                    v,
                    obs.position[j],
                    obs.velocity[j],
                    obs.semi_axes[j] + g.buffer_m,
                    obs.rotation[j],
                    **kw,
                )
            else:
                v = rankine_flow(
                    p[i],
                    v,
                    obs.position[j],
                    obs.velocity[j],
                    obs.semi_axes[j] + g.buffer_m,
                    obs.rotation[j],
                    **kw,
                )
        out[i] = v
    return out, active


@pytest.mark.parametrize("model", ["lamb", "rankine"])
def test_matches_slow_reference_loop(model):
    rng = np.random.default_rng(10)
    g = FlowGains(ellipsoid_model=model)
    n_active = 0
    for _ in range(6):
        p, vi, vd, obs = _random_scene(rng, 7, 6)
        res = induced_velocity(p, vi, vd, obs, g)
        ref, act = reference_loop(p, vi, vd, obs, g)
        assert np.array_equal(res.active, act)
        assert np.allclose(res.velocity, ref, rtol=0, atol=1e-11)
        n_active += int(act.sum())
    assert n_active > 20  # the scenes really exercise the chain


def test_independent_of_obstacle_input_order():
    rng = np.random.default_rng(11)
    g = FlowGains()
    for _ in range(10):
        p, vi, vd, obs = _random_scene(rng, 8, 8)
        base = induced_velocity(p, vi, vd, obs, g)
        perm = rng.permutation(len(obs))
        res = induced_velocity(p, vi, vd, obs.take(perm), g)
        assert np.allclose(res.velocity, base.velocity, rtol=0, atol=1e-15)
        assert np.array_equal(res.active, base.active[:, perm])
    # Exact distance tie (vehicle midway between two equal spheres): still order-independent.
    obs = ObstacleSet.spheres([[0.0, 2.6, 0.0], [0.0, -2.6, 0.0]], [[0, 0, 0], [0.0, 0, 0]], 1.0)
    p = np.array([[-2.5, 0.0, 0.0]])
    vd = np.array([[2.0, 0.3, 0.1]])
    a = induced_velocity(p, vd, vd, obs)
    b = induced_velocity(p, vd, vd, obs.take([1, 0]))
    assert a.active.all()
    assert np.array_equal(a.velocity, b.velocity)


def test_nearest_obstacle_applied_last_gets_exact_tangency():
    rng = np.random.default_rng(12)
    for _ in range(20):
        # vehicle on the buffered surface of sphere A, sphere B farther away, both closing
        n = _unit(np.array([-1.0, rng.normal(scale=0.5), rng.normal(scale=0.3)]))
        ca = np.zeros(3)
        p = ca + 2.0 * n
        cb = p + np.array([4.0, rng.uniform(-2, 2), rng.uniform(-1, 1)])
        obs = ObstacleSet.spheres([cb, ca], [[0, 0, 0], [0.0, 0, 0]], 1.0)
        vd = np.array([[1.5, 0.0, 0.0]])
        res = induced_velocity(p[None], vd, vd, obs)
        assert res.active.all()
        assert list(res.order[0]) == [0, 1]  # B (farther) first, A (nearest) last
        # Tangency holds exactly on the nearest obstacle A (relative normal velocity 1e-12).
        assert abs(res.velocity[0] @ n) <= 1e-12 * np.linalg.norm(vd)


def test_nan_obstacle_row_does_not_poison_and_edge_inputs_are_finite():
    obs = ObstacleSet.spheres(
        [[0.0, 0.0, 0.0], [np.nan, 0.0, 0.0], [5.0, 0.0, 0.0]],
        [[0.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, np.nan, 0.0]],
        1.0,
    )
    clean = obs.take([0])
    p = np.array([[-3.0, 0.2, 0.0], [0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [-4.0, 0.0, 0.0]])
    vd = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    res = induced_velocity(p, vd, vd, obs)
    ref = induced_velocity(p, vd, vd, clean)
    assert np.all(np.isfinite(res.velocity)) and np.all(np.isfinite(res.force))
    assert np.array_equal(res.velocity, ref.velocity)
    assert not res.active[:, 1:].any()
    # Vehicle at the obstacle centre (r = 0): escape straight up at max(|U|, v_min).
    assert np.allclose(res.velocity[1], [0.0, 0.0, 1.0], rtol=0, atol=1e-15)
    # |U| = 0, inside the buffer: escape outward at the minimum escape speed (0.5 m/s deep in).
    assert res.active[2, 0] and np.allclose(res.velocity[2], [0.5, 0.0, 0.0], atol=1e-15)
    # |U| = 0, outside: nothing to avoid, no deflection.
    assert not res.active[3].any() and np.array_equal(res.velocity[3], [0.0, 0.0, 0.0])
    # ellipsoid centre and surface, |U| = 0 and not
    e = ObstacleSet.ellipsoids([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], [[3.0, 1.0, 0.5]])
    pe = np.array([[0.0, 0.0, 0.0], [4.0, 0.0, 0.0], [0.0, 0.0, 1.5]])
    for v in (np.zeros((3, 3)), np.tile([-1.0, 0.0, 0.0], (3, 1))):
        for model in ("lamb", "rankine"):
            r = induced_velocity(pe, v, v, e, FlowGains(ellipsoid_model=model))
            assert np.all(np.isfinite(r.velocity))


def test_min_freestream_policy():
    obs = ObstacleSet.spheres([[0.0, 0.0, 0.0]], [[0.01, 0.0, 0.0]], 1.0)  # creeping obstacle
    g = FlowGains(min_freestream_mps=0.05)
    p = np.array([[2.5, 0.3, 0.0]])  # outside the buffer (R = 2), in front of the obstacle
    hover = np.zeros((1, 3))
    res = induced_velocity(p, hover, hover, obs, g)
    # |U| = 0.01 < 0.05: skipped (its direction is noise-dominated), no deflection.
    assert not res.active.any() and np.array_equal(res.velocity, hover)
    # With the threshold at 0 the same slow closing IS deflected (linear in |U|, tiny).
    res0 = induced_velocity(p, hover, hover, obs, FlowGains(min_freestream_mps=0.0))
    assert res0.active.all() and 0 < res0.deflection[0] < 0.01
    # Inside the buffer the escape still applies, whatever |U|.
    p_in = np.array([[1.2, 0.0, 0.0]])
    res_in = induced_velocity(p_in, hover, hover, obs, g)
    assert res_in.active.all()
    assert res_in.velocity[0, 0] - 0.01 >= g.min_escape_speed_mps * (1 - 1e-12)


def test_many_vehicles_point_mass_between_two_close_spheres_keeps_clearance():
    """Perfect tracking (velocity = v_h), explicit Euler, dt = 0.01 s, R_d = 1, eps = 1."""
    dt = 0.01
    ys = np.linspace(-4.0, 4.0, 17)
    starts = np.array([[-12.0, y, z] for y in ys for z in (0.0, 0.7)])
    for gap, vobs in ((1.75, None), (2.0, [[-0.75, 0.0, 0.0], [0.0, 0.3, 0.0]]), (2.5, None)):
        c0 = np.array([[0.0, gap, 0.0], [0.0, -gap, 0.0]])
        vo = np.zeros((2, 3)) if vobs is None else np.array(vobs)
        p = starts.copy()
        vd = np.tile([2.0, 0.0, 0.0], (len(p), 1))
        v = vd.copy()
        cmin = np.inf
        for k in range(1400):
            c = c0 + vo * k * dt
            res = induced_velocity(p, v, vd, ObstacleSet.spheres(c, vo, 1.0))
            v = res.velocity
            p = p + v * dt
            c = c0 + vo * (k + 1) * dt
            cmin = min(cmin, (np.linalg.norm(p[:, None] - c[None], axis=-1) - 1.0).min())
        # Clearance to both R_d surfaces stays positive (measured: 0.745, 1.004, 1.008 m);
        # asserted > 0.2 m, a 0.5 m margin below the smallest measured value.
        assert cmin > 0.2, (gap, cmin)
        assert p[:, 0].min() > 5.0  # everybody got past (no stall at these gaps)


def _fly_point_mass(k_h, speed, literal, raw_interior=False, m=1.023, dt=0.01):
    """The scenario of paper note 17: static sphere R_d = 1, eps = 1, offset 0.1 m from head-on.

    Force f_h only, a = f_h / m, semi-implicit Euler at 100 Hz (velocity then position), start
    15 m upstream (outside the sensing range) at the reference velocity. Returns the minimum
    distance to the R_d surface.
    """
    obs = ObstacleSet.spheres([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 1.0)
    g = FlowGains(k_h=k_h)
    p = np.array([[-15.0, 0.1, 0.0]])
    vd = np.array([[speed, 0.0, 0.0]])
    v = vd.copy()
    dmin = np.inf
    for _ in range(3000):
        vinf = v if literal else vd
        if raw_interior:
            # The paper's formula everywhere (unbounded inside the buffer), gated as Algorithm 1.
            d = p[0]
            r = np.linalg.norm(d)
            u = vinf[0]
            vh = vinf.copy()
            if u @ d < 0 and np.hypot(d[0], d[1]) - 1 <= 10 and abs(d[2]) - 1 <= 3:
                n = d / r
                vh[0] = u + 8.0 / (2 * r**3) * (u - 3 * (u @ n) * n)
            f = k_h * (vh - v)
        else:
            f = induced_velocity(p, v, None if literal else vd, obs, g).force
        v = v + f / m * dt
        p = p + v * dt
        dmin = min(dmin, np.linalg.norm(p[0]) - 1.0)
        if p[0, 0] > 15.0:
            break
    return dmin


def test_paper_note_17_gain_problem():
    # This module (bounded interior policy). Measured: K_h = 3, 2 m/s: 1.415 m (literal),
    # 0.902 m (reference); K_h = 0.3, 2 m/s, literal: -0.798 m (collision).
    assert _fly_point_mass(3.0, 2.0, literal=False) > 0.5
    assert _fly_point_mass(3.0, 2.0, literal=True) > 0.5
    d_lit = _fly_point_mass(0.3, 2.0, literal=True)
    assert d_lit < 0.0  # the paper's gain, Algorithm 1 literally: a collision
    assert d_lit == pytest.approx(-0.798, abs=0.02)
    # The paper's unbounded formula inside the buffer reproduces the figures of paper note 17
    # (-0.18 m and 0.02 m at 2 m/s; 0.13 m and 0.32 m at 1 m/s) within 0.01 m.
    assert _fly_point_mass(0.3, 2.0, True, raw_interior=True) == pytest.approx(-0.18, abs=0.01)
    assert _fly_point_mass(0.3, 2.0, False, raw_interior=True) == pytest.approx(0.02, abs=0.01)
    assert _fly_point_mass(0.3, 1.0, True, raw_interior=True) == pytest.approx(0.13, abs=0.01)
    assert _fly_point_mass(0.3, 1.0, False, raw_interior=True) == pytest.approx(0.32, abs=0.01)

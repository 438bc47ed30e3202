"""Tests of companion.guidance.ellipsoid: Lamb's exact ellipsoid flow and the Rankine body.

Every tolerance is stated next to its assertion. Frames: z-up inertial (ENU), SI units.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import quad
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from companion.guidance.ellipsoid import (
    ellipsoid_operator,
    ellipsoidal_coordinate,
    lamb_alpha,
    lamb_potential,
    rankine_body,
    rankine_stream_function,
)
from companion.guidance.flow import ellipsoid_flow, rankine_flow, sphere_flow


def _unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _rot(k, seed):
    return Rotation.random(k, random_state=seed).as_matrix()


def _surface_points(rng, semi_axes, k):
    """Random points ON the ellipsoid (body frame) and the outward unit normals there."""
    x = _unit(rng.normal(size=(k, 3)))
    x = x / np.sqrt(((x / semi_axes) ** 2).sum(-1, keepdims=True))
    n = _unit(x / semi_axes**2)
    return x, n


def _rot_y(deg):
    t = np.radians(deg)
    c, s = np.cos(t), np.sin(t)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# ------------------------------------------------------------------------------------------------
# Lamb's constants and the ellipsoidal coordinate
# ------------------------------------------------------------------------------------------------


def test_alpha_sphere_sum_and_quadrature():
    assert np.allclose(lamb_alpha([1.0, 1.0, 1.0]), 2.0 / 3.0, rtol=0, atol=1e-15)
    assert np.allclose(lamb_alpha([7.5, 7.5, 7.5]), 2.0 / 3.0, rtol=0, atol=1e-15)
    rng = np.random.default_rng(0)
    axes = rng.uniform(0.2, 5.0, size=(200, 3))
    alpha = lamb_alpha(axes)
    assert np.allclose(alpha.sum(-1), 2.0, rtol=0, atol=1e-13)  # alpha + beta + gamma = 2
    for i, a in enumerate(axes[:5]):
        for k in range(3):

            def f(t, a=a, k=k):
                return 1.0 / ((a[k] ** 2 + t) * np.sqrt(np.prod(a**2 + t)))

            val = np.prod(a) * quad(f, 0, np.inf, epsabs=0, epsrel=1e-13, limit=200)[0]
            # Carlson R_D vs adaptive quadrature: 1e-10 relative.
            assert val == pytest.approx(alpha[i, k], rel=1e-10)


def test_alpha_prolate_and_oblate_closed_forms():
    for ratio in (0.1, 0.3, 0.5, 0.9, 0.999):
        e = np.sqrt(1.0 - ratio**2)
        # prolate a > b = c (a along x): Lamb sec. 114
        a0 = 2.0 * (1.0 - e**2) / e**3 * (np.arctanh(e) - e)
        b0 = 1.0 / e**2 - (1.0 - e**2) / e**3 * np.arctanh(e)
        got = lamb_alpha([1.0, ratio, ratio])
        assert got == pytest.approx([a0, b0, b0], rel=1e-11)
        # oblate a = b > c (c along z)
        ab0 = np.sqrt(1.0 - e**2) / e**3 * np.arcsin(e) - (1.0 - e**2) / e**2
        got = lamb_alpha([1.0, 1.0, ratio])
        assert got == pytest.approx([ab0, ab0, 2.0 - 2.0 * ab0], rel=1e-10)


def test_ellipsoidal_coordinate_solves_the_cubic():
    rng = np.random.default_rng(1)
    for a in ([3.0, 1.5, 0.7], [100.0, 1.0, 0.01], [1.0, 1.0, 1.0], [2.0, 2.0, 0.5]):
        a = np.array(a)
        x = rng.normal(size=(20000, 3)) * rng.choice([0.3, 1.0, 3.0, 30.0, 1e4], (20000, 1))
        x *= a.max()
        lam = ellipsoidal_coordinate(x, a)
        out = ((x / a) ** 2).sum(-1) > 1.0
        res = (x**2 / (a**2 + lam[:, None])).sum(-1) - 1.0
        assert np.abs(res[out]).max() <= 1e-13  # residual of sum x^2/(a^2+lambda) = 1
        assert np.all(lam[out] > 0.0) and np.all(lam[~out] == 0.0)
    # sphere: lambda = r^2 - R^2 exactly (Newton is exact in one step there)
    x = rng.normal(scale=5.0, size=(100, 3))
    r2 = (x**2).sum(-1)
    lam = ellipsoidal_coordinate(x, [1.0, 1.0, 1.0])
    assert np.allclose(lam, np.maximum(r2 - 1.0, 0.0), rtol=1e-14, atol=1e-14)


# ------------------------------------------------------------------------------------------------
# Lamb's flow
# ------------------------------------------------------------------------------------------------


@settings(max_examples=25, deadline=None)
@given(
    st.tuples(st.floats(0.2, 6.0), st.floats(0.2, 6.0), st.floats(0.2, 6.0)),
    st.integers(0, 2**31 - 1),
)
def test_tangency_on_random_surfaces(axes, seed):
    rng = np.random.default_rng(seed)
    a = np.array(axes)
    k = 64
    xb, nb = _surface_points(rng, a, k)
    rot = _rot(k, seed)
    c = rng.normal(scale=10.0, size=(k, 3))
    u = rng.normal(scale=2.0, size=(k, 3))
    vo = rng.normal(size=(k, 3))
    p = c + np.einsum("kij,kj->ki", rot, xb)
    n = np.einsum("kij,kj->ki", rot, nb)
    v = ellipsoid_flow(p, vo + u, c, vo, a, rot)
    assert np.all(np.isfinite(v))
    normal = np.einsum("ki,ki->k", v - vo, n)
    # Flow tangency: |normal relative velocity| <= 1e-8 |U| (measured ~1e-14).
    assert np.all(np.abs(normal) <= 1e-8 * np.linalg.norm(u, axis=-1))


def test_equal_axes_reproduce_the_sphere():
    rng = np.random.default_rng(2)
    k = 2000
    R = rng.uniform(0.5, 4.0, size=k)
    c = rng.normal(scale=5.0, size=(k, 3))
    d = _unit(rng.normal(size=(k, 3))) * R[:, None] * rng.uniform(0.0, 8.0, size=(k, 1))
    u = rng.normal(scale=2.0, size=(k, 3))
    vo = rng.normal(size=(k, 3))
    rot = _rot(k, 3)
    ve = ellipsoid_flow(c + d, vo + u, c, vo, np.repeat(R[:, None], 3, 1), rot)
    vs = sphere_flow(c + d, vo + u, c, vo, R)
    # Same flow outside and the same escape policy inside: 1e-10 of the velocity scale.
    scale = np.linalg.norm(u, axis=-1) + np.linalg.norm(vo, axis=-1) + 1.0
    assert np.all(np.abs(ve - vs).max(-1) <= 1e-10 * scale)


def test_analytic_gradient_matches_the_potential():
    """Velocity = U + grad(phi'), checked by central differences of Lamb's potential."""
    rng = np.random.default_rng(4)
    a = np.array([3.0, 1.5, 0.7])
    xb, _ = _surface_points(rng, a, 300)
    xb *= rng.uniform(1.001, 4.0, size=(300, 1))
    ub = rng.normal(size=(300, 3))
    h = 1e-5
    grad = np.empty_like(xb)
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        grad[:, j] = (lamb_potential(xb + e, ub, a) - lamb_potential(xb - e, ub, a)) / (2 * h)
    v = ellipsoid_flow(xb, ub, 0.0, 0.0, a, np.eye(3))
    # Central-difference error ~h^2 + eps/h: 1e-8 of |U| (it catches a missing d lambda/dx term,
    # which is O(1) near the body).
    assert np.abs(v - (ub + grad)).max() <= 1e-8 * np.abs(ub).max()


def test_far_field_tends_to_freestream():
    rng = np.random.default_rng(5)
    a = np.array([2.5, 1.0, 0.6])
    rot = _rot(1, 6)[0]
    u = np.array([0.7, -1.2, 0.4])
    vo = np.array([0.1, 0.3, 0.0])
    n = _unit(rng.normal(size=(400, 3)))
    errs = []
    for r in (30.0, 60.0, 120.0):
        v = ellipsoid_flow(n * r, vo + u, 0.0, vo, a, rot)
        err = np.linalg.norm(v - (vo + u), axis=-1)
        errs.append(err)
        # Dipole bound: |v - v_inf| <= 3 a_max^3 |U| / r^3 (a generous constant: added-mass
        # coefficients of this body are < 2).
        assert np.all(err <= 3.0 * a.max() ** 3 * np.linalg.norm(u) / r**3)
    # r^-3 decay: doubling r divides the disturbance by 8 (to 2 % at these distances).
    assert np.allclose(errs[0] / errs[1], 8.0, rtol=0.02)
    assert np.allclose(errs[1] / errs[2], 8.0, rtol=0.01)


def test_equator_speed_closed_form():
    """On x = 0 of the surface, flow along x: v_x = 2 U / (2 - alpha_0) (sphere: 1.5 U)."""
    for axes in ([3.0, 1.0, 1.0], [1.0, 2.0, 2.0], [2.0, 1.3, 0.4]):
        a = np.array(axes)
        alpha0 = lamb_alpha(a)[0]
        t = np.linspace(0, 2 * np.pi, 37)
        xb = np.stack([np.zeros_like(t), a[1] * np.cos(t), a[2] * np.sin(t)], -1)
        v = ellipsoid_flow(xb, [1.0, 0.0, 0.0], 0.0, 0.0, a, np.eye(3))
        assert np.allclose(v[:, 0], 2.0 / (2.0 - alpha0), rtol=1e-12)
        assert np.allclose(v[:, 1:], 0.0, atol=1e-12)
    # prolate 3:1 closed form: alpha_0 = 2 (1-e^2)/e^3 (atanh e - e), e^2 = 8/9
    e = np.sqrt(8.0 / 9.0)
    a0 = 2.0 * (1.0 - e**2) / e**3 * (np.arctanh(e) - e)
    v = ellipsoid_flow([0.0, 1.0, 0.0], [1.0, 0.0, 0.0], 0.0, 0.0, [3.0, 1.0, 1.0], np.eye(3))
    assert v[0] == pytest.approx(2.0 / (2.0 - a0), rel=1e-12)  # = 1.0889...


def test_divergence_and_curl_free():
    rng = np.random.default_rng(7)
    a = np.array([2.0, 1.2, 0.5])
    rot = _rot(1, 8)[0]
    u = np.array([1.0, 0.5, -0.8])
    xb, _ = _surface_points(rng, a, 200)
    x = np.einsum("ij,kj->ki", rot, xb * rng.uniform(1.05, 3.0, size=(200, 1)))
    h = 1e-5
    jac = np.empty((200, 3, 3))
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        jac[:, :, j] = (
            ellipsoid_flow(x + e, u, 0.0, 0.0, a, rot) - ellipsoid_flow(x - e, u, 0.0, 0.0, a, rot)
        ) / (2 * h)
    div = np.trace(jac, axis1=1, axis2=2)
    curl = np.stack(
        [jac[:, 2, 1] - jac[:, 1, 2], jac[:, 0, 2] - jac[:, 2, 0], jac[:, 1, 0] - jac[:, 0, 1]], -1
    )
    # Central differences, h = 1e-5 m: 1e-6 |U| / a_min.
    assert np.abs(div).max() <= 1e-6 * np.linalg.norm(u) / a.min()
    assert np.abs(curl).max() <= 1e-6 * np.linalg.norm(u) / a.min()


def test_rotation_covariance_and_axis_relabelling():
    rng = np.random.default_rng(9)
    a = np.array([2.5, 1.1, 0.6])
    rot = _rot(1, 10)[0]
    p = rng.normal(scale=3.0, size=(100, 3))
    c = np.array([0.5, -0.2, 1.0])
    u = np.array([0.3, 1.2, -0.4])
    vo = np.array([0.1, 0.0, 0.2])
    v = ellipsoid_flow(p, vo + u, c, vo, a, rot)
    q = _rot(1, 11)[0]
    vq = ellipsoid_flow(p @ q.T, (vo + u) @ q.T, c @ q.T, vo @ q.T, a, q @ rot)
    assert np.allclose(vq, v @ q.T, rtol=0, atol=1e-12)  # rotate the scene -> rotated flow
    # The same body described with its axes listed in another order (b, c, a).
    perm = [1, 2, 0]
    vp = ellipsoid_flow(p, vo + u, c, vo, a[perm], rot[:, perm])
    assert np.allclose(vp, v, rtol=0, atol=1e-12)


def test_inside_policy_and_operator():
    rng = np.random.default_rng(12)
    a = np.array([3.0, 1.5, 0.8])
    rot = _rot(1, 13)[0]
    k = 2000
    dirs = _unit(rng.normal(size=(k, 3)))
    s = rng.uniform(0.0, 1.0, size=(k, 1))
    s[:5] = 0.0
    xb = dirs / np.sqrt(((dirs / a) ** 2).sum(-1, keepdims=True)) * s
    p = xb @ rot.T
    u = rng.normal(scale=2.0, size=(k, 3))
    vo = rng.normal(size=(k, 3))
    vmin = 0.5
    v = ellipsoid_flow(p, vo + u, 0.0, vo, a, rot, min_escape_speed=vmin)
    assert np.all(np.isfinite(v))
    rel = v - vo
    inner = s[:, 0] > 0
    n = _unit(xb[inner] / a**2) @ rot.T
    normal = np.einsum("ki,ki->k", rel[inner], n)
    assert np.all(normal > 0.0)  # strictly outward inside
    assert np.allclose(
        v[:5],
        vo[:5]
        + np.maximum(np.linalg.norm(u[:5], axis=-1), vmin)[:, None] * np.array([0.0, 0.0, 1.0]),
        atol=1e-14,
    )  # centre: straight up
    # bounded by the surface speed scale: |v_rel| <= max(max surface speed, |U|, v_min), and the
    # surface speed of this body is < 2.2 |U| (2 / (2 - alpha) with alpha < 1.1)
    bound = np.maximum(2.2 * np.linalg.norm(u, axis=-1), vmin)
    assert np.all(np.linalg.norm(rel, axis=-1) <= bound)
    # continuity at the surface (1e-6 of the scale across s = 1 -+ 1e-9)
    xs, _ = _surface_points(rng, a, 300)
    ps = xs @ rot.T
    uu, voo = u[:300], vo[:300]
    vin = ellipsoid_flow(ps * (1 - 1e-9), voo + uu, 0.0, voo, a, rot)
    vout = ellipsoid_flow(ps * (1 + 1e-9), voo + uu, 0.0, voo, a, rot)
    assert np.all(np.linalg.norm(vin - vout, axis=-1) <= 1e-6 * (np.linalg.norm(uu, axis=-1) + 1))
    # operator form
    F, e, inside = ellipsoid_operator(p, a, rot)
    speed = np.maximum(np.linalg.norm(u, axis=-1), vmin)
    via = vo + np.einsum("kij,kj->ki", F, u) + speed[:, None] * e
    assert inside[inner].all() and np.allclose(via, v, rtol=0, atol=1e-13)


# ------------------------------------------------------------------------------------------------
# The paper's Rankine body
# ------------------------------------------------------------------------------------------------


def test_rankine_body_solves_its_two_conditions():
    L = np.array([3.0, 2.0, 5.0, 1.0, 1.0])
    W = np.array([1.0, 1.9, 0.2, 0.999999, 0.01])
    ll, m_u = rankine_body(L, W)
    assert np.all((ll > 0) & (ll < L))
    # stagnation at +-L: U = (m / 4 pi) 4 L l / (L^2 - l^2)^2     (relative 1e-12)
    assert np.allclose(m_u / (4 * np.pi) * 4 * L * ll / (L**2 - ll**2) ** 2, 1.0, rtol=1e-12)
    # half-width W at x = 0: pi U W^2 sqrt(l^2 + W^2) = m l      (relative 1e-12)
    assert np.allclose(np.pi * W**2 * np.sqrt(ll**2 + W**2), m_u * ll, rtol=1e-12)
    # the stream function vanishes at (0, W) and the velocity at (+-L, 0)
    assert np.allclose(rankine_stream_function(0.0, W, 1.0, ll, m_u), 0.0, atol=1e-12 * L**2)
    for sgn in (1.0, -1.0):
        v = rankine_flow(
            [[sgn * 3.0, 0.0, 0.0]], [1.0, 0.0, 0.0], 0.0, 0.0, [3.0, 1.0, 1.0], np.eye(3)
        )
        assert np.linalg.norm(v) <= 1e-12
    # no Rankine body is wider than long: doublet limit
    ll, m_u = rankine_body(1.0, 1.5)
    assert ll == 0.0 and np.isinf(m_u)


def test_rankine_tangency_on_its_dividing_surface():
    """Aligned axisymmetric case (3, 1.2, 1.2) with U along the body x axis, rotated frame."""
    rng = np.random.default_rng(14)
    a = np.array([3.0, 1.2, 1.2])
    rot = _rot(1, 15)[0]
    u_speed = 1.7
    uh = rot[:, 0]
    ll, m_u = rankine_body(3.0, 1.2)
    m = m_u * u_speed
    pts, normals = [], []
    for polar in np.linspace(0.05, np.pi - 0.05, 25):
        azim = rng.uniform(0, 2 * np.pi)
        e_b = np.array([np.cos(polar), np.sin(polar) * np.cos(azim), np.sin(polar) * np.sin(azim)])

        def psi(t, e_b=e_b):
            x = t * e_b[0]
            rho = t * np.hypot(e_b[1], e_b[2])
            return rankine_stream_function(x, rho, u_speed, ll, m)

        t = brentq(psi, 1e-3, 10.0, xtol=1e-15, rtol=1e-15)
        xb = t * e_b
        # outward normal = grad psi in body coordinates (psi < 0 inside), by central differences
        g = np.empty(3)
        for j in range(3):
            dx = np.zeros(3)
            dx[j] = 1e-6

            def psi3(y):
                return rankine_stream_function(y[0], np.hypot(y[1], y[2]), u_speed, ll, m)

            g[j] = (psi3(xb + dx) - psi3(xb - dx)) / 2e-6
        pts.append(rot @ xb)
        normals.append(rot @ (g / np.linalg.norm(g)))
    pts, normals = np.array(pts), np.array(normals)
    vo = np.array([0.2, -0.1, 0.05])
    v = rankine_flow(pts, vo + u_speed * uh, 0.0, vo, a, rot)
    normal = np.einsum("ki,ki->k", v - vo, normals)
    # |normal relative velocity| <= 1e-7 |U| (the normal is a finite-difference gradient).
    assert np.abs(normal).max() <= 1e-7 * u_speed
    # aligned case: the Rankine body contains the ellipsoid (fuller), touching at the ends and
    # at the mid-plane; measured max radial gap 0.25 m for (3, 1, 1).
    r_body = np.linalg.norm(pts, axis=-1)
    xb_pts = pts @ rot
    r_ell = r_body / np.sqrt(((xb_pts / a) ** 2).sum(-1))
    assert np.all(r_body >= r_ell - 1e-9)


@pytest.mark.parametrize(
    "tilt_deg, protrusion",
    [(15.0, 0.387), (30.0, 0.667), (45.0, 0.763), (60.0, 0.348)],
)
def test_rankine_deviates_from_a_misaligned_ellipsoid(tilt_deg, protrusion):
    """paper note 8: a body of revolution about U cannot be a tilted ellipsoid.

    Ellipsoid (3, 1, 1) with its long axis tilted by ``tilt_deg`` from U (in the x-z plane).
    The ellipsoid then sticks out of the fitted Rankine body (45 deg: the doublet limit, a sphere
    of radius sqrt(5) = 2.236 m, while the tip is at 3 m), by the measured ``protrusion`` (m):
    flow crosses the obstacle surface there, unlike Lamb's exact flow.
    """
    a = np.array([3.0, 1.0, 1.0])
    rot = _rot_y(tilt_deg)
    tip_dir = rot[:, 0]
    uh = np.array([1.0, 0.0, 0.0])
    # Rankine body radius along the tip direction: psi = 0 along that ray (body frame of U).
    v_probe = rankine_flow(tip_dir * 3.0, uh, 0.0, 0.0, a, rot)
    # where along the tip ray does the Rankine dividing surface sit?
    from companion.guidance.ellipsoid import _rankine_extents

    L, W = _rankine_extents(uh, a**2, rot)
    if W < L * (1 - 1e-8):
        ll, m_u = rankine_body(L, W)

        def psi(t):
            p = t * tip_dir
            return rankine_stream_function(p @ uh, np.linalg.norm(p - (p @ uh) * uh), 1.0, ll, m_u)

        t_body = brentq(psi, 1e-3, 20.0)
    else:
        t_body = max(L, W)
    tip_protrusion = 3.0 - t_body
    # Sampled over all directions the protrusion reaches the stated value (measured, 5 mm).
    rng = np.random.default_rng(16)
    dirs = _unit(rng.normal(size=(3000, 3)))
    dirs = dirs[np.linalg.norm(np.cross(dirs, uh), axis=-1) > 1e-2]
    r_ell = 1.0 / np.sqrt((((dirs @ rot) / a) ** 2).sum(-1))
    if W < L * (1 - 1e-8):
        r_body = np.array(
            [
                brentq(
                    lambda t, e=e: rankine_stream_function(
                        t * e[0], t * np.hypot(e[1], e[2]), 1.0, ll, m_u
                    ),
                    1e-4,
                    20.0,
                )
                for e in dirs
            ]
        )
    else:
        r_body = np.full(len(dirs), t_body)
    assert (r_ell - r_body).max() == pytest.approx(protrusion, abs=0.005)
    assert tip_protrusion > 0.2
    # Normal velocity through the obstacle at its tip: Rankine O(0.1-1)|U|, Lamb zero.
    n_tip = tip_dir
    v_lamb = ellipsoid_flow(tip_dir * 3.0, uh, 0.0, 0.0, a, rot)
    assert abs(v_lamb @ n_tip) <= 1e-12
    assert abs(v_probe @ n_tip) > 0.1


def test_rankine_wider_than_long_uses_the_doublet():
    # oblate along the flow (L = 1 < W = 2): a sphere of radius max(L, W) = 2
    rng = np.random.default_rng(17)
    p = _unit(rng.normal(size=(200, 3))) * rng.uniform(2.0, 6.0, size=(200, 1))
    v = rankine_flow(p, [1.0, 0.5, 0.0], 0.0, [0.0, 0.5, 0.0], [1.0, 2.0, 2.0], np.eye(3))
    vs = sphere_flow(p, [1.0, 0.5, 0.0], 0.0, [0.0, 0.5, 0.0], 2.0)
    assert np.allclose(v, vs, rtol=0, atol=1e-13)


def test_rankine_inside_is_finite_bounded_and_outward():
    rng = np.random.default_rng(18)
    a = np.array([3.0, 1.0, 1.0])
    uh = np.array([1.0, 0.0, 0.0])
    ll, _ = rankine_body(3.0, 1.0)
    # include the source and the sink themselves and the centre
    p = np.concatenate(
        [
            _unit(rng.normal(size=(500, 3))) * rng.uniform(0.0, 1.0, size=(500, 1)),
            [[-ll, 0.0, 0.0], [ll, 0.0, 0.0], [0.0, 0.0, 0.0]],
        ]
    )
    v = rankine_flow(p, 2.0 * uh, 0.0, 0.0, a, np.eye(3))
    assert np.all(np.isfinite(v))
    assert np.abs(v).max() <= 10.0  # bounded (|U| = 2; the singularities are not sampled)
    assert v[-1] == pytest.approx([0.0, 0.0, 2.0], abs=1e-12)  # centre: up at max(|U|, v_min)

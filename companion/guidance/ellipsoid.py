"""Potential flow past ellipsoidal obstacles: the exact triaxial ellipsoid and the Rankine body.

Two models of the flow a vehicle "feels" around an ellipsoidal obstacle, both pure functions over
numpy arrays that broadcast over leading axes:

* :func:`ellipsoid_flow` - the EXACT potential flow past a translating triaxial ellipsoid of
  arbitrary orientation in a stream of arbitrary direction (Lamb, *Hydrodynamics*, 6th ed.,
  sec. 114; paper note 8 in ``docs/paper-notes.md``). The exterior integrals are Carlson's
  symmetric integral ``R_D``.
* :func:`rankine_flow` - the paper's "3D Rankine oval approximated as an ellipsoid": a point source
  upstream and a point sink downstream on the axis of the RELATIVE freestream, fitted so that the
  body's half-length and half-width match the ellipsoid's extents along and across the flow. A
  Rankine body is a surface of revolution about the flow axis and is always longer than wide, so
  it cannot represent an ellipsoid whose axes are not aligned with the relative velocity, nor one
  that is blunter than a sphere along the flow (paper note 8). It is kept for comparison only.

Frames and units
----------------
Inertial frame I: the paper's z-up inertial frame (ENU), metres, metres per second. Body frame B
of an ellipsoid: origin at its centre, axes along its semi-axes ``(a, b, c)``; ``rotation`` is the
3x3 matrix from B to I (``v_I = rotation @ v_B``, its columns are the body axes in I).

Velocities returned are ABSOLUTE inertial velocities ``v_h`` (the obstacle's velocity plus the flow
relative to it). No gating happens here; see :mod:`companion.guidance.flow`.

Inside / on the body (shared policy with ``sphere_flow``)
----------------------------------------------------------
Potential flow is defined only outside the body. For a point inside (the buffered body has been
penetrated), the command is a blend that is continuous at the surface and points outward::

    s   = sqrt(sum x_k^2 / a_k^2)                (s < 1 inside; s = 1 on the surface)
    w   = clip((1 - s) / escape_ramp, 0, 1)      (0 on the surface, 1 deeper than the ramp)
    v_h = v_o + (1 - w) * v_surf(x / s) + w * max(|U|, min_escape_speed) * n(x)

where ``v_surf(x / s)`` is the (tangential) surface flow at the point's radial projection onto the
surface and ``n`` the outward unit normal (gradient of ``sum x_k^2/a_k^2``, the same at ``x`` and
``x/s``). The outward component ``w * max(|U|, v_min)`` is > 0 for every point strictly inside, and
``|v_h - v_o| <= max(max |v_surf|, |U|, v_min)``: bounded, no NaN. At the exact centre the normal
is undefined; the escape direction is then inertial +z (climb), independent of the flow.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import elliprd

FloatArray = NDArray[np.float64]

__all__ = [
    "ellipsoid_flow",
    "ellipsoid_operator",
    "ellipsoidal_coordinate",
    "lamb_alpha",
    "lamb_potential",
    "rankine_body",
    "rankine_flow",
    "rankine_stream_function",
    "escape_weight",
]

_TINY = 1e-300
_UP = np.array([0.0, 0.0, 1.0])
_UP.setflags(write=False)

if hasattr(np, "vecdot"):  # numpy >= 2.0: fast batched dot product over the last axis

    def _dot(x: FloatArray, y: FloatArray) -> FloatArray:
        return np.vecdot(x, y)

else:  # pragma: no cover - numpy 1.26

    def _dot(x: FloatArray, y: FloatArray) -> FloatArray:
        return np.einsum("...i,...i->...", x, y)


if hasattr(np, "matvec"):  # numpy >= 2.2: batched matrix @ vector

    def _matvec(m: FloatArray, x: FloatArray) -> FloatArray:
        return np.matvec(m, x)

else:  # pragma: no cover - numpy < 2.2

    def _matvec(m: FloatArray, x: FloatArray) -> FloatArray:
        return (m @ x[..., None])[..., 0]


def escape_weight(depth_fraction: ArrayLike, escape_ramp: float) -> FloatArray:
    """Weight of the outward escape command inside a body.

    ``depth_fraction`` is ``1 - s`` (``s = r/R`` for a sphere, ``sqrt(sum x^2/a^2)`` for an
    ellipsoid): 0 on the surface, 1 at the centre, negative outside. Returns
    ``clip(depth_fraction / escape_ramp, 0, 1)``; ``escape_ramp`` is dimensionless in (0, 1].
    """
    return np.clip(np.asarray(depth_fraction, dtype=float) / escape_ramp, 0.0, 1.0)


def _check_ramp(escape_ramp: float) -> None:
    if not 0.0 < escape_ramp <= 1.0:
        raise ValueError(f"escape_ramp must be in (0, 1], got {escape_ramp}")


# ------------------------------------------------------------------------------------------------
# Lamb's ellipsoid
# ------------------------------------------------------------------------------------------------


def _carlson_psi(A: FloatArray) -> FloatArray:
    """``psi_k = int_0^inf dt / ((A_k + t) sqrt(prod_j (A_j + t)))`` for k = 0, 1, 2.

    ``A`` (..., 3) are the shifted squared semi-axes ``a_k^2 + lambda``. Uses
    ``psi_k = (2/3) R_D(A_{k+1}, A_{k+2}, A_k)`` (Carlson; R_D is symmetric in its first two
    arguments, the third is the distinguished one).
    """
    return (2.0 / 3.0) * elliprd(np.roll(A, -1, axis=-1), np.roll(A, -2, axis=-1), A)


def lamb_alpha(semi_axes: ArrayLike) -> FloatArray:
    """Lamb's constants ``alpha_k = a b c int_0^inf dt / ((a_k^2 + t) Delta(t))`` (..., 3).

    ``Delta(t) = sqrt((a^2+t)(b^2+t)(c^2+t))``. Dimensionless; ``sum_k alpha_k = 2``; 2/3 each for
    a sphere. ``alpha_k / (2 - alpha_k)`` is the added-mass coefficient for motion along axis k.
    """
    a = np.asarray(semi_axes, dtype=float)
    return np.prod(a, axis=-1)[..., None] * _carlson_psi(a * a)


def ellipsoidal_coordinate(
    x_body: ArrayLike, semi_axes: ArrayLike, *, rtol: float = 1e-15, max_iter: int = 60
) -> FloatArray:
    """Confocal ellipsoidal coordinate ``lambda`` (m^2) of points in the body frame.

    For a point outside the ellipsoid, ``lambda > 0`` is the largest root of
    ``h(lambda) = sum_k x_k^2 / (a_k^2 + lambda) = 1``; for points inside or on it, 0.

    Solved by Newton's method on ``G(lambda) = 1/h(lambda) - 1``, which is increasing and concave
    (``1/h`` is a weighted harmonic mean of the affine ``a_k^2 + lambda``), started from the lower
    bound ``max(0, |x|^2 - max a_k^2)``; Newton iterates from the left of the root of a concave
    increasing function increase monotonically to the root without overshoot. ``G`` is exactly
    linear for a sphere (one step), and nearly linear far away, so a few steps suffice.
    """
    x = np.asarray(x_body, dtype=float)
    a2 = np.asarray(semi_axes, dtype=float) ** 2
    x2 = x * x
    outside = (x2 / a2).sum(axis=-1) > 1.0
    a2max = a2.max(axis=-1)
    lam = np.where(outside, np.maximum(x2.sum(axis=-1) - a2max, 0.0), 0.0)
    for _ in range(max_iter):
        A = a2 + lam[..., None]
        t = x2 / A
        h = t.sum(axis=-1)
        S = (t / A).sum(axis=-1)
        step = np.where(outside, h * (h - 1.0) / np.maximum(S, _TINY), 0.0)
        step = np.maximum(step, 0.0)  # monotone from the left; clip round-off below the root
        lam = lam + step
        # NaN rows compare False and so count as converged (they stay NaN, they do not spin).
        if not (step > rtol * (lam + a2max)).any():
            break
    return lam


def lamb_potential(x_body: ArrayLike, u_body: ArrayLike, semi_axes: ArrayLike) -> FloatArray:
    """Disturbance potential (m^2/s) of the stream ``u_body`` past the ellipsoid, body frame.

    ``phi' = sum_k C_k x_k psi_k(lambda)``, ``C_k = a b c U_k / (2 - alpha_k)``,
    ``psi_k(lambda) = int_lambda^inf dt / ((a_k^2 + t) Delta(t))``. The total potential of the
    relative flow is ``U . x + phi'``; on the surface ``d(U . x + phi')/dn = 0``. Valid outside or
    on the body (``lambda`` is clamped to 0 inside). Provided for tests and plots.
    """
    x = np.asarray(x_body, dtype=float)
    a = np.asarray(semi_axes, dtype=float)
    u = np.asarray(u_body, dtype=float)
    lam = ellipsoidal_coordinate(x, a)
    abc = np.prod(a, axis=-1)[..., None]
    coef = abc * u / (2.0 - lamb_alpha(a))
    return (coef * x * _carlson_psi(a * a + lam[..., None])).sum(axis=-1)


def _lamb_body_matrix(
    x: FloatArray, a2: FloatArray, abc: FloatArray, alpha: FloatArray
) -> FloatArray:
    """Body-frame matrix ``G`` (..., 3, 3) with ``v_rel_B = G @ U_B`` at points on/outside.

    Gradient of ``U.x + sum_k C_k x_k psi_k(lambda(x))``:
    ``d/dx_j = U_j + C_j psi_j + (sum_k C_k x_k psi_k'(lambda)) dlambda/dx_j`` with
    ``psi_k' = -1 / ((a_k^2 + lambda) Delta)`` and
    ``dlambda/dx_j = (2 x_j / (a_j^2 + lambda)) / sum_i x_i^2 / (a_i^2 + lambda)^2``.
    With ``C_k = abc U_k / (2 - alpha_k)`` this is ``G = I + diag(g) + outer(grad lambda, q)``.
    """
    lam = ellipsoidal_coordinate(x, np.sqrt(a2))
    A = a2 + lam[..., None]
    inv2a = abc / (2.0 - alpha)  # (..., 3) or broadcastable
    g = inv2a * _carlson_psi(A)
    delta = np.sqrt(A.prod(axis=-1))
    q = -inv2a * x / (A * delta[..., None])
    xa = x / A
    S = (xa * xa).sum(axis=-1)
    grad_lam = 2.0 * xa / np.maximum(S, _TINY)[..., None]
    G = grad_lam[..., :, None] * q[..., None, :]
    G[..., [0, 1, 2], [0, 1, 2]] += 1.0 + g
    return G


def ellipsoid_operator(
    offset: ArrayLike,
    semi_axes: ArrayLike,
    rotation: ArrayLike,
    *,
    escape_ramp: float = 0.25,
) -> tuple[FloatArray, FloatArray, NDArray[np.bool_]]:
    """Geometry-only part of the ellipsoid flow, inertial frame: ``(F, e, inside)``.

    The flow is affine in the relative freestream ``U = v_inf - v_o``::

        v_h = v_o + F @ U + max(|U|, min_escape_speed) * e

    ``offset`` (..., 3) is ``position - obstacle_position`` (m, inertial), ``semi_axes`` (..., 3)
    the effective semi-axes (m), ``rotation`` (..., 3, 3) body-to-inertial. ``F`` (..., 3, 3) is
    dimensionless, ``e`` (..., 3) is ``w n`` (zero outside), ``inside`` is ``s < 1``. Computing
    ``(F, e)`` once per vehicle-obstacle pair lets the sequential superposition apply many
    obstacles cheaply.
    """
    _check_ramp(escape_ramp)
    d = np.asarray(offset, dtype=float)
    a = np.asarray(semi_axes, dtype=float)
    rot = np.asarray(rotation, dtype=float)
    rot_t = np.swapaxes(rot, -1, -2)
    x = (rot_t @ d[..., None])[..., 0]  # body coordinates
    a2 = a * a
    xa2 = x / a2  # half the gradient of sum x^2/a^2
    s2 = _dot(x, xa2)
    inside = s2 < 1.0
    abc = np.prod(a, axis=-1)[..., None]
    alpha = lamb_alpha(a)
    if not inside.any():
        G = _lamb_body_matrix(x, a2, abc, alpha)
        return rot @ G @ rot_t, np.zeros(np.broadcast_shapes(G.shape[:-1])), inside
    # Inside: evaluate the surface flow at the radial projection x / s and blend with escape.
    s = np.sqrt(s2)
    centre = s2 < 1e-24
    up_b = rot_t[..., :, 2]  # inertial +z in body coordinates
    xa2_norm = np.sqrt(_dot(xa2, xa2))
    n_b = np.where(centre[..., None], up_b, xa2 / np.where(centre, 1.0, xa2_norm)[..., None])
    # Surface point along up_b for the centre (finite placeholder; w = 1 there).
    up_scale = 1.0 / np.sqrt(_dot(up_b * up_b, 1.0 / a2))
    x_proj = np.where(
        inside[..., None],
        np.where(
            centre[..., None], up_b * up_scale[..., None], x / np.where(centre, 1.0, s)[..., None]
        ),
        x,
    )
    G = _lamb_body_matrix(x_proj, a2, abc, alpha)
    w = np.where(inside, escape_weight(1.0 - s, escape_ramp), 0.0)
    G *= (1.0 - w)[..., None, None]
    e = (rot @ (w[..., None] * n_b)[..., None])[..., 0]
    return rot @ G @ rot_t, e, inside


def ellipsoid_flow(
    position: ArrayLike,
    freestream: ArrayLike,
    obstacle_position: ArrayLike,
    obstacle_velocity: ArrayLike,
    semi_axes: ArrayLike,
    rotation: ArrayLike,
    *,
    min_escape_speed: float = 0.5,
    escape_ramp: float = 0.25,
) -> FloatArray:
    """Absolute induced velocity (m/s, inertial) of the exact flow past a triaxial ellipsoid.

    Lamb (1932) sec. 114: in body axes, with the relative stream ``U_B = rotation^T (v_inf - v_o)``,
    the disturbance potential is ``sum_k C_k x_k int_lambda^inf dt / ((a_k^2 + t) Delta(t))`` with
    ``C_k = a b c U_k / (2 - alpha_k)`` (tangency), the integrals are
    ``(2/3) R_D(a_{k+1}^2 + lambda, a_{k+2}^2 + lambda, a_k^2 + lambda)`` and the velocity is the
    analytic gradient (including ``d lambda / dx``). Returns ``v_o + rotation @ (U_B + grad phi')``.

    Arguments broadcast over leading axes: ``position``, ``freestream`` (the uniform flow, m/s),
    ``obstacle_position`` (m), ``obstacle_velocity`` (m/s) are (..., 3); ``semi_axes`` (..., 3) are
    the EFFECTIVE semi-axes (m, buffer included) and must be > 0; ``rotation`` (..., 3, 3) maps body
    axes to inertial. ``|U| = 0`` gives ``v_h = v_o`` outside (no deflection). Inside or on the
    surface: the bounded outward policy of the module docstring.
    """
    _check_ramp(escape_ramp)
    u = np.asarray(freestream, dtype=float) - np.asarray(obstacle_velocity, dtype=float)
    d = np.asarray(position, dtype=float) - np.asarray(obstacle_position, dtype=float)
    F, e, inside = ellipsoid_operator(d, semi_axes, rotation, escape_ramp=escape_ramp)
    v = (F @ u[..., None])[..., 0] + np.asarray(obstacle_velocity, dtype=float)
    if inside.any():
        speed = np.maximum(np.sqrt(_dot(u, u)), min_escape_speed)
        v = v + speed[..., None] * e
    return v


# ------------------------------------------------------------------------------------------------
# Rankine body (the paper's source-sink model), for comparison
# ------------------------------------------------------------------------------------------------


def rankine_body(
    half_length: ArrayLike, half_width: ArrayLike, *, max_iter: int = 60
) -> tuple[FloatArray, FloatArray]:
    """Source offset ``l`` (m) and strength per unit speed ``m / U`` (m^2) of a 3-D Rankine body.

    Source ``m`` at ``-l`` and sink ``-m`` at ``+l`` on the axis of a uniform stream ``U``. The two
    conditions (requires ``half_width < half_length``, i.e. ``beta = W/L < 1``):

    * stagnation points at ``x = +-L``: ``U = (m / 4 pi) 4 L l / (L^2 - l^2)^2``;
    * half-width ``W`` at ``x = 0`` (flux through the mid-plane disk inside the body equals ``m``):
      ``pi U W^2 sqrt(l^2 + W^2) = m l``.

    Eliminating ``m``: ``(1 - s^2)^2 = beta^2 sqrt(s^2 + beta^2)`` for ``s = l / L`` in (0, 1).
    In ``sigma = s^2`` the function ``g(sigma) = (1 - sigma)^2 - beta^2 sqrt(sigma + beta^2)`` is
    decreasing and convex on [0, 1] with ``g(0) = 1 - beta^3 > 0 > g(1)``: the root is unique and
    Newton's method started at the lower bound ``max(0, 1 - beta (1 + beta^2)^(1/4))`` (where
    ``g >= 0``) converges monotonically, vectorised. Then ``m / U = pi L^2 (1 - s^2)^2 / s``.
    For ``W >= L`` no Rankine body exists: ``l = 0`` and ``m / U = inf`` (the doublet limit, whose
    finite moment ``m l`` is that of a sphere; use the sphere model there).
    """
    L = np.asarray(half_length, dtype=float)
    W = np.asarray(half_width, dtype=float)
    beta = W / L
    b2 = beta * beta
    sig = np.maximum(1.0 - beta * (1.0 + b2) ** 0.25, 0.0)
    for _ in range(max_iter):
        root = np.sqrt(sig + b2)
        g = (1.0 - sig) ** 2 - b2 * root
        gp = -2.0 * (1.0 - sig) - 0.5 * b2 / root
        step = np.maximum(-g / gp, 0.0)  # >= 0 (monotone from the left); clip round-off
        sig = np.minimum(sig + step, 1.0)
        if not (step > 1e-16 * sig).any():
            break
    s = np.sqrt(sig)
    num = np.pi * L**2 * (1.0 - sig) ** 2
    m_per_u = np.divide(num, s, out=np.full(np.shape(num), np.inf), where=s > 0.0)
    return s * L, m_per_u


def rankine_stream_function(
    x_axial: ArrayLike,
    rho: ArrayLike,
    speed: ArrayLike,
    source_offset: ArrayLike,
    strength: ArrayLike,
) -> FloatArray:
    """Stokes stream function (m^3/s) of the Rankine body in its axisymmetric frame.

    ``psi = U rho^2 / 2 - (m / 4 pi) ((x + l)/r1 - (x - l)/r2)``, with the source at ``x = -l``,
    the sink at ``+l``, ``r1``, ``r2`` the distances to them. The body surface is ``psi = 0``
    (``psi < 0`` inside). ``x_axial`` (m) is along the flow, ``rho`` (m) the distance to the axis.
    """
    x = np.asarray(x_axial, dtype=float)
    rho = np.asarray(rho, dtype=float)
    ll = np.asarray(source_offset, dtype=float)
    r1 = np.hypot(x + ll, rho)
    r2 = np.hypot(x - ll, rho)
    return 0.5 * np.asarray(speed) * rho**2 - np.asarray(strength) / (4.0 * np.pi) * (
        (x + ll) / r1 - (x - ll) / r2
    )


def _rankine_extents(
    u_hat: FloatArray, a2: FloatArray, rot: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Half-extent of the ellipsoid along ``u_hat`` and its largest half-extent across it.

    With ``M = R diag(a^2) R^T``: ``L^2 = u^T M u`` (support function); across the flow the
    projected ellipse has squared semi-axes = the two nonzero eigenvalues of ``P M P``
    (``P = I - u u^T``), found in closed form from their sum and product.
    """
    ub = (np.swapaxes(rot, -1, -2) @ u_hat[..., None])[..., 0]
    ub2 = ub * ub
    L2 = _dot(ub2, a2)
    Mu2 = _dot(ub2, a2 * a2)  # |M u|^2
    tr = a2.sum(axis=-1)
    tr2 = (a2 * a2).sum(axis=-1)
    t = tr - L2
    p = 0.5 * (t * t - tr2 + 2.0 * Mu2 - L2 * L2)
    W2 = 0.5 * t + np.sqrt(np.maximum(0.25 * t * t - p, 0.0))
    return np.sqrt(L2), np.sqrt(W2)


def _rankine_relative(
    d: FloatArray,
    u: FloatArray,
    u_hat: FloatArray,
    ll: FloatArray,
    m_per_u: FloatArray,
    speed: FloatArray,
    doublet: NDArray[np.bool_],
    radius: FloatArray,
) -> FloatArray:
    """Relative velocity of the Rankine body (or of its doublet limit) at offsets ``d``."""
    lu = ll[..., None] * u_hat
    d1 = d + lu  # from the source (upstream, at -l u_hat)
    d2 = d - lu  # from the sink (downstream, at +l u_hat)
    r1 = np.sqrt(_dot(d1, d1))
    r2 = np.sqrt(_dot(d2, d2))
    k = (m_per_u * speed / (4.0 * np.pi))[..., None]
    v_rank = u + k * (
        d1 / np.maximum(r1, _TINY)[..., None] ** 3 - d2 / np.maximum(r2, _TINY)[..., None] ** 3
    )
    if not doublet.any():
        return v_rank
    r2c = np.maximum(_dot(d, d), radius * radius)
    kd = 0.5 * (radius * radius / r2c) ** 1.5
    v_dbl = (
        u * (1.0 + kd)[..., None]
        - (3.0 * kd * _dot(u, d) / np.maximum(_dot(d, d), _TINY))[..., None] * d
    )
    return np.where(doublet[..., None], v_dbl, v_rank)


def rankine_flow(
    position: ArrayLike,
    freestream: ArrayLike,
    obstacle_position: ArrayLike,
    obstacle_velocity: ArrayLike,
    semi_axes: ArrayLike,
    rotation: ArrayLike,
    *,
    min_escape_speed: float = 0.5,
    escape_ramp: float = 0.25,
) -> FloatArray:
    """Absolute induced velocity (m/s, inertial) of the paper's Rankine-body ellipsoid model.

    The body is axisymmetric about the RELATIVE freestream ``U = v_inf - v_o`` (m/s): half-length
    ``L`` = the ellipsoid's half-extent along ``U`` (support function), half-width ``W`` = its
    largest half-extent across ``U``; source/sink offset and strength from :func:`rankine_body`
    (strength ``m`` proportional to ``|U|``). It reproduces the ellipsoid only when an ellipsoid
    axis is along ``U`` and the cross-section is circular; for misaligned ellipsoids the body of
    revolution deviates from the ellipsoid (the ellipsoid can protrude through it: the flow then
    crosses the obstacle surface), see paper note 8. When ``W >= L (1 - 1e-8)`` no Rankine body
    exists (they are always longer than wide); the doublet limit (``l -> 0``), a sphere of radius
    ``max(L, W)``, is used. With ``|U| = 0`` the axis is taken along the body x-axis (the flow
    is ``v_o`` anyway outside).

    Inside the "Rankine envelope" (the spheroid with semi-axes ``L, W, W`` about ``U``, which
    contains the source and the sink) the module's bounded outward escape policy is applied with
    the spheroid's normal, so no NaN / blow-up at the singularities. Broadcasting and argument
    conventions as :func:`ellipsoid_flow`.
    """
    _check_ramp(escape_ramp)
    vo = np.asarray(obstacle_velocity, dtype=float)
    u = np.asarray(freestream, dtype=float) - vo
    d = np.asarray(position, dtype=float) - np.asarray(obstacle_position, dtype=float)
    a = np.asarray(semi_axes, dtype=float)
    rot = np.asarray(rotation, dtype=float)
    shape = np.broadcast_shapes(u.shape, d.shape, a.shape, rot.shape[:-1])
    u, d = np.broadcast_to(u, shape), np.broadcast_to(d, shape)
    a2 = np.broadcast_to(a * a, shape)
    rot = np.broadcast_to(rot, (*shape, 3))
    speed = np.sqrt(_dot(u, u))
    still = speed <= 1e-12 * (1.0 + np.abs(u).max(axis=-1, initial=0.0))
    u_hat = np.where(still[..., None], rot[..., :, 0], u / np.where(still, 1.0, speed)[..., None])
    L, W = _rankine_extents(u_hat, a2, rot)
    doublet = W >= L * (1.0 - 1e-8)
    radius = np.maximum(L, W)
    ll, m_per_u = rankine_body(L, np.where(doublet, 0.5 * L, W))
    ll = np.where(doublet, 0.0, ll)
    Lr = np.where(doublet, radius, L)
    Wr = np.where(doublet, radius, W)
    # Rankine envelope spheroid (semi-axes Lr, Wr, Wr about u_hat).
    xa = _dot(d, u_hat)
    perp = d - xa[..., None] * u_hat
    s2 = xa * xa / (Lr * Lr) + _dot(perp, perp) / (Wr * Wr)
    inside = s2 < 1.0
    if not inside.any():
        return vo + _rankine_relative(d, u, u_hat, ll, m_per_u, speed, doublet, radius)
    s = np.sqrt(s2)
    centre = s2 < 1e-24
    grad = (xa / (Lr * Lr))[..., None] * u_hat + perp / (Wr * Wr)[..., None]
    gnorm = np.sqrt(_dot(grad, grad))
    n = np.where(centre[..., None], _UP, grad / np.where(centre, 1.0, gnorm)[..., None])
    # Radial projection onto the envelope; for the centre, the envelope point straight above.
    up_axial = u_hat[..., 2]
    up_perp2 = np.maximum(1.0 - up_axial * up_axial, 0.0)
    up_scale = 1.0 / np.sqrt(up_axial**2 / (Lr * Lr) + up_perp2 / (Wr * Wr))
    d_proj = np.where(
        inside[..., None],
        np.where(
            centre[..., None], _UP * up_scale[..., None], d / np.where(centre, 1.0, s)[..., None]
        ),
        d,
    )
    v_rel = _rankine_relative(d_proj, u, u_hat, ll, m_per_u, speed, doublet, radius)
    w = np.where(inside, escape_weight(1.0 - s, escape_ramp), 0.0)[..., None]
    esc = np.maximum(speed, min_escape_speed)[..., None] * n
    return vo + (1.0 - w) * v_rel + w * esc

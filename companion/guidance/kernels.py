"""Compiled (numba) versions of the hot parts of a guidance tick, for small problems.

A companion's tick is one vehicle with a handful of peers and obstacles: the vectorised numpy
implementations in :mod:`flow` and :mod:`vrb` are then dominated by per-call overhead (tens of
small array operations of a few dozen elements each). These kernels do the same arithmetic in
scalar loops:

* :func:`sphere_chain` - :func:`flow.induced_velocity` when every obstacle is a sphere: the same
  gates, the same farthest-first / nearest-last order with the same tie-breaks, the same escape
  policy inside a buffered body;
* :func:`dense_constraint_forces` - the dense branch of :func:`vrb.constraint_forces` (damped,
  optionally edge-weighted) together with :func:`vrb.constraint_errors`;
* :func:`blend_tail` - :func:`law.formation_command` after the avoidance field (``"blend"``):
  activity, edge release, slot force, gravity, edge weights and the dense solve in one call;
* :func:`law_step` - the three above and :func:`slot_references` in sequence: one call for a
  companion's whole tick of the law (``tests/test_kernels.py`` holds it to the numpy law);
* :func:`shaper_step` - :meth:`setpoints.SetpointShaper.setpoints` in ``position_velocity``
  mode: the force limited and made an acceleration, the reference state propagated, leashed
  and looked ahead;
* :func:`cv_predict_steps`, :func:`cv_update_steps` - the constant-velocity Kalman filter of
  :mod:`tracking` (its only implementation: ``tracking.cv_predict`` / ``cv_update`` call them;
  ``tests/test_tracking.py`` holds them equal to filterpy's ``KalmanFilter``);
* :func:`screen_detections` - the tracker's screening of a batch (finite, sizes, duplicate ids,
  the per-update cap), its only implementation, counted reason by reason in
  ``tests/test_tracking.py``;
* :func:`extrapolate_rows` - :func:`peers.extrapolate_peers` of the peers' packed states (held
  to it by ``tests/test_peers.py``);
* :func:`slot_references` - :func:`reference.vehicle_references` at one time (held to its
  batched numpy path by ``tests/test_kernels.py``);
* :func:`screen_merge` - the companion's screening and merge of a tick's detections (held to
  ``shared_sensing.screen_seen_reference`` by ``tests/test_kernels.py``).

Except for the Kalman filter and the tracker's screening, the numpy functions remain the
reference; ``tests/test_kernels.py``, ``tests/test_setpoints.py`` and ``tests/test_peers.py``
check that both give the same numbers (to round-off) on random problems, inside-the-body and
degenerate cases included. The callers choose the kernel only where it applies (all spheres;
dense solve with damping > 0; one reference time; finite input).
``cache=True``: compiled once per machine into ``__pycache__``.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

_TINY = 1e-300
_CENTRE = 1e-24
MIN_EDGE_LENGTH_M = 1e-9  # the same as vrb.MIN_EDGE_LENGTH_M (checked by a test)


@njit(cache=True)
def sphere_chain(
    p: np.ndarray,  # (N, 3) vehicle positions
    vi: np.ndarray,  # (N, 3) vehicle velocities
    vinf: np.ndarray,  # (N, 3) freestreams
    op: np.ndarray,  # (M, 3) centres of the chain's columns (flow.chain_columns)
    ov: np.ndarray,  # (M, 3) their velocities
    bound: np.ndarray,  # (M,) physical radii
    eps: np.ndarray,  # (M,) buffers
    owner: np.ndarray,  # (M,) the vehicle a column is (-1: an obstacle)
    sensing_r: float,
    sensing_h: float,
    umin2: float,
    vesc: float,
    ramp: float,
    gate_width: float,
    miss_gate: float,
    side_offset: float,
):
    """Sphere-only :func:`flow.induced_velocity` over the chain's columns: returns ``v (N,3),
    active (N,M), inside (N,M), deflection (N,), order (N,M)`` (the force is ``k_h (v - v_i)``,
    left to the caller)."""
    n = p.shape[0]
    m = op.shape[0]
    v_out = vinf.copy()
    active = np.zeros((n, m), dtype=np.bool_)
    inside = np.zeros((n, m), dtype=np.bool_)
    order = np.empty((n, m), dtype=np.intp)
    defl = np.zeros(n)
    key = np.empty(m)
    sensed = np.zeros(m, dtype=np.bool_)
    d = np.empty((m, 3))
    r2 = np.empty(m)
    df = np.empty(3)
    for i in range(n):
        _sphere_gates(p[i], op, bound, eps, sensing_r, sensing_h, d, r2, sensed, inside[i], key)
        for j in range(m):
            if owner[j] == i:  # a vehicle is not its own peer
                key[j] = -np.inf
                inside[i, j] = False
        _chain_order(key, op, order[i])
        vx = vinf[i, 0]
        vy = vinf[i, 1]
        vz = vinf[i, 2]
        for a in range(m):
            j = order[i, a]
            if key[j] == -np.inf:
                continue  # neither sensed nor inside: never applied
            ux = vx - ov[j, 0]
            uy = vy - ov[j, 1]
            uz = vz - ov[j, 2]
            uu = ux * ux + uy * uy + uz * uz
            big_r = bound[j] + eps[j]
            w = _risk_gate(ux * d[j, 0] + uy * d[j, 1] + uz * d[j, 2], uu, r2[j], gate_width,
                           miss_gate, big_r)  # fmt: skip
            if umin2 > 0.0 and uu < umin2:
                w = 0.0
            if not sensed[j]:
                w = 0.0
            if inside[i, j]:
                w = 1.0
            if w <= 0.0:
                continue
            active[i, j] = True
            df[0] = d[j, 0]
            df[1] = d[j, 1]
            df[2] = d[j, 2]
            rr = r2[j]
            if side_offset > 0.0:
                _side_shift(df, rr, vinf[i, 0] - ov[j, 0], vinf[i, 1] - ov[j, 1],
                            vinf[i, 2] - ov[j, 2], big_r, side_offset)  # fmt: skip
                rr = df[0] * df[0] + df[1] * df[1] + df[2] * df[2]
            fx, fy, fz = _sphere_step(ux, uy, uz, uu, df, rr, big_r, inside[i, j], vesc, ramp)
            if w >= 1.0:
                vx = fx + ov[j, 0]
                vy = fy + ov[j, 1]
                vz = fz + ov[j, 2]
            else:
                vx += w * (fx + ov[j, 0] - vx)
                vy += w * (fy + ov[j, 1] - vy)
                vz += w * (fz + ov[j, 2] - vz)
        v_out[i, 0] = vx
        v_out[i, 1] = vy
        v_out[i, 2] = vz
        ex = vx - vinf[i, 0]
        ey = vy - vinf[i, 1]
        ez = vz - vinf[i, 2]
        defl[i] = math.sqrt(ex * ex + ey * ey + ez * ez)
    return v_out, active, inside, defl, order


@njit(inline="always")
def _risk_gate(ud, uu, rr, gate_width, miss_gate, big_r):
    """:func:`flow.risk_gate` of one pair from ``U . d``, ``|U|^2`` and ``|d|^2``."""
    if gate_width <= 0.0:
        w = 1.0 if ud < 0.0 else 0.0
    else:
        c = ud / math.sqrt(max(uu * rr, _TINY))
        s = min(max((gate_width - c) / (2.0 * gate_width), 0.0), 1.0)
        w = s * s * (3.0 - 2.0 * s)
    if miss_gate > 0.0:
        rho = math.sqrt(max(rr - ud * ud / max(uu, _TINY), 0.0))
        s = min(max((miss_gate * big_r - rho) / ((miss_gate - 1.0) * big_r), 0.0), 1.0)
        w *= s * s * (3.0 - 2.0 * s)
    return w


@njit(inline="always")
def _side_shift(df, rr, u0x, u0y, u0z, big_r, side_offset):
    """:func:`flow.side_shift` of one pair, added to the offset ``df`` in place."""
    un = math.sqrt(max(u0x * u0x + u0y * u0y + u0z * u0z, _TINY))
    hx = u0x / un
    hy = u0y / un
    hz = u0z / un
    along = df[0] * hx + df[1] * hy + df[2] * hz
    rho2 = rr - along * along
    rho0 = side_offset * big_r
    near = max(1.0 - rho2 / max(rho0 * rho0, _TINY), 0.0)
    fade = min(max((math.sqrt(rr) - big_r) / max(rho0, _TINY), 0.0), 1.0)
    k = rho0 * near * near * fade
    df[0] += k * hy
    df[1] -= k * hx


@njit(inline="always")
def _sphere_gates(pi, op, bound, eps, sensing_r, sensing_h, d, r2, sensed, inside_i, key):
    """One vehicle at ``pi`` against every sphere: the offsets ``d`` and their squares ``r2``,
    the sensing gate, whether it is inside the buffered body, and the chain's sort key (minus
    the clearance; ``-inf`` for a sphere neither sensed nor containing the vehicle)."""
    for j in range(op.shape[0]):
        dx = pi[0] - op[j, 0]
        dy = pi[1] - op[j, 1]
        dz = pi[2] - op[j, 2]
        d[j, 0] = dx
        d[j, 1] = dy
        d[j, 2] = dz
        rr = dx * dx + dy * dy + dz * dz
        r2[j] = rr
        b = bound[j]
        s = (math.hypot(dx, dy) - b <= sensing_r) and (abs(dz) - b <= sensing_h)
        sensed[j] = s
        big_r = b + eps[j]
        ins = rr < big_r * big_r
        inside_i[j] = ins
        if s or ins:
            key[j] = big_r - math.sqrt(rr)
        else:
            key[j] = -np.inf


@njit(inline="always")
def _chain_order(key, op, order_i):
    """The chain's order into ``order_i``: as ``np.lexsort((z, y, x, key))``, key first, then the
    obstacle's x, y, z, then its index (an insertion sort, stable)."""
    m = key.shape[0]
    for j in range(m):
        order_i[j] = j
    for a in range(1, m):
        cur = order_i[a]
        k = a - 1
        while k >= 0:
            prv = order_i[k]
            if key[prv] < key[cur]:
                break
            if key[prv] == key[cur]:
                if op[prv, 0] < op[cur, 0]:
                    break
                if op[prv, 0] == op[cur, 0]:
                    if op[prv, 1] < op[cur, 1]:
                        break
                    if op[prv, 1] == op[cur, 1]:
                        if op[prv, 2] <= op[cur, 2]:
                            break
            order_i[k + 1] = prv
            k -= 1
        order_i[k + 1] = cur


@njit(inline="always")
def _sphere_step(ux, uy, uz, uu, dj, rr, big_r, ins, vesc, ramp):
    """The relative flow past one sphere of buffered radius ``big_r`` for the relative
    freestream ``u`` at offset ``dj`` (``r^2 = rr``): ``F U = (1 + k) U - 3 k (n . U) n``
    outside, blended into the escape inside."""
    big_r2 = big_r * big_r
    q = big_r2 / max(rr, big_r2)
    kk = 0.5 * q * math.sqrt(q)
    rn = math.sqrt(max(rr, _TINY))
    nx = dj[0] / rn
    ny = dj[1] / rn
    nz = dj[2] / rn
    if ins and rr < _CENTRE * big_r2:
        nx = 0.0
        ny = 0.0
        nz = 1.0
    un = ux * nx + uy * ny + uz * nz
    fx = (1.0 + kk) * ux - 3.0 * kk * un * nx
    fy = (1.0 + kk) * uy - 3.0 * kk * un * ny
    fz = (1.0 + kk) * uz - 3.0 * kk * un * nz
    if ins:
        w = min(max((1.0 - math.sqrt(rr / big_r2)) / ramp, 0.0), 1.0)
        sp = max(math.sqrt(uu), vesc) * w
        fx = fx * (1.0 - w) + sp * nx
        fy = fy * (1.0 - w) + sp * ny
        fz = fz * (1.0 - w) + sp * nz
    return fx, fy, fz


@njit(cache=True)
def dense_constraint_forces(
    r: np.ndarray,  # (N, 3) positions
    v: np.ndarray,  # (N, 3) velocities
    f: np.ndarray,  # (N, 3) applied forces
    w: np.ndarray,  # (N,) inverse masses
    e: np.ndarray,  # (m, 2) edges
    lengths: np.ndarray,  # (m,)
    alpha: float,
    beta: float,
    gamma: float,
    integral: np.ndarray,  # (m,) or empty
    damping: float,  # > 0
    soft: np.ndarray,  # (m,) extra relative diagonal, or empty
):
    """Dense damped VRB solve: ``f_c (N, 3)``, and ``c, c_dot (m,)`` of the same geometry."""
    n = r.shape[0]
    m = e.shape[0]
    u = np.zeros((m, 3))
    dist = np.empty(m)
    cdot = np.empty(m)
    b = np.empty(m)
    for k in range(m):
        i = e[k, 0]
        j = e[k, 1]
        rx = r[i, 0] - r[j, 0]
        ry = r[i, 1] - r[j, 1]
        rz = r[i, 2] - r[j, 2]
        wx = v[i, 0] - v[j, 0]
        wy = v[i, 1] - v[j, 1]
        wz = v[i, 2] - v[j, 2]
        ax = f[i, 0] * w[i] - f[j, 0] * w[j]
        ay = f[i, 1] * w[i] - f[j, 1] * w[j]
        az = f[i, 2] * w[i] - f[j, 2] * w[j]
        dd = math.sqrt(rx * rx + ry * ry + rz * rz)
        inv = 1.0 / dd if dd > MIN_EDGE_LENGTH_M else 0.0
        ux = rx * inv
        uy = ry * inv
        uz = rz * inv
        u[k, 0] = ux
        u[k, 1] = uy
        u[k, 2] = uz
        uv = ux * wx + uy * wy + uz * wz
        dist[k] = dd
        cdot[k] = uv
        b[k] = (
            -(ux * ax + uy * ay + uz * az)
            - ((wx * wx + wy * wy + wz * wz) - uv * uv) * inv
            - 2.0 * alpha * uv
            - beta * beta * (dd - lengths[k])
        )
        if gamma != 0.0 and integral.shape[0] == m:
            b[k] -= gamma * integral[k]
    a = _damped_normal_matrix(e, u, w, soft, damping)
    lam = np.linalg.solve(a, b)
    fc = np.zeros((n, 3))
    for k in range(m):
        i = e[k, 0]
        j = e[k, 1]
        for c in range(3):
            x = lam[k] * u[k, c]
            fc[i, c] += x
            fc[j, c] -= x
    c_err = dist - lengths
    return fc, c_err, cdot


@njit(inline="always")
def _damped_normal_matrix(e, u, w, soft, damping):
    """``J M^-1 J^T`` of the edges ``e`` with unit vectors ``u`` and inverse masses ``w``, its
    diagonal softened by ``soft`` (if given) and damped by ``damping``, both relative to the
    mean diagonal."""
    m = e.shape[0]
    a = np.empty((m, m))
    trace = 0.0
    for k in range(m):
        k0 = e[k, 0]
        k1 = e[k, 1]
        for l in range(m):  # noqa: E741
            l0 = e[l, 0]
            l1 = e[l, 1]
            s = 0.0
            if k0 == l0:
                s += w[k0]
            if k0 == l1:
                s -= w[k0]
            if k1 == l0:
                s -= w[k1]
            if k1 == l1:
                s += w[k1]
            a[k, l] = s * (u[k, 0] * u[l, 0] + u[k, 1] * u[l, 1] + u[k, 2] * u[l, 2])
        trace += a[k, k]
    mean = trace / m if trace > 0.0 else 1.0
    if soft.shape[0] == m:
        for k in range(m):
            a[k, k] += soft[k] * mean
    mu = damping * mean
    for k in range(m):
        a[k, k] += mu
    return a


@njit(cache=True)
def blend_tail(
    r: np.ndarray,  # (N, 3) positions
    v: np.ndarray,  # (N, 3) velocities
    mass: np.ndarray,  # (N,) kg
    r_d: np.ndarray,  # (N, 3) slot references
    a_d: np.ndarray,  # (N, 3) feed-forward accelerations
    freestream: np.ndarray,  # (N, 3)
    v_h: np.ndarray,  # (N, 3) induced velocity (the flow's)
    f_h: np.ndarray,  # (N, 3) flow tracking force
    deflection: np.ndarray,  # (N,)
    inside: np.ndarray,  # (N, M) bool
    prev_activity: np.ndarray,  # (N,)
    prev_release: np.ndarray,  # (N,)
    prev_integral: np.ndarray,  # (m,)
    e: np.ndarray,  # (m, 2) edges
    lengths: np.ndarray,  # (m,)
    dt: float,
    kp: float,
    kd: float,
    gravity: float,
    activity_scale: float,
    activity_decay_s: float,
    release_lo: float,
    release_hi: float,
    release_decay_s: float,
    hold_fraction: float,  # > 0
    alpha: float,
    beta: float,
    gamma: float,
    damping: float,  # > 0
    avoid_kd: float,  # 1/s, the extra velocity gain towards v_h while avoiding
):
    """The blended law after the flow field, :func:`law.formation_command` with
    ``blending="blend"`` and the dense damped VRB solve: activity, edge release, slot force,
    gravity, edge weights and ``f_c`` in one pass. Returns ``f_cmd, f_s, f_g, f_c, c, c_dot,
    edge_w, integral, activity, release``; ``ok`` False (and nothing else meaningful) when an
    input is not finite, for the caller to take the numpy path, which names the defect."""
    n = r.shape[0]
    m = e.shape[0]
    if not _blend_inputs_finite(r, v, mass, r_d, a_d, freestream, v_h, f_h, deflection,
                                prev_activity, prev_release, prev_integral):  # fmt: skip
        z1 = np.zeros(0)
        z2 = np.zeros((0, 3))
        return False, z2, z2, z2, z2, z1, z1, z1, z1, z1, z1
    act = np.empty(n)
    rel = np.empty(n)
    f_s = np.empty((n, 3))
    f_g = np.zeros((n, 3))
    decay = math.exp(-dt / activity_decay_s)
    for i in range(n):
        a = _activity(deflection[i], freestream[i], inside[i], prev_activity[i] * decay,
                      activity_scale)  # fmt: skip
        act[i] = a
        ex = r[i, 0] - r_d[i, 0]
        ey = r[i, 1] - r_d[i, 1]
        ez = r[i, 2] - r_d[i, 2]
        err = math.sqrt(ex * ex + ey * ey + ez * ez)
        s = min(max((err - release_lo) / (release_hi - release_lo), 0.0), 1.0)
        rel[i] = max(a, prev_release[i] * math.exp(-dt * (1.0 - s) / release_decay_s))
        kpi = kp * (1.0 - a)
        kdi = kd + a * avoid_kd
        for k in range(3):
            f_s[i, k] = mass[i] * (
                a_d[i, k] + kpi * (r_d[i, k] - r[i, k]) + kdi * (v_h[i, k] - v[i, k])
            )
        f_g[i, 2] = mass[i] * gravity
    w_edge = np.empty(m)
    soft = np.empty(m)
    for k in range(m):
        w_edge[k] = _edge_weight(r, e[k, 0], e[k, 1], rel, hold_fraction * lengths[k])
        soft[k] = min((1.0 - w_edge[k]) / max(w_edge[k], 1e-9), 1e9)
    applied = f_h + f_s
    inv_mass = 1.0 / mass
    f_c, c, c_dot = dense_constraint_forces(
        r, v, applied, inv_mass, e, lengths, alpha, beta, gamma, prev_integral, damping, soft
    )
    f_cmd = applied + f_g + f_c
    integral = prev_integral + c * dt
    return True, f_cmd, f_s, f_g, f_c, c, c_dot, w_edge, integral, act, rel


@njit(inline="always")
def _blend_inputs_finite(r, v, mass, r_d, a_d, freestream, v_h, f_h, deflection, prev_activity,
                         prev_release, prev_integral):  # fmt: skip
    """Every input of :func:`blend_tail` finite and every mass > 0 (the dense solve would raise
    on a NaN)."""
    ok = True
    for i in range(r.shape[0]):
        if not (
            mass[i] > 0.0
            and math.isfinite(deflection[i])
            and math.isfinite(prev_activity[i])
            and math.isfinite(prev_release[i])
        ):
            ok = False
        for k in range(3):
            if not (
                math.isfinite(r[i, k])
                and math.isfinite(v[i, k])
                and math.isfinite(r_d[i, k])
                and math.isfinite(a_d[i, k])
                and math.isfinite(v_h[i, k])
                and math.isfinite(f_h[i, k])
                and math.isfinite(freestream[i, k])
            ):
                ok = False
    for k in range(prev_integral.shape[0]):
        if not math.isfinite(prev_integral[k]):
            ok = False
    return ok


@njit(inline="always")
def _activity(deflection, freestream_i, inside_i, decayed, activity_scale):
    """A vehicle's avoidance activity: its deflection relative to its freestream speed (at
    least 0.5 m/s), 1 inside any buffered body, never below the decayed previous activity."""
    sp = math.sqrt(freestream_i[0] ** 2 + freestream_i[1] ** 2 + freestream_i[2] ** 2)
    inst = min(max(deflection / (activity_scale * max(sp, 0.5)), 0.0), 1.0)
    for j in range(inside_i.shape[0]):
        if inside_i[j]:
            inst = 1.0
    return max(inst, decayed)


@njit(inline="always")
def _edge_weight(r, i, j, rel, d_hold):
    """Edge ``(i, j)``'s weight: released with the more released end, held again as the two
    come closer than ``d_hold``."""
    weight = 1.0 - max(rel[i], rel[j])
    dx = r[i, 0] - r[j, 0]
    dy = r[i, 1] - r[j, 1]
    dz = r[i, 2] - r[j, 2]
    dist = math.sqrt(dx * dx + dy * dy + dz * dz)
    hold = min(max((d_hold - dist) / (0.5 * d_hold), 0.0), 1.0)
    return max(weight, hold)


@njit(cache=True)
def shaper_step(
    f: np.ndarray,  # (N, 3) commanded forces
    r: np.ndarray,  # (N, 3) measured positions
    v: np.ndarray,  # (N, 3) measured velocities
    mass: np.ndarray,  # (N,) kg
    p_prev: np.ndarray,  # (N, 3) reference position of the last call (unused unless seeded)
    v_prev: np.ndarray,  # (N, 3) its velocity
    a_prev: np.ndarray,  # (N, 3) the acceleration setpoint of the last call
    seeded: bool,  # False: seed the reference from the measured state
    dt: float,  # time since the last call
    period: float,  # the look-ahead T
    gravity: float,
    max_tilt_rad: float,
    min_thrust: float,
    max_thrust: float,
    max_accel_up: float,
    max_accel_down: float,
    leash_p: float,
    leash_v: float,
):
    """:meth:`SetpointShaper.setpoints` (``position_velocity``): ``ok, p_sp, v_sp, a_sp, p_ref,
    v_ref, leashed``; ``ok`` False (nothing else meaningful) when a force, a mass or the
    measured state is not finite or a mass not > 0, for the caller to take the numpy path."""
    n = f.shape[0]
    ok = True
    for i in range(n):
        if not (mass[i] > 0.0 and math.isfinite(mass[i])):
            ok = False
        for k in range(3):
            if not (math.isfinite(f[i, k]) and math.isfinite(r[i, k]) and math.isfinite(v[i, k])):
                ok = False
    p_sp = np.empty((n, 3))
    v_sp = np.empty((n, 3))
    a_sp = np.empty((n, 3))
    p_ref = np.empty((n, 3))
    v_ref = np.empty((n, 3))
    leashed = np.zeros(n, dtype=np.bool_)
    if not ok:
        return False, p_sp, v_sp, a_sp, p_ref, v_ref, leashed
    tan_tilt = math.tan(max_tilt_rad)
    for i in range(n):
        m = mass[i]
        # command.limit_force: vertical first, then the horizontal part scaled
        fz = min(max(f[i, 2], m * (gravity - max_accel_down)), m * (gravity + max_accel_up))
        fz = min(max(fz, min_thrust), max_thrust)
        h = math.hypot(f[i, 0], f[i, 1])
        margin = math.sqrt(max(max_thrust * max_thrust - fz * fz, 0.0))
        h_max = min(fz * tan_tilt, margin)
        scale = h_max / h if h > h_max else 1.0
        a_sp[i, 0] = f[i, 0] * scale / m
        a_sp[i, 1] = f[i, 1] * scale / m
        a_sp[i, 2] = fz / m - gravity
        # the reference state: propagated under the last acceleration, or seeded
        fresh = not seeded
        for k in range(3):
            p_ref[i, k] = p_prev[i, k] + v_prev[i, k] * dt + 0.5 * a_prev[i, k] * dt * dt
            v_ref[i, k] = v_prev[i, k] + a_prev[i, k] * dt
            if not (math.isfinite(p_ref[i, k]) and math.isfinite(v_ref[i, k])):
                fresh = True
        if fresh:
            for k in range(3):
                p_ref[i, k] = r[i, k]
                v_ref[i, k] = v[i, k]
        for ref, meas, bound in ((p_ref, r, leash_p), (v_ref, v, leash_v)):
            dx = ref[i, 0] - meas[i, 0]
            dy = ref[i, 1] - meas[i, 1]
            dz = ref[i, 2] - meas[i, 2]
            dist = math.sqrt(dx * dx + dy * dy + dz * dz)
            if dist > bound:
                c = bound / dist
                ref[i, 0] = meas[i, 0] + dx * c
                ref[i, 1] = meas[i, 1] + dy * c
                ref[i, 2] = meas[i, 2] + dz * c
                leashed[i] = True
        for k in range(3):
            p_sp[i, k] = p_ref[i, k] + v_ref[i, k] * period + 0.5 * a_sp[i, k] * period * period
            v_sp[i, k] = v_ref[i, k] + a_sp[i, k] * period
    return True, p_sp, v_sp, a_sp, p_ref, v_ref, leashed


@njit(cache=True)
def cv_predict_steps(x: np.ndarray, p: np.ndarray, dt: np.ndarray, q: float):
    """``x' = F x``, ``P' = F P F^T + Q(|dt|)`` for M filters ``x`` (M, 6), ``P`` (M, 6, 6) over
    ``dt`` (M,), in 3 x 3 blocks ``P = [[A, B], [B^T, C]]`` (``B^T`` taken from ``B``, as the
    filter keeps ``P`` symmetric); new arrays."""
    m = x.shape[0]
    xn = x.copy()
    pn = np.empty_like(p)
    for t in range(m):
        d = dt[t]
        ad = abs(d)
        q_pp = q * (ad * ad * ad / 3.0)
        q_pv = q * (ad * ad / 2.0)
        q_vv = q * ad
        for i in range(3):
            xn[t, i] = x[t, i] + d * x[t, i + 3]
        for i in range(3):
            for j in range(3):
                a = p[t, i, j]
                b = p[t, i, j + 3]
                bt = p[t, j, i + 3]
                c = p[t, i + 3, j + 3]
                eye = 1.0 if i == j else 0.0
                pn[t, i, j] = a + d * (b + bt) + d * d * c + q_pp * eye
                pn[t, i, j + 3] = b + d * c + q_pv * eye
                pn[t, j + 3, i] = b + d * c + q_pv * eye
                pn[t, i + 3, j + 3] = c + q_vv * eye
    return xn, pn


@njit(cache=True)
def cv_update_steps(x: np.ndarray, p: np.ndarray, z: np.ndarray, r: np.ndarray, block: int):
    """M filters updated with measurements ``z`` (M, 3) of variance ``r`` (M,) of the state's
    block ``block`` (0: position, 3: velocity): ``K = P H^T S^-1``, ``x += K (z - H x)``,
    ``P = (I - K H) P (I - K H)^T + K R K^T`` (Joseph form, as filterpy); new arrays."""
    m = x.shape[0]
    xn = x.copy()
    pn = np.empty_like(p)
    s = np.empty((3, 3))
    gain = np.empty((6, 3))
    mm = np.empty((6, 6))
    for t in range(m):
        for i in range(3):
            for j in range(3):
                s[i, j] = p[t, block + i, block + j] + (r[t] if i == j else 0.0)
        s_inv = np.linalg.inv(s)
        for i in range(6):
            for j in range(3):
                g = 0.0
                for k in range(3):
                    g += p[t, i, block + k] * s_inv[k, j]
                gain[i, j] = g
        for i in range(6):
            acc = 0.0
            for k in range(3):
                acc += gain[i, k] * (z[t, k] - x[t, block + k])
            xn[t, i] = x[t, i] + acc
        for i in range(6):  # (I - K H) P
            for j in range(6):
                acc = 0.0
                for k in range(3):
                    acc += gain[i, k] * p[t, block + k, j]
                mm[i, j] = p[t, i, j] - acc
        for i in range(6):
            for j in range(6):
                a1 = 0.0
                a2 = 0.0
                for k in range(3):
                    a1 += mm[i, block + k] * gain[j, k]
                    a2 += gain[i, k] * gain[j, k]
                pn[t, i, j] = mm[i, j] - a1 + r[t] * a2
    return xn, pn


@njit(cache=True)
def screen_detections(
    z: np.ndarray,  # (K, 3) positions
    ids: np.ndarray,  # (K,) int64, < 0: anonymous
    axes: np.ndarray,  # (K, 3) semi-axes (unused unless has_axes)
    rots: np.ndarray,  # (K, 3, 3) rotations (unused unless has_rots)
    has_axes: bool,
    has_rots: bool,
    max_radius: float,
    cap: int,
):
    """The screening of :meth:`tracking.ObstacleTracker.update`: ``keep (K,)``, ``shape_ok (K,)``
    and the counts of ``non_finite`` (position), ``oversized`` (a semi-axis <= 0 or beyond
    ``max_radius``; NaN is not), ``non_finite_shape`` (kept, its shape ignored; counted only
    when a shape was given), ``duplicate_id`` (the later detections of an id) and ``overflow``
    (valid ones beyond ``cap``, in batch order), in that order."""
    k = z.shape[0]
    keep = np.ones(k, dtype=np.bool_)
    shape_ok = np.zeros(k, dtype=np.bool_)
    counts = np.zeros(5, dtype=np.int64)
    for d in range(k):
        if not (math.isfinite(z[d, 0]) and math.isfinite(z[d, 1]) and math.isfinite(z[d, 2])):
            keep[d] = False
            counts[0] += 1
            continue
        ok = has_axes
        if has_axes:
            for c in range(3):
                a = axes[d, c]
                if a <= 0.0 or a > max_radius:
                    keep[d] = False
                if not math.isfinite(a):
                    ok = False
            if not keep[d]:
                counts[1] += 1
                continue
        if has_rots:
            for i in range(3):
                for j in range(3):
                    if not math.isfinite(rots[d, i, j]):
                        ok = False
        shape_ok[d] = ok
        if (has_axes or has_rots) and not ok:
            counts[2] += 1
    order = np.argsort(ids, kind="mergesort")  # stable: equal ids in batch order
    have, last = False, 0
    for a in range(k):
        d = order[a]
        if not keep[d] or ids[d] < 0:
            continue
        if have and ids[d] == last:
            keep[d] = False
            counts[3] += 1
        else:
            have, last = True, ids[d]
    n = 0
    for d in range(k):
        if keep[d]:
            n += 1
            if n > cap:
                keep[d] = False
                counts[4] += 1
    return keep, shape_ok, counts


@njit(cache=True)
def extrapolate_rows(rows: np.ndarray, mass: float, now: float, horizon: float, max_acc: float):
    """:func:`peers.extrapolate_peers` of states packed as rows ``(N, 10)``: position,
    velocity, force (the acceleration is the force over ``mass``) and stamp (the age is
    ``now - stamp``). Returns ``ok, position (N, 3), velocity (N, 3)``; ok False where the numpy
    function would raise (a non-finite entry, a NaN age, a bad horizon or limit), which it then
    does with its reason."""
    n = rows.shape[0]
    pos = np.empty((n, 3))
    vel = np.empty((n, 3))
    if not (math.isfinite(horizon) and horizon >= 0.0 and max_acc >= 0.0):
        return False, pos, vel
    for i in range(n):
        for c in range(9):
            if not math.isfinite(rows[i, c]):
                return False, pos, vel
        age = now - rows[i, 9]
        if math.isnan(age):
            return False, pos, vel
        tau = min(max(age, 0.0), horizon)
        ax, ay, az = rows[i, 6] / mass, rows[i, 7] / mass, rows[i, 8] / mass
        if math.isfinite(max_acc):
            s = min(1.0, max_acc / max(math.sqrt(ax * ax + ay * ay + az * az), _TINY))
            ax, ay, az = ax * s, ay * s, az * s
        acc = (ax, ay, az)
        for c in range(3):
            a, v0 = acc[c], rows[i, 3 + c]
            pos[i, c] = rows[i, c] + tau * (v0 + 0.5 * a * tau)
            vel[i, c] = v0 + a * tau
    return True, pos, vel


@njit(cache=True)
def screen_merge(
    pos: np.ndarray,  # (K, 3) measured centres
    seers: np.ndarray,  # (K, 3) the position of the vehicle whose sensor saw each
    ids: np.ndarray,  # (K,) int64, < 0: unknown
    axes: np.ndarray,  # (K, 3) semi-axes
    quat: np.ndarray,  # (K, 4) orientations, wxyz
    radius: float,  # the sensing cylinder's radius
    half_height: float,  # and half height
    max_radius: float,  # the largest obstacle believed
    margin: float,  # beyond the cylinder
):
    """:func:`companion.shared_sensing.screen_seen_reference` (the companion's screening of a
    tick's detections against the sensors that saw them, then their merge by id) in one pass.
    Returns ``positions, ids, semi_axes, quaternions, identity, n_oversized, n_outside`` with
    ``identity`` True when every kept orientation is the identity (``w > 0``, no vector part)."""
    k = pos.shape[0]
    ok = np.zeros(k, dtype=np.bool_)
    n_over = 0
    n_out = 0
    for d in range(k):
        size = max(axes[d, 0], axes[d, 1], axes[d, 2])
        if math.isnan(axes[d, 0]) or math.isnan(axes[d, 1]) or math.isnan(axes[d, 2]):
            size = math.nan  # (numpy's max propagates NaN; Python's max does not)
        if not size <= max_radius:
            n_over += 1
            continue
        reach = min(size, max_radius) + margin
        dx, dy, dz = pos[d, 0] - seers[d, 0], pos[d, 1] - seers[d, 1], pos[d, 2] - seers[d, 2]
        if math.hypot(dx, dy) <= radius + reach and abs(dz) <= half_height + reach:
            ok[d] = True
        else:
            n_out += 1
    kept = np.flatnonzero(ok)
    order = kept[np.argsort(ids[kept], kind="mergesort")]  # stable: an id's in batch order
    n_unknown = 0
    n_known = 0
    last = 0
    for a in range(order.size):
        i = ids[order[a]]
        if i < 0:
            n_unknown += 1
        elif n_known == 0 or i != last:
            n_known += 1
            last = i
    n = n_known + n_unknown
    z = np.zeros((n, 3))
    out_ids = np.empty(n, dtype=np.int64)
    out_axes = np.empty((n, 3))
    out_quat = np.empty((n, 4))
    count = np.zeros(n)
    g = -1
    for a in range(order.size):  # the known ids, ascending: sums in batch order, first shape
        d = order[a]
        if ids[d] < 0:
            continue
        if g < 0 or ids[d] != out_ids[g]:
            g += 1
            out_ids[g] = ids[d]
            out_axes[g] = axes[d]
            out_quat[g] = quat[d]
        z[g] += pos[d]
        count[g] += 1.0
    for g in range(n_known):
        z[g] /= count[g]
    g = n_known
    for d in kept:  # then the unknown ones, one by one, in batch order
        if ids[d] < 0:
            z[g] = pos[d]
            out_ids[g] = ids[d]
            out_axes[g] = axes[d]
            out_quat[g] = quat[d]
            g += 1
    identity = True
    for g in range(n):
        if not (out_quat[g, 0] > 0.0) or out_quat[g, 1] != 0.0 or out_quat[g, 2] != 0.0 \
                or out_quat[g, 3] != 0.0:  # fmt: skip
            identity = False
    return z, out_ids, out_axes, out_quat, identity, n_over, n_out


@njit(cache=True)
def slot_references(s: np.ndarray, ref: np.ndarray):
    """:func:`reference.vehicle_references` at one time: the slots ``s`` (N, 3) attached to the
    formation frame, ``ref`` (24,) its position, velocity, acceleration, angular rate and
    angular acceleration (3 each) and its rotation (3 x 3, row by row). Returns ``r_d, v_d,
    a_d`` (N, 3). (No BLAS call for 3 x 3 products: its start costs more than the arithmetic.)"""
    n = s.shape[0]
    r_d = np.empty((n, 3))
    v_d = np.empty((n, 3))
    a_d = np.empty((n, 3))
    wx, wy, wz = ref[9], ref[10], ref[11]
    ax, ay, az = ref[12], ref[13], ref[14]
    for i in range(n):
        ox = ref[15] * s[i, 0] + ref[16] * s[i, 1] + ref[17] * s[i, 2]
        oy = ref[18] * s[i, 0] + ref[19] * s[i, 1] + ref[20] * s[i, 2]
        oz = ref[21] * s[i, 0] + ref[22] * s[i, 1] + ref[23] * s[i, 2]
        cx, cy, cz = wy * oz - wz * oy, wz * ox - wx * oz, wx * oy - wy * ox  # omega x p
        r_d[i, 0], r_d[i, 1], r_d[i, 2] = ref[0] + ox, ref[1] + oy, ref[2] + oz
        v_d[i, 0], v_d[i, 1], v_d[i, 2] = ref[3] + cx, ref[4] + cy, ref[5] + cz
        # alpha x p + omega x (omega x p)
        a_d[i, 0] = ref[6] + ((ay * oz - az * oy) + (wy * cz - wz * cy))
        a_d[i, 1] = ref[7] + ((az * ox - ax * oz) + (wz * cx - wx * cz))
        a_d[i, 2] = ref[8] + ((ax * oy - ay * ox) + (wx * cy - wy * cx))
    return r_d, v_d, a_d


@njit(cache=True)
def law_step(
    slots: np.ndarray,  # (N, 3) the formation's slots, local frame
    ref: np.ndarray,  # (24,) the formation reference (slot_references)
    r: np.ndarray,  # (N, 3) positions
    v: np.ndarray,  # (N, 3) velocities
    mass: np.ndarray,  # (N,) kg
    reference_freestream: bool,  # v_inf = v_d (else the vehicles' own velocities)
    op: np.ndarray,  # (M, 3) sphere centres
    ov: np.ndarray,  # (M, 3) their velocities
    bound: np.ndarray,  # (M,) their physical radii
    eps: np.ndarray,  # (M,) their buffers
    owner: np.ndarray,  # (M,) the vehicle a column is (-1: an obstacle)
    flow: np.ndarray,  # (9,) k_h, sensing r, sensing h, min |U|^2, escape speed, ramp,
    # gate width, miss gate, side offset
    prev_activity: np.ndarray,  # the law's state, its graph and dt: as blend_tail's
    prev_release: np.ndarray,
    prev_integral: np.ndarray,
    e: np.ndarray,
    lengths: np.ndarray,
    dt: float,
    gravity: float,
    law: np.ndarray,  # (13,) blend_tail's gains but gravity: kp, kd, activity_scale .. avoid_kd
    m_obs: int,  # the first m_obs columns are obstacles, the others peers
):
    """One tick of :func:`law.formation_command` (``"blend"``, spheres, the dense damped solve)
    in one call: :func:`slot_references`, :func:`sphere_chain` and :func:`blend_tail` in
    sequence, as ``formation_command`` runs them one by one. Returns ``ok, r_d, v_d, a_d, v_h,
    f_h, active, inside, deflection, order`` then what :func:`blend_tail` returns after ok."""
    r_d, v_d, a_d = slot_references(slots, ref)
    vinf = v_d if reference_freestream else v
    v_h, active, inside, deflection, order = sphere_chain(
        r, v, vinf, op, ov, bound, eps, owner, flow[1], flow[2], flow[3], flow[4], flow[5],
        flow[6], flow[7], flow[8],
    )
    f_h = flow[0] * (v_h - v)
    ok, f_cmd, f_s, f_g, f_c, c, c_dot, w_edge, integral, act, rel = blend_tail(
        r, v, mass, r_d, a_d, vinf, v_h, f_h, deflection, inside[:, :m_obs], prev_activity,
        prev_release,
        prev_integral, e, lengths, dt, law[0], law[1], gravity, law[2], law[3], law[4], law[5],
        law[6], law[7], law[8], law[9], law[10], law[11], law[12],
    )  # fmt: skip
    return (ok, r_d, v_d, a_d, v_h, f_h, active, inside, deflection, order,
            f_cmd, f_s, f_g, f_c, c, c_dot, w_edge, integral, act, rel)  # fmt: skip

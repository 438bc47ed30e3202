"""The compiled (numba, scalar) controller of the simulated flight stack, one vehicle per call:
the PX4-style cascade (estimators, velocity loop and its thrust vector, attitude, rate loop,
mixer) that :func:`sim_bridge.flight_stack.step_many` runs at every physics step.
:mod:`sim_bridge.flight_reference` is its readable numpy twin; ``tests/test_flight_stack.py``
holds the two equal. Everything here is compiled into (and cached with) the step kernel."""

import math

from numba import njit

from sim_bridge.dynamics import P_G, P_KT, P_WMAX, P_WMIN
from sim_bridge.flight_layout import (
    C_ACC_SP,
    C_INIT,
    C_OMEGA_DOT,
    C_OMEGA_PREV,
    C_Q_SP,
    C_RATE_INT,
    C_RATE_SP,
    C_SAT,
    C_THRUST_SP,
    C_TORQUE_SP,
    C_VEL_DOT,
    C_VEL_INT,
    C_VEL_PREV,
    C_VEL_SP,
    C_YAW_HOLD,
    FLT_EPS,
    G_ATT_P,
    G_DGYRO_LP,
    G_RATE_D,
    G_RATE_FF,
    G_RATE_I,
    G_RATE_ILIM,
    G_RATE_MAX,
    G_RATE_P,
    G_TAU_SCALE,
    G_THR_HOVER,
    G_THR_IDLE,
    G_THR_MAX,
    G_THR_MIN,
    G_THR_XY_MARG,
    G_THRUST_MAX_N,
    G_TILT_MAX,
    G_VELD_LP,
    G_XY_P,
    G_XY_VEL_D,
    G_XY_VEL_I,
    G_XY_VEL_MAX,
    G_XY_VEL_P,
    G_YAW_WEIGHT,
    G_Z_P,
    G_Z_VEL_D,
    G_Z_VEL_DN,
    G_Z_VEL_I,
    G_Z_VEL_P,
    G_Z_VEL_UP,
    I_FACTOR_RATE,
    KIND_ATTITUDE,
    KIND_IDLE,
    KIND_RATES,
    KIND_TRAJECTORY,
    M_ACC_XY,
    M_ACC_Z,
    M_CLIMB_RATE_THRUST,
    M_POS_XY,
    M_POS_Z,
    M_VEL_XY,
    M_VEL_Z,
    M_YAW,
    M_YAW_RATE,
    SV_ACC,
    SV_POS,
    SV_QUAT,
    SV_RATES,
    SV_THRUST,
    SV_VEL,
    SV_VXY_MAX,
    SV_VZ_DN_MAX,
    SV_VZ_UP_MAX,
    SV_YAW,
    SV_YAW_RATE,
)


@njit(cache=False)  # compiled into (and cached with) the kernel
def _lp_alpha(dt, fc):  # pragma: no cover - compiled
    if fc <= 0.0:
        return 1.0
    rc = 1.0 / (2.0 * math.pi * fc)
    return dt / (dt + rc)


@njit(cache=False)  # compiled into (and cached with) the kernel
def _qmul(aw, ax, ay, az, bw, bx, by, bz):  # pragma: no cover - compiled
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


@njit(cache=False)  # compiled into (and cached with) the kernel
def _canon(w, x, y, z):  # pragma: no cover - compiled
    """PX4 Quaternion::canonical(): sign of the first component with |.| > FLT_EPSILON."""
    if abs(w) > FLT_EPS:
        s = 1.0 if w > 0.0 else -1.0
    elif abs(x) > FLT_EPS:
        s = 1.0 if x > 0.0 else -1.0
    elif abs(y) > FLT_EPS:
        s = 1.0 if y > 0.0 else -1.0
    elif abs(z) > FLT_EPS:
        s = 1.0 if z > 0.0 else -1.0
    else:
        s = 1.0
    return w * s, x * s, y * s, z * s


@njit(cache=False)  # compiled into (and cached with) the kernel
def _quat_from_dcm(r00, r01, r02, r10, r11, r12, r20, r21, r22):  # pragma: no cover
    """PX4 Quaternion(Dcm) (Shepperd)."""
    t = r00 + r11 + r22
    if t > 0.0:
        t = math.sqrt(1.0 + t)
        w = 0.5 * t
        t = 0.5 / t
        return w, (r21 - r12) * t, (r02 - r20) * t, (r10 - r01) * t
    if r00 > r11 and r00 > r22:
        t = math.sqrt(1.0 + r00 - r11 - r22)
        x = 0.5 * t
        t = 0.5 / t
        return (r21 - r12) * t, x, (r10 + r01) * t, (r02 + r20) * t
    if r11 > r22:
        t = math.sqrt(1.0 - r00 + r11 - r22)
        y = 0.5 * t
        t = 0.5 / t
        return (r02 - r20) * t, (r10 + r01) * t, y, (r21 + r12) * t
    t = math.sqrt(1.0 - r00 - r11 + r22)
    z = 0.5 * t
    t = 0.5 / t
    return (r10 - r01) * t, (r02 + r20) * t, (r21 + r12) * t, z


@njit(cache=False)  # compiled into (and cached with) the kernel
def _bodyz_to_attitude(bx, by, bz, yaw):  # pragma: no cover - compiled
    """PX4 ControlMath::bodyzToAttitude in ENU/FLU: body z along (bx, by, bz), heading yaw."""
    if bx * bx + by * by + bz * bz < FLT_EPS:
        bz = 1.0
    n = math.sqrt(bx * bx + by * by + bz * bz)
    bx /= n
    by /= n
    bz /= n
    ycx = -math.sin(yaw)
    ycy = math.cos(yaw)
    # body_x = y_C x body_z  (y_C has no z component)
    xx = ycy * bz
    xy = -ycx * bz
    xz = ycx * by - ycy * bx
    if bz < 0.0:
        xx, xy, xz = -xx, -xy, -xz
    if abs(bz) < 1e-6:
        xx, xy, xz = 0.0, 0.0, 1.0
    n = math.sqrt(xx * xx + xy * xy + xz * xz)
    xx /= n
    xy /= n
    xz /= n
    # body_y = body_z x body_x
    yx = by * xz - bz * xy
    yy = bz * xx - bx * xz
    yz = bx * xy - by * xx
    return _quat_from_dcm(xx, yx, bx, xy, yy, by, xz, yz, bz)


@njit(cache=False)  # compiled into (and cached with) the kernel
def _attitude_control(qw, qx, qy, qz, dw, dx, dy, dz, yaw_rate_ff, g):  # pragma: no cover
    """PX4 AttitudeControl::update: body-rate setpoint (FLU, rad/s) from attitude error."""
    ezx = 2.0 * (qx * qz + qw * qy)
    ezy = 2.0 * (qy * qz - qw * qx)
    ezz = qw * qw - qx * qx - qy * qy + qz * qz
    dzx = 2.0 * (dx * dz + dw * dy)
    dzy = 2.0 * (dy * dz - dw * dx)
    dzz = dw * dw - dx * dx - dy * dy + dz * dz
    # quaternion rotating e_z onto e_z_d (matrix::Quaternion(src, dst))
    crx = ezy * dzz - ezz * dzy
    cry = ezz * dzx - ezx * dzz
    crz = ezx * dzy - ezy * dzx
    dot = ezx * dzx + ezy * dzy + ezz * dzz
    if math.sqrt(crx * crx + cry * cry + crz * crz) < 1e-5 and dot < 0.0:
        ax_ = abs(ezx)
        ay_ = abs(ezy)
        az_ = abs(ezz)
        if ax_ < ay_:
            if ax_ < az_:
                ux, uy, uz = 1.0, 0.0, 0.0
            else:
                ux, uy, uz = 0.0, 0.0, 1.0
        else:
            if ay_ < az_:
                ux, uy, uz = 0.0, 1.0, 0.0
            else:
                ux, uy, uz = 0.0, 0.0, 1.0
        rw = 0.0
        rx = ezy * uz - ezz * uy
        ry = ezz * ux - ezx * uz
        rz = ezx * uy - ezy * ux
    else:
        rw = dot + math.sqrt((ezx * ezx + ezy * ezy + ezz * ezz) * (dzx * dzx + dzy * dzy
                                                                     + dzz * dzz))
        rx, ry, rz = crx, cry, crz
    n = math.sqrt(rw * rw + rx * rx + ry * ry + rz * rz)
    rw /= n
    rx /= n
    ry /= n
    rz /= n
    if abs(rx) > 1.0 - 1e-5 or abs(ry) > 1.0 - 1e-5:
        rw, rx, ry, rz = dw, dx, dy, dz
    else:
        rw, rx, ry, rz = _qmul(rw, rx, ry, rz, qw, qx, qy, qz)
    # mix full and reduced attitude: yaw part weighted by yaw_weight
    mw, mx, my, mz = _qmul(rw, -rx, -ry, -rz, dw, dx, dy, dz)
    mw, mx, my, mz = _canon(mw, mx, my, mz)
    mw = min(max(mw, -1.0), 1.0)
    mz = min(max(mz, -1.0), 1.0)
    yw = g[G_YAW_WEIGHT]
    fw, fx, fy, fz = _qmul(rw, rx, ry, rz, math.cos(yw * math.acos(mw)), 0.0, 0.0,
                           math.sin(yw * math.asin(mz)))
    # error quaternion q^-1 qd
    ew, ex, ey, ez = _qmul(qw, -qx, -qy, -qz, fw, fx, fy, fz)
    ew, ex, ey, ez = _canon(ew, ex, ey, ez)
    rp = 2.0 * ex * g[G_ATT_P]
    rq = 2.0 * ey * g[G_ATT_P + 1]
    rr = 2.0 * ez * g[G_ATT_P + 2]
    # yaw-rate feed-forward about inertial z, expressed in the body frame (third row of R)
    rp += 2.0 * (qx * qz - qw * qy) * yaw_rate_ff
    rq += 2.0 * (qy * qz + qw * qx) * yaw_rate_ff
    rr += (qw * qw - qx * qx - qy * qy + qz * qz) * yaw_rate_ff
    return _limit_rates(rp, rq, rr, g)


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _limit_rates(rp, rq, rr, g):  # pragma: no cover - compiled
    """A body-rate setpoint within ``MC_*RATE_MAX``."""
    lim = g[G_RATE_MAX]
    rp = min(max(rp, -lim), lim)
    lim = g[G_RATE_MAX + 1]
    rq = min(max(rq, -lim), lim)
    lim = g[G_RATE_MAX + 2]
    rr = min(max(rr, -lim), lim)
    return rp, rq, rr


@njit(cache=False)  # compiled into (and cached with) the kernel
def _wrap_pi(a):  # pragma: no cover - compiled
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _estimate_rates(s, c, g, dt, yaw):  # pragma: no cover - compiled
    """The estimators: filtered derivatives of velocity and body rates (seeded on the
    first call, when the yaw hold starts at the current yaw)."""
    if c[C_INIT] == 0.0:
        for j in range(3):
            c[C_VEL_PREV + j] = s[3 + j]
            c[C_VEL_DOT + j] = 0.0
            c[C_OMEGA_PREV + j] = s[10 + j]
            c[C_OMEGA_DOT + j] = 0.0
        c[C_YAW_HOLD] = yaw
        c[C_INIT] = 1.0
    av = _lp_alpha(dt, g[G_VELD_LP])
    ao = _lp_alpha(dt, g[G_DGYRO_LP])
    for j in range(3):
        raw = (s[3 + j] - c[C_VEL_PREV + j]) / dt
        c[C_VEL_DOT + j] += av * (raw - c[C_VEL_DOT + j])
        c[C_VEL_PREV + j] = s[3 + j]
        raw = (s[10 + j] - c[C_OMEGA_PREV + j]) / dt
        c[C_OMEGA_DOT + j] += ao * (raw - c[C_OMEGA_DOT + j])
        c[C_OMEGA_PREV + j] = s[10 + j]


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _stop_motors(s, c, kind, g, ph, yaw, wcmd):  # pragma: no cover - compiled
    """OFF (or anything unknown): motors stopped; IDLE: ground idle. Resets the loops."""
    wmin = ph[P_WMIN]
    wmax = ph[P_WMAX]
    for j in range(3):
        c[C_VEL_INT + j] = 0.0
        c[C_RATE_INT + j] = 0.0
        c[C_RATE_SP + j] = 0.0
        c[C_TORQUE_SP + j] = 0.0
    for j in range(6):
        c[C_SAT + j] = 0.0
    c[C_YAW_HOLD] = yaw
    c[C_Q_SP] = s[6]
    c[C_Q_SP + 1] = s[7]
    c[C_Q_SP + 2] = s[8]
    c[C_Q_SP + 3] = s[9]
    if kind == KIND_IDLE:
        thr = g[G_THR_IDLE]
        w = math.sqrt(thr * g[G_THRUST_MAX_N] / (4.0 * ph[P_KT]))
        w = min(max(w, wmin), wmax)
    else:
        thr = 0.0
        w = wmin
    c[C_THRUST_SP] = thr
    for j in range(4):
        wcmd[j] = w


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _velocity_setpoint(s, mask, sv, g, vup, vdn):  # pragma: no cover - compiled
    """The velocity setpoint of a trajectory setpoint: the position loop's P term plus the
    feed-forward velocity (whichever the mask uses), limited. Returns ``vsx, vsy, vsz,
    has_vxy, has_vz``."""
    vxy_max = sv[SV_VXY_MAX] if sv[SV_VXY_MAX] > 0.0 else g[G_XY_VEL_MAX]
    has_vxy = False
    has_vz = False
    vsx = 0.0
    vsy = 0.0
    vsz = 0.0
    if mask & M_POS_XY:
        vsx = g[G_XY_P] * (sv[SV_POS] - s[0])
        vsy = g[G_XY_P] * (sv[SV_POS + 1] - s[1])
        if mask & M_VEL_XY:
            vsx += sv[SV_VEL]
            vsy += sv[SV_VEL + 1]
        has_vxy = True
    elif mask & M_VEL_XY:
        vsx = sv[SV_VEL]
        vsy = sv[SV_VEL + 1]
        has_vxy = True
    if mask & M_POS_Z:
        vsz = g[G_Z_P] * (sv[SV_POS + 2] - s[2])
        if mask & M_VEL_Z:
            vsz += sv[SV_VEL + 2]
        has_vz = True
    elif mask & M_VEL_Z:
        vsz = sv[SV_VEL + 2]
        has_vz = True
    if has_vxy:
        nv = math.sqrt(vsx * vsx + vsy * vsy)
        if nv > vxy_max:
            vsx *= vxy_max / nv
            vsy *= vxy_max / nv
    if has_vz:
        vsz = min(max(vsz, -vdn), vup)
    return vsx, vsy, vsz, has_vxy, has_vz


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _thrust_vector(ax, ay, az, grav, hover, g):  # pragma: no cover - compiled
    """An acceleration setpoint as a normalised thrust vector ``tx, ty, tz``: tilt-limited,
    at least the minimum thrust, vertical priority with a horizontal margin."""
    # acceleration -> thrust direction (decoupled: vertical acceleration does not tilt)
    bx = ax
    by = ay
    bz = grav
    nb = math.sqrt(bx * bx + by * by + bz * bz)
    bx /= nb
    by /= nb
    bz /= nb
    tilt_max = g[G_TILT_MAX]
    if bz < math.cos(tilt_max):
        nh = math.sqrt(bx * bx + by * by)
        bx = bx / nh * math.sin(tilt_max)
        by = by / nh * math.sin(tilt_max)
        bz = math.cos(tilt_max)
    coll = (az + grav) * (hover / grav) / bz
    if coll < g[G_THR_MIN]:
        coll = g[G_THR_MIN]
    tx = bx * coll
    ty = by * coll
    tz = bz * coll
    # vertical priority, keeping a horizontal margin
    thr_max = g[G_THR_MAX]
    txy = math.sqrt(tx * tx + ty * ty)
    alloc_h = min(txy, g[G_THR_XY_MARG])
    tz_max2 = thr_max * thr_max - alloc_h * alloc_h
    tz_max = math.sqrt(tz_max2) if tz_max2 > 0.0 else 0.0
    if tz > tz_max:
        tz = tz_max
    txy_max2 = thr_max * thr_max - tz * tz
    txy_max = math.sqrt(txy_max2) if txy_max2 > 0.0 else 0.0
    if txy > txy_max:
        tx = tx / txy * txy_max
        ty = ty / txy * txy_max
    return tx, ty, tz


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _trajectory_control(s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt):  # pragma: no cover
    """Position, velocity and acceleration setpoints through the velocity loop (with its
    integrators) to an attitude and thrust: ``dw, dx, dy, dz, thrust, yaw_rate_ff``. Records
    the acceleration and velocity setpoints in ``c``."""
    vx = s[3]
    vy = s[4]
    vz = s[5]
    yaw_rate_ff = 0.0
    vsx, vsy, vsz, has_vxy, has_vz = _velocity_setpoint(s, mask, sv, g, vup, vdn)
    ax = 0.0
    ay = 0.0
    az = 0.0
    if mask & M_ACC_XY:
        ax = sv[SV_ACC]
        ay = sv[SV_ACC + 1]
    if mask & M_ACC_Z:
        az = sv[SV_ACC + 2]
    ex = 0.0
    ey = 0.0
    ez = 0.0
    if has_vxy:
        ex = vsx - vx
        ey = vsy - vy
        ax += g[G_XY_VEL_P] * ex + c[C_VEL_INT] - g[G_XY_VEL_D] * c[C_VEL_DOT]
        ay += g[G_XY_VEL_P] * ey + c[C_VEL_INT + 1] - g[G_XY_VEL_D] * c[C_VEL_DOT + 1]
    if has_vz:
        ez = vsz - vz
        az += g[G_Z_VEL_P] * ez + c[C_VEL_INT + 2] - g[G_Z_VEL_D] * c[C_VEL_DOT + 2]
    tx, ty, tz = _thrust_vector(ax, ay, az, grav, hover, g)
    thr_max = g[G_THR_MAX]
    # integrator anti-windup
    if (tz <= g[G_THR_MIN] and ez <= 0.0) or (tz >= thr_max and ez >= 0.0):
        ez = 0.0
    if has_vxy:
        apx = tx * grav / hover
        apy = ty * grav / hover
        if ax * ax + ay * ay > apx * apx + apy * apy:
            lx = apx
            ly = apy
        else:
            lx = ax
            ly = ay
        arw = 2.0 / g[G_XY_VEL_P]
        ex -= arw * (ax - lx)
        ey -= arw * (ay - ly)
    if not landed:
        if has_vxy:
            c[C_VEL_INT] += ex * g[G_XY_VEL_I] * dt
            c[C_VEL_INT + 1] += ey * g[G_XY_VEL_I] * dt
        if has_vz:
            iz = c[C_VEL_INT + 2] + ez * g[G_Z_VEL_I] * dt
            c[C_VEL_INT + 2] = min(max(iz, -grav), grav)
    # yaw
    if mask & M_YAW:
        yaw_sp = sv[SV_YAW]
        c[C_YAW_HOLD] = yaw_sp
    elif mask & M_YAW_RATE:
        c[C_YAW_HOLD] = _wrap_pi(c[C_YAW_HOLD] + sv[SV_YAW_RATE] * dt)
        yaw_sp = c[C_YAW_HOLD]
    else:
        yaw_sp = c[C_YAW_HOLD]
    if mask & M_YAW_RATE:
        yaw_rate_ff = sv[SV_YAW_RATE]
    dw, dx, dy, dz = _bodyz_to_attitude(tx, ty, tz, yaw_sp)
    thrust = math.sqrt(tx * tx + ty * ty + tz * tz)
    c[C_ACC_SP] = ax
    c[C_ACC_SP + 1] = ay
    c[C_ACC_SP + 2] = az
    c[C_VEL_SP] = vsx if has_vxy else 0.0
    c[C_VEL_SP + 1] = vsy if has_vxy else 0.0
    c[C_VEL_SP + 2] = vsz if has_vz else 0.0
    return dw, dx, dy, dz, thrust, yaw_rate_ff


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _attitude_setpoint(s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt):  # pragma: no cover
    """An attitude setpoint with a thrust, or with a climb rate through the vertical velocity
    loop (``M_CLIMB_RATE_THRUST``): ``dw, dx, dy, dz, thrust, yaw_rate_ff``."""
    vz = s[5]
    yaw_rate_ff = 0.0
    dw = sv[SV_QUAT]
    dx = sv[SV_QUAT + 1]
    dy = sv[SV_QUAT + 2]
    dz = sv[SV_QUAT + 3]
    nq = math.sqrt(dw * dw + dx * dx + dy * dy + dz * dz)
    dw /= nq
    dx /= nq
    dy /= nq
    dz /= nq
    if mask & M_CLIMB_RATE_THRUST:
        u = sv[SV_THRUST]
        vsz = (u - 0.5) * 2.0 * (vup if u >= 0.5 else vdn)
        ez = vsz - vz
        az = g[G_Z_VEL_P] * ez + c[C_VEL_INT + 2] - g[G_Z_VEL_D] * c[C_VEL_DOT + 2]
        r33 = dw * dw - dx * dx - dy * dy + dz * dz
        r33 = max(r33, math.cos(g[G_TILT_MAX]))
        thrust = (az + grav) * (hover / grav) / r33
        thrust = min(max(thrust, g[G_THR_MIN]), g[G_THR_MAX])
        if (thrust <= g[G_THR_MIN] and ez <= 0.0) or (thrust >= g[G_THR_MAX] and ez >= 0.0):
            ez = 0.0
        if not landed:
            iz = c[C_VEL_INT + 2] + ez * g[G_Z_VEL_I] * dt
            c[C_VEL_INT + 2] = min(max(iz, -grav), grav)
        c[C_ACC_SP + 2] = az
        c[C_VEL_SP + 2] = vsz
    else:
        thrust = min(max(sv[SV_THRUST], 0.0), 1.0)
    if mask & M_YAW_RATE:
        yaw_rate_ff = sv[SV_YAW_RATE]
    c[C_YAW_HOLD] = math.atan2(2.0 * (dw * dz + dx * dy), 1.0 - 2.0 * (dy * dy + dz * dz))
    return dw, dx, dy, dz, thrust, yaw_rate_ff


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _rate_control(s, landed, c, g, rsp_p, rsp_q, rsp_r, dt):  # pragma: no cover
    """The rate controller: normalised torques ``tau0, tau1, tau2`` for the body-rate
    setpoint; its integrators stop where the mixer saturated."""
    tau0 = 0.0
    tau1 = 0.0
    tau2 = 0.0
    for a in range(3):
        if a == 0:
            rsp = rsp_p
        elif a == 1:
            rsp = rsp_q
        else:
            rsp = rsp_r
        e = rsp - s[10 + a]
        t = (g[G_RATE_P + a] * e + c[C_RATE_INT + a] - g[G_RATE_D + a] * c[C_OMEGA_DOT + a]
             + g[G_RATE_FF + a] * rsp)
        if not landed:
            if c[C_SAT + 2 * a] > 0.0 and e > 0.0:
                e = 0.0
            if c[C_SAT + 2 * a + 1] > 0.0 and e < 0.0:
                e = 0.0
            fi = e / I_FACTOR_RATE
            fi = max(0.0, 1.0 - fi * fi)
            ri = c[C_RATE_INT + a] + fi * g[G_RATE_I + a] * e * dt
            lim = g[G_RATE_ILIM + a]
            c[C_RATE_INT + a] = min(max(ri, -lim), lim)
        if a == 0:
            tau0 = t
        elif a == 1:
            tau1 = t
        else:
            tau2 = t
    return tau0, tau1, tau2


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _yaw_room(f0, f1, f2, f3, y0, y1, y2, y3, lo2, hi2):  # pragma: no cover - compiled
    """How much of the yaw part ``y`` fits on top of the motors' ``f`` within ``[lo2, hi2]``:
    the largest ``k <= 1`` (before clipping at 0)."""
    ks = 1.0
    for j in range(4):
        if j == 0:
            fj = f0
            yj = y0
        elif j == 1:
            fj = f1
            yj = y1
        elif j == 2:
            fj = f2
            yj = y2
        else:
            fj = f3
            yj = y3
        if yj > 0.0:
            ks = min(ks, (hi2 - fj) / yj)
        elif yj < 0.0:
            ks = min(ks, (lo2 - fj) / yj)
    return ks


@njit(cache=False, inline="always")  # inlined into (and cached with) the kernel
def _mix(c, thrust, tau0, tau1, tau2, g, ainv, wmin, wmax, wcmd):  # pragma: no cover
    """The mixer: ``A^-1`` on ``[T, tau]``, thrust, roll and pitch first, yaw scaled into what
    is left; writes the motor speed commands ``wcmd`` and the saturation flags."""
    big_t = thrust * g[G_THRUST_MAX_N]
    t_x = tau0 * g[G_TAU_SCALE]
    t_y = tau1 * g[G_TAU_SCALE + 1]
    t_z = tau2 * g[G_TAU_SCALE + 2]
    lo2 = wmin * wmin
    hi2 = wmax * wmax
    f0 = ainv[0, 0] * big_t
    f1 = ainv[1, 0] * big_t
    f2 = ainv[2, 0] * big_t
    f3 = ainv[3, 0] * big_t
    r0 = ainv[0, 1] * t_x + ainv[0, 2] * t_y
    r1 = ainv[1, 1] * t_x + ainv[1, 2] * t_y
    r2 = ainv[2, 1] * t_x + ainv[2, 2] * t_y
    r3 = ainv[3, 1] * t_x + ainv[3, 2] * t_y
    y0 = ainv[0, 3] * t_z
    y1 = ainv[1, 3] * t_z
    y2 = ainv[2, 3] * t_z
    y3 = ainv[3, 3] * t_z
    for j in range(6):
        c[C_SAT + j] = 0.0
    span = max(max(r0, r1), max(r2, r3)) - min(min(r0, r1), min(r2, r3))
    if span > hi2 - lo2:
        k = (hi2 - lo2) / span
        r0 *= k
        r1 *= k
        r2 *= k
        r3 *= k
        if t_x > 0.0:
            c[C_SAT] = 1.0
        elif t_x < 0.0:
            c[C_SAT + 1] = 1.0
        if t_y > 0.0:
            c[C_SAT + 2] = 1.0
        elif t_y < 0.0:
            c[C_SAT + 3] = 1.0
    f0 += r0
    f1 += r1
    f2 += r2
    f3 += r3
    hi = max(max(f0, f1), max(f2, f3))
    lo = min(min(f0, f1), min(f2, f3))
    shift = 0.0
    if hi > hi2:
        shift = hi2 - hi
    elif lo < lo2:
        shift = lo2 - lo
    f0 += shift
    f1 += shift
    f2 += shift
    f3 += shift
    ks = _yaw_room(f0, f1, f2, f3, y0, y1, y2, y3, lo2, hi2)
    if ks < 0.0:
        ks = 0.0
    if ks < 1.0:
        if t_z > 0.0:
            c[C_SAT + 4] = 1.0
        elif t_z < 0.0:
            c[C_SAT + 5] = 1.0
    f0 += ks * y0
    f1 += ks * y1
    f2 += ks * y2
    f3 += ks * y3
    wcmd[0] = min(max(math.sqrt(max(f0, 0.0)), wmin), wmax)
    wcmd[1] = min(max(math.sqrt(max(f1, 0.0)), wmin), wmax)
    wcmd[2] = min(max(math.sqrt(max(f2, 0.0)), wmin), wmax)
    wcmd[3] = min(max(math.sqrt(max(f3, 0.0)), wmin), wmax)


@njit(cache=False)  # compiled into (and cached with) the kernel
def control_vehicle(s, landed, c, kind, mask, sv, g, ph, ainv, dt, wcmd):  # pragma: no cover
    """One controller step for one vehicle: updates controller memory ``c`` and writes the
    motor speed commands ``wcmd`` (4,) rad/s. Mirrors
    :func:`sim_bridge.flight_reference._control_one_reference`."""
    qw = s[6]
    qx = s[7]
    qy = s[8]
    qz = s[9]
    yaw = math.atan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    grav = ph[P_G]
    _estimate_rates(s, c, g, dt, yaw)
    for j in range(3):
        c[C_ACC_SP + j] = 0.0
        c[C_VEL_SP + j] = 0.0
    if kind != KIND_TRAJECTORY and kind != KIND_ATTITUDE and kind != KIND_RATES:
        _stop_motors(s, c, kind, g, ph, yaw, wcmd)
        return
    hover = g[G_THR_HOVER]
    vup = sv[SV_VZ_UP_MAX] if sv[SV_VZ_UP_MAX] > 0.0 else g[G_Z_VEL_UP]
    vdn = sv[SV_VZ_DN_MAX] if sv[SV_VZ_DN_MAX] > 0.0 else g[G_Z_VEL_DN]
    rsp_p = 0.0
    rsp_q = 0.0
    rsp_r = 0.0
    if kind == KIND_TRAJECTORY:
        dw, dx, dy, dz, thrust, yaw_rate_ff = _trajectory_control(
            s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt
        )
    elif kind == KIND_ATTITUDE:
        dw, dx, dy, dz, thrust, yaw_rate_ff = _attitude_setpoint(
            s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt
        )
    else:  # KIND_RATES: the attitude setpoint recorded is the current attitude
        dw = qw
        dx = qx
        dy = qy
        dz = qz
        yaw_rate_ff = 0.0
        rsp_p = sv[SV_RATES]
        rsp_q = sv[SV_RATES + 1]
        rsp_r = sv[SV_RATES + 2]
        thrust = min(max(sv[SV_THRUST], 0.0), 1.0)
        c[C_YAW_HOLD] = yaw
    if kind == KIND_RATES:
        rsp_p, rsp_q, rsp_r = _limit_rates(rsp_p, rsp_q, rsp_r, g)
    else:
        rsp_p, rsp_q, rsp_r = _attitude_control(qw, qx, qy, qz, dw, dx, dy, dz,
                                                yaw_rate_ff, g)
    tau0, tau1, tau2 = _rate_control(s, landed, c, g, rsp_p, rsp_q, rsp_r, dt)
    _mix(c, thrust, tau0, tau1, tau2, g, ainv, ph[P_WMIN], ph[P_WMAX], wcmd)
    c[C_Q_SP] = dw
    c[C_Q_SP + 1] = dx
    c[C_Q_SP + 2] = dy
    c[C_Q_SP + 3] = dz
    c[C_THRUST_SP] = thrust
    c[C_RATE_SP] = rsp_p
    c[C_RATE_SP + 1] = rsp_q
    c[C_RATE_SP + 2] = rsp_r
    c[C_TORQUE_SP] = tau0
    c[C_TORQUE_SP + 1] = tau1
    c[C_TORQUE_SP + 2] = tau2

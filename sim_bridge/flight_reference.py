"""The readable numpy reference of the simulated flight stack's controller
(:mod:`sim_bridge.flight_control`), one vehicle at a time, and :func:`step_many_reference`, the
numpy twin of :func:`sim_bridge.flight_stack.step_many` (slow; for the tests that hold the
compiled kernel to it)."""

from __future__ import annotations

import numpy as np

from sim_bridge.dynamics import (
    IX_QUAT,
    P_G,
    P_KT,
    P_WMAX,
    P_WMIN,
    ground_contact_reference,
    rk4_step_reference,
    rotation_matrix,
    yaw_from_quat,
)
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
from sim_bridge.flight_stack import Setpoints, Swarm


def _q_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    aw, av = a[0], a[1:]
    bw, bv = b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def _q_conj(q: np.ndarray) -> np.ndarray:
    return np.array([q[0], -q[1], -q[2], -q[3]])


def _q_canonical(q: np.ndarray) -> np.ndarray:
    for v in q:
        if abs(v) > FLT_EPS:
            return q * np.sign(v)
    return q


def _q_from_dcm(r: np.ndarray) -> np.ndarray:
    """Rotation matrix -> quaternion (Shepperd's method, branch on the largest diagonal)."""
    t = np.trace(r)
    if t > 0.0:
        w = 0.5 * np.sqrt(1.0 + t)
        return np.array([w, (r[2, 1] - r[1, 2]) / (4 * w), (r[0, 2] - r[2, 0]) / (4 * w),
                         (r[1, 0] - r[0, 1]) / (4 * w)])
    if r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        x = 0.5 * np.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
        return np.array([(r[2, 1] - r[1, 2]) / (4 * x), x, (r[1, 0] + r[0, 1]) / (4 * x),
                         (r[0, 2] + r[2, 0]) / (4 * x)])
    if r[1, 1] > r[2, 2]:
        y = 0.5 * np.sqrt(1.0 - r[0, 0] + r[1, 1] - r[2, 2])
        return np.array([(r[0, 2] - r[2, 0]) / (4 * y), (r[1, 0] + r[0, 1]) / (4 * y), y,
                         (r[2, 1] + r[1, 2]) / (4 * y)])
    z = 0.5 * np.sqrt(1.0 - r[0, 0] - r[1, 1] + r[2, 2])
    return np.array([(r[1, 0] - r[0, 1]) / (4 * z), (r[0, 2] + r[2, 0]) / (4 * z),
                     (r[2, 1] + r[1, 2]) / (4 * z), z])


def _q_between(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Shortest-arc quaternion rotating ``src`` onto ``dst`` (matrix::Quaternion(src, dst))."""
    cr = np.cross(src, dst)
    dot = src @ dst
    if np.linalg.norm(cr) < 1e-5 and dot < 0.0:
        a = np.abs(src)
        if a[0] < a[1]:
            u = np.array([1.0, 0, 0]) if a[0] < a[2] else np.array([0, 0, 1.0])
        else:
            u = np.array([0, 1.0, 0]) if a[1] < a[2] else np.array([0, 0, 1.0])
        q = np.concatenate([[0.0], np.cross(src, u)])
    else:
        q = np.concatenate([[dot + np.sqrt((src @ src) * (dst @ dst))], cr])
    return q / np.linalg.norm(q)


def bodyz_to_attitude_reference(body_z: np.ndarray, yaw: float) -> np.ndarray:
    """Quaternion whose body z is ``body_z`` (ENU) with heading ``yaw`` (PX4 bodyzToAttitude)."""
    bz = np.array(body_z, dtype=float)
    if bz @ bz < FLT_EPS:
        bz[2] = 1.0
    bz /= np.linalg.norm(bz)
    y_c = np.array([-np.sin(yaw), np.cos(yaw), 0.0])
    bx = np.cross(y_c, bz)
    if bz[2] < 0.0:
        bx = -bx
    if abs(bz[2]) < 1e-6:
        bx = np.array([0.0, 0.0, 1.0])
    bx /= np.linalg.norm(bx)
    by = np.cross(bz, bx)
    return _q_from_dcm(np.column_stack([bx, by, bz]))


def attitude_control_reference(q: np.ndarray, qd: np.ndarray, yaw_rate_ff: float,
                               g: np.ndarray) -> np.ndarray:
    """PX4 AttitudeControl::update (reduced attitude first, yaw weighted), FLU rates rad/s."""
    r = rotation_matrix(q)[0]
    e_z = r[:, 2]
    e_z_d = rotation_matrix(qd)[0][:, 2]
    qd_red = _q_between(e_z, e_z_d)
    if abs(qd_red[1]) > 1 - 1e-5 or abs(qd_red[2]) > 1 - 1e-5:
        qd_red = qd.copy()
    else:
        qd_red = _q_mul(qd_red, q)
    q_mix = _q_canonical(_q_mul(_q_conj(qd_red), qd))
    mw = np.clip(q_mix[0], -1.0, 1.0)
    mz = np.clip(q_mix[3], -1.0, 1.0)
    w = g[G_YAW_WEIGHT]
    qd_full = _q_mul(qd_red, np.array([np.cos(w * np.arccos(mw)), 0, 0, np.sin(w * np.arcsin(mz))]))
    qe = _q_canonical(_q_mul(_q_conj(q), qd_full))
    rates = 2.0 * qe[1:] * g[G_ATT_P : G_ATT_P + 3]
    rates = rates + r[2, :] * yaw_rate_ff  # R^T e3: inertial z in the body frame
    lim = g[G_RATE_MAX : G_RATE_MAX + 3]
    return np.clip(rates, -lim, lim)


def _thrust_vector_reference(acc, grav, hover, g):
    """Reference of :func:`_thrust_vector`: the normalised thrust vector (3,) of an
    acceleration setpoint."""
    # acceleration -> thrust vector: tilt from horizontal acceleration only, tilt limited
    body_z = np.array([acc[0], acc[1], grav])
    body_z /= np.linalg.norm(body_z)
    tilt_max = g[G_TILT_MAX]
    if body_z[2] < np.cos(tilt_max):
        h = body_z[:2] / np.linalg.norm(body_z[:2])
        body_z = np.array([h[0] * np.sin(tilt_max), h[1] * np.sin(tilt_max),
                           np.cos(tilt_max)])
    coll = max((acc[2] + grav) * (hover / grav) / body_z[2], g[G_THR_MIN])
    thr = body_z * coll
    # saturate: vertical first, keeping MPC_THR_XY_MARG of horizontal thrust
    thr_max = g[G_THR_MAX]
    txy = np.hypot(thr[0], thr[1])
    alloc_h = min(txy, g[G_THR_XY_MARG])
    thr[2] = min(thr[2], np.sqrt(max(thr_max**2 - alloc_h**2, 0.0)))
    txy_max = np.sqrt(max(thr_max**2 - thr[2] ** 2, 0.0))
    if txy > txy_max:
        thr[:2] *= txy_max / txy
    return thr


def _trajectory_control_reference(s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt):
    """Reference of :func:`_trajectory_control`: ``qd, thrust, yaw_rate_ff``."""
    v = s[3:6]
    yaw_rate_ff = 0.0
    vel_int = c[C_VEL_INT : C_VEL_INT + 3]  # view: updated in place
    vel_dot = c[C_VEL_DOT : C_VEL_DOT + 3]
    vxy_max = sv[SV_VXY_MAX] if sv[SV_VXY_MAX] > 0.0 else g[G_XY_VEL_MAX]
    pos_sp, vel_ff, acc_ff = sv[SV_POS : SV_POS + 3], sv[SV_VEL : SV_VEL + 3], sv[SV_ACC :
                                                                                  SV_ACC + 3]
    vel_sp = np.zeros(3)
    has_xy = bool(mask & (M_POS_XY | M_VEL_XY))
    has_z = bool(mask & (M_POS_Z | M_VEL_Z))
    # position P (+ velocity feed-forward) -> velocity setpoint
    if mask & M_POS_XY:
        vel_sp[:2] = g[G_XY_P] * (pos_sp[:2] - s[:2]) + (vel_ff[:2] if mask & M_VEL_XY else 0)
    elif mask & M_VEL_XY:
        vel_sp[:2] = vel_ff[:2]
    if mask & M_POS_Z:
        vel_sp[2] = g[G_Z_P] * (pos_sp[2] - s[2]) + (vel_ff[2] if mask & M_VEL_Z else 0)
    elif mask & M_VEL_Z:
        vel_sp[2] = vel_ff[2]
    nxy = np.hypot(vel_sp[0], vel_sp[1])
    if has_xy and nxy > vxy_max:
        vel_sp[:2] *= vxy_max / nxy
    if has_z:
        vel_sp[2] = np.clip(vel_sp[2], -vdn, vup)
    # velocity PID -> acceleration setpoint (+ feed-forward)
    acc = np.zeros(3)
    if mask & M_ACC_XY:
        acc[:2] = acc_ff[:2]
    if mask & M_ACC_Z:
        acc[2] = acc_ff[2]
    err = np.zeros(3)
    if has_xy:
        err[:2] = vel_sp[:2] - v[:2]
        acc[:2] += g[G_XY_VEL_P] * err[:2] + vel_int[:2] - g[G_XY_VEL_D] * vel_dot[:2]
    if has_z:
        err[2] = vel_sp[2] - v[2]
        acc[2] += g[G_Z_VEL_P] * err[2] + vel_int[2] - g[G_Z_VEL_D] * vel_dot[2]
    thr = _thrust_vector_reference(acc, grav, hover, g)
    thr_max = g[G_THR_MAX]
    # anti-windup: vertical by saturation, horizontal by tracking (Rundqwist)
    if (thr[2] <= g[G_THR_MIN] and err[2] <= 0) or (thr[2] >= thr_max and err[2] >= 0):
        err[2] = 0.0
    if has_xy:
        produced = thr[:2] * grav / hover
        limited = produced if acc[:2] @ acc[:2] > produced @ produced else acc[:2]
        err[:2] -= (2.0 / g[G_XY_VEL_P]) * (acc[:2] - limited)
    if not landed:
        if has_xy:
            vel_int[:2] += err[:2] * g[G_XY_VEL_I] * dt
        if has_z:
            vel_int[2] = np.clip(vel_int[2] + err[2] * g[G_Z_VEL_I] * dt, -grav, grav)
    # yaw setpoint
    if mask & M_YAW:
        c[C_YAW_HOLD] = sv[SV_YAW]
    elif mask & M_YAW_RATE:
        c[C_YAW_HOLD] = (c[C_YAW_HOLD] + sv[SV_YAW_RATE] * dt + np.pi) % (2 * np.pi) - np.pi
    yaw_sp = c[C_YAW_HOLD]
    if mask & M_YAW_RATE:
        yaw_rate_ff = sv[SV_YAW_RATE]
    qd = bodyz_to_attitude_reference(thr, yaw_sp)
    thrust = float(np.linalg.norm(thr))
    c[C_ACC_SP : C_ACC_SP + 3] = acc
    c[C_VEL_SP : C_VEL_SP + 3] = [vel_sp[0] if has_xy else 0.0,
                                  vel_sp[1] if has_xy else 0.0,
                                  vel_sp[2] if has_z else 0.0]
    return qd, thrust, yaw_rate_ff


def _attitude_setpoint_reference(s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt):
    """Reference of :func:`_attitude_setpoint`: ``qd, thrust, yaw_rate_ff``."""
    v = s[3:6]
    yaw_rate_ff = 0.0
    vel_int = c[C_VEL_INT : C_VEL_INT + 3]  # view: updated in place
    vel_dot = c[C_VEL_DOT : C_VEL_DOT + 3]
    qd = sv[SV_QUAT : SV_QUAT + 4] / np.linalg.norm(sv[SV_QUAT : SV_QUAT + 4])
    if mask & M_CLIMB_RATE_THRUST:
        u = sv[SV_THRUST]
        vz_sp = (u - 0.5) * 2.0 * (vup if u >= 0.5 else vdn)
        ez = vz_sp - v[2]
        az = g[G_Z_VEL_P] * ez + vel_int[2] - g[G_Z_VEL_D] * vel_dot[2]
        r33 = max(rotation_matrix(qd)[0][2, 2], np.cos(g[G_TILT_MAX]))
        thrust = float(np.clip((az + grav) * (hover / grav) / r33, g[G_THR_MIN],
                               g[G_THR_MAX]))
        if (thrust <= g[G_THR_MIN] and ez <= 0) or (thrust >= g[G_THR_MAX] and ez >= 0):
            ez = 0.0
        if not landed:
            vel_int[2] = np.clip(vel_int[2] + ez * g[G_Z_VEL_I] * dt, -grav, grav)
        c[C_ACC_SP + 2] = az
        c[C_VEL_SP + 2] = vz_sp
    else:
        thrust = float(np.clip(sv[SV_THRUST], 0.0, 1.0))
    if mask & M_YAW_RATE:
        yaw_rate_ff = sv[SV_YAW_RATE]
    c[C_YAW_HOLD] = float(yaw_from_quat(qd)[0])
    return qd, thrust, yaw_rate_ff


def _rate_control_reference(s, landed, c, g, rate_sp, dt):
    """Reference of :func:`_rate_control`: the normalised torques (3,)."""
    om = s[10:13]
    err = rate_sp - om
    rate_int = c[C_RATE_INT : C_RATE_INT + 3]
    tau = (g[G_RATE_P : G_RATE_P + 3] * err + rate_int
           - g[G_RATE_D : G_RATE_D + 3] * c[C_OMEGA_DOT : C_OMEGA_DOT + 3]
           + g[G_RATE_FF : G_RATE_FF + 3] * rate_sp)
    if not landed:
        sat = c[C_SAT : C_SAT + 6]
        e_i = err.copy()
        e_i[(sat[0::2] > 0) & (e_i > 0)] = 0.0
        e_i[(sat[1::2] > 0) & (e_i < 0)] = 0.0
        i_factor = np.maximum(0.0, 1.0 - (e_i / I_FACTOR_RATE) ** 2)
        ilim = g[G_RATE_ILIM : G_RATE_ILIM + 3]
        rate_int[:] = np.clip(rate_int + i_factor * g[G_RATE_I : G_RATE_I + 3] * e_i * dt,
                              -ilim, ilim)

    return tau


def _mix_reference(c, thrust, tau, g, ainv, wmin, wmax):
    """Reference of :func:`_mix`: the motor speed commands (4,); sets the saturation
    flags."""
    wrench_t = thrust * g[G_THRUST_MAX_N]
    torque = tau * g[G_TAU_SCALE : G_TAU_SCALE + 3]
    lo2, hi2 = wmin**2, wmax**2
    f_thrust = ainv[:, 0] * wrench_t
    f_rp = ainv[:, 1] * torque[0] + ainv[:, 2] * torque[1]
    f_yaw = ainv[:, 3] * torque[2]
    sat = np.zeros(6)
    span = f_rp.max() - f_rp.min()
    if span > hi2 - lo2:  # roll/pitch alone exceed the range: scale them down
        f_rp = f_rp * ((hi2 - lo2) / span)
        for axis in (0, 1):
            if torque[axis] > 0:
                sat[2 * axis] = 1.0
            elif torque[axis] < 0:
                sat[2 * axis + 1] = 1.0
    f = f_thrust + f_rp
    if f.max() > hi2:  # shift collective to fit (roll/pitch kept)
        f = f + (hi2 - f.max())
    elif f.min() < lo2:
        f = f + (lo2 - f.min())
    room = np.ones(4)
    pos, neg = f_yaw > 0, f_yaw < 0
    room[pos] = (hi2 - f[pos]) / f_yaw[pos]
    room[neg] = (lo2 - f[neg]) / f_yaw[neg]
    k_yaw = max(0.0, min(1.0, room.min()))
    if k_yaw < 1.0:
        if torque[2] > 0:
            sat[4] = 1.0
        elif torque[2] < 0:
            sat[5] = 1.0
    f = f + k_yaw * f_yaw
    c[C_SAT : C_SAT + 6] = sat
    wcmd = np.clip(np.sqrt(np.maximum(f, 0.0)), wmin, wmax)

    return wcmd


def _control_one_reference(s, landed, c, kind, mask, sv, g, ph, ainv, dt):
    """Reference of :func:`sim_bridge.flight_control.control_vehicle` for one vehicle: returns
    motor commands (4,) and updates the controller memory ``c`` in place."""
    v = s[3:6]
    q = s[IX_QUAT : IX_QUAT + 4]
    om = s[10:13]
    yaw = float(yaw_from_quat(q)[0])
    grav = ph[P_G]
    if c[C_INIT] == 0.0:
        c[C_VEL_PREV : C_VEL_PREV + 3] = v
        c[C_VEL_DOT : C_VEL_DOT + 3] = 0.0
        c[C_OMEGA_PREV : C_OMEGA_PREV + 3] = om
        c[C_OMEGA_DOT : C_OMEGA_DOT + 3] = 0.0
        c[C_YAW_HOLD] = yaw
        c[C_INIT] = 1.0
    for prev, dot, val, fc in ((C_VEL_PREV, C_VEL_DOT, v, g[G_VELD_LP]),
                               (C_OMEGA_PREV, C_OMEGA_DOT, om, g[G_DGYRO_LP])):
        alpha = 1.0 if fc <= 0.0 else dt / (dt + 1.0 / (2.0 * np.pi * fc))
        raw = (val - c[prev : prev + 3]) / dt
        c[dot : dot + 3] += alpha * (raw - c[dot : dot + 3])
        c[prev : prev + 3] = val
    c[C_ACC_SP : C_ACC_SP + 3] = 0.0
    c[C_VEL_SP : C_VEL_SP + 3] = 0.0
    wmin, wmax = ph[P_WMIN], ph[P_WMAX]

    if kind not in (KIND_TRAJECTORY, KIND_ATTITUDE, KIND_RATES):
        c[C_VEL_INT : C_VEL_INT + 3] = 0.0
        c[C_RATE_INT : C_RATE_INT + 3] = 0.0
        c[C_RATE_SP : C_RATE_SP + 3] = 0.0
        c[C_TORQUE_SP : C_TORQUE_SP + 3] = 0.0
        c[C_SAT : C_SAT + 6] = 0.0
        c[C_YAW_HOLD] = yaw
        c[C_Q_SP : C_Q_SP + 4] = q
        if kind == KIND_IDLE:
            thr = g[G_THR_IDLE]
            w = np.clip(np.sqrt(thr * g[G_THRUST_MAX_N] / (4.0 * ph[P_KT])), wmin, wmax)
        else:
            thr, w = 0.0, wmin
        c[C_THRUST_SP] = thr
        return np.full(4, w)

    hover = g[G_THR_HOVER]
    vup = sv[SV_VZ_UP_MAX] if sv[SV_VZ_UP_MAX] > 0.0 else g[G_Z_VEL_UP]
    vdn = sv[SV_VZ_DN_MAX] if sv[SV_VZ_DN_MAX] > 0.0 else g[G_Z_VEL_DN]
    rate_sp = np.zeros(3)
    if kind == KIND_TRAJECTORY:
        qd, thrust, yaw_rate_ff = _trajectory_control_reference(
            s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt
        )
    elif kind == KIND_ATTITUDE:
        qd, thrust, yaw_rate_ff = _attitude_setpoint_reference(
            s, landed, c, mask, sv, g, grav, hover, vup, vdn, dt
        )
    else:
        qd, yaw_rate_ff = q.copy(), 0.0
        rate_sp = sv[SV_RATES : SV_RATES + 3].copy()
        thrust = float(np.clip(sv[SV_THRUST], 0.0, 1.0))
        c[C_YAW_HOLD] = yaw

    lim = g[G_RATE_MAX : G_RATE_MAX + 3]
    if kind == KIND_RATES:
        rate_sp = np.clip(rate_sp, -lim, lim)
    else:
        rate_sp = attitude_control_reference(q, qd, yaw_rate_ff, g)

    tau = _rate_control_reference(s, landed, c, g, rate_sp, dt)
    wcmd = _mix_reference(c, thrust, tau, g, ainv, wmin, wmax)
    c[C_Q_SP : C_Q_SP + 4] = qd
    c[C_THRUST_SP] = thrust
    c[C_RATE_SP : C_RATE_SP + 3] = rate_sp
    c[C_TORQUE_SP : C_TORQUE_SP + 3] = tau
    return wcmd


def control_reference(swarm: Swarm, commands: Setpoints, dt_s: float) -> np.ndarray:
    """Reference controller for every vehicle: (N, 4) motor commands; updates ``swarm.ctrl``."""
    st = swarm.state
    out = np.empty((swarm.n, 4))
    for i in range(swarm.n):
        out[i] = _control_one_reference(
            st.x[i], bool(st.landed[i]), swarm.ctrl[i], int(commands.kind[i]),
            int(commands.mask[i]), commands.values[i], swarm.gains_array[i], swarm.phys[i],
            swarm.alloc_inv[i], dt_s)
    return out


def step_many_reference(swarm: Swarm, commands: Setpoints, dt_s: float, n_steps: int) -> None:
    """Numpy twin of :func:`step_many` (slow; for tests)."""
    st = swarm.state
    for _ in range(n_steps):
        swarm.motor_cmd[:] = control_reference(swarm, commands, dt_s)
        x_new = rk4_step_reference(st.x, swarm.motor_cmd, swarm.phys, swarm.alloc, dt_s)
        x_new, landed = ground_contact_reference(x_new, swarm.phys, swarm.alloc)
        st.x[:] = x_new
        st.landed[:] = landed
    st.t_s += n_steps * dt_s

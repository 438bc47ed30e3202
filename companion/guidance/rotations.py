"""Quaternions, direction cosine matrices and Euler angles (pure numpy, vectorised).

Conventions (used by every guidance module; convert to NED/FRD only at the MAVLink boundary):

- Inertial frame I: the paper's z-up frame, ENU (x east, y north, z up).
- Body frame B: FLU (x forward, y left, z up); thrust acts along +z_B (paper sec. II.D,
  ``T_i/m_i e_3``).
- Quaternion ``q = [w, x, y, z]`` (scalar first, the paper's ``q0..q3``), unit norm. ``q`` is the
  attitude of B relative to I: it rotates body-frame vectors into the inertial frame,
  ``v_I = q (x) [0, v_B] (x) q*``.
- ``T_B^I`` (body -> inertial) is what :func:`quat_to_dcm` returns; ``v_I = T_B^I v_B``.
  ``T_I^B = (T_B^I)^T`` is the paper's matrix (sec. II.D) with its misprint fixed
  (row 3, column 1 is ``2(q1 q3 + q0 q2)``); see :func:`quat_to_dcm_i2b`.
- Euler angles: the 3-2-1 (yaw-pitch-roll) sequence, ``T_B^I = R_z(psi) R_y(theta) R_x(phi)``,
  stored as ``[roll phi, pitch theta, yaw psi]`` in radians along the last axis. Yaw is measured
  from +x (east) counter-clockwise about +z (up). With a FLU body, a *positive* pitch tilts the
  body z axis (thrust) towards body +x, i.e. nose *down*: the opposite sign of the NED/FRD
  convention, where positive pitch is nose up. Roll has the same physical meaning in both.

All functions broadcast over leading axes: a quaternion argument is ``(..., 4)``, a vector
``(..., 3)``, a matrix ``(..., 3, 3)``, an angle ``(...)``. No function mutates its input.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = [
    "dcm_i2b_to_euler",
    "dcm_to_euler",
    "dcm_to_quat",
    "euler_to_dcm",
    "euler_to_quat",
    "quat_conjugate",
    "quat_derivative",
    "quat_from_axis_angle",
    "quat_from_yaw",
    "quat_multiply",
    "quat_normalize",
    "quat_rotate",
    "quat_to_dcm",
    "quat_to_dcm_i2b",
    "quat_to_euler",
    "rotation_from_yaw",
    "skew",
    "wrap_angle",
]


def _f(a: ArrayLike) -> Array:
    return np.asarray(a, dtype=float)


def wrap_angle(angle: ArrayLike) -> Array:
    """Wrap angles [rad] to the interval [-pi, pi)."""
    a = _f(angle)
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def skew(v: ArrayLike) -> Array:
    """Cross-product matrix ``[v]x`` with ``[v]x w = v x w``; ``(..., 3) -> (..., 3, 3)``."""
    v = _f(v)
    z = np.zeros(v.shape[:-1])
    x, y, w = v[..., 0], v[..., 1], v[..., 2]
    return np.stack(
        [
            np.stack([z, -w, y], axis=-1),
            np.stack([w, z, -x], axis=-1),
            np.stack([-y, x, z], axis=-1),
        ],
        axis=-2,
    )


def quat_normalize(q: ArrayLike) -> Array:
    """Unit quaternion with the same rotation, sign chosen so that ``w >= 0``.

    ``q`` and ``-q`` are the same rotation; the canonical sign makes outputs comparable.
    A zero quaternion raises ``ValueError``.
    """
    q = _f(q)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n == 0.0) or not np.all(np.isfinite(n)):
        raise ValueError("quat_normalize: zero or non-finite quaternion")
    q = q / n
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_conjugate(q: ArrayLike) -> Array:
    """Conjugate ``[w, -x, -y, -z]`` (the inverse rotation for a unit quaternion)."""
    q = _f(q)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_multiply(p: ArrayLike, q: ArrayLike) -> Array:
    """Hamilton product ``p (x) q`` (apply ``q`` first, then ``p``), scalar first."""
    p, q = _f(p), _f(q)
    pw, px, py, pz = p[..., 0], p[..., 1], p[..., 2], p[..., 3]
    qw, qx, qy, qz = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            pw * qw - px * qx - py * qy - pz * qz,
            pw * qx + px * qw + py * qz - pz * qy,
            pw * qy - px * qz + py * qw + pz * qx,
            pw * qz + px * qy - py * qx + pz * qw,
        ],
        axis=-1,
    )


def quat_rotate(q: ArrayLike, v: ArrayLike) -> Array:
    """Rotate body-frame vectors into the inertial frame: ``v_I = T_B^I(q) v_B``."""
    return np.einsum("...ij,...j->...i", quat_to_dcm(q), _f(v))


def quat_from_axis_angle(axis: ArrayLike, angle: ArrayLike) -> Array:
    """Quaternion of a right-handed rotation by ``angle`` [rad] about ``axis`` (normalised)."""
    axis = _f(axis)
    angle = _f(angle)
    n = np.linalg.norm(axis, axis=-1, keepdims=True)
    if np.any(n == 0.0):
        raise ValueError("quat_from_axis_angle: zero axis")
    half = 0.5 * angle[..., None]
    return np.concatenate([np.cos(half), np.sin(half) * axis / n], axis=-1)


def quat_from_yaw(yaw: ArrayLike) -> Array:
    """Quaternion of a rotation by ``yaw`` [rad] about +z (level attitude with that heading)."""
    half = 0.5 * _f(yaw)
    z = np.zeros_like(half)
    return np.stack([np.cos(half), z, z, np.sin(half)], axis=-1)


def yaw_from_quat(q_wxyz: ArrayLike) -> float:
    """Heading [rad] of one attitude quaternion ``(w, x, y, z)``: the yaw of its z-y-x Euler
    angles (the inverse of :func:`quat_from_yaw` for a level attitude)."""
    w, x, y, z = (float(v) for v in np.asarray(q_wxyz, dtype=float).reshape(4))
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def rotation_from_yaw(yaw: ArrayLike) -> Array:
    """``R_z(yaw)``: the local->inertial matrix ``T_L^I`` of a frame yawed by ``yaw`` [rad].

    ``(...) -> (..., 3, 3)``. Columns are the local x, y, z axes expressed in the inertial frame.
    """
    yaw = _f(yaw)
    c, s = np.cos(yaw), np.sin(yaw)
    r = np.zeros(yaw.shape + (3, 3))  # (filled in place: np.stack costs more than the maths)
    r[..., 0, 0] = c
    r[..., 0, 1] = -s
    r[..., 1, 0] = s
    r[..., 1, 1] = c
    r[..., 2, 2] = 1.0
    return r


def quat_to_dcm(q: ArrayLike) -> Array:
    """``T_B^I`` (body -> inertial) of a quaternion ``[w, x, y, z]``: ``(..., 4) -> (..., 3, 3)``.

    The input is normalised first (a non-unit quaternion would scale vectors).
    """
    q = quat_normalize(q)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
        ],
        axis=-2,
    )


def quat_to_dcm_i2b(q: ArrayLike) -> Array:
    """``T_I^B`` (inertial -> body), written entry by entry as the paper's matrix (sec. II.D).

    Row 3, column 1 is ``2 (q1 q3 + q0 q2)``: the paper prints ``2 (q1 q4 + q0 q2)``, but a
    scalar-first quaternion has no ``q4``. Equals ``quat_to_dcm(q)^T``.
    """
    q = quat_normalize(q)
    q0, q1, q2, q3 = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.stack(
        [
            np.stack(
                [q0**2 + q1**2 - q2**2 - q3**2, 2 * (q1 * q2 + q0 * q3), 2 * (q1 * q3 - q0 * q2)],
                -1,
            ),
            np.stack(
                [2 * (q1 * q2 - q0 * q3), q0**2 - q1**2 + q2**2 - q3**2, 2 * (q2 * q3 + q0 * q1)],
                -1,
            ),
            np.stack(
                [2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1), q0**2 - q1**2 - q2**2 + q3**2],
                -1,
            ),
        ],
        axis=-2,
    )


def dcm_to_quat(dcm_b2i: ArrayLike) -> Array:
    """Unit quaternion (``w >= 0``) of a rotation matrix ``T_B^I``; ``(..., 3, 3) -> (..., 4)``.

    Shepperd's method: of the four algebraically equal formulas, each element uses the one with
    the largest pivot, so the result is accurate for every rotation (including 180 deg turns).
    """
    m = _f(dcm_b2i)
    m00, m01, m02 = m[..., 0, 0], m[..., 0, 1], m[..., 0, 2]
    m10, m11, m12 = m[..., 1, 0], m[..., 1, 1], m[..., 1, 2]
    m20, m21, m22 = m[..., 2, 0], m[..., 2, 1], m[..., 2, 2]
    pivots = np.stack(
        [1 + m00 + m11 + m22, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22],
        axis=-1,
    )
    k = np.argmax(pivots, axis=-1)
    # 4 * (largest component) for each candidate; the chosen pivot is >= 1.
    s = 2.0 * np.sqrt(np.maximum(np.take_along_axis(pivots, k[..., None], -1)[..., 0], 1e-300))
    cand = np.stack(
        [
            np.stack([0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s], -1),
            np.stack([(m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s], -1),
            np.stack([(m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s], -1),
            np.stack([(m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s], -1),
        ],
        axis=-2,
    )
    q = np.take_along_axis(cand, k[..., None, None], axis=-2)[..., 0, :]
    return quat_normalize(q)


def dcm_i2b_to_euler(dcm_i2b: ArrayLike) -> Array:
    """3-2-1 Euler angles ``[roll, pitch, yaw]`` [rad] from ``T_I^B`` (inertial -> body).

    The paper's formulas (sec. II.D), whose ratios are inverted, corrected (1-based indices)::

        phi   = atan2(T_I^B[2,3], T_I^B[3,3])
        theta = -asin(T_I^B[1,3])
        psi   = atan2(T_I^B[1,2], T_I^B[1,1])

    (the paper prints the two atan ratios inverted). ``T_I^B[1,3]`` is clipped to [-1, 1] against
    round-off. At ``|theta| = pi/2`` (gimbal lock) roll and yaw are not separately defined.
    """
    t = _f(dcm_i2b)
    roll = np.arctan2(t[..., 1, 2], t[..., 2, 2])
    pitch = -np.arcsin(np.clip(t[..., 0, 2], -1.0, 1.0))
    yaw = np.arctan2(t[..., 0, 1], t[..., 0, 0])
    return np.stack([roll, pitch, yaw], axis=-1)


def dcm_to_euler(dcm_b2i: ArrayLike) -> Array:
    """3-2-1 Euler angles ``[roll, pitch, yaw]`` [rad] from ``T_B^I`` (what quat_to_dcm returns).

    Roll and yaw in [-pi, pi], pitch in [-pi/2, pi/2]. Same formulas as
    :func:`dcm_i2b_to_euler` applied to the transpose.
    """
    return dcm_i2b_to_euler(np.swapaxes(_f(dcm_b2i), -1, -2))


def euler_to_dcm(euler: ArrayLike) -> Array:
    """``T_B^I = R_z(yaw) R_y(pitch) R_x(roll)`` from ``[roll, pitch, yaw]`` [rad]."""
    e = _f(euler)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    return np.stack(
        [
            np.stack([cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr], -1),
            np.stack([sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr], -1),
            np.stack([-sp, cp * sr, cp * cr], -1),
        ],
        axis=-2,
    )


def euler_to_quat(euler: ArrayLike) -> Array:
    """Quaternion ``q_z(yaw) (x) q_y(pitch) (x) q_x(roll)`` from ``[roll, pitch, yaw]`` [rad].

    Canonical sign ``w >= 0``.
    """
    e = 0.5 * _f(euler)
    cr, sr = np.cos(e[..., 0]), np.sin(e[..., 0])
    cp, sp = np.cos(e[..., 1]), np.sin(e[..., 1])
    cy, sy = np.cos(e[..., 2]), np.sin(e[..., 2])
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return quat_normalize(q)


def quat_to_euler(q: ArrayLike) -> Array:
    """3-2-1 Euler angles ``[roll, pitch, yaw]`` [rad] of a quaternion."""
    return dcm_to_euler(quat_to_dcm(q))


def quat_derivative(q: ArrayLike, omega_body: ArrayLike) -> Array:
    """``dq/dt = 1/2 q (x) [0, omega_B]`` for a body angular rate ``omega_B`` [rad/s] (FLU).

    This is the paper's ``q_dot = 1/2 B(omega) q`` written as a quaternion product.
    """
    w = _f(omega_body)
    return 0.5 * quat_multiply(_f(q), np.concatenate([np.zeros(w.shape[:-1] + (1,)), w], -1))

"""Rotations: the paper's T_I^B with paper note 13's fix, paper note 14's Euler formulas
(docs/paper-notes.md), round trips.

Reference values come from scipy's Rotation (independent implementation) or closed forms.
Tolerances: 1e-14 .. 1e-12 for exact identities (double round-off), stated per test.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from companion.guidance.rotations import (
    dcm_i2b_to_euler,
    dcm_to_euler,
    dcm_to_quat,
    euler_to_dcm,
    euler_to_quat,
    quat_conjugate,
    quat_derivative,
    quat_from_axis_angle,
    quat_from_yaw,
    quat_multiply,
    quat_normalize,
    quat_rotate,
    quat_to_dcm,
    quat_to_dcm_i2b,
    quat_to_euler,
    rotation_from_yaw,
    skew,
    wrap_angle,
    yaw_from_quat,
)

RNG = np.random.default_rng(1234)
TOL = 1e-13


def random_quats(n: int) -> np.ndarray:
    return quat_normalize(RNG.normal(size=(n, 4)))


def scipy_b2i(q: np.ndarray) -> np.ndarray:
    """scipy's matrix of the same rotation (scipy is scalar last)."""
    return Rotation.from_quat(q[..., [1, 2, 3, 0]]).as_matrix()


def paper_T_I_B_literal(q: np.ndarray, q4: float) -> np.ndarray:
    """The paper's printed T_I^B, with whatever value one plugs in for the nonexistent q4."""
    q0, q1, q2, q3 = q
    return np.array(
        [
            [q0**2 + q1**2 - q2**2 - q3**2, 2 * (q1 * q2 + q0 * q3), 2 * (q1 * q3 - q0 * q2)],
            [2 * (q1 * q2 - q0 * q3), q0**2 - q1**2 + q2**2 - q3**2, 2 * (q2 * q3 + q0 * q1)],
            [2 * (q1 * q4 + q0 * q2), 2 * (q2 * q3 - q0 * q1), q0**2 - q1**2 - q2**2 + q3**2],
        ]
    )


# ---------------------------------------------------------------------------------------------
def test_quat_to_dcm_matches_scipy_and_is_a_rotation():
    q = random_quats(200)
    m = quat_to_dcm(q)
    assert np.max(np.abs(m - scipy_b2i(q))) < TOL
    assert np.max(np.abs(m @ np.swapaxes(m, -1, -2) - np.eye(3))) < TOL
    assert np.max(np.abs(np.linalg.det(m) - 1.0)) < TOL


def test_paper_matrix_with_note_13_fixed_is_the_standard_inertial_to_body_matrix():
    q = random_quats(200)
    t_i2b = quat_to_dcm_i2b(q)
    # Standard: T_I^B = (T_B^I)^T = scipy's inverse rotation.
    assert np.max(np.abs(t_i2b - Rotation.from_quat(q[:, [1, 2, 3, 0]]).inv().as_matrix())) < TOL
    assert np.max(np.abs(t_i2b - np.swapaxes(quat_to_dcm(q), -1, -2))) < TOL
    # Row 3, column 1 is 2 (q1 q3 + q0 q2) (paper note 13).
    assert np.max(np.abs(t_i2b[:, 2, 0] - 2 * (q[:, 1] * q[:, 3] + q[:, 0] * q[:, 2]))) < TOL


def test_note_13_paper_literal_entry_is_not_orthogonal():
    """The printed 2(q1 q4 + q0 q2): only q4 := q3 makes the matrix orthonormal."""
    q = quat_normalize(np.array([0.7, 0.3, -0.5, 0.4]))
    for q4 in (0.0, q[0], q[1], q[2]):  # readings of the nonexistent q4 other than q3
        lit = paper_T_I_B_literal(q, q4)
        assert np.max(np.abs(lit @ lit.T - np.eye(3))) > 1e-2
    fixed = paper_T_I_B_literal(q, q[3])
    assert np.max(np.abs(fixed @ fixed.T - np.eye(3))) < TOL
    assert np.max(np.abs(fixed - quat_to_dcm_i2b(q))) < TOL


def test_note_14_paper_literal_euler_formulas_give_wrong_angles_fixed_ones_right():
    roll, pitch, yaw = 0.3, -0.2, 2.5
    t = Rotation.from_euler("ZYX", [yaw, pitch, roll]).inv().as_matrix()  # T_I^B, independent
    # Paper as printed (1-based): phi = atan(T33/T23), theta = -asin(T13), psi = atan(T11/T12).
    phi_lit = np.arctan(t[2, 2] / t[1, 2])
    psi_lit = np.arctan(t[0, 0] / t[0, 1])
    theta_lit = -np.arcsin(t[0, 2])
    assert abs(phi_lit - roll) > 0.5
    assert abs(wrap_angle(psi_lit - yaw)) > 0.5
    assert abs(theta_lit - pitch) < TOL  # the pitch formula is right
    # paper note 14: phi = atan2(T23, T33), theta = -asin(T13), psi = atan2(T12, T11).
    assert np.max(np.abs(dcm_i2b_to_euler(t) - [roll, pitch, yaw])) < TOL
    assert np.max(np.abs(dcm_to_euler(t.T) - [roll, pitch, yaw])) < TOL


def test_euler_321_matches_scipy_intrinsic_zyx():
    e = np.column_stack(
        [
            RNG.uniform(-np.pi, np.pi, 100),
            RNG.uniform(-1.5, 1.5, 100),
            RNG.uniform(-np.pi, np.pi, 100),
        ]
    )
    ref = Rotation.from_euler("ZYX", e[:, ::-1]).as_matrix()
    assert np.max(np.abs(euler_to_dcm(e) - ref)) < TOL
    assert np.max(np.abs(quat_to_dcm(euler_to_quat(e)) - ref)) < TOL


def test_sign_conventions_of_the_321_sequence_enu_flu():
    th = 0.4
    # Positive pitch tilts the body z (thrust) axis towards +x: nose down in FLU.
    assert np.allclose(euler_to_dcm([0.0, th, 0.0])[:, 2], [np.sin(th), 0.0, np.cos(th)], atol=TOL)
    # Positive roll tilts the body z axis towards -y (right wing down).
    assert np.allclose(euler_to_dcm([th, 0.0, 0.0])[:, 2], [0.0, -np.sin(th), np.cos(th)], atol=TOL)
    # Positive yaw turns the body x axis from east towards north (counter-clockwise from above).
    assert np.allclose(euler_to_dcm([0.0, 0.0, th])[:, 0], [np.cos(th), np.sin(th), 0.0], atol=TOL)


@settings(max_examples=200, deadline=None)
@given(
    st.floats(-np.pi + 1e-6, np.pi - 1e-6),
    st.floats(-np.pi / 2 + 1e-3, np.pi / 2 - 1e-3),
    st.floats(-np.pi + 1e-6, np.pi - 1e-6),
)
def test_euler_quat_dcm_round_trips(roll, pitch, yaw):
    e = np.array([roll, pitch, yaw])
    q = euler_to_quat(e)
    assert abs(np.linalg.norm(q) - 1.0) < TOL and q[0] >= 0.0
    # Away from gimbal lock the angles come back; 1e-9 allows asin's conditioning near pi/2.
    assert np.max(np.abs(wrap_angle(quat_to_euler(q) - e))) < 1e-9
    assert np.max(np.abs(wrap_angle(dcm_to_euler(euler_to_dcm(e)) - e))) < 1e-9
    assert np.max(np.abs(dcm_to_quat(euler_to_dcm(e)) - q)) < 1e-12


def test_dcm_to_quat_round_trip_including_half_turns():
    q = random_quats(500)
    half_turns = quat_from_axis_angle(RNG.normal(size=(50, 3)), np.pi - RNG.uniform(0, 1e-9, 50))
    q = np.concatenate([q, quat_normalize(half_turns), np.array([[1.0, 0, 0, 0]])])
    q_back = dcm_to_quat(quat_to_dcm(q))
    # Same rotation, canonical sign (w >= 0); for w ~ 0 the sign is free, compare rotations too.
    assert np.max(np.abs(quat_to_dcm(q_back) - quat_to_dcm(q))) < 1e-13
    assert np.max(np.minimum(np.abs(q_back - q), np.abs(q_back + q))) < 1e-13


def test_quat_multiply_composes_rotations_and_conjugate_inverts():
    p, q = random_quats(100), random_quats(100)
    pq = quat_multiply(p, q)
    assert np.max(np.abs(quat_to_dcm(pq) - quat_to_dcm(p) @ quat_to_dcm(q))) < TOL
    ident = quat_multiply(q, quat_conjugate(q))
    assert np.max(np.abs(ident - [1.0, 0.0, 0.0, 0.0])) < TOL
    v = RNG.normal(size=(100, 3))
    # quat_rotate equals the sandwich product q (x) [0, v] (x) q*.
    vq = np.concatenate([np.zeros((100, 1)), v], axis=1)
    sandwich = quat_multiply(quat_multiply(q, vq), quat_conjugate(q))[:, 1:]
    assert np.max(np.abs(quat_rotate(q, v) - sandwich)) < TOL


def test_yaw_helpers_agree():
    yaw = RNG.uniform(-4, 4, 50)
    e = np.column_stack([np.zeros(50), np.zeros(50), yaw])
    assert np.max(np.abs(rotation_from_yaw(yaw) - euler_to_dcm(e))) < TOL
    assert np.max(np.abs(quat_to_dcm(quat_from_yaw(yaw)) - rotation_from_yaw(yaw))) < TOL


def test_vectorised_over_leading_axes():
    q = quat_normalize(RNG.normal(size=(2, 5, 4)))
    m = quat_to_dcm(q)
    assert m.shape == (2, 5, 3, 3)
    assert np.max(np.abs(m[1, 3] - quat_to_dcm(q[1, 3]))) < TOL
    assert quat_to_euler(q).shape == (2, 5, 3)
    assert dcm_to_quat(m).shape == (2, 5, 4)
    assert rotation_from_yaw(np.zeros((4, 2))).shape == (4, 2, 3, 3)


def test_quat_derivative_matches_finite_difference():
    q0 = random_quats(1)[0]
    w = np.array([0.3, -0.7, 1.1])  # body rate, rad/s

    def q_at(t: float) -> np.ndarray:  # constant body rate: q(t) = q0 (x) exp(w t / 2)
        return quat_multiply(q0, quat_from_axis_angle(w, np.linalg.norm(w) * t))

    h = 1e-6
    fd = (q_at(h) - q_at(-h)) / (2 * h)
    assert np.max(np.abs(fd - quat_derivative(q0, w))) < 1e-9


def test_skew_and_wrap():
    a, b = RNG.normal(size=(10, 3)), RNG.normal(size=(10, 3))
    assert np.max(np.abs(np.einsum("nij,nj->ni", skew(a), b) - np.cross(a, b))) < TOL
    x = np.array([-7.0, -np.pi, 0.0, np.pi, 3 * np.pi + 0.1])
    w = wrap_angle(x)
    assert np.all((w >= -np.pi) & (w < np.pi))
    assert np.max(np.abs(np.sin(w) - np.sin(x)) + np.abs(np.cos(w) - np.cos(x))) < 1e-14


def test_zero_quaternion_rejected():
    with pytest.raises(ValueError):
        quat_normalize([0.0, 0.0, 0.0, 0.0])


def test_yaw_from_quat_inverts_quat_from_yaw_and_ignores_tilt():
    for yaw in np.linspace(-3.1, 3.1, 13):
        assert yaw_from_quat(quat_from_yaw(yaw)) == pytest.approx(yaw, abs=1e-12)
    # a 10 deg roll does not change the heading of a frame yawed by 0.7 rad
    roll = quat_from_axis_angle([1.0, 0.0, 0.0], np.radians(10.0))
    q = quat_multiply(quat_from_yaw(0.7), roll)
    assert yaw_from_quat(q) == pytest.approx(0.7, abs=1e-12)

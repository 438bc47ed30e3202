"""Command synthesis: slot force, limits, acceleration / attitude+thrust / velocity setpoints.

Closed forms throughout; angles compared to 1e-12 rad, forces to 1e-12 N unless stated.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.guidance.command import (
    CommandLimits,
    clip_velocity,
    commanded_body_z,
    force_to_acceleration_setpoint,
    force_to_attitude_thrust,
    gravity_force,
    limit_force,
    normalized_thrust,
    paper_attitude_angles,
    paper_thrust,
    slot_force,
    total_command,
    velocity_setpoint,
)
from companion.guidance.rotations import (
    dcm_to_euler,
    euler_to_quat,
    quat_normalize,
    quat_to_dcm,
    wrap_angle,
)

G = 9.81
M = 1.023
RNG = np.random.default_rng(42)
NO_LIMITS = CommandLimits(
    max_tilt_rad=math.radians(89.999), max_accel_up_mps2=1e9, max_accel_down_mps2=1e9
)


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Robust angle [rad] between row vectors (atan2 of |a x b| and a . b)."""
    return np.arctan2(np.linalg.norm(np.cross(a, b), axis=-1), np.einsum("ij,ij->i", a, b))


def cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """z component of the cross product of horizontal vectors."""
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def upward_forces(n: int, max_tilt: float) -> np.ndarray:
    """Random forces [N] with tilt below max_tilt and magnitude 2..20 N."""
    tilt = RNG.uniform(0, max_tilt, n)
    az = RNG.uniform(-np.pi, np.pi, n)
    mag = RNG.uniform(2.0, 20.0, n)
    return mag[:, None] * np.column_stack(
        [np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)]
    )


# ---------------------------------------------------------------------------------------------
def test_slot_force_closed_form_and_gain_shapes():
    r = np.array([[0.0, 0.0, 10.0], [1.0, 2.0, 3.0]])
    v = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 0.5]])
    rd = np.array([[1.0, 0.0, 10.0], [1.0, 0.0, 3.0]])
    vd = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    ad = np.array([[0.0, 0.5, 0.0], [0.0, 0.0, -1.0]])
    m = np.array([1.0, 2.0])
    f = slot_force(r, v, rd, vd, ad, m, kp=4.0, kd=3.0)
    expected = np.array(
        [[1.0 * (4.0 - 3.0), 0.5, 0.0], [0.0, 2.0 * (-8.0 + 3.0), 2.0 * (-1.0 - 1.5)]]
    )
    assert np.max(np.abs(f - expected)) < 1e-12
    # Per-vehicle and per-axis gains.
    f2 = slot_force(r, v, rd, vd, ad, m, kp=np.array([4.0, 0.0]), kd=np.zeros((2, 3)))
    assert np.max(np.abs(f2 - m[:, None] * (ad + np.array([[4.0], [0.0]]) * (rd - r)))) < 1e-12
    # At the reference, only the feed-forward remains: m a_d.
    assert np.max(np.abs(slot_force(rd, vd, rd, vd, ad, m, 4.0, 3.0) - m[:, None] * ad)) < 1e-15


def test_slot_force_gives_mass_independent_error_dynamics():
    """f_s/m - a_d = kp e + kd e_dot: the error obeys e'' + kd e' + kp e = 0 for any mass."""
    n = 5
    r, v, rd, vd, ad = (RNG.normal(size=(n, 3)) for _ in range(5))
    m = RNG.uniform(0.5, 3.0, n)
    kp, kd = 2.0, 2.0 * math.sqrt(2.0)
    f = slot_force(r, v, rd, vd, ad, m, kp, kd)
    e_ddot = ad - f / m[:, None]  # e = r_d - r, e'' = a_d - r''
    assert np.max(np.abs(e_ddot + kd * (vd - v) + kp * (rd - r))) < 1e-12


def test_gravity_and_total_command():
    fg = gravity_force([1.0, 2.0], G)
    assert np.array_equal(fg, [[0, 0, G], [0, 0, 2 * G]])
    fs = RNG.normal(size=(2, 3))
    fh, fc = RNG.normal(size=(2, 3)), RNG.normal(size=(2, 3))
    assert np.max(np.abs(total_command(fh, fs, fg, fc) - (fh + fs + fg + fc))) < 1e-13
    assert np.max(np.abs(total_command(None, fs, fg) - (fs + fg))) < 1e-13
    with pytest.raises(ValueError):
        total_command(np.zeros((3, 3)), fs, fg)


# ---------------------------------------------------------------------------------------------
def test_acceleration_setpoint_excludes_gravity_and_hover_is_zero():
    m = np.array([M, 2.0])
    a = force_to_acceleration_setpoint(gravity_force(m, G), m, G, CommandLimits())
    assert np.max(np.abs(a)) < 1e-15
    f = np.array([[0.5, -0.3, M * (G + 1.0)]])
    assert (
        np.max(np.abs(force_to_acceleration_setpoint(f, M, G) - [[0.5 / M, -0.3 / M, 1.0]])) < 1e-12
    )


def test_acceleration_setpoint_limits():
    lim = CommandLimits(
        max_tilt_rad=math.radians(30), max_accel_up_mps2=2.0, max_accel_down_mps2=1.0
    )
    f = np.array(
        [
            [0.0, 0.0, M * (G + 10.0)],  # too much up
            [0.0, 0.0, 0.0],  # free fall asked
            [50.0, 50.0, M * G],  # far too much sideways, level altitude
            [-30.0, 40.0, M * (G - 0.5)],  # sideways and down, inside vertical range
        ]
    )
    a = force_to_acceleration_setpoint(f, M, G, lim)
    assert a[0] == pytest.approx([0, 0, 2.0], abs=1e-12)
    assert a[1] == pytest.approx([0, 0, -1.0], abs=1e-12)
    # Vertical priority: a_z kept, |a_xy| = (g + a_z) tan(tilt), direction kept.
    for k in (2, 3):
        assert a[k, 2] == pytest.approx(f[k, 2] / M - G, abs=1e-12)
        h = np.hypot(a[k, 0], a[k, 1])
        assert h == pytest.approx((G + a[k, 2]) * math.tan(math.radians(30)), rel=1e-12)
        assert abs(cross2(a[k, :2], f[k, :2])) < 1e-12 and a[k, :2] @ f[k, :2] > 0


def test_limit_force_thrust_and_tilt_bounds_hold_everywhere():
    lim = CommandLimits(
        max_tilt_rad=math.radians(35),
        max_thrust_n=20.0,
        min_thrust_n=1.0,
        max_accel_up_mps2=6.0,
        max_accel_down_mps2=4.0,
    )
    f = RNG.normal(scale=20.0, size=(5000, 3))
    fl = limit_force(f, M, lim, G)
    tilt = np.arctan2(np.hypot(fl[:, 0], fl[:, 1]), fl[:, 2])
    assert np.max(tilt) <= math.radians(35) + 1e-12
    assert np.max(np.linalg.norm(fl, axis=1)) <= 20.0 * (1 + 1e-12)
    assert np.min(fl[:, 2]) >= max(1.0, M * (G - 4.0)) - 1e-12
    assert np.max(fl[:, 2]) <= min(20.0, M * (G + 6.0)) + 1e-12
    # Inside the envelope a command passes unchanged.
    f_in = upward_forces(200, math.radians(30)) * 0.5
    f_in[:, 2] = np.clip(f_in[:, 2], M * (G - 3.0), M * (G + 5.0))
    tilt_in = np.arctan2(np.hypot(f_in[:, 0], f_in[:, 1]), f_in[:, 2])
    ok = (tilt_in < math.radians(35)) & (np.linalg.norm(f_in, axis=1) < 20.0)
    assert np.max(np.abs(limit_force(f_in[ok], M, lim, G) - f_in[ok])) == 0.0


# ---------------------------------------------------------------------------------------------
def test_commanded_body_z_is_parallel_to_f_cmd_without_active_limits():
    f = upward_forces(1000, math.radians(80))
    yaw = RNG.uniform(-np.pi, np.pi, 1000)
    level = np.tile([1.0, 0.0, 0.0, 0.0], (1000, 1))
    for current in (None, level):
        cmd = force_to_attitude_thrust(f, yaw, M, NO_LIMITS, current_attitude=current, g=G)
        assert np.max(angle_between(commanded_body_z(cmd), f)) < 1e-12
        # The quaternion encodes the same attitude.
        assert np.max(angle_between(quat_to_dcm(cmd.quaternion)[:, :, 2], f)) < 1e-12
        assert (
            np.max(np.abs(wrap_angle(dcm_to_euler(quat_to_dcm(cmd.quaternion))[:, 2] - yaw)))
            < 1e-12
        )
        assert np.max(np.abs(wrap_angle(cmd.yaw - yaw))) < 1e-15
    # Thrust: |f| on the commanded attitude; the paper's f . z_B on the current (level) one.
    cmd_none = force_to_attitude_thrust(f, yaw, M, NO_LIMITS, g=G)
    cmd_level = force_to_attitude_thrust(f, yaw, M, NO_LIMITS, current_attitude=level, g=G)
    assert np.max(np.abs(cmd_none.thrust_n - np.linalg.norm(f, axis=1))) < 1e-12
    assert np.max(np.abs(cmd_level.thrust_n - f[:, 2])) < 1e-12


def test_paper_formulas_agree_with_robust_angles_for_upward_force():
    f = upward_forces(500, math.radians(80))
    yaw = RNG.uniform(-np.pi, np.pi, 500)
    roll_p, pitch_p = paper_attitude_angles(f / M, yaw)
    cmd = force_to_attitude_thrust(f, yaw, M, NO_LIMITS, g=G)
    assert np.max(np.abs(roll_p - cmd.roll)) < 1e-12
    assert np.max(np.abs(pitch_p - cmd.pitch)) < 1e-12


def test_paper_thrust_is_projection_on_current_body_z():
    n = 300
    f = RNG.normal(scale=10, size=(n, 3))
    e = np.column_stack([RNG.uniform(-1, 1, n), RNG.uniform(-1, 1, n), RNG.uniform(-3, 3, n)])
    q = euler_to_quat(e)
    t_paper = paper_thrust(f, M, e[:, 0], e[:, 1], e[:, 2])
    z_b = quat_to_dcm(q)[:, :, 2]
    assert np.max(np.abs(t_paper - np.einsum("ij,ij->i", f, z_b))) < 1e-12
    # And force_to_attitude_thrust with that current attitude uses it (inside limits).
    f_up = upward_forces(n, math.radians(60))
    cmd = force_to_attitude_thrust(f_up, 0.0, M, NO_LIMITS, current_attitude=q, g=G)
    expect = np.clip(paper_thrust(f_up, M, e[:, 0], e[:, 1], e[:, 2]), 0.0, None)
    assert np.max(np.abs(cmd.thrust_n - expect)) < 1e-12


def test_paper_atan_flips_the_tilt_for_downward_force_robust_version_does_not():
    f = np.array([[2.0, 0.0, -1.0]])  # asks to push east and down harder than gravity
    _, pitch_p = paper_attitude_angles(f, 0.0)
    assert pitch_p[0] < 0  # atan(2 / -1): body z tilted towards -x, the wrong way
    cmd = force_to_attitude_thrust(f, 0.0, M, CommandLimits(min_thrust_n=0.5), g=G)
    z = commanded_body_z(cmd)[0]
    assert z[0] > 0 and z[2] > 0  # robust: still tilts east, thrust up, within tilt limit
    assert math.atan2(math.hypot(z[0], z[1]), z[2]) <= math.radians(35) + 1e-12


def test_hover_gives_weight_and_level_attitude():
    m = np.array([M, 2.0, 0.5])
    yaw = np.array([0.0, 1.0, -2.5])
    cmd = force_to_attitude_thrust(gravity_force(m, G), yaw, m, CommandLimits(), g=G)
    assert np.max(np.abs(cmd.thrust_n - m * G)) < 1e-12
    assert np.max(np.abs(cmd.roll)) < 1e-15 and np.max(np.abs(cmd.pitch)) < 1e-15
    assert (
        np.max(np.abs(cmd.quaternion - euler_to_quat(np.column_stack([0 * yaw, 0 * yaw, yaw]))))
        < 1e-15
    )


def test_sign_conventions_enu_flu():
    """Derived: body z = R_z(psi) R_y(theta) R_x(phi) e3 = [c psi s th c ph + s psi s ph, ...].

    Yaw 0, east (+x) force: theta = atan(u_x / u_z) > 0 (positive pitch = nose down in FLU).
    Yaw 0, north (+y) force: phi = asin(-u_y / |u|) < 0. Yaw pi/2 (facing north), north force:
    it is 'forward', so positive pitch and no roll.
    """
    w = M * G
    cases = [
        (np.array([[3.0, 0, w]]), 0.0, "pitch", +1),
        (np.array([[0, 3.0, w]]), 0.0, "roll", -1),
        (np.array([[0, 3.0, w]]), np.pi / 2, "pitch", +1),
        (np.array([[-3.0, 0, w]]), np.pi / 2, "roll", -1),  # west = right of a north-facing quad
    ]
    for f, yaw, axis, sign in cases:
        cmd = force_to_attitude_thrust(f, yaw, M, CommandLimits(), g=G)
        ang, other = (cmd.pitch[0], cmd.roll[0]) if axis == "pitch" else (cmd.roll[0], cmd.pitch[0])
        assert np.sign(ang) == sign and abs(other) < 1e-15
        assert angle_between(commanded_body_z(cmd), f)[0] < 1e-12


def test_tilt_limit_keeps_vertical_and_horizontal_direction_and_yaw():
    lim = CommandLimits(max_tilt_rad=math.radians(35))
    f = np.array([[30.0, -10.0, M * G], [0.0, 25.0, M * G * 1.2]])
    yaw = np.array([0.7, -1.2])
    cmd = force_to_attitude_thrust(f, yaw, M, lim, g=G)
    z = commanded_body_z(cmd)
    tilt = np.arctan2(np.hypot(z[:, 0], z[:, 1]), z[:, 2])
    assert np.max(np.abs(tilt - math.radians(35))) < 1e-12
    # Horizontal direction of body z is the commanded one.
    assert np.max(np.abs(cross2(z[:, :2], f[:, :2]))) < 1e-12
    # Vertical priority: the thrust's vertical part is the commanded one.
    assert np.max(np.abs(cmd.thrust_n * z[:, 2] - f[:, 2])) < 1e-12
    assert np.max(np.abs(wrap_angle(cmd.yaw - yaw))) < 1e-15


def test_thrust_limits_and_normalised_thrust():
    vehicle = load_vehicle()
    lim = CommandLimits.from_vehicle(vehicle, min_thrust_n=0.5)
    assert lim.max_thrust_n == pytest.approx(4 * 1.4865e-7 * 6500.0**2, rel=1e-12)
    f = np.array([[0.0, 0.0, 100.0], [0.0, 0.0, 1e-3], [5.0, 0.0, 10.0]])
    cmd = force_to_attitude_thrust(f, 0.0, vehicle.mass_kg, lim, g=vehicle.gravity_mps2)
    assert cmd.thrust_n[0] == pytest.approx(vehicle.mass_kg * (G + 4.0))  # up-accel limit first
    assert cmd.thrust_n[1] == pytest.approx(vehicle.mass_kg * (G - 3.0))  # down-accel limit
    assert np.all(cmd.thrust_n <= lim.max_thrust_n) and np.all(cmd.thrust_n >= 0.5)
    # A tilted current attitude far from the command: projection clipped to the minimum.
    upside = quat_normalize(np.array([[0.0, 1.0, 0.0, 0.0]] * 3))
    cmd2 = force_to_attitude_thrust(f, 0.0, vehicle.mass_kg, lim, upside, g=G)
    assert np.all(cmd2.thrust_n == 0.5)
    hover = normalized_thrust(vehicle.mass_kg * G, vehicle.max_thrust_n)
    assert hover == pytest.approx(vehicle.mass_kg * G / vehicle.max_thrust_n, rel=1e-15)
    assert 0.35 < hover < 0.45  # Table 2 quad: ~0.40 (2.5x thrust margin)
    assert np.array_equal(normalized_thrust([-1.0, 1e9], 10.0), [0.0, 1.0])


def test_many_vehicles_one_call():
    n = 2000
    f = upward_forces(n, math.radians(50))
    cmd = force_to_attitude_thrust(f, RNG.uniform(-3, 3, n), np.full(n, M), CommandLimits(), g=G)
    assert cmd.quaternion.shape == (n, 4) and cmd.thrust_n.shape == (n,)
    assert force_to_acceleration_setpoint(f, M, G).shape == (n, 3)


# ---------------------------------------------------------------------------------------------
def test_velocity_setpoint_formula_and_limits():
    lim = CommandLimits(max_speed_xy_mps=5.0, max_climb_mps=2.0, max_descent_mps=1.0)
    r = np.array([[0.0, 0.0, 10.0], [0.0, 0.0, 10.0]])
    rd = np.array([[1.0, 0.0, 10.0], [0.0, 0.0, 10.0]])
    vd = np.array([[1.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    # No obstacle: v_d + kp (r_d - r).
    v = velocity_setpoint(r, rd, vd, 0.5, lim)
    assert np.max(np.abs(v - [[1.5, 0, 0], [1.0, 0, 0]])) < 1e-15
    # Flow deflection relative to the default freestream (the reference velocity).
    vh = np.array([[1.0, 0.8, 0.3], [0.6, -0.6, 0.0]])
    v = velocity_setpoint(r, rd, vd, 0.5, lim, flow_velocities=vh)
    assert np.max(np.abs(v - [[1.5, 0.8, 0.3], [0.6, -0.6, 0.0]])) < 1e-15
    # Explicit freestream (e.g. the vehicle's own velocity, Algorithm 1 literally).
    vinf = np.array([[0.9, 0.0, 0.0], [1.0, 0.0, 0.0]])
    v = velocity_setpoint(r, rd, vd, 0.0, lim, vh, vinf)
    assert np.max(np.abs(v - (vd + vh - vinf))) < 1e-15
    # Clipping: horizontal norm (direction kept) and vertical range.
    vc = clip_velocity(np.array([[6.0, 8.0, 5.0], [0.0, 1.0, -4.0]]), lim)
    assert np.max(np.abs(vc - [[3.0, 4.0, 2.0], [0.0, 1.0, -1.0]])) < 1e-15


def test_limits_validation():
    with pytest.raises(ValueError):
        CommandLimits(max_tilt_rad=math.pi / 2)
    with pytest.raises(ValueError):
        CommandLimits(min_thrust_n=5.0, max_thrust_n=4.0)
    with pytest.raises(ValueError):
        CommandLimits(max_climb_mps=-1.0)
    with pytest.raises(ValueError):
        slot_force(
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            np.zeros((2, 3)),
            [1.0, -1.0],
            1.0,
            1.0,
        )
    with pytest.raises(ValueError, match="non-finite"):
        force_to_attitude_thrust(np.array([[0.0, np.nan, 10.0]]), 0.0, M)

"""Formation reference: derivatives by finite differences, closure, waypoints, re-orientation.

Finite differences are central, ``(f(t + h) - f(t - h)) / 2h``, with h = 1e-5 s: truncation
``h^2 / 6 |f'''|`` and round-off ``eps |f| / h`` are both below 1e-8 for these trajectories, so
derivative checks hold at 1e-6 (scaled by ``max(1, |value|)``).
"""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import ConfigError
from companion.guidance.reference import (
    FigureEightTrajectory,
    HeadingYaw,
    RateLimitedHeadingYaw,
    ScheduledYaw,
    WaypointTrajectory,
    trajectory_from_dict,
    vehicle_references,
)
from companion.guidance.rotations import skew, wrap_angle

H = 1e-5
FD_TOL = 1e-6

EXAMPLES = {
    "hover": {
        "kind": "hover",
        "position_m": [0.0, 0.0, 20.0],
        "yaw_schedule": [[0.0, 0.0], [10.0, 1.5708], [25.0, -0.5]],
    },
    "line": {"kind": "line", "start_m": [0.0, 0.0, 20.0], "velocity_mps": [1.5, 0.5, 0.0]},
    "waypoints": {
        "kind": "waypoints",
        "waypoints_m": [[0, 0, 20], [20, 0, 20], [20, 30, 22], [20, 30, 25], [0, 0, 20]],
        "cruise_speed_mps": 2.0,
        "max_accel_mps2": 1.0,
        "hold_s": 2.0,
        "yaw_mode": "heading",
        "max_yaw_rate_radps": 0.4,
    },
    "figure_eight": {
        "kind": "figure_eight",
        "centre_m": [10.0, 5.0, 20.0],
        "half_length_m": 10.0,
        "half_width_m": 5.0,
        "period_s": 60.0,
        "axis_yaw_rad": 0.3,
        "phase_rad": 0.2,
    },
    "figure_eight_rate_limited": {
        "kind": "figure_eight",
        "centre_m": [0.0, 0.0],
        "altitude_m": 15.0,
        "half_length_m": 8.0,
        "period_s": 20.0,
        "max_yaw_rate_radps": 0.5,
    },
    "figure_eight_scheduled": {
        "kind": "figure_eight",
        "centre_m": [0.0, 0.0, 15.0],
        "half_length_m": 8.0,
        "period_s": 30.0,
        "yaw_schedule": [[0.0, 0.0], [20.0, 3.0]],
    },
}


def fd(f, t):
    return (f(t + H) - f(t - H)) / (2 * H)


def scaled_err(a, b):
    return np.max(np.abs(a - b) / np.maximum(1.0, np.abs(b)))


def sample_times(traj, n=300):
    rng = np.random.default_rng(7)
    t_hi = traj.t_end + 5.0 if np.isfinite(traj.t_end) else 80.0
    return rng.uniform(-3.0, t_hi, n)


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_derivatives_match_finite_differences(name):
    traj = trajectory_from_dict(EXAMPLES[name])
    t = sample_times(traj)
    s = traj(t)
    assert scaled_err(fd(lambda x: traj(x).position, t), s.velocity) < FD_TOL
    assert scaled_err(fd(lambda x: traj(x).velocity, t), s.acceleration) < FD_TOL
    # Orientation: d T / dt = [omega]x T = T [omega_local]x.
    t_dot = fd(lambda x: traj(x).rotation, t)
    assert scaled_err(t_dot, skew(s.omega) @ s.rotation) < FD_TOL
    assert scaled_err(t_dot, s.rotation @ skew(s.omega_local)) < FD_TOL
    assert scaled_err(fd(lambda x: traj(x).omega, t), s.alpha) < FD_TOL
    # Yaw rate is the derivative of the (wrapped) yaw.
    yaw_fd = wrap_angle(traj(t + H).yaw - traj(t - H).yaw) / (2 * H)
    assert scaled_err(yaw_fd, s.yaw_rate) < FD_TOL
    assert np.all((s.yaw >= -np.pi) & (s.yaw < np.pi))


@pytest.mark.parametrize("name", sorted(EXAMPLES))
def test_vectorised_evaluation_equals_scalar_evaluation(name):
    traj = trajectory_from_dict(EXAMPLES[name])
    t = sample_times(traj, 20)
    s = traj(t)
    assert s.position.shape == (20, 3) and s.rotation.shape == (20, 3, 3)
    for k in (0, 7, 19):
        sk = traj(float(t[k]))
        assert sk.position.shape == (3,) and sk.rotation.shape == (3, 3)
        for field in ("position", "velocity", "acceleration", "rotation", "omega", "alpha"):
            assert np.max(np.abs(getattr(sk, field) - getattr(s, field)[k])) < 1e-12
    grid = traj(t.reshape(4, 5))
    assert grid.velocity.shape == (4, 5, 3)


def test_figure_eight_closes_after_one_period_and_has_the_stated_shape():
    for name in ("figure_eight", "figure_eight_rate_limited"):
        traj = trajectory_from_dict(EXAMPLES[name])
        t = np.linspace(0.0, traj.period, 50)
        a, b = traj(t), traj(t + traj.period)
        for field in ("position", "velocity", "acceleration", "rotation", "omega"):
            assert np.max(np.abs(getattr(a, field) - getattr(b, field))) < 1e-9, (name, field)
    # Shape: local x = a sin(phi), y = b sin(2 phi); |x| <= a reached, |y| <= b reached.
    d = EXAMPLES["figure_eight"]
    traj = trajectory_from_dict(d)
    t = np.linspace(0.0, traj.period, 20001)
    p = traj(t).position - np.array(d["centre_m"])
    c, s = np.cos(d["axis_yaw_rad"]), np.sin(d["axis_yaw_rad"])
    x_loc, y_loc = p[:, 0] * c + p[:, 1] * s, -p[:, 0] * s + p[:, 1] * c
    assert abs(np.max(np.abs(x_loc)) - d["half_length_m"]) < 1e-6
    assert abs(np.max(np.abs(y_loc)) - d["half_width_m"]) < 1e-6
    assert np.max(np.abs(p[:, 2])) < 1e-12  # constant altitude
    # Crosses the centre at phi = 0, i.e. t = t0 - phase / omega.
    t_c = -d["phase_rad"] * traj.period / (2 * np.pi)
    assert np.max(np.abs(traj(t_c).position - d["centre_m"])) < 1e-12


def test_figure_eight_heading_exact_when_slow_enough():
    traj = trajectory_from_dict(EXAMPLES["figure_eight"])
    assert isinstance(traj.yaw_profile, HeadingYaw)
    s = traj(np.linspace(0, 60, 500))
    heading = np.arctan2(s.velocity[:, 1], s.velocity[:, 0])
    assert np.max(np.abs(wrap_angle(s.yaw - heading))) < 1e-12


def test_figure_eight_rate_limited_heading():
    d = EXAMPLES["figure_eight_rate_limited"]
    traj = trajectory_from_dict(d)
    assert traj.max_heading_rate() > d["max_yaw_rate_radps"]  # the limit is active
    assert isinstance(traj.yaw_profile, RateLimitedHeadingYaw)
    s = traj(np.linspace(0, traj.period, 4001))
    # Limit holds up to the spline's interpolation error (0.1 %).
    assert np.max(np.abs(s.yaw_rate)) <= d["max_yaw_rate_radps"] * 1.001
    assert np.max(np.abs(s.yaw_rate)) >= d["max_yaw_rate_radps"] * 0.95
    # With a limit it never reaches, the tracker settles on the heading itself.
    free = RateLimitedHeadingYaw(traj.translation, 0.0, traj.period, max_yaw_rate=50.0, gain=2.0)
    tt = np.linspace(0, traj.period, 777)
    _, v, a, j = traj.translation(tt)
    exact = HeadingYaw()(tt, v, a, j)
    tracked = free(tt, v, a, j)
    assert np.max(np.abs(wrap_angle(tracked[0] - exact[0]))) < 1e-6
    assert np.max(np.abs(tracked[1] - exact[1])) < 1e-4


def test_waypoints_pass_stop_and_respect_speed_and_acceleration():
    d = EXAMPLES["waypoints"]
    traj = trajectory_from_dict(d)
    assert isinstance(traj, WaypointTrajectory)
    s = traj(traj.waypoint_times)
    assert np.max(np.abs(s.position - np.array(d["waypoints_m"], float))) < 1e-12
    assert np.max(np.abs(s.velocity)) < 1e-12
    t = np.linspace(-5.0, traj.t_end + 5.0, 200001)
    dt = t[1] - t[0]
    st = traj(t)
    speed = np.linalg.norm(st.velocity, axis=1)
    acc = np.linalg.norm(st.acceleration, axis=1)
    assert np.max(speed) <= d["cruise_speed_mps"] * (1 + 1e-12)
    assert np.max(speed) >= d["cruise_speed_mps"] * (1 - 1e-9)  # the long legs reach cruise
    assert np.max(acc) <= d["max_accel_mps2"] * (1 + 1e-9)
    # Continuity: no sample-to-sample jump larger than the bounded derivative allows.
    assert (
        np.max(np.linalg.norm(np.diff(st.velocity, axis=0), axis=1))
        <= d["max_accel_mps2"] * dt * 1.001
    )
    assert (
        np.max(np.linalg.norm(np.diff(st.position, axis=0), axis=1))
        <= d["cruise_speed_mps"] * dt * 1.001
    )
    # Holds: before t0 at the first waypoint, after t_end at the last.
    assert np.max(np.abs(traj(-10.0).position - d["waypoints_m"][0])) < 1e-12
    assert np.max(np.abs(traj(traj.t_end + 100).position - d["waypoints_m"][-1])) < 1e-12
    # Stays on the straight legs.
    wp = np.array(d["waypoints_m"], float)
    for k in range(len(wp) - 1):
        tk = np.linspace(traj.leg_start_times[k], traj.waypoint_times[k + 1], 50)
        rel = traj(tk).position - wp[k]
        u = traj.units[k]
        assert np.max(np.linalg.norm(rel - (rel @ u)[:, None] * u, axis=1)) < 1e-12


def test_waypoints_short_leg_and_heading_turns():
    traj = WaypointTrajectory(
        [[0, 0, 5], [1, 0, 5], [1, 1, 5]], cruise_speed=5.0, max_accel=2.0, max_yaw_rate=0.3
    )
    # 1 m legs: too short for 5 m/s at 2 m/s^2, peak v_p = sqrt(L a / 1.875).
    assert np.allclose(traj.peak_speeds, np.sqrt(2.0 / 1.875), atol=1e-14)
    t = np.linspace(0, traj.t_end, 20001)
    s = traj(t)
    assert np.max(np.linalg.norm(s.velocity, axis=1)) <= np.sqrt(2.0 / 1.875) * (1 + 1e-12)
    assert np.max(np.linalg.norm(s.acceleration, axis=1)) <= 2.0 * (1 + 1e-9)
    # Yaw is the leg heading while moving; the 90 deg turn at the corner stays under the limit.
    moving = np.linalg.norm(s.velocity, axis=1) > 1e-9
    heading = np.arctan2(s.velocity[moving, 1], s.velocity[moving, 0])
    assert np.max(np.abs(wrap_angle(s.yaw[moving] - heading))) < 1e-12
    assert np.max(np.abs(s.yaw_rate)) <= 0.3 * (1 + 1e-12)
    assert np.max(np.abs(s.yaw_rate[moving])) == 0.0  # turns happen only while stopped
    hold = traj.leg_start_times[1] - traj.waypoint_times[1]
    assert hold == pytest.approx(1.875 * (np.pi / 2) / 0.3, rel=1e-12)


def test_scheduled_yaw_reorients_exactly_at_knots():
    d = EXAMPLES["hover"]
    traj = trajectory_from_dict(d)
    knots = np.array(d["yaw_schedule"])
    s = traj(knots[:, 0])
    assert np.max(np.abs(wrap_angle(s.yaw - knots[:, 1]))) < 1e-15
    assert np.max(np.abs(s.yaw_rate)) < 1e-15 and np.max(np.abs(s.yaw_accel)) < 1e-15
    assert np.max(np.abs(traj(100.0).yaw - knots[-1, 1])) < 1e-15  # holds after the last knot
    # Peak rate 1.875 |dyaw| / dt (quintic smoothstep), at mid-step.
    mid = traj(5.0)
    assert mid.yaw_rate == pytest.approx(1.875 * 1.5708 / 10.0, rel=1e-12)
    # The rotation reaches R_z(yaw) and the formation re-orients about +z only.
    r = traj(10.0).rotation
    assert np.allclose(r[:, 0], [np.cos(1.5708), np.sin(1.5708), 0], atol=1e-15)
    assert np.allclose(r[:, 2], [0, 0, 1], atol=1e-15)


def test_schedule_faster_than_the_rate_limit_is_rejected():
    with pytest.raises(ConfigError, match="max_yaw_rate"):
        ScheduledYaw([0.0, 1.0], [0.0, 1.0], max_yaw_rate=1.0)  # peak 1.875 rad/s
    with pytest.raises(ConfigError):
        ScheduledYaw([0.0, 0.0], [0.0, 1.0])


def test_vehicle_references_rigid_motion_and_algorithm1_form():
    traj = trajectory_from_dict(EXAMPLES["figure_eight_rate_limited"])
    slots = np.array([[4.0, 0.0, 0.0], [-2.0, 3.0, 0.5], [-2.0, -3.0, -0.5], [0.0, 0.0, 1.0]])
    t = np.random.default_rng(3).uniform(0, 40, 100)
    r_d, v_d, a_d = vehicle_references(traj(t), slots)
    assert r_d.shape == (100, 4, 3)

    def rd(x):
        return vehicle_references(traj(x), slots)[0]

    def vd(x):
        return vehicle_references(traj(x), slots)[1]

    assert scaled_err(fd(rd, t), v_d) < FD_TOL
    assert scaled_err(fd(vd, t), a_d) < FD_TOL
    # Algorithm 1: v_i,d = v_f + T_L^I (omega_f x s_i), omega_f in the local frame.
    s = traj(t)
    alg1 = s.velocity[:, None, :] + np.einsum(
        "kij,knj->kni", s.rotation, np.cross(s.omega_local[:, None, :], slots[None])
    )
    assert np.max(np.abs(alg1 - v_d)) < 1e-12
    # Rigid: inter-vehicle distances are the slot distances at every time.
    dist = np.linalg.norm(r_d[:, :, None] - r_d[:, None, :], axis=-1)
    dist0 = np.linalg.norm(slots[:, None] - slots[None, :], axis=-1)
    assert np.max(np.abs(dist - dist0)) < 1e-12
    # Single-time state gives (N, 3).
    assert vehicle_references(traj(1.0), slots)[2].shape == (4, 3)


def test_vehicle_references_centripetal_closed_form():
    """Yaw rate w, zero yaw acceleration, fixed centre: v_d = w e3 x p, a_d = -w^2 p_xy."""
    traj = trajectory_from_dict(
        {
            "kind": "hover",
            "position_m": [1, 2, 3],
            "yaw_schedule": [[0.0, 0.0], [100.0, 20.0]],
            "max_yaw_rate_radps": 1.0,
        }
    )
    # Mid-step of the smoothstep: yaw accel 0, rate 1.875 * 20 / 100 = 0.375 rad/s.
    st = traj(50.0)
    w_mid = st.yaw_rate
    assert w_mid == pytest.approx(0.375, rel=1e-12)
    assert abs(st.yaw_accel) < 1e-15
    slots = np.array([[3.0, 0.0, 0.0], [0.0, -2.0, 1.0]])
    r_d, v_d, a_d = vehicle_references(st, slots)
    p = r_d - st.position
    p_h = p * [1, 1, 0]
    assert np.max(np.abs(a_d - (-(w_mid**2) * p_h))) < 1e-12
    assert np.max(np.abs(v_d - w_mid * np.column_stack([-p[:, 1], p[:, 0], 0 * p[:, 0]]))) < 1e-12


def test_line_and_hover():
    traj = trajectory_from_dict(EXAMPLES["line"] | {"t0_s": 2.0})
    s = traj(np.array([2.0, 12.0]))
    assert np.allclose(s.position, [[0, 0, 20], [15, 5, 20]], atol=1e-12)
    assert np.allclose(s.yaw, np.arctan2(0.5, 1.5), atol=1e-15)
    h = trajectory_from_dict({"kind": "hover", "position_m": [1, 2, 3], "yaw_rad": 0.5})
    assert np.allclose(h(7.0).position, [1, 2, 3]) and h(7.0).yaw == pytest.approx(0.5)


@pytest.mark.parametrize(
    "bad",
    [
        {"kind": "spiral"},
        {"kind": "hover"},
        {"kind": "hover", "position_m": [0, 0, 1], "yaw_mode": "heading"},
        {"kind": "hover", "position_m": [0, 0, 1], "colour": "red"},
        {"kind": "line", "start_m": [0, 0, 1], "velocity_mps": [0, 0, 1]},
        {"kind": "waypoints", "waypoints_m": [[0, 0, 1]], "cruise_speed_mps": 1},
        {"kind": "waypoints", "waypoints_m": [[0, 0, 1], [0, 0, 1]], "cruise_speed_mps": 1},
        {"kind": "waypoints", "waypoints_m": [[0, 0, 1], [1, 0, 1]], "cruise_speed_mps": -1},
        {"kind": "figure_eight", "centre_m": [0, 0, 1], "half_length_m": 5},
        {
            "kind": "figure_eight",
            "centre_m": [0, 0, 1],
            "half_length_m": 5,
            "period_s": 30,
            "yaw_mode": "heading",
            "yaw_schedule": [[0, 0], [10, 1]],
        },
        {
            "kind": "figure_eight",
            "centre_m": [0, 0, 1],
            "altitude_m": 3,
            "half_length_m": 5,
            "period_s": 30,
        },
    ],
)
def test_bad_configs_raise_config_error(bad):
    with pytest.raises(ConfigError):
        trajectory_from_dict(bad)


def test_figure_eight_class_direct_construction():
    traj = FigureEightTrajectory([0, 0, 10], 6.0, 3.0, 40.0, HeadingYaw())
    assert traj(0.0).position == pytest.approx([0, 0, 10])
    assert traj(10.0).position == pytest.approx([6.0, 0.0, 10.0], abs=1e-12)

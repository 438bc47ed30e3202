"""From f_cmd to autopilot setpoints (companion.guidance.setpoints), and each setpoint mode flying
Table 3 with the full quadcopter and its emulated flight stack (batch, in-process)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.guidance.command import CommandLimits
from companion.guidance.rotations import quat_to_dcm
from companion.guidance.setpoints import SETPOINT_MODES, SetpointMapping, setpoints_from_force
from companion.scenario import load_scenario
from sim_bridge.batch import run_batch

VP = load_vehicle()
G = VP.gravity_mps2


def _case(n=5, seed=0):
    rng = np.random.default_rng(seed)
    m = np.full(n, VP.mass_kg)
    # within the default limits (tilt 35 deg, -3 .. +4 m/s^2 vertical): mapped exactly
    f = np.column_stack([rng.normal(0, 1, (n, 2)), m * G + rng.normal(0, 1, n)])
    return f, rng.normal(size=(n, 3)) * 10, rng.normal(size=(n, 3)), m


def test_acceleration_mode_excludes_gravity():
    f, p, v, m = _case()
    sp = setpoints_from_force(f, p, v, 0.3, m, SetpointMapping("acceleration"), VP.max_thrust_n, G)
    np.testing.assert_allclose(sp.acceleration_mps2, f / m[:, None] - [0, 0, G], atol=1e-12)
    assert np.isnan(sp.position_m).all() and np.isnan(sp.velocity_mps).all()
    hover = setpoints_from_force(
        np.array([[0, 0, VP.mass_kg * G]]),
        p[:1],
        v[:1],
        0.0,
        m[:1],
        SetpointMapping("acceleration"),
        VP.max_thrust_n,
        G,
    )
    np.testing.assert_allclose(hover.acceleration_mps2, 0.0, atol=1e-12)


def test_velocity_mode_makes_a_px4_velocity_loop_produce_the_acceleration():
    f, p, v, m = _case()
    mapping = SetpointMapping("velocity", velocity_gain_xy=1.8, velocity_gain_z=4.0)
    sp = setpoints_from_force(f, p, v, 0.0, m, mapping, VP.max_thrust_n, G)
    a_px4 = np.array([1.8, 1.8, 4.0]) * (sp.velocity_mps - v)  # PX4's P term
    np.testing.assert_allclose(a_px4, f / m[:, None] - [0, 0, G], atol=1e-12)


def test_position_velocity_mode_is_a_one_period_lookahead():
    f, p, v, m = _case()
    mapping = SetpointMapping("position_velocity", period_s=0.02)
    sp = setpoints_from_force(f, p, v, 0.0, m, mapping, VP.max_thrust_n, G)
    a = f / m[:, None] - [0, 0, G]
    np.testing.assert_allclose(sp.acceleration_mps2, a, atol=1e-12)
    np.testing.assert_allclose(sp.velocity_mps, v + 0.02 * a, atol=1e-12)
    np.testing.assert_allclose(sp.position_m, p + 0.02 * v + 0.5 * 0.02**2 * a, atol=1e-12)


def test_attitude_mode_points_thrust_along_f_and_normalises():
    f, p, v, m = _case()
    sp = setpoints_from_force(
        f, p, v, 0.7, m, SetpointMapping("attitude_thrust"), VP.max_thrust_n, G
    )
    body_z = quat_to_dcm(sp.quaternion_wxyz)[:, :, 2]
    np.testing.assert_allclose(body_z, f / np.linalg.norm(f, axis=1)[:, None], atol=1e-12)
    np.testing.assert_allclose(sp.thrust_norm, np.linalg.norm(f, axis=1) / VP.max_thrust_n)
    # hover is 0.40 of full thrust for the Table 2 vehicle with a 6,500 rad/s motor limit
    hover = setpoints_from_force(
        np.array([[0, 0, VP.mass_kg * G]]),
        p[:1],
        v[:1],
        0.0,
        m[:1],
        SetpointMapping("attitude_thrust"),
        VP.max_thrust_n,
        G,
    )
    assert hover.thrust_norm[0] == pytest.approx(VP.mass_kg * G / VP.max_thrust_n, rel=1e-12)


def test_limits_apply_before_mapping():
    m = np.array([VP.mass_kg])
    huge = np.array([[100.0, 0.0, VP.mass_kg * G]])
    lim = CommandLimits(max_tilt_rad=np.radians(20.0))
    sp = setpoints_from_force(
        huge,
        np.zeros((1, 3)),
        np.zeros((1, 3)),
        0.0,
        m,
        SetpointMapping("acceleration", limits=lim),
        VP.max_thrust_n,
        G,
    )
    assert sp.acceleration_mps2[0, 0] == pytest.approx(G * np.tan(np.radians(20.0)), rel=1e-9)
    with pytest.raises(ValueError, match="mode"):
        SetpointMapping("jerk")


@pytest.mark.parametrize("mode", SETPOINT_MODES)
def test_each_mode_flies_table_3_with_quadcopters(mode):
    sc = load_scenario("paper_delta_obstacles")
    sc = dataclasses.replace(
        sc, duration_s=55.0, setpoints=dataclasses.replace(sc.setpoints, mode=mode)
    )
    rec = run_batch(sc, "quadcopter", seed=2)
    assert rec.model == "quadcopter"
    assert rec.collisions == 0
    # measured with ideal sensing: 0.49-0.57 / 0.61-0.74 m by mode; KF noise costs a little
    assert np.all(rec.min_clearance_m > 0.3), rec.min_clearance_m
    assert rec.separation_m.min() > 2 * rec.vehicle_radius_m + 0.2
    # the formation re-forms after the encounter (RMS measured at 50 s: 0.001-0.006 m; the
    # velocity mode, with no feed-forward, deforms most: 4.9 m peak)
    assert rec.formation_rms_m[rec.t_s >= 54.0].max() < 0.05
    np.testing.assert_allclose(np.linalg.norm(rec.attitude_wxyz, axis=-1), 1.0, atol=1e-9)

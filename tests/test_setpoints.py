"""From f_cmd to autopilot setpoints (companion.guidance.setpoints), and each setpoint mode flying
Table 3 with the full quadcopter and its emulated flight stack (batch, in-process)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.guidance.command import CommandLimits
from companion.guidance.rotations import quat_to_dcm
from companion.guidance.setpoints import (
    SETPOINT_MODES,
    SetpointMapping,
    SetpointShaper,
    setpoints_from_force,
)
from companion.scenario import load_scenario
from sim_bridge.batch import run_batch
from sim_bridge.flight_stack import ControllerSetpoint, Swarm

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


def _same(a, b):
    for name in ("position_m", "velocity_mps", "acceleration_mps2", "yaw_rad", "quaternion_wxyz"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    np.testing.assert_array_equal(a.thrust_norm, b.thrust_norm)
    assert a.mode == b.mode


def test_shaper_starts_bumpless_from_the_measured_state():
    f, p, v, m = _case()
    mapping = SetpointMapping()
    shaper = SetpointShaper(mapping)
    assert shaper.reference_position_m is None
    stateless = setpoints_from_force(f, p, v, 0.4, m, mapping, VP.max_thrust_n, G)
    _same(shaper.setpoints(f, p, v, 0.4, m, VP.max_thrust_n, G), stateless)  # first use
    np.testing.assert_array_equal(shaper.reference_position_m, p)
    np.testing.assert_array_equal(shaper.reference_velocity_mps, v)
    shaper.setpoints(f, p, v, 0.4, m, VP.max_thrust_n, G)
    # a different number of rows (a member joined or left): seeded again from the measurement
    f3, p3, v3, m3 = _case(n=3, seed=1)
    _same(
        shaper.setpoints(f3, p3, v3, 0.0, m3, VP.max_thrust_n, G),
        setpoints_from_force(f3, p3, v3, 0.0, m3, mapping, VP.max_thrust_n, G),
    )
    # a reference that went non-finite is seeded again, row by row
    shaper._v[1] = np.nan
    sp = shaper.setpoints(f3, p3, v3, 0.0, m3, VP.max_thrust_n, G)
    np.testing.assert_array_equal(shaper.reference_position_m[1], p3[1])
    assert np.isfinite(sp.position_m).all()


def test_shaper_reset_forgets_the_reference():
    f, p, v, m = _case()
    shaper = SetpointShaper(SetpointMapping())
    for _ in range(10):
        shaper.setpoints(f, p, v, 0.0, m, VP.max_thrust_n, G)  # the vehicles "do not move"
    assert not np.allclose(shaper.reference_position_m, p)
    shaper.reset()
    assert shaper.reference_position_m is None and shaper.reference_velocity_mps is None
    _same(
        shaper.setpoints(f, p, v, 0.0, m, VP.max_thrust_n, G),
        setpoints_from_force(f, p, v, 0.0, m, SetpointMapping(), VP.max_thrust_n, G),
    )


def test_shaper_with_a_zero_leash_is_the_reanchored_mapping_and_other_modes_delegate():
    rng = np.random.default_rng(3)
    for mode in SETPOINT_MODES:
        mapping = SetpointMapping(mode, reference_leash_m=0.0, reference_velocity_leash_mps=0.0)
        shaper = SetpointShaper(mapping)
        for k in range(5):
            f, p, v, m = _case(seed=k)
            yaw = rng.normal(size=5)
            _same(
                shaper.setpoints(f, p, v, yaw, m, VP.max_thrust_n, G),
                setpoints_from_force(f, p, v, yaw, m, mapping, VP.max_thrust_n, G),
            )
    shaper = SetpointShaper(SetpointMapping("velocity"))  # default leash: still stateless
    f, p, v, m = _case()
    for _ in range(3):
        _same(
            shaper.setpoints(f, p, v, 0.0, m, VP.max_thrust_n, G),
            setpoints_from_force(f, p, v, 0.0, m, shaper.mapping, VP.max_thrust_n, G),
        )
    assert shaper.reference_position_m is None


def test_shaper_integrates_the_commanded_acceleration_and_the_leash_bounds_it():
    # A vehicle that does not move (held at the origin): unleashed, the reference is the exact
    # double integral of the commanded acceleration; leashed, it stays on the leash, pulled back
    # along the force's direction, and so does what the autopilot is sent.
    m = np.array([VP.mass_kg])
    f = np.array([[0.3, -0.4, VP.mass_kg * G + 0.2]])
    a = f[0] / m[0] - [0.0, 0.0, G]
    r0, v0 = np.zeros((1, 3)), np.zeros((1, 3))
    free = SetpointShaper(
        SetpointMapping(reference_leash_m=np.inf, reference_velocity_leash_mps=np.inf)
    )
    for _ in range(50):
        free.setpoints(f, r0, v0, 0.0, m, VP.max_thrust_n, G)
    t = 49 * 0.02  # propagated 49 times since seeding
    np.testing.assert_allclose(free.reference_velocity_mps[0], a * t, rtol=1e-9)
    np.testing.assert_allclose(free.reference_position_m[0], 0.5 * a * t * t, rtol=1e-9)
    assert not free.leashed.any()

    lim = SetpointMapping(reference_leash_m=0.5, reference_velocity_leash_mps=1.0)
    shaper = SetpointShaper(lim)
    for _ in range(500):  # 10 s: unleashed the reference would be 19 m away
        sp = shaper.setpoints(f, r0, v0, 0.0, m, VP.max_thrust_n, G)
    assert shaper.leashed.all()
    unit = a / np.linalg.norm(a)
    np.testing.assert_allclose(shaper.reference_position_m[0], 0.5 * unit, atol=1e-9)
    np.testing.assert_allclose(shaper.reference_velocity_mps[0], 1.0 * unit, atol=1e-9)
    bound = 0.5 + 1.0 * 0.02 + 0.5 * np.linalg.norm(a) * 0.02**2
    assert np.linalg.norm(sp.position_m[0]) <= bound + 1e-12
    # the vehicle catches up: the reference follows it and the leash lets go
    shaper.setpoints(
        f, shaper.reference_position_m, shaper.reference_velocity_mps, 0.0, m, VP.max_thrust_n, G
    )
    assert not shaper.leashed.any()
    with pytest.raises(ValueError, match="reference_leash_m"):
        SetpointMapping(reference_leash_m=-0.1)
    with pytest.raises(ValueError, match="reference_velocity_leash_mps"):
        SetpointMapping(reference_velocity_leash_mps=float("nan"))
    with pytest.raises(ValueError, match="dt_s"):
        shaper.setpoints(f, r0, v0, 0.0, m, VP.max_thrust_n, G, dt_s=0.0)


@pytest.mark.parametrize("seed", range(6))
def test_the_compiled_shaper_step_is_its_numpy_reference(seed):
    # Random forces beyond every limit (tilt, climb, descent, a finite thrust cap), references
    # drifting past both leashes, steps of any length, a row count that changes (seeding): the
    # compiled step and the numpy reference give the same setpoints and state to round-off.
    rng = np.random.default_rng(seed)
    limits = CommandLimits(max_thrust_n=rng.uniform(15.0, 40.0), min_thrust_n=rng.uniform(0, 2))
    leash = (rng.choice([0.0, 0.3, np.inf]), rng.choice([0.0, 0.8, np.inf]))
    mapping = SetpointMapping(
        limits=limits, reference_leash_m=leash[0], reference_velocity_leash_mps=leash[1]
    )
    fast, slow = SetpointShaper(mapping), SetpointShaper(mapping)
    for step in range(40):
        n = 3 if step < 20 else 2
        m = rng.uniform(0.8, 2.0, n)
        f = np.column_stack([rng.normal(0, 12, (n, 2)), m * G + rng.normal(0, 15, n)])
        r, v = rng.normal(0, 5, (n, 3)), rng.normal(0, 2, (n, 3))
        dt = rng.uniform(0.005, 0.1)
        got = fast.setpoints(f, r, v, 0.3, m, VP.max_thrust_n, G, dt_s=dt)
        seeded = slow._p is not None and slow._p.shape[0] == n
        want = slow._setpoints_reference(f, r, v, m, G, dt, seeded, 0.3)
        for a, b in (
            (got.position_m, want.position_m),
            (got.velocity_mps, want.velocity_mps),
            (got.acceleration_mps2, want.acceleration_mps2),
            (fast.reference_position_m, slow.reference_position_m),
            (fast.reference_velocity_mps, slow.reference_velocity_mps),
        ):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(fast.leashed, slow.leashed)
        np.testing.assert_array_equal(got.yaw_rad, want.yaw_rad)
    # a force that is not finite, or a bad mass: the reference path, which says what is wrong
    nan_f = np.array([[np.nan, 0.0, 10.0]])
    with pytest.raises(ValueError, match="f_cmd has non-finite"):
        fast.setpoints(nan_f, np.zeros((1, 3)), np.zeros((1, 3)), 0.0, 1.0, 10.0, G)
    with pytest.raises(ValueError, match="masses"):
        fast.setpoints(np.ones((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), 0.0, -1.0, 10.0, G)


def _fly(shaper, force, seconds, state_age_ticks=0):
    """One Table 2 quadcopter hovering at 20 m under the emulated PX4 stack, 50 Hz setpoints
    from ``force(t, r, v)`` through ``shaper`` (None: the stateless mapping), the guidance seeing
    the state ``state_age_ticks`` ticks old. Returns the final position and time."""
    mapping = SetpointMapping()
    swarm = Swarm(VP, 1, positions_enu_m=np.array([[0.0, 0.0, 20.0]]))
    swarm.state.motor_speed[:] = VP.hover_motor_speed_radps
    swarm.state.landed[:] = False
    m = np.array([VP.mass_kg])
    seen = []
    ticks = int(round(seconds / mapping.period_s))
    for k in range(ticks):
        seen.append((swarm.state.pos.copy(), swarm.state.vel.copy()))
        r, v = seen[max(0, k - state_age_ticks)]
        f = force(k * mapping.period_s, r, v)
        if shaper is None:
            sp = setpoints_from_force(f, r, v, 0.0, m, mapping, VP.max_thrust_n, G)
        else:
            sp = shaper.setpoints(f, r, v, 0.0, m, VP.max_thrust_n, G)
        swarm.setpoints.set(
            0,
            ControllerSetpoint.trajectory(
                sp.position_m[0], sp.velocity_mps[0], sp.acceleration_mps2[0], yaw_rad=0.0
            ),
        )
        swarm.step(20)
    return swarm.state.pos[0].copy(), ticks * mapping.period_s


def test_a_steady_force_moves_the_quadcopter_as_commanded():
    # f_cmd = m g e3 + 0.4 N for 5 s from hover: ideal 0.5 (0.4 / m) t^2 = 4.89 m (4.18 m if the
    # 0.1 N/(m/s) drag were not compensated). Measured: the re-anchored mapping 3.61 m (0.74:
    # the velocity loop's D term and the drag take the feed-forward, no position error ever
    # builds up to give it back); the shaper 4.83 m horizontally, 4.89 m vertically (the
    # re-anchored one 4.97 m vertically, z has no D term).
    ideal = 0.5 * 0.4 / VP.mass_kg * 5.0**2
    for axis in (0, 2):
        push = np.zeros(3)
        push[axis] = 0.4

        def force(t, r, v, push=push):
            return np.array([[0.0, 0.0, VP.mass_kg * G]]) + push

        moved = _fly(SetpointShaper(SetpointMapping()), force, 5.0)[0] - [0.0, 0.0, 20.0]
        assert moved[axis] == pytest.approx(ideal, rel=0.03), (axis, moved)
        assert np.abs(np.delete(moved, axis)).max() < 0.02
    # the stateless mapping loses a quarter of it horizontally
    moved = _fly(None, lambda t, r, v: np.array([[0.4, 0.0, VP.mass_kg * G]]), 5.0)[0]
    assert moved[0] < 0.8 * ideal


def test_the_slot_force_holds_a_moving_slot_with_a_late_state():
    # The law's spring-damper (kp 0.5, kd 1.2 per unit mass) towards a slot starting 0.7 m
    # east, moving north at 1.5 m/s; the guidance sees a state 2 ticks (40 ms) old, as after a
    # MAVLink link. Measured after 20 s: re-anchored, 0.85 m behind the slot and growing (the
    # position setpoint r + v T is v (T/2 - 40 ms) behind the vehicle every tick, the velocity
    # integrator winds against the motion at -0.026 m/s^2 per s, the spring pushes 0.44 N
    # against it: the live flights' "steady 0.4 N that does not move them"); with the shaper
    # 0.06 m ahead = 1.5 m/s x 40 ms, the age of the state (the law sees it on its slot).
    kp, kd, vs = 0.5, 1.2, np.array([0.0, 1.5, 0.0])
    start = np.array([0.7, 0.0, 20.0])

    def force(t, r, v):
        f = VP.mass_kg * (kp * (start + vs * t - r) + kd * (vs - v))
        f[:, 2] += VP.mass_kg * G
        return f

    for shaper, lo, hi in ((SetpointShaper(SetpointMapping()), 0.04, 0.08), (None, -5.0, -0.5)):
        r, t = _fly(shaper, force, 20.0, state_age_ticks=2)
        err = r - (start + vs * t)
        assert lo < err[1] < hi, (shaper, err)
        assert np.abs(err[[0, 2]]).max() < 0.02, err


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
    # the formation re-forms after the encounter (RMS measured at 50 s: 0.001-0.006 m;
    # position_velocity < 0.001 m since the SetpointShaper, 0.005 m re-anchored). Peaks: the
    # velocity mode, with no feed-forward, 4.9 m; position_velocity 6.5 m with the shaper (4.3 m
    # re-anchored), as the point masses that realise f_cmd exactly (6.2-6.8 m, seed 0)
    assert rec.formation_rms_m[rec.t_s >= 54.0].max() < 0.05
    np.testing.assert_allclose(np.linalg.norm(rec.attitude_wxyz, axis=-1), 1.0, atol=1e-9)

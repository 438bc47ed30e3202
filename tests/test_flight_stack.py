"""The PX4-style cascade (sim_bridge.flight_stack) on the Table 2 vehicle: step responses held to
PROMISED_RESPONSE, limits, the mixer's priorities, and the compiled kernel against the numpy
reference."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_vehicle
from sim_bridge.dynamics import IX_MOTOR, quat_from_euler
from sim_bridge.flight_reference import step_many_reference
from sim_bridge.flight_stack import (
    C_SAT,
    M_ACC_XY,
    M_POS_Z,
    M_VEL_XY,
    PROMISED_RESPONSE,
    SV_POS,
    ControllerSetpoint,
    Gains,
    Swarm,
    gains_from_params,
)
from sim_bridge.params import SimParams

VP = load_vehicle()
SP = ControllerSetpoint
DT = 0.001


def hovering(n: int = 1, z: float = 10.0, gains: Gains | None = None) -> Swarm:
    """Swarm hovering at ``z`` after 2 s of position hold."""
    pos = np.column_stack([np.arange(n) * 3.0, np.zeros(n), np.full(n, z)])
    sw = Swarm(VP, n=n, positions_enu_m=pos, gains=gains)
    sw.state.motor_speed[:] = sw.models[0].hover_motor_speed_radps
    sw.state.landed[:] = False
    for i in range(n):
        sw.setpoints.set(i, SP.trajectory(position_enu_m=pos[i]))
    sw.step(2000)
    return sw


def record(sw: Swarm, sp: ControllerSetpoint, seconds: float, f, every: int = 10) -> np.ndarray:
    sw.setpoints.set(0, sp)
    out = []
    for _ in range(int(round(seconds / (every * DT)))):
        sw.step(every)
        out.append(f(sw))
    return np.array(out)


def settle_time(y: np.ndarray, target: float, tol: float, dt: float) -> float:
    outside = np.flatnonzero(np.abs(y - target) > tol)
    return 0.0 if outside.size == 0 else (outside[-1] + 1) * dt


def test_steady_hover_thrust_is_weight():
    sw = hovering()
    sw.step(3000)
    w_h = sw.models[0].hover_motor_speed_radps
    np.testing.assert_allclose(sw.state.motor_speed[0], w_h, rtol=1e-3)
    thrust = VP.thrust_coefficient * np.sum(sw.state.motor_speed[0] ** 2)
    assert thrust == pytest.approx(VP.mass_kg * VP.gravity_mps2, rel=2e-3)
    np.testing.assert_allclose(sw.state.pos[0], [0, 0, 10.0], atol=1e-3)
    assert sw.thrust_setpoint[0] == pytest.approx(sw.models[0].hover_thrust_norm, rel=1e-3)


def test_velocity_step_east_within_promise():
    sw = hovering()
    sp = SP.trajectory(
        position_enu_m=[0, 0, 10.0], velocity_enu_mps=[2.0, 0, 0], mask=M_VEL_XY | M_POS_Z
    )
    vx = record(sw, sp, 10.0, lambda s: s.state.vel[0, 0])
    overshoot = (vx.max() - 2.0) / 2.0
    assert 0.0 <= overshoot <= PROMISED_RESPONSE["velocity_step_2mps_overshoot_frac"]
    assert settle_time(vx, 2.0, 0.1, 0.01) <= PROMISED_RESPONSE["velocity_step_2mps_settle_s"]
    assert vx[-1] == pytest.approx(2.0, rel=0.02)  # slow PI tail: still 1 % high at 10 s
    assert abs(sw.state.vel[0, 1]) < 1e-6 and abs(sw.state.pos[0, 2] - 10.0) < 0.05


def test_position_step_5m_reached_within_promise():
    sw = hovering()
    x = record(sw, SP.trajectory(position_enu_m=[5.0, 0, 10.0]), 12.0, lambda s: s.state.pos[0, 0])
    assert x.max() - 5.0 <= PROMISED_RESPONSE["position_step_5m_overshoot_m"]
    assert settle_time(x, 5.0, 0.1, 0.01) <= PROMISED_RESPONSE["position_step_5m_settle_s"]
    np.testing.assert_allclose(sw.state.pos[0], [5.0, 0, 10.0], atol=0.02)


def test_attitude_thrust_setpoint_holds_commanded_tilt():
    sw = hovering()
    roll = math.radians(20.0)
    thrust = sw.models[0].hover_thrust_norm / math.cos(roll)
    sp = SP.attitude(quat_from_euler(roll, 0.0, 0.0), thrust)
    phi = record(sw, sp, 1.5, lambda s: math.degrees(s.state.euler_rad()[0, 0]), every=1)
    assert (phi.max() - 20.0) / 20.0 <= PROMISED_RESPONSE["attitude_step_20deg_overshoot_frac"]
    assert settle_time(phi, 20.0, 1.0, DT) <= PROMISED_RESPONSE["attitude_step_20deg_settle_s"]
    assert phi[-1] == pytest.approx(20.0, abs=0.2)
    # thrust / cos(tilt) holds altitude: only the climb picked up while tilting in remains
    assert abs(sw.state.vel[0, 2]) < 0.25


def test_tilt_limit_respected():
    sw = hovering()
    sp = SP.trajectory(
        position_enu_m=[0, 0, 10.0], acceleration_enu_mps2=[30.0, 0, 0], mask=M_ACC_XY | M_POS_Z
    )
    tilt = record(sw, sp, 2.0, lambda s: math.degrees(s.state.tilt_rad()[0]), every=1)
    assert tilt.max() <= 45.0 + 0.5
    assert tilt[-1] == pytest.approx(45.0, abs=0.5)  # it does use the allowed tilt
    g = Gains(tilt_max_rad=math.radians(25.0))
    sw = hovering(gains=g)
    tilt = record(
        sw,
        SP.trajectory(velocity_enu_mps=[12.0, 0, 0]),
        3.0,
        lambda s: math.degrees(s.state.tilt_rad()[0]),
        every=1,
    )
    assert tilt.max() <= 25.0 + 0.5


def test_speed_limits_horizontal_climb_descent():
    sw = hovering()
    v = record(
        sw,
        SP.trajectory(position_enu_m=[200.0, 0, 10.0]),
        20.0,
        lambda s: np.hypot(*s.state.vel[0, :2]),
    )
    assert v.max() <= 12.0 * 1.05 and v.max() > 11.5  # velocity-loop overshoot of the limit
    sw = hovering()
    out = record(
        sw,
        SP.trajectory(position_enu_m=[0, 0, 40.0]),
        8.0,
        lambda s: (s.state.vel[0, 2], s.velocity_setpoint[0, 2]),
    )
    vz, vz_sp = out[:, 0], out[:, 1]
    assert vz_sp.max() == pytest.approx(3.0, abs=1e-12)  # the setpoint is clamped exactly
    # the velocity PI (MPC_Z_VEL_P_ACC 4, I 2) overshoots a step in its setpoint by ~7 %
    assert vz.max() <= 3.0 * 1.10 and vz[-100:].mean() == pytest.approx(3.0, abs=0.02)
    sw = hovering(z=30.0)
    vz = record(sw, SP.trajectory(position_enu_m=[0, 0, 5.0]), 8.0, lambda s: s.state.vel[0, 2])
    assert vz.min() >= -1.5 * 1.10 and vz.min() < -1.45
    # a per-setpoint limit (the commander's takeoff speed) overrides the gains
    sw = hovering()
    sp = SP.trajectory(position_enu_m=[0, 0, 30.0]).with_limits(vz_up_max_mps=1.5)
    vz = record(sw, sp, 6.0, lambda s: s.state.vel[0, 2])
    assert vz.max() <= 1.5 * 1.10 and vz.max() > 1.45


def test_yaw_and_yaw_rate_setpoints():
    sw = hovering()
    yaw = record(
        sw,
        SP.trajectory(position_enu_m=[0, 0, 10.0], yaw_rad=1.0),
        6.0,
        lambda s: s.state.euler_rad()[0, 2],
    )
    assert yaw[-1] == pytest.approx(1.0, abs=0.01)
    assert yaw.max() <= 1.0 + 0.05
    sw = hovering()
    rate = record(
        sw,
        SP.trajectory(position_enu_m=[0, 0, 10.0], yaw_rate_radps=0.5),
        4.0,
        lambda s: s.state.omega[0, 2],
    )
    assert np.mean(rate[-100:]) == pytest.approx(0.5, abs=0.01)


def test_body_rate_setpoint_tracks():
    sw = hovering()
    h = sw.models[0].hover_thrust_norm
    p = record(sw, SP.body_rates([1.0, 0.0, 0.0], h), 0.4, lambda s: s.state.omega[0, 0], every=1)
    assert p[-1] == pytest.approx(1.0, abs=0.05)
    assert p.max() <= 1.15
    assert np.argmax(p > 0.9) * DT < 0.15  # 90 % rise within 150 ms


def test_climb_rate_thrust_attitude_setpoint():
    """ArduPilot reading of SET_ATTITUDE_TARGET thrust: 0.5 holds altitude, 1.0 full climb."""
    sw = hovering()
    level = quat_from_euler(0, 0, 0)
    record(sw, SP.attitude(level, 0.5, climb_rate_thrust=True), 3.0, lambda s: 0)
    assert abs(sw.state.vel[0, 2]) < 0.02 and abs(sw.state.pos[0, 2] - 10.0) < 0.05
    vz = record(
        sw, SP.attitude(level, 1.0, climb_rate_thrust=True), 4.0, lambda s: s.state.vel[0, 2]
    )
    assert vz[-1] == pytest.approx(3.0, abs=0.05)


def test_mixer_keeps_thrust_roll_pitch_and_drops_yaw():
    sw = hovering()
    h = sw.models[0].hover_thrust_norm
    sw.setpoints.set(0, SP.body_rates([0.0, 0.0, 3.4], h))  # near MC_YAWRATE_MAX
    sw.step(1)
    w2 = sw.motor_cmd[0] ** 2
    wrench = sw.models[0].allocation @ w2
    assert wrench[0] == pytest.approx(h * sw.models[0].max_thrust_n, rel=1e-9)
    assert abs(wrench[1]) < 1e-9 and abs(wrench[2]) < 1e-9
    assert sw.ctrl[0, C_SAT + 4] == 1.0  # yaw saturated positive
    assert np.all(sw.motor_cmd[0] <= VP.motor_speed_max_radps + 1e-9)
    assert np.all(sw.motor_cmd[0] >= VP.motor_speed_min_radps)


def test_idle_stays_on_ground_off_stops_motors_position_takes_off():
    sw = Swarm(VP, n=1)
    sw.setpoints.set(0, SP.idle())
    sw.step(1000)
    assert sw.state.landed[0] and sw.state.pos[0, 2] == 0.0
    assert 0 < sw.state.motor_speed[0, 0] < sw.models[0].hover_motor_speed_radps
    sw.setpoints.set(0, SP.off())
    sw.step(500)
    assert sw.state.motor_speed[0].max() < 1.0
    sw.setpoints.set(0, SP.trajectory(position_enu_m=[0, 0, 2.0]))
    sw.step(5000)
    assert not sw.state.landed[0]
    assert sw.state.pos[0, 2] == pytest.approx(2.0, abs=0.05)


def test_gains_from_params():
    p = SimParams("px4")
    p.set("MPC_TILTMAX_AIR", 30.0)
    p.set("MPC_XY_VEL_MAX", 8.0)
    g = gains_from_params(p)
    assert g.tilt_max_rad == pytest.approx(math.radians(30.0), rel=1e-6)
    assert g.xy_vel_max == pytest.approx(8.0) and g.xy_p == pytest.approx(0.95)
    assert g.rollrate_max_radps == pytest.approx(math.radians(220.0), rel=1e-6)
    ga = gains_from_params(SimParams("ardupilot"))
    assert ga.tilt_max_rad == pytest.approx(math.radians(30.0))  # ANGLE_MAX 3000 cdeg
    assert ga.z_vel_max_up == pytest.approx(2.5)


def test_kernel_matches_reference_on_every_setpoint_kind():
    """Eight vehicles, each on a different kind of setpoint (one taking off from the ground),
    300 steps: compiled kernel == numpy reference to 1e-9."""
    pos = np.array([[i * 2.0, 0, 2.0] for i in range(7)] + [[14.0, 0, 0.0]])
    sw = Swarm(VP, n=8, positions_enu_m=pos)
    sw.state.motor_speed[:7] = sw.models[0].hover_motor_speed_radps
    sw.state.landed[:7] = False
    sw.state.vel[:7] = np.random.default_rng(3).normal(scale=0.3, size=(7, 3))
    h = sw.models[0].hover_thrust_norm
    sw.setpoints.set(0, SP.trajectory(position_enu_m=[5, 3, 4], yaw_rad=1.0))
    sw.setpoints.set(1, SP.trajectory(velocity_enu_mps=[2, 0, 0]))
    accel = SP.trajectory(acceleration_enu_mps2=[30, 0, 0], mask=M_ACC_XY | M_POS_Z)
    accel.values[SV_POS + 2] = 2.0
    sw.setpoints.set(2, accel)
    sw.setpoints.set(3, SP.attitude(quat_from_euler(0.3, 0, 0.5), 0.45))
    sw.setpoints.set(4, SP.body_rates([0.5, 0, 1.0], h))
    sw.setpoints.set(5, SP.attitude(quat_from_euler(0, 0.2, 0), 0.6, climb_rate_thrust=True))
    sw.setpoints.set(
        6,
        SP.trajectory(
            position_enu_m=[12, 0, 2],
            velocity_enu_mps=[1, 0, 0],
            acceleration_enu_mps2=[0.5, 0, 0],
            yaw_rate_radps=0.5,
        ),
    )
    sw.setpoints.set(7, SP.trajectory(position_enu_m=[14, 0, 2]).with_limits(vz_up_max_mps=1.5))
    ref = sw.copy()
    for _ in range(3):
        sw.step(100)
        step_many_reference(ref, ref.setpoints, DT, 100)
        np.testing.assert_allclose(sw.state.x, ref.state.x, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(sw.ctrl, ref.ctrl, rtol=1e-12, atol=1e-9)
        np.testing.assert_array_equal(sw.state.landed, ref.state.landed)
    assert not sw.state.landed[7] and sw.state.pos[7, 2] > 0.05  # it did take off


def test_kernel_matches_reference_in_mixer_saturation():
    """Yaw saturation drives rotors to w_min = 0, where w = sqrt(w^2) turns round-off in w^2
    (1e-16 of w_max^2) into 1e-5 rad/s of speed. Everything else agrees to 1e-9, and the rotor
    speeds squared (what the physics uses) to 1e-9 of w_max^2."""
    sw = hovering(n=2)
    h = sw.models[0].hover_thrust_norm
    sw.setpoints.set(0, SP.body_rates([0.5, 0, 3.0], h))
    sw.setpoints.set(1, SP.trajectory(position_enu_m=[3, 0, 10], yaw_rad=3.0))
    ref = sw.copy()
    sw.step(100)
    step_many_reference(ref, ref.setpoints, DT, 100)
    np.testing.assert_allclose(
        sw.state.x[:, :IX_MOTOR], ref.state.x[:, :IX_MOTOR], rtol=1e-9, atol=1e-9
    )
    np.testing.assert_allclose(
        sw.state.motor_speed**2,
        ref.state.motor_speed**2,
        rtol=0,
        atol=1e-9 * VP.motor_speed_max_radps**2,
    )
    np.testing.assert_allclose(sw.ctrl, ref.ctrl, rtol=1e-9, atol=1e-9)
    assert sw.ctrl[0, C_SAT + 4] == 1.0  # the yaw limit was hit


# Speed (>= 100 x real time for 8 vehicles at 1 kHz) is measured by `make bench`
# (sim_bridge.bench_physics), never asserted here: a timed test fails on a loaded machine.

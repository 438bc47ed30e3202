"""The 6-DOF model (sim_bridge.dynamics): physics checks with stated tolerances, and the
compiled kernel against the numpy reference."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import load_vehicle
from sim_bridge.dynamics import (
    IX_MOTOR,
    IX_OMEGA,
    IX_POS,
    IX_QUAT,
    IX_VEL,
    P_G,
    ROTOR_DIRECTIONS_FLU,
    ROTOR_SPIN_CCW,
    SwarmState,
    VehicleModel,
    derivatives_body_velocity,
    derivatives_reference,
    euler_from_quat,
    quat_from_euler,
    rk4_step_reference,
    rotation_matrix,
    stack_models,
    step_dynamics,
    step_dynamics_reference,
    transform_inertial_to_body,
)
from sim_bridge.flight_stack import ControllerSetpoint, Swarm, step_many

VP = load_vehicle()
MODEL = VehicleModel.from_params(VP)
DT = 0.001


def arrays(n: int = 1):
    return stack_models([MODEL] * n)


def hover_state(z: float = 10.0) -> SwarmState:
    s = SwarmState.at_rest(np.array([[0.0, 0.0, z]]))
    s.motor_speed[:] = MODEL.hover_motor_speed_radps
    s.landed[:] = False
    return s


def test_allocation_matrix_is_px4_quad_x():
    a = MODEL.allocation
    l_arm = VP.arm_length_m / np.sqrt(2.0)
    kt, kd = VP.thrust_coefficient, VP.moment_coefficient
    # rotor 1 front-right, 2 rear-left, 3 front-left, 4 rear-right (FLU: left is +y)
    np.testing.assert_array_equal(ROTOR_DIRECTIONS_FLU[:, :2], [[1, -1], [-1, 1], [1, 1], [-1, -1]])
    np.testing.assert_array_equal(ROTOR_SPIN_CCW, [1, 1, -1, -1])
    expected = np.array([
        [kt, kt, kt, kt],
        [-l_arm * kt, l_arm * kt, l_arm * kt, -l_arm * kt],  # tau_x = sum r_y f
        [-l_arm * kt, l_arm * kt, -l_arm * kt, l_arm * kt],  # tau_y = -sum r_x f
        [-kd, -kd, kd, kd],  # CCW rotors push the body CW
    ])
    np.testing.assert_allclose(a, expected, rtol=1e-15)
    # speeding up the left rotors rolls right-side-down... i.e. positive roll about +x_B:
    w2 = np.full(4, MODEL.hover_motor_speed_radps**2)
    w2[[1, 2]] *= 1.01
    assert (a @ w2)[1] > 0
    # speeding up the CW rotors (3, 4) yaws the body counter-clockwise (+z)
    w2 = np.full(4, MODEL.hover_motor_speed_radps**2)
    w2[[2, 3]] *= 1.01
    assert (a @ w2)[3] > 0


def test_hover_speed_holds_the_weight():
    w_h = MODEL.hover_motor_speed_radps
    assert w_h == pytest.approx(VP.hover_motor_speed_radps, rel=1e-12)
    assert 4 * VP.thrust_coefficient * w_h**2 == pytest.approx(VP.mass_kg * VP.gravity_mps2,
                                                               rel=1e-12)
    # thrust margin of paper note 15: max thrust about 2.5 x weight
    assert MODEL.max_thrust_n / (VP.mass_kg * VP.gravity_mps2) == pytest.approx(2.5, abs=0.03)
    s = hover_state()
    phys, alloc, _ = arrays()
    d = derivatives_reference(s.x, s.motor_speed.copy(), phys, alloc)
    np.testing.assert_allclose(d[0, IX_VEL:IX_VEL + 3], 0.0, atol=1e-12)
    step_dynamics(s, phys, alloc, np.full((1, 4), w_h), DT, 1000)
    np.testing.assert_allclose(s.pos[0], [0, 0, 10.0], atol=1e-9)


def test_free_fall_with_motors_off_is_g_plus_linear_drag():
    s = SwarmState.at_rest(np.array([[0.0, 0.0, 100.0]]))
    s.landed[:] = False
    phys, alloc, _ = arrays()
    d = derivatives_reference(s.x, np.zeros((1, 4)), phys, alloc)
    assert d[0, IX_VEL + 2] == pytest.approx(-VP.gravity_mps2, rel=1e-15)
    step_dynamics(s, phys, alloc, np.zeros((1, 4)), DT, 2000)
    t = 2.0
    k_m = VP.linear_drag_coefficient / VP.mass_kg
    g = VP.gravity_mps2
    vz = -(g / k_m) * (1 - np.exp(-k_m * t))  # exact solution of v' = -g - (k/m) v
    z = 100.0 - (g / k_m) * (t - (1 - np.exp(-k_m * t)) / k_m)
    assert s.vel[0, 2] == pytest.approx(vz, abs=1e-9)
    assert s.pos[0, 2] == pytest.approx(z, abs=1e-9)


def test_roll_torque_gives_tau_over_ixx():
    tau_x = 0.01  # N m
    w2 = MODEL.allocation_inv @ np.array([VP.mass_kg * VP.gravity_mps2, tau_x, 0.0, 0.0])
    s = hover_state()
    s.motor_speed[0] = np.sqrt(w2)
    phys, alloc, _ = arrays()
    d = derivatives_reference(s.x, s.motor_speed.copy(), phys, alloc)
    assert d[0, IX_OMEGA] == pytest.approx(tau_x / VP.inertia_kgm2[0], rel=1e-9)
    np.testing.assert_allclose(d[0, IX_OMEGA + 1:IX_OMEGA + 3], 0.0, atol=1e-9)
    step_dynamics(s, phys, alloc, s.motor_speed.copy(), DT, 10)
    assert s.omega[0, 0] == pytest.approx(tau_x / VP.inertia_kgm2[0] * 0.01, rel=1e-9)


def test_gyroscopic_term_is_omega_cross_i_omega():
    rng = np.random.default_rng(1)
    inertia = np.array([0.01, 0.02, 0.03])
    vp = type(VP)(**{**VP.__dict__, "inertia_kgm2": inertia})
    model = VehicleModel.from_params(vp)
    phys, alloc, _ = stack_models([model])
    s = SwarmState.at_rest(np.array([[0.0, 0.0, 10.0]]))
    s.omega[0] = rng.normal(size=3)
    d = derivatives_reference(s.x, np.zeros((1, 4)), phys, alloc)
    om = s.omega[0]
    np.testing.assert_allclose(d[0, IX_OMEGA:IX_OMEGA + 3], -np.cross(om, inertia * om) / inertia,
                               rtol=1e-12)


def test_motor_lag_is_first_order_and_speed_is_limited():
    s = hover_state()
    s.motor_speed[:] = 0.0
    phys, alloc, _ = arrays()
    target = 3000.0
    n_tau = int(round(VP.motor_time_constant_s / DT))
    step_dynamics(s, phys, alloc, np.full((1, 4), target), DT, n_tau)
    # RK4 with dt/tau = 0.05: global error ~ 20 (dt/tau)^5 / 120 = 5e-8
    assert s.motor_speed[0, 0] == pytest.approx(target * (1 - np.exp(-1.0)), rel=1e-7)
    step_dynamics(s, phys, alloc, np.full((1, 4), 1e5), DT, 1000)  # command above w_max
    assert np.all(s.motor_speed[0] <= VP.motor_speed_max_radps + 1e-9)
    assert s.motor_speed[0, 0] == pytest.approx(VP.motor_speed_max_radps, rel=1e-9)


def test_transform_matches_paper_with_note_13_fixed():
    q = quat_from_euler(0.3, -0.2, 1.1)
    t = transform_inertial_to_body(q[None, :])[0]
    np.testing.assert_allclose(t, rotation_matrix(q[None, :])[0].T, atol=1e-15)
    q0, q1, q2, q3 = q
    assert t[2, 0] == pytest.approx(2 * (q1 * q3 + q0 * q2), abs=1e-15)
    # paper note 14 Euler extraction round-trips quat_from_euler
    np.testing.assert_allclose(euler_from_quat(q[None, :])[0], [0.3, -0.2, 1.1], atol=1e-12)


def test_inertial_velocity_form_equals_paper_body_velocity_form():
    """Integrate the paper's body-frame velocity equation and this module's inertial form side by
    side through a manoeuvre; position and R v_B must match v_I."""
    phys, alloc, _ = arrays()
    s = hover_state()
    s.vel[0] = [1.0, -0.5, 0.3]
    s.quat[0] = quat_from_euler(0.2, -0.1, 0.7)
    s.omega[0] = [0.4, -0.3, 0.2]
    x_i = s.x.copy()
    x_b = s.x.copy()
    r = rotation_matrix(x_b[:, IX_QUAT:IX_QUAT + 4])[0]
    x_b[0, IX_VEL:IX_VEL + 3] = r.T @ x_i[0, IX_VEL:IX_VEL + 3]
    w_h = MODEL.hover_motor_speed_radps
    for k in range(500):
        cmd = w_h * (1 + 0.05 * np.array([[np.sin(k / 50), -np.sin(k / 70), np.cos(k / 60), 0.0]]))
        x_i = rk4_step_reference(x_i, cmd, phys, alloc, DT)
        x_b = rk4_step_reference(x_b, cmd, phys, alloc, DT, deriv=derivatives_body_velocity)
    r = rotation_matrix(x_b[:, IX_QUAT:IX_QUAT + 4])[0]
    np.testing.assert_allclose(x_b[0, IX_POS:IX_POS + 3], x_i[0, IX_POS:IX_POS + 3], atol=1e-9)
    np.testing.assert_allclose(r @ x_b[0, IX_VEL:IX_VEL + 3], x_i[0, IX_VEL:IX_VEL + 3],
                               atol=1e-9)
    np.testing.assert_allclose(x_b[0, IX_QUAT:], x_i[0, IX_QUAT:], atol=1e-9)


def test_quaternion_unit_and_momentum_kept_over_ten_minutes():
    """600,000 RK4 steps of a tumbling torque-free body (gravity off): |q| = 1 within 1e-9
    throughout, inertial angular momentum conserved to 1e-6 relative."""
    phys, alloc, _ = arrays()
    phys = phys.copy()
    phys[:, P_G] = 0.0
    s = SwarmState.at_rest(np.array([[0.0, 0.0, 50.0]]))
    s.landed[:] = False
    s.omega[0] = [1.0, 0.5, 2.0]
    inertia = VP.inertia_kgm2

    def momentum() -> np.ndarray:
        return rotation_matrix(s.quat)[0] @ (inertia * s.omega[0])

    l0 = momentum()
    worst = 0.0
    for _ in range(60):
        step_dynamics(s, phys, alloc, np.zeros((1, 4)), DT, 10_000)
        worst = max(worst, abs(np.linalg.norm(s.quat[0]) - 1.0))
    assert s.t_s == pytest.approx(600.0)
    assert worst < 1e-9
    np.testing.assert_allclose(momentum(), l0, rtol=1e-6, atol=1e-9)


def test_quaternion_unit_over_ten_minutes_closed_loop_step_many():
    """600,000 steps of the full kernel (controller + physics) flying a turning climb-and-hold:
    |q| = 1 within 1e-9 at every check."""
    sw = Swarm(VP, n=2, positions_enu_m=np.array([[0.0, 0.0, 0.0], [5.0, 0.0, 0.0]]))
    sw.setpoints.set(0, ControllerSetpoint.trajectory(
        position_enu_m=[0.0, 0.0, 5.0], velocity_enu_mps=[0.0, 0.0, 0.0], yaw_rate_radps=0.8))
    sw.setpoints.set(1, ControllerSetpoint.trajectory(velocity_enu_mps=[1.0, 0.5, 0.0]))
    worst = 0.0
    for _ in range(60):
        step_many(sw, sw.setpoints, DT, 10_000)
        worst = max(worst, np.abs(np.linalg.norm(sw.state.quat, axis=1) - 1.0).max())
    assert sw.state.t_s == pytest.approx(600.0)
    assert worst < 1e-9
    assert sw.state.pos[0, 2] == pytest.approx(5.0, abs=0.01)
    assert sw.state.omega[0, 2] == pytest.approx(0.8, abs=0.01)


def test_drop_from_one_metre_ends_landed_without_penetration():
    s = SwarmState.at_rest(np.array([[0.0, 0.0, 1.0], [2.0, 0.0, 1.0]]))
    s.landed[:] = False
    s.quat[1] = quat_from_euler(0.3, 0.2, 0.5)  # lands tilted: comes to rest level, yaw kept
    s.omega[1] = [0.5, -0.2, 0.1]
    phys, alloc, _ = arrays(2)
    zmin = np.inf
    for _ in range(1500):
        step_dynamics(s, phys, alloc, np.zeros((2, 4)), DT, 1)
        zmin = min(zmin, s.pos[:, 2].min())
    assert zmin >= 0.0
    assert np.all(s.landed)
    np.testing.assert_array_equal(s.pos[:, 2], 0.0)
    np.testing.assert_array_equal(s.vel, 0.0)
    np.testing.assert_array_equal(s.omega, 0.0)
    np.testing.assert_allclose(s.tilt_rad(), 0.0, atol=1e-12)
    # idle thrust below the weight keeps it down; thrust above lifts it off
    w_idle = 0.5 * MODEL.hover_motor_speed_radps
    step_dynamics(s, phys, alloc, np.full((2, 4), w_idle), DT, 500)
    assert np.all(s.landed) and np.all(s.pos[:, 2] == 0.0)
    step_dynamics(s, phys, alloc, np.full((2, 4), 1.2 * MODEL.hover_motor_speed_radps), DT, 500)
    assert not np.any(s.landed) and np.all(s.pos[:, 2] > 0.05)


def test_compiled_dynamics_matches_reference():
    rng = np.random.default_rng(7)
    n = 5
    s = SwarmState.at_rest(rng.uniform(0, 20, size=(n, 3)) + [0, 0, 5])
    s.landed[:] = False
    s.vel[:] = rng.normal(size=(n, 3))
    for i in range(n):
        s.quat[i] = quat_from_euler(*rng.uniform(-0.4, 0.4, 3))
    s.omega[:] = rng.normal(scale=0.5, size=(n, 3))
    s.motor_speed[:] = MODEL.hover_motor_speed_radps * rng.uniform(0.8, 1.2, size=(n, 4))
    cmd = MODEL.hover_motor_speed_radps * rng.uniform(0.7, 1.3, size=(n, 4))
    phys, alloc, _ = arrays(n)
    ref = s.copy()
    step_dynamics(s, phys, alloc, cmd, DT, 300)
    step_dynamics_reference(ref, phys, alloc, cmd, DT, 300)
    np.testing.assert_allclose(s.x, ref.x, rtol=1e-12, atol=1e-9)
    np.testing.assert_array_equal(s.landed, ref.landed)
    # and the motor states really moved (the comparison is not of a frozen state)
    assert np.abs(s.x[:, IX_MOTOR:] - cmd).max() < 1e-3 * MODEL.hover_motor_speed_radps


def test_step_rejects_too_coarse_a_step():
    s = hover_state()
    phys, alloc, _ = arrays()
    with pytest.raises(ValueError):
        step_dynamics(s, phys, alloc, np.zeros((1, 4)), 0.005, 1)

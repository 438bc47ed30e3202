"""6-DOF quadcopter rigid-body model of the paper (section II.D), for a whole swarm at once.

Frames and units (SI throughout)
--------------------------------
- Inertial frame: ENU, z up (the paper's frame; gravity is ``-g e3``). The ground is the plane
  ``z = 0`` (the vehicle's centre of mass rests on it).
- Body frame: FLU (x forward, y left, z up). Thrust acts along ``+z_B``.
- Quaternion: scalar first ``(w, x, y, z)``, rotating body vectors into the inertial frame,
  ``v_I = R(q) v_B``. The paper's inertial-to-body matrix is ``T_I^B = R(q)^T``; its row 3
  column 1 is ``2(q1 q3 + q0 q2)`` (the paper misprints ``q4``: paper note 13 in
  ``docs/paper-notes.md``).
- Yaw: angle of the body x axis from inertial +x (east), counter-clockwise (ENU convention).

State of N vehicles: one ``(N, 17)`` float64 array (see :class:`SwarmState`)::

    [0:3]   position_enu_m        inertial position of the centre of mass, m
    [3:6]   velocity_enu_mps      inertial velocity, m/s
    [6:10]  quat_wxyz             body -> inertial unit quaternion
    [10:13] omega_body_radps      body angular rates (p, q, r) about FLU axes, rad/s
    [13:17] motor_speed_radps     rotor speeds, rad/s (always >= 0)

Velocity: the paper integrates body-frame velocity,
``v_B' = -omega x v_B + (T/m) e3 - T_I^B g e3``. This module integrates the inertial velocity,
``v_I' = R(q) (T/m) e3 - g e3 - (k_drag/m) v_I``, which is the same equation
(``v_I = R v_B`` and ``R' = R [omega]x`` make the ``omega x v_B`` term vanish); linear isotropic
drag is the same in either frame. :func:`derivatives_body_velocity` keeps the paper's form and
the tests integrate both and compare.

Rotor layout: PX4 "quad X" (airframe geometry ``quad_x``), numbering and spin as PX4::

            front (+x_B)
        3 (CW)     1 (CCW)
              \\   /
               \\ /
               / \\
              /   \\
        2 (CCW)    4 (CW)
            left is +y_B

    rotor 1: front-right  r = l (+1, -1, 0)   spins CCW seen from above
    rotor 2: rear-left    r = l (-1, +1, 0)   CCW
    rotor 3: front-left   r = l (+1, +1, 0)   CW
    rotor 4: rear-right   r = l (-1, -1, 0)   CW
    with l = b / sqrt(2), b the arm length (centre to rotor).

Thrust ``f_i = k_T w_i^2`` along ``+z_B``; its torque is ``r_i x f_i e3 = (r_y f, -r_x f, 0)``
(paper eq. prop_allocation_matrix rows 2-3). A rotor spinning CCW seen from above is dragged CW,
so the reaction on the body is ``-k_d w^2`` about ``+z`` (CW rotors give ``+k_d w^2``). The paper's
yaw row alternates signs because it numbers rotors around the ring; with PX4 numbering the yaw
row is ``k_d [-1, -1, +1, +1]``. ``[T, tau_x, tau_y, tau_z] = A w^2`` with::

    A = [[ kT,      kT,      kT,      kT    ],
         [-l kT,    l kT,    l kT,   -l kT  ],
         [-l kT,    l kT,   -l kT,    l kT  ],
         [-kd,     -kd,      kd,      kd    ]]

Other physics: first-order motor lag ``w' = (w_cmd - w) / tau_m`` with ``w_cmd`` clamped to
``[w_min, w_max]``; gyroscopic term ``omega x I omega``; fixed-step RK4 (the quaternion is
renormalised after every step); inelastic ground contact (:func:`ground_contact_reference`).

Two implementations of the same arithmetic:

- compiled: ``@njit(cache=True)`` loops over vehicles (``_derivs``, ``_rk4_vehicle``,
  ``_ground_contact``), used by :func:`step_dynamics` and by the flight-stack kernel;
- reference: readable vectorised numpy (``*_reference``), used by the tests to check the
  compiled code.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from companion.config import VehicleParams

# --- state layout -------------------------------------------------------------------------
IX_POS = 0
IX_VEL = 3
IX_QUAT = 6
IX_OMEGA = 10
IX_MOTOR = 13
STATE_DIM = 17

# --- per-vehicle physical constants (row of the ``phys`` array) ----------------------------
P_MASS = 0  # kg
P_G = 1  # m/s^2
P_KT = 2  # N/(rad/s)^2
P_KD = 3  # N m/(rad/s)^2
P_IXX = 4  # kg m^2
P_IYY = 5
P_IZZ = 6
P_WMIN = 7  # rad/s
P_WMAX = 8  # rad/s
P_TAU_M = 9  # s
P_KDRAG = 10  # N/(m/s)
P_ARM = 11  # m
P_INV_MASS = 12  # 1/kg (reciprocals: the compiled kernel multiplies instead of dividing)
P_INV_IXX = 13
P_INV_IYY = 14
P_INV_IZZ = 15
P_INV_TAU_M = 16  # 1/s
PHYS_DIM = 17

#: Rotor positions in units of l = b/sqrt(2), FLU body frame, PX4 quad-X numbering (index 0 = 1).
ROTOR_DIRECTIONS_FLU = np.array(
    [[1.0, -1.0, 0.0], [-1.0, 1.0, 0.0], [1.0, 1.0, 0.0], [-1.0, -1.0, 0.0]]
)
#: +1 = spins CCW seen from above (reaction torque -k_d w^2 about +z_B), -1 = CW.
ROTOR_SPIN_CCW = np.array([1.0, 1.0, -1.0, -1.0])


def allocation_matrix(
    arm_length_m: float, thrust_coefficient: float, moment_coefficient: float
) -> np.ndarray:
    """Paper eq. prop_allocation_matrix for the PX4 quad-X layout: ``[T, tau] = A w^2``."""
    pos = ROTOR_DIRECTIONS_FLU * (arm_length_m / np.sqrt(2.0))
    kt, kd = thrust_coefficient, moment_coefficient
    return np.array(
        [
            np.full(4, kt),
            pos[:, 1] * kt,
            -pos[:, 0] * kt,
            -ROTOR_SPIN_CCW * kd,
        ]
    )


@dataclass(frozen=True)
class VehicleModel:
    """One vehicle type's physics as the arrays the kernels take.

    ``phys``: (PHYS_DIM,) constants (indices ``P_*``); ``allocation``: A (4, 4);
    ``allocation_inv``: A^-1; ``torque_scale_nm``: the torque of a normalised torque command of 1
    on each axis (roll/pitch: both rotors of one side at ``w_max``, the other two stopped;
    yaw: both rotors of one spin at ``w_max``), N m.
    """

    params: VehicleParams
    phys: np.ndarray
    allocation: np.ndarray
    allocation_inv: np.ndarray
    torque_scale_nm: np.ndarray

    @classmethod
    def from_params(cls, vp: VehicleParams) -> VehicleModel:
        phys = np.zeros(PHYS_DIM)
        phys[P_MASS] = vp.mass_kg
        phys[P_G] = vp.gravity_mps2
        phys[P_KT] = vp.thrust_coefficient
        phys[P_KD] = vp.moment_coefficient
        phys[P_IXX : P_IZZ + 1] = vp.inertia_kgm2
        phys[P_WMIN] = vp.motor_speed_min_radps
        phys[P_WMAX] = vp.motor_speed_max_radps
        phys[P_TAU_M] = vp.motor_time_constant_s
        phys[P_KDRAG] = vp.linear_drag_coefficient
        phys[P_ARM] = vp.arm_length_m
        phys[P_INV_MASS] = 1.0 / vp.mass_kg
        phys[P_INV_IXX : P_INV_IZZ + 1] = 1.0 / vp.inertia_kgm2
        phys[P_INV_TAU_M] = 1.0 / vp.motor_time_constant_s
        a = allocation_matrix(vp.arm_length_m, vp.thrust_coefficient, vp.moment_coefficient)
        f_max = vp.thrust_coefficient * vp.motor_speed_max_radps**2
        l_arm = vp.arm_length_m / np.sqrt(2.0)
        scale = np.array(
            [2.0 * l_arm * f_max, 2.0 * l_arm * f_max, 2.0 * vp.moment_coefficient
             * vp.motor_speed_max_radps**2]
        )
        phys.setflags(write=False)
        return cls(vp, phys, a, np.linalg.inv(a), scale)

    @property
    def max_thrust_n(self) -> float:
        return 4.0 * self.phys[P_KT] * self.phys[P_WMAX] ** 2

    @property
    def hover_thrust_norm(self) -> float:
        """Collective thrust, as a fraction of the maximum, that holds the weight."""
        return self.phys[P_MASS] * self.phys[P_G] / self.max_thrust_n

    @property
    def hover_motor_speed_radps(self) -> float:
        return float(np.sqrt(self.phys[P_MASS] * self.phys[P_G] / (4.0 * self.phys[P_KT])))


@dataclass(frozen=True)
class VehicleStateView:
    """One vehicle's state as plain values (what the commander reads), inertial ENU, SI."""

    position_enu_m: np.ndarray
    velocity_enu_mps: np.ndarray
    quat_wxyz: np.ndarray
    omega_body_radps: np.ndarray
    motor_speed_radps: np.ndarray
    on_ground: bool

    @property
    def yaw_rad(self) -> float:
        return float(yaw_from_quat(self.quat_wxyz[None, :])[0])


class SwarmState:
    """Physical state of N vehicles (one ``(N, 17)`` array, named views with units).

    ``landed`` is the ground-contact flag of :func:`ground_contact_reference` (resting on
    ``z = 0``, unable to lift off with the current thrust). ``t_s`` is simulated time.
    """

    def __init__(self, n: int) -> None:
        if n < 1:
            raise ValueError("need at least one vehicle")
        self.x = np.zeros((n, STATE_DIM))
        self.x[:, IX_QUAT] = 1.0
        self.landed = np.ones(n, dtype=np.bool_)
        self.t_s = 0.0

    @classmethod
    def at_rest(cls, positions_enu_m: np.ndarray, yaw_rad: np.ndarray | float = 0.0) -> SwarmState:
        """Vehicles at the given positions, level with the given yaw, motors stopped."""
        pos = np.atleast_2d(np.asarray(positions_enu_m, dtype=float))
        s = cls(pos.shape[0])
        s.x[:, IX_POS : IX_POS + 3] = pos
        yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (pos.shape[0],))
        s.x[:, IX_QUAT] = np.cos(yaw / 2)
        s.x[:, IX_QUAT + 3] = np.sin(yaw / 2)
        s.landed[:] = pos[:, 2] <= 0.0
        return s

    @property
    def n(self) -> int:
        return self.x.shape[0]

    @property
    def pos(self) -> np.ndarray:
        """(N, 3) inertial ENU position, m (a view)."""
        return self.x[:, IX_POS : IX_POS + 3]

    @property
    def vel(self) -> np.ndarray:
        """(N, 3) inertial ENU velocity, m/s (a view)."""
        return self.x[:, IX_VEL : IX_VEL + 3]

    @property
    def quat(self) -> np.ndarray:
        """(N, 4) body->inertial quaternion (w, x, y, z) (a view)."""
        return self.x[:, IX_QUAT : IX_QUAT + 4]

    @property
    def omega(self) -> np.ndarray:
        """(N, 3) body rates about FLU axes, rad/s (a view)."""
        return self.x[:, IX_OMEGA : IX_OMEGA + 3]

    @property
    def motor_speed(self) -> np.ndarray:
        """(N, 4) rotor speeds, rad/s, PX4 quad-X numbering (a view)."""
        return self.x[:, IX_MOTOR : IX_MOTOR + 4]

    def euler_rad(self) -> np.ndarray:
        """(N, 3) roll, pitch, yaw (ZYX), rad, from ``T_I^B`` (paper note 14 formulas)."""
        return euler_from_quat(self.quat)

    def tilt_rad(self) -> np.ndarray:
        """(N,) angle between body z and inertial z, rad."""
        r33 = rotation_matrix(self.quat)[:, 2, 2]
        return np.arccos(np.clip(r33, -1.0, 1.0))

    def vehicle(self, i: int) -> VehicleStateView:
        """Copy of vehicle i's state as a :class:`VehicleStateView`."""
        row = self.x[i]
        return VehicleStateView(
            position_enu_m=row[IX_POS : IX_POS + 3].copy(),
            velocity_enu_mps=row[IX_VEL : IX_VEL + 3].copy(),
            quat_wxyz=row[IX_QUAT : IX_QUAT + 4].copy(),
            omega_body_radps=row[IX_OMEGA : IX_OMEGA + 3].copy(),
            motor_speed_radps=row[IX_MOTOR : IX_MOTOR + 4].copy(),
            on_ground=bool(self.landed[i]),
        )

    def copy(self) -> SwarmState:
        s = SwarmState(self.n)
        s.x[:] = self.x
        s.landed[:] = self.landed
        s.t_s = self.t_s
        return s


# ==========================================================================================
# Rotation helpers (numpy, vectorised over a leading axis)
# ==========================================================================================
def rotation_matrix(q: np.ndarray) -> np.ndarray:
    """(N, 3, 3) body->inertial rotation ``R(q)`` for (N, 4) unit quaternions (w, x, y, z)."""
    q = np.atleast_2d(q)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)], -1),
            np.stack([2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)], -1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z], -1),
        ],
        axis=-2,
    )


def transform_inertial_to_body(q: np.ndarray) -> np.ndarray:
    """The paper's ``T_I^B`` (N, 3, 3), written out as in the paper with paper note 13 fixed."""
    q = np.atleast_2d(q)
    q0, q1, q2, q3 = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack(
        [
            np.stack([q0**2 + q1**2 - q2**2 - q3**2, 2 * (q1 * q2 + q0 * q3),
                      2 * (q1 * q3 - q0 * q2)], -1),
            np.stack([2 * (q1 * q2 - q0 * q3), q0**2 - q1**2 + q2**2 - q3**2,
                      2 * (q2 * q3 + q0 * q1)], -1),
            np.stack([2 * (q1 * q3 + q0 * q2), 2 * (q2 * q3 - q0 * q1),
                      q0**2 - q1**2 - q2**2 + q3**2], -1),
        ],
        axis=-2,
    )


def euler_from_quat(q: np.ndarray) -> np.ndarray:
    """(N, 3) roll, pitch, yaw from ``T_I^B`` (paper note 14): ``phi = atan2(T23, T33)``,
    ``theta = -asin(T13)``, ``psi = atan2(T12, T11)`` (1-based indices)."""
    t = transform_inertial_to_body(q)
    phi = np.arctan2(t[:, 1, 2], t[:, 2, 2])
    theta = -np.arcsin(np.clip(t[:, 0, 2], -1.0, 1.0))
    psi = np.arctan2(t[:, 0, 1], t[:, 0, 0])
    return np.stack([phi, theta, psi], axis=-1)


def yaw_from_quat(q: np.ndarray) -> np.ndarray:
    """(N,) ENU yaw, rad (body x from east, counter-clockwise)."""
    q = np.atleast_2d(q)
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(4,) quaternion of ZYX Euler angles (yaw about z, then pitch about y, roll about x)."""
    cr, sr = np.cos(roll / 2), np.sin(roll / 2)
    cp, sp = np.cos(pitch / 2), np.sin(pitch / 2)
    cy, sy = np.cos(yaw / 2), np.sin(yaw / 2)
    return np.array(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ]
    )


# ==========================================================================================
# Reference implementation (readable numpy, vectorised over vehicles)
# ==========================================================================================
def derivatives_reference(
    x: np.ndarray, motor_cmd: np.ndarray, phys: np.ndarray, alloc: np.ndarray
) -> np.ndarray:
    """State derivative (N, 17) for states ``x`` (N, 17) and motor commands (N, 4) rad/s.

    ``phys`` (N, PHYS_DIM), ``alloc`` (N, 4, 4) the matrices A.
    """
    m = phys[:, P_MASS]
    g = phys[:, P_G]
    inertia = phys[:, P_IXX : P_IZZ + 1]
    v = x[:, IX_VEL : IX_VEL + 3]
    q = x[:, IX_QUAT : IX_QUAT + 4]
    om = x[:, IX_OMEGA : IX_OMEGA + 3]
    w = x[:, IX_MOTOR : IX_MOTOR + 4]

    wrench = np.einsum("nij,nj->ni", alloc, w * w)  # [T, tau_x, tau_y, tau_z]
    thrust = wrench[:, 0]
    tau = wrench[:, 1:4]

    body_z = rotation_matrix(q)[:, :, 2]  # thrust direction in the inertial frame
    acc = (thrust / m)[:, None] * body_z - (phys[:, P_KDRAG] / m)[:, None] * v
    acc[:, 2] -= g

    qw, qx, qy, qz = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    p, qq, r = om[:, 0], om[:, 1], om[:, 2]
    # q' = 1/2 q (x) (0, omega)  ==  1/2 B(omega) q  (paper)
    qdot = 0.5 * np.stack(
        [
            -qx * p - qy * qq - qz * r,
            qw * p + qy * r - qz * qq,
            qw * qq - qx * r + qz * p,
            qw * r + qx * qq - qy * p,
        ],
        axis=-1,
    )
    omdot = (tau - np.cross(om, inertia * om)) / inertia

    w_cmd = np.clip(motor_cmd, phys[:, P_WMIN : P_WMIN + 1], phys[:, P_WMAX : P_WMAX + 1])
    wdot = (w_cmd - w) / phys[:, P_TAU_M : P_TAU_M + 1]

    return np.concatenate([v, acc, qdot, omdot, wdot], axis=1)


def derivatives_body_velocity(
    xb: np.ndarray, motor_cmd: np.ndarray, phys: np.ndarray, alloc: np.ndarray
) -> np.ndarray:
    """The paper's form: like :func:`derivatives_reference` but ``xb[:, 3:6]`` is the
    *body-frame* velocity ``v_B``, with ``v_B' = -omega x v_B + (T/m) e3 - T_I^B g e3 - (k/m) v_B``
    and ``r' = T_B^I v_B``. Used by the tests to show the inertial-velocity form is equivalent."""
    m = phys[:, P_MASS]
    g = phys[:, P_G]
    vb = xb[:, IX_VEL : IX_VEL + 3]
    q = xb[:, IX_QUAT : IX_QUAT + 4]
    om = xb[:, IX_OMEGA : IX_OMEGA + 3]
    t_ib = transform_inertial_to_body(q)
    wrench = np.einsum("nij,nj->ni", alloc, xb[:, IX_MOTOR : IX_MOTOR + 4] ** 2)
    e3 = np.array([0.0, 0.0, 1.0])
    vb_dot = (
        -np.cross(om, vb)
        + (wrench[:, 0] / m)[:, None] * e3
        - g[:, None] * t_ib[:, :, 2]
        - (phys[:, P_KDRAG] / m)[:, None] * vb
    )
    r_dot = np.einsum("nji,nj->ni", t_ib, vb)  # T_B^I = (T_I^B)^T
    d = derivatives_reference(xb, motor_cmd, phys, alloc)  # attitude, rates, motors: identical
    d[:, IX_POS : IX_POS + 3] = r_dot
    d[:, IX_VEL : IX_VEL + 3] = vb_dot
    return d


def rk4_step_reference(
    x: np.ndarray, motor_cmd: np.ndarray, phys: np.ndarray, alloc: np.ndarray, dt_s: float,
    deriv=derivatives_reference,
) -> np.ndarray:
    """One RK4 step (motor commands held over the step), quaternion renormalised. Returns new x."""
    k1 = deriv(x, motor_cmd, phys, alloc)
    k2 = deriv(x + 0.5 * dt_s * k1, motor_cmd, phys, alloc)
    k3 = deriv(x + 0.5 * dt_s * k2, motor_cmd, phys, alloc)
    k4 = deriv(x + dt_s * k3, motor_cmd, phys, alloc)
    xn = x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    qn = xn[:, IX_QUAT : IX_QUAT + 4]
    qn /= np.linalg.norm(qn, axis=1, keepdims=True)
    return xn


def ground_contact_reference(
    x: np.ndarray, phys: np.ndarray, alloc: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Inelastic ground plane ``z = 0`` applied after an integration step.

    For a vehicle at or below ``z = 0``: the position is put back on the plane and downward
    velocity removed. If its thrust cannot lift it (vertical specific force ``T R33 / m - g <= 0``)
    it *rests*: velocity and body rates zeroed (ground friction) and the attitude levelled keeping
    yaw; this is the returned ``landed`` flag. Otherwise it is lifting off (``landed`` False).
    Returns ``(x_new, landed)``.
    """
    x = x.copy()
    below = x[:, IX_POS + 2] <= 0.0
    q = x[:, IX_QUAT : IX_QUAT + 4]
    w = x[:, IX_MOTOR : IX_MOTOR + 4]
    thrust = np.einsum("nj,nj->n", alloc[:, 0, :], w * w)
    r33 = q[:, 0] ** 2 - q[:, 1] ** 2 - q[:, 2] ** 2 + q[:, 3] ** 2
    lift = thrust * r33 / phys[:, P_MASS] - phys[:, P_G]
    resting = below & (lift <= 0.0)
    lifting = below & ~resting

    x[below, IX_POS + 2] = 0.0
    vz = x[:, IX_VEL + 2]
    x[lifting, IX_VEL + 2] = np.maximum(vz[lifting], 0.0)

    if np.any(resting):
        yaw = yaw_from_quat(q[resting])
        x[resting, IX_VEL : IX_VEL + 3] = 0.0
        x[resting, IX_OMEGA : IX_OMEGA + 3] = 0.0
        x[resting, IX_QUAT : IX_QUAT + 4] = np.stack(
            [np.cos(0.5 * yaw), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(0.5 * yaw)], -1
        )
    return x, resting


def step_dynamics_reference(
    state: SwarmState, phys: np.ndarray, alloc: np.ndarray, motor_cmd: np.ndarray,
    dt_s: float, n_steps: int,
) -> None:
    """Numpy twin of :func:`step_dynamics` (in place)."""
    x = state.x
    landed = state.landed
    for _ in range(n_steps):
        x_new = rk4_step_reference(x, motor_cmd, phys, alloc, dt_s)
        x_new, landed_new = ground_contact_reference(x_new, phys, alloc)
        x[:] = x_new
        landed[:] = landed_new
    state.t_s += n_steps * dt_s


# ==========================================================================================
# Compiled implementation (numba): scalar loops over one vehicle, no allocation per step
# ==========================================================================================
@njit(cache=True, inline="always")
def _derivs(s, wcmd, ph, a, out):  # pragma: no cover - compiled
    """Derivative of one vehicle's 17-state ``s`` into ``out`` (see derivatives_reference)."""
    vx = s[3]
    vy = s[4]
    vz = s[5]
    qw = s[6]
    qx = s[7]
    qy = s[8]
    qz = s[9]
    p = s[10]
    q = s[11]
    r = s[12]
    w1 = s[13] * s[13]
    w2 = s[14] * s[14]
    w3 = s[15] * s[15]
    w4 = s[16] * s[16]
    thrust = a[0, 0] * w1 + a[0, 1] * w2 + a[0, 2] * w3 + a[0, 3] * w4
    tx = a[1, 0] * w1 + a[1, 1] * w2 + a[1, 2] * w3 + a[1, 3] * w4
    ty = a[2, 0] * w1 + a[2, 1] * w2 + a[2, 2] * w3 + a[2, 3] * w4
    tz = a[3, 0] * w1 + a[3, 1] * w2 + a[3, 2] * w3 + a[3, 3] * w4
    r13 = 2.0 * (qx * qz + qw * qy)
    r23 = 2.0 * (qy * qz - qw * qx)
    r33 = qw * qw - qx * qx - qy * qy + qz * qz
    inv_m = ph[P_INV_MASS]
    t_m = thrust * inv_m
    kd_m = ph[P_KDRAG] * inv_m
    out[0] = vx
    out[1] = vy
    out[2] = vz
    out[3] = t_m * r13 - kd_m * vx
    out[4] = t_m * r23 - kd_m * vy
    out[5] = t_m * r33 - kd_m * vz - ph[P_G]
    out[6] = 0.5 * (-qx * p - qy * q - qz * r)
    out[7] = 0.5 * (qw * p + qy * r - qz * q)
    out[8] = 0.5 * (qw * q - qx * r + qz * p)
    out[9] = 0.5 * (qw * r + qx * q - qy * p)
    ixx = ph[P_IXX]
    iyy = ph[P_IYY]
    izz = ph[P_IZZ]
    # omega x (I omega) = (q r (Izz - Iyy), r p (Ixx - Izz), p q (Iyy - Ixx))
    out[10] = (tx - q * r * (izz - iyy)) * ph[P_INV_IXX]
    out[11] = (ty - r * p * (ixx - izz)) * ph[P_INV_IYY]
    out[12] = (tz - p * q * (iyy - ixx)) * ph[P_INV_IZZ]
    wmin = ph[P_WMIN]
    wmax = ph[P_WMAX]
    inv_tau = ph[P_INV_TAU_M]
    for j in range(4):
        c = min(max(wcmd[j], wmin), wmax)
        out[13 + j] = (c - s[13 + j]) * inv_tau


@njit(cache=True)
def _rk4_vehicle(x, i, wcmd, ph, a, dt, s, k1, k2, k3, k4, tmp):  # pragma: no cover - compiled
    """Advance vehicle ``i`` of the state array ``x`` (N, 17) in place by one RK4 step.

    ``s``, ``k1``..``k4``, ``tmp`` are (17,) scratch arrays.
    """
    for j in range(STATE_DIM):
        s[j] = x[i, j]
    _derivs(s, wcmd, ph, a, k1)
    for j in range(STATE_DIM):
        tmp[j] = s[j] + 0.5 * dt * k1[j]
    _derivs(tmp, wcmd, ph, a, k2)
    for j in range(STATE_DIM):
        tmp[j] = s[j] + 0.5 * dt * k2[j]
    _derivs(tmp, wcmd, ph, a, k3)
    for j in range(STATE_DIM):
        tmp[j] = s[j] + dt * k3[j]
    _derivs(tmp, wcmd, ph, a, k4)
    h6 = dt / 6.0
    for j in range(STATE_DIM):
        s[j] = s[j] + h6 * (k1[j] + 2.0 * k2[j] + 2.0 * k3[j] + k4[j])
    nq = np.sqrt(s[6] * s[6] + s[7] * s[7] + s[8] * s[8] + s[9] * s[9])
    s[6] /= nq
    s[7] /= nq
    s[8] /= nq
    s[9] /= nq
    for j in range(STATE_DIM):
        x[i, j] = s[j]


@njit(cache=True)
def _ground_contact(s, ph, a):  # pragma: no cover - compiled
    """Ground plane on one vehicle's state (see ground_contact_reference). Returns landed."""
    if s[2] > 0.0:
        return False
    thrust = 0.0
    for j in range(4):
        thrust += a[0, j] * s[13 + j] * s[13 + j]
    qw = s[6]
    qx = s[7]
    qy = s[8]
    qz = s[9]
    r33 = qw * qw - qx * qx - qy * qy + qz * qz
    lift = thrust * r33 / ph[P_MASS] - ph[P_G]
    s[2] = 0.0
    if lift > 0.0:
        if s[5] < 0.0:
            s[5] = 0.0
        return False
    yaw = np.arctan2(2.0 * (qw * qz + qx * qy), 1.0 - 2.0 * (qy * qy + qz * qz))
    for j in range(3):
        s[3 + j] = 0.0
        s[10 + j] = 0.0
    s[6] = np.cos(0.5 * yaw)
    s[7] = 0.0
    s[8] = 0.0
    s[9] = np.sin(0.5 * yaw)
    return True


@njit(cache=True)
def _dynamics_kernel(x, landed, motor_cmd, phys, alloc, dt, n_steps):  # pragma: no cover
    n = x.shape[0]
    s = np.empty(STATE_DIM)
    k1 = np.empty(STATE_DIM)
    k2 = np.empty(STATE_DIM)
    k3 = np.empty(STATE_DIM)
    k4 = np.empty(STATE_DIM)
    tmp = np.empty(STATE_DIM)
    for _ in range(n_steps):
        for i in range(n):
            _rk4_vehicle(x, i, motor_cmd[i], phys[i], alloc[i], dt, s, k1, k2, k3, k4, tmp)
            landed[i] = _ground_contact(x[i], phys[i], alloc[i])


def stack_models(models: list[VehicleModel]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(phys (N, PHYS_DIM), alloc (N, 4, 4), alloc_inv (N, 4, 4))`` C-contiguous float64."""
    phys = np.ascontiguousarray(np.stack([m.phys for m in models]), dtype=np.float64)
    alloc = np.ascontiguousarray(np.stack([m.allocation for m in models]), dtype=np.float64)
    alloc_inv = np.ascontiguousarray(np.stack([m.allocation_inv for m in models]),
                                     dtype=np.float64)
    return phys, alloc, alloc_inv


def step_dynamics(
    state: SwarmState, phys: np.ndarray, alloc: np.ndarray, motor_cmd: np.ndarray,
    dt_s: float, n_steps: int,
) -> None:
    """Physics only (no controller): advance every vehicle ``n_steps`` RK4 steps of ``dt_s``
    with the motor speed commands ``motor_cmd`` (N, 4) rad/s held. Compiled; in place."""
    if not 0.0 < dt_s <= 0.002:
        raise ValueError(f"dt_s={dt_s}: the model needs a step of at most 2 ms (>= 500 Hz)")
    cmd = np.ascontiguousarray(motor_cmd, dtype=np.float64)
    _dynamics_kernel(state.x, state.landed, cmd, phys, alloc, float(dt_s), int(n_steps))
    state.t_s += n_steps * dt_s

"""From the law's commanded force to the setpoint an autopilot takes (pure; ENU/FLU, SI).

Four setpoint modes, chosen in the scenario (``setpoints.mode``), each realising the same
``f_cmd`` through a different loop of a PX4-style flight stack:

* ``acceleration``: ``a_sp = f_cmd / m - g e3`` (limited), the autopilot's acceleration input;
* ``velocity``: ``v_sp = v + a_sp / K_v``: PX4's velocity loop produces ``a = K_v (v_sp - v)``,
  so with its P gain ``K_v`` (``MPC_XY_VEL_P_ACC``, ``MPC_Z_VEL_P_ACC``) it yields ``a_sp``;
* ``position_velocity`` (default): a one-period look-ahead under ``a_sp`` of a reference state,
  ``p_sp = p_ref + v_ref T + a_sp T^2 / 2``, ``v_sp = v_ref + a_sp T``, with ``a_sp`` as
  feed-forward, so the position loop tracks the commanded motion while a lost companion leaves a
  position to hold. :func:`setpoints_from_force` (stateless) takes the measured state as the
  reference every tick; :class:`SetpointShaper` (what the flight code uses) integrates the
  reference from the commanded accelerations and keeps it on a leash around the measured state;
* ``attitude_thrust``: the paper's thrust / pitch / roll mapping (``command.force_to_attitude_
  thrust``) as a quaternion and a normalised thrust 0..1.

The result is a :class:`SetpointBatch` of arrays over vehicles; the MAVLink layer converts a row to
NED and encodes it, the batch runner hands it to the simulated flight stack.

Why ``position_velocity`` needs the reference state (measured on the Table 2 quadcopter under the
emulated PX4 stack, ``sim_bridge.flight_stack``, 50 Hz): re-anchored at the measured state every
tick, the setpoint tells the autopilot "be where you are", so (1) its velocity loop's D term
(``-MPC_XY_VEL_D_ACC a``) and the drag eat the feed-forward that no position error ever builds up
to restore (a steady 0.4 N moves the hovering vehicle 3.61 m in 5 s horizontally instead of 4.89
m, 0.74); (2) any mismatch between the look-ahead ``T`` and the age of the measurement is a
steady position error ``v (T/2 - delay)`` that the velocity integrator integrates without bound
(following a slot at 1.5 m/s with a 40 ms old state: 0.85 m behind after 20 s and growing, the
law's spring pushing 0.44 N against the integrator); (3) an integrator wound up (a climb, a
clamped descent, a hover-thrust error) unwinds only through ``a_sp T``, with a time constant
``1 / (MPC_Z_VEL_I_ACC T)`` = 25 s vertically, 125 s horizontally, the law's spring holding the
vehicle off its slot meanwhile (0.55 m below 10 s after a 1 m/s climb). With the integrated
reference the autopilot's own position and velocity loops see the lag and reject all three:
4.83 m in 5 s, 0.00 m steady error (0.06 m = v x delay ahead of the stale measurement).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from companion.guidance.command import (
    CommandLimits,
    force_to_acceleration_setpoint,
    force_to_attitude_thrust,
    normalized_thrust,
)
from companion.guidance.kernels import shaper_step

SETPOINT_MODES = ("position_velocity", "velocity", "acceleration", "attitude_thrust")


@dataclass(frozen=True)
class SetpointMapping:
    """How ``f_cmd`` becomes a setpoint.

    * ``mode``: one of :data:`SETPOINT_MODES`;
    * ``period_s``: setpoint stream period T (50 Hz default), the look-ahead of
      ``position_velocity``;
    * ``velocity_gain_xy``, ``velocity_gain_z`` (1/s): the autopilot's velocity P gains (PX4
      defaults ``MPC_XY_VEL_P_ACC`` 1.8, ``MPC_Z_VEL_P_ACC`` 4.0) for ``velocity`` mode;
    * ``limits``: tilt, thrust and acceleration limits applied to ``f_cmd`` first;
    * ``reference_leash_m``, ``reference_velocity_leash_mps``: how far the reference state of
      :class:`SetpointShaper` (``position_velocity``) may drift from the measured position and
      velocity before it is pulled back onto that distance (0: re-anchored every tick, the
      stateless mapping; ``inf``: never). Defaults 0.5 m, 1.0 m/s: about twice the largest
      drift of the Table 3 quadcopter run (0.27 m, 0.51 m/s; 99th percentile 0.17 m, 0.26 m/s),
      leaving room for a link's latency (``v x delay``), while bounding the wind-up when the
      vehicle cannot follow (a 2.5 m/s descent against PX4's 1.5 m/s limit then a hold: 0.38 m
      undershoot; without a leash the reference runs away, 38 m).
    """

    mode: str = "position_velocity"
    period_s: float = 0.02
    velocity_gain_xy: float = 1.8
    velocity_gain_z: float = 4.0
    limits: CommandLimits = field(default_factory=CommandLimits)
    reference_leash_m: float = 0.5
    reference_velocity_leash_mps: float = 1.0

    def __post_init__(self) -> None:
        if self.mode not in SETPOINT_MODES:
            raise ValueError(f"setpoint mode must be one of {SETPOINT_MODES}, got {self.mode!r}")
        for name in ("period_s", "velocity_gain_xy", "velocity_gain_z"):
            if not getattr(self, name) > 0.0:
                raise ValueError(f"SetpointMapping.{name} must be > 0")
        for name in ("reference_leash_m", "reference_velocity_leash_mps"):
            if not getattr(self, name) >= 0.0:  # inf allowed (no leash), NaN refused
                raise ValueError(f"SetpointMapping.{name} must be >= 0")


@dataclass(frozen=True, eq=False)
class SetpointBatch:
    """Setpoints of N vehicles (ENU, FLU, SI). Fields a mode does not use are NaN.

    ``position_m``, ``velocity_mps``, ``acceleration_mps2`` (N, 3); ``yaw_rad`` (N,) ENU yaw;
    ``quaternion_wxyz`` (N, 4) body (FLU) -> ENU; ``thrust_norm`` (N,) 0..1.
    """

    mode: str
    position_m: np.ndarray
    velocity_mps: np.ndarray
    acceleration_mps2: np.ndarray
    yaw_rad: np.ndarray
    quaternion_wxyz: np.ndarray
    thrust_norm: np.ndarray

    def __len__(self) -> int:
        return int(self.yaw_rad.shape[0])


def setpoints_from_force(
    f_cmd: np.ndarray,
    positions: np.ndarray,
    velocities: np.ndarray,
    yaw_rad: np.ndarray | float,
    masses: np.ndarray,
    mapping: SetpointMapping,
    max_thrust_n: float,
    gravity_mps2: float = 9.81,
) -> SetpointBatch:
    """Setpoints (one per vehicle) that realise ``f_cmd`` (N, 3) for vehicles at ``positions``,
    ``velocities`` (N, 3), with the commanded yaw (rad, ENU).

    Stateless: ``position_velocity`` is re-anchored at the measured state (see the module notes
    for what that loses); flight code uses :class:`SetpointShaper`, which is this function in
    every other mode.
    """
    f = np.asarray(f_cmd, dtype=float)
    n = f.shape[0]
    nan3 = np.full((n, 3), np.nan)
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), (n,)).copy()
    quat = np.full((n, 4), np.nan)
    thrust = np.full(n, np.nan)
    pos = vel = acc = nan3
    if mapping.mode == "attitude_thrust":
        cmd = force_to_attitude_thrust(f, yaw, masses, mapping.limits, g=gravity_mps2)
        quat = cmd.quaternion
        thrust = normalized_thrust(cmd.thrust_n, max_thrust_n)
    else:
        a_sp = force_to_acceleration_setpoint(f, masses, gravity_mps2, mapping.limits)
        if mapping.mode == "acceleration":
            acc = a_sp
        elif mapping.mode == "velocity":
            gains = np.array([mapping.velocity_gain_xy, mapping.velocity_gain_xy])
            gains = np.append(gains, mapping.velocity_gain_z)
            vel = velocities + a_sp / gains
        else:  # position_velocity
            t = mapping.period_s
            pos = positions + velocities * t + 0.5 * a_sp * t * t
            vel = velocities + a_sp * t
            acc = a_sp
    return SetpointBatch(mapping.mode, pos, vel, acc, yaw, quat, thrust)


def _leash(ref: np.ndarray, measured: np.ndarray, bound: float) -> tuple[np.ndarray, np.ndarray]:
    """``ref`` (N, 3) with every row farther than ``bound`` from ``measured`` moved back along
    ``ref - measured`` onto that distance; and which rows were moved (N,)."""
    d = ref - measured
    dist = np.linalg.norm(d, axis=1)
    over = dist > bound
    if np.any(over):
        ref = ref.copy()
        ref[over] = measured[over] + d[over] * (bound / dist[over])[:, None]
    return ref, over


class SetpointShaper:
    """:func:`setpoints_from_force` with memory: the reference state of ``position_velocity``.

    For ``position_velocity`` it keeps, per vehicle (row), a reference position ``p_ref`` and
    velocity ``v_ref`` and the acceleration ``a_sp`` commanded at the previous call. Each call:

    1. propagate the reference over the time since the previous call (``dt_s``, default the
       setpoint period): ``p_ref += v_ref dt + a dt^2 / 2``, ``v_ref += a dt``; on first use, after
       :meth:`reset`, when the number of rows changes, or for rows whose reference or measurement
       is not finite, seed it from the measured state instead (bumpless: the first setpoint is
       the stateless mapping's);
    2. leash: pull ``p_ref`` back to within ``mapping.reference_leash_m`` of the measured
       position and ``v_ref`` within ``mapping.reference_velocity_leash_mps`` of the measured
       velocity (along the difference; a leash of 0 is the stateless, re-anchored mapping);
    3. send the one-period look-ahead of the reference under the new ``a_sp``:
       ``p_sp = p_ref + v_ref T + a_sp T^2 / 2``, ``v_sp = v_ref + a_sp T``, feed-forward ``a_sp``.

    So a steady commanded force accumulates into a position and velocity error the autopilot's
    loops push along, instead of being re-anchored away every tick. Row ``i`` must be the same
    vehicle from call to call. Other modes are :func:`setpoints_from_force` (no state; calling
    in one clears the reference). ENU, SI; no I/O. The step is the compiled
    :func:`kernels.shaper_step`; its numpy reference is taken when an input is not finite.
    """

    def __init__(self, mapping: SetpointMapping) -> None:
        self.mapping = mapping
        self._p: np.ndarray | None = None  # (N, 3) reference position at the last call, m
        self._v: np.ndarray | None = None  # (N, 3) reference velocity at the last call, m/s
        self._a: np.ndarray | None = None  # (N, 3) acceleration setpoint of the last call, m/s^2
        self._leashed = np.zeros(0, dtype=bool)

    def reset(self) -> None:
        """Forget the reference: the next call seeds it from the measured state."""
        self._p = self._v = self._a = None
        self._leashed = np.zeros(0, dtype=bool)

    @property
    def reference_position_m(self) -> np.ndarray | None:
        """(N, 3) reference position at the last call (after the leash), or None."""
        return None if self._p is None else self._p.copy()

    @property
    def reference_velocity_mps(self) -> np.ndarray | None:
        """(N, 3) reference velocity at the last call (after the leash), or None."""
        return None if self._v is None else self._v.copy()

    @property
    def leashed(self) -> np.ndarray:
        """(N,) rows whose reference the leash pulled back at the last call (position or
        velocity)."""
        return self._leashed.copy()

    def setpoints(
        self,
        f_cmd: np.ndarray,
        positions: np.ndarray,
        velocities: np.ndarray,
        yaw_rad: np.ndarray | float,
        masses: np.ndarray,
        max_thrust_n: float,
        gravity_mps2: float = 9.81,
        dt_s: float | None = None,
    ) -> SetpointBatch:
        """Setpoints that realise ``f_cmd`` (N, 3) for vehicles at ``positions``, ``velocities``
        (N, 3) (measured), commanded yaw (rad, ENU); ``dt_s``: time since the previous call
        (None: ``mapping.period_s``)."""
        mp = self.mapping
        if mp.mode != "position_velocity":
            self.reset()
            return setpoints_from_force(
                f_cmd, positions, velocities, yaw_rad, masses, mp, max_thrust_n, gravity_mps2
            )
        f = np.asarray(f_cmd, dtype=float)
        r = np.asarray(positions, dtype=float)
        v = np.asarray(velocities, dtype=float)
        n = f.shape[0]
        if r.shape != (n, 3) or v.shape != (n, 3):
            raise ValueError(f"positions and velocities must be ({n}, 3)")
        dt = mp.period_s if dt_s is None else float(dt_s)
        if not (np.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt_s must be finite and > 0, got {dt_s}")
        seeded = self._p is not None and self._v is not None and self._a is not None
        seeded = seeded and self._p.shape[0] == n
        lim = mp.limits
        m = np.array(np.broadcast_to(np.asarray(masses, dtype=float), (n,)))
        if seeded:
            p0, v0, a0 = self._p, self._v, self._a
        else:
            p0 = v0 = a0 = np.zeros((n, 3))  # (not read)
        ok, p_sp, v_sp, a_sp, p_ref, v_ref, leashed = shaper_step(
            f, r, v, m, p0, v0, a0,
            seeded, dt, mp.period_s, float(gravity_mps2),
            lim.max_tilt_rad, lim.min_thrust_n, lim.max_thrust_n,
            lim.max_accel_up_mps2, lim.max_accel_down_mps2,
            mp.reference_leash_m, mp.reference_velocity_leash_mps,
        )  # fmt: skip
        if ok:
            self._p, self._v, self._a, self._leashed = p_ref, v_ref, a_sp, leashed
            return _batch(mp.mode, p_sp, v_sp, a_sp.copy(), yaw_rad)
        return self._setpoints_reference(f, r, v, masses, gravity_mps2, dt, seeded, yaw_rad)

    def _setpoints_reference(
        self,
        f: np.ndarray,
        r: np.ndarray,
        v: np.ndarray,
        masses: np.ndarray,
        gravity_mps2: float,
        dt: float,
        seeded: bool,
        yaw_rad: np.ndarray | float,
    ) -> SetpointBatch:
        """The numpy reference of :func:`kernels.shaper_step` (``tests/test_setpoints.py`` holds
        them equal), taken when an input is not finite: it raises on a bad mass as
        :func:`force_to_acceleration_setpoint` does."""
        mp = self.mapping
        a_sp = force_to_acceleration_setpoint(f, masses, gravity_mps2, mp.limits)
        if not seeded:
            p_ref, v_ref = r.copy(), v.copy()
        else:
            p_ref = self._p + self._v * dt + 0.5 * self._a * dt * dt
            v_ref = self._v + self._a * dt
            reseed = ~np.isfinite(np.hstack([p_ref, v_ref, r, v])).all(axis=1)
            p_ref[reseed], v_ref[reseed] = r[reseed], v[reseed]
        p_ref, over_p = _leash(p_ref, r, mp.reference_leash_m)
        v_ref, over_v = _leash(v_ref, v, mp.reference_velocity_leash_mps)
        self._p, self._v, self._a = p_ref, v_ref, a_sp
        self._leashed = over_p | over_v
        t = mp.period_s
        return _batch(
            mp.mode, p_ref + v_ref * t + 0.5 * a_sp * t * t, v_ref + a_sp * t, a_sp.copy(), yaw_rad
        )


def _batch(
    mode: str, pos: np.ndarray, vel: np.ndarray, acc: np.ndarray, yaw_rad: np.ndarray | float
) -> SetpointBatch:
    n = pos.shape[0]
    return SetpointBatch(
        mode,
        pos,
        vel,
        acc,
        np.broadcast_to(np.asarray(yaw_rad, dtype=float), (n,)).copy(),
        np.full((n, 4), np.nan),
        np.full(n, np.nan),
    )

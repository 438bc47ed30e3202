"""Formation reference: the formation centre's trajectory and the per-vehicle references.

A *trajectory* gives, at a time ``t`` [s] (scalar or any array shape), a :class:`FormationState`:
the formation reference point ``r_f`` (the origin of the slot coordinates, usually their
centroid), its velocity ``v_f`` and acceleration ``a_f``, and the orientation ``T_L^I`` of the
local formation frame L with its angular rate and angular acceleration. Frames: inertial is the
paper's z-up ENU frame; L is the formation frame, yawed about +z by the formation yaw ``psi_f``
(so ``T_L^I = R_z(psi_f)``; the formation stays level). Units: m, m/s, m/s^2, rad, rad/s,
rad/s^2.

Angular rate: ``omega_local`` is Algorithm 1's ``omega_f`` (expressed in L, so
``v_i,d = v_f + T_L^I (omega_f x s_i)``); ``omega`` is the same vector in the inertial frame,
``omega = T_L^I omega_local`` (equal here because the rotation is about z). Both satisfy
``d/dt T_L^I = [omega]x T_L^I = T_L^I [omega_local]x``.

Kinds (built from plain dicts by :func:`trajectory_from_dict`):

- ``hover``: a fixed point.
- ``line``: constant velocity for all t.
- ``waypoints``: straight legs, each a rest-to-rest move with a quintic-smoothstep speed ramp
  (continuous velocity *and* acceleration, peak acceleration ``max_accel``) up to the cruise
  speed. Straight legs that pass exactly through each corner can only have a continuous velocity
  if the speed is zero at the corner, so the reference stops at every waypoint; with the heading
  yaw mode the formation turns there (at most ``max_yaw_rate``) before the next leg.
- ``figure_eight``: the paper's single-quad case, a (scaled) lemniscate of Gerono
  ``x = a sin(phi), y = b sin(2 phi)`` with ``phi = 2 pi (t - t0) / period + phase``, rotated by
  ``axis_yaw`` about the centre; analytic derivatives up to jerk. ``b = a / 2`` is Gerono's curve.

Yaw modes: ``heading`` (yaw along the horizontal velocity; waypoints: the leg direction, turning
smoothly while stopped at each waypoint; line: the constant velocity heading; figure-eight: the
exact velocity heading when it turns no faster than ``max_yaw_rate``, otherwise a smoothly
rate-limited tracker of it, :class:`RateLimitedHeadingYaw`), ``fixed``
(``yaw_rad``) and ``schedule`` (``[[t_s, yaw_rad], ...]``; quintic smoothstep between knots, so
yaw rate and yaw acceleration are continuous and zero at each knot, and the yaw equals the
scheduled value at each knot time; values are taken literally, not wrapped, so ``0 -> 4.0``
turns +4 rad; each step is checked against ``max_yaw_rate``). The reported ``yaw`` is wrapped to
[-pi, pi); ``yaw_rate`` and ``yaw_accel`` are the true derivatives.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline

from companion.guidance.errors import ConfigError
from companion.guidance.kernels import slot_references
from companion.guidance.rotations import rotation_from_yaw, wrap_angle

Array = NDArray[np.float64]

__all__ = [
    "DEFAULT_MAX_YAW_RATE_RADPS",
    "FigureEightTrajectory",
    "FixedYaw",
    "FormationState",
    "HeadingYaw",
    "HoverTrajectory",
    "LineTrajectory",
    "RateLimitedHeadingYaw",
    "ScheduledYaw",
    "Trajectory",
    "WaypointTrajectory",
    "YawProfile",
    "trajectory_from_dict",
    "vehicle_references",
]

DEFAULT_MAX_YAW_RATE_RADPS = 0.5
"""Default formation yaw-rate limit [rad/s] (an 8 m-wide formation: 2 m/s at its tips)."""

_SMOOTHSTEP_PEAK_RATE = 1.875  # max of S'(x) = 30 x^2 (1 - x)^2, at x = 1/2


# --------------------------------------------------------------------------------------------
# Quintic smoothstep S(x) = 10 x^3 - 15 x^4 + 6 x^5 on [0, 1]: S, S', S'' vanish as needed at 0, 1.
def _smooth(x: Array) -> Array:
    return x**3 * (10.0 - 15.0 * x + 6.0 * x * x)


def _smooth_d1(x: Array) -> Array:
    return 30.0 * x * x * (1.0 - x) ** 2


def _smooth_d2(x: Array) -> Array:
    return 60.0 * x * (1.0 - x) * (1.0 - 2.0 * x)


def _smooth_int(x: Array) -> Array:
    """integral_0^x S; equals 1/2 at x = 1."""
    return x**4 * (2.5 - 3.0 * x + x * x)


# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FormationState:
    """The formation reference at time(s) ``t``; leading shape ``S = np.shape(t)``.

    Attributes:
        t: (S) time [s].
        position: (S, 3) reference point ``r_f`` [m], inertial ENU.
        velocity: (S, 3) ``v_f`` [m/s], inertial.
        acceleration: (S, 3) ``a_f`` [m/s^2], inertial.
        rotation: (S, 3, 3) ``T_L^I``, local formation frame -> inertial.
        omega_local: (S, 3) angular rate [rad/s] in the local frame (Algorithm 1's ``omega_f``).
        omega: (S, 3) angular rate [rad/s] in the inertial frame.
        alpha: (S, 3) angular acceleration ``d omega / dt`` [rad/s^2], inertial.
        yaw: (S) formation yaw [rad], wrapped to [-pi, pi).
        yaw_rate: (S) [rad/s].
        yaw_accel: (S) [rad/s^2].
    """

    t: Array
    position: Array
    velocity: Array
    acceleration: Array
    rotation: Array
    omega_local: Array
    omega: Array
    alpha: Array
    yaw: Array
    yaw_rate: Array
    yaw_accel: Array


def _yaw_state(
    t: Array, p: Array, v: Array, a: Array, yaw: Array, rate: Array, accel: Array
) -> FormationState:
    omega = _about_z(rate)
    return FormationState(
        t=t,
        position=p,
        velocity=v,
        acceleration=a,
        rotation=rotation_from_yaw(yaw),
        omega_local=omega,
        omega=omega.copy(),
        alpha=_about_z(accel),
        yaw=wrap_angle(yaw),
        yaw_rate=rate,
        yaw_accel=accel,
    )


def _about_z(x: Array) -> Array:
    """Vectors ``(0, 0, x)``, shape ``x.shape + (3,)``."""
    out = np.zeros(np.shape(x) + (3,))
    out[..., 2] = x
    return out


def packed_reference(st: FormationState) -> Array:
    """A one-time reference as :func:`kernels.slot_references` takes it: (24,) position,
    velocity, acceleration, angular rate and acceleration, then the rotation row by row."""
    packed = np.concatenate(
        (st.position, st.velocity, st.acceleration, st.omega, st.alpha, st.rotation.ravel()),
        dtype=float,
    )
    if packed.shape != (24,):
        raise ValueError("a one-time reference has (3,) vectors and a (3, 3) rotation")
    return packed


def vehicle_references(
    ref_state: FormationState, slots_local: ArrayLike
) -> tuple[Array, Array, Array]:
    """Per-vehicle reference position, velocity and feed-forward acceleration.

    With ``p_i = T_L^I s_i`` (the slot offset in the inertial frame) and the inertial angular
    rate ``omega`` and acceleration ``alpha`` of the formation::

        r_i,d = r_f + p_i
        v_i,d = v_f + omega x p_i                      (= v_f + T_L^I (omega_f x s_i), Alg. 1)
        a_i,d = a_f + alpha x p_i + omega x (omega x p_i)   (tangential + centripetal terms)

    These are the exact derivatives of a point rigidly attached to the formation frame.

    Args:
        ref_state: formation reference at one time (fields ``(3,)``) or at times of shape ``S``.
        slots_local: (N, 3) slot positions [m] in the local formation frame, relative to ``r_f``.

    Returns:
        ``(r_d, v_d, a_d)``, each (N, 3) (or (S, N, 3)), inertial, m, m/s, m/s^2.
    """
    s = np.asarray(slots_local, dtype=float)
    if s.ndim != 2 or s.shape[1] != 3:
        raise ValueError(f"slots_local must be (N, 3), got {s.shape}")
    if ref_state.rotation.ndim == 2:  # one time (the guidance tick): compiled
        return slot_references(np.ascontiguousarray(s), packed_reference(ref_state))
    offs = np.einsum("...ij,nj->...ni", ref_state.rotation, s)
    w = ref_state.omega[..., None, :]
    al = ref_state.alpha[..., None, :]
    r_d = ref_state.position[..., None, :] + offs
    v_d = ref_state.velocity[..., None, :] + np.cross(w, offs)
    a_d = ref_state.acceleration[..., None, :] + np.cross(al, offs) + np.cross(w, np.cross(w, offs))
    return r_d, v_d, a_d


# --------------------------------------------------------------------------------------------
class YawProfile(Protocol):
    """Formation yaw as a function of time and the centre's velocity, acceleration, jerk.

    ``(t (S), v, a, j (S, 3)) -> (yaw, yaw_rate, yaw_accel)``, each (S), rad, rad/s, rad/s^2.
    """

    def __call__(self, t: Array, v: Array, a: Array, j: Array) -> tuple[Array, Array, Array]: ...


class FixedYaw:
    """Constant formation yaw [rad]."""

    def __init__(self, yaw_rad: float) -> None:
        self.yaw_rad = float(yaw_rad)

    def __call__(self, t: Array, v: Array, a: Array, j: Array) -> tuple[Array, Array, Array]:
        z = np.zeros(np.shape(t))
        return z + self.yaw_rad, z, z.copy()


class ScheduledYaw:
    """Yaw through knots ``(t_k, yaw_k)``: quintic smoothstep between consecutive knots.

    Before the first knot the yaw holds ``yaw_0``, after the last ``yaw_K``. At each knot time
    the yaw equals ``yaw_k`` and its rate and acceleration are zero; the peak rate between knots
    is ``1.875 |yaw_k+1 - yaw_k| / (t_k+1 - t_k)``, checked against ``max_yaw_rate`` [rad/s].
    Yaw values are taken literally (unwrapped).
    """

    def __init__(
        self,
        times_s: Sequence[float],
        yaws_rad: Sequence[float],
        max_yaw_rate: float = np.inf,
    ) -> None:
        t = np.asarray(times_s, dtype=float)
        y = np.asarray(yaws_rad, dtype=float)
        if t.ndim != 1 or t.shape != y.shape or t.size == 0:
            raise ConfigError("yaw schedule: need matching non-empty lists of times and yaws")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(y))):
            raise ConfigError("yaw schedule: times and yaws must be finite")
        if np.any(np.diff(t) <= 0.0):
            raise ConfigError("yaw schedule: times must be strictly increasing")
        if t.size > 1:
            peak = _SMOOTHSTEP_PEAK_RATE * np.abs(np.diff(y)) / np.diff(t)
            k = int(np.argmax(peak))
            if peak[k] > max_yaw_rate * (1.0 + 1e-12):
                raise ConfigError(
                    f"yaw schedule: step {k} ({y[k]:.3f} -> {y[k + 1]:.3f} rad in "
                    f"{t[k + 1] - t[k]:.3f} s) peaks at {peak[k]:.3f} rad/s, above the "
                    f"max_yaw_rate_radps {max_yaw_rate:.3f}"
                )
        self.times_s = t
        self.yaws_rad = y

    def __call__(self, t: Array, v: Array, a: Array, j: Array) -> tuple[Array, Array, Array]:
        tk, yk = self.times_s, self.yaws_rad
        t = np.asarray(t, dtype=float)
        if tk.size == 1:
            z = np.zeros(t.shape)
            return z + yk[0], z, z.copy()
        i = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, tk.size - 2)
        dt = tk[i + 1] - tk[i]
        x = np.clip((t - tk[i]) / dt, 0.0, 1.0)
        d = yk[i + 1] - yk[i]
        return yk[i] + d * _smooth(x), d * _smooth_d1(x) / dt, d * _smooth_d2(x) / dt**2


class HeadingYaw:
    """Yaw along the horizontal velocity: ``psi = atan2(v_y, v_x)`` with exact derivatives.

    ``psi_dot = (v_x a_y - v_y a_x) / |v_xy|^2`` and ``psi_ddot`` from the jerk. Undefined where
    the horizontal velocity vanishes; below ``min_speed`` [m/s] it returns ``fallback_yaw`` with
    zero rate (only use it for trajectories whose horizontal speed stays above ``min_speed``).
    """

    def __init__(self, fallback_yaw: float = 0.0, min_speed: float = 1e-6) -> None:
        self.fallback_yaw = float(fallback_yaw)
        self.min_speed = float(min_speed)

    def __call__(self, t: Array, v: Array, a: Array, j: Array) -> tuple[Array, Array, Array]:
        vx, vy, ax, ay, jx, jy = v[..., 0], v[..., 1], a[..., 0], a[..., 1], j[..., 0], j[..., 1]
        d = vx * vx + vy * vy
        ok = d > self.min_speed**2
        ds = np.where(ok, d, 1.0)
        n = vx * ay - vy * ax
        n_dot = vx * jy - vy * jx
        d_dot = 2.0 * (vx * ax + vy * ay)
        yaw = np.where(ok, np.arctan2(vy, vx), self.fallback_yaw)
        rate = np.where(ok, n / ds, 0.0)
        accel = np.where(ok, (n_dot * ds - n * d_dot) / ds**2, 0.0)
        return yaw, rate, accel


def _soft_saturate(x: float, limit: float) -> float:
    """Identity for ``|x| <= 0.8 limit``, then a tanh knee approaching ``+-limit`` (C2)."""
    knee = 0.8 * limit
    ax = abs(x)
    if ax <= knee:
        return x
    return math.copysign(knee + (limit - knee) * math.tanh((ax - knee) / (limit - knee)), x)


class RateLimitedHeadingYaw:
    """Smoothly rate-limited velocity heading of a *periodic* translation (figure-eight).

    The yaw follows the heading ``psi_v`` of the horizontal velocity through the tracker
    ``psi_dot = sat(psi_v_dot + k (psi_v - psi))`` (``k`` = ``gain`` [1/s]; ``sat`` is the
    identity below 0.8 ``max_yaw_rate`` and a smooth knee up to ``max_yaw_rate``), integrated
    (RK4, ``samples`` steps per period) until its periodic steady state, then stored as a
    periodic cubic spline: yaw, rate and acceleration are the spline and its exact derivatives,
    so ``omega`` is consistent with ``d T_L^I / dt``; ``|yaw_rate| <= max_yaw_rate`` up to the
    spline's interpolation error. Where the heading turns slower than 0.8 ``max_yaw_rate`` the
    yaw converges to the heading itself.
    """

    def __init__(
        self,
        translation: Callable[[Array], tuple[Array, Array, Array, Array]],
        t0: float,
        period: float,
        max_yaw_rate: float,
        gain: float = 1.0,
        samples: int = 2000,
        max_periods: int = 50,
    ) -> None:
        h = period / samples
        t_half = t0 + 0.5 * h * np.arange(2 * samples + 1)
        _, v, a, j = translation(t_half)
        head, head_rate, _ = HeadingYaw()(t_half, v, a, j)
        head = np.unwrap(head)
        head_l, rate_l = head.tolist(), head_rate.tolist()
        net_turn = head_l[-1] - head_l[0]  # a multiple of 2 pi

        def f(i: int, psi: float) -> float:
            return _soft_saturate(rate_l[i] + gain * (head_l[i] - psi), max_yaw_rate)

        psi = head_l[0]
        mismatch = np.inf
        for _ in range(max_periods):
            start, ys = psi, [psi]
            for k in range(samples):
                i = 2 * k
                k1 = f(i, psi)
                k2 = f(i + 1, psi + 0.5 * h * k1)
                k3 = f(i + 1, psi + 0.5 * h * k2)
                k4 = f(i + 2, psi + h * k3)
                psi += h * (k1 + 2.0 * k2 + 2.0 * k3 + k4) / 6.0
                ys.append(psi)
            # Periodic steady state: psi(t0 + P) = psi(t0) + net turn of the heading.
            mismatch = psi - start - net_turn
            psi -= net_turn  # the next period starts again at t0 (same heading samples)
            if abs(mismatch) < 1e-11:
                break
        if abs(mismatch) > 1e-6:
            raise ConfigError(
                f"rate-limited heading yaw did not settle to a periodic yaw in {max_periods} "
                f"periods (mismatch {mismatch:.2e} rad): raise max_yaw_rate or use a fixed yaw"
            )
        y = np.asarray(ys) - np.linspace(0.0, net_turn, samples + 1)
        y[-1] = y[0]
        self._spline = CubicSpline(t0 + h * np.arange(samples + 1), y, bc_type="periodic")
        self._d1 = self._spline.derivative(1)
        self._d2 = self._spline.derivative(2)
        self.t0, self.period, self.net_turn = float(t0), float(period), float(net_turn)
        self.max_yaw_rate = float(max_yaw_rate)

    def __call__(self, t: Array, v: Array, a: Array, j: Array) -> tuple[Array, Array, Array]:
        tau = np.asarray(t, dtype=float) - self.t0
        tm = self.t0 + np.mod(tau, self.period)
        drift = self.net_turn / self.period
        return (
            self._spline(tm) + drift * tau,
            self._d1(tm) + drift,
            self._d2(tm),
        )


# --------------------------------------------------------------------------------------------
class Trajectory:
    """Base class: a formation-centre translation plus a yaw profile.

    Subclasses implement :meth:`translation`. Call :meth:`evaluate` (or the object itself) with a
    scalar time or an array of times.
    """

    kind: str = "base"

    def __init__(self, yaw_profile: YawProfile) -> None:
        self.yaw_profile = yaw_profile

    @property
    def t_end(self) -> float:
        """Time [s] after which the reference is stationary (``inf`` if never)."""
        return np.inf

    def translation(self, t: Array) -> tuple[Array, Array, Array, Array]:
        """``(position, velocity, acceleration, jerk)`` of the centre, each (S, 3), inertial."""
        raise NotImplementedError

    def evaluate(self, t: ArrayLike) -> FormationState:
        """The formation reference at time(s) ``t`` [s] (any shape S)."""
        t = np.asarray(t, dtype=float)
        p, v, a, j = self.translation(t)
        yaw, rate, accel = self.yaw_profile(t, v, a, j)
        return _yaw_state(t, p, v, a, yaw, rate, accel)

    __call__ = evaluate


def _const(vec: Array, t: Array) -> Array:
    out = np.empty(t.shape + (3,))
    out[...] = vec
    return out


class HoverTrajectory(Trajectory):
    """A fixed reference point ``position`` [m]."""

    kind = "hover"

    def __init__(self, position: ArrayLike, yaw_profile: YawProfile) -> None:
        super().__init__(yaw_profile)
        self.position = np.asarray(position, dtype=float)

    def translation(self, t: Array) -> tuple[Array, Array, Array, Array]:
        z = _const(np.zeros(3), t)
        return _const(self.position, t), z, z.copy(), z.copy()


class LineTrajectory(Trajectory):
    """Constant velocity: ``r_f = start + velocity (t - t0)`` for all t."""

    kind = "line"

    def __init__(
        self,
        start: ArrayLike,
        velocity: ArrayLike,
        yaw_profile: YawProfile,
        t0: float = 0.0,
    ) -> None:
        super().__init__(yaw_profile)
        self.start = np.asarray(start, dtype=float)
        self.velocity = np.asarray(velocity, dtype=float)
        self.t0 = float(t0)

    def translation(self, t: Array) -> tuple[Array, Array, Array, Array]:
        z = _const(np.zeros(3), t)
        p = self.start + (t - self.t0)[..., None] * self.velocity
        return p, _const(self.velocity, t), z, z.copy()


class FigureEightTrajectory(Trajectory):
    """Lemniscate of Gerono (scaled): local ``x = a sin(phi)``, ``y = b sin(2 phi)``.

    ``phi = 2 pi (t - t0) / period + phase``; the curve is rotated by ``axis_yaw`` about +z and
    centred on ``centre`` (whose z is the altitude). It crosses the centre at ``phi = 0`` and
    ``phi = pi``, reaches ``x = +-a`` at ``phi = pi/2, 3 pi/2``, and ``|y| <= b``. It is periodic
    with ``period``; the horizontal speed never vanishes (for ``a, b > 0``).
    """

    kind = "figure_eight"

    def __init__(
        self,
        centre: ArrayLike,
        half_length: float,
        half_width: float,
        period: float,
        yaw_profile: YawProfile,
        axis_yaw: float = 0.0,
        phase: float = 0.0,
        t0: float = 0.0,
    ) -> None:
        super().__init__(yaw_profile)
        self.centre = np.asarray(centre, dtype=float)
        self.a = float(half_length)
        self.b = float(half_width)
        self.period = float(period)
        self.axis_yaw = float(axis_yaw)
        self.phase = float(phase)
        self.t0 = float(t0)
        self._rot = rotation_from_yaw(self.axis_yaw)

    def max_heading_rate(self, samples: int = 4096) -> float:
        """Largest ``|d heading / dt|`` [rad/s] over one period (sampled)."""
        t = self.t0 + np.linspace(0.0, self.period, samples, endpoint=False)
        _, v, a, j = self.translation(t)
        return float(np.max(np.abs(HeadingYaw()(t, v, a, j)[1])))

    def translation(self, t: Array) -> tuple[Array, Array, Array, Array]:
        w = 2.0 * np.pi / self.period
        ph = w * (t - self.t0) + self.phase
        s1, c1, s2, c2 = np.sin(ph), np.cos(ph), np.sin(2 * ph), np.cos(2 * ph)
        z = np.zeros_like(ph)
        a, b = self.a, self.b
        local = [
            np.stack([a * s1, b * s2, z], -1),
            np.stack([a * w * c1, 2 * b * w * c2, z], -1),
            np.stack([-a * w**2 * s1, -4 * b * w**2 * s2, z], -1),
            np.stack([-a * w**3 * c1, -8 * b * w**3 * c2, z], -1),
        ]
        p, v, acc, jerk = (x @ self._rot.T for x in local)
        return p + self.centre, v, acc, jerk


def _leg_headings(units: Array, yaw_rad: float) -> Array:
    """Each leg's heading (rad, unwrapped to the shortest turns): its horizontal direction; a
    vertical leg keeps the previous heading, an initial vertical one takes the first horizontal
    heading found later (``yaw_rad`` if none)."""
    headings = np.empty(len(units))
    prev = yaw_rad
    for k, u in enumerate(units):
        if np.hypot(u[0], u[1]) > 1e-9:
            h = float(np.arctan2(u[1], u[0]))
            prev = h if k == 0 else prev + float(wrap_angle(h - prev))
        headings[k] = prev
    first_h = next((k for k, u in enumerate(units) if np.hypot(u[0], u[1]) > 1e-9), None)
    if first_h is not None:
        headings[:first_h] = headings[first_h]
    return headings


def _leg_speeds(
    lengths: Array, cruise_speed: float, max_accel: float
) -> tuple[Array, Array, Array]:
    """Each leg's peak speed (the cruise speed, or less on a leg too short to reach it), its
    smoothstep acceleration time and its cruise time."""
    vp = np.full(len(lengths), cruise_speed)
    short = lengths < _SMOOTHSTEP_PEAK_RATE * vp**2 / max_accel
    vp[short] = np.sqrt(lengths[short] * max_accel / _SMOOTHSTEP_PEAK_RATE)
    tau_a = _SMOOTHSTEP_PEAK_RATE * vp / max_accel
    t_cruise = np.maximum(lengths - vp * tau_a, 0.0) / vp
    return vp, tau_a, t_cruise


def _leg_times(
    durations: Array, headings: Array, t0: float, hold_s: float, max_yaw_rate: float | None
) -> tuple[Array, Array, list[float], list[float]]:
    """Departure and arrival times of the legs, and the yaw knots of the turns between them
    (``max_yaw_rate`` None: no heading yaw, no turn time): ``starts, arrivals, knots_t,
    knots_y``. A waypoint is held for ``max(hold_s, turn time)``."""
    starts = np.empty(len(durations))
    arrivals = np.empty(len(durations) + 1)
    knots_t: list[float] = []
    knots_y: list[float] = []
    t = t0
    arrivals[0] = t
    for k in range(len(durations)):
        if k > 0:
            turn = headings[k] - headings[k - 1]
            turn_time = (
                _SMOOTHSTEP_PEAK_RATE * abs(turn) / max_yaw_rate if max_yaw_rate is not None else 0
            )
            if max_yaw_rate is not None and turn_time > 0.0:
                knots_t += [t, t + turn_time]
                knots_y += [headings[k - 1], headings[k]]
            t += max(hold_s, turn_time)
        starts[k] = t
        t += durations[k]
        arrivals[k + 1] = t
    return starts, arrivals, knots_t, knots_y


class WaypointTrajectory(Trajectory):
    """Straight legs between waypoints, stopping at each (see module docstring).

    Each leg of length ``L`` is a rest-to-rest move: speed ramps up over ``tau_a`` with
    ``v(tau) = v_p S(tau / tau_a)`` (quintic smoothstep; ``tau_a = 1.875 v_p / max_accel`` so the
    peak acceleration is ``max_accel``), cruises at ``v_p``, then ramps down symmetrically;
    ``v_p = cruise_speed`` unless the leg is too short, then ``v_p = sqrt(L max_accel / 1.875)``.
    At waypoint k (not the first or last) the reference holds for
    ``max(hold_s, turn time)`` where the turn time is what the heading yaw needs at
    ``max_yaw_rate``. Before ``t0`` it holds at the first waypoint, after :attr:`t_end` at the last.

    Attributes:
        waypoint_times: (K,) time [s] of arrival at each waypoint (``t0`` for the first).
        leg_start_times: (K-1,) departure time [s] from each waypoint.
        leg_headings: (K-1,) heading [rad] of each leg (unwrapped, shortest turns).
    """

    kind = "waypoints"

    def __init__(
        self,
        waypoints: ArrayLike,
        cruise_speed: float,
        max_accel: float = 1.0,
        hold_s: float = 0.0,
        t0: float = 0.0,
        yaw_mode: str = "heading",
        yaw_rad: float = 0.0,
        yaw_schedule: Sequence[Sequence[float]] | None = None,
        max_yaw_rate: float = DEFAULT_MAX_YAW_RATE_RADPS,
    ) -> None:
        wp = np.asarray(waypoints, dtype=float)
        if wp.ndim != 2 or wp.shape[1] != 3 or wp.shape[0] < 2 or not np.all(np.isfinite(wp)):
            raise ConfigError("waypoints: need a list of >= 2 finite [x, y, z] points")
        d = np.diff(wp, axis=0)
        lengths = np.linalg.norm(d, axis=1)
        if np.any(lengths <= 1e-9):
            raise ConfigError("waypoints: consecutive waypoints must differ (use hold_s to wait)")
        for name, val in (("cruise_speed", cruise_speed), ("max_accel", max_accel)):
            if not (np.isfinite(val) and val > 0):
                raise ConfigError(f"waypoints: {name} must be finite and > 0, got {val}")
        if not (np.isfinite(hold_s) and hold_s >= 0):
            raise ConfigError(f"waypoints: hold_s must be >= 0, got {hold_s}")
        units = d / lengths[:, None]

        headings = _leg_headings(units, float(yaw_rad))
        vp, tau_a, t_cruise = _leg_speeds(lengths, float(cruise_speed), float(max_accel))
        durations = 2.0 * tau_a + t_cruise
        heading_mode = yaw_mode == "heading"
        starts, arrivals, knots_t, knots_y = _leg_times(
            durations, headings, float(t0), hold_s, max_yaw_rate if heading_mode else None
        )

        self.waypoints = wp
        self.lengths = lengths
        self.units = units
        self.peak_speeds = vp
        self.tau_a = tau_a
        self.t_cruise = t_cruise
        self.durations = durations
        self.leg_start_times = starts
        self.waypoint_times = arrivals
        self.leg_headings = headings
        self.t0 = float(t0)

        if heading_mode:
            if not knots_t:
                profile: FixedYaw | ScheduledYaw = FixedYaw(headings[0])
            else:
                profile = ScheduledYaw([float(t0)] + knots_t, [headings[0]] + knots_y, max_yaw_rate)
        else:
            profile = _yaw_profile_fixed_or_schedule(yaw_mode, yaw_rad, yaw_schedule, max_yaw_rate)
        super().__init__(profile)

    @property
    def t_end(self) -> float:
        return float(self.waypoint_times[-1])

    def translation(self, t: Array) -> tuple[Array, Array, Array, Array]:
        k = np.clip(np.searchsorted(self.leg_start_times, t, side="right") - 1, 0, None)
        tau = np.clip(t - self.leg_start_times[k], 0.0, self.durations[k])
        vp, ta, tc, L = self.peak_speeds[k], self.tau_a[k], self.t_cruise[k], self.lengths[k]
        up = tau < ta
        cruise = ~up & (tau <= ta + tc)
        x_up = np.clip(tau / ta, 0.0, 1.0)
        x_dn = np.clip((self.durations[k] - tau) / ta, 0.0, 1.0)
        d_a = 0.5 * vp * ta
        s = np.where(
            up,
            vp * ta * _smooth_int(x_up),
            np.where(cruise, d_a + vp * (tau - ta), L - vp * ta * _smooth_int(x_dn)),
        )
        sd = np.where(up, vp * _smooth(x_up), np.where(cruise, vp, vp * _smooth(x_dn)))
        sdd = np.where(
            up, vp * _smooth_d1(x_up) / ta, np.where(cruise, 0.0, -vp * _smooth_d1(x_dn) / ta)
        )
        sddd = np.where(
            up, vp * _smooth_d2(x_up) / ta**2, np.where(cruise, 0.0, vp * _smooth_d2(x_dn) / ta**2)
        )
        u = self.units[k]
        p = self.waypoints[k] + s[..., None] * u
        return p, sd[..., None] * u, sdd[..., None] * u, sddd[..., None] * u


# --------------------------------------------------------------------------------------------
# Config factory.
_COMMON_KEYS = {"kind", "t0_s", "yaw_mode", "yaw_rad", "yaw_schedule", "max_yaw_rate_radps"}
_KIND_KEYS = {
    "hover": {"position_m"},
    "line": {"start_m", "velocity_mps"},
    "waypoints": {"waypoints_m", "cruise_speed_mps", "max_accel_mps2", "hold_s"},
    "figure_eight": {
        "centre_m",
        "altitude_m",
        "half_length_m",
        "half_width_m",
        "period_s",
        "axis_yaw_rad",
        "phase_rad",
    },
}


def _num(
    d: Mapping[str, Any], key: str, default: float | None = None, positive: bool = False
) -> float:
    if key not in d:
        if default is None:
            raise ConfigError(f"trajectory: missing key '{key}'")
        return float(default)
    try:
        v = float(d[key])
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"trajectory: '{key}' must be a number, got {d[key]!r}") from exc
    if not np.isfinite(v) or (positive and v <= 0.0):
        raise ConfigError(f"trajectory: '{key}' must be finite{' and > 0' if positive else ''}")
    return v


def _vec(d: Mapping[str, Any], key: str, n: int = 3) -> Array:
    if key not in d:
        raise ConfigError(f"trajectory: missing key '{key}'")
    try:
        v = np.asarray(d[key], dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"trajectory: '{key}' must be {n} numbers, got {d[key]!r}") from exc
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ConfigError(f"trajectory: '{key}' must be {n} finite numbers, got {d[key]!r}")
    return v


def _yaw_profile_fixed_or_schedule(
    mode: str, yaw_rad: float, schedule: Any, max_yaw_rate: float
) -> FixedYaw | ScheduledYaw:
    if mode == "fixed":
        return FixedYaw(yaw_rad)
    if mode == "schedule":
        if schedule is None:
            raise ConfigError("trajectory: yaw_mode 'schedule' needs 'yaw_schedule'")
        try:
            arr = np.asarray(schedule, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ConfigError("trajectory: yaw_schedule must be [[t_s, yaw_rad], ...]") from exc
        if arr.ndim != 2 or arr.shape[1] != 2:
            raise ConfigError("trajectory: yaw_schedule must be [[t_s, yaw_rad], ...]")
        return ScheduledYaw(arr[:, 0], arr[:, 1], max_yaw_rate)
    raise ConfigError(f"trajectory: unknown yaw_mode '{mode}' (heading, fixed, schedule)")


def trajectory_from_dict(d: Mapping[str, Any]) -> Trajectory:
    """Build a trajectory from plain config data (e.g. a YAML mapping).

    Common keys: ``kind`` (hover | line | waypoints | figure_eight), ``t0_s`` (default 0),
    ``yaw_mode`` (heading | fixed | schedule; default: schedule if ``yaw_schedule`` is given,
    else fixed if ``yaw_rad`` is given or the kind is hover, else heading), ``yaw_rad``
    (default 0), ``yaw_schedule`` (``[[t_s, yaw_rad], ...]``, absolute times, not relative to
    ``t0_s``), ``max_yaw_rate_radps`` (default 0.5). Per kind:

    - hover: ``position_m``.
    - line: ``start_m``, ``velocity_mps`` (position ``start_m`` at ``t0_s``).
    - waypoints: ``waypoints_m`` (list of [x, y, z]), ``cruise_speed_mps``, ``max_accel_mps2``
      (default 1.0), ``hold_s`` (default 0).
    - figure_eight: ``centre_m`` ([x, y, z], or [x, y] with ``altitude_m``), ``half_length_m``,
      ``half_width_m`` (default half_length_m / 2: Gerono's curve), ``period_s``,
      ``axis_yaw_rad`` (default 0), ``phase_rad`` (default 0).

    Unknown keys raise :class:`~companion.config.ConfigError` (typos do not pass silently).
    """
    if not isinstance(d, Mapping):
        raise ConfigError("trajectory: must be a mapping")
    kind = d.get("kind")
    if kind not in _KIND_KEYS:
        raise ConfigError(f"trajectory: unknown kind {kind!r} (one of {sorted(_KIND_KEYS)})")
    unknown = set(d) - _COMMON_KEYS - _KIND_KEYS[kind]
    if unknown:
        raise ConfigError(f"trajectory ({kind}): unknown keys {sorted(unknown)}")

    t0 = _num(d, "t0_s", 0.0)
    yaw_rad = _num(d, "yaw_rad", 0.0)
    max_rate = _num(d, "max_yaw_rate_radps", DEFAULT_MAX_YAW_RATE_RADPS, positive=True)
    schedule = d.get("yaw_schedule")
    mode = _yaw_mode(d, kind, schedule)
    yaw = (mode, yaw_rad, schedule, max_rate)
    if kind == "hover":
        if mode == "heading":
            raise ConfigError("trajectory (hover): no velocity heading; use fixed or schedule")
        return HoverTrajectory(_vec(d, "position_m"), _yaw_profile_fixed_or_schedule(*yaw))
    if kind == "line":
        return _line_from_dict(d, t0, yaw)
    if kind == "waypoints":
        return _waypoints_from_dict(d, t0, yaw)
    return _figure_eight_from_dict(d, t0, yaw)


def _yaw_mode(d: Mapping[str, Any], kind: str, schedule: Any) -> str:
    """The trajectory's ``yaw_mode``: given, or schedule / fixed / heading by default."""
    if "yaw_mode" in d:
        mode = str(d["yaw_mode"])
    elif schedule is not None:
        mode = "schedule"
    elif "yaw_rad" in d or kind == "hover":
        mode = "fixed"
    else:
        mode = "heading"
    if schedule is not None and mode != "schedule":
        raise ConfigError(f"trajectory: 'yaw_schedule' given but yaw_mode is '{mode}'")
    if mode not in ("heading", "fixed", "schedule"):
        raise ConfigError(f"trajectory: unknown yaw_mode '{mode}' (heading, fixed, schedule)")
    return mode


def _line_from_dict(d: Mapping[str, Any], t0: float, yaw: tuple) -> LineTrajectory:
    vel = _vec(d, "velocity_mps")
    if yaw[0] == "heading":
        if np.hypot(vel[0], vel[1]) <= 1e-9:
            raise ConfigError("trajectory (line): vertical velocity has no heading")
        line_yaw: FixedYaw | ScheduledYaw = FixedYaw(np.arctan2(vel[1], vel[0]))
    else:
        line_yaw = _yaw_profile_fixed_or_schedule(*yaw)
    return LineTrajectory(_vec(d, "start_m"), vel, line_yaw, t0)


def _waypoints_from_dict(d: Mapping[str, Any], t0: float, yaw: tuple) -> WaypointTrajectory:
    if "waypoints_m" not in d:
        raise ConfigError("trajectory: missing key 'waypoints_m'")
    try:
        wp = np.asarray(d["waypoints_m"], dtype=float)
    except (TypeError, ValueError) as exc:
        raise ConfigError("trajectory: waypoints_m must be a list of [x, y, z]") from exc
    mode, yaw_rad, schedule, max_rate = yaw
    return WaypointTrajectory(
        wp,
        cruise_speed=_num(d, "cruise_speed_mps", positive=True),
        max_accel=_num(d, "max_accel_mps2", 1.0, positive=True),
        hold_s=_num(d, "hold_s", 0.0),
        t0=t0,
        yaw_mode=mode,
        yaw_rad=yaw_rad,
        yaw_schedule=schedule,
        max_yaw_rate=max_rate,
    )


def _figure_eight_from_dict(d: Mapping[str, Any], t0: float, yaw: tuple) -> FigureEightTrajectory:
    if "centre_m" in d and np.size(d["centre_m"]) == 2:
        centre = np.append(_vec(d, "centre_m", 2), _num(d, "altitude_m"))
    else:
        if "altitude_m" in d:
            raise ConfigError("trajectory (figure_eight): give altitude_m only with a 2-D centre_m")
        centre = _vec(d, "centre_m")
    a = _num(d, "half_length_m", positive=True)
    b = _num(d, "half_width_m", a / 2.0, positive=True)
    period = _num(d, "period_s", positive=True)
    mode, yaw_rad, _, max_rate = yaw
    profile: YawProfile
    if mode == "heading":
        profile = HeadingYaw(fallback_yaw=yaw_rad)
    else:
        profile = _yaw_profile_fixed_or_schedule(*yaw)
    traj = FigureEightTrajectory(
        centre,
        a,
        b,
        period,
        profile,
        axis_yaw=_num(d, "axis_yaw_rad", 0.0),
        phase=_num(d, "phase_rad", 0.0),
        t0=t0,
    )
    if mode == "heading" and traj.max_heading_rate() > max_rate:
        traj.yaw_profile = RateLimitedHeadingYaw(traj.translation, t0, period, max_rate)
    return traj

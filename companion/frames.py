"""The one place that converts between flowswarm's frames and MAVLink's.

Inside flowswarm (guidance, simulator, recordings) everything is

- inertial **ENU**: x east, y north, z up (m, m/s, m/s^2), the ground is ``z = 0``;
- body **FLU**: x forward, y left, z up; body rates ``(p, q, r)`` about FLU axes (rad/s);
- quaternions scalar first ``(w, x, y, z)`` rotating body vectors into the inertial frame
  (``q_enu_flu``), yaw measured from east, counter-clockwise (rad).

MAVLink (PX4, ArduPilot, MAVSDK, QGroundControl) uses

- local **NED**: x north, y east, z down; body **FRD**: x forward, y right, z down;
- ``q_ned_frd`` (scalar first, body FRD -> NED), yaw (heading) from north, clockwise;
- geodetic positions: latitude/longitude in degrees (``*_e7``: int degE7 as in
  GLOBAL_POSITION_INT), altitude AMSL in metres (``*_mm``: int millimetres).

Both axis changes are proper rotations that are their own inverses:

- ``M = R_ENU->NED = [[0,1,0],[1,0,0],[0,0,-1]]`` (rotation by pi about ``(1,1,0)/sqrt 2``),
  quaternion ``q_M = (0, 1/sqrt 2, 1/sqrt 2, 0)``;
- ``F = R_FRD->FLU = diag(1,-1,-1)`` (rotation by pi about body x), ``q_F = (0, 1, 0, 0)``.

So ``R_ned_frd = M R_enu_flu F`` and ``q_ned_frd = q_M (x) q_enu_flu (x) q_F``, which expands to
``(w+z, x+y, x-y, w-z) / sqrt 2`` (:func:`quat_enu_flu_to_ned_frd`; the same map converts back).
With ZYX (yaw-pitch-roll) Euler angles, ``M Rz(psi) Ry(theta) Rx(phi) F =
Rz(pi/2 - psi) Ry(-theta) Rx(phi)``: roll is unchanged, pitch changes sign, yaw becomes
``pi/2 - psi`` (FLU pitch > 0 is nose down, FRD pitch > 0 nose up).

Geodetic <-> local: PX4's ``map_projection`` (``lib/geo``): an azimuthal equidistant projection
on a sphere of radius :data:`EARTH_RADIUS_M` about a reference latitude/longitude; altitude is
the reference altitude plus the local height (flat earth vertically, as PX4's local frame).

Every function broadcasts over leading axes (vectors ``(..., 3)``, quaternions ``(..., 4)``,
angles ``(...)``), returns new float64 arrays and never mutates its input.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.guidance.rotations import wrap_angle

Array = NDArray[np.float64]

__all__ = [
    "EARTH_RADIUS_M",
    "MapProjection",
    "accel_enu_to_ned",
    "accel_ned_to_enu",
    "deg_e7",
    "enu_to_ned",
    "euler_enu_flu_to_ned_frd",
    "euler_from_quat_ned_frd",
    "flu_to_frd",
    "frd_to_flu",
    "from_deg_e7",
    "ned_to_enu",
    "quat_enu_flu_to_ned_frd",
    "quat_from_euler_ned_frd",
    "quat_ned_frd_to_enu_flu",
    "scalar_euler_from_quat",
    "scalar_map_reproject",
    "scalar_quat_enu_flu_to_ned_frd",
    "rates_flu_to_frd",
    "rates_frd_to_flu",
    "vel_enu_to_ned",
    "vel_ned_to_enu",
    "wrap_pi",
    "yaw_enu_to_ned",
    "yaw_ned_to_enu",
    "yaw_rate_enu_to_ned",
    "yaw_rate_ned_to_enu",
]

#: Sphere radius of PX4's map projection (``CONSTANTS_RADIUS_OF_EARTH``), m.
EARTH_RADIUS_M = 6_371_000.0

_S = 1.0 / math.sqrt(2.0)
#: Rotation matrix ENU -> NED (``v_ned = M v_enu``); also NED -> ENU.
M_ENU_NED = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
#: Rotation matrix FRD -> FLU (``v_flu = F v_frd``); also FLU -> FRD.
F_FRD_FLU = np.diag([1.0, -1.0, -1.0])
#: Quaternions of the two axis changes (scalar first).
Q_ENU_TO_NED = np.array([0.0, _S, _S, 0.0])
Q_FLU_TO_FRD = np.array([0.0, 1.0, 0.0, 0.0])

_NED_SIGN = np.array([1.0, 1.0, -1.0])
_FRD_SIGN = np.array([1.0, -1.0, -1.0])


def _f(a: ArrayLike) -> Array:
    return np.asarray(a, dtype=float)


#: Wrap angles (rad) to ``[-pi, pi)`` (one implementation, in the rotations module).
wrap_pi = wrap_angle


# ==========================================================================================
# vectors
# ==========================================================================================
def enu_to_ned(v: ArrayLike) -> Array:
    """ENU vector(s) -> NED: ``(x_n, y_n, z_n) = (y_e, x_e, -z_e)``. Positions, velocities and
    accelerations alike (a position keeps its origin)."""
    v = _f(v)
    return v[..., [1, 0, 2]] * _NED_SIGN


def ned_to_enu(v: ArrayLike) -> Array:
    """NED vector(s) -> ENU (the same swap, it is its own inverse)."""
    return enu_to_ned(v)


vel_enu_to_ned = enu_to_ned
vel_ned_to_enu = ned_to_enu
accel_enu_to_ned = enu_to_ned
accel_ned_to_enu = ned_to_enu


def flu_to_frd(v: ArrayLike) -> Array:
    """Body FLU vector(s) -> FRD: ``(x, -y, -z)``."""
    return _f(v) * _FRD_SIGN


def frd_to_flu(v: ArrayLike) -> Array:
    """Body FRD vector(s) -> FLU (its own inverse)."""
    return flu_to_frd(v)


def rates_flu_to_frd(omega_flu: ArrayLike) -> Array:
    """Body rates ``(p, q, r)`` about FLU axes -> about FRD axes: ``(p, -q, -r)`` (rad/s)."""
    return flu_to_frd(omega_flu)


def rates_frd_to_flu(omega_frd: ArrayLike) -> Array:
    """Body rates about FRD axes -> FLU axes (rad/s)."""
    return flu_to_frd(omega_frd)


# ==========================================================================================
# yaw
# ==========================================================================================
def yaw_enu_to_ned(yaw_enu: ArrayLike) -> Array:
    """ENU yaw (from east, counter-clockwise) -> NED heading (from north, clockwise), both rad,
    wrapped to ``[-pi, pi)``: ``psi_ned = pi/2 - psi_enu``."""
    return wrap_pi(0.5 * np.pi - _f(yaw_enu))


def yaw_ned_to_enu(yaw_ned: ArrayLike) -> Array:
    """NED heading -> ENU yaw (rad, wrapped); the same formula."""
    return wrap_pi(0.5 * np.pi - _f(yaw_ned))


def yaw_rate_enu_to_ned(rate_enu: ArrayLike) -> Array:
    """Rate of the ENU yaw (about +z up) -> rate of the NED heading (about +z down), rad/s."""
    return -_f(rate_enu)


def yaw_rate_ned_to_enu(rate_ned: ArrayLike) -> Array:
    """Rate of the NED heading -> rate of the ENU yaw, rad/s."""
    return -_f(rate_ned)


# ==========================================================================================
# quaternions and Euler angles
# ==========================================================================================
def quat_enu_flu_to_ned_frd(q_enu_flu: ArrayLike) -> Array:
    """Attitude ``q_enu_flu`` (FLU body -> ENU) -> ``q_ned_frd`` (FRD body -> NED).

    ``q_ned_frd = q_M (x) q (x) q_F = (w+z, x+y, x-y, w-z) / sqrt 2``; the sign is chosen so
    that ``w >= 0`` (``q`` and ``-q`` are the same rotation)."""
    q = _f(q_enu_flu)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    out = np.stack([w + z, x + y, x - y, w - z], axis=-1) * _S
    return np.where(out[..., :1] < 0.0, -out, out)


def quat_ned_frd_to_enu_flu(q_ned_frd: ArrayLike) -> Array:
    """``q_ned_frd`` -> ``q_enu_flu`` (the same map: both axis changes are involutions)."""
    return quat_enu_flu_to_ned_frd(q_ned_frd)


def euler_from_quat_ned_frd(q_ned_frd: ArrayLike) -> Array:
    """``(roll, pitch, yaw)`` (rad, ZYX / 3-2-1, aerospace) of ``q_ned_frd``, as MAVLink's
    ATTITUDE carries them (PX4 ``matrix::Eulerf``). Pitch is in ``[-pi/2, pi/2]``."""
    q = _f(q_ned_frd)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    roll = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2.0 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def quat_from_euler_ned_frd(roll: ArrayLike, pitch: ArrayLike, yaw: ArrayLike) -> Array:
    """``q_ned_frd`` of ZYX Euler angles (rad): ``R = Rz(yaw) Ry(pitch) Rx(roll)``, ``w >= 0``."""
    r, p, y = _f(roll) * 0.5, _f(pitch) * 0.5, _f(yaw) * 0.5
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return np.where(q[..., :1] < 0.0, -q, q)


def euler_enu_flu_to_ned_frd(rpy_enu_flu: ArrayLike) -> Array:
    """ZYX Euler angles of the ENU/FLU attitude -> those of the NED/FRD attitude:
    ``(phi, theta, psi) -> (phi, -theta, pi/2 - psi)`` (rad, yaw wrapped)."""
    e = _f(rpy_enu_flu)
    return np.stack([e[..., 0], -e[..., 1], yaw_enu_to_ned(e[..., 2])], axis=-1)


# ==========================================================================================
# geodetic <-> local tangent plane (PX4 map_projection)
# ==========================================================================================
def deg_e7(deg: ArrayLike) -> NDArray[np.int64]:
    """Degrees -> int degE7 (rounded), as GLOBAL_POSITION_INT / GPS_RAW_INT carry them."""
    return np.rint(_f(deg) * 1e7).astype(np.int64)


def from_deg_e7(e7: ArrayLike) -> Array:
    """int degE7 -> degrees."""
    return _f(e7) * 1e-7


@dataclass(frozen=True)
class MapProjection:
    """PX4's ``MapProjection`` about a reference point (azimuthal equidistant on a sphere).

    ``ref_lat_deg``, ``ref_lon_deg``: reference latitude/longitude (deg); ``ref_alt_m``: its
    altitude AMSL (m). The local frame's origin is the reference point on the ground; local
    positions are NED ``(north, east, down)`` or ENU ``(east, north, up)`` in metres. Exact
    along great circles through the reference (distances and bearings from it are preserved).
    """

    ref_lat_deg: float
    ref_lon_deg: float
    ref_alt_m: float = 0.0

    def __post_init__(self) -> None:
        if not (-90.0 < self.ref_lat_deg < 90.0) or not (-180.0 <= self.ref_lon_deg <= 180.0):
            raise ValueError(f"reference ({self.ref_lat_deg}, {self.ref_lon_deg}) out of range")
        if not math.isfinite(self.ref_alt_m):
            raise ValueError("reference altitude must be finite")

    @property
    def _ref(self) -> tuple[float, float, float, float]:
        lat0 = math.radians(self.ref_lat_deg)
        return lat0, math.radians(self.ref_lon_deg), math.sin(lat0), math.cos(lat0)

    def project(self, lat_deg: ArrayLike, lon_deg: ArrayLike) -> tuple[Array, Array]:
        """Latitude/longitude (deg) -> local ``(north_m, east_m)`` (PX4 ``project``)."""
        _, lon0, s0, c0 = self._ref
        lat = np.radians(_f(lat_deg))
        dlon = np.radians(_f(lon_deg)) - lon0
        sin_lat, cos_lat, cos_dlon = np.sin(lat), np.cos(lat), np.cos(dlon)
        arg = np.clip(s0 * sin_lat + c0 * cos_lat * cos_dlon, -1.0, 1.0)
        c = np.arccos(arg)
        with np.errstate(invalid="ignore", divide="ignore"):
            k = np.where(np.abs(c) > 0.0, c / np.sin(c), 1.0)
        north = k * (c0 * sin_lat - s0 * cos_lat * cos_dlon) * EARTH_RADIUS_M
        east = k * cos_lat * np.sin(dlon) * EARTH_RADIUS_M
        return north, east

    def reproject(self, north_m: ArrayLike, east_m: ArrayLike) -> tuple[Array, Array]:
        """Local ``(north_m, east_m)`` -> latitude/longitude (deg) (PX4 ``reproject``)."""
        lat0, lon0, s0, c0 = self._ref
        x = _f(north_m) / EARTH_RADIUS_M
        y = _f(east_m) / EARTH_RADIUS_M
        c = np.hypot(x, y)
        sin_c, cos_c = np.sin(c), np.cos(c)
        with np.errstate(invalid="ignore", divide="ignore"):
            lat = np.arcsin(
                np.clip(cos_c * s0 + np.where(c > 0, x * sin_c * c0 / c, 0.0), -1.0, 1.0)
            )
            lon = lon0 + np.arctan2(y * sin_c, c * c0 * cos_c - x * s0 * sin_c)
        lat = np.where(c > 0, lat, lat0)
        lon = np.where(c > 0, lon, lon0)
        lon = (lon + np.pi) % (2.0 * np.pi) - np.pi
        return np.degrees(lat), np.degrees(lon)

    def enu_to_geodetic(self, p_enu_m: ArrayLike) -> Array:
        """Local ENU position(s) (m) -> ``(lat_deg, lon_deg, alt_amsl_m)`` along the last axis."""
        p = _f(p_enu_m)
        lat, lon = self.reproject(p[..., 1], p[..., 0])
        return np.stack([lat, lon, self.ref_alt_m + p[..., 2]], axis=-1)

    def geodetic_to_enu(
        self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_amsl_m: ArrayLike
    ) -> Array:
        """``(lat_deg, lon_deg, alt_amsl_m)`` -> local ENU position(s) (m)."""
        north, east = self.project(lat_deg, lon_deg)
        return np.stack([east, north, _f(alt_amsl_m) - self.ref_alt_m], axis=-1)

    def ned_to_geodetic(self, p_ned_m: ArrayLike) -> Array:
        """Local NED position(s) (m) -> ``(lat_deg, lon_deg, alt_amsl_m)``."""
        return self.enu_to_geodetic(ned_to_enu(p_ned_m))

    def geodetic_to_ned(
        self, lat_deg: ArrayLike, lon_deg: ArrayLike, alt_amsl_m: ArrayLike
    ) -> Array:
        """``(lat_deg, lon_deg, alt_amsl_m)`` -> local NED position(s) (m)."""
        return enu_to_ned(self.geodetic_to_enu(lat_deg, lon_deg, alt_amsl_m))

    def enu_to_global_int(self, p_enu_m: ArrayLike) -> tuple[NDArray[np.int64], ...]:
        """Local ENU position(s) -> ``(lat_e7, lon_e7, alt_mm)`` ints (GLOBAL_POSITION_INT)."""
        g = self.enu_to_geodetic(p_enu_m)
        return deg_e7(g[..., 0]), deg_e7(g[..., 1]), np.rint(g[..., 2] * 1e3).astype(np.int64)

    def shifted(self, offset_enu_m: ArrayLike) -> MapProjection:
        """The projection whose reference is the point ``offset_enu_m`` of this one (its
        geodetic position; e.g. a vehicle's own local origin)."""
        lat, lon, alt = self.enu_to_geodetic(offset_enu_m).tolist()
        return MapProjection(lat, lon, alt)


# ==========================================================================================
# scalar forms (plain Python + math): the same formulas, for hot loops. They use only
# arithmetic and ``math`` so numba can compile them unchanged (the simulator's telemetry
# kernel does); tests hold them equal to the array forms above.
# ==========================================================================================
def scalar_quat_enu_flu_to_ned_frd(
    w: float, x: float, y: float, z: float
) -> tuple[float, float, float, float]:
    """:func:`quat_enu_flu_to_ned_frd` for one quaternion given as scalars (also the inverse)."""
    s = 0.7071067811865476
    a, b, c, d = (w + z) * s, (x + y) * s, (x - y) * s, (w - z) * s
    if a < 0.0:
        return -a, -b, -c, -d
    return a, b, c, d


def scalar_euler_from_quat(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """:func:`euler_from_quat_ned_frd` for one quaternion: ``(roll, pitch, yaw)``, rad."""
    roll = math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
    sp = 2.0 * (w * y - z * x)
    sp = 1.0 if sp > 1.0 else (-1.0 if sp < -1.0 else sp)
    pitch = math.asin(sp)
    yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
    return roll, pitch, yaw


def scalar_map_reproject(
    ref_lat_rad: float, ref_lon_rad: float, north_m: float, east_m: float
) -> tuple[float, float]:
    """:meth:`MapProjection.reproject` for one point: local north/east (m) about the reference
    (rad) -> ``(lat_deg, lon_deg)``."""
    s0, c0 = math.sin(ref_lat_rad), math.cos(ref_lat_rad)
    x = north_m / EARTH_RADIUS_M
    y = east_m / EARTH_RADIUS_M
    c = math.sqrt(x * x + y * y)
    if c == 0.0:
        return math.degrees(ref_lat_rad), math.degrees(ref_lon_rad)
    sin_c, cos_c = math.sin(c), math.cos(c)
    arg = cos_c * s0 + x * sin_c * c0 / c
    arg = 1.0 if arg > 1.0 else (-1.0 if arg < -1.0 else arg)
    lat = math.asin(arg)
    lon = ref_lon_rad + math.atan2(y * sin_c, c * c0 * cos_c - x * s0 * sin_c)
    lon = (lon + math.pi) % (2.0 * math.pi) - math.pi
    return math.degrees(lat), math.degrees(lon)

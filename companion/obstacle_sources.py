"""Obstacle sources at the edge: MAVLink messages a real vehicle already has, turned into the
detections the tracker takes (:class:`Report`), in the swarm's ENU frame, with a source tag.

* ``adsb``: ``ADSB_VEHICLE``, the traffic an ADS-B receiver hears, which PX4 (its
  ``ADSB_VEHICLE`` stream of ``transponder_report``) and ArduPilot (the ADSB stream group)
  forward on their MAVLink links. Geodetic position to the swarm frame
  (:class:`companion.frames.MapProjection`), velocity from course, ground speed and vertical
  speed, the validity flags honoured, a protected sphere per aircraft, stale traffic (the
  message's ``tslc``) dropped. The ICAO address is the track id (plus :data:`ADSB_ID_BASE`),
  so an aircraft keeps its track whatever else is seen.
* ``range3d``: ArduPilot's ``OBSTACLE_DISTANCE_3D``, one obstacle point per message (a depth
  camera's or a companion's perception, in ``MAV_FRAME_BODY_FRD`` or ``MAV_FRAME_LOCAL_NED``),
  with an obstacle id when the sender tracks it. The companion speaks MAVLink's common dialect,
  where pymavlink passes this ArduPilot message on undecoded: :func:`decode_obstacle_distance_3d`
  checks its CRC and unpacks it. The points of one tick are clustered into spheres (by id, and
  the anonymous ones by distance), whose velocities the tracker estimates.
* ``range``: ``OBSTACLE_DISTANCE``, the 72 sectors of distances a 360 degree LiDAR, a depth
  camera driver or the autopilot's own proximity library publishes (PX4 Collision Prevention,
  ArduPilot proximity). Each sector's return is a point on an obstacle's surface in the
  sensor's horizontal plane; neighbouring returns are clustered and each cluster becomes a
  sphere of the radius its angular width implies. The message's frame, increment, angle offset
  and minimum/maximum distance are honoured: ``max_distance + 1`` (or more) is "no obstacle",
  ``UINT16_MAX`` "no data", below ``min_distance`` "no data" (the sensor cannot measure there).
  The detections are anonymous: the tracker associates them and estimates their velocity.

Pure functions of their inputs (the message's fields, the vehicle's pose, the swarm time of
reception); nothing is read from a clock or a socket. A message that cannot be used returns
``None`` and says why (:attr:`Report.reason` of a rejected one is not needed: the caller counts
the returned reason). Units SI, angles in radians inside.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.generator.mavcrc import x25crc

from companion import frames

#: Track ids of ADS-B aircraft: the 24-bit ICAO address plus this (clear of the simulator's
#: obstacle ids, the ghosts' 10_000 + k and the outsiders' 20_000 + k).
ADSB_ID_BASE = 1 << 30
#: Track ids of OBSTACLE_DISTANCE_3D obstacles the sender identifies: its id plus this.
RANGE3D_ID_BASE = 1 << 29
#: The sources a scenario or the command line can turn on.
SOURCES = ("zenoh", "adsb", "range", "range3d")

# ADSB_FLAGS (MAVLink common)
ADSB_VALID_COORDS = 1
ADSB_VALID_ALTITUDE = 2
ADSB_VALID_HEADING = 4
ADSB_VALID_VELOCITY = 8
ADSB_VERTICAL_VELOCITY_VALID = 128
ADSB_ALTITUDE_GEOMETRIC = 1  # ADSB_ALTITUDE_TYPE_GEOMETRIC (0: pressure altitude, QNH)

# MAV_FRAME values OBSTACLE_DISTANCE may name
MAV_FRAME_GLOBAL = 0
MAV_FRAME_LOCAL_NED = 1
MAV_FRAME_BODY_FRD = 12
UINT16_MAX = 65535
OBSTACLE_DISTANCE_SECTORS = 72


@dataclass(frozen=True)
class Report:
    """Detections of one source at one instant, ready for the tracker (K detections).

    Attributes:
        source: the source tag (:data:`SOURCES`).
        t_s: swarm time of the measurement, s.
        ids: (K,) track ids; -1: anonymous (associated by the tracker).
        position_enu_m: (K, 3) centres, ENU, m.
        radius_m: (K,) protected sphere radii, m.
        velocity_enu_mps: (K, 3) measured velocities, m/s; NaN rows: not measured.
        velocity_std_mps: the measured velocities' standard deviation, m/s.
    """

    source: str
    t_s: float
    ids: NDArray[np.int64]
    position_enu_m: NDArray[np.float64]
    radius_m: NDArray[np.float64]
    velocity_enu_mps: NDArray[np.float64]
    velocity_std_mps: float = 1.0

    def __len__(self) -> int:
        return int(self.ids.size)


@dataclass(frozen=True)
class AdsbConfig:
    """``sensing.adsb`` of a scenario.

    Attributes:
        radius_m: the protected sphere around each aircraft, m. Default 4: the CTU MRS
            system's 3 m obstacle radius with its 1 m inflation.
        max_tslc_s: traffic last heard longer ago than this (the message's ``tslc``, whole
            seconds) is dropped, s. Default 2.
        velocity_std_mps: the reported velocity's standard deviation, m/s. Default 0.5
            (ADS-B's NACv category 2: horizontal velocity error below 3 m/s at 95 %, and
            well below it for the GNSS receivers UAV transponders carry).
        pressure_altitude: accept ``ADSB_ALTITUDE_TYPE_PRESSURE_QNH`` altitudes as AMSL
            (default True: most traffic reports only a barometric altitude; its error against
            the geometric altitude is tens of metres, so a large vertical margin matters).
    """

    radius_m: float = 4.0
    max_tslc_s: float = 2.0
    velocity_std_mps: float = 0.5
    pressure_altitude: bool = True

    def __post_init__(self) -> None:
        for name in ("radius_m", "max_tslc_s", "velocity_std_mps"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"sensing.adsb.{name} must be finite and > 0, got {v}")


@dataclass(frozen=True)
class RangeConfig:
    """``sensing.range`` of a scenario.

    Attributes:
        cluster_gap_m: neighbouring returns whose distances differ by more than this belong
            to different obstacles, m.
        min_radius_m: the smallest sphere a cluster becomes, m.
        max_radius_m: the largest, m (a wall is no sphere: its cluster is cut into pieces of
            at most this radius).
        inflation_m: added to each estimated radius, m (the sectors' quantisation).
    """

    cluster_gap_m: float = 1.0
    min_radius_m: float = 0.3
    max_radius_m: float = 3.0
    inflation_m: float = 0.2

    def __post_init__(self) -> None:
        for name in ("cluster_gap_m", "min_radius_m", "max_radius_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"sensing.range.{name} must be finite and > 0, got {v}")
        if not (math.isfinite(self.inflation_m) and self.inflation_m >= 0.0):
            raise ValueError(f"sensing.range.inflation_m must be >= 0, got {self.inflation_m}")
        if self.min_radius_m > self.max_radius_m:
            raise ValueError("sensing.range.min_radius_m exceeds max_radius_m")


# ---------------------------------------------------------------------------------- ADS-B
def adsb_report(msg, projection: frames.MapProjection, t_s: float, cfg: AdsbConfig) -> Report | str:
    """One ``ADSB_VEHICLE`` (pymavlink message or any object with its fields) received at
    swarm time ``t_s``: a one-aircraft :class:`Report`, or the reason it is dropped
    (``adsb_no_position``, ``adsb_no_altitude``, ``adsb_pressure_altitude``, ``adsb_stale``,
    ``adsb_bad_value``).

    Position: ``lat``/``lon`` (degE7) and ``altitude`` (mm AMSL) through ``projection`` (the
    swarm frame's geodetic reference), moved on by the reported velocity over ``tslc`` (the
    report's age when it was sent). Velocity: ``hor_velocity`` (cm/s) along ``heading`` (cdeg,
    course over ground, clockwise from north) and ``ver_velocity`` (cm/s, up), each part only
    with its validity flag; without them the tracker estimates the velocity."""
    flags = int(msg.flags)
    if not flags & ADSB_VALID_COORDS:
        return "adsb_no_position"
    if not flags & ADSB_VALID_ALTITUDE:
        return "adsb_no_altitude"
    if int(msg.altitude_type) != ADSB_ALTITUDE_GEOMETRIC and not cfg.pressure_altitude:
        return "adsb_pressure_altitude"
    age = float(msg.tslc)
    if age > cfg.max_tslc_s:
        return "adsb_stale"
    lat, lon, alt = msg.lat * 1e-7, msg.lon * 1e-7, msg.altitude * 1e-3
    if not (-90.0 < lat < 90.0 and -180.0 <= lon <= 180.0 and math.isfinite(alt)):
        return "adsb_bad_value"
    pos = np.asarray(projection.geodetic_to_enu(lat, lon, alt), dtype=float)
    vel = np.full(3, np.nan)
    if flags & ADSB_VALID_VELOCITY and flags & ADSB_VALID_HEADING:
        course = math.radians(msg.heading * 0.01)
        speed = msg.hor_velocity * 0.01
        vel[:] = speed * math.sin(course), speed * math.cos(course), 0.0  # ENU
        if flags & ADSB_VERTICAL_VELOCITY_VALID:
            vel[2] = msg.ver_velocity * 0.01
        pos = pos + vel * age
    return Report(
        source="adsb",
        t_s=float(t_s),
        ids=np.array([ADSB_ID_BASE + (int(msg.ICAO_address) & 0xFFFFFF)], dtype=np.int64),
        position_enu_m=pos[None],
        radius_m=np.array([cfg.radius_m]),
        velocity_enu_mps=vel[None],
        velocity_std_mps=cfg.velocity_std_mps,
    )


# ---------------------------------------------------------------------- OBSTACLE_DISTANCE
def _increment_deg(msg) -> float:
    """The sector width, deg: ``increment_f`` when it is non-zero, else ``increment``."""
    inc_f = float(msg.increment_f)
    return inc_f if inc_f > 0.0 else float(msg.increment)


def sector_bearings(msg, yaw_enu_rad: float) -> NDArray[np.float64] | str:
    """The ENU bearing (rad, counter-clockwise from east) of each of the 72 sectors of an
    ``OBSTACLE_DISTANCE``, or the reason it cannot be used (``range_bad_frame``,
    ``range_bad_increment``). Sector ``i`` points ``angle_offset + i * increment`` degrees
    clockwise from north (``MAV_FRAME_GLOBAL``, ``MAV_FRAME_LOCAL_NED``) or from the vehicle's
    nose (``MAV_FRAME_BODY_FRD``, with its yaw); ``increment_f`` replaces the integer
    ``increment`` when it is non-zero."""
    inc = _increment_deg(msg)
    offset = float(msg.angle_offset)
    if not (math.isfinite(inc) and 0.0 < inc <= 360.0 / OBSTACLE_DISTANCE_SECTORS * 4.0):
        return "range_bad_increment"  # 72 sectors of up to 20 deg: four turns at most
    if not math.isfinite(offset):
        return "range_bad_increment"
    frame = int(msg.frame)
    if frame in (MAV_FRAME_GLOBAL, MAV_FRAME_LOCAL_NED):
        north0 = 0.0
    elif frame == MAV_FRAME_BODY_FRD:
        north0 = math.degrees(float(frames.yaw_enu_to_ned(yaw_enu_rad)))
    else:
        return "range_bad_frame"
    cw_from_north = np.radians(north0 + offset + inc * np.arange(OBSTACLE_DISTANCE_SECTORS))
    return np.pi / 2.0 - cw_from_north


def range_report(
    msg, position_enu_m: NDArray[np.float64], yaw_enu_rad: float, t_s: float, cfg: RangeConfig
) -> Report | str:
    """One ``OBSTACLE_DISTANCE`` from a sensor at ``position_enu_m`` (the vehicle's, with its
    yaw for a body frame), received at swarm time ``t_s``: a :class:`Report` with one sphere
    per cluster of returns (none when every sector is clear: the message is still the sensor's
    heartbeat), or the reason it is dropped (``range_bad_frame``, ``range_bad_increment``,
    ``range_bad_limits``)."""
    lo, hi = int(msg.min_distance), int(msg.max_distance)
    if not 0 <= lo < hi < UINT16_MAX:
        return "range_bad_limits"
    bearings = sector_bearings(msg, yaw_enu_rad)
    if isinstance(bearings, str):
        return bearings
    raw = np.asarray(msg.distances, dtype=np.int64)[:OBSTACLE_DISTANCE_SECTORS]
    raw = np.pad(raw, (0, OBSTACLE_DISTANCE_SECTORS - raw.size), constant_values=UINT16_MAX)
    hit = (raw >= lo) & (raw <= hi)  # > hi: nothing there; UINT16_MAX or < lo: no data
    inc_deg = _increment_deg(msg)
    wraps = inc_deg * OBSTACLE_DISTANCE_SECTORS >= 360.0 - 1e-6  # sector 71 borders sector 0
    centres, radii = _spheres(raw * 0.01, hit, bearings, math.radians(inc_deg), wraps, cfg)
    k = len(radii)
    pos = np.asarray(position_enu_m, dtype=float)
    return Report(
        source="range",
        t_s=float(t_s),
        ids=np.full(k, -1, dtype=np.int64),
        position_enu_m=(pos + np.reshape(centres, (k, 3))) if k else np.zeros((0, 3)),
        radius_m=np.asarray(radii, dtype=float),
        velocity_enu_mps=np.full((k, 3), np.nan),
    )


def _clusters(d_m: NDArray, hit: NDArray[np.bool_], gap_m: float, wraps: bool) -> list[list[int]]:
    """Runs of neighbouring sectors with returns (wrapping round from the last to the first
    when the sectors cover the full circle), cut where the distance jumps by more than
    ``gap_m``."""
    n = d_m.size
    if not hit.any():
        return []
    start = 0
    if wraps and hit.all():
        jumps = np.abs(np.diff(np.append(d_m, d_m[0]))) > gap_m
        if not jumps.any():
            return [list(range(n))]
        start = (int(np.flatnonzero(jumps)[0]) + 1) % n  # begin after a jump
    elif wraps:
        start = (int(np.flatnonzero(~hit)[-1]) + 1) % n  # begin after a clear sector
    runs: list[list[int]] = []
    cur: list[int] = []
    for j in range(n):
        i = (start + j) % n
        if hit[i] and cur and abs(d_m[i] - d_m[cur[-1]]) <= gap_m:
            cur.append(i)
            continue
        if cur:
            runs.append(cur)
        cur = [i] if hit[i] else []
    if cur:
        runs.append(cur)
    return runs


def _spheres(
    d_m: NDArray,
    hit: NDArray[np.bool_],
    bearings: NDArray,
    inc_rad: float,
    wraps: bool,
    cfg: RangeConfig,
) -> tuple[list[NDArray], list[float]]:
    """Each cluster of returns as a sphere (centre relative to the sensor, radius). A sphere of
    radius R whose centre is D away fills an angle 2 asin(R / D) and is d = D - R away at its
    nearest, so the cluster's width w gives R = d sin(w/2) / (1 - sin(w/2)); the centre lies
    d + R away along the cluster's middle bearing. A sector reports the nearest return within
    its width, so an obstacle w wide touches w / increment + 1 sectors on average: n sectors
    give w = (n - 1) increments. A cluster wider than ``max_radius_m`` allows (a wall) is cut
    into several."""
    centres: list[NDArray] = []
    radii: list[float] = []
    for run in _clusters(d_m, hit, cfg.cluster_gap_m, wraps):
        for part in _split(run, d_m, inc_rad, cfg.max_radius_m):
            d = float(np.min(d_m[part]))
            half = min(0.5 * (len(part) - 1) * inc_rad, 0.5 * math.pi - 1e-3)
            s = math.sin(half)
            r = d * s / (1.0 - s) if s < 1.0 else cfg.max_radius_m
            r = min(max(r, cfg.min_radius_m), cfg.max_radius_m) + cfg.inflation_m
            b = _mid_bearing(bearings[part])
            centres.append((d + r) * np.array([math.cos(b), math.sin(b), 0.0]))
            radii.append(r)
    return centres, radii


def _split(run: list[int], d_m: NDArray, inc_rad: float, max_radius_m: float) -> list[list[int]]:
    """Cut a run into pieces of at most the sectors a sphere of ``max_radius_m`` fills at the
    run's nearest distance d: (n - 1) increments <= 2 asin(R / (d + R))."""
    d = max(float(np.min(d_m[run])), 0.0)
    width = 2.0 * math.asin(max_radius_m / (d + max_radius_m))
    per = max(1, int(width / max(inc_rad, 1e-6)) + 1)
    return [run[i : i + per] for i in range(0, len(run), per)]


def _mid_bearing(b: NDArray) -> float:
    """The circular mean of bearings (rad)."""
    return float(math.atan2(np.mean(np.sin(b)), np.mean(np.cos(b))))


# ------------------------------------------------------------------- OBSTACLE_DISTANCE_3D
OBSTACLE_DISTANCE_3D_ID = 11037
OBSTACLE_DISTANCE_3D_CRC_EXTRA = 130
_OD3D = struct.Struct("<IfffffHBB")  # time_boot_ms, x, y, z, min, max, obstacle_id, type, frame


@dataclass(frozen=True)
class ObstaclePoint:
    """One ``OBSTACLE_DISTANCE_3D`` as sent: the sender's system id, the point (m) in
    ``frame``, the sensor's range limits (m) and the obstacle id (``UINT16_MAX``: unknown)."""

    system_id: int
    frame: int
    xyz: tuple[float, float, float]
    min_distance_m: float
    max_distance_m: float
    obstacle_id: int


def decode_obstacle_distance_3d(frame: bytes) -> ObstaclePoint | str:
    """A raw MAVLink 2 frame of ``OBSTACLE_DISTANCE_3D``: its checksum verified with the
    message's CRC_EXTRA and its payload (trailing zeros trimmed by MAVLink 2) unpacked; or
    the reason it is refused (``range3d_bad_frame``, ``range3d_bad_crc``)."""
    buf = bytes(frame)
    if len(buf) < 12 or buf[0] != 0xFD:
        return "range3d_bad_frame"
    n = buf[1]
    if len(buf) < 12 + n or (buf[7] | buf[8] << 8 | buf[9] << 16) != OBSTACLE_DISTANCE_3D_ID:
        return "range3d_bad_frame"
    crc = x25crc(buf[1 : 10 + n])
    crc.accumulate(bytes([OBSTACLE_DISTANCE_3D_CRC_EXTRA]))
    if crc.crc != (buf[10 + n] | buf[11 + n] << 8) or n > _OD3D.size:
        return "range3d_bad_crc"
    _, x, y, z, lo, hi, oid, _, fr = _OD3D.unpack(buf[10 : 10 + n].ljust(_OD3D.size, b"\0"))
    return ObstaclePoint(buf[5], fr, (x, y, z), lo, hi, oid)


def point_enu(
    p: ObstaclePoint,
    position_enu_m: NDArray,
    quat_enu_flu: NDArray,
    local_origin_enu_m: NDArray,
) -> NDArray | str:
    """The point in the swarm's ENU frame, or why it is dropped (``range3d_bad_frame``,
    ``range3d_bad_value``, ``range3d_out_of_range``): ``MAV_FRAME_BODY_FRD`` is relative to
    the vehicle (its attitude ``quat_enu_flu``, its position), ``MAV_FRAME_LOCAL_NED`` the
    vehicle's local frame (its origin ``local_origin_enu_m`` in the swarm frame); the distance
    from the vehicle must be within the message's min and max."""
    x, y, z = p.xyz
    if not all(math.isfinite(v) for v in (x, y, z, p.min_distance_m, p.max_distance_m)):
        return "range3d_bad_value"
    px, py, pz = (float(v) for v in position_enu_m)
    if p.frame == MAV_FRAME_BODY_FRD:  # FRD -> FLU, then the attitude (scalar: per message)
        rx, ry, rz = _rotate(quat_enu_flu, x, -y, -z)
        world = (px + rx, py + ry, pz + rz)
    elif p.frame == MAV_FRAME_LOCAL_NED:  # NED -> ENU, from the vehicle's local origin
        ox, oy, oz = (float(v) for v in local_origin_enu_m)
        world = (ox + y, oy + x, oz - z)
        rx, ry, rz = world[0] - px, world[1] - py, world[2] - pz
    else:
        return "range3d_bad_frame"
    if not p.min_distance_m <= math.sqrt(rx * rx + ry * ry + rz * rz) <= p.max_distance_m:
        return "range3d_out_of_range"
    return np.array(world)


def _rotate(q_wxyz, x: float, y: float, z: float) -> tuple[float, float, float]:
    """``R(q) v`` for a unit quaternion ``(w, x, y, z)`` (body -> world), in scalars."""
    w, a, b, c = (float(v) for v in q_wxyz)
    # v + 2 u x (u x v + w v), u = (a, b, c)
    tx, ty, tz = b * z - c * y + w * x, c * x - a * z + w * y, a * y - b * x + w * z
    return (
        x + 2.0 * (b * tz - c * ty),
        y + 2.0 * (c * tx - a * tz),
        z + 2.0 * (a * ty - b * tx),
    )


def cluster_points(
    points: NDArray, obstacle_ids: NDArray, cfg: RangeConfig
) -> tuple[NDArray, NDArray, NDArray]:
    """Obstacle points (K, 3) into spheres: ``(centres (M, 3), radii (M,), track ids (M,))``.
    Points sharing a known obstacle id are one obstacle (track id ``RANGE3D_ID_BASE + id``);
    the others are joined while within ``cluster_gap_m`` of a point of the cluster (anonymous,
    -1). A sphere is centred on its points' mean, as large as its farthest point plus
    ``inflation_m``, at least ``min_radius_m``."""
    points = np.asarray(points, dtype=float).reshape(-1, 3)
    oid = np.asarray(obstacle_ids, dtype=np.int64).reshape(-1)
    groups: list[tuple[NDArray, int]] = []
    for i in np.unique(oid[oid != UINT16_MAX]):
        groups.append((points[oid == i], RANGE3D_ID_BASE + int(i)))
    free = points[oid == UINT16_MAX]
    label = np.full(len(free), -1)
    for start in range(len(free)):  # single linkage by breadth-first growth
        if label[start] >= 0:
            continue
        label[start] = start
        queue = [start]
        while queue:
            j = queue.pop()
            near = np.flatnonzero(
                (label < 0) & (np.linalg.norm(free - free[j], axis=1) <= cfg.cluster_gap_m)
            )
            label[near] = start
            queue.extend(near.tolist())
    groups += [(free[label == g], -1) for g in np.unique(label)]
    centres = np.array([g.mean(axis=0) for g, _ in groups]).reshape(-1, 3)
    radii = np.array(
        [
            max(float(np.max(np.linalg.norm(g - c, axis=1))) + cfg.inflation_m, cfg.min_radius_m)
            for (g, _), c in zip(groups, centres, strict=True)
        ]
    )
    return centres, radii, np.array([i for _, i in groups], dtype=np.int64)

"""The simulator's telemetry: one snapshot per chunk for all vehicles (vectorised, compiled),
already in MAVLink's frames and units, and the per-message encoders the links stream from it."""

from __future__ import annotations

import hashlib
import math
import os
import struct
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numba import njit

os.environ.setdefault("MAVLINK20", "1")  # for any mavutil import after us: MAVLink 2 framing

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (after MAVLINK20)
from pymavlink.generator.mavcrc import x25crc  # noqa: E402

from companion import frames  # noqa: E402
from sim_bridge.commander import Commander  # noqa: E402
from sim_bridge.failsafe import CHARGE_STATE, BatteryWarning  # noqa: E402

MAV = mavlink2

# --- message ids -------------------------------------------------------------------------
ID_HEARTBEAT = MAV.MAVLINK_MSG_ID_HEARTBEAT  # 0
ID_SYS_STATUS = MAV.MAVLINK_MSG_ID_SYS_STATUS  # 1
ID_SYSTEM_TIME = MAV.MAVLINK_MSG_ID_SYSTEM_TIME  # 2
ID_GPS_RAW_INT = MAV.MAVLINK_MSG_ID_GPS_RAW_INT  # 24
ID_ATTITUDE = MAV.MAVLINK_MSG_ID_ATTITUDE  # 30
ID_ATTITUDE_QUATERNION = MAV.MAVLINK_MSG_ID_ATTITUDE_QUATERNION  # 31
ID_LOCAL_POSITION_NED = MAV.MAVLINK_MSG_ID_LOCAL_POSITION_NED  # 32
ID_GLOBAL_POSITION_INT = MAV.MAVLINK_MSG_ID_GLOBAL_POSITION_INT  # 33
ID_GPS_GLOBAL_ORIGIN = MAV.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN  # 49
ID_VFR_HUD = MAV.MAVLINK_MSG_ID_VFR_HUD  # 74
ID_ALTITUDE = MAV.MAVLINK_MSG_ID_ALTITUDE  # 141
ID_BATTERY_STATUS = MAV.MAVLINK_MSG_ID_BATTERY_STATUS  # 147
ID_AUTOPILOT_VERSION = MAV.MAVLINK_MSG_ID_AUTOPILOT_VERSION  # 148
ID_HOME_POSITION = MAV.MAVLINK_MSG_ID_HOME_POSITION  # 242
ID_EXTENDED_SYS_STATE = MAV.MAVLINK_MSG_ID_EXTENDED_SYS_STATE  # 245
ID_PROTOCOL_VERSION = 300  # not in this pymavlink's dialects: encoded by hand

# --- SYS_STATUS sensor bits (MAV_SYS_STATUS_SENSOR) --------------------------------------
SENSOR_GYRO = 0x1
SENSOR_ACCEL = 0x2
SENSOR_MAG = 0x4
SENSOR_ABS_PRESSURE = 0x8
SENSOR_GPS = 0x20
SENSOR_XY_POSITION_CONTROL = 0x800
SENSOR_MOTOR_OUTPUTS = 0x8000
SENSOR_AHRS = 0x200000
SENSOR_BATTERY = 0x2000000
SENSOR_PREARM_CHECK = 0x10000000
SENSORS_PRESENT = (
    SENSOR_GYRO
    | SENSOR_ACCEL
    | SENSOR_MAG
    | SENSOR_ABS_PRESSURE
    | SENSOR_GPS
    | SENSOR_XY_POSITION_CONTROL
    | SENSOR_MOTOR_OUTPUTS
    | SENSOR_AHRS
    | SENSOR_BATTERY
    | SENSOR_PREARM_CHECK
)


# ==========================================================================================
# Telemetry snapshot (computed once per chunk for all vehicles, vectorised)
# ==========================================================================================
# Float fields of a snapshot (TelemetrySnapshot.f): NED/FRD, rad, m, m/s
(
    F_ROLL,
    F_PITCH,
    F_YAW,
    F_P,
    F_Q,
    F_R,
    F_QW,
    F_QX,
    F_QY,
    F_QZ,
    F_X,
    F_Y,
    F_Z,
    F_VX,
    F_VY,
    F_VZ,
    F_ALT_AMSL,
    F_ALT_REL,
    F_HEIGHT,
    F_GROUNDSPEED,
    F_CLIMB,
    F_HOME_X,
    F_HOME_Y,
    F_HOME_Z,
) = range(24)
# Integer fields (TelemetrySnapshot.i): MAVLink's scaled integers
(
    I_LAT_E7,
    I_LON_E7,
    I_ALT_MM,
    I_REL_ALT_MM,
    I_VX_CMS,
    I_VY_CMS,
    I_VZ_CMS,
    I_HDG_CDEG,
    I_HEADING_DEG,
    I_COG_CDEG,
    I_THROTTLE_PCT,
    I_GS_CMS,
    I_HOME_LAT_E7,
    I_HOME_LON_E7,
    I_HOME_ALT_MM,
    I_ORIGIN_LAT_E7,
    I_ORIGIN_LON_E7,
    I_ORIGIN_ALT_MM,
) = range(18)


class TelemetrySnapshot:
    """One vehicle's telemetry at one instant, already in MAVLink's frames and units.

    ``f``: floats indexed by the ``F_*`` constants (angles rad NED/FRD, local NED position
    relative to the vehicle's local origin m, velocities m/s, altitudes m); ``i``: integers
    indexed by ``I_*`` (degE7, mm, cm/s, cdeg, %); plus the commander's status (mode, battery,
    sensor health, estimate validity) and the simulated time (``time_boot_ms``, ``time_usec``,
    and ``time_unix_usec``: the swarm clock).
    """

    __slots__ = (
        "f",
        "i",
        "armed",
        "base_mode",
        "custom_mode",
        "system_status",
        "landed_state",
        "autopilot",
        "battery_pct",
        "battery_mv",
        "cells_mv",
        "charge_state",
        "sensors_health",
        "position_valid",
        "gps_ok",
        "time_boot_ms",
        "time_usec",
        "time_unix_usec",
    )

    def __init__(
        self,
        f: list[float],
        i: list[int],
        commander: Commander,
        t_ms: int,
        t_us: int,
        t_unix_us: int = 0,
    ) -> None:
        self.f = f
        self.i = i
        self.armed = commander.armed
        self.base_mode = commander.base_mode
        self.custom_mode = commander.custom_mode
        self.system_status = int(commander.system_status)
        self.landed_state = int(commander.landed_state)
        self.autopilot = commander.autopilot
        bat = commander.battery
        self.battery_pct = bat.remaining_pct
        self.battery_mv = int(round(bat.voltage_v * 1000.0))
        self.cells_mv = bat.cell_mv
        self.charge_state = CHARGE_STATE[bat.warning]
        self.position_valid = commander.position_valid
        self.gps_ok = commander.gps_ok
        self.sensors_health = sensors_health(self.gps_ok, self.position_valid, bat.warning)
        self.time_boot_ms = t_ms
        self.time_usec = t_us
        self.time_unix_usec = t_unix_us


def sensors_health(gps_ok: bool, position_valid: bool, battery: BatteryWarning) -> int:
    """SYS_STATUS ``onboard_control_sensors_health``: the present sensors minus those PX4's
    health report flags (see the module docstring)."""
    bad = 0
    if not gps_ok:
        bad |= SENSOR_GPS | SENSOR_PREARM_CHECK
    if not position_valid:
        bad |= SENSOR_XY_POSITION_CONTROL | SENSOR_PREARM_CHECK
    if battery >= BatteryWarning.LOW:
        bad |= SENSOR_BATTERY
    if battery >= BatteryWarning.CRITICAL:
        bad |= SENSOR_PREARM_CHECK
    return SENSORS_PRESENT & ~bad


def _frames_digest() -> str:
    """sha256 of companion/frames.py: the snapshot kernel compiles its scalar functions in, and
    numba's cache only watches the file a cached function is defined in."""
    return hashlib.sha256(Path(frames.__file__).read_bytes()).hexdigest()


# compiled into (and cached with) the kernel
_q_ned_frd = njit(cache=False)(frames.scalar_quat_enu_flu_to_ned_frd)
_euler = njit(cache=False)(frames.scalar_euler_from_quat)
_reproject = njit(cache=False)(frames.scalar_map_reproject)


def _build_snapshot_kernel(deps_digest: str):
    """The compiled telemetry kernel (``deps_digest``: a closure variable, so an edit to
    frames.py recompiles it instead of loading a stale cache)."""

    @njit(cache=True)
    def snapshot_kernel(
        x, thrust, origins, home_ned, home_alt, ref_lat_rad, ref_lon_rad, ref_alt, fout, iout
    ):  # pragma: no cover - compiled
        if len(deps_digest) == 0:
            return
        for k in range(x.shape[0]):
            px, py, pz = x[k, 0], x[k, 1], x[k, 2]
            vx, vy, vz = x[k, 3], x[k, 4], x[k, 5]
            qw, qx, qy, qz = _q_ned_frd(x[k, 6], x[k, 7], x[k, 8], x[k, 9])
            roll, pitch, yaw = _euler(qw, qx, qy, qz)
            lat, lon = _reproject(ref_lat_rad, ref_lon_rad, py, px)  # north = ENU y
            alt = ref_alt + pz
            alt_rel = alt - home_alt[k]
            gs = math.sqrt(vx * vx + vy * vy)
            f = fout[k]
            f[F_ROLL], f[F_PITCH], f[F_YAW] = roll, pitch, yaw
            f[F_P], f[F_Q], f[F_R] = x[k, 10], -x[k, 11], -x[k, 12]  # FLU -> FRD rates
            f[F_QW], f[F_QX], f[F_QY], f[F_QZ] = qw, qx, qy, qz
            f[F_X], f[F_Y], f[F_Z] = py - origins[k, 1], px - origins[k, 0], origins[k, 2] - pz
            f[F_VX], f[F_VY], f[F_VZ] = vy, vx, -vz
            f[F_ALT_AMSL], f[F_ALT_REL], f[F_HEIGHT] = alt, alt_rel, pz
            f[F_GROUNDSPEED], f[F_CLIMB] = gs, vz
            f[F_HOME_X], f[F_HOME_Y], f[F_HOME_Z] = home_ned[k, 0], home_ned[k, 1], home_ned[k, 2]
            heading = math.degrees(yaw) % 360.0
            cog = math.degrees(math.atan2(vx, vy)) % 360.0
            thr = thrust[k] if thrust[k] == thrust[k] else 0.0
            i = iout[k]
            i[I_LAT_E7] = np.int64(np.rint(lat * 1e7))
            i[I_LON_E7] = np.int64(np.rint(lon * 1e7))
            i[I_ALT_MM] = np.int64(np.rint(alt * 1e3))
            i[I_REL_ALT_MM] = np.int64(np.rint(alt_rel * 1e3))
            i[I_VX_CMS] = np.int64(min(max(np.rint(vy * 100.0), -32768.0), 32767.0))
            i[I_VY_CMS] = np.int64(min(max(np.rint(vx * 100.0), -32768.0), 32767.0))
            i[I_VZ_CMS] = np.int64(min(max(np.rint(-vz * 100.0), -32768.0), 32767.0))
            i[I_HDG_CDEG] = np.int64(min(max(np.rint(heading * 100.0), 0.0), 35999.0))
            i[I_HEADING_DEG] = np.int64(min(max(np.rint(heading), 0.0), 359.0))
            i[I_COG_CDEG] = (
                np.int64(min(max(np.rint(cog * 100.0), 0.0), 35999.0)) if gs > 0.05 else 65535
            )
            i[I_THROTTLE_PCT] = np.int64(min(max(np.rint(thr * 100.0), 0.0), 100.0))
            i[I_GS_CMS] = np.int64(min(np.rint(gs * 100.0), 65534.0))

    return snapshot_kernel


_snapshot_kernel = _build_snapshot_kernel(_frames_digest())


class SnapshotBuilder:
    """Builds :class:`TelemetrySnapshot` s of all N vehicles at once (one compiled call).

    ``projection``: geodetic reference of the shared ENU frame; ``origins_enu`` (N, 3): each
    vehicle's local-frame origin. The geodetic forms of homes and origins are cached (numpy,
    :mod:`companion.frames`); the per-instant conversions are the scalar forms of the same
    :mod:`companion.frames` functions, compiled (``tests/test_mavlink_link.py`` holds the two
    equal).
    """

    def __init__(
        self, projection: frames.MapProjection, origins_enu: np.ndarray, unix0_s: float = 0.0
    ) -> None:
        self.projection = projection
        self.unix0_s = float(unix0_s)  # SYSTEM_TIME's Unix time at sim time 0
        self.origins = np.ascontiguousarray(origins_enu, dtype=float)
        n = self.origins.shape[0]
        og = projection.enu_to_geodetic(self.origins)
        self._origin_int = np.column_stack(
            [np.rint(og[:, 0] * 1e7), np.rint(og[:, 1] * 1e7), np.rint(og[:, 2] * 1e3)]
        ).astype(np.int64)
        self._homes: np.ndarray | None = None
        self._home_alt = np.zeros(n)
        self._home_ned = np.zeros((n, 3))
        self._fout = np.zeros((n, 24))
        self._iout = np.zeros((n, 18), dtype=np.int64)
        self._iout[:, I_ORIGIN_LAT_E7 : I_ORIGIN_ALT_MM + 1] = self._origin_int
        self._ref = (
            math.radians(projection.ref_lat_deg),
            math.radians(projection.ref_lon_deg),
            float(projection.ref_alt_m),
        )

    def _set_homes(self, homes_enu: np.ndarray) -> None:
        if self._homes is not None and np.array_equal(self._homes, homes_enu):
            return
        self._homes = np.array(homes_enu, dtype=float)
        g = self.projection.enu_to_geodetic(self._homes)
        self._home_alt = np.ascontiguousarray(g[:, 2])
        self._home_ned = np.ascontiguousarray(frames.enu_to_ned(self._homes - self.origins))
        self._iout[:, I_HOME_LAT_E7] = np.rint(g[:, 0] * 1e7)
        self._iout[:, I_HOME_LON_E7] = np.rint(g[:, 1] * 1e7)
        self._iout[:, I_HOME_ALT_MM] = np.rint(g[:, 2] * 1e3)

    def build(
        self,
        t_s: float,
        state_x: np.ndarray,
        thrust_norm: np.ndarray,
        homes_enu: np.ndarray,
        commanders: Sequence[Commander],
    ) -> list[TelemetrySnapshot]:
        """Snapshots at ``t_s`` from the swarm state ``(N, 17)`` (ENU/FLU, SI, layout of
        :mod:`sim_bridge.dynamics`), the thrust setpoints (N,) and each home (N, 3)."""
        self._set_homes(homes_enu)
        _snapshot_kernel(
            state_x,
            np.ascontiguousarray(thrust_norm),
            self.origins,
            self._home_ned,
            self._home_alt,
            self._ref[0],
            self._ref[1],
            self._ref[2],
            self._fout,
            self._iout,
        )
        # rounded, not truncated: sim time is a running sum of chunk lengths (9 s of 8 ms chunks
        # add up to 8.999999999999895), and every stamp of one instant must agree
        t_us = round(t_s * 1e6)
        t_ms = t_us // 1000
        t_unix_us = round(self.unix0_s * 1e6) + t_us
        return [
            TelemetrySnapshot(f, i, c, t_ms, t_us, t_unix_us)
            for f, i, c in zip(self._fout.tolist(), self._iout.tolist(), commanders, strict=True)
        ]


# --- per-message encoders: (mav, snapshot) -> MAVLink message ------------------------------
def _enc_heartbeat(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    return mav.heartbeat_encode(
        MAV.MAV_TYPE_QUADROTOR, s.autopilot, s.base_mode, s.custom_mode, s.system_status, 3
    )


def _enc_sys_status(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    return mav.sys_status_encode(
        SENSORS_PRESENT,
        SENSORS_PRESENT,
        s.sensors_health,
        200,
        s.battery_mv,
        -1,
        s.battery_pct,
        0,
        0,
        0,
        0,
        0,
        0,
    )


def _enc_system_time(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    return mav.system_time_encode(s.time_unix_usec, s.time_boot_ms)


def _enc_attitude(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    f = s.f
    return mav.attitude_encode(
        s.time_boot_ms, f[F_ROLL], f[F_PITCH], f[F_YAW], f[F_P], f[F_Q], f[F_R]
    )


def _enc_attitude_quaternion(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    f = s.f
    return mav.attitude_quaternion_encode(
        s.time_boot_ms, f[F_QW], f[F_QX], f[F_QY], f[F_QZ], f[F_P], f[F_Q], f[F_R]
    )


def _enc_local_position_ned(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    if not s.position_valid:  # PX4 streams it only while xy_valid && v_xy_valid
        return None
    f = s.f
    return mav.local_position_ned_encode(
        s.time_boot_ms, f[F_X], f[F_Y], f[F_Z], f[F_VX], f[F_VY], f[F_VZ]
    )


def _enc_global_position_int(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    if not s.position_valid:  # EKF2 publishes a global position only while it is valid
        return None
    i = s.i
    return mav.global_position_int_encode(
        s.time_boot_ms,
        i[I_LAT_E7],
        i[I_LON_E7],
        i[I_ALT_MM],
        i[I_REL_ALT_MM],
        i[I_VX_CMS],
        i[I_VY_CMS],
        i[I_VZ_CMS],
        i[I_HDG_CDEG],
    )


def _enc_extended_sys_state(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    return mav.extended_sys_state_encode(0, s.landed_state)


def _enc_home_position(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    i, f = s.i, s.f
    return mav.home_position_encode(
        i[I_HOME_LAT_E7],
        i[I_HOME_LON_E7],
        i[I_HOME_ALT_MM],
        f[F_HOME_X],
        f[F_HOME_Y],
        f[F_HOME_Z],
        (1.0, 0.0, 0.0, 0.0),
        0.0,
        0.0,
        0.0,
        s.time_usec,
    )


def _enc_battery_status(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    return mav.battery_status_encode(
        0, 1, 3, 32767, s.cells_mv, -1, -1, -1, s.battery_pct, 0, s.charge_state
    )


def _enc_gps_raw_int(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    if not s.gps_ok:  # no GPS data, no message (PX4 sends one per GPS update)
        return None
    i = s.i
    return mav.gps_raw_int_encode(
        s.time_usec,
        3,
        i[I_LAT_E7],
        i[I_LON_E7],
        i[I_ALT_MM],
        70,
        100,
        i[I_GS_CMS],
        i[I_COG_CDEG],
        12,
        i[I_ALT_MM],
        500,
        800,
        300,
        0,
        0,
    )


def _enc_vfr_hud(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    f, i = s.f, s.i
    return mav.vfr_hud_encode(
        f[F_GROUNDSPEED],
        f[F_GROUNDSPEED],
        i[I_HEADING_DEG],
        i[I_THROTTLE_PCT],
        f[F_ALT_AMSL],
        f[F_CLIMB],
    )


def _enc_altitude(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    f = s.f
    return mav.altitude_encode(
        s.time_usec, f[F_ALT_AMSL], f[F_ALT_AMSL], -f[F_Z], f[F_ALT_REL], f[F_HEIGHT], f[F_HEIGHT]
    )


def _enc_gps_global_origin(mav: MAV.MAVLink, s: TelemetrySnapshot) -> Any:
    i = s.i
    return mav.gps_global_origin_encode(
        i[I_ORIGIN_LAT_E7], i[I_ORIGIN_LON_E7], i[I_ORIGIN_ALT_MM], s.time_usec
    )


#: Per-message encoders; ``None`` from an encoder means "nothing to send now".
ENCODERS: dict[int, Callable[[MAV.MAVLink, TelemetrySnapshot], Any]] = {
    ID_HEARTBEAT: _enc_heartbeat,
    ID_SYS_STATUS: _enc_sys_status,
    ID_SYSTEM_TIME: _enc_system_time,
    ID_ATTITUDE: _enc_attitude,
    ID_ATTITUDE_QUATERNION: _enc_attitude_quaternion,
    ID_LOCAL_POSITION_NED: _enc_local_position_ned,
    ID_GLOBAL_POSITION_INT: _enc_global_position_int,
    ID_EXTENDED_SYS_STATE: _enc_extended_sys_state,
    ID_HOME_POSITION: _enc_home_position,
    ID_BATTERY_STATUS: _enc_battery_status,
    ID_GPS_RAW_INT: _enc_gps_raw_int,
    ID_VFR_HUD: _enc_vfr_hud,
    ID_ALTITUDE: _enc_altitude,
    ID_GPS_GLOBAL_ORIGIN: _enc_gps_global_origin,
}


def _raw_frame(mav: MAV.MAVLink, msg_id: int, crc_extra: int, payload: bytes) -> bytes:
    """A MAVLink 2 frame built by hand (for messages this pymavlink lacks), with ``mav``'s
    sequence number and ids; trailing zero bytes truncated as MAVLink 2 requires."""
    body = payload.rstrip(b"\x00") or b"\x00"
    header = struct.pack(
        "<BBBBBBBHB",
        0xFD,
        len(body),
        0,
        0,
        mav.seq,
        mav.srcSystem,
        mav.srcComponent,
        msg_id & 0xFFFF,
        msg_id >> 16,
    )
    signing = mav.signing
    if signing.sign_outgoing:  # as pymavlink signs what it packs (companion.mavsign)
        header = header[:2] + bytes([0x01]) + header[3:]
    crc = x25crc(header[1:] + body + bytes([crc_extra])).crc
    frame = header + body + struct.pack("<H", crc)
    if signing.sign_outgoing:
        from companion.mavsign import signature

        ts = signing.timestamp  # then counted up, as pymavlink's sign_packet does
        signing.timestamp += 1
        frame += bytes([signing.link_id]) + ts.to_bytes(6, "little")
        frame += signature(signing.secret_key, frame[:-7], signing.link_id, ts)
    return frame

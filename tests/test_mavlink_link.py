"""sim_bridge.mavlink_link through sim_bridge.server, in-process, over real loopback sockets.

The test drives :meth:`SimServer.step` itself (unpaced: simulated time runs as fast as the CPU
allows) and talks to it with raw pymavlink clients (``udpin``, source system 255, component
190). Every rate and timing below is measured in *simulated* time (the chunk in which a message
was sent), never in wall time.
"""

from __future__ import annotations

import json
import math
import os
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402
from pymavlink.dialects.v20 import common as mav2  # noqa: E402

from companion import frames  # noqa: E402
from companion.mavconst import TM_Y, px4_custom_mode  # noqa: E402
from companion.mavparam import decode_param_value, encode_param_value  # noqa: E402
from companion.scenario import scenario_from_dict  # noqa: E402
from flowswarm_lab.ports import free_port_block  # noqa: E402
from sim_bridge import mavlink_link as ml  # noqa: E402
from sim_bridge import telemetry as tl  # noqa: E402
from sim_bridge.commander import Mode  # noqa: E402
from sim_bridge.flight_stack import (  # noqa: E402
    KIND_ATTITUDE,
    KIND_RATES,
    M_ACC_XY,
    M_ACC_Z,
    M_CLIMB_RATE_THRUST,
    M_POS_XY,
    M_POS_Z,
    M_VEL_XY,
    M_VEL_Z,
    M_YAW,
    M_YAW_RATE,
)
from sim_bridge.params import ParamType  # noqa: E402
from sim_bridge.server import ServerConfig, SimServer  # noqa: E402

mavutil.set_dialect("common")
NAN = float("nan")
HOLD = px4_custom_mode(4, 3)
TAKEOFF = px4_custom_mode(4, 2)
LAND = px4_custom_mode(4, 6)
OFFBOARD = px4_custom_mode(6)
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
MASK_POS = 2552  # MAVSDK set_position_ned: position + yaw
MASK_VEL = 2503  # set_velocity_ned: velocity + yaw
MASK_BODY_VEL = 1479  # set_velocity_body: velocity + yaw rate (BODY_NED)
MASK_ACC = 3135  # set_acceleration_ned
MASK_ALL = 2048  # set_position_velocity_acceleration_ned: all but yaw rate


# ==========================================================================================
# helpers
# ==========================================================================================


class Rig:
    """A :class:`SimServer` with one pymavlink client per vehicle (and optionally a GCS and
    TCP clients); everything received is logged with the simulated time of its chunk."""

    def __init__(
        self, n: int = 1, autopilot: str = "px4", gcs: bool = False, tcp: bool = False, **cfg
    ) -> None:
        self.base = free_port_block(n)
        self.gcs_port = free_port_block(1) if gcs else 0
        self.tcp_base = free_port_block(n, socket.SOCK_STREAM) if tcp else None
        self.server = SimServer(
            ServerConfig(
                n_vehicles=n,
                autopilot=autopilot,
                base_port=self.base,
                api_local_port_base=0,
                gcs_port=self.gcs_port,
                gcs_local_port_base=0,
                tcp_base_port=self.tcp_base,
                bind_host="127.0.0.1",
                speed=0,
                status_period_s=0,
                **cfg,
            )
        )
        self.clients = [
            mavutil.mavlink_connection(
                f"udpin:127.0.0.1:{self.base + i}", source_system=255, source_component=190
            )
            for i in range(n)
        ]
        self.gcs = (
            mavutil.mavlink_connection(
                f"udpin:127.0.0.1:{self.gcs_port}", source_system=254, source_component=190
            )
            if gcs
            else None
        )
        self.extra: list = []  # more clients (TCP), drained too
        self.logs: dict[object, list[tuple[float, object]]] = {}
        self.step()

    @property
    def t(self) -> float:
        return self.server.now_s()

    def link(self, i: int = 0, name: str = "api"):
        return next(lk for lk in self.server.endpoints[i].links if lk.name == name)

    def _drain(self) -> None:
        t = self.t
        for c in [*self.clients, *([self.gcs] if self.gcs else []), *self.extra]:
            log = self.logs.setdefault(c, [])
            while (m := c.recv_match(blocking=False)) is not None:
                log.append((t, m))

    def step(
        self,
        seconds: float | None = None,
        every: tuple[float, Callable] | None = None,
        until: Callable[[], bool] | None = None,
    ) -> bool:
        """Step ``seconds`` of sim time (one chunk if None); call ``every[1]()`` every
        ``every[0]`` s; stop early (True) when ``until()`` holds."""
        chunks = 1 if seconds is None else max(1, int(round(seconds / self.server.chunk_s)))
        next_call = self.t
        for _ in range(chunks):
            if every is not None and self.t >= next_call - 1e-9:
                every[1]()
                next_call += every[0]
            self.server.step()
            self._drain()
            if until is not None and until():
                return True
        return until is None

    def mark(self, client=None) -> int:
        return len(self.logs.setdefault(client or self.clients[0], []))

    def received(self, client=None, since: int = 0, type: str | None = None) -> list:
        log = self.logs.setdefault(client or self.clients[0], [])[since:]
        return [(t, m) for t, m in log if type is None or m.get_type() == type]

    def wait(
        self,
        type: str,
        client=None,
        timeout: float = 2.0,
        cond: Callable[[object], bool] | None = None,
    ):
        """The first ``type`` message (matching ``cond``) arriving from now on, or None."""
        client = client or self.clients[0]
        start = self.mark(client)

        def found():
            return any(
                m.get_type() == type and (cond is None or cond(m))
                for _, m in self.logs[client][start:]
            )

        self.step(timeout, until=found)
        for _, m in self.logs[client][start:]:
            if m.get_type() == type and (cond is None or cond(m)):
                return m
        return None

    def command(
        self,
        command: int,
        *params: float,
        vehicle: int = 0,
        target: int | None = None,
        component: int = 1,
        use_int: bool = False,
        timeout: float = 1.0,
    ):
        """Send a command, return its COMMAND_ACK (None if none came)."""
        c = self.clients[vehicle]
        p = list(params) + [NAN if self.server.config.autopilot == "px4" else 0.0] * (
            7 - len(params)
        )
        tgt = vehicle + 1 if target is None else target
        start = self.mark(c)
        if use_int:
            c.mav.command_int_send(
                tgt,
                component,
                0,
                command,
                0,
                0,
                p[0],
                p[1],
                p[2],
                p[3],
                0 if math.isnan(p[4]) else int(p[4] * 1e7),
                0 if math.isnan(p[5]) else int(p[5] * 1e7),
                p[6],
            )
        else:
            c.mav.command_long_send(tgt, component, command, 0, *p)

        def acked():
            return any(
                m.get_type() == "COMMAND_ACK" and m.command == command
                for _, m in self.logs[c][start:]
            )

        self.step(timeout, until=acked)
        for _, m in self.logs[c][start:]:
            if m.get_type() == "COMMAND_ACK" and m.command == command:
                return m
        return None

    def position_target(
        self,
        mask: int,
        pos=(0.0, 0.0, 0.0),
        vel=(0.0, 0.0, 0.0),
        acc=(0.0, 0.0, 0.0),
        yaw: float = 0.0,
        yaw_rate: float = 0.0,
        frame: int = 1,
        vehicle: int = 0,
        target: int | None = None,
    ) -> None:
        c = self.clients[vehicle]
        c.mav.set_position_target_local_ned_send(
            0,
            vehicle + 1 if target is None else target,
            1,
            frame,
            mask,
            *pos,
            *vel,
            *acc,
            yaw,
            yaw_rate,
        )

    def hover(self, vehicle: int = 0, altitude: float = 2.5) -> None:
        """Arm, take off (PX4 AUTO.TAKEOFF with MIS_TAKEOFF_ALT), settle in Hold."""
        cmd = self.server.commanders[vehicle]
        assert self.command(400, 1, vehicle=vehicle).result == ACCEPTED
        assert self.command(22, vehicle=vehicle).result == ACCEPTED
        assert self.step(15.0, until=lambda: cmd.mode == Mode.HOLD and not cmd.landed)
        self.step(3.0)

    def close(self) -> None:
        self.server.close(write=False)
        for c in [*self.clients, *([self.gcs] if self.gcs else []), *self.extra]:
            c.close()


@pytest.fixture
def rigs():
    made: list[Rig] = []

    def make(*args, **kw) -> Rig:
        r = Rig(*args, **kw)
        made.append(r)
        return r

    try:
        yield make
    finally:
        for r in made:
            r.close()


def rates_hz(received: list[tuple[float, object]]) -> dict[str, float]:
    times: dict[str, list[float]] = {}
    for t, m in received:
        times.setdefault(m.get_type(), []).append(t)
    return {k: (len(v) - 1) / (v[-1] - v[0]) for k, v in times.items() if len(v) > 2}


def frame_bytes(msg, src: int = 255, comp: int = 190) -> bytes:
    return msg.pack(mav2.MAVLink(None, src, comp))


# ==========================================================================================
# identity, heartbeat, streams
# ==========================================================================================
def test_heartbeat_identity_and_contents(rigs):
    r = rigs(heading_deg=30.0)
    hb = r.wait("HEARTBEAT")
    assert hb is not None
    assert hb.get_msgbuf()[0] == 0xFD  # MAVLink 2 from the first packet
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert (hb.type, hb.autopilot, hb.mavlink_version) == (2, 12, 3)
    assert hb.base_mode == 1 | 4 | 8 | 16  # custom | auto | guided | stabilize, disarmed
    assert hb.custom_mode == HOLD == 50593792
    assert hb.system_status == 3  # STANDBY
    # telemetry agrees with the sim's truth: landed, facing 30 deg, at its local origin
    att = r.wait("ATTITUDE")
    aq = r.wait("ATTITUDE_QUATERNION")
    assert att.yaw == pytest.approx(math.radians(30.0), abs=1e-4)
    e = frames.euler_from_quat_ned_frd([aq.q1, aq.q2, aq.q3, aq.q4])
    assert np.allclose(e, [att.roll, att.pitch, att.yaw], atol=1e-4)  # MAVSDK needs agreement
    lp = r.wait("LOCAL_POSITION_NED")
    assert abs(lp.x) < 1e-3 and abs(lp.y) < 1e-3 and abs(lp.z) < 1e-3
    gp = r.wait("GLOBAL_POSITION_INT")
    lat, lon, alt = frames.MapProjection(*r.server.config.home).enu_to_geodetic(
        r.server.start_enu[0]
    )
    assert (gp.lat, gp.lon) == (round(lat * 1e7), round(lon * 1e7))
    assert gp.alt == round(alt * 1000) and abs(gp.relative_alt) < 2
    assert gp.hdg == 3000
    ss = r.wait("SYS_STATUS")
    for bits in (
        ss.onboard_control_sensors_present,
        ss.onboard_control_sensors_enabled,
        ss.onboard_control_sensors_health,
    ):
        assert bits & 0x1 and bits & 0x2 and bits & 0x4 and bits & 0x20 and bits & 0x10000000
    gps = r.wait("GPS_RAW_INT")
    assert gps.fix_type == 3 and gps.satellites_visible >= 10
    ess = r.wait("EXTENDED_SYS_STATE")
    assert ess.landed_state == 1  # ON_GROUND


def test_stream_rates_api_and_gcs_links(rigs):
    r = rigs(gcs=True)
    start_api, start_gcs = r.mark(), r.mark(r.gcs)
    r.step(10.0)
    api = rates_hz(r.received(since=start_api))
    expect = {
        "HEARTBEAT": 1,
        "SYS_STATUS": 5,
        "ATTITUDE": 100,
        "ATTITUDE_QUATERNION": 50,
        "LOCAL_POSITION_NED": 30,
        "GLOBAL_POSITION_INT": 50,
        "EXTENDED_SYS_STATE": 5,
        "HOME_POSITION": 0.5,
        "BATTERY_STATUS": 0.5,
        "GPS_RAW_INT": 5,
        "VFR_HUD": 10,
        "ALTITUDE": 10,
    }
    for name, hz in expect.items():
        assert api[name] == pytest.approx(hz, rel=0.2), name
    gcs = rates_hz(r.received(r.gcs, since=start_gcs))
    for name, hz in {
        "HEARTBEAT": 1,
        "ATTITUDE": 15,
        "GLOBAL_POSITION_INT": 5,
        "VFR_HUD": 4,
    }.items():
        assert gcs[name] == pytest.approx(hz, rel=0.2), name
    # each link has its own sequence numbers: no gaps on either
    for client, since in ((r.clients[0], start_api), (r.gcs, start_gcs)):
        seqs = [m.get_seq() for _, m in r.received(client, since)]
        assert all((b - a) % 256 == 1 for a, b in zip(seqs, seqs[1:], strict=False))


def test_set_message_interval_and_request_message(rigs):
    r = rigs()
    ack = r.command(511, ml.ID_EXTENDED_SYS_STATE, 1e6)  # 1 Hz
    assert ack.result == ACCEPTED
    assert (ack.get_srcSystem(), ack.get_srcComponent()) == (1, 1)
    assert (ack.target_system, ack.target_component) == (255, 190)
    start = r.mark()
    r.step(6.0)
    assert rates_hz(r.received(since=start))["EXTENDED_SYS_STATE"] == pytest.approx(1.0, rel=0.2)
    assert r.command(511, ml.ID_ATTITUDE, -1).result == ACCEPTED  # disable
    start = r.mark()
    r.step(1.0)
    assert not r.received(since=start, type="ATTITUDE")
    assert r.command(511, ml.ID_ATTITUDE, 0).result == ACCEPTED  # back to the default
    start = r.mark()
    r.step(2.0)
    assert rates_hz(r.received(since=start))["ATTITUDE"] == pytest.approx(100, rel=0.2)
    assert r.command(511, ml.ID_HEARTBEAT, 1e5).result == FAILED  # PX4 refuses
    assert r.command(511, 105, 1e5).result == FAILED  # HIGHRES_IMU: not simulated
    start = r.mark()
    assert r.command(510, ml.ID_EXTENDED_SYS_STATE).result == ACCEPTED  # GET_MESSAGE_INTERVAL
    ((_, mi),) = r.received(since=start, type="MESSAGE_INTERVAL")  # sent before the ack
    assert (mi.message_id, mi.interval_us) == (ml.ID_EXTENDED_SYS_STATE, 1_000_000)
    # REQUEST_MESSAGE AUTOPILOT_VERSION: the message, then the ack
    start = r.mark()
    assert r.command(512, ml.ID_AUTOPILOT_VERSION).result == ACCEPTED
    av = [m for _, m in r.received(since=start, type="AUTOPILOT_VERSION")]
    assert len(av) == 1
    caps = av[0].capabilities
    for bit in (
        ml.CAP_MAVLINK2,
        ml.CAP_COMMAND_INT,
        ml.CAP_PARAM_FLOAT,
        ml.CAP_MISSION_INT,
        ml.CAP_SET_POSITION_TARGET_LOCAL_NED,
        ml.CAP_SET_ATTITUDE_TARGET,
        ml.CAP_PARAM_ENCODE_BYTEWISE,
    ):
        assert caps & bit
    assert r.command(520).result == ACCEPTED  # REQUEST_AUTOPILOT_CAPABILITIES
    start = r.mark()
    assert r.command(512, ml.ID_HOME_POSITION).result == ACCEPTED
    assert r.received(since=start, type="HOME_POSITION")
    start = r.mark()
    assert r.command(512, ml.ID_PROTOCOL_VERSION).result == ACCEPTED
    raw = [m for _, m in r.received(since=start, type=f"UNKNOWN_{ml.ID_PROTOCOL_VERSION}")]
    assert raw  # pymavlink has no PROTOCOL_VERSION: check the bytes ourselves
    buf = bytes(raw[0].get_msgbuf())
    payload = buf[10:-2] + bytes(22 - len(buf[10:-2]))
    assert struct.unpack("<HHH", payload[:6]) == (200, 100, 200)
    crc = tl.x25crc(buf[1:-2] + bytes([217])).crc
    assert struct.unpack("<H", buf[-2:])[0] == crc
    assert r.command(512, 9999).result == DENIED  # nothing to send


# ==========================================================================================
# parameters
# ==========================================================================================
def test_param_read_set_list(rigs):
    r = rigs()
    c = r.clients[0]
    params = r.server.params[0]
    n = len(params)
    c.mav.param_request_read_send(1, 1, b"MIS_TAKEOFF_ALT", -1)
    pv = r.wait("PARAM_VALUE")
    assert (pv.param_id, pv.param_type, pv.param_count) == ("MIS_TAKEOFF_ALT", 9, n)
    assert pv.param_index == params.index("MIS_TAKEOFF_ALT") and pv.param_value == 2.5
    c.mav.param_request_read_send(1, 1, b"", 0)  # by index
    assert r.wait("PARAM_VALUE").param_id == params.name_at(0)
    # INT32 bytewise: MAV_SYS_ID of vehicle 1 is 1, sent as the int's bytes
    c.mav.param_request_read_send(1, 1, b"MAV_SYS_ID", -1)
    pv = r.wait("PARAM_VALUE")
    assert pv.param_type == 6
    assert decode_param_value(pv.param_value, ParamType.INT32, bytewise=True) == 1
    assert struct.pack("<f", pv.param_value) == struct.pack("<i", 1)
    # unknown: no answer (PX4), counted
    c.mav.param_request_read_send(1, 1, b"NO_SUCH_PARAM", -1)
    assert r.wait("PARAM_VALUE", timeout=0.5) is None
    c.mav.param_request_read_send(1, 1, b"", 9999)
    assert r.wait("PARAM_VALUE", timeout=0.5) is None
    assert r.link().rejected["unknown_param"] == 2
    # REAL32 set: echoed with exactly the same float (MAVSDK set_takeoff_altitude)
    c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 3.7, 9)
    pv = r.wait("PARAM_VALUE")
    assert pv.param_id == "MIS_TAKEOFF_ALT" and pv.param_type == 9
    assert struct.pack("<f", pv.param_value) == struct.pack("<f", 3.7)
    assert params["MIS_TAKEOFF_ALT"] == pytest.approx(3.7)
    # INT32 set bytewise
    c.mav.param_set_send(
        1, 1, b"COM_OBL_RC_ACT", encode_param_value(4, ParamType.INT32, bytewise=True), 6
    )
    pv = r.wait("PARAM_VALUE")
    assert decode_param_value(pv.param_value, ParamType.INT32, bytewise=True) == 4
    assert params["COM_OBL_RC_ACT"] == 4
    # type mismatch: no echo, unchanged (PX4)
    c.mav.param_set_send(1, 1, b"COM_OBL_RC_ACT", 5.0, 9)
    assert r.wait("PARAM_VALUE", timeout=0.5) is None
    assert params["COM_OBL_RC_ACT"] == 4 and r.link().rejected["param_type_mismatch"] == 1
    # out of range: refused, the stored value echoed
    c.mav.param_set_send(1, 1, b"MIS_TAKEOFF_ALT", 500.0, 9)
    pv = r.wait("PARAM_VALUE")
    assert pv.param_value == pytest.approx(3.7) and r.link().rejected["param_rejected"] == 1
    # unknown set: no answer
    c.mav.param_set_send(1, 1, b"NOPE", 1.0, 9)
    assert r.wait("PARAM_VALUE", timeout=0.5) is None
    # list: every parameter once, indices 0..n-1, count n
    start = r.mark()
    c.mav.param_request_list_send(1, 1)
    r.step(1.0)
    pvs = [m for _, m in r.received(since=start, type="PARAM_VALUE")]
    assert sorted(m.param_index for m in pvs) == list(range(n))
    assert {m.param_count for m in pvs} == {n}
    assert {m.param_id for m in pvs} == set(params.names())


def test_param_change_reaches_the_flight_stack(rigs):
    r = rigs()
    c = r.clients[0]
    before = r.server.swarm.gains[0].xy_vel_max
    c.mav.param_set_send(1, 1, b"MPC_XY_VEL_MAX", 4.0, 9)
    assert r.wait("PARAM_VALUE") is not None
    r.step()
    assert r.server.swarm.gains[0].xy_vel_max == pytest.approx(4.0) != before


# ==========================================================================================
# commands
# ==========================================================================================
def test_command_acks_px4(rigs):
    r = rigs()
    cmd = r.server.commanders[0]
    ack = r.command(400, 1)  # arm
    assert ack.result == ACCEPTED and cmd.armed
    assert (ack.target_system, ack.target_component) == (255, 190)
    assert r.command(400, 1).result == ACCEPTED  # a duplicate retry is acked again
    assert r.command(176, 1, 3).result == TEMP_REJECTED  # POSCTL: needs RC
    assert r.command(176, 0, 6).result == TEMP_REJECTED  # no custom-mode flag
    assert r.command(183, 1, 1500).result == UNSUPPORTED  # DO_SET_SERVO
    ack = r.command(22, use_int=True)  # NAV_TAKEOFF as COMMAND_INT, params NaN
    assert ack.result == ACCEPTED and cmd.mode == Mode.TAKEOFF
    assert r.wait("HEARTBEAT", cond=lambda m: m.custom_mode == TAKEOFF) is not None
    assert r.step(10.0, until=lambda: cmd.mode == Mode.HOLD)  # reached: Hold
    hb = r.wait("HEARTBEAT", cond=lambda m: m.custom_mode == HOLD)
    assert hb.base_mode & 128 and hb.system_status == 4  # armed, ACTIVE
    assert r.server.swarm.state.pos[0, 2] == pytest.approx(2.5, abs=0.85)
    assert r.command(400, 0).result == DENIED  # disarm in the air
    assert r.command(20).result == ACCEPTED and cmd.mode == Mode.RTL
    assert r.command(21).result == ACCEPTED and cmd.mode == Mode.LAND
    assert r.wait("EXTENDED_SYS_STATE", cond=lambda m: m.landed_state == 4) is not None
    assert r.step(20.0, until=lambda: not cmd.armed)  # lands, auto-disarms
    assert r.command(176, 1, 4, 3).result == ACCEPTED  # AUTO.LOITER while disarmed
    # force-disarm while armed on the ground
    assert r.command(400, 1).result == ACCEPTED
    assert r.command(400, 0, 21196).result == ACCEPTED and not cmd.armed
    # takeoff altitude AMSL (param7): 4 m above home
    home_amsl = r.server.config.home[2]
    assert r.command(400, 1).result == ACCEPTED
    assert r.command(22, NAN, NAN, NAN, NAN, NAN, NAN, home_amsl + 4.0).result == ACCEPTED
    assert r.step(12.0, until=lambda: cmd.mode == Mode.HOLD)
    assert r.server.swarm.state.pos[0, 2] == pytest.approx(4.0, abs=0.85)
    # SET_MODE message (PX4 acks it as DO_SET_MODE)
    r.clients[0].mav.set_mode_send(1, 1, LAND)
    ack = r.wait("COMMAND_ACK", cond=lambda m: m.command == 176)
    assert ack.result == ACCEPTED and cmd.mode == Mode.LAND


def test_wrong_target_ignored_broadcast_accepted(rigs):
    r = rigs()
    cmd = r.server.commanders[0]
    assert r.command(400, 1, target=2, timeout=0.5) is None  # another vehicle's: no ack
    assert not cmd.armed and r.link().rejected["wrong_target"] == 1
    r.position_target(MASK_POS, target=7)
    r.step(0.1)
    assert r.link().rejected["wrong_target"] == 2
    assert r.command(400, 1, target=0).result == ACCEPTED and cmd.armed  # broadcast
    assert r.command(400, 0, component=100).result == FAILED  # another component (PX4)
    assert cmd.armed


def test_timesync_ping_mission(rigs):
    r = rigs()
    c = r.clients[0]
    c.mav.timesync_send(0, 123456789)
    ts = r.wait("TIMESYNC")
    assert ts.ts1 == 123456789 and ts.tc1 == pytest.approx(r.t * 1e9, abs=0.05e9)
    c.mav.timesync_send(5, 1)  # a reply to a request we never sent: ignored
    assert r.wait("TIMESYNC", timeout=0.3) is None
    c.mav.ping_send(42, 7, 0, 0)
    p = r.wait("PING")
    assert (p.time_usec, p.seq, p.target_system, p.target_component) == (42, 7, 255, 190)
    c.mav.mission_request_list_send(1, 1, 0)
    mc = r.wait("MISSION_COUNT")
    assert mc.count == 0 and mc.target_system == 255


# ==========================================================================================
# offboard
# ==========================================================================================
def test_offboard_proof_of_life_and_loss_failsafe(rigs):
    r = rigs()
    cmd = r.server.commanders[0]
    r.hover()
    assert r.command(176, 1, 6).result == TEMP_REJECTED  # no setpoint stream
    target = (5.0, 3.0, -4.0)  # NED: 5 m north, 3 m east, 4 m up

    def stream():
        r.position_target(MASK_POS, pos=target, yaw=math.radians(45))

    r.step(0.3, every=(0.05, stream))
    assert r.command(176, 1, 6).result == ACCEPTED
    assert r.wait("HEARTBEAT", cond=lambda m: m.custom_mode == OFFBOARD) is not None
    r.step(10.0, every=(0.05, stream))
    lp = r.wait("LOCAL_POSITION_NED")
    assert np.allclose([lp.x, lp.y, lp.z], target, atol=0.15)
    assert r.wait("ATTITUDE").yaw == pytest.approx(math.radians(45), abs=0.03)
    pos = r.server.swarm.state.pos[0]
    assert np.allclose(pos, r.server.start_enu[0] + [3.0, 5.0, 4.0], atol=0.15)  # ENU truth
    # stop streaming: failsafe after COM_OF_LOSS_T (sim time), Hold, CRITICAL
    stream()
    t_last = r.t  # received by the next step's poll, at this simulated time
    assert r.step(3.0, until=lambda: cmd.mode != Mode.OFFBOARD)
    loss = float(r.server.params[0]["COM_OF_LOSS_T"])
    assert loss <= r.t - t_last <= loss + 0.2
    assert cmd.mode == Mode.HOLD and cmd.failsafe
    hb = r.wait("HEARTBEAT", cond=lambda m: m.custom_mode == HOLD)
    assert hb.system_status == 5  # CRITICAL while the failsafe holds
    r.step(2.0)
    assert np.allclose(r.server.swarm.state.pos[0], pos, atol=0.3)  # holds where it was


def test_gps_failure_injection_and_position_failsafe_over_udp(rigs):
    """PX4 SITL's failure injection as a pymavlink client does it: DENIED until SYS_FAILURE_EN
    is set with PARAM_SET (INT32, bytewise), then GPS OFF; the client sees the GPS health bit go,
    GPS_RAW_INT stop, after EKF2_NOAID_TOUT the Descend failsafe (AUTO.LAND, CRITICAL, a
    STATUSTEXT) and no more LOCAL_POSITION_NED; GPS OK brings back the position and Hold."""
    r = rigs()
    r.hover()
    assert r.command(420, 4, 1, 0).result == DENIED
    field = encode_param_value(1, ParamType.INT32, bytewise=True)
    r.clients[0].mav.param_set_send(1, 1, b"SYS_FAILURE_EN", field, ParamType.INT32)
    pv = r.wait("PARAM_VALUE", cond=lambda m: m.param_id == "SYS_FAILURE_EN")
    assert decode_param_value(pv.param_value, ParamType.INT32, bytewise=True) == 1
    assert r.command(420, 4, 1, 0).result == ACCEPTED
    t_off = r.t
    mark = r.mark()
    r.step(1.0)
    assert not r.received(since=mark, type="GPS_RAW_INT")
    ss = r.received(since=mark, type="SYS_STATUS")[-1][1]
    assert ss.onboard_control_sensors_present & tl.SENSOR_GPS
    assert not ss.onboard_control_sensors_health & tl.SENSOR_GPS
    hb = r.wait("HEARTBEAT", timeout=6.0, cond=lambda m: m.custom_mode == LAND)
    assert hb is not None and hb.system_status == 5
    assert 5.0 <= r.t - t_off <= 6.2  # EKF2_NOAID_TOUT, then the next 1 Hz HEARTBEAT
    texts = [m.text for _, m in r.received(since=mark, type="STATUSTEXT")]
    assert "Failsafe: position lost: Descend" in texts
    mark = r.mark()
    r.step(1.0)
    assert not r.received(since=mark, type="LOCAL_POSITION_NED")
    assert not r.received(since=mark, type="GLOBAL_POSITION_INT")
    assert r.received(since=mark, type="ATTITUDE")
    assert r.command(420, 4, 0, 0).result == ACCEPTED
    assert r.wait("LOCAL_POSITION_NED", timeout=0.5) is not None
    assert r.wait("HEARTBEAT", cond=lambda m: m.custom_mode == HOLD) is not None


def test_mavsdk_type_masks_and_frames_fly(rigs):
    r = rigs()
    r.hover()
    cmd = r.server.commanders[0]
    start = r.server.start_enu[0]

    def go(**kw):
        r.step(0.3, every=(0.05, lambda: r.position_target(**kw)))

    go(mask=MASK_POS, pos=(0.0, 0.0, -3.0))
    assert r.command(176, 1, 6).result == ACCEPTED
    go(mask=MASK_VEL, vel=(1.0, 0.0, 0.0))  # north 1 m/s
    r.step(3.0, every=(0.05, lambda: r.position_target(MASK_VEL, vel=(1.0, 0.0, 0.0))))
    assert r.server.swarm.state.vel[0, 1] == pytest.approx(1.0, abs=0.1)  # ENU y = north
    # body velocity: facing north (heading 0), forward = north, right = east
    r.step(
        3.0, every=(0.05, lambda: r.position_target(MASK_BODY_VEL, vel=(0.0, 1.0, 0.0), frame=8))
    )
    assert r.server.swarm.state.vel[0, 0] == pytest.approx(1.0, abs=0.15)  # east
    r.step(1.0, every=(0.05, lambda: r.position_target(MASK_ACC, acc=(0.0, 0.0, 0.0))))
    r.step(3.0, every=(0.05, lambda: r.position_target(MASK_ALL, pos=(2.0, 2.0, -3.0))))
    assert cmd.mode == Mode.OFFBOARD
    assert r.link().stats["setpoints"] > 100 and cmd.rejected_setpoints == 0
    r.step(6.0, every=(0.05, lambda: r.position_target(MASK_POS, pos=(2.0, 2.0, -3.0))))
    assert np.allclose(r.server.swarm.state.pos[0], start + [2.0, 2.0, 3.0], atol=0.2)


def test_position_target_conversion_pure():
    origin = np.array([10.0, 20.0, 0.0])
    q_east = np.array([1.0, 0.0, 0.0, 0.0])  # ENU identity: facing east
    here = np.array([11.0, 22.0, 3.0])
    kw = dict(flavour="px4", origin_enu=origin, position_enu=here, quat_enu_flu=q_east)
    sp, why = ml.position_target_to_setpoint(
        1, MASK_POS, (1.0, 2.0, -3.0), (0, 0, 0), (0, 0, 0), math.radians(30), 0.0, **kw
    )
    assert why == "" and sp.mask == M_POS_XY | M_POS_Z | M_YAW
    assert np.allclose(sp.position_enu_m, [12.0, 21.0, 3.0])  # east = NED y
    assert sp.values[9] == pytest.approx(math.radians(60))  # heading 30 = ENU yaw 60
    sp, _ = ml.position_target_to_setpoint(
        1, MASK_VEL, (0, 0, 0), (1.0, 2.0, -0.5), (0, 0, 0), 0.0, 0.0, **kw
    )
    assert sp.mask == M_VEL_XY | M_VEL_Z | M_YAW
    assert np.allclose(sp.velocity_enu_mps, [2.0, 1.0, 0.5])
    sp, _ = ml.position_target_to_setpoint(
        8, MASK_BODY_VEL, (0, 0, 0), (1.0, 0.0, 0.0), (0, 0, 0), 0.0, 0.5, **kw
    )
    assert sp.mask == M_VEL_XY | M_VEL_Z | M_YAW_RATE
    assert np.allclose(sp.velocity_enu_mps, [1.0, 0.0, 0.0], atol=1e-12)  # forward = east
    assert sp.values[10] == pytest.approx(-0.5)  # NED yaw rate -> ENU
    sp, _ = ml.position_target_to_setpoint(
        1, MASK_ACC, (0, 0, 0), (0, 0, 0), (1.0, 0.0, 2.0), 0.0, 0.0, **kw
    )
    assert sp.mask == M_ACC_XY | M_ACC_Z and np.allclose(sp.acceleration_enu_mps2, [0, 1, -2])
    sp, _ = ml.position_target_to_setpoint(
        1, MASK_ALL, (1, 1, -1), (0.5, 0, 0), (0, 0, 0), 0.0, 0.0, **kw
    )
    assert sp.mask == (M_POS_XY | M_POS_Z | M_VEL_XY | M_VEL_Z | M_ACC_XY | M_ACC_Z | M_YAW)
    # position + velocity feed-forward only (yaw held)
    sp, _ = ml.position_target_to_setpoint(
        1, 0b110111000000, (1, 1, -1), (0.5, 0, 0), (0, 0, 0), 0.0, 0.0, **kw
    )
    assert sp.mask == M_POS_XY | M_POS_Z | M_VEL_XY | M_VEL_Z
    # rejections
    bad = {
        "force_not_supported": (1, 0b110000111111 | 512),
        "unsupported_frame": (7, MASK_POS),
        "no_setpoint": (1, 0b111111111111 & ~512),
        "unsupported_type_mask": (1, MASK_POS | TM_Y),
    }
    for reason, (frame, mask) in bad.items():
        sp, why = ml.position_target_to_setpoint(
            frame, mask, (1, 1, 1), (1, 1, 1), (1, 1, 1), 0.0, 0.0, **kw
        )
        assert sp is None and why == reason
    for frame in (9, 0, 3, 12):
        assert (
            ml.position_target_to_setpoint(
                frame, MASK_POS, (1, 1, 1), (0, 0, 0), (0, 0, 0), 0, 0, **kw
            )[1]
            == "unsupported_frame"
        )
    # ArduPilot: offset and body-offset frames, yaw relative in body frames
    kw["flavour"] = "ardupilot"
    sp, _ = ml.position_target_to_setpoint(
        7, MASK_POS, (1.0, 0.0, 0.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0, **kw
    )
    assert np.allclose(sp.position_enu_m, here + [0.0, 1.0, 0.0])
    sp, _ = ml.position_target_to_setpoint(
        9, MASK_POS, (1.0, 0.0, 0.0), (0, 0, 0), (0, 0, 0), 0.0, 0.0, **kw
    )
    assert np.allclose(sp.position_enu_m, here + [1.0, 0.0, 0.0])  # forward = east
    assert sp.values[9] == pytest.approx(0.0, abs=1e-9)  # relative yaw 0: keep facing east


def test_attitude_target_conversion_pure():
    q_ned = frames.quat_from_euler_ned_frd(math.radians(5), math.radians(-3), math.radians(30))
    sp, why = ml.attitude_target_to_setpoint(0b00000011, q_ned, (0, 0, 0.2), 0.6, flavour="px4")
    assert why == "" and sp.kind == KIND_ATTITUDE
    assert np.allclose(frames.quat_enu_flu_to_ned_frd(sp.quat_wxyz), q_ned)
    assert sp.thrust_norm == pytest.approx(0.6) and sp.values[10] == pytest.approx(-0.2)
    sp, _ = ml.attitude_target_to_setpoint(128, q_ned, (0.1, 0.2, 0.3), 0.5, flavour="px4")
    assert sp.kind == KIND_RATES and np.allclose(sp.rates_flu_radps, [0.1, -0.2, -0.3])
    sp, _ = ml.attitude_target_to_setpoint(128 | 4, q_ned, (0.1, 0.2, 0.3), 0.5, flavour="px4")
    assert np.allclose(sp.rates_flu_radps, [0.1, -0.2, 0.0])
    assert (
        ml.attitude_target_to_setpoint(128 | 1 | 2, q_ned, (0, 0, 0), 0.5, flavour="px4")[1]
        == "no_setpoint"
    )
    assert (
        ml.attitude_target_to_setpoint(32, q_ned, (0, 0, 0), 0.5, flavour="px4")[1]
        == "thrust_body_not_supported"
    )
    sp, _ = ml.attitude_target_to_setpoint(7, q_ned, (0, 0, 0), 0.5, flavour="ardupilot")
    assert sp.mask & M_CLIMB_RATE_THRUST  # ArduPilot: thrust is a climb rate
    assert (
        ml.attitude_target_to_setpoint(128, q_ned, (0.1, 0.1, 0.1), 0.5, flavour="ardupilot")[1]
        == "unsupported_type_mask"
    )


def test_set_attitude_target_flies_in_offboard(rigs):
    r = rigs()
    r.hover()
    cmd = r.server.commanders[0]
    hover = r.server.swarm.models[0].hover_thrust_norm
    q_level_north = [1.0, 0.0, 0.0, 0.0]

    def att():
        r.clients[0].mav.set_attitude_target_send(
            0, 1, 1, 0b00000111, q_level_north, 0, 0, 0, hover
        )

    r.step(0.3, every=(0.05, att))
    assert r.command(176, 1, 6).result == ACCEPTED
    r.step(2.0, every=(0.05, att))
    assert cmd.mode == Mode.OFFBOARD and r.link().stats["setpoints"] >= 40
    assert abs(r.server.swarm.state.vel[0, 2]) < 0.5  # roughly holds altitude at hover thrust
    assert r.wait("ATTITUDE").yaw == pytest.approx(0.0, abs=0.05)


# ==========================================================================================
# several vehicles, ArduPilot, TCP
# ==========================================================================================
def test_two_vehicles_own_ports_and_system_ids(rigs):
    r = rigs(n=2)
    hb0 = r.wait("HEARTBEAT", client=r.clients[0])
    hb1 = r.wait("HEARTBEAT", client=r.clients[1])
    assert hb0.get_srcSystem() == 1 and hb1.get_srcSystem() == 2
    assert {m.get_srcSystem() for _, m in r.received(r.clients[1])} == {2}
    assert r.command(400, 1, vehicle=1).result == ACCEPTED
    assert r.server.commanders[1].armed and not r.server.commanders[0].armed
    # vehicle 2's command sent to vehicle 1's port: ignored there
    c0 = r.clients[0]
    c0.mav.command_long_send(2, 1, 400, 0, 0, 0, 0, 0, 0, 0, 0)
    r.step(0.3)
    assert r.server.commanders[1].armed and r.link(0).rejected["wrong_target"] == 1
    pv_ids = set()
    for i in range(2):
        r.clients[i].mav.param_request_read_send(i + 1, 1, b"MAV_SYS_ID", -1)
        pv = r.wait("PARAM_VALUE", client=r.clients[i])
        pv_ids.add(decode_param_value(pv.param_value, ParamType.INT32, bytewise=True))
    assert pv_ids == {1, 2}


def test_ardupilot_guided_takeoff_to_param7(rigs):
    r = rigs(autopilot="ardupilot")
    cmd = r.server.commanders[0]
    hb = r.wait("HEARTBEAT")
    assert hb.autopilot == 3 and hb.custom_mode == 0  # ARDUPILOTMEGA, STABILIZE
    r.position_target(MASK_POS, pos=(1, 0, -1))  # not GUIDED: ignored, counted
    r.step(0.1)
    assert r.link().rejected["setpoint_ignored_mode"] == 1
    assert r.command(176, 1, 4).result == ACCEPTED  # GUIDED
    assert r.wait("HEARTBEAT", cond=lambda m: m.custom_mode == 4) is not None
    assert r.command(400, 1).result == ACCEPTED
    assert r.command(22, 0, 0, 0, 0, 0, 0, 3.0).result == ACCEPTED
    r.step(8.0)
    assert r.server.swarm.state.pos[0, 2] == pytest.approx(3.0, abs=0.15)
    # one setpoint, no stream: GUIDED goes there
    r.position_target(MASK_POS, pos=(2.0, 0.0, -3.0))
    r.step(8.0)
    assert np.allclose(r.server.swarm.state.pos[0], r.server.start_enu[0] + [0, 2.0, 3.0], atol=0.2)
    assert cmd.mode == Mode.GUIDED
    # ArduPilot parameters: cast encoding, C_CAST capability
    r.clients[0].mav.param_request_read_send(1, 1, b"DISARM_DELAY", -1)
    pv = r.wait("PARAM_VALUE")
    assert pv.param_type == int(ParamType.INT16) and pv.param_value == 10.0
    start = r.mark()
    assert r.command(512, ml.ID_AUTOPILOT_VERSION).result == ACCEPTED
    av = r.received(since=start, type="AUTOPILOT_VERSION")[0][1]
    assert av.capabilities & ml.CAP_PARAM_ENCODE_C_CAST
    assert not av.capabilities & ml.CAP_PARAM_ENCODE_BYTEWISE
    assert r.command(176, 1, 99).result == FAILED  # unknown Copter mode
    assert r.command(176, 1, 9).result == ACCEPTED and cmd.mode == Mode.LAND


def test_tcp_server_link(rigs):
    r = rigs(tcp=True)
    tc = mavutil.mavlink_connection(
        f"tcp:127.0.0.1:{r.tcp_base}", source_system=255, source_component=191
    )
    r.extra.append(tc)
    hb = r.wait("HEARTBEAT", client=tc)
    assert hb is not None and hb.get_srcSystem() == 1
    start = r.mark(tc)
    tc.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
    ack = r.wait("COMMAND_ACK", client=tc)
    assert ack.result == ACCEPTED and ack.target_component == 191
    r.step(2.0)
    assert rates_hz(r.received(tc, since=start))["ATTITUDE"] == pytest.approx(100, rel=0.2)
    # bytes split across TCP segments and garbage in the stream are handled
    raw = frame_bytes(mav2.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0))
    tc.write(b"\x01\x02garbage" + raw[:7])
    r.step(0.1)
    tc.write(raw[7:])
    ack = r.wait("COMMAND_ACK", client=tc)
    assert ack.result == ACCEPTED and not r.server.commanders[0].armed
    assert r.server.endpoints[0].links[-1].rejected["garbage"] >= 1


# ==========================================================================================
# bad input
# ==========================================================================================
def test_frame_scanner_resynchronises():
    rej: Counter = Counter()
    sc = ml.FrameScanner(rej)
    hb = frame_bytes(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    cmd = frame_bytes(mav2.MAVLink_command_long_message(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0))
    broken = bytearray(cmd)
    broken[12] ^= 0xFF  # payload byte: CRC fails
    unknown = bytes([0xFD, 4, 0, 0, 0, 255, 190, 0x60, 0xEA, 0x00]) + b"abcd" + b"\x00\x00"
    cases = [
        (b"\x00\x01\x02hello\xff" + hb, "garbage"),
        (bytes(broken) + hb, "bad_crc"),
        (cmd[:20] + hb, "truncated"),
        (unknown + hb, "unknown_msgid"),
        (bytes([0xFD, 9, 0x80]) + hb, "bad_header"),
    ]
    for data, reason in cases:
        before = rej[reason]
        msgs = sc.feed(data, datagram=True)
        assert [m.get_type() for m in msgs] == ["HEARTBEAT"], reason
        assert rej[reason] > before, reason
    rng = np.random.default_rng(1)
    for _ in range(300):  # fuzz: never raises
        sc.feed(
            rng.integers(0, 256, int(rng.integers(0, 300))).astype(np.uint8).tobytes(),
            datagram=bool(rng.integers(0, 2)),
        )
    # stream mode: frames split at any point
    rej2: Counter = Counter()
    st = ml.FrameScanner(rej2)
    data = b"junk" + hb + cmd + bytes(broken) + hb
    got = []
    for k in range(0, len(data), 5):
        got += [m.get_type() for m in st.feed(data[k : k + 5], datagram=False)]
    assert got == ["HEARTBEAT", "COMMAND_LONG", "HEARTBEAT"]
    assert rej2["garbage"] >= 1 and rej2["bad_crc"] == 1


def test_bad_input_rejected_counted_and_vehicle_keeps_flying(rigs):
    r = rigs()
    r.hover()
    link = r.link()
    c = r.clients[0]
    cmd = r.server.commanders[0]
    hold = r.server.swarm.state.pos[0].copy()
    hb = frame_bytes(mav2.MAVLink_heartbeat_message(6, 8, 0, 0, 0, 3))
    arm_cmd = frame_bytes(mav2.MAVLink_command_long_message(1, 1, 400, 0, 0, 21196, 0, 0, 0, 0, 0))
    broken = bytearray(arm_cmd)
    broken[14] ^= 0x55
    hbs = link.stats["rx_heartbeats"]
    c.write(b"\xde\xad\xbe\xef garbage \x00\xff" + hb)  # garbage, then a valid HEARTBEAT
    c.write(bytes(broken) + hb)  # CRC-broken force-disarm: must not act
    c.write(arm_cmd[:15])  # truncated
    c.write(bytes([0xFD, 2, 0, 0, 9, 255, 190, 0x10, 0x27, 0x00, 1, 2, 0, 0]) + hb)  # unknown
    rng = np.random.default_rng(7)
    for _ in range(50):
        c.write(rng.integers(0, 256, 64).astype(np.uint8).tobytes())
    r.step(0.2)
    assert link.stats["rx_heartbeats"] >= hbs + 3  # the valid frames after the bad ones
    for reason in ("garbage", "bad_crc", "truncated", "unknown_msgid"):
        assert link.rejected[reason] >= 1, reason
    assert cmd.armed  # the broken disarm did nothing
    # bad setpoints: each rejected by reason, the vehicle keeps holding
    r.position_target(MASK_POS, pos=(NAN, 0.0, -2.5))
    r.position_target(MASK_VEL, vel=(100.0, 0.0, 0.0))
    r.position_target(MASK_POS, pos=(0.0, 0.0, -2.5), frame=12)
    r.position_target(MASK_ACC | 512, acc=(1.0, 0.0, 0.0))
    c.mav.set_attitude_target_send(0, 1, 1, 0, [2.0, 0.0, 0.0, 0.0], 0, 0, 0, 0.5)
    c.mav.set_attitude_target_send(0, 1, 1, 0, [1.0, 0.0, 0.0, 0.0], 0, 0, 0, 1.7)
    r.position_target(MASK_POS, pos=(1e9, 0.0, -2.5))
    r.step(2.0)
    for reason, n in (
        ("setpoint_not_finite", 1),
        ("setpoint_out_of_range", 3),
        ("unsupported_frame", 1),
        ("force_not_supported", 1),
        ("setpoint_bad_quaternion", 1),
    ):
        assert link.rejected[reason] == n, reason
    assert cmd.mode == Mode.HOLD
    assert np.allclose(r.server.swarm.state.pos[0], hold, atol=0.1)
    # a STATUSTEXT told the client (rate limited)
    assert any("SET_POSITION_TARGET" in m.text for _, m in r.received(type="STATUSTEXT"))
    # still answers and still flies: offboard with a good stream, bad ones interleaved
    assert r.command(512, ml.ID_AUTOPILOT_VERSION).result == ACCEPTED
    good = (3.0, 0.0, -3.0)

    def mixed():
        r.position_target(MASK_POS, pos=good)
        r.position_target(MASK_POS, pos=(NAN, NAN, NAN))
        c.write(b"\xfd\x10garbage")

    r.step(0.3, every=(0.05, mixed))
    assert r.command(176, 1, 6).result == ACCEPTED
    r.step(8.0, every=(0.05, mixed))
    assert cmd.mode == Mode.OFFBOARD
    assert np.allclose(r.server.swarm.state.pos[0], r.server.start_enu[0] + [0, 3.0, 3.0], atol=0.2)
    assert sum(link.rejected.values()) > 100  # the status line total
    assert "rej" in r.server.status_line()


# ==========================================================================================
# run file, collisions, shutdown
# ==========================================================================================
def test_run_file_and_collisions(tmp_path, rigs):
    sc = scenario_from_dict(
        {
            "name": "collide",
            "formation": {"slots_m": [[0, 0, 0], [3, 0, 0]]},
            "vehicles": {"initial_positions_m": [[0.0, 0.0, 5.0], [0.3, 0.0, 5.0]]},
            "trajectory": {"kind": "line", "start_m": [0, 0, 5], "velocity_mps": [0, 0, 0]},
            "obstacles": [
                {
                    "name": "ball",
                    "shape": "sphere",
                    "radius_m": 1.0,
                    "position_m": [6.0, 0.0, 0.5],
                    "velocity_mps": [-4.0, 0.0, 0.0],
                }
            ],
        }
    )
    r = rigs(n=2, scenario=sc, out_dir=tmp_path)
    r.step(2.5)
    socks = [lk.sock for ep in r.server.endpoints for lk in ep.links]
    assert r.server.close() == tmp_path / "sim_run.npz"
    assert socks and all(s.fileno() == -1 for s in socks)  # sockets closed
    d = np.load(tmp_path / "sim_run.npz")
    k = d["t_s"].size
    assert k == pytest.approx(2.5 * 50, abs=3)
    assert d["position_enu_m"].shape == (k, 2, 3) and d["quaternion_wxyz"].shape == (k, 2, 4)
    assert d["armed"].shape == (k, 2) and d["custom_mode"][0, 0] == HOLD
    assert d["obstacle_position_enu_m"].shape == (k, 1, 3)
    assert np.all(np.diff(d["wall_time_s"]) >= 0)
    assert list(d["sysid"]) == [1, 2] and d["local_origin_enu_m"].shape == (2, 3)
    kinds = list(zip(d["collision_kind"], d["collision_a"], d["collision_b"], strict=True))
    assert ("vehicle", 0, 1) in kinds  # 0.3 m apart < two arm lengths, from the start
    assert ("obstacle", 0, 0) in kinds or ("obstacle", 1, 0) in kinds  # the ball rolls by
    assert np.all(d["collision_t_s"] >= 0)
    stats = json.loads(str(d["link_stats_json"]))
    assert stats[0]["api"]["stats"]["tx_messages"] > 100


def test_detections_published_on_the_bus(rigs):
    """The simulated sensor's detections reach a SwarmBus subscriber (vehicle_id = index)."""
    from companion.bus import BusConfig, SwarmBus
    from sim_bridge.server import ZenohDetectionPublisher

    endpoint = f"tcp/127.0.0.1:{free_port_block(1, socket.SOCK_STREAM)}"
    sc = scenario_from_dict(
        {
            "formation": {"slots_m": [[0, 0, 0], [3, 0, 0]]},
            "vehicles": {"initial_positions_m": [[0.0, 0.0, 5.0], [30.0, 0.0, 5.0]]},
            "trajectory": {"kind": "line", "start_m": [0, 0, 5], "velocity_mps": [0, 0, 0]},
            "sensing": {"noise_std_m": 0.0, "rate_hz": 20.0},
            "obstacles": [{"shape": "sphere", "radius_m": 1.0, "position_m": [5.0, 0.0, 1.0]}],
        }
    )
    pub = ZenohDetectionPublisher("simtest", listen=[endpoint])
    sub = None
    try:
        sub = SwarmBus(BusConfig(swarm="simtest", connect=[endpoint]))
        got: list = []
        sub.subscribe_detections(got.append)
        r = rigs(n=2, scenario=sc)
        r.server.publisher = pub
        for _ in range(40):  # the subscription propagates within a few hundred ms (wall)
            r.step(0.2)
            time.sleep(0.05)
            if got:
                break
        r.step(1.0)
        time.sleep(0.3)
        assert got, "no detections arrived"
        by_vehicle = {}
        for b in got:
            by_vehicle.setdefault(b.vehicle_id, []).append(b)
        # the companions' ids (0-based vehicle index); vehicle 1 is 30 m away, outside its 10 m
        # sensor: it still publishes, empty batches (the sensor's heartbeat)
        assert set(by_vehicle) == {0, 1}
        assert all(len(b) == 0 for b in by_vehicle[1])
        seen = by_vehicle[0]
        assert all(len(b) for b in seen)
        assert r.server.detections_published >= len(got)
        assert r.server.detection_batches_nonempty >= len(seen)
        assert np.allclose(seen[-1].position_enu_m[0], [5.0, 0.0, 1.0])
        assert seen[-1].t_s == pytest.approx(r.server.swarm_time(r.t), abs=0.2)  # the swarm clock
    finally:
        if sub is not None:
            sub.close()
        pub.close()


def test_snapshot_kernel_matches_frames():
    """The compiled telemetry kernel agrees with companion.frames' array functions."""
    from companion.guidance.rotations import quat_normalize
    from sim_bridge.commander import Commander

    rng = np.random.default_rng(3)
    n = 5
    x = np.zeros((n, 17))
    x[:, 0:3] = rng.uniform(-500, 500, (n, 3))
    x[:, 3:6] = rng.uniform(-10, 10, (n, 3))
    x[:, 6:10] = quat_normalize(rng.normal(size=(n, 4)))
    x[:, 10:13] = rng.uniform(-2, 2, (n, 3))
    origins = rng.uniform(-50, 50, (n, 3))
    homes = origins + rng.uniform(-1, 1, (n, 3))
    proj = frames.MapProjection(47.397742, 8.545594, 488.0)
    snaps = tl.SnapshotBuilder(proj, origins).build(
        12.345, x, np.full(n, 0.5), homes, [Commander() for _ in range(n)]
    )
    q_ned = frames.quat_enu_flu_to_ned_frd(x[:, 6:10])
    eul = frames.euler_from_quat_ned_frd(q_ned)
    ned = frames.enu_to_ned(x[:, 0:3] - origins)
    geo = proj.enu_to_geodetic(x[:, 0:3])
    for k, s in enumerate(snaps):
        f, i = s.f, s.i
        assert np.allclose([f[tl.F_ROLL], f[tl.F_PITCH], f[tl.F_YAW]], eul[k], atol=1e-9)
        assert np.allclose([f[tl.F_QW], f[tl.F_QX], f[tl.F_QY], f[tl.F_QZ]], q_ned[k])
        assert np.allclose([f[tl.F_P], f[tl.F_Q], f[tl.F_R]], frames.rates_flu_to_frd(x[k, 10:13]))
        assert np.allclose([f[tl.F_X], f[tl.F_Y], f[tl.F_Z]], ned[k])
        assert np.allclose([f[tl.F_VX], f[tl.F_VY], f[tl.F_VZ]], frames.enu_to_ned(x[k, 3:6]))
        assert i[tl.I_LAT_E7] == round(geo[k, 0] * 1e7) and i[tl.I_LON_E7] == round(geo[k, 1] * 1e7)
        assert i[tl.I_ALT_MM] == round(geo[k, 2] * 1e3)
        assert np.allclose(
            [f[tl.F_HOME_X], f[tl.F_HOME_Y], f[tl.F_HOME_Z]],
            frames.enu_to_ned(homes[k] - origins[k]),
        )
        assert s.time_boot_ms == 12345 and i[tl.I_THROTTLE_PCT] == 50

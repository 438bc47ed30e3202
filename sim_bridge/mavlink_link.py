"""MAVLink 2 endpoints of the simulated vehicles, as PX4 SITL (or ArduCopter SITL) presents them.

Here: the endpoints (commands, parameters, dispatch) and their links (UDP, TCP). Beside it:
:mod:`sim_bridge.mavlink_framing` (robust framing and bad-input accounting),
:mod:`sim_bridge.telemetry` (the telemetry snapshot and the per-message encoders) and
:mod:`sim_bridge.setpoint_decode` (setpoint messages to the flight stack's setpoints).

One :class:`VehicleEndpoint` per vehicle (system id ``index + 1``, component 1) is the handler
shared by all of that vehicle's links; each link is its own MAVLink channel (own sequence
numbers, own stream rates, own parser), exactly as PX4 runs one ``mavlink`` instance per link:

- :class:`UdpLink` ``"api"`` (PX4's onboard/offboard link): sends to ``127.0.0.1:14540+i``
  (clients listen there with ``udpin``), bound locally to ``14580+i``; onboard stream rates;
- :class:`UdpLink` ``"gcs"``: sends to ``127.0.0.1:14550`` (QGroundControl), bound to
  ``18570+i``; PX4 "normal" stream rates;
- :class:`TcpListener` (optional, ``tcpin``-style): each accepted client is a :class:`TcpLink`
  with onboard rates.

A UDP link replies to whichever address last sent to it (until then: its default remote).
Telemetry is pushed unprompted; several messages due in the same simulator chunk go out in one
datagram (PX4 buffers a loop's messages into one datagram as well).

Frames: the simulator is ENU/FLU inside; every conversion to NED/FRD goes through
:mod:`companion.frames`. Local NED positions are relative to the vehicle's *local origin*
(PX4: where the vehicle booted; see :mod:`sim_bridge.server`), GPS positions come from the
shared ENU frame through the home :class:`~companion.frames.MapProjection`.

Failsafes and fault injection (:mod:`sim_bridge.failsafe`, :class:`~sim_bridge.commander.
Commander`): the commander's STATUSTEXTs go out on every link; SYS_STATUS carries the battery
(remaining %, voltage; current -1 as PX4 SITL) and clears a health bit as PX4's health report
does: GPS while the GPS is lost, XY_POSITION_CONTROL while the position estimate is invalid,
BATTERY from the low warning on, PREARM_CHECK in all three cases (from the critical battery
level on); BATTERY_STATUS adds the cells and ``charge_state`` (OK 1, LOW 2, CRITICAL 3,
EMERGENCY 4). Without a valid position estimate LOCAL_POSITION_NED and GLOBAL_POSITION_INT
stop (PX4 streams them only while valid), without GPS GPS_RAW_INT stops. HEARTBEATs of type GCS
(PX4) or from ``SYSID_MYGCS`` (ArduPilot) feed the GCS-link failsafe. MAV_CMD_INJECT_FAILURE
(PX4 only; ArduPilot answers UNSUPPORTED as ArduPilot does): DENIED unless ``SYS_FAILURE_EN``
is 1; GPS, distance sensor (the obstacle sensor) and battery as the commander simulates them;
MAVLink signal OFF, instance 0 (all): drops every message the vehicle receives (except
MAV_CMD_INJECT_FAILURE, so that OK can restore it), so offboard setpoints and GCS HEARTBEATs
stop arriving; instance k >= 1 (the simulator's own reading of PX4's instance number): the
vehicle's k-th link (1 the companion's, 2 the GCS's, in the order the simulator opens them)
goes silent both ways, as a radio out of range, until OK (sent over another link); RC signal:
UNSUPPORTED (the simulator has no RC).

Bad input never stops the simulator: every byte goes through :class:`FrameScanner`
(resynchronises after garbage, truncated or CRC-broken frames; a valid frame right after
garbage is still parsed), every decoded message is checked, and each rejection is counted by
reason in the link's :attr:`Link.rejected` counter (and, rate limited, reported in a
STATUSTEXT and the log). Setpoints that fail are dropped; the vehicle keeps its last good one.
"""

from __future__ import annotations

import errno
import logging
import math
import os
import socket
import struct
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # for any mavutil import after us: MAVLink 2 framing

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (after MAVLINK20)

from companion.mavconst import (  # noqa: E402
    px4_main_sub,
)
from companion.mavparam import decode_param_value, encode_param_value  # noqa: E402
from companion.mavsign import (  # noqa: E402
    UNSIGNED_OK,
    Verifier,
    configure_sender,
    keep_timestamp,
)
from sim_bridge.commander import AckResult, Commander, FailureType, FailureUnit  # noqa: E402
from sim_bridge.flight_stack import (  # noqa: E402
    ControllerSetpoint,
)
from sim_bridge.mavlink_framing import (  # noqa: E402
    FrameScanner,
)
from sim_bridge.params import ParamError, ParamType, SimParams  # noqa: E402
from sim_bridge.setpoint_decode import (  # noqa: E402
    attitude_target_to_setpoint,
    position_target_to_setpoint,
    setpoint_reject_reason,
)
from sim_bridge.telemetry import (  # noqa: E402
    ENCODERS,
    I_HOME_ALT_MM,
    ID_ALTITUDE,
    ID_ATTITUDE,
    ID_ATTITUDE_QUATERNION,
    ID_AUTOPILOT_VERSION,
    ID_BATTERY_STATUS,
    ID_EXTENDED_SYS_STATE,
    ID_GLOBAL_POSITION_INT,
    ID_GPS_GLOBAL_ORIGIN,
    ID_GPS_RAW_INT,
    ID_HEARTBEAT,
    ID_HOME_POSITION,
    ID_LOCAL_POSITION_NED,
    ID_PROTOCOL_VERSION,
    ID_SYS_STATUS,
    ID_SYSTEM_TIME,
    ID_VFR_HUD,
    TelemetrySnapshot,
    _raw_frame,
)

log = logging.getLogger(__name__)

MAV = mavlink2
COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1
GCS_BROADCAST = 0

# --- commands ----------------------------------------------------------------------------
CMD_NAV_RETURN_TO_LAUNCH = 20
CMD_NAV_LAND = 21
CMD_NAV_TAKEOFF = 22
CMD_DO_SET_MODE = 176
CMD_COMPONENT_ARM_DISARM = 400
CMD_GET_HOME_POSITION = 410
CMD_GET_MESSAGE_INTERVAL = 510
CMD_SET_MESSAGE_INTERVAL = 511
CMD_REQUEST_MESSAGE = 512
CMD_REQUEST_PROTOCOL_VERSION = 519
CMD_REQUEST_AUTOPILOT_CAPABILITIES = 520
CMD_INJECT_FAILURE = 420
ARM_FORCE_MAGIC = 21196

# --- AUTOPILOT_VERSION capabilities (MAV_PROTOCOL_CAPABILITY) ------------------------------
CAP_PARAM_FLOAT = 2
CAP_MISSION_INT = 4
CAP_COMMAND_INT = 8
CAP_PARAM_ENCODE_BYTEWISE = 16
CAP_SET_ATTITUDE_TARGET = 64
CAP_SET_POSITION_TARGET_LOCAL_NED = 128
CAP_MAVLINK2 = 8192
CAP_PARAM_ENCODE_C_CAST = 131072
CAPABILITIES_COMMON = (
    CAP_PARAM_FLOAT
    | CAP_MISSION_INT
    | CAP_COMMAND_INT
    | CAP_SET_ATTITUDE_TARGET
    | CAP_SET_POSITION_TARGET_LOCAL_NED
    | CAP_MAVLINK2
)
#: PX4 v1.14.0 release as PX4 encodes it (major << 24 | minor << 16 | patch << 8 | 255);
#: ArduCopter 4.5.0 official.
FLIGHT_SW_VERSION = {
    "px4": (1 << 24) | (14 << 16) | (0 << 8) | 255,
    "ardupilot": (4 << 24) | (5 << 16) | (0 << 8) | 255,
}


SEVERITY_CRITICAL = 2
#: ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET thrust is thrust, not a climb rate.
GUID_OPTIONS_THRUST_AS_THRUST = 8
SEVERITY_WARNING = 4
SEVERITY_INFO = 6

#: Default stream rates (Hz) per link mode: PX4 ``configure_streams_to_default`` for
#: ``MAVLINK_MODE_ONBOARD`` (API link) and ``MAVLINK_MODE_NORMAL`` (GCS link), restricted to the
#: messages the simulator produces. GPS_RAW_INT: PX4 onboard sends every GPS update (5 Hz
#: here). ATTITUDE at PX4's 100 Hz (the simulator's loop keeps the average rate; lower it with
#: the server's ``--stream ATTITUDE=50`` to save CPU). At most one message per stream per chunk.
STREAM_RATES_HZ: dict[str, dict[int, float]] = {
    "onboard": {
        ID_HEARTBEAT: 1.0,
        ID_SYS_STATUS: 5.0,
        ID_SYSTEM_TIME: 1.0,
        ID_ATTITUDE: 100.0,
        ID_ATTITUDE_QUATERNION: 50.0,
        ID_LOCAL_POSITION_NED: 30.0,
        ID_GLOBAL_POSITION_INT: 50.0,
        ID_EXTENDED_SYS_STATE: 5.0,
        ID_HOME_POSITION: 0.5,
        ID_BATTERY_STATUS: 0.5,
        ID_GPS_RAW_INT: 5.0,
        ID_VFR_HUD: 10.0,
        ID_ALTITUDE: 10.0,
        ID_GPS_GLOBAL_ORIGIN: 1.0,
    },
    "normal": {
        ID_HEARTBEAT: 1.0,
        ID_SYS_STATUS: 1.0,
        ID_SYSTEM_TIME: 1.0,
        ID_ATTITUDE: 15.0,
        ID_ATTITUDE_QUATERNION: 10.0,
        ID_LOCAL_POSITION_NED: 1.0,
        ID_GLOBAL_POSITION_INT: 5.0,
        ID_EXTENDED_SYS_STATE: 1.0,
        ID_HOME_POSITION: 0.5,
        ID_BATTERY_STATUS: 0.5,
        ID_GPS_RAW_INT: 1.0,
        ID_VFR_HUD: 4.0,
        ID_ALTITUDE: 1.0,
        ID_GPS_GLOBAL_ORIGIN: 1.0,
    },
}

#: Streamable messages by name (for stream-rate options).
STREAM_IDS: dict[str, int] = {
    "HEARTBEAT": ID_HEARTBEAT,
    "SYS_STATUS": ID_SYS_STATUS,
    "SYSTEM_TIME": ID_SYSTEM_TIME,
    "ATTITUDE": ID_ATTITUDE,
    "ATTITUDE_QUATERNION": ID_ATTITUDE_QUATERNION,
    "LOCAL_POSITION_NED": ID_LOCAL_POSITION_NED,
    "GLOBAL_POSITION_INT": ID_GLOBAL_POSITION_INT,
    "EXTENDED_SYS_STATE": ID_EXTENDED_SYS_STATE,
    "HOME_POSITION": ID_HOME_POSITION,
    "BATTERY_STATUS": ID_BATTERY_STATUS,
    "GPS_RAW_INT": ID_GPS_RAW_INT,
    "VFR_HUD": ID_VFR_HUD,
    "ALTITUDE": ID_ALTITUDE,
    "GPS_GLOBAL_ORIGIN": ID_GPS_GLOBAL_ORIGIN,
}

#: Largest UDP payload the links send (several MAVLink frames per datagram up to this).
UDP_PAYLOAD_MAX = 1400
#: PARAM_VALUE messages sent per chunk while answering PARAM_REQUEST_LIST.
PARAM_LIST_BURST = 8
#: Unsent TCP bytes kept per client before dropping (a client that stopped reading).
TCP_BACKLOG_MAX = 512 * 1024
#: A STATUSTEXT about the same rejection reason at most this often per link, s (sim time).
STATUSTEXT_PERIOD_S = 1.0


# ==========================================================================================
# The vehicle-side handler
# ==========================================================================================
class VehicleSim(Protocol):
    """What an endpoint needs from the simulator (implemented by :mod:`sim_bridge.server`)."""

    def now_s(self) -> float:
        """Simulated time, s."""
        ...

    def snapshot(self, index: int) -> TelemetrySnapshot:
        """Telemetry of vehicle ``index`` at the current instant (cached per chunk)."""
        ...

    def pose_enu(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """``(position_enu_m (3,), quat_enu_flu (4,))`` of vehicle ``index`` now."""
        ...

    def origin_enu(self, index: int) -> np.ndarray:
        """Vehicle ``index``'s local-frame origin in the shared ENU frame, m."""
        ...


@dataclass
class _Stream:
    msg_id: int
    default_interval_s: float  # 0: not streamed by default
    interval_s: float  # 0: disabled
    next_due: float = 0.0


class VehicleEndpoint:
    """All of one vehicle's MAVLink: the handler its links share (see the module docstring).

    ``commander`` and ``params`` belong to the vehicle; ``sim`` gives the time, the telemetry
    snapshot and the pose. System id ``index + 1``, component 1.
    """

    def __init__(
        self,
        index: int,
        commander: Commander,
        params: SimParams,
        sim: VehicleSim,
        stream_rates: dict[str, dict[int, float]] | None = None,
        signing_key: bytes | None = None,
    ) -> None:
        self.index = index
        self.sysid = index + 1
        self.compid = COMPONENT_ID
        self.commander = commander
        self.params = params
        self.sim = sim
        self.flavour = params.flavour
        self._px4 = self.flavour == "px4"
        #: Default stream rates (Hz) per link mode: PX4's, with ``stream_rates`` overrides
        #: (``{mode: {msg_id: hz}}``; 0 Hz: not streamed).
        self.stream_rates: dict[str, dict[int, float]] = {}
        for mode, rates in STREAM_RATES_HZ.items():
            merged = {**rates, **(stream_rates or {}).get(mode, {})}
            self.stream_rates[mode] = {k: v for k, v in merged.items() if v > 0}
        self.links: list[Link] = []
        self.listeners: list[TcpListener] = []
        #: Incremented whenever a link or listener is added or removed (for select sets).
        self.version = 0
        #: Rejections counted by TCP links that have gone away.
        self.closed_rejected: Counter = Counter()
        self._handlers: dict[int, Callable[[Link, Any], None]] = {
            MAV.MAVLINK_MSG_ID_HEARTBEAT: self._on_heartbeat,
            MAV.MAVLINK_MSG_ID_COMMAND_LONG: self._on_command_long,
            MAV.MAVLINK_MSG_ID_COMMAND_INT: self._on_command_int,
            MAV.MAVLINK_MSG_ID_SET_MODE: self._on_set_mode,
            MAV.MAVLINK_MSG_ID_SET_POSITION_TARGET_LOCAL_NED: self._on_position_target,
            MAV.MAVLINK_MSG_ID_SET_ATTITUDE_TARGET: self._on_attitude_target,
            MAV.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: self._on_param_request_list,
            MAV.MAVLINK_MSG_ID_PARAM_REQUEST_READ: self._on_param_request_read,
            MAV.MAVLINK_MSG_ID_PARAM_SET: self._on_param_set,
            MAV.MAVLINK_MSG_ID_TIMESYNC: self._on_timesync,
            MAV.MAVLINK_MSG_ID_PING: self._on_ping,
            MAV.MAVLINK_MSG_ID_STATUSTEXT: self._on_statustext,
            MAV.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: self._on_mission_request_list,
            MAV.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: self._on_mission_clear_all,
            MAV.MAVLINK_MSG_ID_MISSION_COUNT: self._on_mission_count,
        }
        self._commands: dict[int, Callable[[Link, Any, _Cmd], int]] = {
            CMD_COMPONENT_ARM_DISARM: self._cmd_arm_disarm,
            CMD_NAV_TAKEOFF: self._cmd_takeoff,
            CMD_NAV_LAND: self._cmd_land,
            CMD_NAV_RETURN_TO_LAUNCH: self._cmd_rtl,
            CMD_DO_SET_MODE: self._cmd_set_mode,
            CMD_SET_MESSAGE_INTERVAL: self._cmd_set_message_interval,
            CMD_GET_MESSAGE_INTERVAL: self._cmd_get_message_interval,
            CMD_REQUEST_MESSAGE: self._cmd_request_message,
            CMD_REQUEST_AUTOPILOT_CAPABILITIES: self._cmd_autopilot_capabilities,
            CMD_REQUEST_PROTOCOL_VERSION: self._cmd_protocol_version,
            CMD_GET_HOME_POSITION: self._cmd_get_home_position,
            CMD_INJECT_FAILURE: self._cmd_inject_failure,
        }
        #: MAVLink signal loss injected: every received message but MAV_CMD_INJECT_FAILURE
        #: is dropped (counted in each link's ``stats["rx_blocked"]``).
        self.mavlink_blocked = False
        #: MAVLink 2 signing (companion.mavsign): with a key every link signs what it sends
        #: and drops what is not signed with it (but what the autopilot takes unsigned), as
        #: PX4 with MAV_SIGN_CFG 2 (the simulator has no USB link) and ArduPilot do; one
        #: stream table for all its links. SETUP_SIGNING (signed, or while signing is off)
        #: replaces the key, all zeros turns signing off.
        self.verifier = Verifier(signing_key, UNSIGNED_OK[self.flavour], clock=time.time)
        self._handlers[MAV.MAVLINK_MSG_ID_SETUP_SIGNING] = self._on_setup_signing
        self._links_made = 0

    # --- links ---------------------------------------------------------------------------
    def add_udp_link(
        self, name: str, mode: str, bind: tuple[str, int], remote: tuple[str, int]
    ) -> UdpLink:
        link = UdpLink(self, name, mode, bind, remote)
        self.links.append(link)
        self.version += 1
        return link

    def add_tcp_listener(self, bind: tuple[str, int]) -> TcpListener:
        lst = TcpListener(self, bind)
        self.listeners.append(lst)
        self.version += 1
        return lst

    def remove_link(self, link: Link) -> None:
        if link in self.links:
            self.links.remove(link)
            self.version += 1
        link.close()

    def selectables(self) -> list[tuple[socket.socket, Callable[[], None]]]:
        """Sockets to wait on, each with the callable that services it."""
        out = [(lk.sock, lk.poll) for lk in self.links]
        out += [(ls.sock, ls.poll) for ls in self.listeners]
        return out

    def poll(self) -> None:
        """Receive and handle everything waiting on every link (non-blocking)."""
        for ls in self.listeners:
            ls.poll()
        for lk in list(self.links):
            lk.poll()

    def service(self, t_s: float) -> None:
        """Send the commander's STATUSTEXTs, the streams due at ``t_s`` and pending parameter
        lists, then flush."""
        texts = self.commander.pop_messages()
        for severity, text in texts:
            level = logging.WARNING if severity <= SEVERITY_WARNING else logging.INFO
            log.log(level, "vehicle %d: %s", self.sysid, text)
        for lk in list(self.links):
            for severity, text in texts:
                lk.send(lk.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))
            lk.service(t_s)
            lk.flush()

    def close(self) -> None:
        for lk in list(self.links):
            lk.close()
        for ls in self.listeners:
            ls.close()
        self.links.clear()
        self.listeners.clear()
        self.version += 1

    def rejected_total(self) -> Counter:
        total: Counter = Counter()
        for lk in self.links:
            total.update(lk.rejected)
        total.update(self.closed_rejected)
        return total

    # --- dispatch ------------------------------------------------------------------------
    def handle(self, link: Link, msg: Any) -> None:
        """One decoded message from ``link`` (never raises)."""
        link.stats["rx_messages"] += 1
        if link.cut or (self.mavlink_blocked and not self._is_inject_failure(msg)):
            link.stats["rx_blocked"] += 1
            return
        if self.verifier.on and (why := self.verifier.check(msg.get_msgbuf())) is not None:
            link.reject(f"signing_{why}", msg.get_type())
            return
        h = self._handlers.get(msg.get_msgId())
        if h is None:
            link.stats["rx_unhandled"] += 1
            return
        try:
            h(link, msg)
        except Exception as exc:  # noqa: BLE001 - the boundary: bad input never stops the sim
            link.reject("handler_error", f"{msg.get_type()}: {exc}")
            log.exception("vehicle %d: error handling %s", self.sysid, msg.get_type())

    def next_link_id(self) -> int:
        """The signing link id of a new link (its order among the vehicle's links)."""
        self._links_made += 1
        return (self._links_made - 1) & 0xFF

    def _on_setup_signing(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            return
        key = bytes(msg.secret_key)
        self.verifier.set_key(key)
        for lk in self.links:
            lk.sign_with(self.verifier.key, msg.initial_timestamp)
        state = "on" if self.verifier.on else "off"
        log.warning("vehicle %d: MAVLink signing %s (SETUP_SIGNING on %s)", self.sysid, state,
                    link.name)  # fmt: skip
        link.statustext(f"MAVLink signing {state}", SEVERITY_WARNING if not self.verifier.on
                        else 6)  # fmt: skip

    def _for_me(self, target_system: int, target_component: int | None = None) -> bool:
        if target_system not in (0, self.sysid):
            return False
        return target_component is None or target_component in (0, self.compid)

    # --- simple messages -----------------------------------------------------------------
    def _on_heartbeat(self, link: Link, msg: Any) -> None:
        link.stats["rx_heartbeats"] += 1
        self.commander.on_heartbeat(self.sim.now_s(), msg.get_srcSystem(), msg.type)

    @staticmethod
    def _is_inject_failure(msg: Any) -> bool:
        return (
            msg.get_msgId()
            in (
                MAV.MAVLINK_MSG_ID_COMMAND_LONG,
                MAV.MAVLINK_MSG_ID_COMMAND_INT,
            )
            and getattr(msg, "command", None) == CMD_INJECT_FAILURE
        )

    def _on_timesync(self, link: Link, msg: Any) -> None:
        if msg.tc1 == 0:  # a request: answer with our time, echo theirs
            link.send(link.mav.timesync_encode(int(self.sim.now_s() * 1e9), msg.ts1))

    def _on_ping(self, link: Link, msg: Any) -> None:
        if msg.target_system == 0 and msg.target_component == 0:  # a request
            link.send(
                link.mav.ping_encode(
                    msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                )
            )

    def _on_statustext(self, link: Link, msg: Any) -> None:
        """Forward another component's STATUSTEXT (a companion telling the pilot why) to the
        other links, as PX4 forwards between its links with MAV_x_FORWARD on (SITL's GCS and
        onboard links) and ArduPilot routes: QGroundControl shows it."""
        if msg.get_srcSystem() == self.sysid and msg.get_srcComponent() == self.compid:
            return
        for other in self.links:
            if other is not link:
                other.write(msg.get_msgbuf())
        link.stats["forwarded"] += 1

    def _on_mission_request_list(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        link.send(
            link.mav.mission_count_encode(
                msg.get_srcSystem(), msg.get_srcComponent(), 0, msg.mission_type
            )
        )

    def _on_mission_clear_all(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        link.send(
            link.mav.mission_ack_encode(
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                MAV.MAV_MISSION_ACCEPTED,
                msg.mission_type,
            )
        )

    def _on_mission_count(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        link.reject("mission_upload_unsupported")
        link.send(
            link.mav.mission_ack_encode(
                msg.get_srcSystem(),
                msg.get_srcComponent(),
                MAV.MAV_MISSION_UNSUPPORTED,
                msg.mission_type,
            )
        )

    # --- commands ------------------------------------------------------------------------
    def _on_command_long(self, link: Link, msg: Any) -> None:
        cmd = _Cmd(
            msg.command,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.param5,
            msg.param6,
            msg.param7,
            None,
        )
        self._command(link, msg, cmd)

    def _on_command_int(self, link: Link, msg: Any) -> None:
        cmd = _Cmd(
            msg.command,
            msg.param1,
            msg.param2,
            msg.param3,
            msg.param4,
            msg.x * 1e-7,
            msg.y * 1e-7,
            float(msg.z),
            msg.frame,
        )
        self._command(link, msg, cmd)

    def _command(self, link: Link, msg: Any, cmd: _Cmd) -> None:
        if msg.target_system not in (0, self.sysid):
            link.reject("wrong_target")  # another vehicle's command: no effect, no ack
            return
        if msg.target_component not in (0, self.compid):
            self._ack(link, msg, cmd.command, MAV.MAV_RESULT_FAILED)  # PX4: target not ok
            link.reject("wrong_component")
            return
        link.stats["rx_commands"] += 1
        handler = self._commands.get(cmd.command)
        if handler is None:
            link.reject("unsupported_command")
            self._ack(link, msg, cmd.command, MAV.MAV_RESULT_UNSUPPORTED)
            return
        before = self.commander.rejected_commands
        result = int(handler(link, msg, cmd))
        if result != MAV.MAV_RESULT_ACCEPTED and self.commander.rejected_commands > before:
            link.statustext(
                f"cmd {cmd.command}: {self.commander.last_reject_reason}",
                SEVERITY_WARNING,
                key=f"cmd{cmd.command}",
            )
        self._ack(link, msg, cmd.command, result)

    def _ack(self, link: Link, msg: Any, command: int, result: int) -> None:
        link.send(
            link.mav.command_ack_encode(
                command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _cmd_arm_disarm(self, link: Link, msg: Any, c: _Cmd) -> int:
        t = self.sim.now_s()
        force = _finite(c.p2) and int(round(c.p2)) == ARM_FORCE_MAGIC
        if c.p1 == 1.0:
            return self.commander.arm(t, force=force)
        if c.p1 == 0.0:
            return self.commander.disarm(t, force=force)
        return MAV.MAV_RESULT_DENIED if self._px4 else MAV.MAV_RESULT_FAILED

    def _cmd_takeoff(self, link: Link, msg: Any, c: _Cmd) -> int:
        t = self.sim.now_s()
        if not self._px4:  # ArduCopter: param7 = altitude above home, m (0 = unset)
            return self.commander.takeoff(t, c.p7 if _finite(c.p7) else None)
        # PX4: param7 is AMSL; unset (NaN) or below home + MIS_TAKEOFF_ALT: MIS_TAKEOFF_ALT
        alt = None
        if _finite(c.p7):
            home_amsl = self.sim.snapshot(self.index).i[I_HOME_ALT_MM] * 1e-3
            rel = c.p7 - home_amsl
            if rel >= float(self.params["MIS_TAKEOFF_ALT"]):
                alt = rel
            else:
                link.statustext("Using minimum takeoff altitude", SEVERITY_INFO, key="tkoalt")
        return self.commander.takeoff(t, alt)

    def _cmd_land(self, link: Link, msg: Any, c: _Cmd) -> int:
        return self.commander.land(self.sim.now_s())

    def _cmd_rtl(self, link: Link, msg: Any, c: _Cmd) -> int:
        return self.commander.return_to_launch(self.sim.now_s())

    def _cmd_set_mode(self, link: Link, msg: Any, c: _Cmd) -> int:
        base = int(c.p1) if _finite(c.p1) else 0
        t = self.sim.now_s()
        if not base & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            # PX4 maps bare base-mode flags onto RC or mission modes the simulator cannot run
            return AckResult.TEMPORARILY_REJECTED if self._px4 else AckResult.FAILED
        if self._px4:
            main = int(c.p2) if _finite(c.p2) else 0
            sub = int(c.p3) if _finite(c.p3) else 0
            return self.commander.set_mode_px4(t, main, sub)
        return self.commander.set_mode_ardupilot(t, int(c.p2) if _finite(c.p2) else -1)

    def _on_set_mode(self, link: Link, msg: Any) -> None:
        """SET_MODE (11): PX4 turns it into DO_SET_MODE (acked as command 176); ArduPilot acks
        it as command 11."""
        if msg.target_system not in (0, self.sysid):
            link.reject("wrong_target")
            return
        t = self.sim.now_s()
        if not msg.base_mode & MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            result = int(AckResult.TEMPORARILY_REJECTED if self._px4 else AckResult.FAILED)
        elif self._px4:
            main, sub = px4_main_sub(msg.custom_mode)
            result = int(self.commander.set_mode_px4(t, main, sub))
        else:
            result = int(self.commander.set_mode_ardupilot(t, msg.custom_mode))
        command = CMD_DO_SET_MODE if self._px4 else MAV.MAVLINK_MSG_ID_SET_MODE
        self._ack(link, msg, command, result)

    def _cmd_set_message_interval(self, link: Link, msg: Any, c: _Cmd) -> int:
        msg_id = int(round(c.p1)) if _finite(c.p1) else -1
        interval_us = c.p2 if _finite(c.p2) else 0.0
        if msg_id == ID_HEARTBEAT or msg_id not in ENCODERS:
            link.reject("unsupported_stream")
            return MAV.MAV_RESULT_FAILED
        link.set_interval(msg_id, interval_us, self.sim.now_s())
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_get_message_interval(self, link: Link, msg: Any, c: _Cmd) -> int:
        msg_id = int(round(c.p1)) if _finite(c.p1) else -1
        link.send(link.mav.message_interval_encode(msg_id & 0xFFFF, link.interval_us(msg_id)))
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_request_message(self, link: Link, msg: Any, c: _Cmd) -> int:
        msg_id = int(round(c.p1)) if _finite(c.p1) else -1
        return MAV.MAV_RESULT_ACCEPTED if self.send_message(link, msg_id) else MAV.MAV_RESULT_DENIED

    def _cmd_autopilot_capabilities(self, link: Link, msg: Any, c: _Cmd) -> int:
        self.send_message(link, ID_AUTOPILOT_VERSION)
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_protocol_version(self, link: Link, msg: Any, c: _Cmd) -> int:
        self.send_message(link, ID_PROTOCOL_VERSION)
        return MAV.MAV_RESULT_ACCEPTED

    def _cmd_inject_failure(self, link: Link, msg: Any, c: _Cmd) -> int:
        """MAV_CMD_INJECT_FAILURE (param1 FAILURE_UNIT, param2 FAILURE_TYPE, param3 instance),
        rounded as PX4 does (``param + 0.5``); see the module docstring."""
        if not self._px4:
            link.reject("unsupported_command")
            return MAV.MAV_RESULT_UNSUPPORTED
        if int(self.params["SYS_FAILURE_EN"]) != 1:
            link.reject("failure_injection_disabled")
            return MAV.MAV_RESULT_DENIED
        unit, ftype, instance = (int(v + 0.5) if _finite(v) else -1 for v in (c.p1, c.p2, c.p3))
        if unit == FailureUnit.SYSTEM_MAVLINK_SIGNAL and ftype in (FailureType.OK, FailureType.OFF):
            off = ftype == FailureType.OFF
            if instance == 0:
                self.mavlink_blocked = off
            elif 1 <= instance <= len(self.links):
                self.links[instance - 1].cut = off
            else:
                link.reject("unknown_link_instance", str(instance))
                return MAV.MAV_RESULT_DENIED
            return MAV.MAV_RESULT_ACCEPTED
        return int(self.commander.inject_failure(self.sim.now_s(), unit, ftype, instance))

    def _cmd_get_home_position(self, link: Link, msg: Any, c: _Cmd) -> int:
        self.send_message(link, ID_HOME_POSITION)
        return MAV.MAV_RESULT_ACCEPTED

    def send_message(self, link: Link, msg_id: int) -> bool:
        """Send message ``msg_id`` once on ``link`` (REQUEST_MESSAGE); False if unknown."""
        if msg_id in ENCODERS:
            msg = ENCODERS[msg_id](link.mav, self.sim.snapshot(self.index))
            if msg is None:  # e.g. LOCAL_POSITION_NED without a position estimate
                return False
            link.send(msg)
            return True
        if msg_id == ID_AUTOPILOT_VERSION:
            link.send(self._autopilot_version(link.mav))
            return True
        if msg_id == ID_PROTOCOL_VERSION:
            payload = struct.pack("<HHH8s8s", 200, 100, 200, bytes(8), bytes(8))
            link.send_raw(_raw_frame(link.mav, ID_PROTOCOL_VERSION, 217, payload))
            return True
        return False

    def _autopilot_version(self, mav: MAV.MAVLink) -> Any:
        caps = CAPABILITIES_COMMON | (
            CAP_PARAM_ENCODE_BYTEWISE if self._px4 else CAP_PARAM_ENCODE_C_CAST
        )
        uid = 0x464C4F5753574D00 | self.sysid  # "FLOWSWM" + sysid
        return mav.autopilot_version_encode(
            caps,
            FLIGHT_SW_VERSION[self.flavour],
            0,
            0,
            0,
            bytes(8),
            bytes(8),
            bytes(8),
            0,
            0,
            uid,
            bytes(18),
        )

    # --- parameters ----------------------------------------------------------------------
    def param_value(self, mav: MAV.MAVLink, name: str) -> Any:
        spec = self.params.spec(name)
        value = self.params[name]
        return mav.param_value_encode(
            name.encode("ascii"),
            encode_param_value(value, spec.type, bytewise=self._px4),
            int(spec.type),
            len(self.params),
            self.params.index(name),
        )

    def _on_param_request_list(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        link.param_queue = list(range(len(self.params)))

    def _on_param_request_read(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        try:
            if msg.param_index >= 0:
                name = self.params.name_at(msg.param_index)
            else:
                name = msg.param_id
                self.params.spec(name)
        except ParamError:
            link.reject("unknown_param")  # PX4 does not answer
            return
        link.send(self.param_value(link.mav, name))

    def _on_param_set(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        name = msg.param_id
        if name not in self.params:
            link.reject("unknown_param")
            link.statustext(f"[pm] unknown param: {name}", SEVERITY_INFO, key="pmunknown")
            return
        spec = self.params.spec(name)
        if self._px4:
            if msg.param_type != int(spec.type):  # PX4: no echo on a type mismatch
                link.reject("param_type_mismatch")
                link.statustext(
                    f"[pm] param types mismatch param: {name}", SEVERITY_CRITICAL, key="pmtype"
                )
                return
            value = decode_param_value(msg.param_value, spec.type, bytewise=True)
        else:  # ArduPilot casts whatever arrives to its own type
            value = msg.param_value
            if spec.type != ParamType.REAL32 and math.isfinite(value):
                value = int(round(value))
        try:
            self.params.set(name, value)
        except ParamError as exc:
            link.reject("param_rejected", str(exc))
        link.send(self.param_value(link.mav, name))  # the stored value (unchanged if refused)

    # --- setpoints -----------------------------------------------------------------------
    def _on_position_target(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        pos, quat = self.sim.pose_enu(self.index)
        sp, reason = position_target_to_setpoint(
            msg.coordinate_frame,
            msg.type_mask,
            (msg.x, msg.y, msg.z),
            (msg.vx, msg.vy, msg.vz),
            (msg.afx, msg.afy, msg.afz),
            msg.yaw,
            msg.yaw_rate,
            flavour=self.flavour,
            origin_enu=self.sim.origin_enu(self.index),
            position_enu=pos,
            quat_enu_flu=quat,
        )
        self._apply_setpoint(link, sp, reason, "SET_POSITION_TARGET_LOCAL_NED")

    def _on_attitude_target(self, link: Link, msg: Any) -> None:
        if not self._for_me(msg.target_system, msg.target_component):
            link.reject("wrong_target")
            return
        sp, reason = attitude_target_to_setpoint(
            msg.type_mask,
            msg.q,
            (msg.body_roll_rate, msg.body_pitch_rate, msg.body_yaw_rate),
            msg.thrust,
            flavour=self.flavour,
            thrust_is_thrust=not self._px4
            and bool(int(self.params["GUID_OPTIONS"]) & GUID_OPTIONS_THRUST_AS_THRUST),
        )
        self._apply_setpoint(link, sp, reason, "SET_ATTITUDE_TARGET")

    def _apply_setpoint(
        self, link: Link, sp: ControllerSetpoint | None, reason: str, what: str
    ) -> None:
        if sp is None:
            link.reject(reason, what)
            link.statustext(f"{what} {reason}", SEVERITY_CRITICAL, key=reason)
            return
        res = self.commander.on_setpoint(self.sim.now_s(), sp)
        if res.accepted:
            link.stats["setpoints"] += 1
            return
        key = setpoint_reject_reason(res.reason)
        link.reject(key, res.reason)
        if key != "setpoint_ignored_mode":
            link.statustext(f"{what} {res.reason}", SEVERITY_CRITICAL, key=key)


@dataclass(frozen=True)
class _Cmd:
    command: int
    p1: float
    p2: float
    p3: float
    p4: float
    p5: float
    p6: float
    p7: float
    frame: int | None  # COMMAND_INT only


def _finite(v: float) -> bool:
    return v is not None and math.isfinite(v)


# ==========================================================================================
# Links
# ==========================================================================================
class Link:
    """One MAVLink channel of a vehicle: encoder (own sequence), stream schedule, parser,
    counters. Subclasses provide the transport (:meth:`poll`, :meth:`_transmit`).

    ``stats``: traffic counters (``rx_messages``, ``tx_messages``, ``setpoints``, ...);
    ``rejected``: every rejection by reason (framing and message level).
    """

    datagram = True

    def __init__(self, endpoint: VehicleEndpoint, name: str, mode: str) -> None:
        if mode not in STREAM_RATES_HZ:
            raise ValueError(f"unknown link mode {mode!r}")
        self.endpoint = endpoint
        self.name = name
        self.mode = mode
        self.mav = MAV.MAVLink(self, srcSystem=endpoint.sysid, srcComponent=endpoint.compid)
        self.stats: Counter = Counter()
        self.rejected: Counter = Counter()
        self.scanner = FrameScanner(self.rejected, MAV.MAVLink(None, 0, 0))
        self.streams: dict[int, _Stream] = {}
        for msg_id, hz in endpoint.stream_rates[mode].items():
            self.streams[msg_id] = _Stream(msg_id, 1.0 / hz, 1.0 / hz, 0.0)
        self._next_any = 0.0  # earliest next_due of all streams
        self.param_queue: list[int] = []
        self._pending: list[bytes] = []
        self._last_text: dict[str, float] = {}
        #: MAVLink signal loss of this link injected (MAV_CMD_INJECT_FAILURE, instance >= 1):
        #: nothing is received or sent (counted in ``stats["rx_blocked"]`` / ``["tx_blocked"]``)
        self.cut = False
        self.link_id = endpoint.next_link_id()
        self.sign_with(endpoint.verifier.key)
        self.sock: socket.socket

    def sign_with(self, key: bytes | None, initial_timestamp: int = 0) -> None:
        """Sign what this link sends with ``key`` (None: unsigned)."""
        configure_sender(self.mav, key, self.link_id, time.time)
        if key is not None:
            self.mav.signing.timestamp = max(self.mav.signing.timestamp, int(initial_timestamp))

    # --- output --------------------------------------------------------------------------
    def write(self, buf: bytes) -> None:
        """pymavlink's ``MAVLink.send`` writes here: queue for the next :meth:`flush`."""
        self._pending.append(bytes(buf))

    def send(self, msg: Any) -> None:
        try:
            self.mav.send(msg)
        except Exception as exc:  # noqa: BLE001 - a value that does not pack: count, go on
            self.stats["encode_errors"] += 1
            log.debug("%s: cannot encode %s: %s", self.name, msg.get_type(), exc)
            return
        self.stats["tx_messages"] += 1

    def send_raw(self, frame: bytes) -> None:
        self._pending.append(frame)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.stats["tx_messages"] += 1

    def statustext(self, text: str, severity: int = SEVERITY_WARNING, key: str = "") -> None:
        """A STATUSTEXT (at most one per ``key`` per :data:`STATUSTEXT_PERIOD_S`)."""
        now = self.endpoint.sim.now_s()
        k = key or text
        last = self._last_text.get(k)
        if last is not None and now - last < STATUSTEXT_PERIOD_S:
            return
        self._last_text[k] = now
        self.send(self.mav.statustext_encode(severity, text.encode("ascii", "replace")[:50]))

    def reject(self, reason: str, detail: str = "") -> None:
        """Count a rejection (and log the first of each reason)."""
        if self.rejected[reason] == 0:
            log.warning(
                "vehicle %d %s: rejected (%s) %s", self.endpoint.sysid, self.name, reason, detail
            )
        self.rejected[reason] += 1

    def flush(self) -> None:
        """Send what is queued, several frames per datagram."""
        if not self._pending:
            return
        pending, self._pending = self._pending, []
        if self.cut:
            self.stats["tx_blocked"] += len(pending)
            return
        if not self.datagram:
            self._transmit(b"".join(pending))
            return
        chunk: list[bytes] = []
        size = 0
        for frame in pending:
            if size + len(frame) > UDP_PAYLOAD_MAX and chunk:
                self._transmit(b"".join(chunk))
                chunk, size = [], 0
            chunk.append(frame)
            size += len(frame)
        if chunk:
            self._transmit(b"".join(chunk))

    def _transmit(self, data: bytes) -> None:
        raise NotImplementedError

    # --- streams -------------------------------------------------------------------------
    def service(self, t_s: float) -> None:
        """Queue every stream due at ``t_s`` and a burst of a pending parameter list."""
        keep_timestamp(self.mav, time.time)
        if t_s >= self._next_any - 1e-9:
            snap = None
            nxt = math.inf
            for s in self.streams.values():
                if s.interval_s <= 0.0:
                    continue
                if t_s >= s.next_due - 1e-9:
                    if snap is None:
                        snap = self.endpoint.sim.snapshot(self.endpoint.index)
                    msg = ENCODERS[s.msg_id](self.mav, snap)
                    if msg is not None:
                        self.send(msg)
                    s.next_due += s.interval_s
                    if s.next_due <= t_s:  # fell behind (or just enabled): restart the grid
                        s.next_due = t_s + s.interval_s
                nxt = min(nxt, s.next_due)
            self._next_any = nxt
        if self.param_queue:
            burst, self.param_queue = (
                self.param_queue[:PARAM_LIST_BURST],
                self.param_queue[PARAM_LIST_BURST:],
            )
            for idx in burst:
                self.send(self.endpoint.param_value(self.mav, self.endpoint.params.name_at(idx)))

    def set_interval(self, msg_id: int, interval_us: float, t_s: float) -> None:
        """SET_MESSAGE_INTERVAL: > 0 interval (us), < 0 disable, 0 default."""
        hz = self.endpoint.stream_rates[self.mode].get(msg_id)
        default = 1.0 / hz if hz else 0.0
        s = self.streams.get(msg_id)
        if s is None:
            s = self.streams[msg_id] = _Stream(msg_id, default, 0.0, t_s)
        if interval_us > 0:
            s.interval_s = interval_us * 1e-6
        elif interval_us < 0:
            s.interval_s = 0.0
        else:
            s.interval_s = s.default_interval_s
        s.next_due = t_s
        self._next_any = t_s

    def interval_us(self, msg_id: int) -> int:
        """Current interval of ``msg_id`` for MESSAGE_INTERVAL: -1 disabled, 0 unknown."""
        s = self.streams.get(msg_id)
        if s is None:
            return 0 if msg_id not in ENCODERS else -1
        return int(round(s.interval_s * 1e6)) if s.interval_s > 0 else -1

    # --- input ---------------------------------------------------------------------------
    def _handle_bytes(self, data: bytes) -> None:
        self.stats["rx_bytes"] += len(data)
        for msg in self.scanner.feed(data, datagram=self.datagram):
            self.endpoint.handle(self, msg)

    def poll(self) -> None:
        raise NotImplementedError

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass


class UdpLink(Link):
    """A UDP link bound to ``bind``, sending to ``remote`` until someone sends to it; then it
    replies to whichever address last sent to it."""

    datagram = True

    def __init__(
        self,
        endpoint: VehicleEndpoint,
        name: str,
        mode: str,
        bind: tuple[str, int],
        remote: tuple[str, int],
    ) -> None:
        super().__init__(endpoint, name, mode)
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 20)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        except OSError:
            pass
        sock.bind(bind)
        sock.setblocking(False)
        self.sock = sock
        self.default_remote = remote
        self.remote = remote

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def poll(self) -> None:
        for _ in range(256):  # bounded: never starve the physics
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:  # e.g. ECONNREFUSED from an earlier send: ignore
                if exc.errno not in (errno.ECONNREFUSED, errno.ECONNRESET):
                    self.stats["rx_errors"] += 1
                continue
            self.remote = addr
            self._handle_bytes(data)

    def _transmit(self, data: bytes) -> None:
        try:
            self.sock.sendto(data, self.remote)
            self.stats["tx_bytes"] += len(data)
        except (BlockingIOError, InterruptedError):
            self.stats["tx_dropped"] += 1
        except OSError:
            self.stats["tx_errors"] += 1


class TcpLink(Link):
    """One accepted TCP client (``tcpin``): a byte stream, onboard stream rates."""

    datagram = False

    def __init__(
        self, endpoint: VehicleEndpoint, sock: socket.socket, peer: tuple[str, int]
    ) -> None:
        super().__init__(endpoint, f"tcp {peer[0]}:{peer[1]}", "onboard")
        sock.setblocking(False)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.sock = sock
        self.peer = peer
        self._backlog = bytearray()
        self.closed = False

    def poll(self) -> None:
        for _ in range(64):
            try:
                data = self.sock.recv(65536)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                self._drop()
                return
            if not data:
                self._drop()
                return
            self._handle_bytes(data)

    def _transmit(self, data: bytes) -> None:
        if self.closed:
            return
        self._backlog += data
        try:
            n = self.sock.send(self._backlog)
        except (BlockingIOError, InterruptedError):
            n = 0
        except OSError:
            self._drop()
            return
        self.stats["tx_bytes"] += n
        del self._backlog[:n]
        if len(self._backlog) > TCP_BACKLOG_MAX:
            self.stats["tx_dropped"] += len(self._backlog)
            self._backlog.clear()

    def _drop(self) -> None:
        if not self.closed:
            self.closed = True
            log.info("vehicle %d: TCP client %s gone", self.endpoint.sysid, self.peer)
            self.endpoint.closed_rejected.update(self.rejected)
            self.endpoint.remove_link(self)


class TcpListener:
    """A listening TCP socket (``tcpin``-style): every client becomes a :class:`TcpLink`."""

    def __init__(self, endpoint: VehicleEndpoint, bind: tuple[str, int]) -> None:
        self.endpoint = endpoint
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(bind)
        sock.listen(8)
        sock.setblocking(False)
        self.sock = sock

    @property
    def local_address(self) -> tuple[str, int]:
        return self.sock.getsockname()

    def poll(self) -> None:
        for _ in range(8):
            try:
                conn, peer = self.sock.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            link = TcpLink(self.endpoint, conn, peer)
            self.endpoint.links.append(link)
            self.endpoint.version += 1
            log.info("vehicle %d: TCP client %s connected", self.endpoint.sysid, peer)

    def close(self) -> None:
        try:
            self.sock.close()
        except OSError:
            pass

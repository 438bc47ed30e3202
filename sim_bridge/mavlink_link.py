"""MAVLink 2 endpoints of the simulated vehicles, as PX4 SITL (or ArduCopter SITL) presents them.

Here: the endpoints (links, dispatch, signing, the simple messages). Beside it, mixed into
:class:`VehicleEndpoint`: :mod:`sim_bridge.mavlink_commands` (COMMAND_LONG / COMMAND_INT, SET_MODE
and their acks), :mod:`sim_bridge.mavlink_params` (the PARAM_* protocol),
:mod:`sim_bridge.mavlink_setpoints` (setpoint messages to the commander); and
:mod:`sim_bridge.mavlink_transport` (the links: UDP, TCP), :mod:`sim_bridge.mavlink_streams`
(stream rates and each link's stream schedule), :mod:`sim_bridge.mavlink_framing` (robust
framing and bad-input accounting), :mod:`sim_bridge.telemetry` (the telemetry snapshot and the
per-message encoders) and :mod:`sim_bridge.setpoint_decode` (setpoint messages to the flight
stack's setpoints). The names of these modules that other code uses import from here as well.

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

import logging
import os
import socket
import time
from collections import Counter
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np

os.environ.setdefault("MAVLINK20", "1")  # for any mavutil import after us: MAVLink 2 framing

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (after MAVLINK20)

from companion.mavsign import UNSIGNED_OK, Verifier  # noqa: E402
from sim_bridge.commander import Commander  # noqa: E402
from sim_bridge.mavlink_commands import (  # noqa: E402
    ARM_FORCE_MAGIC,
    CAP_COMMAND_INT,
    CAP_MAVLINK2,
    CAP_MISSION_INT,
    CAP_PARAM_ENCODE_BYTEWISE,
    CAP_PARAM_ENCODE_C_CAST,
    CAP_PARAM_FLOAT,
    CAP_SET_ATTITUDE_TARGET,
    CAP_SET_POSITION_TARGET_LOCAL_NED,
    CAPABILITIES_COMMON,
    CMD_COMPONENT_ARM_DISARM,
    CMD_DO_SET_MODE,
    CMD_GET_HOME_POSITION,
    CMD_GET_MESSAGE_INTERVAL,
    CMD_INJECT_FAILURE,
    CMD_NAV_LAND,
    CMD_NAV_RETURN_TO_LAUNCH,
    CMD_NAV_TAKEOFF,
    CMD_REQUEST_AUTOPILOT_CAPABILITIES,
    CMD_REQUEST_MESSAGE,
    CMD_REQUEST_PROTOCOL_VERSION,
    CMD_SET_MESSAGE_INTERVAL,
    FLIGHT_SW_VERSION,
    CommandHandlers,
    _Cmd,
)
from sim_bridge.mavlink_framing import FrameScanner  # noqa: E402
from sim_bridge.mavlink_params import ParamProtocol  # noqa: E402
from sim_bridge.mavlink_setpoints import (  # noqa: E402
    GUID_OPTIONS_THRUST_AS_THRUST,
    SetpointHandlers,
)
from sim_bridge.mavlink_streams import PARAM_LIST_BURST, STREAM_IDS, STREAM_RATES_HZ  # noqa: E402
from sim_bridge.mavlink_transport import (  # noqa: E402
    SEVERITY_CRITICAL,
    SEVERITY_INFO,
    SEVERITY_WARNING,
    STATUSTEXT_PERIOD_S,
    TCP_BACKLOG_MAX,
    UDP_PAYLOAD_MAX,
    Link,
    TcpLink,
    TcpListener,
    UdpLink,
)
from sim_bridge.params import SimParams  # noqa: E402
from sim_bridge.setpoint_decode import (  # noqa: E402
    attitude_target_to_setpoint,
    position_target_to_setpoint,
)
from sim_bridge.telemetry import (  # noqa: E402
    ID_ATTITUDE,
    ID_AUTOPILOT_VERSION,
    ID_BATTERY_STATUS,
    ID_EXTENDED_SYS_STATE,
    ID_HEARTBEAT,
    ID_HOME_POSITION,
    ID_LOCAL_POSITION_NED,
    ID_PROTOCOL_VERSION,
    ID_SYS_STATUS,
    TelemetrySnapshot,
)

# With the names of the modules beside it that other code imports from here.
__all__ = [
    "ARM_FORCE_MAGIC",
    "CAPABILITIES_COMMON",
    "CAP_COMMAND_INT",
    "CAP_MAVLINK2",
    "CAP_MISSION_INT",
    "CAP_PARAM_ENCODE_BYTEWISE",
    "CAP_PARAM_ENCODE_C_CAST",
    "CAP_PARAM_FLOAT",
    "CAP_SET_ATTITUDE_TARGET",
    "CAP_SET_POSITION_TARGET_LOCAL_NED",
    "CMD_COMPONENT_ARM_DISARM",
    "CMD_DO_SET_MODE",
    "CMD_GET_HOME_POSITION",
    "CMD_GET_MESSAGE_INTERVAL",
    "CMD_INJECT_FAILURE",
    "CMD_NAV_LAND",
    "CMD_NAV_RETURN_TO_LAUNCH",
    "CMD_NAV_TAKEOFF",
    "CMD_REQUEST_AUTOPILOT_CAPABILITIES",
    "CMD_REQUEST_MESSAGE",
    "CMD_REQUEST_PROTOCOL_VERSION",
    "CMD_SET_MESSAGE_INTERVAL",
    "COMPONENT_ID",
    "FLIGHT_SW_VERSION",
    "FrameScanner",
    "GCS_BROADCAST",
    "GUID_OPTIONS_THRUST_AS_THRUST",
    "ID_ATTITUDE",
    "ID_AUTOPILOT_VERSION",
    "ID_BATTERY_STATUS",
    "ID_EXTENDED_SYS_STATE",
    "ID_HEARTBEAT",
    "ID_HOME_POSITION",
    "ID_LOCAL_POSITION_NED",
    "ID_PROTOCOL_VERSION",
    "ID_SYS_STATUS",
    "Link",
    "MAV",
    "PARAM_LIST_BURST",
    "SEVERITY_CRITICAL",
    "SEVERITY_INFO",
    "SEVERITY_WARNING",
    "STATUSTEXT_PERIOD_S",
    "STREAM_IDS",
    "STREAM_RATES_HZ",
    "TCP_BACKLOG_MAX",
    "TcpLink",
    "TcpListener",
    "TelemetrySnapshot",
    "UDP_PAYLOAD_MAX",
    "UdpLink",
    "VehicleEndpoint",
    "VehicleSim",
    "attitude_target_to_setpoint",
    "position_target_to_setpoint",
]

log = logging.getLogger(__name__)

MAV = mavlink2
COMPONENT_ID = 1  # MAV_COMP_ID_AUTOPILOT1
GCS_BROADCAST = 0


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


class VehicleEndpoint(CommandHandlers, ParamProtocol, SetpointHandlers):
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

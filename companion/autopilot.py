"""The companion's link to its flight controller (pymavlink), at the edge of the process.

Connection strings are pymavlink's / MAVProxy's: ``udpin:0.0.0.0:14540`` (listen; PX4 SITL and
the built-in simulator send there), ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``,
or a serial device (``/dev/ttyACM0`` with ``baud``). NED/FRD <-> ENU/FLU happens here, through
:mod:`companion.frames`, and nowhere else in the companion.

Non-blocking: :meth:`AutopilotLink.poll` drains what has arrived and advances the pending
commands (each retried every ``ack_timeout_s`` up to ``retries`` times until its COMMAND_ACK);
the caller's tick loop calls it, reads :attr:`state`, and sends one setpoint per tick.
Everything received is recorded in a MAVLink ``.tlog`` when ``tlog_path`` is given (both
directions: what pymavlink's ``mavlogdump.py`` and MAVExplorer read).
"""

from __future__ import annotations

import math
import os
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from companion import frames  # noqa: E402
from companion.clock import AutopilotClock  # noqa: E402
from companion.guidance.setpoints import SetpointBatch  # noqa: E402

MAV = mavutil.mavlink
PX4_MAIN_AUTO, PX4_MAIN_OFFBOARD = 4, 6
PX4_SUB_TAKEOFF, PX4_SUB_LOITER, PX4_SUB_LAND = 2, 3, 6
ARDU_GUIDED, ARDU_LAND = 4, 9

# SET_POSITION_TARGET_LOCAL_NED type_mask (a set bit means "ignore"), as PX4 and MAVSDK use them.
_IGNORE_POS = 0b111
_IGNORE_VEL = 0b111 << 3
_IGNORE_ACC = 0b111 << 6
_IGNORE_YAW_RATE = 1 << 11
TYPE_MASK = {
    "position_velocity": _IGNORE_YAW_RATE,  # position + velocity + acceleration feed-forward
    "velocity": _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW_RATE,
    "acceleration": _IGNORE_POS | _IGNORE_VEL | _IGNORE_YAW_RATE,
    "position": _IGNORE_VEL | _IGNORE_ACC | _IGNORE_YAW_RATE,
}
# SET_ATTITUDE_TARGET: ignore the three body rates, use quaternion + thrust.
ATTITUDE_TYPE_MASK = 0b111


class LinkError(RuntimeError):
    """The flight controller could not be reached or identified."""


@dataclass
class OwnState:
    """The vehicle as its autopilot reports it, converted to ENU/FLU (SI)."""

    position_m: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    velocity_mps: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))
    quaternion_wxyz: np.ndarray = field(default_factory=lambda: np.array([1.0, 0, 0, 0]))
    position_time_s: float = -math.inf  # local monotonic time of the last LOCAL_POSITION_NED
    position_boot_s: float = math.nan  # the autopilot's time_boot_ms of it, s
    armed: bool = False
    custom_mode: int = 0
    base_mode: int = 0
    landed_state: int = 0  # MAV_LANDED_STATE: 1 on ground, 2 in air, 3 takeoff, 4 landing
    heartbeat_time_s: float = -math.inf
    autopilot: int = 0  # MAV_AUTOPILOT: 12 PX4, 3 ArduPilot

    @property
    def valid(self) -> bool:
        # a sum is finite only if every term is (NaN and inf propagate); cheaper than isfinite
        return math.isfinite(float(self.position_m.sum()) + float(self.velocity_mps.sum()))

    @property
    def in_air(self) -> bool:
        return self.landed_state in (2, 3, 4)

    @property
    def px4_main_mode(self) -> int:
        return (self.custom_mode >> 16) & 0xFF

    @property
    def px4_sub_mode(self) -> int:
        return (self.custom_mode >> 24) & 0xFF


@dataclass
class _Pending:
    command: int
    params: tuple[float, ...]
    sent_at_s: float
    tries: int
    on_done: Callable[[int], None] | None


class AutopilotLink:
    """One flight controller over MAVLink (PX4 or ArduPilot, recognised from its HEARTBEAT).

    ``target_system`` is the vehicle's system id; messages from any other system are counted in
    :attr:`rejected` and ignored. Our own ids: ``source_system`` (default 245 + nothing shared
    with a GCS at 255) and component 191 (MAV_COMP_ID_ONBOARD_COMPUTER).
    """

    def __init__(
        self,
        connection: str,
        target_system: int,
        source_system: int = 245,
        baud: int = 57600,
        tlog_path: str | Path | None = None,
        ack_timeout_s: float = 0.5,
        retries: int = 5,
        link_timeout_s: float = 3.0,
        clock: Callable[[], float] = time.monotonic,
        swarm_origin: frames.MapProjection | None = None,
    ):
        self.connection = connection
        # The swarm's shared ENU frame. PX4 (and the built-in simulator, as PX4 SITL does) puts
        # each vehicle's local frame at its own EKF origin: with ``swarm_origin`` the link reads
        # that origin (GPS_GLOBAL_ORIGIN) and shifts positions into the shared frame, and
        # setpoints back. None: the local frame is used as it is.
        self.swarm_origin = swarm_origin
        self.origin_offset_enu_m: np.ndarray | None = None if swarm_origin else np.zeros(3)
        self.target_system = int(target_system)
        self.clock = clock
        self.ack_timeout_s = ack_timeout_s
        self.retries = retries
        self.link_timeout_s = link_timeout_s
        self.state = OwnState()
        #: the autopilot's clock (swarm time), fitted from telemetry stamps and SYSTEM_TIME
        self.autopilot_clock = AutopilotClock(clock)
        self.rejected: dict[str, int] = {}
        self.acks: dict[int, int] = {}  # command id -> last MAV_RESULT
        self.lost_links = 0
        self.sent_setpoints = 0
        self._pending: dict[int, _Pending] = {}
        self._t0 = clock()
        self._tlog = open(tlog_path, "wb") if tlog_path else None  # noqa: SIM115
        self.master = mavutil.mavlink_connection(
            connection,
            baud=baud,
            source_system=source_system,
            source_component=MAV.MAV_COMP_ID_ONBOARD_COMPUTER,
            autoreconnect=True,
            dialect="common",
        )
        if self._tlog is not None:
            self.master.mav.set_send_callback(self._log_sent)

    # --- lifecycle ----------------------------------------------------------------------------
    def close(self) -> None:
        try:
            self.master.close()
        finally:
            if self._tlog is not None:
                self._tlog.close()
                self._tlog = None

    def __enter__(self) -> AutopilotLink:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _log_sent(self, msg) -> None:
        if self._tlog is not None:
            usec = int(time.time() * 1e6) | 3  # MAVProxy marks sent packets' low bits
            self._tlog.write(struct.pack(">Q", usec) + msg.get_msgbuf())

    def _offset(self) -> np.ndarray:
        return np.zeros(3) if self.origin_offset_enu_m is None else self.origin_offset_enu_m

    def request_origin(self) -> None:
        """Ask for GPS_GLOBAL_ORIGIN (49) until it has arrived (MAV_CMD_REQUEST_MESSAGE)."""
        if self.origin_offset_enu_m is None and not self.busy(MAV.MAV_CMD_REQUEST_MESSAGE):
            self.command(MAV.MAV_CMD_REQUEST_MESSAGE, 49)

    @property
    def flavour(self) -> str:
        return {12: "px4", 3: "ardupilot"}.get(self.state.autopilot, "unknown")

    @property
    def link_ok(self) -> bool:
        """A HEARTBEAT within ``link_timeout_s`` of the autopilot's time (at the autopilot's
        clock rate: a simulator at speed 0.1 sends one every 10 s of wall time)."""
        age = self.clock() - self.state.heartbeat_time_s
        return age * self.autopilot_clock.rate < self.link_timeout_s

    def _count(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def wait_heartbeat(self, timeout_s: float = 30.0) -> None:
        """Block until the vehicle's HEARTBEAT arrives (sending ours, so that udpout and tcp
        peers learn our address)."""
        deadline = self.clock() + timeout_s
        while self.clock() < deadline:
            self.send_heartbeat()
            self.poll(0.2)
            if self.state.autopilot:
                return
        raise LinkError(f"no HEARTBEAT from system {self.target_system} on {self.connection}")

    # --- receiving ------------------------------------------------------------------------------
    def poll(self, timeout_s: float = 0.0) -> int:
        """Handle every message that has arrived (waiting up to ``timeout_s`` for the first);
        retry or drop pending commands; returns the number of messages handled."""
        n = 0
        deadline = self.clock() + timeout_s
        while True:
            try:
                msg = self.master.recv_match(blocking=False)
            except Exception:  # noqa: BLE001 - a garbled frame must not stop the companion
                self._count("parse_error")
                msg = None
            if msg is None:
                remaining = deadline - self.clock()
                if n == 0 and remaining > 0:
                    self.master.select(remaining)  # sleep until data or the deadline
                    if self.clock() >= deadline:
                        n = -1  # one last drain, then stop
                    continue
                break
            n += 1
            self._handle(msg)
        n = max(n, 0)
        self._service_commands()
        was_ok = getattr(self, "_was_ok", False)
        ok = self.link_ok
        if was_ok and not ok:
            self.lost_links += 1
        self._was_ok = ok
        return n

    def _handle(self, msg) -> None:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            self._count("bad_data")
            return
        if self._tlog is not None:
            usec = int(time.time() * 1e6) & ~3
            self._tlog.write(struct.pack(">Q", usec) + msg.get_msgbuf())
        if msg.get_srcSystem() != self.target_system:
            self._count("other_system")
            return
        now = self.clock()
        st = self.state
        if mtype == "HEARTBEAT":
            if msg.get_srcComponent() != MAV.MAV_COMP_ID_AUTOPILOT1:
                return
            st.heartbeat_time_s = now
            st.autopilot = int(msg.autopilot)
            st.custom_mode = int(msg.custom_mode)
            st.base_mode = int(msg.base_mode)
            st.armed = bool(msg.base_mode & MAV.MAV_MODE_FLAG_SAFETY_ARMED)
        elif mtype == "LOCAL_POSITION_NED":
            boot_s = msg.time_boot_ms * 1e-3
            self.autopilot_clock.observe_boot(boot_s, now)
            if not math.isfinite(msg.x + msg.y + msg.z + msg.vx + msg.vy + msg.vz):
                self._count("non_finite_telemetry")
                return
            if self.origin_offset_enu_m is None:  # shared frame not known yet
                return
            pos, vel = frames.ned_to_enu([[msg.x, msg.y, msg.z], [msg.vx, msg.vy, msg.vz]])
            st.position_m = pos + self.origin_offset_enu_m
            st.velocity_mps, st.position_time_s, st.position_boot_s = vel, now, boot_s
        elif mtype == "SYSTEM_TIME":
            self.autopilot_clock.observe_unix(msg.time_unix_usec * 1e-6, msg.time_boot_ms * 1e-3)
        elif mtype == "GPS_GLOBAL_ORIGIN" and self.swarm_origin is not None:
            lla = (msg.latitude * 1e-7, msg.longitude * 1e-7, msg.altitude * 1e-3)
            offset = self.swarm_origin.geodetic_to_enu(*lla)
            if not np.all(np.isfinite(offset)):
                self._count("non_finite_telemetry")
                return
            self.origin_offset_enu_m = np.asarray(offset, dtype=float)
        elif mtype == "ATTITUDE_QUATERNION":
            if not math.isfinite(msg.q1 + msg.q2 + msg.q3 + msg.q4):
                self._count("non_finite_telemetry")
                return
            st.quaternion_wxyz = frames.quat_ned_frd_to_enu_flu([msg.q1, msg.q2, msg.q3, msg.q4])
        elif mtype == "EXTENDED_SYS_STATE":
            st.landed_state = int(msg.landed_state)
        elif mtype == "COMMAND_ACK":
            self.acks[int(msg.command)] = int(msg.result)
            pending = self._pending.get(int(msg.command))
            if pending is not None and msg.result != MAV.MAV_RESULT_IN_PROGRESS:
                del self._pending[int(msg.command)]
                if pending.on_done is not None:
                    pending.on_done(int(msg.result))

    # --- commands -------------------------------------------------------------------------------
    def send_heartbeat(self) -> None:
        self.master.mav.heartbeat_send(
            MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID, 0, 0, MAV.MAV_STATE_ACTIVE
        )

    def command(
        self,
        command: int,
        *params: float,
        on_done: Callable[[int], None] | None = None,
    ) -> None:
        """Send COMMAND_LONG (params padded to 7) and keep retrying until its ACK arrives;
        ``on_done(result)`` gets the MAV_RESULT (or -1 after the last retry went unanswered)."""
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        self._pending[command] = _Pending(command, p, self.clock(), 1, on_done)
        self._send_command(command, p, 0)

    def _send_command(self, command: int, p: tuple[float, ...], confirmation: int) -> None:
        self.master.mav.command_long_send(
            self.target_system, MAV.MAV_COMP_ID_AUTOPILOT1, command, confirmation, *p
        )

    def _service_commands(self) -> None:
        now = self.clock()
        for cmd, pending in list(self._pending.items()):
            if now - pending.sent_at_s < self.ack_timeout_s:
                continue
            if pending.tries >= self.retries:
                del self._pending[cmd]
                self._count("command_timeout")
                if pending.on_done is not None:
                    pending.on_done(-1)
                continue
            pending.tries += 1
            pending.sent_at_s = now
            self._send_command(cmd, pending.params, pending.tries - 1)

    def busy(self, command: int) -> bool:
        return command in self._pending

    def set_message_interval(self, message_id: int, rate_hz: float) -> None:
        """Stream ``message_id`` at ``rate_hz`` (0: stop it, as interval -1 asks)."""
        interval = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        self.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, interval)

    def arm(self, on_done: Callable[[int], None] | None = None) -> None:
        self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, on_done=on_done)

    def disarm(self, force: bool = False, on_done: Callable[[int], None] | None = None) -> None:
        self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0, on_done=on_done)

    def takeoff(self, altitude_m: float, on_done: Callable[[int], None] | None = None) -> None:
        """PX4: AUTO.TAKEOFF to ``altitude_m`` above home (param7 is AMSL on PX4, so PX4 gets NaN
        and the altitude via MIS_TAKEOFF_ALT); ArduPilot: param7 = relative altitude."""
        if self.flavour == "ardupilot":
            self.command(MAV.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, altitude_m, on_done=on_done)
        else:
            nan = math.nan
            self.command(MAV.MAV_CMD_NAV_TAKEOFF, nan, 0, 0, nan, nan, nan, nan, on_done=on_done)

    def set_param(self, name: str, value: float) -> None:
        self.master.mav.param_set_send(
            self.target_system,
            MAV.MAV_COMP_ID_AUTOPILOT1,
            name.encode(),
            float(value),
            MAV.MAV_PARAM_TYPE_REAL32,
        )

    def land(self, on_done: Callable[[int], None] | None = None) -> None:
        if self.flavour == "ardupilot":
            self.set_mode_ardupilot(ARDU_LAND, on_done)
        else:
            nan = math.nan
            self.command(MAV.MAV_CMD_NAV_LAND, nan, nan, nan, nan, nan, nan, nan, on_done=on_done)

    def set_offboard(self, on_done: Callable[[int], None] | None = None) -> None:
        """PX4 OFFBOARD, ArduPilot GUIDED (the mode in which setpoints are flown)."""
        if self.flavour == "ardupilot":
            self.set_mode_ardupilot(ARDU_GUIDED, on_done)
        else:
            base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            self.command(MAV.MAV_CMD_DO_SET_MODE, base, PX4_MAIN_OFFBOARD, 0, on_done=on_done)

    def set_mode_ardupilot(self, mode: int, on_done: Callable[[int], None] | None = None) -> None:
        base = MAV.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        self.command(MAV.MAV_CMD_DO_SET_MODE, base, mode, on_done=on_done)

    @property
    def in_offboard(self) -> bool:
        if self.flavour == "ardupilot":
            return self.state.custom_mode == ARDU_GUIDED
        return self.state.px4_main_mode == PX4_MAIN_OFFBOARD

    # --- setpoints ------------------------------------------------------------------------------
    def send_setpoint(self, sp: SetpointBatch, i: int = 0) -> bool:
        """Send row ``i`` of ``sp`` (ENU/FLU) as SET_POSITION_TARGET_LOCAL_NED or
        SET_ATTITUDE_TARGET. A row with a non-finite field it would send is not sent (counted in
        :attr:`rejected` as ``non_finite_setpoint``): the autopilot keeps the last good one, and
        its offboard-loss failsafe takes over if they stop."""
        t_ms = int((self.clock() - self._t0) * 1000) & 0xFFFFFFFF
        if sp.mode == "attitude_thrust":
            q = frames.quat_enu_flu_to_ned_frd(sp.quaternion_wxyz[i])
            thrust = float(sp.thrust_norm[i])
            if not (np.all(np.isfinite(q)) and math.isfinite(thrust)):
                self._count("non_finite_setpoint")
                return False
            self.master.mav.set_attitude_target_send(
                t_ms,
                self.target_system,
                MAV.MAV_COMP_ID_AUTOPILOT1,
                ATTITUDE_TYPE_MASK,
                [float(x) for x in q],
                0.0,
                0.0,
                0.0,
                thrust,
            )
            self.sent_setpoints += 1
            return True
        mask = TYPE_MASK[sp.mode]
        rows = np.array(
            [sp.position_m[i] - self._offset(), sp.velocity_mps[i], sp.acceleration_mps2[i]]
        )
        used = [not mask & _IGNORE_POS, not mask & _IGNORE_VEL, not mask & _IGNORE_ACC]
        yaw = float(frames.yaw_enu_to_ned(sp.yaw_rad[i]))
        if not (math.isfinite(float(rows[used].sum())) and math.isfinite(yaw)):
            self._count("non_finite_setpoint")
            return False
        # the fields the mask ignores are NaN in the batch; MAVLink gets 0 there
        pos, vel, acc = frames.enu_to_ned(np.where(np.isnan(rows), 0.0, rows))
        self.master.mav.set_position_target_local_ned_send(
            t_ms,
            self.target_system,
            MAV.MAV_COMP_ID_AUTOPILOT1,
            MAV.MAV_FRAME_LOCAL_NED,
            mask,
            *(float(x) for x in pos),
            *(float(x) for x in vel),
            *(float(x) for x in acc),
            yaw,
            0.0,
        )
        self.sent_setpoints += 1
        return True

    def send_position_hold(self, position_enu_m: np.ndarray, yaw_enu_rad: float) -> None:
        """A plain position setpoint (proof of life before OFFBOARD, or holding still)."""
        pos = frames.enu_to_ned(np.asarray(position_enu_m) - self._offset())
        t_ms = int((self.clock() - self._t0) * 1000) & 0xFFFFFFFF
        self.master.mav.set_position_target_local_ned_send(
            t_ms,
            self.target_system,
            MAV.MAV_COMP_ID_AUTOPILOT1,
            MAV.MAV_FRAME_LOCAL_NED,
            TYPE_MASK["position"],
            *(float(x) for x in pos),
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            0.0,
            float(frames.yaw_enu_to_ned(yaw_enu_rad)),
            0.0,
        )
        self.sent_setpoints += 1

"""The companion's link to its flight controller (pymavlink), at the edge of the process.

Connection strings are pymavlink's / MAVProxy's: ``udpin:0.0.0.0:14540`` (listen; PX4 SITL and
the built-in simulator send there), ``udpout:HOST:PORT``, ``tcp:HOST:PORT``, ``tcpin:HOST:PORT``,
or a serial device (``/dev/ttyACM0`` with ``baud``). NED/FRD <-> ENU/FLU happens here, through
:mod:`companion.frames`, and nowhere else in the companion.

Non-blocking: :meth:`AutopilotLink.poll` drains what has arrived and advances the command and
parameter transactions; the caller's tick loop calls it, reads :attr:`AutopilotLink.state`, and
sends one setpoint per tick. Both protocols survive a lossy radio:

- commands (MAVLink command protocol, https://mavlink.io/en/services/command.html): one
  COMMAND_LONG outstanding per command id (a COMMAND_ACK names only the id), later ones with
  that id wait in a FIFO queue; each is resent every ``ack_timeout_s``, up to ``retries`` times,
  with ``confirmation`` 1, 2, ...; MAV_RESULT_IN_PROGRESS stops the resending and waits up to
  ``progress_timeout_s`` for the next ACK; every ``on_done`` fires exactly once;
- parameters (https://mavlink.io/en/services/parameter.html): PARAM_REQUEST_READ / PARAM_SET
  retried the same way until the PARAM_VALUE answer (for a set: the echo of the value), one
  transaction per parameter name at a time; integers encoded as the autopilot expects
  (:func:`encode_param_value`).

Everything sent and received is recorded in a MAVLink ``.tlog`` when ``tlog_path`` is given
(what pymavlink's ``mavlogdump.py`` and MAVExplorer read): appended to, never truncated, flushed
at least once a second by :meth:`AutopilotLink.poll`, closed by :meth:`AutopilotLink.close`.
"""

from __future__ import annotations

import math
import os
import struct
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from companion import frames, mavsign  # noqa: E402
from companion.clock import AutopilotClock  # noqa: E402
from companion.guidance.setpoints import SetpointBatch  # noqa: E402
from companion.mavconst import (  # noqa: E402
    ARDU_GUIDED,
    ARDU_LAND,
    ATM_PITCH_RATE,
    ATM_ROLL_RATE,
    ATM_YAW_RATE,
    PX4_MAIN_OFFBOARD,
    TM_ACCELERATION,
    TM_POSITION,
    TM_VELOCITY,
    TM_YAW_RATE,
    px4_main_sub,
)
from companion.mavparam import (  # noqa: E402
    decode_param_value,
    encode_param_value,
    same_float32,
)

MAV = mavutil.mavlink
#: on_done result of a command whose last try went unanswered (not a MAV_RESULT)
NO_ACK = -1
#: the tlog is flushed when this long (s, link clock) has passed since the last flush
TLOG_FLUSH_S = 0.5
#: the signing link id of the companion's frames (one link per companion process)
SIGNING_LINK_ID = 1
#: ArduPilot GUID_OPTIONS bit 3: SET_ATTITUDE_TARGET's thrust field is thrust, not climb rate
GUID_OPTIONS_THRUST_IS_THRUST = 1 << 3

# SET_POSITION_TARGET_LOCAL_NED type_mask (a set bit means "ignore"), as PX4 and MAVSDK use them.
_IGNORE_POS, _IGNORE_VEL, _IGNORE_ACC = TM_POSITION, TM_VELOCITY, TM_ACCELERATION
_IGNORE_YAW_RATE = TM_YAW_RATE
TYPE_MASK = {
    "position_velocity": _IGNORE_YAW_RATE,  # position + velocity + acceleration feed-forward
    "velocity": _IGNORE_POS | _IGNORE_ACC | _IGNORE_YAW_RATE,
    "acceleration": _IGNORE_POS | _IGNORE_VEL | _IGNORE_YAW_RATE,
    "position": _IGNORE_VEL | _IGNORE_ACC | _IGNORE_YAW_RATE,
}
# SET_ATTITUDE_TARGET: ignore the three body rates, use quaternion + thrust.
ATTITUDE_TYPE_MASK = ATM_ROLL_RATE | ATM_PITCH_RATE | ATM_YAW_RATE


class LinkError(RuntimeError):
    """The flight controller could not be reached or identified."""


# parameter values on the wire: companion/mavparam.py (shared with the simulator)
PARAM_REAL32 = MAV.MAV_PARAM_TYPE_REAL32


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
    #: MAV_STATE of the HEARTBEAT: 4 active, 5 critical and 6 emergency (PX4: a failsafe)
    system_status: int = 0

    @property
    def valid(self) -> bool:
        # a sum is finite only if every term is (NaN and inf propagate); cheaper than isfinite
        return math.isfinite(float(self.position_m.sum()) + float(self.velocity_mps.sum()))

    @property
    def in_air(self) -> bool:
        return self.landed_state in (2, 3, 4)

    @property
    def px4_main_mode(self) -> int:
        return px4_main_sub(self.custom_mode)[0]

    @property
    def px4_sub_mode(self) -> int:
        return px4_main_sub(self.custom_mode)[1]


@dataclass
class _Command:
    """One COMMAND_LONG: queued behind others with its id, then outstanding until it completes."""

    command: int
    params: tuple[float, ...]
    on_done: Callable[[int], None] | None
    sent: int = 0  # transmissions so far: the next one's ``confirmation``
    sent_at_s: float = -math.inf  # the last transmission, or the last IN_PROGRESS ACK
    in_progress: bool = False  # an IN_PROGRESS ACK came: wait for the next ACK, do not resend


@dataclass
class _ParamOp:
    """A read (``value`` None) or a set of one parameter. A set whose MAV_PARAM_TYPE is not
    known yet reads the parameter first (``writing`` False), then writes ``encoded``."""

    name: str
    value: float | None
    on_done: Callable | None
    writing: bool = False
    ptype: int = 0
    encoded: float = math.nan
    sent: int = 0
    sent_at_s: float = -math.inf


class AutopilotLink:
    """One flight controller over MAVLink (PX4 or ArduPilot, recognised from its HEARTBEAT).

    ``target_system`` is the vehicle's system id; messages from any other system are counted in
    :attr:`rejected` and ignored. Our own ids: ``source_system`` (default 245 + nothing shared
    with a GCS at 255) and component 191 (MAV_COMP_ID_ONBOARD_COMPUTER).

    Commands and parameter transactions are tried ``1 + retries`` times, ``ack_timeout_s``
    apart (on ``clock``, injectable for tests); a command acknowledged IN_PROGRESS then waits up
    to ``progress_timeout_s`` for each further ACK. Every ``on_done`` fires exactly once (also
    at :meth:`close`, with the failure value); one that raises is counted in
    :attr:`callback_errors` (the last exception in :attr:`last_callback_error`) and the link
    goes on.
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
        progress_timeout_s: float = 3.0,
        signing_key: bytes | None = None,
    ):
        self.connection = connection
        # The swarm's shared ENU frame. PX4 (and the built-in simulator, as PX4 SITL does) puts
        # each vehicle's local frame at its own EKF origin: with ``swarm_origin`` the link reads
        # that origin (GPS_GLOBAL_ORIGIN) and shifts positions into the shared frame, and
        # setpoints back. None: the local frame is used as it is.
        self.swarm_origin = swarm_origin
        self.origin_offset_enu_m: np.ndarray | None = None if swarm_origin else np.zeros(3)
        self.target_system = int(target_system)
        self.source_system = int(source_system)
        self.source_component = MAV.MAV_COMP_ID_ONBOARD_COMPUTER
        self.clock = clock
        self.ack_timeout_s = ack_timeout_s
        self.retries = retries
        self.progress_timeout_s = progress_timeout_s
        self.link_timeout_s = link_timeout_s
        self.state = OwnState()
        #: the autopilot's clock (swarm time), fitted from telemetry stamps and SYSTEM_TIME
        self.autopilot_clock = AutopilotClock(clock)
        self.rejected: dict[str, int] = {}
        self.acks: dict[int, int] = {}  # command id -> last MAV_RESULT (ACKs addressed to us)
        self.param_types: dict[str, int] = {}  # name -> MAV_PARAM_TYPE, from PARAM_VALUE
        self.params: dict[str, float | int] = {}  # name -> last value received (decoded)
        self.callback_errors = 0
        self.last_callback_error: Exception | None = None
        #: message type -> callbacks for the autopilot's messages the link itself does not use
        #: (:meth:`on_message`: the obstacle sources' ADSB_VEHICLE, OBSTACLE_DISTANCE)
        self._listeners: dict[str, list[Callable]] = {}
        self.lost_links = 0
        self.sent_setpoints = 0
        self._commands: dict[int, deque[_Command]] = {}  # id -> [outstanding, queued...]
        self._param_ops: dict[str, deque[_ParamOp]] = {}  # name -> [outstanding, queued...]
        self._preparing: dict[int, int] = {}  # command id -> take-offs still setting a param
        self._closed = False
        self._statustext_id = 0
        self._t0 = clock()
        self._tlog = open(tlog_path, "ab") if tlog_path else None  # noqa: SIM115
        self._tlog_flushed_s = self._t0
        self.master = mavutil.mavlink_connection(
            connection,
            baud=baud,
            source_system=source_system,
            source_component=self.source_component,
            autoreconnect=True,
            dialect="common",
        )
        if self._tlog is not None:
            self.master.mav.set_send_callback(self._log_sent)
        #: MAVLink 2 signing (companion.mavsign): with a key, everything sent is signed and a
        #: frame from the autopilot that is not signed with it is dropped (``signing_<why>``)
        self.verifier = mavsign.Verifier(signing_key, clock=time.time)
        mavsign.configure_sender(self.master.mav, signing_key, SIGNING_LINK_ID, time.time)

    # --- lifecycle ----------------------------------------------------------------------------
    def close(self) -> None:
        """Fail what is still pending (``on_done`` -1, None or False), close the connection and
        the tlog. Commands asked for afterwards fail at once."""
        if self._closed:
            return
        self._closed = True
        try:
            for queue in list(self._commands.values()):
                for c in queue:
                    self._fire(c.on_done, NO_ACK)
            for queue in list(self._param_ops.values()):
                for op in queue:
                    self._fire(op.on_done, None if op.value is None else False)
            self._commands.clear()
            self._param_ops.clear()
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
    def param_bytewise(self) -> bool:
        """Integer parameters travel bytewise (PX4, and the MAVLink default) unless the
        autopilot is ArduPilot (C-cast)."""
        return self.flavour != "ardupilot"

    @property
    def link_ok(self) -> bool:
        """A HEARTBEAT within ``link_timeout_s`` of the autopilot's time (at the autopilot's
        clock rate: a simulator at speed 0.1 sends one every 10 s of wall time)."""
        age = self.clock() - self.state.heartbeat_time_s
        return age * self.autopilot_clock.rate < self.link_timeout_s

    def _count(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1

    def on_message(self, mtype: str, callback: Callable) -> None:
        """``callback(msg)`` for every ``mtype`` message from the vehicle's system (any of its
        components: an ADS-B receiver or a proximity sensor may have their own), during
        :meth:`poll`. One that raises is counted in :attr:`callback_errors`. A message outside
        the common dialect is ``UNKNOWN_<id>``, pymavlink's undecoded frame (``get_msgbuf()``),
        from any system: its listener checks the frame itself."""
        self._listeners.setdefault(mtype, []).append(callback)

    def _fire(self, callback: Callable | None, result: object) -> None:
        """Call a user callback; one that raises is counted, never propagated."""
        if callback is None:
            return
        try:
            callback(result)
        except Exception as exc:  # noqa: BLE001 - a caller's bug must not stop the link
            self.callback_errors += 1
            self.last_callback_error = exc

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
        resend or give up pending commands and parameter transactions; flush the tlog at least
        every :data:`TLOG_FLUSH_S`. Returns the number of messages handled."""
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
        mavsign.keep_timestamp(self.master.mav, time.time)
        self._service_commands()
        self._service_params()
        now = self.clock()
        if self._tlog is not None and now - self._tlog_flushed_s >= TLOG_FLUSH_S:
            self._tlog.flush()
            self._tlog_flushed_s = now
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
        if self.verifier.on and (why := self.verifier.check(msg.get_msgbuf())) is not None:
            self._count(f"signing_{why}")
            return
        if self._tlog is not None:
            usec = int(time.time() * 1e6) & ~3
            self._tlog.write(struct.pack(">Q", usec) + msg.get_msgbuf())
        if mtype.startswith("UNKNOWN_"):  # not in the common dialect: pymavlink's raw frame
            if (listeners := self._listeners.get(mtype)) is None:
                self._count("unknown_message")
                return
            for cb in listeners:  # the listener checks the frame (CRC, system id) itself
                self._fire(cb, msg)
            return
        if msg.get_srcSystem() != self.target_system:
            self._count("other_system")
            return
        if (listeners := self._listeners.get(mtype)) is not None:
            for cb in listeners:
                self._fire(cb, msg)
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
            st.system_status = int(msg.system_status)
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
            if msg.get_srcComponent() != MAV.MAV_COMP_ID_AUTOPILOT1:
                self._count("ack_other_component")  # commands go to the autopilot only
                return
            self._on_command_ack(msg)
        elif mtype == "PARAM_VALUE" and msg.get_srcComponent() == MAV.MAV_COMP_ID_AUTOPILOT1:
            self._on_param_value(msg)

    # --- command protocol -----------------------------------------------------------------------
    def send_heartbeat(self) -> None:
        self.master.mav.heartbeat_send(
            MAV.MAV_TYPE_ONBOARD_CONTROLLER, MAV.MAV_AUTOPILOT_INVALID, 0, 0, MAV.MAV_STATE_ACTIVE
        )

    def send_statustext(self, text: str, severity: int = MAV.MAV_SEVERITY_INFO) -> None:
        """STATUSTEXT to the autopilot (and the GCS it forwards to): MAV_SEVERITY ``severity``
        (4 warning, 6 info). A text over 50 bytes goes in 50-byte chunks sharing an ``id``
        (MAVLink 2), the last one shorter (an empty one if need be)."""
        raw = text.encode()
        if len(raw) <= 50:
            self.master.mav.statustext_send(severity, raw)
            return
        self._statustext_id = self._statustext_id % 0xFFFF + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        if len(chunks[-1]) == 50:
            chunks.append(b"")
        for seq, chunk in enumerate(chunks):
            self.master.mav.statustext_send(severity, chunk, self._statustext_id, seq)

    def command(
        self,
        command: int,
        *params: float,
        on_done: Callable[[int], None] | None = None,
    ) -> None:
        """Send COMMAND_LONG ``command`` (params padded with 0 to 7) reliably.

        Sent now if no command with this id is outstanding, else when the ones before it have
        completed (FIFO). Resent every ``ack_timeout_s`` with ``confirmation`` 1, 2, ... up to
        ``retries`` times; an IN_PROGRESS ACK stops the resending and waits
        ``progress_timeout_s`` for the next ACK. ``on_done(result)`` fires once: the final
        MAV_RESULT, or -1 (:data:`NO_ACK`) when the last try or the progress wait went
        unanswered (or the link was closed).
        """
        if len(params) > 7:
            raise ValueError(f"COMMAND_LONG has 7 params, got {len(params)}")
        if self._closed:
            self._fire(on_done, NO_ACK)
            return
        p = tuple(float(x) for x in params) + (0.0,) * (7 - len(params))
        queue = self._commands.setdefault(int(command), deque())
        queue.append(_Command(int(command), p, on_done))
        if len(queue) == 1:
            self._transmit(queue[0])

    def busy(self, command: int) -> bool:
        """A command with this id is outstanding or queued (or, for NAV_TAKEOFF on PX4, its
        take-off altitude is still being set)."""
        return bool(self._commands.get(command)) or self._preparing.get(command, 0) > 0

    def _transmit(self, c: _Command) -> None:
        self.master.mav.command_long_send(
            self.target_system, MAV.MAV_COMP_ID_AUTOPILOT1, c.command, c.sent & 0xFF, *c.params
        )
        c.sent += 1
        c.sent_at_s = self.clock()

    def _finish_command(self, command: int, result: int) -> None:
        """Complete the outstanding ``command``: send the next one with its id, then call back."""
        queue = self._commands[command]
        done = queue.popleft()
        if queue:
            self._transmit(queue[0])
        else:
            del self._commands[command]
        self._fire(done.on_done, result)

    def _for_us(self, msg) -> bool:
        """COMMAND_ACK's target fields (0 in MAVLink 1 and from old stacks: anyone) are ours."""
        ts, tc = int(msg.target_system), int(msg.target_component)
        return ts in (0, self.source_system) and tc in (0, self.source_component)

    def _on_command_ack(self, msg) -> None:
        if not self._for_us(msg):
            self._count("ack_other_target")  # another GCS's command
            return
        command, result = int(msg.command), int(msg.result)
        self.acks[command] = result
        queue = self._commands.get(command)
        if not queue:
            self._count("ack_unmatched")  # e.g. the answer to a retransmission after the first
            return
        if result == MAV.MAV_RESULT_IN_PROGRESS:
            queue[0].in_progress = True
            queue[0].sent_at_s = self.clock()
            return
        self._finish_command(command, result)

    def _service_commands(self) -> None:
        now = self.clock()
        for command, queue in list(self._commands.items()):
            head = queue[0]
            wait = self.progress_timeout_s if head.in_progress else self.ack_timeout_s
            if now - head.sent_at_s < wait:
                continue
            if head.in_progress or head.sent > self.retries:
                self._count("command_timeout")
                self._finish_command(command, NO_ACK)
            else:
                self._transmit(head)

    # --- parameter protocol ---------------------------------------------------------------------
    def get_param(self, name: str, on_done: Callable[[float | int | None], None]) -> None:
        """Read parameter ``name`` (PARAM_REQUEST_READ, retried like a command): ``on_done`` gets
        the decoded value (an int for integer types), or None if no PARAM_VALUE came."""
        self._param_enqueue(_ParamOp(name, None, on_done))

    def set_param(
        self, name: str, value: float, on_done: Callable[[bool], None] | None = None
    ) -> None:
        """Set parameter ``name`` to ``value``: read it first (unless its MAV_PARAM_TYPE is
        already known) to learn its type, then PARAM_SET with that type's encoding
        (:func:`encode_param_value`: PX4 bytewise, ArduPilot C-cast), resent until a PARAM_VALUE
        echoes the value (float32 equality); ``on_done(True)``, or ``on_done(False)`` after the
        retries of either step, for an unknown parameter, or for a value the type cannot hold."""
        self._param_enqueue(_ParamOp(name, float(value), on_done))

    def set_param_bits(
        self, name: str, bits: int, on_done: Callable[[bool], None] | None = None
    ) -> None:
        """Set ``bits`` in integer parameter ``name``, keeping its other bits (e.g. ArduPilot
        GUID_OPTIONS :data:`GUID_OPTIONS_THRUST_IS_THRUST`): read, then :meth:`set_param` the
        union unless the bits are set already. ``on_done(True)`` once they are set."""

        def got(value: float | int | None) -> None:
            if not isinstance(value, int):  # unanswered, or not an integer parameter
                self._fire(on_done, False)
            elif value | bits == value:
                self._fire(on_done, True)
            else:
                self.set_param(name, value | bits, on_done)

        self.get_param(name, got)

    def _param_enqueue(self, op: _ParamOp) -> None:
        if len(op.name.encode()) > 16:
            raise ValueError(f"parameter names have at most 16 characters: {op.name!r}")
        if self._closed:
            self._fire(op.on_done, None if op.value is None else False)
            return
        queue = self._param_ops.setdefault(op.name, deque())
        queue.append(op)
        if len(queue) == 1:
            self._param_begin(op)

    def _param_begin(self, op: _ParamOp) -> None:
        ptype = self.param_types.get(op.name)
        if op.value is not None and ptype is not None:
            self._param_write(op, ptype)
        else:
            self._param_transmit(op)

    def _param_write(self, op: _ParamOp, ptype: int) -> None:
        try:
            op.encoded = encode_param_value(op.value, ptype, self.param_bytewise)
        except ValueError:
            self._count("param_unencodable")
            self._finish_param(op.name, False)
            return
        op.writing, op.ptype, op.sent = True, ptype, 0
        self._param_transmit(op)

    def _param_transmit(self, op: _ParamOp) -> None:
        name = op.name.encode()
        if op.writing:
            self.master.mav.param_set_send(
                self.target_system, MAV.MAV_COMP_ID_AUTOPILOT1, name, op.encoded, op.ptype
            )
        else:
            self.master.mav.param_request_read_send(
                self.target_system, MAV.MAV_COMP_ID_AUTOPILOT1, name, -1
            )
        op.sent += 1
        op.sent_at_s = self.clock()

    def _finish_param(self, name: str, result: object) -> None:
        queue = self._param_ops[name]
        done = queue.popleft()
        if queue:
            self._param_begin(queue[0])
        else:
            del self._param_ops[name]
        self._fire(done.on_done, result)

    def _on_param_value(self, msg) -> None:
        name, ptype, field_value = msg.param_id, int(msg.param_type), float(msg.param_value)
        value = decode_param_value(field_value, ptype, self.param_bytewise)
        self.param_types[name], self.params[name] = ptype, value
        queue = self._param_ops.get(name)
        if not queue:
            return
        op = queue[0]
        if op.value is None:
            self._finish_param(name, value)
        elif not op.writing:
            self._param_write(op, ptype)
        elif same_float32(field_value, op.encoded):
            self._finish_param(name, True)
        # else: an older value (a stale answer, or the set was refused): the retries go on

    def _service_params(self) -> None:
        now = self.clock()
        for name, queue in list(self._param_ops.items()):
            op = queue[0]
            if now - op.sent_at_s < self.ack_timeout_s:
                continue
            if op.sent > self.retries:
                self._count("param_timeout")
                self._finish_param(name, None if op.value is None else False)
            else:
                self._param_transmit(op)

    # --- commands -------------------------------------------------------------------------------
    def set_message_interval(
        self, message_id: int, rate_hz: float, on_done: Callable[[int], None] | None = None
    ) -> None:
        """Stream ``message_id`` at ``rate_hz`` (0: stop it, as interval -1 asks)."""
        interval = -1.0 if rate_hz <= 0 else 1e6 / rate_hz
        self.command(MAV.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, interval, on_done=on_done)

    def arm(self, on_done: Callable[[int], None] | None = None) -> None:
        self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 1, on_done=on_done)

    def disarm(self, force: bool = False, on_done: Callable[[int], None] | None = None) -> None:
        self.command(MAV.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0, on_done=on_done)

    def takeoff(self, altitude_m: float, on_done: Callable[[int], None] | None = None) -> None:
        """Take off to ``altitude_m`` above the vehicle; ``on_done`` gets NAV_TAKEOFF's
        MAV_RESULT once (-1 if the parameter or the command never confirmed).

        ArduPilot: MAV_CMD_NAV_TAKEOFF with param7 = the altitude relative to home (GUIDED,
        armed).

        PX4 reads a finite param7 as an *AMSL* altitude and a NaN one as "MIS_TAKEOFF_ALT above
        the current altitude": ``Navigator::run()`` copies param7 into the take-off triplet's
        ``alt`` (src/modules/navigator/navigator_main.cpp, VEHICLE_CMD_NAV_TAKEOFF) and
        ``Takeoff::set_takeoff_position()`` (src/modules/navigator/takeoff.cpp) uses it if finite,
        else ``global_position.alt + MIS_TAKEOFF_ALT`` ("Using default takeoff altitude");
        ``FlightTaskTakeoff::applyCommandParameters`` treats param7 the same way. The
        companion knows no AMSL altitude it could trust (GPS_GLOBAL_ORIGIN is the EKF origin,
        not the ground under the vehicle), so on PX4 MIS_TAKEOFF_ALT is set to ``altitude_m``
        through the parameter protocol and NAV_TAKEOFF (param7 NaN) is sent once PX4 has echoed
        it. The parameter keeps the value afterwards (PX4 saves it). :meth:`busy` of
        MAV_CMD_NAV_TAKEOFF is true from the start.
        """
        if not math.isfinite(altitude_m):
            raise ValueError(f"take-off altitude must be finite, got {altitude_m!r}")
        cmd = MAV.MAV_CMD_NAV_TAKEOFF
        if self.flavour == "ardupilot":
            self.command(cmd, 0, 0, 0, 0, 0, 0, altitude_m, on_done=on_done)
            return
        self._preparing[cmd] = self._preparing.get(cmd, 0) + 1

        def altitude_set(ok: bool) -> None:
            self._preparing[cmd] -= 1
            if not self._preparing[cmd]:
                del self._preparing[cmd]
            if not ok:
                self._fire(on_done, NO_ACK)
                return
            nan = math.nan
            self.command(cmd, nan, 0, 0, nan, nan, nan, nan, on_done=on_done)

        self.set_param("MIS_TAKEOFF_ALT", altitude_m, altitude_set)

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
        # plain floats: one row of three vectors (numpy on 3-vectors costs more than it does)
        ox, oy, oz = self._offset().tolist()
        px, py, pz = sp.position_m[i].tolist()
        fields = (
            (not mask & _IGNORE_POS, (px - ox, py - oy, pz - oz)),
            (not mask & _IGNORE_VEL, tuple(sp.velocity_mps[i].tolist())),
            (not mask & _IGNORE_ACC, tuple(sp.acceleration_mps2[i].tolist())),
        )
        yaw = (0.5 * math.pi - float(sp.yaw_rad[i]) + math.pi) % (2.0 * math.pi) - math.pi
        if not (all(math.isfinite(x) for used, xyz in fields if used for x in xyz)
                and math.isfinite(yaw)):  # fmt: skip
            self._count("non_finite_setpoint")
            return False
        # ENU -> NED (y, x, -z); the fields the mask ignores are NaN in the batch: MAVLink gets 0
        ned = [0.0 if math.isnan(c) else c for _, (x, y, z) in fields for c in (y, x, -z)]
        self.master.mav.set_position_target_local_ned_send(
            t_ms,
            self.target_system,
            MAV.MAV_COMP_ID_AUTOPILOT1,
            MAV.MAV_FRAME_LOCAL_NED,
            mask,
            *ned,
            yaw,
            0.0,
        )
        self.sent_setpoints += 1
        return True

    def send_position_hold(
        self,
        position_enu_m: np.ndarray,
        yaw_enu_rad: float,
        velocity_enu_mps: np.ndarray | None = None,
        acceleration_enu_mps2: np.ndarray | None = None,
    ) -> None:
        """A plain position setpoint (proof of life before OFFBOARD, or holding still); with a
        velocity and an acceleration, the three (a vehicle braking to a hold)."""
        pos = frames.enu_to_ned(np.asarray(position_enu_m) - self._offset())
        braking = velocity_enu_mps is not None and acceleration_enu_mps2 is not None
        vel = frames.enu_to_ned(velocity_enu_mps) if braking else np.zeros(3)
        acc = frames.enu_to_ned(acceleration_enu_mps2) if braking else np.zeros(3)
        mask = TYPE_MASK["position_velocity" if braking else "position"]
        t_ms = int((self.clock() - self._t0) * 1000) & 0xFFFFFFFF
        self.master.mav.set_position_target_local_ned_send(
            t_ms,
            self.target_system,
            MAV.MAV_COMP_ID_AUTOPILOT1,
            MAV.MAV_FRAME_LOCAL_NED,
            mask,
            *(float(x) for x in pos),
            *(float(x) for x in vel),
            *(float(x) for x in acc),
            float(frames.yaw_enu_to_ned(yaw_enu_rad)),
            0.0,
        )
        self.sent_setpoints += 1

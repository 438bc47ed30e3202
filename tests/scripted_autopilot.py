"""A scripted autopilot for tests: PX4 or ArduPilot as seen over MAVLink, in-process, deterministic.

:class:`ScriptedAutopilot` owns a UDP socket bound to ``127.0.0.1`` on a free port (port 0). The
companion connects to it: ``AutopilotLink(ap.connection, ap.system_id, clock=ap.clock)`` with
``ap.connection == "udpout:127.0.0.1:<port>"``. The autopilot answers the address of the last
datagram it received (as a UDP server does), so the companion must send first: its HEARTBEAT
(:meth:`AutopilotLink.send_heartbeat`, as ``wait_heartbeat`` and the app do) or any command;
:meth:`ScriptedAutopilot.handshake` does that and waits for the autopilot's HEARTBEAT.

No threads and no sleeping: the test drives both sides, ``link.poll(0)`` then ``ap.step(dt)``
(:meth:`ScriptedAutopilot.pump` loops that). ``step(dt)`` advances the shared
:class:`ManualClock` by ``dt``, reads every datagram that has arrived (loopback delivers a
datagram by the time ``sendto`` returns), answers it at once, moves the vehicle, and sends the
streams that are due (at most one of each per step, so a stream is capped at ``1/dt`` Hz).

What it does (trivially simple, on purpose; enough to exercise the companion's protocols):

- HEARTBEAT at 1 Hz (MAV_TYPE_QUADROTOR; autopilot 12 PX4 / 3 ArduPilot, component 1, system
  ``system_id``), ``custom_mode`` as the flavour encodes it (PX4: main mode in bits 16-23, sub
  mode in 24-31), MAV_MODE_FLAG_SAFETY_ARMED when armed. LOCAL_POSITION_NED (32), SYSTEM_TIME
  (2), ATTITUDE_QUATERNION (31, level, yaw 0) and EXTENDED_SYS_STATE (245) only at the rate last
  set by SET_MESSAGE_INTERVAL (interval -1: off, 0: default, i.e. off; HEARTBEAT's default is
  1 Hz). Every request applied is recorded in :attr:`interval_requests`, unsupported ids too.
- COMMAND_LONG addressed to it (system ``system_id`` or 0, component 1 or 0) is recorded in
  :attr:`commands` and answered with COMMAND_ACK addressed to its sender. A retransmission
  (``confirmation`` > 0, same id and params as the last command executed with that id) is
  acknowledged again with the same result but not executed again. Commands: ARM_DISARM (disarm
  in the air needs param2 21196), NAV_TAKEOFF, NAV_LAND, DO_SET_MODE, SET_MESSAGE_INTERVAL,
  REQUEST_MESSAGE (GPS_GLOBAL_ORIGIN only, sent after the ACK); others: UNSUPPORTED.
  :meth:`make_long_running` scripts IN_PROGRESS ACKs; ids in :attr:`unanswered_commands` are
  recorded and not answered.
- PX4 (modes ``PX4_MODES``): boots in POSCTL; mode changes always accepted while disarmed;
  OFFBOARD while armed needs a setpoint younger than COM_OF_LOSS_T (else TEMPORARILY_REJECTED),
  and falls back to AUTO.LOITER when they stop that long. NAV_TAKEOFF: AUTO.TAKEOFF to
  MIS_TAKEOFF_ALT above the current height if param7 is NaN, else to param7 - ``home[2]``
  (param7 is AMSL on PX4), climbing once armed, then AUTO.LOITER. NAV_LAND: AUTO.LAND.
- ArduPilot (modes ``ARDU_MODES``): boots in STABILIZE; NAV_TAKEOFF needs GUIDED, armed, on the
  ground and param7 > 0 (relative altitude), else FAILED; unknown modes FAILED. NAV_LAND: LAND.
- The vehicle: position follows the SET_POSITION_TARGET_LOCAL_NED setpoints in OFFBOARD/GUIDED
  (armed): first order towards a position (time constant ``POSITION_TAU_S``, velocity
  feed-forward added), or the velocity itself (the last one, however old, in GUIDED); speed
  capped at ``MAX_SPEED_MPS``. Take-off climbs at ``CLIMB_MPS``; land descends at ``LAND_MPS``
  and disarms on the ground; every other mode holds still; disarmed in the air, it drops.
  SET_ATTITUDE_TARGET is recorded but flies nothing.
- Parameters: PARAM_REQUEST_READ (by name or index), PARAM_REQUEST_LIST and PARAM_SET answered
  with PARAM_VALUE, integers encoded bytewise (PX4) or C-cast (ArduPilot); unknown names get no
  answer; PX4 ignores a PARAM_SET whose type differs from the parameter's (no echo). Tables:
  ``PX4_PARAMS`` (MIS_TAKEOFF_ALT REAL32 ...), ``ARDU_PARAMS`` (GUID_OPTIONS INT32 ...).

For tests: :meth:`pilot_set_mode` (a mode change by RC or a GCS), :meth:`freeze_telemetry`
(LOCAL_POSITION_NED stops, heartbeats go on), :meth:`silence` (link lost: nothing sent, nothing
received), :attr:`drop_in` / :attr:`drop_out` (probability that a datagram is lost on the way
in / out, drawn from ``random.Random(seed)``), :meth:`send` (inject any message), the records
:attr:`received` (every message that got through, in order), :attr:`commands`,
:attr:`setpoints`, :attr:`statustexts`, :attr:`param_sets`, :attr:`interval_requests`, and the
vehicle: :attr:`armed`, :attr:`mode`, :attr:`custom_mode`, :attr:`position_ned_m`,
:attr:`position_enu_m`, :attr:`velocity_ned_mps`, :attr:`landed_state`, :meth:`param` (the
table itself is :attr:`params`, name -> [MAV_PARAM_TYPE, value]: edit or delete entries before
the test runs).

Example::

    ap = ScriptedAutopilot("px4", system_id=1, seed=7, drop_in=0.05, drop_out=0.05)
    link = AutopilotLink(ap.connection, ap.system_id, clock=ap.clock)
    assert ap.handshake(link)                      # HEARTBEATs both ways
    results = []
    link.arm(on_done=results.append)
    link.takeoff(10.0, on_done=results.append)     # PX4: MIS_TAKEOFF_ALT, then NAV_TAKEOFF
    assert ap.pump(link, 5.0, until=lambda: len(results) == 2)
    assert ap.pump(link, 10.0, until=lambda: ap.mode == "AUTO.LOITER")
    assert ap.position_enu_m[2] == pytest.approx(10.0)
    link.close(); ap.close()
"""

from __future__ import annotations

import math
import os
import random
import socket
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common  # noqa: E402

from companion.mavparam import decode_param_value, encode_param_value  # noqa: E402

M = common
FORCE_DISARM = 21196
PX4_MODES = {  # name -> (main, sub)
    "POSCTL": (3, 0),
    "OFFBOARD": (6, 0),
    "AUTO.TAKEOFF": (4, 2),
    "AUTO.LOITER": (4, 3),
    "AUTO.LAND": (4, 6),
}
ARDU_MODES = {"STABILIZE": 0, "GUIDED": 4, "LOITER": 5, "LAND": 9, "BRAKE": 17}
REAL32, INT16, INT32 = M.MAV_PARAM_TYPE_REAL32, M.MAV_PARAM_TYPE_INT16, M.MAV_PARAM_TYPE_INT32
PX4_PARAMS = {  # name -> (MAV_PARAM_TYPE, default)
    "MIS_TAKEOFF_ALT": (REAL32, 2.5),
    "COM_OF_LOSS_T": (REAL32, 1.0),
    "COM_OBL_RC_ACT": (INT32, 0),
    "MAV_SYS_ID": (INT32, 1),
}
ARDU_PARAMS = {
    "GUID_OPTIONS": (INT32, 0),
    "WPNAV_SPEED": (REAL32, 1000.0),
    "SYSID_THISMAV": (INT16, 1),
}
STREAMED = (  # the messages streamed when SET_MESSAGE_INTERVAL asks
    M.MAVLINK_MSG_ID_HEARTBEAT,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    M.MAVLINK_MSG_ID_SYSTEM_TIME,
    M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION,
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
)


class ManualClock:
    """A monotonic clock that only the test moves: ``clock()`` reads it, ``advance(dt)``."""

    def __init__(self, t0_s: float = 1000.0) -> None:
        self.t = t0_s

    def __call__(self) -> float:
        return self.t

    def advance(self, dt_s: float) -> None:
        if dt_s < 0:
            raise ValueError("a monotonic clock does not go back")
        self.t += dt_s


@dataclass
class ReceivedCommand:
    """One COMMAND_LONG as it arrived (retransmissions included)."""

    command: int
    confirmation: int
    params: tuple[float, ...]
    time_s: float
    executed: bool  # False: a retransmission acked again, or unanswered
    result: int | None  # the MAV_RESULT acknowledged first (None: not answered)


class ScriptedAutopilot:
    """See the module docstring. ``flavour`` "px4" or "ardupilot"; ``home`` (lat deg, lon deg,
    alt m AMSL) is GPS_GLOBAL_ORIGIN and the altitude PX4 take-off's param7 is relative to."""

    POSITION_TAU_S = 0.5
    MAX_SPEED_MPS = 10.0
    CLIMB_MPS = 2.0
    LAND_MPS = 1.0
    UNIX_AT_BOOT_S = 1.7e9

    def __init__(
        self,
        flavour: str = "px4",
        system_id: int = 1,
        *,
        clock: ManualClock | None = None,
        seed: int = 0,
        drop_in: float = 0.0,
        drop_out: float = 0.0,
        home: tuple[float, float, float] = (47.397742, 8.545594, 488.0),
    ) -> None:
        if flavour not in ("px4", "ardupilot"):
            raise ValueError(f"flavour must be px4 or ardupilot, not {flavour!r}")
        self.flavour, self.system_id, self.home = flavour, int(system_id), home
        self.clock = clock if clock is not None else ManualClock()
        self.drop_in, self.drop_out = drop_in, drop_out
        self._rng_in, self._rng_out = random.Random(seed), random.Random(seed + 1_000_003)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.peer: tuple[str, int] | None = None
        self.mav = M.MAVLink(None, srcSystem=self.system_id, srcComponent=1)
        self._parser = M.MAVLink(None)
        self._parser.robust_parsing = True
        self._boot_s = self.clock()
        # the vehicle
        self.armed = False
        self._px4 = flavour == "px4"
        self._mode = "POSCTL" if self._px4 else "STABILIZE"
        self.position_ned_m = np.zeros(3)
        self.velocity_ned_mps = np.zeros(3)
        self._target_z_m = 0.0  # take-off: the NED z to climb to
        self._setpoint: object | None = None  # the last SET_POSITION_TARGET_LOCAL_NED
        self._setpoint_s = -math.inf
        table = PX4_PARAMS if self._px4 else ARDU_PARAMS
        self.params: dict[str, list] = {name: [t, v] for name, (t, v) in table.items()}
        if "MAV_SYS_ID" in self.params:
            self.params["MAV_SYS_ID"][1] = self.system_id
        if "SYSID_THISMAV" in self.params:
            self.params["SYSID_THISMAV"][1] = self.system_id
        # streams: message id -> interval (s, inf: off), next send time
        self._interval_s = {m: math.inf for m in STREAMED}
        self._interval_s[M.MAVLINK_MSG_ID_HEARTBEAT] = 1.0
        self._next_s = dict.fromkeys(STREAMED, self.clock())
        self._frozen = self._silent = False
        # scripting and records
        self.unanswered_commands: set[int] = set()
        self._long_running: dict[int, tuple[float, float]] = {}  # id -> (duration, every)
        self._progress: dict[int, list] = {}  # id -> [result, done_at, next_at, to_sys, to_comp]
        self._last_executed: dict[int, tuple[tuple[float, ...], int]] = {}  # id -> params, result
        self.received: list = []
        self.commands: list[ReceivedCommand] = []
        self.setpoints: list = []
        self.statustexts: list[str] = []
        self.param_sets: list[tuple[str, float, float | int]] = []  # name, field, value applied
        self.interval_requests: list[tuple[int, float]] = []  # message id, interval_us
        self.dropped_in = self.dropped_out = 0

    # --- connection ---------------------------------------------------------------------------
    @property
    def connection(self) -> str:
        """What the companion's AutopilotLink connects to."""
        return f"udpout:127.0.0.1:{self.port}"

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> ScriptedAutopilot:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def send(self, msg) -> None:
        """Send one pymavlink message (built with :attr:`mav`'s ``*_encode``) to the peer,
        subject to :attr:`drop_out` and :meth:`silence`."""
        if self._silent or self.peer is None:
            return
        buf = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        if self.drop_out and self._rng_out.random() < self.drop_out:
            self.dropped_out += 1
            return
        self.sock.sendto(buf, self.peer)

    def send_statustext(self, text: str, severity: int = M.MAV_SEVERITY_INFO) -> None:
        self.send(self.mav.statustext_encode(severity, text.encode()[:50]))

    # --- driving ------------------------------------------------------------------------------
    def step(self, dt_s: float) -> int:
        """Advance the clock by ``dt_s``, handle what arrived, move the vehicle, send what is due.
        Returns the number of messages handled."""
        self.clock.advance(dt_s)
        n = self._receive()
        self._fly(dt_s)
        self._send_progress()
        self._send_streams()
        return n

    def pump(
        self,
        link,
        seconds: float,
        dt_s: float = 0.02,
        until: Callable[[], bool] | None = None,
    ) -> bool:
        """Run ``link.poll(0)`` then :meth:`step` (``dt_s``) for up to ``seconds`` of clock time.
        With ``until``: stop and return True as soon as it is true (checked after each step),
        False if it never was; without: True."""
        for _ in range(max(1, math.ceil(seconds / dt_s - 1e-9))):
            link.poll(0.0)
            self.step(dt_s)
            if until is not None and until():
                return True
        return until is None

    def handshake(self, link, timeout_s: float = 30.0, dt_s: float = 0.02) -> bool:
        """Send the link's HEARTBEAT once a second until the link has the autopilot's (its
        ``state.autopilot`` is set); False after ``timeout_s`` of clock time."""
        t_end = self.clock() + timeout_s
        while self.clock() < t_end:
            link.send_heartbeat()
            if self.pump(link, 1.0, dt_s, until=lambda: link.state.autopilot != 0):
                return True
        return False

    # --- test controls ------------------------------------------------------------------------
    def pilot_set_mode(self, mode: str | int) -> None:
        """A mode change made by someone else (RC or a GCS): a mode name of ``PX4_MODES`` /
        ``ARDU_MODES`` or the custom_mode number."""
        names = PX4_MODES if self._px4 else ARDU_MODES
        name = next((n for n in names if mode in (n, self._custom_mode_of(n))), None)
        if name is None:
            raise ValueError(f"unknown {self.flavour} mode {mode!r}")
        self._enter_mode(name)

    def freeze_telemetry(self, frozen: bool = True) -> None:
        """LOCAL_POSITION_NED stops (True) or resumes; heartbeats and the rest go on."""
        self._frozen = frozen

    def silence(self, silent: bool = True) -> None:
        """Link lost (True): nothing is sent and what arrives is discarded; the vehicle flies on."""
        self._silent = silent

    def make_long_running(
        self, command: int, duration_s: float, progress_every_s: float = 0.5
    ) -> None:
        """From now on ``command`` executes at once but is acknowledged IN_PROGRESS at once and
        then every ``progress_every_s``, and with its result after ``duration_s``."""
        self._long_running[command] = (duration_s, progress_every_s)

    # --- the vehicle --------------------------------------------------------------------------
    @property
    def mode(self) -> str:
        return self._mode

    @property
    def custom_mode(self) -> int:
        return self._custom_mode_of(self._mode)

    def _custom_mode_of(self, name: str) -> int:
        if self._px4:
            main, sub = PX4_MODES[name]
            return (main << 16) | (sub << 24)
        return ARDU_MODES[name]

    @property
    def position_enu_m(self) -> np.ndarray:
        n, e, d = self.position_ned_m
        return np.array([e, n, -d])

    @property
    def on_ground(self) -> bool:
        return self.position_ned_m[2] >= -0.05

    @property
    def landed_state(self) -> int:
        """MAV_LANDED_STATE: 1 on the ground, 2 in the air, 3 taking off, 4 landing."""
        if self._mode in ("AUTO.LAND", "LAND") and self.armed and not self.on_ground:
            return M.MAV_LANDED_STATE_LANDING
        if self.armed and self.position_ned_m[2] > self._target_z_m + 0.1:
            return M.MAV_LANDED_STATE_TAKEOFF
        return M.MAV_LANDED_STATE_ON_GROUND if self.on_ground else M.MAV_LANDED_STATE_IN_AIR

    def param(self, name: str) -> float | int:
        """The parameter's current value."""
        return self.params[name][1]

    def _enter_mode(self, mode: str) -> None:
        self._mode = mode
        if mode not in ("AUTO.TAKEOFF", "GUIDED"):  # a take-off climb ends where it is
            self._target_z_m = max(self._target_z_m, self.position_ned_m[2])

    def _offboard_fresh(self) -> bool:
        loss_s = self.params.get("COM_OF_LOSS_T", (REAL32, 1.0))[1]
        return self.clock() - self._setpoint_s < float(loss_s)

    def _fly(self, dt_s: float) -> None:
        if self._px4 and self._mode == "OFFBOARD" and self.armed and not self._offboard_fresh():
            self._enter_mode("AUTO.LOITER")  # PX4's offboard-loss failsafe (Hold)
        v = self._velocity(dt_s)
        speed = float(np.linalg.norm(v))
        if speed > self.MAX_SPEED_MPS:
            v *= self.MAX_SPEED_MPS / speed
        p = self.position_ned_m
        p += v * dt_s
        if p[2] >= 0.0:  # the ground
            p[2], v[2] = 0.0, 0.0
            if self.armed and self._mode in ("AUTO.LAND", "LAND"):
                self.armed = False  # landed: disarm (PX4 then returns to Hold)
                if self._px4:
                    self._mode = "AUTO.LOITER"
        self.velocity_ned_mps = v

    def _velocity(self, dt_s: float) -> np.ndarray:
        """The vehicle's NED velocity for the next ``dt_s``, before the speed cap."""
        p, v = self.position_ned_m, np.zeros(3)
        if not self.armed:
            v[2] = 0.0 if self.on_ground else self.MAX_SPEED_MPS  # motors off: it drops
        elif self._mode in ("AUTO.LAND", "LAND"):
            v[2] = self.LAND_MPS
        elif p[2] > self._target_z_m + 1e-6:  # a take-off climb (PX4 AUTO.TAKEOFF, Ardu GUIDED)
            v[2] = -min(self.CLIMB_MPS, (p[2] - self._target_z_m) / dt_s)
        elif self._mode in ("OFFBOARD", "GUIDED") and self._setpoint is not None:
            v = self._setpoint_velocity()
        elif self._mode == "AUTO.TAKEOFF":  # reached: PX4 switches to Hold
            self._enter_mode("AUTO.LOITER")
        return v

    def _setpoint_velocity(self) -> np.ndarray:
        sp = self._setpoint
        mask = sp.type_mask
        vel = np.zeros(3) if mask & 0b111000 else np.array([sp.vx, sp.vy, sp.vz])
        if mask & 0b111:
            return vel
        return (np.array([sp.x, sp.y, sp.z]) - self.position_ned_m) / self.POSITION_TAU_S + vel

    # --- receiving ----------------------------------------------------------------------------
    def _receive(self) -> int:
        n = 0
        while True:
            try:
                data, addr = self.sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return n
            except OSError:  # ECONNREFUSED from an earlier send to a closed peer
                continue
            if self._silent:
                continue
            if self.drop_in and self._rng_in.random() < self.drop_in:
                self.dropped_in += 1
                continue
            self.peer = addr
            try:
                msgs = self._parser.parse_buffer(data) or []
            except M.MAVError:
                continue
            for msg in msgs:
                if msg.get_type() != "BAD_DATA":
                    n += 1
                    self.received.append(msg)
                    self._dispatch(msg)

    def _for_me(self, msg) -> bool:
        return msg.target_system in (0, self.system_id) and msg.target_component in (0, 1)

    def _dispatch(self, msg) -> None:
        kind = msg.get_type()
        if kind == "STATUSTEXT":
            self.statustexts.append(msg.text)
        elif not hasattr(msg, "target_system") or not self._for_me(msg):
            return
        elif kind == "COMMAND_LONG":
            self._on_command(msg)
        elif kind in ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET"):
            self.setpoints.append(msg)
            self._setpoint_s = self.clock()
            if kind == "SET_POSITION_TARGET_LOCAL_NED" and msg.coordinate_frame == 1:
                self._setpoint = msg
        elif kind == "PARAM_REQUEST_READ":
            names = list(self.params)
            name = names[msg.param_index] if 0 <= msg.param_index < len(names) else msg.param_id
            if name in self.params:
                self._send_param(name)
        elif kind == "PARAM_REQUEST_LIST":
            for name in self.params:
                self._send_param(name)
        elif kind == "PARAM_SET":
            self._on_param_set(msg)

    # --- commands -----------------------------------------------------------------------------
    def _on_command(self, msg) -> None:
        cmd, conf = int(msg.command), int(msg.confirmation)
        params = tuple(float(getattr(msg, f"param{i}")) for i in range(1, 8))
        rec = ReceivedCommand(cmd, conf, params, self.clock(), False, None)
        self.commands.append(rec)
        if cmd in self.unanswered_commands:
            return
        last = self._last_executed.get(cmd)
        if conf > 0 and last is not None and _same(last[0], params):
            rec.result = M.MAV_RESULT_IN_PROGRESS if cmd in self._progress else last[1]
        else:
            rec.executed, rec.result = True, self._execute(cmd, params)
            self._last_executed[cmd] = (params, rec.result)
            if cmd in self._long_running:
                duration, every = self._long_running[cmd]
                now = self.clock()
                to = (msg.get_srcSystem(), msg.get_srcComponent())
                self._progress[cmd] = [rec.result, now + duration, now + every, *to]
                rec.result = M.MAV_RESULT_IN_PROGRESS
        self._ack(cmd, rec.result, msg.get_srcSystem(), msg.get_srcComponent())
        if rec.executed and cmd == M.MAV_CMD_REQUEST_MESSAGE and rec.result == 0:
            lat, lon, alt = self.home
            t_us = int((self.clock() - self._boot_s) * 1e6)
            self.send(
                self.mav.gps_global_origin_encode(
                    int(lat * 1e7), int(lon * 1e7), int(alt * 1e3), t_us
                )
            )

    def _ack(self, cmd: int, result: int, to_system: int, to_component: int) -> None:
        progress = 255 if result == M.MAV_RESULT_IN_PROGRESS else 0
        self.send(self.mav.command_ack_encode(cmd, result, progress, 0, to_system, to_component))

    def _send_progress(self) -> None:
        now = self.clock()
        for cmd, (result, done_at, next_at, to_sys, to_comp) in list(self._progress.items()):
            if now >= done_at:
                del self._progress[cmd]
                self._ack(cmd, result, to_sys, to_comp)
            elif now >= next_at:
                self._progress[cmd][2] = next_at + self._long_running[cmd][1]
                self._ack(cmd, M.MAV_RESULT_IN_PROGRESS, to_sys, to_comp)

    def _execute(self, cmd: int, p: tuple[float, ...]) -> int:
        """Carry out one command; its MAV_RESULT."""
        if cmd == M.MAV_CMD_COMPONENT_ARM_DISARM:
            return self._arm(p[0] == 1.0, p[1] == FORCE_DISARM)
        if cmd == M.MAV_CMD_NAV_TAKEOFF:
            return self._takeoff(p[6])
        if cmd == M.MAV_CMD_NAV_LAND:
            self._enter_mode("AUTO.LAND" if self._px4 else "LAND")
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_DO_SET_MODE:
            return self._set_mode(int(p[0]), int(p[1]), int(p[2]))
        if cmd == M.MAV_CMD_SET_MESSAGE_INTERVAL:
            msg_id, interval_us = int(p[0]), p[1]
            self.interval_requests.append((msg_id, interval_us))
            if msg_id in STREAMED:
                default = 1.0 if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT else math.inf
                off = interval_us < 0 or (interval_us == 0 and default == math.inf)
                self._interval_s[msg_id] = (
                    math.inf if off else default if interval_us == 0 else interval_us * 1e-6
                )
                self._next_s[msg_id] = self.clock()
            return M.MAV_RESULT_ACCEPTED
        if cmd == M.MAV_CMD_REQUEST_MESSAGE:
            ok = int(p[0]) == M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN
            return M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_DENIED
        return M.MAV_RESULT_UNSUPPORTED

    def _arm(self, arm: bool, force: bool) -> int:
        fail = M.MAV_RESULT_DENIED if self._px4 else M.MAV_RESULT_FAILED
        if not arm:
            if not self.on_ground and not force:
                return fail
            self.armed = False
            return M.MAV_RESULT_ACCEPTED
        if self.armed:
            return M.MAV_RESULT_ACCEPTED
        if self._mode in ("AUTO.LAND", "LAND"):
            return M.MAV_RESULT_TEMPORARILY_REJECTED if self._px4 else fail
        if self._mode == "OFFBOARD" and not self._offboard_fresh():
            return M.MAV_RESULT_TEMPORARILY_REJECTED
        self.armed = True
        return M.MAV_RESULT_ACCEPTED

    def _takeoff(self, param7: float) -> int:
        z = self.position_ned_m[2]
        if self._px4:
            height = self.param("MIS_TAKEOFF_ALT") if math.isnan(param7) else param7 - self.home[2]
            self._target_z_m = min(z, z - height if math.isnan(param7) else -height)
            self._mode = "AUTO.TAKEOFF"
            return M.MAV_RESULT_ACCEPTED
        if self._mode != "GUIDED" or not self.armed or not self.on_ground or not param7 > 0:
            return M.MAV_RESULT_FAILED
        self._target_z_m = -param7
        return M.MAV_RESULT_ACCEPTED

    def _set_mode(self, base: int, main: int, sub: int) -> int:
        if not base & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return M.MAV_RESULT_DENIED
        if self._px4:
            name = next((n for n, ms in PX4_MODES.items() if ms == (main, sub)), None)
            if name is None:
                return M.MAV_RESULT_DENIED
            if name == "OFFBOARD" and self.armed and not self._offboard_fresh():
                return M.MAV_RESULT_TEMPORARILY_REJECTED
        else:
            name = next((n for n, m in ARDU_MODES.items() if m == main), None)
            if name is None:
                return M.MAV_RESULT_FAILED
        self._enter_mode(name)
        return M.MAV_RESULT_ACCEPTED

    # --- parameters ---------------------------------------------------------------------------
    def _send_param(self, name: str) -> None:
        ptype, value = self.params[name]
        field = encode_param_value(value, ptype, bytewise=self._px4)
        index = list(self.params).index(name)
        self.send(self.mav.param_value_encode(name.encode(), field, ptype, len(self.params), index))

    def _on_param_set(self, msg) -> None:
        name = msg.param_id
        if name not in self.params:
            return  # neither PX4 nor ArduPilot answers an unknown name
        ptype = self.params[name][0]
        if self._px4 and msg.param_type != ptype:
            return  # PX4: "param types mismatch", no echo
        value = decode_param_value(msg.param_value, ptype, bytewise=self._px4)
        self.params[name][1] = value
        self.param_sets.append((name, float(msg.param_value), value))
        self._send_param(name)

    # --- sending ------------------------------------------------------------------------------
    def _send_streams(self) -> None:
        now = self.clock()
        for msg_id in STREAMED:
            interval = self._interval_s[msg_id]
            if interval == math.inf or now < self._next_s[msg_id]:
                continue
            self._next_s[msg_id] = max(self._next_s[msg_id] + interval, now)
            msg = self._stream_message(msg_id, now)
            if msg is not None:
                self.send(msg)

    def _stream_message(self, msg_id: int, now: float):
        boot_ms = int((now - self._boot_s) * 1000) & 0xFFFFFFFF
        if msg_id == M.MAVLINK_MSG_ID_HEARTBEAT:
            base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            if self.armed:
                base |= M.MAV_MODE_FLAG_SAFETY_ARMED
            status = M.MAV_STATE_ACTIVE if self.armed else M.MAV_STATE_STANDBY
            autopilot = M.MAV_AUTOPILOT_PX4 if self._px4 else M.MAV_AUTOPILOT_ARDUPILOTMEGA
            return self.mav.heartbeat_encode(
                M.MAV_TYPE_QUADROTOR, autopilot, base, self.custom_mode, status, 3
            )
        if msg_id == M.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            if self._frozen:
                return None
            (x, y, z), (vx, vy, vz) = self.position_ned_m, self.velocity_ned_mps
            return self.mav.local_position_ned_encode(boot_ms, x, y, z, vx, vy, vz)
        if msg_id == M.MAVLINK_MSG_ID_SYSTEM_TIME:
            unix_us = int((self.UNIX_AT_BOOT_S + now - self._boot_s) * 1e6)
            return self.mav.system_time_encode(unix_us, boot_ms)
        if msg_id == M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION:
            return self.mav.attitude_quaternion_encode(boot_ms, 1.0, 0.0, 0.0, 0.0, 0, 0, 0)
        return self.mav.extended_sys_state_encode(M.MAV_VTOL_STATE_UNDEFINED, self.landed_state)


def _same(a: tuple[float, ...], b: tuple[float, ...]) -> bool:
    """Equal params, NaN equal to NaN (PX4's "unset")."""
    return all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in zip(a, b, strict=True))

"""The command protocol of a simulated vehicle: COMMAND_LONG and COMMAND_INT (and SET_MODE) to
its commander, each answered with a COMMAND_ACK, and the messages a command asks for
(REQUEST_MESSAGE, AUTOPILOT_VERSION, PROTOCOL_VERSION, HOME_POSITION)."""

from __future__ import annotations

import math
import os
import struct
from dataclasses import dataclass
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # for any mavutil import after us: MAVLink 2 framing

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (after MAVLINK20)

from companion.mavconst import px4_main_sub  # noqa: E402
from sim_bridge.commander import AckResult, FailureType, FailureUnit  # noqa: E402
from sim_bridge.mavlink_transport import SEVERITY_INFO, SEVERITY_WARNING, Link  # noqa: E402
from sim_bridge.telemetry import (  # noqa: E402
    ENCODERS,
    I_HOME_ALT_MM,
    ID_AUTOPILOT_VERSION,
    ID_HEARTBEAT,
    ID_HOME_POSITION,
    ID_PROTOCOL_VERSION,
    _raw_frame,
)

MAV = mavlink2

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


class CommandHandlers:
    """The command handlers of a vehicle's endpoint (mixed into
    :class:`~sim_bridge.mavlink_link.VehicleEndpoint`, whose ``_commands`` maps each command
    number to its ``_cmd_*`` method).

    Uses the endpoint's ``sim``, ``index``, ``sysid``, ``compid``, ``flavour``, ``_px4``,
    ``commander``, ``params``, ``links``, ``mavlink_blocked`` and ``_commands``.
    """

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

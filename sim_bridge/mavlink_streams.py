"""Telemetry streams of the simulator's links: PX4's default stream rates per link mode, the
streamable messages by name, and each link's stream schedule (SET_MESSAGE_INTERVAL,
MESSAGE_INTERVAL), which also sends a requested parameter list in bursts."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from companion.mavsign import keep_timestamp
from sim_bridge.telemetry import (
    ENCODERS,
    ID_ALTITUDE,
    ID_ATTITUDE,
    ID_ATTITUDE_QUATERNION,
    ID_BATTERY_STATUS,
    ID_EXTENDED_SYS_STATE,
    ID_GLOBAL_POSITION_INT,
    ID_GPS_GLOBAL_ORIGIN,
    ID_GPS_RAW_INT,
    ID_HEARTBEAT,
    ID_HOME_POSITION,
    ID_LOCAL_POSITION_NED,
    ID_SYS_STATUS,
    ID_SYSTEM_TIME,
    ID_VFR_HUD,
)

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

#: PARAM_VALUE messages sent per chunk while answering PARAM_REQUEST_LIST.
PARAM_LIST_BURST = 8


@dataclass
class _Stream:
    msg_id: int
    default_interval_s: float  # 0: not streamed by default
    interval_s: float  # 0: disabled
    next_due: float = 0.0


class StreamSchedule:
    """A link's stream schedule (mixed into :class:`~sim_bridge.mavlink_transport.Link`).

    Uses the link's ``endpoint`` (its ``sim``, ``index``, ``stream_rates``, ``params`` and
    ``param_value``), ``mode``, ``mav``, ``streams`` (message id: :class:`_Stream`),
    ``_next_any`` (the earliest ``next_due`` of all streams), ``param_queue`` and ``send``.
    """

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

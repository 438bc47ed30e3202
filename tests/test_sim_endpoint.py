"""The MAVLink face of the failsafes and of fault injection (sim_bridge.mavlink_link), with no
sockets: one :class:`~sim_bridge.mavlink_link.VehicleEndpoint` over an in-memory link, fed by a
pymavlink client encoder, its vehicle flown by the commander over the 1 kHz flight stack.

Given/when/then on the simulated clock (every time below is simulated time).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import common as mav2  # noqa: E402

from companion import frames  # noqa: E402
from companion.config import load_vehicle  # noqa: E402
from companion.mavconst import (  # noqa: E402
    PX4_MAIN_AUTO,
    PX4_SUB_AUTO_LAND,
    px4_custom_mode,
)
from companion.mavparam import encode_param_value  # noqa: E402
from sim_bridge import mavlink_link as ml  # noqa: E402
from sim_bridge import telemetry as tl  # noqa: E402
from sim_bridge.commander import (  # noqa: E402
    AckResult,
    Commander,
    Mode,
)
from sim_bridge.failsafe import BatteryWarning  # noqa: E402
from sim_bridge.flight_stack import M_CLIMB_RATE_THRUST, Swarm, gains_from_params  # noqa: E402
from sim_bridge.params import ParamType, SimParams  # noqa: E402
from sim_bridge.server import DEFAULT_HOME  # noqa: E402

DT = 0.02
ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED = 0, 1, 2, 3
INJECT = 420
GPS, DISTANCE_SENSOR, BATTERY, RC, MAVLINK_SIGNAL = 4, 7, 100, 104, 105
OK, OFF, STUCK = 0, 1, 2
LAND_MODE = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)


class MemoryLink(ml.Link):
    """A link whose datagrams stay in memory (:attr:`sent`)."""

    def __init__(self, endpoint: ml.VehicleEndpoint) -> None:
        super().__init__(endpoint, "mem", "onboard")
        self.sent: list = []
        self._parser = mav2.MAVLink(None, 0, 0)
        self._parser.robust_parsing = True

    def _transmit(self, data: bytes) -> None:
        self.sent += [m for m in self._parser.parse_buffer(data) or [] if m is not None]

    def poll(self) -> None:
        pass

    def close(self) -> None:
        pass


class Vehicle:
    """One simulated vehicle behind its endpoint: :meth:`run` steps the commander (50 Hz), the
    physics (1 kHz) and the endpoint's streams; :meth:`send` is a client (sysid 255)."""

    def __init__(
        self, flavour: str = "px4", overrides: dict | None = None, signing_key=None
    ) -> None:
        self.params = SimParams(flavour, overrides)
        self.cmd = Commander(self.params)
        self.swarm = Swarm(load_vehicle(), n=1, gains=gains_from_params(self.params))
        self.builder = tl.SnapshotBuilder(frames.MapProjection(*DEFAULT_HOME), np.zeros((1, 3)))
        self.ep = ml.VehicleEndpoint(0, self.cmd, self.params, self, signing_key=signing_key)
        self.link = MemoryLink(self.ep)
        self.ep.links.append(self.link)
        self.client = mav2.MAVLink(None, 255, 190)
        self.client.srcSystem, self.client.srcComponent = 255, 190

    # --- VehicleSim ----------------------------------------------------------------------
    def now_s(self) -> float:
        return self.swarm.state.t_s

    def snapshot(self, index: int) -> ml.TelemetrySnapshot:
        home = self.cmd.home_position_enu_m
        homes = np.zeros((1, 3)) if home is None else home[None, :]
        st = self.swarm.state
        return self.builder.build(st.t_s, st.x, self.swarm.thrust_setpoint, homes, [self.cmd])[0]

    def pose_enu(self, index: int):
        st = self.swarm.state
        return st.pos[0].copy(), st.quat[0].copy()

    def origin_enu(self, index: int) -> np.ndarray:
        return np.zeros(3)

    # --- driving -------------------------------------------------------------------------
    @property
    def t(self) -> float:
        return self.now_s()

    def send(self, msg) -> None:
        self.link._handle_bytes(msg.pack(self.client))
        self.link.flush()

    def command(self, command: int, *params: float):
        p = list(params) + [math.nan] * (7 - len(params))
        mark = len(self.link.sent)
        self.send(self.client.command_long_encode(1, 1, command, 0, *p))
        acks = [m for m in self.link.sent[mark:] if m.get_type() == "COMMAND_ACK"]
        assert len(acks) == 1
        return acks[0].result

    def run(self, seconds: float, until=None) -> bool:
        for _ in range(int(round(seconds / DT))):
            self.swarm.setpoints.set(0, self.cmd.update(self.t, self.swarm.state.vehicle(0)))
            self.swarm.step(int(round(DT / self.swarm.dt_s)))
            self.ep.service(self.t)
            if until is not None and until(self):
                return True
        return until is None

    def received(self, type: str, since: int = 0) -> list:
        return [m for m in self.link.sent[since:] if m.get_type() == type]

    def last(self, type: str):
        got = self.received(type)
        return got[-1] if got else None

    def hover(self, altitude: float = 5.0) -> None:
        self.params.set("MIS_TAKEOFF_ALT", altitude)
        assert self.cmd.arm(self.t) == AckResult.ACCEPTED
        assert self.cmd.takeoff(self.t) == AckResult.ACCEPTED
        assert self.run(20.0, until=lambda v: v.cmd.mode == Mode.HOLD and not v.cmd.landed)
        self.run(1.0)

    def set_param_int(self, name: str, value: int) -> None:
        spec = self.params.spec(name)
        bytewise = self.params.flavour == "px4"
        field = encode_param_value(value, spec.type, bytewise=bytewise)
        self.send(self.client.param_set_encode(1, 1, name.encode(), field, int(spec.type)))
        assert self.params[name] == value


# ==========================================================================================
# MAV_CMD_INJECT_FAILURE
# ==========================================================================================
def test_inject_failure_is_denied_unless_sys_failure_en_is_1():
    v = Vehicle()
    v.run(0.1)
    # given PX4's default SYS_FAILURE_EN 0: DENIED, and the GPS stays
    assert int(v.params["SYS_FAILURE_EN"]) == 0
    assert v.command(INJECT, GPS, OFF, 0) == DENIED
    assert v.cmd.gps_ok
    assert v.link.rejected["failure_injection_disabled"] == 1
    # when a client enables it (PARAM_SET INT32, bytewise as PX4), the same command works
    v.set_param_int("SYS_FAILURE_EN", 1)
    assert v.params.spec("SYS_FAILURE_EN").type == ParamType.INT32
    assert v.command(INJECT, GPS, OFF, 0) == ACCEPTED
    assert not v.cmd.gps_ok
    assert v.command(INJECT, GPS, OK, 0) == ACCEPTED
    assert v.cmd.gps_ok


def test_inject_failure_units_and_types_as_px4_sitl():
    v = Vehicle(overrides={"SYS_FAILURE_EN": 1})
    assert v.command(INJECT, GPS, STUCK, 0) == UNSUPPORTED
    assert v.command(INJECT, 0, OFF, 0) == UNSUPPORTED  # gyro: not simulated
    assert v.command(INJECT, RC, OFF, 0) == UNSUPPORTED  # the simulator has no RC
    assert v.command(INJECT, BATTERY, OFF, 1) == UNSUPPORTED  # battery instance 0 only
    assert v.command(INJECT, 3.9999, 0.6, 0.2) == ACCEPTED  # rounded: GPS (4), OFF (1)
    assert not v.cmd.gps_ok
    assert v.command(INJECT, BATTERY, OFF, 0) == ACCEPTED
    assert v.cmd.battery.forced_empty


def test_ardupilot_does_not_implement_inject_failure():
    v = Vehicle("ardupilot")
    assert v.command(INJECT, GPS, OFF, 0) == UNSUPPORTED
    assert v.cmd.gps_ok


def test_mavlink_signal_loss_drops_everything_but_the_injection():
    v = Vehicle(overrides={"SYS_FAILURE_EN": 1})
    assert v.command(INJECT, MAVLINK_SIGNAL, OFF, 0) == ACCEPTED
    # then a parameter read and a GCS heartbeat are dropped (counted), nothing answers
    mark = len(v.link.sent)
    v.send(v.client.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    v.send(v.client.heartbeat_encode(6, 8, 0, 0, 4, 3))
    assert v.received("PARAM_VALUE", mark) == []
    assert v.link.stats["rx_blocked"] == 2 and v.cmd._gcs_heard_t is None
    # when the signal is restored, messages are handled again
    assert v.command(INJECT, MAVLINK_SIGNAL, OK, 0) == ACCEPTED
    v.send(v.client.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert v.received("PARAM_VALUE", mark)


def test_mavlink_signal_loss_of_one_link_silences_it_both_ways():
    # given a vehicle with a companion link (instance 1) and a GCS link (instance 2)
    v = Vehicle(overrides={"SYS_FAILURE_EN": 1})
    gcs = MemoryLink(v.ep)
    v.ep.links.append(gcs)

    def over_gcs(msg) -> None:
        gcs._handle_bytes(msg.pack(v.client))
        gcs.flush()

    # when the GCS injects MAVLink signal loss on instance 1
    over_gcs(v.client.command_long_encode(1, 1, INJECT, 0, MAVLINK_SIGNAL, OFF, 1, 0, 0, 0, 0))
    assert [m.result for m in gcs.sent if m.get_type() == "COMMAND_ACK"] == [ACCEPTED]
    assert v.link.cut and not gcs.cut
    # then the companion link receives nothing and sends nothing, the GCS link goes on
    mark, gcs_mark = len(v.link.sent), len(gcs.sent)
    v.send(v.client.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    v.run(1.0)
    assert v.link.sent[mark:] == [] and v.link.stats["rx_blocked"] == 1
    assert v.link.stats["tx_blocked"] > 0
    assert any(m.get_type() == "HEARTBEAT" for m in gcs.sent[gcs_mark:])
    # when the GCS restores it, both directions work again
    over_gcs(v.client.command_long_encode(1, 1, INJECT, 0, MAVLINK_SIGNAL, OK, 1, 0, 0, 0, 0))
    v.send(v.client.param_request_read_encode(1, 1, b"MIS_TAKEOFF_ALT", -1))
    assert v.received("PARAM_VALUE", mark)
    # an instance the vehicle does not have is denied
    over_gcs(v.client.command_long_encode(1, 1, INJECT, 0, MAVLINK_SIGNAL, OFF, 3, 0, 0, 0, 0))
    assert [m.result for m in gcs.sent if m.get_type() == "COMMAND_ACK"][-1] == DENIED


def test_a_distance_sensor_failure_switches_the_obstacle_sensor_off_and_on():
    v = Vehicle(overrides={"SYS_FAILURE_EN": 1})
    assert v.command(INJECT, DISTANCE_SENSOR, OFF, 0) == ACCEPTED
    assert v.cmd.obstacle_sensor_off
    assert v.command(INJECT, DISTANCE_SENSOR, OK, 0) == ACCEPTED
    assert not v.cmd.obstacle_sensor_off


# ==========================================================================================
# telemetry of the failsafes
# ==========================================================================================
def test_gps_loss_on_the_wire_health_streams_mode_and_statustext():
    v = Vehicle(overrides={"SYS_FAILURE_EN": 1})
    v.hover()
    ss = v.last("SYS_STATUS")
    assert ss.onboard_control_sensors_health == tl.SENSORS_PRESENT  # all healthy
    # when the GPS is switched off
    assert v.command(INJECT, GPS, OFF, 0) == ACCEPTED
    mark = len(v.link.sent)
    v.run(2.0)
    # then GPS_RAW_INT stops, SYS_STATUS flags GPS and PREARM unhealthy (still present) and
    # the position (dead reckoning) is still streamed
    assert v.received("GPS_RAW_INT", mark) == []
    ss = v.received("SYS_STATUS", mark)[-1]
    assert ss.onboard_control_sensors_present & tl.SENSOR_GPS
    assert not ss.onboard_control_sensors_health & tl.SENSOR_GPS
    assert not ss.onboard_control_sensors_health & tl.SENSOR_PREARM_CHECK
    assert ss.onboard_control_sensors_health & tl.SENSOR_XY_POSITION_CONTROL
    assert v.received("LOCAL_POSITION_NED", mark) and v.received("GLOBAL_POSITION_INT", mark)
    # when EKF2_NOAID_TOUT has passed: Descend (AUTO.LAND, CRITICAL), the position streams
    # stop, XY_POSITION_CONTROL is unhealthy and a STATUSTEXT says why
    assert v.run(4.0, until=lambda v: v.cmd.mode == Mode.DESCEND)
    v.run(1.5)
    mark = len(v.link.sent)
    v.run(2.0)
    assert v.received("LOCAL_POSITION_NED", mark) == []
    assert v.received("GLOBAL_POSITION_INT", mark) == []
    assert v.received("ATTITUDE", mark) and v.received("ALTITUDE", mark)
    assert not v.last("SYS_STATUS").onboard_control_sensors_health & (tl.SENSOR_XY_POSITION_CONTROL)
    hb = v.received("HEARTBEAT", mark)[-1]
    assert (hb.custom_mode, hb.system_status) == (LAND_MODE, 5)
    texts = [(m.severity, m.text) for m in v.received("STATUSTEXT")]
    assert (2, "Failsafe: position lost: Descend") in texts
    # a REQUEST_MESSAGE for the position is DENIED while there is none
    assert v.command(512, ml.ID_LOCAL_POSITION_NED) == DENIED
    assert v.received("EXTENDED_SYS_STATE")[-1].landed_state == 4  # LANDING


def test_battery_on_the_wire_drain_charge_state_and_empty_injection():
    v = Vehicle(overrides={"SYS_FAILURE_EN": 1, "SIM_BAT_DRAIN": 30.0})
    v.hover()  # a few seconds armed
    assert v.command(512, ml.ID_BATTERY_STATUS) == ACCEPTED  # now, not the 0.5 Hz stream's
    assert v.command(512, ml.ID_SYS_STATUS) == ACCEPTED
    bs, ss = v.last("BATTERY_STATUS"), v.last("SYS_STATUS")
    pct = v.cmd.battery.remaining_pct
    assert 60 <= pct < 95 and ss.battery_remaining == pytest.approx(pct, abs=1)
    assert bs.battery_remaining == pytest.approx(pct, abs=1) and bs.charge_state == 1  # OK
    assert list(bs.voltages[:4]) == [round(1000 * v.cmd.battery.cell_v)] * 4
    assert ss.voltage_battery == pytest.approx(1000 * v.cmd.battery.voltage_v, abs=20)
    assert bs.current_battery == -1 and ss.current_battery == -1  # no current sensor
    # when the battery is switched off (PX4 SITL: forced empty)
    assert v.command(INJECT, BATTERY, OFF, 0) == ACCEPTED
    v.run(2.5)
    bs, ss = v.last("BATTERY_STATUS"), v.last("SYS_STATUS")
    assert v.cmd.battery.warning == BatteryWarning.EMERGENCY
    assert (bs.battery_remaining, bs.charge_state) == (0, 4)  # EMERGENCY
    assert bs.voltages[0] == 3600 and ss.battery_remaining == 0
    assert not ss.onboard_control_sensors_health & tl.SENSOR_BATTERY
    assert not ss.onboard_control_sensors_health & tl.SENSOR_PREARM_CHECK
    assert (0, "Emergency battery level, land immediately") in [
        (m.severity, m.text) for m in v.received("STATUSTEXT")
    ]


def test_sensors_health_bits():
    healthy = tl.sensors_health(True, True, BatteryWarning.NONE)
    assert healthy == tl.SENSORS_PRESENT
    low = tl.sensors_health(True, True, BatteryWarning.LOW)
    assert low == tl.SENSORS_PRESENT & ~tl.SENSOR_BATTERY  # still armable
    crit = tl.sensors_health(True, True, BatteryWarning.CRITICAL)
    assert crit == tl.SENSORS_PRESENT & ~(tl.SENSOR_BATTERY | tl.SENSOR_PREARM_CHECK)
    nogps = tl.sensors_health(False, True, BatteryWarning.NONE)
    assert nogps == tl.SENSORS_PRESENT & ~(tl.SENSOR_GPS | tl.SENSOR_PREARM_CHECK)


def test_gcs_heartbeats_reach_the_link_failsafe_and_its_statustext_goes_out():
    v = Vehicle(overrides={"NAV_DLL_ACT": 1})
    v.hover()
    # given a GCS heartbeat (type 6), then silence for COM_DL_LOSS_T
    v.send(v.client.heartbeat_encode(6, 8, 0, 0, 4, 3))
    assert v.run(11.0, until=lambda v: v.cmd.failsafe)
    texts = [m.text for m in v.received("STATUSTEXT")]
    assert "Connection to ground station lost" in texts
    assert "Failsafe: GCS link lost: Hold" in texts
    v.run(1.1)  # HEARTBEAT is 1 Hz
    assert v.last("HEARTBEAT").system_status == 5  # CRITICAL


# ==========================================================================================
# ArduPilot GUID_OPTIONS through the endpoint
# ==========================================================================================
def test_guid_options_bit_3_switches_set_attitude_target_thrust_to_thrust():
    v = Vehicle("ardupilot")
    v.run(0.1)
    assert v.cmd.set_mode_ardupilot(v.t, 4) == AckResult.ACCEPTED  # GUIDED
    q = [1.0, 0.0, 0.0, 0.0]

    def attitude_target(thrust: float):
        v.send(v.client.set_attitude_target_encode(0, 1, 1, 0b00000111, q, 0, 0, 0, thrust))
        return v.cmd._sp

    # given the default GUID_OPTIONS 0: the thrust field is a climb rate
    assert int(v.params["GUID_OPTIONS"]) == 0
    assert attitude_target(0.5).mask & M_CLIMB_RATE_THRUST
    # when bit 3 is set (PARAM_SET, cast as ArduPilot), it is thrust
    v.send(v.client.param_set_encode(1, 1, b"GUID_OPTIONS", 8.0, int(ParamType.INT32)))
    assert v.params["GUID_OPTIONS"] == 8
    sp = attitude_target(0.62)
    assert not sp.mask & M_CLIMB_RATE_THRUST and sp.thrust_norm == pytest.approx(0.62)
    # other bits do not matter
    v.params.set("GUID_OPTIONS", 1 | 16)
    assert attitude_target(0.5).mask & M_CLIMB_RATE_THRUST


def test_px4_thrust_is_always_thrust():
    v = Vehicle()
    v.run(0.1)
    v.send(v.client.set_attitude_target_encode(0, 1, 1, 7, [1, 0, 0, 0], 0, 0, 0, 0.55))
    sp = v.cmd._sp
    assert not sp.mask & M_CLIMB_RATE_THRUST and sp.thrust_norm == pytest.approx(0.55)
    assert "GUID_OPTIONS" not in v.params

"""Failsafes of the simulated autopilot (sim_bridge.failsafe, sim_bridge.commander): battery,
geofence, position estimate (GPS loss), GCS link loss and fault injection, both flavours.

Given/when/then on an injected clock: :class:`Kin` feeds the commander a vehicle state the test
sets (no physics, 50 Hz updates), so every timing below is exact simulated time; the few flight
checks (:class:`Flight`) close the loop with the 1 kHz flight stack.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.mavconst import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    px4_custom_mode,
)
from sim_bridge.commander import (
    AckResult,
    Commander,
    FailureType,
    FailureUnit,
    LandedState,
    Mode,
    SystemStatus,
)
from sim_bridge.dynamics import VehicleStateView
from sim_bridge.failsafe import (
    Action,
    BatteryWarning,
    Cause,
    SimBattery,
    delayed_failsafe_text,
    failsafe_text,
    geofence_breach,
    px4_battery_action,
    px4_gcs_loss_action,
    px4_geofence_action,
)
from sim_bridge.flight_stack import KIND_ATTITUDE, ControllerSetpoint, Swarm, gains_from_params
from sim_bridge.params import SimParams

SP = ControllerSetpoint
DT = 0.02  # commander period (50 Hz)
HOLD = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
LAND = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)
GCS, ONBOARD_CONTROLLER = 6, 18  # MAV_TYPE
GUIDED, LOITER, RTL, LAND_AP = 4, 5, 6, 9  # ArduCopter modes
FAST_DRAIN = {"SIM_BAT_DRAIN": 100.0, "SIM_BAT_MIN_PCT": 0.0}  # low +85 s, crit +93, emerg +95


class Kin:
    """A commander fed a vehicle state the test sets; :meth:`tick` is one 50 Hz update at the
    injected time :attr:`t` (then ``t`` advances by :data:`DT`)."""

    def __init__(self, flavour: str = "px4", overrides: dict | None = None) -> None:
        self.params = SimParams(flavour, overrides)
        self.cmd = Commander(self.params)
        self.t = 0.0
        self.pos = np.zeros(3)
        self.vel = np.zeros(3)
        self.on_ground = True
        self.sp = SP.off()
        self.messages: list[tuple[int, str]] = []
        self.stream: ControllerSetpoint | None = None

    def state(self) -> VehicleStateView:
        return VehicleStateView(
            self.pos.copy(),
            self.vel.copy(),
            np.array([1.0, 0, 0, 0]),
            np.zeros(3),
            np.zeros(4),
            self.on_ground,
        )

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            if self.stream is not None:
                assert self.cmd.on_setpoint(self.t, self.stream).accepted
            self.sp = self.cmd.update(self.t, self.state())
            self.messages += self.cmd.pop_messages()
            self.t += DT

    def advance(self, seconds: float) -> None:
        self.tick(int(round(seconds / DT)))

    def until(self, pred, seconds: float) -> bool:
        for _ in range(int(round(seconds / DT))):
            self.tick()
            if pred(self):
                return True
        return False

    def texts(self) -> list[str]:
        return [text for _, text in self.messages]

    def airborne(self, altitude: float = 10.0) -> None:
        """Armed and flying at ``altitude`` in PX4's Hold / ArduCopter's GUIDED."""
        self.tick()
        if self.cmd.flavour == "ardupilot":
            assert self.cmd.set_mode_ardupilot(self.t, GUIDED) == AckResult.ACCEPTED
        assert self.cmd.arm(self.t) == AckResult.ACCEPTED
        self.on_ground = False
        self.pos[2] = altitude
        self.tick(5)
        assert self.cmd.armed and not self.cmd.landed

    def offboard(self) -> None:
        """Streaming a position setpoint (here) and in OFFBOARD."""
        self.stream = SP.trajectory(position_enu_m=self.pos.copy(), yaw_rad=0.0)
        self.tick(5)
        assert self.cmd.set_mode_px4(self.t, PX4_MAIN_OFFBOARD) == AckResult.ACCEPTED
        self.tick()
        assert self.cmd.mode == Mode.OFFBOARD


# ==========================================================================================
# pure tables and texts
# ==========================================================================================
def test_px4_action_tables_follow_px4_numbering():
    assert px4_battery_action(0, BatteryWarning.LOW) == Action.WARN
    assert px4_battery_action(3, BatteryWarning.LOW) == Action.WARN  # low never acts
    assert [px4_battery_action(a, BatteryWarning.CRITICAL) for a in range(4)] == [
        Action.WARN,
        Action.RTL,
        Action.LAND,
        Action.RTL,
    ]
    assert [px4_battery_action(a, BatteryWarning.EMERGENCY) for a in range(4)] == [
        Action.WARN,
        Action.RTL,
        Action.LAND,
        Action.LAND,
    ]
    assert [px4_geofence_action(a) for a in range(6)] == [
        Action.NONE,
        Action.WARN,
        Action.HOLD,
        Action.RTL,
        Action.TERMINATE,
        Action.LAND,
    ]
    assert [px4_gcs_loss_action(a) for a in range(7)] == [
        Action.NONE,
        Action.HOLD,
        Action.RTL,
        Action.LAND,
        Action.NONE,
        Action.TERMINATE,
        Action.DISARM,
    ]


def test_geofence_breach_is_strictly_beyond_the_limits_and_zero_is_off():
    home = np.array([1.0, 2.0, 0.0])
    assert geofence_breach(home + [3.0, 4.0, 0.0], home, 5.0, 0.0) == (False, False)
    assert geofence_breach(home + [3.0, 4.01, 0.0], home, 5.0, 0.0) == (True, False)
    assert geofence_breach(home + [0.0, 0.0, 30.01], home, 0.0, 30.0) == (False, True)
    assert geofence_breach(home + [1e4, 0.0, 1e4], home, 0.0, 0.0) == (False, False)


def test_failsafe_texts_fit_one_statustext():
    for cause in Cause:
        for action in (
            Action.HOLD,
            Action.RTL,
            Action.LAND,
            Action.DESCEND,
            Action.DISARM,
            Action.TERMINATE,
        ):
            assert len(failsafe_text(cause, action)) <= 50
        for action in (Action.RTL, Action.LAND, Action.DESCEND):
            assert len(delayed_failsafe_text(cause, action, 25.0)) <= 50


# ==========================================================================================
# battery
# ==========================================================================================
def test_battery_drains_per_armed_second_holds_at_the_floor_and_is_full_when_disarmed():
    # given PX4 SITL's battery (60 s from full to empty, floor 50 %)
    p = SimParams("px4")
    bat = SimBattery(p)
    # when disarmed it stays full
    bat.update(0.0, armed=False)
    bat.update(30.0, armed=False)
    assert bat.remaining == 1.0 and bat.remaining_pct == 100
    # when armed at t = 30 s it drains linearly ...
    bat.update(30.0, armed=True)
    bat.update(45.0, armed=True)
    assert bat.remaining == pytest.approx(0.75)
    assert bat.voltage_v == pytest.approx(4 * (3.6 + 0.45 * 0.75))
    # ... down to SIM_BAT_MIN_PCT, which the defaults keep far above BAT_LOW_THR
    bat.update(200.0, armed=True)
    assert bat.remaining == pytest.approx(0.5) and bat.warning == BatteryWarning.NONE
    # then when disarmed it is full again
    bat.update(201.0, armed=False)
    assert bat.remaining == 1.0


def test_battery_warning_levels_are_strictly_below_the_thresholds_and_latch_while_armed():
    bat = SimBattery(SimParams("px4", FAST_DRAIN))
    bat.update(0.0, armed=True)
    for t, want in (
        (84.99, BatteryWarning.NONE),
        (85.01, BatteryWarning.LOW),
        (93.01, BatteryWarning.CRITICAL),
        (95.01, BatteryWarning.EMERGENCY),
    ):
        assert bat.update(t, armed=True) == want, t
    # the injected "empty" battery recovering does not lower the level while armed
    bat.params.set("SIM_BAT_MIN_PCT", 50.0)
    assert bat.update(96.0, armed=True) == BatteryWarning.EMERGENCY
    assert bat.update(97.0, armed=False) == BatteryWarning.NONE


def test_defaults_no_failsafe_in_an_eight_vehicle_100_s_mission():
    """Given eight PX4 vehicles with default parameters, flying OFFBOARD 100 s far from home
    (500 m out, 40 m up) with no GCS; then none leaves OFFBOARD, none says anything and every
    battery ends at 50 %, well above BAT_LOW_THR."""
    fleet = [Kin() for _ in range(8)]
    for k, kin in enumerate(fleet):
        kin.pos[:] = [3.0 * k, 0.0, 0.0]
        kin.airborne(5.0)
        kin.offboard()
    for step in range(int(100.0 / DT)):
        for kin in fleet:
            kin.pos += [0.0, 5.0 * DT, 0.4 * DT]
            kin.stream = SP.trajectory(position_enu_m=kin.pos.copy(), yaw_rad=0.0)
            kin.tick()
        if step % 500 == 0:
            assert all(kin.cmd.mode == Mode.OFFBOARD for kin in fleet)
    for kin in fleet:
        assert kin.cmd.mode == Mode.OFFBOARD and not kin.cmd.failsafe
        assert kin.messages == []
        assert kin.cmd.battery.remaining == pytest.approx(0.5)
        assert kin.cmd.battery.remaining > float(kin.params["BAT_LOW_THR"])
        assert kin.cmd.system_status == SystemStatus.ACTIVE


def test_px4_low_battery_only_warns():
    k = Kin(overrides=FAST_DRAIN)
    k.airborne()
    k.advance(86.0)  # below BAT_LOW_THR
    assert (4, "Low battery level, return advised") in k.messages
    assert k.cmd.mode == Mode.HOLD and not k.cmd.failsafe


def test_px4_com_low_bat_act_0_warns_at_critical_and_emergency():
    k = Kin(overrides=FAST_DRAIN)
    k.airborne()
    k.advance(96.0)
    assert k.messages == [
        (4, "Low battery level, return advised"),
        (2, "Critical battery level, land now"),
        (0, "Emergency battery level, land immediately"),
    ]
    assert k.cmd.mode == Mode.HOLD and not k.cmd.failsafe


def test_px4_com_low_bat_act_3_holds_then_returns_at_critical_then_lands_at_emergency():
    # given COM_LOW_BAT_ACT 3, critical below 25 %, and the default COM_FAIL_ACT_T 5 s
    k = Kin(
        overrides={**FAST_DRAIN, "BAT_LOW_THR": 0.3, "BAT_CRIT_THR": 0.25, "COM_LOW_BAT_ACT": 3}
    )
    k.airborne()
    t_arm = k.t - 5 * DT
    # when the charge drops below BAT_CRIT_THR (75 s armed)
    assert k.until(lambda k: k.cmd.failsafe, 100.0)
    assert k.t - t_arm == pytest.approx(75.0, abs=0.05)
    # then it holds for COM_FAIL_ACT_T, says so, then returns
    assert k.cmd.mode == Mode.HOLD and k.cmd.failsafe_cause == Cause.BATTERY_CRITICAL
    assert k.cmd.system_status == SystemStatus.CRITICAL
    assert k.texts()[-1] == "Failsafe: battery critical: Hold, Return in 5 s"
    t_crit = k.t
    assert k.until(lambda k: k.cmd.mode != Mode.HOLD, 6.0)
    assert k.cmd.mode == Mode.RTL and k.t - t_crit == pytest.approx(5.0, abs=0.05)
    assert k.texts()[-1] == "Failsafe: battery critical: Return"
    # when the emergency level comes (95 s armed) it lands at once (already beyond Hold)
    assert k.until(lambda k: k.cmd.mode != Mode.RTL, 20.0)
    assert k.cmd.mode == Mode.LAND and k.t - t_arm == pytest.approx(95.0, abs=0.05)
    assert k.texts()[-1] == "Failsafe: battery emergency: Land"
    assert k.cmd.custom_mode == LAND


def test_px4_com_low_bat_act_2_lands_at_critical():
    k = Kin(overrides={**FAST_DRAIN, "COM_LOW_BAT_ACT": 2, "COM_FAIL_ACT_T": 0.0})
    k.airborne()
    assert k.until(lambda k: k.cmd.failsafe, 100.0)
    assert k.cmd.mode == Mode.LAND and k.cmd.failsafe_cause == Cause.BATTERY_CRITICAL
    assert k.texts()[-1] == "Failsafe: battery critical: Land"


def test_px4_a_worse_battery_level_during_the_hold_delay_keeps_the_delay():
    # given Return at critical pending (Hold 5 s) when the emergency level arrives 1 s later
    k = Kin(overrides={**FAST_DRAIN, "SIM_BAT_DRAIN": 50.0, "COM_LOW_BAT_ACT": 3})
    k.airborne()
    assert k.until(lambda k: k.cmd.failsafe, 60.0)
    t_hold = k.t
    # then the delay runs on and ends in Land, the worse action
    assert k.until(lambda k: k.cmd.mode != Mode.HOLD, 6.0)
    assert k.cmd.mode == Mode.LAND and k.t - t_hold == pytest.approx(5.0, abs=0.05)
    assert "Emergency battery level, land immediately" in k.texts()


def test_px4_mode_change_during_the_hold_delay_takes_over():
    k = Kin(
        overrides={**FAST_DRAIN, "BAT_LOW_THR": 0.3, "BAT_CRIT_THR": 0.25, "COM_LOW_BAT_ACT": 3}
    )
    k.airborne()
    assert k.until(lambda k: k.cmd.failsafe, 100.0)
    # when the user switches mode during the delay
    assert k.cmd.land(k.t) == AckResult.ACCEPTED
    k.advance(6.0)
    # then the delayed Return never comes
    assert k.cmd.mode == Mode.LAND and not k.cmd.failsafe


def test_px4_battery_injection_empties_it_and_ok_restores_the_drain():
    k = Kin(overrides={"COM_LOW_BAT_ACT": 2, "COM_FAIL_ACT_T": 0.0})
    k.airborne()
    # when the battery unit is switched off (instance 0)
    r = k.cmd.inject_failure(k.t, FailureUnit.SYSTEM_BATTERY, FailureType.OFF, 0)
    assert r == AckResult.ACCEPTED
    k.tick()
    # then it is empty at once: the emergency level, and Land
    assert k.cmd.battery.remaining == 0.0 and k.cmd.battery.remaining_pct == 0
    assert k.cmd.battery.warning == BatteryWarning.EMERGENCY
    assert k.cmd.mode == Mode.LAND and k.texts()[-1] == "Failsafe: battery emergency: Land"
    # other instances and failure types are not simulated
    assert (
        k.cmd.inject_failure(k.t, FailureUnit.SYSTEM_BATTERY, FailureType.OFF, 1)
        == AckResult.UNSUPPORTED
    )
    assert (
        k.cmd.inject_failure(k.t, FailureUnit.SYSTEM_BATTERY, FailureType.STUCK, 0)
        == AckResult.UNSUPPORTED
    )
    # and on the ground, empty, it cannot arm again (PX4's battery arming check)
    k.pos[2], k.on_ground = 0.0, True
    assert k.until(lambda k: not k.cmd.armed, 5.0)
    assert k.cmd.arm(k.t) == AckResult.TEMPORARILY_REJECTED
    ok = k.cmd.inject_failure(k.t, FailureUnit.SYSTEM_BATTERY, FailureType.OK, 0)
    assert ok == AckResult.ACCEPTED
    k.tick()
    assert k.cmd.battery.remaining == 1.0 and k.cmd.arm(k.t) == AckResult.ACCEPTED


# ==========================================================================================
# geofence
# ==========================================================================================
def test_px4_geofence_is_off_by_default():
    k = Kin()
    k.airborne()
    k.pos[:] = [800.0, 0.0, 300.0]
    k.advance(2.0)
    assert k.cmd.mode == Mode.HOLD and k.messages == []


def test_px4_geofence_horizontal_breach_holds_at_once_with_the_default_action():
    # given GF_MAX_HOR_DIST 20 m from home and the default GF_ACTION 2 (Hold)
    k = Kin(overrides={"GF_MAX_HOR_DIST": 20.0})
    k.airborne()
    k.offboard()
    k.pos[0] = 20.0
    k.advance(0.5)
    assert k.cmd.mode == Mode.OFFBOARD  # on the limit is inside
    # when it goes beyond
    k.pos[0] = 20.2
    k.tick()
    # then Hold at once (Hold is never delayed), with PX4's texts
    assert k.cmd.mode == Mode.HOLD and k.cmd.failsafe_cause == Cause.GEOFENCE
    assert k.cmd.custom_mode == HOLD and k.cmd.system_status == SystemStatus.CRITICAL
    assert k.messages == [
        (2, "Maximum distance from home reached (20.00000)"),
        (2, "Failsafe: geofence breach: Hold"),
    ]


@pytest.mark.parametrize(
    "gf_action, mode, armed, failsafe",
    [
        (0, Mode.OFFBOARD, True, False),  # None
        (1, Mode.OFFBOARD, True, False),  # Warning (the breach message only)
        (2, Mode.HOLD, True, True),
        (3, Mode.RTL, True, True),  # after COM_FAIL_ACT_T in Hold
        (4, Mode.OFFBOARD, False, False),  # Terminate: motors off (the last armable user mode)
        (5, Mode.LAND, True, True),  # after COM_FAIL_ACT_T in Hold
    ],
)
def test_px4_geofence_vertical_breach_takes_gf_action(gf_action, mode, armed, failsafe):
    k = Kin(overrides={"GF_MAX_VER_DIST": 15.0, "GF_ACTION": gf_action})
    k.airborne()
    k.offboard()
    k.pos[2] = 15.5
    k.advance(5.5)
    assert (k.cmd.mode, k.cmd.armed, k.cmd.failsafe) == (mode, armed, failsafe)
    assert k.texts()[0] == "Maximum altitude above home reached (15.00000)"


def test_px4_geofence_engages_once_per_breach():
    k = Kin(overrides={"GF_MAX_HOR_DIST": 20.0})
    k.airborne()
    k.offboard()
    k.pos[0] = 25.0
    k.tick()
    assert k.cmd.mode == Mode.HOLD
    # when the user takes over while still outside, it is not forced back
    assert k.cmd.set_mode_px4(k.t, PX4_MAIN_OFFBOARD) == AckResult.ACCEPTED
    k.advance(1.0)
    assert k.cmd.mode == Mode.OFFBOARD
    # when it comes back inside and goes out again, it engages again
    k.pos[0] = 10.0
    k.advance(0.2)
    k.pos[0] = 25.0
    k.tick()
    assert k.cmd.mode == Mode.HOLD and k.cmd.failsafe_cause == Cause.GEOFENCE


# ==========================================================================================
# GCS link
# ==========================================================================================
def test_px4_without_a_gcs_the_link_is_never_lost():
    k = Kin(overrides={"NAV_DLL_ACT": 2})
    k.airborne()
    k.advance(30.0)
    assert k.cmd.mode == Mode.HOLD and k.messages == []


def test_px4_only_gcs_heartbeats_feed_the_link():
    # given NAV_DLL_ACT 1 (Hold) and a companion that sends ONBOARD_CONTROLLER heartbeats
    k = Kin(overrides={"NAV_DLL_ACT": 1})
    k.airborne()
    k.offboard()
    k.cmd.on_heartbeat(k.t, 245, ONBOARD_CONTROLLER)
    k.advance(15.0)
    # then nothing is lost
    assert k.cmd.mode == Mode.OFFBOARD and k.messages == []


def test_px4_gcs_loss_with_the_default_nav_dll_act_only_informs():
    k = Kin()
    k.airborne()
    k.offboard()
    k.cmd.on_heartbeat(k.t, 255, GCS)
    t_hb = k.t
    assert k.until(lambda k: k.messages, 15.0)
    assert k.messages == [(6, "Connection to ground station lost")]
    assert k.t - DT - t_hb == pytest.approx(10.0, abs=DT + 1e-9)  # after COM_DL_LOSS_T
    assert k.cmd.mode == Mode.OFFBOARD
    k.cmd.on_heartbeat(k.t, 255, GCS)
    k.tick()
    assert k.messages[-1] == (6, "Data link regained")


@pytest.mark.parametrize(
    "nav_dll_act, mode, armed",
    [
        (1, Mode.HOLD, True),
        (2, Mode.RTL, True),  # after the Hold delay
        (3, Mode.LAND, True),  # after the Hold delay
        (5, Mode.OFFBOARD, False),  # Terminate: motors off (the last armable user mode)
        (6, Mode.OFFBOARD, False),  # Disarm
    ],
)
def test_px4_gcs_loss_takes_nav_dll_act(nav_dll_act, mode, armed):
    k = Kin(overrides={"NAV_DLL_ACT": nav_dll_act})
    k.airborne()
    k.offboard()
    k.cmd.on_heartbeat(k.t, 255, GCS)
    k.advance(10.5)
    assert (6, "Connection to ground station lost") in k.messages
    assert k.texts()[-1].startswith("Failsafe: GCS link lost: ")
    k.advance(5.5)
    assert (k.cmd.mode, k.cmd.armed) == (mode, armed)


def test_px4_gcs_loss_is_ignored_while_landing_and_in_excepted_modes():
    # given NAV_DLL_ACT 2 and COM_DLL_EXCEPT bit 2 (Offboard)
    k = Kin(overrides={"NAV_DLL_ACT": 2, "COM_DLL_EXCEPT": 4})
    k.airborne()
    k.offboard()
    k.cmd.on_heartbeat(k.t, 255, GCS)
    k.advance(12.0)
    assert k.cmd.mode == Mode.OFFBOARD and not k.cmd.failsafe
    # when the user lands, still nothing; when the user then holds, the failsafe engages
    assert k.cmd.land(k.t) == AckResult.ACCEPTED
    k.advance(1.0)
    assert k.cmd.mode == Mode.LAND and not k.cmd.failsafe
    assert k.cmd.set_mode_px4(k.t, PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER) == AckResult.ACCEPTED
    k.tick()
    assert k.cmd.failsafe and k.cmd.failsafe_cause == Cause.GCS_LOSS


# ==========================================================================================
# position estimate (GPS loss)
# ==========================================================================================
def test_px4_gps_loss_dead_reckons_for_ekf2_noaid_tout_then_descends():
    k = Kin()
    k.airborne()
    # when the GPS is switched off
    assert (
        k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.OFF, 0) == AckResult.ACCEPTED
    )
    t_off = k.t
    k.tick()
    # then the GPS is gone at once, the position estimate only after 5 s of dead reckoning
    assert not k.cmd.gps_ok and k.cmd.position_valid and k.cmd.mode == Mode.HOLD
    assert k.until(lambda k: not k.cmd.position_valid, 6.0)
    assert k.t - DT - t_off == pytest.approx(5.0, abs=DT + 1e-9)
    # and Hold, which needs it, falls back to Descend: AUTO.LAND on the wire, CRITICAL, landing
    assert k.cmd.mode == Mode.DESCEND and k.cmd.custom_mode == LAND
    assert k.cmd.failsafe_cause == Cause.POSITION_LOSS
    assert k.cmd.system_status == SystemStatus.CRITICAL
    assert k.cmd.landed_state == LandedState.LANDING
    assert k.messages == [(2, "Failsafe: position lost: Descend")]
    assert k.sp.kind == KIND_ATTITUDE  # no position control


def test_px4_without_position_position_modes_and_arming_are_rejected():
    k = Kin()
    k.airborne()
    k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
    k.advance(5.5)
    assert k.cmd.mode == Mode.DESCEND
    rej = AckResult.TEMPORARILY_REJECTED
    assert k.cmd.set_mode_px4(k.t, PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER) == rej
    assert k.cmd.last_reject_reason == "Switching to AUTO.LOITER is currently not available"
    assert k.cmd.return_to_launch(k.t) == rej and k.cmd.land(k.t) == rej
    assert k.cmd.takeoff(k.t) == rej
    assert k.cmd.mode == Mode.DESCEND
    # when it lands and disarms, it cannot arm again in Hold
    k.pos[2] = 0.0
    k.on_ground = True
    assert k.until(lambda k: not k.cmd.armed, 5.0)
    assert k.cmd.arm(k.t) == rej
    assert k.cmd.last_reject_reason == "arming denied: no position estimate"


def test_px4_gps_back_returns_to_the_mode_it_fell_back_from():
    k = Kin()
    k.airborne()
    k.offboard()
    k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
    assert k.until(lambda k: k.cmd.mode == Mode.DESCEND, 6.0)
    # when the GPS comes back (and the setpoints are still fresh)
    k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.OK, 0)
    k.tick()
    # then the mode fallback clears: back in OFFBOARD, no failsafe
    assert k.cmd.position_valid and k.cmd.mode == Mode.OFFBOARD and not k.cmd.failsafe


def test_px4_offboard_attitude_setpoints_fly_on_without_position():
    k = Kin()
    k.airborne()
    k.stream = SP.attitude([1.0, 0.0, 0.0, 0.0], 0.4)
    k.tick(3)
    assert k.cmd.set_mode_px4(k.t, PX4_MAIN_OFFBOARD) == AckResult.ACCEPTED
    k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
    k.advance(7.0)
    assert not k.cmd.position_valid and k.cmd.mode == Mode.OFFBOARD and not k.cmd.failsafe


def test_px4_a_delayed_return_without_position_descends_and_returns_with_it():
    # given a critical battery failsafe (Return) while the position estimate is lost
    k = Kin(overrides={**FAST_DRAIN, "COM_LOW_BAT_ACT": 3})
    k.airborne()
    k.advance(80.0)
    k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
    assert k.until(lambda k: k.cmd.mode == Mode.DESCEND, 6.0)
    assert k.texts()[-1] == "Failsafe: position lost: Descend"
    # when the critical level comes (+93 s armed): Return cannot run, it descends on
    assert k.until(lambda k: len(k.messages) > 2, 10.0)
    assert k.texts()[-1] == "Failsafe: battery critical: Descend"
    assert k.cmd.mode == Mode.DESCEND
    # when the GPS comes back, the failsafe flies its Return
    k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.OK, 0)
    k.tick()
    assert k.cmd.mode == Mode.RTL and k.cmd.failsafe_cause == Cause.BATTERY_CRITICAL


def test_px4_other_failure_units_and_types_are_unsupported():
    k = Kin()
    assert (
        k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.STUCK, 0)
        == AckResult.UNSUPPORTED
    )
    assert k.cmd.inject_failure(k.t, 0, FailureType.OFF, 0) == AckResult.UNSUPPORTED  # gyro
    assert k.cmd.gps_ok


# ==========================================================================================
# ArduCopter
# ==========================================================================================
def test_ardupilot_battery_failsafes_on_remaining_mah():
    # given 3300 mAh, low below 1000 mAh (RTL), critical below 500 mAh (Land)
    k = Kin(
        "ardupilot",
        {
            **FAST_DRAIN,
            "BATT_LOW_MAH": 1000.0,
            "BATT_CRT_MAH": 500.0,
            "BATT_FS_LOW_ACT": 2,
            "BATT_FS_CRT_ACT": 1,
        },
    )
    k.airborne()
    t_arm = k.t - 5 * DT
    assert k.until(lambda k: k.cmd.failsafe, 80.0)
    assert k.t - t_arm == pytest.approx(100 * (1 - 1000 / 3300), abs=0.05)
    assert k.cmd.mode == Mode.RTL and k.cmd.custom_mode == RTL
    assert k.texts()[-2].startswith("Battery 1 is low ")
    assert k.texts()[-1] == "Battery Failsafe"
    assert k.until(lambda k: k.cmd.mode == Mode.LAND, 20.0)
    assert k.cmd.custom_mode == LAND_AP and k.texts()[-2].startswith("Battery 1 is critical ")


def test_ardupilot_defaults_have_no_battery_fence_gcs_failsafe():
    k = Kin("ardupilot")
    k.airborne()
    k.cmd.on_heartbeat(k.t, 255, GCS)
    k.pos[:] = [500.0, 0.0, 150.0]
    k.advance(70.0)
    assert k.cmd.mode == Mode.GUIDED and k.messages == []


def test_ardupilot_fence_altitude_breach_returns():
    k = Kin("ardupilot", {"FENCE_ENABLE": 1, "FENCE_ALT_MAX": 20.0})
    k.airborne()
    k.pos[2] = 20.5
    k.tick()
    assert k.cmd.mode == Mode.RTL and k.cmd.failsafe_cause == Cause.GEOFENCE
    assert k.messages == [(5, "Fence Breached")]


def test_ardupilot_gcs_failsafe_counts_only_sysid_mygcs():
    k = Kin("ardupilot", {"FS_GCS_ENABLE": 5})
    k.airborne()
    k.cmd.on_heartbeat(k.t, 245, GCS)  # not SYSID_MYGCS (255)
    k.advance(6.0)
    assert k.cmd.mode == Mode.GUIDED
    k.cmd.on_heartbeat(k.t, 255, ONBOARD_CONTROLLER)  # ArduPilot ignores the type
    t_hb = k.t
    assert k.until(lambda k: k.cmd.failsafe, 7.0)
    assert k.t - t_hb == pytest.approx(5.0, abs=2 * DT)  # FS_GCS_TIMEOUT
    assert k.cmd.mode == Mode.LAND and k.texts()[-1] == "GCS Failsafe"


def test_ardupilot_ekf_failsafe_lands_with_a_pause_after_the_position_is_lost():
    k = Kin("ardupilot")
    k.airborne()
    k.cmd.inject_failure(k.t, FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
    t_off = k.t
    # then after SIM_POS_LOSS_T (5 s) plus the EKF check (1 s): LAND
    assert k.until(lambda k: k.cmd.failsafe, 8.0)
    assert k.t - t_off == pytest.approx(6.0, abs=2 * DT)
    assert k.cmd.mode == Mode.LAND and k.texts()[-1] == "EKF Failsafe"
    assert k.sp.kind == KIND_ATTITUDE  # lands without position control
    assert k.cmd.set_mode_ardupilot(k.t, GUIDED) == AckResult.FAILED


def test_ardupilot_failsafe_on_the_ground_disarms():
    k = Kin("ardupilot", {"FENCE_ENABLE": 1, "FENCE_TYPE": 2, "FENCE_RADIUS": 30.0})
    k.tick()
    assert k.cmd.set_mode_ardupilot(k.t, GUIDED) == AckResult.ACCEPTED
    assert k.cmd.arm(k.t) == AckResult.ACCEPTED
    k.tick()
    k.pos[0] = 40.0  # slid outside on the ground (home is at the arming point)
    k.tick()
    assert not k.cmd.armed


# ==========================================================================================
# flown closed-loop (1 kHz physics)
# ==========================================================================================
class Flight:
    """One vehicle flown by the commander at 50 Hz over the 1 kHz flight stack."""

    def __init__(self, flavour: str = "px4", overrides: dict | None = None) -> None:
        self.params = SimParams(flavour, overrides)
        self.cmd = Commander(self.params)
        self.swarm = Swarm(load_vehicle(), n=1, gains=gains_from_params(self.params))

    @property
    def t(self) -> float:
        return self.swarm.state.t_s

    def run(self, seconds: float, until=None) -> bool:
        for _ in range(int(round(seconds / DT))):
            self.swarm.setpoints.set(0, self.cmd.update(self.t, self.swarm.state.vehicle(0)))
            self.swarm.step(int(round(DT / self.swarm.dt_s)))
            if until is not None and until(self):
                return True
        return until is None


def test_px4_descend_flies_level_down_at_mpc_land_speed_and_disarms():
    f = Flight(overrides={"MIS_TAKEOFF_ALT": 8.0})
    assert f.cmd.arm(f.t) == AckResult.ACCEPTED and f.cmd.takeoff(f.t) == AckResult.ACCEPTED
    assert f.run(30.0, until=lambda f: f.cmd.mode == Mode.HOLD and not f.cmd.landed)
    f.run(3.0)
    f.cmd.inject_failure(f.t, FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
    assert f.run(6.0, until=lambda f: f.cmd.mode == Mode.DESCEND)
    f.run(3.0)
    st = f.swarm.state
    assert st.vel[0, 2] == pytest.approx(-float(f.params["MPC_LAND_SPEED"]), abs=0.1)
    q = st.quat[0]
    tilt = math.degrees(math.acos(min(1.0, 1.0 - 2.0 * (q[1] ** 2 + q[2] ** 2))))
    assert tilt < 2.0
    assert f.run(20.0, until=lambda f: not f.cmd.armed)  # landed, COM_DISARM_LAND
    assert st.pos[0, 2] < 0.05


def test_ardupilot_failsafe_land_pauses_then_descends():
    f = Flight("ardupilot", {"FENCE_ENABLE": 1, "FENCE_TYPE": 1, "FENCE_ALT_MAX": 10.0})
    assert f.cmd.set_mode_ardupilot(f.t, GUIDED) == AckResult.ACCEPTED
    assert f.cmd.arm(f.t) == AckResult.ACCEPTED
    assert f.cmd.takeoff(f.t, 5.0) == AckResult.ACCEPTED
    assert f.run(20.0, until=lambda f: abs(f.swarm.state.pos[0, 2] - 5.0) < 0.1)
    # given an EKF failsafe (LAND) in the air
    f.cmd.inject_failure(f.t, FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
    assert f.run(7.0, until=lambda f: f.cmd.mode == Mode.LAND)
    z0 = f.swarm.state.pos[0, 2]
    f.run(3.0)  # within the 4 s pause it keeps its height ...
    assert abs(f.swarm.state.pos[0, 2] - z0) < 0.3
    f.run(3.0)  # ... then descends
    assert f.swarm.state.vel[0, 2] < -0.3

"""The commander (sim_bridge.commander): every transition and ack of the PX4 and ArduCopter
flavours, flown closed-loop against the simulator (commander at 50 Hz, physics at 1 kHz)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.mavconst import (
    PX4_MAIN_AUTO,
    PX4_MAIN_OFFBOARD,
    PX4_MAIN_POSCTL,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_LOITER,
    PX4_SUB_AUTO_MISSION,
    PX4_SUB_AUTO_RTL,
    PX4_SUB_AUTO_TAKEOFF,
    px4_custom_mode,
)
from companion.mavparam import decode_param_value, encode_param_value
from sim_bridge.commander import (
    AckResult,
    Commander,
    LandedState,
    Mode,
    SystemStatus,
)
from sim_bridge.dynamics import quat_from_euler
from sim_bridge.flight_stack import (
    KIND_IDLE,
    KIND_OFF,
    M_POS_Z,
    M_VEL_XY,
    ControllerSetpoint,
    Swarm,
    gains_from_params,
)
from sim_bridge.params import ParamError, ParamType, SimParams

VP = load_vehicle()
SP = ControllerSetpoint
UPDATE_S = 0.02  # commander period (50 Hz); physics 1 kHz

HOLD = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER)
TAKEOFF = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_TAKEOFF)
LAND = px4_custom_mode(PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND)
OFFBOARD = px4_custom_mode(PX4_MAIN_OFFBOARD)


class Rig:
    """One simulated vehicle with its commander; :meth:`tick` = one commander update followed
    by 20 physics steps."""

    def __init__(
        self, flavour: str = "px4", overrides: dict | None = None, position=(0.0, 0.0, 0.0)
    ) -> None:
        self.params = SimParams(flavour, overrides)
        self.cmd = Commander(self.params)
        self.swarm = Swarm(
            VP,
            n=1,
            gains=gains_from_params(self.params),
            positions_enu_m=np.array([position], dtype=float),
        )
        self.last_sp = SP.off()

    @property
    def t(self) -> float:
        return self.swarm.state.t_s

    @property
    def pos(self) -> np.ndarray:
        return self.swarm.state.pos[0]

    @property
    def vel(self) -> np.ndarray:
        return self.swarm.state.vel[0]

    def tick(self, stream: ControllerSetpoint | None = None) -> None:
        if stream is not None:
            assert self.cmd.on_setpoint(self.t, stream).accepted
        self.last_sp = self.cmd.update(self.t, self.swarm.state.vehicle(0))
        self.swarm.setpoints.set(0, self.last_sp)
        self.swarm.step(int(round(UPDATE_S / self.swarm.dt_s)))

    def run(
        self,
        seconds: float,
        until=None,
        stream: ControllerSetpoint | None = None,
        stream_every: int = 1,
    ) -> bool:
        """Tick for ``seconds`` (streaming ``stream`` every ``stream_every`` ticks); stop early
        and return True when ``until(self)`` holds."""
        for k in range(int(round(seconds / UPDATE_S))):
            self.tick(stream if (stream is not None and k % stream_every == 0) else None)
            if until is not None and until(self):
                return True
        return until is None

    def hover(self, altitude: float = 2.5) -> None:
        """Arm, take off to ``altitude`` and settle in Hold (PX4) / GUIDED (ArduPilot)."""
        if self.cmd.flavour == "px4":
            self.params.set("MIS_TAKEOFF_ALT", altitude)
            assert self.cmd.arm(self.t) == AckResult.ACCEPTED
            assert self.cmd.takeoff(self.t) == AckResult.ACCEPTED
        else:
            assert self.cmd.set_mode_ardupilot(self.t, 4) == AckResult.ACCEPTED
            assert self.cmd.arm(self.t) == AckResult.ACCEPTED
            assert self.cmd.takeoff(self.t, altitude) == AckResult.ACCEPTED
        assert self.run(30.0, until=lambda r: r.cmd.landed_state == LandedState.IN_AIR)
        self.run(4.0)


# ==========================================================================================
# PX4
# ==========================================================================================
def test_px4_custom_mode_encodings():
    assert px4_custom_mode(PX4_MAIN_OFFBOARD) == 393216
    assert TAKEOFF == 33816576
    assert HOLD == 50593792
    assert LAND == 100925440


def test_px4_boot_state():
    c = Commander(SimParams("px4"))
    assert not c.armed
    assert c.mode_name == "AUTO.LOITER" and c.custom_mode == HOLD
    assert c.base_mode & 1 and not c.base_mode & 128
    assert c.system_status == SystemStatus.STANDBY
    assert c.landed_state == LandedState.ON_GROUND
    assert c.autopilot == 12 and c.mav_type == 2


def test_px4_arm_disarm_acks_and_heartbeat_fields():
    r = Rig()
    r.tick()
    assert r.cmd.arm(r.t) == AckResult.ACCEPTED
    assert r.cmd.arm(r.t) == AckResult.ACCEPTED  # already armed
    assert r.cmd.armed and r.cmd.base_mode & 128 and r.cmd.system_status == SystemStatus.ACTIVE
    r.run(0.5)
    assert r.last_sp.kind == KIND_IDLE  # armed on the ground in Hold: motors idle
    assert r.swarm.state.landed[0] and r.pos[2] == 0.0
    np.testing.assert_allclose(r.cmd.home_position_enu_m, [0, 0, 0])
    assert r.cmd.disarm(r.t) == AckResult.ACCEPTED
    assert r.cmd.disarm(r.t) == AckResult.ACCEPTED
    assert not r.cmd.armed and r.cmd.system_status == SystemStatus.STANDBY
    r.tick()
    assert r.last_sp.kind == KIND_OFF
    assert r.cmd.rejected_commands == 0


def test_px4_takeoff_climbs_to_mis_takeoff_alt_then_hold():
    r = Rig(position=(3.0, -2.0, 0.0))
    r.tick()
    r.cmd.arm(r.t)
    assert r.cmd.takeoff(r.t) == AckResult.ACCEPTED
    assert r.cmd.custom_mode == TAKEOFF and r.cmd.mode_name == "AUTO.TAKEOFF"
    seen_takeoff_state = r.run(3.0, until=lambda r: r.cmd.landed_state == LandedState.TAKEOFF)
    assert seen_takeoff_state
    vz_max = 0.0
    while r.cmd.custom_mode == TAKEOFF and r.t < 20:
        r.tick()
        vz_max = max(vz_max, r.vel[2])
    assert r.cmd.custom_mode == HOLD and r.cmd.landed_state == LandedState.IN_AIR
    # switched within NAV_MC_ALT_RAD (0.8 m) of MIS_TAKEOFF_ALT (2.5 m)
    assert r.pos[2] == pytest.approx(2.5 - 0.8, abs=0.1)
    assert vz_max <= 1.5 * 1.1  # MPC_TKO_SPEED
    r.run(6.0)
    np.testing.assert_allclose(r.pos, [3.0, -2.0, 2.5], atol=0.05)  # Hold at the takeoff point


def test_px4_takeoff_altitude_param_and_command_and_while_disarmed():
    r = Rig(overrides={"MIS_TAKEOFF_ALT": 4.0})
    r.tick()
    assert r.cmd.takeoff(r.t) == AckResult.ACCEPTED  # accepted while disarmed
    assert r.cmd.custom_mode == TAKEOFF and not r.cmd.armed
    r.run(0.5)
    assert r.pos[2] == 0.0  # nothing happens until armed
    assert r.cmd.arm(r.t) == AckResult.ACCEPTED
    r.run(12.0)
    assert r.cmd.custom_mode == HOLD and r.pos[2] == pytest.approx(4.0, abs=0.05)
    assert r.cmd.takeoff(r.t, altitude_m=7.0) == AckResult.ACCEPTED  # above home
    r.run(12.0)
    assert r.pos[2] == pytest.approx(7.0, abs=0.05) and r.cmd.custom_mode == HOLD
    assert r.cmd.takeoff(r.t, altitude_m=-1.0) == AckResult.DENIED


def test_px4_disarm_in_air_denied_force_accepted_arm_in_air_denied():
    r = Rig()
    r.hover()
    assert r.cmd.disarm(r.t) == AckResult.DENIED
    assert r.cmd.armed and r.cmd.rejected_commands == 1
    assert r.cmd.disarm(r.t, force=True) == AckResult.ACCEPTED
    r.run(0.1)
    assert r.last_sp.kind == KIND_OFF and r.vel[2] < -0.2  # falling
    assert r.cmd.arm(r.t) == AckResult.DENIED  # not landed
    assert r.cmd.last_reject_reason.endswith("not landed")


def test_px4_offboard_refused_without_fresh_setpoint_accepted_with_10ms_old():
    r = Rig()
    r.hover()
    sp = SP.trajectory(position_enu_m=[2.0, 0.0, 3.0])
    assert r.cmd.set_mode_px4(r.t, PX4_MAIN_OFFBOARD) == AckResult.TEMPORARILY_REJECTED
    assert r.cmd.custom_mode == HOLD
    # a setpoint exactly COM_OF_LOSS_T old is too old (age test, strict)
    t0 = r.t
    r.cmd.on_setpoint(t0, sp)
    assert r.cmd.set_mode_px4(t0 + 1.0, PX4_MAIN_OFFBOARD) == AckResult.TEMPORARILY_REJECTED
    # one setpoint 10 ms old is enough (no rate test: MAVSDK switches right after its first)
    r.cmd.on_setpoint(r.t, sp)
    assert r.cmd.set_mode_px4(r.t + 0.010, PX4_MAIN_OFFBOARD) == AckResult.ACCEPTED
    assert r.cmd.custom_mode == OFFBOARD and r.cmd.mode_name == "OFFBOARD"
    assert r.cmd.rejected_commands == 2
    r.run(8.0, stream=sp, stream_every=2)  # 25 Hz stream
    np.testing.assert_allclose(r.pos, [2.0, 0.0, 3.0], atol=0.05)


def test_px4_offboard_mode_change_while_disarmed_allowed_arming_needs_fresh_setpoints():
    r = Rig()
    r.tick()
    assert r.cmd.set_mode_px4(r.t, PX4_MAIN_OFFBOARD) == AckResult.ACCEPTED  # disarmed: allowed
    assert r.cmd.custom_mode == OFFBOARD
    assert r.cmd.arm(r.t) == AckResult.TEMPORARILY_REJECTED
    sp = SP.trajectory(position_enu_m=[0.0, 0.0, 1.5])
    r.cmd.on_setpoint(r.t, sp)
    assert r.cmd.arm(r.t + 0.01) == AckResult.ACCEPTED
    r.run(6.0, stream=sp, stream_every=2)
    assert r.cmd.custom_mode == OFFBOARD and r.cmd.landed_state == LandedState.IN_AIR
    assert r.pos[2] == pytest.approx(1.5, abs=0.05)


def test_px4_offboard_on_ground_idles_until_setpoint_wants_takeoff():
    r = Rig()
    r.tick()
    ground = SP.trajectory(position_enu_m=[0.0, 0.0, 0.0])
    r.cmd.on_setpoint(r.t, ground)
    r.cmd.set_mode_px4(r.t, PX4_MAIN_OFFBOARD)
    r.cmd.arm(r.t)
    r.run(1.0, stream=ground)
    assert r.last_sp.kind == KIND_IDLE and r.pos[2] == 0.0
    up = SP.trajectory(velocity_enu_mps=[0.0, 0.0, 1.0])
    r.run(2.0, stream=up)
    assert r.pos[2] > 1.0


def _offboard_rig(overrides: dict | None = None) -> tuple[Rig, ControllerSetpoint]:
    r = Rig(overrides=overrides)
    r.hover(altitude=6.0)
    sp = SP.trajectory(position_enu_m=[1.0, 1.0, 6.0], yaw_rad=0.3)
    r.cmd.on_setpoint(r.t, sp)
    assert r.cmd.set_mode_px4(r.t, PX4_MAIN_OFFBOARD) == AckResult.ACCEPTED
    r.run(8.0, stream=sp, stream_every=2)
    np.testing.assert_allclose(r.pos, [1.0, 1.0, 6.0], atol=0.05)
    return r, sp


def test_px4_offboard_loss_failsafe_hold_fires_at_com_of_loss_t():
    r, sp = _offboard_rig()
    t_last = r.t
    r.cmd.on_setpoint(t_last, sp)  # the last setpoint
    while r.cmd.custom_mode == OFFBOARD and r.t < t_last + 5:
        t_before = r.t
        r.tick()
    assert r.cmd.custom_mode == HOLD and r.cmd.failsafe
    # fired by the first update later than COM_OF_LOSS_T: within one update period
    assert t_last + 1.0 <= t_before <= t_last + 1.0 + UPDATE_S + 1e-9
    assert r.cmd.system_status == SystemStatus.CRITICAL
    pos_at_loss = r.pos.copy()
    r.run(3.0, stream=sp)  # setpoints resume: PX4 stays in the failsafe's mode
    assert r.cmd.custom_mode == HOLD
    assert np.linalg.norm(r.pos - pos_at_loss) < 0.3
    assert r.cmd.set_mode_px4(r.t, PX4_MAIN_OFFBOARD) == AckResult.ACCEPTED  # user re-enters
    assert not r.cmd.failsafe and r.cmd.system_status == SystemStatus.ACTIVE


def test_px4_offboard_loss_land_then_auto_disarm():
    r, sp = _offboard_rig({"COM_OBL_RC_ACT": 4})
    r.cmd.on_setpoint(r.t, sp)
    r.run(1.2)
    assert r.cmd.custom_mode == LAND and r.cmd.landed_state == LandedState.LANDING
    assert r.run(30.0, until=lambda r: not r.cmd.armed)
    # after a disarm PX4 returns to the last user mode that allows arming: Land does not, so
    # it is OFFBOARD again (UserModeIntention::_nav_state_after_disarming)
    assert r.pos[2] == 0.0 and r.cmd.custom_mode == OFFBOARD


def test_px4_offboard_loss_hold_then_land_after_sim_obl_land_t():
    r, sp = _offboard_rig({"SIM_OBL_LAND_T": 3.0})
    t_last = r.t
    r.cmd.on_setpoint(t_last, sp)
    r.run(2.0)
    assert r.cmd.custom_mode == HOLD and r.cmd.failsafe
    while r.cmd.custom_mode != LAND and r.t < t_last + 10:
        t_update = r.t
        r.tick()
    # failsafe within one update of COM_OF_LOSS_T, Land within one update of 3 s after it
    assert t_last + 1.0 + 3.0 <= t_update <= t_last + 1.0 + 3.0 + 2 * UPDATE_S + 1e-6


def test_px4_offboard_loss_disarm_action():
    r, sp = _offboard_rig({"COM_OBL_RC_ACT": 7})
    r.cmd.on_setpoint(r.t, sp)
    r.run(1.2)
    assert not r.cmd.armed


def test_px4_land_detect_and_auto_disarm_after_com_disarm_land():
    r = Rig()
    r.hover(altitude=3.0)
    assert r.cmd.land(r.t) == AckResult.ACCEPTED
    assert r.cmd.custom_mode == LAND and r.cmd.mode_name == "AUTO.LAND"
    assert r.cmd.landed_state == LandedState.LANDING
    r.run(2.0)
    assert r.vel[2] == pytest.approx(-0.7, abs=0.05)  # MPC_LAND_SPEED below MPC_LAND_ALT2
    assert r.run(10.0, until=lambda r: r.swarm.state.landed[0])
    t_touch = r.t
    assert r.run(3.0, until=lambda r: r.cmd.landed_state == LandedState.ON_GROUND)
    t_landed = r.t
    assert t_landed - t_touch == pytest.approx(1.0, abs=2 * UPDATE_S)  # LNDMC_TRIG_TIME
    assert r.run(5.0, until=lambda r: not r.cmd.armed)
    assert r.t - t_landed == pytest.approx(2.0, abs=2 * UPDATE_S)  # COM_DISARM_LAND
    assert r.cmd.custom_mode == HOLD and r.cmd.system_status == SystemStatus.STANDBY
    assert r.pos[2] == 0.0


def test_px4_preflight_auto_disarm_after_com_disarm_prflt():
    r = Rig()
    r.tick()
    t_arm = r.t
    r.cmd.arm(t_arm)
    assert r.run(15.0, until=lambda r: not r.cmd.armed)
    assert r.t - t_arm == pytest.approx(10.0, abs=2 * UPDATE_S)
    r2 = Rig(overrides={"COM_DISARM_PRFLT": -1.0})
    r2.tick()
    r2.cmd.arm(r2.t)
    r2.run(12.0)
    assert r2.cmd.armed


def test_px4_nan_setpoint_rejected_counted_last_good_kept():
    r, sp = _offboard_rig()
    bad = SP.trajectory(position_enu_m=[np.nan, 5.0, 6.0])
    res = r.cmd.on_setpoint(r.t, bad)
    assert not res.accepted and "not finite" in res.reason
    assert r.cmd.rejected_setpoints == 1 and r.cmd.last_reject_reason == res.reason
    t_good = r.t
    assert r.cmd.on_setpoint(t_good, sp).accepted
    for _ in range(25):  # 0.5 s of NaN stream: the vehicle keeps the last good setpoint
        r.cmd.on_setpoint(r.t, bad)
        r.tick()
    assert r.cmd.rejected_setpoints == 26
    np.testing.assert_allclose(r.pos, [1.0, 1.0, 6.0], atol=0.05)
    # rejected setpoints are no proof of life: the failsafe counts from the last good one
    assert r.cmd.setpoint_age_s(r.t) == pytest.approx(r.t - t_good)
    assert r.run(1.0, until=lambda r: r.cmd.custom_mode == HOLD)
    t_update = r.t - UPDATE_S  # run() checks after the tick's physics steps
    assert t_good + 1.0 <= t_update <= t_good + 1.0 + UPDATE_S + 1e-9


@pytest.mark.parametrize(
    "bad, why",
    [
        (SP.attitude([1.0, 0, 0, 0], 1.5), "thrust"),
        (SP.attitude([2.0, 0, 0, 0], 0.5), "quaternion"),
        (SP.attitude([np.inf, 0, 0, 0], 0.5), "quaternion"),
        (SP.body_rates([0.0, 50.0, 0.0], 0.5), "body rates"),
        (SP.trajectory(velocity_enu_mps=[100.0, 0, 0]), "velocity"),
        (SP.trajectory(position_enu_m=[1e7, 0, 0]), "position"),
        (SP.trajectory(position_enu_m=[0, 0, 1], yaw_rate_radps=np.nan), "yaw rate"),
        (SP.trajectory(velocity_enu_mps=[1.0, 0, 0], mask=M_VEL_XY), "vertical"),
        (SP.off(), "kind"),
    ],
)
def test_px4_out_of_range_setpoints_rejected(bad, why):
    c = Commander(SimParams("px4"))
    assert c.on_setpoint(0.0, SP.trajectory(position_enu_m=[0, 0, 2])).accepted
    res = c.on_setpoint(0.1, bad)
    assert not res.accepted and why in res.reason
    assert c.rejected_setpoints == 1 and c.setpoint_age_s(0.1) == pytest.approx(0.1)


def test_px4_masked_nan_fields_are_fine():
    c = Commander(SimParams("px4"))
    sp = SP.trajectory(
        position_enu_m=[np.nan, np.nan, 3.0],
        velocity_enu_mps=[1.0, 0.5, np.nan],
        mask=M_VEL_XY | M_POS_Z,
    )
    assert c.on_setpoint(0.0, sp).accepted


def test_px4_unsupported_modes_and_flavour_mismatch():
    c = Commander(SimParams("px4"))
    assert c.set_mode_px4(0.0, PX4_MAIN_POSCTL) == AckResult.TEMPORARILY_REJECTED  # needs RC
    assert (
        c.set_mode_px4(0.0, PX4_MAIN_AUTO, PX4_SUB_AUTO_MISSION) == AckResult.TEMPORARILY_REJECTED
    )
    assert c.set_mode_ardupilot(0.0, 4) == AckResult.UNSUPPORTED
    assert c.custom_mode == HOLD and c.rejected_commands == 3


def test_px4_land_and_return_prevent_arming():
    r = Rig()
    r.tick()
    assert r.cmd.set_mode_px4(r.t, PX4_MAIN_AUTO, PX4_SUB_AUTO_LAND) == AckResult.ACCEPTED
    assert r.cmd.arm(r.t) == AckResult.TEMPORARILY_REJECTED
    assert r.cmd.set_mode_px4(r.t, PX4_MAIN_AUTO, PX4_SUB_AUTO_RTL) == AckResult.ACCEPTED
    assert r.cmd.arm(r.t) == AckResult.TEMPORARILY_REJECTED
    assert r.cmd.set_mode_px4(r.t, PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER) == AckResult.ACCEPTED
    assert r.cmd.arm(r.t) == AckResult.ACCEPTED


def test_px4_return_mode_climbs_returns_lands_disarms():
    r = Rig(overrides={"RTL_RETURN_ALT": 5.0})
    r.hover(altitude=3.0)
    sp = SP.trajectory(position_enu_m=[8.0, 0.0, 3.0])
    r.cmd.on_setpoint(r.t, sp)
    r.cmd.set_mode_px4(r.t, PX4_MAIN_OFFBOARD)
    r.run(8.0, stream=sp, stream_every=2)
    assert r.cmd.return_to_launch(r.t) == AckResult.ACCEPTED
    assert r.cmd.mode is Mode.RTL and r.cmd.mode_name == "AUTO.RTL"
    z_max = 0.0
    while r.cmd.armed and r.t < 60:
        r.tick()
        z_max = max(z_max, r.pos[2])
    assert not r.cmd.armed
    assert z_max == pytest.approx(5.0, abs=0.2)
    np.testing.assert_allclose(r.pos, [0.0, 0.0, 0.0], atol=0.3)


def test_px4_mode_after_disarm_and_hold_entered_in_flight_holds_stopping_point():
    r = Rig()
    r.hover(altitude=4.0)
    vel = SP.trajectory(
        position_enu_m=[0, 0, 4.0], velocity_enu_mps=[3.0, 0, 0], mask=M_VEL_XY | M_POS_Z
    )
    r.cmd.on_setpoint(r.t, vel)
    r.cmd.set_mode_px4(r.t, PX4_MAIN_OFFBOARD)
    r.run(4.0, stream=vel)
    x0, v0 = r.pos[0], r.vel[0]  # what the next update sees
    assert v0 == pytest.approx(3.0, abs=0.25)
    assert r.cmd.set_mode_px4(r.t, PX4_MAIN_AUTO, PX4_SUB_AUTO_LOITER) == AckResult.ACCEPTED
    r.run(10.0)
    # stopping point x0 + v^2 / (2 MPC_ACC_HOR), about 1.5 m ahead
    assert r.pos[0] == pytest.approx(x0 + v0**2 / 6.0, abs=0.03)
    assert np.linalg.norm(r.vel) < 0.05


# ==========================================================================================
# ArduCopter
# ==========================================================================================
def test_ardupilot_boot_state_and_mode_numbers():
    c = Commander(SimParams("ardupilot"))
    assert c.custom_mode == 0 and c.mode_name == "STABILIZE" and c.autopilot == 3
    assert c.base_mode == 1 | 16 | 64
    assert c.set_mode_ardupilot(0.0, 3) == AckResult.FAILED  # AUTO not simulated
    assert c.set_mode_px4(0.0, PX4_MAIN_OFFBOARD) == AckResult.UNSUPPORTED
    for number, name in ((4, "GUIDED"), (5, "LOITER"), (6, "RTL"), (9, "LAND"), (0, "STABILIZE")):
        assert c.set_mode_ardupilot(0.0, number) == AckResult.ACCEPTED
        assert c.custom_mode == number and c.mode_name == name


def test_ardupilot_takeoff_needs_guided_armed_and_altitude():
    r = Rig("ardupilot")
    r.tick()
    assert r.cmd.takeoff(r.t, 5.0) == AckResult.FAILED  # disarmed
    assert r.cmd.arm(r.t) == AckResult.ACCEPTED  # STABILIZE is armable
    assert r.cmd.takeoff(r.t, 5.0) == AckResult.FAILED  # STABILIZE has no user takeoff
    r.cmd.set_mode_ardupilot(r.t, 4)
    assert r.cmd.takeoff(r.t, None) == AckResult.FAILED  # ArduPilot's unset param7 is 0
    assert r.cmd.takeoff(r.t, 0.0) == AckResult.FAILED
    assert r.cmd.rejected_commands == 4


def test_ardupilot_guided_takeoff_to_param_altitude():
    r = Rig("ardupilot")
    r.tick()
    r.cmd.set_mode_ardupilot(r.t, 4)
    r.cmd.arm(r.t)
    assert r.cmd.takeoff(r.t, 5.0) == AckResult.ACCEPTED
    assert r.run(3.0, until=lambda r: r.cmd.landed_state == LandedState.TAKEOFF)
    assert r.run(20.0, until=lambda r: r.cmd.landed_state == LandedState.IN_AIR)
    assert r.cmd.custom_mode == 4 and r.cmd.base_mode & 128 and r.cmd.base_mode & 8
    r.run(4.0)
    np.testing.assert_allclose(r.pos, [0.0, 0.0, 5.0], atol=0.05)
    assert r.cmd.takeoff(r.t, 8.0) == AckResult.FAILED  # already flying


def test_ardupilot_guided_velocity_times_out_after_guid_timeout():
    r = Rig("ardupilot")
    r.hover(altitude=4.0)
    vel = SP.trajectory(
        position_enu_m=[0, 0, 4.0], velocity_enu_mps=[2.0, 0, 0], mask=M_VEL_XY | M_POS_Z
    )
    assert r.cmd.on_setpoint(r.t, vel).accepted  # no proof of life needed in GUIDED
    t_sp = r.t
    r.run(2.5)
    assert r.vel[0] == pytest.approx(2.0, abs=0.15)  # still flying the 2.5 s old target
    while r.t < t_sp + 3.0 + UPDATE_S:
        r.tick()
    x_stop = r.pos[0]
    r.run(8.0)
    assert np.linalg.norm(r.vel) < 0.05  # timed out: holds the stopping point
    assert r.pos[0] == pytest.approx(x_stop + 4.0 / (2 * 2.5), abs=0.3)  # WPNAV_ACCEL
    assert r.cmd.custom_mode == 4


def test_ardupilot_setpoints_ignored_outside_guided():
    r = Rig("ardupilot")
    r.hover(altitude=3.0)
    r.cmd.set_mode_ardupilot(r.t, 5)  # LOITER
    res = r.cmd.on_setpoint(r.t, SP.trajectory(position_enu_m=[5.0, 0, 3.0]))
    assert not res.accepted and r.cmd.ignored_setpoints == 1 and r.cmd.rejected_setpoints == 0
    p0 = r.pos.copy()
    r.run(3.0)
    np.testing.assert_allclose(r.pos, p0, atol=0.1)


def test_ardupilot_attitude_target_thrust_is_climb_rate():
    r = Rig("ardupilot")
    r.hover(altitude=4.0)
    sp = SP.attitude(quat_from_euler(0, 0, 0), 0.5, climb_rate_thrust=True)
    r.run(2.0, stream=sp)
    assert abs(r.vel[2]) < 0.05 and r.pos[2] == pytest.approx(4.0, abs=0.1)


def test_ardupilot_land_disarms_on_landing_and_land_is_not_armable():
    r = Rig("ardupilot")
    r.hover(altitude=3.0)
    assert r.cmd.land(r.t) == AckResult.ACCEPTED
    assert r.cmd.custom_mode == 9 and r.cmd.landed_state == LandedState.LANDING
    r.run(2.0)
    assert r.vel[2] == pytest.approx(-0.5, abs=0.05)  # LAND_SPEED 50 cm/s
    assert r.run(15.0, until=lambda r: r.swarm.state.landed[0])
    t_touch = r.t
    assert r.run(3.0, until=lambda r: not r.cmd.armed)
    assert r.t - t_touch == pytest.approx(1.0, abs=2 * UPDATE_S)  # at land detection
    assert r.cmd.custom_mode == 9
    assert r.cmd.arm(r.t) == AckResult.FAILED


def test_ardupilot_disarm_delay_and_disarm_in_air_fails():
    r = Rig("ardupilot")
    r.tick()
    r.cmd.set_mode_ardupilot(r.t, 4)
    t_arm = r.t
    r.cmd.arm(t_arm)
    assert r.run(12.0, until=lambda r: not r.cmd.armed)
    assert r.t - t_arm == pytest.approx(10.0, abs=2 * UPDATE_S)  # DISARM_DELAY
    r2 = Rig("ardupilot")
    r2.hover(altitude=3.0)
    assert r2.cmd.disarm(r2.t) == AckResult.FAILED
    assert r2.cmd.armed


def test_ardupilot_stabilize_in_air_is_radio_failsafe_land():
    r = Rig("ardupilot")
    r.hover(altitude=3.0)
    r.cmd.set_mode_ardupilot(r.t, 0)
    r.tick()
    assert r.cmd.custom_mode == 9


# ==========================================================================================
# parameters
# ==========================================================================================
def test_params_px4_defaults_types_and_validation():
    p = SimParams("px4")
    expected = {
        "MIS_TAKEOFF_ALT": 2.5,
        "COM_OF_LOSS_T": 1.0,
        "COM_OBL_RC_ACT": 0,
        "COM_DISARM_LAND": 2.0,
        "COM_DISARM_PRFLT": 10.0,
        "MPC_XY_VEL_MAX": 12.0,
        "MPC_Z_VEL_MAX_UP": 3.0,
        "MPC_Z_VEL_MAX_DN": 1.5,
        "MPC_TILTMAX_AIR": 45.0,
        "MPC_LAND_SPEED": 0.7,
        "MPC_TKO_SPEED": 1.5,
        "MPC_ACC_HOR": 3.0,
    }
    for name, value in expected.items():
        assert p[name] == pytest.approx(value)
    assert p.spec("COM_OBL_RC_ACT").type == ParamType.INT32 and isinstance(p["COM_OBL_RC_ACT"], int)
    assert p.spec("MIS_TAKEOFF_ALT").type == ParamType.REAL32
    assert all(len(n) <= 16 for n in p.names())
    stored = p.set("MIS_TAKEOFF_ALT", 3.3)
    assert stored == float(np.float32(3.3)) and p["MIS_TAKEOFF_ALT"] == stored
    v0 = p.version
    for name, value in (
        ("MPC_TILTMAX_AIR", 95.0),
        ("COM_OBL_RC_ACT", 2.5),
        ("NOPE", 1.0),
        ("COM_OF_LOSS_T", math.nan),
        ("COM_OBL_RC_ACT", 9),
    ):
        with pytest.raises(ParamError):
            p.set(name, value)
    assert p.version == v0 and p["MPC_TILTMAX_AIR"] == 45.0
    assert p.name_at(p.index("COM_OF_LOSS_T")) == "COM_OF_LOSS_T"


def test_param_value_encoding_px4_bytewise_ardupilot_cast():
    f = encode_param_value(4, ParamType.INT32, bytewise=True)
    assert f != 4.0 and decode_param_value(f, ParamType.INT32, bytewise=True) == 4
    assert encode_param_value(4, ParamType.INT16, bytewise=False) == 4.0
    assert encode_param_value(2.5, ParamType.REAL32, bytewise=True) == 2.5

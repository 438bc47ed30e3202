"""ArduCopter ``GUID_OPTIONS`` bit 3 flown: SET_ATTITUDE_TARGET's thrust field as a climb rate
(the default: 0.5 = no climb, 1 = ``WPNAV_SPEED_UP``, 0 = ``WPNAV_SPEED_DN``) or as collective
thrust 0..1 (bit 3 set, as PX4 always reads it). The commander at 50 Hz over the 1 kHz flight
stack, the setpoints converted by :func:`sim_bridge.mavlink_link.attitude_target_to_setpoint`.
"""

from __future__ import annotations

import pytest

from companion import frames
from companion.config import load_vehicle
from sim_bridge.commander import AckResult, Commander
from sim_bridge.flight_stack import M_CLIMB_RATE_THRUST, Swarm, gains_from_params
from sim_bridge.mavlink_link import attitude_target_to_setpoint
from sim_bridge.params import SimParams

DT = 0.02
GUIDED = 4
Q_LEVEL_NED = frames.quat_from_euler_ned_frd(0.0, 0.0, 0.0)


class GuidedFlight:
    """One ArduCopter vehicle hovering in GUIDED at 5 m, then flown by attitude targets."""

    def __init__(self, guid_options: int = 0) -> None:
        self.params = SimParams("ardupilot", {"GUID_OPTIONS": guid_options})
        self.cmd = Commander(self.params)
        self.swarm = Swarm(load_vehicle(), n=1, gains=gains_from_params(self.params))
        self.hover_thrust = self.swarm.models[0].hover_thrust_norm
        assert self.cmd.set_mode_ardupilot(self.t, GUIDED) == AckResult.ACCEPTED
        assert self.cmd.arm(self.t) == AckResult.ACCEPTED
        assert self.cmd.takeoff(self.t, 5.0) == AckResult.ACCEPTED
        self.run(12.0)
        assert self.z == pytest.approx(5.0, abs=0.15)

    @property
    def t(self) -> float:
        return self.swarm.state.t_s

    @property
    def z(self) -> float:
        return float(self.swarm.state.pos[0, 2])

    @property
    def vz(self) -> float:
        return float(self.swarm.state.vel[0, 2])

    def run(self, seconds: float, thrust: float | None = None) -> None:
        for _ in range(int(round(seconds / DT))):
            if thrust is not None:
                options = int(self.params["GUID_OPTIONS"])
                sp, why = attitude_target_to_setpoint(
                    0b00000111,
                    Q_LEVEL_NED,
                    (0.0, 0.0, 0.0),
                    thrust,
                    flavour="ardupilot",
                    thrust_is_thrust=bool(options & 8),
                )
                assert why == "" and self.cmd.on_setpoint(self.t, sp).accepted
            self.swarm.setpoints.set(0, self.cmd.update(self.t, self.swarm.state.vehicle(0)))
            self.swarm.step(int(round(DT / self.swarm.dt_s)))


def test_conversion_reads_thrust_as_climb_rate_unless_thrust_is_thrust():
    sp, _ = attitude_target_to_setpoint(7, Q_LEVEL_NED, (0, 0, 0), 0.5, flavour="ardupilot")
    assert sp.mask & M_CLIMB_RATE_THRUST and sp.thrust_norm == 0.5
    sp, _ = attitude_target_to_setpoint(
        7, Q_LEVEL_NED, (0, 0, 0), 0.3, flavour="ardupilot", thrust_is_thrust=True
    )
    assert not sp.mask & M_CLIMB_RATE_THRUST and sp.thrust_norm == pytest.approx(0.3)
    sp, _ = attitude_target_to_setpoint(7, Q_LEVEL_NED, (0, 0, 0), 0.3, flavour="px4")
    assert not sp.mask & M_CLIMB_RATE_THRUST  # PX4: thrust, always


def test_default_half_thrust_holds_altitude_and_three_quarters_climbs_at_half_speed_up():
    # given GUID_OPTIONS 0, hovering in GUIDED
    f = GuidedFlight()
    # when the thrust field is 0.5: no climb, whatever the hover thrust is
    f.run(4.0, thrust=0.5)
    assert f.z == pytest.approx(5.0, abs=0.2) and abs(f.vz) < 0.1
    # when it is 0.75: climb at (0.75 - 0.5) * 2 * WPNAV_SPEED_UP
    f.run(4.0, thrust=0.75)
    assert f.vz == pytest.approx(0.5 * float(f.params["WPNAV_SPEED_UP"]) / 100.0, abs=0.1)
    # when it is 0.25: descend at half WPNAV_SPEED_DN
    f.run(4.0, thrust=0.25)
    assert f.vz == pytest.approx(-0.5 * float(f.params["WPNAV_SPEED_DN"]) / 100.0, abs=0.1)


def test_bit_3_makes_it_thrust_hover_thrust_holds_and_half_thrust_climbs_hard():
    # given GUID_OPTIONS 8 (SetAttitudeTarget_ThrustAsThrust)
    f = GuidedFlight(guid_options=8)
    assert f.hover_thrust < 0.45
    # when the thrust field is the hover thrust, it roughly holds
    f.run(2.0, thrust=f.hover_thrust)
    assert abs(f.vz) < 0.3
    # when it is 0.5 (the climb-rate "hold"), it accelerates up: thrust above weight
    f.run(1.5, thrust=0.5)
    assert f.vz > 1.5

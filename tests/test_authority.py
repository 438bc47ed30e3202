"""Who has the vehicle (companion.authority): given/when/then on an injected clock."""

from __future__ import annotations

import pytest

from companion.authority import Authority, ModeKind, Observation, VehicleAuthority
from companion.mission import Phase

AIR = dict(armed=True, in_air=True)
GROUND = dict(armed=False, in_air=False)


def obs(phase: Phase, mode: ModeKind, **kw) -> Observation:
    return Observation(phase=phase, mode=mode, **({"mode_name": mode.value} | AIR | kw))


def engaged_px4() -> VehicleAuthority:
    a = VehicleAuthority(Phase.FORM_UP, attempts=3, retry_s=1.0)
    a.update(0.0, obs(Phase.FORM_UP, ModeKind.OTHER))
    assert a.state is Authority.ENGAGING
    a.update(0.1, obs(Phase.FORM_UP, ModeKind.OURS))
    assert a.state is Authority.ENGAGED
    return a


def test_px4_takes_off_in_the_window_then_engages_at_form_up():
    a = VehicleAuthority(Phase.FORM_UP, attempts=3, retry_s=1.0)
    assert a.update(0.0, obs(Phase.WAIT, ModeKind.OTHER, **GROUND)) == []
    assert not a.may_take_off(Phase.WAIT) and a.may_take_off(Phase.TAKEOFF)
    a.update(1.0, obs(Phase.TAKEOFF, ModeKind.TAKEOFF))  # climbing in AUTO.TAKEOFF
    a.update(2.0, obs(Phase.TAKEOFF, ModeKind.OTHER))  # AUTO.LOITER after the climb
    assert a.state is Authority.STANDBY and a.flown
    [t] = a.update(3.0, obs(Phase.FORM_UP, ModeKind.OTHER))
    assert (a.state, t.kind, t.severity) == (Authority.ENGAGING, "engaging", 6)
    assert a.mode_request_due(3.0) and not a.mode_request_due(3.5) and a.mode_request_due(4.0)
    [t] = a.update(4.1, obs(Phase.FORM_UP, ModeKind.OURS, mode_name="OFFBOARD"))
    assert a.guiding and t.text == "flowswarm: engaged (OFFBOARD)"
    assert not a.mode_request_due(10.0)  # engaged: no more requests


def test_engaging_gives_up_after_the_bounded_attempts():
    a = VehicleAuthority(Phase.FORM_UP, attempts=3, retry_s=1.0)
    a.update(0.0, obs(Phase.FORM_UP, ModeKind.OTHER))
    sent = [t for t in (0.0, 0.5, 1.0, 2.0, 2.5, 3.0, 4.0) if a.mode_request_due(t)]
    assert sent == [0.0, 1.0, 2.0]  # three, one a second
    assert a.update(2.5, obs(Phase.FORM_UP, ModeKind.OTHER)) == []  # the last one may still come
    [t] = a.update(3.0, obs(Phase.FORM_UP, ModeKind.OTHER))
    assert a.state is Authority.GAVE_UP and "gave up" in t.text and t.severity == 4
    assert a.hands_off and not a.mode_request_due(100.0) and not a.may_land()


@pytest.mark.parametrize("mode", [ModeKind.OTHER, ModeKind.LAND, ModeKind.TAKEOFF])
def test_a_mode_change_it_did_not_command_latches_yielded(mode):
    a = engaged_px4()
    [t] = a.update(5.0, obs(Phase.TRAJECTORY, mode, mode_name="AUTO.LOITER"))
    assert a.state is Authority.YIELDED and t.text == "flowswarm: yielded to AUTO.LOITER"
    # latched: nothing commanded, whatever the phase
    for phase in (Phase.TRAJECTORY, Phase.LAND):
        assert a.update(6.0, obs(phase, ModeKind.OTHER)) == []
        assert not (a.may_land() or a.mode_request_due(7.0) or a.may_take_off(phase))
        assert not a.guiding


def test_handing_back_resumes_and_the_land_phase_lands_once_acknowledged():
    a = engaged_px4()
    a.update(5.0, obs(Phase.TRAJECTORY, ModeKind.OTHER))
    [t] = a.update(9.0, obs(Phase.TRAJECTORY, ModeKind.OURS, mode_name="OFFBOARD"))
    assert a.guiding and "handed back" in t.text
    assert a.may_land()
    a.on_land_sent()
    a.on_land_ack(False)  # refused: try again
    assert a.may_land()
    a.on_land_ack(True)
    assert not a.may_land()
    assert a.update(20.0, obs(Phase.LAND, ModeKind.LAND)) == []  # commanded: not a yield
    [t] = a.update(30.0, obs(Phase.LAND, ModeKind.LAND, **GROUND))
    assert a.state is Authority.GROUNDED


def test_a_vehicle_that_landed_and_disarmed_after_flying_stays_down():
    a = engaged_px4()
    a.update(5.0, obs(Phase.TRAJECTORY, ModeKind.LAND))  # the GCS lands it: yielded
    a.update(9.0, obs(Phase.TRAJECTORY, ModeKind.OTHER, **GROUND))
    assert a.state is Authority.GROUNDED
    for phase in Phase:
        assert not a.may_take_off(phase)
    # even if someone selects OFFBOARD on the ground
    assert a.update(10.0, obs(Phase.TRAJECTORY, ModeKind.OURS, **GROUND)) == []
    assert a.state is Authority.GROUNDED and not a.guiding


def test_a_late_start_on_the_ground_does_not_take_off():
    a = VehicleAuthority(Phase.FORM_UP)
    # armed on the ground at form-up: a take-off of the window still under way, not a miss
    assert a.update(0.0, obs(Phase.FORM_UP, ModeKind.TAKEOFF, armed=True, in_air=False)) == []
    assert a.state is Authority.STANDBY
    [t] = a.update(0.0, obs(Phase.FORM_UP, ModeKind.OTHER, **GROUND))
    assert a.state is Authority.GROUNDED and "missed the take-off window" in t.text
    assert not a.may_take_off(Phase.TAKEOFF)


def test_ardupilot_engages_in_the_take_off_window_and_takes_off_in_guided():
    a = VehicleAuthority(Phase.TAKEOFF, attempts=3)
    a.update(0.0, obs(Phase.TAKEOFF, ModeKind.OTHER, **GROUND))
    assert a.state is Authority.ENGAGING and a.mode_request_due(0.0)
    a.update(0.5, obs(Phase.TAKEOFF, ModeKind.OURS, **GROUND))
    assert a.state is Authority.ENGAGED and a.may_take_off(Phase.TAKEOFF)
    a.update(1.0, obs(Phase.TAKEOFF, ModeKind.OURS))
    assert not a.may_take_off(Phase.FORM_UP)  # outside the window


def test_a_restarted_process_keeps_the_latch_of_the_same_mission_only(tmp_path):
    path = tmp_path / "vehicle_0.authority.json"
    a = engaged_px4()
    a.save(path, mission=100.0)
    assert VehicleAuthority.load(path, 100.0) == (Authority.STANDBY, True)  # engages again
    a.update(5.0, obs(Phase.TRAJECTORY, ModeKind.OTHER))
    a.save(path, mission=100.0)
    assert VehicleAuthority.load(path, 100.0) == (Authority.YIELDED, True)
    assert VehicleAuthority.load(path, 200.0) == (Authority.STANDBY, False)  # another mission
    path.write_text("{not json")
    assert VehicleAuthority.load(path, 100.0) == (Authority.STANDBY, False)
    assert not (tmp_path / "vehicle_0.authority.json.tmp").exists()

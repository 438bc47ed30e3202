"""The README's "what the companion does when ..." rows, live: one vehicle behind the simulated
PX4, its companion process, a ground station on the GCS link that injects the fault the way PX4
SITL takes it (``MAV_CMD_INJECT_FAILURE`` with ``SYS_FAILURE_EN`` = 1), and a Zenoh observer that
hears what the companion publishes to its peers.

Each flight is the low figure-eight without obstacles (the obstacle sensor still beats) at twice
real time: one vehicle needs about half a core so. The rows the unit tests drive with a
scripted autopilot (``tests/test_app_safety.py``) are flown here end to end: sensor lost and
back, a battery failsafe, GPS lost (own telemetry stops, the position failsafe lands), and the
companion's link lost both ways. The pilot's and the GCS's rows are
``tests/test_live.py::test_the_gcs_has_the_last_word``; a peer lost is the kill test there and
forged peer states are injected into its Table 3 flight.
"""

from __future__ import annotations

import numpy as np
import pytest
from live_flights import (
    FAILURE_BATTERY,
    FAILURE_DISTANCE_SENSOR,
    FAILURE_GPS,
    FAILURE_MAVLINK,
    FAILURE_OFF,
    FAILURE_OK,
    HOLD,
    LAND,
    OFFBOARD,
    Gcs,
    StateObserver,
    events,
    fly,
    low_figure_eight,
)
from pymavlink import mavutil

from companion.wire import Health
from flowswarm_lab.launcher import Launch

pytestmark = pytest.mark.live

SPEED = 2.0
ACCEPTED = 0
#: Commands only a vehicle's owner sends (mode, arm, take-off, land).
OWNER_COMMANDS = {176, 400, 22, 21}
SETPOINTS = ("SET_POSITION_TARGET_LOCAL_NED", "SET_ATTITUDE_TARGET")


class Flight:
    """One fault flight: the GCS, the observer of vehicle 0's states, the marks (mission
    times) of what happened, and the run's records afterwards."""

    def __init__(self, tmp_path, land_at_s: float) -> None:
        self.path, self.mission = low_figure_eight(tmp_path, land_at_s)
        self.out = tmp_path / "run"
        self.gcs = Gcs("px4")
        self.observer: StateObserver | None = None
        self.marks: dict[str, float] = {}

    def fly(self, script) -> dict:
        def during(launch: Launch) -> None:
            self.gcs.launch = launch
            self.observer = StateObserver(launch, 0, clock=self.gcs.tau)
            self.gcs.wait_tau(self.mission["trajectory_at_s"] + 2.0)
            assert self.gcs.hears_the_clock  # the marks are on the simulator's clock
            assert self.gcs.mode() == OFFBOARD["px4"], self.gcs.seen[-3:]
            assert self.gcs.set_int_param("SYS_FAILURE_EN", 1)
            script(self.gcs, self.marks)

        try:
            res, _ = fly(
                self.path, self.out, during=during, speed=SPEED, zenoh="router",
                gcs_port=self.gcs.port,
            )
        finally:
            self.gcs.close()
            if self.observer is not None:
                self.observer.close()
        self.events = events(self.out, 0)
        self.kinds = [e["event"] for e in self.events]
        run = np.load(self.out / "sim_run.npz")
        self.tau = run["t_s"] - (run["obstacle_t0_s"] - self.mission["trajectory_at_s"])
        self.pos = run["position_enu_m"][:, 0]
        return res

    def event_tau(self, kind: str) -> float:
        return next(e["tau_s"] for e in self.events if e["event"] == kind)

    def horizontal_travel(self, t0: float, t1: float) -> float:
        """How far the vehicle moved horizontally between mission times t0 and t1, m."""
        sel = (self.tau >= t0) & (self.tau <= t1)
        xy = self.pos[sel, :2]
        return float(np.linalg.norm(xy[-1] - xy[0]))

    def _wall(self, tau: float) -> float:
        """The wall time (the tlog's stamps) of mission time ``tau``, through an event's."""
        ev = next(e for e in self.events if e.get("tau_s") is not None)
        return ev["wall_s"] + (tau - ev["tau_s"]) / SPEED

    def _tlog(self, types: list[str]):
        log = mavutil.mavlink_connection(str(self.out / "vehicle_0.tlog"))
        while (msg := log.recv_match(type=types)) is not None:
            yield msg

    def sent_between(self, t0: float, t1: float = 1e9, types=("COMMAND_LONG",)) -> list:
        """What the companion sent (its tlog holds both directions) between mission times t0
        and t1: messages of ``types``, of COMMAND_LONG only the owner commands."""
        w0, w1 = self._wall(t0), self._wall(t1)
        return [
            (round(m._timestamp - w0, 2), m.get_type())
            for m in self._tlog(list(types))
            if m.get_srcSystem() != 1  # not the autopilot's
            and (m.get_type() != "COMMAND_LONG" or m.command in OWNER_COMMANDS)
            and w0 < m._timestamp < w1
        ]

    def first_setpoint_after(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """The first position setpoint the companion sent after mission time ``tau`` and the
        vehicle's position it had heard last before it (LOCAL_POSITION_NED), both NED."""
        w, here = self._wall(tau), None
        for m in self._tlog(["SET_POSITION_TARGET_LOCAL_NED", "LOCAL_POSITION_NED"]):
            if m.get_type() == "LOCAL_POSITION_NED":
                here = np.array([m.x, m.y, m.z])
            elif m._timestamp > w and here is not None:
                return np.array([m.x, m.y, m.z]), here
        raise AssertionError(f"no setpoint after mission time {tau}")


def test_the_obstacle_sensor_lost_holds_then_the_battery_failsafe_lands_it(tmp_path):
    """The obstacle sensor goes quiet (distance sensor OFF): SENSOR_LOST, the GCS is told, the
    vehicle holds where it is and its published health says so; the sensor back (OK): it flies
    on. Then the battery empties (COM_LOW_BAT_ACT 2, Land): PX4 holds, then lands; the companion
    yields at the first mode change, publishes YIELDED and FAILSAFE, commands nothing, and the
    landed vehicle stays on the ground."""
    f = Flight(tmp_path, 44.0)

    def script(gcs: Gcs, marks: dict) -> None:
        marks["off"] = gcs.tau()
        assert gcs.inject(FAILURE_DISTANCE_SENSOR, FAILURE_OFF) == ACCEPTED
        assert gcs.until(lambda: gcs.heard("obstacle sensor lost: hold") is not None, 10.0)
        gcs.wait_tau(marks["off"] + 4.0)
        marks["on"] = gcs.tau()
        assert gcs.inject(FAILURE_DISTANCE_SENSOR, FAILURE_OK) == ACCEPTED
        assert gcs.until(lambda: gcs.heard("obstacle sensor back") is not None, 10.0)
        gcs.wait_tau(marks["on"] + 4.0)
        assert gcs.set_int_param("COM_LOW_BAT_ACT", 2)
        marks["battery"] = gcs.tau()
        assert gcs.inject(FAILURE_BATTERY, FAILURE_OFF) == ACCEPTED
        assert gcs.until(lambda: gcs.mode() == HOLD["px4"], 10.0)
        assert gcs.until(lambda: gcs.mode() == LAND["px4"], 20.0)  # after COM_FAIL_ACT_T
        assert gcs.until(lambda: gcs.armed() is False, 60.0)
        marks["down"] = gcs.tau()
        gcs.wait_tau(f.mission["land_at_s"] + 3.0)

    res = f.fly(script)
    m, gcs = f.marks, f.gcs
    # the sensor: lost within its timeout (0.5 s) plus a tick, and back
    lost, back = f.event_tau("sensor_lost"), f.event_tau("sensor_back")
    assert m["off"] < lost < m["off"] + 1.5 and m["on"] < back < m["on"] + 1.5, (m, lost, back)
    # held where it was (the figure-eight goes on at about 1 m/s) ...
    assert f.horizontal_travel(lost + 1.5, m["on"]) < 0.3
    # ... and flew on once the sensor was back
    assert f.horizontal_travel(back + 1.0, m["battery"]) > 1.0
    # what the peers heard: SENSOR_LOST while it was lost, not before or after
    during = f.observer.between(lost + 0.3, back - 0.3)
    assert during and all(s.health & Health.SENSOR_LOST for s in during)
    flying = f.observer.between(back + 0.5, m["battery"])
    assert flying and not any(s.health & Health.SENSOR_LOST for s in flying)
    # the battery: the autopilot said why, the companion yielded and said so
    assert gcs.heard("battery", m["battery"]) is not None, gcs.texts
    assert gcs.heard("flowswarm: yielded to", m["battery"]) is not None, gcs.texts
    yielded = f.event_tau("authority_yielded")
    assert m["battery"] < yielded
    after = f.observer.between(yielded + 0.5, m["down"])
    assert after and all(s.health & Health.YIELDED for s in after)
    assert any(s.health & Health.FAILSAFE for s in after)
    # it commanded nothing after the failsafe took the vehicle and it stayed on the ground
    assert f.sent_between(yielded) == []
    assert not any(armed for tau, armed, _ in gcs.seen if tau > m["down"] + 0.5)
    assert "authority_grounded" in f.kinds and "land" not in f.kinds
    assert res["collisions"] == 0


def test_gps_lost_the_companion_stops_and_publishes_nothing_and_the_failsafe_lands(tmp_path):
    """GPS OFF: the estimate dead-reckons for EKF2_NOAID_TOUT (5 s), then PX4 streams no
    LOCAL_POSITION_NED and descends. The companion's own position goes stale: it stops the
    setpoints and publishes no state (its peers' copy goes stale instead of a frozen one being
    believed); it yields to the failsafe and the vehicle stays on the ground."""
    f = Flight(tmp_path, 44.0)

    def script(gcs: Gcs, marks: dict) -> None:
        marks["gps"] = gcs.tau()
        assert gcs.inject(FAILURE_GPS, FAILURE_OFF) == ACCEPTED
        assert gcs.until(lambda: gcs.mode() == LAND["px4"], 20.0)
        marks["failsafe"] = gcs.tau()
        assert gcs.until(lambda: gcs.armed() is False, 60.0)
        marks["down"] = gcs.tau()
        gcs.wait_tau(f.mission["land_at_s"] + 3.0)

    res = f.fly(script)
    m, gcs = f.marks, f.gcs
    stale = f.event_tau("state_stale")
    # the estimate was good for EKF2_NOAID_TOUT, then lost: stale, at the failsafe
    assert m["gps"] + 4.5 < stale < m["failsafe"] + 1.0, (m, stale)
    assert gcs.heard("flowswarm: own position", m["gps"]) is not None, gcs.texts
    assert gcs.heard("position lost", m["gps"]) is not None, gcs.texts
    # nothing published from the moment the position went stale to the end of the run
    assert f.observer.between(m["gps"], stale - 0.5)  # it published before
    assert f.observer.between(stale + 0.5, 1e9) == []
    # no setpoint after the stale mark, no owner command after the failsafe took the vehicle
    assert f.sent_between(stale + 0.1, types=SETPOINTS) == []
    assert f.sent_between(stale) == []
    assert "authority_yielded" in f.kinds and "authority_grounded" in f.kinds
    assert not any(armed for tau, armed, _ in gcs.seen if tau > m["down"] + 0.5)
    assert "land" not in f.kinds
    assert res["collisions"] == 0


def test_the_companion_link_lost_both_ways_it_commands_and_publishes_nothing(tmp_path):
    """The companion's MAVLink link goes silent both ways (MAVLink signal OFF on link 1): PX4's
    offboard-loss failsafe (COM_OF_LOSS_T, 1 s) holds the vehicle; the companion hears no
    HEARTBEAT, says the link is lost, and publishes nothing. The link back (OK): the vehicle is
    the failsafe's, so the companion yields and requests nothing. The GCS hands it back
    (OFFBOARD): guidance resumes from where the vehicle is (bumpless), and the companion lands
    it at the end of the mission."""
    f = Flight(tmp_path, 40.0)

    def script(gcs: Gcs, marks: dict) -> None:
        marks["cut"] = gcs.tau()
        assert gcs.inject(FAILURE_MAVLINK, FAILURE_OFF, 1) == ACCEPTED
        assert gcs.until(lambda: gcs.mode() == HOLD["px4"], 10.0)  # offboard loss
        gcs.wait_tau(marks["cut"] + 6.0)
        marks["restored"] = gcs.tau()
        assert gcs.inject(FAILURE_MAVLINK, FAILURE_OK, 1) == ACCEPTED
        assert gcs.until(lambda: gcs.heard("flowswarm: yielded to") is not None, 10.0)
        gcs.wait_tau(marks["restored"] + 3.0)
        marks["handback"] = gcs.tau()
        assert gcs.select(OFFBOARD["px4"])
        assert gcs.until(lambda: gcs.heard("handed back") is not None, 10.0)
        gcs.wait_tau(f.mission["land_at_s"] + 3.0)

    res = f.fly(script)
    m, gcs = f.marks, f.gcs
    lost = f.event_tau("link_lost")
    assert m["cut"] < lost < m["restored"], (m, lost)
    # nothing published while the link was down (the state goes stale within 0.2 s)
    assert f.observer.between(m["cut"] + 0.5, m["restored"]) == []
    # the link back: it yielded to the failsafe's Hold, published that, and left it in Hold
    yielded = f.event_tau("authority_yielded")
    assert m["restored"] < yielded < m["restored"] + 2.0
    back = f.observer.between(yielded + 0.5, m["handback"])
    assert back and all(s.health & Health.YIELDED for s in back)
    held = [mode for tau, _, mode in gcs.seen if m["restored"] + 0.5 < tau < m["handback"]]
    assert held and set(held) == {HOLD["px4"]}, held
    assert f.sent_between(m["cut"], m["handback"]) == []
    # handed back: the first setpoint starts at the vehicle (the shaper's 0.5 m leash), not
    # at its slot, which flew on along the figure-eight while the vehicle held
    resumed = [e["tau_s"] for e in f.events if e["event"] == "authority_engaged"][-1]
    assert resumed > m["handback"]
    setpoint, here = f.first_setpoint_after(resumed)
    assert np.linalg.norm(setpoint - here) < 0.6, (setpoint, here)
    # and it was the companion's again: it landed it in the land phase
    assert "land" in f.kinds and "landed" in f.kinds
    assert res["mission_completed"] and res["collisions"] == 0

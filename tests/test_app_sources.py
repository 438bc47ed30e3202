"""A companion's obstacle sources on its autopilot link, against the scripted autopilot
(tests/scripted_autopilot.py) on one manual clock: ADS-B traffic becomes a track with the
aircraft's own velocity, a range sensor's returns become tracks and its silence a lost sensor."""

from __future__ import annotations

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mav
from test_app_safety import MISSION, rig  # noqa: F401  (the fixture)

from companion import obstacle_sources as src

SENSING = {"noise_std_m": 0.05, "rate_hz": 20.0, "kalman_filter": True}


def adsb_from(r, enu, vel, icao=0x123456):
    """An ADSB_VEHICLE of an aircraft at ``enu`` (the swarm frame) flying ``vel``."""
    lat, lon, alt = r.comp.link.swarm_origin.enu_to_geodetic(np.asarray(enu, float)).tolist()
    course = np.degrees(np.arctan2(vel[0], vel[1])) % 360.0
    flags = (src.ADSB_VALID_COORDS | src.ADSB_VALID_ALTITUDE | src.ADSB_VALID_HEADING
             | src.ADSB_VALID_VELOCITY | src.ADSB_VERTICAL_VELOCITY_VALID)  # fmt: skip
    return r.ap.mav.adsb_vehicle_encode(
        icao, round(lat * 1e7), round(lon * 1e7), src.ADSB_ALTITUDE_GEOMETRIC, round(alt * 1e3),
        round(course * 100) % 36000, round(np.hypot(vel[0], vel[1]) * 100), round(vel[2] * 100),
        b"TRAFFIC1", mav.ADSB_EMITTER_TYPE_UAV, 0, flags, 1200,
    )  # fmt: skip


def test_adsb_traffic_is_an_obstacle_with_its_reported_velocity_and_no_sensor_watch(rig):  # noqa: F811
    # given a companion whose only obstacle source is ADS-B, flying the trajectory
    r = rig("px4", sensing={**SENSING, "sources": ["adsb"]})
    r.engaged()
    assert not r.comp._sensing_on  # a receiver is silent when the sky is empty
    # when an aircraft 8 m north reports itself at 2 Hz, flying 3 m/s south
    vel = np.array([0.0, -3.0, 0.0])
    reports = []

    p0, t0 = r.comp.link.state.position_m + np.array([0.0, 8.0, 0.0]), r.comp.swarm_now()

    ticks = []

    def report():
        ticks.append(1)
        if len(ticks) % 25 == 1:  # at once, then every 0.5 s of ticks
            here = p0 + vel * (r.comp.swarm_now() - t0)
            r.ap.send(adsb_from(r, here, vel))
            reports.append(here)

    for seconds in (0.1, 1.5):  # one report; then three more
        r.fly(seconds, each=report)
        # then it is an obstacle: its ICAO address as the track id, its own velocity from
        # the first report on (not the filter's initial 0), the protected radius
        obs = r.comp._obstacles(r.comp.tau())
        ids = list(obs.ids)
        assert src.ADSB_ID_BASE + 0x123456 in ids, ids
        k = ids.index(src.ADSB_ID_BASE + 0x123456)
        np.testing.assert_allclose(obs.velocity[k], vel, atol=0.3)
        assert obs.semi_axes[k][0] == 4.0
    assert r.comp.local_sources.received["adsb"] == len(reports) >= 2
    assert not r.events("sensor_lost")


def range_message(r, distances_cm):
    return r.ap.mav.obstacle_distance_encode(
        0, mav.MAV_DISTANCE_SENSOR_LASER, list(distances_cm), 5, 20, 1000, 5.0, 0.0,
        src.MAV_FRAME_GLOBAL,
    )  # fmt: skip


def test_a_range_sensor_gives_tracks_and_its_silence_is_a_lost_sensor(rig):  # noqa: F811
    # given a companion whose only obstacle source is the range sensor, beating at 50 Hz
    r = rig("px4", sensing={**SENSING, "sources": ["range"]}, sensor_watch=None)
    assert r.comp._sensing_on
    d = np.full(72, 1001)
    d[[71, 0, 1]] = 400  # something 4 m north

    beating = True

    def beat():
        if beating:
            r.ap.send(range_message(r, d))

    r.fly_to(MISSION["trajectory_at_s"] + 1.0, each=beat)
    # then the returns are an (anonymous) track 4 m + its radius north of the vehicle
    obs = r.comp._obstacles(r.comp.tau())
    assert len(obs.ids) == 1 and obs.ids[0] < 0
    me = r.comp.link.state.position_m
    assert 4.0 < obs.position[0][1] - me[1] < 5.5
    assert r.comp.local_sources.received["range"] > 50
    assert not r.events("sensor_lost")
    # and each fused batch's reaction latency is recorded: sensed, then used by the setpoint
    # of the next tick at the latest (the scripted autopilot answers between ticks)
    lat = np.array(r.comp._records["detection_latency_ms"])
    assert lat.size > 50
    assert lat.min() >= 0.0 and lat.max() <= 2e3 * r.tick_s
    # and when the sensor goes quiet, the companion holds (safety.on_sensor_loss)
    beating = False
    assert r.fly(1.0, until=lambda: r.comp._sensor_lost)
    assert r.events("sensor_lost")


def test_obstacle_distance_3d_points_of_a_tick_become_one_obstacle(rig):  # noqa: F811
    """ArduPilot's OBSTACLE_DISTANCE_3D (not in the common dialect the companion speaks): three
    points of obstacle 5, 5 m ahead, each tick; one from another system is refused."""
    from pymavlink.dialects.v20 import ardupilotmega as apm

    r = rig("ardupilot", sensing={**SENSING, "sources": ["range3d"]})
    enc = apm.MAVLink(None, 1, 1)
    other = apm.MAVLink(None, 9, 1)

    def points():
        for dy in (-0.5, 0.0, 0.5):
            m = enc.obstacle_distance_3d_encode(0, 0, src.MAV_FRAME_BODY_FRD, 5, 5.0, dy, 0.0,
                                                0.2, 20.0)  # fmt: skip
            r.ap.sock.sendto(m.pack(enc), r.ap.peer)
        m = other.obstacle_distance_3d_encode(0, 0, src.MAV_FRAME_BODY_FRD, 6, 5.0, 0, 0, 0.2, 20)
        r.ap.sock.sendto(m.pack(other), r.ap.peer)

    r.fly_to(MISSION["trajectory_at_s"] + 1.0, each=points)
    obs = r.comp._obstacles(r.comp.tau())
    assert obs.ids.tolist() == [src.RANGE3D_ID_BASE + 5]
    d = np.linalg.norm(obs.position[0] - r.comp.link.state.position_m)
    assert 4.0 < d < 6.0 and obs.semi_axes[0][0] == pytest.approx(0.7, abs=0.01)
    assert r.comp.local_sources.rejected["range3d_other_system"] > 50
    assert r.comp.local_sources.received["range3d"] > 50


def test_a_busy_sky_keeps_the_aircraft_table_bounded(rig):  # noqa: F811
    """More ADS-B aircraft at once than MAX_AIRCRAFT: the rest are dropped and counted; once
    the old ones age out, new ones are taken again."""
    from companion import local_sources

    r = rig("px4", sensing={**SENSING, "sources": ["adsb"]})
    r.engaged()
    here = r.comp.link.state.position_m
    for i in range(local_sources.MAX_AIRCRAFT + 5):
        r.ap.send(adsb_from(r, here + [50.0, 0.0, 0.0], np.array([1.0, 0.0, 0.0]), icao=i + 1))
        if i % 50 == 0:
            r.fly(0.02)
    r.fly(0.1)
    ls = r.comp.local_sources
    assert len(ls._velocities) == local_sources.MAX_AIRCRAFT
    assert ls.rejected["adsb_too_many_aircraft"] == 5
    r.fly(local_sources.ADSB_VELOCITY_MAX_AGE_S + 0.5)
    r.ap.send(adsb_from(r, here + [50.0, 0.0, 0.0], np.array([1.0, 0.0, 0.0]), icao=9999))
    r.fly(0.1)
    assert len(ls._velocities) == 1


def test_a_peer_state_counts_its_reaction_latency_once_at_its_first_use(rig):  # noqa: F811
    from companion import wire

    # given a companion in flight, and a peer state measured 30 ms ago
    r = rig("px4")
    r.engaged()
    now = r.comp.swarm_now()
    state = wire.VehicleState(1, 7, now - 0.03, (0.0, 0.0, 5.0), (0.0, 0.0, 0.0))
    # when two setpoints use it, then a newer one
    r.comp._record_latency({1: state})
    r.comp._record_latency({1: state})
    r.comp._record_latency({1: wire.VehicleState(1, 8, now, (0.0, 0.0, 5.0), (0.0, 0.0, 0.0))})
    # then each state's latency is recorded once, from its measurement instant
    lat = r.comp._records["peer_latency_ms"]
    assert len(lat) == 2 and lat[0] == pytest.approx(30.0, abs=1.0) and 0.0 <= lat[1] < 1.0

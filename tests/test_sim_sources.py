"""The simulator presents its obstacles through each source (sim_bridge/sources.py) and a
companion's autopilot link hears them (companion/local_sources.py): real UDP on 127.0.0.1,
the simulator stepped by hand."""

from __future__ import annotations

import numpy as np
import pytest
from test_sim_server import Recorder, scenario

from companion.autopilot import AutopilotLink
from companion.frames import MapProjection
from companion.local_sources import LocalSources
from companion.obstacle_sources import ADSB_ID_BASE
from flowswarm_lab.ports import free_udp_port
from sim_bridge.server import DEFAULT_HOME, ServerConfig, SimServer

TRAFFIC = {"shape": "sphere", "radius_m": 1.5, "position_m": [0.0, 6.0, 0.0], "traffic": True,
           "icao_address": 0xC0FFEE, "velocity_mps": [0.5, 0.0, 0.0]}  # fmt: skip
ROCK = {"shape": "sphere", "radius_m": 1.5, "position_m": [0.0, -5.0, 0.0]}


@pytest.fixture
def rig():
    """A one-vehicle simulator with a traffic obstacle 6 m north and another 5 m south,
    every source on; a companion's link and its local sources on vehicle 0's API link."""
    sc = scenario(
        [TRAFFIC, ROCK],
        [[0.0, 0.0, 0.0]],
        sensing={"noise_std_m": 0.0, "rate_hz": 20.0, "sources": ["zenoh", "adsb", "range"]},
    )
    port = free_udp_port()
    pub = Recorder()
    srv = SimServer(
        ServerConfig(scenario=sc, base_port=port, api_local_port_base=0, gcs_port=0,
                     bind_host="127.0.0.1", speed=0, status_period_s=0),
        publisher=pub,
    )  # fmt: skip
    link = AutopilotLink(
        f"udpin:127.0.0.1:{port}", target_system=1, swarm_origin=MapProjection(*DEFAULT_HOME)
    )
    got = []
    local = LocalSources(
        sc.sensing, link, 0, link.swarm_origin,
        lambda: srv.swarm_time(srv.now_s()), lambda b, hb: got.append((b, hb)),
    )  # fmt: skip
    try:
        yield srv, link, local, got, pub
    finally:
        link.close()
        srv.close(write=False)


def fly(srv, link, seconds):
    for _ in range(int(round(seconds / srv.chunk_s))):
        srv.step()
        link.send_heartbeat()  # the simulator answers where it hears from
        link.poll(0.0)


def test_every_source_reaches_the_companion(rig):
    srv, link, local, got, pub = rig
    fly(srv, link, 3.0)
    adsb = [b for b, hb in got if not hb]
    ranges = [b for b, hb in got if hb]
    # ADS-B: the traffic obstacle at 2 Hz with its ICAO address, where it truly is
    assert len(adsb) == pytest.approx(6, abs=1)
    assert all(list(b.ids) == [ADSB_ID_BASE + 0xC0FFEE] for b in adsb)
    last = adsb[-1]
    truth = srv.world.states(srv._obstacle_time(last.t_s - srv.clock_unix0_s)).position_m[0]
    np.testing.assert_allclose(last.position_enu_m[0], truth, atol=0.05)
    assert last.semi_axes_m[0, 0] == 4.0  # the protected sphere, not the obstacle
    vel, _ = local.velocities_for(last.ids, last.t_s)
    np.testing.assert_allclose(vel[0], [0.5, 0.0, 0.0], atol=0.01)
    # range: every sensing period once the pose is known, both obstacles seen (it is physical)
    assert len(ranges) > 40
    seen = ranges[-1].position_enu_m
    assert len(seen) == 2
    now = srv.world.states(srv._obstacle_time(ranges[-1].t_s - srv.clock_unix0_s))
    for centre in now.position_m:
        d = np.linalg.norm(seen[:, :2] - centre[:2], axis=1)
        assert d.min() < 0.6, (seen, now.position_m)
    # zenoh: the traffic obstacle has left the detections (ADS-B reports it)
    assert pub.batches and all(list(d.ids) in ([], [1]) for _, _, d in pub.batches)
    assert any(list(d.ids) == [1] for _, _, d in pub.batches)
    assert local.received["adsb"] == len(adsb) and local.received["range"] == len(ranges)
    assert set(local.rejected) <= {"range_no_pose"} and local.rejected["range_no_pose"] <= 2


def test_a_failed_distance_sensor_silences_the_range_sensor_not_adsb(rig):
    srv, link, local, got, _ = rig
    fly(srv, link, 1.5)
    srv.commanders[0].inject_failure(srv.now_s(), 7, 1)  # distance sensor OFF
    fly(srv, link, 0.2)  # what was in flight
    mark = len(got)
    fly(srv, link, 1.5)
    after = got[mark:]
    assert not [b for b, hb in after if hb]
    assert len([b for b, hb in after if not hb]) >= 2


def test_without_the_range_source_no_obstacle_distance_is_sent(rig):
    srv, link, local, got, _ = rig
    srv.presenter.range = False
    fly(srv, link, 1.0)
    assert got and all(not hb for _, hb in got)



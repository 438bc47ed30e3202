"""sim_bridge.server: the sensor heartbeat (a detection batch per vehicle every sensing period,
empty ones too), collisions found at the physics rate, and the atomic run file.

The server is stepped in-process and unpaced (:meth:`SimServer.step`); its MAVLink links are
bound to free loopback ports and nobody talks to them. Times are simulated time.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.scenario import scenario_from_dict
from flowswarm_lab.ports import free_udp_port
from sim_bridge import server as server_module
from sim_bridge.commander import AckResult
from sim_bridge.server import ServerConfig, SimServer

VP = load_vehicle()


class Recorder:
    """A :class:`~sim_bridge.server.DetectionPublisher` that keeps what it is given."""

    def __init__(self) -> None:
        self.batches: list[tuple[int, int, object]] = []

    def publish(self, vehicle_index, vehicle_id, detections) -> None:
        self.batches.append((vehicle_index, vehicle_id, detections))

    def close(self) -> None:
        pass


@pytest.fixture
def servers():
    made: list[SimServer] = []

    def make(publisher=None, **cfg) -> SimServer:
        base = dict(
            base_port=free_udp_port(),
            api_local_port_base=0,
            gcs_port=0,
            bind_host="127.0.0.1",
            speed=0,
            status_period_s=0,
        )
        srv = SimServer(ServerConfig(**{**base, **cfg}), publisher=publisher)
        made.append(srv)
        return srv

    try:
        yield make
    finally:
        for srv in made:
            srv.close(write=False)


def step_for(srv: SimServer, seconds: float) -> None:
    for _ in range(int(round(seconds / srv.chunk_s))):
        srv.step()


def scenario(obstacles: list[dict], positions: list[list[float]], **extra):
    return scenario_from_dict(
        {
            "name": "t",
            "formation": {"slots_m": [[3.0 * k, 0, 0] for k in range(len(positions))]},
            "vehicles": {"initial_positions_m": positions},
            "trajectory": {"kind": "line", "start_m": [0, 0, 5], "velocity_mps": [0, 0, 0]},
            "obstacles": obstacles,
            **extra,
        }
    )


# ==========================================================================================
# the sensor heartbeat
# ==========================================================================================
def test_every_vehicle_publishes_a_batch_every_sensing_period_empty_ones_too(servers):
    # given two vehicles, an obstacle next to vehicle 0 only, sensing at 20 Hz
    sc = scenario(
        [{"shape": "sphere", "radius_m": 1.0, "position_m": [4.0, 0.0, 0.0]}],
        [[0.0, 0.0, 0.0], [60.0, 0.0, 0.0]],
        sensing={"noise_std_m": 0.0, "rate_hz": 20.0},
    )
    pub = Recorder()
    srv = servers(pub, scenario=sc, n_vehicles=2)
    # when 2 s pass
    step_for(srv, 2.0)
    # then each vehicle published 40 batches (+-1), its own id, the swarm time on each
    by_vehicle = {i: [d for j, _, d in pub.batches if j == i] for i in (0, 1)}
    for i in (0, 1):
        assert len(by_vehicle[i]) == pytest.approx(40, abs=1)
        assert all(vid == idx for idx, vid, _ in pub.batches)
    stamps = [d.t_s - srv.clock_unix0_s for d in by_vehicle[1]]
    assert np.allclose(np.diff(stamps), 0.05, atol=srv.chunk_s + 1e-9)
    # vehicle 1 sees nothing: empty batches; vehicle 0 sees its obstacle every time
    assert all(d.ids.size == 0 for d in by_vehicle[1])
    assert all(list(d.ids) == [0] for d in by_vehicle[0])
    # and the counters tell batches, non-empty batches and detections apart
    assert srv.detections_published == len(pub.batches)
    assert srv.detection_batches_nonempty == len(by_vehicle[0])
    assert srv.detections_reported == len(by_vehicle[0])


def test_without_obstacles_the_sensors_still_beat(servers):
    pub = Recorder()
    srv = servers(pub, n_vehicles=3)
    step_for(srv, 1.0)
    counts = [sum(1 for j, _, _ in pub.batches if j == i) for i in range(3)]
    assert counts == [pytest.approx(20, abs=1)] * 3  # 20 Hz without a scenario
    assert srv.detection_batches_nonempty == 0 and srv.detections_reported == 0


def test_an_injected_distance_sensor_failure_silences_that_vehicles_sensor(servers):
    # given three vehicles whose sensors beat at 20 Hz
    pub = Recorder()
    srv = servers(pub, n_vehicles=3)
    step_for(srv, 0.5)
    # when vehicle 1's obstacle sensor is failed (MAV_CMD_INJECT_FAILURE, distance sensor, OFF)
    srv.commanders[1].inject_failure(srv.now_s(), 7, 1)
    mark = len(pub.batches)
    step_for(srv, 1.0)
    # then it publishes nothing, not even the empty heartbeat batches; the others go on
    counts = [sum(1 for j, _, _ in pub.batches[mark:] if j == i) for i in range(3)]
    assert counts == [pytest.approx(20, abs=1), 0, pytest.approx(20, abs=1)]
    # and when it is restored (OK), it beats again
    srv.commanders[1].inject_failure(srv.now_s(), 7, 0)
    mark = len(pub.batches)
    step_for(srv, 1.0)
    assert sum(1 for j, _, _ in pub.batches[mark:] if j == 1) == pytest.approx(20, abs=1)


# ==========================================================================================
# collisions at the physics rate
# ==========================================================================================
def test_a_contact_shorter_than_the_record_period_is_found(servers, tmp_path):
    # given a ball (0.5 m) crossing a parked vehicle at 30 m/s, 0.3 m above its centre: in
    # contact for ~46 ms around t = 0.3 s, between the 5 Hz records at 0.2 s and 0.4 s
    speed, r_ball, dz, x0 = 30.0, 0.5, 0.3, -9.0
    sc = scenario(
        [
            {
                "shape": "sphere",
                "radius_m": r_ball,
                "position_m": [x0, 0.0, dz],
                "velocity_mps": [speed, 0.0, 0.0],
            }
        ],
        [[0.0, 0.0, 0.0]],
    )
    srv = servers(scenario=sc, record_hz=5.0, out_dir=tmp_path)
    step_for(srv, 1.0)
    # then exactly one collision, stamped at the physics step the contact began
    assert len(srv.collisions) == 1
    t, kind, a, b, dist = srv.collisions[0]
    half_chord = math.sqrt((r_ball + VP.radius_m) ** 2 - dz**2)
    assert (kind, a, b) == ("obstacle", 0, 0)
    assert t == pytest.approx((-x0 - half_chord) / speed, abs=srv.swarm.dt_s + 1e-9)
    assert dist < VP.radius_m
    rec_t = srv.recorder.arrays()["t_s"]
    assert not np.any(np.abs(rec_t - t) < 1e-6)  # not a record instant
    # and the run file holds it in the same fields as before
    d = np.load(srv.close())
    assert list(d["collision_kind"]) == ["obstacle"]
    assert (d["collision_a"][0], d["collision_b"][0]) == (0, 0)
    assert d["collision_t_s"][0] == pytest.approx(t)
    assert d["collision_distance_m"][0] == pytest.approx(dist)


def test_stepping_one_physics_step_at_a_time_changes_nothing(servers):
    # given two identical vehicles taking off, one next to a large obstacle (checked every
    # physics step) and one alone (one compiled call per chunk)
    near = scenario(
        [{"shape": "ellipsoid", "semi_axes_m": [3.0, 1.0, 1.0], "position_m": [0.0, 2.0, 2.0]}],
        [[0.0, 0.0, 0.0]],
    )
    alone = scenario([], [[0.0, 0.0, 0.0]])
    a, b = servers(scenario=near), servers(scenario=alone)
    for srv in (a, b):
        srv.step()
        assert srv.commanders[0].arm(srv.now_s()) == AckResult.ACCEPTED
        assert srv.commanders[0].takeoff(srv.now_s()) == AckResult.ACCEPTED
    for srv, want in ((a, ([(0, 0)], [])), (b, ([], []))):
        st = srv.swarm.state
        assert srv.contacts.candidates(0.0, st.pos, st.vel, srv.chunk_s) == want
    step_for(a, 2.0)
    step_for(b, 2.0)
    # then the same state, bit for bit, at the same time
    assert a.now_s() == b.now_s()
    assert np.array_equal(a.swarm.state.x, b.swarm.state.x)
    assert a.swarm.state.pos[0, 2] > 1.0 and a.collisions == []


# ==========================================================================================
# the atomic run file
# ==========================================================================================
def test_run_file_is_replaced_whole_and_no_temporary_file_stays(servers, tmp_path):
    srv = servers(n_vehicles=1, out_dir=tmp_path)
    step_for(srv, 0.2)
    first = srv.write_run_file(tmp_path)
    n_first = np.load(first)["t_s"].size
    step_for(srv, 0.2)
    second = srv.write_run_file(tmp_path)
    assert second == first == tmp_path / "sim_run.npz"
    assert np.load(second)["t_s"].size > n_first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim_run.npz"]


def test_a_failed_write_leaves_the_previous_run_file(servers, tmp_path, monkeypatch):
    srv = servers(n_vehicles=1)
    step_for(srv, 0.2)
    path = srv.write_run_file(tmp_path)
    before = path.read_bytes()

    def broken(f, **arrays):
        f.write(b"PK\x03\x04 half a zip")
        raise OSError("disk full")

    monkeypatch.setattr(server_module.np, "savez_compressed", broken)
    with pytest.raises(OSError, match="disk full"):
        srv.write_run_file(tmp_path)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["sim_run.npz"]

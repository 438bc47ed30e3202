"""External perception over Zenoh (docs/detections.md): the spec's bytes are what the wire
module decodes, perception batches reach a subscriber of the perception keys only, a companion
takes them as seen from its own position (and not as its sensor's heartbeat), and
``flowswarm publish-obstacle`` publishes a moving obstacle stamped on the swarm's clock."""

from __future__ import annotations

import importlib.util
import threading
import time
import types

import numpy as np
import pytest
from test_app_safety import MISSION, rig  # noqa: F401  (the fixture)
from zenoh_helpers import wait_until

from companion import wire
from companion.wire import DetectionBatch, VehicleState
from flowswarm_lab import publish_obstacle
from flowswarm_lab.launcher import main as flowswarm_main
from flowswarm_lab.publish_obstacle import SwarmClock

SWARM = "test"
REPO = __import__("pathlib").Path(__file__).resolve().parent.parent


def example_module():
    spec = importlib.util.spec_from_file_location(
        "perception_publisher", REPO / "examples" / "perception_publisher.py"
    )
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_the_documented_bytes_are_what_a_companion_decodes():
    """examples/perception_publisher.py packs the batch from the spec with ``struct`` alone:
    the wire module decodes every field back; a wrong magic, reserved field or length is
    refused."""
    ex = example_module()
    records = [
        ((1.0, -2.0, 30.5), 12, (1.0, 2.0, 0.5), (0.0, 0, 0, 1.0)),
        ((4.0, 5.0, 6.0), -1, (1.0, 1.0, 1.0), (1.0, 0, 0, 0)),
    ]
    data = ex.batch(7, 1.7e9 + 0.25, records)
    assert len(data) == wire.detection_batch_size(2) == 16 + 2 * 56
    b = wire.decode_detections(data)
    assert b.vehicle_id == 7 and b.t_s == 1.7e9 + 0.25 and b.ids.tolist() == [12, -1]
    np.testing.assert_array_equal(b.position_enu_m, [[1.0, -2.0, 30.5], [4.0, 5.0, 6.0]])
    np.testing.assert_array_equal(b.semi_axes_m[0], [1.0, 2.0, 0.5])
    np.testing.assert_array_equal(b.quat_wxyz[0], [0.0, 0.0, 0.0, 1.0])
    assert wire.encode_detections(b) == data  # and back, byte for byte
    for bad, reason in (
        (b"\x45" + data[1:], "magic"),
        (data[:6] + b"\x01\x00" + data[8:], "reserved"),
        (data[:-1], "short"),
    ):
        with pytest.raises(wire.WireError) as exc:
            wire.decode_detections(bad)
        assert exc.value.reason == reason


def test_perception_keys():
    assert wire.perception_key("s", 7) == "flowswarm/s/perception/7/detections"
    assert wire.parse_perception_key("flowswarm/s/perception/7/detections", "s") == 7
    for bad in ("flowswarm/s/vehicle/7/detections", "flowswarm/s/perception/07/detections"):
        with pytest.raises(wire.WireError):
            wire.parse_perception_key(bad, "s")


def a_batch(source, t_s=5.0):
    return DetectionBatch(source, t_s, [3], [[1.0, 2.0, 3.0]], [[1.0, 1.0, 1.0]], [[1, 0, 0, 0]])


def test_perception_batches_reach_their_subscribers_only(bus_factory):
    vehicle = bus_factory.bus(1)
    ground = bus_factory.bus(None, connect=[vehicle.endpoint])
    seen, sensors = [], []
    vehicle.subscribe_detections(seen.append, perception=True)
    vehicle.subscribe_detections(sensors.append)

    def step():
        ground.publish_detections(a_batch(7), perception=True)
        ground.publish_detections(a_batch(2))  # a vehicle's sensor
        return seen and sensors

    assert wait_until(step, 3.0, 0.02)
    assert all(b.vehicle_id == 7 for b in seen) and all(b.vehicle_id == 2 for b in sensors)


def test_a_perception_obstacle_is_seen_from_the_own_position_and_is_no_heartbeat(rig):  # noqa: F811
    # given a companion flying the trajectory whose sensor beats
    r = rig("px4", sensor_watch=True)

    def beat():
        r.comp._on_detections(DetectionBatch(0, r.comp.swarm_now(), [], np.zeros((0, 3)),
                                             np.zeros((0, 3)), np.zeros((0, 4))))  # fmt: skip

    r.fly_to(MISSION["trajectory_at_s"] + 1.0, each=beat)
    # when a ground source reports an obstacle 5 m east of the vehicle
    here = r.comp.link.state.position_m + np.array([5.0, 0.0, 0.0])
    r.comp._on_perception(
        DetectionBatch(9, r.comp.swarm_now(), [77], [here], [[1.0, 1.0, 1.0]], [[1, 0, 0, 0]])
    )
    r.fly(0.1, each=beat)
    # then it is an obstacle, though source 9 is no vehicle of the swarm
    obs = r.comp._obstacles(r.comp.tau())
    assert 77 in obs.ids.tolist()
    assert r.comp._perception_batches == 1
    # and it does not keep the sensor alive: without the own sensor's batches, the sensor is lost
    far = r.comp.link.state.position_m + np.array([5.0, 0.0, 0.0])

    def perceive():
        r.comp._on_perception(DetectionBatch(9, r.comp.swarm_now(), [77], [far],
                                             [[1.0, 1.0, 1.0]], [[1, 0, 0, 0]]))  # fmt: skip

    assert r.fly(1.0, until=lambda: r.comp._sensor_lost, each=perceive)


def test_the_swarm_clock_follows_the_vehicles_states():
    """States stamped on a clock running at half speed from 1000 s: the follower's time runs at
    half speed too, and within a millisecond of the stamps; before any state, Unix time."""
    now = [0.0]
    clock = SwarmClock(monotonic=lambda: now[0], fallback=lambda: 42.0)
    assert clock.now() == 42.0 and not clock.following
    for k in range(20):
        now[0] = 0.1 * k
        delay = 0.003 if k % 3 else 0.0  # arrivals late by up to 3 ms
        now[0] += delay
        clock.observe(VehicleState(0, k, 1000.0 + 0.5 * 0.1 * k, (0, 0, 0), (0, 0, 0)))
    now[0] = 3.0
    assert clock.now() == pytest.approx(1000.0 + 0.5 * 3.0, abs=1e-3)


def test_publish_obstacle_sends_a_moving_obstacle_on_the_swarm_clock(bus_factory):
    """The command against a swarm whose clock runs at half speed (a vehicle publishing its
    state, stamped from 5000 s): its batches move at the given velocity and carry that clock."""
    vehicle = bus_factory.bus(3)
    got: list[DetectionBatch] = []
    vehicle.subscribe_detections(got.append, perception=True)
    t0 = time.monotonic()
    stop_states = threading.Event()

    def states():
        k = 0
        while not stop_states.is_set():
            vehicle.publish_state(
                VehicleState(3, k, 5000.0 + 0.5 * (time.monotonic() - t0), (0, 0, 0), (0, 0, 0))
            )
            k += 1
            time.sleep(0.02)

    th = threading.Thread(target=states, daemon=True)
    th.start()
    args = types.SimpleNamespace(
        swarm=SWARM, connect=[vehicle.endpoint], zenoh_mode="peer", position=[1.0, 2.0, 3.0],
        velocity=[2.0, 0.0, 0.0], radius=0.5, semi_axes=None, rate=20.0, duration=2.5,
        source_id=4, obstacle_id=901,
    )  # fmt: skip
    try:
        time.sleep(0.3)  # the states flowing first
        assert publish_obstacle.run(args, log=lambda s: None) == 0
    finally:
        stop_states.set()
        th.join(2.0)
    assert len(got) > 20
    late = [b for b in got if b.t_s > 5000.0][-10:]  # stamped on the swarm clock
    assert len(late) == 10
    assert all(b.vehicle_id == 4 and b.ids.tolist() == [901] for b in late)
    np.testing.assert_allclose(late[-1].semi_axes_m[0], [0.5, 0.5, 0.5])
    # moving at 2 m/s of swarm time, the swarm clock at half speed
    dt = late[-1].t_s - late[0].t_s
    assert 0.1 < dt < 0.5
    dx = late[-1].position_enu_m[0, 0] - late[0].position_enu_m[0, 0]
    assert dx == pytest.approx(2.0 * dt, rel=1e-6)
    swarm_now = 5000.0 + 0.5 * (time.monotonic() - t0)
    assert abs(late[-1].t_s - swarm_now) < 0.2


def test_publish_obstacle_is_a_flowswarm_command(capsys):
    with pytest.raises(SystemExit) as exc:
        flowswarm_main(["publish-obstacle", "--help"])
    assert exc.value.code == 0
    assert "--position" in capsys.readouterr().out

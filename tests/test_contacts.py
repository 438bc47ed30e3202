"""sim_bridge.contacts: collisions found at the physics rate, the same monitor for the live
simulator (tests/test_sim_server.py flies it there) and for the batch runs (here).

Given/when/then on simulated time; no sockets.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.config import load_vehicle
from companion.scenario import scenario_from_dict
from sim_bridge.batch import run_batch
from sim_bridge.contacts import ContactMonitor, outside_inflated
from sim_bridge.world import ObstacleWorld, ellipsoid_surface_distance

VP = load_vehicle()


def crossing_ball(positions, speed=30.0, r_ball=0.5, dz=0.3, x0=-9.0, **extra):
    """A ball crossing the first vehicle at ``speed``, ``dz`` above its centre: in contact for
    about 46 ms around t = 0.3 s at the defaults."""
    return scenario_from_dict(
        {
            "name": "t",
            "duration_s": 0.6,
            "formation": {"slots_m": [[3.0 * k, 0, 0] for k in range(len(positions))]},
            "vehicles": {"initial_positions_m": positions},
            "trajectory": {"kind": "hover", "position_m": [0, 0, 5], "yaw_mode": "fixed"},
            "obstacles": [
                {
                    "shape": "sphere",
                    "radius_m": r_ball,
                    "position_m": [x0, 0.0, 5.0 + dz],
                    "velocity_mps": [speed, 0.0, 0.0],
                }
            ],
            "sensing": {"kalman_filter": False},
            # the paper's law: the contact times below assume how far it has given way by then
            "guidance": {"preset": "paper"},
            **extra,
        }
    )


@pytest.mark.parametrize("model", ["point_mass", "quadcopter"])
def test_a_batch_run_finds_a_contact_between_its_records(model):
    # given a ball crossing a hovering vehicle in ~46 ms, between two records 0.2 s apart
    speed, r_ball, dz, x0 = 30.0, 0.5, 0.3, -9.0
    sc = crossing_ball([[0.0, 0.0, 5.0]], speed, r_ball, dz, x0)
    # when the batch runs it (the law sees the ball: the vehicle has begun to give way)
    rec = run_batch(sc, model, record_period_s=0.2)
    # then the records never show the contact, and the collision is found all the same, once,
    # when it began (within two physics steps: 1 ms for quadcopters, the tick for point
    # masses)
    assert np.all(rec.clearance_m >= VP.radius_m)
    assert rec.collisions == 1
    t, kind, a, b, dist = rec.collision_events[0]
    assert (kind, a, b) == ("obstacle", 0, 0) and dist < VP.radius_m
    half_chord = math.sqrt((r_ball + VP.radius_m) ** 2 - dz**2)
    step = 1e-3 if model == "quadcopter" else sc.dt_s
    assert t == pytest.approx((-x0 - half_chord) / speed, abs=2 * step + 1e-9)


def test_two_vehicles_touching_is_one_event_until_they_part():
    # given two vehicles, the second flown into the first and back out
    mon = ContactMonitor(ObstacleWorld([]), VP.radius_m, 2.0 * VP.arm_length_m)
    sep = 2.0 * VP.arm_length_m
    for k, x in enumerate([3.0, sep + 0.01, sep - 0.01, sep - 0.05, sep + 0.01, sep - 0.02]):
        mon.check(0.1 * k, np.array([[0.0, 0.0, 5.0], [x, 0.0, 5.0]]))
    # then two contacts began: at t = 0.2 and at t = 0.5
    assert [(round(t, 3), kind, a, b) for t, kind, a, b, _ in mon.collisions] == [
        (0.2, "vehicle", 0, 1),
        (0.5, "vehicle", 0, 1),
    ]


def test_the_precheck_only_skips_pairs_that_cannot_touch():
    # given a vehicle 2 m from a 1 m sphere, closing at 10 m/s
    world = ObstacleWorld(
        scenario_from_dict(
            {
                "name": "t",
                "formation": {"slots_m": [[0, 0, 0]]},
                "vehicles": {"initial_positions_m": [[0, 0, 0]]},
                "trajectory": {"kind": "line", "start_m": [0, 0, 5], "velocity_mps": [0, 0, 0]},
                "obstacles": [{"shape": "sphere", "radius_m": 1.0, "position_m": [3.0, 0, 5]}],
            }
        ).obstacles
    )
    mon = ContactMonitor(world, VP.radius_m, 2.0 * VP.arm_length_m)
    pos, vel = np.array([[0.0, 0.0, 5.0]]), np.array([[10.0, 0.0, 0.0]])
    gap = 3.0 - 1.0 - VP.radius_m
    # then it is a candidate over a horizon in which it can close the gap, not over a shorter
    assert mon.candidates(0.0, pos, vel, gap / 10.0 + 0.01, 0.0)[0] == [(0, 0)]
    assert mon.candidates(0.0, pos, vel, gap / 10.0 - 0.01, 0.0)[0] == []


def test_outside_the_grown_ellipsoid_is_farther_than_the_margin():
    rng = np.random.default_rng(3)
    for _ in range(300):
        axes = rng.uniform(0.2, 4.0, 3)
        margin = float(rng.uniform(0.05, 1.0))
        p = rng.uniform(-6.0, 6.0, 3)
        if outside_inflated(p, axes, margin):
            d = ellipsoid_surface_distance(p[None, :], axes[None, :])[0]
            assert d >= margin - 1e-9

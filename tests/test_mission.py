"""Mission timeline, form-up reference and id-based membership (companion.mission)."""

from __future__ import annotations

import numpy as np
import pytest

from companion.config import ConfigError
from companion.guidance.reference import trajectory_from_dict
from companion.mission import Membership, MissionTimeline, formation_reference
from companion.scenario import load_formation, load_scenario


def test_phases_follow_mission_time():
    tl = MissionTimeline(2.0, 8.0, 30.0, 70.0)
    assert [tl.phase(t).value for t in (-1, 2, 7.9, 8, 29.9, 30, 69.9, 70, 500)] == [
        "wait",
        "takeoff",
        "takeoff",
        "form_up",
        "form_up",
        "trajectory",
        "trajectory",
        "land",
        "land",
    ]
    assert tl.obstacle_time(30.0) == 0.0 and tl.obstacle_time(45.5) == 15.5


def test_timeline_from_scenario_and_errors():
    sc = load_scenario("paper_delta_obstacles")
    tl = MissionTimeline.from_dict(sc.raw["mission"], sc.duration_s)
    assert tl.trajectory_at_s == 30.0 and tl.land_at_s == 30.0 + sc.duration_s
    with pytest.raises(ConfigError, match="unknown"):
        MissionTimeline.from_dict({"take_off": 1}, 10.0)
    with pytest.raises(ConfigError, match="order"):
        MissionTimeline.from_dict({"takeoff_at_s": 10.0, "offboard_at_s": 5.0}, 10.0)


def test_form_up_holds_the_trajectory_start_then_follows_it():
    traj = trajectory_from_dict(
        {"kind": "line", "start_m": [14, 3, 20], "velocity_mps": [0, 1.5, 0]}
    )
    tl = MissionTimeline(2.0, 8.0, 30.0, 70.0)
    hold = formation_reference(traj, tl, 12.0)
    np.testing.assert_allclose(hold.position, [14, 3, 20])
    np.testing.assert_allclose(hold.velocity, 0.0)
    assert float(hold.yaw) == pytest.approx(np.pi / 2)  # already heading north
    fly = formation_reference(traj, tl, 40.0)
    np.testing.assert_allclose(fly.position, [14, 18, 20])
    np.testing.assert_allclose(fly.velocity, [0, 1.5, 0])


def test_membership_is_decided_by_ids_alone():
    slots = load_formation("delta8")
    a, b = Membership(slots), Membership(slots)
    full = a.formation_for(range(8))
    assert full.edges.shape == (18, 2)
    np.testing.assert_allclose(full.slots_local_m, slots)
    # two companions that see vehicle 3 leave compute the same formation, whatever the order
    f1 = a.formation_for([0, 1, 2, 4, 5, 6, 7])
    f2 = b.formation_for([7, 6, 5, 4, 2, 1, 0])
    np.testing.assert_array_equal(f1.edges, f2.edges)
    np.testing.assert_allclose(f1.slots_local_m, slots[[0, 1, 2, 4, 5, 6, 7]])
    assert f1.edges.shape == (3 * 7 - 6, 2)
    assert a.law_state is None  # reset with the member set
    # the returning vehicle takes its slot back: the same formation as before
    again = a.formation_for(range(8))
    np.testing.assert_array_equal(again.edges, full.edges)
    assert a.changes == 3
    with pytest.raises(ValueError):
        a.formation_for([0, 8])


def test_every_subset_of_the_delta_gives_a_formation_that_flies():
    """Peers join one by one and leave in any order: every member subset of delta8 (collinear
    ones included, e.g. three vehicles of one row) has a formation, and Algorithm 1 gives finite
    forces that hold its distances (a companion once crashed on a collinear subset)."""
    import itertools

    from companion.guidance.flow import ObstacleSet
    from companion.guidance.law import LawGains, formation_command
    from companion.guidance.vrb import formation_rms_error

    slots = load_formation("delta8")
    traj = trajectory_from_dict({"kind": "hover", "position_m": [0.0, 0.0, 10.0]})
    ref = traj(0.0)
    m = Membership(slots)
    collinear = 0
    rng = np.random.default_rng(0)
    for k in range(2, 9):
        for members in itertools.combinations(range(8), k):
            f = m.formation_for(members)
            s = f.slots_local_m
            if np.linalg.matrix_rank(s - s[0], tol=1e-6) <= 1:
                collinear += 1
                assert f.edges.shape[0] == k * (k - 1) // 2  # every pair
            r = ref.position + s + rng.normal(scale=0.2, size=s.shape)
            out = formation_command(
                ref, r, np.zeros_like(r), np.ones(k), f, ObstacleSet.empty(), LawGains()
            )
            assert np.all(np.isfinite(out.f_cmd))
            # the constraint force reduces the distance errors (points along -grad of sum c^2)
            step = r + 1e-3 * out.f_c
            assert formation_rms_error(step, f.edges, f.lengths) <= formation_rms_error(
                r, f.edges, f.lengths
            ) + 1e-9
    assert collinear > 0  # the delta has collinear rows: the case is exercised

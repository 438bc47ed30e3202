"""Mission timeline, form-up reference and id-based membership (companion.mission)."""

from __future__ import annotations

import numpy as np
import pytest

from companion import wire
from companion.config import ConfigError
from companion.guidance.law import Formation
from companion.guidance.reference import trajectory_from_dict
from companion.guidance.slots import assign_slots_world
from companion.mission import (
    Membership,
    MissionTimeline,
    formation_reference,
    refill_allocation,
    takeoff_allocation,
)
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


def _formup():
    sc = load_scenario("delta_formup")
    ref0 = trajectory_from_dict(sc.trajectory)(0.0)
    ground = {k: p * [1.0, 1.0, 0.0] for k, p in enumerate(sc.initial_positions_m)}
    return sc, ref0, ground


def test_takeoff_allocation_is_the_batch_allocation_of_the_lifted_points():
    # given the delta's scrambled take-off points (on the ground) and a 2.5 m take-off
    sc, ref0, ground = _formup()
    slot_of = takeoff_allocation(ground, sc.slots_local_m, ref0, 2.5)
    # then it is what a batch run starting there allocates, not the identity
    lifted = np.array([ground[k] for k in range(8)]) + [0.0, 0.0, 2.5]
    batch = Formation.allocate(sc.slots_local_m, lifted, ref0).slots_local_m
    np.testing.assert_array_equal(sc.slots_local_m[list(slot_of)], batch)
    assert sorted(slot_of) == list(range(8)) and slot_of != tuple(range(8))
    # and the same bytes in any order give the same answer (every companion's table)
    shuffled = dict(reversed(list(ground.items())))
    assert takeoff_allocation(shuffled, sc.slots_local_m, ref0, 2.5) == slot_of


def test_the_vehicles_heard_fill_the_first_slots_the_others_get_those_left_over():
    sc, ref0, ground = _formup()
    heard = {k: p for k, p in ground.items() if k not in (2, 5)}
    slot_of = takeoff_allocation(heard, sc.slots_local_m, ref0, 2.5)
    # the six heard take the six first slots (the priority order: the leader first), as the
    # optimal assignment of their lifted points to those slots
    lifted = np.array([heard[k] for k in sorted(heard)]) + [0.0, 0.0, 2.5]
    want = assign_slots_world(lifted, sc.slots_local_m[:6], ref0.position, ref0.rotation)
    assert [slot_of[k] for k in sorted(heard)] == want.tolist()
    assert [slot_of[2], slot_of[5]] == [6, 7]
    # another priority order: the six heard fill its first six
    order = (7, 6, 5, 4, 3, 2, 1, 0)
    other = takeoff_allocation(heard, sc.slots_local_m, ref0, 2.5, order)
    assert {other[k] for k in heard} == set(order[:6])
    assert takeoff_allocation({}, sc.slots_local_m, ref0, 2.5) == tuple(range(8))
    with pytest.raises(ValueError):
        takeoff_allocation({8: np.zeros(3)}, sc.slots_local_m, ref0, 2.5)


DELTA_ORDER = tuple(range(8))


def test_with_everybody_back_the_refill_is_the_form_up_allocation():
    slots = load_formation("delta8")
    formup = (3, 0, 7, 1, 6, 2, 5, 4)
    assert refill_allocation(formup, tuple(range(8)), frozenset(), slots, DELTA_ORDER) == formup


def test_a_vehicle_that_landed_is_replaced_one_last_heard_in_the_air_is_not():
    slots = load_formation("delta8")
    formup = tuple(range(8))
    others = (1, 2, 3, 4, 5, 6, 7)
    # given the leader (slot 0) landed: somebody flies to the leader's slot
    landed = refill_allocation(formup, others, frozenset(), slots, DELTA_ORDER)
    assert sorted(landed[v] for v in others) == list(range(7))  # the first seven slots
    assert landed[0] == 7  # (the absent one holds what is left)
    # ... by a chain of neighbours along an edge, each one slot up (2.7 m), not the wing tip
    # flying 8.1 m across the formation (the least total squared distance)
    moves = [np.linalg.norm(slots[landed[v]] - slots[v]) for v in others if landed[v] != v]
    assert len(moves) == 3 and max(moves) < 2.8, moves
    # given it was last heard in the air (its companion went silent; the vehicle may still
    # hover there): its slot is kept, nobody moves
    kept = refill_allocation(formup, others, frozenset({0}), slots, DELTA_ORDER)
    assert kept == formup


def test_every_companion_refills_alike_whatever_order_it_saw_the_members_in():
    slots = load_formation("delta8")
    formup = (5, 2, 0, 7, 1, 4, 6, 3)
    rng = np.random.default_rng(3)
    for _ in range(50):
        n = int(rng.integers(1, 8))
        members = tuple(int(v) for v in rng.permutation(8)[:n])
        rest = [v for v in range(8) if v not in members]
        kept = frozenset(v for v in rest if rng.random() < 0.5)
        a = refill_allocation(formup, members, kept, slots, DELTA_ORDER)
        b = refill_allocation(formup, tuple(reversed(members)), kept, slots, DELTA_ORDER)
        assert a == b and sorted(a) == list(range(8))
        assert all(a[v] == formup[v] for v in kept)
        # the members fill the first slots of the priority order that are not kept
        held = {formup[v] for v in kept}
        want = [s for s in DELTA_ORDER if s not in held][: len(members)]
        assert sorted(a[v] for v in members) == sorted(want)
    with pytest.raises(ValueError):
        refill_allocation(formup, (0, 1), frozenset({1}), slots, DELTA_ORDER)


def test_membership_refills_and_gives_the_form_up_slots_back():
    slots = load_formation("delta8")
    m = Membership(slots, priority=DELTA_ORDER)
    m.assign((1, 0, 2, 3, 4, 5, 6, 7))
    full = m.formation_for(range(8))
    # vehicle 1 (slot 0, the leader) landed: the seven re-allocated over the first seven slots
    assert m.refill((0, 2, 3, 4, 5, 6, 7), frozenset())
    seven = m.formation_for((0, 2, 3, 4, 5, 6, 7))
    np.testing.assert_allclose(np.sort(seven.slots_local_m, axis=0),
                               np.sort(slots[:7], axis=0))  # fmt: skip
    assert m.law_state is None and not m.refill((0, 2, 3, 4, 5, 6, 7), frozenset())
    # back: the form-up slots, the same formation as before
    assert m.refill(tuple(range(8)), frozenset())
    assert m.slot_of == m.formup == (1, 0, 2, 3, 4, 5, 6, 7)
    np.testing.assert_array_equal(m.formation_for(range(8)).edges, full.edges)


def test_membership_flies_the_assigned_slots_and_restarts_the_law_state():
    slots = load_formation("delta8")
    m = Membership(slots)
    m.formation_for(range(8))
    m.law_state = "state"
    m.assign((7, 6, 5, 4, 3, 2, 1, 0))
    np.testing.assert_array_equal(m.formation_for([0, 1]).slots_local_m, slots[[7, 6]])
    assert m.law_state is None and m.slot_of[0] == 7
    with pytest.raises(ValueError):
        m.assign((0, 0, 1, 2, 3, 4, 5, 6))


def test_the_takeoff_point_and_the_allocation_outlive_a_restart_of_the_same_mission(tmp_path):
    from companion.takeoff_slots import TakeoffSlots

    sc, ref0, ground = _formup()
    path = tmp_path / "vehicle_3.slots.json"
    # given a companion that latched its point and allocated from all eight
    first = TakeoffSlots(3, path, mission=1000.0)
    assert first.point is None and first.slot_of is None
    first.latch(ground[3] + 1e-9, 1001.5)
    peers = {k: wire.TakeoffPoint(k, 1001.0, tuple(p)) for k, p in ground.items() if k != 3}
    slot_of = first.allocate(peers, sc.slots_local_m, ref0, 2.5)
    # then a restarted process of the same mission has both, bit for bit; another mission none
    again = TakeoffSlots(3, path, mission=1000.0)
    assert again.point == first.point and again.slot_of == slot_of
    assert TakeoffSlots(3, path, mission=2000.0).slot_of is None
    path.write_text("{not json")
    assert TakeoffSlots(3, path, mission=1000.0).point is None

"""The live flight's batch twin (flowswarm_lab.launcher.batch_twin): the batch run of the same
scenario file, started formed, each live vehicle compared with its slot. Fed here with a batch
run standing in for the live flight, so the answer is known: no difference."""

from __future__ import annotations

import numpy as np

from companion.scenario import load_scenario, scenario_from_dict
from flowswarm_lab.launcher import batch_twin
from flowswarm_lab.metrics import vehicle_margins
from sim_bridge.batch import run_batch


def test_a_flight_that_is_its_batch_run_differs_by_nothing_whatever_the_slots():
    sc = load_scenario("paper_delta_obstacles")
    sc = scenario_from_dict(dict(sc.raw, duration_s=18.0), path=sc.path)
    rec = run_batch(sc, "quadcopter")
    # given the "live" vehicles flying the batch run's slots in another order: vehicle k in
    # slot slot_of[k]
    slot_of = (3, 0, 7, 1, 6, 2, 5, 4)
    live_pos = rec.position_m[:, list(slot_of)]
    live_clear = rec.clearance_m[:, list(slot_of)]
    twin = batch_twin(sc, live_clear, live_pos, slot_of, None)
    # then every vehicle matches its slot exactly, and each obstacle's clearance too
    assert twin["clearance_max_diff_m"] == 0.0 and twin["separation_max_diff_m"] == 0.0, twin
    assert twin["obstacle_clearance_max_diff_m"] == 0.0
    assert twin["setpoint_mode"] == sc.setpoints.mode
    clear, _ = vehicle_margins(rec.clearance_m, rec.position_m)
    assert twin["clearance_live_m"] == [round(float(c), 3) for c in clear[list(slot_of)]]
    # and taken for vehicle k in slot k, it sees the differences the mix-up makes
    wrong = batch_twin(sc, live_clear, live_pos, tuple(range(8)), None)
    assert wrong["clearance_max_diff_m"] > 0.3, wrong


def test_vehicle_margins_of_one_vehicle_and_of_no_obstacle_are_infinite():
    pos = np.zeros((4, 1, 3))
    clear, sep = vehicle_margins(np.zeros((4, 1, 0)), pos)
    assert np.isinf(clear).all() and np.isinf(sep).all()


def test_one_vehicle_has_no_separation_to_compare():
    sc = load_scenario("single_figure_eight")
    sc = scenario_from_dict(dict(sc.raw, duration_s=5.0), path=sc.path)
    rec = run_batch(sc, "quadcopter")
    twin = batch_twin(sc, rec.clearance_m, rec.position_m, (0,), None)
    assert twin["separation_max_diff_m"] is None and twin["separation_live_m"] == [None]
    assert twin["clearance_max_diff_m"] == 0.0

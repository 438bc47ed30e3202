"""Algorithm 1 as a whole (companion.guidance.law) and its soft-edge VRB solve.

The flights here are point-mass batch runs of the scenario files (sim_bridge.batch), ideal
sensing unless said otherwise; each takes a few seconds.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.guidance.flow import ObstacleSet
from companion.guidance.law import Formation, LawGains, LawState, formation_command
from companion.guidance.reference import trajectory_from_dict
from companion.guidance.vrb import constraint_forces, edge_lengths, rigid_edges_for_slots
from companion.scenario import load_formation, load_scenario
from sim_bridge.batch import run_point_mass


def _ideal(sc, **guidance):
    return dataclasses.replace(
        sc,
        sensing=dataclasses.replace(sc.sensing, kalman_filter=False),
        guidance=dataclasses.replace(sc.guidance, **guidance),
    )


# --- soft edges in the VRB solve -------------------------------------------------------------


@pytest.fixture(scope="module")
def delta_case():
    rng = np.random.default_rng(4)
    slots = load_formation("delta8") + rng.normal(scale=0.05, size=(8, 3))  # not exactly flat
    edges = np.asarray(rigid_edges_for_slots(slots), dtype=np.intp)
    lengths = edge_lengths(slots, edges)
    r = slots + rng.normal(scale=0.3, size=slots.shape)
    v = rng.normal(scale=0.5, size=slots.shape)
    f = rng.normal(size=slots.shape)
    return r, v, np.full(8, 1.023), edges, lengths, f


def test_unit_edge_weights_change_nothing(delta_case):
    r, v, m, e, ln, f = delta_case
    base = constraint_forces(r, v, m, e, ln, f, 1.0, 1.0, damping=1e-3)
    ones = constraint_forces(
        r, v, m, e, ln, f, 1.0, 1.0, damping=1e-3, edge_weights=np.ones(len(e))
    )
    np.testing.assert_allclose(ones, base, rtol=0, atol=1e-12)


@pytest.mark.parametrize("method", ["dense", "sparse"])
def test_zero_weight_releases_an_edge(delta_case, method):
    r, v, m, e, ln, f = delta_case
    w = np.ones(len(e))
    w[[0, 5]] = 0.0
    soft = constraint_forces(
        r, v, m, e, ln, f, 1.0, 1.0, damping=1e-3, method=method, edge_weights=w
    )
    keep = w > 0
    dropped = constraint_forces(r, v, m, e[keep], ln[keep], f, 1.0, 1.0, damping=1e-3)
    # Released edges carry a multiplier ~ b / (1e9 mean diag): their force is ~1e-9 relative.
    np.testing.assert_allclose(soft, dropped, atol=1e-6 * np.abs(dropped).max())
    # Still internal forces: no net force, no net torque.
    np.testing.assert_allclose(soft.sum(axis=0), 0.0, atol=1e-9)
    np.testing.assert_allclose(np.cross(r, soft).sum(axis=0), 0.0, atol=1e-9)


def test_edge_weights_are_continuous(delta_case):
    r, v, m, e, ln, f = delta_case
    w = np.ones(len(e))
    prev = None
    for wk in np.linspace(1.0, 0.0, 101):
        w[3] = wk
        fc = constraint_forces(r, v, m, e, ln, f, 1.0, 1.0, damping=1e-3, edge_weights=w)
        if prev is not None:
            assert np.abs(fc - prev).max() < 0.2 * np.abs(fc).max() + 1e-9
        prev = fc
    with pytest.raises(ValueError):
        constraint_forces(r, v, m, e, ln, f, 1.0, 1.0, edge_weights=np.full(len(e), 1.5))


# --- one tick --------------------------------------------------------------------------------


def test_tick_terms_add_up_and_respect_algorithm_1():
    slots = load_formation("delta8")
    traj = trajectory_from_dict(
        {"kind": "line", "start_m": [0, 0, 20], "velocity_mps": [0, 1.5, 0]}
    )
    ref = traj(0.0)
    formation = Formation.from_slots(slots)
    rng = np.random.default_rng(2)
    r = ref.position + slots @ ref.rotation.T + rng.normal(scale=0.2, size=(8, 3))
    v = np.tile([0.0, 1.5, 0.0], (8, 1)) + rng.normal(scale=0.1, size=(8, 3))
    m = np.full(8, 1.023)
    obstacles = ObstacleSet.spheres([[0.5, 7.0, 20.0]], [[0.0, -0.75, 0.0]], 1.0)
    for blending in ("paper", "blend"):
        gains = LawGains(blending=blending)
        out = formation_command(ref, r, v, m, formation, obstacles, gains, 9.81)
        np.testing.assert_allclose(out.f_cmd, out.f_h + out.f_s + out.f_g + out.f_c, atol=1e-12)
        np.testing.assert_allclose(out.f_g, np.outer(m, [0, 0, 9.81]), atol=1e-12)
        np.testing.assert_allclose(out.f_h, 0.3 * (out.flow.velocity - v), atol=1e-12)
        np.testing.assert_allclose(out.f_c.sum(axis=0), 0.0, atol=1e-9)
        np.testing.assert_allclose(out.r_d, ref.position + slots @ ref.rotation.T, atol=1e-12)
        assert out.flow.active[:, 0].any()  # the leader sees the obstacle closing
    # The paper's sum: f_s is the plain PD on the slot whatever the flow does.
    out = formation_command(ref, r, v, m, formation, obstacles, LawGains(blending="paper"))
    pd = m[:, None] * (out.a_d + 0.5 * (out.r_d - r) + 1.2 * (out.v_d - v))
    np.testing.assert_allclose(out.f_s, pd, atol=1e-12)


def test_state_carries_the_constraint_integral():
    slots = load_formation("cube8")
    traj = trajectory_from_dict({"kind": "hover", "position_m": [0, 0, 20]})
    ref = traj(0.0)
    formation = Formation.from_slots(slots)
    r = ref.position + slots * 1.1
    v = np.zeros((8, 3))
    gains = LawGains(gamma=0.5)
    out1 = formation_command(ref, r, v, np.ones(8), formation, ObstacleSet.empty(), gains, dt_s=0.1)
    np.testing.assert_allclose(out1.state.integral, out1.c * 0.1, atol=1e-15)
    out2 = formation_command(
        ref, r, v, np.ones(8), formation, ObstacleSet.empty(), gains, state=out1.state, dt_s=0.1
    )
    np.testing.assert_allclose(out2.state.integral, 2 * out1.c * 0.1, atol=1e-15)
    assert not np.allclose(out2.f_c, out1.f_c)  # the gamma term acts
    assert LawState.initial(formation).integral.shape == (formation.edges.shape[0],)


# --- flights ---------------------------------------------------------------------------------


def test_paper_literal_sum_flies_the_delta_through_table_3_obstacles():
    """Algorithm 1 summed literally, Table 3 gains: the rigid formation barely deflects and
    vehicles enter both obstacles. This is the behaviour the blended law exists to fix."""
    sc = _ideal(load_scenario("paper_delta_obstacles"), blending="paper")
    rec = run_point_mass(sc)
    assert rec.collisions > 0
    assert np.all(rec.min_clearance_m < 0.0)  # inside the R_d surface of both


def test_blended_law_clears_table_3_obstacles_and_reforms():
    sc = _ideal(load_scenario("paper_delta_obstacles"))
    sc = dataclasses.replace(sc, duration_s=45.0)
    assert sc.guidance.blending == "blend" and sc.guidance.k_h == 0.3  # Table 3's gain
    rec = run_point_mass(sc)
    assert rec.collisions == 0
    # measured 0.64 / 0.71 m to the R_d surfaces; vehicle radius 0.22 m
    assert np.all(rec.min_clearance_m > 0.4)
    assert rec.separation_m.min() > 2 * rec.vehicle_radius_m + 0.2  # measured 0.87 m
    during = (rec.t_s > 5) & (rec.t_s < 20)
    assert rec.formation_rms_m[during].max() > 0.5  # the formation does give way ...
    after = rec.t_s > 40
    assert rec.formation_rms_m[after].max() < 0.01  # ... and re-forms (measured ~1e-4 m)


def test_table_3_with_noisy_sensing_and_kalman_filter():
    sc = load_scenario("paper_delta_obstacles")
    assert sc.sensing.kalman_filter and sc.sensing.noise_std_m == 0.05
    rec = run_point_mass(sc, seed=1)
    assert rec.collisions == 0
    assert np.all(rec.min_clearance_m > 0.3)


def test_delta_forms_up_from_random_starts_and_reorients():
    sc = load_scenario("delta_formup")
    rec = run_point_mass(sc)
    assert rec.collisions == 0
    assert rec.formation_rms_m[0] > 1.0  # random start
    t20 = np.searchsorted(rec.t_s, 20.0)
    assert rec.formation_rms_m[t20] < 1e-3  # formed within 20 s (measured ~1e-6 m)
    # re-orientation (yaw 0 -> 90 deg between 20 and 35 s) keeps the distances
    turning = (rec.t_s > 20) & (rec.t_s < 35)
    assert rec.formation_rms_m[turning].max() < 0.05
    # and every vehicle ends on its slot
    np.testing.assert_allclose(rec.position_m[-1], rec.reference_m[-1], atol=0.05)

"""The Monte-Carlo avoidance campaign (flowswarm_lab.campaign): encounter generator, metrics, the
vectorised tracker against ObstacleTracker, and a small campaign of every law."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.config import CONFIG_DIR, ConfigError, load_yaml
from companion.guidance.avoidance import AVOIDANCE_LAWS
from companion.guidance.tracking import ObstacleTracker, TrackerConfig
from flowswarm_lab.batch_flight import (
    Batch,
    VectorTracker,
    batch_clearance,
    fly_batch,
    joint_success,
    law_gains,
)
from flowswarm_lab.campaign import LAW_NAMES, METRICS, markdown_report, run_campaign
from flowswarm_lab.encounter_metrics import (
    edge_error_fraction_series,
    formation_rms_series,
    min_separation,
    path_length_ratio,
    reform_time,
    rms_after,
    rms_jerk,
)
from flowswarm_lab.encounters import (
    Setup,
    campaign_encounters,
    closest_approach,
    encounter_end_time,
    encounter_seed,
    generate_encounter,
    load_campaign,
    named_encounter,
)
from sim_bridge.world import ellipsoid_surface_distance, in_sensing_region

CONFIG = CONFIG_DIR / "campaign.yaml"


@pytest.fixture(scope="module")
def cfg():
    return load_campaign(CONFIG)


@pytest.fixture(scope="module")
def setup(cfg):
    return Setup.from_config(cfg)


# --- encounter generator -----------------------------------------------------------------------


def test_obstacles_pass_within_the_miss_distance_at_the_encounter_time(cfg, setup):
    u = np.array([cfg.speed_mps, 0.0, 0.0])
    kinds = set()
    for r in range(150):
        enc = generate_encounter(cfg, setup, r, encounter_seed(cfg.seed, r))
        kinds.add(enc.kind)
        starts = enc.slots_m + [0.0, 0.0, cfg.altitude_m]
        assert cfg.obstacle_count[0] <= len(enc.obstacles) <= cfg.obstacle_count[1]
        for ob in enc.obstacles:
            # Flying straight, target and obstacle are closest at t_e, at the miss distance.
            t, d = closest_approach(ob.position_m, ob.velocity_mps, starts[ob.target], u)
            assert t == pytest.approx(ob.encounter_time_s, abs=1e-9)
            assert d == pytest.approx(ob.miss_distance_m, abs=1e-9)
            at_te = ob.position_m + ob.velocity_mps * ob.encounter_time_s
            target = starts[ob.target] + u * ob.encounter_time_s
            assert np.linalg.norm(at_te - target) == pytest.approx(ob.miss_distance_m, abs=1e-9)
            lo, hi = cfg.encounter_time_s
            assert lo <= ob.encounter_time_s <= hi
            assert cfg.miss_distance_m[0] <= ob.miss_distance_m <= cfg.miss_distance_m[1]
            assert np.linalg.norm(ob.velocity_mps) <= cfg.obstacle_speed_mps[1] + 1e-12
            b = ob.bounding_radius_m
            assert cfg.radius_m[0] <= b <= cfg.radius_m[1]
            # Unseen at the start: outside every vehicle's sensing cylinder, with the margin.
            seen = in_sensing_region(
                starts,
                ob.position_m[None],
                np.array([b + cfg.start_margin_m]),
                setup.sensing_radius_m,
                setup.sensing_half_height_m,
            )
            assert not seen.any()
            np.testing.assert_allclose(ob.rotation @ ob.rotation.T, np.eye(3), atol=1e-12)
    assert kinds == {"single", "formation"}


def test_encounters_are_seeded_and_prefix_stable(cfg, setup):
    a = campaign_encounters(cfg, setup, 6, 11)
    b = campaign_encounters(cfg, setup, 9, 11)
    c = campaign_encounters(cfg, setup, 6, 12)
    n_named = len(cfg.named_cases)
    for x, y in zip(a, b, strict=False):
        assert x.seed == y.seed and x.to_dict() == y.to_dict()
    assert [e.seed for e in a[n_named:]] == [encounter_seed(11, r) for r in range(6)]
    assert a[n_named].to_dict() != c[n_named].to_dict()


def test_named_cases(cfg, setup):
    encs = {e.name: e for e in campaign_encounters(cfg, setup, 0, cfg.seed)}
    assert {"head_on_symmetric", "fast_crossing", "stationary_on_path"} <= set(encs)
    head_on = encs["head_on_symmetric"].obstacles[0]
    # Dead ahead on the vehicle's line, coming straight at it: exactly symmetric, no noise.
    assert head_on.position_m[1] == pytest.approx(0.0, abs=1e-12)
    assert head_on.position_m[2] == pytest.approx(cfg.altitude_m, abs=1e-12)
    assert head_on.position_m[0] > 0 and head_on.velocity_mps[0] < 0
    np.testing.assert_allclose(head_on.velocity_mps[1:], 0.0, atol=1e-12)
    assert encs["head_on_symmetric"].noise_std_m == 0.0
    cross = encs["fast_crossing"].obstacles[0]
    assert np.linalg.norm(cross.velocity_mps) == pytest.approx(3.0)
    assert abs(cross.velocity_mps @ [1.0, 0.0, 0.0]) < 1e-12  # perpendicular to the path
    assert np.linalg.norm(encs["stationary_on_path"].obstacles[0].velocity_mps) == 0.0
    # Encounter end of the head-on case: closing at 3 m/s, it leaves rho = R + eps + margin
    # behind rho / 3 s after the encounter time.
    rho = 1.0 + setup.gains.buffer_m + cfg.encounter_end_margin_m
    t_end = encounter_end_time(encs["head_on_symmetric"], cfg, setup.gains.buffer_m)
    assert t_end == pytest.approx(10.0 + rho / 3.0, abs=1e-9)


# --- metrics against closed forms --------------------------------------------------------------


def test_path_length_ratio():
    t = np.linspace(0.0, 10.0, 101)
    straight = np.stack([1.5 * t, 0 * t, 20 + 0 * t], axis=1)[:, None, :]
    assert path_length_ratio(straight, straight) == pytest.approx(1.0, abs=1e-12)
    # A 3-4-5 detour: 3 m up then 4 m across, against the 5 m hypotenuse.
    ref = np.array([[0.0, 0, 0], [5.0, 0, 0]])[:, None, :]
    detour = np.array([[0.0, 0, 0], [0.0, 3, 0], [4.0, 3, 0]])[:, None, :]
    assert path_length_ratio(detour, ref) == pytest.approx(7.0 / 5.0, abs=1e-12)


def test_rms_jerk():
    dt = 0.02
    t = np.arange(200) * dt
    const = np.broadcast_to([0.3, -1.0, 2.0], (200, 2, 3))
    assert rms_jerk(const, dt) == pytest.approx(0.0, abs=1e-12)
    jerk = np.array([0.5, -1.2, 0.4])
    lin = t[:, None, None] * jerk + np.zeros((1, 2, 3))  # a = j t
    assert rms_jerk(lin, dt) == pytest.approx(np.linalg.norm(jerk), rel=1e-9)


def test_formation_metrics(setup):
    slots = setup.formation_slots_m + [0.0, 0.0, 20.0]
    e, ln = setup.formation_edges, setup.formation_lengths
    formed = np.broadcast_to(slots, (50, 8, 3))
    np.testing.assert_allclose(formation_rms_series(formed, e, ln), 0.0, atol=1e-12)
    # Scaled by (1 + s) about the centroid: every error is s L_k, RMS s sqrt(mean L^2).
    s = 0.1
    c = slots.mean(axis=0)
    scaled = np.broadcast_to(c + (1 + s) * (slots - c), (5, 8, 3))
    expect = s * np.sqrt(np.mean(ln**2))
    np.testing.assert_allclose(formation_rms_series(scaled, e, ln), expect, rtol=1e-12)
    d = np.linalg.norm(slots[:, None] - slots[None], axis=-1)
    assert min_separation(formed) == pytest.approx(d[np.triu_indices(8, 1)].min(), abs=1e-12)
    assert min_separation(formed[:, :1]) == float("inf")


def test_reform_time_and_rms_after():
    t = np.arange(0.0, 25.0, 0.02)
    series = np.where(t < 14.0, 0.5, 0.05)
    assert reform_time(t, series, 10.0, 0.15) == pytest.approx(4.0, abs=1e-9)
    assert reform_time(t, np.full_like(t, 0.1), 10.0, 0.15) == 0.0
    assert np.isnan(reform_time(t, np.full_like(t, 0.2), 10.0, 0.15))
    assert rms_after(t, np.full_like(t, 0.3), 12.0) == pytest.approx(0.3, abs=1e-12)
    # RMS of 0.4 for 4 s then 0.3 for 10 s (from t = 10; 0.02 s samples).
    two = np.where(t < 14.0, 0.4, 0.3)
    expect = np.sqrt((200 * 0.16 + 550 * 0.09) / 750)
    assert rms_after(t, two, 10.0) == pytest.approx(expect, rel=1e-9)


def test_batch_clearance_is_the_exact_minimum(cfg, setup):
    """Vehicles flying their straight references (no avoidance): the pruned clearance equals
    the brute-force exact surface distance at every sample."""
    encs = campaign_encounters(cfg, setup, 20, 3)
    batch = Batch(encs, cfg)
    t = np.arange(0.0, cfg.duration_s, 0.05)
    pos = (
        batch.formation.slots_local_m[None]
        + np.stack([cfg.speed_mps * t, 0 * t, 0 * t + cfg.altitude_m], axis=1)[:, None, :]
    )
    got_min, got_t, got_hit = batch_clearance(batch, pos, t)
    pv, po = batch.pair_v, batch.pair_o
    d = pos[:, pv] - (batch.obs_p0[po] + batch.obs_v[po] * t[:, None, None])
    body = np.einsum("pji,tpj->tpi", batch.obs_rot[po], d)
    exact = ellipsoid_surface_distance(body, batch.obs_axes[po][None])  # (T, P)
    assert (~batch.obs_sphere).any() and np.isfinite(got_hit).any()
    for k in range(len(encs)):
        c = exact[:, batch.veh_enc[pv] == k].min(axis=1)
        assert got_min[k] == pytest.approx(c.min(), abs=1e-9)
        assert got_t[k] == t[np.argmin(c)]
        hit = t[np.flatnonzero(c < 0)[0]] if (c < 0).any() else np.nan
        np.testing.assert_equal(got_hit[k], hit)


# --- tracker --------------------------------------------------------------------------------


def test_vector_tracker_matches_obstacle_tracker():
    """Same detections (ids given, irregular times, a gap beyond the coast timeout that
    re-opens a track, per-obstacle noise levels): the same estimates at every query time."""
    rng = np.random.default_rng(5)
    sigma = np.array([0.05, 0.1, 0.001])
    vec = VectorTracker(sigma)
    ref = [ObstacleTracker(TrackerConfig(measurement_std_m=float(s))) for s in sigma]
    p0 = rng.uniform(-10, 10, (3, 3))
    v = rng.uniform(-2, 2, (3, 3))
    t = 0.0
    checked = 0
    for k in range(300):
        t += float(rng.choice([0.05, 0.06, 0.04]))
        idx = np.flatnonzero(rng.random(3) < 0.8)
        if 100 <= k < 130:
            idx = idx[idx != 2]  # obstacle 2 unseen for ~1.5 s: its track times out, re-opens
        z = p0[idx] + v[idx] * t + rng.normal(size=(idx.size, 3)) * sigma[idx, None]
        vec.update(t, idx, z)
        for j, i in enumerate(idx):
            ref[i].update(t, z[j : j + 1], ids=[i])
        tq = t + 0.02
        ids, pos, vel = vec.estimates(tq)
        sets = [tr.tracks_at(tq) for tr in ref]
        r_ids = np.concatenate([s.ids for s in sets])
        order = np.argsort(r_ids)
        np.testing.assert_array_equal(ids, r_ids[order])
        np.testing.assert_allclose(
            pos, np.concatenate([s.positions for s in sets])[order], rtol=0, atol=1e-9
        )
        np.testing.assert_allclose(
            vel, np.concatenate([s.velocities for s in sets])[order], rtol=0, atol=1e-9
        )
        checked += ids.size
    assert checked > 500


def test_vectorised_tracker_flies_like_the_companion_tracker(cfg, setup):
    encs = campaign_encounters(cfg, setup, 2, cfg.seed)
    batch = Batch(encs, cfg)
    a = fly_batch(batch, "flow", cfg, setup)
    b = fly_batch(batch, "flow", dataclasses.replace(cfg, tracker="companion"), setup)
    for ra, rb in zip(a["results"], b["results"], strict=True):
        assert ra["collided"] == rb["collided"]
        for key in ("min_clearance_m", "path_ratio", "rms_jerk_mps3", "final_slot_error_m"):
            assert ra[key] == pytest.approx(rb[key], rel=1e-6, abs=1e-6), key


# --- a small campaign ---------------------------------------------------------------------------


N_RANDOM = 28  # with the 4 named cases: 32 encounters, two batches of 16 per law


@pytest.fixture(scope="module")
def campaign():
    return run_campaign(CONFIG, n_encounters=N_RANDOM, workers=1)


def test_every_law_flew_the_same_encounters(campaign):
    cfg = load_yaml(CONFIG)
    assert campaign["laws"] == ["flowswarm", *AVOIDANCE_LAWS]
    idx = [e["index"] for e in campaign["encounters"]]
    named = [e for e in campaign["encounters"] if e["name"] != "random"]
    rnd = [e for e in campaign["encounters"] if e["name"] == "random"]
    assert len(rnd) == N_RANDOM and len(named) == len(cfg["named_cases"])
    assert [e["seed"] for e in rnd] == [encounter_seed(cfg["seed"], r) for r in range(N_RANDOM)]
    for law in campaign["laws"]:
        assert [r["index"] for r in campaign["results"][law]] == idx


def test_the_report_names_every_law_in_words(campaign):
    md = markdown_report(campaign)
    for law in campaign["laws"]:
        assert f"{law} = {LAW_NAMES[law]}" in md
    assert "Khatib's artificial potential field" in md and "RVO2-3D" in md and "OSQP" in md


def test_flow_never_collides_and_none_does(campaign):
    flow = campaign["results"]["flow"]
    assert not any(r["collided"] for r in flow), [r for r in flow if r["collided"]]
    assert min(r["min_clearance_m"] for r in flow) > 0.0
    assert any(r["collided"] for r in campaign["results"]["none"])  # the encounters threaten


def test_summary_has_every_metric_for_every_law(campaign):
    s = campaign["summary"]
    for subset in ("all", "single", "formation"):
        assert set(s["subsets"][subset]) == set(campaign["laws"])
    for law in campaign["laws"]:
        m = s["subsets"]["all"][law]
        assert set(METRICS) <= set(m)
        for key in METRICS:
            if s["n_formation"] or key not in (
                "min_separation_min_m",
                "min_separation_p5_m",
                "min_separation_median_m",
                "vehicle_contacts",
                "formation_rms_after_median_m",
                "formation_rms_after_p95_m",
                "reform_time_median_s",
                "reform_time_p95_s",
                "reformed_fraction",
            ):
                assert m[key] is not None, (law, key)
        for case in s["named"]:
            assert {"collided", "min_clearance_m"} <= set(s["named"][case][law])
        assert s["compute"][law]["us_per_vehicle_tick"] > 0


def test_campaign_is_reproducible(campaign):
    again = run_campaign(CONFIG, n_encounters=N_RANDOM, workers=1, laws=["flow"])
    assert again["encounters"] == campaign["encounters"]
    assert again["results"]["flow"] == campaign["results"]["flow"]


def test_flowswarm_does_not_stall_head_on_where_the_paper_flow_does(campaign):
    """The named head-on case without noise: the paper's flow stalls at the stagnation point
    and is pushed back tens of metres; flowswarm's side choice passes it."""
    case = campaign["summary"]["named"]["head_on_symmetric"]
    assert case["flow"]["final_slot_error_m"] > 10.0
    assert case["flowswarm"]["final_slot_error_m"] < 1.0
    assert not case["flowswarm"]["collided"]
    assert not any(r["collided"] for r in campaign["results"]["flowswarm"])


def test_edge_error_fraction_series():
    slots = np.array([[0.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 2.0, 0.0]])
    edges = np.array([[0, 1], [0, 2], [1, 2]])
    lengths = np.linalg.norm(slots[edges[:, 0]] - slots[edges[:, 1]], axis=1)
    pos = np.stack([slots, slots * [1.1, 1.0, 1.0]])  # edge 0-1 stretched by 10 %
    err = edge_error_fraction_series(pos, edges, lengths)
    np.testing.assert_allclose(err, [0.0, 0.1], atol=1e-12)


def test_joint_success_needs_every_condition(cfg):
    ok = {"collided": False, "stalled": False, "vehicle_contact": False,
          "edge_reform_time_s": cfg.success_within_s}  # fmt: skip
    assert joint_success(ok, cfg)
    assert joint_success({"collided": False, "stalled": False}, cfg)  # one vehicle
    for bad in ({"collided": True}, {"stalled": True}, {"vehicle_contact": True},
                {"edge_reform_time_s": cfg.success_within_s + 0.1},
                {"edge_reform_time_s": float("nan")}):  # fmt: skip
        assert not joint_success(ok | bad, cfg), bad


def test_law_gains_presets_and_tuned_values(setup):
    from companion.guidance.law import PRESETS

    tuned = {"orca": {"kp": 0.9}, "flowswarm": {"avoid_kd": 3.0}}
    own = law_gains(setup.gains, "flowswarm", tuned)
    assert own.avoidance == "flow" and own.side_offset == PRESETS["flowswarm"]["side_offset"]
    assert own.avoid_kd == 3.0
    orca = law_gains(setup.gains, "orca", tuned)
    assert orca.avoidance == "orca" and orca.kp == 0.9 and orca.side_offset == 0.0
    flow = law_gains(setup.gains, "flow", tuned)
    assert flow == dataclasses.replace(setup.gains, **PRESETS["paper"])


def test_a_campaign_file_extends_another(tmp_path):
    hard = load_campaign("campaign_hard")
    base = load_campaign("campaign")
    assert hard.obstacle_count == (2, 6) and hard.encounters == 400
    assert hard.named_cases == base.named_cases and hard.tuned == base.tuned
    assert hard.sensing_rate_hz == base.sensing_rate_hz
    loop = tmp_path / "loop.yaml"
    loop.write_text("extends: loop.yaml\n")
    with pytest.raises(ConfigError, match="extends itself"):
        load_campaign(loop)


def test_the_quadcopter_model_flies_the_campaign(cfg, setup):
    """Two encounters on the Table 2 quadcopter under the emulated flight stack, through the
    scenario's setpoint mode: flowswarm clears the obstacle the undeflected vehicle hits."""
    qcfg = load_campaign("campaign_quadcopter")
    assert qcfg.model == "quadcopter"
    encs = [named_encounter(qcfg, setup, k, spec) for k, spec in enumerate(qcfg.named_cases[2:])]
    out = {law: fly_batch(Batch(encs, qcfg), law, qcfg, setup)["results"]
           for law in ("flowswarm", "none")}  # fmt: skip
    assert all(r["collided"] for r in out["none"])
    assert not any(r["collided"] for r in out["flowswarm"])
    assert all(r["min_clearance_m"] > 0.3 for r in out["flowswarm"])


def test_the_tuning_score_orders_success_then_clearance_to_the_centimetre_then_reform():
    from flowswarm_lab.tuning import score

    def m(success, p1, reform):
        return {"success_rate": success, "min_clearance_p1_m": p1, "reform_time_median_s": reform}

    assert score(m(1.0, 0.5, 9.0)) > score(m(0.99, 0.9, 1.0))
    assert score(m(1.0, 0.834, 3.0)) < score(m(1.0, 0.826, 2.0))  # 0.83 both: reform decides
    assert score(m(1.0, 0.84, 3.0)) > score(m(1.0, 0.83, 2.0))
    assert score(m(1.0, 0.8, float("nan"))) < score(m(1.0, 0.8, 9.0))

"""Configs as data: the vehicle file (Table 2), the formations and every scenario file load, and bad
files fail with a clear error."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.config import CONFIG_DIR, ConfigError, load_vehicle, vehicle_from_dict
from companion.scenario import load_formation, load_scenario, scenario_from_dict

#: every scenario file (formations.yaml holds shapes, campaign*.yaml the avoidance campaigns)
SCENARIOS = sorted(
    p.stem
    for p in CONFIG_DIR.glob("*.yaml")
    if p.stem != "formations" and not p.stem.startswith("campaign")
)


def test_table_2_vehicle():
    v = load_vehicle()
    assert (v.mass_kg, v.arm_length_m, v.gravity_mps2) == (1.023, 0.2223, 9.81)
    assert v.thrust_coefficient == pytest.approx(1.4865e-7)
    assert v.moment_coefficient == pytest.approx(2.9250e-9)
    np.testing.assert_allclose(v.inertia_kgm2, [0.0095, 0.0095, 0.0186])
    assert (v.sensing.radius_m, v.sensing.half_height_m, v.sensing.noise_std_m) == (10, 3, 0.05)
    # hover needs ~4,100 rad/s per motor; the chosen limit (6,500) leaves margin
    assert v.hover_motor_speed_radps == pytest.approx(4108.3, abs=0.5)
    assert v.max_thrust_n / (v.mass_kg * v.gravity_mps2) > 2.0


def test_vehicle_errors_are_clear():
    good = yaml.safe_load((CONFIG_DIR / "vehicles" / "quad_table2.yaml").read_text())
    bad = dict(good, motor_speed_max_radps=4000.0)
    with pytest.raises(ConfigError, match="not above the weight"):
        vehicle_from_dict(bad)
    with pytest.raises(ConfigError, match="mass_kg"):
        vehicle_from_dict({k: v for k, v in good.items() if k != "mass_kg"})
    with pytest.raises(ConfigError, match="finite"):
        vehicle_from_dict(dict(good, mass_kg=float("nan")))


@pytest.mark.parametrize("name", SCENARIOS)
def test_every_scenario_loads(name):
    sc = load_scenario(name)
    assert sc.initial_positions_m.shape == (sc.n_vehicles, 3)
    assert np.all(np.isfinite(sc.initial_positions_m))
    np.testing.assert_allclose(sc.slots_local_m.mean(axis=0), 0.0, atol=1e-12)
    assert sc.duration_s > 0 and 0 < sc.dt_s <= 0.05


def test_table_3_values():
    sc = load_scenario("paper_delta_obstacles")
    assert sc.n_vehicles == 8
    o1, o2 = sc.obstacles
    np.testing.assert_array_equal(o1.position_m, [14, 37, 20])
    np.testing.assert_array_equal(o1.velocity_mps, [0, -0.75, 0])
    np.testing.assert_array_equal(o2.position_m, [16, 12, 20])
    np.testing.assert_array_equal(o2.velocity_mps, [-0.75, 0, 0])
    assert o1.semi_axes_m.tolist() == [1.0, 1.0, 1.0]
    g = sc.guidance
    assert (g.k_h, g.buffer_m, g.alpha, g.beta, g.gamma) == (0.3, 1.0, 1.0, 1.0, 0.0)
    assert sc.sensing.kalman_filter and sc.sensing.noise_std_m == 0.05
    # "formed" start: vehicle i on slot i of the formation, heading along the trajectory (north)
    np.testing.assert_allclose(sc.initial_positions_m.mean(axis=0), [14, 3, 20], atol=1e-12)


def test_formations_are_centred_and_named():
    delta = load_formation("delta8")
    assert delta.shape == (8, 3) and np.ptp(delta[:, 2]) == 0.0  # flat: rank-deficient rigidity
    with pytest.raises(ConfigError, match="unknown formation"):
        load_formation("hexagon99")


def test_bad_scenarios_fail_clearly(tmp_path: Path):
    base = yaml.safe_load((CONFIG_DIR / "paper_delta_obstacles.yaml").read_text())
    with pytest.raises(ConfigError, match="unknown guidance keys"):
        scenario_from_dict({**base, "guidance": {"k_hh": 1.0}})
    with pytest.raises(ConfigError, match="count"):
        scenario_from_dict({**base, "vehicles": {"count": 7}})
    with pytest.raises(ConfigError, match="shape"):
        scenario_from_dict({**base, "obstacles": [{"shape": "cube", "position_m": [0, 0, 0]}]})
    with pytest.raises(ConfigError, match="position_m"):
        scenario_from_dict({**base, "obstacles": [{"shape": "sphere", "position_m": [0, 0]}]})
    with pytest.raises(ConfigError, match="trajectory"):
        scenario_from_dict({k: v for k, v in base.items() if k != "trajectory"})
    with pytest.raises(ConfigError, match="not found"):
        load_scenario(tmp_path / "missing.yaml")
    (tmp_path / "broken.yaml").write_text("a: [1, 2\n")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_scenario(tmp_path / "broken.yaml")


def test_a_scenario_path_is_taken_as_it_is(tmp_path: Path, monkeypatch):
    # given a copy of a shipped scenario elsewhere, with its own vehicle file next to it
    d = yaml.safe_load((CONFIG_DIR / "single_figure_eight.yaml").read_text())
    vehicle = yaml.safe_load((CONFIG_DIR / "vehicles" / "quad_table2.yaml").read_text())
    vehicle["mass_kg"] = 2.0
    (tmp_path / "heavy.yaml").write_text(yaml.safe_dump(vehicle))
    d["vehicle"] = "heavy.yaml"
    (tmp_path / "mine.yaml").write_text(yaml.safe_dump(d))
    # then its vehicle path resolves against the scenario file, wherever the process runs
    monkeypatch.chdir("/")
    assert load_scenario(tmp_path / "mine.yaml").vehicle.mass_kg == 2.0
    # and a path that does not exist is an error naming it, not the shipped file of that name
    with pytest.raises(ConfigError, match="not found: .*single_figure_eight.yaml"):
        load_scenario(tmp_path / "single_figure_eight.yaml")
    with pytest.raises(ConfigError, match="not found"):
        load_scenario("configs/nothing_like_this")
    # a bare name is one of configs/ (and no vehicle key means the shipped Table 2 vehicle)
    del d["vehicle"]
    (tmp_path / "plain.yaml").write_text(yaml.safe_dump(d))
    assert load_scenario(tmp_path / "plain.yaml").vehicle.mass_kg == load_vehicle().mass_kg
    assert load_scenario("single_figure_eight").name == "single_figure_eight"


def test_demo_writes_figures_and_results(tmp_path: Path, capsys):
    from flowswarm_lab import demo

    code = demo.main(["--out", str(tmp_path), "--scenario", "point_mass_doublet"])
    assert code == 0
    rows = json.loads((tmp_path / "results.json").read_text())
    assert rows[0]["scenario"] == "point_mass_doublet" and rows[0]["collisions"] == 0
    assert rows[0]["min_clearance_m"][0] > 0.5  # measured 0.95 m (K_h = 3, buffer 1 m)
    for fig in ("trajectories", "clearance"):
        png = tmp_path / f"point_mass_doublet_{fig}.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    out = capsys.readouterr().out
    assert "point_mass_doublet" in out and "min clearance" in out


def test_the_slot_priority_is_the_slots_order_or_a_permutation_of_them():
    raw = load_scenario("delta_formup").raw
    assert load_scenario("delta_formup").slot_priority == tuple(range(8))
    order = [4, 0, 1, 2, 3, 5, 6, 7]
    sc = scenario_from_dict(dict(raw, formation={"shape": "delta8", "slot_priority": order}))
    assert sc.slot_priority == tuple(order)
    with pytest.raises(ConfigError, match="slot_priority"):
        scenario_from_dict(dict(raw, formation={"shape": "delta8", "slot_priority": [0, 1]}))

"""flowswarm's own law: each of its options against the paper's Algorithm 1 (given / when /
then), and the presets that switch them (companion.guidance.flow, companion.guidance.law)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from companion.guidance.flow import FlowGains, ObstacleSet, induced_velocity
from companion.guidance.law import (
    PRESETS,
    Formation,
    LawGains,
    formation_command,
    preset_gains,
)
from companion.guidance.reference import trajectory_from_dict

SPHERE = ObstacleSet.spheres([[0.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 1.0)
U = np.array([1.5, 0.0, 0.0])


@pytest.mark.parametrize("compiled", [True, False])
def test_smooth_gate_removes_the_jump_where_r_col_changes_sign(compiled: bool) -> None:
    """Given a vehicle passing a sphere abeam (freestream +x, 1.9 m to its side), when it
    crosses r_col = 0 the paper's gate drops the obstacle at once: v_h jumps by the doublet's
    speed-up there (k |U| with k = R^3 / (2 r^3)); the smooth gate changes it by a small
    fraction of that between two samples 1 mm apart."""
    xs = np.linspace(-0.05, 0.05, 101)  # 1 mm apart, r_col = U . d = 1.5 x
    p = np.stack([xs, np.full_like(xs, 1.9), np.zeros_like(xs)], axis=1)
    vinf = np.tile(U, (xs.size, 1))
    jumps = {}
    for width in (0.0, 0.3):
        g = FlowGains(buffer_m=0.0, gate_width=width, min_freestream_mps=0.0)
        v = induced_velocity(p, vinf, vinf, SPHERE, g, compiled=compiled).velocity
        jumps[width] = float(np.abs(np.diff(v, axis=0)).max())
    k = 1.0 / (2 * 1.9**3)
    assert jumps[0.0] > 0.9 * k * 1.5  # the paper's step: the whole speed-up at once
    assert jumps[0.3] < 0.02 * jumps[0.0]


@pytest.mark.parametrize("compiled", [True, False])
def test_side_choice_deflects_a_vehicle_on_the_stagnation_line(compiled: bool) -> None:
    """Given a vehicle exactly on the line of a head-on sphere (2.5 m upstream of a 2 m
    buffered radius), the paper's flow only slows it (no lateral component: it stalls at the
    stagnation point); with the side choice it turns to the right of its relative motion (-y
    for +x), and the same on the other side of the line, so every companion agrees."""
    p = np.array([[-2.5, 0.0, 0.0], [-2.5, 0.01, 0.0], [-2.5, -0.01, 0.0]])
    vinf = np.tile(U, (3, 1))
    paper = induced_velocity(p, vinf, vinf, SPHERE, FlowGains(), compiled=compiled).velocity
    side = induced_velocity(p, vinf, vinf, SPHERE, FlowGains(side_offset=0.3),
                            compiled=compiled).velocity  # fmt: skip
    assert abs(paper[0, 1]) < 1e-12 and abs(paper[0, 2]) < 1e-12
    assert np.all(side[:, 1] < -0.1 * 1.5)  # to the right, a tenth of |U| at least
    assert abs(side[0, 2]) < 1e-12


def test_side_choice_leaves_the_inside_escape_and_far_field_alone() -> None:
    """Inside the buffered body (the escape policy) and off the line (beyond rho0) the side
    choice changes nothing."""
    vinf = np.tile(U, (2, 1))
    p = np.array([[-1.2, 0.1, 0.0], [-2.5, 1.5, 0.0]])  # inside (R = 2), off the line
    a = induced_velocity(p, vinf, vinf, SPHERE, FlowGains()).velocity
    b = induced_velocity(p, vinf, vinf, SPHERE, FlowGains(side_offset=0.3)).velocity
    np.testing.assert_array_equal(a, b)


def _fly(gains: LawGains, start: np.ndarray, velocity: np.ndarray, seconds: float) -> float:
    """Two vehicles, each its own formation of one, flying their own straight lines at each
    other (no obstacle); a velocity loop of 2 /s on the law's induced velocity. The minimum
    distance between them."""
    p = start.copy()
    v = velocity.copy()
    g = gains.flow_gains
    best = np.inf
    for _ in range(int(seconds / 0.02)):
        out = induced_velocity(p, v, velocity, ObstacleSet.empty(), g)
        v = v + 0.02 * 2.0 * (out.velocity - v)
        p = p + 0.02 * v
        best = min(best, float(np.linalg.norm(p[0] - p[1])))
    return best


def test_peers_as_moving_doublets_keep_two_vehicles_apart() -> None:
    """Given two vehicles flying head-on at each other 0.1 m off each other's line, without
    peers they meet (the flow knows no other vehicle); as moving doublets they pass beyond the
    contact distance (0.44 m)."""
    start = np.array([[-10.0, 0.05, 0.0], [10.0, -0.05, 0.0]])
    vel = np.array([[1.5, 0.0, 0.0], [-1.5, 0.0, 0.0]])
    paper = _fly(LawGains(), start, vel, 14.0)
    peers = _fly(LawGains(peer_radius_m=0.44, peer_buffer_m=0.5), start, vel, 14.0)
    assert paper < 0.2
    assert peers > 0.6


def test_peers_in_formation_flight_are_skipped_by_the_freestream_gate() -> None:
    """Formation mates flying their slots (the same velocity, |U| = 0) induce nothing."""
    p = np.array([[0.0, 0.0, 0.0], [2.7, 0.0, 0.0], [0.0, 2.7, 0.0]])
    v = np.tile([1.5, 0.0, 0.0], (3, 1))
    out = induced_velocity(p, v, v, ObstacleSet.empty(), FlowGains(peer_radius_m=0.44))
    np.testing.assert_array_equal(out.velocity, v)
    assert out.active.shape == (3, 0)


def test_avoid_kd_tracks_the_flow_faster_while_avoiding() -> None:
    """Given a vehicle inside an obstacle's buffer (activity 1), the slot force's velocity
    term is m (kd + avoid_kd) (v_h - v); away from every obstacle it is the paper's m kd."""
    ref = trajectory_from_dict({"kind": "line", "start_m": [0, 0, 0], "velocity_mps": [1, 0, 0]})
    form = Formation.from_slots(np.zeros((1, 3)))
    pos = np.array([[1.2, 0.0, 0.0]])
    vel = np.zeros((1, 3))
    obs = ObstacleSet.spheres([[2.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 0.5)  # R = 1.5: inside
    f = {}
    for akd in (0.0, 2.0):
        g = LawGains(avoid_kd=akd)
        out = formation_command(ref(0.0), pos, vel, np.ones(1), form, obs, g, 9.81, None, 0.02)
        f[akd] = (out.f_s, out.flow.velocity, out.state.activity)
    assert f[2.0][2][0] == 1.0  # (so kp (1 - activity) = 0: only the velocity term is left)
    np.testing.assert_allclose(f[2.0][0], (1.2 + 2.0) * f[2.0][1], atol=1e-12)
    np.testing.assert_allclose(f[0.0][0], 1.2 * f[0.0][1], atol=1e-12)
    far = ObstacleSet.spheres([[90.0, 0.0, 0.0]], [[0.0, 0.0, 0.0]], 0.5)
    a = formation_command(ref(0.0), pos, vel, np.ones(1), form, far, LawGains(), 9.81)
    b = formation_command(ref(0.0), pos, vel, np.ones(1), form, far, LawGains(avoid_kd=2.0), 9.81)
    np.testing.assert_array_equal(a.f_cmd, b.f_cmd)


def test_presets() -> None:
    """The paper preset is Algorithm 1 as LawGains' defaults have it; flowswarm switches every
    option on; a value given explicitly wins over the preset; an unknown preset is an error."""
    assert preset_gains("paper") == LawGains()
    fs = preset_gains("flowswarm")
    assert fs.gate_width > 0 and fs.side_offset > 0 and fs.peer_radius_m > 0 and fs.avoid_kd > 0
    assert preset_gains("flowswarm", side_offset=0.0).side_offset == 0.0
    for key in PRESETS["flowswarm"]:  # switching to the paper preset resets every option
        assert getattr(preset_gains("paper"), key) == getattr(LawGains(), key)
        assert getattr(fs, key) == PRESETS["flowswarm"][key]
    with pytest.raises(ValueError, match="unknown guidance preset"):
        preset_gains("fastest")
    for name in ("gate_width", "side_offset"):
        with pytest.raises(ValueError, match=name):
            FlowGains(**{name: 1.5})
    with pytest.raises(ValueError, match="avoid_kd"):
        dataclasses.replace(LawGains(), avoid_kd=-1.0)


def test_scenario_preset_key() -> None:
    """A scenario's guidance.preset selects the preset; the shipped paper scenarios pin the
    paper's; a scenario that names none flies flowswarm's; an unknown one is a config error."""
    from companion.config import CONFIG_DIR, ConfigError, load_yaml
    from companion.scenario import load_scenario, scenario_from_dict

    assert load_scenario("paper_delta_obstacles").guidance.side_offset == 0.0
    raw = load_yaml(CONFIG_DIR / "paper_delta_obstacles.yaml")
    raw["guidance"] = {k: v for k, v in raw["guidance"].items() if k != "preset"}
    own = scenario_from_dict(raw)
    assert own.guidance.side_offset == PRESETS["flowswarm"]["side_offset"]
    assert own.guidance.k_h == 0.3  # the scenario's own value kept
    raw["guidance"]["preset"] = "fastest"
    with pytest.raises(ConfigError, match="preset"):
        scenario_from_dict(raw)

"""Peers between their messages: companion.guidance.peers.extrapolate_peers, and the batch
runner's reduced-rate peer sharing (sim_bridge.batch.run_batch(peer_period_s=))."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from companion.guidance.kernels import extrapolate_rows
from companion.guidance.peers import extrapolate_peers
from companion.scenario import load_scenario
from flowswarm_lab.metrics import encounter_metrics
from sim_bridge.batch import run_batch

RNG = np.random.default_rng(7)
P = RNG.normal(size=(5, 3)) * 10.0
V = RNG.normal(size=(5, 3))
A = RNG.normal(size=(5, 3)) * 0.5


# ------------------------------------------------------------------------------ extrapolation
def test_constant_velocity_closed_form():
    p, v = extrapolate_peers(P, V, None, 0.7, 2.0)
    np.testing.assert_allclose(p, P + 0.7 * V, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(v, V)
    assert v is not V  # new arrays, inputs untouched


def test_constant_acceleration_closed_form_per_peer_ages():
    age = np.array([0.0, 0.1, 0.5, 1.0, 1.5])
    p, v = extrapolate_peers(P, V, A, age, 2.0)
    t = age[:, None]
    np.testing.assert_allclose(p, P + V * t + 0.5 * A * t**2, rtol=0, atol=1e-12)
    np.testing.assert_allclose(v, V + A * t, rtol=0, atol=1e-12)
    # a point mass under constant acceleration, integrated exactly: the same
    x, u = P[2].copy(), V[2].copy()
    for _ in range(500):  # 0.5 s in 1 ms steps, exact for constant a (velocity Verlet)
        x += u * 1e-3 + 0.5 * A[2] * 1e-6
        u += A[2] * 1e-3
    np.testing.assert_allclose(p[2], x, atol=1e-9)
    np.testing.assert_allclose(v[2], u, atol=1e-9)


def test_zero_age_and_zero_horizon_hold_the_state():
    for args in ((0.0, 5.0), (3.0, 0.0)):
        p, v = extrapolate_peers(P, V, A, *args)
        np.testing.assert_array_equal(p, P)
        np.testing.assert_array_equal(v, V)


def test_horizon_clamp():
    h = 0.4
    at_h = extrapolate_peers(P, V, A, h, h)
    for age in (0.41, 3.0, 1e9, math.inf):
        p, v = extrapolate_peers(P, V, A, age, h)
        np.testing.assert_array_equal(p, at_h[0])
        np.testing.assert_array_equal(v, at_h[1])
    # per peer: only the stale ones are clamped
    p, _ = extrapolate_peers(P[:2], V[:2], None, np.array([0.2, 10.0]), h)
    np.testing.assert_allclose(p, P[:2] + V[:2] * np.array([[0.2], [h]]), atol=1e-12)


def test_negative_age_is_not_flown_backwards():
    for age in (-0.3, -math.inf):
        p, v = extrapolate_peers(P, V, A, age, 1.0)
        np.testing.assert_array_equal(p, P)
        np.testing.assert_array_equal(v, V)


@pytest.mark.parametrize("which", ["position", "velocity", "acceleration"])
@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_vectors_rejected(which, bad):
    args = {"position": P.copy(), "velocity": V.copy(), "acceleration": A.copy()}
    args[which][3, 1] = bad
    with pytest.raises(ValueError, match=which):
        extrapolate_peers(args["position"], args["velocity"], args["acceleration"], 0.1, 1.0)


@pytest.mark.parametrize("horizon", [math.nan, math.inf, -0.1])
def test_bad_horizon_rejected(horizon):
    with pytest.raises(ValueError, match="max_horizon_s"):
        extrapolate_peers(P, V, None, 0.1, horizon)


def test_nan_age_and_bad_shapes_rejected():
    with pytest.raises(ValueError, match="age_s"):
        extrapolate_peers(P, V, None, np.array([0.1, 0.1, math.nan, 0.1, 0.1]), 1.0)
    with pytest.raises(ValueError, match="age_s"):
        extrapolate_peers(P, V, None, np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="velocity"):
        extrapolate_peers(P, V[:4], None, 0.1, 1.0)
    with pytest.raises(ValueError, match="acceleration"):
        extrapolate_peers(P, V, A[:, :2], 0.1, 1.0)
    with pytest.raises(ValueError, match="position"):
        extrapolate_peers(P[:, :2], V[:, :2], None, 0.1, 1.0)


# ------------------------------------------------------------------------- batch peer sharing
def _short_table_3(duration_s: float) -> object:
    """Table 3 up to and through the first encounter (obstacle 2 crosses at t ~ 4-7 s)."""
    return dataclasses.replace(load_scenario("paper_delta_obstacles"), duration_s=duration_s)


def test_peer_period_validated():
    sc = _short_table_3(0.1)
    for kw in ({"peer_period_s": 0.0}, {"peer_period_s": math.nan}):
        with pytest.raises(ValueError, match="peer_period_s"):
            run_batch(sc, "point_mass", **kw)
    with pytest.raises(ValueError, match="peer_acceleration"):
        run_batch(sc, "point_mass", peer_period_s=0.1, peer_acceleration="jerk")
    with pytest.raises(ValueError, match="peer_horizon_s"):
        run_batch(sc, "point_mass", peer_period_s=0.1, peer_horizon_s=-1.0)


def test_sharing_every_tick_is_todays_behaviour_quadcopter():
    # The quadcopter's guidance tick is 0.02 s: a snapshot every tick, age 0, is the true state,
    # and each vehicle's own evaluation reproduces the shared one bit for bit.
    sc = _short_table_3(4.0)
    a = run_batch(sc, "quadcopter")
    b = run_batch(sc, "quadcopter", peer_period_s=0.02, peer_acceleration="commanded")
    np.testing.assert_array_equal(a.position_m, b.position_m)
    np.testing.assert_array_equal(a.velocity_mps, b.velocity_mps)


def test_sharing_at_50_hz_is_close_to_todays_behaviour_point_mass():
    # Point masses tick at 0.01 s: sharing at 0.02 s flies peers one tick forward every other
    # tick. Measured over 0-12 s (through obstacle 2): positions within 0.0038 m, clearance within
    # 0.0002 m, separation within 0.0005 m, max formation RMS before the encounter 0.0089 against
    # 0.0090 m. Tolerances: 0.02 m, 0.002 m, 0.002 m, 0.001 m (a seed change of the sensing noise
    # alone moves positions by 0.05-0.08 m over the same time).
    sc = _short_table_3(12.0)
    a = run_batch(sc, "point_mass")
    b = run_batch(sc, "point_mass", peer_period_s=0.02)
    assert a.collisions == b.collisions == 0
    assert np.abs(a.position_m - b.position_m).max() < 0.02
    assert np.abs(a.position_m - b.position_m).max() > 0.0  # the views did differ
    np.testing.assert_allclose(b.min_clearance_m, a.min_clearance_m, rtol=0, atol=0.002)
    assert abs(b.separation_m.min() - a.separation_m.min()) < 0.002
    ma, mb = (encounter_metrics(r, sc.guidance.buffer_m) for r in (a, b))
    assert mb["rms_before_max_m"] == pytest.approx(ma["rms_before_max_m"], abs=0.001)


def test_extrapolation_beats_holding_at_a_low_rate():
    # Table 3's delta without obstacles, from rest up to its 1.5 m/s cruise, peers shared once a
    # second. Held (horizon 0), peers are seen up to 1.5 m behind where they are and the formation
    # never settles; measured: RMS 0.072-0.075 m over 5-10 s (0 with every-tick sharing). Flown
    # forward at their velocity: <= 0.006 m, 0.0002 m at 10 s; with the commanded acceleration
    # too, the transient shrinks (max 0.026 -> 0.006 m).
    sc = dataclasses.replace(load_scenario("paper_delta_obstacles"), duration_s=10.0, obstacles=())
    held = run_batch(sc, "point_mass", peer_period_s=1.0, peer_horizon_s=0.0)
    flown = run_batch(sc, "point_mass", peer_period_s=1.0, peer_horizon_s=1.0)
    accel = run_batch(sc, "point_mass", peer_period_s=1.0, peer_acceleration="commanded")
    late = held.t_s >= 5.0
    assert held.formation_rms_m[late].min() > 0.05
    assert flown.formation_rms_m[late].max() < 0.01
    assert flown.formation_rms_m[-1] < 0.002
    assert accel.formation_rms_m.max() < 0.5 * flown.formation_rms_m.max()


def test_an_acceleration_beyond_the_limit_is_shortened_along_its_direction():
    """A peer claiming 2000 N of constraint force (a diverging 32-vehicle formation did) is
    flown forward at most at the limit; a small one is untouched."""
    p = np.zeros((2, 3))
    v = np.zeros((2, 3))
    a = np.array([[0.0, 0.0, 1000.0], [1.0, 2.0, 0.0]])
    pos, vel = extrapolate_peers(p, v, a, 0.5, 1.0, max_acceleration=7.0)
    np.testing.assert_allclose(vel[0], [0.0, 0.0, 3.5])
    np.testing.assert_allclose(pos[0], [0.0, 0.0, 0.875])
    np.testing.assert_allclose(vel[1], [0.5, 1.0, 0.0])  # within the limit: as given
    with pytest.raises(ValueError):
        extrapolate_peers(p, v, a, 0.5, 1.0, max_acceleration=float("nan"))


@pytest.mark.parametrize("seed", range(4))
def test_the_compiled_rows_kernel_is_extrapolate_peers(seed):
    """kernels.extrapolate_rows (the companion's tick) against its numpy reference: ages
    negative, within and beyond the horizon, accelerations within and beyond the limit; and
    ok False exactly where the reference raises."""
    rng = np.random.default_rng(seed)
    n, mass, now, horizon = 7, 1.5, 100.0, 0.6
    rows = np.empty((n, 10))
    rows[:, 0:6] = rng.normal(0.0, 5.0, (n, 6))
    rows[:, 6:9] = rng.normal(0.0, 8.0, (n, 3))  # up to ~15 m/s^2 over 1.5 kg: some clipped
    rows[:, 9] = now - rng.uniform(-0.2, 1.0, n)
    for max_acc in (7.0, math.inf):
        ok, pos, vel = extrapolate_rows(rows, mass, now, horizon, max_acc)
        want_p, want_v = extrapolate_peers(
            rows[:, 0:3], rows[:, 3:6], rows[:, 6:9] / mass, now - rows[:, 9], horizon,
            max_acceleration=max_acc,
        )  # fmt: skip
        assert ok
        np.testing.assert_allclose(pos, want_p, rtol=0, atol=1e-12)
        np.testing.assert_allclose(vel, want_v, rtol=0, atol=1e-12)
    bad = rows.copy()
    bad[3, 4] = math.nan
    assert not extrapolate_rows(bad, mass, now, horizon, 7.0)[0]
    with pytest.raises(ValueError):
        extrapolate_peers(bad[:, 0:3], bad[:, 3:6], bad[:, 6:9], 0.1, horizon)
    for h, a in ((math.inf, 7.0), (-1.0, 7.0), (horizon, math.nan)):
        assert not extrapolate_rows(rows, mass, now, h, a)[0]

"""Monte-Carlo campaign: every avoidance law on the same randomised encounters.

``python -m flowswarm_lab.campaign --config configs/campaign.yaml --out runs/campaign`` flies each
law of :data:`companion.guidance.avoidance.AVOIDANCE_LAWS` (read at run time) through the same
encounters: the same per-encounter seeds, obstacles and sensing-noise realisations. Algorithm 1
(:func:`companion.guidance.law.formation_command`) with the gains of the scenario named in the
campaign file (``guidance`` section of ``configs/paper_delta_obstacles.yaml``: Table 3's
``k_h = 0.3`` with the blended law), only ``LawGains.avoidance`` changing from law to law.
Vehicle model: the paper's point mass (:mod:`sim_bridge.pointmass`), as in its avoidance studies.
ENU (z up), SI units.

Encounters (:func:`generate_encounter`, seeded: master seed -> :func:`encounter_seed`)
------------------------------------------------------------------------------------------
A single vehicle (or the 8-vehicle delta, ``formation_fraction`` of them) flies a straight line
at ``speed_mps`` along +x, already at speed. 1-4 obstacles, each a sphere or an ellipsoid (random
semi-axes and orientation) of radius / largest semi-axis 0.5-2 m, moving at constant velocity
0-3 m/s (azimuth uniform, elevation +-15 deg). Each obstacle is aimed: with ``w`` its velocity
relative to the target's reference (the vehicle, or a random formation member), it is placed so
that at the encounter time ``t_e`` (8-12 s) it is at ``miss`` (0-3 m, perpendicular to ``w``)
from the target's straight-line position: flying straight, the target and the obstacle are
closest at ``t_e``, at exactly ``miss`` (:func:`closest_approach`). Rejected and redrawn: an
obstacle whose bounding sphere starts within ``start_margin_m`` of some vehicle's sensing cylinder
(so every encounter starts unseen and avoidable in principle), one that would overlap another
obstacle of the encounter during the run, one that could leave its grid cell. Sensing: noise std
0-0.1 m per encounter, detections at 20 Hz, averaged per obstacle over the vehicles that see it
and fused by the companion's tracker model (see ``sensing.tracker`` in the campaign file). The
named adversarial cases of the campaign file (head-on symmetric without noise and with the
paper's 0.05 m, fast crossing, stationary on the path) are flown in every campaign, reported apart
from the random statistics.

Batching
--------
A batch of ``chunk_encounters`` encounters is one swarm: encounter ``g`` flies in its own cell of
a square grid ``grid_spacing_m`` apart (200 m, against a 10 m sensing radius), the formation is
block-diagonal (each delta's rigid edges offset by its vehicle indices, the slots by its cell
offset, one shared reference trajectory), the obstacles of all cells form one set. Batches are
flown in ``workers`` processes (``multiprocessing``), one task per (law, batch).

Metrics (per encounter; summarised per law and per single / formation subset)
------------------------------------------------------------------------------
* collision: a vehicle centre inside an obstacle's physical body at some tick (exact signed
  surface distance of :mod:`sim_bridge.world` < 0); minimum clearance (min over ticks, vehicles
  and obstacles of that distance). Sampled at the guidance tick (``dt_s``, 0.02 s: at 4.5 m/s
  closing, 9 cm between samples);
* minimum vehicle-vehicle separation (formations), and vehicle contacts (below twice the
  vehicle radius of the vehicle file);
* path-length ratio: flown path / reference path, mean over the vehicles;
* RMS jerk: finite differences of the commanded (point-mass) acceleration, m/s^3;
* formation RMS error after the encounter (RMS over time of the rigid-graph distance errors' RMS,
  from the encounter end, :func:`encounter_end_time`) and the time to re-form within 0.15 m
  (NaN: not re-formed by the end of the run);
* final slot error (how far behind / off its slot the vehicle ends: a stall shows here);
* compute time of ``formation_command``: per vehicle-tick and per encounter-tick in the batches,
  and the latency of one unbatched tick (one vehicle; the 8-vehicle delta) with two obstacles.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

import flowswarm_lab.rivals  # noqa: F401  (registers the rival laws with the guidance core)
from companion.config import CONFIG_DIR, ConfigError, load_yaml
from companion.guidance import avoidance
from companion.guidance.flow import ObstacleSet
from companion.guidance.law import Formation, LawGains, formation_command
from companion.guidance.reference import FormationState, trajectory_from_dict
from companion.guidance.tracking import ObstacleTracker, TrackerConfig
from companion.guidance.vrb import as_edge_array, edge_lengths
from companion.scenario import load_formation, load_scenario
from sim_bridge.pointmass import PointMassSwarm
from sim_bridge.world import ellipsoid_surface_distance, in_sensing_region

MODEL_NOTE = (
    "point mass (sim_bridge.pointmass.PointMassSwarm: m r'' = f_cmd - m g, zero-order hold), "
    "the paper's vehicle model for its avoidance studies"
)
_VEHICLE_ALLOWANCE_M = 10.0  # how far a vehicle may stray from its reference, for the cell check


# ================================================================================================
# Configuration
# ================================================================================================


def _pair(d: dict[str, Any], key: str, where: str) -> tuple[float, float]:
    v = d[key]
    if not (isinstance(v, Sequence) and len(v) == 2 and float(v[0]) <= float(v[1])):
        raise ConfigError(f"{where}.{key}: expected [lo, hi] with lo <= hi, got {v!r}")
    return float(v[0]), float(v[1])


@dataclass(frozen=True)
class CampaignConfig:
    """The campaign file as data (see ``configs/campaign.yaml`` for the meaning of each key)."""

    name: str
    scenario: str
    seed: int
    encounters: int
    duration_s: float
    dt_s: float
    speed_mps: float
    altitude_m: float
    formation_fraction: float
    formation_shape: str
    grid_spacing_m: float
    chunk_encounters: int
    workers: int
    obstacle_count: tuple[int, int]
    obstacle_speed_mps: tuple[float, float]
    elevation_deg: tuple[float, float]
    miss_distance_m: tuple[float, float]
    encounter_time_s: tuple[float, float]
    radius_m: tuple[float, float]
    ellipsoid_fraction: float
    semi_axis_ratio: tuple[float, float]
    start_margin_m: float
    max_tries: int
    sensing_rate_hz: float
    noise_std_m: tuple[float, float]
    tracker: str
    reform_threshold_m: float
    encounter_end_margin_m: float
    example: str | int
    named_cases: tuple[dict[str, Any], ...]
    raw: dict[str, Any] = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> CampaignConfig:
        w = "campaign"
        ob = d.get("obstacles") or {}
        se = d.get("sensing") or {}
        me = d.get("metrics") or {}
        ref = d.get("reference") or {}
        lo, hi = _pair(ob, "count", f"{w}.obstacles")
        cfg = cls(
            name=str(d.get("name", "campaign")),
            scenario=str(d.get("scenario", "paper_delta_obstacles")),
            seed=int(d.get("seed", 0)),
            encounters=int(d.get("encounters", 1000)),
            duration_s=float(d.get("duration_s", 25.0)),
            dt_s=float(d.get("dt_s", 0.02)),
            speed_mps=float(ref.get("speed_mps", 1.5)),
            altitude_m=float(ref.get("altitude_m", 20.0)),
            formation_fraction=float(d.get("formation_fraction", 0.3)),
            formation_shape=str(d.get("formation_shape", "delta8")),
            grid_spacing_m=float(d.get("grid_spacing_m", 200.0)),
            chunk_encounters=int(d.get("chunk_encounters", 16)),
            workers=int(d.get("workers", 2)),
            obstacle_count=(int(lo), int(hi)),
            obstacle_speed_mps=_pair(ob, "speed_mps", f"{w}.obstacles"),
            elevation_deg=_pair(ob, "elevation_deg", f"{w}.obstacles"),
            miss_distance_m=_pair(ob, "miss_distance_m", f"{w}.obstacles"),
            encounter_time_s=_pair(ob, "encounter_time_s", f"{w}.obstacles"),
            radius_m=_pair(ob, "radius_m", f"{w}.obstacles"),
            ellipsoid_fraction=float(ob.get("ellipsoid_fraction", 0.5)),
            semi_axis_ratio=_pair(ob, "semi_axis_ratio", f"{w}.obstacles"),
            start_margin_m=float(ob.get("start_margin_m", 1.0)),
            max_tries=int(ob.get("max_tries", 500)),
            sensing_rate_hz=float(se.get("rate_hz", 20.0)),
            noise_std_m=_pair(se, "noise_std_m", f"{w}.sensing"),
            tracker=str(se.get("tracker", "vectorised")),
            reform_threshold_m=float(me.get("reform_threshold_m", 0.15)),
            encounter_end_margin_m=float(me.get("encounter_end_margin_m", 1.0)),
            example=d.get("example", "formation"),
            named_cases=tuple(d.get("named_cases") or ()),
            raw=d,
        )
        if cfg.tracker not in ("vectorised", "companion"):
            raise ConfigError(
                f"{w}.sensing.tracker must be vectorised | companion: {cfg.tracker!r}"
            )
        if not (cfg.dt_s > 0 and cfg.duration_s > cfg.encounter_time_s[1] and cfg.speed_mps > 0):
            raise ConfigError(f"{w}: need dt_s > 0, duration_s > encounter times, speed_mps > 0")
        if not 1 <= cfg.obstacle_count[0] <= cfg.obstacle_count[1]:
            raise ConfigError(f"{w}.obstacles.count: need 1 <= lo <= hi")
        if cfg.radius_m[0] <= 0 or cfg.semi_axis_ratio[0] <= 0 or cfg.semi_axis_ratio[1] > 1:
            raise ConfigError(f"{w}.obstacles: radius_m > 0 and 0 < semi_axis_ratio <= 1")
        return cfg

    @property
    def steps(self) -> int:
        return int(round(self.duration_s / self.dt_s))


@dataclass(frozen=True)
class Setup:
    """What the campaign takes from its scenario: gains, vehicle mass, sensing cylinder."""

    gains: LawGains
    mass_kg: float
    gravity_mps2: float
    vehicle_radius_m: float
    formation_slots_m: np.ndarray  # (8, 3) formation frame, centroid 0
    formation_edges: np.ndarray  # (3N-6, 2)
    formation_lengths: np.ndarray

    @property
    def sensing_radius_m(self) -> float:
        return self.gains.sensing_radius_m

    @property
    def sensing_half_height_m(self) -> float:
        return self.gains.sensing_half_height_m

    @classmethod
    def from_config(cls, cfg: CampaignConfig) -> Setup:
        sc = load_scenario(cfg.scenario)
        slots = load_formation(cfg.formation_shape)
        form = Formation.from_slots(slots)
        return cls(
            gains=sc.guidance,
            mass_kg=sc.vehicle.mass_kg,
            gravity_mps2=sc.vehicle.gravity_mps2,
            vehicle_radius_m=sc.vehicle.radius_m,
            formation_slots_m=slots,
            formation_edges=form.edges,
            formation_lengths=form.lengths,
        )


def load_campaign(config: dict[str, Any] | str | Path) -> CampaignConfig:
    if isinstance(config, dict):
        return CampaignConfig.from_dict(config)
    p = Path(config)
    if not p.suffix:
        p = CONFIG_DIR / f"{p.name}.yaml"
    return CampaignConfig.from_dict(load_yaml(p))


# ================================================================================================
# Encounters
# ================================================================================================


@dataclass(frozen=True)
class ObstaclePlan:
    """One obstacle of an encounter, in the encounter's frame (reference centre at
    ``[speed t, 0, altitude]``), moving at constant velocity."""

    shape: str  # "sphere" | "ellipsoid"
    semi_axes_m: np.ndarray  # (3,) physical; a sphere has three equal ones
    rotation: np.ndarray  # (3, 3) body -> ENU
    position_m: np.ndarray  # (3,) at t = 0
    velocity_mps: np.ndarray  # (3,)
    target: int  # the vehicle it is aimed at (index in the encounter)
    encounter_time_s: float
    miss_distance_m: float

    @property
    def bounding_radius_m(self) -> float:
        return float(np.max(self.semi_axes_m))

    def to_dict(self) -> dict[str, Any]:
        return {
            "shape": self.shape,
            "semi_axes_m": self.semi_axes_m.tolist(),
            "rotation": self.rotation.tolist(),
            "position_m": self.position_m.tolist(),
            "velocity_mps": self.velocity_mps.tolist(),
            "speed_mps": float(np.linalg.norm(self.velocity_mps)),
            "target": self.target,
            "encounter_time_s": self.encounter_time_s,
            "miss_distance_m": self.miss_distance_m,
        }


@dataclass(frozen=True)
class Encounter:
    """One encounter: the vehicles' slots (relative to the reference centre) and the obstacles."""

    index: int  # position in the campaign (named cases first)
    name: str  # "random" or the named case
    seed: int
    kind: str  # "single" | "formation"
    slots_m: np.ndarray  # (n, 3)
    edges: np.ndarray  # (e, 2) rigid graph over the encounter's vehicles
    lengths_m: np.ndarray  # (e,)
    noise_std_m: float
    obstacles: tuple[ObstaclePlan, ...]
    rejections: int = 0

    @property
    def n_vehicles(self) -> int:
        return int(self.slots_m.shape[0])

    def to_dict(self) -> dict[str, Any]:
        return {
            "index": self.index,
            "name": self.name,
            "seed": self.seed,
            "kind": self.kind,
            "n_vehicles": self.n_vehicles,
            "noise_std_m": self.noise_std_m,
            "rejections": self.rejections,
            "obstacles": [o.to_dict() for o in self.obstacles],
        }


def encounter_seed(master_seed: int, draw: int) -> int:
    """The seed of the ``draw``-th random encounter of a campaign with ``master_seed``:
    ``SeedSequence([master_seed, draw])``'s first 64-bit word (prefix-stable: the first k
    encounters do not depend on how many are drawn)."""
    ss = np.random.SeedSequence([int(master_seed), int(draw)])
    return int(ss.generate_state(1, np.uint64)[0])


def closest_approach(
    p0: np.ndarray, v: np.ndarray, q0: np.ndarray, u: np.ndarray
) -> tuple[float, float]:
    """Time and distance of closest approach (over all t) of ``p0 + v t`` to ``q0 + u t``."""
    d0 = np.asarray(p0, float) - np.asarray(q0, float)
    w = np.asarray(v, float) - np.asarray(u, float)
    ww = float(w @ w)
    t = -float(d0 @ w) / ww if ww > 0.0 else 0.0
    return t, float(np.linalg.norm(d0 + w * t))


def _direction(azimuth_rad: float, elevation_rad: float) -> np.ndarray:
    ce = math.cos(elevation_rad)
    return np.array(
        [ce * math.cos(azimuth_rad), ce * math.sin(azimuth_rad), math.sin(elevation_rad)]
    )


def _perpendicular(w: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Unit vector of ``u`` with its component along ``w`` removed (``w != 0``)."""
    wh = w / np.linalg.norm(w)
    n = u - (u @ wh) * wh
    nn = np.linalg.norm(n)
    if nn < 1e-9:  # u parallel to w: any perpendicular
        n = np.cross(wh, [0.0, 0.0, 1.0])
        if np.linalg.norm(n) < 1e-9:
            n = np.cross(wh, [1.0, 0.0, 0.0])
        nn = np.linalg.norm(n)
    return n / nn


def _ref_velocity(cfg: CampaignConfig) -> np.ndarray:
    return np.array([cfg.speed_mps, 0.0, 0.0])


def _vehicle_starts(cfg: CampaignConfig, slots: np.ndarray) -> np.ndarray:
    return slots + np.array([0.0, 0.0, cfg.altitude_m])


def place_obstacle(
    target_start_m: np.ndarray,
    reference_velocity_mps: np.ndarray,
    obstacle_velocity_mps: np.ndarray,
    encounter_time_s: float,
    miss_vector_m: np.ndarray,
) -> np.ndarray:
    """Start position of an obstacle that, flying straight, is at ``miss_vector_m`` from the
    target's straight path position at ``encounter_time_s`` (closest there when the miss vector
    is perpendicular to the relative velocity)."""
    at_te = target_start_m + reference_velocity_mps * encounter_time_s + miss_vector_m
    return at_te - obstacle_velocity_mps * encounter_time_s


def _plan(
    cfg: CampaignConfig,
    starts: np.ndarray,
    target: int,
    shape: str,
    semi_axes: np.ndarray,
    rotation: np.ndarray,
    velocity: np.ndarray,
    t_e: float,
    miss: float,
    miss_hint: np.ndarray,
) -> ObstaclePlan | None:
    u = _ref_velocity(cfg)
    w = velocity - u
    if np.linalg.norm(w) < 1e-6:
        return None  # never closes
    n = _perpendicular(w, miss_hint)
    p0 = place_obstacle(starts[target], u, velocity, t_e, miss * n)
    return ObstaclePlan(shape, semi_axes, rotation, p0, velocity, target, t_e, miss)


def _acceptable(
    cfg: CampaignConfig, setup: Setup, starts: np.ndarray, ob: ObstaclePlan, others: list
) -> bool:
    """The rejection tests of the module docstring."""
    b = ob.bounding_radius_m
    seen = in_sensing_region(
        starts,
        ob.position_m[None, :],
        np.array([b + cfg.start_margin_m]),
        setup.sensing_radius_m,
        setup.sensing_half_height_m,
    )
    if seen.any():
        return False
    T = cfg.duration_s
    for o in others:  # bodies never overlap during the run
        t, _ = closest_approach(ob.position_m, ob.velocity_mps, o.position_m, o.velocity_mps)
        t = min(max(t, 0.0), T)
        d = (ob.position_m + ob.velocity_mps * t) - (o.position_m + o.velocity_mps * t)
        if np.linalg.norm(d) <= b + o.bounding_radius_m:
            return False
    return _cell_reach(cfg, setup, ob, starts) is not None


def _cell_reach(
    cfg: CampaignConfig, setup: Setup, ob: ObstaclePlan, starts: np.ndarray
) -> float | None:
    """Max horizontal (inf-norm) distance of the obstacle from its cell centre over the run, or
    None if a vehicle of a neighbouring cell could then sense it."""
    T = cfg.duration_s
    centre = np.array([0.5 * cfg.speed_mps * T, 0.0])
    ends = np.stack([ob.position_m, ob.position_m + ob.velocity_mps * T])[:, :2]
    h_o = float(np.abs(ends - centre).max())  # a segment stays in the square of its endpoints
    h_v = 0.5 * cfg.speed_mps * T + float(np.abs(starts[:, :2]).max()) + _VEHICLE_ALLOWANCE_M
    if h_o + ob.bounding_radius_m + setup.sensing_radius_m >= cfg.grid_spacing_m - h_v:
        return None
    return h_o


def _formation_arrays(setup: Setup, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if kind == "formation":
        return setup.formation_slots_m, setup.formation_edges, setup.formation_lengths
    return np.zeros((1, 3)), np.zeros((0, 2), dtype=np.intp), np.zeros(0)


def generate_encounter(cfg: CampaignConfig, setup: Setup, index: int, seed: int) -> Encounter:
    """A random encounter from ``seed`` (everything drawn from ``default_rng(seed)``)."""
    rng = np.random.default_rng(seed)
    kind = "formation" if rng.random() < cfg.formation_fraction else "single"
    slots, edges, lengths = _formation_arrays(setup, kind)
    starts = _vehicle_starts(cfg, slots)
    noise = float(rng.uniform(*cfg.noise_std_m))
    count = int(rng.integers(cfg.obstacle_count[0], cfg.obstacle_count[1] + 1))
    plans: list[ObstaclePlan] = []
    rejections = 0
    for _ in range(count):
        for _try in range(cfg.max_tries):
            target = int(rng.integers(slots.shape[0]))
            radius = float(rng.uniform(*cfg.radius_m))
            if rng.random() < cfg.ellipsoid_fraction:
                shape = "ellipsoid"
                axes = radius * np.array([1.0, *rng.uniform(*cfg.semi_axis_ratio, size=2)])
                rot = Rotation.random(random_state=rng).as_matrix()
            else:
                shape, axes, rot = "sphere", np.full(3, radius), np.eye(3)
            speed = float(rng.uniform(*cfg.obstacle_speed_mps))
            az = float(rng.uniform(0.0, 2.0 * math.pi))
            el = math.radians(float(rng.uniform(*cfg.elevation_deg)))
            t_e = float(rng.uniform(*cfg.encounter_time_s))
            miss = float(rng.uniform(*cfg.miss_distance_m))
            hint = rng.normal(size=3)
            ob = _plan(
                cfg, starts, target, shape, axes, rot, speed * _direction(az, el), t_e, miss, hint
            )
            if ob is not None and _acceptable(cfg, setup, starts, ob, plans):
                plans.append(ob)
                break
            rejections += 1
        else:
            raise RuntimeError(
                f"encounter {index} (seed {seed}): no acceptable obstacle in {cfg.max_tries} tries"
            )
    return Encounter(
        index, "random", seed, kind, slots, edges, lengths, noise, tuple(plans), rejections
    )


def named_encounter(cfg: CampaignConfig, setup: Setup, index: int, spec: dict) -> Encounter:
    """A named case of the campaign file (fixed geometry; its own noise seed)."""
    kind = str(spec.get("kind", "single"))
    slots, edges, lengths = _formation_arrays(setup, kind)
    starts = _vehicle_starts(cfg, slots)
    plans: list[ObstaclePlan] = []
    for k, o in enumerate(spec["obstacles"]):
        shape = str(o.get("shape", "sphere"))
        if shape == "sphere":
            axes, rot = np.full(3, float(o["radius_m"])), np.eye(3)
        else:
            axes = np.asarray(o["semi_axes_m"], float)
            rot = Rotation.from_euler(
                "ZYX", o.get("yaw_pitch_roll_deg", [0, 0, 0]), degrees=True
            ).as_matrix()
        vel = float(o["speed_mps"]) * _direction(
            math.radians(float(o.get("azimuth_deg", 0.0))),
            math.radians(float(o.get("elevation_deg", 0.0))),
        )
        hint = np.asarray(o.get("miss_direction", [0.0, 1.0, 0.0]), float)
        ob = _plan(
            cfg,
            starts,
            int(o.get("target", 0)),
            shape,
            axes,
            rot,
            vel,
            float(o["encounter_time_s"]),
            float(o.get("miss_distance_m", 0.0)),
            hint,
        )
        if ob is None or not _acceptable(cfg, setup, starts, ob, plans):
            raise ConfigError(
                f"named case {spec.get('name')!r}, obstacle {k}: not acceptable "
                "(starts inside the sensing region, overlaps, or never closes)"
            )
        plans.append(ob)
    return Encounter(
        index,
        str(spec["name"]),
        int(spec.get("seed", 0)),
        kind,
        slots,
        edges,
        lengths,
        float(spec.get("noise_std_m", 0.0)),
        tuple(plans),
    )


def campaign_encounters(
    cfg: CampaignConfig, setup: Setup, n_random: int, seed: int
) -> list[Encounter]:
    """The named cases (first) and ``n_random`` random encounters of master seed ``seed``."""
    out = [named_encounter(cfg, setup, i, s) for i, s in enumerate(cfg.named_cases)]
    base = len(out)
    out += [
        generate_encounter(cfg, setup, base + r, encounter_seed(seed, r)) for r in range(n_random)
    ]
    return out


def encounter_end_time(enc: Encounter, cfg: CampaignConfig, buffer_m: float) -> float:
    """When the encounter is over, in straight-line geometry (the same for every law): the last
    time an obstacle's bounding sphere plus ``buffer_m`` plus ``encounter_end_margin_m`` contains
    a reference slot; an obstacle that never comes that close counts at its encounter time."""
    u = _ref_velocity(cfg)
    starts = _vehicle_starts(cfg, enc.slots_m)
    t_end = 0.0
    for ob in enc.obstacles:
        rho = ob.bounding_radius_m + buffer_m + cfg.encounter_end_margin_m
        d0 = ob.position_m[None, :] - starts  # (n, 3)
        w = ob.velocity_mps - u
        ww = float(w @ w)
        t_ob = ob.encounter_time_s
        if ww > 0.0:
            b = d0 @ w
            disc = b * b - ww * (np.einsum("ij,ij->i", d0, d0) - rho * rho)
            if np.any(disc > 0.0):
                t_ob = max(
                    t_ob, float(((-b + np.sqrt(np.maximum(disc, 0.0)))[disc > 0]).max() / ww)
                )
        t_end = max(t_end, t_ob)
    return float(min(t_end, cfg.duration_s))


# ================================================================================================
# Metrics (pure; histories are (T, N, 3))
# ================================================================================================


def path_length(positions: np.ndarray) -> np.ndarray:
    """Length of each path, (N,), from positions (T, N, 3)."""
    return np.linalg.norm(np.diff(positions, axis=0), axis=-1).sum(axis=0)


def path_length_ratio(positions: np.ndarray, reference_positions: np.ndarray) -> float:
    """Flown path length over the reference path length, mean over the vehicles."""
    return float(np.mean(path_length(positions) / path_length(reference_positions)))


def rms_jerk(accelerations: np.ndarray, dt_s: float) -> float:
    """RMS of the jerk ``|a_{k+1} - a_k| / dt`` over ticks and vehicles, m/s^3; accelerations
    (T, N, 3) sampled every ``dt_s``."""
    j = np.diff(accelerations, axis=0) / dt_s
    return float(np.sqrt(np.mean(np.einsum("tnk,tnk->tn", j, j)))) if j.size else 0.0


def formation_rms_series(
    positions: np.ndarray, edges: np.ndarray, lengths: np.ndarray
) -> np.ndarray:
    """(T,) RMS of the rigid-graph distance errors at each sample (zeros without edges)."""
    e = as_edge_array(edges)
    if e.shape[0] == 0:
        return np.zeros(positions.shape[0])
    dist = np.linalg.norm(positions[:, e[:, 0]] - positions[:, e[:, 1]], axis=-1)
    return np.sqrt(np.mean((dist - lengths) ** 2, axis=1))


def min_separation(positions: np.ndarray) -> float:
    """Minimum over samples of the smallest vehicle-vehicle distance (inf for one vehicle)."""
    n = positions.shape[1]
    if n < 2:
        return float("inf")
    i, j = np.triu_indices(n, 1)
    return float(np.linalg.norm(positions[:, i] - positions[:, j], axis=-1).min())


def rms_after(t_s: np.ndarray, series: np.ndarray, t_from_s: float) -> float:
    """RMS over the samples at ``t >= t_from_s`` of ``series``."""
    sel = series[t_s >= t_from_s - 1e-9]
    return float(np.sqrt(np.mean(sel**2))) if sel.size else float("nan")


def reform_time(t_s: np.ndarray, series: np.ndarray, t_from_s: float, threshold: float) -> float:
    """Time from ``t_from_s`` until ``series`` is at or below ``threshold`` for good; 0 if it
    never exceeds it after ``t_from_s``; NaN if it still does at the last sample."""
    sel = t_s >= t_from_s - 1e-9
    above = np.flatnonzero(series[sel] > threshold)
    if above.size == 0:
        return 0.0
    ts = t_s[sel]
    if above[-1] == ts.size - 1:
        return float("nan")
    return float(ts[above[-1] + 1] - t_from_s)


# ================================================================================================
# Obstacle tracking
# ================================================================================================


class VectorTracker:
    """:class:`~companion.guidance.tracking.ObstacleTracker`'s filter, vectorised over every
    obstacle of a batch: per obstacle id one constant-velocity Kalman filter (predict
    ``x = F x, P = F P F^T + Q(dt)`` with ``Q`` the exact continuous white-acceleration
    discretisation, Joseph-form update, as filterpy does), a new track (velocity 0,
    ``initial_velocity_std_mps``) on the first detection and on one after more than
    ``coast_timeout_s`` without, tracks older than that left out. Detections always carry the
    true id (id association), so this is the tracker's whole behaviour; the products are written
    out in blocks (``H = [I 0]``), equal to ObstacleTracker's to round-off
    (``tests/test_campaign.py``).

    ``sigma_m`` (M,): each obstacle's measurement std (its encounter's; ``R = sigma^2 I``).
    """

    def __init__(self, sigma_m: np.ndarray, config: TrackerConfig | None = None):
        self.cfg = TrackerConfig() if config is None else config
        m = np.asarray(sigma_m).size
        self.r = np.asarray(sigma_m, float) ** 2
        self.x = np.zeros((m, 6))
        self.P = np.zeros((m, 6, 6))
        self.t_state = np.zeros(m)
        self.last = np.full(m, -np.inf)  # never detected: stale by construction
        self._eye3 = np.eye(3)

    def update(self, t_s: float, idx: np.ndarray, z: np.ndarray) -> None:
        """Absorb one detection ``z[k]`` (m) of obstacle ``idx[k]`` each (distinct), at ``t_s``
        (non-decreasing from call to call)."""
        if idx.size == 0:
            return
        fresh = t_s - self.last[idx] > self.cfg.coast_timeout_s
        if fresh.any():
            k = idx[fresh]
            self.x[k, :3] = z[fresh]
            self.x[k, 3:] = 0.0
            self.P[k] = 0.0
            self.P[k, :3, :3] = self.r[k][:, None, None] * self._eye3
            self.P[k, 3:, 3:] = self.cfg.initial_velocity_std_mps**2 * self._eye3
            self.t_state[k] = t_s
            self.last[k] = t_s
            if fresh.all():
                return
            k, zk = idx[~fresh], z[~fresh]
        else:
            k, zk = idx, z
        # Predict to t_s: F = [[I, dt I], [0, I]] (dt = 0 leaves x and P unchanged).
        dt = (t_s - self.t_state[k])[:, None, None]
        x, P = self.x[k], self.P[k]
        x[:, :3] += dt[:, :, 0] * x[:, 3:]
        a, b, c = P[:, :3, :3], P[:, :3, 3:], P[:, 3:, 3:]
        b_dc = b + dt * c
        a_new = a + dt * (b + b.transpose(0, 2, 1)) + dt * dt * c
        q, ad = self.cfg.accel_psd_m2ps3, np.abs(dt)
        P = np.concatenate(
            [
                np.concatenate(
                    [a_new + (q * ad**3 / 3.0) * self._eye3, b_dc + (q * ad**2 / 2.0) * self._eye3],
                    axis=2,
                ),
                np.concatenate(
                    [
                        b_dc.transpose(0, 2, 1) + (q * ad**2 / 2.0) * self._eye3,
                        c + (q * ad) * self._eye3,
                    ],
                    axis=2,
                ),
            ],
            axis=1,
        )
        # Update with z = H x + v: K = P H^T S^-1, P = (I - K H) P (I - K H)^T + K R K^T.
        r = self.r[k][:, None, None]
        gain = P[:, :, :3] @ np.linalg.inv(P[:, :3, :3] + r * self._eye3)  # (k, 6, 3)
        x += np.einsum("kij,kj->ki", gain, zk - x[:, :3])
        m_ = P - gain @ P[:, :3, :]  # (I - K H) P
        P = m_ - m_[:, :, :3] @ gain.transpose(0, 2, 1) + r * (gain @ gain.transpose(0, 2, 1))
        self.x[k], self.P[k] = x, P
        self.t_state[k] = t_s
        self.last[k] = t_s

    def estimates(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(ids, positions, velocities)`` of the live tracks predicted to ``t_s``."""
        live = np.flatnonzero(t_s - self.last <= self.cfg.coast_timeout_s)
        x = self.x[live]
        dt = (t_s - self.t_state[live])[:, None]
        return live, x[:, :3] + x[:, 3:] * dt, x[:, 3:].copy()


class CompanionTrackers:
    """One :class:`ObstacleTracker` per encounter (the companion's own class; slow)."""

    def __init__(self, sigma_m: np.ndarray, group: np.ndarray, axes: np.ndarray, rot: np.ndarray):
        self.group = group
        self.axes, self.rot = axes, rot
        self.trackers = {
            int(g): ObstacleTracker(TrackerConfig(measurement_std_m=float(sigma_m[group == g][0])))
            for g in np.unique(group)
        }

    def update(self, t_s: float, idx: np.ndarray, z: np.ndarray) -> None:
        for g in np.unique(self.group[idx]):
            sel = self.group[idx] == g
            k = idx[sel]
            self.trackers[int(g)].update(
                t_s, z[sel], ids=k, semi_axes=self.axes[k], rotations=self.rot[k]
            )

    def estimates(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        sets = [tr.tracks_at(t_s) for tr in self.trackers.values() if len(tr)]
        sets = [s for s in sets if len(s)]
        if not sets:
            return np.zeros(0, np.intp), np.zeros((0, 3)), np.zeros((0, 3))
        return (
            np.concatenate([s.ids for s in sets]).astype(np.intp),
            np.concatenate([s.positions for s in sets]),
            np.concatenate([s.velocities for s in sets]),
        )


# ================================================================================================
# Flying a batch
# ================================================================================================


class Batch:
    """A batch of encounters laid out on the grid as one swarm (see the module docstring)."""

    def __init__(self, encounters: Sequence[Encounter], cfg: CampaignConfig):
        self.encounters = list(encounters)
        e = len(self.encounters)
        cols = max(1, math.ceil(math.sqrt(e)))
        g = np.arange(e)
        self.offsets = cfg.grid_spacing_m * np.stack([g % cols, g // cols, 0 * g], axis=1).astype(
            float
        )
        slots, edges, veh_enc, obs_enc, plans = [], [], [], [], []
        self.veh_slices: list[slice] = []
        n0 = 0
        for k, enc in enumerate(self.encounters):
            slots.append(enc.slots_m + self.offsets[k])
            edges.append(np.asarray(enc.edges, dtype=np.intp).reshape(-1, 2) + n0)
            self.veh_slices.append(slice(n0, n0 + enc.n_vehicles))
            veh_enc += [k] * enc.n_vehicles
            obs_enc += [k] * len(enc.obstacles)
            plans += [(k, o) for o in enc.obstacles]
            n0 += enc.n_vehicles
        s = np.concatenate(slots)
        e_all = np.concatenate(edges)
        self.formation = Formation(s, e_all, edge_lengths(s, e_all))
        self.veh_enc = np.array(veh_enc, dtype=np.intp)
        self.obs_enc = np.array(obs_enc, dtype=np.intp)
        self.obs_p0 = np.array([o.position_m + self.offsets[k] for k, o in plans]).reshape(-1, 3)
        self.obs_v = np.array([o.velocity_mps for _, o in plans]).reshape(-1, 3)
        self.obs_axes = np.array([o.semi_axes_m for _, o in plans]).reshape(-1, 3)
        self.obs_rot = np.array([o.rotation for _, o in plans]).reshape(-1, 3, 3)
        self.obs_sphere = np.array([o.shape == "sphere" for _, o in plans], dtype=bool)
        self.obs_bound = self.obs_axes.max(axis=1)
        self.obs_sigma = np.array([self.encounters[k].noise_std_m for k, _ in plans])
        self.same = self.veh_enc[:, None] == self.obs_enc[None, :]  # (N, M)
        self.pair_v, self.pair_o = np.nonzero(self.same)
        self.pair_id = np.full(self.same.shape, -1, dtype=np.intp)
        self.pair_id[self.pair_v, self.pair_o] = np.arange(self.pair_v.size)

    @property
    def n(self) -> int:
        return self.formation.n

    def noise(self, n_sense: int) -> np.ndarray:
        """(n_sense, P, 3) detection noise of every same-encounter pair, each encounter's from its
        own stream ``default_rng([seed, 1])``, so every law sees the same realisation."""
        out = np.zeros((n_sense, self.pair_v.size, 3))
        for k, enc in enumerate(self.encounters):
            nv, no = enc.n_vehicles, len(enc.obstacles)
            draw = np.random.default_rng([enc.seed, 1]).standard_normal((n_sense, nv, no, 3))
            rows = self.pair_id[self.veh_slices[k]][:, self.obs_enc == k]  # (nv, no)
            out[:, rows.ravel()] = enc.noise_std_m * draw.reshape(n_sense, nv * no, 3)
        return out


_REF_CACHE: dict[tuple, list[FormationState]] = {}


def _references(cfg: CampaignConfig) -> list[FormationState]:
    key = (cfg.duration_s, cfg.dt_s, cfg.speed_mps, cfg.altitude_m)
    if key not in _REF_CACHE:
        traj = trajectory_from_dict(
            {
                "kind": "line",
                "start_m": [0.0, 0.0, cfg.altitude_m],
                "velocity_mps": [cfg.speed_mps, 0.0, 0.0],
            }
        )
        ts = np.arange(cfg.steps + 1) * cfg.dt_s
        allt = traj(ts)
        names = [f.name for f in dataclasses.fields(FormationState)]
        _REF_CACHE[key] = [
            FormationState(**{n: getattr(allt, n)[k] for n in names}) for k in range(ts.size)
        ]
    return _REF_CACHE[key]


def _sense_ticks(cfg: CampaignConfig) -> np.ndarray:
    """Ticks with a sensing instant (the batch runner's schedule: first tick at or after each
    multiple of the sensing period)."""
    period = 1.0 / cfg.sensing_rate_hz
    nxt, out = 0.0, []
    for k in range(cfg.steps + 1):
        if k * cfg.dt_s + 1e-9 >= nxt:
            nxt += period
            out.append(k)
    return np.array(out, dtype=np.intp)


def batch_clearance(
    batch: Batch, positions: np.ndarray, t_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per encounter of ``batch``: the minimum over samples, vehicles and obstacles of the signed
    distance from a vehicle centre to an obstacle's physical surface (exact,
    :func:`sim_bridge.world.ellipsoid_surface_distance`), its time, and the first time it is
    negative (NaN: never). ``positions`` (T, N, 3) at times ``t_s`` (T,).

    Spheres are exact in closed form. For an ellipsoid ``|d| - b_max <= dist <= |d| - b_min``
    (bounding and inscribed spheres), so the exact distance is computed only at the samples where
    the lower bound is below the pair's smallest upper bound or below zero: elsewhere it can be
    neither the minimum nor a collision."""
    pv, po = batch.pair_v, batch.pair_o
    n_enc = len(batch.encounters)
    if pv.size == 0:
        return np.full(n_enc, np.inf), np.zeros(n_enc), np.full(n_enc, np.nan)
    truth = batch.obs_p0[None, po] + batch.obs_v[None, po] * t_s[:, None, None]
    d = positions[:, pv] - truth  # (T, P, 3)
    dist = np.sqrt(np.einsum("tpk,tpk->tp", d, d))
    cl = dist - batch.obs_bound[po]  # exact for spheres, a lower bound for ellipsoids
    ell = np.flatnonzero(~batch.obs_sphere[po])
    if ell.size:
        lb = cl[:, ell]
        ub = dist[:, ell] - batch.obs_axes[po[ell]].min(axis=1)
        ti, pj = np.nonzero((lb < ub.min(axis=0)) | (lb < 0.0))
        p = ell[pj]
        body = np.einsum("cji,cj->ci", batch.obs_rot[po[p]], d[ti, p])
        cl[ti, p] = ellipsoid_surface_distance(body, batch.obs_axes[po[p]])
    p_enc = batch.veh_enc[pv]
    enc_min = np.full(n_enc, np.inf)
    enc_tmin = np.zeros(n_enc)
    enc_hit = np.full(n_enc, np.nan)
    for k in range(n_enc):
        c = cl[:, p_enc == k].min(axis=1)  # (T,)
        j = int(np.argmin(c))
        enc_min[k], enc_tmin[k] = c[j], t_s[j]
        neg = np.flatnonzero(c < 0.0)
        if neg.size:
            enc_hit[k] = t_s[neg[0]]
    return enc_min, enc_tmin, enc_hit


def fly_batch(
    batch: Batch,
    law: str,
    cfg: CampaignConfig,
    setup: Setup,
    keep: Iterable[int] = (),
) -> dict[str, Any]:
    """Fly every encounter of ``batch`` with avoidance law ``law``; per-encounter results, the
    law's compute time and the decimated trajectories of the encounters in ``keep`` (indices)."""
    gains = dataclasses.replace(setup.gains, avoidance=law)
    dt, steps = cfg.dt_s, cfg.steps
    refs = _references(cfg)
    form = batch.formation
    n = batch.n
    masses = np.full(n, setup.mass_kg)
    g = setup.gravity_mps2
    r_d0 = refs[0].position + form.slots_local_m
    swarm = PointMassSwarm(r_d0.copy(), np.tile(refs[0].velocity, (n, 1)), masses, g)
    sense_k = _sense_ticks(cfg)
    is_sense = np.full(steps + 1, -1, dtype=np.intp)
    is_sense[sense_k] = np.arange(sense_k.size)
    noise = batch.noise(sense_k.size)
    if cfg.tracker == "vectorised":
        tracker: VectorTracker | CompanionTrackers = VectorTracker(
            np.maximum(batch.obs_sigma, 1e-3)
        )
    else:
        tracker = CompanionTrackers(
            np.maximum(batch.obs_sigma, 1e-3), batch.obs_enc, batch.obs_axes, batch.obs_rot
        )
    m_all = batch.obs_p0.shape[0]
    empty = ObstacleSet.empty()
    pos_hist = np.zeros((steps + 1, n, 3))
    rd_hist = np.zeros((steps + 1, n, 3))
    acc_hist = np.zeros((steps, n, 3))
    state = None
    fc_time = 0.0
    t_wall = time.perf_counter()
    for k in range(steps + 1):
        t = k * dt
        pos, vel = swarm.position_m, swarm.velocity_mps
        truth = batch.obs_p0 + batch.obs_v * t
        s = is_sense[k]
        if s >= 0 and m_all:
            seen = batch.same & in_sensing_region(
                pos, truth, batch.obs_bound, setup.sensing_radius_m, setup.sensing_half_height_m
            )
            sv, so = np.nonzero(seen)
            if sv.size:
                # The companion's fusion: one update per tick, the detections of one id averaged.
                z = truth[so] + noise[s, batch.pair_id[sv, so]]
                cnt = np.bincount(so, minlength=m_all)
                zs = np.stack([np.bincount(so, z[:, c], minlength=m_all) for c in range(3)], 1)
                ids = np.flatnonzero(cnt)
                tracker.update(t, ids, zs[ids] / cnt[ids, None])
        ids, op, ov = tracker.estimates(t) if m_all else (np.zeros(0, np.intp), None, None)
        if ids.size:
            obstacles = ObstacleSet(
                position=op,
                velocity=ov,
                semi_axes=batch.obs_axes[ids],
                rotation=batch.obs_rot[ids],
                is_sphere=batch.obs_sphere[ids],
                ids=ids,
            )
        else:
            obstacles = empty
        t0 = time.perf_counter()
        out = formation_command(refs[k], pos, vel, masses, form, obstacles, gains, g, state, dt)
        fc_time += time.perf_counter() - t0
        state = out.state
        pos_hist[k] = pos
        rd_hist[k] = out.r_d
        if k == steps:
            break
        acc = out.f_cmd / masses[:, None]
        acc[:, 2] -= g
        acc_hist[k] = acc
        swarm.step(out.f_cmd, dt)
    wall = time.perf_counter() - t_wall
    t_s = np.arange(steps + 1) * dt
    enc_min, enc_tmin, enc_hit = batch_clearance(batch, pos_hist, t_s)
    results = []
    keep = set(keep)
    traj_out: dict[int, dict[str, Any]] = {}
    dec = max(1, int(round(0.1 / dt)))
    for k, enc in enumerate(batch.encounters):
        sl = batch.veh_slices[k]
        results.append(
            _encounter_metrics(
                enc,
                cfg,
                setup,
                t_s,
                pos_hist[:, sl],
                rd_hist[:, sl],
                acc_hist[:, sl],
                float(enc_min[k]),
                float(enc_tmin[k]),
                float(enc_hit[k]),
            )
        )
        if enc.index in keep:
            traj_out[enc.index] = {
                "t_s": t_s[::dec],
                "position_m": pos_hist[::dec, sl] - batch.offsets[k],
                "reference_m": rd_hist[::dec, sl] - batch.offsets[k],
            }
    return {
        "law": law,
        "results": results,
        "fc_time_s": fc_time,
        "vehicle_ticks": n * (steps + 1),
        "encounter_ticks": len(batch.encounters) * (steps + 1),
        "wall_s": wall,
        "trajectories": traj_out,
    }


def _encounter_metrics(
    enc: Encounter,
    cfg: CampaignConfig,
    setup: Setup,
    t_s: np.ndarray,
    pos: np.ndarray,
    ref: np.ndarray,
    acc: np.ndarray,
    min_clearance_m: float,
    min_clearance_time_s: float,
    collision_time_s: float,
) -> dict[str, Any]:
    res: dict[str, Any] = {
        "index": enc.index,
        "collided": bool(math.isfinite(collision_time_s)),
        "collision_time_s": collision_time_s if math.isfinite(collision_time_s) else None,
        "min_clearance_m": min_clearance_m,
        "min_clearance_time_s": min_clearance_time_s,
        "path_ratio": path_length_ratio(pos, ref),
        "rms_jerk_mps3": rms_jerk(acc, cfg.dt_s),
        "final_slot_error_m": float(np.linalg.norm(pos[-1] - ref[-1], axis=1).mean()),
        "max_slot_error_m": float(np.linalg.norm(pos - ref, axis=2).max()),
    }
    if enc.kind == "formation":
        t_end = encounter_end_time(enc, cfg, setup.gains.buffer_m)
        series = formation_rms_series(pos, enc.edges, enc.lengths_m)
        sep = min_separation(pos)
        res |= {
            "encounter_end_s": t_end,
            "min_separation_m": sep,
            "vehicle_contact": bool(sep < 2.0 * setup.vehicle_radius_m),
            "formation_rms_after_m": rms_after(t_s, series, t_end),
            "reform_time_s": reform_time(t_s, series, t_end, cfg.reform_threshold_m),
        }
    return res


# ================================================================================================
# Campaign
# ================================================================================================

METRICS: tuple[str, ...] = (
    "n_encounters",
    "collisions",
    "collision_rate",
    "min_clearance_p1_m",
    "min_clearance_p5_m",
    "min_clearance_median_m",
    "min_separation_min_m",
    "min_separation_p5_m",
    "min_separation_median_m",
    "vehicle_contacts",
    "path_ratio_median",
    "path_ratio_p95",
    "rms_jerk_median_mps3",
    "rms_jerk_p95_mps3",
    "formation_rms_after_median_m",
    "formation_rms_after_p95_m",
    "reform_time_median_s",
    "reform_time_p95_s",
    "reformed_fraction",
    "final_slot_error_median_m",
    "final_slot_error_p95_m",
    "us_per_vehicle_tick",
    "us_per_encounter_tick",
    "latency_single_us",
    "latency_formation8_us",
)


def _pct(x: list[float], q: float) -> float | None:
    a = np.asarray([v for v in x if v is not None], float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else None


def _subset_metrics(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    form = [r for r in rows if "min_separation_m" in r]
    col = sum(r["collided"] for r in rows)
    cl = [r["min_clearance_m"] for r in rows]
    sep = [r["min_separation_m"] for r in form]
    rt = [r["reform_time_s"] for r in form]
    out = {
        "n_encounters": n,
        "collisions": int(col),
        "collision_rate": col / n if n else None,
        "min_clearance_p1_m": _pct(cl, 1),
        "min_clearance_p5_m": _pct(cl, 5),
        "min_clearance_median_m": _pct(cl, 50),
        "min_separation_min_m": min(sep) if sep else None,
        "min_separation_p5_m": _pct(sep, 5),
        "min_separation_median_m": _pct(sep, 50),
        "vehicle_contacts": sum(r["vehicle_contact"] for r in form) if form else None,
        "path_ratio_median": _pct([r["path_ratio"] for r in rows], 50),
        "path_ratio_p95": _pct([r["path_ratio"] for r in rows], 95),
        "rms_jerk_median_mps3": _pct([r["rms_jerk_mps3"] for r in rows], 50),
        "rms_jerk_p95_mps3": _pct([r["rms_jerk_mps3"] for r in rows], 95),
        "formation_rms_after_median_m": _pct([r["formation_rms_after_m"] for r in form], 50),
        "formation_rms_after_p95_m": _pct([r["formation_rms_after_m"] for r in form], 95),
        "reform_time_median_s": _pct(rt, 50),
        "reform_time_p95_s": _pct(rt, 95),
        "reformed_fraction": (
            float(np.mean([v is not None and math.isfinite(v) for v in rt])) if form else None
        ),
        "final_slot_error_median_m": _pct([r["final_slot_error_m"] for r in rows], 50),
        "final_slot_error_p95_m": _pct([r["final_slot_error_m"] for r in rows], 95),
    }
    return out


def tick_latency(
    gains: LawGains, law: str, setup: Setup, n_vehicles: int, calls: int = 40
) -> float:
    """Seconds per unbatched ``formation_command`` call: one vehicle or the delta, two obstacles
    in sensing range (a sphere coming head-on, an ellipsoid crossing); best of 5 loops."""
    g = dataclasses.replace(gains, avoidance=law)
    kind = "single" if n_vehicles == 1 else "formation"
    slots, edges, lengths = _formation_arrays(setup, kind)
    form = Formation(slots, edges, lengths)
    ref = trajectory_from_dict(
        {"kind": "line", "start_m": [0, 0, 20], "velocity_mps": [1.5, 0, 0]}
    )(0.0)
    pos = ref.position + slots
    vel = np.tile(ref.velocity, (slots.shape[0], 1))
    obs = ObstacleSet(
        position=[[10.0, 0.3, 20.0], [8.0, -4.0, 20.2]],
        velocity=[[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        semi_axes=[[1.0, 1.0, 1.0], [1.5, 0.8, 0.6]],
        rotation=[np.eye(3), Rotation.from_euler("z", 30, degrees=True).as_matrix()],
        is_sphere=[True, False],
    )
    m = np.full(slots.shape[0], setup.mass_kg)
    best = float("inf")
    for _ in range(5):
        st = None
        t0 = time.perf_counter()
        for _k in range(calls):
            st = formation_command(
                ref, pos, vel, m, form, obs, g, setup.gravity_mps2, st, 0.02
            ).state
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def _worker_task(args: tuple) -> dict[str, Any]:
    law, chunk_id, encounters, cfg, setup, keep = args
    out = fly_batch(Batch(encounters, cfg), law, cfg, setup, keep)
    out["chunk"] = chunk_id
    return out


def _progress(done: int, total: int, t0: float, note: str) -> None:
    el = time.perf_counter() - t0
    eta = el / done * (total - done) if done else float("nan")
    sys.stderr.write(
        f"\r  campaign: {done}/{total} batches ({note}), {el:5.0f} s elapsed, ~{eta:4.0f} s left   "
    )
    sys.stderr.flush()


def _example_index(cfg: CampaignConfig, encounters: list[Encounter]) -> int:
    if isinstance(cfg.example, int):
        return cfg.example
    rnd = [e for e in encounters if e.name == "random"] or encounters
    want = str(cfg.example)
    for e in rnd:
        if e.kind == want and (want == "single" or len(e.obstacles) >= 2):
            return e.index
    return rnd[0].index


def run_campaign(
    config: dict[str, Any] | Path | str,
    n_encounters: int | None = None,
    workers: int = 1,
    seed: int | None = None,
    laws: Sequence[str] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Fly the campaign; returns ``{"config", "laws", "encounters", "results", "summary",
    "trajectories", "timing"}``. ``results[law]`` lists the per-encounter metrics in encounter
    order; ``summary`` the per-law tables (``subsets`` all / single / formation, ``named``,
    ``compute``). ``n_encounters``/``seed`` override the file's; ``laws`` defaults to every law
    of :data:`AVOIDANCE_LAWS` at call time."""
    t_start = time.perf_counter()
    cfg = load_campaign(config)
    if n_encounters is not None:
        cfg = dataclasses.replace(cfg, encounters=int(n_encounters))
    if seed is not None:
        cfg = dataclasses.replace(cfg, seed=int(seed))
    laws = tuple(avoidance.AVOIDANCE_LAWS if laws is None else laws)
    for law in laws:
        if law not in avoidance.AVOIDANCE_LAWS:
            raise ValueError(f"unknown law {law!r} (known: {', '.join(avoidance.AVOIDANCE_LAWS)})")
    setup = Setup.from_config(cfg)
    encounters = campaign_encounters(cfg, setup, cfg.encounters, cfg.seed)
    t_gen = time.perf_counter() - t_start
    example = _example_index(cfg, encounters)
    keep = {example} | {e.index for e in encounters if e.name != "random"}
    ce = max(1, cfg.chunk_encounters)
    chunks = [encounters[i : i + ce] for i in range(0, len(encounters), ce)]
    tasks = [
        (law, c, chunk, cfg, setup, sorted(keep & {e.index for e in chunk}))
        for c, chunk in enumerate(chunks)
        for law in laws
    ]
    outs: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    if workers <= 1:
        for k, task in enumerate(tasks):
            outs.append(_worker_task(task))
            if progress:
                _progress(k + 1, len(tasks), t0, task[0])
    else:
        import multiprocessing as mp

        saved = {
            v: os.environ.get(v)
            for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
        }
        for v in saved:
            os.environ[v] = "1"  # one BLAS thread per worker (spawned children read it)
        try:
            with mp.get_context("spawn").Pool(workers) as pool:
                for k, out in enumerate(pool.imap_unordered(_worker_task, tasks)):
                    outs.append(out)
                    if progress:
                        _progress(k + 1, len(tasks), t0, out["law"])
        finally:
            for v, val in saved.items():
                if val is None:
                    os.environ.pop(v, None)
                else:
                    os.environ[v] = val
    if progress:
        sys.stderr.write("\n")
    t_fly = time.perf_counter() - t0

    results: dict[str, list[dict[str, Any]]] = {}
    trajectories: dict[str, dict[int, Any]] = {law: {} for law in laws}
    compute: dict[str, dict[str, float]] = {}
    for law in laws:
        mine = sorted((o for o in outs if o["law"] == law), key=lambda o: o["chunk"])
        results[law] = [r for o in mine for r in o["results"]]
        for o in mine:
            trajectories[law].update(o["trajectories"])
        fc = sum(o["fc_time_s"] for o in mine)
        compute[law] = {
            "fc_time_s": fc,
            "wall_s": sum(o["wall_s"] for o in mine),
            "us_per_vehicle_tick": 1e6 * fc / sum(o["vehicle_ticks"] for o in mine),
            "us_per_encounter_tick": 1e6 * fc / sum(o["encounter_ticks"] for o in mine),
            "latency_single_us": 1e6 * tick_latency(setup.gains, law, setup, 1),
            "latency_formation8_us": 1e6 * tick_latency(setup.gains, law, setup, 8),
        }
    summary = _summary(encounters, results, compute, laws)
    return {
        "config": {**cfg.raw, "seed": cfg.seed, "encounters": cfg.encounters},
        "model": MODEL_NOTE,
        "gains": dataclasses.asdict(setup.gains),
        "laws": list(laws),
        "encounters": [e.to_dict() for e in encounters],
        "results": results,
        "summary": summary,
        "trajectories": trajectories,
        "example_index": example,
        "timing": {
            "generation_s": t_gen,
            "flying_s": t_fly,
            "total_s": time.perf_counter() - t_start,
            "workers": workers,
            "batches": len(chunks),
            "tasks": len(tasks),
        },
    }


def _summary(
    encounters: list[Encounter],
    results: dict[str, list[dict[str, Any]]],
    compute: dict[str, dict[str, float]],
    laws: Sequence[str],
) -> dict[str, Any]:
    kinds = {e.index: (e.name, e.kind) for e in encounters}
    subsets: dict[str, dict[str, Any]] = {"all": {}, "single": {}, "formation": {}}
    named: dict[str, dict[str, Any]] = {}
    for law in laws:
        rnd = [r for r in results[law] if kinds[r["index"]][0] == "random"]
        for name, rows in (
            ("all", rnd),
            ("single", [r for r in rnd if kinds[r["index"]][1] == "single"]),
            ("formation", [r for r in rnd if kinds[r["index"]][1] == "formation"]),
        ):
            m = _subset_metrics(rows)
            for key in (
                "us_per_vehicle_tick",
                "us_per_encounter_tick",
                "latency_single_us",
                "latency_formation8_us",
            ):
                m[key] = compute[law][key]
            subsets[name][law] = m
        for r in results[law]:
            case = kinds[r["index"]][0]
            if case != "random":
                named.setdefault(case, {})[law] = {
                    k: r[k]
                    for k in (
                        "collided",
                        "min_clearance_m",
                        "min_clearance_time_s",
                        "path_ratio",
                        "final_slot_error_m",
                        "rms_jerk_mps3",
                    )
                }
    n_rej = sum(e.rejections for e in encounters)
    return {
        "subsets": subsets,
        "named": named,
        "compute": compute,
        "n_random": sum(e.name == "random" for e in encounters),
        "n_formation": sum(e.name == "random" and e.kind == "formation" for e in encounters),
        "obstacle_rejections": n_rej,
        "n_obstacles": sum(len(e.obstacles) for e in encounters if e.name == "random"),
    }


# ================================================================================================
# Output
# ================================================================================================


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _f(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


_COLUMNS = (
    ("collisions", "collisions", 0),
    ("collision_rate", "rate", 3),
    ("min_clearance_p1_m", "clear p1 (m)", 2),
    ("min_clearance_p5_m", "clear p5 (m)", 2),
    ("min_clearance_median_m", "clear med (m)", 2),
    ("min_separation_min_m", "sep min (m)", 2),
    ("vehicle_contacts", "vv contacts", 0),
    ("path_ratio_median", "path med", 3),
    ("path_ratio_p95", "path p95", 3),
    ("rms_jerk_median_mps3", "jerk med (m/s3)", 2),
    ("formation_rms_after_median_m", "form rms (m)", 3),
    ("reform_time_median_s", "reform med (s)", 1),
    ("reformed_fraction", "reformed", 2),
    ("final_slot_error_median_m", "lag med (m)", 2),
    ("us_per_encounter_tick", "us/enc-tick", 0),
)


def summary_table(summary: dict[str, Any], subset: str = "all") -> str:
    """One Markdown table of a subset (rows: laws)."""
    rows = summary["subsets"][subset]
    head = "| law | n | " + " | ".join(c[1] for c in _COLUMNS) + " |"
    sep = "|" + "---|" * (len(_COLUMNS) + 2)
    lines = [head, sep]
    for law, m in rows.items():
        cells = [_f(m[k], d) if d else _f(m[k]) for k, _, d in _COLUMNS]
        lines.append(f"| {law} | {m['n_encounters']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def markdown_report(res: dict[str, Any]) -> str:
    s = res["summary"]
    cfg = res["config"]
    tm = res["timing"]
    out = [
        f"# Avoidance campaign: {cfg.get('name', 'campaign')}",
        "",
        f"* {s['n_random']} random encounters per law ({s['n_formation']} with the 8-vehicle "
        f"delta, the others a single vehicle), {s['n_obstacles']} obstacles "
        f"({s['obstacle_rejections']} draws rejected), plus {len(s['named'])} named cases; "
        f"master seed {cfg['seed']}; per-encounter seeds in campaign.json.",
        f"* Vehicle model: {res['model']}.",
        f"* Gains: scenario `{cfg.get('scenario')}` guidance section, for every law alike "
        f"(k_h = {res['gains']['k_h']}, kp = {res['gains']['kp']}, kd = {res['gains']['kd']}, "
        f"blending = {res['gains']['blending']}, buffer = {res['gains']['buffer_m']} m); "
        f"guidance tick {cfg.get('dt_s')} s, {cfg.get('duration_s')} s per encounter, "
        f"sensing {cfg['sensing']['rate_hz']} Hz through the tracker "
        f"({cfg['sensing']['tracker']}).",
        f"* Wall time: {tm['total_s']:.0f} s ({tm['flying_s']:.0f} s flying, "
        f"{tm['workers']} worker(s), {tm['tasks']} batch tasks).",
        "* Collision: a vehicle centre inside an obstacle's physical body at some tick "
        "(exact signed surface distance < 0). Clearance: minimum over the run of that distance. "
        "sep: vehicle-vehicle distance (formations). path: flown / reference path length. "
        "jerk: RMS of the commanded acceleration's finite differences. form rms: RMS of the "
        "rigid-graph distance errors after the encounter; reform: time after it to stay within "
        f"{cfg['metrics']['reform_threshold_m']} m (reformed: fraction that did by the end). "
        "lag: distance from the slot at the end of the run. us/enc-tick: time in "
        "formation_command per encounter and tick, batched.",
        "",
    ]
    for subset in ("all", "single", "formation"):
        out += [f"## {subset} encounters", "", summary_table(s, subset), ""]
    out += ["## Named adversarial cases (single vehicle)", ""]
    laws = res["laws"]
    out.append("| case | " + " | ".join(laws) + " |")
    out.append("|" + "---|" * (len(laws) + 1))
    for case, per in s["named"].items():
        cells = []
        for law in laws:
            r = per.get(law)
            if r is None:
                cells.append("-")
                continue
            tag = "COLLIDED" if r["collided"] else "ok"
            cells.append(
                f"{tag}, clear {_f(r['min_clearance_m'])} m, lag {_f(r['final_slot_error_m'], 1)} m"
            )
        out.append(f"| {case} | " + " | ".join(cells) + " |")
    out += [
        "",
        "## Encounters with a collision",
        "",
        "Replay one: `fly_batch(Batch([generate_encounter(cfg, setup, index, seed)]), law, cfg, "
        "setup)` (flowswarm_lab.campaign; index and seed from campaign.json).",
        "",
    ]
    enc = {e["index"]: e for e in res["encounters"]}
    for law in laws:
        rnd = [
            r["index"]
            for r in res["results"][law]
            if r["collided"] and enc[r["index"]]["name"] == "random"
        ]
        if len(rnd) > 25:
            out.append(f"* {law}: {len(rnd)} random encounters (see campaign.json)")
            continue
        desc = ", ".join(
            f"{i} ({enc[i]['kind']}, {len(enc[i]['obstacles'])} obstacles)" for i in rnd
        )
        out.append(f"* {law}: {desc or 'none'}")
    out += [
        "",
        "## Compute time of formation_command",
        "",
        "| law | us / vehicle-tick (batched) | us / encounter-tick (batched) | "
        "one tick, 1 vehicle (us) | one tick, delta of 8 (us) |",
        "|---|---|---|---|---|",
    ]
    for law, c in s["compute"].items():
        out.append(
            f"| {law} | {c['us_per_vehicle_tick']:.1f} | {c['us_per_encounter_tick']:.1f}"
            f" | {c['latency_single_us']:.0f} | {c['latency_formation8_us']:.0f} |"
        )
    out.append("")
    return "\n".join(out)


def make_figures(res: dict[str, Any], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    laws = res["laws"]
    enc = {e["index"]: e for e in res["encounters"]}
    colours = dict(zip(laws, plt.cm.tab10(np.arange(len(laws)) % 10), strict=True))
    paths = []
    # 1. clearance distribution per law
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5))
    data = [
        [r["min_clearance_m"] for r in res["results"][law] if enc[r["index"]]["name"] == "random"]
        for law in laws
    ]
    ax1.boxplot(data, whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
    ax1.set_xticks(range(1, len(laws) + 1), laws)
    ax1.axhline(0.0, color="r", lw=1, label="collision below")
    ax1.set_ylabel("minimum clearance per encounter (m)")
    ax1.set_title("clearance to the physical body (whiskers: p1-p99)")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    for law, d in zip(laws, data, strict=True):
        x = np.sort(np.asarray(d))
        ax2.step(
            x,
            np.arange(1, x.size + 1) / max(x.size, 1),
            where="post",
            color=colours[law],
            label=law,
        )
    ax2.axvline(0.0, color="r", lw=1)
    ax2.set_xlim(-1.5, 4.0)
    ax2.set_xlabel("minimum clearance (m)")
    ax2.set_ylabel("fraction of encounters")
    ax2.set_title("CDF of the minimum clearance")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    p = out_dir / "clearance.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    # 2. example encounter per law (top view)
    ex = res["example_index"]
    e = enc[ex]
    cols = min(3, len(laws))
    rows = math.ceil(len(laws) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.6 * cols, 3.2 * rows), squeeze=False)
    for a, law in zip(axes.ravel(), laws, strict=False):
        tr = res["trajectories"][law].get(ex)
        r = next(x for x in res["results"][law] if x["index"] == ex)
        _plot_encounter(a, e, tr, r, law)
    for a in axes.ravel()[len(laws) :]:
        a.set_visible(False)
    fig.suptitle(
        f"example encounter {ex} ({e['kind']}, {len(e['obstacles'])} obstacles, "
        f"noise {e['noise_std_m']:.3f} m): top view"
    )
    fig.tight_layout()
    p = out_dir / "example_encounter.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    # 3. named cases, laws overlaid
    named = [x for x in res["encounters"] if x["name"] != "random"]
    if named:
        fig, axes = plt.subplots(len(named), 1, figsize=(12, 3.6 * len(named)), squeeze=False)
        for a, e in zip(axes[:, 0], named, strict=True):
            box = []
            for law in laws:
                tr = res["trajectories"][law].get(e["index"])
                if tr is None:
                    continue
                p_ = np.asarray(tr["position_m"])
                box.append(p_[:, 0, :2])
                r = next(x for x in res["results"][law] if x["index"] == e["index"])
                tag = "COLLIDED" if r["collided"] else f"{r['min_clearance_m']:.2f} m"
                a.plot(p_[:, 0, 0], p_[:, 0, 1], color=colours[law], lw=1.3, label=f"{law} ({tag})")
            _plot_obstacles(a, e, res["trajectories"][laws[0]].get(e["index"]))
            a.set_title(f"{e['name']} (dashed: obstacle path; circle: at the encounter time)")
            if box:
                xy = np.concatenate(box)
                lo, hi = xy.min(axis=0) - 4.0, xy.max(axis=0) + 4.0
                mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
                half[1] = max(half[1], 5.0)
                a.set_xlim(mid[0] - half[0], mid[0] + half[0])
                a.set_ylim(mid[1] - half[1], mid[1] + half[1])
            a.grid(alpha=0.3)
            a.legend(fontsize=7, loc="upper left", ncol=3)
            a.set_xlabel("x (m)")
            a.set_ylabel("y (m)")
        fig.tight_layout()
        p = out_dir / "named_cases.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)
    return paths


def _plot_obstacles(ax, e: dict[str, Any], tr: dict[str, Any] | None) -> None:
    ts = np.asarray(tr["t_s"]) if tr is not None else np.linspace(0, 25, 251)
    a = np.linspace(0.0, 2.0 * np.pi, 64)
    for o in e["obstacles"]:
        p0, v = np.asarray(o["position_m"]), np.asarray(o["velocity_mps"])
        path = p0 + v * ts[:, None]
        ax.plot(path[:, 0], path[:, 1], "k--", lw=0.8)
        c = p0 + v * o["encounter_time_s"]
        r = max(o["semi_axes_m"])
        ax.plot(c[0] + r * np.cos(a), c[1] + r * np.sin(a), "k-", lw=0.9)


def _plot_encounter(ax, e: dict[str, Any], tr: dict[str, Any] | None, r: dict, law: str) -> None:
    if tr is not None:
        p, ref = np.asarray(tr["position_m"]), np.asarray(tr["reference_m"])
        for v in range(p.shape[1]):
            ax.plot(ref[:, v, 0], ref[:, v, 1], color="0.75", lw=0.8, ls=":")
            ax.plot(p[:, v, 0], p[:, v, 1], lw=1.1)
    _plot_obstacles(ax, e, tr)
    if tr is not None:  # frame the vehicles
        xy = np.asarray(tr["position_m"])[..., :2].reshape(-1, 2)
        lo, hi = xy.min(axis=0) - 6.0, xy.max(axis=0) + 6.0
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    tag = "COLLIDED" if r["collided"] else "no collision"
    ax.set_title(f"{law}: {tag}, min clearance {r['min_clearance_m']:.2f} m", fontsize=9)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)


def write_outputs(res: dict[str, Any], out_dir: Path) -> list[Path]:
    """``campaign.json`` (everything but the trajectories), ``campaign.md`` and the figures."""
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {k: v for k, v in res.items() if k != "trajectories"}
    pj = out_dir / "campaign.json"
    pj.write_text(json.dumps(_jsonable(doc), indent=1))
    pm = out_dir / "campaign.md"
    pm.write_text(markdown_report(res))
    return [pj, pm, *make_figures(res, out_dir)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m flowswarm_lab.campaign", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--config", default=str(CONFIG_DIR / "campaign.yaml"))
    ap.add_argument("--out", default=str(Path("runs") / "campaign"))
    ap.add_argument("--encounters", type=int, default=None, help="random encounters per law")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None, help="master seed")
    ap.add_argument("--laws", default=None, help="comma-separated (default: AVOIDANCE_LAWS)")
    a = ap.parse_args(argv)
    cfg = load_campaign(a.config)
    workers = cfg.workers if a.workers is None else a.workers
    laws = None if a.laws is None else [s.strip() for s in a.laws.split(",") if s.strip()]
    res = run_campaign(a.config, a.encounters, workers, a.seed, laws, progress=True)
    paths = write_outputs(res, Path(a.out))
    print(markdown_report(res))
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The campaign's configuration and its randomised encounters: a formation or a single vehicle
on a straight reference, obstacles placed to cross its path at a drawn closest approach
(:mod:`flowswarm_lab.campaign` flies them)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from companion.config import CONFIG_DIR, ConfigError, VehicleParams, load_yaml
from companion.guidance.law import Formation, LawGains
from companion.guidance.setpoints import SetpointMapping
from companion.scenario import load_formation, load_scenario
from sim_bridge.world import in_sensing_region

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
    model: str
    success_edge_fraction: float
    success_within_s: float
    stall_slot_error_m: float
    tuned: dict[str, dict[str, Any]]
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
            model=str(d.get("model", "point_mass")),
            success_edge_fraction=float(me.get("success_edge_fraction", 0.10)),
            success_within_s=float(me.get("success_within_s", 8.0)),
            stall_slot_error_m=float(me.get("stall_slot_error_m", 1.0)),
            tuned={str(k): dict(v or {}) for k, v in (d.get("tuned") or {}).items()},
            example=d.get("example", "formation"),
            named_cases=tuple(d.get("named_cases") or ()),
            raw=d,
        )
        if cfg.model not in ("point_mass", "quadcopter"):
            raise ConfigError(f"{w}.model must be point_mass | quadcopter: {cfg.model!r}")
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
    vehicle: VehicleParams  # the scenario's vehicle file (the quadcopter model flies it)
    setpoints: SetpointMapping  # the scenario's setpoint mode (the quadcopter model's)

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
            vehicle=sc.vehicle,
            setpoints=sc.setpoints,
        )


def _merged(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    """``over`` on top of ``base``: mappings merged key by key, anything else replaced."""
    out = dict(base)
    for k, v in over.items():
        out[k] = _merged(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _campaign_dict(config: dict[str, Any] | str | Path, seen: tuple[Path, ...] = ()) -> dict:
    """A campaign file as a dict, ``extends: NAME`` resolved: the file named (a path, or a bare
    name in configs/) with this file's keys merged on top."""
    if isinstance(config, dict):
        d = dict(config)
        here = Path(".")
    else:
        p = Path(config)
        if not p.suffix:
            p = CONFIG_DIR / f"{p.name}.yaml"
        if p.resolve() in seen:
            raise ConfigError(f"campaign {p}: extends itself")
        seen = (*seen, p.resolve())
        d = load_yaml(p)
        here = p.parent
    base = d.pop("extends", None)
    if base is None:
        return d
    bp = Path(str(base))
    if bp.suffix and not bp.is_absolute():
        bp = here / bp
    return _merged(_campaign_dict(bp if bp.suffix else str(base), seen), d)


def load_campaign(config: dict[str, Any] | str | Path) -> CampaignConfig:
    """A campaign file (a path, or a bare name in configs/), or its dict; ``extends:`` another
    campaign file to change only some of its settings."""
    return CampaignConfig.from_dict(_campaign_dict(config))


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


def formation_arrays(setup: Setup, kind: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if kind == "formation":
        return setup.formation_slots_m, setup.formation_edges, setup.formation_lengths
    return np.zeros((1, 3)), np.zeros((0, 2), dtype=np.intp), np.zeros(0)


def generate_encounter(cfg: CampaignConfig, setup: Setup, index: int, seed: int) -> Encounter:
    """A random encounter from ``seed`` (everything drawn from ``default_rng(seed)``)."""
    rng = np.random.default_rng(seed)
    kind = "formation" if rng.random() < cfg.formation_fraction else "single"
    slots, edges, lengths = formation_arrays(setup, kind)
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
    slots, edges, lengths = formation_arrays(setup, kind)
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

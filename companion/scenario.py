"""Scenario files (``configs/<scenario>.yaml``) as plain data.

A scenario names the vehicle parameter file, the formation shape (slots), the vehicles' start, the
formation-centre trajectory, the guidance gains and the obstacles. The same file drives the
point-mass demo, the batch runner, the simulator and the launcher. Vectors are ENU (z up), SI.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from companion.config import (
    CONFIG_DIR,
    ConfigError,
    VehicleParams,
    _vector,
    load_vehicle,
    load_yaml,
)
from companion.guidance.command import CommandLimits
from companion.guidance.law import DEFAULT_PRESET, LawGains, preset_gains
from companion.guidance.setpoints import SetpointMapping
from companion.obstacle_sources import SOURCES, AdsbConfig, RangeConfig

FORMATIONS_FILE = CONFIG_DIR / "formations.yaml"
_SENSING_GAINS = {"sensing_radius_m", "sensing_half_height_m"}  # from the vehicle file


@dataclass(frozen=True)
class ObstacleSpec:
    """One obstacle of the world: a sphere or an ellipsoid moving at constant velocity or along
    waypoints (piecewise-linear in time)."""

    name: str
    shape: str  # "sphere" | "ellipsoid"
    semi_axes_m: np.ndarray  # (3,) body-axis semi-axes; a sphere has three equal ones
    rotation: np.ndarray  # (3, 3) body axes -> inertial (ENU)
    position_m: np.ndarray  # (3,) at t = 0
    velocity_mps: np.ndarray  # (3,) constant velocity (ignored when waypoints are given)
    waypoint_times_s: np.ndarray | None = None  # (K,)
    waypoints_m: np.ndarray | None = None  # (K, 3)
    #: an aircraft with an ADS-B transponder: the simulator reports it as ADSB_VEHICLE (with
    #: ``sensing.sources`` holding ``adsb``), with this 24-bit ICAO address
    traffic: bool = False
    icao_address: int = 0

    @property
    def bounding_radius_m(self) -> float:
        return float(np.max(self.semi_axes_m))

    def state_at(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """True position and velocity (ENU, m and m/s) at time ``t_s``."""
        if self.waypoints_m is None:
            return self.position_m + self.velocity_mps * t_s, self.velocity_mps.copy()
        times, wps = self.waypoint_times_s, self.waypoints_m
        if t_s <= times[0]:
            return wps[0].copy(), np.zeros(3)
        if t_s >= times[-1]:
            return wps[-1].copy(), np.zeros(3)
        k = int(np.searchsorted(times, t_s, side="right")) - 1
        span = times[k + 1] - times[k]
        vel = (wps[k + 1] - wps[k]) / span
        return wps[k] + vel * (t_s - times[k]), vel


@dataclass(frozen=True)
class SensingSpec:
    noise_std_m: float = 0.0
    rate_hz: float = 20.0
    kalman_filter: bool = False
    #: the largest obstacle a detection may claim (semi-axis, m): larger claims are rejected
    max_obstacle_radius_m: float = 10.0
    #: where obstacles come from (:data:`companion.obstacle_sources.SOURCES`): ``zenoh`` (the
    #: swarm bus's detections), ``adsb`` (ADSB_VEHICLE), ``range`` (OBSTACLE_DISTANCE)
    sources: tuple[str, ...] = ("zenoh",)
    adsb: AdsbConfig = AdsbConfig()
    range_sensor: RangeConfig = RangeConfig()


#: What a companion does when its sensor goes quiet (``safety.on_sensor_loss``).
SENSOR_LOSS_ACTIONS = ("hold", "land", "continue")


@dataclass(frozen=True)
class SafetySpec:
    """The scenario's ``safety:`` section: the bounds under which a companion trusts its data
    and what it does when they are broken (see the README's "what the companion does when")."""

    #: own telemetry (LOCAL_POSITION_NED) older than this, in autopilot time, stops guidance
    max_state_age_s: float = 0.2
    #: peer states and detection batches stamped more than this ahead of swarm time: rejected
    max_future_s: float = 0.5
    #: no detection batch (empty ones included: the sensor's heartbeat) for this long: lost
    sensor_timeout_s: float = 0.5
    on_sensor_loss: str = "hold"
    #: mode requests while engaging (one per ``engage_retry_s``) before the companion gives up
    engage_attempts: int = 10
    engage_retry_s: float = 1.0

    def __post_init__(self) -> None:
        for name in ("max_state_age_s", "max_future_s", "sensor_timeout_s", "engage_retry_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v}")
        if self.on_sensor_loss not in SENSOR_LOSS_ACTIONS:
            raise ValueError(
                f"on_sensor_loss must be one of {SENSOR_LOSS_ACTIONS}, got {self.on_sensor_loss!r}"
            )
        if self.engage_attempts < 1:
            raise ValueError(f"engage_attempts must be >= 1, got {self.engage_attempts}")


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    path: Path | None
    vehicle: VehicleParams
    model: str  # "point_mass" | "quadcopter"
    duration_s: float
    dt_s: float
    slots_local_m: np.ndarray  # (N, 3) formation-frame slots, centroid at 0 (N = 1: [[0,0,0]])
    formation_shape: str | None
    #: the slots in the order they are filled when vehicles are missing (formation.slot_priority,
    #: default the slots' own order): :func:`companion.mission.refill_allocation`
    slot_priority: tuple[int, ...]
    initial_positions_m: np.ndarray  # (N, 3)
    trajectory: dict[str, Any]
    guidance: LawGains  # the scenario's gains, sensing cylinder from the vehicle file
    sensing: SensingSpec
    obstacles: tuple[ObstacleSpec, ...] = field(default_factory=tuple)
    setpoints: SetpointMapping = field(default_factory=SetpointMapping)
    safety: SafetySpec = field(default_factory=SafetySpec)
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    @property
    def n_vehicles(self) -> int:
        return int(self.slots_local_m.shape[0])


def load_formation(shape: str, path: Path = FORMATIONS_FILE) -> np.ndarray:
    """Slots of a named formation shape, (N, 3) in the formation frame, centroid removed."""
    shapes = load_yaml(path)
    if shape not in shapes:
        raise ConfigError(f"unknown formation shape '{shape}' (known: {', '.join(shapes)})")
    slots = np.asarray(shapes[shape]["slots_m"], dtype=float)
    if slots.ndim != 2 or slots.shape[1] != 3 or not np.all(np.isfinite(slots)):
        raise ConfigError(f"formation '{shape}': slots_m must be a list of [x, y, z]")
    return slots - slots.mean(axis=0)


def _rotation_from(d: dict[str, Any], where: str) -> np.ndarray:
    if "rotation" in d:
        rot = np.asarray(d["rotation"], dtype=float)
        if rot.shape != (3, 3) or not np.allclose(rot @ rot.T, np.eye(3), atol=1e-6):
            raise ConfigError(f"{where}: rotation must be a proper 3x3 rotation matrix")
        return rot
    ypr = _vector(d.get("yaw_pitch_roll_deg", [0.0, 0.0, 0.0]), "yaw_pitch_roll_deg", where)
    # Intrinsic z-y'-x'' (yaw, pitch, roll) from the inertial frame to the body axes.
    return Rotation.from_euler("ZYX", ypr, degrees=True).as_matrix()


def _obstacle_from(d: dict[str, Any], k: int) -> ObstacleSpec:
    where = f"obstacles[{k}]"
    shape = d.get("shape", "sphere")
    if shape == "sphere":
        r = float(d.get("radius_m", 1.0))
        if not r > 0:
            raise ConfigError(f"{where}: radius_m must be > 0")
        axes = np.full(3, r)
        rot = np.eye(3)
    elif shape == "ellipsoid":
        axes = _vector(d.get("semi_axes_m"), "semi_axes_m", where)
        if np.any(axes <= 0):
            raise ConfigError(f"{where}: semi_axes_m must be > 0")
        rot = _rotation_from(d, where)
    else:
        raise ConfigError(f"{where}: shape must be 'sphere' or 'ellipsoid', got {shape!r}")
    times = wps = None
    if "waypoints_m" in d:
        wps = np.asarray(d["waypoints_m"], dtype=float)
        times = np.asarray(d["waypoint_times_s"], dtype=float)
        if wps.ndim != 2 or wps.shape[1] != 3 or times.shape != (wps.shape[0],):
            raise ConfigError(f"{where}: waypoints_m (K,3) and waypoint_times_s (K,) must match")
        if np.any(np.diff(times) <= 0):
            raise ConfigError(f"{where}: waypoint_times_s must increase")
        pos = wps[0]
        vel = np.zeros(3)
    else:
        pos = _vector(_require_key(d, "position_m", where), "position_m", where)
        vel = _vector(d.get("velocity_mps", [0.0, 0.0, 0.0]), "velocity_mps", where)
    return ObstacleSpec(
        name=str(d.get("name", f"obstacle {k + 1}")),
        shape=shape,
        semi_axes_m=axes,
        rotation=rot,
        position_m=pos,
        velocity_mps=vel,
        waypoint_times_s=times,
        waypoints_m=wps,
        traffic=bool(d.get("traffic", False)),
        icao_address=int(d.get("icao_address", 0xF00000 + k)) & 0xFFFFFF,
    )


def parse_sources(value: Any, where: str) -> tuple[str, ...]:
    """Obstacle sources from a list (or a comma-separated string), each one of
    :data:`SOURCES`, at least one, none twice."""
    items = value.split(",") if isinstance(value, str) else list(value or [])
    names = tuple(str(v).strip() for v in items if str(v).strip())
    bad = [n for n in names if n not in SOURCES]
    if bad or not names or len(set(names)) != len(names):
        known = ", ".join(SOURCES)
        raise ConfigError(f"{where}: {value!r}: give one or more of {known}, once each")
    return names


def with_sources(sc: Scenario, value: Any) -> Scenario:
    """The scenario with ``sensing.sources`` replaced (a command line's ``--obstacle-sources``)."""
    import dataclasses

    sources = parse_sources(value, "--obstacle-sources")
    return dataclasses.replace(sc, sensing=dataclasses.replace(sc.sensing, sources=sources))


def _section(cls, d: Any, where: str):
    """A config dataclass from a mapping (None: the defaults); unknown keys and bad values are
    a ConfigError."""
    d = dict(d or {})
    unknown = set(d) - set(cls.__dataclass_fields__)
    if unknown:
        raise ConfigError(f"{where}: unknown keys {sorted(unknown)}")
    try:
        return cls(**d)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: {exc}") from exc


def _require_key(d: dict[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise ConfigError(f"{where}: missing key '{key}'")
    return d[key]


def _initial_positions(
    vd: dict[str, Any], slots: np.ndarray, trajectory: dict[str, Any], where: str
) -> np.ndarray:
    n = slots.shape[0]
    if "initial_positions_m" in vd:
        pos = np.asarray(vd["initial_positions_m"], dtype=float)
        if pos.shape != (n, 3):
            raise ConfigError(f"{where}: initial_positions_m must be {n} x 3")
        return pos
    if "random_start" in vd:
        rs = vd["random_start"]
        rng = np.random.default_rng(int(rs.get("seed", 0)))
        centre = _vector(rs["centre_m"], "centre_m", where)
        half = _vector(rs["half_extent_m"], "half_extent_m", where)
        return centre + rng.uniform(-1.0, 1.0, size=(n, 3)) * half
    # "formed": slots placed around the trajectory's start, oriented along its initial heading.
    from companion.guidance.reference import trajectory_from_dict, vehicle_references

    ref = trajectory_from_dict(trajectory)(0.0)
    r_d, _, _ = vehicle_references(ref, slots)
    return r_d


def scenario_from_dict(d: dict[str, Any], path: Path | None = None) -> Scenario:
    where = str(path) if path else "scenario"
    vehicle = load_vehicle(_vehicle_path(d.get("vehicle"), path))
    fd = d.get("formation") or {}
    vd = d.get("vehicles") or {}
    slots = _slots(fd, vd, where)
    trajectory = dict(_require_key(d, "trajectory", where))
    return Scenario(
        name=str(d.get("name", path.stem if path else "scenario")),
        description=str(d.get("description", "")),
        path=path,
        vehicle=vehicle,
        model=str(d.get("model", "point_mass")),
        duration_s=float(d.get("duration_s", 30.0)),
        dt_s=float(d.get("dt_s", 0.01)),
        slots_local_m=slots,
        formation_shape=fd.get("shape"),
        slot_priority=_slot_priority(fd, slots.shape[0], where),
        initial_positions_m=_initial_positions(vd, slots, trajectory, where),
        trajectory=trajectory,
        guidance=_guidance(d, vehicle, where),
        sensing=_sensing(d, where),
        obstacles=tuple(_obstacle_from(o, k) for k, o in enumerate(d.get("obstacles") or [])),
        setpoints=_setpoints(d, vehicle, where),
        safety=_safety(d, where),
        raw=d,
    )


def _slots(fd: dict, vd: dict, where: str) -> np.ndarray:
    """The formation's slots (K, 3), centred: a named shape, the given ``slots_m``, or one
    vehicle's single slot."""
    if "shape" in fd:
        slots = load_formation(fd["shape"])
    elif "slots_m" in fd:
        slots = np.asarray(fd["slots_m"], dtype=float)
        slots = slots - slots.mean(axis=0)
    else:
        n = int(vd.get("count", len(vd.get("initial_positions_m", [[0, 0, 0]]))))
        if n != 1:
            raise ConfigError(f"{where}: {n} vehicles need a formation (shape or slots_m)")
        slots = np.zeros((1, 3))
    if "count" in vd and int(vd["count"]) != slots.shape[0]:
        raise ConfigError(
            f"{where}: vehicles.count = {vd['count']} but the formation has {slots.shape[0]} slots"
        )
    return slots


def _slot_priority(fd: dict, k: int, where: str) -> tuple[int, ...]:
    """``formation.slot_priority``: every slot index once, the first filled first."""
    priority = tuple(int(s) for s in fd.get("slot_priority", range(k)))
    if sorted(priority) != list(range(k)):
        raise ConfigError(
            f"{where}: formation.slot_priority must list each of the {k} slots once, "
            f"got {list(priority)}"
        )
    return priority


def _guidance(d: dict, vehicle: VehicleParams, where: str) -> LawGains:
    """The ``guidance`` section: the law's gains, the sensing cylinder from the vehicle."""
    gd = dict(d.get("guidance") or {})
    preset = str(gd.pop("preset", DEFAULT_PRESET))
    unknown = set(gd) - (set(LawGains.__dataclass_fields__) - _SENSING_GAINS)
    if unknown:
        raise ConfigError(f"{where}: unknown guidance keys {sorted(unknown)}")
    if "release_slot_error_m" in gd:
        gd["release_slot_error_m"] = tuple(gd["release_slot_error_m"])
    try:
        guidance = preset_gains(
            preset,
            **gd,
            sensing_radius_m=vehicle.sensing.radius_m,
            sensing_half_height_m=vehicle.sensing.half_height_m,
        )
        guidance.flow_gains  # noqa: B018  (validates the flow gains)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: guidance: {exc}") from exc
    return guidance


def _sensing(d: dict, where: str) -> SensingSpec:
    """The ``sensing`` section."""
    sd = d.get("sensing") or {}
    sensing = SensingSpec(
        noise_std_m=float(sd.get("noise_std_m", 0.0)),
        rate_hz=float(sd.get("rate_hz", 20.0)),
        kalman_filter=bool(sd.get("kalman_filter", False)),
        max_obstacle_radius_m=float(sd.get("max_obstacle_radius_m", 10.0)),
        sources=parse_sources(sd.get("sources", ["zenoh"]), f"{where}: sensing.sources"),
        adsb=_section(AdsbConfig, sd.get("adsb"), f"{where}: sensing.adsb"),
        range_sensor=_section(RangeConfig, sd.get("range"), f"{where}: sensing.range"),
    )
    if not (math.isfinite(sensing.max_obstacle_radius_m) and sensing.max_obstacle_radius_m > 0):
        raise ConfigError(f"{where}: sensing.max_obstacle_radius_m must be > 0")
    return sensing


def _safety(d: dict, where: str) -> SafetySpec:
    """The ``safety`` section."""
    safety_d = dict(d.get("safety") or {})
    unknown = set(safety_d) - set(SafetySpec.__dataclass_fields__)
    if unknown:
        raise ConfigError(f"{where}: unknown safety keys {sorted(unknown)}")
    try:
        return SafetySpec(**safety_d)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: safety: {exc}") from exc


def _setpoints(d: dict, vehicle: VehicleParams, where: str) -> SetpointMapping:
    """The ``setpoints`` section, its limits defaulting to the vehicle's."""
    spd = dict(d.get("setpoints") or {})
    limits = CommandLimits.from_vehicle(
        vehicle, **{k: float(v) for k, v in (spd.pop("limits", None) or {}).items()}
    )
    try:
        return SetpointMapping(**spd, limits=limits)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: setpoints: {exc}") from exc


def _vehicle_path(vehicle: str | None, scenario_path: Path | None) -> Path:
    """The scenario's ``vehicle:`` file: relative to the scenario file (to ``configs/`` for a
    scenario without a file); absent, the paper's Table 2 quadcopter that ships with flowswarm."""
    if vehicle is None:
        return CONFIG_DIR / "vehicles" / "quad_table2.yaml"
    p = Path(vehicle)
    if p.is_absolute():
        return p
    return (scenario_path.parent if scenario_path is not None else CONFIG_DIR) / p


def load_scenario(path: str | Path) -> Scenario:
    """Load a scenario file, or one of ``configs/`` by its bare name (``paper_delta_obstacles``:
    no directory, no suffix). A path that does not exist is an error, never a substitute."""
    p = Path(path)
    if not p.suffix and p.parent == Path("."):
        p = CONFIG_DIR / f"{p.name}.yaml"
    if not p.exists():
        known = ", ".join(sorted(q.stem for q in CONFIG_DIR.glob("*.yaml")))
        raise ConfigError(f"scenario file not found: {path} (names in configs/: {known})")
    return scenario_from_dict(load_yaml(p), path=p)

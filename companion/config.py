"""Configs as data: vehicle parameters and scenarios, loaded from the YAML files in ``configs/``.

Everything here is plain data (frozen dataclasses of floats and numpy arrays) so the pure guidance
core, the simulator and the tests can share it without importing anything with I/O. All vectors are
in the paper's z-up inertial frame (ENU), SI units.
"""

from __future__ import annotations

import importlib.resources
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from companion.guidance.errors import ConfigError

#: The checkout the package runs from (an editable install; its runs/ and the lab's tools).
REPO_ROOT = Path(__file__).resolve().parent.parent
#: The scenario, vehicle and formation files that ship with the package (``configs/`` in a
#: checkout is a link to them).
CONFIG_DIR = Path(str(importlib.resources.files("companion").joinpath("configs")))


def _require(d: dict[str, Any], key: str, where: str) -> Any:
    if key not in d:
        raise ConfigError(f"{where}: missing key '{key}'")
    return d[key]


def _positive(value: Any, key: str, where: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError) as exc:
        raise ConfigError(f"{where}: '{key}' must be a number, got {value!r}") from exc
    if not np.isfinite(v) or v <= 0.0:
        raise ConfigError(f"{where}: '{key}' must be finite and > 0, got {v}")
    return v


def _vector(value: Any, key: str, where: str, n: int = 3) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{where}: '{key}' must be {n} finite numbers, got {value!r}")
    return arr


@dataclass(frozen=True)
class SensingParams:
    """The vehicle's obstacle sensor: a vertical cylinder centred on the vehicle."""

    radius_m: float = 10.0
    half_height_m: float = 3.0
    noise_std_m: float = 0.05
    rate_hz: float = 20.0


@dataclass(frozen=True)
class VehicleParams:
    """Quadcopter parameters (paper Table 2 plus the values it leaves out)."""

    name: str
    gravity_mps2: float
    mass_kg: float
    arm_length_m: float
    thrust_coefficient: float
    moment_coefficient: float
    inertia_kgm2: np.ndarray  # (3,) principal moments Ixx, Iyy, Izz
    motor_speed_max_radps: float
    motor_speed_min_radps: float
    motor_time_constant_s: float
    linear_drag_coefficient: float
    radius_m: float
    sensing: SensingParams = field(default_factory=SensingParams)

    @property
    def hover_motor_speed_radps(self) -> float:
        """Per-motor speed that holds the weight: sqrt(m g / (4 k_T))."""
        return float(np.sqrt(self.mass_kg * self.gravity_mps2 / (4.0 * self.thrust_coefficient)))

    @property
    def max_thrust_n(self) -> float:
        """Total thrust with every motor at its speed limit."""
        return 4.0 * self.thrust_coefficient * self.motor_speed_max_radps**2


def vehicle_from_dict(d: dict[str, Any], where: str = "vehicle") -> VehicleParams:
    sensing_d = d.get("sensing", {}) or {}
    sensing = SensingParams(
        radius_m=_positive(sensing_d.get("radius_m", 10.0), "sensing.radius_m", where),
        half_height_m=_positive(
            sensing_d.get("half_height_m", 3.0), "sensing.half_height_m", where
        ),
        noise_std_m=float(sensing_d.get("noise_std_m", 0.05)),
        rate_hz=_positive(sensing_d.get("rate_hz", 20.0), "sensing.rate_hz", where),
    )
    vp = VehicleParams(
        name=str(d.get("name", "vehicle")),
        gravity_mps2=_positive(_require(d, "gravity_mps2", where), "gravity_mps2", where),
        mass_kg=_positive(_require(d, "mass_kg", where), "mass_kg", where),
        arm_length_m=_positive(_require(d, "arm_length_m", where), "arm_length_m", where),
        thrust_coefficient=_positive(
            _require(d, "thrust_coefficient", where), "thrust_coefficient", where
        ),
        moment_coefficient=_positive(
            _require(d, "moment_coefficient", where), "moment_coefficient", where
        ),
        inertia_kgm2=_vector(_require(d, "inertia_kgm2", where), "inertia_kgm2", where),
        motor_speed_max_radps=_positive(
            _require(d, "motor_speed_max_radps", where), "motor_speed_max_radps", where
        ),
        motor_speed_min_radps=float(d.get("motor_speed_min_radps", 0.0)),
        motor_time_constant_s=_positive(
            d.get("motor_time_constant_s", 0.02), "motor_time_constant_s", where
        ),
        linear_drag_coefficient=float(d.get("linear_drag_coefficient", 0.0)),
        radius_m=_positive(d.get("radius_m", d.get("arm_length_m")), "radius_m", where),
        sensing=sensing,
    )
    if np.any(vp.inertia_kgm2 <= 0):
        raise ConfigError(f"{where}: inertia_kgm2 must be positive")
    if vp.max_thrust_n <= vp.mass_kg * vp.gravity_mps2:
        raise ConfigError(
            f"{where}: motor_speed_max_radps={vp.motor_speed_max_radps} gives max thrust "
            f"{vp.max_thrust_n:.2f} N, not above the weight {vp.mass_kg * vp.gravity_mps2:.2f} N"
        )
    return vp


def load_yaml(path: str | Path) -> dict[str, Any]:
    p = Path(path)
    try:
        with open(p, encoding="utf-8") as fh:
            data = yaml.safe_load(fh)
    except FileNotFoundError as exc:
        raise ConfigError(f"config file not found: {path}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"{path}: not valid YAML: {exc}") from exc
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping")
    return data


def load_vehicle(path: str | Path = CONFIG_DIR / "vehicles" / "quad_table2.yaml") -> VehicleParams:
    """Load a vehicle parameter file (default: the paper's Table 2 quadcopter)."""
    return vehicle_from_dict(load_yaml(path), where=str(path))

"""The benchmark table's rows, settings and timing (:mod:`flowswarm_lab.bench`): the units a row
is in, :class:`Row`, :class:`BenchConfig`, and the timed loop every time row comes from."""

from __future__ import annotations

import math
import timeit
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

# ------------------------------------------------------------------------------------------------
# Rows, settings, timing
# ------------------------------------------------------------------------------------------------

UNIT_S = "s"  # seconds per call (or per sample)
UNIT_RT = "x real time"  # simulated seconds per wall second
UNIT_CORE = "% core"
UNIT_RATIO = "x"  # one measured value over another
UNIT_MB = "MB"  # resident memory


@dataclass(frozen=True)
class Row:
    """One line of the table. ``value`` is in ``unit`` (seconds for times; NaN: not measured)."""

    group: str
    name: str
    size: str
    value: float
    unit: str
    target: str = ""

    def shown(self) -> str:
        if not math.isfinite(self.value):
            return "n/a"
        if self.unit == UNIT_S:
            return _fmt(self.value)
        if self.unit == UNIT_RT:
            return f"{self.value:.1f}x"
        if self.unit == UNIT_CORE:
            return f"{self.value:.1f} % core"
        if self.unit == UNIT_MB:
            return f"{self.value:.0f} MB"
        return f"{self.value:.4g} {self.unit}"

    def as_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["value"] = self.value if math.isfinite(self.value) else None
        return d


@dataclass(frozen=True)
class BenchConfig:
    """What to measure and how long; :meth:`quick` and the tests' tiny settings derive from it."""

    repeat: int = 5  # timed loops per row (best of)
    min_time_s: float = 0.2  # each timed loop at least this long
    max_row_s: float = 3.0  # fewer repeats when one loop is slow (at least one)
    tick_samples: int = 2000  # single-call samples of the companion tick (p50, p99)
    formation_sizes: tuple[int, ...] = (8, 32, 128, 512)  # formation_command, constraint_forces
    formation_obstacles: int = 4
    slot_sizes: tuple[int, ...] = (8, 32, 100, 128, 512, 1000)
    flow_vehicles: tuple[int, ...] = (1, 8)
    obstacle_counts: tuple[int, ...] = (1, 10, 100)
    law_vehicles: int = 8
    physics_sizes: tuple[int, ...] = (1, 8, 64)
    physics_steps: int = 10_000  # kernel steps for <= 8 vehicles (a fifth above)
    batch_sizes: tuple[int, ...] = (1, 8, 64)
    batch_models: tuple[str, ...] = ("point_mass", "quadcopter")
    batch_duration_s: float = 10.0  # simulated
    batch_repeat: int = 2
    sim_cpu_s: float = 10.0  # the real-time simulator subprocess (0: no row)
    latency_s: float = 5.0  # Zenoh latency recording window (0: no row)
    latency_rate_hz: float = 50.0
    stack_cpu_s: float = 15.0  # whole-stack CPU window in a live Table 3 flight (0: no row)
    #: floor and companion flights flown in turn, this many pairs: the rows are medians, the
    #: ratio the median of each pair's (a shared machine's speed drifts between flights)
    stack_pairs: int = 2
    mesh_cpu_s: float = 10.0  # CPU window of the Zenoh mesh alone (0: no row)
    mesh_n: int = 8
    cold_samples: int = 200  # companion tick samples each after a 20 ms sleep (0: no row)

    @classmethod
    def quick(cls) -> BenchConfig:
        return cls(
            repeat=3,
            min_time_s=0.05,
            max_row_s=1.0,
            tick_samples=500,
            physics_steps=4_000,
            batch_repeat=1,
            sim_cpu_s=5.0,
            latency_s=3.0,
            stack_cpu_s=10.0,
            stack_pairs=1,
            mesh_cpu_s=5.0,
            cold_samples=100,
        )


def _time(fn: Callable[[], object], cfg: BenchConfig) -> float:
    """Seconds per call: one warm-up call, then the number of calls per loop is grown (1, 2, 5,
    10, ...) until a loop takes ``min_time_s``; best of up to ``repeat`` such loops, fewer when
    one loop takes longer than ``max_row_s / repeat`` (at least one)."""
    fn()
    timer = timeit.Timer(fn)
    number, base = 1, 1
    while True:
        t = timer.timeit(number)
        if t >= cfg.min_time_s:
            break
        for mult in (1, 2, 5):
            if base * mult > number:
                number = base * mult
                break
        else:
            base *= 10
            number = base
    reps = max(1, min(cfg.repeat, int(cfg.max_row_s / max(t, 1e-12))))
    return min(timer.repeat(repeat=reps, number=number)) / number


def _fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:8.1f} us"
    if seconds < 1.0:
        return f"{seconds * 1e3:8.2f} ms"
    return f"{seconds:8.2f} s "

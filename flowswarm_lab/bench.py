"""Benchmarks (``make bench``): one table of the guidance kernels' times on this machine, with
scaling rows (formation size, obstacle count, avoidance law), the simulator's speed and the swarm
bus's latency.

Times are the best of several repeats of a timed loop, per call (each loop at least
``min_time_s`` long, after one warm-up call; a slow call gets fewer repeats, never none). Targets
are the project's, for a 2-core machine. Nothing here is asserted in the tests.

``python -m flowswarm_lab.bench [--quick] [--json PATH]``: ``--quick`` runs fewer and shorter
repeats (about a minute); ``--json`` also writes every row as
``{group, name, size, value, unit, target}`` (``value`` in SI: seconds for times; ``null`` when a
row could not be measured). Progress goes to stderr, one line per group.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
import timeit
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import REPO_ROOT
from flowswarm_lab.ports import free_tcp_port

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


# ------------------------------------------------------------------------------------------------
# Geometry shared by the rows
# ------------------------------------------------------------------------------------------------


def lattice_slots(n: int, spacing_m: float = 3.0, jitter_m: float = 0.3, seed: int = 0):
    """(n, 3) slots: the ``n`` points nearest the centre of a cubic grid of ``spacing_m``
    (2 x 2 x 2 for 8, 8 x 8 x 8 for 512), each moved by up to ``jitter_m`` at random; centroid 0."""
    side = max(1, math.ceil(n ** (1.0 / 3.0) - 1e-9))
    axis = np.arange(side, dtype=float)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    grid = (grid - grid.mean(axis=0)) * spacing_m
    pick = np.argsort(np.einsum("ij,ij->i", grid, grid), kind="stable")[:n]
    rng = np.random.default_rng(seed)
    slots = grid[pick] + rng.uniform(-jitter_m, jitter_m, (n, 3))
    return slots - slots.mean(axis=0)


def _random_rotations(rng: np.random.Generator, m: int) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    q = rng.normal(size=(m, 4))
    return Rotation.from_quat(q / np.linalg.norm(q, axis=1)[:, None]).as_matrix()


def obstacles_around(
    rng: np.random.Generator,
    vehicles: np.ndarray,
    m: int,
    shape: str = "sphere",
    radius_m: float = 1.0,
    semi_axes_m: tuple[float, float, float] = (1.5, 1.0, 0.7),
    margin_m: float = 4.0,
    buffer_m: float = 1.0,
    clearance_m: float = 0.3,
):
    """``m`` moving obstacles (``shape`` "sphere" or "ellipsoid") at random in the box of the
    vehicles grown by ``margin_m`` (horizontally at least ``1.5 sqrt(m)`` m from the centre, so
    that a hundred fit), none closer to a vehicle than its buffered bounding radius plus
    ``clearance_m``: mostly within the vehicles' sensing cylinders, no vehicle inside a body."""
    from companion.guidance.flow import ObstacleSet

    bound = radius_m if shape == "sphere" else max(semi_axes_m)
    keep = bound + buffer_m + clearance_m
    centre = vehicles.mean(axis=0)
    half = np.ptp(vehicles, axis=0) / 2.0 + margin_m
    half[:2] = np.maximum(half[:2], 1.5 * math.sqrt(m))
    found: list[np.ndarray] = []
    for _ in range(200):
        cand = centre + rng.uniform(-1.0, 1.0, (4096, 3)) * half
        d2 = np.square(cand[:, None, :] - vehicles[None, :, :]).sum(axis=-1).min(axis=1)
        found.extend(cand[d2 >= keep * keep])
        if len(found) >= m:
            break
    else:
        raise RuntimeError(f"could not place {m} obstacles clear of {len(vehicles)} vehicles")
    pos = np.array(found[:m]).reshape(m, 3)
    vel = rng.normal(scale=0.75, size=(m, 3)) * [1.0, 1.0, 0.2]
    if shape == "sphere":
        return ObstacleSet.spheres(pos, vel, radius_m)
    return ObstacleSet.ellipsoids(pos, vel, semi_axes_m, _random_rotations(rng, m))


def _line_reference():
    from companion.guidance.reference import trajectory_from_dict

    line = {"kind": "line", "start_m": [0, 0, 20], "velocity_mps": [1.5, 0, 0]}
    return trajectory_from_dict(line)(0.0)


# ------------------------------------------------------------------------------------------------
# Row builders
# ------------------------------------------------------------------------------------------------


def guidance_rows(cfg: BenchConfig) -> list[Row]:
    """The fixed-size kernels: doublet and Lamb fields, the tracker, Algorithm 1 for the delta,
    the companion's tick (p50, p99)."""
    from companion.guidance.flow import ObstacleSet, ellipsoid_flow, sphere_flow
    from companion.guidance.law import Formation, LawGains, formation_command
    from companion.guidance.reference import trajectory_from_dict, vehicle_references
    from companion.guidance.tracking import ObstacleTracker, TrackerConfig
    from companion.scenario import load_formation

    g = "guidance kernels"
    rng = np.random.default_rng(0)
    rows: list[Row] = []

    # Flow fields, 8 vehicles x 10 obstacles, broadcast (8, 1, 3) x (1, 10, 3).
    p = rng.uniform(-8, 8, (8, 1, 3))
    u = rng.normal(size=(8, 1, 3))
    op = rng.uniform(-8, 8, (1, 10, 3))
    ov = rng.normal(size=(1, 10, 3))
    t = _time(lambda: sphere_flow(p, u, op, ov, 2.0), cfg)
    rows.append(Row(g, "sphere_flow", "8 x 10", t, UNIT_S, "< 30 us"))
    axes = np.array([3.0, 2.0, 1.5])
    rot = np.eye(3)
    t = _time(lambda: ellipsoid_flow(p, u, op, ov, axes, rot), cfg)
    rows.append(Row(g, "ellipsoid_flow (Lamb)", "8 x 10", t, UNIT_S))

    # Obstacle tracker: one update with 10 detections by id.
    tracker = ObstacleTracker(TrackerConfig())
    truth = rng.uniform(-10, 10, (10, 3))
    ids = np.arange(10)
    state = {"t": 0.0}

    def track_once() -> None:
        state["t"] += 0.05
        tracker.update(state["t"], truth + rng.normal(scale=0.05, size=truth.shape), ids=ids)

    rows.append(Row(g, "ObstacleTracker.update", "10 tracks", _time(track_once, cfg), UNIT_S))

    # One full tick of Algorithm 1 for an 8-vehicle delta with 2 obstacles in range.
    slots8 = load_formation("delta8")
    traj = trajectory_from_dict(
        {"kind": "line", "start_m": [0, 0, 20], "velocity_mps": [0, 1.5, 0]}
    )
    ref = traj(0.0)
    formation = Formation.from_slots(slots8)
    r_d, v_d, _ = vehicle_references(ref, slots8)
    r8 = r_d + rng.normal(scale=0.1, size=r_d.shape)
    obs2 = ObstacleSet.spheres([[0, 6, 20], [2, 4, 20]], [[0, -0.75, 0], [-0.75, 0, 0]], 1.0)
    gains = LawGains()
    t = _time(lambda: formation_command(ref, r8, v_d, np.ones(8), formation, obs2, gains), cfg)
    rows.append(Row(g, "formation_command (Alg. 1)", "8 veh, 2 obst", t, UNIT_S))

    rows += _tick_rows(cfg, ref, slots8, rng)
    return rows


def _tick_rows(cfg: BenchConfig, ref, slots8: np.ndarray, rng: np.random.Generator) -> list[Row]:
    """The companion's guidance tick (p50, p99 back to back; p50 once every 20 ms)."""
    from companion.guidance.flow import ObstacleSet
    from companion.guidance.law import Formation, LawGains, formation_command
    from companion.guidance.reference import vehicle_references
    from companion.guidance.setpoints import SetpointMapping, setpoints_from_force

    g = "guidance kernels"
    rows: list[Row] = []
    gains = LawGains()
    # The companion's guidance tick: one vehicle with 8 peers (9 in the formation) and 10
    # tracked obstacles, Algorithm 1 for the formation plus the setpoint of the own row.
    slots9 = np.vstack([slots8, [[-4.5, 0.0, 0.0]]])
    formation9 = Formation.from_slots(slots9 - slots9.mean(axis=0))
    r_d9, v_d9, _ = vehicle_references(ref, formation9.slots_local_m)
    r9 = r_d9 + rng.normal(scale=0.1, size=r_d9.shape)
    obs10 = ObstacleSet.spheres(
        r9.mean(axis=0) + rng.uniform(-9, 9, (10, 3)) * [1, 1, 0.3], rng.normal(size=(10, 3)), 1.0
    )
    mapping = SetpointMapping()
    m9 = np.full(9, 1.023)

    def tick() -> None:
        out = formation_command(ref, r9, v_d9, m9, formation9, obs10, gains)
        setpoints_from_force(out.f_cmd[:1], r9[:1], v_d9[:1], 0.0, m9[:1], mapping, 25.0)

    tick()
    samples = np.array([timeit.timeit(tick, number=1) for _ in range(cfg.tick_samples)])
    size = "1 + 8 peers, 10 obst"
    for q, target in ((50, "< 0.3 ms"), (99, "< 1 ms")):
        value = float(np.percentile(samples, q))
        rows.append(Row(g, f"companion guidance tick p{q}", size, value, UNIT_S, target))
    if cfg.cold_samples > 0:
        # The same tick as the live loop runs it: once per 20 ms, after sleeping. CPU time of
        # the calling thread, so this is the work of a tick whose caches went cold while it
        # slept (on a 2-core AMD EPYC VM, several times the back-to-back figure above).
        cold = []
        for _ in range(cfg.cold_samples):
            time.sleep(0.02)
            t0 = time.thread_time()
            tick()
            cold.append(time.thread_time() - t0)
        value = float(np.median(cold))
        rows.append(Row(g, "companion guidance tick p50, 50 Hz", size, value, UNIT_S))


    return rows


def wire_rows(cfg: BenchConfig) -> list[Row]:
    """The swarm's wire formats: a state encoded and decoded, a batch of 10 detections
    decoded (a companion decodes its peers' states at their rate and their sensors' batches at
    20 Hz each)."""
    from companion import wire

    g = "wire format"
    state = wire.VehicleState(7, 42, 1.7e9, (1.0, 2.0, 3.0), (0.5, -0.5, 0.1))
    rng = np.random.default_rng(0)
    batch = wire.DetectionBatch(
        2, 12.5, np.arange(10), rng.normal(0.0, 10.0, (10, 3)), np.ones((10, 3)),
        np.tile([1.0, 0.0, 0.0, 0.0], (10, 1)),
    )  # fmt: skip
    data, det = wire.encode_state(state), wire.encode_detections(batch)
    size = f"{len(data)} B"
    return [
        Row(g, "encode_state", size, _time(lambda: wire.encode_state(state), cfg), UNIT_S),
        Row(g, "decode_state", size, _time(lambda: wire.decode_state(data), cfg), UNIT_S),
        Row(
            g, "decode_detections", "10 obstacles",
            _time(lambda: wire.decode_detections(det), cfg), UNIT_S,
        ),  # fmt: skip
    ]


def source_rows(cfg: BenchConfig) -> list[Row]:
    """The obstacle sources' adapters, per message as received (pymavlink's decoding not
    included): one ADSB_VEHICLE; one OBSTACLE_DISTANCE of 72 sectors holding two obstacles
    (the simulator's range scan of two spheres); one OBSTACLE_DISTANCE_3D frame decoded and put
    in the swarm frame, and a tick's 20 points clustered."""
    from pymavlink.dialects.v20 import common as mav

    from companion import frames
    from companion import obstacle_sources as src
    from companion.scenario import ObstacleSpec
    from sim_bridge.sources import SourcePresenter
    from sim_bridge.world import ObstacleWorld

    g = "obstacle sources"
    home = frames.MapProjection(47.397742, 8.545594, 488.0)
    enc = mav.MAVLink(None, 1, 1)
    world = ObstacleWorld(
        [
            ObstacleSpec(f"s{k}", "sphere", np.ones(3), np.eye(3), np.array(p), np.zeros(3),
                         traffic=True, icao_address=0xABC000 + k)  # fmt: skip
            for k, p in enumerate(([4.0, 3.0, 0.0], [-2.0, -6.0, 0.5]))
        ]
    )
    pres = SourcePresenter(world, ("adsb", "range"), home, 10.0, 0.05, np.random.default_rng(0))

    def decoded(msg):
        return mav.MAVLink(None).decode(bytearray(msg.pack(enc)))

    adsb = decoded(enc.adsb_vehicle_encode(*pres.adsb_fields(0.0)[0]))
    cm = pres.range_distances_cm(np.zeros((1, 3)), np.zeros(1), 0.0)[0]
    rng_msg = decoded(
        enc.obstacle_distance_encode(
            0, mav.MAV_DISTANCE_SENSOR_LASER, cm.tolist(), 5, 20, 1000, 5.0, 0.0,
            src.MAV_FRAME_BODY_FRD,
        )
    )  # fmt: skip
    acfg, rcfg = src.AdsbConfig(), src.RangeConfig()
    assert len(src.range_report(rng_msg, np.zeros(3), 0.0, 0.0, rcfg)) == 2
    from pymavlink.dialects.v20 import ardupilotmega as apm

    apm_enc = apm.MAVLink(None, 1, 1)
    point = bytes(
        apm_enc.obstacle_distance_3d_encode(0, 0, src.MAV_FRAME_BODY_FRD, 65535, 4.0, 1.0, 0.0,
                                            0.2, 20.0).pack(apm_enc)
    )  # fmt: skip
    quat, zero = np.array([1.0, 0.0, 0.0, 0.0]), np.zeros(3)

    def one_point():
        p = src.decode_obstacle_distance_3d(point)
        return src.point_enu(p, zero, quat, zero)

    cloud = np.random.default_rng(1).normal(0.0, 0.3, (20, 3)) + [4.0, 1.0, 0.0]
    cloud_ids = np.full(20, src.UINT16_MAX)
    return [
        Row(g, "adsb_report (ADSB_VEHICLE)", "1 aircraft",
            _time(lambda: src.adsb_report(adsb, home, 0.0, acfg), cfg), UNIT_S),
        Row(g, "range_report (OBSTACLE_DISTANCE)", "72 sectors, 2 obstacles",
            _time(lambda: src.range_report(rng_msg, np.zeros(3), 0.0, 0.0, rcfg), cfg),
            UNIT_S),
        Row(g, "OBSTACLE_DISTANCE_3D decode + frame", "1 point", _time(one_point, cfg), UNIT_S),
        Row(g, "cluster_points (OBSTACLE_DISTANCE_3D)", "20 points, 1 obstacle",
            _time(lambda: src.cluster_points(cloud, cloud_ids, rcfg), cfg), UNIT_S),
    ]  # fmt: skip


def formation_rows(cfg: BenchConfig) -> list[Row]:
    """Algorithm 1 for the whole formation (``formation_command``) on an N-vehicle 3-D lattice
    with a few obstacles in range (``Formation.from_slots`` outside the timed loop)."""
    from companion.guidance.law import Formation, LawGains, formation_command
    from companion.guidance.reference import vehicle_references

    rng = np.random.default_rng(1)
    ref = _line_reference()
    gains = LawGains()
    m_obs = cfg.formation_obstacles
    rows: list[Row] = []
    for n in cfg.formation_sizes:
        slots = lattice_slots(n, seed=n)
        formation = Formation.from_slots(slots)
        r_d, v_d, _ = vehicle_references(ref, slots)
        pos = r_d + rng.normal(scale=0.1, size=r_d.shape)
        vel = v_d + rng.normal(scale=0.1, size=v_d.shape)
        masses = np.full(n, 1.023)
        obs = obstacles_around(rng, pos, m_obs, radius_m=0.5, margin_m=3.0)
        t = _time(
            lambda f=formation, p=pos, v=vel, m=masses, o=obs: formation_command(
                ref, p, v, m, f, o, gains
            ),
            cfg,
        )
        rows.append(
            Row(
                "formation_command scaling",
                "formation_command (Alg. 1)",
                f"N = {n}, {m_obs} obst",
                t,
                UNIT_S,
            )
        )
    return rows


def vrb_rows(cfg: BenchConfig) -> list[Row]:
    """The VRB solve ``constraint_forces`` on the lattice's rigid graph (dense up to
    ``DENSE_MAX_VEHICLES``, sparse above)."""
    from companion.guidance.vrb import (
        DENSE_MAX_VEHICLES,
        constraint_forces,
        edge_lengths,
        rigid_edges_for_slots,
    )

    rng = np.random.default_rng(2)
    rows: list[Row] = []
    for n in cfg.formation_sizes:
        slots = lattice_slots(n, seed=n)
        edges = np.asarray(rigid_edges_for_slots(slots), dtype=np.intp)
        lengths = edge_lengths(slots, edges)
        r = slots + rng.normal(scale=0.2, size=slots.shape)
        v = rng.normal(scale=0.3, size=slots.shape)
        f = rng.normal(size=slots.shape)
        mass = np.ones(n)
        path = "dense" if n <= DENSE_MAX_VEHICLES else "sparse"
        t = _time(
            lambda r=r, v=v, mass=mass, e=edges, ln=lengths, f=f: constraint_forces(
                r, v, mass, e, ln, f, 1.0, 1.0, damping=1e-3
            ),
            cfg,
        )
        target = {8: "< 100 us", 128: "< 5 ms"}.get(n, "")
        rows.append(Row("VRB solve", "constraint_forces", f"N = {n} ({path})", t, UNIT_S, target))
    return rows


def slot_rows(cfg: BenchConfig) -> list[Row]:
    """Slot allocation ``assign_slots`` (Hungarian): N vehicles at random in the box of an
    N-slot lattice."""
    from companion.guidance.slots import assign_slots

    rng = np.random.default_rng(3)
    rows: list[Row] = []
    for n in cfg.slot_sizes:
        slots = lattice_slots(n, seed=n)
        half = np.ptp(slots, axis=0) / 2.0 + 2.0
        pos = rng.uniform(-1.0, 1.0, (n, 3)) * half
        t = _time(lambda a=pos, b=slots: assign_slots(a, b), cfg)
        rows.append(Row("slot allocation", "assign_slots", f"N = {n}", t, UNIT_S, "< 1 s"))
    return rows


def _law_vehicles(n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, velocities, freestreams of ``n`` vehicles on a lattice cruising east."""
    pos = lattice_slots(n, seed=100 + n) + [0.0, 0.0, 20.0]
    vinf = np.tile([1.5, 0.0, 0.0], (n, 1))
    vel = vinf + rng.normal(scale=0.2, size=(n, 3))
    return pos, vel, vinf


def flow_rows(cfg: BenchConfig) -> list[Row]:
    """The paper's flow field ``induced_velocity``: spheres for each of ``flow_vehicles``
    vehicles, exact (Lamb) ellipsoids for the largest, against each of ``obstacle_counts``."""
    from companion.guidance.flow import FlowGains, induced_velocity

    rng = np.random.default_rng(4)
    gains = FlowGains()
    rows: list[Row] = []
    n_ell = max(cfg.flow_vehicles)
    sets = [("sphere", n) for n in cfg.flow_vehicles] + [("ellipsoid", n_ell)]
    for shape, n in sets:
        pos, vel, vinf = _law_vehicles(n, rng)
        for m in cfg.obstacle_counts:
            obs = obstacles_around(rng, pos, m, shape)
            t = _time(lambda p=pos, v=vel, w=vinf, o=obs: induced_velocity(p, v, w, o, gains), cfg)
            rows.append(Row("flow field", f"induced_velocity ({shape}s)", f"{n} x {m}", t, UNIT_S))
    return rows


def law_rows(cfg: BenchConfig, laws: tuple[str, ...] | None = None) -> list[Row]:
    """Every avoidance law of ``AVOIDANCE_LAWS`` through ``avoidance_field``, ``law_vehicles``
    vehicles against each of ``obstacle_counts`` spheres, then ellipsoids (the same obstacles
    for every law; a slow law gets fewer repeats, never none)."""
    import flowswarm_lab.rivals  # noqa: F401  (registers the rival laws)
    from companion.guidance.avoidance import AVOIDANCE_LAWS, avoidance_field
    from companion.guidance.flow import FlowGains

    rng = np.random.default_rng(5)
    gains = FlowGains()
    n = cfg.law_vehicles
    pos, vel, vinf = _law_vehicles(n, rng)
    rows: list[Row] = []
    for shape in ("sphere", "ellipsoid"):
        for m in cfg.obstacle_counts:
            obs = obstacles_around(rng, pos, m, shape)
            for law in AVOIDANCE_LAWS if laws is None else laws:
                t = _time(
                    lambda law=law, o=obs: avoidance_field(law, pos, vel, vinf, o, gains), cfg
                )
                rows.append(
                    Row(
                        "avoidance laws", f"avoidance_field {law}", f"{n} x {m} {shape}s", t, UNIT_S
                    )
                )
    return rows


def physics_rows(cfg: BenchConfig) -> list[Row]:
    """The simulator's compiled physics + flight stack kernel (``sim_bridge.bench_physics``)."""
    from sim_bridge.bench_physics import bench_rows

    rows = bench_rows(cfg.physics_sizes, cfg.physics_steps)
    return [Row("simulator physics", **r) for r in rows]


def batch_scenario(n: int, duration_s: float):
    """The batch scenario for ``n`` vehicles, ``duration_s`` long: ``single_figure_eight`` for
    one vehicle (two obstacles, noisy sensing, Kalman filter), ``delta_formup`` for 8 (form-up
    from random starts), and for other sizes ``delta_formup`` with the ``n``-slot 3 m lattice and
    the random-start box grown with ``n^(1/3)``."""
    from companion.scenario import load_scenario, scenario_from_dict

    base = load_scenario("single_figure_eight" if n == 1 else "delta_formup")
    d = copy.deepcopy(base.raw)
    if n not in (1, 8):
        grow = (n / 8.0) ** (1.0 / 3.0)
        d["formation"] = {"slots_m": lattice_slots(n, jitter_m=0.0).tolist()}
        d["vehicles"] = {
            "count": n,
            "random_start": {
                "seed": 7,
                "centre_m": [0.0, 0.0, 20.0],
                "half_extent_m": [8.0 * grow, 8.0 * grow, 2.0 * grow],
            },
        }
    d["duration_s"] = float(duration_s)
    return scenario_from_dict(d, base.path)


def batch_rows(cfg: BenchConfig) -> list[Row]:
    """``run_batch`` speed, simulated seconds per wall second (the whole loop: guidance, model,
    recording), best of ``batch_repeat`` runs after a 0.1 s warm-up run."""
    from sim_bridge.batch import run_batch

    labels = {1: "figure-eight", 8: "delta form-up"}
    rows: list[Row] = []
    for n in cfg.batch_sizes:
        sc = batch_scenario(n, cfg.batch_duration_s)
        warm = replace(sc, duration_s=min(0.1, sc.duration_s))
        for model in cfg.batch_models:
            run_batch(warm, model)
            wall = min(run_batch(sc, model).wall_time_s for _ in range(max(1, cfg.batch_repeat)))
            size = f"{n} veh, {labels.get(n, 'lattice form-up')}"
            rows.append(Row("batch sim", f"run_batch {model}", size, sc.duration_s / wall, UNIT_RT))
    return rows


def sim_cpu_row(cfg: BenchConfig) -> Row:
    """The simulator serving 8 vehicles' MAVLink links in real time for ``sim_cpu_s``, as a
    subprocess with no clients connected (telemetry streaming, physics at 1 kHz)."""
    import re

    from flowswarm_lab.ports import free_udp_block

    seconds = cfg.sim_cpu_s
    base = free_udp_block(8)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_bridge",
            "--vehicles",
            "8",
            "--base-port",
            str(base),
            "--api-local-port-base",
            "0",
            "--gcs-local-port-base",
            "0",
            "--gcs-port",
            "0",
            "--no-zenoh",
            "--duration",
            str(seconds),
            "--status-period",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=seconds + 60,
    )
    m = re.search(r"\(([\d.]+)%\)", proc.stderr + proc.stdout)
    share = float(m.group(1)) if m else float("nan")
    return Row(
        "simulator MAVLink serving",
        "sim serving 8 MAVLink links, real time",
        "8 vehicles",
        share,
        UNIT_CORE,
        "< 25 %",
    )


# ------------------------------------------------------------------------------------------------
# Zenoh state latency between two processes
# ------------------------------------------------------------------------------------------------

_PUBLISHER_CODE = (
    "import sys; from flowswarm_lab.bench import zenoh_publisher_main as m; "
    "sys.exit(m(sys.argv[1:]))"
)


def zenoh_publisher_main(argv: list[str] | None = None) -> int:
    """The companion-like publisher of :func:`zenoh_latency_rows` (run in a subprocess): a peer
    :class:`~companion.bus.SwarmBus` on explicit endpoints, multicast scouting off, publishing its
    :class:`~companion.wire.VehicleState` at ``--rate-hz`` with ``send_time_s = time.time()``
    for ``--duration-s`` (the parent kills it by pid sooner)."""
    from companion.bus import BusConfig, SwarmBus
    from companion.wire import Health, Mode, VehicleState

    ap = argparse.ArgumentParser()
    ap.add_argument("--swarm", required=True)
    ap.add_argument("--id", type=int, required=True)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--pull", action="store_true", help="also take every peer's state, per tick")
    ap.add_argument("--mode", choices=("peer", "client", "router"), default="peer")
    a = ap.parse_args(argv)
    cfg = BusConfig(
        swarm=a.swarm, mode=a.mode, listen=a.listen, connect=a.connect, multicast_scouting=False
    )
    with SwarmBus(cfg, a.id, pull=a.pull) as bus:
        if a.mode == "router":  # routes only
            print("READY", flush=True)
            time.sleep(a.duration_s)
            return 0
        if a.pull:
            bus.subscribe_states()
        print("READY", flush=True)
        period = 1.0 / a.rate_hz
        start = time.monotonic()
        if a.pull:  # in phase on the wall clock's grid, as the companions tick
            start += period - time.time() % period
        seq = 0
        while time.monotonic() - start < a.duration_s:
            bus.publish_state(
                VehicleState(
                    vehicle_id=a.id,
                    seq=seq,
                    send_time_s=time.time(),
                    position_enu_m=(float(seq % 100), 0.0, 20.0),
                    velocity_enu_mps=(1.5, 0.0, 0.0),
                    mode=Mode.OFFBOARD,
                    health=Health.LINK_OK | Health.ARMED | Health.IN_AIR,
                )
            )
            seq += 1
            time.sleep(max(0.0, start + seq * period - time.monotonic()))
            if a.pull:
                bus.poll()
                bus.peers_snapshot()
    return 0


def _end_process(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` by its pid if it still runs, reap it, and check that it is gone."""
    if proc.poll() is None:
        try:
            os.kill(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=10)
    if proc.returncode is None:  # pragma: no cover - wait() either reaps or raises
        raise RuntimeError(f"zenoh publisher pid {proc.pid} did not end")


def _listening_bus(swarm: str):
    """A Zenoh peer listening on a free loopback port (another port if one was taken between
    probing and binding): ``(bus, endpoint)``."""
    import zenoh

    from companion.bus import BusConfig, SwarmBus

    for attempt in range(3):
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        try:
            cfg = BusConfig(swarm=swarm, listen=(endpoint,), multicast_scouting=False)
            return SwarmBus(cfg, 0), endpoint
        except zenoh.ZError:
            if attempt == 2:
                raise
    raise AssertionError("unreachable")


def _start_publisher(cfg, swarm, endpoint, first, err, ended) -> subprocess.Popen:
    """The publishing child, connected to ``endpoint``, once its first state has arrived
    (``first`` set); a child that exits first (its port taken) is reaped and another port
    tried, three times."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    for attempt in range(3):
        child = f"tcp/127.0.0.1:{free_tcp_port()}"
        args = ["--swarm", swarm, "--id", "1", "--listen", child, "--connect", endpoint]
        args += ["--rate-hz", str(cfg.latency_rate_hz), "--duration-s", str(cfg.latency_s + 60.0)]
        err.seek(0)
        err.truncate()
        proc = subprocess.Popen(
            [sys.executable, "-c", _PUBLISHER_CODE, *args],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
            cwd=str(REPO_ROOT),
        )
        deadline = time.monotonic() + 30.0
        while not first.wait(0.05) and proc.poll() is None:
            if time.monotonic() > deadline:
                _end_process(proc)
                if ended is not None:
                    ended.append(proc.pid)
                raise TimeoutError("no state from the zenoh publisher within 30 s")
        if first.is_set():
            return proc
        _end_process(proc)  # it exited (e.g. its port was taken): try another port
        if ended is not None:
            ended.append(proc.pid)
        if attempt == 2:
            err.seek(0)
            raise RuntimeError(f"zenoh publisher exited: {err.read()[-2000:]}")
    raise AssertionError("unreachable")


def zenoh_latency_rows(cfg: BenchConfig, ended: list[int] | None = None) -> list[Row]:
    """Zenoh state latency between two processes: a subprocess publishes ``VehicleState`` at
    ``latency_rate_hz``; this process (a peer listening on a free loopback port, which the child
    connects to; the child listens on another) records ``time.time() - send_time_s`` at reception
    for ``latency_s`` after 0.5 s of warm-up: p50 and p99. The child is killed by its pid and
    reaped in every case (its pid is appended to ``ended`` once it is)."""
    from companion.bus import SwarmBus

    swarm = "bench"
    lat: list[float] = []
    recording = threading.Event()
    first = threading.Event()

    def on_state(state: Any) -> None:
        if recording.is_set():
            lat.append(time.time() - state.send_time_s)
        first.set()

    bus: SwarmBus | None = None
    proc: subprocess.Popen | None = None
    with tempfile.TemporaryFile(mode="w+") as err:
        try:
            bus, endpoint = _listening_bus(swarm)
            bus.subscribe_states(on_state)
            proc = _start_publisher(cfg, swarm, endpoint, first, err, ended)
            time.sleep(0.5)
            recording.set()
            time.sleep(cfg.latency_s)
            recording.clear()
        finally:
            if proc is not None:
                _end_process(proc)
                if ended is not None and proc.pid not in ended:
                    ended.append(proc.pid)
            if bus is not None:
                bus.close()
    samples = np.array(lat)
    if samples.size == 0:
        raise RuntimeError("no zenoh state received while recording")
    size = f"{samples.size} msgs @ {cfg.latency_rate_hz:g} Hz"
    return [
        Row(
            "zenoh state latency",
            f"zenoh state latency p{q}",
            size,
            float(np.percentile(samples, q)),
            UNIT_S,
        )
        for q in (50, 99)
    ]


# ------------------------------------------------------------------------------------------------
# The table
# ------------------------------------------------------------------------------------------------


def _cpu_ticks(pid: int) -> int:
    """utime + stime of process ``pid`` (all its threads), in clock ticks (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def _resident_mb(pid: int) -> float:
    """Resident memory of process ``pid`` now (VmRSS, Linux /proc), MB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _startup_s(out: Path, k: int, spawned_wall_s: float) -> float:
    """From companion ``k``'s process start to its clock fitted to the autopilot's (its
    ``clock`` event: imports done, autopilot heard, streams set; ready to fly), s."""
    import json

    for line in (out / f"vehicle_{k}.events.jsonl").read_text().splitlines():
        e = json.loads(line)
        if e["event"] == "clock":
            return e["wall_s"] - spawned_wall_s
    return float("nan")


def _stack_shares(
    cfg: BenchConfig, zenoh: str, companion_args: tuple[str, ...] = ()
) -> tuple[dict[str, float], list[np.ndarray]]:
    """One live Table 3 flight (speed 1, the trajectory phase): CPU share (% of a core) of the
    simulator and of the companions together over ``stack_cpu_s`` (from /proc), each
    companion's resident memory (``rss_mb``, the mean) and start-up time (``startup_s``, the
    mean), and each companion's tick lateness records (ms of mission time) after they stopped."""
    import tempfile

    import yaml

    from companion.config import CONFIG_DIR
    from companion.records import read_ticks
    from flowswarm_lab.launcher import Launch

    d = yaml.safe_load((CONFIG_DIR / "paper_delta_obstacles.yaml").read_text())
    d["vehicle"] = str(CONFIG_DIR / d.get("vehicle", "vehicles/quad_table2.yaml"))
    d["mission"] = {"takeoff_at_s": 1.0, "offboard_at_s": 5.0, "trajectory_at_s": 18.0}
    d["duration_s"] = 20.0 + cfg.stack_cpu_s
    hz = os.sysconf("SC_CLK_TCK")
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-") as tmp:
        path = Path(tmp) / "stack.yaml"
        path.write_text(yaml.safe_dump(d))
        out = Path(tmp) / "run"
        with Launch(path, out, zenoh=zenoh, companion_args=companion_args) as launch:
            spawned = time.time()
            launch.start()
            while launch.tau() < 20.0:  # trajectory phase, 2 s in
                if launch.procs.sim.poll() is not None:
                    raise RuntimeError("the simulator exited")
                time.sleep(0.1)
            procs = {"sim": [launch.procs.sim]} | {
                "companions": list(launch.procs.companions.values())
            }
            pids = {k: [p.pid for p in v] for k, v in procs.items()}
            t0 = time.monotonic()
            a = {k: sum(_cpu_ticks(p) for p in v) for k, v in pids.items()}
            time.sleep(cfg.stack_cpu_s)
            b = {k: sum(_cpu_ticks(p) for p in v) for k, v in pids.items()}
            span = time.monotonic() - t0
            rss = float(np.mean([_resident_mb(p) for p in pids["companions"]]))
        startup = float(np.mean([_startup_s(out, k, spawned) for k in range(8)]))
        lates = []
        for k in range(8):
            rec = read_ticks(out / f"vehicle_{k}")
            if "late_ms" in rec:
                lates.append(rec["late_ms"])
    shares = {k: 100.0 * (b[k] - a[k]) / hz / span for k in a}
    return shares | {"rss_mb": rss, "startup_s": startup}, lates


def stack_cpu_rows(cfg: BenchConfig, zenoh: str = "peer") -> list[Row]:
    """The whole live stack on Table 3 at speed 1: the simulator and 8 companion processes
    (MAVLink over UDP, Zenoh peers or clients of the simulator's router (``zenoh``), setpoints
    at 50 Hz), CPU of every process over ``stack_cpu_s`` of the trajectory phase, from /proc.
    In the same run, the floor under a companion: the same flight with every companion's
    guidance off (``--no-guidance``: the same MAVLink streams in and setpoints out, the same
    Zenoh traffic, a position hold instead of the law). Every process is stopped."""
    group = "whole stack, live" + ("" if zenoh == "peer" else f" (zenoh {zenoh})")
    floor, _ = _stack_shares(cfg, zenoh, ("--no-guidance",))
    share, lates = _stack_shares(cfg, zenoh)
    n = 8
    each, floor_each = share["companions"] / n, floor["companions"] / n
    late = np.concatenate(lates) if lates else np.full(1, np.nan)
    return [
        Row(group, "simulator (8 vehicles, 1 kHz physics)", "50 Hz", share["sim"], UNIT_CORE),
        Row(group, "companion floor, each (I/O only)", "1 + 7 peers", floor_each, UNIT_CORE),
        Row(group, "companion, each (mean)", "1 + 7 peers", each, UNIT_CORE),
        Row(
            group,
            "companion / its floor",
            "ratio",
            each / floor_each if floor_each > 0 else float("nan"),
            UNIT_RATIO,
            "<= 1.5",
        ),
        Row(group, "companions, sum", f"{n} processes", share["companions"], UNIT_CORE),
        Row(
            group,
            "whole stack",
            f"sim + {n} companions",
            share["sim"] + share["companions"],
            UNIT_CORE,
            "< 100 % (one core)",
        ),
        Row(
            group, "companion resident memory", "each (mean)", share["rss_mb"], UNIT_MB,
            "< 150 MB",
        ),  # fmt: skip
        Row(
            group,
            "companion start-up (to the autopilot's clock)",
            "8 at once on the machine",
            share["startup_s"],
            UNIT_S,
        ),
        Row(group, "tick lateness p50", "mission time", np.percentile(late, 50) * 1e-3, UNIT_S),
        Row(group, "tick lateness p99", "mission time", np.percentile(late, 99) * 1e-3, UNIT_S),
    ]


def mesh_floor_rows(
    cfg: BenchConfig, ended: list[int] | None = None, zenoh: str = "peer"
) -> list[Row]:
    """The Zenoh network alone, the floor under the whole-stack rows: ``mesh_n`` processes,
    each a :class:`~companion.bus.SwarmBus` publishing its state at 50 Hz in phase and taking
    every peer's (pull mode, once per tick, as a companion does), nothing else; as peers
    (``zenoh="peer"``) or as clients of one more process, a router (``"router"``, counted
    in). CPU of all of them over ``mesh_cpu_s`` from /proc, after 3 s to connect. Every
    process is killed by its pid and reaped (pids appended to ``ended``)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    n = cfg.mesh_n
    ports = [free_tcp_port() for _ in range(n + 1)]
    procs: list[subprocess.Popen] = []
    hz = os.sysconf("SC_CLK_TCK")
    ep = [f"tcp/127.0.0.1:{p}" for p in ports]
    if zenoh == "router":  # the router (ep[n]), then n clients of it
        runs = [("router", ["--listen", ep[n]])] + [("client", ["--connect", ep[n]])] * n
    else:  # peer k listens on ep[k] and seeds from every earlier peer
        runs = [("peer", ["--listen", ep[k]]) for k in range(n)]
        for k, (_, links) in enumerate(runs):
            for j in range(k):
                links += ["--connect", ep[j]]
    try:
        for k, (mode, links) in enumerate(runs):
            args = ["--swarm", "benchmesh", "--id", str(k), "--pull", "--mode", mode, *links]
            args += ["--rate-hz", "50", "--duration-s", str(cfg.mesh_cpu_s + 60.0)]
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", _PUBLISHER_CODE, *args],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    env=env,
                    cwd=str(REPO_ROOT),
                )
            )
        time.sleep(3.0)
        if any(p.poll() is not None for p in procs):
            raise RuntimeError("a mesh process exited early (a port taken?)")
        t0 = time.monotonic()
        a = sum(_cpu_ticks(p.pid) for p in procs)
        time.sleep(cfg.mesh_cpu_s)
        b = sum(_cpu_ticks(p.pid) for p in procs)
        span = time.monotonic() - t0
    finally:
        for p in procs:
            _end_process(p)
            if ended is not None:
                ended.append(p.pid)
    share = 100.0 * (b - a) / hz / span
    if zenoh == "router":
        g, size = "whole stack, live (zenoh router)", f"{n} clients + router, 50 Hz"
    else:
        g, size = "whole stack, live", f"{n} peers x 50 Hz, 99 B"
    return [
        Row(g, "zenoh network alone, sum", size, share, UNIT_CORE),
        Row(g, "zenoh network alone, per vehicle", size, share / n, UNIT_CORE),
    ]


def _builders(cfg: BenchConfig) -> list[tuple[str, Callable[[], list[Row]]]]:
    out: list[tuple[str, Callable[[], list[Row]]]] = [
        ("guidance kernels", lambda: guidance_rows(cfg)),
        ("wire format", lambda: wire_rows(cfg)),
        ("obstacle sources", lambda: source_rows(cfg)),
        ("formation_command scaling", lambda: formation_rows(cfg)),
        ("VRB solve", lambda: vrb_rows(cfg)),
        ("slot allocation", lambda: slot_rows(cfg)),
        ("flow field", lambda: flow_rows(cfg)),
        ("avoidance laws", lambda: law_rows(cfg)),
        ("simulator physics", lambda: physics_rows(cfg)),
        ("batch sim", lambda: batch_rows(cfg)),
    ]
    if cfg.sim_cpu_s > 0:
        out.append(("simulator MAVLink serving", lambda: [sim_cpu_row(cfg)]))
    if cfg.latency_s > 0:
        out.append(("zenoh state latency", lambda: zenoh_latency_rows(cfg)))
    if cfg.mesh_cpu_s > 0:
        out.append(("zenoh mesh alone", lambda: mesh_floor_rows(cfg)))
    if cfg.stack_cpu_s > 0:
        out.append(("whole stack, live", lambda: stack_cpu_rows(cfg)))
        out.append(("zenoh router alone", lambda: mesh_floor_rows(cfg, zenoh="router")))
        out.append(("whole stack, live, router", lambda: stack_cpu_rows(cfg, "router")))
    return out


def run_all(cfg: BenchConfig, log: Callable[[str], None] | None = None) -> list[Row]:
    """Every group's rows, in table order; ``log`` gets one progress line per group."""
    rows: list[Row] = []
    t_start = time.perf_counter()
    for group, build in _builders(cfg):
        t0 = time.perf_counter()
        try:
            got = build()
        except Exception as exc:  # one broken group must not lose the others' rows
            got = [Row(group, f"{group} FAILED", "", float("nan"), "", f"{type(exc).__name__}")]
            if log is not None:
                log(f"bench: {group}: {type(exc).__name__}: {exc}")
        rows += got
        if log is not None:
            now = time.perf_counter()
            log(
                f"bench: {group}: {len(got)} rows in {now - t0:.1f} s (total {now - t_start:.0f} s)"
            )
    return rows


def print_rows(rows: list[Row], file=None) -> None:
    out = sys.stdout if file is None else file
    w = max(len(r.name) for r in rows) + 2
    head = f"{'benchmark':<{w}}{'size':<22}{'time/call':>12}   target"
    print(head, file=out)
    print("-" * (len(head) + 8), file=out)
    group = None
    for r in rows:
        if r.group != group:
            if group is not None:
                print(file=out)
            print(f"[{r.group}]", file=out)
            group = r.group
        print(f"{r.name:<{w}}{r.size:<22}{r.shown():>12}   {r.target}".rstrip(), file=out)


def write_json(rows: list[Row], path: str | Path) -> None:
    Path(path).write_text(json.dumps([r.as_dict() for r in rows], indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="fewer, shorter repeats (~1 min)")
    ap.add_argument("--json", metavar="PATH", help="also write the rows to PATH as JSON")
    a = ap.parse_args(argv)
    cfg = BenchConfig.quick() if a.quick else BenchConfig()
    t0 = time.perf_counter()
    rows = run_all(cfg, log=lambda s: print(s, file=sys.stderr, flush=True))
    print_rows(rows)
    if a.json:
        write_json(rows, a.json)
    print(f"bench: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The in-process rows of the benchmark table (:mod:`flowswarm_lab.bench`): the guidance kernels,
the wire formats, the obstacle sources' adapters, ``formation_command``, the VRB solve, slot
allocation, the flow field and every avoidance law at scale, the simulator's physics kernel and
its batch runs. No sockets, no subprocesses."""

from __future__ import annotations

import copy
import math
import time
import timeit
from dataclasses import replace

import numpy as np

from flowswarm_lab.bench_table import UNIT_RT, UNIT_S, BenchConfig, Row, _time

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

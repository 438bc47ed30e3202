"""In-process batch runs: a scenario flown by the guidance law against simulated vehicles, with no
sockets and no processes, as fast as the CPU allows.

The same scenario files and the same guidance code (:func:`companion.guidance.law.
formation_command`) as the live system. Vehicle model here: the paper's point mass. Sensing is
ideal (true obstacle states) or noisy detections fused by one obstacle tracker (the swarm shares
its detections, as the companions do over Zenoh). ENU, SI.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from companion.guidance.flow import ObstacleSet
from companion.guidance.law import Formation, formation_command
from companion.guidance.reference import trajectory_from_dict
from companion.guidance.vrb import formation_rms_error
from companion.scenario import Scenario
from sim_bridge.pointmass import PointMassSwarm
from sim_bridge.world import ObstacleStates, ObstacleWorld, sense


@dataclass
class RunRecord:
    """Time histories of one run (T samples, N vehicles, M obstacles, m edges)."""

    scenario: str
    t_s: np.ndarray  # (T,)
    position_m: np.ndarray  # (T, N, 3)
    velocity_mps: np.ndarray  # (T, N, 3)
    reference_m: np.ndarray  # (T, N, 3) r_i,d
    obstacle_position_m: np.ndarray  # (T, M, 3) true
    clearance_m: np.ndarray  # (T, N, M) vehicle centre to the obstacle's (physical) surface
    separation_m: np.ndarray  # (T,) minimum vehicle-to-vehicle distance (inf for N = 1)
    edge_distance_m: np.ndarray  # (T, m) distances along the rigid graph's edges
    formation_rms_m: np.ndarray  # (T,) RMS of the 3N-6 distance errors
    edges: np.ndarray  # (m, 2)
    lengths_m: np.ndarray  # (m,)
    f_h_n: np.ndarray  # (T, N) |f_h|
    obstacle_names: list[str] = field(default_factory=list)
    vehicle_radius_m: float = 0.0
    wall_time_s: float = 0.0

    @property
    def min_clearance_m(self) -> np.ndarray:
        """(M,) minimum over time and vehicles of the clearance to each obstacle."""
        if self.clearance_m.shape[-1] == 0:
            return np.zeros(0)
        return self.clearance_m.min(axis=(0, 1))

    @property
    def collisions(self) -> int:
        """Vehicle-obstacle contacts (vehicle radius reaching the surface) counted as events:
        rising edges of the per-pair "in contact" signal; plus vehicle-vehicle contacts."""
        contact = self.clearance_m < self.vehicle_radius_m  # (T, N, M)
        rising = np.sum(contact[0]) + np.sum(contact[1:] & ~contact[:-1])
        close = self.separation_m < 2.0 * self.vehicle_radius_m
        rising_vv = int(close[0]) + int(np.sum(close[1:] & ~close[:-1]))
        return int(rising) + rising_vv


def _obstacle_set(states: ObstacleStates) -> ObstacleSet:
    return ObstacleSet(
        position=states.position_m,
        velocity=states.velocity_mps,
        semi_axes=states.semi_axes_m,
        rotation=states.rotation,
        is_sphere=states.is_sphere,
        ids=states.ids,
    )


def _pairwise_min_distance(p: np.ndarray) -> float:
    n = p.shape[0]
    if n < 2:
        return float("inf")
    d = np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)
    return float(d[np.triu_indices(n, 1)].min())


def run_point_mass(
    sc: Scenario, seed: int = 0, progress: bool = False, record_every: int = 1
) -> RunRecord:
    """Fly ``sc`` with point-mass vehicles; returns the time histories."""
    if sc.sensing.kalman_filter:
        from companion.guidance.tracking import ObstacleTracker, TrackerConfig

    rng = np.random.default_rng(seed)
    world = ObstacleWorld(sc.obstacles)
    traj = trajectory_from_dict(sc.trajectory)
    gains = sc.guidance
    vp = sc.vehicle
    swarm = PointMassSwarm.at_rest(sc.initial_positions_m, vp.mass_kg, vp.gravity_mps2)
    masses = swarm.mass_kg
    formation = Formation.allocate(sc.slots_local_m, swarm.position_m, traj(0.0))
    law_state = None

    use_kf = sc.sensing.kalman_filter
    tracker = (
        ObstacleTracker(TrackerConfig(measurement_std_m=max(sc.sensing.noise_std_m, 1e-3)))
        if use_kf
        else None
    )
    sense_period = 1.0 / sc.sensing.rate_hz
    next_sense = 0.0

    steps = int(round(sc.duration_s / sc.dt_s))
    n_rec = steps // record_every + 1
    n, m, ne = sc.n_vehicles, len(world), formation.edges.shape[0]
    rec = {
        "t": np.zeros(n_rec),
        "p": np.zeros((n_rec, n, 3)),
        "v": np.zeros((n_rec, n, 3)),
        "rd": np.zeros((n_rec, n, 3)),
        "op": np.zeros((n_rec, m, 3)),
        "cl": np.zeros((n_rec, n, m)),
        "sep": np.zeros(n_rec),
        "ed": np.zeros((n_rec, ne)),
        "rms": np.zeros(n_rec),
        "fh": np.zeros((n_rec, n)),
    }
    t0 = time.perf_counter()
    last_print = t0
    k_rec = 0
    for k in range(steps + 1):
        t = k * sc.dt_s
        ref = traj(t)
        truth = world.states(t)
        if tracker is not None:
            if t + 1e-9 >= next_sense:
                next_sense += sense_period
                dets = sense(
                    world,
                    swarm.position_m,
                    t,
                    rng,
                    vp.sensing.radius_m,
                    vp.sensing.half_height_m,
                    sc.sensing.noise_std_m,
                )
                for det in dets:
                    if det.ids.size:
                        tracker.update(
                            t,
                            det.position_m,
                            ids=det.ids,
                            semi_axes=det.semi_axes_m,
                            rotations=det.rotation,
                        )
            tracks = tracker.tracks_at(t)
            obstacles = ObstacleSet(
                position=tracks.positions,
                velocity=tracks.velocities,
                semi_axes=tracks.semi_axes,
                rotation=tracks.rotations,
                is_sphere=np.ptp(tracks.semi_axes, axis=1) == 0
                if len(tracks.ids)
                else np.zeros(0, bool),
                ids=tracks.ids,
            )
        else:
            obstacles = _obstacle_set(truth)
        out = formation_command(
            ref,
            swarm.position_m,
            swarm.velocity_mps,
            masses,
            formation,
            obstacles,
            gains,
            vp.gravity_mps2,
            law_state,
            sc.dt_s,
        )
        law_state = out.state
        if k % record_every == 0:
            rec["t"][k_rec] = t
            rec["p"][k_rec] = swarm.position_m
            rec["v"][k_rec] = swarm.velocity_mps
            rec["rd"][k_rec] = out.r_d
            rec["op"][k_rec] = truth.position_m
            rec["cl"][k_rec] = world.surface_distance(swarm.position_m, t)
            rec["sep"][k_rec] = _pairwise_min_distance(swarm.position_m)
            rec["ed"][k_rec] = out.c + formation.lengths
            rec["rms"][k_rec] = formation_rms_error(
                swarm.position_m, formation.edges, formation.lengths
            )
            rec["fh"][k_rec] = np.linalg.norm(out.f_h, axis=1)
            k_rec += 1
        if k == steps:
            break
        swarm.step(out.f_cmd, sc.dt_s)
        if progress and time.perf_counter() - last_print > 0.5:
            last_print = time.perf_counter()
            sys.stderr.write(f"\r  {sc.name}: t = {t:6.1f} / {sc.duration_s:.0f} s")
            sys.stderr.flush()
    if progress:
        sys.stderr.write(f"\r  {sc.name}: t = {sc.duration_s:6.1f} / {sc.duration_s:.0f} s done\n")
    return RunRecord(
        scenario=sc.name,
        t_s=rec["t"][:k_rec],
        position_m=rec["p"][:k_rec],
        velocity_mps=rec["v"][:k_rec],
        reference_m=rec["rd"][:k_rec],
        obstacle_position_m=rec["op"][:k_rec],
        clearance_m=rec["cl"][:k_rec],
        separation_m=rec["sep"][:k_rec],
        edge_distance_m=rec["ed"][:k_rec],
        formation_rms_m=rec["rms"][:k_rec],
        edges=formation.edges,
        lengths_m=formation.lengths,
        f_h_n=rec["fh"][:k_rec],
        obstacle_names=[o.name for o in sc.obstacles],
        vehicle_radius_m=vp.radius_m,
        wall_time_s=time.perf_counter() - t0,
    )

"""In-process batch runs: a scenario flown by the guidance law against simulated vehicles, with no
sockets and no processes, as fast as the CPU allows.

The same scenario files and the same guidance code (:func:`companion.guidance.law.
formation_command`, :func:`companion.guidance.setpoints.setpoints_from_force`) as the live system.
Vehicle models: the paper's point mass (``f_cmd`` applied directly), or the full quadcopter with
its emulated PX4-style flight stack (``f_cmd`` -> the scenario's setpoint mode -> cascaded
controllers -> motors, 1 kHz). Sensing is ideal (true obstacle states) or noisy detections fused by
one obstacle tracker (the swarm shares its detections, as the companions do over Zenoh). ENU, SI.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field

import numpy as np

from companion.guidance.flow import ObstacleSet
from companion.guidance.law import Formation, LawState, formation_command
from companion.guidance.peers import extrapolate_peers
from companion.guidance.reference import trajectory_from_dict
from companion.guidance.setpoints import SetpointShaper
from companion.guidance.vrb import formation_rms_error
from companion.scenario import Scenario
from sim_bridge.contacts import Collision, ContactMonitor
from sim_bridge.pointmass import PointMassSwarm
from sim_bridge.world import ObstacleStates, ObstacleWorld, sense


@dataclass
class RunRecord:
    """Time histories of one run (T samples, N vehicles, M obstacles, m edges)."""

    scenario: str
    t_s: np.ndarray  # (T,)
    position_m: np.ndarray  # (T, N, 3)
    velocity_mps: np.ndarray  # (T, N, 3)
    attitude_wxyz: np.ndarray  # (T, N, 4) body -> ENU (identity for point masses)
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
    model: str = "point_mass"
    #: collision events found at the physics rate (:mod:`sim_bridge.contacts`)
    collision_events: list[Collision] = field(default_factory=list)

    @property
    def min_clearance_m(self) -> np.ndarray:
        """(M,) minimum over time and vehicles of the clearance to each obstacle."""
        if self.clearance_m.shape[-1] == 0:
            return np.zeros(0)
        return self.clearance_m.min(axis=(0, 1))

    @property
    def collisions(self) -> int:
        """Vehicle-obstacle and vehicle-vehicle contacts, each counted when it begins, found at
        the physics rate (1 kHz for quadcopters, every tick for point masses), not only at the
        record instants."""
        return len(self.collision_events)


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


class _PointMasses:
    """The paper's point masses: ``f_cmd`` integrated directly at the guidance rate."""

    def __init__(self, sc: Scenario):
        vp = sc.vehicle
        self.swarm = PointMassSwarm.at_rest(sc.initial_positions_m, vp.mass_kg, vp.gravity_mps2)
        self.masses = self.swarm.mass_kg
        self.tick_s = sc.dt_s

    @property
    def positions(self) -> np.ndarray:
        return self.swarm.position_m

    @property
    def velocities(self) -> np.ndarray:
        return self.swarm.velocity_mps

    @property
    def attitudes(self) -> np.ndarray:
        return np.tile([1.0, 0.0, 0.0, 0.0], (self.swarm.position_m.shape[0], 1))

    def apply(self, f_cmd: np.ndarray, yaw: float, contacts: ContactMonitor, t: float) -> None:
        """One tick of the paper's integration (the point mass's physics step), contacts
        checked at its end if one is possible."""
        sw = self.swarm
        a_max = float(np.max(np.linalg.norm(f_cmd, axis=1) / self.masses)) + sw.gravity_mps2
        contacts.advance(
            t,
            lambda: sw.position_m,
            sw.velocity_mps,
            self.tick_s,
            1,
            lambda _k: sw.step(f_cmd, self.tick_s),
            max_accel_mps2=a_max,
        )


class _Quadcopters:
    """Table 2 quadcopters under the emulated flight stack, hovering at the initial positions at
    t = 0 (in OFFBOARD, as after take-off); each guidance tick maps ``f_cmd`` to the scenario's
    setpoint mode (through a :class:`SetpointShaper`, which keeps the ``position_velocity``
    reference state between ticks) and runs the 1 kHz kernel for one setpoint period."""

    def __init__(self, sc: Scenario, yaw0: float):
        from sim_bridge.flight_stack import Swarm

        vp = sc.vehicle
        n = sc.n_vehicles
        self.vp = vp
        self.mapping = sc.setpoints
        self.shaper = SetpointShaper(self.mapping)
        self.swarm = Swarm(vp, n, positions_enu_m=sc.initial_positions_m, yaw_rad=yaw0)
        self.swarm.state.motor_speed[:] = vp.hover_motor_speed_radps
        self.swarm.state.landed[:] = False
        self.masses = np.full(n, vp.mass_kg)
        self.tick_s = self.mapping.period_s
        self.steps_per_tick = int(round(self.tick_s / self.swarm.dt_s))
        if abs(self.steps_per_tick * self.swarm.dt_s - self.tick_s) > 1e-9:
            raise ValueError("setpoints.period_s must be a whole number of 1 ms physics steps")

    @property
    def positions(self) -> np.ndarray:
        return self.swarm.state.pos.copy()

    @property
    def velocities(self) -> np.ndarray:
        return self.swarm.state.vel.copy()

    @property
    def attitudes(self) -> np.ndarray:
        return self.swarm.state.quat.copy()

    def apply(self, f_cmd: np.ndarray, yaw: float, contacts: ContactMonitor, t: float) -> None:
        """One setpoint period of the 1 kHz kernel, contacts checked at every physics step in
        which one is possible."""
        from sim_bridge.flight_stack import ControllerSetpoint

        sp = self.shaper.setpoints(
            f_cmd,
            self.swarm.state.pos,
            self.swarm.state.vel,
            yaw,
            self.masses,
            self.vp.max_thrust_n,
            self.vp.gravity_mps2,
        )
        for i in range(len(sp)):  # per vehicle: the same conversion a MAVLink link makes
            if sp.mode == "attitude_thrust":
                csp = ControllerSetpoint.attitude(sp.quaternion_wxyz[i], float(sp.thrust_norm[i]))
            else:
                csp = ControllerSetpoint.trajectory(
                    None if np.isnan(sp.position_m[i, 0]) else sp.position_m[i],
                    None if np.isnan(sp.velocity_mps[i, 0]) else sp.velocity_mps[i],
                    None if np.isnan(sp.acceleration_mps2[i, 0]) else sp.acceleration_mps2[i],
                    yaw_rad=float(sp.yaw_rad[i]),
                )
            self.swarm.setpoints.set(i, csp)
        st = self.swarm.state
        contacts.advance(
            t, lambda: st.pos, st.vel, self.swarm.dt_s, self.steps_per_tick, self.swarm.step
        )


def _tracks_to_obstacles(tracks) -> ObstacleSet:
    return ObstacleSet(
        position=tracks.positions,
        velocity=tracks.velocities,
        semi_axes=tracks.semi_axes,
        rotation=tracks.rotations,
        is_sphere=np.ptp(tracks.semi_axes, axis=1) == 0 if len(tracks.ids) else np.zeros(0, bool),
        ids=tracks.ids,
    )


#: What a peer's shared snapshot carries as its acceleration (``run_batch(peer_acceleration=)``):
#: "commanded" ``(f_cmd - f_g) / m`` of its own row at the publication tick (f_h + f_s + f_c over
#: m: the acceleration it asks for), "applied" ``(f_h + f_s) / m`` (the wire's force_enu_n over m),
#: "measured" its true velocity change over the last tick (what an autopilot estimate would give).
PEER_ACCELERATIONS = ("commanded", "applied", "measured")


class _PeerShare:
    """Peer states shared at a lower rate than the law ticks (``run_batch(peer_period_s=)``).

    Vehicle j publishes a snapshot (its true position and velocity, and the acceleration
    ``acceleration`` names) every ``period_s``, staggered: at the first tick at or after
    ``j period / N + k period`` (and every vehicle at t = 0). Delivery is immediate (no latency, no
    loss). Each vehicle runs the law over its own true state and the other vehicles' last
    snapshots flown to the present by :func:`extrapolate_peers` (``horizon_s``; 0 holds them),
    with its own LawState, and applies its own row of the result.
    """

    def __init__(self, n: int, period_s: float, acceleration: str | None, horizon_s: float) -> None:
        self.period_s, self.acceleration, self.horizon_s = period_s, acceleration, horizon_s
        self.phase_s = np.arange(n) * (period_s / n)
        self.slot = np.full(n, np.iinfo(np.int64).min)
        self.p, self.v, self.a = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3))
        self.stamp_s = np.zeros(n)
        self.states: list[LawState | None] = [None] * n
        self.last_velocity: np.ndarray | None = None

    def command(self, t, ref, pos, vel, masses, formation, obstacles, gains, g, dt):
        """``(f_cmd, r_d, f_h)`` (N, 3) of this tick, row i from vehicle i's own view."""
        slot = np.floor((t - self.phase_s) / self.period_s + 1e-9).astype(np.int64)
        pub = slot != self.slot
        self.slot = slot
        self.p[pub], self.v[pub], self.stamp_s[pub] = pos[pub], vel[pub], t
        if self.acceleration == "measured":
            if self.last_velocity is not None:
                self.a[pub] = (vel[pub] - self.last_velocity[pub]) / dt
            self.last_velocity = vel.copy()
        view_p, view_v = extrapolate_peers(
            self.p,
            self.v,
            self.a if self.acceleration else None,
            t - self.stamp_s,
            self.horizon_s,
        )
        f_cmd, f_h = np.empty_like(pos), np.empty_like(pos)
        out = None
        for i in range(pos.shape[0]):
            own_p, own_v = view_p[i].copy(), view_v[i].copy()
            view_p[i], view_v[i] = pos[i], vel[i]
            out = formation_command(
                ref, view_p, view_v, masses, formation, obstacles, gains, g, self.states[i], dt
            )
            view_p[i], view_v[i] = own_p, own_v
            self.states[i] = out.state
            f_cmd[i], f_h[i] = out.f_cmd[i], out.f_h[i]
            if pub[i] and self.acceleration == "commanded":
                self.a[i] = (out.f_cmd[i] - out.f_g[i]) / masses[i]
            elif pub[i] and self.acceleration == "applied":
                self.a[i] = (out.f_h[i] + out.f_s[i]) / masses[i]
        assert out is not None
        return f_cmd, out.r_d, f_h


def run_batch(
    sc: Scenario,
    model: str | None = None,
    seed: int = 0,
    progress: bool = False,
    record_period_s: float = 0.05,
    peer_period_s: float | None = None,
    peer_acceleration: str | None = None,
    peer_horizon_s: float = 1.0,
) -> RunRecord:
    """Fly ``sc`` in-process with ``model`` ("point_mass" | "quadcopter"; default: the
    scenario's) and return the time histories (sampled every ``record_period_s``).

    ``peer_period_s``: None (default) evaluates the law once per tick over every vehicle's true
    state. A period (s) shares peer states only every ``peer_period_s`` (staggered over the
    vehicles) and evaluates the law once per vehicle over its own true state and its peers' last
    snapshots, extrapolated with ``peer_acceleration`` (None: constant velocity; one of
    :data:`PEER_ACCELERATIONS`) for at most ``peer_horizon_s`` (0: held); see :class:`_PeerShare`.
    """
    share = None
    if peer_period_s is not None:
        if not (np.isfinite(peer_period_s) and peer_period_s > 0.0):
            raise ValueError(f"peer_period_s must be finite and > 0, got {peer_period_s}")
        if peer_acceleration is not None and peer_acceleration not in PEER_ACCELERATIONS:
            raise ValueError(
                f"peer_acceleration must be None or one of {PEER_ACCELERATIONS}, "
                f"got {peer_acceleration!r}"
            )
        if not (np.isfinite(peer_horizon_s) and peer_horizon_s >= 0.0):
            raise ValueError(f"peer_horizon_s must be finite and >= 0, got {peer_horizon_s}")
        share = _PeerShare(sc.n_vehicles, float(peer_period_s), peer_acceleration, peer_horizon_s)
    model = sc.model if model is None else model
    rng = np.random.default_rng(seed)
    world = ObstacleWorld(sc.obstacles)
    traj = trajectory_from_dict(sc.trajectory)
    gains = sc.guidance
    vp = sc.vehicle
    ref0 = traj(0.0)
    if model == "point_mass":
        vehicles: _PointMasses | _Quadcopters = _PointMasses(sc)
    elif model == "quadcopter":
        vehicles = _Quadcopters(sc, float(ref0.yaw))
    else:
        raise ValueError(f"unknown vehicle model {model!r} (point_mass | quadcopter)")
    masses = vehicles.masses
    contacts = ContactMonitor(world, vp.radius_m, 2.0 * vp.arm_length_m)
    contacts.check(0.0, vehicles.positions)
    formation = Formation.allocate(sc.slots_local_m, vehicles.positions, ref0)
    law_state = None

    tracker = None
    if sc.sensing.kalman_filter:
        from companion.guidance.tracking import ObstacleTracker, TrackerConfig

        tracker = ObstacleTracker(
            TrackerConfig(measurement_std_m=max(sc.sensing.noise_std_m, 1e-3))
        )
    sense_period = 1.0 / sc.sensing.rate_hz
    next_sense = 0.0

    tick = vehicles.tick_s
    steps = int(round(sc.duration_s / tick))
    record_every = max(1, int(round(record_period_s / tick)))
    n_rec = steps // record_every + 1
    n, m, ne = sc.n_vehicles, len(world), formation.edges.shape[0]
    rec = {
        "t": np.zeros(n_rec),
        "p": np.zeros((n_rec, n, 3)),
        "v": np.zeros((n_rec, n, 3)),
        "q": np.zeros((n_rec, n, 4)),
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
        t = k * tick
        ref = traj(t)
        truth = world.states(t)
        pos, vel = vehicles.positions, vehicles.velocities
        if tracker is not None:
            if t + 1e-9 >= next_sense:
                next_sense += sense_period
                dets = sense(
                    world,
                    pos,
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
            obstacles = _tracks_to_obstacles(tracker.tracks_at(t))
        else:
            obstacles = _obstacle_set(truth)
        if share is None:
            out = formation_command(
                ref, pos, vel, masses, formation, obstacles, gains, vp.gravity_mps2, law_state, tick
            )
            law_state = out.state
            f_cmd, r_d, f_h = out.f_cmd, out.r_d, out.f_h
        else:
            f_cmd, r_d, f_h = share.command(
                t, ref, pos, vel, masses, formation, obstacles, gains, vp.gravity_mps2, tick
            )
        if k % record_every == 0:
            rec["t"][k_rec] = t
            rec["p"][k_rec] = pos
            rec["v"][k_rec] = vel
            rec["q"][k_rec] = vehicles.attitudes
            rec["rd"][k_rec] = r_d
            rec["op"][k_rec] = truth.position_m
            rec["cl"][k_rec] = world.surface_distance(pos, t)
            rec["sep"][k_rec] = _pairwise_min_distance(pos)
            if share is None:
                rec["ed"][k_rec] = out.c + formation.lengths
            else:  # the true distances (each vehicle's law saw its own)
                e = formation.edges
                rec["ed"][k_rec] = np.linalg.norm(pos[e[:, 0]] - pos[e[:, 1]], axis=1)
            rec["rms"][k_rec] = formation_rms_error(pos, formation.edges, formation.lengths)
            rec["fh"][k_rec] = np.linalg.norm(f_h, axis=1)
            k_rec += 1
        if k == steps:
            break
        vehicles.apply(f_cmd, float(ref.yaw), contacts, t)
        if progress and time.perf_counter() - last_print > 0.5:
            last_print = time.perf_counter()
            sys.stderr.write(f"\r  {sc.name} ({model}): t = {t:6.1f} / {sc.duration_s:.0f} s")
            sys.stderr.flush()
    if progress:
        sys.stderr.write(
            f"\r  {sc.name} ({model}): t = {sc.duration_s:6.1f} / {sc.duration_s:.0f} s done\n"
        )
    return RunRecord(
        scenario=sc.name,
        t_s=rec["t"][:k_rec],
        position_m=rec["p"][:k_rec],
        velocity_mps=rec["v"][:k_rec],
        attitude_wxyz=rec["q"][:k_rec],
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
        model=model,
        collision_events=contacts.collisions,
    )


def run_point_mass(sc: Scenario, seed: int = 0, progress: bool = False) -> RunRecord:
    """:func:`run_batch` with the paper's point masses."""
    return run_batch(sc, "point_mass", seed, progress)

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


class QuadcopterSwarm:
    """Table 2 quadcopters under the emulated flight stack, in flight at ``positions`` with
    ``velocities`` at t = 0 (in OFFBOARD, as after take-off); each guidance tick maps ``f_cmd``
    to the setpoint mode of ``mapping`` (through a :class:`SetpointShaper`, which keeps the
    ``position_velocity`` reference state between ticks) and runs the 1 kHz kernel for one
    setpoint period. The batch runs and the campaign's quadcopter model
    (:mod:`flowswarm_lab.batch_flight`) fly it."""

    def __init__(self, vp, mapping, positions: np.ndarray, yaw0: float,
                 velocities: np.ndarray | None = None):  # fmt: skip
        from sim_bridge.flight_stack import Swarm

        n = positions.shape[0]
        self.vp = vp
        self.mapping = mapping
        self.shaper = SetpointShaper(self.mapping)
        self.swarm = Swarm(vp, n, positions_enu_m=positions, yaw_rad=yaw0)
        self.swarm.state.motor_speed[:] = vp.hover_motor_speed_radps
        self.swarm.state.landed[:] = False
        if velocities is not None:
            self.swarm.state.vel[:] = velocities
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

    def command(self, f_cmd: np.ndarray, yaw: float) -> None:
        """``f_cmd`` (N, 3) as the setpoints of the next period, converted per vehicle as a
        MAVLink link does."""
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

    def apply(self, f_cmd: np.ndarray, yaw: float, contacts: ContactMonitor, t: float) -> None:
        """One setpoint period of the 1 kHz kernel, contacts checked at every physics step in
        which one is possible."""
        self.command(f_cmd, yaw)
        st = self.swarm.state
        contacts.advance(
            t, lambda: st.pos, st.vel, self.swarm.dt_s, self.steps_per_tick, self.swarm.step
        )

    def step(self, f_cmd: np.ndarray, dt_s: float, yaw: float = 0.0) -> None:
        """:meth:`PointMassSwarm.step`'s face: one setpoint period (``dt_s`` must be it)."""
        if abs(dt_s - self.tick_s) > 1e-9:
            raise ValueError(f"a quadcopter steps a setpoint period ({self.tick_s} s), not {dt_s}")
        self.command(f_cmd, yaw)
        self.swarm.step(self.steps_per_tick)

    @property
    def position_m(self) -> np.ndarray:
        return self.swarm.state.pos

    @property
    def velocity_mps(self) -> np.ndarray:
        return self.swarm.state.vel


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

    def edge_distances(self, pos: np.ndarray, formation: Formation) -> np.ndarray:
        """The true distances along the graph's edges (each vehicle's law saw its own)."""
        e = formation.edges
        return np.linalg.norm(pos[e[:, 0]] - pos[e[:, 1]], axis=1)


class _WholeSwarmLaw:
    """The law evaluated once per tick over every vehicle's true state (``run_batch``'s
    default), with the same interface as :class:`_PeerShare`."""

    def __init__(self) -> None:
        self.state: LawState | None = None
        self.c: np.ndarray | None = None  # the last tick's distance errors along the edges

    def command(self, t, ref, pos, vel, masses, formation, obstacles, gains, g, dt):
        """``(f_cmd, r_d, f_h)`` (N, 3) of this tick."""
        out = formation_command(
            ref, pos, vel, masses, formation, obstacles, gains, g, self.state, dt
        )
        self.state, self.c = out.state, out.c
        return out.f_cmd, out.r_d, out.f_h

    def edge_distances(self, pos: np.ndarray, formation: Formation) -> np.ndarray:
        """The distances along the graph's edges the law saw at the last tick."""
        return self.c + formation.lengths


def _peer_share(
    n: int, period_s: float | None, acceleration: str | None, horizon_s: float
) -> _PeerShare | None:
    """The peer sharing ``run_batch``'s arguments ask for (None: none), arguments checked."""
    if period_s is None:
        return None
    if not (np.isfinite(period_s) and period_s > 0.0):
        raise ValueError(f"peer_period_s must be finite and > 0, got {period_s}")
    if acceleration is not None and acceleration not in PEER_ACCELERATIONS:
        raise ValueError(
            f"peer_acceleration must be None or one of {PEER_ACCELERATIONS}, got {acceleration!r}"
        )
    if not (np.isfinite(horizon_s) and horizon_s >= 0.0):
        raise ValueError(f"peer_horizon_s must be finite and >= 0, got {horizon_s}")
    return _PeerShare(n, float(period_s), acceleration, horizon_s)


def _vehicle_model(sc: Scenario, model: str, yaw0: float) -> _PointMasses | QuadcopterSwarm:
    """The simulated vehicles of ``model`` ("point_mass" | "quadcopter"), initial yaw ``yaw0``."""
    if model == "point_mass":
        return _PointMasses(sc)
    if model == "quadcopter":
        return QuadcopterSwarm(sc.vehicle, sc.setpoints, sc.initial_positions_m, yaw0)
    raise ValueError(f"unknown vehicle model {model!r} (point_mass | quadcopter)")


class _Sensing:
    """What the law sees of the obstacles: their true states (ideal sensing), or the tracks of
    one obstacle tracker fed, at each sensing instant, the noisy detections of every vehicle."""

    def __init__(self, sc: Scenario, world: ObstacleWorld, rng: np.random.Generator) -> None:
        self.sc, self.world, self.rng = sc, world, rng
        self.tracker = None
        if sc.sensing.kalman_filter:
            from companion.guidance.tracking import ObstacleTracker, TrackerConfig

            self.tracker = ObstacleTracker(
                TrackerConfig(measurement_std_m=max(sc.sensing.noise_std_m, 1e-3))
            )
        self.period_s = 1.0 / sc.sensing.rate_hz
        self.next_s = 0.0

    def obstacles(self, t: float, pos: np.ndarray, truth: ObstacleStates) -> ObstacleSet:
        """The obstacles at ``t`` with the vehicles at ``pos`` (N, 3); ``truth``: their states."""
        if self.tracker is None:
            return _obstacle_set(truth)
        if t + 1e-9 >= self.next_s:
            self.next_s += self.period_s
            vs = self.sc.vehicle.sensing
            dets = sense(
                self.world,
                pos,
                t,
                self.rng,
                vs.radius_m,
                vs.half_height_m,
                self.sc.sensing.noise_std_m,
            )
            for det in dets:
                if det.ids.size:
                    self.tracker.update(
                        t,
                        det.position_m,
                        ids=det.ids,
                        semi_axes=det.semi_axes_m,
                        rotations=det.rotation,
                    )
        from companion.guidance.tracking import track_obstacles

        return track_obstacles(self.tracker.tracks_at(t))


def _history(n_rec: int, n: int, m: int, ne: int) -> dict[str, np.ndarray]:
    """Zeroed time histories of ``n_rec`` samples (N vehicles, M obstacles, ``ne`` edges)."""
    return {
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


class _BatchRun:
    """One run of :func:`run_batch`: the world, the vehicles, the law and what it sees, and the
    time histories, advanced one guidance tick at a time by :meth:`step`."""

    def __init__(
        self,
        sc: Scenario,
        model: str,
        seed: int,
        record_period_s: float,
        share: _PeerShare | None,
    ) -> None:
        self.sc, self.model = sc, model
        rng = np.random.default_rng(seed)
        self.world = ObstacleWorld(sc.obstacles)
        self.traj = trajectory_from_dict(sc.trajectory)
        vp = sc.vehicle
        ref0 = self.traj(0.0)
        self.vehicles = _vehicle_model(sc, model, float(ref0.yaw))
        self.contacts = ContactMonitor(self.world, vp.radius_m, 2.0 * vp.arm_length_m)
        self.contacts.check(0.0, self.vehicles.positions)
        self.formation = Formation.allocate(sc.slots_local_m, self.vehicles.positions, ref0)
        self.law: _WholeSwarmLaw | _PeerShare = _WholeSwarmLaw() if share is None else share
        self.sensing = _Sensing(sc, self.world, rng)
        self.tick_s = self.vehicles.tick_s
        self.steps = int(round(sc.duration_s / self.tick_s))
        self.record_every = max(1, int(round(record_period_s / self.tick_s)))
        n_rec = self.steps // self.record_every + 1
        ne = self.formation.edges.shape[0]
        self.rec = _history(n_rec, sc.n_vehicles, len(self.world), ne)
        self.k_rec = 0

    def step(self, k: int) -> None:
        """Tick ``k``: the law's command from the present state (recorded at a record instant),
        then flown for one tick, except at the last tick."""
        t = k * self.tick_s
        ref = self.traj(t)
        truth = self.world.states(t)
        pos, vel = self.vehicles.positions, self.vehicles.velocities
        obstacles = self.sensing.obstacles(t, pos, truth)
        masses, gains, g = self.vehicles.masses, self.sc.guidance, self.sc.vehicle.gravity_mps2
        f_cmd, r_d, f_h = self.law.command(
            t, ref, pos, vel, masses, self.formation, obstacles, gains, g, self.tick_s
        )
        if k % self.record_every == 0:
            self._sample(t, pos, vel, r_d, truth, f_h)
        if k < self.steps:
            self.vehicles.apply(f_cmd, float(ref.yaw), self.contacts, t)

    def _sample(
        self,
        t: float,
        pos: np.ndarray,
        vel: np.ndarray,
        r_d: np.ndarray,
        truth: ObstacleStates,
        f_h: np.ndarray,
    ) -> None:
        """One record instant."""
        rec, k, formation = self.rec, self.k_rec, self.formation
        rec["t"][k] = t
        rec["p"][k] = pos
        rec["v"][k] = vel
        rec["q"][k] = self.vehicles.attitudes
        rec["rd"][k] = r_d
        rec["op"][k] = truth.position_m
        rec["cl"][k] = self.world.surface_distance(pos, t)
        rec["sep"][k] = _pairwise_min_distance(pos)
        rec["ed"][k] = self.law.edge_distances(pos, formation)
        rec["rms"][k] = formation_rms_error(pos, formation.edges, formation.lengths)
        rec["fh"][k] = np.linalg.norm(f_h, axis=1)
        self.k_rec += 1

    def record(self, wall_time_s: float) -> RunRecord:
        """The run's :class:`RunRecord` (the samples recorded so far)."""
        rec, k, sc = self.rec, self.k_rec, self.sc
        return RunRecord(
            scenario=sc.name,
            t_s=rec["t"][:k],
            position_m=rec["p"][:k],
            velocity_mps=rec["v"][:k],
            attitude_wxyz=rec["q"][:k],
            reference_m=rec["rd"][:k],
            obstacle_position_m=rec["op"][:k],
            clearance_m=rec["cl"][:k],
            separation_m=rec["sep"][:k],
            edge_distance_m=rec["ed"][:k],
            formation_rms_m=rec["rms"][:k],
            edges=self.formation.edges,
            lengths_m=self.formation.lengths,
            f_h_n=rec["fh"][:k],
            obstacle_names=[o.name for o in sc.obstacles],
            vehicle_radius_m=sc.vehicle.radius_m,
            wall_time_s=wall_time_s,
            model=self.model,
            collision_events=self.contacts.collisions,
        )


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
    share = _peer_share(sc.n_vehicles, peer_period_s, peer_acceleration, peer_horizon_s)
    model = sc.model if model is None else model
    run = _BatchRun(sc, model, seed, record_period_s, share)
    t0 = time.perf_counter()
    last_print = t0
    for k in range(run.steps + 1):
        run.step(k)
        if k < run.steps and progress and time.perf_counter() - last_print > 0.5:
            last_print = time.perf_counter()
            t = k * run.tick_s
            sys.stderr.write(f"\r  {sc.name} ({model}): t = {t:6.1f} / {sc.duration_s:.0f} s")
            sys.stderr.flush()
    if progress:
        sys.stderr.write(
            f"\r  {sc.name} ({model}): t = {sc.duration_s:6.1f} / {sc.duration_s:.0f} s done\n"
        )
    return run.record(time.perf_counter() - t0)


def run_point_mass(sc: Scenario, seed: int = 0, progress: bool = False) -> RunRecord:
    """:func:`run_batch` with the paper's point masses."""
    return run_batch(sc, "point_mass", seed, progress)

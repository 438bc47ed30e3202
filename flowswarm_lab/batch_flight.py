"""Flying a batch of campaign encounters at once under one avoidance law: the vectorised obstacle
tracker (held equal to the companion's by a test) and the batched point-mass flight."""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

import flowswarm_lab.rivals  # noqa: F401  (registers the rival laws with the guidance core)
from companion.guidance import avoidance
from companion.guidance.flow import ObstacleSet
from companion.guidance.law import PRESETS, Formation, LawGains, formation_command
from companion.guidance.reference import FormationState, trajectory_from_dict
from companion.guidance.tracking import (
    ObstacleTracker,
    TrackerConfig,
    cv_initial_covariance,
    cv_predict,
    cv_update,
)
from companion.guidance.vrb import edge_lengths
from flowswarm_lab.encounter_metrics import (
    edge_error_fraction_series,
    formation_rms_series,
    min_separation,
    path_length_ratio,
    reform_time,
    rms_after,
    rms_jerk,
)
from flowswarm_lab.encounters import (
    CampaignConfig,
    Encounter,
    Setup,
    encounter_end_time,
)
from sim_bridge.batch import QuadcopterSwarm
from sim_bridge.pointmass import PointMassSwarm
from sim_bridge.world import ellipsoid_surface_distance, in_sensing_region

# ================================================================================================
# Obstacle tracking
# ================================================================================================


class VectorTracker:
    """:class:`~companion.guidance.tracking.ObstacleTracker`'s bookkeeping for a campaign,
    vectorised over every obstacle of a batch: per obstacle id one constant-velocity Kalman
    filter (the companion's :func:`~companion.guidance.tracking.cv_predict` and
    :func:`~companion.guidance.tracking.cv_update`), a new track (velocity 0,
    ``initial_velocity_std_mps``) on the first detection and on one after more than
    ``coast_timeout_s`` without, tracks older than that left out. Detections always carry the
    true id (id association), so this is the tracker's whole behaviour, equal to
    ObstacleTracker's to round-off (``tests/test_campaign.py``).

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
            self.P[k] = cv_initial_covariance(self.r[k], self.cfg.initial_velocity_std_mps)
            self.t_state[k] = t_s
            self.last[k] = t_s
            if fresh.all():
                return
            k, zk = idx[~fresh], z[~fresh]
        else:
            k, zk = idx, z
        x, p = cv_predict(self.x[k], self.P[k], t_s - self.t_state[k], self.cfg.accel_psd_m2ps3)
        self.x[k], self.P[k] = cv_update(x, p, zk, self.r[k])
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


class _BatchSensing:
    """What the law sees of a batch's obstacles: the tracker's live tracks, fed at each sensing
    tick with the noisy detections of the vehicles of each obstacle's own encounter (the noise
    drawn up front by :meth:`Batch.noise`)."""

    def __init__(self, batch: Batch, cfg: CampaignConfig, setup: Setup):
        self.batch, self.setup = batch, setup
        sense_k = _sense_ticks(cfg)
        self.is_sense = np.full(cfg.steps + 1, -1, dtype=np.intp)
        self.is_sense[sense_k] = np.arange(sense_k.size)
        self.noise = batch.noise(sense_k.size)
        if cfg.tracker == "vectorised":
            self.tracker: VectorTracker | CompanionTrackers = VectorTracker(
                np.maximum(batch.obs_sigma, 1e-3)
            )
        else:
            self.tracker = CompanionTrackers(
                np.maximum(batch.obs_sigma, 1e-3), batch.obs_enc, batch.obs_axes, batch.obs_rot
            )
        self.m_all = batch.obs_p0.shape[0]
        self.empty = ObstacleSet.empty()

    def obstacles(self, k: int, t: float, pos: np.ndarray) -> ObstacleSet:
        """The obstacles the law sees at tick ``k`` (time ``t``), the vehicles at ``pos``."""
        batch = self.batch
        s = self.is_sense[k]
        if s >= 0 and self.m_all:
            self._detect(s, t, pos)
        if self.m_all:
            ids, op, ov = self.tracker.estimates(t)
        else:
            ids, op, ov = np.zeros(0, np.intp), None, None
        if not ids.size:
            return self.empty
        return ObstacleSet(
            position=op,
            velocity=ov,
            semi_axes=batch.obs_axes[ids],
            rotation=batch.obs_rot[ids],
            is_sphere=batch.obs_sphere[ids],
            ids=ids,
        )

    def _detect(self, s: int, t: float, pos: np.ndarray) -> None:
        """Sensing instant ``s``: the detections of every same-encounter pair in the sensing
        region, fused into the tracker."""
        batch, setup = self.batch, self.setup
        truth = batch.obs_p0 + batch.obs_v * t
        seen = batch.same & in_sensing_region(
            pos, truth, batch.obs_bound, setup.sensing_radius_m, setup.sensing_half_height_m
        )
        sv, so = np.nonzero(seen)
        if sv.size:
            # The companion's fusion: one update per tick, the detections of one id averaged.
            m_all = self.m_all
            z = truth[so] + self.noise[s, batch.pair_id[sv, so]]
            cnt = np.bincount(so, minlength=m_all)
            zs = np.stack([np.bincount(so, z[:, c], minlength=m_all) for c in range(3)], 1)
            ids = np.flatnonzero(cnt)
            self.tracker.update(t, ids, zs[ids] / cnt[ids, None])


#: flowswarm's own law: the flow field under the ``flowswarm`` preset (companion.guidance.law).
OWN_LAW = "flowswarm"


def campaign_laws() -> tuple[str, ...]:
    """The laws a campaign flies: flowswarm's own, then every avoidance law of the guidance core
    (read at call time, the rivals included once registered)."""
    return (OWN_LAW, *avoidance.AVOIDANCE_LAWS)


def law_gains(base: LawGains, law: str, tuned: dict[str, dict[str, Any]]) -> LawGains:
    """The gains ``law`` flies with: the scenario's ``base`` under the law's preset (``flowswarm``
    for flowswarm's own law, ``paper`` for every other: the paper's flow and the rivals fly
    Algorithm 1's tail as the paper has it), then the law's tuned values (the campaign file's
    ``tuned`` section, :mod:`flowswarm_lab.tuning`) on top."""
    preset = "flowswarm" if law == OWN_LAW else "paper"
    over = {**PRESETS[preset], **tuned.get(law, {})}
    return dataclasses.replace(base, avoidance="flow" if law == OWN_LAW else law, **over)


def vehicle_model(
    cfg: CampaignConfig, setup: Setup, positions: np.ndarray, velocities: np.ndarray
) -> PointMassSwarm | QuadcopterSwarm:
    """The campaign's vehicles (``model`` of the campaign file), in flight at the given states:
    the paper's point masses, or the scenario's quadcopter under the emulated flight stack
    through the scenario's setpoint mode (the companion's, ``position_velocity`` by default)."""
    if cfg.model == "quadcopter":
        if abs(setup.setpoints.period_s - cfg.dt_s) > 1e-9:
            period = setup.setpoints.period_s
            raise ValueError(f"the quadcopter model flies the setpoint period ({period} s) as "
                             f"its guidance tick, not dt_s = {cfg.dt_s}")  # fmt: skip
        return QuadcopterSwarm(setup.vehicle, setup.setpoints, positions, 0.0, velocities)
    masses = np.full(positions.shape[0], setup.mass_kg)
    return PointMassSwarm(positions, velocities, masses, setup.gravity_mps2)


def fly_batch(
    batch: Batch,
    law: str,
    cfg: CampaignConfig,
    setup: Setup,
    keep: Iterable[int] = (),
) -> dict[str, Any]:
    """Fly every encounter of ``batch`` with avoidance law ``law``; per-encounter results, the
    law's compute time and the decimated trajectories of the encounters in ``keep`` (indices)."""
    gains = law_gains(setup.gains, law, cfg.tuned)
    dt, steps = cfg.dt_s, cfg.steps
    refs = _references(cfg)
    form = batch.formation
    n = batch.n
    masses = np.full(n, setup.mass_kg)
    g = setup.gravity_mps2
    r_d0 = refs[0].position + form.slots_local_m
    swarm = vehicle_model(cfg, setup, r_d0.copy(), np.tile(refs[0].velocity, (n, 1)))
    sensing = _BatchSensing(batch, cfg, setup)
    pos_hist = np.zeros((steps + 1, n, 3))
    rd_hist = np.zeros((steps + 1, n, 3))
    acc_hist = np.zeros((steps, n, 3))
    state = None
    fc_time = 0.0
    t_wall = time.perf_counter()
    for k in range(steps + 1):
        t = k * dt
        pos, vel = swarm.position_m, swarm.velocity_mps
        obstacles = sensing.obstacles(k, t, pos)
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
        swarm.step(out.f_cmd, dt)  # (the campaign's references keep yaw 0)
    wall = time.perf_counter() - t_wall
    t_s = np.arange(steps + 1) * dt
    results, traj_out = _batch_results(batch, cfg, setup, t_s, pos_hist, rd_hist, acc_hist, keep)
    return {
        "law": law,
        "results": results,
        "fc_time_s": fc_time,
        "vehicle_ticks": n * (steps + 1),
        "encounter_ticks": len(batch.encounters) * (steps + 1),
        "wall_s": wall,
        "trajectories": traj_out,
    }


def _batch_results(
    batch: Batch,
    cfg: CampaignConfig,
    setup: Setup,
    t_s: np.ndarray,
    pos_hist: np.ndarray,
    rd_hist: np.ndarray,
    acc_hist: np.ndarray,
    keep: Iterable[int],
) -> tuple[list[dict[str, Any]], dict[int, dict[str, Any]]]:
    """Per-encounter results of a flown batch (time histories at ``t_s``), and the trajectories
    of the encounters in ``keep`` (indices), decimated to 0.1 s and in each encounter's own
    frame."""
    enc_min, enc_tmin, enc_hit = batch_clearance(batch, pos_hist, t_s)
    results = []
    keep = set(keep)
    traj_out: dict[int, dict[str, Any]] = {}
    dec = max(1, int(round(0.1 / cfg.dt_s)))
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
    return results, traj_out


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
    final = np.linalg.norm(pos[-1] - ref[-1], axis=1)  # each vehicle from its slot at the end
    res: dict[str, Any] = {
        "index": enc.index,
        "collided": bool(math.isfinite(collision_time_s)),
        "collision_time_s": collision_time_s if math.isfinite(collision_time_s) else None,
        "min_clearance_m": min_clearance_m,
        "min_clearance_time_s": min_clearance_time_s,
        "path_ratio": path_length_ratio(pos, ref),
        "rms_jerk_mps3": rms_jerk(acc, cfg.dt_s),
        "final_slot_error_m": float(final.mean()),
        "stalled": bool(final.max() > cfg.stall_slot_error_m),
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
            "edge_reform_time_s": reform_time(
                t_s, edge_error_fraction_series(pos, enc.edges, enc.lengths_m), t_end,
                cfg.success_edge_fraction,
            ),
        }  # fmt: skip
    res["success"] = joint_success(res, cfg)
    return res


def joint_success(res: dict[str, Any], cfg: CampaignConfig) -> bool:
    """Joint success of one encounter, as the rigid-formation literature reports it: no
    collision, no vehicle-vehicle contact, no vehicle left behind its slot (stalled: more than
    ``stall_slot_error_m`` from it at the end), and a formation back within
    ``success_edge_fraction`` on every edge within ``success_within_s`` of the encounter's end
    (and staying there)."""
    if res["collided"] or res["stalled"] or res.get("vehicle_contact", False):
        return False
    if "edge_reform_time_s" not in res:
        return True
    t = res["edge_reform_time_s"]
    return bool(math.isfinite(t) and t <= cfg.success_within_s)

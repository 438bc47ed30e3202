"""What a companion takes from the sensors: the swarm's shared detections (its own sensor's and
its neighbours', the perception sources'), the ADS-B traffic and range sensors heard on its
autopilot link, merged into its obstacle tracker once a tick, and the obstacle set the law
avoids; and the watch on its own sensor (``safety.on_sensor_loss``).

:class:`SharedSensing` is a part of :class:`companion.app.Companion`: it uses the companion's
``sc``, ``vp``, ``cfg``, ``vid``, ``tracker``, ``local_sources``, ``counters``, ``link``, ``bus``,
its detection queue and latches (``_detections``, ``_lock``, ``_ghosts``, ``_near_sensors``,
``_own_batch_s``, ``_perception_batches``, ``_sensing_on``, ``_sensor_lost``, ``_hold_here``,
``_outsiders``, ``_tracker_updates``, ``_fused_stamps``) and its ``tau``, ``swarm_now``,
``event`` and ``_land``.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from companion import wire
from companion.guidance.flow import ObstacleSet
from companion.guidance.kernels import screen_merge
from companion.guidance.rotations import quat_to_dcm, yaw_from_quat
from companion.guidance.tracking import track_obstacles

#: Detection batches kept between two ticks (the oldest are dropped beyond it).
DETECTION_QUEUE = 64
#: The deceleration of a sensor-loss hold (m/s^2, PX4's MPC_ACC_HOR default): the setpoint
#: brakes along the vehicle's path and holds where it stops, as PX4's Hold does, not where the
#: vehicle was when the sensor went quiet (a position step there, flying at 1.7 m/s, overshot
#: by 0.7 m and flew back in the live test).
HOLD_BRAKE_MPS2 = 3.0
#: A departed peer is assumed to hold its last position (PX4's offboard-loss failsafe) and is
#: kept as a stationary sphere obstacle of this many vehicle radii for ``ghost_timeout_s``.
GHOST_RADIUS_FACTOR = 2.0


def braking(
    p0: np.ndarray, v0: np.ndarray, t_s: float, decel_mps2: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Position, velocity and acceleration ``t_s`` after braking began at ``p0``, ``v0`` with a
    constant deceleration along ``v0``: at the stopping point ``p0 + v0 |v0| / (2 a)``, still,
    from ``|v0| / a`` on."""
    speed = float(np.linalg.norm(v0))
    t_stop = speed / decel_mps2
    if t_s >= t_stop:
        return p0 + v0 * (0.5 * t_stop), np.zeros(3), np.zeros(3)
    t = max(t_s, 0.0)
    a = v0 * (-decel_mps2 / speed)
    return p0 + v0 * t + 0.5 * a * t * t, v0 + a * t, a


def screen_seen_reference(
    pos: np.ndarray,
    seers: np.ndarray,
    ids: np.ndarray,
    axes: np.ndarray,
    quat: np.ndarray,
    radius: float,
    half_height: float,
    max_radius: float,
    margin: float,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, bool, int, int]:
    """The screening and merge of a tick's detections, in numpy: the reference of
    :func:`kernels.screen_merge`, which the companion runs (``tests/test_kernels.py`` holds
    them equal).

    Screening: a detection larger than ``max_radius`` is no obstacle (``n_oversized``); one
    outside the sensing cylinder (``radius``, ``half_height``) of the vehicle that saw it
    (``seers``), by more than its size (at most ``max_radius``) plus ``margin``, was not seen by
    that sensor (``n_outside``). Merge, one tracker update per tick: the swarm's sensors see
    the same obstacle several times per tick. The measurements of one id (>= 0) are averaged
    (k of them: noise / sqrt(k), so the filter's sigma stays conservative), with the first
    one's shape; unknown ids (-1) pass one by one. Returns ``(positions, ids, semi_axes,
    quaternions, identity, n_oversized, n_outside)``: the ids ascending, then the unknown ones
    in their order; ``identity``: every orientation kept is the identity."""
    d = pos - seers
    size = axes.max(axis=1)
    small = size <= max_radius  # a 1 km claim is no obstacle
    reach = np.minimum(size, max_radius) + margin
    inside = (np.hypot(d[:, 0], d[:, 1]) <= radius + reach) & (
        np.abs(d[:, 2]) <= half_height + reach
    )
    n_over, n_out = int(np.sum(~small)), int(np.sum(small & ~inside))
    ok = small & inside
    pos, ids, axes, quat = pos[ok], ids[ok], axes[ok], quat[ok]
    known = ids >= 0
    uniq, first, inv = np.unique(ids[known], return_index=True, return_inverse=True)
    mean = np.zeros((uniq.size, 3))
    np.add.at(mean, inv, pos[known])
    mean /= np.bincount(inv, minlength=uniq.size)[:, None]
    z = np.concatenate([mean, pos[~known]])
    quat = np.concatenate([quat[known][first], quat[~known]])
    identity = not quat[:, 1:].any() and bool((quat[:, 0] > 0.0).all())
    return (
        z,
        np.concatenate([uniq, ids[~known]]),
        np.concatenate([axes[known][first], axes[~known]]),
        quat,
        identity,
        n_over,
        n_out,
    )


class SharedSensing:
    """The sensing part of a :class:`companion.app.Companion` (see the module notes)."""

    def _enqueue(self, batch: wire.DetectionBatch, own_heartbeat: bool) -> None:
        """Into the tracker's queue (the oldest dropped, counted, when it is full); an own
        sensor's batch (empty ones too) is its heartbeat."""
        with self._lock:
            if len(self._detections) == DETECTION_QUEUE:
                self.counters.reject("detections_queue_full")
            self._detections.append(batch)
            if own_heartbeat:
                self._own_batch_s = max(self._own_batch_s, batch.t_s)

    def _on_detections(self, batch: wire.DetectionBatch) -> None:
        self._enqueue(batch, batch.vehicle_id == self.vid)

    def _on_perception(self, batch: wire.DetectionBatch) -> None:
        """A batch of a source that is not a vehicle: its obstacles count where this vehicle's
        own sensing region reaches (they are checked against it, as the own sensor's are), and
        it is no heartbeat of the own sensor."""
        self._enqueue(dataclasses.replace(batch, vehicle_id=self.vid), False)
        self._perception_batches += 1

    def _on_local_report(self, batch: wire.DetectionBatch, heartbeat: bool) -> None:
        """A report of a source on the autopilot link (:class:`LocalSources`), as a batch of
        this vehicle: into the tracker's queue, and a range sensor's (``heartbeat``) on to the
        swarm bus for the peers, as the simulator's sensor batches go."""
        self._enqueue(batch, heartbeat)
        if heartbeat and self.bus is not None:
            try:
                self.bus.publish_detections(batch)
            except Exception:  # noqa: BLE001 - a bus problem must not stop guidance
                self.counters.reject("publish_detections")

    def _sensor_wanted(self, vid: int) -> bool:
        """Whether a sensor's detections are worth decoding: this vehicle's own, or a member
        peer's that was near enough at the last tick (:meth:`_note_near_sensors`)."""
        return vid == self.vid or vid in self._near_sensors

    def _heartbeat_wanted(self, vid: int) -> bool:
        """Whether a batch without detections is worth decoding: only the own sensor's, whose
        heartbeat the sensor watch needs; a neighbour's or a perception source's tells this
        vehicle nothing."""
        return vid == self.vid

    def _note_near_sensors(self, me: np.ndarray, peers: dict[int, np.ndarray]) -> None:
        """The peers whose sensing cylinders come within ``detection_margin_m`` of this
        vehicle's: an obstacle they see is in, or about to enter, this vehicle's own region.
        The others' batches are skipped before decoding, so shared sensing costs a companion
        its neighbours' sensors, not the whole swarm's."""
        sens, margin = self.vp.sensing, self.cfg.detection_margin_m
        near = set()
        for vid, p in peers.items():
            d = p - me
            if (
                math.hypot(d[0], d[1]) <= 2.0 * sens.radius_m + margin
                and abs(d[2]) <= 2.0 * sens.half_height_m + margin
            ):
                near.add(vid)
        self._near_sensors = frozenset(near)

    def _check_sensor(self) -> None:
        """Sensor health: no batch from the own sensor (the simulator or the perception source
        sends one every sensing period, empty or not) for ``safety.sensor_timeout_s`` of swarm
        time raises SENSOR_LOST and applies ``safety.on_sensor_loss``."""
        if not self._sensing_on:
            return
        now = self.swarm_now()
        if not math.isfinite(self._own_batch_s):
            self._own_batch_s = now  # the timeout runs from the first tick
        age = now - self._own_batch_s
        lost = age > self.sc.safety.sensor_timeout_s
        if lost == self._sensor_lost:
            return
        self._sensor_lost = lost
        action = self.sc.safety.on_sensor_loss
        self._hold_here = None
        if lost:
            self.event("sensor_lost", age_s=round(age, 3), action=action)
            self.link.send_statustext(f"flowswarm: obstacle sensor lost: {action}", 4)
        else:
            self.event("sensor_back")
            self.link.send_statustext("flowswarm: obstacle sensor back", 6)

    def _on_sensor_loss(self, st) -> bool:
        """True when the sensor-loss action replaces guidance this tick."""
        action = self.sc.safety.on_sensor_loss
        if not self._sensor_lost or action == "continue":
            return False
        if action == "land":
            self._land()
            return True
        now = self.swarm_now()
        if self._hold_here is None:  # "hold": brake to a stop, then hold there
            self._hold_here = (now, st.position_m.copy(), st.velocity_mps.copy())
        p, v, a = braking(*self._hold_here[1:], now - self._hold_here[0], HOLD_BRAKE_MPS2)
        self.link.send_position_hold(p, yaw_from_quat(st.quaternion_wxyz), v, a)
        return True

    def _drain_detections(self, positions: dict[int, np.ndarray]) -> None:
        self.local_sources.flush()  # this tick's OBSTACLE_DISTANCE_3D points, clustered
        with self._lock:
            batches = list(self._detections)
            self._detections.clear()
        sens = self.vp.sensing
        keep = []
        for b in batches:
            seer = positions.get(b.vehicle_id)
            if seer is None:
                self.counters.reject("detections_unknown_vehicle")
                continue
            if len(b):
                keep.append((b, seer))
        if not keep:
            return
        pos = np.concatenate([b.position_enu_m for b, _ in keep], dtype=float)
        seers = np.repeat(np.array([p for _, p in keep]), [len(b) for b, _ in keep], axis=0)
        ids = np.concatenate([b.ids for b, _ in keep])
        axes = np.concatenate([b.semi_axes_m for b, _ in keep], dtype=float)
        quat = np.concatenate([b.quat_wxyz for b, _ in keep], dtype=float)
        z, ids, axes, quat, identity, n_over, n_out = screen_merge(
            pos, seers, ids, axes, quat, sens.radius_m, sens.half_height_m,
            self.sc.sensing.max_obstacle_radius_m, self.cfg.detection_margin_m,
        )  # fmt: skip
        for reason, n_bad in (
            ("detection_oversized", n_over),
            ("detection_outside_sensing", n_out),
        ):
            if n_bad:
                self.counters.rejected[reason] = self.counters.rejected.get(reason, 0) + n_bad
        if ids.size == 0:
            return
        t_det = max(b.t_s for b, _ in keep)
        self._tracker_updates += 1
        self._fused_stamps.extend(b.t_s for b, _ in keep)  # (their reaction latency)
        velocities, velocity_std = self.local_sources.velocities_for(ids, t_det)
        # every sphere comes with the identity, which is what no rotation means to the tracker
        rotations = None if identity else quat_to_dcm(quat)
        self.tracker.update(
            t_det - self.cfg.epoch_s,
            z,
            ids=ids,
            semi_axes=axes,
            rotations=rotations,
            velocities=velocities,  # ADS-B traffic's own
            velocity_std_mps=velocity_std,
            return_tracks=False,  # _obstacles predicts them to the tick's time
            now=self.tau(),  # nothing from the future (the bus has checked it too)
        )

    def _obstacles(self, tau: float) -> ObstacleSet:
        tracks = self.tracker.states_at(max(tau, self.tracker.latest_time_s or tau))
        sets = [track_obstacles(tracks)] if tracks.ids.size else []
        with self._lock:
            ghosts = {
                k: v for k, v in self._ghosts.items() if tau - v[1] < self.cfg.ghost_timeout_s
            }
        if self._outsiders:
            pos = np.array([p for p, _ in self._outsiders.values()])
            vel = np.array([v for _, v in self._outsiders.values()])
            sets.append(
                ObstacleSet.spheres(
                    pos,
                    vel,
                    GHOST_RADIUS_FACTOR * self.vp.radius_m,
                    ids=[20_000 + k for k in self._outsiders],
                )
            )
        if ghosts:
            pos = np.array([g[0] for g in ghosts.values()])
            sets.append(
                ObstacleSet.spheres(
                    pos,
                    np.zeros_like(pos),
                    GHOST_RADIUS_FACTOR * self.vp.radius_m,
                    ids=[10_000 + k for k in ghosts],
                )
            )
        return ObstacleSet.concat(*sets) if sets else ObstacleSet.empty()

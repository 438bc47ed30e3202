"""The obstacle sources a companion hears on its autopilot link (``sensing.sources``: ``adsb``,
``range``, ``range3d``), bound to the link: each ``ADSB_VEHICLE`` / ``OBSTACLE_DISTANCE`` /
``OBSTACLE_DISTANCE_3D`` (the points of a tick together) is converted
(:mod:`companion.obstacle_sources`), counted by source and by reason when dropped, and handed on
as a detection batch of this vehicle, exactly as the swarm bus's batches are. ADS-B velocities,
which the batch format does not carry, are kept by track id for the tracker
(:meth:`LocalSources.velocities_for`).

Runs on the thread that polls the link (the companion's main loop).
"""

from __future__ import annotations

import math
import threading
from collections import Counter
from collections.abc import Callable

import numpy as np

from companion import obstacle_sources as src
from companion.frames import MapProjection
from companion.guidance.rotations import yaw_from_quat
from companion.wire import DetectionBatch, WireError

#: An ADS-B velocity older than this (swarm time) is no longer given to the tracker, s.
ADSB_VELOCITY_MAX_AGE_S = 2.0
#: ADS-B aircraft whose velocities are kept at once (those heard within
#: ADSB_VELOCITY_MAX_AGE_S; beyond: ``adsb_too_many_aircraft``, the report dropped)
MAX_AIRCRAFT = 256
#: OBSTACLE_DISTANCE_3D points taken per tick (the rest: ``range3d_overflow``): clustering
#: grows with their square.
MAX_POINTS_PER_TICK = 256
#: Points not flushed within this (swarm time, s) are dropped unused.
POINTS_MAX_AGE_S = 0.1


class LocalSources:
    """``deliver(batch, heartbeat)`` receives every converted report: ``heartbeat`` True for
    a range sensor's (it sends one every period, obstacles or not: its silence is a lost
    sensor), False for ADS-B traffic (a receiver is silent when the sky is empty)."""

    def __init__(
        self,
        sensing,
        link,
        vehicle_id: int,
        projection: MapProjection,
        now: Callable[[], float],
        deliver: Callable[[DetectionBatch, bool], None],
    ) -> None:
        self.sources = tuple(s for s in sensing.sources if s in ("adsb", "range", "range3d"))
        self._sensing, self._link, self._vid = sensing, link, int(vehicle_id)
        self._projection, self._now, self._deliver = projection, now, deliver
        self.received: Counter = Counter()  # reports per source
        self.rejected: Counter = Counter()  # dropped messages per reason
        self._lock = threading.Lock()
        self._velocities: dict[int, tuple[float, np.ndarray, float]] = {}
        if "adsb" in self.sources:
            link.on_message("ADSB_VEHICLE", self._on_adsb)
        if "range" in self.sources:
            link.on_message("OBSTACLE_DISTANCE", self._on_range)
        self._points: list[tuple[np.ndarray, int]] = []  # this tick's OBSTACLE_DISTANCE_3D
        self._points_t = math.nan
        if "range3d" in self.sources:
            link.on_message(f"UNKNOWN_{src.OBSTACLE_DISTANCE_3D_ID}", self._on_point)

    def _on_adsb(self, msg) -> None:
        t = self._now()
        if not math.isfinite(t):
            self.rejected["adsb_no_clock"] += 1
            return
        report = src.adsb_report(msg, self._projection, t, self._sensing.adsb)
        if isinstance(report, str):
            self.rejected[report] += 1
            return
        if np.isfinite(report.velocity_enu_mps[0, 0]):
            with self._lock:
                if len(self._velocities) >= MAX_AIRCRAFT:  # a busy sky: forget the old ones
                    self._velocities = {
                        k: v
                        for k, v in self._velocities.items()
                        if t - v[0] <= ADSB_VELOCITY_MAX_AGE_S
                    }
                    if len(self._velocities) >= MAX_AIRCRAFT:
                        self.rejected["adsb_too_many_aircraft"] += 1
                        return
                self._velocities[int(report.ids[0])] = (
                    t,
                    report.velocity_enu_mps[0].copy(),
                    report.velocity_std_mps,
                )
        self._hand_on(report, heartbeat=False)

    def _on_range(self, msg) -> None:
        t = self._now()
        st = self._link.state
        if not (math.isfinite(t) and st.valid):
            self.rejected["range_no_pose"] += 1  # the sensor's pose is the vehicle's
            return
        yaw = float(yaw_from_quat(st.quaternion_wxyz))
        report = src.range_report(msg, st.position_m, yaw, t, self._sensing.range_sensor)
        if isinstance(report, str):
            self.rejected[report] += 1
            return
        self._hand_on(report, heartbeat=True)

    def _on_point(self, msg) -> None:
        point = src.decode_obstacle_distance_3d(msg.get_msgbuf())
        if isinstance(point, str):
            self.rejected[point] += 1
            return
        if point.system_id != self._link.target_system:
            self.rejected["range3d_other_system"] += 1
            return
        st, t = self._link.state, self._now()
        if not (math.isfinite(t) and st.valid):
            self.rejected["range3d_no_pose"] += 1
            return
        origin = self._link.origin_offset_enu_m  # known once the vehicle's state is valid
        enu = src.point_enu(point, st.position_m, st.quaternion_wxyz, origin)
        if isinstance(enu, str):
            self.rejected[enu] += 1
            return
        if self._points and t - self._points_t > POINTS_MAX_AGE_S:
            self._points = []  # nobody flushed them (guidance is not running): old news
        if len(self._points) >= MAX_POINTS_PER_TICK:
            self.rejected["range3d_overflow"] += 1
            return
        self._points.append((enu, point.obstacle_id))
        self._points_t = t

    def flush(self) -> None:
        """The OBSTACLE_DISTANCE_3D points heard since the last call, clustered into one
        report (the companion calls it once a tick, before it reads its detections)."""
        if not self._points:
            return
        pts = np.array([p for p, _ in self._points])
        ids = np.array([i for _, i in self._points])
        self._points = []
        centres, radii, track_ids = src.cluster_points(pts, ids, self._sensing.range_sensor)
        k = len(radii)
        report = src.Report("range3d", self._points_t, track_ids, centres, radii,
                            np.full((k, 3), np.nan))  # fmt: skip
        self._hand_on(report, heartbeat=False)

    def _hand_on(self, report: src.Report, heartbeat: bool) -> None:
        k = len(report)
        try:
            batch = DetectionBatch(
                vehicle_id=self._vid,
                t_s=report.t_s,
                ids=report.ids,
                position_enu_m=report.position_enu_m,
                semi_axes_m=np.repeat(report.radius_m[:, None], 3, axis=1),
                quat_wxyz=np.tile([1.0, 0.0, 0.0, 0.0], (k, 1)),
            )
        except WireError as exc:  # a value the batch format cannot hold
            self.rejected[f"{report.source}_{exc.reason}"] += 1
            return
        self.received[report.source] += 1
        self._deliver(batch, heartbeat)

    def velocities_for(self, ids: np.ndarray, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """The measured velocities (K, 3; NaN rows: none) and their standard deviations (K,)
        of the tracks ``ids`` at swarm time ``t_s`` (ADS-B aircraft heard within
        :data:`ADSB_VELOCITY_MAX_AGE_S`)."""
        vel = np.full((len(ids), 3), np.nan)
        std = np.ones(len(ids))
        with self._lock:
            if not self._velocities:
                return vel, std
            for j, tid in enumerate(np.asarray(ids).tolist()):
                got = self._velocities.get(tid)
                if got is not None and t_s - got[0] <= ADSB_VELOCITY_MAX_AGE_S:
                    vel[j], std[j] = got[1], got[2]
        return vel, std

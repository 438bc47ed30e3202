"""The scenario's obstacles presented through the sources a real vehicle has
(``sensing.sources``), on each vehicle's MAVLink links, as PX4 and ArduPilot forward them:

* ``adsb``: every obstacle marked ``traffic: true`` is an aircraft whose ADS-B receiver
  reports reach every vehicle: one ``ADSB_VEHICLE`` per aircraft every
  :data:`ADSB_PERIOD_S` on all its links (the GCS shows traffic too), true position and
  velocity (a transponder reports its own GNSS fix), geometric altitude, all validity flags.
* ``range``: each vehicle carries a 360 degree range sensor in its horizontal plane
  (:func:`sim_bridge.world.range_scan`: 72 sectors of 5 degrees, the vehicle's sensing radius
  as its range, the scenario's sensing noise), sent as ``OBSTACLE_DISTANCE`` in
  ``MAV_FRAME_BODY_FRD`` every sensing period on its onboard links, as PX4's
  ``OBSTACLE_DISTANCE`` stream sends its fused proximity data. A sensor failed with
  ``MAV_CMD_INJECT_FAILURE`` (distance sensor) sends nothing.

The ``zenoh`` source (the simulator's detections on the swarm bus) is the server's own; with
``adsb`` on, the traffic obstacles leave it (they are seen by ADS-B instead).
"""

from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mav

from companion import frames
from companion.obstacle_sources import (
    ADSB_ALTITUDE_GEOMETRIC,
    ADSB_VALID_ALTITUDE,
    ADSB_VALID_COORDS,
    ADSB_VALID_HEADING,
    ADSB_VALID_VELOCITY,
    ADSB_VERTICAL_VELOCITY_VALID,
    MAV_FRAME_BODY_FRD,
    OBSTACLE_DISTANCE_SECTORS,
)
from sim_bridge.world import ObstacleWorld, range_scan

#: ADS-B reports per aircraft: 2 Hz, the rate of 1090ES airborne position messages.
ADSB_PERIOD_S = 0.5
ADSB_FLAGS = (
    ADSB_VALID_COORDS
    | ADSB_VALID_ALTITUDE
    | ADSB_VALID_HEADING
    | ADSB_VALID_VELOCITY
    | ADSB_VERTICAL_VELOCITY_VALID
)
RANGE_INCREMENT_DEG = 360.0 / OBSTACLE_DISTANCE_SECTORS
RANGE_MIN_CM = 20


class SourcePresenter:
    """Schedules and encodes the ADS-B and range messages of every vehicle."""

    def __init__(
        self,
        world: ObstacleWorld,
        sources: tuple[str, ...],
        projection: frames.MapProjection,
        max_range_m: float,
        noise_std_m: float,
        rng: np.random.Generator,
    ) -> None:
        self.world = world
        self.adsb = "adsb" in sources
        self.range = "range" in sources
        self.projection = projection
        self.max_range_m = float(max_range_m)
        self.noise_std_m = float(noise_std_m)
        self.rng = rng
        self.traffic = np.array([o.traffic for o in world.specs], dtype=bool)
        self.icao = [o.icao_address for o in world.specs]
        self._next_adsb = 0.0

    def adsb_fields(self, t_obstacle_s: float) -> list[tuple]:
        """The ``ADSB_VEHICLE`` fields of every traffic obstacle at obstacle time ``t``."""
        if not self.traffic.any():
            return []
        st = self.world.states(t_obstacle_s)
        out = []
        for k in np.flatnonzero(self.traffic):
            lat, lon, alt = self.projection.enu_to_geodetic(st.position_m[k]).tolist()
            v = st.velocity_mps[k]
            course = math.degrees(math.atan2(v[0], v[1])) % 360.0  # clockwise from north
            out.append(
                (
                    self.icao[k],
                    round(lat * 1e7),
                    round(lon * 1e7),
                    ADSB_ALTITUDE_GEOMETRIC,
                    round(alt * 1e3),
                    round(course * 100.0) % 36000,
                    min(round(math.hypot(v[0], v[1]) * 100.0), 65535),
                    max(-32768, min(round(v[2] * 100.0), 32767)),
                    f"OBST{k:04d}".encode(),
                    mav.ADSB_EMITTER_TYPE_UAV,
                    0,  # tslc: heard just now
                    ADSB_FLAGS,
                    1200,  # squawk: VFR
                )
            )
        return out

    def adsb_due(self, t_s: float) -> bool:
        if not self.adsb or t_s + 1e-9 < self._next_adsb:
            return False
        self._next_adsb += ADSB_PERIOD_S
        if self._next_adsb <= t_s:
            self._next_adsb = t_s + ADSB_PERIOD_S
        return True

    def send_adsb(self, endpoints, t_obstacle_s: float) -> None:
        fields = self.adsb_fields(t_obstacle_s)
        for ep in endpoints:
            for lk in ep.links:
                for f in fields:
                    lk.send(lk.mav.adsb_vehicle_encode(*f))

    def range_distances_cm(
        self, positions: np.ndarray, yaws_enu: np.ndarray, t_obstacle_s: float
    ) -> np.ndarray:
        """(N, 72) ``OBSTACLE_DISTANCE.distances`` (cm): ``max_distance + 1`` where clear."""
        scan = range_scan(
            self.world,
            positions,
            yaws_enu,
            t_obstacle_s,
            self.rng,
            self.max_range_m,
            self.noise_std_m,
            OBSTACLE_DISTANCE_SECTORS,
            RANGE_INCREMENT_DEG,
        )
        hi = self.max_range_cm
        cm = np.where(np.isfinite(scan), np.rint(scan * 100.0), hi + 1)
        return np.clip(cm, RANGE_MIN_CM, hi + 1).astype(np.int64)

    @property
    def max_range_cm(self) -> int:
        return int(round(self.max_range_m * 100.0))

    def send_range(
        self, endpoints, positions, yaws_enu, sensor_off, t_s: float, t_obstacle_s: float
    ) -> None:
        """One ``OBSTACLE_DISTANCE`` per vehicle whose sensor works, on its onboard links."""
        if not self.range:
            return
        cm = self.range_distances_cm(positions, yaws_enu, t_obstacle_s)
        usec = int(t_s * 1e6)
        for i, ep in enumerate(endpoints):
            if sensor_off[i]:
                continue
            for lk in ep.links:
                if lk.mode != "onboard":
                    continue
                lk.send(
                    lk.mav.obstacle_distance_encode(
                        usec,
                        mav.MAV_DISTANCE_SENSOR_LASER,
                        cm[i].tolist(),
                        int(RANGE_INCREMENT_DEG),
                        RANGE_MIN_CM,
                        self.max_range_cm,
                        RANGE_INCREMENT_DEG,
                        0.0,
                        MAV_FRAME_BODY_FRD,
                    )
                )

"""The real-time simulator process: N simulated quadcopters that look like PX4 SITL (or
ArduCopter SITL) to any MAVLink client.

``python -m sim_bridge --config configs/<scenario>.yaml`` (console script ``flowswarm-sim``,
entry point :func:`main`). See ``--help`` for every option.

Per vehicle ``i`` (system id ``i + 1``, component 1), as PX4 SITL instance ``i``:

- API/offboard link: sends to UDP ``127.0.0.1:(--base-port)+i`` (MAVSDK ``udpin://0.0.0.0:
  14540``), bound locally to ``(--api-local-port-base)+i`` (PX4: 14580+i);
- GCS link: sends to UDP ``127.0.0.1:(--gcs-port)`` (QGroundControl), bound to
  ``(--gcs-local-port-base)+i`` (PX4: 18570+i); ``--gcs-port 0`` disables it;
- optional TCP server ``(--tcp-base-port)+i`` (clients connect, ``tcp:HOST:PORT``).

Start: every vehicle is landed and disarmed at its scenario start position projected to the
ground (``initial_positions`` with ``z = 0``; without a scenario: a row along east, 3 m
apart), level, facing ``--heading-deg`` (NED, default 0 = north), in PX4's boot mode Hold
(ArduCopter: STABILIZE). Each vehicle's MAVLink local frame (LOCAL_POSITION_NED, setpoints) has
its origin at its own start point on the ground (PX4: the EKF origin is where it booted;
``--shared-origin`` uses the scenario's ENU origin for all). GPS (GLOBAL_POSITION_INT,
GPS_RAW_INT, HOME_POSITION) comes from the shared ENU frame through a PX4 map projection whose
reference is ``--home LAT,LON,ALT`` (the ENU origin; default PX4's SITL home in Zurich).

Main loop, one *chunk* (``--chunk-ms``, default 8 ms of simulated time = 8 physics steps at
1 kHz, a 125 Hz loop): poll every link (non-blocking), :meth:`Commander.update` for every
vehicle (so at 125 Hz), the physics and flight stack (:func:`~sim_bridge.flight_stack.step_many`),
the telemetry due on every link, sensing at the scenario's rate, the ground-truth record at
``--record-hz`` (default 50). In real time (``--speed 1``) the loop sleeps until the next
chunk's wall deadline; input waits in the sockets for that chunk's poll (at most one chunk:
setpoints take effect at a chunk boundary in any case); ``--speed X`` runs X times faster than
wall time (``0``: as fast as possible).
Streams keep their average rate at any chunk (a 100 Hz stream on an 8 ms chunk goes out at
8/16 ms spacing, stamped with the chunk's simulated time). Why 8 ms and not 4: on the
development VM every wake-up costs tens of microseconds of cold caches, so the loop rate, not
the physics, dominates the CPU share; 8 vehicles with 8 clients streaming setpoints measured
24 % of one core at 4 ms and 18 % at 8 ms (``--chunk-ms 4`` is available), when the loop still
woke for every datagram as well.
Status: one line per vehicle at start and a compact line every ``--status-period`` s on stderr
(sim time, real-time factor, CPU share, per-vehicle mode and rejected-input count).

Run file ``--out DIR`` -> ``DIR/sim_run.npz`` written at shutdown (SIGINT/SIGTERM or
``--duration``), atomically (a temporary file in ``DIR``, then renamed); K records (at
``--record-hz``), N vehicles, M obstacles, E collision events (found at the physics rate: a
contact starting at any physics step, not only at a record):

==========================  ============  ==================================================
field                       shape         meaning
==========================  ============  ==================================================
t_s                         (K,)          simulated time, s
wall_time_s                 (K,)          wall clock (``time.time()``) when the row was taken
position_enu_m              (K, N, 3)     shared ENU frame, m
velocity_enu_mps            (K, N, 3)
quaternion_wxyz             (K, N, 4)     body FLU -> ENU
omega_flu_radps             (K, N, 3)     body rates
armed                       (K, N) bool
custom_mode                 (K, N) u32    HEARTBEAT custom_mode (PX4 main/sub or Copter mode)
mode_index, mode_names      (K, N), (L,)  mode as an index into ``mode_names``
landed_state                (K, N) u8     MAV_LANDED_STATE
obstacle_position_enu_m     (K, M, 3)     true obstacle centres
obstacle_velocity_enu_mps   (K, M, 3)
obstacle_semi_axes_m        (M, 3)
collision_t_s               (E,)          start of each collision
collision_kind              (E,) str      "obstacle" or "vehicle"
collision_a, collision_b    (E,) int      vehicle index; obstacle index or other vehicle
collision_distance_m        (E,)          obstacle: surface distance; vehicle: centre distance
sysid, api_port             (N,)          system id, API-link remote port
local_origin_enu_m          (N, 3)        each vehicle's MAVLink local origin
home_lat_lon_alt            (3,)          geodetic reference of the ENU origin
autopilot, scenario         str
vehicle_radius_m            ()            collision radius (vehicle vs obstacle surface)
vehicle_separation_m        ()            two arm lengths (vehicle vs vehicle)
link_stats_json             str           per vehicle, per link: traffic and rejections
==========================  ============  ==================================================

Detections: with Zenoh on (default; ``--no-zenoh`` disables), each vehicle's simulated sensor
(:func:`sim_bridge.world.sense`, the scenario's rate and noise) is published with
:meth:`companion.bus.SwarmBus.publish_detections`: ``vehicle_id`` = the 0-based vehicle index
(the companions' ids), ``t_s`` = the swarm time of the measurement
(:meth:`SimServer.swarm_time`: the autopilots' Unix time, which SYSTEM_TIME reports). Any
object with ``publish(vehicle_index, vehicle_id, detections)`` and ``close()`` can take its
place (:class:`DetectionPublisher`). Every vehicle publishes one batch every sensing period,
an empty one when its sensor sees nothing (also in a scenario without obstacles): the batches
are the sensor's heartbeat, and a companion takes silence for a lost sensor.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
import select
import sys
import tempfile
import threading
import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from companion import frames
from companion.config import VehicleParams, load_vehicle
from companion.scenario import Scenario
from sim_bridge.commander import Commander
from sim_bridge.contacts import Collision, ContactMonitor
from sim_bridge.dynamics import (
    IX_MOTOR,
    IX_OMEGA,
    IX_POS,
    IX_QUAT,
    IX_VEL,
    VehicleStateView,
    yaw_from_quat,
)
from sim_bridge.flight_stack import Swarm, gains_from_params, step_many
from sim_bridge.mavlink_link import STREAM_IDS, VehicleEndpoint
from sim_bridge.params import SimParams
from sim_bridge.sources import SourcePresenter
from sim_bridge.telemetry import ID_HEARTBEAT, SnapshotBuilder, TelemetrySnapshot
from sim_bridge.world import Detections, ObstacleWorld, sense

log = logging.getLogger("sim_bridge")

#: PX4 SITL's default home (Zurich), lat deg, lon deg, alt AMSL m.
DEFAULT_HOME = (47.397742, 8.545594, 488.0)
DEFAULT_SPACING_M = 3.0
class DetectionPublisher(Protocol):
    """Where the simulated sensor's detections go (Zenoh by default)."""

    def publish(self, vehicle_index: int, vehicle_id: int, detections: Detections) -> None: ...

    def close(self) -> None: ...


class ZenohDetectionPublisher:
    """Publishes detections on the swarm bus (:mod:`companion.bus`, :mod:`companion.wire`)."""

    def __init__(
        self,
        swarm: str,
        mode: str = "peer",
        listen: Sequence[str] = (),
        connect: Sequence[str] = (),
        multicast: bool = False,
        security: dict | None = None,
    ) -> None:
        from companion.bus import BusConfig, SwarmBus
        from companion.wire import DetectionBatch

        self._batch = DetectionBatch
        self.bus = SwarmBus(
            BusConfig(
                swarm=swarm,
                mode=mode,
                listen=tuple(listen),
                connect=tuple(connect),
                multicast_scouting=multicast,
                **(security or {}),
            )
        )
        self.errors = 0

    def publish(self, vehicle_index: int, vehicle_id: int, detections: Detections) -> None:
        try:
            self.bus.publish_detections(self._batch.from_detections(vehicle_id, detections))
        except Exception as exc:  # noqa: BLE001 - a bus problem must not stop the simulator
            self.errors += 1
            if self.errors == 1:
                log.warning("zenoh: cannot publish detections: %s", exc)

    def close(self) -> None:
        self.bus.close()


@dataclass
class ServerConfig:
    """Everything :class:`SimServer` needs. Ports: see the module docstring (0 = any free
    port for the local ``*_local_port_base`` ones; ``gcs_port`` 0 = no GCS link)."""

    scenario: Scenario | None = None
    n_vehicles: int | None = None
    autopilot: str = "px4"
    remote_host: str = "127.0.0.1"
    bind_host: str = "127.0.0.1"
    base_port: int = 14540
    api_local_port_base: int = 14580
    gcs_port: int = 14550
    gcs_local_port_base: int = 18570
    tcp_base_port: int | None = None
    speed: float = 1.0
    home: tuple[float, float, float] = DEFAULT_HOME
    heading_deg: float = 0.0
    shared_origin: bool = False
    chunk_ms: int = 8
    physics_dt_s: float = 0.001
    record_hz: float = 50.0
    status_period_s: float = 5.0
    obstacle_t0_s: float = 0.0
    # The autopilots' Unix time (SYSTEM_TIME, the swarm clock the companions fly on) at sim
    # time 0; None: this computer's clock when the simulator starts, as PX4 SITL reports.
    clock_unix0_s: float | None = None
    # > 0: hold sim time at its start until a client's message has arrived on every vehicle's
    # API link, or this many wall seconds have passed (the launcher's companions: a flight that
    # does not depend on how long their start-up took).
    wait_for_clients_s: float = 0.0
    # Mission epoch (swarm time, s) shared with the companions: with it, the obstacles' clock
    # starts at epoch + the scenario's mission.trajectory_at_s, at any speed.
    epoch_s: float | None = None
    seed: int = 0
    params: dict[str, float] = field(default_factory=dict)
    #: API/TCP (onboard) link stream rates, message name -> Hz (0: off), over PX4's defaults.
    stream_rates: dict[str, float] = field(default_factory=dict)
    out_dir: Path | None = None
    #: MAVLink 2 signing key (32 bytes) of every vehicle's links; None: unsigned
    signing_key: bytes | None = None


class SimServer:
    """The simulator: swarm, commanders, obstacle world, MAVLink endpoints, recorder.

    Drive it with :meth:`run` (real-time loop) or call :meth:`step` yourself (one chunk, as
    fast as the caller likes: tests do). :meth:`close` closes the sockets and the publisher and
    writes the run file (when ``out_dir`` is set).
    """

    def __init__(
        self,
        config: ServerConfig,
        publisher: DetectionPublisher | None = None,
        vehicle: VehicleParams | None = None,
    ) -> None:
        self.config = config
        self._init_config(vehicle)
        self._init_vehicles()
        self._init_frames_and_clock()
        self._init_sensing(publisher)
        self._init_endpoints()
        self._init_records()
        # load (or compile) the numba kernels now, not in the first real-time chunk
        step_many(self.swarm, self.swarm.setpoints, self.swarm.dt_s, 0)
        self.snapshot(0)
        self._snapshots = None

    # --- construction --------------------------------------------------------------------
    def _init_config(self, vehicle: VehicleParams | None) -> None:
        """Check the configuration; the vehicle model, the vehicle count, the start points."""
        cfg = self.config
        unknown = set(cfg.stream_rates) - set(STREAM_IDS)
        if unknown:
            raise ValueError(f"unknown stream(s) {sorted(unknown)}; known: {sorted(STREAM_IDS)}")
        if cfg.autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"autopilot must be 'px4' or 'ardupilot', got {cfg.autopilot!r}")
        sc = cfg.scenario
        self.vehicle_params = vehicle or (sc.vehicle if sc is not None else load_vehicle())
        self.n = n = int(cfg.n_vehicles or (sc.n_vehicles if sc is not None else 1))
        if n < 1:
            raise ValueError("need at least one vehicle")
        self.start_enu = start_positions(sc, n)

    def _init_vehicles(self) -> None:
        """Every vehicle's parameters and commander; the swarm (physics, flight stack) landed
        at the start points, facing the configured heading; the chunk length."""
        cfg, n = self.config, self.n
        yaw0 = float(frames.yaw_ned_to_enu(math.radians(cfg.heading_deg)))
        id_param = "MAV_SYS_ID" if cfg.autopilot == "px4" else "SYSID_THISMAV"
        self.params: list[SimParams] = []
        for i in range(n):
            p = SimParams(cfg.autopilot, {id_param: i + 1})
            for k, v in cfg.params.items():
                p.set(k, v)
            self.params.append(p)
        self.commanders = [Commander(p) for p in self.params]
        self.swarm = Swarm(
            self.vehicle_params,
            n=n,
            gains=[gains_from_params(p) for p in self.params],
            positions_enu_m=self.start_enu,
            yaw_rad=yaw0,
            dt_s=cfg.physics_dt_s,
        )
        self._param_versions = [p.version for p in self.params]
        self.chunk_steps = max(1, int(round(cfg.chunk_ms * 1e-3 / cfg.physics_dt_s)))
        self.chunk_s = self.chunk_steps * cfg.physics_dt_s

    def _init_frames_and_clock(self) -> None:
        """The map projection, the local origins and homes, the swarm clock and (with a
        mission epoch) the start of the obstacles' clock."""
        cfg, sc = self.config, self.config.scenario
        self.projection = frames.MapProjection(*cfg.home)
        self.origins = np.zeros((self.n, 3)) if cfg.shared_origin else self.start_enu.copy()
        self.homes = self.start_enu.copy()
        #: the swarm clock: sim time t is Unix time clock_unix0_s + t for every autopilot
        self.clock_unix0_s = time.time() if cfg.clock_unix0_s is None else cfg.clock_unix0_s
        if cfg.epoch_s is not None and sc is not None:
            from companion.mission import MissionTimeline

            tl = MissionTimeline.from_dict(sc.raw.get("mission"), sc.duration_s)
            cfg.obstacle_t0_s = cfg.epoch_s + tl.trajectory_at_s - self.clock_unix0_s
        self._snap_builder = SnapshotBuilder(self.projection, self.origins, self.clock_unix0_s)

    def _init_sensing(self, publisher: DetectionPublisher | None) -> None:
        """The obstacle world, the detection publisher, the sensor's rate and noise and the
        ways the obstacles are presented (sensing.sources)."""
        sc = self.config.scenario
        self.world = ObstacleWorld(sc.obstacles if sc is not None else ())
        self.publisher = publisher
        self.rng = np.random.default_rng(self.config.seed)
        sensing = sc.sensing if sc is not None else None
        self.sense_period_s = 1.0 / sensing.rate_hz if sensing is not None else 0.05
        self.sense_noise_m = sensing.noise_std_m if sensing is not None else 0.0
        sources = sensing.sources if sensing is not None else ("zenoh",)
        #: the Zenoh detections are one source among others (sensing.sources); the session
        #: stays open without them (it may be the swarm's router)
        self.zenoh_detections = "zenoh" in sources
        self.presenter = SourcePresenter(
            self.world,
            sources,
            self.projection,
            self.vehicle_params.sensing.radius_m,
            self.sense_noise_m,
            self.rng,
        )
        if "range3d" in sources:
            log.warning("the simulator presents no OBSTACLE_DISTANCE_3D (range3d): use range")
        #: with ADS-B on, traffic obstacles are reported by ADS-B, not in the Zenoh detections
        self._traffic = self.presenter.traffic if "adsb" in sources else None
        self._next_sense = 0.0
        #: Detection batches published (one per vehicle per sensing period, empty ones too);
        #: of them non-empty; and the detections (obstacles) they carried.
        self.detections_published = 0
        self.detection_batches_nonempty = 0
        self.detections_reported = 0

    def _init_endpoints(self) -> None:
        """One MAVLink endpoint per vehicle, its links open; on a socket error, closes the
        ones already open and raises."""
        self._snapshots: list[TelemetrySnapshot] | None = None
        self._fds: dict[int, object] | None = None
        self._fds_version = -1
        self._fd_list: list[int] = []
        self.endpoints: list[VehicleEndpoint] = []
        try:
            for i in range(self.n):
                self.endpoints.append(self._make_endpoint(i))
        except OSError:
            self.close(write=False)
            raise

    def _init_records(self) -> None:
        """The ground-truth recorder and the collision monitor."""
        self.recorder = Recorder(self.n, len(self.world), 1.0 / self.config.record_hz)
        self.contacts = ContactMonitor(
            self.world,
            self.vehicle_params.radius_m,
            2.0 * self.vehicle_params.arm_length_m,
            self._obstacle_time,
        )
        self._mode_names: list[str] = []
        self._closed = False
        self.overruns = 0

    def _make_endpoint(self, i: int) -> VehicleEndpoint:
        cfg = self.config
        rates = {"onboard": {STREAM_IDS[k]: float(v) for k, v in cfg.stream_rates.items()}}
        ep = VehicleEndpoint(
            i, self.commanders[i], self.params[i], self, rates, signing_key=cfg.signing_key
        )

        def local(base: int) -> int:
            return 0 if base == 0 else base + i

        ep.add_udp_link(
            "api",
            "onboard",
            (cfg.bind_host, local(cfg.api_local_port_base)),
            (cfg.remote_host, cfg.base_port + i),
        )
        if cfg.gcs_port:
            ep.add_udp_link(
                "gcs",
                "normal",
                (cfg.bind_host, local(cfg.gcs_local_port_base)),
                (cfg.remote_host, cfg.gcs_port),
            )
        if cfg.tcp_base_port is not None:
            ep.add_tcp_listener((cfg.bind_host, local(cfg.tcp_base_port)))
        return ep

    # --- VehicleSim protocol (used by the endpoints) --------------------------------------
    def now_s(self) -> float:
        return self.swarm.state.t_s

    def snapshot(self, index: int) -> TelemetrySnapshot:
        if self._snapshots is None:
            for i, c in enumerate(self.commanders):
                h = c.home_position_enu_m
                if h is not None:
                    self.homes[i] = h
            st = self.swarm.state
            self._snapshots = self._snap_builder.build(
                st.t_s, st.x, self.swarm.thrust_setpoint, self.homes, self.commanders
            )
        return self._snapshots[index]

    def pose_enu(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        x = self.swarm.state.x[index]
        return x[IX_POS : IX_POS + 3].copy(), x[IX_QUAT : IX_QUAT + 4].copy()

    def origin_enu(self, index: int) -> np.ndarray:
        return self.origins[index]

    # --- one chunk -----------------------------------------------------------------------
    def _selectables(self) -> dict[int, object]:
        """fd -> callable servicing it, for every link and listener (cached until a link is
        added or removed)."""
        version = sum(ep.version for ep in self.endpoints)
        if self._fds is None or version != self._fds_version:
            fds: dict[int, object] = {}
            for ep in self.endpoints:
                for sock, cb in ep.selectables():
                    fd = sock.fileno()
                    if fd >= 0:
                        fds[fd] = cb
            self._fds, self._fds_version, self._fd_list = fds, version, list(fds)
        return self._fds

    def poll(self) -> None:
        """Receive and handle everything waiting on every link; send the replies."""
        fds = self._selectables()
        try:
            ready, _, _ = select.select(self._fd_list, [], [], 0.0)
        except (OSError, ValueError):
            ready = list(fds)
        for fd in ready:
            fds[fd]()  # type: ignore[operator]
        if ready:
            for ep in self.endpoints:
                for lk in ep.links:
                    lk.flush()

    def step(self) -> None:
        """Advance one chunk: links in, commanders, physics, telemetry out, sensing, record."""
        self.poll()
        t = self.swarm.state.t_s
        for i, p in enumerate(self.params):
            if p.version != self._param_versions[i]:
                self._param_versions[i] = p.version
                self.swarm.set_gains(i, gains_from_params(p))
        st = self.swarm.state
        x = st.x.copy()
        landed = st.landed.tolist()
        for i, c in enumerate(self.commanders):
            row = x[i]  # a view of this chunk's copy: the commander may keep it
            view = VehicleStateView(
                row[IX_POS : IX_POS + 3],
                row[IX_VEL : IX_VEL + 3],
                row[IX_QUAT : IX_QUAT + 4],
                row[IX_OMEGA : IX_OMEGA + 3],
                row[IX_MOTOR : IX_MOTOR + 4],
                landed[i],
            )
            self.swarm.setpoints.set(i, c.update(t, view))
        self._advance_physics()
        self._snapshots = None
        t = st.t_s
        sensing = (self.publisher is not None and self.zenoh_detections) or self.presenter.range
        if sensing and t + 1e-9 >= self._next_sense:
            self._next_sense += self.sense_period_s
            if self._next_sense <= t:  # fell behind (or just attached): restart the grid
                self._next_sense = t + self.sense_period_s
            self._sense(t)
        if self.presenter.adsb_due(t):
            self.presenter.send_adsb(self.endpoints, self._obstacle_time(t))
        for ep in self.endpoints:
            ep.service(t)
        if self.recorder.due(t):
            self._record(t)

    def swarm_time(self, t: float) -> float:
        """Swarm time (the autopilots' Unix time, s) of sim time ``t``."""
        return self.clock_unix0_s + t

    def _obstacle_time(self, t: float) -> float:
        return max(t - self.config.obstacle_t0_s, 0.0)

    def _sense(self, t: float) -> None:
        """One batch per vehicle, empty ones too: the batches are the sensor's heartbeat (a
        companion takes silence for a lost sensor); and the range sensors' OBSTACLE_DISTANCE."""
        vp = self.vehicle_params
        off = [c.obstacle_sensor_off for c in self.commanders]  # MAV_CMD_INJECT_FAILURE
        if self.presenter.range:
            st = self.swarm.state
            self.presenter.send_range(
                self.endpoints,
                st.pos.copy(),
                yaw_from_quat(st.x[:, IX_QUAT : IX_QUAT + 4]),
                off,
                t,
                self._obstacle_time(t),
            )
        if self.publisher is None or not self.zenoh_detections:
            return
        dets = sense(
            self.world,
            self.swarm.state.pos.copy(),
            self._obstacle_time(t),
            self.rng,
            vp.sensing.radius_m,
            vp.sensing.half_height_m,
            self.sense_noise_m,
        )
        for i, d in enumerate(dets):
            if off[i]:  # MAV_CMD_INJECT_FAILURE (distance sensor)
                continue
            if self._traffic is not None and d.ids.size:  # seen by ADS-B instead
                keep = ~self._traffic[d.ids]
                d = dataclasses.replace(
                    d,
                    ids=d.ids[keep],
                    position_m=d.position_m[keep],
                    semi_axes_m=d.semi_axes_m[keep],
                    rotation=d.rotation[keep],
                )
            # Detections carry the companions' ids (0-based vehicle index) and the swarm time
            # of the measurement, the clock the companions' mission time runs on.
            d = dataclasses.replace(d, t_s=self.swarm_time(t))
            self.publisher.publish(i, i, d)
            self.detections_published += 1
            self.detection_batches_nonempty += int(d.ids.size > 0)
            self.detections_reported += int(d.ids.size)

    def _record(self, t: float) -> None:
        st = self.swarm.state
        obs = self.world.states(self._obstacle_time(t)) if len(self.world) else None
        modes = []
        for c in self.commanders:
            name = c.mode_name
            if name not in self._mode_names:
                self._mode_names.append(name)
            modes.append(self._mode_names.index(name))
        # measured, not computed from sim time: a loop running up to 0.25 s late is not
        # re-anchored, and the run file's consumers compare it with their own wall clocks
        self.recorder.add(t, time.time(), st, self.commanders, modes, obs)

    # --- collisions at the physics rate --------------------------------------------------
    @property
    def collisions(self) -> list[Collision]:
        return self.contacts.collisions

    def _advance_physics(self) -> None:
        """One chunk of physics, collisions checked at every physics step
        (:class:`sim_bridge.contacts.ContactMonitor`)."""
        st, sw = self.swarm.state, self.swarm
        t0, dt, n = st.t_s, sw.dt_s, self.chunk_steps
        self.contacts.advance(
            t0, lambda: st.pos, st.vel, dt, n, lambda k: step_many(sw, sw.setpoints, dt, k)
        )
        st.t_s = t0 + n * dt  # exactly what one n-step call gives

    # --- real-time loop ------------------------------------------------------------------
    def clients_heard(self) -> int:
        """How many vehicles have heard a client (any MAVLink message) on their API link."""
        return sum(1 for ep in self.endpoints if ep.links and ep.links[0].stats["rx_messages"])

    def wait_for_clients(self, stop: threading.Event, timeout_s: float) -> int:
        """Hold the clock (nothing moves, only a HEARTBEAT a second goes out, so that a client
        listening with ``udpin`` learns where to answer) until every vehicle's API link has
        heard a client, ``timeout_s`` wall seconds pass or ``stop``; returns the count heard."""
        deadline = time.monotonic() + timeout_s
        next_hb = 0.0
        while not stop.is_set() and time.monotonic() < deadline:
            if time.monotonic() >= next_hb:
                next_hb = time.monotonic() + 1.0
                for ep in self.endpoints:
                    for lk in ep.links:
                        ep.send_message(lk, ID_HEARTBEAT)
                        lk.flush()
            self.poll()
            if self.clients_heard() == self.n:
                break
            stop.wait(0.05)
        return self.clients_heard()

    def run(self, stop: threading.Event | None = None, duration_s: float | None = None) -> None:
        """Run chunks until ``stop`` is set or ``duration_s`` of simulated time has passed,
        paced to ``speed`` x wall time (``speed <= 0``: unpaced); first, with
        ``wait_for_clients_s``, hold the clock until the clients are there."""
        speed = float(self.config.speed)
        stop = stop or threading.Event()
        if self.config.wait_for_clients_s > 0:
            heard = self.wait_for_clients(stop, self.config.wait_for_clients_s)
            print(
                f"[sim] clock started at wall {time.time():.3f} (clients {heard}/{self.n})",
                file=sys.stderr,
                flush=True,
            )
        t_end = None if duration_s is None else self.now_s() + duration_s
        wall0 = time.monotonic()
        sim0 = self.now_s()
        cpu0 = time.process_time()
        status_wall = wall0
        status_sim = sim0
        status_cpu = cpu0
        period = self.config.status_period_s
        while not stop.is_set():
            self.step()
            t = self.now_s()
            if t_end is not None and t >= t_end - 1e-9:
                break
            if speed > 0:
                target = wall0 + (t - sim0) / speed
                self._wait_until(target, stop)
                lag = time.monotonic() - target
                if lag > 0.25:  # far behind (CPU): re-anchor instead of racing to catch up
                    # (the swarm clock is sim time: the companions see the pause, not a jump)
                    wall0 += lag
                    self.overruns += 1
            if period > 0:
                now = time.monotonic()
                if now - status_wall >= period:
                    cpu = time.process_time()
                    rtf = (t - status_sim) / max(now - status_wall, 1e-9)
                    share = (cpu - status_cpu) / max(now - status_wall, 1e-9)
                    print(self.status_line(rtf, share), file=sys.stderr, flush=True)
                    status_wall, status_sim, status_cpu = now, t, cpu
        self.wall_s = time.monotonic() - wall0
        self.cpu_s = time.process_time() - cpu0

    def _wait_until(self, target: float, stop: threading.Event) -> None:
        """Sleep until ``target`` (monotonic) or ``stop``. What arrives meanwhile waits in the
        sockets for the next chunk's :meth:`poll`: setpoints take effect at a chunk boundary
        anyway, and waking for every datagram (8 vehicles x 50 Hz) costs more CPU than the
        datagrams do."""
        timeout = target - time.monotonic()
        if timeout > 0:
            stop.wait(timeout)

    # --- status --------------------------------------------------------------------------
    def rejected_counts(self) -> list[Counter]:
        """Per vehicle: rejected inputs by reason (all links, plus commander rejections of
        otherwise well-formed setpoints are included via the links)."""
        return [ep.rejected_total() for ep in self.endpoints]

    def status_line(self, rtf: float | None = None, cpu_share: float | None = None) -> str:
        parts = [f"[sim] t={self.now_s():8.2f}s"]
        if rtf is not None:
            parts.append(f"rtf {rtf:4.2f}")
        if cpu_share is not None:
            parts.append(f"cpu {100 * cpu_share:4.1f}%")
        head = " ".join(parts)
        vs = []
        for ep, c in zip(self.endpoints, self.commanders, strict=True):
            rej = ep.rejected_total()
            n_rej = sum(v for k, v in rej.items() if k != "garbage_bytes")
            vs.append(
                f"{ep.sysid}:{c.mode_name}{'+' if c.armed else '-'}"
                + (f" rej {n_rej}" if n_rej else "")
            )
        extra = f" | collisions {len(self.collisions)}" if self.collisions else ""
        return head + " | " + " | ".join(vs) + extra

    def startup_lines(self) -> list[str]:
        out = []
        for ep, c in zip(self.endpoints, self.commanders, strict=True):
            links = []
            for lk in ep.links:
                la = lk.sock.getsockname()
                links.append(
                    f"{lk.name} -> {lk.default_remote[0]}:{lk.default_remote[1]} (local {la[1]})"
                )
            for ls in ep.listeners:
                links.append(f"tcp listen {ls.local_address[1]}")
            p = self.start_enu[ep.index]
            out.append(
                f"[sim] vehicle {ep.index + 1}: sysid {ep.sysid} comp {ep.compid} "
                f"{c.flavour} | {' | '.join(links)} | mode {c.mode_name} | "
                f"start ENU ({p[0]:.1f}, {p[1]:.1f}, 0)"
            )
        return out

    # --- shutdown ------------------------------------------------------------------------
    def close(self, write: bool = True) -> Path | None:
        """Close sockets and publisher; write the run file (once). Returns its path."""
        if getattr(self, "_closed", False):
            return None
        self._closed = True
        self._final_link_stats = self.link_stats()
        for ep in self.endpoints:
            ep.close()
        if self.publisher is not None:
            try:
                self.publisher.close()
            except Exception as exc:  # noqa: BLE001
                log.warning("closing the detection publisher: %s", exc)
        if write and self.config.out_dir is not None:
            return self.write_run_file(Path(self.config.out_dir))
        return None

    def link_stats(self) -> list[dict[str, dict[str, dict[str, int]]]]:
        out = []
        for ep in self.endpoints:
            d = {
                lk.name: {"stats": dict(lk.stats), "rejected": dict(lk.rejected)} for lk in ep.links
            }
            if ep.closed_rejected:
                d["closed_tcp"] = {"stats": {}, "rejected": dict(ep.closed_rejected)}
            out.append(d)
        return out

    def write_run_file(self, out_dir: Path) -> Path:
        """Write ``out_dir/sim_run.npz`` atomically: into a temporary file in the same
        directory, flushed to disk, then renamed over the old one (a reader never sees half a
        file, a crash leaves the previous file whole)."""
        out_dir.mkdir(parents=True, exist_ok=True)
        path = out_dir / "sim_run.npz"
        fd, tmp = tempfile.mkstemp(dir=out_dir, prefix=".sim_run.", suffix=".npz.tmp")
        try:
            with os.fdopen(fd, "wb") as f:
                np.savez_compressed(f, **self._run_arrays())
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        return path

    def _run_arrays(self) -> dict[str, np.ndarray]:
        """Everything the run file holds (see the module docstring)."""
        rec = self.recorder.arrays()
        col = self.collisions
        return dict(
            **rec,
            mode_names=np.array(self._mode_names, dtype=str),
            obstacle_semi_axes_m=(
                np.array([o.semi_axes_m for o in self.world.specs]).reshape(-1, 3)
            ),
            collision_t_s=np.array([c[0] for c in col], dtype=float),
            collision_kind=np.array([c[1] for c in col], dtype=str),
            collision_a=np.array([c[2] for c in col], dtype=int),
            collision_b=np.array([c[3] for c in col], dtype=int),
            collision_distance_m=np.array([c[4] for c in col], dtype=float),
            sysid=np.arange(1, self.n + 1),
            api_port=np.array([self.config.base_port + i for i in range(self.n)]),
            local_origin_enu_m=self.origins,
            home_lat_lon_alt=np.array(self.config.home, dtype=float),
            autopilot=np.array(self.config.autopilot),
            scenario=np.array(self.config.scenario.name if self.config.scenario else ""),
            vehicle_radius_m=np.array(self.contacts.radius_m),
            vehicle_separation_m=np.array(self.contacts.separation_m),
            # the obstacles' clock is t_s - obstacle_t0_s (sim time: it pauses with the physics
            # when the loop stalls and re-anchors, while wall_time_s runs on)
            obstacle_t0_s=np.array(self.config.obstacle_t0_s),
            # the swarm clock (SYSTEM_TIME, the companions' mission time): clock_unix0_s + t_s
            clock_unix0_s=np.array(self.clock_unix0_s),
            link_stats_json=np.array(
                json.dumps(getattr(self, "_final_link_stats", None) or self.link_stats())
            ),
        )


def start_positions(
    scenario: Scenario | None, n: int, spacing_m: float = DEFAULT_SPACING_M
) -> np.ndarray:
    """(n, 3) landed start positions (ENU, ``z = 0``): the scenario's initial positions
    projected to the ground, then (more vehicles than the scenario has) a row along east
    ``spacing_m`` apart, ``spacing_m`` south of the others."""
    out = np.zeros((n, 3))
    k = 0
    y_row = 0.0
    if scenario is not None:
        init = np.asarray(scenario.initial_positions_m, dtype=float)
        k = min(n, init.shape[0])
        out[:k, :2] = init[:k, :2]
        y_row = float(init[:, 1].min()) - spacing_m
    for j in range(k, n):
        out[j, 0] = (j - k) * spacing_m
        out[j, 1] = y_row
    return out


class Recorder:
    """Ground truth at a fixed period of simulated time (lists of arrays, stacked at the end)."""

    def __init__(self, n: int, m: int, period_s: float) -> None:
        self.n, self.m = n, m
        self.period_s = period_s
        self._next = 0.0
        self._rows: dict[str, list[np.ndarray]] = {
            k: []
            for k in (
                "t_s",
                "wall_time_s",
                "position_enu_m",
                "velocity_enu_mps",
                "quaternion_wxyz",
                "omega_flu_radps",
                "armed",
                "custom_mode",
                "mode_index",
                "landed_state",
                "obstacle_position_enu_m",
                "obstacle_velocity_enu_mps",
            )
        }

    def due(self, t_s: float) -> bool:
        return t_s + 1e-9 >= self._next

    def add(
        self,
        t_s: float,
        wall_s: float,
        st,
        commanders: Sequence[Commander],
        modes: Sequence[int],
        obs,
    ) -> None:
        self._next += self.period_s
        if self._next <= t_s:
            self._next = t_s + self.period_s
        r = self._rows
        r["t_s"].append(np.array(t_s))
        r["wall_time_s"].append(np.array(wall_s))
        r["position_enu_m"].append(st.pos.copy())
        r["velocity_enu_mps"].append(st.vel.copy())
        r["quaternion_wxyz"].append(st.quat.copy())
        r["omega_flu_radps"].append(st.omega.copy())
        r["armed"].append(np.array([c.armed for c in commanders], dtype=bool))
        r["custom_mode"].append(np.array([c.custom_mode for c in commanders], dtype=np.uint32))
        r["mode_index"].append(np.array(modes, dtype=np.int16))
        r["landed_state"].append(
            np.array([int(c.landed_state) for c in commanders], dtype=np.uint8)
        )
        if obs is not None:
            r["obstacle_position_enu_m"].append(obs.position_m.copy())
            r["obstacle_velocity_enu_mps"].append(obs.velocity_mps.copy())
        else:
            r["obstacle_position_enu_m"].append(np.zeros((self.m, 3)))
            r["obstacle_velocity_enu_mps"].append(np.zeros((self.m, 3)))

    def arrays(self) -> dict[str, np.ndarray]:
        shapes = {
            "t_s": (),
            "wall_time_s": (),
            "position_enu_m": (self.n, 3),
            "velocity_enu_mps": (self.n, 3),
            "quaternion_wxyz": (self.n, 4),
            "omega_flu_radps": (self.n, 3),
            "armed": (self.n,),
            "custom_mode": (self.n,),
            "mode_index": (self.n,),
            "landed_state": (self.n,),
            "obstacle_position_enu_m": (self.m, 3),
            "obstacle_velocity_enu_mps": (self.m, 3),
        }
        out = {}
        for k, rows in self._rows.items():
            out[k] = np.stack(rows) if rows else np.zeros((0, *shapes[k]))
        return out


# ==========================================================================================
# command line
# ==========================================================================================


__all__ = [
    "DetectionPublisher",
    "Recorder",
    "ServerConfig",
    "SimServer",
    "ZenohDetectionPublisher",
    "start_positions",
]

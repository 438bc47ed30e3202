"""The companion process: one per vehicle (``python -m companion`` / ``flowswarm-companion``).

Per tick (default 50 Hz, the scenario's setpoint period), Algorithm 1 end to end:

1. own state from the autopilot (MAVLink telemetry, :mod:`companion.autopilot`);
2. peers' states from the Zenoh bus (latest wins, stale dropped, liveliness followed);
3. obstacle tracks from the Kalman filter fed with every vehicle's detections (the swarm shares
   its sensors over the bus);
4. the law (:func:`companion.guidance.law.formation_command`) over the formation's present
   members, the own row mapped to a setpoint (:mod:`companion.guidance.setpoints`) and sent;
5. the own state published for the peers.

The mission (take off, form up, fly the trajectory, land) follows mission time
``tau = swarm_time - epoch`` (:mod:`companion.mission`), so every companion agrees on the phase
and the reference without talking. Swarm time is the autopilot's clock
(:mod:`companion.clock`: GPS time on a real vehicle, simulated time against the simulator, at
whatever speed it runs); the ticks, the peers' and detections' time stamps and every staleness
test run on it, never on the computer's own clock.

Bad input (a garbled or stale peer message, an unknown id, a NaN, a detection far outside the
sensing region, a message from another system) is rejected and counted, and the loop keeps
flying.

Outputs in ``--out``: ``vehicle_<id>.tlog`` (MAVLink, both directions),
``vehicle_<id>.events.jsonl`` (structured events), ``vehicle_<id>.ticks/<n>.npz`` (per-tick
records in 10 s chunks: :func:`companion.records.read_ticks` joins them). All are appended to by a
restarted process, never truncated.
"""

from __future__ import annotations

import collections
import gc
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from companion import wire
from companion.authority import Authority, ModeKind, Observation, Transition, VehicleAuthority
from companion.autopilot import GUID_OPTIONS_THRUST_IS_THRUST, AutopilotLink, LinkError
from companion.bus import BusConfig, SwarmBus
from companion.frames import MapProjection
from companion.guidance import law as guidance_law
from companion.guidance.command import force_to_acceleration_setpoint
from companion.guidance.kernels import extrapolate_rows
from companion.guidance.law import formation_command
from companion.guidance.peers import extrapolate_peers
from companion.guidance.reference import trajectory_from_dict
from companion.guidance.setpoints import SetpointShaper
from companion.guidance.tracking import ObstacleTracker, TrackerConfig
from companion.local_sources import LocalSources
from companion.mavconst import (
    ARDU_LAND,
    PX4_MAIN_AUTO,
    PX4_SUB_AUTO_LAND,
    PX4_SUB_AUTO_TAKEOFF,
    mode_name,
)
from companion.mission import Membership, MissionTimeline, Phase, formation_reference
from companion.records import SampledCpu, TickRecorder
from companion.scenario import Scenario
from companion.shared_sensing import DETECTION_QUEUE, SharedSensing
from companion.takeoff_slots import TAKEOFF_REPEAT_S, TakeoffSlots

log = logging.getLogger("flowswarm.companion")

MAV_LANDED_ON_GROUND = 1
MAV_CMD_NAV_TAKEOFF, MAV_CMD_DO_SET_MODE, MAV_CMD_COMPONENT_ARM_DISARM = 22, 176, 400
#: What the companion asks its autopilot to stream on its link (message id -> Hz, 0 = off):
#: state at the tick rate, the rest of PX4's onboard set off (it only costs parsing time).
STREAMS_HZ = {
    32: 50.0,  # LOCAL_POSITION_NED (its time_boot_ms also paces the swarm clock)
    2: 1.0,  # SYSTEM_TIME (the autopilot's Unix time: the swarm clock's offset)
    31: 10.0,  # ATTITUDE_QUATERNION (only published to peers; no control loop uses it)
    245: 5.0,  # EXTENDED_SYS_STATE (landed state: in the air or on the ground)
    30: 0.0,  # ATTITUDE (100 Hz by default)
    33: 0.0,  # GLOBAL_POSITION_INT
    74: 0.0,  # VFR_HUD
    141: 0.0,  # ALTITUDE
    24: 0.0,  # GPS_RAW_INT
}
#: Health bits and the mode a phase publishes, as ints (the state is packed from plain values).
_LINK_OK, _ARMED, _IN_AIR = (
    int(wire.Health.LINK_OK),
    int(wire.Health.ARMED),
    int(wire.Health.IN_AIR),
)
_POSITION_OK, _TRACKING = int(wire.Health.POSITION_OK), int(wire.Health.TRACKING)
_AVOIDING, _IN_FORMATION = int(wire.Health.AVOIDING), int(wire.Health.IN_FORMATION)
_YIELDED, _FAILSAFE = int(wire.Health.YIELDED), int(wire.Health.FAILSAFE)
_SENSOR_LOST = int(wire.Health.SENSOR_LOST)
#: A peer with any of these bits is no formation member: it is avoided as a moving obstacle.
_OUTSIDER = _YIELDED | _FAILSAFE
#: The mode published to the peers: the autopilot's, as the companion tells them apart.
_WIRE_MODE = {
    ModeKind.OURS: int(wire.Mode.OFFBOARD),
    ModeKind.TAKEOFF: int(wire.Mode.TAKEOFF),
    ModeKind.LAND: int(wire.Mode.LAND),
    ModeKind.OTHER: int(wire.Mode.HOLD),
}
#: MAV_STATE (HEARTBEAT system_status) values with which PX4 reports an active failsafe.
MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY = 5, 6
#: How often a companion publishes its state to its peers (Hz of swarm time) unless the scenario
#: (``swarm: {state_rate_hz: X}``) or ``--state-rate`` says otherwise; between messages each peer
#: is flown forward from its published velocity and commanded acceleration
#: (:mod:`companion.guidance.peers`). Measured in batch on Table 3 (point mass and quadcopter,
#: sensing seeds 0-4): with the acceleration term every result of 2-20 Hz sharing is within the
#: seed-to-seed spread of sharing every tick; 5 Hz keeps the paths within 2 cm of it over 12 s.
#: Without it 10 Hz is the lowest rate that does (at 2 Hz separation drops by 6 cm).
STATE_RATE_HZ = 5.0
#: A peer's state is flown forward at most this many of its publishing periods (and is dropped
#: as stale after as many, or ``max_peer_age_s``, whichever is longer).
EXTRAPOLATION_PERIODS = 3.0
#: A peer is flown forward with at most this acceleration (m/s^2; PX4's tilt limit of 35 deg at
#: 1 g is 6.9): no peer's claim is believed beyond what a quadcopter can do.
MAX_PEER_ACCEL_MPS2 = 7.0


def state_rate_hz(sc: Scenario, override: float | None = None) -> float:
    """The state publishing rate: ``override``, else the scenario's ``swarm.state_rate_hz``,
    else :data:`STATE_RATE_HZ`; at most the tick rate."""
    rate = override
    if rate is None:
        rate = float((sc.raw.get("swarm") or {}).get("state_rate_hz", STATE_RATE_HZ))
    tick_hz = 1.0 / sc.setpoints.period_s
    if not (math.isfinite(rate) and 0.0 < rate <= tick_hz + 1e-9):
        raise ValueError(f"swarm.state_rate_hz must be in (0, {tick_hz:g}] Hz, got {rate}")
    return rate


@dataclass
class CompanionConfig:
    scenario: Scenario
    vehicle_id: int  # 0-based; MAVLink system id = vehicle_id + 1
    fc: str  # pymavlink connection string
    epoch_s: float  # swarm-time (the autopilot's Unix time) instant of mission time 0
    bus: BusConfig | None
    out_dir: Path
    baud: int = 57600
    max_peer_age_s: float = 0.5
    #: state publishing rate (Hz of swarm time); None: the scenario's (:func:`state_rate_hz`)
    state_rate_hz: float | None = None
    ghost_timeout_s: float = 120.0
    detection_margin_m: float = 3.0  # slack on the sensing cylinder when validating detections
    stop_when_landed: bool = True
    #: False: the companion's I/O only (the same streams, Zenoh traffic and setpoint stream, a
    #: position hold instead of the law): the floor ``make bench`` measures a companion against.
    guidance: bool = True
    #: How long (s of the autopilot's time) to wait for its SYSTEM_TIME before taking the Unix
    #: offset from this computer's clock (an autopilot without a time source reports 0).
    clock_unix_timeout_s: float = 5.0
    #: Watch the obstacle sensor's heartbeat (``safety.on_sensor_loss``); None: when the
    #: scenario has a ``sensing`` section and the swarm bus is on.
    sensor_watch: bool | None = None
    #: The computer's monotonic clock (s); tests inject a manual one and call :meth:`tick`.
    clock: Callable[[], float] = time.monotonic
    # Geodetic origin (lat deg, lon deg, alt m AMSL) of the swarm's shared ENU frame: the
    # scenario's frame. Default: PX4 SITL's home, which the built-in simulator also uses.
    home: tuple[float, float, float] = (47.397742, 8.545594, 488.0)
    #: MAVLink 2 signing key of the autopilot link (32 bytes); None: unsigned
    signing_key: bytes | None = None


def _state_row(s: wire.VehicleState) -> tuple:
    """A peer's state as one row: position, velocity, force, stamp (:func:`extrapolate_rows`)."""
    return s.position_enu_m + s.velocity_enu_mps + s.force_enu_n + (s.send_time_s,)


@dataclass
class _Counters:
    ticks: int = 0
    late_ticks: int = 0
    rejected: dict[str, int] = field(default_factory=dict)

    def reject(self, reason: str) -> None:
        self.rejected[reason] = self.rejected.get(reason, 0) + 1


class Companion(SharedSensing):
    """The per-vehicle guidance process (everything but argument parsing)."""

    def __init__(self, cfg: CompanionConfig):
        self.cfg = cfg
        guidance_law.warm_up()  # the compiled kernels, now rather than in the first tick
        sc = cfg.scenario
        self.sc = sc
        self.vid = int(cfg.vehicle_id)
        if not 0 <= self.vid < sc.n_vehicles:
            raise ValueError(f"--id {self.vid} outside the scenario's 0..{sc.n_vehicles - 1}")
        self.vp = sc.vehicle
        self.timeline = MissionTimeline.from_dict(sc.raw.get("mission"), sc.duration_s)
        self.trajectory = trajectory_from_dict(sc.trajectory)
        self.membership = Membership(sc.slots_local_m, sc.slot_priority)
        self.tick_s = sc.setpoints.period_s
        #: the state goes out on every ``share_every``-th tick of the mission's grid, the same
        #: ticks on every companion (Zenoh batches what leaves at one instant)
        self.share_every = max(1, round(1.0 / (state_rate_hz(sc, cfg.state_rate_hz) * self.tick_s)))
        self.share_period_s = self.share_every * self.tick_s
        max_age = max(cfg.max_peer_age_s, EXTRAPOLATION_PERIODS * self.share_period_s)
        self._init_state()
        stem = self._open_records()
        self._connect(stem, max_age)
        self.event(
            "start", fc=cfg.fc, epoch=cfg.epoch_s, scenario=sc.name, setpoint_mode=sc.setpoints.mode
        )

    def _init_state(self) -> None:
        """The companion's working state: counters, the tracker, the tick's queues and latches."""
        sc, cfg = self.sc, self.cfg
        self._tick_k = 0
        self._published_health = -1
        self.counters = _Counters()
        sens = self.vp.sensing
        self.tracker = ObstacleTracker(
            TrackerConfig(
                measurement_std_m=max(sc.sensing.noise_std_m, 1e-3),
                max_future_s=sc.safety.max_future_s,
                max_obstacle_radius_m=sc.sensing.max_obstacle_radius_m,
                max_gate_m=2.0 * min(sens.radius_m, sens.half_height_m),
            )
        )
        # the batches of one tick (normally one per sensor in range); beyond the bound the
        # oldest go, counted: the tick's cost stays bounded whatever arrives
        self._detections: collections.deque = collections.deque(maxlen=DETECTION_QUEUE)
        self._ghosts: dict[int, tuple[np.ndarray, float]] = {}  # id -> (position, since tau)
        self._last_peers: dict[int, wire.VehicleState] = {}
        self._tracker_updates = 0
        self._near_sensors: frozenset[int] = frozenset()  # peers whose detections are decoded
        self._sensing_cpu = SampledCpu()  # fusing detections into the tracker (CPU time)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._seq = 0
        self._records: TickRecorder | None = None  # opened with the output files below
        self._requested: dict[str, float] = {}
        self.done = False
        self._t_start = time.monotonic()
        # own commanded acceleration times mass, (f_cmd - f_g) within the vehicle's limits, N:
        # published, so that peers fly this vehicle forward with it between its messages
        self._applied = np.zeros(3)
        self._activity = 0.0
        self._members_logged: tuple[int, ...] | None = None
        #: whether each peer heard was in the air in its last state (its slot is kept for it)
        self._last_in_air: dict[int, bool] = {}
        self._hold_position: np.ndarray | None = None  # guidance off: where the vehicle holds
        # the law's force -> the setpoint, with position_velocity's reference state (reset
        # whenever the vehicle (re-)enters OFFBOARD/GUIDED or guidance skipped a tick)
        self._shaper = SetpointShaper(sc.setpoints)
        self._last_guide_tau: float | None = None
        self._was_offboard = False
        self._state_stale = False
        self._thrust_ok = True  # ArduCopter attitude_thrust: GUID_OPTIONS bit 3 confirmed
        #: the scenario has a sensor, so its silence means something (``safety.on_sensor_loss``)
        sources, has_bus = sc.sensing.sources, cfg.bus is not None
        self._sensing_on = (
            ("sensing" in sc.raw and ("range" in sources or ("zenoh" in sources and has_bus)))
            if cfg.sensor_watch is None
            else cfg.sensor_watch
        )
        self._own_batch_s = -math.inf  # swarm time of the newest own sensor batch
        self._perception_batches = 0  # batches of sources that are not vehicles
        self._sensor_lost = False
        #: on sensor loss ("hold"): (swarm time, position, velocity) when braking began
        self._hold_here: tuple[float, np.ndarray, np.ndarray] | None = None
        self._land_pending = False
        self._outsiders: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # non-member peers
        self._masses: dict[int, np.ndarray] = {}  # the members' masses, by their number
        # reaction latency: the stamps of the detection batches fused since the last setpoint,
        # and the sequence number of each peer's state the law last used
        self._fused_stamps: list[float] = []
        self._peer_seq: dict[int, int] = {}

    def _open_records(self) -> Path:
        """The authority latch, the event log and the tick records in ``out_dir``; returns the
        files' stem (``vehicle_<id>``)."""
        sc, cfg = self.sc, self.cfg
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
        stem = cfg.out_dir / f"vehicle_{self.vid}"
        # who has the vehicle; a latch (yielded, gave up, grounded) set by a predecessor process
        # in the same mission holds (the engage phase is set once the autopilot is known)
        self._authority_path = Path(f"{stem}.authority.json")
        latched, flown = VehicleAuthority.load(self._authority_path, cfg.epoch_s)
        self.authority = VehicleAuthority(
            attempts=sc.safety.engage_attempts,
            retry_s=sc.safety.engage_retry_s,
            state=latched,
            flown=flown,
        )
        # the take-off point and the slots, as a predecessor in the same mission latched them
        self.slots = TakeoffSlots(self.vid, Path(f"{stem}.slots.json"), cfg.epoch_s)
        if self.slots.slot_of is not None:
            try:
                self.membership.assign(self.slots.slot_of)
            except ValueError:  # saved for another formation: allocate anew
                self.slots.slot_of = None
        # appended, never truncated: a restarted process adds to its predecessor's records
        self._events = open(f"{stem}.events.jsonl", "a", encoding="utf-8")  # noqa: SIM115
        self._records = TickRecorder(stem, clock=cfg.clock)  # vehicle_<id>.ticks/<n>.npz
        return stem

    def _connect(self, stem: Path, max_age: float) -> None:
        """The autopilot link (and its clock, the sources heard on it) and the swarm bus."""
        sc, cfg = self.sc, self.cfg
        sources = sc.sensing.sources
        self.link = AutopilotLink(
            cfg.fc,
            target_system=self.vid + 1,
            baud=cfg.baud,
            tlog_path=f"{stem}.tlog",
            swarm_origin=MapProjection(*cfg.home),
            clock=cfg.clock,
            signing_key=cfg.signing_key,
        )
        self.clock = self.link.autopilot_clock
        # ADS-B traffic and range sensors heard on the autopilot link (sensing.sources)
        self.local_sources = LocalSources(
            sc.sensing, self.link, self.vid, self.link.swarm_origin, self.swarm_now,
            self._on_local_report,
        )  # fmt: skip
        self.bus: SwarmBus | None = None
        if cfg.bus is not None:
            # pull mode: peer states and detections are handled here, once per tick (_peers),
            # on the swarm clock (the bus is polled only once the clock is synchronised)
            self.bus = SwarmBus(
                cfg.bus,
                self.vid,
                max_age_s=max_age,
                max_future_s=sc.safety.max_future_s,
                pull=True,
                clock=self.swarm_now,
            )
            self.bus.subscribe_states()
            self.bus.subscribe_liveliness(on_join=self._on_join, on_leave=self._on_leave)
            self.bus.subscribe_takeoffs()
            if "zenoh" in sources:  # the swarm's shared sensing (the simulator's, the peers')
                self.bus.subscribe_detections(
                    self._on_detections,
                    wanted=self._sensor_wanted,
                    empty_wanted=self._heartbeat_wanted,  # the own sensor's, for its watch
                    check_time=True,  # no batch from the future, none stale
                )
                # and the sources that are not vehicles (a ground radar, a test obstacle)
                self.bus.subscribe_detections(
                    self._on_perception,
                    empty_wanted=self._heartbeat_wanted,  # (none of theirs is)
                    check_time=True,
                    perception=True,
                )
            self.bus.declare_alive(self.vid)

    # --- events and bus callbacks (zenoh threads) ------------------------------------------
    def event(self, kind: str, **fields) -> None:
        tau = self.tau()
        rec = {
            "wall_s": round(time.time(), 4),
            "tau_s": round(tau, 4) if math.isfinite(tau) else None,
            "event": kind,
        }
        rec.update(fields)
        with self._lock:
            self._events.write(json.dumps(rec) + "\n")
            self._events.flush()
        log.info("vehicle %d: %s %s", self.vid, kind, fields or "")

    def _on_join(self, vid: int) -> None:
        if vid >= self.sc.n_vehicles:
            with self._lock:
                self.counters.reject("unknown_id")
            return
        with self._lock:
            self._ghosts.pop(vid, None)
        self.event("peer_join", peer=vid)

    def _on_leave(self, vid: int) -> None:
        last = self._last_peers.get(vid)
        if last is not None:
            with self._lock:
                self._ghosts[vid] = (last.position, self.tau())
        self.event("peer_leave", peer=vid)

    # --- time ------------------------------------------------------------------------------------
    def swarm_now(self) -> float:
        """Swarm time now (the autopilot's Unix time, s); NaN until the clock is synchronised."""
        return self.clock.now() if self.clock.synced else math.nan

    def tau(self) -> float:
        """Mission time now (s of swarm time since the epoch); NaN until synchronised."""
        return self.swarm_now() - self.cfg.epoch_s

    def stop(self) -> None:
        self._stop.set()

    def _grid_k(self) -> int:
        """Index of the first tick at or after now on the mission's grid ``epoch + k tick_s``
        (swarm time): every companion of the swarm ticks, and publishes, in phase."""
        return math.ceil(self.tau() / self.tick_s - 1e-9)

    def _tick_instant(self, k: int) -> float:
        """The local monotonic instant of grid tick ``k`` (from the clock's present fit)."""
        return self.clock.monotonic_at(self.cfg.epoch_s + k * self.tick_s)

    def _sync_clock(self) -> None:
        """Wait for the autopilot's clock: its telemetry stamps and SYSTEM_TIME. Without a
        Unix time from the autopilot within ``clock_unix_timeout_s`` of the autopilot's own time
        (a simulator at speed 0.1 sends SYSTEM_TIME every 10 s of wall time), this computer's
        clock gives the offset (and every companion's computer must then be synchronised)."""
        t0 = last_hb = time.monotonic()
        first_boot = None
        while not self.clock.synced and not self._stop.is_set():
            self.link.poll(0.05)
            waited = time.monotonic() - t0
            if time.monotonic() - last_hb >= 1.0:
                self.link.send_heartbeat()
                last_hb = time.monotonic()
            if self.clock.has_samples:
                boot = self.clock.latest_boot_s  # as stamped: no extrapolation at a guessed rate
                first_boot = boot if first_boot is None else first_boot
                if boot - first_boot > self.cfg.clock_unix_timeout_s:
                    self.clock.use_local_unix()
            if waited > 60.0 and not self.link.link_ok:
                raise LinkError("the autopilot went silent before its clock was known")
        self.event(
            "clock",
            source=self.clock.unix_source,
            rate=round(self.clock.rate, 4),
            offset_to_local_s=round(self.swarm_now() - time.time(), 4),
        )

    def prepare(self) -> None:
        """Once the autopilot's HEARTBEAT is in: what the companion needs of it (its streams,
        and on ArduCopter flying ``attitude_thrust``, GUID_OPTIONS bit 3: thrust is thrust)."""
        link = self.link
        self.event("autopilot", flavour=link.flavour, system=self.vid + 1)
        # ArduCopter takes off in GUIDED: it engages in the take-off window
        if link.flavour == "ardupilot":
            self.authority.engage_phase = Phase.TAKEOFF
        if self.authority.state is not Authority.STANDBY:
            self.event("latched", state=self.authority.state.value)
        for msg_id, hz in STREAMS_HZ.items():
            link.set_message_interval(msg_id, hz)
        self._thrust_ok = not (
            link.flavour == "ardupilot" and self.sc.setpoints.mode == "attitude_thrust"
        )
        if not self._thrust_ok:
            # without the bit ArduCopter reads SET_ATTITUDE_TARGET's thrust as a climb rate
            link.set_param_bits(
                "GUID_OPTIONS", GUID_OPTIONS_THRUST_IS_THRUST, on_done=self._on_thrust_option
            )

    def _on_thrust_option(self, ok: bool) -> None:
        self._thrust_ok = ok
        self.event("guid_options", thrust_is_thrust=ok)
        if not ok:
            self.link.send_statustext(
                "flowswarm: cannot set GUID_OPTIONS bit 3: no attitude setpoints", 3
            )

    # --- the loop --------------------------------------------------------------------------------
    def run(self) -> int:
        try:
            deadline = time.monotonic() + 300.0
            while not self._stop.is_set():  # (a SIGTERM while waiting ends the process)
                try:
                    self.link.wait_heartbeat(timeout_s=1.0)
                    break
                except LinkError:
                    if time.monotonic() > deadline:
                        raise
            if self._stop.is_set():
                return 0
            self.link.send_heartbeat()  # a udpin link now knows where to answer
            self.prepare()
            self._sync_clock()
            # Everything made so far (modules, compiled kernels, the scenario) lives as long as
            # the process: keep it out of the collector's full passes, which would otherwise
            # walk it all again every few seconds of flight.
            gc.collect()
            gc.freeze()
            # A tick frees nearly everything it makes: a young-generation pass every 700 net
            # allocations (the default) is a few per second of cold-cache work for nothing.
            gc.set_threshold(20_000, 20, 100)
            k = self._grid_k()
            last_hb = 0.0
            while not self._stop.is_set() and not self.done:
                now = time.monotonic()
                due = self._tick_instant(k)
                if now < due:
                    # Sleep to the tick; the tick drains the link (the kernel queues what
                    # arrived). One wake-up per tick, not one per telemetry datagram: on a
                    # loaded machine every wake-up costs far more CPU than its work. The
                    # instant is recomputed after the sleep: the clock's fit may have moved.
                    time.sleep(min(due - now, 1.0))
                    continue
                if now - last_hb >= 1.0:
                    self.link.send_heartbeat()
                    last_hb = now
                lateness = (now - due) * self.clock.rate  # in swarm time
                if lateness > self.tick_s:
                    self.counters.late_ticks += 1
                    k = self._grid_k() - 1  # skip the backlog
                t0 = time.perf_counter()
                self._tick_k = k
                try:
                    self.tick()
                except LinkError:
                    raise
                except Exception as exc:  # noqa: BLE001 - a bad tick must not end the flight
                    # No setpoint this tick: the autopilot holds the last one, and its
                    # offboard-loss failsafe takes over if the ticks keep failing.
                    self.counters.reject("tick_error")
                    if self._once("tick_error_event", 2.0):
                        log.exception("tick failed")
                        self.event("error", message=f"tick: {type(exc).__name__}: {exc}")
                self._records["tick_ms"].append((time.perf_counter() - t0) * 1e3)
                self._records["late_ms"].append(max(lateness, 0.0) * 1e3)
                self._records.maybe_flush()
                k += 1
            return 0
        except LinkError as exc:
            self.event("error", message=str(exc))
            return 2
        finally:
            self.close()

    def close(self) -> None:
        self.event(
            "stop",
            counters=self.counters.rejected,
            link_rejected=self.link.rejected,
            ticks=self.counters.ticks,
            late_ticks=self.counters.late_ticks,
            cpu_s=round(time.process_time(), 3),
            run_s=round(time.monotonic() - self._t_start, 3),
            bus_received=None if self.bus is None else self.bus.received,
            bus_rejected=None if self.bus is None else self.bus.rejected,
            tracker_rejected=self.tracker.rejected,
            # detections: decoding the batches (bus) and fusing them into the tracker
            sensing_cpu_s=round(
                self._sensing_cpu.seconds
                + (0.0 if self.bus is None else self.bus.detections_cpu_s),
                3,
            ),
            tracker_updates=self._tracker_updates,
            sources=list(self.sc.sensing.sources),
            perception_batches=self._perception_batches,
            sources_received=dict(self.local_sources.received),
            sources_rejected=dict(self.local_sources.rejected),
        )
        try:
            self._save_records()
        finally:
            if self.bus is not None:
                self.bus.close()
            self.link.close()
            self._events.close()

    def _save_records(self) -> None:
        self._records.flush()

    # --- one tick ----------------------------------------------------------------------------
    def _once(self, key: str, period_s: float = 2.0) -> bool:
        """True at most once per ``period_s`` for ``key`` (command pacing)."""
        now = self.link.clock()
        if now - self._requested.get(key, -math.inf) < period_s:
            return False
        self._requested[key] = now
        return True

    def tick(self) -> None:
        try:
            self._tick()
        finally:
            with self._lock:  # the batches guidance did not take this tick are old by the next
                self._detections.clear()

    def _tick(self) -> None:
        self.link.poll(0.0)
        if self.bus is not None:
            self.bus.poll()  # peers' states and detections that arrived since the last tick
        self.counters.ticks += 1
        tau = self.tau()
        phase = self.timeline.phase(tau)
        st = self.link.state
        if self.link.origin_offset_enu_m is None and self._once("origin", 1.0):
            self.link.request_origin()
        if not self.link.link_ok:
            if self._once("link_lost_event", 5.0):
                self.event("link_lost")
            return  # nothing to fly on, nothing true to publish
        auth = self.authority
        for t in auth.update(tau, self._observe(phase)):
            self._announce(t)
        self._share_takeoff_point(st)
        self._check_sensor()
        if phase is Phase.TAKEOFF:
            if auth.may_take_off(phase):
                self._takeoff()
        elif phase in (Phase.FORM_UP, Phase.TRAJECTORY):
            if st.in_air and auth.state is not Authority.GROUNDED:
                self._guide(tau)
        elif phase is Phase.LAND:
            self._land()
        if not self.link.busy(MAV_CMD_DO_SET_MODE) and auth.mode_request_due(tau):
            self.link.set_offboard(on_done=lambda r: self.event("offboard_ack", result=r))
        if phase is Phase.LAND and not st.armed and st.landed_state in (0, MAV_LANDED_ON_GROUND):
            if self.cfg.stop_when_landed:
                self.event("landed")
                self.done = True
        self._publish(phase)

    def _share_takeoff_point(self, st) -> None:
        """Latch the take-off point (once: the first valid, fresh state on the ground, disarmed)
        and repeat it on the bus (:mod:`companion.takeoff_slots`)."""
        slots = self.slots
        if slots.point is None:
            fresh = self._state_age_s() <= self.sc.safety.max_state_age_s
            if not (st.valid and fresh and not st.armed and not st.in_air):
                return
            p = slots.latch(st.position_m, self.clock.boot_to_swarm(st.position_boot_s))
            self.event("takeoff_point", position_enu_m=[round(x, 3) for x in p.position_enu_m])
        every = max(1, round(TAKEOFF_REPEAT_S / self.tick_s))
        if self.bus is not None and self._tick_k % every == 0:
            try:
                self.bus.publish_takeoff(slots.point)
            except Exception:  # noqa: BLE001 - a bus problem must not stop the tick
                self.counters.reject("publish_takeoff")

    def _allocate_slots(self) -> None:
        """The slots, once, at the first guidance tick: from every take-off point heard (the
        peers' and the own) to the formation at the trajectory's start; an event and a
        STATUSTEXT say which slot this vehicle flies to."""
        heard = self.bus.takeoff_points()
        slot_of = self.slots.allocate(
            heard,
            self.membership.slots,
            self.trajectory(0.0),
            self.timeline.takeoff_altitude_m,
            self.membership.priority,
        )
        self.membership.assign(slot_of)
        own = [self.vid] if self.slots.point is not None else []
        points = sorted(vid for vid in {*heard, *own} if vid < len(slot_of))
        self.event("slots", slot_of=list(slot_of), from_takeoff_points=points)
        self.link.send_statustext(
            f"flowswarm: slot {slot_of[self.vid]} of {len(slot_of)}"
            f" ({len(points)} take-off points)",
            6,
        )

    def _refill_slots(self, members: tuple[int, ...], tau: float) -> None:
        """From the trajectory's start on, the slots re-allocated over the members whenever
        they change (:func:`companion.mission.refill_allocation`): an absent vehicle last heard
        in the air keeps its slot; an event and a STATUSTEXT say this vehicle's new slot."""
        if self.bus is None or tau < self.timeline.trajectory_at_s:
            return
        kept = frozenset(v for v, air in self._last_in_air.items() if air and v not in members)
        if not self.membership.refill(members, kept):
            return
        slot_of = self.membership.slot_of
        self.event("slots_reallocated", slot_of=list(slot_of), members=list(members),
                   kept=sorted(kept))  # fmt: skip
        self.link.send_statustext(
            f"flowswarm: slot {slot_of[self.vid]} of {len(slot_of)}"
            f" ({len(members)} members, {len(kept)} kept)",
            6,
        )

    def _observe(self, phase: Phase) -> Observation:
        st = self.link.state
        return Observation(
            phase=phase,
            armed=st.armed,
            in_air=st.in_air,
            mode=self._mode_kind(),
            mode_name=mode_name(self.link.flavour, st.custom_mode),
            request_pending=self.link.busy(MAV_CMD_DO_SET_MODE),
        )

    def _mode_kind(self) -> ModeKind:
        link, st = self.link, self.link.state
        if link.in_offboard:
            return ModeKind.OURS
        if link.flavour == "ardupilot":
            return ModeKind.LAND if st.custom_mode == ARDU_LAND else ModeKind.OTHER
        if st.px4_main_mode == PX4_MAIN_AUTO and st.px4_sub_mode == PX4_SUB_AUTO_LAND:
            return ModeKind.LAND
        if st.px4_main_mode == PX4_MAIN_AUTO and st.px4_sub_mode == PX4_SUB_AUTO_TAKEOFF:
            return ModeKind.TAKEOFF
        return ModeKind.OTHER

    def _announce(self, t: Transition) -> None:
        """A decision: an event, a STATUSTEXT for the pilot's ground station, and the state
        saved so that a restarted process keeps it."""
        self.event(f"authority_{t.kind}", text=t.text, **t.fields)
        self.link.send_statustext(t.text, t.severity)
        try:
            self.authority.save(self._authority_path, self.cfg.epoch_s)
        except OSError as exc:
            self.counters.reject("authority_save")
            log.warning("cannot save the authority state: %s", exc)

    def _land(self) -> None:
        """The land phase: LAND until the autopilot acknowledges one; never when hands off."""
        auth = self.authority
        if not auth.may_land() or self._land_pending or not self.link.state.armed:
            return

        def done(result: int) -> None:
            self._land_pending = False
            auth.on_land_ack(result == 0)  # MAV_RESULT_ACCEPTED
            self.event("land_ack", result=result)

        self._land_pending = True
        auth.on_land_sent()
        self.link.land(on_done=done)
        self.event("land")

    def _takeoff(self) -> None:
        """Arm, then take off (the take-off window only: :meth:`VehicleAuthority.may_take_off`).
        ArduCopter must be in GUIDED first: the engagement requests it."""
        st, link = self.link.state, self.link
        if link.flavour == "ardupilot" and not link.in_offboard:
            return
        arm, takeoff = MAV_CMD_COMPONENT_ARM_DISARM, MAV_CMD_NAV_TAKEOFF
        if not st.armed:
            if not link.busy(arm) and self._once("arm"):
                link.arm(on_done=lambda r: self.event("arm_ack", result=r))
            return
        if not st.in_air and not link.busy(takeoff) and self._once("takeoff", 3.0):
            alt = self.timeline.takeoff_altitude_m
            link.takeoff(alt, on_done=lambda r: self.event("takeoff_ack", result=r))
            self.event("takeoff", altitude_m=alt)

    # --- guidance ----------------------------------------------------------------------------
    def _peers(self) -> dict[int, wire.VehicleState]:
        """The peers that are members: fresh, alive, known, in the air and neither yielded nor
        in a failsafe (as published). The others in the air are kept in ``_outsiders`` (their
        position and velocity now), to be avoided as moving obstacles."""
        if self.bus is None:
            return {}
        snap = self.bus.peers_snapshot()  # swarm time (bus.poll() ran at the top of the tick)
        alive = self.bus.alive_peers()
        peers, outsiders = {}, {}
        for vid, s in snap.items():
            if vid >= self.sc.n_vehicles:
                self.counters.reject("unknown_id")
                continue
            if vid not in alive:
                continue
            health = int(s.health)  # (plain int bits: an IntFlag's operators cost microseconds)
            self._last_in_air[vid] = bool(health & _IN_AIR)
            if not health & _IN_AIR:
                continue
            if health & _OUTSIDER:
                outsiders[vid] = s
                continue
            peers[vid] = s
        self._last_peers.update(peers)
        if outsiders:
            now = self.swarm_now()
            pos, vel = self._flown_forward([_state_row(s) for s in outsiders.values()], now)
            self._outsiders = dict(zip(outsiders, zip(pos, vel, strict=True), strict=True))
        else:
            self._outsiders = {}
        return peers

    def _flown_forward(self, rows: list[tuple], now: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity (N, 3) now of the states ``rows`` (:func:`_state_row`), each
        flown forward from its stamp (:func:`extrapolate_peers`, compiled)."""
        r = np.array(rows, dtype=float)
        horizon = EXTRAPOLATION_PERIODS * self.share_period_s
        ok, pos, vel = extrapolate_rows(r, self.vp.mass_kg, now, horizon, MAX_PEER_ACCEL_MPS2)
        if not ok:  # the numpy reference says what is wrong (it raises)
            pos, vel = extrapolate_peers(
                r[:, 0:3], r[:, 3:6], r[:, 6:9] / self.vp.mass_kg, now - r[:, 9], horizon,
                max_acceleration=MAX_PEER_ACCEL_MPS2,
            )  # fmt: skip
        return pos, vel

    def _state_age_s(self) -> float:
        """Age of the own telemetry (LOCAL_POSITION_NED), in the autopilot's time."""
        return (self.link.clock() - self.link.state.position_time_s) * self.clock.rate

    def _check_state_fresh(self) -> bool:
        """Own telemetry within ``safety.max_state_age_s``. Stale: no setpoint goes out, so the
        autopilot's offboard-loss failsafe (PX4 ``COM_OF_LOSS_T``, ArduPilot ``GUID_TIMEOUT``)
        takes over; guidance resumes by itself only if the vehicle is still in OFFBOARD/GUIDED
        for the companion (a failsafe's mode change has latched ``yielded`` meanwhile)."""
        stale = self._state_age_s() > self.sc.safety.max_state_age_s
        if stale != self._state_stale:
            self._state_stale = stale
            age = self._state_age_s()
            text = (
                f"flowswarm: own position {age:.1f} s old: setpoints stopped"
                if stale
                else "flowswarm: own position fresh again"
            )
            self.event("state_stale" if stale else "state_fresh", age_s=round(age, 3))
            self.link.send_statustext(text, 4 if stale else 6)
        return not stale

    def _guide(self, tau: float) -> None:
        t_start = time.perf_counter()
        st = self.link.state
        if not st.valid:
            self.counters.reject("own_state_invalid")
            return
        if not self._check_state_fresh():
            return
        if self._on_sensor_loss(st):
            return
        if not self.cfg.guidance:
            self._hold(st)
            return
        if self.slots.slot_of is None and self.bus is not None:  # (alone: vehicle k, slot k)
            self._allocate_slots()
        peers = self._peers()
        members = tuple(sorted({self.vid, *peers}))
        self._refill_slots(members, tau)
        formation = self.membership.formation_for(members)
        if members != self._members_logged:
            self._members_logged = members
            self.event("formation", members=list(members))
        now = self.swarm_now()
        # the own state as it is (age 0, so not flown forward), the peers' flown to now
        own = (*st.position_m.tolist(), *st.velocity_mps.tolist(), 0.0, 0.0, 0.0, now)
        rows = [own if vid == self.vid else _state_row(peers[vid]) for vid in members]
        pos, vel = self._flown_forward(rows, now)
        positions = dict(zip(members, pos, strict=True))
        self._note_near_sensors(st.position_m, positions)
        with self._sensing_cpu:
            self._drain_detections(positions)
        ref = formation_reference(self.trajectory, self.timeline, tau)
        masses = self._masses.get(len(members))
        if masses is None:  # (the same array every tick: nothing writes to it)
            masses = self._masses[len(members)] = np.full(len(members), self.vp.mass_kg)
        out = formation_command(
            ref,
            pos,
            vel,
            masses,
            formation,
            self._obstacles(tau),
            self.sc.guidance,
            self.vp.gravity_mps2,
            self.membership.law_state,
            self.tick_s,
        )
        self.membership.law_state = out.state
        k = members.index(self.vid)
        self._fly(out, k, pos, vel, masses, float(ref.yaw), tau, t_start)
        self._record(out, k, pos, vel, tau, len(members))
        self._record_latency(peers)

    def _record_latency(self, peers: dict[int, wire.VehicleState]) -> None:
        """The reaction latency of the setpoint just sent, ms of swarm time: from the sensing
        instant of each detection batch fused since the last one (``detection_latency_ms``),
        and from the measurement instant of each peer state it is the first to use
        (``peer_latency_ms``)."""
        now, r = self.swarm_now(), self._records
        for t in self._fused_stamps:
            r["detection_latency_ms"].append((now - t) * 1e3)
        self._fused_stamps.clear()
        for vid, s in peers.items():
            if self._peer_seq.get(vid) != s.seq:
                self._peer_seq[vid] = s.seq
                r["peer_latency_ms"].append((now - s.send_time_s) * 1e3)

    def _fly(self, out, k: int, pos, vel, masses, yaw: float, tau: float, t_start: float) -> None:
        """Row ``k`` of the law's output to the autopilot: the setpoint (the shaper's reference
        state restarts when the vehicle (re-)enters OFFBOARD/GUIDED or a tick was skipped), and
        what it realises, published to the peers."""
        offboard = self.link.in_offboard
        last = self._last_guide_tau
        if (offboard and not self._was_offboard) or last is None or tau - last > 3 * self.tick_s:
            self._shaper.reset()
            last = None
        self._was_offboard, self._last_guide_tau = offboard, tau
        sp = self._shaper.setpoints(
            out.f_cmd[k : k + 1],
            pos[k : k + 1],
            vel[k : k + 1],
            yaw,
            masses[k : k + 1],
            self.vp.max_thrust_n,
            self.vp.gravity_mps2,
            dt_s=None if last is None else tau - last,
        )
        self._records["compute_ms"].append((time.perf_counter() - t_start) * 1e3)
        if not self._thrust_ok:
            self.counters.reject("thrust_option_unset")  # ArduCopter would read a climb rate
        elif not self.link.send_setpoint(sp, 0):
            self.counters.reject("non_finite_setpoint")
        # what the vehicle can realise, not the raw law output: the constraint forces of a large
        # formation can ask for hundreds of newtons, and peers extrapolating with that (measured:
        # 32 vehicles live) feed it back into the constraint error until the formation diverges
        a_sp = sp.acceleration_mps2[0]  # the limited acceleration, where the mode sends one
        if not np.isfinite(a_sp).all():
            limits = self.sc.setpoints.limits
            a_sp = force_to_acceleration_setpoint(
                out.f_cmd[k : k + 1], masses[k : k + 1], self.vp.gravity_mps2, limits
            )[0]
        self._applied = a_sp * self.vp.mass_kg
        self._activity = float(out.state.activity[k])

    def _record(self, out, k: int, pos, vel, tau: float, members: int) -> None:
        r = self._records
        r["tau"].append(tau)
        r["members"].append(members)
        # (rows of arrays made anew every tick: kept as they are, stacked when saved)
        r["position"].append(pos[k])
        r["velocity"].append(vel[k])
        r["r_d"].append(out.r_d[k])
        r["f_h"].append(out.f_h[k])
        r["f_s"].append(out.f_s[k])
        r["f_c"].append(out.f_c[k])
        r["activity"].append(self._activity)
        c = out.c
        r["formation_rms"].append(math.sqrt(float(c @ c) / c.size) if c.size else 0.0)

    def _hold(self, st) -> None:
        """Guidance off (the I/O floor): take the peers and detections as a flying companion
        does, and stream a position hold where the vehicle was when guidance would have begun."""
        peers = self._peers()
        self._note_near_sensors(
            st.position_m, {vid: np.asarray(s.position) for vid, s in peers.items()}
        )
        with self._lock:
            self._detections.clear()
        if self._hold_position is None:
            self._hold_position = st.position_m.copy()
        self.link.send_position_hold(self._hold_position, 0.0)
        self._records["tau"].append(self.tau())

    def _publish(self, phase: Phase) -> None:
        if self.bus is None:
            return
        st = self.link.state
        if not st.valid or self._state_age_s() > self.sc.safety.max_state_age_s:
            return  # nothing is published as true that is not (the peers' copy goes stale)
        health = _LINK_OK  # (the tick publishes only while the link is up)
        failsafe = st.system_status in (MAV_STATE_CRITICAL, MAV_STATE_EMERGENCY)
        if failsafe:
            health |= _FAILSAFE
        if self.authority.hands_off:
            health |= _YIELDED
        if self._sensor_lost:
            health |= _SENSOR_LOST
        if st.armed:
            health |= _ARMED
        if st.in_air:
            health |= _IN_AIR
        health |= _POSITION_OK  # st.valid
        if len(self.tracker):
            health |= _TRACKING
        if self._activity > 0.0:
            health |= _AVOIDING
        if self.authority.guiding:
            health |= _IN_FORMATION
        if self._tick_k % self.share_every and health == self._published_health:
            return  # not a sharing tick, and nothing a peer must hear at once
        self._published_health = health
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        qw, qx, qy, qz = st.quaternion_wxyz.tolist()
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        try:
            self.bus.publish_state_values(
                seq=self._seq,
                # the instant the state was measured (its telemetry stamp, on the swarm clock)
                send_time_s=self.clock.boot_to_swarm(st.position_boot_s),
                position_enu_m=st.position_m.tolist(),
                velocity_enu_mps=st.velocity_mps.tolist(),
                attitude_wxyz=(qw / qn, qx / qn, qy / qn, qz / qn) if qn > 0 else (qw, qx, qy, qz),
                mode=self._wire_mode(failsafe),
                health=health,
                force_enu_n=self._applied.tolist(),
                avoidance=min(max(self._activity, 0.0), 1.0),
            )
        except wire.WireError as exc:
            self.counters.reject(f"publish_{exc.reason}")

    def _wire_mode(self, failsafe: bool) -> int:
        st = self.link.state
        if failsafe:
            return int(wire.Mode.FAILSAFE)
        if not st.armed and not st.in_air:
            return int(wire.Mode.STANDBY)
        return _WIRE_MODE[self._mode_kind()]

"""The Zenoh swarm bus: a thin adapter between the companion and its peers (and the simulator).

What travels (encodings in :mod:`companion.wire`, keys there too):

- each vehicle's :class:`~companion.wire.VehicleState` on ``flowswarm/<swarm>/vehicle/<id>/state``
  (DROP congestion control: a lost state is better than a backlog of stale ones; not express,
  so that zenoh may batch what leaves at one instant: the companions tick in phase);
- obstacle detections (:class:`~companion.wire.DetectionBatch`) on ``.../vehicle/<id>/detections``
  (the simulator publishes each vehicle's simulated sensor there);
- a liveliness token ``flowswarm/<swarm>/alive/<id>`` per live companion: a killed peer is seen
  gone at once (socket closed), a frozen one when its lease expires (``lease_ms``, default 1 s).

Threading: subscriber callbacks run on zenoh's threads. They decode, validate and store under a
lock; they never raise into zenoh (garbled or foreign messages are dropped and counted in
:attr:`SwarmBus.rejected`, exceptions of user callbacks are counted as ``callback_error``). The
companion's tick thread reads :meth:`SwarmBus.peers_snapshot`.

Lifetime: zenoh's callback threads keep a process alive at interpreter exit while a session is
open (it hangs), so every session opened here is registered and closed by :meth:`SwarmBus.close`
(or the context manager), and, as a safety net, by :func:`close_all_sessions` which runs at
interpreter shutdown before Python joins its threads. Never ``fork`` after opening a session: start
peers with ``subprocess``/spawn.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import zenoh

from companion import wire
from companion.records import SampledCpu
from companion.wire import DetectionBatch, VehicleState, WireError

__all__ = [
    "BUS_REJECT_REASONS",
    "BusConfig",
    "SwarmBus",
    "close_all_sessions",
    "open_session",
    "open_sessions_count",
]

log = logging.getLogger(__name__)

#: Keys of :attr:`SwarmBus.rejected`: every :data:`companion.wire.REASONS` plus ``id_mismatch``
#: (the payload's vehicle id differs from the key's), ``own_id`` (another session publishes
#: states under this bus's vehicle id: a configuration conflict), ``out_of_order`` (a state
#: neither newer in seq nor in send time than the peer's stored state while that one is fresh),
#: ``future`` (a state's ``send_time_s``, or a time-checked detection batch's ``t_s``, more than
#: ``max_future_s`` ahead of the bus's clock), ``stale`` (a time-checked detection batch older
#: than ``max_age_s`` by the bus's clock), ``callback_error`` (a user callback raised),
#: ``bad_kind`` (a DELETE sample on a data key), ``ring_overflow`` (pull mode: a ring buffer
#: was found full, so samples may have been dropped unseen) and ``takeoff_changed`` (a peer's
#: take-off point other than the one it first sent: the first is kept).
BUS_REJECT_REASONS = wire.REASONS + (
    "id_mismatch",
    "own_id",
    "out_of_order",
    "future",
    "stale",
    "callback_error",
    "bad_kind",
    "ring_overflow",
    "takeoff_changed",
)

_MODES = ("peer", "client", "router")


# --------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class BusConfig:
    """How a companion joins the swarm's Zenoh network.

    Attributes:
        swarm: swarm name (``[A-Za-z0-9_-]{1,64}``): the second level of every key.
        mode: ``"peer"`` (default; a mesh completed by gossip), ``"client"`` (through a router)
            or ``"router"`` (to run a router in-process, e.g. in tests or on a ground station).
        listen: endpoints to listen on, e.g. ``("tcp/127.0.0.1:7447",)`` (not in client mode).
        connect: endpoints to connect to (seed peers, or the router in client mode).
        multicast_scouting: UDP multicast discovery (off: explicit endpoints only).
        gossip: gossip scouting over unicast (completes the mesh from one seed).
        lease_ms: link lease, ms (``transport/link/tx/lease``): a frozen peer is declared gone
            after about 0.75 x this (zenoh's default 10000 ms takes ~9.5 s).
        connect_timeout_ms: client mode: how long ``open()`` waits for the router, ms; -1 waits
            (and retries) forever, so a companion started before its router keeps trying.
        retry_period_init_ms, retry_period_max_ms: reconnection back-off (first and largest
            period, ms; doubling in between) for every connect endpoint.
        tls_root_ca, tls_cert, tls_key: PEM file paths for ``tls/`` endpoints (the certificate
            and key serve both listening and connecting).
        tls_mutual: require and present client certificates (mutual TLS).
        access_control: Zenoh's ``access_control`` section, applied to what arrives on this
            session's links (:func:`companion.acl.swarm_access_control`); None: none.
        extra: more zenoh config entries, key path -> JSON5 text, inserted last.
    """

    swarm: str
    mode: str = "peer"
    listen: Sequence[str] = ()
    connect: Sequence[str] = ()
    multicast_scouting: bool = False
    gossip: bool = True
    lease_ms: int = 1000
    connect_timeout_ms: int = -1
    retry_period_init_ms: int = 100
    retry_period_max_ms: int = 1000
    tls_root_ca: str | None = None
    tls_cert: str | None = None
    tls_key: str | None = None
    tls_mutual: bool = False
    access_control: dict | None = None
    extra: dict[str, str] = field(default_factory=dict)

    def __post_init__(self) -> None:
        wire.validate_swarm(self.swarm)
        if self.mode not in _MODES:
            raise ValueError(f"BusConfig.mode must be one of {_MODES}, got {self.mode!r}")
        object.__setattr__(self, "listen", tuple(str(e) for e in self.listen))
        object.__setattr__(self, "connect", tuple(str(e) for e in self.connect))
        if self.mode == "client":
            if self.listen:
                raise ValueError("BusConfig: a client does not listen")
            if not self.connect and not self.multicast_scouting:
                raise ValueError("BusConfig: a client needs a router endpoint in 'connect'")
        if int(self.lease_ms) <= 0:
            raise ValueError(f"BusConfig.lease_ms must be > 0, got {self.lease_ms}")
        if int(self.connect_timeout_ms) < -1:
            raise ValueError("BusConfig.connect_timeout_ms must be -1 or >= 0")
        if not 0 < self.retry_period_init_ms <= self.retry_period_max_ms:
            raise ValueError("BusConfig: need 0 < retry_period_init_ms <= retry_period_max_ms")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("BusConfig: tls_cert and tls_key go together")

    def zenoh_entries(self) -> list[tuple[str, str]]:
        """The (key path, JSON5 value) pairs :meth:`to_zenoh_config` inserts, in order."""
        j = json.dumps
        out = [
            ("mode", j(self.mode)),
            ("listen/endpoints", j(list(self.listen))),
            ("connect/endpoints", j(list(self.connect))),
            ("scouting/multicast/enabled", j(bool(self.multicast_scouting))),
            ("scouting/gossip/enabled", j(bool(self.gossip))),
            ("scouting/delay", "0"),  # the default 500 ms delay makes open() slow
            ("transport/link/tx/lease", j(int(self.lease_ms))),
            # connect/retry is an optional object: its leaves cannot be inserted one by one.
            (
                "connect/retry",
                j(
                    {
                        "period_init_ms": int(self.retry_period_init_ms),
                        "period_max_ms": int(self.retry_period_max_ms),
                        "period_increase_factor": 2,
                    }
                ),
            ),
        ]
        if self.mode == "client":
            out += [
                ("connect/timeout_ms", j(int(self.connect_timeout_ms))),
                ("connect/exit_on_failure", "false"),
            ]
        if self.tls_root_ca is not None:
            out.append(("transport/link/tls/root_ca_certificate", j(str(self.tls_root_ca))))
        if self.tls_cert is not None and self.tls_key is not None:
            out += [
                ("transport/link/tls/listen_certificate", j(str(self.tls_cert))),
                ("transport/link/tls/listen_private_key", j(str(self.tls_key))),
                ("transport/link/tls/connect_certificate", j(str(self.tls_cert))),
                ("transport/link/tls/connect_private_key", j(str(self.tls_key))),
            ]
        if self.tls_mutual:
            out.append(("transport/link/tls/enable_mtls", "true"))
        if self.access_control is not None:
            out.append(("access_control", j(self.access_control)))
        out += list(self.extra.items())
        return out

    def to_zenoh_config(self) -> zenoh.Config:
        """A ``zenoh.Config``, one ``insert_json5`` per entry (bad key: ``zenoh.ZError``)."""
        cfg = zenoh.Config()
        for key, value in self.zenoh_entries():
            cfg.insert_json5(key, value)
        return cfg


# --------------------------------------------------------------------------------- sessions
_sessions: dict[int, zenoh.Session] = {}
_sessions_lock = threading.Lock()
_exit_hook_installed = False


def _install_exit_hook() -> None:
    """Close leaked sessions at interpreter shutdown, *before* Python joins non-daemon threads
    (a plain ``atexit`` handler runs after that join, which never ends while a session is open).
    ``threading._register_atexit`` is private but is what ``concurrent.futures`` uses."""
    global _exit_hook_installed
    if _exit_hook_installed:
        return
    register = getattr(threading, "_register_atexit", None)
    if register is not None:
        try:
            register(close_all_sessions)
        except RuntimeError:  # interpreter already shutting down
            return
    _exit_hook_installed = True


def open_session(config: BusConfig) -> zenoh.Session:
    """Open a zenoh session from ``config``, registered so :func:`close_all_sessions` can close
    it. Use this (not ``zenoh.open``) for raw sessions, e.g. an in-process router."""
    session = zenoh.open(config.to_zenoh_config())
    with _sessions_lock:
        _sessions[id(session)] = session
        _install_exit_hook()
    return session


def _close_session(session: zenoh.Session) -> None:
    with _sessions_lock:
        _sessions.pop(id(session), None)
    if not session.is_closed():
        session.close()


def close_all_sessions() -> int:
    """Close every session opened through this module and still open; returns how many."""
    with _sessions_lock:
        leaked = list(_sessions.values())
        _sessions.clear()
    n = 0
    for session in leaked:
        try:
            if not session.is_closed():
                session.close()
                n += 1
        except Exception:  # closing must go on for the others
            log.exception("closing a leaked zenoh session")
    return n


def open_sessions_count() -> int:
    """Number of registered sessions not yet closed."""
    with _sessions_lock:
        return sum(1 for s in _sessions.values() if not s.is_closed())


# --------------------------------------------------------------------------------- bus
@dataclass
class _Entry:
    state: VehicleState
    received_s: float  # on the bus's clock


def _newer(state: VehicleState, old: VehicleState) -> bool:
    """Whether ``state`` is newer than ``old`` in ``seq`` or in ``send_time_s``."""
    return state.seq > old.seq or state.send_time_s > old.send_time_s


StateCallback = Callable[[VehicleState], None]
DetectionsCallback = Callable[[DetectionBatch], None]
IdCallback = Callable[[int], None]


class SwarmBus:
    """One companion's (or the simulator's) connection to the swarm.

    Args:
        config: the network configuration.
        vehicle_id: this companion's vehicle id (0..65534); None for an observer such as the
            simulator bridge (publishes detections for any vehicle, has no own state).
        max_age_s: states older than this (send-time age, or receive age) on the bus's clock
            are left out of :meth:`peers_snapshot`, s; time-checked detection batches older
            than this are rejected (``stale``).
        max_future_s: states (and time-checked detection batches) stamped more than this ahead
            of the bus's clock are rejected (``future``), s (default 0.5: the scenario's
            ``safety.max_future_s``).
        clock: the swarm's clock (default ``time.time``; a companion passes its autopilot's
            clock, :mod:`companion.clock`), s: receive times are stamped with it, and
            ``peers_snapshot`` uses it when it gets no ``now_s``.

    Ordering of a peer's states (what :meth:`subscribe_states` keeps, one entry per peer), with
    ``now`` the bus's clock at arrival:

    1. a state stamped ``send_time_s > now + max_future_s`` is rejected (``future``) before it
       is compared or stored, so a far-future stamp can never become the reference;
    2. while the peer's stored state is *fresh* (what :meth:`peers_snapshot` would return: send
       age and receive age within ``max_age_s``), a new state must be newer than it in ``seq``
       or in ``send_time_s``, else it is rejected (``out_of_order``): a duplicate, or a replay
       of an older genuine state (older in both). A restarted peer (seq reset) is newer in time;
    3. once the stored state is stale, the next state is accepted whatever its ``seq`` and send
       time: ordering never outlives freshness.

    So a forged state (any ``seq``, a send time that passes rule 1) holds off a peer's genuine
    states for at most ``max_age_s`` after it arrived (less once their send times overtake its
    stamp, i.e. within ``max_future_s``): a peer's newest genuine state is used again within the
    staleness bound of the forgery stopping. A replay accepted under rule 3 is older than the
    stale state it replaces, so it is stale too and never reaches :meth:`peers_snapshot` (up to
    the sender's clock lead, itself bounded by rule 1). A clock reading NaN (not synchronised)
    judges nothing: states are stored but never fresh (poll, or subscribe, once it is synced).
    The bus cannot tell a forgery from a plausible genuine state: that needs authentication
    (TLS, :class:`BusConfig`).

    Delivery: by default (``pull=False``) states and detections are handled on zenoh's callback
    threads as they arrive. With ``pull=True`` they wait in a ring buffer per subscription
    (``pull_capacity`` samples; the oldest are dropped first, counted as ``ring_overflow`` when
    seen) and are handled, with the same checks and callbacks, on the caller's thread in
    :meth:`poll`: a companion drains them once per tick, which saves a thread wake-up and a GIL
    hand-over per sample (measured: 9.3 % -> 6.6 % of a core for 7 peers at 50 Hz). Liveliness
    is always delivered by callback (joins and leaves are rare and must not wait for a tick).

    Opening raises ``zenoh.ZError`` (port in use, bad config). In client mode with
    ``connect_timeout_ms=-1`` the constructor blocks until the router answers.
    """

    def __init__(
        self,
        config: BusConfig,
        vehicle_id: int | None = None,
        *,
        max_age_s: float = 0.5,
        max_future_s: float = 0.5,
        clock: Callable[[], float] = time.time,
        pull: bool = False,
        pull_capacity: int = 256,
    ) -> None:
        if vehicle_id is not None and not 0 <= int(vehicle_id) <= wire.VEHICLE_ID_MAX:
            raise ValueError(f"vehicle_id {vehicle_id} not in 0..{wire.VEHICLE_ID_MAX}")
        if not (math.isfinite(max_age_s) and max_age_s > 0.0):
            raise ValueError(f"max_age_s must be finite and > 0, got {max_age_s}")
        if not (math.isfinite(max_future_s) and max_future_s >= 0.0):
            raise ValueError(f"max_future_s must be finite and >= 0, got {max_future_s}")
        self.config = config
        self.swarm = config.swarm
        self.vehicle_id = None if vehicle_id is None else int(vehicle_id)
        self.max_age_s = float(max_age_s)
        self.max_future_s = float(max_future_s)
        self._clock = clock
        self._lock = threading.Lock()
        self._latest: dict[int, _Entry] = {}
        self._alive: set[int] = set()
        self._rejected = dict.fromkeys(BUS_REJECT_REASONS, 0)
        self._received = {
            "state": 0,
            "detections": 0,
            "detections_skipped": 0,
            "join": 0,
            "leave": 0,
            "takeoff": 0,
        }
        self._takeoffs: dict[int, wire.TakeoffPoint] = {}
        #: CPU time (s, estimated) spent taking detection batches: parse, check, callback
        self._detections_cpu = SampledCpu()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[Any] = []  # kept referenced: undeclared when collected
        self._tokens: dict[int, zenoh.LivelinessToken] = {}
        self._closed = False
        if pull_capacity < 1:
            raise ValueError(f"pull_capacity must be >= 1, got {pull_capacity}")
        self.pull = bool(pull)
        self.pull_capacity = int(pull_capacity)
        self._rings: list[tuple[Any, Callable[[zenoh.Sample], None]]] = []
        self._state_key = None if vehicle_id is None else wire.state_key(self.swarm, vehicle_id)
        self._session = open_session(config)

    # ------------------------------------------------------------------ lifetime
    @property
    def session(self) -> zenoh.Session:
        """The underlying zenoh session (for diagnostics; do not close it directly)."""
        return self._session

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """Undeclare everything and close the session (idempotent). Not from a bus callback."""
        if self._closed:
            return
        self._closed = True
        _close_session(self._session)  # outside self._lock: callbacks may be waiting on it
        self._publishers.clear()
        self._subscribers.clear()
        self._tokens.clear()

    def __enter__(self) -> SwarmBus:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError("SwarmBus is closed")

    # ------------------------------------------------------------------ counters
    @property
    def detections_cpu_s(self) -> float:
        """CPU time (s, estimated from a sample: :class:`companion.records.SampledCpu`) spent
        taking detection batches: parse, check, callback."""
        return self._detections_cpu.seconds

    @property
    def rejected(self) -> dict[str, int]:
        """Dropped incoming messages by reason (a copy; keys: :data:`BUS_REJECT_REASONS`)."""
        with self._lock:
            return dict(self._rejected)

    @property
    def received(self) -> dict[str, int]:
        """Accepted incoming messages: ``state``, ``detections``, ``join``, ``leave``,
        ``takeoff`` (a copy),
        and ``detections_skipped``: valid-keyed batches not decoded because the subscriber did
        not want their sensor (:meth:`subscribe_detections`' ``wanted``)."""
        with self._lock:
            return dict(self._received)

    def _reject(self, reason: str, key: object) -> None:
        with self._lock:
            first = self._rejected.get(reason, 0) == 0
            self._rejected[reason] = self._rejected.get(reason, 0) + 1
        (log.warning if first else log.debug)("bus %s: rejected %s on %s", self.swarm, reason, key)

    def _run_user(self, fn: Callable[[Any], None] | None, arg: Any) -> None:
        if fn is None:
            return
        try:
            fn(arg)
        except Exception:
            self._reject("callback_error", getattr(fn, "__name__", fn))
            log.debug("bus callback raised", exc_info=True)

    def _declare(self, key: str, on_sample: Callable[[zenoh.Sample], None], origin) -> None:
        """A subscriber that hands each sample to ``on_sample``: on zenoh's thread, or (pull
        mode) from a ring buffer drained by :meth:`poll`."""
        if self.pull:
            ring = zenoh.handlers.RingChannel(self.pull_capacity)
            sub = self._session.declare_subscriber(key, ring, allowed_origin=origin)
            self._rings.append((sub, on_sample))
        else:
            sub = self._session.declare_subscriber(key, on_sample, allowed_origin=origin)
        self._subscribers.append(sub)

    def poll(self) -> int:
        """Pull mode: handle every sample waiting in the ring buffers, on this thread; returns
        how many. (Does nothing in callback mode.)"""
        n = 0
        for sub, on_sample in self._rings:
            k = 0
            while (sample := sub.try_recv()) is not None:
                on_sample(sample)
                k += 1
            if k >= self.pull_capacity:
                # the ring was full: it may have dropped samples we never saw (oldest first)
                self._reject("ring_overflow", str(sub.key_expr))
            n += k
        return n

    # ------------------------------------------------------------------ publishing
    def _publisher(self, key: str) -> zenoh.Publisher:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._session.declare_publisher(
                key,
                congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_HIGH,
                # Not express: zenoh then batches messages bound for one link at one instant
                # (the peers' states of a tick, the simulator's detections of a sensor
                # sweep). Measured with bare zenoh sessions, 8 peers at 50 Hz in phase: 34 ->
                # 30 % of a core for the mesh; latency p50 0.73 -> 0.75 ms, p99 1.1 -> 1.5 ms.
                express=False,
            )
            self._publishers[key] = pub
        return pub

    def publish_state(self, state: VehicleState) -> None:
        """Publish this vehicle's state (its ``vehicle_id`` must be the bus's, when set)."""
        self._check_open()
        if self.vehicle_id is not None and state.vehicle_id != self.vehicle_id:
            raise ValueError(f"state of vehicle {state.vehicle_id} on bus of {self.vehicle_id}")
        key = wire.state_key(self.swarm, state.vehicle_id)
        self._publisher(key).put(wire.encode_state(state))

    def publish_state_values(self, **values: Any) -> None:
        """Publish this bus's vehicle's state from plain values (the :class:`VehicleState`
        fields but ``vehicle_id``), without building the state: the companion's path at the
        tick rate. Invalid values raise :class:`WireError` as the constructor would."""
        self._check_open()
        if self._state_key is None:
            raise ValueError("publish_state_values needs the bus's vehicle id")
        payload = wire.encode_state_values(vehicle_id=self.vehicle_id, **values)
        self._publisher(self._state_key).put(payload)

    def publish_detections(self, batch: DetectionBatch, perception: bool = False) -> None:
        """Publish one sensor batch on the sensing vehicle's detections key (``perception``:
        on the perception key of the source ``batch.vehicle_id``)."""
        self._check_open()
        key = (wire.perception_key if perception else wire.detections_key)(
            self.swarm, batch.vehicle_id
        )
        self._publisher(key).put(wire.encode_detections(batch))

    def publish_takeoff(self, point: wire.TakeoffPoint) -> None:
        """Publish this vehicle's take-off point (the companion repeats it, for late joiners)."""
        self._check_open()
        if self.vehicle_id is not None and point.vehicle_id != self.vehicle_id:
            raise ValueError(f"take-off of vehicle {point.vehicle_id} on bus of {self.vehicle_id}")
        key = wire.takeoff_key(self.swarm, point.vehicle_id)
        self._publisher(key).put(wire.encode_takeoff(point))

    def declare_alive(self, vehicle_id: int | None = None) -> None:
        """Declare the liveliness token of ``vehicle_id`` (default: this bus's); idempotent.
        The token lives until :meth:`close` (or the process dies)."""
        self._check_open()
        vid = self.vehicle_id if vehicle_id is None else int(vehicle_id)
        if vid is None:
            raise ValueError("declare_alive needs a vehicle id")
        if vid not in self._tokens:
            token = self._session.liveliness().declare_token(wire.alive_key(self.swarm, vid))
            self._tokens[vid] = token

    # ------------------------------------------------------------------ states
    def subscribe_states(self, callback: StateCallback | None = None) -> None:
        """Receive every peer's state into the latest-wins table read by :meth:`peers_snapshot`;
        ``callback(state)`` (optional, on a zenoh thread) is called for each accepted state.

        Own-session puts are not delivered; a state from elsewhere carrying this bus's id is
        rejected as ``own_id``. Ordering (``future``, ``out_of_order``): see the class docstring.
        """
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                self._on_state(sample, callback)
            except Exception:  # never into zenoh's thread
                self._reject("callback_error", "state handler")
                log.exception("bus state handler")

        self._declare(wire.state_key_all(self.swarm), on_sample, zenoh.Locality.REMOTE)

    def _peer_message(self, sample: zenoh.Sample, parse_key, decode) -> Any:
        """A peer's message on its own key (``parse_key`` of the key, ``decode`` of the
        payload), or None with the defect counted: a DELETE, a foreign key, a bad payload, a
        vehicle id other than the key's, this bus's own id."""
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            self._reject("bad_kind", key)
            return None
        try:
            key_id = parse_key(key, self.swarm)
            msg = decode(sample.payload.to_bytes())
        except WireError as exc:
            self._reject(exc.reason, key)
            return None
        if msg.vehicle_id != key_id:
            self._reject("id_mismatch", key)
            return None
        if msg.vehicle_id == self.vehicle_id:
            self._reject("own_id", key)
            return None
        return msg

    def _on_state(self, sample: zenoh.Sample, callback: StateCallback | None) -> None:
        state = self._peer_message(sample, wire.parse_state_key, wire.decode_state)
        if state is None:
            return
        key, key_id = str(sample.key_expr), state.vehicle_id
        now = self._clock()
        if state.send_time_s > now + self.max_future_s:
            self._reject("future", key)
            return
        with self._lock:
            old = self._latest.get(key_id)
            if old is not None and self._fresh(old, now) and not _newer(state, old.state):
                self._rejected["out_of_order"] += 1
                return
            self._latest[key_id] = _Entry(state, now)
            self._received["state"] += 1
        self._run_user(callback, state)

    def _fresh(self, entry: _Entry, now: float) -> bool:
        """Whether a stored state is fresh at ``now``: sent and received within ``max_age_s``
        (False for a NaN ``now``). :meth:`peers_snapshot` returns exactly the fresh ones."""
        age = self.max_age_s
        return now - entry.state.send_time_s <= age and now - entry.received_s <= age

    def peers_snapshot(self, now_s: float | None = None) -> dict[int, VehicleState]:
        """Latest state of each peer that is fresh: ``now_s - send_time_s <= max_age_s`` (``now_s``
        on the swarm's clock, default ``clock()``) and received within ``max_age_s`` (on the
        bus's clock; guards against a sender's clock running ahead). A peer whose
        liveliness token went away is removed at once (with :meth:`subscribe_liveliness`)."""
        now = self._clock() if now_s is None else float(now_s)
        with self._lock:
            return {vid: e.state for vid, e in self._latest.items() if self._fresh(e, now)}

    # ------------------------------------------------------------------ detections
    def subscribe_detections(
        self,
        callback: DetectionsCallback,
        vehicle_id: int | None = None,
        *,
        include_local: bool = False,
        wanted: Callable[[int], bool] | None = None,
        empty_wanted: Callable[[int], bool] | None = None,
        check_time: bool = False,
        perception: bool = False,
    ) -> None:
        """``callback(batch)`` (on a zenoh thread) for every valid detection batch: of one
        vehicle's sensor (``vehicle_id``, e.g. this vehicle's simulated sensor), or of all.
        Own-session puts are skipped unless ``include_local``. Empty batches (a sensor's
        heartbeat) are valid and delivered like any other.

        ``check_time``: the batches' ``t_s`` is swarm time on the bus's clock; a batch stamped
        more than ``max_future_s`` ahead of ``clock()`` is rejected (``future``), one older than
        ``max_age_s`` (``stale``); a NaN clock rejects nothing. Off by default for subscribers
        whose batches are stamped on another time base (a simulator's sim time); a flying
        companion turns it on.

        ``wanted(sensor_id)``, asked before a batch is decoded (the sensor's id is in the key):
        False skips it unparsed and counts it in ``received["detections_skipped"]``. With it a
        companion pays only for the sensors whose detections can reach its own sensing region,
        not for every vehicle of the swarm.

        ``empty_wanted(sensor_id)``, asked for a batch without detections (a bare header: a
        sensor's heartbeat), likewise: False skips it undecoded (``detections_skipped``). A
        companion needs its own sensor's heartbeats, not its neighbours'.

        ``perception``: the batches of the sources that are not vehicles
        (``flowswarm/<swarm>/perception/<id>/detections``, :func:`companion.wire.perception_key`)
        instead of the vehicles' sensors; ``vehicle_id`` then names one such source."""
        self._check_open()
        if perception:
            key = wire.perception_key(self.swarm, "*" if vehicle_id is None else vehicle_id)
            parse = wire.parse_perception_key
        else:
            key = (
                wire.detections_key_all(self.swarm)
                if vehicle_id is None
                else wire.detections_key(self.swarm, vehicle_id)
            )
            parse = wire.parse_detections_key

        def on_sample(sample: zenoh.Sample) -> None:
            with self._detections_cpu:
                try:
                    self._on_detections(sample, callback, wanted, check_time, parse, empty_wanted)
                except Exception:
                    self._reject("callback_error", "detections handler")
                    log.exception("bus detections handler")

        origin = zenoh.Locality.ANY if include_local else zenoh.Locality.REMOTE
        self._declare(key, on_sample, origin)

    def _on_detections(
        self,
        sample: zenoh.Sample,
        callback: DetectionsCallback,
        wanted: Callable[[int], bool] | None = None,
        check_time: bool = False,
        parse: Callable[[Any, str], int] = wire.parse_detections_key,
        empty_wanted: Callable[[int], bool] | None = None,
    ) -> None:
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            self._reject("bad_kind", key)
            return
        try:
            key_id = parse(key, self.swarm)
            payload = None
            if wanted is None or wanted(key_id):
                payload = sample.payload.to_bytes()
                empty = len(payload) == wire.DETECTION_HEADER_SIZE  # (a bare header)
                if empty and empty_wanted is not None and not empty_wanted(key_id):
                    payload = None
            if payload is None:
                with self._lock:
                    self._received["detections_skipped"] += 1
                return
            batch = wire.decode_detections(payload)
        except WireError as exc:
            self._reject(exc.reason, key)
            return
        if batch.vehicle_id != key_id:
            self._reject("id_mismatch", key)
            return
        if check_time and (reason := self._time_reject(batch.t_s)) is not None:
            self._reject(reason, key)
            return
        with self._lock:
            self._received["detections"] += 1
        self._run_user(callback, batch)

    def _time_reject(self, t_s: float) -> str | None:
        """``future``, ``stale`` or None (acceptable) for a stamp ``t_s`` on the bus's clock."""
        now = self._clock()
        if t_s > now + self.max_future_s:
            return "future"
        if now - t_s > self.max_age_s:
            return "stale"
        return None

    # ------------------------------------------------------------------ take-off points
    def subscribe_takeoffs(self) -> None:
        """Receive the peers' take-off points into the table read by :meth:`takeoff_points`.
        A point is latched: the first valid one of a peer is kept, a different one later is
        rejected (``takeoff_changed``); the same one again (the peer repeats it) is taken."""
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                self._on_takeoff(sample)
            except Exception:  # never into zenoh's thread
                self._reject("callback_error", "take-off handler")
                log.exception("bus take-off handler")

        self._declare(wire.takeoff_key_all(self.swarm), on_sample, zenoh.Locality.REMOTE)

    def _on_takeoff(self, sample: zenoh.Sample) -> None:
        point = self._peer_message(sample, wire.parse_takeoff_key, wire.decode_takeoff)
        if point is None:
            return
        with self._lock:
            old = self._takeoffs.setdefault(point.vehicle_id, point)
            if old == point:
                self._received["takeoff"] += 1
                return
        self._reject("takeoff_changed", str(sample.key_expr))

    def takeoff_points(self) -> dict[int, wire.TakeoffPoint]:
        """The peers' take-off points received so far, by vehicle id (a copy)."""
        with self._lock:
            return dict(self._takeoffs)

    # ------------------------------------------------------------------ liveliness
    def subscribe_liveliness(
        self, on_join: IdCallback | None = None, on_leave: IdCallback | None = None
    ) -> None:
        """Follow the peers' liveliness tokens (``history=True``: peers already alive are
        reported at once). ``on_join(id)`` / ``on_leave(id)`` run on a zenoh thread; a leaving
        peer's state is dropped from the snapshot. This bus's own token is ignored."""
        self._check_open()

        def on_sample(sample: zenoh.Sample) -> None:
            try:
                self._on_liveliness(sample, on_join, on_leave)
            except Exception:
                self._reject("callback_error", "liveliness handler")
                log.exception("bus liveliness handler")

        sub = self._session.liveliness().declare_subscriber(
            wire.alive_key_all(self.swarm), on_sample, history=True
        )
        self._subscribers.append(sub)

    def _on_liveliness(
        self, sample: zenoh.Sample, on_join: IdCallback | None, on_leave: IdCallback | None
    ) -> None:
        key = str(sample.key_expr)
        try:
            vid = wire.parse_alive_key(key, self.swarm)
        except WireError as exc:
            self._reject(exc.reason, key)
            return
        if vid == self.vehicle_id:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            with self._lock:
                self._alive.add(vid)
                self._received["join"] += 1
            self._run_user(on_join, vid)
        else:
            with self._lock:
                self._alive.discard(vid)
                self._latest.pop(vid, None)
                self._received["leave"] += 1
            self._run_user(on_leave, vid)

    def alive_peers(self) -> set[int]:
        """Ids of the peers whose liveliness token is present (needs subscribe_liveliness)."""
        with self._lock:
            return set(self._alive)

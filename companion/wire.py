"""On-wire encodings of the swarm bus: the one module that knows the bytes.

Every message is compact little-endian binary (``struct`` / numpy), starting with a magic byte
(which also names the message kind) and a version byte. Decoding validates everything and raises
:class:`WireError` with a short machine-readable ``reason`` (see :data:`REASONS`); it never raises
anything else on any ``bytes`` input. Frames and units: ENU inertial frame (x east, y north, z up),
FLU body frame, SI units, quaternions scalar first ``[w, x, y, z]`` (body -> inertial, as in
:mod:`companion.guidance.rotations`).

Messages (sizes in bytes):

``VehicleState`` (magic ``0x53`` 'S', version 1), :data:`STATE_SIZE` = 99 bytes::

    off size type     field
      0   1  u8       magic 0x53
      1   1  u8       version 1
      2   2  u16      vehicle_id (0..65534; 65535 reserved)
      4   4  u32      seq (sender's counter, wraps)
      8   8  f64      send_time_s (when the state was measured, swarm time, s)
     16  24  3 x f64  position_enu_m
     40  24  3 x f64  velocity_enu_mps
     64  16  4 x f32  attitude_wxyz (body FLU -> ENU, unit norm)
     80  12  3 x f32  force_enu_n (commanded acceleration x mass, within limits, N)
     92   4  f32      avoidance (avoidance activity, 0..1)
     96   2  u16      health (:class:`Health` bits; unknown bits rejected)
     98   1  u8       mode (:class:`Mode`)

``DetectionBatch`` (magic ``0x44`` 'D', version 1), 16 + 56 K bytes (K <= :data:`MAX_DETECTIONS`)::

    header
      0   1  u8       magic 0x44
      1   1  u8       version 1
      2   2  u16      vehicle_id (the sensing vehicle)
      4   2  u16      count K
      6   2  u16      reserved, 0
      8   8  f64      t_s (time stamp of the detections: swarm time, Unix s)
    record k (56 bytes, at 16 + 56 k)
      0  24  3 x f64  position_enu_m (measured centre)
     24   4  i32      obstacle id (-1: unknown)
     28  12  3 x f32  semi_axes_m (> 0)
     40  16  4 x f32  quat_wxyz (ellipsoid body -> ENU, unit norm)

``TakeoffPoint`` (magic ``0x48`` 'H', version 1), :data:`TAKEOFF_SIZE` = 40 bytes: where a
vehicle stood before it took off, latched once; the input of the live slot allocation
(:mod:`companion.takeoff_slots`)::

    off size type     field
      0   1  u8       magic 0x48
      1   1  u8       version 1
      2   2  u16      vehicle_id
      4   4  u32      reserved, 0
      8   8  f64      t_s (when it was latched, swarm time, s)
     16  24  3 x f64  position_enu_m

Key expressions: ``flowswarm/<swarm>/vehicle/<id>/state``, ``.../vehicle/<id>/detections``,
``.../vehicle/<id>/takeoff`` and
the liveliness key ``flowswarm/<swarm>/alive/<id>``; ``<id>`` is the decimal vehicle id without
leading zeros and ``<swarm>`` matches ``[A-Za-z0-9_-]{1,64}``.

Float32 fields are stored in the dataclasses already rounded to float32, so
``decode_state(encode_state(s)) == s`` holds exactly.
"""

from __future__ import annotations

import enum
import functools
import math
import re
import struct
from dataclasses import dataclass
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.guidance.rotations import dcm_to_quat, quat_to_dcm


class SensedObstacles(Protocol):
    """What a sensor reports (the simulator's :class:`sim_bridge.world.Detections` is one):
    measurement time, ids (-1: anonymous), centres (K, 3), semi-axes (K, 3), body -> ENU
    rotation matrices (K, 3, 3)."""

    t_s: float
    ids: Any
    position_m: Any
    semi_axes_m: Any
    rotation: Any

__all__ = [
    "DETECTION_HEADER_SIZE",
    "DETECTION_RECORD_SIZE",
    "DetectionBatch",
    "Health",
    "MAX_DETECTIONS",
    "Mode",
    "REASONS",
    "STATE_SIZE",
    "TAKEOFF_SIZE",
    "TakeoffPoint",
    "VEHICLE_ID_MAX",
    "VehicleState",
    "WireError",
    "alive_key",
    "alive_key_all",
    "decode_detections",
    "decode_state",
    "decode_takeoff",
    "detection_batch_size",
    "detections_key",
    "detections_key_all",
    "encode_detections",
    "encode_state",
    "encode_state_values",
    "encode_takeoff",
    "parse_alive_key",
    "parse_detections_key",
    "parse_state_key",
    "parse_takeoff_key",
    "state_key",
    "state_key_all",
    "takeoff_key",
    "takeoff_key_all",
    "validate_swarm",
]

#: Every ``WireError.reason``: ``short`` (fewer bytes than the layout needs), ``length`` (more
#: bytes, or a count that disagrees with the body), ``magic``, ``version``, ``non_finite`` (NaN
#: or inf in a float), ``bad_id`` (vehicle id > 65534, obstacle id < -1 or > int32),
#: ``range`` (a finite value out of its range: negative time, seq > u32, avoidance outside 0..1,
#: semi-axis <= 0, float32 overflow), ``bad_quat`` (norm not within 1 +- 0.01), ``bad_mode``,
#: ``bad_flags`` (unknown health bits), ``reserved`` (non-zero reserved field), ``count`` (K >
#: MAX_DETECTIONS), ``shape`` (construction with wrongly shaped arrays), ``type`` (payload not
#: bytes-like), ``bad_key`` (key expression not ours), ``bad_swarm`` (invalid swarm name).
REASONS = (
    "short",
    "length",
    "magic",
    "version",
    "non_finite",
    "bad_id",
    "range",
    "bad_quat",
    "bad_mode",
    "bad_flags",
    "reserved",
    "count",
    "shape",
    "type",
    "bad_key",
    "bad_swarm",
)


class WireError(ValueError):
    """A message or key that cannot be encoded/decoded; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = "") -> None:
        self.reason = reason
        self.detail = detail
        super().__init__(f"{reason}: {detail}" if detail else reason)


# --------------------------------------------------------------------------------- constants
VERSION = 1
STATE_MAGIC = 0x53  # 'S'
DETECTIONS_MAGIC = 0x44  # 'D'
TAKEOFF_MAGIC = 0x48  # 'H' (home)
VEHICLE_ID_MAX = 0xFFFE  # 0xFFFF is reserved ("no vehicle")
SEQ_MAX = 0xFFFFFFFF
OBSTACLE_ID_MAX = 0x7FFFFFFF
MAX_DETECTIONS = 1024  # 57 kB: a sensor batch larger than this is garbage
QUAT_NORM_TOL = 0.01

_STATE = struct.Struct("<BBHId3d3d4f3ffHB")
_STATE_F32 = struct.Struct("<4f3ff")  # attitude, force, avoidance
STATE_SIZE = _STATE.size  # 99
_DET_HEADER = struct.Struct("<BBHHHd")
DETECTION_HEADER_SIZE = _DET_HEADER.size  # 16
_DET_RECORD = np.dtype(
    [("position", "<f8", (3,)), ("id", "<i4"), ("semi_axes", "<f4", (3,)), ("quat", "<f4", (4,))]
)
DETECTION_RECORD_SIZE = _DET_RECORD.itemsize  # 56
_TAKEOFF = struct.Struct("<BBHId3d")
TAKEOFF_SIZE = _TAKEOFF.size  # 40
assert STATE_SIZE == 99 and DETECTION_HEADER_SIZE == 16 and DETECTION_RECORD_SIZE == 56
assert TAKEOFF_SIZE == 40


def detection_batch_size(k: int) -> int:
    """Encoded size in bytes of a :class:`DetectionBatch` with ``k`` detections."""
    return DETECTION_HEADER_SIZE + DETECTION_RECORD_SIZE * k


class Mode(enum.IntEnum):
    """Flight mode of a vehicle as its companion sees it (u8 on the wire)."""

    UNKNOWN = 0
    STANDBY = 1  # on the ground, disarmed or idle
    TAKEOFF = 2
    HOLD = 3  # loiter / position hold
    OFFBOARD = 4  # flying under flowswarm guidance
    LAND = 5
    FAILSAFE = 6  # the autopilot's failsafe is active


class Health(enum.IntFlag):
    """Health bits of a vehicle (u16 on the wire; bits 10..15 reserved, must be 0)."""

    NONE = 0
    LINK_OK = 1 << 0  # MAVLink link to the autopilot is up
    ARMED = 1 << 1
    IN_AIR = 1 << 2
    TRACKING = 1 << 3  # obstacle tracker has live tracks
    AVOIDING = 1 << 4  # obstacle avoidance is shaping the command
    IN_FORMATION = 1 << 5  # VRB formation control active
    POSITION_OK = 1 << 6  # the autopilot's position estimate is valid
    YIELDED = 1 << 7  # the pilot, the GCS or a failsafe has the vehicle: not a formation member
    FAILSAFE = 1 << 8  # the autopilot reports a failsafe (HEARTBEAT system_status critical)
    SENSOR_LOST = 1 << 9  # the obstacle sensor went quiet


_HEALTH_MASK = int(
    Health.LINK_OK
    | Health.ARMED
    | Health.IN_AIR
    | Health.TRACKING
    | Health.AVOIDING
    | Health.IN_FORMATION
    | Health.POSITION_OK
    | Health.YIELDED
    | Health.FAILSAFE
    | Health.SENSOR_LOST
)


# --------------------------------------------------------------------------------- helpers
def _floats(value: Any, n: int, name: str) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in value)
    except (TypeError, ValueError) as exc:
        raise WireError("shape", f"{name} must be {n} numbers") from exc
    if len(out) != n:
        raise WireError("shape", f"{name} must be {n} numbers, got {len(out)}")
    if not all(math.isfinite(x) for x in out):
        raise WireError("non_finite", name)
    return out


def _f32(values: tuple[float, ...], name: str) -> tuple[float, ...]:
    """Round to float32 (what the wire carries); overflow -> WireError('range')."""
    fmt = f"<{len(values)}f"
    try:
        return struct.unpack(fmt, struct.pack(fmt, *values))
    except OverflowError as exc:
        raise WireError("range", f"{name} overflows float32") from exc


def _vehicle_id(value: Any) -> int:
    vid = int(value)
    if not 0 <= vid <= VEHICLE_ID_MAX:
        raise WireError("bad_id", f"vehicle id {vid} not in 0..{VEHICLE_ID_MAX}")
    return vid


def _time(value: Any, name: str) -> float:
    t = float(value)
    if not math.isfinite(t):
        raise WireError("non_finite", name)
    if t < 0.0:
        raise WireError("range", f"{name} < 0")
    return t


def _buffer(data: Any) -> memoryview:
    try:
        view = memoryview(data)
    except TypeError as exc:
        raise WireError("type", f"payload is {type(data).__name__}, not bytes") from exc
    return view.cast("B") if view.format != "B" or view.ndim != 1 else view


def _check_head(view: memoryview, magic: int, min_size: int) -> None:
    if len(view) < 2:
        raise WireError("short", f"{len(view)} bytes")
    if view[0] != magic:
        raise WireError("magic", f"0x{view[0]:02x}")
    if view[1] != VERSION:
        raise WireError("version", f"{view[1]}")
    if len(view) < min_size:
        raise WireError("short", f"{len(view)} < {min_size} bytes")


# --------------------------------------------------------------------------------- state
@dataclass(frozen=True)
class VehicleState:
    """A peer's published state (construction validates; float32 fields are rounded).

    Attributes:
        vehicle_id: 0..65534.
        seq: the sender's sequence number, 0..2**32-1 (wraps).
        send_time_s: the sender's wall clock at publication (``time.time()``), s, >= 0.
        position_enu_m: position, ENU, m.
        velocity_enu_mps: velocity, ENU, m/s.
        attitude_wxyz: attitude quaternion (body FLU -> ENU), scalar first, unit norm (float32).
        mode: :class:`Mode`.
        health: :class:`Health` bits.
        force_enu_n: the sender's commanded acceleration (``f_cmd - f_g`` over its mass, within
            its acceleration and tilt limits) times its mass, ENU, N (float32): peers fly it
            forward with it between messages.
        avoidance: obstacle avoidance activity, 0 (none) .. 1 (full) (float32).
    """

    vehicle_id: int
    seq: int
    send_time_s: float
    position_enu_m: tuple[float, float, float]
    velocity_enu_mps: tuple[float, float, float]
    attitude_wxyz: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0)
    mode: Mode = Mode.UNKNOWN
    health: Health = Health.NONE
    force_enu_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    avoidance: float = 0.0

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "vehicle_id", _vehicle_id(self.vehicle_id))
        seq = int(self.seq)
        if not 0 <= seq <= SEQ_MAX:
            raise WireError("range", f"seq {seq}")
        s(self, "seq", seq)
        s(self, "send_time_s", _time(self.send_time_s, "send_time_s"))
        s(self, "position_enu_m", _floats(self.position_enu_m, 3, "position_enu_m"))
        s(self, "velocity_enu_mps", _floats(self.velocity_enu_mps, 3, "velocity_enu_mps"))
        q = _f32(_floats(self.attitude_wxyz, 4, "attitude_wxyz"), "attitude_wxyz")
        if abs(math.sqrt(sum(x * x for x in q)) - 1.0) > QUAT_NORM_TOL:
            raise WireError("bad_quat", "attitude_wxyz not unit norm")
        s(self, "attitude_wxyz", q)
        f = _f32(_floats(self.force_enu_n, 3, "force_enu_n"), "force_enu_n")
        s(self, "force_enu_n", f)
        (a,) = _f32(_floats((self.avoidance,), 1, "avoidance"), "avoidance")
        if not 0.0 <= a <= 1.0:
            raise WireError("range", f"avoidance {a} not in 0..1")
        s(self, "avoidance", a)
        try:
            s(self, "mode", Mode(int(self.mode)))
        except ValueError as exc:
            raise WireError("bad_mode", f"{self.mode}") from exc
        h = int(self.health)
        if h & ~_HEALTH_MASK or h < 0:
            raise WireError("bad_flags", f"0x{h:04x}")
        s(self, "health", Health(h))

    @property
    def position(self) -> NDArray[np.float64]:
        """Position, ENU, m, as a (3,) array."""
        return np.array(self.position_enu_m)

    @property
    def velocity(self) -> NDArray[np.float64]:
        """Velocity, ENU, m/s, as a (3,) array."""
        return np.array(self.velocity_enu_mps)

    @property
    def force(self) -> NDArray[np.float64]:
        """Commanded acceleration times mass (see ``force_enu_n``), ENU, N, as a (3,) array."""
        return np.array(self.force_enu_n)


def encode_state(state: VehicleState) -> bytes:
    """The :data:`STATE_SIZE` (99) bytes of ``state`` (already validated at construction)."""
    return _STATE.pack(
        STATE_MAGIC,
        VERSION,
        state.vehicle_id,
        state.seq,
        state.send_time_s,
        *state.position_enu_m,
        *state.velocity_enu_mps,
        *state.attitude_wxyz,
        *state.force_enu_n,
        state.avoidance,
        int(state.health),
        int(state.mode),
    )


_MODES = {int(m): m for m in Mode}
_HEALTHS: dict[int, Health] = {}  # every valid bit pattern, made once (IntFlag() is slow)


def _state_fields_ok(f: tuple) -> bool:
    """Whether the :data:`_STATE` fields ``f`` (float32 fields already float32) pass every
    check of :class:`VehicleState`'s constructor: the fast paths of :func:`decode_state` and
    :func:`encode_state_values` (which send anything else through the constructor)."""
    q = f[11:15]
    h = f[19]
    return (
        0 <= f[2] <= VEHICLE_ID_MAX
        and 0 <= f[3] <= SEQ_MAX
        and all(map(math.isfinite, f[4:19]))
        and f[4] >= 0.0
        and abs(math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]) - 1.0)
        <= QUAT_NORM_TOL
        and 0.0 <= f[18] <= 1.0
        and f[20] in _MODES
        and 0 <= h
        and not h & ~_HEALTH_MASK
    )


def encode_state_values(
    vehicle_id: int,
    seq: int,
    send_time_s: float,
    position_enu_m: Any,
    velocity_enu_mps: Any,
    attitude_wxyz: Any,
    mode: int,
    health: int,
    force_enu_n: Any,
    avoidance: float,
) -> bytes:
    """``encode_state(VehicleState(...))`` without building the state: the publisher's path at
    the tick rate. Values that fail any of the constructor's checks go through the
    constructor, which raises the :class:`WireError` naming the defect."""
    try:
        vectors = (
            tuple(map(float, position_enu_m)),
            tuple(map(float, velocity_enu_mps)),
            tuple(map(float, attitude_wxyz)),
            tuple(map(float, force_enu_n)),
        )
        if tuple(map(len, vectors)) == (3, 3, 4, 3):
            # float32 fields rounded as the wire carries them (out of range: OverflowError)
            f32 = _STATE_F32.unpack(_STATE_F32.pack(*vectors[2], *vectors[3], float(avoidance)))
            f = (STATE_MAGIC, VERSION, int(vehicle_id), int(seq), float(send_time_s))
            f += vectors[0] + vectors[1] + f32 + (int(health), int(mode))
            if _state_fields_ok(f):
                return _STATE.pack(*f)
    except (TypeError, ValueError, OverflowError, struct.error):
        pass
    return encode_state(
        VehicleState(
            vehicle_id=vehicle_id,
            seq=seq,
            send_time_s=send_time_s,
            position_enu_m=position_enu_m,
            velocity_enu_mps=velocity_enu_mps,
            attitude_wxyz=attitude_wxyz,
            mode=mode,
            health=health,
            force_enu_n=force_enu_n,
            avoidance=avoidance,
        )
    )


def decode_state(data: bytes | bytearray | memoryview) -> VehicleState:
    """Parse and validate a :class:`VehicleState`; any defect raises :class:`WireError`.

    A peer's state arrives at the tick rate from every peer, so a valid message takes a fast
    path (:func:`_state_fields_ok` on the unpacked tuple; the float32 fields are float32
    already). A message failing any check goes through the constructor, which names the
    defect."""
    view = _buffer(data)
    _check_head(view, STATE_MAGIC, STATE_SIZE)
    if len(view) > STATE_SIZE:
        raise WireError("length", f"{len(view)} > {STATE_SIZE} bytes")
    f = _STATE.unpack(view)
    if _state_fields_ok(f):
        h = f[19]
        health = _HEALTHS.get(h)
        if health is None:
            health = _HEALTHS[h] = Health(h)
        state = object.__new__(VehicleState)
        state.__dict__.update(
            vehicle_id=f[2],
            seq=f[3],
            send_time_s=f[4],
            position_enu_m=f[5:8],
            velocity_enu_mps=f[8:11],
            attitude_wxyz=f[11:15],
            mode=_MODES[f[20]],
            health=health,
            force_enu_n=f[15:18],
            avoidance=f[18],
        )
        return state
    return _state_from_fields(f)


def _state_from_fields(f: tuple) -> VehicleState:
    """The :data:`_STATE` fields through :class:`VehicleState`'s constructor (which names any
    defect): :func:`decode_state`'s slow path, and the reference its fast path is tested
    against."""
    try:
        return VehicleState(
            vehicle_id=f[2],
            seq=f[3],
            send_time_s=f[4],
            position_enu_m=f[5:8],
            velocity_enu_mps=f[8:11],
            attitude_wxyz=f[11:15],
            force_enu_n=f[15:18],
            avoidance=f[18],
            health=f[19],
            mode=f[20],
        )
    except WireError:
        raise
    except (ValueError, TypeError, OverflowError) as exc:  # defensive: never escape untyped
        raise WireError("range", str(exc)) from exc


# --------------------------------------------------------------------------------- detections
def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class DetectionBatch:
    """Obstacle detections of one vehicle's sensor at one instant (K detections).

    Arrays are read-only copies; semi-axes and quaternions hold float32-rounded values.

    Attributes:
        vehicle_id: the sensing vehicle, 0..65534.
        t_s: time stamp of the detections, s, >= 0: the swarm time (the autopilots' Unix
            time) of the measurement, which a companion checks against its own swarm clock
            (:meth:`companion.bus.SwarmBus.subscribe_detections`, ``check_time``).
        ids: (K,) int64 obstacle ids, -1 where the sensor cannot tell.
        position_enu_m: (K, 3) measured centres, ENU, m.
        semi_axes_m: (K, 3) ellipsoid semi-axes, m, > 0.
        quat_wxyz: (K, 4) ellipsoid orientation (body -> ENU), scalar first, unit norm.
    """

    vehicle_id: int
    t_s: float
    ids: NDArray[np.int64]
    position_enu_m: NDArray[np.float64]
    semi_axes_m: NDArray[np.float64]
    quat_wxyz: NDArray[np.float64]

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "vehicle_id", _vehicle_id(self.vehicle_id))
        s(self, "t_s", _time(self.t_s, "t_s"))
        ids = np.array(self.ids, dtype=np.int64, copy=True)
        if ids.ndim != 1:
            raise WireError("shape", "ids must be (K,)")
        k = ids.size
        if k > MAX_DETECTIONS:
            raise WireError("count", f"{k} > {MAX_DETECTIONS}")
        with np.errstate(all="ignore"):  # a signalling NaN from the wire warns on the cast
            pos = np.array(self.position_enu_m, dtype=np.float64, copy=True)
            axes = np.array(self.semi_axes_m, dtype=np.float64, copy=True)
            quat = np.array(self.quat_wxyz, dtype=np.float64, copy=True)
        for name, a, n in (("position_enu_m", pos, 3), ("semi_axes_m", axes, 3), ("quat", quat, 4)):
            if a.shape != (k, n):
                raise WireError("shape", f"{name} must be ({k}, {n}), got {a.shape}")
        _check_records(ids, pos, axes, quat)
        with np.errstate(all="ignore"):
            axes32, quat32 = axes.astype(np.float32), quat.astype(np.float32)
        if not (np.all(np.isfinite(axes32)) and np.all(np.isfinite(quat32))):
            raise WireError("range", "semi_axes_m or quat overflow float32")
        s(self, "ids", _readonly(ids))
        s(self, "position_enu_m", _readonly(pos))
        s(self, "semi_axes_m", _readonly(axes32.astype(np.float64)))
        s(self, "quat_wxyz", _readonly(quat32.astype(np.float64)))

    def __len__(self) -> int:
        return int(self.ids.size)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, DetectionBatch):
            return NotImplemented
        return (
            self.vehicle_id == other.vehicle_id
            and self.t_s == other.t_s
            and np.array_equal(self.ids, other.ids)
            and np.array_equal(self.position_enu_m, other.position_enu_m)
            and np.array_equal(self.semi_axes_m, other.semi_axes_m)
            and np.array_equal(self.quat_wxyz, other.quat_wxyz)
        )

    __hash__ = None  # type: ignore[assignment]

    def rotations(self) -> NDArray[np.float64]:
        """(K, 3, 3) body -> ENU rotation matrices of the ellipsoids (from ``quat_wxyz``)."""
        if len(self) == 0:
            return np.zeros((0, 3, 3))
        return quat_to_dcm(self.quat_wxyz)

    @classmethod
    def from_detections(cls, vehicle_id: int, detections: SensedObstacles) -> DetectionBatch:
        """From a sensor's detections (the simulator's :class:`sim_bridge.world.Detections`, or
        any object with the same fields; rotation matrices -> quaternions)."""
        rot = np.asarray(detections.rotation, dtype=float).reshape(-1, 3, 3)
        quat = dcm_to_quat(rot) if rot.shape[0] else np.zeros((0, 4))
        return cls(
            vehicle_id=vehicle_id,
            t_s=detections.t_s,
            ids=np.asarray(detections.ids).reshape(-1),
            position_enu_m=np.asarray(detections.position_m, dtype=float).reshape(-1, 3),
            semi_axes_m=np.asarray(detections.semi_axes_m, dtype=float).reshape(-1, 3),
            quat_wxyz=quat,
        )


def _check_records(ids: ArrayLike, pos: np.ndarray, axes: np.ndarray, quat: np.ndarray) -> None:
    ids = np.asarray(ids)
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(axes)) and np.all(np.isfinite(quat))):
        raise WireError("non_finite", "detection record")
    if ids.size and (ids.min() < -1 or ids.max() > OBSTACLE_ID_MAX):
        raise WireError("bad_id", "obstacle id < -1 or > int32")
    if np.any(axes <= 0.0):
        raise WireError("range", "semi_axes_m <= 0")
    if quat.size and np.any(np.abs(np.linalg.norm(quat, axis=1) - 1.0) > QUAT_NORM_TOL):
        raise WireError("bad_quat", "detection quaternion not unit norm")


def encode_detections(batch: DetectionBatch) -> bytes:
    """The ``16 + 56 K`` bytes of ``batch`` (already validated at construction)."""
    k = len(batch)
    rec = np.empty(k, dtype=_DET_RECORD)
    rec["position"] = batch.position_enu_m
    rec["id"] = batch.ids
    rec["semi_axes"] = batch.semi_axes_m
    rec["quat"] = batch.quat_wxyz
    return _DET_HEADER.pack(DETECTIONS_MAGIC, VERSION, batch.vehicle_id, k, 0, batch.t_s) + (
        rec.tobytes()
    )


_EMPTY_RECORDS = {
    "ids": _readonly(np.zeros(0, dtype=np.int64)),
    "position_enu_m": _readonly(np.zeros((0, 3))),
    "semi_axes_m": _readonly(np.zeros((0, 3))),
    "quat_wxyz": _readonly(np.zeros((0, 4))),
}


def decode_detections(data: bytes | bytearray | memoryview) -> DetectionBatch:
    """Parse and validate a :class:`DetectionBatch`; any defect raises :class:`WireError`."""
    view = _buffer(data)
    _check_head(view, DETECTIONS_MAGIC, DETECTION_HEADER_SIZE)
    _, _, vid, k, reserved, t_s = _DET_HEADER.unpack_from(view)
    if reserved != 0:
        raise WireError("reserved", f"0x{reserved:04x}")
    if k > MAX_DETECTIONS:
        raise WireError("count", f"{k} > {MAX_DETECTIONS}")
    expected = detection_batch_size(k)
    if len(view) < expected:
        raise WireError("short", f"{len(view)} < {expected} bytes for K={k}")
    if len(view) > expected:
        raise WireError("length", f"{len(view)} > {expected} bytes for K={k}")
    if k == 0 and vid <= VEHICLE_ID_MAX and math.isfinite(t_s) and t_s >= 0.0:
        # an empty batch, a sensor's heartbeat (every sensor, every period): no records to check
        batch = object.__new__(DetectionBatch)
        batch.__dict__.update(vehicle_id=vid, t_s=t_s, **_EMPTY_RECORDS)
        return batch
    rec = np.frombuffer(view, dtype=_DET_RECORD, count=k, offset=DETECTION_HEADER_SIZE)
    # Fast path (every vehicle's sensor batch reaches every companion): the constructor's
    # checks on the records at once; a batch failing any goes through the constructor, which
    # names the defect. Semi-axes and quaternions are float32 on the wire already.
    with np.errstate(all="ignore"):
        pos = rec["position"].astype(np.float64)
        axes = rec["semi_axes"].astype(np.float64)
        quat = rec["quat"].astype(np.float64)
        ids = rec["id"].astype(np.int64)
        valid = (
            vid <= VEHICLE_ID_MAX
            and math.isfinite(t_s)
            and t_s >= 0.0
            and bool(np.isfinite(pos).all())
            and bool((axes > 0.0).all())  # NaN compares False
            and bool(np.isfinite(axes).all())
            and bool(
                (np.abs(np.sqrt(np.einsum("ij,ij->i", quat, quat)) - 1.0) <= QUAT_NORM_TOL).all()
            )
            and bool((ids >= -1).all())
        )
    if valid:
        batch = object.__new__(DetectionBatch)
        batch.__dict__.update(
            vehicle_id=vid,
            t_s=t_s,
            ids=_readonly(ids),
            position_enu_m=_readonly(pos),
            semi_axes_m=_readonly(axes),
            quat_wxyz=_readonly(quat),
        )
        return batch
    return _batch_from_records(vid, t_s, rec)


def _batch_from_records(vid: int, t_s: float, rec: np.ndarray) -> DetectionBatch:
    """The records through :class:`DetectionBatch`'s constructor (which names any defect):
    :func:`decode_detections`' slow path, and the reference its fast path is tested against."""
    try:
        return DetectionBatch(
            vehicle_id=vid,
            t_s=t_s,
            ids=rec["id"],
            position_enu_m=rec["position"],
            semi_axes_m=rec["semi_axes"],
            quat_wxyz=rec["quat"],
        )
    except WireError:
        raise
    except (ValueError, TypeError, OverflowError) as exc:  # defensive: never escape untyped
        raise WireError("range", str(exc)) from exc


# --------------------------------------------------------------------------------- take-off
@dataclass(frozen=True)
class TakeoffPoint:
    """Where a vehicle stood before it took off (construction validates).

    Attributes:
        vehicle_id: 0..65534.
        t_s: when the vehicle latched it, swarm time, s, >= 0.
        position_enu_m: its position then, ENU (the swarm frame), m.
    """

    vehicle_id: int
    t_s: float
    position_enu_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        s = object.__setattr__
        s(self, "vehicle_id", _vehicle_id(self.vehicle_id))
        s(self, "t_s", _time(self.t_s, "t_s"))
        s(self, "position_enu_m", _floats(self.position_enu_m, 3, "position_enu_m"))


def encode_takeoff(point: TakeoffPoint) -> bytes:
    """The :data:`TAKEOFF_SIZE` bytes of a :class:`TakeoffPoint`."""
    return _TAKEOFF.pack(
        TAKEOFF_MAGIC, VERSION, point.vehicle_id, 0, point.t_s, *point.position_enu_m
    )


def decode_takeoff(data: bytes | bytearray | memoryview) -> TakeoffPoint:
    """Parse and validate a :class:`TakeoffPoint`; any defect raises :class:`WireError`."""
    view = _buffer(data)
    _check_head(view, TAKEOFF_MAGIC, TAKEOFF_SIZE)
    if len(view) > TAKEOFF_SIZE:
        raise WireError("length", f"{len(view)} > {TAKEOFF_SIZE} bytes")
    f = _TAKEOFF.unpack(view)
    if f[3] != 0:
        raise WireError("reserved", f"{f[3]}")
    return TakeoffPoint(vehicle_id=f[2], t_s=f[4], position_enu_m=f[5:8])


# --------------------------------------------------------------------------------- keys
_SWARM_RE = re.compile(r"[A-Za-z0-9_-]{1,64}")
_ID_RE = re.compile(r"0|[1-9][0-9]{0,4}")
_PREFIX = "flowswarm"


@functools.lru_cache(maxsize=64)
def _swarm_ok(swarm: str) -> bool:
    return _SWARM_RE.fullmatch(swarm) is not None


def validate_swarm(swarm: str) -> str:
    """``swarm`` if it is a valid swarm name (``[A-Za-z0-9_-]{1,64}``), else WireError."""
    if not isinstance(swarm, str) or not _swarm_ok(swarm):
        raise WireError("bad_swarm", f"{swarm!r}: expected [A-Za-z0-9_-]{{1,64}}")
    return swarm


def _vehicle_key(swarm: str, vehicle_id: int | str, leaf: str) -> str:
    vid = vehicle_id if vehicle_id == "*" else str(_vehicle_id(vehicle_id))
    return f"{_PREFIX}/{validate_swarm(swarm)}/vehicle/{vid}/{leaf}"


def state_key(swarm: str, vehicle_id: int) -> str:
    """``flowswarm/<swarm>/vehicle/<id>/state``."""
    return _vehicle_key(swarm, vehicle_id, "state")


def detections_key(swarm: str, vehicle_id: int) -> str:
    """``flowswarm/<swarm>/vehicle/<id>/detections``."""
    return _vehicle_key(swarm, vehicle_id, "detections")


def perception_key(swarm: str, source_id: int | str) -> str:
    """``flowswarm/<swarm>/perception/<id>/detections``: the detections of a source that is not
    a vehicle of the swarm (a ground radar, a test obstacle); ``source_id`` 0..65534 is the
    batch's ``vehicle_id`` field. ``"*"``: every source."""
    sid = source_id if source_id == "*" else str(_vehicle_id(source_id))
    return f"{_PREFIX}/{validate_swarm(swarm)}/perception/{sid}/detections"


def takeoff_key(swarm: str, vehicle_id: int) -> str:
    """``flowswarm/<swarm>/vehicle/<id>/takeoff``."""
    return _vehicle_key(swarm, vehicle_id, "takeoff")


def takeoff_key_all(swarm: str) -> str:
    """``flowswarm/<swarm>/vehicle/*/takeoff``."""
    return _vehicle_key(swarm, "*", "takeoff")


def alive_key(swarm: str, vehicle_id: int) -> str:
    """``flowswarm/<swarm>/alive/<id>`` (liveliness token)."""
    return f"{_PREFIX}/{validate_swarm(swarm)}/alive/{_vehicle_id(vehicle_id)}"


def state_key_all(swarm: str) -> str:
    """``flowswarm/<swarm>/vehicle/*/state`` (subscription to every vehicle's state)."""
    return _vehicle_key(swarm, "*", "state")


def detections_key_all(swarm: str) -> str:
    """``flowswarm/<swarm>/vehicle/*/detections``."""
    return _vehicle_key(swarm, "*", "detections")


def alive_key_all(swarm: str) -> str:
    """``flowswarm/<swarm>/alive/*``."""
    return f"{_PREFIX}/{validate_swarm(swarm)}/alive/*"


def _parse_id(text: str, key: str) -> int:
    if not _ID_RE.fullmatch(text) or int(text) > VEHICLE_ID_MAX:
        raise WireError("bad_key", key)
    return int(text)


def _parse(key: Any, swarm: str, middle: str, leaf: str | None) -> int:
    validate_swarm(swarm)
    parts = str(key).split("/")
    want = 5 if leaf is not None else 4
    if (
        len(parts) != want
        or parts[0] != _PREFIX
        or parts[1] != swarm
        or parts[2] != middle
        or (leaf is not None and parts[4] != leaf)
    ):
        raise WireError("bad_key", str(key))
    return _parse_id(parts[3], str(key))


def parse_state_key(key: Any, swarm: str) -> int:
    """The vehicle id of a state key of ``swarm``; anything else raises WireError('bad_key')."""
    return _parse(key, swarm, "vehicle", "state")


def parse_detections_key(key: Any, swarm: str) -> int:
    """The vehicle id of a detections key of ``swarm`` (else WireError('bad_key'))."""
    return _parse(key, swarm, "vehicle", "detections")


def parse_perception_key(key: Any, swarm: str) -> int:
    """The source id of a perception key of ``swarm`` (else WireError('bad_key'))."""
    return _parse(key, swarm, "perception", "detections")


def parse_takeoff_key(key: Any, swarm: str) -> int:
    """The vehicle id of a take-off point key of ``swarm`` (else WireError('bad_key'))."""
    return _parse(key, swarm, "vehicle", "takeoff")


def parse_alive_key(key: Any, swarm: str) -> int:
    """The vehicle id of a liveliness key of ``swarm`` (else WireError('bad_key'))."""
    return _parse(key, swarm, "alive", None)

"""Wire encodings: sizes, exact round trips, every rejection reason, fuzzing (random bytes and
mutated messages raise nothing but WireError), key expressions, and the simulator/tracker
conversions of detection batches.
"""

from __future__ import annotations

import math
import struct
import warnings

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion import wire
from companion.guidance.rotations import euler_to_dcm
from companion.guidance.tracking import ObstacleTracker
from companion.wire import (
    DetectionBatch,
    Health,
    Mode,
    VehicleState,
    WireError,
    decode_detections,
    decode_state,
    encode_detections,
    encode_state,
)

# ----------------------------------------------------------------------------- strategies
finite64 = st.floats(allow_nan=False, allow_infinity=False)
finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)
times = st.floats(min_value=0.0, max_value=1e10, allow_nan=False)
vids = st.integers(0, wire.VEHICLE_ID_MAX)


@st.composite
def unit_quats(draw):
    q = np.array(draw(st.tuples(*[st.floats(-1.0, 1.0)] * 4)))
    n = np.linalg.norm(q)
    if n < 0.1:
        q, n = np.array([1.0, 0.0, 0.0, 0.0]), 1.0
    return tuple(q / n)


@st.composite
def states(draw):
    return VehicleState(
        vehicle_id=draw(vids),
        seq=draw(st.integers(0, wire.SEQ_MAX)),
        send_time_s=draw(times),
        position_enu_m=draw(st.tuples(finite64, finite64, finite64)),
        velocity_enu_mps=draw(st.tuples(finite64, finite64, finite64)),
        attitude_wxyz=draw(unit_quats()),
        mode=draw(st.sampled_from(list(Mode))),
        health=Health(draw(st.integers(0, 127))),
        force_enu_n=draw(st.tuples(finite32, finite32, finite32)),
        avoidance=draw(st.floats(0.0, 1.0)),
    )


@st.composite
def batches(draw, max_k=12):
    k = draw(st.integers(0, max_k))
    return DetectionBatch(
        vehicle_id=draw(vids),
        t_s=draw(times),
        ids=draw(st.lists(st.integers(-1, wire.OBSTACLE_ID_MAX), min_size=k, max_size=k)),
        position_enu_m=np.array(
            draw(st.lists(st.tuples(finite64, finite64, finite64), min_size=k, max_size=k))
        ).reshape(k, 3),
        semi_axes_m=np.array(
            draw(st.lists(st.tuples(*[st.floats(1e-3, 1e3)] * 3), min_size=k, max_size=k))
        ).reshape(k, 3),
        quat_wxyz=np.array(draw(st.lists(unit_quats(), min_size=k, max_size=k))).reshape(k, 4),
    )


def a_state(**kw) -> VehicleState:
    base = dict(
        vehicle_id=7,
        seq=42,
        send_time_s=1.7e9,
        position_enu_m=(1.0, 2.0, 3.0),
        velocity_enu_mps=(0.5, -0.5, 0.1),
        attitude_wxyz=(1.0, 0.0, 0.0, 0.0),
        mode=Mode.OFFBOARD,
        health=Health.LINK_OK | Health.ARMED | Health.IN_AIR,
        force_enu_n=(0.1, -0.2, 14.7),
        avoidance=0.25,
    )
    base.update(kw)
    return VehicleState(**base)


def a_batch(k: int = 3) -> DetectionBatch:
    rng = np.random.default_rng(k)
    return DetectionBatch(
        vehicle_id=2,
        t_s=12.5,
        ids=np.arange(k) - 1,
        position_enu_m=rng.normal(0.0, 10.0, (k, 3)),
        semi_axes_m=rng.uniform(0.5, 2.0, (k, 3)),
        quat_wxyz=np.tile([1.0, 0.0, 0.0, 0.0], (k, 1)),
    )


def reason(fn, *args, **kwargs) -> str:
    with pytest.raises(WireError) as info:
        fn(*args, **kwargs)
    return info.value.reason


def patched(data: bytes, offset: int, fmt: str, value) -> bytes:
    b = bytearray(data)
    struct.pack_into("<" + fmt, b, offset, value)
    return bytes(b)


# ----------------------------------------------------------------------------- sizes
def test_message_sizes_are_stated_and_compact():
    assert wire.STATE_SIZE == 99 == len(encode_state(a_state()))
    assert wire.DETECTION_HEADER_SIZE == 16 and wire.DETECTION_RECORD_SIZE == 56
    for k in (0, 1, 10):
        assert len(encode_detections(a_batch(k))) == 16 + 56 * k == wire.detection_batch_size(k)


def test_layout_is_little_endian_at_the_documented_offsets():
    data = encode_state(a_state())
    assert data[0] == 0x53 and data[1] == 1
    assert struct.unpack_from("<H", data, 2)[0] == 7
    assert struct.unpack_from("<I", data, 4)[0] == 42
    assert struct.unpack_from("<d", data, 8)[0] == 1.7e9
    assert struct.unpack_from("<3d", data, 16) == (1.0, 2.0, 3.0)
    assert struct.unpack_from("<3d", data, 40) == (0.5, -0.5, 0.1)
    assert struct.unpack_from("<4f", data, 64) == (1.0, 0.0, 0.0, 0.0)
    assert struct.unpack_from("<f", data, 92)[0] == 0.25
    assert struct.unpack_from("<H", data, 96)[0] == 0b111
    assert data[98] == Mode.OFFBOARD
    det = encode_detections(a_batch(2))
    assert det[0] == 0x44 and det[1] == 1
    assert struct.unpack_from("<HHHd", det, 2) == (2, 2, 0, 12.5)
    assert struct.unpack_from("<i", det, 16 + 24)[0] == -1
    assert struct.unpack_from("<i", det, 16 + 56 + 24)[0] == 0


# ----------------------------------------------------------------------------- round trips
@given(states())
def test_state_round_trip_is_exact(state):
    data = encode_state(state)
    assert len(data) == wire.STATE_SIZE
    back = decode_state(data)
    assert back == state
    assert encode_state(back) == data


@given(batches())
def test_detections_round_trip_is_exact(batch):
    data = encode_detections(batch)
    back = decode_detections(data)
    assert back == batch and len(back) == len(batch)
    assert encode_detections(back) == data


def test_state_decodes_from_any_buffer_and_rounds_float32_fields_once():
    s = a_state(force_enu_n=(0.1, 0.2, 0.3))
    assert s.force_enu_n[0] == np.float32(0.1)  # rounded at construction
    data = encode_state(s)
    for buf in (data, bytearray(data), memoryview(data)):
        assert decode_state(buf) == s
    np.testing.assert_array_equal(s.position, [1.0, 2.0, 3.0])
    assert isinstance(decode_state(data).mode, Mode) and isinstance(s.health, Health)


def _decode_by_constructor(data: bytes) -> VehicleState:
    """The reference decoder: every field through VehicleState's validating constructor."""
    return wire._state_from_fields(struct.unpack("<BBHId3d3d4f3ffHB", data))


def _outcome(fn, data):
    try:
        return fn(data)
    except WireError as exc:
        return exc.reason


@settings(max_examples=300)
@given(
    states(),
    st.lists(
        st.tuples(
            st.sampled_from([2, 8, 16, 40, 64, 68, 80, 92, 96, 98]),
            st.sampled_from([0.0, -1.0, 1.5, 0.999, 1.011, 0.989, math.nan, math.inf, 7.0]),
        ),
        max_size=3,
    ),
)
def test_state_fast_decode_agrees_with_the_constructor(state, edits):
    """decode_state's fast path (a valid message skips the per-field constructor) accepts and
    rejects exactly what the constructor does, with the same reason and the same fields."""
    data = bytearray(encode_state(state))
    for off, value in edits:
        if off == 2:
            struct.pack_into(
                "<H", data, off, int(value * 1000) & 0xFFFF if math.isfinite(value) else 0xFFFF
            )
        elif off in (96,):
            struct.pack_into(
                "<H", data, off, int(abs(value) * 37) & 0xFFFF if math.isfinite(value) else 0x80
            )
        elif off == 98:
            struct.pack_into("<B", data, off, int(abs(value)) & 0xFF if math.isfinite(value) else 9)
        elif off in (8, 16, 40):
            struct.pack_into("<d", data, off, value)
        else:
            struct.pack_into("<f", data, off, value)
    data = bytes(data)
    fast, slow = _outcome(decode_state, data), _outcome(_decode_by_constructor, data)
    assert fast == slow
    if isinstance(fast, VehicleState):
        assert type(fast.mode) is Mode and type(fast.health) is Health
        assert all(type(x) is float for x in (*fast.position_enu_m, *fast.attitude_wxyz))


def _decode_detections_by_constructor(data: bytes) -> DetectionBatch:
    _, _, vid, k, _, t_s = struct.unpack_from("<BBHHHd", data)
    return wire._batch_from_records(
        vid, t_s, np.frombuffer(data, dtype=wire._DET_RECORD, count=k, offset=16)
    )


@settings(max_examples=300)
@given(
    batches(max_k=4),
    st.lists(
        st.tuples(
            st.integers(0, 3),
            st.sampled_from([0, 8, 16, 24, 28, 32, 36, 40, 44, 48, 52]),
            st.sampled_from([0.0, -1.0, -2.0, 1.005, 1.02, 0.97, math.nan, -math.inf, 5.0]),
        ),
        max_size=3,
    ),
    st.sampled_from([None, -1.0, math.nan, 3.0]),
)
def test_detections_fast_decode_agrees_with_the_constructor(batch, edits, t_s):
    data = bytearray(encode_detections(batch))
    if t_s is not None:
        struct.pack_into("<d", data, 8, t_s)
    for row, off, value in edits if len(batch) else ():
        at = 16 + 56 * (row % len(batch)) + off
        if off == 24:  # the obstacle id: -1 (unknown) .. int32; -2, -3, -7 are bad
            struct.pack_into("<i", data, at, int(value) - 1 if math.isfinite(value) else -7)
        elif off < 24:
            struct.pack_into("<d", data, at, value)
        else:
            struct.pack_into("<f", data, at, value)
    data = bytes(data)
    fast = _outcome(decode_detections, data)
    slow = _outcome(_decode_detections_by_constructor, data)
    assert fast == slow
    if isinstance(fast, DetectionBatch):
        for a in (fast.ids, fast.position_enu_m, fast.semi_axes_m, fast.quat_wxyz):
            assert not a.flags.writeable
        assert fast.ids.dtype == np.int64 and fast.quat_wxyz.dtype == np.float64


def _encode_outcome(fn, kw):
    try:
        return fn(**kw)
    except WireError as exc:
        return exc.reason
    except (TypeError, ValueError, OverflowError) as exc:  # the constructor's own, e.g. int(nan)
        return type(exc).__name__


STATE_FIELDS = [
    "vehicle_id",
    "seq",
    "send_time_s",
    "position_enu_m",
    "velocity_enu_mps",
    "attitude_wxyz",
    "force_enu_n",
    "avoidance",
    "mode",
    "health",
]
ODD_VALUES = [
    -1,
    0,
    7,
    2**32,
    0xFFFF,
    1.5,
    -0.5,
    1.0 + 2e-8,
    math.nan,
    math.inf,
    4e38,
    (1.0, 2.0),
    (0.0, 0.0, 0.0, 0.0),
    (0.5, 0.5, 0.5, 0.5),
    (1.0, 0.0, 0.0, 0.0),
    (1.0, 2.0, 3.0),
    np.array([1.0, math.nan, 0.0]),
    1 << 10,
    9,
    "x",
]


def _encode_both(kw):
    fast = _encode_outcome(wire.encode_state_values, kw)
    slow = _encode_outcome(lambda **k: encode_state(VehicleState(**k)), kw)
    return fast, slow


def test_encode_state_values_agrees_with_the_constructor_field_by_field():
    """The publisher's fast encoder gives the constructor's bytes, or its error reason, for
    every field set to every odd value in turn."""
    base = a_state()
    for name in STATE_FIELDS:
        for value in ODD_VALUES:
            kw = {f: getattr(base, f) for f in STATE_FIELDS} | {name: value}
            fast, slow = _encode_both(kw)
            assert fast == slow, (name, value, fast, slow)


@settings(max_examples=300)
@given(
    states(),
    st.lists(st.tuples(st.sampled_from(STATE_FIELDS), st.sampled_from(ODD_VALUES)), max_size=3),
)
def test_encode_state_values_agrees_with_the_constructor(state, edits):
    """The same on random states with up to three odd fields at once."""
    kw = {f: getattr(state, f) for f in STATE_FIELDS}
    for name, value in edits:
        kw[name] = value
    fast, slow = _encode_both(kw)
    assert fast == slow


# ----------------------------------------------------------------------------- rejections
STATE_F64_OFFSETS = [8] + [16 + 8 * i for i in range(6)]
STATE_F32_OFFSETS = [64 + 4 * i for i in range(8)]  # quat (4), force (3), avoidance


def test_state_rejects_truncated_and_extended():
    data = encode_state(a_state())
    for n in range(len(data)):
        assert reason(decode_state, data[:n]) == "short", n
    assert reason(decode_state, data + b"\x00") == "length"
    assert reason(decode_state, data * 2) == "length"


def test_state_rejects_magic_version_and_type():
    data = encode_state(a_state())
    assert reason(decode_state, b"\x00" + data[1:]) == "magic"
    assert reason(decode_state, encode_detections(a_batch(1))) == "magic"
    assert reason(decode_state, data[:1] + b"\x02" + data[2:]) == "version"
    assert reason(decode_state, data[:1] + b"\x00" + data[2:]) == "version"
    assert reason(decode_state, "not bytes") == "type"


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_state_rejects_non_finite_anywhere(bad):
    data = encode_state(a_state())
    for off in STATE_F64_OFFSETS:
        assert reason(decode_state, patched(data, off, "d", bad)) == "non_finite", off
    for off in STATE_F32_OFFSETS:
        assert reason(decode_state, patched(data, off, "f", bad)) == "non_finite", off


def test_state_rejects_out_of_range_fields():
    data = encode_state(a_state())
    assert reason(decode_state, patched(data, 2, "H", 0xFFFF)) == "bad_id"
    assert reason(decode_state, patched(data, 8, "d", -1.0)) == "range"  # send time
    assert reason(decode_state, patched(data, 92, "f", 1.5)) == "range"  # avoidance
    assert reason(decode_state, patched(data, 92, "f", -0.1)) == "range"
    assert reason(decode_state, patched(data, 64, "f", 0.0)) == "bad_quat"  # zero quaternion
    assert reason(decode_state, patched(data, 64, "f", 2.0)) == "bad_quat"
    assert reason(decode_state, patched(data, 96, "H", 1 << 10)) == "bad_flags"
    assert reason(decode_state, patched(data, 98, "B", 7)) == "bad_mode"
    assert decode_state(patched(data, 4, "I", wire.SEQ_MAX)).seq == wire.SEQ_MAX


def test_state_construction_validates():
    assert reason(a_state, position_enu_m=(0.0, math.nan, 0.0)) == "non_finite"
    assert reason(a_state, send_time_s=math.inf) == "non_finite"
    assert reason(a_state, vehicle_id=0xFFFF) == "bad_id"
    assert reason(a_state, vehicle_id=-1) == "bad_id"
    assert reason(a_state, seq=-1) == "range"
    assert reason(a_state, seq=2**32) == "range"
    assert reason(a_state, force_enu_n=(1e39, 0.0, 0.0)) == "range"  # float32 overflow
    assert reason(a_state, velocity_enu_mps=(1.0, 2.0)) == "shape"
    assert reason(a_state, attitude_wxyz=(0.0, 0.0, 0.0, 0.0)) == "bad_quat"
    assert reason(a_state, mode=99) == "bad_mode"
    assert reason(a_state, health=1 << 15) == "bad_flags"
    assert reason(a_state, avoidance=1.01) == "range"


def test_detections_rejections():
    data = encode_detections(a_batch(3))  # 16 + 168 bytes
    for n in range(len(data)):
        assert reason(decode_detections, data[:n]) == "short", n
    assert reason(decode_detections, data + b"\x00") == "length"
    assert reason(decode_detections, data + bytes(56)) == "length"
    # the count disagrees with the body: K says 2 (body holds 3), K says 4 (body holds 3)
    assert reason(decode_detections, patched(data, 4, "H", 2)) == "length"
    assert reason(decode_detections, patched(data, 4, "H", 4)) == "short"
    assert reason(decode_detections, patched(data, 4, "H", wire.MAX_DETECTIONS + 1)) == "count"
    assert reason(decode_detections, b"\x53" + data[1:]) == "magic"
    assert reason(decode_detections, data[:1] + b"\x09" + data[2:]) == "version"
    assert reason(decode_detections, patched(data, 6, "H", 1)) == "reserved"
    assert reason(decode_detections, patched(data, 2, "H", 0xFFFF)) == "bad_id"
    assert reason(decode_detections, patched(data, 8, "d", math.nan)) == "non_finite"
    assert reason(decode_detections, patched(data, 8, "d", -0.5)) == "range"
    rec = 16 + 56  # second record
    for bad in (math.nan, math.inf, -math.inf):
        for off in (0, 8, 16):
            assert reason(decode_detections, patched(data, rec + off, "d", bad)) == "non_finite"
        for off in range(28, 56, 4):
            assert reason(decode_detections, patched(data, rec + off, "f", bad)) == "non_finite"
    with warnings.catch_warnings():  # a float32 signalling NaN: rejected, and no warning
        warnings.simplefilter("error")
        assert reason(decode_detections, patched(data, rec + 28, "I", 0x7FA00000)) == "non_finite"
        assert reason(decode_state, patched(encode_state(a_state()), 64, "I", 0x7FA00000)) == (
            "non_finite"
        )
    assert reason(decode_detections, patched(data, rec + 24, "i", -2)) == "bad_id"
    assert reason(decode_detections, patched(data, rec + 24, "i", -(2**31))) == "bad_id"
    assert reason(decode_detections, patched(data, rec + 28, "f", 0.0)) == "range"  # semi-axis
    assert reason(decode_detections, patched(data, rec + 32, "f", -1.0)) == "range"
    assert reason(decode_detections, patched(data, rec + 40, "f", 0.5)) == "bad_quat"


def test_detections_construction_validates():
    b = a_batch(2)
    kw = dict(
        vehicle_id=1,
        t_s=0.0,
        ids=b.ids,
        position_enu_m=b.position_enu_m,
        semi_axes_m=b.semi_axes_m,
        quat_wxyz=b.quat_wxyz,
    )
    assert reason(lambda: DetectionBatch(**{**kw, "ids": [0, 2**31]})) == "bad_id"
    assert reason(lambda: DetectionBatch(**{**kw, "position_enu_m": np.zeros((3, 3))})) == "shape"
    assert reason(lambda: DetectionBatch(**{**kw, "semi_axes_m": np.full((2, 3), 1e39)})) == "range"
    big = wire.MAX_DETECTIONS + 1
    many = dict(ids=np.zeros(big), position_enu_m=np.zeros((big, 3)))
    assert reason(lambda: DetectionBatch(**{**kw, **many})) == "count"
    assert not b.ids.flags.writeable and not b.position_enu_m.flags.writeable


def test_a_takeoff_point_round_trips_exactly_and_every_defect_is_named():
    p = wire.TakeoffPoint(7, 1.7e9 + 0.125, (12.5, -3.0000001, 0.02))
    data = wire.encode_takeoff(p)
    assert len(data) == wire.TAKEOFF_SIZE == 40 and data[:2] == b"\x48\x01"
    assert wire.decode_takeoff(data) == p
    assert struct.unpack_from("<d3d", data, 8) == (p.t_s, *p.position_enu_m)  # the layout
    for n in range(len(data)):
        assert reason(wire.decode_takeoff, data[:n]) == "short", n
    assert reason(wire.decode_takeoff, data + b"\x00") == "length"
    assert reason(wire.decode_takeoff, b"\x53" + data[1:]) == "magic"
    assert reason(wire.decode_takeoff, data[:1] + b"\x02" + data[2:]) == "version"
    assert reason(wire.decode_takeoff, patched(data, 2, "H", 0xFFFF)) == "bad_id"
    assert reason(wire.decode_takeoff, patched(data, 4, "I", 1)) == "reserved"
    assert reason(wire.decode_takeoff, patched(data, 8, "d", -1.0)) == "range"
    for off in (8, 16, 24, 32):
        assert reason(wire.decode_takeoff, patched(data, off, "d", math.nan)) == "non_finite"
    assert reason(wire.decode_takeoff, "not bytes") == "type"
    assert wire.parse_takeoff_key(wire.takeoff_key("s1", 7), "s1") == 7
    assert wire.takeoff_key_all("s1") == "flowswarm/s1/vehicle/*/takeoff"
    assert reason(lambda: wire.parse_takeoff_key("flowswarm/s1/vehicle/7/state", "s1")) == (
        "bad_key"
    )


def test_every_reason_is_listed():
    assert set(wire.REASONS) >= {
        "short", "length", "magic", "version", "non_finite", "bad_id", "bad_key", "bad_swarm",
    }  # fmt: skip


# ----------------------------------------------------------------------------- fuzz
@settings(max_examples=400)
@given(st.binary(max_size=300))
def test_fuzz_random_bytes_raise_only_wire_error(data):
    for decode in (decode_state, decode_detections):
        try:
            decode(data)
        except WireError as exc:
            assert exc.reason in wire.REASONS


@settings(max_examples=400)
@given(st.sampled_from([b"\x53\x01", b"\x44\x01"]), st.binary(max_size=250))
def test_fuzz_valid_header_random_body(head, body):
    for decode in (decode_state, decode_detections):
        try:
            decode(head + body)
        except WireError as exc:
            assert exc.reason in wire.REASONS


@settings(max_examples=300)
@given(st.data())
def test_fuzz_mutated_messages(data):
    msg = bytearray(
        data.draw(st.sampled_from([encode_state(a_state()), encode_detections(a_batch(3))]))
    )
    for _ in range(data.draw(st.integers(1, 8))):
        i = data.draw(st.integers(0, len(msg) - 1))
        msg[i] = data.draw(st.integers(0, 255))
    cut = data.draw(st.integers(0, len(msg)))
    for candidate in (bytes(msg), bytes(msg[:cut])):
        for decode in (decode_state, decode_detections):
            try:
                decoded = decode(candidate)
            except WireError as exc:
                assert exc.reason in wire.REASONS
            else:  # whatever decodes is valid and re-encodes to the same bytes
                enc = encode_state if decode is decode_state else encode_detections
                assert enc(decoded) == candidate


# ----------------------------------------------------------------------------- keys
@given(st.from_regex(r"[A-Za-z0-9_-]{1,64}", fullmatch=True), vids)
def test_keys_round_trip(swarm, vid):
    assert wire.state_key(swarm, vid) == f"flowswarm/{swarm}/vehicle/{vid}/state"
    assert wire.detections_key(swarm, vid) == f"flowswarm/{swarm}/vehicle/{vid}/detections"
    assert wire.alive_key(swarm, vid) == f"flowswarm/{swarm}/alive/{vid}"
    assert wire.parse_state_key(wire.state_key(swarm, vid), swarm) == vid
    assert wire.parse_detections_key(wire.detections_key(swarm, vid), swarm) == vid
    assert wire.parse_alive_key(wire.alive_key(swarm, vid), swarm) == vid


def test_wildcard_keys():
    assert wire.state_key_all("s1") == "flowswarm/s1/vehicle/*/state"
    assert wire.detections_key_all("s1") == "flowswarm/s1/vehicle/*/detections"
    assert wire.alive_key_all("s1") == "flowswarm/s1/alive/*"


@pytest.mark.parametrize(
    "key",
    [
        "flowswarm/other/vehicle/3/state",  # another swarm
        "flowswarm/s1/vehicle/3/detections",  # another kind
        "flowswarm/s1/vehicle/3/state/x",
        "flowswarm/s1/vehicle/state",
        "fs/s1/vehicle/3/state",
        "flowswarm/s1/vehicle/03/state",  # not canonical
        "flowswarm/s1/vehicle/-1/state",
        "flowswarm/s1/vehicle/65535/state",  # reserved id
        "flowswarm/s1/vehicle/123456/state",
        "flowswarm/s1/vehicle/abc/state",
        "flowswarm/s1/vehicle/*/state",
        "flowswarm/s1/vehicle//state",
        "",
    ],
)
def test_bad_state_keys(key):
    assert reason(wire.parse_state_key, key, "s1") == "bad_key"


def test_bad_alive_keys_and_swarm_names():
    assert reason(wire.parse_alive_key, "flowswarm/s1/alive/3/x", "s1") == "bad_key"
    assert reason(wire.parse_alive_key, "flowswarm/s1/vehicle/3", "s1") == "bad_key"
    for swarm in ("", "a/b", "a*", "a b", "é", "x" * 65, None, "a$"):
        assert reason(wire.validate_swarm, swarm) == "bad_swarm"
        assert reason(wire.state_key, swarm, 1) == "bad_swarm"
    assert reason(wire.state_key, "s1", 0xFFFF) == "bad_id"
    assert reason(wire.alive_key, "s1", -1) == "bad_id"


# ----------------------------------------------------------------------------- conversions
def test_detections_from_and_to_the_simulator_and_into_the_tracker():
    from sim_bridge.world import Detections

    rng = np.random.default_rng(3)
    rot = euler_to_dcm(rng.uniform(-np.pi, np.pi, (4, 3)))
    det = Detections(
        t_s=3.25,
        ids=np.array([5, -1, 0, 9]),
        position_m=rng.normal(0.0, 20.0, (4, 3)),
        semi_axes_m=np.array([[1.0, 1.0, 1.0], [2.0, 1.0, 0.5], [0.3, 0.3, 0.3], [4, 2, 1]]),
        rotation=rot,
    )
    batch = decode_detections(encode_detections(DetectionBatch.from_detections(3, det)))
    back = Detections.from_batch(batch)
    assert batch.vehicle_id == 3 and back.t_s == 3.25
    np.testing.assert_array_equal(back.ids, det.ids)
    np.testing.assert_array_equal(back.position_m, det.position_m)  # float64: exact
    np.testing.assert_allclose(back.semi_axes_m, det.semi_axes_m, rtol=1e-7)
    np.testing.assert_allclose(back.rotation, rot, atol=1e-6)  # float32 quaternion
    tracker = ObstacleTracker()
    tracks = tracker.update(
        batch.t_s,
        batch.position_enu_m,
        ids=batch.ids,
        semi_axes=batch.semi_axes_m,
        rotations=batch.rotations(),
    )
    assert len(tracks) == 4 and set(tracks.ids[tracks.ids >= 0]) == {0, 5, 9}
    i5 = int(np.flatnonzero(tracks.ids == 5)[0])
    np.testing.assert_allclose(tracks.rotations[i5], rot[0], atol=1e-6)


def test_empty_detections_convert():
    from sim_bridge.world import Detections

    empty = Detections(
        1.0, np.zeros(0, int), np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3, 3))
    )
    batch = DetectionBatch.from_detections(0, empty)
    assert len(encode_detections(batch)) == 16
    back = Detections.from_batch(decode_detections(encode_detections(batch)))
    assert back.rotation.shape == (0, 3, 3) and back.position_m.shape == (0, 3)


def test_world_sense_output_round_trips():
    """Every vehicle's simulated detections (scenario paper_delta_obstacles) survive the wire."""
    from companion.scenario import load_scenario
    from sim_bridge.world import Detections, ObstacleWorld, sense

    world = ObstacleWorld(load_scenario("paper_delta_obstacles").obstacles)
    pos = np.array([[14.0, 30.0, 20.0], [16.0, 14.0, 20.0], [-500.0, 0.0, 0.0]])
    dets = sense(world, pos, 1.0, np.random.default_rng(0), radius_m=15.0)
    assert dets[0].ids.size > 0 and dets[1].ids.size > 0
    assert dets[2].ids.size == 0
    for vid, det in enumerate(dets):
        batch = decode_detections(encode_detections(DetectionBatch.from_detections(vid, det)))
        back = Detections.from_batch(batch)
        np.testing.assert_array_equal(back.ids, det.ids)
        np.testing.assert_array_equal(back.position_m, det.position_m)
        np.testing.assert_allclose(back.rotation, det.rotation, atol=1e-6)


# ----------------------------------------------------------------------------- batch bounds
def test_max_detections_is_the_limit_both_ways():
    """Given batches of exactly MAX_DETECTIONS and one more, then the first encodes and decodes
    (57 kB) and the second is refused as ``count`` by the constructor and the decoder, even
    with a body of the matching length."""
    k = wire.MAX_DETECTIONS
    data = encode_detections(a_batch(k))
    assert len(data) == wire.detection_batch_size(k) and len(decode_detections(data)) == k
    longer = patched(data + data[16 : 16 + 56], 4, "H", k + 1)
    assert len(longer) == wire.detection_batch_size(k + 1)
    assert reason(decode_detections, longer) == "count"


def test_an_empty_batch_feeds_the_tracker_cleanly():
    """Given an empty batch (the sensor's heartbeat) off the wire, when it is fed to the tracker
    as documented, then nothing is rejected and the tracker's time advances."""
    empty = DetectionBatch(2, 1.7e9 + 3.0, [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))
    batch = decode_detections(encode_detections(empty))
    epoch = 1.7e9
    tracker = ObstacleTracker()
    tracks = tracker.update(
        batch.t_s - epoch,
        batch.position_enu_m,
        ids=batch.ids,
        semi_axes=batch.semi_axes_m,
        rotations=batch.rotations(),
        now=batch.t_s - epoch + 0.01,
    )
    assert len(tracks) == 0 and tracker.latest_time_s == 3.0
    assert sum(tracker.rejected.values()) == 0


def test_an_empty_batch_a_sensor_heartbeat_decodes_as_the_constructor_builds_it():
    empty = DetectionBatch(7, 12.5, [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))
    got = decode_detections(encode_detections(empty))
    assert got == empty and got.ids.dtype == np.int64 and got.quat_wxyz.shape == (0, 4)
    assert not got.position_enu_m.flags.writeable
    bad = bytearray(encode_detections(empty))
    struct.pack_into("<d", bad, 8, -1.0)  # a negative time still goes through the checks
    with pytest.raises(WireError):
        decode_detections(bytes(bad))

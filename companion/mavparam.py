"""MAVLink parameter values on the wire: the float ``param_value`` of PARAM_SET / PARAM_VALUE.

One implementation for the companion's parameter protocol, the built-in simulator and the
tests' scripted autopilot. REAL32 travels as itself; an integer parameter either "bytewise"
(PX4: its bytes reinterpreted as a float32, MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE) or
"C-cast" (ArduPilot: the integer converted to a float, PARAM_ENCODE_C_CAST).
"""

from __future__ import annotations

import math
import struct

#: struct formats of the integer MAV_PARAM_TYPEs (UINT8 1 ... INT32 6); REAL32 is 9
_INT_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}
PARAM_REAL32 = 9  # MAV_PARAM_TYPE_REAL32


def _f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


def encode_param_value(value: float, ptype: int, bytewise: bool) -> float:
    """The float that goes into PARAM_SET / PARAM_VALUE ``param_value`` for ``value``.

    REAL32: the value rounded to float32. Integer types: ``bytewise`` (PX4,
    MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE) puts the integer's bytes, zero-padded to four,
    into the float32; otherwise (ArduPilot, PARAM_ENCODE_C_CAST) the integer converted to float.
    Raises ValueError for an unknown type, a non-integral or out-of-range value of an integer
    type, or an integer whose bytes are a signalling NaN (a Python float cannot carry it).
    """
    if ptype == PARAM_REAL32:
        return _f32(float(value))
    fmt = _INT_FORMATS.get(ptype)
    if fmt is None:
        raise ValueError(f"unsupported MAV_PARAM_TYPE {ptype}")
    if not float(value).is_integer():
        raise ValueError(f"{value!r} is not an integer")
    try:
        raw = struct.pack(fmt, int(value)).ljust(4, b"\x00")  # also the range check
    except struct.error as exc:
        raise ValueError(f"{value!r} does not fit MAV_PARAM_TYPE {ptype}: {exc}") from exc
    if not bytewise:
        return _f32(float(int(value)))
    encoded = struct.unpack("<f", raw)[0]
    if struct.pack("<f", encoded) != raw:
        raise ValueError(f"{value!r} encodes to a signalling NaN")
    return encoded


def decode_param_value(field_value: float, ptype: int, bytewise: bool) -> float | int:
    """Inverse of :func:`encode_param_value`: a float for REAL32, an int for integer types."""
    if ptype == PARAM_REAL32 or ptype not in _INT_FORMATS:
        return _f32(field_value)
    if not bytewise:
        return int(round(field_value)) if math.isfinite(field_value) else 0
    fmt = _INT_FORMATS[ptype]
    return struct.unpack(fmt, struct.pack("<f", field_value)[: struct.calcsize(fmt)])[0]


def same_float32(a: float, b: float) -> bool:
    """Bit-for-bit float32 equality (how a PARAM_VALUE echo is compared with what was set)."""
    return struct.pack("<f", a) == struct.pack("<f", b)

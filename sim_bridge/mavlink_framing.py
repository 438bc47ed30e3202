"""Robust MAVLink framing for the simulator's links: every byte goes through :class:`FrameScanner`,
which resynchronises after garbage, truncated or CRC-broken frames and counts each rejection."""

from __future__ import annotations

import os
import re
from collections import Counter
from typing import Any

os.environ.setdefault("MAVLINK20", "1")  # for any mavutil import after us: MAVLink 2 framing

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402  (after MAVLINK20)

MAV = mavlink2


# ==========================================================================================
# Robust framing
# ==========================================================================================
_MAGIC = re.compile(rb"[\xfd\xfe]")
_KNOWN_INCOMPAT = 0x01  # MAVLINK_IFLAG_SIGNED


class FrameScanner:
    """Splits received bytes into MAVLink frames and decodes them with pymavlink.

    Never raises. Anything that is not a valid frame is skipped and counted in ``rejected``:
    ``garbage`` (bytes before a magic byte; one count per run, ``garbage_bytes`` their
    number), ``bad_header`` (unknown incompatibility flags), ``bad_crc``, ``truncated`` (a
    datagram ends inside a frame), ``unknown_msgid`` (a frame of a message this dialect does not
    know, skipped whole), ``bad_payload``. After a bad frame it resumes one byte after the bad
    frame's start, so a valid frame that follows (or hides inside the bad one's claimed length)
    is still found.

    ``datagram=True`` (UDP): each call is one datagram, a frame cut by its end is dropped.
    ``datagram=False`` (TCP): a stream, an incomplete tail waits for more bytes.
    """

    def __init__(self, rejected: Counter, mav: MAV.MAVLink | None = None) -> None:
        self.rejected = rejected
        self.mav = mav if mav is not None else MAV.MAVLink(None, 0, 0)
        self._buf = bytearray()

    def feed(self, data: bytes, datagram: bool) -> list[Any]:
        if datagram:
            buf = bytearray(data)
        else:
            self._buf += data
            buf = self._buf
        out: list[Any] = []
        pos = 0
        n = len(buf)
        while pos < n:
            m = _MAGIC.search(buf, pos)
            if m is None:
                self._garbage(n - pos)
                pos = n
                break
            start = m.start()
            if start > pos:
                self._garbage(start - pos)
            pos = start
            if buf[pos] == 0xFD:
                if n - pos < 3:
                    if datagram:
                        self.rejected["truncated"] += 1
                        pos = n
                    break
                incompat = buf[pos + 2]
                if incompat & ~_KNOWN_INCOMPAT:
                    self.rejected["bad_header"] += 1
                    pos += 1
                    continue
                total = 12 + buf[pos + 1] + (13 if incompat & 1 else 0)
            else:
                if n - pos < 2:
                    if datagram:
                        self.rejected["truncated"] += 1
                        pos = n
                    break
                total = 8 + buf[pos + 1]
            if n - pos < total:
                if not datagram:
                    break  # wait for the rest (if it is bogus, its CRC fails later)
                self.rejected["truncated"] += 1
                pos += 1
                continue
            frame = buf[pos : pos + total]
            msg = self._decode(frame)
            if msg is None:
                pos += 1
                continue
            if msg == "unknown":
                # A frame of a message we do not know: skip it whole when it is followed by
                # another frame (or the end), else it may be garbage: resynchronise.
                end = pos + total
                pos = end if (end >= n or buf[end] in (0xFD, 0xFE)) else pos + 1
                continue
            out.append(msg)
            pos += total
        if not datagram:
            del self._buf[:pos]
            if len(self._buf) > 4096:  # never buffer without bound
                self._garbage(len(self._buf))
                self._buf.clear()
        return out

    def _garbage(self, nbytes: int) -> None:
        self.rejected["garbage"] += 1
        self.rejected["garbage_bytes"] += nbytes

    def _decode(self, frame: bytearray) -> Any:
        try:
            msg = self.mav.decode(frame)
        except MAV.MAVError as exc:
            text = str(exc)
            if "CRC" in text:
                self.rejected["bad_crc"] += 1
            elif "length" in text or "Bad message" in text or "unpack" in text:
                self.rejected["bad_payload"] += 1
            elif "signature" in text:
                self.rejected["bad_signature"] += 1
            else:
                self.rejected["bad_header"] += 1
            return None
        except Exception:  # noqa: BLE001 - the boundary: nothing from the wire may raise
            self.rejected["decode_error"] += 1
            return None
        if isinstance(msg, MAV.MAVLink_unknown):
            self.rejected["unknown_msgid"] += 1
            return "unknown"
        return msg

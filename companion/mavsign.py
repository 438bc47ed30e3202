"""MAVLink 2 message signing: the one implementation of the spec's rules, for the companion's
autopilot link and the simulator's links.

A signed frame carries 13 more bytes: a link id, a 48-bit timestamp (10 us units since
2015-01-01 00:00 UTC) and the first 6 bytes of SHA-256 over the 32-byte secret key, the frame up
to its checksum, the link id and the timestamp. A receiver accepts a frame when:

1. it is signed (or it is unsigned and the receiver's ``accept_unsigned(msgid)`` allows it:
   PX4 accepts RADIO_STATUS, ADSB_VEHICLE and COLLISION unsigned, ArduPilot RADIO_STATUS and
   RADIO), else ``unsigned``;
2. the signature matches, else ``bad_signature``;
3. its timestamp is later than the last one accepted on its stream (link id, system,
   component), else ``replayed``; a stream not seen before may start at most one minute behind
   the receiver's own timestamp, else ``stale_stream``.

Only a frame whose signature matched moves its stream's timestamp (pymavlink's own check moves
it before comparing the signature, so a forged frame with a far-future timestamp would lock
the genuine stream out: this module does not use it). The receiver's timestamp is the larger
of its clock's and the latest accepted one, as the spec says.

Senders sign with pymavlink (``MAVLink.signing``); :func:`keep_timestamp` moves their
timestamp up to the clock (pymavlink only counts it up by one per frame), so a receiver that
starts later still takes them as a fresh stream.
"""

from __future__ import annotations

import hashlib
import os
import struct
import tempfile
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path

KEY_BYTES = 32
#: 2015-01-01 00:00:00 UTC, the signing timestamps' epoch (Unix s)
EPOCH_2015_S = 1420070400
#: how far behind the receiver's timestamp a new stream may start (10 us units): one minute
NEW_STREAM_WINDOW = 6_000_000
SIGNATURE_BYTES = 13
IFLAG_SIGNED = 0x01

MSG_RADIO_STATUS, MSG_RADIO, MSG_ADSB_VEHICLE, MSG_COLLISION = 109, 166, 246, 247
#: the messages each autopilot accepts unsigned while signing is on
UNSIGNED_OK = {
    "px4": frozenset({MSG_RADIO_STATUS, MSG_ADSB_VEHICLE, MSG_COLLISION}),
    "ardupilot": frozenset({MSG_RADIO_STATUS, MSG_RADIO}),
    "none": frozenset(),
}


def timestamp_of(unix_s: float) -> int:
    """A signing timestamp (10 us units since 2015) of a Unix time, s."""
    return max(0, int((unix_s - EPOCH_2015_S) * 100_000))


def read_key(path: str | Path) -> bytes:
    """The 32-byte secret of a key file: 32 raw bytes, or 64 hexadecimal digits (with an
    optional trailing newline). Anything else is a ValueError naming the file."""
    data = Path(path).read_bytes()
    if len(data) == KEY_BYTES:
        return data
    text = data.strip()
    try:
        key = bytes.fromhex(text.decode("ascii"))
    except (UnicodeDecodeError, ValueError):
        key = b""
    if len(key) != KEY_BYTES:
        raise ValueError(f"{path}: a signing key is 32 bytes (or 64 hex digits), not this")
    return key


def write_new_key(path: str | Path) -> bytes:
    """A new random key written to ``path`` as 64 hex digits, readable by its owner only,
    atomically (an existing file is refused: overwriting a key locks vehicles out)."""
    path = Path(path)
    if path.exists():
        raise FileExistsError(f"{path} exists: not overwriting a signing key")
    key = os.urandom(KEY_BYTES)
    fd, tmp = tempfile.mkstemp(dir=path.parent or ".", prefix=".key-")
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, key.hex().encode() + b"\n")
        os.close(fd)
        os.link(tmp, path)  # fails if the path appeared meanwhile
    finally:
        os.unlink(tmp)
    return key


def signature(key: bytes, frame_unsigned_part: bytes, link_id: int, timestamp: int) -> bytes:
    """The 6 signature bytes of a frame (``frame_unsigned_part``: header to checksum)."""
    h = hashlib.sha256()
    h.update(key)
    h.update(frame_unsigned_part)
    h.update(bytes([link_id]) + struct.pack("<Q", timestamp)[:6])
    return h.digest()[:6]


def configure_sender(mav, key: bytes | None, link_id: int, clock: Callable[[], float]) -> None:
    """Sign what pymavlink's ``mav`` (a ``MAVLink`` object) sends from now on (``key`` None:
    stop signing). Its receive checks stay off: :class:`Verifier` does them."""
    s = mav.signing
    if key is None:
        s.secret_key, s.sign_outgoing = None, False
        return
    s.secret_key = bytes(key)
    s.link_id = int(link_id) & 0xFF
    s.sign_outgoing = True
    s.timestamp = max(int(s.timestamp or 0), timestamp_of(clock()))
    s.allow_unsigned_callback = lambda _mav, _msgid: True  # judged by Verifier, not here


def keep_timestamp(mav, clock: Callable[[], float]) -> None:
    """Move a signing sender's timestamp up to its clock (call it now and then)."""
    s = mav.signing
    if s.sign_outgoing:
        s.timestamp = max(int(s.timestamp), timestamp_of(clock()))


class Verifier:
    """The receiving side's rules (module docstring) for one receiver, over any number of
    links: their streams share one table. ``key`` None accepts everything (signing off)."""

    def __init__(
        self,
        key: bytes | None,
        accept_unsigned: frozenset[int] = frozenset(),
        clock: Callable[[], float] = time.time,
    ) -> None:
        self.key = key
        self.accept_unsigned = accept_unsigned
        self.clock = clock
        self.streams: dict[tuple[int, int, int], int] = {}
        self.timestamp = 0  # the latest accepted
        self.rejected: Counter = Counter()
        self.accepted_unsigned = 0

    @property
    def on(self) -> bool:
        return self.key is not None

    def set_key(self, key: bytes | None) -> None:
        """A new key (SETUP_SIGNING); all zeros or None: signing off. Streams start afresh."""
        self.key = None if key is None or not any(key) else bytes(key)
        self.streams.clear()

    def check(self, frame: bytes) -> str | None:
        """None if the frame (a whole MAVLink frame, as received) is accepted, else the
        reason (counted in :attr:`rejected`)."""
        if self.key is None:
            return None
        reason = self._judge(frame)
        if reason is not None:
            self.rejected[reason] += 1
        return reason

    def _judge(self, frame: bytes) -> str | None:
        if len(frame) >= 8 and frame[0] == 0xFE:  # MAVLink 1 has no signatures
            if frame[5] in self.accept_unsigned:  # e.g. a SiK radio's RADIO_STATUS
                self.accepted_unsigned += 1
                return None
            return "unsigned"
        if len(frame) < 12 or frame[0] != 0xFD:
            return "bad_frame"
        msgid = frame[7] | frame[8] << 8 | frame[9] << 16
        if not frame[2] & IFLAG_SIGNED:
            if msgid in self.accept_unsigned:
                self.accepted_unsigned += 1
                return None
            return "unsigned"
        if len(frame) != 12 + frame[1] + SIGNATURE_BYTES:
            return "bad_frame"
        link_id = frame[-13]
        ts = int.from_bytes(frame[-12:-6], "little")
        if signature(self.key, bytes(frame[:-13]), link_id, ts) != bytes(frame[-6:]):
            return "bad_signature"
        stream = (link_id, frame[5], frame[6])
        last = self.streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replayed"
        elif ts + NEW_STREAM_WINDOW < max(self.timestamp, timestamp_of(self.clock())):
            return "stale_stream"
        self.streams[stream] = ts
        self.timestamp = max(self.timestamp, ts)
        return None


def main(argv: list[str] | None = None) -> int:
    """``python -m companion.mavsign FILE``: a new signing key in FILE (never overwritten)."""
    import argparse

    ap = argparse.ArgumentParser(
        prog="python -m companion.mavsign",
        description="Make a MAVLink 2 signing key: 32 random bytes as 64 hex digits, readable "
        "by its owner only. Give the same file to the companion and the simulator "
        "(--mavlink-signing-key); install it on an autopilot with SETUP_SIGNING (QGroundControl, "
        "MAVProxy 'signing setup') over USB.",
    )
    ap.add_argument("file")
    args = ap.parse_args(argv)
    try:
        write_new_key(args.file)
    except (FileExistsError, OSError) as exc:
        print(f"mavsign: {exc}")
        return 1
    print(f"mavsign: new signing key in {args.file}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

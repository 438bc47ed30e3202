"""MAVLink 2 signing (companion/mavsign.py) against frames pymavlink signs: the spec's accept
rules, replays, forgeries, new streams, key files."""

from __future__ import annotations

import os
import stat

import pytest
from pymavlink.dialects.v20 import common as mav

from companion import mavsign

KEY = bytes(range(32))
NOW = 1.8e9  # Unix s


def sender(key=KEY, sysid=1, link_id=0, clock=lambda: NOW):
    m = mav.MAVLink(None, sysid, 1)
    mavsign.configure_sender(m, key, link_id, clock)
    return m


def frame(m, **kw) -> bytes:
    msg = m.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)  # arm
    return bytes(msg.pack(m))


def verifier(**kw):
    return mavsign.Verifier(KEY, clock=lambda: NOW, **kw)


def test_a_signed_stream_is_accepted_in_order_and_a_replay_is_not():
    m, v = sender(), verifier()
    frames = [frame(m) for _ in range(5)]
    assert all(v.check(f) is None for f in frames)
    assert v.check(frames[2]) == "replayed"
    assert v.check(frames[-1]) == "replayed"
    assert v.rejected == {"replayed": 2}


def test_unsigned_wrong_key_and_tampered_frames_are_refused():
    v = verifier()
    assert v.check(frame(mav.MAVLink(None, 1, 1))) == "unsigned"
    assert v.check(frame(sender(key=bytes(32 * [7])))) == "bad_signature"
    f = bytearray(frame(sender()))
    f[12] ^= 0x40  # one bit of the payload (the CRC is not the guard here: the signature is)
    assert v.check(bytes(f)) == "bad_signature"
    assert v.check(frame(sender())[:-1]) == "bad_frame"


def test_a_forged_far_future_timestamp_does_not_lock_the_genuine_stream_out():
    """A frame with the genuine stream's ids, a timestamp a year ahead and a wrong signature:
    refused, and the genuine frames that follow are still accepted (pymavlink's own check
    stores the timestamp before comparing the signature)."""
    m, v = sender(), verifier()
    assert v.check(frame(m)) is None
    forged = bytearray(frame(m))
    ts = int.from_bytes(forged[-12:-6], "little") + 100_000 * 86400 * 365
    forged[-12:-6] = ts.to_bytes(6, "little")
    assert v.check(bytes(forged)) == "bad_signature"
    assert v.check(frame(m)) is None


def test_a_new_stream_may_start_at_most_a_minute_behind():
    v = verifier()
    late = sender(clock=lambda: NOW - 61.0)
    assert v.check(frame(late)) == "stale_stream"
    recent = sender(sysid=2, clock=lambda: NOW - 59.0)
    assert v.check(frame(recent)) is None
    # streams are per (link id, system, component): another link of the same system is new
    other_link = sender(link_id=3, clock=lambda: NOW - 30.0)
    assert v.check(frame(other_link)) is None


def test_keep_timestamp_keeps_a_quiet_sender_fresh_for_a_receiver_that_starts_later():
    t = [NOW]
    m = sender(clock=lambda: t[0])
    for _ in range(3):
        frame(m)
    t[0] = NOW + 600.0  # ten minutes: pymavlink alone would still stamp NOW + 3 units
    mavsign.keep_timestamp(m, lambda: t[0])
    v = mavsign.Verifier(KEY, clock=lambda: t[0])
    assert v.check(frame(m)) is None


def test_the_messages_an_autopilot_takes_unsigned():
    v = verifier(accept_unsigned=mavsign.UNSIGNED_OK["px4"])
    plain = mav.MAVLink(None, 1, 1)
    radio = bytes(plain.radio_status_encode(1, 2, 3, 4, 5, 6, 7).pack(plain))
    assert v.check(radio) is None and v.accepted_unsigned == 1
    assert v.check(frame(plain)) == "unsigned"


def test_signing_off_accepts_everything_and_a_zero_key_turns_it_off():
    off = mavsign.Verifier(None)
    assert not off.on and off.check(frame(mav.MAVLink(None, 1, 1))) is None
    v = verifier()
    v.set_key(bytes(32))
    assert not v.on


def test_key_files(tmp_path):
    path = tmp_path / "swarm.key"
    key = mavsign.write_new_key(path)
    assert mavsign.read_key(path) == key and len(key) == 32
    assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    with pytest.raises(FileExistsError):
        mavsign.write_new_key(path)
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    assert mavsign.read_key(raw) == KEY
    bad = tmp_path / "bad.key"
    bad.write_text("not a key\n")
    with pytest.raises(ValueError, match="32 bytes"):
        mavsign.read_key(bad)


def test_a_mavlink_1_radio_status_is_taken_unsigned_and_anything_else_in_mavlink_1_is_not():
    from pymavlink.dialects.v10 import common as mav1

    v = verifier(accept_unsigned=mavsign.UNSIGNED_OK["ardupilot"])
    radio = mav1.MAVLink(None, 51, 68)  # a SiK radio speaks MAVLink 1
    frame1 = bytes(radio.radio_status_encode(1, 2, 3, 4, 5, 6, 7).pack(radio))
    assert frame1[0] == 0xFE and v.check(frame1) is None and v.accepted_unsigned == 1
    arm = bytes(radio.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0).pack(radio))
    assert v.check(arm) == "unsigned"

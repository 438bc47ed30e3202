"""AutopilotLink's command and parameter protocols, take-off and tlog, against a scripted
autopilot (tests/scripted_autopilot.py) on loopback UDP, both sides on one injected clock.

Nothing here sleeps: every test drives the link (``poll(0)``) and the autopilot (``step(dt)``)
in turn, through ``ScriptedAutopilot.pump``, for a bounded amount of clock time.
"""

from __future__ import annotations

import math
import os
import struct

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402
from scripted_autopilot import ScriptedAutopilot  # noqa: E402

from companion.autopilot import (  # noqa: E402
    AutopilotLink,
    decode_param_value,
    encode_param_value,
)

MAV = mavutil.mavlink
ARM = MAV.MAV_CMD_COMPONENT_ARM_DISARM
SET_MODE = MAV.MAV_CMD_DO_SET_MODE
INTERVAL = MAV.MAV_CMD_SET_MESSAGE_INTERVAL
TAKEOFF = MAV.MAV_CMD_NAV_TAKEOFF
REAL32, INT32 = MAV.MAV_PARAM_TYPE_REAL32, MAV.MAV_PARAM_TYPE_INT32
#: the stream requests companion/app.py sends at start (its STREAMS_HZ)
STREAMS_HZ = {32: 50.0, 2: 1.0, 31: 10.0, 30: 0.0, 33: 0.0, 74: 0.0, 141: 0.0, 24: 0.0}


class Calls(list):
    """A callback that records what it was called with."""

    def __call__(self, result) -> None:
        self.append(result)


def f32(x: float) -> float:
    return struct.unpack("<f", struct.pack("<f", x))[0]


@pytest.fixture
def rig():
    """``rig(flavour, retries=, ack_timeout_s=, tlog_path=, connect=, **autopilot_kwargs)``:
    a ScriptedAutopilot and an AutopilotLink on its clock, handshaken; closed after the test."""
    made: list = []

    def make(flavour="px4", *, retries=5, ack_timeout_s=0.5, tlog_path=None, connect=True, **kw):
        ap = ScriptedAutopilot(flavour, **kw)
        made.append(ap)
        link = AutopilotLink(
            ap.connection,
            ap.system_id,
            clock=ap.clock,
            retries=retries,
            ack_timeout_s=ack_timeout_s,
            tlog_path=tlog_path,
        )
        made.append(link)
        if connect:
            assert ap.handshake(link), "no HEARTBEAT from the scripted autopilot"
        return ap, link

    yield make
    for thing in reversed(made):
        thing.close()


def commands_of(ap: ScriptedAutopilot, command: int) -> list:
    return [c for c in ap.commands if c.command == command]


# --- command protocol -------------------------------------------------------------------------
def test_given_the_eight_stream_requests_when_sent_at_once_then_all_apply_in_order_acked_once(
    rig,
):
    ap, link = rig()
    calls = {msg_id: Calls() for msg_id in STREAMS_HZ}

    for msg_id, hz in STREAMS_HZ.items():
        link.set_message_interval(msg_id, hz, on_done=calls[msg_id])
    assert ap.pump(link, 5.0, until=lambda: not link.busy(INTERVAL))

    wanted = [(m, -1.0 if hz <= 0 else 1e6 / hz) for m, hz in STREAMS_HZ.items()]
    assert ap.interval_requests == wanted
    assert [c.params[0] for c in commands_of(ap, INTERVAL)] == list(STREAMS_HZ)  # one at a time
    assert all(c == [MAV.MAV_RESULT_ACCEPTED] for c in calls.values()), calls
    assert link.acks[INTERVAL] == MAV.MAV_RESULT_ACCEPTED
    assert ap.pump(link, 1.0, until=lambda: link.state.valid)  # LOCAL_POSITION_NED streams


def test_given_two_commands_with_one_id_then_the_second_waits_and_both_execute_in_order(rig):
    ap, link = rig()
    first, second = Calls(), Calls()

    link.command(SET_MODE, 1, 4, 3, on_done=first)  # AUTO.LOITER
    link.command(SET_MODE, 1, 3, 0, on_done=second)  # POSCTL
    assert link.busy(SET_MODE)
    ap.step(0.02)
    assert [c.params[1] for c in commands_of(ap, SET_MODE)] == [4.0]  # the second is queued

    assert ap.pump(link, 2.0, until=lambda: not link.busy(SET_MODE))
    assert [(c.params[1], c.executed) for c in commands_of(ap, SET_MODE)] == [(4, True), (3, True)]
    assert (first, second) == ([0], [0])
    assert ap.mode == "POSCTL"


def test_given_no_answer_then_each_retry_has_the_next_confirmation_and_minus_one_comes_once(rig):
    ap, link = rig(retries=3, ack_timeout_s=0.5)
    ap.unanswered_commands.add(ARM)
    calls = Calls()

    link.arm(on_done=calls)
    ap.pump(link, 4.0)

    tries = commands_of(ap, ARM)
    assert [c.confirmation for c in tries] == [0, 1, 2, 3]
    gaps = np.diff([c.time_s for c in tries])
    assert np.all((gaps >= 0.5 - 1e-9) & (gaps <= 0.5 + 0.05)), gaps
    assert calls == [-1]
    assert not link.busy(ARM) and link.rejected["command_timeout"] == 1


def test_given_a_lost_ack_then_the_retry_is_acked_again_not_executed_again(rig):
    ap, link = rig()
    calls = Calls()

    link.arm(on_done=calls)
    ap.drop_out = 1.0  # the ACK of the first try is lost
    ap.step(0.02)
    ap.drop_out = 0.0
    assert ap.pump(link, 2.0, until=lambda: bool(calls))

    assert [(c.confirmation, c.executed) for c in commands_of(ap, ARM)] == [(0, True), (1, False)]
    assert calls == [0] and ap.armed


def test_given_in_progress_acks_then_the_command_waits_past_its_retries_and_completes_once(rig):
    ap, link = rig(retries=2, ack_timeout_s=0.5)  # unanswered, it would fail after 1.5 s
    ap.make_long_running(ARM, duration_s=4.0, progress_every_s=1.0)
    calls = Calls()
    t0 = ap.clock()

    link.arm(on_done=calls)
    assert ap.pump(link, 6.0, until=lambda: bool(calls))

    assert calls == [MAV.MAV_RESULT_ACCEPTED]
    assert ap.clock() - t0 >= 4.0
    assert len(commands_of(ap, ARM)) == 1  # no retransmission once IN_PROGRESS came
    assert link.acks[ARM] == MAV.MAV_RESULT_ACCEPTED


def test_given_in_progress_then_silence_then_the_command_fails_after_the_progress_timeout(rig):
    ap, link = rig(retries=2, ack_timeout_s=0.5)
    ap.make_long_running(ARM, duration_s=100.0, progress_every_s=50.0)
    calls = Calls()
    t0 = ap.clock()

    link.arm(on_done=calls)
    assert ap.pump(link, 10.0, until=lambda: bool(calls))

    assert calls == [-1]
    assert link.progress_timeout_s <= ap.clock() - t0 <= link.progress_timeout_s + 0.1
    assert len(commands_of(ap, ARM)) == 1


@pytest.mark.parametrize("target", [(255, 190), (245, 1), (7, 191)])
def test_given_an_ack_addressed_to_someone_else_then_it_is_ignored_and_counted(rig, target):
    ap, link = rig()
    ap.unanswered_commands.add(ARM)
    calls = Calls()
    link.arm(on_done=calls)
    ap.pump(link, 0.1)

    ap.send(ap.mav.command_ack_encode(ARM, 0, 0, 0, *target))
    ap.pump(link, 0.1)
    assert calls == [] and link.busy(ARM)
    assert link.rejected["ack_other_target"] == 1 and ARM not in link.acks

    ap.send(ap.mav.command_ack_encode(ARM, 0, 0, 0, link.source_system, link.source_component))
    ap.pump(link, 0.1)
    assert calls == [0]


def test_given_an_ack_from_another_component_of_the_vehicle_then_it_does_not_complete(rig):
    ap, link = rig()
    ap.unanswered_commands.add(ARM)
    calls = Calls()
    link.arm(on_done=calls)
    ap.pump(link, 0.1)
    camera = MAV.MAVLink(None, srcSystem=ap.system_id, srcComponent=MAV.MAV_COMP_ID_CAMERA)

    ack = camera.command_ack_encode(ARM, 0, 0, 0, link.source_system, link.source_component)
    ap.sock.sendto(ack.pack(camera), ap.peer)
    ap.pump(link, 0.1)

    assert calls == [] and link.busy(ARM) and link.rejected["ack_other_component"] == 1


# A transaction completes when one of its 1 + retries tries gets through both ways: the request
# in (1 - p), the answer out (1 - p). A try fails with q = 1 - (1 - p)^2 (0.36 at p = 20 %,
# 0.0975 at 5 %), all 26 tries (retries=25) with q^26 = 2.9e-12 (5.2e-27 at 5 %). 13
# transactions below (8 stream requests, arm, 2 mode changes, a parameter read + write): the test
# fails with probability <= 13 * 2.9e-12 = 3.8e-11 at 20 %, plus the handshake (a second with no
# HEARTBEAT exchange has probability <= 0.36, 29 of them <= 1.4e-13): < 1e-10 for any seed.
@pytest.mark.parametrize("loss, seed", [(0.05, 1), (0.20, 2), (0.20, 3)])
def test_given_lossy_datagrams_both_ways_then_every_transaction_completes_exactly_once(
    rig, loss, seed
):
    ap, link = rig(retries=25, ack_timeout_s=0.2, seed=seed, drop_in=loss, drop_out=loss)
    calls = {msg_id: Calls() for msg_id in STREAMS_HZ}
    armed, modes, param = Calls(), [Calls(), Calls()], Calls()

    for msg_id, hz in STREAMS_HZ.items():
        link.set_message_interval(msg_id, hz, on_done=calls[msg_id])
    link.arm(on_done=armed)
    link.command(SET_MODE, 1, 4, 3, on_done=modes[0])
    link.command(SET_MODE, 1, 3, 0, on_done=modes[1])
    link.set_param("MIS_TAKEOFF_ALT", 6.5, param)
    everything = [*calls.values(), armed, *modes, param]
    assert ap.pump(link, 120.0, until=lambda: all(everything))
    ap.pump(link, 2.0)  # late duplicates must not call back again

    assert all(c == [0] for c in [*calls.values(), armed, *modes]), (calls, armed, modes)
    assert param == [True] and ap.param("MIS_TAKEOFF_ALT") == 6.5
    wanted = [(m, -1.0 if hz <= 0 else 1e6 / hz) for m, hz in STREAMS_HZ.items()]
    assert ap.interval_requests == wanted  # each applied once, in order
    assert [c.params[1] for c in commands_of(ap, SET_MODE) if c.executed] == [4, 3]
    assert ap.armed and ap.mode == "POSCTL"
    assert ap.dropped_in > 0 and ap.dropped_out > 0


def test_given_a_callback_that_raises_then_it_is_counted_and_the_link_goes_on(rig):
    ap, link = rig()
    calls = Calls()

    def broken(_result):
        raise RuntimeError("a bug in the caller")

    link.arm(on_done=broken)
    link.command(SET_MODE, 1, 4, 3, on_done=calls)
    assert ap.pump(link, 2.0, until=lambda: bool(calls) and not link.busy(ARM))
    link.disarm(on_done=calls)
    assert ap.pump(link, 2.0, until=lambda: len(calls) == 2)

    assert calls == [0, 0] and not ap.armed
    assert link.callback_errors == 1 and isinstance(link.last_callback_error, RuntimeError)


def test_given_pending_commands_when_the_link_closes_then_each_fails_once(rig):
    ap, link = rig()
    ap.unanswered_commands.add(ARM)
    calls, late, value = Calls(), Calls(), Calls()
    link.arm(on_done=calls)
    link.arm(on_done=calls)
    link.get_param("NO_SUCH_PARAM", value)

    link.close()
    link.arm(on_done=late)

    assert calls == [-1, -1] and value == [None] and late == [-1]


def test_given_statustexts_then_the_autopilot_gets_them_long_ones_in_chunks(rig):
    ap, link = rig()
    long_text = "flowswarm: " + "x" * 89  # 100 bytes: two full chunks and an empty one

    link.send_statustext("flowswarm: obstacle sensor back", 6)
    link.send_statustext(long_text, 4)
    ap.pump(link, 0.1)

    texts = [m for m in ap.received if m.get_type() == "STATUSTEXT"]
    assert ap.statustexts[0] == "flowswarm: obstacle sensor back" and texts[0].id == 0
    assert [(m.severity, m.id, m.chunk_seq) for m in texts[1:]] == [(4, 1, 0), (4, 1, 1), (4, 1, 2)]
    assert "".join(ap.statustexts[1:]) == long_text


# --- parameter protocol -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "flavour, name, value, ptype, bytewise",
    [
        ("px4", "MIS_TAKEOFF_ALT", 7.3, REAL32, True),
        ("px4", "COM_OBL_RC_ACT", 4, INT32, True),
        ("ardupilot", "WPNAV_SPEED", 750.25, REAL32, False),
        ("ardupilot", "GUID_OPTIONS", 8, INT32, False),
    ],
)
def test_given_a_parameter_when_set_then_the_autopilot_holds_it_and_a_read_returns_it(
    rig, flavour, name, value, ptype, bytewise
):
    ap, link = rig(flavour)
    done, got = Calls(), Calls()

    link.set_param(name, value, done)
    assert ap.pump(link, 3.0, until=lambda: bool(done))
    link.get_param(name, got)
    assert ap.pump(link, 3.0, until=lambda: bool(got))

    assert done == [True]
    kinds = [m.get_type() for m in ap.received if m.get_type().startswith("PARAM_")]
    assert kinds[:2] == ["PARAM_REQUEST_READ", "PARAM_SET"]  # the type is read first
    wire = ap.param_sets[-1][1]
    assert struct.pack("<f", wire) == struct.pack("<f", encode_param_value(value, ptype, bytewise))
    if ptype == INT32:
        assert ap.param(name) == value and got == [value] and type(got[0]) is int
        assert (wire == float(value)) is (not bytewise)  # PX4: the int's bytes, not its value
    else:
        assert ap.param(name) == f32(value) and got == [f32(value)]
    assert link.param_types[name] == ptype


@pytest.mark.parametrize("ptype", [1, 2, 3, 4, 5, 6])
@pytest.mark.parametrize("bytewise", [True, False])
def test_given_each_integer_type_then_its_extremes_round_trip_in_both_encodings(ptype, bytewise):
    fmt = {1: "B", 2: "b", 3: "H", 4: "h", 5: "I", 6: "i"}[ptype]
    bits = 8 * struct.calcsize(fmt)
    lo, hi = (-(2 ** (bits - 1)), 2 ** (bits - 1) - 1) if fmt.islower() else (0, 2**bits - 1)
    for value in (lo, -1 if lo else 1, 0, 1, 1000 % (hi + 1), hi):
        encoded = encode_param_value(value, ptype, bytewise)
        # C-cast carries a float32: exact up to 2^24, rounded above (as ArduPilot stores it)
        expected = value if bytewise else int(f32(float(value)))
        assert decode_param_value(encoded, ptype, bytewise) == expected
    with pytest.raises(ValueError):
        encode_param_value(hi + 1, ptype, bytewise)
    with pytest.raises(ValueError):
        encode_param_value(0.5, ptype, bytewise)


def test_given_an_int32_whose_bytes_are_a_signalling_nan_then_it_is_refused_not_corrupted():
    assert decode_param_value(encode_param_value(-4194303, INT32, True), INT32, True) == -4194303
    with pytest.raises(ValueError):
        encode_param_value(-8388607, INT32, True)  # 0xFF800001: Python would quiet the NaN


def test_given_an_unknown_parameter_then_get_gives_none_and_set_false_after_the_retries(rig):
    ap, link = rig(retries=2, ack_timeout_s=0.5)
    got, done = Calls(), Calls()

    link.get_param("NO_SUCH_PARAM", got)
    link.set_param("NO_SUCH_PARAM", 1.0, done)
    assert ap.pump(link, 5.0, until=lambda: bool(got and done))

    assert got == [None] and done == [False]
    reads = [m for m in ap.received if m.get_type() == "PARAM_REQUEST_READ"]
    assert len(reads) == 6  # 3 tries of the read, 3 of the set's read
    assert link.rejected["param_timeout"] == 2


def test_given_guid_options_when_setting_a_bit_then_the_others_are_kept(rig):
    ap, link = rig("ardupilot")
    ap.params["GUID_OPTIONS"][1] = 0b0001
    first, again, real = Calls(), Calls(), Calls()

    link.set_param_bits("GUID_OPTIONS", 1 << 3, first)
    assert ap.pump(link, 3.0, until=lambda: bool(first))
    writes = len(ap.param_sets)
    link.set_param_bits("GUID_OPTIONS", 1 << 3, again)
    link.set_param_bits("WPNAV_SPEED", 1, real)
    assert ap.pump(link, 3.0, until=lambda: bool(again and real))

    assert first == [True] and ap.param("GUID_OPTIONS") == 0b1001
    assert again == [True] and len(ap.param_sets) == writes  # already set: no write
    assert real == [False]  # not an integer parameter


# --- take-off ---------------------------------------------------------------------------------
def test_given_px4_when_taking_off_then_mis_takeoff_alt_is_set_before_nav_takeoff(rig):
    ap, link = rig("px4")
    link.set_message_interval(32, 50.0)
    armed, took = Calls(), Calls()
    link.arm(on_done=armed)
    assert ap.pump(link, 2.0, until=lambda: bool(armed))

    link.takeoff(12.0, on_done=took)
    assert link.busy(TAKEOFF)
    assert ap.pump(link, 3.0, until=lambda: bool(took))

    assert took == [0] and ap.param("MIS_TAKEOFF_ALT") == 12.0
    order = [
        m.get_type()
        for m in ap.received
        if (m.get_type() == "PARAM_SET" and m.param_id == "MIS_TAKEOFF_ALT")
        or (m.get_type() == "COMMAND_LONG" and m.command == TAKEOFF)
    ]
    assert order == ["PARAM_SET", "COMMAND_LONG"]
    assert math.isnan(commands_of(ap, TAKEOFF)[0].params[6])  # NaN: PX4 takes MIS_TAKEOFF_ALT
    assert ap.pump(link, 10.0, until=lambda: ap.mode == "AUTO.LOITER")
    ap.pump(link, 0.1)
    assert link.state.position_m[2] == pytest.approx(12.0, abs=0.05)  # ENU up


def test_given_px4_without_mis_takeoff_alt_then_takeoff_fails_without_nav_takeoff(rig):
    ap, link = rig("px4", retries=1, ack_timeout_s=0.5)
    del ap.params["MIS_TAKEOFF_ALT"]
    took = Calls()

    link.takeoff(12.0, on_done=took)
    assert ap.pump(link, 3.0, until=lambda: bool(took))

    assert took == [-1] and not commands_of(ap, TAKEOFF) and not link.busy(TAKEOFF)


def test_given_ardupilot_when_taking_off_then_param7_is_the_relative_altitude(rig):
    ap, link = rig("ardupilot")
    guided, armed, took = Calls(), Calls(), Calls()
    link.set_offboard(on_done=guided)
    link.arm(on_done=armed)
    assert ap.pump(link, 2.0, until=lambda: bool(guided and armed))

    link.takeoff(8.0, on_done=took)
    assert ap.pump(link, 2.0, until=lambda: bool(took))

    assert (guided, armed, took) == ([0], [0], [0])
    assert commands_of(ap, TAKEOFF)[0].params[6] == 8.0 and not ap.param_sets
    assert ap.pump(link, 10.0, until=lambda: ap.position_ned_m[2] <= -8.0 + 1e-6)


# --- tlog -------------------------------------------------------------------------------------
def test_given_a_tlog_then_it_is_flushed_while_open_and_appended_across_links(rig, tmp_path):
    path = tmp_path / "vehicle_0.tlog"
    ap, link = rig(tlog_path=path)
    done = Calls()
    link.arm(on_done=done)
    assert ap.pump(link, 1.0, until=lambda: bool(done))
    ap.pump(link, 1.0)
    assert path.stat().st_size > 0  # flushed while the link is open
    link.close()
    first = path.read_bytes()

    again = AutopilotLink(ap.connection, ap.system_id, clock=ap.clock, tlog_path=path)
    assert ap.handshake(again)
    again.disarm(on_done=done)
    assert ap.pump(again, 1.0, until=lambda: len(done) == 2)
    again.close()

    data = path.read_bytes()
    assert len(data) > len(first) and data.startswith(first)
    log = mavutil.mavlink_connection(str(path))
    commands = []
    while (msg := log.recv_match(type="COMMAND_LONG")) is not None:
        commands.append(int(msg.param1))
    log.close()
    assert commands == [1, 0]  # the arm of the first link, the disarm of the second


# --- the scripted autopilot itself (what the app's tests rely on) ------------------------------
def fly(ap: ScriptedAutopilot, link: AutopilotLink, seconds: float, target, dt: float = 0.02):
    """Hold ``target`` (ENU) with a position setpoint every step for ``seconds``."""
    for _ in range(round(seconds / dt)):
        link.send_position_hold(np.asarray(target, dtype=float), 0.0)
        link.poll(0.0)
        ap.step(dt)


def test_given_px4_offboard_setpoints_then_the_vehicle_follows_them_and_holds_when_they_stop(rig):
    ap, link = rig("px4")
    link.set_message_interval(32, 50.0)
    target = [3.0, -2.0, 5.0]
    offboard, armed = Calls(), Calls()
    link.arm(on_done=armed)  # POSCTL: armable
    fly(ap, link, 0.2, target)
    link.set_offboard(on_done=offboard)  # armed: accepted only with fresh setpoints

    fly(ap, link, 6.0, target)
    assert (armed, offboard) == ([0], [0]) and link.in_offboard
    np.testing.assert_allclose(link.state.position_m, target, atol=0.05)
    np.testing.assert_allclose(ap.position_enu_m, target, atol=0.05)

    ap.pump(link, 0.9)  # no setpoints, but not yet for COM_OF_LOSS_T (1 s)
    assert ap.mode == "OFFBOARD"
    ap.pump(link, 0.2)
    assert ap.mode == "AUTO.LOITER"  # PX4's offboard-loss failsafe: Hold
    assert ap.pump(link, 1.5, until=lambda: not link.in_offboard)  # the next HEARTBEAT

    refused = Calls()
    link.set_offboard(on_done=refused)
    ap.pump(link, 0.2, until=lambda: bool(refused))
    assert refused == [MAV.MAV_RESULT_TEMPORARILY_REJECTED]


def test_given_frozen_telemetry_then_positions_stop_while_heartbeats_go_on(rig):
    ap, link = rig("px4")
    link.set_message_interval(32, 50.0)
    ap.pump(link, 0.5)
    ap.freeze_telemetry(True)
    ap.pump(link, 0.1)
    frozen_at = link.state.position_time_s

    ap.pump(link, 2.5)
    assert link.state.position_time_s == frozen_at and link.link_ok
    ap.freeze_telemetry(False)
    ap.pump(link, 0.1)
    assert link.state.position_time_s > frozen_at


def test_given_silence_then_the_link_is_lost_and_comes_back(rig):
    ap, link = rig("px4")
    ap.silence(True)
    ap.pump(link, link.link_timeout_s + 1.5)
    assert not link.link_ok and link.lost_links == 1

    ap.silence(False)
    link.send_heartbeat()
    assert ap.pump(link, 2.0, until=lambda: link.link_ok)


@pytest.mark.parametrize(
    "flavour, mode, custom_mode",
    [("px4", "AUTO.LAND", (4 << 16) | (6 << 24)), ("ardupilot", "BRAKE", 17)],
)
def test_given_a_pilot_mode_change_then_the_heartbeat_carries_it(rig, flavour, mode, custom_mode):
    ap, link = rig(flavour)

    ap.pilot_set_mode(mode)
    assert ap.pump(link, 1.5, until=lambda: link.state.custom_mode == custom_mode)
    assert ap.custom_mode == custom_mode and not link.in_offboard

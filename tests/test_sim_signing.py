"""MAVLink 2 signing on the simulator's links and the companion's autopilot link
(companion/mavsign.py): forged and replayed commands are refused, a signed stream flies, a
wrong key hears nothing, SETUP_SIGNING turns it on and off."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import common as mav2
from test_sim_endpoint import ACCEPTED, Vehicle
from test_sim_server import scenario

from companion import mavsign
from companion.autopilot import AutopilotLink
from companion.frames import MapProjection
from flowswarm_lab.ports import free_udp_port
from sim_bridge.server import DEFAULT_HOME, ServerConfig, SimServer

KEY = bytes(range(100, 132))
ARM, DO_SET_MODE = 400, 176


def command_frame(client, command, *params) -> bytes:
    p = list(params) + [math.nan] * (7 - len(params))
    return bytes(client.command_long_encode(1, 1, command, 0, *p).pack(client))


def acks(v, mark):
    return [m for m in v.link.sent[mark:] if m.get_type() == "COMMAND_ACK"]


def test_a_forged_unsigned_arm_or_mode_change_is_refused_and_a_signed_one_obeyed():
    # given a PX4 vehicle whose links sign with KEY
    v = Vehicle(signing_key=KEY)
    v.run(0.2)
    forger = mav2.MAVLink(None, 255, 190)
    # when an unsigned COMMAND_LONG arms it, or switches it to LAND, nothing happens
    mark = len(v.link.sent)
    v.link._handle_bytes(command_frame(forger, ARM, 1))
    v.link._handle_bytes(command_frame(forger, DO_SET_MODE, 1, 4, 6))
    v.run(0.1)
    assert not v.cmd.armed and acks(v, mark) == []
    assert v.link.rejected["signing_unsigned"] == 2
    # and one signed with another key neither
    other = mav2.MAVLink(None, 255, 190)
    mavsign.configure_sender(other, bytes(32 * [9]), 0, lambda: 1.8e9)
    v.link._handle_bytes(command_frame(other, ARM, 1))
    assert not v.cmd.armed and v.link.rejected["signing_bad_signature"] == 1
    # when the ground station signs with KEY, it is obeyed
    gcs = mav2.MAVLink(None, 255, 190)
    mavsign.configure_sender(gcs, KEY, 0, __import__("time").time)
    arm = command_frame(gcs, ARM, 1)
    v.link._handle_bytes(arm)
    v.link.flush()
    assert v.cmd.armed and [a.result for a in acks(v, mark)] == [ACCEPTED]
    v.link._handle_bytes(command_frame(gcs, ARM, 0))  # disarm
    assert not v.cmd.armed
    # and a replay of its signed arm is refused
    v.link._handle_bytes(arm)
    assert not v.cmd.armed and v.link.rejected["signing_replayed"] == 1


def test_everything_the_vehicle_sends_is_signed_hand_built_frames_too():
    v = Vehicle(signing_key=KEY)
    gcs = mav2.MAVLink(None, 255, 190)
    mavsign.configure_sender(gcs, KEY, 0, __import__("time").time)
    v.link._handle_bytes(command_frame(gcs, 519))  # MAV_CMD_REQUEST_PROTOCOL_VERSION
    v.run(1.0)
    check = mavsign.Verifier(KEY)
    ids = {int.from_bytes(m.get_msgbuf()[7:10], "little") for m in v.link.sent}
    assert {0, 32, 300} <= ids  # HEARTBEAT, LOCAL_POSITION_NED, PROTOCOL_VERSION (by hand)
    assert all(check.check(m.get_msgbuf()) is None for m in v.link.sent), check.rejected


def test_radio_status_is_taken_unsigned_as_px4_and_ardupilot_do():
    for flavour in ("px4", "ardupilot"):
        v = Vehicle(flavour, signing_key=KEY)
        plain = mav2.MAVLink(None, 51, 68)
        v.link._handle_bytes(bytes(plain.radio_status_encode(1, 2, 3, 4, 5, 6, 7).pack(plain)))
        assert v.ep.verifier.accepted_unsigned == 1 and not v.link.rejected


def test_setup_signing_turns_signing_on_and_a_signed_zero_key_off():
    # given a vehicle without a key: SETUP_SIGNING (unsigned: nothing is signed yet) sets one
    v = Vehicle("ardupilot")
    gcs = mav2.MAVLink(None, 255, 190)
    v.link._handle_bytes(bytes(gcs.setup_signing_encode(1, 1, list(KEY), 0).pack(gcs)))
    assert v.ep.verifier.on
    v.link._handle_bytes(command_frame(gcs, ARM, 1))
    assert v.link.rejected["signing_unsigned"] == 1
    # when the GCS signs with the new key, an all-zero key turns signing off
    mavsign.configure_sender(gcs, KEY, 0, __import__("time").time)
    v.link._handle_bytes(bytes(gcs.setup_signing_encode(1, 1, [0] * 32, 0).pack(gcs)))
    assert not v.ep.verifier.on


@pytest.fixture
def signed_sim():
    port = free_udp_port()
    sc = scenario([], [[0.0, 0.0, 0.0]])
    srv = SimServer(
        ServerConfig(scenario=sc, base_port=port, api_local_port_base=0, gcs_port=0,
                     speed=0, status_period_s=0, signing_key=KEY)
    )  # fmt: skip
    links = []

    def link(key):
        lk = AutopilotLink(f"udpin:127.0.0.1:{port}", target_system=1,
                           swarm_origin=MapProjection(*DEFAULT_HOME), signing_key=key)  # fmt: skip
        links.append(lk)
        return lk

    try:
        yield srv, link
    finally:
        for lk in links:
            lk.close()
        srv.close(write=False)


def fly(srv, link, seconds):
    for _ in range(int(round(seconds / srv.chunk_s))):
        srv.step()
        link.send_heartbeat()
        link.poll(0.0)


def test_a_signed_companion_link_flies_and_a_wrong_key_hears_nothing(signed_sim):
    srv, make = signed_sim
    good = make(KEY)
    fly(srv, good, 2.0)
    assert good.link_ok and good.state.valid
    assert not any(k.startswith("signing") for k in good.rejected), good.rejected
    ep = srv.endpoints[0]
    assert sum(lk.stats["rx_heartbeats"] for lk in ep.links) > 50  # its signed frames count
    assert not any(k.startswith("signing") for lk in ep.links for k in lk.rejected)
    good.close()
    wrong = make(bytes(32 * [3]))
    fly(srv, wrong, 1.5)
    assert not wrong.state.valid
    assert wrong.rejected.get("signing_bad_signature", 0) > 20
    assert sum(lk.rejected["signing_bad_signature"] for lk in ep.links) > 20

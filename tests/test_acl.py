"""Zenoh access control on the swarm bus (companion/acl.py), with the credentials
``flowswarm credentials`` makes (flowswarm_lab/credentials.py): mutual TLS on loopback, the
subjects keyed on each certificate's common name. A participant holding vehicle 3's
certificate publishes as vehicle 5 and as a perception source: nobody sees it; its own state
and the ground's perception get through. Through a router, and in a peer mesh."""

from __future__ import annotations

import time

import numpy as np
import pytest
from zenoh_helpers import wait_until

from companion import wire
from companion.acl import swarm_access_control, vehicle_cn
from companion.wire import DetectionBatch, VehicleState
from flowswarm_lab.credentials import make_credentials, swarm_names

SWARM = "test"
N = 6


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    return make_credentials(tmp_path_factory.mktemp("creds"), swarm_names(N))


def tls(creds, name):
    return dict(creds[name], tls_mutual=True)


def batch(source):
    return DetectionBatch(source, time.time(), [1], [[1.0, 2.0, 3.0]], [[1.0] * 3], [[1, 0, 0, 0]])


def state(vid, seq):
    return VehicleState(vid, seq, time.time(), (1.0, 2.0, 3.0), (0.0, 0.0, 0.0))


def watch(bus):
    got = {"states": [], "detections": [], "perception": []}
    bus.subscribe_states(lambda s: got["states"].append(s.vehicle_id))
    bus.subscribe_detections(lambda b: got["detections"].append(b.vehicle_id))
    bus.subscribe_detections(lambda b: got["perception"].append(b.vehicle_id), perception=True)
    return got


def attack(intruder, ground, got):
    """Vehicle 3's certificate publishes its own state (allowed), a state and a sensor batch
    as vehicle 5 and a perception batch (not allowed: raw puts on its session, as a
    compromised companion would); the ground publishes perception."""
    raw = intruder.session
    seq = [0]

    def step():
        seq[0] += 1
        intruder.publish_state(state(3, seq[0]))
        raw.put(wire.state_key(SWARM, 5), wire.encode_state(state(5, seq[0])))
        raw.put(wire.detections_key(SWARM, 5), wire.encode_detections(batch(5)))
        raw.put(wire.perception_key(SWARM, 7), wire.encode_detections(batch(7)))
        ground.publish_detections(batch(9), perception=True)
        return 3 in got["states"] and 9 in got["perception"]

    assert wait_until(step, 5.0, 0.02), got
    for _ in range(20):  # more of the forgeries, after the genuine traffic flowed
        step()
        time.sleep(0.01)
    time.sleep(0.2)
    assert 5 not in got["states"], got
    assert got["detections"] == [], got
    assert set(got["perception"]) == {9}, got


def test_through_a_router_with_access_control(bus_factory, creds):
    acl = swarm_access_control(SWARM, N)
    router = bus_factory.bus(None, mode="router", proto="tls", access_control=acl,
                             **tls(creds, "simulator"))  # fmt: skip
    victim = bus_factory.bus(1, mode="client", connect=[router.endpoint], **tls(creds, "vehicle-1"))
    intruder = bus_factory.bus(3, mode="client", connect=[router.endpoint],
                               **tls(creds, vehicle_cn(3)))  # fmt: skip
    ground = bus_factory.bus(None, mode="client", connect=[router.endpoint],
                             **tls(creds, "ground"))  # fmt: skip
    got = watch(victim)
    attack(intruder, ground, got)


def test_in_a_peer_mesh_every_peer_applies_it(bus_factory, creds):
    acl = swarm_access_control(SWARM, N)
    victim = bus_factory.bus(5, proto="tls", access_control=acl, **tls(creds, vehicle_cn(5)))
    intruder = bus_factory.bus(3, connect=[victim.endpoint], proto="tls", access_control=acl,
                               **tls(creds, vehicle_cn(3)))  # fmt: skip
    ground = bus_factory.bus(None, connect=[victim.endpoint], proto="tls", access_control=acl,
                             **tls(creds, "ground"))  # fmt: skip
    got = watch(victim)
    attack(intruder, ground, got)
    assert victim.rejected["own_id"] == 0  # dropped by the network, before the bus saw it


def test_without_access_control_the_forgery_gets_through(bus_factory, creds):
    """The same attack on a mesh with TLS but no access control: vehicle 5's state from
    vehicle 3's session reaches vehicle 1 (the test above has teeth)."""
    victim = bus_factory.bus(1, proto="tls", **tls(creds, vehicle_cn(1)))
    intruder = bus_factory.bus(3, connect=[victim.endpoint], proto="tls",
                               **tls(creds, vehicle_cn(3)))  # fmt: skip
    got = watch(victim)
    seq = [0]

    def step():
        seq[0] += 1
        intruder.session.put(wire.state_key(SWARM, 5), wire.encode_state(state(5, seq[0])))
        return 5 in got["states"]

    assert wait_until(step, 5.0, 0.02)


def test_the_access_control_names_every_vehicle_once():
    acl = swarm_access_control("s", 3)
    assert acl["default_permission"] == "deny" and acl["enabled"]
    cns = [c for s in acl["subjects"] for c in s["cert_common_names"]]
    assert sorted(cns) == sorted(swarm_names(3)) and len(set(cns)) == len(cns)
    own = {r["id"]: r["key_exprs"] for r in acl["rules"]}
    assert own["own-2"] == ["flowswarm/s/vehicle/2/**"]
    assert own["alive-2"] == ["flowswarm/s/alive/2"]
    ids = [r["id"] for r in acl["rules"]]
    for p in acl["policies"]:
        assert set(p["rules"]) <= set(ids)
    assert np.all([len(p["subjects"]) == 1 for p in acl["policies"]])

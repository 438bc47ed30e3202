"""Swarm bus over REAL Zenoh sessions on loopback (multicast off, explicit endpoints, free ports):
config keys, state exchange, gossip, a subprocess peer and its SIGKILL, staleness, garbled input,
detections, client mode through an in-process router, TLS. Every test leaves no session open and
no child process behind (checked by an autouse fixture).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh
from zenoh_helpers import (
    REPO_ROOT,
    PeerProcess,
    child_pids,
    free_tcp_port,
    loopback_endpoint,
    wait_matching,
    wait_until,
)

from companion import bus as bus_mod
from companion import wire
from companion.bus import BusConfig, SwarmBus
from companion.records import SampledCpu
from companion.wire import DetectionBatch, Health, Mode, VehicleState, WireError

SWARM = "test"


@pytest.fixture(autouse=True)
def no_leaks():
    """After the test (and after bus_factory closed its buses): no session, no child."""
    yield
    assert bus_mod.open_sessions_count() == 0, "a zenoh session was left open"
    assert child_pids() == [], "a child process was left running"


def make_state(vid: int, seq: int = 0, send_time_s: float | None = None, **kw) -> VehicleState:
    return VehicleState(
        vehicle_id=vid,
        seq=seq,
        send_time_s=time.time() if send_time_s is None else send_time_s,
        position_enu_m=(float(vid), 1.0, 10.0),
        velocity_enu_mps=(0.5, 0.0, 0.0),
        mode=Mode.OFFBOARD,
        health=Health.LINK_OK | Health.IN_AIR,
        **kw,
    )


def publish_until(pub: SwarmBus, sub: SwarmBus, vid: int, timeout_s: float = 3.0) -> bool:
    """Publish fresh states of ``vid`` on ``pub`` until ``sub``'s snapshot holds ``vid``
    (discovery and subscription propagation take a few ms to a few hundred ms)."""
    seq = [0]

    def step():
        pub.publish_state(make_state(vid, seq[0]))
        seq[0] += 1
        return vid in sub.peers_snapshot()

    return bool(wait_until(step, timeout_s, period_s=0.02))


# ----------------------------------------------------------------------------- config
def get(cfg: zenoh.Config, key: str):
    """A config value (``get_json`` returns JSON text)."""
    return json.loads(cfg.get_json(key))


def test_config_builds_the_documented_zenoh_keys():
    cfg = BusConfig(swarm=SWARM, listen=["tcp/127.0.0.1:7000"], connect=["tcp/127.0.0.1:7001"])
    z = cfg.to_zenoh_config()
    assert get(z, "mode") == "peer"
    assert get(z, "listen/endpoints") == ["tcp/127.0.0.1:7000"]
    assert get(z, "connect/endpoints") == ["tcp/127.0.0.1:7001"]
    assert get(z, "scouting/multicast/enabled") is False
    assert get(z, "scouting/gossip/enabled") is True
    assert get(z, "scouting/delay") == 0
    assert get(z, "transport/link/tx/lease") == 1000
    assert get(z, "connect/retry")["period_init_ms"] == 100
    client = BusConfig(swarm=SWARM, mode="client", connect=["tcp/127.0.0.1:7001"]).to_zenoh_config()
    assert get(client, "mode") == "client"
    assert get(client, "connect/timeout_ms") == -1
    assert get(client, "connect/exit_on_failure") is False
    tls = BusConfig(
        swarm=SWARM, tls_root_ca="/ca.pem", tls_cert="/n.pem", tls_key="/n.key", tls_mutual=True
    ).to_zenoh_config()
    assert get(tls, "transport/link/tls/root_ca_certificate") == "/ca.pem"
    assert get(tls, "transport/link/tls/connect_certificate") == "/n.pem"
    assert get(tls, "transport/link/tls/listen_private_key") == "/n.key"
    assert get(tls, "transport/link/tls/enable_mtls") is True


def test_config_rejects_bad_keys_and_values():
    with pytest.raises(zenoh.ZError):
        BusConfig(swarm=SWARM, extra={"transport/link/tx/no_such_key": "1"}).to_zenoh_config()
    with pytest.raises(zenoh.ZError):
        BusConfig(swarm=SWARM, extra={"connect/retry/period_init_ms": "1"}).to_zenoh_config()
    with pytest.raises(ValueError):
        BusConfig(swarm=SWARM, mode="bogus")
    with pytest.raises(ValueError):
        BusConfig(swarm=SWARM, mode="client", listen=["tcp/127.0.0.1:7000"])
    with pytest.raises(ValueError):
        BusConfig(swarm=SWARM, mode="client")  # nowhere to connect
    with pytest.raises(ValueError):
        BusConfig(swarm=SWARM, tls_cert="/n.pem")  # key missing
    with pytest.raises(WireError):
        BusConfig(swarm="a/b")


def test_listen_port_in_use_raises_zerror(bus_factory):
    a = bus_factory.bus(1)
    with pytest.raises(zenoh.ZError):
        SwarmBus(BusConfig(swarm=SWARM, listen=[a.endpoint]), 2)
    assert bus_mod.open_sessions_count() == 1  # the failed open left nothing registered


# ----------------------------------------------------------------------------- peers in-process
def test_two_buses_exchange_states(bus_factory):
    a = bus_factory.bus(1)
    b = bus_factory.bus(2, connect=[a.endpoint])
    seen: list[VehicleState] = []
    a.subscribe_states(seen.append)
    b.subscribe_states()
    assert publish_until(b, a, 2) and publish_until(a, b, 1)
    state_b = a.peers_snapshot()[2]
    assert state_b.position_enu_m == (2.0, 1.0, 10.0) and state_b.mode == Mode.OFFBOARD
    assert 1 not in a.peers_snapshot() and 2 not in b.peers_snapshot()  # own id never listed
    assert seen and all(s.vehicle_id == 2 for s in seen)
    assert sum(a.rejected.values()) == 0 and sum(b.rejected.values()) == 0
    b.close()
    b.close()  # idempotent
    with pytest.raises(RuntimeError):
        b.publish_state(make_state(2))
    with pytest.raises(ValueError):
        a.publish_state(make_state(5))  # not this bus's vehicle


def test_a_takeoff_point_is_latched_first_come_and_a_changed_one_is_refused(bus_factory):
    # given two buses, one following the swarm's take-off points
    a = bus_factory.bus(1)
    b = bus_factory.bus(2, connect=[a.endpoint])
    a.subscribe_takeoffs()
    first = wire.TakeoffPoint(2, 100.0, (3.0, -1.0, 0.0))

    def heard() -> bool:
        b.publish_takeoff(first)  # (repeated, as a companion does)
        return 2 in a.takeoff_points()

    # when vehicle 2 publishes its point, then another one
    assert wait_until(heard, 3.0, period_s=0.02)
    b.publish_takeoff(wire.TakeoffPoint(2, 101.0, (9.0, 9.0, 0.0)))
    assert wait_until(lambda: a.rejected["takeoff_changed"] == 1, 3.0, period_s=0.02)
    # then the first is kept; its repeats are taken, a point of another vehicle is refused
    assert a.takeoff_points() == {2: first} and a.received["takeoff"] >= 1
    with pytest.raises(ValueError):
        b.publish_takeoff(wire.TakeoffPoint(5, 100.0, (0.0, 0.0, 0.0)))


def test_gossip_completes_the_mesh_from_one_seed(bus_factory):
    seed = bus_factory.bus(1)
    b = bus_factory.bus(2, connect=[seed.endpoint])
    c = bus_factory.bus(3, connect=[seed.endpoint])  # knows only the seed
    for x in (seed, b, c):
        x.subscribe_states()
    assert publish_until(b, c, 2)
    assert publish_until(c, b, 3)
    assert str(b.session.zid()) in {str(z) for z in c.session.info.peers_zid()}  # a direct link


def test_liveliness_join_and_leave_in_process(bus_factory):
    a = bus_factory.bus(1)
    a.declare_alive()
    joined, left = [], []
    a.subscribe_states()
    a.subscribe_liveliness(joined.append, left.append)
    b = bus_factory.bus(2, connect=[a.endpoint])
    b.declare_alive()
    b.declare_alive()  # idempotent
    assert wait_until(lambda: 2 in joined) and a.alive_peers() == {2}
    assert publish_until(b, a, 2)
    late = bus_factory.bus(3, connect=[a.endpoint])
    seen_by_late: list[int] = []
    late.subscribe_liveliness(seen_by_late.append)  # history=True: peers already alive
    assert wait_until(lambda: {1, 2} <= set(seen_by_late))
    b.close()
    assert wait_until(lambda: 2 in left, 1.0)
    assert 2 not in a.peers_snapshot() and a.alive_peers() == set()  # dropped at once
    assert 1 not in joined  # own token ignored


# ----------------------------------------------------------------------------- staleness
def test_stale_states_are_dropped_at_read_time(bus_factory):
    a = bus_factory.bus(1)
    b = bus_factory.bus(2, connect=[a.endpoint])
    a.subscribe_states()
    assert publish_until(b, a, 2)
    t = time.time()
    b.publish_state(make_state(2, 10_000, send_time_s=t - 0.6))
    assert wait_until(lambda: a.received["state"] and a.peers_snapshot().get(2) is None)
    assert a.peers_snapshot(now_s=t - 0.2)[2].seq == 10_000  # 0.4 s old then: still fresh
    b.publish_state(make_state(2, 10_001, send_time_s=t))
    assert wait_until(lambda: a.peers_snapshot().get(2) is not None)
    assert a.peers_snapshot(now_s=t + 0.49)[2].seq == 10_001
    assert 2 not in a.peers_snapshot(now_s=t + 0.51)


def test_receive_age_guards_against_a_clock_running_ahead(bus_factory):
    """A sender 0.4 s ahead (within max_future_s 0.5; 100 s ahead is rejected as ``future``,
    see below): its send-time age stays negative, so the receive age alone expires it."""
    a = bus_factory.bus(1, max_age_s=0.2)
    b = bus_factory.bus(2, connect=[a.endpoint])
    a.subscribe_states()
    assert publish_until(b, a, 2)
    b.publish_state(make_state(2, 10_000, send_time_s=time.time() + 0.4))  # sender 0.4 s ahead
    assert wait_until(lambda: (s := a.peers_snapshot().get(2)) is not None and s.seq == 10_000)
    assert wait_until(lambda: 2 not in a.peers_snapshot(), 1.0)  # silent for 0.2 s: gone


# ----------------------------------------------------------------------------- bad input
def test_garbled_and_foreign_messages_are_counted_not_raised(bus_factory):
    a = bus_factory.bus(1)
    a.subscribe_states()
    b = bus_factory.bus(2, connect=[a.endpoint])
    assert publish_until(b, a, 2)
    raw = bus_factory.raw_session(connect=(a.endpoint,))
    assert wait_matching(raw, wire.state_key(SWARM, 9))
    good = wire.encode_state(make_state(9, 0))
    raw.put(wire.state_key(SWARM, 9), b"\x00garbage")  # magic
    raw.put(wire.state_key(SWARM, 9), good[:50])  # short
    raw.put(wire.state_key(SWARM, 9), good + b"x")  # length
    raw.put(wire.state_key(SWARM, 9), b"")  # short
    raw.put("flowswarm/test/vehicle/abc/state", good)  # bad_key
    raw.put(wire.state_key(SWARM, 8), good)  # id_mismatch
    raw.put(wire.state_key(SWARM, 1), wire.encode_state(make_state(1)))  # own_id
    raw.delete(wire.state_key(SWARM, 9))  # bad_kind
    want = {
        "magic": 1,
        "short": 2,
        "length": 1,
        "bad_key": 1,
        "id_mismatch": 1,
        "own_id": 1,
        "bad_kind": 1,
    }
    assert wait_until(lambda: all(a.rejected[k] >= n for k, n in want.items()))
    raw.put(wire.state_key(SWARM, 9), good)  # the subscription still works
    assert wait_until(lambda: 9 in a.peers_snapshot())
    raw.put(wire.state_key(SWARM, 9), good)  # the same state again: neither newer
    assert wait_until(lambda: a.rejected["out_of_order"] == 1)
    assert {k: v for k, v in a.rejected.items() if v} == {**want, "out_of_order": 1}


def test_a_raising_callback_is_counted_and_the_subscription_survives(bus_factory):
    a = bus_factory.bus(1)
    calls = []

    def bad_callback(state):
        calls.append(state.seq)
        raise RuntimeError("user bug")

    a.subscribe_states(bad_callback)
    b = bus_factory.bus(2, connect=[a.endpoint])
    assert publish_until(b, a, 2)
    n = len(calls)
    b.publish_state(make_state(2, 500))
    assert wait_until(lambda: len(calls) > n and a.peers_snapshot()[2].seq == 500)
    assert a.rejected["callback_error"] == len(calls)


# ----------------------------------------------------------------------------- detections
def test_detections_from_the_simulator_reach_the_vehicle(bus_factory):
    vehicle = bus_factory.bus(1)
    sim = bus_factory.bus(None, connect=[vehicle.endpoint])  # observer: the simulator bridge
    mine: list[DetectionBatch] = []
    everyone: list[DetectionBatch] = []
    vehicle.subscribe_detections(mine.append, vehicle_id=1)
    vehicle.subscribe_detections(everyone.append)
    batch1 = DetectionBatch(
        vehicle_id=1,
        t_s=3.5,
        ids=[4, -1],
        position_enu_m=[[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]],
        semi_axes_m=[[1.0, 1.0, 1.0], [2.0, 1.0, 0.5]],
        quat_wxyz=[[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]],
    )
    batch2 = DetectionBatch(2, 3.5, [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))

    def step():
        sim.publish_detections(batch1)
        sim.publish_detections(batch2)
        return mine and any(b.vehicle_id == 2 for b in everyone)

    assert wait_until(step, 3.0, 0.02)
    assert mine[0] == batch1 and all(b.vehicle_id == 1 for b in mine)
    raw = bus_factory.raw_session(connect=(vehicle.endpoint,))
    assert wait_matching(raw, wire.detections_key(SWARM, 1))
    raw.put(wire.detections_key(SWARM, 2), wire.encode_detections(batch1))  # id_mismatch
    raw.put(wire.detections_key(SWARM, 1), b"\x44\x01\x00")  # short
    assert wait_until(lambda: vehicle.rejected["id_mismatch"] and vehicle.rejected["short"] >= 2)


def test_unwanted_sensors_are_skipped_before_decoding(bus_factory):
    """Given a subscriber that wants sensor 1 only, when sensors 1 and 2 publish (sensor 2's
    payload is not even a valid batch), then only 1's batches arrive, 2's are counted as
    skipped, none as rejected, and the decoding CPU is accounted."""
    vehicle = bus_factory.bus(1)
    vehicle._detections_cpu = SampledCpu(every=1)  # (every batch timed: a few batches here)
    sim = bus_factory.bus(None, connect=[vehicle.endpoint])
    got: list[DetectionBatch] = []
    vehicle.subscribe_detections(got.append, wanted=lambda vid: vid == 1)
    batch = DetectionBatch(1, 3.5, [4], [[1.0, 2.0, 3.0]], [[1.0, 1.0, 1.0]], [[1.0, 0, 0, 0]])
    raw = bus_factory.raw_session(connect=(vehicle.endpoint,))
    assert wait_matching(raw, wire.detections_key(SWARM, 2))

    def step():
        sim.publish_detections(batch)
        raw.put(wire.detections_key(SWARM, 2), b"not a batch")
        return got and vehicle.received["detections_skipped"] >= 2

    assert wait_until(step, 3.0, 0.02)
    assert all(b == batch for b in got)
    assert vehicle.received["detections"] == len(got)
    assert sum(vehicle.rejected.values()) == 0
    assert vehicle.detections_cpu_s > 0.0


def test_empty_batches_of_unwanted_heartbeats_are_skipped_before_decoding(bus_factory):
    """Given a subscriber that wants only sensor 1's heartbeats, when sensors 1 and 2 publish
    empty batches and sensor 2 a batch with a detection, then 2's empty ones are skipped
    undecoded and counted, 1's and 2's detection arrive."""
    vehicle = bus_factory.bus(1)
    sim = bus_factory.bus(None, connect=[vehicle.endpoint])
    got: list[DetectionBatch] = []
    vehicle.subscribe_detections(got.append, empty_wanted=lambda vid: vid == 1)
    empty = [DetectionBatch(k, 3.5, [], np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 4)))
             for k in (1, 2)]  # fmt: skip
    seen = DetectionBatch(2, 3.5, [4], [[1.0, 2.0, 3.0]], [[1.0, 1.0, 1.0]], [[1.0, 0, 0, 0]])

    def step():
        for b in (*empty, seen):
            sim.publish_detections(b)
        kinds = {(b.vehicle_id, len(b)) for b in got}
        return kinds >= {(1, 0), (2, 1)} and vehicle.received["detections_skipped"] >= 1

    assert wait_until(step, 3.0, 0.02)
    assert (2, 0) not in {(b.vehicle_id, len(b)) for b in got}
    assert sum(vehicle.rejected.values()) == 0


# ----------------------------------------------------------------------------- other processes
def test_subprocess_peer_states_latency_and_sigkill(bus_factory):
    a = bus_factory.bus(1)
    a.declare_alive()
    left_at: list[float] = []
    latencies: list[float] = []
    a.subscribe_states(lambda s: latencies.append(time.time() - s.send_time_s))
    a.subscribe_liveliness(on_leave=lambda vid: left_at.append(time.monotonic()))
    with PeerProcess(
        "--swarm", SWARM, "--id", "5", "--connect", a.endpoint, "--listen", loopback_endpoint()
    ) as peer:
        peer.wait_ready()
        assert wait_until(lambda: 5 in a.alive_peers() and 5 in a.peers_snapshot(), 5.0)
        n0 = len(latencies)
        assert wait_until(lambda: len(latencies) >= n0 + 25, 3.0)  # 0.5 s at 50 Hz
        lat = np.array(latencies[n0:])
        assert np.median(lat) < 0.02 and lat.max() < 0.2, lat  # generous: loaded CI machines
        t_kill = time.monotonic()
        peer.kill()  # SIGKILL by pid, then reaped
        assert peer.reaped and peer.proc.returncode == -9
        assert wait_until(lambda: left_at, 1.0), "liveliness DELETE not seen within 1 s"
        assert left_at[0] - t_kill < 1.0
        assert 5 not in a.peers_snapshot() and 5 not in a.alive_peers()
    assert peer.reaped


def test_frozen_subprocess_peer_is_seen_gone_when_its_lease_expires(bus_factory):
    """SIGSTOP: the socket stays open, only the lease tells. The frozen peer's OWN lease counts
    (1000 ms default): measured 0.75-1.0 s on loopback (between lease - keep-alive and lease)."""
    a = bus_factory.bus(1)
    left_at: list[float] = []
    a.subscribe_states()
    a.subscribe_liveliness(on_leave=lambda vid: left_at.append(time.monotonic()))
    with PeerProcess(
        "--swarm", SWARM, "--id", "5", "--connect", a.endpoint, "--listen", loopback_endpoint()
    ) as peer:
        peer.wait_ready()
        assert wait_until(lambda: 5 in a.alive_peers() and 5 in a.peers_snapshot(), 5.0)
        t_stop = time.monotonic()
        os.kill(peer.pid, signal.SIGSTOP)
        assert wait_until(lambda: left_at, 2.0), "frozen peer never seen gone"
        assert 0.5 < left_at[0] - t_stop < 1.1, left_at[0] - t_stop
        assert 5 not in a.peers_snapshot()
    assert peer.reaped  # SIGKILL ends a stopped process too


def test_client_started_before_its_router_then_talks_through_it(bus_factory):
    router_endpoint = loopback_endpoint(free_tcp_port())
    with PeerProcess(
        "--swarm", SWARM, "--id", "6", "--mode", "client", "--connect", router_endpoint
    ) as peer:
        peer.wait_opening()
        time.sleep(0.3)  # the client is inside open(), retrying: no router yet
        assert peer.proc.poll() is None and not peer.ready
        router, _ = bus_factory.router(endpoint=router_endpoint)
        peer.wait_ready(10.0)  # its open() returned once the router answered
        a = bus_factory.bus(1, mode="client", connect=[router_endpoint])
        b = bus_factory.bus(2, mode="client", connect=[router_endpoint])
        b.declare_alive()
        joined: list[int] = []
        a.subscribe_states()
        b.subscribe_states()
        a.subscribe_liveliness(joined.append)
        assert wait_until(lambda: 6 in a.peers_snapshot(), 3.0)  # subprocess -> router -> a
        assert publish_until(b, a, 2) and publish_until(a, b, 1)  # in-process, via the router
        assert wait_until(lambda: {2, 6} <= set(joined))
        assert [str(z) for z in a.session.info.routers_zid()] == [str(router.zid())]
        assert a.session.info.peers_zid() == []
    assert peer.reaped


def _private_ca(tmp_path) -> dict[str, str]:
    """A private CA and a vehicle certificate it signed (``flowswarm credentials``' own):
    the bus's TLS settings."""
    from flowswarm_lab.credentials import make_credentials

    return make_credentials(tmp_path, ["vehicle"])["vehicle"]


def test_tls_endpoints_with_a_private_ca(bus_factory, tmp_path):
    tls = dict(_private_ca(tmp_path), tls_mutual=True)
    a = bus_factory.bus(1, proto="tls", **tls)
    assert a.endpoint.startswith("tls/127.0.0.1:")
    b = bus_factory.bus(2, connect=[a.endpoint], listen=False, **tls)
    a.subscribe_states()
    assert publish_until(b, a, 2)
    assert all(link.src.startswith("tls/") for link in b.session.info.links())


# ----------------------------------------------------------------------------- lifetime
def test_a_leaked_session_is_closed_by_the_safety_net(bus_factory):
    leaked = SwarmBus(BusConfig(swarm=SWARM, listen=[loopback_endpoint()]), 1)
    leaked.subscribe_states()  # a callback subscriber: the kind that hangs the exit
    assert bus_mod.open_sessions_count() == 1
    assert bus_mod.close_all_sessions() == 1
    assert leaked.session.is_closed() and bus_mod.open_sessions_count() == 0
    leaked.close()  # still fine afterwards


def test_a_process_that_forgets_to_close_still_exits():
    """Without the exit hook, a process with an open session and a callback subscriber hangs at
    interpreter exit forever (zenoh-facts gotcha 1)."""
    code = (
        "from companion.bus import BusConfig, SwarmBus\n"
        f"bus = SwarmBus(BusConfig(swarm='t', listen=['{loopback_endpoint()}']), 1)\n"
        "bus.subscribe_states(); bus.subscribe_liveliness(); bus.declare_alive()\n"
        "print('open', flush=True)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], cwd=str(REPO_ROOT), stdout=subprocess.PIPE, text=True
    )
    try:
        out, _ = proc.communicate(timeout=10)
    finally:
        if proc.returncode is None:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(5)
    assert proc.returncode == 0 and out.strip() == "open"


def test_callbacks_and_snapshot_reads_from_two_threads(bus_factory):
    a = bus_factory.bus(1)
    a.subscribe_states()
    b = bus_factory.bus(2, connect=[a.endpoint])
    assert publish_until(b, a, 2)
    stop = threading.Event()
    reads = [0]

    def reader():
        while not stop.is_set():
            snap = a.peers_snapshot()
            assert all(isinstance(s, VehicleState) for s in snap.values())
            reads[0] += 1

    t = threading.Thread(target=reader)
    t.start()
    try:
        for seq in range(10_000, 10_500):
            b.publish_state(make_state(2, seq))
    finally:
        stop.set()
        t.join(5)
    # DROP congestion control may drop part of a burst (the last state included): by design.
    assert wait_until(lambda: a.received["state"] > 1)
    assert publish_until(b, a, 2)
    assert reads[0] > 0 and sum(a.rejected.values()) == 0


def test_pull_mode_handles_samples_on_the_callers_thread(bus_factory):
    """pull=True: nothing is handled until poll(); then every waiting state and detection batch
    goes through the same checks and callbacks, on the calling thread; a full ring is counted."""
    import threading

    vehicle = bus_factory.bus(1, pull=True, pull_capacity=8)
    peer = bus_factory.bus(2, connect=[vehicle.endpoint])
    threads: list[int] = []
    batches: list[DetectionBatch] = []
    vehicle.subscribe_states(lambda s: threads.append(threading.get_ident()))
    vehicle.subscribe_detections(batches.append)
    batch = DetectionBatch(2, 1.0, [3], [[1.0, 2.0, 3.0]], [[1.0, 1.0, 1.0]], [[1, 0, 0, 0]])
    seq = [0]

    def step():
        peer.publish_state(make_state(2, seq[0]))
        peer.publish_detections(batch)
        seq[0] += 1
        vehicle.poll()
        return 2 in vehicle.peers_snapshot() and batches

    assert wait_until(step, 3.0, 0.02)
    assert set(threads) == {threading.get_ident()}
    assert batches[0] == batch
    time.sleep(0.2)
    vehicle.poll()  # what the last step published may have arrived after its poll()
    # samples wait in the ring until polled: the snapshot does not move without poll()
    before = vehicle.peers_snapshot()[2].seq
    for k in range(5):
        peer.publish_state(make_state(2, seq[0] + k))
    time.sleep(0.2)
    assert vehicle.peers_snapshot()[2].seq == before
    got = [0]

    def drained() -> bool:
        got[0] += vehicle.poll()
        return got[0] >= 5

    assert wait_until(drained, 3.0) and got[0] == 5
    assert vehicle.peers_snapshot()[2].seq == seq[0] + 4
    # more than the ring holds: the newest survive, and the overflow is counted
    for k in range(20):
        peer.publish_state(make_state(2, seq[0] + 10 + k))
    time.sleep(0.4)  # loopback delivers in about 1 ms; below the 0.5 s staleness limit
    assert vehicle.poll() == 8
    assert vehicle.peers_snapshot()[2].seq == seq[0] + 29
    assert vehicle.rejected["ring_overflow"] == 1


# ----------------------------------------------------------------------------- time and ordering
FORGED_SEQ = 0xFFFFFFFF


@pytest.fixture
def own_buses():
    """Buses a test opens itself (with arguments bus_factory does not pass on), closed after."""
    made: list[SwarmBus] = []
    yield made
    for bus in made:
        bus.close()


class FakeClock:
    """The swarm clock of a test (s), moved by hand."""

    def __init__(self, t: float = 1024.0) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def handled(bus: SwarmBus) -> int:
    """Samples a bus has dealt with: accepted or rejected."""
    return bus.received["state"] + bus.received["detections"] + sum(bus.rejected.values())


def deliver(pub: SwarmBus, sub: SwarmBus, state: VehicleState) -> None:
    """Publish one state on ``pub`` and poll the pull-mode ``sub`` until it has been accepted
    or rejected (loopback: about a millisecond)."""
    n = handled(sub)
    pub.publish_state(state)
    assert wait_until(lambda: (sub.poll(), handled(sub) > n)[1], 3.0), "not delivered"


def timed_pair(
    bus_factory, own_buses: list, clock: FakeClock, **sub_kw
) -> tuple[SwarmBus, SwarmBus]:
    """An observer publisher (may publish any vehicle's state) and a pull-mode subscriber of
    vehicle 1 on ``clock`` (``sub_kw`` go to :class:`SwarmBus`), states of vehicle 2 flowing:
    the subscriber holds a fresh state of 2 stamped ``clock.t``."""
    pub = bus_factory.bus(None)
    sub = SwarmBus(
        BusConfig(swarm=SWARM, connect=[pub.endpoint]), 1, clock=clock, pull=True, **sub_kw
    )
    own_buses.append(sub)
    sub.subscribe_states()
    seq = [0]

    def step():
        pub.publish_state(make_state(2, seq[0], send_time_s=clock.t))
        seq[0] += 1
        sub.poll()
        return 2 in sub.peers_snapshot()

    assert wait_until(step, 3.0, 0.02)
    time.sleep(0.2)  # states of the handshake still on their way: handled now, not later
    sub.poll()
    return pub, sub


def genuine_run(pub, sub, clock, n, step_s=0.0625, seq0=1000):
    """``n`` genuine states of vehicle 2, one per ``step_s`` of the clock, each stamped with
    the clock; returns, per state, (seconds since the run began, whether it was accepted)."""
    out = []
    t0 = clock.t
    for k in range(1, n + 1):
        clock.t = t0 + k * step_s
        before = sub.received["state"]
        deliver(pub, sub, make_state(2, seq0 + k, send_time_s=clock.t))
        out.append((k * step_s, sub.received["state"] > before))
    return out


def test_a_far_future_forged_state_is_rejected_and_genuine_states_keep_arriving(
    bus_factory, own_buses
):
    """Given a peer's states flowing, when a forged state of it with seq 0xFFFFFFFF and send
    time 1e12 arrives, then it is rejected as ``future`` (never stored), and every later
    genuine state is accepted and shown."""
    clock = FakeClock()
    pub, sub = timed_pair(bus_factory, own_buses, clock)
    deliver(pub, sub, make_state(2, FORGED_SEQ, send_time_s=1e12))
    assert sub.rejected["future"] == 1 and sub.peers_snapshot()[2].seq != FORGED_SEQ
    run = genuine_run(pub, sub, clock, 5)
    assert all(ok for _, ok in run) and sub.rejected["out_of_order"] == 0
    assert sub.peers_snapshot()[2].seq == 1005


@pytest.mark.parametrize(
    ("max_future_s", "lead_s"),
    [(0.5, 0.4375), (2.0, 1.9375)],  # stamps the future bound lets through; 2 s > max_age
)
def test_a_forged_state_with_a_plausible_stamp_locks_out_at_most_max_age_s(
    bus_factory, own_buses, max_future_s, lead_s
):
    """Given a peer's states flowing (max_age_s 0.5), when a forged state with seq 0xFFFFFFFF
    stamped ``lead_s`` ahead arrives, then genuine states are rejected for at most max_age_s
    after it (fewer when their stamps overtake the forged one first), and every genuine state
    after that is accepted: ordering never outlives the stored state's freshness."""
    clock = FakeClock()
    pub, sub = timed_pair(bus_factory, own_buses, clock, max_future_s=max_future_s)
    deliver(pub, sub, make_state(2, FORGED_SEQ, send_time_s=clock.t + lead_s))
    assert sub.rejected["future"] == 0 and sub.peers_snapshot()[2].seq == FORGED_SEQ
    run = genuine_run(pub, sub, clock, 16)  # 1 s of genuine states, one per 1/16 s
    locked = [t for t, ok in run if not ok]
    assert locked and max(locked) <= sub.max_age_s  # there was a lock-out, and it was bounded
    assert all(ok for t, ok in run if t > sub.max_age_s)
    assert sub.rejected["out_of_order"] == len(locked)
    assert sub.peers_snapshot()[2].seq == 1016


def test_a_replayed_old_state_is_rejected_and_never_shown(bus_factory, own_buses):
    """Given a peer's genuine states, when an older one of them is replayed, then it is
    rejected as ``out_of_order`` while the newest is fresh; replayed after the peer fell
    silent, it is not shown either (stale as it is), and the peer's next state is taken."""
    clock = FakeClock()
    pub, sub = timed_pair(bus_factory, own_buses, clock)
    t0 = clock.t
    genuine_run(pub, sub, clock, 4)
    old = make_state(2, 1001, send_time_s=t0 + 0.0625)
    deliver(pub, sub, old)
    assert sub.rejected["out_of_order"] == 1 and sub.peers_snapshot()[2].seq == 1004
    clock.t += 1.0  # the peer is silent for 1 s: its newest state is stale
    deliver(pub, sub, old)
    assert 2 not in sub.peers_snapshot()
    deliver(pub, sub, make_state(2, 1005, send_time_s=clock.t))
    assert sub.peers_snapshot()[2].seq == 1005


def test_max_future_s_is_validated():
    with pytest.raises(ValueError):
        SwarmBus(BusConfig(swarm=SWARM), 1, max_future_s=float("nan"))
    with pytest.raises(ValueError):
        SwarmBus(BusConfig(swarm=SWARM), 1, max_future_s=-0.1)


def a_batch(t_s: float, k: int = 1) -> DetectionBatch:
    """A batch of vehicle 2's sensor with ``k`` detections (0: the sensor's heartbeat)."""
    return DetectionBatch(
        2,
        t_s,
        np.arange(k),
        np.tile([1.0, 2.0, 3.0], (k, 1)),
        np.ones((k, 3)),
        np.tile([1.0, 0.0, 0.0, 0.0], (k, 1)),
    )


def test_time_checked_detections_reject_future_and_stale_batches(bus_factory, own_buses):
    """Given a subscription with ``check_time`` on the bus clock (max_age_s and max_future_s
    0.5), when batches stamped now, 1 s ahead, 1 s old and an empty one (a heartbeat) stamped
    now arrive, then the future and the stale ones are rejected and counted, the others
    delivered; a subscription without ``check_time`` takes them all."""
    clock = FakeClock()
    pub, sub = timed_pair(bus_factory, own_buses, clock)
    checked: list[DetectionBatch] = []
    unchecked: list[DetectionBatch] = []
    sub.subscribe_detections(checked.append, vehicle_id=2, check_time=True)
    sub.subscribe_detections(unchecked.append, vehicle_id=2)
    assert wait_until(lambda: (pub.publish_detections(a_batch(clock.t)), sub.poll(), checked)[2])
    time.sleep(0.2)  # the handshake's batches still on their way
    sub.poll()
    checked.clear()
    unchecked.clear()
    rejected0 = sub.rejected
    batches = [
        a_batch(clock.t),
        a_batch(clock.t + 1.0),
        a_batch(clock.t - 1.0),
        a_batch(clock.t, 0),
    ]
    for b in batches:
        n = handled(sub)
        pub.publish_detections(b)
        assert wait_until(lambda n=n: (sub.poll(), handled(sub) >= n + 2)[1], 3.0)
    assert [b.t_s - clock.t for b in checked] == [0.0, 0.0] and [len(b) for b in checked] == [1, 0]
    assert len(unchecked) == 4
    new = {k: v - rejected0[k] for k, v in sub.rejected.items() if v != rejected0[k]}
    assert new == {"future": 1, "stale": 1}

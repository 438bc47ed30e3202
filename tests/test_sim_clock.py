"""The simulator's swarm clock (sim_bridge.server, sim_bridge.mavlink_link), over real loopback
UDP sockets: SYSTEM_TIME reports sim time as Unix time ``clock_unix0_s + t``; with
``wait_for_clients_s`` the clock is held at 0 (only a HEARTBEAT a second goes out) until every
vehicle's API link has heard a client; the obstacles' clock follows the mission epoch.

Servers and clients come from ``tests/test_mavlink_link.py`` (:class:`Rig`, its ``rigs``
fixture and :func:`free_port_block`). Sim-time checks are exact (the server is stepped or held
by the test); wall-time waits are predicates with generous timeouts, never tight bounds.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from pymavlink import mavutil
from test_mavlink_link import free_port_block, rigs  # noqa: F401  (rigs: a fixture)

from companion.scenario import scenario_from_dict
from flowswarm_lab.launcher import Launch
from sim_bridge.server import ServerConfig, SimServer

#: A swarm-clock origin with microsecond digits, as time.time() gives (2024-04-05 UTC).
UNIX0_US = 1_712_345_678_901_234
UNIX0_S = UNIX0_US / 1e6
GCS, AUTOPILOT_INVALID = 6, 8  # MAV_TYPE_GCS, MAV_AUTOPILOT_INVALID
WAIT_S = 10.0  # generous wall-time bound for anything expected within a second or two


# ==========================================================================================
# helpers
# ==========================================================================================
@pytest.fixture
def held():
    """``make(n, clients=True, **cfg)`` -> (server, clients): a :class:`SimServer` that has not
    been stepped (sim time 0), API links to UDP ``127.0.0.1:base+i`` (free ports, no GCS link),
    and optionally one pymavlink ``udpin`` client per vehicle; all closed after the test."""
    servers: list[SimServer] = []
    conns: list = []

    def make(n: int = 1, clients: bool = True, **cfg) -> tuple[SimServer, list]:
        base = free_port_block(n)
        sim = SimServer(
            ServerConfig(
                n_vehicles=n,
                base_port=base,
                api_local_port_base=0,
                gcs_port=0,
                bind_host="127.0.0.1",
                speed=0,
                status_period_s=0,
                **cfg,
            )
        )
        servers.append(sim)
        made = []
        if clients:
            for i in range(n):
                made.append(
                    mavutil.mavlink_connection(
                        f"udpin:127.0.0.1:{base + i}", source_system=255, source_component=190
                    )
                )
            conns.extend(made)
        return sim, made

    try:
        yield make
    finally:
        for s in servers:
            s.close(write=False)
        for c in conns:
            c.close()


def wait_for(pred: Callable[[], bool], timeout_s: float = WAIT_S) -> bool:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


def receive(conn, until: Callable[[list], bool], timeout_s: float = WAIT_S) -> list:
    """Messages from ``conn`` (blocking reads) until ``until(messages)`` or the timeout."""
    got: list = []
    deadline = time.monotonic() + timeout_s
    while not until(got) and time.monotonic() < deadline:
        m = conn.recv_match(blocking=True, timeout=0.2)
        if m is not None and m.get_type() != "BAD_DATA":
            got.append(m)
    return got


def of_type(msgs: list, name: str) -> list:
    return [m for m in msgs if m.get_type() == name]


def step_recording(r, seconds: float) -> list[float]:
    """Step the rig ``seconds`` of sim time; the sim time of every chunk (the first chunk, which
    the rig stepped when it was made, included)."""
    chunks = [r.t]

    def record() -> bool:
        chunks.append(r.t)
        return False

    r.step(seconds, until=record)
    return chunks


def send_chunk(delta_us: int, chunks: list[float]) -> float:
    """The chunk whose sim time a stamp ``delta_us`` after the clock origin is closest to."""
    return min(chunks, key=lambda c: abs(c * 1e6 - delta_us))


def system_times(r, client, chunks: list[float]) -> list[tuple[float, float, object]]:
    """(send chunk, log chunk, SYSTEM_TIME) of every SYSTEM_TIME ``client`` got. The send chunk
    is identified from the stamp (chunks are 8 ms apart, the stamps within 1 us of one), and
    can only be at or before the chunk after which the message was read."""
    out = []
    for t_log, m in r.received(client, type="SYSTEM_TIME"):
        c = send_chunk(m.time_unix_usec - UNIX0_US, chunks)
        assert c <= t_log + 1e-9
        out.append((c, t_log, m))
    return out


# ==========================================================================================
# (a) SYSTEM_TIME: sim time as Unix time
# ==========================================================================================
def test_system_time_is_the_swarm_clock_on_both_links(rigs):  # noqa: F811
    # given: a vehicle whose clock origin is UNIX0, with an API and a GCS client
    r = rigs(gcs=True, clock_unix0_s=UNIX0_S)
    assert r.server.swarm_time(2.5) == UNIX0_S + 2.5
    # when: 12 s of sim time pass
    chunks = step_recording(r, 12.0)
    for client in (r.clients[0], r.gcs):
        got = system_times(r, client, chunks)
        # then: SYSTEM_TIME comes at 1 Hz of sim time on the API (onboard) and GCS links ...
        sent = [c for c, _, _ in got]
        assert len(sent) == pytest.approx(12, abs=1)
        assert np.allclose(np.diff(sent), 1.0, atol=r.server.chunk_s + 1e-9)
        for c, _, m in got:
            assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
            # ... its Unix time is clock_unix0_s + the sim time of the chunk it was sent in
            assert abs((m.time_unix_usec - UNIX0_US) - c * 1e6) <= 1.0
            # ... and its boot time is that same sim time, whole milliseconds
            assert abs(m.time_boot_ms - c * 1e3) <= 1.0
            # so the companions' Unix offset (unix - boot) is the clock origin within a ms
            offset_s = m.time_unix_usec * 1e-6 - m.time_boot_ms * 1e-3
            assert offset_s == pytest.approx(UNIX0_S, abs=1e-3 + 1e-6)


def test_system_time_exact_to_the_microsecond_and_its_boot_time_agrees(rigs):  # noqa: F811
    # given: a vehicle whose clock origin is UNIX0 (microsecond digits, like time.time())
    r = rigs(clock_unix0_s=UNIX0_S)
    # when: 12 s of sim time pass
    chunks = step_recording(r, 12.0)
    got = system_times(r, r.clients[0], chunks)
    assert len(got) >= 11
    for c, _, m in got:
        t_us = round(c * 1e6)  # the chunk's sim time, to the microsecond (chunks: whole ms)
        # then: Unix time = clock_unix0_s + sim t, to the microsecond ...
        assert m.time_unix_usec - UNIX0_US == t_us, c
        # ... and time_boot_ms is the same instant in whole milliseconds
        assert m.time_boot_ms == t_us // 1000, c


# ==========================================================================================
# (b) the clock waits for the clients
# ==========================================================================================
def test_without_clients_the_wait_times_out_and_the_clock_stays_at_zero(held):
    # given: two vehicles that would wait for clients, and nobody listening
    sim, _ = held(n=2, clients=False, wait_for_clients_s=30.0)
    stop = threading.Event()
    # when: waiting for at most 0.5 s
    t0 = time.monotonic()
    heard = sim.wait_for_clients(stop, 0.5)
    # then: nobody was heard, not before the timeout, and nothing moved
    assert heard == 0 and sim.clients_heard() == 0
    assert time.monotonic() - t0 >= 0.5
    assert sim.now_s() == 0.0
    assert sim.recorder.arrays()["t_s"].size == 0
    # the waiting HEARTBEATs went out all the same (to nobody)
    assert all(ep.links[0].stats["tx_messages"] >= 1 for ep in sim.endpoints)
    # and a stop request ends a wait at once
    stop.set()
    t0 = time.monotonic()
    assert sim.wait_for_clients(stop, 60.0) == 0
    assert time.monotonic() - t0 < WAIT_S


def test_the_clock_is_held_until_every_vehicle_has_heard_a_client(held):
    # given: two vehicles waiting (at most 60 s) for a client each, the clients listening (udpin)
    sim, (c1, c2) = held(n=2, wait_for_clients_s=60.0)
    stop = threading.Event()
    result: dict[str, int] = {}
    waiter = threading.Thread(
        target=lambda: result.setdefault("heard", sim.wait_for_clients(stop, 60.0)), daemon=True
    )
    waiter.start()
    try:
        # when: the clients only listen
        got = [receive(c, lambda ms: len(of_type(ms, "HEARTBEAT")) >= 2) for c in (c1, c2)]
        # then: each hears its own vehicle's HEARTBEATs (a second apart), and nothing else
        for i, msgs in enumerate(got):
            assert len(msgs) >= 2, f"vehicle {i + 1}: no waiting HEARTBEATs"
            assert {m.get_type() for m in msgs} == {"HEARTBEAT"}
            assert {m.get_srcSystem() for m in msgs} == {i + 1}
        assert sim.now_s() == 0.0 and sim.clients_heard() == 0 and waiter.is_alive()
        # when: the first client answers with one message
        c1.mav.heartbeat_send(GCS, AUTOPILOT_INVALID, 0, 0, 0)
        # then: its vehicle has heard a client, but the clock still waits for the other
        assert wait_for(lambda: sim.clients_heard() == 1)
        assert waiter.is_alive() and sim.now_s() == 0.0
        # when: the second answers too
        c2.mav.heartbeat_send(GCS, AUTOPILOT_INVALID, 0, 0, 0)
        waiter.join(WAIT_S)
        # then: the wait ends with every vehicle heard, and sim time has not moved meanwhile
        assert not waiter.is_alive()
        assert result["heard"] == 2 == sim.clients_heard()
        assert sim.now_s() == 0.0
    finally:
        stop.set()
        waiter.join(WAIT_S)


def test_run_starts_the_clock_at_zero_when_the_client_answers(held, capsys, tmp_path):
    # given: one vehicle whose clock origin is UNIX0, waiting for its client (at most 60 s)
    sim, (client,) = held(n=1, wait_for_clients_s=60.0, clock_unix0_s=UNIX0_S)
    stop = threading.Event()
    runner = threading.Thread(target=sim.run, args=(stop, 0.2), daemon=True)
    wall0 = time.time()
    runner.start()
    try:
        # when: the client hears the waiting HEARTBEAT and (a while later) answers
        assert of_type(receive(client, lambda ms: bool(ms)), "HEARTBEAT")
        time.sleep(0.3)
        assert sim.now_s() == 0.0 and runner.is_alive()
        client.mav.heartbeat_send(GCS, AUTOPILOT_INVALID, 0, 0, 0)
        runner.join(WAIT_S)
        assert not runner.is_alive()
        wall1 = time.time()
        # then: the clock started, the run lasted its 0.2 s of sim time ...
        assert sim.now_s() == pytest.approx(0.2, abs=sim.chunk_s)
        # ... telemetry started from sim time 0, not from the wall time spent waiting
        st = of_type(receive(client, lambda ms: bool(of_type(ms, "SYSTEM_TIME"))), "SYSTEM_TIME")
        assert st, "no SYSTEM_TIME after the clock started"
        assert st[0].time_boot_ms == round(sim.chunk_s * 1e3)  # the first chunk's
        assert st[0].time_unix_usec == pytest.approx(UNIX0_US + sim.chunk_s * 1e6, abs=1)
        # ... and run() said when, in the form the launcher reads
        err = capsys.readouterr().err
        assert "(clients 1/1)" in err
        line = next(x for x in err.splitlines() if "clock started" in x)
        launch = Launch("single_figure_eight", tmp_path / "up")
        launch.procs.sim = object()  # stands for the process start() would have spawned
        launch._clock_start_wall = None  # set by start()
        (launch.out / "sim.log").write_text(line + "\n")
        started = launch.clock_started()
        assert started is not None and wall0 - 1e-3 <= started <= wall1 + 1e-3
    finally:
        stop.set()
        runner.join(WAIT_S)


def test_run_starts_the_clock_anyway_when_the_wait_times_out(held, capsys):
    # given: two vehicles waiting at most 0.3 s, nobody listening
    sim, _ = held(n=2, clients=False, wait_for_clients_s=0.3)
    # when: the simulator runs for 0.2 s of sim time
    sim.run(threading.Event(), duration_s=0.2)
    # then: after the timeout the clock ran all the same, and run() said nobody was heard
    assert sim.now_s() == pytest.approx(0.2, abs=sim.chunk_s)
    err = capsys.readouterr().err
    assert "[sim] clock started at wall " in err and "(clients 0/2)" in err
    assert sim.clients_heard() == 0


def test_no_wait_by_default(held, capsys):
    # given: a server with the default wait_for_clients_s = 0
    sim, _ = held(n=1, clients=False)
    assert sim.config.wait_for_clients_s == 0.0
    # when: it runs 0.1 s of sim time, nobody listening
    sim.run(threading.Event(), duration_s=0.1)
    # then: it did not wait, and printed no clock-start line
    assert sim.now_s() == pytest.approx(0.1, abs=sim.chunk_s)
    assert "clock started" not in capsys.readouterr().err


# ==========================================================================================
# (c) the clock origin, the obstacles' clock and the detections' stamps
# ==========================================================================================
def moving_ball(trajectory_at_s: float = 5.0) -> object:
    return scenario_from_dict(
        {
            "name": "ball",
            "duration_s": 10.0,
            "vehicles": {"initial_positions_m": [[0.0, 0.0, 5.0]]},
            "trajectory": {"kind": "line", "start_m": [0, 0, 5], "velocity_mps": [0, 0, 0]},
            "sensing": {"noise_std_m": 0.0, "rate_hz": 20.0},
            "mission": {
                "takeoff_at_s": 1.0,
                "offboard_at_s": 2.0,
                "trajectory_at_s": trajectory_at_s,
            },
            "obstacles": [
                {
                    "name": "ball",
                    "shape": "sphere",
                    "radius_m": 0.5,
                    "position_m": [4.0, 0.0, 1.0],
                    "velocity_mps": [-1.0, 0.0, 0.0],
                }
            ],
        }
    )


def test_clock_origin_defaults_to_the_wall_clock_at_construction(held):
    # given/when: a server without clock_unix0_s
    before = time.time()
    sim, _ = held(n=1, clients=False)
    after = time.time()
    # then: its clock origin is this computer's clock when it was made
    assert sim.config.clock_unix0_s is None
    assert before <= sim.clock_unix0_s <= after
    assert sim.swarm_time(3.0) == sim.clock_unix0_s + 3.0


@pytest.mark.parametrize("lead_s", [4.5, 7.0])
def test_obstacle_clock_from_the_epoch_and_the_clock_origin(held, tmp_path, lead_s):
    # given: mission time 0 (the epoch) lead_s of swarm time after the clock origin, the
    # trajectory (and the obstacles' clock) at mission time 5 s
    epoch = UNIX0_S + lead_s - 5.0
    sim, _ = held(
        n=1,
        clients=False,
        scenario=moving_ball(trajectory_at_s=5.0),
        epoch_s=epoch,
        clock_unix0_s=UNIX0_S,
        obstacle_t0_s=123.0,  # overridden by the epoch
        out_dir=tmp_path,
    )
    # then: the obstacles' clock starts at sim time epoch + trajectory_at_s - clock_unix0_s
    t0 = epoch + 5.0 - UNIX0_S
    assert sim.config.obstacle_t0_s == pytest.approx(t0, abs=1e-6)
    assert t0 == pytest.approx(lead_s, abs=1e-6)
    # when: 1 s of sim time passes and the run file is written
    for _ in range(round(1.0 / sim.chunk_s)):
        sim.step()
    path = sim.close()
    # then: the run file carries both clocks, and the ball moved on the obstacles' clock
    d = np.load(path)
    assert float(d["clock_unix0_s"]) == UNIX0_S
    assert float(d["obstacle_t0_s"]) == pytest.approx(t0, abs=1e-6)
    t_obs = np.maximum(d["t_s"] - float(d["obstacle_t0_s"]), 0.0)
    expect_x = 4.0 - 1.0 * t_obs
    assert np.allclose(d["obstacle_position_enu_m"][:, 0, 0], expect_x, atol=1e-9)


def test_epoch_before_the_clock_origin_starts_the_obstacles_early(held):
    # given: an epoch 10 s before the clock origin (mission time 10 s at sim time 0)
    sim, _ = held(
        n=1,
        clients=False,
        scenario=moving_ball(trajectory_at_s=5.0),
        epoch_s=UNIX0_S - 10.0,
        clock_unix0_s=UNIX0_S,
    )
    # then: the obstacles' clock is 5 s along at sim time 0
    assert sim.config.obstacle_t0_s == pytest.approx(-5.0, abs=1e-6)
    st = sim.world.states(sim._obstacle_time(0.0))
    assert st.position_m[0, 0] == pytest.approx(4.0 - 5.0)


def test_without_an_epoch_or_a_scenario_the_obstacle_t0_is_as_given(held):
    # given/when: an epoch but no scenario; a scenario but no epoch
    a, _ = held(n=1, clients=False, epoch_s=UNIX0_S, clock_unix0_s=UNIX0_S, obstacle_t0_s=2.0)
    b, _ = held(n=1, clients=False, scenario=moving_ball(), obstacle_t0_s=3.0)
    # then: obstacle_t0_s is the configured one
    assert a.config.obstacle_t0_s == 2.0
    assert b.config.obstacle_t0_s == 3.0


class RecordingPublisher:
    """A DetectionPublisher that keeps (sim time at publish, vehicle index, id, detections)."""

    def __init__(self, sim: SimServer) -> None:
        self.sim = sim
        self.got: list = []

    def publish(self, vehicle_index: int, vehicle_id: int, detections) -> None:
        self.got.append((self.sim.now_s(), vehicle_index, vehicle_id, detections))

    def close(self) -> None:
        pass


def test_detections_are_stamped_with_swarm_time(held):
    # given: a vehicle whose sensor sees the ball, clock origin UNIX0, a recording publisher
    sim, _ = held(n=1, clients=False, scenario=moving_ball(), clock_unix0_s=UNIX0_S)
    sim.publisher = pub = RecordingPublisher(sim)
    # when: 0.5 s of sim time passes (sensing at 20 Hz)
    for _ in range(round(0.5 / sim.chunk_s)):
        sim.step()
    # then: every batch carries the swarm time of its measurement, clock_unix0_s + sim t
    assert len(pub.got) >= 8
    for t, i, vid, d in pub.got:
        assert (i, vid) == (0, 0)
        assert d.t_s == sim.swarm_time(t) == UNIX0_S + t
        assert math.isfinite(d.t_s) and len(d.ids) == 1

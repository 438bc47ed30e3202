"""The live system end to end: the simulator and one companion process per vehicle, over real
MAVLink (UDP on 127.0.0.1, ports chosen free) and real Zenoh sessions (peer mode, explicit
endpoints, no multicast), started and stopped by the launcher (`flowswarm up`).

The scenarios are the configs' own, with the mission timeline shortened (written to a temporary
copy) so the suite stays short. The simulator holds its clock until every companion is up, and the
companions fly on the simulator's clock, so a flight does not depend on how fast the machine
starts them. The 8-vehicle flight runs at 0.6 of real time (``LIVE_SPEED``): at real time the
whole stack needs about 1.6 of the 2 cores of the CI machine, at 0.6 about 0.95, which leaves
headroom for the test runner and whatever else the machine does; the 5-vehicle flight runs at
the same load (0.96). A single vehicle needs about a quarter of a core in real time: those
flights run in real time and at twice real time.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from live_flights import (
    FAST,
    FAST_SINGLE,
    HOLD,
    LAND,
    LIVE_SPEED,
    OFFBOARD,
    Gcs,
    StateObserver,
    events,
    fly,
    low_figure_eight,
    scenario,
)

from companion import mavsign, wire
from companion.config import CONFIG_DIR
from companion.guidance.reference import trajectory_from_dict
from companion.guidance.setpoints import SETPOINT_MODES
from companion.mission import takeoff_allocation
from companion.records import read_ticks
from flowswarm_lab.launcher import Launch
from flowswarm_lab.metrics import REFORM_THRESHOLD_M

pytestmark = pytest.mark.live

# The spread of repeated runs (2-core AMD EPYC VM, speed 0.5): Table 3 in the default mode,
# clearance 0.574 / 0.692-0.695 m, separation 1.19-1.20 m, RMS after 0.005 m, re-formed in
# 7.6-7.7 s; with the four setpoint modes mixed, clearance 0.584 / 0.673 m, separation 1.27 m,
# RMS after 0.077 m, re-formed in 8.0 s. The assertions keep margins below these.


SETPOINT_MESSAGES = ["SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"]


@pytest.mark.parametrize(("autopilot", "speed"), [("px4", 1.0), ("ardupilot", 2.0)])
def test_single_vehicle_figure_eight(tmp_path, autopilot, speed):
    """The paper's single quadcopter live: behind PX4 in real time, behind ArduPilot at twice
    real time. Both agree with the batch run of the same file (the trajectory phase, where the
    obstacles are met, does not depend on the flavour), so with each other: the companion flies
    on the simulator's clock whatever its speed (the 8-vehicle flights, at 0.6, agree with
    their batch runs too). The autopilot link is MAVLink 2 signed, both ways."""
    path = scenario(tmp_path, "single_figure_eight", duration_s=42.0, mission=FAST_SINGLE)
    key = tmp_path / "swarm.key"
    mavsign.write_new_key(key)
    res, _ = fly(path, tmp_path / "run", autopilot, speed=speed, signing_key_file=key, twin=True)
    assert res["mission_completed"], res
    assert res["collisions"] == 0, res["collision_events"]
    # both obstacles met (the moving one at t ~ 37.5 s of the trajectory), both cleared;
    # measured 1.0 / 0.85 m (PX4), close to the batch run's 1.01 / 0.84 m
    assert len(res["min_clearance_m"]) == 2 and min(res["min_clearance_m"]) > 0.6, res
    # ticks on the mission's grid of the simulator's clock: 50 Hz of mission time while the
    # machine keeps up, less when a tick is more than one period late and skipped (measured:
    # 50.0 at half speed, in real time and at twice real time; 47.4 in real time on the 2-core
    # machine while it also flew a 32-vehicle run, when the clearances still agreed with the
    # batch run's within 0.03 m)
    assert res["setpoint_rate_hz"] > 45.0, res
    run = tmp_path / "run"
    # the MAVLink log reads back with pymavlink, as mavlogdump.py and MAVExplorer read it
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(run / "vehicle_0.tlog"))
    types = set()
    while (msg := log.recv_match()) is not None:
        types.add(msg.get_type())
    assert {"HEARTBEAT", "LOCAL_POSITION_NED", "COMMAND_ACK"} <= types
    assert "SET_POSITION_TARGET_LOCAL_NED" in types  # what we sent is in the log too
    # signed both ways: the companion refused nothing, and every frame in the log carries
    # a signature that checks with the key (the autopilot's and the companion's own)
    stop = [e for e in events(run, 0) if e["event"] == "stop"][-1]
    assert not any(k.startswith("signing") for k in stop["link_rejected"]), stop
    check = mavsign.Verifier(mavsign.read_key(key), clock=lambda: 0.0)  # (read later)
    log = mavutil.mavlink_connection(str(run / "vehicle_0.tlog"))
    n = 0
    while (msg := log.recv_match()) is not None:
        n += 1
        assert check.check(msg.get_msgbuf()) is None, (msg, check.rejected)
    assert n > 1000
    kinds = [e["event"] for e in events(run, 0)]
    assert kinds[0] == "start" and "landed" in kinds and kinds[-1] == "stop"
    ticks = read_ticks(run / "vehicle_0")
    assert ticks["position"].shape[1] == 3 and np.isfinite(ticks["compute_ms"]).all()
    assert (run / "trajectories.png").stat().st_size > 10_000
    # the fast batch mode (same guidance code, same simulated vehicle and flight stack, no
    # sockets or processes) flies the same scenario file to the same outcome as the live system
    twin = res["batch_twin"]
    assert len(twin["obstacle_clearance_batch_m"]) == 2, twin
    assert twin["obstacle_clearance_max_diff_m"] < BATCH_TWIN_TOL_M, twin


#: How far a live flight's clearances and separations may be from its batch twin's (the batch
#: run of the same scenario file, flowswarm_lab.launcher.batch_twin). Measured on the 2-core AMD
#: EPYC VM: the single figure-eight, each obstacle within 0.03 m (1.064 / 0.883 m live against
#: 1.031 / 0.908 m); Table 3 from scrambled points at speed 0.6, two runs, every vehicle's
#: clearance within 0.019-0.033 m (batch 0.90-3.53 m) and separation within 0.014-0.015 m
#: (1.11-2.62 m). The live loop adds MAVLink and Zenoh latency, telemetry up to a tick old and
#: other sensing-noise draws.
BATCH_TWIN_TOL_M = 0.15


#: The four setpoint modes, two vehicles each, fly Table 3 together in one live run.
MIXED_MODES = dict(enumerate(2 * SETPOINT_MODES))
#: The vehicle whose states are forged during the Table 3 flight.
FORGED = 3


def test_table_3_delta_live_every_setpoint_mode(tmp_path):
    """Table 3 live, with vehicles k and k + 4 in the k-th setpoint mode: every mode flies the
    paper's scenario against the sim over MAVLink (the batch twin is tests/test_setpoints.py).
    The obstacles are seen through the sources real vehicles have, not the simulator's Zenoh
    detections: both are ADS-B traffic, which the simulator reports as ADSB_VEHICLE, and every
    vehicle carries a 360 degree range sensor (OBSTACLE_DISTANCE); vehicles 0-3 take obstacles
    from ADS-B only, 4-7 from their range sensor only, so every setpoint mode flies with each
    source. The swarm talks through the simulator's Zenoh router here (``flowswarm up --zenoh
    router``: every companion a client); the kill test flies the default peer mesh. Into the
    climb-out a participant of the open network publishes forged states of vehicle 3 (stamped
    an hour ahead, a replay, the largest sequence number): each peer rejects and counts them,
    and vehicle 3 stays a member."""
    # 40 s of trajectory: the encounter ends at about 22 s, re-formed about 9 s later, and the
    # "after" figure is the last 5 s before landing
    raw = yaml.safe_load((CONFIG_DIR / "paper_delta_obstacles.yaml").read_text())
    obstacles = [dict(o, traffic=True) for o in raw["obstacles"]]
    # an aircraft of radius 1 m protected by a 1 m margin (the default 4 m sphere is for real
    # traffic; with it the ADS-B half of the delta gives way by 7 m and re-forms in 14 s)
    sensing = dict(raw["sensing"], sources=["adsb", "range"], adsb={"radius_m": 2.0})
    path = scenario(tmp_path, "paper_delta_obstacles", mission=FAST, duration_s=40.0,
                    obstacles=obstacles, sensing=sensing)  # fmt: skip
    out = tmp_path / "run"
    forged: list[str] = []

    def forge(launch: Launch) -> None:
        """Forged states of vehicle FORGED in the climb-out, before the encounter: stamped an
        hour ahead, a replay of its first state, and its newest with the largest sequence
        stamped 0.45 s after it (less than ``safety.max_future_s`` ahead of the swarm clock,
        as states come every 0.2 s): believed, it locks the genuine states out until their
        stamps pass its own."""
        obs = StateObserver(launch, FORGED)
        try:
            while launch.tau() < FAST["trajectory_at_s"] + 3.0:
                time.sleep(0.1)
            first, latest = obs.first(), obs.latest()
            assert first is not None and latest.seq > first.seq + 10
            ahead = latest.send_time_s + 3600.0
            obs.forge(dataclasses.replace(latest, seq=latest.seq + 1, send_time_s=ahead))
            obs.forge(first)
            plausible = latest.send_time_s + 0.45
            obs.forge(dataclasses.replace(latest, seq=wire.SEQ_MAX, send_time_s=plausible))
            forged.append("done")
        finally:
            obs.close()

    per_vehicle = {k: ("--obstacle-sources", "adsb") for k in ADSB_HALF}
    per_vehicle |= {k: ("--obstacle-sources", "range") for k in RANGE_HALF}
    res, _ = fly(path, out, during=forge, setpoint_modes=MIXED_MODES, zenoh="router",
                 vehicle_args=per_vehicle)  # fmt: skip
    from pymavlink import mavutil

    assert forged == ["done"]
    for k in MIXED_MODES:  # every companion heard every peer (through the router)
        stop = [e for e in events(out, k) if e["event"] == "stop"][-1]
        assert stop["bus_received"]["state"] > 0 and stop["bus_received"]["join"] >= 7, stop
        rejected = stop["bus_rejected"]
        if k == FORGED:
            assert rejected["own_id"] >= 3, rejected  # its own id, from elsewhere
            continue
        # the future stamp rejected; the replay and the genuine states until their stamps
        # passed the forged one rejected as out of order; then the genuine ones again: it
        # stayed a member to the end
        assert rejected["future"] >= 1 and rejected["out_of_order"] >= 2, (k, rejected)
        forms = [e["members"] for e in events(out, k) if e["event"] == "formation"]
        assert FORGED in forms[-1], (k, forms)

    for k, mode in MIXED_MODES.items():
        start = next(e for e in events(out, k) if e["event"] == "start")
        assert start["setpoint_mode"] == mode
        log = mavutil.mavlink_connection(str(out / f"vehicle_{k}.tlog"))
        sent = set()
        while (msg := log.recv_match(type=SETPOINT_MESSAGES)) is not None:
            sent.add(msg.get_type())  # only the companion sends these
        want = SETPOINT_MESSAGES[0] if mode == "attitude_thrust" else SETPOINT_MESSAGES[1]
        assert sent == {want}, (k, mode, sent)
    assert res["mission_completed"], res
    assert res["collisions"] == 0, res["collision_events"]
    # Margins from repeated runs on the 2-core CI machine (the spread at the top); the batch
    # run of the same scenario (quadcopters, default mode) clears 0.59 / 0.71 m.
    assert all(c > 0.4 for c in res["min_clearance_m"]), res
    assert res["min_separation_m"] > 0.7, res
    assert res["formation_rms_during_max_m"] > 0.1, res  # the formation gave way ...
    # ... and re-formed (measured 0.077 m with the four modes mixed; the default mode alone, as
    # make demo flies it, 0.005 m)
    assert res["formation_rms_after_max_m"] < REFORM_THRESHOLD_M, res
    assert res["reform_time_s"] is not None, res
    _each_source_was_used_and_kept_its_margin(out)


#: The halves of the Table 3 flight by obstacle source.
ADSB_HALF, RANGE_HALF = (0, 1, 2, 3), (4, 5, 6, 7)


def _each_source_was_used_and_kept_its_margin(out: Path) -> None:
    for k in range(8):
        stop = [e for e in events(out, k) if e["event"] == "stop"][-1]
        mine = "adsb" if k in ADSB_HALF else "range"
        assert stop["sources"] == [mine], (k, stop["sources"])
        assert set(stop["sources_received"]) == {mine}, (k, stop)
        # ADS-B at 2 Hz per aircraft, the range sensor at the sensing rate (20 Hz)
        assert stop["sources_received"][mine] > (100 if mine == "adsb" else 1000), (k, stop)
        # nothing dropped but what came before the vehicle's clock and pose were known
        assert set(stop["sources_rejected"]) <= {"range_no_pose", "adsb_no_clock"}, (k, stop)
        assert stop["bus_received"]["detections"] == 0  # no Zenoh detections subscribed
    clear = surface_clearance(out)
    # Both halves met the obstacles (each has a vehicle within 6 m of a surface) and kept
    # their margins: the ADS-B half a 2 m sphere around an aircraft of radius 1 m, so about
    # 1 m off its surface; the range half the spheres its sensor measures.
    assert clear[list(ADSB_HALF)].min() < 6.0 and clear[list(RANGE_HALF)].min() < 6.0, clear
    assert clear[list(ADSB_HALF)].min() > 0.5, clear
    assert clear[list(RANGE_HALF)].min() > 0.3, clear


def surface_clearance(out: Path) -> np.ndarray:
    """Each vehicle's smallest distance (m) from its centre to an obstacle's surface over the
    whole flight, from the simulator's ground truth (spheres)."""
    z = np.load(out / "sim_run.npz")
    p, o = z["position_enu_m"], z["obstacle_position_enu_m"]
    d = np.linalg.norm(p[:, :, None, :] - o[:, None, :, :], axis=-1)
    return (d - z["obstacle_semi_axes_m"][None, None, :, 0]).min(axis=(0, 2))


#: The kill test's pyramid of five at the 8-vehicle flights' load (speed x vehicles).
KILL_SPEED = LIVE_SPEED * 8 / 5


#: Table 3 with the delta scrambled on the ground below its start (delta_formup's random
#: points, seed 7, about the trajectory's start).
SCRAMBLED = {"count": 8, "random_start": {"seed": 7, "centre_m": [14.0, 3.0, 20.0],
                                          "half_extent_m": [8.0, 8.0, 2.0]}}  # fmt: skip


def test_the_delta_forms_up_from_scrambled_points_then_flies_table_3_as_the_batch_run(tmp_path):
    """Slots live and batch equals live, in flowswarm's law (the shipped default). The eight
    vehicles of Table 3 take off from scrambled points (the simulator puts them on the ground
    there); every companion allocates the same slots from the take-off points it heard, those a
    batch run starting from them allocates (not vehicle k in slot k); the delta forms without a
    contact and flies Table 3's encounter. Each vehicle's clearance and separation then agree
    with those of its slot in the batch run of the same file (quadcopters under the same flight
    stack, no sockets), which starts formed at the trajectory's start."""
    mission = {"takeoff_at_s": 1.0, "offboard_at_s": 5.0, "trajectory_at_s": 20.0}
    law = {"preset": "flowswarm"}
    path = scenario(tmp_path, "paper_delta_obstacles", mission=mission, duration_s=BATCH_TWIN_S,
                    vehicles=SCRAMBLED, guidance=law)  # fmt: skip
    out = tmp_path / "run"
    res, launch = fly(path, out, twin=True)
    sc = launch.sc
    ground = {k: p * [1.0, 1.0, 0.0] for k, p in enumerate(sc.initial_positions_m)}
    ref0 = trajectory_from_dict(sc.trajectory)(0.0)
    want = takeoff_allocation(ground, sc.slots_local_m, ref0, launch.timeline.takeoff_altitude_m)
    assert want != tuple(range(8))  # (scrambled: the identity is not the answer)
    for k in range(8):
        [ev] = [e for e in events(out, k) if e["event"] == "slots"]
        assert tuple(ev["slot_of"]) == want and ev["from_takeoff_points"] == list(range(8)), k
        assert not [e for e in events(out, k) if e["event"] == "slots_reallocated"], k
    assert res["slots_agree"] and tuple(res["slot_of"]) == want
    assert res["mission_completed"], res
    assert res["collisions"] == 0, res["collision_events"]
    # formed: every companion's own view of the rigid graph in the last second of form-up
    # (measured on the 2-core VM at speed 0.6, two runs: 0.0005 m in every view)
    for k in range(8):
        rec = read_ticks(out / f"vehicle_{k}")
        end = (rec["tau"] > mission["trajectory_at_s"] - 1.0) & (
            rec["tau"] < mission["trajectory_at_s"]
        )
        assert end.any() and rec["formation_rms"][end].max() < 0.1, k
    twin = res["batch_twin"]  # each vehicle against its slot in the batch run
    assert twin["clearance_max_diff_m"] < BATCH_TWIN_TOL_M, twin
    assert twin["separation_max_diff_m"] < BATCH_TWIN_TOL_M, twin


#: The trajectory phase of the batch-twin flight: both obstacles met and passed (in the batch
#: run every vehicle's smallest clearance and separation come by 16.3 s).
BATCH_TWIN_S = 20.0


def test_kill_one_companion_then_restart_it(tmp_path):
    """SIGKILL the pyramid's apex companion mid-flight: its vehicle goes to the offboard-loss
    failsafe, the others see it leave within a second and fly on without it; restarted, it
    rejoins. The swarm flies secure (``flowswarm up --secure``): a peer mesh of mutual TLS
    links, every peer applying the swarm's access control."""
    path = scenario(
        tmp_path,
        "pyramid_obstacle",
        obstacles=[],
        duration_s=26.0,
        mission=FAST,
        trajectory={"kind": "line", "start_m": [0.0, 0.0, 12.0], "velocity_mps": [0.0, 1.0, 0.0]},
    )
    n, victim = 5, 4
    others = list(range(n - 1))
    marks: dict[str, float] = {}

    def during(launch: Launch) -> None:
        while launch.tau() < FAST["trajectory_at_s"] + 3.0:
            time.sleep(0.1)
        launch.kill_companion(victim)
        marks["kill_wall"] = time.time()
        while launch.tau() < FAST["trajectory_at_s"] + 11.0:
            time.sleep(0.1)
        launch.start_companion(victim)
        marks["restart_wall"] = time.time()

    out = tmp_path / "run"
    res, launch = fly(path, out, during=during, speed=KILL_SPEED, secure=True)
    assert res["collisions"] == 0, res["collision_events"]
    assert res["slots_agree"]  # (the restarted companion kept its predecessor's allocation)
    assert launch.sim_zenoh.startswith("tls/")
    for k in range(n):  # every companion heard every other one through the secured mesh
        stop = [e for e in events(out, k) if e["event"] == "stop"][-1]
        assert stop["bus_received"]["state"] > 0 and stop["bus_received"]["join"] >= n - 1
    # every other companion noticed the leave within 1 s (liveliness over Zenoh)
    for k in others:
        leaves = [e for e in events(out, k) if e["event"] == "peer_leave" and e["peer"] == victim]
        assert leaves, f"companion {k} never saw {victim} leave"
        assert leaves[0]["wall_s"] - marks["kill_wall"] < 1.0
        forms = [e["members"] for e in events(out, k) if e["event"] == "formation"]
        assert others in forms  # re-formed without it
        joins = [
            e
            for e in events(out, k)
            if e["event"] == "peer_join"
            and e["peer"] == victim
            and e["wall_s"] > marks["kill_wall"]
        ]
        assert joins, f"companion {k} never saw {victim} come back"
        assert forms[-1] == list(range(n))  # and took it back
    # the vehicle went to the offboard-loss failsafe in the simulator
    run = np.load(out / "sim_run.npz")
    names = [str(x) for x in run["mode_names"]]
    # PX4's offboard loss after COM_OF_LOSS_T = 1 s of sim time
    after = (run["wall_time_s"] > marks["kill_wall"] + 1.5 / KILL_SPEED) & (
        run["wall_time_s"] < marks["restart_wall"]
    )
    modes = {names[i] for i in run["mode_index"][after, victim]}
    assert modes and "OFFBOARD" not in modes, modes
    # restarted: it flew offboard again before the landing
    back = run["wall_time_s"] > marks["restart_wall"] + 3.0 / KILL_SPEED
    assert "OFFBOARD" in {names[i] for i in run["mode_index"][back, victim]}


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_gcs_has_the_last_word(tmp_path, autopilot):
    """A ground station on the simulator's GCS link (as QGroundControl on 14550) switches the
    vehicle to Hold mid-mission: it stays in Hold (the companion yields, tells the GCS why, and
    requests nothing). The GCS then lands it: it disarms and stays disarmed to the end of the
    mission (no re-arm, no take-off, no LAND of the companion's)."""
    path, mission = low_figure_eight(tmp_path, 36.0)  # the GCS's landing from 5 m: about 10 s
    gcs = Gcs(autopilot)
    marks: dict[str, float] = {}
    # ArduCopter flies attitude and thrust here: the companion must set GUID_OPTIONS bit 3
    # first, or the vehicle would read the thrust as a climb rate and sink
    modes = "attitude_thrust" if autopilot == "ardupilot" else None

    def during(launch: Launch) -> None:
        gcs.launch = launch
        gcs.wait_tau(mission["trajectory_at_s"] + 2.0)
        assert gcs.mode() == OFFBOARD[autopilot], gcs.seen[-3:]
        marks["hold"] = gcs.tau()
        assert gcs.select(HOLD[autopilot])
        # four seconds of mission time: the companion's chance to fight
        gcs.wait_tau(marks["hold"] + 5.0)
        marks["land"] = gcs.tau()
        assert gcs.select(LAND[autopilot])
        assert gcs.until(lambda: not gcs.armed(), 60.0)  # landed and disarmed
        marks["down"] = gcs.tau()
        assert marks["down"] < mission["land_at_s"] - 1.0, marks
        gcs.wait_tau(mission["land_at_s"] + 4.0)

    try:
        # twice real time: one vehicle needs about half a core so (measured 55 s at speed 1)
        res, _ = fly(
            path,
            tmp_path / "run",
            autopilot,
            during=during,
            speed=2.0,
            gcs_port=gcs.port,
            setpoint_modes=modes,
        )
    finally:
        gcs.close()
    seen = gcs.seen
    held = [mode for tau, _, mode in seen if marks["hold"] + 1.5 < tau < marks["land"]]
    assert held and set(held) == {HOLD[autopilot]}, held  # left in Hold
    after = [armed for tau, armed, _ in seen if tau > marks["down"] + 0.5]
    assert after and not any(after), "re-armed after the GCS landed it"
    assert seen[-1][0] > mission["land_at_s"] + 3.0  # watched into the land phase
    assert gcs.heard("flowswarm: yielded to") is not None, gcs.texts  # the GCS was told
    evs = events(tmp_path / "run", 0)
    kinds = [e["event"] for e in evs]
    assert "authority_yielded" in kinds and "authority_grounded" in kinds
    if modes == "attitude_thrust":
        assert [e["thrust_is_thrust"] for e in evs if e["event"] == "guid_options"] == [True]
        run = np.load(tmp_path / "run" / "sim_run.npz")
        tau = run["t_s"] - (run["obstacle_t0_s"] - mission["trajectory_at_s"])
        flying = (tau > mission["trajectory_at_s"]) & (tau < marks["hold"])
        z = run["position_enu_m"][flying, 0, 2]
        assert z.size and np.all(np.abs(z - 5.0) < 0.5), (z.min(), z.max())  # held, not sinking
    assert kinds.count("takeoff") == 1 and "land" not in kinds
    assert res["collisions"] == 0

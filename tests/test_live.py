"""The live system end to end: the simulator and one companion process per vehicle, over real
MAVLink (UDP on 127.0.0.1, ports chosen free) and real Zenoh sessions (peer mode, explicit
endpoints, no multicast), started and stopped by the launcher (`flowswarm up`).

The scenarios are the configs' own, with the mission timeline shortened (written to a temporary
copy) so the suite stays short. The simulator holds its clock until every companion is up, and the
companions fly on the simulator's clock, so a flight does not depend on how fast the machine
starts them. The 8-vehicle flights run at 0.6 of real time (``LIVE_SPEED``): at real time the
whole stack needs about 1.6 of the 2 cores of the CI machine, at 0.6 about 0.95, which leaves
headroom for the test runner and whatever else the machine does; the single-vehicle flights
(about a quarter of a core) run in real time and at half speed, the GCS flights at twice real
time.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from companion.config import CONFIG_DIR
from companion.guidance.setpoints import SETPOINT_MODES
from companion.launcher import REFORM_THRESHOLD_M, Launch
from companion.records import read_ticks

pytestmark = pytest.mark.live

#: The speed factor of the 8-vehicle flights (simulated s per wall s): what ``--speed auto``
#: chooses for them on an idle 2-core machine (about 0.95 of the 2 cores).
LIVE_SPEED = 0.6
# The spread of repeated runs (2-core AMD EPYC VM, speed 0.5): Table 3 in the default mode,
# clearance 0.574 / 0.692-0.695 m, separation 1.19-1.20 m, RMS after 0.005 m, re-formed in
# 7.6-7.7 s; with the four setpoint modes mixed, clearance 0.584 / 0.673 m, separation 1.27 m,
# RMS after 0.077 m, re-formed in 8.0 s. The assertions keep margins below these.


def _scenario(tmp: Path, name: str, **changes) -> Path:
    d = yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text())
    for key, value in changes.items():
        d[key] = value
    d["vehicle"] = str(CONFIG_DIR / d.get("vehicle", "vehicles/quad_table2.yaml"))
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def _fly(
    path: Path,
    out: Path,
    autopilot: str = "px4",
    during=None,
    setpoint_modes=None,
    zenoh: str = "peer",
    speed: float = LIVE_SPEED,
    gcs_port: int = 0,
) -> tuple[dict, Launch]:
    with Launch(
        path,
        out,
        autopilot=autopilot,
        setpoint_modes=setpoint_modes,
        zenoh=zenoh,
        speed=speed,
        gcs_port=gcs_port,
    ) as launch:
        launch.start()
        if during is not None:
            during(launch)
        ok = launch.wait_done(progress=False)
    pids = [p.pid for p in launch.procs.all()]
    assert all(p.poll() is not None for p in launch.procs.all())  # every process ended
    for pid in pids:
        with pytest.raises(ProcessLookupError):
            os.kill(pid, 0)
    res = launch.results()
    res["mission_completed"] = ok
    return res, launch


def _events(out: Path, k: int) -> list[dict]:
    return [json.loads(x) for x in (out / f"vehicle_{k}.events.jsonl").read_text().splitlines()]


SETPOINT_MESSAGES = ["SET_ATTITUDE_TARGET", "SET_POSITION_TARGET_LOCAL_NED"]
FAST = {"takeoff_at_s": 1.0, "offboard_at_s": 5.0, "trajectory_at_s": 18.0}
#: One vehicle forms up faster than eight (its slot is straight above its take-off point).
FAST_SINGLE = {"takeoff_at_s": 1.0, "offboard_at_s": 4.0, "trajectory_at_s": 12.0}


@pytest.mark.parametrize(("autopilot", "speed"), [("px4", 1.0), ("ardupilot", 0.5)])
def test_single_vehicle_figure_eight(tmp_path, autopilot, speed):
    """The paper's single quadcopter live: behind PX4 in real time, behind ArduPilot at half
    speed. Both agree with the batch run of the same file (the trajectory phase, where the
    obstacles are met, does not depend on the flavour), so with each other: the companion flies
    on the simulator's clock whatever its speed."""
    path = _scenario(tmp_path, "single_figure_eight", duration_s=42.0, mission=FAST_SINGLE)
    res, _ = _fly(path, tmp_path / "run", autopilot, speed=speed)
    assert res["mission_completed"], res
    assert res["collisions"] == 0, res["collision_events"]
    # both obstacles met (the moving one at t ~ 37.5 s of the trajectory), both cleared;
    # measured 1.0 / 0.85 m (PX4), close to the batch run's 1.01 / 0.84 m
    assert len(res["min_clearance_m"]) == 2 and min(res["min_clearance_m"]) > 0.3, res
    # ticks on the mission's grid of the simulator's clock: 50 Hz of mission time while the
    # machine keeps up, less when a tick is more than one period late and skipped (measured:
    # 50.0 at half speed; 47.4 in real time on the 2-core machine while it also flew a
    # 32-vehicle run, when the clearances still agreed with the batch run's within 0.03 m)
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
    kinds = [e["event"] for e in _events(run, 0)]
    assert kinds[0] == "start" and "landed" in kinds and kinds[-1] == "stop"
    ticks = read_ticks(run / "vehicle_0")
    assert ticks["position"].shape[1] == 3 and np.isfinite(ticks["compute_ms"]).all()
    assert (run / "trajectories.png").stat().st_size > 10_000
    _batch_agrees_with_live(path, res)


#: How far a live run's minimum clearance may be from the batch run's of the same scenario file
#: (measured: 0.03 m in real time on a loaded machine, 1.064 / 0.883 m against 1.031 / 0.908 m;
#: the live loop adds MAVLink/Zenoh latency and telemetry up to a tick old).
BATCH_LIVE_CLEARANCE_TOL_M = 0.15


def _batch_agrees_with_live(path: Path, live: dict) -> None:
    """The fast batch mode (same guidance code, same simulated vehicle and flight stack, no
    sockets or processes) flies the same scenario file to the same outcome as the live system."""
    from companion.scenario import load_scenario
    from sim_bridge.batch import run_batch

    rec = run_batch(load_scenario(path), "quadcopter")
    assert rec.collisions == live["collisions"]
    batch_clearance = rec.min_clearance_m
    assert batch_clearance.shape == (len(live["min_clearance_m"]),)
    np.testing.assert_allclose(
        live["min_clearance_m"], batch_clearance, atol=BATCH_LIVE_CLEARANCE_TOL_M
    )


#: The four setpoint modes, two vehicles each, fly Table 3 together in one live run.
MIXED_MODES = dict(enumerate(2 * SETPOINT_MODES))


def test_table_3_delta_live_every_setpoint_mode(tmp_path):
    """Table 3 live, with vehicles k and k + 4 in the k-th setpoint mode: every mode flies the
    paper's scenario against the sim over MAVLink (the batch twin is tests/test_setpoints.py).
    The swarm talks through the simulator's Zenoh router here (``flowswarm up --zenoh
    router``: every companion a client); the kill test flies the default peer mesh."""
    # 40 s of trajectory: the encounter ends at about 22 s, re-formed about 9 s later, and the
    # "after" figure is the last 5 s before landing
    path = _scenario(tmp_path, "paper_delta_obstacles", mission=FAST, duration_s=40.0)
    out = tmp_path / "run"
    res, _ = _fly(path, out, setpoint_modes=MIXED_MODES, zenoh="router")
    from pymavlink import mavutil

    for k in MIXED_MODES:  # every companion heard every peer (through the router)
        stop = [e for e in _events(out, k) if e["event"] == "stop"][-1]
        assert stop["bus_received"]["state"] > 0 and stop["bus_received"]["join"] >= 7, stop

    for k, mode in MIXED_MODES.items():
        start = next(e for e in _events(out, k) if e["event"] == "start")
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
    assert res["formation_rms_during_m"] > 0.1, res  # the formation gave way ...
    # ... and re-formed (measured 0.077 m with the four modes mixed; the default mode alone, as
    # make demo flies it, 0.005 m)
    assert res["formation_rms_m"] < REFORM_THRESHOLD_M, res
    assert res["reform_time_s"] is not None, res


def test_kill_one_companion_then_restart_it(tmp_path):
    """SIGKILL companion 7 mid-flight: its vehicle goes to the offboard-loss failsafe, the
    others see it leave within a second and fly on without it; restarted, it rejoins."""
    path = _scenario(
        tmp_path,
        "paper_delta_obstacles",
        obstacles=[],
        duration_s=26.0,
        mission=FAST,
        trajectory={"kind": "line", "start_m": [0.0, 0.0, 12.0], "velocity_mps": [0.0, 1.0, 0.0]},
    )
    victim = 7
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
    res, _launch = _fly(path, out, during=during)
    assert res["collisions"] == 0, res["collision_events"]
    # every other companion noticed the leave within 1 s (liveliness over Zenoh)
    for k in range(7):
        leaves = [e for e in _events(out, k) if e["event"] == "peer_leave" and e["peer"] == victim]
        assert leaves, f"companion {k} never saw {victim} leave"
        assert leaves[0]["wall_s"] - marks["kill_wall"] < 1.0
        forms = [e["members"] for e in _events(out, k) if e["event"] == "formation"]
        assert [0, 1, 2, 3, 4, 5, 6] in forms  # re-formed without it
        joins = [
            e
            for e in _events(out, k)
            if e["event"] == "peer_join"
            and e["peer"] == victim
            and e["wall_s"] > marks["kill_wall"]
        ]
        assert joins, f"companion {k} never saw {victim} come back"
        assert forms[-1] == list(range(8))  # and took it back
    # the vehicle went to the offboard-loss failsafe in the simulator
    run = np.load(out / "sim_run.npz")
    names = [str(x) for x in run["mode_names"]]
    # PX4's offboard loss after COM_OF_LOSS_T = 1 s of sim time (1.7 s of wall at 0.6)
    after = (run["wall_time_s"] > marks["kill_wall"] + 1.5 / LIVE_SPEED) & (
        run["wall_time_s"] < marks["restart_wall"]
    )
    modes = {names[i] for i in run["mode_index"][after, victim]}
    assert modes and "OFFBOARD" not in modes, modes
    # restarted: it flew offboard again before the landing
    back = run["wall_time_s"] > marks["restart_wall"] + 3.0 / LIVE_SPEED
    assert "OFFBOARD" in {names[i] for i in run["mode_index"][back, victim]}


#: The modes a GCS selects, as HEARTBEAT custom_mode values and DO_SET_MODE parameters.
GCS_HOLD = {"px4": (4, 3), "ardupilot": (5, None)}  # AUTO.LOITER / LOITER
GCS_LAND = {"px4": (4, 6), "ardupilot": (9, None)}  # AUTO.LAND / LAND


def _gcs_mode(flavour: str, custom_mode: int) -> tuple:
    if flavour == "px4":
        return (custom_mode >> 16) & 0xFF, (custom_mode >> 24) & 0xFF
    return custom_mode, None


@pytest.mark.parametrize("autopilot", ["px4", "ardupilot"])
def test_the_gcs_has_the_last_word(tmp_path, autopilot):
    """A ground station on the simulator's GCS link (as QGroundControl on 14550) switches the
    vehicle to Hold mid-mission: it stays in Hold (the companion yields, tells the GCS why, and
    requests nothing). The GCS then lands it: it disarms and stays disarmed to the end of the
    mission (no re-arm, no take-off, no LAND of the companion's)."""
    from pymavlink import mavutil

    from companion.launcher import free_udp_block

    mission = FAST_SINGLE | {"land_at_s": 36.0}  # the GCS's landing from 5 m: about 10 s
    low = yaml.safe_load((CONFIG_DIR / "single_figure_eight.yaml").read_text())["trajectory"]
    low["centre_m"] = [0.0, 0.0, 5.0]
    path = _scenario(tmp_path, "single_figure_eight", obstacles=[], mission=mission, trajectory=low)
    port = free_udp_block(1)
    gcs = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255)
    seen: list[tuple[float, bool, tuple]] = []  # (tau, armed, mode) of every vehicle HEARTBEAT
    texts: list[str] = []

    def drain(launch: Launch) -> None:
        while (m := gcs.recv_match(blocking=False)) is not None:
            if m.get_type() == "STATUSTEXT":  # the autopilot's, and the companion's forwarded
                texts.append(m.text)
            elif m.get_type() == "HEARTBEAT" and m.get_srcSystem() == m.get_srcComponent() == 1:
                armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                seen.append((launch.tau(), armed, _gcs_mode(autopilot, m.custom_mode)))

    def until(launch: Launch, pred, timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            drain(launch)
            if pred():
                return True
            time.sleep(0.05)
        return False

    def select(launch: Launch, mode: tuple) -> bool:
        """DO_SET_MODE from the GCS, once a second until the vehicle's HEARTBEAT shows it."""
        main, sub = mode
        custom = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        for _ in range(10):
            gcs.mav.command_long_send(1, 1, 176, 0, custom, main, sub or 0, 0, 0, 0, 0)
            if until(launch, lambda: seen[-1][2] == mode, 1.0):
                return True
        return False

    marks: dict[str, float] = {}
    # ArduCopter flies attitude and thrust here: the companion must set GUID_OPTIONS bit 3
    # first, or the vehicle would read the thrust as a climb rate and sink
    modes = "attitude_thrust" if autopilot == "ardupilot" else None

    def during(launch: Launch) -> None:
        assert until(launch, lambda: launch.tau() > mission["trajectory_at_s"] + 2.0, 120.0)
        assert seen and seen[-1][2] == ({"px4": (6, 0), "ardupilot": (4, None)}[autopilot])
        marks["hold"] = launch.tau()
        assert select(launch, GCS_HOLD[autopilot])
        # four seconds of mission time: the companion's chance to fight
        until(launch, lambda: launch.tau() > marks["hold"] + 5.0, 30.0)
        marks["land"] = launch.tau()
        assert select(launch, GCS_LAND[autopilot])
        assert until(launch, lambda: not seen[-1][1], 60.0)  # landed and disarmed
        marks["down"] = launch.tau()
        assert marks["down"] < mission["land_at_s"] - 1.0, marks
        until(launch, lambda: launch.tau() > mission["land_at_s"] + 4.0, 60.0)

    try:
        # twice real time: one vehicle needs about half a core so (measured 55 s at speed 1)
        res, _ = _fly(
            path,
            tmp_path / "run",
            autopilot,
            during=during,
            speed=2.0,
            gcs_port=port,
            setpoint_modes=modes,
        )
    finally:
        gcs.close()
    held = [mode for tau, _, mode in seen if marks["hold"] + 1.5 < tau < marks["land"]]
    assert held and set(held) == {GCS_HOLD[autopilot]}, held  # left in Hold
    after = [armed for tau, armed, _ in seen if tau > marks["down"] + 0.5]
    assert after and not any(after), "re-armed after the GCS landed it"
    assert seen[-1][0] > mission["land_at_s"] + 3.0  # watched into the land phase
    assert any("flowswarm: yielded to" in t for t in texts), texts  # the GCS was told
    events = _events(tmp_path / "run", 0)
    kinds = [e["event"] for e in events]
    assert "authority_yielded" in kinds and "authority_grounded" in kinds
    if modes == "attitude_thrust":
        assert [e["thrust_is_thrust"] for e in events if e["event"] == "guid_options"] == [True]
        run = np.load(tmp_path / "run" / "sim_run.npz")
        tau = run["t_s"] - (run["obstacle_t0_s"] - mission["trajectory_at_s"])
        flying = (tau > mission["trajectory_at_s"]) & (tau < marks["hold"])
        z = run["position_enu_m"][flying, 0, 2]
        assert z.size and np.all(np.abs(z - 5.0) < 0.5), (z.min(), z.max())  # held, not sinking
    assert kinds.count("takeoff") == 1 and "land" not in kinds
    assert res["collisions"] == 0

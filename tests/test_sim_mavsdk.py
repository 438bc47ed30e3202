"""MAVSDK 4.x (native binding), unchanged, flies the simulator run as a subprocess in real time.

One flight (~35 s): connect, wait for health (global position and home), set the takeoff
altitude (PARAM_SET REAL32, exact echo), arm, take off, offboard position to a point 5 m north
(within 0.3 m), offboard velocity east, land, see it disarm. Every telemetry sample MAVSDK
delivered is then checked against the simulator's ground truth from its run file, matched by
the wall clock (``time.time()``, which the simulator's run file carries with every row):

- ``position_velocity_ned``: within 0.10 m and 0.15 m/s of the truth at one instant;
- ``attitude_euler``: within 2 deg of the truth at one instant;
- ``armed``, ``flight_mode``, ``in_air``: equal to the truth at one instant.

"One instant" is a row of the truth (recorded at 50 Hz; LOCAL_POSITION_NED is 30 Hz, HEARTBEAT
1 Hz) no later than the sample's arrival and no earlier than the row matched by the previous
sample: what MAVSDK delivered is the true flight, in order, never ahead of it. How late a
sample arrives depends on how loaded the machine is, so it is not asserted, except that no
sample may be older than ``MAX_AGE_S`` (a frozen stream fails).

Both flights are marked ``live``: each runs the simulator in real time. The second injects a
GPS failure with MAVSDK's Failure plugin, as PX4's ``test/mavsdk_tests`` do: refused while
``SYS_FAILURE_EN`` is 0, enabled through the Param plugin, then GPS OFF in Hold: the health
loses global and local position, the flight mode leaves Hold for Land (PX4's Descend shows as
AUTO.LAND), LOCAL_POSITION_NED stops, a STATUSTEXT says why, and the vehicle lands and
disarms; every step a predicate with a timeout.
"""

from __future__ import annotations

import asyncio
import json
import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.failure import (
    FailureAsync,
    FailureError,
    FailureResult,
    FailureType,
    FailureUnit,
)
from mavsdk.asyncio.plugins.offboard import (
    OffboardAsync,
    PositionNedYaw,
    VelocityNedYaw,
)
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync

from companion import frames
from companion.mavconst import px4_custom_mode
from flowswarm_lab.ports import free_udp_port

REPO = Path(__file__).resolve().parent.parent
POS_TOL_M, VEL_TOL_MPS, ATT_TOL_DEG = 0.10, 0.15, 2.0
#: The oldest a delivered sample may be: three HEARTBEAT periods (the 30-50 Hz streams arrive
#: within tens of milliseconds on an idle machine, later on a saturated one).
MAX_AGE_S = 3.0
#: A sample may arrive this much after the truth row it matches was written (the run file's
#: wall clock is read once a record, the arrival time once a sample).
CLOCK_SLACK_S = 0.02
#: Rejections a correct client can cause (asking for something the simulator does not have).
BENIGN_REJECTIONS = {"unsupported_command", "unsupported_stream", "unknown_param"}
FLIGHT_MODES = {
    px4_custom_mode(4, 3): FlightMode.HOLD,
    px4_custom_mode(4, 2): FlightMode.TAKEOFF,
    px4_custom_mode(4, 6): FlightMode.LAND,
    px4_custom_mode(6): FlightMode.OFFBOARD,
    px4_custom_mode(4, 5): FlightMode.RETURN_TO_LAUNCH,
}


class Samples:
    """MAVSDK telemetry with the wall-clock time (time.time()) it arrived."""

    def __init__(self) -> None:
        self.data: dict[str, list[tuple[float, object]]] = {}

    def last(self, key: str):
        return self.data[key][-1][1] if self.data.get(key) else None

    async def collect(self, key: str, gen) -> None:
        lst = self.data.setdefault(key, [])
        async for value in gen:
            lst.append((time.time(), value))


async def wait_for(pred, timeout_s: float, what: str) -> None:
    t_end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out waiting for {what}")
        await asyncio.sleep(0.05)


async def wait_armable(rec: Samples) -> None:
    """Until MAVSDK's health says global position, home and armable (as PX4's tests wait)."""
    await wait_for(
        lambda: (
            (h := rec.last("health")) is not None
            and h.is_global_position_ok
            and h.is_home_position_ok
            and h.is_armable
        ),
        20.0,
        "health",
    )


async def fly(port: int, rec: Samples) -> dict[str, float]:
    marks: dict[str, float] = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
        drone = await mavsdk.first_autopilot(timeout_s=30.0)
        assert drone is not None, "MAVSDK found no autopilot"
        action, offboard, tel = ActionAsync(drone), OffboardAsync(drone), TelemetryAsync(drone)
        tasks = [
            asyncio.create_task(rec.collect(k, g))
            for k, g in (
                ("pv", tel.subscribe_position_velocity_ned()),
                ("euler", tel.subscribe_attitude_euler()),
                ("in_air", tel.subscribe_in_air()),
                ("armed", tel.subscribe_armed()),
                ("mode", tel.subscribe_flight_mode()),
                ("health", tel.subscribe_health()),
            )
        ]
        try:
            await wait_armable(rec)
            await action.set_takeoff_altitude(5.0)  # PARAM_SET MIS_TAKEOFF_ALT, REAL32
            assert await action.get_takeoff_altitude() == pytest.approx(5.0)
            await action.arm()
            await action.takeoff()
            await wait_for(
                lambda: (p := rec.last("pv")) is not None and p.position.down_m < -4.2,
                15.0,
                "takeoff",
            )
            await wait_for(lambda: rec.last("mode") == FlightMode.HOLD, 5.0, "Hold")
            await asyncio.sleep(1.0)
            p0 = rec.last("pv").position
            await offboard.set_position_ned(PositionNedYaw(p0.north_m, p0.east_m, p0.down_m, 0.0))
            await offboard.start()
            target = np.array([p0.north_m + 5.0, p0.east_m, p0.down_m])
            await offboard.set_position_ned(PositionNedYaw(*target.tolist(), 0.0))

            def near() -> bool:
                p = rec.last("pv").position
                return np.linalg.norm([p.north_m, p.east_m, p.down_m] - target) < 0.3

            await wait_for(near, 15.0, "the point 5 m north")
            marks["reached"] = time.time()
            await asyncio.sleep(1.5)
            marks["velocity"] = time.time()
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))
            await asyncio.sleep(3.0)
            marks["velocity_end"] = time.time()
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await asyncio.sleep(1.0)
            await action.land()
            await wait_for(lambda: rec.last("mode") == FlightMode.LAND, 5.0, "Land")
            await wait_for(lambda: rec.last("armed") is False, 30.0, "auto-disarm")
            marks["disarmed"] = time.time()
            await wait_for(lambda: rec.last("in_air") is False, 5.0, "on ground")
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    return marks


def match_in_order(t_truth: np.ndarray, samples, ok_of, what: str) -> None:
    """The truth row each sample equals (``ok_of(sample)``: a boolean per row), in order: no
    row after the sample's arrival, none before the previous sample's row, none older than
    ``MAX_AGE_S``."""
    first = 0
    for t, sample in samples:
        ok = ok_of(sample)
        ok[:first] = False
        ok &= (t_truth <= t + CLOCK_SLACK_S) & (t_truth >= t - MAX_AGE_S)
        assert ok.any(), (what, t - t_truth[0], sample)
        first = int(np.argmax(ok))  # the earliest fitting row keeps every later one possible


@pytest.mark.live
def test_mavsdk_flight_matches_ground_truth(tmp_path):
    port = free_udp_port()
    log_path = tmp_path / "sim.log"
    cmd = [
        sys.executable,
        "-m",
        "sim_bridge",
        "--vehicles",
        "1",
        "--base-port",
        str(port),
        "--api-local-port-base",
        "0",
        "--gcs-port",
        "0",
        "--bind",
        "127.0.0.1",
        "--speed",
        "1",
        "--no-zenoh",
        "--status-period",
        "5",
        "--out",
        str(tmp_path),
    ]
    rec = Samples()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
        try:
            marks = asyncio.run(asyncio.wait_for(fly(port, rec), timeout=100.0))
        finally:
            proc.send_signal(signal.SIGINT)  # clean shutdown: the run file is written
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    sim_log = log_path.read_text()
    assert proc.returncode == 0, sim_log
    run = np.load(tmp_path / "sim_run.npz")
    tw = run["wall_time_s"]
    origin = run["local_origin_enu_m"][0]
    pos_ned = frames.enu_to_ned(run["position_enu_m"][:, 0] - origin)
    vel_ned = frames.enu_to_ned(run["velocity_enu_mps"][:, 0])
    eul = np.degrees(
        frames.euler_from_quat_ned_frd(frames.quat_enu_flu_to_ned_frd(run["quaternion_wxyz"][:, 0]))
    )
    armed = run["armed"][:, 0]
    modes = [FLIGHT_MODES.get(int(m)) for m in run["custom_mode"][:, 0]]
    in_air = run["landed_state"][:, 0] != 1

    # the flight happened in the simulator as MAVSDK saw it
    i_reached = np.searchsorted(tw, marks["reached"])
    assert pos_ned[i_reached, 0] - pos_ned[0, 0] == pytest.approx(5.0, abs=0.35)
    assert pos_ned[i_reached, 2] == pytest.approx(-5.0, abs=0.35)
    sel = (tw > marks["velocity"] + 1.5) & (tw < marks["velocity_end"])
    assert np.allclose(vel_ned[sel, 1], 1.0, atol=0.15)  # east 1 m/s
    assert not armed[-1] and not in_air[-1]

    pv = rec.data["pv"]
    assert len(pv) > 300

    def pv_ok(s) -> np.ndarray:
        p = np.array([s.position.north_m, s.position.east_m, s.position.down_m])
        v = np.array([s.velocity.north_m_s, s.velocity.east_m_s, s.velocity.down_m_s])
        dp, dv = np.linalg.norm(pos_ned - p, axis=1), np.linalg.norm(vel_ned - v, axis=1)
        return (dp < POS_TOL_M) & (dv < VEL_TOL_MPS)

    def euler_ok(s) -> np.ndarray:
        d = np.array([s.roll_deg, s.pitch_deg, s.yaw_deg]) - eul
        return np.max(np.abs((d + 180.0) % 360.0 - 180.0), axis=1) < ATT_TOL_DEG

    match_in_order(tw, pv, pv_ok, "position_velocity_ned")
    assert len(rec.data["euler"]) > 300
    match_in_order(tw, rec.data["euler"], euler_ok, "attitude_euler")
    for key, truth in (("armed", armed), ("in_air", in_air)):
        assert rec.data.get(key)
        match_in_order(tw, rec.data[key], lambda v, tr=truth: tr == v, key)
    modes_arr = np.array([-1 if m is None else int(m.value) for m in modes])
    match_in_order(tw, rec.data["mode"], lambda v: modes_arr == int(v.value), "flight_mode")
    seen_modes = {value for _, value in rec.data["mode"]}
    assert {FlightMode.HOLD, FlightMode.TAKEOFF, FlightMode.OFFBOARD, FlightMode.LAND} <= seen_modes
    # MAVSDK's traffic was all well-formed: nothing it sent was dropped as bad input
    api = json.loads(str(run["link_stats_json"]))[0]["api"]
    bad = {k: v for k, v in api["rejected"].items() if k not in BENIGN_REJECTIONS}
    assert not bad, (bad, api)
    assert api["stats"]["setpoints"] > 100 and math.isfinite(float(run["t_s"][-1]))
    print("api link:", api)


# ==========================================================================================
# GPS failure injected with MAVSDK's Failure plugin (PX4's failsafe tests)
# ==========================================================================================
def simulator_command(port: int, out_dir: Path) -> list[str]:
    """The simulator as the first flight runs it: one PX4 vehicle, real time, no GCS link."""
    return [
        sys.executable,
        "-m",
        "sim_bridge",
        "--vehicles",
        "1",
        "--base-port",
        str(port),
        "--api-local-port-base",
        "0",
        "--gcs-port",
        "0",
        "--bind",
        "127.0.0.1",
        "--speed",
        "1",
        "--no-zenoh",
        "--status-period",
        "5",
        "--out",
        str(out_dir),
    ]


async def fly_gps_loss(port: int, rec: Samples) -> dict[str, float]:
    marks: dict[str, float] = {}
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(f"udpin://0.0.0.0:{port}")
        drone = await mavsdk.first_autopilot(timeout_s=30.0)
        assert drone is not None, "MAVSDK found no autopilot"
        action, param, tel = ActionAsync(drone), ParamAsync(drone), TelemetryAsync(drone)
        tasks = [
            asyncio.create_task(rec.collect(k, g))
            for k, g in (
                ("pv", tel.subscribe_position_velocity_ned()),
                ("armed", tel.subscribe_armed()),
                ("mode", tel.subscribe_flight_mode()),
                ("health", tel.subscribe_health()),
                ("text", tel.subscribe_status_text()),
            )
        ]
        try:
            await wait_armable(rec)
            # PX4's default SYS_FAILURE_EN 0: MAVSDK reads it and refuses by itself
            refused = FailureAsync(drone)
            with pytest.raises(FailureError) as err:
                await refused.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
            # (were the read to fail, MAVSDK would send it and the vehicle would DENY it)
            assert err.value.result in (FailureResult.DISABLED, FailureResult.DENIED)
            refused.destroy()
            await param.set_param_int("SYS_FAILURE_EN", 1)
            assert await param.get_param_int("SYS_FAILURE_EN") == 1
            failure = FailureAsync(drone)
            await action.set_takeoff_altitude(5.0)
            await action.arm()
            await action.takeoff()
            await wait_for(
                lambda: (p := rec.last("pv")) is not None and p.position.down_m < -4.2,
                15.0,
                "takeoff",
            )
            await wait_for(lambda: rec.last("mode") == FlightMode.HOLD, 5.0, "Hold")
            marks["inject"] = time.time()
            await failure.inject(FailureUnit.SENSOR_GPS, FailureType.OFF, 0)
            await wait_for(
                lambda: not rec.last("health").is_global_position_ok, 3.0, "GPS unhealthy"
            )
            # the position failsafe after EKF2_NOAID_TOUT (5 s): the mode leaves Hold
            await wait_for(lambda: rec.last("mode") != FlightMode.HOLD, 10.0, "the failsafe")
            marks["failsafe"] = time.time()
            assert rec.last("mode") == FlightMode.LAND
            await wait_for(
                lambda: (
                    not rec.last("health").is_global_position_ok
                    and not rec.last("health").is_local_position_ok
                ),
                3.0,
                "no global and no local position",
            )
            await wait_for(
                lambda: any(
                    t.text == "Failsafe: position lost: Descend" for _, t in rec.data["text"]
                ),
                3.0,
                "the failsafe STATUSTEXT",
            )
            n_pv = len(rec.data["pv"])
            await asyncio.sleep(2.0)
            assert len(rec.data["pv"]) == n_pv, "LOCAL_POSITION_NED without a position"
            await wait_for(lambda: rec.last("armed") is False, 40.0, "landing and disarm")
            marks["disarmed"] = time.time()
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
    return marks


@pytest.mark.live
def test_mavsdk_gps_failure_injection_triggers_the_position_failsafe(tmp_path):
    port = free_udp_port()
    log_path = tmp_path / "sim.log"
    rec = Samples()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            simulator_command(port, tmp_path), cwd=REPO, stdout=log, stderr=subprocess.STDOUT
        )
        try:
            marks = asyncio.run(asyncio.wait_for(fly_gps_loss(port, rec), timeout=120.0))
        finally:
            proc.send_signal(signal.SIGINT)  # clean shutdown: the run file is written
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
    sim_log = log_path.read_text()
    assert proc.returncode == 0, sim_log
    # the ground truth agrees: Hold until the failsafe, then AUTO.LAND down to the ground
    run = np.load(tmp_path / "sim_run.npz")
    tw, modes, z = run["wall_time_s"], run["custom_mode"][:, 0], run["position_enu_m"][:, 0, 2]
    after = tw > marks["inject"]
    first_land = int(np.argmax(after & (modes == px4_custom_mode(4, 6))))
    # EKF2_NOAID_TOUT (5 s) of the simulator's clock, from the request (plus its delivery)
    dead_reckoning = run["t_s"][first_land] - np.interp(marks["inject"], tw, run["t_s"])
    assert 4.95 < dead_reckoning < 7.0, dead_reckoning
    assert np.all(modes[after & (tw < tw[first_land])] == px4_custom_mode(4, 3))  # Hold
    assert z[first_land] > 4.0 and z[-1] < 0.1 and not run["armed"][-1, 0]
    assert "Failsafe: position lost: Descend" in sim_log

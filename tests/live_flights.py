"""Helpers of the live flights (tests marked ``live``): a scenario copy with a shortened mission,
one flight through the launcher with every process checked ended, the companions' events, a
ground station on the simulator's GCS link, and an observer of a vehicle's published states.
"""

from __future__ import annotations

import json
import os
import threading
import time
from pathlib import Path

import pytest
import yaml
from pymavlink import mavutil

from companion import wire
from companion.bus import BusConfig, open_session
from companion.config import CONFIG_DIR
from companion.mavconst import px4_main_sub
from companion.mavparam import encode_param_value
from flowswarm_lab.launcher import Launch
from flowswarm_lab.ports import free_udp_block

#: The speed factor of the 8-vehicle flights (simulated s per wall s): what ``--speed auto``
#: chooses for them on an idle 2-core machine (about 0.95 of the 2 cores).
LIVE_SPEED = 0.6
FAST = {"takeoff_at_s": 1.0, "offboard_at_s": 5.0, "trajectory_at_s": 18.0}
#: The landing phase of the live flights at three times PX4's default descent rates (and
#: ArduCopter's twice): it proves nothing the default rates would, and a 20 m descent takes
#: about 8 s of the simulator's clock instead of 18.
FAST_LANDING = {
    "px4": {"MPC_Z_V_AUTO_DN": 3.0, "MPC_LAND_SPEED": 1.5},
    "ardupilot": {"WPNAV_SPEED_DN": 300.0, "LAND_SPEED": 100.0},
}
#: One vehicle forms up faster than eight (its slot is straight above its take-off point).
FAST_SINGLE = {"takeoff_at_s": 1.0, "offboard_at_s": 4.0, "trajectory_at_s": 12.0}


def scenario(tmp: Path, name: str, **changes) -> Path:
    """A copy of ``configs/<name>.yaml`` in ``tmp`` with top-level keys replaced."""
    d = yaml.safe_load((CONFIG_DIR / f"{name}.yaml").read_text())
    for key, value in changes.items():
        d[key] = value
    d["vehicle"] = str(CONFIG_DIR / d.get("vehicle", "vehicles/quad_table2.yaml"))
    path = tmp / f"{name}.yaml"
    path.write_text(yaml.safe_dump(d))
    return path


def low_figure_eight(tmp: Path, land_at_s: float) -> tuple[Path, dict]:
    """One vehicle on the figure-eight at 5 m without obstacles (its sensor still beats), the
    mission shortened: for the flights that fly a fault or a ground station."""
    mission = FAST_SINGLE | {"land_at_s": land_at_s}
    low = yaml.safe_load((CONFIG_DIR / "single_figure_eight.yaml").read_text())["trajectory"]
    low["centre_m"] = [0.0, 0.0, 5.0]
    path = scenario(tmp, "single_figure_eight", obstacles=[], mission=mission, trajectory=low)
    return path, mission


def fly(
    path: Path,
    out: Path,
    autopilot: str = "px4",
    during=None,
    setpoint_modes=None,
    zenoh: str = "peer",
    speed: float = LIVE_SPEED,
    gcs_port: int = 0,
    vehicle_args: dict[int, tuple[str, ...]] | None = None,
    signing_key_file: Path | None = None,
    secure: bool = False,
    twin: bool = False,
) -> tuple[dict, Launch]:
    """One live run: ``during(launch)`` runs while it flies; every process has ended after.
    ``twin``: the results with the batch twin's (:func:`flowswarm_lab.launcher.batch_twin`)."""
    with Launch(
        path,
        out,
        autopilot=autopilot,
        setpoint_modes=setpoint_modes,
        zenoh=zenoh,
        speed=speed,
        gcs_port=gcs_port,
        vehicle_args=vehicle_args,
        signing_key_file=signing_key_file,
        secure=secure,
        sim_params=FAST_LANDING[autopilot],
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
    res = launch.results(twin=twin)
    res["mission_completed"] = ok
    return res, launch


def events(out: Path, k: int) -> list[dict]:
    return [json.loads(x) for x in (out / f"vehicle_{k}.events.jsonl").read_text().splitlines()]


def gcs_mode(flavour: str, custom_mode: int) -> tuple:
    """A HEARTBEAT's custom_mode as the DO_SET_MODE parameters that select it."""
    if flavour == "px4":
        return px4_main_sub(custom_mode)
    return custom_mode, None


#: Modes a GCS selects or sees, as :func:`gcs_mode` tuples.
OFFBOARD = {"px4": (6, 0), "ardupilot": (4, None)}  # OFFBOARD / GUIDED
HOLD = {"px4": (4, 3), "ardupilot": (5, None)}  # AUTO.LOITER / LOITER
LAND = {"px4": (4, 6), "ardupilot": (9, None)}  # AUTO.LAND / LAND
MAV_CMD_DO_SET_MODE, MAV_CMD_INJECT_FAILURE = 176, 420
FAILURE_GPS, FAILURE_DISTANCE_SENSOR, FAILURE_BATTERY, FAILURE_MAVLINK = 4, 7, 100, 105
FAILURE_OK, FAILURE_OFF = 0, 1


class Gcs:
    """A ground station on the simulator's GCS link (as QGroundControl on UDP 14550), system
    255: it hears vehicle 1's HEARTBEATs and every STATUSTEXT (the autopilot's and the
    companion's, forwarded), selects modes, sends commands and sets parameters.

    ``seen``: (mission time, armed, mode) of every HEARTBEAT; ``texts``: (mission time, text).
    Mission time is the simulator's (its SYSTEM_TIME, once a second, flown forward at the speed
    factor in between), the clock the companion flies on: a simulator that fell behind its wall
    schedule on a loaded machine does not shift the marks against the companion's events.
    """

    def __init__(self, flavour: str = "px4") -> None:
        self.flavour = flavour
        self.port = free_udp_block(1)
        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{self.port}", source_system=255)
        self.launch: Launch | None = None
        self.seen: list[tuple[float, bool, tuple]] = []
        self.texts: list[tuple[float, str]] = []
        self._acks: list = []
        self._params: list = []
        self._clock: tuple[float, float] | None = None  # (swarm time, wall time it arrived)

    def close(self) -> None:
        self.conn.close()

    @property
    def hears_the_clock(self) -> bool:
        """Whether a SYSTEM_TIME has come (the marks then follow the simulator's clock)."""
        return self._clock is not None

    def tau(self) -> float:
        if self._clock is None:
            return self.launch.tau()
        swarm, wall = self._clock
        return swarm - self.launch.epoch + (time.time() - wall) * self.launch.speed

    def drain(self) -> None:
        while (m := self.conn.recv_match(blocking=False)) is not None:
            kind = m.get_type()
            if kind == "SYSTEM_TIME" and m.get_srcSystem() == 1 and m.time_unix_usec > 0:
                self._clock = (m.time_unix_usec * 1e-6, time.time())
            elif kind == "STATUSTEXT":
                self.texts.append((self.tau(), m.text))
            elif kind == "HEARTBEAT" and m.get_srcSystem() == m.get_srcComponent() == 1:
                armed = bool(m.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.seen.append((self.tau(), armed, gcs_mode(self.flavour, m.custom_mode)))
            elif kind == "COMMAND_ACK":
                self._acks.append(m)
            elif kind == "PARAM_VALUE":
                self._params.append(m)

    def until(self, pred, timeout_s: float) -> bool:
        """Drain until ``pred()`` holds (True) or ``timeout_s`` of wall time pass (False)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.drain()
            if pred():
                return True
            time.sleep(0.05)
        return False

    def wait_tau(self, tau: float, timeout_s: float = 120.0) -> None:
        assert self.until(lambda: self.tau() >= tau, timeout_s), f"mission time {tau} never came"

    def mode(self) -> tuple | None:
        return self.seen[-1][2] if self.seen else None

    def armed(self) -> bool | None:
        return self.seen[-1][1] if self.seen else None

    def heard(self, text: str, since_tau: float = -1e9) -> float | None:
        """Mission time of the first STATUSTEXT containing ``text`` heard after ``since_tau``."""
        return next((t for t, s in self.texts if text in s and t >= since_tau), None)

    def command(self, command: int, *params: float) -> int | None:
        """COMMAND_LONG to vehicle 1 until its COMMAND_ACK (3 tries); the result, or None."""
        p = [float(x) for x in params] + [0.0] * (7 - len(params))
        for confirmation in range(3):
            self._acks.clear()
            self.conn.mav.command_long_send(1, 1, command, confirmation, *p)
            if self.until(lambda: any(a.command == command for a in self._acks), 1.5):
                return next(a.result for a in self._acks if a.command == command)
        return None

    def inject(self, unit: int, failure_type: int, instance: int = 0) -> int | None:
        return self.command(MAV_CMD_INJECT_FAILURE, unit, failure_type, instance)

    def set_int_param(self, name: str, value: int) -> bool:
        """PARAM_SET of an INT32 (PX4's bytewise encoding) until the vehicle echoes it."""
        ptype = mavutil.mavlink.MAV_PARAM_TYPE_INT32
        raw = encode_param_value(value, ptype, bytewise=self.flavour == "px4")
        for _ in range(3):
            self._params.clear()
            self.conn.mav.param_set_send(1, 1, name.encode(), raw, ptype)
            if self.until(lambda: any(p.param_id == name for p in self._params), 1.5):
                got = next(p for p in self._params if p.param_id == name)
                return got.param_value == raw or got.param_value == float(value)
        return False

    def select(self, mode: tuple) -> bool:
        """DO_SET_MODE, once a second until the vehicle's HEARTBEAT shows ``mode``."""
        main, sub = mode
        custom = mavutil.mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        for _ in range(10):
            self.conn.mav.command_long_send(
                1, 1, MAV_CMD_DO_SET_MODE, 0, custom, main, sub or 0, 0, 0, 0, 0
            )
            if self.until(lambda: self.mode() == mode, 1.0):
                return True
        return False


class StateObserver:
    """Vehicle ``k``'s published states as a peer hears them: a Zenoh client of the run's
    router (``Launch(zenoh="router")``), recording (mission time of arrival, state); it can
    also forge states, as any participant of an open network can."""

    def __init__(self, launch: Launch, k: int, swarm: str = "flowswarm", clock=None) -> None:
        """``clock``: the mission time of an arrival (default ``launch.tau``; a :class:`Gcs`'s
        ``tau`` follows the simulator's own clock)."""
        self.launch = launch
        self.clock = clock or launch.tau
        self.states: list[tuple[float, wire.VehicleState]] = []
        self._lock = threading.Lock()
        cfg = BusConfig(
            swarm=swarm, mode="client", connect=(launch.sim_zenoh,), connect_timeout_ms=30_000
        )
        self.swarm = swarm
        self.session = open_session(cfg)
        self._sub = self.session.declare_subscriber(wire.state_key(swarm, k), self._on_state)

    def _on_state(self, sample) -> None:
        state = wire.decode_state(bytes(sample.payload.to_bytes()))
        with self._lock:
            self.states.append((self.clock(), state))

    def between(self, t0: float, t1: float) -> list[wire.VehicleState]:
        with self._lock:
            return [s for t, s in self.states if t0 <= t <= t1]

    def latest(self) -> wire.VehicleState | None:
        with self._lock:
            return self.states[-1][1] if self.states else None

    def first(self) -> wire.VehicleState | None:
        with self._lock:
            return self.states[0][1] if self.states else None

    def forge(self, state: wire.VehicleState) -> None:
        """Publish ``state`` on its vehicle's key, as anybody on the network can."""
        key = wire.state_key(self.swarm, state.vehicle_id)
        self.session.put(key, wire.encode_state(state))

    def close(self) -> None:
        self._sub.undeclare()
        self.session.close()

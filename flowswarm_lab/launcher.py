"""``flowswarm up SCENARIO --out DIR``: the main job. Starts the simulator and one companion process
per vehicle, shows progress while the mission runs (take off, form up, fly the trajectory through
the obstacles, land), stops every process it started, then prints a results table and writes
``DIR/results.json`` and the paper-style figures.

Everything talks over real sockets on 127.0.0.1: MAVLink over UDP between the simulator and each
companion (ports chosen free at run time unless given), Zenoh between the companions and the
simulator's sensors (peer mode, explicit endpoints, no multicast).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.acl import SIMULATOR_CN, vehicle_cn
from companion.guidance.law import Formation
from companion.guidance.setpoints import SETPOINT_MODES
from companion.mavsign import read_key
from companion.mission import MissionTimeline
from companion.records import read_ticks, write_atomic
from companion.scenario import Scenario, load_scenario, scenario_from_dict, with_sources
from flowswarm_lab.metrics import (
    REFORM_THRESHOLD_M,
    encounter_reach_m,
    encounter_window,
    formation_windows,
    vehicle_margins,
)
from flowswarm_lab.ports import free_tcp_port, free_udp_block


def warm_up_kernel() -> float:
    """Compile (or load from cache) the simulator's and the guidance's numba kernels in this
    process, so that the simulator and the companions start in well under a second each instead
    of all compiling at once. Returns the seconds it took."""
    t0 = time.perf_counter()
    from companion.config import load_vehicle
    from companion.guidance import law
    from sim_bridge.flight_stack import Swarm

    Swarm(load_vehicle(), 1, positions_enu_m=np.zeros((1, 3))).step(2)
    law.warm_up()
    return time.perf_counter() - t0


#: Mission time 0 comes this many seconds of swarm time after the simulator's clock starts.
CLOCK_MARGIN_S = 3.0
#: The simulator waits at most this long (wall s) for every companion before it starts anyway.
CLIENT_WAIT_S = 300.0

#: The CPU a live run needs at real time, in cores, measured on the reference machine (2-core
#: AMD EPYC VM, ``make bench``'s whole-stack rows: 13.7 % of a core per companion with 7 peers
#: sharing at 5 Hz, 24 % for the simulator of 8): per companion, a fixed part (MAVLink, the law,
#: records) and a part per peer whose states it takes; the simulator, a fixed part and a part
#: per vehicle.
COMPANION_CORES, COMPANION_CORES_PER_PEER = 0.12, 0.0025
SIM_CORES, SIM_CORES_PER_VEHICLE = 0.05, 0.024
#: :func:`machine_factor`'s workload took this long on the reference machine, s.
REFERENCE_WORKLOAD_S = 6.4e-3
#: The automatic speed keeps the live run's estimated load within this share of the free cores.
AUTO_SPEED_BUDGET = 0.5
#: Speeds the automatic choice rounds down to.
SPEED_STEPS = (1.0, 0.8, 0.6, 0.5, 0.4, 0.3, 0.25, 0.2, 0.15, 0.1, 0.05)


def _workload() -> None:
    a = np.zeros(3)
    for _ in range(100):
        a = np.cross(a + 1.0, np.ones(3)) * 0.5


def machine_factor(samples: int = 25) -> float:
    """How many times slower than the reference machine this one runs small numpy work after a
    sleep (the way a companion's tick runs: a wake-up on cold caches); median of ``samples``."""
    times = []
    for _ in range(samples):
        time.sleep(0.01)
        t0 = time.perf_counter()
        _workload()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) / REFERENCE_WORKLOAD_S


def _cpu_times() -> tuple[float, float]:
    """(busy, total) jiffies of the whole machine (Linux /proc/stat)."""
    with open("/proc/stat") as f:
        vals = [float(x) for x in f.readline().split()[1:]]
    idle = vals[3] + (vals[4] if len(vals) > 4 else 0.0)  # idle + iowait
    return sum(vals) - idle, sum(vals)


def busy_cores(window_s: float = 0.5) -> float:
    """How many cores other work keeps busy now: /proc/stat over ``window_s`` (elsewhere the
    1-minute load average)."""
    try:
        b0, t0 = _cpu_times()
        time.sleep(window_s)
        b1, t1 = _cpu_times()
    except (OSError, ValueError, IndexError):
        return os.getloadavg()[0] if hasattr(os, "getloadavg") else 0.0
    cores = os.cpu_count() or 1
    return cores * (b1 - b0) / max(t1 - t0, 1e-9)


def estimated_cores(n: int) -> float:
    """Cores the live run of ``n`` vehicles needs at real time on the reference machine."""
    return n * (COMPANION_CORES + COMPANION_CORES_PER_PEER * (n - 1)) + (
        SIM_CORES + SIM_CORES_PER_VEHICLE * n
    )


@dataclass(frozen=True)
class SpeedChoice:
    speed: float
    why: str


def choose_speed(n: int) -> SpeedChoice:
    """The speed factor that keeps a live run of ``n`` vehicles within :data:`AUTO_SPEED_BUDGET`
    of this machine's free cores: the cores it needs at real time (:func:`estimated_cores`,
    scaled by :func:`machine_factor`) against the cores this process may use less those busy
    now (:func:`busy_cores`), rounded down to :data:`SPEED_STEPS`."""
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = busy_cores()
    free = max(float(cores or 1) - load, 0.5)
    factor = min(max(machine_factor(), 0.25), 4.0)
    need = estimated_cores(n) * factor
    ideal = AUTO_SPEED_BUDGET * free / need
    speed = next((x for x in SPEED_STEPS if x <= ideal), SPEED_STEPS[-1])
    why = (
        f"{n} companions + simulator need about {need:.2f} cores at real time here "
        f"(machine factor {factor:.2f}); {cores} cores, {free:.1f} free ({load:.2f} busy); "
        f"kept within {AUTO_SPEED_BUDGET:.0%} of the free cores"
    )
    return SpeedChoice(speed, why)


@dataclass
class Procs:
    sim: subprocess.Popen | None = None
    companions: dict[int, subprocess.Popen] | None = None

    def all(self) -> list[subprocess.Popen]:
        out = [] if self.sim is None else [self.sim]
        return out + list((self.companions or {}).values())


#: What a run leaves in its folder: a new run clears these first (a companion restarted within
#: a run appends to its own, which is what keeps its records across the restart).
RUN_FILES = (
    "vehicle_*.events.jsonl",
    "vehicle_*.tlog",
    "vehicle_*.authority.json",
    "vehicle_*.ticks",
    "companion_*.log",
    "sim.log",
    "sim_run.npz",
    "results.json",
)


def clear_run(out: Path) -> None:
    """Remove a previous run's records from ``out`` (nothing else in it)."""
    for pattern in RUN_FILES:
        for p in out.glob(pattern):
            if p.is_dir():
                shutil.rmtree(p)
            else:
                p.unlink()


def stop_process(p: subprocess.Popen, timeout_s: float = 10.0) -> int | None:
    """SIGTERM, then SIGKILL after ``timeout_s``; always reaped. Returns the exit code."""
    if p.poll() is None:
        p.send_signal(signal.SIGTERM)
        try:
            p.wait(timeout_s)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(5.0)
    return p.returncode


class Launch:
    """One live run: the processes, their ports, the epoch. Usable from tests."""

    def __init__(
        self,
        scenario: str | Path,
        out_dir: str | Path,
        autopilot: str = "px4",
        base_port: int | None = None,
        startup_margin_s: float | None = None,
        setpoint_modes: str | dict[int, str] | None = None,
        zenoh: str = "peer",
        speed: float = 1.0,
        companion_args: tuple[str, ...] = (),
        gcs_port: int = 0,
        obstacle_sources: str | None = None,
        vehicle_args: dict[int, tuple[str, ...]] | None = None,
        signing_key_file: str | Path | None = None,
        secure: bool = False,
        sim_params: dict[str, float] | None = None,
    ):
        """``setpoint_modes``: one mode for every companion, or a mode per vehicle id (the
        others fly the scenario's ``setpoints.mode``); None: the scenario's.

        ``zenoh``: ``"peer"`` (default): the companions and the simulator form a peer mesh
        (each companion listens on a free port and seeds from the simulator's). ``"router"``:
        the simulator's Zenoh session is a router and every companion a client of it, one link
        each (fewer messages to wake up for; ``make bench``'s "zenoh network alone" rows, 8
        vehicles at 50 Hz: 45-56 % of a core as peers, 34-37 % through the router).

        ``gcs_port``: the simulator's GCS link sends every vehicle to UDP 127.0.0.1 on it (as to
        QGroundControl on 14550); 0 (default): no GCS link.

        ``obstacle_sources``: ``sensing.sources`` for the simulator and every companion
        (comma-separated: zenoh, adsb, range); None: the scenario's.

        ``vehicle_args``: more arguments for one companion (vehicle id -> arguments), after
        ``companion_args`` (e.g. its own ``--obstacle-sources``).

        ``signing_key_file``: MAVLink 2 signing on every autopilot link (the simulator's and
        every companion's ``--mavlink-signing-key``).

        ``secure``: the swarm's Zenoh network with mutual TLS and access control
        (:mod:`companion.acl`): credentials made for this run in ``<out>/credentials``, every
        endpoint ``tls/``, every session applying the swarm's access control.

        ``sim_params``: autopilot parameters set on every simulated vehicle (``--param``)."""
        self.gcs_port = int(gcs_port)
        self._take_pace(speed, startup_margin_s)
        self._take_companion_args(companion_args, vehicle_args)
        self._take_links(signing_key_file, zenoh)
        self._take_scenario(scenario, obstacle_sources, out_dir)
        self.autopilot = autopilot
        self._take_network(base_port, secure)
        self.sim_params = dict(sim_params or {})
        self._take_setpoint_modes(setpoint_modes)
        self.procs = Procs(companions={})
        self.epoch: float | None = None
        self._t_launch: float | None = None
        self._clock_start_wall: float | None = None
        self._logs: list = []

    # --- settings ------------------------------------------------------------------------------
    def _take_pace(self, speed: float, startup_margin_s: float | None) -> None:
        """The speed factor and the startup margin."""
        if not (math.isfinite(speed) and 0.0 < speed <= 10.0):
            raise ValueError(f"speed must be in (0, 10], got {speed}")
        #: simulated seconds per wall second (the simulator's --speed; the companions follow
        #: it through the autopilots' clock)
        self.speed = float(speed)
        # The simulator holds its clock until every companion has said hello (a companion
        # spends about 2 CPU-s starting: imports, kernels, Zenoh; N of them take N s or more
        # on 2 busy cores), so however long that takes, mission time 0 is this many seconds of
        # swarm time after the clock starts: enough to hear the autopilot, set the streams and
        # fit the clock (SYSTEM_TIME comes at 1 Hz).
        self.startup_margin_s = CLOCK_MARGIN_S if startup_margin_s is None else startup_margin_s

    def _take_companion_args(
        self, companion_args: tuple[str, ...], vehicle_args: dict[int, tuple[str, ...]] | None
    ) -> None:
        """More arguments for every companion, and for one companion (vehicle id -> arguments)."""
        self.extra_companion_args = tuple(companion_args)  # appended to every companion's
        self.vehicle_args = {int(k): tuple(v) for k, v in (vehicle_args or {}).items()}

    def _take_links(self, signing_key_file: str | Path | None, zenoh: str) -> None:
        """MAVLink signing and the Zenoh mode, checked here."""
        self.signing_key_file = None if signing_key_file is None else str(signing_key_file)
        if self.signing_key_file is not None:
            read_key(self.signing_key_file)  # a bad file fails here, not in nine logs
        if zenoh not in ("peer", "router"):
            raise ValueError(f"zenoh must be 'peer' or 'router', got {zenoh!r}")
        self.zenoh = zenoh

    def _take_scenario(
        self, scenario: str | Path, obstacle_sources: str | None, out_dir: str | Path
    ) -> None:
        """The scenario (with the obstacle sources given), its mission and the output folder."""
        self.scenario_path = str(scenario)
        self.sc: Scenario = load_scenario(scenario)
        self.obstacle_sources = obstacle_sources
        if obstacle_sources is not None:
            self.sc = with_sources(self.sc, obstacle_sources)  # checked here, not in 9 logs
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.n = self.sc.n_vehicles
        self.timeline = MissionTimeline.from_dict(self.sc.raw.get("mission"), self.sc.duration_s)

    def _take_network(self, base_port: int | None, secure: bool) -> None:
        """The MAVLink ports, the simulator's Zenoh endpoint and whether the swarm runs TLS."""
        self.base_port = base_port or free_udp_block(self.n)
        self.secure = bool(secure)
        self._proto = "tls" if self.secure else "tcp"
        self.sim_zenoh = f"{self._proto}/127.0.0.1:{free_tcp_port()}"
        self.credentials: dict[str, dict[str, str]] = {}

    def _take_setpoint_modes(self, setpoint_modes: str | dict[int, str] | None) -> None:
        """One mode for every vehicle, or a mode per vehicle id."""
        if isinstance(setpoint_modes, str):
            setpoint_modes = dict.fromkeys(range(self.n), setpoint_modes)
        self.setpoint_modes: dict[int, str] = dict(setpoint_modes or {})

    # --- processes -----------------------------------------------------------------------------
    def _spawn(self, args: list[str], log_name: str) -> subprocess.Popen:
        log = open(self.out / log_name, "a", encoding="utf-8")  # noqa: SIM115 (a restart appends)
        self._logs.append(log)
        env = dict(os.environ, PYTHONUNBUFFERED="1", MAVLINK20="1")
        return subprocess.Popen(
            [sys.executable, *args], stdout=log, stderr=subprocess.STDOUT, env=env
        )

    def start(self) -> None:
        clear_run(self.out)
        if self.secure:
            from flowswarm_lab.credentials import make_credentials, swarm_names

            self.credentials = make_credentials(self.out / "credentials", swarm_names(self.n))
        warm_up_kernel()
        # The epoch is on the swarm clock (the simulator's, started at about this instant and
        # running at ``speed``): the margin is wall time for the processes to start.
        self._t_launch = time.time()
        self._clock_start_wall = None
        self.epoch = self._t_launch + self.startup_margin_s
        sim_args = [
            "-m",
            "sim_bridge",
            "--config",
            self.scenario_path,
            "--autopilot",
            self.autopilot,
            "--base-port",
            str(self.base_port),
            "--api-local-port-base",
            "0",
            "--gcs-port",
            str(self.gcs_port),
            "--gcs-local-port-base",
            "0",
            "--out",
            str(self.out),
            "--epoch",
            repr(self.epoch),
            "--zenoh-listen",
            self.sim_zenoh,
            "--zenoh-mode",
            self.zenoh,
            "--status-period",
            "5",
            "--speed",
            repr(self.speed),
            "--clock-unix0",
            repr(self._t_launch),
            "--wait-for-clients",
            repr(CLIENT_WAIT_S),
            *self._sources_args(),
            *self._security_args(SIMULATOR_CN),
            *(a for k, v in self.sim_params.items() for a in ("--param", f"{k}={v!r}")),
        ]
        self.procs.sim = self._spawn(sim_args, "sim.log")
        for k in range(self.n):
            self.start_companion(k)

    def companion_args(self, k: int) -> list[str]:
        return (
            [
                "-m",
                "companion",
                "--config",
                self.scenario_path,
                "--id",
                str(k),
                "--fc",
                f"udpin:127.0.0.1:{self.base_port + k}",
                "--epoch",
                repr(self.epoch),
                *(
                    ["--zenoh-mode", "client"]
                    if self.zenoh == "router"
                    else ["--zenoh-listen", f"{self._proto}/127.0.0.1:{free_tcp_port()}"]
                ),
                *self._security_args(vehicle_cn(k)),
                "--zenoh-connect",
                self.sim_zenoh,
                "--out",
                str(self.out),
                "-v",
            ]
            + (["--setpoint-mode", self.setpoint_modes[k]] if k in self.setpoint_modes else [])
            + self._sources_args()
            + list(self.extra_companion_args)
            + list(self.vehicle_args.get(k, ()))
        )

    def _security_args(self, name: str) -> list[str]:
        """Mutual TLS with ``name``'s certificate and the swarm's access control (secure)."""
        if not self.secure:
            return []
        c = self.credentials[name]
        return [
            "--zenoh-tls-root-ca", c["tls_root_ca"], "--zenoh-tls-cert", c["tls_cert"],
            "--zenoh-tls-key", c["tls_key"], "--zenoh-tls-mutual", "--zenoh-access-control",
        ]  # fmt: skip

    def _sources_args(self) -> list[str]:
        """The options the simulator and every companion share."""
        out = [] if self.obstacle_sources is None else ["--obstacle-sources", self.obstacle_sources]
        if self.signing_key_file is not None:
            out += ["--mavlink-signing-key", self.signing_key_file]
        return out

    def start_companion(self, k: int) -> subprocess.Popen:
        p = self._spawn(self.companion_args(k), f"companion_{k}.log")
        self.procs.companions[k] = p
        return p

    def kill_companion(self, k: int) -> None:
        p = self.procs.companions[k]
        p.send_signal(signal.SIGKILL)
        p.wait(5.0)

    def clock_started(self) -> float | None:
        """Wall time at which the simulator started its clock (it says so in its log), or None
        while it waits for the companions."""
        if self._clock_start_wall is None and self.procs.sim is not None:
            try:
                text = (self.out / "sim.log").read_text(errors="replace")
            except OSError:
                return None
            m = re.search(r"\[sim\] clock started at wall ([0-9.]+)", text)
            if m:
                self._clock_start_wall = float(m.group(1))
        return self._clock_start_wall

    def tau(self) -> float:
        """Mission time now, from the simulator's clock start and the speed factor (within a
        chunk of the companions' own when the simulator keeps pace; the results use the
        simulator's recorded clock); -inf until the clock has started."""
        start = self.clock_started()
        if self.epoch is None or start is None or self._t_launch is None:
            return -math.inf
        return self._t_launch - self.epoch + (time.time() - start) * self.speed

    def wait_done(self, progress: bool = True, extra_s: float = 40.0) -> bool:
        """Wait until every companion has exited (landed), or ``land_at + extra_s`` of mission
        time."""
        deadline_tau = self.timeline.land_at_s + extra_s
        last = -1.0
        while self.tau() < deadline_tau:
            alive = [k for k, p in self.procs.companions.items() if p.poll() is None]
            if self.clock_started() is None and time.time() - self._t_launch > CLIENT_WAIT_S + 30:
                sys.stderr.write("\nthe simulator's clock never started\n")
                return False
            if self.procs.sim is not None and self.procs.sim.poll() is not None:
                sys.stderr.write(f"\nsimulator exited early ({self.procs.sim.returncode})\n")
                return False
            if not alive and self.tau() > self.timeline.land_at_s:
                if progress:
                    sys.stderr.write("\n")
                return True
            if progress and time.monotonic() - last >= 1.0:
                last = time.monotonic()
                tau = self.tau()
                phase = self.timeline.phase(tau).value if tau >= 0 else "starting"
                if not math.isfinite(tau):
                    tau, phase = 0.0, "companions starting"
                sys.stderr.write(
                    f"\r  t = {tau:6.1f} s ({self.speed:g}x)  phase: {phase:<10}  companions "
                    f"running: {len(alive)}/{self.n}   "
                )
                sys.stderr.flush()
            time.sleep(0.2)
        return False

    def stop(self) -> None:
        for p in (self.procs.companions or {}).values():
            stop_process(p)
        if self.procs.sim is not None:
            stop_process(self.procs.sim, timeout_s=20.0)
        for log in self._logs:
            log.close()
        self._logs.clear()

    def __enter__(self) -> Launch:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.stop()

    # --- results -------------------------------------------------------------------------------
    def results(self, twin: bool = False) -> dict:
        """The run's results (:func:`evaluate_run`); ``twin``: with its batch twin's."""
        modes = set(self.setpoint_modes.values())
        mode = modes.pop() if len(modes) == 1 and len(self.setpoint_modes) == self.n else None
        return evaluate_run(self.sc, self.out, self.epoch or 0.0, self.timeline,
                            twin_mode=mode if twin else False)  # fmt: skip


def evaluate_run(
    sc: Scenario,
    out: Path,
    epoch: float,
    timeline: MissionTimeline,
    twin_mode: str | None | bool = False,
) -> dict:
    """Read the simulator's ground truth and the companions' records; compute the results;
    unless ``twin_mode`` is False, beside the batch run of the same file (:func:`batch_twin`,
    in that setpoint mode; None: the scenario's)."""
    run = np.load(out / "sim_run.npz")
    tau = _mission_time(run, epoch)
    pos = run["position_enu_m"]
    clearance = _clearances(sc, run, tau, pos, timeline)
    m = clearance.shape[2]
    n = pos.shape[1]
    in_flight = (tau >= timeline.offboard_at_s) & (tau <= timeline.land_at_s)
    separation = _separation(pos)
    slot_of, slots_agree = _slot_allocation(out, n)
    edges, lengths, dist, rms = _formation_errors(sc, pos, slot_of)
    traj = (tau >= timeline.trajectory_at_s) & (tau <= timeline.land_at_s)
    reach = encounter_reach_m(sc.guidance.buffer_m)
    enc0, enc1 = encounter_window(tau[traj], clearance[traj], reach)
    windows = formation_windows(tau[traj], rms[traj] if len(edges) else rms[:0], (enc0, enc1),
                                timeline.land_at_s)  # fmt: skip
    results = {
        "scenario": sc.name,
        "vehicles": n,
        "autopilot": str(run["autopilot"]),
        "collisions": int(run["collision_t_s"].size),
        "collision_events": _collision_events(run),
        "min_clearance_m": [round(float(clearance[in_flight, :, j].min()), 3) for j in range(m)],
        "min_separation_m": round(float(separation[in_flight].min()), 3) if n > 1 else None,
        "formation_rms_before_max_m": windows["rms_before_max_m"],
        "formation_rms_during_max_m": windows["rms_during_max_m"],
        "formation_rms_after_max_m": windows["rms_after_max_m"],
        "reform_time_s": windows["reform_time_s"],
        "slot_of": list(slot_of),
        "slots_agree": slots_agree,
        **_companion_timing(out, n),
        "encounter_s": [enc0, enc1],
    }
    if twin_mode is not False:
        results["batch_twin"] = batch_twin(sc, clearance[traj], pos[traj], slot_of, twin_mode)
    _figures(sc, out, tau, pos, run, clearance, separation, edges, lengths, dist, rms)
    return results


def batch_twin(sc: Scenario, clearance: np.ndarray, pos: np.ndarray, slot_of, mode: str | None
               ) -> dict:  # fmt: skip
    """The live flight's trajectory phase (``clearance`` (T, N, M), ``pos`` (T, N, 3)) beside
    its batch twin: the batch run of the same scenario file (quadcopters under the same flight
    stack, the same law and sensing noise model, no sockets or processes), started formed at
    the trajectory's start with vehicle k in slot ``slot_of[k]``, in setpoint mode ``mode``
    (None: the scenario's). Each obstacle's smallest clearance, each vehicle's smallest
    clearance and separation, live and in its slot in the batch run, and the largest
    differences (m). Where the live vehicles took their obstacles from ADS-B or a range sensor,
    or flew mixed setpoint modes, the twin still flies the scenario's sensing and one mode, and
    a flight whose members changed (a peer lost, slots re-allocated) has no twin: the
    differences then include that."""
    from sim_bridge.batch import run_batch

    n = pos.shape[1]
    formed = scenario_from_dict(dict(sc.raw, vehicles={"count": n, "start": "formed"}),
                                path=sc.path)  # fmt: skip
    if mode is not None:
        setpoints = dataclasses.replace(formed.setpoints, mode=mode)
        formed = dataclasses.replace(formed, setpoints=setpoints)
    rec = run_batch(formed, "quadcopter")  # vehicle j in slot j
    slot = list(slot_of)
    b_clear, b_sep = (x[slot] for x in vehicle_margins(rec.clearance_m, rec.position_m))
    clear, sep = vehicle_margins(clearance, pos)

    def listed(x: np.ndarray) -> list:
        return [round(float(v), 3) if np.isfinite(v) else None for v in x]

    def largest(a: np.ndarray, b: np.ndarray) -> float | None:
        both = np.isfinite(a) & np.isfinite(b)  # (one vehicle: no separation)
        return round(float(np.abs(a[both] - b[both]).max()), 3) if both.any() else None

    per_obstacle = clearance.min(axis=(0, 1)) if clearance.size else np.zeros(0)
    b_obstacle = rec.min_clearance_m
    return {
        "setpoint_mode": formed.setpoints.mode,
        "obstacle_clearance_live_m": listed(per_obstacle),
        "obstacle_clearance_batch_m": listed(b_obstacle),
        "obstacle_clearance_max_diff_m": largest(per_obstacle, b_obstacle),
        "clearance_live_m": listed(clear),
        "clearance_batch_m": listed(b_clear),
        "separation_live_m": listed(sep),
        "separation_batch_m": listed(b_sep),
        "clearance_max_diff_m": largest(clear, b_clear),
        "separation_max_diff_m": largest(sep, b_sep),
    }


def _mission_time(run, epoch: float) -> np.ndarray:
    """Mission time of each recorded sample, s: on the swarm clock (the simulator's
    SYSTEM_TIME, which the companions fly on); older run files without it: the wall clock."""
    if "clock_unix0_s" in run:
        return run["t_s"] + float(run["clock_unix0_s"]) - epoch
    return run["wall_time_s"] - epoch


def _clearances(
    sc: Scenario, run, tau: np.ndarray, pos: np.ndarray, timeline: MissionTimeline
) -> np.ndarray:
    """Signed surface distance of each vehicle to each obstacle at each recorded sample, m
    (samples x vehicles x obstacles)."""
    from sim_bridge.world import ObstacleWorld

    world = ObstacleWorld(sc.obstacles)
    # The obstacles' own clock, as the simulator ran them: on sim time, which pauses when the
    # simulator's loop stalls (it re-anchors instead of racing), so after a stall it is behind
    # the mission's wall clock. Runs without it (older files): the mission clock.
    if "obstacle_t0_s" in run:
        t_obs = run["t_s"] - float(run["obstacle_t0_s"])
    else:
        t_obs = tau - timeline.trajectory_at_s
    m = len(world)
    clearance = np.zeros((tau.size, pos.shape[1], m))
    if m:
        for k in range(tau.size):  # evaluation, not a tick: per recorded sample
            clearance[k] = world.surface_distance(pos[k], max(float(t_obs[k]), 0.0))
    return clearance


def _separation(pos: np.ndarray) -> np.ndarray:
    """Smallest vehicle-to-vehicle distance at each recorded sample, m (inf for one vehicle)."""
    n = pos.shape[1]
    d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
    iu = np.triu_indices(n, 1)
    return d[:, iu[0], iu[1]].min(axis=1) if n > 1 else np.full(pos.shape[0], np.inf)


def _slot_allocation(out: Path, n: int) -> tuple[tuple[int, ...], bool]:
    """The slots the companions flew to (their ``slots`` events: the last of each, as a
    restarted process keeps its predecessor's) and whether all of them agree; vehicle ``k``
    in slot ``k`` when none allocated."""
    seen = []
    for k in range(n):
        path = out / f"vehicle_{k}.events.jsonl"
        lines = path.read_text().splitlines() if path.exists() else []
        found = [e["slot_of"] for e in map(json.loads, lines) if e.get("event") == "slots"]
        if found:
            seen.append(tuple(found[-1]))
    if not seen:
        return tuple(range(n)), True
    return seen[0], all(s == seen[0] for s in seen)


def _formation_errors(sc: Scenario, pos: np.ndarray, slot_of: tuple[int, ...]) -> tuple:
    """The rigid graph's edges and lengths, the edge distances at each sample and their RMS
    error, m (vehicle k in slot ``slot_of[k]``, as flown)."""
    formation = Formation.from_slots(sc.slots_local_m[list(slot_of)])
    edges, lengths = formation.edges, formation.lengths
    if len(edges):
        dist = np.linalg.norm(pos[:, edges[:, 0]] - pos[:, edges[:, 1]], axis=-1)
        rms = np.sqrt(np.mean((dist - lengths) ** 2, axis=1))
    else:
        dist = np.zeros((pos.shape[0], 0))
        rms = np.zeros(pos.shape[0])
    return edges, lengths, dist, rms


def _collision_events(run) -> list[dict]:
    """Each collision the simulator recorded."""
    return [
        {
            "sim_t_s": round(float(t), 3),
            "kind": str(kind),
            "a": int(a),
            "b": int(b),
            "distance_m": round(float(dd), 3),
        }
        for t, kind, a, b, dd in zip(
            run["collision_t_s"],
            run["collision_kind"],
            run["collision_a"],
            run["collision_b"],
            run["collision_distance_m"],
            strict=True,
        )
    ]


#: The companions' per-tick record columns the results report, all vehicles together.
TIMING_COLUMNS = ("compute_ms", "tick_ms", "late_ms", "detection_latency_ms", "peer_latency_ms")


def tick_records(out: Path, n: int) -> tuple[dict[str, np.ndarray], list[float]]:
    """The companions' tick records (:data:`TIMING_COLUMNS`), all vehicles together: guidance
    compute time, whole loop tick and lateness, the reaction latencies (ms); and each vehicle's
    setpoint rate (Hz of mission time)."""
    cols: dict[str, list[np.ndarray]] = {c: [] for c in TIMING_COLUMNS}
    rates = []
    for k in range(n):
        rec = read_ticks(out / f"vehicle_{k}")
        for c in TIMING_COLUMNS:
            if c in rec:
                cols[c].append(rec[c])
        if "tau" in rec and rec["tau"].size > 10:
            span = rec["tau"][-1] - rec["tau"][0]
            rates.append(rec["tau"].size / span if span > 0 else 0.0)
    return {c: np.concatenate(x) if x else np.zeros(0) for c, x in cols.items()}, rates


def _companion_cpu(out: Path, n: int) -> tuple[float, float, float]:
    """The companions' CPU time, s, the longest run time, s, and the CPU time of the shared
    sensing, s, from their stop events."""
    cpu = wall = sensing = 0.0
    for k in range(n):
        ev = out / f"vehicle_{k}.events.jsonl"
        if ev.exists():
            for line in ev.read_text().splitlines():
                e = json.loads(line)
                if e.get("event") == "stop" and "cpu_s" in e:
                    cpu += e["cpu_s"]
                    sensing += e.get("sensing_cpu_s", 0.0)
                    wall = max(wall, e["run_s"])  # the process's run time
    return cpu, wall, sensing


def _pct_ms(x: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(x, q)), 3) if x.size else None


def _companion_timing(out: Path, n: int) -> dict:
    """The companions' tick times, CPU load and setpoint rate."""
    rec, rates = tick_records(out, n)
    cpu, wall, sensing = _companion_cpu(out, n)
    det, peer = rec["detection_latency_ms"], rec["peer_latency_ms"]
    return {
        "tick_p50_ms": _pct_ms(rec["compute_ms"], 50),
        "tick_p99_ms": _pct_ms(rec["compute_ms"], 99),
        "loop_tick_p99_ms": _pct_ms(rec["tick_ms"], 99),
        "tick_late_p50_ms": _pct_ms(rec["late_ms"], 50),
        "tick_late_p99_ms": _pct_ms(rec["late_ms"], 99),
        # reaction latency (swarm time): a detection's sensing instant, a peer state's
        # measurement, to the first setpoint that used it
        "detection_latency_p50_ms": _pct_ms(det, 50),
        "detection_latency_p99_ms": _pct_ms(det, 99),
        "peer_latency_p50_ms": _pct_ms(peer, 50),
        "peer_latency_p99_ms": _pct_ms(peer, 99),
        "companions_cpu_pct_of_one_core": round(100.0 * cpu / wall, 1) if wall else None,
        # shared sensing: decoding the swarm's detection batches and fusing them, per companion
        "sensing_cpu_pct_of_one_core_each": round(100.0 * sensing / wall / n, 2) if wall else None,
        "setpoint_rate_hz": round(float(np.mean(rates)), 1) if rates else None,
    }


def _figures(sc, out, tau, pos, run, clearance, separation, edges, lengths, dist, rms) -> None:
    from flowswarm_lab.plots import (
        plot_attitudes,
        plot_clearance,
        plot_distances,
        plot_trajectories,
    )
    from sim_bridge.batch import RunRecord

    rec = RunRecord(
        scenario=sc.name,
        t_s=tau,
        position_m=pos,
        velocity_mps=run["velocity_enu_mps"],
        attitude_wxyz=run["quaternion_wxyz"],
        reference_m=pos,
        obstacle_position_m=run["obstacle_position_enu_m"],
        clearance_m=clearance,
        separation_m=separation,
        edge_distance_m=dist,
        formation_rms_m=rms,
        edges=edges,
        lengths_m=lengths,
        f_h_n=np.zeros(pos.shape[:2]),
        obstacle_names=[o.name for o in sc.obstacles],
        vehicle_radius_m=sc.vehicle.radius_m,
        model="quadcopter (live)",
    )
    radii = np.array([o.bounding_radius_m for o in sc.obstacles])
    plot_trajectories(rec, out / "trajectories.png", radii)
    if len(sc.obstacles):
        plot_clearance(rec, out / "clearance.png")
    if len(edges):
        plot_distances(rec, out / "distances.png")
    plot_attitudes(rec, out / "attitudes.png")


def print_results(r: dict, out=sys.stdout) -> None:
    rows = [
        ("collisions", r["collisions"]),
        ("min clearance to each obstacle (m)", ", ".join(map(str, r["min_clearance_m"])) or "-"),
        ("min vehicle-to-vehicle separation (m)", r["min_separation_m"]),
        ("largest formation RMS error before the encounter (m)", r["formation_rms_before_max_m"]),
        ("largest formation RMS error during the encounter (m)", r["formation_rms_during_max_m"]),
        (
            "largest formation RMS error, last 5 s before landing (m)",
            r["formation_rms_after_max_m"],
        ),
        (f"time to re-form within {REFORM_THRESHOLD_M} m (s)", r["reform_time_s"]),
        ("guidance tick p50 / p99 (ms)", f"{r['tick_p50_ms']} / {r['tick_p99_ms']}"),
        ("whole loop tick incl. MAVLink and Zenoh, p99 (ms)", r["loop_tick_p99_ms"]),
        (
            "tick lateness p50 / p99 (ms of mission time)",
            f"{r.get('tick_late_p50_ms')} / {r.get('tick_late_p99_ms')}",
        ),
        (
            "reaction latency p50 / p99 (ms): detection to setpoint",
            f"{r.get('detection_latency_p50_ms')} / {r.get('detection_latency_p99_ms')}",
        ),
        (
            "reaction latency p50 / p99 (ms): peer state to setpoint",
            f"{r.get('peer_latency_p50_ms')} / {r.get('peer_latency_p99_ms')}",
        ),
        ("setpoint stream rate achieved (Hz of mission time)", r["setpoint_rate_hz"]),
        *_twin_rows(r.get("batch_twin")),
        ("all companions' CPU (% of one core)", r["companions_cpu_pct_of_one_core"]),
        (
            "shared sensing, per companion (% of one core)",
            r.get("sensing_cpu_pct_of_one_core_each"),
        ),
    ]
    speed = f", speed factor {r['speed_factor']:g}" if r.get("speed_factor") else ""
    print(
        f"\n{r['scenario']}: {r['vehicles']} vehicles, {r['autopilot']} autopilot{speed}",
        file=out,
    )
    w = max(len(k) for k, _ in rows) + 2
    for k, v in rows:
        print(f"  {k:<{w}}{'-' if v is None else v}", file=out)


def _twin_rows(twin: dict | None) -> list[tuple[str, object]]:
    """The batch twin's rows of the results table (none without it)."""
    if twin is None:
        return []
    clear, sep = (twin[k] for k in ("clearance_max_diff_m", "separation_max_diff_m"))
    return [(
        "batch run of the same file: each vehicle within (m), clearance / separation",
        f"{'-' if clear is None else clear} / {'-' if sep is None else sep}",
    )]  # fmt: skip


def up(args: argparse.Namespace) -> int:
    out = Path(args.out)
    sc = load_scenario(args.scenario)
    if args.speed == "auto":
        choice = choose_speed(sc.n_vehicles)
        speed, how = choice.speed, f"auto: {choice.why}"
    else:
        speed, how = float(args.speed), "as given"
    launch = Launch(
        args.scenario,
        out,
        autopilot=args.autopilot,
        setpoint_modes=args.setpoint_mode,
        zenoh=args.zenoh,
        speed=speed,
        obstacle_sources=args.obstacle_sources,
        signing_key_file=args.mavlink_signing_key,
        secure=args.secure,
    )
    print(
        f"flowswarm up: {launch.sc.name}, {launch.n} vehicles ({args.autopilot}), MAVLink UDP "
        f"{launch.base_port}..{launch.base_port + launch.n - 1}, Zenoh "
        f"{'peers seeded at' if launch.zenoh == 'peer' else 'router at'} {launch.sim_zenoh}, "
        f"logs in {out}/",
        file=sys.stderr,
    )
    print(f"  speed factor {speed:g} ({how})", file=sys.stderr)
    print(
        f"  obstacle sources: {', '.join(launch.sc.sensing.sources)}"
        + ("" if args.obstacle_sources else " (the scenario's)"),
        file=sys.stderr,
    )
    tl = launch.timeline
    print(
        f"  mission: take-off at {tl.takeoff_at_s:.0f} s, form up at {tl.offboard_at_s:.0f} s, "
        f"trajectory {tl.trajectory_at_s:.0f}-{tl.land_at_s:.0f} s, then land",
        file=sys.stderr,
    )
    ok = False
    try:
        launch.start()
        ok = launch.wait_done(progress=True)
    except KeyboardInterrupt:
        sys.stderr.write("\ninterrupted: stopping every process\n")
    finally:
        launch.stop()
    try:
        r = launch.results(twin=True)
    except FileNotFoundError as exc:
        print(f"no results: {exc}", file=sys.stderr)
        return 2
    r["mission_completed"] = ok
    r["speed_factor"] = speed
    write_atomic(out / "results.json", json.dumps(r, indent=2) + "\n")
    print_results(r)
    print(f"\nresults.json and figures in {out}/", file=sys.stderr)
    return 0 if ok and r["collisions"] == 0 else 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="flowswarm", description="flowswarm command line")
    sub = ap.add_subparsers(dest="cmd", required=True)
    p_up = sub.add_parser("up", help="simulator + one companion per vehicle on a scenario")
    p_up.add_argument("scenario", help="configs/<scenario>.yaml or a bare scenario name")
    p_up.add_argument("--out", default="runs/up", help="output folder (default runs/up)")
    p_up.add_argument("--autopilot", choices=("px4", "ardupilot"), default="px4")
    p_up.add_argument(
        "--setpoint-mode",
        choices=SETPOINT_MODES,
        help="every companion's setpoint mode (default: the scenario's setpoints.mode)",
    )
    p_up.add_argument(
        "--speed",
        default="auto",
        help="simulated seconds per wall second, as PX4_SIM_SPEED_FACTOR: the simulator runs "
        "at it and the companions follow its clock; 'auto' (default) picks what this machine's "
        "free cores can fly with headroom (printed)",
    )
    p_up.add_argument(
        "--zenoh",
        choices=("peer", "router"),
        default="peer",
        help="peer: a mesh of the companions and the simulator (default); router: the "
        "simulator's session routes, every companion is its client",
    )
    p_up.add_argument(
        "--obstacle-sources",
        metavar="LIST",
        help="where obstacles come from, comma-separated: zenoh (the simulator's detections on "
        "the bus), adsb (obstacles marked traffic as ADSB_VEHICLE), range (OBSTACLE_DISTANCE "
        "from a 360 degree range sensor); default: the scenario's sensing.sources",
    )
    p_up.add_argument(
        "--mavlink-signing-key",
        metavar="FILE",
        help="MAVLink 2 signing on every autopilot link, the simulator's and the companions' "
        "(make a key with: python -m companion.mavsign FILE)",
    )
    p_up.add_argument(
        "--secure",
        action="store_true",
        help="the swarm's Zenoh network with mutual TLS and access control: credentials made "
        "for the run (<out>/credentials), each vehicle allowed to publish only its own keys",
    )
    p_cred = sub.add_parser(
        "credentials", help="make a swarm's TLS credentials (a CA, a certificate per vehicle)"
    )
    from flowswarm_lab import credentials

    credentials.add_arguments(p_cred)
    p_obs = sub.add_parser(
        "publish-obstacle",
        help="inject a test obstacle into a running swarm (a perception source over Zenoh)",
    )
    from flowswarm_lab import publish_obstacle

    publish_obstacle.add_arguments(p_obs)
    args = ap.parse_args(argv)
    if args.cmd == "up":
        return up(args)
    if args.cmd == "credentials":
        return credentials.run(args)
    if args.cmd == "publish-obstacle":
        return publish_obstacle.run(args, log=lambda s: print(s, file=sys.stderr))
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

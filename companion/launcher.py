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
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from companion.guidance.law import Formation
from companion.guidance.setpoints import SETPOINT_MODES
from companion.mission import MissionTimeline
from companion.scenario import Scenario, load_scenario

#: Formation RMS error (m) below which the formation counts as re-formed (issue's criterion).
REFORM_THRESHOLD_M = 0.15


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_block(n: int, start: int = 20000, stop: int = 60000) -> int:
    """A base port b with UDP b .. b+n-1 all free on 127.0.0.1 (checked by binding)."""
    rng = np.random.default_rng()
    for _ in range(200):
        base = int(rng.integers(start, stop - n))
        socks = []
        try:
            for i in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no block of {n} free UDP ports found")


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


@dataclass
class Procs:
    sim: subprocess.Popen | None = None
    companions: dict[int, subprocess.Popen] | None = None

    def all(self) -> list[subprocess.Popen]:
        out = [] if self.sim is None else [self.sim]
        return out + list((self.companions or {}).values())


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
    ):
        """``setpoint_modes``: one mode for every companion, or a mode per vehicle id (the
        others fly the scenario's ``setpoints.mode``); None: the scenario's.

        ``zenoh``: ``"peer"`` (default): the companions and the simulator form a peer mesh
        (each companion listens on a free port and seeds from the simulator's). ``"router"``:
        the simulator's Zenoh session is a router and every companion a client of it, one link
        each (fewer messages to wake up for; ``make bench``'s "zenoh network alone" rows, 8
        vehicles at 50 Hz: 45-56 % of a core as peers, 34-37 % through the router)."""
        if zenoh not in ("peer", "router"):
            raise ValueError(f"zenoh must be 'peer' or 'router', got {zenoh!r}")
        self.zenoh = zenoh
        self.scenario_path = str(scenario)
        self.sc: Scenario = load_scenario(scenario)
        self.out = Path(out_dir)
        self.out.mkdir(parents=True, exist_ok=True)
        self.autopilot = autopilot
        self.n = self.sc.n_vehicles
        self.base_port = base_port or free_udp_block(self.n)
        self.sim_zenoh = f"tcp/127.0.0.1:{free_tcp_port()}"
        self.timeline = MissionTimeline.from_dict(self.sc.raw.get("mission"), self.sc.duration_s)
        # Mission time 0 is this far after the launch: every process must be up by then. A
        # companion spends about 2 CPU-s starting (imports: scipy, filterpy, numba, zenoh), so
        # with N of them on this 2-core machine the last one is ready after about N s. Late
        # starts eat into the form-up (measured: companions up at tau = 4 s with 6 s of margin
        # on a loaded machine left the delta 3 m low when Table 3's obstacles arrived).
        auto_margin = max(6.0, 3.0 + self.n)
        self.startup_margin_s = auto_margin if startup_margin_s is None else startup_margin_s
        if isinstance(setpoint_modes, str):
            setpoint_modes = dict.fromkeys(range(self.n), setpoint_modes)
        self.setpoint_modes: dict[int, str] = dict(setpoint_modes or {})
        self.procs = Procs(companions={})
        self.epoch: float | None = None
        self._logs: list = []

    # --- processes -----------------------------------------------------------------------------
    def _spawn(self, args: list[str], log_name: str) -> subprocess.Popen:
        log = open(self.out / log_name, "w", encoding="utf-8")  # noqa: SIM115
        self._logs.append(log)
        env = dict(os.environ, PYTHONUNBUFFERED="1", MAVLINK20="1")
        return subprocess.Popen(
            [sys.executable, *args], stdout=log, stderr=subprocess.STDOUT, env=env
        )

    def start(self) -> None:
        warm_up_kernel()
        self.epoch = time.time() + self.startup_margin_s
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
        ]
        self.procs.sim = self._spawn(sim_args, "sim.log")
        for k in range(self.n):
            self.start_companion(k)

    def companion_args(self, k: int) -> list[str]:
        return [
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
                else ["--zenoh-listen", f"tcp/127.0.0.1:{free_tcp_port()}"]
            ),
            "--zenoh-connect",
            self.sim_zenoh,
            "--out",
            str(self.out),
            "-v",
        ] + (["--setpoint-mode", self.setpoint_modes[k]] if k in self.setpoint_modes else [])

    def start_companion(self, k: int) -> subprocess.Popen:
        p = self._spawn(self.companion_args(k), f"companion_{k}.log")
        self.procs.companions[k] = p
        return p

    def kill_companion(self, k: int) -> None:
        p = self.procs.companions[k]
        p.send_signal(signal.SIGKILL)
        p.wait(5.0)

    def tau(self) -> float:
        return time.time() - (self.epoch or time.time())

    def wait_done(self, progress: bool = True, extra_s: float = 40.0) -> bool:
        """Wait until every companion has exited (landed), or ``land_at + extra_s``."""
        deadline_tau = self.timeline.land_at_s + extra_s
        last = -1.0
        while self.tau() < deadline_tau:
            alive = [k for k, p in self.procs.companions.items() if p.poll() is None]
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
                sys.stderr.write(
                    f"\r  t = {tau:6.1f} s  phase: {phase:<10}  companions running: "
                    f"{len(alive)}/{self.n}   "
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
    def results(self) -> dict:
        return evaluate_run(self.sc, self.out, self.epoch or 0.0, self.timeline)


def _encounter_window(t: np.ndarray, clearance: np.ndarray, radius_m: float) -> tuple:
    """First and last time any vehicle has an obstacle surface within ``radius_m``."""
    near = (clearance < radius_m).any(axis=(1, 2)) if clearance.size else np.zeros(t.shape, bool)
    if not near.any():
        return None, None
    idx = np.flatnonzero(near)
    return float(t[idx[0]]), float(t[idx[-1]])


def evaluate_run(sc: Scenario, out: Path, epoch: float, timeline: MissionTimeline) -> dict:
    """Read the simulator's ground truth and the companions' records; compute the results."""
    from sim_bridge.world import ObstacleWorld

    run = np.load(out / "sim_run.npz")
    tau = run["wall_time_s"] - epoch
    pos = run["position_enu_m"]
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
    n = pos.shape[1]
    d = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
    iu = np.triu_indices(n, 1)
    in_flight = (tau >= timeline.offboard_at_s) & (tau <= timeline.land_at_s)
    separation = d[:, iu[0], iu[1]].min(axis=1) if n > 1 else np.full(tau.size, np.inf)
    formation = Formation.from_slots(sc.slots_local_m)  # vehicle k in slot k, as flown
    edges, lengths = formation.edges, formation.lengths
    if len(edges):
        dist = np.linalg.norm(pos[:, edges[:, 0]] - pos[:, edges[:, 1]], axis=-1)
        rms = np.sqrt(np.mean((dist - lengths) ** 2, axis=1))
    else:
        dist = np.zeros((tau.size, 0))
        rms = np.zeros(tau.size)
    traj = (tau >= timeline.trajectory_at_s) & (tau <= timeline.land_at_s)
    enc0, enc1 = _encounter_window(tau[traj], clearance[traj], 2.0 * (sc.guidance.buffer_m + 1.0))

    def window_rms(mask: np.ndarray) -> float | None:
        return round(float(np.max(rms[mask])), 4) if mask.any() and len(edges) else None

    before = after = during = None
    reform_time = None
    if enc0 is not None:
        before = window_rms(traj & (tau < enc0))
        during = window_rms(traj & (tau >= enc0) & (tau <= enc1))
        after_mask = traj & (tau > enc1)
        if after_mask.any() and len(edges):
            ok = after_mask & (rms < REFORM_THRESHOLD_M)
            # re-formed: from the first sample after which it stays below the threshold
            bad = np.flatnonzero(after_mask & ~ok)
            first_ok = np.flatnonzero(ok & (np.arange(tau.size) > (bad[-1] if bad.size else -1)))
            if first_ok.size:
                reform_time = round(float(tau[first_ok[0]] - enc1), 2)
            tail = after_mask & (tau >= timeline.land_at_s - 5.0)
            after = round(float(np.max(rms[tail])), 4) if tail.any() else window_rms(after_mask)
    collisions = int(run["collision_t_s"].size)
    ticks = []
    loops = []
    rates = []
    for k in range(n):
        path = out / f"vehicle_{k}.ticks.npz"
        if not path.exists():
            continue
        rec = np.load(path)
        if "compute_ms" in rec:
            ticks.append(rec["compute_ms"])
        if "tick_ms" in rec:
            loops.append(rec["tick_ms"])
        if "tau" in rec and rec["tau"].size > 10:
            span = rec["tau"][-1] - rec["tau"][0]
            rates.append(rec["tau"].size / span if span > 0 else 0.0)
    cpu = wall = 0.0
    for k in range(n):
        ev = out / f"vehicle_{k}.events.jsonl"
        if ev.exists():
            for line in ev.read_text().splitlines():
                e = json.loads(line)
                if e.get("event") == "stop" and "cpu_s" in e:
                    cpu += e["cpu_s"]
                    wall = max(wall, e["run_s"])  # the process's run time
    all_ticks = np.concatenate(ticks) if ticks else np.zeros(0)
    all_loops = np.concatenate(loops) if loops else np.zeros(0)
    results = {
        "scenario": sc.name,
        "vehicles": n,
        "autopilot": str(run["autopilot"]),
        "collisions": collisions,
        "collision_events": [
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
        ],
        "min_clearance_m": [round(float(clearance[in_flight, :, j].min()), 3) for j in range(m)],
        "min_separation_m": round(float(separation[in_flight].min()), 3) if n > 1 else None,
        "formation_rms_before_m": before,
        "formation_rms_during_m": during,
        "formation_rms_m": after,
        "reform_time_s": reform_time,
        "tick_p50_ms": round(float(np.percentile(all_ticks, 50)), 3) if all_ticks.size else None,
        "tick_p99_ms": round(float(np.percentile(all_ticks, 99)), 3) if all_ticks.size else None,
        "loop_tick_p99_ms": round(float(np.percentile(all_loops, 99)), 3)
        if all_loops.size
        else None,
        "companions_cpu_pct_of_one_core": round(100.0 * cpu / wall, 1) if wall else None,
        "setpoint_rate_hz": round(float(np.mean(rates)), 1) if rates else None,
        "encounter_s": [enc0, enc1],
    }
    _figures(sc, out, tau, pos, run, clearance, separation, edges, lengths, dist, rms)
    return results


def _figures(sc, out, tau, pos, run, clearance, separation, edges, lengths, dist, rms) -> None:
    from sim_bridge.batch import RunRecord
    from sim_bridge.plots import plot_attitudes, plot_clearance, plot_distances, plot_trajectories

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
        ("formation RMS error before encounter (m)", r["formation_rms_before_m"]),
        ("formation RMS error during encounter (m)", r["formation_rms_during_m"]),
        ("formation RMS error after encounter (m)", r["formation_rms_m"]),
        (f"time to re-form within {REFORM_THRESHOLD_M} m (s)", r["reform_time_s"]),
        ("guidance tick p50 / p99 (ms)", f"{r['tick_p50_ms']} / {r['tick_p99_ms']}"),
        ("whole loop tick incl. MAVLink and Zenoh, p99 (ms)", r["loop_tick_p99_ms"]),
        ("setpoint stream rate achieved (Hz)", r["setpoint_rate_hz"]),
        ("all companions' CPU (% of one core)", r["companions_cpu_pct_of_one_core"]),
    ]
    print(f"\n{r['scenario']}: {r['vehicles']} vehicles, {r['autopilot']} autopilot", file=out)
    w = max(len(k) for k, _ in rows) + 2
    for k, v in rows:
        print(f"  {k:<{w}}{'-' if v is None else v}", file=out)


def up(args: argparse.Namespace) -> int:
    out = Path(args.out)
    launch = Launch(
        args.scenario,
        out,
        autopilot=args.autopilot,
        setpoint_modes=args.setpoint_mode,
        zenoh=args.zenoh,
    )
    print(
        f"flowswarm up: {launch.sc.name}, {launch.n} vehicles ({args.autopilot}), MAVLink UDP "
        f"{launch.base_port}..{launch.base_port + launch.n - 1}, Zenoh "
        f"{'peers seeded at' if launch.zenoh == 'peer' else 'router at'} {launch.sim_zenoh}, "
        f"logs in {out}/",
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
        r = launch.results()
    except FileNotFoundError as exc:
        print(f"no results: {exc}", file=sys.stderr)
        return 2
    r["mission_completed"] = ok
    (out / "results.json").write_text(json.dumps(r, indent=2) + "\n")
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
        "--zenoh",
        choices=("peer", "router"),
        default="peer",
        help="peer: a mesh of the companions and the simulator (default); router: the "
        "simulator's session routes, every companion is its client",
    )
    args = ap.parse_args(argv)
    if args.cmd == "up":
        return up(args)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())

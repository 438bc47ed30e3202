"""The live rows of the benchmark table (:mod:`flowswarm_lab.bench`), each from real processes:
the real-time simulator's CPU, the Zenoh state latency between two processes, the Zenoh mesh
alone and the whole live stack over its floor; also the state publisher those rows run in
subprocesses, and the helpers that start, measure and end the processes (CPU and memory from
Linux /proc)."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.config import REPO_ROOT
from flowswarm_lab.bench_table import UNIT_CORE, UNIT_MB, UNIT_RATIO, UNIT_S, BenchConfig, Row
from flowswarm_lab.ports import free_tcp_port

# ------------------------------------------------------------------------------------------------
# The simulator serving MAVLink in real time
# ------------------------------------------------------------------------------------------------


def sim_cpu_row(cfg: BenchConfig) -> Row:
    """The simulator serving 8 vehicles' MAVLink links in real time for ``sim_cpu_s``, as a
    subprocess with no clients connected (telemetry streaming, physics at 1 kHz)."""
    import re

    from flowswarm_lab.ports import free_udp_block

    seconds = cfg.sim_cpu_s
    base = free_udp_block(8)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "sim_bridge",
            "--vehicles",
            "8",
            "--base-port",
            str(base),
            "--api-local-port-base",
            "0",
            "--gcs-local-port-base",
            "0",
            "--gcs-port",
            "0",
            "--no-zenoh",
            "--duration",
            str(seconds),
            "--status-period",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=seconds + 60,
    )
    m = re.search(r"\(([\d.]+)%\)", proc.stderr + proc.stdout)
    share = float(m.group(1)) if m else float("nan")
    return Row(
        "simulator MAVLink serving",
        "sim serving 8 MAVLink links, real time",
        "8 vehicles",
        share,
        UNIT_CORE,
        "< 25 %",
    )


# ------------------------------------------------------------------------------------------------
# Zenoh state latency between two processes
# ------------------------------------------------------------------------------------------------

_PUBLISHER_CODE = (
    "import sys; from flowswarm_lab.bench_live import zenoh_publisher_main as m; "
    "sys.exit(m(sys.argv[1:]))"
)


def zenoh_publisher_main(argv: list[str] | None = None) -> int:
    """The companion-like publisher of :func:`zenoh_latency_rows` (run in a subprocess): a peer
    :class:`~companion.bus.SwarmBus` on explicit endpoints, multicast scouting off, publishing its
    :class:`~companion.wire.VehicleState` at ``--rate-hz`` with ``send_time_s = time.time()``
    for ``--duration-s`` (the parent kills it by pid sooner)."""
    from companion.bus import BusConfig, SwarmBus
    from companion.wire import Health, Mode, VehicleState

    ap = argparse.ArgumentParser()
    ap.add_argument("--swarm", required=True)
    ap.add_argument("--id", type=int, required=True)
    ap.add_argument("--listen", action="append", default=[])
    ap.add_argument("--connect", action="append", default=[])
    ap.add_argument("--rate-hz", type=float, default=50.0)
    ap.add_argument("--duration-s", type=float, default=60.0)
    ap.add_argument("--pull", action="store_true", help="also take every peer's state, per tick")
    ap.add_argument("--mode", choices=("peer", "client", "router"), default="peer")
    a = ap.parse_args(argv)
    cfg = BusConfig(
        swarm=a.swarm, mode=a.mode, listen=a.listen, connect=a.connect, multicast_scouting=False
    )
    with SwarmBus(cfg, a.id, pull=a.pull) as bus:
        if a.mode == "router":  # routes only
            print("READY", flush=True)
            time.sleep(a.duration_s)
            return 0
        if a.pull:
            bus.subscribe_states()
        print("READY", flush=True)
        period = 1.0 / a.rate_hz
        start = time.monotonic()
        if a.pull:  # in phase on the wall clock's grid, as the companions tick
            start += period - time.time() % period
        seq = 0
        while time.monotonic() - start < a.duration_s:
            bus.publish_state(
                VehicleState(
                    vehicle_id=a.id,
                    seq=seq,
                    send_time_s=time.time(),
                    position_enu_m=(float(seq % 100), 0.0, 20.0),
                    velocity_enu_mps=(1.5, 0.0, 0.0),
                    mode=Mode.OFFBOARD,
                    health=Health.LINK_OK | Health.ARMED | Health.IN_AIR,
                )
            )
            seq += 1
            time.sleep(max(0.0, start + seq * period - time.monotonic()))
            if a.pull:
                bus.poll()
                bus.peers_snapshot()
    return 0


def _end_process(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` by its pid if it still runs, reap it, and check that it is gone."""
    if proc.poll() is None:
        try:
            os.kill(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait(timeout=10)
    if proc.returncode is None:  # pragma: no cover - wait() either reaps or raises
        raise RuntimeError(f"zenoh publisher pid {proc.pid} did not end")


def _listening_bus(swarm: str):
    """A Zenoh peer listening on a free loopback port (another port if one was taken between
    probing and binding): ``(bus, endpoint)``."""
    import zenoh

    from companion.bus import BusConfig, SwarmBus

    error: Exception | None = None
    for _ in range(3):
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        try:
            cfg = BusConfig(swarm=swarm, listen=(endpoint,), multicast_scouting=False)
            return SwarmBus(cfg, 0), endpoint
        except zenoh.ZError as exc:
            error = exc
    raise error


def _start_publisher(cfg, swarm, endpoint, first, err, ended) -> subprocess.Popen:
    """The publishing child, connected to ``endpoint``, once its first state has arrived
    (``first`` set); a child that exits first (its port taken) is reaped and another port
    tried, three times."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    for _ in range(3):
        child = f"tcp/127.0.0.1:{free_tcp_port()}"
        args = ["--swarm", swarm, "--id", "1", "--listen", child, "--connect", endpoint]
        args += ["--rate-hz", str(cfg.latency_rate_hz), "--duration-s", str(cfg.latency_s + 60.0)]
        err.seek(0)
        err.truncate()
        proc = subprocess.Popen(
            [sys.executable, "-c", _PUBLISHER_CODE, *args],
            stdout=subprocess.DEVNULL,
            stderr=err,
            env=env,
            cwd=str(REPO_ROOT),
        )
        deadline = time.monotonic() + 30.0
        while not first.wait(0.05) and proc.poll() is None:
            if time.monotonic() > deadline:
                _reap(proc, ended)
                raise TimeoutError("no state from the zenoh publisher within 30 s")
        if first.is_set():
            return proc
        _reap(proc, ended)  # it exited (e.g. its port was taken): try another port
    err.seek(0)
    raise RuntimeError(f"zenoh publisher exited: {err.read()[-2000:]}")


def _reap(proc: subprocess.Popen, ended: list[int] | None) -> None:
    """End ``proc`` by its pid and note it in ``ended``."""
    _end_process(proc)
    if ended is not None:
        ended.append(proc.pid)


def zenoh_latency_rows(cfg: BenchConfig, ended: list[int] | None = None) -> list[Row]:
    """Zenoh state latency between two processes: a subprocess publishes ``VehicleState`` at
    ``latency_rate_hz``; this process (a peer listening on a free loopback port, which the child
    connects to; the child listens on another) records ``time.time() - send_time_s`` at reception
    for ``latency_s`` after 0.5 s of warm-up: p50 and p99. The child is killed by its pid and
    reaped in every case (its pid is appended to ``ended`` once it is)."""
    from companion.bus import SwarmBus

    swarm = "bench"
    lat: list[float] = []
    recording = threading.Event()
    first = threading.Event()

    def on_state(state: Any) -> None:
        if recording.is_set():
            lat.append(time.time() - state.send_time_s)
        first.set()

    bus: SwarmBus | None = None
    proc: subprocess.Popen | None = None
    with tempfile.TemporaryFile(mode="w+") as err:
        try:
            bus, endpoint = _listening_bus(swarm)
            bus.subscribe_states(on_state)
            proc = _start_publisher(cfg, swarm, endpoint, first, err, ended)
            time.sleep(0.5)
            recording.set()
            time.sleep(cfg.latency_s)
            recording.clear()
        finally:
            if proc is not None:
                _reap(proc, ended)
            if bus is not None:
                bus.close()
    samples = np.array(lat)
    if samples.size == 0:
        raise RuntimeError("no zenoh state received while recording")
    size = f"{samples.size} msgs @ {cfg.latency_rate_hz:g} Hz"
    return [
        Row(
            "zenoh state latency",
            f"zenoh state latency p{q}",
            size,
            float(np.percentile(samples, q)),
            UNIT_S,
        )
        for q in (50, 99)
    ]


# ------------------------------------------------------------------------------------------------
# The whole live stack and its floor
# ------------------------------------------------------------------------------------------------


def _cpu_ticks(pid: int) -> int:
    """utime + stime of process ``pid`` (all its threads), in clock ticks (Linux /proc)."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return int(fields[11]) + int(fields[12])


def _resident_mb(pid: int) -> float:
    """Resident memory of process ``pid`` now (VmRSS, Linux /proc), MB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def _startup_s(out: Path, k: int, spawned_wall_s: float) -> float:
    """From companion ``k``'s process start to its clock fitted to the autopilot's (its
    ``clock`` event: imports done, autopilot heard, streams set; ready to fly), s."""
    import json

    for line in (out / f"vehicle_{k}.events.jsonl").read_text().splitlines():
        e = json.loads(line)
        if e["event"] == "clock":
            return e["wall_s"] - spawned_wall_s
    return float("nan")


def _stack_shares(
    cfg: BenchConfig, zenoh: str, companion_args: tuple[str, ...] = ()
) -> tuple[dict[str, float], dict[str, np.ndarray]]:
    """One live Table 3 flight (speed 1, the trajectory phase): CPU share (% of a core) of the
    simulator and of the companions together over ``stack_cpu_s`` (from /proc), each
    companion's resident memory (``rss_mb``, the mean) and start-up time (``startup_s``, the
    mean), and the companions' timing records (:func:`launcher.tick_records`: lateness and
    reaction latencies, ms of mission time) after they stopped."""
    import tempfile

    import yaml

    from companion.config import CONFIG_DIR
    from flowswarm_lab.launcher import Launch, tick_records

    d = yaml.safe_load((CONFIG_DIR / "paper_delta_obstacles.yaml").read_text())
    d["vehicle"] = str(CONFIG_DIR / d.get("vehicle", "vehicles/quad_table2.yaml"))
    d["mission"] = {"takeoff_at_s": 1.0, "offboard_at_s": 5.0, "trajectory_at_s": 18.0}
    d["duration_s"] = 20.0 + cfg.stack_cpu_s
    hz = os.sysconf("SC_CLK_TCK")
    with tempfile.TemporaryDirectory(prefix="flowswarm-bench-") as tmp:
        path = Path(tmp) / "stack.yaml"
        path.write_text(yaml.safe_dump(d))
        out = Path(tmp) / "run"
        with Launch(path, out, zenoh=zenoh, companion_args=companion_args) as launch:
            spawned = time.time()
            launch.start()
            while launch.tau() < 20.0:  # trajectory phase, 2 s in
                if launch.procs.sim.poll() is not None:
                    raise RuntimeError("the simulator exited")
                time.sleep(0.1)
            procs = {"sim": [launch.procs.sim]} | {
                "companions": list(launch.procs.companions.values())
            }
            pids = {k: [p.pid for p in v] for k, v in procs.items()}
            t0 = time.monotonic()
            a = {k: sum(_cpu_ticks(p) for p in v) for k, v in pids.items()}
            time.sleep(cfg.stack_cpu_s)
            b = {k: sum(_cpu_ticks(p) for p in v) for k, v in pids.items()}
            span = time.monotonic() - t0
            rss = float(np.mean([_resident_mb(p) for p in pids["companions"]]))
        startup = float(np.mean([_startup_s(out, k, spawned) for k in range(8)]))
        records, _ = tick_records(out, 8)
    shares = {k: 100.0 * (b[k] - a[k]) / hz / span for k in a}
    return shares | {"rss_mb": rss, "startup_s": startup}, records


def stack_cpu_rows(cfg: BenchConfig, zenoh: str = "peer") -> list[Row]:
    """The whole live stack on Table 3 at speed 1: the simulator and 8 companion processes
    (MAVLink over UDP, Zenoh peers or clients of the simulator's router (``zenoh``), setpoints
    at 50 Hz), CPU of every process over ``stack_cpu_s`` of the trajectory phase, from /proc.
    In the same run, the floor under a companion: the same flight with every companion's
    guidance off (``--no-guidance``: the same MAVLink streams in and setpoints out, the same
    Zenoh traffic, a position hold instead of the law). The two flights are flown in turn,
    ``stack_pairs`` times: each row is the median, the ratio the median of each pair's. Every
    process is stopped."""
    group = "whole stack, live" + ("" if zenoh == "peer" else f" (zenoh {zenoh})")
    pairs, recs, n = [], [], 8
    for _ in range(max(1, cfg.stack_pairs)):
        floor, _ = _stack_shares(cfg, zenoh, ("--no-guidance",))
        share, rec = _stack_shares(cfg, zenoh)
        pairs.append((floor, share))
        recs.append(rec)

    def pct(column: str, q: float) -> float:  # ms of mission time -> s
        x = np.concatenate([r[column] for r in recs])
        return float(np.percentile(x, q)) * 1e-3 if x.size else float("nan")

    def med(key: str, which: int = 1, per: float = 1.0) -> float:
        return float(np.median([p[which][key] / per for p in pairs]))

    each, floor_each = med("companions", per=n), med("companions", 0, per=n)
    ratio = float(np.median([s["companions"] / f["companions"] for f, s in pairs]))
    share = {k: med(k) for k in ("sim", "rss_mb", "startup_s")}
    share["companions"] = med("companions")
    whole = float(np.median([s["sim"] + s["companions"] for _, s in pairs]))
    return [
        Row(group, "simulator (8 vehicles, 1 kHz physics)", "50 Hz", share["sim"], UNIT_CORE),
        Row(group, "companion floor, each (I/O only)", "1 + 7 peers", floor_each, UNIT_CORE),
        Row(group, "companion, each (mean)", "1 + 7 peers", each, UNIT_CORE),
        Row(
            group,
            "companion / its floor",
            f"ratio, median of {len(pairs)}",
            ratio,
            UNIT_RATIO,
            "<= 1.5",
        ),
        Row(group, "companions, sum", f"{n} processes", share["companions"], UNIT_CORE),
        Row(
            group,
            "whole stack",
            f"sim + {n} companions",
            whole,
            UNIT_CORE,
            "< 100 % (one core)",
        ),
        Row(
            group, "companion resident memory", "each (mean)", share["rss_mb"], UNIT_MB,
            "< 150 MB",
        ),  # fmt: skip
        Row(
            group,
            "companion start-up (to the autopilot's clock)",
            "8 at once on the machine",
            share["startup_s"],
            UNIT_S,
        ),
        Row(group, "tick lateness p50", "mission time", pct("late_ms", 50), UNIT_S),
        Row(group, "tick lateness p99", "mission time", pct("late_ms", 99), UNIT_S),
        Row(group, "reaction: detection to setpoint p50", "mission time",
            pct("detection_latency_ms", 50), UNIT_S),
        Row(group, "reaction: detection to setpoint p99", "mission time",
            pct("detection_latency_ms", 99), UNIT_S, "< 40 ms (two ticks)"),
        Row(group, "reaction: peer state to setpoint p50", "mission time",
            pct("peer_latency_ms", 50), UNIT_S),
        Row(group, "reaction: peer state to setpoint p99", "mission time",
            pct("peer_latency_ms", 99), UNIT_S),
    ]  # fmt: skip


def mesh_floor_rows(
    cfg: BenchConfig, ended: list[int] | None = None, zenoh: str = "peer"
) -> list[Row]:
    """The Zenoh network alone, the floor under the whole-stack rows: ``mesh_n`` processes,
    each a :class:`~companion.bus.SwarmBus` publishing its state at 50 Hz in phase and taking
    every peer's (pull mode, once per tick, as a companion does), nothing else; as peers
    (``zenoh="peer"``) or as clients of one more process, a router (``"router"``, counted
    in). CPU of all of them over ``mesh_cpu_s`` from /proc, after 3 s to connect. Every
    process is killed by its pid and reaped (pids appended to ``ended``)."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(REPO_ROOT), env.get("PYTHONPATH")]))
    n = cfg.mesh_n
    ports = [free_tcp_port() for _ in range(n + 1)]
    procs: list[subprocess.Popen] = []
    hz = os.sysconf("SC_CLK_TCK")
    ep = [f"tcp/127.0.0.1:{p}" for p in ports]
    if zenoh == "router":  # the router (ep[n]), then n clients of it
        runs = [("router", ["--listen", ep[n]])] + [("client", ["--connect", ep[n]])] * n
    else:  # peer k listens on ep[k] and seeds from every earlier peer
        runs = [("peer", ["--listen", ep[k]]) for k in range(n)]
        for k, (_, links) in enumerate(runs):
            for j in range(k):
                links += ["--connect", ep[j]]
    try:
        for k, (mode, links) in enumerate(runs):
            args = ["--swarm", "benchmesh", "--id", str(k), "--pull", "--mode", mode, *links]
            args += ["--rate-hz", "50", "--duration-s", str(cfg.mesh_cpu_s + 60.0)]
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", _PUBLISHER_CODE, *args],
                    stdout=subprocess.DEVNULL,
                    stderr=subprocess.DEVNULL,
                    env=env,
                    cwd=str(REPO_ROOT),
                )
            )
        time.sleep(3.0)
        if any(p.poll() is not None for p in procs):
            raise RuntimeError("a mesh process exited early (a port taken?)")
        t0 = time.monotonic()
        a = sum(_cpu_ticks(p.pid) for p in procs)
        time.sleep(cfg.mesh_cpu_s)
        b = sum(_cpu_ticks(p.pid) for p in procs)
        span = time.monotonic() - t0
    finally:
        for p in procs:
            _reap(p, ended)
    share = 100.0 * (b - a) / hz / span
    if zenoh == "router":
        g, size = "whole stack, live (zenoh router)", f"{n} clients + router, 50 Hz"
    else:
        g, size = "whole stack, live", f"{n} peers x 50 Hz, 99 B"
    return [
        Row(g, "zenoh network alone, sum", size, share, UNIT_CORE),
        Row(g, "zenoh network alone, per vehicle", size, share / n, UNIT_CORE),
    ]

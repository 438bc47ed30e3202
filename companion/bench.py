"""Benchmarks (``make bench``): one table of the guidance kernels' times on this machine.

Times are the best of several repeats of a timed loop (``timeit``), per call. Targets are the
issues' figures for a 2-core machine. Nothing here is asserted in the tests.
"""

from __future__ import annotations

import argparse
import timeit
from collections.abc import Callable

import numpy as np


def _time(fn: Callable[[], object], repeat: int = 5) -> float:
    """Seconds per call: best of ``repeat`` loops, each about 0.2 s long (timeit's autorange)."""
    timer = timeit.Timer(fn)
    number, _ = timer.autorange()
    return min(timer.repeat(repeat=repeat, number=number)) / number


def _fmt(seconds: float) -> str:
    if seconds < 1e-3:
        return f"{seconds * 1e6:8.1f} us"
    if seconds < 1.0:
        return f"{seconds * 1e3:8.2f} ms"
    return f"{seconds:8.2f} s "


def guidance_rows() -> list[tuple[str, str, str, str]]:
    from companion.guidance.flow import (
        FlowGains,
        ObstacleSet,
        ellipsoid_flow,
        induced_velocity,
        sphere_flow,
    )
    from companion.guidance.law import Formation, LawGains, formation_command
    from companion.guidance.reference import trajectory_from_dict
    from companion.guidance.slots import assign_slots
    from companion.guidance.tracking import ObstacleTracker, TrackerConfig
    from companion.guidance.vrb import constraint_forces, edge_lengths, rigid_edges_for_slots

    rng = np.random.default_rng(0)
    rows: list[tuple[str, str, str, str]] = []

    def row(name: str, size: str, seconds: float, target: str = "") -> None:
        rows.append((name, size, _fmt(seconds), target))

    # Flow fields, 8 vehicles x 10 obstacles, broadcast (8, 1, 3) x (1, 10, 3).
    p = rng.uniform(-8, 8, (8, 1, 3))
    u = rng.normal(size=(8, 1, 3))
    op = rng.uniform(-8, 8, (1, 10, 3))
    ov = rng.normal(size=(1, 10, 3))
    row("sphere_flow", "8 x 10", _time(lambda: sphere_flow(p, u, op, ov, 2.0)), "< 30 us")
    axes = np.array([3.0, 2.0, 1.5])
    rot = np.eye(3)
    row(
        "ellipsoid_flow (Lamb)",
        "8 x 10",
        _time(lambda: ellipsoid_flow(p, u, op, ov, axes, rot)),
    )
    pos = rng.uniform(-6, 6, (8, 3))
    vel = np.tile([1.5, 0.0, 0.0], (8, 1))
    for m_obs in (1, 10, 100):
        obs = ObstacleSet.spheres(rng.uniform(-8, 8, (m_obs, 3)), rng.normal(size=(m_obs, 3)), 1.0)
        row(
            "induced_velocity (spheres)",
            f"8 x {m_obs}",
            _time(lambda obs=obs: induced_velocity(pos, vel, vel, obs, FlowGains())),
        )

    # VRB constraint forces.
    for n in (8, 32, 128, 512):
        slots = rng.uniform(-2.0 * n ** (1 / 3), 2.0 * n ** (1 / 3), (n, 3))
        edges = np.asarray(rigid_edges_for_slots(slots), dtype=np.intp)
        lengths = edge_lengths(slots, edges)
        r = slots + rng.normal(scale=0.2, size=slots.shape)
        v = rng.normal(scale=0.3, size=slots.shape)
        f = rng.normal(size=slots.shape)
        mass = np.ones(n)
        target = {8: "< 100 us", 128: "< 5 ms"}.get(n, "")
        row(
            "constraint_forces",
            f"N = {n}",
            _time(
                lambda r=r, v=v, mass=mass, e=edges, ln=lengths, f=f: constraint_forces(
                    r, v, mass, e, ln, f, 1.0, 1.0, damping=1e-3
                )
            ),
            target,
        )

    # Slot allocation.
    for n in (8, 100, 1000):
        a, b = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
        row("assign_slots", f"N = {n}", _time(lambda a=a, b=b: assign_slots(a, b)), "< 1 s")

    # Obstacle tracker: one update with 10 detections by id.
    tracker = ObstacleTracker(TrackerConfig())
    truth = rng.uniform(-10, 10, (10, 3))
    ids = np.arange(10)
    state = {"t": 0.0}

    def track_once() -> None:
        state["t"] += 0.05
        tracker.update(state["t"], truth + rng.normal(scale=0.05, size=truth.shape), ids=ids)

    row("ObstacleTracker.update", "10 tracks", _time(track_once))

    # One full tick of Algorithm 1 for an 8-vehicle delta with 2 obstacles in range.
    from companion.scenario import load_formation

    slots8 = load_formation("delta8")
    traj = trajectory_from_dict(
        {"kind": "line", "start_m": [0, 0, 20], "velocity_mps": [0, 1.5, 0]}
    )
    ref = traj(0.0)
    formation = Formation.from_slots(slots8)
    from companion.guidance.reference import vehicle_references

    r_d, v_d, _ = vehicle_references(ref, slots8)
    r8 = r_d + rng.normal(scale=0.1, size=r_d.shape)
    obs2 = ObstacleSet.spheres([[0, 6, 20], [2, 4, 20]], [[0, -0.75, 0], [-0.75, 0, 0]], 1.0)
    gains = LawGains()
    row(
        "formation_command (Alg. 1)",
        "8 veh, 2 obst",
        _time(lambda: formation_command(ref, r8, v_d, np.ones(8), formation, obs2, gains)),
    )
    # The companion's guidance tick: one vehicle with 8 peers (9 in the formation) and 10
    # tracked obstacles, Algorithm 1 for the formation plus the setpoint of the own row.
    from companion.guidance.setpoints import SetpointMapping, setpoints_from_force

    slots9 = np.vstack([slots8, [[-4.5, 0.0, 0.0]]])
    formation9 = Formation.from_slots(slots9 - slots9.mean(axis=0))
    r_d9, v_d9, _ = vehicle_references(ref, formation9.slots_local_m)
    r9 = r_d9 + rng.normal(scale=0.1, size=r_d9.shape)
    obs10 = ObstacleSet.spheres(
        r9.mean(axis=0) + rng.uniform(-9, 9, (10, 3)) * [1, 1, 0.3], rng.normal(size=(10, 3)), 1.0
    )
    mapping = SetpointMapping()
    m9 = np.full(9, 1.023)

    def tick() -> None:
        out = formation_command(ref, r9, v_d9, m9, formation9, obs10, gains)
        setpoints_from_force(out.f_cmd[:1], r9[:1], v_d9[:1], 0.0, m9[:1], mapping, 25.0)

    samples = np.array([timeit.timeit(tick, number=1) for _ in range(2000)])
    rows.append(
        (
            "companion guidance tick p50",
            "1 + 8 peers, 10 obst",
            _fmt(float(np.percentile(samples, 50))),
            "< 0.3 ms",
        )
    )
    rows.append(
        (
            "companion guidance tick p99",
            "1 + 8 peers, 10 obst",
            _fmt(float(np.percentile(samples, 99))),
            "< 1 ms",
        )
    )
    return rows


def sim_cpu_row(seconds: float = 10.0) -> tuple[str, str, str, str]:
    """The simulator serving 8 vehicles' MAVLink links in real time for ``seconds``, as a
    subprocess with no clients connected (telemetry streaming, physics at 1 kHz)."""
    import re
    import subprocess
    import sys

    from companion.launcher import free_udp_block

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
    share = f"{float(m.group(1)):.1f} % core" if m else "n/a"
    return ("sim serving 8 MAVLink links, real time", "8 vehicles", share, "< 25 %")


def print_rows(rows: list[tuple[str, str, str, str]]) -> None:
    w = max(len(r[0]) for r in rows) + 2
    head = f"{'benchmark':<{w}}{'size':<22}{'time/call':>12}   target"
    print(head)
    print("-" * (len(head) + 8))
    for name, size, t, target in rows:
        print(f"{name:<{w}}{size:<22}{t:>12}   {target}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.parse_args(argv)
    rows = guidance_rows()
    from sim_bridge.bench_physics import bench_rows

    rows += bench_rows()
    rows.append(sim_cpu_row())
    print_rows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Benchmarks (``make bench``): one table of the guidance kernels' times on this machine, with
scaling rows (formation size, obstacle count, avoidance law), the simulator's speed and the swarm
bus's latency.

Times are the best of several repeats of a timed loop, per call (each loop at least
``min_time_s`` long, after one warm-up call; a slow call gets fewer repeats, never none). Targets
are the project's, for a 2-core machine. Nothing here is asserted in the tests.

``python -m flowswarm_lab.bench [--quick] [--json PATH]``: ``--quick`` runs fewer and shorter
repeats (about a minute); ``--json`` also writes every row as
``{group, name, size, value, unit, target}`` (``value`` in SI: seconds for times; ``null`` when a
row could not be measured). Progress goes to stderr, one line per group.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from pathlib import Path

# The rows: in-process ones in bench_kernels, live ones (real processes) in bench_live; the
# row, its units and settings in bench_table. All of them importable from here too.
from flowswarm_lab.bench_kernels import (
    batch_rows,
    batch_scenario,
    flow_rows,
    formation_rows,
    guidance_rows,
    lattice_slots,
    law_rows,
    obstacles_around,
    physics_rows,
    slot_rows,
    source_rows,
    vrb_rows,
    wire_rows,
)
from flowswarm_lab.bench_live import (
    mesh_floor_rows,
    sim_cpu_row,
    stack_cpu_rows,
    zenoh_latency_rows,
    zenoh_publisher_main,
)
from flowswarm_lab.bench_table import (
    UNIT_CORE,
    UNIT_MB,
    UNIT_RATIO,
    UNIT_RT,
    UNIT_S,
    BenchConfig,
    Row,
)

__all__ = [
    "UNIT_CORE",
    "UNIT_MB",
    "UNIT_RATIO",
    "UNIT_RT",
    "UNIT_S",
    "BenchConfig",
    "Row",
    "batch_rows",
    "batch_scenario",
    "flow_rows",
    "formation_rows",
    "guidance_rows",
    "lattice_slots",
    "law_rows",
    "main",
    "mesh_floor_rows",
    "obstacles_around",
    "physics_rows",
    "print_rows",
    "run_all",
    "sim_cpu_row",
    "slot_rows",
    "source_rows",
    "stack_cpu_rows",
    "vrb_rows",
    "wire_rows",
    "write_json",
    "zenoh_latency_rows",
    "zenoh_publisher_main",
]


# ------------------------------------------------------------------------------------------------
# The table
# ------------------------------------------------------------------------------------------------


def _builders(cfg: BenchConfig) -> list[tuple[str, Callable[[], list[Row]]]]:
    out: list[tuple[str, Callable[[], list[Row]]]] = [
        ("guidance kernels", lambda: guidance_rows(cfg)),
        ("wire format", lambda: wire_rows(cfg)),
        ("obstacle sources", lambda: source_rows(cfg)),
        ("formation_command scaling", lambda: formation_rows(cfg)),
        ("VRB solve", lambda: vrb_rows(cfg)),
        ("slot allocation", lambda: slot_rows(cfg)),
        ("flow field", lambda: flow_rows(cfg)),
        ("avoidance laws", lambda: law_rows(cfg)),
        ("simulator physics", lambda: physics_rows(cfg)),
        ("batch sim", lambda: batch_rows(cfg)),
    ]
    if cfg.sim_cpu_s > 0:
        out.append(("simulator MAVLink serving", lambda: [sim_cpu_row(cfg)]))
    if cfg.latency_s > 0:
        out.append(("zenoh state latency", lambda: zenoh_latency_rows(cfg)))
    if cfg.mesh_cpu_s > 0:
        out.append(("zenoh mesh alone", lambda: mesh_floor_rows(cfg)))
    if cfg.stack_cpu_s > 0:
        out.append(("whole stack, live", lambda: stack_cpu_rows(cfg)))
        out.append(("zenoh router alone", lambda: mesh_floor_rows(cfg, zenoh="router")))
        out.append(("whole stack, live, router", lambda: stack_cpu_rows(cfg, "router")))
    return out


def run_all(cfg: BenchConfig, log: Callable[[str], None] | None = None) -> list[Row]:
    """Every group's rows, in table order; ``log`` gets one progress line per group."""
    rows: list[Row] = []
    t_start = time.perf_counter()
    for group, build in _builders(cfg):
        t0 = time.perf_counter()
        try:
            got = build()
        except Exception as exc:  # one broken group must not lose the others' rows
            got = [Row(group, f"{group} FAILED", "", float("nan"), "", f"{type(exc).__name__}")]
            if log is not None:
                log(f"bench: {group}: {type(exc).__name__}: {exc}")
        rows += got
        if log is not None:
            now = time.perf_counter()
            log(
                f"bench: {group}: {len(got)} rows in {now - t0:.1f} s (total {now - t_start:.0f} s)"
            )
    return rows


def print_rows(rows: list[Row], file=None) -> None:
    out = sys.stdout if file is None else file
    w = max(len(r.name) for r in rows) + 2
    head = f"{'benchmark':<{w}}{'size':<22}{'time/call':>12}   target"
    print(head, file=out)
    print("-" * (len(head) + 8), file=out)
    group = None
    for r in rows:
        if r.group != group:
            if group is not None:
                print(file=out)
            print(f"[{r.group}]", file=out)
            group = r.group
        print(f"{r.name:<{w}}{r.size:<22}{r.shown():>12}   {r.target}".rstrip(), file=out)


def write_json(rows: list[Row], path: str | Path) -> None:
    Path(path).write_text(json.dumps([r.as_dict() for r in rows], indent=1) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--quick", action="store_true", help="fewer, shorter repeats (~1 min)")
    ap.add_argument("--json", metavar="PATH", help="also write the rows to PATH as JSON")
    a = ap.parse_args(argv)
    cfg = BenchConfig.quick() if a.quick else BenchConfig()
    t0 = time.perf_counter()
    rows = run_all(cfg, log=lambda s: print(s, file=sys.stderr, flush=True))
    print_rows(rows)
    if a.json:
        write_json(rows, a.json)
    print(f"bench: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

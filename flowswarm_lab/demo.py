"""The paper's section III cases in the fast batch mode (``make batch``): the guidance core and
the simulated vehicles in one process, no sockets.

1. one point mass past a moving doublet (sphere);
2. one point mass past a moving, tilted triaxial ellipsoid (exact Lamb flow);
3. the Table 2 quadcopter on the figure-eight past a stationary and a moving obstacle
   (trajectory, clearance, reference against actual states);
4. the 8-vehicle delta forming up from random starts and re-orienting, no obstacles, point
   masses, and again as quadcopters (trajectories, the 18 distances, attitudes);
5. the 8-vehicle delta through Table 3's two moving obstacles, noisy sensing + Kalman filter,
   point masses and quadcopters under the emulated PX4-style flight stack.

Writes PNG figures and ``results.json`` into ``--out`` and prints a results table.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from companion.scenario import load_scenario
from sim_bridge.batch import RunRecord, run_batch

DEMO_RUNS = (
    ("point_mass_doublet", "point_mass"),
    ("point_mass_ellipsoid", "point_mass"),
    ("single_figure_eight", "quadcopter"),
    ("delta_formup", "point_mass"),
    ("delta_formup", "quadcopter"),
    ("paper_delta_obstacles", "point_mass"),
    ("paper_delta_obstacles", "quadcopter"),
)


def summarise(rec: RunRecord) -> dict:
    max_c = np.abs(rec.edge_distance_m[-1] - rec.lengths_m).max() if len(rec.edges) else 0.0
    return {
        "scenario": rec.scenario,
        "model": rec.model,
        "vehicles": int(rec.position_m.shape[1]),
        "obstacles": int(rec.obstacle_position_m.shape[1]),
        "collisions": rec.collisions,
        "min_clearance_m": [round(float(c), 3) for c in rec.min_clearance_m],
        "min_separation_m": (
            round(float(rec.separation_m.min()), 3) if np.isfinite(rec.separation_m).all() else None
        ),
        "final_formation_rms_m": float(f"{rec.formation_rms_m[-1]:.3g}"),
        "final_max_constraint_error_m": float(f"{max_c:.3g}"),
        "simulated_s": round(float(rec.t_s[-1]), 2),
        "wall_s": round(rec.wall_time_s, 2),
    }


def print_table(rows: list[dict], out=sys.stdout) -> None:
    head = (
        f"{'scenario':<24}{'model':<12}{'N':>3}{'M':>3}{'collisions':>11}{'min clearance (m)':>20}"
        f"{'min sep (m)':>12}{'final RMS (m)':>14}{'final max|c| (m)':>17}{'x real time':>12}"
    )
    print(head, file=out)
    print("-" * len(head), file=out)
    for r in rows:
        clear = ", ".join(f"{c:.2f}" for c in r["min_clearance_m"]) or "-"
        sep = "-" if r["min_separation_m"] is None else f"{r['min_separation_m']:.2f}"
        speed = r["simulated_s"] / max(r["wall_s"], 1e-9)
        print(
            f"{r['scenario']:<24}{r['model']:<12}{r['vehicles']:>3}{r['obstacles']:>3}{r['collisions']:>11}"
            f"{clear:>20}{sep:>12}{r['final_formation_rms_m']:>14.3g}"
            f"{r['final_max_constraint_error_m']:>17.3g}{speed:>12.0f}",
            file=out,
        )


def run(out_dir: str | Path = "runs/demo", runs=DEMO_RUNS, seed: int = 0) -> list[dict]:
    """Fly ``runs`` ((scenario, model) pairs), write figures and results.json into ``out_dir``;
    returns the rows."""
    from flowswarm_lab.plots import (
        plot_attitudes,
        plot_clearance,
        plot_distances,
        plot_states,
        plot_trajectories,
    )

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name, model in runs:
        sc = load_scenario(name)
        rec = run_batch(sc, model, seed=seed, progress=True)
        radii = np.array([o.bounding_radius_m for o in sc.obstacles])
        stem = name if model == "point_mass" else f"{name}_{model}"
        plot_trajectories(rec, out / f"{stem}_trajectories.png", radii)
        if len(sc.obstacles):
            plot_clearance(rec, out / f"{stem}_clearance.png")
        if len(rec.edges):
            plot_distances(rec, out / f"{stem}_distances.png")
        if model == "quadcopter":
            plot_attitudes(rec, out / f"{stem}_attitudes.png")
        if sc.n_vehicles == 1:
            plot_states(rec, out / f"{stem}_states.png")
        rows.append(summarise(rec))
    (out / "results.json").write_text(json.dumps(rows, indent=2) + "\n")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--out", default="runs/demo", help="output folder (default runs/demo)")
    ap.add_argument("--seed", type=int, default=0, help="sensing-noise seed")
    ap.add_argument(
        "--scenario", action="append", help="run only this scenario (repeatable)", default=None
    )
    ap.add_argument(
        "--model",
        choices=("point_mass", "quadcopter"),
        help="with --scenario: the vehicle model (default: the scenario's)",
    )
    args = ap.parse_args(argv)
    if args.scenario:
        runs = tuple((s, args.model or load_scenario(s).model) for s in args.scenario)
    else:
        runs = DEMO_RUNS
    rows = run(args.out, runs, args.seed)
    print()
    print_table(rows)
    print(f"\nfigures and results.json in {args.out}/")
    return 1 if any(r["collisions"] for r in rows) else 0


if __name__ == "__main__":
    raise SystemExit(main())

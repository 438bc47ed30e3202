"""Monte-Carlo campaign: every avoidance law on the same randomised encounters.

``python -m flowswarm_lab.campaign --config configs/campaign.yaml --out runs/campaign`` flies
flowswarm's own law and each law of :data:`companion.guidance.avoidance.AVOIDANCE_LAWS` (read at
run time) through the same encounters: the same per-encounter seeds, obstacles and sensing-noise
realisations. Algorithm 1 (:func:`companion.guidance.law.formation_command`) with the gains of
the scenario named in the campaign file (``guidance`` section of
``configs/paper_delta_obstacles.yaml``: Table 3's ``k_h = 0.3`` with the blended law), the
avoidance law, its preset and its tuned tail gains changing from law to law.
Vehicle model (``model``): the paper's point mass (:mod:`sim_bridge.pointmass`), as in its
avoidance studies, or the scenario's quadcopter under the emulated flight stack through the
scenario's setpoint mode (:class:`sim_bridge.batch.QuadcopterSwarm`). A campaign file may
``extends:`` another and change only some settings (configs/campaign_quadcopter.yaml,
configs/campaign_hard.yaml). Laws: flowswarm's own (:func:`flowswarm_lab.batch_flight.law_gains`)
and every avoidance law; each flies its tuned tail gains (``tuned``, :mod:`flowswarm_lab.tuning`).
ENU (z up), SI units.

Encounters (:func:`flowswarm_lab.encounters.generate_encounter`, seeded: master seed ->
:func:`~flowswarm_lab.encounters.encounter_seed`)
------------------------------------------------------------------------------------------
A single vehicle (or the 8-vehicle delta, ``formation_fraction`` of them) flies a straight line
at ``speed_mps`` along +x, already at speed. 1-4 obstacles, each a sphere or an ellipsoid (random
semi-axes and orientation) of radius / largest semi-axis 0.5-2 m, moving at constant velocity
0-3 m/s (azimuth uniform, elevation +-15 deg). Each obstacle is aimed: with ``w`` its velocity
relative to the target's reference (the vehicle, or a random formation member), it is placed so
that at the encounter time ``t_e`` (8-12 s) it is at ``miss`` (0-3 m, perpendicular to ``w``)
from the target's straight-line position: flying straight, the target and the obstacle are
closest at ``t_e``, at exactly ``miss`` (:func:`closest_approach`). Rejected and redrawn: an
obstacle whose bounding sphere starts within ``start_margin_m`` of some vehicle's sensing cylinder
(so every encounter starts unseen and avoidable in principle), one that would overlap another
obstacle of the encounter during the run, one that could leave its grid cell. Sensing: noise std
0-0.1 m per encounter, detections at 20 Hz, averaged per obstacle over the vehicles that see it
and fused by the companion's tracker model (see ``sensing.tracker`` in the campaign file). The
named adversarial cases of the campaign file (head-on symmetric without noise and with the
paper's 0.05 m, fast crossing, stationary on the path) are flown in every campaign, reported apart
from the random statistics.

Batching
--------
A batch of ``chunk_encounters`` encounters is one swarm: encounter ``g`` flies in its own cell of
a square grid ``grid_spacing_m`` apart (200 m, against a 10 m sensing radius), the formation is
block-diagonal (each delta's rigid edges offset by its vehicle indices, the slots by its cell
offset, one shared reference trajectory), the obstacles of all cells form one set. Batches are
flown in ``workers`` processes (``multiprocessing``), one task per (law, batch).

Metrics (per encounter; summarised per law and per single / formation subset)
------------------------------------------------------------------------------
* collision: a vehicle centre inside an obstacle's physical body at some tick (exact signed
  surface distance of :mod:`sim_bridge.world` < 0); minimum clearance (min over ticks, vehicles
  and obstacles of that distance). Sampled at the guidance tick (``dt_s``, 0.02 s: at 4.5 m/s
  closing, 9 cm between samples);
* minimum vehicle-vehicle separation (formations), and vehicle contacts (below twice the
  vehicle radius of the vehicle file);
* path-length ratio: flown path / reference path, mean over the vehicles;
* RMS jerk: finite differences of the commanded (point-mass) acceleration, m/s^3;
* formation RMS error after the encounter (RMS over time of the rigid-graph distance errors' RMS,
  from the encounter end, :func:`encounter_end_time`) and the time to re-form within 0.15 m
  (NaN: not re-formed by the end of the run);
* final slot error (how far behind / off its slot the vehicle ends: a stall shows here);
* compute time of ``formation_command``: per vehicle-tick and per encounter-tick in the batches,
  and the latency of one unbatched tick (one vehicle; the 8-vehicle delta) with two obstacles.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from companion.config import CONFIG_DIR
from companion.guidance.flow import ObstacleSet
from companion.guidance.law import Formation, LawGains, formation_command
from companion.guidance.reference import trajectory_from_dict
from flowswarm_lab.batch_flight import (
    Batch,
    campaign_laws,
    fly_batch,
    law_gains,
)
from flowswarm_lab.encounters import (
    CampaignConfig,
    Encounter,
    Setup,
    campaign_encounters,
    formation_arrays,
    load_campaign,
)

MODEL_NOTES = {
    "point_mass": "point mass (sim_bridge.pointmass.PointMassSwarm: m r'' = f_cmd - m g, "
    "zero-order hold), the paper's vehicle model for its avoidance studies",
    "quadcopter": "the scenario's quadcopter (Table 2) under the emulated PX4-style flight stack "
    "at 1 kHz (sim_bridge.batch.QuadcopterSwarm), f_cmd through the scenario's setpoint mode as "
    "a companion sends it",
}


# ================================================================================================
# Campaign
# ================================================================================================

#: Each law in words, as the report first names it.
LAW_NAMES = {
    "flowswarm": "flowswarm's own law: the flow field with a smooth risk gate, a miss-distance"
    " gate, a side choice on the stagnation line, the peers as moving doublets and an avoidance"
    " velocity gain",
    "flow": "the paper's hydrodynamic flow field (doublets, exact Lamb ellipsoids)",
    "flow_sphere": "the same flow field on the obstacles' bounding spheres",
    "none": "no avoidance (the baseline)",
    "apf": "Khatib's artificial potential field",
    "orca": "ORCA, optimal reciprocal collision avoidance, through the RVO2-3D library",
    "cbf": "a control-barrier-function safety filter, one quadratic programme solved with OSQP",
}

METRICS: tuple[str, ...] = (
    "n_encounters",
    "collisions",
    "collision_rate",
    "min_clearance_p1_m",
    "min_clearance_p5_m",
    "min_clearance_median_m",
    "min_separation_min_m",
    "min_separation_p5_m",
    "min_separation_median_m",
    "vehicle_contacts",
    "path_ratio_median",
    "path_ratio_p95",
    "rms_jerk_median_mps3",
    "rms_jerk_p95_mps3",
    "formation_rms_after_median_m",
    "formation_rms_after_p95_m",
    "reform_time_median_s",
    "reform_time_p95_s",
    "reformed_fraction",
    "final_slot_error_median_m",
    "final_slot_error_p95_m",
    "success_rate",
    "stall_rate",
    "us_per_vehicle_tick",
    "us_per_encounter_tick",
    "latency_single_us",
    "latency_formation8_us",
)


def _pct(x: list[float], q: float) -> float | None:
    a = np.asarray([v for v in x if v is not None], float)
    a = a[np.isfinite(a)]
    return float(np.percentile(a, q)) if a.size else None


def _subset_metrics(rows: list[dict[str, Any]]) -> dict[str, Any]:
    n = len(rows)
    form = [r for r in rows if "min_separation_m" in r]
    col = sum(r["collided"] for r in rows)
    cl = [r["min_clearance_m"] for r in rows]
    sep = [r["min_separation_m"] for r in form]
    rt = [r["reform_time_s"] for r in form]
    out = {
        "n_encounters": n,
        "collisions": int(col),
        "collision_rate": col / n if n else None,
        "min_clearance_p1_m": _pct(cl, 1),
        "min_clearance_p5_m": _pct(cl, 5),
        "min_clearance_median_m": _pct(cl, 50),
        "min_separation_min_m": min(sep) if sep else None,
        "min_separation_p5_m": _pct(sep, 5),
        "min_separation_median_m": _pct(sep, 50),
        "vehicle_contacts": sum(r["vehicle_contact"] for r in form) if form else None,
        "path_ratio_median": _pct([r["path_ratio"] for r in rows], 50),
        "path_ratio_p95": _pct([r["path_ratio"] for r in rows], 95),
        "rms_jerk_median_mps3": _pct([r["rms_jerk_mps3"] for r in rows], 50),
        "rms_jerk_p95_mps3": _pct([r["rms_jerk_mps3"] for r in rows], 95),
        "formation_rms_after_median_m": _pct([r["formation_rms_after_m"] for r in form], 50),
        "formation_rms_after_p95_m": _pct([r["formation_rms_after_m"] for r in form], 95),
        "reform_time_median_s": _pct(rt, 50),
        "reform_time_p95_s": _pct(rt, 95),
        "reformed_fraction": (
            float(np.mean([v is not None and math.isfinite(v) for v in rt])) if form else None
        ),
        "final_slot_error_median_m": _pct([r["final_slot_error_m"] for r in rows], 50),
        "final_slot_error_p95_m": _pct([r["final_slot_error_m"] for r in rows], 95),
        "success_rate": float(np.mean([r["success"] for r in rows])) if n else None,
        "stall_rate": float(np.mean([r["stalled"] for r in rows])) if n else None,
    }
    return out


def tick_latency(
    gains: LawGains, law: str, setup: Setup, n_vehicles: int, calls: int = 40,
    tuned: dict[str, dict[str, Any]] | None = None,
) -> float:  # fmt: skip
    """Seconds per unbatched ``formation_command`` call: one vehicle or the delta, two obstacles
    in sensing range (a sphere coming head-on, an ellipsoid crossing); best of 5 loops."""
    g = law_gains(gains, law, tuned or {})
    kind = "single" if n_vehicles == 1 else "formation"
    slots, edges, lengths = formation_arrays(setup, kind)
    form = Formation(slots, edges, lengths)
    ref = trajectory_from_dict(
        {"kind": "line", "start_m": [0, 0, 20], "velocity_mps": [1.5, 0, 0]}
    )(0.0)
    pos = ref.position + slots
    vel = np.tile(ref.velocity, (slots.shape[0], 1))
    obs = ObstacleSet(
        position=[[10.0, 0.3, 20.0], [8.0, -4.0, 20.2]],
        velocity=[[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
        semi_axes=[[1.0, 1.0, 1.0], [1.5, 0.8, 0.6]],
        rotation=[np.eye(3), Rotation.from_euler("z", 30, degrees=True).as_matrix()],
        is_sphere=[True, False],
    )
    m = np.full(slots.shape[0], setup.mass_kg)
    best = float("inf")
    for _ in range(5):
        st = None
        t0 = time.perf_counter()
        for _k in range(calls):
            st = formation_command(
                ref, pos, vel, m, form, obs, g, setup.gravity_mps2, st, 0.02
            ).state
        best = min(best, (time.perf_counter() - t0) / calls)
    return best


def _worker_task(args: tuple) -> dict[str, Any]:
    law, chunk_id, encounters, cfg, setup, keep = args
    out = fly_batch(Batch(encounters, cfg), law, cfg, setup, keep)
    out["chunk"] = chunk_id
    return out


def _progress(done: int, total: int, t0: float, note: str) -> None:
    el = time.perf_counter() - t0
    eta = el / done * (total - done) if done else float("nan")
    sys.stderr.write(
        f"\r  campaign: {done}/{total} batches ({note}), {el:5.0f} s elapsed, ~{eta:4.0f} s left   "
    )
    sys.stderr.flush()


def _example_index(cfg: CampaignConfig, encounters: list[Encounter]) -> int:
    if isinstance(cfg.example, int):
        return cfg.example
    rnd = [e for e in encounters if e.name == "random"] or encounters
    want = str(cfg.example)
    for e in rnd:
        if e.kind == want and (want == "single" or len(e.obstacles) >= 2):
            return e.index
    return rnd[0].index


def _campaign_config(
    config: dict[str, Any] | Path | str, n_encounters: int | None, seed: int | None
) -> CampaignConfig:
    """The campaign file, with the encounter count and master seed given in its place."""
    cfg = load_campaign(config)
    if n_encounters is not None:
        cfg = dataclasses.replace(cfg, encounters=int(n_encounters))
    if seed is not None:
        cfg = dataclasses.replace(cfg, seed=int(seed))
    return cfg


def _known_laws(laws: Sequence[str] | None) -> tuple[str, ...]:
    """The laws to fly (default: :func:`campaign_laws` now); an unknown one fails."""
    known = campaign_laws()
    laws = tuple(known if laws is None else laws)
    for law in laws:
        if law not in known:
            raise ValueError(f"unknown law {law!r} (known: {', '.join(known)})")
    return laws


def _batch_tasks(
    cfg: CampaignConfig,
    setup: Setup,
    encounters: list[Encounter],
    laws: Sequence[str],
    keep: set[int],
) -> tuple[list[list[Encounter]], list[tuple]]:
    """The batches of ``chunk_encounters`` encounters, and one task per (law, batch): the
    encounters whose trajectories it keeps are those of ``keep`` in the batch."""
    ce = max(1, cfg.chunk_encounters)
    chunks = [encounters[i : i + ce] for i in range(0, len(encounters), ce)]
    tasks = [
        (law, c, chunk, cfg, setup, sorted(keep & {e.index for e in chunk}))
        for c, chunk in enumerate(chunks)
        for law in laws
    ]
    return chunks, tasks


def _fly_tasks(tasks: list[tuple], workers: int, progress: bool) -> list[dict[str, Any]]:
    """Every task's output, in this process (``workers`` 1) or in a pool of ``workers``
    processes (in the order they finish)."""
    outs: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    if workers <= 1:
        for k, task in enumerate(tasks):
            outs.append(_worker_task(task))
            if progress:
                _progress(k + 1, len(tasks), t0, task[0])
    else:
        outs = _fly_in_pool(tasks, workers, progress, t0)
    if progress:
        sys.stderr.write("\n")
    return outs


def _fly_in_pool(
    tasks: list[tuple], workers: int, progress: bool, t0: float
) -> list[dict[str, Any]]:
    """The tasks' outputs from ``workers`` spawned processes (one BLAS thread each), in the
    order they finish."""
    import multiprocessing as mp

    outs: list[dict[str, Any]] = []

    saved = {
        v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    }
    for v in saved:
        os.environ[v] = "1"  # one BLAS thread per worker (spawned children read it)
    try:
        with mp.get_context("spawn").Pool(workers) as pool:
            for k, out in enumerate(pool.imap_unordered(_worker_task, tasks)):
                outs.append(out)
                if progress:
                    _progress(k + 1, len(tasks), t0, out["law"])
    finally:
        for v, val in saved.items():
            if val is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = val
    return outs


def _compute_times(
    mine: list[dict[str, Any]], law: str, setup: Setup, tuned: dict[str, dict[str, Any]]
) -> dict[str, float]:
    """A law's compute time: in ``formation_command`` over its batches, and one unbatched tick."""
    fc = sum(o["fc_time_s"] for o in mine)
    return {
        "fc_time_s": fc,
        "wall_s": sum(o["wall_s"] for o in mine),
        "us_per_vehicle_tick": 1e6 * fc / sum(o["vehicle_ticks"] for o in mine),
        "us_per_encounter_tick": 1e6 * fc / sum(o["encounter_ticks"] for o in mine),
        "latency_single_us": 1e6 * tick_latency(setup.gains, law, setup, 1, tuned=tuned),
        "latency_formation8_us": 1e6 * tick_latency(setup.gains, law, setup, 8, tuned=tuned),
    }


def _collect(
    outs: list[dict[str, Any]], laws: Sequence[str], setup: Setup,
    tuned: dict[str, dict[str, Any]],
) -> tuple[dict[str, list[dict[str, Any]]], dict[str, dict[int, Any]], dict[str, dict[str, float]]]:
    """The batches' outputs put back together per law, in encounter order: (results,
    trajectories, compute times)."""
    results: dict[str, list[dict[str, Any]]] = {}
    trajectories: dict[str, dict[int, Any]] = {law: {} for law in laws}
    compute: dict[str, dict[str, float]] = {}
    for law in laws:
        mine = sorted((o for o in outs if o["law"] == law), key=lambda o: o["chunk"])
        results[law] = [r for o in mine for r in o["results"]]
        for o in mine:
            trajectories[law].update(o["trajectories"])
        compute[law] = _compute_times(mine, law, setup, tuned)
    return results, trajectories, compute


def run_campaign(
    config: dict[str, Any] | Path | str,
    n_encounters: int | None = None,
    workers: int = 1,
    seed: int | None = None,
    laws: Sequence[str] | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Fly the campaign; returns ``{"config", "laws", "encounters", "results", "summary",
    "trajectories", "timing"}``. ``results[law]`` lists the per-encounter metrics in encounter
    order; ``summary`` the per-law tables (``subsets`` all / single / formation, ``named``,
    ``compute``). ``n_encounters``/``seed`` override the file's; ``laws`` defaults to every law
    of :data:`AVOIDANCE_LAWS` at call time."""
    t_start = time.perf_counter()
    cfg = _campaign_config(config, n_encounters, seed)
    laws = _known_laws(laws)
    setup = Setup.from_config(cfg)
    encounters = campaign_encounters(cfg, setup, cfg.encounters, cfg.seed)
    t_gen = time.perf_counter() - t_start
    example = _example_index(cfg, encounters)
    keep = {example} | {e.index for e in encounters if e.name != "random"}
    chunks, tasks = _batch_tasks(cfg, setup, encounters, laws, keep)
    t0 = time.perf_counter()
    outs = _fly_tasks(tasks, workers, progress)
    t_fly = time.perf_counter() - t0
    results, trajectories, compute = _collect(outs, laws, setup, cfg.tuned)
    summary = _summary(encounters, results, compute, laws)
    return {
        "config": {**cfg.raw, "seed": cfg.seed, "encounters": cfg.encounters},
        "model": MODEL_NOTES[cfg.model],
        "gains": dataclasses.asdict(setup.gains),
        "laws": list(laws),
        "encounters": [e.to_dict() for e in encounters],
        "results": results,
        "summary": summary,
        "trajectories": trajectories,
        "example_index": example,
        "timing": {
            "generation_s": t_gen,
            "flying_s": t_fly,
            "total_s": time.perf_counter() - t_start,
            "workers": workers,
            "batches": len(chunks),
            "tasks": len(tasks),
        },
    }


def _summary(
    encounters: list[Encounter],
    results: dict[str, list[dict[str, Any]]],
    compute: dict[str, dict[str, float]],
    laws: Sequence[str],
) -> dict[str, Any]:
    kinds = {e.index: (e.name, e.kind) for e in encounters}
    subsets: dict[str, dict[str, Any]] = {"all": {}, "single": {}, "formation": {}}
    named: dict[str, dict[str, Any]] = {}
    for law in laws:
        rnd = [r for r in results[law] if kinds[r["index"]][0] == "random"]
        for name, rows in (
            ("all", rnd),
            ("single", [r for r in rnd if kinds[r["index"]][1] == "single"]),
            ("formation", [r for r in rnd if kinds[r["index"]][1] == "formation"]),
        ):
            m = _subset_metrics(rows)
            for key in (
                "us_per_vehicle_tick",
                "us_per_encounter_tick",
                "latency_single_us",
                "latency_formation8_us",
            ):
                m[key] = compute[law][key]
            subsets[name][law] = m
        for r in results[law]:
            case = kinds[r["index"]][0]
            if case != "random":
                named.setdefault(case, {})[law] = {
                    k: r[k]
                    for k in (
                        "collided",
                        "min_clearance_m",
                        "min_clearance_time_s",
                        "path_ratio",
                        "final_slot_error_m",
                        "rms_jerk_mps3",
                    )
                }
    n_rej = sum(e.rejections for e in encounters)
    return {
        "subsets": subsets,
        "named": named,
        "compute": compute,
        "n_random": sum(e.name == "random" for e in encounters),
        "n_formation": sum(e.name == "random" and e.kind == "formation" for e in encounters),
        "obstacle_rejections": n_rej,
        "n_obstacles": sum(len(e.obstacles) for e in encounters if e.name == "random"),
    }


# ================================================================================================
# Output
# ================================================================================================


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return _jsonable(x.item())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def _f(v: Any, digits: int = 2) -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "-"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, int):
        return str(v)
    return f"{v:.{digits}f}"


_COLUMNS = (
    ("success_rate", "success", 3),
    ("stall_rate", "stall", 3),
    ("collisions", "collisions", 0),
    ("collision_rate", "rate", 3),
    ("min_clearance_p1_m", "clear p1 (m)", 2),
    ("min_clearance_p5_m", "clear p5 (m)", 2),
    ("min_clearance_median_m", "clear med (m)", 2),
    ("min_separation_min_m", "sep min (m)", 2),
    ("vehicle_contacts", "vv contacts", 0),
    ("path_ratio_median", "path med", 3),
    ("path_ratio_p95", "path p95", 3),
    ("rms_jerk_median_mps3", "jerk med (m/s3)", 2),
    ("formation_rms_after_median_m", "form rms (m)", 3),
    ("reform_time_median_s", "reform med (s)", 1),
    ("reformed_fraction", "reformed", 2),
    ("final_slot_error_median_m", "lag med (m)", 2),
    ("us_per_encounter_tick", "us/enc-tick", 0),
)


def summary_table(summary: dict[str, Any], subset: str = "all") -> str:
    """One Markdown table of a subset (rows: laws)."""
    rows = summary["subsets"][subset]
    head = "| law | n | " + " | ".join(c[1] for c in _COLUMNS) + " |"
    sep = "|" + "---|" * (len(_COLUMNS) + 2)
    lines = [head, sep]
    for law, m in rows.items():
        cells = [_f(m[k], d) if d else _f(m[k]) for k, _, d in _COLUMNS]
        lines.append(f"| {law} | {m['n_encounters']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _report_header(res: dict[str, Any]) -> list[str]:
    """The title and the bullets on what was flown, how, and what the columns mean."""
    s = res["summary"]
    cfg = res["config"]
    tm = res["timing"]
    return [
        f"# Avoidance campaign: {cfg.get('name', 'campaign')}",
        "",
        f"* {s['n_random']} random encounters per law ({s['n_formation']} with the 8-vehicle "
        f"delta, the others a single vehicle), {s['n_obstacles']} obstacles "
        f"({s['obstacle_rejections']} draws rejected), plus {len(s['named'])} named cases; "
        f"master seed {cfg['seed']}; per-encounter seeds in campaign.json.",
        f"* Vehicle model: {res['model']}.",
        "* Laws: "
        + "; ".join(f"{k} = {v}" for k, v in LAW_NAMES.items() if k in res["laws"])
        + ".",
        f"* Gains: scenario `{cfg.get('scenario')}` guidance section for every law "
        f"(k_h = {res['gains']['k_h']}, blending = {res['gains']['blending']}, buffer = "
        f"{res['gains']['buffer_m']} m), under each law's preset (flowswarm: its own; the others:"
        " the paper's), with the tail gains the tuning procedure chose for each law ("
        + "; ".join(f"{law}: " + ", ".join(f"{k} {v}" for k, v in p.items())
                    for law, p in (cfg.get("tuned") or {}).items() if law in res["laws"])
        + "); "
        f"guidance tick {cfg.get('dt_s')} s, {cfg.get('duration_s')} s per encounter, "
        f"sensing {cfg['sensing']['rate_hz']} Hz through the tracker "
        f"({cfg['sensing']['tracker']}).",
        f"* Wall time: {tm['total_s']:.0f} s ({tm['flying_s']:.0f} s flying, "
        f"{tm['workers']} worker(s), {tm['tasks']} batch tasks).",
        f"* success: joint success, as the rigid-formation literature reports it: no collision,"
        f" no vehicle contact, no stall, and every formation edge back within "
        f"{100 * cfg['metrics'].get('success_edge_fraction', 0.1):.0f} % of its length within "
        f"{cfg['metrics'].get('success_within_s', 8.0)} s of the encounter's end. stall: a "
        f"vehicle more than {cfg['metrics'].get('stall_slot_error_m', 1.0)} m from its slot at "
        "the end of the run (left behind).",
        "* Collision: a vehicle centre inside an obstacle's physical body at some tick "
        "(exact signed surface distance < 0). Clearance: minimum over the run of that distance. "
        "sep: vehicle-vehicle distance (formations). path: flown / reference path length. "
        "jerk: RMS of the commanded acceleration's finite differences. form rms: RMS of the "
        "rigid-graph distance errors after the encounter; reform: time after it to stay within "
        f"{cfg['metrics']['reform_threshold_m']} m (reformed: fraction that did by the end). "
        "lag: distance from the slot at the end of the run. us/enc-tick: time in "
        "formation_command per encounter and tick, batched.",
        "",
    ]


def _named_section(res: dict[str, Any]) -> list[str]:
    """The named adversarial cases: one row a case, one cell a law."""
    laws = res["laws"]
    out = ["## Named adversarial cases (single vehicle)", ""]
    out.append("| case | " + " | ".join(laws) + " |")
    out.append("|" + "---|" * (len(laws) + 1))
    for case, per in res["summary"]["named"].items():
        cells = []
        for law in laws:
            r = per.get(law)
            if r is None:
                cells.append("-")
                continue
            tag = "COLLIDED" if r["collided"] else "ok"
            cells.append(
                f"{tag}, clear {_f(r['min_clearance_m'])} m, lag {_f(r['final_slot_error_m'], 1)} m"
            )
        out.append(f"| {case} | " + " | ".join(cells) + " |")
    return out


def _collision_section(res: dict[str, Any]) -> list[str]:
    """The random encounters in which each law collided, and how to fly one again."""
    out = [
        "",
        "## Encounters with a collision",
        "",
        "Replay one: `fly_batch(Batch([generate_encounter(cfg, setup, index, seed)]), law, cfg, "
        "setup)` (flowswarm_lab.batch_flight and flowswarm_lab.encounters; index and seed from "
        "campaign.json).",
        "",
    ]
    enc = {e["index"]: e for e in res["encounters"]}
    for law in res["laws"]:
        rnd = [
            r["index"]
            for r in res["results"][law]
            if r["collided"] and enc[r["index"]]["name"] == "random"
        ]
        if len(rnd) > 25:
            out.append(f"* {law}: {len(rnd)} random encounters (see campaign.json)")
            continue
        desc = ", ".join(
            f"{i} ({enc[i]['kind']}, {len(enc[i]['obstacles'])} obstacles)" for i in rnd
        )
        out.append(f"* {law}: {desc or 'none'}")
    return out


def _compute_section(summary: dict[str, Any]) -> list[str]:
    """Each law's time in ``formation_command``: batched, and one unbatched tick."""
    out = [
        "",
        "## Compute time of formation_command",
        "",
        "| law | us / vehicle-tick (batched) | us / encounter-tick (batched) | "
        "one tick, 1 vehicle (us) | one tick, delta of 8 (us) |",
        "|---|---|---|---|---|",
    ]
    for law, c in summary["compute"].items():
        out.append(
            f"| {law} | {c['us_per_vehicle_tick']:.1f} | {c['us_per_encounter_tick']:.1f}"
            f" | {c['latency_single_us']:.0f} | {c['latency_formation8_us']:.0f} |"
        )
    return out


def markdown_report(res: dict[str, Any]) -> str:
    out = _report_header(res)
    for subset in ("all", "single", "formation"):
        out += [f"## {subset} encounters", "", summary_table(res["summary"], subset), ""]
    out += _named_section(res)
    out += _collision_section(res)
    out += _compute_section(res["summary"])
    out.append("")
    return "\n".join(out)


def make_figures(res: dict[str, Any], out_dir: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    laws = res["laws"]
    enc = {e["index"]: e for e in res["encounters"]}
    colours = dict(zip(laws, plt.cm.tab10(np.arange(len(laws)) % 10), strict=True))
    paths = [
        _clearance_figure(res, enc, colours, out_dir / "clearance.png"),
        _example_figure(res, enc, out_dir / "example_encounter.png"),
    ]
    named = [x for x in res["encounters"] if x["name"] != "random"]
    if named:
        paths.append(_named_figure(res, named, colours, out_dir / "named_cases.png"))
    return paths


def _save(fig, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _clearance_figure(
    res: dict[str, Any], enc: dict[int, Any], colours: dict[str, Any], path: Path
) -> Path:
    """The minimum clearance of the random encounters per law: box plots and the CDF."""
    import matplotlib.pyplot as plt

    laws = res["laws"]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(13, 5))
    data = [
        [r["min_clearance_m"] for r in res["results"][law] if enc[r["index"]]["name"] == "random"]
        for law in laws
    ]
    ax1.boxplot(data, whis=(1, 99), showfliers=True, flierprops={"markersize": 2})
    ax1.set_xticks(range(1, len(laws) + 1), laws)
    ax1.axhline(0.0, color="r", lw=1, label="collision below")
    ax1.set_ylabel("minimum clearance per encounter (m)")
    ax1.set_title("clearance to the physical body (whiskers: p1-p99)")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    for law, d in zip(laws, data, strict=True):
        x = np.sort(np.asarray(d))
        ax2.step(
            x,
            np.arange(1, x.size + 1) / max(x.size, 1),
            where="post",
            color=colours[law],
            label=law,
        )
    ax2.axvline(0.0, color="r", lw=1)
    ax2.set_xlim(-1.5, 4.0)
    ax2.set_xlabel("minimum clearance (m)")
    ax2.set_ylabel("fraction of encounters")
    ax2.set_title("CDF of the minimum clearance")
    ax2.legend(fontsize=8)
    ax2.grid(alpha=0.3)
    return _save(fig, path)


def _example_figure(res: dict[str, Any], enc: dict[int, Any], path: Path) -> Path:
    """The example encounter flown by each law, top view, one panel a law."""
    import matplotlib.pyplot as plt

    laws = res["laws"]
    ex = res["example_index"]
    e = enc[ex]
    cols = min(3, len(laws))
    rows = math.ceil(len(laws) / cols)
    fig, axes = plt.subplots(rows, cols, figsize=(5.6 * cols, 3.2 * rows), squeeze=False)
    for a, law in zip(axes.ravel(), laws, strict=False):
        tr = res["trajectories"][law].get(ex)
        r = next(x for x in res["results"][law] if x["index"] == ex)
        _plot_encounter(a, e, tr, r, law)
    for a in axes.ravel()[len(laws) :]:
        a.set_visible(False)
    fig.suptitle(
        f"example encounter {ex} ({e['kind']}, {len(e['obstacles'])} obstacles, "
        f"noise {e['noise_std_m']:.3f} m): top view"
    )
    return _save(fig, path)


def _named_figure(
    res: dict[str, Any], named: list[dict[str, Any]], colours: dict[str, Any], path: Path
) -> Path:
    """The named cases, one panel a case, the laws overlaid."""
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(len(named), 1, figsize=(12, 3.6 * len(named)), squeeze=False)
    for a, e in zip(axes[:, 0], named, strict=True):
        _plot_named_case(a, e, res, colours)
    return _save(fig, path)


def _plot_named_case(ax, e: dict[str, Any], res: dict[str, Any], colours: dict[str, Any]) -> None:
    """One named case: the vehicle's path under each law and the obstacles, framed on the paths."""
    laws = res["laws"]
    box = []
    for law in laws:
        tr = res["trajectories"][law].get(e["index"])
        if tr is None:
            continue
        p_ = np.asarray(tr["position_m"])
        box.append(p_[:, 0, :2])
        r = next(x for x in res["results"][law] if x["index"] == e["index"])
        tag = "COLLIDED" if r["collided"] else f"{r['min_clearance_m']:.2f} m"
        ax.plot(p_[:, 0, 0], p_[:, 0, 1], color=colours[law], lw=1.3, label=f"{law} ({tag})")
    _plot_obstacles(ax, e, res["trajectories"][laws[0]].get(e["index"]))
    ax.set_title(f"{e['name']} (dashed: obstacle path; circle: at the encounter time)")
    if box:
        xy = np.concatenate(box)
        lo, hi = xy.min(axis=0) - 4.0, xy.max(axis=0) + 4.0
        mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
        half[1] = max(half[1], 5.0)
        ax.set_xlim(mid[0] - half[0], mid[0] + half[0])
        ax.set_ylim(mid[1] - half[1], mid[1] + half[1])
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="upper left", ncol=3)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def _plot_obstacles(ax, e: dict[str, Any], tr: dict[str, Any] | None) -> None:
    ts = np.asarray(tr["t_s"]) if tr is not None else np.linspace(0, 25, 251)
    a = np.linspace(0.0, 2.0 * np.pi, 64)
    for o in e["obstacles"]:
        p0, v = np.asarray(o["position_m"]), np.asarray(o["velocity_mps"])
        path = p0 + v * ts[:, None]
        ax.plot(path[:, 0], path[:, 1], "k--", lw=0.8)
        c = p0 + v * o["encounter_time_s"]
        r = max(o["semi_axes_m"])
        ax.plot(c[0] + r * np.cos(a), c[1] + r * np.sin(a), "k-", lw=0.9)


def _plot_encounter(ax, e: dict[str, Any], tr: dict[str, Any] | None, r: dict, law: str) -> None:
    if tr is not None:
        p, ref = np.asarray(tr["position_m"]), np.asarray(tr["reference_m"])
        for v in range(p.shape[1]):
            ax.plot(ref[:, v, 0], ref[:, v, 1], color="0.75", lw=0.8, ls=":")
            ax.plot(p[:, v, 0], p[:, v, 1], lw=1.1)
    _plot_obstacles(ax, e, tr)
    if tr is not None:  # frame the vehicles
        xy = np.asarray(tr["position_m"])[..., :2].reshape(-1, 2)
        lo, hi = xy.min(axis=0) - 6.0, xy.max(axis=0) + 6.0
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
    tag = "COLLIDED" if r["collided"] else "no collision"
    ax.set_title(f"{law}: {tag}, min clearance {r['min_clearance_m']:.2f} m", fontsize=9)
    ax.set_aspect("equal", adjustable="box")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(alpha=0.3)


def write_outputs(res: dict[str, Any], out_dir: Path) -> list[Path]:
    """``campaign.json`` (everything but the trajectories), ``campaign.md`` and the figures."""
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {k: v for k, v in res.items() if k != "trajectories"}
    pj = out_dir / "campaign.json"
    pj.write_text(json.dumps(_jsonable(doc), indent=1))
    pm = out_dir / "campaign.md"
    pm.write_text(markdown_report(res))
    return [pj, pm, *make_figures(res, out_dir)]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m flowswarm_lab.campaign", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--config", default=str(CONFIG_DIR / "campaign.yaml"))
    ap.add_argument("--out", default=str(Path("runs") / "campaign"))
    ap.add_argument("--encounters", type=int, default=None, help="random encounters per law")
    ap.add_argument("--workers", type=int, default=None)
    ap.add_argument("--seed", type=int, default=None, help="master seed")
    ap.add_argument("--laws", default=None, help="comma-separated (default: AVOIDANCE_LAWS)")
    a = ap.parse_args(argv)
    cfg = load_campaign(a.config)
    workers = cfg.workers if a.workers is None else a.workers
    laws = None if a.laws is None else [s.strip() for s in a.laws.split(",") if s.strip()]
    res = run_campaign(a.config, a.encounters, workers, a.seed, laws, progress=True)
    paths = write_outputs(res, Path(a.out))
    print(markdown_report(res))
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""``make report``: regenerate ``docs/results.md`` and its figures from scratch.

One command runs, in this order, and writes everything under ``--out`` (default ``docs``):

1. the paper's section III cases in the fast batch mode (:mod:`flowswarm_lab.demo`): figures in
   ``OUT/figures/paper/``, the results table, and what the scenario files chose where the paper
   is silent (their header comments);
2. the Monte-Carlo campaign of the avoidance laws on the same randomised encounters
   (:mod:`flowswarm_lab.campaign`): ``OUT/figures/campaign/``, the per-law tables, and a section
   that says, metric by metric, which law does best (so a loss of the flow field is stated, not
   hidden);
3. the benchmark table (:mod:`flowswarm_lab.bench`), which includes the live stack's CPU.

The live system's own results table is ``make demo``'s.

Every section carries the command that made it. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import math
import os
import platform
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from companion.config import CONFIG_DIR, load_vehicle

REPO = Path(__file__).resolve().parents[1]


def _log(msg: str) -> None:
    print(f"[report] {msg}", file=sys.stderr, flush=True)


def _git_commit() -> str:
    try:
        out = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=10,
        )
        dirty = subprocess.run(  # the report's own outputs (docs/) do not count
            [
                "git",
                "-C",
                str(REPO),
                "status",
                "--porcelain",
                "--untracked-files=no",
                "--",
                ".",
                ":!docs",
            ],
            capture_output=True,
            text=True,
            timeout=10,
        )
        return out.stdout.strip() + (" (with local changes)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def cpu_model() -> str:
    """The processor's name (Linux: /proc/cpuinfo's model name), or the platform's answer."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "an unnamed processor"


def scenario_notes(name: str) -> str:
    """The header comment of ``configs/<name>.yaml``: what the file chose where the paper is
    silent, as one paragraph."""
    lines = []
    for line in (CONFIG_DIR / f"{name}.yaml").read_text().splitlines():
        if not line.startswith("#"):
            break
        lines.append(line.lstrip("#").strip())
    return " ".join(x for x in lines if x)


def _md_table(head: list[str], rows: list[list[Any]]) -> str:
    out = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        out.append("| " + " | ".join("-" if x is None else str(x) for x in r) + " |")
    return "\n".join(out)


def _rel(path: Path, base: Path) -> str:
    return os.path.relpath(path, base).replace(os.sep, "/")


# ---------------------------------------------------------------------------------- sections
def paper_section(out: Path, seed: int = 0) -> str:
    from flowswarm_lab import demo

    fig_dir = out / "figures" / "paper"
    if fig_dir.exists():
        shutil.rmtree(fig_dir)
    _log("paper cases (batch) ...")
    t0 = time.perf_counter()
    rows = demo.run(fig_dir, demo.DEMO_RUNS, seed)
    wall = time.perf_counter() - t0
    table = _md_table(
        [
            "scenario",
            "model",
            "N",
            "M",
            "collisions",
            "min clearance (m)",
            "min separation (m)",
            "final formation RMS (m)",
            "x real time",
        ],
        [
            [
                r["scenario"],
                r["model"],
                r["vehicles"],
                r["obstacles"],
                r["collisions"],
                ", ".join(f"{c:.2f}" for c in r["min_clearance_m"]) or None,
                r["min_separation_m"],
                f"{r['final_formation_rms_m']:.3g}",
                f"{r['simulated_s'] / max(r['wall_s'], 1e-9):.0f}",
            ]
            for r in rows
        ],
    )
    parts = [
        "## 1. The paper's section III, reproduced",
        "",
        "Command: `make batch` (or `python -m flowswarm_lab.demo --out DIR`), the fast batch mode: "
        "the companion's guidance code and the simulator's vehicle models in one process, no "
        "sockets. Point masses as in the paper; the quadcopter runs use Table 2's vehicle under "
        "the emulated PX4-style flight stack of `sim_bridge` (the same code the live simulator "
        f"runs). Sensing-noise seed {seed}; {wall:.0f} s of wall time for all runs.",
        "",
        table,
        "",
        "Clearance is from a vehicle's centre to the obstacle's surface; a collision is the "
        f"vehicle's radius ({load_vehicle().radius_m:.2f} m) reaching it. The final formation "
        "RMS is the RMS of the 3N-6 distance errors at the end of the run.",
        "",
        "### What the paper leaves out, and what the scenario files chose",
        "",
    ]
    seen = []
    for name, _ in demo.DEMO_RUNS:
        if name in seen:
            continue
        seen.append(name)
        parts.append(f"- **`configs/{name}.yaml`**: {scenario_notes(name)}")
    parts += ["", "### Figures", ""]
    for png in sorted(fig_dir.glob("*.png")):
        parts.append(f"![{png.stem}]({_rel(png, out)})")
        parts.append("")
    return "\n".join(parts)


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "-"
    if isinstance(x, float):
        return f"{x:.{digits}g}"
    return str(x)


#: The campaign files of the report, in order: the reported campaign (point masses, the
#: paper's avoidance model), the same encounters' settings on quadcopters, and the harder one.
CAMPAIGNS = (
    ("campaign", "point masses"),
    ("campaign_quadcopter", "quadcopters under the emulated flight stack"),
    ("campaign_hard", "the harder settings"),
)


def campaign_section(
    out: Path, n_encounters: int | None, workers: int, seed: int | None
) -> tuple[str, dict]:
    """Section 2: every campaign file of :data:`CAMPAIGNS` flown, tabulated and judged (the
    main campaign's ``n_encounters``/``seed`` may be overridden; the others fly their own)."""
    parts = [
        "## 2. flowswarm's law against its rivals",
        "",
        "Every law flies exactly the same randomised encounters (seeds recorded in each "
        "campaign's `campaign.json`), under the same acceleration and speed limits, sensing, "
        "tracker and tick. Each law's share of Algorithm 1's tail (slot gains, hand-back, "
        "avoidance velocity gain) was tuned by one written procedure on encounters from another "
        "master seed (`python -m flowswarm_lab.tuning`, configs/campaign.yaml's `tuning`); the "
        "values each law flies are listed under Gains below.",
        "",
    ]
    first = None
    for name, what in CAMPAIGNS:
        text, result = _one_campaign(out, name, what, n_encounters if first is None else None,
                                     workers, seed if first is None else None)  # fmt: skip
        parts.append(text)
        first = first or result
    parts.append(WHY_LOSSES)
    return "\n".join(parts), first


#: Why flowswarm's law loses where the generated verdicts say it does: the mechanisms, with the
#: measurements behind them (the tuning set of configs/campaign.yaml, 200 encounters of seed 777,
#: flowswarm alone with one value changed; 2-core AMD EPYC VM).
WHY_LOSSES = """### Why flowswarm loses where it loses

* **Clearance.** The flow's body is the obstacle plus the 1 m buffer, and a vehicle that followed
  its streamline exactly would keep the whole buffer. What the 1st percentile loses (0.26 m of it
  on point masses, 0.74 m behind the quadcopter's position loop) is tracking lag: near the body
  the streamlines turn at up to 1.5 |U|, and a vehicle limited in acceleration, tracking the
  flow's velocity through a finite gain, cuts inside them, most with fast obstacles met late.
  ORCA plans over a 3 s horizon and gives way before the buffer is reached. More buffer buys
  clearance with the formation: on the tuning set a 1.4 m buffer gives a p1 clearance of 1.14 m
  instead of 0.83 m and a median re-form of 3.26 s instead of 2.57 s.
* **Re-forming.** The doublet bends the streamlines well before and after the body and deflects
  every vehicle whose relative path comes within 1.5 R of its centre (the miss gate), so vehicles
  leave their slots earlier, go further and come back later than under ORCA, which changes a
  velocity only as much as its horizon needs. The hand-back time is most of the rest: the tuning
  grid offers 1 and 2 s and every law takes 1 s; on the tuning set 0.5 s re-forms flowswarm in
  a median 1.91 s and 0.25 s in 1.53 s at the same clearance. The rivals fly the same tail and
  gain as much (ORCA: 1.37 s at 1 s, 0.91 s at 0.5 s, 0.69 s at 0.25 s), so a finer grid would
  not change the verdict; it is not in this report's tuning.
* **Compute.** In the campaign's batches flowswarm's chain runs in numpy over every pair of
  vehicles (peers are doublets: quadratic in the batch's vehicles) and over ellipsoids; a
  companion's tick past a handful of spheres runs in the compiled kernel.
* **The quadcopter collision.** Four obstacles, two of them at 2.4-2.7 m/s, reach one vehicle
  within a second: the chain applies them one after another (nearest last), and the vehicle,
  already lagging behind its position loop, is 0.12 m inside an obstacle. The paper's flow field
  and the sphere-only variant hit it too.
"""


def _one_campaign(out: Path, name: str, what: str, n_encounters: int | None, workers: int,
                  seed: int | None) -> tuple[str, dict]:  # fmt: skip
    from flowswarm_lab import campaign

    cdir = out / "figures" / name
    if cdir.exists():
        shutil.rmtree(cdir)
    cdir.mkdir(parents=True)
    config = CONFIG_DIR / f"{name}.yaml"
    _log(f"campaign {name} ...")
    t0 = time.perf_counter()
    result = campaign.run_campaign(
        config, n_encounters=n_encounters, workers=workers, seed=seed, progress=True
    )
    wall = time.perf_counter() - t0
    campaign.write_outputs(result, cdir)
    md = campaign.markdown_report(result)
    # the campaign's own title becomes a sub-heading here, its sections one level below
    md = "\n".join(
        "###" + ln[1:] if ln.startswith("# ") else ("##" + ln if ln.startswith("## ") else ln)
        for ln in md.splitlines()
    )
    cmd = f"python -m flowswarm_lab.campaign --config configs/{name}.yaml --workers {workers}"
    if n_encounters:
        cmd += f" --encounters {n_encounters}"
    parts = [
        f"Campaign `{name}` ({what}). Command: `{cmd} --out DIR` ({wall / 60:.1f} min of wall "
        f"time here, {workers} worker processes).",
        "",
        md.strip(),
        "",
        verdicts(result),
        "",
    ]
    for png in sorted(cdir.glob("*.png")):
        parts.append(f"![{png.stem}]({_rel(png, out)})")
        parts.append("")
    return "\n".join(parts), result


#: Metrics of the campaign summary that decide "who does best", and which way is better.
VERDICT_METRICS = (
    ("success_rate", "joint success rate", max),
    ("collision_rate", "collision rate", min),
    ("stall_rate", "stall rate", min),
    ("min_clearance_p1_m", "clearance p1 (m)", max),
    ("min_clearance_p5_m", "clearance p5 (m)", max),
    ("min_separation_min_m", "closest vehicle pair (m)", max),
    ("path_ratio_median", "path-length ratio, median", min),
    ("rms_jerk_median_mps3", "RMS jerk, median (m/s^3)", min),
    ("formation_rms_after_median_m", "formation RMS after, median (m)", min),
    ("reform_time_median_s", "time to re-form, median (s)", min),
    ("us_per_encounter_tick", "compute per encounter-tick (us)", min),
)

#: The law the verdict judges (flowswarm's own, as shipped) and the one it started from.
JUDGED, BEFORE = "flowswarm", "flow"


def verdicts(result: dict) -> str:
    """Metric by metric over all encounters: the best law among the avoiding ones (``none``
    excluded: it wins path length and jerk by not avoiding), where flowswarm's law stands, and
    the paper's flow field beside it. Generated from the numbers, so a loss is stated whatever
    the run says."""
    allr = result["summary"]["subsets"]["all"]
    laws = [law for law in allr if law != "none"]
    rows = []
    losses = []
    for key, label, pick in VERDICT_METRICS:
        vals = {law: allr[law].get(key) for law in laws if allr[law].get(key) is not None}
        vals = {k: v for k, v in vals.items() if not (isinstance(v, float) and math.isnan(v))}
        if not vals:
            continue
        best = pick(vals, key=vals.get)
        mine, before = vals.get(JUDGED), vals.get(BEFORE)
        rows.append([label, best, _fmt(vals[best], 3), _fmt(mine, 3), _fmt(before, 3)])
        if mine is not None and best != JUDGED and mine != vals[best]:
            losses.append(f"{label} ({best} {_fmt(vals[best], 3)} against {_fmt(mine, 3)})")
    text = [
        "#### Who does best, metric by metric (generated from the table above)",
        "",
        _md_table(["metric", "best avoiding law", "its value", f"{JUDGED} (as shipped)",
                   f"{BEFORE} (the paper's)"], rows),  # fmt: skip
        "",
    ]
    if losses:
        text.append(f"{JUDGED} loses on: " + "; ".join(losses) + ".")
    else:
        text.append(f"{JUDGED} is best or tied on every metric in this run.")
    return "\n".join(text)


def _bench_value(r: dict) -> str:
    """A bench row's value exactly as ``make bench`` prints it (:meth:`bench.Row.shown`)."""
    from flowswarm_lab.bench import Row

    fields = {k: r.get(k, "") for k in ("group", "name", "size", "unit", "target")}
    value = float("nan") if r.get("value") is None else float(r["value"])
    return Row(value=value, **fields).shown().strip()


def bench_section(out: Path, quick: bool) -> str:
    _log("benchmarks ...")
    path = out / "figures" / "bench.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    args = [sys.executable, "-m", "flowswarm_lab.bench", "--json", str(path)]
    if quick:
        args.append("--quick")
    proc = subprocess.run(args, capture_output=True, text=True, timeout=1800)
    if proc.returncode != 0:
        raise RuntimeError(f"flowswarm_lab.bench failed:\n{proc.stderr[-2000:]}")
    rows = json.loads(path.read_text())
    groups: dict[str, list] = {}
    for r in rows:
        groups.setdefault(r.get("group", ""), []).append(r)
    parts = [
        "## 3. Benchmarks and scaling",
        "",
        "Command: `make bench` "
        f"(here `python -m flowswarm_lab.bench{' --quick' if quick else ''}`): "
        "best of repeated timed loops, per call, on this 2-core machine; the same run measures "
        "every row, the rivals included. Targets are the project's. Nothing timed is "
        "asserted in the tests.",
        "",
    ]
    for g, rs in groups.items():
        parts.append(f"**{g}**" if g else "")
        parts.append("")
        parts.append(
            _md_table(
                ["benchmark", "size", "value", "target"],
                [
                    [
                        r["name"],
                        r["size"],
                        _bench_value(r),
                        r.get("target") or "",
                    ]
                    for r in rs
                ],
            )
        )
        parts.append("")
    return "\n".join(parts)


def write_report(
    out: Path,
    *,
    n_encounters: int | None = None,
    workers: int = 2,
    seed: int | None = None,
    quick_bench: bool = False,
    skip: tuple[str, ...] = (),
) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    commit = _git_commit()  # before this run rewrites anything
    sections = []
    if "paper" not in skip:
        sections.append(paper_section(out))
    if "campaign" not in skip:
        text, _ = campaign_section(out, n_encounters, workers, seed)
        sections.append(text)
    if "bench" not in skip:
        sections.append(bench_section(out, quick_bench))
    now = _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%d %H:%M UTC")
    head = [
        "# flowswarm: results",
        "",
        f"Generated by `make report` on {now} from commit {commit}, on {cpu_model()} "
        f"({platform.machine()}, {os.cpu_count()} cores), Python {platform.python_version()}. "
        f"Total {(time.perf_counter() - t0) / 60:.1f} min. Do not edit by hand: regenerate.",
        "",
    ]
    path = out / "results.md"
    path.write_text("\n".join(head + sections) + "\n")
    _log(f"wrote {path}")
    return path


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m flowswarm_lab.report", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--out", default="docs", help="output folder (default docs)")
    ap.add_argument("--encounters", type=int, help="campaign encounters (default: the config's)")
    ap.add_argument("--workers", type=int, default=2, help="campaign worker processes")
    ap.add_argument("--seed", type=int, help="campaign master seed (default: the config's)")
    ap.add_argument("--quick-bench", action="store_true", help="make bench --quick")
    ap.add_argument(
        "--skip",
        action="append",
        default=[],
        choices=("paper", "campaign", "bench"),
        help="leave a section out (repeatable)",
    )
    a = ap.parse_args(argv)
    write_report(
        Path(a.out),
        n_encounters=a.encounters,
        workers=a.workers,
        seed=a.seed,
        quick_bench=a.quick_bench,
        skip=tuple(a.skip),
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

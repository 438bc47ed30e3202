"""The campaign's tuning procedure, the same for every law (flowswarm's own and its rivals).

``python -m flowswarm_lab.tuning --config configs/campaign.yaml`` flies every law at every point
of the campaign file's ``tuning.grid`` (the gains of Algorithm 1's tail that no law owns: the
slot gains ``kp``/``kd``, the hand-back time ``activity_decay_s`` and the avoidance velocity gain
``avoid_kd``) on the tuning encounters: ``tuning.encounters`` drawn from ``tuning.seed``, a master
seed other than the reported campaign's, so no reported encounter is tuned on. Each law keeps the
grid point with the best score, compared in this order:

1. the joint success rate (no collision, no vehicle contact, no stall, the formation back within
   10 % on every edge in time; :func:`flowswarm_lab.batch_flight.joint_success`), higher first;
2. the 1st-percentile clearance to the centimetre (the campaign table's resolution), higher first;
3. the median time to re-form, shorter first;
4. the earlier grid point.

It prints the table and the ``tuned:`` section to paste into the campaign file, which the
campaign then flies (:func:`flowswarm_lab.batch_flight.law_gains`). ENU, SI.
"""

from __future__ import annotations

import argparse
import math
import sys
from typing import Any

from flowswarm_lab.batch_flight import campaign_laws
from flowswarm_lab.campaign import run_campaign
from flowswarm_lab.encounters import load_campaign


def score(m: dict[str, Any]) -> tuple[float, float, float]:
    """A law's score at one grid point from its campaign summary (higher is better)."""
    reform = m["reform_time_median_s"]
    reform = reform if reform is not None and math.isfinite(reform) else math.inf
    return (m["success_rate"], round(m["min_clearance_p1_m"], 2), -reform)


def tune(config: str, laws: list[str] | None = None, workers: int = 2) -> dict[str, Any]:
    """Every law at every grid point on the tuning encounters: ``{"rows": [(law, point,
    metrics)], "tuned": {law: point}}``."""
    cfg = load_campaign(config)
    tu = cfg.raw.get("tuning") or {}
    grid = [dict(p) for p in tu.get("grid") or [{}]]
    raw = {**cfg.raw, "seed": int(tu.get("seed", cfg.seed + 1))}
    rows: list[tuple[str, dict[str, Any], dict[str, Any]]] = []
    best: dict[str, tuple[tuple[float, float, float], dict[str, Any]]] = {}
    for k, point in enumerate(grid):
        res = run_campaign(
            {**raw, "tuned": {law: point for law in (laws or campaign_laws())}},
            n_encounters=int(tu.get("encounters", 200)),
            workers=workers,
            laws=laws,
        )
        for law, m in res["summary"]["subsets"]["all"].items():
            rows.append((law, point, m))
            sc = score(m)
            if law not in best or sc > best[law][0]:
                best[law] = (sc, point)
        sys.stderr.write(f"tuning: grid point {k + 1}/{len(grid)} done\n")
    return {"rows": rows, "tuned": {law: p for law, (_, p) in best.items()}}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="configs/campaign.yaml")
    ap.add_argument("--laws", nargs="*", default=None)
    ap.add_argument("--workers", type=int, default=2)
    a = ap.parse_args(argv)
    out = tune(a.config, a.laws, a.workers)
    print("| law | grid point | success | clear p1 (m) | reform med (s) |")
    print("|---|---|---|---|---|")
    for law, point, m in out["rows"]:
        pt = ", ".join(f"{k} {v}" for k, v in point.items())
        reform = m["reform_time_median_s"]
        print(f"| {law} | {pt} | {m['success_rate']:.3f} | {m['min_clearance_p1_m']:.2f} | "
              f"{'-' if reform is None else f'{reform:.2f}'} |")
    print("\ntuned:")
    for law, point in out["tuned"].items():
        print(f"  {law}: {{{', '.join(f'{k}: {v}' for k, v in point.items())}}}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

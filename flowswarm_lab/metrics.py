"""Run metrics: what a flight's records say about its encounter, the same for the live
evaluation (:func:`flowswarm_lab.launcher.evaluate_run`) and the batch runs."""

from __future__ import annotations

import numpy as np

from sim_bridge.batch import RunRecord

#: The formation has re-formed once the RMS of its rigid-graph distance errors stays below this
#: for good (m).
REFORM_THRESHOLD_M = 0.15


def encounter_metrics(rec: RunRecord, buffer_m: float) -> dict:
    """The live evaluation's encounter results (:func:`flowswarm_lab.launcher.evaluate_run`) from a
    batch run (time zero = trajectory start, the end = landing): collisions, min clearance per
    obstacle, min separation, the max formation RMS before / during / after (the last 5 s) the
    encounter (any vehicle within ``2 (buffer_m + 1)`` of an obstacle surface), and the time from
    the encounter's end until the RMS stays below the re-form threshold (None: never)."""
    t, rms = rec.t_s, rec.formation_rms_m
    near = (rec.clearance_m < 2.0 * (buffer_m + 1.0)).any(axis=(1, 2))
    out = {
        "collisions": rec.collisions,
        "min_clearance_m": [round(float(c), 3) for c in rec.min_clearance_m],
        "min_separation_m": round(float(rec.separation_m.min()), 3),
        "rms_before_m": None,
        "rms_during_m": None,
        "rms_after_m": None,
        "reform_time_s": None,
    }
    if not near.any():
        return out
    idx = np.flatnonzero(near)
    t0, t1 = t[idx[0]], t[idx[-1]]
    before, after = t < t0, t > t1
    out["rms_before_m"] = round(float(rms[before].max()), 4) if before.any() else None
    out["rms_during_m"] = round(float(rms[~before & ~after].max()), 4)
    if after.any():
        tail = after & (t >= t[-1] - 5.0)
        out["rms_after_m"] = round(float(rms[tail if tail.any() else after].max()), 4)
        bad = np.flatnonzero(after & (rms >= REFORM_THRESHOLD_M))
        ok = np.flatnonzero(after & (np.arange(t.size) > (bad[-1] if bad.size else -1)))
        if ok.size:
            out["reform_time_s"] = round(float(t[ok[0]] - t1), 2)
    return out

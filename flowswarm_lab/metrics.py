"""Run metrics: what a flight's records say about its encounter, the same for the live
evaluation (:func:`flowswarm_lab.launcher.evaluate_run`) and the batch runs."""

from __future__ import annotations

import numpy as np

from sim_bridge.batch import RunRecord

#: The formation has re-formed once the RMS of its rigid-graph distance errors stays below this
#: for good (m).
REFORM_THRESHOLD_M = 0.15


#: How long before the end of a flight its "after the encounter" formation figure is taken, s.
AFTER_WINDOW_S = 5.0


def vehicle_margins(clearance: np.ndarray, pos: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Each vehicle's smallest clearance to an obstacle's surface and smallest distance to
    another vehicle over the samples, (N,) each, m (inf: no obstacle, no other vehicle), from
    ``clearance`` (T, N, M) and ``pos`` (T, N, 3)."""
    n = pos.shape[1]
    clear = clearance.min(axis=(0, 2)) if clearance.size else np.full(n, np.inf)
    if n < 2 or pos.shape[0] == 0:
        return clear, np.full(n, np.inf)
    gap = np.linalg.norm(pos[:, :, None, :] - pos[:, None, :, :], axis=-1)
    gap[:, np.arange(n), np.arange(n)] = np.inf
    return clear, gap.min(axis=(0, 2))


def encounter_reach_m(buffer_m: float) -> float:
    """The encounter: any vehicle within this of an obstacle's surface (``2 (buffer + 1)``)."""
    return 2.0 * (buffer_m + 1.0)


def encounter_window(
    t: np.ndarray, clearance: np.ndarray, reach_m: float
) -> tuple[float | None, float | None]:
    """First and last time (of ``t``) any vehicle has an obstacle surface within ``reach_m``
    (``clearance``: (T, N, M)); (None, None) without an encounter."""
    near = (clearance < reach_m).any(axis=(1, 2)) if clearance.size else np.zeros(t.shape, bool)
    if not near.any():
        return None, None
    idx = np.flatnonzero(near)
    return float(t[idx[0]]), float(t[idx[-1]])


def formation_windows(
    t: np.ndarray, rms: np.ndarray, enc: tuple[float | None, float | None], end_s: float
) -> dict:
    """The formation around an encounter ``enc`` = (start, end), from the RMS series of its
    rigid-graph distance errors: the largest RMS before, during, and in the last
    ``AFTER_WINDOW_S`` before ``end_s`` (after the encounter), and the time from the encounter's
    end until the RMS stays below ``REFORM_THRESHOLD_M`` for good (None: never, or no
    encounter)."""
    out = {"rms_before_max_m": None, "rms_during_max_m": None, "rms_after_max_m": None,
           "reform_time_s": None}  # fmt: skip
    t0, t1 = enc
    if t0 is None or rms.size == 0:
        return out

    def largest(mask: np.ndarray) -> float | None:
        return round(float(np.max(rms[mask])), 4) if mask.any() else None

    after = t > t1
    out["rms_before_max_m"] = largest(t < t0)
    out["rms_during_max_m"] = largest((t >= t0) & (t <= t1))
    if after.any():
        tail = after & (t >= end_s - AFTER_WINDOW_S)
        out["rms_after_max_m"] = largest(tail if tail.any() else after)
        bad = np.flatnonzero(after & (rms >= REFORM_THRESHOLD_M))
        ok = np.flatnonzero(after & (np.arange(t.size) > (bad[-1] if bad.size else -1)))
        if ok.size:
            out["reform_time_s"] = round(float(t[ok[0]] - t1), 2)
    return out


def encounter_metrics(rec: RunRecord, buffer_m: float) -> dict:
    """A batch run's encounter results, as the live evaluation's
    (:func:`flowswarm_lab.launcher.evaluate_run`; time zero = trajectory start, the end =
    landing): collisions, min clearance per obstacle, min separation, and
    :func:`formation_windows` around the encounter."""
    t = rec.t_s
    enc = encounter_window(t, rec.clearance_m, encounter_reach_m(buffer_m))
    return {
        "collisions": rec.collisions,
        "min_clearance_m": [round(float(c), 3) for c in rec.min_clearance_m],
        "min_separation_m": round(float(rec.separation_m.min()), 3),
    } | formation_windows(t, rec.formation_rms_m, enc, float(t[-1]))

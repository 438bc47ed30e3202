"""Per-encounter metrics of the campaign (pure; histories are (T, N, 3)): path length, RMS jerk,
formation RMS series, separation, the formation after the encounter and the time to re-form."""

from __future__ import annotations

import numpy as np

from companion.guidance.vrb import as_edge_array

# ================================================================================================
# Metrics (pure; histories are (T, N, 3))
# ================================================================================================


def path_length(positions: np.ndarray) -> np.ndarray:
    """Length of each path, (N,), from positions (T, N, 3)."""
    return np.linalg.norm(np.diff(positions, axis=0), axis=-1).sum(axis=0)


def path_length_ratio(positions: np.ndarray, reference_positions: np.ndarray) -> float:
    """Flown path length over the reference path length, mean over the vehicles."""
    return float(np.mean(path_length(positions) / path_length(reference_positions)))


def rms_jerk(accelerations: np.ndarray, dt_s: float) -> float:
    """RMS of the jerk ``|a_{k+1} - a_k| / dt`` over ticks and vehicles, m/s^3; accelerations
    (T, N, 3) sampled every ``dt_s``."""
    j = np.diff(accelerations, axis=0) / dt_s
    return float(np.sqrt(np.mean(np.einsum("tnk,tnk->tn", j, j)))) if j.size else 0.0


def _edge_errors(positions: np.ndarray, edges: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """(T, m) the rigid-graph distance errors ``d - L`` at each sample ((T, 0) without edges)."""
    e = as_edge_array(edges)
    if e.shape[0] == 0:
        return np.zeros((positions.shape[0], 0))
    return np.linalg.norm(positions[:, e[:, 0]] - positions[:, e[:, 1]], axis=-1) - lengths


def formation_rms_series(
    positions: np.ndarray, edges: np.ndarray, lengths: np.ndarray
) -> np.ndarray:
    """(T,) RMS of the rigid-graph distance errors at each sample (zeros without edges)."""
    err = _edge_errors(positions, edges, lengths)
    return np.sqrt(np.mean(err**2, axis=1)) if err.shape[1] else np.zeros(err.shape[0])


def edge_error_fraction_series(
    positions: np.ndarray, edges: np.ndarray, lengths: np.ndarray
) -> np.ndarray:
    """(T,) the largest relative distance error over the rigid-graph edges, ``max |d - L| / L``,
    at each sample (zeros without edges): the formation is "within 10 %" where it is <= 0.1."""
    err = _edge_errors(positions, edges, lengths)
    return np.max(np.abs(err) / lengths, axis=1) if err.shape[1] else np.zeros(err.shape[0])


def min_separation(positions: np.ndarray) -> float:
    """Minimum over samples of the smallest vehicle-vehicle distance (inf for one vehicle)."""
    n = positions.shape[1]
    if n < 2:
        return float("inf")
    i, j = np.triu_indices(n, 1)
    return float(np.linalg.norm(positions[:, i] - positions[:, j], axis=-1).min())


def rms_after(t_s: np.ndarray, series: np.ndarray, t_from_s: float) -> float:
    """RMS over the samples at ``t >= t_from_s`` of ``series``."""
    sel = series[t_s >= t_from_s - 1e-9]
    return float(np.sqrt(np.mean(sel**2))) if sel.size else float("nan")


def reform_time(t_s: np.ndarray, series: np.ndarray, t_from_s: float, threshold: float) -> float:
    """Time from ``t_from_s`` until ``series`` is at or below ``threshold`` for good; 0 if it
    never exceeds it after ``t_from_s``; NaN if it still does at the last sample."""
    sel = t_s >= t_from_s - 1e-9
    above = np.flatnonzero(series[sel] > threshold)
    if above.size == 0:
        return 0.0
    ts = t_s[sel]
    if above[-1] == ts.size - 1:
        return float("nan")
    return float(ts[above[-1] + 1] - t_from_s)

"""Peers' states between their messages: dead reckoning from the last published state.

A companion runs the formation law every tick over its own state and its peers'. When peers
publish less often than the law ticks, each peer's last message is flown forward to the present
from its published velocity (constant velocity), or velocity and acceleration (constant
acceleration):

    tau = clip(age, 0, max_horizon)
    p(t) = p + v tau + a tau^2 / 2,    v(t) = v + a tau

The horizon clamp keeps a stale peer (a lost link, a dead process) from being flown forward for
ever: past ``max_horizon_s`` it is held where the extrapolation left it (whether such a peer is
still a member is the caller's decision, e.g. the bus's ``max_age_s``). A negative age (a send
time ahead of the receiver's clock, by clock skew) is taken as zero: a peer is never flown
backwards.

Pure (no I/O, no state); ENU, SI; any number of peers at once, no loops over peers.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

__all__ = ["extrapolate_peers"]


def _finite_vectors(name: str, x: ArrayLike) -> Array:
    a = np.asarray(x, dtype=float)
    if a.ndim < 1 or a.shape[-1] != 3:
        raise ValueError(f"{name} must be (..., 3), got shape {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite entries")
    return a


def extrapolate_peers(
    position: ArrayLike,
    velocity: ArrayLike,
    acceleration: ArrayLike | None,
    age_s: ArrayLike,
    max_horizon_s: float,
    max_acceleration: float = math.inf,
) -> tuple[Array, Array]:
    """Position and velocity of peers ``age_s`` after their last published state.

    Args:
        position: (N, 3) (or any (..., 3)) published positions, m.
        velocity: same shape, published velocities, m/s.
        acceleration: same shape, m/s^2, or None for constant velocity.
        age_s: () or (N,) (the leading shape of ``position``), time since each state, s.
            Clipped to ``[0, max_horizon_s]``: a negative age (including -inf) counts as 0, an age
            beyond the horizon (including +inf) as ``max_horizon_s``.
        max_horizon_s: the longest a state is flown forward, s; finite, >= 0 (0 holds the last
            state: no extrapolation).
        max_acceleration: an acceleration longer than this (m/s^2) is shortened to it, along
            its direction: no peer is flown forward faster than a vehicle can accelerate.

    Returns:
        ``(position, velocity)``, new float arrays of the shape of ``position``.

    Raises:
        ValueError: a non-finite position, velocity or acceleration entry, a NaN age, a negative
            or non-finite ``max_horizon_s``, or shapes that do not match. (The wire decoder drops
            non-finite states before they get here; this is the last line, and it does not guess.)
    """
    p = _finite_vectors("position", position)
    v = _finite_vectors("velocity", velocity)
    if v.shape != p.shape:
        raise ValueError(f"velocity shape {v.shape} != position shape {p.shape}")
    h = float(max_horizon_s)
    if not (math.isfinite(h) and h >= 0.0):
        raise ValueError(f"max_horizon_s must be finite and >= 0, got {max_horizon_s}")
    age = np.asarray(age_s, dtype=float)
    if np.isnan(age).any():
        raise ValueError("age_s has NaN entries")
    if age.ndim and age.shape != p.shape[:-1]:
        raise ValueError(f"age_s shape {age.shape} != {p.shape[:-1]} (or a scalar)")
    tau = np.minimum(np.maximum(age, 0.0), h)[..., None]  # (np.clip's overhead, not its result)
    if acceleration is None:
        return p + v * tau, v.copy()
    a = _finite_vectors("acceleration", acceleration)
    if a.shape != p.shape:
        raise ValueError(f"acceleration shape {a.shape} != position shape {p.shape}")
    if not max_acceleration >= 0.0:
        raise ValueError(f"max_acceleration must be >= 0, got {max_acceleration}")
    if math.isfinite(max_acceleration):
        norm = np.sqrt(np.einsum("...i,...i->...", a, a))[..., None]
        a = a * np.minimum(1.0, max_acceleration / np.maximum(norm, 1e-300))
    return p + tau * (v + 0.5 * a * tau), v + a * tau

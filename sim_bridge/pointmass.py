"""Point-mass vehicle model: the paper's "unconstrained point mass" (section III).

``m r'' = f_cmd - m g e3`` with the commanded force held constant over each step (zero-order
hold), integrated exactly for that constant acceleration. Vectorised over vehicles; ENU, SI.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class PointMassSwarm:
    """State of N point masses. ``position_m`` and ``velocity_mps`` are (N, 3) ENU arrays."""

    position_m: np.ndarray
    velocity_mps: np.ndarray
    mass_kg: np.ndarray  # (N,)
    gravity_mps2: float = 9.81
    ground_z_m: float | None = None  # None: no ground (the paper's free point masses)

    @classmethod
    def at_rest(
        cls, positions: np.ndarray, mass_kg: float, gravity_mps2: float = 9.81
    ) -> PointMassSwarm:
        p = np.array(positions, dtype=float, copy=True)
        return cls(p, np.zeros_like(p), np.full(p.shape[0], float(mass_kg)), gravity_mps2)

    def step(self, force_n: np.ndarray, dt_s: float) -> None:
        """Advance ``dt_s`` under the total commanded force (N, 3), gravity added here."""
        acc = force_n / self.mass_kg[:, None]
        acc[:, 2] -= self.gravity_mps2
        self.position_m += self.velocity_mps * dt_s + 0.5 * acc * dt_s * dt_s
        self.velocity_mps += acc * dt_s
        if self.ground_z_m is not None:
            below = self.position_m[:, 2] < self.ground_z_m
            self.position_m[below, 2] = self.ground_z_m
            self.velocity_mps[below] = 0.0

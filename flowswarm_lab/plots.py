"""Paper-style figures of a run (PNG): trajectories (top / isometric / front / side), clearance to
each obstacle over time, inter-vehicle distances over time. matplotlib with the Agg backend."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sim_bridge.batch import RunRecord  # noqa: E402


def _sphere_outline(ax, centre, radius, plane, **kw):
    a = np.linspace(0, 2 * np.pi, 64)
    i, j = plane
    ax.plot(centre[i] + radius * np.cos(a), centre[j] + radius * np.sin(a), **kw)


def plot_trajectories(rec: RunRecord, path: Path, radii: np.ndarray | None = None) -> Path:
    """Top, front, side and isometric views of the vehicles' paths and the obstacles' tracks."""
    fig = plt.figure(figsize=(12, 10))
    views = [("top view (x-y)", (0, 1)), ("front view (x-z)", (0, 2)), ("side view (y-z)", (1, 2))]
    p, o = rec.position_m, rec.obstacle_position_m
    n, m = p.shape[1], o.shape[1]
    colours = plt.cm.tab10(np.arange(max(n, 1)) % 10)
    radii = np.ones(m) if radii is None else radii
    for k, (title, (i, j)) in enumerate(views):
        ax = fig.add_subplot(2, 2, k + 1)
        for v in range(n):
            ax.plot(p[:, v, i], p[:, v, j], color=colours[v], lw=1.2, label=f"vehicle {v + 1}")
            ax.plot(p[0, v, i], p[0, v, j], "o", color=colours[v], ms=3)
        for b in range(m):
            ax.plot(o[:, b, i], o[:, b, j], "k--", lw=0.8)
            # the obstacle where it was when the vehicles were closest to it
            kmin = int(np.argmin(rec.clearance_m[:, :, b].min(axis=1)))
            _sphere_outline(ax, o[kmin, b], radii[b], (i, j), color="k", lw=1.0)
        ax.set_title(title)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    ax = fig.add_subplot(2, 2, 4, projection="3d")
    for v in range(n):
        ax.plot(p[:, v, 0], p[:, v, 1], p[:, v, 2], color=colours[v], lw=1.0)
    for b in range(m):
        ax.plot(o[:, b, 0], o[:, b, 1], o[:, b, 2], "k--", lw=0.8)
    ax.set_title("isometric")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_zlabel("z (m)")
    if n <= 10:
        fig.axes[0].legend(fontsize=7, loc="best")
    fig.suptitle(f"{rec.scenario}: trajectories (ENU)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_clearance(rec: RunRecord, path: Path) -> Path:
    """Clearance (vehicle centre to obstacle surface) over time, per obstacle, per vehicle."""
    m = rec.clearance_m.shape[2]
    fig, axes = plt.subplots(max(m, 1), 1, figsize=(9, 3 * max(m, 1)), squeeze=False)
    for b in range(m):
        ax = axes[b, 0]
        for v in range(rec.clearance_m.shape[1]):
            ax.plot(rec.t_s, rec.clearance_m[:, v, b], lw=1.0, label=f"vehicle {v + 1}")
        ax.axhline(rec.vehicle_radius_m, color="r", ls="--", lw=1, label="vehicle radius")
        ax.axhline(0.0, color="k", lw=0.8)
        name = rec.obstacle_names[b] if b < len(rec.obstacle_names) else f"obstacle {b + 1}"
        ax.set_title(f"clearance to {name} (min {rec.min_clearance_m[b]:.2f} m)")
        ax.set_ylabel("m")
        ax.set_ylim(-0.5, min(12.0, float(np.nanmax(rec.clearance_m[:, :, b])) + 0.5))
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel("t (s)")
    if rec.clearance_m.shape[1] <= 10 and m:
        axes[0, 0].legend(fontsize=7, ncol=3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_distances(rec: RunRecord, path: Path) -> Path:
    """The rigid graph's inter-vehicle distances over time, and the formation RMS error."""
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(9, 7), sharex=True)
    for k, (i, j) in enumerate(rec.edges):
        ax1.plot(rec.t_s, rec.edge_distance_m[:, k], lw=0.9, label=f"({i + 1},{j + 1})")
        ax1.axhline(rec.lengths_m[k], color="0.7", lw=0.5, ls=":")
    ax1.set_ylabel("distance (m)")
    ax1.set_title(f"{rec.scenario}: the {len(rec.edges)} constrained inter-vehicle distances")
    if len(rec.edges) <= 24:
        ax1.legend(fontsize=6, ncol=6)
    ax1.grid(alpha=0.3)
    ax2.semilogy(rec.t_s, np.maximum(rec.formation_rms_m, 1e-6))
    ax2.set_ylabel("formation RMS error (m)")
    ax2.set_xlabel("t (s)")
    ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_attitudes(rec: RunRecord, path: Path) -> Path:
    """Roll, pitch and yaw (ENU/FLU, 3-2-1) of every vehicle over time."""
    from companion.guidance.rotations import quat_to_euler

    eul = np.degrees(quat_to_euler(rec.attitude_wxyz))  # (T, N, 3) roll, pitch, yaw
    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    for a, name in enumerate(("roll", "pitch", "yaw")):
        for v in range(eul.shape[1]):
            axes[a].plot(rec.t_s, eul[:, v, a], lw=0.9, label=f"vehicle {v + 1}")
        axes[a].set_ylabel(f"{name} (deg)")
        axes[a].grid(alpha=0.3)
    axes[0].set_title(f"{rec.scenario}: attitudes")
    axes[-1].set_xlabel("t (s)")
    if eul.shape[1] <= 10:
        axes[0].legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_states(rec: RunRecord, path: Path, vehicle: int = 0) -> Path:
    """Reference against actual states of one vehicle: x, y, z position, speed, and attitude
    (the paper's single-quadcopter figure)."""
    from companion.guidance.rotations import quat_to_euler

    p, r = rec.position_m[:, vehicle], rec.reference_m[:, vehicle]
    fig, axes = plt.subplots(3, 2, figsize=(11, 8), sharex=True)
    for a in range(3):
        ax = axes[a, 0]
        ax.plot(rec.t_s, r[:, a], "k--", lw=1.0, label="reference")
        ax.plot(rec.t_s, p[:, a], lw=1.1, label="actual")
        ax.set_ylabel("xyz"[a] + " (m)")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    axes[0, 0].set_title(f"{rec.scenario}: vehicle {vehicle + 1} position (ENU)")
    err = np.linalg.norm(p - r, axis=1)
    axes[0, 1].plot(rec.t_s, err, lw=1.0)
    axes[0, 1].set_ylabel("|r - r_d| (m)")
    axes[0, 1].set_title("tracking error (grows while avoiding)")
    axes[0, 1].grid(alpha=0.3)
    axes[1, 1].plot(rec.t_s, np.linalg.norm(rec.velocity_mps[:, vehicle], axis=1), lw=1.0)
    axes[1, 1].set_ylabel("speed (m/s)")
    axes[1, 1].grid(alpha=0.3)
    eul = np.degrees(quat_to_euler(rec.attitude_wxyz[:, vehicle]))
    for a, name in enumerate(("roll", "pitch", "yaw")):
        axes[2, 1].plot(rec.t_s, eul[:, a], lw=0.9, label=name)
    axes[2, 1].set_ylabel("attitude (deg)")
    axes[2, 1].legend(fontsize=8)
    axes[2, 1].grid(alpha=0.3)
    axes[2, 0].set_xlabel("t (s)")
    axes[2, 1].set_xlabel("t (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

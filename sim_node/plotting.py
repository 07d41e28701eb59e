"""Trajectory pictures in the paper's Fig. 8 style, from an episode record.

Robots are circles with time labels (seconds) every few seconds, one colour per robot; moving
obstacles are squares (grey, fading in time); static obstacles filled grey circles; targets
stars; a robot that collided ends in a red cross.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np


def plot_episode(record: dict, path: str | Path, title: str = "", label_every_s: float = 4.0):
    """Draw `record["trajectory"]` (see `sim_node.evaluate.trajectory_record`) to a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle

    traj = record.get("trajectory", record)
    rpos = np.asarray(traj["robot_pos"])  # (T+1, N, 2)
    opos = np.asarray(traj["obstacle_pos"])  # (T+1, M+S, 2)
    orad = np.asarray(traj["obstacle_radius"])
    targets = np.asarray(traj["targets"])
    dt, r = traj["dt"], traj["robot_radius"]
    M = int(traj["num_moving_obstacles"])
    steps, N = rpos.shape[0], rpos.shape[1]
    # the arena, widened to whatever left it (robots are not walled in)
    half = max(traj["arena_size"] / 2, float(np.abs(rpos).max(initial=0.0)) + r)
    colours = plt.get_cmap("tab10")
    every = max(1, int(round(label_every_s / dt)))

    fig, ax = plt.subplots(figsize=(6.4, 6.4))
    for k in range(M, opos.shape[1]):
        ax.add_patch(Circle(opos[0, k], orad[k], color="0.55", zorder=1))
    for t in range(0, steps, every):
        alpha = 0.25 + 0.75 * t / max(steps - 1, 1)
        for j in range(M):
            side = np.sqrt(np.pi) * orad[j]  # square of the obstacle disc's area
            ax.add_patch(Rectangle(opos[t, j] - side / 2, side, side, fill=False,
                                   ec="0.3", alpha=alpha, lw=1.0, zorder=2))
            ax.text(*opos[t, j], f"{t * dt:.0f}", fontsize=6, ha="center", va="center",
                    color="0.3", zorder=3)
        for i in range(N):
            ax.add_patch(Circle(rpos[t, i], r, fill=False, ec=colours(i % 10), alpha=alpha,
                                lw=1.2, zorder=4))
            ax.text(*rpos[t, i], f"{t * dt:.0f}", fontsize=6, ha="center", va="center",
                    color=colours(i % 10), zorder=5)
    for i in range(N):
        ax.plot(rpos[:, i, 0], rpos[:, i, 1], color=colours(i % 10), lw=0.8, zorder=3,
                label=f"robot {i}")
        ax.add_patch(Circle(rpos[-1, i], r, color=colours(i % 10), alpha=0.9, zorder=4))
    for j in range(M):
        ax.plot(opos[:, j, 0], opos[:, j, 1], color="0.5", lw=0.6, ls="--", zorder=1,
                label="moving obstacles" if j == 0 else None)
    if opos.shape[1] > M:
        ax.scatter([], [], s=60, c="0.55", label="static obstacles")
    collided = np.asarray(traj.get("collided", [False] * N), dtype=bool)
    if collided.any():
        ends = rpos[-1, collided]
        ax.scatter(ends[:, 0], ends[:, 1], marker="x", s=120, c="red", linewidths=2.5,
                   zorder=7, label="collision")
    ax.scatter(targets[:, 0], targets[:, 1], marker="*", s=220, c="gold", edgecolors="k",
               zorder=6, label="targets")
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    outcome = record.get("outcome", "")
    ax.set_title(" ".join(x for x in [title, f"episode {record.get('episode_id', '')}",
                                       outcome] if x), fontsize=10, wrap=True)
    ax.legend(loc="upper right", fontsize=7, title="labels: time [s]", title_fontsize=7,
              framealpha=0.8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)

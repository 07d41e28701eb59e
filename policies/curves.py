"""Learning curves (Fig. 4 style): mean episode reward against environment steps."""

from __future__ import annotations

import csv
import math
from pathlib import Path


def read_curve(path: str | Path) -> tuple[list[int], list[float]]:
    """(steps, mean_episode_reward) of a `hrmr train` CSV log; updates without episodes skipped."""
    steps, rewards = [], []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None or not {"steps", "mean_episode_reward"} <= set(
            reader.fieldnames
        ):
            raise ValueError(f"{path}: not a training log (needs steps, mean_episode_reward)")
        for row in reader:
            value = float(row["mean_episode_reward"])
            if not math.isnan(value):
                steps.append(int(row["steps"]))
                rewards.append(value)
    return steps, rewards


def _smooth(values: list[float], weight: float) -> list[float]:
    out, last = [], None
    for v in values:
        last = v if last is None else weight * last + (1 - weight) * v
        out.append(last)
    return out


def plot_curves(
    csv_paths: list[str | Path],
    out_png: str | Path,
    labels: list[str] | None = None,
    smooth: float = 0.6,
    max_steps: int | None = None,
) -> Path:
    """One line per run (exponentially smoothed, raw values faint); writes `out_png`.

    max_steps: drop the updates after this many environment steps, so that runs of different
    lengths are compared over their common budget."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    for i, path in enumerate(csv_paths):
        steps, rewards = read_curve(path)
        if max_steps is not None:
            keep = [i for i, s in enumerate(steps) if s <= max_steps]
            steps, rewards = [steps[i] for i in keep], [rewards[i] for i in keep]
        label = labels[i] if labels else Path(path).parent.name or Path(path).stem
        (line,) = ax.plot(steps, _smooth(rewards, smooth), label=label)
        ax.plot(steps, rewards, color=line.get_color(), alpha=0.25, linewidth=0.8)
    ax.set_xlabel("environment steps")
    ax.set_ylabel("mean episode reward")
    ax.grid(alpha=0.3)
    ax.legend()
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    plt.close(fig)
    return out_png

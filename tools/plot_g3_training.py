"""docs/figures/scal_g3_training.png: run G3's training log per curriculum stage, and its
snapshots' seed-777 success at 18 and 20 robots (the first 200 episodes of each
`hrmr eval --scenario scalability --seed 777 --json runs/evals/...` made to choose among them).

Why kept: it shows the plateau that ended G3 (the evaluations live under runs/, so run it from the
repository root of the session that made them).
"""

from __future__ import annotations

import csv
import glob
import json
import re
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

LOG = "policies/training/hrmr-navi-scal-G3.csv"
OUT = "docs/figures/scal_g3_training.png"
SHIPPED_AT = 230.4  # thousand steps: update 72, shipped as hrmr-navi-scal-v4


def _first_success(path: str, episodes: int = 200) -> float:
    data = json.loads(Path(path).read_text())
    records = sorted(data["records"], key=lambda r: r["episode_id"])[:episodes]
    return sum(r["outcome"] == "success" for r in records) / len(records)


def _snapshot_points(robots: int) -> list[tuple[int, float]]:
    points = {}  # update -> success; the first 200 of 500 episodes are the 200-episode screen's
    for pattern in (f"runs/evals/scr_hrmr-navi-scal-G3_u*_n{robots}.json",
                    f"runs/evals/scal500_hrmr-navi-scal-G3_u*_n{robots}.json"):
        for path in glob.glob(pattern):
            update = int(re.search(r"_u(\d+)_", path).group(1))
            points[update] = _first_success(path)
    return sorted(points.items())


def main() -> None:
    fig, (log_ax, eval_ax) = plt.subplots(1, 2, figsize=(11, 4))
    rows = list(csv.DictReader(Path(LOG).read_text().splitlines()))
    for robots, color in [(20, "C0"), (16, "C1"), (12, "C2"), (8, "C3")]:
        xs = [int(r["steps"]) / 1e3 for r in rows if int(r["robots"]) == robots]
        ys = [float(r["success_rate"]) for r in rows if int(r["robots"]) == robots]
        mean = [sum(ys[max(0, i - 4):i + 1]) / len(ys[max(0, i - 4):i + 1]) for i in range(len(ys))]
        log_ax.plot(xs, ys, ".", color=color, ms=3, alpha=0.4)
        log_ax.plot(xs, mean, "-", color=color, lw=1.2,
                    label=f"{robots} robots (mean of its last 5 stages)")
    log_ax.axvline(SHIPPED_AT, color="k", ls=":", lw=1)
    log_ax.text(SHIPPED_AT + 3, 0.97, "scal-v4 (u72)", fontsize=8)
    log_ax.set(xlabel="env steps (thousands) since scal-v3", ylabel="training success (stochastic)",
               title="G3 training log, per curriculum stage", ylim=(0.4, 1.02))
    log_ax.legend(fontsize=8)
    for robots, marker in [(18, "o"), (20, "s")]:
        points = _snapshot_points(robots)
        if points:
            eval_ax.plot(*zip(*points, strict=True), marker + "-",
                         label=f"{robots} robots, 200 episodes")
    eval_ax.set(xlabel="G3 update", ylabel="success, seed 777 (validation)", ylim=(0.75, 0.95),
                title="G3 snapshots on seed 777 (first 200 episodes)")
    eval_ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT, dpi=110)
    print(f"wrote {OUT}")


if __name__ == "__main__":
    main()

"""Learning-curve plotting from training CSV logs."""

from __future__ import annotations

import pytest

from policies.curves import plot_curves, read_curve
from policies.trainer import CSV_FIELDS


def _log(path, rewards):
    lines = [",".join(CSV_FIELDS)]
    for i, r in enumerate(rewards, 1):
        row = {k: "0" for k in CSV_FIELDS}
        row.update(update=str(i), steps=str(100 * i), mean_episode_reward=str(r))
        lines.append(",".join(row[k] for k in CSV_FIELDS))
    path.write_text("\n".join(lines) + "\n")


def test_plot_two_runs(tmp_path):
    _log(tmp_path / "a.csv", [-1.0, "nan", 0.5, 1.0])
    _log(tmp_path / "b.csv", [-2.0, 0.0])
    assert read_curve(tmp_path / "a.csv") == ([100, 300, 400], [-1.0, 0.5, 1.0])
    out = plot_curves([tmp_path / "a.csv", tmp_path / "b.csv"], tmp_path / "c.png")
    assert out.stat().st_size > 1000


def test_not_a_log(tmp_path):
    (tmp_path / "x.csv").write_text("a,b\n1,2\n")
    with pytest.raises(ValueError, match="x.csv"):
        read_curve(tmp_path / "x.csv")

"""`hrmr average`: the mean of fine-tunes' weights is a policy, and what cannot be averaged is
refused by name."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from policies.checkpoint import CheckpointError, file_sha256, load_checkpoint, save_checkpoint
from policies.controller import load_model
from policies.weight_average import average_checkpoints

REPO = Path(__file__).parents[1]
POLICY = REPO / "policies/checkpoints/hrmr-navi-v8.pt"


def _shifted(tmp_path: Path, name: str, shift: float) -> Path:
    data = load_checkpoint(POLICY)
    data["model"] = {k: v + shift for k, v in data["model"].items()}
    data["run_config"] = {**data["run_config"], "seed": 1000 + int(shift * 10)}
    for key in ("format", "version"):
        data.pop(key)
    save_checkpoint(tmp_path / name, data)
    return tmp_path / name


def _hrmr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hrmr_nodes.cli", "average", *map(str, args)],
                          cwd=REPO, capture_output=True, text=True, timeout=120)


def test_the_mean_of_three_policies_is_a_policy_that_records_its_ingredients(tmp_path):
    low, high = _shifted(tmp_path, "low.pt", -0.3), _shifted(tmp_path, "high.pt", 0.6)
    out = tmp_path / "soup.pt"
    done = _hrmr("--out", out, POLICY, low, high)
    assert done.returncode == 0, done.stderr
    assert "the mean of 3 policies" in done.stdout
    base, mean = load_checkpoint(POLICY), load_checkpoint(out)
    for name, weight in base["model"].items():
        torch.testing.assert_close(mean["model"][name], weight + 0.1)
    assert "optimizer" not in mean and mean["model_config"] == base["model_config"]
    assert [s["sha256"] for s in mean["averaged_from"]] == [
        file_sha256(p) for p in (POLICY, low, high)]
    assert [s["seed"] for s in mean["averaged_from"]][1:] == [997, 1006]
    assert mean["counters"]["global_step"] == 3 * base["counters"]["global_step"]
    assert mean["model_config"] == base["model_config"]
    model, _ = load_model(out)  # what hrmr eval and the robot node load
    assert all(torch.equal(p, mean["model"][n]) for n, p in model.state_dict().items())


def test_what_cannot_be_averaged_is_refused_by_name(tmp_path):
    with pytest.raises(CheckpointError, match="at least two"):
        average_checkpoints([POLICY])
    with pytest.raises(CheckpointError, match="the same file as"):
        average_checkpoints([POLICY, POLICY])
    data = load_checkpoint(POLICY)
    data["model_config"] = {**data["model_config"], "hidden": 64}
    data.pop("format"), data.pop("version")
    save_checkpoint(tmp_path / "narrow.pt", data)
    with pytest.raises(CheckpointError, match="another model config.*hidden="):
        average_checkpoints([POLICY, tmp_path / "narrow.pt"])
    data = load_checkpoint(POLICY)  # saved before clearance existed: it reads as "off"
    assert "clearance" not in data["model_config"]
    data["model_config"] = {**data["model_config"], "clearance": False, "clearance_gain": 1.0}
    data.pop("format"), data.pop("version")
    save_checkpoint(tmp_path / "newer.pt", data)
    newer = _hrmr("--out", tmp_path / "x.pt", POLICY, tmp_path / "newer.pt")
    assert newer.returncode == 0, newer.stderr
    (tmp_path / "x.pt").unlink()
    data = load_checkpoint(POLICY)
    data["model_config"] = {**data["model_config"], "no_such_field": 1}
    data.pop("format"), data.pop("version")
    save_checkpoint(tmp_path / "bad.pt", data)
    with pytest.raises(CheckpointError, match="bad.pt: bad model config"):
        average_checkpoints([POLICY, tmp_path / "bad.pt"])
    data = load_checkpoint(POLICY)
    name = next(iter(data["model"]))
    data["model"][name] = data["model"][name].clone().fill_(float("nan"))
    data.pop("format"), data.pop("version")
    save_checkpoint(tmp_path / "nan.pt", data)
    with pytest.raises(CheckpointError, match=f"nan.pt: weight {name} is not finite"):
        average_checkpoints([POLICY, tmp_path / "nan.pt"])
    other = _hrmr("--out", tmp_path / "x.pt", POLICY, "policies/checkpoints/hrmr-navi-scal-v9.pt")
    assert other.returncode == 2 and "another model config" in other.stderr
    assert "Traceback" not in other.stderr
    onto_input = _hrmr("--out", tmp_path / "nan.pt", POLICY, tmp_path / "nan.pt")
    assert onto_input.returncode == 2 and "is one of the inputs" in onto_input.stderr
    assert not (tmp_path / "x.pt").exists()


@pytest.mark.slow
def test_fine_tunes_record_their_start_and_those_of_two_starts_are_not_averaged(tmp_path):
    base = [sys.executable, "-m", "hrmr_nodes.cli", "train", "--no-progress", "--threads", "1",
            "--robots", "2", "--obstacles", "1", "--num-envs", "2", "--steps-per-update", "12",
            "--total-steps", "24"]

    def train(out: str, *extra: str) -> Path:
        done = subprocess.run([*base, "--out", str(tmp_path / out), *extra], cwd=REPO,
                              capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stdout + done.stderr
        return tmp_path / out

    start = train("start.pt")
    first = train("first.pt", "--init-from", str(start), "--seed", "1")
    second = train("second.pt", "--init-from", str(start), "--seed", "2")
    later = train("later.pt", "--init-from", str(first), "--seed", "3")
    assert load_checkpoint(start)["run_config"]["init_from_sha256"] == ""
    assert load_checkpoint(first)["run_config"]["init_from_sha256"] == file_sha256(start)
    resumed = subprocess.run([*base[:4], "--resume", str(second), "--total-steps", "48"],
                             cwd=REPO, capture_output=True, text=True, timeout=300)
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert load_checkpoint(second)["run_config"]["init_from_sha256"] == file_sha256(start)
    done = _hrmr("--out", tmp_path / "soup.pt", first, second)
    assert done.returncode == 0 and "unchecked" not in done.stdout, done.stderr
    refused = _hrmr("--out", tmp_path / "mixed.pt", first, later)
    assert refused.returncode == 2 and "later.pt: started from another policy" in refused.stderr
    old = load_checkpoint(later)  # as saved before runs recorded their start
    old["run_config"] = {k: v for k, v in old["run_config"].items() if k != "init_from_sha256"}
    old.pop("format"), old.pop("version")
    save_checkpoint(tmp_path / "old.pt", old)
    unchecked = _hrmr("--out", tmp_path / "unchecked.pt", first, tmp_path / "old.pt")
    assert unchecked.returncode == 0, unchecked.stderr
    assert "start not recorded" in unchecked.stdout and "unchecked" in unchecked.stdout

"""`hrmr experiments`: sections of docs/results.md, tables beside the paper, the CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch

from hrmr_nodes.experiments import report, runner, specs
from policies.checkpoint import file_sha256


def _metrics(success: float, extra: float | None = 1.0) -> dict:
    return {"success_rate": success, "collision_rate": 1 - success, "timeout_rate": 0.0,
            "extra_time_mean": extra, "extra_time_std": None if extra is None else 0.5}


def test_replace_section_keeps_the_text_around_it(tmp_path):
    md = tmp_path / "results.md"
    md.write_text("# Results\n\nintro\n")
    report.replace_section("table2", "first", md)
    report.replace_section("fig4", "curves", md)
    md.write_text(md.read_text() + "\nhand-written discussion\n")
    report.replace_section("table2", "second", md)
    text = md.read_text()
    assert "first" not in text and text.count("second") == 1
    assert text.index("intro") < text.index("second") < text.index("curves")
    assert text.rstrip().endswith("hand-written discussion")
    assert not list(tmp_path.glob("*.tmp"))


def test_table_markdown_puts_the_paper_beside_ours_and_says_what_is_missing():
    table = specs.TABLES["table2"]
    results = {"hrmr": [_metrics(s) for s in (1.0, 0.9, 0.95, 0.8, 0.7)],
               "orca": [_metrics(s) for s in (0.9, 0.95, 0.9, 0.8, 0.8)]}
    results["hrmr"][4]["extra_time_mean"] = None  # no successful episode: no extra time
    md = report.table_markdown(table, results, {"lstm": "ga3c-cadrl-r3.pt is not there"}, {})
    hrmr_row = next(line for line in md.splitlines() if line.startswith("| HRMR-Navi |"))
    assert "1.000 (1)" in hrmr_row and "0.800 (0.97)" in hrmr_row
    assert "not shipped: ga3c-cadrl-r3.pt is not there" in md
    assert "ahead at 1, 3; behind at 2, 5." in md
    assert "short at 2 (0.900 < 1), 3 (0.950 < 1), 4 (0.800 < 0.97), 5 (0.700 < 0.93)" in md
    assert "| - (5.46 ± 2.13) |" in md


def test_every_table_column_builds_a_valid_scenario():
    from sim_node.config import ScenarioConfig

    for table in specs.TABLES.values():
        for column in table.columns:
            config = ScenarioConfig.from_dict(column.scenario)
            if config.num_robots > 5:
                assert config.robot_radius == pytest.approx(0.05)
        for key in table.methods:
            assert key in specs.METHODS
        for key, values in table.paper_success.items():
            assert len(values) == len(table.columns), (table.name, key)


def test_cache_key_changes_with_the_checkpoint(tmp_path, monkeypatch):
    ckpt = tmp_path / "a.pt"
    ckpt.write_bytes(b"one")
    method = specs.Method("x", "X", "a.pt", "-")
    monkeypatch.setattr(specs, "CHECKPOINTS", tmp_path)
    first = runner._cache_path(method, {"num_robots": 2}, 10, 123)
    ckpt.write_bytes(b"two")
    assert runner._cache_path(method, {"num_robots": 2}, 10, 123) != first
    assert runner._cache_path(method, {"num_robots": 3}, 10, 123) != runner._cache_path(
        method, {"num_robots": 2}, 10, 123)
    ckpt.unlink()
    with pytest.raises(runner.MissingCheckpointError):
        runner._cache_path(method, {"num_robots": 2}, 10, 123)


def test_cache_key_sees_a_changed_builtin_default(monkeypatch):
    """The key holds the resolved scenario, not just a column's overrides."""
    from sim_node import config

    method = specs.METHODS["orca"]
    before = runner._cache_path(method, {"scenario": "scalability"}, 10, 123)
    changed = dict(config.BUILTIN_SCENARIOS["scalability"], goal_distance=0.07)
    monkeypatch.setitem(config.BUILTIN_SCENARIOS, "scalability", changed)
    assert runner._cache_path(method, {"scenario": "scalability"}, 10, 123) != before


def test_an_option_added_at_its_old_behaviour_keeps_the_recorded_cells():
    """reward.target_switch came after the tables: at `free` (what every run did before) the
    key is what it was; `charged` is a different scenario."""
    method = specs.METHODS["orca"]
    plain = runner._cache_path(method, {"num_robots": 2}, 10, 123)
    free = runner._cache_path(method, {"num_robots": 2, "reward": {"target_switch": "free"}},
                              10, 123)
    charged = runner._cache_path(
        method, {"num_robots": 2, "reward": {"target_switch": "charged"}}, 10, 123)
    assert free == plain and charged != plain
    assert "target_switch" not in runner.resolved_scenario({"num_robots": 2})["reward"]


def test_every_scalability_policy_is_compared_with_the_papers_table6_row():
    """The paper's one HRMR-Navi row of Table VI stands beside each of our scalability
    policies (`paper.py` lists them): scal-v5 to v7 were shipped without being added, and
    their rows had no paper value and no "vs the paper" line."""
    table = specs.TABLES["table6"]
    ours = [key for key in table.methods if key.startswith("hrmr-scal")]
    assert ours
    for key in ours:
        assert table.paper_success.get(key) == table.paper_success["hrmr-r5"], key
        assert table.paper_extra.get(key) == table.paper_extra["hrmr-r5"], key


def test_a_method_behind_the_safety_filter_has_its_own_cells(tmp_path, monkeypatch):
    """The filter's settings are in the cell's key and its metrics: a method run behind the
    filter never reads the plain method's cells, and committed cells seed the cache only
    under the settings they were computed with."""
    monkeypatch.setattr(runner, "CACHE_DIR", tmp_path / "cache")
    plain = specs.Method("p", "P", "orca", "-")
    shielded = specs.Method("p", "P", "orca", "-", safety_filter=8, filter_robots="all")
    scenario = {"scenario": "scalability", "num_robots": 12}
    assert runner._cache_path(plain, scenario, 2, 777) != runner._cache_path(
        shielded, scenario, 2, 777)
    monkeypatch.setitem(runner.METHODS, "p", shielded)
    metrics = runner.evaluate_cell("p", scenario, 2, 777, fresh=True)
    assert metrics["safety_filter"] == 8 and metrics["filter_robots"] == "all"
    column = {"header": "12", "scenario": scenario, "resolved": runner.resolved_scenario(scenario)}
    raw = {"episodes": 2, "seed": 777, "columns": [column], "missing": {}, "checkpoints": {},
           "results": {"p": [dict(metrics, filter_robots="parked")]}}
    runner._cache_path(shielded, scenario, 2, 777).unlink()
    assert runner.seed_cache_from_committed(raw) == 0  # computed with other settings
    raw["results"]["p"] = [metrics]
    assert runner.seed_cache_from_committed(raw) == 1


def test_every_committed_table_still_holds_for_todays_scenarios():
    """A scenario option added without its old value in `ADDED_AT_OLD_BEHAVIOUR` changes every
    cell's key: every recorded cell is then recomputed, and the committed tables no longer
    seed the cache (reward.discomfort_horizon did that for a session)."""
    tables = sorted((specs.REPO / "docs" / "results").glob("table*.json"))
    assert tables
    for path in tables:
        for column in json.loads(path.read_text())["columns"]:
            assert column["resolved"] == runner.resolved_scenario(column["scenario"]), (
                path.name, column["header"])


def test_committed_results_seed_the_cache_only_where_they_still_hold(tmp_path, monkeypatch):
    monkeypatch.setattr(runner, "CACHE_DIR", tmp_path / "cache")
    monkeypatch.setattr(specs, "CHECKPOINTS", tmp_path)
    (tmp_path / "a.pt").write_bytes(b"one")
    (tmp_path / "b.pt").write_bytes(b"two")
    monkeypatch.setitem(runner.METHODS, "a", specs.Method("a", "A", "a.pt", "-"))
    monkeypatch.setitem(runner.METHODS, "b", specs.Method("b", "B", "b.pt", "-"))
    columns = [{"header": "2", "scenario": {"num_robots": 2},
                "resolved": runner.resolved_scenario({"num_robots": 2})},
               {"header": "3", "scenario": {"num_robots": 3},
                "resolved": dict(runner.resolved_scenario({"num_robots": 3}), dt=0.5)},
               {"header": "4", "scenario": {"num_robots": 4}}]  # written before `resolved`
    cell = {"success_rate": 0.5, "episodes": 10, "seed": 123}
    raw = {"episodes": 10, "seed": 123, "columns": columns, "missing": {},
           "checkpoints": {"a.pt": file_sha256(tmp_path / "a.pt"), "b.pt": "retrained"},
           "results": {"a": [cell, cell, cell], "b": [cell, cell, cell]}}
    # a's first column holds; its second was written under another default, its third
    # cannot tell; b was retrained
    assert runner.seed_cache_from_committed(raw) == 1
    hit = runner._cache_path(runner.METHODS["a"], {"num_robots": 2}, 10, 123)
    assert json.loads(hit.read_text()) == cell
    assert not runner._cache_path(runner.METHODS["a"], {"num_robots": 3}, 10, 123).is_file()
    assert not runner._cache_path(runner.METHODS["a"], {"num_robots": 4}, 10, 123).is_file()
    assert not runner._cache_path(runner.METHODS["b"], {"num_robots": 2}, 10, 123).is_file()


def _hrmr(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hrmr_nodes.cli", "experiments", *args],
                          capture_output=True, text=True, timeout=300)


@pytest.mark.slow(minutes=1)
def test_cli_quick_look_leaves_docs_alone():
    before = report.RESULTS_MD.read_text()
    out = _hrmr("table4", "--episodes", "2")
    assert out.returncode == 0, out.stderr
    assert "| HRMR-Navi (5-robot) |" in out.stdout
    assert report.RESULTS_MD.read_text() == before
    raw = json.loads((specs.REPO / "runs/experiments/table4_2ep.json").read_text())
    assert len(raw["results"]["hrmr-r5"]) == 7
    assert all(m["episodes"] == 2 for m in raw["results"]["hrmr-r5"])


@pytest.mark.slow
def test_cli_some_methods_of_a_table_leave_docs_alone():
    before = report.RESULTS_MD.read_text()
    out = _hrmr("table6", "--methods", "orca,hrmr-scal-v4", "--episodes", "2")
    assert out.returncode == 0, out.stderr
    assert "| HRMR-Navi scal-v4" in out.stdout and "| ORCA (oracle" in out.stdout
    assert "| ORCA (nearest" not in out.stdout
    assert "`hrmr experiments table6 --episodes 2 --methods orca,hrmr-scal-v4`" in out.stdout
    assert report.RESULTS_MD.read_text() == before
    raw = json.loads((specs.REPO / "runs/experiments/table6_2ep_orca+hrmr-scal-v4.json")
                     .read_text())
    assert sorted(raw["results"]) == ["hrmr-scal-v4", "orca"]
    assert raw["command"] == "hrmr experiments table6 --episodes 2 --methods orca,hrmr-scal-v4"


def test_cli_errors_are_one_line():
    out = _hrmr("table9")
    assert out.returncode == 2
    assert "unknown experiment" in out.stderr and "Traceback" not in out.stderr
    out = _hrmr("table2", "--episodes", "0")
    assert out.returncode == 2 and "--episodes must be >= 1" in out.stderr
    for args, message in [(("table6", "--methods", "nope"), "unknown method(s) ['nope']"),
                          (("table3", "--methods", "orca"), "['orca'] not in table3"),
                          (("fig4", "--methods", "orca"), "tables only")]:
        out = _hrmr(*args)
        assert out.returncode == 2 and message in out.stderr, out.stderr
        assert len(out.stderr.strip().splitlines()) == 1


def test_each_hrmr_row_is_compared_with_orca_and_the_paper():
    table = specs.TABLES["table6"]
    results = {"hrmr-scal": [_metrics(s) for s in (0.98, 0.9, 0.8, 0.7)],
               "hrmr-r5": [_metrics(s) for s in (0.4, 0.2, 0.1, 0.0)],
               "orca": [_metrics(s) for s in (0.9, 0.85, 0.83, 0.86)],
               "orca-nearest": [_metrics(s) for s in (0.99, 0.1, 0.1, 0.1)]}
    lines = report.compare_lines(table, results)
    assert len(lines) == 6
    scal, r5 = specs.METHODS["hrmr-scal"].label, specs.METHODS["hrmr-r5"].label
    orca = specs.METHODS["orca"].label
    assert f"- {scal} vs our {orca} (success): ahead at 12, 15; behind at 18, 20." in lines
    assert (f"- {scal} vs our {specs.METHODS['orca-nearest'].label} (success): ahead at 15, "
            "18, 20; behind at 12.") in lines
    assert any(line.startswith(f"- {scal} vs the paper's") and "matched or beaten at 12;" in line
               for line in lines)
    assert (f"- {r5} vs our {orca} (success): ahead at no column; behind at 12, 15, 18, "
            "20.") in lines


def test_cells_spread_over_processes_give_the_in_process_metrics(monkeypatch):
    """`hrmr experiments --workers`: which process evaluates a cell changes nothing but its
    wall time, and a missing checkpoint is reported without starting a process for it."""
    monkeypatch.setitem(runner.METHODS, "gone", specs.Method("gone", "Gone", "gone.pt", "-"))
    small = {"scenario": "square_crossing", "max_steps": 40}
    cells = [("orca", dict(small, num_robots=2, num_obstacles=1)),
             ("hrmr", dict(small, num_robots=2, num_obstacles=1)),
             ("gone", dict(small, num_robots=2, num_obstacles=1)),
             ("hrmr", dict(small, num_robots=3, num_obstacles=2))]

    def metrics(workers: int) -> dict:
        out = {}
        for index, cell in runner.evaluate_cells(cells, 2, 777, fresh=True, workers=workers):
            out[index] = str(cell) if isinstance(cell, runner.MissingCheckpointError) else {
                k: v for k, v in cell.items() if k != "wall_s"}
        return out

    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # as the workers run: a thread count changes the last bits
    try:
        alone, spread = metrics(1), metrics(2)
    finally:
        torch.set_num_threads(threads)
    assert sorted(spread) == [0, 1, 2, 3]
    assert spread == alone
    assert "gone.pt is not there" in spread[2]
    assert spread[1] != spread[3]  # the cells are not one result copied

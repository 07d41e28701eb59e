"""`hrmr experiments`: regenerate the paper's tables and figures into docs/."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

from hrmr_nodes.commands import CommandError, threads_flag
from hrmr_nodes.machine import usable_cores

_HELP = """experiments (each names its checkpoints, seeds and command in its section):
  table2  Table II + Figs. 5-6: success/extra time, 1..5 robots, every method (500 episodes)
  table5  Table V: the hybrid scenario (+2 static obstacles)
  table3  Table III + Fig. 7a: 3-robot policies on 2..7 robots (radii halved above 5)
  table4  Table IV + Fig. 7b: 5-robot policies on 1..8 robots
  table6  Table VI: scalability, 12/15/18/20 robots, 10 obstacles (100 episodes)
  fig4    Fig. 4: training curves of every learned method over the common budget
  fig8    Fig. 8: trajectories for 3/4/5 robots, from a recorded ROS 2 run (MCAP)
  fig9    Fig. 9: trajectories with L = 0 and L = 2 GCN layers
  all     every one of them, in this order"""


def register(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        "experiments",
        help="regenerate a paper table or figure into docs/results.md and docs/figures/",
        description="Evaluates the shipped checkpoints (policies/checkpoints/) on the seeded "
        "evaluation episodes and rewrites that experiment's section of docs/results.md, its "
        "figures under docs/figures/ and its raw numbers under docs/results/. Evaluations are "
        "cached under runs/experiments/cache by checkpoint hash, scenario, episodes and seed.",
        epilog=_HELP,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    parser.add_argument("names", nargs="*", metavar="NAME", help="experiments to run (see below)")
    parser.add_argument("--list", action="store_true", help="list methods and checkpoints")
    parser.add_argument(
        "--episodes", type=int, default=None,
        help="episodes per cell instead of the table's own (a quick look: the result is printed "
        "and written under runs/experiments/, docs/ stays as it is)",
    )
    parser.add_argument(
        "--methods", default=None, metavar="KEY[,KEY...]",
        help="only these methods of a table (keys from --list; e.g. more episodes for the rows "
        "that matter): the result is printed and written under runs/experiments/, docs/ stays "
        "as it is",
    )
    parser.add_argument("--fresh", action="store_true", help="ignore cached evaluations")
    parser.add_argument("--threads", type=int, default=1,
                        help="torch threads per process (0: every core)")
    parser.add_argument(
        "--workers", type=int, default=None,
        help="processes that evaluate a table's cells side by side (default: one per core "
        f"this process may use, here {usable_cores()}); the results do not depend on it",
    )
    parser.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    from hrmr_nodes.experiments.specs import EXPERIMENTS, METHODS

    if args.list:
        for method in METHODS.values():
            state = "" if method.path is None or method.path.is_file() else "  (not shipped)"
            print(f"{method.key:14s} {method.label:34s} {method.policy}{state}")
        return 0
    names = list(EXPERIMENTS) if args.names == ["all"] else args.names
    if not names:
        raise CommandError("name an experiment (or `all`); `hrmr experiments --help` lists them")
    unknown = [n for n in names if n not in EXPERIMENTS]
    if unknown:
        raise CommandError(f"unknown experiment(s) {unknown}; choose from {EXPERIMENTS} or all")
    if args.episodes is not None and args.episodes < 1:
        raise CommandError("--episodes must be >= 1")
    args.methods = _methods(args.methods, names, METHODS)
    if args.workers is None:
        args.workers = usable_cores()
    if args.workers < 1:
        raise CommandError("--workers must be >= 1")
    args.threads = threads_flag(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    for name in names:
        start = time.perf_counter()
        if name.startswith("table"):
            _table(name, args)
        elif name == "fig4":
            _fig4(to_docs=args.episodes is None)
        else:
            _trajectories(name, to_docs=args.episodes is None)
        print(f"{name}: done in {time.perf_counter() - start:.0f} s", flush=True)
    return 0


def _methods(text: str | None, names: list[str], known: dict) -> list[str] | None:
    """--methods narrows tables only: a figure's methods are fixed by what it draws."""
    if text is None:
        return None
    keys = [k.strip() for k in text.split(",") if k.strip()]
    if not keys:
        raise CommandError("--methods: name at least one method key (`hrmr experiments --list`)")
    unknown = [k for k in keys if k not in known]
    if unknown:
        raise CommandError(f"--methods: unknown method(s) {unknown}; `hrmr experiments --list` "
                           "lists the keys")
    if any(not n.startswith("table") for n in names):
        raise CommandError("--methods applies to tables only, not to figures")
    return keys


def _table(name: str, args: argparse.Namespace) -> None:
    from tqdm import tqdm

    from hrmr_nodes.commands.bench import write_json_atomic
    from hrmr_nodes.experiments import report
    from hrmr_nodes.experiments.runner import (
        MissingCheckpointError,
        evaluate_cells,
        resolved_scenario,
        seed_cache_from_committed,
    )
    from hrmr_nodes.experiments.specs import EVAL_SEED, METHODS, REPO, TABLES
    from policies.checkpoint import file_sha256

    table = TABLES[name]
    if args.methods is not None:
        absent = [k for k in args.methods if k not in table.methods]
        if absent:
            raise CommandError(f"--methods: {absent} not in {name}, whose methods are "
                               f"{table.methods}")
        table = dataclasses.replace(table, methods=args.methods)
    episodes = args.episodes or table.episodes
    to_docs = episodes == table.episodes and args.methods is None
    committed = report.RAW / f"{name}.json"
    if not args.fresh and committed.is_file():
        seeded = seed_cache_from_committed(json.loads(committed.read_text()))
        if seeded:
            print(f"{name}: {seeded} cells still as committed in {committed.name}, not re-run")
    results, missing, checkpoints = {}, {}, {}
    cells = [(k, i) for k in table.methods for i in range(len(table.columns))]
    done: dict[tuple[str, int], dict] = {}
    bar = tqdm(total=len(cells), desc=name, unit="cell")
    for index, metrics in evaluate_cells(
            [(k, table.columns[i].scenario) for k, i in cells], episodes, EVAL_SEED,
            fresh=args.fresh, workers=args.workers, threads=args.threads):
        key, i = cells[index]
        bar.update()
        bar.set_postfix_str(f"{key} {table.columns[i].header}")
        if isinstance(metrics, MissingCheckpointError):
            if key not in missing:
                bar.write(f"{name}: skipping {METHODS[key].label}: {metrics}")
            missing[key] = str(metrics)
        else:
            done[key, i] = metrics
    bar.close()
    for key, i in cells:  # the table's order, whatever order the cells finished in
        if key in missing:
            continue
        results.setdefault(key, []).append(done[key, i])
        method = METHODS[key]
        if method.path is not None and method.policy not in checkpoints:
            checkpoints[method.policy] = file_sha256(method.path)
    command, out = f"hrmr experiments {name}", None
    if not to_docs:
        command += f" --episodes {episodes}"
        suffix = ""
        if args.methods is not None:
            command += f" --methods {','.join(args.methods)}"
            suffix = "_" + "+".join(args.methods)
        out = REPO / "runs" / "experiments" / f"{name}_{episodes}ep{suffix}.json"
    markdown = report.table_markdown(
        dataclasses.replace(table, episodes=episodes), results, missing, checkpoints,
        command=command, raw_path=None if out is None else str(out.relative_to(REPO)))
    print(markdown)
    raw = {"table": name, "title": table.title, "seed": EVAL_SEED, "episodes": episodes,
           "columns": [dict(c.__dict__, resolved=resolved_scenario(c.scenario))
                       for c in table.columns],
           "checkpoints": checkpoints,
           "missing": missing, "results": results,
           "command": command}
    if out is not None:
        write_json_atomic(out, raw)
        why = ("a part of its methods" if args.methods is not None else
               f"--episodes {episodes} differs from the table's {table.episodes}")
        print(f"{why}: wrote {out}, docs/ unchanged")
        return
    write_json_atomic(report.RAW / f"{name}.json", raw)
    report.replace_section(name, markdown)
    if table.figure:
        png = report.FIGURES / f"{table.figure}.png"
        print(f"wrote {report.plot_against_n(table, results, png, table.figure == 'fig5_6')}")
    print(f"wrote docs/results/{name}.json and the {name} section of {report.RESULTS_MD}")


def _quick_look_figures() -> Path:
    """Where figures go when `--episodes` asks for a quick look: docs/ stays as it is."""
    from hrmr_nodes.experiments.specs import REPO

    folder = REPO / "runs" / "experiments" / "figures"
    folder.mkdir(parents=True, exist_ok=True)
    return folder


def _fig4(to_docs: bool = True) -> None:
    from hrmr_nodes.experiments import report
    from hrmr_nodes.experiments.specs import CHECKPOINTS, CURVE_BUDGET, CURVES, METHODS
    from policies.curves import plot_curves

    paths, labels, absent = [], [], []
    for key, csv in CURVES.items():
        path = CHECKPOINTS / csv
        if path.is_file():
            paths.append(path)
            labels.append(METHODS[key].label)
        else:
            absent.append(f"{METHODS[key].label} ({path} not shipped)")
    if not paths:
        raise CommandError("fig4: no training log is shipped under policies/checkpoints/")
    figures = report.FIGURES if to_docs else _quick_look_figures()
    out = plot_curves(paths, figures / "fig4.png", labels=labels, max_steps=CURVE_BUDGET)
    if not to_docs:
        print(f"wrote {out} (docs/ unchanged)")
        return
    body = [
        "### Fig. 4: mean episode reward during training", "",
        "![training curves](figures/fig4.png)", "",
        f"Each line is a `hrmr train` log (`policies/checkpoints/*.csv`, one row per update of "
        f"24 x 640 steps, the mean reward of the episodes that ended in it), cut at the "
        f"common budget of {CURVE_BUDGET:,} steps; smoothed (EMA 0.6), raw values faint. "
        "Same seed (0) and curriculum (1/0 -> 2/1 at 80k -> 3/3 at 250k steps) for all.",
        "Regenerate: `hrmr experiments fig4`.",
    ]
    if absent:
        body += ["", "Not shipped, so not drawn: " + "; ".join(absent) + "."]
    report.replace_section("fig4", "\n".join(body))
    print(f"wrote {out}")


def _trajectories(name: str, to_docs: bool = True) -> None:
    from hrmr_nodes.experiments import report
    from hrmr_nodes.experiments.specs import METHODS, REPO, TRAJECTORIES
    from hrmr_nodes.experiments.trajectories import in_process_episode, ros_episode
    from sim_node.plotting import plot_episode

    lines, pictures = [], []
    figures = report.FIGURES if to_docs else _quick_look_figures()
    for key, robots in TRAJECTORIES[name]:
        method = METHODS[key]
        if method.path is not None and not method.path.is_file():
            lines.append(f"- {method.label}, {robots} robots: not drawn ({method.path} missing)")
            continue
        stem = f"{name}_{key}_n{robots}"
        if name == "fig8":
            bag = REPO / "runs" / "experiments" / f"{stem}.mcap"
            episode = ros_episode(key, robots, bag)
            source = (f"recorded ROS 2 run `{bag.relative_to(REPO)}` (simulator + {robots} "
                      "robot nodes)")
        else:
            episode = in_process_episode(key, robots)
            source = "in-process evaluation"
        png = figures / f"{stem}.png"
        plot_episode(episode, png, title=f"{method.label}: {robots} robots, seed 123")
        pictures.append(f"![{method.label}, {robots} robots](figures/{png.name})")
        lines.append(f"- {method.label} (`{method.policy}`), {robots} robots, {robots} obstacles: "
                     f"outcome {episode.get('outcome', '?')}; from the {source}")
        print(f"wrote {png}")
    if not to_docs:
        print(f"{name}: docs/ unchanged (a quick look: --episodes)")
        return
    title = {"fig8": "Fig. 8: HRMR-Navi trajectories with 3, 4 and 5 robots",
             "fig9": "Fig. 9: trajectories with L = 0 and L = 2 GCN layers (3 robots)"}[name]
    body = [f"### {title}", "", " ".join(pictures), "", *lines, "",
            "Episode 0 of the evaluation seed 123 for every picture (not chosen by looking). "
            f"Regenerate: `hrmr experiments {name}`."]
    report.replace_section(name, "\n".join(body))



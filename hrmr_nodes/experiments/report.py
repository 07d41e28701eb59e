"""Markdown tables beside the paper's numbers, the figures, and the sections of docs/results.md.

Each experiment owns one section of docs/results.md between two HTML comments
(`<!-- experiments:NAME:start -->` ... `:end -->`); regenerating replaces only that section,
so the hand-written discussion around it stays.
"""

from __future__ import annotations

import math
from pathlib import Path

from hrmr_nodes.experiments.specs import EVAL_SEED, METHODS, OURS, REPO, Table

RESULTS_MD = REPO / "docs" / "results.md"
FIGURES = REPO / "docs" / "figures"
RAW = REPO / "docs" / "results"


def _num(v, digits: int = 3) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.{digits}f}"


def _paper_num(v) -> str:
    """The paper's value as printed there (1, 0.97)."""
    return f"{v:g}"


def _paper(values, i):
    return None if values is None or values[i] is None else values[i]


def success_cell(metrics: dict | None, paper_value) -> str:
    ours = "n/a" if metrics is None else _num(metrics["success_rate"])
    return ours if paper_value is None else f"{ours} ({_paper_num(paper_value)})"


def extra_cell(metrics: dict | None, paper_value) -> str:
    if metrics is None:
        ours = "n/a"
    elif metrics["extra_time_mean"] is None:
        ours = "-"
    else:
        ours = f"{metrics['extra_time_mean']:.2f} ± {metrics['extra_time_std']:.2f}"
    if paper_value is None:
        return ours
    return f"{ours} ({paper_value[0]:.2f} ± {paper_value[1]:.2f})"


def _collision_cell(metrics: dict) -> str:
    kinds = metrics.get("collision_with")
    if not kinds:
        return _num(metrics["collision_rate"])
    parts = "/".join(_num(kinds[k], 2) for k in ("robot", "parked robot", "obstacle"))
    return f"{_num(metrics['collision_rate'])} ({parts})"


def table_markdown(table: Table, results: dict, missing: dict, checkpoints: dict,
                   command: str | None = None, raw_path: str | None = None) -> str:
    """results: method -> [metrics per column]; missing: method -> reason. command and raw_path
    name how a quick look (other episodes, some methods) was made, when it is not the table's
    own."""
    heads = [c.header for c in table.columns]
    head = "| method | trained | " + " | ".join(heads) + " |\n|" + "---|" * (len(heads) + 2)
    out = [f"### {table.title}", ""]
    blocks = [("Success rate", success_cell, table.paper_success),
              ("Extra time mean ± std [s], successful episodes", extra_cell, table.paper_extra)]
    for title, cell, paper_values in blocks:
        out += [f"{title}; the paper's value in brackets where it gives one:", "", head]
        for key in table.methods:
            method = METHODS[key]
            row = results.get(key)
            cells = [
                cell(None if row is None else row[i], _paper(paper_values.get(key), i))
                for i in range(len(heads))
            ]
            trained = method.trained if key not in missing else f"not shipped: {missing[key]}"
            out.append(f"| {method.label} | {trained} | " + " | ".join(cells) + " |")
        out.append("")
    rates = []
    for key in table.methods:
        row = results.get(key)
        if row is not None:
            coll = ", ".join(_collision_cell(m) for m in row)
            tout = ", ".join(_num(m["timeout_rate"]) for m in row)
            rates.append(f"- {METHODS[key].label}: collision {coll}; timeout {tout}")
    out += ["Collision rate per column, with the shares of episodes whose collisions involved "
            "a moving robot / a robot parked on its target / an obstacle; timeout rate:", "",
            *rates, ""]
    verdict = compare_lines(table, results)
    if verdict:
        out += ["Compared on the same episodes (computed, not written by hand):", "", *verdict, ""]
    ckpts = ", ".join(f"`{name}` ({sha[:12]})" for name, sha in checkpoints.items())
    out += [
        f"Episodes {table.episodes} per cell, `default_rng([{EVAL_SEED}, k])`, "
        f"k = 0..{table.episodes - 1}, deterministic actions. Checkpoints (sha256 prefix): "
        f"{ckpts}.",
        f"Regenerate: `{command or f'hrmr experiments {table.name}'}`; raw numbers in "
        f"`{raw_path or f'docs/results/{table.name}.json'}`.",
        "",
    ]
    return "\n".join(out)


def compare_lines(table: Table, results: dict) -> list[str]:
    """Plain statements: each HRMR-Navi row against ORCA and against the paper's HRMR-Navi row."""
    lines = []
    heads = [c.header for c in table.columns]
    for ours_key in (k for k in OURS if k in results):
        ours = [m["success_rate"] for m in results[ours_key]]
        label = METHODS[ours_key].label
        for orca_key in (k for k in ("orca", "orca-nearest") if k in results):
            orca = [m["success_rate"] for m in results[orca_key]]
            ahead = [h for h, a, b in zip(heads, ours, orca, strict=True) if a > b]
            behind = [h for h, a, b in zip(heads, ours, orca, strict=True) if a < b]
            lines.append(
                f"- {label} vs our {METHODS[orca_key].label} (success): ahead at "
                f"{', '.join(ahead) or 'no column'}; behind at {', '.join(behind) or 'no column'}."
            )
        paper_row = table.paper_success.get(ours_key)
        if paper_row:
            triples = [(h, a, p) for h, a, p in zip(heads, ours, paper_row, strict=True)
                       if p is not None]
            met = [h for h, a, p in triples if a >= p]
            short = [f"{h} ({a:.3f} < {p})" for h, a, p in triples if a < p]
            lines.append(
                f"- {label} vs the paper's HRMR-Navi (success): matched or beaten at "
                f"{', '.join(met) or 'no column'}; short at {', '.join(short) or 'no column'}."
            )
    return lines


def replace_section(name: str, body: str, path: Path = RESULTS_MD) -> None:
    """Put `body` between this experiment's markers in docs/results.md (appended if new)."""
    start, end = f"<!-- experiments:{name}:start -->", f"<!-- experiments:{name}:end -->"
    text = path.read_text() if path.is_file() else "# Results\n"
    block = f"{start}\n{body.rstrip()}\n{end}"
    if start in text and end in text:
        before, rest = text.split(start, 1)
        _, after = rest.split(end, 1)
        text = before + block + after
    else:
        text = text.rstrip() + "\n\n" + block + "\n"
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.stem + ".tmp.png")
    fig.savefig(tmp, dpi=120)
    tmp.replace(path)
    return path


def plot_against_n(table: Table, results: dict, path: Path, extra_time: bool) -> Path:
    """Success (and extra time) against the robot count, ours solid, the paper's dashed."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    panels = 2 if extra_time else 1
    fig, axes = plt.subplots(1, panels, figsize=(6.0 * panels, 4.2), squeeze=False)
    counts = [c.scenario["num_robots"] for c in table.columns]
    # past 10 methods tab10 would give two of them one colour
    colours = plt.get_cmap("tab20" if len(table.methods) > 10 else "tab10")
    handles = []  # one entry per method (its colour); the line style says ours / the paper's
    any_paper = False
    for i, key in enumerate(table.methods):
        row = results.get(key)
        if row is None:
            continue
        colour = colours(i % colours.N)
        label = METHODS[key].label
        axes[0][0].plot(counts, [m["success_rate"] for m in row], "o-", color=colour)
        handles.append(Line2D([], [], color=colour, marker="o", label=label))
        paper_row = table.paper_success.get(key)
        if paper_row and all(v is not None for v in paper_row):
            axes[0][0].plot(counts, paper_row, "x--", color=colour, alpha=0.6)
            any_paper = True
        if extra_time:
            means = [m["extra_time_mean"] if m["extra_time_mean"] is not None else float("nan")
                     for m in row]
            axes[0][1].plot(counts, means, "o-", color=colour)
    axes[0][0].set_ylabel("success rate")
    if any_paper:
        axes[0][0].legend(handles=[
            Line2D([], [], color="0.3", marker="o",
                   label=f"ours ({table.episodes} episodes per point)"),
            Line2D([], [], color="0.3", marker="x", ls="--", alpha=0.6, label="paper")],
            fontsize=7, loc="lower left")
    if extra_time:
        axes[0][1].set_ylabel("extra time [s], SPEC formula")
        axes[0][1].set_yscale("symlog", linthresh=2.0)  # one slow method must not flatten the rest
    for ax in axes[0]:
        ax.set_xticks(counts)
        ax.set_xlabel("robots N")
        ax.grid(alpha=0.3)
    ncol = min(len(handles), 4 if panels == 2 else 2)
    fig.legend(handles=handles, loc="lower center", ncol=max(ncol, 1), fontsize=8, frameon=False)
    rows = -(-len(handles) // max(ncol, 1))
    fig.suptitle(table.title, fontsize=9)
    fig.tight_layout(rect=(0, 0.045 * rows, 1, 1))  # room below the panels for the legend
    out = _save(fig, path)
    plt.close(fig)
    return out

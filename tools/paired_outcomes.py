"""Compare policies on the same evaluation episodes: which episodes each fails, fixes, breaks.

    .venv/bin/python tools/paired_outcomes.py REFERENCE.json OTHER.json [OTHER.json ...]

Each file is an `hrmr eval --json` output, all of the same scenario, robot count, seed and
episodes. Why: two policies evaluated on one seed see the same episodes, so their difference
in success is (episodes the other fixes - episodes it breaks) / episodes, with a standard
error of sqrt(fixes + breaks) / episodes (the normal approximation to McNemar's test). Where
both fail mostly the same hard episodes that is much tighter than two independent rates'
error; where each fails its own episodes it is not. Also printed: how many episodes every
policy fails, and how many at least one does.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

SAME = ("scenario", "robots", "obstacles", "seed", "episodes")
"""what the files must share for their episodes to be the same ones"""


def failed_episodes(path: Path) -> tuple[dict, set[int]]:
    """The eval's settings and the ids of its episodes that were not a success."""
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ValueError(f"{path}: not a readable eval JSON ({err})") from err
    records = data.get("records") if isinstance(data, dict) else None
    if not records:
        raise ValueError(f"{path}: no per-episode records (write it with `hrmr eval --json`)")
    ids = [r["episode_id"] for r in records]
    if len(set(ids)) != len(ids):
        raise ValueError(f"{path}: an episode id appears twice")
    settings = {key: data.get(key) for key in SAME}
    return settings, {r["episode_id"] for r in records if r["outcome"] != "success"}


def compare(paths: list[Path]) -> list[str]:
    loaded = [failed_episodes(p) for p in paths]
    settings, ref_fails = loaded[0]
    for path, (other, _) in zip(paths[1:], loaded[1:], strict=True):
        differ = [k for k in SAME if other[k] != settings[k]]
        if differ:
            shown = ", ".join(f"{k} {other[k]!r} (not {settings[k]!r})" for k in differ)
            raise ValueError(f"{path}: other episodes than {paths[0]}: {shown}")
    n = settings["episodes"]
    everyone = set.intersection(*(fails for _, fails in loaded))
    anyone = set.union(*(fails for _, fails in loaded))
    lines = [f"{settings['scenario']}, {settings['robots']} robots, seed {settings['seed']}, "
             f"{n} episodes; reference {paths[0]}: {len(ref_fails)} failed",
             f"{'policy':<52} {'failed':>6} {'fixes':>6} {'breaks':>6}  paired difference"]
    for path, (_, fails) in zip(paths[1:], loaded[1:], strict=True):
        fixes, breaks = len(ref_fails - fails), len(fails - ref_fails)
        lines.append(f"{str(path):<52} {len(fails):>6} {fixes:>6} {breaks:>6}  "
                     f"{(fixes - breaks) / n:+.3f} +- {math.sqrt(fixes + breaks) / n:.3f}")
    lines.append(f"failed by every policy: {len(everyone)}; by at least one: {len(anyone)}")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("reference", type=Path, help="the eval JSON the others are compared to")
    parser.add_argument("others", type=Path, nargs="+", help="eval JSONs of the same episodes")
    args = parser.parse_args()
    try:
        lines = compare([args.reference, *args.others])
    except ValueError as err:
        sys.exit(f"paired_outcomes: {err}")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""The rule of the locomotion sweep (REPRODUCTION.md, *Beyond the paper: continuous control*),
applied to its run folders.

    python bench/locomotion_sweep_rule.py runs/loco-sweep                 # learning rate x loss
    python bench/locomotion_sweep_rule.py runs/loco-sweep runs/loco-readings --by target

A setting's score on one (env, agent) pair is its mean evaluation return over the evaluations
from 50k to 100k steps; the settings are ranked on each pair and the lowest mean rank wins. Ties
go to the lower learning rate, then to MSE (``--by setting``), or to the ``paper`` reading
(``--by target``, MAN's runs only).
"""

from __future__ import annotations

import argparse
import csv
import json
import statistics
import sys
from pathlib import Path


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="+", type=Path, help="folders of 'man compare' folders (one per env)")
    parser.add_argument("--by", choices=("setting", "target"), default="setting")
    args = parser.parse_args(argv)
    scores: dict[tuple, dict] = {}
    for folder in args.folders:
        for run in sorted(folder.glob("*/*/eval.csv")):
            config = json.loads((run.parent / "config.json").read_text())
            rows = [r for r in csv.DictReader(open(run)) if 50_000 <= int(r["step"]) <= 100_000]
            if len(rows) < 6 or (args.by == "target" and config["agent"] != "man"):
                continue  # unfinished, or not a run of this comparison
            if args.by == "target" and (config["lr"], config["loss"]) != (3e-4, "mse"):
                continue  # the readings compare under the setting chosen first
            pair = (config["env_kwargs"]["env"], config["agent"])
            setting = (config["lr"], config["loss"]) if args.by == "setting" else (config["target"],)
            scores.setdefault(pair, {})[setting] = statistics.mean(float(r["mean_return"]) for r in rows)
    settings = sorted({s for values in scores.values() for s in values})
    ranks: dict[tuple, list[int]] = {s: [] for s in settings}
    label = (lambda s: f"lr {s[0]:g} {s[1]}") if args.by == "setting" else (lambda s: s[0])
    print("pair".ljust(34), *(label(s).rjust(16) for s in settings))
    for pair, values in sorted(scores.items()):
        order = sorted(values, key=lambda s: -values[s])
        for s in values:
            ranks[s].append(order.index(s) + 1)
        print(f"{pair[0]} {pair[1]}".ljust(34),
              *((f"{values[s]:8.1f} (#{order.index(s) + 1})" if s in values else "–").rjust(16) for s in settings))
    print("mean rank".ljust(34), *(f"{statistics.mean(ranks[s]):.2f} of {len(ranks[s])}".rjust(16) for s in settings))
    if args.by == "setting":
        best = min(settings, key=lambda s: (statistics.mean(ranks[s]), s[0], s[1] != "mse"))
    else:
        best = min(settings, key=lambda s: (statistics.mean(ranks[s]), s[0] != "paper"))
    print("chosen:", label(best))
    return 0


if __name__ == "__main__":
    sys.exit(main())

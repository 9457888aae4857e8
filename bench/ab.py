"""One command in two checkouts, run in turn: a figure of each, and their ratio pair by pair.

    python bench/ab.py ../before . -- python bench/locomotion.py --steps 1000
    python bench/ab.py ../before . --figure '\\((\\d+) steps/s\\)' -- python bench/locomotion.py
    python bench/ab.py ../before . --rounds 3 -- python cli.py train maze --dims 6 --quiet --out {out}

A speed on a shared machine moves by tens of percent within an hour, so a before/after figure
means something only as a ratio of runs made side by side: this runs the command in checkout A,
then in B, then B, then A, and so on (the order flips each round, so that neither is always
first), and prints each round's ratio B/A, their median and their range. The command runs in the
checkout's folder with the checkout first on PYTHONPATH; ``{out}`` in it becomes a fresh
folder each run. The figure is the command's wall time in seconds (B/A under 1: B is faster), or
with ``--figure REGEX`` the first group of the regex's first match in what it prints (a rate:
B/A over 1 is faster).
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run(checkout: Path, command: list[str], figure: str | None) -> float:
    with tempfile.TemporaryDirectory(prefix="ab-") as out:
        env = {**os.environ, "PYTHONPATH": str(checkout)}
        start = time.perf_counter()
        done = subprocess.run([part.replace("{out}", str(Path(out) / "run")) for part in command], cwd=checkout,
                              env=env, capture_output=True, text=True)
        seconds = time.perf_counter() - start
    if done.returncode != 0:
        raise SystemExit(f"{checkout}: exit {done.returncode}: {done.stderr.strip()[-500:]}")
    if figure is None:
        return seconds
    found = re.search(figure, done.stdout)
    if found is None:
        raise SystemExit(f"{checkout}: --figure {figure!r} is not in what it printed:\n{done.stdout[-1000:]}")
    return float(found.group(1).replace(",", ""))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("a", type=Path, help="the first checkout (before)")
    parser.add_argument("b", type=Path, help="the second checkout (after)")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--figure", help="a regex whose first group is the figure (default: the wall seconds)")
    argv = sys.argv[1:] if argv is None else argv
    if "--" not in argv:
        parser.error("no command: give it after --")
    at = argv.index("--")
    args, command = parser.parse_args(argv[:at]), argv[at + 1:]
    a, b = args.a.resolve(), args.b.resolve()
    ratios = []
    for round_ in range(args.rounds):
        order = (a, b) if round_ % 2 == 0 else (b, a)
        figures = {checkout: run(checkout, command, args.figure) for checkout in order}
        ratios.append(figures[b] / figures[a])
        print(f"round {round_ + 1}: A {figures[a]:.2f}, B {figures[b]:.2f}, B/A {ratios[-1]:.3f}", flush=True)
    print(f"B/A: median {statistics.median(ratios):.3f}, {min(ratios):.3f} to {max(ratios):.3f} over {len(ratios)} "
          "rounds "
          f"({'wall seconds' if args.figure is None else 'the figure ' + repr(args.figure)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())

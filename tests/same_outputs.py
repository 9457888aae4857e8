"""Every command of ``man`` on short runs, and a digest of each file it writes: run it on two
checkouts (before and after a refactor) and compare the digests.

    python tests/same_outputs.py OUT                     # this checkout's man, runs into OUT
    python tests/same_outputs.py OUT --root OTHER_CHECKOUT
    diff <(python tests/same_outputs.py /tmp/a --root /tmp/old) <(python tests/same_outputs.py /tmp/b)

(OUT folders whose names have the same length: the tables of what a command prints are as
wide as the paths in them.)

Covers train (maze, stacking with masks, Atari, a discretised locomotion env), a resumed run,
eval, compare (local, and on Ray with --ray), plot, report and tabular, and the --help of every
command (written to OUT/help/, to diff as text). Each file is printed with the SHA-256 of its
content; the measured times (wall_s,
steps_per_s, the wall-time columns of summary.csv and the table's wall seconds) are left out of
the digest, and so are the run folder's absolute paths. The weights files are digested by their
tensors. This file is not collected by pytest.
"""

from __future__ import annotations

import argparse
import csv
import hashlib
import io
import json
import os
import re
import subprocess
import sys
from pathlib import Path

TIMES = {"wall_s", "wall_s_resumed", "steps_per_s"}
# what differs from one process to the next whatever the code: the modification time that a
# report records of the weights it scored, and the state of torch's global generator in a
# checkpoint, which torch seeds afresh in each process and nothing of a run draws from (the
# weights are seeded apart, exploration and replay by numpy)
UNSTABLE = {"weights_mtime_ns", "torch_rng"}
# the measured times in what a command prints: seconds, steps/s (in a line, or a table's cell
# after its name) and core-minutes
TIMES_SHOWN = r"\d+(\.\d+)? s\b|\d[\d,]* steps/s|(steps/s\W*)\d[\d,.]*|\d+(\.\d+)? core-minutes"
SHORT = ["--steps", "400", "--learning-starts", "100", "--eval-every", "200", "--eval-episodes", "3", "--hidden", "16",
         "--quiet"]


def commands(out: Path, ray: bool) -> list[list[str]]:
    runs = [
        ["train", "maze", "--dims", "3", *SHORT, "--out", str(out / "maze")],
        ["train", "maze", "--dims", "3", *SHORT, "--steps", "250", "--out", str(out / "resumed")],
        ["train", "--resume", str(out / "resumed"), "--steps", "400"],
        ["train", "maze", "--agent", "dqn", "--reward", "sparse", "--max-moving", "1", *SHORT, "--out",
         str(out / "dqn")],
        ["train", "stack", "--agent", "ddqn", *SHORT, "--out", str(out / "stack")],
        ["train", "atari", "--game", "Boxing", "--steps", "300", "--learning-starts", "100", "--eval-every", "300",
         "--eval-episodes", "1", "--hidden", "16", "--quiet", "--shared-torso", "--buffer-size", "1000",
         "--out", str(out / "atari")],
        ["train", "HopperBulletEnv-v0", "--bins", "3", *SHORT, "--eval-steps", "0", "--out", str(out / "hopper")],
        ["eval", str(out / "maze")],
        ["eval", str(out / "stack"), "--policy", "best", "--episodes", "2"],
        ["report", str(out / "atari"), "--episodes", "1", "--csv", str(out / "report.csv")],
        ["compare", "maze", "--dims", "2,3", "--agents", "man,branch", "--seeds", "2", *SHORT[:-1], "--jobs", "2",
         "--quiet", "--out", str(out / "compare")],
        ["plot", str(out / "compare"), "--out", str(out / "plot")],
        ["tabular", "coupled", "--quick", "--out", str(out / "tabular")],
    ]
    if ray:
        runs.append(["compare", "maze", "--dims", "2", "--agents", "man", "--seeds", "2", *SHORT[:-1], "--jobs", "2",
                     "--quiet", "--ray", "local", "--out", str(out / "ray")])
    return runs


def without(value, keys: set[str]):
    """A JSON value with the entries of ``keys`` left out, at any depth."""
    if isinstance(value, dict):
        return {k: without(v, keys) for k, v in value.items() if k not in keys}
    if isinstance(value, list):
        return [without(v, keys) for v in value]
    return value


def digest_file(path: Path, out: Path) -> str:
    if path.suffix in (".pt",):
        import torch

        state = torch.load(path, map_location="cpu", weights_only=True)
        h = hashlib.sha256()

        def walk(x, key=""):
            if isinstance(x, dict):
                for k in sorted(x, key=str):
                    if k not in TIMES | UNSTABLE:
                        walk(x[k], f"{key}/{k}")
            elif isinstance(x, (list, tuple)):
                for i, v in enumerate(x):
                    walk(v, f"{key}/{i}")
            elif torch.is_tensor(x):
                h.update(key.encode() + x.numpy().tobytes())
            else:
                h.update(f"{key}={x!r}".encode())

        walk(state)
        return h.hexdigest()[:16]
    text = path.read_bytes()
    if path.suffix == ".json":
        value = json.loads(text)
        value = without(value, TIMES | UNSTABLE)
        for key in ("machine", "versions", "resumed_on"):  # where and with what it ran, not what
            value.pop(key, None)
        text = json.dumps(value, sort_keys=True).encode()
    elif path.name in ("summary.csv",
                       "report.csv") or path.suffix == ".csv" and path.parent.name in ("compare", "plot", "ray"):
        rows = list(csv.reader(io.StringIO(text.decode())))
        header = rows[0] if rows else []
        keep = [i for i, name in enumerate(header) if not name.startswith("wall_s")]
        text = "\n".join(",".join(row[i] for i in keep if i < len(row)) for row in rows).encode()
    elif path.suffix in (".log",):
        return "(log)"
    elif path.suffix == ".png":
        return "(figure)"
    text = text.replace(str(out).encode(), b"OUT")
    return hashlib.sha256(text).hexdigest()[:16]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("out", type=Path)
    parser.add_argument("--root", type=Path, default=Path(__file__).resolve().parent.parent, help="the checkout to run")
    parser.add_argument("--ray", action="store_true", help="also a comparison on a local Ray")
    args = parser.parse_args(argv)
    out = args.out.resolve()
    out.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, "PYTHONPATH": str(args.root.resolve()), "COLUMNS": "100"}
    cli = [sys.executable, str(args.root.resolve() / "cli.py")]
    (out / "stdout").mkdir(exist_ok=True)
    for i, command in enumerate(commands(out, args.ray)):
        done = subprocess.run([*cli, *command], env=env, capture_output=True, text=True, cwd=out)
        shown = re.sub(TIMES_SHOWN, "T", done.stdout.replace(str(out), "OUT"))
        shown = re.sub(r" +(\d+|T) │$", " T │", shown, flags=re.M)  # the comparison table's last column: wall s per run
        shown = re.sub(r" {2,}", " ", re.sub(r"[─━]+", "─", shown))  # a masked time leaves its table's widths
        lines = shown.splitlines()
        done_lines = sorted(line for line in lines if line.startswith(("✓", "✗")))  # in the order the runs ended
        shown = "\n".join([line for line in lines if not line.startswith(("✓", "✗"))] + done_lines)
        (out / "stdout" / f"{i:02d}-{command[0]}.txt").write_text(shown)  # to diff as text
        print(f"$ man {' '.join(c.replace(str(out), 'OUT') for c in command)}  -> exit {done.returncode}")
        print(f"  stdout {hashlib.sha256(shown.encode()).hexdigest()[:16]}")
        if done.returncode != 0:
            print("  " + done.stderr.strip().replace("\n", "\n  "))
    (out / "help").mkdir(exist_ok=True)
    for command in ([], ["train"], ["eval"], ["compare"], ["plot"], ["report"], ["tabular"]):
        done = subprocess.run([*cli, *command, "--help"], env=env, capture_output=True, text=True)
        (out / "help" / f"{command[0] if command else 'man'}.txt").write_text(done.stdout)  # to diff as text
    for path in sorted(p for p in out.rglob("*") if p.is_file()):
        if "tensorboard" in path.parts:
            continue
        print(f"{path.relative_to(out)}  {digest_file(path, out)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

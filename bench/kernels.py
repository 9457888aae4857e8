"""What the CPU kernel paths cost, and whether the portable one gives the same run whatever the CPU.

    python bench/kernels.py                 # 3 rounds, each path once per round, the 6-D maze
    python bench/kernels.py --rounds 5 --steps 4000

torch picks its vector kernels by what the CPU has (``ATEN_CPU_CAPABILITY``: AVX-512, AVX2 or
none) and MKL its code path for matrix products (``MKL_CBWR``), so the same seed takes another
path through training on another CPU (docs/reproducibility.md). ``--portable-kernels`` (in
``man train``) runs on the paths that every x86-64 CPU has: torch without vector kernels and
MKL's conditional-numerical-reproducibility mode ``COMPATIBLE``.

This prints, per path, the steps per second of a short MAN run on the 6-D maze (one thread,
updates from step 1,000 on, no evaluation) over ``--rounds`` rounds, every path once per
round in turn so that a busy machine slows them alike, and each path's mean ratio to the
native one; then a hash of the portable run's weights under MKL capped at lower instruction
sets (``MKL_ENABLE_INSTRUCTIONS``, as on an older CPU): the same hash is the same run.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

PATHS = {
    "native": {},
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2"},
    "portable": {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"},
}
OLDER_CPUS = ("AVX2", "AVX", "SSE4_2")  # MKL_ENABLE_INSTRUCTIONS: the most MKL may use


def child(steps: int) -> str:
    import hashlib
    import time

    import torch

    import envs
    import man

    torch.set_num_threads(1)
    trainer = man.Trainer(envs.MazeEnv(6, obs="relative"),
                          man.Config.maze(steps=steps, eval_every=0, eval_episodes=1, learning_starts=1_000))
    start = time.perf_counter()
    trainer.run(stop=lambda: trainer.step >= steps)  # the final evaluation is not timed
    seconds = time.perf_counter() - start
    weights = b"".join(p.detach().numpy().tobytes() for p in trainer.agent.q_online.parameters())
    return f"{steps / seconds:.1f} {hashlib.sha256(weights).hexdigest()[:12]}"


def run(env: dict, steps: int) -> tuple[float, str]:
    done = subprocess.run([sys.executable, __file__, "--child", str(steps)], env={**os.environ, **env},
                          capture_output=True, text=True, check=True)
    speed, digest = done.stdout.split()
    return float(speed), digest


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--steps", type=int, default=4_000)
    parser.add_argument("--child", type=int, help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.child:
        print(child(args.child))
        return 0
    speeds = {name: [] for name in PATHS}
    digests = {name: set() for name in PATHS}
    for _ in range(args.rounds):
        for name, env in PATHS.items():
            speed, digest = run(env, args.steps)
            speeds[name].append(speed)
            digests[name].add(digest)
    print(f"MAN, 6-D maze, {args.steps:,} steps (updates from 1,000), one thread, {args.rounds} rounds")
    native = statistics.mean(speeds["native"])
    for name, values in speeds.items():
        ratios = [v / n for v, n in zip(values, speeds["native"])]
        print(f"{name:9} {statistics.mean(values):7.1f} steps/s ({min(values):.1f}..{max(values):.1f})   "
              f"{statistics.mean(values) / native:5.2f} x native (per round {min(ratios):.2f}..{max(ratios):.2f})   "
              f"weights {', '.join(sorted(digests[name]))}")
    print("\nthe portable run with MKL capped at an older CPU's instructions:")
    for isa in OLDER_CPUS:
        _, digest = run({**PATHS["portable"], "MKL_ENABLE_INSTRUCTIONS": isa}, args.steps)
        _, native_digest = run({"MKL_ENABLE_INSTRUCTIONS": isa}, args.steps)
        print(f"  MKL_ENABLE_INSTRUCTIONS={isa:7} portable {digest}   native {native_digest}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

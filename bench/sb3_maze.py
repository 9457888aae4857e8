"""``man train maze --dims 6`` against Stable-Baselines3's ``DQN.learn`` set up to match, as whole runs.

    python bench/sb3_maze.py [--steps 60000] [--rounds 2]

Each round runs both as a user would, one process each (imports, the burn-in and the
evaluations included), one after the other, the order flipped every round, and prints their
steps/s: the wall clock's and the process's CPU time's (which the machine's other work disturbs
less). SB3 trains the maze with its action flattened to ``Discrete(3^6)`` (``man.flat_index``),
on the network, batch, replay, update rate, learning start, target update, discount, learning
rate, loss and ε schedule of ``man train maze``, and evaluates as it does (100 greedy episodes
every 5,000 steps, with ``EvalCallback``); both settings are printed first. What cannot match:
SB3 decays ε from step 0 over a fraction of the run, so the fraction is chosen to end where
MAN's decay (from the end of the burn-in) ends; SB3 clips the gradient norm at 10 (its default,
left as a user leaves it); SB3's one network has 729 outputs where MAN has 6 of 3.
Needs ``pip install -e ".[bench]"``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DIMS = 6


def sb3_settings(steps: int) -> dict:
    """DQN's arguments for the run ``man train maze --dims 6 --steps STEPS`` makes, from man's Config."""
    import man

    c = man.Config.maze(steps=steps)
    return {"learning_rate": c.lr, "buffer_size": c.buffer_size, "learning_starts": c.learning_starts,
            "batch_size": c.batch_size, "tau": c.tau, "gamma": c.gamma, "train_freq": c.train_every,
            "gradient_steps": 1, "target_update_interval": 1, "exploration_initial_eps": c.eps_start,
            "exploration_final_eps": c.eps_end,
            "exploration_fraction": (c.learning_starts + c.eps_decay_steps) / steps,
            "policy_kwargs": {"net_arch": list(c.hidden)}, "device": "cpu", "seed": c.seed}


def run_sb3(steps: int):
    """One SB3 run, in this process (the child of a round)."""
    import torch
    from speed import FlatActions  # bench/speed.py: this script's folder is first on the path
    from stable_baselines3 import DQN
    from stable_baselines3.common.callbacks import EvalCallback

    import envs
    import man

    torch.set_num_threads(1)
    c = man.Config.maze(steps=steps)
    make = lambda: FlatActions(envs.MazeEnv(DIMS, obs="relative"))  # noqa: E731
    model = DQN("MlpPolicy", make(), **sb3_settings(steps))
    evaluation = EvalCallback(make(), n_eval_episodes=c.eval_episodes, eval_freq=c.eval_every, deterministic=True,
                              verbose=0)
    model.learn(total_timesteps=steps, callback=evaluation)
    print(f"last evaluation: mean return {evaluation.last_mean_reward:.2f}")


def timed(command: list[str]) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of a command run to its end."""
    start, before = time.perf_counter(), os.times()
    done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True)
    wall, after = time.perf_counter() - start, os.times()
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(command)}: exit {done.returncode}: {done.stderr.strip()[-800:]}")
    cpu = (after.children_user + after.children_system) - (before.children_user + before.children_system)
    return wall, cpu


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=60_000)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--sb3-run", action="store_true", help=argparse.SUPPRESS)  # a round's SB3 child
    args = parser.parse_args(argv)
    if args.sb3_run:
        run_sb3(args.steps)
        return 0
    import man

    config = man.Config.maze(steps=args.steps)
    print("man train maze:", {f.name: getattr(config, f.name) for f in dataclasses.fields(config)})
    print("SB3 DQN:", sb3_settings(args.steps), f"EvalCallback(n_eval_episodes={config.eval_episodes}, "
          f"eval_freq={config.eval_every}, deterministic=True); torch threads 1 in both")
    with tempfile.TemporaryDirectory(prefix="sb3-maze-") as out:
        commands = {"man": [sys.executable, "cli.py", "train", "maze", "--dims", str(DIMS), "--steps", str(args.steps),
                            "--quiet", "--out", ""],
                    "sb3": [sys.executable, __file__, "--sb3-run", "--steps", str(args.steps)]}
        ratios = {"wall": [], "cpu": []}
        for round_ in range(args.rounds):
            order = ("man", "sb3") if round_ % 2 == 0 else ("sb3", "man")
            seconds = {}
            for name in order:
                if name == "man":
                    commands["man"][-1] = str(Path(out) / f"run{round_}")
                seconds[name] = timed(commands[name])
            for i, clock in enumerate(("wall", "cpu")):
                ratios[clock].append(seconds["sb3"][i] / seconds["man"][i])
            print(f"round {round_ + 1}: MAN {args.steps / seconds['man'][0]:.1f} steps/s "
                  f"({args.steps / seconds['man'][1]:.1f} of CPU time), SB3 {args.steps / seconds['sb3'][0]:.1f} "
                  f"({args.steps / seconds['sb3'][1]:.1f}); MAN/SB3 {ratios['wall'][-1]:.2f} "
                  f"({ratios['cpu'][-1]:.2f})", flush=True)
    print(f"MAN/SB3 steps/s over {args.rounds} rounds of {args.steps:,} steps: median "
          f"{statistics.median(ratios['wall']):.2f} by the wall clock, "
          f"{statistics.median(ratios['cpu']):.2f} by CPU time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

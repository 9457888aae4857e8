"""Two versions of man.py trained side by side in one process: their steps/s in alternating chunks.

    python bench/interleaved.py ../before/man.py                     # the 6-D maze, MAN
    python bench/interleaved.py ../before/man.py --env HalfCheetahBulletEnv-v0 --bins 5
    python bench/interleaved.py ../before/man.py --agent dqn --rounds 12 --chunk 500

A shared machine's speed drifts by tens of percent within minutes, more than a change of a few
percent: timed as whole runs one after the other, the two would be measured on different
machines. Here both versions' trainers live in this process, on the same env, settings and
seed, and train in turn, ``--chunk`` steps each, the order flipped every round; each round's
ratio (this checkout's steps/s over the other's) compares two chunks a few seconds apart, and
the ratio of the two best chunks is the least disturbed by the machine's other work. Time is the
process's CPU time, which the machine's other processes disturb less than the clock's. The
trainers are first run past the burn-in (``--warm`` steps with ``--learning-starts`` of them
random), so that every chunk acts and updates. The other version's man.py is loaded as a module
of its own beside this checkout's (it imports nothing of the project); envs.py is this
checkout's. One torch thread, denormals flushed, as ``man train`` runs.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import importlib.util
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import torch  # noqa: E402

import envs  # noqa: E402
import man  # noqa: E402


def load_man(path: Path):
    spec = importlib.util.spec_from_file_location("man_other", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules["man_other"] = module  # dataclasses look their module up while the class is made
    spec.loader.exec_module(module)
    return module


def make_env(args):
    if args.bins:
        return envs.make_discretized(args.env, args.bins)
    return envs.MazeEnv(args.dims, obs="relative")


def trainer(module, args, overrides=()):
    base = module.Config.locomotion() if args.bins else module.Config.maze()
    settings = {name: value for name, value in dataclasses.asdict(base).items()}
    settings.update(agent=args.agent, steps=10**9, learning_starts=args.learning_starts, eval_every=0,
                    eval_steps=0, eval_episodes=1, checkpoint_every=0, device="cpu", seed=args.seed)
    if args.epsilon is not None:  # one ε from the end of the burn-in on
        settings.update(eps_start=args.epsilon, eps_end=args.epsilon, eps_decay_steps=0)
    for item in overrides:  # NAME=VALUE, a Python literal
        name, _, value = item.partition("=")
        settings[name] = ast.literal_eval(value)
    config = module.Config(**{**settings, "hidden": tuple(settings["hidden"])})
    return module.Trainer(make_env(args), config, make_env(args))


def timed(run, steps: int) -> float:
    """Steps per second of CPU time (this process's: the machine's other work counts less) of the next chunk."""
    stop_at, start = run.step + steps, time.process_time()
    run.run(stop=lambda: run.step >= stop_at)
    return steps / (time.process_time() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("other", type=Path, help="the man.py to compare this checkout's with")
    parser.add_argument("--env", default="maze", help="maze, or a gymnasium id with a Box action (with --bins)")
    parser.add_argument("--dims", type=int, default=6)
    parser.add_argument("--bins", type=int)
    parser.add_argument("--agent", default="man")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--learning-starts", type=int, default=1_000)
    parser.add_argument("--warm", type=int, default=2_000, help="steps before the first chunk")
    parser.add_argument("--chunk", type=int, default=1_000)
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--epsilon", type=float, help="train at this ε after the burn-in (default: the schedule)")
    parser.add_argument("--other-setting", nargs="+", default=[], metavar="NAME=VALUE",
                        help="Config fields of the other trainer only (e.g. compile=True): one man.py, two settings")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)
    other = load_man(args.other.resolve())
    runs = {"this": trainer(man, args), "other": trainer(other, args, args.other_setting)}
    for run in runs.values():
        timed(run, args.warm)
    ratios, best = [], {"this": 0.0, "other": 0.0}
    for round_ in range(args.rounds):
        order = ("this", "other") if round_ % 2 == 0 else ("other", "this")
        rates = {name: timed(runs[name], args.chunk) for name in order}
        ratios.append(rates["this"] / rates["other"])
        best = {name: max(best[name], rates[name]) for name in best}
        print(f"round {round_ + 1:2d}: this {rates['this']:6.1f} steps/s, other {rates['other']:6.1f}, "
              f"this/other {ratios[-1]:.3f}", flush=True)
    same = all(torch.equal(p, q) for p, q in zip(runs["this"].agent.q_online.parameters(),
                                                  runs["other"].agent.q_online.parameters()))
    quartiles = statistics.quantiles(ratios, n=4)
    print(f"this/other: median {statistics.median(ratios):.3f} (quartiles {quartiles[0]:.3f}, {quartiles[2]:.3f}), "
          f"{min(ratios):.3f} to {max(ratios):.3f} over "
          f"{len(ratios)} rounds of {args.chunk} steps; best chunk {best['this']:.1f} against {best['other']:.1f} "
          f"steps/s, {best['this'] / best['other']:.3f}; the weights after {runs['this'].step:,} steps "
          f"{'equal' if same else 'differ'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

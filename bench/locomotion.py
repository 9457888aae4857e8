"""How long a discretised locomotion run takes: steps per second of each part, and a 300k run's time.

    python bench/locomotion.py                         # MAN on HalfCheetah, 5 bins
    python bench/locomotion.py --agents man,branch,dqn --envs HalfCheetahBulletEnv-v0,HopperBulletEnv-v0

A run of ``man train ENV --bins 5`` (``man.Config.locomotion()``) has three kinds of steps: the
burn-in (random actions, no update), training steps (an action and an update each) and the
evaluations' steps (greedy actions, no update; at least 5,000 every 10k steps). This times
each kind on its own, one thread, in this process, and adds them up to the time of a 300k-step
run: 10k burn-in steps, 290k training steps and 30 evaluations. The issue's bound for
HalfCheetah is 25 minutes alone on a 2-core machine (200 steps/s over the whole run). The
machine's load counts: run it alone for a figure to quote.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

import envs  # noqa: E402
import man  # noqa: E402


def rates(env_id: str, agent: str, steps: int) -> dict:
    """Steps per second of the burn-in, of training and of evaluation, and the 300k run's time."""
    config = man.Config.locomotion(agent=agent, learning_starts=2_000, steps=2_000 + steps, eval_every=0,
                                   eval_steps=0, eval_episodes=1)
    full = man.Config.locomotion()
    trainer = man.Trainer(envs.make_discretized(env_id, 5), config, envs.make_discretized(env_id, 5))
    start = time.perf_counter()
    trainer.run(stop=lambda: trainer.step >= config.learning_starts)
    burn_in = config.learning_starts / (time.perf_counter() - start)
    start = time.perf_counter()
    trainer.run(stop=lambda: trainer.step >= config.steps)
    training = steps / (time.perf_counter() - start)
    start = time.perf_counter()
    evaluation = man.evaluate(trainer.agent, trainer.eval_env, 1, full.eval_seed, full.eval_epsilon,
                              min_steps=full.eval_steps)
    seconds = time.perf_counter() - start
    eval_rate = full.eval_steps / seconds  # at least: the last episode may run past eval_steps
    evaluations = full.steps // full.eval_every
    total = (full.learning_starts / burn_in + (full.steps - full.learning_starts) / training
             + evaluations * full.eval_steps / eval_rate)
    return {"burn_in": burn_in, "training": training, "evaluation": eval_rate, "run_s": total,
            "episodes": evaluation.episodes}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", default="HalfCheetahBulletEnv-v0")
    parser.add_argument("--agents", default="man")
    parser.add_argument("--steps", type=int, default=3_000, help="training steps timed (after a 2k burn-in)")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    print(f"{'env':26} {'agent':7} {'burn-in':>9} {'training':>9} {'evaluation':>11}  a 300k run, 30 evaluations")
    for env_id in args.envs.split(","):
        for agent in args.agents.split(","):
            r = rates(env_id, agent, args.steps)
            print(f"{env_id:26} {agent:7} {r['burn_in']:7.0f}/s {r['training']:7.0f}/s {r['evaluation']:9.0f}/s  "
                  f"{r['run_s'] / 60:5.1f} min ({300_000 / r['run_s']:.0f} steps/s)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

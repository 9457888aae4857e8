"""How long a discretised locomotion run takes: steps per second of each part, and a 300k run's time.

    python bench/locomotion.py                         # MAN on HalfCheetah, 5 bins
    python bench/locomotion.py --agents man,branch,dqn --envs HalfCheetahBulletEnv-v0,HopperBulletEnv-v0
    python bench/locomotion.py --run RUN               # late training, denormals flushed or not

A run of ``man train ENV --bins 5`` (``man.Config.locomotion()``) has three kinds of steps: the
burn-in (random actions, no update), training steps (an action and an update each) and the
evaluations' steps (greedy actions, no update; at least 5,000 every 10k steps). This times
each kind on its own, one thread, in this process, denormal floats flushed to zero as
``man train`` has them, and adds them up to the time of a 300k-step run: 10k burn-in steps,
290k training steps and 30 evaluations. Training is timed twice, at ε 1 (where the decay
starts: almost every sub-action random, so almost no forward pass to act) and at ε 0.05 (the
last 240k steps: almost every sub-action greedy); the 50k steps of the decay cost their mean,
the cost of a step being linear in ε. The project's bound for HalfCheetah is 25 minutes alone
on a 2-core machine (200 steps/s over the whole run). The machine's load counts: run it
alone for a figure to quote.

A fresh agent has no denormal numbers; late in a run Adam's moments hold some (2-3 % of the
entries of a 300k HalfCheetah run's), and x86 CPUs compute with them many times slower.
``--run`` times training from a run folder's checkpoint, in chunks of 400 steps that each
start from the checkpoint, flushing denormals and not in turn, and prints both rates and
their ratio per pair of chunks.
"""

from __future__ import annotations

import argparse
import copy
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import torch  # noqa: E402

import envs  # noqa: E402
import man  # noqa: E402
from harness.runfolder import RunFolder  # noqa: E402


def trainer(env_id: str, config: man.Config, bins: int = 5) -> man.Trainer:
    return man.Trainer(envs.make_discretized(env_id, bins), config, envs.make_discretized(env_id, bins))


def timed(run: man.Trainer, steps: int) -> float:
    """Steps per second of the next ``steps`` steps."""
    stop_at, start = run.step + steps, time.perf_counter()
    run.run(stop=lambda: run.step >= stop_at)
    return steps / (time.perf_counter() - start)


def rates(env_id: str, agent: str, steps: int) -> dict:
    """Steps per second of the burn-in, of training (at ε 1 and at ε 0.05) and of evaluation,
    and the 300k run's time."""
    full = man.Config.locomotion()
    short = dict(agent=agent, learning_starts=2_000, steps=2_000 + steps, eval_every=0, eval_steps=0, eval_episodes=1)
    early = trainer(env_id, man.Config.locomotion(**short, eps_decay_steps=10**9))  # ε stays near 1
    late = trainer(env_id, man.Config.locomotion(**short, eps_decay_steps=1))  # ε 0.05 from the first update
    burn_in = timed(early, short["learning_starts"])
    timed(late, short["learning_starts"])
    training_early, training_late = timed(early, steps), timed(late, steps)
    start = time.perf_counter()
    evaluation = man.evaluate(late.agent, late.eval_env, 1, full.eval_seed, full.eval_epsilon,
                              min_steps=full.eval_steps)
    eval_rate = full.eval_steps / (time.perf_counter() - start)  # at least: the last episode may run past eval_steps
    decay = full.eps_decay_steps
    training_s = (decay * (1 / training_early + 1 / training_late) / 2
                  + (full.steps - full.learning_starts - decay) / training_late)
    total = full.learning_starts / burn_in + training_s + full.steps // full.eval_every * full.eval_steps / eval_rate
    return {"burn_in": burn_in, "training_early": training_early, "training_late": training_late,
            "evaluation": eval_rate, "run_s": total, "episodes": evaluation.episodes}


def from_checkpoint(run_dir: Path, rounds: int) -> None:
    """Training steps/s from a run's checkpoint, denormals flushed and not, in turn."""
    record, state = RunFolder(run_dir).read_checkpoint()
    env_kwargs, env_id = record["env_kwargs"], record["env_kwargs"]["env"]  # the env discretised
    config = man.Config.locomotion(agent=record["agent"], steps=state["step"] + 10**6, eval_every=0, eval_steps=0,
                                   eval_episodes=1)
    run = trainer(env_id, config, env_kwargs["bins"])
    kept, flushed = [], []
    for r in range(rounds):
        for flush in (False, True) if r % 2 == 0 else (True, False):
            # each chunk from the checkpoint itself: a flushed chunk zeroes the denormals it meets
            run.load_state_dict(copy.deepcopy(state))  # (and Adam's loaded moments are updated in place)
            torch.set_flush_denormal(flush)
            (flushed if flush else kept).append(timed(run, 400))
    torch.set_flush_denormal(True)
    ratios = [f / k for f, k in zip(flushed, kept)]
    print(f"{env_id} {record['agent']} from step {state['step']:,} (ε {config.eps_end}): denormals kept "
          f"{statistics.median(kept):.0f}/s ({min(kept):.0f}-{max(kept):.0f}), flushed "
          f"{statistics.median(flushed):.0f}/s ({min(flushed):.0f}-{max(flushed):.0f}); flushed/kept per pair "
          f"{statistics.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f}), {rounds} pairs of 400 steps")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", default="HalfCheetahBulletEnv-v0")
    parser.add_argument("--agents", default="man")
    parser.add_argument("--steps", type=int, default=3_000, help="training steps timed at each ε (after a 2k burn-in)")
    parser.add_argument("--run", type=Path, help="time training from this run folder's checkpoint.pt instead")
    parser.add_argument("--rounds", type=int, default=8, help="pairs of chunks timed from --run")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    torch.set_flush_denormal(True)  # as man train has it
    if args.run:
        from_checkpoint(args.run, args.rounds)
        return 0
    print(f"{'env':26} {'agent':7} {'burn-in':>9} {'training ε 1':>13} {'ε 0.05':>9} {'evaluation':>11}  "
          "a 300k run, 30 evaluations")
    for env_id in args.envs.split(","):
        for agent in args.agents.split(","):
            r = rates(env_id, agent, args.steps)
            print(f"{env_id:26} {agent:7} {r['burn_in']:7.0f}/s {r['training_early']:11.0f}/s "
                  f"{r['training_late']:7.0f}/s "
                  f"{r['evaluation']:9.0f}/s  {r['run_s'] / 60:5.1f} min ({300_000 / r['run_s']:.0f} steps/s)",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

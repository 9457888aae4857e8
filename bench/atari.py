"""Speed of the Atari agents on this machine: acting alone, and training with the Atari defaults.

    python bench/atari.py [--game Boxing] [--steps 400] [--threads 1] [--device auto]

For MAN with one Nature CNN per sub-action, MAN with one shared torso (``--shared-torso``) and
DQN (18 outputs on one torso), each on the same game:

- env alone: agent steps/s of ``man/Atari-v0`` with random actions (no network);
- acting: agent steps/s of the env with the greedy agent choosing every action (one forward
  pass of the torso(s) and the heads per step);
- training: agent steps/s of ``man.Trainer`` with the Atari defaults (``man.Config.atari()``:
  one update of batch 32 every 4 agent steps), from a buffer already past ``learning_starts``,
  so every 4th step updates; ε is that of early training (about 1), so the acting is nearly
  all random and the rate is set by the updates;
- ms per update: ``Agent.update`` alone on one fixed minibatch.

Also the replay memory's bytes per transition and what the default capacity needs. Timings
vary on a shared machine: compare the rows of one run, not of two.
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import envs  # noqa: F401  (registers man/Atari-v0)
import man

WARM = 200  # steps of experience before the measured training steps


def env_alone(game, steps):
    env = gym.make("man/Atari-v0", game=game)
    env.reset(seed=0)
    env.action_space.seed(0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def agent_rates(game, agent, shared_torso, steps, device, compile=False):
    """(acting steps/s, training steps/s, ms per update, bytes per transition, seconds of the
    first update: with ``compile``, the compiling)."""
    config = man.Config.atari(agent=agent, shared_torso=shared_torso, steps=WARM + steps + 1, learning_starts=WARM,
                              buffer_size=10_000, eval_every=0, eval_episodes=1, device=device, compile=compile)
    env, eval_env = gym.make("man/Atari-v0", game=game), gym.make("man/Atari-v0", game=game, training=False)
    trainer = man.Trainer(env, config, eval_env)
    trainer.run(stop=lambda: trainer.step >= WARM)  # fills the buffer; stopped, so no evaluation
    # acting alone: greedy actions on the evaluation env (the training env is mid-episode)
    obs, _ = eval_env.reset(seed=1)
    start = time.perf_counter()
    for _ in range(steps):
        obs, _, terminated, truncated, _ = eval_env.step(trainer.agent.act(obs, explore=False))
        if terminated or truncated:
            obs, _ = eval_env.reset()
    acting = steps / (time.perf_counter() - start)
    start = time.perf_counter()
    trainer.agent.update(trainer.buffer.sample(32, np.random.default_rng(1)))  # compiles, with --compile
    first_update = time.perf_counter() - start
    # training: from here on every 4th step updates (ε as scheduled: about 1 this early)
    start = time.perf_counter()
    trainer.run(stop=lambda: trainer.step >= WARM + steps)
    training = steps / (time.perf_counter() - start)
    batch = trainer.buffer.sample(32, np.random.default_rng(0))
    trainer.agent.update(batch)
    start = time.perf_counter()
    for _ in range(10):
        trainer.agent.update(batch)
    per_update = (time.perf_counter() - start) / 10
    return acting, training, per_update * 1e3, man.buffer_bytes(trainer.buffer) / trainer.buffer.capacity, first_update


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--game", default="Boxing")
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--device", default="auto", help="auto (cuda when available), cpu or cuda")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    from rich.console import Console
    from rich.table import Table

    device = man.resolve_device(args.device)
    title = f"Atari {args.game} on {device}, {args.threads} CPU thread(s), {args.steps} agent steps per row"
    table = Table(title=title,
                  title_justify="left")
    for column in ("agent", "acting steps/s", "training steps/s", "ms per update"):
        table.add_column(column, justify="right")
    table.add_row("env alone (random actions)", f"{env_alone(args.game, args.steps):.0f}", "", "")
    for label, agent, shared in (("MAN, a CNN per sub-action", "man", False), ("MAN, shared torso", "man", True),
                                 ("DQN", "dqn", False)):
        acting, training, per_update, per_transition, _ = agent_rates(args.game, agent, shared, args.steps, args.device)
        table.add_row(label, f"{acting:.0f}", f"{training:.1f}", f"{per_update:.0f}")
    Console(width=120).print(table)
    capacity = man.Config.atari().buffer_size
    print(f"replay memory: {per_transition:,.0f} bytes per transition; the default capacity of {capacity:,} "
          f"needs {per_transition * capacity / 1e9:.1f} GB (allocated as it fills)")


if __name__ == "__main__":
    main()

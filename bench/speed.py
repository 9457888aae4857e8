"""Speed of MAN, DQN and Double DQN on the maze, against Stable-Baselines3 DQN and the FLOP roofline.

    python bench/speed.py [--quick] [--out DIR]      # prints a table, writes DIR/speed.png and .csv

Every row trains with one gradient update per env step, batch 32, the same hidden widths, Adam,
Huber loss and a soft target update after every step, from a replay buffer filled first:

- env steps/s: the whole training loop (act, env step, store, sample, update, target update);
  ``steps_per_s_60k``: the same over a 60k-step run (``man train maze``'s length) with the
  first update's time added, which with ``--compile`` is the compiling;
- updates/s: ``Agent.update`` alone on fixed minibatches;
- roofline: the FLOPs of one update (see :func:`update_flops`) at this CPU's measured matmul
  rate (one thread, as the CLI uses), and how far one measured update is from it.

Stable-Baselines3 DQN (``pip install -e ".[bench]"``; skipped when absent) runs on the same maze
with its MultiDiscrete action flattened to ``Discrete(3^N)`` by ``man.flat_index``, with the same
network, batch, update rate, learning start, τ and learning rate, and SB3's other defaults.
Timings vary from run to run on a shared machine: compare the rows of one run, not of two.
"""

from __future__ import annotations

import argparse
import csv
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

import envs
import man

HIDDEN, BATCH, WARM = (128, 128), 32, 500
RUN = 60_000  # steps of 'man train maze': the run over which a compile's time is spread


def update_flops(agent: man.Agent, batch_size: int) -> float:
    """Multiply-add FLOPs of one ``Agent.update``, from the stacked (n, in, out) weights.

    One forward pass of every network on a batch costs F = sum over layers of 2·B·n·in·out.
    An update runs: the online forward at s_t (F), its backward (2F: gradients of weights and
    of hidden inputs), and for the target MAN's greedy chain at s_{t+1} (n one-network forwards,
    F in all) and the target-network evaluation (F); DQN has no chain (4F), Double DQN evaluates
    the online network at s_{t+1} instead (5F). Elementwise work (ReLU, Adam) is left out.
    """
    forward = sum(2 * batch_size * w.shape[0] * w.shape[1] * w.shape[2] for w in agent.q_online.weights)
    return forward * (4 if agent.kind == "dqn" else 5)


def matmul_gflops(size=512, repeats=20) -> float:
    """Measured GFLOP/s of a square float32 matmul on this CPU (the roofline's ceiling)."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    a @ b
    start = time.perf_counter()
    for _ in range(repeats):
        a @ b
    return 2 * size**3 * repeats / (time.perf_counter() - start) / 1e9


def ours(agent_kind, dims, steps, compile=False):
    """(env steps/s, updates/s, seconds per update, the agent, seconds of the first update)
    for man.Trainer on the maze; ``compile``: ``--compile``, whose first update compiles."""
    config = man.Config(agent=agent_kind, hidden=HIDDEN, batch_size=BATCH, learning_starts=WARM,
                        steps=WARM, eval_every=0, eval_episodes=1, device="cpu", compile=compile)
    trainer = man.Trainer(envs.MazeEnv(dims), config, envs.MazeEnv(dims))
    trainer.run()  # fills the buffer: from here on, one update per step
    start = time.perf_counter()
    trainer.agent.update(trainer.buffer.sample(BATCH, np.random.default_rng(1)))
    first_update = time.perf_counter() - start
    trainer.config.steps = WARM + steps
    start = time.perf_counter()
    trainer.run()
    env_rate = steps / (time.perf_counter() - start)
    batch = trainer.buffer.sample(BATCH, np.random.default_rng(0))
    start = time.perf_counter()
    for _ in range(steps // 4):
        trainer.agent.update(batch)
    per_update = (time.perf_counter() - start) / (steps // 4)
    return env_rate, 1 / per_update, per_update, trainer.agent, first_update


def network_ms(dims, repeats=200):
    """ms per forward and backward pass of MAN's n networks on a batch at the N-D maze (3N
    inputs): the plain ``man.ReferenceQNetworks`` against the stacked ``man.QNetworks`` that
    the agent runs. Both compute the same functions (tests/test_deep.py)."""
    nvec, obs_dim = (3,) * dims, 3 * dims
    s = torch.randn(BATCH, obs_dim)
    a = torch.stack([torch.randint(3, (BATCH,)) for _ in nvec], dim=-1)
    stacked, reference = man.QNetworks(obs_dim, nvec, HIDDEN), man.ReferenceQNetworks(obs_dim, nvec, HIDDEN)

    def stacked_pass():
        man.taken(stacked(s, a), a).sum().backward()  # (n, B, 3) -> (B, n)

    def reference_pass():
        man.taken(reference(s, a), a).sum().backward()

    times = []
    for one_pass in (stacked_pass, reference_pass):
        one_pass()
        start = time.perf_counter()
        for _ in range(repeats):
            one_pass()
        times.append((time.perf_counter() - start) / repeats * 1e3)
    return times


class FlatActions(gym.ActionWrapper):
    """The maze with one Discrete(prod K) action: the mixed-radix index of ``man.flat_index``."""

    def __init__(self, env):
        super().__init__(env)
        self.nvec = tuple(int(K) for K in env.action_space.nvec)
        self.action_space = gym.spaces.Discrete(int(np.prod(self.nvec)))

    def action(self, index):
        return man.split_index(int(index), self.nvec)


def sb3(dims, steps):
    """Env steps/s of Stable-Baselines3 DQN in the same setting, or None without SB3."""
    try:
        from stable_baselines3 import DQN
    except ImportError:
        return None
    model = DQN("MlpPolicy", FlatActions(envs.MazeEnv(dims)), learning_rate=1e-3, buffer_size=100_000,
                learning_starts=WARM, batch_size=BATCH, tau=0.005, gamma=0.99, train_freq=1,
                gradient_steps=1, target_update_interval=1, policy_kwargs={"net_arch": list(HIDDEN)},
                device="cpu", seed=0)
    model.learn(total_timesteps=WARM)
    start = time.perf_counter()
    model.learn(total_timesteps=steps, reset_num_timesteps=False)
    return steps / (time.perf_counter() - start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer steps and dimensions")
    parser.add_argument("--out", type=Path, default=Path("runs/bench"))
    args = parser.parse_args()
    torch.set_num_threads(1)
    steps = 300 if args.quick else 2_000
    grid = {("man", False): (2, 6) if args.quick else (2, 4, 6, 8, 10),
            ("dqn", False): (2, 6) if args.quick else (2, 4, 6, 8),
            ("ddqn", False): (2, 6) if args.quick else (2, 4, 6, 8),
            ("man", True): (6,) if args.quick else (6, 2, 10), ("dqn", True): (6,)}  # True: --compile
    # 6-D compiles first: a later size reuses part of the compiling, so its first update is shorter
    gflops = matmul_gflops()
    rows = []
    for (kind, compiled), dims_list in grid.items():
        for dims in dims_list:
            env_rate, update_rate, per_update, agent, first_update = ours(kind, dims, steps, compiled)
            roof = update_flops(agent, BATCH) / (gflops * 1e9)
            rows.append({"agent": kind + (" --compile" if compiled else ""), "dims": dims,
                         "first_update_s": round(first_update, 2), "env_steps_per_s": round(env_rate, 1),
                         "steps_per_s_60k": round(RUN / (RUN / env_rate + first_update), 1),
                         "updates_per_s": round(update_rate, 1), "ms_per_step": round(1e3 / env_rate, 3),
                         "roofline_ms_per_update": round(roof * 1e3, 4),
                         "update_over_roofline": round(per_update / roof, 1)})
    for dims in (6,) if args.quick else (2, 6):
        rate = sb3(dims, steps)
        if rate is not None:
            rows.append({"agent": "sb3-dqn", "dims": dims, "first_update_s": "", "env_steps_per_s": round(rate, 1),
                         "steps_per_s_60k": round(rate, 1), "updates_per_s": "",
                         "ms_per_step": round(1e3 / rate, 3), "roofline_ms_per_update": "", "update_over_roofline": ""})
    order = list(dict.fromkeys(r["agent"] for r in rows))
    rows.sort(key=lambda r: (order.index(r["agent"]), r["dims"]))
    report(rows, gflops, args.out)
    against_sb3(rows)
    for dims in (6,) if args.quick else (2, 6, 10):
        stacked, reference = network_ms(dims)
        print(f"{dims}-D, MAN's {dims} networks, forward and backward on a batch of {BATCH}: stacked (man.QNetworks) "
              f"{stacked:.2f} ms, the plain reference (man.ReferenceQNetworks) {reference:.2f} ms, "
              f"{reference / stacked:.1f}x")


def against_sb3(rows):
    """MAN at 6-D against Stable-Baselines3 DQN on the flat maze, from the rows of this run."""
    rate = {(r["agent"], r["dims"]): r for r in rows}
    if ("sb3-dqn", 6) not in rate:
        return
    sb3_rate = rate["sb3-dqn", 6]["env_steps_per_s"]
    for agent, column, what in (("man", "env_steps_per_s", "eager"), ("man --compile", "env_steps_per_s", "compiled"),
                                ("man --compile", "steps_per_s_60k", f"compiled, over a {RUN:,}-step run with its "
                                                                     "compiling")):
        print(f"6-D: MAN {what} {rate[agent, 6][column]:.0f} env steps/s, "
              f"{rate[agent, 6][column] / sb3_rate:.2f}x Stable-Baselines3 DQN's {sb3_rate:.0f}")


def report(rows, gflops, out: Path):
    import matplotlib
    from rich.console import Console
    from rich.table import Table

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    table = Table(title=f"Speed, 1 thread, hidden {HIDDEN}, batch {BATCH}; matmul {gflops:.1f} GFLOP/s",
                  title_justify="left")
    for column in rows[0]:
        table.add_column(column, justify="right")
    for row in rows:
        table.add_row(*(str(v) for v in row.values()))
    Console(width=160).print(table)
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "speed.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for kind in dict.fromkeys(r["agent"] for r in rows):
        mine = [r for r in rows if r["agent"] == kind]
        ax.plot([r["dims"] for r in mine], [r["ms_per_step"] for r in mine], "o-", label=kind)
    ax.set(xlabel="maze dimensions N (DQN: 3^N outputs; MAN: N networks of 3)", ylabel="ms per env step (with one "
                                                                                       "update)",
           yscale="log", title="Time per training step against N")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "speed.png", dpi=120)
    print(f"wrote {out / 'speed.png'} and {out / 'speed.csv'}")


if __name__ == "__main__":
    main()

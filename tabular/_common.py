"""What the tabular experiments share: the maze with a fixed target as a small finite MDP,
value iteration, training loops, evaluation, and the --out/--seed/--quick command line.

Not an experiment itself (``man tabular`` lists only the files without a leading underscore).
"""

from __future__ import annotations

import argparse
import csv
import itertools
import sys
from pathlib import Path

import numpy as np
from rich.console import Console
from rich.table import Table

import envs
import man


def maze(dims, size, max_steps=None, target=None, max_moving=None) -> envs.MazeEnv:
    """A maze whose target is fixed (the far corner unless given), so the position is the state."""
    target = target if target is not None else (size - 1,) * dims
    return envs.MazeEnv(dims, size, max_steps or 2 * size * dims, target=target, max_moving=max_moving)


def state(env) -> tuple[int, ...]:
    return tuple(int(x) for x in env.position)


def states(env) -> list[tuple[int, ...]]:
    """Every non-terminal state: the cells other than the target."""
    target = tuple(int(x) for x in env.fixed_target)
    return [s for s in itertools.product(range(env.size), repeat=env.dims) if s != target]


def value_iteration(env, gamma, tol=1e-10) -> dict:
    """``V*(s) = max_a [r(s, a) + γ (1 − D) V*(s')]`` of the flat MDP (3^dims joint actions),
    by sweeps until no value moves more than ``tol``. The model (r, s', D) is read off the env
    itself, one ``step`` per state and joint action. Returns {state: V*(state)}."""
    cells = states(env)
    index = {s: i for i, s in enumerate(cells)}
    joint = list(itertools.product(range(3), repeat=env.dims))
    reward = np.zeros((len(cells), len(joint)))
    nxt = np.full((len(cells), len(joint)), len(cells))  # len(cells): a terminal state, value 0
    env.reset()
    for i, s in enumerate(cells):
        for j, a in enumerate(joint):
            env.position = np.array(s)
            _, reward[i, j], terminated, _, _ = env.step(a)
            if not terminated:
                nxt[i, j] = index[state(env)]
    v = np.zeros(len(cells) + 1)
    while True:
        new = (reward + gamma * v[nxt]).max(axis=-1)  # (S,): the Bellman optimality backup
        if np.abs(new - v[:-1]).max() < tol:
            return {s: new[i] for s, i in index.items()}
        v[:-1] = new


def episode(agent, env, explore=True, learn=True) -> tuple[bool, int]:
    """One episode from a random start; returns (success, updates)."""
    env.reset()
    updates, done, info = 0, False, {}
    while not done:
        s = state(env)
        a = agent.act(s, explore)
        _, r, terminated, truncated, info = env.step(a)
        if learn:
            agent.update(s, a, r, state(env), terminated)
            updates += 1
        done = terminated or truncated
    return bool(info["is_success"]), updates


def random_transitions(env, count, rng):
    """``count`` transitions of the uniformly random policy from uniformly random states."""
    env.reset()
    cells = states(env)
    for _ in range(count):
        s = cells[rng.integers(len(cells))]
        env.position = np.array(s)
        a = tuple(int(x) for x in rng.integers(3, size=env.dims))
        _, r, terminated, _, _ = env.step(a)
        yield s, a, r, state(env), terminated


def greedy_returns(agent, env, gamma=1.0) -> dict:
    """{start cell: (discounted return, success)} of the greedy policy, followed for
    ``env.max_steps`` steps from every start cell. The greedy policy and the maze are
    deterministic, so one step from every cell gives the whole map, and each start is then
    followed on the map."""
    env.reset()
    move = {}
    for s in states(env):
        env.position = np.array(s)
        _, r, terminated, _, info = env.step(agent.act(s, explore=False))
        move[s] = (r, "win" if info["is_success"] else "lose" if terminated else state(env))
    out = {}
    for start in move:
        s, total = start, 0.0
        for t in range(env.max_steps):
            r, s = move[s]
            total += gamma**t * r
            if s in ("win", "lose"):
                break
        out[start] = (total, s == "win")
    return out


def greedy_success(agent, env) -> float:
    """Fraction of start cells from which the greedy policy reaches the target within
    ``env.max_steps`` steps."""
    returns = greedy_returns(agent, env)
    return sum(won for _, won in returns.values()) / len(returns)


def max_error(agent, v_star) -> float:
    """``max_s |V^1(s) − V*(s)|`` with ``V^1(s) = max_a Q^1(s, a)``."""
    return max(abs(agent.q(s).max() - v) for s, v in v_star.items())


def agents(dims, seed, alpha, gamma, epsilon):
    """The compared learners: MA-Q with each target reading, and flat Q-learning."""
    made = {f"MA-Q {t}": man.TabularMAQ((3,) * dims, alpha, gamma, epsilon, t, seed) for t in man.TARGETS}
    made["flat Q"] = man.TabularQ((3,) * dims, alpha, gamma, epsilon, seed)
    return made


def command_line(doc: str, run):
    """``python tabular/<name>.py [--out DIR] [--seed N] [--quick]``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("runs/tabular"), help="folder for <name>.png and <name>.csv")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--quick", action="store_true", help="a small configuration, well under a minute")
    args = parser.parse_args()
    run(out=args.out, seed=args.seed, quick=args.quick)


def learning_curves(rows, panel_key, value, value_label, scale, title):
    """A figure of two columns of panels against updates, a row of panels per value of
    ``rows[i][panel_key]`` and a curve per agent: ``value`` (left, on the axis scale ``scale``)
    and the greedy success (right)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = list(dict.fromkeys(r[panel_key] for r in rows))
    fig, axes = plt.subplots(len(panels), 2, figsize=(11, 3.5 * len(panels)), sharex=True, squeeze=False)
    for i, panel in enumerate(panels):
        for name in dict.fromkeys(r["agent"] for r in rows if r["updates"] > 0):
            mine = [r for r in rows if r[panel_key] == panel and r["agent"] == name]
            x = [r["updates"] for r in mine]
            axes[i, 0].plot(x, [r[value] for r in mine], label=name)
            axes[i, 1].plot(x, [r["greedy_success"] for r in mine], label=name)
        axes[i, 0].set(yscale=scale, ylabel=f"{panel}\n{value_label}")
        axes[i, 1].set(ylabel="greedy success", ylim=(-0.02, 1.02))
    for ax in axes[-1]:
        ax.set_xlabel("updates")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1000:g}k"))
    axes[0, 1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def save(out: Path, name: str, rows: list[dict], figure):
    """Write ``out/name.csv`` (rows) and ``out/name.png`` (the figure)."""
    out.mkdir(parents=True, exist_ok=True)
    with open(out / f"{name}.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    figure.savefig(out / f"{name}.png", dpi=120)


def show(title: str, rows: list[dict]):
    table = Table(title=title, title_justify="left")
    for column in rows[0]:
        table.add_column(column, justify="right" if isinstance(rows[0][column], (int, float)) else "left")
    for row in rows:
        table.add_row(*(f"{v:.4g}" if isinstance(v, float) else str(v) for v in row.values()))
    Console(width=None if sys.stdout.isatty() else 140).print(table)  # files and pipes get every column

"""Learning speed against dimension: Multi-Action Q-learning against flat Q-learning.

The tabular version of the paper's maze figure (Section V-A). On mazes of 1 to 4 dimensions
(size 4, fixed target in the far corner, random starts), each learner acts ε-greedily and learns
episode after episode until its greedy policy reaches the target from every start cell. The
flat table has 3^N actions per state; MA-Q has N tables of 3 values, indexed by the enriched
state ``u^k = (s, a^{1:k-1})`` (Definition 2). Reported: episodes and updates until greedy
success 1.0, mean and standard deviation over seeds, and how many seeds got there within the
budget. What to look for: how each learner's cost grows with N.
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from _common import command_line, episode, greedy_success, maze, save, show

import man

NAME = "speed_vs_dims"
LEARNERS = {"MA-Q paper": lambda d, s: man.TabularMAQ((3,) * d, 0.5, 0.9, 0.2, "paper", s),
            "MA-Q chain": lambda d, s: man.TabularMAQ((3,) * d, 0.5, 0.9, 0.2, "chain", s),
            "flat Q": lambda d, s: man.TabularQ((3,) * d, 0.5, 0.9, 0.2, s)}


def episodes_to_solve(agent, env, budget, check_every):
    """(episodes, updates) until greedy success 1.0 from every start, or None past the budget."""
    updates = 0
    for n in range(1, budget + 1):
        updates += episode(agent, env)[1]
        if n % check_every == 0 and greedy_success(agent, env) == 1.0:
            return n, updates
    return None


def run(out, seed=0, quick=False):
    dims_list, size, seeds, budget = ((1, 2, 3), 3, 2, 2_000) if quick else ((1, 2, 3, 4), 4, 3, 15_000)
    rows = []
    for dims in dims_list:
        for name, make in LEARNERS.items():
            results = []
            for s in range(seed, seed + seeds):
                env = maze(dims, size)
                env.reset(seed=s)
                results.append(episodes_to_solve(make(dims, s), env, budget, check_every=20))
            solved = [r for r in results if r is not None]
            episodes = np.array([r[0] for r in solved]) if solved else np.array([np.nan])
            updates = np.array([r[1] for r in solved]) if solved else np.array([np.nan])
            rows.append({"dims": dims, "agent": name, "solved": f"{len(solved)}/{seeds}",
                         "episodes_mean": float(episodes.mean()), "episodes_std": float(episodes.std()),
                         "updates_mean": float(updates.mean()), "updates_std": float(updates.std())})
    plot(rows, f"maze of size {size}, α = 0.5, γ = 0.9, ε = 0.2, {seeds} seeds, budget {budget:,} episodes", out)
    show("Episodes (and updates) until greedy success 1.0 from every start", rows)
    return rows


def plot(rows, title, out):
    fig, ax = plt.subplots(figsize=(7, 4.5))
    for name in LEARNERS:
        mine = [r for r in rows if r["agent"] == name]
        ax.errorbar([r["dims"] for r in mine], [r["episodes_mean"] for r in mine],
                    yerr=[r["episodes_std"] for r in mine], marker="o", capsize=4, label=name)
    ax.set(xlabel="maze dimensions N (3^N joint actions)", ylabel="episodes until greedy success 1.0",
           yscale="log", xticks=sorted({r["dims"] for r in rows}))
    ax.legend()
    ax.set_title(f"Learning speed against dimension\n{title}", fontsize=10)
    fig.tight_layout()
    save(out, NAME, rows, fig)


if __name__ == "__main__":
    command_line(__doc__, run)

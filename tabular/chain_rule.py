"""The chain rule (Lemma 2): does ``max Q^1(s) = max Q^2(s, a^1, ·) = … = max Q^n`` hold?

Lemma 2 says that at the fixed point of Definition 3 the best value is the same at every level:
``V^1(s) = max_{a^1} V^2(s, a^1) = max_{a^1, a^2} V^3(s, a^1, a^2) = …`` with
``V^k(u^k) = max_a Q^k(u^k, a)``. After training each reading of the target (uniformly random
behaviour, the same transitions for all), this experiment measures, per state and per level
k ≥ 2, the gap ``|max_{a^{1:k-1}} V^k(s, a^{1:k-1}) − V^1(s)|``, and plots its distribution.
What to look for: ``chain`` (Definition 3 literally) closes the gap to zero at every state;
the readings that bootstrap every level from the next time step (``paper``, ``code``) leave
gaps of tens of reward units, growing with k, since nothing in their update ties one level to
the next at the same step.
"""

import itertools

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from _common import command_line, maze, random_transitions, save, show, states

import man

NAME = "chain_rule"


def gaps(agent, s) -> list[float]:
    """``|max_{a^{1:k-1}} V^k(s, a^{1:k-1}) − V^1(s)|`` for k = 2..n."""
    v1 = agent.q(s).max()
    out = []
    for k in range(2, agent.n + 1):
        best = max(agent.q(s, prefix).max() for prefix in itertools.product(*(range(K) for K in agent.nvec[: k - 1])))
        out.append(abs(best - v1))
    return out


def run(out, seed=0, quick=False):
    dims, size, gamma, alpha = 3, (3 if quick else 5), 0.9, 0.5
    budget = 30_000 if quick else 500_000
    env = maze(dims, size)
    stream = list(random_transitions(env, budget, np.random.default_rng(seed)))
    rows, per_state = [], {}
    for target in man.TARGETS:
        agent = man.TabularMAQ((3,) * dims, alpha, gamma, 0.0, target, seed)
        for transition in stream:
            agent.update(*transition)
        per_state[target] = np.array([gaps(agent, s) for s in states(env)])  # (S, n-1)
        for k in range(2, dims + 1):
            column = per_state[target][:, k - 2]
            rows.append({"target": target, "level": k, "mean_gap": float(column.mean()),
                         "max_gap": float(column.max()), "states": len(column)})
    plot(per_state, f"{dims}-D maze of size {size}, γ = {gamma}, {budget:,} uniform transitions", out, rows)
    show(f"Chain rule: |max V^k − V^1| per state after {budget:,} updates", rows)
    return rows


def plot(per_state, title, out, rows):
    fig, axes = plt.subplots(1, len(per_state), figsize=(12, 3.8), sharey=True)
    for ax, (target, gap) in zip(axes, per_state.items()):
        top = max(gap.max(), 1e-9)
        for k in range(gap.shape[1]):
            ax.hist(gap[:, k], bins=np.linspace(0, top, 25), alpha=0.6, label=f"k = {k + 2}")
        ax.set(title=f"target = {target}", xlabel="|max V^k − V^1| per state")
    axes[0].set_ylabel("states")
    axes[0].legend()
    fig.suptitle(f"Lemma 2, the chain rule: {title}")
    fig.tight_layout()
    save(out, NAME, rows, fig)


if __name__ == "__main__":
    command_line(__doc__, run)

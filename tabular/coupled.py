"""Where the enriched state matters: coupled sub-actions, with and without u^k = (s, a^{1:k-1}).

On the maze with ``max_moving=1`` a joint action may move one axis only; moving two ends the
episode with -10. Which axis moves must be decided together: the best a^2 depends on a^1.
Exact dynamic programming (value iteration on the flat MDP, 3^N joint actions) gives V* and
the optimal policy. Against it, each learner acts ε-greedily on its own tables, episode after
episode, for the same budget of updates:

- Multi-Action Q-learning with each reading of the target (``paper``, ``code``, ``chain``),
  whose table Q^k is indexed by the enriched state u^k;
- ``branch``: independent tables Q_k[s], one per sub-action, that never see the other
  sub-actions (``man.TabularBranch``, MAN without the enriched state);
- flat Q-learning over the joint actions.

The uncoupled maze (no limit: each axis's best move is independent of the others) is the
control. Plotted against updates: the greedy policy's mean shortfall from V* over every start
cell, ``mean_s V*(s) − V^greedy(s)`` (left; the discounted return of the greedy policy, which
the maze's determinism lets us follow exactly), and its success rate (right). What to look
for: on the uncoupled maze every learner solves it; on the coupled one, ``branch`` does not,
since n independent argmaxes each choose "move" and together move too many axes, while the
tables that see the earlier sub-actions (and flat Q-learning) solve it.
"""

import itertools

import numpy as np
from _common import (
    agents,
    command_line,
    episode,
    greedy_returns,
    learning_curves,
    maze,
    save,
    show,
    state,
    value_iteration,
)

import man

NAME = "coupled"
COUPLINGS = {"uncoupled": None, "one axis per step": 1}  # the maze's max_moving


class OptimalPolicy:
    """The greedy policy of Q* from value iteration: ``argmax_a r(s, a) + γ (1 − D) V*(s')``."""

    def __init__(self, env, gamma):
        self.env, self.gamma, self.v_star = env, gamma, value_iteration(env, gamma)
        self.joint = list(itertools.product(range(3), repeat=env.dims))

    def act(self, s, explore=False):
        def backup(a):
            self.env.position = np.array(s)
            _, r, terminated, _, _ = self.env.step(a)
            return r + (0.0 if terminated else self.gamma * self.v_star[state(self.env)])

        return max(self.joint, key=backup)


def score(agent, env, gamma, v_star) -> dict:
    returns = greedy_returns(agent, env, gamma)
    return {"shortfall": float(np.mean([v_star[s] - g for s, (g, _) in returns.items()])),
            "greedy_success": float(np.mean([won for _, won in returns.values()]))}


def run(out, seed=0, quick=False):
    dims, size, gamma, alpha, epsilon = 3, (3 if quick else 4), 0.9, 0.1, 0.2
    budget, points = (20_000, 5) if quick else (200_000, 20)
    rows = []
    for coupling, max_moving in COUPLINGS.items():
        env = maze(dims, size, max_moving=max_moving)
        optimal = OptimalPolicy(maze(dims, size, max_moving=max_moving), gamma)
        rows.append({"maze": coupling, "agent": "exact DP", "updates": 0,
                     **score(optimal, env, gamma, optimal.v_star)})
        learners = agents(dims, seed, alpha, gamma, epsilon)
        learners["branch"] = man.TabularBranch((3,) * dims, alpha, gamma, epsilon, seed)
        for name, agent in learners.items():
            env.reset(seed=seed)
            done = 0
            for point in range(1, points + 1):
                while done < budget * point // points:
                    done += episode(agent, env)[1]
                rows.append({"maze": coupling, "agent": name, "updates": done,
                             **score(agent, env, gamma, optimal.v_star)})
    plot(rows, f"{dims}-D maze of size {size}, γ = {gamma}, α = {alpha}, ε = {epsilon}", out)
    show(f"Coupled sub-actions: the greedy policy after {budget:,} updates (shortfall: mean V* − V^greedy)",
         [r for r in rows if r["agent"] == "exact DP" or r["updates"] >= budget])
    return rows


def plot(rows, title, out):
    fig = learning_curves([r for r in rows if r["agent"] != "exact DP"], "maze", "shortfall",
                          "mean V*(s) − V^greedy(s)",
                          "symlog", f"Coupled sub-actions: {title}")
    save(out, NAME, rows, fig)


if __name__ == "__main__":
    command_line(__doc__, run)

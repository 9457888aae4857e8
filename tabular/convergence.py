"""Convergence to Q*: which readings of the MAN target reach the optimal values?

Value iteration gives V* of the flat maze MDP (3^N joint actions, fixed target). Tabular
Multi-Action Q-learning with each reading of the target (Eq. update_final: ``paper``, ``code``;
Definition 3 with Eq. q_update_final: ``chain``) and flat Q-learning learn from the same
budget of updates, under two behaviours:

- uniform: one shared stream of transitions of the uniformly random policy from uniformly
  random states, so every learner sees exactly the same data;
- ε-greedy: each learner acts ε-greedily on its own tables, episode after episode.

Plotted against updates: ``max_s |V^1(s) − V*(s)|`` with ``V^1(s) = max_a Q^1(s, a)`` (left)
and the greedy success rate over every start cell (right). What to look for: ``chain`` is
Q-learning on the sequentialised MDP and its error falls to zero (machine precision), as flat
Q-learning's does. ``paper`` and ``code`` do not converge to V*: Q^1(s, a^1) is indexed by
a^1 alone, but its target r_t + γ V^2(u^2_{t+1}) depends on the later sub-actions a^2..a^n of
the transition, so the table learns their *average under the behaviour*, not their max. The
error stays at tens of reward units, larger under uniform behaviour than under ε-greedy, and
with a constant α the greedy policy keeps changing.
"""

import numpy as np
from _common import (
    agents,
    command_line,
    episode,
    greedy_success,
    learning_curves,
    max_error,
    maze,
    random_transitions,
    save,
    show,
    value_iteration,
)

NAME = "convergence"


def run(out, seed=0, quick=False):
    dims, size, gamma, alpha, epsilon = 2, (4 if quick else 6), 0.9, 0.5, 0.2
    budget, points = (20_000, 10) if quick else (300_000, 30)
    env = maze(dims, size)
    v_star = value_iteration(env, gamma)
    stream = list(random_transitions(maze(dims, size), budget, np.random.default_rng(seed)))
    rows = []
    for behaviour in ("uniform", "ε-greedy"):
        for name, agent in agents(dims, seed, alpha, gamma, epsilon).items():
            env.reset(seed=seed)
            done = 0
            for point in range(1, points + 1):
                goal = budget * point // points
                if behaviour == "uniform":  # the same transitions for every learner
                    for transition in stream[done:goal]:
                        agent.update(*transition)
                    done = goal
                else:  # the learner's own ε-greedy episodes
                    while done < goal:
                        done += episode(agent, env)[1]
                rows.append({"behaviour": behaviour, "agent": name, "updates": done,
                             "max_error": max_error(agent, v_star), "greedy_success": greedy_success(agent, env)})
    plot(rows, f"{dims}-D maze of size {size}, γ = {gamma}, α = {alpha}, ε = {epsilon}", out)
    show(f"Convergence to V* after {budget:,} updates (max V* = {max(v_star.values()):.1f})",
         rows[points - 1 :: points])
    return rows


def plot(rows, title, out):
    fig = learning_curves(rows, "behaviour", "max_error", "max |V¹(s) − V*(s)|", "log", f"Convergence to Q*: {title}")
    save(out, NAME, rows, fig)


if __name__ == "__main__":
    command_line(__doc__, run)

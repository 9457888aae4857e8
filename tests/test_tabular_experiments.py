"""tabular/: every experiment runs --quick and writes its files; value iteration and the
convergence claim are checked at sizes that run fast."""

import sys

import pytest
from typer.testing import CliRunner

import cli
import man

sys.path.insert(0, str(cli.TABULAR))
import _common  # noqa: E402  (tabular/_common.py)

GAMMA = 0.9


def test_value_iteration_matches_the_closed_form_on_a_1d_maze():
    """1-D, target at 0: from distance d the best is d − 1 steps of +1, then +100."""
    env = _common.maze(1, 8, target=(0,))
    v_star = _common.value_iteration(env, GAMMA)
    for (x,), v in v_star.items():
        expected = sum(GAMMA**i for i in range(x - 1)) + GAMMA ** (x - 1) * 100
        assert v == pytest.approx(expected, abs=1e-8)


def learn_uniform(agent, env, count, seed=0):
    import numpy as np

    for transition in _common.random_transitions(env, count, np.random.default_rng(seed)):
        agent.update(*transition)
    return agent


@pytest.mark.learning
def test_the_chain_reading_converges_to_v_star_on_a_2d_maze():
    """Measured over seeds 0–4 (bench/learning_spread.py): the largest error below 1e-6 every time."""
    env = _common.maze(2, 4)
    v_star = _common.value_iteration(env, GAMMA)
    agent = learn_uniform(man.TabularMAQ((3, 3), 0.5, GAMMA, 0.0, "chain"), env, 40_000)
    assert _common.max_error(agent, v_star) < 1e-3
    assert _common.greedy_success(agent, env) == 1.0


def paper_reading_fixed_point(env, gamma):
    """The fixed point of the paper reading's expected updates under the uniform behaviour,
    by dynamic programming on the maze's model (2-D). Q^2 learns
    ``r + γ (1 − D) V^1(s')``; Q^1 learns the same target averaged over the behaviour's a^2:
    ``mean_{a^2} [r + γ (1 − D) V^2(s', A^1(s'))]``, with A^1 the argmax of Q^1.
    Returns {state: max_a Q^1(state, a)}."""
    import itertools

    import numpy as np

    cells = _common.states(env)
    index = {s: i for i, s in enumerate(cells)}
    reward = np.zeros((len(cells), 3, 3))
    nxt = np.full((len(cells), 3, 3), len(cells))  # len(cells): terminal, value 0
    env.reset()
    for s in cells:
        for a1, a2 in itertools.product(range(3), repeat=2):
            env.position = np.array(s)
            _, reward[index[s], a1, a2], terminated, _, _ = env.step((a1, a2))
            if not terminated:
                nxt[index[s], a1, a2] = index[_common.state(env)]
    q1, q2 = np.zeros((len(cells) + 1, 3)), np.zeros((len(cells) + 1, 3, 3))  # the last row: terminal
    for _ in range(10_000):
        v1 = q1.max(axis=1)
        v2 = q2[np.arange(len(q2)), q1.argmax(axis=1)].max(axis=1)  # V^2(s, A^1(s))
        new_q1, new_q2 = (reward + gamma * v2[nxt]).mean(axis=2), reward + gamma * v1[nxt]
        moved = max(np.abs(new_q1 - q1[:-1]).max(), np.abs(new_q2 - q2[:-1]).max())
        q1[:-1], q2[:-1] = new_q1, new_q2
        if moved < 1e-10:
            break
    return {s: q1[index[s]].max() for s in cells}


@pytest.mark.learning
def test_the_paper_reading_under_uniform_behaviour_is_biased():
    """The reported bias: Q^1(s, a^1) averages over the behaviour's later sub-actions. The
    learned V^1 sits near the biased fixed point computed by dynamic programming above, far
    from V*. Measured over seeds 0–4 (bench/learning_spread.py; numpy only, the same on every
    kernel path): its mean distance to the fixed point 0.13 to 0.26 of the bias (seed 0: 4.8
    against a bias of 26), to V* 0.84 to 0.97."""
    import numpy as np

    env = _common.maze(2, 4)
    v_star = _common.value_iteration(env, GAMMA)
    biased = paper_reading_fixed_point(env, GAMMA)
    bias = np.mean([v_star[s] - biased[s] for s in v_star])
    assert bias > 10  # the fixed point itself is well below V*
    agent = learn_uniform(man.TabularMAQ((3, 3), 0.1, GAMMA, 0.0, "paper"), env, 40_000)
    learned = {s: agent.q(s).max() for s in v_star}
    assert np.mean([abs(learned[s] - biased[s]) for s in v_star]) < 0.35 * bias
    assert np.mean([abs(learned[s] - v_star[s]) for s in v_star]) > 0.7 * bias


@pytest.mark.parametrize("name", sorted(cli.tabular_experiments()))
def test_each_experiment_runs_quick_through_man_tabular(name, tmp_path):
    result = CliRunner().invoke(cli.app, ["tabular", name, "--quick", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert (tmp_path / f"{name}.png").stat().st_size > 10_000
    assert (tmp_path / f"{name}.csv").read_text().count("\n") >= 2


def test_man_tabular_lists_the_experiments_and_refuses_unknown_ones():
    listing = CliRunner().invoke(cli.app, ["tabular"])
    assert listing.exit_code == 0
    assert {"convergence", "chain_rule", "speed_vs_dims"} <= set(cli.tabular_experiments())
    assert all(name in listing.output for name in cli.tabular_experiments())
    result = CliRunner().invoke(cli.app, ["tabular", "nope"])
    assert result.exit_code == 2 and len(result.stderr.strip().splitlines()) == 1

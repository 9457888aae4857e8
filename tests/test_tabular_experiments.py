"""tabular/: every experiment runs --quick and writes its files; value iteration and the
convergence claim are checked at sizes that run fast."""

import sys
from pathlib import Path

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


def test_the_chain_reading_converges_to_v_star_on_a_2d_maze():
    env = _common.maze(2, 4)
    v_star = _common.value_iteration(env, GAMMA)
    agent = learn_uniform(man.TabularMAQ((3, 3), 0.5, GAMMA, 0.0, "chain"), env, 40_000)
    assert _common.max_error(agent, v_star) < 1e-3
    assert _common.greedy_success(agent, env) == 1.0


def test_the_paper_reading_under_uniform_behaviour_is_biased():
    """The reported bias: Q^1(s, a^1) averages over the behaviour's later sub-actions."""
    env = _common.maze(2, 4)
    v_star = _common.value_iteration(env, GAMMA)
    agent = learn_uniform(man.TabularMAQ((3, 3), 0.5, GAMMA, 0.0, "paper"), env, 40_000)
    assert _common.max_error(agent, v_star) > 1.0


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

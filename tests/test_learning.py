"""Learning tier: small mazes must be solved within a budget."""

import numpy as np
import pytest

import envs
import man


def run_tabular(agent, env, episodes):
    for _ in range(episodes):
        obs, _ = env.reset()
        done = False
        while not done:
            a = agent.act(tuple(obs))
            obs_next, r, terminated, truncated, _ = env.step(a)
            agent.update(tuple(obs), a, r, tuple(obs_next), terminated)
            obs, done = obs_next, terminated or truncated


def greedy_success(agent, env):
    obs, _ = env.reset()
    while True:
        obs, _, terminated, truncated, info = env.step(agent.act(tuple(obs), explore=False))
        if terminated or truncated:
            return info["is_success"]


@pytest.mark.parametrize("target", ["paper", "chain"])
def test_tabular_maq_solves_a_2d_maze(target):
    """Not the ``code`` reading: it bootstraps Q^1 from Q^2 at s_{t+1} with the transition's own
    a^1, which is not the greedy chain, and here it fails 4 seeds in 5 after 300 and 3000
    episodes (measured; the tabular/ experiments study why)."""
    env = envs.MazeEnv(2, size=6, max_steps=30, start=(0, 0), target=(5, 4))
    agent = man.TabularMAQ((3, 3), alpha=0.5, gamma=0.99, epsilon=0.2, target=target, seed=0)
    run_tabular(agent, env, 300)
    assert greedy_success(agent, env)


def test_flat_tabular_q_solves_a_2d_maze():
    env = envs.MazeEnv(2, size=6, max_steps=30, start=(0, 0), target=(5, 4))
    agent = man.TabularQ((3, 3), alpha=0.5, gamma=0.99, epsilon=0.2, seed=0)
    run_tabular(agent, env, 300)
    assert greedy_success(agent, env)


def test_untrained_tabular_agent_fails_the_maze():
    """The learning tests above can fail: with no training the greedy chain walks off."""
    env = envs.MazeEnv(2, size=6, max_steps=30, start=(0, 0), target=(5, 4))
    assert not greedy_success(man.TabularMAQ((3, 3)), env)


def test_deep_man_solves_a_small_2d_maze():
    """Random start and target on a 7 x 7 grid; greedy success over 100 held-out episodes.
    A budget of its own: lr 1e-3 learns this small maze within 6k steps, the default 1e-4
    (chosen for 30k steps on larger mazes) does not."""
    result = man.train(lambda: envs.MazeEnv(2, size=7, max_steps=20), agent="man", steps=6_000,
                       eval_every=0, eval_episodes=100, learning_starts=500, eps_decay_steps=3_000,
                       hidden=(64, 64), lr=1e-3, seed=0)
    assert result.final.success_rate >= 0.9, result.final


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["man", "dqn", "ddqn"])
def test_deep_agents_solve_the_paper_2d_maze(agent):
    """The paper's 20 x 20 maze with random start and target, the CLI's defaults."""
    result = man.train(lambda: envs.MazeEnv(2), agent=agent, steps=20_000, eval_every=0, seed=0)
    assert result.final.success_rate >= 0.9, result.final


@pytest.mark.slow
def test_branch_agent_solves_a_small_2d_maze():
    """The ablation without the enriched state: the 2-D maze's axes are independent, so
    independent heads suffice (measured: 0.87 after 6k steps, MAN 0.99)."""
    result = man.train(lambda: envs.MazeEnv(2, size=7, max_steps=20), agent="branch", steps=6_000,
                       eval_every=0, eval_episodes=100, learning_starts=500, eps_decay_steps=3_000,
                       hidden=(64, 64), lr=1e-3, seed=0)
    assert result.final.success_rate >= 0.8, result.final

"""Learning tier: small mazes must be solved within a budget."""

import dataclasses
import sys

import numpy as np
import pytest
import torch

import cli
import envs
import man

sys.path.insert(0, str(cli.TABULAR))
import _common  # noqa: E402  (tabular/_common.py: random transitions, greedy success from every cell)

pytestmark = pytest.mark.learning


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
    """1.0 if the greedy policy reaches the target from the env's start, else 0.0."""
    obs, _ = env.reset()
    while True:
        obs, _, terminated, truncated, info = env.step(agent.act(tuple(obs), explore=False))
        if terminated or truncated:
            return info["is_success"]


def tabular_2d(make_agent, seed=0):
    """300 ε-greedy episodes on a 6 x 6 maze from (0, 0) to (5, 4); the greedy success (0 or 1)."""
    env = envs.MazeEnv(2, size=6, max_steps=30, start=(0, 0), target=(5, 4))
    agent = make_agent(seed)
    run_tabular(agent, env, 300)
    return float(greedy_success(agent, env))


def tabular_maq(target):
    return lambda seed: man.TabularMAQ((3, 3), alpha=0.5, gamma=0.99, epsilon=0.2, target=target, seed=seed)


def tabular_q(seed):
    return man.TabularQ((3, 3), alpha=0.5, gamma=0.99, epsilon=0.2, seed=seed)


@pytest.mark.parametrize("target", ["paper", "chain"])
def test_tabular_maq_solves_a_2d_maze(target):
    """Not the ``code`` reading: it bootstraps Q^1 from Q^2 at s_{t+1} with the transition's own
    a^1, which is not the greedy chain, and here it fails 4 seeds in 5 after 300 and 3000
    episodes (measured; the tabular/ experiments study why). The paper and chain readings
    succeed at seeds 0–4 (bench/learning_spread.py; numpy only, every kernel path alike)."""
    assert tabular_2d(tabular_maq(target), seed=0) == 1.0


def test_flat_tabular_q_solves_a_2d_maze():
    """Succeeds at seeds 0–4 (bench/learning_spread.py)."""
    assert tabular_2d(tabular_q, seed=0) == 1.0


def learn_sparse_maze_from_random_transitions(agent, seed=0):
    """10k transitions of the uniform policy from uniform cells of a goal-only-reward 6 x 6 maze
    (+100 at the target (5, 4), −10 off the grid, 0 otherwise); the greedy success from every cell."""
    env = envs.MazeEnv(2, size=6, max_steps=30, target=(5, 4), reward="sparse")
    for transition in _common.random_transitions(env, 10_000, np.random.default_rng(seed)):
        agent.update(*transition)
    return _common.greedy_success(agent, env)


SPARSE_TABULAR = {"chain": lambda gamma: man.TabularMAQ((3, 3), 0.5, gamma, 0.0, "chain"),
                  "q": lambda gamma: man.TabularQ((3, 3), 0.5, gamma, 0.0)}


def test_tabular_learning_on_a_sparse_maze_needs_the_bootstrap():
    """With goal-only reward the myopic policy knows only the cells next to the target and the
    walls, so γ = 0 succeeds from few cells (measured over seeds 0–4: 0.14 every time; numpy
    only, the same on every kernel path); γ = 0.99 from every one. The
    chain reading and flat Q-learning are off-policy; the paper reading under this uniform
    behaviour is not (its bias, tabular/convergence.py) and is left out."""
    for make in SPARSE_TABULAR.values():
        assert learn_sparse_maze_from_random_transitions(make(0.99)) == 1.0
        assert learn_sparse_maze_from_random_transitions(make(0.0)) <= 0.3


SPARSE_TARGET = (2, 7)
# the 34 cells of the 10 x 10 grid that are 8 steps or more from the target
FAR = [(x, y) for x in range(10) for y in range(10) if abs(x - 2) + abs(y - 7) >= 8]


def deep_sparse_maze(target="paper", gamma=0.99, agent="man", seed=0) -> tuple[float, float]:
    """Random starts, a fixed target (2, 7) on a 10 x 10 grid, goal-only reward (+100 at the
    target, −10 off the grid), 6k steps. Returns the greedy success over 100 held-out episodes,
    and the mean over the cells of FAR of ``max_a Q^1(s, a)``: the value that only the bootstrap
    carries back (Q* is γ^7 x 100 = 93 there at γ 0.99, 0 at γ 0; 6k steps reach a part of it).
    Success alone cannot tell the two apart: what a myopic agent learns at the target's
    neighbours generalises, and from random starts γ = 0 succeeded 0.11 to 0.79 of the time
    over the seeds and kernel paths below."""
    def make(**start):
        return envs.MazeEnv(2, size=10, max_steps=30, target=SPARSE_TARGET, reward="sparse", **start)

    result = man.train(make, agent=agent, target=target, gamma=gamma, steps=6_000, eval_every=0, eval_episodes=100,
                       learning_starts=500, eps_decay_steps=3_000, hidden=(64, 64), lr=1e-3, seed=seed)
    net = result.agent.q_online
    s = torch.as_tensor(np.stack([make(start=cell).reset()[0] for cell in FAR]))
    with torch.no_grad():
        values = net(s, torch.zeros((len(FAR), 2), dtype=torch.long))[0].max(dim=-1).values  # V^1(s)
    return result.final.success_rate, float(values.mean())


@pytest.mark.parametrize("target", ["paper", "chain"])
def test_deep_man_needs_its_bootstrap_on_a_sparse_maze(target):
    """Measured over seeds 0–4 and four kernel paths (bench/learning_spread.py): success 1.00
    (paper) and 0.91 to 1.00 (chain); the far cells' value 5.6 to 15.7 (paper) and 1.9 to 3.3
    (chain, whose Q^1 learns from Q^2 of the same step)."""
    success, far_value = deep_sparse_maze(target)
    assert success >= 0.8 and far_value >= 1.0


def test_deep_man_without_bootstrapping_fails_the_sparse_maze():
    """The control: γ = 0 learns where the +100 is from the target's neighbours only, and the
    value of the far cells stays at 0: measured as above, −0.06 to 0.12 (its success from
    random starts: 0.11 to 0.79)."""
    _, far_value = deep_sparse_maze("paper", gamma=0.0)
    assert far_value <= 0.5


def small_2d_maze(agent="man", seed=0) -> man.Evaluation:
    """Random start and target on a 7 x 7 grid, 6k steps; 100 held-out episodes."""
    return man.train(lambda: envs.MazeEnv(2, size=7, max_steps=20), agent=agent, steps=6_000,
                     eval_every=0, eval_episodes=100, learning_starts=500, eps_decay_steps=3_000,
                     hidden=(64, 64), lr=1e-3, seed=seed).final


def test_deep_man_solves_a_small_2d_maze():
    """Greedy success over 100 held-out episodes. A budget of its own: lr 1e-3 learns this
    small maze within 6k steps, the default 1e-4 (chosen for 30k steps on larger mazes) does not.
    Measured over seeds 0–4 and four kernel paths (bench/learning_spread.py): 0.94 to 1.00."""
    final = small_2d_maze("man", seed=0)
    assert final.success_rate >= 0.85, final


def maze_3d(config: man.Config, obs: str, seed=0) -> man.Evaluation:
    """The paper's 3-D maze (20 cells per axis, random start and target), 16k steps."""
    settings = dataclasses.asdict(config)
    return man.train(lambda: envs.MazeEnv(3, obs=obs),
                     **{**settings, "steps": 16_000, "eval_every": 0, "seed": seed}).final


def test_the_maze_defaults_solve_a_3d_maze():
    """``man train maze --dims 3 --steps 16000``: γ 0.5 and the relative observation. Measured
    over seeds 0–4 and four kernel paths (bench/learning_spread.py): 0.93 to 0.99."""
    assert maze_3d(man.Config.maze(), "relative").success_rate >= 0.85


def test_the_papers_gamma_and_observation_do_not_solve_it_in_that_budget():
    """The control: γ 0.99 and (position, target), the general defaults; measured as above:
    0.13 to 0.59."""
    assert maze_3d(man.Config(), "paper").success_rate <= 0.75


def coupled(agent, max_moving, seed=0):
    """A 2-D maze of 5 x 5 cells, in which at most ``max_moving`` axes move per step (None: the
    paper's maze); MAN with the chain reading, or branch; 6k steps."""
    return man.train(lambda: envs.MazeEnv(2, size=5, max_steps=20, obs="relative", max_moving=max_moving),
                     agent=agent, target="chain", steps=6_000, eval_every=0, gamma=0.5, hidden=(64, 64), lr=1e-3,
                     learning_starts=500, eps_decay_steps=3_000, seed=seed).final.success_rate


def test_man_coordinates_coupled_sub_actions_that_independent_heads_cannot():
    """One axis per step: both heads of branch want to move, and together they move too many.
    Measured over seeds 0–4 and four kernel paths (bench/learning_spread.py): MAN 0.98 to
    1.00, branch 0.00 to 0.09 (MAN's paper reading, seed 0: 0.35)."""
    assert coupled("man", 1) >= 0.9
    assert coupled("branch", 1) <= 0.4


def test_on_the_uncoupled_maze_independent_heads_do_as_well():
    """The control: the same maze with no limit, where branch is as good as MAN or better.
    Measured over seeds 0–4 and four kernel paths (bench/learning_spread.py): branch 0.97 to
    1.00, MAN 0.84 to 1.00, branch − MAN −0.03 to 0.14 (on a 2-core AMD EPYC, seed 0: MAN 0.78)."""
    man_success, branch_success = coupled("man", None), coupled("branch", None)
    assert branch_success >= 0.85 and man_success >= 0.7 and branch_success >= man_success - 0.1


@pytest.mark.slow
@pytest.mark.parametrize("agent", ["man", "dqn", "ddqn"])
def test_deep_agents_solve_the_paper_2d_maze(agent):
    """The paper's 20 x 20 maze with random start and target, man.Config's general defaults
    (γ 0.99, the paper's observation)."""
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

"""The maze (Section V-A): spaces, every reward case, seeding."""

import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs

STAY, DOWN, UP = 1, 0, 2  # sub-action 0, 1, 2 moves an axis by -1, 0, +1


@pytest.mark.parametrize("dims", [1, 2, 3, 6, 10])
def test_check_env(dims):
    env = envs.MazeEnv(dims)
    check_env(env, skip_render_check=True)
    assert env.action_space.nvec.tolist() == [3] * dims
    assert env.observation_space.shape == (2 * dims,)


def test_registered_with_gymnasium():
    env = gym.make("man/Maze-v0", dims=4, size=7)
    assert env.unwrapped.dims == 4 and env.unwrapped.size == 7


def test_observation_is_position_and_target_scaled_to_minus_one_one():
    env = envs.MazeEnv(2, size=5, start=(0, 4), target=(2, 0))
    obs, info = env.reset(seed=0)
    assert obs.dtype == np.float32
    assert obs.tolist() == [-1.0, 1.0, 0.0, -1.0]
    assert info["is_success"] is False


def test_relative_observation_appends_target_minus_position():
    env = envs.MazeEnv(2, size=5, start=(0, 4), target=(2, 0), obs="relative")
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.shape == (6,)
    assert obs.tolist() == [-1.0, 1.0, 0.0, -1.0, 0.5, -1.0]  # (2 - 0) / 4, (0 - 4) / 4
    obs, *_ = env.step([UP, STAY])
    assert obs.tolist() == [-0.5, 1.0, 0.0, -1.0, 0.25, -1.0]
    with pytest.raises(ValueError, match="obs must be one of paper, relative"):
        envs.MazeEnv(2, obs="diff")


def test_distance_reward():
    env = envs.MazeEnv(2, size=10, start=(5, 5), target=(8, 1))
    env.reset(seed=0)
    _, r, terminated, truncated, info = env.step([UP, DOWN])  # both axes closer
    assert (r, terminated, truncated, info["is_success"]) == (2.0, False, False, False)
    _, r, *_ = env.step([DOWN, STAY])  # one axis away
    assert r == -1.0
    _, r, *_ = env.step([STAY, STAY])
    assert r == 0.0
    assert env.position.tolist() == [5, 4]


def test_sparse_reward_pays_only_the_target_and_the_walls():
    env = envs.MazeEnv(2, size=4, start=(1, 1), target=(2, 2), reward="sparse")
    env.reset(seed=0)
    _, r, terminated, *_ = env.step([DOWN, DOWN])  # two steps farther: no shaping
    assert (r, terminated, env.position.tolist()) == (0.0, False, [0, 0])
    _, r, terminated, *_ = env.step([UP, UP])
    assert (r, terminated) == (0.0, False)
    _, r, terminated, _, info = env.step([UP, UP])
    assert (r, terminated, info["is_success"]) == (100.0, True, True)
    env.reset(seed=0)
    env.position = np.array([0, 1])
    assert env.step([DOWN, STAY])[1:3] == (-10.0, True)
    with pytest.raises(ValueError, match="reward must be one of distance, sparse"):
        envs.MazeEnv(2, reward="goal")


def test_max_moving_refuses_a_joint_action_that_moves_too_many_axes():
    env = envs.MazeEnv(3, size=5, start=(2, 2, 2), target=(4, 0, 2), max_moving=2)
    env.reset(seed=0)
    _, r, terminated, _, info = env.step([UP, DOWN, STAY])  # two axes move: allowed
    assert (r, terminated, info["is_success"], env.position.tolist()) == (2.0, False, False, [3, 1, 2])
    _, r, terminated, truncated, info = env.step([UP, DOWN, UP])  # three: illegal, in place
    assert (r, terminated, truncated, info["is_success"],
            env.position.tolist()) == (-10.0, True, False, False, [3, 1, 2])
    env.reset(seed=0)
    env.position = np.array([3, 1, 2])
    _, r, terminated, _, info = env.step([UP, DOWN, STAY])  # the target in two moving axes
    assert (r, terminated, info["is_success"]) == (100.0, True, True)
    env.reset(seed=0)
    assert env.step([STAY, STAY, STAY])[1:3] == (0.0, False)
    free = envs.MazeEnv(3, size=5, start=(2, 2, 2), target=(4, 0, 0))  # no limit: all three move
    free.reset(seed=0)
    assert free.step([UP, DOWN, DOWN])[1:3] == (3.0, False)
    one = envs.MazeEnv(2, size=5, start=(2, 2), target=(4, 4), max_moving=1, reward="sparse")
    one.reset(seed=0)
    assert one.step([UP, UP])[1:3] == (-10.0, True)
    with pytest.raises(ValueError, match="max_moving must be at least 1"):
        envs.MazeEnv(2, max_moving=0)


def test_reaching_the_target():
    env = envs.MazeEnv(3, size=4, start=(1, 1, 1), target=(2, 1, 0))
    env.reset(seed=0)
    obs, r, terminated, truncated, info = env.step([UP, STAY, DOWN])
    assert (r, terminated, truncated, info["is_success"]) == (100.0, True, False, True)
    assert obs[:3].tolist() == obs[3:].tolist()


def test_leaving_the_grid_ends_the_episode_in_place():
    env = envs.MazeEnv(2, size=3, start=(0, 1), target=(2, 2))
    env.reset(seed=0)
    _, r, terminated, truncated, info = env.step([DOWN, UP])  # axis 0 would leave, axis 1 would not
    assert (r, terminated, truncated, info["is_success"]) == (-10.0, True, False, False)
    assert env.position.tolist() == [0, 1]


def test_truncated_at_max_steps():
    env = envs.MazeEnv(1, size=10, max_steps=3, start=(5,), target=(0,))
    env.reset(seed=0)
    flags = [env.step([STAY])[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]
    env.reset()
    assert env.step([STAY])[3] is False  # reset restarts the clock


def test_seeded_resets_are_reproducible_and_start_differs_from_target():
    a, b = envs.MazeEnv(3, size=3), envs.MazeEnv(3, size=3)
    first = [a.reset(seed=7)[0].tolist()] + [a.reset()[0].tolist() for _ in range(50)]
    second = [b.reset(seed=7)[0].tolist()] + [b.reset()[0].tolist() for _ in range(50)]
    assert first == second
    assert all(obs[:3] != obs[3:] for obs in first)
    assert len({tuple(obs) for obs in first}) > 10  # really drawn per episode
    assert a.reset(seed=8)[0].tolist() != first[0]


def test_bad_arguments_are_refused():
    for kwargs in ({"dims": 0}, {"size": 1}, {"max_steps": 0}, {"dims": 2, "start": (0, 20)},
                   {"dims": 2, "start": (1, 1), "target": (1, 1)}, {"dims": 2, "target": (1,)}):
        with pytest.raises(ValueError):
            envs.MazeEnv(**kwargs)
    env = envs.MazeEnv(2)
    env.reset(seed=0)
    with pytest.raises(ValueError):
        env.step([3, 1])


def test_pybullet_and_the_ale_print_no_start_up_banner():
    pytest.importorskip("pybullet")
    pytest.importorskip("ale_py")
    code = ("import gymnasium as gym, envs; gym.make('man/Stack-v0').reset(seed=0); "
            "envs.make_atari('Pong').reset(seed=0); print('made both')")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert (result.stdout, result.stderr) == ("made both\n", "")

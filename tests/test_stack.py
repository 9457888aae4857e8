"""Block stacking (Section V-B): the reward by hand, the simulated physics, pool, masks, seeding,
copies, rendering."""

import copy
import importlib.util
import pickle
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import envs

# each test that needs PyBullet skips alone where it is missing; the reward tests need none
needs_pybullet = pytest.mark.skipif(importlib.util.find_spec("pybullet") is None,
                                    reason="needs pybullet: pip install -e '.[stack]'")

ONE, WIDE, WIDE2, BIG = 0, 1, 2, 3  # the block types: 1x1, 3x1, 3x2, 3x3 (width x height)


def outline(**columns):
    """A 16-column outline, zero but for the columns given as c<index>=height."""
    heights = np.zeros(envs.STACK_COLUMNS)
    for name, height in columns.items():
        heights[int(name[1:])] = height
    return heights


def play(pool, actions):
    """A fresh env with this pool, after these actions; returns it and the last step."""
    env = envs.StackEnv()
    env.reset(seed=0, options={"pool": pool})
    for action in actions:
        last = env.step(action)
    return env, last


# ---- spaces and registration ---------------------------------------------------------------


@needs_pybullet
def test_check_env():
    check_env(envs.StackEnv(), skip_render_check=True)  # rendering is checked through gym.make
    env = gym.make("man/Stack-v0")  # with a spec: the checker also renders and closes twice
    check_env(env.unwrapped)
    assert env.action_space.nvec.tolist() == [4, 14]
    assert env.observation_space.shape == (20,) and env.observation_space.dtype == np.float32
    assert envs.ENVS["stack"] == "man/Stack-v0"
    assert env.metadata["episode_metrics"] == ("height", "bumpiness", "fell")
    env.close()


def test_importing_envs_does_not_import_pybullet():
    code = "import sys, envs; assert 'pybullet' not in sys.modules; envs.MazeEnv().reset(seed=0)"
    subprocess.run([sys.executable, "-c", code], check=True)


# ---- the reward, by hand --------------------------------------------------------------------


def test_block_columns_follow_the_authors_convention():
    assert envs.block_columns(ONE, 0) == [1] and envs.block_columns(ONE, 13) == [14]
    assert envs.block_columns(WIDE, 0) == [0, 1, 2] and envs.block_columns(BIG, 13) == [13, 14, 15]


def test_bumpiness_is_the_sum_of_neighbour_differences():
    assert envs.bumpiness([0, 1, 3, 3, 0]) == 6.0  # 1 + 2 + 0 + 3
    assert envs.bumpiness(np.zeros(16)) == 0.0


def test_reward_height_and_bumpiness_up():
    # a 1x1 on the empty floor at column 6: bumpiness 0 -> 2 (B = -0.3), the maximum height
    # 0 -> 1 (H = 1), on the floor (L = 0), no hole (O = 0): -0.3 - 1 = -1.3
    assert envs.stack_reward(outline(), outline(c6=1), [6]) == pytest.approx(-1.3)


def test_reward_flatter():
    # a 1x1 fills a one-deep hole at column 5 of a flat pile 1 high: bumpiness 2 -> 0 (B = +1),
    # the maximum stays 1 (H = 0), it lands on the floor (L = 0): +1
    before = np.ones(16)
    before[5] = 0
    assert envs.stack_reward(before, np.ones(16), [5]) == pytest.approx(1.0)


def test_reward_landing_on_a_block():
    # columns 0-2 at 2, 3-5 at 1: bumpiness |2-1| + |1-0| = 2. A 3x1 on columns 3-5 makes them 2:
    # bumpiness |2-2| + |2-0| = 2, unchanged (B = 0); the maximum stays 2 (H = 0); it rests on
    # blocks (L = 1), all three under it equally high (O = 0): -1
    before = outline(c0=2, c1=2, c2=2, c3=1, c4=1, c5=1)
    after = outline(c0=2, c1=2, c2=2, c3=2, c4=2, c5=2)
    assert envs.stack_reward(before, after, [3, 4, 5]) == pytest.approx(-1.0)


def test_reward_holes_under_a_wide_block():
    # 1x1s at columns 4 and 6, a 3x1 over 4-6 rests on them: bumpiness 4 -> 4 (B = 0), the
    # maximum 1 -> 2 (H = 1), on blocks (L = 1), column 5 lower than 1 (O = 0.7): -2.7
    assert envs.stack_reward(outline(c4=1, c6=1), outline(c4=2, c5=2, c6=2), [4, 5, 6]) == pytest.approx(-2.7)
    # columns 0, 1 (at 0 and 1) lower than column 2 (at 2) that the block rests on: O = 1.4;
    # bumpiness 1 + 1 + 2 = 4 -> 3 (B = +1), the maximum 2 -> 3 (H = 1), L = 1: 1 - 1 - 1 - 1.4
    assert envs.stack_reward(outline(c1=1, c2=2), outline(c0=3, c1=3, c2=3), [0, 1, 2]) == pytest.approx(-2.4)


def test_reward_ignores_float_noise_in_tenths():
    # 0.1 + 0.2 != 0.3 in floats; a bumpiness built from tenths must still count as unchanged
    before = outline(c0=0.1, c1=0.3)  # bumpiness 0.2 + 0.3 = 0.5
    after = outline(c0=0.1, c1=0.3, c2=0.2, c3=0.2)  # 0.2 + 0.1 + 0 + 0.2 = 0.5
    assert envs.stack_reward(before, after, [2]) == pytest.approx(0.0)


# ---- the physics ----------------------------------------------------------------------------


@needs_pybullet
def test_a_1x1_on_the_empty_floor_raises_its_column_to_one():
    env, (obs, reward, terminated, truncated, info) = play([ONE], [[ONE, 5]])
    assert info["heights"].tolist() == outline(c6=1).tolist()  # position 5 is column 6
    assert obs[:16].tolist() == pytest.approx(outline(c6=0.1).tolist())  # heights / 10
    assert reward == pytest.approx(-1.3)
    assert (info["fell"], info["toppled"], info["slid"], info["settled"]) == (0, False, False, True)
    env.close()


@needs_pybullet
def test_a_3x3_on_a_flat_floor_raises_three_columns_to_three():
    env, (_, _, _, _, info) = play([BIG], [[BIG, 4]])
    assert info["heights"].tolist() == outline(c4=3, c5=3, c6=3).tolist()
    env.close()


@needs_pybullet
def test_a_wide_block_bridging_a_gap_leaves_a_hole():
    env, (_, reward, _, _, info) = play([ONE, ONE, WIDE], [[ONE, 3], [ONE, 5], [WIDE, 4]])
    assert info["heights"].tolist() == outline(c4=2, c5=2, c6=2).tolist()  # it rests on both 1x1s
    assert reward == pytest.approx(-2.7)  # O counts the hole at column 5 (see the hand-computed case)
    assert not info["toppled"]
    env.close()


@needs_pybullet
def test_a_block_over_an_overhang_topples():
    # a 3x3 over columns 1-3 resting on a 1x1 at column 1 only: its centre (x = 2.5) is beyond
    # the support (x 1..2), so it tips over to the right instead of standing at height 4
    env, (_, _, _, _, info) = play([ONE, BIG], [[ONE, 0], [BIG, 1]])
    assert info["toppled"] and info["toppled_total"] == 1
    assert info["heights"].max() < 4
    env.close()


@needs_pybullet
def test_a_block_that_falls_off_the_table_is_removed_and_counted():
    # a 3x3 over columns 13-15 resting on a 1x1 at column 13 tips over the right edge
    env, (_, _, terminated, _, info) = play([ONE, BIG], [[ONE, 12], [BIG, 13]])
    assert info["fell"] == 1 and info["fell_total"] == 1
    assert len(env.blocks) == 1 and info["heights"].tolist() == outline(c13=1).tolist()
    assert terminated and info["episode_metrics"] == {"height": 1.0, "bumpiness": 2.0, "fell": 1.0}
    env.close()


# ---- pool, masks, episode end ---------------------------------------------------------------


@needs_pybullet
def test_pool_from_options_is_observed_and_masked():
    env = envs.StackEnv()
    obs, info = env.reset(seed=0, options={"pool": [BIG, BIG, ONE]})
    assert info["pool"].tolist() == [1, 0, 0, 2]
    assert obs[16:].tolist() == pytest.approx([0.1, 0.0, 0.0, 0.2])  # counts / max_blocks (10)
    types, positions = info["action_mask"]
    assert types.dtype == np.int8 and types.tolist() == [1, 0, 0, 1]
    assert positions.dtype == np.int8 and positions.tolist() == [1] * 14
    _, _, _, _, info = env.step([ONE, 0])
    assert info["action_mask"][0].tolist() == [0, 0, 0, 1]
    for pool in ([], [4], [0] * 11, [[0, 1]]):
        with pytest.raises(ValueError):
            env.reset(options={"pool": pool})
    env.close()


@needs_pybullet
def test_drawn_pools_are_7_to_10_blocks_of_every_type():
    env = envs.StackEnv()
    pools = [env.reset(seed=s)[1]["pool"] for s in range(60)]
    assert {int(pool.sum()) for pool in pools} == {7, 8, 9, 10}
    assert np.sum(pools, axis=0).min() > 0
    env.close()


@needs_pybullet
def test_the_episode_ends_when_the_pool_is_empty():
    env = envs.StackEnv()
    env.reset(seed=0, options={"pool": [WIDE, ONE]})
    _, _, terminated, truncated, info = env.step([WIDE, 2])
    assert (terminated, truncated) == (False, False) and "episode_metrics" not in info
    _, _, terminated, truncated, info = env.step([ONE, 10])
    assert (terminated, truncated) == (True, False)
    # columns 2-4 at 1, column 11 at 1: maximum 1, bumpiness 1 + 1 + 1 + 1
    assert info["episode_metrics"] == {"height": 1.0, "bumpiness": 4.0, "fell": 0.0}
    assert all(type(value) is float for value in info["episode_metrics"].values())
    env.close()


@needs_pybullet
def test_an_invalid_action_places_nothing_and_spamming_it_is_truncated():
    env = envs.StackEnv(max_steps=3)
    obs, info = env.reset(seed=0, options={"pool": [ONE]})
    for step in range(3):
        next_obs, reward, terminated, truncated, info = env.step([BIG, 4])  # no 3x3 in the pool
        assert reward == envs.StackEnv.INVALID_REWARD and info["invalid"]
        assert next_obs.tolist() == obs.tolist() and info["pool"].tolist() == [1, 0, 0, 0]
        assert (terminated, truncated) == (False, step == 2)
    assert info["episode_metrics"] == {"height": 0.0, "bumpiness": 0.0, "fell": 0.0} and env.blocks == []
    assert envs.StackEnv().max_steps == 20  # 2 x max_blocks by default


@needs_pybullet
def test_out_of_range_actions_are_refused():
    env = envs.StackEnv()
    env.reset(seed=0)
    for action in ([4, 0], [0, 14], [-1, 3], [1], [1, 2, 3]):
        with pytest.raises(ValueError):
            env.step(action)
    bad = ({"min_blocks": 0}, {"min_blocks": 5, "max_blocks": 4}, {"max_steps": 0}, {"render_mode": "human"})
    for kwargs in bad:
        with pytest.raises(ValueError):
            envs.StackEnv(**kwargs)
    env.close()


# ---- seeding and copies ---------------------------------------------------------------------


def rollout(env, actions_seed, steps):
    """``steps`` random valid actions (drawn from ``actions_seed``), across episodes."""
    rng = np.random.default_rng(actions_seed)
    record, info = [], env.unwrapped._info(**envs.StackEnv.NO_EVENTS)
    for _ in range(steps):
        block_type = int(rng.choice(np.flatnonzero(info["action_mask"][0])))
        obs, reward, terminated, truncated, info = env.step([block_type, int(rng.integers(14))])
        record.append((obs.tolist(), reward, terminated, env.unwrapped._world()))  # every block, exactly
        if terminated or truncated:
            obs, info = env.reset()
            record.append(obs.tolist())
    return record


@needs_pybullet
def test_same_seed_same_episodes():
    first, second = envs.StackEnv(), envs.StackEnv()
    first.reset(seed=3)
    second.reset(seed=3)
    assert rollout(first, 0, 25) == rollout(second, 0, 25)
    third = envs.StackEnv()
    third.reset(seed=4)
    assert rollout(third, 0, 25) != rollout(first, 0, 25)


@needs_pybullet
@pytest.mark.parametrize("duplicate", [copy.deepcopy, lambda env: pickle.loads(pickle.dumps(env))])
def test_a_copy_continues_exactly_as_the_original(duplicate):
    env = envs.StackEnv()
    env.reset(seed=5)
    rollout(env, 1, 4)  # a pile with blocks asleep on it
    twin = duplicate(env)
    assert twin._client != env._client
    assert rollout(twin, 2, 20) == rollout(env, 2, 20)  # across episode ends: the RNG came along
    env.close()
    twin.close()


@needs_pybullet
def test_a_gym_make_env_can_be_deep_copied():
    env = gym.make("man/Stack-v0")
    env.reset(seed=0)
    twin = copy.deepcopy(env)
    assert rollout(twin, 0, 5) == rollout(env, 0, 5)


# ---- rendering and closing ------------------------------------------------------------------


@needs_pybullet
def test_render_is_an_rgb_picture_of_the_pile():
    env = gym.make("man/Stack-v0", render_mode="rgb_array")
    env.reset(seed=0, options={"pool": [BIG, ONE]})
    empty = env.render()
    assert empty.shape == (240, 400, 3) and empty.dtype == np.uint8
    env.step([BIG, 6])
    assert (env.render() != empty).any()  # the block shows
    env.close()
    assert envs.StackEnv().render() is None  # no render_mode


@needs_pybullet
def test_close_twice_and_reset_after_close():
    env = envs.StackEnv()
    env.reset(seed=0)
    env.close()
    env.close()
    obs, info = env.reset(seed=0)
    assert obs.shape == (20,)
    env.close()


@needs_pybullet
def test_a_resumed_training_run_continues_exactly_as_the_uninterrupted_one():
    """Trainer.state_dict at step 60, through torch.save, into a fresh Trainer: the same episodes
    and weights at 150 as a run that checkpointed at step 60 and went on. (Pickling restarts the
    env's simulation from its numbers, the original's as well as the copy's, so the reference
    run must checkpoint at the same steps: a run's physics depends on where it checkpoints.)"""
    import io

    import torch

    import man

    config = dict(steps=150, learning_starts=40, eval_every=0, eval_episodes=2, hidden=(16,), checkpoint_every=60)
    # checkpoints at 60 and 120: the resumed run checkpoints at 120 as the uninterrupted one does

    def trainer():
        return man.Trainer(envs.StackEnv(), man.Config(**config), envs.StackEnv())

    def recorder(run, events):
        def record(event):  # as the CLI does: a Checkpoint event saves the trainer's state
            if isinstance(event, man.Checkpoint):
                run.state_dict()
            events.append(event)
        return record

    whole, whole_episodes = trainer(), []
    whole.run(recorder(whole, whole_episodes))
    first, saved = trainer(), io.BytesIO()
    first.run(stop=lambda: first.step == 60)
    torch.save(first.state_dict(), saved)
    saved.seek(0)
    second, episodes = trainer(), []
    second.load_state_dict(torch.load(saved, weights_only=True))
    second.run(recorder(second, episodes))
    after = [e for e in whole_episodes if isinstance(e, man.Episode) and e.step > 60]
    assert [e for e in episodes if isinstance(e, man.Episode)] == after and after
    for p, q in zip(whole.agent.q_online.parameters(), second.agent.q_online.parameters()):
        assert torch.equal(p, q)


@needs_pybullet
def test_man_train_stack_and_eval_save_images(tmp_path):
    """The CLI: eval.csv and summary.json carry the pile's metrics; --save-images writes each final pile."""
    import csv
    import json

    from typer.testing import CliRunner

    import cli

    runner, out = CliRunner(), tmp_path / "stack"
    result = runner.invoke(cli.app, ["train", "stack", "--agent", "dqn", "--steps", "60", "--learning-starts", "30",
                                     "--eval-episodes", "2", "--hidden", "8", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    summary = json.loads((out / "summary.json").read_text())
    assert {"mean_height", "mean_bumpiness", "mean_fell"} <= set(summary)
    rows = list(csv.DictReader((out / "eval.csv").open()))
    assert float(rows[-1]["mean_height"]) == summary["mean_height"] > 0
    result = runner.invoke(cli.app, ["eval", str(out), "--episodes", "2", "--save-images"])
    assert result.exit_code == 0, result.output
    images = sorted((out / "images").glob("*.png"))
    assert [p.name for p in images] == ["episode-000.png", "episode-001.png"]
    import matplotlib.image

    assert matplotlib.image.imread(images[0]).shape[:2] == (240, 400)
    maze = tmp_path / "maze"
    assert runner.invoke(cli.app,
                         ["train", "maze", "--steps", "20", "--eval-episodes", "1", "--out", str(maze),
                          "--quiet"]).exit_code == 0
    result = runner.invoke(cli.app, ["eval", str(maze), "--save-images"])
    assert result.exit_code == 2 and "does not render images" in result.output

"""Atari (Section V-C): the action map, the preprocessing, life loss, scores, pickling, frame replay."""

import copy
import csv
import dataclasses
import importlib.util
import io
import json
import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from test_replay import check_buffer  # tests/ is on the path

import envs
import man
from envs import make_atari, normalized_score
from man import FrameReplayBuffer

# each test that plays a game skips alone where ale-py or opencv is missing; the score tests need neither
needs_ale = pytest.mark.skipif(
    importlib.util.find_spec("ale_py") is None or importlib.util.find_spec("cv2") is None,
    reason="needs ale-py and opencv: pip install -e '.[atari]'")

LIVES_GAME = "Frostbite"  # a Table I game with 4 lives, over in ~500 random steps, rewards of 10


def random_actions(seed, count):
    return np.random.default_rng(seed).integers([9, 2], size=(count, 2))


# -- the env ----------------------------------------------------------------------------------


def test_importing_loads_neither_ale_py_nor_opencv():
    code = "import sys, envs, man; print('ale_py' in sys.modules, 'cv2' in sys.modules)"
    root = Path(__file__).resolve().parent.parent
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=root)
    assert out.stdout.split() == ["False", "False"]


@needs_ale
def test_joystick_fire_maps_the_18_combinations_to_their_ale_actions():
    env = make_atari("Boxing")
    meanings = env.unwrapped.get_action_meanings()
    assert len(meanings) == 18 and env.action_space == gym.spaces.MultiDiscrete([9, 2])
    indices = set()
    for d, direction in enumerate(envs.JOYSTICK):
        for fire in (0, 1):
            index = env.action(np.array([d, fire]))
            expected = ("" if d == 0 else direction) + ("FIRE" if fire else "")
            assert meanings[index] == (expected or "NOOP"), (d, fire)
            indices.add(index)
    assert indices == set(range(18))


@needs_ale
def test_registered_with_gymnasium_and_bad_names_list_the_valid_ones():
    env = gym.make("man/Atari-v0", game="Boxing", training=False)
    assert env.observation_space == gym.spaces.Box(0, 255, (4, 84, 84), np.uint8)
    assert env.action_space == gym.spaces.MultiDiscrete([9, 2])
    for game in envs.ATARI_GAMES:  # every Table I game is an ALE game
        assert game in envs.atari_game_names()
    with pytest.raises(ValueError, match="unknown Atari game 'boxing'.*Boxing.*Seaquest"):
        make_atari("boxing")


@needs_ale
def test_preprocessing_is_deepmind_frame_for_frame():
    import cv2

    """Replays the env's actions on a bare emulator and preprocesses by hand: the no-op start
    from the env's RNG, 4 frames per action, the max of the last two, grayscale, 84x84."""
    env = make_atari("Seaquest", training=False)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (4, 84, 84) and obs.dtype == np.uint8
    assert all(np.array_equal(frame, obs[-1]) for frame in obs)  # reset padding: the first frame
    from ale_py.env import AtariEnv

    bare = AtariEnv("seaquest", frameskip=1, repeat_action_probability=0.0, full_action_space=True)
    bare.reset(seed=3)
    noops = int(bare.np_random.integers(1, 31))
    for _ in range(noops):
        bare.step(0)
    assert env.unwrapped.ale.getEpisodeFrameNumber() == noops
    assert env.unwrapped.ale.getFloat("repeat_action_probability") == 0.0  # no sticky actions
    for t, a in enumerate(random_actions(0, 50)):
        previous = obs
        obs, *_ = env.step(a)
        screens = []
        for _ in range(4):
            bare.step(env.action(a))
            screens.append(bare.ale.getScreenGrayscale())
        pooled = np.maximum(screens[-2], screens[-1])
        assert np.array_equal(obs[-1], cv2.resize(pooled, (84, 84), interpolation=cv2.INTER_AREA)), t
        assert np.array_equal(obs[:-1], previous[1:])  # the stack shifts by one frame
    assert env.unwrapped.ale.getEpisodeFrameNumber() == noops + 4 * 50


@needs_ale
def test_no_op_starts_differ_between_seeds():
    env = make_atari("Boxing")
    starts = set()
    for seed in range(5):
        env.reset(seed=seed)
        starts.add(env.unwrapped.ale.getEpisodeFrameNumber())
    assert len(starts) > 1 and min(starts) >= 1 and max(starts) <= 30
    env = make_atari("Boxing", noop_max=0)
    env.reset(seed=0)
    assert env.unwrapped.ale.getEpisodeFrameNumber() == 0


def play(env, actions):
    """Step through ``actions``, resetting when an episode ends; returns one dict per step."""
    steps = []
    for a in actions:
        obs, reward, terminated, truncated, info = env.step(a)
        steps.append({"obs": obs, "reward": reward, "terminated": terminated, "truncated": truncated,
                      "info": info, "lives": env.unwrapped.ale.lives(),
                      "frame": env.unwrapped.ale.getEpisodeFrameNumber()})
        if terminated or truncated:
            env.reset()
    return steps


@needs_ale
def test_training_env_ends_episodes_at_a_lost_life_and_goes_on_with_the_game():
    env = make_atari(LIVES_GAME, training=True)
    _, info = env.reset(seed=0)
    assert info["lives"] == 4
    # it says that it clips, for whoever shows its returns (the evaluation env does not clip)
    assert env.metadata["clipped_reward"] and "clipped_reward" not in make_atari(LIVES_GAME, training=False).metadata
    for a in random_actions(1, 5_000):
        obs, reward, terminated, truncated, info = env.step(a)
        assert -1.0 <= reward <= 1.0
        if terminated:
            break
    assert info["lives"] == 3 and "episode_metrics" not in info  # a life lost, not the game
    frame_number = env.unwrapped.ale.getEpisodeFrameNumber()
    obs, _ = env.reset()
    assert env.unwrapped.ale.lives() == 3  # the same game, not a new one with 4 lives
    assert env.unwrapped.ale.getEpisodeFrameNumber() == frame_number + 4  # one no-op step on
    assert all(np.array_equal(frame, obs[-1]) for frame in obs)  # a fresh stack for the new life


@needs_ale
def test_training_env_plays_the_same_game_as_the_evaluation_env():
    """Same seed, and the evaluation env given the training env's actions plus a no-op where
    the training env went on after a lost life: one game, frame for frame. The training env
    clips and ends an episode per life; both report the same unclipped game score."""
    train_env, eval_env = make_atari(LIVES_GAME, training=True), make_atari(LIVES_GAME, training=False)
    train_env.reset(seed=5)
    eval_env.reset(seed=5)
    train, replayed, index = [], [], []  # index[t]: training step t's place in replayed
    for a in random_actions(2, 5_000):
        train.append(play(train_env, [a])[0])
        index.append(len(replayed))
        replayed.append(a)
        if "episode_metrics" in train[-1]["info"]:
            break
        if train[-1]["terminated"]:  # a life lost: the training env's reset took a no-op step
            replayed.append(np.array([0, 0]))
    evaluation = play(eval_env, replayed)
    assert [step["lives"] for step in train if step["terminated"]] == [3, 2, 1, 0]
    assert not any(step["terminated"] for step in evaluation[:-1])  # the whole game is one episode
    assert evaluation[-1]["terminated"] and evaluation[-1]["lives"] == 0
    for step, i in zip(train, index):
        assert np.array_equal(step["obs"][-1], evaluation[i]["obs"][-1])
        assert step["reward"] == np.clip(evaluation[i]["reward"], -1, 1)
    raw = [step["reward"] for step in evaluation]
    assert max(raw) > 1  # Frostbite scores 10 a floe: the clipping shows
    score = train[-1]["info"]["episode_metrics"]["score"]
    assert isinstance(score, float) and score == sum(raw) > 0
    assert evaluation[-1]["info"]["episode_metrics"] == {"score": score,
                                                         "normalized_score": normalized_score(LIVES_GAME, score)}
    assert train_env.metadata["episode_metrics"] == ("score", "normalized_score")  # the columns man train logs


@needs_ale
def test_env_pickles_and_continues_identically():
    for training in (True, False):
        env = gym.make("man/Atari-v0", game=LIVES_GAME, training=training)
        env.reset(seed=0)
        play(env, random_actions(3, 150))
        restored, copied = pickle.loads(pickle.dumps(env)), copy.deepcopy(env)
        assert restored.spec.id == "man/Atari-v0" and restored.spec.kwargs["game"] == LIVES_GAME
        actions = random_actions(4, 600)  # past lost lives and a game over: resets and no-op starts
        expected = play(env, actions)
        assert sum(step["terminated"] for step in expected) >= (3 if training else 1)
        for other in (restored, copied):
            steps = play(other, actions)
            for step, want in zip(steps, expected):
                assert np.array_equal(step["obs"], want["obs"])
                assert {k: v for k, v in step.items() if k != "obs"} == {k: v for k, v in want.items() if k != "obs"}


# -- the scores -------------------------------------------------------------------------------


def test_normalized_score_reproduces_table_one():
    # Table I: DQN on Boxing 1707.86 %, van Hasselt et al.'s score 71.8
    assert round(envs.ATARI_SCORES["Boxing"][0] + 17.0786 * 4.2, 1) == 71.8
    assert normalized_score("Boxing", 71.8) == pytest.approx(17.0786, abs=0.05 / 4.2)  # 71.8 ± 0.05
    assert normalized_score("Boxing", 0.1) == 0.0 and normalized_score("Boxing", 4.3) == pytest.approx(1.0)
    assert normalized_score("Tennis", -8.9) == pytest.approx(1.0)  # negative scores
    with pytest.raises(ValueError, match="Boxing"):
        normalized_score("Pong", 0)


def test_table_one_transcription_matches_its_mean_and_median_rows():
    assert set(envs.PAPER_TABLE_I) == set(envs.ATARI_SCORES)
    for agent in ("dqn", "ddqn", "man"):
        column = [row[agent] for row in envs.PAPER_TABLE_I.values()]
        assert np.median(column) == pytest.approx(envs.PAPER_TABLE_I_MEDIAN[agent], abs=0.05)
        # the paper's own MAN mean, 397.7 %, is 0.3 below the mean of its column (398.0 %)
        tolerance = 0.35 if agent == "man" else 0.05
        assert np.mean(column) == pytest.approx(envs.PAPER_TABLE_I_MEAN[agent], abs=tolerance)


# -- the frame replay buffer ------------------------------------------------------------------


def record_atari(steps):
    env = make_atari(LIVES_GAME, training=True)
    s, _ = env.reset(seed=0)
    record = []
    for a in random_actions(5, steps):
        s_next, _, terminated, truncated, _ = env.step(a)
        record.append((s, a, s_next, float(terminated)))
        s = s_next
        if terminated or truncated:
            s, _ = env.reset()
    return record


@needs_ale
def test_frame_buffer_gives_back_the_real_env_stacks_across_episodes_and_wrap_around():
    record = record_atari(700)
    starts = 1 + sum(terminated for *_, terminated in record[:-1])
    assert starts >= 4  # lost lives and a game over, each a new stack
    buffer = FrameReplayBuffer(300)
    for t, (s, a, s_next, terminated) in enumerate(record):
        buffer.add(s, a, t, s_next, terminated)
        if t in (150, 299, 450, 699):  # before, at and after the wrap-around
            check_buffer(buffer, record[: t + 1])
    # full, but some of the oldest transitions' frames are gone: at most one per episode start
    assert 300 - starts <= buffer.size < 300
    batch = buffer.sample(32, np.random.default_rng(0))
    assert batch.s.shape == batch.s_next.shape == (32, 4, 84, 84) and batch.s.dtype == np.uint8
    assert batch.a.shape == (32, 2) and batch.a.dtype == np.int64
    assert batch.r.dtype == batch.terminated.dtype == np.float32
    # the frames written: one per transition and one per episode start (the reset padding)
    assert buffer.frames_added == len(record) + starts


@needs_ale
def test_frame_buffer_state_dict_round_trip_continues_identically():
    record = record_atari(250)
    original = FrameReplayBuffer(100)
    for t, (s, a, s_next, terminated) in enumerate(record[:200]):
        original.add(s, a, t, s_next, terminated)
    state = original.state_dict()
    assert all(isinstance(v, (torch.Tensor, int)) for v in state.values())
    saved = io.BytesIO()
    torch.save(state, saved)  # as a checkpoint holds it
    saved.seek(0)
    restored = FrameReplayBuffer(100)
    restored.load_state_dict(torch.load(saved, weights_only=True))
    for t, (s, a, s_next, terminated) in enumerate(record[200:], start=200):
        original.add(s, a, t, s_next, terminated)
        restored.add(s.copy(), a, t, s_next, terminated)  # a resumed run hands in a copy of s
    assert restored.frames_added == original.frames_added and restored.size == original.size
    check_buffer(restored, record)
    one, two = original.sample(64, np.random.default_rng(1)), restored.sample(64, np.random.default_rng(1))
    assert all(np.array_equal(x, y) for x, y in zip(one, two))
    with pytest.raises(ValueError, match="capacity"):
        FrameReplayBuffer(50).load_state_dict(state)


# -- man train atari and man report -------------------------------------------------------------


@needs_ale
def test_a_short_atari_run_through_the_cli_and_its_table_i_row(tmp_path):
    from typer.testing import CliRunner

    import cli

    out = tmp_path / "boxing"
    runner = CliRunner()
    result = runner.invoke(cli.app, ["train", "atari", "--game", "Boxing", "--steps", "300", "--learning-starts", "100",
                                     "--buffer-size", "1000", "--eval-episodes", "1", "--hidden", "16",
                                     "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    assert config["env_kwargs"] == {"game": "Boxing"}
    given = {"steps": 300, "learning_starts": 100, "buffer_size": 1000, "eval_episodes": 1, "hidden": [16]}
    for field in dataclasses.fields(man.Config):  # every other field is Config.atari()'s
        expected = given.get(field.name, getattr(man.Config.atari(), field.name))
        assert config[field.name] == expected, field.name
    assert config["adam_eps"] == 1.5e-4 and config["eval_epsilon"] == 0.05 and config["train_every"] == 4
    summary = json.loads((out / "summary.json").read_text())
    assert summary["mean_normalized_score"] == pytest.approx(normalized_score("Boxing", summary["mean_score"]))
    assert summary["mean_return"] == summary["mean_score"]  # evaluation plays with raw rewards
    assert config["eval_env_kwargs"] == {"game": "Boxing", "training": False, "max_episode_frames": 18_000}
    header = (out / "eval.csv").read_text().splitlines()[0].split(",")
    assert header[-2:] == ["mean_score", "mean_normalized_score"]
    assert (out / "best.pt").is_file() and summary["best_step"] == 300  # one evaluation: the final one
    assert not (out / "checkpoint.pt").exists()  # dropped at the end: it holds the replay memory
    csv_out = tmp_path / "table.csv"
    result = runner.invoke(cli.app, ["report", str(out), "--policy", "final", "--episodes", "2", "--csv", str(csv_out)])
    assert result.exit_code == 0, result.output
    assert "the final weights (model.pt), 2 fresh episodes each" in " ".join(result.output.split())
    rows = list(csv.reader(csv_out.open()))
    assert rows[0] == ["game", "paper DQN", "paper DDQN", "paper MAN", "ours MAN", "our_agent_steps"]
    assert rows[1][:4] == ["Boxing", "1707.86", "1942.86", "2239.29"]
    kept = json.loads((out / "report-final.json").read_text())  # Table I's protocol, as scored
    assert kept["protocol"]["episodes"] == 2 and kept["protocol"]["epsilon"] == 0.05
    assert kept["protocol"]["eval_env_kwargs"]["max_episode_frames"] == 18_000
    assert float(rows[1][4]) == pytest.approx(100 * normalized_score("Boxing", kept["mean_score"]))
    assert rows[1][5] == "MAN: 300 (short run)"
    other = tmp_path / "boxing-lr"  # a setting of its own gets a column of its own
    result = runner.invoke(cli.app, ["train", "atari", "--game", "Boxing", "--steps", "200", "--learning-starts", "100",
                                     "--buffer-size", "1000", "--eval-episodes", "1", "--hidden", "16", "--lr", "1e-3",
                                     "--out", str(other), "--quiet"])
    assert result.exit_code == 0, result.output
    result = runner.invoke(cli.app, ["report", str(out), str(other), "--episodes", "1", "--csv", str(csv_out)])
    assert result.exit_code == 0, result.output
    assert list(csv.reader(csv_out.open()))[0][4:6] == ["ours MAN lr 0.001", "ours MAN lr 6.25e-05"]
    maze = tmp_path / "maze"
    assert runner.invoke(cli.app,
                         ["train", "maze", "--steps", "50", "--eval-episodes", "1", "--out", str(maze),
                          "--quiet"]).exit_code == 0
    result = runner.invoke(cli.app, ["report", str(maze)])
    assert result.exit_code == 2 and "not a run of one of Table I's games" in result.output


@needs_ale
def test_evaluation_episodes_end_after_five_minutes_of_emulator_time():
    """Table I's protocol: 18,000 frames at most. Tennis never ends if the player never serves."""
    from harness.environments import eval_env_kwargs, make_env

    env = make_env("man/Atari-v0", eval_env_kwargs("atari", {"game": "Tennis"}))
    env.reset(seed=0)
    for step in range(1, 5_000):
        _, _, terminated, truncated, info = env.step([0, 0])
        if terminated or truncated:
            break
    assert (terminated, truncated) == (False, True)
    assert 18_000 - 30 <= 4 * step <= 18_000  # 4 frames per agent step, after up to 30 no-ops
    assert "score" in info["episode_metrics"]


@needs_ale
def test_a_resumed_atari_run_continues_exactly_as_the_uninterrupted_one():
    """Trainer.state_dict at step 60 through torch.save into a fresh Trainer: at step 140 the same
    weights, replay memory and observation as the run that went straight on (lives are lost on
    the way: Frostbite)."""
    config = man.Config.atari(steps=10_000, learning_starts=40, buffer_size=500, hidden=(8,), eval_every=0,
                              eps_decay_steps=100)

    def trainer():
        return man.Trainer(make_atari(LIVES_GAME), config, make_atari(LIVES_GAME, training=False))

    whole = trainer()
    whole.run(stop=lambda: whole.step == 140)
    first, saved = trainer(), io.BytesIO()
    first.run(stop=lambda: first.step == 60)
    torch.save(first.state_dict(), saved)
    saved.seek(0)
    second = trainer()
    second.load_state_dict(torch.load(saved, weights_only=True))
    second.run(stop=lambda: second.step == 140)
    assert second.episode == whole.episode > 0
    assert np.array_equal(second.obs, whole.obs)
    for p, q in zip(whole.agent.q_online.parameters(), second.agent.q_online.parameters()):
        assert torch.equal(p, q)
    one, two = whole.buffer.sample(32, np.random.default_rng(0)), second.buffer.sample(32, np.random.default_rng(0))
    assert all(np.array_equal(x, y) for x, y in zip(one[:5], two[:5]))

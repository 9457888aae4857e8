"""Box action spaces discretised (envs.Discretize), pickled by replay (envs.Replayed), and
``man train ENV --bins K``: the mapping by hand, the errors, resume, compare and a learning test."""

import copy
import csv
import importlib.util
import json
import pickle
import subprocess
import sys
import time
from fractions import Fraction
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import cli
import envs
import man

runner = CliRunner()
needs_locomotion = pytest.mark.skipif(importlib.util.find_spec(envs.LOCOMOTION_PACKAGE) is None,
                                      reason="needs the locomotion extra (pybullet-envs-gymnasium)")


def man_(*args):
    return runner.invoke(cli.app, [str(a) for a in args])


class Still(gym.Env):
    """An env that only records the Box action it is given."""

    def __init__(self, low, high, shape=None):
        self.action_space = gym.spaces.Box(np.asarray(low, np.float32), np.asarray(high, np.float32), shape)
        self.observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
        self.last = None

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.last = action
        return np.zeros(1, np.float32), 0.0, False, False, {}


@pytest.mark.parametrize("bins", [2, 3, 5, 7])
def test_every_index_maps_to_its_evenly_spaced_value_ends_included(bins):
    low, high = [-1.0, 0.0, -2.5, 0.1], [1.0, 3.0, 7.25, 0.2]
    env = envs.Discretize(Still(low, high), bins)
    assert env.action_space == gym.spaces.MultiDiscrete([bins] * 4)
    env.reset(seed=0)
    for k in range(4):
        for i in range(bins):
            a = np.zeros(4, np.int64)
            a[k] = i
            env.step(a)
            # low + i (high − low) / (K − 1), exactly, then rounded once to the Box's float32
            exact = Fraction(low[k]) + i * (Fraction(high[k]) - Fraction(low[k])) / (bins - 1)
            assert env.unwrapped.last[k] == np.float32(float(exact)), (k, i)
            assert env.unwrapped.last.dtype == np.float32
    assert env.values[:, 0].tolist() == np.float32(low).tolist()  # the ends are the bounds themselves
    assert env.values[:, -1].tolist() == np.float32(high).tolist()


def test_each_sub_action_sets_its_own_dimension_of_a_box_of_any_shape():
    env = envs.Discretize(Still(-np.ones((2, 2)), [[1, 2], [3, 4]]), 3)  # a (2, 2) Box: 4 sub-actions, flat order
    env.reset(seed=0)
    env.step([2, 0, 1, 2])
    assert env.unwrapped.last.tolist() == [[1.0, -1.0], [1.0, 4.0]]


@pytest.mark.parametrize("make, message", [
    (lambda: envs.Discretize(gym.make("CartPole-v1"), 5), "Box"),
    (lambda: envs.Discretize(Still([-1], [1]), 1), "at least 2"),
    (lambda: envs.Discretize(Still([-np.inf], [1]), 5), "unbounded"),
])
def test_what_cannot_be_discretised_is_refused(make, message):
    with pytest.raises(ValueError, match=message):
        make()


def locomotion(env="HalfCheetahBulletEnv-v0", bins=5):
    return envs.make_discretized(env, bins)


def play(env, actions):
    return [env.step(a) for a in actions]


@needs_locomotion
def test_a_locomotion_env_pickles_by_replay_and_continues_step_for_step():
    """Several episodes in (Hopper falls within tens of steps under random actions), mid-episode:
    the unpickled copy and a deep copy then give the same observations and rewards, bit for bit."""
    env = locomotion("HopperBulletEnv-v0")
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    episodes = 0
    while episodes < 3:
        *_, terminated, truncated, _ = env.step(rng.integers(5, size=3))
        if terminated or truncated:
            env.reset()
            episodes += 1
    play(env, rng.integers(5, size=(4, 3)))
    copies = [pickle.loads(pickle.dumps(env)), copy.deepcopy(env)]
    actions = rng.integers(5, size=(30, 3))
    original = play(env, actions)
    for twin in copies:
        again = play(twin, actions)
        assert all(np.array_equal(a[0], b[0]) and a[1:4] == b[1:4] for a, b in zip(original, again))


@needs_locomotion
def test_an_episode_of_a_seed_is_the_same_in_a_new_env_and_an_old_one():
    """PyBullet's first reset loads the robot and made a first episode unlike later ones (envs.WarmStart)."""
    actions = np.random.default_rng(0).integers(5, size=(40, 3))

    def episode(env, seed=7):
        env.reset(seed=seed)
        return [step[:2] for step in play(env, actions)]

    old = locomotion("HopperBulletEnv-v0")
    episode(old, seed=1)
    again = episode(old)
    assert all(np.array_equal(a[0], b[0]) and a[1] == b[1] for a,
               b in zip(episode(locomotion("HopperBulletEnv-v0")), again))


@needs_locomotion
def test_a_stacking_env_in_the_same_process_changes_no_locomotion_episode():
    """Bullet's contact-breaking threshold is one global of the process; StackEnv sets its own."""
    actions = np.random.default_rng(1).integers(5, size=(300, 6))

    def episode():
        env = locomotion()
        env.reset(seed=0)
        return np.stack([step[0] for step in play(env, actions)])

    before = episode()
    stack = envs.StackEnv()
    stack.reset(seed=0)
    assert np.array_equal(episode(), before)


@needs_locomotion
def test_man_train_a_box_env_with_bins_and_its_errors(tmp_path):
    out = tmp_path / "hop"
    result = man_("train", "HopperBulletEnv-v0", "--bins", 3, "--steps", 300, "--learning-starts", 100,
                  "--eval-every", 150, "--eval-steps", 0, "--eval-episodes", 2, "--hidden", 16, "--out", out, "--quiet")
    assert result.exit_code == 0, result.output
    config = json.loads((out / "config.json").read_text())
    assert config["env_id"] == "man/Discretized-v0" and config["env_kwargs"] == {"env": "HopperBulletEnv-v0", "bins": 3}
    defaults = man.Config.locomotion()  # what the run takes from --bins where nothing else is typed
    assert (config["batch_size"], config["target_update_every"], config["eval_epsilon"]) == (
        defaults.batch_size, defaults.target_update_every, defaults.eval_epsilon)
    assert "greedy success" not in result.output and "argv" not in result.output  # no success, no PyBullet noise
    trained = cli.load(out)
    assert trained.env.action_space == gym.spaces.MultiDiscrete([3, 3, 3])
    summary = json.loads((out / "summary.json").read_text())
    final = man.evaluate(trained.agent, trained.env, 2, trained.config.eval_seed, trained.config.eval_epsilon)
    assert final.mean_return == summary["mean_return"] and summary["success_rate"] is None
    errors = {
        "a Box env without --bins": (["HopperBulletEnv-v0"], "add --bins K"),
        "--bins on the maze": (["maze", "--bins", 5], "--bins discretises a Box action space"),
        "--bins on a discrete gymnasium env": (["CartPole-v1", "--bins", 5], "Box"),
        "--bins 1": (["HopperBulletEnv-v0", "--bins", 1], "--bins"),
    }
    for name, (args, message) in errors.items():
        result = man_("train", *args, "--steps", 10, "--out", tmp_path / "bad")
        lines = result.stderr.strip().splitlines()
        assert result.exit_code == 2 and len(lines) == 1 and message in lines[0], (name, result.stderr)
        assert not (tmp_path / "bad").exists()


@needs_locomotion
def test_without_the_locomotion_extra_the_error_names_its_pip_command(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, envs.LOCOMOTION_PACKAGE, None)  # import fails, as if not installed
    envs.register("HalfCheetahBulletEnv-v0")
    for name in [name for name in gym.registry if name.endswith("BulletEnv-v0")]:  # unregistered, as in a fresh process
        monkeypatch.delitem(gym.registry, name)
    result = man_("train", "HalfCheetahBulletEnv-v0", "--bins", 5, "--steps", 10, "--out", tmp_path / "r")
    lines = result.stderr.strip().splitlines()
    assert result.exit_code == 2 and len(lines) == 1 and "pip install -e '.[locomotion]'" in lines[0], result.stderr


@needs_locomotion
def test_a_discretised_run_killed_mid_episode_resumes_bit_for_bit(tmp_path):
    """HalfCheetah's episodes last 1,000 steps: the checkpoint at step 700 is mid-episode, and
    the resumed env is a new one, replayed (envs.Replayed)."""
    short = ["HalfCheetahBulletEnv-v0", "--bins", "5", "--learning-starts", "200", "--hidden", "16", "--eval-every",
             "500",
             "--eval-steps", "0", "--eval-episodes", "1", "--steps", "2500", "--checkpoint-every", "700", "--quiet"]
    assert man_("train", *short, "--out", tmp_path / "whole").exit_code == 0
    part = tmp_path / "part"
    process = subprocess.Popen([sys.executable, "-m", "cli", "train", *short, "--out", str(part)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while not (part / "checkpoint.pt").exists():
        assert process.poll() is None and time.time() < deadline
        time.sleep(0.02)
    assert process.poll() is None  # killed for real, not after the end
    process.kill()
    process.wait()
    assert man_("train", "--resume", part).exit_code == 0
    for name in ("metrics.csv", "eval.csv"):
        assert (tmp_path / "whole" / name).read_bytes() == (part / name).read_bytes()
    a, b = (torch.load(run / "model.pt", weights_only=True) for run in (tmp_path / "whole", part))
    assert all(torch.equal(a[net][key], b[net][key]) for net in a for key in a[net])


@needs_locomotion
def test_compare_and_plot_take_discretised_runs(tmp_path):
    out = tmp_path / "cmp"
    result = man_("compare", "HopperBulletEnv-v0", "--bins", 3, "--agents", "man,branch", "--seeds", 1, "--steps", 200,
                  "--learning-starts", 100, "--eval-every", 100, "--eval-steps", 0, "--eval-episodes", 2, "--hidden",
                  16,
                  "--jobs", 2, "--out", out, "--quiet")
    assert result.exit_code == 0, result.output
    rows = (out / "summary.csv").read_text().splitlines()
    assert len(rows) == 3 and all(row.startswith("\"HopperBulletEnv-v0, 3 bins\"") for row in rows[1:]), rows
    assert "success" not in rows[0]  # the env has no notion of success
    assert (out / "return.png").is_file() and not (out / "success.png").exists()
    assert man_("plot", out, "--out", tmp_path / "again").exit_code == 0
    assert (tmp_path / "again" / "summary.csv").read_text().splitlines()[1:] == rows[1:]

    # bench/locomotion_table.py: a group that a folder holds is recomputed from its runs (the
    # record's stale row for it is dropped), a group only in the record is kept as written
    table = importlib.util.module_from_spec(importlib.util.spec_from_file_location(
        "locomotion_table", Path(__file__).resolve().parent.parent / "bench" / "locomotion_table.py"))
    table.__spec__.loader.exec_module(table)
    record = tmp_path / "record"
    record.mkdir()
    (record / "curves.csv").write_text("env,bins,agent,step,mean,std\nHopperBulletEnv-v0,3,man,100,-5.0,0.0\n"
                                       "HopperBulletEnv-v0,3,dqn,100000,12.5,3.25\nHopperBulletEnv-v0,3,dqn,300000,40.0,2.0\n"
                                       "HopperBulletEnv-v0,5,man,100000,7.0,1.0\n")
    (record / "runs.csv").write_text("env,bins,agent,run,steps,wall_s,steps_per_s\n"
                                     "HopperBulletEnv-v0,3,man,old,200,1.0,200.0\n"
                                     "HopperBulletEnv-v0,3,dqn,a,300000,1000.0,300.0\n"
                                     "HopperBulletEnv-v0,3,dqn,b,300000,1500.0,200.0\n"
                                     "HopperBulletEnv-v0,5,man,five,100000,500.0,200.0\n")
    assert table.main([str(out), "--out", str(record)]) == 0
    curves = {(r["agent"], int(r["step"])): float(r["mean"]) for r in csv.DictReader(open(record / "curves.csv"))
              if r["bins"] == "3"}
    for agent in ("man", "branch"):
        rows_of_eval = csv.DictReader(open(out / f"HopperBulletEnv-v0-{agent}-s0" / "eval.csv"))
        evals = {int(r["step"]): float(r["mean_return"]) for r in rows_of_eval}
        assert {step: mean for (a, step), mean in curves.items() if a == agent} == pytest.approx(evals, abs=1e-4)
        run, = (r for r in csv.DictReader(open(record / "runs.csv")) if r["run"] == f"HopperBulletEnv-v0-{agent}-s0")
        assert float(run["all_evals"]) == pytest.approx(sum(evals.values()) / len(evals), abs=1e-4)
    assert curves["dqn", 100_000] == 12.5 and curves["dqn", 300_000] == 40.0
    rows = {(r["bins"], r["agent"]): r for r in csv.DictReader(open(record / "table.csv")) if r["source"] == "ours"}
    assert (rows["3", "DQN"]["seeds"], rows["3", "DQN"]["100k"], rows["3", "DQN"]["300k"],
            rows["3", "DQN"]["500k"]) == ("2", "12 ± 3", "40 ± 2", "")
    assert rows["3", "DQN"]["wall_s"] == "1000 / 1500" and rows["3", "MAN"]["seeds"] == "1"
    # a group of other bins is another group, kept beside the folder's; one seed has no std
    assert rows["5", "MAN"]["100k"] == "7" and sorted(rows) == [("3", "DQN"), ("3", "MAN"), ("3", "branch"),
                                                                      ("5", "MAN")]
    assert "old" not in (record / "runs.csv").read_text() and "five" in (record / "runs.csv").read_text()
    assert all((record / name).is_file() for name in ("Hopper-3bins.png", "Hopper-5bins.png", "Hopper-bins.png"))
    # a run's config.json, summary.json and eval.csv alone (what is committed of a run, without
    # its weights) give the table what its whole folder gives
    small = tmp_path / "small"
    for agent in ("man", "branch"):
        (small / f"HopperBulletEnv-v0-{agent}-s0").mkdir(parents=True)
        for name in ("config.json", "summary.json", "eval.csv"):
            run = f"HopperBulletEnv-v0-{agent}-s0"
            (small / run / name).write_bytes((out / run / name).read_bytes())
    assert table.main([str(small), "--out", str(tmp_path / "from-small")]) == 0
    assert table.main([str(out), "--out", str(tmp_path / "from-folders")]) == 0
    for name in ("table.csv", "curves.csv", "runs.csv"):
        assert (tmp_path / "from-small" / name).read_text() == (tmp_path / "from-folders" / name).read_text()


class Reach(gym.Env):
    """A point in [−1, 1]^3 steered towards the origin: a Box action in [−1, 1]^3 moves it by
    0.25 a per step (clipped to the cube); the reward is −|p|_1 after the move; 20 steps from a
    uniformly drawn start. Discretised into 5 values per dimension: 125 joint actions."""

    observation_space = gym.spaces.Box(-1, 1, (3,), np.float32)
    action_space = gym.spaces.Box(-1, 1, (3,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p, self.t = self.np_random.uniform(-1, 1, 3).astype(np.float32), 0
        return self.p.copy(), {}

    def step(self, action):
        self.p = np.clip(self.p + 0.25 * np.asarray(action, np.float32), -1, 1)
        self.t += 1
        return self.p.copy(), -float(np.abs(self.p).sum()), False, self.t >= 20, {}


def reach(agent="man", steps=3_000, seed=0) -> float:
    """The greedy mean return over 100 held-out episodes after ``steps`` steps (0: untrained)."""
    make = lambda: envs.Discretize(Reach(), 5)  # noqa: E731
    if steps == 0:
        agent = man.make_agent(make(), man.Config(hidden=(64, 64), seed=seed))
        return man.evaluate(agent, make(), 100, man.Config().eval_seed).mean_return
    return man.train(make, agent=agent, steps=steps, learning_starts=500, eps_decay_steps=1_500, hidden=(64, 64),
                     lr=1e-3, eval_every=0, seed=seed).final.mean_return


@pytest.mark.learning
def test_man_learns_a_small_discretised_box_task():
    """MAN on 3 dimensions of 5 values; the control: the same agent untrained. Measured over
    seeds 0–4 and four kernel paths (bench/learning_spread.py): MAN −5.1 to −3.7, untrained
    −49.1 to −36.9 (the uniformly random policy: −30.3)."""
    assert reach("man") >= -9
    assert reach("man", steps=0) <= -20

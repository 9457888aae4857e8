"""The ``man`` command through Typer's CliRunner: run folders, eval, and bad input."""

import csv
import dataclasses
import json
import math
import os
import re
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import cli
import envs
import harness.display
import harness.machine
import harness.runfolder
import man

runner = CliRunner()
SHORT = ["--steps", "300", "--learning-starts", "100", "--eval-every", "150", "--eval-episodes", "5",
         "--hidden", "16", "--quiet"]


def man_(*args):
    return runner.invoke(cli.app, [str(a) for a in args])


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "maze"
    result = man_("train", "maze", "--dims", 3, "--out", out, *SHORT)
    assert result.exit_code == 0, result.output
    return out


def test_train_writes_every_file_of_the_run_folder(run_dir):
    assert sorted(p.name for p in run_dir.iterdir()) == sorted(harness.runfolder.RUN_FILES)
    config = json.loads((run_dir / "config.json").read_text())
    assert config["env_id"] == "man/Maze-v0"
    assert config["env_kwargs"] == {"dims": 3, "size": 20, "max_steps": 40, "obs": "relative", "reward": "distance",
                                    "max_moving": None}
    assert config["hidden"] == [16] and config["steps"] == 300 and config["gamma"] == 0.5
    assert set(config["versions"]) == {"python", "torch", "numpy", "gymnasium", "man"}
    assert config["versions"]["numpy"] == np.__version__ and config["machine"]["device"] == "cpu"
    assert config["machine"]["cpu_capability"] == torch.backends.cpu.get_cpu_capability()
    with open(run_dir / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert list(rows[0]) == ["step", "episode", "return", "length", "success"]
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
    assert sum(int(r["length"]) for r in rows) <= 300
    with open(run_dir / "eval.csv") as f:
        evals = list(csv.DictReader(f))
    assert [int(e["step"]) for e in evals] == [150, 300]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert {"success_rate", "mean_return", "steps", "wall_s", "steps_per_s"} <= set(summary)
    assert summary["steps"] == 300 and float(evals[-1]["mean_return"]) == summary["mean_return"]
    state = torch.load(run_dir / "model.pt", weights_only=True)
    assert set(state) == {"online", "target"}


def test_train_computes_denormal_floats_as_zero(tmp_path):
    if not torch.set_flush_denormal(False):
        pytest.skip("torch cannot flush denormals on this CPU")
    def tiny():  # 1e-40: below float32's normal range
        return (torch.tensor([1e-30]) * 1e-10).item()

    assert tiny() > 0  # this process kept denormals (conftest)
    assert man_("train", "maze", "--dims", 2, "--out", tmp_path / "run", *SHORT).exit_code == 0
    assert tiny() == 0.0  # flushed: Adam's denormal moments cost x86 CPUs many times more


def test_eval_plays_on_one_torch_thread(run_dir):
    torch.set_num_threads(2)  # 100 maze episodes took 64-89 s on the default threads, 4-7 s on one
    assert man_("eval", run_dir, "--episodes", 1).exit_code == 0
    assert torch.get_num_threads() == 1


def test_eval_repeats_the_final_evaluation(run_dir):
    result = man_("eval", run_dir)
    assert result.exit_code == 0, result.output
    summary = json.loads((run_dir / "summary.json").read_text())
    assert f"{summary['mean_return']:.2f}" in result.output
    assert "of 5 episodes" in result.output
    assert "of 7 episodes" in man_("eval", run_dir, "--episodes", 7).output


def test_best_pt_holds_the_weights_of_the_best_evaluation(tmp_path):
    out = tmp_path / "r"
    args = ["--steps", 600, "--eval-every", 200, "--learning-starts", 100, "--eval-episodes", 5]
    assert man_("train", "maze", *args, "--out", out, "--quiet").exit_code == 0
    with open(out / "eval.csv") as f:
        returns = {int(row["step"]): float(row["mean_return"]) for row in csv.DictReader(f)}
    best_step = max(returns, key=returns.get)
    assert best_step != 600  # this seed's best evaluation is not the last one (20.8 at 200, 6.2 at 600)
    summary = json.loads((out / "summary.json").read_text())
    assert (summary["best_step"], summary["best_mean_return"]) == (best_step, returns[best_step])
    best = man_("eval", out, "--policy", "best")
    assert best.exit_code == 0 and f"{returns[best_step]:.2f}" in best.output and "best.pt" in best.output
    assert f"{returns[600]:.2f}" in man_("eval", out).output


def test_the_progress_bar_follows_the_steps_between_episodes(tmp_path):
    from rich.progress import Progress

    import envs

    trainer = man.Trainer(envs.MazeEnv(2), man.Config(hidden=(8,)))
    progress = Progress()
    task = progress.add_task("run", total=1000)
    monitor = harness.display.Monitor(tmp_path, trainer, progress, task)
    trainer.run(monitor, stop=lambda: trainer.step >= 7)  # mid-episode: no episode has ended
    assert not monitor.episodes
    monitor.__rich__()  # what the live display calls at each refresh
    assert progress.tasks[0].completed == 7
    monitor.close()


def test_live_display_and_summary_table(tmp_path):
    result = man_("train", "maze", "--out", tmp_path / "r", "--agent", "dqn", *SHORT[:-1])
    assert result.exit_code == 0, result.output
    assert "steps/s" in result.output and "greedy success" in result.output


def test_paper_preset_gives_the_paper_network_and_explicit_options_win(tmp_path):
    man_("train", "maze", "--preset", "paper", "--steps", 20, "--eval-episodes", 1, "--out", tmp_path / "a", "--quiet")
    paper = json.loads((tmp_path / "a" / "config.json").read_text())
    assert (paper["hidden"], paper["loss"], paper["learning_starts"]) == ([256, 512, 256], "mse", 10_000)
    assert (paper["gamma"], paper["tau"], paper["batch_size"], paper["eps_decay_steps"]) == (0.99, 0.005, 32, 10_000)
    assert (paper["explore"], paper["env_kwargs"]["obs"], paper["env_kwargs"]["reward"]) == ("sub", "paper", "distance")
    man_("train", "maze", "--preset", "paper", "--hidden", "32,32", "--steps", 20, "--eval-episodes", 1,
         "--out", tmp_path / "b", "--quiet")
    assert json.loads((tmp_path / "b" / "config.json").read_text())["hidden"] == [32, 32]


PRESETS = {  # what 'man train' is given, and the settings it must run with
    "maze": (["maze"], man.Config.maze()),
    "sparse maze": (["maze", "--reward", "sparse"], man.Config()),
    "paper preset": (["maze", "--preset", "paper"], man.Config.paper()),
    "any gymnasium id": (["CartPole-v1"], man.Config()),
    "stack": (["stack"], man.Config.stack()),  # atari: tests/test_atari.py
}


@pytest.mark.parametrize("name", list(PRESETS))
def test_every_config_field_reaches_the_run_from_its_defaults(name, tmp_path):
    args, preset = PRESETS[name]
    if name == "stack":
        pytest.importorskip("pybullet")
    result = man_("train", *args, "--steps", 20, "--eval-episodes", 1, "--eps-end", 0.07, "--out", tmp_path / "r",
                  "--quiet")
    assert result.exit_code == 0, result.output
    config = json.loads((tmp_path / "r" / "config.json").read_text())
    given = {"steps": 20, "eval_episodes": 1, "eps_end": 0.07,
             "checkpoint_every": 10_000}  # the CLI checkpoints unless the preset asks for another period
    for field in dataclasses.fields(man.Config):
        expected = given.get(field.name, getattr(preset, field.name))
        assert config[field.name] == (list(expected) if isinstance(expected, tuple) else expected), field.name


def test_module_colon_id_and_any_discrete_env(tmp_path, monkeypatch):
    (tmp_path / "my_envs.py").write_text(textwrap.dedent("""
        import gymnasium as gym
        gym.register(id="MyWalk-v0", entry_point="gymnasium.envs.classic_control:CartPoleEnv")
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    result = man_("train", "my_envs:MyWalk-v0", "--out", tmp_path / "r", *SHORT)
    assert result.exit_code == 0, result.output
    assert json.loads((tmp_path / "r" / "config.json").read_text())["gamma"] == 0.99  # not the maze's 0.5
    assert man_("eval", tmp_path / "r").exit_code == 0


def test_module_colon_id_imports_the_module_from_the_current_folder(tmp_path):
    """As ``python -m`` does: ``man train mygame:mygame/Match-v0`` run from the module's own folder."""
    (tmp_path / "mygame.py").write_text(textwrap.dedent("""
        import gymnasium as gym
        gym.register(id="mygame/Match-v0", entry_point="gymnasium.envs.classic_control:CartPoleEnv")
    """))
    script = Path(sys.executable).with_name("man")  # the console script: no '' on its sys.path, unlike python -m
    if not script.is_file():
        pytest.skip("no man console script beside this python")
    # PYTHONPATH's absolute entries stay (the mutation check's copy of the checkout is one); an
    # empty or relative one would put the current folder on the path, as the fix does
    path = [entry for entry in os.environ.get("PYTHONPATH", "").split(os.pathsep) if os.path.isabs(entry)]
    env = {**{key: value for key, value in os.environ.items() if key != "PYTHONPATH"},
           **({"PYTHONPATH": os.pathsep.join(path)} if path else {})}
    for command in (["train", "mygame:mygame/Match-v0", "--out", "run", *SHORT], ["eval", "run", "--episodes", "1"]):
        done = subprocess.run([str(script), *command], cwd=tmp_path, env=env, capture_output=True, text=True)
        assert done.returncode == 0, done.stderr


def test_portable_kernels_restart_the_command_on_them_and_a_resume_keeps_them(tmp_path):
    """--portable-kernels: the man command starts again with ATEN_CPU_CAPABILITY=default and
    MKL_CBWR=COMPATIBLE set, and gives the run of a process started with them; so does its resume."""
    script = Path(sys.executable).with_name("man")
    if not script.is_file():
        pytest.skip("no man console script beside this python")
    plain = {key: value for key, value in os.environ.items() if key not in harness.machine.PORTABLE_KERNELS}
    short = ["train", "maze", "--dims", "3", *SHORT, "--steps", "400"]
    subprocess.run([str(script), *short, "--portable-kernels", "--steps", "300", "--out", str(tmp_path / "a")],
                   env=plain, check=True, capture_output=True)
    subprocess.run([str(script), "train", "--resume", str(tmp_path / "a"), "--steps", "400"], env=plain, check=True,
                   capture_output=True)
    subprocess.run([str(script), *short, "--out", str(tmp_path / "b")],
                   env={**plain, **harness.machine.PORTABLE_KERNELS},
                   check=True, capture_output=True)
    config = json.loads((tmp_path / "a" / "config.json").read_text())
    assert config["portable_kernels"] and config["machine"]["cpu_capability"] == "DEFAULT"
    assert config["machine"]["MKL_CBWR"] == "COMPATIBLE" and "resumed_on" not in config
    assert (tmp_path / "a" / "metrics.csv").read_bytes() == (tmp_path / "b" / "metrics.csv").read_bytes()
    in_process = man_("train", "maze", "--portable-kernels", "--steps", 10, "--out", tmp_path / "c")
    assert in_process.exit_code == 2 and "must be set before torch starts" in in_process.stderr


def test_the_readme_python_example_is_man_train_maze(tmp_path):
    """README, *Python API*: man.train with Config.maze() on MazeEnv(obs="relative") is the run of
    'man train maze', here on a short budget: the same final evaluation."""
    result = man_("train", "maze", "--dims", 3, "--steps", 1_500, "--eval-episodes", 10, "--out", tmp_path / "r",
                  "--quiet")
    assert result.exit_code == 0, result.output
    summary = json.loads((tmp_path / "r" / "summary.json").read_text())
    config = man.Config.maze(steps=1_500, eval_episodes=10)
    final = man.train(lambda: envs.MazeEnv(dims=3, obs="relative"), **dataclasses.asdict(config)).final
    assert (final.mean_return, final.success_rate) == (summary["mean_return"], summary["success_rate"])


BAD_TRAIN = {
    "unknown env": ["nosuchenv"],
    "unknown module": ["nosuchmodule:Env-v0"],
    "unknown agent": ["maze", "--agent", "ppo"],
    "unknown target": ["maze", "--target", "nope"],
    "dims 0": ["maze", "--dims", "0"],
    "dims abc": ["maze", "--dims", "abc"],
    "steps 0": ["maze", "--steps", "0"],
    "steps negative": ["maze", "--steps", "-5"],
    "hidden malformed": ["maze", "--hidden", "64,x"],
    "hidden zero": ["maze", "--hidden", "0"],
    "lr negative": ["maze", "--lr", "-1"],
    "gamma above 1": ["maze", "--gamma", "1.5"],
    "tau zero": ["maze", "--tau", "0"],
    "batch size 0": ["maze", "--batch-size", "0"],
    "device unknown": ["maze", "--device", "tpu"],
    "maze option on another env": ["CartPole-v1", "--dims", "3"],
    "atari option on the maze": ["maze", "--game", "Pong"],
    "paper preset off the maze": ["stack", "--preset", "paper"],
    "continuous actions": ["Pendulum-v1"],
    "no env": [],
    "size abc": ["maze", "--size", "abc"],
    "max steps 0": ["maze", "--max-steps", "0"],
    "target update every negative": ["maze", "--target-update-every", "-1"],
    "buffer size 0": ["maze", "--buffer-size", "0"],
    "learning starts negative": ["maze", "--learning-starts", "-1"],
    "eps decay steps malformed": ["maze", "--eps-decay-steps", "x"],
    "loss unknown": ["maze", "--loss", "l1"],
    "seed malformed": ["maze", "--seed", "1.5"],
    "seed negative": ["maze", "--seed", "-1"],
    "eval every negative": ["maze", "--eval-every", "-1"],
    "eval episodes 0": ["maze", "--eval-episodes", "0"],
    "threads 0": ["maze", "--threads", "0"],
    "checkpoint every negative": ["maze", "--checkpoint-every", "-5"],
    "preset unknown": ["maze", "--preset", "nature"],
    "tau above 1": ["maze", "--tau", "2"],
    "lr malformed": ["maze", "--lr", "fast"],
    "obs unknown": ["maze", "--obs", "pixels"],
    "reward unknown": ["maze", "--reward", "goal"],
    "explore unknown": ["maze", "--explore", "none"],
    "flat head too large": ["maze", "--dims", "18", "--agent", "dqn"],
    "lr infinite": ["maze", "--lr", "inf"],
    "adam eps nan": ["maze", "--adam-eps", "nan"],
    "max moving 0": ["maze", "--max-moving", "0"],
}


@pytest.mark.parametrize("args", BAD_TRAIN.values(), ids=BAD_TRAIN.keys())
def test_bad_train_input_is_one_line_and_exit_2(args, tmp_path):
    out = tmp_path / "run"
    steps = [] if "--steps" in args else ["--steps", 10]  # were it to run, a short run
    result = man_("train", *args, "--out", out, *steps) if args else man_("train")
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0], result.stderr
    assert not out.exists()  # nothing written


def test_a_flat_head_too_large_is_refused_saying_how_large(tmp_path):
    result = man_("train", "maze", "--dims", 18, "--agent", "ddqn", "--out", tmp_path / "r")
    assert result.exit_code == 2 and not (tmp_path / "r").exists()
    # 3^18 joint actions over the 129 inputs of the last layer (128 + the bias)
    assert "387,420,489 outputs, 49,977,243,081 parameters" in result.stderr


def test_maze_observation_and_reward_options_reach_the_env(tmp_path):
    result = man_("train", "maze", "--obs", "paper", "--reward", "sparse", "--explore", "joint", "--out",
                  tmp_path / "r", *SHORT)
    assert result.exit_code == 0, result.output
    config = json.loads((tmp_path / "r" / "config.json").read_text())
    assert (config["env_kwargs"]["obs"], config["env_kwargs"]["reward"],
            config["explore"]) == ("paper", "sparse", "joint")
    assert config["gamma"] == 0.99  # the maze's γ 0.5 is for its shaped reward only
    with open(tmp_path / "r" / "metrics.csv") as f:  # sparse: every return is 100, -10 or 0
        assert {float(row["return"]) for row in csv.DictReader(f)} <= {100.0, -10.0, 0.0}


def test_out_onto_an_existing_run_needs_force(run_dir):
    before = {p.name: p.read_bytes() for p in run_dir.iterdir()}
    result = man_("train", "maze", "--out", run_dir, "--steps", 10, "--quiet")
    assert result.exit_code == 2 and "--force" in result.stderr
    assert {p.name: p.read_bytes() for p in run_dir.iterdir()} == before


def test_force_replaces_the_run(tmp_path):
    out = tmp_path / "run"
    assert man_("train", "maze", "--out", out, *SHORT).exit_code == 0
    result = man_("train", "maze", "--out", out, "--force", "--seed", 1, *SHORT)
    assert result.exit_code == 0 and json.loads((out / "config.json").read_text())["seed"] == 1


def test_an_out_folder_that_cannot_be_made_is_one_line_and_exit_2():
    result = man_("train", "maze", "--out", "/proc/no-such-run", "--steps", 10, "--quiet")
    assert result.exit_code == 2 and "cannot make the run folder" in result.stderr, result.output


@pytest.fixture
def unwritable(tmp_path):
    """An existing, empty folder that no one can write in, root included (ext4's immutable flag:
    a permission mode does not stop root, which these tests may run as)."""
    folder = tmp_path / "locked"
    folder.mkdir()
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode != 0:
        pytest.skip("chattr +i is not available here")
    try:
        (folder / "probe").touch()
    except OSError:
        yield folder
    else:
        (folder / "probe").unlink()
        pytest.skip("chattr +i does not stop writes here")
    finally:
        subprocess.run(["chattr", "-i", str(folder)], capture_output=True)


def test_an_out_folder_that_cannot_be_written_is_one_line_and_exit_2(unwritable):
    result = man_("train", "maze", "--out", unwritable, "--steps", 10, "--quiet")
    assert result.exit_code == 2 and "cannot write in this folder" in result.stderr, result.output
    assert len(result.stderr.strip().splitlines()) == 1 and "Traceback" not in result.output


def test_steps_within_the_burn_in_are_warned_of(tmp_path):
    result = man_("train", "maze", "--out", tmp_path / "run", "--steps", 100, "--learning-starts", 100,
                  "--eval-episodes", 2,
                  "--hidden", 8, "--quiet")
    assert result.exit_code == 0
    assert "warning: --steps 100 ends within the burn-in (--learning-starts 100)" in result.stderr
    quiet = man_("train", "maze", "--out", tmp_path / "other", *SHORT)
    assert quiet.exit_code == 0 and "warning" not in quiet.stderr


def test_plot_of_one_run_draws_into_its_plot_folder_which_force_clears(tmp_path):
    out = tmp_path / "run"
    assert man_("train", "maze", "--out", out, *SHORT).exit_code == 0
    result = man_("plot", out)
    assert result.exit_code == 0, result.output
    assert (out / "plot" / "return.png").is_file() and not (out / "return.png").exists()
    assert man_("train", "maze", "--out", out, "--force", *SHORT).exit_code == 0
    assert not (out / "plot").exists()


@pytest.mark.parametrize("problem", ["missing folder", "no model", "corrupt model", "empty config", "config without "
                                                                                                    "env_id"])
def test_bad_eval_input_is_one_line_and_exit_2(problem, run_dir, tmp_path):
    target = tmp_path / "copy"
    if problem != "missing folder":
        target.mkdir()
        (target / "config.json").write_bytes((run_dir / "config.json").read_bytes())
    if problem == "corrupt model":
        (target / "model.pt").write_bytes((run_dir / "model.pt").read_bytes()[:100])
    if problem in ("empty config", "config without env_id"):
        (target / "model.pt").write_bytes((run_dir / "model.pt").read_bytes())
        recorded = json.loads((run_dir / "config.json").read_text())
        record = {} if problem == "empty config" else {k: v for k, v in recorded.items() if k != "env_id"}
        (target / "config.json").write_text(json.dumps(record))
    result = man_("eval", target)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_device_cuda_without_a_gpu_is_one_line_and_exit_2(run_dir, tmp_path):
    for args in (("train", "maze", "--device", "cuda", "--out", tmp_path / "run", *SHORT),
                 ("eval", run_dir, "--device", "cuda"),
                 ("compare", "maze", "--dims", 2, "--device", "cuda", "--out", tmp_path / "compare")):
        result = man_(*args)
        assert result.exit_code == 2, result.output
        assert result.stderr.strip().splitlines() == [
            f"root {args[0]}: error: device cuda was asked for, but torch sees no CUDA device"
            + (" (in the options of the runs)" if args[0] == "compare" else "") + f" (see 'root {args[0]} --help')"]
    assert not (tmp_path / "run").exists() and not (tmp_path / "compare").exists()


def test_a_cuda_device_is_named_as_it_was_asked_for_beside_those_torch_sees(monkeypatch):
    for seen, device, said in ((0, "cuda:5", "device cuda:5 was asked for, but torch sees no CUDA device"),
                               (1, "cuda:5", "device cuda:5 was asked for, but torch sees 1 CUDA device, cuda:0"),
                               (2, "cuda:2", "torch sees 2 CUDA devices, cuda:0 to cuda:1"),
                               (0, "cuda:x", "device must be auto, cpu or cuda[:N], not 'cuda:x'"),
                               (1, "cudax", "device must be auto, cpu or cuda[:N], not 'cudax'")):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: seen > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: seen)
        with pytest.raises(ValueError, match=re.escape(said)):
            man.check_device(device)
    for seen, device in ((1, "cuda"), (1, "cuda:0"), (2, "cuda:1"), (0, "cpu"), (0, "auto")):
        monkeypatch.setattr(torch.cuda, "is_available", lambda: seen > 0)
        monkeypatch.setattr(torch.cuda, "device_count", lambda: seen)
        man.check_device(device)


def test_same_seed_gives_bitwise_identical_runs_on_cpu(tmp_path):
    def run(name, seed):
        out = tmp_path / name
        assert man_("train", "maze", "--dims", 3, "--seed", seed, "--out", out, *SHORT).exit_code == 0
        return (out / "metrics.csv").read_bytes(), torch.load(out / "model.pt", weights_only=True)

    (metrics_a, model_a), (metrics_b, model_b), (metrics_c, _) = run("a", 5), run("b", 5), run("c", 6)
    assert metrics_a == metrics_b and metrics_a != metrics_c
    for part in ("online", "target"):
        assert all(torch.equal(model_a[part][k], model_b[part][k]) for k in model_a[part])


def test_an_env_whose_observation_is_not_one_man_reads_is_refused_in_a_line(tmp_path, monkeypatch):
    (tmp_path / "text_envs.py").write_text(textwrap.dedent("""
        import gymnasium as gym

        class Text(gym.Env):
            observation_space = gym.spaces.Text(4)
            action_space = gym.spaces.Discrete(2)

            def reset(self, *, seed=None, options=None):
                return "abc", {}

            def step(self, action):
                return "abc", 0.0, True, False, {}

        gym.register(id="Text-v0", entry_point=Text)
    """))
    monkeypatch.syspath_prepend(str(tmp_path))
    result = man_("train", "text_envs:Text-v0", "--out", tmp_path / "r", "--steps", 10)
    assert result.exit_code == 2 and "Text(" in result.stderr and "is not one MAN reads" in result.stderr, result.output
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "r").exists()


@pytest.mark.parametrize("args", [["--episodes", "0"], ["--episodes", "x"], ["--device", "tpu"], ["--seed", "1.5"]])
def test_bad_eval_options_are_one_line_and_exit_2(args, run_dir):
    result = man_("eval", run_dir, *args)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output and len(result.stderr.strip().splitlines()) == 1


TINY = ["--steps", "300", "--learning-starts", "100", "--eval-every", "100", "--eval-episodes", "3",
        "--hidden", "16"]


@pytest.fixture(scope="module")
def comparison(tmp_path_factory):
    out = tmp_path_factory.mktemp("compare")
    result = man_("compare", "maze", "--dims", "2,3", "--agents", "man,branch", "--seeds", 2, "--out", out, *TINY)
    assert result.exit_code == 0, result.output
    return out, result.output


def test_compare_runs_every_pairing_as_a_run_folder(comparison):
    out, output = comparison
    names = [f"maze-{d}d-{a}-s{s}" for d in (2, 3) for a in ("man", "branch") for s in (0, 1)]
    for name in names:
        config = json.loads((out / name / "config.json").read_text())
        assert (config["env_kwargs"]["dims"], config["agent"],
                config["seed"]) == (int(name[5]), name.split("-")[2], int(name[-1]))
        assert config["steps"] == 300 and config["hidden"] == [16]
        assert (out / name / "summary.json").is_file()
    assert {"return.png", "success.png", "summary.csv"} <= {p.name for p in out.iterdir()}
    with open(out / "summary.csv") as f:
        rows = list(csv.DictReader(f))
    assert [(r["env"], r["agent"], r["seeds"]) for r in rows] == [
        ("maze 2-D", "MAN", "2"), ("maze 2-D", "BRANCH", "2"), ("maze 3-D", "MAN", "2"), ("maze 3-D", "BRANCH", "2")]
    finals = [json.loads((out / f"maze-2d-man-s{s}" / "summary.json").read_text())["mean_return"] for s in (0, 1)]
    assert float(rows[0]["mean_return_mean"]) == pytest.approx(sum(finals) / 2, abs=1e-3)
    assert "8 runs" in output
    with open(out / "evaluations.csv") as f:  # every evaluation's mean over the seeds
        evaluations = list(csv.DictReader(f))
    assert [int(r["step"]) for r in evaluations if r["agent"] == "MAN" and r["env"] == "maze 2-D"] == [100, 200, 300]
    at_200 = []
    for s in (0, 1):
        with open(out / f"maze-2d-man-s{s}" / "eval.csv") as f:
            at_200 += [float(row["success_rate"]) for row in csv.DictReader(f) if row["step"] == "200"]
    assert float(evaluations[1]["success_rate_mean"]) == pytest.approx(sum(at_200) / 2, abs=1e-4)


def test_compare_reuses_finished_runs_and_plot_redraws(comparison):
    out, _ = comparison
    before = (out / "maze-2d-man-s0" / "summary.json").stat().st_mtime_ns
    (out / "return.png").unlink()
    again = man_("compare", "maze", "--dims", "2,3", "--agents", "man,branch", "--seeds", 2, "--out", out, *TINY)
    assert again.exit_code == 0, again.output
    assert "8 finished before, reused" in " ".join(again.output.split())
    assert (out / "maze-2d-man-s0" / "summary.json").stat().st_mtime_ns == before
    (out / "return.png").unlink()
    redraw = man_("plot", out)
    assert redraw.exit_code == 0, redraw.output
    assert (out / "return.png").is_file()
    other = man_("compare", "maze", "--dims", "2", "--agents", "man", "--seeds", 1, "--out", out, *TINY[2:], "--steps",
                 400)
    assert other.exit_code == 2 and "steps = 300, not 400" in other.output
    # an option typed before and left out now is a setting changed too: every setting counts, not the typed ones
    default_steps = man_("compare", "maze", "--dims", "2", "--agents", "man", "--seeds", 1, "--out", out, *TINY[2:])
    assert default_steps.exit_code == 2 and "steps = 300, not 60000" in default_steps.output
    no_episodes = man_("compare", "maze", "--dims", "2", "--agents", "man", "--seeds", 1, "--out", out, *TINY[:6],
                       *TINY[8:])
    assert no_episodes.exit_code == 2 and "eval_episodes = 3, not 100" in no_episodes.output


def test_plot_tables_keep_their_numbers_whole_at_80_columns_and_one_point_curves_show(comparison, tmp_path,
                                                                                      monkeypatch):
    """A number cut across two lines of its cell ('130.38 ±' then '0.00') reads as two; a curve
    of one evaluation (--steps below --eval-every) is a dot, not an empty panel."""
    import matplotlib.figure

    out, _ = comparison
    monkeypatch.setattr(harness.display.console, "width", 80)
    lines = {}  # figure name -> every curve's (points, marker)
    save = matplotlib.figure.Figure.savefig

    def keep(fig, path, **kwargs):
        lines[Path(path).name] = [(len(line.get_xdata()),
                                   line.get_marker()) for axis in fig.axes for line in axis.lines]
        return save(fig, path, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", keep)
    result = man_("plot", out, "--out", tmp_path)
    assert result.exit_code == 0 and "±" in result.output
    assert not re.search(r"±\s*│", result.output), result.output  # '±' last in its line of the cell
    rows = [line for line in result.output.splitlines() if line.startswith("│")]
    assert [(row.split("│")[1].strip(), row.split("│")[2].strip()) for row in rows] == [
        (f"maze {d}-D", agent) for d in (2, 3) for agent in ("MAN", "BRANCH")], result.output
    # a table wider than 80 columns (a long env name) grows past them: every cell whole on one line
    wide = tmp_path / "wide"
    for run in ("maze-2d-man-s0", "maze-2d-branch-s0"):
        shutil.copytree(out / run, wide / run)
        config = json.loads((wide / run / "config.json").read_text())
        config.update(env="HalfCheetahBulletEnv-v0", env_kwargs={"env": "HalfCheetahBulletEnv-v0", "bins": 5})
        (wide / run / "config.json").write_text(json.dumps(config))
    shown = man_("plot", wide, "--out", tmp_path / "wide-plot").output
    rows = [[cell.strip() for cell in row.split("│")[1:3]] for row in shown.splitlines() if row.startswith("│")]
    assert rows == [["HalfCheetahBulletEnv-v0, 5 bins", "MAN"], ["HalfCheetahBulletEnv-v0, 5 bins", "BRANCH"]], shown
    assert max(len(line) for line in shown.splitlines()) > 80
    assert all(points > 1 for points, _ in lines["return.png"])
    one = man_("compare", "maze", "--dims", "2", "--agents", "man", "--seeds", 1, "--out", tmp_path / "one",
               "--eval-every", "500", *TINY[:4], *TINY[6:])
    assert one.exit_code == 0, one.output
    assert lines["return.png"] == [(1, "o")] and lines["success.png"] == [(1, "o")]


@pytest.mark.parametrize("args, message", [
    (["stack", "--dims", "2,3"], "--dims only applies to 'man compare maze'"),
    (["maze", "--agents", "man,sarsa"], "unknown agent 'sarsa'"),
    (["maze", "--seed", "3"], "--seed is not a 'man train' option here"),
    (["maze", "--no-such-option", "1"], "No such option"),
    (["maze", "--sweep", "gamma"], "give OPTION=V1,V2"),
    (["maze", "--sweep", "warp=1,2"], "give OPTION=V1,V2"),
    (["maze", "--sweep", "seed=1,2"], "set by man compare's own options"),
    (["maze", "--sweep", "gamma=0.5", "--sweep", "gamma=0.9"], "set by man compare's own options or another --sweep"),
    (["maze", "--sweep", "gamma=0.5,fast"], "Invalid value for '--gamma'"),
    # given beside its sweep, the option would set every run alike, each named for a value it lacks
    (["maze", "--sweep", "gamma=0,0.5", "--gamma", "0.9"], "--gamma is swept by --sweep"),
    (["maze", "--sweep", "gamma=0,0.5", "--gamma=0.9"], "--gamma=0.9 is swept by --sweep"),
    (["maze", "--sweep", "shared_torso=false,true", "--shared-torso"], "--shared-torso is swept by --sweep"),
    (["maze", "--sweep", "shared_torso=true,maybe"], "shared_torso is a flag, its values true or false"),
    (["maze", "--hidden", "0"], "every width must be at least 1"),
    (["maze", "--sweep", "tau=0.5,0"], "tau must be in (0, 1], not 0.0"),
])
def test_compare_refuses_bad_options(tmp_path, args, message):
    result = man_("compare", *args, "--seeds", 1, "--steps", 20, "--out", tmp_path / "c")  # short, if not refused
    assert result.exit_code == 2 and message in result.output, result.output
    assert result.output.count("--help") <= 1  # one hint, not two
    assert not (tmp_path / "c").exists()


def test_compare_refuses_runs_whose_replay_memory_does_not_fit(tmp_path, monkeypatch):
    # a full buffer of the 2-D maze: s and s' of 6 float32, a of 2 int64, r and D of 1 float32
    # each: 72 bytes a transition, 72 MB for a million (the steps, and the buffer, of each run)
    monkeypatch.setattr(man, "memory_bytes", lambda device="cpu": 4_100_000_000)
    args = ["compare", "maze", "--agents", "man,dqn", "--seeds", 1, "--buffer-size", 1_000_000, "--steps", 1_000_000,
            "--out", tmp_path / "c"]
    result = man_(*args, "--jobs", 2)
    assert result.exit_code == 2 and not (tmp_path / "c").exists()
    message = " ".join(result.output.split())
    assert ("2 runs at once would need up to 4.1 GB (72 MB of replay memory the largest run, and 2.0 GB a run "
            "beside it)") in message
    assert "more than the 4.1 GB available on this machine: --jobs 1 fits" in message  # 2 x 2.072 GB > 4.1 GB
    monkeypatch.setattr(man, "memory_bytes", lambda device="cpu": 2_050_000_000)
    assert "one run alone does not fit" in man_(*args, "--out", tmp_path / "c").output


def test_compare_sweep_runs_every_combination(tmp_path):
    out = tmp_path / "c"
    result = man_("compare", "maze", "--agents", "man", "--seeds", 1, "--sweep", "gamma=0,0.5", "--sweep",
                  "obs=paper,relative",
                  "--out", out, "--steps", 50, "--eval-episodes", 1, "--learning-starts", 10, "--hidden", 8)
    assert result.exit_code == 0, result.output
    for gamma in ("0", "0.5"):
        for obs in ("paper", "relative"):
            config = json.loads((out / f"maze-man-gamma{gamma}-obs{obs}-s0" / "config.json").read_text())
            assert (config["gamma"], config["env_kwargs"]["obs"]) == (float(gamma), obs)


def test_compare_sweeps_a_flag_given_and_not(tmp_path):
    out = tmp_path / "c"
    result = man_("compare", "maze", "--agents", "man", "--seeds", 1, "--sweep", "shared-torso=yes,0", "--out", out,
                  "--steps", 50, "--eval-episodes", 1, "--learning-starts", 10, "--hidden", 8)
    assert result.exit_code == 0, result.output
    for value, shared in (("true", True), ("false", False)):
        config = json.loads((out / f"maze-man-sharedtorso{value}-s0" / "config.json").read_text())
        assert config["shared_torso"] is shared


@pytest.mark.parametrize("args, option", [(["--hidden", "0"], "'--hidden'"), (["--hidden", "8,x"], "'--hidden'"),
                                          (["--seed", "-1"], "'--seed'"), (["--eval-seed", "-1"], "'--eval-seed'")])
def test_an_error_names_its_option(args, option, tmp_path):
    result = man_("train", "maze", *args, "--steps", 10, "--out", tmp_path / "r")
    assert result.exit_code == 2 and option in result.stderr, result.stderr
    assert not (tmp_path / "r").exists()


def test_help_shows_flags_as_flags_the_arguments_and_examples():
    def help_of(command):
        return runner.invoke(cli.app, [command, "--help"], prog_name="man", env={"COLUMNS": "200"}).output

    text = help_of("train")
    assert "Usage: man train [OPTIONS] [ENV]" in text and "{env}" not in text
    assert "<bool>" not in text and "BOOLEAN" not in text
    force = next(line for line in text.splitlines() if "--force " in line)
    assert force.split("--force")[1].split()[0] == "Overwrite"  # no value between the flag and its help
    assert "maze, stack, atari, or any gymnasium id" in text  # the argument's help is shown
    assert "branch" in next(line for line in text.splitlines() if "--agent " in line)
    assert "man train maze --dims 4 --max-moving 2" in text  # the examples
    for command, usage in (("eval", "RUN_DIR"), ("report", "RUN_DIR..."), ("compare", "ENV"), ("plot", "RUN_DIR...")):
        assert f"Usage: man {command} [OPTIONS] {usage}" in help_of(command)


def test_help_at_80_columns_gives_every_option_a_readable_help_and_cuts_no_word():
    """80 columns, the width wherever --help is piped: each option's help under its names, at
    nearly the full width (Typer's three columns left it 17 and cut words with '…'); wider, the
    three columns."""
    narrow = runner.invoke(cli.app, ["train", "--help"], prog_name="man", env={"COLUMNS": "80"}).output
    assert "…" not in narrow
    lines = narrow.splitlines()
    at = next(i for i, line in enumerate(lines) if "--target-update-every" in line)
    assert lines[at + 1].strip("│ ").startswith("If > 0: a hard target copy every that many updates")
    assert max(len(line.strip("│ ")) for line in lines) >= 70  # the help runs across the panel
    for name in ("--agent", "--steps", "--keep-checkpoint / --drop-checkpoint", "--tensorboard"):
        assert any(line.strip("│ ").startswith(name) for line in lines), name
    wide = runner.invoke(cli.app, ["train", "--help"], prog_name="man", env={"COLUMNS": "160"}).output
    row = next(line for line in wide.splitlines() if "--target-update-every" in line)
    assert "If > 0" in row  # names, type and help on one line


def test_version():
    result = man_("--version")
    assert result.exit_code == 0 and result.output.startswith(f"man {man.__version__} (python ")


def test_load_gives_the_agent_that_man_eval_plays(run_dir):
    agent, env, config, record = cli.load(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    final = man.evaluate(agent, env, config.eval_episodes, config.eval_seed, config.eval_epsilon)
    assert final.mean_return == summary["mean_return"] and record["env"] == "maze"
    agent, env, config, _ = cli.load(str(run_dir), policy="best")
    best = man.evaluate(agent, env, config.eval_episodes, config.eval_seed, config.eval_epsilon)
    assert best.mean_return == summary["best_mean_return"]
    with pytest.raises(ValueError, match="has no config.json"):
        cli.load(run_dir.parent)
    with pytest.raises(ValueError, match="policy 'last'"):
        cli.load(run_dir, policy="last")


@pytest.mark.parametrize("env, module, extra", [("stack", "pybullet", "stack"), ("atari", "ale_py", "atari")])
def test_a_missing_extra_names_the_pip_command(env, module, extra, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, module, None)  # import pybullet / ale_py now fails, as if not installed
    result = man_("train", env, "--steps", 10, "--out", tmp_path / "r")
    assert result.exit_code == 2 and f"pip install -e '.[{extra}]'" in result.stderr, result.stderr
    assert len(result.stderr.strip().splitlines()) == 1 and not (tmp_path / "r").exists()


def test_tensorboard_without_its_package_names_the_pip_command(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "tensorboard", None)
    monkeypatch.delitem(sys.modules, "torch.utils.tensorboard", raising=False)
    result = man_("train", "maze", "--tensorboard", "--steps", 10, "--out", tmp_path / "r")
    assert result.exit_code == 2 and "pip install -e '.[tensorboard]'" in result.stderr, result.stderr
    assert not (tmp_path / "r").exists()


def test_the_atari_display_keeps_the_clipped_return_apart_and_shows_a_percentage(tmp_path):
    import envs

    trainer = man.Trainer(envs.MazeEnv(2), man.Config(hidden=(8,)))
    monitor = harness.display.Monitor(tmp_path, trainer, None, None, ("score", "normalized_score"), clipped=True)
    monitor(man.Episode(30, 1, 3.0, 30, False, {"score": 12.0, "normalized_score": 0.25}))
    monitor(man.Evaluation(30, 12.0, 0.0, 1, {"mean_score": 12.0, "mean_normalized_score": 0.25}))
    line = monitor.stats()
    assert "clipped return 3.0" in line and "eval score 12.00, normalized score 25.0%" in line, line
    assert "eval return" not in line  # the evaluation's return is its score: one number, one name
    monitor.close()
    rows = harness.display.evaluation_rows(monitor.evaluations[-1], 0.05)
    assert rows["mean normalized score"] == "25.0%"


@pytest.mark.parametrize("env, said", [
    ("mazee", "Environment `mazee` doesn't exist. Did you mean 'maze'?"),
    ("HalfCheetahBulletEnv-v1", "It provides versioned environments: [ `v0` ]."),  # not MuJoCo's HalfCheetah
])
def test_a_mistyped_env_is_told_what_there_is(tmp_path, env, said):
    result = man_("train", env, "--out", tmp_path / "r")
    assert result.exit_code == 2 and said in result.stderr, result.stderr
    assert not (tmp_path / "r").exists()


def test_an_out_folder_of_ones_own_files_is_not_called_a_run_and_force_keeps_them(tmp_path):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    result = man_("train", "maze", "--out", out, *SHORT)
    assert result.exit_code == 2 and "already holds a run" not in result.stderr, result.stderr
    assert f"--out {out} holds files that are not a run's (notes.txt); choose an empty or new folder" in result.stderr
    assert man_("train", "maze", "--out", out, "--force", *SHORT).exit_code == 0
    assert (out / "notes.txt").read_text() == "mine" and (out / "summary.json").exists()
    assert "already holds a run" in man_("train", "maze", "--out", out, *SHORT).stderr


def test_one_episode_is_one_episode():
    rows = harness.display.evaluation_rows(man.Evaluation(10, 5.0, math.nan, 1, {"mean_score": 5.0}), 0.0)
    assert rows["episodes"] == "1 evaluation episode"
    assert harness.display.evaluation_rows(man.Evaluation(10, 5.0, 1.0, 1, {}), 0.0)["greedy success"] == \
        "100% of 1 episode"


def test_a_resumed_comparison_whose_run_fails_names_it_and_draws_the_others(tmp_path):
    out = tmp_path / "compare"
    args = ("compare", "maze", "--dims", 2, "--agents", "man", "--seeds", 2, "--out", out, *TINY)
    assert man_(*args).exit_code == 0
    damaged = out / "maze-2d-man-s1"
    (damaged / "summary.json").unlink()  # unfinished: the same command resumes it from its checkpoint
    (damaged / "checkpoint.pt").write_bytes(b"not a checkpoint")
    result = man_(*args)
    assert result.exit_code == 1 and "Traceback" not in result.output, result.output
    assert ("man compare: 1 of 2 runs failed; see train.log in their folders: maze-2d-man-s1"
            in " ".join(result.stderr.split())), result.output
    # the run's line as 'man train' says it, the damage in torch's first sentence, not its paragraph
    reason = " ".join(result.output.split())
    assert ("✗ maze-2d-man-s1 failed (exit 2): man train: error: --resume: " in reason
            and "it is damaged (UnpicklingError: Weights only load failed.) (see 'man train --help')" in reason), reason
    with open(out / "summary.csv") as f:
        assert [row["seeds"] for row in csv.DictReader(f)] == ["1"]  # the finished run alone
    # one seed a row: its value alone, no '± 0.00' that reads as a spread
    assert "Final evaluation of one seed;" in reason and "±" not in reason, reason


def test_a_value_given_twice_in_a_compare_list_runs_once_and_a_note_says_so(tmp_path):
    out = tmp_path / "compare"
    result = man_("compare", "maze", "--dims", "2,2", "--agents", "man,man", "--seeds", 1, "--sweep", "gamma=0.5,0.5",
                  "--out", out, *TINY)
    assert result.exit_code == 0, result.output
    for option, value in (("--dims", "2"), ("--agents", "man"), ("--sweep gamma", "0.5")):
        assert f"note: {option} gives {value} more than once; each value runs once" in result.stderr
    assert [p.name for p in out.iterdir() if p.is_dir()] == ["maze-2d-man-gamma0.5-s0"]


@pytest.mark.parametrize("command", [["plot", "RUN"], ["compare", "maze", "--dims", "2", "--seeds", "1", *TINY],
                                     ["tabular", "coupled"]], ids=lambda c: c[0])
def test_a_file_as_out_is_refused_in_a_line_before_any_work(command, run_dir, tmp_path):
    target = tmp_path / "a-file"
    target.write_text("the user's own file\n")
    result = man_(*[run_dir if part == "RUN" else part for part in command], "--out", target)
    assert result.exit_code == 2, result.output
    assert result.stderr.strip().splitlines()[-1].startswith(f"root {command[0]}: error: --out {target} is a file")
    assert target.read_text() == "the user's own file\n"


def test_plot_over_runs_of_different_envs_draws_what_each_has(run_dir, tmp_path):
    """A maze run (success), a CartPole run (no metric but the return, and first in the table's order)
    and a stacking run (its episode metrics): each figure of what any run records."""
    cartpole, stack = tmp_path / "cartpole", tmp_path / "stack"
    assert man_("train", "CartPole-v1", "--out", cartpole, *SHORT).exit_code == 0
    assert man_("train", "stack", "--out", stack, *SHORT).exit_code == 0
    result = man_("plot", run_dir, cartpole, stack, "--out", tmp_path / "plot")
    assert result.exit_code == 0, result.output
    assert {"return.png", "success.png", "height.png"} <= {p.name for p in (tmp_path / "plot").iterdir()}
    with open(tmp_path / "plot" / "summary.csv") as f:
        rows = {row["env"]: row for row in csv.DictReader(f)}
    maze = next(row for env, row in rows.items() if env.startswith("maze 3-D"))
    assert rows["CartPole-v1"]["success_rate_mean"] == "nan" and float(maze["success_rate_mean"]) >= 0


def test_man_alone_prints_its_help_once_and_a_typo_gets_one_suggestion():
    alone = subprocess.run([sys.executable, "-m", "cli"], capture_output=True, text=True, cwd=Path(cli.__file__).parent)
    assert alone.returncode == 0 and alone.stdout.count("Usage:") == 1, alone.stdout
    typo = man_("traim")
    assert typo.exit_code == 2 and typo.stderr.count("Did you mean 'train'?") == 1, typo.stderr


def test_help_at_80_columns_has_no_empty_panel_and_names_only_what_it_defines():
    """man takes no arguments: no Arguments panel. A panel's first line inside its border is a name."""
    for command in ([], ["compare"], ["train"], ["plot"]):
        shown = runner.invoke(cli.app, [*command, "--help"], prog_name="man", env={"COLUMNS": "80"}).output
        lines = shown.splitlines()
        for above, line in zip(lines, lines[1:]):
            assert not (above.startswith("╭─") and line.strip("│ ") == ""), shown
        assert "DIR " not in shown.replace("RUN_DIR", ""), shown

"""``man``: train, evaluate and compare MAN, DQN, Double DQN and branch from the command line.

    man train maze --dims 6                 # MAN on the 6-D maze, live progress, summary table
    man train maze --dims 6 --agent dqn     # the DQN baseline on the same maze
    man eval runs/<run>                     # greedy episodes of a saved run

This file owns everything a person sees: options, progress, tables, run folders and plots.
The algorithm is in ``man.py``, the environments in ``envs.py``.
"""

from __future__ import annotations

import os
import signal
import sys
import threading

# Ctrl-C in the seconds it takes to import torch: a one-line exit, not a traceback. The
# handler of the importing program comes back once the imports are done (the last lines of
# this block); 'man train' then has its own, which checkpoints.
def _interrupted_while_starting(signum, frame):
    # os._exit, not sys.exit: the signal may come inside torch's C++ import code, through which
    # an exception cannot unwind (it aborts with a C++ trace); nothing is written yet to lose
    print("man: interrupted while starting; nothing was written", file=sys.stderr, flush=True)
    os._exit(130)


_STARTING = threading.current_thread() is threading.main_thread()
if _STARTING:
    _previous_sigint = signal.signal(signal.SIGINT, _interrupted_while_starting)

import ast
import contextlib
import csv
import dataclasses
import datetime
import enum
import importlib.util
import itertools
import json
import math
import platform
import re
import shutil
import statistics
import subprocess
import time
from collections import deque
from pathlib import Path
from typing import Callable, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import typer
from rich.console import Console, Group
from rich.live import Live
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text
from click.exceptions import ClickException, NoArgsIsHelpError, UsageError
from typer.core import TyperGroup

import envs
import man

if _STARTING:
    signal.signal(signal.SIGINT, _previous_sigint)

MAZE, ATARI, ALGORITHM, RUN = "Maze (--dims, --size, --max-steps)", "Atari (--game)", "Algorithm", "Run"
BOX = "A gymnasium id with a Box action (--bins)"
RUN_FILES = ("config.json", "metrics.csv", "eval.csv", "summary.json", "model.pt", "best.pt", "curve.png", "checkpoint.pt")


class OneLineErrors(TyperGroup):
    """Every usage error, ours or Typer's, as one line on stderr with exit code 2. (Ctrl-C
    outside a training loop, which has its own way out, is Typer's: exit code 130, no traceback.)"""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            code = super().main(args=args, prog_name=prog_name, complete_var=complete_var,
                                standalone_mode=False, **extra)
        except NoArgsIsHelpError as error:
            typer.echo(error.ctx.get_help())
            sys.exit(0)
        except ClickException as error:
            where = error.ctx.command_path if isinstance(error, UsageError) and error.ctx else "man"
            hint = f" (see '{where} --help')" if isinstance(error, UsageError) else ""
            typer.echo(f"{where}: error: {error.format_message()}{hint}", err=True)
            sys.exit(2)
        sys.exit(code if isinstance(code, int) else 0)


app = typer.Typer(cls=OneLineErrors, no_args_is_help=True, add_completion=False, rich_markup_mode="markdown",
                  help="Multi-Action Networks (MAN) learning: train and evaluate agents.")
def show_version(value: bool):
    if value:
        typer.echo(f"man {man.__version__} (python {platform.python_version()}, torch {torch.__version__}, "
                   f"gymnasium {gym.__version__})")
        raise typer.Exit()


@app.callback()
def options(version: bool = typer.Option(False, "--version", callback=show_version, is_eager=True,
                                         help="Print the version of man and of what it runs on, and exit.")):
    """Multi-Action Networks (MAN) learning: train and evaluate agents."""


class PipeConsole(Console):
    """rich's Console, except that a reader of stdout who goes away (``man train ... | head``)
    stops the output, not the command: the run goes on and writes every file."""

    def on_broken_pipe(self):
        self.quiet = True
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


console = PipeConsole()


def fail(message: str):
    """Stop with a usage error: one line on stderr, exit code 2."""
    raise UsageError(message)


Agents = enum.Enum("Agents", {name: name for name in man.AGENTS}, type=str)
Targets = enum.Enum("Targets", {name: name for name in man.TARGETS}, type=str)
Losses = enum.Enum("Losses", {name: name for name in man.LOSSES}, type=str)
Presets = enum.Enum("Presets", {"default": "default", "paper": "paper"}, type=str)
Explorations = enum.Enum("Explorations", {name: name for name in man.EXPLORATIONS}, type=str)
Observations = enum.Enum("Observations", {name: name for name in envs.MazeEnv.OBSERVATIONS}, type=str)
Rewards = enum.Enum("Rewards", {name: name for name in envs.MazeEnv.REWARDS}, type=str)
Policies = enum.Enum("Policies", {"final": "final", "best": "best"}, type=str)
WEIGHTS = {"final": "model.pt", "best": "best.pt"}  # the weights file of each policy of a run


def parse_hidden(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not a comma-separated list of widths, e.g. 256,512,256", param_hint="'--hidden'")
    if min(widths) < 1:
        raise typer.BadParameter(f"{text!r}: every width must be at least 1", param_hint="'--hidden'")
    return widths


# ---------------------------------------------------------------------------------------------
# Environments
# ---------------------------------------------------------------------------------------------


# the optional packages of each extra of pyproject.toml, by the module a missing one is
EXTRAS = {"pybullet": "stack", "ale_py": "atari", "cv2": "atari", "tensorboard": "tensorboard", "ray": "ray",
          envs.LOCOMOTION_PACKAGE: "locomotion"}
NEEDS_EXTRA = {envs.ENVS["stack"]: "stack", envs.ENVS["atari"]: "atari"}  # the envs that need one


def pip_hint(extra: str) -> str:
    return f"pip install -e '.[{extra}]' in the project's folder (README: 'Install')"


def make_env(env_id: str, env_kwargs: dict):
    """``gymnasium.make`` with the errors a person can fix turned into usage errors."""
    name = env_kwargs["env"] if env_id == DISCRETIZED else env_id  # what was typed
    if ":" in name and "" not in sys.path and os.getcwd() not in sys.path:
        sys.path.insert(0, os.getcwd())  # 'module:Env-v0' imports module from here, as python -m would
    try:
        envs.register(name)
        env = gym.make(env_id, **env_kwargs)
    except (ModuleNotFoundError, gym.error.DependencyNotInstalled) as error:
        extra = EXTRAS.get(getattr(error, "name", None)) or NEEDS_EXTRA.get(env_id)
        fail(f"cannot make env {name!r}: {error}" + (f"; {pip_hint(extra)}" if extra else ""))
    except (gym.error.Error, ImportError, ValueError, TypeError) as error:
        fail(f"cannot make env {name!r}: {error}")
    if isinstance(env.action_space, gym.spaces.Box):
        fail(f"{name} has a continuous action space, {env.action_space}: add --bins K to discretise each "
             "dimension into K values (the locomotion benchmark: --bins 5)")
    return env


# The env options of each short name, and the settings it trains with by default, given its
# env options (options given on the command line win). The maze's tuned defaults are for its
# shaped reward; the sparse maze, where only bootstrapping carries the reward back, keeps the
# general defaults (γ 0.99), as does any other gymnasium id.
ENV_OPTIONS = {"maze": ("dims", "size", "max_steps", "obs", "reward", "max_moving"), "stack": (), "atari": ("game",)}
ID_OPTIONS = ("bins",)  # the env options of any other gymnasium id
DISCRETIZED = "man/Discretized-v0"  # a gymnasium id with a Box action, given --bins
ENV_DEFAULTS = {envs.ENVS["maze"]: lambda kwargs: man.Config.maze() if kwargs.get("reward", "distance") == "distance" else man.Config(),
                envs.ENVS["stack"]: lambda kwargs: man.Config.stack(), envs.ENVS["atari"]: lambda kwargs: man.Config.atari(),
                DISCRETIZED: lambda kwargs: man.Config.locomotion()}
MAZE_DEFAULTS = man.Config.maze()  # what 'man train --help' shows
# the env options that a preset sets unless they are typed: the paper's observation goes with
# the paper's settings
PRESET_ENV_OPTIONS = {"paper": {"obs": "paper"}}
# the envs whose finished runs drop checkpoint.pt unless --keep-checkpoint: Atari's holds the
# replay memory, about 7 GB
DROP_CHECKPOINT = ("atari",)
# what the evaluation env adds to the kwargs: Atari evaluates whole games with raw rewards, of
# at most 5 minutes of emulator time (Table I's protocol)
EVAL_KWARGS = {"atari": {"training": False, "max_episode_frames": envs.EVAL_EPISODE_FRAMES}}


def default_config(env_id: str, preset: str, env_kwargs: dict) -> man.Config:
    """The settings of a run of env ``env_id`` before the options typed beside 'man train'."""
    if preset == "paper":
        return man.Config.paper()
    return ENV_DEFAULTS[env_id](env_kwargs) if env_id in ENV_DEFAULTS else man.Config()


def eval_env_kwargs(name: str, env_kwargs: dict) -> dict:
    """The kwargs of the evaluation env of ``man train NAME`` (and of ``man eval``)."""
    return {**env_kwargs, **EVAL_KWARGS.get(name, {})}


def env_spec(name: str, options: dict, given: set[str]) -> tuple[str, dict]:
    """The gymnasium id and kwargs of ``man train ENV``: a short name (``maze``, ``stack``,
    ``atari``) or any id. ``options``: the env options' values; ``given``: those typed."""
    own = ENV_OPTIONS.get(name, ID_OPTIONS)
    stray = sorted(given - set(own))
    if stray and stray[0] in ID_OPTIONS:
        fail(f"--bins discretises a Box action space: it applies to a gymnasium id (e.g. HopperBulletEnv-v0), "
             f"not to {name!r}, whose sub-actions are discrete already")
    if stray:
        owner = next((env for env, names in ENV_OPTIONS.items() if stray[0] in names), "?")
        fail(f"--{stray[0].replace('_', '-')} only applies to 'man train {owner}', not to {name!r}")
    if name in envs.ENVS:
        return envs.ENVS[name], {key: options[key] for key in own}
    if "bins" in given:
        return DISCRETIZED, {"env": name, "bins": options["bins"]}
    return name, {}


def env_title(env: str, kwargs: dict) -> str:
    """The env as titles name it: ``maze 6-D``, ``atari Boxing``, ``HopperBulletEnv-v0, 5 bins``."""
    return (env + (f" {kwargs['dims']}-D" if "dims" in kwargs else "") + (f" {kwargs['game']}" if "game" in kwargs else "")
            + (f", {kwargs['bins']} bins" if "bins" in kwargs else ""))


def metric_names(env) -> tuple[str, ...]:
    """The names of an env's ``info["episode_metrics"]`` (declared in its metadata)."""
    return tuple(env.metadata.get("episode_metrics", ()))


# ---------------------------------------------------------------------------------------------
# man train
# ---------------------------------------------------------------------------------------------


def stop_signals(ctx: typer.Context) -> list[int]:
    """Ctrl-C and SIGTERM (kill, Slurm, Ray, container shutdowns), from now until the command
    ends: the signals that came, in a list, which the training loop reads after each step.
    The handlers that were there come back when the command ends."""
    interrupted = []
    previous = {signum: signal.signal(signum, lambda signum, frame: interrupted.append(signum))
                for signum in (signal.SIGINT, signal.SIGTERM)}
    ctx.call_on_close(lambda: [signal.signal(signum, handler) for signum, handler in previous.items()])
    return interrupted


def tensorboard_writer():
    """torch's SummaryWriter class, or a usage error that names the extra to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ModuleNotFoundError:
        fail(f"--tensorboard needs the tensorboard package: {pip_hint('tensorboard')}")

    def writer(run_dir: Path, step: int):
        # purge_step: a resumed run hides the events of the steps after its checkpoint, which
        # it plays again, as metrics.csv drops their rows
        return SummaryWriter(str(RunFolder(run_dir).tensorboard), purge_step=step or None)

    return writer


class SpeedColumn(ProgressColumn):
    def render(self, task):
        return Text(f"{task.speed:,.0f} steps/s" if task.speed else "… steps/s", style="cyan")


def save_checkpoint(run_dir: Path, trainer: man.Trainer, monitor: "Monitor"):
    """checkpoint.pt: the trainer's state and the metrics rows written so far, to a temporary
    file and renamed, so that a crash in the middle of a write leaves the previous checkpoint
    whole. Weights that are no longer finite are never saved."""
    if not all(torch.isfinite(p).all() for p in trainer.agent.q_online.parameters()):
        raise man.Diverged(f"the weights stopped being finite by step {trainer.step}")
    save_torch({**trainer.state_dict(), "metrics": monitor.metric_rows, "evals": monitor.eval_rows,
                "best": monitor.best_weights, "wall_s": monitor.wall_s()}, RunFolder(run_dir).checkpoint)


def save_torch(obj, path: Path):
    """``torch.save`` to a temporary file, then renamed: a crash in the middle of a write leaves
    the previous file whole (checkpoint.pt, model.pt, best.pt)."""
    tmp = path.with_name(path.name + ".tmp")
    torch.save(obj, tmp)
    os.replace(tmp, path)


def cpu_copy(state: dict) -> dict:
    """A copy on the CPU of a (nested) dict of tensors."""
    return {k: cpu_copy(v) if isinstance(v, dict) else v.detach().to("cpu", copy=True) for k, v in state.items()}


class RunFolder:
    """A run folder (README: 'The run folder'): the one place that names its files and reads
    and writes config.json and summary.json, for train, eval, report, compare and plot."""

    def __init__(self, path):
        self.path = Path(path)
        (self.config, self.metrics, self.evals, self.summary, self.model, self.best, self.curve,
         self.checkpoint) = (self.path / name for name in RUN_FILES)
        self.log, self.tensorboard = self.path / "train.log", self.path / "tensorboard"  # man compare's; --tensorboard's
        self.stop = self.path / "stop"  # man compare --ray: the driver's Ctrl-C, for the run's task

    def weights(self, policy: str) -> Path:
        """The weights file of ``policy``: 'final' (model.pt) or 'best' (best.pt)."""
        return self.path / WEIGHTS[policy]

    def report(self, policy: str) -> Path:
        """Where 'man report' keeps its score of ``policy``'s weights."""
        return self.path / f"report-{policy}.json"

    def finished(self) -> bool:
        return self.config.is_file() and self.summary.is_file()

    def clear(self):
        """Delete the files of a run, so that nothing of an old one survives beside a new one."""
        for name in RUN_FILES:
            (self.path / name).unlink(missing_ok=True)
        shutil.rmtree(self.tensorboard, ignore_errors=True)

    def read(self, file: Path, prefix: str = "") -> tuple[dict, dict]:
        """config.json and ``file`` (a torch file of this folder), or a usage error (starting
        with ``prefix``) saying what is missing or damaged."""
        if not self.path.is_dir():
            fail(f"{prefix}{self.path} is not a run folder")
        for path in (self.config, file):
            if not path.is_file():
                fail(f"{prefix}{self.path} has no {path.name}")

        def load(path, read):
            try:
                return read(path)
            except Exception as error:  # truncated or corrupt: the same fix for the user
                reason = (str(error).splitlines() or [""])[0]
                fail(f"{prefix}{path} cannot be read, it is damaged ({type(error).__name__}: {reason})")

        record = load(self.config, lambda path: json.loads(path.read_text()))
        missing = [key for key in ("env", "env_id", "env_kwargs") if not isinstance(record, dict) or key not in record]
        if missing:
            fail(f"{prefix}{self.config} is not the config.json of a 'man train' run (no {missing[0]!r})")
        return record, load(file, lambda path: torch.load(path, map_location="cpu", weights_only=True))

    def read_checkpoint(self) -> tuple[dict, dict]:
        """config.json and checkpoint.pt of a run to resume, checked to be of this format."""
        record, state = self.read(self.checkpoint, "--resume: ")
        if not isinstance(state, dict) or state.get("format") != man.CHECKPOINT_FORMAT:
            fail(f"--resume {self.path}: checkpoint format {state.get('format') if isinstance(state, dict) else '?'}"
                 f", this man reads format {man.CHECKPOINT_FORMAT}: another version of man wrote it, and its run "
                 "would not go on as it started here; train it afresh")
        return record, state

    def record(self) -> dict:
        """config.json, of a run folder known to have one."""
        return json.loads(self.config.read_text())

    def read_summary(self) -> dict:
        return json.loads(self.summary.read_text())

    def read_evals(self) -> list[dict]:
        """eval.csv's rows, as numbers."""
        with open(self.evals, newline="") as f:
            return [{key: float(value) for key, value in row.items() if value != ""} for row in csv.DictReader(f)]

    def write_json(self, path: Path, value: dict):
        path.write_text(json.dumps(value, indent=2) + "\n")

    def last_step(self) -> int:
        """The step of a run in progress: the first field of the last line of its metrics.csv."""
        try:
            with open(self.metrics, "rb") as f:
                f.seek(max(0, f.seek(0, os.SEEK_END) - 512))
                text = f.read().decode(errors="replace")
            complete = text[: text.rfind("\n")].splitlines()  # the last line may be half written
            return int(complete[-1].split(",")[0])
        except (OSError, ValueError, IndexError):
            return 0


def plain(value):
    """An option's value as Config and the envs take it: an enum member's value, else itself."""
    return value.value if isinstance(value, enum.Enum) else value


def config_settings(params: dict) -> dict:
    """The ``man.Config`` fields from the options of 'man train': one option per field, of the
    field's name. A field without its option is a KeyError on every run, never a setting that
    silently keeps its default."""
    settings = {f.name: plain(params[f.name]) for f in dataclasses.fields(man.Config)}
    return {**settings, "hidden": parse_hidden(settings["hidden"])}


def run_settings(params: dict, given: set[str]) -> tuple[str, dict, dict]:
    """The env id, env kwargs and ``man.Config`` settings of a new run of 'man train', from
    its options (``params``: every option's value; ``given``: the names of those typed)."""
    env, preset = params["env"], plain(params["preset"])
    if preset == "paper" and env != "maze":
        fail(f"--preset paper is the maze's; {env!r} trains with its own defaults (README: 'Environments')")
    env_options = {name: plain(params[name]) for names in (*ENV_OPTIONS.values(), ID_OPTIONS) for name in names}
    env_options.update({name: value for name, value in PRESET_ENV_OPTIONS.get(preset, {}).items() if name not in given})
    env_id, env_kwargs = env_spec(env, env_options, given & set(env_options))
    settings = config_settings(params)
    defaults = dataclasses.asdict(default_config(env_id, preset, env_kwargs))
    # the CLI checkpoints every 10k steps unless told otherwise, or unless the env's defaults
    # ask for less often (Atari: its replay memory makes a checkpoint gigabytes)
    settings.update({name: defaults[name] for name in settings
                     if name not in given and (name != "checkpoint_every" or defaults[name])})
    return env_id, env_kwargs, settings


def recorded_settings(record: dict) -> dict:
    """The ``man.Config`` fields of a run's config.json."""
    settings = {f.name: record[f.name] for f in dataclasses.fields(man.Config) if f.name in record}
    return {**settings, "hidden": tuple(settings["hidden"])}


class Monitor:
    """Receives the training loop's events: writes metrics.csv and eval.csv row by row, saves
    checkpoints and keeps the live display up to date. A resumed run starts from the rows its
    checkpoint holds, so rows written after the checkpoint, whole or cut off, are dropped.
    ``names``: the env's episode metrics, a column each (blank where an episode has none)."""

    def __init__(self, run_dir: Path, trainer: man.Trainer, progress: Progress | None, task,
                 names: tuple[str, ...] = (), rows=([], []), best_weights=None, wall_before=0.0,
                 clipped=False, log_every: float | None = None, tensorboard=None):
        self.run_dir, self.trainer, self.progress, self.task, self.names = run_dir, trainer, progress, task, names
        # clipped: the training env clips its rewards (Atari), so a training return is no score
        self.clipped, self.log_every, self.tensorboard = clipped, log_every, tensorboard
        self.means = tuple(f"mean_{name}" for name in names)
        self.metric_rows, self.eval_rows = [list(r) for r in rows[0]], [list(r) for r in rows[1]]
        # a blank success: the env does not say (man.success)
        self.episodes = [man.Episode(*r[:4], None if r[4] == "" else bool(r[4]), {n: v for n, v in zip(names, r[5:]) if v != ""})
                         for r in self.metric_rows]
        self.evaluations = [man.Evaluation(r[0], r[1], math.nan if r[2] == "" else r[2], r[3], dict(zip(self.means, r[4:])))
                            for r in self.eval_rows]
        self.folder = RunFolder(run_dir)
        self.metrics_file = open(self.folder.metrics, "w", newline="")
        self.eval_file = open(self.folder.evals, "w", newline="")
        self.metrics, self.evals = csv.writer(self.metrics_file), csv.writer(self.eval_file)
        self.metrics.writerows([["step", "episode", "return", "length", "success", *names], *self.metric_rows])
        self.evals.writerows([["step", "mean_return", "success_rate", "episodes", *self.means], *self.eval_rows])
        self.recent = deque(((e.return_, e.success) for e in self.episodes), maxlen=100)
        # the best evaluation so far and a copy of its weights, which best.pt holds; a resumed
        # run takes both from its checkpoint, so best.pt never holds weights of dropped rows
        self.best = max(self.evaluations, key=lambda e: e.mean_return, default=None)
        self.best_weights = best_weights
        self.wall_before, self.started = wall_before, time.perf_counter()  # the run's wall time before this part
        self.last_line = self.last_speed = (self.started, trainer.step)  # (time, step) of the last line, of the last speed
        if best_weights is not None:
            save_torch(best_weights, self.folder.best)

    def __call__(self, event):
        if isinstance(event, man.Checkpoint):
            self.metrics_file.flush()
            self.eval_file.flush()
            if self.tensorboard is not None:
                self.tensorboard.flush()
            save_checkpoint(self.run_dir, self.trainer, self)
            return
        if isinstance(event, man.Episode):
            row = [event.step, event.episode, event.return_, event.length, "" if event.success is None else int(event.success),
                   *(event.metrics.get(name, "") for name in self.names)]
            self.metrics.writerow(row)
            self.metrics_file.flush()  # readable as it grows (man compare's bars, tail -f)
            self.metric_rows.append(row)
            self.episodes.append(event)
            self.recent.append((event.return_, event.success))
            if self.tensorboard is not None:
                self.log_scalars("train", {"return": event.return_, "length": event.length,
                                           "success": math.nan if event.success is None else int(event.success),
                                           **event.metrics, **self.training_state()})
        else:
            row = [event.step, event.mean_return, "" if math.isnan(event.success_rate) else event.success_rate,
                   event.episodes, *(event.metrics.get(mean, "") for mean in self.means)]
            self.evals.writerow(row)
            self.eval_file.flush()
            self.eval_rows.append(row)
            self.evaluations.append(event)
            if self.tensorboard is not None:
                self.log_scalars("eval", {"mean_return": event.mean_return, "success_rate": event.success_rate, **event.metrics})
            if self.best is None or event.mean_return > self.best.mean_return:
                self.best, self.best_weights = event, cpu_copy(self.trainer.agent.state_dict())
                save_torch(self.best_weights, self.folder.best)
        if self.progress is not None:
            self.progress.update(self.task, completed=self.trainer.step)

    def __rich__(self):  # the line under the progress bar in the live display, at every refresh
        if self.progress is not None:  # the bar follows the steps, not only the episodes' ends
            self.progress.update(self.task, completed=self.trainer.step)
        return Text(self.stats(), style="dim")

    def log_scalars(self, group: str, values: dict):
        """TensorBoard: each value as the scalar ``group/name`` (the CSV's column names) at this step."""
        for name, value in values.items():
            if not (isinstance(value, float) and math.isnan(value)):
                self.tensorboard.add_scalar(f"{group}/{name}", value, self.trainer.step)

    def training_state(self) -> dict:
        """ε, the last loss and the steps per second since the last call."""
        now, step = time.perf_counter(), self.trainer.step
        speed = (step - self.last_speed[1]) / max(now - self.last_speed[0], 1e-9)
        self.last_speed = (now, step)
        return {"epsilon": self.trainer.agent.epsilon, "loss": self.trainer.last_loss, "steps_per_s": speed}

    def tick(self):
        """Called at every step. Where no live display shows the progress (nohup, a redirect,
        a batch job's log), a plain line every ``log_every`` seconds."""
        now, step = time.perf_counter(), self.trainer.step
        if self.log_every is None or now - self.last_line[0] < self.log_every:
            return
        speed = (step - self.last_line[1]) / (now - self.last_line[0])
        self.last_line = (now, step)
        total = self.trainer.config.steps
        left = f"{datetime.timedelta(seconds=round((total - step) / speed))} left" if speed > 0 else "… left"
        console.print(f"step {step:,}/{total:,} ({step / total:.0%}) · {speed:,.0f} steps/s · {left} · {self.stats()}",
                      markup=False, highlight=False, soft_wrap=True)

    def stats(self) -> str:
        n = len(self.recent)
        line = f"ε {self.trainer.agent.epsilon:.2f}"
        if not math.isnan(self.trainer.last_loss):
            line += f" · loss {self.trainer.last_loss:.3f}"
        if n:
            line += f" · {'clipped return' if self.clipped else 'return'} {sum(r for r, _ in self.recent) / n:.1f}"
            said = [s for _, s in self.recent if s is not None]
            if not self.names and said:
                line += f" · success {sum(said) / len(said):.0%}"
        if self.evaluations:
            last = self.evaluations[-1]
            if self.names:
                shown = [(name, last.metrics[mean]) for name, mean in zip(self.names, self.means) if mean in last.metrics]
                if not self.clipped:  # the evaluation's return is its score where training clips
                    shown.insert(0, ("return", last.mean_return))
                line += " · eval " + ", ".join(f"{name.replace('_', ' ')} {metric_text(name, value)}" for name, value in shown)
            elif math.isnan(last.success_rate):  # the env has no notion of success
                line += f" · eval return {last.mean_return:.1f}"
            else:
                line += f" · greedy {last.success_rate:.0%} / {last.mean_return:.1f}"
        return line

    def wall_s(self) -> float:
        """The run's wall time so far, over all its parts (a resumed run's included)."""
        return self.wall_before + time.perf_counter() - self.started

    def close(self):
        self.metrics_file.close()
        self.eval_file.close()
        if self.tensorboard is not None:
            self.tensorboard.close()


def run_folder(out: Path | None, env_name: str, agent: str, force: bool) -> Path:
    if out is None:
        stamp = time.strftime("%Y%m%d-%H%M%S")
        label = env_name.replace("/", "_").replace(":", "_")
        out = Path("runs") / f"{label}-{agent}-{stamp}"
        suffix = 1
        while out.exists():
            suffix += 1
            out = Path("runs") / f"{label}-{agent}-{stamp}-{suffix}"
    elif out.exists() and not out.is_dir():
        fail(f"--out {out} is a file, not a folder")
    elif out.exists() and any(out.iterdir()) and not force:
        fail(f"--out {out} already holds a run; choose another folder or add --force to overwrite it")
    return out


def versions() -> dict:
    return {"python": platform.python_version(), "torch": torch.__version__, "numpy": np.__version__,
            "gymnasium": gym.__version__, "man": man.__version__}


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next(line.split(":", 1)[1].strip() for line in f if line.startswith("model name"))
    except (OSError, StopIteration):
        return platform.processor() or platform.machine()


def machine(device: str) -> dict:
    """What a run's numbers depend on besides its settings, its seed and ``versions()``: the CPU,
    the vector kernels torch picks on it, the BLAS, the variables that change either, and the
    device (README: 'Reproducibility'). A seed repeats a run bit for bit where all of it is the same."""
    config = torch.__config__.show()
    blas = re.search(r"BLAS_INFO=(\w+)", config)
    mkl = re.search(r"Math Kernel Library Version ([\w.]+)", config)
    return {"cpu": cpu_name(), "cpu_capability": torch.backends.cpu.get_cpu_capability(),
            "blas": (blas.group(1) if blas else "?") + (f" {mkl.group(1)}" if mkl and blas and blas.group(1) == "mkl" else ""),
            **{name: os.environ[name] for name in KERNEL_VARIABLES if name in os.environ}, "device": device}


# the variables that choose torch's vector kernels and MKL's code path (README: 'Reproducibility')
KERNEL_VARIABLES = ("ATEN_CPU_CAPABILITY", "MKL_CBWR")


def other_machine(record: dict, device: str) -> str | None:
    """How the machine that trained the run of ``record`` differs from this one, or None: the
    same weights can then give other results in the last digits."""
    here = {**versions(), **machine(device)}
    there = {**record.get("versions", {}), **record.get("machine", {})}
    if "machine" not in record:
        return None  # a run from before man recorded it
    changed = [f"{name} {there.get(name, 'unset')}, here {here.get(name, 'unset')}" for name in sorted(set(here) | set(there))
               if name not in ("python", "man", "device") and here.get(name) != there.get(name)]
    return "; ".join(changed) or None


def plot(run_dir: Path, episodes: list[man.Episode], evaluations: list[man.Evaluation], title: str,
         names: tuple[str, ...] = (), clipped: bool = False):
    """curve.png: training return (mean of 100 episodes) and evaluations against steps; then the
    evaluations' success rate, or the mean of each episode metric where the env has them.
    ``clipped``: the training rewards are clipped (Atari), so the training return has its
    panel alone, and the evaluations' raw return is in the score's panel."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    says_success = any(not math.isnan(e.success_rate) for e in evaluations)
    panels = [(f"mean_{name}", name.replace("_", " ")) for name in names] or (
        [("success_rate", "greedy success")] if says_success else [])
    fig, axes = plt.subplots(1, 1 + len(panels), figsize=(5.5 * (1 + len(panels)), 4), squeeze=False)
    axes = axes[0]
    left = axes[0]
    if episodes:
        returns = [e.return_ for e in episodes]
        window = [sum(returns[max(0, i - 99): i + 1]) / len(returns[max(0, i - 99): i + 1]) for i in range(len(returns))]
        left.plot([e.step for e in episodes], window, label="training (ε-greedy), mean of 100 episodes")
    if not clipped:
        left.plot([e.step for e in evaluations], [e.mean_return for e in evaluations], "o-", label="evaluation")
    left.set(xlabel="environment steps", ylabel="clipped episode return" if clipped else "episode return",
             title="Training: clipped return" if clipped else "Return")
    if left.get_legend_handles_labels()[0]:  # a short Atari run may end before its first episode
        left.legend()
    for axis, (key, label) in zip(axes[1:], panels):
        values = [e.success_rate if key == "success_rate" else e.metrics.get(key, math.nan) for e in evaluations]
        axis.plot([e.step for e in evaluations], values, "o-", color="tab:green")
        axis.set(xlabel="environment steps", ylabel=label, title=f"Evaluation: {label}")
        if key == "success_rate":
            axis.set_ylim(-0.02, 1.02)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(RunFolder(run_dir).curve, dpi=110)
    plt.close(fig)


def metric_text(name: str, value: float) -> str:
    """An episode metric as printed: a human-normalised score (a fraction) as a percentage."""
    return f"{value:.1%}" if name.endswith("normalized_score") else f"{value:.2f}"


def evaluation_rows(evaluation: man.Evaluation, epsilon: float) -> dict:
    """The summary table's lines of an evaluation: success or the env's metrics, and the return."""
    says_success = not evaluation.metrics and not math.isnan(evaluation.success_rate)
    rows = {"greedy success": f"{evaluation.success_rate:.0%} of {evaluation.episodes} episodes"} if says_success else {}
    rows["greedy mean return" if epsilon == 0 else f"mean return (ε = {epsilon:g})"] = f"{evaluation.mean_return:.2f}"
    for key, value in evaluation.metrics.items():
        rows[key.replace("_", " ")] = metric_text(key, value)
    if not says_success:
        rows["episodes"] = f"{evaluation.episodes} evaluation episodes"
    return rows


def summary_table(title: str, rows: dict) -> Table:
    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    for key, value in rows.items():
        table.add_row(key, value)
    return table


# Typer joins the lines of an epilog and makes each blank line a line break: one example a paragraph
TRAIN_EXAMPLES = """**Examples**

- `man train maze --dims 6`: MAN on the 6-D maze (729 joint actions)

- `man train maze --dims 6 --agent dqn`: the flat DQN baseline

- `man train maze --dims 4 --max-moving 2`: the coupled maze

- `man train atari --game Breakout`: Atari, with Table I's settings

- `man train --resume RUN_DIR --steps N`: go on, or lengthen a finished run
"""


@app.command(epilog=TRAIN_EXAMPLES)
def train(
    ctx: typer.Context,
    env: str = typer.Argument(None, metavar="ENV", show_default=False, help="maze, stack, atari, or any gymnasium id; 'module:Env-v0' imports module first. Not with --resume."),
    dims: int = typer.Option(2, min=1, help="Maze dimensions N (3^N joint actions).", rich_help_panel=MAZE),
    size: int = typer.Option(20, min=2, help="Cells per maze axis.", rich_help_panel=MAZE),
    max_steps: int = typer.Option(40, min=1, help="Maze episode length (truncation).", rich_help_panel=MAZE),
    obs: Observations = typer.Option("relative", help="Maze observation: 'paper' (position, target), or 'relative', which adds target − position (README: 'Environments'). --preset paper: paper.", rich_help_panel=MAZE),
    reward: Rewards = typer.Option("distance", help="Maze reward: 'distance' (the paper's shaping) or 'sparse' (+100 at the target, −10 off the grid, 0 otherwise).", rich_help_panel=MAZE),
    max_moving: int = typer.Option(None, min=1, help="Maze: at most this many axes may move in one step; a joint action that moves more is illegal (−10, episode over). Couples the sub-actions (README: 'Environments'). Default: no limit.", rich_help_panel=MAZE),
    game: str = typer.Option("Boxing", help="Atari game: one of Table I's 12, or any ALE game.", rich_help_panel=ATARI),
    bins: int = typer.Option(None, min=2, help="Discretise each dimension of the env's Box action into this many evenly spaced values, ends included (the locomotion benchmark: 5); trains with the locomotion defaults (README: 'Environments').", rich_help_panel=BOX, show_default=False),
    agent: Agents = typer.Option(MAZE_DEFAULTS.agent, help="Agent: man; the flat dqn and ddqn (Double DQN) baselines; or branch, MAN without the enriched state (independent heads).", rich_help_panel=ALGORITHM),
    target: Targets = typer.Option(MAZE_DEFAULTS.target, help="Reading of the MAN target (README: 'The target').", rich_help_panel=ALGORITHM),
    preset: Presets = typer.Option("default", help="Maze only. 'paper': the paper's 256-512-256 nets, MSE, γ 0.99, 10k burn-in and observation; options given beside it win.", rich_help_panel=ALGORITHM),
    hidden: str = typer.Option(",".join(map(str, MAZE_DEFAULTS.hidden)), help="Hidden widths of each Q-network's head, comma-separated.", rich_help_panel=ALGORITHM),
    shared_torso: bool = typer.Option(MAZE_DEFAULTS.shared_torso, "--shared-torso", help="One torso for all sub-action heads: the Nature CNN on frames, the first hidden layer on flat observations (branch always shares).", rich_help_panel=ALGORITHM),
    lr: float = typer.Option(MAZE_DEFAULTS.lr, help="Adam learning rate.", rich_help_panel=ALGORITHM),
    adam_eps: float = typer.Option(MAZE_DEFAULTS.adam_eps, help="Adam's ε (atari: 1.5e-4).", rich_help_panel=ALGORITHM),
    gamma: float = typer.Option(MAZE_DEFAULTS.gamma, help="Discount γ.", rich_help_panel=ALGORITHM),
    tau: float = typer.Option(MAZE_DEFAULTS.tau, help="Soft target update τ.", rich_help_panel=ALGORITHM),
    target_update_every: int = typer.Option(MAZE_DEFAULTS.target_update_every, min=0, help="If > 0, hard target copy every that many updates instead of τ.", rich_help_panel=ALGORITHM),
    batch_size: int = typer.Option(MAZE_DEFAULTS.batch_size, min=1, help="Minibatch size.", rich_help_panel=ALGORITHM),
    buffer_size: int = typer.Option(MAZE_DEFAULTS.buffer_size, min=1, help="Replay capacity.", rich_help_panel=ALGORITHM),
    learning_starts: int = typer.Option(MAZE_DEFAULTS.learning_starts, min=0, help="The burn-in: steps of uniformly random actions before the first update.", rich_help_panel=ALGORITHM),
    train_every: int = typer.Option(MAZE_DEFAULTS.train_every, min=1, help="Environment steps per gradient update.", rich_help_panel=ALGORITHM),
    eps_start: float = typer.Option(MAZE_DEFAULTS.eps_start, min=0.0, max=1.0, help="ε when the burn-in ends and the decay begins.", rich_help_panel=ALGORITHM),
    eps_end: float = typer.Option(MAZE_DEFAULTS.eps_end, min=0.0, max=1.0, help="ε after the decay.", rich_help_panel=ALGORITHM),
    eps_decay_steps: int = typer.Option(MAZE_DEFAULTS.eps_decay_steps, min=0, help="Steps of the linear ε decay, from --learning-starts on.", rich_help_panel=ALGORITHM),
    explore: Explorations = typer.Option(MAZE_DEFAULTS.explore, help="ε-greedy per sub-action ('sub', Algorithm 1) or per joint action ('joint').", rich_help_panel=ALGORITHM),
    loss: Losses = typer.Option(MAZE_DEFAULTS.loss, help="TD loss (the paper: mse).", rich_help_panel=ALGORITHM),
    steps: int = typer.Option(MAZE_DEFAULTS.steps, min=1, help="Environment steps.", rich_help_panel=RUN),
    seed: int = typer.Option(MAZE_DEFAULTS.seed, min=0, help="Seed of weights, exploration, replay and env.", rich_help_panel=RUN),
    eval_every: int = typer.Option(MAZE_DEFAULTS.eval_every, min=0, help="Greedy evaluation every that many steps (0: at the end only).", rich_help_panel=RUN),
    eval_episodes: int = typer.Option(MAZE_DEFAULTS.eval_episodes, min=1, help="Episodes per evaluation.", rich_help_panel=RUN),
    eval_steps: int = typer.Option(MAZE_DEFAULTS.eval_steps, min=0, help="If > 0, each evaluation also plays whole episodes until this many steps (the locomotion benchmark: 5000).", rich_help_panel=RUN),
    eval_epsilon: float = typer.Option(MAZE_DEFAULTS.eval_epsilon, min=0.0, max=1.0, help="ε of the evaluation episodes (0: greedy).", rich_help_panel=RUN),
    eval_seed: int = typer.Option(MAZE_DEFAULTS.eval_seed, min=0, help="Evaluation episode i resets its env with seed EVAL_SEED + i.", rich_help_panel=RUN),
    device: str = typer.Option(MAZE_DEFAULTS.device, help="auto, cpu or cuda.", rich_help_panel=RUN),
    threads: int = typer.Option(1, min=1, help="torch CPU threads (1 is fastest for these small nets).", rich_help_panel=RUN),
    portable_kernels: bool = typer.Option(False, "--portable-kernels", help="Run on the CPU kernels that every x86-64 CPU has (torch without its vector kernels, MKL's COMPATIBLE path), so that a seed gives the same run on any of them; runs take 1.3 to 2 times as long (README: 'Reproducibility').", rich_help_panel=RUN),
    compile: bool = typer.Option(False, "--compile", help="Compile the update with torch.compile (a GPU: CUDA graphs): faster after seconds to minutes of compiling; results equal to float rounding (README: 'Speed').", rich_help_panel=RUN),
    checkpoint_every: int = typer.Option(10_000, min=0, help="Write checkpoint.pt every that many steps (0: only on Ctrl-C).", rich_help_panel=RUN),
    keep_checkpoint: bool = typer.Option(None, "--keep-checkpoint/--drop-checkpoint", help="Keep checkpoint.pt once the run is done, so that --resume --steps can lengthen it (default: kept, except for atari, whose replay makes it 7 GB).", rich_help_panel=RUN, show_default=False),
    resume: Path = typer.Option(None, help="Continue this run folder from its checkpoint; only --steps (raised), --quiet, --log-every and --keep-checkpoint/--drop-checkpoint may be given beside it.", rich_help_panel=RUN),
    out: Path = typer.Option(None, help="Run folder (default: runs/ENV-AGENT-TIME).", rich_help_panel=RUN),
    force: bool = typer.Option(False, "--force", help="Overwrite the run in --out.", rich_help_panel=RUN),
    quiet: bool = typer.Option(False, "--quiet", help="Print only the summary.", rich_help_panel=RUN),
    log_every: float = typer.Option(30.0, min=1.0, help="Where stdout is not a terminal (nohup, a redirect, a batch job): a progress line every that many seconds.", rich_help_panel=RUN),
    tensorboard: bool = typer.Option(False, "--tensorboard", help="Also log to RUN_DIR/tensorboard/ (the tensorboard extra): the CSVs' columns, loss, ε and steps/s; 'tensorboard --logdir runs' shows every run.", rich_help_panel=RUN),
):
    """Train an agent on an env; writes a run folder (README: 'The run folder').

    The defaults shown are the maze's; stack and atari train with the paper's settings for them,
    any other env with man.Config's, unless an option is given (README: 'Environments').
    """
    given = {name for name in ctx.params if ctx.get_parameter_source(name).name != "DEFAULT"}
    interrupted = stop_signals(ctx)
    plan = resumed_plan(resume, ctx.params, given) if resume is not None else new_plan(ctx.params, given)
    if plan is None:  # a finished run with nothing to continue: left as it is
        return
    trainer, train_env = make_trainer(plan, resume)
    if interrupted:  # in the seconds of making the envs and the agent: nothing is written yet
        typer.echo("man train: interrupted before training started; nothing was written", err=True)
        raise typer.Exit(128 + interrupted[0])
    run_dir = resume if resume is not None else new_run_folder(out, plan.env, trainer.config.agent, force)
    write_config(run_dir, plan, trainer.config)
    final, monitor, part_s = run_live(run_dir, plan, trainer, train_env, quiet, log_every, interrupted)
    write_results(run_dir, plan, trainer, monitor, final, part_s)


# The steps of 'man train': resolve the settings (of a new run, or of the run to resume), make
# the trainer, open the run folder, train with a live display, write the results.


class RunPlan(NamedTuple):
    """What 'man train' is about to run, fresh or resumed: what config.json records."""

    env: str  # the short name or id typed
    env_id: str
    env_kwargs: dict
    settings: dict  # man.Config's fields
    preset: str
    threads: int
    keep_checkpoint: bool
    tensorboard: bool
    portable_kernels: bool
    state: dict | None = None  # the checkpoint of a resumed run

    @property
    def title(self) -> str:
        kwargs = self.env_kwargs
        return f"{self.settings['agent'].upper()} on {env_title(self.env, self.env_kwargs)}"


def new_plan(params: dict, given: set[str]) -> RunPlan:
    """The plan of a new run, from the options of 'man train'."""
    if params["env"] is None:
        fail("give an ENV to train on, or --resume RUN_DIR")
    env_id, env_kwargs, settings = run_settings(params, given)
    keep = params["keep_checkpoint"]
    return RunPlan(params["env"], env_id, env_kwargs, settings, plain(params["preset"]), params["threads"],
                   params["env"] not in DROP_CHECKPOINT if keep is None else keep, params["tensorboard"],
                   params["portable_kernels"])


def resumed_plan(run_dir: Path, params: dict, given: set[str]) -> RunPlan | None:
    """The plan of a run that goes on from its checkpoint: its config.json's, with a larger
    --steps if given; None for a finished run with nothing to continue."""
    folder = RunFolder(run_dir)
    record, state = folder.read_checkpoint()
    changed = sorted(given - {"resume", "steps", "quiet", "keep_checkpoint", "log_every"})
    if changed:
        fail(f"{'ENV' if changed[0] == 'env' else '--' + changed[0].replace('_', '-')} would change the "
             "resumed run: beside --resume only --steps (raised), --quiet, --log-every and --keep-checkpoint/--drop-checkpoint may be given")
    steps = params["steps"] if "steps" in given else record["steps"]
    if steps < record["steps"]:
        fail(f"--steps {steps} is below the run's {record['steps']}: a resumed run can only be lengthened")
    if folder.summary.is_file() and state["step"] >= steps:
        typer.echo(f"{run_dir} is a finished run of {state['step']:,} steps: nothing to continue, nothing changed "
                   "(--steps N, larger, lengthens it)")
        return None
    keep = params["keep_checkpoint"] if "keep_checkpoint" in given else record.get("keep_checkpoint")
    return RunPlan(record["env"], record["env_id"], record["env_kwargs"], {**recorded_settings(record), "steps": steps},
                   record["preset"], record["threads"], record["env"] not in DROP_CHECKPOINT if keep is None else keep,
                   record.get("tensorboard", False), record.get("portable_kernels", False), state)


def make_trainer(plan: RunPlan, resume: Path | None) -> tuple[man.Trainer, gym.Env]:
    """The trainer of the plan (a resumed one at its checkpoint, from run folder ``resume``)
    and its training env."""
    if plan.tensorboard:
        tensorboard_writer()  # a missing package is a usage error now, not after training
    if plan.portable_kernels and not on_portable_kernels():
        fail(f"--portable-kernels: {' '.join(f'{k}={v}' for k, v in PORTABLE_KERNELS.items())} must be set before "
             "torch starts; the man command sets them itself, and here torch started without them")
    torch.set_num_threads(plan.threads)
    train_env = make_env(plan.env_id, plan.env_kwargs)
    eval_env = make_env(plan.env_id, eval_env_kwargs(plan.env, plan.env_kwargs))
    try:
        trainer = man.Trainer(train_env, man.Config(**plan.settings), eval_env)
        trainer.state_dict()  # a checkpoint holds the env: find out now if it cannot, not at Ctrl-C
    except ValueError as error:
        fail(str(error))
    if plan.state is not None:
        if plan.state.get("env_id") != plan.env_id:
            fail(f"--resume {resume}: the checkpoint comes from env {plan.state.get('env_id')!r}, the run's config.json says {plan.env_id!r}")
        try:
            trainer.load_state_dict(plan.state)
        except (ValueError, KeyError, RuntimeError) as error:
            fail(f"--resume {resume}: the checkpoint does not fit the run's config.json ({error})")
    return trainer, train_env


def new_run_folder(out: Path | None, env: str, agent: str, force: bool) -> Path:
    """The folder of a new run, made and emptied of any earlier run's files (--force)."""
    run_dir = run_folder(out, env, agent, force)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        fail(f"--out {run_dir}: cannot make the run folder ({error.strerror})")
    RunFolder(run_dir).clear()  # --force: nothing of the old run may survive beside the new one
    return run_dir


def write_config(run_dir: Path, plan: RunPlan, config: man.Config):
    """config.json: the plan, the settings and the machine. A resumed run keeps the machine it
    started on and lists the others it went on on under ``resumed_on``."""
    folder = RunFolder(run_dir)
    here = {"versions": versions(), "machine": machine(man.resolve_device(config.device))}
    record = {"env": plan.env, "env_id": plan.env_id, "env_kwargs": plan.env_kwargs,
              "eval_env_kwargs": eval_env_kwargs(plan.env, plan.env_kwargs), "preset": plan.preset,
              "threads": plan.threads, "keep_checkpoint": plan.keep_checkpoint, "tensorboard": plan.tensorboard,
              "portable_kernels": plan.portable_kernels,
              **dataclasses.asdict(config), **here}
    if plan.state is not None:
        before = folder.record()
        record.update({key: before[key] for key in ("versions", "machine", "resumed_on") if key in before})
        if "machine" in before and here != {key: before[key] for key in here}:
            record["resumed_on"] = [*before.get("resumed_on", []), here]
    folder.write_json(folder.config, record)


def run_live(run_dir: Path, plan: RunPlan, trainer: man.Trainer, train_env, quiet: bool, log_every: float,
             interrupted: list[int]) -> tuple[man.Evaluation, Monitor, float]:
    """Train to the end with the live display (or plain lines), metrics.csv and eval.csv row
    by row and the checkpoints; returns the final evaluation, the monitor and this part's wall
    time. Ctrl-C or SIGTERM: a checkpoint and the command that resumes; divergence: exit 1."""
    state, config = plan.state, trainer.config
    names, clipped = metric_names(train_env), bool(train_env.metadata.get("clipped_reward"))
    # on a terminal a live display; elsewhere (nohup, a redirect) a plain line every --log-every s
    live_display, plain_lines = not quiet and console.is_terminal, not quiet and not console.is_terminal
    progress = Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), SpeedColumn(),
                        TimeRemainingColumn(), console=console) if live_display else None
    task = progress.add_task(plan.title, total=config.steps, completed=trainer.step) if progress else None
    monitor = Monitor(run_dir, trainer, progress, task, names, (state["metrics"], state["evals"]) if state else ([], []),
                      state.get("best") if state else None, state.get("wall_s", 0.0) if state else 0.0,
                      clipped, log_every if plain_lines else None,
                      tensorboard_writer()(run_dir, trainer.step) if plan.tensorboard else None)
    live = Live(Group(progress, monitor), console=console) if progress else contextlib.nullcontext()
    if plain_lines:
        console.print(f"{plan.title}: {'resumed at step ' + format(trainer.step, ',') + ', ' if state else ''}"
                      f"{config.steps:,} steps; run folder {run_dir}", markup=False, highlight=False, soft_wrap=True)

    def stop() -> bool:  # asked at every step
        monitor.tick()
        return bool(interrupted)

    start = time.perf_counter()
    try:
        with live:
            final = trainer.run(monitor, stop=stop)
        if final is None:  # Ctrl-C or SIGTERM: the current step is done, save it
            monitor.close()
            save_checkpoint(run_dir, trainer, monitor)
            typer.echo(f"interrupted at step {trainer.step:,}; checkpoint written. Resume with: man train --resume {run_dir}", err=True)
            raise typer.Exit(128 + interrupted[0])
    except man.Diverged as error:
        kept = (f"the last good checkpoint is kept in {run_dir}" if RunFolder(run_dir).checkpoint.is_file()
                else "no checkpoint had been written yet")
        typer.echo(f"man train: error: {error}; training stopped, {kept}", err=True)
        raise typer.Exit(1)
    finally:
        monitor.close()
    return final, monitor, time.perf_counter() - start


def write_results(run_dir: Path, plan: RunPlan, trainer: man.Trainer, monitor: Monitor, final: man.Evaluation,
                  part_s: float):
    """The files of a finished run (checkpoint.pt or not, model.pt, summary.json, curve.png),
    every one before the summary table is printed: a reader of stdout who went away costs none."""
    folder = RunFolder(run_dir)
    if plan.keep_checkpoint:
        save_checkpoint(run_dir, trainer, monitor)  # so that --resume --steps can go on from the end
    else:
        folder.checkpoint.unlink(missing_ok=True)
    save_torch(trainer.agent.state_dict(), folder.model)
    steps_done = trainer.step - (plan.state["step"] if plan.state else 0)  # in this part
    wall_s = monitor.wall_s()  # the whole run's, every part of it
    summary = {"success_rate": None if math.isnan(final.success_rate) else final.success_rate, "mean_return": final.mean_return,
               "eval_episodes": final.episodes, "steps": trainer.step, "episodes": trainer.episode,
               "best_step": monitor.best.step, "best_mean_return": monitor.best.mean_return,
               "wall_s": round(wall_s, 2), **({"wall_s_resumed": round(part_s, 2)} if plan.state else {}),
               "steps_per_s": round(steps_done / part_s, 1),
               "device": str(trainer.agent.device), **final.metrics}
    folder.write_json(folder.summary, summary)
    plot(run_dir, monitor.episodes, monitor.evaluations, plan.title, monitor.names, monitor.clipped)
    console.print(summary_table(f"{plan.title}: summary", {
        **evaluation_rows(final, trainer.config.eval_epsilon),
        "steps": f"{trainer.step:,} ({trainer.episode:,} episodes)",
        # summary.json's wall_s is the whole run's; a resumed run's table shows this part's too
        "wall time": f"{wall_s:.1f} s" + (f" (this part {part_s:.1f} s)" if plan.state else ""),
        "steps/s": f"{steps_done / part_s:,.0f}",
        "run folder": str(run_dir),
    }))


# ---------------------------------------------------------------------------------------------
# man eval
# ---------------------------------------------------------------------------------------------


def load_agent(run_dir: Path, record: dict, state: dict, env, device: str) -> tuple[man.Config, man.Agent]:
    """A run's settings and its agent for ``env``, from its config.json (``record``) and weights
    (``state``), as :meth:`RunFolder.read` gives them."""
    try:
        man.check_device(device)  # a device this machine lacks is not the run's fault
    except ValueError as error:
        fail(str(error))
    try:
        config = man.Config(**{**recorded_settings(record), "device": device})
        config.validate()
        agent = man.make_agent(env, config)
        agent.load_state_dict(state)
    except (ValueError, KeyError, RuntimeError) as error:
        fail(f"the run in {run_dir} does not fit this version of man: {error}")
    return config, agent


def say_other_machine(run_dir: Path, record: dict, device: str):
    """A line where the run was trained on another machine than this one (:func:`other_machine`)."""
    note = other_machine(record, device)
    if note is not None:
        console.print(f"[yellow]{run_dir} was trained on another machine ({note}): the same weights can give other results here "
                      "in the last digits (README: 'Reproducibility')[/]", soft_wrap=True)


class TrainedRun(NamedTuple):
    """What :func:`load` gives: a run's agent, its evaluation env and its settings."""

    agent: man.Agent
    env: gym.Env  # the run's evaluation env (Atari: whole games, raw rewards)
    config: man.Config
    record: dict  # the run's config.json


def open_run(run_dir: Path, policy: str = "final", device: str = "cpu") -> TrainedRun:
    """The agent of a run folder with the weights of ``policy`` ('final': model.pt, 'best':
    best.pt), its evaluation env and its settings; a usage error says what is missing or does
    not fit."""
    folder = RunFolder(run_dir)
    record, state = folder.read(folder.weights(policy))
    env = evaluation_env(record)
    config, agent = load_agent(Path(run_dir), record, state, env, device)
    return TrainedRun(agent, env, config, record)


def evaluation_env(record: dict, render_mode: str | None = None) -> gym.Env:
    """The evaluation env of the run whose config.json is ``record``."""
    kwargs = eval_env_kwargs(record["env"], record["env_kwargs"])
    return make_env(record["env_id"], kwargs if render_mode is None else {**kwargs, "render_mode": render_mode})


def load(run_dir: str | Path, policy: str = "final", device: str = "cpu") -> TrainedRun:
    """A trained agent in Python, as 'man eval' plays it (README: 'Python API')::

        agent, env, config, _ = cli.load("runs/maze-man-TIME")
        man.evaluate(agent, env, config.eval_episodes, config.eval_seed, config.eval_epsilon, min_steps=config.eval_steps)

    A run folder that is missing a file, or does not fit this version, is a ValueError."""
    if policy not in WEIGHTS:
        raise ValueError(f"policy {policy!r}: choose 'final' (model.pt) or 'best' (best.pt)")
    try:
        return open_run(Path(run_dir), policy, device)
    except UsageError as error:
        raise ValueError(error.format_message()) from None


@app.command("eval")
def eval_run(
    run_dir: Path = typer.Argument(..., metavar="RUN_DIR", show_default=False, help="A run folder written by 'man train'."),
    episodes: int = typer.Option(None, min=1, help="Episodes (default: the run's --eval-episodes)."),
    seed: int = typer.Option(None, min=0, help="Seed of episode 0 (default: the run's evaluation seed, which repeats its final evaluation)."),
    policy: Policies = typer.Option("final", help="The weights: 'final' (model.pt) or 'best' (best.pt, those of the run's best evaluation)."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    save_images: bool = typer.Option(False, "--save-images", help="Write the last frame of each episode to RUN_DIR/images/ (envs that render rgb_array)."),
):
    """Rebuild a run's env and agent, load its weights and play evaluation episodes."""
    torch.set_num_threads(1)  # the fastest for these small nets, as in 'man train'
    agent, env, config, record = open_run(run_dir, plain(policy), device)
    say_other_machine(run_dir, record, str(agent.device))
    if save_images:
        if "rgb_array" not in env.metadata.get("render_modes", ()):
            fail(f"--save-images: {record['env']} does not render images")
        env.close()
        env = evaluation_env(record, render_mode="rgb_array")  # the same env, drawing its frames
    images = run_dir / "images"
    if save_images:
        images.mkdir(exist_ok=True)

    def save_image(i, env):
        import matplotlib.image

        matplotlib.image.imsave(images / f"episode-{i:03d}.png", env.render())

    # the run's evaluation by default (its episodes and, with --eval-steps, at least its steps)
    min_steps = config.eval_steps if episodes is None else 0
    episodes = episodes or config.eval_episodes
    evaluation = man.evaluate(agent, env, episodes, config.eval_seed if seed is None else seed, config.eval_epsilon,
                              episode_end=save_image if save_images else None, min_steps=min_steps)
    how = "greedy evaluation" if config.eval_epsilon == 0 else "evaluation"
    console.print(summary_table(f"{config.agent.upper()} on {env_title(record['env'], record['env_kwargs'])}: {how} of {WEIGHTS[plain(policy)]}", {
        "run folder": str(run_dir), **evaluation_rows(evaluation, config.eval_epsilon),
        **({"images": f"{evaluation.episodes} PNG in {images}"} if save_images else {}),
    }))


# ---------------------------------------------------------------------------------------------
# man report
# ---------------------------------------------------------------------------------------------

PAPER_STEPS = 10_000_000  # agent steps of the paper's MAN runs (Table I's note)
# Table I's evaluation, after van Hasselt et al. 2016's no-op starts condition: up to 30 no-op
# frames at the start of each episode and episodes of at most 5 minutes (the evaluation env,
# EVAL_KWARGS), ε = 0.05, 100 episodes. REPORT_SEED: episode i resets with seed REPORT_SEED + i,
# episodes that no evaluation during training played (those start at Config.eval_seed).
TABLE_I_EPISODES, TABLE_I_EPSILON, REPORT_SEED = 100, 0.05, 2_000_000


def table_i_score(run_dir: Path, record: dict, policy: str, episodes: int, device: str, progress: Progress) -> float:
    """The run's mean human-normalised score with the weights of ``policy`` over ``episodes``
    fresh episodes of Table I's evaluation. Kept in ``RUN_DIR/report-POLICY.json`` with the
    protocol and the weights file it scored, and reused while both are the same."""
    folder = RunFolder(run_dir)
    weights = folder.weights(policy)
    if not weights.is_file():
        fail(f"{run_dir} has no {WEIGHTS[policy]} (a run from before best.pt was kept: use --policy final)")
    protocol = {"episodes": episodes, "epsilon": TABLE_I_EPSILON, "seed": REPORT_SEED,
                "eval_env_kwargs": eval_env_kwargs(record["env"], record["env_kwargs"]),
                "weights": WEIGHTS[policy], "weights_mtime_ns": weights.stat().st_mtime_ns}
    cache = folder.report(policy)
    if cache.is_file():
        kept = json.loads(cache.read_text())
        if kept.get("protocol") == protocol:
            return kept["mean_normalized_score"]
    env = evaluation_env(record)
    _, agent = load_agent(run_dir, *folder.read(weights), env, device)
    task = progress.add_task(f"{run_dir.name}: {WEIGHTS[policy]}", total=episodes)
    evaluation = man.evaluate(agent, env, episodes, REPORT_SEED, TABLE_I_EPSILON,
                              episode_end=lambda i, env: progress.advance(task))
    score = evaluation.metrics["mean_normalized_score"]
    folder.write_json(cache, {"protocol": protocol, "mean_normalized_score": score,
                              "mean_score": evaluation.metrics["mean_score"]})
    return score


@app.command()
def report(
    run_dirs: list[Path] = typer.Argument(..., metavar="RUN_DIR...", show_default=False, help="Run folders of 'man train atari'."),
    policy: Policies = typer.Option("best", help="The weights scored: 'best' (best.pt, the run's best evaluation during training, as van Hasselt et al. report) or 'final' (model.pt)."),
    episodes: int = typer.Option(TABLE_I_EPISODES, min=1, help="Fresh evaluation episodes per run (Table I: 100)."),
    device: str = typer.Option("auto", help="auto, cpu or cuda."),
    csv_out: Path = typer.Option(None, "--csv", help="Also write the table as CSV."),
):
    """Table I: our human-normalised Atari scores beside the paper's DQN, DDQN and MAN.

    Each run is scored afresh under Table I's evaluation (README: 'Atari'); runs that differ in
    a setting other than the game and the seed get columns of their own.
    """
    torch.set_num_threads(1)
    records = []
    for run_dir in run_dirs:
        folder = RunFolder(run_dir)
        if not folder.finished():
            fail(f"{run_dir} is not a finished run folder (no config.json or summary.json)")
        record = folder.record()
        if record.get("env") != "atari" or record.get("env_kwargs", {}).get("game") not in envs.ATARI_SCORES:
            fail(f"{run_dir} is not a run of one of Table I's games ('man train atari --game NAME')")
        records.append(RunRecord(run_dir, record, folder.read_summary(), []))
        say_other_machine(run_dir, record, man.resolve_device(device))
    varying = [name for name in varying_settings(records) if name not in ("env_kwargs", "steps")]
    ours: dict[tuple[str, str], list[tuple[float, int]]] = {}  # (game, column) -> (score, steps) per run
    with Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(), TimeRemainingColumn(),
                  console=console, transient=True) as progress:
        for run in records:
            label = curve_label(run.config, varying) + (" shared torso" if run.config.get("shared_torso") and "shared_torso" not in varying else "")
            score = table_i_score(run.run_dir, run.config, plain(policy), episodes, device, progress)
            ours.setdefault((run.config["env_kwargs"]["game"], label), []).append((score, run.summary["steps"]))
    agents = list(dict.fromkeys(label for _, label in sorted(ours, key=lambda key: key[1])))
    games = [game for game in envs.ATARI_SCORES if any(g == game for g, _ in ours)]
    columns = [f"paper {name.upper()}" for name in ("dqn", "ddqn", "man")] + [f"ours {agent}" for agent in agents]
    cells = {game: [envs.PAPER_TABLE_I[game][name] for name in ("dqn", "ddqn", "man")] for game in games}
    steps = {}
    for game in games:
        for agent in agents:
            runs = ours.get((game, agent), [])
            cells[game].append(100 * sum(s for s, _ in runs) / len(runs) if runs else math.nan)
            steps[game, agent] = sorted({n for _, n in runs})
    weights = "the best evaluation's weights (best.pt)" if plain(policy) == "best" else "the final weights (model.pt)"
    table = Table(title=f"Table I: human-normalised score, %. Ours: {weights}, {episodes} fresh episodes each, "
                        f"no-op starts, ε {TABLE_I_EPSILON}, at most 5 minutes (paper: DQN/DDQN 50M frames, MAN 10M agent steps)",
                  title_justify="left")
    table.add_column("game", style="bold")
    for column in columns:
        table.add_column(column, justify="right")
    table.add_column("our agent steps")
    rows = []
    for game in games:
        labels = [f"{agent}: {', '.join(f'{n:,}' for n in steps[game, agent])}" + (" (short run)" if steps[game, agent] and max(steps[game, agent]) < PAPER_STEPS else "")
                  for agent in agents if steps[game, agent]]
        rows.append([game, *cells[game], "; ".join(labels)])
    for name, reduce in (("mean", statistics.mean), ("median", statistics.median)):
        values = [reduce([cells[g][i] for g in games if not math.isnan(cells[g][i])] or [math.nan]) for i in range(len(columns))]
        rows.append([f"{name} ({len(games)} games)", *values, ""])
    for row in rows:
        table.add_row(row[0], *(f"{v:.1f}" if not math.isnan(v) else "–" for v in row[1:-1]), row[-1])
    console.print(table)
    console.print(f"paper, all 12 games: mean DQN {envs.PAPER_TABLE_I_MEAN['dqn']} %, DDQN {envs.PAPER_TABLE_I_MEAN['ddqn']} %, "
                  f"MAN {envs.PAPER_TABLE_I_MEAN['man']} %; median {envs.PAPER_TABLE_I_MEDIAN['dqn']} / "
                  f"{envs.PAPER_TABLE_I_MEDIAN['ddqn']} / {envs.PAPER_TABLE_I_MEDIAN['man']} %")
    if csv_out is not None:
        with open(csv_out, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["game", *columns, "our_agent_steps"])
            writer.writerows(rows)


# ---------------------------------------------------------------------------------------------
# man compare, man plot
# ---------------------------------------------------------------------------------------------

# the options of 'man compare' that name a grid axis; every other 'man train' option given to
# it goes to every run unchanged
COMPARE_OWNS = ("env", "agent", "target", "seed", "dims", "game", "lr", "steps", "out", "force", "quiet", "resume", "ray")


def comma_list(text: str | None, kind, option: str) -> list | None:
    """``"2,3,4"`` -> ``[2, 3, 4]``; None stays None."""
    if text is None:
        return None
    try:
        values = [kind(item) for item in text.split(",")]
    except ValueError:
        fail(f"{option} {text!r} is not a comma-separated list of {kind.__name__} values")
    return values


def sweep_options(sweeps: list[str]) -> dict[str, list[str]]:
    """``["gamma=0.5,0.99", "obs=paper,relative"]`` -> ``{"gamma": ["0.5", "0.99"], ...}``: the
    'man train' options of ``man compare --sweep`` and their values, as typed."""
    command = typer.main.get_command(app).commands["train"]
    options = {param.name for param in command.params if param.param_type_name == "option"}
    swept = {}
    for text in sweeps:
        name, _, values = text.partition("=")
        name = name.strip().removeprefix("--").replace("-", "_")
        if not values or name not in options:
            fail(f"--sweep {text!r}: give OPTION=V1,V2,... with OPTION a 'man train' option (e.g. gamma=0.5,0.99)")
        if name in COMPARE_OWNS or name in swept:
            fail(f"--sweep {text!r}: {name} is set by man compare's own options or another --sweep")
        swept[name] = [value.strip() for value in values.split(",")]
    return swept


class Job(NamedTuple):
    """One run of a comparison: its folder and the 'man train' arguments that make it."""

    name: str
    run_dir: Path
    args: list[str]
    env_id: str
    env_kwargs: dict
    settings: dict  # man.Config's fields, as run_settings resolves them from args
    cost: float  # a rough guess, for the order: the larger mazes first, MAN and branch before the flat agents

    @property
    def steps(self) -> int:
        return self.settings["steps"]


def train_context(args: list[str]) -> tuple[dict, set[str]]:
    """Every option's value that ``args`` give to 'man train', and the names of those typed,
    parsed by its own parser: a bad option is the same usage error as there."""
    command = typer.main.get_command(app).commands["train"]
    try:
        ctx = command.make_context("train", list(args))
    except ClickException as error:
        fail(f"{error.format_message()} (in the options of the runs)")
    return ctx.params, {name for name in ctx.params if ctx.get_parameter_source(name).name != "DEFAULT"}


def train_params(args: list[str]) -> dict:
    """{name: value} of the 'man train' options that ``args`` type."""
    params, given = train_context(args)
    return {name: plain(value) for name, value in params.items() if name in given}


def gigabytes(n: float) -> str:
    return f"{n / 1e9:,.1f} GB" if n >= 1e9 else f"{n / 1e6:,.0f} MB"


# the memory of a run beside its replay buffer: torch, the env and the networks (an Atari run
# on the CPU measured 0.5 GB at its peak; a CUDA context takes more of the host's memory)
RUN_MEMORY = 2_000_000_000


def check_replay_memory(jobs: list[Job], workers: int):
    """Refuse, before any run starts, a comparison whose runs at once would need more memory,
    once their replay buffers are full, than the machine has (the largest runs counted)."""
    memory = man.memory_bytes("cpu")
    if memory is None or not jobs:
        return
    per_spec, needs = {}, []
    for job in jobs:
        spec = (job.env_id, json.dumps(job.env_kwargs, sort_keys=True), job.settings["buffer_size"])
        if spec not in per_spec:
            env = make_env(job.env_id, job.env_kwargs)
            obs_shape, nvec = man.env_spaces(env)
            masked = man.env_mask(env.reset(seed=0)[1]) is not None
            env.close()
            per_spec[spec] = man.buffer_bytes(man.make_buffer(job.settings["buffer_size"], obs_shape, nvec, masked))
        needs.append(per_spec[spec])
    largest = [replay + RUN_MEMORY for replay in sorted(needs, reverse=True)]
    at_once = min(workers, len(jobs))
    if sum(largest[:at_once]) > memory:
        fits = max(k for k in range(at_once + 1) if sum(largest[:k]) <= memory)
        fail(f"{at_once} runs at once would need up to {gigabytes(sum(largest[:at_once]))} ({gigabytes(max(needs))} "
             f"of replay memory the largest run, and {gigabytes(RUN_MEMORY)} a run beside it), more than the "
             f"{gigabytes(memory)} of this machine: "
             + (f"--jobs {fits} fits" if fits else "one run alone does not fit; lower --buffer-size"))


def recorded_value(record: dict, name: str):
    if name == "hidden":
        return ",".join(map(str, record["hidden"]))
    return record[name] if name in record else record.get("env_kwargs", {}).get(name)


def changed_setting(record: dict, job: Job) -> tuple[str, object] | None:
    """The first option of ``job`` that the run of ``record`` (its config.json) has another value
    of, with the job's value; None if the run has the job's settings."""
    for name, value in train_params(job.args).items():
        if name not in ("env", "out", "force", "quiet", "log_every", "tensorboard") and recorded_value(record, name) != value:
            return name, value
    return None


def finished_run(job: Job) -> bool:
    """Whether ``job.run_dir`` holds this run, finished. A finished run made with other
    settings is a usage error: its folder would be overwritten only with --force."""
    folder = RunFolder(job.run_dir)
    if not folder.finished():
        return False
    record = folder.record()
    changed = changed_setting(record, job)
    if changed is not None:
        name, value = changed
        fail(f"{job.run_dir} holds a finished run with {name} = {recorded_value(record, name)!r}, not {value!r}; "
             "choose another --out, or --force to run it again")
    return True


def resumed(job: Job) -> Job:
    """The job as it goes on: an unfinished run of these settings with a checkpoint resumes
    from it (the same command continues an interrupted comparison); any other starts afresh."""
    folder = RunFolder(job.run_dir)
    if not folder.checkpoint.is_file() or not folder.config.is_file():
        return job
    if changed_setting(folder.record(), job) is not None:
        return job
    return job._replace(args=["--resume", str(job.run_dir), "--quiet"])


def result_line(run_dir: Path) -> str:
    folder = RunFolder(run_dir)
    summary, record = folder.read_summary(), folder.record()
    parts = [f"return {summary['mean_return']:.1f}"]
    means = [key for key in summary if key.startswith("mean_") and key != "mean_return"]
    parts += [f"{key[5:].replace('_', ' ')} {metric_text(key, summary[key])}" for key in means] or (
        [f"success {summary['success_rate']:.0%}"] if summary["success_rate"] is not None else [])
    return f"{' · '.join(parts)} · {summary['wall_s']:.0f} s ({record['steps']:,} steps)"


def job_ended(progress: Progress, job: Job, code) -> bool:
    """Print a run's end, its result or why it failed (``code``: the exit code of 'man train',
    or what went wrong around it), with the last line of its train.log; True if it finished."""
    folder = RunFolder(job.run_dir)
    if code == 0 and folder.summary.is_file():
        progress.console.print(f"[green]✓[/] {job.name}: {result_line(job.run_dir)}")
        return True
    last = (folder.log.read_text().strip().splitlines() or [""])[-1] if folder.log.is_file() else ""
    progress.console.print(f"[red]✗[/] {job.name} failed ({f'exit {code}' if isinstance(code, int) else code}): {last}")
    return False


def runs_progress(quiet: bool) -> Progress:
    """The display of 'man compare': a bar per run under way and one for all."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=console, disable=quiet)


def run_jobs(jobs: list[Job], workers: int, quiet: bool) -> list[Job]:
    """Run the jobs as 'man train' processes, ``workers`` at a time, by ``cost``, with a
    progress bar per run and one for all; returns the jobs that failed. Each run's output
    goes to RUN_DIR/train.log."""
    pending = deque(sorted(jobs, key=lambda job: -job.cost))
    active: dict[str, tuple] = {}  # name -> (process, task, log file, job)
    failed = []
    progress = runs_progress(quiet)
    overall = progress.add_task("runs", total=len(jobs))
    command = [sys.executable, str(Path(__file__).resolve()), "train"]  # this very man, whatever the cwd
    try:
        with progress:
            while pending or active:
                while pending and len(active) < workers:
                    job = pending.popleft()
                    job.run_dir.mkdir(parents=True, exist_ok=True)
                    log = open(RunFolder(job.run_dir).log, "w")
                    process = subprocess.Popen([*command, *job.args], stdout=log, stderr=subprocess.STDOUT)
                    active[job.name] = (process, progress.add_task(job.name, total=job.steps), log, job)
                for name, (process, task, log, job) in list(active.items()):
                    progress.update(task, completed=RunFolder(job.run_dir).last_step())
                    if process.poll() is None:
                        continue
                    log.close()
                    progress.remove_task(task)
                    progress.advance(overall)
                    del active[name]
                    if not job_ended(progress, job, process.returncode):
                        failed.append(job)
                time.sleep(0.25)
    except KeyboardInterrupt:  # the runs got the Ctrl-C too: each saves a checkpoint and stops
        for process, *_ in active.values():
            process.wait()
        typer.echo(f"interrupted; {len(active) + len(pending)} runs unfinished. The same command goes on "
                   "(finished runs are kept, unfinished ones resume from their checkpoints)", err=True)
        raise typer.Exit(130)
    return failed


# man compare --ray: every run a Ray task, placed by Ray across the cluster. The run folders are
# written by the workers straight into --out, which must be on a filesystem that every node
# shares (on one machine it is): then a run killed with its worker resumes from the checkpoint
# that it left there, and the driver draws the figures from the same folders.
RAY_RETRIES = 3  # attempts after a worker dies, each resuming from the last checkpoint


def as_a_run_process():
    """In the 'man train' process of a Ray task, before it starts (Linux). Ray's worker blocks
    signals in its threads, and a child inherits the mask: unblock them, or the run never sees
    the Ctrl-C that stops it at a checkpoint. And SIGKILL the run when the worker dies
    (PR_SET_PDEATHSIG), so that the retried task never finds it still writing the folder."""
    import ctypes

    signal.pthread_sigmask(signal.SIG_SETMASK, set())
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # 1: PR_SET_PDEATHSIG
    except (AttributeError, OSError):
        pass  # not Linux: a killed worker may leave its run going until it ends


def train_task(job: Job) -> int:
    """One run of 'man compare --ray', on whatever node Ray placed it: a 'man train' process
    in the job's run folder (output appended to train.log). A retried task, whose first worker
    died, finds the checkpoint of that attempt and resumes from it. The driver's Ctrl-C comes
    as the file RUN_DIR/stop, on the filesystem that the nodes share: the run then gets Ctrl-C,
    writes a checkpoint and stops. Returns the exit code of 'man train'."""
    job = resumed(job)
    folder = RunFolder(job.run_dir)
    folder.path.mkdir(parents=True, exist_ok=True)
    folder.stop.unlink(missing_ok=True)  # left by an earlier, interrupted command
    with open(folder.log, "a") as log:
        process = subprocess.Popen([sys.executable, "-m", "cli", "train", *job.args], stdout=log,
                                   stderr=subprocess.STDOUT, preexec_fn=as_a_run_process)
        while process.poll() is None:
            if folder.stop.exists():
                process.send_signal(signal.SIGINT)
                process.wait()
                folder.stop.unlink(missing_ok=True)
                break
            time.sleep(0.2)
        return process.returncode


def absolute(job: Job) -> Job:
    """The job with its run folder as an absolute path, in its arguments too: a Ray worker
    does not start in the driver's working directory."""
    run_dir = job.run_dir.resolve()
    args = [str(run_dir) if i and job.args[i - 1] in ("--out", "--resume") else arg for i, arg in enumerate(job.args)]
    return job._replace(run_dir=run_dir, args=args)


def run_jobs_on_ray(jobs: list[Job], address: str, cpus: float, gpus: float, workers: int, quiet: bool) -> list[Job]:
    """Run the jobs as Ray tasks of ``cpus`` CPUs and ``gpus`` GPUs each (fractions allowed),
    with a progress bar per run in progress and one for all; returns the jobs that failed.
    ``address``: 'local' starts Ray on this machine with room for ``workers`` runs at once;
    anything else is the address of a running cluster ('auto': the one this machine is in)."""
    try:
        import ray
    except ModuleNotFoundError:
        fail(f"--ray needs the ray package: {pip_hint('ray')}")
    local = address == "local"
    ray.init(address=None if local else address, num_cpus=math.ceil(workers * cpus) if local else None,
             log_to_driver=False, include_dashboard=False, logging_level="ERROR")
    resources = ray.cluster_resources()
    for name, need in (("CPU", cpus), ("GPU", gpus)):
        if need > resources.get(name, 0):  # the tasks would wait for ever
            ray.shutdown()
            fail(f"--{name.lower()}s-per-run {need:g}: the Ray cluster has {resources.get(name, 0):g} {name}s in all")
    # Ray pickles a function and its types by reference when their module imports on the
    # workers: the module 'cli', not '__main__' (python -m cli, python cli.py)
    module = importlib.import_module("cli")
    task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=RAY_RETRIES)(module.train_task)
    pending = {task.remote(module.Job(*job)): job for job in sorted(jobs, key=lambda job: -job.cost)}
    failed = []
    progress = runs_progress(quiet)
    overall = progress.add_task("runs on Ray", total=len(jobs))
    bars: dict[str, object] = {}  # the runs under way: the first that wrote a metrics.csv row
    try:
        with progress:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=len(pending), timeout=0.25)
                for ref in done:
                    job = pending.pop(ref)
                    try:
                        code = ray.get(ref)
                    except ray.exceptions.RayError as error:  # the worker died more than RAY_RETRIES times
                        code = f"Ray: {type(error).__name__}"
                    if job.name in bars:
                        progress.remove_task(bars.pop(job.name))
                    progress.advance(overall)
                    if not job_ended(progress, job, code):
                        failed.append(job)
                for job in pending.values():
                    step = RunFolder(job.run_dir).last_step()
                    if step and job.name not in bars:
                        bars[job.name] = progress.add_task(job.name, total=job.steps)
                    if job.name in bars:
                        progress.update(bars[job.name], completed=step)
    except KeyboardInterrupt:  # the queued tasks are cancelled; each run under way writes a checkpoint and stops
        started = {ref: job for ref, job in pending.items() if RunFolder(job.run_dir).log.is_file()}
        for ref, job in pending.items():
            if ref not in started:
                ray.cancel(ref)
        for job in started.values():
            RunFolder(job.run_dir).stop.touch()
        ray.wait(list(started), num_returns=len(started), timeout=120)
        unfinished = [job for job in pending.values() if not RunFolder(job.run_dir).summary.is_file()]
        typer.echo(f"interrupted; {len(unfinished)} runs unfinished. The same command goes on "
                   "(finished runs are kept, unfinished ones resume from their checkpoints)", err=True)
        raise typer.Exit(130)
    finally:
        ray.shutdown()
    return failed


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def compare(
    ctx: typer.Context,
    env: str = typer.Argument(..., metavar="ENV", show_default=False, help="maze, stack, atari, or any gymnasium id."),
    agents: str = typer.Option("man,dqn,ddqn", help="Agents, comma-separated: man, dqn, ddqn, branch."),
    targets: str = typer.Option(None, help="MAN's target readings, comma-separated (default: paper); the other agents have one."),
    seeds: int = typer.Option(3, min=1, help="Seeds 0..N-1 of every pairing."),
    dims: str = typer.Option(None, help="Maze dimensions, comma-separated (maze only)."),
    game: str = typer.Option(None, help="Atari games, comma-separated (atari only)."),
    lr: str = typer.Option(None, help="Learning rates, comma-separated: a sweep (default: the env's)."),
    steps: int = typer.Option(None, min=1, help="Environment steps of every run (default: the env's)."),
    sweep: list[str] = typer.Option(None, metavar="OPTION=V1,V2", help="Run every value of this 'man train' option, e.g. gamma=0.5,0.99 (repeatable: every combination)."),
    jobs: int = typer.Option(os.cpu_count() or 1, min=1, help="Runs at once, one process each (default: the cores)."),
    out: Path = typer.Option(None, help="Folder of the runs, figures and summary (default: runs/compare-ENV)."),
    force: bool = typer.Option(False, "--force", help="Run again the runs that DIR already holds."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
    ray_address: str = typer.Option(None, "--ray", metavar="ADDRESS", help="Run every pairing as a Ray task (the ray extra): 'local' starts Ray here; 'auto' or an address joins a cluster, whose nodes must share --out (README: 'Comparisons on a cluster')."),
    cpus_per_run: float = typer.Option(1.0, min=0.0, help="--ray: the CPUs each run asks Ray for."),
    gpus_per_run: float = typer.Option(0.0, min=0.0, help="--ray: the GPUs each run asks Ray for (fractions share one)."),
):
    """Run every pairing of agents, seeds, dimensions and learning rates as ordinary run folders
    under --out, in parallel; then draw the figures and the summary table ('man plot').

    Any other 'man train' option (e.g. --eval-episodes 50) is passed to every run. Finished
    runs in --out are reused, so the same command resumes an interrupted comparison.
    """
    extra = list(ctx.args)
    owned = [arg for arg in extra if arg.startswith("--") and arg[2:].split("=")[0].replace("-", "_") in COMPARE_OWNS]
    if owned:
        fail(f"{owned[0]} is not a 'man train' option here: compare sets it for each run")
    agent_list = comma_list(agents, str, "--agents")
    for name in agent_list:
        if name not in man.AGENTS:
            fail(f"--agents: unknown agent {name!r}; choose from {', '.join(man.AGENTS)}")
    target_list = comma_list(targets, str, "--targets")
    for name in target_list or ():
        if name not in man.TARGETS:
            fail(f"--targets: unknown target {name!r}; choose from {', '.join(man.TARGETS)}")
    dims_list, game_list, lr_list = comma_list(dims, int, "--dims"), comma_list(game, str, "--game"), comma_list(lr, float, "--lr")
    if dims_list is not None and env != "maze":
        fail("--dims only applies to 'man compare maze'")
    if game_list is not None and env != "atari":
        fail("--game only applies to 'man compare atari'")
    swept = sweep_options(sweep or [])
    out = out or Path("runs") / f"compare-{env}"
    # every pairing; the target readings are MAN's only
    grid = [(d, g, a, t, rate, values, s)
            for d, g, a in itertools.product(dims_list or [None], game_list or [None], agent_list)
            for t in (target_list or [None] if a == "man" else [None])
            for rate, values, s in itertools.product(lr_list or [None], itertools.product(*swept.values()), range(seeds))]
    jobs_all = []
    for d, g, a, t, rate, values, s in grid:
        parts = [env.replace("/", "_").replace(":", "_"), *([f"{d}d"] if d is not None else []),
                 *([g] if g is not None else []), a, *([t] if t is not None else []),
                 *([f"lr{rate:g}"] if rate is not None else []),
                 *(f"{name.replace('_', '')}{value}" for name, value in zip(swept, values)), f"s{s}"]
        name = "-".join(parts)
        args = [env, "--agent", a, "--seed", str(s), "--out", str(out / name), "--force", "--quiet",
                *(["--dims", str(d)] if d is not None else []), *(["--game", g] if g is not None else []),
                *(["--target", t] if t is not None else []), *(["--lr", repr(rate)] if rate is not None else []),
                *(["--steps", str(steps)] if steps is not None else []),
                *(arg for name, value in zip(swept, values) for arg in (f"--{name.replace('_', '-')}", value)), *extra]
        env_id, env_kwargs, settings = run_settings(*train_context(args))  # a bad option or value fails here, once
        try:
            man.Config(**settings).validate()
        except ValueError as error:
            fail(f"{error} (in the options of the runs)")
        jobs_all.append(Job(name, out / name, args, env_id, env_kwargs, settings,
                            cost=(d or 1) * (1.5 if a in ("man", "branch") else 1)))
    unfinished = jobs_all if force else [job for job in jobs_all if not finished_run(job)]
    check_replay_memory(unfinished, jobs if ray_address in (None, "local") else 1)  # a cluster's nodes: one run each at least
    to_run = unfinished if force else [resumed(job) for job in unfinished]
    reused, resuming = len(jobs_all) - len(to_run), sum(job.args[0] == "--resume" for job in to_run)
    console.print(f"[bold]man compare {env}[/]: {len(jobs_all)} runs in {out}"
                  + (f" ({reused} finished before, reused)" if reused else "")
                  + (f" ({resuming} resumed from their checkpoints)" if resuming else "")
                  + (f", {min(jobs, len(to_run))} at a time" if to_run else ""))
    if not to_run:
        failed = []
    elif ray_address is None:
        failed = run_jobs(to_run, jobs, quiet)
    else:
        failed_names = {job.name for job in run_jobs_on_ray([absolute(job) for job in to_run], ray_address,
                                                            cpus_per_run, gpus_per_run, jobs, quiet)}
        failed = [job for job in to_run if job.name in failed_names]
    finished = [job.run_dir for job in jobs_all if job not in failed]
    if finished:
        draw_comparison(finished, out)
    if failed:
        typer.echo(f"man compare: {len(failed)} of {len(jobs_all)} runs failed; see train.log in their folders: "
                   + ", ".join(job.name for job in failed), err=True)
        raise typer.Exit(1)


def find_runs(paths: list[Path]) -> list[Path]:
    """Finished run folders: each path is one, or a folder of them (one level down)."""
    runs = []
    for path in paths:
        if RunFolder(path).config.is_file():
            runs.append(path)
        elif path.is_dir():
            runs += sorted(child for child in path.iterdir() if RunFolder(child).config.is_file())
        else:
            fail(f"{path} is not a run folder or a folder of runs")
    finished = [run for run in runs if RunFolder(run).finished() and RunFolder(run).evals.is_file()]
    if not finished:
        fail(f"no finished run folder (config.json, eval.csv, summary.json) in {', '.join(map(str, paths))}")
    skipped = len(runs) - len(finished)
    if skipped:
        console.print(f"[yellow]{skipped} unfinished run folders left out[/]")
    return finished


class RunRecord(NamedTuple):
    run_dir: Path
    config: dict
    summary: dict
    evals: list[dict]  # eval.csv rows, numbers


def read_record(run_dir: Path) -> RunRecord:
    folder = RunFolder(run_dir)
    return RunRecord(run_dir, folder.record(), folder.read_summary(), folder.read_evals())


# settings that never make two runs different curves
NOT_A_SETTING = ("seed", "device", "threads", "checkpoint_every", "versions", "machine", "resumed_on", "env_id",
                 "eval_env_kwargs")


def panel_title(config: dict, varying: set[str]) -> str:
    """``maze 4-D``, ``atari Boxing``, ``stack``; other env options only where they vary."""
    kwargs = config.get("env_kwargs", {})
    return env_title(config["env"], kwargs) + "".join(f", {k.replace('_', ' ')} {v}" for k, v in kwargs.items()
                                                       if k in varying - {"dims", "game", "bins", "env"})


def metric_label(metric: str) -> str:
    """eval.csv's column -> the figure's name: ``mean_return`` -> ``return``, ``success_rate``
    -> ``success``, ``mean_height`` -> ``height``."""
    return "success" if metric == "success_rate" else metric.removeprefix("mean_")


def curve_label(config: dict, varying: list[str]) -> str:
    """The agent, and the settings that tell this curve from the others of its panel."""
    label = config["agent"].upper()
    for name in varying:
        if name == "target" and config["agent"] == "man":
            label += f" {config['target']}"
        elif name not in ("agent", "target"):
            value = config[name]
            label += f" {name.replace('_', ' ')} {','.join(map(str, value)) if isinstance(value, list) else f'{value:g}' if isinstance(value, float) else value}"
    return label


def mean_std(values: list[float]) -> tuple[float, float]:
    """Mean and sample standard deviation (0 for one value)."""
    return statistics.mean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def over_seeds(members: list[RunRecord], metric: str) -> list[tuple[int, int, float, float]]:
    """``(step, seeds, mean, std)`` of ``metric`` at each evaluation step of a curve's runs."""
    points = []
    for step in sorted({row["step"] for m in members for row in m.evals}):
        values = [row[metric] for m in members for row in m.evals if row["step"] == step and metric in row]
        if values:
            points.append((int(step), len(values), *mean_std(values)))
    return points


def format_mean_std(metric: str, values: tuple[float, float]) -> str:
    mean, std = values
    if metric == "success_rate":
        return f"{mean:.0%} ± {std:.0%}"
    return f"{metric_text(metric, mean)} ± {metric_text(metric, std)}"


def differs(records: list[RunRecord], value: Callable[[RunRecord], object]) -> bool:
    """Whether ``value(record)`` is not the same for all the records."""
    return len({json.dumps(value(r)) for r in records}) > 1


def varying_settings(members: list[RunRecord]) -> list[str]:
    """The settings in which the runs of one panel differ (``target`` among MAN runs only:
    the other agents record it but do not use it)."""
    varying = []
    for name in members[0].config:
        used = [r for r in members if name != "target" or r.config["agent"] == "man"]
        if name not in NOT_A_SETTING and differs(used, lambda r: r.config.get(name)):
            varying.append(name)
    return varying


def draw_comparison(run_dirs: list[Path], out: Path):
    """The figures and the summary of a comparison: one PNG per evaluation metric (return,
    then success or the env's episode metrics), a panel per env setting (the maze's
    dimensions), a curve per agent setting with mean ± std over seeds; summary.csv and a
    rich table of the final evaluations."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    records = [read_record(run_dir) for run_dir in run_dirs]
    records.sort(key=lambda r: (r.config["env"], r.config.get("env_kwargs", {}).get("dims", 0),
                                man.AGENTS.index(r.config["agent"]), r.config["target"], r.config["lr"]))
    env_options = {k for r in records for k in r.config.get("env_kwargs", {})}
    varying_env = {k for k in env_options if differs(records, lambda r: r.config.get("env_kwargs", {}).get(k))}
    panels: dict[str, list[RunRecord]] = {}
    for record in records:
        panels.setdefault(panel_title(record.config, varying_env), []).append(record)
    groups: dict[tuple[str, str], list[RunRecord]] = {}  # (panel, curve) -> the seeds
    for title, members in panels.items():
        varying = varying_settings(members)
        for record in members:
            groups.setdefault((title, curve_label(record.config, varying)), []).append(record)
    columns = [key for key in records[0].evals[0] if key not in ("step", "episodes")]
    metrics = ["mean_return", *[key for key in columns if key.startswith("mean_") and key != "mean_return"]]
    if len(metrics) == 1 and any("success_rate" in row for r in records for row in r.evals):  # where the env says
        metrics.append("success_rate")
    labels = list(dict.fromkeys(curve for _, curve in groups))  # in the order of man.AGENTS
    palette = plt.get_cmap("tab10" if len(labels) <= 10 else "tab20").colors
    colours = {label: palette[i % len(palette)] for i, label in enumerate(labels)}
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for metric in metrics:
        name = metric_label(metric)
        columns_n = min(len(panels), 5)
        rows_n = math.ceil(len(panels) / columns_n)
        height = max(3.4 * rows_n, 0.8 + 0.2 * len(labels))  # room for the legend
        fig, axes = plt.subplots(rows_n, columns_n, figsize=(4.2 * columns_n + 2.5, height),
                                 squeeze=False, layout="constrained")
        for axis, title in zip(axes.flat, panels):
            for (panel, curve), members in groups.items():
                if panel != title:
                    continue
                x, _, mean, std = (list(column) for column in zip(*over_seeds(members, metric)))
                axis.plot(x, mean, color=colours[curve], label=curve, marker="o" if len(x) == 1 else None)  # one point: a dot
                axis.fill_between(x, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)],
                                  color=colours[curve], alpha=0.2, linewidth=0)
            axis.set(title=title, xlabel="environment steps", ylabel=f"evaluation {name.replace('_', ' ')}")
        for axis in list(axes.flat)[len(panels):]:
            axis.set_visible(False)
        handles = {label: handle for axis in axes.flat for handle, label in zip(*axis.get_legend_handles_labels())}
        fig.legend(handles.values(), handles.keys(), loc="outside right upper", fontsize="small")  # every panel's curves
        fig.suptitle(f"{name.replace('_', ' ')} of the evaluations, mean ± std over seeds")
        fig.savefig(out / f"{name}.png", dpi=110)
        plt.close(fig)
        written.append(f"{name}.png")

    table = Table(title="Final evaluation, mean ± std over seeds", title_justify="left")
    for column in ("env", "agent", "seeds", *map(metric_label, metrics), "return (all evaluations)", "wall s per run"):
        numbers = column not in ("env", "agent")  # a number never breaks across lines; the names wrap instead
        table.add_column(column, justify="right" if numbers else "left", no_wrap=numbers)
    header = ["env", "agent", "seeds", "steps"]
    for metric in [*metrics, "auc_return"]:
        header += [f"{metric}_mean", f"{metric}_std"]
    header += ["wall_s_mean", "wall_s_total"]
    rows = []
    for (panel, curve), members in groups.items():
        finals = [mean_std([m.summary.get(metric, math.nan) for m in members]) for metric in metrics]
        auc = mean_std([statistics.mean(row["mean_return"] for row in m.evals) for m in members])
        walls = [m.summary["wall_s"] for m in members]
        table.add_row(panel, curve, str(len(members)), *(format_mean_std(m, ms) for m, ms in zip(metrics, finals)),
                      format_mean_std("mean_return", auc), f"{statistics.mean(walls):.0f}")
        rows.append([panel, curve, len(members), members[0].summary["steps"],
                     *(round(x, 4) for ms in [*finals, auc] for x in ms), round(statistics.mean(walls), 1), round(sum(walls), 1)])
    with open(out / "summary.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)
    with open(out / "evaluations.csv", "w", newline="") as f:  # every evaluation, not only the last
        writer = csv.writer(f)
        writer.writerow(["env", "agent", "seeds", "step", *(f"{m}_{s}" for m in metrics for s in ("mean", "std"))])
        for (panel, curve), members in groups.items():
            points = {metric: {step: point for step, *point in over_seeds(members, metric)} for metric in metrics}
            for step, (seeds, *_) in points["mean_return"].items():
                writer.writerow([panel, curve, seeds, step, *(round(x, 4) for metric in metrics
                                                              for x in points[metric].get(step, (0, math.nan, math.nan))[1:])])
    console.print(table)
    total = sum(m.summary["wall_s"] for m in records)
    console.print(f"{len(records)} runs, {total / 60:.1f} core-minutes of training; wrote "
                  f"{', '.join(str(out / name) for name in [*written, 'summary.csv', 'evaluations.csv'])}")


@app.command("plot")
def plot_runs(
    run_dirs: list[Path] = typer.Argument(..., metavar="RUN_DIR...", show_default=False, help="Run folders, or folders of them (e.g. a 'man compare' --out)."),
    out: Path = typer.Option(None, help="Folder for the figures and summary.csv (default: the runs' common folder)."),
):
    """Draw the figures and the summary table of 'man compare' from existing run folders."""
    runs = find_runs(run_dirs)
    draw_comparison(runs, out or Path(os.path.commonpath([run.resolve() for run in runs])))


# ---------------------------------------------------------------------------------------------
# man tabular
# ---------------------------------------------------------------------------------------------

TABULAR = Path(__file__).resolve().parent / "tabular"


def tabular_experiments() -> dict[str, Path]:
    """The scripts of tabular/ (those without a leading underscore), by name."""
    return {path.stem: path for path in sorted(TABULAR.glob("*.py")) if not path.name.startswith("_")}


@app.command()
def tabular(
    name: str = typer.Argument(None, metavar="NAME", show_default=False, help="The experiment; leave it out to list them."),
    out: Path = typer.Option(Path("runs/tabular"), help="Folder for NAME.png and NAME.csv."),
    seed: int = typer.Option(0, min=0, help="Seed."),
    quick: bool = typer.Option(False, "--quick", help="A small configuration, well under a minute."),
):
    """Run a tabular experiment of tabular/ (the same as python tabular/NAME.py)."""
    experiments = tabular_experiments()
    if name is None:
        table = Table(title="Tabular experiments: man tabular NAME [--quick] [--out DIR] [--seed N]", title_justify="left")
        table.add_column("NAME", style="bold")
        table.add_column("what it shows")
        for stem, path in experiments.items():
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            table.add_row(stem, doc.splitlines()[0].replace("``", "") if doc else "")  # reST literals, as plain text
        console.print(table)
        return
    if name not in experiments:
        fail(f"no tabular experiment {name!r}; 'man tabular' lists them: {', '.join(experiments)}")
    sys.path.insert(0, str(TABULAR))  # the scripts import their shared _common module
    try:
        spec = importlib.util.spec_from_file_location(f"tabular_{name}", experiments[name])
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        module.run(out=out, seed=seed, quick=quick)
    finally:
        sys.path.remove(str(TABULAR))
    console.print(f"wrote {out / (name + '.png')} and {out / (name + '.csv')}")


# the CPU kernels that every x86-64 CPU has: torch without its vector kernels, and MKL's path of
# conditional numerical reproducibility that takes the same instructions on every CPU
PORTABLE_KERNELS = {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"}


def on_portable_kernels() -> bool:
    """Whether this process started with PORTABLE_KERNELS: torch and MKL read them once, at their start."""
    return all(os.environ.get(name) == value for name, value in PORTABLE_KERNELS.items())


def asks_for_portable_kernels(argv: list[str]) -> bool:
    """Whether the command ``argv`` is a 'man train' that runs on PORTABLE_KERNELS: given
    --portable-kernels, or resuming a run that had them (its config.json says so)."""
    if not argv or argv[0] != "train":
        return False
    if "--portable-kernels" in argv:
        return True
    resume = next((argv[i + 1] for i, arg in enumerate(argv[:-1]) if arg == "--resume"), None)
    resume = resume or next((arg.split("=", 1)[1] for arg in argv if arg.startswith("--resume=")), None)
    try:
        return bool(resume) and json.loads(RunFolder(resume).config.read_text()).get("portable_kernels", False)
    except (OSError, ValueError, AttributeError):
        return False  # 'man train --resume' says what is wrong with the folder


def main():
    argv = sys.argv[1:]
    if asks_for_portable_kernels(argv) and not on_portable_kernels():
        # torch has started on this CPU's kernels: the same command again, in a process that starts on the portable ones
        os.execve(sys.executable, sys.orig_argv, {**os.environ, **PORTABLE_KERNELS})
    app()


if __name__ == "__main__":
    main()

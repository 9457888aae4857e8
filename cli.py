"""``man``: train, evaluate and compare MAN, DQN, Double DQN and branch from the command line.

    man train maze --dims 6                 # MAN on the 6-D maze, live progress, summary table
    man train maze --dims 6 --agent dqn     # the DQN baseline on the same maze
    man eval runs/<run>                     # greedy episodes of a saved run

This file is the Typer app: its commands, their options and the few lines that hand each to
the package ``harness`` (README: 'Layout'), which runs them. The algorithm is in ``man.py``,
the environments in ``envs.py``. Imports, of the harness, every module; nothing imports this
file but the Ray workers and the comparison's processes, which run it as ``python -m cli``.
"""

from __future__ import annotations

import os
import signal
import sys
import threading


# Ctrl-C or SIGTERM in the seconds it takes to import torch: a one-line exit, not a traceback or
# a silent one. The handlers of the importing program come back once the imports are done (the
# last lines of this block); 'man train' then has its own, which checkpoints.
def _interrupted_while_starting(signum, frame):
    # os._exit, not sys.exit: the signal may come inside torch's C++ import code, through which
    # an exception cannot unwind (it aborts with a C++ trace); nothing is written yet to lose
    print("man: interrupted while starting; nothing was written", file=sys.stderr, flush=True)
    os._exit(128 + signum)


_STARTING = threading.current_thread() is threading.main_thread()
if _STARTING:
    _previous = {n: signal.signal(n, _interrupted_while_starting) for n in (signal.SIGINT, signal.SIGTERM)}

import ast
import importlib.util
import itertools
import platform
from pathlib import Path

import click
import gymnasium as gym
import torch
import typer
from click.exceptions import ClickException, NoArgsIsHelpError, UsageError
from rich.table import Table
from typer.core import TyperGroup

import man
from harness.cluster import run_jobs_on_ray, with_absolute_paths
from harness.display import console, counted, evaluation_rows, install_narrow_help, say_other_machine, summary_table
from harness.environments import env_title
from harness.errors import fail
from harness.figures import draw_comparison, find_runs
from harness.jobs import Job, as_resumed, check_replay_memory, finished_run, run_jobs
from harness.machine import PORTABLE_KERNELS, asks_for_portable_kernels, on_portable_kernels
from harness.report import TABLE_I_EPISODES, table_i
from harness.runfolder import (
    WEIGHTS,
    RunFolder,
    evaluation_env,
    load,  # cli.load, the Python API
    open_run,
    writable_folder,
)
from harness.settings import (
    ALGORITHM,
    ATARI,
    BOX,
    MAZE,
    RUN,
    Observations,
    Policies,
    Presets,
    Rewards,
    help_of,
    option_value,
    run_settings,
    with_config_options,
)
from harness.train import run, stop_signals

if _STARTING:
    for _signum, _handler in _previous.items():
        signal.signal(_signum, _handler)

__all__ = ["app", "load", "main"]


class OneLineErrors(TyperGroup):
    """Every usage error, ours or Typer's, as one line on stderr with exit code 2. (Ctrl-C
    outside a training loop, which has its own way out, is Typer's: exit code 130, no traceback.)"""

    def main(self, args=None, prog_name=None, complete_var=None, standalone_mode=True, **extra):
        try:
            code = super().main(args=args, prog_name=prog_name, complete_var=complete_var,
                                standalone_mode=False, **extra)
        except NoArgsIsHelpError as error:  # its message is the help, which rich has printed already
            if error.format_message():
                typer.echo(error.format_message())
            sys.exit(0)
        except ClickException as error:
            where = error.ctx.command_path if isinstance(error, UsageError) and error.ctx else "man"
            hint = f" (see '{where} --help')" if isinstance(error, UsageError) else ""
            typer.echo(f"{where}: error: {error.format_message()}{hint}", err=True)
            sys.exit(2)
        sys.exit(code if isinstance(code, int) else 0)


install_narrow_help()
# click suggests a close command itself: Typer's suggestion would say it twice
app = typer.Typer(cls=OneLineErrors, no_args_is_help=True, add_completion=False, rich_markup_mode="markdown",
                  suggest_commands=False, help="Multi-Action Networks (MAN) learning: train and evaluate agents.")


def show_version(value: bool):
    if value:
        typer.echo(f"man {man.__version__} (python {platform.python_version()}, torch {torch.__version__}, "
                   f"gymnasium {gym.__version__})")
        raise typer.Exit()


@app.callback()
def options(version: bool = typer.Option(False, "--version", callback=show_version, is_eager=True,
                                         help="Print the version of man and of what it runs on, and exit.")):
    """Multi-Action Networks (MAN) learning: train and evaluate agents."""


# ---------------------------------------------------------------------------------------------
# man train
# ---------------------------------------------------------------------------------------------

# Typer joins the lines of an epilog and makes each blank line a line break: one example a paragraph
TRAIN_EXAMPLES = """**Examples**

- `man train maze --dims 6`: MAN on the 6-D maze (729 joint actions)

- `man train maze --dims 6 --agent dqn`: the flat DQN baseline

- `man train maze --dims 4 --max-moving 2`: the coupled maze

- `man train atari --game Breakout`: Atari, with Table I's settings

- `man train --resume RUN_DIR --steps N`: go on, or lengthen a finished run
"""


@app.command(epilog=TRAIN_EXAMPLES)
@with_config_options(after="max_episode_steps")  # then one option per man.Config field: its name, default and help
def train(
    ctx: typer.Context,
    env: str = typer.Argument(
        None, metavar="ENV", show_default=False,
        help="maze, stack, atari, or any gymnasium id; 'module:Env-v0' imports module first. Not with --resume."),
    dims: int = typer.Option(2, min=1, help="Maze dimensions N (3^N joint actions).", rich_help_panel=MAZE),
    size: int = typer.Option(20, min=2, help="Cells per maze axis.", rich_help_panel=MAZE),
    max_steps: int = typer.Option(40, min=1, help="Maze episode length (truncation).", rich_help_panel=MAZE),
    obs: Observations = typer.Option(
        "relative", rich_help_panel=MAZE,
        help="Maze observation: 'paper' (position, target), or 'relative', which adds target − position "
             "(docs/environments.md). --preset paper: paper."),
    reward: Rewards = typer.Option(
        "distance", rich_help_panel=MAZE,
        help="Maze reward: 'distance' (the paper's shaping) or 'sparse' (+100 at the target, −10 off the grid, 0 "
             "otherwise)."),
    max_moving: int = typer.Option(
        None, min=1, rich_help_panel=MAZE,
        help="Maze: at most this many axes may move in one step; a joint action that moves more is illegal (−10, "
             "episode over). Couples the sub-actions (docs/environments.md). Default: no limit."),
    game: str = typer.Option("Boxing", help="Atari game: one of Table I's 12, or any ALE game.", rich_help_panel=ATARI),
    bins: int = typer.Option(
        None, min=2, rich_help_panel=BOX, show_default=False,
        help="Discretise each dimension of the env's Box action into this many evenly spaced values, ends included "
             "(the locomotion benchmark: 5); trains with the locomotion defaults (docs/environments.md)."),
    max_episode_steps: int = typer.Option(
        None, min=1, rich_help_panel=BOX, show_default=False,
        help="End each episode of a gymnasium id after this many steps (gymnasium's TimeLimit, a truncation): an env "
             "with no time limit of its own, such as CliffWalking, may never end a greedy evaluation episode."),
    preset: Presets = typer.Option(
        "default", rich_help_panel=ALGORITHM,
        help="Maze only. 'paper': the paper's 256-512-256 nets, MSE, γ 0.99, 10k burn-in and observation; options "
             "given beside it win."),
    threads: int = typer.Option(
        1, min=1, rich_help_panel=RUN,
        help="torch CPU threads (1 is fastest for these small nets; a run alone with a large head, DQN's 15,625 "
             "outputs on HalfCheetah, goes 1.5 times as fast on 2)."),
    portable_kernels: bool = typer.Option(
        False, "--portable-kernels", rich_help_panel=RUN,
        help="Run on the CPU kernels that every x86-64 CPU has (torch without its vector kernels, MKL's COMPATIBLE "
             "path), so that a seed gives the same run on any of them; runs take 1.3 to 2 times as long "
             "(docs/reproducibility.md)."),
    keep_checkpoint: bool = typer.Option(
        None, "--keep-checkpoint/--drop-checkpoint", rich_help_panel=RUN, show_default=False,
        help="Keep checkpoint.pt once the run is done, so that --resume --steps can lengthen it (default: kept, "
             "except for atari, whose replay makes it 7 GB)."),
    resume: Path = typer.Option(
        None, rich_help_panel=RUN,
        help="Continue this run folder from its checkpoint; only --steps (raised), --threads, --quiet, --log-every "
             "and --keep-checkpoint/--drop-checkpoint may be given beside it."),
    out: Path = typer.Option(None, help="Run folder (default: runs/ENV-AGENT-TIME).", rich_help_panel=RUN),
    force: bool = typer.Option(False, "--force", help="Overwrite the run in --out.", rich_help_panel=RUN),
    quiet: bool = typer.Option(False, "--quiet", help="Print only the summary.", rich_help_panel=RUN),
    log_every: float = typer.Option(
        30.0, min=1.0, rich_help_panel=RUN,
        help="Where stdout is not a terminal (nohup, a redirect, a batch job): a progress line every that many "
             "seconds."),
    tensorboard: bool = typer.Option(
        False, "--tensorboard", rich_help_panel=RUN,
        help="Also log to RUN_DIR/tensorboard/ (the tensorboard extra): the CSVs' columns, loss, ε and steps/s; "
             "'tensorboard --logdir runs' shows every run."),
    **settings,
):
    """Train an agent on an env; writes a run folder (docs/runs.md).

    The defaults shown are the maze's; stack and atari train with the paper's settings for them,
    any other env with man.Config's, unless an option is given (docs/environments.md).
    """
    given = {name for name in ctx.params if ctx.get_parameter_source(name).name != "DEFAULT"}
    run(ctx.params, given, stop_signals(ctx))


# ---------------------------------------------------------------------------------------------
# man eval, man report
# ---------------------------------------------------------------------------------------------

@app.command("eval")
def eval_run(
    run_dir: Path = typer.Argument(
        ..., metavar="RUN_DIR", show_default=False,
        help="A run folder written by 'man train'."),
    episodes: int = typer.Option(None, min=1, help="Episodes (default: the run's --eval-episodes)."),
    seed: int = typer.Option(
        None, min=0,
        help="Seed of episode 0 (default: the run's evaluation seed, which repeats its final evaluation)."),
    policy: Policies = typer.Option(
        "final",
        help="The weights: 'final' (model.pt) or 'best' (best.pt, those of the run's best evaluation)."),
    device: str = typer.Option("cpu", help="cpu, cuda or auto."),
    save_images: bool = typer.Option(
        False, "--save-images",
        help="Write the last frame of each episode to RUN_DIR/images/ (envs that render rgb_array)."),
):
    """Rebuild a run's env and agent, load its weights and play evaluation episodes."""
    torch.set_num_threads(1)  # the fastest for these small nets, as in 'man train'
    agent, env, config, record = open_run(run_dir, option_value(policy), device)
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
    console.print(summary_table(f"{config.agent.upper()} on {env_title(record['env'], record['env_kwargs'])}: {how} of "
                                f"{WEIGHTS[option_value(policy)]}", {
        "run folder": str(run_dir), **evaluation_rows(evaluation, config.eval_epsilon),
        **({"images": f"{evaluation.episodes} PNG in {images}"} if save_images else {}),
    }))


@app.command()
def report(
    run_dirs: list[Path] = typer.Argument(
        ..., metavar="RUN_DIR...", show_default=False,
        help="Run folders of 'man train atari'."),
    policy: Policies = typer.Option(
        "best",
        help="The weights scored: 'best' (best.pt, the run's best evaluation during training, as van Hasselt et al. "
             "report) or 'final' (model.pt)."),
    episodes: int = typer.Option(TABLE_I_EPISODES, min=1, help="Fresh evaluation episodes per run (Table I: 100)."),
    device: str = typer.Option("auto", help="auto, cpu or cuda."),
    csv_out: Path = typer.Option(None, "--csv", help="Also write the table as CSV."),
):
    """Table I: our human-normalised Atari scores beside the paper's DQN, DDQN and MAN.

    Each run is scored afresh under Table I's evaluation (docs/atari.md); runs that differ in
    a setting other than the game and the seed get columns of their own.
    """
    table_i(run_dirs, option_value(policy), episodes, device, csv_out)


# ---------------------------------------------------------------------------------------------
# man compare, man plot
# ---------------------------------------------------------------------------------------------

# the options of 'man compare' that name a grid axis; every other 'man train' option given to
# it goes to every run unchanged
COMPARE_OWNS = ("env", "agent", "target", "seed", "dims", "game", "lr", "steps", "out", "force", "quiet", "resume",
                "ray")


def comma_list(text: str | None, kind, option: str) -> list | None:
    """``"2,3,4"`` -> ``[2, 3, 4]``; None stays None. A value given twice runs once (two runs of
    one setting would train into one folder), and a note says so."""
    if text is None:
        return None
    try:
        values = [kind(item) for item in text.split(",")]
    except ValueError:
        fail(f"{option} {text!r} is not a comma-separated list of {kind.__name__} values")
    return once_each(values, option)


def once_each(values: list, option: str) -> list:
    """``values`` without repeats, in their order, with a note on stderr naming those given twice."""
    unique = list(dict.fromkeys(values))
    if len(unique) < len(values):
        twice = [value for i, value in enumerate(values) if value in values[:i]]
        typer.echo(f"note: {option} gives {', '.join(map(str, dict.fromkeys(twice)))} more than once; each value runs "
                   "once", err=True)
    return unique


def option_name(text: str) -> str:
    """``"--shared-torso=yes"`` or ``"shared-torso"`` -> ``"shared_torso"``: the 'man train' option named."""
    return text.partition("=")[0].strip().removeprefix("--").replace("-", "_")


def sweep_options(sweeps: list[str]) -> dict[str, list[tuple[str, list[str]]]]:
    """``["gamma=0.5,0.99", "shared_torso=no,yes"]`` -> ``{"gamma": [("0.5", ["--gamma", "0.5"]), ...],
    "shared_torso": [("false", []), ("true", ["--shared-torso"])]}``: the 'man train' options of
    ``man compare --sweep``, each value as typed (a flag's as true or false) with the arguments that
    give it."""
    command = typer.main.get_command(app).commands["train"]
    options = {param.name: param for param in command.params if param.param_type_name == "option"}
    swept = {}
    for text in sweeps:
        name, values = option_name(text), text.partition("=")[2]
        if not values or name not in options:
            fail(f"--sweep {text!r}: give OPTION=V1,V2,... with OPTION a 'man train' option (e.g. gamma=0.5,0.99)")
        if name in COMPARE_OWNS or name in swept:
            fail(f"--sweep {text!r}: {name} is set by man compare's own options or another --sweep")
        option, values = f"--{name.replace('_', '-')}", [value.strip() for value in values.split(",")]
        flag = options[name].is_flag  # true: the flag given; false: not
        if flag:
            try:
                values = [str(click.BOOL.convert(value, None, None)).lower() for value in values]
            except ClickException:
                fail(f"--sweep {text!r}: {name} is a flag, its values true or false")
        swept[name] = [(value, ([option] if value == "true" else []) if flag else [option, value])
                       for value in once_each(values, f"--sweep {name}")]
    return swept


def train_context(args: list[str]) -> tuple[dict, set[str]]:
    """Every option's value that ``args`` give to 'man train', and the names of those typed,
    parsed by its own parser: a bad option is the same usage error as there."""
    command = typer.main.get_command(app).commands["train"]
    try:
        ctx = command.make_context("train", list(args))
    except ClickException as error:
        fail(f"{error.format_message()} (in the options of the runs)")
    return ctx.params, {name for name in ctx.params if ctx.get_parameter_source(name).name != "DEFAULT"}


def make_job(name: str, run_dir: Path, args: list[str], cost: float) -> Job:
    """The job of one run of a comparison, its 'man train' ``args`` parsed and its settings
    checked: a bad option or value fails here, once, before any run starts."""
    params, given = train_context(args)
    env_id, env_kwargs, settings = run_settings(params, given)
    try:
        man.Config(**settings).validate()
    except ValueError as error:
        fail(f"{error} (in the options of the runs)")
    typed = {name: option_value(value) for name, value in params.items() if name in given}
    return Job(name, run_dir, args, env_id, env_kwargs, settings, typed, cost)


@app.command(context_settings={"allow_extra_args": True, "ignore_unknown_options": True})
def compare(
    ctx: typer.Context,
    env: str = typer.Argument(..., metavar="ENV", show_default=False, help="maze, stack, atari, or any gymnasium id."),
    agents: str = typer.Option("man,dqn,ddqn", help=f"Agents, comma-separated: {', '.join(man.AGENTS)}."),
    targets: str = typer.Option(
        None,
        help=f"MAN's targets, comma-separated: {', '.join(man.CHOICES['target'])} (default: paper); the other "
             "agents have one."),
    seeds: int = typer.Option(3, min=1, help="Seeds 0..N-1 of every pairing."),
    dims: str = typer.Option(None, help="Maze dimensions, comma-separated (maze only)."),
    game: str = typer.Option(None, help="Atari games, comma-separated (atari only)."),
    lr: str = typer.Option(None, help=f"{help_of('lr')} Comma-separated: a sweep (default: the env's)."),
    steps: int = typer.Option(None, min=1, help=f"{help_of('steps')} Of every run (default: the env's)."),
    sweep: list[str] = typer.Option(
        None, metavar="OPTION=V1,V2",
        help="Run every value of this 'man train' option, e.g. gamma=0.5,0.99 or shared_torso=false,true "
             "(repeatable: every combination)."),
    jobs: int = typer.Option(os.cpu_count() or 1, min=1, help="Runs at once, one process each (default: the cores)."),
    out: Path = typer.Option(None, help="Folder of the runs, figures and summary (default: runs/compare-ENV)."),
    force: bool = typer.Option(False, "--force", help="Run again the runs that --out already holds."),
    quiet: bool = typer.Option(False, "--quiet", help="No progress bars."),
    ray_address: str = typer.Option(
        None, "--ray", metavar="ADDRESS",
        help="Run every pairing as a Ray task (the ray extra): 'local' starts Ray here; 'auto' or an address joins a"
             " cluster, whose nodes must share --out (docs/compare.md)."),
    cpus_per_run: float = typer.Option(1.0, min=0.0, help="--ray: the CPUs each run asks Ray for."),
    gpus_per_run: float = typer.Option(
        0.0, min=0.0,
        help="--ray: the GPUs each run asks Ray for (fractions share one)."),
):
    """Run every pairing of agents, seeds, dimensions and learning rates as ordinary run folders
    under --out, in parallel; then draw the figures and the summary table ('man plot').

    Any other 'man train' option (e.g. --eval-episodes 50) is passed to every run. Finished
    runs in --out are reused, so the same command resumes an interrupted comparison.
    """
    extra = list(ctx.args)
    given = {option_name(arg): arg for arg in extra if arg.startswith("--")}  # name: as typed
    owned = [arg for name, arg in given.items() if name in COMPARE_OWNS]
    if owned:
        fail(f"{owned[0]} is not a 'man train' option here: compare sets it for each run")
    agent_list = comma_list(agents, str, "--agents")
    for name in agent_list:
        if name not in man.AGENTS:
            fail(f"--agents: unknown agent {name!r}; choose from {', '.join(man.AGENTS)}")
    target_list = comma_list(targets, str, "--targets")
    for name in target_list or ():
        if name not in man.CHOICES["target"]:
            fail(f"--targets: unknown target {name!r}; choose from {', '.join(man.CHOICES['target'])}")
    dims_list, game_list, lr_list = comma_list(dims, int,
                                               "--dims"), comma_list(game, str, "--game"), comma_list(lr, float, "--lr")
    if dims_list is not None and env != "maze":
        fail("--dims only applies to 'man compare maze'")
    if game_list is not None and env != "atari":
        fail("--game only applies to 'man compare atari'")
    swept = sweep_options(sweep or [])
    twice = [arg for name, arg in given.items() if name in swept]  # it would set every run alike
    if twice:
        fail(f"{twice[0]} is swept by --sweep: give it there alone")
    out = out or Path("runs") / f"compare-{env}"
    # every pairing; the target readings are MAN's only
    grid = [(d, g, a, t, rate, values, s)
            for d, g, a in itertools.product(dims_list or [None], game_list or [None], agent_list)
            for t in (target_list or [None] if a == "man" else [None])
            for rate, values,
            s in itertools.product(lr_list or [None], itertools.product(*swept.values()), range(seeds))]
    jobs_all = []
    for d, g, a, t, rate, values, s in grid:
        parts = [env.replace("/", "_").replace(":", "_"), *([f"{d}d"] if d is not None else []),
                 *([g] if g is not None else []), a, *([t] if t is not None else []),
                 *([f"lr{rate:g}"] if rate is not None else []),
                 *(f"{name.replace('_', '')}{value}" for name, (value, _) in zip(swept, values)), f"s{s}"]
        name = "-".join(parts)
        args = [env, "--agent", a, "--seed", str(s), "--out", str(out / name), "--force", "--quiet",
                *(["--dims", str(d)] if d is not None else []), *(["--game", g] if g is not None else []),
                *(["--target", t] if t is not None else []), *(["--lr", repr(rate)] if rate is not None else []),
                *(["--steps", str(steps)] if steps is not None else []),
                *(arg for _, value_args in values for arg in value_args), *extra]
        jobs_all.append(make_job(name, out / name, args, cost=(d or 1) * (1.5 if a in ("man", "branch") else 1)))
    unfinished = jobs_all if force else [job for job in jobs_all if not finished_run(job)]
    # a cluster's nodes: one run each at least
    check_replay_memory(unfinished, jobs if ray_address in (None, "local") else 1)
    writable_folder(out, "--out")  # once every run's options are checked: a refused comparison writes nothing
    to_run = unfinished if force else [as_resumed(job) for job in unfinished]
    reused, resuming = len(jobs_all) - len(to_run), sum(job.args[0] == "--resume" for job in to_run)
    console.print(f"[bold]man compare {env}[/]: {counted(len(jobs_all), 'run')} in {out}"
                  + (f" ({reused} finished before, reused)" if reused else "")
                  + (f" ({resuming} resumed from {'its checkpoint' if resuming == 1 else 'their checkpoints'})"
                     if resuming else "")
                  + (f", {min(jobs, len(to_run))} at a time" if to_run else ""))
    if not to_run:
        failed = []
    elif ray_address is None:
        failed = run_jobs(to_run, jobs, quiet)
    else:
        failed = run_jobs_on_ray([with_absolute_paths(job) for job in to_run], ray_address, cpus_per_run, gpus_per_run,
                                 jobs, quiet)
    # by name: a resumed run's job is another job (its --resume arguments) than the one of jobs_all
    failed_names = {job.name for job in failed}
    finished = [job.run_dir for job in jobs_all if job.name not in failed_names]
    if finished:
        draw_comparison(finished, out)
    if failed:
        typer.echo(f"man compare: {len(failed)} of {len(jobs_all)} runs failed; see train.log in their folders: "
                   + ", ".join(job.name for job in jobs_all if job.name in failed_names), err=True)
        raise typer.Exit(1)


@app.command("plot")
def plot_runs(
    run_dirs: list[Path] = typer.Argument(
        ..., metavar="RUN_DIR...", show_default=False,
        help="Run folders, or folders of them (e.g. a 'man compare' --out)."),
    out: Path = typer.Option(
        None,
        help="Folder for the figures and summary.csv (default: the runs' common folder; of one run, RUN_DIR/plot)."),
):
    """Draw the figures and the summary table of 'man compare' from existing run folders."""
    runs = find_runs(run_dirs)
    common = RunFolder(os.path.commonpath([run.resolve() for run in runs]))
    # a run's own folder is not a comparison's: its figures go beside its files, where --force clears them
    draw_comparison(runs, writable_folder(out or (common.plots if common.config.is_file() else common.path), "--out"))


# ---------------------------------------------------------------------------------------------
# man tabular
# ---------------------------------------------------------------------------------------------

TABULAR = Path(__file__).resolve().parent / "tabular"


def tabular_experiments() -> dict[str, Path]:
    """The scripts of tabular/ (those without a leading underscore), by name."""
    return {path.stem: path for path in sorted(TABULAR.glob("*.py")) if not path.name.startswith("_")}


@app.command()
def tabular(
    name: str = typer.Argument(
        None, metavar="NAME", show_default=False,
        help="The experiment; leave it out to list them."),
    out: Path = typer.Option(Path("runs/tabular"), help="Folder for NAME.png and NAME.csv."),
    seed: int = typer.Option(0, min=0, help="Seed."),
    quick: bool = typer.Option(False, "--quick", help="A small configuration, well under a minute."),
):
    """Run a tabular experiment of tabular/ (the same as python tabular/NAME.py)."""
    experiments = tabular_experiments()
    if name is None:
        table = Table(title="Tabular experiments: man tabular NAME [--quick] [--out DIR] [--seed N]",
                      title_justify="left")
        table.add_column("NAME", style="bold")
        table.add_column("what it shows")
        for stem, path in experiments.items():
            doc = ast.get_docstring(ast.parse(path.read_text())) or ""
            table.add_row(stem, doc.splitlines()[0].replace("``", "") if doc else "")  # reST literals, as plain text
        console.print(table)
        return
    if name not in experiments:
        fail(f"no tabular experiment {name!r}; 'man tabular' lists them: {', '.join(experiments)}")
    writable_folder(out, "--out")  # before the experiment, not after it
    sys.path.insert(0, str(TABULAR))  # the scripts import their shared _common module
    try:
        spec = importlib.util.spec_from_file_location(f"tabular_{name}", experiments[name])
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        module.run(out=out, seed=seed, quick=quick)
    finally:
        sys.path.remove(str(TABULAR))
    console.print(f"wrote {out / (name + '.png')} and {out / (name + '.csv')}")


def main():
    argv = sys.argv[1:]
    if asks_for_portable_kernels(argv) and not on_portable_kernels():
        # torch has started on this CPU's kernels: the same command again, in a process that starts on the portable ones
        os.execve(sys.executable, sys.orig_argv, {**os.environ, **PORTABLE_KERNELS})
    app(prog_name="man")  # 'man train: error: ...' also where it runs as cli.py (man compare's runs)


if __name__ == "__main__":
    main()

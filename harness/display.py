"""What a person sees of a run and what it logs as it goes: the console, the live display (a
progress bar with the stats under it) or plain progress lines, metrics.csv and eval.csv row by
row, TensorBoard, and the summary tables.

Imports, of the harness, errors, machine, environments and runfolder; of the project, man.
"""

from __future__ import annotations

import csv
import datetime
import math
import os
import sys
import time
from collections import deque
from pathlib import Path

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, ProgressColumn, TextColumn, TimeRemainingColumn
from rich.table import Table
from rich.text import Text

import man
from harness.environments import pip_hint
from harness.errors import fail
from harness.machine import other_machine
from harness.runfolder import RunFolder, cpu_copy, save_torch


class PipeConsole(Console):
    """rich's Console, except that a reader of stdout who goes away (``man train ... | head``)
    stops the output, not the command: the run goes on and writes every file."""

    def on_broken_pipe(self):
        self.quiet = True
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())


console = PipeConsole()


class SpeedColumn(ProgressColumn):
    def render(self, task):
        return Text(f"{task.speed:,.0f} steps/s" if task.speed else "… steps/s", style="cyan")


def tensorboard_writer():
    """torch's SummaryWriter class, or a usage error that names the extra to install."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ModuleNotFoundError:
        fail(f"--tensorboard needs the tensorboard package: {pip_hint('tensorboard')}")

    def writer(run_dir: Path, step: int):
        # TensorBoard reads a run's event files in the order of their names, which begin with the
        # second each was made: a part made in the same second as the last would be read before it
        folder = RunFolder(run_dir).tensorboard
        made = max((int(path.name.split(".")[3]) for path in folder.glob("events.out.tfevents.*")), default=0)
        time.sleep(max(0.0, made + 1 - time.time()))
        # purge_step: a resumed run hides the events of the steps after its checkpoint, which
        # it plays again, as metrics.csv drops their rows; those of the checkpoint's own step
        # (an episode's end, an evaluation) came before it and stay
        return SummaryWriter(str(folder), purge_step=step + 1 if step else None)

    return writer


class Monitor:
    """Receives the training loop's events: writes metrics.csv and eval.csv row by row (and
    TensorBoard's events), keeps the best evaluation's weights (best.pt) and the live display
    up to date. At a checkpoint it flushes its files, for the checkpoint that the caller then
    writes with the rows so far (:func:`harness.runfolder.save_checkpoint`). A resumed run
    starts from the rows its checkpoint holds, so rows written after the checkpoint, whole or
    cut off, are dropped. ``names``: the env's episode metrics, a column each (blank where an
    episode has none)."""

    def __init__(self, run_dir: Path, trainer: man.Trainer, progress: Progress | None, task,
                 names: tuple[str, ...] = (), rows=([], []), best_weights=None, wall_before=0.0,
                 clipped=False, log_every: float | None = None, tensorboard=None):
        self.run_dir, self.trainer, self.progress, self.task, self.names = run_dir, trainer, progress, task, names
        # clipped: the training env clips its rewards (Atari), so a training return is no score
        self.clipped, self.log_every, self.tensorboard = clipped, log_every, tensorboard
        self.means = tuple(f"mean_{name}" for name in names)
        self.metric_rows, self.eval_rows = [list(r) for r in rows[0]], [list(r) for r in rows[1]]
        # a blank success: the env does not say (man.success)
        self.episodes = [man.Episode(*r[:4], None if r[4] == "" else bool(r[4]),
                                     {n: v for n, v in zip(names, r[5:]) if v != ""})
                         for r in self.metric_rows]
        self.evaluations = [man.Evaluation(r[0], r[1], math.nan if r[2] == "" else r[2], r[3],
                                           dict(zip(self.means, r[4:])))
                            for r in self.eval_rows]
        self.folder = RunFolder(run_dir)
        self.metrics_file = open(self.folder.metrics, "w", newline="")
        self.eval_file = open(self.folder.evals, "w", newline="")
        self.metrics, self.evals = csv.writer(self.metrics_file), csv.writer(self.eval_file)
        self.metrics.writerows([["step", "episode", "return", "length", "success", *names], *self.metric_rows])
        self.evals.writerows([["step", "mean_return", "success_rate", "episodes", *self.means], *self.eval_rows])
        self.metrics_file.flush()  # a resumed part's rows on disk at once
        self.eval_file.flush()
        self.recent = deque(((e.return_, e.success) for e in self.episodes), maxlen=100)
        # the best evaluation so far and a copy of its weights, which best.pt holds; a resumed
        # run takes both from its checkpoint, so best.pt never holds weights of dropped rows
        self.best = max(self.evaluations, key=lambda e: e.mean_return, default=None)
        self.best_weights = best_weights
        self.wall_before, self.started = wall_before, time.perf_counter()  # the run's wall time before this part
        # (time, step) of the last line, of the last speed
        self.last_line = self.last_speed = (self.started, trainer.step)
        if best_weights is not None:
            save_torch(best_weights, self.folder.best)

    def __call__(self, event):
        if isinstance(event, man.Checkpoint):
            self.metrics_file.flush()
            self.eval_file.flush()
            if self.tensorboard is not None:
                self.tensorboard.flush()
            return
        if isinstance(event, man.Episode):
            row = [event.step, event.episode, event.return_, event.length,
                   "" if event.success is None else int(event.success),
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
                self.log_scalars("eval",
                                 {"mean_return": event.mean_return, "success_rate": event.success_rate,
                                  **event.metrics})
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
                shown = [(name, last.metrics[mean]) for name,
                         mean in zip(self.names, self.means) if mean in last.metrics]
                if not self.clipped:  # the evaluation's return is its score where training clips
                    shown.insert(0, ("return", last.mean_return))
                line += " · eval " + ", ".join(f"{name.replace('_', ' ')} {metric_text(name, value)}" for name,
                                               value in shown)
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


def counted(n: int, noun: str) -> str:
    """``1 run``, ``3 runs``, ``1,000 runs``."""
    return f"{n:,} {noun}" if n == 1 else f"{n:,} {noun}s"


def metric_text(name: str, value: float) -> str:
    """An episode metric as printed: a human-normalised score (a fraction) as a percentage."""
    return f"{value:.1%}" if name.endswith("normalized_score") else f"{value:.2f}"


def evaluation_rows(evaluation: man.Evaluation, epsilon: float) -> dict:
    """The summary table's lines of an evaluation: success or the env's metrics, and the return."""
    says_success = not evaluation.metrics and not math.isnan(evaluation.success_rate)
    success = f"{evaluation.success_rate:.0%} of {counted(evaluation.episodes, 'episode')}"
    rows = {"greedy success": success} if says_success else {}
    rows["greedy mean return" if epsilon == 0 else f"mean return (ε = {epsilon:g})"] = f"{evaluation.mean_return:.2f}"
    for key, value in evaluation.metrics.items():
        rows[key.replace("_", " ")] = metric_text(key, value)
    if not says_success:
        rows["episodes"] = counted(evaluation.episodes, "evaluation episode")
    return rows


def summary_table(title: str, rows: dict) -> Table:
    table = Table(title=title, show_header=False, title_justify="left")
    table.add_column(style="bold")
    table.add_column()
    for key, value in rows.items():
        table.add_row(key, value)
    return table


def say_other_machine(run_dir: Path, record: dict, device: str):
    """A line where the run was trained on another machine than this one (:func:`other_machine`)."""
    note = other_machine(record, device)
    if note is not None:
        console.print(f"[yellow]{run_dir} was trained on another machine ({note}): the same weights can give other "
                      "results here "
                      "in the last digits (docs/reproducibility.md)[/]", soft_wrap=True)


def runs_progress(quiet: bool) -> Progress:
    """The display of 'man compare': a bar per run under way and one for all."""
    return Progress(TextColumn("[bold]{task.description}"), BarColumn(), MofNCompleteColumn(),
                    TimeRemainingColumn(), console=console, disable=quiet)


NARROW_HELP = 100  # columns under which --help gives each option's help a row of its own


def install_narrow_help():
    """At fewer than NARROW_HELP columns (80 wherever --help is piped), Typer's three columns of
    names, types and help leave the help a few characters and cut words; there each option's help
    goes under its names instead, at the panel's full width. Wider, Typer's own layout. Typer is
    held below 0.26 (pyproject.toml), whose private panel function this replaces."""
    import click
    import typer.rich_utils as typer_rich
    from rich.padding import Padding
    from rich.panel import Panel

    wide = typer_rich._print_options_panel

    def options_panel(*, name, params, ctx, markup_mode, console):
        if console.width >= NARROW_HELP:
            return wide(name=name, params=params, ctx=ctx, markup_mode=markup_mode, console=console)
        params = [param for param in params if not getattr(param, "hidden", False)]
        if not params:  # as Typer's own: no panel for none (man's Arguments)
            return
        rows = Table.grid(expand=True)
        for param in params:
            line = Text(" / ".join([*param.opts, *param.secondary_opts]), style=typer_rich.STYLE_OPTION)
            metavar = param.make_metavar(ctx=ctx)
            if isinstance(param.type, click.types._NumberRangeBase) and param.type._describe_range():
                metavar += f" [{param.type._describe_range()}]"  # as Typer shows a range
            if metavar != "BOOLEAN" and not getattr(param, "is_flag", False):
                line.append(" " + metavar, style=typer_rich.STYLE_METAVAR)
            help_text = typer_rich._get_parameter_help(param=param, ctx=ctx, markup_mode=markup_mode)
            rows.add_row(line)
            rows.add_row(Padding(help_text, (0, 0, 0, 4)))
        console.print(Panel(rows, border_style=typer_rich.STYLE_OPTIONS_PANEL_BORDER, title=name,
                            title_align=typer_rich.ALIGN_OPTIONS_PANEL))

    typer_rich._print_options_panel = options_panel

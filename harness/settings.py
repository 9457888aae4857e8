"""The settings of a run, declared once: every ``man.Config`` field is an option of ``man train``
whose default, type and help come from the field (its docstring's first paragraph), and whose
panel and bounds come from its ``man.setting``; the table of options in docs/agents.md is drawn
from the same command (``options_table``; a test holds the page to it). Then what a run's options
resolve to: its env id and kwargs and its ``man.Config`` settings.

Imports, of the harness, errors and environments; of the project, man.
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import functools
import inspect
import re
import textwrap
from typing import Callable

import typer

import envs
import man
from harness.environments import ENV_OPTIONS, ID_OPTIONS, PRESET_ENV_OPTIONS, default_config, env_spec
from harness.errors import fail

MAZE, ATARI, ALGORITHM, RUN = "Maze (--dims, --size, --max-steps)", "Atari (--game)", man.ALGORITHM, man.RUN
BOX = "A gymnasium id (--bins, --max-episode-steps)"

Agents = enum.Enum("Agents", {name: name for name in man.AGENTS}, type=str)
Targets = enum.Enum("Targets", {name: name for name in man.CHOICES["target"]}, type=str)
Losses = enum.Enum("Losses", {name: name for name in man.LOSSES}, type=str)
Presets = enum.Enum("Presets", {"default": "default", "paper": "paper"}, type=str)
Explorations = enum.Enum("Explorations", {name: name for name in man.EXPLORATIONS}, type=str)
Observations = enum.Enum("Observations", {name: name for name in envs.MazeEnv.OBSERVATIONS}, type=str)
Rewards = enum.Enum("Rewards", {name: name for name in envs.MazeEnv.REWARDS}, type=str)
Policies = enum.Enum("Policies", {"final": "final", "best": "best"}, type=str)
CHOICE_TYPES = {"agent": Agents, "target": Targets, "loss": Losses, "explore": Explorations}  # man.CHOICES

MAZE_DEFAULTS = man.Config.maze()  # the defaults that 'man train --help' shows: the maze's


# where the command's default is not the field's: the command checkpoints every 10k steps, unless
# an env's defaults ask for less often (run_settings); in Python a Trainer checkpoints only if asked
COMMAND_DEFAULTS = {"checkpoint_every": 10_000}


@functools.cache  # read once a process: every option's help asks, and each man command makes them all
def field_docs(cls=man.Config) -> dict[str, str]:
    """The docstring under each field of a dataclass (read from its source), by field name."""
    body = ast.parse(textwrap.dedent(inspect.getsource(cls))).body[0].body
    docs = {}
    for statement, following in zip(body, body[1:]):
        if isinstance(statement,
                      ast.AnnAssign) and isinstance(following, ast.Expr) and isinstance(following.value, ast.Constant):
            docs[statement.target.id] = inspect.cleandoc(following.value.value)
    return docs


def help_of(name: str) -> str:
    """The help of field ``name``: the first paragraph of its docstring, on one line, with its
    ``literals`` as `literals` (the markdown of --help and of docs/agents.md)."""
    first = field_docs()[name].split("\n\n")[0]
    return re.sub(r"``([^`]+)``", r"`\1`", " ".join(first.split()))


def config_parameters() -> list[inspect.Parameter]:
    """One Typer option per ``man.Config`` field, in the fields' order: ``--NAME`` (a flag for a
    bool field), of the field's type (a choice of man.CHOICES for the choices, a
    comma-separated text for ``hidden``), its default the maze's (what 'man train maze'
    trains with) unless COMMAND_DEFAULTS gives one, its help the field's."""
    parameters = []
    for field in dataclasses.fields(man.Config):
        default = COMMAND_DEFAULTS.get(field.name, getattr(MAZE_DEFAULTS, field.name))
        kind = CHOICE_TYPES.get(field.name) or {"int": int, "float": float, "str": str,
                                                "bool": bool}.get(field.type, str)
        flag = [f"--{field.name.replace('_', '-')}"] if kind is bool else []
        if field.name == "hidden":
            default = ",".join(map(str, default))
        # the field's closed bounds (an open one, as lr > 0, is Config.validate's to check)
        limits = {"min": field.metadata["at_least"], "max": field.metadata["at_most"]} if kind in (int, float) else {}
        option = typer.Option(default, *flag, help=help_of(field.name), rich_help_panel=field.metadata["panel"],
                              **{key: value for key, value in limits.items() if value is not None})
        parameters.append(inspect.Parameter(field.name, inspect.Parameter.KEYWORD_ONLY, default=option,
                                            annotation=kind))
    return parameters


def with_config_options(after: str) -> Callable:
    """Give a command one option per ``man.Config`` field (:func:`config_parameters`), after its
    parameter ``after``. The command takes them as ``**settings`` and reads them from
    ``ctx.params``, as :func:`config_settings` does."""

    def decorate(command):
        signature = inspect.signature(command, eval_str=True)
        # the command takes the fields as **settings; its signature names each of them
        own = [p for p in signature.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
        at = [p.name for p in own].index(after) + 1
        keyword = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own[at:]]
        command.__signature__ = signature.replace(parameters=[*own[:at], *config_parameters(), *keyword])
        return command

    return decorate


def parse_hidden(text: str) -> tuple[int, ...]:
    try:
        widths = tuple(int(w) for w in text.split(","))
    except ValueError:
        raise typer.BadParameter(f"{text!r} is not a comma-separated list of widths, e.g. 256,512,256",
                                 param_hint="'--hidden'")
    if min(widths) < 1:
        raise typer.BadParameter(f"{text!r}: every width must be at least 1", param_hint="'--hidden'")
    return widths


def option_value(value):
    """An option's value as Config and the envs take it: an enum member's value, else itself."""
    return value.value if isinstance(value, enum.Enum) else value


def config_settings(params: dict) -> dict:
    """The ``man.Config`` fields from the options of 'man train': one option per field, of the
    field's name. A field without its option is a KeyError on every run, never a setting that
    silently keeps its default."""
    settings = {f.name: option_value(params[f.name]) for f in dataclasses.fields(man.Config)}
    return {**settings, "hidden": parse_hidden(settings["hidden"])}


def run_settings(params: dict, given: set[str]) -> tuple[str, dict, dict]:
    """The env id, env kwargs and ``man.Config`` settings of a new run of 'man train', from
    its options (``params``: every option's value; ``given``: the names of those typed)."""
    env, preset = params["env"], option_value(params["preset"])
    if preset == "paper" and env != "maze":
        fail(f"--preset paper is the maze's; {env!r} trains with its own defaults (docs/environments.md)")
    env_options = {name: option_value(params[name]) for names in (*ENV_OPTIONS.values(), ID_OPTIONS) for name in names}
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


def options_table(command) -> str:
    """The table of the options of a click ``command`` ('man train') in docs/agents.md: a row per option,
    its names, its default as --help shows it (the maze's), and its help."""
    rows = ["| option | default | meaning |", "|---|---|---|"]
    for param in command.params:
        if param.param_type_name != "option":
            continue
        names = " / ".join(f"`{name}`" for name in [*param.opts, *param.secondary_opts])
        if param.is_flag and not param.secondary_opts:
            default = "off"
        elif param.default is None:
            default = "—"
        else:
            default = f"`{option_value(param.default)}`"
        rows.append(f"| {names} | {default} | {' '.join((param.help or '').split())} |")
    return "\n".join(rows)

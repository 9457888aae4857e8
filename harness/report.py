"""Table I ('man report'): Atari runs scored afresh under the paper's evaluation protocol,
human-normalised, beside the paper's DQN, DDQN and MAN.

Imports, of the harness, errors, environments, runfolder, display and figures; of the project,
man and envs.
"""

from __future__ import annotations

import csv
import json
import math
import statistics
from pathlib import Path

import torch
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

import envs
import man
from harness.display import console, say_other_machine
from harness.environments import eval_env_kwargs
from harness.errors import fail
from harness.figures import RunRecord, curve_label, varying_settings
from harness.runfolder import WEIGHTS, RunFolder, evaluation_env, load_agent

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


def table_i(run_dirs: list[Path], policy: str, episodes: int, device: str, csv_out: Path | None):
    """Score each run under Table I's evaluation and print them as Table I (docs/atari.md);
    runs that differ in a setting other than the game and the seed get columns of their own."""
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
            shared = run.config.get("shared_torso") and "shared_torso" not in varying
            label = curve_label(run.config, varying) + (" shared torso" if shared else "")
            score = table_i_score(run.run_dir, run.config, policy, episodes, device, progress)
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
    weights = "the best evaluation's weights (best.pt)" if policy == "best" else "the final weights (model.pt)"
    table = Table(title=f"Table I: human-normalised score, %. Ours: {weights}, {episodes} fresh episodes each, "
                        f"no-op starts, ε {TABLE_I_EPSILON}, at most 5 minutes (paper: DQN/DDQN 50M frames, MAN 10M "
                        "agent steps)",
                  title_justify="left")
    table.add_column("game", style="bold")
    for column in columns:
        table.add_column(column, justify="right")
    table.add_column("our agent steps")
    rows = []
    for game in games:
        labels = [f"{agent}: {', '.join(f'{n:,}' for n in steps[game, agent])}"
                  + (" (short run)" if steps[game, agent] and max(steps[game, agent]) < PAPER_STEPS else "")
                  for agent in agents if steps[game, agent]]
        rows.append([game, *cells[game], "; ".join(labels)])
    for name, reduce in (("mean", statistics.mean), ("median", statistics.median)):
        values = [reduce([cells[g][i] for g in games if not math.isnan(cells[g][i])] or [math.nan])
                  for i in range(len(columns))]
        rows.append([f"{name} ({len(games)} games)", *values, ""])
    for row in rows:
        table.add_row(row[0], *(f"{v:.1f}" if not math.isnan(v) else "–" for v in row[1:-1]), row[-1])
    console.print(table)
    console.print(f"paper, all 12 games: mean DQN {envs.PAPER_TABLE_I_MEAN['dqn']} %, DDQN "
                  f"{envs.PAPER_TABLE_I_MEAN['ddqn']} %, "
                  f"MAN {envs.PAPER_TABLE_I_MEAN['man']} %; median {envs.PAPER_TABLE_I_MEDIAN['dqn']} / "
                  f"{envs.PAPER_TABLE_I_MEDIAN['ddqn']} / {envs.PAPER_TABLE_I_MEDIAN['man']} %")
    if csv_out is not None:
        with open(csv_out, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["game", *columns, "our_agent_steps"])
            writer.writerows(rows)

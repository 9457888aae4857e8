"""The locomotion table (REPRODUCTION.md, *Beyond the paper: continuous control*): our runs'
evaluation return at 100k, 300k and 500k steps, mean ± std over seeds, beside the published
curves (5 bins a joint), their wall time and steps/s; a figure per env and bins of our curves
over theirs, and a figure per env of the return at 100k and 300k against the bins.

    python bench/locomotion_table.py runs/loco-cheetah runs/loco-hopper --out docs/reproduction/locomotion

Each argument is a 'man compare' folder; its finished runs are grouped by env, bins and agent. Run
folders stay on the machine that ran them, so ``--out`` also keeps the record the table is
drawn from: ``curves.csv`` (each group's mean and std at each step that all its runs reached)
and ``runs.csv`` (each run's steps, wall time, steps/s and return averaged over its evaluations).
A group that none of the folders holds is taken from that record: a table can grow one agent at a
time, across machines. A group that a folder holds is recomputed from its runs, whatever the
record says. The published rows are ``docs/reproduction/locomotion/published.csv`` (their source
is named in ``published.md`` beside it): mean and sample std over 9 seeds, evaluated as ours are
(5,000 steps at ε 0.001 after every 10k training steps). A step that a group's runs have not all
reached is left out of its row: a mean over fewer seeds than the others would not be comparable.
The wall times and steps/s are each run's own (``summary.json``), one per seed. For dm_control's
ladder of joints, ``joints.csv`` and ``joints.png`` give each agent's return at 300k and over
every evaluation, and MAN − branch of each, against the joints. MAN's controls are groups of their
own, never averaged into MAN: on one shared first layer (``--shared-torso``), "MAN, shared torso";
with ``branch``'s target as well (``--target branch``), "MAN, shared torso, branch's target". A
run of any other group (a reading other than ``paper``) is left out, saying so.
"""

from __future__ import annotations

import argparse
import csv
import math
import statistics
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from harness.figures import mean_std  # noqa: E402
from harness.runfolder import RunFolder  # noqa: E402

PUBLISHED = ROOT / "docs" / "reproduction" / "locomotion" / "published.csv"
AT = (100_000, 300_000, 500_000)
PUBLISHED_BINS = 5  # the published curves' discretisation
THEIRS = {"dqn": "DQN", "bdqn": "BDQN", "hgqn-r1-sum": "HGQN (rank 1)"}  # the published rows shown
OURS = {"man": "MAN", "branch": "branch", "dqn": "DQN", "ddqn": "DDQN", "man_shared_torso": "MAN, shared torso",
        "man_shared_torso_branch_target": "MAN, shared torso, branch's target"}
COLOURS = {"man": "tab:red", "branch": "tab:purple", "dqn": "tab:brown", "ddqn": "tab:pink",
           "man_shared_torso": "tab:orange", "man_shared_torso_branch_target": "tab:olive"}  # the same in every figure


def group(config: dict) -> str:
    """The group a run is averaged in: its agent, and for MAN each setting of its controls."""
    if config["agent"] != "man":
        return config["agent"]
    target = config.get("target", "paper")
    return "_".join(["man", *["shared_torso"] * bool(config.get("shared_torso")),
                     *[f"{target}_target"] * (target != "paper")])


def our_runs(folders: list[Path]) -> dict[tuple[str, int, str], list[dict]]:
    """(env, bins, agent) -> each finished run's evaluations ({step: return}), steps, wall time and steps/s."""
    groups: dict[tuple[str, int, str], list[dict]] = {}
    for folder in folders:
        for config_path in sorted(folder.glob("*/config.json")):
            run = RunFolder(config_path.parent)
            if not run.finished():
                print(f"{run.path.name}: not finished, left out")
                continue
            config, summary = run.record(), run.read_summary()
            agent = group(config)
            if agent not in OURS:
                print(f"{run.path.name}: {agent} is no group of the table, left out")
                continue
            returns = {int(row["step"]): row["mean_return"] for row in run.read_evals()}
            key = config["env_kwargs"]["env"], config["env_kwargs"]["bins"], agent
            # the joints: the entries of the discretised action space, MultiDiscrete([K K ... K])
            joints = len(config["action_space"].split("[")[1].split("]")[0].split()) if "action_space" in config else ""
            groups.setdefault(key, []).append(
                {"name": run.path.name, "returns": returns, "steps": summary["steps"], "wall_s": summary["wall_s"],
                 "steps_per_s": summary["steps"] / summary["wall_s"], "joints": joints,
                 "all_evals": statistics.mean(returns.values())})
    return groups


def published() -> dict[tuple[str, str], dict[int, tuple[float, float]]]:
    """(env, agent) -> {train_steps: (mean, std)} of the published curves."""
    curves: dict[tuple[str, str], dict[int, tuple[float, float]]] = {}
    with open(PUBLISHED) as f:
        for row in csv.DictReader(f):
            curves.setdefault((row["env"] + "-v0", row["agent"]), {})[int(row["train_steps"])] = (
                float(row["mean_eval_return"]), float(row["std_eval_return"]))
    return curves


def kept(out: Path | None) -> dict[tuple[str, int, str], dict]:
    """(env, bins, agent) -> {"curve": {step: (mean, std)}, "runs": [...]} as written to ``out`` last time."""
    if out is None or not (out / "curves.csv").exists():
        return {}
    groups: dict[tuple[str, int, str], dict] = {}
    with open(out / "curves.csv") as f:
        for row in csv.DictReader(f):
            group = groups.setdefault((row["env"], int(row["bins"]), row["agent"]), {"curve": {}, "runs": []})
            group["curve"][int(row["step"])] = (float(row["mean"]), float(row["std"]))
    with open(out / "runs.csv") as f:
        for row in csv.DictReader(f):
            groups[row["env"], int(row["bins"]), row["agent"]]["runs"].append(
                {"name": row["run"], "steps": int(row["steps"]), "wall_s": float(row["wall_s"]),
                 "steps_per_s": float(row["steps_per_s"]), "joints": row.get("joints", ""),
                 "all_evals": float(row.get("all_evals") or math.nan)})
    return groups


def file_name(env: str) -> str:
    """An env as its figures' files name it: HalfCheetah, walker-walk."""
    return env.replace("BulletEnv-v0", "").replace("dm_control/", "").removesuffix("-v0")


def joints_table(ours: dict, out: Path, plt, step: int = 300_000):
    """joints.csv and joints.png: per env (N joints, one bins) each agent's return at ``step`` and its
    return averaged over every evaluation ("all evals", as ``man compare`` prints it: steadier than one
    evaluation), mean ± std over seeds, and MAN − branch of each, whose spread is sqrt(std_MAN² +
    std_branch²) (no std, and no error bar, of one seed)."""
    envs = sorted({(int(group["runs"][0]["joints"]), e, b) for (e, b, _), group in ours.items()
                   if e.startswith("dm_control/") and group["runs"][0]["joints"] != ""})
    rows = []
    for joints, env, bins in envs:
        groups = {a: group for (e, b, a), group in ours.items() if (e, b) == (env, bins) and step in group["curve"]}
        if not groups:
            continue
        seeds = {a: len(group["runs"]) for a, group in groups.items()}
        figures = {"": {a: group["curve"][step] for a, group in groups.items()},
                   "_all": {a: mean_std([run["all_evals"] for run in group["runs"]]) for a, group in groups.items()}}
        row = {"env": env, "bins": bins, "joints": joints, **{f"{a}_seeds": seeds.get(a, "") for a in OURS}}
        for suffix, at in figures.items():
            for a in OURS:  # one seed: no std to give
                row[f"{a}{suffix}_mean"] = round(at[a][0], 1) if a in at else ""
                row[f"{a}{suffix}_std"] = round(at[a][1], 1) if seeds.get(a, 0) > 1 else ""
            both = "man" in at and "branch" in at
            row[f"man_minus_branch{suffix}"] = round(at["man"][0] - at["branch"][0], 1) if both else ""
            row[f"spread{suffix}"] = (round((at["man"][1] ** 2 + at["branch"][1] ** 2) ** 0.5, 1)
                                      if both and seeds["man"] > 1 and seeds["branch"] > 1 else "")
        rows.append(row)
    if not rows:
        return
    with open(out / "joints.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 4))
    for i, agent in enumerate(OURS):
        points = [(r["joints"] * 1.04 ** i, r[f"{agent}_mean"], r[f"{agent}_std"] or 0)
                  for r in rows if r[f"{agent}_mean"] != ""]
        if points:
            x, y, e = zip(*points)
            left.errorbar(x, y, e, marker="o", capsize=3, color=COLOURS[agent], label=f"ours {OURS[agent]}")
    for i, (suffix, label, fill) in enumerate((("", f"at {step // 1000}k", None), ("_all", "all evals", "white"))):
        points = [(r["joints"] * 1.04 ** i, r[f"man_minus_branch{suffix}"], r[f"spread{suffix}"] or 0)
                  for r in rows if r[f"man_minus_branch{suffix}"] != ""]
        if points:
            x, y, e = zip(*points)
            right.errorbar(x, y, e, marker="o", capsize=3, color=COLOURS["man"], markerfacecolor=fill, label=label)
    right.axhline(0, color="grey", linewidth=1)
    seeds = [min(r[f"{a}_seeds"] for a in ("man", "branch") if r[f"{a}_seeds"] != "") for r in rows]  # not a control's
    names = [file_name(r["env"]).replace("-", "\n") for r in rows]  # domain over task: dog, stand
    ticks = [f"{r['joints']}\n{name}\n{n} seed{'s' * (n > 1)}" for r, name, n in zip(rows, names, seeds)]
    for ax, title in ((left, f"evaluation return at {step // 1000}k steps"), (right, "MAN − branch")):
        ax.set_xscale("log")
        ax.set_xticks([r["joints"] for r in rows], ticks, fontsize=7)
        ax.minorticks_off()
        ax.set_xlabel("joints (sub-actions)")
        ax.set_title(title)
        ax.grid(alpha=0.3)
    left.legend(fontsize=8)
    right.legend(fontsize=8)
    fig.suptitle("dm_control, 3 bins a joint: mean ± std over seeds against the joints")
    fig.tight_layout()
    fig.savefig(out / "joints.png", dpi=120)
    plt.close(fig)


def curve(runs: list[dict]) -> dict[int, tuple[float, float]]:
    """{step: (mean, std)} over the runs, at the steps that every run has reached."""
    steps = set.intersection(*(set(run["returns"]) for run in runs))
    return {step: mean_std([run["returns"][step] for run in runs]) for step in sorted(steps)}


def band(ax, points: dict[int, tuple[float, float]], label: str, alpha: float, **line):
    """A curve of {step: (mean, std)}, its mean as a line and mean ± std as a band of its colour."""
    x = sorted(points)
    mean, std = [points[n][0] for n in x], [points[n][1] for n in x]
    drawn, = ax.plot(x, mean, label=label, **line)
    ax.fill_between(x, [m - s for m, s in zip(mean, std)], [m + s for m, s in zip(mean, std)],
                    color=drawn.get_color(), alpha=alpha)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("folders", nargs="*", type=Path, help="'man compare' folders (none: the record in --out alone)")
    parser.add_argument("--out", type=Path, help="write table.csv and the figures here")
    args = parser.parse_args(argv)
    found, theirs = our_runs(args.folders), published()
    ours = {key: {"curve": curve(runs), "runs": runs} for key, runs in found.items()}
    for key, group in kept(args.out).items():
        if key not in ours:
            print(f"{key[0]} {key[1]} bins {key[2]}: from {args.out}, {len(group['runs'])} runs (no folder holds them)")
            ours[key] = group
    order = list(OURS)
    ours = dict(sorted(ours.items(), key=lambda item: (item[0][:2], order.index(item[0][2]))))
    rows = []
    for env, bins in sorted({key[:2] for key in ours}):
        for (e, b, agent), group in ours.items():
            if (e, b) == (env, bins):
                points, runs = group["curve"], group["runs"]
                rows.append({"env": env, "bins": bins, "source": "ours", "agent": OURS[agent], "seeds": len(runs),
                             **{f"{n // 1000}k": "" if n not in points else f"{points[n][0]:.0f}" + (
                                 f" ± {points[n][1]:.0f}" if len(runs) > 1 else "") for n in AT},
                             "wall_s": " / ".join(f"{run['wall_s']:.0f}" for run in runs),
                             "steps_per_s": " / ".join(f"{run['steps_per_s']:.0f}" for run in runs)})
        for key, label in THEIRS.items():
            if bins == PUBLISHED_BINS and (env, key) in theirs:
                rows.append({"env": env, "bins": bins, "source": "published", "agent": label, "seeds": 9,
                             **{f"{n // 1000}k": "{:.0f} ± {:.0f}".format(*theirs[env, key][n]) for n in AT},
                             "wall_s": "", "steps_per_s": ""})
    columns = ["env", "bins", "source", "agent", "seeds", *(f"{n // 1000}k" for n in AT), "wall_s", "steps_per_s"]
    widths = {c: max(len(c), *(len(str(r[c])) for r in rows)) for c in columns}
    print("  ".join(c.ljust(widths[c]) for c in columns))
    for row in rows:
        print("  ".join(str(row[c]).ljust(widths[c]) for c in columns))
    if args.out is None:
        return 0
    args.out.mkdir(parents=True, exist_ok=True)
    with open(args.out / "table.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns)
        writer.writeheader()
        writer.writerows(rows)
    with open(args.out / "curves.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["env", "bins", "agent", "step", "mean", "std"])
        for (env, bins, agent), group in sorted(ours.items()):
            writer.writerows([env, bins, agent, step, round(m, 4), round(sd, 4)] for step,
                             (m, sd) in sorted(group["curve"].items()))
    with open(args.out / "runs.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["env", "bins", "agent", "run", "steps", "wall_s", "steps_per_s", "joints", "all_evals"])
        for (env, bins, agent), group in sorted(ours.items()):
            writer.writerows([env, bins, agent, run["name"], run["steps"], round(run["wall_s"], 1),
                              round(run["steps_per_s"], 1), run["joints"], round(run["all_evals"], 4)]
                             for run in group["runs"])
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    for env, bins in sorted({key[:2] for key in ours}):
        fig, ax = plt.subplots(figsize=(7, 4.5))
        for key, label in THEIRS.items():
            if bins == PUBLISHED_BINS and (env, key) in theirs:
                band(ax, theirs[env, key], f"published {label} (9 seeds)", linestyle="--", linewidth=1, alpha=0.08)
        for (e, b, agent), group in ours.items():
            if (e, b) == (env, bins):
                seeds = len(group["runs"])
                band(ax, group["curve"], f"ours {OURS[agent]} ({seeds} seed{'s' if seeds > 1 else ''})",
                     linewidth=2, alpha=0.2, color=COLOURS[agent])
        reached = max(max(group["curve"], default=0) for key, group in ours.items() if key[:2] == (env, bins))
        ax.set_xlim(0, max(reached, 100_000) * 1.05)
        ax.set_xlabel("training steps")
        ax.set_ylabel("evaluation return (5,000 steps, ε 0.001)")
        ax.set_title(f"{env}, --bins {bins}: mean ± std over seeds")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(args.out / f"{file_name(env)}-{bins}bins.png", dpi=120)
        plt.close(fig)
    joints_table(ours, args.out, plt)
    for env in sorted({key[0] for key in ours}):
        if len({b for e, b, _ in ours if e == env}) == 1 and not any((env, key) in theirs for key in THEIRS):
            continue  # one discretisation and no published curve: nothing to draw against the bins
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
        for ax, step in zip(axes, AT[:2]):
            for (key, label), marker in zip(THEIRS.items(), "vsD"):
                if (env, key) in theirs:
                    ax.errorbar([PUBLISHED_BINS * 0.93], [theirs[env, key][step][0]], [theirs[env, key][step][1]],
                                fmt=marker, capsize=3, color="grey", alpha=0.7, label=f"published {label} (9 seeds)")
            for i, agent in enumerate(OURS):  # each agent a little to the right of the last: no bar hides another
                at = {b: group["curve"][step] for (e, b, a), group in ours.items()
                      if (e, a) == (env, agent) and step in group["curve"]}
                if at:
                    x = sorted(at)
                    seeds = ", ".join(str(len(ours[env, b, agent]["runs"])) for b in x)
                    ax.errorbar([b * 1.04 ** i for b in x], [at[b][0] for b in x], [at[b][1] for b in x], marker="o",
                                capsize=3, color=COLOURS[agent],
                                label=f"ours {OURS[agent]} (seeds: {seeds})")
            ax.set_xscale("log")
            ax.set_xticks(sorted({key[1] for key in ours if key[0] == env} | {PUBLISHED_BINS}))
            ax.get_xaxis().set_major_formatter(matplotlib.ticker.ScalarFormatter())
            ax.minorticks_off()
            ax.set_xlim(2.5, 26)
            ax.set_xlabel("bins a joint")
            ax.set_title(f"at {step // 1000}k steps")
            ax.grid(alpha=0.3)
        axes[0].set_ylabel("evaluation return, mean ± std over seeds")
        axes[0].legend(fontsize=8)
        fig.suptitle(f"{env}: the return against the discretisation")
        fig.tight_layout()
        fig.savefig(args.out / f"{file_name(env)}-bins.png", dpi=120)
        plt.close(fig)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

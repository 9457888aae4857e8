"""The figure of every learning test of the default run, over seeds and CPU kernel paths.

    python bench/learning_spread.py                      # 5 seeds x 4 kernel paths, 2 at a time
    python bench/learning_spread.py --seeds 3 --paths native,portable --only coupled-man
    python bench/learning_spread.py --csv spread.csv

Float sums round differently on another CPU: torch picks its vector kernels by what the CPU
has (AVX-512, AVX2 or none) and MKL its matrix products, so one seed's run takes another path
through training on another machine. A threshold set 0.1 under one machine's value is not a
margin. This script measures each learning test's figure (the number its assert compares)
for seeds 0..N-1 under kernel paths that any x86-64 machine can take, each in a process of
its own (the variables must be set before torch loads), and prints per figure the worst and
the best value, the mean and the test's threshold. The thresholds in the tests sit under the
worst value seen here, with the spread in each test's docstring.

Each kernel path sets environment variables that torch (ATEN_CPU_CAPABILITY) and MKL
(MKL_CBWR) read once, when they start: ``native`` is whatever this CPU gives. A path that
gives the same numbers as another on this machine is not a path of its own: the first
lines printed are a fingerprint of each (a short training run's loss, every digit).
"""

from __future__ import annotations

import argparse
import csv
import functools
import json
import os
import statistics
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

KERNEL_PATHS = {
    "native": {},
    "avx2": {"ATEN_CPU_CAPABILITY": "avx2", "MKL_CBWR": "AVX2"},  # an AVX2 machine (most AMD, older Intel)
    "aten-default": {"ATEN_CPU_CAPABILITY": "default"},  # torch without vector kernels, MKL's own choice
    "portable": {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"},  # no vector kernels; CI's second pass
}


def figures() -> dict:
    """name -> (figure(seed) -> float, the test that asserts on it, its bound as text)."""
    sys.path[:0] = [str(ROOT), str(ROOT / "tests")]
    import test_learning as t
    import test_locomotion as loco
    import test_reference as paste
    import test_tabular_experiments as x

    import man

    def chain_convergence(seed):
        env = x._common.maze(2, 4)
        agent = x.learn_uniform(man.TabularMAQ((3, 3), 0.5, x.GAMMA, 0.0, "chain"), env, 40_000, seed)
        return x._common.max_error(agent, x._common.value_iteration(env, x.GAMMA))

    def paper_bias(seed, against):
        """The mean distance of the learned V^1 to the biased fixed point ('fixed') or to V*
        ('v_star'), as a fraction of the fixed point's bias."""
        import numpy as np

        env = x._common.maze(2, 4)
        v_star = x._common.value_iteration(env, x.GAMMA)
        biased = x.paper_reading_fixed_point(env, x.GAMMA)
        bias = np.mean([v_star[s] - biased[s] for s in v_star])
        agent = x.learn_uniform(man.TabularMAQ((3, 3), 0.1, x.GAMMA, 0.0, "paper"), env, 40_000, seed)
        reference = biased if against == "fixed" else v_star
        return float(np.mean([abs(agent.q(s).max() - reference[s]) for s in v_star]) / bias)

    @functools.lru_cache(maxsize=None)
    def pasted(seed):
        """The paste test's two figures (one run of its driver: both loops)."""
        import tempfile

        with tempfile.TemporaryDirectory() as folder:
            return paste.paste_and_run(Path(folder), 4_000, seed)

    @functools.lru_cache(maxsize=None)
    def lesson(seed):
        """The lesson's curve (``python reference.py``), at another seed."""
        return paste.lesson_returns(seed)

    @functools.lru_cache(maxsize=None)
    def sparse(seed, target, gamma=0.99):
        return t.deep_sparse_maze(target, gamma=gamma, seed=seed)

    def sparse_tabular(kind, gamma):
        return lambda seed: t.learn_sparse_maze_from_random_transitions(t.SPARSE_TABULAR[kind](gamma), seed)

    return {
        "tabular-maq-paper": (lambda seed: t.tabular_2d(t.tabular_maq("paper"), seed),
                              "test_tabular_maq_solves_a_2d_maze", "== 1"),
        "tabular-maq-chain": (lambda seed: t.tabular_2d(t.tabular_maq("chain"), seed),
                              "test_tabular_maq_solves_a_2d_maze", "== 1"),
        "tabular-q": (lambda seed: t.tabular_2d(t.tabular_q, seed), "test_flat_tabular_q_solves_a_2d_maze", "== 1"),
        "sparse-tabular-chain": (sparse_tabular("chain", 0.99),
                                 "test_tabular_learning_on_a_sparse_maze_needs_the_bootstrap", "== 1"),
        "sparse-tabular-chain-gamma0": (sparse_tabular("chain", 0.0), "(its control)", "<= 0.3"),
        "sparse-tabular-q": (sparse_tabular("q", 0.99), "test_tabular_learning_on_a_sparse_maze_needs_the_bootstrap",
                             "== 1"),
        "sparse-tabular-q-gamma0": (sparse_tabular("q", 0.0), "(its control)", "<= 0.3"),
        "chain-convergence-error": (chain_convergence, "test_the_chain_reading_converges_to_v_star_on_a_2d_maze",
                                    "< 1e-3"),
        "paper-bias-to-fixed-point": (lambda seed: paper_bias(seed, "fixed"),
                                      "test_the_paper_reading_under_uniform_behaviour_is_biased", "< 0.35"),
        "paper-bias-to-v-star": (lambda seed: paper_bias(seed, "v_star"),
                                 "test_the_paper_reading_under_uniform_behaviour_is_biased", "> 0.7"),
        "sparse-deep-paper": (lambda seed: sparse(seed, "paper")[0],
                              "test_deep_man_needs_its_bootstrap_on_a_sparse_maze", ">= 0.8"),
        "sparse-deep-paper-value": (lambda seed: sparse(seed, "paper")[1], "(the same test)", ">= 1"),
        "sparse-deep-chain": (lambda seed: sparse(seed, "chain")[0],
                              "test_deep_man_needs_its_bootstrap_on_a_sparse_maze", ">= 0.8"),
        "sparse-deep-chain-value": (lambda seed: sparse(seed, "chain")[1], "(the same test)", ">= 1"),
        "sparse-deep-gamma0": (lambda seed: sparse(seed, "paper", 0.0)[0], "(success at γ 0: not asserted)", "-"),
        "sparse-deep-gamma0-value": (lambda seed: sparse(seed, "paper", 0.0)[1],
                                     "test_deep_man_without_bootstrapping_fails_the_sparse_maze", "<= 0.5"),
        "small-2d-man": (lambda seed: t.small_2d_maze("man", seed).success_rate, "test_deep_man_solves_a_small_2d_maze",
                         ">= 0.85"),
        "maze-3d-defaults": (lambda seed: t.maze_3d(man.Config.maze(), "relative", seed).success_rate,
                             "test_the_maze_defaults_solve_a_3d_maze", ">= 0.85"),
        "maze-3d-paper": (lambda seed: t.maze_3d(man.Config(), "paper", seed).success_rate,
                          "test_the_papers_gamma_and_observation_do_not_solve_it_in_that_budget", "<= 0.75"),
        "coupled-man": (lambda seed: t.coupled("man", 1, seed),
                        "test_man_coordinates_coupled_sub_actions_that_independent_heads_cannot", ">= 0.9"),
        "coupled-branch": (lambda seed: t.coupled("branch", 1, seed), "(its control)", "<= 0.4"),
        "uncoupled-man": (lambda seed: t.coupled("man", None, seed),
                          "test_on_the_uncoupled_maze_independent_heads_do_as_well", ">= 0.7"),
        "uncoupled-branch": (lambda seed: t.coupled("branch", None, seed),
                             "test_on_the_uncoupled_maze_independent_heads_do_as_well", ">= 0.85"),
        "paste-learned": (lambda seed: pasted(seed)["learned"],
                          "test_the_pasted_block_runs_alone_and_its_loop_learns_a_maze", ">= 0.75"),
        "paste-untrained": (lambda seed: pasted(seed)["untrained"], "(its control)", "<= 0.3"),
        "lesson-first": (lambda seed: lesson(seed)[0],
                         "test_the_pasted_block_alone_runs_its_lesson_and_prints_a_rising_curve", "<= -15"),
        "lesson-last": (lambda seed: lesson(seed)[-1], "(the same test)", ">= -6.5"),
        "reach-man": (lambda seed: loco.reach("man", seed=seed), "test_man_learns_a_small_discretised_box_task",
                      ">= -9"),
        "reach-untrained": (lambda seed: loco.reach("man", steps=0, seed=seed), "(its control)", "<= -20"),
    }


def fingerprint() -> str:
    """A hash of the weights after 1,000 updates of a short MAN run on the 3-D maze: two
    kernel paths that give the same one are, for these networks, the same path."""
    sys.path.insert(0, str(ROOT))
    import hashlib

    import torch

    import envs
    import man

    torch.set_num_threads(1)
    trainer = man.Trainer(envs.MazeEnv(3), man.Config(steps=1_100, learning_starts=100, eval_every=0, eval_episodes=1))
    trainer.run()
    weights = b"".join(p.detach().numpy().tobytes() for p in trainer.agent.q_online.parameters())
    return f"weights {hashlib.sha256(weights).hexdigest()[:12]} (torch {torch.backends.cpu.get_cpu_capability()})"


def child(names: list[str], seed: int):
    """In a process of one kernel path: a JSON line per figure."""
    import torch

    torch.set_num_threads(1)
    table = figures()
    for name in names:
        start = time.perf_counter()
        value = float(table[name][0](seed))
        print(json.dumps({"name": name, "seed": seed, "value": value, "s": round(time.perf_counter() - start, 1)}),
              flush=True)


def run_child(path: str, args: list[str]) -> str:
    env = {**os.environ, **KERNEL_PATHS[path], "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, __file__, *args], env=env, capture_output=True, text=True, cwd=ROOT)
    if done.returncode != 0:
        raise RuntimeError(f"{path} {args}: {done.stderr.strip().splitlines()[-1:]}")
    return done.stdout


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seeds", type=int, default=5)
    parser.add_argument("--paths", default=",".join(KERNEL_PATHS), help="kernel paths, comma-separated")
    parser.add_argument("--only", nargs="+", metavar="NAME", help="these figures only")
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--csv", type=Path, help="also write every value (figure, path, seed, value)")
    parser.add_argument("--child", nargs="+", help=argparse.SUPPRESS)
    parser.add_argument("--fingerprint", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.fingerprint:
        print(fingerprint())
        return 0
    if args.child:
        child(args.child[1:], int(args.child[0]))
        return 0
    paths = args.paths.split(",")
    table = figures()
    names = args.only or list(table)
    unknown = set(names) - set(table)
    if unknown:
        parser.error(f"unknown figures: {', '.join(sorted(unknown))}; known: {', '.join(table)}")
    start = time.time()
    with ThreadPoolExecutor(args.jobs) as pool:
        prints = dict(zip(paths, pool.map(lambda p: run_child(p, ["--fingerprint"]).strip(), paths)))
        for path, text in prints.items():
            print(f"{path:10} {' '.join(f'{k}={v}' for k, v in KERNEL_PATHS[path].items()) or '(this CPU)':45} {text}")
        work = [(path, seed) for seed in range(args.seeds) for path in paths]
        outputs = pool.map(lambda job: (job, run_child(job[0], ["--child", str(job[1]), *names])), work)
        values = {}  # (name, path) -> [value per seed]
        rows = []
        for (path, seed), out in outputs:
            for line in out.splitlines():
                record = json.loads(line)
                values.setdefault((record["name"], path), []).append(record["value"])
                rows.append([record["name"], path, seed, record["value"], record["s"]])
            print(f"  done: {path} seed {seed} ({time.time() - start:.0f} s)", flush=True)
    print(f"\n{'figure':30} {'bound':>8} {'worst..best over every seed and path':>38}   per path: mean (min..max)")
    for name in names:
        every = [v for path in paths for v in values.get((name, path), [])]
        per_path = "  ".join(f"{path} {statistics.mean(values[name, path]):.3f} "
                             f"({min(values[name, path]):.2f}..{max(values[name, path]):.2f})"
                             for path in paths if (name, path) in values)
        print(f"{name:30} {table[name][2]:>8} {min(every):>18.3f} .. {max(every):<18.3f}  {per_path}")
    if args.csv:
        with open(args.csv, "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["figure", "path", "seed", "value", "seconds"])
            writer.writerows(rows)
    print(f"\n{len(work)} processes, {time.time() - start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

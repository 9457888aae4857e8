"""A GPU check a person can run in a few minutes: every agent on every env on the device, held to the CPU.

    python bench/gpu_check.py [--device cuda] [--envs maze,stack,atari] [--agents man,dqn,ddqn,branch]
                              [--steps 300] [--game Boxing] [--no-cli] [--no-throughput]

Exit status: 0 when every check passes, 1 when one fails, 2 when the device is not there (the
same as ``man train --device cuda`` on a machine without a GPU). For each env (the 4-D maze,
block stacking with its action masks, Atari) and each agent:

1. **Results as on the CPU.** Two agents of one seed, one on the CPU and one on the device,
   start from equal weights (the weights are drawn on the CPU, then moved) and take the same
   ``UPDATES`` updates on the same minibatches, drawn from a short random run. Their losses,
   their Q-values on held observations and their greedy actions must agree within
   ``TOLERANCE``. For this part TF32 is off (``torch.backends.{cuda.matmul,cudnn}.allow_tf32``),
   so the device computes in float32 as the CPU does; only the order of the sums differs.
2. **Everything on the device.** The networks, the target networks and the optimizer's state
   live on the device, and while the device agent acts and updates, every ATen op is recorded
   (a ``TorchDispatchMode``): none may compute on the CPU (Python numbers that PyTorch wraps
   in 0-dim CPU tensors for a device op aside). Copies between host and device are
   counted apart, per update and per action: an update copies its minibatch in and its loss
   out, an action its observation (and mask) in and the chosen sub-actions out (and, where
   it explores under a mask, the valid sub-actions). The replay memory is host memory by
   design (7 GB for Atari).
3. **Training.** ``man.Trainer`` runs ``--steps`` steps on the device, updates included (TF32
   as the defaults leave it); the loss must stay finite; agent steps/s are printed.

Then the command line end to end: ``man train maze --device DEVICE``, ``man eval`` of that run
on the CPU (its mean return must equal ``summary.json``'s to printing precision), and a resume
on the device. Last, the throughput of the Atari MAN agent: acting, and training with the
Atari defaults (one update every 4 agent steps), eager and ``--compile``, with the compile
time apart. ``--device cpu`` runs every part on the CPU against the CPU (a smoke run of the
script itself; the agreement is then exact).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import math
import subprocess
import sys
import tempfile
import time
import traceback
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch
from torch.utils._python_dispatch import TorchDispatchMode
from torch.utils._pytree import tree_leaves

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "bench")]

import envs  # noqa: E402  (registers the envs)
import man  # noqa: E402

UPDATES = 12  # updates of the CPU-against-device agreement
HELD = 64  # held observations whose Q-values and greedy actions are compared
# The float32 results differ from the CPU's where only the order of the sums differs. Measured
# on the CPU over these UPDATES updates, relative to the largest |value| compared (at least 1):
# float32 against the same agent in float64 (the exact answer, to float32's eyes), on the maze
# and on stacking, man, dqn and ddqn: at most 9e-8 in the losses and 9e-8 in the Q-values;
# eager against --compile (the sums reordered and fused), every agent, the maze, stacking and
# Atari: at most 2e-7 and 3e-8. The tolerance is 500 times that, and far below the error of
# order 1 that a wrong index, mask or device copy gives.
TOLERANCE = 1e-4
COPIES = {torch.ops.aten._to_copy.default, torch.ops.aten.copy_.default, torch.ops.aten.lift_fresh.default,
          torch.ops.aten.lift_fresh_copy.default, torch.ops.aten._local_scalar_dense.default}


class DeviceAudit(TorchDispatchMode):
    """Every ATen op while it is on, sorted: ``host_ops`` (op name -> count) computed with a
    CPU tensor of one element or more as an output (a 0-dim CPU tensor is a Python number
    wrapped for a device op, which PyTorch allows); ``to_device`` and ``to_host``: the copies
    between host and device. On a device other than the CPU, an agent whose every tensor lives
    on it has no host ops."""

    def __init__(self):
        super().__init__()
        self.host_ops = collections.Counter()
        self.to_device = self.to_host = 0

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        out = func(*args, **(kwargs or {}))
        outputs = [t for t in tree_leaves(out) if isinstance(t, torch.Tensor)]
        if func in COPIES:
            source = args[1] if func is torch.ops.aten.copy_.default else args[0]  # copy_(dst, src)
            to_host = not outputs or outputs[0].device.type == "cpu"  # .item() gives a number
            if source.device.type == "cpu" and not to_host:
                self.to_device += 1
            elif source.device.type != "cpu" and to_host:
                self.to_host += 1
        elif any(t.device.type == "cpu" and t.dim() > 0 for t in outputs):
            self.host_ops[str(func)] += 1
        return out


def make_envs(name: str, game: str):
    """(training env, evaluation env, settings) of one env of the check, kept small."""
    if name == "maze":
        return envs.MazeEnv(4), envs.MazeEnv(4), man.Config.maze()
    if name == "stack":
        return gym.make(envs.ENVS["stack"]), gym.make(envs.ENVS["stack"]), man.Config.stack()
    if name != "atari":
        raise ValueError(f"no env {name!r} in the check: maze, stack or atari")
    small = dict(buffer_size=2_000, target_update_every=50)  # the memory of a few hundred frames
    return (gym.make(envs.ENVS["atari"], game=game),
            gym.make(envs.ENVS["atari"], game=game, training=False, max_episode_frames=2_000),
            man.Config.atari(**small))


def minibatches(env, config: man.Config, count: int, held: int):
    """``count`` minibatches from a random run of the env on the CPU, and ``held`` observations."""
    warm = dataclasses.replace(config, steps=max(config.batch_size, held) + 50, learning_starts=10**9,
                               eval_every=0, checkpoint_every=0, device="cpu")
    trainer = man.Trainer(env, warm, env)
    trainer.run(stop=lambda: trainer.step >= warm.steps)  # random actions (ε = 1), no update
    rng = np.random.default_rng(0)
    return ([trainer.buffer.sample(config.batch_size, rng) for _ in range(count)],
            trainer.buffer.sample(held, rng).s)


def agreement(env, config: man.Config, device: str) -> dict:
    """The CPU agent against the device agent over the same updates (part 1), the device
    agent's tensors and ops (part 2)."""
    batches, held = minibatches(env, config, UPDATES, HELD)
    cpu = man.make_agent(env, dataclasses.replace(config, device="cpu"))
    dev = man.make_agent(env, dataclasses.replace(config, device=device))
    update_audit, act_audit = DeviceAudit(), DeviceAudit()
    tf32 = torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32
    torch.backends.cuda.matmul.allow_tf32 = torch.backends.cudnn.allow_tf32 = False
    try:
        loss_cpu = [cpu.update(batch) for batch in batches]
        with update_audit:
            loss_dev = [dev.update(batch) for batch in batches]
        mask = None if batches[0].mask is None else batches[0].mask[0]
        with act_audit:
            dev.act(held[0], explore=False, mask=mask)
            dev.epsilon = 1.0
            dev.act(held[1], explore=True, mask=mask)  # random sub-actions (valid ones where masked)
        with torch.no_grad():
            s = torch.as_tensor(held)
            greedy_cpu, greedy_dev = man.greedy_chain(cpu.q_online, s), man.greedy_chain(dev.q_online, s.to(device))
            q_cpu = cpu.q_online(s, greedy_cpu)
            q_dev = dev.q_online(s.to(device), greedy_dev).cpu()
            same_greedy = (greedy_cpu == greedy_dev.cpu()).all(dim=-1).float().mean().item()
    finally:
        torch.backends.cuda.matmul.allow_tf32, torch.backends.cudnn.allow_tf32 = tf32
    losses = torch.tensor([loss_cpu, loss_dev])
    return {"loss_diff": relative(losses[0], losses[1]), "q_diff": relative(q_cpu, q_dev),
            "same_greedy": same_greedy, "off_device": off_device(dev, device),
            "host_ops": dict(update_audit.host_ops + act_audit.host_ops),
            "update_copies": (update_audit.to_device / UPDATES, update_audit.to_host / UPDATES),
            "act_copies": (act_audit.to_device / 2, act_audit.to_host / 2)}


def relative(a: torch.Tensor, b: torch.Tensor) -> float:
    """max |a − b| over the largest |a| (at least 1), over the finite entries (Q is −inf past
    a level's K); inf where a and b are not finite in the same places."""
    finite = a.isfinite()
    if not torch.equal(finite, b.isfinite()):
        return math.inf
    a, b = a[finite], b[finite]
    return ((a - b).abs().max() / a.abs().max().clamp(min=1.0)).item()


def off_device(agent: man.Agent, device: str) -> list[str]:
    """The names of the agent's tensors (weights, target weights, optimizer state) not on ``device``."""
    want = torch.device(device).type
    tensors = {f"online.{k}": v for k, v in agent.q_online.state_dict().items()}
    tensors |= {f"target.{k}": v for k, v in agent.q_target.state_dict().items()}
    tensors |= {f"optimizer.{i}.{k}": v for i, state in enumerate(agent.optimizer.state.values())
                for k, v in state.items() if isinstance(v, torch.Tensor)}
    return [name for name, v in tensors.items() if v.device.type != want]


def training(env, eval_env, config: man.Config, device: str, steps: int) -> tuple[float, float]:
    """(agent steps/s, last loss) of ``man.Trainer`` on the device for ``steps`` steps."""
    config = dataclasses.replace(config, steps=steps, learning_starts=min(config.learning_starts, steps // 3),
                                 eval_every=0, eval_episodes=1, checkpoint_every=0, device=device)
    trainer = man.Trainer(env, config, eval_env)
    start = time.perf_counter()
    trainer.run(stop=lambda: trainer.step >= steps)  # stopped at the end: no final evaluation
    return steps / (time.perf_counter() - start), trainer.last_loss


def check_row(name: str, agent: str, game: str, device: str, steps: int) -> tuple[list[str], list[str]]:
    """(the table's cells, the failures) of one env and agent."""
    env, eval_env, config = make_envs(name, game)
    config = dataclasses.replace(config, agent=agent)
    found = agreement(env, config, device)
    rate, loss = training(env, eval_env, config, device, steps)
    failures = []
    if not (found["loss_diff"] <= TOLERANCE and found["q_diff"] <= TOLERANCE):
        failures.append(f"results differ from the CPU's by {max(found['loss_diff'], found['q_diff']):.1e} > "
                        f"{TOLERANCE:.0e}")
    if found["same_greedy"] < 1.0:
        failures.append(f"greedy actions differ from the CPU's on {1 - found['same_greedy']:.0%} of the held "
                        "observations")
    if found["off_device"]:
        failures.append(f"not on {device}: {', '.join(found['off_device'][:4])}")
    if found["host_ops"] and device != "cpu":
        failures.append("ops on the CPU: " + ", ".join(f"{op} x{n}" for op, n in sorted(found["host_ops"].items())))
    if not math.isfinite(loss):
        failures.append(f"training loss {loss}")
    host_ops = sum(found["host_ops"].values()) if device != "cpu" else "-"
    cells = [name if name != "atari" else f"atari {game}", agent, f"{found['loss_diff']:.1e}", f"{found['q_diff']:.1e}",
             f"{found['same_greedy']:.0%}", "yes" if not found["off_device"] else "NO", str(host_ops),
             "{:g} / {:g}".format(*found["update_copies"]), "{:g} / {:g}".format(*found["act_copies"]),
             f"{rate:.0f}", f"{loss:.3g}"]
    return cells, failures


def command_line(device: str) -> list[str]:
    """``man train`` on the device, ``man eval`` of the run on the CPU, a resume on the device:
    the failures."""
    failures = []
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        man_cli = [sys.executable, "-m", "cli"]
        steps = [(man_cli + ["train", "maze", "--dims", "3", "--steps", "800", "--eval-every", "400",
                             "--eval-episodes", "5", "--device", device, "--out", str(run), "--quiet"], "train"),
                 (man_cli + ["eval", str(run), "--episodes", "5", "--device", "cpu"], "eval"),
                 (man_cli + ["train", "--resume", str(run), "--steps", "1200", "--quiet"], "resume")]
        for command, what in steps:
            done = subprocess.run(command, cwd=ROOT, capture_output=True, text=True, timeout=300)
            if done.returncode != 0:
                said = (done.stderr or done.stdout).strip()[-300:]
                return failures + [f"man {what} exited {done.returncode}: {said}"]
            if what == "train":
                summary = json.loads((run / "summary.json").read_text())
                if summary.get("device") != str(torch.device(device)):
                    failures.append(f"summary.json says device {summary.get('device')!r}")
            if what == "eval":
                shown = f"{summary['mean_return']:.2f}"
                if shown not in done.stdout:
                    failures.append(f"man eval on the CPU did not repeat the run's mean return {shown}: "
                                    f"{done.stdout.strip()[-200:]}")
        resumed = json.loads((run / "summary.json").read_text())
        if resumed.get("steps") != 1200:
            failures.append(f"the resumed run ended at {resumed.get('steps')} steps, not 1200")
    return failures


def atari_throughput(game: str, device: str, steps: int):
    """(label, acting steps/s, training steps/s, ms per update, seconds of the first update) of
    the Atari MAN agent (a CNN per sub-action), eager and compiled; from bench/atari.py."""
    from atari import agent_rates

    rows = []
    for label, compile in (("eager", False), ("--compile", True)):
        acting, trained, per_update, _, first = agent_rates(game, "man", False, steps, device, compile=compile)
        rows.append((label, acting, trained, per_update, first))
    return rows


def raised(error: Exception) -> str:
    """An exception as one line, with where in this project's code it was raised."""
    frames = [f for f in traceback.extract_tb(error.__traceback__) if Path(f.filename).parent in (ROOT, ROOT / "bench")]
    where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno}" if frames else ""
    return f"{type(error).__name__}{where}: {str(error).splitlines()[0] if str(error) else ''}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda", help="cuda, cuda:N, or cpu (a smoke run of the script)")
    parser.add_argument("--envs", default="maze,stack,atari")
    parser.add_argument("--agents", default="man,dqn,ddqn,branch")
    parser.add_argument("--steps", type=int, default=300, help="training steps of each env and agent")
    parser.add_argument("--game", default="Boxing")
    parser.add_argument("--no-cli", action="store_true", help="leave out the command-line part")
    parser.add_argument("--no-throughput", action="store_true", help="leave out the Atari throughput")
    args = parser.parse_args(argv)
    from rich.console import Console
    from rich.table import Table

    console = Console(width=150)
    if args.device != "cpu":
        try:
            man.check_device(args.device)
        except ValueError as error:
            console.print(f"gpu_check: {error} (torch {torch.__version__}); nothing to check", highlight=False)
            return 2
        name = torch.cuda.get_device_name(torch.device(args.device))
    else:
        name = "the CPU"
    torch.set_num_threads(1)
    console.print(f"GPU check on {args.device} ({name}), torch {torch.__version__}, CUDA {torch.version.cuda}; "
                  f"CPU reference on 1 thread", highlight=False)
    started = time.perf_counter()
    table = Table(title=f"every agent on every env: {UPDATES} updates against the CPU (tolerance {TOLERANCE:.0e}), "
                        f"then {args.steps} training steps", title_justify="left")
    for column in ("env", "agent", "loss diff", "Q diff", "same greedy", "on device", "host ops",
                   "update copies in/out", "action copies in/out", "steps/s", "last loss"):
        table.add_column(column, justify="right")
    failures = []
    for name in args.envs.split(","):
        for agent in args.agents.split(","):
            try:
                cells, failed = check_row(name, agent, args.game, args.device, args.steps)
            except Exception as error:  # noqa: BLE001  (a check reports every failure, then exits 1)
                cells, failed = [name, agent, *["-"] * 9], [f"raised {raised(error)}"]
            table.add_row(*cells, style="red" if failed else None)
            failures += [f"{name} {agent}: {failure}" for failure in failed]
    console.print(table)
    if not args.no_cli:
        try:
            failed = command_line(args.device)
        except Exception as error:  # noqa: BLE001
            failed = [f"raised {raised(error)}"]
        console.print(f"command line (man train on {args.device}, man eval on the CPU, resume on {args.device}): "
                      + ("ok" if not failed else "FAILED"), highlight=False)
        failures += [f"command line: {failure}" for failure in failed]
    if not args.no_throughput and "atari" in args.envs.split(","):
        try:
            rates = atari_throughput(args.game, args.device, max(args.steps, 400))
        except Exception as error:  # noqa: BLE001
            rates, failures = [], failures + [f"Atari throughput: raised {raised(error)}"]
        for label, acting, trained, per_update, first in rates:
            console.print(f"Atari {args.game}, MAN (a CNN per sub-action), {label}: acting {acting:.0f} agent steps/s, "
                          f"training {trained:.0f} agent steps/s, {per_update:.1f} ms per update, "
                          f"first update {first:.1f} s", highlight=False)
    for failure in failures:
        console.print(f"FAILED {failure}", style="red", highlight=False)
    console.print(f"{'all checks passed' if not failures else f'{len(failures)} checks failed'} "
                  f"in {time.perf_counter() - started:.0f} s", highlight=False)
    return 1 if failures else 0


if __name__ == "__main__":
    sys.exit(main())

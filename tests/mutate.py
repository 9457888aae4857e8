"""The mutation check: plant one plausible bug at a time and see the default test run catch it.

    python tests/mutate.py                 # every mutant, one after another
    python tests/mutate.py --jobs 2        # two at a time (one per core)
    python tests/mutate.py --only soft-update-never hard-copy-never
    python tests/mutate.py --list          # names and what each one breaks

Each mutant is a small source edit of one file (``man.py``, ``envs.py``, ``cli.py``, a module
of ``harness/`` or a benchmark: an exact text and its replacement), applied to a throw-away copy of the checkout (every file git tracks or would
track). The copy then runs ``python -m pytest -x`` with the project's own settings, so the
``slow`` tests stay out, exactly as the README's test command. A mutant names the tests most
likely to catch it; those run first, and only if they all pass does the whole default run
follow. The hint only orders the work: a mutant counts as caught when any test of the
default run fails, and as missed only when the whole default run passes.

The check exits non-zero when a mutant is missed, or when its source text is no longer found
exactly once (the code moved: move the mutant with it), so the list cannot rot silently.
This file is not collected by pytest (its name does not start with ``test_``).
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Mutant:
    name: str
    what: str  # the bug, in words
    file: str
    edits: tuple[tuple[str, str], ...]  # (exact source text, replacement), each found exactly once
    hint: tuple[str, ...] = ()  # tests to run first: pytest node ids or files


def mutant(name, what, file, old, new, *hint, more=()):
    return Mutant(name, what, file, ((old, new), *more), tuple(hint))


DEEP, TARGETS, TABULAR = "tests/test_deep.py", "tests/test_targets.py", "tests/test_tabular.py"
LEARNING, RESUME, REPLAY = "tests/test_learning.py", "tests/test_resume.py", "tests/test_replay.py"
ENVS, STACK, ATARI = "tests/test_envs.py", "tests/test_stack.py", "tests/test_atari.py"
TRAINING, LOCOMOTION, REFERENCE = "tests/test_training.py", "tests/test_locomotion.py", "tests/test_reference.py"
TENSORBOARD = f"{RESUME}::test_tensorboard_logs_the_csv_columns_and_a_resumed_run_hides_its_replayed_steps"

MUTANTS = [
    # -- the target network ---------------------------------------------------------------
    mutant("soft-update-never", "the soft target update does nothing (the authors' bug)", "man.py",
           "        theta_target.lerp_(theta, tau)  # θ⁻ + τ (θ − θ⁻)",
           "        pass  # θ⁻ + τ (θ − θ⁻)", DEEP),
    mutant("hard-copy-never", "the hard target copy never happens", "man.py",
           "    q_target.load_state_dict(q_online.state_dict())",
           "    pass", DEEP),
    mutant("tau-wrong", "the soft update uses 1 - τ instead of τ", "man.py",
           "theta_target.lerp_(theta, tau)",
           "theta_target.lerp_(theta, 1 - tau)", DEEP),
    mutant("tau-not-passed", "Config.tau never reaches the agent", "man.py",
           "gamma=config.gamma, tau=config.tau,",
           "gamma=config.gamma, tau=0.005,", TRAINING),
    mutant("hard-copy-off-by-one", "the copy every C updates comes one update late", "man.py",
           "if self.updates % self.target_update_every == 0:",
           "if self.updates % self.target_update_every == 1:", DEEP),
    mutant("target-copy-before-count", "the hard copy is judged before the update is counted", "man.py",
           "        self.updates += 1\n        self.update_target()",
           "        self.update_target()\n        self.updates += 1", DEEP),
    # -- no bootstrapping -----------------------------------------------------------------
    mutant("dqn-gamma-ignored", "DQN's target ignores γ (γ = 1)", "man.py",
           "return r + gamma * (1 - terminated) * q_next_target.max(dim=-1).values",
           "return r + (1 - terminated) * q_next_target.max(dim=-1).values", TARGETS),
    mutant("dqn-no-bootstrap", "DQN's target never bootstraps", "man.py",
           "return r + gamma * (1 - terminated) * q_next_target.max(dim=-1).values",
           "return r + 0 * q_next_target.max(dim=-1).values", TARGETS),
    mutant("ddqn-gamma-ignored", "Double DQN's target ignores γ", "man.py",
           "return r + gamma * (1 - terminated) * double_q(q_next_online, q_next_target)",
           "return r + (1 - terminated) * double_q(q_next_online, q_next_target)", TARGETS),
    mutant("ddqn-no-bootstrap", "Double DQN's target never bootstraps", "man.py",
           "return r + gamma * (1 - terminated) * double_q(q_next_online, q_next_target)",
           "return r + 0 * double_q(q_next_online, q_next_target)", TARGETS),
    mutant("man-gamma-ignored", "the MAN target (paper and code readings) ignores γ", "man.py",
           "return r[..., None] + gamma * (1 - terminated[..., None]) * v_next[..., j]",
           "return r[..., None] + (1 - terminated[..., None]) * v_next[..., j]", TARGETS),
    mutant("man-no-bootstrap", "the MAN target never bootstraps", "man.py",
           "return r[..., None] + gamma * (1 - terminated[..., None]) * v_next[..., j]",
           "return r[..., None] + 0 * v_next[..., j]", TARGETS),
    mutant("chain-gamma-ignored", "the chain target ignores γ", "man.py",
           "y[..., -1] = r + gamma * (1 - terminated) * v1_next",
           "y[..., -1] = r + (1 - terminated) * v1_next", TARGETS),
    mutant("chain-no-bootstrap", "the chain target never bootstraps", "man.py",
           "y[..., -1] = r + gamma * (1 - terminated) * v1_next",
           "y[..., -1] = r + 0 * v1_next", TARGETS),
    mutant("branch-gamma-ignored", "the branch target ignores γ", "man.py",
           "y = r + gamma * (1 - terminated) * v_next.mean(dim=-1)",
           "y = r + (1 - terminated) * v_next.mean(dim=-1)", TARGETS, DEEP),
    mutant("branch-no-bootstrap", "the branch target never bootstraps", "man.py",
           "y = r + gamma * (1 - terminated) * v_next.mean(dim=-1)",
           "y = r + 0 * v_next.mean(dim=-1)", TARGETS, DEEP),
    mutant("gamma-not-passed", "Config.gamma never reaches the agent (γ = 0)", "man.py",
           "gamma=config.gamma, tau=config.tau,",
           "gamma=0.0, tau=config.tau,", LEARNING),
    mutant("tabular-gamma-ignored", "the tabular agent's targets ignore its γ", "man.py",
           "y[k] = r + self.gamma * (1 - d) * self.q(next_state, prefix[:j]).max()",
           "y[k] = r + 1.0 * (1 - d) * self.q(next_state, prefix[:j]).max()", TABULAR),
    # -- terminal and truncated -----------------------------------------------------------
    mutant("truncation-is-terminal", "a time-limit truncation is stored as terminal", "man.py",
           "self.buffer.add(self.obs, a, reward, obs_next, terminated, self.mask, mask_next)",
           "self.buffer.add(self.obs, a, reward, obs_next, terminated or truncated, self.mask, mask_next)",
           TRAINING, DEEP),
    mutant("truncation-stores-reset-obs", "the stored s' of a truncated step is the next episode's start",
           "man.py",
           "            if terminated or truncated:\n                self.episode += 1",
           "            if truncated:\n                obs_next, _ = self.env.reset()\n"
           "                self.buffer.s_next[(self.buffer.pos - 1) % self.buffer.capacity] = obs_next\n"
           "            if terminated or truncated:\n                self.episode += 1", TRAINING),
    mutant("terminal-bootstrapped", "a terminal s' is stored as not terminal", "man.py",
           "self.buffer.add(self.obs, a, reward, obs_next, terminated, self.mask, mask_next)",
           "self.buffer.add(self.obs, a, reward, obs_next, False, self.mask, mask_next)", TRAINING, LEARNING),
    mutant("terminal-ignored-in-update", "the update drops the done flags", "man.py",
           "y = self.targets(s, a, r, s_next, terminated, mask, mask_next)",
           "y = self.targets(s, a, r, s_next, torch.zeros_like(terminated), mask, mask_next)", DEEP, LEARNING),
    # -- the enriched state ---------------------------------------------------------------
    mutant("codes-dropped-acting", "acting (one observation) never writes a^k into u^{k+1}", "man.py",
           "            if k < self.n - 1 and net.enriched:\n                u.scatter_(1, (net.offsets[k] + a_k)[:, None], 1.0)",
           "            if k < self.n - 1 and net.enriched and B > 1:\n                u.scatter_(1, (net.offsets[k] + a_k)[:, None], 1.0)", DEEP),
    mutant("codes-raw-acting", "the chain (acting and the greedy chain) feeds a^k as a raw integer, not one-hot", "man.py",
           "u.scatter_(1, (net.offsets[k] + a_k)[:, None], 1.0)  # u^{k+1} = (u^k, a^k)",
           "u[:, net.offsets[k]] = a_k.float()  # u^{k+1} = (u^k, a^k)", DEEP),
    mutant("codes-dropped-greedy", "the greedy chain of a batch never writes A^k into u^{k+1}", "man.py",
           "            if k < self.n - 1 and net.enriched:\n                u.scatter_(1, (net.offsets[k] + a_k)[:, None], 1.0)",
           "            if k < self.n - 1 and net.enriched and B == 1:\n                u.scatter_(1, (net.offsets[k] + a_k)[:, None], 1.0)", DEEP),
    mutant("codes-dropped-training", "the enriched state of training has no codes", "man.py",
           "        codes.scatter_(1, a[:, :-1] + self.code_offsets, 1.0)  # (B, codes): a^{1:n-1}",
           "        pass", DEEP),
    mutant("codes-raw-training", "training feeds the earlier sub-actions as raw integers", "man.py",
           "        codes.scatter_(1, a[:, :-1] + self.code_offsets, 1.0)  # (B, codes): a^{1:n-1}",
           "        codes[:, self.code_offsets] = a[:, :-1].to(codes.dtype)", DEEP),
    mutant("codes-all-levels", "every level sees all earlier codes, u^k holds a^{k..n-1} too", "man.py",
           "        codes = codes[None] * self.code_mask[:, None, :]",
           "        codes = codes[None].expand(self.n, -1, -1)", DEEP),
    # -- the readings of the MAN target ---------------------------------------------------
    mutant("paper-uses-own-prefix", "the paper reading uses the transition's own prefix", "man.py",
           "# the greedy chain A_next at s_{t+1}\n            return man_target(r, terminated, self.gamma, self.greedy_values(s_next, valid_next))",
           "# the greedy chain A_next at s_{t+1}\n            return man_target(r, terminated, self.gamma, self.prefix_values(s_next, a, valid_next))", DEEP),
    mutant("code-uses-greedy-prefix", "the code reading uses the greedy chain", "man.py",
           "return man_target(r, terminated, self.gamma, self.prefix_values(s_next, a, valid_next))",
           "return man_target(r, terminated, self.gamma, self.greedy_values(s_next, valid_next))", DEEP),
    mutant("tabular-paper-uses-own-prefix", "the tabular paper reading uses the transition's own prefix", "man.py",
           "prefix = self.act(next_state, explore=False)",
           "prefix = action", TABULAR),
    mutant("next-level-off-by-one", "j = 2 + (k mod n) instead of 1 + (k mod n)", "man.py",
           "return [(k + 1) % n for k in range(n)]", "return [(k + 2) % n for k in range(n)]", TARGETS),
    mutant("next-level-self", "j = k: each level bootstraps from itself", "man.py",
           "return [(k + 1) % n for k in range(n)]", "return [k for k in range(n)]", TARGETS),
    mutant("chain-v1-with-prefix", "the chain reading's V^1(s') is read at level 2", "man.py",
           "v1_next = self.prefix_values(s_next, a, valid_next)[:, 0]",
           "v1_next = self.prefix_values(s_next, a, valid_next)[:, 1]", DEEP),
    mutant("tabular-branch-sees-prefix", "the tabular branch's rows are the enriched state", "man.py",
           "        return state  # not u^k", "        return state, tuple(prefix)  # not u^k", TABULAR),
    mutant("tabular-branch-one-level", "the tabular branch bootstraps from its first table only", "man.py",
           "v_next = torch.as_tensor(self.values(next_state, action))", "v_next = torch.as_tensor(self.values(next_state, ()))", TABULAR),
    mutant("tabular-targets-after-update", "the tabular update changes Q^1 before computing y^2", "man.py",
           "        y = self.targets(state, action, reward, next_state, terminated)\n        for k in range(self.n):\n",
           "        for k in range(self.n):\n            y = self.targets(state, action, reward, next_state, terminated)\n",
           TABULAR),
    # -- Double DQN -------------------------------------------------------------------------
    mutant("double-q-selects-by-target", "Double DQN's argmax is taken over the target values", "man.py",
           "    a_star = q_online.argmax(dim=-1, keepdim=True)  # (B, 1)",
           "    a_star = q_target.argmax(dim=-1, keepdim=True)  # (B, 1)", TARGETS),
    mutant("ddqn-selects-by-target", "the ddqn agent selects a' with the target net", "man.py",
           "q_next_online = masked(self.q_online(self.q_online.encode(s_next))[0], valid_flat)",
           "q_next_online = masked(self.q_target(self.q_target.encode(s_next))[0], valid_flat)", DEEP),
    mutant("ddqn-evaluates-by-online", "the ddqn agent evaluates a' with the online net", "man.py",
           "return ddqn_target(r, terminated, self.gamma, q_next_online, q_next_target)[:, None]",
           "return ddqn_target(r, terminated, self.gamma, q_next_online, self.q_online(self.q_online.encode(s_next))[0])[:, None]", DEEP),
    mutant("dqn-evaluates-by-online", "the dqn agent's max is over the online net", "man.py",
           "return dqn_target(r, terminated, self.gamma, masked(q_next_target, valid_flat))[:, None]",
           "return dqn_target(r, terminated, self.gamma, masked(self.q_online(self.q_online.encode(s_next))[0], valid_flat))[:, None]", DEEP),
    mutant("greedy-chain-by-target", "the paper reading's greedy chain at s' is the target net's", "man.py",
           "        net, B = self.q_online, s.shape[0]", "        net, B = self.q_target, s.shape[0]", DEEP),
    mutant("paper-evaluates-by-online", "the paper reading evaluates the greedy chain with the online net", "man.py",
           "q = self.q_target(self.q_target.enrich(s, A))  # (n, B, max K)",
           "q = self.q_online(self.q_online.enrich(s, A))  # (n, B, max K)", DEEP),
    mutant("code-evaluates-by-online", "the code and chain readings evaluate with the online net", "man.py",
           "return double_q(q_online, self.q_target(self.q_target.enrich(s, prefix))).T",
           "return double_q(q_online, self.q_online(self.q_online.enrich(s, prefix))).T", DEEP),
    # -- action masks -----------------------------------------------------------------------
    mutant("mask-next-ignored", "the targets ignore the mask at s'", "man.py",
           "        valid_next = self.valid(mask_next)", "        valid_next = None", DEEP),
    mutant("paper-mask-next-ignored", "the paper reading's greedy chain at s' ignores the mask", "man.py",
           "A = self.greedy(s, valid)  # (B, n)",
           "A = self.greedy(s, None)  # (B, n)", DEEP),
    mutant("code-mask-next-ignored", "the code and chain readings' max at s' ignores the mask", "man.py",
           "q_online = masked(self.q_online(self.q_online.enrich(s, prefix)), valid)",
           "q_online = self.q_online(self.q_online.enrich(s, prefix))", DEEP),
    mutant("chain-mask-now-ignored", "the chain reading ignores the mask at s", "man.py",
           "self.prefix_values(s, a, self.valid(mask)), v1_next)",
           "self.prefix_values(s, a, None), v1_next)", DEEP),
    mutant("dqn-mask-next-ignored", "DQN's max at s' ignores the mask", "man.py",
           "return dqn_target(r, terminated, self.gamma, masked(q_next_target, valid_flat))[:, None]",
           "return dqn_target(r, terminated, self.gamma, q_next_target)[:, None]", DEEP),
    mutant("act-greedy-mask-ignored", "greedy acting ignores the mask", "man.py",
           "a = self.chain(s, explored, valid)[0].cpu().numpy()",
           "a = self.chain(s, explored, None)[0].cpu().numpy()", DEEP),
    mutant("act-explore-mask-ignored", "exploration ignores the mask", "man.py",
           "return int(self.rng.choice(np.flatnonzero(valid[k, 0, : self.nvec[k]].cpu().numpy())))  # a valid one",
           "return int(self.rng.integers(self.nvec[k]))  # a valid one", DEEP),
    mutant("eval-mask-ignored", "evaluation acts without the env's mask", "man.py",
           "agent.act(obs, explore=False, mask=env_mask(info))", "agent.act(obs, explore=False, mask=None)",
           TRAINING, STACK),
    mutant("terminal-mask-not-forced-valid", "a terminal s' with no valid action is stored as it is",
           "man.py",
           "self.mask_next[i] = True if terminated else mask_next", "self.mask_next[i] = mask_next", REPLAY),
    # -- exploration and evaluation -------------------------------------------------------
    mutant("epsilon-never-applied", "acting is always greedy", "man.py",
           '            if joint or explore and self.explore == "sub" and self.rng.random() < self.epsilon:\n',
           "            if False:\n", DEEP, TRAINING),
    mutant("joint-exploration-per-sub-action", "explore='joint' still draws once per sub-action", "man.py",
           'if joint or explore and self.explore == "sub" and self.rng.random() < self.epsilon:',
           "if joint or explore and self.rng.random() < self.epsilon:", DEEP),
    mutant("joint-exploration-never", "explore='joint' never explores", "man.py",
           'joint = explore and self.explore == "joint" and self.rng.random() < self.epsilon',
           "joint = False", DEEP),
    mutant("epsilon-schedule-no-end", "ε decays to 0, not to its end value", "man.py",
           "return start + (end - start) * min(step / duration, 1.0)",
           "return start + (0.0 - start) * min(step / duration, 1.0)", TRAINING),
    mutant("epsilon-schedule-no-floor", "ε keeps falling past its end value", "man.py",
           "return start + (end - start) * min(step / duration, 1.0)",
           "return start + (end - start) * (step / duration)", TRAINING),
    mutant("epsilon-schedule-not-used", "the loop never schedules ε (stays at 1)", "man.py",
           "            agent.epsilon = 1.0 if self.step < c.learning_starts else linear_schedule(\n"
           "                self.step - c.learning_starts, c.eps_start, c.eps_end, c.eps_decay_steps)\n",
           "", TRAINING, LEARNING),
    mutant("maze-defaults-paper-gamma", "the maze's defaults keep the paper's γ 0.99", "man.py",
           'return cls(**{"gamma": 0.5, "steps": 60_000, **overrides})',
           'return cls(**{"gamma": 0.99, "steps": 60_000, **overrides})', LEARNING),
    mutant("burn-in-not-random", "the burn-in follows the ε schedule, not uniformly random actions", "man.py",
           "agent.epsilon = 1.0 if self.step < c.learning_starts else linear_schedule(",
           "agent.epsilon = linear_schedule(", TRAINING),
    mutant("epsilon-decays-from-step-0", "ε decays from step 0, inside the burn-in", "man.py",
           "                self.step - c.learning_starts, c.eps_start, c.eps_end, c.eps_decay_steps)",
           "                self.step, c.eps_start, c.eps_end, c.eps_decay_steps)", TRAINING),
    mutant("flat-head-not-checked", "a flat head too large for the machine is allocated anyway", "man.py",
           "            check_flat_head(self.nvec[0], hidden[-1], memory_bytes(device))", "            pass", DEEP),
    mutant("flat-head-one-copy-fewer", "the flat head's memory counts four copies, not five", "man.py",
           "need = 5 * 4 * joint_actions * (width + 1)", "need = 4 * 4 * joint_actions * (width + 1)",
           DEEP),
    mutant("flat-head-no-bias", "the flat head's size leaves out the biases", "man.py",
           "need = 5 * 4 * joint_actions * (width + 1)", "need = 5 * 4 * joint_actions * width",
           DEEP),
    mutant("eval-same-episode", "every evaluation episode resets with the same seed", "man.py",
           "        obs, info = env.reset(seed=seed + i)", "        obs, info = env.reset(seed=seed)", TRAINING),
    mutant("eval-explores", "evaluation explores with the agent's training ε", "man.py",
           "agent.act(obs, explore=False, mask=env_mask(info))", "agent.act(obs, explore=True, mask=env_mask(info))",
           TRAINING),
    mutant("eval-epsilon-ignored", "evaluation's ε is never applied", "man.py",
           "            if epsilon > 0 and rng.random() < epsilon:", "            if False:", DEEP),
    # -- the loss ---------------------------------------------------------------------------
    mutant("loss-mean-over-heads", "the loss is averaged over the heads, not summed", "man.py",
           'loss = td_loss(q_taken, y, reduction="none").mean(dim=0).sum()',
           'loss = td_loss(q_taken, y, reduction="none").mean()', DEEP),
    mutant("loss-huber-is-mse", "the Huber loss is MSE", "man.py",
           'td_loss = F.smooth_l1_loss if self.loss == "huber" else F.mse_loss', "td_loss = F.mse_loss", DEEP),
    mutant("loss-q-of-wrong-action", "Q^k(u^k, ·) is read at a^1 for every level", "man.py",
           "q_taken = q.gather(-1, a.T[..., None]).squeeze(-1).T",
           "q_taken = q.gather(-1, a[:, :1].T.expand(self.n, -1)[..., None]).squeeze(-1).T", DEEP),
    mutant("gradient-reaches-target", "the target is not detached: the target nets get gradients",
           "man.py", "    @torch.no_grad()\n    def targets(", "    def targets(", DEEP,
           more=(("self.q_target = copy.deepcopy(self.q_online).requires_grad_(False)",
                  "self.q_target = copy.deepcopy(self.q_online)"),)),
    # -- replay -----------------------------------------------------------------------------
    mutant("replay-samples-unwritten", "sampling draws slots never written", "man.py",
           "        i = rng.integers(self.size, size=batch_size)", "        i = rng.integers(self.capacity, size=batch_size)",
           REPLAY),
    mutant("replay-wrap-off-by-one", "the ring wraps one slot early", "man.py",
           "        self.pos = (i + 1) % self.capacity", "        self.pos = (i + 1) % (self.capacity - 1)", REPLAY),
    mutant("replay-size-past-capacity", "the size grows past the capacity", "man.py",
           "        self.size = min(self.size + 1, self.capacity)\n\n    def sample(self, batch_size, rng) -> Batch:\n"
           "        i = rng",
           "        self.size = min(self.size + 1, self.capacity + 1)\n\n    def sample(self, batch_size, rng) -> Batch:\n"
           "        i = rng", REPLAY),
    mutant("replay-stores-s-as-next", "s' is stored as s", "man.py",
           "np.ravel(s), a, r, np.ravel(s_next), terminated)", "np.ravel(s), a, r, np.ravel(s), terminated)", REPLAY),
    mutant("frames-mix-episodes", "a new episode's s is taken for the previous s'", "man.py",
           "if self.last is not None and np.array_equal(s, self.stacks(self.last)):",
           "if self.last is not None:", REPLAY, ATARI),
    mutant("frames-ring-too-small", "the frame ring has capacity slots, not capacity + k", "man.py",
           "self.frames = np.zeros((self.capacity + self.k, *frame_shape), np.uint8)",
           "self.frames = np.zeros((self.capacity, *frame_shape), np.uint8)", REPLAY, ATARI),
    mutant("frames-keep-overwritten", "transitions whose frames were overwritten stay sampleable", "man.py",
           "while self.s_frames[(self.pos - self.size) % self.capacity, 0] < oldest_kept:",
           "while False:", REPLAY, ATARI),
    mutant("frames-next-off-by-one", "s' is read one frame early", "man.py",
           "next_numbers = np.concatenate([s_numbers[:, 1:], self.next_frame[i, None]], axis=1)",
           "next_numbers = np.concatenate([s_numbers[:, 1:], self.next_frame[i, None] - 1], axis=1)", REPLAY, ATARI),
    # -- checkpoints ------------------------------------------------------------------------
    mutant("checkpoint-no-replay-rng", "resume leaves out the replay-sampling RNG", "man.py",
           '        self.rng.bit_generator.state = state["rng"]\n        torch.set_rng_state',
           "        torch.set_rng_state", RESUME),
    mutant("checkpoint-no-agent-rng", "resume leaves out the exploration RNG", "man.py",
           '        self.rng.bit_generator.state = state["rng"]\n        self.updates',
           "        self.updates", RESUME),
    mutant("checkpoint-no-optimizer", "resume leaves out the optimiser state", "man.py",
           '        self.optimizer.load_state_dict(state["optimizer"])\n', "", RESUME),
    mutant("checkpoint-no-buffer", "resume leaves out the replay buffer", "man.py",
           '        self.buffer.load_state_dict(state["buffer"])\n', "", RESUME),
    mutant("checkpoint-no-target-net", "resume leaves out the target network", "man.py",
           '        self.q_target.load_state_dict(state["target"])\n', "", RESUME),
    mutant("checkpoint-no-env", "resume starts a fresh env", "man.py",
           '        self.env = pickle.loads(state["env"].numpy().tobytes())  # a checkpoint is trusted input\n',
           "", RESUME),
    # -- the action index -------------------------------------------------------------------
    mutant("flat-index-reversed", "the mixed-radix index has its digits reversed", "man.py",
           "    for k, K in enumerate(nvec):\n        index = index * K + a[..., k]",
           "    for k, K in reversed(list(enumerate(nvec))):\n        index = index * K + a[..., k]", TARGETS),
    mutant("split-index-reversed", "split_index returns the digits reversed", "man.py",
           "    return np.stack(digits[::-1], axis=-1)", "    return np.stack(digits, axis=-1)", TARGETS),
    # -- the rewards ------------------------------------------------------------------------
    mutant("maze-distance-sign", "the maze rewards moving away", "envs.py",
           'shaping = float(before - self.distance()) if self.reward == "distance" else 0.0',
           'shaping = float(self.distance() - before) if self.reward == "distance" else 0.0', ENVS),
    mutant("maze-off-grid-reward", "leaving the grid costs 1, not 10", "envs.py",
           "reward, terminated = -10.0, True", "reward, terminated = -1.0, True", ENVS),
    mutant("maze-off-grid-continues", "leaving the grid does not end the episode", "envs.py",
           "reward, terminated = -10.0, True", "reward, terminated = -10.0, False", ENVS),
    mutant("maze-sparse-is-shaped", "the sparse maze still pays the distance shaping", "envs.py",
           'if self.reward == "distance" else 0.0', "", ENVS),
    mutant("maze-relative-sign", "the relative observation is position - target", "envs.py",
           "(self.target - self.position) / (self.size - 1)", "(self.position - self.target) / (self.size - 1)", ENVS),
    mutant("maze-relative-scale", "the relative observation is scaled like a coordinate", "envs.py",
           "(self.target - self.position) / (self.size - 1)", "(self.target - self.position) * (2.0 / (self.size - 1))", ENVS),
    mutant("maze-relative-ignored", "obs='relative' gives the paper's observation", "envs.py",
           '        if self.obs == "relative":\n            cells', '        if False:\n            cells', ENVS),
    mutant("maze-goal-reward", "reaching the target pays 10, not 100", "envs.py",
           "reward = 100.0 if success else shaping", "reward = 10.0 if success else shaping", ENVS),
    mutant("frames-too-small-accepted", "frames the Nature CNN cannot take reach it", "man.py",
           "if frames and min(obs.shape[1:]) < MIN_FRAME:", "if False:", TRAINING),
    mutant("config-accepts-non-finite", "Config.validate lets inf and nan through", "man.py",
           "if isinstance(value, float) and not math.isfinite(value):", "if False:", "tests/test_cli.py"),
    mutant("buffer-bytes-elements", "a buffer's memory counts elements, not bytes", "man.py",
           "return sum(array.nbytes for array in vars(buffer).values()", "return sum(array.size for array in vars(buffer).values()",
           REPLAY),
    mutant("maze-max-moving-off-by-one", "max_moving=M refuses a joint action that moves M axes", "envs.py",
           "np.count_nonzero(action != 1) > self.max_moving", "np.count_nonzero(action != 1) >= self.max_moving", ENVS),
    mutant("maze-max-moving-ignored", "max_moving never refuses anything", "envs.py",
           "too_many = self.max_moving is not None and", "too_many = False and", ENVS),
    mutant("maze-max-moving-counts-sub-actions", "max_moving counts sub-actions other than 0, not moving axes", "envs.py",
           "np.count_nonzero(action != 1)", "np.count_nonzero(action)", ENVS),
    mutant("stack-bumpier-sign", "a bumpier outline earns +0.3", "envs.py",
           "        b = -0.3", "        b = 0.3", STACK),
    mutant("stack-holes-weight", "a hole costs 1, not 0.7", "envs.py",
           "o = 0.7 * float(np.sum(under < rest - SAME))", "o = 1.0 * float(np.sum(under < rest - SAME))", STACK),
    mutant("stack-landing-on-floor", "landing on the floor counts as landing on a block", "envs.py",
           "l = float(rest > SAME)", "l = float(rest >= 0)", STACK),
    mutant("stack-height-ignored", "the height term never applies", "envs.py",
           "h = float(after.max() > before.max() + SAME)", "h = 0.0", STACK),
    mutant("stack-flatter-unchanged", "an unchanged bumpiness earns +1", "envs.py",
           "if flat_after < flat_before - SAME:", "if flat_after <= flat_before + SAME:", STACK),
    mutant("banner-shown", "pybullet's and the ALE's start-up banners reach the user", "envs.py",
           "        os.dup2(devnull, 1)\n        os.dup2(devnull, 2)\n", "", ENVS),
    mutant("clipped-reward-unsaid", "the training env clips its rewards without saying so", "envs.py",
           '"clipped_reward": True', '"clipped_reward": False', ATARI),
    mutant("reference-enrich-drops-a-code", "enrich() leaves the last earlier sub-action out of u^k", "man.py",
           "codes = [F.one_hot(a[:, i], K).to(s.dtype) for i, K in enumerate(nvec[:k])]",
           "codes = [F.one_hot(a[:, i], K).to(s.dtype) for i, K in enumerate(nvec[:k])][:-1]", DEEP),
    mutant("reference-target-evaluates-by-online", "the reference target evaluates with the online nets", "man.py",
           "v_next = torch.stack([q_target(j, s_next, A_next)", "v_next = torch.stack([q_online(j, s_next, A_next)", DEEP),
    mutant("masks-ignored", "masked() lets the invalid actions through", "man.py",
           "return q if valid_k is None else q.masked_fill(~valid_k, -math.inf)", "return q", DEEP),
    mutant("padding-not-masked", "the stacked heads leave the padding past K^k unmasked, where heads differ in K",
           "man.py", "        self.padded = min(self.nvec) < max(self.nvec)", "        self.padded = False", DEEP),
    mutant("flat-q-gamma-ignored", "flat tabular Q-learning's target ignores its γ", "man.py",
           "y = float(reward) + self.gamma * (1 - float(terminated)) * self.q(next_state).max()",
           "y = float(reward) + 1.0 * (1 - float(terminated)) * self.q(next_state).max()", LEARNING),
    mutant("codes-dropped-for-random-sub-actions", "a sub-action drawn at random never enters the later levels' u^k",
           "man.py", "dtype=torch.long, device=s.device)\n            a.append(a_k)\n",
           "dtype=torch.long, device=s.device)\n                a.append(a_k)\n                continue\n"
           "            a.append(a_k)\n", REFERENCE),
    mutant("reference-uses-the-engineering", "the reference block calls masked(), which only the engineering part has",
           "man.py", "    return double_q(masked_values(q_online(k, s, prefix), valid_k), q_target(k, s, prefix))",
           "    return double_q(masked(q_online(k, s, prefix), valid_k), q_target(k, s, prefix))", REFERENCE),
    mutant("reference-code-reading-uses-greedy-prefix", "the reference's code reading bootstraps along the greedy chain",
           "man.py", "        return man_target(r, terminated, gamma, v_next)  # u^j_{t+1} = (s_{t+1}, a^{1:j-1}_t)",
           "        return reference_man_target(q_online, q_target, r, s_next, terminated, gamma, valid_next)", REFERENCE),
    mutant("reference-chain-v1-with-prefix", "the reference's chain reading reads V^1(s') at level 2", "man.py",
           "    return chain_target(r, terminated, gamma, v_now, v_next[:, 0])", "    return chain_target(r, terminated, gamma, v_now, v_next[:, 1])",
           REFERENCE),
    mutant("reference-loss-mean-over-heads", "the reference loss averages over the heads", "man.py",
           "    return td_loss(q_taken, y, reduction=\"none\").mean(dim=0).sum()  # the mean over B, the sum over k",
           "    return td_loss(q_taken, y)  # the mean over B, the sum over k", REFERENCE),
    mutant("reference-explores-without-codes", "the reference's ε-greedy chain reads Q^k at a zero prefix", "man.py",
           "else q(k, s[None], a).argmax(dim=-1)[0]", "else q(k, s[None], torch.zeros_like(a)).argmax(dim=-1)[0]", REFERENCE),
    mutant("reference-loop-no-target-update", "reference_train never updates the target networks", "man.py",
           "            soft_update(q_target, q_online, tau)\n    return q_online", "            pass\n    return q_online", REFERENCE),
    mutant("checkpoint-format-not-checked", "a checkpoint of another format resumes", "harness/runfolder.py",
           "        if not isinstance(state, dict) or state.get(\"format\") != man.CHECKPOINT_FORMAT:",
           "        if not isinstance(state, dict):", RESUME),
    # -- Box actions discretised, locomotion ----------------------------------------------
    mutant("bins-off-by-one", "the K values are spaced by 1/K, not 1/(K - 1)", "envs.py",
           "steps = np.arange(self.bins) / (self.bins - 1)", "steps = np.arange(self.bins) / self.bins", LOCOMOTION),
    mutant("bins-ends-left-out", "the values are the K midpoints of K equal parts: neither end is one", "envs.py",
           "steps = np.arange(self.bins) / (self.bins - 1)", "steps = (np.arange(self.bins) + 0.5) / self.bins", LOCOMOTION,
           more=(("        values[:, -1] = high  # exactly high", "        # exactly high"),)),
    mutant("bins-dimension-order", "sub-action k sets the dimensions in reverse order", "envs.py",
           "return self.values[np.arange(len(index)), index].reshape(self.box.shape)",
           "return self.values[np.arange(len(index))[::-1], index].reshape(self.box.shape)", LOCOMOTION),
    mutant("replay-actions-dropped", "an unpickled Replayed env is reset, its actions since not played again", "envs.py",
           "            for action in state[\"actions\"]:\n                self.step(action)",
           "            pass", LOCOMOTION),
    mutant("replay-rng-dropped", "an unpickled Replayed env resets from a fresh RNG, not the saved one", "envs.py",
           "            self.env.unwrapped.np_random.bit_generator.state = rng", "            pass", LOCOMOTION),
    mutant("bullet-no-warm-reset", "a new locomotion env's first episode is its first reset ever", "envs.py",
           "        with no_banner():\n            self.reset()", "        pass", LOCOMOTION),
    mutant("bullet-contact-threshold-kept", "a locomotion env keeps the contact threshold a stacking env set", "envs.py",
           "        self.env.unwrapped._p.setPhysicsEngineParameter(contactBreakingThreshold=self.CONTACT_BREAKING)",
           "        pass", LOCOMOTION),
    mutant("eval-steps-ignored", "an evaluation stops after its episodes, whatever eval_steps asks", "man.py",
           "    while i < episodes or steps < min_steps:", "    while i < episodes:", TRAINING),
    mutant("success-said-where-unknown", "an env with no is_success reports a success of 0", "man.py",
           '    return None if "is_success" not in info else bool(info["is_success"])',
           '    return bool(info.get("is_success", False))', LOCOMOTION),
    mutant("module-not-from-cwd", "man train module:Env-v0 does not import module from the current folder",
           "harness/environments.py",
           "        sys.path.insert(0, os.getcwd())  # 'module:Env-v0'", "        pass  # 'module:Env-v0'",
           "tests/test_cli.py::test_module_colon_id_imports_the_module_from_the_current_folder"),
    mutant("portable-kernels-not-restarted", "--portable-kernels does not start the command again on them", "cli.py",
           "        os.execve(sys.executable, sys.orig_argv, {**os.environ, **PORTABLE_KERNELS})", "        pass",
           "tests/test_cli.py::test_portable_kernels_restart_the_command_on_them_and_a_resume_keeps_them"),
    # -- the CLI's own promises -----------------------------------------------------------
    mutant("denormals-kept", "man train computes with denormal floats (slow on x86 late in a run)",
           "harness/train.py", "    torch.set_flush_denormal(True)\n", "", "tests/test_cli.py"),
    mutant("resume-keeps-replayed-rows", "a resumed run appends to metrics.csv: the rows after its checkpoint stay, "
           "and come again", "harness/display.py",
           '        self.metrics_file = open(self.folder.metrics, "w", newline="")',
           '        self.metrics_file = open(self.folder.metrics, "a" if rows[0] else "w", newline="")', RESUME,
           more=(('        self.metrics.writerows([["step", "episode", "return", "length", "success", *names], *self.metric_rows])',
                  '        if not rows[0]:\n            self.metrics.writerow(["step", "episode", "return", "length", "success", *names])'),)),
    mutant("tensorboard-replayed-steps-kept", "a resumed run's TensorBoard keeps the events of the steps after its "
           "checkpoint, which it logs again", "harness/display.py",
           "purge_step=step + 1 if step else None)", "purge_step=None)", TENSORBOARD),
    mutant("tensorboard-checkpoint-step-purged", "a resumed run's TensorBoard drops the events of its checkpoint's own "
           "step (an evaluation there is lost)", "harness/display.py",
           "purge_step=step + 1 if step else None)", "purge_step=step or None)", TENSORBOARD),
    mutant("checkpoint-not-atomic", "checkpoint.pt is written in place: a crash half way leaves half a checkpoint",
           "harness/runfolder.py", "    torch.save(obj, tmp)\n    os.replace(tmp, path)", "    torch.save(obj, path)",
           "tests/test_resume.py::test_a_crash_while_writing_keeps_the_previous_checkpoint"),
    mutant("folder-not-held", "a second 'man train' on a run in progress is not refused, and writes its checkpoint "
           "beside the first's", "harness/runfolder.py",
           "                    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)", "                    pass",
           "tests/test_resume.py::test_a_run_in_progress_refuses_a_second_man_train_on_its_folder"),
    mutant("folder-held-after-its-run", "the hold on a run folder outlives its run: in one process, a second run of "
           "the folder is refused", "harness/runfolder.py", "        finally:\n            os.close(fd)",
           "        finally:\n            pass",
           "tests/test_resume.py::test_resume_lengthens_a_finished_run_and_refuses_other_options"),
    mutant("compare-killed-leaves-runs-going", "SIGTERM to 'man compare' is not passed on: its runs go on to their "
           "end after it", "harness/jobs.py", "                process.send_signal(signal.SIGTERM)\n",
           "                pass\n", "tests/test_resume.py::test_a_comparison_killed_stops_its_runs_at_a_checkpoint"),
    mutant("compare-dies-on-sigterm", "SIGTERM kills 'man compare' outright and leaves its runs going",
           "harness/jobs.py", "        with progress, sigterm_as_ctrl_c() as terminated:", "        with progress:",
           "tests/test_resume.py::test_a_comparison_killed_stops_its_runs_at_a_checkpoint"),
    mutant("resume-threads-ignored", "--threads beside --resume is taken and then ignored: the run goes on at "
           "its old thread count", "harness/train.py",
           '    threads = params["threads"] if "threads" in given else record["threads"]',
           '    threads = record["threads"]', f"{RESUME}::test_resume_lengthens_a_finished_run_and_refuses_other_options"),
    mutant("table-record-over-runs", "bench/locomotion_table.py draws a group from its kept record though a folder "
           "holds its runs", "bench/locomotion_table.py", "        if key not in ours:\n", "        if True:\n",
           f"{LOCOMOTION}::test_compare_and_plot_take_discretised_runs"),
    mutant("table-record-dropped", "bench/locomotion_table.py leaves out the groups that only its kept record holds",
           "bench/locomotion_table.py", "            ours[key] = group\n", "            pass\n",
           f"{LOCOMOTION}::test_compare_and_plot_take_discretised_runs"),
    mutant("compare-reuses-changed-run", "man compare reuses a finished run whose settings differ from its own",
           "harness/jobs.py", "    changed = changed_setting(record, job)\n    if changed is not None:",
           "    changed = changed_setting(record, job)\n    if False:",
           "tests/test_cli.py::test_compare_reuses_finished_runs_and_plot_redraws"),
    mutant("progress-line-never-printed", "where stdout is not a terminal, no progress line comes until the end",
           "harness/display.py", "        if self.log_every is None or now - self.last_line[0] < self.log_every:",
           "        if True:", "tests/test_resume.py::test_plain_progress_lines_where_stdout_is_not_a_terminal"),
    mutant("pip-hint-wrong-extra", "a missing pybullet names the atari extra", "harness/environments.py",
           'EXTRAS = {"pybullet": "stack",', 'EXTRAS = {"pybullet": "atari",',
           "tests/test_cli.py::test_a_missing_extra_names_the_pip_command"),
    mutant("best-not-in-checkpoint", "a checkpoint does not carry best.pt's weights: a resumed run keeps a best.pt "
           "of rows it dropped", "harness/runfolder.py", '"best": monitor.best_weights,', '"best": None,', RESUME),
    # -- the GPU path and its check --------------------------------------------------------
    mutant("missing-gpu-blamed-on-the-run", "man eval --device cuda without a GPU says the run does not fit",
           "harness/runfolder.py",
           "        man.check_device(device)  # a device this machine lacks is not the run's fault",
           "        pass", "tests/test_cli.py::test_device_cuda_without_a_gpu_is_one_line_and_exit_2"),
    mutant("gpu-check-relative-to-zero", "gpu_check compares small values relative to themselves", "bench/gpu_check.py",
           "return ((a - b).abs().max() / a.abs().max().clamp(min=1.0)).item()",
           "return ((a - b).abs().max() / a.abs().max()).item()", "tests/test_bench.py"),
    mutant("gpu-check-counts-numbers", "gpu_check counts Python numbers wrapped on the host as ops on the CPU",
           "bench/gpu_check.py", 'elif any(t.device.type == "cpu" and t.dim() > 0 for t in outputs):',
           'elif any(t.device.type == "cpu" for t in outputs):', "tests/test_bench.py"),
    mutant("ray-no-retries", "a Ray task whose worker or node dies is not retried", "harness/cluster.py",
           "RAY_RETRIES = 3  # attempts", "RAY_RETRIES = 0  # attempts", "tests/test_ray.py"),
    mutant("ray-retry-starts-afresh", "a retried Ray task starts its run from step 0, not from the checkpoint",
           "harness/cluster.py", "    job = as_resumed(job)\n    folder = RunFolder(job.run_dir)",
           "    folder = RunFolder(job.run_dir)", "tests/test_ray.py"),
    mutant("gpu-check-copy-direction", "gpu_check reads copy_(dst, src) as a copy from dst", "bench/gpu_check.py",
           "source = args[1] if func is torch.ops.aten.copy_.default else args[0]", "source = args[0]", "tests/test_bench.py"),
]


def checkout_files() -> list[str]:
    """Every file of the working tree that git tracks or would track (not the ignored ones)."""
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [name for name in out.split("\0") if name and (ROOT / name).is_file()]


def copy_checkout(files, to: Path, source: Path = ROOT):
    for name in files:
        (to / name).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(source / name, to / name)


def apply(m: Mutant, root: Path) -> str | None:
    """Apply the edits in ``root``; returns why not, or None."""
    path = root / m.file
    source = path.read_text()
    for old, new in m.edits:
        count = source.count(old)
        if count != 1:
            return f"its text is found {count} times in {m.file}, not once: {old.splitlines()[0].strip()!r}"
        source = source.replace(old, new)
    path.write_text(source)
    return None


FAILED = re.compile(r"^(?:FAILED|ERROR) (\S+)", re.MULTILINE)


def pytest_run(root: Path, args, timeout) -> tuple[str, str]:
    """``python -m pytest -x`` in ``root`` with the project's settings.

    Returns ("passed", ""), ("failed", the first failed test) or ("defect", why the run says
    nothing about the mutant: a hint that names no test, a usage error)."""
    env = {**os.environ, "PYTHONPATH": str(root), "PYTHONDONTWRITEBYTECODE": "1"}
    try:
        # -n 0: one process per mutant (the mutants themselves run --jobs at a time)
        done = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-n", "0", "-p", "no:cacheprovider", *args],
                              cwd=root, env=env, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:  # a mutant that hangs a test is caught, but say so
        return "failed", f"(a test ran past {timeout} s)"
    if done.returncode == 0:
        return "passed", ""
    failed = FAILED.findall(done.stdout)
    if done.returncode in (1, 2) and failed:  # 1: a test failed; 2: a collection error under -x
        return "failed", failed[0]
    tail = (done.stdout.strip().splitlines() or done.stderr.strip().splitlines() or [""])[-1]
    return "defect", f"pytest exit {done.returncode}: {tail}"


@dataclass
class Outcome:
    mutant: Mutant
    status: str  # caught; MISSED; STALE: its text is not found; DEFECT: its pytest run was not a test run
    by: str
    seconds: float


def check(m: Mutant, files, snapshot: Path, timeout) -> Outcome:
    start = time.time()
    with tempfile.TemporaryDirectory(prefix=f"mutant-{m.name}-") as tmp:
        root = Path(tmp)
        copy_checkout(files, root, snapshot)
        stale = apply(m, root)
        if stale:
            return Outcome(m, "STALE", stale, time.time() - start)
        for args in ([*m.hint], []) if m.hint else ([],):
            # without test_mutate.py, which fails in every mutant's copy: the mutant's own text is gone
            result, by = pytest_run(root, [*args, "--ignore=tests/test_mutate.py"], timeout)
            if result != "passed":
                return Outcome(m, "caught" if result == "failed" else "DEFECT", by, time.time() - start)
        return Outcome(m, "MISSED", "the whole default test run passes", time.time() - start)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--only", nargs="+", metavar="NAME", help="run these mutants only")
    parser.add_argument("--jobs", type=int, default=1, help="mutants checked at once (default 1)")
    parser.add_argument("--timeout", type=int, default=900, help="seconds per pytest run (default 900)")
    parser.add_argument("--list", action="store_true", help="list the mutants and exit")
    parser.add_argument("--stale", action="store_true", help="only check that every mutant's text is found, then exit")
    parser.add_argument("--no-baseline", action="store_true",
                        help="skip the first run of the unmutated checkout (only where it has just passed)")
    args = parser.parse_args(argv)
    names = [m.name for m in MUTANTS]
    duplicates = {name for name in names if names.count(name) > 1}
    if duplicates:
        parser.error(f"mutant names used twice: {', '.join(sorted(duplicates))}")
    chosen = MUTANTS
    if args.only:
        unknown = set(args.only) - set(names)
        if unknown:
            parser.error(f"unknown mutants: {', '.join(sorted(unknown))}")
        chosen = [m for m in MUTANTS if m.name in args.only]
    if args.list:
        for m in chosen:
            print(f"{m.name:32} {m.file:8} {m.what}")
        return 0
    files = checkout_files()
    if args.stale:
        stale = {}
        with tempfile.TemporaryDirectory() as tmp:
            for m in chosen:
                copy_checkout(sorted({m.file for m in chosen}), Path(tmp))  # the unmutated sources
                why = apply(m, Path(tmp))
                if why:
                    stale[m.name] = why
        for name, why in stale.items():
            print(f"STALE   {name:32} {why}")
        print(f"{len(chosen) - len(stale)} of {len(chosen)} mutants apply")
        return 1 if stale else 0
    start = time.time()
    outcomes = []
    with tempfile.TemporaryDirectory(prefix="mutants-checkout-") as tmp:
        snapshot = Path(tmp)  # the checkout as it is now: later edits do not leak into the mutants
        copy_checkout(files, snapshot)
        if not args.no_baseline:  # a failing suite would "catch" every mutant
            result, by = pytest_run(snapshot, [], args.timeout)
            print(f"baseline: the unmutated checkout {'passes' if result == 'passed' else 'FAILS: ' + by}"
                  f" ({time.time() - start:.0f} s)", flush=True)
            if result != "passed":
                return 1
        with ThreadPoolExecutor(max(1, args.jobs)) as pool:
            for outcome in pool.map(lambda m: check(m, files, snapshot, args.timeout), chosen):
                outcomes.append(outcome)
                print(f"{outcome.status:7} {outcome.mutant.name:32} {outcome.seconds:6.1f} s  {outcome.by}", flush=True)
    caught = sum(o.status == "caught" for o in outcomes)
    bad = [o for o in outcomes if o.status != "caught"]
    print(f"\n{caught} of {len(outcomes)} mutants caught in {time.time() - start:.0f} s"
          + (f"; not caught: {', '.join(o.mutant.name for o in bad)}" if bad else ""))
    return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())

"""The mutation check: plant one plausible bug at a time and see the default test run catch it.

    python tests/mutate.py                 # every mutant, one after another
    python tests/mutate.py --jobs 2        # two at a time (one per core)
    python tests/mutate.py --only soft-update-never hard-copy-never
    python tests/mutate.py --list          # names and what each one breaks

Each mutant is a small source edit of one file (``man.py``, ``envs.py``, ``cli.py``, a module
of ``harness/`` or a benchmark: an exact text and its replacement), applied to a throw-away copy of
the checkout (every file git tracks or would track). The copy then runs ``python -m pytest -x``
with the project's own settings, so the ``slow`` tests stay out, exactly as the README's test
command. A mutant names the tests most
likely to catch it; those run first, and only if they all pass does the whole default run
follow. The hint only orders the work: a mutant counts as caught when any test of the
default run fails, and as missed only when the whole default run passes; but a mutant marked
``within`` must be caught by its hinted tests alone (a bug in the reference block that the
training tests, not only the equivalence tests, must see: ``man train`` runs the block).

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
    within: bool = False  # the hinted tests alone must catch it: the rest of the run does not count


def mutant(name, what, file, old, new, *hint, more=(), within=False):
    return Mutant(name, what, file, ((old, new), *more), tuple(hint), within)


DEEP, TARGETS, TABULAR = "tests/test_deep.py", "tests/test_targets.py", "tests/test_tabular.py"
SPACES, REGISTRY = "tests/test_spaces.py", "tests/test_registry.py"
LEARNING, RESUME, REPLAY = "tests/test_learning.py", "tests/test_resume.py", "tests/test_replay.py"
ENVS, STACK, ATARI = "tests/test_envs.py", "tests/test_stack.py", "tests/test_atari.py"
TRAINING, LOCOMOTION, REFERENCE = "tests/test_training.py", "tests/test_locomotion.py", "tests/test_reference.py"
FAILED_RUN = "tests/test_cli.py::test_a_resumed_comparison_whose_run_fails_names_it_and_draws_the_others"
JOINTS = "tests/test_bench.py::test_the_joints_table_gives_man_less_branch_and_no_spread_of_one_seed"
CONTROLS = "tests/test_bench.py::test_man_s_controls_are_groups_of_their_own"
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
    mutant("tau-not-passed", "Config.tau never reaches the agent's target update", "man.py",
           "update_target(self.q_target, self.q_online, self.updates, self.config.tau,",
           "update_target(self.q_target, self.q_online, self.updates, 0.005,", TRAINING),
    mutant("hard-copy-off-by-one", "the copy every C updates comes one update late", "man.py",
           "    elif updates % every == 0:", "    elif updates % every == 1:", DEEP),
    mutant("target-copy-before-count", "the hard copy is judged before the update is counted", "man.py",
           "        self.updates += 1\n        update_target(self.q_target, self.q_online, self.updates,",
           "        update_target(self.q_target, self.q_online, self.updates + 0,", DEEP,
           more=(("        return loss.item()\n\n    # -- private", "        self.updates += 1\n        return "
                                                                     "loss.item()\n\n    # -- private"),)),
    # -- no bootstrapping -----------------------------------------------------------------
    mutant("dqn-gamma-ignored", "DQN's target ignores γ (γ = 1)", "man.py",
           "return r + gamma * (1 - terminated) * getattr(v_next, ",
           "return r + (1 - terminated) * getattr(v_next, ", TARGETS),
    mutant("dqn-no-bootstrap", "DQN's target never bootstraps", "man.py",
           "return r + gamma * (1 - terminated) * getattr(v_next, ",
           "return r + 0 * getattr(v_next, ", TARGETS),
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
           "y = r + gamma * (1 - terminated) * v_next.mean(-1)",
           "y = r + (1 - terminated) * v_next.mean(-1)", TARGETS, DEEP),
    mutant("branch-no-bootstrap", "the branch target never bootstraps", "man.py",
           "y = r + gamma * (1 - terminated) * v_next.mean(-1)",
           "y = r + 0 * v_next.mean(-1)", TARGETS, DEEP),
    mutant("gamma-not-passed", "Config.gamma never reaches the agent (γ = 0)", "man.py",
           "self.loss = functools.partial(reference_loss, self.q_online, self.q_target, gamma=config.gamma,",
           "self.loss = functools.partial(reference_loss, self.q_online, self.q_target, gamma=0.0,", LEARNING),
    mutant("tabular-gamma-ignored", "the tabular agent's targets ignore its γ", "man.py",
           "return man_target(r, d, self.gamma, self.values(next_state, prefix))",
           "return man_target(r, d, 1.0, self.values(next_state, prefix))", TABULAR),
    # -- terminal and truncated -----------------------------------------------------------
    mutant("truncation-is-terminal", "a time-limit truncation is stored as terminal", "man.py",
           "self.buffer.add(self.obs, a, reward, obs_next, terminated, self.mask, mask_next)",
           "self.buffer.add(self.obs, a, reward, obs_next, terminated or truncated, self.mask, mask_next)",
           TRAINING, DEEP),
    mutant("truncation-stores-reset-obs", "the stored s' of a truncated step is the next episode's start",
           "man.py",
           "            if done:\n                self.episode += 1",
           "            if done and not terminated:\n                obs_next, _ = self.env.reset()\n"
           "                self.buffer.s_next[(self.buffer.pos - 1) % self.buffer.capacity] = obs_next\n"
           "            if done:\n                self.episode += 1", TRAINING),
    mutant("terminal-bootstrapped", "a terminal s' is stored as not terminal", "man.py",
           "self.buffer.add(self.obs, a, reward, obs_next, terminated, self.mask, mask_next)",
           "self.buffer.add(self.obs, a, reward, obs_next, False, self.mask, mask_next)", TRAINING, LEARNING),
    mutant("terminal-ignored-in-update", "the update drops the done flags", "man.py",
           "loss = self.loss(self.state(s, mask), a, r, self.state(s_next, mask_next), terminated)",
           "loss = self.loss(self.state(s, mask), a, r, self.state(s_next, mask_next), torch.zeros_like(terminated))",
           DEEP, LEARNING),
    # -- the enriched state ---------------------------------------------------------------
    mutant("codes-dropped-acting", "acting (one observation) never writes a^k into u^{k+1}", "man.py",
           "            if self.enriched:\n                f.u.scatter_(", "            if self.enriched and "
                                                                           "f.phi.shape[1] > 1:\n                "
                                                                           "f.u.scatter_(", DEEP),
    mutant("chain-cache-kept-across-chains", "the stacked level reuses the enriched state of another chain", "man.py",
           " or any(seen is not a_i for seen, a_i in zip(f.coded, a)):", ":",
           "tests/test_deep.py::test_one_encoding_serves_any_prefix_in_any_order"),
    mutant("per-head-phi-only-at-chain-start", "a chain's later levels read the first head's φ (CNN torsos per head)",
           "man.py", "        elif f.phi.stride(0):", "        elif False:",
           "tests/test_deep.py::test_one_encoding_serves_any_prefix_in_any_order"),
    mutant("adam-step-count-frozen", "Adam's step count stays at 1 after the first update (its bias correction)",
           "man.py", "        torch._foreach_add_(steps, 1)\n", "",
           "tests/test_reference.py::test_the_agent_on_its_stacked_networks_computes_what_the_reference_networks_do"),
    mutant("adam-grad-of-last-update", "Adam steps on the gradient it took first, not this update's", "man.py",
           "        torch._fused_adam_(params, [p.grad for p in params],",
           "        self.adam_grads = getattr(self, 'adam_grads', None) or [p.grad for p in params]\n"
           "        torch._fused_adam_(params, self.adam_grads,",
           "tests/test_reference.py::test_the_agent_on_its_stacked_networks_computes_what_the_reference_networks_do"),
    mutant("adam-state-kept-after-load", "an agent that loads a training state keeps stepping its own Adam state",
           "man.py", "        self.adam_state = None  # the loaded tensors are others\n", "",
           "tests/test_deep.py::test_an_agent_that_loads_a_training_state_goes_on_as_one_made_from_it"),
    mutant("codes-raw-acting", "the chains (acting and the greedy chain) feed a^k as a raw integer, not one-hot",
           "man.py",
           "f.u.scatter_(1, (self.offsets[i] + a[i])[:, None], 1.0)",
           "f.u[:, self.offsets[i]] = a[i].to(f.u.dtype)", DEEP),
    mutant("codes-dropped-greedy", "the greedy chain of a batch never writes A^k into u^{k+1}", "man.py",
           "            if self.enriched:\n                f.u.scatter_(", "            if self.enriched and "
                                                                           "f.phi.shape[1] == 1:\n                "
                                                                           "f.u.scatter_(", DEEP),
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
           "    if target == \"paper\":\n        return reference_man_target(q_online, q_target, r, s_next, "
           "terminated, gamma)",
           "    if target == \"paper\":\n        return man_target(r, terminated, gamma, double_q(q_online(s_next, a), "
           "q_target(s_next, a)).T)",
           DEEP),
    mutant("code-uses-greedy-prefix", "the code reading uses the greedy chain", "man.py",
           "    if target == \"code\":\n        return man_target(r, terminated, gamma, v_next)",
           "    if target == \"code\":\n        return reference_man_target(q_online, q_target, r, s_next, terminated, "
           "gamma)",
           DEEP),
    mutant("man-branch-target-as-paper", "MAN with --target branch (the control) trains on the paper reading",
           "man.py", "self.target = config.target if self.kind == \"man\" else self.kind",
           "self.target = {\"branch\": \"paper\"}.get(config.target, config.target) if self.kind == \"man\" "
           "else self.kind", DEEP),
    mutant("tabular-paper-uses-own-prefix", "the tabular paper reading uses the transition's own prefix", "man.py",
           "prefix = self.act(next_state, explore=False)",
           "prefix = action", TABULAR),
    mutant("next-level-off-by-one", "j = 2 + (k mod n) instead of 1 + (k mod n)", "man.py",
           "return [(k + 1) % n for k in range(n)]", "return [(k + 2) % n for k in range(n)]", TARGETS),
    mutant("next-level-self", "j = k: each level bootstraps from itself", "man.py",
           "return [(k + 1) % n for k in range(n)]", "return [k for k in range(n)]", TARGETS),
    mutant("chain-v1-with-prefix", "the chain reading's V^1(s') is read at level 2", "man.py",
           "double_q(q_online(s, a), q_target(s, a)).T, v_next[:, 0])",
           "double_q(q_online(s, a), q_target(s, a)).T, v_next[:, 1])", DEEP),
    mutant("tabular-branch-sees-prefix", "the tabular branch's rows are the enriched state", "man.py",
           "        return state  # not u^k", "        return state, tuple(prefix)  # not u^k", TABULAR),
    mutant("tabular-branch-one-level", "the tabular branch bootstraps from its first table only", "man.py",
           "v_next = self.values(next_state, action)",
           "v_next = self.values(next_state, ())", TABULAR),
    mutant("tabular-targets-after-update", "the tabular update changes Q^1 before computing y^2", "man.py",
           "        y = self.targets(state, action, reward, next_state, terminated)\n        for k in range(self.n):\n",
           "        for k in range(self.n):\n            y = self.targets(state, action, reward, next_state, "
           "terminated)\n",
           TABULAR),
    # -- Double DQN -------------------------------------------------------------------------
    mutant("double-q-selects-by-target", "Double DQN's argmax is taken over the target values", "man.py",
           "    a_star = q_online.argmax(dim=-1, keepdim=True)", "    a_star = q_target.argmax(dim=-1, keepdim=True)",
           TARGETS),
    mutant("ddqn-selects-by-target", "the ddqn agent selects a' with the target net", "man.py",
           "ddqn_target(r, terminated, gamma, q_online(s_next, a)[0], q_target(s_next, a)[0])",
           "ddqn_target(r, terminated, gamma, q_target(s_next, a)[0], q_target(s_next, a)[0])", DEEP),
    mutant("ddqn-evaluates-by-online", "the ddqn agent evaluates a' with the online net", "man.py",
           "ddqn_target(r, terminated, gamma, q_online(s_next, a)[0], q_target(s_next, a)[0])",
           "ddqn_target(r, terminated, gamma, q_online(s_next, a)[0], q_online(s_next, a)[0])", DEEP),
    mutant("dqn-evaluates-by-online", "the dqn agent's max is over the online net", "man.py",
           "dqn_target(r, terminated, gamma, q_target(s_next, a)[0])", "dqn_target(r, terminated, gamma, "
                                                                       "q_online(s_next, a)[0])",
           DEEP),
    mutant("greedy-chain-by-target", "the paper reading's greedy chain at s' is the target net's", "man.py",
           "    A = greedy_chain(q_online, s_next)\n    return man_target(",
           "    A = greedy_chain(q_target, s_next)\n    return man_target(", DEEP),
    mutant("paper-evaluates-by-online", "the paper reading evaluates the greedy chain with the online net", "man.py",
           "return man_target(r, terminated, gamma, taken(q_target(s_next, A), A))",
           "return man_target(r, terminated, gamma, taken(q_online(s_next, A), A))", DEEP),
    mutant("code-evaluates-by-online", "the code and chain readings evaluate with the online net", "man.py",
           "v_next = double_q(q_online(s_next, a), q_target(s_next, a)).T",
           "v_next = double_q(q_online(s_next, a), q_online(s_next, a)).T", DEEP),
    # -- action masks -----------------------------------------------------------------------
    mutant("mask-next-ignored", "the update ignores the mask at s'", "man.py",
           "loss = self.loss(self.state(s, mask), a, r, self.state(s_next, mask_next), terminated)",
           "loss = self.loss(self.state(s, mask), a, r, self.state(s_next, None), terminated)", DEEP, REPLAY),
    mutant("encode-drops-the-mask", "a Masked state's valid actions never reach the networks", "man.py",
           "s, valid = (s.s, s.valid) if isinstance(s, Masked) else (s, None)",
           "s, valid = (s.s, None) if isinstance(s, Masked) else (s, None)", DEEP),
    mutant("forward-ignores-the-mask", "every level at once (targets, loss) ignores the mask", "man.py",
           "        return masked(h, valid)\n", "        return h\n", DEEP),
    mutant("chain-mask-now-ignored", "the update ignores the mask at s (the chain reading's values at s)", "man.py",
           "loss = self.loss(self.state(s, mask), a, r, self.state(s_next, mask_next), terminated)",
           "loss = self.loss(self.state(s, None), a, r, self.state(s_next, mask_next), terminated)", DEEP),
    mutant("level-ignores-the-mask", "one level at a time (the chains) ignores the mask", "man.py",
           "        return masked(h[:, : self.nvec[k]], None if f.valid is None else f.valid[k])",
           "        return h[:, : self.nvec[k]]", DEEP),
    mutant("act-mask-ignored", "acting ignores the env's mask", "man.py",
           "s = self.state(np.asarray(obs)[None], None if mask is None else np.asarray(mask)[None])",
           "s = self.state(np.asarray(obs)[None], None)", DEEP),
    mutant("act-explore-mask-ignored", "exploration draws among all actions, the forbidden ones too", "man.py",
           "        return features.valid[k, :, : self.nvec[k]]", "        return features.valid[k, :, : self.nvec[k]] "
                                                                  "| True", DEEP),
    mutant("eval-mask-ignored", "evaluation acts without the env's mask", "man.py",
           "agent.play(obs, mask=env_mask(info, env.action_space))", "agent.play(obs, mask=None)",
           TRAINING, STACK),
    mutant("terminal-mask-not-forced-valid", "a terminal s' with no valid action is stored as it is",
           "man.py",
           "self.mask_next[i] = True if terminated else mask_next", "self.mask_next[i] = mask_next", REPLAY),
    # -- exploration and evaluation -------------------------------------------------------
    mutant("epsilon-never-applied", "acting is always greedy", "man.py",
           "        if rng.random() < epsilon:\n            allowed", "        if rng.random() < 0.0:\n            "
                                                                      "allowed",
           DEEP, TRAINING),
    mutant("joint-exploration-per-sub-action", "explore='joint' still draws once per sub-action", "man.py",
           '            if self.config.explore == "joint":', "            if False:", DEEP),
    mutant("joint-exploration-never", "explore='joint' never explores", "man.py",
           "epsilon = float(self.rng.random() < self.epsilon)", "epsilon = 0.0", DEEP),
    mutant("epsilon-schedule-no-end", "ε decays to 0, not to its end value", "man.py",
           "start + (end - start) * min(step / duration, 1.0)", "start + (0.0 - start) * min(step / duration, 1.0)",
           TRAINING),
    mutant("epsilon-schedule-no-floor", "ε keeps falling past its end value", "man.py",
           "start + (end - start) * min(step / duration, 1.0)", "start + (end - start) * (step / duration)", TRAINING),
    mutant("epsilon-schedule-not-used", "the loop never schedules ε (stays at 1)", "man.py",
           "            agent.epsilon = epsilon_at(self.step, c.learning_starts, c.eps_start, c.eps_end, "
           "c.eps_decay_steps)\n", "", TRAINING, LEARNING),
    mutant("maze-defaults-paper-gamma", "the maze's defaults keep the paper's γ 0.99", "man.py",
           'return cls(**{"gamma": 0.5, "steps": maze_steps(dims), **overrides})',
           'return cls(**{"gamma": 0.99, "steps": maze_steps(dims), **overrides})', LEARNING),
    mutant("burn-in-not-random", "the burn-in follows the ε schedule, not uniformly random actions", "man.py",
           "    return 1.0 if t < learning_starts else linear_schedule(",
           "    return eps_end if t < learning_starts else linear_schedule(", TRAINING),
    mutant("epsilon-decays-from-step-0", "ε decays from step 0, inside the burn-in", "man.py",
           "linear_schedule(t - learning_starts, eps_start, eps_end, eps_decay_steps)",
           "linear_schedule(t, eps_start, eps_end, eps_decay_steps)", TRAINING),
    mutant("table-not-grown", "a summary table wider than the console is narrowed, its cells cut", "harness/figures.py",
           "width, console.width = console.width, max(console.width, needed)", "width = console.width",
           "tests/test_cli.py::test_plot_tables_keep_their_numbers_whole_at_80_columns_and_one_point_curves_show"),
    mutant("help-empty-panel", "--help at 80 columns draws a panel for no options (man's Arguments)",
           "harness/display.py", "        if not params:  # as Typer's own: no panel for none (man's Arguments)\n"
           "            return\n", "",
           "tests/test_cli.py::test_help_at_80_columns_has_no_empty_panel_and_names_only_what_it_defines"),
    mutant("sigterm-while-starting-silent", "SIGTERM while torch is imported ends the command without a line",
           "cli.py", "for n in (signal.SIGINT, signal.SIGTERM)}", "for n in (signal.SIGINT,)}",
           "tests/test_resume.py::test_ctrl_c_or_sigterm_while_starting_is_one_line_and_writes_nothing"),
    mutant("own-files-called-a-run", "--out holding only the user's own files is said to hold a run",
           "harness/runfolder.py", "            if any(path.exists() for path in (*folder.files(), folder.log, "
           "folder.tensorboard, folder.plots)):", "            if True:",
           "tests/test_cli.py::test_an_out_folder_of_ones_own_files_is_not_called_a_run_and_force_keeps_them"),
    mutant("env-suggestion-dropped", "a mistyped short name ('mazee') is told nothing", "harness/environments.py",
           "if isinstance(error, gym.error.NameNotFound) else []", "if False else []",
           "tests/test_cli.py::test_a_mistyped_env_is_told_what_there_is"),
    mutant("bullet-v0-only", "HalfCheetahBulletEnv-v1 imports no PyBullet: gymnasium suggests MuJoCo's HalfCheetah",
           "envs.py", 'if "bulletenv-v" in env_id.lower():', 'if env_id.endswith("BulletEnv-v0"):',
           "tests/test_cli.py::test_a_mistyped_env_is_told_what_there_is"),
    mutant("device-index-unchecked", "--device cuda:5 on a machine of one GPU is let through", "man.py",
           "    if kind == \"cuda\" and seen <= int(index or 0):", "    if kind == \"cuda\" and not seen:",
           "tests/test_cli.py::test_a_cuda_device_is_named_as_it_was_asked_for_beside_those_torch_sees"),
    mutant("damaged-reason-whole", "a damaged file's line carries torch's whole paragraph", "harness/runfolder.py",
           "                reason = re.split(", "                reason = str(error) or re.split(",
           FAILED_RUN),
    mutant("one-seed-spread-shown", "a row of one seed shows '± 0.00', which reads as a spread", "harness/figures.py",
           "        one = len(members) == 1", "        one = False",
           FAILED_RUN),
    mutant("worker-says-cli-py", "man compare's runs say 'cli.py train: error'", "cli.py",
           '    app(prog_name="man")', "    app()",
           FAILED_RUN),
    mutant("one-episodes", "'1 evaluation episodes'", "harness/display.py",
           'counted(evaluation.episodes, "evaluation episode")', 'f"{evaluation.episodes} evaluation episodes"',
           "tests/test_cli.py::test_one_episode_is_one_episode"),
    mutant("joints-spread-of-one-seed", "the joints table gives a spread of 0 where one seed gave no spread at all",
           "bench/locomotion_table.py", 'if both and seeds["man"] > 1 and seeds["branch"] > 1 else ""',
           'if both else ""', JOINTS),
    mutant("joints-spread-summed", "the joints table's spread of MAN − branch adds the two stds",
           "bench/locomotion_table.py", "(at[\"man\"][1] ** 2 + at[\"branch\"][1] ** 2) ** 0.5",
           "(at[\"man\"][1] + at[\"branch\"][1])", JOINTS),
    mutant("joints-all-evals-at-the-end", "the joints table's 'all evals' figure is the return at 300k again",
           "bench/locomotion_table.py", '"_all": {a: mean_std([run["all_evals"] for run in group["runs"]])',
           '"_all": {a: group["curve"][step]', JOINTS),
    mutant("runs-all-evals-last", "bench/locomotion_table.py's runs.csv gives a run's last evaluation as its average "
           "over every evaluation", "bench/locomotion_table.py", '"all_evals": statistics.mean(returns.values())',
           '"all_evals": returns[max(returns)]', f"{LOCOMOTION}::test_compare_and_plot_take_discretised_runs"),
    mutant("resumed-rows-unflushed", "a resumed run's eval.csv stays empty on disk until its next evaluation",
           "harness/display.py", "        self.metrics_file.flush()  # a resumed part's rows on disk at once\n"
           "        self.eval_file.flush()\n", "",
           f"{RESUME}::test_a_resumed_part_s_files_hold_the_checkpoint_s_rows_before_its_first_new_row"),
    mutant("table-control-into-man", "bench/locomotion_table.py averages MAN's shared-torso control into MAN",
           "bench/locomotion_table.py", '*["shared_torso"] * bool(config.get("shared_torso"))', "*[]",
           CONTROLS),
    mutant("table-target-ignored", "bench/locomotion_table.py averages runs of every MAN target together",
           "bench/locomotion_table.py", '*[f"{target}_target"] * (target != "paper")', "*[]", CONTROLS),
    mutant("table-any-group", "bench/locomotion_table.py draws a group it has no label for",
           "bench/locomotion_table.py", "            if agent not in OURS:", "            if False:", CONTROLS),
    mutant("joints-other-envs", "the joints table takes envs beyond dm_control's ladder", "bench/locomotion_table.py",
           "if e.startswith(\"dm_control/\") and group", "if group", JOINTS),
    mutant("networks-not-checked", "networks too large for the machine are allocated anyway", "man.py",
           "            check_networks(networks, config.hidden, memory_bytes(self.device), "
           "None if self.factored else self.nvec[0])\n", "", DEEP),
    mutant("flat-head-built-to-count", "a flat head is built (on meta) to be counted: K^n outputs past int64 crash",
           "man.py", "    if TRAINING_BYTES * head > memory:\n", "    if False:\n", DEEP),
    mutant("flat-head-no-bias", "the flat head's size leaves out the biases", "man.py",
           "    head = flat * (hidden[-1] + 1) if flat else 0", "    head = flat * hidden[-1] if flat else 0", DEEP),
    mutant("networks-one-copy-fewer", "the networks' memory counts four copies, not five", "man.py",
           "TRAINING_BYTES = 5 * 4  #", "TRAINING_BYTES = 4 * 4  #", DEEP),
    mutant("networks-narrower-not-checked", "the --hidden said to fit is the first halving, fitting or not",
           "man.py", "    while max(narrower) > 1 and need(narrower) > memory:\n        narrower = tuple((w + 1) // 2 "
           "for w in narrower)", "    narrower = tuple((w + 1) // 2 for w in narrower)", DEEP),
    mutant("replay-not-checked", "a replay too large for the machine is made anyway", "man.py",
           "        check_replay(stored, self.observe, self.agent.env_nvec, masked, memory_bytes())\n", "", DEEP),
    mutant("replay-checked-at-buffer-size", "the replay is checked at --buffer-size, though a run of fewer steps "
           "stores fewer", "man.py", "        check_replay(stored, self.observe,",
           "        check_replay(config.buffer_size, self.observe,", DEEP),
    mutant("replay-refused-with-a-traceback", "a --buffer-size that the machine cannot reserve ends in a "
           "MemoryError traceback", "man.py", "        except MemoryError:\n", "        except ZeroDivisionError:\n",
           DEEP),
    mutant("replay-fits-miscounted", "the --buffer-size said to fit counts a transition of the whole replay's "
           "bytes", "man.py", "--buffer-size {memory // each:,} fits", "--buffer-size {memory // need:,} fits", DEEP),
    mutant("eval-same-episode", "every evaluation episode resets with the same seed", "man.py",
           "        obs, info = env.reset(seed=seed + i)", "        obs, info = env.reset(seed=seed)", TRAINING),
    mutant("eval-explores", "evaluation explores with the agent's training ε", "man.py",
           "self.act(self.observations(obs), explore=False, mask=mask)",
           "self.act(self.observations(obs), explore=True, mask=mask)", TRAINING),
    mutant("eval-epsilon-ignored", "evaluation's ε is never applied", "man.py",
           "            if epsilon > 0 and rng.random() < epsilon:", "            if False:", DEEP),
    # -- the loss ---------------------------------------------------------------------------
    mutant("loss-mean-over-heads", "the loss is averaged over the heads, not summed", "man.py",
           'return td_loss(q_taken, y, reduction="none").mean(dim=0).sum()', "return td_loss(q_taken, y)", DEEP),
    mutant("loss-huber-is-mse", "the Huber loss is MSE", "man.py",
           'td_loss = F.smooth_l1_loss if loss == "huber" else F.mse_loss', "td_loss = F.mse_loss", DEEP),
    mutant("loss-q-of-wrong-action", "Q^k(u^k, ·) is read at a^1 for every level", "man.py",
           "    q_taken = taken(q_online(s, a), a)", "    q_taken = taken(q_online(s, a), a[:, :1].expand_as(a))",
           DEEP),
    mutant("gradient-reaches-target", "the target is not detached: the target nets get gradients",
           "man.py", "@torch.no_grad()\ndef reference_targets(", "def reference_targets(", DEEP,
           more=(("self.q_target = copy.deepcopy(self.q_online).requires_grad_(False)",
                  "self.q_target = copy.deepcopy(self.q_online)"),)),
    # -- replay -----------------------------------------------------------------------------
    mutant("replay-samples-unwritten", "sampling draws slots never written", "man.py",
           "        i = rng.integers(self.size, size=batch_size)", "        i = rng.integers(self.capacity, "
                                                                   "size=batch_size)",
           REPLAY),
    mutant("replay-wrap-off-by-one", "the ring wraps one slot early", "man.py",
           "        self.pos = (i + 1) % self.capacity", "        self.pos = (i + 1) % (self.capacity - 1)", REPLAY),
    mutant("replay-size-past-capacity", "the size grows past the capacity", "man.py",
           "        self.size = min(self.size + 1, self.capacity)\n\n    def sample(self, batch_size, rng) -> Batch:\n"
           "        i = rng",
           "        self.size = min(self.size + 1, self.capacity + 1)\n\n    def sample(self, batch_size, rng) -> "
           "Batch:\n"
           "        i = rng", REPLAY),
    mutant("replay-stores-s-as-next", "s' is stored as s", "man.py",
           "np.reshape(s, shape), a, r, np.reshape(s_next, shape), terminated)",
           "np.reshape(s, shape), a, r, np.reshape(s, shape), terminated)", REPLAY),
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
    # -- the env's own values at its edge ---------------------------------------------------
    mutant("discrete-start-dropped", "a Discrete action is sent counted from 0, whatever its start", "man.py",
           "        return int(space.start) + int(a[0])", "        return int(a[0])", SPACES, within=True),
    mutant("multidiscrete-start-dropped", "a MultiDiscrete action is sent counted from 0, whatever its start", "man.py",
           '(np.reshape(a, space.shape) + getattr(space, "start", 0))', "(np.reshape(a, space.shape) + 0)",
           SPACES, within=True),
    mutant("step-sends-indices", "the loop's step sends the sub-action indices to env.step", "man.py",
           "env.step(env_action(env.action_space, a))", "env.step(a)", SPACES),
    mutant("dict-parts-reversed", "a Dict's parts are taken against the space's order", "man.py",
           "    return list(space.spaces.values() if isinstance(space, gym.spaces.Dict) else space.spaces)",
           "    return list(reversed(space.spaces.values()) if isinstance(space, gym.spaces.Dict) else space.spaces)",
           SPACES, within=True),
    mutant("dict-observation-own-order", "a Dict observation is read in the order of its own keys, not the space's",
           "man.py", "[x[key] for key in space.spaces] if isinstance(space, gym.spaces.Dict) else x)",
           "list(x.values()) if isinstance(space, gym.spaces.Dict) else x)", SPACES, within=True),
    mutant("observation-start-kept", "a discrete observation is stored with its start, not counted from 0", "man.py",
           'np.ravel(np.asarray(value) - getattr(leaf, "start", 0))', "np.ravel(np.asarray(value))", SPACES,
           within=True),
    mutant("one-hot-code-shifted", "the one-hot code of a discrete entry is written one column on", "man.py",
           "x.scatter_(1, codes[1] + s[:, codes[0]].long(), 1.0)",
           "x.scatter_(1, codes[1] + s[:, codes[0]].long() + 1, 1.0)",
           SPACES, within=True),
    mutant("one-hot-values-dropped", "the Box entries beside the codes are left 0", "man.py",
           "        x[:, values[1]] = s[:, values[0]].float()\n", "", SPACES, within=True),
    mutant("image-not-transposed", "a channels-last image reaches the CNN as it is", "man.py",
           "return x if self.frames else x.transpose(2, 0, 1)", "return x", SPACES, within=True),
    mutant("multibinary-mask-swapped", "a MultiBinary mask's 'must be 0' reads as 'must be 1'", "man.py",
           "return [np.array([bit != 1, bit != 0]) for bit in np.ravel(mask)]",
           "return [np.array([bit != 0, bit != 1]) for bit in np.ravel(mask)]", SPACES, within=True),
    mutant("ids-not-replayed", "a gymnasium id is pickled as it is, which Box2D's and MuJoCo's worlds do not survive",
           "harness/environments.py",
           "env = gym.make(env_id, **env_kwargs) if env_id in MAN_IDS else envs.make_replayed(env_id, **env_kwargs)",
           "env = gym.make(env_id, **env_kwargs) if env_id in MAN_IDS else envs._made(env_id, env_kwargs)",
           f"{REGISTRY}::test_a_run_whose_env_lives_outside_python_resumes_as_the_uninterrupted_run", within=True),
    mutant("spaces-not-checked", "a run is evaluated on an env whose spaces differ from those it recorded",
           "harness/environments.py", "        if key in record and record[key] != now:", "        if False:",
           f"{REGISTRY}::test_a_run_is_evaluated_and_resumed_only_on_an_env_of_the_spaces_it_recorded", within=True),
    mutant("ale-ids-taken", "an ALE/ id is made as it is, its protocol not refused", "envs.py",
           '    if env_id.startswith("ALE/"):', "    if False:", REGISTRY),
    mutant("dm-control-not-registered", "a dm_control/ id is looked up without importing shimmy", "envs.py",
           "            import shimmy  # noqa: F401  (registers dm_control's ids)", "            pass", REGISTRY),
    mutant("max-episode-steps-dropped", "--max-episode-steps never reaches gymnasium.make", "harness/environments.py",
           'kwargs = {"max_episode_steps": options["max_episode_steps"]} if "max_episode_steps" in given else {}',
           "kwargs = {}", f"{REGISTRY}::test_max_episode_steps_ends_the_episodes_of_a_gymnasium_id", within=True),
    # -- a new user's edges -----------------------------------------------------------------
    mutant("compare-failed-by-job", "a resumed comparison's failed run counts as finished (its job is another)",
           "cli.py", "    finished = [job.run_dir for job in jobs_all if job.name not in failed_names]",
           "    finished = [job.run_dir for job in jobs_all if job not in failed]",
           FAILED_RUN, within=True),
    mutant("compare-duplicates-kept", "a value given twice in a compare list trains two jobs into one folder",
           "cli.py", "    return once_each(values, option)", "    return values",
           "tests/test_cli.py::test_a_value_given_twice_in_a_compare_list_runs_once_and_a_note_says_so", within=True),
    mutant("sweep-beside-its-option", "an option given beside its --sweep sets every run alike, each named for a "
           "value it lacks", "cli.py", "    if twice:\n", "    if False:\n",
           "tests/test_cli.py::test_compare_refuses_bad_options", within=True),
    mutant("option-name-with-value", "an option given as --name=value is not known by its name", "cli.py",
           'return text.partition("=")[0].strip()', "return text.strip()",
           "tests/test_cli.py::test_compare_refuses_bad_options", within=True),
    mutant("sweep-flag-never-given", "a swept flag's true runs without the flag", "cli.py",
           '([option] if value == "true" else []) if flag', "[] if flag",
           "tests/test_cli.py::test_compare_sweeps_a_flag_given_and_not", within=True),
    mutant("sweep-flag-values-as-typed", "a swept flag's yes or 1 is not read as true", "cli.py",
           "values = [str(click.BOOL.convert(value, None, None)).lower() for value in values]", "pass",
           "tests/test_cli.py::test_compare_sweeps_a_flag_given_and_not", within=True),
    mutant("out-file-accepted", "a file as --out is taken for a folder", "harness/runfolder.py",
           "    if path.exists() and not path.is_dir():\n        fail(f\"{option} {path} is a file, not a folder\")\n",
           "", "tests/test_cli.py::test_a_file_as_out_is_refused_in_a_line_before_any_work", within=True),
    mutant("plot-first-run-columns", "man plot draws the metrics of the first run's env only", "harness/figures.py",
           "dict.fromkeys(key for r in records for key in r.evals[0])", "dict.fromkeys(records[0].evals[0])",
           "tests/test_cli.py::test_plot_over_runs_of_different_envs_draws_what_each_has", within=True),
    mutant("plot-empty-curve", "man plot draws a curve of a metric its runs do not record", "harness/figures.py",
           "                if not points:  # runs of an env that does not record this metric\n"
           "                    continue\n", "",
           "tests/test_cli.py::test_plot_over_runs_of_different_envs_draws_what_each_has", within=True),
    mutant("ray-address-not-checked", "man compare --ray hands ray.init an address where nothing answers",
           "harness/cluster.py", "        check_address(address)\n", "        pass\n",
           "tests/test_ray.py::test_a_ray_address_where_no_cluster_answers_is_refused_in_a_line[malformed]",
           within=True),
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
           "(self.target - self.position) / (self.size - 1)", "(self.target - self.position) * (2.0 / (self.size - 1))",
           ENVS),
    mutant("maze-relative-ignored", "obs='relative' gives the paper's observation", "envs.py",
           '        if self.obs == "relative":\n            cells', '        if False:\n            cells', ENVS),
    mutant("maze-goal-reward", "reaching the target pays 10, not 100", "envs.py",
           "reward = 100.0 if success else shaping", "reward = 10.0 if success else shaping", ENVS),
    mutant("frames-too-small-accepted", "pictures the Nature CNN cannot take reach it", "man.py",
           "and len(shape) == 3 and min(picture) >= MIN_FRAME", "and len(shape) == 3", SPACES),
    mutant("config-accepts-non-finite", "Config.validate lets inf and nan through", "man.py",
           "if isinstance(x, float) and not math.isfinite(x):", "if False:", "tests/test_cli.py"),
    mutant("buffer-bytes-elements", "a buffer's memory counts elements, not bytes", "man.py",
           "return sum(array.nbytes for array in vars(buffer).values()", "return sum(array.size for array in "
                                                                         "vars(buffer).values()",
           REPLAY),
    mutant("maze-max-moving-off-by-one", "max_moving=M refuses a joint action that moves M axes", "envs.py",
           "np.count_nonzero(action != 1) > self.max_moving", "np.count_nonzero(action != 1) >= self.max_moving", ENVS),
    mutant("maze-max-moving-ignored", "max_moving never refuses anything", "envs.py",
           "too_many = self.max_moving is not None and", "too_many = False and", ENVS),
    mutant("maze-max-moving-counts-sub-actions", "max_moving counts sub-actions other than 0, not moving axes",
           "envs.py",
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
           "codes = [F.one_hot(a[i], K).to(s.dtype) for i, K in enumerate(nvec[:k])]",
           "codes = [F.one_hot(a[i], K).to(s.dtype) for i, K in enumerate(nvec[:k])][:-1]", DEEP),
    mutant("masks-ignored", "masked() lets the invalid actions through", "man.py",
           "return q if valid is None else q.masked_fill(~valid[..., : q.shape[-1]], -math.inf)", "return q", DEEP),
    mutant("padding-not-masked", "the stacked heads leave the padding past K^k unmasked, where heads differ in K",
           "man.py", "        self.padded = min(self.nvec) < max(self.nvec)", "        self.padded = False", DEEP),
    mutant("flat-q-gamma-ignored", "flat tabular Q-learning's target ignores its γ", "man.py",
           "y = dqn_target(float(reward), float(terminated), self.gamma, self.q(next_state))",
           "y = dqn_target(float(reward), float(terminated), 1.0, self.q(next_state))", LEARNING),
    mutant("codes-dropped-for-random-sub-actions", "a sub-action drawn at random never enters the later levels' u^k",
           "man.py", "    phi, a = q.encode(s), []\n    for k in range(len(q.nvec)):\n        if rng.random() < "
                     "epsilon:\n",
           "    phi, a, greedy = q.encode(s), [], []\n    for k in range(len(q.nvec)):\n"
           "        greedy.append(q.level(k, phi, greedy).argmax(dim=-1))\n        if rng.random() < epsilon:\n",
           REFERENCE,
           more=(("            a.append(q.level(k, phi, a).argmax(dim=-1))\n    return torch.cat(a)",
                  "            a.append(greedy[-1])\n    return torch.cat(a)"),)),
    mutant("reference-uses-the-engineering", "the reference block calls masked(), which only the engineering part has",
           "man.py", "            a.append(q.level(k, phi, a).argmax(dim=-1))\n    return torch.cat(a)",
           "            a.append(masked(q.level(k, phi, a), None).argmax(dim=-1))\n    return torch.cat(a)", REFERENCE),
    mutant("explores-without-codes", "the ε-greedy chain reads Q^k at a zero prefix", "man.py",
           "            a.append(q.level(k, phi, a).argmax(dim=-1))\n    return torch.cat(a)",
           "            a.append(q.level(k, phi, [x * 0 for x in a]).argmax(dim=-1))\n    return torch.cat(a)",
           REFERENCE),
    mutant("reference-loop-no-target-update", "reference_train never updates the target networks", "man.py",
           "            update_target(q_target, q_online, updates, tau, target_update_every)",
           "            pass",
           REFERENCE),
    mutant("reference-loop-hard-update-ignored", "reference_train's target_update_every is never used", "man.py",
           "update_target(q_target, q_online, updates, tau, target_update_every)",
           "update_target(q_target, q_online, updates, tau, 0)", REFERENCE),
    mutant("reference-loop-ignores-start", "reference_train sends the sub-actions counted from 0, whatever the space's "
                                           "start",
           "man.py", "        s_next, r, terminated, done, _ = env_step(env, a)\n",
           "        s_next, r, terminated, truncated, _ = env.step(a); done = terminated or truncated\n",
           REFERENCE),
    mutant("update-due-in-the-burn-in", "the first update comes at the last step of the burn-in", "man.py",
           "    return steps > learning_starts and steps % train_every == 0",
           "    return steps >= learning_starts and steps % train_every == 0", REFERENCE, TRAINING),
    mutant("reference-networks-ignored", "--networks reference trains the stacked networks", "man.py",
           'branch, self.reference = self.kind == "branch", config.networks == "reference"',
           'branch, self.reference = self.kind == "branch", False', REFERENCE),
    mutant("reference-replay-not-a-ring", "the block's full replay overwrites its newest slot, not its oldest",
           "man.py",
           "        replay[t % buffer_size] = (s, a, r, s_next, terminated)",
           "        replay[min(t, buffer_size - 1)] = (s, a, r, s_next, terminated)", REFERENCE),
    mutant("reference-one-generator", "the block explores and samples its replay from one generator", "man.py",
           "explore_rng, replay_rng = np.random.default_rng(seed), np.random.default_rng(seed + 1)",
           "explore_rng = replay_rng = np.random.default_rng(seed)", REFERENCE),
    mutant("reference-updates-not-counted", "the block keys its hard copy on the step, not the update count", "man.py",
           "            updates += 1\n", "            updates = t + 1\n",
           "tests/test_reference.py::test_train_on_the_reference_networks_is_the_reference_loop_episode_for_episode",
           within=True),
    mutant("reference-loop-accepts-any-space", "reference_train takes a (2, 2) observation, to fail at the first step",
           "man.py", "    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):\n",
           "    if False:\n", REFERENCE),
    # a bug in the block's chain, targets or loss fails the training tests: man train runs the block
    mutant("block-chain-fails-training", "the block's greedy chain reads no earlier sub-action: man train's runs fail",
           "man.py", "        A.append(q.level(k, phi, A).argmax(dim=-1))",
           "        A.append(q.level(k, phi, [x * 0 for x in A]).argmax(dim=-1))",
           f"{LEARNING}::test_man_coordinates_coupled_sub_actions_that_independent_heads_cannot", within=True),
    mutant("block-targets-fail-training", "the block's paper target never bootstraps: man train's runs fail", "man.py",
           "return man_target(r, terminated, gamma, taken(q_target(s_next, A), A))",
           "return man_target(r, terminated, 0.0 * gamma, taken(q_target(s_next, A), A))",
           f"{LEARNING}::test_deep_man_needs_its_bootstrap_on_a_sparse_maze", within=True),
    mutant("block-loss-fails-training", "the block's loss pulls Q away from its target: man train's runs fail",
           "man.py",
           'return td_loss(q_taken, y, reduction="none").mean(dim=0).sum()',
           'return td_loss(q_taken, -y, reduction="none").mean(dim=0).sum()',
           f"{LEARNING}::test_deep_man_solves_a_small_2d_maze", within=True),
    mutant("checkpoint-format-not-checked", "a checkpoint of another format resumes", "harness/runfolder.py",
           "        if not isinstance(state, dict) or state.get(\"format\") != man.CHECKPOINT_FORMAT:",
           "        if not isinstance(state, dict):", RESUME),
    # -- Box actions discretised, locomotion ----------------------------------------------
    mutant("bins-off-by-one", "the K values are spaced by 1/K, not 1/(K - 1)", "envs.py",
           "steps = np.arange(self.bins) / (self.bins - 1)", "steps = np.arange(self.bins) / self.bins", LOCOMOTION),
    mutant("bins-ends-left-out", "the values are the K midpoints of K equal parts: neither end is one", "envs.py",
           "steps = np.arange(self.bins) / (self.bins - 1)", "steps = (np.arange(self.bins) + 0.5) / self.bins",
           LOCOMOTION,
           more=(("        values[:, -1] = high  # exactly high", "        # exactly high"),)),
    mutant("bins-dimension-order", "sub-action k sets the dimensions in reverse order", "envs.py",
           "return self.values[np.arange(len(index)), index].reshape(self.box.shape)",
           "return self.values[np.arange(len(index))[::-1], index].reshape(self.box.shape)", LOCOMOTION),
    mutant("replay-actions-dropped", "an unpickled Replayed env is reset, its actions since not played again",
           "envs.py",
           "            for action in state[\"actions\"]:\n                self.step(action)",
           "            pass", LOCOMOTION),
    mutant("replay-rng-dropped", "an unpickled Replayed env resets from a fresh RNG, not the saved one", "envs.py",
           "            set_rng_state(self.env.unwrapped.np_random, rng)", "            pass", LOCOMOTION),
    mutant("bullet-no-warm-reset", "a new locomotion env's first episode is its first reset ever", "envs.py",
           "        with no_banner():\n            self.reset()", "        pass", LOCOMOTION),
    mutant("bullet-contact-threshold-kept", "a locomotion env keeps the contact threshold a stacking env set",
           "envs.py",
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
           more=(('        self.metrics.writerows([["step", "episode", "return", "length", "success", *names], '
                  '*self.metric_rows])',
                  '        if not rows[0]:\n            self.metrics.writerow(["step", "episode", "return", "length", '
                  '"success", *names])'),)),
    mutant("tensorboard-part-read-first", "a part resumed within the second the last one began writes an event "
           "file that TensorBoard reads first", "harness/display.py",
           "        time.sleep(max(0.0, made + 1 - time.time()))\n", "",
           "tests/test_resume.py::test_a_part_resumed_within_the_second_its_log_began_is_read_after_it"),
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
           '    threads = record["threads"]',
           f"{RESUME}::test_resume_lengthens_a_finished_run_and_refuses_other_options"),
    mutant("table-record-over-runs", "bench/locomotion_table.py draws a group from its kept record though a folder "
           "holds its runs", "bench/locomotion_table.py", "        if key not in ours:\n", "        if True:\n",
           f"{LOCOMOTION}::test_compare_and_plot_take_discretised_runs"),
    mutant("table-record-dropped", "bench/locomotion_table.py leaves out the groups that only its kept record holds",
           "bench/locomotion_table.py", "            ours[key] = group\n", "            pass\n",
           f"{LOCOMOTION}::test_compare_and_plot_take_discretised_runs"),
    mutant("table-bins-ignored", "bench/locomotion_table.py groups the runs of every discretisation as one",
           "bench/locomotion_table.py", 'config["env_kwargs"]["bins"], agent', '5, agent',
           f"{LOCOMOTION}::test_compare_and_plot_take_discretised_runs"),
    mutant("compare-reuses-changed-run", "man compare reuses a finished run whose settings differ from its own",
           "harness/jobs.py", "    changed = changed_setting(record, job)\n    if changed is not None:",
           "    changed = changed_setting(record, job)\n    if False:",
           "tests/test_cli.py::test_compare_reuses_finished_runs_and_plot_redraws"),
    mutant("compare-checks-typed-settings-only", "man compare reuses a finished run whose settings differ in an option "
           "not typed this time", "harness/jobs.py", "    for name, value in run_settings_of(job).items():",
           "    for name, value in ((n, v) for n, v in run_settings_of(job).items() if n in job.typed):",
           "tests/test_cli.py::test_compare_reuses_finished_runs_and_plot_redraws"),
    mutant("unwritable-out-accepted", "an --out that cannot be written is found out by the run's first file, a "
                                      "traceback",
           "harness/runfolder.py", "            probe.touch()\n            probe.unlink()\n", "            pass\n",
           "tests/test_cli.py::test_an_out_folder_that_cannot_be_written_is_one_line_and_exit_2"),
    mutant("plot-into-the-run-folder", "man plot RUN_DIR draws among the run's own files", "cli.py",
           "out or (common.plots if common.config.is_file() else common.path)", "out or common.path",
           "tests/test_cli.py::test_plot_of_one_run_draws_into_its_plot_folder_which_force_clears"),
    mutant("force-keeps-the-plots", "--force leaves what man plot drew of the old run beside the new one",
           "harness/runfolder.py", "        shutil.rmtree(self.plots, ignore_errors=True)\n", "",
           "tests/test_cli.py::test_plot_of_one_run_draws_into_its_plot_folder_which_force_clears"),
    mutant("narrow-help-never", "--help at 80 columns keeps Typer's three columns: a help 17 characters wide",
           "harness/display.py", "        if console.width >= NARROW_HELP:", "        if True:",
           "tests/test_cli.py::test_help_at_80_columns_gives_every_option_a_readable_help_and_cuts_no_word"),
    mutant("burn-in-warning-never", "--steps within the burn-in trains nothing, silently", "harness/train.py",
           "        if config.steps <= config.learning_starts:", "        if False:",
           "tests/test_cli.py::test_steps_within_the_burn_in_are_warned_of"),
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
    mutant("sb3-decay-from-step-0", "bench/sb3_maze.py decays SB3's ε over MAN's decay alone, from step 0",
           "bench/sb3_maze.py", "(c.learning_starts + c.eps_decay_steps) / steps", "c.eps_decay_steps / steps",
           "tests/test_bench.py::test_sb3_is_set_up_as_man_train_maze_runs"),
    mutant("bins-width-of-the-observation", "bench/bins.py reports the observation's width as the enriched state's",
           "bench/bins.py", '"enriched_width": q.width,', '"enriched_width": q.features,',
           "tests/test_bench.py::test_the_bins_bench_counts_the_stacked_heads_by_hand"),
    mutant("maze-budget-ignores-dims", "man train maze runs 60k steps at every dimension", "harness/environments.py",
           'man.Config.maze(kwargs["dims"])', "man.Config.maze()",
           "tests/test_settings.py::test_the_maze_budget_grows_by_30k_a_dimension_past_six"),
    mutant("maze-budget-below-six", "the maze's budget shrinks below 6-D", "man.py",
           "30_000 * max(dims - 6, 0)", "30_000 * (dims - 6)",
           "tests/test_settings.py::test_the_maze_budget_grows_by_30k_a_dimension_past_six"),
    mutant("ray-no-retries", "a Ray task whose worker or node dies is not retried", "harness/cluster.py",
           "RAY_RETRIES = 3  # attempts", "RAY_RETRIES = 0  # attempts", "tests/test_ray.py"),
    mutant("ray-retry-starts-afresh", "a retried Ray task starts its run from step 0, not from the checkpoint",
           "harness/cluster.py", "    job = as_resumed(job)\n    folder = RunFolder(job.run_dir)",
           "    folder = RunFolder(job.run_dir)", "tests/test_ray.py"),
    mutant("gpu-check-copy-direction", "gpu_check reads copy_(dst, src) as a copy from dst", "bench/gpu_check.py",
           "source = args[1] if func is torch.ops.aten.copy_.default else args[0]", "source = args[0]",
           "tests/test_bench.py"),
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
        runs = [[*m.hint]] if m.within else ([*m.hint], []) if m.hint else ([],)
        for args in runs:
            # without test_mutate.py, which fails in every mutant's copy: the mutant's own text is gone
            result, by = pytest_run(root, [*args, "--ignore=tests/test_mutate.py"], timeout)
            if result != "passed":
                return Outcome(m, "caught" if result == "failed" else "DEFECT", by, time.time() - start)
        missed = (f"the tests that must catch it pass: {' '.join(m.hint)}" if m.within
                  else "the whole default test run passes")
        return Outcome(m, "MISSED", missed, time.time() - start)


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

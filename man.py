"""Multi-Action Networks (MAN) learning: the algorithm, then the engineering it runs on.

The first part of this file, between the two marker comments below, is all of MAN in the order of
the paper's Section IV, and it is the code that ``man train`` runs: the targets of every reading, the
loss of Eq. (8), the greedy and ε-greedy chains and the target updates exist there once. Saved alone
as a file it runs a lesson. The second part makes it fast and safe: the stacked networks that compute
the reference networks' functions in batched matmuls, the Atari CNN, action masks, the agent, the
replay buffers, the trainer, the settings and ``train()``.

No printing, no files, no argument parsing (but the lesson's own ``__main__``): ``cli.py`` and
``harness/`` own those.
"""

from __future__ import annotations

# ====================================================================== BEGIN REFERENCE =====
"""MAN: Multi-Action Networks learning (Wang, Bartsch, Barati Farimani), all of it, in the order of
the paper's Section IV. Saved alone as reference.py, ``python reference.py`` runs a lesson.

Formulas count from 1, as the paper does: sub-actions a^1..a^n with K^1..K^n values, networks Q^1..Q^n,
and Q^k learns from Q^j, j = 1 + (k mod n). Code counts from 0: level 0 is Q^1, ``a[:, 0]`` is a^1.
"""

import copy
import math

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

TARGETS = ("paper", "code", "chain")  # the readings of Eq. (7): see reference_targets


# -- 0. The env's action as n sub-actions (Definition 1), counted from 0 as the networks count them --


def parts(space):
    """The parts of a Tuple or Dict space, in the space's own order: the order of gymnasium's flatten."""
    return list(space.spaces.values() if isinstance(space, gym.spaces.Dict) else space.spaces)


def sub_actions(space):
    """K^1, ..., K^n of an action space that factors: Discrete (n = 1), MultiDiscrete, MultiBinary
    (sub-actions of 2), or a Tuple or Dict of these, part after part."""
    if isinstance(space, gym.spaces.Discrete):
        return (int(space.n),)
    if isinstance(space, gym.spaces.MultiDiscrete):
        return tuple(int(K) for K in space.nvec.ravel())
    if isinstance(space, gym.spaces.MultiBinary):
        return (2,) * math.prod(space.shape)
    if isinstance(space, (gym.spaces.Tuple, gym.spaces.Dict)):
        return sum((sub_actions(part) for part in parts(space)), ())
    raise ValueError(f"the action space {space} does not factor into discrete sub-actions: MAN takes Discrete, "
                     "MultiDiscrete, MultiBinary, or a Tuple or Dict of these (a Box: discretise it, --bins K)")


def env_action(space, a):
    """The env's own action from the sub-actions a = (a^1, ..., a^n), each counted from 0: a
    Discrete's or MultiDiscrete's start added, in the space's shape, or nested as its Tuple or Dict."""
    if isinstance(space, gym.spaces.Discrete):
        return int(space.start) + int(a[0])
    if isinstance(space, (gym.spaces.MultiDiscrete, gym.spaces.MultiBinary)):
        return (np.reshape(a, space.shape) + getattr(space, "start", 0)).astype(space.dtype)
    sizes = [len(sub_actions(part)) for part in parts(space)]  # each part's share of a, in turn
    values = [env_action(part, a_part) for part, a_part in zip(parts(space), np.split(a, np.cumsum(sizes)[:-1]))]
    return dict(zip(space.spaces, values)) if isinstance(space, gym.spaces.Dict) else tuple(values)


# -- 1. The enriched state (Definition 2) ------------------------------------------------------------


def enrich(s, a, k, nvec):
    """The enriched state of level k (from 0): s and one-hot codes of a^1..a^k, codes and not integers,
    which a net would read as sizes. s: (B, D); a: a sequence of sub-actions, each (B,)."""
    codes = [F.one_hot(a[i], K).to(s.dtype) for i, K in enumerate(nvec[:k])]
    return torch.cat([s, *codes], dim=-1)


# -- 2. The targets, from the values V^j = max_a Q^j(u^j, a) at s_{t+1} -----------------------------
# r and terminated (D_t): (B,), or () for one tabular transition. Only D_t cuts the bootstrap: a time
# limit bootstraps as usual (the authors' code takes it for the end).


def next_level(n):
    """j = 1 + (k mod n) for k = 1..n, counted from 0: [1, 2, ..., n - 1, 0]."""
    return [(k + 1) % n for k in range(n)]


def man_target(r, terminated, gamma, v_next):
    """Eq. (7) for every level at once: y^k = r_t + γ (1 − D_t) V^j(u^j_{t+1}), j = 1 + (k mod n).
    Which sub-actions u^j_{t+1} carries is the reading's choice. Numpy or torch: (..., n) -> (..., n)."""
    j = next_level(v_next.shape[-1])
    return r[..., None] + gamma * (1 - terminated[..., None]) * v_next[..., j]


def chain_target(r, terminated, gamma, v_now, v1_next):
    """Definition 3 taken literally: y^k = V^{k+1}(u^{k+1}_t) within the step for k < n, with no reward
    and no discount; only y^n = r_t + γ (1 − D_t) V^1(s_{t+1}) bootstraps (Eq. (6)). This is Q-learning
    on the sequence of sub-actions, with its guarantee. v_now[..., k]: V^k(u^k_t) (V^1 unused)."""
    y = v_now[..., next_level(v_now.shape[-1])]  # a copy: v_now stays as it was
    y[..., -1] = r + gamma * (1 - terminated) * v1_next
    return y


def dqn_target(r, terminated, gamma, q_next_target):
    """DQN (Section III-A): y = r + γ (1 − D) max_a' Q(s', a'; θ⁻). Numpy or torch: (..., K) -> (...)."""
    v_next = q_next_target.max(-1)
    return r + gamma * (1 - terminated) * getattr(v_next, "values", v_next)  # torch's max gives argmax too


def double_q(q_online, q_target):
    """Q(s, argmax_a Q(s, a; θ); θ⁻): the online net selects, the target net evaluates. (..., K) -> (...)."""
    a_star = q_online.argmax(dim=-1, keepdim=True)
    return q_target.gather(-1, a_star).squeeze(-1)


def ddqn_target(r, terminated, gamma, q_next_online, q_next_target):
    """Double DQN (Section III-B): y = r + γ (1 − D) Q(s', argmax_a' Q(s', a'; θ); θ⁻). (B, K) -> (B,)."""
    return r + gamma * (1 - terminated) * double_q(q_next_online, q_next_target)


def branch_target(r, terminated, gamma, v_next):
    """Action Branching (Tavakoli et al. 2018), MAN without the enriched state: every head learns
    towards y = r + γ (1 − D) mean_k V_k(s_{t+1}). Numpy or torch: (..., n) -> (..., n)."""
    y = r + gamma * (1 - terminated) * v_next.mean(-1)
    return y[..., None][..., [0] * v_next.shape[-1]]  # the one target, for each head


# -- 3. Tabular Multi-Action Q-learning (Section IV-A) ---------------------------------------------


class TabularMAQ:
    """One table per sub-action: Q^k[u^k] holds the values of a^k at u^k = (s, a^1, ..., a^{k-1}),
    unseen rows 0. States are anything hashable; ties go to the lowest index."""

    def __init__(self, sub_actions, alpha=0.1, gamma=0.99, epsilon=0.1, target="paper", seed=0):
        if target not in TARGETS:
            raise ValueError(f"target must be one of {', '.join(TARGETS)}, not {target!r}")
        self.nvec = tuple(int(K) for K in sub_actions)
        self.n = len(self.nvec)
        self.alpha, self.gamma, self.epsilon, self.target = alpha, gamma, epsilon, target
        self.rng = np.random.default_rng(seed)
        self.tables = [{} for _ in self.nvec]  # Q^k: u^k -> the values of a^k

    def key(self, state, prefix):
        """The row of u^k = (state, *prefix), prefix the k - 1 earlier sub-actions."""
        return state, tuple(prefix)

    def q(self, state, prefix=()):
        """Q^k(u^k, ·) at u^k = (state, *prefix), k = len(prefix) + 1."""
        values = self.tables[len(prefix)].get(self.key(state, prefix))
        return np.zeros(self.nvec[len(prefix)]) if values is None else values.copy()

    def values(self, state, prefix):
        """V^k(u^k) = max_a Q^k(u^k, a) for every k, u^k carrying prefix[:k - 1]: (n,)."""
        return np.array([self.q(state, prefix[:k]).max() for k in range(self.n)])

    def act(self, state, explore=True):
        """a^1, ..., a^n one after another, each ε-greedy given the earlier ones."""
        a = []
        for K in self.nvec:
            explored = explore and self.rng.random() < self.epsilon
            a.append(int(self.rng.integers(K)) if explored else int(np.argmax(self.q(state, a))))
        return tuple(a)

    def targets(self, state, action, reward, next_state, terminated):
        """The n targets y^k of one transition, from the tables as they are: (n,)."""
        r, d = np.asarray(float(reward)), np.asarray(float(terminated))
        if self.target == "chain":
            return chain_target(r, d, self.gamma, self.values(state, action), self.q(next_state).max())
        # paper: u^j_{t+1} carries the greedy chain at s_{t+1}; code: the transition's own a^{1:j-1}_t
        prefix = self.act(next_state, explore=False) if self.target == "paper" else action
        return man_target(r, d, self.gamma, self.values(next_state, prefix))

    def update(self, state, action, reward, next_state, terminated):
        """Eq. (7) for k = 1..n: Q^k(u^k_t, a^k_t) ← (1 − α) Q^k(u^k_t, a^k_t) + α y^k, with the y^k of
        targets(), all computed before any table changes."""
        action = tuple(int(a_k) for a_k in action)
        y = self.targets(state, action, reward, next_state, terminated)
        for k in range(self.n):
            row = self.tables[k].setdefault(self.key(state, action[:k]), np.zeros(self.nvec[k]))  # Q^k(u^k_t, ·)
            row[action[k]] += self.alpha * (y[k] - row[action[k]])


# -- 4. The networks Q^1, ..., Q^n (Section IV-B) ---------------------------------------------------
# What the algorithm asks of a network q, whose q.nvec are K^1..K^n:
#   q.encode(s)          φ(s), computed once a batch of states and read by every level;
#   q.level(k, phi, a)   Q^k(u^k, ·) at u^k = (φ(s), a^1, ..., a^{k-1}), a the earlier sub-actions: (B, K^k);
#   q(s, a)              every level at once, u^k from a's own sub-actions: (n, B, max K), -inf past K^k;
#   q.allowed(k, phi)    the actions a^k may take: all of them, unless an env forbids some (B, K^k) bool.


def mlp(widths):
    """Linear layers of these widths with a ReLU between each two."""
    layers = []
    for w_in, w_out in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(w_in, w_out), nn.ReLU()]
    return nn.Sequential(*layers[:-1])


class ReferenceQNetworks(nn.Module):
    """Q^1, ..., Q^n as n plain MLPs, Q^k(u^k, ·) = mlp_k(enrich(φ(s), a, k − 1)), φ the identity or,
    with shared_torso=True, one hidden layer that every head reads (the paper's shared features)."""

    def __init__(self, obs_dim, nvec, hidden, shared_torso=False):
        super().__init__()
        self.nvec = tuple(int(K) for K in nvec)
        features = hidden[0] if shared_torso else obs_dim
        self.torso = nn.Sequential(nn.Linear(obs_dim, features), nn.ReLU()) if shared_torso else nn.Identity()
        widths = hidden[1:] if shared_torso else hidden
        self.heads = nn.ModuleList(mlp([features + sum(self.nvec[:k]), *widths, K]) for k, K in enumerate(self.nvec))

    def encode(self, s):
        return self.torso(s)

    def level(self, k, phi, a):
        return self.heads[k](enrich(phi, a, k, self.nvec))

    def allowed(self, k, phi):
        return torch.ones((len(phi), self.nvec[k]), dtype=torch.bool)

    def forward(self, s, a):
        phi, a, width = self.encode(s), a.unbind(-1), max(self.nvec)
        return torch.stack([F.pad(self.level(k, phi, a), (0, width - K), value=-math.inf)
                            for k, K in enumerate(self.nvec)])


# -- 5. Acting, the targets of Algorithm 1, the loss of Eq. (8), the target networks ----------------


@torch.no_grad()
def greedy_chain(q, s):
    """Algorithm 1's A^k = argmax_a Q^k(u^k, a), k = 1..n, one after another: each A^k enters the
    enriched state of the levels after it. s: a batch of states. Returns (B, n) long."""
    phi, A = q.encode(s), []
    for k in range(len(q.nvec)):
        A.append(q.level(k, phi, A).argmax(dim=-1))
    return torch.stack(A, dim=-1)


@torch.no_grad()
def epsilon_greedy_chain(q, s, epsilon, rng):
    """Algorithm 1, lines 5-7, at one state (a batch of 1): each a^k ~ π^k(u^k) in turn, with probability
    ε uniformly random among the allowed actions, else greedy; a random a^k enters the later enriched
    states as a greedy one. Returns (n,) integers."""
    phi, a = q.encode(s), []
    for k in range(len(q.nvec)):
        if rng.random() < epsilon:
            allowed = q.allowed(k, phi)[0]  # (K^k,) bool
            choices = np.flatnonzero(allowed.cpu().numpy())
            a.append(torch.tensor([choices[rng.integers(len(choices))]], device=allowed.device))
        else:
            a.append(q.level(k, phi, a).argmax(dim=-1))
    return torch.cat(a).cpu().numpy()


def taken(q, a):
    """The values of every level at the sub-actions a: (n, B, K), (B, n) -> (B, n)."""
    return q.gather(-1, a.T[..., None]).squeeze(-1).T


@torch.no_grad()
def reference_man_target(q_online, q_target, r, s_next, terminated, gamma):
    """Algorithm 1's y^k = r + γ (1 − D) Q^j(u^j_{t+1}, A^j; θ⁻_j) for every level: (B, n). The online
    networks choose the greedy chain A at s_{t+1}, the target networks evaluate it."""
    A = greedy_chain(q_online, s_next)
    return man_target(r, terminated, gamma, taken(q_target(s_next, A), A))


@torch.no_grad()
def reference_targets(q_online, q_target, s, a, r, s_next, terminated, gamma, target="paper"):
    """The targets y^k of every level, (B, n), by a reading of Eq. (7) or by a baseline's rule: paper
    (Algorithm 1: u^j_{t+1} carries the greedy chain at s_{t+1}); code (the authors' code: u^j_{t+1} =
    (s_{t+1}, a^{1:j-1}_t), the transition's own); chain (Definition 3 within the step, Eq. (6) across
    it); dqn and ddqn (one flat head over the joint actions); branch (the mean of the greedy chain's values,
    on φ(s)-only heads each head's argmax). Each value is Double DQN's: online selects, target evaluates."""
    if target == "paper":
        return reference_man_target(q_online, q_target, r, s_next, terminated, gamma)
    if target == "branch":
        A = greedy_chain(q_online, s_next)
        return branch_target(r, terminated, gamma, taken(q_target(s_next, A), A))
    if target == "dqn":
        return dqn_target(r, terminated, gamma, q_target(s_next, a)[0])[:, None]
    if target == "ddqn":
        return ddqn_target(r, terminated, gamma, q_online(s_next, a)[0], q_target(s_next, a)[0])[:, None]
    v_next = double_q(q_online(s_next, a), q_target(s_next, a)).T  # (B, n), u^j_{t+1} carrying a^{1:j-1}_t
    if target == "code":
        return man_target(r, terminated, gamma, v_next)
    if target == "chain":  # V^1(s_{t+1}) reads no sub-action
        return chain_target(r, terminated, gamma, double_q(q_online(s, a), q_target(s, a)).T, v_next[:, 0])
    raise ValueError(f"target must be one of {', '.join((*TARGETS, 'dqn', 'ddqn', 'branch'))}, not {target!r}")


def reference_loss(q_online, q_target, s, a, r, s_next, terminated, gamma, target="paper", loss="huber"):
    """The loss of Section IV-B (Eq. (8)) for all n networks, L = Σ_k mean_B ℓ(y^k − Q^k(u^k_t, a^k_t)),
    ℓ Huber's (huber) or the square (mse, as the paper writes it), y^k carrying no gradient. Heads that
    share no parameters get the gradient of their own term, as Algorithm 1 accumulates Δ^k per k."""
    y = reference_targets(q_online, q_target, s, a, r, s_next, terminated, gamma, target)  # (B, n)
    q_taken = taken(q_online(s, a), a)  # (B, n): Q^k(u^k_t, a^k_t)
    td_loss = F.smooth_l1_loss if loss == "huber" else F.mse_loss
    return td_loss(q_taken, y, reduction="none").mean(dim=0).sum()


@torch.no_grad()
def soft_update(q_target, q_online, tau):
    """θ⁻ ← τ θ + (1 − τ) θ⁻: the target networks trail the online ones (Section V-A: τ = 0.005)."""
    for theta_target, theta in zip(q_target.parameters(), q_online.parameters()):
        theta_target.lerp_(theta, tau)  # θ⁻ + τ (θ − θ⁻)


@torch.no_grad()
def hard_update(q_target, q_online):
    """θ⁻ := θ, Algorithm 1's copy."""
    q_target.load_state_dict(q_online.state_dict())


def update_target(q_target, q_online, updates, tau, every=0):
    """After gradient step number ``updates``: the copy every ``every`` steps, or if every is 0 the soft update."""
    if every == 0:
        soft_update(q_target, q_online, tau)
    elif updates % every == 0:
        hard_update(q_target, q_online)


# -- 6. The loop of Algorithm 1, and a lesson --------------------------------------------------------
# Its decisions, each made once here: man.Trainer's loop calls them as reference_train does.


def linear_schedule(step, start, end, duration):
    """From start to end linearly over duration steps, then end."""
    return end if duration == 0 else start + (end - start) * min(step / duration, 1.0)


def epsilon_at(t, learning_starts, eps_start, eps_end, eps_decay_steps):
    """ε at step t (from 0): 1, uniformly random actions, during the burn-in; then the linear decay."""
    return 1.0 if t < learning_starts else linear_schedule(t - learning_starts, eps_start, eps_end, eps_decay_steps)


def env_step(env, a):
    """Algorithm 1's "Get R_t, S_{t+1}, D_t" in the env's own values: (s_{t+1}, r_t, D_t, whether the
    episode is over, info). s_{t+1} is the true next state even at a time limit, which bootstraps."""
    s_next, r, terminated, truncated, info = env.step(env_action(env.action_space, a))
    return s_next, r, terminated, terminated or truncated, info


def update_due(steps, learning_starts, train_every=1):
    """Whether a gradient step follows the step number ``steps`` (from 1): past the burn-in, every train_every."""
    return steps > learning_starts and steps % train_every == 0


def reference_train(env, steps=10_000, hidden=(64, 64), lr=1e-3, gamma=0.99, tau=0.005, target_update_every=0,
                    batch_size=32, buffer_size=50_000, learning_starts=500, eps_start=1.0, eps_end=0.1,
                    eps_decay_steps=3_000, target="paper", loss="huber", seed=0):
    """Deep MAN on a gymnasium env with a flat Box observation and an action that factors (sub_actions):
    one update a step after ``learning_starts`` random steps, ε then falling linearly to eps_end.
    Returns the online networks and the learning curve, (step, return) of every training episode."""
    space, obs_space = env.action_space, env.observation_space
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
        raise ValueError(f"the reference loop takes a flat Box observation, not {obs_space}")
    torch.manual_seed(seed)
    explore_rng, replay_rng = np.random.default_rng(seed), np.random.default_rng(seed + 1)
    q_online = ReferenceQNetworks(obs_space.shape[0], sub_actions(space), hidden)  # θ
    q_target = copy.deepcopy(q_online).requires_grad_(False)  # θ⁻
    optimizer = torch.optim.Adam(q_online.parameters(), lr=lr)
    replay, curve, episode_return, updates = [], [], 0.0, 0  # replay: a ring of buffer_size transitions
    s, _ = env.reset(seed=seed)
    for t in range(steps):
        epsilon = epsilon_at(t, learning_starts, eps_start, eps_end, eps_decay_steps)
        a = epsilon_greedy_chain(q_online, torch.as_tensor(s, dtype=torch.float32)[None], epsilon, explore_rng)
        s_next, r, terminated, done, _ = env_step(env, a)
        if len(replay) < buffer_size:
            replay.append(None)
        replay[t % buffer_size] = (s, a, r, s_next, terminated)  # once full, over the oldest
        s, episode_return = s_next, episode_return + float(r)
        if done:
            curve.append((t + 1, episode_return))
            (s, _), episode_return = env.reset(), 0.0
        if update_due(t + 1, learning_starts):
            batch = [replay[i] for i in replay_rng.integers(len(replay), size=batch_size)]
            s_b, a_b, r_b, s_next_b, d_b = (torch.as_tensor(np.array(x), dtype=dtype) for x, dtype in zip(
                zip(*batch), (torch.float32, torch.long, torch.float32, torch.float32, torch.float32)))
            optimizer.zero_grad()
            reference_loss(q_online, q_target, s_b, a_b, r_b, s_next_b, d_b, gamma, target, loss).backward()
            optimizer.step()
            updates += 1
            update_target(q_target, q_online, updates, tau, target_update_every)
    return q_online, curve


class Grid(gym.Env):
    """The lesson: a 7 × 7 grid, a random start, the goal in a corner. a^1 moves x and a^2 moves y,
    each by −1, 0 or +1; −1 a step until the goal, at most 30 steps."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.MultiDiscrete([3, 3], start=[-1, -1])

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p, self.t = self.np_random.integers(0, 7, size=2), 0
        return (self.p / 3 - 1).astype(np.float32), {}

    def step(self, a):
        self.p, self.t = np.clip(self.p + a, 0, 6), self.t + 1
        at_goal = bool((self.p == 6).all())
        return (self.p / 3 - 1).astype(np.float32), -1.0, at_goal, self.t == 30, {}


if __name__ == "__main__":
    torch.set_num_threads(1)  # small networks: one thread is the fastest
    _, curve = reference_train(Grid(), steps=6_000, eps_decay_steps=2_000)
    print("steps   mean return of the episodes that ended")
    for end in range(1_000, 6_001, 1_000):
        returns = [ret for step, ret in curve if end - 1_000 < step <= end]
        print(f"{end:5d}   {np.mean(returns):6.1f}")
# ======================================================================== END REFERENCE =====


import dataclasses
import functools
import os
import pickle
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

__version__ = "0.1.0"
# The format of Trainer.state_dict (checkpoint.pt). Bump it when the state's shape changes, and
# when a run resumed from an older checkpoint would go on otherwise than it started, so that
# --resume refuses it.
CHECKPOINT_FORMAT = 3

AGENTS = ("man", "dqn", "ddqn", "branch")
LOSSES = ("huber", "mse")
EXPLORATIONS = ("sub", "joint")
NETWORKS = ("stacked", "reference")
# MAN's target: a reading of Eq. (7), or branch's rule on MAN's chain (a control, not a reading)
CHOICES = {"agent": AGENTS, "target": (*TARGETS, "branch"), "loss": LOSSES, "explore": EXPLORATIONS,
           "networks": NETWORKS}


def check_choice(name, value):
    """Raise ValueError unless ``value`` is one of the choices of setting ``name`` (CHOICES)."""
    if value not in CHOICES[name]:
        raise ValueError(f"{name} must be one of {', '.join(CHOICES[name])}, not {value!r}")


# ---------------------------------------------------------------------------------------------
# The flat action of the baselines (Definition 1), and the tabular baselines
# ---------------------------------------------------------------------------------------------


def flat_index(a, nvec):
    """The index of the joint action a = (a^1, ..., a^n) among the prod(K^k) actions of the flat
    baselines, a^1 the most significant digit. (..., n) integers, numpy or torch -> (...)."""
    index = 0
    for k, K in enumerate(nvec):
        index = index * K + a[..., k]
    return index


def split_index(index, nvec):
    """The sub-actions of a flat index, the inverse of flat_index: (...) -> (..., n) numpy integers."""
    index, digits = np.asarray(index), []
    for K in reversed(nvec):
        digits.append(index % K)
        index = index // K
    return np.stack(digits[::-1], axis=-1)

class TabularQ:
    """Flat tabular Q-learning over the prod(K^k) joint actions (flat_index order): the baseline.
    It takes and gives sub-actions, as TabularMAQ does."""

    def __init__(self, sub_actions, alpha=0.1, gamma=0.99, epsilon=0.1, seed=0):
        self.nvec = tuple(int(K) for K in sub_actions)
        self.K = math.prod(self.nvec)
        self.alpha, self.gamma, self.epsilon = alpha, gamma, epsilon
        self.rng = np.random.default_rng(seed)
        self.table = {}  # s -> the values of the joint actions

    def q(self, state):
        values = self.table.get(state)
        return np.zeros(self.K) if values is None else values.copy()

    def act(self, state, explore=True):
        explored = explore and self.rng.random() < self.epsilon
        index = int(self.rng.integers(self.K)) if explored else int(np.argmax(self.q(state)))
        return tuple(int(a_k) for a_k in split_index(index, self.nvec))

    def update(self, state, action, reward, next_state, terminated):
        """Q(s, a) ← Q(s, a) + α [r + γ (1 − D) max_a' Q(s', a') − Q(s, a)]."""
        index = int(flat_index(np.asarray(action), self.nvec))
        y = dqn_target(float(reward), float(terminated), self.gamma, self.q(next_state))
        row = self.table.setdefault(state, np.zeros(self.K))
        row[index] += self.alpha * (y - row[index])


class TabularBranch(TabularMAQ):
    """Independent tables, one per sub-action: the tabular ``branch`` ablation.

    ``Q_k[s]`` holds the values of ``a^k`` at the state alone: the row does not see the earlier
    sub-actions, so the n greedy choices are made independently. Every table learns towards one
    target, the mean of the tables' best values at s' (:func:`branch_target`). It is
    :class:`TabularMAQ` without the enriched state.
    """

    def __init__(self, sub_actions, alpha=0.1, gamma=0.99, epsilon=0.1, seed=0):
        super().__init__(sub_actions, alpha, gamma, epsilon, "paper", seed)

    def key(self, state, prefix):
        return state  # not u^k: the earlier sub-actions are not seen

    def targets(self, state, action, reward, next_state, terminated) -> np.ndarray:
        v_next = self.values(next_state, action)  # max_a Q_k(s', a); the prefix only picks k
        return branch_target(np.float64(reward), np.float64(terminated), self.gamma, v_next)


# ---------------------------------------------------------------------------------------------
# Action masks: they ride with the state, and the networks value the invalid actions -inf
# ---------------------------------------------------------------------------------------------


class Masked(NamedTuple):
    """A batch of states with the valid actions of each head (:meth:`Agent.valid`). The networks
    value the others -inf, so that no max, argmax or random choice of the reference block takes
    them: an env's mask needs no argument of the algorithm."""

    s: torch.Tensor  # (B, *obs_shape)
    valid: torch.Tensor  # (n, B, max K) bool


class Features:
    """What :meth:`QNetworks.encode` gives: ``φ^k(s)`` of every level (n, B, F), the state's
    valid actions (None: all are), and for the chains the enriched state ``u`` built so far and
    the sub-actions it codes."""

    def __init__(self, phi, valid):
        self.phi, self.valid, self.u, self.coded = phi, valid, None, []


def env_mask(info, space) -> np.ndarray | None:
    """``info["action_mask"]``, in the format of ``space.sample(mask=...)`` (an int8 array of the K
    values of a Discrete, a tuple of them for a MultiDiscrete, 0 / 1 / 2 for each bit of a MultiBinary
    that must be 0, must be 1 or may be either, a tuple or dict of these for a Tuple or Dict), as one
    bool vector of the valid values of each sub-action (K^1 + ... + K^n), or None where there is none."""
    mask = info.get("action_mask")
    return None if mask is None else np.concatenate(sub_action_masks(space, mask)).astype(bool)


def sub_action_masks(space, mask) -> list:
    """The valid values of each sub-action, from a mask in the format of ``space.sample(mask=...)``."""
    if isinstance(space, gym.spaces.Discrete):
        return [np.asarray(mask)]
    if isinstance(space, gym.spaces.MultiBinary):
        return [np.array([bit != 1, bit != 0]) for bit in np.ravel(mask)]
    if isinstance(space, gym.spaces.MultiDiscrete):  # nested tuples where nvec has several axes
        return [np.asarray(m) for m in mask] if space.nvec.ndim == 1 else [
            m for row, part in zip(mask, space.nvec) for m in sub_action_masks(gym.spaces.MultiDiscrete(part), row)]
    masks = [mask[key] for key in space.spaces] if isinstance(space, gym.spaces.Dict) else mask
    return [m for part, part_mask in zip(parts(space), masks) for m in sub_action_masks(part, part_mask)]


def joint_mask(masks):
    """Valid joint actions from per-sub-action masks: ``a`` is valid when every ``a^k`` is.

    ``masks``: n tensors (B, K^k) bool. Returns (B, prod K^k) bool, in :func:`flat_index` order.
    """
    joint = masks[0]
    for mask_k in masks[1:]:
        joint = (joint[:, :, None] & mask_k[:, None, :]).flatten(1)  # (B, K^1...K^k)
    return joint


def masked(q, valid):
    """``q`` where ``valid`` allows, -inf elsewhere (None: every action is valid). ``valid`` may be
    wider than ``q`` (the padding of heads with fewer than max K outputs): its first columns count."""
    return q if valid is None else q.masked_fill(~valid[..., : q.shape[-1]], -math.inf)


# ---------------------------------------------------------------------------------------------
# The networks that run: stacked heads, the Nature CNN torsos
# ---------------------------------------------------------------------------------------------


class NatureCNN(nn.Module):
    """The convolutional torso of the Nature DQN (Mnih et al. 2015): 32 filters 8×8 stride 4,
    64 4×4 stride 2, 64 3×3 stride 1, ReLU, on uint8 frames scaled to [0, 1].
    (B, C, 84, 84) uint8 -> (copies, B, 3136).

    ``copies`` independent torsos (one per sub-action, as the paper's Atari networks, §V-C) run
    as one grouped convolution per layer, for the reason :class:`QNetworks` stacks its weights:
    group g sees all C frames with filters of its own, which is exactly a separate CNN (tested);
    PyTorch's default initialisation of a grouped convolution is that of each group alone.
    """

    def __init__(self, frames_shape, copies=1):
        super().__init__()
        channels = frames_shape[0]
        self.copies = copies
        self.convs = nn.ModuleList([
            nn.Conv2d(channels * copies, 32 * copies, 8, stride=4, groups=copies),
            nn.Conv2d(32 * copies, 64 * copies, 4, stride=2, groups=copies),
            nn.Conv2d(64 * copies, 64 * copies, 3, stride=1, groups=copies),
        ])
        with torch.no_grad():
            self.features = self(torch.zeros((1, *frames_shape), dtype=torch.uint8)).shape[-1]

    def forward(self, frames):
        x = frames.float() / 255.0  # (B, C, H, W) in [0, 1]
        if self.copies > 1:
            x = x.repeat(1, self.copies, 1, 1)  # (B, copies C, H, W): every group sees all C frames
        for conv in self.convs:
            x = torch.relu(conv(x))
        return x.reshape(x.shape[0], self.copies, -1).transpose(0, 1)  # (copies, B, 64·7·7)


class MLPTorso(nn.Module):
    """One hidden layer (ReLU) shared by all heads, for flat observations: (B, D) -> (1, B, F)."""

    def __init__(self, obs_dim, width):
        super().__init__()
        self.linear, self.features = nn.Linear(obs_dim, width), width

    def forward(self, s):
        return torch.relu(self.linear(s.float()))[None]


class QNetworks(nn.Module):
    """``Q^1, ..., Q^n`` as the agent runs them: the network interface of the reference block
    (``encode``, ``level``, and every level at once by calling it), the functions of
    :class:`ReferenceQNetworks`, in batched matmuls. Network k maps the enriched state ``u^k``
    to ``K^k`` values; DQN and Double DQN use it with n = 1 and ``K^1 = prod(K^k)``.

    A network is a torso ``φ^k`` and an MLP head (ReLU): ``Q^k(u^k) = head^k(φ^k(s), a^{1:k-1})``.
    For a flat observation the torso is the identity (the maze, the stacking task); for a
    (C, H, W) stack of frames it is the Nature CNN (:class:`NatureCNN`), one per sub-action as
    in the paper. With ``shared_torso=True`` all heads share one torso (the shared feature
    module of the paper's conclusion; same loss, fewer parameters): one Nature CNN for frames,
    or, for a flat observation, the first hidden layer (:class:`MLPTorso`). With
    ``enriched=False`` head k sees ``φ(s)`` only, never ``a^{1:k-1}`` (the ``branch`` agent).

    Why the head weights are stacked: on a CPU, small matmuls cost little next to the fixed
    cost of each torch call, so n separate MLPs are n times slower than they need be. Each
    layer holds the weights of all n heads as one (n, in, out) tensor and evaluates them with
    one batched matmul. The math is exactly that of n separate ``nn.Linear`` stacks: every
    input ``u^k`` is zero-padded to one common width (``F + K^1 + ... + K^{n-1}``, F features),
    head k's weights for the padding are zero and, fed only zeros, get zero gradients; outputs
    past ``K^k`` are padding too and read as -inf. Each head starts as PyTorch's default
    ``nn.Linear`` initialisation for its own true width. The functions are those of
    :class:`ReferenceQNetworks` (tested).
    """

    def __init__(self, obs_dim, nvec, hidden, shared_torso=False, enriched=True):
        super().__init__()
        # obs_dim: the length of a flat observation, or the (C, H, W) shape of frames
        obs_shape = (int(obs_dim),) if np.ndim(obs_dim) == 0 else tuple(int(d) for d in obs_dim)
        self.obs_shape, self.nvec, self.n = obs_shape, tuple(nvec), len(nvec)
        self.enriched = enriched
        if len(obs_shape) > 1:
            self.torso = NatureCNN(obs_shape, copies=1 if shared_torso else self.n)
        elif shared_torso:
            self.torso, hidden = MLPTorso(obs_shape[0], hidden[0]), hidden[1:]
        else:
            self.torso = None  # φ(s) = s
        self.features = obs_shape[0] if self.torso is None else self.torso.features
        # the one-hot code of a^k starts at offsets[k]; without enrichment there are no codes
        self.offsets = [self.features + (sum(self.nvec[:k]) if enriched else 0) for k in range(self.n)]
        self.width = self.offsets[-1]  # φ(s) and the one-hot codes of a^1..a^{n-1}
        widths = [self.width, *hidden, max(self.nvec)]
        self.weights, self.biases = nn.ParameterList(), nn.ParameterList()
        for layer, (w_in, w_out) in enumerate(zip(widths[:-1], widths[1:])):
            weight, bias = torch.zeros(self.n, w_in, w_out), torch.zeros(self.n, 1, w_out)
            for k in range(self.n):
                true_in = self.offsets[k] if layer == 0 else w_in  # u^k is this wide
                true_out = self.nvec[k] if layer == len(widths) - 2 else w_out
                linear = nn.Linear(true_in, true_out)
                weight[k, :true_in, :true_out] = linear.weight.detach().T
                bias[k, 0, :true_out] = linear.bias.detach()
            self.weights.append(nn.Parameter(weight))
            self.biases.append(nn.Parameter(bias))
        code_mask = torch.zeros(self.n, self.width - self.features)  # row k: the codes that u^k holds
        valid = torch.zeros(self.n, max(self.nvec), dtype=torch.bool)  # row k: the K^k outputs
        for k in range(self.n):
            code_mask[k, : self.offsets[k] - self.features] = 1.0
            valid[k, : self.nvec[k]] = True
        self.register_buffer("code_offsets", torch.tensor(self.offsets[:-1]) - self.features, persistent=False)
        self.register_buffer("code_mask", code_mask)
        self.register_buffer("valid", valid)
        self.padded = min(self.nvec) < max(self.nvec)  # a head with fewer outputs than the widest

    def layers(self):
        """The (weight, bias) of each layer, every head's stacked."""
        return list(zip(self.weights, self.biases))

    def encode(self, s) -> Features:
        """``φ^k(s)`` of every level and the valid actions of a :class:`Masked` state."""
        s, valid = (s.s, s.valid) if isinstance(s, Masked) else (s, None)
        phi = s.float()[None] if self.torso is None else self.torso(s)  # (1 or n, B, F)
        return Features(phi.expand(self.n, -1, -1), valid)  # a view, not n copies, where φ is shared

    def enrich(self, phi, a):
        """``u^k = (φ^k(s), a^1, ..., a^{k-1})`` for every k at once, zero-padded to one width:
        :func:`enrich` of each level, stacked. ``phi``: (n, B, F); ``a``: (B, n). Returns (n, B, width)."""
        if not self.enriched:
            return phi  # u^k = φ(s)
        codes = torch.zeros((phi.shape[1], self.width - self.features), dtype=phi.dtype, device=phi.device)
        codes.scatter_(1, a[:, :-1] + self.code_offsets, 1.0)  # (B, codes): a^{1:n-1}
        codes = codes[None] * self.code_mask[:, None, :]  # (n, B, codes): u^k keeps a^{1:k-1} only
        return torch.cat([phi, codes], dim=-1)

    def forward(self, s, a):
        """``Q^k(u^k, ·)`` of every level at once, u^k from ``a``'s own sub-actions: one batched
        matmul a layer. (B, *obs_shape) or :class:`Masked`, (B, n) -> (n, B, max K), -inf past K^k."""
        features = self.encode(s)
        valid = features.valid
        h, layers = self.enrich(features.phi, a), self.layers()
        for layer, (weight, bias) in enumerate(layers):
            h = torch.baddbmm(bias, h, weight)  # (n, B, out): n matmuls in one call
            if layer < len(layers) - 1:
                h = torch.relu(h)
        # the padding past K^k, where there is some: a pass over every output costs a large flat head
        h = h.masked_fill(~self.valid[:, None, :], -math.inf) if self.padded else h
        return masked(h, valid)

    def allowed(self, k, features: Features):
        """The valid actions of head k+1: (B, K^{k+1}) bool, all of them but where a mask forbids some."""
        if features.valid is None:
            return torch.ones((features.phi.shape[1], self.nvec[k]), dtype=torch.bool, device=features.phi.device)
        return features.valid[k, :, : self.nvec[k]]

    def level(self, k, features: Features, a):
        """``Q^{k+1}(u^{k+1}, ·)`` of one head, for the chains: (B, K^{k+1}). ``features``: what
        :meth:`encode` gave; ``a``: the sub-actions a^1..a^k chosen so far, each (B,). A chain
        calls the levels in turn, each with one sub-action more: ``features.u`` keeps the enriched
        state between the calls, and each call writes only the codes it has not seen."""
        f = features
        if f.u is None or len(f.coded) > k or any(seen is not a_i for seen, a_i in zip(f.coded, a)):  # a new chain
            f.u, f.coded = torch.zeros((f.phi.shape[1], self.width), dtype=f.phi.dtype, device=f.phi.device), []
            f.u[:, : self.features] = f.phi[k]
        elif f.phi.stride(0):  # φ^k of a torso per head (the CNNs); a shared one is in u already
            f.u[:, : self.features] = f.phi[k]
        for i in range(len(f.coded), k):
            if self.enriched:
                f.u.scatter_(1, (self.offsets[i] + a[i])[:, None], 1.0)  # u^{i+2} = (u^{i+1}, a^{i+1})
            f.coded.append(a[i])
        h = f.u
        *hidden, (weight, bias) = self.head(k)
        for hidden_weight, hidden_bias in hidden:
            h = torch.relu(torch.addmm(hidden_bias, h, hidden_weight))  # (B, out)
        h = torch.addmm(bias, h, weight)
        return masked(h[:, : self.nvec[k]], None if f.valid is None else f.valid[k])

    def head(self, k):
        """The (weight, bias) of each layer of head k: views into the stacked parameters."""
        return [(weight[k], bias[k]) for weight, bias in self.layers()]


# ---------------------------------------------------------------------------------------------
# The agent: MAN, DQN, Double DQN and branch, running the reference block on the stacked networks
# ---------------------------------------------------------------------------------------------


class Agent:
    """MAN, DQN, Double DQN and Action Branching as one agent, made from a :class:`Config`: they
    differ in the networks' heads and in the rule of :func:`reference_targets`, nowhere else.

    - ``man``: n heads, ``Q^k`` over ``u^k`` with ``K^k`` outputs; the target of ``config.target``;
    - ``dqn``, ``ddqn``: one head over the ``prod(K^k)`` joint actions (:func:`flat_index`);
    - ``branch``: n heads over ``φ(s)`` alone, on a shared torso (BDQ without its dueling head).

    The networks are :class:`QNetworks`. ``act`` is ε-greedy with ``self.epsilon``, which the loop
    schedules: per sub-action (Algorithm 1), or with ``config.explore = "joint"`` the whole action
    random or the whole greedy chain. Where the env gives action masks, every choice and every
    max of the targets runs over the valid actions only (:class:`Masked`).

    ``observations``: the env's observation space, or the length of a flat observation, or the
    (C, H, W) shape of a stack of frames (:class:`Observations`). ``actions``: the env's action
    space (:func:`sub_actions`), or K^1..K^n of a MultiDiscrete one. ``act`` takes and gives what
    the networks count in (an observation as :class:`Observations` stores it, sub-actions from 0);
    ``play`` takes and gives the env's own values.
    """

    def __init__(self, observations, actions, config: Config | None = None):
        self.config = config = Config() if config is None else config
        config.validate()
        self.kind = config.agent
        self.factored = self.kind in ("man", "branch")  # a head per sub-action, not one flat head
        if not isinstance(observations, gym.spaces.Space):
            shape = (int(observations),) if np.ndim(observations) == 0 else tuple(int(d) for d in observations)
            observations = (gym.spaces.Box(0, 255, shape, np.uint8) if len(shape) == 3
                            else gym.spaces.Box(-np.inf, np.inf, shape, np.float32))
        self.observations = Observations(observations)
        self.action_space = actions if isinstance(actions, gym.spaces.Space) else gym.spaces.MultiDiscrete(actions)
        self.env_nvec = sub_actions(self.action_space)
        self.nvec = self.env_nvec if self.factored else (math.prod(self.env_nvec),)
        self.n = len(self.nvec)
        self.device = torch.device(resolve_device(config.device))
        branch, self.reference = self.kind == "branch", config.networks == "reference"
        if self.reference and (branch or self.observations.pictures):
            raise ValueError(f"--networks reference: the reference block's networks take MAN, DQN and Double DQN on "
                             f"flat observations, not {'branch' if branch else 'pictures'}; --networks stacked does")
        shape = self.observations.network_shape

        def networks(hidden):
            return (ReferenceQNetworks(shape[0], self.nvec, hidden, config.shared_torso) if self.reference
                    else QNetworks(shape, self.nvec, hidden, config.shared_torso or branch, enriched=not branch))

        with torch.random.fork_rng(devices=[]):  # the one seeding point of the weights
            check_networks(networks, config.hidden, memory_bytes(self.device), None if self.factored else self.nvec[0])
            torch.manual_seed(config.seed)
            self.q_online = networks(config.hidden).to(self.device)
        self.q_target = copy.deepcopy(self.q_online).requires_grad_(False)
        # the stacked networks': fused Adam, one kernel for all parameters; the reference ones': the lesson's Adam
        self.optimizer = torch.optim.Adam(self.q_online.parameters(), lr=config.lr, eps=config.adam_eps,
                                          fused=not self.reference)
        self.adam_state = None  # Adam's state, as the kernel takes it (adam_step)
        self.rng = np.random.default_rng(config.seed)  # exploration
        self.epsilon, self.updates = 1.0, 0
        # the rule of reference_targets: MAN's reading, or the baseline's own
        self.target = config.target if self.kind == "man" else self.kind
        self.loss = functools.partial(reference_loss, self.q_online, self.q_target, gamma=config.gamma,
                                      target=self.target, loss=config.loss)
        if config.compile:  # the loss and so its backward through torch.compile; CUDA graphs on a GPU
            self.loss = torch.compile(self.loss, mode="reduce-overhead" if self.device.type == "cuda" else None)

    def state(self, s, mask=None):
        """A batch of stored observations as the networks read it (:meth:`Observations.features`): a
        tensor, or :class:`Masked` with the valid actions where the env gives a mask of sub-actions
        (B, K^1 + ... + K^n)."""
        s = self.observations.features(torch.as_tensor(s, device=self.device))
        return s if mask is None else Masked(s, self.valid(torch.as_tensor(mask, device=self.device)))

    @torch.no_grad()
    def act(self, obs, explore=True, mask=None) -> np.ndarray:
        """The sub-actions a^1..a^n, each from 0 (whatever the head), at one observation as
        :class:`Observations` stores it: the greedy chain, or the ε-greedy one. ``mask``: the valid
        sub-actions, :func:`env_mask` of the env's info."""
        s = self.state(np.asarray(obs)[None], None if mask is None else np.asarray(mask)[None])
        if not explore:
            a = greedy_chain(self.q_online, s)[0].cpu().numpy()
        else:
            epsilon = self.epsilon
            if self.config.explore == "joint":  # one draw: every sub-action random, or none
                epsilon = float(self.rng.random() < self.epsilon)
            a = epsilon_greedy_chain(self.q_online, s, epsilon, self.rng)
        return a if self.factored else split_index(int(a[0]), self.env_nvec)

    def play(self, obs, mask=None):
        """The greedy action at the env's own observation, in the env's own values (:func:`env_action`):
        what ``env.step`` takes, as :func:`evaluate` and ``man eval`` play it."""
        return env_action(self.action_space, self.act(self.observations(obs), explore=False, mask=mask))

    def targets(self, s, a, r, s_next, terminated, mask=None, mask_next=None):
        """``y^k`` of every level (:func:`reference_targets`), ``a`` the head's actions (flat for DQN)."""
        return reference_targets(self.q_online, self.q_target, self.state(s, mask), a, r, self.state(s_next, mask_next),
                                 terminated, self.config.gamma, self.target)

    def update(self, batch: Batch) -> float:
        """One gradient step on the loss of Eq. (8) (:func:`reference_loss`), then the target
        networks' update (:func:`update_target`); returns the loss."""
        s, a_env, r, s_next, terminated, mask, mask_next = (
            None if x is None else torch.as_tensor(x, device=self.device) for x in batch)
        a = a_env if self.factored else flat_index(a_env, self.env_nvec)[:, None]  # (B, n)
        loss = self.loss(self.state(s, mask), a, r, self.state(s_next, mask_next), terminated)
        for p in self.optimizer.param_groups[0]["params"]:
            p.grad = None
        loss.backward()
        if self.reference:
            self.optimizer.step()
        else:
            self.adam_step()
        self.updates += 1
        update_target(self.q_target, self.q_online, self.updates, self.config.tau, self.config.target_update_every)
        return loss.item()

    # -- private torch API, kept where it pays: without it a maze run takes 1.3 times as long (docs/speed.md)
    def adam_step(self):
        """The optimizer's step as torch.optim.Adam(fused=True) takes it, the same kernel on the same
        state, without the bookkeeping around it. The first step, and the first after a load, goes
        through the optimizer, which makes the state."""
        if self.adam_state is None:
            self.optimizer.step()
            group = self.optimizer.param_groups[0]
            state = [self.optimizer.state[p] for p in group["params"]]
            self.adam_state = (group["params"], [s["exp_avg"] for s in state], [s["exp_avg_sq"] for s in state],
                               [s["step"] for s in state], group)
            return
        params, exp_avgs, exp_avg_sqs, steps, group = self.adam_state
        torch._foreach_add_(steps, 1)
        torch._fused_adam_(params, [p.grad for p in params], exp_avgs, exp_avg_sqs, [], steps, amsgrad=False,
                           lr=group["lr"], beta1=group["betas"][0], beta2=group["betas"][1], weight_decay=0.0,
                           eps=group["eps"], maximize=False, grad_scale=None, found_inf=None)

    def valid(self, mask):
        """The valid outputs of each head from the env's mask of sub-actions (see :class:`Batch`):
        (B, K^1 + ... + K^n) bool -> (n, B, max K) bool."""
        per_sub_action = torch.split(mask, self.env_nvec, dim=-1)  # n x (B, K^k)
        heads = per_sub_action if self.factored else [joint_mask(per_sub_action)]
        valid = torch.zeros((self.n, mask.shape[0], max(self.nvec)), dtype=torch.bool, device=mask.device)
        for k, valid_k in enumerate(heads):
            valid[k, :, : valid_k.shape[-1]] = valid_k
        return valid

    def state_dict(self):
        """The weights: what ``model.pt`` holds."""
        return {"online": self.q_online.state_dict(), "target": self.q_target.state_dict()}

    def training_state(self) -> dict:
        """The weights and everything else that learning changes: optimiser, RNG, counters."""
        return {**self.state_dict(), "optimizer": self.optimizer.state_dict(),
                "rng": self.rng.bit_generator.state, "updates": self.updates, "epsilon": self.epsilon}

    def load_training_state(self, state):
        self.load_state_dict(state)
        self.optimizer.load_state_dict(state["optimizer"])
        self.adam_state = None  # the loaded tensors are others
        self.rng.bit_generator.state = state["rng"]
        self.updates, self.epsilon = state["updates"], state["epsilon"]

    def load_state_dict(self, state):
        self.q_online.load_state_dict(state["online"])
        self.q_target.load_state_dict(state["target"])


# ---------------------------------------------------------------------------------------------
# The replay buffer and the training loop
# ---------------------------------------------------------------------------------------------


class Batch(NamedTuple):
    """A minibatch of transitions ``(s, a, r, s', D)`` (Algorithm 1, line "Store"), and the
    action masks of s and s' where the env has them (``info["action_mask"]``)."""

    s: np.ndarray  # (B, *obs_shape): float32, or uint8 pictures (Observations)
    a: np.ndarray  # (B, n) int64: the sub-actions a^1..a^n
    r: np.ndarray  # (B,) float32
    s_next: np.ndarray  # (B, *obs_shape)
    terminated: np.ndarray  # (B,) float32: 1 where s' is terminal (not merely truncated)
    mask: np.ndarray | None = None  # (B, K^1 + ... + K^n) bool: the valid sub-actions at s
    mask_next: np.ndarray | None = None  # the same at s'


class ReplayBuffer:
    """Uniform experience replay (Section III-A) in preallocated numpy arrays.

    ``obs_dim``: the length of a flat observation, or the shape of one (:class:`Observations`),
    stored as ``dtype``. ``mask_dim > 0`` also keeps the action masks of s and s' (K^1 + ... + K^n
    bools each), so that the greedy max of a target runs over the actions that were valid at s'.
    """

    def __init__(self, capacity, obs_dim, n, mask_dim=0, dtype=np.float32):
        self.fields = ["s", "a", "r", "s_next", "terminated"] + (["mask", "mask_next"] if mask_dim else [])
        obs_shape = (int(obs_dim),) if np.ndim(obs_dim) == 0 else tuple(obs_dim)
        self.s = np.zeros((capacity, *obs_shape), dtype)
        self.a = np.zeros((capacity, n), np.int64)
        self.r = np.zeros(capacity, np.float32)
        self.s_next = np.zeros((capacity, *obs_shape), dtype)
        self.terminated = np.zeros(capacity, np.float32)
        if mask_dim:
            self.mask = np.zeros((capacity, mask_dim), bool)
            self.mask_next = np.zeros((capacity, mask_dim), bool)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, s, a, r, s_next, terminated, mask=None, mask_next=None):
        i = self.pos
        shape = self.s.shape[1:]
        self.s[i], self.a[i], self.r[i], self.s_next[i], self.terminated[i] = (
            np.reshape(s, shape), a, r, np.reshape(s_next, shape), terminated)
        if "mask" in self.fields:
            self.mask[i] = mask
            # a terminal s' may have no valid action at all (the stacking pool is empty); its
            # value is multiplied by 1 - D = 0 anyway, so store it as all-valid to keep max finite
            self.mask_next[i] = True if terminated else mask_next
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size, rng) -> Batch:
        i = rng.integers(self.size, size=batch_size)
        return Batch(*(getattr(self, name)[i] for name in self.fields))

    def state_dict(self) -> dict:
        """The stored transitions (as tensors) and the write position."""
        return {"pos": self.pos, "size": self.size,
                **{name: torch.from_numpy(getattr(self, name)[: self.size].copy()) for name in self.fields}}

    def load_state_dict(self, state):
        if state["size"] > self.capacity:
            raise ValueError(f"the checkpoint holds {state['size']} transitions, the buffer only {self.capacity}")
        for name in self.fields:
            getattr(self, name)[: state["size"]] = state[name].numpy()
        self.pos, self.size = state["pos"], state["size"]


class Trainer:
    """The one training loop for every agent (Algorithm 1): act, store, sample, update, each decision
    the reference block's (:func:`epsilon_at`, :func:`env_step`, :func:`update_due`), with what a run
    needs around them: the replay arrays, masks, events, checkpoints, evaluations, the NaN guard.

    ``callback(event)`` receives an :class:`Episode` after every training episode, an
    :class:`Evaluation` after every evaluation (the last one at the end of the run) and
    a :class:`Checkpoint` every ``config.checkpoint_every`` steps. ``state_dict()`` and
    ``load_state_dict()`` save and restore all of a run, so that a resumed run continues
    exactly as the uninterrupted one would (same episodes, same weights).
    """

    def __init__(self, env, config: Config, eval_env=None):
        config.validate()
        self.env, self.config = env, config
        self.eval_env = eval_env if eval_env is not None else copy.deepcopy(env)
        self.agent = make_agent(env, config)
        self.observe = self.agent.observations  # the env's observations as the replay stores them
        obs, info = env.reset(seed=config.seed)
        self.obs = self.observe(obs)  # the episode under way
        self.mask = env_mask(info, env.action_space)  # the valid sub-actions at self.obs; None: every one is
        if self.mask is not None and self.agent.reference:
            raise ValueError("--networks reference: the reference block's networks take no action masks, and this "
                             "env gives them (info['action_mask']); --networks stacked does")
        # the replay holds at most the run's steps, which is what takes memory (np.zeros is lazy); a
        # --buffer-size far past the machine may still be refused outright as it is made
        masked, stored = self.mask is not None, min(config.buffer_size, config.steps)
        check_replay(stored, self.observe, self.agent.env_nvec, masked, memory_bytes())
        try:
            self.buffer = make_buffer(config.buffer_size, self.observe, self.agent.env_nvec, masked)
        except MemoryError:
            raise ValueError(f"this machine cannot reserve a replay of --buffer-size {config.buffer_size:,}; "
                             f"--buffer-size {stored:,} holds every step of the run") from None
        self.rng = np.random.default_rng(config.seed + 1)  # replay sampling
        self.step = self.episode = 0
        self.episode_return, self.episode_length = 0.0, 0
        self.last_loss = math.nan

    def run(self, callback: Callable | None = None, stop: Callable | None = None) -> Evaluation | None:
        """Train until ``config.steps`` environment steps; returns the final evaluation.

        ``stop()`` is asked before every step; when it says True the run returns None at once,
        between two steps, and can go on later from ``state_dict()``. Raises :class:`Diverged`
        when the loss stops being finite.
        """
        c, agent, emit = self.config, self.agent, callback or (lambda event: None)
        while self.step < c.steps:
            if stop is not None and stop():
                return None
            agent.epsilon = epsilon_at(self.step, c.learning_starts, c.eps_start, c.eps_end, c.eps_decay_steps)
            a = agent.act(self.obs, mask=self.mask)
            obs_next, reward, terminated, done, info = env_step(self.env, a)
            obs_next, mask_next = self.observe(obs_next), env_mask(info, self.env.action_space)
            self.buffer.add(self.obs, a, reward, obs_next, terminated, self.mask, mask_next)
            self.step += 1
            self.episode_return += float(reward)
            self.episode_length += 1
            if update_due(self.step, c.learning_starts, c.train_every):
                self.last_loss = agent.update(self.buffer.sample(c.batch_size, self.rng))
                if not math.isfinite(self.last_loss):
                    raise Diverged(f"the loss became {self.last_loss} at step {self.step}")
            self.obs, self.mask = obs_next, mask_next
            if done:
                self.episode += 1
                emit(Episode(self.step, self.episode, self.episode_return, self.episode_length,
                             success(info), dict(info.get("episode_metrics", {}))))
                obs, info = self.env.reset()
                self.obs, self.mask = self.observe(obs), env_mask(info, self.env.action_space)
                self.episode_return, self.episode_length = 0.0, 0
            if c.eval_every and self.step % c.eval_every == 0 and self.step < c.steps:
                emit(self.evaluate())
            if c.checkpoint_every and self.step % c.checkpoint_every == 0:
                emit(Checkpoint(self.step))
        final = self.evaluate()
        emit(final)
        return final

    def evaluate(self, episodes: int | None = None) -> Evaluation:
        c = self.config
        return evaluate(self.agent, self.eval_env, episodes or c.eval_episodes, c.eval_seed, c.eval_epsilon, self.step,
                        min_steps=c.eval_steps)

    def state_dict(self) -> dict:
        """All of the run, as tensors and plain values (``torch.load(weights_only=True)`` reads
        it): the agent's training state, the replay buffer, the counters, the episode under way,
        every RNG, and the training env itself, pickled (its position and its RNG). The
        evaluation env needs nothing: every evaluation reseeds it."""
        try:
            env = pickle.dumps(self.env)
        except Exception as error:
            raise ValueError(f"this env cannot be saved in a checkpoint (pickle: {error})") from error
        return {
            "format": CHECKPOINT_FORMAT,
            "env_id": getattr(self.env.spec, "id", None),
            "step": self.step, "episode": self.episode,
            "obs": torch.as_tensor(np.asarray(self.obs)),
            "mask": None if self.mask is None else torch.from_numpy(self.mask),
            "episode_return": self.episode_return, "episode_length": self.episode_length,
            "agent": self.agent.training_state(),
            "buffer": self.buffer.state_dict(),
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "env": torch.frombuffer(bytearray(env), dtype=torch.uint8),
        }

    def load_state_dict(self, state: dict):
        """Continue from ``state_dict()``; raises ValueError if it is not one of this format."""
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint format {state.get('format')!r}, this man reads format {CHECKPOINT_FORMAT}")
        self.agent.load_training_state(state["agent"])
        self.buffer.load_state_dict(state["buffer"])
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.env = pickle.loads(state["env"].numpy().tobytes())  # a checkpoint is trusted input
        self.step, self.episode = state["step"], state["episode"]
        self.obs = state["obs"].numpy()
        self.mask = None if state["mask"] is None else state["mask"].numpy()
        self.episode_return, self.episode_length = state["episode_return"], state["episode_length"]


# ---------------------------------------------------------------------------------------------
# The frame replay buffer and memory
# ---------------------------------------------------------------------------------------------


class FrameReplayBuffer:
    """Uniform experience replay for frame-stack observations that stores each frame once.

    The interface of :class:`ReplayBuffer`, for observations that are stacks of the last k
    frames (``obs_shape = (k, H, W)``, uint8). Stored as stacks, one 1M-transition Atari
    replay (Section V-C) would take 56 GB, the same frames 8 times over (4 in each stack, in
    both s and s'). Here every transition stores one new frame, the newest one of s', and the
    *frame numbers* (a running count of the frames written) that make up s; s' is s without
    its oldest frame plus the new one. Frames live in a ring of ``capacity + k`` slots,
    frame number f in slot ``f mod (capacity + k)``.

    A new episode (or any ``s`` that is not the previous ``s'``) is found by comparing ``s``
    with the previous ``s'``, content not identity: a resumed run hands in a copy. Then s's
    frames are written too, a frame equal to the one before it once only (the reset padding
    of ``FrameStackObservation``, which repeats the first frame, costs one frame). So every
    stack read back is exactly the one the env gave, frame for frame, and never mixes two
    episodes; the frame numbers of consecutive transitions just do not chain there.

    The frame ring wraps around: a transition whose oldest frame has been overwritten can no
    longer be read back and leaves the sampleable set. The sampleable transitions are always
    the newest ``size`` ones; each episode start held in the buffer costs one slot of the
    ring (with reset padding), so a full buffer holds ``capacity`` less about one transition
    per episode it spans (under 1% for Atari lives of 100 steps and more).
    """

    def __init__(self, capacity, obs_shape=(4, 84, 84), n=2):
        if int(capacity) < 1:
            raise ValueError(f"capacity must be at least 1, not {capacity}")
        self.k, *frame_shape = (int(d) for d in obs_shape)
        self.capacity = int(capacity)
        # np.zeros is lazy on Linux: untouched pages of a 1M-transition buffer take no memory
        self.frames = np.zeros((self.capacity + self.k, *frame_shape), np.uint8)
        self.s_frames = np.zeros((self.capacity, self.k), np.int64)  # frame numbers of s, oldest first
        self.next_frame = np.zeros(self.capacity, np.int64)  # frame number of the newest frame of s'
        self.a = np.zeros((self.capacity, n), np.int64)
        self.r = np.zeros(self.capacity, np.float32)
        self.terminated = np.zeros(self.capacity, np.float32)
        self.added = self.frames_added = self.size = 0  # transitions and frames written, sampleable
        self.last = None  # frame numbers of the previous s'

    ARRAYS = ("frames", "s_frames", "next_frame", "a", "r", "terminated")

    @property
    def pos(self):
        """Where the next transition goes."""
        return self.added % self.capacity

    def stacks(self, numbers):
        """The frames of frame numbers ``numbers``: (..., k) -> (..., k, H, W)."""
        return self.frames[numbers % len(self.frames)]

    def _write(self, frame) -> int:
        self.frames[self.frames_added % len(self.frames)] = frame
        self.frames_added += 1
        return self.frames_added - 1

    def _write_stack(self, stack) -> np.ndarray:
        numbers = [self._write(stack[0])]
        for j in range(1, self.k):
            same = np.array_equal(stack[j], stack[j - 1])  # reset padding: one frame, repeated
            numbers.append(numbers[-1] if same else self._write(stack[j]))
        return np.array(numbers)

    def add(self, s, a, r, s_next, terminated, mask=None, mask_next=None):
        if mask is not None or mask_next is not None:
            raise ValueError("action masks are not supported with frame observations")
        s, s_next = np.asarray(s), np.asarray(s_next)
        if not np.array_equal(s_next[:-1], s[1:]):
            raise ValueError("s_next must be s shifted by one frame, as a frame stack gives it")
        if self.last is not None and np.array_equal(s, self.stacks(self.last)):
            s_numbers = self.last  # s is the previous s': its frames are stored already
        else:  # a new episode
            s_numbers = self._write_stack(s)
        next_number = self._write(s_next[-1])
        i = self.pos
        self.s_frames[i], self.next_frame[i], self.a[i], self.r[i], self.terminated[i] = (
            s_numbers, next_number, a, r, terminated)
        self.last = np.append(s_numbers[1:], next_number)
        self.added += 1
        self.size = min(self.size + 1, self.capacity)
        # the oldest transitions whose oldest frame the ring has overwritten leave the sample;
        # the newest always stays (it needs k + 1 frames at most, the ring has capacity + k)
        oldest_kept = self.frames_added - len(self.frames)
        while self.s_frames[(self.pos - self.size) % self.capacity, 0] < oldest_kept:
            self.size -= 1

    def sample(self, batch_size, rng) -> Batch:
        age = rng.integers(self.size, size=batch_size)  # 0 = the newest transition
        i = (self.pos - 1 - age) % self.capacity
        s_numbers = self.s_frames[i]  # (B, k)
        next_numbers = np.concatenate([s_numbers[:, 1:], self.next_frame[i, None]], axis=1)  # (B, k)
        return Batch(self.stacks(s_numbers), self.a[i], self.r[i], self.stacks(next_numbers),
                     self.terminated[i])

    def state_dict(self) -> dict:
        """The filled part of the buffer: tensors and ints (``load_state_dict`` reads it).

        The tensors share memory with the buffer, as in torch's ``state_dict``: a copy of a
        full 1M-transition buffer would be another 7 GB. Save them before the next ``add``.
        """
        stored = min(self.added, self.capacity)
        state = {name: torch.from_numpy(getattr(self, name)[:stored]) for name in self.ARRAYS if name != "frames"}
        state["frames"] = torch.from_numpy(self.frames[: min(self.frames_added, len(self.frames))])
        last = np.full(self.k, -1, np.int64) if self.last is None else self.last.copy()
        return {**state, "capacity": self.capacity, "added": self.added, "frames_added": self.frames_added,
                "size": self.size, "last": torch.from_numpy(last)}

    def load_state_dict(self, state: dict):
        if state["capacity"] != self.capacity:
            raise ValueError(f"the saved buffer has capacity {state['capacity']}, this one {self.capacity}")
        for name in self.ARRAYS:
            array, saved = getattr(self, name), state[name].numpy()
            if saved.shape[1:] != array.shape[1:]:
                raise ValueError(f"the saved {name} are {saved.shape[1:]}, this buffer's {array.shape[1:]}")
            array[: len(saved)] = saved
        self.added, self.frames_added, self.size = int(state["added"]), int(state["frames_added"]), int(state["size"])
        last = state["last"].numpy()
        self.last = None if last[0] < 0 else last.copy()


def make_buffer(capacity, observations, nvec, masked) -> "ReplayBuffer | FrameReplayBuffer":
    """The replay buffer for these spaces (:class:`Observations`, K^1..K^n): a stack of frames stores
    each frame once (:class:`FrameReplayBuffer`)."""
    if not observations.frames:
        return ReplayBuffer(capacity, observations.shape, len(nvec), sum(nvec) if masked else 0, observations.dtype)
    if masked:
        raise ValueError("action masks are not supported with frame observations")
    return FrameReplayBuffer(capacity, observations.shape, len(nvec))


def buffer_bytes(buffer) -> int:
    """The memory a replay buffer takes once full: the sizes of its arrays. ``np.zeros``
    allocates lazily, so a buffer just made takes none of it yet."""
    return sum(array.nbytes for array in vars(buffer).values() if isinstance(array, np.ndarray))


def replay_bytes(transitions, observations, nvec, masked) -> int:
    """The memory that a replay buffer of ``transitions`` (:func:`make_buffer`) takes once full,
    found without making it: its arrays grow by the same bytes with each transition of capacity."""
    one, two = (buffer_bytes(make_buffer(capacity, observations, nvec, masked)) for capacity in (1, 2))
    return one + (two - one) * (int(transitions) - 1)


def memory_bytes(device="cpu") -> int | None:
    """The memory available to a run on ``device``: the GPU's free memory, or the RAM that the
    system can give (Linux's MemAvailable: free, and the caches it can drop); None where unknown."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.mem_get_info(device)[0]
    try:
        with open("/proc/meminfo") as f:
            return next(int(line.split()[1]) * 1024 for line in f if line.startswith("MemAvailable:"))
    except (OSError, StopIteration):
        try:
            return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_AVPHYS_PAGES")
        except (AttributeError, ValueError, OSError):
            return None


def gigabytes(n: float) -> str:
    return f"{n / 1e9:,.1f} GB" if n >= 1e9 else f"{n / 1e6:,.0f} MB"


TRAINING_BYTES = 5 * 4  # a float32 parameter, its gradient, Adam's two moments and the target copy


def training_bytes(networks) -> int:
    """The memory that training ``networks`` takes at the least: :data:`TRAINING_BYTES` a
    parameter (a batch's activations more)."""
    return TRAINING_BYTES * sum(p.numel() for p in networks.parameters())


def check_networks(build, hidden, memory, flat):
    """Raise ValueError, before anything is allocated, if the networks ``build(hidden)`` cannot be
    trained in ``memory`` bytes (None: unknown), saying which narrower ``hidden`` would fit. Each
    try is built on torch's meta device, which allocates nothing; a flat head of ``flat`` outputs
    is first counted without building it (K^n outputs can overflow a tensor's size)."""
    if memory is None:
        return
    head = flat * (hidden[-1] + 1) if flat else 0
    if TRAINING_BYTES * head > memory:
        raise ValueError(f"the flat head would have {flat:,} outputs, {head:,} parameters: about "
                         f"{gigabytes(TRAINING_BYTES * head)} to train, more than the {gigabytes(memory)} available "
                         "on this machine; MAN and branch have a head per sub-action instead")

    def need(widths):
        with torch.device("meta"):
            return training_bytes(build(widths))

    if need(hidden) <= memory:
        return
    narrower = tuple(hidden)
    while max(narrower) > 1 and need(narrower) > memory:
        narrower = tuple((w + 1) // 2 for w in narrower)
    fits = (f"--hidden {','.join(map(str, narrower))} fits" if need(narrower) <= memory
            else "no --hidden fits; fewer sub-actions would")
    parameters = need(hidden) // TRAINING_BYTES
    raise ValueError(f"the networks would have {parameters:,} parameters: about {gigabytes(need(hidden))} to train, "
                     f"more than the {gigabytes(memory)} available on this machine; {fits}")


def check_replay(transitions, observations, nvec, masked, memory):
    """Raise ValueError, before it is made, if a replay of ``transitions`` (:func:`make_buffer`)
    does not fit in ``memory`` bytes (None: unknown), saying which --buffer-size fits."""
    need = replay_bytes(transitions, observations, nvec, masked)
    if memory is not None and need > memory:
        each = replay_bytes(2, observations, nvec, masked) - replay_bytes(1, observations, nvec, masked)
        raise ValueError(f"a replay of {transitions:,} transitions (--buffer-size, or --steps where fewer) would "
                         f"take about {gigabytes(need)}, more than the {gigabytes(memory)} available on this "
                         f"machine: --buffer-size {memory // each:,} fits")


# ---------------------------------------------------------------------------------------------
# Settings, spaces and presets
# ---------------------------------------------------------------------------------------------


ALGORITHM, RUN = "Algorithm", "Run"  # the panels of the options in man train --help


def maze_steps(dims: int) -> int:
    """The steps of ``man train maze --dims DIMS``: 60,000 up to 6-D and 30,000 more a dimension
    past it (120,000 at 8-D, 180,000 at 10-D), from the steps at which MAN's greedy success crossed
    0.9 (REPRODUCTION.md, *The maze at 8-D and 10-D*)."""
    return 60_000 + 30_000 * max(dims - 6, 0)


def setting(default, panel=ALGORITHM, at_least=None, at_most=None, above=None):
    """A :class:`Config` field: its default, the panel of its option, and its bounds (each width of
    a tuple within them), which :meth:`Config.validate` and the option's parser both check."""
    return field(default=default, metadata={"panel": panel, "at_least": at_least, "at_most": at_most, "above": above})


def bounds(metadata) -> str:
    """A field's bounds in words: "at least 1", "in [0, 1]", "in (0, 1]", "positive"."""
    low, high, above = metadata["at_least"], metadata["at_most"], metadata["above"]
    if high is not None:
        return f"in [{low}, {high}]" if above is None else f"in ({above}, {high}]"
    return f"at least {low}" if above is None else "positive"


@dataclass
class Config:
    """Every setting of a run, each declared once. Defaults follow the paper (Section V-A) except
    where noted.

    The docstring of a field is the help of its ``man train`` option (its first paragraph) and its
    row in the table of options of docs/agents.md; its :func:`setting` gives the option's panel and
    bounds."""

    agent: str = setting("man")
    """The agent: ``man``; the flat baselines ``dqn`` and ``ddqn`` (Double DQN); or ``branch``,
    MAN without the enriched state (independent heads on a shared torso)."""
    target: str = setting("paper")
    """Reading of the MAN target: ``paper`` (Algorithm 1), ``code`` (the authors' code) or
    ``chain`` (Definition 3); or ``branch``, the ``branch`` agent's target on MAN's heads, the mean
    of the greedy chain's values at s' for every level (a control) (docs/agents.md)."""
    steps: int = setting(30_000, RUN, at_least=1)
    """Environment steps (the maze: 60,000 up to 6-D, 30,000 more a dimension past it; its sparse
    reward and any other env: 30,000)."""
    hidden: tuple[int, ...] = setting((128, 128), at_least=1)
    """Hidden widths of each Q-network's head, comma-separated (Atari: 512, after the Nature CNN)."""
    networks: str = setting("stacked")
    """The networks: ``stacked`` (every head in one batched matmul a layer) or ``reference``, the
    reference block's plain ``ReferenceQNetworks`` with ``torch.optim.Adam`` as its lesson runs them,
    to print and step through (MAN, DQN and Double DQN on flat observations, without action masks)."""
    shared_torso: bool = setting(False)
    """One torso for all sub-action heads: the Nature CNN on frames, the first hidden layer on
    flat observations (``branch`` always shares)."""
    lr: float = setting(1e-4, above=0)
    """Adam learning rate."""
    adam_eps: float = setting(1e-8, above=0)
    """Adam's ε (Atari: 1.5e-4)."""
    gamma: float = setting(0.99, at_least=0, at_most=1)
    """Discount γ (the maze's 0.5 is for its shaped reward; ``--reward sparse``, stack, Atari and
    any other env: 0.99)."""
    tau: float = setting(0.005, above=0, at_most=1)
    """Soft target update θ⁻ ← τθ + (1 − τ)θ⁻ after every gradient step."""
    target_update_every: int = setting(0, at_least=0)
    """If > 0: a hard target copy every that many updates instead of the soft update."""
    batch_size: int = setting(32, at_least=1)
    """Minibatch size B."""
    buffer_size: int = setting(100_000, at_least=1)
    """Replay capacity."""
    learning_starts: int = setting(1_000, at_least=0)
    """The burn-in: steps of uniformly random (valid) actions before the first update; ε
    decays from there."""
    train_every: int = setting(1, at_least=1)
    """Environment steps per gradient update."""
    eps_start: float = setting(1.0, at_least=0, at_most=1)
    """ε when the burn-in ends and the decay begins."""
    eps_end: float = setting(0.1, at_least=0, at_most=1)
    """ε after the decay."""
    eps_decay_steps: int = setting(10_000, at_least=0)
    """Steps of the linear decay of ε, from the end of the burn-in on."""
    explore: str = setting("sub")
    """ε-greedy per sub-action (``sub``, Algorithm 1) or per joint action (``joint``: the whole
    action random or the whole greedy chain, as DQN explores)."""
    loss: str = setting("huber")
    """The TD loss: ``huber`` or ``mse`` (the paper's)."""
    eval_every: int = setting(5_000, RUN, at_least=0)
    """An evaluation every that many steps (0: only at the end)."""
    eval_episodes: int = setting(100, RUN, at_least=1)
    """Episodes per evaluation."""
    eval_steps: int = setting(0, RUN, at_least=0)
    """If > 0, each evaluation also plays whole episodes until this many steps (the locomotion
    benchmark: 5000)."""
    eval_epsilon: float = setting(0.0, RUN, at_least=0, at_most=1)
    """ε of the evaluation episodes (0: greedy; the Atari protocol: 0.05)."""
    checkpoint_every: int = setting(0, RUN, at_least=0)
    """A checkpoint every that many steps (0: only on Ctrl-C and at the end).

    In Python, a :class:`Checkpoint` event every that many steps (0: never), whose receiver
    saves ``Trainer.state_dict()``."""
    eval_seed: int = setting(1_000_000, RUN, at_least=0)
    """Evaluation episode i resets its env with seed EVAL_SEED + i: every evaluation, of every run
    and agent, sees the same episodes."""
    seed: int = setting(0, RUN, at_least=0)
    """Seeds the weights, exploration, replay sampling and the training env."""
    compile: bool = setting(False, RUN)
    """Compile the update with ``torch.compile`` (a GPU: CUDA graphs): faster after seconds to
    minutes of compiling; results equal to float rounding, not bit for bit (docs/speed.md)."""
    device: str = setting("auto", RUN)
    """``auto`` (cuda when available), ``cpu`` or ``cuda``."""

    @classmethod
    def maze(cls, dims=6, **overrides) -> "Config":
        """The settings of ``man train maze --dims DIMS``, chosen by a sweep (REPRODUCTION.md, *The
        maze defaults*), with the budget of :func:`maze_steps`. Its observation belongs to the env:
        ``man train maze`` makes ``MazeEnv(obs="relative")``."""
        return cls(**{"gamma": 0.5, "steps": maze_steps(dims), **overrides})

    @classmethod
    def paper(cls, **overrides) -> "Config":
        """The paper's maze setting (Section V-A and the authors' code: ``--preset paper``)."""
        return cls(**{"hidden": (256, 512, 256), "loss": "mse", "learning_starts": 10_000,
                      **overrides})

    @classmethod
    def stack(cls, **overrides) -> "Config":
        """Block stacking (Section V-B) as the authors train it."""
        return cls(**{"steps": 20_000, "lr": 3e-4, "eval_every": 2_000, **overrides})

    @classmethod
    def atari(cls, **overrides) -> "Config":
        """Atari (Section V-C) after van Hasselt et al. 2016 and the paper: a hard target copy every
        10k agent steps, here 2,500 updates of one every 4 steps; Huber loss, the DQN papers'
        error clipping. A checkpoint holds the replay memory, so they are few."""
        return cls(**{"steps": 10_000_000, "hidden": (512,), "lr": 6.25e-5, "adam_eps": 1.5e-4,
                      "buffer_size": 1_000_000, "learning_starts": 50_000, "train_every": 4,
                      "target_update_every": 2_500, "eps_decay_steps": 1_000_000, "eval_every": 250_000,
                      "eval_episodes": 10, "eval_epsilon": 0.05, "checkpoint_every": 250_000, **overrides})

    @classmethod
    def locomotion(cls, **overrides) -> "Config":
        """Continuous control with each action dimension discretised (``man train ENV --bins K``):
        the published BDQN settings and protocol (Tavakoli et al. 2018), with the learning rate
        and loss that a sweep chose (REPRODUCTION.md, *Beyond the paper: continuous control*)."""
        return cls(**{"steps": 300_000, "lr": 3e-4, "loss": "mse", "batch_size": 64, "buffer_size": 100_000,
                      "learning_starts": 10_000, "eps_end": 0.05, "eps_decay_steps": 50_000,
                      "target_update_every": 2_000,
                      "eval_every": 10_000, "eval_episodes": 1, "eval_steps": 5_000, "eval_epsilon": 0.001,
                      **overrides})

    def validate(self):
        """Raise ValueError naming the first setting that cannot run."""
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.name in CHOICES:
                check_choice(f.name, value)
            if f.name == "hidden" and not value:
                raise ValueError("hidden must be one or more widths, not ()")
            low, high, above = f.metadata["at_least"], f.metadata["at_most"], f.metadata["above"]
            for x in value if isinstance(value, tuple) else (value,):
                if isinstance(x, float) and not math.isfinite(x):
                    raise ValueError(f"{f.name} must be a finite number, not {x}")
                within = (low is None or x >= low) and (high is None or x <= high) and (above is None or x > above)
                if not within:
                    raise ValueError(f"{f.name} must be {bounds(f.metadata)}, not {value}")
        check_device(self.device)


def check_device(device: str):
    """Raise ValueError unless ``device`` is auto, cpu or cuda[:N] and, for cuda, torch sees it."""
    kind, colon, index = device.partition(":")
    if device not in ("auto", "cpu", "cuda") and not (kind == "cuda" and colon and index.isdigit()):
        raise ValueError(f"device must be auto, cpu or cuda[:N], not {device!r}")
    seen = torch.cuda.device_count() if kind == "cuda" and torch.cuda.is_available() else 0
    if kind == "cuda" and seen <= int(index or 0):
        raise ValueError(f"device {device} was asked for, but torch sees "
                         + ("no CUDA device" if not seen else "1 CUDA device, cuda:0" if seen == 1
                            else f"{seen} CUDA devices, cuda:0 to cuda:{seen - 1}"))


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


MIN_FRAME = 36  # the smallest height and width that the Nature CNN's three convolutions take


def observation_leaves(space, x=None):
    """The spaces (and, given an observation x, its values) that gymnasium's ``flatten`` lays out one
    after another: a Tuple's or Dict's parts in the space's own order, down to Box, Discrete,
    MultiDiscrete and MultiBinary; ValueError for any other space."""
    if isinstance(space, (gym.spaces.Tuple, gym.spaces.Dict)):
        values = [None] * len(space.spaces) if x is None else (
            [x[key] for key in space.spaces] if isinstance(space, gym.spaces.Dict) else x)
        return [leaf for part, value in zip(parts(space), values) for leaf in observation_leaves(part, value)]
    if not isinstance(space, (gym.spaces.Box, gym.spaces.Discrete, gym.spaces.MultiDiscrete, gym.spaces.MultiBinary)):
        raise ValueError(f"the observation space {space} is not one MAN reads: Box, Discrete, MultiDiscrete, "
                         "MultiBinary, or a Tuple or Dict of these")
    return [(space, x)]


class Observations:
    """How the networks read an env's observation space, decided in one place: ``obs = observations(x)``
    turns the env's observation x into what the replay stores and :meth:`Agent.act` takes, and
    :meth:`features` turns a batch of those into the networks' input.

    The rule: a Box of uint8 with three axes whose two picture axes are at least ``MIN_FRAME`` is
    pictures, for the Nature CNN as (C, H, W). Its smallest axis tells which: first, as
    ``FrameStackObservation`` gives ``(4, 84, 84)``, it is a stack of frames, stored one new frame
    a step (:class:`FrameReplayBuffer`); last, as an image env gives CarRacing's ``(96, 96, 3)``,
    it is one picture, transposed to (C, H, W) and stored whole (:class:`ReplayBuffer`).

    Any other space is a flat vector, gymnasium's ``flatten`` of the observation: a Box's entries,
    the one-hot codes of a Discrete or MultiDiscrete (their start taken off), a MultiBinary's bits,
    a Tuple's or Dict's parts one after another. The replay keeps each discrete entry as its index,
    one float32 where its code would be K, and :meth:`features` writes the codes.
    """

    def __init__(self, space):
        self.space = space
        shape = space.shape if isinstance(space, gym.spaces.Box) else ()
        channels_last = len(shape) == 3 and shape[-1] < shape[0]
        picture = shape[:2] if channels_last else shape[1:]
        self.pictures = space.dtype == np.uint8 and len(shape) == 3 and min(picture) >= MIN_FRAME
        self.frames = self.pictures and not channels_last  # a stack of frames: FrameReplayBuffer
        if self.pictures:
            self.shape = self.network_shape = (shape[-1], *picture) if channels_last else tuple(shape)
            self.dtype, self.codes = np.uint8, None
            return
        stored, widths, self.codes = 0, 0, []  # codes: (stored column, first network column of its code)
        values = []  # (stored column, network column) of each entry taken as it is
        for leaf, _ in observation_leaves(space):
            if isinstance(leaf, (gym.spaces.Discrete, gym.spaces.MultiDiscrete)):
                for K in ([leaf.n] if isinstance(leaf, gym.spaces.Discrete) else leaf.nvec.ravel()):
                    self.codes.append((stored, widths))
                    stored, widths = stored + 1, widths + int(K)
            else:
                size = math.prod(leaf.shape)
                values += [(stored + i, widths + i) for i in range(size)]
                stored, widths = stored + size, widths + size
        self.shape, self.network_shape, self.dtype = (stored,), (widths,), np.float32
        self.values = torch.tensor(values, dtype=torch.long).reshape(-1, 2).T  # (2, entries)
        self.codes = torch.tensor(self.codes, dtype=torch.long).reshape(-1, 2).T if self.codes else None

    def __call__(self, x) -> np.ndarray:
        """The env's observation x as the replay stores it: (C, H, W) uint8 pictures, or a float32 vector
        of the entries in flatten's order, each discrete one as its index (counted from 0)."""
        if self.pictures:
            x = np.asarray(x)
            return x if self.frames else x.transpose(2, 0, 1)
        if isinstance(self.space, gym.spaces.Box):
            return np.asarray(x, dtype=np.float32).reshape(-1)
        entries = [np.ravel(np.asarray(value) - getattr(leaf, "start", 0)) for leaf, value in
                   observation_leaves(self.space, x)]
        return np.concatenate(entries).astype(np.float32)

    def features(self, s):
        """A batch of stored observations as the networks read them: the discrete entries' indices
        written as one-hot codes (gymnasium's ``flatten``, in float32). (B, *shape) -> (B, *network_shape)."""
        if self.codes is None:
            return s
        values, codes = self.values.to(s.device), self.codes.to(s.device)
        x = torch.zeros((s.shape[0], *self.network_shape), dtype=torch.float32, device=s.device)
        x[:, values[1]] = s[:, values[0]].float()
        return x.scatter_(1, codes[1] + s[:, codes[0]].long(), 1.0)


def make_agent(env, config: Config) -> Agent:
    """The agent that ``config`` describes, shaped for ``env``'s spaces."""
    return Agent(env.observation_space, env.action_space, config)


# ---------------------------------------------------------------------------------------------
# Events, evaluation and train()
# ---------------------------------------------------------------------------------------------


class Episode(NamedTuple):
    """One finished training episode (a row of metrics.csv)."""

    step: int
    episode: int
    return_: float
    length: int
    success: bool | None  # None: the env does not say (no info["is_success"])
    metrics: dict  # the env's info["episode_metrics"] at the episode's end, e.g. {"height": 4.0}


class Evaluation(NamedTuple):
    """One evaluation (a row of eval.csv)."""

    step: int
    mean_return: float
    success_rate: float  # NaN where the env does not say (no info["is_success"])
    episodes: int
    metrics: dict  # mean_<name>: the mean of each info["episode_metrics"] entry over the episodes


class Checkpoint(NamedTuple):
    """A point where the run can be saved (``Config.checkpoint_every``)."""

    step: int


class Diverged(RuntimeError):
    """The loss became NaN or infinite."""


def success(info) -> bool | None:
    """Whether the episode that ``info`` ends succeeded: ``info["is_success"]``, or None
    where the env does not say (an env with no notion of success)."""
    return None if "is_success" not in info else bool(info["is_success"])


def evaluate(agent, env, episodes, seed, epsilon=0.0, step=0, episode_end=None, min_steps=0) -> Evaluation:
    """Evaluation episodes, at least ``episodes`` of them and, whole episodes, at least
    ``min_steps`` steps; episode i resets with ``seed + i``, so that every evaluation sees
    the same episodes. Greedy, or with probability ``epsilon`` a uniformly random (valid) joint
    action (the Atari protocol, ε = 0.05), drawn from ``seed`` too. Success comes from
    ``info["is_success"]`` (NaN where no episode has one); ``metrics`` holds the mean of every
    ``info["episode_metrics"]`` entry.
    ``episode_end(i, env)``, if given, is called at the end of episode i (to render it, say)."""
    rng = np.random.default_rng(seed)
    env.action_space.seed(seed)
    returns, successes, metrics = [], [], {}
    steps, i = 0, 0
    while i < episodes or steps < min_steps:
        obs, info = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            if epsilon > 0 and rng.random() < epsilon:
                a = env.action_space.sample(mask=info.get("action_mask"))
            else:
                a = agent.play(obs, mask=env_mask(info, env.action_space))
            obs, reward, terminated, truncated, info = env.step(a)
            total += float(reward)
            steps += 1
            done = terminated or truncated
        returns.append(total)
        successes.append(success(info))
        for name, value in info.get("episode_metrics", {}).items():
            metrics.setdefault(f"mean_{name}", []).append(float(value))
        if episode_end is not None:
            episode_end(i, env)
        i += 1
    said = [s for s in successes if s is not None]
    return Evaluation(step, float(np.mean(returns)), float(np.mean(said)) if said else math.nan, i,
                      {name: float(np.mean(values)) for name, values in metrics.items()})


@dataclass
class Result:
    """What :func:`train` returns."""

    agent: Agent
    final: Evaluation
    episodes: list[Episode] = field(default_factory=list)
    evaluations: list[Evaluation] = field(default_factory=list)


def train(env, agent="man", eval_env=None, callback=None, **settings) -> Result:
    """Train an agent on an env and return it with its metrics.

    ``env``: a gymnasium env, a gymnasium id, or a function that makes one (then the
    evaluation env is a second one made the same way; an env instance is deep-copied unless
    ``eval_env`` is given). ``settings``: any field of :class:`Config`.

    >>> import envs, man
    >>> result = man.train("man/Maze-v0", agent="man", steps=2_000, seed=0)  # doctest: +SKIP
    >>> result.final.success_rate  # doctest: +SKIP
    """
    if isinstance(env, str):
        env_id = env
        env = lambda: gym.make(env_id)  # noqa: E731
    if callable(env) and not isinstance(env, gym.Env):
        env, eval_env = env(), eval_env if eval_env is not None else env()
    trainer = Trainer(env, Config(agent=agent, **settings), eval_env)
    result = Result(trainer.agent, None)

    def record(event):
        if isinstance(event, Episode):
            result.episodes.append(event)
        elif isinstance(event, Evaluation):
            result.evaluations.append(event)
        if callback is not None:
            callback(event)

    result.final = trainer.run(record)
    return result

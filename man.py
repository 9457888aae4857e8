"""Multi-Action Networks (MAN) learning: the algorithm, and nothing else.

Wang, Bartsch, Barati Farimani, "MAN: Multi-Action Networks Learning" (CMU). An action of
N sub-actions, a = (a^1, ..., a^n) in A^1 x ... x A^n (Definition 1), is chosen one sub-action
after another. Sub-action k has its own value function Q^k(u^k, a^k) over the *enriched state*
u^k = (s, a^1, ..., a^{k-1}) (Definition 2), and every Q^k learns by temporal differences from
Q^j, j = 1 + (k mod n) (Eq. update_final).

The file reads from the small parts to the whole:

1. the action factorisation: the mixed-radix index that the flat baselines act in;
2. the targets, as pure functions with the paper's equations (DQN, Double DQN, MAN, chain);
3. tabular Multi-Action Q-learning (Section IV-A) and flat Q-learning;
4. the deep agent (Section IV-B, Algorithm 1): MAN, DQN and Double DQN on one code path;
5. the replay buffer, the configuration and the one training loop.

No printing, no files, no argument parsing: ``cli.py`` owns those. Equation names are the
labels of the paper's LaTeX source (``update_final``, ``q_update_final``, ...).
"""

from __future__ import annotations

import copy
import math
import pickle
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import gymnasium as gym
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

__version__ = "0.1.0"
CHECKPOINT_FORMAT = 1  # bump when Trainer.state_dict changes shape

AGENTS = ("man", "dqn", "ddqn")
TARGETS = ("paper", "code", "chain")
LOSSES = ("huber", "mse")


# ---------------------------------------------------------------------------------------------
# 1. The action factorisation (Definition 1)
# ---------------------------------------------------------------------------------------------


def flat_index(a, nvec):
    """Index of the joint action ``a = (a^1, ..., a^n)`` in the flat space ``A^1 x ... x A^n``.

    Mixed radix, first sub-action most significant: ``index = ((a^1 K^2 + a^2) K^3 + a^3) ...``.
    ``a``: (..., n) integers (numpy or torch). Returns (...) integers. DQN and Double DQN act
    in this flat space of prod(K^k) actions; :func:`split_index` is its inverse.
    """
    index = 0
    for k, K in enumerate(nvec):
        index = index * K + a[..., k]
    return index


def split_index(index, nvec):
    """Sub-actions ``(a^1, ..., a^n)`` of a flat index: the inverse of :func:`flat_index`.

    ``index``: (...) integers (numpy). Returns (..., n) integers.
    """
    index = np.asarray(index)
    digits = []
    for K in reversed(nvec):
        digits.append(index % K)
        index = index // K
    return np.stack(digits[::-1], axis=-1)


# ---------------------------------------------------------------------------------------------
# 2. The targets
# ---------------------------------------------------------------------------------------------
# Every target is a pure function of arrays. ``r`` and ``terminated`` have the batch shape
# (B,) (or () for one tabular transition); values have that shape plus one axis for the level
# k. Only ``terminated`` cuts the bootstrap: a time-limit truncation bootstraps as usual (easy
# to overlook; the authors' code treats the time limit as terminal).


def double_q(q_online, q_target):
    """Double-DQN evaluation (van Hasselt et al. 2016): ``Q(s, argmax_a Q(s, a; θ); θ⁻)``.

    The online network selects, the target network evaluates. (B, K), (B, K) -> (B,).
    """
    a_star = q_online.argmax(dim=-1, keepdim=True)  # (B, 1)
    return q_target.gather(-1, a_star).squeeze(-1)  # (B,)


def dqn_target(r, terminated, gamma, q_next_target):
    r"""DQN target (Section III-A): :math:`y^{DQN} = r + \gamma \max_{a'} Q(s', a'; \theta^-)`.

    ``q_next_target``: (B, K) target-network values at s'. Returns (B,).
    """
    return r + gamma * (1 - terminated) * q_next_target.max(dim=-1).values


def ddqn_target(r, terminated, gamma, q_next_online, q_next_target):
    r"""Double DQN target (Section III-B):
    :math:`y^{DDQN} = r + \gamma Q(s', \arg\max_{a'} Q(s', a'; \theta); \theta^-)`.

    ``q_next_online``, ``q_next_target``: (B, K) online and target values at s'. Returns (B,).
    """
    return r + gamma * (1 - terminated) * double_q(q_next_online, q_next_target)


def next_level(n):
    """``j = 1 + (k mod n)`` for k = 1..n, counted from 0: ``[1, 2, ..., n-1, 0]``."""
    return [(k + 1) % n for k in range(n)]


def man_target(r, terminated, gamma, v_next):
    r"""The MAN target of every level k at once (Eq. update_final; the loss of Section IV-B):

    .. math::
        y^k = r_t + \gamma (1 - D_t) \max_{a^j} Q^j(u^j_{t+1}, a^j), \qquad j = 1 + (k \bmod n)

    ``v_next[..., j]`` is :math:`\max_{a^j} Q^j(u^j_{t+1}, a^j)` (its Double-DQN evaluation in
    the deep agent). Which prefix :math:`a^{1:j-1}_{t+1}` stands in :math:`u^j_{t+1}` is what
    separates the ``paper`` reading (the greedy chain at s_{t+1}, Algorithm 1) from the
    ``code`` reading (the transition's own :math:`a^{1:j-1}_t`); the caller makes that choice.
    ``v_next``: (..., n). Returns y: (..., n).
    """
    j = next_level(v_next.shape[-1])
    # r_t + γ (1 − D_t) V^j(u^j_{t+1}), one column per level k
    return r[..., None] + gamma * (1 - terminated[..., None]) * v_next[..., j]


def chain_target(r, terminated, gamma, v_now, v1_next):
    r"""Definition 3 taken literally (as in Sequential DQN, Metz et al. 2017):

    .. math::
        y^k &= \max_{a^{k+1}} Q^{k+1}(u^{k+1}_t, a^{k+1}) \qquad k < n \quad \text{(Definition 3)} \\
        y^n &= r_t + \gamma (1 - D_t) \max_{a^1} Q^1(s_{t+1}, a^1) \quad \text{(Eq. q\_update\_final)}

    Levels k < n look at the same time step, with no reward and no discount; only Q^n
    bootstraps. This is Q-learning on the sequentialised MDP, so it keeps Q-learning's
    convergence guarantee (and the chain rule, Lemma 2, holds at its fixed point).
    ``v_now[..., k]``: :math:`\max Q^k(u^k_t, \cdot)` with the transition's own prefix
    :math:`a^{1:k-1}_t` (entry 0 is not used); ``v1_next``: :math:`\max Q^1(s_{t+1}, \cdot)`.
    Returns y: (..., n).
    """
    # k < n: y^k = V^{k+1}(u^{k+1}_t); fancy indexing copies, so v_now is left untouched
    y = v_now[..., next_level(v_now.shape[-1])]
    # k = n: y^n = r_t + γ (1 − D_t) V^1(s_{t+1})
    y[..., -1] = r + gamma * (1 - terminated) * v1_next
    return y


# ---------------------------------------------------------------------------------------------
# 3. Tabular Multi-Action Q-learning (Section IV-A)
# ---------------------------------------------------------------------------------------------


class TabularMAQ:
    """Tabular Multi-Action Q-learning (Section IV-A, Eq. update_final).

    One table per sub-action: ``Q^k[u^k]`` holds the values of ``a^k`` at the enriched state
    ``u^k = (s, a^1, ..., a^{k-1})``; unseen entries are 0. ``sub_actions`` are the sizes
    ``(K^1, ..., K^n)``; states may be anything hashable. ``target`` picks the reading of the
    paper's target (``paper``, ``code`` or ``chain``; see :func:`man_target`,
    :func:`chain_target`). Ties in the greedy choice go to the lowest index.
    """

    def __init__(self, sub_actions, alpha=0.1, gamma=0.99, epsilon=0.1, target="paper", seed=0):
        if target not in TARGETS:
            raise ValueError(f"unknown target {target!r}; choose one of {', '.join(TARGETS)}")
        self.nvec = tuple(int(K) for K in sub_actions)
        self.n = len(self.nvec)
        self.alpha, self.gamma, self.epsilon, self.target = alpha, gamma, epsilon, target
        self.rng = np.random.default_rng(seed)
        self.tables = [{} for _ in range(self.n)]  # Q^k: (s, a^{1:k-1}) -> values over A^k

    def q(self, state, prefix=()) -> np.ndarray:
        """Values of ``Q^{len(prefix)+1}(u, ·)`` at ``u = (state, *prefix)``; zeros where unseen."""
        k = len(prefix)
        values = self.tables[k].get((state, tuple(prefix)))
        return np.zeros(self.nvec[k]) if values is None else values.copy()

    def act(self, state, explore=True) -> tuple[int, ...]:
        """Choose ``a^1, ..., a^n`` one after another, ε-greedily per sub-action."""
        a = []
        for k in range(self.n):
            if explore and self.rng.random() < self.epsilon:
                a.append(int(self.rng.integers(self.nvec[k])))
            else:
                a.append(int(np.argmax(self.q(state, a))))
        return tuple(a)

    def values(self, state, prefix) -> np.ndarray:
        """``v[k] = max_a Q^k((state, prefix[:k]), a)`` for every level k: (n,)."""
        return np.array([self.q(state, prefix[:k]).max() for k in range(self.n)])

    def targets(self, state, action, reward, next_state, terminated) -> np.ndarray:
        """The n targets ``y^k`` of one transition, from the tables as they are now: (n,)."""
        r, d = np.asarray(float(reward)), np.asarray(float(terminated))
        if self.target == "chain":
            return chain_target(r, d, self.gamma, self.values(state, action), self.q(next_state).max())
        if self.target == "paper":  # u^j_{t+1} carries the greedy chain A^{1:j-1} at s_{t+1}
            prefix = TabularMAQ.act(self, next_state, explore=False)  # this class's chain, also in TabularQ
        else:  # "code": u^j_{t+1} carries the transition's own a^{1:j-1}_t
            prefix = action
        return man_target(r, d, self.gamma, self.values(next_state, prefix))

    def update(self, state, action, reward, next_state, terminated) -> None:
        """``Q^k(u^k_t, a^k_t) += α [y^k − Q^k(u^k_t, a^k_t)]`` for k = 1..n (Eq. update_final).

        All n targets are computed before any table changes.
        """
        action = tuple(int(a_k) for a_k in action)
        y = self.targets(state, action, reward, next_state, terminated)
        for k in range(self.n):
            Q_k = self.tables[k].setdefault((state, action[:k]), np.zeros(self.nvec[k]))
            Q_k[action[k]] += self.alpha * (y[k] - Q_k[action[k]])


class TabularQ(TabularMAQ):
    """Flat tabular Q-learning over the joint action ``A^1 x ... x A^n``: the baseline.

    It is :class:`TabularMAQ` with a single sub-action of size ``prod(K^k)``, for which every
    reading of the MAN target is Watkins' Q-learning target ``r + γ max_a Q(s', a)``. It takes
    and returns sub-action tuples like :class:`TabularMAQ`; :meth:`q` is over the flat index.
    """

    def __init__(self, sub_actions, alpha=0.1, gamma=0.99, epsilon=0.1, seed=0):
        self.joint_nvec = tuple(int(K) for K in sub_actions)
        super().__init__((math.prod(self.joint_nvec),), alpha, gamma, epsilon, "paper", seed)

    def act(self, state, explore=True) -> tuple[int, ...]:
        (index,) = super().act(state, explore)
        return tuple(int(a_k) for a_k in split_index(index, self.joint_nvec))

    def update(self, state, action, reward, next_state, terminated) -> None:
        index = int(flat_index(np.asarray(action), self.joint_nvec))
        super().update(state, (index,), reward, next_state, terminated)


# ---------------------------------------------------------------------------------------------
# 4. The deep agent (Section IV-B, Algorithm 1)
# ---------------------------------------------------------------------------------------------


class QNetworks(nn.Module):
    """``Q^1, ..., Q^n``: n MLPs (ReLU), network k over the enriched state ``u^k`` with ``K^k``
    outputs. DQN and Double DQN use it with n = 1 and ``K^1 = prod(K^k)``.

    Why the weights are stacked: on a CPU, small matmuls cost little next to the fixed cost
    of each torch call, so n separate MLPs are n times slower than they need be. Each layer
    holds the weights of all n networks as one (n, in, out) tensor and evaluates them with one
    batched matmul. The math is exactly that of n separate ``nn.Linear`` stacks: every input
    ``u^k`` is zero-padded to one common width (``obs_dim + K^1 + ... + K^{n-1}``), network k's
    weights for the padding are zero and, fed only zeros, get zero gradients; outputs past
    ``K^k`` are padding too and read as -inf. Each network starts as PyTorch's default
    ``nn.Linear`` initialisation for its own true width. (6-D maze, 128-128, this 2-core CPU:
    one update went from 9.9 ms with six ``nn.Sequential`` to about 3.5 ms.)
    """

    def __init__(self, obs_dim, nvec, hidden):
        super().__init__()
        self.obs_dim, self.nvec, self.n = obs_dim, tuple(nvec), len(nvec)
        self.offsets = [obs_dim + sum(self.nvec[:k]) for k in range(self.n)]  # code of a^k starts here
        self.width = self.offsets[-1]  # s and the one-hot codes of a^1..a^{n-1}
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
        level_mask = torch.zeros(self.n, self.width)  # row k: the columns that u^k fills
        valid = torch.zeros(self.n, max(self.nvec), dtype=torch.bool)  # row k: the K^k outputs
        for k in range(self.n):
            level_mask[k, : self.offsets[k]] = 1.0
            valid[k, : self.nvec[k]] = True
        self.register_buffer("code_offsets", torch.tensor(self.offsets[:-1]), persistent=False)
        self.register_buffer("level_mask", level_mask)
        self.register_buffer("valid", valid)

    def enrich(self, s, a):
        """``u^k = (s, a^1, ..., a^{k-1})`` for every k (Definition 2 (4)): (n, B, width).

        The earlier sub-actions enter as one-hot codes, not as raw integers: the authors' code
        feeds them as -1/0/1 in training but as 0/1/2 when acting, so its nets see two
        different inputs for one enriched state. ``s``: (B, d) float; ``a``: (B, n) long.
        """
        x = torch.zeros((s.shape[0], self.width), dtype=s.dtype, device=s.device)
        x[:, : self.obs_dim] = s
        x.scatter_(1, a[:, :-1] + self.code_offsets, 1.0)  # (B, width): s and codes of a^{1:n-1}
        return x[None] * self.level_mask[:, None, :]  # (n, B, width): u^k keeps a^{1:k-1} only

    def forward(self, u):
        """``Q^k(u^k, ·)`` for every k at once: (n, B, width) -> (n, B, max K), -inf past K^k."""
        h = u
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            h = torch.baddbmm(bias, h, weight)  # (n, B, out): n matmuls in one call
            if layer < len(self.weights) - 1:
                h = torch.relu(h)
        return h.masked_fill(~self.valid[:, None, :], -math.inf)

    def level(self, k, u_k):
        """``Q^{k+1}(u^{k+1}, ·)`` of one network: (B, width) -> (B, K^{k+1})."""
        h = u_k
        for layer, (weight, bias) in enumerate(zip(self.weights, self.biases)):
            h = torch.addmm(bias[k], h, weight[k])  # (B, out)
            if layer < len(self.weights) - 1:
                h = torch.relu(h)
        return h[:, : self.nvec[k]]


class Batch(NamedTuple):
    """A minibatch of transitions ``(s, a, r, s', D)`` (Algorithm 1, line "Store")."""

    s: np.ndarray  # (B, d) float32
    a: np.ndarray  # (B, n) int64: the sub-actions a^1..a^n
    r: np.ndarray  # (B,) float32
    s_next: np.ndarray  # (B, d) float32
    terminated: np.ndarray  # (B,) float32: 1 where s' is terminal (not merely truncated)


class Agent:
    """MAN, DQN and Double DQN as one agent: they differ in the head and the target only.

    - ``man``: n networks, ``Q^k`` over ``u^k`` with ``K^k`` outputs; the target is chosen by
      ``target`` (``paper``, ``code``, ``chain``), each level evaluated Double-DQN style.
    - ``dqn`` / ``ddqn``: one network over the flat product action (``prod(K^k)`` outputs,
      mixed-radix index); target :func:`dqn_target` / :func:`ddqn_target`.

    MAN with one sub-action is Double DQN exactly (tested). ``act(obs, explore)`` is ε-greedy
    per sub-action with ``self.epsilon``, which the training loop schedules.
    """

    def __init__(self, obs_dim, nvec, agent="man", target="paper", hidden=(128, 128), lr=1e-3,
                 gamma=0.99, tau=0.005, target_update_every=0, loss="huber", device="cpu", seed=0):
        if agent not in AGENTS:
            raise ValueError(f"unknown agent {agent!r}; choose one of {', '.join(AGENTS)}")
        if target not in TARGETS:
            raise ValueError(f"unknown target {target!r}; choose one of {', '.join(TARGETS)}")
        if loss not in LOSSES:
            raise ValueError(f"unknown loss {loss!r}; choose one of {', '.join(LOSSES)}")
        self.kind, self.target, self.loss = agent, target, loss
        self.env_nvec = tuple(int(K) for K in nvec)
        self.nvec = self.env_nvec if agent == "man" else (math.prod(self.env_nvec),)
        self.n = len(self.nvec)
        self.gamma, self.tau, self.target_update_every = gamma, tau, target_update_every
        self.device = torch.device(device)
        with torch.random.fork_rng(devices=[]):  # the one seeding point of the weights
            torch.manual_seed(seed)
            self.q_online = QNetworks(obs_dim, self.nvec, hidden).to(self.device)
        self.q_target = copy.deepcopy(self.q_online).requires_grad_(False)
        # fused Adam: one kernel for all parameters, 2.4x faster here than the default (FACTS §4)
        self.optimizer = torch.optim.Adam(self.q_online.parameters(), lr=lr, fused=True)
        self.rng = np.random.default_rng(seed)  # exploration
        self.epsilon = 1.0
        self.updates = 0

    # -- acting ------------------------------------------------------------------------------

    @torch.no_grad()
    def act(self, obs, explore=True) -> np.ndarray:
        """Choose ``a^1, ..., a^n`` one after another (Algorithm 1, lines 5-7), ε-greedily per
        sub-action; returns the env action (sub-actions, whatever head the agent has)."""
        net = self.q_online
        u = torch.zeros((1, net.width), device=self.device)  # u^1 = s, the codes still empty
        u[0, : net.obs_dim] = torch.as_tensor(np.ravel(obs), dtype=torch.float32)
        a = []
        for k, K in enumerate(self.nvec):
            if explore and self.rng.random() < self.epsilon:
                a.append(int(self.rng.integers(K)))
            else:
                a.append(int(net.level(k, u).argmax()))
            if k < self.n - 1:
                u[0, net.offsets[k] + a[k]] = 1.0  # u^{k+1} = (u^k, a^k)
        return np.array(a) if self.kind == "man" else split_index(a[0], self.env_nvec)

    @torch.no_grad()
    def greedy(self, s):
        """The greedy chain of the online nets, ``A^k = argmax Q^k((s, A^{1:k-1}); θ^k)``
        (Algorithm 1, the argmax line). ``s``: (B, d). Returns (B, n) long."""
        net, B = self.q_online, s.shape[0]
        u = torch.zeros((B, net.width), device=s.device)
        u[:, : net.obs_dim] = s
        a = torch.zeros((B, self.n), dtype=torch.long, device=s.device)
        rows = torch.arange(B, device=s.device)
        for k in range(self.n):
            a[:, k] = net.level(k, u).argmax(dim=-1)
            if k < self.n - 1:
                u[rows, net.offsets[k] + a[:, k]] = 1.0  # u^{k+1} = (u^k, A^k)
        return a

    # -- targets -----------------------------------------------------------------------------

    def values(self, s, prefix=None):
        """Double-DQN value of every level, ``v[:, k] = Q^k(u^k, A^k; θ⁻^k)`` with
        ``A^k = argmax Q^k(u^k, ·; θ^k)`` (online selects, target evaluates).

        ``u^k`` carries ``prefix[:, :k-1]``; with ``prefix=None`` it carries the greedy chain
        of the online nets. ``s``: (B, d). Returns (B, n).
        """
        if prefix is None:
            prefix = self.greedy(s)  # (B, n): A^1_next, ..., A^n_next
            u = self.q_target.enrich(s, prefix)  # (n, B, width)
            q = self.q_target(u).gather(-1, prefix.T[..., None]).squeeze(-1)  # (n, B)
            return q.T
        u = self.q_target.enrich(s, prefix)  # (n, B, width)
        return double_q(self.q_online(u), self.q_target(u)).T  # (B, n)

    @torch.no_grad()
    def targets(self, s, a, r, s_next, terminated):
        """``y^k`` for every level: (B, n). ``a`` are the head's actions (flat for DQN)."""
        if self.kind == "dqn":
            q_next_target = self.q_target(self.q_target.enrich(s_next, a))[0]  # (B, K)
            return dqn_target(r, terminated, self.gamma, q_next_target)[:, None]
        if self.kind == "ddqn":
            u_next = self.q_target.enrich(s_next, a)  # (1, B, width)
            q_next_online, q_next_target = self.q_online(u_next)[0], self.q_target(u_next)[0]
            return ddqn_target(r, terminated, self.gamma, q_next_online, q_next_target)[:, None]
        if self.target == "chain":
            u1_next = self.q_target.enrich(s_next, a)[0]  # (B, width): u^1_{t+1} = s_{t+1}
            v1_next = double_q(self.q_online.level(0, u1_next), self.q_target.level(0, u1_next))
            return chain_target(r, terminated, self.gamma, self.values(s, a), v1_next)
        prefix = None if self.target == "paper" else a  # paper: greedy chain; code: own a_t
        return man_target(r, terminated, self.gamma, self.values(s_next, prefix))

    # -- learning ----------------------------------------------------------------------------

    def update(self, batch: Batch) -> float:
        """One gradient step on the loss of Section IV-B for all n networks; returns the loss.

        ``L = sum_k E[(y^k − Q^k(u^k_t, a^k_t))^2]``: the networks share no parameters, so the
        sum gives each ``θ^k`` the gradient of its own loss (Algorithm 1 accumulates Δ^k per k).
        """
        s, a_env, r, s_next, terminated = (torch.as_tensor(x, device=self.device) for x in batch)
        a = a_env if self.kind == "man" else flat_index(a_env, self.env_nvec)[:, None]  # (B, n)
        y = self.targets(s, a, r, s_next, terminated)  # (B, n)
        q = self.q_online(self.q_online.enrich(s, a))  # (n, B, max K)
        q_taken = q.gather(-1, a.T[..., None]).squeeze(-1).T  # (B, n): Q^k(u^k_t, a^k_t)
        td_loss = F.smooth_l1_loss if self.loss == "huber" else F.mse_loss
        loss = td_loss(q_taken, y, reduction="none").mean(dim=0).sum()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        self.update_target()
        return loss.item()

    @torch.no_grad()
    def update_target(self):
        """θ⁻ ← τ θ + (1 − τ) θ⁻ after every update, or θ⁻ ← θ every C updates when
        ``target_update_every = C > 0`` (Algorithm 1, last lines)."""
        if self.target_update_every > 0:
            if self.updates % self.target_update_every == 0:
                self.q_target.load_state_dict(self.q_online.state_dict())
            return
        # one call for all tensors: θ⁻ + τ (θ − θ⁻)
        torch._foreach_lerp_(list(self.q_target.parameters()), list(self.q_online.parameters()), self.tau)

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
        self.rng.bit_generator.state = state["rng"]
        self.updates, self.epsilon = state["updates"], state["epsilon"]

    def load_state_dict(self, state):
        self.q_online.load_state_dict(state["online"])
        self.q_target.load_state_dict(state["target"])


# ---------------------------------------------------------------------------------------------
# 5. Replay, configuration and the training loop
# ---------------------------------------------------------------------------------------------


class ReplayBuffer:
    """Uniform experience replay (Section III-A) in preallocated numpy arrays."""

    FIELDS = ("s", "a", "r", "s_next", "terminated")

    def __init__(self, capacity, obs_dim, n):
        self.s = np.zeros((capacity, obs_dim), np.float32)
        self.a = np.zeros((capacity, n), np.int64)
        self.r = np.zeros(capacity, np.float32)
        self.s_next = np.zeros((capacity, obs_dim), np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, s, a, r, s_next, terminated):
        i = self.pos
        self.s[i], self.a[i], self.r[i], self.s_next[i], self.terminated[i] = (
            np.ravel(s), a, r, np.ravel(s_next), terminated)
        self.pos = (i + 1) % self.capacity
        self.size = min(self.size + 1, self.capacity)

    def sample(self, batch_size, rng) -> Batch:
        i = rng.integers(self.size, size=batch_size)
        return Batch(self.s[i], self.a[i], self.r[i], self.s_next[i], self.terminated[i])


@dataclass
class Config:
    """Every setting of a run. Defaults follow the paper (Section V-A) except where noted."""

    agent: str = "man"
    """``man``, ``dqn`` or ``ddqn``."""
    target: str = "paper"
    """Reading of the MAN target: ``paper`` (Algorithm 1), ``code`` (the authors'), ``chain``."""
    steps: int = 30_000
    """Environment steps. Smaller than a paper run so that a 6-D maze takes minutes."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of each Q-network. The paper: 256-512-256 (``Config.paper()``)."""
    lr: float = 1e-3
    """Adam learning rate (the authors' MAN maze code: 1e-3)."""
    gamma: float = 0.99
    """Discount."""
    tau: float = 0.005
    """Soft target update θ⁻ ← τθ + (1 − τ)θ⁻ after every update."""
    target_update_every: int = 0
    """If > 0: hard target copy every that many updates instead of the soft update."""
    batch_size: int = 32
    """Minibatch size B."""
    buffer_size: int = 100_000
    """Replay capacity."""
    learning_starts: int = 1_000
    """Steps of experience before the first update. The authors' code: a 10k random burn-in."""
    train_every: int = 1
    """Environment steps per gradient update."""
    eps_start: float = 1.0
    """ε at step 0 (per sub-action)."""
    eps_end: float = 0.1
    """ε after the decay."""
    eps_decay_steps: int = 10_000
    """Steps of the linear decay of ε."""
    loss: str = "huber"
    """``huber`` or ``mse``. The paper uses MSE; Huber learns the maze far better (FACTS §4)."""
    eval_every: int = 5_000
    """Greedy evaluation every that many steps (0: only at the end)."""
    eval_episodes: int = 100
    """Episodes of each greedy evaluation."""
    checkpoint_every: int = 0
    """Emit a :class:`Checkpoint` event every that many steps (0: never); the caller saves
    ``Trainer.state_dict()``."""
    eval_seed: int = 1_000_000
    """Evaluation episode i resets its env with seed ``eval_seed + i``: every evaluation, of
    every run and agent, sees the same episodes."""
    seed: int = 0
    """Seeds the weights, exploration, replay sampling and the training env."""
    device: str = "auto"
    """``auto`` (cuda when available), ``cpu`` or ``cuda``."""

    @classmethod
    def paper(cls, **overrides) -> "Config":
        """The paper's maze setting (Section V-A and the authors' code): 256-512-256, MSE,
        a 10k-step burn-in."""
        return cls(**{"hidden": (256, 512, 256), "loss": "mse", "learning_starts": 10_000,
                      **overrides})

    def validate(self):
        """Raise ValueError naming the first setting that cannot run."""
        choices = {"agent": AGENTS, "target": TARGETS, "loss": LOSSES}
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(f"{name} must be one of {', '.join(allowed)}, not {getattr(self, name)!r}")
        positive = ("steps", "batch_size", "buffer_size", "train_every", "eval_episodes")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, not {getattr(self, name)}")
        for name in ("learning_starts", "eps_decay_steps", "eval_every", "target_update_every", "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be at least 0, not {getattr(self, name)}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be one or more positive widths, not {self.hidden}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, not {self.lr}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], not {self.gamma}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], not {self.tau}")
        for name in ("eps_start", "eps_end"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], not {getattr(self, name)}")
        if self.device not in ("auto", "cpu") and not self.device.startswith("cuda"):
            raise ValueError(f"device must be auto, cpu or cuda[:N], not {self.device!r}")
        if self.device.startswith("cuda") and not torch.cuda.is_available():
            raise ValueError("device cuda was asked for, but torch sees no CUDA device")


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


def linear_schedule(step, start, end, duration):
    """ε decays linearly from ``start`` to ``end`` over ``duration`` steps, then stays."""
    if duration == 0:
        return end
    return start + (end - start) * min(step / duration, 1.0)


def env_spaces(env) -> tuple[int, tuple[int, ...]]:
    """``(obs_dim, nvec)`` of an env that MAN can run: a flat Box observation and a
    MultiDiscrete (or Discrete, one sub-action) action space. Raises ValueError otherwise."""
    space = env.action_space
    if isinstance(space, gym.spaces.Discrete):
        nvec = (int(space.n),)
    elif isinstance(space, gym.spaces.MultiDiscrete) and space.nvec.ndim == 1:
        nvec = tuple(int(K) for K in space.nvec)
    else:
        raise ValueError(f"the action space must be Discrete or a flat MultiDiscrete, not {space}")
    obs = env.observation_space
    if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        raise ValueError(f"the observation space must be a flat Box, not {obs}")
    return int(obs.shape[0]), nvec


def make_agent(env, config: Config) -> Agent:
    """The agent that ``config`` describes, shaped for ``env``'s spaces."""
    obs_dim, nvec = env_spaces(env)
    return Agent(obs_dim, nvec, config.agent, config.target, config.hidden, config.lr,
                 config.gamma, config.tau, config.target_update_every, config.loss,
                 resolve_device(config.device), config.seed)


def env_action(space, a):
    """Sub-actions as the env takes them: an int for a Discrete space, else the array."""
    return int(a[0]) if isinstance(space, gym.spaces.Discrete) else a


class Episode(NamedTuple):
    """One finished training episode (a row of metrics.csv)."""

    step: int
    episode: int
    return_: float
    length: int
    success: bool


class Evaluation(NamedTuple):
    """One greedy evaluation (a row of eval.csv)."""

    step: int
    mean_return: float
    success_rate: float
    episodes: int


class Checkpoint(NamedTuple):
    """A point where the run can be saved (``Config.checkpoint_every``)."""

    step: int


class Diverged(RuntimeError):
    """The loss became NaN or infinite."""


def evaluate(agent, env, episodes, seed) -> tuple[float, float]:
    """Greedy (ε = 0) episodes; episode i resets with ``seed + i``.
    Returns (mean return, success rate), success from ``info["is_success"]``."""
    returns, successes = [], []
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            a = agent.act(obs, explore=False)
            obs, reward, terminated, truncated, info = env.step(env_action(env.action_space, a))
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
        successes.append(bool(info.get("is_success", False)))
    return float(np.mean(returns)), float(np.mean(successes))


class Trainer:
    """The one training loop for every agent (Algorithm 1): act, store, sample, update.

    ``callback(event)`` receives an :class:`Episode` after every training episode, an
    :class:`Evaluation` after every greedy evaluation (the last one at the end of the run) and
    a :class:`Checkpoint` every ``config.checkpoint_every`` steps. ``state_dict()`` and
    ``load_state_dict()`` save and restore all of a run, so that a resumed run continues
    exactly as the uninterrupted one would (same episodes, same weights).
    """

    def __init__(self, env, config: Config, eval_env=None):
        config.validate()
        self.env, self.config = env, config
        self.eval_env = eval_env if eval_env is not None else copy.deepcopy(env)
        self.agent = make_agent(env, config)
        obs_dim, nvec = env_spaces(env)
        self.buffer = ReplayBuffer(config.buffer_size, obs_dim, len(nvec))
        self.rng = np.random.default_rng(config.seed + 1)  # replay sampling
        self.step = self.episode = 0
        self.obs, self.episode_return, self.episode_length = None, 0.0, 0  # the episode under way
        self.last_loss = math.nan

    def run(self, callback: Callable | None = None, stop: Callable | None = None) -> Evaluation | None:
        """Train until ``config.steps`` environment steps; returns the final greedy evaluation.

        ``stop()`` is asked before every step; when it says True the run returns None at once,
        between two steps, and can go on later from ``state_dict()``. Raises :class:`Diverged`
        when the loss stops being finite.
        """
        c, agent, emit = self.config, self.agent, callback or (lambda event: None)
        if self.obs is None:
            self.obs, _ = self.env.reset(seed=c.seed)
        while self.step < c.steps:
            if stop is not None and stop():
                return None
            agent.epsilon = linear_schedule(self.step, c.eps_start, c.eps_end, c.eps_decay_steps)
            a = agent.act(self.obs)
            obs_next, reward, terminated, truncated, info = self.env.step(env_action(self.env.action_space, a))
            # obs_next is the true s_{t+1} even at truncation, which bootstraps (only D_t cuts)
            self.buffer.add(self.obs, a, reward, obs_next, terminated)
            self.step += 1
            self.episode_return += float(reward)
            self.episode_length += 1
            if self.step > c.learning_starts and self.step % c.train_every == 0:
                self.last_loss = agent.update(self.buffer.sample(c.batch_size, self.rng))
                if not math.isfinite(self.last_loss):
                    raise Diverged(f"the loss became {self.last_loss} at step {self.step}")
            self.obs = obs_next
            if terminated or truncated:
                self.episode += 1
                emit(Episode(self.step, self.episode, self.episode_return, self.episode_length,
                             bool(info.get("is_success", False))))
                self.obs, _ = self.env.reset()
                self.episode_return, self.episode_length = 0.0, 0
            if c.eval_every and self.step % c.eval_every == 0 and self.step < c.steps:
                emit(self.evaluate())
            if c.checkpoint_every and self.step % c.checkpoint_every == 0:
                emit(Checkpoint(self.step))
        final = self.evaluate()
        emit(final)
        return final

    def evaluate(self, episodes: int | None = None) -> Evaluation:
        episodes = episodes or self.config.eval_episodes
        mean_return, success_rate = evaluate(self.agent, self.eval_env, episodes, self.config.eval_seed)
        return Evaluation(self.step, mean_return, success_rate, episodes)

    def state_dict(self) -> dict:
        """All of the run, as tensors and plain values (``torch.load(weights_only=True)`` reads
        it): the agent's training state, the replay buffer, the counters, the episode under way,
        every RNG, and the training env itself, pickled (its position and its RNG). The
        evaluation env needs nothing: every evaluation reseeds it."""
        b = self.buffer
        try:
            env = pickle.dumps(self.env)
        except Exception as error:
            raise ValueError(f"this env cannot be saved in a checkpoint (pickle: {error})") from error
        return {
            "format": CHECKPOINT_FORMAT,
            "env_id": getattr(self.env.spec, "id", None),
            "step": self.step, "episode": self.episode,
            "obs": None if self.obs is None else torch.as_tensor(np.asarray(self.obs)),
            "episode_return": self.episode_return, "episode_length": self.episode_length,
            "agent": self.agent.training_state(),
            "buffer": {"pos": b.pos, "size": b.size, **{name: torch.from_numpy(getattr(b, name)[: b.size].copy())
                                                         for name in ReplayBuffer.FIELDS}},
            "rng": self.rng.bit_generator.state,
            "torch_rng": torch.get_rng_state(),
            "env": torch.frombuffer(bytearray(env), dtype=torch.uint8),
        }

    def load_state_dict(self, state: dict):
        """Continue from ``state_dict()``; raises ValueError if it is not one of this format."""
        if state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"checkpoint format {state.get('format')!r}, this man reads format {CHECKPOINT_FORMAT}")
        self.agent.load_training_state(state["agent"])
        b, saved = self.buffer, state["buffer"]
        if saved["size"] > b.capacity:
            raise ValueError(f"the checkpoint holds {saved['size']} transitions, the buffer only {b.capacity}")
        for name in ReplayBuffer.FIELDS:
            getattr(b, name)[: saved["size"]] = saved[name].numpy()
        b.pos, b.size = saved["pos"], saved["size"]
        self.rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])
        self.env = pickle.loads(state["env"].numpy().tobytes())  # a checkpoint is trusted input
        self.step, self.episode = state["step"], state["episode"]
        self.obs = None if state["obs"] is None else state["obs"].numpy()
        self.episode_return, self.episode_length = state["episode_return"], state["episode_length"]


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
        (result.episodes if isinstance(event, Episode) else result.evaluations).append(event)
        if callback is not None:
            callback(event)

    result.final = trainer.run(record)
    return result

"""Multi-Action Networks (MAN) learning: the algorithm, then the engineering it runs on.

Wang, Bartsch, Barati Farimani, "MAN: Multi-Action Networks Learning" (CMU). An action of
N sub-actions, a = (a^1, ..., a^n) in A^1 x ... x A^n (Definition 1), is chosen one sub-action
after another. Sub-action k has its own value function Q^k(u^k, a^k) over the *enriched state*
u^k = (s, a^1, ..., a^{k-1}) (Definition 2), and every Q^k learns by temporal differences from
Q^j, j = 1 + (k mod n) (Eq. (7)).

The file has two parts. The first, between the lines BEGIN REFERENCE and END REFERENCE, is
all of MAN in the order of Section IV, and runs on its own: pasted into an empty file it needs
nothing but its imports (torch, numpy, the standard library).

1. the factorisation and the enriched state (Definitions 1 and 2);
2. the targets, as pure functions with the paper's equations (DQN, Double DQN, MAN, chain,
   the ``branch`` ablation);
3. tabular Multi-Action Q-learning (Section IV-A) and flat Q-learning;
4. deep MAN (Section IV-B): plain networks, the greedy chain, the targets of every reading,
   the loss of Eq. (8), the soft and the hard update of the target networks;
5. the training loop of Algorithm 1, ``reference_train``.

The second part, after END REFERENCE, is the engineering that makes it fast and safe: the
stacked networks and the Atari CNN, the ``Agent`` (MAN, DQN, Double DQN and ``branch`` on one
code path) and the ``Trainer`` (the same loop with checkpoints, evaluations and events), the
replay buffers, action masks, memory checks, settings and presets, and ``train()``. Tests
hold the agent to the reference part: outputs, gradients, the greedy chain, acting, every
reading's targets with and without masks, the loss and one update.

Equations are numbered as the paper prints them, with the label of its LaTeX source beside
them: Eq. (6) ``q_update_final``, Eq. (7) ``update_final``, Eq. (8) the loss of Section IV-B.
No printing, no files, no argument parsing: ``cli.py`` and ``harness/`` own those.
"""

from __future__ import annotations

# ============================================================ BEGIN REFERENCE: all of MAN =====
# This block runs when pasted alone into an empty file (tested): it uses no name from below END
# REFERENCE. Its imports are its own.

import copy
import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

AGENTS = ("man", "dqn", "ddqn", "branch")
TARGETS = ("paper", "code", "chain")
LOSSES = ("huber", "mse")
EXPLORATIONS = ("sub", "joint")
CHOICES = {"agent": AGENTS, "target": TARGETS, "loss": LOSSES, "explore": EXPLORATIONS}


def check_choice(name, value):
    """Raise ValueError unless ``value`` is one of the choices of setting ``name`` (CHOICES)."""
    if value not in CHOICES[name]:
        raise ValueError(f"{name} must be one of {', '.join(CHOICES[name])}, not {value!r}")


# ---------------------------------------------------------------------------------------------
# 1. The factorisation and the enriched state (Definitions 1 and 2)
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


def enrich(s, a, k, nvec):
    """The enriched state ``u^k = (s, a^1, ..., a^{k-1})`` (Definition 2 (4)) as a network input:
    s followed by the one-hot codes of the k earlier sub-actions (k counted from 0).

    One-hot codes, not the raw integers: the authors' code feeds them as -1/0/1 in training but
    as 0/1/2 when acting, so its nets see two different inputs for one enriched state.
    ``s``: (B, D) float; ``a``: (B, n) long, of which only ``a[:, :k]`` is read.
    Returns (B, D + K^1 + ... + K^k).
    """
    codes = [F.one_hot(a[:, i], K).to(s.dtype) for i, K in enumerate(nvec[:k])]
    return torch.cat([s, *codes], dim=-1)


# ---------------------------------------------------------------------------------------------
# 2. The targets
# ---------------------------------------------------------------------------------------------
# Every target is a pure function of torch tensors; ``man_target`` and ``chain_target`` take
# numpy arrays too (the tabular agent's). ``r`` and ``terminated`` have the batch shape (B,)
# (or () for one tabular transition); values have that shape plus one axis for the level k. Only ``terminated`` cuts the bootstrap: a time-limit truncation bootstraps as usual (easy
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
    r"""The MAN target of every level k at once (Eq. (7) ``update_final``; the loss, Eq. (8)):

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
        y^n &= r_t + \gamma (1 - D_t) \max_{a^1} Q^1(s_{t+1}, a^1) \quad \text{(Eq. (6))}

    Levels k < n look at the same time step, with no reward and no discount; only Q^n
    bootstraps (Eq. (6), ``q_update_final``). This is Q-learning on the sequentialised MDP, so it keeps Q-learning's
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


def branch_target(r, terminated, gamma, v_next):
    r"""The Action Branching target (BDQ, Tavakoli et al. 2018, Eq. 6), one value for all
    branches: the mean of the branches' Double-DQN values at s',

    .. math::
        y = r_t + \gamma (1 - D_t) \frac{1}{n} \sum_{d=1}^{n} Q_d(s_{t+1}, \arg\max_{a_d} Q_d(s_{t+1}, a_d; \theta); \theta^-)

    The branches see s only, never the other sub-actions: this is MAN without the enriched
    state. ``v_next``: (..., n). Returns y: (..., n), the same column n times.
    """
    y = r + gamma * (1 - terminated) * v_next.mean(dim=-1)
    return y[..., None].expand(v_next.shape)


# ---------------------------------------------------------------------------------------------
# 3. Tabular Multi-Action Q-learning (Section IV-A)
# ---------------------------------------------------------------------------------------------


class TabularMAQ:
    """Tabular Multi-Action Q-learning (Section IV-A, Eq. (7) ``update_final``).

    One table per sub-action: ``Q^k[u^k]`` holds the values of ``a^k`` at the enriched state
    ``u^k = (s, a^1, ..., a^{k-1})``; unseen entries are 0. ``sub_actions`` are the sizes
    ``(K^1, ..., K^n)``; states may be anything hashable. ``target`` picks the reading of the
    paper's target (``paper``, ``code`` or ``chain``; see :func:`man_target`,
    :func:`chain_target`). Ties in the greedy choice go to the lowest index.
    """

    def __init__(self, sub_actions, alpha=0.1, gamma=0.99, epsilon=0.1, target="paper", seed=0):
        check_choice("target", target)
        self.nvec = tuple(int(K) for K in sub_actions)
        self.n = len(self.nvec)
        self.alpha, self.gamma, self.epsilon, self.target = alpha, gamma, epsilon, target
        self.rng = np.random.default_rng(seed)
        self.tables = [{} for _ in range(self.n)]  # Q^k: (s, a^{1:k-1}) -> values over A^k

    def key(self, state, prefix):
        """The row of ``Q^{len(prefix)+1}``: the enriched state ``u = (state, *prefix)``."""
        return state, tuple(prefix)

    def q(self, state, prefix=()) -> np.ndarray:
        """Values of ``Q^{len(prefix)+1}(u, ·)`` at ``u = (state, *prefix)``; zeros where unseen."""
        k = len(prefix)
        values = self.tables[k].get(self.key(state, prefix))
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
        """The n targets ``y^k`` of one transition, from the tables as they are now: (n,).

        ``y^k = r_t + γ (1 − D_t) max_{a^j} Q^j(u^j_{t+1}, a^j)``, j = 1 + (k mod n) (Eq. (7));
        the readings differ in the prefix that ``u^j_{t+1}`` carries (``chain``: Definition 3
        within the step, :func:`chain_target`)."""
        r, d = float(reward), float(terminated)
        if self.target == "chain":
            return chain_target(np.asarray(r), np.asarray(d), self.gamma, self.values(state, action),
                                self.q(next_state).max())
        if self.target == "paper":  # u^j_{t+1} carries the greedy chain A^{1:j-1} at s_{t+1}
            prefix = self.act(next_state, explore=False)
        else:  # "code": u^j_{t+1} carries the transition's own a^{1:j-1}_t
            prefix = action
        y = np.zeros(self.n)
        for k in range(self.n):
            j = (k + 1) % self.n  # j = 1 + (k mod n), counted from 0
            y[k] = r + self.gamma * (1 - d) * self.q(next_state, prefix[:j]).max()  # max_{a^j} Q^j(u^j_{t+1}, a^j)
        return y

    def update(self, state, action, reward, next_state, terminated) -> None:
        """Eq. (7) ``update_final`` for k = 1..n, with j = 1 + (k mod n):

            Q^k(u^k_t, a^k_t) := (1 − α) Q^k(u^k_t, a^k_t) + α [r_t + γ max_{a^j} Q^j(u^j_{t+1}, a^j)]

        written ``Q^k += α [y^k − Q^k]``, the bracket being :meth:`targets`' y^k. All n
        targets are computed before any table changes.
        """
        action = tuple(int(a_k) for a_k in action)
        y = self.targets(state, action, reward, next_state, terminated)
        for k in range(self.n):
            Q_k = self.tables[k].setdefault(self.key(state, action[:k]), np.zeros(self.nvec[k]))  # row u^k_t
            Q_k[action[k]] += self.alpha * (y[k] - Q_k[action[k]])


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
        r, d = torch.tensor(float(reward), dtype=torch.float64), torch.tensor(float(terminated), dtype=torch.float64)
        v_next = torch.as_tensor(self.values(next_state, action))  # max_a Q_k(s', a); the prefix only picks k
        return branch_target(r, d, self.gamma, v_next).numpy()


class TabularQ:
    """Flat tabular Q-learning (Watkins) over the joint action ``A^1 x ... x A^n``: the baseline.

    One table ``Q[s]`` over the ``prod(K^k)`` joint actions in :func:`flat_index` order; unseen
    entries are 0, ties in the greedy choice go to the lowest index. It takes and returns
    sub-action tuples, as :class:`TabularMAQ` does.
    """

    def __init__(self, sub_actions, alpha=0.1, gamma=0.99, epsilon=0.1, seed=0):
        self.nvec = tuple(int(K) for K in sub_actions)
        self.K = math.prod(self.nvec)
        self.alpha, self.gamma, self.epsilon = alpha, gamma, epsilon
        self.rng = np.random.default_rng(seed)
        self.table = {}  # s -> values over the joint actions

    def q(self, state) -> np.ndarray:
        """Values of ``Q(state, ·)`` over the flat index; zeros where unseen."""
        values = self.table.get(state)
        return np.zeros(self.K) if values is None else values.copy()

    def act(self, state, explore=True) -> tuple[int, ...]:
        """ε-greedy over the joint actions."""
        if explore and self.rng.random() < self.epsilon:
            index = int(self.rng.integers(self.K))
        else:
            index = int(np.argmax(self.q(state)))
        return tuple(int(a_k) for a_k in split_index(index, self.nvec))

    def update(self, state, action, reward, next_state, terminated) -> None:
        """``Q(s, a) += α [r + γ (1 − D) max_a' Q(s', a') − Q(s, a)]``."""
        index = int(flat_index(np.asarray(action), self.nvec))
        y = float(reward) + self.gamma * (1 - float(terminated)) * self.q(next_state).max()
        Q = self.table.setdefault(state, np.zeros(self.K))
        Q[index] += self.alpha * (y - Q[index])


# ---------------------------------------------------------------------------------------------
# 4. Deep MAN (Section IV-B, Algorithm 1): the networks, the greedy chain, the targets, the
#    loss and the target networks' update
# ---------------------------------------------------------------------------------------------


def mlp(widths):
    """Linear layers of these widths with a ReLU between each two: one plain head."""
    layers = []
    for w_in, w_out in zip(widths[:-1], widths[1:]):
        layers += [nn.Linear(w_in, w_out), nn.ReLU()]
    return nn.Sequential(*layers[:-1])  # no ReLU after the output layer


class ReferenceQNetworks(nn.Module):
    """``Q^1, ..., Q^n`` as n plain MLPs, ``Q^k(u^k, ·) = mlp^k(enrich(φ(s), a, k))``: the
    networks to read, for flat observations. ``φ`` is the identity, or with
    ``shared_torso=True`` one hidden layer (ReLU) that every head shares (the shared feature
    module of the paper's conclusion). The agent of the engineering part runs
    :class:`QNetworks`, which computes exactly these functions with all n heads in one batched
    call (tested equal: outputs, gradients, the greedy chain, the targets, the loss, an update).
    """

    def __init__(self, obs_dim, nvec, hidden, shared_torso=False):
        super().__init__()
        self.nvec = tuple(int(K) for K in nvec)
        if shared_torso:
            self.torso, features, hidden = nn.Sequential(nn.Linear(obs_dim, hidden[0]), nn.ReLU()), hidden[0], hidden[1:]
        else:
            self.torso, features = nn.Identity(), obs_dim
        self.heads = nn.ModuleList(mlp([features + sum(self.nvec[:k]), *hidden, K]) for k, K in enumerate(self.nvec))

    def forward(self, k, s, a):
        """``Q^k(u^k, ·)``, u^k = (φ(s), a^1..a^{k-1}), k counted from 0: (B, D), (B, n) -> (B, K^k)."""
        return self.heads[k](enrich(self.torso(s), a, k, self.nvec))


def masked_values(q, valid_k):
    """``q`` where ``valid_k`` allows, -inf elsewhere, so that no max or argmax picks an
    invalid action (an env's action mask); ``valid_k`` None: every action is valid."""
    return q if valid_k is None else q.masked_fill(~valid_k, -math.inf)


@torch.no_grad()
def greedy_chain(q, s, valid=None):
    """The greedy chain ``A^k = argmax_a Q^k((s, A^1, ..., A^{k-1}), a)``, k = 1..n, one
    sub-action after another (Algorithm 1's argmax line). ``q``: :class:`ReferenceQNetworks`;
    ``s``: (B, D); ``valid``: None, or per level k the valid actions, (B, K^k) bool.
    Returns (B, n) long. (The agent's fast twin: :meth:`Agent.chain`.)"""
    A = torch.zeros((s.shape[0], len(q.nvec)), dtype=torch.long, device=s.device)
    for k in range(len(q.nvec)):
        # u^k reads A^1..A^{k-1} only
        A[:, k] = masked_values(q(k, s, A), None if valid is None else valid[k]).argmax(dim=-1)
    return A


def double_q_level(q_online, q_target, k, s, prefix, valid_k=None):
    """``Q^k(u^k, argmax_a Q^k(u^k, a; θ); θ⁻)`` at ``u^k = (s, prefix[:, :k])``: level k's
    value, the online net selecting (over the valid actions), the target net evaluating. (B,)"""
    return double_q(masked_values(q_online(k, s, prefix), valid_k), q_target(k, s, prefix))


@torch.no_grad()
def reference_man_target(q_online, q_target, r, s_next, terminated, gamma, valid_next=None):
    """Algorithm 1's target line for every level k, the ``paper`` reading:
    ``y^k = r + γ (1 − D) Q^j(u^j_{t+1}, A^j_next; θ⁻)``, j = 1 + (k mod n), where the online
    nets choose the greedy chain ``A_next`` at s_{t+1} and the target nets evaluate it.
    Returns (B, n). (The agent's fast twin: :meth:`Agent.targets`.)"""
    A_next = greedy_chain(q_online, s_next, valid_next)  # (B, n): the online nets select
    v_next = torch.stack([q_target(j, s_next, A_next).gather(-1, A_next[:, j, None]).squeeze(-1)
                          for j in range(len(q_target.nvec))], dim=-1)  # (B, n): the target nets evaluate
    return man_target(r, terminated, gamma, v_next)  # r + γ (1 − D) v_next[:, j]


@torch.no_grad()
def reference_targets(q_online, q_target, s, a, r, s_next, terminated, gamma, target="paper", valid=None,
                      valid_next=None):
    """``y^k`` of every level under each reading of the target (``TARGETS``): (B, n).

    - ``paper``: :func:`reference_man_target`, the greedy chain at s_{t+1};
    - ``code``: Eq. (7) with the transition's own prefix, ``u^j_{t+1} = (s_{t+1}, a^{1:j-1}_t)``;
    - ``chain``: Definition 3 within the step and Eq. (6) across it (:func:`chain_target`).

    Each level's value is evaluated Double-DQN style (:func:`double_q_level`). ``valid``,
    ``valid_next``: per level, the valid actions at s and at s_{t+1} (or None)."""
    check_choice("target", target)
    n = len(q_online.nvec)
    level = lambda mask, k: None if mask is None else mask[k]  # noqa: E731
    if target == "paper":
        return reference_man_target(q_online, q_target, r, s_next, terminated, gamma, valid_next)
    v_next = torch.stack([double_q_level(q_online, q_target, j, s_next, a, level(valid_next, j)) for j in range(n)], dim=-1)
    if target == "code":
        return man_target(r, terminated, gamma, v_next)  # u^j_{t+1} = (s_{t+1}, a^{1:j-1}_t)
    v_now = torch.stack([double_q_level(q_online, q_target, k, s, a, level(valid, k)) for k in range(n)], dim=-1)
    return chain_target(r, terminated, gamma, v_now, v_next[:, 0])  # v_next[:, 0]: V^1(s_{t+1}), no prefix


def reference_loss(q_online, q_target, s, a, r, s_next, terminated, gamma, target="paper", loss="huber",
                   valid=None, valid_next=None):
    r"""The loss of Section IV-B (Eq. (8)) for all n networks at once:

    .. math:: L = \sum_k \mathbb{E}_B\left[\ell\left(y^k - Q^k(u^k_t, a^k_t; \theta^k)\right)\right]

    ``ℓ`` the square (``mse``, the paper's) or Huber's (``huber``); the targets ``y^k`` of the
    reading ``target`` carry no gradient. Heads that share no parameters get each the gradient
    of its own term (Algorithm 1 accumulates Δ^k per k); a shared torso gets the sum of all n.
    """
    check_choice("loss", loss)
    y = reference_targets(q_online, q_target, s, a, r, s_next, terminated, gamma, target, valid, valid_next)  # (B, n)
    q_taken = torch.stack([q_online(k, s, a).gather(-1, a[:, k, None]).squeeze(-1)
                           for k in range(len(q_online.nvec))], dim=-1)  # (B, n): Q^k(u^k_t, a^k_t)
    td_loss = F.smooth_l1_loss if loss == "huber" else F.mse_loss
    return td_loss(q_taken, y, reduction="none").mean(dim=0).sum()  # the mean over B, the sum over k


@torch.no_grad()
def soft_update(q_target, q_online, tau):
    """θ⁻ ← τ θ + (1 − τ) θ⁻, after every update (the paper's τ 0.005)."""
    for theta_target, theta in zip(q_target.parameters(), q_online.parameters()):
        theta_target.lerp_(theta, tau)  # θ⁻ + τ (θ − θ⁻)


@torch.no_grad()
def hard_update(q_target, q_online):
    """θ⁻ ← θ: the target networks become a copy (DQN's, every C updates)."""
    q_target.load_state_dict(q_online.state_dict())


# ---------------------------------------------------------------------------------------------
# 5. The training loop (Algorithm 1)
# ---------------------------------------------------------------------------------------------


def linear_schedule(step, start, end, duration):
    """ε decays linearly from ``start`` to ``end`` over ``duration`` steps, then stays."""
    if duration == 0:
        return end
    return start + (end - start) * min(step / duration, 1.0)


@torch.no_grad()
def epsilon_greedy_chain(q, s, epsilon, rng):
    """Algorithm 1, lines 5-7: ``a^1, ..., a^n`` one after another, each with probability ε
    uniformly random and otherwise ``argmax Q^k(u^k, ·)``. A random ``a^k`` enters the enriched
    state of every later level like a greedy one. ``s``: (D,). Returns (n,) numpy integers."""
    a = torch.zeros((1, len(q.nvec)), dtype=torch.long)
    for k, K in enumerate(q.nvec):
        a[0, k] = int(rng.integers(K)) if rng.random() < epsilon else q(k, s[None], a).argmax(dim=-1)[0]
    return a[0].numpy()


def reference_train(env, steps=10_000, hidden=(64, 64), lr=1e-3, gamma=0.99, tau=0.005, batch_size=32,
                    buffer_size=50_000, learning_starts=500, eps_start=1.0, eps_end=0.1, eps_decay_steps=3_000,
                    target="paper", loss="huber", seed=0):
    """Deep MAN on any gymnasium env with a flat Box observation and a MultiDiscrete action:
    Algorithm 1 with the reference networks, a plain replay memory and the soft target update.
    The first ``learning_starts`` steps act uniformly at random; then ε falls linearly from
    ``eps_start`` to ``eps_end`` over ``eps_decay_steps`` steps. Returns the online networks.
    (The engineering part's :class:`Trainer` is the same loop, fast, with checkpoints.)"""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    nvec = [int(K) for K in env.action_space.nvec]
    q_online = ReferenceQNetworks(env.observation_space.shape[0], nvec, hidden)  # θ^1..θ^n
    q_target = copy.deepcopy(q_online).requires_grad_(False)  # θ⁻
    optimizer = torch.optim.Adam(q_online.parameters(), lr=lr)
    replay, oldest = [], 0  # (s, a, r, s', D); once full, each new one replaces the oldest
    s, _ = env.reset(seed=seed)
    for t in range(steps):
        epsilon = 1.0 if t < learning_starts else linear_schedule(t - learning_starts, eps_start, eps_end, eps_decay_steps)
        a = epsilon_greedy_chain(q_online, torch.as_tensor(s, dtype=torch.float32), epsilon, rng)
        s_next, r, terminated, truncated, _ = env.step(a)
        # s_next is the true s_{t+1} even at a time limit, which bootstraps: only D_t cuts
        if len(replay) < buffer_size:
            replay.append((s, a, r, s_next, terminated))
        else:
            replay[oldest], oldest = (s, a, r, s_next, terminated), (oldest + 1) % buffer_size
        s = env.reset()[0] if terminated or truncated else s_next
        if t >= learning_starts:
            batch = [replay[i] for i in rng.integers(len(replay), size=batch_size)]
            s_b, a_b, r_b, s_next_b, d_b = (torch.as_tensor(np.array(x), dtype=dtype) for x, dtype in zip(
                zip(*batch), (torch.float32, torch.long, torch.float32, torch.float32, torch.float32)))
            loss_t = reference_loss(q_online, q_target, s_b, a_b, r_b, s_next_b, d_b, gamma, target, loss)  # Eq. (8)
            optimizer.zero_grad()
            loss_t.backward()
            optimizer.step()
            soft_update(q_target, q_online, tau)
    return q_online


# ============================================================== END REFERENCE ================

import os
import pickle
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import gymnasium as gym

__version__ = "0.1.0"
# The format of Trainer.state_dict (checkpoint.pt). Bump it when the state's shape changes, and
# when a run resumed from an older checkpoint would go on otherwise than it started (format 3:
# the burn-in, whose ε schedule moved, and the Replayed envs), so that --resume refuses it.
CHECKPOINT_FORMAT = 3


# =============================================================================================
# Engineering, not in the paper: speed, the agent and the trainer, Atari, masks, memory,
# settings, events, train()
# =============================================================================================


# ---------------------------------------------------------------------------------------------
# The agent: MAN, DQN, Double DQN and branch on the stacked networks
# ---------------------------------------------------------------------------------------------


class Agent:
    """MAN, DQN, Double DQN and Action Branching as one agent: they differ in the heads and
    the target only.

    - ``man``: n networks, ``Q^k`` over ``u^k`` with ``K^k`` outputs; the target is chosen by
      ``target`` (``paper``, ``code``, ``chain``), each level evaluated Double-DQN style.
    - ``dqn`` / ``ddqn``: one network over the flat product action (``prod(K^k)`` outputs,
      mixed-radix index); target :func:`dqn_target` / :func:`ddqn_target`.
    - ``branch``: the ablation of the enriched state (BDQ, Tavakoli et al. 2018, without its
      dueling head): n heads with ``K^k`` outputs over ``φ(s)`` alone, on one shared torso;
      target :func:`branch_target`.

    MAN with one sub-action is Double DQN exactly (tested). The networks are :class:`QNetworks`,
    the fast equivalent of :class:`ReferenceQNetworks`. ``act(obs, explore)`` is ε-greedy
    with ``self.epsilon``, which the training loop schedules: per sub-action (``explore="sub"``,
    Algorithm 1) or once per joint action (``"joint"``, as DQN explores). ``obs_dim`` is the
    length of a flat observation, or the (C, H, W) shape of a stack of frames (Nature CNN
    torsos, see :class:`QNetworks`). Where the env gives action masks, acting and every greedy
    max of the targets run over the valid actions only.
    """

    def __init__(self, obs_dim, nvec, agent="man", target="paper", hidden=(128, 128), lr=1e-3,
                 gamma=0.99, tau=0.005, target_update_every=0, loss="huber", device="cpu", seed=0,
                 shared_torso=False, adam_eps=1e-8, explore="sub", compile=False):
        for name, value in (("agent", agent), ("target", target), ("loss", loss), ("explore", explore)):
            check_choice(name, value)
        self.kind, self.target, self.loss, self.explore = agent, target, loss, explore
        self.factored = agent in ("man", "branch")  # a head per sub-action, not one flat head
        self.env_nvec = tuple(int(K) for K in nvec)
        self.nvec = self.env_nvec if self.factored else (math.prod(self.env_nvec),)
        self.n = len(self.nvec)
        if not self.factored:
            check_flat_head(self.nvec[0], hidden[-1], memory_bytes(device))
        self.gamma, self.tau, self.target_update_every = gamma, tau, target_update_every
        self.device = torch.device(device)
        branch = agent == "branch"
        with torch.random.fork_rng(devices=[]):  # the one seeding point of the weights
            torch.manual_seed(seed)
            self.q_online = QNetworks(obs_dim, self.nvec, hidden, shared_torso or branch,
                                      enriched=not branch).to(self.device)
        self.q_target = copy.deepcopy(self.q_online).requires_grad_(False)
        # fused Adam: one kernel for all parameters (README, *Speed*)
        self.optimizer = torch.optim.Adam(self.q_online.parameters(), lr=lr, eps=adam_eps, fused=True)
        self.rng = np.random.default_rng(seed)  # exploration
        self.epsilon = 1.0
        self.updates = 0
        # compile=True: the loss (targets, forward, and so its backward) through torch.compile,
        # with CUDA graphs on a GPU; the same results within float rounding (README, *Speed*)
        self.compiled_loss = self.td_loss if not compile else torch.compile(
            self.td_loss, mode="reduce-overhead" if self.device.type == "cuda" else None)

    # -- acting: Algorithm 1, lines 5-7 -------------------------------------------------------

    @torch.no_grad()
    def chain(self, s, explored=None, valid=None):
        """The sub-actions one after another (Algorithm 1, lines 5-7): ``a^k = explored(k)``,
        a sub-action chosen at random, or where that is None the greedy ``argmax Q^k(u^k, ·; θ)``
        at ``u^k = (s, a^1, ..., a^{k-1})`` (Definition 2) over the actions that ``valid``
        (from :meth:`valid`) allows. Acting (ε-greedy) and the greedy chain of the targets
        (``explored=None``) both choose here. ``s``: (B, *obs_shape). Returns (B, n) long."""
        net, B = self.q_online, s.shape[0]
        phi = None  # (n, B, F), computed at the first greedy choice: a CNN costs milliseconds
        u = torch.zeros((B, net.width), device=s.device)  # φ^k(s), then the codes of a^1..a^{k-1}
        a = []
        for k in range(self.n):
            a_k = None if explored is None else explored(k)
            if a_k is None:  # greedy
                phi = net.encode(s) if phi is None else phi
                u[:, : net.features] = phi[k]
                a_k = masked(net.level(k, u), None if valid is None else valid[k]).argmax(dim=-1)  # (B,)
            else:  # a random a^k
                a_k = torch.full((B,), a_k, dtype=torch.long, device=s.device)
            a.append(a_k)
            if k < self.n - 1 and net.enriched:
                u.scatter_(1, (net.offsets[k] + a_k)[:, None], 1.0)  # u^{k+1} = (u^k, a^k)
        return torch.stack(a, dim=1)

    def greedy(self, s, valid=None):
        """The greedy chain of the online nets, ``A^k = argmax Q^k((s, A^{1:k-1}); θ^k)``
        (Algorithm 1, the argmax line): (B, *obs_shape) -> (B, n) long."""
        return self.chain(s, None, valid)

    @torch.no_grad()
    def act(self, obs, explore=True, mask=None) -> np.ndarray:
        """Choose ``a^1, ..., a^n`` one after another, ε-greedily per sub-action or per joint
        action (``self.explore``); returns the env action (sub-actions, whatever head the
        agent has). ``mask``: the valid sub-actions, :func:`env_mask` of the env's info, or None."""
        s = torch.as_tensor(np.asarray(obs), device=self.device)[None]  # (1, *obs_shape)
        valid = None if mask is None else self.valid(torch.as_tensor(mask, device=self.device)[None])
        # "joint": one draw for the whole action; "sub": one per sub-action (the same for DQN)
        joint = explore and self.explore == "joint" and self.rng.random() < self.epsilon

        def explored(k):  # π^k(u^k) explores with probability ε: a uniformly random (valid) a^k
            if joint or explore and self.explore == "sub" and self.rng.random() < self.epsilon:
                if valid is None:
                    return int(self.rng.integers(self.nvec[k]))
                return int(self.rng.choice(np.flatnonzero(valid[k, 0, : self.nvec[k]].cpu().numpy())))  # a valid one
            return None  # the greedy a^k

        a = self.chain(s, explored, valid)[0].cpu().numpy()  # (n,)
        return a if self.factored else split_index(int(a[0]), self.env_nvec)

    # -- the targets: Algorithm 1's y^k line ------------------------------------------------------

    @torch.no_grad()
    def targets(self, s, a, r, s_next, terminated, mask=None, mask_next=None):
        """``y^k`` for every level: (B, n). ``a`` are the head's actions (flat for DQN);
        ``mask``, ``mask_next``: the env's masks of s and s' (see :class:`Batch`), or None."""
        valid_next = self.valid(mask_next)
        if self.kind == "man":
            return self.man_targets(s, a, r, s_next, terminated, mask, valid_next)
        if self.kind == "branch":  # the heads ignore the prefix: the greedy chain is each head's argmax
            return branch_target(r, terminated, self.gamma, self.greedy_values(s_next, valid_next))
        valid_flat = None if valid_next is None else valid_next[0]  # one flat head
        q_next_target = self.q_target(self.q_target.encode(s_next))[0]  # (B, K)
        if self.kind == "dqn":
            return dqn_target(r, terminated, self.gamma, masked(q_next_target, valid_flat))[:, None]
        q_next_online = masked(self.q_online(self.q_online.encode(s_next))[0], valid_flat)  # (B, K)
        return ddqn_target(r, terminated, self.gamma, q_next_online, q_next_target)[:, None]

    def man_targets(self, s, a, r, s_next, terminated, mask, valid_next):
        """``y^k = r_t + γ (1 − D_t) Q^j(u^j_{t+1}, A^j; θ⁻)``, j = 1 + (k mod n) (Algorithm 1,
        Eq. (7)), each level's value evaluated Double-DQN style; the readings differ in the
        prefix that ``u^j_{t+1}`` carries."""
        if self.target == "paper":  # the greedy chain A_next at s_{t+1}
            return man_target(r, terminated, self.gamma, self.greedy_values(s_next, valid_next))
        if self.target == "code":  # the transition's own a^{1:j-1}_t
            return man_target(r, terminated, self.gamma, self.prefix_values(s_next, a, valid_next))
        # "chain": Definition 3 within the step, Eq. (6) across it
        v1_next = self.prefix_values(s_next, a, valid_next)[:, 0]  # u^1_{t+1} = s_{t+1}: no prefix
        return chain_target(r, terminated, self.gamma, self.prefix_values(s, a, self.valid(mask)), v1_next)

    def greedy_values(self, s, valid=None):
        """``v[:, k] = Q^k(u^k, A^k; θ⁻^k)`` along the greedy chain ``A`` of the online nets:
        the online nets select, the target nets evaluate. (B, *obs_shape) -> (B, n)."""
        A = self.greedy(s, valid)  # (B, n)
        q = self.q_target(self.q_target.enrich(s, A))  # (n, B, max K)
        return q.gather(-1, A.T[..., None]).squeeze(-1).T  # (B, n)

    def prefix_values(self, s, prefix, valid=None):
        """``v[:, k] = Q^k(u^k, A^k; θ⁻^k)`` with ``u^k`` carrying ``prefix[:, :k-1]`` and
        ``A^k = argmax Q^k(u^k, ·; θ^k)`` over the valid actions (:func:`double_q`). (B, n)."""
        q_online = masked(self.q_online(self.q_online.enrich(s, prefix)), valid)  # (n, B, max K)
        return double_q(q_online, self.q_target(self.q_target.enrich(s, prefix))).T  # (B, n)

    # -- learning ----------------------------------------------------------------------------

    def update(self, batch: Batch) -> float:
        """One gradient step on the loss of Section IV-B (Eq. (8)) for all n networks; returns it.

        ``L = sum_k E[(y^k − Q^k(u^k_t, a^k_t))^2]``: networks with torsos of their own share
        no parameters, so the sum gives each ``θ^k`` the gradient of its own loss (Algorithm 1
        accumulates Δ^k per k); a shared torso gets the sum of the n gradients.
        """
        s, a_env, r, s_next, terminated, mask, mask_next = (
            None if x is None else torch.as_tensor(x, device=self.device) for x in batch)
        a = a_env if self.factored else flat_index(a_env, self.env_nvec)[:, None]  # (B, n)
        loss = self.compiled_loss(s, a, r, s_next, terminated, mask, mask_next)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        self.updates += 1
        self.update_target()
        return loss.item()

    def td_loss(self, s, a, r, s_next, terminated, mask, mask_next):
        """``sum_k mean_B (y^k − Q^k(u^k_t, a^k_t))²`` (Huber or squared), ``a``: the head's actions."""
        y = self.targets(s, a, r, s_next, terminated, mask, mask_next)  # (B, n)
        q = self.q_online(self.q_online.enrich(s, a))  # (n, B, max K)
        q_taken = q.gather(-1, a.T[..., None]).squeeze(-1).T  # (B, n): Q^k(u^k_t, a^k_t)
        td_loss = F.smooth_l1_loss if self.loss == "huber" else F.mse_loss
        loss = td_loss(q_taken, y, reduction="none").mean(dim=0).sum()
        return loss

    @torch.no_grad()
    def update_target(self):
        """θ⁻ ← τ θ + (1 − τ) θ⁻ after every update, or θ⁻ ← θ every C updates when
        ``target_update_every = C > 0`` (Algorithm 1, last lines)."""
        if self.target_update_every > 0:
            if self.updates % self.target_update_every == 0:
                hard_update(self.q_target, self.q_online)
            return
        soft_update(self.q_target, self.q_online, self.tau)

    # -- engineering: action masks and saved state ---------------------------------------------

    def valid(self, mask):
        """The valid outputs of each head from the env's mask of sub-actions (see
        :class:`Batch`): (B, K^1 + ... + K^n) bool -> (n, B, max K) bool; None stays None."""
        if mask is None:
            return None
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

    s: np.ndarray  # (B, *obs_shape): float32, or uint8 frames
    a: np.ndarray  # (B, n) int64: the sub-actions a^1..a^n
    r: np.ndarray  # (B,) float32
    s_next: np.ndarray  # (B, *obs_shape)
    terminated: np.ndarray  # (B,) float32: 1 where s' is terminal (not merely truncated)
    mask: np.ndarray | None = None  # (B, K^1 + ... + K^n) bool: the valid sub-actions at s
    mask_next: np.ndarray | None = None  # the same at s'


class ReplayBuffer:
    """Uniform experience replay (Section III-A) in preallocated numpy arrays.

    ``mask_dim > 0`` also keeps the action masks of s and s' (K^1 + ... + K^n bools each), so
    that the greedy max of a target runs over the actions that were valid at s'.
    """

    def __init__(self, capacity, obs_dim, n, mask_dim=0):
        self.fields = ["s", "a", "r", "s_next", "terminated"] + (["mask", "mask_next"] if mask_dim else [])
        self.s = np.zeros((capacity, obs_dim), np.float32)
        self.a = np.zeros((capacity, n), np.int64)
        self.r = np.zeros(capacity, np.float32)
        self.s_next = np.zeros((capacity, obs_dim), np.float32)
        self.terminated = np.zeros(capacity, np.float32)
        if mask_dim:
            self.mask = np.zeros((capacity, mask_dim), bool)
            self.mask_next = np.zeros((capacity, mask_dim), bool)
        self.capacity, self.size, self.pos = capacity, 0, 0

    def add(self, s, a, r, s_next, terminated, mask=None, mask_next=None):
        i = self.pos
        self.s[i], self.a[i], self.r[i], self.s_next[i], self.terminated[i] = (
            np.ravel(s), a, r, np.ravel(s_next), terminated)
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
    """The one training loop for every agent (Algorithm 1): act, store, sample, update.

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
        obs_shape, nvec = env_spaces(env)
        self.obs, info = env.reset(seed=config.seed)  # the episode under way
        self.mask = env_mask(info)  # the valid sub-actions at self.obs; None: every one is
        self.buffer = make_buffer(config.buffer_size, obs_shape, nvec, masked=self.mask is not None)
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
            # the burn-in is uniformly random (ε = 1); the decay starts where learning does
            agent.epsilon = 1.0 if self.step < c.learning_starts else linear_schedule(
                self.step - c.learning_starts, c.eps_start, c.eps_end, c.eps_decay_steps)
            a = agent.act(self.obs, mask=self.mask)
            obs_next, reward, terminated, truncated, info = self.env.step(env_action(self.env.action_space, a))
            mask_next = env_mask(info)
            # obs_next is the true s_{t+1} even at truncation, which bootstraps (only D_t cuts)
            self.buffer.add(self.obs, a, reward, obs_next, terminated, self.mask, mask_next)
            self.step += 1
            self.episode_return += float(reward)
            self.episode_length += 1
            if self.step > c.learning_starts and self.step % c.train_every == 0:
                self.last_loss = agent.update(self.buffer.sample(c.batch_size, self.rng))
                if not math.isfinite(self.last_loss):
                    raise Diverged(f"the loss became {self.last_loss} at step {self.step}")
            self.obs, self.mask = obs_next, mask_next
            if terminated or truncated:
                self.episode += 1
                emit(Episode(self.step, self.episode, self.episode_return, self.episode_length,
                             success(info), dict(info.get("episode_metrics", {}))))
                self.obs, info = self.env.reset()
                self.mask = env_mask(info)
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
# The networks' fast path: stacked heads, the Nature CNN torsos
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
    """``Q^1, ..., Q^n``: network k maps the enriched state ``u^k`` to ``K^k`` values. DQN and
    Double DQN use it with n = 1 and ``K^1 = prod(K^k)``.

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
    :class:`ReferenceQNetworks` (tested); the speed-up is measured in README, *Speed*.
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
        """The (weight, bias) of each layer. Read from the ParameterLists' own dicts: indexing
        or iterating a ParameterList costs some microseconds a layer, as much as the layer's
        matmul in a batch-1 head, and acting evaluates one head after another."""
        return list(zip(self.weights._parameters.values(), self.biases._parameters.values()))

    def encode(self, s):
        """``φ^k(s)`` for every k: (B, *obs_shape) -> (n, B, F). A view, not n copies, where the
        torso is shared or the identity."""
        phi = s.float()[None] if self.torso is None else self.torso(s)  # (1 or n, B, F)
        return phi.expand(self.n, -1, -1)

    def enrich(self, s, a):
        """``u^k = (φ^k(s), a^1, ..., a^{k-1})`` for every k at once, zero-padded to one width:
        :func:`enrich` (Definition 2) of each level, stacked. ``s``: (B, *obs_shape); ``a``:
        (B, n) long. Returns (n, B, width)."""
        phi = self.encode(s)  # (n, B, F)
        if not self.enriched:
            return phi  # u^k = φ(s)
        codes = torch.zeros((s.shape[0], self.width - self.features), dtype=phi.dtype, device=phi.device)
        codes.scatter_(1, a[:, :-1] + self.code_offsets, 1.0)  # (B, codes): a^{1:n-1}
        codes = codes[None] * self.code_mask[:, None, :]  # (n, B, codes): u^k keeps a^{1:k-1} only
        return torch.cat([phi, codes], dim=-1)

    def forward(self, u):
        """``Q^k(u^k, ·)`` for every k at once: (n, B, width) -> (n, B, max K), -inf past K^k."""
        h, layers = u, self.layers()
        for layer, (weight, bias) in enumerate(layers):
            h = torch.baddbmm(bias, h, weight)  # (n, B, out): n matmuls in one call
            if layer < len(layers) - 1:
                h = torch.relu(h)
        # the padding past K^k; where there is none, not a pass over every output for nothing
        # (a sixth of a DQN update on HalfCheetah's 15,625 outputs)
        return h.masked_fill(~self.valid[:, None, :], -math.inf) if self.padded else h

    def level(self, k, u_k):
        """``Q^{k+1}(u^{k+1}, ·)`` of one head: (B, width) -> (B, K^{k+1})."""
        h, layers = u_k, self.layers()
        for layer, (weight, bias) in enumerate(layers):
            h = torch.addmm(bias[k], h, weight[k])  # (B, out)
            if layer < len(layers) - 1:
                h = torch.relu(h)
        return h[:, : self.nvec[k]]


# ---------------------------------------------------------------------------------------------
# Action masks
# ---------------------------------------------------------------------------------------------


def env_mask(info) -> np.ndarray | None:
    """``info["action_mask"]`` (one int8 array per sub-action, the format of
    ``MultiDiscrete.sample(mask=...)``) as one bool vector (K^1 + ... + K^n), or None."""
    mask = info.get("action_mask")
    return None if mask is None else np.concatenate(mask).astype(bool)


def joint_mask(masks):
    """Valid joint actions from per-sub-action masks: ``a`` is valid when every ``a^k`` is.

    ``masks``: n tensors (B, K^k) bool. Returns (B, prod K^k) bool, in :func:`flat_index` order.
    """
    joint = masks[0]
    for mask_k in masks[1:]:
        joint = (joint[:, :, None] & mask_k[:, None, :]).flatten(1)  # (B, K^1...K^k)
    return joint


def masked(q, valid):
    """:func:`masked_values` for the stacked heads: ``valid`` may have more columns than ``q``
    (the padding of heads with fewer than max K outputs), of which the first ones count."""
    return masked_values(q, None if valid is None else valid[..., : q.shape[-1]])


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


def make_buffer(capacity, obs_shape, nvec, masked) -> "ReplayBuffer | FrameReplayBuffer":
    """The replay buffer for these spaces: frames are stored once each (:class:`FrameReplayBuffer`)."""
    if len(obs_shape) == 1:
        return ReplayBuffer(capacity, obs_shape[0], len(nvec), sum(nvec) if masked else 0)
    if masked:
        raise ValueError("action masks are not supported with frame observations")
    return FrameReplayBuffer(capacity, obs_shape, len(nvec))


def buffer_bytes(buffer) -> int:
    """The memory a replay buffer takes once full: the sizes of its arrays. ``np.zeros``
    allocates lazily, so a buffer just made takes none of it yet."""
    return sum(array.nbytes for array in vars(buffer).values() if isinstance(array, np.ndarray))


def memory_bytes(device="cpu") -> int | None:
    """The memory of ``device``: the GPU's, or the machine's RAM (None where unknown)."""
    device = torch.device(device)
    if device.type == "cuda":
        return torch.cuda.get_device_properties(device).total_memory
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (AttributeError, ValueError, OSError):
        return None


def check_flat_head(joint_actions, width, memory):
    """Raise ValueError, before anything is allocated, if a flat head of ``joint_actions``
    outputs over ``width`` features cannot be trained in ``memory`` bytes (None: unknown):
    float32 weights and biases, their gradient, Adam's two moments and the target copy make
    five copies."""
    need = 5 * 4 * joint_actions * (width + 1)
    if memory is not None and need > memory:
        raise ValueError(f"the flat head would have {joint_actions:,} outputs, {joint_actions * (width + 1):,} "
                         f"parameters: about {need / 1e9:,.1f} GB to train, more than the {memory / 1e9:,.1f} GB "
                         "of this machine; MAN and branch have a head per sub-action instead")


# ---------------------------------------------------------------------------------------------
# Settings, spaces and presets
# ---------------------------------------------------------------------------------------------


@dataclass
class Config:
    """Every setting of a run. Defaults follow the paper (Section V-A) except where noted.

    Each field's docstring is its one declaration: the first paragraph is the help of its
    ``man train`` option and its row in the README's table of options (harness/settings.py
    reads it; a test holds the table to it)."""

    agent: str = "man"
    """The agent: ``man``; the flat baselines ``dqn`` and ``ddqn`` (Double DQN); or ``branch``,
    MAN without the enriched state (independent heads on a shared torso)."""
    target: str = "paper"
    """Reading of the MAN target: ``paper`` (Algorithm 1), ``code`` (the authors' code) or
    ``chain`` (Definition 3) (README: 'The target')."""
    steps: int = 30_000
    """Environment steps (the maze: 60,000; its sparse reward and any other env: 30,000).

    Smaller than a paper run, so that a 6-D maze takes minutes."""
    hidden: tuple[int, ...] = (128, 128)
    """Hidden widths of each Q-network's head, comma-separated (Atari: 512, after the Nature CNN).

    The paper's maze networks: 256-512-256 (``Config.paper()``)."""
    shared_torso: bool = False
    """One torso for all sub-action heads: the Nature CNN on frames, the first hidden layer on
    flat observations (``branch`` always shares)."""
    lr: float = 1e-4
    """Adam learning rate.

    The best of a sweep over 3e-5..3e-3 for all four agents on the 4-D maze (REPRODUCTION.md).
    The authors' maze code: 1e-3 for MAN, 1e-5 for DQN."""
    adam_eps: float = 1e-8
    """Adam's ε (Atari: 1.5e-4)."""
    gamma: float = 0.99
    """Discount γ (the maze's 0.5 is for its shaped reward; ``--reward sparse``, stack, Atari and
    any other env: 0.99)."""
    tau: float = 0.005
    """Soft target update θ⁻ ← τθ + (1 − τ)θ⁻ after every gradient step."""
    target_update_every: int = 0
    """If > 0: a hard target copy every that many updates instead of the soft update."""
    batch_size: int = 32
    """Minibatch size B."""
    buffer_size: int = 100_000
    """Replay capacity."""
    learning_starts: int = 1_000
    """The burn-in: steps of uniformly random (valid) actions before the first update; ε
    decays from there.

    The authors' code: a 10k random burn-in."""
    train_every: int = 1
    """Environment steps per gradient update."""
    eps_start: float = 1.0
    """ε when the burn-in ends and the decay begins."""
    eps_end: float = 0.1
    """ε after the decay."""
    eps_decay_steps: int = 10_000
    """Steps of the linear decay of ε, from the end of the burn-in on."""
    explore: str = "sub"
    """ε-greedy per sub-action (``sub``, Algorithm 1) or per joint action (``joint``: the whole
    action random or the whole greedy chain, as DQN explores)."""
    loss: str = "huber"
    """The TD loss: ``huber`` or ``mse`` (the paper's).

    Huber learns the maze far better (README, *Defaults that depart from the paper*)."""
    eval_every: int = 5_000
    """An evaluation every that many steps (0: only at the end)."""
    eval_episodes: int = 100
    """Episodes per evaluation."""
    eval_steps: int = 0
    """If > 0, each evaluation also plays whole episodes until this many steps (the locomotion
    benchmark: 5000)."""
    eval_epsilon: float = 0.0
    """ε of the evaluation episodes (0: greedy; the Atari protocol: 0.05)."""
    checkpoint_every: int = 0
    """A checkpoint every that many steps (0: only on Ctrl-C and at the end).

    In Python, a :class:`Checkpoint` event every that many steps (0: never), whose receiver
    saves ``Trainer.state_dict()``."""
    eval_seed: int = 1_000_000
    """Evaluation episode i resets its env with seed EVAL_SEED + i.

    Every evaluation, of every run and agent, sees the same episodes."""
    seed: int = 0
    """Seeds the weights, exploration, replay sampling and the training env."""
    compile: bool = False
    """Compile the update with ``torch.compile`` (a GPU: CUDA graphs): faster after seconds to
    minutes of compiling; results equal to float rounding, not bit for bit (README: 'Speed')."""
    device: str = "auto"
    """``auto`` (cuda when available), ``cpu`` or ``cuda``."""

    @classmethod
    def maze(cls, **overrides) -> "Config":
        """The maze's defaults (``man train maze``), chosen by a sweep over γ and the maze's
        observation on the 6-D maze (REPRODUCTION.md, *The maze defaults*): γ 0.5 and 60k
        steps. The shaped reward makes the myopic policy optimal, and at γ 0.99 the value gaps
        between moves drown in TD noise. The observation belongs to the env, not to a Config:
        ``man train maze`` makes ``MazeEnv(obs="relative")``, whose default is ``"paper"``."""
        return cls(**{"gamma": 0.5, "steps": 60_000, **overrides})

    @classmethod
    def paper(cls, **overrides) -> "Config":
        """The paper's maze setting (Section V-A and the authors' code): 256-512-256, MSE,
        a 10k-step burn-in."""
        return cls(**{"hidden": (256, 512, 256), "loss": "mse", "learning_starts": 10_000,
                      **overrides})

    @classmethod
    def stack(cls, **overrides) -> "Config":
        """Block stacking (Section V-B) as the authors train it: 20k steps, Adam 3e-4, soft
        target τ 0.005, ε 1 → 0.1 over 10k steps; evaluations every 2k steps."""
        return cls(**{"steps": 20_000, "lr": 3e-4, "eval_every": 2_000, **overrides})

    @classmethod
    def atari(cls, **overrides) -> "Config":
        """Atari (Section V-C) after van Hasselt et al. 2016 and the paper: Nature CNN with a
        512-unit layer, Adam 6.25e-5 (ε 1.5e-4), 10M agent steps, replay 1M, learning from 50k,
        one update every 4 agent steps, a hard target copy every 10k agent steps (2,500
        updates), ε 1 → 0.1 over 1M agent steps; evaluation at ε = 0.05. Huber loss: the
        DQN papers' error clipping. Checkpoints every 250k steps: each holds the replay memory,
        about 7 KB per transition."""
        return cls(**{"steps": 10_000_000, "hidden": (512,), "lr": 6.25e-5, "adam_eps": 1.5e-4,
                      "buffer_size": 1_000_000, "learning_starts": 50_000, "train_every": 4,
                      "target_update_every": 2_500, "eps_decay_steps": 1_000_000, "eval_every": 250_000,
                      "eval_episodes": 10, "eval_epsilon": 0.05, "checkpoint_every": 250_000, **overrides})

    @classmethod
    def locomotion(cls, **overrides) -> "Config":
        """Continuous control with each action dimension discretised (``man train ENV --bins K``,
        the PyBullet locomotion benchmark): the published BDQN settings (Tavakoli et al.
        2018) and protocol, with Adam 3e-4 and the MSE loss chosen by a sweep (REPRODUCTION.md,
        *Beyond the paper: continuous control*): 300k steps; batch 64, replay 100k, learning
        from 10k, ε 1 → 0.05 over 50k steps, a hard target copy every 2,000 updates; after
        every 10k steps an evaluation of at least 5,000 steps at ε 0.001."""
        return cls(**{"steps": 300_000, "lr": 3e-4, "loss": "mse", "batch_size": 64, "buffer_size": 100_000,
                      "learning_starts": 10_000, "eps_end": 0.05, "eps_decay_steps": 50_000, "target_update_every": 2_000,
                      "eval_every": 10_000, "eval_episodes": 1, "eval_steps": 5_000, "eval_epsilon": 0.001,
                      **overrides})

    def validate(self):
        """Raise ValueError naming the first setting that cannot run."""
        for name in CHOICES:
            check_choice(name, getattr(self, name))
        positive = ("steps", "batch_size", "buffer_size", "train_every", "eval_episodes")
        for name in positive:
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be at least 1, not {getattr(self, name)}")
        for name in ("learning_starts", "eps_decay_steps", "eval_every", "eval_steps", "target_update_every",
                     "checkpoint_every"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be at least 0, not {getattr(self, name)}")
        for name, value in vars(self).items():
            if isinstance(value, float) and not math.isfinite(value):
                raise ValueError(f"{name} must be a finite number, not {value}")
        if not self.hidden or min(self.hidden) < 1:
            raise ValueError(f"hidden must be one or more positive widths, not {self.hidden}")
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, not {self.lr}")
        if not 0 <= self.gamma <= 1:
            raise ValueError(f"gamma must be in [0, 1], not {self.gamma}")
        if not 0 < self.tau <= 1:
            raise ValueError(f"tau must be in (0, 1], not {self.tau}")
        if not self.adam_eps > 0:
            raise ValueError(f"adam_eps must be positive, not {self.adam_eps}")
        for name in ("eps_start", "eps_end", "eval_epsilon"):
            if not 0 <= getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in [0, 1], not {getattr(self, name)}")
        check_device(self.device)


def check_device(device: str):
    """Raise ValueError unless ``device`` is auto, cpu or cuda[:N] and, for cuda, torch sees one."""
    if device not in ("auto", "cpu") and not device.startswith("cuda"):
        raise ValueError(f"device must be auto, cpu or cuda[:N], not {device!r}")
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ValueError("device cuda was asked for, but torch sees no CUDA device")


def resolve_device(device: str) -> str:
    """``auto`` -> ``cuda`` when torch sees a GPU, else ``cpu``."""
    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    return device


MIN_FRAME = 36  # the smallest height and width that the Nature CNN's three convolutions take


def env_spaces(env) -> tuple[tuple[int, ...], tuple[int, ...]]:
    """``(obs_shape, nvec)`` of an env that MAN can run: a flat Box observation or a (C, H, W)
    uint8 stack of frames, and a MultiDiscrete (or Discrete, one sub-action) action space.
    Raises ValueError otherwise."""
    space = env.action_space
    if isinstance(space, gym.spaces.Discrete):
        nvec = (int(space.n),)
    elif isinstance(space, gym.spaces.MultiDiscrete) and space.nvec.ndim == 1:
        nvec = tuple(int(K) for K in space.nvec)
    else:
        raise ValueError(f"the action space must be Discrete or a flat MultiDiscrete, not {space}")
    obs = env.observation_space
    frames = isinstance(obs, gym.spaces.Box) and len(obs.shape) == 3 and obs.dtype == np.uint8
    if not isinstance(obs, gym.spaces.Box) or not (len(obs.shape) == 1 or frames):
        raise ValueError(f"the observation space must be a flat Box or (C, H, W) uint8 frames, not {obs}")
    if frames and min(obs.shape[1:]) < MIN_FRAME:
        raise ValueError(f"frames of shape {obs.shape} are too small for the Nature CNN, which needs (C, H, W) with H "
                         f"and W at least {MIN_FRAME} (channels-last (H, W, C) frames? man train atari preprocesses them)")
    return tuple(int(d) for d in obs.shape), nvec


def make_agent(env, config: Config) -> Agent:
    """The agent that ``config`` describes, shaped for ``env``'s spaces."""
    obs_shape, nvec = env_spaces(env)
    return Agent(obs_shape, nvec, agent=config.agent, target=config.target, hidden=config.hidden,
                 lr=config.lr, gamma=config.gamma, tau=config.tau,
                 target_update_every=config.target_update_every, loss=config.loss,
                 device=resolve_device(config.device), seed=config.seed,
                 shared_torso=config.shared_torso, adam_eps=config.adam_eps, explore=config.explore,
                 compile=config.compile)


def env_action(space, a):
    """Sub-actions as the env takes them: an int for a Discrete space, else the array."""
    return int(a[0]) if isinstance(space, gym.spaces.Discrete) else a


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
                a = env_action(env.action_space, agent.act(obs, explore=False, mask=env_mask(info)))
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

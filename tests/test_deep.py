"""Equivalence tier: the deep agent against paths that must agree with it."""

import copy
import dataclasses
import itertools

import gymnasium as gym
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from test_training import constant_q  # tests/ is on the path
from torch import nn

import man


def batches(obs_dim, nvec, count, batch_size=16, seed=0):
    rng = np.random.default_rng(seed)
    for _ in range(count):
        yield man.Batch(
            rng.normal(size=(batch_size, obs_dim)).astype(np.float32),
            np.stack([rng.integers(K, size=batch_size) for K in nvec], axis=-1),
            rng.normal(size=batch_size).astype(np.float32),
            rng.normal(size=(batch_size, obs_dim)).astype(np.float32),
            (rng.random(batch_size) < 0.2).astype(np.float32),
        )


def params(agent):
    return [p.detach().clone() for p in agent.q_online.parameters()]


@pytest.mark.parametrize("loss", ["huber", "mse"])
def test_man_with_one_sub_action_is_double_dqn(loss):
    """MAN, N = 1, paper target == Double DQN: same losses, same weights after several updates."""
    mans, ddqn, dqn = (man.Agent(5, (7,), man.Config(agent=kind, hidden=(16, 16), lr=1e-2, loss=loss, seed=3))
                       for kind in ("man", "ddqn", "dqn"))
    for batch in batches(5, (7,), 20):
        loss_man, loss_ddqn = mans.update(batch), ddqn.update(batch)
        dqn.update(batch)
        assert loss_man == pytest.approx(loss_ddqn, rel=1e-6)
    for p_man, p_ddqn in zip(params(mans), params(ddqn)):
        torch.testing.assert_close(p_man, p_ddqn)
    # the test can fail: DQN's max target moves the same start elsewhere
    assert any(not torch.allclose(a, b) for a, b in zip(params(dqn), params(ddqn)))


def separate_mlps(net: man.QNetworks):
    """n plain nn.Sequential MLPs with the weights copied out of the stacked module, whatever
    its head widths (a shared first layer, no enrichment)."""
    mlps = []
    for k, K in enumerate(net.nvec):
        layers = []
        for layer, (weight, bias) in enumerate(zip(net.weights, net.biases)):
            w_in = net.offsets[k] if layer == 0 else weight.shape[1]
            w_out = K if layer == len(net.weights) - 1 else weight.shape[2]
            linear = nn.Linear(w_in, w_out)
            with torch.no_grad():
                linear.weight.copy_(weight[k, :w_in, :w_out].T)
                linear.bias.copy_(bias[k, 0, :w_out])
            layers += [linear, nn.ReLU()]
        mlps.append(nn.Sequential(*layers[:-1]))
    return mlps


def reference_of(net: man.QNetworks) -> man.ReferenceQNetworks:
    """The plain networks of man.ReferenceQNetworks with the weights copied out of the stacked,
    padded module (flat observations; no torso, or the shared first layer)."""
    shared = isinstance(net.torso, man.MLPTorso)
    hidden = tuple(weight.shape[2] for weight in net.weights[:-1])
    obs_dim = net.torso.linear.in_features if shared else net.features
    reference = man.ReferenceQNetworks(obs_dim, net.nvec, (net.features, *hidden) if shared else hidden,
                                       shared_torso=shared)
    with torch.no_grad():
        if shared:
            reference.torso[0].weight.copy_(net.torso.linear.weight)
            reference.torso[0].bias.copy_(net.torso.linear.bias)
        for k, head in enumerate(reference.heads):
            linears = [m for m in head if isinstance(m, nn.Linear)]
            for linear, weight, bias in zip(linears, net.weights, net.biases):
                w_out, w_in = linear.weight.shape
                linear.weight.copy_(weight[k, :w_in, :w_out].T)
                linear.bias.copy_(bias[k, 0, :w_out])
    return reference


def stacked_like(net: man.QNetworks, reference: man.ReferenceQNetworks, grad=False) -> list[torch.Tensor]:
    """The reference networks' weights (or their gradients) laid out as ``net.parameters()``:
    the shared torso's, then each layer's stacked weights and biases, zero in the padding."""
    value = (lambda p: p.grad) if grad else (lambda p: p.detach())
    torso = [value(reference.torso[0].weight),
             value(reference.torso[0].bias)] if isinstance(net.torso, man.MLPTorso) else []
    weights, biases = [torch.zeros_like(w) for w in net.weights], [torch.zeros_like(b) for b in net.biases]
    for k, head in enumerate(reference.heads):
        for layer, linear in enumerate(m for m in head if isinstance(m, nn.Linear)):
            w_out, w_in = linear.weight.shape
            weights[layer][k, :w_in, :w_out] = value(linear.weight).T
            biases[layer][k, 0, :w_out] = value(linear.bias)
    return [*torso, *weights, *biases]


def test_stacked_networks_equal_the_reference_networks():
    """One batched matmul per layer computes exactly n separate MLPs: outputs and gradients, of
    every level at once and of one level (the chains' call)."""
    torch.manual_seed(0)
    net = man.QNetworks(obs_dim=4, nvec=(3, 5, 2), hidden=(8, 6))
    reference = reference_of(net)
    s = torch.randn(10, 4)
    a = torch.stack([torch.randint(K, (10,)) for K in (3, 5, 2)], dim=-1)
    q = net(s, a)  # (3, 10, 5)
    torch.testing.assert_close(q, reference(s, a))  # -inf past K^k in both
    weights = torch.randn(3, 10, 5)
    for k, K in enumerate(net.nvec):
        expected = reference.level(k, reference.encode(s), a.unbind(-1))  # (10, K^k)
        torch.testing.assert_close(q[k, :, :K], expected)
        torch.testing.assert_close(net.level(k, net.encode(s), list(a.unbind(-1))), expected)
        assert torch.isinf(q[k, :, K:]).all()  # padding outputs never win a max
        (expected * weights[k, :, :K]).sum().backward()
    sum((q[k, :, :K] * weights[k, :, :K]).sum() for k, K in enumerate(net.nvec)).backward()
    for k, head in enumerate(reference.heads):
        linears = [m for m in head if isinstance(m, nn.Linear)]
        for layer, linear in enumerate(linears):
            w_in, w_out = linear.weight.shape[1], linear.weight.shape[0]
            grad = net.weights[layer].grad[k]
            torch.testing.assert_close(grad[:w_in, :w_out], linear.weight.grad.T)
            assert (grad[w_in:] == 0).all() and (grad[:, w_out:] == 0).all()  # padding stays zero


@pytest.mark.parametrize("obs_shape", [(4,), (4, 84, 84)], ids=["flat", "frames, a CNN per head"])
def test_one_encoding_serves_any_prefix_in_any_order(obs_shape):
    """level(k, phi, a) is Q^{k+1} at the enriched state of a's first k sub-actions whatever the
    calls before it on the same phi: a chain's codes, kept between its levels, are not another's,
    and each level of a chain reads its own torso's φ^k."""
    torch.manual_seed(0)
    net = man.QNetworks(obs_dim=obs_shape, nvec=(3, 5, 2), hidden=(8,))
    s = torch.randn(6, *obs_shape) if len(obs_shape) == 1 else torch.randint(0, 256, (6, *obs_shape), dtype=torch.uint8)
    a, b = torch.randint(3, (6,)), torch.randint(3, (6,))
    b[b == a] = (a[b == a] + 1) % 3  # b differs from a in every row
    c = torch.randint(5, (6,))
    phi = net.encode(s)
    calls = [(1, [a]), (1, [b]), (2, [a, c]), (2, [b, c]), (0, []), (2, [a, c]), (0, []), (1, [b]), (2, [b, c])]
    for k, prefix in calls:
        torch.testing.assert_close(net.level(k, phi, prefix), net.level(k, net.encode(s), prefix))
    assert not torch.equal(net.level(1, phi, [a]), net.level(1, phi, [b]))  # the test can fail


def test_a_network_whose_parameters_are_replaced_after_use_computes_with_them():
    """The heads' cached views follow the parameters when other tensors replace them: here a load
    that assigns the state's own tensors (a move to another device alike)."""
    torch.manual_seed(0)
    net = man.QNetworks(obs_dim=4, nvec=(3, 2), hidden=(8,))
    s, a = torch.randn(5, 4), torch.randint(3, (5,))
    before = net.level(1, net.encode(s), [a])
    weights = dict(net.named_parameters())
    net.load_state_dict({name: 2 * value if name in weights else value for name, value in net.state_dict().items()},
                        assign=True)
    reference = reference_of(net)
    after = net.level(1, net.encode(s), [a])
    torch.testing.assert_close(after, reference.level(1, reference.encode(s), [a]))
    assert not torch.allclose(after, before)  # the test can fail


def test_the_stacked_enriched_state_is_enrich_of_each_level_padded():
    net = man.QNetworks(obs_dim=3, nvec=(3, 2, 4), hidden=(4,))
    s, a = torch.randn(6, 3), torch.stack([torch.randint(K, (6,)) for K in (3, 2, 4)], dim=-1)
    u = net.enrich(net.encode(s).phi, a)
    for k in range(3):
        u_k = man.enrich(s, a.unbind(-1), k, net.nvec)  # (6, 3 + K^1 + ... + K^{k-1})
        assert u_k.shape[1] == net.offsets[k]
        assert torch.equal(u[k, :, : net.offsets[k]], u_k) and (u[k, :, net.offsets[k]:] == 0).all()


def test_the_agent_chooses_and_targets_as_the_reference_code():
    """The agent's greedy chain and paper target (fast path) equal greedy_chain and
    reference_man_target on plain networks with the same weights."""
    nvec, gamma = (3, 4, 2), 0.9
    agent = man.Agent(5, nvec, man.Config(agent="man", target="paper", hidden=(16, 8), gamma=gamma, seed=1))
    with torch.no_grad():  # a target net apart from the online one
        for p in agent.q_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    online, target = reference_of(agent.q_online), reference_of(agent.q_target)
    batch = next(batches(5, nvec, 1, batch_size=64))
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    assert torch.equal(man.greedy_chain(agent.q_online, s_next), man.greedy_chain(online, s_next))
    for i in range(4):  # acting takes the same chain
        assert agent.act(batch.s_next[i],
                         explore=False).tolist() == man.greedy_chain(online, s_next[i:i + 1])[0].tolist()
    torch.testing.assert_close(agent.targets(s, a, r, s_next, d),
                               man.reference_man_target(online, target, r, s_next, d, gamma))


def test_enriched_state_is_one_hot_of_the_earlier_sub_actions():
    net = man.QNetworks(obs_dim=2, nvec=(3, 2, 4), hidden=(4,))
    s = torch.tensor([[0.5, -0.5]])
    u = net.enrich(net.encode(s).phi, torch.tensor([[2, 1, 3]]))
    assert u[0].tolist() == [[0.5, -0.5, 0, 0, 0, 0, 0]]  # u^1 = s
    assert u[1].tolist() == [[0.5, -0.5, 0, 0, 1, 0, 0]]  # u^2 = (s, a^1 = 2)
    assert u[2].tolist() == [[0.5, -0.5, 0, 0, 1, 0, 1]]  # u^3 = (s, a^1 = 2, a^2 = 1)


def test_act_follows_the_greedy_chain_of_the_batched_targets():
    agent = man.Agent(3, (3, 4, 2), man.Config(hidden=(8,), seed=1))
    s = torch.randn(6, 3)
    chain = man.greedy_chain(agent.q_online, s)
    for i in range(6):
        assert agent.act(s[i].numpy(), explore=False).tolist() == chain[i].tolist()


@pytest.mark.parametrize("target", man.TARGETS)
def test_reward_enters_every_level_except_in_the_chain_reading(target):
    agent = man.Agent(3, (3, 3, 3), man.Config(hidden=(8,), target=target, seed=2))
    (batch,) = batches(3, (3, 3, 3), 1)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    change = agent.targets(s, a, r + 1.0, s_next, d) - agent.targets(s, a, r, s_next, d)
    expected = torch.ones_like(change) if target != "chain" else torch.tensor([0.0, 0.0, 1.0]).expand_as(change)
    torch.testing.assert_close(change, expected)


def test_dqn_acts_in_sub_actions():
    agent = man.Agent(2, (3, 3, 3), man.Config(agent="dqn", hidden=(8,)))
    assert agent.nvec == (27,)
    action = agent.act(np.zeros(2, np.float32), explore=False)
    assert action.shape == (3,) and all(0 <= x < 3 for x in action)


def test_grouped_cnn_torsos_equal_separate_cnns():
    """n Nature CNNs as one grouped convolution per layer: the outputs and gradients of n separate CNNs."""
    torch.manual_seed(0)
    torso = man.NatureCNN((4, 84, 84), copies=2)
    separate = []
    for g in range(2):
        convs = [nn.Conv2d(c.in_channels // 2, c.out_channels // 2, c.kernel_size, c.stride) for c in torso.convs]
        for conv, grouped in zip(convs, torso.convs):
            out = conv.out_channels
            conv.weight.data.copy_(grouped.weight.data[g * out:(g + 1) * out])
            conv.bias.data.copy_(grouped.bias.data[g * out:(g + 1) * out])
        separate.append(nn.Sequential(convs[0], nn.ReLU(), convs[1], nn.ReLU(), convs[2], nn.ReLU(), nn.Flatten()))
    frames = torch.randint(0, 256, (3, 4, 84, 84), dtype=torch.uint8)
    phi = torso(frames)  # (2, 3, 3136)
    assert phi.shape == (2, 3, 3136) and torso.features == 3136
    weights = torch.randn(2, 3, 3136)
    (phi * weights).sum().backward()
    for g, cnn in enumerate(separate):
        expected = cnn(frames.float() / 255)
        torch.testing.assert_close(phi[g], expected)
        (expected * weights[g]).sum().backward()
        for conv, grouped in zip(cnn[::2], torso.convs):
            out = conv.out_channels
            torch.testing.assert_close(grouped.weight.grad[g * out:(g + 1) * out], conv.weight.grad)


def test_shared_torso_has_one_cnn_and_trains_on_frames():
    separate, shared = (man.Agent((4, 84, 84), (9, 2), man.Config(hidden=(16,), lr=1e-3, seed=0, shared_torso=shared))
                        for shared in (False, True))
    count = lambda agent: sum(p.numel() for p in agent.q_online.torso.parameters())  # noqa: E731
    assert count(separate) == 2 * count(shared)
    rng = np.random.default_rng(0)
    frames = lambda: rng.integers(0, 256, (8, 4, 84, 84), dtype=np.uint8)  # noqa: E731
    batch = man.Batch(frames(), np.stack([rng.integers(9, size=8), rng.integers(2, size=8)], -1),
                      rng.normal(size=8).astype(np.float32), frames(), np.zeros(8, np.float32))
    for agent in (separate, shared):
        before = [p.clone() for p in agent.q_online.torso.parameters()]
        assert np.isfinite(agent.update(batch))
        assert all(not torch.equal(b, p) for b, p in zip(before, agent.q_online.torso.parameters()))
        action = agent.act(batch.s[0], explore=False)
        assert action.shape == (2,) and 0 <= action[0] < 9 and 0 <= action[1] < 2


def test_joint_mask_follows_the_flat_index():
    masks = [torch.tensor([[True, False, True]]), torch.tensor([[False, True]])]
    joint = man.joint_mask(masks)[0]
    for a1 in range(3):
        for a2 in range(2):
            assert joint[man.flat_index(np.array([a1, a2]), (3, 2))] == (masks[0][0, a1] and masks[1][0, a2])


@pytest.mark.parametrize("kind", man.AGENTS)
def test_agents_never_act_outside_the_mask(kind):
    """In 1000 random states with random masks, greedy and exploring, every sub-action is valid."""
    agent = man.Agent(5, (4, 14), man.Config(agent=kind, hidden=(16,), seed=1))
    rng = np.random.default_rng(0)
    for explore, epsilon in ((False, 0.0), (True, 0.5)):
        agent.epsilon = epsilon
        for _ in range(500):
            mask = np.concatenate([rng.random(4) < 0.4, np.ones(14, bool)])
            mask[rng.integers(4)] = True  # at least one type is left
            a = agent.act(rng.normal(size=5).astype(np.float32), explore=explore, mask=mask)
            assert mask[a[0]] and mask[4 + a[1]]


@pytest.mark.parametrize("kind", man.AGENTS)
def test_target_maxes_only_over_valid_next_actions(kind):
    """Masking every next action but one makes the target that action's value."""
    agent = man.Agent(3, (3, 2), man.Config(agent=kind, target="code", hidden=(8,), seed=2))
    (batch,) = batches(3, (3, 2), 1, batch_size=4)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    a = a if kind in ("man", "branch") else man.flat_index(a, (3, 2))[:, None]
    only = torch.tensor([[False, True, False, True, False]]).expand(4, 5)  # a^1 = 1 and a^2 = 0 only
    y = agent.targets(s, a, r, s_next, d, mask=only, mask_next=only)
    prefix = torch.tensor([[1, 0]]).expand(4, 2)
    with torch.no_grad():
        if kind == "man":  # code reading: u^2_{t+1} carries the transition's own a^1_t
            q = agent.q_target(s_next, a)  # (2, B, 3)
            v = torch.stack([q[0, :, 1], q[1, :, 0]], dim=-1)
            expected = man.man_target(r, d, agent.config.gamma, v)
        elif kind == "branch":  # each head alone: Q_1(s', 1) and Q_2(s', 0)
            q = agent.q_target(s_next, a)  # (2, B, 3)
            v = torch.stack([q[0, :, 1], q[1, :, 0]], dim=-1)
            expected = man.branch_target(r, d, agent.config.gamma, v)
        else:
            flat = man.flat_index(prefix, (3, 2))[:, None]
            q = agent.q_target(s_next, flat)[0]  # (B, 6)
            expected = (r + agent.config.gamma * (1 - d) * q.gather(-1, flat).squeeze(-1))[:, None]
    torch.testing.assert_close(y, expected)


def test_epsilon_evaluation_is_repeatable_and_differs_from_greedy():
    import envs  # noqa: F401

    env = gym.make("man/Maze-v0", dims=2)
    agent = man.Agent(4, (3, 3), man.Config(hidden=(8,), seed=0))
    first, again = (man.evaluate(agent, env, 5, seed=7, epsilon=0.5) for _ in range(2))
    assert first == again
    assert man.evaluate(agent, env, 5, seed=7) != first


def test_branch_heads_see_the_state_only():
    """The ``branch`` ablation: no head's values depend on the other sub-actions, so acting is
    each head's own argmax, and its target is the mean of the heads' Double-DQN values."""
    agent = man.Agent(3, (3, 4, 2), man.Config(agent="branch", hidden=(8, 8), seed=5))
    s = torch.randn(32, 3)
    with torch.no_grad():
        q = agent.q_online(s, torch.zeros(32, 3, dtype=torch.long))
        other = agent.q_online(s, torch.tensor([[2, 3, 1]]).expand(32, 3))
    torch.testing.assert_close(q, other)
    assert man.greedy_chain(agent.q_online,
                            s).tolist() == [[int(q[k, i, :K].argmax()) for k,
                                             K in enumerate((3, 4, 2))] for i in range(32)]
    assert agent.act(s[0].numpy(), explore=False).tolist() == man.greedy_chain(agent.q_online, s[:1])[0].tolist()
    (batch,) = batches(3, (3, 4, 2), 1)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    with torch.no_grad():
        q_online = agent.q_online(s_next, a)
        q_target = agent.q_target(s_next, a)
    v = torch.stack([man.double_q(q_online[k, :, :K], q_target[k, :, :K]) for k, K in enumerate((3, 4, 2))], dim=-1)
    y = (r + agent.config.gamma * (1 - d) * v.mean(dim=-1))[:, None].expand(-1, 3)
    torch.testing.assert_close(agent.targets(s, a, r, s_next, d), y)


def test_shared_torso_on_flat_observations_is_the_first_hidden_layer():
    """One first layer for all heads, which every head's loss trains."""
    separate = man.Agent(4, (3, 3, 3), man.Config(hidden=(16, 8), seed=0))
    shared = man.Agent(4, (3, 3, 3), man.Config(hidden=(16, 8), shared_torso=True, seed=0))
    torso = shared.q_online.torso.linear
    assert (torso.in_features, torso.out_features) == (4, 16)
    assert shared.q_online.weights[0].shape == (3, 16 + 3 + 3, 8)  # φ(s) and the codes of a^1, a^2
    # the torso 4 -> 16 once; then per head (16 + codes) -> 8 -> 3
    assert sum(p.numel() for p in shared.q_online.parameters()) == (4 * 16 + 16) + 3 * (22 * 8 + 8) + 3 * (8 * 3 + 3)
    assert separate.q_online.torso is None
    before = torso.weight.detach().clone()
    for batch in batches(4, (3, 3, 3), 3):
        shared.update(batch)
    assert not torch.equal(before, torso.weight)


# -- the targets by hand, with plain MLPs built from the weights --------------------------------


def hand_q(net: man.QNetworks, k, s, prefix):
    """``Q^{k+1}(u^{k+1}, ·)`` computed apart from the agent: u is s (or the shared first layer
    of s) with one-hot codes of ``prefix`` (B, k) appended, fed to a plain nn.Sequential."""
    phi = s if net.torso is None else torch.relu(net.torso.linear(s))
    codes = [F.one_hot(prefix[:, j], net.nvec[j]).float() for j in range(prefix.shape[1])] if net.enriched else []
    return separate_mlps(net)[k](torch.cat([phi, *codes], dim=-1))  # (B, K^{k+1})


def hand_double_q(agent, k, s, prefix, valid):
    """``Q^k(u, argmax_valid Q^k(u; θ); θ⁻)`` and the argmax, for one level: (B,), (B,)."""
    q_online = hand_q(agent.q_online, k, s, prefix).masked_fill(~valid, -torch.inf)
    best = q_online.argmax(-1)
    return hand_q(agent.q_target, k, s, prefix).gather(-1, best[:, None])[:, 0], best


def random_mask(rng, B, nvec):
    """Per sub-action masks with at least one valid value each: (B, sum K) bool."""
    parts = []
    for K in nvec:
        m = rng.random((B, K)) < 0.5
        m[np.arange(B), rng.integers(K, size=B)] = True
        parts.append(m)
    return torch.as_tensor(np.concatenate(parts, axis=1))


def perturbed_agent(kind, target, nvec, seed=0):
    """An agent whose target nets differ from its online nets, so that which net selects and
    which evaluates shows in every target. Zero (padding) weights stay zero."""
    agent = man.Agent(3, nvec, man.Config(agent=kind, target=target, hidden=(8, 8), seed=seed))
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in agent.q_target.parameters():
            p.mul_(1 + torch.randn(p.shape, generator=generator))
    return agent


NVEC = (3, 2, 4)


@pytest.mark.parametrize("masked", [False, True])
@pytest.mark.parametrize("kind,target", [("man", "paper"), ("man", "code"), ("man", "chain"), ("man", "branch"),
                                         ("dqn", "paper"), ("ddqn", "paper"), ("branch", "paper")])
def test_targets_by_hand(kind, target, masked):
    """Every agent's target against its definition, computed with separate plain MLPs:

    - paper: the greedy chain A^1..A^n of the online nets at s' (each A^k chosen given the
      earlier ones), each level evaluated by its target net, and y^k from level j = 1 + (k mod n);
    - code: the same, with the transition's own a^{1:j-1}_t as the prefix at s';
    - chain: y^k = Q^{k+1}(u^{k+1}_t, ·) Double-DQN-evaluated at the same step for k < n, and
      y^n = r + γ (1 − D) V^1(s');
    - dqn: r + γ (1 − D) max over the valid joint actions of the target net;
    - ddqn: the target net at the online net's valid argmax;
    - branch: the mean over the heads of their Double-DQN values at s';
    - MAN with branch's target: the same mean along MAN's greedy chain at s', for every level.
    """
    rng = np.random.default_rng(1)
    agent = perturbed_agent(kind, target, NVEC)
    (batch,) = batches(3, NVEC, 1, batch_size=64)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    mask = random_mask(rng, 64, NVEC) if masked else None
    mask_next = random_mask(rng, 64, NVEC) if masked else None
    expected, a_head = hand_targets(agent, kind, target, s, a, r, s_next, d, mask, mask_next)
    torch.testing.assert_close(agent.targets(s, a_head, r, s_next, d, mask, mask_next), expected)


@pytest.mark.parametrize("kind,target", [("man", "paper"), ("man", "code"), ("man", "chain"), ("man", "branch"),
                                         ("dqn", "paper"), ("ddqn", "paper"), ("branch", "paper")])
def test_an_update_takes_its_loss_under_the_masks_of_s_and_s_next(kind, target):
    """The loss that update() steps on is Huber's between Q^k(u^k_t, a^k_t) and the targets by hand
    under the batch's masks: the masks reach the loss of training, not only targets()."""
    rng = np.random.default_rng(2)
    agent = perturbed_agent(kind, target, NVEC)
    (batch,) = batches(3, NVEC, 1, batch_size=64)
    mask, mask_next = random_mask(rng, 64, NVEC), random_mask(rng, 64, NVEC)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    for k, offset in enumerate(np.cumsum([0, *NVEC[:-1]])):  # the actions taken were valid where they were taken
        mask[torch.arange(64), offset + a[:, k]] = True
    y, a_head = hand_targets(agent, kind, target, s, a, r, s_next, d, mask, mask_next)
    with torch.no_grad():
        levels = [0] if kind in ("dqn", "ddqn") else range(len(NVEC))
        q_taken = torch.stack([hand_q(agent.q_online, k, s, a_head[:, :k]).gather(-1, a_head[:, k, None])[:, 0]
                               for k in levels], dim=1)
    expected = F.smooth_l1_loss(q_taken, y, reduction="none").mean(dim=0).sum().item()
    loss = agent.update(batch._replace(mask=mask.numpy(), mask_next=mask_next.numpy()))
    assert loss == pytest.approx(expected, rel=1e-5)
    unmasked = perturbed_agent(kind, target, NVEC).update(batch)
    assert unmasked != pytest.approx(expected, rel=1e-3)  # the test can fail: the masks change the loss


def hand_targets(agent, kind, target, s, a, r, s_next, d, mask, mask_next):
    """The targets of every agent by their definitions (test_targets_by_hand), and the actions of
    its head (flat for DQN and DDQN)."""
    B = s.shape[0]
    full = torch.ones(B, sum(NVEC), dtype=torch.bool)
    valid_now = torch.split(full if mask is None else mask, NVEC, dim=1)  # n x (B, K^k)
    valid_next = torch.split(full if mask_next is None else mask_next, NVEC, dim=1)
    gamma, n, not_done = agent.config.gamma, len(NVEC), 1 - d
    with torch.no_grad():
        if kind in ("dqn", "ddqn"):
            joint = list(itertools.product(*(range(K) for K in NVEC)))  # flat index order
            valid = torch.stack([valid_next[0][:, j[0]] & valid_next[1][:, j[1]] & valid_next[2][:, j[2]]
                                 for j in joint], 1)
            none = torch.zeros(B, 0, dtype=torch.long)
            q_target = hand_q(agent.q_target, 0, s_next, none)
            if kind == "dqn":
                v = q_target.masked_fill(~valid, -torch.inf).max(-1).values
            else:
                v, _ = hand_double_q(agent, 0, s_next, none, valid)
            flat = torch.as_tensor([joint.index(tuple(row)) for row in a.tolist()])[:, None]
            return (r + gamma * not_done * v)[:, None], flat
        if kind == "branch" or target in ("paper", "branch"):  # the greedy chain at s' (branch: each head alone)
            v, prefix = [], torch.zeros(B, 0, dtype=torch.long)
            for k in range(n):
                v_k, best = hand_double_q(agent, k, s_next, prefix, valid_next[k])
                v.append(v_k)
                prefix = torch.cat([prefix, best[:, None]], dim=1)
        else:  # code and chain read the transition's own prefix
            v = [hand_double_q(agent, k, s_next, a[:, :k], valid_next[k])[0] for k in range(n)]
        if "branch" in (kind, target):
            return (r + gamma * not_done * sum(v) / n)[:, None].expand(-1, n), a
        if target == "chain":
            now = [hand_double_q(agent, k, s, a[:, :k], valid_now[k])[0] for k in (1, 2)]
            return torch.stack([now[0], now[1], r + gamma * not_done * v[0]], dim=1), a
        return torch.stack([r + gamma * not_done * v[j] for j in (1, 2, 0)], dim=1), a  # y^k from V^j


def test_the_readings_differ_on_the_same_transitions():
    """The hand test above could pass with readings that coincide; here they do not."""
    (batch,) = batches(3, NVEC, 1, batch_size=64)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    y = {t: perturbed_agent("man", t, NVEC).targets(s, a, r, s_next, d) for t in man.CHOICES["target"]}
    assert not torch.allclose(y["paper"], y["code"]) and not torch.allclose(y["code"], y["chain"])
    assert not torch.allclose(y["paper"], y["branch"])


def test_soft_target_update_follows_its_formula_after_k_updates():
    """θ⁻_k = τ θ_k + (1 − τ) θ⁻_{k−1}, computed from the online weights after each update."""
    agent = man.Agent(3, (3, 2), man.Config(hidden=(8,), tau=0.1, lr=0.05, seed=0))
    expected = params(agent)  # θ⁻_0 = θ_0
    for batch in batches(3, (3, 2), 5):
        agent.update(batch)
        expected = [0.1 * p + 0.9 * q for p, q in zip(params(agent), expected)]
    for p, q in zip(agent.q_target.parameters(), expected):
        torch.testing.assert_close(p, q)
    assert not all(torch.allclose(p, q) for p, q in zip(agent.q_target.parameters(), agent.q_online.parameters()))


def test_hard_target_copy_holds_the_weights_of_the_last_copy():
    agent = man.Agent(3, (2, 2), man.Config(hidden=(8,), target_update_every=3, lr=0.1))
    copied = params(agent)
    for i, batch in enumerate(batches(3, (2, 2), 7), start=1):
        agent.update(batch)
        if i % 3 == 0:
            copied = params(agent)
        assert all(torch.equal(p, q) for p, q in zip(agent.q_target.parameters(), copied)), i


def test_an_agent_that_loads_a_training_state_goes_on_as_one_made_from_it():
    """Adam's moments and step count come from the state loaded, not from the agent's own past."""
    config = man.Config(hidden=(8,), lr=1e-2, seed=3)
    rng = np.random.default_rng(0)
    batch = man.Batch(rng.normal(size=(16, 4)).astype(np.float32), rng.integers(3, size=(16, 2)),
                      rng.normal(size=16).astype(np.float32), rng.normal(size=(16, 4)).astype(np.float32),
                      np.zeros(16, dtype=np.float32))
    trained, fresh = man.Agent(4, (3, 3), config), man.Agent(4, (3, 3), config)
    for _ in range(2):
        trained.update(batch)
    state = copy.deepcopy(trained.training_state())
    for _ in range(3):
        trained.update(batch)  # moments and steps the state does not hold
    for agent in (trained, fresh):
        agent.load_training_state(copy.deepcopy(state))
        for _ in range(2):
            agent.update(batch)
    assert all(torch.equal(p, q) for p, q in zip(trained.q_online.parameters(), fresh.q_online.parameters()))


def test_loss_is_the_sum_over_heads_of_the_batch_mean():
    """Constant nets make every value known: Q^k(u, ·) = b^k online, c^k target (code reading,
    so that y^k = r + γ (1 − D) c^j[argmax b^j]). L = Σ_k mean_B huber(Q^k(u^k, a^k) − y^k)."""
    agent = man.Agent(2, (3, 2), man.Config(hidden=(4,), target="code", gamma=0.5, lr=1e-9, seed=0))
    online, target = ([0.0, 4.0, 1.0], [2.0, -1.0]), ([3.0, 10.0, 0.0], [6.0, 1.0])
    constant_q(agent, online, target)
    a = np.array([[0, 1], [1, 0], [2, 1]])
    batch = man.Batch(np.zeros((3, 2), np.float32), a, np.array([1.0, 0.0, 2.0], np.float32),
                      np.zeros((3, 2), np.float32), np.array([0.0, 0.0, 1.0], np.float32))
    # V^1 = c^1[argmax b^1 = 1] = 10, V^2 = c^2[argmax b^2 = 0] = 6; y^1 from V^2, y^2 from V^1
    y1 = [1 + 0.5 * 6, 0 + 0.5 * 6, 2.0]
    y2 = [1 + 0.5 * 10, 0 + 0.5 * 10, 2.0]
    q1 = [online[0][i] for i in a[:, 0]]  # Q^1(s, a^1)
    q2 = [online[1][i] for i in a[:, 1]]  # Q^2((s, a^1), a^2)

    def huber(x):
        return 0.5 * x * x if abs(x) < 1 else abs(x) - 0.5

    expected = np.mean([huber(q - y) for q, y in zip(q1, y1)]) + np.mean([huber(q - y) for q, y in zip(q2, y2)])
    assert agent.update(batch) == pytest.approx(expected, rel=1e-6)


def test_no_gradient_reaches_the_target_networks():
    agent = man.Agent(3, (3, 2), man.Config(hidden=(8,), target="chain", seed=0))
    for batch in batches(3, (3, 2), 2):
        agent.update(batch)
    assert all(p.grad is None for p in agent.q_target.parameters())
    assert all(p.grad is not None for p in agent.q_online.parameters())


def test_exploration_is_uniform_per_sub_action_with_probability_epsilon():
    agent = man.Agent(3, (3, 4), man.Config(hidden=(8,), seed=0))
    obs = np.array([0.3, -0.2, 0.5], np.float32)
    greedy = agent.act(obs, explore=False)
    for epsilon in (1.0, 0.5, 0.0):
        agent.epsilon = epsilon
        acts = np.array([agent.act(obs) for _ in range(3000)])
        # at 0 < ε < 1 the greedy a^2 depends on the a^1 drawn: check a^1 only
        for k, K in enumerate((3, 4) if epsilon in (0.0, 1.0) else (3,)):
            frequency = np.bincount(acts[:, k], minlength=K) / len(acts)
            # ε-greedy per sub-action: the greedy value 1 − ε + ε/K, every other value ε/K
            expected = np.full(K, epsilon / K)
            expected[greedy[k] if epsilon < 1 else 0] += 1 - epsilon
            if epsilon == 1.0:
                expected = np.full(K, 1 / K)
            np.testing.assert_allclose(frequency, expected, atol=0.04)


def test_joint_exploration_takes_the_whole_greedy_chain_or_a_uniform_joint_action():
    agent = man.Agent(3, (3, 4), man.Config(hidden=(8,), seed=0, explore="joint"))
    obs = np.array([0.3, -0.2, 0.5], np.float32)
    greedy = agent.act(obs, explore=False)
    agent.epsilon = 0.5
    acts = np.array([agent.act(obs) for _ in range(4000)])
    frequency = np.bincount(acts[:, 0] * 4 + acts[:, 1], minlength=12) / len(acts)
    # the greedy joint action 1 − ε + ε/12, each of the 11 others ε/12; per sub-action the
    # greedy one would come only (1 − ε + ε/3)(1 − ε + ε/4) ≈ 0.42 of the time
    expected = np.full(12, 0.5 / 12)
    expected[greedy[0] * 4 + greedy[1]] += 0.5
    np.testing.assert_allclose(frequency, expected, atol=0.03)


def test_networks_that_do_not_fit_are_refused_before_they_are_allocated(monkeypatch):
    # MAN on 4 features, K = (3, 3), a hidden layer of 5. The stacked layers hold both heads at the
    # common width 4 + 3 = 7: (2, 7, 5) + (2, 1, 5) and (2, 5, 3) + (2, 1, 3), 116 parameters, five
    # float32 copies 2,320 bytes; with 3 hidden units 72 parameters, 1,440 bytes. The reference
    # block's networks hold each head at its own width: 4·5 + 5 + 5·3 + 3 and 7·5 + 5 + 5·3 + 3,
    # 101 parameters, 2,020 bytes. DQN over the 9 joint actions: 4·5 + 5 + 5·9 + 9 = 79, 1,580 bytes.
    def memory(n):
        monkeypatch.setattr(man, "memory_bytes", lambda device="cpu": n)

    for config, need in ((man.Config(hidden=(5,)), 2_320), (man.Config(hidden=(5,), networks="reference"), 2_020),
                         (man.Config(hidden=(5,), agent="dqn"), 1_580)):
        memory(need)
        man.Agent(4, (3, 3), config)
        memory(None)
        man.Agent(4, (3, 3), config)
        memory(need - 1)
        with pytest.raises(ValueError, match=f"{need // 20} parameters: about 0 MB to train"):
            man.Agent(4, (3, 3), config)
    memory(2_319)
    with pytest.raises(ValueError, match="--hidden 3 fits"):
        man.Agent(4, (3, 3), man.Config(hidden=(5,)))
    memory(1_439)
    with pytest.raises(ValueError, match="--hidden 2 fits"):  # 2·7 + 2 + 2·3 + 3, twice: 50 parameters
        man.Agent(4, (3, 3), man.Config(hidden=(5,)))
    memory(1_079)  # the flat head alone, 9·5 + 9 = 54 parameters, 1,080 bytes
    with pytest.raises(ValueError, match="the flat head would have 9 outputs, 54 parameters"):
        man.Agent(4, (3, 3), man.Config(hidden=(5,), agent="dqn"))
    monkeypatch.undo()
    with pytest.raises(ValueError, match="387,420,489 outputs"):  # the 18-D maze: about 1 TB
        man.Agent(36, (3,) * 18, man.Config(agent="dqn", hidden=(128, 128)))
    with pytest.raises(ValueError, match="1,350,851,717,672,992,089 outputs"):  # dog's 38 joints: past int64 weights
        man.Agent(10, (3,) * 38, man.Config(agent="dqn"))
    man.Agent(36, (3,) * 18, man.Config(agent="man", hidden=(128, 128)))  # 3 outputs per head


def test_a_replay_that_does_not_fit_is_refused_before_it_is_made(monkeypatch):
    # CartPole: s and s' of 4 float32, a of 1 int64, r and D of 1 float32 each: 48 bytes a
    # transition; a 100-step run stores 100 of them whatever --buffer-size, 4,800 bytes. Its
    # networks (4·1 + 1 + 1·2 + 2 = 9 parameters, 180 bytes) fit either way.
    config = man.Config(hidden=(1,), buffer_size=1_000, steps=100)
    monkeypatch.setattr(man, "memory_bytes", lambda device="cpu": 4_800)
    man.Trainer(gym.make("CartPole-v1"), config)
    monkeypatch.setattr(man, "memory_bytes", lambda device="cpu": 4_799)
    with pytest.raises(ValueError, match=r"a replay of 100 transitions .* about 0 MB, .* --buffer-size 99 fits"):
        man.Trainer(gym.make("CartPole-v1"), config)
    monkeypatch.undo()  # 10^15 transitions, 48 PB: more than any address space, refused as it is made
    with pytest.raises(ValueError, match="--buffer-size 1,000,000,000,000,000; --buffer-size 100 holds every step"):
        man.Trainer(gym.make("CartPole-v1"), dataclasses.replace(config, buffer_size=10**15))


@pytest.mark.parametrize("kind", ["man", "ddqn"])
def test_a_compiled_update_gives_the_eager_results_within_float_rounding(kind):
    """--compile: torch.compile of the loss, forward and backward; the tolerance is float32 rounding."""
    eager, compiled = (man.Agent(6, (3, 3), man.Config(agent=kind, hidden=(16, 16), lr=1e-3, seed=2, compile=compile))
                       for compile in (False, True))
    for batch in batches(6, (3, 3), 12):
        assert compiled.update(batch) == pytest.approx(eager.update(batch), rel=1e-5, abs=1e-6)
    for p_eager, p_compiled in zip(params(eager), params(compiled)):
        torch.testing.assert_close(p_compiled, p_eager, rtol=1e-5, atol=1e-6)
    assert man.greedy_chain(compiled.q_online, torch.randn(8, 6)).shape == (8, 2 if kind == "man" else 1)

"""Equivalence tier: the deep agent against paths that must agree with it."""

import numpy as np
import pytest
import torch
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
    kwargs = dict(obs_dim=5, nvec=(7,), hidden=(16, 16), lr=1e-2, loss=loss, seed=3)
    mans, ddqn, dqn = (man.Agent(agent=kind, **kwargs) for kind in ("man", "ddqn", "dqn"))
    for batch in batches(5, (7,), 20):
        loss_man, loss_ddqn, loss_dqn = mans.update(batch), ddqn.update(batch), dqn.update(batch)
        assert loss_man == pytest.approx(loss_ddqn, rel=1e-6)
    for p_man, p_ddqn in zip(params(mans), params(ddqn)):
        torch.testing.assert_close(p_man, p_ddqn)
    # the test can fail: DQN's max target moves the same start elsewhere
    assert any(not torch.allclose(a, b) for a, b in zip(params(dqn), params(ddqn)))


def separate_mlps(net: man.QNetworks):
    """n plain nn.Sequential MLPs with the weights copied out of the stacked module."""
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


def test_stacked_networks_equal_separate_mlps():
    """One batched matmul per layer computes exactly n separate MLPs: outputs and gradients."""
    torch.manual_seed(0)
    net = man.QNetworks(obs_dim=4, nvec=(3, 5, 2), hidden=(8, 6))
    mlps = separate_mlps(net)
    s = torch.randn(10, 4)
    a = torch.stack([torch.randint(K, (10,)) for K in (3, 5, 2)], dim=-1)
    u = net.enrich(s, a)  # (3, 10, width)
    q = net(u)
    weights = torch.randn(3, 10, 5)
    for k, K in enumerate(net.nvec):
        u_k = u[k, :, : net.offsets[k]]
        expected = mlps[k](u_k)
        torch.testing.assert_close(q[k, :, :K], expected)
        torch.testing.assert_close(net.level(k, u[k]), expected)
        assert torch.isinf(q[k, :, K:]).all()  # padding outputs never win a max
        (expected * weights[k, :, :K]).sum().backward()
    sum((q[k, :, :K] * weights[k, :, :K]).sum() for k, K in enumerate(net.nvec)).backward()
    for k, mlp in enumerate(mlps):
        linears = [m for m in mlp if isinstance(m, nn.Linear)]
        for layer, linear in enumerate(linears):
            w_in, w_out = linear.weight.shape[1], linear.weight.shape[0]
            grad = net.weights[layer].grad[k]
            torch.testing.assert_close(grad[:w_in, :w_out], linear.weight.grad.T)
            assert (grad[w_in:] == 0).all() and (grad[:, w_out:] == 0).all()  # padding stays zero


def test_enriched_state_is_one_hot_of_the_earlier_sub_actions():
    net = man.QNetworks(obs_dim=2, nvec=(3, 2, 4), hidden=(4,))
    s = torch.tensor([[0.5, -0.5]])
    u = net.enrich(s, torch.tensor([[2, 1, 3]]))
    assert u[0].tolist() == [[0.5, -0.5, 0, 0, 0, 0, 0]]  # u^1 = s
    assert u[1].tolist() == [[0.5, -0.5, 0, 0, 1, 0, 0]]  # u^2 = (s, a^1 = 2)
    assert u[2].tolist() == [[0.5, -0.5, 0, 0, 1, 0, 1]]  # u^3 = (s, a^1 = 2, a^2 = 1)


def test_act_follows_the_greedy_chain_of_the_batched_targets():
    agent = man.Agent(obs_dim=3, nvec=(3, 4, 2), hidden=(8,), seed=1)
    s = torch.randn(6, 3)
    chain = agent.greedy(s)
    for i in range(6):
        assert agent.act(s[i].numpy(), explore=False).tolist() == chain[i].tolist()


@pytest.mark.parametrize("target", man.TARGETS)
def test_reward_enters_every_level_except_in_the_chain_reading(target):
    agent = man.Agent(obs_dim=3, nvec=(3, 3, 3), hidden=(8,), target=target, seed=2)
    (batch,) = batches(3, (3, 3, 3), 1)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    change = agent.targets(s, a, r + 1.0, s_next, d) - agent.targets(s, a, r, s_next, d)
    expected = torch.ones_like(change) if target != "chain" else torch.tensor([0.0, 0.0, 1.0]).expand_as(change)
    torch.testing.assert_close(change, expected)


def test_paper_and_code_readings_differ_only_in_the_next_prefix():
    kwargs = dict(obs_dim=3, nvec=(3, 3), hidden=(8,), seed=4)
    paper, code = man.Agent(target="paper", **kwargs), man.Agent(target="code", **kwargs)
    (batch,) = batches(3, (3, 3), 1, batch_size=64)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    greedy = paper.greedy(s_next)
    torch.testing.assert_close(paper.targets(s, a, r, s_next, d), code.targets(s, greedy, r, s_next, d))
    assert not torch.allclose(paper.targets(s, a, r, s_next, d), code.targets(s, a, r, s_next, d))


def test_dqn_acts_in_sub_actions():
    agent = man.Agent(obs_dim=2, nvec=(3, 3, 3), agent="dqn", hidden=(8,))
    assert agent.nvec == (27,)
    action = agent.act(np.zeros(2, np.float32), explore=False)
    assert action.shape == (3,) and all(0 <= x < 3 for x in action)


def test_hard_target_copy_every_c_updates():
    agent = man.Agent(obs_dim=3, nvec=(2, 2), hidden=(8,), target_update_every=3, lr=0.1)
    for i, batch in enumerate(batches(3, (2, 2), 6), start=1):
        agent.update(batch)
        same = all(torch.equal(p, q) for p, q in zip(agent.q_online.parameters(), agent.q_target.parameters()))
        assert same == (i % 3 == 0)


class AlwaysTruncated:
    """A 1-D walk that never terminates and is truncated every 3 steps."""

    def __init__(self):
        import gymnasium as gym

        self.observation_space = gym.spaces.Box(-1, 1, (1,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self.t = 0

    def reset(self, seed=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        return np.full(1, self.t / 3, np.float32), 1.0, False, self.t == 3, {}


def test_time_limit_truncation_bootstraps():
    env = AlwaysTruncated()
    trainer = man.Trainer(env, man.Config(steps=30, learning_starts=10, eval_episodes=1, eval_every=0,
                                          hidden=(4,)), eval_env=AlwaysTruncated())
    trainer.run()
    assert trainer.episode == 10
    assert trainer.buffer.terminated[: trainer.buffer.size].sum() == 0  # only D_t cuts, never T


def test_chain_reading_deep_target_by_its_definition():
    """k < n: the same-step value of level k+1; k = n: r + γ (1 − D) V^1(s_{t+1})."""
    agent = man.Agent(obs_dim=3, nvec=(3, 2, 4), hidden=(8,), target="chain", seed=5)
    (batch,) = batches(3, (3, 2, 4), 1)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    y = agent.targets(s, a, r, s_next, d)
    with torch.no_grad():
        v_now, v_next = agent.values(s, a), agent.values(s_next, a)
    torch.testing.assert_close(y[:, :2], v_now[:, 1:])
    torch.testing.assert_close(y[:, 2], r + agent.gamma * (1 - d) * v_next[:, 0])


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
    kwargs = dict(obs_dim=(4, 84, 84), nvec=(9, 2), hidden=(16,), lr=1e-3, seed=0)
    separate, shared = man.Agent(**kwargs), man.Agent(shared_torso=True, **kwargs)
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
    agent = man.Agent(obs_dim=5, nvec=(4, 14), agent=kind, hidden=(16,), seed=1)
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
    agent = man.Agent(obs_dim=3, nvec=(3, 2), agent=kind, target="code", hidden=(8,), seed=2)
    (batch,) = batches(3, (3, 2), 1, batch_size=4)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    a = a if kind in ("man", "branch") else man.flat_index(a, (3, 2))[:, None]
    only = torch.tensor([[False, True, False, True, False]]).expand(4, 5)  # a^1 = 1 and a^2 = 0 only
    y = agent.targets(s, a, r, s_next, d, mask=only, mask_next=only)
    prefix = torch.tensor([[1, 0]]).expand(4, 2)
    with torch.no_grad():
        if kind == "man":  # code reading: u^2_{t+1} carries the transition's own a^1_t
            q = agent.q_target(agent.q_target.enrich(s_next, a))  # (2, B, 3)
            v = torch.stack([q[0, :, 1], q[1, :, 0]], dim=-1)
            expected = man.man_target(r, d, agent.gamma, v)
        elif kind == "branch":  # each head alone: Q_1(s', 1) and Q_2(s', 0)
            q = agent.q_target(agent.q_target.enrich(s_next, a))  # (2, B, 3)
            v = torch.stack([q[0, :, 1], q[1, :, 0]], dim=-1)
            expected = man.branch_target(r, d, agent.gamma, v)
        else:
            flat = man.flat_index(prefix, (3, 2))[:, None]
            q = agent.q_target(agent.q_target.enrich(s_next, flat))[0]  # (B, 6)
            expected = (r + agent.gamma * (1 - d) * q.gather(-1, flat).squeeze(-1))[:, None]
    torch.testing.assert_close(y, expected)


def test_epsilon_evaluation_is_repeatable_and_differs_from_greedy():
    import envs  # noqa: F401
    import gymnasium as gym

    env = gym.make("man/Maze-v0", dims=2)
    agent = man.Agent(obs_dim=4, nvec=(3, 3), hidden=(8,), seed=0)
    first, again = (man.evaluate(agent, env, 5, seed=7, epsilon=0.5) for _ in range(2))
    assert first == again
    assert man.evaluate(agent, env, 5, seed=7) != first


def test_branch_heads_see_the_state_only():
    """The ``branch`` ablation: no head's values depend on the other sub-actions, so acting is
    each head's own argmax, and its target is the mean of the heads' Double-DQN values."""
    agent = man.Agent(obs_dim=3, nvec=(3, 4, 2), agent="branch", hidden=(8, 8), seed=5)
    s = torch.randn(32, 3)
    with torch.no_grad():
        q = agent.q_online(agent.q_online.enrich(s, torch.zeros(32, 3, dtype=torch.long)))
        other = agent.q_online(agent.q_online.enrich(s, torch.tensor([[2, 3, 1]]).expand(32, 3)))
    torch.testing.assert_close(q, other)
    assert agent.greedy(s).tolist() == [[int(q[k, i, :K].argmax()) for k, K in enumerate((3, 4, 2))] for i in range(32)]
    assert agent.act(s[0].numpy(), explore=False).tolist() == agent.greedy(s[:1])[0].tolist()
    (batch,) = batches(3, (3, 4, 2), 1)
    s, a, r, s_next, d = (torch.as_tensor(x) for x in batch[:5])
    with torch.no_grad():
        q_online = agent.q_online(agent.q_online.enrich(s_next, a))
        q_target = agent.q_target(agent.q_target.enrich(s_next, a))
    v = torch.stack([man.double_q(q_online[k, :, :K], q_target[k, :, :K]) for k, K in enumerate((3, 4, 2))], dim=-1)
    y = (r + agent.gamma * (1 - d) * v.mean(dim=-1))[:, None].expand(-1, 3)
    torch.testing.assert_close(agent.targets(s, a, r, s_next, d), y)


def test_shared_torso_on_flat_observations_is_the_first_hidden_layer():
    """One first layer for all heads, which every head's loss trains."""
    separate = man.Agent(obs_dim=4, nvec=(3, 3, 3), hidden=(16, 8), seed=0)
    shared = man.Agent(obs_dim=4, nvec=(3, 3, 3), hidden=(16, 8), shared_torso=True, seed=0)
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

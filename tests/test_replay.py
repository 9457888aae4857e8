"""Replay: what is stored is what the env gave, what is sampled was written, the ring wraps
where it should. None of these tests needs Atari or PyBullet."""

import gymnasium as gym
import numpy as np
import pytest
import torch

import man
from man import FrameReplayBuffer


class Everything:
    """An rng stand-in whose ``integers(high, size)`` is ``0, 1, ..., high - 1``: sample all."""

    def integers(self, high, size):
        return np.arange(high)


def check_buffer(buffer, record):
    """Every sampleable transition is the newest ones, and each is exactly as recorded.

    ``record[t] = (s, a, s_next, terminated)``; transition t was added with reward t."""
    batch = buffer.sample(buffer.size, Everything())
    tags = batch.r.astype(int)
    assert sorted(tags) == list(range(len(record) - buffer.size, len(record)))
    for j, t in enumerate(tags):
        s, a, s_next, terminated = record[t]
        assert np.array_equal(batch.s[j], s) and np.array_equal(batch.s_next[j], s_next), t
        assert np.array_equal(batch.a[j], a) and batch.terminated[j] == terminated


def add_tagged(buffer, count, start=0):
    """``count`` transitions tagged by their reward t: s = (t, t), s' = (t + 0.5, t + 0.5)."""
    for t in range(start, start + count):
        buffer.add(np.full(2, t, np.float32), [t % 3, 0], float(t), np.full(2, t + 0.5, np.float32), t % 2)


def test_sampling_draws_only_written_transitions():
    buffer = man.ReplayBuffer(capacity=50, obs_dim=2, n=2)
    add_tagged(buffer, 5, start=1)  # tags 1..5: an empty slot would read as 0
    batch = buffer.sample(1_000, np.random.default_rng(0))
    assert set(batch.r.tolist()) == {1.0, 2.0, 3.0, 4.0, 5.0}  # every one, and no empty slot


def test_each_sampled_transition_is_the_one_added():
    buffer = man.ReplayBuffer(capacity=50, obs_dim=2, n=2)
    add_tagged(buffer, 7)
    batch = buffer.sample(64, np.random.default_rng(1))
    t = batch.r  # the tag
    np.testing.assert_array_equal(batch.s, np.stack([t, t], -1))
    np.testing.assert_array_equal(batch.s_next, np.stack([t + 0.5, t + 0.5], -1))
    np.testing.assert_array_equal(batch.a[:, 0], t.astype(int) % 3)
    np.testing.assert_array_equal(batch.terminated, t.astype(int) % 2)


def test_a_full_ring_holds_exactly_the_newest_capacity_transitions():
    buffer = man.ReplayBuffer(capacity=4, obs_dim=2, n=2)
    add_tagged(buffer, 7)  # tags 0..6: the ring keeps 3, 4, 5, 6
    assert buffer.size == 4
    assert sorted(buffer.sample(4, Everything()).r.tolist()) == [3.0, 4.0, 5.0, 6.0]
    add_tagged(buffer, 1, start=7)  # overwrites the oldest, 3
    assert sorted(buffer.sample(4, Everything()).r.tolist()) == [4.0, 5.0, 6.0, 7.0]


def test_a_terminal_next_state_with_no_valid_action_gives_the_reward_as_target():
    """The stacking task ends when the pool is empty: its last s' has no valid action. Its
    value is cut by 1 − D anyway, but a max over nothing is −inf and 0 · −inf is NaN, so the
    buffer stores the mask of a terminal s' as all valid. Every agent's target is then r."""
    nvec, mask_dim = (3, 2), 5
    buffer = man.ReplayBuffer(capacity=8, obs_dim=3, n=2, mask_dim=mask_dim)
    rng = np.random.default_rng(0)
    for t in range(8):
        empty = np.zeros(mask_dim, bool)
        buffer.add(rng.normal(size=3), [t % 3, t % 2], float(t), rng.normal(size=3), True, np.ones(mask_dim, bool),
                   empty)
    batch = buffer.sample(8, Everything())
    assert batch.mask_next.all()
    for kind in man.AGENTS:
        for target in man.TARGETS if kind == "man" else ("paper",):
            agent = man.Agent(3, nvec, man.Config(agent=kind, target=target, hidden=(8,), seed=0))
            s, a, r, s_next, d, mask, mask_next = (torch.as_tensor(x) for x in batch)
            a = a if kind in ("man", "branch") else man.flat_index(a, nvec)[:, None]
            y = agent.targets(s, a, r, s_next, d, mask, mask_next)
            if target != "chain":  # chain: levels k < n read the same step, not s'
                torch.testing.assert_close(y, r[:, None].expand_as(y))
            assert torch.isfinite(y).all(), (kind, target)


# -- the frame replay buffer ------------------------------------------------------------------


def test_frame_buffer_is_exact_for_any_padding_and_episode_length():
    """Random 2x3 frames, zero padding, episodes of 1 to 6 steps, a ring of 7."""
    rng = np.random.default_rng(0)

    class Frames(gym.Env):
        observation_space = gym.spaces.Box(0, 255, (2, 3), np.uint8)
        action_space = gym.spaces.Discrete(2)

        def reset(self, *, seed=None, options=None):
            self.left = int(rng.integers(1, 7))
            return rng.integers(0, 2, (2, 3), dtype=np.uint8), {}  # values 0, 1: repeated frames happen

        def step(self, action):
            self.left -= 1
            return rng.integers(0, 2, (2, 3), dtype=np.uint8), 0.0, self.left == 0, False, {}

    env = gym.wrappers.FrameStackObservation(Frames(), 4, padding_type="zero")
    buffer, record = FrameReplayBuffer(7, obs_shape=(4, 2, 3), n=1), []
    s, _ = env.reset()
    for t in range(400):
        a = rng.integers(2, size=1)
        s_next, _, terminated, _, _ = env.step(a)
        record.append((s, a, s_next, float(terminated)))
        buffer.add(s, a, t, s_next, terminated)
        check_buffer(buffer, record)
        s = s_next if not terminated else env.reset()[0]


def test_frame_buffer_stores_about_one_frame_per_transition():
    buffer = FrameReplayBuffer(1_000_000)  # 7.1 GB, allocated lazily
    frames = 84 * 84 * (1_000_000 + 4) / 1_000_000
    others = 4 * 8 + 8 + 2 * 8 + 4 + 4  # frame numbers of s, of s' newest, a, r, terminated
    assert man.buffer_bytes(buffer) / 1_000_000 == pytest.approx(frames + others)  # 7,120 bytes
    assert man.buffer_bytes(buffer) < 1.01 * 84 * 84 * 1_000_000
    with pytest.raises(ValueError, match="shifted by one frame"):
        buffer.add(np.zeros((4, 84, 84), np.uint8), [0, 0], 0.0, np.ones((4, 84, 84), np.uint8), False)



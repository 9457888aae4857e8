"""Exact tier: the targets and the action index on tiny inputs worked out by hand."""

import itertools

import numpy as np
import pytest
import torch

import man


@pytest.mark.parametrize("nvec", [(3,), (3, 3, 3), (4, 14), (2, 5, 3, 7)])
def test_flat_index_round_trip(nvec):
    joint = np.array(list(itertools.product(*(range(K) for K in nvec))))  # lexicographic order
    index = man.flat_index(joint, nvec)
    assert index.tolist() == list(range(int(np.prod(nvec))))  # first sub-action most significant
    assert np.array_equal(man.split_index(index, nvec), joint)
    assert torch.equal(man.flat_index(torch.as_tensor(joint), nvec), torch.as_tensor(index))


def test_flat_index_by_hand():
    assert man.flat_index(np.array([1, 0, 2]), (3, 3, 3)) == 1 * 9 + 0 * 3 + 2
    assert man.split_index(41, (4, 14)).tolist() == [2, 13]


R = torch.tensor([1.0, 2.0])
DONE = torch.tensor([0.0, 1.0])


def test_dqn_target():
    q_next_target = torch.tensor([[1.0, 3.0], [5.0, 4.0]])
    y = man.dqn_target(R, DONE, 0.5, q_next_target)
    assert y.tolist() == [1 + 0.5 * 3, 2.0]  # the second transition is terminal


def test_ddqn_target_selects_online_evaluates_target():
    q_next_online = torch.tensor([[0.0, 1.0], [1.0, 0.0]])
    q_next_target = torch.tensor([[10.0, 20.0], [30.0, 40.0]])
    y = man.ddqn_target(torch.tensor([1.0, 2.0]), torch.tensor([0.0, 0.0]), 0.5, q_next_online, q_next_target)
    assert y.tolist() == [1 + 0.5 * 20, 2 + 0.5 * 30]
    assert man.dqn_target(torch.tensor([1.0, 2.0]), torch.zeros(2), 0.5, q_next_target).tolist() == [11, 22]


def test_man_target_uses_level_j():
    v_next = torch.tensor([[1.0, 2.0, 3.0], [1.0, 2.0, 3.0]])  # V^1, V^2, V^3 at s_{t+1}
    y = man.man_target(R, DONE, 0.5, v_next)
    # k = 1 reads j = 2, k = 2 reads j = 3, k = 3 reads j = 1
    assert y.tolist() == [[1 + 0.5 * 2, 1 + 0.5 * 3, 1 + 0.5 * 1], [2.0, 2.0, 2.0]]


def test_chain_target():
    v_now = torch.tensor([[9.0, 2.0, 3.0], [9.0, 2.0, 3.0]])  # entry 0 is not used
    v1_next = torch.tensor([5.0, 5.0])
    y = man.chain_target(R, DONE, 0.5, v_now, v1_next)
    # k < n: no reward, no discount, not cut by D; k = n: r + γ (1 − D) V^1(s_{t+1})
    assert y.tolist() == [[2.0, 3.0, 1 + 0.5 * 5], [2.0, 3.0, 2.0]]
    assert v_now[0].tolist() == [9.0, 2.0, 3.0]  # the input is not modified


def test_targets_work_on_numpy_scalars():
    """The tabular agent calls the same functions on one transition."""
    y = man.man_target(np.asarray(1.0), np.asarray(0.0), 0.5, np.array([4.0, 6.0]))
    assert y.tolist() == [1 + 0.5 * 6, 1 + 0.5 * 4]
    y = man.chain_target(np.asarray(1.0), np.asarray(0.0), 0.5, np.array([0.0, 6.0]), np.asarray(4.0))
    assert y.tolist() == [6.0, 1 + 0.5 * 4]


def test_one_sub_action_is_q_learning():
    """n = 1: every reading reduces to r + γ max Q(s', ·)."""
    v = torch.tensor([[7.0]])
    r, d = torch.tensor([1.0]), torch.tensor([0.0])
    assert man.man_target(r, d, 0.5, v).item() == 4.5
    assert man.chain_target(r, d, 0.5, torch.tensor([[99.0]]), v[:, 0]).item() == 4.5


def test_branch_target_is_the_mean_of_the_heads_values_for_every_head():
    v_next = torch.tensor([[1.0, 2.0, 6.0], [1.0, 2.0, 6.0]])  # the heads' Double-DQN values at s'
    y = man.branch_target(R, DONE, 0.5, v_next)
    assert y.tolist() == [[1 + 0.5 * 3] * 3, [2.0] * 3]  # the mean is 3; the second is terminal

"""Exact tier: tabular Multi-Action Q-learning on a two-sub-action toy, worked out by hand."""

import numpy as np
import pytest

import man


def toy(target, alpha=0.5, gamma=0.9):
    """K = (2, 2). States 's' and 't'; the values below are what the hand computations use."""
    agent = man.TabularMAQ((2, 2), alpha=alpha, gamma=gamma, epsilon=0.0, target=target)
    agent.tables[0][("s", ())] = np.array([1.0, 2.0])
    agent.tables[1][("s", (1,))] = np.array([3.0, 4.0])
    agent.tables[0][("t", ())] = np.array([5.0, 0.0])  # greedy A^1 at t is 0, V^1(t) = 5
    agent.tables[1][("t", (0,))] = np.array([0.0, 6.0])  # greedy chain at t: V^2(t, A^1=0) = 6
    agent.tables[1][("t", (1,))] = np.array([7.0, 1.0])  # own prefix a^1 = 1 at t: V^2 = 7
    return agent


# transition s, a = (1, 0), r = 1, s' = t; before: Q^1(s, 1) = 2, Q^2((s, 1), 0) = 3
EXPECTED = {
    # y^1 = 1 + 0.9 * V^2(t, A^1 = 0) = 6.4; y^2 = 1 + 0.9 * V^1(t) = 5.5
    "paper": (2 + 0.5 * (6.4 - 2), 3 + 0.5 * (5.5 - 3)),
    # y^1 = 1 + 0.9 * V^2(t, a^1_t = 1) = 7.3; y^2 = 5.5
    "code": (2 + 0.5 * (7.3 - 2), 3 + 0.5 * (5.5 - 3)),
    # y^1 = V^2((s, 1)) = 4, same step, no reward; y^2 = 1 + 0.9 * V^1(t) = 5.5
    "chain": (2 + 0.5 * (4 - 2), 3 + 0.5 * (5.5 - 3)),
}


@pytest.mark.parametrize("target", list(EXPECTED))
def test_update_by_hand(target):
    agent = toy(target)
    agent.update("s", (1, 0), 1.0, "t", False)
    q1, q2 = EXPECTED[target]
    assert agent.q("s") == pytest.approx([1.0, q1])
    assert agent.q("s", (1,)) == pytest.approx([q2, 4.0])
    assert agent.q("t") == pytest.approx([5.0, 0.0])  # s' is untouched


@pytest.mark.parametrize("target,expected", [("paper", (1.5, 2.0)), ("code", (1.5, 2.0)), ("chain", (3.0, 2.0))])
def test_terminal_cuts_only_the_bootstrap(target, expected):
    agent = toy(target)
    agent.update("s", (1, 0), 1.0, "t", True)
    # paper, code: y^1 = y^2 = r = 1; chain: y^1 = V^2((s, 1)) = 4 still (same step), y^2 = r
    assert agent.q("s")[1] == pytest.approx(expected[0])
    assert agent.q("s", (1,))[0] == pytest.approx(expected[1])


def test_all_targets_come_from_the_tables_before_the_update():
    """A self-loop s -> s: updating Q^1(s, ·) first must not change y^2 = r + γ V^1(s)."""
    agent = man.TabularMAQ((2, 2), alpha=0.5, gamma=0.9, epsilon=0.0, target="paper")
    agent.tables[0][("s", ())] = np.array([1.0, 2.0])
    agent.tables[1][("s", (1,))] = np.array([3.0, 4.0])
    agent.update("s", (1, 0), 1.0, "s", False)
    # y^1 = 1 + 0.9 * V^2(s, A^1 = 1) = 4.6; y^2 = 1 + 0.9 * V^1(s) = 2.8 with the old V^1 = 2
    assert agent.q("s") == pytest.approx([1.0, 2 + 0.5 * (4.6 - 2)])
    assert agent.q("s", (1,)) == pytest.approx([3 + 0.5 * (2.8 - 3), 4.0])


def test_q_is_zero_where_unseen_and_a_copy():
    agent = man.TabularMAQ((3, 4))
    assert agent.q("never").tolist() == [0.0, 0.0, 0.0]
    assert agent.q("never", (2,)).tolist() == [0.0] * 4
    agent.update("s", (0, 1), 1.0, "s", True)
    agent.q("s")[0] = 99.0
    assert agent.q("s")[0] == pytest.approx(0.1)


def test_act_is_greedy_chain_and_explores_every_sub_action():
    agent = toy("paper")
    assert agent.act("t", explore=False) == (0, 1)  # A^1 = argmax [5, 0]; A^2 = argmax [0, 6]
    agent.epsilon = 1.0
    seen = {agent.act("t") for _ in range(200)}
    assert seen == {(0, 0), (0, 1), (1, 0), (1, 1)}


def test_tabular_q_is_watkins_q_learning_on_the_joint_action():
    agent = man.TabularQ((2, 3), alpha=0.5, gamma=0.9, epsilon=0.0)
    agent.table["t"] = np.array([0.0, 0.0, 0.0, 0.0, 8.0, 0.0])  # best joint action (1, 1)
    agent.update("s", (1, 2), 1.0, "t", False)
    assert agent.q("s")[man.flat_index(np.array([1, 2]), (2, 3))] == pytest.approx(0.5 * (1 + 0.9 * 8))
    assert agent.act("t", explore=False) == (1, 1)


def test_tabular_branch_learns_one_mean_target_per_state_without_the_earlier_sub_actions():
    agent = man.TabularBranch((2, 3), alpha=0.5, gamma=0.9, epsilon=0.0)
    agent.tables[0]["t"] = np.array([4.0, 1.0])  # max 4
    agent.tables[1]["t"] = np.array([0.0, 2.0, -1.0])  # max 2
    agent.tables[1]["s"] = np.array([1.0, 0.0, 3.0])
    agent.update("s", (1, 0), 1.0, "t", False)
    y = 1 + 0.9 * (4 + 2) / 2  # one target for both tables: r + γ mean_k max_a Q_k(s', a) = 3.7
    assert agent.q("s") == pytest.approx([0.0, 0.5 * y])
    assert agent.q("s", (1,)) == pytest.approx([1 + 0.5 * (y - 1), 0.0, 3.0])
    assert agent.q("s", (0,)).tolist() == agent.q("s", (1,)).tolist()  # the row is s alone
    assert agent.act("s", explore=False) == (1, 2)  # each argmax on its own
    agent.update("t", (0, 1), -10.0, "s", True)  # terminal: no bootstrap
    assert agent.q("t") == pytest.approx([4.0 + 0.5 * (-10 - 4.0), 1.0])


def test_unknown_target_is_refused():
    with pytest.raises(ValueError, match="target must be one of paper, code, chain, not .nope."):
        man.TabularMAQ((2,), target="nope")

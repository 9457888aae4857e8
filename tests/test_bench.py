"""bench/speed.py's FLOP count of one update, by hand on tiny networks (no timing here)."""

import importlib.util
from pathlib import Path

import man

spec = importlib.util.spec_from_file_location("bench_speed", Path(__file__).resolve().parent.parent / "bench" / "speed.py")
speed = importlib.util.module_from_spec(spec)
spec.loader.exec_module(speed)


def test_update_flops_by_hand():
    # MAN, obs 2, nvec (3, 3), hidden 4: stacked layers (2, 5, 4) and (2, 4, 3)
    agent = man.Agent(obs_dim=2, nvec=(3, 3), hidden=(4,))
    forward = 2 * 32 * (2 * 5 * 4 + 2 * 4 * 3)
    assert speed.update_flops(agent, 32) == 5 * forward
    # DQN, one head over 9 joint actions: layers (1, 2, 4) and (1, 4, 9); no greedy chain
    agent = man.Agent(obs_dim=2, nvec=(3, 3), agent="dqn", hidden=(4,))
    assert speed.update_flops(agent, 32) == 4 * 2 * 32 * (2 * 4 + 4 * 9)

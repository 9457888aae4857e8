"""A small goal-only-reward maze for the learning test of the pasted reference block, which may
import nothing of the project: this module imports only gymnasium and numpy."""

import gymnasium as gym
import numpy as np

SIZE, TARGET = 7, (3, 3)
CELLS = [(x, y) for x in range(SIZE) for y in range(SIZE) if (x, y) != TARGET]


class GoalMaze(gym.Env):
    """A 7 x 7 grid with the target in the middle, (3, 3), and a uniform start (not the target);
    sub-action k moves axis k by −1, 0 or +1, held at the walls; +1 and the end at the target,
    0 otherwise; 20 steps. The observation: the position scaled to [−1, 1]."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
    action_space = gym.spaces.MultiDiscrete([3, 3])

    def __init__(self, start=None):
        self.start = start

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.p = np.array(self.start if self.start is not None else CELLS[self.np_random.integers(len(CELLS))])
        self.t = 0
        return self.observation(), {}

    def observation(self):
        return (self.p * (2 / (SIZE - 1)) - 1.0).astype(np.float32)

    def step(self, action):
        self.p = np.clip(self.p + np.asarray(action) - 1, 0, SIZE - 1)
        self.t += 1
        done = bool((self.p == TARGET).all())
        return self.observation(), float(done), done, self.t >= 20, {"is_success": done}


def greedy_success(act) -> float:
    """The success from every start cell; ``act(observation)`` gives the sub-actions."""
    wins = 0
    for cell in CELLS:
        env = GoalMaze(start=cell)
        s, _ = env.reset()
        for _ in range(20):
            s, _, terminated, truncated, _ = env.step(act(s))
            if terminated or truncated:
                break
        wins += terminated
    return wins / len(CELLS)

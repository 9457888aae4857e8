"""The paper's environments as gymnasium environments (Section V).

Importing this module registers them with gymnasium:

- ``man/Maze-v0``: the N-dimensional maze of Section V-A (:class:`MazeEnv`).

``ENVS`` maps the short names that ``man train`` takes to these ids.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
from gymnasium import spaces

ENVS = {"maze": "man/Maze-v0"}


class MazeEnv(gym.Env):
    """The N-dimensional maze (Section V-A): reach the target on a grid of ``size^dims`` cells.

    - Observation: ``(position, target)``, each coordinate scaled from ``[0, size-1]`` to
      ``[-1, 1]``, float32, shape ``(2 dims,)``. The authors feed raw integers; centred inputs
      learn far better (FACTS §4).
    - Action: ``MultiDiscrete([3] * dims)``; sub-action k = 0, 1, 2 moves axis k by -1, 0, +1.
    - Reward: +100 on reaching the target (terminated, ``info["is_success"] = True``); -10 for
      a move that would leave the grid (terminated, the position unchanged); otherwise the
      decrease of the Manhattan distance to the target.
    - Truncated after ``max_steps`` steps (``info["is_success"] = False``).
    - Start and target are drawn per episode from the env's seeded RNG, distinct, unless given.
    """

    metadata = {"render_modes": []}

    def __init__(self, dims=2, size=20, max_steps=40, start=None, target=None):
        if int(dims) < 1:
            raise ValueError(f"dims must be at least 1, not {dims}")
        if int(size) < 2:
            raise ValueError(f"size must be at least 2, not {size}")
        if int(max_steps) < 1:
            raise ValueError(f"max_steps must be at least 1, not {max_steps}")
        self.dims, self.size, self.max_steps = int(dims), int(size), int(max_steps)
        self.fixed_start, self.fixed_target = self._cell(start, "start"), self._cell(target, "target")
        if self.fixed_start is not None and self.fixed_target is not None and np.array_equal(
            self.fixed_start, self.fixed_target
        ):
            raise ValueError("start and target must differ")
        self.observation_space = spaces.Box(-1.0, 1.0, (2 * self.dims,), np.float32)
        self.action_space = spaces.MultiDiscrete([3] * self.dims)
        self.position = self.target = None
        self.t = 0

    def _cell(self, cell, name):
        if cell is None:
            return None
        cell = np.asarray(cell, dtype=np.int64)
        if cell.shape != (self.dims,) or cell.min() < 0 or cell.max() >= self.size:
            raise ValueError(f"{name} must be {self.dims} integers in [0, {self.size - 1}], not {cell.tolist()}")
        return cell

    def _obs(self):
        cells = np.concatenate([self.position, self.target])
        return (cells * (2.0 / (self.size - 1)) - 1.0).astype(np.float32)

    def distance(self):
        """Manhattan distance from the position to the target."""
        return int(np.abs(self.position - self.target).sum())

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.target = self.fixed_target
        if self.target is None:
            self.target = self._draw_cell(avoid=self.fixed_start)
        self.position = self.fixed_start
        if self.position is None:
            self.position = self._draw_cell(avoid=self.target)
        self.position = self.position.copy()
        self.t = 0
        return self._obs(), {"is_success": False}

    def _draw_cell(self, avoid):
        while True:
            cell = self.np_random.integers(0, self.size, self.dims)
            if avoid is None or not np.array_equal(cell, avoid):
                return cell

    def step(self, action):
        action = np.asarray(action, dtype=np.int64)
        if action.shape != (self.dims,) or action.min() < 0 or action.max() > 2:
            raise ValueError(f"action must be {self.dims} sub-actions in {{0, 1, 2}}, not {action.tolist()}")
        self.t += 1
        moved = self.position + action - 1
        success = False
        if moved.min() < 0 or moved.max() >= self.size:
            reward, terminated = -10.0, True  # off the grid: stay put, episode over
        else:
            before = self.distance()
            self.position = moved
            success = bool(np.array_equal(self.position, self.target))
            reward = 100.0 if success else float(before - self.distance())
            terminated = success
        truncated = not terminated and self.t >= self.max_steps
        return self._obs(), reward, terminated, truncated, {"is_success": success}


gym.register(id="man/Maze-v0", entry_point="envs:MazeEnv")

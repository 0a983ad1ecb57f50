"""The plain learned baselines as controllers: DDPG (actor only) and DQN over a (v, w) grid."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from common.rl.ddpg import DDPG
from common.rl.dqn import DQN, grid_actions
from common.rl.io import load_weights
from services.local_controller.core import ControlInput, clip_command
from services.local_controller.npmlp import NumpyDDPG, NumpyDQN

# the discrete baseline's actions: 3 speeds x 5 turn rates (DESIGN.md robot limits)
DQN_GRID = grid_actions([0.0, 0.25, 0.5], [-1.0, -0.5, 0.0, 0.5, 1.0])


class DDPGController:
    """A DDPG actor alone: ``ddpg``, and ``oddpg-actor`` (ODDPG's weights without Q-filter and PID)."""

    last_source = "actor"

    def __init__(self, agent: DDPG, name: str = "ddpg") -> None:
        self.agent, self.name = agent, name
        self.policy = NumpyDDPG(agent)  # the forward pass in numpy (npmlp.py); torch trains
        torch.set_num_threads(1)

    @classmethod
    def from_file(cls, path: str | Path, name: str = "ddpg") -> DDPGController:
        return cls(DDPG.load(path), name)

    def reset(self) -> None:
        pass

    def act(self, inp: ControlInput) -> tuple[float, float]:
        a = self.policy.act(inp.obs)
        return clip_command(float(a[0]), float(a[1]))


class DQNController:
    name = "dqn"
    last_source = "actor"

    def __init__(self, agent: DQN, grid: np.ndarray = DQN_GRID) -> None:
        if agent.n_actions != len(grid):
            raise ValueError(f"DQN has {agent.n_actions} actions but the grid has {len(grid)}")
        self.agent, self.grid = agent, np.asarray(grid, np.float32)
        self.policy = NumpyDQN(agent)
        torch.set_num_threads(1)

    @classmethod
    def from_file(cls, path: str | Path) -> DQNController:
        agent = DQN.load(path)
        _, meta = load_weights(path)
        return cls(agent, np.asarray(meta.get("grid", DQN_GRID), np.float32))

    def reset(self) -> None:
        pass

    def act(self, inp: ControlInput) -> tuple[float, float]:
        v, w = self.grid[self.policy.act(inp.obs)]
        return clip_command(float(v), float(w))

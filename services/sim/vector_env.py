"""``AgvNavVectorEnv``: N robots of :class:`AgvNavEnv` stepped in one process, with one batched cast.

Each robot has its own world (its own :class:`SimCore`: pybullet for its contacts, its own movers
and clock), from ``worlds``: one world for all (each robot then has its own copy) or several, robot
i taking ``worlds[i % len(worlds)]``. A step drives every robot (``AgvNavEnv._act``), casts all
their scans in one :class:`LidarBatch` call, then finishes each robot's step with its own sensor
model, reward and observation (``SimCore.sense``, ``AgvNavEnv._sense``): exactly what
``AgvNavEnv.step`` does, and the batched ranges are the same bits as a robot's own cast. So the
transitions are those of N ``AgvNavEnv`` with the same seeds under gymnasium's ``SyncVectorEnv``
(next-step autoreset: the step after an episode ends returns the new episode's first observation,
reward 0, not terminated). With the pybullet caster each robot casts on its own.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_differing_spaces, batch_space

from services.sim.env import AgvNavEnv
from services.sim.lidar2d import LidarBatch
from services.sim.world import World

WorldSpec = str | Path | World


class AgvNavVectorEnv(gym.vector.VectorEnv):
    """``n`` AgvNavEnv robots, each in its own world; ``env_kwargs`` go to every AgvNavEnv."""

    def __init__(self, n: int, worlds: WorldSpec | Sequence[WorldSpec] = "open8x8", **env_kwargs: Any) -> None:
        if n < 1:
            raise ValueError(f"n must be >= 1, got {n}")
        specs = [worlds] if isinstance(worlds, (str, Path, World)) else list(worlds)
        if not specs:
            raise ValueError("worlds must name at least one world")
        self.envs = [AgvNavEnv(specs[i % len(specs)], **env_kwargs) for i in range(n)]
        self.num_envs = n
        first = self.envs[0]
        self.metadata = dict(first.metadata, autoreset_mode=AutoresetMode.NEXT_STEP)
        self.render_mode = first.render_mode
        self.single_action_space = first.action_space
        if any(e.action_space != first.action_space for e in self.envs):
            raise ValueError("every robot must have the same action space (the same robot limits)")
        self.action_space = batch_space(self.single_action_space, n)
        self.single_observation_space = first.observation_space
        # the target's bounds follow the world's size: worlds of other sizes give other bounds
        if all(e.observation_space == first.observation_space for e in self.envs):
            self.observation_space = batch_space(self.single_observation_space, n)
        else:
            self.observation_space = batch_differing_spaces([e.observation_space for e in self.envs])
        self._batch: LidarBatch | None = None
        self._batch_for: list[Any] = []  # the casters self._batch was built from
        self._autoreset = np.zeros(n, bool)
        self._obs: list[np.ndarray] = [np.zeros(first.observation_space.shape, np.float32)] * n

    # ------------------------------------------------------------------ gymnasium VectorEnv API
    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Seeds as SyncVectorEnv takes them: None, an int (robot i gets seed + i) or one per robot;
        ``options["reset_mask"]`` resets only the robots it marks."""
        n = self.num_envs
        seeds = [None] * n if seed is None else [seed + i for i in range(n)] if isinstance(seed, int) else list(seed)
        if len(seeds) != n:
            raise ValueError(f"got {len(seeds)} seeds for {n} robots")
        options = dict(options or {})
        mask = options.pop("reset_mask", None)
        if mask is None:
            mask = np.ones(n, bool)
        elif not (isinstance(mask, np.ndarray) and mask.dtype == np.bool_ and mask.shape == (n,) and mask.any()):
            raise ValueError(f"options['reset_mask'] must be a bool array of shape ({n},) with a True")
        infos: dict[str, Any] = {}
        for i in np.flatnonzero(mask):
            self._obs[i], info = self.envs[i].reset(seed=seeds[i], options=options or None)
            infos = self._add_info(infos, info, i)
        self._autoreset[mask] = False
        return np.stack(self._obs), infos

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        actions = np.asarray(actions)
        n = self.num_envs
        if actions.shape[0] != n:
            raise ValueError(f"expected {n} actions, got {actions.shape[0]}")
        rewards = np.zeros(n, np.float64)
        terminated = np.zeros(n, np.bool_)
        truncated = np.zeros(n, np.bool_)
        infos: dict[str, Any] = {}
        driving = np.flatnonzero(~self._autoreset).tolist()
        states = {i: self.envs[i]._act(actions[i]) for i in driving}
        ranges = self._cast(driving)
        for i in range(n):
            env = self.envs[i]
            if self._autoreset[i]:
                self._obs[i], info = env.reset()
            else:
                scan = env.core.sense("r0", ranges[i])
                self._obs[i], rewards[i], terminated[i], truncated[i], info = env._sense(states[i], scan)
            infos = self._add_info(infos, info, i)
        self._autoreset = terminated | truncated
        return np.stack(self._obs), rewards, terminated, truncated, infos

    def _cast(self, robots: list[int]) -> dict[int, np.ndarray]:
        """Every driving robot's exact ranges, in one batched cast when all use the 2-D caster."""
        batch = self._caster_batch()
        if batch is None:
            return {i: self.envs[i].core.exact_ranges("r0") for i in robots}
        cores = [self.envs[i].core for i in robots]
        poses = np.array([c.robots["r0"].pose for c in cores]).reshape(-1, 3)
        out = batch.cast(poses, [c.mover_xy for c in cores], None, robots)
        return dict(zip(robots, out))

    def _caster_batch(self) -> LidarBatch | None:
        """The batch over every robot's current 2-D caster (None with the pybullet caster), built
        again when a robot's world was swapped (AgvNavEnv.set_world makes its caster anew): a batch
        kept from before would cast against the old world."""
        casters = [e.core.lidar2d for e in self.envs]
        if len(casters) != len(self._batch_for) or any(a is not b for a, b in zip(casters, self._batch_for)):
            self._batch_for = casters
            self._batch = LidarBatch(casters) if all(c is not None for c in casters) else None  # type: ignore[arg-type]
        return self._batch

    def render(self) -> tuple[Any, ...] | None:
        return tuple(e.render() for e in self.envs) if self.render_mode is not None else None

    def close_extras(self, **kwargs: Any) -> None:
        for e in self.envs:
            e.close()

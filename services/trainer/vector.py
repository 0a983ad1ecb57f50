"""`agv train local --envs N`: N robots in one :class:`AgvNavVectorEnv` (one batched cast per step).

:class:`VectorTrain` is what :class:`actor.VectorActor` steps: ``reset_one(i, seed, options)`` resets
robot i alone (the vector env's ``reset_mask``) with that episode's own seed and options, so each robot
runs the episodes a single AgvNavEnv would (the same start option, its own reset-seed stream), and
``step`` returns the info of each robot whose episode ended as its own dict (the others' empty).

Why explicit resets instead of the vector env's next-step autoreset: an autoreset calls
``AgvNavEnv.reset()`` with no seed and no options, so it cannot start at the origin (``--starts
origin`` is a reset option) nor take a drawn world's start, sensors and range bias; and it spends one
vector step per episode on a reset step whose transition the replay must not get. With a robot reset
as soon as its episode ends, every step of every robot is a transition of one episode.

Worlds: a fixed ``--world`` runs every robot in it (its own copy); a comma list puts robot i in world
i mod k (so ``--envs`` must be at least k). Where ``--world`` draws generated worlds, each robot has
its own :class:`worlds.TrainWorlds` (its own world every ``--world-every`` of its episodes, its own
sensor and start draws: robot 0's are a lone robot's, robot i's keyed by i too), all on one curriculum
clock, the env steps of all robots.
"""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["VectorTrain", "make_vector_env"]


class VectorTrain:
    """An AgvNavVectorEnv with per-robot resets and per-robot infos; ``worlds``: a TrainWorlds per robot
    (training across generated worlds) or None (fixed worlds)."""

    def __init__(self, venv: Any, worlds: list[Any] | None = None) -> None:
        self.venv, self.worlds = venv, worlds
        self.num_envs = venv.num_envs
        self.steps = 0  # env steps of all robots: the curriculum's clock
        self.single_observation_space = venv.single_observation_space
        self.single_action_space = venv.single_action_space

    # the trainer reads these of its env (local_train.train)
    @property
    def observation_space(self) -> Any:
        return self.single_observation_space

    @property
    def action_space(self) -> Any:
        return self.single_action_space

    def reset_one(self, robot: int, seed: int, options: dict[str, Any] | None) -> np.ndarray:
        opts = dict(options or {})
        if self.worlds is not None:
            tw = self.worlds[robot]
            tw.steps = self.steps
            opts = tw.prepare(opts)  # a world swap: the vector env's batched cast follows it itself
        mask = np.zeros(self.num_envs, bool)
        mask[robot] = True
        seeds: list[int | None] = [None] * self.num_envs
        seeds[robot] = seed
        obs, _ = self.venv.reset(seed=seeds, options={**opts, "reset_mask": mask})
        return obs[robot]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, list[dict]]:
        obs, rew, term, trunc, infos = self.venv.step(actions)
        self.steps += self.num_envs
        # the actor reads a robot's info only where its episode ended (the outcome, the world's tags)
        per: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(term | trunc):
            per[i] = unbatch_info(infos, i)
            if self.worlds is not None:
                per[i] = self.worlds[i]._tag(per[i])
        return obs, rew, term, trunc, per

    def close(self) -> None:
        self.venv.close()


def unbatch_info(infos: dict[str, Any], i: int) -> dict[str, Any]:
    """Robot i's info from a gymnasium vector info dict (each key with its ``_key`` mask)."""
    out: dict[str, Any] = {}
    for k, v in infos.items():
        if k.startswith("_") or not infos.get(f"_{k}", np.zeros(i + 1, bool))[i]:
            continue
        out[k] = unbatch_info(v, i) if isinstance(v, dict) else v[i]
    return out


def make_vector_env(cfg: Any, reward: Any) -> VectorTrain:
    """The training env of ``cfg`` (a LocalTrainConfig) with ``cfg.envs`` robots."""
    from services.sim.core import LidarConfig
    from services.sim.env import GoalSamplerConfig
    from services.sim.vector_env import AgvNavVectorEnv
    from services.trainer.envs import split_worlds
    from services.trainer.worlds import (
        SensorRanges,
        TrainWorlds,
        WorldSchedule,
        parse_items,
        uses_schedule,
    )

    n = int(cfg.envs)
    if not uses_schedule(cfg.world):
        names = split_worlds(cfg.world)
        if n < len(names):
            raise ValueError(f"--envs {n} is fewer than the {len(names)} worlds of --world (robot i trains in "
                             f"world i mod {len(names)})")
        sampler = GoalSamplerConfig(random_start=cfg.starts == "random",
                                    line_of_sight_goals=cfg.goals == "line_of_sight")
        return VectorTrain(AgvNavVectorEnv(n, worlds=names, goal_sampler=sampler, reward=reward))
    items = parse_items(cfg.world)
    scheds = [WorldSchedule(items, cfg.seed, robot=i) for i in range(n)]
    sensors = (SensorRanges(tuple(cfg.lidar_noise_range), tuple(cfg.lidar_dropout_range),
                            tuple(cfg.lidar_bias_range), tuple(cfg.odom_noise))
               if cfg.sensors == "random" else None)
    steps = cfg.curriculum_steps if cfg.curriculum == "open-to-narrow" else 0
    first = [s.world(0, 0.0 if steps else 1.0)[1] for s in scheds]  # block 0's worlds (set again at reset)
    sampler = GoalSamplerConfig(max_goal_distance=cfg.goal_max_distance, line_of_sight_goals=cfg.goals == "line_of_sight")
    venv = AgvNavVectorEnv(n, worlds=first, goal_sampler=sampler, lidar=LidarConfig(), reward=reward)
    return VectorTrain(venv, [TrainWorlds(e, s, cfg.world_every, sensors, steps) for e, s in zip(venv.envs, scheds)])

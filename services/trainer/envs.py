"""The controller's training env (the sim's AgvNavEnv) and the few things the trainer asks of it."""

from __future__ import annotations

from typing import Any

import numpy as np

START = (0.0, 0.0, 0.0)  # the paper: the vehicle is reset to the origin each episode
GOALS = ("random", "line_of_sight")
STARTS = ("origin", "random")  # training only: "random" = any reachable cell, random heading


def make_env(world: str = "open8x8", goals: str = "random", random_start: bool = False, **kw: Any) -> Any:
    """AgvNavEnv; ``goals``: "random" (any reachable target) or "line_of_sight" (a clear straight line).

    ``world`` may name several worlds separated by commas ("open8x8,arena_dynamic"): a
    :class:`WorldMix` then trains (and evaluates) on all of them, one world per episode.
    """
    if goals not in GOALS:
        raise ValueError(f"goals must be one of {', '.join(GOALS)}, got {goals!r}")
    from services.sim.env import AgvNavEnv, GoalSamplerConfig  # lazy: pybullet

    if random_start:
        kw["goal_sampler"] = GoalSamplerConfig(random_start=True)
    names = split_worlds(world)
    envs = [AgvNavEnv(world=w, line_of_sight_goals=goals == "line_of_sight", **kw) for w in names]
    return envs[0] if len(envs) == 1 else WorldMix(envs)


def split_worlds(world: str) -> list[str]:
    return [w.strip() for w in world.split(",") if w.strip()]


class WorldMix:
    """Several envs behind one gymnasium-style interface; episode seed s runs in world s mod n.

    The world follows from the reset seed alone, so evaluations over seeds base..base+k meet the same
    worlds and targets every time. The worlds must share the robot and lidar (the same spaces).
    """

    def __init__(self, envs: list[Any]) -> None:
        shapes = {e.observation_space.shape for e in envs}
        if len(shapes) != 1:
            raise ValueError(f"the worlds' observations differ in shape: {sorted(shapes)}")
        self.envs = envs
        self.current = envs[0]
        self.observation_space, self.action_space = envs[0].observation_space, envs[0].action_space

    @property
    def unwrapped(self) -> Any:
        return self.current.unwrapped

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        self.current = self.envs[(seed or 0) % len(self.envs)]
        return self.current.reset(seed=seed, options=options)

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        return self.current.step(action)

    def close(self) -> None:
        for e in self.envs:
            e.close()


def reset_options(starts: str = "origin") -> dict[str, Any]:
    """Start at the origin (the env samples a reachable target from its seeded generator), or, with
    ``starts="random"``, let the env sample the start too (it needs ``make_env(random_start=True)``)."""
    return {"start": list(START)} if starts == "origin" else {}


def env_dt(env: Any) -> float:
    return float(env.unwrapped.robot_cfg.control_period)


def raw_scan(env: Any) -> tuple[np.ndarray, float, float]:
    """The env's latest raw ranges and their angles (for DWA and the safety checks)."""
    u = env.unwrapped
    return u.last_scan, float(u.lidar_cfg.angle_min), float(u.lidar_cfg.angle_increment)

"""Evaluation of local controllers in the env: success / collision / timeout over fixed targets.

Episode i resets the env with ``seed = base_seed + i``, so every controller meets the same targets.
Any controller of the registry (``make_controller(name, weights)``) is evaluated through the same
run-time code the node uses (:class:`ControlInput` from the env's state and raw scan), without
exploration and without the waypoint follower (so nothing overrides a command). ``pid_share`` is the
fraction of the executed commands the PID decided (``Controller.last_source``), pooled over all
steps: 0 for the actor alone (``oddpg-actor``, ``ddpg``), 1 for ``pid``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from services.local_controller.core import ControlInput, Controller, make_controller
from services.trainer.actor import outcome_of
from services.trainer.envs import env_dt, raw_scan, reset_options


@dataclass
class EvalResult:
    name: str
    episodes: list[dict[str, Any]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        n = len(self.episodes)
        c = Counter(e["outcome"] for e in self.episodes)
        reached = [e for e in self.episodes if e["outcome"] == "reached"]
        counted = [e for e in self.episodes if "pid_steps" in e]  # episodes that said who acted
        steps = sum(e["steps"] for e in counted)
        return {"controller": self.name, "episodes": n,
                "success_rate": c["reached"] / n if n else 0.0,
                "collision_rate": c["collision"] / n if n else 0.0,
                "timeout_rate": c["timeout"] / n if n else 0.0,
                "mean_return": float(np.mean([e["ret"] for e in self.episodes])) if n else 0.0,
                "mean_steps_reached": float(np.mean([e["steps"] for e in reached])) if reached else 0.0,
                "pid_share": sum(e["pid_steps"] for e in counted) / steps if steps else None}


def evaluate_controller(env: Any, ctrl: Controller, episodes: int, base_seed: int = 10_000,
                        name: str | None = None,
                        on_episode: Callable[[dict[str, Any]], None] | None = None) -> EvalResult:
    res = EvalResult(name or ctrl.name)
    dt = env_dt(env)
    for i in range(episodes):
        obs, info = env.reset(seed=base_seed + i, options=reset_options())
        ctrl.reset()
        ret, steps, pid_steps, term, trunc = 0.0, 0, 0, False, False
        while not (term or trunc):
            r, amin, ainc = raw_scan(env)
            v, w = ctrl.act(ControlInput.from_obs(obs, dt=dt, ranges=r, angle_min=amin, angle_increment=ainc))
            pid_steps += ctrl.last_source == "pid"
            obs, rew, term, trunc, info = env.step(np.array([v, w], np.float32))
            ret += float(rew)
            steps += 1
        ep = {"seed": base_seed + i, "outcome": outcome_of(bool(term), info), "ret": ret, "steps": steps,
              "pid_steps": pid_steps}
        res.episodes.append(ep)
        if on_episode:
            on_episode(ep)
    return res


def evaluate_named(env: Any, algo: str, weights: str | None, episodes: int, base_seed: int = 10_000,
                   on_episode=None) -> EvalResult:
    return evaluate_controller(env, make_controller(algo, weights), episodes, base_seed,
                               name=algo, on_episode=on_episode)

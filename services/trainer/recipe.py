"""`agv train local`'s defaults, written once: the loop's config and the recipe of the paper's ablation.

Three places hold training defaults, each for its own values:

- the algorithm configs (``common.rl.ddpg.DDPGConfig``, ``services.local_controller.oddpg.ODDPGConfig``,
  ``common.rl.dqn.DQNConfig``): Table 1's values (discount, learning rates, soft update, replay size) and
  every choice the recipe below leaves alone. ``LOCAL_ALGOS`` (``algos.py``) builds them from exactly
  the keywords it is given, so an option not given is the algorithm config's own default;
- :class:`LocalTrainConfig`: the in-process loop (steps, budget, update-to-data ratio, evaluations);
  its defaults are the ablation's recipe;
- :class:`AlgoRecipe`: the recipe's choices the paper leaves open (network size, n-step returns, OU
  noise, the PID floor's schedule and the Q-filter margin), handed to ``LOCAL_ALGOS`` as keywords.

The CLI reads its defaults from these two dataclasses, so `agv train local --algo oddpg|ddpg --seed S`
is the ablation's run (README, MODEL_CARD_oddpg_nobc.md). This module imports no torch: the CLI reads
it when it starts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

LOCAL_ALGOS = ("oddpg", "ddpg", "dqn")
CURRICULA = ("none", "open-to-narrow")
SENSOR_MODES = ("random", "fixed")  # the keys of algos.LOCAL_ALGOS (that module imports torch)

# the recipe's update-to-data ratio where an algorithm's differs: DQN's shipped run (MODEL_CARD_dqn.md)
# used 0.5
UTD_BY_ALGO: dict[str, float] = {"dqn": 0.5}


@dataclass(frozen=True)
class LocalTrainConfig:
    algo: str = "oddpg"
    steps: int = 1_000_000        # the recipe: --max-minutes ends it first
    seed: int = 0
    world: str = "open8x8"
    max_minutes: float = 35.0     # the ablation's one budget
    chunk: int = 50               # env steps between learner turns
    sync_every: int = 50          # env steps between weight hand-overs
    utd: float = 1.0              # updates per env step (dqn: UTD_BY_ALGO; use for_algo)
    batch_size: int = 128
    warmup: int = 1000
    log_every: int = 2000         # steps between interval records
    eval_every: int = 10_000
    eval_episodes: int = 50
    final_eval: int = 200
    eval_seed: int = 10_000
    goals: str = "random"
    time_penalty: float = 0.0     # per-step penalty added to eq. (3) (0 = the paper's reward)
    proximity_penalty: float = 0.0  # shaping: up to this much per step near obstacles (0 = eq. (3))
    init: str = ""                # weights file to start from (fine-tuning); "" = fresh networks
    starts: str = "origin"        # training episodes start at the origin (the paper) or "random"
    # training across generated worlds (services/trainer/worlds.py): used only where --world names a
    # generated family without a seed (gen:mixed, gen:warehouse:aisle=1.0, ...); fixed-world runs (the
    # paper's open8x8, the ablation) are untouched by every field below
    world_every: int = 10         # episodes per drawn world (a swap costs ~30 ms, an episode ~2-20 s)
    sensors: str = "random"       # "random": per-episode lidar / odometry draws from the ranges below; "fixed"
    # per-episode draws, each uniform in [lo, hi]; they cover the benchmark's sigma 0.01 m and 1 % dropouts
    lidar_noise_range: tuple[float, float] = (0.005, 0.02)   # m, Gaussian sigma on every return
    lidar_dropout_range: tuple[float, float] = (0.0, 0.02)   # probability a beam returns nothing
    lidar_bias_range: tuple[float, float] = (-0.02, 0.02)    # m added to every return of the episode
    odom_noise: tuple[float, float] = (0.0, 0.0)  # max velocity error, max heading drift (deg/s); 0 = off
    curriculum: str = "none"      # or "open-to-narrow": wide aisles, few obstacles, no movers first
    curriculum_steps: int = 100_000  # env steps over which open-to-narrow reaches the full ranges
    eval_worlds: int = 8          # fixed generated evaluation worlds per generated family named
    goal_max_distance: float = 4.0  # m, straight line: drawn worlds' targets (a waypoint's reach, not a maze)
    # `--envs N` (services/trainer/vector.py): robots stepped together in one AgvNavVectorEnv; 1 = the
    # single-env actor. The learner does updates_per_step updates per vector step (None: utd), so the
    # update-to-data ratio is updates_per_step / envs (Stable-Baselines3's gradient_steps with n_envs)
    envs: int = 1
    updates_per_step: float | None = None

    @classmethod
    def for_algo(cls, algo: str, **kw: Any) -> LocalTrainConfig:
        """The recipe's loop for ``algo`` (its update-to-data ratio), with ``kw`` over it."""
        return cls(**{"algo": algo, "utd": UTD_BY_ALGO.get(algo, cls.utd), **kw})


@dataclass(frozen=True)
class AlgoRecipe:
    """The ablation recipe's algorithm options: ``LOCAL_ALGOS`` keywords that differ from the algorithm
    configs' defaults (everything else, e.g. ``bc_weight`` 0 and the PID floor from 1 to 0, stays theirs)."""

    hidden: tuple[int, ...] = (128, 128)
    n_step: int = 5               # with the paper's soft update (tau 0.001) 1-step TD learns nothing in 25 min
    noise: str = "ou"
    noise_std: float = 0.25
    floor_decay_steps: int = 60_000  # oddpg: the PID floor falls from 1 to 0 over these env steps
    q_margin: float = -3.0        # oddpg: the actor acts unless the critic rates the PID 3 above it

    ODDPG_ONLY = ("floor_decay_steps", "q_margin")
    DQN_TAKES = ("hidden",)       # DQN has no n-step returns, noise, PID or Q-filter

    def kwargs(self, algo: str) -> dict[str, Any]:
        """The recipe as ``LOCAL_ALGOS[algo]`` keywords (only those ``algo`` takes)."""
        kw = dataclasses.asdict(self)
        if algo == "dqn":
            return {k: v for k, v in kw.items() if k in self.DQN_TAKES}
        if algo != "oddpg":
            return {k: v for k, v in kw.items() if k not in self.ODDPG_ONLY}
        return kw


RECIPE = AlgoRecipe()

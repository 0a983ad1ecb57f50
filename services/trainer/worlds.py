"""Training across worlds: a new generated world every K episodes, randomised sensors, a curriculum.

A ``--world`` list item that names a generated family without a seed (``gen:mixed``,
``gen:warehouse:aisle=1.0``) is *drawn*: every ``world_every`` episodes :class:`TrainWorlds` picks an
item of the list and, for a drawn one, generates a world with a seed from the training seed's own
stream (:data:`TRAIN_WORLD_STREAM`), always below :data:`EVAL_SEED_MIN` and so below the benchmark's
``procgen.BENCHMARK_SEED_MIN``. Fixed items (``open8x8``, ``gen:clutter:seed=3``) are picked as they
are. The world is swapped on the same env and pybullet client (``AgvNavEnv.set_world``).

Per episode, all from streams keyed by (training seed, episode), so a run is deterministic per seed:

- a start in the world's valid start region (``procgen.valid_starts``: reachable, 0.4 m clear, any
  heading) and a reachable target 1 m .. ``goal_max_distance`` away (the env's goal sampler);
- sensors (``sensors="random"``): lidar noise sigma, dropout probability and range bias, each uniform
  in its range; odometry velocity error and heading drift uniform in [0, max] (off when max is 0).

The curriculum ``open-to-narrow`` draws each family's difficulty parameters from a range that moves
linearly, over ``curriculum_steps`` env steps, from an open one (1.4-1.6 m aisles, up to 8 clutter
obstacles, wide corridors and doors, no movers) to the full one (:data:`RANGES`). Without it every
world draws from the full ranges. Parameters a name gives (``aisle=1.0``) are kept as given.

Evaluations run on :class:`EvalWorlds`, a fixed set: the fixed items, and per drawn item
``eval_worlds`` worlds with seeds from ``EVAL_SEED_MIN`` on (full ranges, not the training seed's),
with the benchmark's fixed sensing (sigma 0.01 m, 1 % dropouts, no bias), so curves of any run and
seed are comparable. Episode seed s runs in world s mod n from a start fixed by s.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from services.sim import procgen
from services.sim.world import World, load_world

TRAIN_WORLD_STREAM = 12_001  # first key word of the world draws (no hash(): the same in any process)
SENSOR_STREAM = 12_002
START_STREAM = 12_003
EVAL_WORLD_STREAM = 12_004
EVAL_START_STREAM = 12_005
EVAL_SEED_MIN = 900_000      # evaluation worlds' seeds start here; training draws stay below
EVAL_SEEDS_PER_ITEM = 10_000  # drawn item j's evaluation seeds: EVAL_SEED_MIN + j * this + k
EVAL_LIDAR_NOISE = 0.01      # m: the benchmark's sensing (services/stack/benchmarks/nav.py)
EVAL_LIDAR_DROPOUT = 0.01
MOVER_SHARE = 0.5            # share of drawn worlds with movers (where the range allows any)

# per family, per parameter: (open range, full range); the curriculum moves linearly from one to the other
RANGES: dict[str, dict[str, tuple[tuple[float, float], tuple[float, float]]]] = {
    "warehouse": {"aisle": ((1.4, 1.6), (0.8, 1.6)), "pallets": ((0, 0), (0, 6)), "endcaps": ((0.0, 0.0), (0.0, 1.0))},
    "clutter": {"n": ((5, 8), (5, 20))},
    "corridor": {"width": ((1.3, 1.5), (0.8, 1.5))},
    "office": {"door": ((0.95, 1.0), (0.8, 1.0)), "furniture": ((0, 0), (0, 3))},
}
MOVERS_RANGE = ((0, 0), (1, 4))  # movers in a dynamic world: none while open, 1-4 at the full range


# ---------------------------------------------------------------------------- the --world list


@dataclass(frozen=True)
class Item:
    """One ``--world`` list entry: ``family`` is None for a fixed world, else the family to draw."""

    name: str
    family: str | None = None
    params: tuple[tuple[str, float | int], ...] = ()


def is_drawn(name: str) -> bool:
    """A generated family named without a seed: a new world is drawn from it every K episodes."""
    return procgen.is_gen_name(name) and not any(p.strip().startswith("seed=") for p in name.split(":")[1:])


def parse_items(world: str) -> list[Item]:
    from services.trainer.envs import split_worlds

    out = []
    for name in split_worlds(world):
        if is_drawn(name):
            spec = procgen.parse_gen_name(name)  # GenError (one line) on a bad family or parameter
            out.append(Item(name, spec.family, spec.params))
        else:
            out.append(Item(name))
    return out


def uses_schedule(world: str) -> bool:
    from services.trainer.envs import split_worlds

    return any(is_drawn(w) for w in split_worlds(world))


# ---------------------------------------------------------------------------- drawing worlds


def _lerp(a: tuple[float, float], b: tuple[float, float], p: float) -> tuple[float, float]:
    return a[0] + (b[0] - a[0]) * p, a[1] + (b[1] - a[1]) * p


def _uniform(spec: procgen.Spec, lohi: tuple[float, float], rng: np.random.Generator) -> float | int:
    lo, hi = max(lohi[0], spec.lo), min(lohi[1], spec.hi)
    if spec.integer:
        return int(rng.integers(int(math.ceil(lo - 1e-9)), int(math.floor(hi + 1e-9)) + 1))
    return round(float(rng.uniform(lo, hi)), 2)  # procgen's 1 cm lattice: readable names


def draw_params(family: str, p: float, rng: np.random.Generator) -> dict[str, float | int]:
    """The curriculum's parameters of a base family at progress p (0 = open, 1 = full ranges)."""
    specs = procgen.param_specs(family)
    out = {k: _uniform(specs[k], _lerp(op, full, p), rng) for k, (op, full) in RANGES[family].items()}
    lo, hi = _lerp(*MOVERS_RANGE, p)
    dynamic = rng.random() < MOVER_SHARE  # drawn always, so the stream does not depend on p
    movers = _uniform(specs["movers"], (max(lo, 1), hi), rng) if hi >= 1 else 0
    out["movers"] = movers if dynamic else 0
    return out


def generate_drawn(item: Item, seed: int, p: float, rng: np.random.Generator) -> tuple[str, World]:
    """A world of a drawn item: family (mixed picks one), curriculum parameters, the name's over them."""
    procgen.check_training_seed(seed)  # never reached by the draws: a guard for the seed ranges
    family = item.family if item.family != "mixed" else procgen.BASE_FAMILIES[int(rng.integers(4))]
    assert family is not None
    params = {**draw_params(family, p, rng), **dict(item.params)}
    while True:
        try:
            return procgen.gen_name(family, seed, **params), procgen.generate(family, seed, **params)
        except procgen.GenError:  # "no room for a mover": fewer movers, same layout
            if int(params.get("movers", 0)) == 0 or "movers" in dict(item.params):
                raise
            params["movers"] = int(params["movers"]) - 1


class WorldSchedule:
    """Which world block b (episodes b*K .. b*K+K-1) of a training seed runs in."""

    def __init__(self, items: list[Item], seed: int, robot: int = 0) -> None:
        if not items:
            raise ValueError("no worlds")
        self.items, self.seed = items, int(seed)
        # `--envs N`: robot i > 0 draws its own worlds, sensors and starts (robot 0's keys are a lone robot's)
        self.robot_key: tuple[int, ...] = (int(robot),) if robot else ()

    def world(self, block: int, progress: float) -> tuple[str, World]:
        rng = np.random.default_rng([TRAIN_WORLD_STREAM, self.seed, int(block), *self.robot_key])
        item = self.items[int(rng.integers(len(self.items)))]
        if item.family is None:
            return item.name, load_world(item.name)
        return generate_drawn(item, int(rng.integers(0, EVAL_SEED_MIN)), progress, rng)


# ---------------------------------------------------------------------------- sensors


@dataclass(frozen=True)
class SensorRanges:
    noise: tuple[float, float]
    dropout: tuple[float, float]
    bias: tuple[float, float]
    odom: tuple[float, float] = (0.0, 0.0)  # max velocity error, max heading drift in deg/s

    def draw(self, rng: np.random.Generator) -> dict[str, float]:
        """One episode's sensing; every value is drawn (0-wide ranges too) so streams stay aligned."""
        u = [float(rng.uniform(lo, hi)) for lo, hi in (self.noise, self.dropout, self.bias)]
        ve, dr = (float(rng.uniform(0.0, m)) for m in self.odom)
        return {"noise_std": u[0], "dropout": u[1], "range_bias": u[2], "velocity_error": ve, "drift_deg_s": dr}


def apply_sensors(env: Any, s: Mapping[str, float]) -> None:
    """Set an AgvNavEnv's lidar noise / dropout and odometry noise for its next reset (the bias goes in
    through reset's ``range_bias`` option; SimCore reads these configs on every reset and scan)."""
    from services.sim.core import OdomNoiseConfig

    lc = replace(env.core.lidar_cfg, noise_std=s["noise_std"], dropout=s["dropout"], range_bias=0.0)
    env.core.lidar_cfg = env.lidar_cfg = lc
    env.core.odom_noise = OdomNoiseConfig(velocity_error=s["velocity_error"],
                                          heading_drift=math.radians(s["drift_deg_s"]))


# ---------------------------------------------------------------------------- the envs


class TrainWorlds:
    """One AgvNavEnv whose world changes every ``every`` episodes (gymnasium-style reset / step).

    ``steps`` counts env steps (the curriculum's clock, the same for the same seed); ``info`` carries
    ``world`` and ``sensors`` at reset and at the episode's end (the training log's episode lines).
    """

    def __init__(self, env: Any, schedule: WorldSchedule, every: int, sensors: SensorRanges | None,
                 curriculum_steps: int = 0) -> None:
        self.env, self.schedule, self.every = env, schedule, int(every)
        self.sensors, self.curriculum_steps = sensors, int(curriculum_steps)
        self.episodes = self.steps = self.swaps = 0
        self.world_name = ""
        self.drawn: dict[str, float] = {}

    @property
    def observation_space(self) -> Any:
        return self.env.observation_space

    @property
    def action_space(self) -> Any:
        return self.env.action_space

    @property
    def unwrapped(self) -> Any:
        return self.env

    @property
    def progress(self) -> float:
        """The curriculum's progress: 1 (full ranges) without one."""
        return min(1.0, self.steps / self.curriculum_steps) if self.curriculum_steps > 0 else 1.0

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        obs, info = self.env.reset(seed=seed, options=self.prepare(options))
        return obs, self._tag(info)

    def prepare(self, options: dict[str, Any] | None = None) -> dict[str, Any]:
        """The next episode's world (swapped on the env when its block starts), sensors and start: the
        reset options that go with them. ``reset`` resets the env with them; a vector env's robot too."""
        if self.episodes % self.every == 0:
            self.world_name, world = self.schedule.world(self.episodes // self.every, self.progress)
            self.env.set_world(world)
            self.swaps += 1
        key = [self.schedule.seed, self.episodes, *self.schedule.robot_key]
        opts = dict(options or {})
        if self.sensors is not None:
            self.drawn = self.sensors.draw(np.random.default_rng([SENSOR_STREAM, *key]))
            apply_sensors(self.env, self.drawn)
            opts["range_bias"] = self.drawn["range_bias"]
        start = procgen.valid_starts(self.env.world, 1, np.random.default_rng([START_STREAM, *key]))[0]
        opts["start"] = [float(v) for v in start]  # the world's start region, not the origin
        self.episodes += 1
        return opts

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        obs, rew, term, trunc, info = self.env.step(action)
        self.steps += 1
        return obs, rew, term, trunc, self._tag(info) if term or trunc else info

    def _tag(self, info: dict) -> dict:
        info["world"] = self.world_name
        if self.drawn:
            info["sensors"] = {k: round(v, 5) for k, v in self.drawn.items()}
        return info

    def close(self) -> None:
        self.env.close()


class EvalWorlds:
    """A fixed evaluation set, one env per world; episode seed s: world s mod n, a start fixed by s.

    The start given in ``options`` is replaced (the origin lies inside a rack in most generated worlds).
    """

    def __init__(self, envs: list[Any], names: list[str]) -> None:
        self.envs, self.names = envs, names
        self.current = envs[0]
        self.observation_space, self.action_space = envs[0].observation_space, envs[0].action_space

    @property
    def unwrapped(self) -> Any:
        return self.current

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict]:
        s = int(seed or 0)
        self.current = self.envs[s % len(self.envs)]
        start = procgen.valid_starts(self.current.world, 1, np.random.default_rng([EVAL_START_STREAM, s]))[0]
        obs, info = self.current.reset(seed=s, options={**(options or {}), "start": [float(v) for v in start]})
        info["world"] = self.names[s % len(self.envs)]
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict]:
        return self.current.step(action)

    def close(self) -> None:
        for e in self.envs:
            e.close()


def eval_world_names(items: list[Item], per_item: int) -> list[tuple[str, World]]:
    """The fixed evaluation worlds: fixed items as they are, ``per_item`` full-range worlds per drawn
    item (mixed: the families in turn), seeds from EVAL_SEED_MIN, independent of the training seed."""
    out = []
    for j, it in enumerate(items):
        if it.family is None:
            out.append((it.name, load_world(it.name)))
            continue
        for k in range(per_item):
            rng = np.random.default_rng([EVAL_WORLD_STREAM, j, k])
            fam = it.family if it.family != "mixed" else procgen.BASE_FAMILIES[k % len(procgen.BASE_FAMILIES)]
            out.append(generate_drawn(Item(it.name, fam, it.params), EVAL_SEED_MIN + j * EVAL_SEEDS_PER_ITEM + k,
                                      1.0, rng))
    return out


def _env(world: World, goals: str, goal_max: float, lidar: Any, reward: Any) -> Any:
    from services.sim.env import AgvNavEnv, GoalSamplerConfig

    sampler = GoalSamplerConfig(max_goal_distance=goal_max, line_of_sight_goals=goals == "line_of_sight")
    return AgvNavEnv(world=world, goal_sampler=sampler, lidar=lidar, reward=reward)


def make_train_env(cfg: Any, reward: Any) -> TrainWorlds:
    """The training env of a LocalTrainConfig whose --world draws generated worlds."""
    from services.sim.core import LidarConfig

    items = parse_items(cfg.world)
    sched = WorldSchedule(items, cfg.seed)
    sensors = (SensorRanges(tuple(cfg.lidar_noise_range), tuple(cfg.lidar_dropout_range),
                            tuple(cfg.lidar_bias_range), tuple(cfg.odom_noise))
               if cfg.sensors == "random" else None)
    steps = cfg.curriculum_steps if cfg.curriculum == "open-to-narrow" else 0
    first = sched.world(0, 0.0 if steps else 1.0)[1]  # block 0's world (the first reset sets it again: cached)
    env = _env(first, cfg.goals, cfg.goal_max_distance, LidarConfig(), reward)
    return TrainWorlds(env, sched, cfg.world_every, sensors, steps)


def make_eval_env(cfg: Any, reward: Any) -> EvalWorlds:
    from services.sim.core import LidarConfig

    lidar = LidarConfig(noise_std=EVAL_LIDAR_NOISE, dropout=EVAL_LIDAR_DROPOUT)
    worlds = eval_world_names(parse_items(cfg.world), cfg.eval_worlds)
    return EvalWorlds([_env(w, cfg.goals, cfg.goal_max_distance, lidar, reward) for _, w in worlds],
                      [n for n, _ in worlds])

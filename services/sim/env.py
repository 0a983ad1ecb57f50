"""``AgvNavEnv``: the paper's local-controller task as a gymnasium env over :class:`SimCore`.

Observation: the 124 values of :class:`common.observation.ObservationBuilder` (40 laser bins x 3
scans, v, w, target in the vehicle frame by eq. (1)-(2)). Action: Box (v, w) within the robot's
limits. Reward: eq. (3) with :class:`RewardConfig`. An episode is terminated on reaching the goal
or on a collision, truncated at ``max_steps``.

Targets are sampled only on reachable free cells: the static map is inflated by the robot radius
(plus a margin) and only the connected component of the start is kept; ``line_of_sight_goals``
further keeps targets with a clear straight line from the start (to judge a controller alone).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from common.geometry import to_vehicle_frame
from common.grid import CostMap, GridMap
from common.observation import ObservationConfig, bin_scan
from services.sim.core import LidarConfig, OdomNoiseConfig, RobotConfig, RobotState, SimCore
from services.sim.world import World


@dataclass(frozen=True)
class RewardConfig:
    """Eq. (3). The paper gives no values; these are ours.

    - r_goal = 100 when the distance to the target <= d_goal (0.3 m: 1.5 robot radii);
    - r_collision = -100 on contact, or when min(d_i) <= d_collision (0.3 m from the lidar at the
      robot centre, i.e. 0.1 m clearance) has happened ``collision_count`` (3) times in the episode:
      the count "gives the vehicle a chance to change direction" (PAPER.md);
    - otherwise k * (s_{t-1} - s_t), progress toward the target in metres (k = 10: at full speed
      0.05 m per step gives +0.5), minus an optional per-step ``time_penalty`` (0 in eq. (3));
    - minus an optional ``proximity_penalty`` (0 in eq. (3), a training-only shaping term): rising
      linearly from 0 at ``proximity_range`` to the full value at ``d_collision``. The count of
      close calls is not in the state, so without it the agent cannot tell its third close call
      from its first and learns to graze obstacles; the dense term makes clearance visible.
    """

    r_goal: float = 100.0
    r_collision: float = -100.0
    collision_count: int = 3
    k: float = 10.0
    d_goal: float = 0.3
    d_collision: float = 0.3
    time_penalty: float = 0.0
    proximity_penalty: float = 0.0
    proximity_range: float = 0.5


@dataclass(frozen=True)
class GoalSamplerConfig:
    min_goal_distance: float = 1.0
    max_goal_distance: float = math.inf
    line_of_sight_goals: bool = False
    margin: float = 0.1  # m added to the robot radius when inflating the map for targets
    random_start: bool = False  # sample the start too (reachable, random heading)


class AgvNavEnv(gym.Env):
    """One robot in a world, driven at the control period (0.1 s) per step.

    Attributes a teacher (PID) or an evaluator may read without pybullet: ``pose`` (x, y, theta),
    ``velocity`` (v, w), ``goal`` (x, y), ``start``, ``last_scan`` (ranges), ``min_range``,
    ``distance`` (to the goal), ``collision_count``, ``steps``, ``t`` (sim time), ``core``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, world: str | Path | World = "open8x8", max_steps: int = 500,
                 reward: RewardConfig = RewardConfig(), robot: RobotConfig = RobotConfig(),
                 lidar: LidarConfig | dict[str, Any] | str = LidarConfig(),
                 observation: ObservationConfig = ObservationConfig(),
                 start: Sequence[float] | None = None, goal: Sequence[float] | None = None,
                 goal_sampler: GoalSamplerConfig | dict[str, Any] = GoalSamplerConfig(),
                 min_goal_distance: float | None = None, line_of_sight_goals: bool | None = None,
                 render_mode: str | None = None,
                 odom_noise: OdomNoiseConfig | dict[str, Any] = OdomNoiseConfig()) -> None:
        super().__init__()
        if isinstance(lidar, str):  # the caster alone: "fast" or "pybullet"
            lidar = LidarConfig(caster=lidar)
        if isinstance(lidar, dict):
            lidar = LidarConfig(**lidar)
        if isinstance(goal_sampler, dict):
            goal_sampler = GoalSamplerConfig(**goal_sampler)
        if min_goal_distance is not None:
            goal_sampler = replace(goal_sampler, min_goal_distance=float(min_goal_distance))
        if line_of_sight_goals is not None:
            goal_sampler = replace(goal_sampler, line_of_sight_goals=bool(line_of_sight_goals))
        if lidar.n_beams != observation.n_beams:
            observation = replace(observation, n_beams=lidar.n_beams)
        if max_steps < 1:
            raise ValueError(f"max_steps must be >= 1, got {max_steps}")
        if isinstance(odom_noise, dict):
            odom_noise = OdomNoiseConfig(**odom_noise)
        self.core = SimCore(world, ("r0",), robot, lidar, odom_noise=odom_noise)
        self.world = self.core.world
        self.reward_cfg, self.robot_cfg, self.lidar_cfg = reward, robot, lidar
        self.sampler = goal_sampler
        self.max_steps = int(max_steps)
        self.render_mode = render_mode
        self._fixed_start = None if start is None else tuple(float(v) for v in start)
        self._fixed_goal = None if goal is None else (float(goal[0]), float(goal[1]))
        self.obs_cfg = observation
        # the stacked bins of the last n_stack scans, oldest first: ObservationBuilder's state,
        # kept here so a step bins its scan in fewer numpy calls (_bin; the same bits)
        self._bins: deque[np.ndarray] = deque(maxlen=observation.n_stack)
        self.action_space = gym.spaces.Box(np.array([robot.v_min, -robot.w_max], np.float32),
                                           np.array([robot.v_max, robot.w_max], np.float32), dtype=np.float32)
        self._world_derived()
        self.goal: tuple[float, float] = (0.0, 0.0)
        self.start: tuple[float, float, float] = self.world.start
        self.last_scan = np.full(lidar.n_beams, np.inf, np.float32)
        self.min_range = math.inf
        self.distance = math.inf
        self.collision_count = 0
        self.steps = 0
        self.episode_return = 0.0
        self.outcome: str | None = None

    def _world_derived(self) -> None:
        """What follows from the world: the observation bounds (the target's span) and the free space."""
        robot, observation = self.robot_cfg, self.obs_cfg
        span = float(math.hypot(self.world.bounds[2] - self.world.bounds[0],
                                self.world.bounds[3] - self.world.bounds[1])) / observation.target_scale
        nl = observation.n_bins * observation.n_stack
        low = np.concatenate([np.zeros(nl), [robot.v_min, -robot.w_max, -span, -span]]).astype(np.float32)
        high = np.concatenate([np.ones(nl), [robot.v_max, robot.w_max, span, span]]).astype(np.float32)
        self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
        self._obs_low, self._obs_high = self.observation_space.low, self.observation_space.high
        self._free = self._inflated_free()
        self._reach_cache: dict[tuple[int, int], np.ndarray] = {}
        # per start point and distance band: the candidate targets (a fixed start draws from the
        # same ones every episode; only the draws differ)
        self._cand_cache: dict[tuple[float, float, float, float], np.ndarray] = {}

    def set_world(self, world: str | Path | World) -> None:
        """Swap the world on the same pybullet client (SimCore.set_world); the next reset() uses it.

        The observation keeps its shape; only the target's clip bounds follow the world's size."""
        self.core.set_world(world)
        self.world = self.core.world
        self.start = self.world.start
        self.outcome = None
        self._world_derived()

    # ------------------------------------------------------------------ properties
    @property
    def pose(self) -> tuple[float, float, float]:
        return self.core.robots["r0"].pose

    @property
    def odom_pose(self) -> tuple[float, float, float]:
        """The pose the robot's odometry reports: ``pose`` itself unless odometry noise is on."""
        return self.core.odom_pose("r0")

    @property
    def velocity(self) -> tuple[float, float]:
        st = self.core.robots["r0"]
        return st.v, st.w

    @property
    def t(self) -> float:
        return self.core.t

    # ------------------------------------------------------------------ target sampling
    def _inflated_free(self) -> np.ndarray:
        """Free cells of the static map, inflated by robot radius + margin (True = robot fits)."""
        g = self.core.grid
        self._cost = CostMap(GridMap(g.data, g.resolution, (g.origin_x, g.origin_y)),
                             self.robot_cfg.radius, self.sampler.margin)
        return ~self._cost.blocked

    def reachable(self, start_xy: Sequence[float]) -> np.ndarray:
        """Mask of the inflated-free cells connected to the start's cell (cached per cell)."""
        g = self.core.grid
        cell = g.cell(float(start_xy[0]), float(start_xy[1]))
        hit = self._reach_cache.get(cell)
        if hit is None:
            labels, _ = self._cost.components()
            r, c = cell
            if not (0 <= r < g.height and 0 <= c < g.width) or labels[r, c] == 0:
                hit = self._nearest_component(labels, r, c)
            else:
                hit = labels == labels[r, c]
            self._reach_cache[cell] = hit
        return hit

    def _nearest_component(self, labels: np.ndarray, r: int, c: int) -> np.ndarray:
        """A start closer to a wall than the inflation: use the component of the nearest free cell."""
        rows, cols = np.nonzero(labels)
        if len(rows) == 0:
            return np.zeros_like(self._free)
        i = int(np.argmin((rows - r) ** 2 + (cols - c) ** 2))
        return labels == labels[rows[i], cols[i]]

    def _line_of_sight(self, p: tuple[float, float], q: np.ndarray) -> np.ndarray:
        """For targets q [n, 2]: True where the straight segment from p stays on inflated-free cells."""
        g = self.core.grid
        length = np.hypot(q[:, 0] - p[0], q[:, 1] - p[1])
        n = max(int(np.ceil(length.max() / (g.resolution / 2))) + 1, 2) if len(q) else 2
        s = np.linspace(0.0, 1.0, n)
        xs = p[0] + (q[:, 0:1] - p[0]) * s
        ys = p[1] + (q[:, 1:2] - p[1]) * s
        rows = np.clip(np.floor((ys - g.origin_y) / g.resolution).astype(int), 0, g.height - 1)
        cols = np.clip(np.floor((xs - g.origin_x) / g.resolution).astype(int), 0, g.width - 1)
        # the start's own cells may be inside the inflation: judge from 0.3 m out
        ok = self._free[rows, cols] | ((s * length[:, None]) < 0.3)
        return ok.all(axis=1)

    def _candidates(self, start_xy: Sequence[float]) -> np.ndarray:
        """[n, 2] cell centres a target may be drawn from: reachable, within the distance band."""
        cfg = self.sampler
        key = (float(start_xy[0]), float(start_xy[1]), float(cfg.min_goal_distance), float(cfg.max_goal_distance))
        cand = self._cand_cache.get(key)
        if cand is not None:
            return cand
        g = self.core.grid
        rows, cols = np.nonzero(self.reachable(start_xy))
        if len(rows) == 0:
            raise RuntimeError(f"{self.world.name}: no free cell reachable from {list(start_xy)}")
        x, y = g.center(rows, cols)
        d = np.hypot(x - start_xy[0], y - start_xy[1])
        keep = (d >= cfg.min_goal_distance) & (d <= cfg.max_goal_distance)
        if not keep.any():
            keep = d == d.max()  # a tiny component: the farthest cell it has
        cand = np.stack([x[keep], y[keep]], axis=1)
        if len(self._cand_cache) >= 64:  # random starts: each is new, keep the cache small
            self._cand_cache.clear()
        self._cand_cache[key] = cand
        return cand

    def sample_goal(self, start_xy: Sequence[float], rng: np.random.Generator) -> tuple[float, float]:
        g, cfg = self.core.grid, self.sampler
        cand = self._candidates(start_xy)
        if cfg.line_of_sight_goals:
            # test a random subset first: full line-of-sight over every cell is needless work
            idx = rng.permutation(len(cand))[:512]
            sub = cand[idx]
            ok = self._line_of_sight((float(start_xy[0]), float(start_xy[1])), sub)
            if ok.any():
                cand = sub[ok]
        q = cand[int(rng.integers(len(cand)))]
        # jitter inside the cell so targets are not on a lattice
        j = rng.uniform(-0.5, 0.5, 2) * g.resolution
        return float(q[0] + j[0]), float(q[1] + j[1])

    def sample_start(self, rng: np.random.Generator) -> tuple[float, float, float]:
        g = self.core.grid
        rows, cols = np.nonzero(self.reachable(self.world.start[:2]))
        i = int(rng.integers(len(rows)))
        x, y = g.center(rows[i], cols[i])
        return float(x), float(y), float(rng.uniform(-math.pi, math.pi))

    # ------------------------------------------------------------------ gym API
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = options or {}
        rng = self.np_random
        start = options.get("start", self._fixed_start)
        if start is None:
            start = self.sample_start(rng) if self.sampler.random_start else self.world.start
        start = tuple(float(v) for v in start)
        if len(start) == 2:
            start = (*start, 0.0)
        goal = options.get("goal", self._fixed_goal)
        if goal is None:
            goal = self.sample_goal(start[:2], rng)
        self.start, self.goal = start, (float(goal[0]), float(goal[1]))
        # "range_bias": this episode's lidar bias exactly (a training draw; SimCore.reset)
        self.core.reset(seed=int(rng.integers(2**31)), start=start, goal=self.goal,
                        range_bias=options.get("range_bias"))
        self.last_scan = self.core.scan()
        self.min_range = float(self.last_scan.min())
        b = self._bin(self.last_scan)  # the first scan fills the whole stack
        self._bins.clear()
        self._bins.extend([b] * self.obs_cfg.n_stack)
        self.distance = self.core.distance_to_goal()
        self.collision_count = 0
        self.steps = 0
        self.episode_return = 0.0
        self.outcome = None
        return self._obs(), self._info()

    def set_goal(self, goal: Sequence[float]) -> None:
        """Move the target mid-episode (a waypoint follower's next point); progress restarts from it."""
        self.goal = (float(goal[0]), float(goal[1]))
        self.core.set_goal(self.goal)
        self.distance = self.core.distance_to_goal()

    def step(self, action):
        return self._sense(self._act(action), self.core.scan())

    def _act(self, action) -> RobotState:
        """The first half of a step: the robot drives for one control period."""
        if self.outcome is not None:
            raise RuntimeError("step() after the episode ended: call reset()")
        if type(action) is np.ndarray and action.shape == (2,):
            return self.core.step(float(action[0]), float(action[1]))  # float() of a float32 is exact
        a = np.asarray(action, np.float64).reshape(-1)
        return self.core.step(float(a[0]), float(a[1]))

    def _sense(self, st: RobotState, scan: np.ndarray):
        """The second half: the scan taken after the drive, the reward, the observation."""
        self.last_scan = scan
        self.min_range = float(np.minimum.reduce(scan))  # scan.min() without its wrapper
        self._bins.append(self._bin(scan))
        prev, self.distance = self.distance, math.hypot(self.goal[0] - st.x, self.goal[1] - st.y)
        self.steps += 1
        reward, terminated, outcome = self._reward(prev, st.collided)
        truncated = not terminated and self.steps >= self.max_steps
        if truncated:
            outcome = "timeout"
        self.outcome = outcome
        self.episode_return += reward
        return self._obs(), reward, terminated, truncated, self._info()

    def _reward(self, prev: float, contact: bool) -> tuple[float, bool, str | None]:
        """Eq. (3)."""
        rc = self.reward_cfg
        if self.distance <= rc.d_goal:
            return rc.r_goal, True, "reached"
        if self.min_range <= rc.d_collision:
            self.collision_count += 1
        if contact or self.collision_count >= rc.collision_count:
            return rc.r_collision, True, "collision"
        return rc.k * (prev - self.distance) - rc.time_penalty - self._proximity(), False, None

    def _proximity(self) -> float:
        rc = self.reward_cfg
        if rc.proximity_penalty <= 0.0 or self.min_range >= rc.proximity_range:
            return 0.0
        depth = (rc.proximity_range - self.min_range) / max(rc.proximity_range - rc.d_collision, 1e-6)
        return rc.proximity_penalty * min(depth, 1.0)

    def _bin(self, scan: np.ndarray) -> np.ndarray:
        """common.observation.bin_scan's bits in fewer numpy calls, for a scan of the sensor model
        (float32; returns >= range_min or inf): fmin(r, d_max) is bin_scan's
        where(isfinite(r) & (r <= d_max), r, d_max) for every value but -inf, which lidar_noise
        never returns (NaN too becomes d_max); then the same float32 sum and divisions."""
        cfg = self.obs_cfg
        if scan.dtype != np.float32 or scan.shape != (cfg.n_bins * cfg.beams_per_bin,):
            return bin_scan(scan, cfg)
        # np.add.reduce is what ndarray.sum calls, without its Python-level wrapper
        b = np.add.reduce(np.fmin(scan, cfg.d_max).reshape(cfg.n_bins, cfg.beams_per_bin), axis=1)
        b /= cfg.beams_per_bin
        b /= cfg.d_max
        return b

    def _obs(self) -> np.ndarray:
        """ObservationBuilder.build on the stacked bins, then clipped to the observation space."""
        st = self.core.robots["r0"]
        # the policy sees what the odometry reports (the true state unless odometry noise is on),
        # as it does at run time from the odom topic
        if st.odom is not None:
            (x, y, th), (v, w) = st.odom, st.odom_vw
        else:
            x, y, th, v, w = st.x, st.y, st.theta, st.v, st.w
        xt, yt = to_vehicle_frame(x, y, th, self.goal[0], self.goal[1])
        s = self.obs_cfg.target_scale
        obs = np.concatenate([*self._bins, np.array([v, w, xt / s, yt / s], dtype=np.float32)])
        # np.clip's semantics (NaN stays NaN) in two ufunc calls, without its Python-level wrapper
        return np.minimum(np.maximum(obs, self._obs_low, out=obs), self._obs_high, out=obs)

    def _info(self) -> dict[str, Any]:
        st = self.core.robots["r0"]
        pose = st.x, st.y, st.theta
        info: dict[str, Any] = {
            "distance": self.distance, "collision_count": self.collision_count, "min_range": self.min_range,
            "contact": st.collided, "pose": pose, "velocity": (st.v, st.w), "goal": self.goal,
            "true_pose": pose, "odom_pose": st.odom if st.odom is not None else pose,
            "t": self.core.t, "steps": self.steps,
        }
        if self.outcome is not None:
            info["outcome"] = self.outcome
            info["is_success"] = self.outcome == "reached"
            info["episode_return"] = self.episode_return
            if st.collided:
                info["collided_with"] = st.collided_with
        return info

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        return render_rgb(self)

    def close(self) -> None:
        self.core.close()


def render_rgb(env: AgvNavEnv, scale: int = 2) -> np.ndarray:
    """A top view: map grey, movers blue, robot red, goal green, lidar returns orange."""
    g = env.core.grid
    img = np.where(g.data[::-1] == 100, 60, 235).astype(np.uint8)
    img = np.repeat(np.repeat(img, scale, 0), scale, 1)
    rgb = np.stack([img] * 3, axis=-1)

    def dot(x: float, y: float, r: float, color: tuple[int, int, int]) -> None:
        h = rgb.shape[0]
        cx, cy = (x - g.origin_x) / g.resolution * scale, h - (y - g.origin_y) / g.resolution * scale
        rr = max(r / g.resolution * scale, 1.0)
        y0, y1 = int(max(cy - rr, 0)), int(min(cy + rr + 1, h))
        x0, x1 = int(max(cx - rr, 0)), int(min(cx + rr + 1, rgb.shape[1]))
        if y0 >= y1 or x0 >= x1:
            return
        yy, xx = np.mgrid[y0:y1, x0:x1]
        m = (yy - cy) ** 2 + (xx - cx) ** 2 <= rr * rr
        rgb[y0:y1, x0:x1][m] = color

    x, y, th = env.pose
    lc = env.lidar_cfg
    ang = th + lc.angles()
    ok = np.isfinite(env.last_scan)
    for px, py in zip(x + env.last_scan[ok] * np.cos(ang[ok]), y + env.last_scan[ok] * np.sin(ang[ok])):
        dot(float(px), float(py), 0.02, (255, 140, 0))
    for mx, my in env.core.mover_xy:
        dot(mx, my, 0.2, (40, 90, 220))
    dot(env.goal[0], env.goal[1], 0.12, (30, 170, 60))
    dot(x, y, env.robot_cfg.radius, (220, 40, 40))
    dot(x + 0.15 * math.cos(th), y + 0.15 * math.sin(th), 0.05, (255, 255, 255))
    return rgb


def _register() -> None:
    """``gymnasium.make("AgvNav-v0", world=...)`` works once this module is imported."""
    if "AgvNav-v0" not in gym.registry:
        gym.register(id="AgvNav-v0", entry_point="services.sim.env:AgvNavEnv")


_register()

"""Planner variants by name (DESIGN.md section 7): the registry, descent, sac-policy, the stage
each plan reports, the sac-paper observation, and Path v1 / v2 on the wire."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest

from common import codec
from common.grid import CostMap, GridMap
from common.messages import Path
from services.global_planner.core import (
    PLANNERS,
    REGISTRY,
    STAGES,
    AStarPlanner,
    PlannerConfig,
    PlanningContext,
    PolicyPlanner,
    make_planner,
    policy_alone,
    segments_valid,
)
from services.global_planner.env import PlanEnvConfig, PlanningMap, VecPlanEnv
from services.global_planner.policies import DescentPolicy


def u_wall_room() -> GridMap:
    """8 x 6 m walled room (0.1 m cells) with a U-shaped wall whose open side faces the start.

    The start (1, 3) looks into the U; the goal (6.5, 3) is behind its closed back at x = 5. A
    planner that heads for the goal walks into the pocket; the way is around an arm."""
    d = np.zeros((60, 80), np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    d[14:46, 50:52] = 100   # the back of the U, x = 5.0 .. 5.2, y = 1.4 .. 4.6
    d[14:16, 30:52] = 100   # lower arm, y = 1.4 .. 1.6, x = 3.0 .. 5.2
    d[44:46, 30:52] = 100   # upper arm
    return GridMap(d, 0.1)


U_START, U_GOAL = (1.0, 3.0), (6.5, 3.0)


# --- the registry ------------------------------------------------------------------------------
def test_planners_is_the_registry_and_has_the_variants():
    assert PLANNERS == tuple(REGISTRY)
    assert {"sac", "sac-policy", "descent", "sac-paper", "astar", "ddpg", "dqn"} <= set(PLANNERS)
    with pytest.raises(ValueError, match="unknown planner 'ppo'.*sac-policy"):
        make_planner("ppo")
    with pytest.raises(ValueError, match="descent has no weights"):
        make_planner("descent", "x.safetensors")


def test_sac_policy_is_the_sac_weights_with_every_post_processing_step_off():
    sac, alone = make_planner("sac"), make_planner("sac-policy")
    assert alone.name == "sac-policy" and type(alone.policy) is type(sac.policy)
    assert np.array_equal(alone.policy._np[0][0][1][0], sac.policy._np[0][0][1][0])  # the same weights
    c = alone.cfg
    assert (c.skip, c.tries, c.shorten, c.shortcut, c.fallback, c.connect_visible, c.stall_steps) == \
        (False, 1, (), False, False, False, 0)
    assert sac.cfg == PlannerConfig()  # sac: today's planner


# --- descent -----------------------------------------------------------------------------------
def test_descent_reaches_the_goal_behind_a_u_wall_without_a_network_or_fallback():
    ctx = PlanningContext.from_grid(u_wall_room())
    ref = AStarPlanner().plan(ctx, U_START, U_GOAL)
    assert ref.status == "ok" and ref.length > 7.0  # the straight line (5.5 m) is blocked
    descent = make_planner("descent", cfg=PlannerConfig(fallback=False))
    assert isinstance(descent.policy, DescentPolicy)
    res = descent.plan(ctx, U_START, U_GOAL)
    assert res.status == "ok" and res.stage in ("policy", "retry"), res.detail
    assert segments_valid(ctx, res.points.astype(float))
    assert np.allclose(res.points[-1], U_GOAL) and res.length <= 1.15 * ref.length
    # its own greedy rollout, with no post-processing at all, gets there too
    alone = PolicyPlanner(DescentPolicy(), policy_alone(PlannerConfig()), "descent").plan(ctx, U_START, U_GOAL)
    assert alone.status == "ok" and alone.stage == "policy", alone.detail


def test_descent_steps_along_the_best_progress_feature():
    obs = np.zeros((3, PlanEnvConfig().obs_dim), np.float32)
    k = PlanEnvConfig().n_rays
    obs[:2, 0] = 1.0  # the target lies along +x ...
    obs[2, 1] = 1.0   # ... and for the third along +y
    obs[0, 4 + k + 4] = 0.9     # direction 4 (90 degrees) makes the most progress
    obs[1, 4 + k + 12] = 0.5    # direction 12 (270 degrees)
    obs[2, 4 + k:4 + 2 * k] = 1.0  # a tie everywhere (the features clip at 1): the target's direction
    a = DescentPolicy().act(obs)
    assert np.allclose(a, [[0.0, 1.0], [0.0, -1.0], [0.0, 1.0]], atol=1e-6)
    assert np.allclose(np.linalg.norm(a, axis=1), 1.0)  # full max_step steps


# --- sac-policy: no fallback, no retries --------------------------------------------------------
def box_world(h: int = 40, w: int = 60, res: float = 0.1) -> GridMap:
    d = np.zeros((h, w), np.int8)
    d[0, :] = d[-1, :] = d[:, 0] = d[:, -1] = 100
    d[: h - 10, 30:32] = 100
    return GridMap(d, res, (0.0, 0.0))


class StepPolicy:
    """Always the same normalised action (``direction``), deterministic or not."""

    algo = "test"
    env_cfg = PlanEnvConfig()

    def __init__(self, direction=(1.0, 0.0)) -> None:
        self.a = np.asarray(direction, np.float32)

    def act(self, obs, deterministic=True):
        return np.tile(self.a, (len(obs), 1))


def test_sac_policy_that_walks_into_a_wall_gives_no_path_with_the_stage_and_why():
    ctx = PlanningContext.from_grid(box_world())
    alone = PolicyPlanner(StepPolicy((1.0, 0.0)), policy_alone(PlannerConfig()), "sac-policy")
    res = alone.plan(ctx, (1.0, 1.0), (5.0, 1.0))
    assert res.status == "no_path" and len(res.points) == 0
    assert res.stage == "policy" and "1 rollout" in res.detail and "collision" in res.detail
    # the same policy in the sac planner is rescued by the fallback, and says so
    full = PolicyPlanner(StepPolicy((1.0, 0.0)), PlannerConfig(), "sac").plan(ctx, (1.0, 1.0), (5.0, 1.0))
    assert full.status == "fallback" and full.stage == "fallback"


def test_sac_policy_has_no_line_of_sight_skip():
    ctx = PlanningContext.from_grid(box_world())
    start, goal = (1.0, 1.0), (2.0, 2.0)  # in plain view
    assert PolicyPlanner(StepPolicy((0.0, -1.0)), PlannerConfig(), "sac").plan(ctx, start, goal).stage == "skip"
    res = PolicyPlanner(StepPolicy((0.0, -1.0)), policy_alone(PlannerConfig()), "sac-policy").plan(ctx, start, goal)
    assert res.status == "no_path" and res.stage == "policy"  # stepping away from it: the policy's failure


# --- stage labels ----------------------------------------------------------------------------------
def ledge_room() -> PlanningContext:
    """4 x 4 m, no inflation; a wall along y = 1.8 .. 1.9 above the start (1, 1.5)."""
    d = np.zeros((40, 40), np.int8)
    d[18, :] = 100
    return PlanningContext(CostMap(GridMap(d, 0.1), 0.0, 0.0))


class SampledOnly(StepPolicy):
    """Walks into the ledge (+y) when deterministic; sampled, it steps straight at the target."""

    def act(self, obs, deterministic=True):
        if deterministic:
            return super().act(obs)
        rel = np.asarray(obs, np.float64)[:, 0:2]
        return (rel / np.linalg.norm(rel, axis=1, keepdims=True)).astype(np.float32)


def test_each_stage_is_reported():
    ctx = ledge_room()
    no_skip = PlannerConfig(skip=False)
    s = (1.0, 1.5)
    # a full step that fits: the deterministic rollout itself
    assert PolicyPlanner(StepPolicy((1.0, 0.0)), no_skip).plan(ctx, s, (1.8, 1.5)).stage == "policy"
    # a full step up would cross the wall; half of it fits and reaches the goal: a shortened retry
    res = PolicyPlanner(StepPolicy((0.0, 1.0)), no_skip).plan(ctx, s, (1.3, 1.5))
    assert res.status == "ok" and res.stage == "retry"
    res = PolicyPlanner(StepPolicy((0.0, 1.0)), replace_cfg(no_skip, shorten=(), fallback=False, tries=1)).plan(
        ctx, s, (1.3, 1.5))
    assert res.status == "no_path" and res.stage == "policy"
    # the goal in line of sight: the straight segment
    assert PolicyPlanner(StepPolicy(), PlannerConfig()).plan(ctx, s, (3.0, 1.0)).stage == "skip"
    # the deterministic rollout fails, a sampled one reaches the goal at full steps: a retry too
    cfg = replace_cfg(no_skip, shorten=(), tries=3, fallback=False)
    res = PolicyPlanner(SampledOnly((0.0, 1.0)), cfg).plan(ctx, s, (2.8, 1.5))
    assert res.status == "ok" and res.stage == "retry"
    res = PolicyPlanner(SampledOnly((0.0, 1.0)), replace_cfg(cfg, tries=1)).plan(ctx, s, (2.8, 1.5))
    assert res.status == "no_path" and "collision" in res.detail  # without the sampled ones
    bctx = PlanningContext.from_grid(box_world())
    # A*: its own stage, and the fallback's
    assert AStarPlanner().plan(bctx, (1.0, 1.0), (5.0, 1.0)).stage == "astar"
    res = PolicyPlanner(StepPolicy((1.0, 0.0)), PlannerConfig(tries=2)).plan(bctx, (1.0, 1.0), (5.0, 1.0))
    assert res.status == "fallback" and res.stage == "fallback"
    assert set(STAGES) == {"policy", "skip", "retry", "fallback", "astar"}
    assert res.to_json()["stage"] == "fallback"


def replace_cfg(cfg: PlannerConfig, **kw) -> PlannerConfig:
    from dataclasses import replace

    return replace(cfg, **kw)


# --- sac-paper's observation ----------------------------------------------------------------------
def test_paper_state_has_its_shape_and_no_distance_field():
    cfg = PlanEnvConfig(state="paper")
    cm = CostMap(box_world(), 0.2, 0.05)
    pm = PlanningMap(cm, cfg)
    p = np.array([[1.5, 2.0], [2.5, 1.0], [0.5, 3.5]])  # open, 0.5 m from the inner wall, near a corner
    g = np.array([[5.0, 1.0], [1.0, 1.0], [2.0, 2.0]])
    fa = np.stack([cm.distance_field(goal_cell=cm.grid.world_to_cell(*x)) for x in g])
    fb = np.stack([cm.distance_field(goal_cell=cm.grid.world_to_cell(*x)) for x in g[::-1]])
    oa = pm.observe(p, g, fa)
    assert oa.shape == (3, cfg.obs_dim) == (3, 7 + 15 * 15) and np.isfinite(oa).all()
    # another goal's field, or garbage, in place of this goal's: the same observation
    assert np.array_equal(oa, pm.observe(p, g, fb))
    assert np.array_equal(oa, pm.observe(p, g, np.full_like(fa, np.nan)))
    # what it does see: the occupancy around the point (more blocked next to the inner wall) ...
    patch = oa[:, 7:].reshape(3, 15, 15)
    assert patch.min() >= 0.0 and patch.max() <= 1.0
    assert patch[1].mean() > patch[0].mean() and patch[1, 7, 7] == 0.0  # the point itself is free
    assert (patch[2, -1, :] == 1.0).all()  # 1.4 m above (0.5, 3.5) is outside the map: blocked
    # ... and an obstacle put next to the point changes it
    d = box_world().data.copy()
    d[18:22, 18:22] = 100  # 0.3 m to the right of (1.5, 2.0)
    pm2 = PlanningMap(CostMap(GridMap(d, 0.1), 0.2, 0.05), cfg)
    assert not np.array_equal(pm2.observe(p[:1], g[:1], fa[:1]), oa[:1])
    # the target part: relative and absolute, normalised
    assert np.allclose(oa[0, :2], [(5.0 - 1.5) / cfg.rel_scale, (1.0 - 2.0) / cfg.rel_scale])
    assert np.allclose(oa[0, 5:7], (g[0] - pm.centre) / pm.half)


def test_paper_state_env_still_rewards_along_the_field():
    pm = PlanningMap(CostMap(box_world(), 0.2, 0.05), PlanEnvConfig(state="paper"))
    env = VecPlanEnv(pm, 4, (1.0, 1.0), seed=0)
    obs = env.reset()
    assert obs.shape == (4, pm.cfg.obs_dim)
    reached = 0
    for _ in range(60):
        *_, info = env.step(env.guide())  # the A* guide of training uses the field
        reached += info["reached"].sum()
    assert reached > 5
    with pytest.raises(ValueError, match="state"):
        PlanEnvConfig(state="maps")


# --- Path on the wire -----------------------------------------------------------------------------
def test_path_v2_carries_the_stage_and_v1_still_decodes():
    msg = Path(1.0, "g1", "sac", "ok", np.zeros((2, 2), np.float32), stage="retry")
    raw = codec.to_map(msg)
    assert raw["_v"] == 2 and raw["stage"] == "retry"
    assert codec.decode(codec.encode(msg), Path).stage == "retry"
    v1 = {k: v for k, v in raw.items() if k != "stage"} | {"_v": 1}
    old = codec.decode(msgpack.packb(v1, use_bin_type=True), Path)
    assert old.stage == "" and old.status == "ok" and old.planner == "sac"
    with pytest.raises(codec.DecodeError, match="lacks field 'stage'"):  # v2 must carry it
        codec.decode(msgpack.packb({**v1, "_v": 2}, use_bin_type=True), Path)
    with pytest.raises(codec.DecodeError, match="one of"):
        codec.decode(msgpack.packb({**raw, "stage": "magic"}, use_bin_type=True), Path)
    with pytest.raises(codec.DecodeError, match="version"):
        codec.decode(msgpack.packb({**raw, "_v": 3}, use_bin_type=True), Path)


# --- stage shares in evaluation summaries -------------------------------------------------------
def test_eval_summaries_give_the_share_of_plans_per_stage():
    from services.stack.metrics import EpisodeResult, plan_stage, summarize

    assert plan_stage("no_path", "policy") == "no_path" and plan_stage("ok", "") == "none"
    assert plan_stage("fallback", "fallback") == "fallback"
    eps = [EpisodeResult("reached", 10.0, 3.0, 3.0, 1, 0.3, plan_stages=("policy", "fallback")),
           EpisodeResult("reached", 10.0, 3.0, 3.0, 0, 0.3, plan_stages=("skip",)),
           EpisodeResult("no_path", 0.0, 0.0, 3.0, 0, 0.3, plan_stages=("no_path",))]
    assert summarize(eps)["stage_shares"] == {"fallback": 0.25, "no_path": 0.25, "policy": 0.25, "skip": 0.25}
    assert summarize([EpisodeResult("reached", 1.0, 1.0, 1.0, 0, 0.3)])["stage_shares"] == {}


def test_shipped_sac_paper_weights_see_the_paper_state_only():
    from common.rl.io import read_metadata
    from services.global_planner.policies import default_weights

    meta = read_metadata(default_weights("sac-paper"))
    assert meta["algo"] == "sac" and meta["planner"] == "sac-paper" and meta["env"]["state"] == "paper"
    planner = make_planner("sac-paper")
    cfg = planner.policy.env_cfg
    assert planner.name == "sac-paper" and cfg.state == "paper" and meta["obs_dim"] == cfg.obs_dim == 7 + 15 * 15
    assert planner.cfg == PlannerConfig()  # the run-time post-processing of sac
    with pytest.raises(ValueError, match="sac-paper"):  # the field-state planners refuse them
        make_planner("sac", str(default_weights("sac-paper")))

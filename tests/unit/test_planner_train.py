"""A*-guided training of the global planner: a short run writes everything and its weights plan;
a short SAC run learns to plan by itself (the policy alone, no fallback) against a bar an untrained
policy misses; figures and the planner table from runs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.global_planner.core import (
    STAGES,
    PlannerConfig,
    PlanningContext,
    PolicyPlanner,
    make_planner,
    policy_alone,
)
from services.global_planner.env import PlanEnvConfig
from services.trainer.global_train import (
    GlobalTrainConfig,
    as_policy,
    evaluate,
    make_agent,
    train,
    world_grid,
)

# A short SAC run (3000 points; about half a minute of CPU) against the policy alone on map8x4: one
# deterministic rollout, no line-of-sight skip, no retries, no shortcut, no fallback, 60 targets
# from the start (28 of them in its line of sight). Measured for seeds 0 / 1 / 2: trained 3000
# points, 0.77 / 0.45 / 0.47 of all targets and 1.00 / 0.96 / 1.00 of the visible ones (4000 points:
# 0.43 / 0.42 / 0.53 and 0.93 / 0.89 / 1.00; 6000: 0.82 / 0.42 / 0.40 and 1.00 / 0.89 / 0.86: the
# checkpoint selection keeps the best of every 1000 points); untrained (random weights), 0.10 / 0.13 /
# 0.08 and 0.21 / 0.29 / 0.18 (targets within a step or two). The bars sit between, for every seed.
# The hidden targets are left out of the bar: a short run seldom reaches them, the 60 000-point runs
# of the model card do. The run's own final evaluation is not what is judged here: one target.
SHORT_STEPS = 3000
BAR_ALL, BAR_VISIBLE = 0.3, 0.7


@pytest.mark.parametrize("algo", ["sac-paper", "dqn"])
def test_short_training_run_writes_everything_and_its_weights_plan(tmp_path, algo):
    out = tmp_path / algo
    s = train(algo, steps=1200, seed=0, out=out, progress=False, eval_worlds=(), eval_targets=10, warmup=400,
              log_every=400, select_every=600, select_targets=10)
    recs = [json.loads(x) for x in (out / "log.jsonl").read_text().splitlines()]
    kinds = [r["type"] for r in recs]
    assert kinds[0] == "config" and kinds.count("progress") == 3 and "selected" in kinds and kinds[-1] == "eval"
    prog = [r for r in recs if r["type"] == "progress"]
    assert prog[-1]["step"] == 1200 and prog[0]["guide_prob"] > prog[-1]["guide_prob"]  # the A* share decays
    assert "loss" in prog[-1] and np.isfinite(prog[-1]["loss"])
    assert recs[0]["env"]["state"] == ("paper" if algo == "sac-paper" else "field")
    for key in ("map8x4", "map8x4:policy_alone"):
        ev = s[key]
        assert ev["targets"] == 10
        # the stages account for every target, and the planner's own path is the non-fallback part
        shares = ev["stage_shares"]
        assert set(shares) <= {*STAGES, "no_path"} and sum(shares.values()) == pytest.approx(1.0)
        own = sum(v for k, v in shares.items() if k in ("skip", "policy", "retry"))
        assert ev["success_rate"] == pytest.approx(own)
    assert set(s["map8x4:policy_alone"]["stage_shares"]) <= {"policy", "no_path"}  # alone: no other stage
    ev = json.loads((out / "eval.json").read_text())
    assert len(ev["evals"]["map8x4"]["results"]) == 10
    assert (out / "figure8_reward_loss.png").stat().st_size > 0 and (out / "figure7_targets.png").stat().st_size > 0
    weights = out / f"{algo}.safetensors"
    planner = make_planner(algo, str(weights))
    grid, start = world_grid("map8x4")
    res = planner.plan(PlanningContext.from_grid(grid), start, (0.5, 1.0))
    assert res.status in ("ok", "fallback") and np.allclose(res.points[-1], (0.5, 1.0), atol=1e-4)
    if algo == "sac-paper":  # its weights are not the field-state planner's
        with pytest.raises(ValueError, match="paper"):
            make_planner("sac", str(weights))


def _policy_alone_success(policy, n: int = 60) -> tuple[float, float]:
    """(share of all targets, share of the targets the start sees) the policy reaches by itself."""
    grid, start = world_grid("map8x4")
    ev = evaluate(PolicyPlanner(policy, policy_alone(PlannerConfig()), "sac-policy"), grid, start, n, seed=12345,
                  world="map8x4")
    assert set(ev["stage_shares"]) <= {"policy", "no_path"}  # nothing but the policy's own rollout
    visible = [r["status"] == "ok" for r in ev["results"] if r["line_of_sight"]]
    return ev["success_rate"], float(np.mean(visible))


def test_a_short_sac_run_learns_to_plan_by_itself(tmp_path):
    out = tmp_path / "sac"
    train("sac", steps=SHORT_STEPS, seed=0, out=out, progress=False, eval_worlds=(), eval_targets=1, warmup=400,
          log_every=1000, select_every=1000, select_targets=30)
    trained = _policy_alone_success(make_planner("sac-policy", str(out / "sac.safetensors")).policy)
    # the same measurement of an untrained policy (random weights) misses both bars
    untrained = _policy_alone_success(as_policy("sac", make_agent("sac", PlanEnvConfig().obs_dim, GlobalTrainConfig()),
                                                PlanEnvConfig()))
    assert untrained[0] < BAR_ALL and untrained[1] < BAR_VISIBLE, untrained
    assert trained[0] >= BAR_ALL and trained[1] >= BAR_VISIBLE, trained


def test_unknown_algorithm_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="unknown algorithm"):
        train("ppo", steps=10, out=tmp_path)


def _fake_run(algo: str, oks: list[bool], stages: list[str] | None = None) -> dict:
    stages = stages or ["policy" if ok else "no_path" for ok in oks]
    res = [{"status": "ok" if ok else "no_path", "stage": st, "goal": [0.0, 0.0]} for ok, st in zip(oks, stages, strict=True)]
    ev = {"results": res, "targets": len(res), "success_rate_non_line_of_sight": 0.0, "mean_length_ratio": 1.0,
          "valid_rate": 1.0, "median_plan_ms": 1.0}
    return {"algo": algo, "world": "map8x4", "progress": [], "eval": {"evals": {"map8x4:policy_alone": ev}}}


def test_seeds_of_one_algorithm_are_grouped_and_averaged_for_figure7():
    from services.trainer.global_train import figure7_summary, group_by_algo

    runs = [_fake_run("sac", [True] * 4), _fake_run("dqn", [True, False, False, False]),
            _fake_run("sac", [True, True, True, False])]
    groups = group_by_algo(runs)
    assert list(groups) == ["sac", "dqn"] and len(groups["sac"]) == 2
    s = figure7_summary(groups)
    assert s["sac"]["map8x4:policy_alone"] == {"per_seed": [1.0, 0.75], "targets": 8, "mean": 0.875, "min": 0.75,
                                               "max": 1.0}
    assert s["dqn"]["map8x4:policy_alone"]["mean"] == 0.25


def test_planner_table_gives_mean_range_and_stage_shares_over_seeds():
    from services.trainer.global_train import group_by_algo, planner_table, table_markdown

    runs = [_fake_run("sac", [True, True, True, False], ["policy", "policy", "policy", "no_path"]),
            _fake_run("sac", [True, True, False, False], ["policy", "policy", "no_path", "no_path"])]
    rows = planner_table(group_by_algo(runs), ("map8x4",))
    assert len(rows) == 1
    r = rows[0]
    assert r["planner"] == "sac-policy" and r["seeds"] == 2  # sac alone is the registry's sac-policy
    assert (r["success_mean"], r["success_min"], r["success_max"]) == (0.625, 0.5, 0.75)
    assert r["stage_shares_mean"] == {"policy": 0.625, "no_path": 0.375}
    md = table_markdown(rows)
    assert "| sac-policy | 2 | 0.625 [0.500-0.750] |" in md

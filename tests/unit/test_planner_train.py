"""A short A*-guided training run end to end: log, weights, eval, figures; the weights plan."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.global_planner.core import PlanningContext, make_planner
from services.trainer.global_train import train, world_grid


@pytest.mark.parametrize("algo", ["sac", "dqn"])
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
    assert s["map8x4"]["targets"] == 10 and 0.0 <= s["map8x4"]["success_rate"] <= 1.0
    ev = json.loads((out / "eval.json").read_text())
    assert len(ev["evals"]["map8x4"]["results"]) == 10
    assert (out / "figure8_reward_loss.png").stat().st_size > 0 and (out / "figure7_targets.png").stat().st_size > 0
    planner = make_planner(algo, str(out / f"{algo}.safetensors"))
    grid, start = world_grid("map8x4")
    res = planner.plan(PlanningContext.from_grid(grid), start, (0.5, 1.0))
    assert res.status in ("ok", "fallback") and np.allclose(res.points[-1], (0.5, 1.0), atol=1e-4)


def test_unknown_algorithm_is_a_value_error(tmp_path):
    with pytest.raises(ValueError, match="unknown algorithm"):
        train("ppo", steps=10, out=tmp_path)


def _fake_run(algo: str, oks: list[bool]) -> dict:
    res = [{"status": "ok" if ok else "collision", "goal": [0.0, 0.0]} for ok in oks]
    return {"algo": algo, "world": "map8x4", "progress": [], "eval": {"evals": {"map8x4:policy_alone": {"results": res}}}}


def test_seeds_of_one_algorithm_are_grouped_and_averaged_for_figure7():
    from services.trainer.global_train import figure7_summary, group_by_algo

    runs = [_fake_run("sac", [True] * 4), _fake_run("dqn", [True, False, False, False]),
            _fake_run("sac", [True, True, True, False])]
    groups = group_by_algo(runs)
    assert list(groups) == ["sac", "dqn"] and len(groups["sac"]) == 2
    s = figure7_summary(groups)
    assert s["sac"]["map8x4:policy_alone"] == {"per_seed": [1.0, 0.75], "targets": 8, "mean": 0.875}
    assert s["dqn"]["map8x4:policy_alone"]["mean"] == 0.25

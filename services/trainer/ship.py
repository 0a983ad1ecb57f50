"""Ship a run's best weights into the controller package, with a model card built from the run's files."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

from services.local_controller.core import WEIGHTS_DIR
from services.trainer.plot import read_log


def _config(run: Path) -> dict[str, Any]:
    for line in (run / "log.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if rec["type"] == "config":
            return rec
    raise ValueError(f"{run}/log.jsonl: no config line")


def _row(r: dict[str, Any]) -> str:
    return (f"| {r.get('world', '')} | {r.get('goals', '')} | {r['controller']} | {r['episodes']} | "
            f"{r['success_rate']:.1%} | {r['collision_rate']:.1%} | {r['timeout_rate']:.1%} |")


def _episodes(train: dict[str, Any]) -> str:
    start = "start (0, 0, 0)" if train.get("starts", "origin") == "origin" else "a random reachable start"
    goal = ("a target with a clear straight line" if train.get("goals") == "line_of_sight"
            else "a random reachable target")
    return f"{start}, {goal} per episode"


def _init(train: dict[str, Any]) -> str:
    if not train.get("init"):
        return ""
    return f"- fine-tuned: the networks start from `{Path(train['init']).name}` (`--init`)\n"


def _use(name: str, algo: str, target: Path) -> str:
    if name == algo:  # the registry's default file
        return f'`make_controller("{name}")` / `agv controller --algo {name}`'
    rel = f"services/local_controller/weights/{target.name}"
    return f'`make_controller("{algo}", "{rel}")` / `agv controller --algo {algo} --weights {rel}`'


def ship(run: Path, name: str, command: str, evals: list[dict[str, Any]], dest: Path = WEIGHTS_DIR) -> Path:
    cfg = _config(run)
    final = json.loads((run / "eval.json").read_text())
    dest.mkdir(parents=True, exist_ok=True)
    target = dest / f"{name}.safetensors"
    shutil.copyfile(run / "weights.safetensors", target)
    log = read_log(run)
    evals_hist = "\n".join(f"| {e['step']} | {e['wall'] / 60:.1f} | {e['success_rate']:.0%} | "
                           f"{e['collision_rate']:.0%} | {e['timeout_rate']:.0%} |" for e in log["evals"])
    rows = "\n".join(_row(r) for r in [{**final, "world": final["world"], "goals": final["goals"]}, *evals])
    card = f"""# {name}: trained local-controller weights

- file: `{target.name}` ({target.stat().st_size // 1024} KiB, safetensors; actor + critic, config in the metadata)
- algorithm: {cfg['algo']} (see `services/local_controller/oddpg.py` for exactly what is done)
- command: `{command}`
- seed: {final['seed']}, world: {final['world']}, {_episodes(cfg['train'])}
{_init(cfg['train'])}- training: {final['train_steps']} environment steps in {final['train_wall_s'] / 60:.1f} min wall time
  (one torch thread, on a 2-core machine shared with other jobs); best periodic evaluation at step {final['best_step']}
- run-time use: {_use(name, cfg['algo'], target)}; the PID and the Q-filter
  are part of the controller (the actor acts only where the critic rates it above the PID by the margin)

## Evaluation (no exploration, fixed targets: episode i uses env seed base + i)

| world | targets | controller | episodes | success | collision | timeout |
|---|---|---|---|---|---|---|
{rows}

## Periodic evaluations during training ({cfg['train'].get('eval_episodes', 50)} targets each)

| step | minutes | success | collision | timeout |
|---|---|---|---|---|
{evals_hist}

## Configuration

```json
{json.dumps({"train": cfg['train'], "algo": cfg['algo_config']}, indent=2)}
```
"""
    (dest / f"MODEL_CARD_{name}.md").write_text(card)
    return target

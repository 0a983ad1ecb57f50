"""Ship a run's best weights into the controller package, with a model card built from the run's files.

The card says exactly what runs at run time for the file's algorithm (:func:`what_runs`: for oddpg the
Q-filter's margin is read from the shipped file's metadata) and gives the training command; with no
command given it is written from the run's config (:func:`train_command`), every flag that differs from
`agv train local`'s defaults spelled out, so rerunning it trains the same configuration.
"""

from __future__ import annotations

import json
import shlex
import shutil
from pathlib import Path
from typing import Any

from services.local_controller.core import WEIGHTS_DIR
from services.trainer.plot import read_log
from services.trainer.recipe import RECIPE, LocalTrainConfig

# what each registry controller that runs trained weights executes, in one line (tables' legends)
RUNS_SHORT = {
    "oddpg": "actor + critic Q-filter + PID (pid_share: the commands the PID chose)",
    "oddpg-actor": "the oddpg weights' actor alone (no Q-filter, no PID)",
    "ddpg": "the actor alone (no PID, no Q-filter)",
    "dqn": "argmax of the Q-network over a (v, w) grid (no PID, no Q-filter)",
}

SOURCES = {  # where each algorithm is implemented
    "oddpg": "`services/local_controller/oddpg.py` (training and run time), `common/rl/ddpg.py` (the update)",
    "ddpg": "`common/rl/ddpg.py` (the update), `services/local_controller/learned.py` (run time)",
    "dqn": "`common/rl/dqn.py` (the update), `services/local_controller/learned.py` (run time)",
}

# `agv train local` options that are LocalTrainConfig fields (the rest of its fields have no flag)
_LOOP_FLAGS = ("steps", "world", "max_minutes", "utd", "batch_size", "eval_every", "eval_episodes", "final_eval",
               "goals", "starts", "time_penalty", "proximity_penalty", "init", "world_every", "sensors",
               "lidar_noise_range", "lidar_dropout_range", "lidar_bias_range", "odom_noise", "curriculum",
               "curriculum_steps", "eval_worlds", "goal_max_distance", "envs", "updates_per_step")


def what_runs(algo: str, meta: dict[str, Any]) -> str:
    """What the controller of a weights file executes at run time, exactly (``meta``: the file's metadata)."""
    if algo == "oddpg":
        margin = (meta.get("oddpg") or {}).get("q_margin")
        m = "+ q_margin" if margin is None else f"{'+' if margin >= 0 else '-'} {abs(margin):g}"
        return (f"`oddpg` = the actor + the critic's Q-filter + the PID: at each step the actor proposes a = mu(s) "
                f"and the PID tracker p; the critic runs the actor's a only where Q(s, a) > Q(s, p) {m} "
                f"(q_margin, from the file's metadata), else the PID's p. `oddpg-actor` runs the same file's actor "
                f"alone (no Q-filter, no PID). No exploration noise and no PID floor at run time (training only)")
    if algo == "ddpg":
        return "`ddpg` = the actor alone, a = mu(s); the critic is used only in training; no PID, no Q-filter"
    if algo == "dqn":
        grid = meta.get("grid")
        size = f"the {len(grid)} (v, w) commands in the file's metadata" if grid else "a (v, w) grid"
        return f"`dqn` = argmax of the Q-network over {size}; no PID, no Q-filter"
    raise ValueError(f"no run-time description for algorithm {algo!r}")


def train_command(train: dict[str, Any], options: dict[str, Any], out: str) -> str:
    """`agv train local ...` that trains this config: ``train`` (LocalTrainConfig fields) and ``options``
    (LOCAL_ALGOS keywords as the run got them) against today's defaults (services/trainer/recipe.py), every
    flag that differs spelled out. ValueError when a field differs that no flag sets."""
    algo = train["algo"]
    loop = LocalTrainConfig.for_algo(algo)
    args = ["agv", "train", "local", "--algo", algo, "--seed", str(train.get("seed", 0))]
    fixed = [k for k in ("chunk", "sync_every", "warmup", "log_every", "eval_seed")
             if k in train and train[k] != getattr(loop, k)]
    if fixed:
        raise ValueError(f"{', '.join(fixed)} differ from the defaults and have no `agv train local` flag")
    for k in _LOOP_FLAGS:
        # a range comes back from the JSON log as a list; the default is a tuple
        if k in train and _plain(train[k]) != _plain(getattr(loop, k)):
            args += [f"--{k.replace('_', '-')}", _flag_value(train[k])]
    recipe = RECIPE.kwargs(algo)
    for k, v in options.items():
        if k == "twin_critic":
            if v:
                args.append("--twin-critic")
            continue
        if k == "batch_size" or recipe.get(k) == (tuple(v) if isinstance(v, list) else v):
            continue
        args += [f"--{k.replace('_', '-')}", _flag_value(v)]
    return shlex.join([*args, "--out", out])


def _plain(v: Any) -> Any:
    return tuple(v) if isinstance(v, list) else v


def _flag_value(v: Any) -> str:
    return ",".join(str(x) for x in v) if isinstance(v, (list, tuple)) else str(v)


def _config(run: Path) -> dict[str, Any]:
    for line in (run / "log.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if rec["type"] == "config":
            return rec
    raise ValueError(f"{run}/log.jsonl: no config line")


def _row(r: dict[str, Any]) -> str:
    share = r.get("pid_share")
    return (f"| {r.get('world', '')} | {r.get('goals', '')} | {r['controller']} | {r['episodes']} | "
            f"{r['success_rate']:.1%} | {r['collision_rate']:.1%} | {r['timeout_rate']:.1%} | "
            f"{'-' if share is None else f'{share:.1%}'} |")


def _episodes(train: dict[str, Any]) -> str:
    from services.trainer.worlds import uses_schedule

    if uses_schedule(str(train.get("world", ""))):
        return (f"a new generated world every {train.get('world_every')} episodes (services/trainer/worlds.py), a random "
                f"valid start and a reachable target at most {train.get('goal_max_distance')} m away per episode; "
                f"sensors {train.get('sensors')}: lidar noise {train.get('lidar_noise_range')} m, dropouts "
                f"{train.get('lidar_dropout_range')}, bias {train.get('lidar_bias_range')} m, odometry noise maxima "
                f"{train.get('odom_noise')}; curriculum {train.get('curriculum')}")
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


def _files(algo: str) -> str:
    return "Q-network" if algo == "dqn" else "actor + critic"


def ship(run: Path, name: str, command: str, evals: list[dict[str, Any]], dest: Path = WEIGHTS_DIR) -> Path:
    from common.rl.io import read_metadata

    cfg = _config(run)
    final = json.loads((run / "eval.json").read_text())
    dest.mkdir(parents=True, exist_ok=True)
    target = dest / f"{name}.safetensors"
    shutil.copyfile(run / "weights.safetensors", target)
    try:
        meta = read_metadata(target)
    except Exception:  # noqa: BLE001 - a card can still be written from the log; the run-time line says less
        meta = {}
    algo = cfg["algo"]
    command = command or train_command(cfg["train"], cfg.get("extra") or {}, f"runs/{name}")
    log = read_log(run)
    evals_hist = "\n".join(f"| {e['step']} | {e['wall'] / 60:.1f} | {e['success_rate']:.0%} | "
                           f"{e['collision_rate']:.0%} | {e['timeout_rate']:.0%} |" for e in log["evals"])
    place = {"world": final["world"], "goals": final["goals"]}
    alone = [{**final["actor_alone"], **place}] if final.get("actor_alone") else []
    rows = "\n".join(_row(r) for r in [{**final, **place}, *alone, *evals])
    card = f"""# {name}: trained local-controller weights

- file: `{target.name}` ({target.stat().st_size // 1024} KiB, safetensors; {_files(algo)}, config in the metadata)
- algorithm: {algo} (what is done: {SOURCES.get(algo, '')})
- command: `{command}`
- seed: {final['seed']}, world: {final['world']}, {_episodes(cfg['train'])}
{_init(cfg['train'])}- training: {final['train_steps']} environment steps in {final['train_wall_s'] / 60:.1f} min wall time
  (one torch thread, on a 2-core machine shared with other jobs); best periodic evaluation at step {final['best_step']}
- run-time use: {_use(name, algo, target)}
- what runs: {what_runs(algo, meta)}

## Evaluation (no exploration, fixed targets: episode i uses env seed base + i)

pid_share: the fraction of executed commands the PID chose ("-": not recorded).

| world | targets | controller | episodes | success | collision | timeout | pid_share |
|---|---|---|---|---|---|---|---|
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

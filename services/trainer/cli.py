"""`agv train local|global|eval|plot`: training commands (heavy imports inside the commands)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from services.cliutil import fail, odom_noise_option
from services.local_controller.core import CONTROLLERS
from services.trainer.recipe import (
    CURRICULA,
    LOCAL_ALGOS,
    RECIPE,
    SENSOR_MODES,
    UTD_BY_ALGO,
    LocalTrainConfig,
)

# `agv train local`'s defaults come from services/trainer/recipe.py (the ablation's recipe: README,
# MODEL_CARD_oddpg_nobc.md), so `agv train local --algo oddpg|ddpg --seed S` is that run; an option
# without a default here (None) is left to the algorithm's config (Table 1's values stay there)
_LOOP = LocalTrainConfig()


def register(app: typer.Typer) -> None:
    train = typer.Typer(no_args_is_help=True, add_completion=False, help="Train the controller or the planner.")

    @train.command("local")
    def local(
        algo: Annotated[str, typer.Option(help=", ".join(LOCAL_ALGOS))] = _LOOP.algo,
        steps: Annotated[int, typer.Option(help="environment steps")] = _LOOP.steps,
        seed: Annotated[int, typer.Option()] = _LOOP.seed,
        out: Annotated[Path, typer.Option(help="run folder (log.jsonl, weights, eval.json)")] = Path("runs/local"),
        world: Annotated[str, typer.Option(help="world, or several separated by commas (one per episode)")] = _LOOP.world,
        max_minutes: Annotated[float, typer.Option(help="wall-time budget")] = _LOOP.max_minutes,
        utd: Annotated[float | None, typer.Option(
            help=f"updates per env step (default {_LOOP.utd}; "
                 + ", ".join(f"{a} {u}" for a, u in UTD_BY_ALGO.items()) + ")", show_default=False)] = None,
        batch_size: Annotated[int, typer.Option()] = _LOOP.batch_size,
        hidden: Annotated[str, typer.Option(help="hidden layer sizes, comma separated")] = ",".join(map(str, RECIPE.hidden)),
        eval_every: Annotated[int, typer.Option()] = _LOOP.eval_every,
        eval_episodes: Annotated[int, typer.Option()] = _LOOP.eval_episodes,
        final_eval: Annotated[int, typer.Option(help="targets in the final evaluation")] = _LOOP.final_eval,
        goals: Annotated[str, typer.Option(help="random or line_of_sight")] = _LOOP.goals,
        starts: Annotated[str, typer.Option(
            help="training episodes start at the origin (the paper) or at a random reachable cell; "
                 "evaluations always start at the origin")] = _LOOP.starts,
        floor_decay_steps: Annotated[int, typer.Option(help="oddpg: steps over which the PID floor decays")] = RECIPE.floor_decay_steps,
        floor_start: Annotated[float | None, typer.Option(
            help="oddpg: PID floor at the first step (default: ODDPGConfig.floor_start)", show_default=False)] = None,
        floor_end: Annotated[float | None, typer.Option(
            help="oddpg: PID floor after the decay (default: ODDPGConfig.floor_end)", show_default=False)] = None,
        bc_weight: Annotated[float | None, typer.Option(
            help="oddpg: weight of the Q-filtered BC term toward the PID, 0 = none (default: DDPGConfig.bc_weight)",
            show_default=False)] = None,
        q_margin: Annotated[float, typer.Option(help="oddpg: Q advantage the actor needs over the PID to act")] = RECIPE.q_margin,
        twin_critic: Annotated[bool, typer.Option("--twin-critic", help="oddpg/ddpg: clipped double Q (TD3)")] = False,
        time_penalty: Annotated[float, typer.Option(help="per-step penalty added to eq. (3)")] = _LOOP.time_penalty,
        proximity_penalty: Annotated[float, typer.Option(
            help="training shaping: up to this much per step within 0.5 m of an obstacle (0 = eq. (3))")] = _LOOP.proximity_penalty,
        n_step: Annotated[int, typer.Option(help="oddpg/ddpg: n-step returns (1 = plain TD)")] = RECIPE.n_step,
        noise: Annotated[str, typer.Option(help="oddpg/ddpg exploration noise: gaussian or ou")] = RECIPE.noise,
        noise_std: Annotated[float, typer.Option(help="oddpg/ddpg noise scale (normalised action units)")] = RECIPE.noise_std,
        init: Annotated[Path | None, typer.Option(help="start from these weights (fine-tuning; --hidden must match)")] = None,
        world_every: Annotated[int, typer.Option(
            help="generated worlds (gen:FAMILY without a seed in --world): episodes per drawn world")] = _LOOP.world_every,
        sensors: Annotated[str, typer.Option(
            help="generated worlds: random (per-episode lidar / odometry draws from the ranges) or fixed")] = _LOOP.sensors,
        lidar_noise_range: Annotated[str, typer.Option(help="generated worlds: LO,HI lidar noise sigma (m)")]
            = _pair(_LOOP.lidar_noise_range),
        lidar_dropout_range: Annotated[str, typer.Option(help="generated worlds: LO,HI beam dropout probability")]
            = _pair(_LOOP.lidar_dropout_range),
        lidar_bias_range: Annotated[str, typer.Option(help="generated worlds: LO,HI lidar range bias (m)")]
            = _pair(_LOOP.lidar_bias_range),
        odom_noise: Annotated[str, typer.Option(
            help="generated worlds: VELOCITY_ERROR,DRIFT_DEG_S maxima, each drawn in [0, max] per episode "
                 "(0,0 = off)")] = _pair(_LOOP.odom_noise),
        curriculum: Annotated[str, typer.Option(help="generated worlds: " + " or ".join(CURRICULA))] = _LOOP.curriculum,
        curriculum_steps: Annotated[int, typer.Option(
            help="open-to-narrow: env steps until the full ranges")] = _LOOP.curriculum_steps,
        eval_worlds: Annotated[int, typer.Option(
            help="generated worlds: fixed evaluation worlds per generated family")] = _LOOP.eval_worlds,
        goal_max_distance: Annotated[float, typer.Option(
            help="generated worlds: farthest target (m, straight line)")] = _LOOP.goal_max_distance,
        envs: Annotated[int, typer.Option(
            help="robots stepped together in one vector env (one batched cast, one policy forward per step)")]
            = _LOOP.envs,
        updates_per_step: Annotated[float | None, typer.Option(
            help="gradient updates per vector step (all --envs robots); default --utd, so the update-to-data "
                 "ratio is --utd / --envs; giving --utd alone keeps that ratio", show_default=False)] = None,
        quiet: Annotated[bool, typer.Option(help="no progress bar")] = False,
    ) -> None:
        """Train a local controller in-process (actor + learner) on AgvNavEnv; prints the final evaluation JSON.

        The defaults are the recipe of the paper's ablation (README): `--algo oddpg` and `--algo ddpg` with the same `--seed` are its two runs.
        """
        if algo not in LOCAL_ALGOS:
            fail(f"--algo must be one of {', '.join(LOCAL_ALGOS)}, got {algo!r}")
        loop = {"utd": utd} if utd is not None else {}
        loop.update(_vector_options(envs, utd, updates_per_step))
        if steps <= 0 or max_minutes <= 0 or (utd is not None and utd <= 0) or batch_size <= 0:
            fail("--steps, --max-minutes, --utd and --batch-size must be positive")
        if time_penalty < 0 or proximity_penalty < 0:
            fail("--time-penalty and --proximity-penalty must be >= 0")
        if any(f is not None and not 0.0 <= f <= 1.0 for f in (floor_start, floor_end)):
            fail("--floor-start and --floor-end must be within [0, 1]")
        if starts not in ("origin", "random"):
            fail(f"--starts must be origin or random, got {starts!r}")
        _check_world(world)
        _check_envs_worlds(envs, world)
        gen = _gen_options(world, seed, world_every, sensors, lidar_noise_range, lidar_dropout_range,
                           lidar_bias_range, odom_noise, curriculum, curriculum_steps, eval_worlds, goal_max_distance)
        try:
            layers = tuple(int(h) for h in hidden.split(","))
            assert layers and min(layers) > 0
        except (ValueError, AssertionError):
            fail(f"--hidden must be positive integers separated by commas, got {hidden!r}")
        from services.trainer.local_train import train as run

        cfg = LocalTrainConfig.for_algo(algo, steps=steps, seed=seed, world=world, max_minutes=max_minutes,
                                        batch_size=batch_size, eval_every=eval_every, eval_episodes=eval_episodes,
                                        final_eval=final_eval, goals=goals, time_penalty=time_penalty,
                                        proximity_penalty=proximity_penalty, init=str(init or ""), starts=starts,
                                        **loop, **gen)
        # the algorithm options: what was set, or the recipe's; None = the algorithm config's own default
        kw: dict[str, Any] = {"hidden": layers}
        if algo == "oddpg":
            given = {"floor_decay_steps": floor_decay_steps, "q_margin": q_margin, "bc_weight": bc_weight,
                     "floor_start": floor_start, "floor_end": floor_end}
            kw.update({k: v for k, v in given.items() if v is not None})
        if algo != "dqn":
            if twin_critic:
                kw["twin_critic"] = True
            if n_step < 1:
                fail(f"--n-step must be >= 1, got {n_step}")
            kw["n_step"] = n_step
            if noise not in ("gaussian", "ou") or noise_std < 0:
                fail("--noise must be gaussian or ou and --noise-std >= 0")
            kw.update(noise=noise, noise_std=noise_std)
        try:
            final = run(cfg, out, progress=not quiet, **kw)
        except ValueError as e:  # --init: a missing file, another algorithm's, or networks unlike --hidden
            fail(str(e))
        from services.trainer.local_train import final_rows

        rows, legend = final_rows(final)
        _table(rows, title=f"{algo}: final evaluation of the best weights (step {final['best_step']}), "
                           f"{final['episodes']} targets, no exploration ({world})")
        print(legend, file=sys.stderr)
        print(json.dumps(final))

    @train.command("global")
    def global_(
        algo: Annotated[str, typer.Option(help="sac, sac-paper (the paper's state, no distance field), ddpg or dqn")] = "sac",
        steps: Annotated[int, typer.Option()] = 100_000,
        seed: Annotated[int, typer.Option()] = 0,
        out: Annotated[Path, typer.Option()] = Path("runs/global"),
        world: Annotated[str, typer.Option(help="the training map: a world name, TOML path or gen: name")] = "map8x4",
    ) -> None:
        """Train the global planner (services.trainer.global_train)."""
        _check_world(world)
        try:
            from services.trainer import global_train
        except ModuleNotFoundError as e:
            if e.name and e.name.startswith("services.trainer.global_train"):
                fail("global training is not available in this build (services/trainer/global_train.py)")
            raise
        if algo not in global_train.ALGOS:
            fail(f"--algo must be one of {', '.join(global_train.ALGOS)}, got {algo!r}")
        if steps <= 0:
            fail("--steps must be positive")
        global_train.train(algo=algo, steps=steps, seed=seed, out=out, world=world)

    @train.command("eval")
    def eval_(
        algo: Annotated[list[str], typer.Option("--algo", help="controllers to evaluate (repeatable): "
                                                 + ", ".join(CONTROLLERS))],
        weights: Annotated[list[str] | None, typer.Option("--weights", help="weights per --algo, in order ('-' = shipped)")] = None,
        world: Annotated[str, typer.Option(
            help="world(s); a generated family without a seed (gen:mixed) evaluates on the fixed set "
                 "agv train local evaluates on (default --eval-worlds, the benchmark's sensing)")] = "open8x8",
        episodes: Annotated[int, typer.Option()] = 200,
        seed: Annotated[int, typer.Option(help="first episode seed (targets)")] = 10_000,
        goals: Annotated[str, typer.Option(help="random or line_of_sight")] = "random",
        out: Annotated[Path | None, typer.Option(help="write the JSON here too")] = None,
    ) -> None:
        """Evaluate controllers over the same targets: success / collision / timeout (JSON on stdout)."""
        for a in algo:
            if a not in CONTROLLERS:
                fail(f"--algo must be one of {', '.join(CONTROLLERS)}, got {a!r}")
        ws = list(weights or [])
        if len(ws) > len(algo):
            fail("more --weights than --algo")
        ws += ["-"] * (len(algo) - len(ws))
        _check_world(world, training=False)  # evaluating on a benchmark world is what it is for
        import torch

        torch.set_num_threads(1)
        from services.sim.env import RewardConfig
        from services.trainer.envs import make_env
        from services.trainer.evaluate import evaluate_named
        from services.trainer.worlds import make_eval_env, uses_schedule

        # a generated family without a seed: the fixed evaluation set `agv train local` evaluates on
        env = (make_eval_env(LocalTrainConfig(world=world, goals=goals), RewardConfig()) if uses_schedule(world)
               else make_env(world, goals))
        rows = []
        try:
            for a, w in zip(algo, ws, strict=True):
                try:
                    res = _with_bar(lambda cb, a=a, w=w: evaluate_named(env, a, None if w == "-" else w, episodes,
                                                                        seed, on_episode=cb), a, episodes)
                except ValueError as e:
                    fail(str(e))
                rows.append({**res.summary(), "world": world, "goals": goals})
        finally:
            env.close()
        _table(rows, title=f"evaluation: {world}, {episodes} targets ({goals})")
        text = json.dumps({"results": rows})
        if out:
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(text + "\n")
        print(text)

    @train.command("plot")
    def plot(
        runs: Annotated[list[Path], typer.Argument(help="run folders (or log.jsonl files)")],
        out: Annotated[Path, typer.Option()] = Path("runs/figure6.png"),
        window: Annotated[int, typer.Option()] = 50,
    ) -> None:
        """The paper's Figure 6 from training logs: reward, steps and evaluation success per algorithm.

        Several runs of one algorithm are pooled as seeds (mean and min-max band); each finished seed's final evaluation is tabled, and written to OUT with a .json suffix.
        """
        for r in runs:
            if not (r / "log.jsonl" if r.is_dir() else r).is_file():
                fail(f"{r}: no log.jsonl")
        from services.trainer.plot import figure6

        try:
            png = figure6(runs, out, window)
        except (ValueError, KeyError) as e:
            fail(f"cannot read logs: {e}")
        _seed_table(**json.loads(png.with_suffix(".json").read_text()))
        print(str(png))

    @train.command("ship")
    def ship_(
        run: Annotated[Path, typer.Argument(help="run folder of `agv train local`")],
        name: Annotated[str, typer.Option(help="controller name (oddpg, ddpg, dqn)")] = "oddpg",
        command: Annotated[str, typer.Option(
            help="the training command, for the model card (default: written from the run's config, "
                 "every flag that differs from the defaults)")] = "",
        extra_eval: Annotated[list[Path] | None, typer.Option(help="`agv train eval --out` files to add")] = None,
    ) -> None:
        """Copy a run's best weights into the package (services/local_controller/weights) with a model card."""
        for f in ("log.jsonl", "eval.json", "weights.safetensors"):
            if not (run / f).is_file():
                fail(f"{run}: no {f} (not a finished training run)")
        from services.trainer.ship import ship

        rows = []
        for p in extra_eval or []:
            try:
                rows += json.loads(p.read_text())["results"]
            except (OSError, ValueError, KeyError) as e:
                fail(f"{p}: not an evaluation file ({e})")
        print(str(ship(run, name, command, rows)))

    app.add_typer(train, name="train")
    _register_plan_figures(app)


def _register_plan_figures(app: typer.Typer) -> None:
    """`agv plan-figures` (a top-level command: it evaluates and plots training runs, so it lives
    with training, not in the planner's CLI)."""

    @app.command("plan-figures")
    def plan_figures(
        runs: Annotated[list[Path], typer.Argument(
            help="run folders of agv train global (log.jsonl, weights), or weights files (evaluated as runs)")],
        out: Annotated[Path, typer.Option(help="folder for the PNGs and the table")] = Path("runs/global_figures"),
        baselines: Annotated[str, typer.Option(
            help="network-free planners to add, comma separated ('' = none)")] = "descent,astar",
        worlds: Annotated[str, typer.Option(help="evaluation worlds, comma separated (the first is the trained one)")]
            = "map8x4,arena,warehouse,maze",
        targets: Annotated[int, typer.Option(help="random reachable targets per world, from its start")] = 500,
        reevaluate: Annotated[bool, typer.Option("--reevaluate", help="evaluate again what eval.json already has")] = False,
    ) -> None:
        """Figure 7 (the policy alone and as run, per algorithm), Figure 8 (reward and loss) and the planner table (per world: own-path success over seeds, mean and range, and stage shares)."""
        for r in runs:
            if not ((r / "log.jsonl").is_file() or (r.is_file() and r.suffix == ".safetensors")):
                fail(f"{r}: neither a run folder of agv train global (log.jsonl) nor a .safetensors file")
        names = tuple(b for b in (x.strip() for x in baselines.split(",")) if b)
        for b in names:
            if b not in ("descent", "astar"):
                fail(f"--baselines takes descent and astar (planners without weights), got {b!r}")
        ws = tuple(w for w in (x.strip() for x in worlds.split(",")) if w)
        if not ws:
            fail("--worlds is empty")
        for w in ws:
            _check_world(w, training=False)
        if targets <= 0:
            fail("--targets must be positive")
        from services.trainer.global_train import plan_figures as run

        try:
            paths = run(runs, out, names, ws, targets, reevaluate)
        except (ValueError, KeyError, json.JSONDecodeError) as e:
            fail(f"cannot evaluate or plot {', '.join(map(str, runs))}: {e}")
        for p in paths:
            typer.echo(str(p))


def _pair(v: tuple[float, float]) -> str:
    return f"{v[0]:g},{v[1]:g}"


def _parse_range(flag: str, text: str, lo: float, hi: float) -> tuple[float, float]:
    """``LO,HI`` with lo <= LO <= HI <= hi, else one line and exit 2."""
    parts = [p.strip() for p in text.split(",")]
    try:
        a, b = (float(p) for p in parts)
    except ValueError:
        fail(f"{flag} must be LO,HI (two numbers), got {text!r}")
    if not (math.isfinite(a) and math.isfinite(b) and lo <= a <= b <= hi):
        fail(f"{flag} must be LO,HI with {lo:g} <= LO <= HI <= {hi:g}, got {text!r}")
    return a, b


def _gen_options(world: str, seed: int, world_every: int, sensors: str, noise: str, dropout: str, bias: str,
                 odom: str, curriculum: str, curriculum_steps: int, eval_worlds: int,
                 goal_max: float) -> dict[str, Any]:
    """The checked options of training across generated worlds (LocalTrainConfig fields)."""
    from services.trainer.worlds import uses_schedule

    if world_every <= 0 or curriculum_steps <= 0 or not 1 <= eval_worlds <= 100:
        fail("--world-every and --curriculum-steps must be positive, --eval-worlds 1..100")
    if sensors not in SENSOR_MODES:
        fail(f"--sensors must be one of {', '.join(SENSOR_MODES)}, got {sensors!r}")
    if curriculum not in CURRICULA:
        fail(f"--curriculum must be one of {', '.join(CURRICULA)}, got {curriculum!r}")
    if not (math.isfinite(goal_max) and goal_max > 1.0):
        fail(f"--goal-max-distance must be above 1 m (the nearest target), got {goal_max}")
    if uses_schedule(world) and seed < 0:
        fail(f"--seed must be >= 0 with generated worlds (it seeds their draws), got {seed}")
    opts = {"world_every": world_every, "sensors": sensors, "curriculum": curriculum,
            "curriculum_steps": curriculum_steps, "eval_worlds": eval_worlds, "goal_max_distance": goal_max,
            "lidar_noise_range": _parse_range("--lidar-noise-range", noise, 0.0, 0.5),
            "lidar_dropout_range": _parse_range("--lidar-dropout-range", dropout, 0.0, 0.5),
            "lidar_bias_range": _parse_range("--lidar-bias-range", bias, -0.5, 0.5)}
    opts["odom_noise"] = odom_noise_option(odom)
    return opts


def _vector_options(envs: int, utd: float | None, per_step: float | None) -> dict[str, Any]:
    """--envs and the update schedule (LocalTrainConfig fields): updates per vector step, from
    --updates-per-step, or from a given --utd (that ratio kept: utd x envs per vector step)."""
    if envs < 1:
        fail(f"--envs must be >= 1, got {envs}")
    if per_step is not None and not (math.isfinite(per_step) and per_step > 0):
        fail(f"--updates-per-step must be positive, got {per_step}")
    if envs == 1 and per_step is None:
        return {}
    if utd is not None and per_step is None:
        per_step = utd * envs
    elif utd is not None and not math.isclose(per_step, utd * envs):
        fail(f"--utd {utd:g} with --envs {envs} is {utd * envs:g} updates per vector step, "
             f"not --updates-per-step {per_step:g}: give one of them")
    return {"envs": envs, **({"updates_per_step": per_step} if per_step is not None else {})}


def _check_envs_worlds(envs: int, world: str) -> None:
    """Fixed worlds with --envs N: robot i trains in world i mod k, so every world needs a robot."""
    from services.trainer.envs import split_worlds
    from services.trainer.worlds import uses_schedule

    k = len(split_worlds(world))
    if envs > 1 and not uses_schedule(world) and envs < k:
        fail(f"--envs {envs} is fewer than the {k} worlds of --world (robot i trains in world i mod {k})")


def _check_world(world: str, training: bool = True) -> None:
    """Every world of a comma list exists; a gen: world is built (milliseconds, no pybullet) so a bad
    name fails here, and training refuses the benchmark's seeds (services/sim/procgen.py)."""
    from services.sim.world import GEN_PREFIX, WORLDS_DIR, WorldError, load_world
    from services.trainer.envs import split_worlds

    names = split_worlds(world)
    if not names:
        fail("--world is empty")
    for w in names:
        if w.startswith(GEN_PREFIX):
            from services.sim.procgen import check_training_world

            try:
                load_world(w)
                if training:
                    check_training_world(w)
            except WorldError as e:
                fail(str(e))
        elif not (Path(w).is_file() or (WORLDS_DIR / f"{w}.toml").is_file()):
            fail(f"{w}: no such world (name in services/sim/worlds or a TOML path)")


def _with_bar(fn, label: str, total: int):
    from rich.console import Console
    from rich.progress import Progress

    with Progress(console=Console(stderr=True)) as p:
        t = p.add_task(label, total=total)
        return fn(lambda ep: p.advance(t))


def _table(rows: list[dict], title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for col in ("controller", "episodes", "success_rate", "collision_rate", "timeout_rate", "mean_steps_reached",
                "pid_share"):
        t.add_column(col)
    for r in rows:
        pid = r.get("pid_share")  # the fraction of commands the PID decided ("-": not said)
        t.add_row(str(r.get("controller", r.get("algo"))), str(r["episodes"]),
                  *(f"{r[k]:.1%}" for k in ("success_rate", "collision_rate", "timeout_rate")),
                  f"{r['mean_steps_reached']:.1f}", "-" if pid is None else f"{pid:.1%}")
    # piped (a log, CI): wide enough that controller names such as oddpg-actor are not cut
    Console(file=sys.stderr, width=None if sys.stderr.isatty() else 120).print(t)


def _seed_table(algorithms: dict, improvement: dict) -> None:
    """Each seed's final evaluation per algorithm, then per algorithm the mean, the worst and the best."""
    from rich.console import Console
    from rich.table import Table

    per = Table(title="final evaluation per seed")
    for col in ("algo", "run", "seed", "success", "collision", "timeout", "min to eval >= 90%"):
        per.add_column(col)
    over = Table(title="over the seeds")
    for col in ("algo", "seeds", "mean success", "95% CI (bootstrap)", "worst", "best", "seeds >= 90%"):
        over.add_column(col)
    for algo, s in algorithms.items():
        for r in s["per_seed"]:
            mins = "-" if r["minutes_to_good"] is None else f"{r['minutes_to_good']:.1f}"
            per.add_row(algo, r["run"], str(r["seed"]),
                        *(f"{r[k]:.1%}" for k in ("success", "collision", "timeout")), mins)
        lo, hi = s["mean_ci95"]
        over.add_row(algo, str(s["seeds"]), f"{s['mean_success']:.1%}", f"{lo:.1%} - {hi:.1%}",
                     *(f"{s[k]:.1%}" for k in ("min_success", "max_success")), f"{s['seeds_at_good']}/{s['seeds']}")
    console = Console(file=sys.stderr, width=max(100, Console(file=sys.stderr).width))
    console.print(per)
    console.print(over)
    for pair, p in improvement.items():
        console.print(f"P({pair}) = {p:.2f}  (a seed of the first ends higher than a seed of the second)")

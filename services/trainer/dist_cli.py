"""`agv trainer` and `agv actor`: distributed training over zenoh (heavy imports inside the commands).

One trainer (replay + learner) and any number of actor processes, on one machine or several:

    agv trainer --algo oddpg --out runs/dist
    agv actor --algo oddpg --n 4
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Annotated

import typer

from services.cliutil import ZenohArgs, fail, zenoh_block

ALGOS = ("oddpg", "ddpg", "dqn")
AlgoOpt = Annotated[str, typer.Option(help="oddpg, ddpg or dqn")]
HiddenOpt = Annotated[str, typer.Option(help="hidden layer sizes, comma separated (trainer and actors must agree)")]
TotalOpt = Annotated[int, typer.Option(help="steps the schedules (ODDPG floor decay, DQN epsilon) are sized for")]


def _algo_kw(algo: str, hidden: str) -> dict:
    if algo not in ALGOS:
        fail(f"--algo must be one of {', '.join(ALGOS)}, got {algo!r}")
    try:
        layers = tuple(int(h) for h in hidden.split(","))
        assert layers and min(layers) > 0
    except (ValueError, AssertionError):
        fail(f"--hidden must be positive integers separated by commas, got {hidden!r}")
    return {"hidden": layers}


def _check_world(world: str) -> None:
    # the one check of every training command (light: no pybullet): names, paths, gen: worlds, and
    # the benchmark's seeds refused (actors train)
    from services.trainer.cli import _check_world as check

    check(world)


def register(app: typer.Typer) -> None:
    @app.command("trainer")
    @zenoh_block(without=("robot",))
    def trainer(
        algo: AlgoOpt = "oddpg",
        out: Annotated[Path, typer.Option(help="run folder: log.jsonl and the checkpoint")] = Path("runs/trainer"),
        resume: Annotated[bool, typer.Option("--resume", help="go on from the checkpoint in --out (none yet: "
                                                              "start fresh, and say so)")] = False,
        utd: Annotated[float, typer.Option(help="updates per received transition")] = 0.5,
        batch_size: Annotated[int, typer.Option()] = 256,
        warmup: Annotated[int, typer.Option(help="transitions before the first update")] = 1000,
        buffer_size: Annotated[int, typer.Option(help="replay capacity (Table 1)")] = 20000,
        publish_every: Annotated[int, typer.Option(help="updates between PolicyWeights")] = 50,
        checkpoint_every: Annotated[float, typer.Option(help="seconds between checkpoints (0 = at exit only)")] = 300.0,
        max_updates: Annotated[int, typer.Option(help="stop after this many updates (0 = until Ctrl-C)")] = 0,
        log_every: Annotated[float, typer.Option(help="seconds between log lines")] = 5.0,
        max_owed: Annotated[int, typer.Option(help="owed updates kept when actors outrun the learner (0 = all)")] = 1000,
        hidden: HiddenOpt = "256,256",
        total_steps: TotalOpt = 200_000,
        torch_threads: Annotated[int, typer.Option(help="learner threads (0 = torch's default; more only on "
                                                         "cores the actors leave free)")] = 1,
        world: Annotated[str, typer.Option(help="the actors' world (for the observation / action sizes)")] = "open8x8",
        seed: Annotated[int, typer.Option()] = 0,
        zenoh: ZenohArgs = ZenohArgs(),
    ) -> None:
        """The central replay + learner: experience in from every actor, PolicyWeights out; Ctrl-C checkpoints."""
        kw = _algo_kw(algo, hidden)
        if utd <= 0 or batch_size <= 0 or warmup < 0 or buffer_size <= 0 or publish_every <= 0:
            fail("--utd, --batch-size, --buffer-size and --publish-every must be positive, --warmup >= 0")
        if checkpoint_every < 0 or max_updates < 0 or max_owed < 0 or torch_threads < 0 or log_every <= 0:
            fail("--checkpoint-every, --max-updates, --max-owed and --torch-threads must be >= 0, --log-every > 0")
        _check_world(world)
        opts = zenoh.options()
        keys = zenoh.keys()
        from services.trainer.service import TrainerConfig, check_out

        try:
            resume_from = check_out(out, resume)
        except ValueError as e:
            fail(str(e))
        from services.trainer.node import TrainerNode
        from services.trainer.service import TrainerCore, env_spaces

        zenoh.setup_logging()
        cfg = TrainerConfig(algo=algo, seed=seed, utd=utd, batch_size=batch_size, warmup=warmup,
                            buffer_size=buffer_size, publish_every=publish_every, checkpoint_every=checkpoint_every,
                            max_updates=max_updates, max_owed=max_owed, log_every=log_every,
                            total_steps=total_steps, torch_threads=torch_threads, algo_kw=kw)
        core = TrainerCore(cfg, *env_spaces(world))
        if resume_from:
            try:
                r = core.resume(out)
            except ValueError as e:
                fail(str(e))
            print(f"resumed {out}: updates {r['updates']}, policy v{r['version']}, replay {r['replay']}",
                  file=__import__("sys").stderr)
        elif resume:  # compose passes --resume on every start: the first one has nothing to resume
            logging.getLogger("agv.trainer").warning("--resume: no checkpoint in %s yet; starting fresh "
                                                     "(from its journal, if it has one)", out)
        out.mkdir(parents=True, exist_ok=True)
        node = TrainerNode(core, opts, keys, out)
        try:
            node.run()
        finally:
            node.close()

    @app.command("actor")
    @zenoh_block(without=("robot",))
    def actor(
        algo: AlgoOpt = "oddpg",
        n: Annotated[int, typer.Option("--n", help="actor processes")] = 1,
        world: Annotated[str, typer.Option()] = "open8x8",
        seed: Annotated[int, typer.Option(help="actor i uses seed + i")] = 0,
        steps_per_batch: Annotated[int, typer.Option(help="env steps per ExperienceBatch")] = 64,
        max_steps: Annotated[int, typer.Option(help="env steps per actor, then exit (0 = until Ctrl-C)")] = 0,
        prefix: Annotated[str, typer.Option(help="actor names are {prefix}0..{prefix}{n-1}")] = "a",
        hidden: HiddenOpt = "256,256",
        total_steps: TotalOpt = 200_000,
        wait_trainer: Annotated[float, typer.Option(help="seconds to wait for a trainer before stepping")] = 30.0,
        steps_per_version: Annotated[int, typer.Option(
            help="at most this many steps per actor per new policy version, so actors wait for a slow "
                 "learner (keeps the update-to-data ratio; 0 = free-running)")] = 0,
        outbox: Annotated[int, typer.Option(help="batches kept until the trainer acknowledges them; when "
                                                 "full, the actor waits (nothing is dropped)")] = 256,
        resend_after: Annotated[float, typer.Option(help="seconds without acknowledgements before "
                                                         "unacknowledged batches are sent again")] = 5.0,
        drain_timeout: Annotated[float, typer.Option(help="seconds to wait at exit for the last "
                                                          "acknowledgements")] = 10.0,
        zenoh: ZenohArgs = ZenohArgs(),
    ) -> None:
        """N actor processes (env + policy) streaming experience to `agv trainer`; Ctrl-C stops them all."""
        kw = _algo_kw(algo, hidden)
        if n <= 0 or n > 64 or steps_per_batch <= 0 or max_steps < 0 or total_steps <= 0 or wait_trainer < 0 \
                or steps_per_version < 0:
            fail("--n must be 1..64, --steps-per-batch and --total-steps positive, "
                 "--max-steps, --wait-trainer and --steps-per-version >= 0")
        if not (1 <= outbox <= 100_000) or not (0 < resend_after < 1e6) or not (0 <= drain_timeout < 1e6):
            fail("--outbox must be 1..100000, --resend-after positive, --drain-timeout >= 0")
        _check_world(world)
        opts = zenoh.options()
        keys = zenoh.keys()
        from common.keys import check_chunk

        names = [f"{prefix}{i}" for i in range(n)]
        try:
            for name in names:
                check_chunk(name, "actor name")
        except ValueError as e:
            fail(str(e))
        if zenoh.listen and n > 1:
            fail("--listen with --n > 1 would bind one endpoint in every actor process; use --connect")
        from services.trainer.node import ActorNodeConfig

        cfgs = [ActorNodeConfig(algo=algo, name=name, world=world, seed=seed + i, steps_per_batch=steps_per_batch,
                                max_steps=max_steps, total_steps=total_steps, wait_trainer=wait_trainer,
                                steps_per_version=steps_per_version, outbox=outbox, resend_after=resend_after,
                                drain_timeout=drain_timeout, algo_kw=kw)
                for i, name in enumerate(names)]
        raise typer.Exit(_run_actors(cfgs, opts, keys, zenoh.log_level))


def _run_actors(cfgs, opts, keys, log_level: str) -> int:
    """Spawn one process per actor (sessions open inside the children) and stop them on Ctrl-C."""
    import multiprocessing as mp
    import signal
    import sys

    from services.trainer.node import actor_main

    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    procs = [ctx.Process(target=actor_main, args=(c, opts, keys, stop, log_level), name=c.name, daemon=False)
             for c in cfgs]
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    for p in procs:
        p.start()
    with _ActorProgress(cfgs, opts, keys) as progress:
        while not stop.is_set() and any(p.is_alive() for p in procs):
            progress.update(sum(p.is_alive() for p in procs))
            time.sleep(0.2)
        ran_out = not stop.is_set()  # every actor ended by itself (--max-steps), not by Ctrl-C
        stop.set()
        for p in procs:
            p.join(10.0)
        progress.update(sum(p.is_alive() for p in procs), finished=ran_out and all(p.exitcode == 0 for p in procs))
    stop.set()
    for p in procs:
        p.join(10.0)
    for p in procs:
        if p.is_alive():  # did not stop in time
            p.terminate()
            p.join(2.0)
    bad = [f"{p.name}: exit {p.exitcode}" for p in procs if p.exitcode not in (0, None)]
    if bad:
        print(f"error: actor processes failed ({', '.join(bad)})", file=sys.stderr)
        return 1
    return 0


def _progress_options(opts):
    """Zenoh options for the parent's own session, or None where it could take an endpoint an actor
    needs (--listen, or a config file that listens): then the bar shows time and live actors only."""
    from common.transport import ZenohOptions, _load_file, rendezvous_endpoint

    if opts.listen:
        return None
    if opts.config_file:
        try:
            if _load_file(opts.config_file)[1].sets_listen:
                return None
        except ValueError:
            return None
        return opts
    # connect only: never the first process at the rendezvous, which an actor would then miss
    return ZenohOptions(mode=opts.mode, connect=opts.connect or (rendezvous_endpoint(),))


class _ActorProgress:
    """A progress bar on stderr for `agv actor`: env steps of finished episodes (of --max-steps per
    actor), episodes, the rolling success rate and the policy version, from the actors' own
    EpisodeSummary messages (the parent reads no experience: a reader there would look like a trainer)."""

    def __init__(self, cfgs, opts, keys) -> None:
        import threading
        from collections import deque

        self.names = {c.name for c in cfgs}
        self.total = sum(c.max_steps for c in cfgs) if all(c.max_steps for c in cfgs) else None
        self.algo = cfgs[0].algo
        self.n = len(cfgs)
        self.steps = self.episodes = self.version = 0
        self.outcomes: deque[bool] = deque(maxlen=100)
        self._lock = threading.Lock()
        self._opts, self._keys = _progress_options(opts), keys
        self._session = self._sub = None

    def _on_episode(self, msg, _key: str) -> None:
        if msg.actor not in self.names:
            return
        with self._lock:
            self.steps += int(msg.length)
            self.episodes += 1
            self.outcomes.append(msg.outcome == "reached")
            self.version = max(self.version, int(msg.policy_version))

    def __enter__(self) -> _ActorProgress:
        import sys

        from rich.console import Console
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        if self._opts is not None:
            try:
                from common.messages import EpisodeSummary
                from common.transport import QoS, Subscriber, open_session

                self._session = open_session(self._opts)
                self._sub = Subscriber(self._session, self._keys.episodes_all(self.algo), EpisodeSummary,
                                       self._on_episode, QoS.EXPERIENCE)
            except Exception:  # no progress numbers is no reason to stop the actors
                self._session = self._sub = None
        self._prog = Progress(TextColumn("actors"), BarColumn(), MofNCompleteColumn(), TextColumn("steps"),
                              TimeElapsedColumn(), TextColumn("{task.fields[info]}"),
                              console=Console(stderr=True, width=None if sys.stderr.isatty() else 120), transient=False)
        self._prog.__enter__()
        self._task = self._prog.add_task("actors", total=self.total, info="")
        return self

    def update(self, alive: int, finished: bool = False) -> None:
        with self._lock:
            steps, episodes, version = self.steps, self.episodes, self.version
            rate = sum(self.outcomes) / len(self.outcomes) if self.outcomes else None
        if finished and self.total is not None:
            steps = self.total  # every actor exited 0 after its --max-steps
        info = f"{alive}/{self.n} running, {episodes} episodes"
        if rate is not None:
            info += f", reached {rate:.0%} of the last {len(self.outcomes)}"
        if self._session is not None:
            info += f", policy v{version}"
        self._prog.update(self._task, completed=steps, info=info)

    def __exit__(self, *exc) -> None:
        self._prog.__exit__(*exc)
        if self._sub is not None:
            self._sub.close()
        if self._session is not None:
            self._session.close()

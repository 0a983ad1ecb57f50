"""Thin zenoh adapters for distributed training: :class:`TrainerNode` and :class:`ActorNode`.

TrainerNode: ``experience/{algo}/*`` and ``episodes/{algo}/*`` (reliable, BLOCK, FIFO: nothing is
dropped) -> a queue -> its own loop thread -> :class:`TrainerCore` (replay, updates) ->
PolicyWeights on ``policy/{algo}`` (latched: put + a queryable answering the latest). The
subscriber workers only enqueue; the updates never run in a handler. With a run folder, every batch
taken is appended to the journal (journal.py), fsynced every ``journal_sync`` s, and only then
acknowledged per actor stream on ``experience/{algo}/ack`` (ExperienceAck; again every second for
every stream, so actors notice a restarted trainer). On start the journal is replayed.

ActorNode: one env + policy (:class:`~services.trainer.actor.Actor`) publishing ExperienceBatch and
EpisodeSummary; the newest PolicyWeights (fetched at start, then as published) are loaded between
batches, never while the policy acts. Published batches stay in a bounded outbox
(delivery.Outbox) until acknowledged, are resent after a trainer restart, and a full outbox makes
the actor wait. :func:`actor_main` is the entry point of one spawned child.
"""

from __future__ import annotations

import logging
import queue
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from common import codec
from common.keys import Keys
from common.messages import EpisodeSummary, ExperienceAck, ExperienceBatch, PolicyWeights
from common.node import Node, setup_logging
from common.transport import QoS, ZenohOptions
from services.trainer.delivery import Outbox
from services.trainer.service import TrainerCore

log = logging.getLogger("agv.trainer")


class TrainerNode:
    def __init__(self, core: TrainerCore, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys(),
                 out: Path | None = None, inbox: int = 2000) -> None:
        self.core, self.out, self.keys = core, out, keys
        algo = core.cfg.algo
        self.node = Node("trainer", opts, keys)
        self.log = self.node.log
        self.stop_event = self.node.stop_event
        self._inbox: queue.Queue[Any] = queue.Queue(maxsize=inbox)
        self._jl = None
        if out is not None:
            from services.trainer.local_train import JsonlLog

            self._jl = JsonlLog(out / "log.jsonl") if not (out / "log.jsonl").exists() else _AppendLog(out / "log.jsonl")
        # weights are big and must arrive whole: reliable + BLOCK like experience
        self.weights_pub = self.node.latched(keys.policy(algo), PolicyWeights, QoS.EXPERIENCE)
        self._exp_prefix = keys.experience_all(algo)[:-1]
        self._ack_key = keys.experience_ack(algo)
        self.ack_pub = self.node.publisher(self._ack_key, ExperienceAck, QoS.COMMAND)
        self.journal = None
        self.replayed = {"batches": 0, "duplicates": 0, "episodes": 0, "skipped": 0}
        if out is not None:
            self._open_journal(out)
        # the acks share the experience branch: any type is decoded, the handler sorts them out
        self.node.subscribe(keys.experience_all(algo), None, self._on_experience, QoS.EXPERIENCE)
        self.node.subscribe(keys.episodes_all(algo), EpisodeSummary, self._enqueue, QoS.EXPERIENCE)
        self._t0 = time.monotonic()
        # (time, received, updates) at the last log line: rates since then, resumed counts excluded
        self._last_log = (self._t0, core.learner.replay.added, core.learner.updates)

    # ---- the journal ---------------------------------------------------------------------------
    def _open_journal(self, out: Path) -> None:
        """Open ``out``'s journal and replay what it holds that the checkpoint does not."""
        from services.trainer.journal import JOURNAL_FILE, Journal

        self.journal = Journal(out / JOURNAL_FILE, self.core.journal_next)
        found = self.journal.open()
        if found is None or not found.payloads:
            if self.journal.generation < self.core.journal_next:
                self.journal.restart(self.core.journal_next)
            return
        if found.generation < self.core.journal_next:  # written before the checkpoint, which holds it
            self.replayed["skipped"] = len(found.payloads)
            self.journal.restart(self.core.journal_next)
            self.log.info("journal: %d records already in the checkpoint", len(found.payloads))
            return
        r = self.replayed
        for payload in found.payloads:
            try:
                msg = codec.decode_any(payload)
            except codec.DecodeError as e:  # our own writes: only a newer build's could fail here
                self.log.warning("journal: a record that does not decode: %s", e)
                continue
            if isinstance(msg, ExperienceBatch):
                kind = self.core.take(msg)
                r["batches"] += kind != "duplicate"
                r["duplicates"] += kind == "duplicate"
                self.journal.transitions += len(msg.rew)
            elif isinstance(msg, EpisodeSummary):
                self.core.add_episode(msg)
                r["episodes"] += 1
        self.core.streams.mark_durable()  # on disk already
        self.log.info("journal: replayed %d batches (%d duplicates) and %d episodes; replay %d", r["batches"],
                      r["duplicates"], r["episodes"], len(self.core.learner.replay))

    def _sync_and_ack(self, everything: bool) -> None:
        """Make what was taken durable (fsync), then acknowledge it; ``everything``: every stream."""
        if self.journal is not None:
            self.journal.sync()
        moved = self.core.streams.mark_durable()
        acks = self.core.streams.acks() if everything else [(a, s, d) for a, s, d in moved if s != 0]
        algo, me = self.core.cfg.algo, self.node.node_id
        for actor, stream, durable in acks:
            self.ack_pub.put(ExperienceAck(algo=algo, actor=actor, stream=stream, durable=durable, trainer=me))

    # ---- subscriber workers: hand over, nothing else ------------------------------------------
    def _on_experience(self, msg: Any, key: str) -> None:
        if key == self._ack_key:
            return  # acknowledgements (our own among them)
        if not isinstance(msg, ExperienceBatch):
            self.node.stats.rejected(key, codec.DecodeError(f"expected ExperienceBatch, got {msg.TYPE}"))
            return
        self._enqueue(msg, key)

    def _enqueue(self, msg: Any, key: str) -> None:
        # a full inbox blocks this worker, which backs up zenoh's FIFO and (BLOCK) the actors
        while not self.stop_event.is_set():
            try:
                self._inbox.put(msg, timeout=0.2)
                return
            except queue.Full:
                continue

    # ---- the loop thread ----------------------------------------------------------------------
    def run(self) -> None:
        """Until stopped (signal or :meth:`stop`) or ``max_updates``; checkpoints at the end."""
        self.node.install_signal_handlers()
        cfg = self.core.cfg
        if self._jl:
            self._jl.write("config", algo=cfg.algo, trainer={k: v for k, v in vars(cfg).items()},
                           algo_config=self.core.parts.config, resumed_updates=self.core.learner.updates)
        next_ck = time.monotonic() + cfg.checkpoint_every if cfg.checkpoint_every > 0 else float("inf")
        next_log = time.monotonic() + cfg.log_every
        next_sync = next_ack_all = time.monotonic()
        journal_max = cfg.journal_max or cfg.buffer_size
        try:
            while not self.stop_event.is_set() and not self.core.done:
                got = self._drain(timeout=0.0 if self.core.credit >= 1 and self.core.learner.ready else 0.05)
                now = time.monotonic()
                if now >= next_sync or self.journal is None:
                    next_sync = now + cfg.journal_sync
                    everything = now >= next_ack_all
                    if everything:
                        next_ack_all = now + 1.0
                    self._sync_and_ack(everything)
                ran = self.core.train_turn()
                if self.core.weights_due():
                    self.weights_pub.put(self.core.weights())
                now = time.monotonic()
                if now >= next_log:
                    next_log = now + cfg.log_every
                    self._report(now)
                if self.out is not None and (now >= next_ck or (self.journal is not None
                                                                and self.journal.transitions >= journal_max)):
                    next_ck = now + cfg.checkpoint_every if cfg.checkpoint_every > 0 else float("inf")
                    self.checkpoint()
                if not got and not ran:
                    time.sleep(0.005)
        finally:
            self._drain(timeout=0.0)
            self._sync_and_ack(everything=True)
            if self.out is not None:
                self.checkpoint()
            self._report(time.monotonic())

    def _drain(self, timeout: float) -> int:
        n = 0
        try:
            msg = self._inbox.get(timeout=timeout) if timeout > 0 else self._inbox.get_nowait()
            while True:
                self._handle(msg)
                n += 1
                msg = self._inbox.get_nowait()
        except queue.Empty:
            return n

    def _handle(self, msg: Any) -> None:
        if isinstance(msg, ExperienceBatch):
            kind = self.core.take(msg)
            if kind == "duplicate":
                return
            if self.journal is not None:  # bad ones too: taken, so never asked for again
                self.journal.append(codec.encode(msg))
                self.journal.transitions += len(msg.rew)
            if kind == "bad":
                self.log.warning("dropped a batch from %s: algo %s obs %s act %s does not fit", msg.actor,
                                 msg.algo, msg.obs.shape, msg.act.shape)
        elif isinstance(msg, EpisodeSummary):
            self.core.add_episode(msg)
            if self.journal is not None:
                self.journal.append(codec.encode(msg))
            if self._jl:
                self._jl.write("episode", actor=msg.actor, episode=msg.episode, ret=msg.ret, steps=msg.length,
                               outcome=msg.outcome, version=msg.policy_version, wall=time.monotonic() - self._t0)

    def rejected(self) -> int:
        """Undecodable payloads on the experience / episode keys (counted and dropped by the Subscriber)."""
        return sum(int(c["rejected"]) for k, c in self.node.stats.snapshot().items()
                   if k.startswith(self._exp_prefix) or "/episodes/" in k)

    def _report(self, now: float) -> None:
        s = self.core.stats()
        t, rec, upd = self._last_log
        dt = max(1e-6, now - t)
        tps, ups = (s["received"] - rec) / dt, (s["updates"] - upd) / dt
        self._last_log = (now, s["received"], s["updates"])
        per = " ".join(f"{n}:{a['batches']}b/{a['lost']}lost/v{a['policy_version']}" for n, a in s["actors"].items())
        self.log.info("replay %d updates %d (%d owed, utd %.2f) v%d | %.0f transitions/s %.1f updates/s | "
                      "lost %d duplicates %d rejected %d | success(100) %.0f%% of %d episodes | %s", s["replay"],
                      s["updates"], s["owed_updates"], s["utd_effective"], s["version"], tps, ups,
                      s["lost_batches"], s["duplicate_batches"], self.rejected(), 100 * s["success_recent"],
                      s["episodes"], per or "no actors yet")
        if self._jl:
            self._jl.write("interval", wall=now - self._t0, transitions_per_s=tps, updates_per_s=ups,
                           rejected=self.rejected(), losses=self.core.pop_losses(), **s)

    def checkpoint(self) -> None:
        assert self.out is not None
        if self.journal is not None:
            self.journal.sync()
            self.core.journal_next = self.journal.generation + 1  # the checkpoint holds this journal
        self.core.checkpoint(self.out)
        if self.journal is not None:
            self.journal.restart(self.core.journal_next)
        self.log.info("checkpoint: %s (updates %d, v%d, replay %d)", self.out, self.core.learner.updates,
                      self.core.learner.version, len(self.core.learner.replay))

    def stop(self) -> None:
        self.stop_event.set()

    def close(self) -> None:
        self.node.close()
        if self.journal is not None:
            self.journal.close()
        if self._jl:
            self._jl.close()


class _AppendLog:
    """log.jsonl continued after --resume (JsonlLog truncates)."""

    def __init__(self, path: Path) -> None:
        import json

        self._json = json
        self.f = path.open("a")

    def write(self, kind: str, **rec: Any) -> None:
        self.f.write(self._json.dumps({"type": kind, **rec}, default=str) + "\n")
        self.f.flush()

    def close(self) -> None:
        self.f.close()


# ---------------------------------------------------------------------------------------- actors


@dataclass(frozen=True)
class ActorNodeConfig:
    algo: str = "oddpg"
    name: str = "a0"
    world: str = "open8x8"
    seed: int = 0
    steps_per_batch: int = 64
    max_steps: int = 0            # env steps, then exit (0 = until stopped)
    total_steps: int = 200_000    # the algorithm's schedules (ODDPG floor decay, DQN epsilon)
    wait_trainer: float = 30.0    # seconds to wait for a trainer's subscriber before stepping anyway
    steps_per_version: int = 0    # lockstep-ish: at most this many env steps per new weights version, so
                                  # actors that outrun the learner wait instead of lowering the
                                  # update-to-data ratio (0 = free-running). Applies from version 2 on
                                  # (the learner's first update; v1 is its initial networks).
    sync_timeout: float = 10.0    # ... but never wait longer than this for one version
    outbox: int = 256             # batches published but not yet acknowledged; full: the actor waits
    resend_after: float = 5.0     # seconds without ack progress before unacknowledged batches go again
    drain_timeout: float = 10.0   # seconds to wait at exit for the last batches to be acknowledged
    algo_kw: dict[str, Any] = field(default_factory=dict)


class ActorNode:
    def __init__(self, cfg: ActorNodeConfig, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys()) -> None:
        import torch

        from services.trainer.actor import Actor
        from services.trainer.algos import LOCAL_ALGOS
        from services.trainer.envs import make_env, reset_options

        torch.set_num_threads(1)
        self.cfg = cfg
        self.env = make_env(cfg.world)
        obs_dim = int(self.env.observation_space.shape[0])
        parts = LOCAL_ALGOS[cfg.algo](obs_dim, self.env.action_space.low, self.env.action_space.high, cfg.seed,
                                      cfg.total_steps, **cfg.algo_kw)
        self.policy = parts.policy
        self.actor = Actor(self.env, self.policy, cfg.name, batch_size=cfg.steps_per_batch, seed=cfg.seed,
                           reset_options=lambda rng: reset_options(), n_step=cfg.algo_kw.get("n_step", 1))
        self.node = Node("actor", opts, keys)
        self.log = self.node.log
        self.stop_event = self.node.stop_event
        self.exp = self.node.publisher(keys.experience(cfg.algo, cfg.name), ExperienceBatch, QoS.EXPERIENCE)
        self.eps = self.node.publisher(keys.episodes(cfg.algo, cfg.name), EpisodeSummary, QoS.EXPERIENCE)
        self._lock = threading.Lock()
        self._latest: PolicyWeights | None = None
        self.bad_weights = 0
        self.waits = 0            # times steps_per_version made this actor wait for the learner
        # at-least-once delivery: this process's stream, its outbox, the acks that came in
        import secrets

        self.outbox = Outbox(secrets.randbits(62) + 1, cfg.outbox, cfg.resend_after)
        self._acks: list[tuple[str, int]] = []
        self.blocked_s = 0.0      # seconds spent waiting on a full outbox
        self._warned_full = -float("inf")
        # a ring of one (latest wins): an actor only ever wants the newest weights
        self.node.subscribe(keys.policy(cfg.algo), PolicyWeights, self._on_weights, QoS.SENSOR, fetch_latest=True)
        self.node.subscribe(keys.experience_ack(cfg.algo), ExperienceAck, self._on_ack, QoS.COMMAND)

    def _on_weights(self, msg: PolicyWeights, key: str) -> None:
        with self._lock:
            if self._latest is None or msg.version > self._latest.version:
                self._latest = msg

    def _on_ack(self, msg: ExperienceAck, key: str) -> None:
        if msg.actor == self.cfg.name and msg.stream == self.outbox.stream:
            with self._lock:
                self._acks.append((msg.trainer, msg.durable))

    def _publish(self, b: ExperienceBatch) -> None:
        b = self.outbox.stamp(b)
        self.exp.put(b)
        self.outbox.add(b, time.monotonic())

    def _pump(self) -> None:
        """Take the acks that came in; resend what a new trainer session (or a stall) calls for."""
        with self._lock:
            acks, self._acks = self._acks, []
        now = time.monotonic()
        everything = False
        for trainer, durable in acks:
            if self.outbox.on_ack(trainer, durable, now):  # a trainer session not seen before
                everything = True
                if self.outbox.sessions > 1:
                    self.log.info("%s: a new trainer session (%s) has up to seq %d; resending %d batches",
                                  self.cfg.name, trainer, durable, len(self.outbox))
        for b in self.outbox.due(now, everything):
            self.exp.put(b)

    def _wait_outbox(self, stop: Any) -> None:
        """A full outbox: wait for the trainer (stepping on would mean dropping experience)."""
        if not self.outbox.full():
            return
        t0 = time.monotonic()
        loud = t0 - self._warned_full >= 30.0  # say it once, then at most every 30 s
        if loud:
            self._warned_full = t0
            self.log.warning("%s: outbox full (%d batches, %d transitions not acknowledged); waiting for the "
                             "trainer (nothing is dropped)", self.cfg.name, len(self.outbox),
                             self.outbox.transitions())
        next_say = t0 + 30.0
        while self.outbox.full() and not self._stopped(stop):
            time.sleep(0.05)
            self._pump()
            if time.monotonic() >= next_say:
                next_say += 30.0
                self.log.warning("%s: still waiting for the trainer (%.0f s, %d batches not acknowledged)",
                                 self.cfg.name, time.monotonic() - t0, len(self.outbox))
        waited = time.monotonic() - t0
        self.blocked_s += waited
        if not self._stopped(stop) and (loud or waited >= 5.0):
            self.log.info("%s: acknowledged; going on after %.1f s", self.cfg.name, waited)

    def _drain_outbox(self) -> None:
        """At exit: wait (up to drain_timeout) until every published batch is acknowledged."""
        end = time.monotonic() + self.cfg.drain_timeout
        self._pump()
        if len(self.outbox) and self.outbox.sessions == 0 and not self.exp.wait_matched(0.05):
            self.log.warning("%s: %d batches never acknowledged: no trainer has been seen; not waiting",
                             self.cfg.name, len(self.outbox))
            return
        while len(self.outbox) and time.monotonic() < end:
            time.sleep(0.05)
            self._pump()
        if len(self.outbox):
            self.log.warning("%s: %d batches (%d transitions) not acknowledged after %.0f s; the trainer may "
                             "lack them", self.cfg.name, len(self.outbox), self.outbox.transitions(),
                             self.cfg.drain_timeout)

    def _load_latest(self) -> None:
        with self._lock:
            w, self._latest = self._latest, None
        # "different", not "higher": a trainer restarted from an older checkpoint counts from there
        if w is None or w.version == self.policy.version:
            return
        try:
            if w.algo != self.cfg.algo:
                raise ValueError(f"weights are for {w.algo}")
            self.policy.load(w)
        except Exception as e:  # wrong shapes or a broken blob: keep acting with what we have
            self.bad_weights += 1
            self.log.warning("%s: could not load weights v%d: %s", self.cfg.name, w.version, str(e).splitlines()[0])

    def _wait_trainer(self, stop: Any) -> None:
        end = time.monotonic() + self.cfg.wait_trainer
        while time.monotonic() < end and not self._stopped(stop):
            if self.exp.wait_matched(0.2):
                return
        if not self._stopped(stop):
            self.log.warning("%s: no trainer subscribed after %.0f s; stepping anyway", self.cfg.name,
                             self.cfg.wait_trainer)

    def _wait_new_version(self, version: int, stop: Any) -> None:
        end = time.monotonic() + self.cfg.sync_timeout
        while self.policy.version == version and time.monotonic() < end and not self._stopped(stop):
            time.sleep(0.005)
            self._load_latest()
        self.waits += 1

    def _stopped(self, stop: Any) -> bool:
        return self.stop_event.is_set() or (stop is not None and stop.is_set())

    def run(self, stop: Any = None) -> int:
        """Step, publish, take new weights; until stopped or ``max_steps``. Returns the env steps."""
        self.node.install_signal_handlers()
        self._wait_trainer(stop)
        t_weights = time.monotonic() + 2.0  # give the start-up fetch a moment, so step 0 uses the learner's nets
        while self._latest is None and time.monotonic() < t_weights and not self._stopped(stop):
            time.sleep(0.02)
        cfg, t0 = self.cfg, time.monotonic()
        since_version, version = 0, self.policy.version
        while not self._stopped(stop) and (not cfg.max_steps or self.actor.steps < cfg.max_steps):
            self._load_latest()
            if cfg.steps_per_version and self.policy.version >= 2 and since_version >= cfg.steps_per_version:
                self._wait_new_version(version, stop)
            if self.policy.version != version:
                since_version, version = 0, self.policy.version
            self._pump()
            self._wait_outbox(stop)
            if self._stopped(stop):
                break
            n = cfg.steps_per_batch if not cfg.max_steps else min(cfg.steps_per_batch, cfg.max_steps - self.actor.steps)
            out = self.actor.run(n)
            since_version += n
            for b in out.batches:
                self._publish(b)
            for e in out.episodes:
                self.eps.put(e)
        self._drain_outbox()
        wall = time.monotonic() - t0
        self.log.info("%s: %d steps (%.0f/s), %d batches, %d episodes, policy v%d, %d waits for the learner; "
                      "%d resent, %d not acknowledged, %.1f s waiting on a full outbox", cfg.name,
                      self.actor.steps, self.actor.steps / max(wall, 1e-6), self.actor.seq, self.actor.episode,
                      self.policy.version, self.waits, self.outbox.resent, len(self.outbox), self.blocked_s)
        return self.actor.steps

    def close(self) -> None:
        self.node.close()
        self.env.close()


def actor_main(cfg: ActorNodeConfig, opts: ZenohOptions, keys: Keys, stop: Any, log_level: str = "INFO") -> None:
    """One spawned actor process: the parent coordinates Ctrl-C through ``stop`` (an mp.Event)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the terminal's Ctrl-C goes to the parent
    setup_logging(log_level)
    node = ActorNode(cfg, opts, keys)
    try:
        node.run(stop)
    finally:
        node.close()

"""The central replay + learner service's logic (`agv trainer`), with no zenoh in it.

:class:`TrainerCore` wraps the same :class:`~services.trainer.learner.Learner` that `agv train local`
uses: experience and episode summaries go in (from any number of actors), updates are run by the
update-to-data ratio in bounded turns, and PolicyWeights come out. On top it keeps per-actor
counters (batches, transitions, lost batches from seq gaps, the newest policy version each actor
used, episode outcomes) and writes / reads checkpoints. Delivery is at least once
(services/trainer/delivery.py): a resent batch is taken once, by (actor, stream, seq), and that
table is part of the checkpoint, so the loss counter holds across restarts.

A checkpoint in ``out/`` is four files, never pickle:

- ``weights.safetensors``  the algorithm's shipped weights (its own ``save``), usable by the controller
- ``learner.safetensors``  everything the update rule needs to go on: networks, targets, Adam moments
- ``replay.safetensors``   the replay's filled part, oldest first (``ReplayBuffer.state_arrays``)
- ``trainer.json``         counters (updates, policy version, update credit, per-actor totals);
                           written last, so a checkpoint without it is treated as incomplete

The experience side of the state (per-actor totals, the (actor, stream, seq) table, the journal
generation the checkpoint holds up to) is also in ``replay.safetensors``' metadata, written with the
replay in one atomic replace: a resume reads it from there, so a trainer killed between two of the
files never takes a journaled batch twice. Between checkpoints the journal (journal.py) holds what
came in.
"""

from __future__ import annotations

import json
import logging
import os
from collections import defaultdict, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.messages import EpisodeSummary, ExperienceBatch, PolicyWeights
from services.trainer.delivery import StreamTable

CHECKPOINT_FILES = ("weights.safetensors", "learner.safetensors", "replay.safetensors", "trainer.json")
STATE_FILE = "trainer.json"


@dataclass(frozen=True)
class TrainerConfig:
    algo: str = "oddpg"
    seed: int = 0
    utd: float = 0.5              # updates per received transition (LearnerConfig.utd)
    batch_size: int = 256
    warmup: int = 1000            # transitions before the first update
    buffer_size: int = 20000      # Table 1
    publish_every: int = 50       # updates between PolicyWeights
    checkpoint_every: float = 300.0  # seconds (0 = only at the end)
    max_updates: int = 0          # stop after this many updates (0 = run until stopped)
    updates_per_turn: int = 32    # bounded turns keep the inbox drained while updates are owed
    max_owed: int = 1000          # owed updates beyond this are forgiven (0 = never): when the actors
                                  # outrun the learner the update-to-data ratio falls, and the
                                  # learner works on recent data instead of an ever older backlog
    log_every: float = 5.0        # seconds between log lines / interval records
    journal_sync: float = 0.25    # seconds between journal fsyncs (then the batches are acknowledged)
    journal_max: int = 0          # transitions in the journal that force a checkpoint (0 = buffer_size)
    total_steps: int = 200_000    # the algorithm's schedules (e.g. ODDPG's floor decay) scale with it
    torch_threads: int = 1        # 0 = torch's default; 1 because OpenMP's spinning threads collapse
                                  # (100x slower measured) when actor processes share the cores
    algo_kw: dict[str, Any] = field(default_factory=dict)  # LOCAL_ALGOS keyword arguments (hidden, ...)


@dataclass
class ActorTally:
    batches: int = 0
    transitions: int = 0
    episodes: int = 0
    policy_version: int = 0       # newest version this actor says it acted with
    outcomes: dict[str, int] = field(default_factory=lambda: defaultdict(int))


def env_spaces(world: str) -> tuple[int, np.ndarray, np.ndarray]:
    """(obs_dim, act_low, act_high) of the controller's training env, so learner and actors agree."""
    from services.trainer.envs import make_env  # lazy: pybullet

    env = make_env(world)
    try:
        return int(env.observation_space.shape[0]), env.action_space.low.copy(), env.action_space.high.copy()
    finally:
        env.close()


def _agent(rule: Any) -> Any:
    """The object holding networks and optimisers (ODDPG wraps a DDPG; DDPG and DQN are their own)."""
    return getattr(rule, "ddpg", rule)


def _optimisers(agent: Any) -> dict[str, Any]:
    import torch

    return {k: v for k, v in sorted(vars(agent).items()) if isinstance(v, torch.optim.Optimizer)}


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    os.replace(tmp, path)


class TrainerCore:
    def __init__(self, cfg: TrainerConfig, obs_dim: int, act_low: np.ndarray, act_high: np.ndarray) -> None:
        from services.trainer.algos import LOCAL_ALGOS
        from services.trainer.learner import Learner, LearnerConfig

        if cfg.algo not in LOCAL_ALGOS:
            raise ValueError(f"algo must be one of {', '.join(LOCAL_ALGOS)}, got {cfg.algo!r}")
        import torch

        self.cfg, self.obs_dim = cfg, int(obs_dim)
        threads = cfg.torch_threads or torch.get_num_threads()
        self.parts = LOCAL_ALGOS[cfg.algo](obs_dim, act_low, act_high, cfg.seed, cfg.total_steps,
                                           batch_size=cfg.batch_size, **cfg.algo_kw)
        torch.set_num_threads(threads)  # the actor-side policy it built pins one thread: the learner may use more
        self.act_dim = self.parts.act_dim
        self.learner = Learner(self.parts.rule, obs_dim, self.act_dim,
                               LearnerConfig(buffer_size=cfg.buffer_size, batch_size=cfg.batch_size,
                                             warmup=cfg.warmup, utd=cfg.utd), cfg.seed)
        self.actors: dict[str, ActorTally] = defaultdict(ActorTally)
        self.recent: deque[str] = deque(maxlen=100)  # outcomes of the last episodes, all actors
        self.credit = 0.0          # updates earned by the update-to-data ratio and not yet run
        self.bad_batches = 0       # decodable but unusable (wrong algo or array widths)
        self.forgiven = 0.0        # updates earned but dropped by max_owed
        self.published_at = -1     # learner.updates when weights were last handed out
        self.streams = StreamTable()  # (actor, stream) -> seqs taken / durable: dedup and loss counts
        self.journal_next = 0      # journal generation not yet in the checkpoint resumed from
        self._loss_sums: dict[str, float] = defaultdict(float)
        self._loss_n = 0

    # ---- input --------------------------------------------------------------------------------
    def add_experience(self, msg: ExperienceBatch) -> bool:
        """Into the replay (False: a duplicate, or dropped and counted, e.g. another algorithm's widths)."""
        return self.take(msg) == "added"

    def take(self, msg: ExperienceBatch) -> str:
        """"added" (into the replay), "duplicate" (taken before: dropped, counted) or "bad" (taken,
        but unusable: counted, never asked for again)."""
        if not self.streams.offer(msg):
            return "duplicate"
        if (msg.algo != self.cfg.algo or msg.obs.ndim != 2 or msg.obs.shape[1] != self.obs_dim
                or msg.act.shape[1] != self.act_dim):
            self.bad_batches += 1
            return "bad"
        # straight into the replay: the seq bookkeeping is the stream table's (Learner.add's gap
        # count cannot tell a resent batch from a lost one)
        self.learner.replay.add_many(msg.obs, msg.act, msg.rew, msg.next_obs,
                                     msg.terminated.astype(np.float32), msg.truncated.astype(np.float32))
        t = self.actors[msg.actor]
        t.batches += 1
        t.transitions += len(msg.rew)
        t.policy_version = max(t.policy_version, msg.policy_version)
        self.credit += len(msg.rew) * self.cfg.utd
        if self.cfg.max_owed and self.credit > self.cfg.max_owed:
            self.forgiven += self.credit - self.cfg.max_owed
            self.credit = float(self.cfg.max_owed)
        return "added"

    def add_episode(self, msg: EpisodeSummary) -> None:
        t = self.actors[msg.actor]
        t.episodes += 1
        t.outcomes[msg.outcome] += 1
        t.policy_version = max(t.policy_version, msg.policy_version)
        self.recent.append(msg.outcome)

    # ---- learning -----------------------------------------------------------------------------
    def train_turn(self) -> int:
        """Run up to ``updates_per_turn`` of the updates earned so far; returns how many ran."""
        if not self.learner.ready:
            return 0
        n = min(int(self.credit), self.cfg.updates_per_turn)
        if self.cfg.max_updates:
            n = min(n, self.cfg.max_updates - self.learner.updates)
        if n <= 0:
            return 0
        losses = self.learner.train(n)  # explicit n: the credit is ours (the learner's own is unused)
        self.credit -= n
        for k, v in losses.items():
            self._loss_sums[k] += v
        self._loss_n += 1
        return n

    @property
    def done(self) -> bool:
        return bool(self.cfg.max_updates) and self.learner.updates >= self.cfg.max_updates

    def weights_due(self) -> bool:
        """Publish at start (actors then act with the learner's networks) and every N updates."""
        u = self.learner.updates
        return self.published_at < 0 or u - self.published_at >= self.cfg.publish_every

    def weights(self) -> PolicyWeights:
        self.published_at = self.learner.updates
        return self.learner.weights()

    # ---- reporting ----------------------------------------------------------------------------
    def success_rate(self) -> float:
        return sum(o == "reached" for o in self.recent) / len(self.recent) if self.recent else 0.0

    def stats(self) -> dict[str, Any]:
        lost = self.streams.lost()
        return {
            "replay": len(self.learner.replay), "received": self.learner.replay.added,
            "updates": self.learner.updates, "version": self.learner.version,
            "lost_batches": sum(lost.values()), "bad_batches": self.bad_batches,
            "duplicate_batches": self.streams.duplicates,
            "owed_updates": int(self.credit), "forgiven_updates": int(self.forgiven),
            "utd_effective": self.learner.updates / max(1, self.learner.replay.added),
            "success_recent": self.success_rate(), "episodes": sum(t.episodes for t in self.actors.values()),
            "actors": {name: {"batches": t.batches, "transitions": t.transitions, "lost": lost.get(name, 0),
                              "episodes": t.episodes, "policy_version": t.policy_version,
                              "outcomes": dict(t.outcomes)} for name, t in sorted(self.actors.items())},
        }

    def pop_losses(self) -> dict[str, float]:
        out = {k: v / self._loss_n for k, v in self._loss_sums.items()} if self._loss_n else {}
        self._loss_sums.clear()
        self._loss_n = 0
        return out

    # ---- checkpoints --------------------------------------------------------------------------
    def checkpoint(self, out: Path) -> None:
        """Write the four checkpoint files (each atomically; the JSON last)."""
        from safetensors.numpy import save as np_save
        from safetensors.torch import save as torch_save

        out.mkdir(parents=True, exist_ok=True)
        lrn = self.learner
        self.parts.save(out / "weights.safetensors", {"updates": lrn.updates, "version": lrn.version})
        agent = _agent(self.parts.rule)
        tensors = {f"net.{k}": v.detach().contiguous().cpu() for k, v in agent.state_tensors(True).items()}
        for name, opt in _optimisers(agent).items():
            for idx, st in opt.state_dict()["state"].items():
                for k, v in st.items():
                    tensors[f"opt.{name}.{idx}.{k}"] = v.detach().contiguous().cpu()
        _atomic_write(out / "learner.safetensors", torch_save(tensors, metadata={"algo": self.cfg.algo}))
        experience = self._experience_state()
        _atomic_write(out / "replay.safetensors", np_save(lrn.replay.state_arrays(), metadata={
            "algo": self.cfg.algo, "experience": json.dumps(experience, separators=(",", ":"))}))
        state = {
            "algo": self.cfg.algo, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
            "updates": lrn.updates, "version": lrn.version, "credit": self.credit,
            "agent_updates": int(getattr(agent, "updates", 0)), "forgiven": self.forgiven,
            **experience,
            "algo_config": self.parts.config,
        }
        _atomic_write(out / STATE_FILE, (json.dumps(state, indent=1, default=str) + "\n").encode())

    def _experience_state(self) -> dict[str, Any]:
        """What goes with the replay's contents (in its metadata and in trainer.json)."""
        return {
            "received": self.learner.replay.added, "lost": self.streams.lost(), "bad_batches": self.bad_batches,
            "recent_outcomes": list(self.recent),
            "actors": {n: {"batches": t.batches, "transitions": t.transitions, "episodes": t.episodes,
                           "policy_version": t.policy_version, "outcomes": dict(t.outcomes)}
                       for n, t in self.actors.items()},
            "journal_next": self.journal_next, "delivery": self.streams.to_json(),
        }

    def resume(self, out: Path) -> dict[str, Any]:
        """Load a checkpoint written by :meth:`checkpoint`; ValueError (one line) if it is not one."""
        from safetensors.numpy import load_file as np_load
        from safetensors.torch import load_file as torch_load

        missing = [f for f in CHECKPOINT_FILES if not (out / f).is_file()]
        if missing:
            raise ValueError(f"{out}: no complete checkpoint to resume ({', '.join(missing)} missing)")
        try:
            state = json.loads((out / STATE_FILE).read_text())
            updates, version = int(state["updates"]), int(state["version"])
            algo, obs_dim, act_dim = state["algo"], int(state["obs_dim"]), int(state["act_dim"])
        except (ValueError, KeyError, TypeError) as e:
            raise ValueError(f"{out / STATE_FILE}: not a trainer checkpoint ({e})") from None
        if (algo, obs_dim, act_dim) != (self.cfg.algo, self.obs_dim, self.act_dim):
            raise ValueError(f"{out}: checkpoint is {algo} obs {obs_dim} act {act_dim}, "
                             f"not {self.cfg.algo} obs {self.obs_dim} act {self.act_dim}")
        try:
            tensors = torch_load(str(out / "learner.safetensors"))
            arrays = np_load(str(out / "replay.safetensors"))
            experience = _replay_metadata(out / "replay.safetensors")
            agent = _agent(self.parts.rule)
            agent.load_state_tensors({k[4:]: v for k, v in tensors.items() if k.startswith("net.")})
            self._load_optimisers(agent, tensors)
            self.learner.replay.load_arrays(arrays)
        except Exception as e:  # safetensors, torch and numpy each raise their own kinds
            raise ValueError(f"{out}: checkpoint does not load into this {self.cfg.algo} (other --hidden?): "
                             f"{str(e).splitlines()[0]}") from None
        if hasattr(agent, "updates"):
            agent.updates = int(state.get("agent_updates", updates))
        lrn = self.learner
        lrn.updates, lrn.version = updates, version
        self.credit = float(state.get("credit", 0.0))
        self.forgiven = float(state.get("forgiven", 0.0))
        # the experience side from the replay's own metadata (written with it; older checkpoints:
        # trainer.json), so counts, dedup table and journal generation match the replay's contents
        exp = experience if experience is not None else state
        lrn.replay.added = int(exp.get("received", len(lrn.replay)))
        self.bad_batches = int(exp.get("bad_batches", 0))
        self.recent.extend(str(o) for o in exp.get("recent_outcomes", []))
        for name, t in exp.get("actors", {}).items():
            self.actors[name] = ActorTally(int(t["batches"]), int(t["transitions"]), int(t["episodes"]),
                                           int(t["policy_version"]), defaultdict(int, t["outcomes"]))
        self.streams.load_json(exp.get("delivery", {}))
        if "delivery" not in exp:  # a checkpoint from before the stream table: its loss count as is
            self.streams.forgotten_lost = {k: int(v) for k, v in exp.get("lost", {}).items()}
        self.journal_next = int(exp.get("journal_next", 0))
        return {"updates": updates, "version": version, "replay": len(lrn.replay)}

    @staticmethod
    def _load_optimisers(agent: Any, tensors: dict[str, Any]) -> None:
        for name, opt in _optimisers(agent).items():
            prefix = f"opt.{name}."
            st: dict[int, dict[str, Any]] = defaultdict(dict)
            for k, v in tensors.items():
                if k.startswith(prefix):
                    idx, field_ = k[len(prefix):].split(".", 1)
                    st[int(idx)][field_] = v
            if st:
                sd = opt.state_dict()
                sd["state"] = dict(st)
                opt.load_state_dict(sd)


def _replay_metadata(path: Path) -> dict[str, Any] | None:
    """The experience state stored in replay.safetensors' metadata (None: an older checkpoint)."""
    from safetensors import safe_open

    with safe_open(str(path), "np") as f:
        meta = f.metadata() or {}
    return json.loads(meta["experience"]) if "experience" in meta else None


def check_out(out: Path, resume: bool) -> bool:
    """Whether to resume from ``out``; ValueError for an --out/--resume combination that would lose
    or misread work.

    ``--resume`` on a folder with no checkpoint at all (missing, empty, or a run stopped before its
    first checkpoint) starts fresh and returns False, so a service restarted with the same command
    line (docker compose's ``restart: unless-stopped``) starts once and resumes from then on. Part
    of a checkpoint is still an error: starting over would overwrite what is left of it. Either way
    the journal in ``out`` (a run killed before its first checkpoint has only that) is replayed by
    the TrainerNode; without ``--resume`` a journal with records in it is refused like a checkpoint.
    """
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out} is a file, not a folder")
    has = (out / STATE_FILE).exists()
    present = [f for f in CHECKPOINT_FILES if (out / f).is_file()]
    if resume and not present:
        return False
    if resume and not has:
        if _journal_generation(out) == 0:  # the first checkpoint was cut short: its journal has it all
            logging.getLogger("agv.trainer").warning(
                "--resume: %s holds an incomplete first checkpoint (%s missing: killed while writing it?); "
                "starting from its journal", out, STATE_FILE)
            return False
        raise ValueError(f"--resume: {out} holds no checkpoint ({STATE_FILE} missing)")
    missing = [f for f in CHECKPOINT_FILES if not (out / f).is_file()]
    if resume and missing:
        raise ValueError(f"--resume: {out} holds no complete checkpoint ({', '.join(missing)} missing)")
    if not resume and has:
        raise ValueError(f"{out} already holds a checkpoint: pass --resume to go on, or another --out")
    if not resume and _journal_has_records(out):
        raise ValueError(f"{out} holds a journal of experience (a run that stopped before its first "
                         "checkpoint): pass --resume to go on, or another --out")
    return resume


def _journal_generation(out: Path) -> int | None:
    from services.trainer.journal import JOURNAL_FILE, generation_of

    return generation_of(out / JOURNAL_FILE)


def _journal_has_records(out: Path) -> bool:
    from services.trainer.journal import HEADER, JOURNAL_FILE

    p = out / JOURNAL_FILE
    return p.is_file() and p.stat().st_size > HEADER.size

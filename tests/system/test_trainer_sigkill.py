"""Issue 16, deliverable 3: nothing is lost when the trainer is SIGKILLed.

Real processes: `agv actor --n 2` and `agv trainer --resume`, which is SIGKILLed a few seconds after
it first acknowledges (before any periodic checkpoint), resumed, SIGKILLed again at a random later
time (now with checkpoints every 2 s, so the kill may land around one), resumed, and stopped with
Ctrl-C once the actors are done. An independent subscriber in the test sees every batch the actors
publish (resends included). At the end every published transition is in the trainer's replay
exactly once (the multiset of transition digests), and the trainer's per-actor counts agree.
"""

from __future__ import annotations

import hashlib
import json
import os
import random
import re
import signal
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from common import codec
from common.keys import Keys
from common.messages import ExperienceAck, ExperienceBatch
from common.transport import QoS, Subscriber, ZenohOptions, open_session
from tests.conftest import child_env

pytestmark = pytest.mark.slow

# the scale by hand: AGV_SIGKILL_SCALE="30,10,40,12000,64,256,20" = first kill 30 s after the
# first ack, the second 10..40 s after the restart, 12000 steps per actor, 64 per batch, the default
# outbox, checkpoints every 20 s after the first restart
_SCALE = [float(x) for x in os.environ.get("AGV_SIGKILL_SCALE", "5,1,6,1600,32,8,2").split(",")]
KILL_1, KILL_2_MIN, KILL_2_MAX = _SCALE[:3]
STEPS, PER_BATCH, OUTBOX, CHECKPOINT_EVERY = (str(int(x)) for x in _SCALE[3:7])


def _digests(obs, act, rew, next_obs, term, trunc) -> list[bytes]:
    """One digest per transition, from exactly what the replay stores."""
    rows = []
    for i in range(len(rew)):
        h = hashlib.blake2b(digest_size=16)
        for a in (obs[i], act[i], rew[i:i + 1], next_obs[i]):
            h.update(np.ascontiguousarray(a, np.float32).tobytes())
        h.update(bytes([int(term[i]), int(trunc[i])]))
        rows.append(h.digest())
    return rows


class Witness:
    """What the actors published, counted apart from the trainer: (actor, stream, seq) -> digests."""

    def __init__(self, session, keys: Keys) -> None:
        self.lock = threading.Lock()
        self.batches: dict[tuple[str, int, int], list[bytes]] = {}
        self.puts = 0
        self.mismatched = 0   # a resend that differs from the first copy
        self.trainers: dict[str, float] = {}  # trainer session -> when its first ack came
        self.durable: dict[tuple[str, int], int] = {}  # (actor, stream) -> highest seq acknowledged
        ack_key = keys.experience_ack("oddpg")
        self._subs = [
            Subscriber(session, keys.experience_all("oddpg"), None, self._on_raw, QoS.EXPERIENCE, raw=True),
            Subscriber(session, ack_key, ExperienceAck, self._on_ack, QoS.COMMAND),
        ]
        self._ack_key = ack_key

    def _on_raw(self, payload: bytes, key: str) -> None:
        if key == self._ack_key:
            return
        b = codec.decode(payload, ExperienceBatch)
        d = _digests(b.obs, b.act, b.rew, b.next_obs, b.terminated, b.truncated)
        with self.lock:
            self.puts += 1
            first = self.batches.setdefault((b.actor, b.stream, b.seq), d)
            self.mismatched += first != d

    def _on_ack(self, msg: ExperienceAck, key: str) -> None:
        with self.lock:
            self.trainers.setdefault(msg.trainer, time.monotonic())
            k = (msg.actor, msg.stream)
            self.durable[k] = max(self.durable.get(k, -1), msg.durable)

    def unique(self) -> int:
        with self.lock:
            return len(self.batches)

    def unacknowledged(self) -> int:
        """Batches published that no trainer has acknowledged yet (what a kill now puts at risk)."""
        with self.lock:
            return sum(1 for (a, st, seq) in self.batches if seq > self.durable.get((a, st), -1))

    def close(self) -> None:
        for s in self._subs:
            s.close()


def _wait(pred, timeout: float, what: str) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.05)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def test_trainer_sigkilled_twice_loses_nothing_and_takes_each_batch_once(tmp_path: Path, rendezvous, ns):
    keys = Keys(ns=ns)
    out = tmp_path / "run"
    env = child_env(rendezvous)
    session = open_session(ZenohOptions(listen=(rendezvous,)))  # the test is the rendezvous
    witness = Witness(session, keys)
    trainer_cmd = [sys.executable, "-m", "services.cli", "trainer", "--ns", ns, "--out", str(out), "--resume",
                   "--hidden", "32,32", "--buffer-size", "100000", "--warmup", "64", "--batch-size", "32",
                   "--log-every", "2", "--log-level", "INFO"]
    # small batches and a small outbox: a dead trainer soon has the actors waiting, not dropping
    actors = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "actor", "--n", "2", "--ns", ns, "--hidden", "32,32",
         "--steps-per-batch", PER_BATCH, "--max-steps", STEPS, "--outbox", OUTBOX, "--resend-after", "2",
         "--drain-timeout", "120", "--wait-trainer", "60"],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    actor_err: list[str] = []
    threading.Thread(target=lambda: actor_err.extend(actors.stderr), daemon=True).start()
    procs: list[subprocess.Popen] = [actors]
    logs: list[Path] = []

    def start_trainer(extra: list[str]) -> tuple[subprocess.Popen, str]:
        seen = set(witness.trainers)
        log = tmp_path / f"trainer{len(logs)}.log"
        logs.append(log)
        p = subprocess.Popen(trainer_cmd + extra, env=env, stdout=subprocess.DEVNULL, stderr=open(log, "w"))
        procs.append(p)
        _wait(lambda: set(witness.trainers) - seen or p.poll() is not None, 300, "the trainer's first ack")
        assert p.poll() is None, log.read_text()
        return p, (set(witness.trainers) - seen).pop()

    figures = {}
    try:
        t1, _ = start_trainer(["--checkpoint-every", "600"])
        total = 2 * int(STEPS) // int(PER_BATCH)  # batches the two actors will make

        def until(seconds: float, fraction: float) -> None:
            """Whichever comes first: ``seconds`` pass, or the actors publish ``fraction`` of their
            batches (a fast machine would otherwise finish before the kill)."""
            end = time.monotonic() + seconds
            while time.monotonic() < end and witness.unique() < fraction * total:
                time.sleep(0.02)

        until(KILL_1, 0.3)  # before any periodic checkpoint
        t1.send_signal(signal.SIGKILL)
        t1.wait(10)
        figures["published_at_kill_1"] = witness.unique()
        figures["unacknowledged_at_kill_1"] = witness.unacknowledged()
        t2, _ = start_trainer(["--checkpoint-every", CHECKPOINT_EVERY])
        figures["kill_2_after_s"] = k2 = round(random.uniform(KILL_2_MIN, KILL_2_MAX), 2)
        until(k2, random.uniform(0.5, 0.85))  # now the kill may land on or around a checkpoint
        t2.send_signal(signal.SIGKILL)
        t2.wait(10)
        figures["published_at_kill_2"] = witness.unique()
        figures["unacknowledged_at_kill_2"] = witness.unacknowledged()
        assert actors.poll() is None, "the actors finished before the second kill: give them more steps"
        t3, _ = start_trainer(["--checkpoint-every", CHECKPOINT_EVERY])
        actors.wait(timeout=240 + int(STEPS) / 10)
        time.sleep(0.5)
        t3.send_signal(signal.SIGINT)
        t3.wait(60)
        assert t3.returncode == 0, logs[-1].read_text()
        assert (t1.returncode, t2.returncode) == (-signal.SIGKILL, -signal.SIGKILL)
        assert actors.returncode == 0, "".join(actor_err)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(10)
        witness.close()
        session.close()

    err = "".join(actor_err)
    # each actor says how many batches it made and that none is left unacknowledged
    made = {a: int(n) for a, n in re.findall(r"(a[01]): \d+ steps .*?, (\d+) batches", err)}
    assert made.keys() == {"a0", "a1"}, err
    assert len(re.findall(r"a[01]: .* 0 not acknowledged", err)) == 2, err
    published: Counter[bytes] = Counter()
    per_actor: Counter[str] = Counter()
    per_actor_tr: Counter[str] = Counter()
    for (actor, _, _), d in witness.batches.items():
        published.update(d)
        per_actor[actor] += 1
        per_actor_tr[actor] += len(d)
    assert witness.mismatched == 0
    assert dict(per_actor) == made, (per_actor, made)  # the witness saw every batch each actor made

    from safetensors.numpy import load_file

    r = load_file(str(out / "replay.safetensors"))
    in_replay = Counter(_digests(r["obs"], r["act"], r["rew"], r["next_obs"], r["terminated"].astype(np.uint8),
                                 r["truncated"].astype(np.uint8)))
    missing, twice = published - in_replay, in_replay - published
    state = json.loads((out / "trainer.json").read_text())
    figures.update(published_batches=len(witness.batches), published_transitions=sum(published.values()),
                   puts_seen=witness.puts, replay_transitions=sum(in_replay.values()),
                   missing=sum(missing.values()), extra=sum(twice.values()),
                   trainer_batches={a: t["batches"] for a, t in state["actors"].items()},
                   trainer_lost=state["lost"], trainer_received=state["received"],
                   trainer_duplicates=state["delivery"]["duplicates"])
    print("\nSIGKILL figures:", json.dumps(figures), file=sys.stderr)
    (tmp_path.parent / "trainer_sigkill_figures.json").write_text(json.dumps(figures))
    assert not missing and not twice, figures  # every published transition in the replay exactly once
    assert {a: t["batches"] for a, t in state["actors"].items()} == made
    assert {a: t["transitions"] for a, t in state["actors"].items()} == dict(per_actor_tr)
    assert state["received"] == sum(published.values()) and sum(state["lost"].values()) == 0
    assert os.path.getsize(out / "journal.bin") > 0

"""The distributed training service over real zenoh on loopback: `agv actor` processes stream to an
in-process TrainerNode; seq gaps and junk payloads are counted; checkpoints resume; bad CLI exits 2."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from common.messages import EpisodeSummary, ExperienceBatch, PolicyWeights
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session
from services.trainer.node import TrainerNode
from services.trainer.service import TrainerConfig, TrainerCore, check_out, env_spaces
from tests.conftest import child_env, run_side_by_side

LOW, HIGH = np.array([0.0, -1.0], np.float32), np.array([0.5, 1.0], np.float32)
SMALL = dict(algo="oddpg", batch_size=32, warmup=64, utd=0.5, publish_every=5, checkpoint_every=0.0,
             log_every=0.5, updates_per_turn=8, algo_kw={"hidden": (32, 32)})


def small_core(**kw) -> TrainerCore:
    return TrainerCore(TrainerConfig(**{**SMALL, **kw}), 124, LOW, HIGH)


def batch(actor: str, seq: int, n: int = 16, obs_dim: int = 124, version: int = 0, seed: int = 0) -> ExperienceBatch:
    rng = np.random.default_rng(seed + seq)
    return ExperienceBatch(
        actor=actor, algo="oddpg", seq=seq, policy_version=version,
        obs=rng.uniform(-1, 1, (n, obs_dim)).astype(np.float32),
        act=rng.uniform(LOW, HIGH, (n, 2)).astype(np.float32),
        rew=rng.normal(size=n).astype(np.float32),
        next_obs=rng.uniform(-1, 1, (n, obs_dim)).astype(np.float32),
        terminated=(rng.random(n) < 0.1).astype(np.uint8), truncated=np.zeros(n, np.uint8))


def wait_until(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return pred()


@pytest.fixture
def trainer(rendezvous, keys):
    """A TrainerNode listening at the rendezvous, its loop on its own thread."""
    made: list[tuple[TrainerNode, threading.Thread]] = []

    def make(core: TrainerCore, out: Path | None = None) -> TrainerNode:
        node = TrainerNode(core, ZenohOptions(listen=(rendezvous,)), keys, out)
        t = threading.Thread(target=node.run, daemon=True)
        t.start()
        made.append((node, t))
        return node

    yield make
    for node, t in made:
        node.stop()
        t.join(10)
        node.close()


class RecordingCore(TrainerCore):
    """The trainer's own view of every batch it took: (actor, seq, policy_version, n)."""

    def __init__(self, *a, **kw) -> None:
        super().__init__(*a, **kw)
        self.seen: list[tuple[str, int, int, int]] = []

    def take(self, msg: ExperienceBatch) -> str:
        kind = super().take(msg)
        if kind != "duplicate":
            self.seen.append((msg.actor, msg.seq, msg.policy_version, len(msg.rew)))
        return kind

    def of(self, actor: str) -> list[tuple[str, int, int, int]]:
        return [r for r in list(self.seen) if r[0] == actor]


def test_two_actor_processes_stream_to_the_trainer(trainer, rendezvous, keys):
    core = RecordingCore(TrainerConfig(**SMALL), *env_spaces("open8x8"))
    node = trainer(core)
    proc = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "actor", "--algo", "oddpg", "--n", "2", "--ns", keys.ns,
         "--hidden", "32,32", "--steps-per-batch", "32", "--steps-per-version", "64"],
        env=child_env(rendezvous), stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        # both actors act with weights the trainer published after updating (versions rise)
        ok = wait_until(lambda: all(len(core.of(a)) >= 3 and core.of(a)[-1][2] >= 3 for a in ("a0", "a1")), 150)
        assert ok, f"actors did not stream with new weights: {core.stats()}"
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C: the parent stops both children cleanly
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    # each actor's last log line says how many steps it published; every one reached the learner
    sent = {m[0]: int(m[1]) for m in re.findall(r"(a[01]): (\d+) steps", err)}
    assert sent.keys() == {"a0", "a1"}, err
    assert wait_until(lambda: all(core.actors[a].transitions == sent[a] for a in sent), 10), (sent, core.stats())
    st = core.stats()
    assert st["lost_batches"] == 0 and node.rejected() == 0 and st["bad_batches"] == 0
    assert st["updates"] > 0 and st["version"] >= 3
    for a in ("a0", "a1"):
        recs = core.of(a)
        assert [r[1] for r in recs] == list(range(len(recs)))  # contiguous seq from 0, in order
        versions = [r[2] for r in recs]
        assert versions == sorted(versions) and versions[-1] > versions[0]


def test_seq_gaps_counted_and_junk_rejected(trainer, rendezvous, keys):
    core = small_core()
    node = trainer(core)
    s = open_session(ZenohOptions(connect=(rendezvous,)))
    weights: list[int] = []
    wsub = Subscriber(s, keys.policy("oddpg"), PolicyWeights, lambda m, k: weights.append(m.version), QoS.SENSOR,
                      fetch_latest=True)
    pub = Publisher(s, keys.experience("oddpg", "h0"), ExperienceBatch, QoS.EXPERIENCE)
    assert pub.wait_matched(5)
    for seq in (0, 1, 3, 4):  # seq 2 never sent
        pub.put(batch("h0", seq))
    s.put(keys.experience("oddpg", "h0"), b"\x00not a message")  # undecodable: rejected by the Subscriber
    pub.put(batch("h0", 5, obs_dim=10))  # decodes, but the wrong width: dropped by the core
    pub.put(batch("h0", 6))
    pub.put(batch("h0", 3))  # a duplicate: taken once
    assert wait_until(lambda: core.actors["h0"].batches == 5 and node.rejected() == 1
                      and core.stats()["duplicate_batches"] == 1, 10), core.stats()
    assert core.stats()["lost_batches"] == 1  # seq 2 (seq 5 came: it is counted as bad, not as lost)
    assert core.bad_batches == 1
    assert len(core.learner.replay) == 5 * 16
    # it keeps working: updates by the update-to-data ratio, new weights published
    assert wait_until(lambda: core.learner.updates == int(5 * 16 * 0.5), 20), core.stats()
    assert wait_until(lambda: weights and max(weights) >= 2, 10), weights
    wsub.close()
    pub.close()
    s.close()


def test_checkpoint_then_resume_restores_replay_updates_version(tmp_path):
    a = small_core()
    for seq in range(6):
        a.add_experience(batch("a0", seq, n=32))
    a.add_experience(batch("a1", 3, n=32))
    for i, outcome in enumerate(("reached", "collision", "reached")):
        a.add_episode(EpisodeSummary(actor="a0", algo="oddpg", episode=i, ret=1.0, length=10, outcome=outcome))
    while a.train_turn():
        pass
    a.weights()
    a.weights()
    a.checkpoint(tmp_path)
    b = small_core(seed=7)  # different initial networks: everything must come from the files
    r = b.resume(tmp_path)
    assert r == {"updates": a.learner.updates, "version": 2, "replay": 7 * 32}
    assert (b.learner.updates, b.learner.version, b.credit) == (a.learner.updates, 2, a.credit)
    for k, v in a.learner.replay.state_arrays().items():
        np.testing.assert_array_equal(b.learner.replay.state_arrays()[k], v)
    for k, v in a.parts.rule.ddpg.state_tensors(True).items():
        assert torch.equal(b.parts.rule.ddpg.state_tensors(True)[k], v), k
    sa, sb = a.parts.rule.ddpg.critic_opt.state_dict()["state"], b.parts.rule.ddpg.critic_opt.state_dict()["state"]
    assert sa.keys() == sb.keys() and all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa)
    assert b.actors["a0"].batches == 6 and b.stats()["lost_batches"] == a.stats()["lost_batches"]
    assert b.streams.to_json() == a.streams.to_json()
    assert not b.add_experience(batch("a0", 5, n=32))  # the seq table came back: a resent batch is a duplicate
    assert b.success_rate() == pytest.approx(2 / 3) and b.actors["a0"].outcomes == {"reached": 2, "collision": 1}
    # and it goes on: more data, more updates, the next version
    b.add_experience(batch("a0", 100, n=32))
    assert b.train_turn() > 0
    assert b.weights().version == 3
    meta = json.loads((tmp_path / "trainer.json").read_text())
    assert meta["updates"] == a.learner.updates


def test_owed_updates_are_capped_and_max_updates_stops():
    core = small_core(max_owed=10, updates_per_turn=4, max_updates=0)
    for seq in range(5):
        core.add_experience(batch("a0", seq))  # 80 transitions * 0.5 = 40 earned, 10 kept
    assert core.stats()["owed_updates"] == 10 and core.stats()["forgiven_updates"] == 30
    assert [core.train_turn() for _ in range(4)] == [4, 4, 2, 0]
    capped = small_core(max_updates=6, updates_per_turn=4)
    for seq in range(5):
        capped.add_experience(batch("a0", seq))
    assert [capped.train_turn() for _ in range(3)] == [4, 2, 0] and capped.done


def test_resume_refuses_what_is_not_its_checkpoint(tmp_path):
    assert check_out(tmp_path / "none", resume=True) is False  # nothing to resume: start fresh
    assert check_out(tmp_path, resume=True) is False
    (tmp_path / "log.jsonl").write_text("{}\n")  # a run stopped before its first checkpoint
    assert check_out(tmp_path, resume=True) is False
    (tmp_path / "replay.safetensors").write_bytes(b"")  # part of a checkpoint: never overwritten
    with pytest.raises(ValueError, match="holds no checkpoint"):
        check_out(tmp_path, resume=True)
    small_core().checkpoint(tmp_path)
    assert check_out(tmp_path, resume=True) is True
    with pytest.raises(ValueError, match="already holds a checkpoint"):
        check_out(tmp_path, resume=False)
    with pytest.raises(ValueError, match="checkpoint is oddpg"):
        TrainerCore(TrainerConfig(**{**SMALL, "algo": "dqn"}), 124, LOW, HIGH).resume(tmp_path)
    with pytest.raises(ValueError, match="does not load"):
        small_core(algo_kw={"hidden": (16,)}).resume(tmp_path)
    (tmp_path / "trainer.json").write_text("{not json")
    with pytest.raises(ValueError, match="not a trainer checkpoint"):
        small_core().resume(tmp_path)


BAD_ARGUMENTS = [
    (("trainer", "--algo", "sac"), "--algo"),
    (("trainer", "--utd", "0"), "--utd"),
    (("trainer", "--world", "nowhere"), "no such world"),
    (("actor", "--n", "0"), "--n"),
    (("actor", "--hidden", "32,x"), "--hidden"),
    (("actor", "--prefix", "a/b"), "actor name"),
]


@pytest.fixture(scope="module")
def bad_argument_runs() -> dict:
    """Every bad command line's `agv` process, all started at once (each is mostly start-up)."""
    return run_side_by_side({args: [sys.executable, "-m", "services.cli", *args] for args, _ in BAD_ARGUMENTS})


@pytest.mark.parametrize("args, words", BAD_ARGUMENTS)
def test_cli_bad_arguments_exit_2_with_one_line(bad_argument_runs, args, words):
    r = bad_argument_runs[args]
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and words in lines[0], r.stderr


def test_cli_bad_out_and_resume_exit_2(tmp_path, rendezvous, ns):
    f = tmp_path / "file"
    f.write_text("x")
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "trainer.json").write_text("{}")
    other = tmp_path / "other"
    small_core().checkpoint(other)  # complete, but for other networks: found out after loading
    trainer = [sys.executable, "-m", "services.cli", "trainer", "--ns", ns]
    runs = run_side_by_side({"file": trainer + ["--out", str(f)],
                             "broken": trainer + ["--resume", "--out", str(broken)],
                             "other": trainer + ["--resume", "--out", str(other), "--hidden", "64"]},
                            env=child_env(rendezvous))
    r = runs["file"]
    assert r.returncode == 2 and "is a file" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = runs["broken"]
    assert r.returncode == 2 and "missing" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    r = runs["other"]
    errors = [ln for ln in r.stderr.splitlines() if ln.startswith("error:")]
    assert r.returncode == 2 and "Traceback" not in r.stderr and len(errors) == 1 and "does not load" in errors[0]


def test_cli_trainer_checkpoints_on_sigint_and_resumes(tmp_path, rendezvous, ns):
    out = tmp_path / "run"
    args = [sys.executable, "-m", "services.cli", "trainer", "--ns", ns, "--out", str(out), "--hidden", "32",
            "--checkpoint-every", "0"]

    def run_and_interrupt(extra: list[str], runs: int) -> str:
        p = subprocess.Popen(args + extra, env=child_env(rendezvous), stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
        log = out / "log.jsonl"
        started = wait_until(lambda: log.exists() and log.read_text().count('"config"') == runs, 150)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=30)
        assert started and p.returncode == 0 and "Traceback" not in err, err
        return err

    err = run_and_interrupt(["--resume"], 1)  # as compose starts it: --resume, and no checkpoint yet
    assert "no checkpoint in" in err and "starting fresh" in err and "resumed" not in err
    assert all((out / f).is_file() for f in ("weights.safetensors", "learner.safetensors", "replay.safetensors"))
    assert json.loads((out / "trainer.json").read_text())["version"] == 1  # the initial weights went out
    err = run_and_interrupt(["--resume"], 2)
    assert "resumed" in err and "policy v1" in err and "starting fresh" not in err
    assert json.loads((out / "trainer.json").read_text())["version"] == 2

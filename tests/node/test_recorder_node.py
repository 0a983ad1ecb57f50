"""`agv record` and `agv replay` as real processes over real zenoh on loopback."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh
from mcap.reader import make_reader

from common import codec
from common import messages as m
from common.keys import in_namespace, replay_namespace
from common.transport import ZenohOptions, open_session
from services.recorder import core
from tests.conftest import child_env

AGV = [sys.executable, "-m", "services.cli"]


def wait_matching(pubs, timeout: float = 10.0) -> None:
    deadline = time.monotonic() + timeout
    while not all(p.matching_status.matching for p in pubs):
        assert time.monotonic() < deadline, "the recorder's subscriber never showed up"
        time.sleep(0.05)


def traffic(keys) -> list[tuple[str, m.Message]]:
    out: list[tuple[str, m.Message]] = []
    for i in range(20):
        t = 0.1 * i
        out.append((keys.odom, m.Odometry(t, 0.01 * i, 0.0, 0.0, 0.1, 0.0)))
        out.append((keys.laser_scan, m.LaserScan(t, i, -1.5, 1.5, 0.5, 0.1, 10.0, np.full(7, i, "<f4"))))
        out.append((keys.cmd_vel, m.Twist(t, 0.2, 0.0, i)))
    out.append((keys.map, m.OccupancyGrid(0.0, 0.05, 0.0, 0.0, 4, 2, np.zeros((2, 4), "<i1"))))
    out.append((keys.goal, m.Goal(2.0, "g1", 1.0, 1.0)))
    out.append((keys.waypoints, m.Path(2.0, "g1", "astar", "ok", np.zeros((3, 2), "<f4"))))
    return out


def test_record_then_replay(rendezvous, keys, tmp_path):
    out = tmp_path / "rec.mcap"
    session = open_session(ZenohOptions(listen=(rendezvous,)))
    try:
        rec = subprocess.Popen([*AGV, "record", "--out", str(out), "--ns", keys.ns],
                               env=child_env(rendezvous), stderr=subprocess.PIPE, text=True)
        sent = traffic(keys)
        pubs = {k: session.declare_publisher(k, reliability=zenoh.Reliability.RELIABLE,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
                for k in dict.fromkeys(k for k, _ in sent)}
        wait_matching(pubs.values())
        malformed = [(keys.odom, b"\xc1 not msgpack"), (keys.cmd_vel, codec.encode(m.Goal(0.0, "x", 0.0, 0.0))),
                     (keys.laser_scan, b"")]
        for i, (k, msg) in enumerate(sent):
            pubs[k].put(codec.encode(msg))
            if i % 15 == 0 and malformed:
                k, junk = malformed.pop()
                pubs[k].put(junk)
        assert not malformed
        time.sleep(0.5)  # let the last samples cross the link before the stop
        rec.send_signal(signal.SIGINT)
        _, err = rec.communicate(timeout=15)
        assert rec.returncode == 0, err
    finally:
        session.close()
    summary = err.strip().splitlines()[-1]
    assert f"recorded {len(sent)} messages on 6 keys" in summary and "rejected 3" in summary, err

    back = core.read_recording(str(out))
    assert len(back) == len(sent)
    for key in pubs:  # per key: every valid message, in publish order
        assert [codec.decode_any(r.payload) for r in back if r.key == key] == [msg for k, msg in sent if k == key]
    assert all(b.log_time_ns >= a.log_time_ns for a, b in zip(back, back[1:], strict=False))
    odom = [r for r in back if r.key == keys.odom]
    assert odom[3].publish_time_ns == round(0.3 * 1e9)

    # replay it at 4x to a fresh subscriber: the same payloads arrive, per key in order
    got: list[tuple[str, bytes]] = []
    lock = threading.Lock()
    session = open_session(ZenohOptions(listen=(rendezvous,)))
    try:
        def on_sample(s: zenoh.Sample) -> None:
            with lock:
                got.append((str(s.key_expr), s.payload.to_bytes()))

        sub = session.declare_subscriber(keys.everything, on_sample)
        res = subprocess.run([*AGV, "replay", str(out), "--rate", "4", "--ns", keys.ns, "--wait", "10"],
                             env=child_env(rendezvous), capture_output=True, text=True, timeout=30)
        assert res.returncode == 0, res.stderr
        assert f"replayed {len(sent)} messages" in res.stderr
        deadline = time.monotonic() + 5
        while len(got) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.05)
        sub.undeclare()
    finally:
        session.close()
    for key in pubs:
        assert [p for k, p in got if k == key] == [r.payload for r in back if r.key == key]

    # --into: the same payloads under the replay namespace (the replay role's one namespace), none in ours
    into = replay_namespace(keys.ns)
    got.clear()
    session = open_session(ZenohOptions(listen=(rendezvous,)))
    try:
        subs = [session.declare_subscriber(f"{ns}/**", on_sample) for ns in (keys.ns, into)]
        res = subprocess.run([*AGV, "replay", str(out), "--rate", "50", "--ns", keys.ns, "--into", into, "--wait", "10"],
                             env=child_env(rendezvous), capture_output=True, text=True, timeout=30)
        assert res.returncode == 0, res.stderr
        deadline = time.monotonic() + 5
        while len(got) < len(sent) and time.monotonic() < deadline:
            time.sleep(0.05)
        for sub in subs:
            sub.undeclare()
    finally:
        session.close()
    assert sorted(got) == sorted((in_namespace(r.key, into), r.payload) for r in back)

    # --loop until SIGINT; meanwhile the replayed map answers queries like a latched topic
    session = open_session(ZenohOptions(listen=(rendezvous,)))
    got.clear()
    try:
        sub = session.declare_subscriber(keys.everything, on_sample)
        proc = subprocess.Popen([*AGV, "replay", str(out), "--rate", "8", "--loop", "--ns", keys.ns,
                                 "--keys", keys.map, "--keys", keys.goal, "--wait", "10"],
                                env=child_env(rendezvous), stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 15
        while sum(k == keys.map for k, _ in got) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert {k for k, _ in got} == {keys.map, keys.goal}  # --keys filters
        replies = [r.ok.payload.to_bytes() for r in session.get(keys.map, timeout=5.0) if r.ok is not None]
        assert replies == [codec.encode(dict(sent)[keys.map])]
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10)
        assert proc.returncode == 0, err
        sub.undeclare()
    finally:
        session.close()

    # the Foxglove export of the same recording
    fox = tmp_path / "fox.mcap"
    res = subprocess.run([*AGV, "export", str(out), "--foxglove", str(fox)], capture_output=True, text=True,
                         timeout=30)
    assert res.returncode == 0, res.stderr
    with open(fox, "rb") as f:
        stats = make_reader(f).get_summary()
    by_topic = {ch.topic: stats.statistics.channel_message_counts[cid] for cid, ch in stats.channels.items()}
    # the live view's topics (services/viewer/core.py)
    assert by_topic[f"/{keys.robot}/scan"] == 20 and by_topic["/tf"] == 20 and by_topic["/map"] == 1
    assert {stats.schemas[ch.schema_id].name for ch in stats.channels.values()} >= {
        "foxglove.LaserScan", "foxglove.Grid", "foxglove.PoseInFrame", "foxglove.FrameTransforms"}


def test_record_duration_finishes_the_file(rendezvous, keys, tmp_path):
    out = tmp_path / "short.mcap"
    res = subprocess.run([*AGV, "record", "--out", str(out), "--keys", keys.odom, "--duration", "0.3"],
                         env=child_env(rendezvous), capture_output=True, text=True, timeout=30)
    assert res.returncode == 0, res.stderr
    assert res.stderr.strip().splitlines()[-1] == "recorded 0 messages on 0 keys; rejected 0"
    assert core.read_recording(str(out)) == []


def test_replay_bad_file_exits_2(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"nope")
    for path in (str(junk), str(tmp_path / "missing.mcap")):
        res = subprocess.run([*AGV, "replay", path], capture_output=True, text=True, timeout=30)
        assert res.returncode == 2
        assert len(res.stderr.strip().splitlines()) == 1 and path in res.stderr
    res = subprocess.run([*AGV, "replay", str(junk), "--into", "a/b"], capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "--into" in res.stderr
    res = subprocess.run([*AGV, "export", str(junk), "--foxglove", str(tmp_path / "o.mcap")],
                         capture_output=True, text=True, timeout=30)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1
    res = subprocess.run([*AGV, "record", "--recover", str(junk), str(tmp_path / "o.mcap")],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and "not a readable MCAP" in res.stderr


# ---------------------------------------------------------------------------- SIGKILL, torn and corrupted files


def test_sigkilled_recorder_loses_at_most_a_second_and_recovers(rendezvous, keys, tmp_path):
    """Issue 16: a SIGKILL lost a whole 20 s recording and `agv replay` could not read the torn file."""
    torn, fixed = tmp_path / "torn.mcap", tmp_path / "fixed.mcap"
    session = open_session(ZenohOptions(listen=(rendezvous,)))
    sent: list[tuple[int, str, bytes]] = []  # (wall time ns at the put, key, payload)
    try:
        rec = subprocess.Popen([*AGV, "record", "--out", str(torn), "--ns", keys.ns],
                               env=child_env(rendezvous), stderr=subprocess.PIPE, text=True)
        pubs = {k: session.declare_publisher(k, reliability=zenoh.Reliability.RELIABLE,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
                for k in (keys.odom, keys.laser_scan)}
        wait_matching(pubs.values(), timeout=120.0)  # start-up under load can take long
        t0 = time.monotonic()
        i = 0
        while time.monotonic() - t0 < 3.0:  # a few seconds of 20 Hz odometry and 10 Hz scans
            msgs = [(keys.odom, m.Odometry(0.05 * i, 0.01 * i, 0.0, 0.0, 0.2, 0.0))]
            if i % 2 == 0:
                msgs.append((keys.laser_scan, m.LaserScan(0.05 * i, i, -1.5, 1.5, 0.01, 0.1, 10.0,
                                                          np.full(301, 1.0 + i % 7, "<f4"))))
            for k, msg in msgs:
                payload = codec.encode(msg)
                pubs[k].put(payload)
                sent.append((time.time_ns(), k, payload))
            i += 1
            time.sleep(0.05)
        rec.send_signal(signal.SIGKILL)
        t_kill = time.time_ns()
        rec.wait(10)
    finally:
        session.close()
    records, report = core.read_recording_report(str(torn))
    assert report.torn and not report.corrupt, report
    gap = (t_kill - records[-1].log_time_ns) / 1e9
    assert 0 <= gap <= 1.0, f"the last message recorded is {gap:.2f} s before the kill"
    got = {(r.key, r.payload) for r in records}
    early = [(k, p) for t, k, p in sent if t < t_kill - 1_000_000_000]
    assert early and all(x in got for x in early)  # everything older than a second survived

    # --recover writes a finished file with the same messages; replay reads the torn one with a warning
    res = subprocess.run([*AGV, "record", "--recover", str(torn), str(fixed)], capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert "is torn" in res.stderr and f"recovered {len(records)} messages on 2 keys" in res.stderr
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(records)
        assert [bytes(msg.data) for _, _, msg in reader.iter_messages(log_time_order=True)] == \
            [r.payload for r in records]
    res = subprocess.run([*AGV, "replay", str(torn), "--rate", "50", "--wait", "0", "--ns", keys.ns],
                         env=child_env(rendezvous), capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert "warning:" in res.stderr and "is torn" in res.stderr and f"replayed {len(records)} messages" in res.stderr


def test_corrupted_recording_warns_counts_and_exits_1(rendezvous, keys, tmp_path):
    """Issue 16: 2,000 flipped bytes replayed 159 of 465 messages with rc 0 and no warning."""
    src, bad = tmp_path / "good.mcap", tmp_path / "bad.mcap"
    t = [0.0]
    rec = core.McapRecorder(str(src), flush_period=0.5, clock=lambda: t[0])
    blob = np.random.default_rng(1).bytes(1 << 20)
    for i in range(465):  # 460 small messages, 5 large ones (policy weights, as a trainer sends)
        t[0] = 0.1 * i
        msg = (m.PolicyWeights("oddpg", i, "safetensors", blob) if i % 93 == 0
               else m.Odometry(0.1 * i, 0.01 * i, 0.0, 0.0, 0.2, 0.0))
        key = keys.policy("oddpg") if i % 93 == 0 else keys.odom
        rec.add(key, codec.encode(msg), 1_000_000_000 + 100_000_000 * i)
    rec.close()
    data = bytearray(src.read_bytes())
    for pos in np.random.default_rng(2).choice(np.arange(8, len(data) - 8), 2000, replace=False):
        data[pos] ^= 0xFF
    bad.write_bytes(bytes(data))
    _, report = core.read_recording_report(str(bad))
    assert 0 < report.messages < 465 and report.skipped_messages > 0

    env = child_env(rendezvous)
    runs = {
        "replay": [*AGV, "replay", str(bad), "--rate", "1000", "--wait", "0", "--ns", keys.ns],
        "partial": [*AGV, "replay", str(bad), "--rate", "1000", "--wait", "0", "--ns", keys.ns, "--allow-partial"],
        "export": [*AGV, "export", str(bad), "--foxglove", str(tmp_path / "fox.mcap")],
    }
    procs = {k: subprocess.Popen(v, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for k, v in runs.items()}  # at once: start-up is the slow part
    res = {k: (p.wait(180), p.stderr.read()) for k, p in procs.items()}
    warning = [w for w in report.warnings() if "is corrupted: skipped" in w][0]  # with the count
    for k, (rc, err) in res.items():
        assert rc == (0 if k == "partial" else 1), (k, err)
        assert warning in err and "Traceback" not in err, (k, err)
    assert f"replayed {report.messages} messages" in res["partial"][1]
    assert "--allow-partial" in res["replay"][1].strip().splitlines()[-1]

"""Recorder core: MCAP round trip of every message type, replay timing with an injected clock,
and key matching (the Foxglove export: tests/unit/test_viewer_core.py)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from mcap.reader import make_reader

from common import codec
from common import messages as m
from services.recorder import core


def one_of_each() -> list[tuple[str, m.Message]]:
    f4 = np.arange(6, dtype="<f4").reshape(3, 2)
    return [
        ("agv/r0/odom", m.Odometry(1.25, 0.5, -0.5, 0.3, 0.2, -0.1)),
        ("agv/r0/laser_scan", m.LaserScan(1.3, 7, -math.pi / 2, math.pi / 2, math.pi / 2, 0.1, 10.0,
                                          np.array([1.0, np.inf, 2.0], "<f4"))),
        ("agv/r0/cmd_vel", m.Twist(1.3, 0.4, 0.1, 7)),
        ("agv/map", m.OccupancyGrid(0.0, 0.05, -4.0, -4.0, 3, 2, np.array([[0, 100, -1], [0, 0, 100]], "<i1"))),
        ("agv/r0/goal", m.Goal(2.0, "g1", 3.0, 1.0)),
        ("agv/r0/waypoints", m.Path(2.1, "g1", "sac", "ok", f4)),
        ("agv/r0/replan", m.Replan(3.0, "g1", "blocked", 1.0, 1.0, np.array([[1.0, 2.0]], "<f4"))),
        ("agv/r0/nav_status", m.NavStatus(3.1, "g1", "driving", 1, 3, 2.5, "")),
        ("agv/experience/oddpg/a0", m.ExperienceBatch("a0", "oddpg", 4, 2, np.ones((2, 3), "<f4"),
                                                      np.ones((2, 2), "<f4"), np.ones(2, "<f4"),
                                                      np.ones((2, 3), "<f4"), np.zeros(2, "<u1"),
                                                      np.zeros(2, "<u1"))),
        ("agv/episodes/oddpg/a0", m.EpisodeSummary("a0", "oddpg", 3, 12.5, 200, "reached", 2)),
        ("agv/policy/oddpg", m.PolicyWeights("oddpg", 2, "safetensors", b"\x00\x01weights")),
        ("agv/r0/sim/reset", m.ResetRequest(5)),
        ("agv/experience/oddpg/ack", m.ExperienceAck("oddpg", "a0", 12345, 4, "trainer-1")),
        ("agv/r0/pose", m.PoseEstimate(1.5, 0.5, -0.25, 0.1, np.eye(3, dtype="<f4") * 0.01)),
    ]


def test_every_message_type_round_trips(tmp_path):
    path = tmp_path / "all.mcap"
    rec = core.McapRecorder(str(path))
    samples = one_of_each()
    assert {type(msg) for _, msg in samples} == set(m.ALL_MESSAGES)
    for i, (key, msg) in enumerate(samples):
        rec.add(key, codec.encode(msg), 1_000_000_000 + i)
    rec.close()
    back = core.read_recording(str(path))
    assert [r.key for r in back] == [k for k, _ in samples]
    for r, (_, msg) in zip(back, samples, strict=True):
        assert codec.decode_any(r.payload) == msg
        assert r.msg_type == msg.TYPE
        stamp = getattr(msg, "stamp", None)
        assert r.publish_time_ns == (round(stamp * 1e9) if stamp is not None else r.log_time_ns)
    # the file is complete: summary with statistics, one channel per key, one schema per type
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == len(samples)
    assert {c.topic for c in summary.channels.values()} == {k for k, _ in samples}
    assert all(c.message_encoding == "msgpack" for c in summary.channels.values())
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {msg.TYPE for _, msg in samples}
    odom = json.loads(schemas["Odometry"].data)
    assert schemas["Odometry"].encoding == "jsonschema" and set(odom["properties"]) >= {"x", "y", "theta"}


def test_invalid_payloads_are_counted_not_written(tmp_path):
    path = tmp_path / "bad.mcap"
    rec = core.McapRecorder(str(path))
    good = codec.encode(m.Odometry(0.1, 0, 0, 0, 0, 0))
    rec.add("agv/r0/odom", good, 1)
    for bad in (b"\xc1garbage", codec.encode(m.Twist(0.1, 0.0, 0.0)), b""):  # junk, wrong type, empty
        with pytest.raises(codec.DecodeError):
            rec.add("agv/r0/odom", bad, 2)
    with pytest.raises(codec.DecodeError):
        rec.add("other/thing", b"\x93\x01\x02\x03", 3)  # not a map, unknown key
    rec.close()
    assert rec.recorded == {"agv/r0/odom": 1}
    assert rec.rejected == {"agv/r0/odom": 3, "other/thing": 1}
    assert [r.payload for r in core.read_recording(str(path))] == [good]
    assert "rejected 4" in rec.summary_line()


def test_bad_files_raise_recording_error(tmp_path):
    with pytest.raises(core.RecordingError, match="no such file"):
        core.read_recording(str(tmp_path / "missing.mcap"))
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not mcap at all" * 10)
    with pytest.raises(core.RecordingError, match="not a readable MCAP"):
        core.read_recording(str(junk))
    # a file cut in the middle (a recorder killed with SIGKILL) is read up to the cut, and says so
    full = tmp_path / "full.mcap"
    rec = core.McapRecorder(str(full))
    for i in range(50):
        rec.add("agv/r0/odom", codec.encode(m.Odometry(float(i), 0, 0, 0, 0, 0)), i)
    rec.close()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(full.read_bytes()[:200])
    records, report = core.read_recording_report(str(cut))
    assert records == [] and report.torn and not report.corrupt and "is torn" in report.warnings()[0]


@pytest.mark.parametrize("pattern,key,ok", [
    ("agv/**", "agv/r0/odom", True), ("agv/**", "agv", True), ("agv/*/odom", "agv/r0/odom", True),
    ("agv/*/odom", "agv/r0/cmd_vel", False), ("agv/*", "agv/r0/odom", False), ("x/**", "agv/map", False),
    ("agv/**/a0", "agv/experience/oddpg/a0", True), ("agv/map", "agv/map", True),
])
def test_key_matching(pattern, key, ok):
    assert core.key_matches(pattern, key) is ok


def test_read_filters_keys(tmp_path):
    path = tmp_path / "f.mcap"
    rec = core.McapRecorder(str(path))
    for i, (key, msg) in enumerate(one_of_each()):
        rec.add(key, codec.encode(msg), i)
    rec.close()
    assert {r.key for r in core.read_recording(str(path), ["agv/r0/*"])} == {
        "agv/r0/odom", "agv/r0/laser_scan", "agv/r0/cmd_vel", "agv/r0/goal", "agv/r0/waypoints",
        "agv/r0/replan", "agv/r0/nav_status", "agv/r0/pose"}


class FakeClock:
    """Time moves only when the replayer sleeps (plus a fixed cost per publish)."""

    def __init__(self, publish_cost: float = 0.0) -> None:
        self.t = 100.0
        self.publish_cost = publish_cost
        self.sent: list[tuple[float, str]] = []

    def clock(self) -> float:
        return self.t

    def sleep(self, s: float) -> None:
        assert s > 0
        self.t += s

    def publish(self, rec: core.Recorded) -> None:
        self.sent.append((self.t, rec.key))
        self.t += self.publish_cost


def recs(times_s: list[float]) -> list[core.Recorded]:
    return [core.Recorded(f"k/{i}", "Odometry", b"", int(t * 1e9), 0) for i, t in enumerate(times_s)]


def test_replay_keeps_spacing_scaled_by_rate():
    fc = FakeClock()
    n = core.replay(recs([10.0, 10.5, 11.0, 13.0]), 2.0, fc.publish, clock=fc.clock, sleep=fc.sleep)
    assert n == 4
    assert [round(t - 100.0, 9) for t, _ in fc.sent] == [0.0, 0.25, 0.5, 1.5]
    assert [k for _, k in fc.sent] == ["k/0", "k/1", "k/2", "k/3"]


def test_replay_does_not_accumulate_delay():
    # each publish costs 0.1 s: messages are due against the pass start, so lateness never adds up
    fc = FakeClock(publish_cost=0.1)
    core.replay(recs([0.0, 1.0, 2.0, 3.0]), 1.0, fc.publish, clock=fc.clock, sleep=fc.sleep)
    assert [round(t - 100.0, 9) for t, _ in fc.sent] == [0.0, 1.0, 2.0, 3.0]
    fc = FakeClock(publish_cost=0.3)  # slower than the recording: catches up with no sleeps
    core.replay(recs([0.0, 0.1, 0.2]), 1.0, fc.publish, clock=fc.clock, sleep=fc.sleep)
    assert [round(t - 100.0, 9) for t, _ in fc.sent] == [0.0, 0.3, 0.6]


def test_replay_loops_and_stops():
    fc = FakeClock()
    core.replay(recs([0.0, 1.0]), 1.0, fc.publish, clock=fc.clock, sleep=fc.sleep, loops=3)
    assert [k for _, k in fc.sent] == ["k/0", "k/1"] * 3
    # the seam between passes keeps the recording's rhythm (one mean gap)
    assert [round(t - 100.0, 9) for t, _ in fc.sent] == [0.0, 1.0, 2.0, 3.0, 4.0, 5.0]
    # a recording with no spread (one message, or all at once) never loops faster than 10 Hz
    fc = FakeClock()
    core.replay(recs([5.0]), 1.0, fc.publish, clock=fc.clock, sleep=fc.sleep, loops=3)
    assert [round(t - 100.0, 9) for t, _ in fc.sent] == [0.0, 0.1, 0.2]
    fc = FakeClock()
    n = core.replay(recs([0.0, 1.0]), 1.0, fc.publish, clock=fc.clock, sleep=fc.sleep, loops=0,
                    should_stop=lambda: len(fc.sent) >= 5)
    assert n == 5
    with pytest.raises(ValueError):
        core.schedule([0, 1], 0.0)


# the Foxglove export is the live view's conversion: tests/unit/test_viewer_core.py


# ---------------------------------------------------------------------------- torn and corrupted files


class StepClock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


def odom_payload(i: int) -> bytes:
    return codec.encode(m.Odometry(0.05 * i, 0.01 * i, 0.0, 0.0, 0.2, 0.0))


def test_a_killed_recorder_loses_at_most_one_flush_period(tmp_path):
    path = tmp_path / "live.mcap"
    clock = StepClock()
    rec = core.McapRecorder(str(path), flush_period=0.5, clock=clock)
    for i in range(100):  # 20 Hz for 5 s, never closed: as a SIGKILL leaves it
        clock.t = 0.05 * i
        rec.add("agv/r0/odom", odom_payload(i), 1_000_000_000 + 50_000_000 * i)
        rec.add("agv/r0/cmd_vel", codec.encode(m.Twist(0.05 * i, 0.2, 0.0)), 1_000_000_000 + 50_000_000 * i)
    records, report = core.read_recording_report(str(path))  # the file as it is on disk now
    assert report.torn and not report.corrupt and rec.flushes >= 9
    last = max(r.log_time_ns for r in records)
    assert (1_000_000_000 + 50_000_000 * 99 - last) / 1e9 <= 0.5
    assert {r.key for r in records} == {"agv/r0/odom", "agv/r0/cmd_vel"}
    odom = [r.payload for r in records if r.key == "agv/r0/odom"]
    assert odom == [odom_payload(i) for i in range(len(odom))]  # a prefix, in order, nothing skipped
    # cut anywhere: what is whole reads, the rest is the torn tail
    data = path.read_bytes()
    for cut in (len(data) - 1, len(data) // 2, len(data) // 3 + 7, 9):
        (tmp_path / "cut.mcap").write_bytes(data[:cut])
        got, rep = core.read_recording_report(str(tmp_path / "cut.mcap"))
        assert rep.torn and not rep.corrupt and len(got) <= len(records)
        assert [r.payload for r in got] == [r.payload for r in records[:len(got)]]


def test_recover_writes_a_finished_file(tmp_path):
    path = tmp_path / "torn.mcap"
    clock = StepClock()
    rec = core.McapRecorder(str(path), flush_period=0.5, clock=clock)
    samples = one_of_each()
    for i, (key, msg) in enumerate(samples * 3):
        clock.t = 0.3 * i
        rec.add(key, codec.encode(msg), 2_000_000_000 + i)
    torn, report = core.read_recording_report(str(path))
    assert report.torn and len(torn) > len(samples)
    fixed = tmp_path / "fixed.mcap"
    report, out = core.recover(str(path), str(fixed))
    assert sum(out.recorded.values()) == len(torn) and not out.rejected
    back, rep2 = core.read_recording_report(str(fixed))
    assert rep2.finished and not rep2.torn and not rep2.corrupt and rep2.warnings() == []
    assert [(r.key, r.payload, r.log_time_ns, r.publish_time_ns) for r in back] == \
        [(r.key, r.payload, r.log_time_ns, r.publish_time_ns) for r in torn]
    with open(fixed, "rb") as f:  # and any MCAP tool reads it, summary and all
        reader = make_reader(f)
        assert reader.get_summary().statistics.message_count == len(torn)
        assert sum(1 for _ in reader.iter_messages()) == len(torn)


def test_corrupted_file_skips_bad_chunks_and_counts_them(tmp_path):
    path = tmp_path / "good.mcap"
    clock = StepClock()
    rec = core.McapRecorder(str(path), flush_period=0.5, clock=clock)
    n = 465
    for i in range(n):
        clock.t = 0.1 * i
        rec.add("agv/r0/odom", odom_payload(i), 1_000_000_000 + 100_000_000 * i)
    rec.close()
    good = {odom_payload(i) for i in range(n)}
    clean = path.read_bytes()
    bad = tmp_path / "bad.mcap"
    # 2,000 flipped bytes anywhere: nearly every chunk fails its CRC; what is read is genuine
    data = bytearray(clean)
    rng = np.random.default_rng(0)
    for pos in rng.choice(np.arange(8, len(data) - 8), 2000, replace=False):
        data[pos] ^= 0xFF
    bad.write_bytes(bytes(data))
    records, report = core.read_recording_report(str(bad))
    assert report.corrupt and report.bad_chunks > 0 and report.skipped_messages > 0
    assert report.messages + report.skipped_messages <= n
    assert all(r.payload in good for r in records)
    assert any("is corrupted: skipped" in w for w in report.warnings())
    # a few flipped bytes in the data section: the summary holds, so the count is exact
    data = bytearray(clean)
    data_end = clean.rindex(b"\x0f" + (4).to_bytes(8, "little"))
    for pos in rng.choice(np.arange(200, data_end), 12, replace=False):
        data[pos] ^= 0x5A
    bad.write_bytes(bytes(data))
    records, report = core.read_recording_report(str(bad))
    assert report.corrupt and report.exact and report.messages + report.skipped_messages == n
    assert 0 < len(records) < n and all(r.payload in good for r in records)
    assert f"skipped {report.skipped_messages} messages" in report.warnings()[0]
    # one flipped byte in the first chunk (which defines the channel): the rest keeps its key
    data = bytearray(clean)
    first_chunk = data.index(b"\x06", 8 + 50)
    data[first_chunk + 9 + 60] ^= 0x01
    bad.write_bytes(bytes(data))
    records, report = core.read_recording_report(str(bad))
    assert report.bad_chunks == 1 and 0 < report.skipped_messages < 20 and report.exact
    assert report.messages + report.skipped_messages == n and {r.key for r in records} == {"agv/r0/odom"}


def test_a_recorder_killed_before_any_message_leaves_an_empty_torn_recording(tmp_path):
    path = tmp_path / "early.mcap"
    core.McapRecorder(str(path))  # never closed
    records, report = core.read_recording_report(str(path))
    assert records == [] and report.torn and not report.corrupt

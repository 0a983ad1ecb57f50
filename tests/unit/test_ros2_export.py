"""`agv export --ros2 IN OUT`: a ROS 2 bag in one MCAP file, read back with rosbags' reader (the
AnyReader rosbag2 users script with), every message intact; the schemas are ros2msg with every
dependency, the messages cdr, the channels /scan /odom /map /plan /tf."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic

from common import codec
from common import messages as m
from services.recorder.core import McapRecorder, read_recording
from services.ros2 import core
from services.ros2.export import ExportError, export_ros2

AGV = [sys.executable, "-m", "services.cli"]
T0 = 1_700_000_000_000_000_000


def recording(path: Path, robots=("r0",)) -> dict[str, list[m.Message]]:
    """A recording as `agv record` writes it, and what went in per key."""
    rec = McapRecorder(str(path))
    sent: dict[str, list[m.Message]] = {}

    def add(key, msg, i):
        rec.add(key, codec.encode(msg), T0 + i * 50_000_000)
        sent.setdefault(key, []).append(msg)

    grid = np.zeros((4, 6), "<i1")
    grid[1, 2], grid[3, 5] = 100, -1
    add("agv/map", m.OccupancyGrid(0.0, 0.25, -1.0, -0.5, 6, 4, grid), 0)
    for i in range(12):
        t = 0.05 * i
        for robot in robots:
            add(f"agv/{robot}/odom", m.Odometry(t, 0.02 * i, -0.01 * i, 0.1 * i, 0.4, 0.1), i)
            if i % 2 == 0:
                ranges = np.linspace(0.5, 3.0, 9).astype("<f4")
                ranges[3] = np.inf
                add(f"agv/{robot}/laser_scan", m.LaserScan(t, i // 2, -math.pi / 2, math.pi / 2, math.pi / 8, 0.05,
                                                           10.0, ranges), i)
            add(f"agv/{robot}/cmd_vel", m.Twist(t, 0.4, 0.1, i // 2), i)  # not a bridged stream
    add("agv/r0/waypoints", m.Path(0.3, "g1", "astar", "ok", np.array([[0, 0], [1, 0], [1, 2]], "<f4")), 6)
    rec.close()
    return sent


def test_export_reads_back_with_rosbags_every_message_intact(tmp_path):
    from rosbags.highlevel import AnyReader

    src, dst = tmp_path / "run.mcap", tmp_path / "ros2.mcap"
    sent = recording(src)
    counts = export_ros2(read_recording(str(src)), str(dst))
    assert dict(counts) == {"/map": 1, "/odom": 12, "/tf": 12, "/scan": 6, "/plan": 1}

    with AnyReader([dst], default_typestore=core.typestore()) as reader:
        topics = {c.topic: c for c in reader.connections}
        assert {t: c.msgtype for t, c in topics.items()} == {
            "/map": "nav_msgs/msg/OccupancyGrid", "/odom": "nav_msgs/msg/Odometry", "/tf": "tf2_msgs/msg/TFMessage",
            "/scan": "sensor_msgs/msg/LaserScan", "/plan": "nav_msgs/msg/Path"}
        got: dict[str, list] = {}
        times: dict[str, list[int]] = {}
        for conn, t, raw in reader.messages():
            got.setdefault(conn.topic, []).append(reader.deserialize(raw, conn.msgtype))
            times.setdefault(conn.topic, []).append(t)
        assert topics["/map"].ext.offered_qos_profiles[0].durability.name == "TRANSIENT_LOCAL"
        assert topics["/scan"].ext.offered_qos_profiles[0].reliability.name == "BEST_EFFORT"

    odoms = sent["agv/r0/odom"]
    assert len(got["/odom"]) == len(odoms) == len(got["/tf"])
    for o, r, tf in zip(odoms, got["/odom"], got["/tf"]):
        assert r.header.stamp.sec + r.header.stamp.nanosec * 1e-9 == pytest.approx(o.stamp, abs=1e-9)
        assert (r.pose.pose.position.x, r.pose.pose.position.y) == (o.x, o.y)
        q = r.pose.pose.orientation
        assert 2 * math.atan2(q.z, q.w) == pytest.approx(o.theta)
        assert (r.twist.twist.linear.x, r.twist.twist.angular.z) == (o.v, o.w)
        assert (r.header.frame_id, r.child_frame_id) == ("odom", "base_link")
        assert (tf.transforms[1].transform.translation.x, tf.transforms[1].transform.translation.y) == (o.x, o.y)
    scans = sent["agv/r0/laser_scan"]
    assert len(got["/scan"]) == len(scans)
    for s, r in zip(scans, got["/scan"]):
        np.testing.assert_array_equal(r.ranges, s.ranges)
        assert (r.angle_min, r.angle_increment, r.range_max) == pytest.approx(
            (s.angle_min, s.angle_increment, s.range_max), rel=1e-7)
    [g] = got["/map"]
    grid = sent["agv/map"][0]
    assert (g.info.width, g.info.height, g.info.resolution) == (6, 4, 0.25)
    assert (g.info.origin.position.x, g.info.origin.position.y) == (-1.0, -0.5)
    np.testing.assert_array_equal(g.data.reshape(4, 6), grid.data)
    [p] = got["/plan"]
    assert [(q.pose.position.x, q.pose.position.y) for q in p.poses] == [(0, 0), (1, 0), (1, 2)]
    # log times are the recording's, in order
    assert times["/odom"] == sorted(times["/odom"]) and times["/odom"][0] == T0


def test_schemas_are_full_ros2msg_definitions_and_messages_cdr(tmp_path):
    """rosbag2's MCAP layout, checked with the mcap reader and a second decoder (mcap-ros2-support)
    that parses the schema text the file carries."""
    src, dst = tmp_path / "run.mcap", tmp_path / "ros2.mcap"
    recording(src)
    export_ros2(read_recording(str(src)), str(dst))
    with open(dst, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            assert (schema.encoding, ch.message_encoding) == ("ros2msg", "cdr")
            assert ch.metadata["topic_type_hash"] == core.type_hash(schema.name)
            assert "offered_qos_profiles" in ch.metadata
        decoded = 0
        for schema, channel, message in reader.iter_messages():
            msg = generate_dynamic(schema.name, schema.data.decode())[schema.name](message.data)
            if channel.topic == "/odom":
                assert msg.child_frame_id == "base_link"
            decoded += 1
        assert decoded == 32
    odom_schema = next(s for s in summary.schemas.values() if s.name == "nav_msgs/msg/Odometry").data.decode()
    assert "MSG: geometry_msgs/PoseWithCovariance" in odom_schema and "MSG: std_msgs/Header" in odom_schema


def test_several_robots_need_robot(tmp_path):
    src, dst = tmp_path / "run.mcap", tmp_path / "ros2.mcap"
    recording(src, robots=("r0", "r1"))
    records = read_recording(str(src))
    with pytest.raises(ExportError, match="r0, r1"):
        export_ros2(records, str(dst))
    assert export_ros2(records, str(dst), robot="r1")["/odom"] == 12
    r = subprocess.run(AGV + ["export", "--ros2", str(src), str(dst)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "--ros2-robot" in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    r = subprocess.run(AGV + ["export", "--ros2", str(src), str(dst), "--ros2-robot", "r1"], capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr


def test_cli(tmp_path):
    src, dst = tmp_path / "run.mcap", tmp_path / "ros2.mcap"
    recording(src)
    r = subprocess.run(AGV + ["export", "--ros2", str(src), str(dst)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "/scan" in r.stderr and dst.stat().st_size > 0
    for args in (["export", "--ros2", str(src)], ["export", str(src), str(dst)], ["export", str(src)],
                 ["export", "--ros2", str(src), str(src)], ["export", "--ros2", str(tmp_path / "none.mcap"), str(dst)]):
        r = subprocess.run(AGV + args, capture_output=True, text=True, timeout=120)
        assert r.returncode == 2, (args, r.stderr)
        assert len(r.stderr.strip().splitlines()) == 1 and r.stderr.startswith("error:"), r.stderr

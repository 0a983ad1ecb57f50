"""The ROS 2 bridge's conversions (services/ros2/core.py): every bridged message is encoded to CDR by
rosbags and decoded by mcap-ros2-support (its own CDR reader and .msg parser), field by field; the
inbound ones the other way round; the type hashes against published ROS 2 Jazzy values."""

import math

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic

from common import messages as m
from common.codec import DecodeError
from services.ros2 import core

# RIHS01 hashes as ROS 2 Jazzy's rosidl generates them. std_msgs/String is the example in rmw_zenoh's
# design document (docs/design.md @ 2feea92b); LaserScan and Twist read the same in published
# `ros2 topic info -v` outputs of Jazzy machines; the others are Jazzy values as published in
# ROS 2 client libraries' golden-hash tables.
JAZZY_HASHES = {
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    "sensor_msgs/msg/LaserScan": "RIHS01_64c191398013af96509d518dac71d5164f9382553fce5c1f8cca5be7924bd828",
    "nav_msgs/msg/Odometry": "RIHS01_3cc97dc7fb7502f8714462c526d369e35b603cfc34d946e3f2eda2766dfec6e0",
    "nav_msgs/msg/OccupancyGrid": "RIHS01_8d348150c12913a31ee0ec170fbf25089e4745d17035792a1ba94d6f0bc0cfc7",
    "nav_msgs/msg/Path": "RIHS01_1957a5bb3cee5da65c4e52e52b65a93df227efce4c20f8458b36e73066ca334b",
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    "rosgraph_msgs/msg/Clock": "RIHS01_692f7a66e93a3c83e71765d033b60349ba68023a8c689a79e48078bcb5c58564",
    "geometry_msgs/msg/Twist": "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a",
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
}


@pytest.mark.parametrize("ros_type,expected", sorted(JAZZY_HASHES.items()))
def test_type_hashes_are_rosidls(ros_type, expected):
    assert core.type_hash(ros_type) == expected


def test_every_bridged_type_has_a_pinned_hash():
    assert {t.ros_type for t in core.TOPICS} <= set(JAZZY_HASHES)


def decode(ros_type: str, data: bytes):
    """mcap-ros2-support's decoder, from the full definition text (what `agv export --ros2` writes)."""
    assert data[:4] == b"\x00\x01\x00\x00"  # CDR little endian encapsulation, as rmw_zenoh sends it
    return generate_dynamic(ros_type, core.msgdef(ros_type))[ros_type](data)


def encode(ros_type: str, value: dict) -> bytes:
    return serialize_dynamic(ros_type, core.msgdef(ros_type))[ros_type](value)


def time_of(t) -> float:
    return t.sec + t.nanosec * 1e-9


def check_header(h, stamp: float, frame: str):
    assert h.frame_id == frame
    assert time_of(h.stamp) == pytest.approx(stamp, abs=1e-9)
    assert 0 <= h.stamp.nanosec < 1_000_000_000


def yaw(q) -> float:
    assert q.x == 0.0 and q.y == 0.0
    return 2 * math.atan2(q.z, q.w)


def test_laser_scan():
    ranges = np.array([1.0, np.inf, 2.5, np.nan, 9.99], np.float32)
    scan = m.LaserScan(12.34, 7, -math.pi / 2, math.pi / 2, math.pi / 4, 0.05, 10.0, ranges)
    [(topic, data)] = core.BridgeCore().from_stack("laser_scan", scan)
    assert topic is core.SCAN
    r = decode(topic.ros_type, data)
    check_header(r.header, 12.34, "base_link")
    assert r.angle_min == pytest.approx(-math.pi / 2, rel=1e-7) and r.angle_max == pytest.approx(math.pi / 2, rel=1e-7)
    assert r.angle_increment == pytest.approx(math.pi / 4, rel=1e-7)
    assert (r.range_min, r.range_max) == (pytest.approx(0.05), 10.0)
    assert r.time_increment == 0.0 and r.scan_time == pytest.approx(0.1)
    np.testing.assert_array_equal(np.asarray(r.ranges, np.float32), ranges)  # inf and NaN kept
    assert len(r.intensities) == 0


def test_odometry_tf_and_clock():
    odom = m.Odometry(3.25, 1.5, -2.0, 2.5, 0.4, -0.3)
    out = dict(core.BridgeCore().from_stack("odom", odom))
    assert set(out) == {core.ODOM, core.TF, core.CLOCK}
    o = decode(core.ODOM.ros_type, out[core.ODOM])
    check_header(o.header, 3.25, "odom")
    assert o.child_frame_id == "base_link"
    p = o.pose.pose
    assert (p.position.x, p.position.y, p.position.z) == (1.5, -2.0, 0.0)
    assert yaw(p.orientation) == pytest.approx(2.5)
    assert (o.twist.twist.linear.x, o.twist.twist.angular.z) == (0.4, -0.3)
    assert (o.twist.twist.linear.y, o.twist.twist.angular.x) == (0.0, 0.0)
    assert list(o.pose.covariance) == [0.0] * 36 and list(o.twist.covariance) == [0.0] * 36

    tf = decode(core.TF.ros_type, out[core.TF])
    assert [(t.header.frame_id, t.child_frame_id) for t in tf.transforms] == [("map", "odom"), ("odom", "base_link")]
    ident, base = tf.transforms
    check_header(ident.header, 3.25, "map")
    assert (ident.transform.translation.x, ident.transform.translation.y, ident.transform.rotation.w) == (0, 0, 1)
    assert (base.transform.translation.x, base.transform.translation.y) == (1.5, -2.0)
    assert yaw(base.transform.rotation) == pytest.approx(2.5)

    c = decode(core.CLOCK.ros_type, out[core.CLOCK])
    assert time_of(c.clock) == pytest.approx(3.25)


def test_occupancy_grid():
    data = np.array([[0, 100, -1], [0, 0, 100]], np.int8)  # row 0 = lowest y, as ROS
    grid = m.OccupancyGrid(0.5, 0.05, -4.0, -2.0, 3, 2, data)
    [(topic, raw)] = core.BridgeCore().from_stack("map", grid)
    g = decode(topic.ros_type, raw)
    check_header(g.header, 0.5, "map")
    assert time_of(g.info.map_load_time) == pytest.approx(0.5)
    assert (g.info.resolution, g.info.width, g.info.height) == (pytest.approx(0.05), 3, 2)
    assert (g.info.origin.position.x, g.info.origin.position.y, g.info.origin.orientation.w) == (-4.0, -2.0, 1.0)
    assert list(g.data) == [0, 100, -1, 0, 0, 100]


def test_path():
    pts = np.array([[0, 0], [1, 0], [1, 1], [1, 1]], np.float32)
    plan = m.Path(4.0, "g1", "astar", "ok", pts)
    [(topic, raw)] = core.BridgeCore().from_stack("waypoints", plan)
    p = decode(topic.ros_type, raw)
    check_header(p.header, 4.0, "map")
    assert [(q.pose.position.x, q.pose.position.y) for q in p.poses] == [(0, 0), (1, 0), (1, 1), (1, 1)]
    assert [yaw(q.pose.orientation) for q in p.poses] == pytest.approx([0, math.pi / 2, math.pi / 2, math.pi / 2])
    for q in p.poses:
        check_header(q.header, 4.0, "map")


def test_empty_path_and_unbridged_messages():
    assert len(decode(core.PLAN.ros_type, core.serialize(core.path(
        m.Path(1.0, "g", "sac", "no_path", np.zeros((0, 2), np.float32))), core.PLAN.ros_type)).poses) == 0
    assert core.BridgeCore().from_stack("nav_status", m.NavStatus(0.0, "g", "idle")) == []


def test_stamps_round_to_the_nanosecond_without_overflow():
    t = core.ros_time(1.9999999999)
    assert (t.sec, t.nanosec) == (2, 0)
    t = core.ros_time(5.000000001)
    assert (t.sec, t.nanosec) == (5, 1)


def test_inbound_twist_answers_the_latest_scan():
    bridge = core.BridgeCore()
    bridge.from_stack("laser_scan", m.LaserScan(2.5, 41, -1.0, 1.0, 0.5, 0.05, 10.0, np.ones(5, np.float32)))
    data = encode(core.CMD_VEL.ros_type, {"linear": {"x": 0.3, "y": 0.0, "z": 0.0},
                                          "angular": {"x": 0.0, "y": 0.0, "z": -0.7}})
    tw = bridge.cmd_vel(data)
    assert (tw.v, tw.w, tw.seq, tw.stamp, tw.source) == (0.3, -0.7, 41, 2.5, "")


def test_inbound_goal_pose():
    bridge = core.BridgeCore()
    bridge.from_stack("odom", m.Odometry(8.0, 0, 0, 0, 0, 0))
    pose = {"header": {"stamp": {"sec": 1_700_000_000, "nanosec": 5}, "frame_id": "map"},
            "pose": {"position": {"x": 2.0, "y": -1.5, "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}
    g1 = bridge.goal_pose(encode(core.GOAL_POSE.ros_type, pose))
    g2 = bridge.goal_pose(encode(core.GOAL_POSE.ros_type, pose))
    assert (g1.x, g1.y, g1.stamp) == (2.0, -1.5, 8.0)  # sim time, not the sender's wall clock
    assert (g1.goal_id, g2.goal_id) == ("ros2-1", "ros2-2")


@pytest.mark.parametrize("ros_type,data", [
    ("geometry_msgs/msg/Twist", b""),
    ("geometry_msgs/msg/Twist", b"\x00\x01\x00\x00" + b"\x00" * 10),
    ("geometry_msgs/msg/PoseStamped", b"\x00\x01\x00\x00\xff\xff\xff\x7f"),
    ("geometry_msgs/msg/PoseStamped", b"garbage"),
])
def test_malformed_cdr_raises_decode_error(ros_type, data):
    with pytest.raises(DecodeError):
        core.deserialize(data, ros_type)


def test_non_finite_twist_and_foreign_goal_frame_are_refused():
    bridge = core.BridgeCore()
    with pytest.raises(DecodeError):
        bridge.cmd_vel(encode(core.CMD_VEL.ros_type, {"linear": {"x": math.nan, "y": 0.0, "z": 0.0},
                                                      "angular": {"x": 0.0, "y": 0.0, "z": 0.0}}))
    pose = {"header": {"stamp": {"sec": 0, "nanosec": 0}, "frame_id": "base_link"},
            "pose": {"position": {"x": 1.0, "y": 1.0, "z": 0.0}, "orientation": {"x": 0, "y": 0, "z": 0, "w": 1}}}
    with pytest.raises(DecodeError, match="frame"):
        bridge.goal_pose(encode(core.GOAL_POSE.ros_type, pose))
    assert bridge.goals == 0


def test_message_definitions_carry_their_dependencies():
    text = core.msgdef("nav_msgs/msg/Odometry")
    for dep in ("std_msgs/Header", "geometry_msgs/PoseWithCovariance", "geometry_msgs/TwistWithCovariance",
                "geometry_msgs/Quaternion", "builtin_interfaces/Time"):
        assert f"MSG: {dep}\n" in text

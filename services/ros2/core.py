"""Pure conversions between the stack's messages and ROS 2 messages in CDR (no zenoh).

Library: ``rosbags`` (pure Python, maintained, Apache-2.0). Compared with ``mcap-ros2-support``:

- rosbags ships the message definitions of each ROS 2 distribution (``Stores.ROS2_JAZZY``), so
  nothing here hand-writes a ``.msg`` text; mcap-ros2-support needs the definition text given to it.
- rosbags computes the RIHS01 type hash of a type from its REP-2011 type description
  (``Typestore.hash_rihs01``), which rmw_zenoh puts in every key expression and token; it gives the
  hash of ``std_msgs/msg/String`` that rmw_zenoh's design document shows, and the published hashes
  of the bridged types (tests/unit/test_ros2_core.py). mcap-ros2-support has no type hashes.
- rosbags writes the full ``ros2msg`` definition text with its dependencies, in the layout rosbag2
  writes (``generate_msgdef``), for `agv export --ros2`.
- rosbags' CDR (de)serializer works on typed message classes with numpy arrays for numeric
  sequences (a 360-beam scan or a 25k-cell map is one array copy); mcap-ros2-support's dynamic
  codec walks Python lists and dicts.

So rosbags encodes and decodes here, and mcap-ros2-support, a codec written separately (its own
CDR reader/writer and ``.msg`` parser), checks the bytes in the tests.

Frames (REP-105): ``map`` (the world), ``odom`` (= map: the sim's odometry starts at the world
origin frame, so map -> odom is the identity), ``base_link`` (the robot, lidar at its centre).
Stamps are sim time (the stack's ``stamp``); ``/clock`` carries it, so ROS tools run with
``use_sim_time:=true``.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from functools import cache
from typing import Any

import numpy as np

from common import messages as m
from common import rmw_zenoh as rz
from common.codec import DecodeError

MAP_FRAME, ODOM_FRAME, BASE_FRAME = "map", "odom", "base_link"
SCAN_TIME = 0.1  # s between scans (the control period, DESIGN.md section 4)
ROS_DISTRO = "jazzy"


@cache
def typestore() -> Any:
    from rosbags.typesys import Stores, get_typestore

    return get_typestore(Stores.ROS2_JAZZY)


@cache
def type_hash(ros_type: str) -> str:
    """RIHS01 hash of a ROS type, computed from its type description (REP-2011) by rosbags."""
    return typestore().hash_rihs01(ros_type)


@cache
def msgdef(ros_type: str) -> str:
    """The full ``ros2msg`` text of a type with its dependencies, as rosbag2 stores it in MCAP."""
    return typestore().generate_msgdef(ros_type, ros_version=2)[0]


@dataclass(frozen=True)
class Topic:
    """One bridged ROS 2 topic: its relative name, type, QoS and which way it flows."""

    name: str  # relative: the bridge's --ros-namespace goes in front
    ros_type: str
    qos: rz.RosQos
    outbound: bool  # stack -> ROS 2


SCAN = Topic("scan", "sensor_msgs/msg/LaserScan", rz.SENSOR_DATA_QOS, True)
ODOM = Topic("odom", "nav_msgs/msg/Odometry", rz.DEFAULT_QOS, True)
MAP = Topic("map", "nav_msgs/msg/OccupancyGrid", rz.LATCHED_QOS, True)
PLAN = Topic("plan", "nav_msgs/msg/Path", rz.DEFAULT_QOS, True)
TF = Topic("tf", "tf2_msgs/msg/TFMessage", rz.TF_QOS, True)
CLOCK = Topic("clock", "rosgraph_msgs/msg/Clock", rz.RosQos(rz.Reliability.BEST_EFFORT, depth=1), True)
CMD_VEL = Topic("cmd_vel", "geometry_msgs/msg/Twist", rz.DEFAULT_QOS, False)
GOAL_POSE = Topic("goal_pose", "geometry_msgs/msg/PoseStamped", rz.DEFAULT_QOS, False)
TOPICS = (SCAN, ODOM, MAP, PLAN, TF, CLOCK, CMD_VEL, GOAL_POSE)
# what `agv export --ros2` writes: the recorded streams (clock is a live-bridge convenience)
EXPORT_TOPICS = (SCAN, ODOM, MAP, PLAN, TF)


# ---------------------------------------------------------------------------- building blocks


def _t() -> dict[str, Any]:
    return typestore().types


def ros_time(stamp: float) -> Any:
    """builtin_interfaces/Time of a stamp in seconds (nanoseconds rounded, never 1e9)."""
    ns = max(0, int(round(stamp * 1e9)))
    return _t()["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def stamp_of(t: Any) -> float:
    return t.sec + t.nanosec * 1e-9


def _header(stamp: float, frame: str) -> Any:
    return _t()["std_msgs/msg/Header"](stamp=ros_time(stamp), frame_id=frame)


def _quat(theta: float) -> Any:
    return _t()["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def yaw_of(q: Any) -> float:
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _pose(x: float, y: float, theta: float = 0.0) -> Any:
    t = _t()
    return t["geometry_msgs/msg/Pose"](position=t["geometry_msgs/msg/Point"](x=float(x), y=float(y), z=0.0),
                                       orientation=_quat(theta))


def _vec(x: float = 0.0, y: float = 0.0, z: float = 0.0) -> Any:
    return _t()["geometry_msgs/msg/Vector3"](x=float(x), y=float(y), z=float(z))


def serialize(msg: Any, ros_type: str) -> bytes:
    """CDR (little endian, with the 4-byte encapsulation header), as rmw_zenoh and rosbag2 carry it."""
    return bytes(typestore().serialize_cdr(msg, ros_type))


def deserialize(data: bytes, ros_type: str) -> Any:
    """A ROS message from CDR; anything that does not decode raises DecodeError."""
    try:
        return typestore().deserialize_cdr(data, ros_type)
    except Exception as e:  # rosbags raises SerdeError, struct.error, IndexError, ... on bad bytes
        raise DecodeError(f"not a CDR {ros_type}: {' '.join(str(e).split())[:200]}") from None


# ---------------------------------------------------------------------------- stack -> ROS 2


def laser_scan(scan: m.LaserScan) -> Any:
    return _t()["sensor_msgs/msg/LaserScan"](
        header=_header(scan.stamp, BASE_FRAME), angle_min=float(scan.angle_min), angle_max=float(scan.angle_max),
        angle_increment=float(scan.angle_increment), time_increment=0.0, scan_time=SCAN_TIME,
        range_min=float(scan.range_min), range_max=float(scan.range_max),
        ranges=np.ascontiguousarray(scan.ranges, dtype=np.float32), intensities=np.zeros(0, np.float32))


def odometry(odom: m.Odometry) -> Any:
    t = _t()
    cov = np.zeros(36, np.float64)
    return t["nav_msgs/msg/Odometry"](
        header=_header(odom.stamp, ODOM_FRAME), child_frame_id=BASE_FRAME,
        pose=t["geometry_msgs/msg/PoseWithCovariance"](pose=_pose(odom.x, odom.y, odom.theta), covariance=cov),
        twist=t["geometry_msgs/msg/TwistWithCovariance"](
            twist=t["geometry_msgs/msg/Twist"](linear=_vec(odom.v), angular=_vec(z=odom.w)), covariance=cov.copy()))


def _transform(stamp: float, parent: str, child: str, x: float, y: float, theta: float) -> Any:
    t = _t()
    return t["geometry_msgs/msg/TransformStamped"](
        header=_header(stamp, parent), child_frame_id=child,
        transform=t["geometry_msgs/msg/Transform"](translation=_vec(x, y), rotation=_quat(theta)))


def tf_message(odom: m.Odometry) -> Any:
    """map -> odom (identity) and odom -> base_link (the odometry pose), at the odometry's stamp."""
    return _t()["tf2_msgs/msg/TFMessage"](transforms=[
        _transform(odom.stamp, MAP_FRAME, ODOM_FRAME, 0.0, 0.0, 0.0),
        _transform(odom.stamp, ODOM_FRAME, BASE_FRAME, odom.x, odom.y, odom.theta)])


def occupancy_grid(grid: m.OccupancyGrid) -> Any:
    """Row 0 is the lowest y in both (DESIGN.md section 2 follows ROS), so the cells go over as they are."""
    t = _t()
    info = t["nav_msgs/msg/MapMetaData"](map_load_time=ros_time(grid.stamp), resolution=float(grid.resolution),
                                        width=int(grid.width), height=int(grid.height),
                                        origin=_pose(grid.origin_x, grid.origin_y))
    return t["nav_msgs/msg/OccupancyGrid"](header=_header(grid.stamp, MAP_FRAME), info=info,
                                          data=np.ascontiguousarray(grid.data, dtype=np.int8).reshape(-1))


def path(plan: m.Path) -> Any:
    """Each pose faces the next point (the last keeps the heading of the segment into it)."""
    t = _t()
    pts = np.asarray(plan.points, dtype=np.float64).reshape(-1, 2)
    poses = []
    heading = 0.0
    for i, (x, y) in enumerate(pts):
        if i + 1 < len(pts):
            dx, dy = pts[i + 1] - pts[i]
            if dx or dy:
                heading = math.atan2(dy, dx)
        poses.append(t["geometry_msgs/msg/PoseStamped"](header=_header(plan.stamp, MAP_FRAME),
                                                        pose=_pose(x, y, heading)))
    return t["nav_msgs/msg/Path"](header=_header(plan.stamp, MAP_FRAME), poses=poses)


def clock(stamp: float) -> Any:
    return _t()["rosgraph_msgs/msg/Clock"](clock=ros_time(stamp))


def outbound(key_kind: str, msg: m.Message) -> list[tuple[Topic, Any]]:
    """The ROS messages one stack message becomes: ``key_kind`` is the stack key's leaf
    (laser_scan, odom, map, waypoints)."""
    if key_kind == "laser_scan" and isinstance(msg, m.LaserScan):
        return [(SCAN, laser_scan(msg))]
    if key_kind == "odom" and isinstance(msg, m.Odometry):
        return [(ODOM, odometry(msg)), (TF, tf_message(msg)), (CLOCK, clock(msg.stamp))]
    if key_kind == "map" and isinstance(msg, m.OccupancyGrid):
        return [(MAP, occupancy_grid(msg))]
    if key_kind == "waypoints" and isinstance(msg, m.Path):
        return [(PLAN, path(msg))]
    return []


# ---------------------------------------------------------------------------- ROS 2 -> stack


def _finite(what: str, *values: float) -> None:
    if not all(math.isfinite(v) for v in values):
        raise DecodeError(f"{what}: values must be finite, got {values}")


def twist_from_ros(data: bytes, stamp: float, seq: int) -> m.Twist:
    """A geometry_msgs/Twist from teleop: linear.x and angular.z drive (a diff-drive robot has no
    other axes); the sim clips them to the robot's limits. ``seq`` answers the latest scan, so in
    lockstep the command steps the sim."""
    tw = deserialize(data, CMD_VEL.ros_type)
    _finite("cmd_vel", tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z)
    return m.Twist(stamp=float(stamp), v=float(tw.linear.x), w=float(tw.angular.z), seq=int(seq))


GOAL_FRAMES = ("", MAP_FRAME, ODOM_FRAME)  # odom == map here


def goal_from_ros(data: bytes, goal_id: str, stamp: float) -> m.Goal:
    """A geometry_msgs/PoseStamped (rviz's and Foxglove's goal tool) in the map frame: its x, y.
    The goal carries the stack's sim time ``stamp``: the pose's own stamp is the sender's clock
    (wall time, unless it runs with use_sim_time)."""
    ps = deserialize(data, GOAL_POSE.ros_type)
    if ps.header.frame_id.lstrip("/") not in GOAL_FRAMES:
        raise DecodeError(f"goal_pose in frame {ps.header.frame_id!r}: only {MAP_FRAME!r} (or {ODOM_FRAME!r}) is known")
    p = ps.pose.position
    _finite("goal_pose", p.x, p.y, p.z)
    return m.Goal(stamp=float(stamp), goal_id=goal_id, x=float(p.x), y=float(p.y))


# ---------------------------------------------------------------------------- the bridge's state


@dataclass
class BridgeCore:
    """What the bridge remembers between messages: the latest scan (its seq and stamp answer a
    teleop Twist) and a goal counter. Pure: the node feeds it and publishes what it returns."""

    goal_prefix: str = "ros2"
    last_seq: int = -1
    last_stamp: float = 0.0
    goals: int = 0
    sent: dict[str, int] = field(default_factory=dict)

    def from_stack(self, key_kind: str, msg: m.Message) -> list[tuple[Topic, bytes]]:
        if isinstance(msg, m.LaserScan):
            self.last_seq, self.last_stamp = msg.seq, max(self.last_stamp, msg.stamp)
        elif isinstance(msg, m.Odometry):
            self.last_stamp = max(self.last_stamp, msg.stamp)
        out = [(topic, serialize(ros, topic.ros_type)) for topic, ros in outbound(key_kind, msg)]
        for topic, _ in out:
            self.sent[topic.name] = self.sent.get(topic.name, 0) + 1
        return out

    def cmd_vel(self, data: bytes) -> m.Twist:
        return twist_from_ros(data, self.last_stamp, self.last_seq)

    def goal_pose(self, data: bytes) -> m.Goal:
        goal = goal_from_ros(data, f"{self.goal_prefix}-{self.goals + 1}", self.last_stamp)
        self.goals += 1
        return goal


def topic_names(topics: Iterable[Topic], namespace: str = "/") -> dict[str, str]:
    """name -> fully qualified name under a ROS namespace."""
    return {t.name: rz.fully_qualified(t.name, namespace) for t in topics}

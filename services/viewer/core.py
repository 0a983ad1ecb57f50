"""The stack's messages as Foxglove's own schemas (pure: no zenoh, no server, time as an argument).

One conversion for the live view (`agv view`, services/viewer/node.py) and the offline export
(`agv export --foxglove`, services/viewer/export.py), so the two never disagree: both feed every
message to :class:`ViewerCore` and write what it returns, with the schema and the bytes that
:func:`channel_spec` and :func:`payload` give (protobuf from ``foxglove-sdk``'s own message types,
``Schema.data`` a FileDescriptorSet; JSON with a JSON Schema for NavStatus and the types Foxglove has
no schema for).

Topics (``{r}`` is the robot; frames ``map``, ``{r}/odom``, ``{r}/base_link``):

=====================  =========================  ===================================================
topic                  schema                     from
=====================  =========================  ===================================================
``/map``               foxglove.Grid              OccupancyGrid (one int8 field ``occupancy``)
``/tf``                foxglove.FrameTransforms   Odometry: map -> {r}/odom (identity: the stack's
                                                  odometry is in the map frame), {r}/odom -> {r}/base_link
``/{r}/odom``          foxglove.PoseInFrame       Odometry, in ``map``
``/{r}/scan``          foxglove.LaserScan         LaserScan, in ``{r}/base_link`` (no return: 0 m)
``/{r}/plan``          foxglove.PosesInFrame      Path (each pose heads to the next point)
``/{r}/waypoint``      foxglove.SceneUpdate       the Path point NavStatus.waypoint_index names (sphere)
``/{r}/goal``          foxglove.PoseInFrame       Goal
``/{r}/movers``        foxglove.SceneUpdate       movers tracked in the scans (the controller's own
                                                  MoverTracker): a cylinder each and its predicted path
``/{r}/nav_status``    NavStatus (JSON)           NavStatus
=====================  =========================  ===================================================

Message timestamps are the receive time in ns (the live view: now; the export: the recording's
``log_time``), so every topic shares one clock; the simulation stamp stays in the JSON and in the
export's ``publish_time``.
"""

from __future__ import annotations

import base64
import dataclasses
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import foxglove.messages as fm
import numpy as np

from common.keys import Keys, robot_of
from common.messages import BY_TYPE, Goal, LaserScan, Message, NavStatus, OccupancyGrid, Odometry, Path

WORLD_FRAME = "map"
MAP_TOPIC = "/map"
TF_TOPIC = "/tf"
ROBOT_TOPICS = ("odom", "scan", "plan", "waypoint", "goal", "movers", "nav_status")
PROTOBUF, JSON = "protobuf", "json"
PREDICTION_HORIZON = 4.5  # s of a mover's predicted path (the controller's MoverShield looks this far)
PREDICTION_STEP = 0.5     # s between its points
MOVER_HEIGHT = 0.4        # m: the cylinders drawn for movers
# topics whose last message a client that subscribes late is sent again (they change seldom)
LATCHED_LEAVES = ("plan", "waypoint", "goal", "nav_status")

PLAN_COLOR = fm.Color(r=0.1, g=0.8, b=0.2, a=1.0)
WAYPOINT_COLOR = fm.Color(r=1.0, g=0.55, b=0.0, a=0.9)
MOVER_COLOR = fm.Color(r=0.6, g=0.2, b=0.9, a=0.7)
PREDICTION_COLOR = fm.Color(r=0.6, g=0.2, b=0.9, a=1.0)


def robot_topic(robot: str, leaf: str) -> str:
    """``/{robot}/{leaf}``: the Foxglove topic of one robot's stream (ROS-style, as /r0/scan)."""
    return f"/{robot}/{leaf}"


def frame(robot: str, name: str) -> str:
    return f"{robot}/{name}"


def all_topics(robots: list[str] | tuple[str, ...]) -> list[str]:
    """Every topic the view publishes for these robots (the layout names them)."""
    return [MAP_TOPIC, TF_TOPIC, *(robot_topic(r, leaf) for r in robots for leaf in ROBOT_TOPICS)]


@dataclass(frozen=True)
class Out:
    """One Foxglove message: its topic and either a foxglove.messages object (protobuf) or a JSON
    object with the name of its JSON Schema (``schema``)."""

    topic: str
    message: Any
    schema: str = ""   # JSON messages only: the schema name (a message type of common/messages.py)


# ---------------------------------------------------------------------------- wire encoding


def channel_spec(out: Out) -> tuple[str, str, bytes, str]:
    """(schema name, schema encoding, schema data, message encoding) of an Out's channel."""
    if out.schema:
        return out.schema, "jsonschema", json.dumps(json_schema(out.schema)).encode(), JSON
    s = type(out.message).get_schema()
    return s.name, s.encoding, bytes(s.data), PROTOBUF


def payload(out: Out) -> bytes:
    """The message's bytes in its channel's encoding."""
    if out.schema:
        return json.dumps(out.message, separators=(",", ":"), allow_nan=False).encode()
    return bytes(out.message.encode())


# ---------------------------------------------------------------------------- geometry


def timestamp(ns: int) -> fm.Timestamp:
    ns = max(int(ns), 0)
    return fm.Timestamp(ns // 1_000_000_000, ns % 1_000_000_000)


def yaw_quaternion(theta: float) -> fm.Quaternion:
    """Rotation of ``theta`` about +z."""
    return fm.Quaternion(x=0.0, y=0.0, z=math.sin(theta / 2), w=math.cos(theta / 2))


def pose(x: float, y: float, theta: float = 0.0, z: float = 0.0) -> fm.Pose:
    return fm.Pose(position=fm.Vector3(x=float(x), y=float(y), z=float(z)), orientation=yaw_quaternion(theta))


# ---------------------------------------------------------------------------- conversions


def grid(msg: OccupancyGrid, ns: int) -> fm.Grid:
    """Row 0 is the lowest y in both, and a Foxglove grid's pose is the corner of cell (0, 0)."""
    return fm.Grid(timestamp=timestamp(ns), frame_id=WORLD_FRAME, pose=pose(msg.origin_x, msg.origin_y),
                   column_count=int(msg.width), cell_size=fm.Vector2(x=msg.resolution, y=msg.resolution),
                   row_stride=int(msg.width), cell_stride=1,
                   fields=[fm.PackedElementField(name="occupancy", offset=0,
                                                 type=fm.PackedElementFieldNumericType.Int8)],
                   data=np.ascontiguousarray(msg.data, "<i1").tobytes())


def laser_scan(msg: LaserScan, robot: str, ns: int) -> fm.LaserScan:
    """In the robot's base_link. foxglove.LaserScan has no range limits: a beam with no return (inf or
    NaN) becomes 0 m, a point at the sensor under the robot (a real return is >= range_min > 0)."""
    n = msg.ranges.shape[0]
    end = msg.angle_min + msg.angle_increment * max(n - 1, 0)
    r = np.asarray(msg.ranges, np.float64)
    ranges = np.where(np.isfinite(r), r, 0.0).tolist()
    return fm.LaserScan(timestamp=timestamp(ns), frame_id=frame(robot, "base_link"), pose=pose(0.0, 0.0),
                        start_angle=msg.angle_min, end_angle=end, ranges=ranges, intensities=[])


def pose_in_frame(msg: Odometry, ns: int) -> fm.PoseInFrame:
    return fm.PoseInFrame(timestamp=timestamp(ns), frame_id=WORLD_FRAME, pose=pose(msg.x, msg.y, msg.theta))


def transforms(msg: Odometry, robot: str, ns: int) -> fm.FrameTransforms:
    """map -> {robot}/odom -> {robot}/base_link, as ROS's tf tree: the odometry is the second link; the
    first is the identity (the stack has no localization: its odometry is in the map frame)."""
    ts = timestamp(ns)
    return fm.FrameTransforms(transforms=[
        fm.FrameTransform(timestamp=ts, parent_frame_id=WORLD_FRAME, child_frame_id=frame(robot, "odom"),
                          translation=fm.Vector3(x=0.0, y=0.0, z=0.0), rotation=yaw_quaternion(0.0)),
        fm.FrameTransform(timestamp=ts, parent_frame_id=frame(robot, "odom"), child_frame_id=frame(robot, "base_link"),
                          translation=fm.Vector3(x=msg.x, y=msg.y, z=0.0), rotation=yaw_quaternion(msg.theta)),
    ])


def path_headings(points: np.ndarray) -> list[float]:
    """Each point's heading: towards the next point (the last keeps the one before it)."""
    p = np.asarray(points, np.float64).reshape(-1, 2)
    if len(p) < 2:
        return [0.0] * len(p)
    d = np.diff(p, axis=0)
    h = np.arctan2(d[:, 1], d[:, 0]).tolist()
    return h + [h[-1]]


def plan(msg: Path, ns: int) -> fm.PosesInFrame:
    pts = np.asarray(msg.points, np.float64).reshape(-1, 2)
    return fm.PosesInFrame(timestamp=timestamp(ns), frame_id=WORLD_FRAME,
                           poses=[pose(x, y, h) for (x, y), h in zip(pts.tolist(), path_headings(pts))])


def waypoint(path: Path | None, status: NavStatus | None, robot: str, ns: int) -> fm.SceneUpdate:
    """A sphere at the point being driven to (the path's ``waypoint_index``); while there is none
    (no path, idle, reached, another goal's path) the entity is deleted."""
    ts, eid = timestamp(ns), f"{robot}/waypoint"
    pts = None if path is None else np.asarray(path.points, np.float64).reshape(-1, 2)
    driving = (status is not None and status.state in ("planning", "driving") and path is not None
               and status.goal_id == path.goal_id and pts is not None and 0 <= status.waypoint_index < len(pts))
    if not driving:
        return fm.SceneUpdate(deletions=[fm.SceneEntityDeletion(timestamp=ts, id=eid)])
    x, y = pts[status.waypoint_index]
    return fm.SceneUpdate(entities=[fm.SceneEntity(
        timestamp=ts, frame_id=WORLD_FRAME, id=eid,
        metadata=[fm.KeyValuePair(key="index", value=str(status.waypoint_index)),
                  fm.KeyValuePair(key="of", value=str(len(pts)))],
        spheres=[fm.SpherePrimitive(pose=pose(x, y, 0.0, 0.1), size=fm.Vector3(x=0.2, y=0.2, z=0.2),
                                    color=WAYPOINT_COLOR)])])


def goal(msg: Goal, ns: int) -> fm.PoseInFrame:
    return fm.PoseInFrame(timestamp=timestamp(ns), frame_id=WORLD_FRAME, pose=pose(msg.x, msg.y))


@dataclass(frozen=True)
class MoverView:
    """What the view draws of one tracked mover (services.local_controller.movers.Mover)."""

    x: float
    y: float
    vx: float
    vy: float
    radius: float


def predicted_path(m: MoverView, horizon: float = PREDICTION_HORIZON, step: float = PREDICTION_STEP) -> list[tuple[float, float]]:
    """Constant velocity from now to ``horizon`` s ahead, as the controller's shield predicts it."""
    n = max(int(round(horizon / step)), 1)
    return [(m.x + m.vx * step * i, m.y + m.vy * step * i) for i in range(n + 1)]


def movers(tracked: list[MoverView], robot: str, ns: int) -> fm.SceneUpdate:
    """Every tracked mover of one robot's scans as a cylinder and a line strip of its predicted path;
    the update first deletes the robot's movers of the last one (the tracks come and go)."""
    ts = timestamp(ns)
    entities = []
    for i, m in enumerate(tracked):
        d = 2.0 * m.radius
        entities.append(fm.SceneEntity(
            timestamp=ts, frame_id=WORLD_FRAME, id=f"{robot}/mover/{i}",
            metadata=[fm.KeyValuePair(key="speed", value=f"{math.hypot(m.vx, m.vy):.2f}")],
            cylinders=[fm.CylinderPrimitive(pose=pose(m.x, m.y, 0.0, MOVER_HEIGHT / 2),
                                            size=fm.Vector3(x=d, y=d, z=MOVER_HEIGHT), bottom_scale=1.0,
                                            top_scale=1.0, color=MOVER_COLOR)],
            lines=[fm.LinePrimitive(type=fm.LinePrimitiveLineType.LineStrip, pose=pose(0.0, 0.0), thickness=0.04,
                                    points=[fm.Point3(x=x, y=y, z=0.05) for x, y in predicted_path(m)],
                                    color=PREDICTION_COLOR)]))
    return fm.SceneUpdate(deletions=[fm.SceneEntityDeletion(timestamp=ts, type=fm.SceneEntityDeletionType.All)],
                          entities=entities)


# ---------------------------------------------------------------------------- JSON


def json_value(v: Any) -> Any:
    """A field as JSON: arrays as (nested) lists with non-finite numbers as null, bytes as base64."""
    if isinstance(v, np.ndarray):
        if v.ndim > 1:
            return [json_value(x) for x in v]
        return [None if isinstance(x, float) and not math.isfinite(x) else x for x in v.tolist()]
    if isinstance(v, bytes):
        return base64.b64encode(v).decode()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def json_message(msg: Message) -> dict[str, Any]:
    return {f.name: json_value(getattr(msg, f.name)) for f in dataclasses.fields(msg)}


def json_schema(msg_type: str) -> dict[str, Any]:
    """A JSON Schema of :func:`json_message` of a message type."""
    props: dict[str, Any] = {}
    for f in dataclasses.fields(BY_TYPE[msg_type]):
        if "array" in f.metadata:
            props[f.name] = {"type": "array"}
        elif "choice" in f.metadata:
            props[f.name] = {"type": "string", "enum": sorted(f.metadata["choice"])}
        else:
            kind = {"float": "number", "int": "integer", "str": "string"}.get(str(f.type))
            props[f.name] = {"type": kind} if kind else {"type": "string", "contentEncoding": "base64"}
    return {"title": msg_type, "type": "object", "properties": props, "required": list(props)}


# ---------------------------------------------------------------------------- the state


@dataclass
class _Robot:
    keys: Keys
    tracker: Any = None
    odom: Odometry | None = None
    path: Path | None = None
    status: NavStatus | None = None


def _tracked(tracker: Any, scan: LaserScan, odom: Odometry) -> list[MoverView]:
    found = tracker.update(scan.stamp, odom.x, odom.y, odom.theta, scan.ranges, scan.angle_min, scan.angle_increment)
    return [MoverView(float(m.center[0]), float(m.center[1]), float(m.velocity[0]), float(m.velocity[1]),
                      float(m.radius)) for m in found]


@dataclass
class ViewerCore:
    """Turns the stack's messages, one at a time, into Foxglove messages (see the module's table).

    ``tracker`` makes a mover tracker for a robot (``MoverTracker`` of the controller: the view tracks
    movers in the scans as the controller does; None: no /movers). ``robots`` limits the robots shown
    (empty: every robot of the namespace). ``latest`` keeps the last message of the map and the latched
    topics, for a client that subscribes after they were sent."""

    ns: str = "agv"
    tracker: Callable[[], Any] | None = None
    robots: tuple[str, ...] = ()
    _robots: dict[str, _Robot] = field(default_factory=dict)
    latest: dict[str, Out] = field(default_factory=dict)

    def robot(self, name: str) -> _Robot:
        r = self._robots.get(name)
        if r is None:
            r = self._robots[name] = _Robot(Keys(self.ns, name), self.tracker() if self.tracker else None)
        return r

    def feed(self, key: str, msg: Message, ns: int) -> list[Out]:
        """The Foxglove messages of one stack message received at ``ns`` (ns since the epoch); []
        for what the view does not show (commands, experience, ...)."""
        if isinstance(msg, OccupancyGrid) and key == Keys(self.ns).map:
            return self._keep([Out(MAP_TOPIC, grid(msg, ns))])
        name = robot_of(key)
        if name is None or (self.robots and name not in self.robots):
            return []
        r = self.robot(name)
        k = r.keys
        if key == k.odom and isinstance(msg, Odometry):
            r.odom = msg
            return [Out(robot_topic(name, "odom"), pose_in_frame(msg, ns)), Out(TF_TOPIC, transforms(msg, name, ns))]
        if key == k.laser_scan and isinstance(msg, LaserScan):
            out = [Out(robot_topic(name, "scan"), laser_scan(msg, name, ns))]
            if r.tracker is not None and r.odom is not None:  # every scan: tracks come and go
                out.append(Out(robot_topic(name, "movers"), movers(_tracked(r.tracker, msg, r.odom), name, ns)))
            return out
        if key == k.waypoints and isinstance(msg, Path):
            r.path = msg
            return self._keep([Out(robot_topic(name, "plan"), plan(msg, ns)),
                               Out(robot_topic(name, "waypoint"), waypoint(r.path, r.status, name, ns))])
        if key == k.nav_status and isinstance(msg, NavStatus):
            changed = r.status is None or (r.status.waypoint_index, r.status.state, r.status.goal_id) != \
                (msg.waypoint_index, msg.state, msg.goal_id)
            r.status = msg
            out = [Out(robot_topic(name, "nav_status"), json_message(msg), NavStatus.TYPE)]
            if changed:
                out.append(Out(robot_topic(name, "waypoint"), waypoint(r.path, r.status, name, ns)))
            return self._keep(out)
        if key == k.goal and isinstance(msg, Goal):
            return self._keep([Out(robot_topic(name, "goal"), goal(msg, ns))])
        return []

    def _keep(self, out: list[Out]) -> list[Out]:
        for o in out:
            self.latest[o.topic] = o
        return out

    def replay_latest(self, topic: str) -> Out | None:
        """The last message of a map or latched topic (None for streams, and for nothing yet)."""
        o = self.latest.get(topic)
        if o is None:
            return None
        if topic == MAP_TOPIC or topic.rsplit("/", 1)[-1] in LATCHED_LEAVES:
            return o
        return None

"""`agv export --ros2`: a recording as a ROS 2 bag in one MCAP file (what rosbag2's MCAP storage
writes, so ``ros2 bag play OUT.mcap`` plays it and ``rosbags`` reads it).

- Header profile ``ros2``; one schema per type, named ``pkg/msg/Type``, encoding ``ros2msg``, whose
  data is the full definition text with every dependency (rosbags' ``generate_msgdef``, rosbag2's
  layout); channels ``/scan /odom /map /plan /tf`` with message encoding ``cdr`` and rosbag2's
  channel metadata ``offered_qos_profiles`` (so ``/map`` replays TRANSIENT_LOCAL, as map_server's)
  and ``topic_type_hash`` (RIHS01).
- The messages are the bridge's own conversions (services/ros2/core.py), so `agv ros2` live and
  `agv export --ros2` never disagree. Log and publish times are the recording's.
- One robot per file: the recording's only robot, or the one asked for.
"""

from __future__ import annotations

from collections import Counter
from typing import IO

from mcap.writer import CompressionType, Writer

from common import codec
from common import rmw_zenoh as rz
from services.recorder.core import Recorded, validate
from services.ros2 import core

LIBRARY = "agvnav-export-ros2"
_INFINITE = {"sec": 9223372036, "nsec": 854775807}  # rmw's RMW_DURATION_INFINITE as rosbag2 writes it


class ExportError(ValueError):
    pass


def offered_qos_yaml(qos: rz.RosQos) -> str:
    """rosbag2's ``offered_qos_profiles`` (the integer enums, which every rosbag2 since Humble reads)."""
    return "\n".join([
        f"- history: {int(qos.history)}", f"  depth: {qos.depth}", f"  reliability: {int(qos.reliability)}",
        f"  durability: {int(qos.durability)}",
        *(f"  {k}:\n    sec: {_INFINITE['sec']}\n    nsec: {_INFINITE['nsec']}" for k in ("deadline", "lifespan")),
        "  liveliness: 1",
        f"  liveliness_lease_duration:\n    sec: {_INFINITE['sec']}\n    nsec: {_INFINITE['nsec']}",
        "  avoid_ros_namespace_conventions: false"])


def robots_of(records: list[Recorded], ns: str | None = None) -> list[str]:
    """The robots a recording has per-robot streams of (``{ns}/{robot}/odom``, ``.../laser_scan``, ...)."""
    out = []
    for rec in records:
        parts = rec.key.split("/")
        if len(parts) == 3 and parts[2] in ("odom", "laser_scan", "waypoints") and (ns is None or parts[0] == ns):
            out.append(parts[1])
    return sorted(set(out))


def export_ros2(records: list[Recorded], dst: str | IO[bytes], robot: str | None = None) -> Counter[str]:
    """Write the ROS 2 bag; returns messages per topic (``<skipped>``: payloads that do not decode)."""
    robots = robots_of(records)
    if robot is None:
        if len(robots) > 1:
            raise ExportError(f"the recording has robots {', '.join(robots)}: say which with --ros2-robot")
        robot = robots[0] if robots else None
    writer = Writer(dst, compression=CompressionType.ZSTD)
    writer.start(profile="ros2", library=LIBRARY)
    schemas: dict[str, int] = {}
    channels: dict[str, int] = {}
    written: Counter[str] = Counter()
    exported = {t.name for t in core.EXPORT_TOPICS}
    for rec in records:
        parts = rec.key.split("/")
        if len(parts) == 2 and parts[1] == "map":
            kind = "map"
        elif len(parts) == 3 and parts[1] == robot and parts[2] in ("odom", "laser_scan", "waypoints"):
            kind = parts[2]
        else:
            continue
        try:
            msg = validate(rec.key, rec.payload)
        except codec.DecodeError:
            written["<skipped>"] += 1
            continue
        for topic, ros in core.outbound(kind, msg):
            if topic.name not in exported:
                continue
            name = f"/{topic.name}"
            if name not in channels:
                if topic.ros_type not in schemas:
                    schemas[topic.ros_type] = writer.register_schema(topic.ros_type, "ros2msg",
                                                                     core.msgdef(topic.ros_type).encode())
                channels[name] = writer.register_channel(name, "cdr", schemas[topic.ros_type], metadata={
                    "offered_qos_profiles": offered_qos_yaml(topic.qos),
                    "topic_type_hash": core.type_hash(topic.ros_type)})
            writer.add_message(channels[name], log_time=rec.log_time_ns, publish_time=rec.publish_time_ns,
                               data=core.serialize(ros, topic.ros_type), sequence=written[name])
            written[name] += 1
    writer.finish()
    return written

"""The ROS 2 bridge node: a thin adapter between the stack's keys and rmw_zenoh's (DESIGN.md section 7).

Out: the robot's ``laser_scan``, ``odom`` and ``waypoints`` and the namespace's ``map`` become
``/scan``, ``/odom`` (+ ``/tf``, ``/clock``), ``/plan`` and ``/map`` in CDR, each on the key
expression rmw_zenoh uses (common/rmw_zenoh.py) with rmw_zenoh's attachment (sequence number,
timestamp, publisher GID) on every sample. In: ``/cmd_vel`` (teleop) and ``/goal_pose`` (rviz's and
Foxglove's goal tool) become the stack's ``cmd_vel`` and ``goal``.

The bridge declares the liveliness tokens of one ROS 2 node (``NN``) and of each publisher (``MP``)
and subscription (``MS``), so a ROS 2 machine running rmw_zenoh against the same router lists the
topics in ``ros2 topic list`` and can echo them. ``/map`` is TRANSIENT_LOCAL as map_server's: an
advanced publisher with a cache of one and publisher detection, as rmw_zenoh declares it, so a late
ROS 2 subscriber (rviz) still gets the map.

No work in zenoh callbacks: the stack's messages arrive on the transport's subscriber threads, the
ROS 2 samples on a zenoh FIFO handler drained by a thread of its own; conversions and publishing
happen there. A sample that is not valid CDR of its type (or a non-finite command, or a goal in an
unknown frame) is counted as rejected on its ROS key and dropped; the bridge goes on.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import zenoh
import zenoh.ext

from common import rmw_zenoh as rz
from common.bounds import check_odometry, check_scan, default_area
from common.codec import DecodeError
from common.keys import Keys
from common.messages import Goal, LaserScan, Message, OccupancyGrid, Odometry, Path, Twist
from common.node import Node
from common.transport import QoS, Stats, Subscriber, ZenohOptions
from services.ros2 import core

log = logging.getLogger("agv.ros2")
SAMPLE_MISS_HEARTBEAT = 1.0  # s: rmw_zenoh's heartbeat for RELIABLE + TRANSIENT_LOCAL publishers


class RmwPublisher:
    """A zenoh publisher on a ROS 2 topic's key, as rmw_zenoh's PublisherData puts: CDR payload,
    attachment (sequence number from 1, source timestamp in ns, this entity's GID)."""

    def __init__(self, session: zenoh.Session, key: str, token: str, qos: rz.RosQos, stats: Stats) -> None:
        self.key = key
        self.stats = stats
        self.gid = rz.entity_gid(token)
        self._seq = 0
        self._lock = threading.Lock()
        reliability = (zenoh.Reliability.RELIABLE if qos.reliability == rz.Reliability.RELIABLE
                       else zenoh.Reliability.BEST_EFFORT)
        if qos.durability == rz.Durability.TRANSIENT_LOCAL:
            self._pub: Any = zenoh.ext.declare_advanced_publisher(
                session, key, congestion_control=zenoh.CongestionControl.DROP, reliability=reliability,
                cache=zenoh.ext.CacheConfig(max_samples=qos.depth), publisher_detection=True,
                sample_miss_detection=zenoh.ext.MissDetectionConfig(sporadic_heartbeat=SAMPLE_MISS_HEARTBEAT)
                if qos.reliability == rz.Reliability.RELIABLE else None)
        else:
            self._pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.DROP,
                                                  reliability=reliability)

    def put(self, payload: bytes) -> None:
        with self._lock:
            self._seq += 1
            self._pub.put(payload, attachment=rz.encode_attachment(self._seq, time.time_ns(), self.gid))
        self.stats.published(self.key)

    def close(self) -> None:
        try:
            self._pub.undeclare()
        except Exception:  # the session is already closed
            pass


class Ros2Bridge:
    """``agv ros2``: one robot of the stack as a ROS 2 node named ``node_name`` in ``namespace``."""

    def __init__(self, opts: ZenohOptions = ZenohOptions(), keys: Keys = Keys(), domain_id: int = 0,
                 namespace: str = "/", node_name: str = "agv_bridge") -> None:
        self.keys = keys
        self.domain_id = int(domain_id)
        self.namespace = rz.check_namespace(namespace)
        rz.check_node_name(node_name)
        self.node = Node("ros2", opts, keys)
        self.node.serve_robot(keys.robot)
        self.core = core.BridgeCore()
        self._lock = threading.Lock()  # the subscriber threads share the core
        session = self.node.session
        self.info = rz.NodeInfo(self.domain_id, str(session.info.zid()), 0, node_name, self.namespace)
        self.tokens: dict[str, str] = {"": rz.node_token(self.info)}
        self.ros_keys: dict[str, str] = {}
        self._liveliness = [session.liveliness().declare_token(self.tokens[""])]
        self._ros_pubs: dict[str, RmwPublisher] = {}
        self._ros_subs: list[Subscriber[Any]] = []
        for i, topic in enumerate(core.TOPICS, start=1):
            fqn = rz.fully_qualified(topic.name, self.namespace)
            th = core.type_hash(topic.ros_type)
            key = rz.topic_keyexpr(self.domain_id, fqn, topic.ros_type, th)
            kind = rz.EntityKind.PUBLISHER if topic.outbound else rz.EntityKind.SUBSCRIPTION
            token = rz.entity_token(self.info, i, kind, fqn, topic.ros_type, th, topic.qos)
            self.tokens[topic.name], self.ros_keys[topic.name] = token, key
            if topic.outbound:
                self._ros_pubs[topic.name] = RmwPublisher(session, key, token, topic.qos, self.node.stats)
            else:
                handler = self._on_cmd_vel if topic is core.CMD_VEL else self._on_goal_pose
                self._ros_subs.append(Subscriber(session, key, None, handler, QoS.COMMAND, self.node.stats, raw=True))
            self._liveliness.append(session.liveliness().declare_token(token))
        # the stack side
        self._cmd_pub = self.node.publisher(keys.cmd_vel, Twist, QoS.COMMAND)
        self._goal_pub = self.node.publisher(keys.goal, Goal, QoS.COMMAND)
        # a hostile scan or odometry is not handed on to ROS 2 (common/bounds.py): counted and dropped
        self.node.subscribe(keys.laser_scan, LaserScan, self._from_stack("laser_scan"), QoS.SENSOR,
                            check=check_scan)
        self.node.subscribe(keys.odom, Odometry, self._from_stack("odom"), QoS.SENSOR,
                            check=lambda m: check_odometry(m, default_area()))
        self.node.subscribe(keys.waypoints, Path, self._from_stack("waypoints"), QoS.COMMAND)
        self.node.subscribe(keys.map, OccupancyGrid, self._from_stack("map"), QoS.COMMAND, fetch_latest=True)
        log.info("ros2 bridge: node %s%s%s on domain %d (zid %s); %s", self.namespace.rstrip("/"), "/", node_name,
                 self.domain_id, self.info.zid, rz.RMW_ZENOH_VERSIONS)

    # --- stack -> ROS 2 -------------------------------------------------------------------
    def _from_stack(self, kind: str):
        def handle(msg: Message, _key: str) -> None:
            with self._lock:
                out = self.core.from_stack(kind, msg)
            for topic, data in out:
                self._ros_pubs[topic.name].put(data)
        return handle

    # --- ROS 2 -> stack -------------------------------------------------------------------
    def _on_cmd_vel(self, payload: bytes, key: str) -> None:
        try:
            with self._lock:
                tw = self.core.cmd_vel(payload)
        except DecodeError as e:
            self.node.stats.rejected(key, e)
            return
        self._cmd_pub.put(tw)

    def _on_goal_pose(self, payload: bytes, key: str) -> None:
        try:
            with self._lock:
                goal = self.core.goal_pose(payload)
        except DecodeError as e:
            self.node.stats.rejected(key, e)
            return
        log.info("goal %s from /goal_pose: (%.2f, %.2f)", goal.goal_id, goal.x, goal.y)
        self._goal_pub.put(goal)

    # --- lifecycle ------------------------------------------------------------------------
    def run(self) -> None:
        self.node.spin()

    def close(self) -> None:
        for sub in self._ros_subs:
            sub.close()
        for pub in self._ros_pubs.values():
            pub.close()
        for token in self._liveliness:
            try:
                token.undeclare()
            except Exception:
                pass
        self.node.close()

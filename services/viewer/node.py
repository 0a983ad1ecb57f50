"""`agv view`'s node: the stack over zenoh in, a Foxglove WebSocket server (foxglove-sdk) out.

Subscriptions cover every robot of the namespace (the key patterns of common.keys.KeyPatterns), the
map fetched when late. The transport's subscriber threads only decode and hand over: a scan or an
odometry sample replaces the one of the same key still waiting (latest wins per key, so one robot's
never displaces another's), everything else queues (bounded; an overflow is counted as dropped).
One worker thread runs :class:`services.viewer.core.ViewerCore` and logs its messages on the SDK's
channels, one per Foxglove topic, made when the topic first has a message. A message the conversion
cannot take is counted as rejected on its key and dropped; the view goes on.

The server listens on 127.0.0.1 only. A client that subscribes to the map, a plan, a goal, a waypoint
or NavStatus after it was sent gets the last one again (the SDK's server keeps no history): the SDK's
callback only queues the topic, the worker sends it.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import foxglove
from foxglove.websocket import ServerListener

from common.keys import KeyPatterns, Keys
from common.messages import Goal, LaserScan, Message, NavStatus, OccupancyGrid, Odometry, Path
from common.node import Node
from common.transport import Channel, QoS, ZenohOptions
from services.viewer import core

log = logging.getLogger("agv.viewer")
HOST = "127.0.0.1"  # never another interface: the view carries the whole stack's state
DEFAULT_PORT = 8765
QUEUE = 4096        # reliable messages waiting for the worker


class ViewerNode:
    def __init__(self, opts: ZenohOptions = ZenohOptions(), ns: str = "agv", port: int = DEFAULT_PORT,
                 robots: tuple[str, ...] = (), track_movers: bool = True) -> None:
        tracker = None
        if track_movers:
            # numpy only: the controller's own tracker
            from services.local_controller.movers import MoverTracker

            tracker = MoverTracker
        self.core = core.ViewerCore(ns, tracker=tracker, robots=tuple(robots))
        self.context = foxglove.Context()
        self._channels: dict[str, foxglove.Channel] = {}
        self._queue: Channel = Channel(QUEUE)
        self._pending: dict[str, tuple[Message, int]] = {}  # sensor key -> newest sample not yet converted
        self._lock = threading.Lock()
        self.published: dict[str, int] = {}
        self.server = foxglove.start_server(name="agv view", host=HOST, port=port, context=self.context,
                                            server_listener=_Listener(self._queue))
        try:
            self.node = Node("viewer", opts, Keys(ns))
        except Exception:
            self.server.stop()
            raise
        self._worker = threading.Thread(target=self._run, name="viewer", daemon=True)
        self._worker.start()
        p = KeyPatterns(ns)
        n = self.node
        n.subscribe(p.map, OccupancyGrid, self._reliable, QoS.COMMAND, fetch_latest=True)
        # a FIFO, not the sensor ring of one: these patterns match every robot's key, and a ring would
        # let one robot's sample overwrite another's; latest-wins is per key, in _sensor
        n.subscribe(p.odom, Odometry, self._sensor, QoS.COMMAND)
        n.subscribe(p.laser_scan, LaserScan, self._sensor, QoS.COMMAND)
        n.subscribe(p.waypoints, Path, self._reliable, QoS.COMMAND, fetch_latest=True)
        n.subscribe(p.goal, Goal, self._reliable, QoS.COMMAND)
        n.subscribe(p.nav_status, NavStatus, self._reliable, QoS.COMMAND)

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.port}"

    # --- in: the subscriber threads hand over, nothing more ----------------------------------
    def _sensor(self, msg: Message, key: str) -> None:
        with self._lock:
            fresh = key not in self._pending
            self._pending[key] = (msg, time.time_ns())
        if fresh and not self._queue.put(("sensor", key)):
            self.node.stats.dropped(key)

    def _reliable(self, msg: Message, key: str) -> None:
        if not self._queue.put(("msg", key, msg, time.time_ns())):
            self.node.stats.dropped(key)

    # --- the worker ---------------------------------------------------------------------------
    def _run(self) -> None:
        while True:
            item = self._queue.get(timeout=0.5)
            if item is None:
                if self._queue.closed:
                    return
                continue
            try:
                self._handle(item)
            except Exception:  # never let one item stop the view
                log.exception("viewer: handling %r failed; going on", item[:2])

    def _handle(self, item: tuple) -> None:
        if item[0] == "resend":
            out = self.core.replay_latest(item[1])
            if out is not None:
                self._log(out, time.time_ns())
            return
        if item[0] == "sensor":
            with self._lock:
                msg, t_ns = self._pending.pop(item[1])
            key = item[1]
        else:
            _, key, msg, t_ns = item
        try:
            outs = self.core.feed(key, msg, t_ns)
        except Exception as e:  # decoded, but not something the view can draw (counted, dropped)
            self.node.stats.rejected(key, e)
            return
        for out in outs:
            self._log(out, t_ns)

    def _log(self, out: core.Out, t_ns: int) -> None:
        ch = self._channels.get(out.topic)
        if ch is None:
            name, schema_encoding, data, encoding = core.channel_spec(out)
            ch = foxglove.Channel(out.topic, schema=foxglove.Schema(name=name, encoding=schema_encoding, data=data),
                                  message_encoding=encoding, context=self.context)
            self._channels[out.topic] = ch
            log.info("viewer: %s (%s)", out.topic, name)
        ch.log(core.payload(out), log_time=t_ns)
        self.published[out.topic] = self.published.get(out.topic, 0) + 1

    # --- lifecycle ----------------------------------------------------------------------------
    def run(self) -> None:
        self.node.spin()

    def close(self) -> None:
        self.node.close()
        self._queue.close()
        self._worker.join(2.0)
        self.server.stop()


class _Listener(ServerListener):
    """The SDK's callbacks run on its threads: queue the topic, the worker resends."""

    def __init__(self, queue: Channel) -> None:
        self._queue = queue

    def on_subscribe(self, client: Any, channel: Any) -> None:
        self._queue.put(("resend", channel.topic))

"""The sim node: a thin zenoh adapter around :class:`SimRunner` (DESIGN.md sections 2-4).

Per robot it publishes ``odom`` (20 Hz sim time) and ``laser_scan`` (10 Hz), both QoS.SENSOR,
applies ``cmd_vel`` and answers ``sim/reset``; the namespace gets the latched ``map``. A Twist of
source "teleop" (`agv teleop`) takes its robot over from the controller and hands it back
``teleop_hold`` s after the last one (services/sim/mux.py). With odometry
noise on (OdomNoiseConfig), ``odom`` drifts and ``ground_truth`` carries the true pose, one per odom.

All pybullet work happens on the node's own loop thread: zenoh handlers only store the newest
command or queue a reset request and wake the loop (pybullet clients are not thread-safe, and no
work may run in a zenoh callback).

Clocks: ``realtime`` ticks every odometry period of sim time, scaled to the wall clock by ``rtf``;
``lockstep`` publishes a scan, waits until every robot's Twist echoing that scan's seq arrived,
then steps one control period. In lockstep odom and laser_scan are published reliably (BLOCK), and
a scan still unanswered after 0.25 s is re-published with the same seq, so a lost Twist costs a
quarter second, not the run (a lockstep controller should answer a repeated scan again).

Defence in depth: a reset whose start or goal lies outside the world's bounds is counted as rejected
on the reset key and answered with an error (common/bounds.py); a cmd_vel with an absurd stamp or
speeds (beyond 100x the robot's limits) is counted as rejected and dropped, and the rest is clipped to
the robot's limits by the core. Each loop iteration is guarded (common/node.py): an exception is counted and
logged and the loop goes on, and each iteration beats the supervisor's heartbeat.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from common import codec
from common.bounds import Area, check_twist, check_xy
from common.keys import Keys
from common.messages import LaserScan, OccupancyGrid, Odometry, Replan, ResetRequest, Twist
from common.node import Node
from common.transport import QoS, ZenohOptions
from services.sim.core import (
    ClockConfig,
    LidarConfig,
    OdomNoiseConfig,
    Outgoing,
    RobotConfig,
    SimCore,
    SimRunner,
)
from services.sim.mux import TELEOP, CommandMux
from services.sim.world import World

log = logging.getLogger("agv.sim")
CLOCKS = ("realtime", "lockstep")


@dataclass(frozen=True)
class SimNodeConfig:
    clock: str = "realtime"
    rtf: float = 1.0  # real-time factor: sim seconds per wall second
    seed: int = 0
    duration: float = 0.0  # s of sim time to run, 0 = until stopped
    announce_period: float = 0.25  # wall s between re-publishing a scan lockstep still waits on
    teleop_hold: float = 0.5  # wall s a teleop Twist holds its robot against other commands (mux.py)
    serve_map: bool = True  # the world's raster on {ns}/map; off when a built map is served (agv localize)

    def __post_init__(self) -> None:
        if self.clock not in CLOCKS:
            raise ValueError(f"--clock must be realtime or lockstep, not {self.clock!r}")
        if not (self.rtf > 0 and math.isfinite(self.rtf)):
            raise ValueError(f"--rtf must be a positive number, got {self.rtf}")
        if self.duration < 0:
            raise ValueError(f"--duration must be >= 0, got {self.duration}")


class _Pending:
    """Commands and reset requests handed from zenoh's threads to the loop thread."""

    def __init__(self) -> None:
        self.cond = threading.Condition()
        self.raw: dict[str, list[bytes]] = {}  # cmd_vel payloads per robot, not yet decoded
        self.resets: list[tuple[ResetRequest, str, threading.Event, list]] = []


class SimNode:
    def __init__(self, world: World | str, robots: Sequence[str] = ("r0",), cfg: SimNodeConfig = SimNodeConfig(),
                 opts: ZenohOptions = ZenohOptions(), ns: str = "agv", robot_cfg: RobotConfig = RobotConfig(),
                 lidar: LidarConfig = LidarConfig(), clock: ClockConfig = ClockConfig(),
                 odom_noise: OdomNoiseConfig = OdomNoiseConfig()) -> None:
        self.cfg = cfg
        self.keys = {r: Keys(ns, r) for r in robots}  # validates names before anything opens
        self.core = SimCore(world, tuple(robots), robot_cfg, lidar, seed=cfg.seed, odom_noise=odom_noise)
        self.runner = SimRunner(self.core, clock)
        self.runner.collect_truth = odom_noise.enabled
        self.node = Node("sim", opts, Keys(ns, robots[0]))
        self.pending = _Pending()
        self.stale_cmds = 0
        self.mux = CommandMux(cfg.teleop_hold)  # teleop takes over, then hands back (services/sim/mux.py)
        self.stats_period = self.node.stats_period
        self._next_stats = time.monotonic() + self.stats_period
        self._collided: set[str] = set()
        self._map_pub = self.node.latched(Keys(ns, robots[0]).map, OccupancyGrid) if cfg.serve_map else None
        # realtime: best-effort latest-wins sensors (DESIGN.md section 3). Lockstep: every scan is a
        # step the controller must answer, so nothing may be dropped: reliable with BLOCK congestion
        # control (zenoh's DROP gives up after 1 ms of a full queue, which a busy machine hits)
        qos = QoS.EXPERIENCE if cfg.clock == "lockstep" else QoS.SENSOR
        self._odom = {r: self.node.publisher(k.odom, Odometry, qos) for r, k in self.keys.items()}
        self._scan = {r: self.node.publisher(k.laser_scan, LaserScan, qos) for r, k in self.keys.items()}
        # the true pose, only when the odometry drifts (DESIGN.md section 7): for evaluation, never control
        self._truth = ({r: self.node.publisher(k.ground_truth, Odometry, qos) for r, k in self.keys.items()}
                       if odom_noise.enabled else {})
        self._collision = {r: self.node.publisher(k.replan, Replan, QoS.COMMAND) for r, k in self.keys.items()}
        self._cmd_subs = []
        for r, k in self.keys.items():
            # cmd_vel goes straight from zenoh's callback to the loop thread (one hop, not two: in
            # lockstep every step waits on it); it is decoded and validated on the loop thread
            self._cmd_subs.append(self.node.session.declare_subscriber(k.cmd_vel, self._on_cmd_for(r)))
            self.node.queryable(k.sim_reset, self._on_reset_for(r))

    # ------------------------------------------------------------------ zenoh side (its threads)
    def _on_cmd_for(self, robot: str):
        pending = self.pending
        pending.raw[robot] = []
        stats, key = self.node.stats, self.keys[robot].cmd_vel

        def on_sample(sample) -> None:  # zenoh's thread: copy the bytes and hand off, nothing more
            with pending.cond:
                box = pending.raw[robot]
                if len(box) < 1000:
                    box.append(sample.payload.to_bytes())
                else:  # a flood: counted (a plain counter, no zenoh call), never queued without bound
                    stats.dropped(key)
                pending.cond.notify_all()
        return on_sample

    def _on_reset_for(self, robot: str):
        def on_reset(payload: bytes | None) -> list:
            req = codec.decode(payload, ResetRequest) if payload else ResetRequest()
            area = Area(*self.core.world.bounds)  # BoundsError: counted as rejected on this key
            if req.start.size:
                check_xy("reset start", req.start, area)
            if req.goal.size:
                check_xy("reset goal", req.goal, area)
            done, result = threading.Event(), []
            with self.pending.cond:
                self.pending.resets.append((req, robot, done, result))
                self.pending.cond.notify_all()
            if not done.wait(10.0):
                raise TimeoutError("the sim did not get to the reset in 10 s")
            if isinstance(result[0], Exception):
                raise result[0]
            return result
        return on_reset

    # ------------------------------------------------------------------ loop thread
    def _publish(self, out: Outgoing) -> None:
        for robot, msg in out:
            if isinstance(msg, Odometry):
                self._odom[robot].put(msg)
            else:
                self._scan[robot].put(msg)
        if self.runner.truth:
            truth, self.runner.truth = self.runner.truth, []
            for robot, msg in truth:
                self._truth[robot].put(msg)

        for robot, st in self.core.robots.items():
            if st.collided and robot not in self._collided:
                self._collided.add(robot)
                log.warning("%s collided with %s at (%.2f, %.2f), t=%.2f: stopped until reset",
                            robot, st.collided_with, st.x, st.y, self.core.t)
                # reported on the wire as a Replan with reason "collision" (README, wire format)
                self._collision[robot].put(Replan(stamp=self.core.t, goal_id="", reason="collision",
                                                  x=st.x, y=st.y, obstacles=np.zeros((0, 2), np.float32)))

    def _do_resets(self) -> bool:
        with self.pending.cond:
            todo, self.pending.resets = self.pending.resets, []
        for req, robot, done, result in todo:
            try:
                seed = None if req.seed < 0 else int(req.seed)
                start = req.start.tolist() if req.start.size else None
                goal = req.goal.tolist() if req.goal.size else None
                if goal is not None and len(goal) != 2:
                    raise ValueError(f"goal must be [x, y], got {goal}")
                out = self.runner.reset(seed, start, goal, robot if len(self.core.robots) > 1 else None)
                with self.pending.cond:  # commands sent before the reset do not carry over
                    for r in {r for r, _ in out}:
                        self.pending.raw[r].clear()
                self._collided -= {r for r, _ in out}
                self._publish(out)
                result.extend(m for r, m in out if r == robot)
                log.info("reset %s: seed=%s start=%s goal=%s", robot, seed, start, goal)
            except Exception as e:
                result.append(e)
            done.set()
        return bool(todo)

    def _take_commands(self, robot: str) -> list[Twist]:
        """Decode the cmd_vel payloads that arrived for a robot (call with pending.cond held)."""
        box = self.pending.raw[robot]
        if not box:
            return []
        raw, box[:] = list(box), []
        key = self.keys[robot].cmd_vel
        out = []
        for payload in raw:
            self.node.stats.received(key)
            try:
                tw = codec.decode(payload, Twist)
                check_twist(tw)  # absurd speeds or stamp: a BoundsError, counted and dropped
                out.append(tw)
            except codec.DecodeError as e:
                self.node.stats.rejected(key, e)  # counted, logged at most once a second
        return out

    def _apply_commands(self) -> None:
        with self.pending.cond:
            cmds = {r: self._take_commands(r) for r in self.keys}
        now = time.monotonic()
        for robot, tws in cmds.items():
            use = [tw for tw in tws if self.mux.offer(robot, tw.source, tw.v, tw.w, now)]
            if use:
                self.runner.command(robot, use[-1].v, use[-1].w)

    def _log_stats(self) -> None:
        """Per-key counters every stats period of wall time (Node.spin does this for other services)."""
        now = time.monotonic()
        if now >= self._next_stats:
            self._next_stats = now + self.stats_period
            self.node.log_stats()
            if self.stale_cmds:
                log.info("lockstep: %d cmd_vel ignored (seq answered no pending scan)", self.stale_cmds)
            if self.mux.overridden:
                log.info("teleop: %d cmd_vel of the controller overridden", self.mux.overridden)

    def _finished(self) -> bool:
        return self.node.stop_event.is_set() or (self.cfg.duration > 0 and self.core.t >= self.cfg.duration - 1e-9)

    def run(self) -> None:
        self.node.install_signal_handlers()
        if self._map_pub is not None:
            self._map_pub.put(self.core.occupancy_grid())
        self._publish(self.runner.reset(self.cfg.seed))
        log.info("sim %s: robots %s, clock %s%s", self.core.world.name, ", ".join(self.keys), self.cfg.clock,
                 f" x{self.cfg.rtf:g}" if self.cfg.clock == "realtime" else "")
        if self.cfg.clock == "lockstep":
            self._run_lockstep()
        else:
            self._run_realtime()

    def _run_realtime(self) -> None:
        period = self.runner.clock.tick / self.cfg.rtf
        next_t = time.monotonic()
        while not self._finished():
            self.node.guard(self._realtime_step)
            next_t += period
            delay = next_t - time.monotonic()
            if delay < -1.0:  # fell far behind (machine busy): do not try to catch up in a burst
                next_t = time.monotonic()
            elif delay > 0:
                self.node.stop_event.wait(delay)

    def _realtime_step(self) -> None:
        self._do_resets()
        self._apply_commands()
        self._publish(self.runner.tick())
        self._log_stats()

    def _run_lockstep(self) -> None:
        robots = list(self.keys)
        got: dict[str, Twist] = {}
        last_announce = time.monotonic()
        while not self._finished():
            self.node.beat()
            try:
                last_announce = self._lockstep_step(robots, got, last_announce)
            except Exception as e:  # counted and logged; pause so a lasting fault does not spin
                self.node.loop_error(e)
                self.node.stop_event.wait(0.05)

    def _lockstep_step(self, robots: list[str], got: dict[str, Twist], last_announce: float) -> float:
        """One iteration of the lockstep loop; returns the new time of the last (re-)announce."""
        if self._do_resets():
            got.clear()
        with self.pending.cond:
            for r in robots:
                for tw in self._take_commands(r):
                    if tw.source == TELEOP:  # not an answer: it replaces the answers while it holds
                        self.mux.offer(r, tw.source, tw.v, tw.w, time.monotonic())
                    elif tw.seq == self.runner.seq[r]:
                        got[r] = tw
                    else:  # an answer to an older scan (or a realtime controller): not this step's
                        self.stale_cmds += 1
            if len(got) < len(robots) and not self.pending.resets:
                self.pending.cond.wait(0.05)
                ready = False
            else:
                ready = len(got) == len(robots)
        if ready:
            now = time.monotonic()
            self._publish(self.runner.lockstep({r: self.mux.select(r, (tw.v, tw.w), now) for r, tw in got.items()}))
            got.clear()
            last_announce = time.monotonic()
        self._log_stats()
        if not ready and time.monotonic() - last_announce > self.cfg.announce_period:
            last_announce = time.monotonic()
            for r in robots:
                if r not in got:
                    self._scan[r].put(self.runner.last_scan[r])
        return last_announce

    def close(self) -> None:
        for sub in self._cmd_subs:
            try:
                sub.undeclare()
            except Exception:  # the session is already closed
                pass
        self.node.close()
        self.core.close()

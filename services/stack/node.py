"""The distributed runner: sim (lockstep), planner and controller as real processes, episodes driven
over zenoh. It follows the order of events of :mod:`services.stack.core`, so for the same seeds it
gives the same outcomes as the in-process runner:

reset the sim (query ``sim/reset``) -> send the Goal -> the planner plans from the first odometry ->
the controller, which held the first scan, drives; the episode ends on NavStatus "reached" /
"failed", on the sim's collision report (Replan reason "collision"), or when the odometry passes
the time limit (sim time).

Who acted (``pid_share``, ``override_share``): the driver also hears cmd_vel, and tallies the Twists
that answered the episode's scans (one per scan seq, stamps from the start up to the end) by their
``source``, the Twists the sim executed; the in-process runner tallies the same commands.
"""

from __future__ import annotations

import logging
import math
import socket
import threading
import time
import uuid
from dataclasses import dataclass, field

import numpy as np

from common.keys import Keys
from common.messages import (
    Goal,
    LaserScan,
    NavStatus,
    OccupancyGrid,
    Odometry,
    Path,
    Replan,
    ResetRequest,
    Twist,
)
from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session, request
from services.local_controller.core import CommandTally
from services.stack.core import DIRECT, ShortestPaths, Trace
from services.stack.metrics import Episode, EpisodeResult
from services.stack.supervisor import ServiceSpec, Supervisor, agv_argv

log = logging.getLogger("agv.eval")
CONTROL_PERIOD = 0.1


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


@dataclass
class _Inbox:
    """Everything the driver hears during one episode (filled by subscriber threads)."""

    cond: threading.Condition = field(default_factory=threading.Condition)
    odoms: list[Odometry] = field(default_factory=list)
    scans: list[LaserScan] = field(default_factory=list)
    statuses: list[NavStatus] = field(default_factory=list)
    replans: list[Replan] = field(default_factory=list)
    paths: list[Path] = field(default_factory=list)
    twists: list[Twist] = field(default_factory=list)
    recording: bool = False
    last_odom: Odometry | None = None
    arrived: dict[str, list[float]] = field(default_factory=dict)  # wall arrival times, per list

    def add(self, attr: str, msg) -> None:
        with self.cond:
            if attr == "odoms":
                self.last_odom = msg
            if self.recording:
                getattr(self, attr).append(msg)
                self.arrived.setdefault(attr, []).append(time.monotonic())
                self.cond.notify_all()

    def start(self) -> None:
        with self.cond:
            self.odoms, self.scans, self.statuses, self.replans, self.paths, self.twists = [], [], [], [], [], []
            self.arrived = {}
            self.recording = True

    def stop(self) -> None:
        with self.cond:
            self.recording = False


def plan_times_ms(statuses: list[NavStatus], status_t: list[float], paths: list[Path], path_t: list[float],
                  goal_id: str) -> list[float]:
    """The planner's time per plan as the driver sees it: from its "planning" NavStatus (sent just
    before it plans) to the Path that follows, both for ``goal_id`` (wall clock, ms). The Path has
    no field for it, and without this the distributed runner reported 0.0 where the planner logged
    its time. Both messages cross the same loopback from the planner's one thread, so the gap is
    the planning time plus a little delivery jitter (about a millisecond on a busy machine)."""
    starts = [t for st, t in zip(statuses, status_t, strict=True) if st.goal_id == goal_id and st.state == "planning"]
    out = []
    for path, t in zip(paths, path_t, strict=True):
        if path.goal_id != goal_id:
            continue
        before = [s for s in starts if s <= t]
        if before:
            out.append((t - before[-1]) * 1000.0)
            starts = [s for s in starts if s > before[-1]]
    return out


def _on_control_step(stamp: float) -> bool:
    k = stamp / CONTROL_PERIOD
    return abs(k - round(k)) < 1e-6


class DistributedStack:
    """Starts the three services on a private loopback rendezvous and namespace."""

    def __init__(self, world: str, planner: str = "sac", controller: str = "oddpg",
                 planner_weights: str | None = None, controller_weights: str | None = None,
                 ns: str | None = None, robot: str = "r0", startup_timeout: float = 60.0) -> None:
        from services.sim.world import load_world

        self.world = load_world(world)
        self.ns = ns or f"eval{uuid.uuid4().hex[:6]}"
        self.keys = Keys(self.ns, robot)
        self.endpoint = free_endpoint()
        self.session = open_session(ZenohOptions(listen=(self.endpoint,)))
        self.inbox = _Inbox()
        self._subs = [
            Subscriber(self.session, self.keys.odom, Odometry, lambda m, _k: self.inbox.add("odoms", m), QoS.EXPERIENCE),
            Subscriber(self.session, self.keys.laser_scan, LaserScan, lambda m, _k: self.inbox.add("scans", m),
                       QoS.EXPERIENCE),
            Subscriber(self.session, self.keys.nav_status, NavStatus, lambda m, _k: self.inbox.add("statuses", m)),
            Subscriber(self.session, self.keys.replan, Replan, lambda m, _k: self.inbox.add("replans", m)),
            Subscriber(self.session, self.keys.waypoints, Path, lambda m, _k: self.inbox.add("paths", m)),
            # reliable, as the controller sends it in lockstep: a lost Twist would go missing from the tally
            Subscriber(self.session, self.keys.cmd_vel, Twist, lambda m, _k: self.inbox.add("twists", m),
                       QoS.EXPERIENCE),
        ]
        self.goal_pub = Publisher(self.session, self.keys.goal, Goal)
        self.direct = planner == DIRECT
        common = ["--ns", self.ns, "--robot", robot, "--connect", self.endpoint]
        specs = [ServiceSpec("sim", agv_argv("sim", "--world", world, "--clock", "lockstep", *common))]
        if not self.direct:
            pw = ["--weights", planner_weights] if planner_weights else []
            specs.append(ServiceSpec("planner", agv_argv("planner", "--algo", planner, *pw, *common)))
        cw = ["--weights", controller_weights] if controller_weights else []
        specs.append(ServiceSpec("controller", agv_argv("controller", "--algo", controller, "--lockstep", *cw,
                                                         *common)))
        self.supervisor = Supervisor(specs)
        self.supervisor.start_all()
        self.path_pub = Publisher(self.session, self.keys.waypoints, Path) if self.direct else None
        self._wait_alive(["sim", "local_controller"] + ([] if self.direct else ["global_planner"]), startup_timeout)
        # a liveliness token appears before the node's subscribers: wait until ours are matched
        for pub in (self.path_pub,) if self.direct else (self.goal_pub,):
            if not pub.wait_matched(startup_timeout):
                raise RuntimeError(f"nobody subscribes {pub.key} after {startup_timeout:.0f} s")
        grid = self._fetch_map()
        self.grid_msg = grid
        self.shortest = ShortestPaths(grid)

    def _wait_alive(self, services: list[str], timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            alive = {str(r.ok.key_expr).split("/")[2] for r in self.session.liveliness().get(
                self.keys.alive_all, timeout=1.0) if r.ok is not None}
            if set(services) <= alive:
                return
            for c in self.supervisor.children:
                if c.proc is not None and c.proc.poll() is not None:
                    raise RuntimeError(f"{c.spec.name} exited with status {c.proc.returncode} during start-up")
            time.sleep(0.2)
        raise RuntimeError(f"services did not come up in {timeout:.0f} s: {services}")

    def _fetch_map(self) -> OccupancyGrid:
        for _ in range(50):
            replies = [m for m in request(self.session, self.keys.map, timeout=2.0) if isinstance(m, OccupancyGrid)]
            if replies:
                return replies[0]
            time.sleep(0.1)
        raise RuntimeError("the sim did not serve the map")

    def close(self) -> None:
        self.supervisor.stop_all()
        for s in self._subs:
            s.close()
        self.goal_pub.close()
        if self.path_pub is not None:
            self.path_pub.close()
        self.session.close()

    # ------------------------------------------------------------------ one episode
    def reset(self, ep: Episode) -> Odometry:
        """Reset the sim (seed, start); returns the first odometry."""
        req = ResetRequest(seed=ep.seed, start=np.asarray(ep.start, np.float32), goal=np.asarray(ep.goal, np.float32))
        first = [m for m in request(self.session, self.keys.sim_reset, req, timeout=15.0) if isinstance(m, Odometry)]
        if not first:
            raise RuntimeError("the sim did not answer the reset")
        time.sleep(0.05)  # let the planner take the first odometry before the goal
        return first[0]

    def navigate(self, goal: tuple[float, float], time_limit: float, wall_timeout: float | None = None,
                 on_status=None, t0: float | None = None) -> tuple[str, str, float]:
        """Send a goal and wait for its outcome: (goal_id, outcome, sim time at the end)."""
        goal_id = uuid.uuid4().hex[:8]
        self._goal = (float(goal[0]), float(goal[1]))
        self._t0 = self._last_stamp() if t0 is None else t0
        self.inbox.start()
        if self.direct:
            assert self.path_pub is not None
            self.path_pub.put(Path(0.0, goal_id, DIRECT, "ok", np.asarray([self._goal], np.float32)))
        else:
            self.goal_pub.put(Goal(0.0, goal_id, self._goal[0], self._goal[1]))
        outcome, t_end = self._wait_outcome(goal_id, time_limit, wall_timeout or 30.0 + 10.0 * time_limit, on_status)
        self._catch_up(t_end)
        self.inbox.stop()
        return goal_id, outcome, t_end

    def run_episode(self, ep: Episode, time_limit: float, trace: Trace | None = None,
                    wall_timeout: float | None = None) -> EpisodeResult:
        odom0 = self.reset(ep)
        goal_id, outcome, t_end = self.navigate(ep.goal, time_limit, wall_timeout, t0=odom0.stamp)
        return self._result(ep, goal_id, odom0, outcome, t_end, trace)

    def _wait_outcome(self, goal_id: str, time_limit: float, wall_timeout: float, on_status=None) -> tuple[str, float]:
        end = time.monotonic() + wall_timeout
        ib = self.inbox
        seen = {"s": 0, "r": 0, "o": 0}
        with ib.cond:
            while True:
                for st in ib.statuses[seen["s"]:]:
                    if on_status is not None and st.goal_id == goal_id:
                        on_status(st)
                    if st.goal_id == goal_id and st.state in ("reached", "failed"):
                        if st.stamp >= self._t0 + time_limit - 1e-9:
                            return "timeout", st.stamp
                        if st.state == "reached":
                            return "reached", st.stamp
                        return ("collision" if "collision" in st.detail else "no_path"), st.stamp
                seen["s"] = len(ib.statuses)
                for rp in ib.replans[seen["r"]:]:
                    if rp.reason == "collision":
                        return "collision", math.ceil(rp.stamp / CONTROL_PERIOD - 1e-6) * CONTROL_PERIOD
                    if self.direct and rp.goal_id == goal_id and self.path_pub is not None:
                        # --planner direct: the driver is the planner; it answers a replan with the goal
                        self.path_pub.put(Path(rp.stamp, goal_id, DIRECT, "ok", np.asarray([self._goal], np.float32)))
                seen["r"] = len(ib.replans)
                for od in ib.odoms[seen["o"]:]:
                    if od.stamp >= self._t0 + time_limit - 1e-9 and _on_control_step(od.stamp):
                        return "timeout", od.stamp
                seen["o"] = len(ib.odoms)
                left = end - time.monotonic()
                if left <= 0:
                    log.warning("episode gave no outcome in %.0f s of wall time: counted as a timeout", wall_timeout)
                    return "timeout", ib.odoms[-1].stamp if ib.odoms else 0.0
                ib.cond.wait(min(left, 0.5))

    def _catch_up(self, t_end: float, timeout: float = 5.0) -> None:
        """The outcome (from the controller) can overtake the sim's last odometry and scans (other
        publishers, other subscriber threads): wait until both streams reached ``t_end``, and the
        controller's Twists the last command before it."""
        ib = self.inbox

        def caught_up() -> bool:
            last_cmd = t_end - CONTROL_PERIOD - 1e-9
            return (all(lst and lst[-1].stamp >= t_end - 1e-9 for lst in (ib.odoms, ib.scans))
                    and (t_end <= self._t0 + 1e-9 or any(tw.stamp >= last_cmd for tw in ib.twists)))

        with ib.cond:
            ib.cond.wait_for(caught_up, timeout)

    def run_mission(self, start: tuple[float, float, float], goals: list[tuple[float, float]], time_limit: float,
                    seed: int = 0, on_status=None, traces: list[Trace] | None = None) -> list[EpisodeResult]:
        """One reset, then the goals in order from wherever the robot is (the demo)."""
        pose = self.reset(Episode(start, goals[0], seed))
        results = []
        for g in goals:
            trace = Trace() if traces is not None else None
            goal_id, outcome, t_end = self.navigate(g, time_limit, on_status=on_status, t0=pose.stamp)
            ep = Episode((pose.x, pose.y, pose.theta), g, seed)
            results.append(self._result(ep, goal_id, pose, outcome, t_end, trace))
            if traces is not None:
                traces.append(trace)
            with self.inbox.cond:
                last = [o for o in self.inbox.odoms if o.stamp <= t_end + 1e-9]
            pose = last[-1] if last else pose
            if outcome == "collision":
                break  # the sim holds a collided robot until a reset
        return results

    def _last_stamp(self) -> float:
        with self.inbox.cond:
            return self.inbox.last_odom.stamp if self.inbox.last_odom is not None else 0.0

    def _result(self, ep: Episode, goal_id: str, odom0: Odometry, outcome: str, t_end: float,
                trace: Trace | None) -> EpisodeResult:
        from services.sim.world import clearance

        ib = self.inbox
        t0 = odom0.stamp
        odoms = [o for o in ib.odoms if _on_control_step(o.stamp) and t0 < o.stamp <= t_end + 1e-9]
        scans = [s for s in ib.scans if t0 < s.stamp <= t_end + 1e-9]
        driven, prev = 0.0, odom0
        for o in odoms:
            driven += math.hypot(o.x - prev.x, o.y - prev.y)
            prev = o
        radius = 0.2
        by_stamp = {round(o.stamp, 6): o for o in odoms}
        min_clear = math.inf
        for s in scans:
            o = by_stamp.get(round(s.stamp, 6))
            if o is None:
                continue
            r = np.asarray(s.ranges)
            r = r[np.isfinite(r)]
            laser = float(r.min()) - radius if r.size else math.inf
            min_clear = min(min_clear, laser, clearance(self.world, o.x, o.y) - radius)
        replans = sum(1 for rp in ib.replans if rp.goal_id == goal_id and rp.reason != "collision")
        if trace is not None:
            trace.poses += [(o.x, o.y) for o in odoms]
            trace.plans += [np.asarray(p.points) for p in ib.paths if p.goal_id == goal_id]
        times = plan_times_ms(ib.statuses, ib.arrived.get("statuses", []), ib.paths, ib.arrived.get("paths", []), goal_id)
        plan_ms = float(np.mean(times)) if times else math.nan  # nan: no plan seen (direct); null in JSON
        tally = executed_tally(ib.twists, t0, t_end)
        return EpisodeResult(outcome=outcome, time=float(t_end - t0), path_length=driven,
                             shortest_length=self.shortest(ep.start, ep.goal), replans=replans,
                             min_clearance=min_clear, plan_ms=plan_ms, seed=ep.seed, start=tuple(ep.start),
                             goal=tuple(ep.goal),  # type: ignore[arg-type]
                             commands=tally.commands, pid_share=tally.pid_share,
                             override_share=tally.override_share)


def executed_tally(twists: list[Twist], t0: float, t_end: float) -> CommandTally:
    """The commands the sim executed between ``t0`` and ``t_end``, by source: the Twists answering
    scans stamped in [t0, t_end) (the one answering the last scan is not executed in the episode),
    the latest per scan seq (a re-announced scan gets its answer again); watchdog stops (seq -1)
    answer no scan, and the lockstep sim does not step on them."""
    by_seq = {tw.seq: tw for tw in twists if tw.seq >= 0 and t0 - 1e-9 <= tw.stamp < t_end - 1e-9}
    tally = CommandTally()
    for tw in by_seq.values():
        tally.add(tw.source)
    return tally

"""The controller's path from a LaserScan's bytes to the Twist's put, stage by stage (JSON on stdout).

The real objects in one process: the node (:class:`ControllerNode` on a loopback zenoh session with
no peer, so a put is the encode and zenoh's local work, not the network: that is the raw ping-pong
of bench/stack.py), its follower, observation builder, mover tracker and shield, and the controller
(``--algo``, shipped weights). Each stage is timed by wrapping the real method, per scan; the figures
are the p50 of each stage's time per scan (a stage that does not run on a scan counts 0 for it),
with the nesting below. The inputs are bench/stack.py's: a 360-beam scan of 4 m returns, odometry
driving at 0.3 m/s along a straight path, so the follower stays "driving" and the policy runs.
``--scan random`` uses bench/controller.py's random scans instead (the mover tracker has segments).

    decode, check_scan              what the transport's worker does before the handler (codec, bounds)
    handle_scan                     the node's handler, all of it
      odom_for                        the odometry matching the scan (here: already there)
      step                            WaypointFollower.step
        push_scan                       bin the beams (common/observation.py)
        movers                          MoverTracker.update
        command                         state build + the controller
          obs_build                       the 124 values
          act                             Controller.act: PID, actor, Q-filter (critic)
            pid / actor / critic
        safety_cap                      front stop + braking cap
        shield                          MoverShield (and the tracker's lane memory)
        status                          NavStatus, when due
      cmd_put                         the Twist: encode + put
      status_put                      NavStatus, when due

    python bench/controller_path.py [--n 2000] [--algo oddpg] [--scan ring|random] [--clock wall|cpu]

Figures (issue 15, us per scan, p50 of 2000 scans, oddpg, ring; median of 3 rounds alternating the
two trees on this 2-core machine at load 7-10, so absolute values are ~1.5x a quiet machine's):

    stage          before (4bfad5e)   after
    decode               27              12   (codec: another change, f6ae8a4)
    check_scan           17              12
    push_scan            29              17   bin_scan: fmin, np.add.reduce, no copy
    movers               44              17   no trigonometry with nothing in reach
    obs_build            10               7
    pid                  28               5   scalar clips without numpy
    actor               184              19   numpy forward (npmlp.py) instead of torch
    critic              182              44   numpy, the Q-filter's two rows built in place
    act (all)           477              76
    safety_cap           84               6   cached cos/sin, open-space bound skips the braking cap
    step                736             159
    cmd_put              21              11   encode + zenoh put (no peer here)
    total               842             212

Session 10 (c84e004 against b9f1447, the least of 12 runs each, alternating; a shared machine):
decode 11.2 -> 6.6 (msgspec), critic 40 -> 35 (the Q-filter's two (obs, a) as the two columns of one
array: each layer W @ X on the weights as torch stores them), cmd_put 8.8 -> 6.9, total 187 -> 172.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench._util import emit  # noqa: E402
from bench.transport import _free_endpoint  # noqa: E402


class StageTimer:
    """Wraps methods of live objects; accumulates each label's ns until :meth:`lap` closes a scan."""

    def __init__(self, clock: Callable[[], int] = time.perf_counter_ns) -> None:
        self.clock = clock
        self._now: dict[str, int] = defaultdict(int)
        self.laps: list[dict[str, int]] = []

    def wrap(self, label: str, obj: Any, attr: str) -> None:
        if obj is None or not hasattr(obj, attr):
            return  # this controller has no such stage
        fn = getattr(obj, attr)
        acc, clock = self._now, self.clock

        def timed(*a: Any, **k: Any) -> Any:
            t0 = clock()
            try:
                return fn(*a, **k)
            finally:
                acc[label] += clock() - t0

        setattr(obj, attr, timed)

    def time(self, label: str, fn: Callable[[], Any]) -> Any:
        t0 = self.clock()
        try:
            return fn()
        finally:
            self._now[label] += self.clock() - t0

    def lap(self, keep: bool) -> None:
        if keep:
            self.laps.append(dict(self._now))
        self._now.clear()

    def p50_us(self, labels: list[str]) -> dict[str, float]:
        return {k: round(float(np.percentile([lap.get(k, 0) for lap in self.laps], 50)) / 1e3, 1) for k in labels}


LABELS = ["decode", "check_scan", "handle_scan", "odom_for", "step", "push_scan", "movers", "command",
          "obs_build", "act", "pid", "actor", "critic", "safety_cap", "shield", "status", "cmd_put", "status_put",
          "total"]


def instrument(node: Any, t: StageTimer) -> None:
    f = node.follower
    ctrl = f.controller
    t.wrap("handle_scan", node, "_handle_scan")
    t.wrap("odom_for", node, "_odom_for")
    t.wrap("cmd_put", node.cmd, "put")
    t.wrap("status_put", node.status, "put")
    t.wrap("step", f, "step")
    t.wrap("push_scan", f.builder, "push_scan")
    t.wrap("movers", f.tracker, "update")
    t.wrap("command", f, "_command")
    t.wrap("obs_build", f.builder, "build")
    t.wrap("act", ctrl, "act")
    t.wrap("pid", getattr(ctrl, "pid", None), "track")
    # the policy's forward passes: the numpy copy at run time (services/local_controller/npmlp.py),
    # or the torch agent's where a controller has none
    policy = getattr(ctrl, "policy", None)
    t.wrap("actor", policy if policy is not None else getattr(ctrl, "agent", None), "act")
    if policy is not None and hasattr(policy, "q_pair"):
        t.wrap("critic", policy, "q_pair")
    else:
        t.wrap("critic", policy if policy is not None else getattr(ctrl, "agent", None), "q")
    t.wrap("safety_cap", f, "_safety_cap")
    t.wrap("shield", f, "_shielded")
    t.wrap("status", f, "_status")


def run(n: int, algo: str, scan_kind: str, clock: str = "wall", warmup: int = 200) -> dict:
    from common import codec
    from common import messages as m
    from common.bounds import check_scan
    from common.keys import Keys
    from common.transport import ZenohOptions
    from services.local_controller.core import make_controller
    from services.local_controller.node import ControllerNode

    keys = Keys(f"bcp{os.getpid()}")
    node = ControllerNode(make_controller(algo), ZenohOptions(listen=(_free_endpoint(),)), keys)
    try:
        node._on_path(m.Path(0.0, "bench", "bench", "ok", np.array([[0.0, 0.0], [1000.0, 0.0]], np.float32)),
                      keys.waypoints)
        rng = np.random.default_rng(0)
        if scan_kind == "random":
            bank = rng.uniform(0.3, 12.0, size=(64, 360)).astype(np.float32)
            bank[:, ::50] = np.inf
        else:
            bank = np.full((1, 360), 4.0, np.float32)
        t = StageTimer(time.thread_time_ns if clock == "cpu" else time.perf_counter_ns)
        instrument(node, t)
        for i in range(n + warmup):
            stamp = 0.1 * (i + 1)
            scan = m.LaserScan(stamp, i + 1, -math.pi / 2 + math.pi / 720, math.pi / 2 - math.pi / 720,
                               math.pi / 360, 0.2, 10.0, bank[i % len(bank)])
            payload = codec.encode(scan)  # the sim's side: not timed
            node._on_odom(m.Odometry(stamp, 0.03 * i, 0.0, 0.0, 0.3, 0.0), keys.odom)
            t0 = t.clock()
            msg = t.time("decode", lambda p=payload: codec.decode(p, m.LaserScan))
            t.time("check_scan", lambda s=msg: check_scan(s))
            node._on_scan(msg, keys.laser_scan)
            t._now["total"] += t.clock() - t0
            t.lap(i >= warmup)
        return {"algo": algo, "scan": scan_kind, "clock": clock, "n": n, "p50_us": t.p50_us(LABELS),
                "mean_total_us": round(float(np.mean([lap["total"] for lap in t.laps])) / 1e3, 1),
                "decisions": node.decisions}
    finally:
        node.close()


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--algo", default="oddpg")
    ap.add_argument("--scan", choices=["ring", "random"], default="ring")
    ap.add_argument("--clock", choices=["wall", "cpu"], default="wall",
                    help="cpu: this thread's CPU time (steadier on a loaded machine; each reading costs ~1 us)")
    a = ap.parse_args()
    emit(run(a.n, a.algo, a.scan, a.clock))


if __name__ == "__main__":
    main()

"""Whole-stack figures (issue: Whole stack, Performance).

1. Control latency, realtime mode: this process plays the sim (publishes Odometry + a 360-beam
   LaserScan, as `agv sim` does) and times until the Twist echoing the scan's seq arrives from a real
   `agv controller` process (with a path to drive, so the policy runs). Baseline in the same run: a
   raw zenoh ping-pong of the same payload sizes (scan bytes out, twist bytes back) with a bare
   echo process, timed in alternating blocks of 50 round trips with the controller's so that both see
   the same load. Target: p50 <= 2x raw. Measured (issue 15, `--only latency`, n 1000, 3 runs each,
   alternating with the tree before the work, 4bfad5e, on a 2-core machine at load 5-7): raw p50
   156-179 us; scan_to_cmd_vel p50 498-669 us, ratio 3.2 / 3.6 / 4.2 (median 3.6), against
   1082-3679 us, ratio 6.5 / 19.9 / 23.2 before. Short of 2x: the controller's own path is ~210 us
   per scan in-process (bench/controller_path.py), more than a raw round trip; bench/stack_path.py
   stamps the live path stage by stage (the controller's work after a wake is ~220 us). Session 10
   (c84e004: msgspec codec, the Q-filter's critic on the stored weights), 14 runs each alternating
   with b9f1447 on a shared machine (load 2-7): ratio 2.91-3.97 (median 3.29) -> 2.82-3.43 (median
   3.09), raw p50 175-277 us, scan_to_cmd_vel p50 520-789 us (median 657).
2. Episode wall time: the same episodes in-process (NavStack) and distributed in lockstep
   (DistributedStack, real processes). Target: distributed <= 3x in-process.
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import subprocess
import sys
import threading
import time
import uuid

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench._util import emit, percentiles  # noqa: E402
from bench.transport import _free_endpoint  # noqa: E402


def raw_echo(endpoint: str, ns: str, reply_size: int, ready) -> None:
    import zenoh

    from common.transport import ZenohOptions, open_session

    s = open_session(ZenohOptions(connect=(endpoint,)))
    pub = s.declare_publisher(f"{ns}/raw/pong", express=True)
    sub = s.declare_subscriber(f"{ns}/raw/ping", zenoh.handlers.FifoChannel(64))
    reply = b"x" * reply_size
    ready.set()
    while True:
        sub.recv()
        pub.put(reply)


def sim_side(s, keys):
    """The sim's publishers for a controller under test (odometry, scans), once the controller
    subscribes, with a straight 100 m path sent so that it drives."""
    from common import messages as m
    from common.transport import Publisher, QoS

    odom = Publisher(s, keys.odom, m.Odometry, QoS.SENSOR)
    scans = Publisher(s, keys.laser_scan, m.LaserScan, QoS.SENSOR)
    path = Publisher(s, keys.waypoints, m.Path, QoS.COMMAND)
    assert scans.wait_matched(60) and path.wait_matched(60)
    time.sleep(0.5)
    path.put(m.Path(0.0, "bench", "bench", "ok", np.array([[0.0, 0.0], [100.0, 0.0]], np.float32)))
    time.sleep(0.3)
    return odom, scans


def control_latency(n: int, algo: str, warmup: int = 100, block: int = 50) -> dict:
    import zenoh

    from common import codec
    from common import messages as m
    from common.keys import Keys
    from common.transport import QoS, Subscriber, ZenohOptions, open_session

    endpoint = _free_endpoint()
    ns = f"bst{uuid.uuid4().hex[:6]}"
    keys = Keys(ns)
    s = open_session(ZenohOptions(listen=(endpoint,)))
    ranges = np.full(360, 4.0, np.float32)

    def scan(seq: int, t: float) -> m.LaserScan:
        return m.LaserScan(t, seq, -math.pi / 2 + math.pi / 720, math.pi / 2 - math.pi / 720, math.pi / 360,
                           0.2, 10.0, ranges)

    twist_bytes = len(codec.encode(m.Twist(0.0, 0.5, 0.1, 12345)))
    scan_bytes = len(codec.encode(scan(1, 0.0)))

    # raw baseline: a bare echo process
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    echo = ctx.Process(target=raw_echo, args=(endpoint, ns, twist_bytes, ready), daemon=True)
    echo.start()
    ready.wait(60)
    rp = s.declare_publisher(f"{ns}/raw/ping", express=True)
    rs = s.declare_subscriber(f"{ns}/raw/pong", zenoh.handlers.FifoChannel(64))
    while not rp.matching_status.matching:
        time.sleep(0.01)
    payload = codec.encode(scan(1, 0.0))

    # the real controller
    env = dict(os.environ, AGV_ZENOH_RENDEZVOUS=endpoint)
    ctrl = subprocess.Popen([sys.executable, "-m", "services.cli", "controller", "--algo", algo, "--ns", ns,
                             "--connect", endpoint, "--log-level", "WARNING"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    got = threading.Event()
    want = [-1]
    arrived = [0.0]
    driving = [0]

    def on_twist(tw: m.Twist, _k: str) -> None:
        if tw.seq == want[0]:
            driving[0] += tw.v != 0.0 or tw.w != 0.0  # a stopped follower would answer zeros
            arrived[0] = time.perf_counter()  # decoded in the sim's own subscriber thread: it has arrived
            got.set()

    Subscriber(s, keys.cmd_vel, m.Twist, on_twist, QoS.COMMAND)
    odom, scans = sim_side(s, keys)

    def raw_once() -> float:
        t0 = time.perf_counter()
        rp.put(payload)
        rs.recv()
        return time.perf_counter() - t0

    def controller_once(i: int) -> float | None:
        t = 0.1 * (i + 1)
        # driving at 0.3 m/s along the path, so the follower stays "driving" and the policy runs
        odom.put(m.Odometry(t, 0.03 * i, 0.0, 0.0, 0.3, 0.0))
        msg = scan(i + 1, t)
        want[0] = i + 1
        got.clear()
        t0 = time.perf_counter()
        scans.put(msg)  # the encode is timed, as the sim's is part of its latency
        return arrived[0] - t0 if got.wait(2.0) else None

    # in alternating blocks of `block` round trips each: a shared machine's load drifts over a run, and
    # timed one after the other (all raw, then all controller) the two saw different loads (ratios
    # 3.8 to 10 within minutes on a busy 2-core machine); back to back within a block as before, so
    # neither starts while the other's trailing work still runs, except at a block's first trip
    raw, lat = [], []
    i = 0
    while i < n + warmup:
        k = min(block, n + warmup - i)
        raws = [raw_once() for _ in range(k)]
        ctrls = [controller_once(j) for j in range(i, i + k)]
        if i >= warmup:
            raw.extend(raws)
            lat.extend(c for c in ctrls if c is not None)
        i += k
    echo.kill()
    ctrl.terminate()
    ctrl.wait(10)
    s.close()
    r, c = percentiles(raw), percentiles(lat)
    return {"scan_bytes": scan_bytes, "twist_bytes": twist_bytes, "controller": algo, "raw_zenoh": r,
            "scan_to_cmd_vel": c, "p50_ratio_to_raw": round(c["p50_us"] / r["p50_us"], 2), "target_ratio": 2.0,
            "nonzero_answers": round(driving[0] / max(1, n + warmup), 3)}


def episode_walltime(episodes: int, planner: str, controller: str) -> dict:
    from services.stack.core import NavStack
    from services.stack.metrics import load_scenarios
    from services.stack.node import DistributedStack
    from services.stack.scenarios import resolve_scenarios

    scen = load_scenarios(resolve_scenarios("arena"))
    eps = scen.episodes[:episodes]
    local = NavStack(scen.world, planner, controller)
    t0 = time.perf_counter()
    a = [local.run_episode(e, scen.time_limit) for e in eps]
    t_in = time.perf_counter() - t0
    local.close()
    dist = DistributedStack(scen.world, planner, controller)
    t0 = time.perf_counter()
    b = [dist.run_episode(e, scen.time_limit) for e in eps]
    t_d = time.perf_counter() - t0
    dist.close()
    steps = sum(round(r.time / 0.1) for r in a)
    same = sum(x.outcome == y.outcome and abs(x.path_length - y.path_length) < 1e-6 for x, y in zip(a, b, strict=True))
    return {"episodes": len(eps), "planner": planner, "controller": controller, "control_steps": steps,
            "in_process_s": round(t_in, 2), "distributed_s": round(t_d, 2), "ratio": round(t_d / t_in, 2),
            "target_ratio": 3.0, "identical_episodes": same}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--planner", default="sac")
    ap.add_argument("--controller", default="oddpg")
    ap.add_argument("--only", choices=["latency", "walltime"], default=None)
    a = ap.parse_args()
    out = {}
    if a.only in (None, "latency"):
        out["control_latency"] = control_latency(a.n, a.controller)
    if a.only in (None, "walltime"):
        out["episode_walltime"] = episode_walltime(a.episodes, a.planner, a.controller)
    emit(out)


if __name__ == "__main__":
    main()

"""Where scan -> cmd_vel's time goes through a live controller process (issue 15; JSON on stdout).

bench/stack.py gives the total next to a raw ping-pong; this runs the same exchange (this process
plays the sim: Odometry + a 360-beam LaserScan of 4 m returns along a straight path, the Twist that
echoes the scan's seq back) against a :class:`ControllerNode` in a spawned process built as
`agv controller` builds it (oddpg, gc frozen), with ``time.perf_counter_ns`` stamps (CLOCK_MONOTONIC:
one clock for both processes) on the real objects' methods, so the hops between processes are
measured too. Stages, p50 us per scan:

    scan_hop              LaserScan encode + put -> the controller's scan worker starts decoding
    ctrl_decode           codec.decode of the scan
    ctrl_check            check_scan (bounds), the node's lock, the handler's first lines
    ctrl_odom             the odometry for the scan (poll, decode, check)
    ctrl_step             WaypointFollower.step (bins, movers, state, actor + critic + PID, caps)
    twist_hop             Twist encode + put -> the sim's Twist worker starts decoding
    ctrl_rest             the rest of the handler (bookkeeping, a NavStatus when due)
    sim_decode            codec.decode of the Twist
    total                 the scan's encode starts -> the Twist is decoded

A hop runs from the put's start: on a loaded machine the receiving side often runs while the
sending thread is still inside put, so put and wire cannot be told apart.

The in-process figure of each step (bench/controller_path.py) runs scans back to back, with the
caches warm; here each runs as a scan meets it, after a thread wake.

    python bench/stack_path.py [--n 1000]
"""

from __future__ import annotations

import argparse
import math
import multiprocessing as mp
import os
import sys
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench._util import emit  # noqa: E402
from bench.stack import sim_side  # noqa: E402
from bench.transport import _free_endpoint  # noqa: E402

ns = time.perf_counter_ns
CTRL = ("dec0", "dec1", "h0", "odom0", "odom1", "step0", "step1", "put0", "put1", "h1")


def _stamp(rec: dict[str, int], before: str, after: str, fn: Callable[..., Any]) -> Callable[..., Any]:
    def timed(*a: Any, **k: Any) -> Any:
        rec[before] = ns()
        try:
            return fn(*a, **k)
        finally:
            rec[after] = ns()
    return timed


def _subscriber(node: Any, key: str) -> Any:
    return next(e for e in node._entities if getattr(e, "key", None) == key and hasattr(e, "_decode"))


def _controller(endpoint: str, prefix: str, ready, stop, out: str) -> None:
    import gc

    from common.keys import Keys
    from common.transport import ZenohOptions
    from services.local_controller.core import make_controller
    from services.local_controller.node import ControllerNode

    keys = Keys(prefix)
    node = ControllerNode(make_controller("oddpg"), ZenohOptions(connect=(endpoint,)), keys)
    rows: list[tuple[int, ...]] = []
    rec: dict[str, int] = {}
    sub = _subscriber(node.node, keys.laser_scan)
    sub._decode = _stamp(rec, "dec0", "dec1", sub._decode)
    inner = sub._handler

    def handler(msg: Any, key: str) -> None:  # check_scan, then _on_scan
        rec.clear()
        rec["h0"] = ns()
        inner(msg, key)
        rec["h1"] = ns()
        if "step0" in rec and "dec0" in rows_pending:
            rows.append((msg.seq, rows_pending["dec0"], rows_pending["dec1"],
                         *(rec.get(k, 0) for k in CTRL[2:])))

    rows_pending: dict[str, int] = {}
    dec = sub._decode

    def decode(payload: bytes) -> Any:
        m = dec(payload)
        rows_pending["dec0"], rows_pending["dec1"] = rec["dec0"], rec["dec1"]
        return m
    sub._decode = decode
    sub._handler = handler
    node._odom_for = _stamp(rec, "odom0", "odom1", node._odom_for)
    node.follower.step = _stamp(rec, "step0", "step1", node.follower.step)
    node.cmd.put = _stamp(rec, "put0", "put1", node.cmd.put)
    gc.collect()
    gc.freeze()
    ready.set()
    stop.wait(600)
    np.save(out, np.array(rows, dtype=np.int64))
    node.close()


def main() -> None:
    from common import messages as m
    from common.keys import Keys
    from common.transport import QoS, Subscriber, ZenohOptions, open_session

    ap = argparse.ArgumentParser()
    ap.add_argument("--n", type=int, default=1000)
    ap.add_argument("--warmup", type=int, default=100)
    a = ap.parse_args()
    endpoint, prefix = _free_endpoint(), f"spath{os.getpid()}"
    keys = Keys(prefix)
    s = open_session(ZenohOptions(listen=(endpoint,)))
    ctx = mp.get_context("spawn")
    ready, stop = ctx.Event(), ctx.Event()
    out = f"/tmp/stack_path_{os.getpid()}.npy"
    proc = ctx.Process(target=_controller, args=(endpoint, prefix, ready, stop, out))
    proc.start()
    ready.wait(120)
    ranges = np.full(360, 4.0, np.float32)
    got = threading.Event()
    want = [-1]
    sim: dict[int, tuple[int, int, int, int]] = {}
    t_dec = [0, 0]
    sent = [0, 0]

    def on_twist(tw: m.Twist, _k: str) -> None:
        if tw.seq == want[0]:
            sim[tw.seq] = (sent[0], sent[1], t_dec[0], ns())
            got.set()

    tsub = Subscriber(s, keys.cmd_vel, m.Twist, on_twist, QoS.COMMAND)
    dec = tsub._decode

    def decode(payload: bytes) -> Any:
        t_dec[0] = ns()
        return dec(payload)
    tsub._decode = decode
    odom, scans = sim_side(s, keys)
    for i in range(a.n + a.warmup):
        t = 0.1 * (i + 1)
        odom.put(m.Odometry(t, 0.03 * i, 0.0, 0.0, 0.3, 0.0))
        msg = m.LaserScan(t, i + 1, -math.pi / 2 + math.pi / 720, math.pi / 2 - math.pi / 720, math.pi / 360,
                          0.2, 10.0, ranges)
        want[0] = i + 1
        got.clear()
        sent[0] = ns()
        scans.put(msg)
        sent[1] = ns()
        got.wait(2.0)
    stop.set()
    proc.join(30)
    rows = np.load(out)
    os.remove(out)
    tsub.close()
    s.close()
    names = ("scan_hop", "ctrl_decode", "ctrl_check", "ctrl_odom", "ctrl_step", "twist_hop", "ctrl_rest",
             "sim_decode", "total")
    st: dict[str, list[int]] = {k: [] for k in names}
    for seq, dec0, dec1, h0, o0, o1, s0, s1, p0, p1, h1 in rows:
        if seq <= a.warmup or seq not in sim:
            continue
        t0, _t1, d0, d1 = sim[seq]
        vals = (dec0 - t0, dec1 - dec0, o0 - h0, o1 - o0, s1 - s0, d0 - p0,
                (h1 - h0) - (o0 - h0) - (o1 - o0) - (s1 - s0) - (p1 - p0), d1 - d0, d1 - t0)
        for k, v in zip(names, vals, strict=True):
            st[k].append(v)
    emit({"n": len(st["total"]), "p50_us": {k: round(float(np.median(v)) / 1e3, 1) for k, v in st.items()}})


if __name__ == "__main__":
    main()

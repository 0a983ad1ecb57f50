"""Where a typed LaserScan round trip's time goes, next to a raw one (issue 15; JSON on stdout).

bench/transport.py gives the totals; this stamps each stage of the same ping-pong with
``time.perf_counter_ns`` in both processes (CLOCK_MONOTONIC: one clock for the whole machine, so the
hops between processes are measured too) and reads every thread's CPU time per round trip from
/proc/<pid>/task/<tid>/schedstat (ns on the CPU, ns waiting for one). Two variants, interleaved in
rounds so that the machine's load falls on both alike:

- ``bytes``: the pre-encoded 1618 bytes out, the echo puts back the bytes it got (what the raw
  baseline and the helpers' raw mode do);
- ``typed``: the same loops with the typed helpers' codec calls (``codec.encode`` before each put,
  ``codec.decode`` after each receive), as a node's Subscriber worker and Publisher do.

Both sides receive as ``Subscriber._run`` does (``recv()`` on zenoh's FIFO handler, the key and
``payload.to_bytes()``) on one Python thread per process, so nothing else in either process wants
the GIL: the difference between the two rows is the codec and what it does to the rest.

    python bench/transport_path.py [--rounds 6] [--per-round 300]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench._util import emit  # noqa: E402
from bench.transport import _free_endpoint, _scan  # noqa: E402

MODES = ("bytes", "typed")
WARMUP = 30  # per round
ns = time.perf_counter_ns


def _echo(endpoint: str, prefix: str, ready, out: str) -> None:
    """The far side: one thread per variant, stamping receive, decode, encode and put."""
    import zenoh

    from common import codec
    from common import messages as m
    from common.transport import QoS, ZenohOptions, _publisher_kwargs, open_session

    s = open_session(ZenohOptions(connect=(endpoint,)))
    rec: dict[str, list[tuple[int, ...]]] = {}

    def loop(mode: str) -> None:
        pub = s.declare_publisher(f"{prefix}/{mode}/pong", **_publisher_kwargs(QoS.COMMAND))
        sub = s.declare_subscriber(f"{prefix}/{mode}/ping", zenoh.handlers.FifoChannel(10_000))
        recv, st = sub.handler.recv, rec.setdefault(mode, [])
        while True:
            sample = recv()
            t1 = ns()
            str(sample.key_expr)
            b = sample.payload.to_bytes()
            t2 = ns()
            if b == b"stop":
                return
            if mode == "typed":
                msg = codec.decode(b, m.LaserScan)
                t3 = ns()
                b = codec.encode(msg)
                t4 = ns()
            else:
                t3 = t4 = ns()
            pub.put(b)
            st.append((t1, t2, t3, t4, ns()))

    threads = [threading.Thread(target=loop, args=(mo,)) for mo in MODES]
    for t in threads:
        t.start()
    ready.set()
    for t in threads:
        t.join()
    np.savez(out, **{k: np.array(v, dtype=np.int64) for k, v in rec.items()})
    s.close()


def _thread_times(pids: list[int]) -> dict[tuple[int, str], tuple[int, int]]:
    """(pid index, thread name) -> (ns on a CPU, ns waiting for one), summed over same-named threads."""
    out: dict[tuple[int, str], tuple[int, int]] = {}
    for k, pid in enumerate(pids):
        for tid in os.listdir(f"/proc/{pid}/task"):
            try:
                with open(f"/proc/{pid}/task/{tid}/comm") as f:
                    name = f.read().strip()
                with open(f"/proc/{pid}/task/{tid}/schedstat") as f:
                    run, wait, _ = map(int, f.read().split())
            except OSError:
                continue
            name = "python" if name.startswith("Thread") or name == "python" else name
            a, b = out.get((k, name), (0, 0))
            out[(k, name)] = (a + run, b + wait)
    return out


def main() -> None:
    import zenoh

    from common import codec
    from common import messages as m
    from common.transport import QoS, ZenohOptions, _publisher_kwargs, open_session

    ap = argparse.ArgumentParser()
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--per-round", type=int, default=300)
    a = ap.parse_args()
    endpoint, prefix = _free_endpoint(), f"tpath{os.getpid()}"
    s = open_session(ZenohOptions(listen=(endpoint,)))
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    out = f"/tmp/transport_path_{os.getpid()}.npz"
    proc = ctx.Process(target=_echo, args=(endpoint, prefix, ready, out))
    proc.start()
    ready.wait(60)
    msgs = [_scan(i) for i in range(a.per_round)]
    pre = [codec.encode(x) for x in msgs]
    ends = {}
    for mo in MODES:
        pub = s.declare_publisher(f"{prefix}/{mo}/ping", **_publisher_kwargs(QoS.COMMAND))
        sub = s.declare_subscriber(f"{prefix}/{mo}/pong", zenoh.handlers.FifoChannel(10_000))
        while not pub.matching_status.matching:
            time.sleep(0.01)
        ends[mo] = (pub, sub)
    time.sleep(0.5)
    stamps: dict[str, list[tuple[int, ...]]] = {mo: [] for mo in MODES}
    cpu: dict[str, dict[tuple[int, str], np.ndarray]] = {mo: {} for mo in MODES}

    def chain(mode: str) -> None:  # on its own thread, as a Subscriber's worker
        pub, sub = ends[mode]
        recv, st = sub.handler.recv, stamps[mode]
        for i in range(a.per_round):
            t0 = ns()
            payload = codec.encode(msgs[i]) if mode == "typed" else pre[i]
            ta = ns()
            pub.put(payload)
            tb = ns()
            sample = recv()
            t1 = ns()
            str(sample.key_expr)
            b = sample.payload.to_bytes()
            t2 = ns()
            if mode == "typed":
                codec.decode(b, m.LaserScan)
            st.append((t0, ta, tb, t1, t2, ns()))

    pids = [os.getpid(), proc.pid]
    for _ in range(a.rounds):
        for mo in MODES:
            before = _thread_times(pids)
            th = threading.Thread(target=chain, args=(mo,))
            th.start()
            th.join()
            for key, (run, wait) in _thread_times(pids).items():
                r0, w0 = before.get(key, (0, 0))
                cpu[mo][key] = cpu[mo].get(key, np.zeros(2)) + (run - r0, wait - w0)
    for mo in MODES:
        ends[mo][0].put(b"stop")
    proc.join(20)
    echo = np.load(out)
    os.remove(out)
    s.close()
    trips = a.rounds * a.per_round
    res: dict[str, dict] = {}
    for mo in MODES:
        mine, far = np.array(stamps[mo], dtype=np.int64), echo[mo]
        n = min(len(mine), len(far))
        keep = np.arange(n) % a.per_round >= WARMUP
        (t0, ta, tb, t1, t2, t3), (e1, e2, e3, e4, e5) = mine[:n][keep].T, far[:n][keep].T
        stages = {"ping_encode": ta - t0, "ping_put": tb - ta, "to_echo": e1 - tb,
                  "echo_key_and_bytes": e2 - e1, "echo_decode": e3 - e2, "echo_encode": e4 - e3,
                  "echo_put": e5 - e4, "to_ping": t1 - e5, "ping_key_and_bytes": t2 - t1,
                  "ping_decode": t3 - t2, "round_trip": t3 - t0}
        res[mo] = {"p50_us": {k: round(float(np.median(v)) / 1e3, 1) for k, v in stages.items()},
                   "cpu_us_per_trip": {f"{'ping' if k == 0 else 'echo'}:{name}": round(v[0] / trips / 1e3, 1)
                                       for (k, name), v in sorted(cpu[mo].items()) if v[0] / trips > 500},
                   "runqueue_wait_us_per_trip": round(sum(v[1] for v in cpu[mo].values()) / trips / 1e3, 1)}
    b, t = res["bytes"]["p50_us"], res["typed"]["p50_us"]
    codec_us = sum(t[k] for k in ("ping_encode", "echo_decode", "echo_encode", "ping_decode"))
    emit({"n": trips, **res, "typed_minus_bytes_us": round(t["round_trip"] - b["round_trip"], 1),
          "codec_in_path_us": round(codec_us, 1),
          "rest_of_the_difference_us": round(t["round_trip"] - b["round_trip"] - codec_us, 1)})


if __name__ == "__main__":
    main()

"""LaserScan round trips between two processes through the typed helpers, next to raw zenoh bytes
ping-pongs of the same size, in the same run, interleaved in rounds so that the machine's load falls
on every variant alike. JSON on stdout. Loopback only. Target: typed p50 <= 1.2 x raw p50.

What each side does (one round trip = ping out, pong back):

- ``raw_zenoh``: the publisher options the typed helpers use for ``QoS.COMMAND`` (reliable, DROP,
  express, INTERACTIVE_HIGH) on plain zenoh. Our side: the main thread ``put``s 1618 bytes and blocks
  in ``recv()`` on zenoh's ``FifoChannel`` for the pong. The echo side: a thread blocked in ``recv()``
  ``put``s the payload back.
- ``raw_express_only``: the same with only ``express=True`` (priority DATA, the old baseline), to
  show what the priority costs on loopback.
- ``typed_helpers``: ``Publisher`` / ``Subscriber`` with ``QoS.COMMAND``, as a node uses them. Our
  side: the pong ``Subscriber``'s worker thread (blocked in ``recv()`` on the same FIFO handler)
  decodes and calls the handler, which takes the time and ``put``s the next ping (encode +
  ``put``); the messages are built before the clock starts. The echo side: its ``Subscriber``'s
  worker decodes the ping and its handler ``put``s it back (decode + encode). So both sides have one
  Python thread woken by zenoh's channel per message, as the raw loops do; the typed side adds two
  encodes, two decodes, the counters and the handler calls.
- ``typed_wake_main`` (for reference, the old measurement): the pong handler sets a
  ``threading.Event`` and the main thread, woken by it, puts the next ping: one more thread hand-off
  per round trip, which is the benchmark's, not the helpers'.

``stages_us``: per-message costs of each step of the typed path, timed in this process on samples
received from a local publisher: back to back (median of 5 batches) and, for the codec, ``_cold``:
after a 200 us sleep each, as a message meets them (the others' processes have taken the caches).

Where the time goes (this 2-core machine shared with 4 other sessions, load 5-9, so every figure is
a range over 2-4 runs; before = commit 4bfad5e, after = the commit that wrote this table; the
round-trip rows ran the old tree and the new one alternately under the same load, with this file):

=============================================  ==============  ==============
us per message (LaserScan, 1618 B)              before          after
=============================================  ==============  ==============
codec.encode, back to back / cold               7-11 / 16-25    5-8 / 14-16
codec.decode, back to back / cold               10-18 / 27-29   6-11 / 12-21
Subscriber lock + Event.set                     2.6             0 (only while fetch_latest queries)
sample.source_info + zid                        0.3             0 (only with with_source=True)
Stats.received / published                      0.4             0.07 (the key's counters kept)
str(key_expr) + payload.to_bytes()              0.7-1.0         same (the handler's key, bytes)
zenoh put, 1.6 kB, a remote subscriber (live)   23-30           same (raw and typed alike)
the old benchmark's extra thread hop / trip     60-400          gone (the handler sends the ping)
priority INTERACTIVE_HIGH vs DATA / trip        within noise    (raw_express_only: 0.99-1.08 x)
=============================================  ==============  ==============

Per round trip (p50, x raw_zenoh): helpers_raw_mode (hand-off only, no codec) 1.34-1.38 before,
1.04-1.17 after; typed_helpers 2.04-2.14 before, 1.6-2.0 after. What is left is the codec: two
encodes and two decodes per round trip, ~60-80 us cold here, against a raw round trip of ~200 us.

bench/transport_path.py stamps each stage of the live round trip in both processes and reads every
thread's CPU per trip: the codec costs 3-5x its back-to-back figure above when it runs as a message
meets it (after a thread wake): encode 7-9 us, decode 17-19 us, ~50-57 us for the four; the rest of
the gap (~15-35 us) is zenoh's own threads and put using more CPU after them (tx +7, rx +3 us per
process and trip); the extra wall time equals the extra CPU, and no thread waits for the GIL.

Session 10 (c84e004, against b9f1447, 14 runs each alternating, a shared machine at load 2-7): the
codec is msgspec's (a per-class Struct of the envelope each way, the msgpack path kept for what it
refuses, the same bytes and errors). codec.encode back to back / cold 2.8-8.3 / 6.9-20 -> 1.3-7 /
3.6-13 us, codec.decode 4.5-14 / 10-30 -> 2.3-6 / 6-21 us; in the live path (transport_path.py)
the four calls 55-78 -> 40-51 us a round trip. typed_helpers / raw_zenoh p50 1.44-1.65 (median
1.54) -> 1.29-1.58 (median 1.38), every side-by-side pair faster (0.81-0.99); still short of 1.2.
"""

from __future__ import annotations

import math
import multiprocessing as mp
import os
import socket
import sys
import threading
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
from bench._util import emit, percentiles  # noqa: E402

ROUNDS = 8
PER_ROUND = 300
WARMUP = 30  # per round and variant
TARGET_RATIO = 1.2
RAW_VARIANTS = ("raw_zenoh", "raw_express_only")


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _scan(seq: int):
    from common import messages as m

    r = np.linspace(0.5, 9.5, 360, dtype=np.float32)
    return m.LaserScan(float(seq), seq, -math.pi / 2, math.pi / 2, math.pi / 360, 0.05, 10.0, r)


def _raw_kwargs(variant: str) -> dict:
    from common.transport import QoS, _publisher_kwargs

    return _publisher_kwargs(QoS.COMMAND) if variant == "raw_zenoh" else {"express": True}


def echo_process(endpoint: str, ns: str, ready) -> None:
    """The far side: answers raw pings and typed scans until told to stop."""
    import zenoh

    from common import messages as m
    from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session

    s = open_session(ZenohOptions(connect=(endpoint,)))
    stop = threading.Event()

    def raw_loop(pub, sub) -> None:
        while not stop.is_set():
            pub.put(sub.recv().payload.to_bytes())

    for v in RAW_VARIANTS:
        pub = s.declare_publisher(f"{ns}/{v}/pong", **_raw_kwargs(v))
        sub = s.declare_subscriber(f"{ns}/{v}/ping", zenoh.handlers.FifoChannel(64))
        threading.Thread(target=raw_loop, args=(pub, sub), daemon=True).start()
    typed_pub = Publisher(s, f"{ns}/typed/pong", m.LaserScan, QoS.COMMAND)
    Subscriber(s, f"{ns}/typed/ping", m.LaserScan, lambda msg, _k: typed_pub.put(msg), QoS.COMMAND)
    bytes_pub = s.declare_publisher(f"{ns}/bytes/pong", **_raw_kwargs("raw_zenoh"))
    Subscriber(s, f"{ns}/bytes/ping", None, lambda b, _k: bytes_pub.put(b), QoS.COMMAND, raw=True)
    _stop_sub = s.declare_subscriber(f"{ns}/stop", lambda _s: stop.set())
    ready.set()
    stop.wait(300)
    os._exit(0)  # the raw loops are blocked in recv(); nothing to flush


class _Chain:
    """Ping-pong driven from the pong handler (the worker thread), as a node's handler publishes."""

    def __init__(self, pub, msgs: list) -> None:
        self.pub, self.msgs = pub, msgs
        self.times: list[float] = []
        self.done = threading.Event()
        self._i = 0
        self._t0 = 0.0

    def start(self) -> None:
        self._i, self.done = 0, threading.Event()
        self._t0 = time.perf_counter()
        self.pub.put(self.msgs[0])

    def on_pong(self, _msg, _key) -> None:
        t = time.perf_counter()
        if self._i >= WARMUP:
            self.times.append(t - self._t0)
        self._i += 1
        if self._i >= len(self.msgs):
            self.done.set()
            return
        self._t0 = time.perf_counter()
        self.pub.put(self.msgs[self._i])


def _stages(session, payload: bytes, msg) -> dict[str, float]:
    """Per-message cost of each step of the typed path, in us (median of 5 batches)."""
    import zenoh

    from common import codec
    from common import messages as m
    from common.transport import QoS, Stats, _publisher_kwargs

    def cost(fn, n: int = 2000) -> float:
        batches = []
        for _ in range(5):
            t0 = time.perf_counter_ns()
            for _ in range(n):
                fn()
            batches.append((time.perf_counter_ns() - t0) / n / 1000)
        return round(float(np.median(batches)), 2)

    def cold(fn, n: int = 500) -> float:
        """As a message meets it: after a 200 us sleep (caches and predictors taken by others)."""
        times = []
        for _ in range(n):
            time.sleep(0.0002)
            t0 = time.perf_counter_ns()
            fn()
            times.append(time.perf_counter_ns() - t0)
        return round(float(np.median(times)) / 1000, 2)

    key = f"stages{os.getpid()}"
    sub = session.declare_subscriber(key, zenoh.handlers.FifoChannel(100))
    pub = session.declare_publisher(key, **_publisher_kwargs(QoS.COMMAND))
    pub.put(payload)
    sample = sub.recv()
    stats = Stats()
    out = {
        "codec_encode": cost(lambda: codec.encode(msg)),
        "codec_decode": cost(lambda: codec.decode(payload, m.LaserScan)),
        "codec_encode_cold": cold(lambda: codec.encode(msg)),
        "codec_decode_cold": cold(lambda: codec.decode(payload, m.LaserScan)),
        "key_expr_and_to_bytes": cost(lambda: (str(sample.key_expr), sample.payload.to_bytes())),
        "source_info_with_source_only": cost(lambda: sample.source_info),
        "stats_received": cost(lambda: stats.received(key)),
        "zenoh_put_no_subscriber": 0.0,
    }
    sub.undeclare()
    out["zenoh_put_no_subscriber"] = cost(lambda: pub.put(payload))
    pub.undeclare()
    return out


def main() -> None:
    import zenoh

    from common import codec
    from common import messages as m
    from common.transport import Publisher, QoS, Subscriber, ZenohOptions, open_session

    endpoint = _free_endpoint()
    ns = f"bench{os.getpid()}"
    s = open_session(ZenohOptions(listen=(endpoint,)))
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    proc = ctx.Process(target=echo_process, args=(endpoint, ns, ready))
    proc.start()
    ready.wait(60)
    payload = codec.encode(_scan(0))

    raw_ends = {}
    for v in RAW_VARIANTS:
        pub = s.declare_publisher(f"{ns}/{v}/ping", **_raw_kwargs(v))
        raw_ends[v] = (pub, s.declare_subscriber(f"{ns}/{v}/pong", zenoh.handlers.FifoChannel(64)))
    msgs = [_scan(i) for i in range(PER_ROUND)]
    typed_pub = Publisher(s, f"{ns}/typed/ping", m.LaserScan, QoS.COMMAND)
    chain = _Chain(typed_pub, msgs)
    bytes_pub = s.declare_publisher(f"{ns}/bytes/ping", **_raw_kwargs("raw_zenoh"))
    bytes_chain = _Chain(bytes_pub, [codec.encode(x) for x in msgs])
    bytes_sub = Subscriber(s, f"{ns}/bytes/pong", None, bytes_chain.on_pong, QoS.COMMAND, raw=True)
    wake_main = threading.Event()
    mode = {"chain": True}

    def on_pong(msg, key) -> None:
        if mode["chain"]:
            chain.on_pong(msg, key)
        else:
            wake_main.set()

    sub = Subscriber(s, f"{ns}/typed/pong", m.LaserScan, on_pong, QoS.COMMAND)
    for pub, _ in raw_ends.values():
        while not pub.matching_status.matching:
            time.sleep(0.01)
    typed_pub.wait_matched(10)
    while not bytes_pub.matching_status.matching:
        time.sleep(0.01)
    time.sleep(0.5)

    samples: dict[str, list[float]] = {v: [] for v in (*RAW_VARIANTS, "helpers_raw_mode", "typed_helpers",
                                                         "typed_wake_main")}
    lost = 0
    for _ in range(ROUNDS):
        for v, (pub, rsub) in raw_ends.items():
            for i in range(PER_ROUND):
                t0 = time.perf_counter()
                pub.put(payload)
                rsub.recv()
                if i >= WARMUP:
                    samples[v].append(time.perf_counter() - t0)
        bytes_chain.times = samples["helpers_raw_mode"]
        bytes_chain.start()
        if not bytes_chain.done.wait(30):
            lost += 1
        mode["chain"] = True
        chain.times = samples["typed_helpers"]
        chain.start()
        if not chain.done.wait(30):
            lost += 1
        mode["chain"] = False
        for i, msg in enumerate(msgs):
            wake_main.clear()
            t0 = time.perf_counter()
            typed_pub.put(msg)
            if not wake_main.wait(5):
                lost += 1
            if i >= WARMUP:
                samples["typed_wake_main"].append(time.perf_counter() - t0)
    stages = _stages(s, payload, _scan(1))
    s.put(f"{ns}/stop", b"")
    proc.join(10)
    sub.close()
    bytes_sub.close()
    s.close()
    res = {v: percentiles(x) for v, x in samples.items()}
    base = res["raw_zenoh"]["p50_us"]
    emit({"payload_bytes": len(payload), **res,
          "ratio_p50": round(res["typed_helpers"]["p50_us"] / base, 3), "target_ratio_p50": TARGET_RATIO,
          "ratio_p50_raw_mode": round(res["helpers_raw_mode"]["p50_us"] / base, 3),
          "ratio_p50_wake_main": round(res["typed_wake_main"]["p50_us"] / base, 3),
          "ratio_p50_express_only_to_raw": round(res["raw_express_only"]["p50_us"] / base, 3),
          "stages_us": stages, "lost_round_trips": lost})


if __name__ == "__main__":
    main()

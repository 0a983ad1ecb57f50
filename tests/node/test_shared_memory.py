"""Zenoh's shared-memory transport is off in our sessions (issue 16, deliverable 7).

With it on (zenoh 1.10's default), each local session that sent a payload of 3 KiB or more had its
16 MiB pool mapped by every session it reached, and the mapping outlived the sender: a client that
reconnected and sent large payloads grew the router's RSS (and each receiver's) by 16 MB per
connection, for good. Off, the same traffic goes over loopback TCP and the RSS stays put.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import zenoh

from common.transport import ZenohOptions, build_config, open_session
from tests.conftest import child_env


def shm_of(tmp_path, text: str | None) -> bool:
    path = None
    if text is not None:
        p = tmp_path / "z.json5"
        p.write_text(text)
        path = str(p)
    return json.loads(build_config(ZenohOptions(config_file=path)).get_json("transport/shared_memory/enabled"))


def test_shared_memory_is_off_unless_a_file_turns_it_on(tmp_path):
    assert shm_of(tmp_path, None) is False
    assert shm_of(tmp_path, '{ mode: "peer" }') is False  # zenoh itself would say true here
    assert shm_of(tmp_path, '{ // shared_memory: { enabled: true }\n mode: "peer" }') is False
    assert shm_of(tmp_path, "{ transport: { shared_memory: { enabled: true } } }") is True


def _rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise AssertionError("no VmRSS")


def test_reconnecting_senders_of_large_payloads_do_not_grow_the_router(rendezvous, ns):
    router = subprocess.Popen([sys.executable, "-m", "services.cli", "router", "--listen", rendezvous],
                              env=child_env(rendezvous), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        opts = ZenohOptions(mode="client", connect=(rendezvous,))
        end = time.monotonic() + 30
        while True:
            try:
                rx = open_session(opts)
                break
            except zenoh.ZError:
                assert time.monotonic() < end, "the router did not come up"
                time.sleep(0.2)
        got = [0]
        sub = rx.declare_subscriber(f"{ns}/big", lambda _s: got.__setitem__(0, got[0] + 1))
        rng = np.random.default_rng(0)
        rss = []
        for _ in range(4):
            # a stock zenoh sender, shared memory on, as a hostile client would have it
            conf = build_config(opts, listen=[], connect=[rendezvous])
            conf.insert_json5("transport/shared_memory/enabled", "true")
            tx = zenoh.open(conf)
            pub = tx.declare_publisher(f"{ns}/big", congestion_control=zenoh.CongestionControl.BLOCK)
            for _ in range(300):
                pub.put(rng.bytes(4096))
            time.sleep(0.3)
            pub.undeclare()
            tx.close()
            time.sleep(0.3)
            rss.append(_rss_mb(router.pid))
        sub.undeclare()
        rx.close()
        assert got[0] > 0
        # with shared memory on, each sender added a 16 MiB mapping: 48 MB from the first to the last
        assert rss[-1] - rss[0] < 8.0, rss
    finally:
        router.terminate()
        router.wait(10)

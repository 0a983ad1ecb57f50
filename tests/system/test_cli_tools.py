"""`agv echo` and `agv topics` as real processes, against a publisher that does not use our codec."""

import json
import os
import subprocess
import sys
import textwrap
import time

import msgpack
import numpy as np
import zenoh

from common.transport import ZenohOptions, build_config
from tests.conftest import child_env

AGV = [sys.executable, "-m", "services.cli"]

# A client "in another language": plain msgpack + plain zenoh, written from the README's wire format.
HAND_PUBLISHER = textwrap.dedent("""
    import sys, time, json, msgpack, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
    conf.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
    s = zenoh.open(conf)
    payload = msgpack.packb({"_type": "Odometry", "_v": 1, "stamp": 12.5, "x": 1.25, "y": -0.5,
                             "theta": 0.75, "v": 0.3, "w": -0.1})
    for _ in range(800):  # 40 s: an `agv echo` starting on a loaded machine still meets it (killed at the end)
        s.put("agv/r0/odom", payload)
        time.sleep(0.05)
    s.close()
""")


def test_agv_help_lists_tools():
    out = subprocess.run(AGV + ["--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0
    assert "topics" in out.stdout and "echo" in out.stdout


def test_echo_prints_hand_encoded_odometry(rendezvous):
    env = child_env(rendezvous)
    router = zenoh.open(build_config(ZenohOptions(), listen=[rendezvous], connect=[]))
    echo = subprocess.Popen(AGV + ["echo", "agv/r0/odom", "--count", "2", "--timeout", "30"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pub = subprocess.Popen([sys.executable, "-c", HAND_PUBLISHER, rendezvous], env=env)
    try:
        out, err = echo.communicate(timeout=40)
    finally:
        pub.kill()
        pub.wait()
        router.close()
    assert echo.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert len(lines) == 2
    assert lines[0] == {"key": "agv/r0/odom", "_type": "Odometry", "_v": 1, "stamp": 12.5, "x": 1.25,
                        "y": -0.5, "theta": 0.75, "v": 0.3, "w": -0.1}


def _bad_payloads(n: int, valid: bytes, rng) -> list[bytes]:
    out = []
    for i in range(n):
        if i % 2:
            out.append(rng.bytes(int(rng.integers(0, 64))))
        else:
            b = bytearray(valid)
            for _ in range(int(rng.integers(1, 4))):
                b[int(rng.integers(0, len(b)))] ^= int(rng.integers(1, 256))
            out.append(bytes(b))
    return out


def test_running_node_survives_thousands_of_bad_payloads(rendezvous, ns):
    """Random and mutated payloads on a key a running node (agv echo) subscribes to are all rejected
    and counted; valid messages published afterwards are still served."""
    from common import codec
    from common.messages import Odometry

    env = child_env(rendezvous)
    key = f"{ns}/r0/odom"
    valid = msgpack.packb({"_type": "Odometry", "_v": 1, "stamp": 1.0, "x": 0.0, "y": 0.0,
                           "theta": 0.0, "v": 0.0, "w": 0.0})
    payloads = _bad_payloads(3000, valid, np.random.default_rng(0))

    def accepted(blob: bytes) -> bool:  # a flip inside a float can leave a valid Odometry
        try:
            codec.decode(blob, Odometry)
            return True
        except codec.DecodeError:
            return False

    n_ok = sum(map(accepted, payloads))
    n_bad = len(payloads) - n_ok
    assert n_bad > 2000
    session = zenoh.open(build_config(ZenohOptions(), listen=[rendezvous], connect=[]))
    echo = subprocess.Popen(AGV + ["echo", key, "--count", str(n_ok + 3), "--timeout", "90"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK,
                                    reliability=zenoh.Reliability.RELIABLE)
    deadline = time.monotonic() + 30
    while not pub.matching_status.matching and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(0.5)
    for i, blob in enumerate(payloads):
        pub.put(blob)
        if i % 500 == 499:
            time.sleep(0.05)  # stay under the subscriber's queue bound
    for stamp in (2.0, 3.0, 4.0):
        pub.put(msgpack.packb({"_type": "Odometry", "_v": 1, "stamp": stamp, "x": 1.0, "y": 2.0,
                               "theta": 0.0, "v": 0.0, "w": 0.0}))
    try:
        out, err = echo.communicate(timeout=100)
    finally:
        pub.undeclare()
        session.close()
    assert echo.returncode == 0, err
    stamps = [json.loads(line)["stamp"] for line in out.splitlines()]
    assert stamps[-3:] == [2.0, 3.0, 4.0]
    rejected = int(err.strip().splitlines()[-1].split()[0])
    assert rejected == n_bad


def test_topics_lists_nodes_and_keys(rendezvous, ns):
    from common.keys import Keys
    from common.messages import Goal
    from common.node import Node

    keys = Keys(ns)
    node = Node("probe", ZenohOptions(listen=(rendezvous,)), keys, node_id="p1")
    pub = node.publisher(keys.goal, Goal)
    stop = False
    import threading

    def spam():
        while not stop:
            pub.put(Goal(0.0, "g", 1.0, 1.0))
            time.sleep(0.05)

    t = threading.Thread(target=spam, daemon=True)
    t.start()
    out = subprocess.run(AGV + ["topics", "--ns", ns, "--duration", "2"], env=child_env(rendezvous),
                         capture_output=True, text=True, timeout=60)
    stop = True
    t.join()
    node.close()
    assert out.returncode == 0, out.stderr
    assert "probe" in out.stdout and "p1" in out.stdout
    assert f"{ns}/r0/goal" in out.stdout and "Goal" in out.stdout


def test_bad_option_exits_2_with_one_line(rendezvous):
    out = subprocess.run(AGV + ["echo", "agv/r0/odom", "--mode", "banana"], env=child_env(rendezvous),
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert out.stderr.strip().count("\n") == 0 and "mode" in out.stderr
    assert os.path.basename(sys.executable)

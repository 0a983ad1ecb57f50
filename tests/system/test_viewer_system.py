"""Live view: `agv up --view` runs a lockstep stack (sim, astar planner, pid controller) with `agv view`;
the test is a Foxglove client speaking the WebSocket protocol itself (the `websockets` package, not
the SDK): serverInfo and advertisements in, a subscription to every advertised channel out, binary
messageData frames in, each decoded with nothing but the schema its advertisement carried (protobuf:
a FileDescriptorSet, through google.protobuf; json: its JSON Schema). A goal makes the plan, the
waypoint, the goal and NavStatus flow; the map was sent before the client came, so it arrives as the
view's resend to a late subscriber.

foxglove-sdk 0.30 speaks the protocol under its new subprotocol name `foxglove.sdk.v1` (the same
protocol as `foxglove.websocket.v1`, which this SDK's server no longer accepts).
"""

from __future__ import annotations

import base64
import json
import signal
import struct
import subprocess
import sys
import threading
import time

import pytest

from common import messages as m
from common.transport import Publisher, QoS, ZenohOptions, open_session
from services.viewer import core
from tests.conftest import child_env, free_port, run_side_by_side
from tests.foxglove_decode import decoder

websockets_sync = pytest.importorskip("websockets.sync.client")

AGV = [sys.executable, "-m", "services.cli"]
SUBPROTOCOLS = ["foxglove.sdk.v1"]
GOAL = (-2.6, -2.0)  # arena_dynamic: the far corner, across the movers' lanes
MESSAGE_DATA = 0x01


def connect(port: int, deadline: float, lines: list[str]):
    while True:
        try:
            return websockets_sync.connect(f"ws://127.0.0.1:{port}", subprotocols=SUBPROTOCOLS, open_timeout=5,
                                           max_size=None, proxy=None)
        except Exception:  # not listening yet (refused), or the handshake timed out
            if time.monotonic() > deadline:
                raise AssertionError("agv view never listened; log tail:\n" + "".join(lines[-30:])) from None
            time.sleep(0.5)


class Client:
    """A Foxglove WebSocket client: subscribes to each channel as it is advertised and decodes every
    messageData frame with the decoder its advertisement's schema gives."""

    def __init__(self, ws) -> None:
        self.ws = ws
        self.channels: dict[int, dict] = {}
        self.decoders: dict[int, object] = {}
        self.decoded: dict[str, list] = {}
        self.sub_of: dict[int, int] = {}  # subscription id -> channel id
        self.since: dict[int, float] = {}  # channel id -> when last subscribed
        info = json.loads(ws.recv(timeout=10))
        assert info["op"] == "serverInfo" and ws.subprotocol in SUBPROTOCOLS

    def pump(self) -> None:
        try:
            frame = self.ws.recv(timeout=1.0)
        except TimeoutError:
            return
        if isinstance(frame, str):
            op = json.loads(frame)
            if op["op"] == "advertise":
                self._subscribe(op["channels"])
            elif op["op"] == "unadvertise":
                for cid in op["channelIds"]:
                    self.channels.pop(int(cid), None)
            return
        if frame[0] != MESSAGE_DATA:
            return
        sid, _log_time = struct.unpack_from("<IQ", frame, 1)
        cid = self.sub_of[sid]
        msg = self.decoders[cid](frame[13:])  # raises if the bytes do not match the advertised schema
        self.decoded.setdefault(self.channels[cid]["topic"], []).append(msg)

    def _subscribe(self, channels: list[dict]) -> None:
        subs = []
        for c in channels:
            cid = int(c["id"])
            self.channels[cid] = c
            raw = c["schema"]  # protobuf: a base64 FileDescriptorSet; jsonschema: the schema's text
            schema = base64.b64decode(raw) if c["schemaEncoding"] == "protobuf" else raw.encode()
            assert c["encoding"] == {"protobuf": "protobuf", "jsonschema": "json"}[c["schemaEncoding"]]
            self.decoders[cid] = decoder(c["schemaName"], c["schemaEncoding"], schema)
            self.since[cid] = time.monotonic()
            self.sub_of[len(self.sub_of) + 1] = cid
            subs.append({"id": len(self.sub_of), "channelId": cid})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def advertised(self) -> dict[str, str]:
        return {c["topic"]: c["schemaName"] for c in self.channels.values()}

    def resubscribe_silent(self, after: float = 5.0) -> None:
        """Subscribe again to each channel advertised over ``after`` s ago that has sent nothing. The
        SDK's server can take a subscription that arrives right after a new channel's advertisement
        before it has registered the channel for this client ("attempted to subscribe to unknown
        channel" in its log; the sort of race foxglove-sdk#533 fixes for on_subscribe), and then
        drops it: a client that asks again is served."""
        now = time.monotonic()
        stale = [c for cid, c in self.channels.items()
                 if now - self.since.get(cid, now) > after and not self.decoded.get(c["topic"])]
        if stale:
            self._subscribe(stale)


def test_a_foxglove_client_decodes_every_channel_of_a_lockstep_stack(rendezvous, keys):
    port = free_port()
    proc = subprocess.Popen(AGV + ["up", "--world", "arena_dynamic", "--planner", "astar", "--controller", "pid",
                                   "--clock", "lockstep", "--ns", keys.ns, "--view", "--view-port", str(port)],
                            env=child_env(rendezvous), stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    lines: list[str] = []
    threading.Thread(target=lambda: [lines.append(x) for x in proc.stdout], daemon=True).start()
    r = keys.robot
    want = set(core.all_topics([r]))
    session = None
    try:
        deadline = time.monotonic() + 150
        with connect(port, deadline, lines) as ws:
            client = Client(ws)
            pub, next_goal = None, 0.0
            while time.monotonic() < deadline:
                if pub is None and client.decoded.get(f"/{r}/odom"):
                    # the viewer hears the stack: now a goal, for the plan, waypoint, goal and NavStatus
                    session = open_session(ZenohOptions(connect=(rendezvous,)))
                    pub = Publisher(session, keys.goal, m.Goal, QoS.COMMAND)
                    pub.wait_matched(5.0)
                if pub is not None and time.monotonic() >= next_goal and not client.decoded.get(f"/{r}/plan"):
                    pub.put(m.Goal(0.0, "view1", *GOAL))  # again until planned: the planner may still be starting
                    next_goal = time.monotonic() + 3.0
                adv = client.advertised()
                if want <= set(adv) and all(client.decoded.get(t) for t in adv):
                    break
                client.pump()
                client.resubscribe_silent()
        adv, decoded = client.advertised(), client.decoded
        missing = sorted(want - set(adv)) + sorted(t for t in adv if not decoded.get(t))
        assert not missing, f"never advertised or decoded: {missing}; log tail:\n" + "".join(lines[-30:])
        assert adv == {
            "/map": "foxglove.Grid", "/tf": "foxglove.FrameTransforms", f"/{r}/scan": "foxglove.LaserScan",
            f"/{r}/odom": "foxglove.PoseInFrame", f"/{r}/plan": "foxglove.PosesInFrame",
            f"/{r}/waypoint": "foxglove.SceneUpdate", f"/{r}/goal": "foxglove.PoseInFrame",
            f"/{r}/movers": "foxglove.SceneUpdate", f"/{r}/nav_status": "NavStatus"}
        # what was decoded is what the stack says
        grid = decoded["/map"][0]  # sent before the client subscribed: the view's resend
        assert grid.column_count == 160 and len(grid.data) == 160 * 160 and grid.frame_id == "map"
        assert {(t.parent_frame_id, t.child_frame_id) for t in decoded["/tf"][0].transforms} == {
            ("map", f"{r}/odom"), (f"{r}/odom", f"{r}/base_link")}
        scan = decoded[f"/{r}/scan"][0]
        assert len(scan.ranges) == 360 and scan.frame_id == f"{r}/base_link"
        goal = decoded[f"/{r}/goal"][0].pose.position
        assert (goal.x, goal.y) == pytest.approx(GOAL)
        plan = decoded[f"/{r}/plan"][-1].poses
        assert len(plan) >= 2 and (plan[-1].position.x, plan[-1].position.y) == pytest.approx(GOAL, abs=0.3)
        assert "view1" in {s["goal_id"] for s in decoded[f"/{r}/nav_status"]}
        assert all(d.type == 1 for u in decoded[f"/{r}/movers"] for d in u.deletions)
        assert proc.poll() is None, "".join(lines[-30:])
    finally:
        if session is not None:
            session.close()
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, "".join(lines[-30:])


def test_view_bad_arguments_are_one_line_and_exit_2(tmp_path):
    cases = (["view", "--robots", "r0,,r1"], ["view", "--robots", "r0,r0"], ["view", "--port", "70000"],
             ["view", "--layout-out", str(tmp_path / "no" / "such" / "dir.json")],
             ["up", "--view", "--view-port", "0"])
    runs = run_side_by_side({i: AGV + args for i, args in enumerate(cases)}, timeout=60)
    for i, args in enumerate(cases):
        res = runs[i]
        assert res.returncode == 2, (args, res.stderr)
        assert len(res.stderr.strip().splitlines()) == 1 and res.stderr.startswith("error:"), (args, res.stderr)


def test_view_layout_out_writes_the_layout_for_the_robots(tmp_path):
    from services.viewer import layout

    out = tmp_path / "fleet.json"
    res = subprocess.run(AGV + ["view", "--layout-out", str(out), "--robots", "r0,r1"], capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    assert out.read_text() == layout.layout_json(("r0", "r1"))


def test_a_taken_port_is_one_line_and_exit_2(rendezvous):
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        runs = run_side_by_side({"view": AGV + ["view", "--port", str(port)],
                                 "up": AGV + ["up", "--view", "--view-port", str(port)]},
                                timeout=60, env=child_env(rendezvous))
        res = runs["view"]
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        res = runs["up"]
        assert res.returncode == 2 and "--view-port" in res.stderr, res.stderr

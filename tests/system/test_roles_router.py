"""Roles enforced by a real router (issue 16, deliverable 1): `agv router` runs the shipped
deploy/zenoh/router-roles.json5 (with the test users file) on 127.0.0.1 and each client logs in
with its role's shipped client config. A recorder or viewer gets no put through on any key, an actor
cannot publish policy, an operator can publish a goal but not odometry, wrong credentials are
refused, and the whole stack, each service as its role, reaches a goal; so does `agv up --secure`."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import zenoh

from common.keys import Keys
from services.security import roles
from tests.conftest import child_env, free_port

ZCONF = Path(__file__).resolve().parents[2] / "deploy" / "zenoh"
AGV = [sys.executable, "-m", "services.cli"]
K = Keys("agv", "r0")  # the shipped file's namespace; each test's router has its own port
EVERY_KEY = [K.odom, K.laser_scan, K.ground_truth, K.cmd_vel, K.goal, K.waypoints, K.replan, K.nav_status,
             K.sim_reset, K.map, K.experience("sac", "a1"), K.experience_ack("sac"), K.episodes("sac", "a1"),
             K.policy("sac"), K.alive("sim", "1-x"), K.robot_alive("sim", "1-x")]


def router_file(tmp: Path) -> Path:
    """The shipped router-roles.json5 reading the shipped test users file."""
    text = (ZCONF / "router-roles.json5").read_text()
    assert roles.DEPLOY_CREDENTIALS in text
    out = tmp / "router-roles.json5"
    out.write_text(text.replace(roles.DEPLOY_CREDENTIALS, str(ZCONF / "test-credentials.txt")))
    return out


def client_file(tmp: Path, role: str, endpoint: str, password: str | None = None, timeout_ms: int = 10_000) -> Path:
    """The shipped client-<role>.json5, on loopback, with the role's test password."""
    text = (ZCONF / f"client-{role}.json5").read_text()
    text = text.replace(roles.DEPLOY_CONNECT, endpoint).replace(roles.PLACEHOLDER_PASSWORD,
                                                                password or roles.TEST_PASSWORDS[role])
    text = text.replace("timeout_ms: -1", f"timeout_ms: {timeout_ms}")  # a test never waits forever
    out = tmp / f"client-{role}-{password or 'ok'}.json5"
    out.write_text(text)
    return out


class Router:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.proc = subprocess.Popen(AGV + ["router", "--zenoh-config", str(router_file(tmp)),
                                            "--listen", self.endpoint],
                                     env=child_env(self.endpoint), stderr=subprocess.PIPE, text=True)
        line = self.proc.stderr.readline()
        assert " up" in line, line
        threading.Thread(target=lambda: [None for _ in self.proc.stderr], daemon=True).start()

    def client(self, role: str, password: str | None = None, timeout_ms: int = 10_000) -> zenoh.Session:
        path = client_file(self.tmp, role, self.endpoint, password, timeout_ms)
        return zenoh.open(zenoh.Config.from_file(str(path)))

    def close(self) -> None:
        self.proc.terminate()
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def router(tmp_path_factory):
    r = Router(tmp_path_factory.mktemp("roles"))
    yield r
    r.close()


def deliveries(router: Router, publisher: str, subscriber: str, keys: list[str], control: tuple[str, str]) -> list[str]:
    """The keys among ``keys`` that ``publisher`` put and a ``subscriber`` session (subscribed to each
    of them) received. ``control`` (a role, a key it may publish) proves the route is up first."""
    pub, sub, ctl = router.client(publisher), router.client(subscriber), router.client(control[0])
    got: list[str] = []
    subs = [sub.declare_subscriber(k, lambda sample: got.append(str(sample.key_expr))) for k in [*keys, control[1]]]
    try:
        deadline = time.monotonic() + 10
        while control[1] not in got:
            assert time.monotonic() < deadline, f"{control} never reached {subscriber}"
            ctl.put(control[1], b"probe")
            time.sleep(0.1)
        got.clear()
        for _ in range(3):
            for k in keys:
                pub.put(k, b"x")
        ctl.put(control[1], b"probe")  # the last one through: everything before it had its chance
        deadline = time.monotonic() + 5
        while control[1] not in got and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.2)
        return sorted({k for k in got if k != control[1]})
    finally:
        for s in subs:
            s.undeclare()
        for z in (pub, sub, ctl):
            z.close()


@pytest.mark.parametrize("role", ["recorder", "viewer"])
def test_recorder_and_viewer_get_no_put_through(router, role):
    assert deliveries(router, role, "viewer", EVERY_KEY + ["other/x"], ("sim", K.odom)) == []


def test_the_same_subscriber_gets_the_sims_own_keys(router):
    """The control for the test above: the viewer does receive what a role may publish."""
    assert deliveries(router, "sim", "viewer", EVERY_KEY + ["other/x"], ("sim", K.odom)) == \
        sorted([K.laser_scan, K.ground_truth, K.replan, K.map])  # odom is the control


def test_actor_cannot_publish_policy(router):
    assert deliveries(router, "actor", "actor", [K.policy("sac")], ("trainer", K.policy("oddpg"))) == []
    # what an actor may publish does pass, and the trainer's acknowledgements stay the trainer's
    assert deliveries(router, "actor", "trainer", [K.experience("sac", "a1"), K.experience_ack("sac")],
                      ("trainer", K.experience_ack("oddpg"))) == [K.experience("sac", "a1")]


def test_operator_can_publish_goal_but_not_odom(router):
    assert deliveries(router, "operator", "planner", [K.goal, K.odom, K.map], ("sim", K.map)) == [K.goal]


def test_sim_reset_answers_the_operator_only(router):
    sim, op, viewer = router.client("sim"), router.client("operator"), router.client("viewer")
    q = sim.declare_queryable(K.sim_reset, lambda query: query.reply(K.sim_reset, b"reset"))
    try:
        deadline = time.monotonic() + 10
        while not [r for r in op.get(K.sim_reset, timeout=1.0) if r.ok is not None]:
            assert time.monotonic() < deadline, "the operator never got a reset reply"
        assert [r for r in viewer.get(K.sim_reset, timeout=1.0) if r.ok is not None] == []
    finally:
        q.undeclare()
        for z in (sim, op, viewer):
            z.close()


def test_wrong_or_unknown_credentials_are_refused(router, tmp_path):
    with pytest.raises(zenoh.ZError):
        router.client("sim", password="wrong", timeout_ms=2000)
    conf = zenoh.Config.from_file(str(client_file(tmp_path, "sim", router.endpoint, timeout_ms=2000)))
    conf.insert_json5("transport/auth/usrpwd/user", json.dumps("intruder"))
    with pytest.raises(zenoh.ZError):
        zenoh.open(conf)


class Procs:
    """Processes of one test, their output kept for the failure message."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env
        self.procs: list[subprocess.Popen] = []
        self.lines: list[str] = []

    def start(self, *args: str) -> subprocess.Popen:
        p = subprocess.Popen(AGV + list(args), env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                             text=True, stdin=subprocess.DEVNULL)
        threading.Thread(target=lambda: self.lines.extend(p.stdout), daemon=True).start()
        self.procs.append(p)
        return p

    def tail(self) -> str:
        return "".join(x for x in self.lines[-40:] if "received=" not in x)

    def close(self) -> None:
        for p in reversed(self.procs):
            if p.poll() is None:
                p.terminate()
        for p in self.procs:
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def goal_wait(env: dict[str, str], operator_config: str, x: float, y: float, timeout: float = 120) -> tuple[int, str]:
    g = subprocess.run(AGV + ["goal", str(x), str(y), "--wait", "--timeout", str(timeout), "--zenoh-config",
                              operator_config], env=env, capture_output=True, text=True, timeout=timeout + 30)
    return g.returncode, g.stdout + g.stderr


def test_whole_stack_as_roles_reaches_a_goal(router, tmp_path):
    procs = Procs(child_env(router.endpoint))
    conf = {r: str(client_file(tmp_path, r, router.endpoint)) for r in ("sim", "planner", "controller", "operator")}
    try:
        procs.start("sim", "--world", "arena", "--rtf", "4", "--zenoh-config", conf["sim"])
        procs.start("planner", "--algo", "astar", "--zenoh-config", conf["planner"])
        procs.start("controller", "--algo", "pid", "--zenoh-config", conf["controller"])
        rc, out = goal_wait(procs.env, conf["operator"], -2.6, -2.0)
        assert rc == 0 and "reached" in out, out + procs.tail()
    finally:
        procs.close()


def test_agv_up_secure_reaches_a_goal(tmp_path):
    procs = Procs(child_env(f"tcp/127.0.0.1:{free_port()}"))  # nothing listens there: --secure needs no rendezvous
    up = procs.start("up", "--secure", "--world", "arena", "--planner", "astar", "--controller", "pid", "--rtf", "4")
    try:
        deadline = time.monotonic() + 60
        found = None
        while found is None:
            assert time.monotonic() < deadline and up.poll() is None, procs.tail()
            found = next((m for x in list(procs.lines) if (m := re.search(r"--zenoh-config (\S+operator\S*)", x))), None)
            time.sleep(0.1)
        operator = found.group(1)
        secrets_dir = Path(operator).parent
        assert (secrets_dir.stat().st_mode & 0o077) == 0  # only its owner reads the throwaway credentials
        text = (secrets_dir / "router.json5").read_text()
        assert "tcp/127.0.0.1:" in text and "0.0.0.0" not in text
        rc, out = goal_wait(procs.env, operator, -2.6, -2.0)
        assert rc == 0 and "reached" in out, out + procs.tail()
        # the test users file does not open the secure stack: its passwords are throwaway ones
        wrong = client_file(tmp_path, "operator", re.search(r"tcp/127\.0\.0\.1:\d+", text).group(0), timeout_ms=2000)
        with pytest.raises(zenoh.ZError):
            zenoh.open(zenoh.Config.from_file(str(wrong)))
    finally:
        procs.close()
    assert not secrets_dir.exists()  # removed when the stack stops

"""The rough edges a newcomer hit (issue 14, item 6), as real `agv` processes."""

import subprocess
import sys

import pytest

AGV = [sys.executable, "-m", "services.cli"]


def _agv(*args: str, env=None, timeout: float = 60) -> subprocess.CompletedProcess:
    return subprocess.run(AGV + list(args), capture_output=True, text=True, timeout=timeout, env=env)


@pytest.mark.parametrize("args, words", [
    (("goal", "abc", "1"), "'x'"),                      # a bad number: typer's box before
    (("goal", "1"), "Missing argument 'y'"),
    (("no-such-command",), "no-such-command"),
    (("--no-such-option",), "--no-such-option"),
    (("topics", "--duration", "soon"), "--duration"),
    (("train", "local", "--steps", "many"), "--steps"),  # a nested sub-app: the same one line
])
def test_bad_arguments_anywhere_give_one_line_and_exit_2(args, words):
    r = _agv(*args)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("error: agv") and words in lines[0], r.stderr
    assert "╭" not in r.stderr and "Traceback" not in r.stderr and r.stdout == ""


def test_help_is_still_help():
    r = _agv("goal", "--help")
    assert r.returncode == 0 and "Usage" in r.stdout and "error" not in r.stderr


def test_compose_file_and_its_readme_agree():
    """Compose v2 is named where the file needs it, and the trainer's --resume has nothing to loop on
    (tests/node/test_trainer_service.py starts `agv trainer --resume` on an empty folder)."""
    import re
    from pathlib import Path

    deploy = Path(__file__).resolve().parents[2] / "deploy"
    compose = (deploy / "docker-compose.yml").read_text()
    readme = (deploy / "README.md").read_text()
    if re.search(r"^name:", compose, re.M):
        assert "Compose v2" in readme
    trainer = compose[compose.index("\n  trainer:"):]
    trainer = trainer[:trainer.index("\n  actors:")]
    assert "--resume" in trainer and "unless-stopped" in compose
    assert "starting fresh" in readme


def test_readmes_point_only_at_files_in_the_repository():
    """A clone has no ../shared/: every relative link or `path/` a README names exists in the repo."""
    import re
    from pathlib import Path

    root = Path(__file__).resolve().parents[2]
    for readme in (root / "README.md", root / "deploy" / "README.md"):
        text = readme.read_text()
        assert "../shared" not in text and "shared/DESIGN" not in text, readme
        for target in re.findall(r"\]\(([^)#]+)\)", text):
            if "://" in target:
                continue
            assert (readme.parent / target).resolve().exists(), f"{readme.name} links {target}"


def test_topics_lists_latched_and_quiet_keys_and_the_robot_each_node_serves(rendezvous, ns):
    """A planner for robot r7 that sent its path once, before the listen, and has sent no status:
    `agv topics` still lists its waypoints (latched: answered a query), its quiet nav_status and the
    goal it reads, and says the node serves r7."""
    import numpy as np

    from common.keys import Keys
    from common.messages import Path
    from common.node import Node
    from common.transport import ZenohOptions
    from tests.conftest import child_env

    keys = Keys(ns, "r7")
    node = Node("global_planner", ZenohOptions(listen=(rendezvous,)), keys, node_id="gp1")
    try:
        node.latched(keys.waypoints, Path).put(Path(1.0, "g1", "astar", "ok", np.zeros((3, 2), np.float32)))
        r = _agv("topics", "--ns", ns, "--duration", "1.5", env=child_env(rendezvous))
    finally:
        node.close()
    assert r.returncode == 0, r.stderr
    rows = {ln.split("│")[1].strip(): ln for ln in r.stdout.splitlines() if ln.count("│") > 3}
    assert "r7" in rows["global_planner"] and "gp1" in rows["global_planner"]
    assert "latched" in rows[f"{ns}/r7/waypoints"] and "Path" in rows[f"{ns}/r7/waypoints"]
    assert "quiet" in rows[f"{ns}/r7/nav_status"] and "NavStatus" in rows[f"{ns}/r7/nav_status"]
    assert "sub global_planner" in rows[f"{ns}/r7/goal"]


def test_echo_on_a_silent_key_says_so_and_names_the_live_keys_close_to_it(rendezvous, ns):
    """A typo (odm) gets, after about 2 s, one line on stderr: no publisher seen, and the live key it
    meant; the echo goes on listening until its timeout."""
    import threading
    import time

    from common.keys import Keys
    from common.messages import Odometry
    from common.node import Node
    from common.transport import ZenohOptions
    from tests.conftest import child_env

    keys = Keys(ns, "r0")
    node = Node("probe", ZenohOptions(listen=(rendezvous,)), keys)
    pub = node.publisher(keys.odom, Odometry)
    stop = threading.Event()

    def stream():
        while not stop.is_set():
            pub.put(Odometry(1.0, 0.0, 0.0, 0.0, 0.0, 0.0))
            time.sleep(0.05)

    t = threading.Thread(target=stream, daemon=True)
    t.start()
    try:
        r = _agv("echo", f"{ns}/r0/odm", "--timeout", "4", "-n", "1", env=child_env(rendezvous))
        quiet = _agv("echo", f"{ns}/r0/odom", "--timeout", "4", "-n", "3", env=child_env(rendezvous))
    finally:
        stop.set()
        t.join()
        node.close()
    assert r.returncode == 1 and r.stdout == ""
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert f"no message on {ns}/r0/odm" in lines[0] and "no publisher seen" in lines[0]
    assert f"close to it: {ns}/r0/odom" in lines[0]
    assert quiet.returncode == 0 and quiet.stderr == "" and len(quiet.stdout.splitlines()) == 3  # no hint


def _nodes(rendezvous, ns, services, robot="r0"):
    from common.keys import Keys
    from common.node import Node
    from common.transport import ZenohOptions

    first = Node(services[0], ZenohOptions(listen=(rendezvous,)), Keys(ns, robot))
    return [first] + [Node(s, ZenohOptions(connect=(rendezvous,)), Keys(ns, robot)) for s in services[1:]]


# what is alive, the robot those stand-in nodes serve, and what `agv goal` (for r0) must say
MISSING_CASES = {
    "no-controller": (("sim", "global_planner"), "r0", "no controller (agv controller) alive for robot r0"),
    "sim-only": (("sim",), "r0", "no planner (agv planner), no controller (agv controller) alive for robot r0"),
    "no-sim": (("global_planner", "local_controller"), "r0", "no sim (agv sim) alive for robot r0"),
    "other-robot": (("sim", "global_planner", "local_controller"), "r1", "no planner (agv planner), only one for r1"),
}


@pytest.fixture(scope="module")
def goals_with_parts_missing():
    """Each case's stand-in nodes on a rendezvous and namespace of its own, and its `agv goal --wait`
    run, all at once: each run mostly waits (for a planner's subscription that never comes, then for
    --timeout), so side by side they take the time of one. Also the whole stack alive, without --wait."""
    import uuid

    from tests.conftest import child_env, free_port

    cases = {**{name: (alive, robot, ("--wait", "--timeout", "2")) for name, (alive, robot, _) in MISSING_CASES.items()},
             "all-alive": (("sim", "global_planner", "local_controller"), "r0", ())}
    nodes, runs = [], {}
    try:
        for name, (alive, robot, extra) in cases.items():
            rendezvous, ns = f"tcp/127.0.0.1:{free_port()}", "t" + uuid.uuid4().hex[:8]
            nodes += _nodes(rendezvous, ns, alive, robot)
            runs[name] = subprocess.Popen(AGV + ["goal", "1", "1", *extra, "--ns", ns],
                                          env=child_env(rendezvous), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                          text=True)
        done = {}
        for name, p in runs.items():
            out, err = p.communicate(timeout=60)
            done[name] = subprocess.CompletedProcess(p.args, p.returncode, out, err)
    finally:
        for p in runs.values():
            if p.poll() is None:
                p.kill()
                p.wait()
        for n in nodes:
            n.close()
    return done


@pytest.mark.parametrize("case", MISSING_CASES)
def test_goal_wait_says_which_part_of_the_stack_is_missing(goals_with_parts_missing, case):
    """Liveliness tokens ({ns}/{robot}/alive/{service}/{id}) of stand-in nodes: `agv goal --wait`
    names the parts that serve no node for its robot, at once and in its final line."""
    said = MISSING_CASES[case][2]
    r = goals_with_parts_missing[case]
    assert r.returncode == 1
    warning = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warning) == 1 and said in warning[0], r.stderr
    assert "timeout" in r.stdout and said in r.stdout


def test_goal_with_the_whole_stack_alive_warns_of_nothing(goals_with_parts_missing):
    r = goals_with_parts_missing["all-alive"]
    assert r.returncode == 0 and "warning" not in r.stderr and "sent" in r.stderr, r.stderr


COUNTING_NODE = """
import sys, threading
from common.keys import Keys
from common.messages import Goal
from common.node import Node
from common.transport import ZenohOptions
from common.node import setup_logging
setup_logging()
node = Node("probe", ZenohOptions(listen=(sys.argv[1],)), Keys(sys.argv[2]), stats_period=0.2)
node.publisher(Keys(sys.argv[2]).goal, Goal).put(Goal(0.0, "g", 1.0, 1.0))
threading.Timer(1.5, node.stop_event.set).start()
node.spin()
node.close()
"""


@pytest.fixture(scope="module")
def counting_node_runs() -> dict:
    """COUNTING_NODE under each AGV_LOG_STATS setting, each on a rendezvous and namespace of its own,
    all at once (each mostly waits out its 1.5 s)."""
    import uuid

    from tests.conftest import child_env, free_port, run_side_by_side

    cmds, envs = {}, {}
    for setting in (None, "1", "0"):
        rendezvous, ns = f"tcp/127.0.0.1:{free_port()}", "t" + uuid.uuid4().hex[:8]
        env = child_env(rendezvous)
        env.pop("AGV_LOG_STATS", None)
        if setting is not None:
            env["AGV_LOG_STATS"] = setting
        cmds[setting] = [sys.executable, "-c", COUNTING_NODE, rendezvous, ns]
        envs[setting] = env
    return run_side_by_side(cmds, timeout=60, envs=envs)


@pytest.mark.parametrize("setting, lines", [(None, True), ("1", True), ("0", False)])
def test_counter_lines_are_opt_in_under_agv_up(counting_node_runs, setting, lines):
    r = counting_node_runs[setting]
    assert r.returncode == 0, r.stderr
    assert ("received=" in r.stderr) == lines, r.stderr


@pytest.mark.parametrize("args, value", [((), "0"), (("--stats",), "1")])
def test_agv_up_hands_its_children_quiet_counters_unless_stats(monkeypatch, rendezvous, args, value):
    """What `agv up` puts in the environment its supervised children inherit (no processes started)."""
    import os

    from typer.testing import CliRunner

    import services.stack.supervisor as supervisor
    from services.cli import app

    monkeypatch.setenv("AGV_LOG_STATS", "unset")  # restored after the test
    seen = []
    monkeypatch.setattr(supervisor.Supervisor, "run", lambda self, *a, **k: seen.append(os.environ["AGV_LOG_STATS"]) or 0)
    res = CliRunner().invoke(app, ["up", "--world", "arena", "--planner", "astar", "--controller", "pid", *args])
    assert res.exit_code == 0, res.output
    assert seen == [value]


def test_replay_shows_its_progress_on_stderr(tmp_path, rendezvous, ns):
    """`agv replay` draws a progress bar (messages sent of the recording) on stderr; stdout stays empty."""
    from common import codec
    from common.messages import Odometry
    from services.recorder.core import McapRecorder
    from tests.conftest import child_env

    path = tmp_path / "r.mcap"
    rec = McapRecorder(str(path))
    for i in range(40):
        rec.add(f"{ns}/r0/odom", codec.encode(Odometry(0.1 * i, 0.0, 0.0, 0.0, 0.0, 0.0)), 1_000_000_000 + i * 25_000_000)
    rec.close()
    r = _agv("replay", str(path), "--rate", "2", "--wait", "0", "--ns", ns, env=child_env(rendezvous))
    assert r.returncode == 0, r.stderr
    bar = [ln for ln in r.stderr.splitlines() if ln.startswith("replay ")]
    assert bar and "40/40" in bar[-1] and "messages" in bar[-1], r.stderr
    assert "replayed 40 messages" in r.stderr and r.stdout == ""


def test_actor_shows_its_progress_on_stderr(rendezvous, ns):
    """`agv actor` draws a bar of env steps (of --max-steps) with the episodes its actors report."""
    from tests.conftest import child_env

    r = _agv("actor", "--n", "1", "--max-steps", "200", "--wait-trainer", "0", "--hidden", "32,32", "--ns", ns,
             "--log-level", "WARNING", env=child_env(rendezvous), timeout=400)
    assert r.returncode == 0, r.stderr
    bar = [ln for ln in r.stderr.splitlines() if ln.startswith("actors ")]
    assert bar and "200/200 steps" in bar[-1] and "0/1 running" in bar[-1], r.stderr
    assert "episodes" in bar[-1] and "policy v" in bar[-1]


def test_plan_times_pair_each_path_with_the_planning_status_before_it():
    import numpy as np

    from common.messages import NavStatus, Path
    from services.stack.node import plan_times_ms

    def st(gid, state):
        return NavStatus(0.0, gid, state, 0, 0, 1.0, "")

    def path(gid):
        return Path(0.0, gid, "astar", "ok", np.zeros((2, 2), np.float32))

    statuses = [st("g", "planning"), st("other", "planning"), st("g", "driving"), st("g", "planning")]
    status_t = [10.0, 10.001, 10.2, 11.0]
    paths = [path("g"), path("other"), path("g")]
    path_t = [10.0297, 10.003, 11.004]
    assert plan_times_ms(statuses, status_t, paths, path_t, "g") == pytest.approx([29.7, 4.0])
    assert plan_times_ms(statuses, status_t, [path("g")], [9.0], "g") == []  # a path with no status before


def test_demo_says_sim_against_wall_time_which_shortest_and_keeps_plan_ms(tmp_path, rendezvous):
    """One short goal, the classical pair: the table names sim time and the inflated-grid shortest,
    the last line gives sim and wall time apart, and summary.json has the planner's time (not 0.0)."""
    import json

    from tests.conftest import child_env

    out = tmp_path / "demo"
    r = _agv("demo", "--world", "arena", "--planner", "astar", "--controller", "pid", "--goals", "-2.6,-2.0",
             "--time-limit", "60", "--out", str(out), env=child_env(rendezvous), timeout=400)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "sim time (s)" in r.stderr and "shortest* (m)" in r.stderr and "inflated by the robot radius" in r.stderr
    summary = json.loads((out / "summary.json").read_text())
    (res,) = summary["results"]
    assert res["outcome"] == "reached"
    assert res["plan_ms"] is not None and res["plan_ms"] > 0.0
    assert summary["sim_time_s"] == pytest.approx(res["time"], abs=0.05) and summary["wall_time_s"] > 0
    last = [ln for ln in r.stderr.splitlines() if "goals reached" in ln][-1]
    assert "1/1 goals reached" in last and "s of sim time in" in last and "s of wall time" in last


def test_the_readmes_agv_plan_example_plans():
    """The README's own `agv plan` line (its goal was once inside a cylinder's clearance) gives a path."""
    import json
    import re
    import shlex
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[2] / "README.md").read_text()
    # an example that plans on a map file (`--map site.yaml`) needs the `agv map` line before it first
    lines = [ln.split("#")[0] for ln in readme.splitlines() if re.match(r"^agv plan ", ln) and "--map" not in ln]
    assert lines, "the README has no `agv plan` example"
    for line in lines:
        r = _agv(*shlex.split(line)[1:], timeout=120)
        assert r.returncode == 0, f"{line}: {r.stdout} {r.stderr}"
        assert json.loads(r.stdout)["status"] in ("ok", "fallback") and json.loads(r.stdout)["points"]


@pytest.mark.parametrize("args, said", [
    (("--controller", "oddpg", "--controller-weights", "services/global_planner/weights/sac.safetensors"),
     "these are sac planner weights; the controller takes oddpg/ddpg/dqn weights"),
    (("--controller", "dqn", "--controller-weights", "services/local_controller/weights/oddpg.safetensors"),
     "these are oddpg controller weights; the controller --algo dqn takes dqn weights"),
    (("--planner", "sac", "--planner-weights", "services/local_controller/weights/ddpg.safetensors"),
     "these are ddpg controller weights; the planner takes sac weights"),
])
def test_weights_for_another_part_say_what_the_file_is(args, said):
    r = _agv("eval", "arena", "--limit", "1", *args)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and said in lines[0], r.stderr


def test_weights_kind_reads_the_shipped_files():
    from pathlib import Path

    from services.cliutil import weights_kind, weights_mismatch

    root = Path(__file__).resolve().parents[2] / "services"
    for f in (root / "global_planner" / "weights").glob("*.safetensors"):
        algo, part = weights_kind(str(f))
        # sac_paper.safetensors is SAC trained on the paper's state: its algo is "sac", and the
        # planner that loads it is named "sac-paper"
        assert part == "planner" and f.stem.startswith(algo)
        assert weights_mismatch(str(f), "planner", f.stem.replace("_", "-")) is None
    for f in (root / "local_controller" / "weights").glob("*.safetensors"):
        algo, part = weights_kind(str(f))
        assert part == "controller" and f.stem.startswith(algo)
        assert weights_mismatch(str(f), "controller", algo) is None
    assert weights_kind(str(root.parent / "README.md")) is None

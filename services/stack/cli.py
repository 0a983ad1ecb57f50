"""`agv up`, `agv goal`, `agv demo`, `agv eval`: the stack of the paper's Figure 1 as processes."""

from __future__ import annotations

import dataclasses
import logging
import math
import sys
import threading
import time
import uuid
from collections.abc import Sequence
from typing import Annotated

import typer

from common.node import setup_logging
from services.cliutil import ZenohArgs, fail, odom_noise_option, stderr_console, zenoh_block
from services.local_controller.core import CONTROLLERS

CONTROLLER_CHOICES = tuple(CONTROLLERS)  # the controller registry's names
CONTROLLER_HELP = " | ".join(CONTROLLER_CHOICES)
PLANNER_HELP = "a planner of the global planner's registry (sac, astar, ...; a wrong name lists them)"


def planner_choices() -> tuple[str, ...]:
    """The planner registry's names; imported when a command runs, since the planner core pulls in
    scipy, which `agv` need not load for every command (a spawned controller, `agv topics`)."""
    from services.global_planner.core import PLANNERS

    return tuple(PLANNERS)


def _check_algos(planner: str, controller: str, direct: bool = False) -> None:
    planners = planner_choices() + (("direct",) if direct else ())
    if planner not in planners:
        fail(f"--planner must be one of {', '.join(planners)}, not {planner!r}")
    if controller not in CONTROLLER_CHOICES:
        fail(f"--controller must be one of {', '.join(CONTROLLER_CHOICES)}, not {controller!r}")


def _zenoh_args(zenoh: ZenohArgs) -> list[str]:
    args: list[str] = []
    for c in zenoh.connect:
        args += ["--connect", c]
    for endpoint in zenoh.listen:
        args += ["--listen", endpoint]
    if zenoh.zenoh_config:
        args += ["--zenoh-config", zenoh.zenoh_config]
    if zenoh.mode != "peer":
        args += ["--mode", zenoh.mode]
    return args


@dataclasses.dataclass(frozen=True)
class Localize:
    """`agv up --map site.yaml --localize`: the map file served by `agv localize` (the sim serves
    none), the sim's odometry drifting, a localiser per robot, and planner and controller on its pose."""

    map_yaml: str
    initial_pose: tuple[float, float, float] | None = None  # None: global localisation
    odom_noise: tuple[float, float] = (0.02, 0.5)          # velocity error, deg/s drift


def stack_specs(world: str, planner: str, controller: str, ns: str, robot: str | Sequence[str], seed: int,
                clock: str, rtf: float, zargs: list[str], embedded_router: str | None,
                role_args: dict[str, list[str]] | None = None, view_port: int | None = None,
                weights: dict[str, str] | None = None, localize: Localize | None = None):
    """The router (when embedded), one sim with every robot, a planner and a controller per robot
    (named planner-r1, controller-r1 when there are several), and `agv view` on ``view_port`` when
    given; ``role_args`` adds options to a service by its role name (`agv up --secure`: each its own
    client config); ``weights`` maps a learned part (planner, controller) to its safetensors file;
    ``localize`` adds `agv localize` per robot (the first also serves the map) and puts planner and
    controller on its pose."""
    from services.stack.supervisor import ServiceSpec, agv_argv

    robots = (robot,) if isinstance(robot, str) else tuple(robot)
    own = role_args or {}
    common = ["--ns", ns, *zargs]
    if embedded_router:
        common += ["--connect", embedded_router]
    specs = []
    if embedded_router:
        specs.append(ServiceSpec("router", agv_argv("router", "--listen", embedded_router)))
    fleet = ["--robots", ",".join(robots)] if len(robots) > 1 else ["--robot", robots[0]]
    sim_loc: list[str] = []
    if localize is not None:
        ve, drift_deg = localize.odom_noise
        sim_loc = ["--no-map", "--odom-vel-error", str(ve), "--odom-drift", str(math.radians(drift_deg))]
    specs.append(ServiceSpec("sim", agv_argv("sim", "--world", world, *fleet, "--clock", clock, "--rtf", str(rtf),
                                             "--seed", str(seed), *sim_loc, *common, *own.get("sim", []))))
    for i, r in enumerate(robots):
        suffix = f"-{r}" if len(robots) > 1 else ""
        pose = ["--pose-source", "pose"] if localize is not None else []
        if localize is not None:
            init = ["--initial-pose", *(str(v) for v in localize.initial_pose)] if localize.initial_pose else []
            specs.append(ServiceSpec("localizer" + suffix, agv_argv(
                "localize", "--map", localize.map_yaml, "--robot", r, *init,
                *([] if i == 0 else ["--no-serve-map"]), *common, *own.get("localizer", []))))
        for part, algo in (("planner", planner), ("controller", controller)):
            w = ["--weights", weights[part]] if weights and part in weights else []
            specs.append(ServiceSpec(part + suffix, agv_argv(part, "--algo", algo, "--robot", r, *w, *pose, *common,
                                                             *own.get(part, []))))
    if view_port is not None:
        specs.append(ServiceSpec("viewer", agv_argv("view", "--port", str(view_port), *common,
                                                    *own.get("viewer", []))))
    return specs


@zenoh_block(without=("log_level",))
def up(
    world: Annotated[str, typer.Option(help="world name, TOML path or map_server YAML")] = "arena_dynamic",
    planner: Annotated[str, typer.Option(help=PLANNER_HELP)] = "sac",
    controller: Annotated[str, typer.Option(help=CONTROLLER_HELP)] = "oddpg",
    seed: Annotated[int, typer.Option(help="sim seed")] = 0,
    clock: Annotated[str, typer.Option(help="realtime | lockstep")] = "realtime",
    rtf: Annotated[float, typer.Option(help="real-time factor (realtime clock)")] = 1.0,
    stats: Annotated[bool, typer.Option("--stats", help="each service logs its per-key counters every 10 s")] = False,
    secure: Annotated[bool, typer.Option("--secure", help="roles on the bus: a loopback router with the roles ACL and "
                                         "throwaway credentials; each service logs in as its role")] = False,
    view: Annotated[bool, typer.Option("--view", help="also start `agv view`: the stack live in Foxglove "
                                                      "(ws://127.0.0.1:8765)")] = False,
    view_port: Annotated[int, typer.Option("--view-port", help="with --view: its port on 127.0.0.1")] = 8765,
    robots: Annotated[str | None, typer.Option("--robots", help="a fleet, as 'r0,r1,...': one sim with every robot "
                                                                "(each in the others' lidar), a planner and a "
                                                                "controller per robot (in place of --robot)")] = None,
    weights: Annotated[list[str] | None, typer.Option("--weights", metavar="PART=FILE", help="safetensors weights of "
                                                      "a learned part: planner=FILE or controller=FILE (repeatable, "
                                                      "or comma-separated; default: the shipped ones)")] = None,
    map_yaml: Annotated[str | None, typer.Option("--map", help="with --localize: the built map (agv map's YAML) "
                                                 "the planner plans on and the robot localises on")] = None,
    localize: Annotated[bool, typer.Option("--localize", help="drive on a localised pose: agv localize per robot "
                                           "on --map, the sim's odometry drifting (--odom-noise)")] = False,
    initial_pose: Annotated[tuple[float, float, float] | None, typer.Option(
        "--initial-pose", metavar="X Y THETA", help="with --localize: where the robot starts on the map; "
        "without it, global localisation")] = None,
    odom_noise: Annotated[str, typer.Option("--odom-noise", help="with --localize: VELOCITY_ERROR,DRIFT_DEG_S "
                                            "of the sim's odometry")] = "0.02,0.5",
    zenoh: ZenohArgs = ZenohArgs(),
) -> None:
    """Start sim, planner and controller as supervised processes (a crashed one is restarted);
    with --robots, one sim with the whole fleet and a planner and a controller per robot;
    with --map site.yaml --localize, a localiser per robot, and planner and controller on its pose."""
    setup_logging()
    _quiet_counters(stats)
    from common.transport import rendezvous_endpoint
    from services.stack.supervisor import Supervisor

    _check_algos(planner, controller)
    _check_world(world)
    fleet = _fleet(robots, zenoh)
    parts = _weights(weights, planner, controller)
    loc = _localize(map_yaml, localize, initial_pose, odom_noise, fleet)
    zenoh.options()
    view_at = _view_port(view, view_port)
    explicit = bool(zenoh.connect or zenoh.listen or zenoh.zenoh_config)
    if secure:
        if explicit or zenoh.mode != "peer":
            fail("--secure starts its own loopback router: leave out --connect, --listen, --mode and --zenoh-config")
        from services.stack.secure import SecureStack

        with SecureStack(zenoh.ns) as sec:
            specs = [sec.router_spec(), *stack_specs(world, planner, controller, zenoh.ns, fleet, seed, clock,
                                                      rtf, [], None, role_args=sec.role_args(),
                                                      view_port=view_at, weights=parts, localize=loc)]
            sec.announce()
            code = Supervisor(specs).run()
        raise typer.Exit(code)
    router = None if explicit else rendezvous_endpoint()
    if router is not None and _endpoint_in_use(router):
        logging.getLogger("agv.up").info("a router or peer already listens at %s: joining it", router)
        router, zenoh = None, dataclasses.replace(zenoh, connect=(rendezvous_endpoint(),))
    specs = stack_specs(world, planner, controller, zenoh.ns, fleet, seed, clock, rtf,
                        _zenoh_args(zenoh), router, view_port=view_at, weights=parts, localize=loc)
    # 1 when the supervisor gave a service up (it said why in one line): docker or systemd sees it
    raise typer.Exit(Supervisor(specs).run())


def _localize(map_yaml: str | None, localize: bool, initial_pose, odom_noise: str,
              fleet: tuple[str, ...]) -> Localize | None:
    """--map / --localize / --initial-pose checked together (one line, exit 2, before anything starts)."""
    if not localize:
        if map_yaml or initial_pose:
            fail("--map and --initial-pose go with --localize (without it the sim serves the world's own map)")
        return None
    if not map_yaml:
        fail("--localize needs --map site.yaml (agv map builds one)")
    if initial_pose is not None and len(fleet) > 1:
        fail("--initial-pose is one robot's: with --robots each robot localises globally")
    from pathlib import Path

    _check_map_file(map_yaml)
    if initial_pose is not None:
        from common.grid import load_map_server

        grid = load_map_server(map_yaml)
        if not all(math.isfinite(v) for v in initial_pose) or not grid.in_bounds(*grid.world_to_cell(*initial_pose[:2])):
            fail(f"--initial-pose {initial_pose} is not on the map {map_yaml}")
    return Localize(str(Path(map_yaml).resolve()), tuple(initial_pose) if initial_pose else None,
                    odom_noise_option(odom_noise))


def _fleet(robots: str | None, zenoh: ZenohArgs) -> tuple[str, ...]:
    """--robots as names (each checked as a key chunk), or --robot alone; bad ones are one line, exit 2."""
    if robots is None:
        zenoh.keys()
        return (zenoh.robot,)
    from services.viewer.cli import parse_robots

    names = parse_robots(robots)
    if not names:
        fail("--robots must name at least one robot, as 'r0,r1'")
    for r in names:
        zenoh.keys(r)
    return names


WEIGHTED_PARTS = ("planner", "controller")


def _weights(given: list[str] | None, planner: str, controller: str) -> dict[str, str]:
    """--weights planner=FILE,controller=FILE as {part: file}; an unknown part, a missing file or
    weights of another part or algorithm are one line and exit 2, before any process starts."""
    from pathlib import Path

    from services.cliutil import weights_mismatch

    out: dict[str, str] = {}
    for item in (i.strip() for g in given or () for i in g.split(",") if i.strip()):
        part, eq, path = item.partition("=")
        part = part.strip()
        if not eq or part not in WEIGHTED_PARTS or not path.strip():
            fail(f"--weights takes {' or '.join(p + '=FILE' for p in WEIGHTED_PARTS)}, not {item!r}")
        if part in out:
            fail(f"--weights names the {part} twice")
        path = path.strip()
        algo = planner if part == "planner" else controller
        learned = _learned_algos(part)
        if algo not in learned:
            fail(f"--weights {part}={path}: the {part} {algo} has no weights (learned: {', '.join(learned)})")
        if not Path(path).is_file():
            fail(f"--weights {part}={path}: no such file")
        if wrong := weights_mismatch(path, part, algo):
            fail(wrong)
        out[part] = str(Path(path).resolve())
    return out


def _learned_algos(part: str) -> tuple[str, ...]:
    """The algorithms of a part that load weights (the others refuse --weights)."""
    if part == "planner":
        from services.global_planner.core import REGISTRY

        return tuple(name for name, spec in REGISTRY.items() if spec.weights is not None)
    from services.cliutil import CONTROLLER_WEIGHTS

    return tuple(CONTROLLER_WEIGHTS)


def _view_port(view: bool, port: int) -> int | None:
    """--view's port (None without --view); a bad or taken one is one line and exit 2."""
    if not view:
        return None
    if not 0 < port <= 65535:
        fail(f"--view-port must be 1..65535, not {port}")
    if _endpoint_in_use(f"tcp/127.0.0.1:{port}"):
        fail(f"--view-port {port}: something already listens on 127.0.0.1:{port} (another agv view?)")
    return port


def _quiet_counters(stats: bool) -> None:
    """The services' 10-second counter lines drown the stack's own output: opt-in (--stats).
    The children inherit the setting (`agv topics` shows the same counts live)."""
    import os

    from common.node import STATS_LOG_ENV

    os.environ[STATS_LOG_ENV] = "1" if stats else "0"


def _endpoint_in_use(endpoint: str) -> bool:
    """True when something already listens on a tcp/HOST:PORT endpoint."""
    import socket

    try:
        host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
        with socket.create_connection((host.strip("[]"), int(port)), timeout=0.5):
            return True
    except (OSError, ValueError, IndexError):
        return False


def _check_world(world: str) -> None:
    try:
        from services.sim.world import load_world
    except ImportError:
        return
    try:
        load_world(world)
    except ValueError as e:
        fail(str(e))


@zenoh_block(without=("log_level",))
def goal(
    x: Annotated[float, typer.Argument(help="goal x (m); negative values work as they are: agv goal -2 1.5")],
    y: Annotated[float, typer.Argument(help="goal y (m)")],
    wait: Annotated[bool, typer.Option("--wait", help="follow nav_status until reached or failed")] = False,
    timeout: Annotated[float, typer.Option(help="give up after this many seconds with --wait")] = 120.0,
    zenoh: ZenohArgs = ZenohArgs(),
) -> None:
    """Send a Goal; with --wait, show a live progress line and exit 0 reached, 1 failed."""
    setup_logging("WARNING")

    from common import messages as m
    from common.bounds import BoundsError, check_goal, default_area
    from common.transport import Publisher, QoS, Subscriber, open_session

    try:  # the planner would count and drop it: say so here, before anything is sent
        check_goal(m.Goal(0.0, "", float(x), float(y)), default_area())
    except BoundsError as e:
        fail(f"agv goal: {e}")
    keys = zenoh.keys()
    try:
        session = open_session(zenoh.options())
    except typer.Exit:
        raise
    except Exception as e:
        fail(f"cannot open zenoh session: {e}")
    goal_id = uuid.uuid4().hex[:8]
    latest: dict[str, m.NavStatus] = {}
    done = threading.Event()

    def on_status(st: m.NavStatus, _key: str) -> None:
        if st.goal_id != goal_id:
            return
        latest["s"] = st
        if st.state in ("reached", "failed"):
            done.set()

    sub = Subscriber(session, keys.nav_status, m.NavStatus, on_status, QoS.COMMAND)
    pub = Publisher(session, keys.goal, m.Goal, QoS.COMMAND)
    pub.wait_matched(5.0)  # the planner's subscription; by then the session has met the stack's peers
    missing = missing_stack(session, keys)
    if missing:
        print(f"warning: {missing}; the goal waits for them (agv up starts the whole stack)", file=sys.stderr)
    time.sleep(0.2)
    pub.put(m.Goal(0.0, goal_id, float(x), float(y)))
    console = stderr_console()
    print(f"goal {goal_id} sent: ({x:.2f}, {y:.2f})", file=sys.stderr)
    code = 0
    if wait:
        t0 = time.monotonic()
        next_check = t0 + 2.0
        with console.status(f"waiting: {missing}" if missing else "waiting for the planner...") as status:
            while not done.wait(0.2):
                s = latest.get("s")
                el = time.monotonic() - t0
                if s is not None:
                    status.update(f"{s.state}: waypoint {s.waypoint_index}/{s.n_waypoints}, "
                                  f"{s.distance_to_goal:.2f} m to go, {el:.0f} s {s.detail}")
                elif missing and time.monotonic() >= next_check:  # say when they come up
                    next_check = time.monotonic() + 2.0
                    missing = missing_stack(session, keys)
                    status.update(f"waiting: {missing}" if missing else "waiting for the planner...")
                if el > timeout:
                    break
        s = latest.get("s")
        outcome = s.state if s is not None and done.is_set() else "timeout"
        el = time.monotonic() - t0
        why = f" ({s.detail})" if s and s.detail else (f" ({missing})" if s is None and missing else "")
        print(f"goal {goal_id}: {outcome} after {el:.1f} s{why}")
        code = 0 if outcome == "reached" else 1
    sub.close()
    pub.close()
    session.close()
    raise typer.Exit(code)




STACK_PARTS = (("sim", "sim", "agv sim"), ("global_planner", "planner", "agv planner"),
               ("local_controller", "controller", "agv controller"))


def missing_stack(session, keys) -> str:
    """'' when a sim, a planner and a controller serve ``keys.robot`` (their liveliness tokens),
    else which are missing, in words: 'no controller (agv controller) alive for robot r0 in 'agv''."""
    from services.tools.cli import live_nodes

    nodes = live_nodes(session, keys)
    gone = []
    for service, word, command in STACK_PARTS:
        if any(n[0] == service and keys.robot in n[2] for n in nodes):
            continue
        if service == "sim" and any(n[0] == "sim" for n in nodes):
            continue  # one sim may drive several robots (--robots) and name only its first: trust it
        others = sorted({r for n in nodes if n[0] == service for r in n[2]})
        gone.append(f"no {word} ({command})" + (f", only one for {', '.join(others)}" if others else ""))
    if not gone:
        return ""
    return f"{', '.join(gone)} alive for robot {keys.robot} in '{keys.ns}'"


def _run_eval(runner, scen, limit: int, label: str):
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    eps = scen.episodes[:limit] if limit > 0 else scen.episodes
    results = []
    counts = {"reached": 0, "collision": 0, "timeout": 0, "no_path": 0, "lost": 0}
    with Progress(TextColumn("{task.description}", style="bold", markup=False), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  TextColumn("{task.fields[stats]}"), transient=False) as prog:
        task = prog.add_task(label, total=len(eps), stats="")
        for ep in eps:
            r = runner.run_episode(ep, scen.time_limit)
            results.append(r)
            counts[r.outcome] += 1
            prog.update(task, advance=1, stats=" ".join(f"{k}={v}" for k, v in counts.items() if v))
    return results


def _summary_table(title: str, summary: dict):
    from rich.table import Table

    t = Table(title=title)
    t.add_column("metric")
    t.add_column("value", justify="right")
    for k, v in summary.items():
        t.add_row(k, "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v)))
    return t


def eval_cmd(
    scenarios: Annotated[str, typer.Argument(help="scenario JSON (or a shipped set name, e.g. arena)")],
    planner: Annotated[str, typer.Option(help=PLANNER_HELP + ", or direct (one waypoint at the goal)")] = "sac",
    controller: Annotated[str, typer.Option(help=CONTROLLER_HELP)] = "oddpg",
    distributed: Annotated[bool, typer.Option("--distributed", help="run real processes in lockstep")] = False,
    out: Annotated[str | None, typer.Option(help="result JSON (default runs/eval-<time>.json)")] = None,
    limit: Annotated[int, typer.Option(help="only the first N episodes (0 = all)")] = 0,
    planner_weights: Annotated[str | None, typer.Option(help="planner safetensors")] = None,
    controller_weights: Annotated[str | None, typer.Option(help="controller safetensors")] = None,
    map_file: Annotated[str | None, typer.Option("--map", help="plan on a built map (map_server YAML from agv map) "
                                                 "instead of the world's own raster")] = None,
    localize: Annotated[bool, typer.Option("--localize", help="drive on the pose localised on the map from the "
                                           "scans (odometry drifts: --odom-noise, default 0.02,0.5)")] = False,
    odom_noise: Annotated[str | None, typer.Option("--odom-noise", help="VELOCITY_ERROR,DRIFT_DEG_S "
                                                   "(e.g. 0.02,0.5); off unless --localize")] = None,
) -> None:
    """Evaluate planner x controller on a scenario set; prints a summary table, writes the JSON."""
    import json

    from services.stack.metrics import ScenarioError, load_scenarios, summarize
    from services.stack.scenarios import resolve_scenarios

    setup_logging("WARNING")
    _check_algos(planner, controller, direct=True)
    try:
        scen = load_scenarios(resolve_scenarios(scenarios))
    except ScenarioError as e:
        fail(str(e))
    _check_world(scen.world)
    noise = odom_noise_option(odom_noise) if odom_noise else None
    if (map_file or localize or noise) and distributed:
        fail("--map, --localize and --odom-noise run in process: leave out --distributed")
    if map_file:
        _check_map_file(map_file)
    runner = _make_runner(scen.world, planner, controller, distributed, planner_weights, controller_weights,
                          map_file=map_file, localize=localize, odom_noise=noise)
    try:
        results = _run_eval(runner, scen, limit, f"{scen.world} {planner}+{controller}")
    finally:
        runner.close()
    summary = summarize(results)
    doc = {"world": scen.world, "planner": planner, "controller": controller, "distributed": distributed,
           "map": map_file, "localize": localize, "odom_noise": list(runner.odom_noise) if localize or noise else None,
           "time_limit": scen.time_limit, "summary": summary, "episodes": [r.to_json() for r in results]}
    path = _out_path(out, "eval")
    path.write_text(json.dumps(doc, indent=1) + "\n")
    stderr_console().print(_summary_table(f"{scen.world}: {planner} + {controller}", summary))
    print(f"results written to {path}", file=sys.stderr)


def _check_map_file(path: str) -> None:
    from common.grid import load_map_server

    try:
        load_map_server(path)
    except (ValueError, OSError) as e:
        fail(f"--map: {e}")


def _make_runner(world, planner, controller, distributed, planner_weights, controller_weights, **in_process):
    from services.cliutil import weights_mismatch

    for path, part, algo in ((planner_weights, "planner", planner), (controller_weights, "controller", controller)):
        wrong = weights_mismatch(path, part, algo)  # before any process starts: say what the file is
        if wrong:
            fail(wrong)
    try:
        if distributed:
            from services.stack.node import DistributedStack

            return DistributedStack(world, planner, controller, planner_weights, controller_weights)
        from services.stack.core import NavStack

        return NavStack(world, planner, controller, planner_weights, controller_weights, **in_process)
    except ValueError as e:  # bad weights file, unknown world
        fail(str(e))


def _out_path(out: str | None, stem: str):
    from datetime import datetime
    from pathlib import Path

    if out:
        p = Path(out)
    else:
        p = Path("runs") / f"{stem}-{datetime.now().strftime('%Y%m%d-%H%M%S')}.json"
    p.parent.mkdir(parents=True, exist_ok=True)
    return p


def register(app: typer.Typer) -> None:
    app.command()(up)
    # negative coordinates are values, not options
    app.command(context_settings={"ignore_unknown_options": True})(goal)
    app.command("eval")(eval_cmd)
    app.command()(demo)


DEMO_GOALS = [  # each needs the global planner: the straight line to it is blocked
    (-3.2, 3.2, "across the map, behind the long wall"),
    (2.2, 1.9, "inside the concave U"),
    (-1.6, -2.6, "under the low wall, past the pillar"),
    (2.0, -3.2, "round the wall into the lower right"),
]


DEMO_SHORTEST_NOTE = ("* shortest: the collision-free any-angle path on the map inflated by the robot radius + 5 cm, "
                      "the length SPL divides by; the robot may pass closer to corners than that, so its path can be "
                      "shorter")


def demo(
    world: Annotated[str, typer.Option(help="world")] = "arena_dynamic",
    planner: Annotated[str, typer.Option(help=PLANNER_HELP)] = "sac",
    controller: Annotated[str, typer.Option(help=CONTROLLER_HELP)] = "oddpg",
    time_limit: Annotated[float, typer.Option(help="sim seconds per goal (waiting for movers takes time)")] = 90.0,
    out: Annotated[str | None, typer.Option(help="output folder (default runs/<timestamp>)")] = None,
    seed: Annotated[int, typer.Option(help="sim seed")] = 0,
    goals_opt: Annotated[str | None, typer.Option("--goals", help="goals as 'x,y;x,y;...' (default: the demo's)")] = None,
) -> None:
    """The main job: the stack as processes on arena_dynamic, a sequence of goals that need the
    global planner; a table on screen, summary.json and a trajectory PNG in runs/<timestamp>/."""
    import json
    from datetime import datetime
    from pathlib import Path

    from rich.table import Table

    from services.stack.plot import plot_trajectories

    setup_logging("WARNING")
    _quiet_counters(False)
    _check_algos(planner, controller)
    _check_world(world)
    folder = Path(out) if out else Path("runs") / datetime.now().strftime("%Y%m%d-%H%M%S")
    folder.mkdir(parents=True, exist_ok=True)
    console = stderr_console()
    if goals_opt:
        try:
            goals = [tuple(float(v) for v in g.split(",")) for g in goals_opt.split(";") if g.strip()]
            assert goals and all(len(g) == 2 for g in goals)
        except (ValueError, AssertionError):
            fail(f"--goals must look like '1.5,2;-3,0.5', not {goals_opt!r}")
    else:
        goals = [(x, y) for x, y, _ in DEMO_GOALS] if world == "arena_dynamic" else _default_goals(world)
    notes = {(x, y): n for x, y, n in DEMO_GOALS}
    console.print(f"[bold]AGV Nav demo[/]: {world}, planner {planner}, controller {controller}, "
                  f"{len(goals)} goals; starting sim, planner and controller as processes...")
    t_wall = time.monotonic()
    stack = _make_runner(world, planner, controller, True, None, None)
    traces: list = []
    try:
        with console.status("driving...") as status:
            def on_status(st) -> None:
                status.update(f"{st.state}: waypoint {st.waypoint_index + 1}/{st.n_waypoints}, "
                              f"{st.distance_to_goal:.2f} m to go (sim t={st.stamp:.1f} s) {st.detail}")

            start = stack.world.start_for(0)
            results = stack.run_mission(start, goals, time_limit, seed, on_status, traces)
    finally:
        stack.close()
    wall = time.monotonic() - t_wall
    table = Table(title=f"demo on {world}: {planner} + {controller}", caption=DEMO_SHORTEST_NOTE)
    for c in ("goal", "where", "outcome", "sim time (s)", "path (m)", "shortest* (m)", "plan (ms)", "replans"):
        table.add_column(c, justify="right" if c not in ("where", "outcome") else "left")
    for g, r in zip(goals, results, strict=False):
        color = "green" if r.outcome == "reached" else "red"
        table.add_row(f"({g[0]:.1f}, {g[1]:.1f})", notes.get(g, ""), f"[{color}]{r.outcome}[/]", f"{r.time:.1f}",
                      f"{r.path_length:.2f}", f"{r.shortest_length:.2f}",
                      f"{r.plan_ms:.1f}" if r.plan_ms == r.plan_ms else "-", str(r.replans))
    for g in goals[len(results):]:
        table.add_row(f"({g[0]:.1f}, {g[1]:.1f})", notes.get(g, ""), "[red]not tried[/]", "-", "-", "-", "-", "-")
    console.print(table)
    runs = [dict(poses=tr.poses, plans=tr.plans, movers=[], goal=r.goal, start=r.start, outcome=r.outcome,
                 label=f"goal {i + 1}") for i, (tr, r) in enumerate(zip(traces, results, strict=True))]
    png = plot_trajectories(stack.grid_msg, runs, folder / "trajectory.png",
                            f"{world}: {planner} + {controller}", mover_tracks=stack.world.movers)
    reached = sum(r.outcome == "reached" for r in results)
    sim_time = sum(r.time for r in results)
    summary = {"world": world, "planner": planner, "controller": controller, "seed": seed,
               "goals_reached": reached, "goals": len(goals), "sim_time_s": round(sim_time, 1),
               "wall_time_s": round(wall, 1),
               "notes": {"time": "sim seconds from the goal to the outcome",
                         "shortest_length": DEMO_SHORTEST_NOTE.removeprefix("* shortest: "),
                         "plan_ms": "the planner's mean time per plan: from its 'planning' status to its Path"},
               "results": [r.to_json() for r in results]}
    (folder / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    console.print(f"{reached}/{len(goals)} goals reached: {sim_time:.0f} s of sim time in {wall:.0f} s of wall time "
                  f"(lockstep: the sim steps as fast as the services answer, start-up included); "
                  f"wrote {folder / 'summary.json'} and {png}")
    raise typer.Exit(0 if reached == len(goals) else 1)


def _default_goals(world: str) -> list[tuple[float, float]]:
    from services.sim.world import GEN_PREFIX

    if world.startswith(GEN_PREFIX):  # a generated world has no scenario set: four goals drawn from it
        import numpy as np

        from services.sim.procgen import load_gen, valid_goals

        # reachable on the planner's inflation (radius + 0.15 m), 2 m or more from the start, fixed per world
        goals = valid_goals(load_gen(world), 4, np.random.default_rng(0), min_distance=2.0, margin=0.15)
        return [(float(x), float(y)) for x, y in goals]
    from services.stack.metrics import load_scenarios
    from services.stack.scenarios import resolve_scenarios

    try:
        return [e.goal for e in load_scenarios(resolve_scenarios(world)).episodes[:4]]
    except Exception:
        fail(f"no demo goals for world {world!r}")

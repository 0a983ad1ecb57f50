"""AgvNavEnv (fast caster) steps/s against IR-SIM's, on the same room, measured in the same run.

IR-SIM (``irsim``, 2.12) is the pure-Python simulator the DRL-robot-navigation-IR-SIM repo trains
in. Both sides get one comparable room: 8 x 8 m, walled, with 7 obstacles (4 boxes, 3 cylinders),
a differential-drive disc of 0.2 m and a 360-beam, 180 degree, 10 m lidar, driven by the same
seeded commands (v in [0, 0.5] m/s, w in [-1, 1] rad/s, one per 0.1 s step). An episode ends on a
collision (both), on reaching the goal or after 500 steps (AgvNavEnv); the resets are not timed.

- AgvNavEnv: ``env.step(action)``, i.e. the drive, contacts, the scan with its noise, reward and
  the 124-value observation.
- IR-SIM: ``env.step(action)`` plus what an RL wrapper reads each step, as the
  DRL-robot-navigation-IR-SIM wrapper does: ``env.get_lidar_scan()``, the robot's state and its
  collision flag. Headless (no figure, MPLBACKEND=Agg), noise-free lidar (less work for it).

Each run times AgvNavEnv before and after IR-SIM (the machine's load drifts) and IR-SIM in
between; the ratio is AgvNavEnv's mean rate over IR-SIM's, and the result is the median ratio over
``--runs`` runs (target >= 3).

This script installs nothing. IR-SIM's half runs in a subprocess of ``--irsim-python`` (default:
this interpreter), so IR-SIM may live in a venv of its own::

    python3 -m venv /tmp/irsim-venv && /tmp/irsim-venv/bin/pip install ir-sim==2.12.0
    .venv/bin/python bench/peer_irsim.py --irsim-python /tmp/irsim-venv/bin/python

When that interpreter cannot ``import irsim`` it prints ``{"skipped": true, ...}`` and exits 0.
JSON on stdout, nothing else; bad arguments: one line on stderr, exit 2.

Measured (3 runs of 2000 steps, a shared and busy 2-core machine, commit 10a225b): AgvNavEnv
~2000-4000 steps/s, IR-SIM 2.12 ~150-290 steps/s (its lidar intersects each beam with shapely
geometry: ~4-6 ms a step), median ratio 14.0 (runs 14.0, 9.7, 14.3; 15.0 before this commit's env
changes, on a less busy moment: the ratio is the load-independent figure). Target >= 3: met.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TARGET = 3.0
HALF = 4.0  # m: the room is [-4, 4] x [-4, 4]
WALL = 0.1  # m, our perimeter's thickness (just inside the bounds)
# the 7 obstacles: boxes (cx, cy, sx, sy, yaw), cylinders (cx, cy, r)
BOXES = ((2.0, 2.0, 0.6, 0.6, 0.0), (-2.2, 1.6, 0.8, 0.4, 0.5), (1.8, -2.2, 0.5, 0.9, 0.0),
         (-1.0, -2.8, 1.2, 0.3, 0.0))
CYLINDERS = ((-1.8, -1.8, 0.3), (1.5, 0.2, 0.25), (-0.3, 2.6, 0.2))
START = (0.0, 0.0, 0.0)
GOAL = (3.0, 3.2)
V_MAX, W_MAX, RADIUS = 0.5, 1.0, 0.2
BEAMS, FOV, RANGE_MAX, DT = 360, float(np.pi), 10.0, 0.1


def commands(n: int, seed: int) -> np.ndarray:
    """[n, 2] (v, w): the same drive for both simulators."""
    rng = np.random.default_rng(seed)
    return np.stack([rng.uniform(0.0, V_MAX, n), rng.uniform(-W_MAX, W_MAX, n)], 1)


# ---------------------------------------------------------------------------- IR-SIM's half


def irsim_yaml() -> str:
    """The room in IR-SIM's world YAML: the perimeter as four thin rectangles, as ours is."""
    obst = []
    for x, y, sx, sy in ((0.0, HALF - WALL / 2, 2 * HALF, WALL), (0.0, -HALF + WALL / 2, 2 * HALF, WALL),
                         (HALF - WALL / 2, 0.0, WALL, 2 * HALF), (-HALF + WALL / 2, 0.0, WALL, 2 * HALF)):
        obst.append(f"  - shape: {{name: 'rectangle', length: {sx}, width: {sy}}}\n    state: [{x}, {y}, 0]")
    for x, y, sx, sy, yaw in BOXES:
        obst.append(f"  - shape: {{name: 'rectangle', length: {sx}, width: {sy}}}\n    state: [{x}, {y}, {yaw}]")
    for x, y, r in CYLINDERS:
        obst.append(f"  - shape: {{name: 'circle', radius: {r}}}\n    state: [{x}, {y}, 0]")
    return (f"world:\n  height: {2 * HALF}\n  width: {2 * HALF}\n  offset: [{-HALF}, {-HALF}]\n"
            f"  step_time: {DT}\n  sample_time: {DT}\n  collision_mode: 'stop'\n"
            "robot:\n  - kinematics: {name: 'diff'}\n"
            f"    shape: {{name: 'circle', radius: {RADIUS}}}\n"
            f"    vel_min: [0, {-W_MAX}]\n    vel_max: [{V_MAX}, {W_MAX}]\n"
            f"    state: [{START[0]}, {START[1]}, {START[2]}, 0]\n    goal: [{GOAL[0]}, {GOAL[1]}, 0]\n"
            "    sensors:\n      - name: 'lidar2d'\n        range_min: 0\n"
            f"        range_max: {RANGE_MAX}\n        angle_range: {FOV}\n        number: {BEAMS}\n"
            "        noise: False\n"
            "obstacle:\n" + "\n".join(obst) + "\n")


def irsim_worker(steps: int, seed: int) -> dict:
    """Runs in --irsim-python: only numpy and irsim are imported here."""
    import irsim

    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "room.yaml")
        with open(path, "w") as f:
            f.write(irsim_yaml())
        env = irsim.make(path, display=False, headless=True, log_level="ERROR")
    cmds = commands(steps, seed)
    elapsed, episodes, beams = 0.0, 0, 0
    for v, w in cmds.tolist():
        action = np.array([[v], [w]])
        t0 = time.perf_counter()
        env.step(action)
        ranges = env.get_lidar_scan()["ranges"]
        _state = env.robot.state
        collided = env.robot.collision
        elapsed += time.perf_counter() - t0
        beams = len(ranges)
        if collided or env.done():
            env.reset()
            episodes += 1
    return {"steps_per_s": steps / elapsed, "episodes": episodes, "beams": beams,
            "version": getattr(irsim, "__version__", "?")}


def run_irsim(python: str, steps: int, seed: int) -> dict:
    env = dict(os.environ, MPLBACKEND="Agg", PYTHONUNBUFFERED="1")
    out = subprocess.run([python, os.path.abspath(__file__), "--worker", "--steps", str(steps), "--seed", str(seed)],
                         capture_output=True, text=True, env=env, timeout=600, cwd=tempfile.gettempdir())
    if out.returncode != 0:
        tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"IR-SIM worker failed: {tail}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def irsim_importable(python: str) -> str:
    """'' if `python` can import irsim, else why not (one line)."""
    try:
        # the script itself, as the worker runs: sys.path[0] is bench/, not the cwd (where a
        # stray folder named irsim would import as an empty namespace package)
        out = subprocess.run([python, os.path.abspath(__file__), "--check"], capture_output=True, text=True, timeout=120,
                             env=dict(os.environ, MPLBACKEND="Agg"), cwd=tempfile.gettempdir())
    except OSError as e:  # no such interpreter: a bad argument, not a missing package
        print(f"error: --irsim-python {python}: {e.strerror}", file=sys.stderr)
        sys.exit(2)
    if out.returncode != 0:
        return (out.stderr.strip().splitlines() or ["import irsim failed"])[-1]
    return ""


# ---------------------------------------------------------------------------- our half


def our_world():
    sys.path.insert(0, ROOT)
    from services.sim.world import parse_world

    raw = {"name": "peer_room", "bounds": [-HALF, -HALF, HALF, HALF], "perimeter": True, "start": list(START),
           "box": [{"center": [x, y], "size": [sx, sy], "yaw": yaw} for x, y, sx, sy, yaw in BOXES],
           "cylinder": [{"center": [x, y], "radius": r} for x, y, r in CYLINDERS]}
    return parse_world(raw, "bench/peer_irsim.py", "peer_room")


def run_ours(steps: int, seed: int) -> dict:
    from services.sim.core import LidarConfig, RobotConfig
    from services.sim.env import AgvNavEnv

    env = AgvNavEnv(our_world(), max_steps=500, robot=RobotConfig(radius=RADIUS, v_max=V_MAX, w_max=W_MAX),
                    lidar=LidarConfig(n_beams=BEAMS, fov=FOV, range_max=RANGE_MAX, caster="fast"), goal=GOAL)
    env.reset(seed=seed)
    acts = commands(steps, seed).astype(np.float32)
    elapsed, episodes = 0.0, 0
    for a in acts:
        t0 = time.perf_counter()
        _, _, term, trunc, _ = env.step(a)
        elapsed += time.perf_counter() - t0
        if term or trunc:
            env.reset()
            episodes += 1
    env.close()
    return {"steps_per_s": steps / elapsed, "episodes": episodes}


# ---------------------------------------------------------------------------- main


def _args(argv: list[str] | None) -> argparse.Namespace:
    ap = argparse.ArgumentParser(description="AgvNavEnv vs IR-SIM steps/s on one room (JSON on stdout)")
    ap.add_argument("--irsim-python", default=sys.executable, help="an interpreter that can import irsim")
    ap.add_argument("--steps", type=int, default=2000, help="steps per simulator per run")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--check", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.steps < 1 or a.runs < 1:
        print("error: --steps and --runs must be >= 1", file=sys.stderr)
        sys.exit(2)
    return a


def main(argv: list[str] | None = None) -> None:
    a = _args(argv)
    if a.check:
        import irsim  # noqa: F401  (a failure is the answer: irsim_importable reads it)
        return
    if a.worker:
        json.dump(irsim_worker(a.steps, a.seed), sys.stdout)
        sys.stdout.write("\n")
        return
    why = irsim_importable(a.irsim_python)
    if why:
        json.dump({"skipped": True, "reason": f"irsim is not importable by {a.irsim_python}: {why}",
                   "target_ratio": TARGET}, sys.stdout)
        sys.stdout.write("\n")
        return
    sys.path.insert(0, ROOT)
    from bench._util import emit
    from services.sim.pb import pybullet

    pybullet()  # its build line goes to stderr, never into the JSON
    runs = []
    for r in range(a.runs):
        seed = a.seed + r
        before = run_ours(a.steps, seed)
        peer = run_irsim(a.irsim_python, a.steps, seed)
        after = run_ours(a.steps, seed)
        ours = (before["steps_per_s"] + after["steps_per_s"]) / 2
        runs.append({"seed": seed, "agvnav_steps_per_s": round(ours, 1), "irsim_steps_per_s": round(peer["steps_per_s"], 1),
                     "ratio": round(ours / peer["steps_per_s"], 3), "agvnav_episodes": before["episodes"],
                     "irsim_episodes": peer["episodes"], "irsim_beams": peer["beams"]})
    emit({"room": {"size_m": [2 * HALF, 2 * HALF], "obstacles": len(BOXES) + len(CYLINDERS), "beams": BEAMS,
                   "fov_deg": 180, "range_max_m": RANGE_MAX}, "irsim_version": peer["version"],
          "steps_per_run": a.steps, "runs": runs,
          "median": {"agvnav_steps_per_s": statistics.median(r["agvnav_steps_per_s"] for r in runs),
                     "irsim_steps_per_s": statistics.median(r["irsim_steps_per_s"] for r in runs),
                     "ratio": statistics.median(r["ratio"] for r in runs)},
          "target_ratio": TARGET, "cpu_count": os.cpu_count()})


if __name__ == "__main__":
    main()

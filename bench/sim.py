"""Simulator throughput, printed as JSON (nothing else on stdout).

1. In-process ``AgvNavEnv`` steps/s with 360 beams, once per lidar caster (``fast``, the exact 2-D
   cast of services/sim/lidar2d.py, and ``pybullet``, rayTestBatch), the same seeded episodes and
   actions for both, interleaved in rounds so that the machine's load falls on both alike. Next to
   them, in the same run, the bare casters on the same rays (the recorded poses, the movers where
   they were), only the cast timed: bare ``rayTestBatch`` scans/s, and the bare numpy 2-D cast
   (``Lidar2D.cast``, the bare limit for a 2-D world). Target: each env >= 0.9 x the bare caster it
   uses. Rates come from the total time (mean) and from the median time per step or cast (robust
   to a busy machine); each is given with its ratios.
2. ``AgvNavVectorEnv(n)`` robot-steps/s (one batched cast) next to gymnasium's ``SyncVectorEnv``
   over n ``AgvNavEnv`` (``--vector 1,4,16``).
3. Lockstep steps/s over zenoh (an ``agv sim --clock lockstep`` process + the scripted controller
   process, ``services.sim.scripted``), next to the same steps in-process (``SimRunner.lockstep``
   with the same seed and commands). Target: >= 50%.

Usage: ``python bench/sim.py [--world arena_dynamic] [--env-steps 3000] [--lockstep-steps 2000]
[--profile N] [--stages N]`` (``--lockstep-steps 0`` skips part 3; ``--profile N`` prints where N
env steps of each caster spend their time to stderr; ``--stages N`` prints only the per-stage
medians below, as JSON). Loopback only: the zenoh processes meet on a free 127.0.0.1 port.

Where a ``fast`` env step goes (``--stages 3000``, arena_dynamic, median us per step, the median
of 3 runs alternated with the code before on a shared 2-core machine; before = commit 4bfad5e,
after = 10a225b):

    stage                                   before   after
    drive (advance: movers, kinematics,      22.2    19.6   contact tests only the statics near
      contacts)                                             the robot (a list kept within 0.25 m)
    cast (Lidar2D.cast inside the step)     182.0   167.4   the caster itself is unchanged
    sensor model (bias, noise, dropouts)     25.8    23.6   360 Gaussian draws alone are ~5.5 us
    bins (40 x 3)                            19.5    11.9   fmin + add.reduce + 2 divisions
    observation (target, concat, clip)       10.9     9.9
    info, reward                              3.7     3.0
    glue (the calls between)                 27.4    23.0
    step                                    292.6   258.4
    resets, per step of the run              75.6    35.6   targets from cached candidates, the
                                                            start checked once per world
    bare cast, back to back, same poses     147.6   136.8

What remains short of env >= 0.9 x the bare cast (it reaches ~0.5-0.6): ~90 us per step that is
not the cast (drive ~20, sensor model ~24, bins + observation ~22, glue ~23) against a ~137 us
cast, and the cast inside a step runs ~25-30 us slower than the same casts back to back (the rest
of the step evicts its caches), which no change outside the caster can win back. The pybullet
world is not stepped (robots and movers are kinematic: bodies are moved only where a contact or
ray test reads them), so no stepSimulation cost is left to cut.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
import uuid

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from bench._util import emit  # noqa: E402


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


CASTERS = ("fast", "pybullet")


def _rates(times: list[float]) -> tuple[float, float]:
    """(calls/s from the total time, calls/s from the median time)."""
    return len(times) / sum(times), 1.0 / float(np.median(times))


def bench_env(world: str, steps: int, seed: int = 0, rounds: int = 6) -> dict:
    from services.sim.core import PLANE_Z, LidarConfig
    from services.sim.env import AgvNavEnv

    envs = {c: AgvNavEnv(world, max_steps=500, lidar=LidarConfig(caster=c)) for c in CASTERS}
    rngs = {c: np.random.default_rng(seed) for c in CASTERS}  # the same actions for both
    for env in envs.values():
        env.reset(seed=seed)
    wall: dict[str, list[float]] = {c: [] for c in CASTERS}
    cpu = {c: 0.0 for c in CASTERS}
    poses: dict[str, list[tuple[float, float, float, float]]] = {c: [] for c in CASTERS}
    episodes = {c: 0 for c in CASTERS}
    chunk = max(steps // rounds, 1)
    for r in range(rounds):
        for c in (CASTERS if r % 2 == 0 else CASTERS[::-1]):  # alternate who goes first
            env, rng, times, trail = envs[c], rngs[c], wall[c], poses[c]
            st = env.core.robots["r0"]
            c0 = time.process_time()
            for _ in range(chunk):
                a = rng.uniform(env.action_space.low, env.action_space.high)
                t0 = time.perf_counter()
                _, _, term, trunc, _ = env.step(a)
                if term or trunc:
                    env.reset()
                    episodes[c] += 1
                times.append(time.perf_counter() - t0)
                trail.append((st.x, st.y, st.theta, env.core.t))
            cpu[c] += time.process_time() - c0
    same_path = poses["fast"] == poses["pybullet"]  # the scans differ, the kinematics do not

    # bare: the same rays from the same poses with the movers where they were, timing only the cast
    core, fast = envs["pybullet"].core, envs["fast"].core.lidar2d
    p, lc = core.p, core.lidar_cfg
    angles, r0 = lc.angles(), core._r0
    st = core.robots["r0"]
    bare: dict[str, list[float]] = {c: [] for c in CASTERS}
    bare_cpu = {c: 0.0 for c in CASTERS}
    rays = []  # per pose: the rays and the movers, built once (untimed)
    for x, y, th, t in poses["pybullet"]:
        a = th + angles
        c, s = np.cos(a), np.sin(a)
        frm = np.stack([x + r0 * c, y + r0 * s, np.full_like(c, PLANE_Z)], 1)
        to = np.stack([x + lc.range_max * c, y + lc.range_max * s, np.full_like(c, PLANE_Z)], 1)
        core.t = t
        core._place_movers()
        rays.append((x, y, th, t, frm, to, list(core.mover_xy)))
    # in blocks, not alternating per pose: a rayTestBatch call leaves the caches to the next call
    # (a numpy cast right after one runs ~1.5x slower), and the env steps ran in blocks too
    block = max(len(rays) // (2 * rounds), 1)
    for k in range(0, len(rays), block):
        for c in (CASTERS if (k // block) % 2 == 0 else CASTERS[::-1]):
            for x, y, th, t, frm, to, movers in rays[k:k + block]:
                if c == "pybullet":
                    core.t = t
                    core._place_movers()
                    st.x, st.y, st.theta = x, y, th
                    core._place_robot(st)
                    core._sync_all()  # pybullet's bodies are moved only where something reads them
                    c0, t0 = time.process_time(), time.perf_counter()
                    p.rayTestBatch(frm, to, physicsClientId=core.cid)
                else:
                    c0, t0 = time.process_time(), time.perf_counter()
                    fast.cast(x, y, th, movers)
                bare[c].append(time.perf_counter() - t0)
                bare_cpu[c] += time.process_time() - c0
    for env in envs.values():
        env.close()
    n = len(poses["pybullet"])
    out: dict = {"world": world, "beams": lc.n_beams, "steps_per_caster": n, "rounds": rounds,
                 "episodes": episodes, "same_trajectory": same_path, "target_ratio": 0.9}
    for c in CASTERS:
        env_mean, env_med = _rates(wall[c])
        bare_mean, bare_med = _rates(bare[c])
        out[c] = {"env_steps_per_s": round(env_mean, 1), "bare_scans_per_s": round(bare_mean, 1),
                  "ratio": round(env_mean / bare_mean, 3),
                  "median": {"env_steps_per_s": round(env_med, 1), "bare_scans_per_s": round(bare_med, 1),
                             "ratio": round(env_med / bare_med, 3)},
                  "cpu_time": {"env_steps_per_s": round(n / cpu[c], 1), "bare_scans_per_s": round(n / bare_cpu[c], 1),
                               "ratio": round(bare_cpu[c] / cpu[c], 3)}}
    out["bare_raytest_scans_per_s"] = out["pybullet"]["bare_scans_per_s"]
    out["bare_numpy2d_scans_per_s"] = out["fast"]["bare_scans_per_s"]
    out["fast_vs_pybullet"] = {
        "env": round(out["fast"]["env_steps_per_s"] / out["pybullet"]["env_steps_per_s"], 2),
        "bare": round(out["fast"]["bare_scans_per_s"] / out["pybullet"]["bare_scans_per_s"], 2),
        "env_fast_vs_bare_raytest": round(out["fast"]["env_steps_per_s"] / out["pybullet"]["bare_scans_per_s"], 2)}
    return out


def bench_vector(world: str, sizes: list[int], robot_steps: int = 1600, seed: int = 0) -> list[dict]:
    """AgvNavVectorEnv (one batched cast) against gymnasium's SyncVectorEnv over as many AgvNavEnv,
    the same seeds and actions, interleaved per step; robot-steps/s from the total and CPU time."""
    import gymnasium as gym

    from services.sim.env import AgvNavEnv
    from services.sim.vector_env import AgvNavVectorEnv

    out = []
    for n in sizes:
        vec = AgvNavVectorEnv(n, world)
        ref = gym.vector.SyncVectorEnv([lambda: AgvNavEnv(world) for _ in range(n)])
        vec.reset(seed=seed)
        ref.reset(seed=seed)
        rng = np.random.default_rng(seed)
        wall = {"vector": 0.0, "sync": 0.0}
        cpu = dict(wall)
        steps = max(robot_steps // n, 20)
        for _ in range(steps):
            a = rng.uniform(vec.single_action_space.low, vec.single_action_space.high, (n, 2)).astype(np.float32)
            for name, env in (("vector", vec), ("sync", ref)):
                c0, t0 = time.process_time(), time.perf_counter()
                env.step(a)
                wall[name] += time.perf_counter() - t0
                cpu[name] += time.process_time() - c0
        vec.close()
        ref.close()
        out.append({"n": n, "steps": steps,
                    "vector_robot_steps_per_s": round(n * steps / wall["vector"], 1),
                    "sync_robot_steps_per_s": round(n * steps / wall["sync"], 1),
                    "ratio": round(wall["sync"] / wall["vector"], 3),
                    "cpu_time": {"vector_robot_steps_per_s": round(n * steps / cpu["vector"], 1),
                                 "sync_robot_steps_per_s": round(n * steps / cpu["sync"], 1),
                                 "ratio": round(cpu["sync"] / cpu["vector"], 3)}})
    return out


def env_stages(world: str, steps: int, seed: int = 0, rounds: int = 6) -> dict:
    """Median us per env step (fast caster) of each stage, by a perf_counter around each stage's
    function (~0.3 us per wrapper): the drive (SimCore.advance: movers, kinematics, contacts), the
    cast (Lidar2D.cast, the bare caster's own call), the sensor model (SimCore.sense: bias, noise,
    dropouts), binning, observation, info and reward; ``glue`` is the step's median minus those
    medians (the calls between them). Resets are timed apart, per step of the run. Next to them
    the bare cast's median on the same poses, cast back to back (what bench_env's baseline times):
    the cast inside a step runs slower than back to back (caches the rest of the step evicts)."""
    from services.sim.env import AgvNavEnv

    env = AgvNavEnv(world, max_steps=500, lidar="fast")
    core, lidar = env.core, env.core.lidar2d
    times: dict[str, list[float]] = {}
    poses: list[tuple] = []

    def wrap(obj: object, name: str, key: str, record: bool = False) -> None:
        f = getattr(obj, name)
        times[key] = []

        def timed(*a, **k):
            t0 = time.perf_counter()
            r = f(*a, **k)
            times[key].append(time.perf_counter() - t0)
            if record:
                poses.append((*a[:3], list(a[3])))
            return r
        setattr(obj, name, timed)

    wrap(core, "advance", "advance")
    wrap(lidar, "cast", "cast", record=True)
    wrap(core, "sense", "sensor_model")
    # before commit 18980d8 the env binned through ObservationBuilder.push_scan
    wrap(env, "_bin", "bin") if hasattr(env, "_bin") else wrap(env.obs_builder, "push_scan", "bin")
    wrap(env, "_obs", "obs")
    wrap(env, "_info", "info")
    wrap(env, "_reward", "reward")
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    for v in times.values():
        v.clear()
    poses.clear()
    step_t, reset_t, bare = [], 0.0, []
    cast = type(lidar).cast.__get__(lidar)  # the unwrapped cast
    for _ in range(rounds):  # in rounds, each with its bare casts: the load falls on both alike
        for _ in range(max(steps // rounds, 1)):
            a = rng.uniform(env.action_space.low, env.action_space.high)
            t0 = time.perf_counter()
            _, _, term, trunc, _ = env.step(a)
            step_t.append(time.perf_counter() - t0)
            if term or trunc:
                n = {k: len(v) for k, v in times.items()}
                t0 = time.perf_counter()
                env.reset()
                reset_t += time.perf_counter() - t0
                for k, v in times.items():  # the reset's own calls are the reset's
                    del v[n[k]:]
        for x, y, th, movers in poses:
            t0 = time.perf_counter()
            cast(x, y, th, movers)
            bare.append(time.perf_counter() - t0)
        poses.clear()
    env.close()
    us = {k: round(float(np.median(v)) * 1e6, 1) for k, v in times.items()}
    step = round(float(np.median(step_t)) * 1e6, 1)
    return {"world": world, "steps": steps, "step_us": step, "stages_us": us,
            "glue_us": round(step - sum(us.values()), 1), "reset_us_per_step": round(reset_t / len(step_t) * 1e6, 1),
            "bare_cast_us": round(float(np.median(bare)) * 1e6, 1),
            "non_cast_us": round(step - us["cast"], 1)}


def profile_env(world: str, steps: int, seed: int = 0, top: int = 18) -> None:
    """Where env steps spend their time (cProfile, to stderr), per caster."""
    import cProfile
    import pstats

    from services.sim.env import AgvNavEnv

    for c in CASTERS:
        env = AgvNavEnv(world, max_steps=500, lidar=c)
        rng = np.random.default_rng(seed)
        env.reset(seed=seed)
        prof = cProfile.Profile()
        prof.enable()
        for _ in range(steps):
            _, _, term, trunc, _ = env.step(rng.uniform(env.action_space.low, env.action_space.high))
            if term or trunc:
                env.reset()
        prof.disable()
        env.close()
        print(f"== {c}: {steps} env steps", file=sys.stderr)
        pstats.Stats(prof, stream=sys.stderr).sort_stats("tottime").print_stats(top)


def bench_lockstep(world: str, steps: int, seed: int = 3) -> dict:
    from services.sim.core import SimCore, SimRunner
    from services.sim.scripted import script

    def in_process() -> float:
        core = SimCore(world, seed=seed)
        runner = SimRunner(core)
        runner.reset(seed=seed)
        t0 = time.perf_counter()
        for i in range(steps):
            runner.lockstep({"r0": script(i)})
        rate = steps / (time.perf_counter() - t0)
        core.close()
        return rate

    before = in_process()  # before and after the zenoh run: the machine's load drifts
    env = dict(os.environ, AGV_ZENOH_RENDEZVOUS=_free_endpoint(), PYTHONUNBUFFERED="1")
    ns = "bench" + uuid.uuid4().hex[:6]
    sim = subprocess.Popen([sys.executable, "-m", "services.cli", "sim", "--world", world, "--clock", "lockstep",
                            "--seed", str(seed), "--ns", ns, "--log-level", "WARNING"],
                           cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        ctl = subprocess.run([sys.executable, "-m", "services.sim.scripted", "--ns", ns, "--steps", str(steps),
                              "--seed", str(seed), "--out", os.devnull], cwd=ROOT, env=env,
                             capture_output=True, text=True, timeout=300)
    finally:
        sim.terminate()
        sim.wait(10)
    if ctl.returncode != 0:
        raise RuntimeError(f"scripted controller failed: {ctl.stderr.strip().splitlines()[-1:]}")
    zenoh_rate = json.loads(ctl.stderr.strip().splitlines()[-1])["steps_per_s"]

    local_rate = (before + in_process()) / 2
    return {"world": world, "steps": steps, "zenoh_lockstep_steps_per_s": round(zenoh_rate, 1),
            "in_process_lockstep_steps_per_s": round(local_rate, 1), "ratio": round(zenoh_rate / local_rate, 3),
            "target_ratio": 0.5}


def main() -> None:
    ap = argparse.ArgumentParser(description="sim throughput benchmark (JSON on stdout)")
    ap.add_argument("--world", default="arena_dynamic")
    ap.add_argument("--env-steps", type=int, default=3000, help="env steps per caster")
    ap.add_argument("--lockstep-steps", type=int, default=2000, help="0 skips the lockstep part")
    ap.add_argument("--profile", type=int, default=0, metavar="N", help="cProfile N env steps per caster (stderr)")
    ap.add_argument("--vector", default="1,4,16", help="AgvNavVectorEnv sizes to time ('' skips)")
    ap.add_argument("--stages", type=int, default=0, metavar="N",
                    help="only the per-stage medians of N env steps (fast caster), as JSON")
    a = ap.parse_args()
    if a.stages:
        from services.sim.pb import pybullet

        pybullet()
        emit(env_stages(a.world, a.stages))
        return
    from rich.console import Console
    from rich.table import Table

    from services.sim.pb import pybullet

    pybullet()  # the build line goes to stderr, never into the JSON
    console = Console(stderr=True)
    if a.profile:
        profile_env(a.world, a.profile)
    with console.status("env steps (fast, pybullet) vs the bare casters ..."):
        env_res = bench_env(a.world, a.env_steps)
    sizes = [int(v) for v in a.vector.split(",") if v.strip()]
    vec_res = None
    if sizes:
        with console.status("vector env vs SyncVectorEnv ..."):
            vec_res = bench_vector(a.world, sizes)
    lock_res = None
    if a.lockstep_steps > 0:
        with console.status("lockstep over zenoh vs in-process ..."):
            lock_res = bench_lockstep(a.world, a.lockstep_steps)
    t = Table(title=f"sim bench ({a.world}; rates from the total time, median-based in brackets)")
    for c in ("measure", "rate (/s)", "baseline (/s)", "ratio", "target"):
        t.add_column(c)
    for c in CASTERS:
        r = env_res[c]
        t.add_row(f"env step, {c} lidar vs its bare cast", f"{r['env_steps_per_s']} [{r['median']['env_steps_per_s']}]",
                  f"{r['bare_scans_per_s']} [{r['median']['bare_scans_per_s']}]",
                  f"{r['ratio']} [{r['median']['ratio']}]", ">= 0.9")
    fv = env_res["fast_vs_pybullet"]
    t.add_row("bare numpy 2-D cast vs bare rayTestBatch", str(env_res["bare_numpy2d_scans_per_s"]),
              str(env_res["bare_raytest_scans_per_s"]), str(fv["bare"]), "")
    t.add_row("env step, fast vs pybullet lidar", str(env_res["fast"]["env_steps_per_s"]),
              str(env_res["pybullet"]["env_steps_per_s"]), str(fv["env"]), "")
    t.add_row("env step (fast) vs bare rayTestBatch", str(env_res["fast"]["env_steps_per_s"]),
              str(env_res["bare_raytest_scans_per_s"]), str(fv["env_fast_vs_bare_raytest"]), ">= 0.9")
    for v in vec_res or []:
        t.add_row(f"AgvNavVectorEnv({v['n']}) vs SyncVectorEnv, robot-steps", str(v["vector_robot_steps_per_s"]),
                  str(v["sync_robot_steps_per_s"]), str(v["ratio"]), "")
    if lock_res:
        t.add_row("lockstep over zenoh", str(lock_res["zenoh_lockstep_steps_per_s"]),
                  str(lock_res["in_process_lockstep_steps_per_s"]), str(lock_res["ratio"]), ">= 0.5")
    console.print(t)
    emit({"env": env_res, "vector": vec_res, "lockstep": lock_res, "cpu_count": os.cpu_count()})


if __name__ == "__main__":
    main()

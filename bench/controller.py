"""Controller benchmarks (JSON on stdout, nothing else):

- per-decision latency of the controller core: state build (bin + stack + eq. (1)-(2)) + actor
  forward, for plain DDPG and for ODDPG (+ PID + the Q-filter's critic forward), p50/p90/p99 in ms.
  The forwards are the controllers' run-time numpy ones (services/local_controller/npmlp.py); with
  torch they were p50 0.16-0.17 ms (ddpg_actor) and 0.37-0.41 ms (oddpg_qfilter) on a loaded 2-core
  machine, 0.031 and 0.078 ms with numpy in the same minutes;
- DDPG updates/s at batch 256 through the project's code (ReplayBuffer.sample + DDPG.update) next to
  a bare torch loop with the same networks and optimisers in the same run.

    python bench/controller.py [--decisions 3000] [--updates 300] [--threads 1]
"""

from __future__ import annotations

import argparse
import json
import math
import time

import numpy as np
import torch


def _pct(xs: list[float]) -> dict[str, float]:
    a = np.asarray(xs) * 1000.0
    return {"p50_ms": float(np.percentile(a, 50)), "p90_ms": float(np.percentile(a, 90)),
            "p99_ms": float(np.percentile(a, 99)), "n": len(xs)}


def bench_decisions(n: int) -> dict[str, dict[str, float]]:
    from common.observation import ObservationBuilder
    from services.local_controller.core import ControlInput, default_weights
    from services.local_controller.learned import DDPGController
    from services.local_controller.oddpg import ODDPG, ODDPGController

    path = default_weights("oddpg")
    if path.is_file():
        oddpg = ODDPGController.from_file(path)
        src = "shipped"
    else:
        rule = ODDPG(124, 2, [0.0, -1.0], [0.5, 1.0])
        oddpg = ODDPGController(rule.ddpg, rule.cfg)
        src = "random-init"
    ddpg = DDPGController(oddpg.agent)
    rng = np.random.default_rng(0)
    scans = rng.uniform(0.3, 12.0, size=(64, 360)).astype(np.float32)
    scans[:, ::50] = np.inf
    out = {}
    for name, ctrl in (("ddpg_actor", ddpg), ("oddpg_qfilter", oddpg)):
        ob = ObservationBuilder()
        ob.reset(scans[0])
        times = []
        for i in range(n + 200):
            t0 = time.perf_counter()
            ob.push_scan(scans[i % 64])
            obs = ob.build(0.5, -0.2, 0.3, 0.2, 0.1, (2.0, 1.5))
            ctrl.act(ControlInput.from_obs(obs))
            if i >= 200:  # warm-up excluded
                times.append(time.perf_counter() - t0)
        out[name] = {**_pct(times), "weights": src}
    return out


def bench_updates(n: int, batch: int = 256) -> dict[str, float]:
    from common.rl.ddpg import DDPG, DDPGConfig
    from common.rl.networks import soft_update
    from common.rl.replay import ReplayBuffer

    cfg = DDPGConfig(batch_size=batch)
    rng = np.random.default_rng(0)
    size = 20000
    data = {"obs": rng.random((size, 124), np.float32), "act": rng.uniform([0, -1], [0.5, 1], (size, 2)).astype(np.float32),
            "rew": rng.normal(size=size).astype(np.float32), "next_obs": rng.random((size, 124), np.float32),
            "term": (rng.random(size) < 0.02).astype(np.float32)}
    buf = ReplayBuffer(124, 2, size)
    buf.add_many(data["obs"], data["act"], data["rew"], data["next_obs"], data["term"], np.zeros(size, np.float32))

    agent = DDPG(124, 2, [0.0, -1.0], [0.5, 1.0], cfg)

    def project(k: int) -> None:
        for _ in range(k):
            agent.update(buf.sample(batch))

    # the bare loop: the same module shapes and optimisers, tensors indexed directly
    bare = DDPG(124, 2, [0.0, -1.0], [0.5, 1.0], cfg)
    actor, critic, actor_t, critic_t = bare.actor, bare.critic, bare.actor_target, bare.critic_target
    aopt, copt = bare.actor_opt, bare.critic_opt
    T = {k: torch.from_numpy(v) for k, v in data.items()}
    mid, half = torch.tensor([0.25, 0.0]), torch.tensor([0.25, 1.0])

    def bare_loop(k: int) -> None:
        for _ in range(k):
            idx = torch.randint(0, size, (batch,))
            o, a, r, o2, d = T["obs"][idx], T["act"][idx], T["rew"][idx], T["next_obs"][idx], T["term"][idx]
            a_n = (a - mid) / half
            with torch.no_grad():
                y = r + cfg.gamma * (1 - d) * critic_t(o2, actor_t(o2))
            closs = torch.nn.functional.mse_loss(critic(o, a_n), y)
            copt.zero_grad(set_to_none=True)
            closs.backward()
            torch.nn.utils.clip_grad_norm_(critic.parameters(), cfg.grad_clip)
            copt.step()
            aloss = -critic(o, actor(o)).mean()
            aopt.zero_grad(set_to_none=True)
            aloss.backward()
            torch.nn.utils.clip_grad_norm_(actor.parameters(), cfg.grad_clip)
            aopt.step()
            soft_update(critic_t, critic, cfg.tau)
            soft_update(actor_t, actor, cfg.tau)

    project(20)
    bare_loop(20)
    best = {"project": math.inf, "bare": math.inf}
    for _ in range(3):  # interleaved repeats, best of three: the machine is shared
        for name, fn in (("project", project), ("bare", bare_loop)):
            t0 = time.perf_counter()
            fn(n)
            best[name] = min(best[name], time.perf_counter() - t0)
    p, b = n / best["project"], n / best["bare"]
    return {"batch": batch, "hidden": list(cfg.hidden), "project_updates_per_s": p, "bare_updates_per_s": b,
            "ratio": p / b}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--decisions", type=int, default=3000)
    ap.add_argument("--updates", type=int, default=300)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    res = {"torch_threads": a.threads, "decision_latency": bench_decisions(a.decisions),
           "ddpg_updates": bench_updates(a.updates)}
    print(json.dumps(res, indent=2))


if __name__ == "__main__":
    main()

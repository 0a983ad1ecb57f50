"""The paper's Figure 6 from training logs: reward and steps per episode, algorithms side by side.

Several runs of one algorithm are taken as seeds (one seed of RL is an anecdote): their curves are
pooled into the mean and the min-max band, and :func:`seed_summary` lists each seed's final
evaluation next to the mean, which is how the ablation (ODDPG against DDPG alone) is read.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def read_log(path: Path) -> dict[str, Any]:
    """A run's log.jsonl (or its folder) -> {"algo", "seed", "episodes", "evals", "final"}; "final" is
    the run's eval.json when it has one (the run finished), else None."""
    p = path / "log.jsonl" if path.is_dir() else path
    algo, seed, eps, evals = p.parent.name, None, [], []
    for line in p.read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        if rec["type"] == "config":
            algo = rec.get("algo", algo)
            seed = rec.get("train", {}).get("seed")
        elif rec["type"] == "episode":
            eps.append(rec)
        elif rec["type"] == "eval":
            evals.append(rec)
    final_path = p.parent / "eval.json"
    final = json.loads(final_path.read_text()) if final_path.is_file() else None
    return {"algo": algo, "seed": seed, "episodes": eps, "evals": evals, "final": final, "name": p.parent.name}


def group_by_algo(data: list[dict[str, Any]]) -> dict[str, list[dict[str, Any]]]:
    """Runs per algorithm, in the order first seen (several runs of one algorithm are seeds)."""
    groups: dict[str, list[dict[str, Any]]] = {}
    for d in data:
        groups.setdefault(d["algo"], []).append(d)
    return groups


def smooth(x: np.ndarray, k: int) -> np.ndarray:
    if len(x) < k or k <= 1:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    return np.concatenate([np.cumsum(x[:k - 1]) / np.arange(1, k), (c[k:] - c[:-k]) / k])


def mean_band(ax, xs: np.ndarray, series: list[np.ndarray], label: str, **kw: Any):
    """The mean of several equally long series (seeds), with the min-max band when there are several."""
    vals = np.array(series, float)
    line, = ax.plot(xs, vals.mean(axis=0), label=label if len(series) == 1 else f"{label} ({len(series)} seeds)",
                    **kw)
    if len(series) > 1:
        ax.fill_between(xs, vals.min(axis=0), vals.max(axis=0), color=line.get_color(), alpha=0.2)
    return line


def pooled(ax, series: list[list[tuple[float, float]]], label: str, **kw: Any):
    """Several (x, y) series (seeds, logged at the same x) -> :func:`mean_band` over the x all of them reach."""
    series = [s for s in series if s]
    if not series:
        return None
    n = min(len(s) for s in series)
    return mean_band(ax, np.array([x for x, _ in series[0][:n]]), [[y for _, y in s[:n]] for s in series], label,
                     **kw)


def seed_summary(logs: list[dict[str, Any]], good: float = 0.9) -> dict[str, dict[str, Any]]:
    """Per algorithm: each finished seed's final evaluation (success / collision / timeout, and the
    wall minutes to its first periodic evaluation at or above ``good``), and over the seeds the mean,
    the worst, and how many reached ``good``."""
    out: dict[str, dict[str, Any]] = {}
    for algo, runs in group_by_algo(logs).items():
        rows = []
        for d in runs:
            f = d["final"]
            if not f:
                continue
            first = next((e["wall"] / 60 for e in d["evals"] if e["success_rate"] >= good), None)
            rows.append({"run": d["name"], "seed": f.get("seed", d["seed"]), "episodes": f["episodes"],
                         "success": f["success_rate"], "collision": f["collision_rate"],
                         "timeout": f["timeout_rate"], "train_steps": f.get("train_steps"),
                         "minutes_to_good": None if first is None else round(first, 1)})
        if not rows:
            continue
        succ = np.array([r["success"] for r in rows])
        out[algo] = {"per_seed": rows, "seeds": len(rows), "mean_success": round(float(succ.mean()), 4),
                     "mean_ci95": bootstrap_ci(succ), "min_success": float(succ.min()),
                     "max_success": float(succ.max()), "seeds_at_good": int((succ >= good).sum()), "good": good}
    return out


def bootstrap_ci(x: np.ndarray, n: int = 10_000, seed: int = 0) -> list[float]:
    """95% percentile-bootstrap interval of the mean over seeds (fixed resampling seed: reproducible)."""
    x = np.asarray(x, float)
    means = np.random.default_rng(seed).choice(x, size=(n, len(x))).mean(axis=1)
    return [round(float(np.percentile(means, 2.5)), 4), round(float(np.percentile(means, 97.5)), 4)]


def probability_of_improvement(a: list[float], b: list[float]) -> float:
    """P(a run of A ends higher than a run of B), over all seed pairs, ties counting half (as rliable)."""
    x, y = np.asarray(a, float)[:, None], np.asarray(b, float)[None, :]
    return float(((x > y) + 0.5 * (x == y)).mean())


def improvements(summary: dict[str, dict[str, Any]]) -> dict[str, float]:
    """``"A > B"`` -> :func:`probability_of_improvement` for each pair of algorithms, in the order given
    (P(B > A) is 1 minus it)."""
    succ = {a: [r["success"] for r in s["per_seed"]] for a, s in summary.items()}
    names = list(succ)
    return {f"{a} > {b}": round(probability_of_improvement(succ[a], succ[b]), 4)
            for i, a in enumerate(names) for b in names[i + 1:]}


def _episode_steps(d: dict[str, Any]) -> np.ndarray:
    """The environment step at which each episode ended (older logs lack it: the running sum of lengths)."""
    eps = d["episodes"]
    if all("step" in e for e in eps):
        return np.array([e["step"] for e in eps], float)
    return np.cumsum([e["steps"] for e in eps]).astype(float)


def _curves(ax_ret, ax_steps, runs: list[dict[str, Any]], window: int) -> str:
    """Rows 1 and 2; returns the x label. One run: every episode in grey and the moving mean on top (the
    paper's plot). Seeds: each seed's moving mean read at common environment steps (seeds that stand
    still run fewer, longer episodes, so episode numbers would not line up), then mean and band."""
    if len(runs) == 1:
        for ax, key in ((ax_ret, "ret"), (ax_steps, "steps")):
            y = np.array([e[key] for e in runs[0]["episodes"]], float)
            ax.plot(np.arange(len(y)), y, color="0.8", lw=0.5)
            ax.plot(np.arange(len(y)), smooth(y, window), lw=1.5)
        return "episode"
    ends = [_episode_steps(d) for d in runs]
    xs = np.linspace(max(e[0] for e in ends), min(e[-1] for e in ends), 400)
    for ax, key in ((ax_ret, "ret"), (ax_steps, "steps")):
        series = [np.interp(xs, e, smooth(np.array([x[key] for x in d["episodes"]], float), window))
                  for d, e in zip(runs, ends, strict=True)]
        mean_band(ax, xs, series, "mean")
    return "environment steps"


def _evals(ax, runs: list[dict[str, Any]]) -> None:
    """Periodic evaluation (no exploration) over environment steps: each seed thin, their mean thick."""
    series = [[(e["step"], e["success_rate"]) for e in d["evals"]] for d in runs]
    for s in series:
        ax.plot([x for x, _ in s], [y for _, y in s], lw=0.6, alpha=0.5, color="0.4")
    pooled(ax, series, "mean", color="tab:blue")


def figure6(runs: list[Path], out: Path, window: int = 50) -> Path:
    """Reward and steps per episode (the paper's Figure 6) and periodic evaluation success, one column
    per algorithm; several runs of one algorithm are pooled as seeds. Writes the PNG and, beside it,
    the seed summary (``<out>.json``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    logs = [read_log(r) for r in runs]
    groups = group_by_algo(logs)
    summary = seed_summary(logs)
    fig, axes = plt.subplots(3, len(groups), figsize=(max(6.4, 4.2 * len(groups)), 8.6), squeeze=False,
                             sharey="row", sharex="row" if all(len(g) > 1 for g in groups.values()) else False)
    for j, (algo, g) in enumerate(groups.items()):
        xlabel = _curves(axes[0][j], axes[1][j], g, window)
        _evals(axes[2][j], g)
        s = summary.get(algo)
        title = algo if len(g) == 1 else f"{algo} ({len(g)} seeds)"
        if s:
            title += f"\nfinal: mean {s['mean_success']:.1%}, worst {s['min_success']:.1%}"
        axes[0][j].set_title(title)
        for i, label in enumerate(("reward per episode", "steps per episode", "evaluation success")):
            ax = axes[i][j]
            ax.set_xlabel("environment steps" if i == 2 else xlabel)
            if j == 0:
                ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if ax.get_xlabel() == "environment steps":
                ax.xaxis.set_major_formatter(FuncFormatter(lambda x, _: f"{x / 1000:.0f}k"))
        axes[2][j].set_ylim(-0.02, 1.02)
    fig.suptitle(f"local controller training (moving mean over {window} episodes; seeds: mean and min-max)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    out.with_suffix(".json").write_text(json.dumps({"algorithms": summary, "improvement": improvements(summary)},
                                                   indent=1))
    return out

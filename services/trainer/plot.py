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


def moving_mean(x: np.ndarray, k: int) -> np.ndarray:
    """The trailing mean over ``k`` values: entry i is the mean of x[i-k+1 .. i], NaN for the first k-1
    (no partial or cumulative windows at the start, so every plotted point averages ``k`` episodes)."""
    x = np.asarray(x, float)
    out = np.full(len(x), np.nan)
    if k < 1 or len(x) < k:
        return out
    c = np.cumsum(np.insert(x, 0, 0.0))
    out[k - 1:] = (c[k:] - c[:-k]) / k
    return out


def window_for(n: int, window: int) -> int:
    """The moving mean's window for a run of ``n`` episodes: ``window``, shrunk to a quarter of the
    episodes when the run has fewer than four windows' worth (a short run still shows a mean; the plot
    says which window it used)."""
    return max(1, min(window, n // 4))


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


def _curves(ax_ret, ax_steps, runs: list[dict[str, Any]], window: int) -> tuple[str, int]:
    """Rows 1 and 2; returns the x label and the moving mean's window. One run: every episode in grey
    and the moving mean on top (the paper's plot). Seeds: each seed's moving mean read at common
    environment steps (seeds that stand still run fewer, longer episodes, so episode numbers would not
    line up), then mean and band."""
    k = window_for(min(len(d["episodes"]) for d in runs), window)
    if len(runs) == 1:
        for ax, key in ((ax_ret, "ret"), (ax_steps, "steps")):
            y = np.array([e[key] for e in runs[0]["episodes"]], float)
            ax.plot(np.arange(len(y)), y, color="0.75", lw=0.6, label="each episode")
            ax.plot(np.arange(len(y)), moving_mean(y, k), lw=1.6, color="tab:blue", label=f"mean of the last {k}")
            ax.legend(loc="best", fontsize="small")
        return "episode", k
    ends = [_episode_steps(d) for d in runs]
    # from where every seed has a full window to where the shortest seed ends
    xs = np.linspace(max(e[k - 1] for e in ends), min(e[-1] for e in ends), 400)
    for ax, key in ((ax_ret, "ret"), (ax_steps, "steps")):
        series = [np.interp(xs, e[k - 1:], moving_mean(np.array([x[key] for x in d["episodes"]], float), k)[k - 1:])
                  for d, e in zip(runs, ends, strict=True)]
        mean_band(ax, xs, series, f"mean of the last {k} episodes")
        ax.legend(loc="best", fontsize="small")
    return "environment steps", k


def _evals(ax, runs: list[dict[str, Any]]) -> None:
    """Periodic evaluations (no exploration) over environment steps: each seed thin, their mean thick,
    each point marked (one evaluation is a point, not an invisible line); each finished seed's final
    evaluation (more targets, best weights) as a star at its last step, and for oddpg the same weights'
    actor alone as a triangle. Nothing to show: said so."""
    series = [[(e["step"], e["success_rate"]) for e in d["evals"]] for d in runs]
    for s in series:
        if len(runs) > 1:
            ax.plot([x for x, _ in s], [y for _, y in s], lw=0.6, alpha=0.5, color="0.4", marker=".")
    if any(series):
        # open circles, larger than the final star, so a periodic point under the star still shows
        pooled(ax, series, "periodic, mean" if len(runs) > 1 else "periodic", color="tab:blue", marker="o", ms=9,
               mfc="none")
    finals = [(d["final"].get("train_steps"), d["final"]["success_rate"]) for d in runs
              if d["final"] and d["final"].get("train_steps") is not None]
    if finals:
        n = runs[0]["final"].get("episodes", "")
        ax.plot([x for x, _ in finals], [y for _, y in finals], "*", color="tab:red", ms=10, ls="none",
                label=f"final ({n} targets, best weights)", zorder=3)
        alone = [(d["final"]["train_steps"], d["final"]["actor_alone"]["success_rate"]) for d in runs
                 if d["final"] and d["final"].get("train_steps") is not None and d["final"].get("actor_alone")]
        if alone:  # oddpg: the same weights and targets, the actor without Q-filter and PID
            ax.plot([x for x, _ in alone], [y for _, y in alone], "v", color="tab:purple", ms=8, ls="none",
                    label="final, the actor alone", zorder=3)
    if any(series) or finals:
        ax.legend(loc="best", fontsize="small")
        ax.set_xlim(left=0)  # from the start of training: one evaluation is not the whole axis
    else:
        ax.text(0.5, 0.5, "no evaluation in this log", ha="center", va="center", transform=ax.transAxes,
                color="0.4")


def _steps_formatter(x: float, _: Any) -> str:
    """Environment steps on an axis: 1500 -> 1.5k, 2950 -> 2.95k, 20000 -> 20k (close ticks stay distinct)."""
    return f"{x:.0f}" if abs(x) < 1000 else f"{x / 1000:g}k"


def figure6(runs: list[Path], out: Path, window: int = 50) -> Path:
    """Reward and steps per episode (the paper's Figure 6) and periodic evaluation success, one column
    per algorithm; several runs of one algorithm are pooled as seeds. Writes the PNG and, beside it,
    the seed summary (``<out>.json``)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = [read_log(r) for r in runs]
    summary = seed_summary(logs)
    fig = figure6_figure(logs, window, summary)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    out.with_suffix(".json").write_text(json.dumps({"algorithms": summary, "improvement": improvements(summary)},
                                                   indent=1))
    return out


def figure6_figure(logs: list[dict[str, Any]], window: int = 50, summary: dict[str, Any] | None = None):
    """The matplotlib figure of :func:`figure6` from :func:`read_log` results (not saved)."""
    import matplotlib.pyplot as plt
    from matplotlib.ticker import FuncFormatter

    groups = group_by_algo(logs)
    summary = seed_summary(logs) if summary is None else summary
    # constrained layout makes room for the two-line title (tight_layout cut it at the figure's edges)
    fig, axes = plt.subplots(3, len(groups), figsize=(max(6.4, 4.2 * len(groups)), 8.6), squeeze=False,
                             sharey="row", sharex="row" if all(len(g) > 1 for g in groups.values()) else False,
                             layout="constrained")
    windows = []
    for j, (algo, g) in enumerate(groups.items()):
        xlabel, k = _curves(axes[0][j], axes[1][j], g, window)
        windows.append(k)
        _evals(axes[2][j], g)
        s = summary.get(algo)
        title = algo if len(g) == 1 else f"{algo} ({len(g)} seeds)"
        if s:
            title += (f"\nfinal: {s['mean_success']:.1%}" if len(g) == 1
                      else f"\nfinal: mean {s['mean_success']:.1%}, worst {s['min_success']:.1%}")
        axes[0][j].set_title(title)
        for i, label in enumerate(("reward per episode", "steps per episode", "evaluation success")):
            ax = axes[i][j]
            ax.set_xlabel("environment steps" if i == 2 else xlabel)
            if j == 0:
                ax.set_ylabel(label)
            ax.grid(alpha=0.3)
            if ax.get_xlabel() == "environment steps":
                ax.xaxis.set_major_formatter(FuncFormatter(_steps_formatter))
        axes[2][j].set_ylim(-0.02, 1.02)
    seeds = "; seeds: mean and min-max band" if any(len(g) > 1 for g in groups.values()) else ""
    ks = sorted(set(windows))
    fig.suptitle(f"local controller training\nmoving mean over {'/'.join(map(str, ks))} episodes{seeds}",
                 fontsize="medium")
    return fig

"""The paper's Figure 6 from training logs: reward and steps per episode, algorithms side by side."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np


def read_log(path: Path) -> dict[str, Any]:
    """A run's log.jsonl (or its folder) -> {"algo", "episodes": [...], "evals": [...]}."""
    p = path / "log.jsonl" if path.is_dir() else path
    algo, eps, evals = p.parent.name, [], []
    for line in p.read_text().splitlines():
        if not line.strip():
            continue
        rec = json.loads(line)
        if rec["type"] == "config":
            algo = rec.get("algo", algo)
        elif rec["type"] == "episode":
            eps.append(rec)
        elif rec["type"] == "eval":
            evals.append(rec)
    return {"algo": algo, "episodes": eps, "evals": evals}


def smooth(x: np.ndarray, k: int) -> np.ndarray:
    if len(x) < k or k <= 1:
        return x
    c = np.cumsum(np.insert(x, 0, 0.0))
    return np.concatenate([np.cumsum(x[:k - 1]) / np.arange(1, k), (c[k:] - c[:-k]) / k])


def figure6(runs: list[Path], out: Path, window: int = 50) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    logs = [read_log(r) for r in runs]
    if len({lg["algo"] for lg in logs}) < len(logs):  # two runs of one algorithm: name them by folder
        for r, lg in zip(runs, logs, strict=True):
            lg["label"] = f'{lg["algo"]} ({(r if r.is_dir() else r.parent).name})'

    fig, axes = plt.subplots(2, len(logs), figsize=(max(6.4, 4.2 * len(logs)), 6.4), squeeze=False, sharey="row")
    for j, lg in enumerate(logs):
        ret = np.array([e["ret"] for e in lg["episodes"]], float)
        steps = np.array([e["steps"] for e in lg["episodes"]], float)
        ep = np.arange(len(ret))
        for i, (y, label) in enumerate(((ret, "reward per episode"), (steps, "steps per episode"))):
            ax = axes[i][j]
            ax.plot(ep, y, color="0.8", lw=0.5)
            ax.plot(ep, smooth(y, window), lw=1.5)
            ax.set_xlabel("episode")
            if j == 0:
                ax.set_ylabel(label)
            if i == 0:
                ax.set_title(lg.get("label") or lg["algo"])
            ax.grid(alpha=0.3)
    fig.suptitle(f"local controller training (moving mean over {window} episodes)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out

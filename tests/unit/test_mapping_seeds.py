"""scripts/mapping_seeds.py's summary: mean, range and count at the target per world, from agv
map's own JSON files (the keys it writes), a table and a PNG."""

from __future__ import annotations

import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = ROOT / "scripts" / "mapping_seeds.py"


def _module():
    spec = importlib.util.spec_from_file_location("mapping_seeds", SCRIPT)
    mod = importlib.util.module_from_spec(spec)
    assert spec.loader is not None
    spec.loader.exec_module(mod)
    return mod


def _write(folder: Path, name: str, seed: int, iou: float, outcome: str = "done", explored: float = 0.99,
           before_remap: float | None = None) -> None:
    (folder / f"{name}_s{seed}.json").write_text(json.dumps(
        {"world": name, "seed": seed, "iou": iou, "explored": explored, "outcome": outcome, "robot_s": 100.0, "wall_s": 10.0,
         "iou_before_remap": before_remap}))


def test_summary_gives_mean_range_and_runs_at_target(tmp_path: Path) -> None:
    mod = _module()
    _write(tmp_path, "maze", 0, 0.918)
    _write(tmp_path, "maze", 1, 0.784, before_remap=0.70)
    _write(tmp_path, "maze", 2, 0.696, before_remap=0.80)
    _write(tmp_path, "arena", 2, 0.95, outcome="collision", explored=0.85)
    _write(tmp_path, "arena", 0, 0.97)
    _write(tmp_path, "warehouse_static", 0, 0.96)
    rows = mod.summarise(tmp_path, ["arena", "warehouse", "maze"])
    assert [r["name"] for r in rows] == ["arena", "maze"]  # warehouse_static's run is not warehouse's
    arena, maze = rows
    assert maze["iou_mean"] == pytest.approx((0.918 + 0.784 + 0.696) / 3)
    assert (maze["iou_min"], maze["iou_max"], maze["at_target"]) == (0.696, 0.918, 1)
    # two runs remapped: without the remap they would have been 0.70 and 0.80 (the first as it was)
    assert maze["remapped"] == 2 and maze["iou_without_remap_mean"] == pytest.approx((0.918 + 0.70 + 0.80) / 3)
    assert arena["remapped"] == 0
    assert [r["seed"] for r in arena["runs"]] == [0, 2]  # in seed order
    assert arena["not_done"] == [2] and arena["explored_min"] == 0.85 and arena["at_target"] == 2
    mod.plot(rows, tmp_path / "summary.png")
    assert (tmp_path / "summary.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_summary_only_prints_the_table_and_writes_json_and_png(tmp_path: Path) -> None:
    _write(tmp_path, "maze", 0, 0.91)
    _write(tmp_path, "maze", 1, 0.85)
    r = subprocess.run([sys.executable, str(SCRIPT), "--summary-only", "--worlds", "maze", "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert "0.880" in r.stdout and "0.850-0.910" in r.stdout and "1 of 2" in r.stdout
    rows = json.loads((tmp_path / "summary.json").read_text())
    assert rows[0]["name"] == "maze" and len(rows[0]["runs"]) == 2
    assert (tmp_path / "summary.png").exists()


def test_nothing_to_summarise_is_exit_status_2(tmp_path: Path) -> None:
    r = subprocess.run([sys.executable, str(SCRIPT), "--summary-only", "--out", str(tmp_path)],
                       capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 2 and "no runs in" in r.stderr

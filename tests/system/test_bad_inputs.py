"""Bad worlds and scenarios through the real CLI (issue 16, deliverable 6): one line, rc 2, no traceback.

Before: a world with bounds +-1e9 gave a traceback (a 298 GiB array) and `agv up` restarted the sim
forever; 10^6 boxes took 491 s and 11.9 GB; scenario starts outside the world or goals at 1e18 gave
tracebacks."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

AGV = [sys.executable, "-m", "services.cli"]


def _one_line_rc2(args: list[str], *words: str) -> None:
    out = subprocess.run(AGV + args, capture_output=True, text=True, timeout=120)
    assert out.returncode == 2, out.stderr[-2000:]
    err = out.stderr.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    for w in words:
        assert w in err, err


def _boxes(n: int) -> str:
    return "".join(f"[[box]]\ncenter = [{-45 + i % 90}.0, {-45 + (i // 90) * 0.8:.1f}]\nsize = [0.1, 0.1]\n"
                   for i in range(n))


@pytest.mark.parametrize("name, text, words", [
    ("huge.toml", "bounds = [-1e9, -1e9, 1e9, 1e9]\n", ["huge.toml", "bounds", "1000 m"]),
    ("many.toml", "bounds = [-50.0, -50.0, 50.0, 50.0]\nstart = [49.0, 49.0, 0.0]\n" + _boxes(10_001),
     ["many.toml", "10001 walls, boxes and cylinders"]),
    ("movers.toml", "bounds = [-4.0, -4.0, 4.0, 4.0]\n" + "[[mover]]\nwaypoints = [[1.0, 1.0]]\n" * 101,
     ["movers.toml", "101 movers"]),
])
def test_agv_sim_refuses_a_world_beyond_the_bounds(tmp_path, name, text, words):
    p = tmp_path / name
    p.write_text(text)
    _one_line_rc2(["sim", "--world", str(p)], *words)


def test_agv_up_refuses_a_huge_world_instead_of_restarting_the_sim_forever(tmp_path):
    p = tmp_path / "huge.toml"
    p.write_text("bounds = [-1e9, -1e9, 1e9, 1e9]\n")
    _one_line_rc2(["up", "--world", str(p)], "huge.toml", "bounds")


@pytest.mark.parametrize("episode, words", [
    ({"start": [0.0, 0.0, 0.0], "goal": [1e18, 0.0]}, ["goal", "outside the bounds"]),
    ({"start": [100.0, 0.0, 0.0], "goal": [1.0, 1.0]}, ["start", "outside the bounds"]),
])
def test_agv_eval_refuses_scenarios_outside_the_world(tmp_path, episode, words):
    p = tmp_path / "bad.json"
    p.write_text(json.dumps({"world": "open8x8", "episodes": [episode]}))
    _one_line_rc2(["eval", str(p), "--planner", "astar", "--controller", "pid"], "bad.json", *words)


@pytest.mark.parametrize("x", ["1e18", "nan", "-inf"])
def test_agv_goal_refuses_a_goal_no_planner_would_take(x):
    """Before: `agv goal 1e18 0` sent it (the planner counted and dropped it) and exited 0."""
    _one_line_rc2(["goal", "--", x, "0"], "agv goal", "Goal at", "outside the map")


def test_a_bad_zenoh_config_is_one_line_before_pybullet_prints():
    """Before: `agv sim --zenoh-config missing.json5` printed pybullet's build-time line, then the error."""
    _one_line_rc2(["sim", "--zenoh-config", "/nonexistent/missing.json5"], "missing.json5", "not a valid zenoh config")

"""The stack on a map file, driving on a localised pose (issue 17, deliverable 4), in process."""

from __future__ import annotations

import numpy as np

from common.grid import GridMap, save_map_server
from services.stack.core import NavStack
from services.stack.metrics import load_scenarios, summarize
from services.stack.scenarios import resolve_scenarios


def _saved_raster(world: str, path) -> str:
    from services.sim.core import SimCore

    core = SimCore(world)
    try:
        g = core.grid
        save_map_server(GridMap(np.asarray(g.data), g.resolution, (g.origin_x, g.origin_y)), path)
    finally:
        core.close()
    return str(path)


def test_with_drifting_odometry_the_localised_stack_reaches_its_goals(tmp_path):
    scen = load_scenarios(resolve_scenarios("arena"))
    stack = NavStack("arena", "astar", "pid", map_file=_saved_raster("arena", tmp_path / "arena.yaml"),
                     localize=True, odom_noise=(0.04, 2.0))  # twice the noise
    try:
        results = [stack.run_episode(ep, scen.time_limit) for ep in scen.episodes[:3]]
        assert stack.core.odom_noise.enabled
        assert [r.outcome for r in results] == ["reached"] * 3
        # the odometry drifted away from the truth while the follower drove on the estimate
        gt, odom = stack.core.ground_truth(), stack.core.odom_pose()
        assert np.hypot(gt.x - odom[0], gt.y - odom[1]) > 0.005
        assert summarize(results)["lost_rate"] == 0.0
    finally:
        stack.close()


def test_a_map_of_another_place_loses_the_track_and_stops(tmp_path):
    scen = load_scenarios(resolve_scenarios("arena"))
    wrong = _saved_raster("warehouse", tmp_path / "warehouse.yaml")
    stack = NavStack("arena", "direct", "pid", map_file=wrong, localize=True)
    try:
        r = stack.run_episode(scen.episodes[0], scen.time_limit)
        assert r.outcome == "lost"
        assert r.time < 10.0  # it stopped instead of driving blind to the time limit
    finally:
        stack.close()

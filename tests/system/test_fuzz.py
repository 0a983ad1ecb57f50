"""bench/fuzz.py's short form against a real lockstep stack (issue 16, deliverable 8).

A router, sim, planner and controller as supervised processes; 500 malformed payloads and 100
hostile-but-valid messages on every key they read (among them Goals at 1e18, Replans at 1e308 and
with 10^6 points, a 4 x 4 grid at 1e-300 m), from an attacker that reconnects every 1,000 payloads.
Nothing crashes, restarts or fails a loop step; the receivers count what they drop; no service's
RSS climbs with the reconnects; a goal sent afterwards is reached. The full-size figures (RSS after
10k and 100k payloads) come from running bench/fuzz.py itself.
"""

from __future__ import annotations

from bench.fuzz import FuzzConfig, StackConfig, run

# latest-wins sensor streams (a ring of one, DESIGN.md section 3): a burst is mostly replaced before
# the reader gets to it, uncounted, so only "some were counted and none acted on" can be asserted
SENSOR_KEYS = {"odom", "laser_scan"}


def test_malformed_and_hostile_traffic_is_counted_and_dropped_and_a_goal_is_still_reached():
    # the attacker reconnects every 1,000 payloads (zenoh's shared memory, were it on, would add 16 MB a time)
    # counters every 0.5 s (bench/fuzz.py's default is 1 s): each of its three settles waits for two
    # more reports of every service and no rise between them, so at half the period in half the time
    r = run(FuzzConfig(malformed=500, hostile=100, big=1, rss_every=1000, reconnect_every=1000, baseline_goal=None,
                       stack=StackConfig(stats_period=0.5)), quiet=True)
    s = r["summary"]
    assert s["malformed_sent"] == 500 * 8 and s["hostile_sent"] == 100 * 8
    assert (s["crashes"], s["restarts"], s["loop_errors"]) == (0, 0, 0), r["supervisor_events"]
    assert all(v["same_pid"] and v["hung_kills"] == 0 for v in r["services"].values()), r["services"]

    for key, row in r["keys"].items():
        for phase in ("malformed", "hostile"):
            sent = row[phase]["sent"]
            for svc, got in row[phase]["receivers"].items():
                counted = got["rejected"] + got["dropped"]
                where = f"{phase} on {key} at the {svc}: {got} of {sent}"
                if key in SENSOR_KEYS:
                    assert 0 < counted <= sent, where
                else:
                    assert counted == sent, where  # reliable keys: every one counted
    # absurd Twists, scans and odometry are bounded too (common/bounds.py): counted above, never acted on
    assert {"twist_v=1e+308", "twist_w=-1e+308", "twist_stamp=1e300"} <= set(r["keys"]["cmd_vel"]["hostile_kinds"])
    assert r["keys"]["sim_reset"]["query_replies"]["ok_replies"] == 0  # no reset was done

    # the done-when messages were among them, and the planner counted every goal, replan, map
    kinds = {k: set(v["hostile_kinds"]) for k, v in r["keys"].items()}
    assert {"goal_x=1e+18", "goal_y=1e+18"} <= kinds["goal"]
    assert {"replan_blocked_x=1e+308", "replan_1e6_points"} <= kinds["replan"]
    assert "grid_4x4_res=1e-300" in kinds["map"]
    assert r["goals"]["after"]["reached"], r["goals"]

    assert r["attacker_sessions"] == 4
    first, last = r["rss_curve"][1]["rss_mb"], r["rss_curve"][-1]["rss_mb"]
    assert all(last[s] - first[s] < 30.0 for s in first), r["rss_curve"]  # three reconnects: +48 MB with shared memory on

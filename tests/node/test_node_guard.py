"""common/node.py's shared defences on a real Node over zenoh: a check that rejects a message counts
it on its key and drops it; an exception in a loop step is counted, logged at most once a second,
and the loop goes on."""

from __future__ import annotations

import logging
import threading
import time

from common.bounds import check_goal, default_area
from common.messages import Goal
from common.node import Node
from common.transport import Publisher, ZenohOptions, open_session


def test_a_failing_loop_step_is_counted_logged_once_a_second_and_the_loop_goes_on(rendezvous, keys, caplog):
    node = Node("guardtest", ZenohOptions(listen=(rendezvous,)), keys)
    calls = []

    def step() -> None:
        calls.append(time.monotonic())
        raise OverflowError("Python int too large to convert to C long")

    caplog.set_level(logging.ERROR, logger="agv.guardtest")
    t = threading.Thread(target=node.spin, args=(step, 0.01), daemon=True)
    t.start()
    time.sleep(1.5)
    node.stop_event.set()
    t.join(2)
    try:
        assert len(calls) > 20 and node.loop_errors == len(calls)  # it kept going
        logged = [r for r in caplog.records if "main loop step failed" in r.getMessage()]
        assert 1 <= len(logged) <= 2  # rate-limited: once a second
        assert "OverflowError" in logged[0].getMessage()
    finally:
        node.close()


def test_a_check_rejects_before_the_handler_and_counts_on_the_key(rendezvous, keys):
    node = Node("guardtest", ZenohOptions(listen=(rendezvous,)), keys)
    got: list[Goal] = []
    node.subscribe(keys.goal, Goal, lambda m, k: got.append(m), check=lambda m: check_goal(m, default_area()))
    s = open_session(ZenohOptions(connect=(rendezvous,)))
    pub = Publisher(s, keys.goal, Goal)
    try:
        assert pub.wait_matched(10.0)
        pub.put(Goal(stamp=0.0, goal_id="far", x=1e18, y=0.0))
        pub.put(Goal(stamp=0.0, goal_id="ok", x=1.0, y=0.0))
        end = time.monotonic() + 5
        while not got and time.monotonic() < end:
            time.sleep(0.02)
        assert [g.goal_id for g in got] == ["ok"]
        ks = node.stats.get(keys.goal)
        assert ks.received == 2 and ks.rejected == 1 and "outside the map" in ks.last_error
    finally:
        pub.close()
        s.close()
        node.close()

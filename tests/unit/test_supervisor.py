import logging
import os
import signal
import sys
import textwrap
import threading
import time

from common.node import HEARTBEAT_FILE_ENV, SUPERVISOR_PID_ENV, Heartbeat
from services.stack.supervisor import Backoff, Health, ServiceSpec, SupervisionPolicy, Supervisor


def test_backoff_doubles_caps_and_resets_after_a_stable_run():
    b = Backoff(initial=0.5, factor=2.0, cap=3.0, stable_after=30.0)
    assert [b.next_delay(1.0) for _ in range(5)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert b.next_delay(31.0) == 0.5


def test_crashed_child_is_restarted_and_stop_is_clean():
    crash = ServiceSpec("crasher", [sys.executable, "-c", "import sys; sys.exit(3)"])
    sleeper = ServiceSpec("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"])
    sup = Supervisor([crash, sleeper], prefix_output=False)
    for c in sup.children:
        c.backoff = Backoff(initial=0.05, cap=0.1)
    sup.start_all()
    end = time.monotonic() + 10
    while time.monotonic() < end and sup.children[0].restarts < 2:
        sup.poll_once()
        time.sleep(0.02)
    assert sup.children[0].restarts >= 2
    pid = sup.pid_of("sleeper")
    assert pid is not None and sup.children[1].restarts == 0
    sup.stop_all(grace=5.0)
    assert sup.children[1].proc.returncode is not None


# ---------------------------------------------------------------------------- give up and hang (issue 16)


def test_health_gives_up_after_n_exits_within_the_window_only():
    h = Health(SupervisionPolicy(max_crashes=3, window=10.0))
    assert not h.exited(0.0) and not h.exited(4.0)
    assert h.exited(9.0)  # the third within 10 s
    h = Health(SupervisionPolicy(max_crashes=3, window=10.0))
    assert not any(h.exited(t) for t in (0.0, 6.0, 12.0, 18.0, 24.0))  # spread out: never


def test_health_judges_hung_only_after_a_first_beat_and_a_silence():
    h = Health(SupervisionPolicy(hang_timeout=2.0))
    h.started(0.0)
    assert not h.hung(100.0)  # never beat (starting up, or a service without a loop)
    h.beat(100.0)
    assert not h.hung(102.0) and h.hung(102.1)
    h.beat(102.05)
    assert not h.hung(104.0)
    h.started(105.0)  # restarted: judged again only once the new instance beats
    assert not h.hung(200.0)


def test_a_service_that_keeps_crashing_is_given_up_in_one_line_and_the_stack_stops(caplog):
    crash = ServiceSpec("crasher", [sys.executable, "-c", "import sys; sys.exit(3)"])
    sleeper = ServiceSpec("sleeper", [sys.executable, "-c", "import time; time.sleep(60)"])
    sup = Supervisor([crash, sleeper], prefix_output=False, policy=SupervisionPolicy(max_crashes=3, window=60.0))
    for c in sup.children:
        c.backoff = Backoff(initial=0.05, cap=0.1)
    caplog.set_level(logging.INFO, logger="agv.up")
    t0 = time.monotonic()
    deadline = threading.Timer(30.0, sup.stop_event.set)  # a supervisor that never gives up: stop anyway
    deadline.start()
    rc = sup.run(period=0.02)  # returns once it gave up, after stopping the sleeper
    deadline.cancel()
    assert rc == 1 and time.monotonic() - t0 < 30
    assert sup.children[0].restarts == 2 and sup.children[0].given_up  # 3 starts, 3 exits
    assert sup.children[1].proc.returncode is not None  # the rest of the stack was stopped
    lines = [r.getMessage() for r in caplog.records if "giving up" in r.getMessage()]
    assert lines == ["giving up on crasher: 3 exits within 60 s (the last with status 3); stopping the stack"]


BEATER = textwrap.dedent("""
    import time
    from common.node import Heartbeat
    hb = Heartbeat(period=0.1)
    while True:  # a main loop that beats, as Node.guard does
        hb.beat()
        time.sleep(0.05)
""")


def _wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def test_a_sigstopped_service_is_killed_and_restarted():
    spec = ServiceSpec("beater", [sys.executable, "-c", BEATER], env={"PYTHONPATH": os.getcwd()})
    sup = Supervisor([spec], prefix_output=False, policy=SupervisionPolicy(hang_timeout=1.0))
    sup.children[0].backoff = Backoff(initial=0.05, cap=0.1)
    sup.start_all()
    child = sup.children[0]
    stop = threading.Event()

    def poll() -> None:
        while not stop.wait(0.05):
            sup.poll_once()

    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    try:
        assert _wait(lambda: child.health.last_beat is not None, 30.0), "the child never beat"
        pid = child.proc.pid
        time.sleep(1.5)  # beating: not hung
        assert child.restarts == 0 and sup.pid_of("beater") == pid
        os.kill(pid, signal.SIGSTOP)
        assert _wait(lambda: child.restarts == 1 and sup.pid_of("beater") not in (None, pid), 10.0)
        assert _wait(lambda: child.health.last_beat is not None, 30.0)  # the new one beats
        assert not child.given_up
    finally:
        stop.set()
        poller.join(2)
        sup.stop_all(grace=2.0)


def test_an_unsupervised_or_grandchild_process_does_not_beat(tmp_path, monkeypatch):
    f = tmp_path / "hb"
    monkeypatch.setenv(HEARTBEAT_FILE_ENV, str(f))
    monkeypatch.setenv(SUPERVISOR_PID_ENV, str(os.getppid()))
    Heartbeat(period=0.0).beat()
    assert f.exists()
    f.unlink()
    monkeypatch.setenv(SUPERVISOR_PID_ENV, str(os.getppid() + 1))  # inherited from someone else's child (not "1": a detached pytest's parent is init)
    Heartbeat(period=0.0).beat()
    assert not f.exists()

"""A real service under the supervisor `agv up` uses: SIGSTOPped, it stops beating, is killed with
SIGKILL and restarted, and the new instance beats (issue 16: a hung service was never restarted)."""

from __future__ import annotations

import os
import signal
import threading
import time

from services.stack.supervisor import Backoff, ServiceSpec, SupervisionPolicy, Supervisor, agv_argv
from tests.conftest import child_env


def _wait(pred, timeout: float) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.05)
    return False


def test_a_sigstopped_controller_is_killed_and_restarted(rendezvous, ns):
    spec = ServiceSpec("controller", agv_argv("controller", "--algo", "pid", "--ns", ns), env=child_env(rendezvous))
    sup = Supervisor([spec], prefix_output=False, policy=SupervisionPolicy(hang_timeout=3.0))
    child = sup.children[0]
    child.backoff = Backoff(initial=0.1, cap=0.2)
    stop = threading.Event()

    def poll() -> None:
        while not stop.wait(0.1):
            sup.poll_once()

    sup.start_all()
    poller = threading.Thread(target=poll, daemon=True)
    poller.start()
    try:
        assert _wait(lambda: child.health.last_beat is not None, 60.0), "the controller never beat"
        pid = child.proc.pid
        time.sleep(4.0)  # longer than the hang timeout: a running loop keeps beating
        assert child.restarts == 0 and sup.pid_of("controller") == pid
        os.kill(pid, signal.SIGSTOP)
        t0 = time.monotonic()
        assert _wait(lambda: child.restarts == 1 and sup.pid_of("controller") not in (None, pid), 15.0)
        assert time.monotonic() - t0 < 3.0 + 2.0
        assert _wait(lambda: child.health.last_beat is not None, 60.0)  # the new instance runs
    finally:
        stop.set()
        poller.join(2)
        sup.stop_all(grace=3.0)

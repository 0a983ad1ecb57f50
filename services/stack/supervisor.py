"""Process supervision for `agv up`: start each service as its own process, restart a crashed one
with exponential backoff (logged), stop all of them cleanly on Ctrl-C / SIGTERM.

Two more rules, as Nav2's lifecycle manager and Kubernetes' liveness probes hold them:

- **give up**: a service that exits ``max_crashes`` times within ``window`` seconds is not started
  again; the supervisor says so in one line, stops the other services and ``run`` returns 1, so
  whatever runs `agv up` (docker, systemd) sees the failure instead of a restart loop;
- **hung**: each child gets a heartbeat file (``AGV_HEARTBEAT_FILE``) that its main loop rewrites
  every 0.5 s (common/node.py). Once a child has beaten, ``hang_timeout`` seconds without a beat
  mean its loop is stuck (a deadlock, or SIGSTOP): it is killed with SIGKILL and restarted like a
  crash. A child that never beats (the router) is never judged hung. A file, not a zenoh key: a
  peer on the bus cannot forge it, and it sees a stuck main loop whose zenoh threads (and so its
  liveliness token) still run.

The rules are pure logic (:class:`Backoff`, :class:`Health`, time passed in); the rest is a thin
layer over ``subprocess``.
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from dataclasses import dataclass, field

from common.node import HEARTBEAT_FILE_ENV, SUPERVISOR_PID_ENV

log = logging.getLogger("agv.up")


@dataclass
class Backoff:
    """Delay before the next restart: initial * factor^k, capped; reset after a stable run."""

    initial: float = 0.5
    factor: float = 2.0
    cap: float = 10.0
    stable_after: float = 30.0
    failures: int = 0

    def next_delay(self, ran_for: float) -> float:
        if ran_for >= self.stable_after:
            self.failures = 0
        delay = min(self.cap, self.initial * self.factor ** self.failures)
        self.failures += 1
        return delay


@dataclass(frozen=True)
class SupervisionPolicy:
    max_crashes: int = 5  # exits within `window` s after which a service is given up
    window: float = 60.0
    # s without a heartbeat (after a first one) that mean a hung main loop. Loops beat every 0.5 s;
    # the margin covers a long plan on a large map and a machine busy with training
    hang_timeout: float = 15.0


@dataclass
class Health:
    """One child's crash history and heartbeat, judged at times passed in (pure, unit-tested)."""

    policy: SupervisionPolicy = field(default_factory=SupervisionPolicy)
    crashes: deque[float] = field(default_factory=deque)
    last_beat: float | None = None  # None: no beat since the last start

    def started(self, now: float) -> None:
        self.last_beat = None

    def beat(self, now: float) -> None:
        self.last_beat = now

    def hung(self, now: float) -> bool:
        return self.last_beat is not None and now - self.last_beat > self.policy.hang_timeout

    def exited(self, now: float) -> bool:
        """Record an exit; True when the service is to be given up."""
        self.crashes.append(now)
        while self.crashes and self.crashes[0] < now - self.policy.window:
            self.crashes.popleft()
        return len(self.crashes) >= self.policy.max_crashes


@dataclass
class ServiceSpec:
    name: str
    argv: list[str]
    env: dict[str, str] | None = None


@dataclass
class _Child:
    spec: ServiceSpec
    proc: subprocess.Popen | None = None
    started: float = 0.0
    restarts: int = 0
    backoff: Backoff = field(default_factory=Backoff)
    next_start: float = 0.0
    health: Health = field(default_factory=Health)
    given_up: bool = False
    heartbeat: str = ""  # the file this child's main loop rewrites
    _seen: bytes = b""  # the heartbeat file's last content


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM when the supervisor dies, even by SIGKILL (Linux)."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def agv_argv(*args: str) -> list[str]:
    """argv that runs an `agv` sub-command with this interpreter (works without the console script)."""
    return [sys.executable, "-m", "services.cli", *args]


class Supervisor:
    def __init__(self, specs: list[ServiceSpec], prefix_output: bool = True,
                 policy: SupervisionPolicy = SupervisionPolicy()) -> None:
        self.children = [_Child(s, health=Health(policy)) for s in specs]
        self.stop_event = threading.Event()
        self.prefix_output = prefix_output
        self.failed: str | None = None  # the one line saying which service was given up, and why
        self._lock = threading.Lock()
        self._beats_dir: str | None = None

    def _heartbeat_file(self, child: _Child) -> str:
        if self._beats_dir is None:
            self._beats_dir = tempfile.mkdtemp(prefix="agv-heartbeats-")
        path = os.path.join(self._beats_dir, f"{self.children.index(child)}-{child.spec.name}")
        try:
            os.unlink(path)  # a beat of the previous instance must not count for the new one
        except FileNotFoundError:
            pass
        return path

    def _start(self, child: _Child) -> None:
        child.heartbeat = self._heartbeat_file(child)
        child._seen = b""
        env = {**os.environ, "PYTHONUNBUFFERED": "1", **(child.spec.env or {})}  # the spec's env may repeat a key
        env[HEARTBEAT_FILE_ENV], env[SUPERVISOR_PID_ENV] = child.heartbeat, str(os.getpid())
        out = subprocess.PIPE if self.prefix_output else None
        child.proc = subprocess.Popen(child.spec.argv, env=env, stdout=out, stderr=subprocess.STDOUT if out else None,
                                      stdin=subprocess.DEVNULL, text=True, start_new_session=True,
                                      preexec_fn=_die_with_parent)
        child.started = time.monotonic()
        child.health.started(child.started)
        log.info("started %s (pid %d)", child.spec.name, child.proc.pid)
        if self.prefix_output:
            threading.Thread(target=self._pump, args=(child.spec.name, child.proc), daemon=True).start()

    @staticmethod
    def _pump(name: str, proc: subprocess.Popen) -> None:
        for line in proc.stdout:  # type: ignore[union-attr]
            sys.stderr.write(f"[{name}] {line}")
        sys.stderr.flush()

    def start_all(self) -> None:
        for child in self.children:
            self._start(child)

    def _read_beat(self, child: _Child, now: float) -> None:
        try:
            with open(child.heartbeat, "rb") as f:
                content = f.read(256)
        except OSError:  # not written yet
            return
        if content and content != child._seen:  # the child writes a fresh stamp each time
            child._seen = content
            child.health.beat(now)

    def poll_once(self) -> None:
        """Restart children that exited (after their backoff delay), kill hung ones, give up on
        one that keeps crashing."""
        now = time.monotonic()
        for child in self.children:
            if child.given_up:
                continue
            if child.proc is None:
                if now >= child.next_start and not self.stop_event.is_set():
                    child.restarts += 1
                    log.warning("restarting %s (restart %d)", child.spec.name, child.restarts)
                    self._start(child)
                continue
            code = child.proc.poll()
            if code is None:
                self._read_beat(child, now)
                if child.health.hung(now):
                    log.error("%s (pid %d) sent no heartbeat for %.1f s: hung, killing it", child.spec.name,
                              child.proc.pid, now - (child.health.last_beat or now))
                    self._kill(child.proc)
                    child.health.started(now)  # judged again only after the restart
                continue
            ran = now - child.started
            child.proc = None
            if child.health.exited(now):
                child.given_up = True
                p = child.health.policy
                self.failed = (f"giving up on {child.spec.name}: {len(child.health.crashes)} exits within {p.window:g} s "
                               f"(the last with status {code}); stopping the stack")
                log.error("%s", self.failed)
                self.stop_event.set()
                continue
            delay = child.backoff.next_delay(ran)
            log.warning("%s exited with status %d after %.1f s; restart in %.1f s", child.spec.name, code, ran, delay)
            child.next_start = now + delay

    @staticmethod
    def _kill(proc: subprocess.Popen) -> None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)  # its own session: whatever it started goes too
        except ProcessLookupError:
            pass
        except PermissionError:
            proc.kill()

    def run(self, period: float = 0.2) -> int:
        """Supervise until stopped; 0 after a clean stop, 1 when a service was given up."""
        for sig in (signal.SIGINT, signal.SIGTERM):
            if threading.current_thread() is threading.main_thread():
                signal.signal(sig, lambda *_: self.stop_event.set())
        self.start_all()
        while not self.stop_event.wait(period):
            self.poll_once()
        self.stop_all()
        return 1 if self.failed else 0

    def stop_all(self, grace: float = 3.0) -> None:
        self.stop_event.set()
        procs = [c.proc for c in self.children if c.proc is not None]
        for p in reversed(procs):
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)
        end = time.monotonic() + grace
        for p in procs:
            try:
                p.wait(max(0.0, end - time.monotonic()))
            except subprocess.TimeoutExpired:
                log.warning("pid %d did not stop in %.0f s; killing it", p.pid, grace)
                p.kill()  # also ends a SIGSTOPped one, which SIGTERM cannot
                p.wait()
        if self._beats_dir is not None:
            shutil.rmtree(self._beats_dir, ignore_errors=True)
            self._beats_dir = None
        log.info("all services stopped")

    def pid_of(self, name: str) -> int | None:
        for c in self.children:
            if c.spec.name == name and c.proc is not None:
                return c.proc.pid
        return None

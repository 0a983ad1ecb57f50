"""Shared fixtures: every test gets its own loopback rendezvous port and namespace, so tests never
meet each other (or a stack a developer left running on 7447)."""

from __future__ import annotations

import os
import socket
import uuid

import pytest

from common.keys import Keys
from common.transport import ZenohOptions, open_session


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def rendezvous(monkeypatch) -> str:
    """A fresh rendezvous endpoint, also exported to child processes via AGV_ZENOH_RENDEZVOUS."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    monkeypatch.setenv("AGV_ZENOH_RENDEZVOUS", endpoint)
    return endpoint


@pytest.fixture
def ns() -> str:
    return "t" + uuid.uuid4().hex[:8]


@pytest.fixture
def keys(ns) -> Keys:
    return Keys(ns=ns)


@pytest.fixture
def session_pair(rendezvous):
    """Two real zenoh sessions on 127.0.0.1: the first listens at the rendezvous, the second connects."""
    a = open_session(ZenohOptions(listen=(rendezvous,)))
    b = open_session(ZenohOptions(connect=(rendezvous,)))
    yield a, b
    b.close()
    a.close()


def child_env(rendezvous: str) -> dict[str, str]:
    env = dict(os.environ)
    env["AGV_ZENOH_RENDEZVOUS"] = rendezvous
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def wait(pred, timeout: float = 10.0, what: str = "it") -> None:
    """Poll ``pred`` every 20 ms until it holds; AssertionError naming ``what`` after ``timeout`` s."""
    import time

    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out waiting for {what}")


def run_side_by_side(cmds: dict, timeout: float = 180, env: dict | None = None,
                     envs: dict | None = None) -> dict:
    """Run each command (name -> argv) as its own process, all at once, and wait for every one:
    {name: CompletedProcess}. For CLI checks that mostly start up or wait: side by side they take
    about the time of the slowest instead of the sum. ``envs`` gives a command (by name) its own
    environment in place of ``env``."""
    import subprocess

    procs = {}
    try:
        for name, argv in cmds.items():
            own = (envs or {}).get(name, env)
            procs[name] = subprocess.Popen(argv, env=own, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        done = {}
        for name, p in procs.items():
            out, err = p.communicate(timeout=timeout)
            done[name] = subprocess.CompletedProcess(p.args, p.returncode, out, err)
        return done
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
                p.wait()

"""`agv up --secure`: the local stack with roles on the bus (issue 16, deliverable 1).

A private folder (mode 0700) gets throwaway random passwords for every role, a router config made
from the ROLES table (services/security/roles.py) that listens on 127.0.0.1 at a free port, and one
client config per role. The router runs as a supervised child like the services, each service logs
in as its role, and the folder is removed when the stack stops. The operator's and viewer's configs
are printed so that `agv goal` and `agv topics` can join.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import tempfile
from pathlib import Path

from services.security import roles

log = logging.getLogger("agv.up")

# a person waits for `agv goal` / `agv topics`: they give up on a router that is not there
OPERATOR_TIMEOUT_MS = 10_000


def free_loopback_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class SecureStack:
    """The folder of throwaway credentials and configs; a context manager that removes it."""

    def __init__(self, ns: str, port: int | None = None) -> None:
        self.ns = ns
        self.endpoint = f"tcp/127.0.0.1:{port or free_loopback_port()}"
        self.dir = Path(tempfile.mkdtemp(prefix="agv-secure-"))  # mkdtemp makes it 0700
        os.chmod(self.dir, 0o700)
        passwords = roles.throwaway_passwords()
        self._write("credentials.txt", roles.credentials_text(passwords))
        self.router = self._write("router.json5", roles.router_json5(
            ns, listen=self.endpoint, dictionary_file=str(self.dir / "credentials.txt"),
            header=["agv up --secure: the roles router on loopback (throwaway credentials beside it)"]))
        self.clients = {
            role: self._write(f"client-{role}.json5", roles.client_json5(
                role, connect=self.endpoint, password=pw,
                timeout_ms=OPERATOR_TIMEOUT_MS if role in ("operator", "viewer") else -1,
                header=[f"agv up --secure: log in as {role!r} (throwaway password, removed with the stack)"]))
            for role, pw in passwords.items()}

    def _write(self, name: str, text: str) -> Path:
        path = self.dir / name
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w") as f:
            f.write(text)
        return path

    def role_args(self) -> dict[str, list[str]]:
        """The zenoh options of each role's service: its own client config."""
        return {role: ["--zenoh-config", str(path)] for role, path in self.clients.items()}

    def router_spec(self):
        from services.stack.supervisor import ServiceSpec, agv_argv

        return ServiceSpec("router", agv_argv("router", "--zenoh-config", str(self.router)))

    def announce(self) -> None:
        log.info("secure: roles router at %s, throwaway credentials in %s (removed when the stack stops)",
                 self.endpoint, self.dir)
        log.info("secure: send a goal with: agv goal X Y --wait --zenoh-config %s", self.clients["operator"])
        log.info("secure: watch with: agv topics --zenoh-config %s", self.clients["viewer"])

    def close(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> SecureStack:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

"""A throw-away service for the load test: ``python -m app serve`` on a free loopback port, temp data dir.

Only the process is started here (``app`` is never imported: ``clients`` talks to the service over
the wire only). The service writes its first admin token to ``<data_dir>/admin-token``; the load test
reads it from there.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Self

import httpx
import psutil

from clients.loadtest.loopback import free_loopback_port


class ServerStartError(RuntimeError):
    """The service did not become ready; the message ends with the tail of its log."""


class TokenCreateError(RuntimeError):
    """``python -m app tokens create`` failed; the message is its error output."""


@dataclass
class ServerProcess:
    """A running service child process; use as a context manager so it always stops."""

    url: str
    pid: int
    token: str
    data_dir: Path
    log_path: Path
    _popen: subprocess.Popen[bytes] | None = field(default=None, repr=False)
    _owns_dir: bool = field(default=False, repr=False)

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    def stop(self, timeout_s: float = 15.0) -> None:
        """SIGINT (uvicorn's graceful stop), then SIGKILL if it does not exit in time."""
        popen = self._popen
        if popen is not None and popen.poll() is None:
            popen.send_signal(signal.SIGINT)
            try:
                popen.wait(timeout_s)
            except subprocess.TimeoutExpired:
                popen.kill()
                popen.wait(5)
        self._popen = None
        if self._owns_dir:
            shutil.rmtree(self.data_dir, ignore_errors=True)
            self._owns_dir = False


@contextmanager
def start_servers(count: int, env: dict[str, str]) -> Iterator[list[ServerProcess]]:
    """``count`` instances of one service. One instance: as ``start_server``. Several (they need
    ``RDSS_DATABASE_URL`` on PostgreSQL): an admin token is created in the database first, then each
    instance starts as one process (``RDSS_WORKERS=1``, so the instances are the processes), with its own
    id, port and data dir and its WebSocket frames fanned out over LISTEN/NOTIFY. All stop on exit."""
    with ExitStack() as stack:
        if count == 1:
            yield [stack.enter_context(start_server(env=env))]
            return
        token = create_admin_token(env)
        servers = []
        for k in range(count):
            instance_env = {
                **env,
                "RDSS_WORKERS": "1",
                "RDSS_WS_FANOUT": "postgres",
                "RDSS_INSTANCE_ID": f"loadtest-{k}",
                "RDSS_BOOTSTRAP_ADMIN_TOKEN": "false",
            }
            servers.append(stack.enter_context(start_server(env=instance_env, token=token)))
        yield servers


def create_admin_token(env: dict[str, str], python: str = sys.executable) -> str:
    """A fresh admin token in the database ``env`` names (``python -m app tokens create``)."""
    done = subprocess.run(
        [python, "-m", "app", "tokens", "create", "--role", "admin", "--label", "loadtest"],
        capture_output=True,
        text=True,
        env={**os.environ, **env},
        cwd=Path(__file__).resolve().parents[2],
        timeout=120,
        check=False,
    )
    lines = done.stdout.strip().splitlines()
    if done.returncode != 0 or not lines:
        raise TokenCreateError(f"creating the load test's admin token failed: {done.stderr.strip()[-2000:]}")
    return lines[-1].strip()


def log_tail(path: Path, lines: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError:
        return "(no log)"


def start_server(
    *,
    data_dir: Path | None = None,
    port: int | None = None,
    env: dict[str, str] | None = None,
    ready_timeout_s: float = 180.0,
    python: str = sys.executable,
    token: str | None = None,
) -> ServerProcess:
    """Start the service and wait until ``/readyz`` answers 200 and the admin token is written (or, given
    ``token``, only until it is ready: an instance of a database that has its admin token already)."""
    owns_dir = data_dir is None
    data_dir = Path(tempfile.mkdtemp(prefix="rdss-loadtest-")) if data_dir is None else data_dir
    data_dir.mkdir(parents=True, exist_ok=True)
    port = port or free_loopback_port()
    log_path = data_dir / "server.log"
    child_env = {
        **os.environ,
        "RDSS_DATA_DIR": str(data_dir),
        "RDSS_HOST": "127.0.0.1",
        "RDSS_PORT": str(port),
        "RDSS_LOG_LEVEL": "warning",
        **(env or {}),
    }
    with log_path.open("wb") as log:
        popen = subprocess.Popen(
            [python, "-m", "app", "serve", "--host", "127.0.0.1", "--port", str(port)],
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=child_env,
            cwd=Path(__file__).resolve().parents[2],
        )
    server = ServerProcess(
        f"http://127.0.0.1:{port}",
        popen.pid,
        token or "",
        data_dir,
        log_path,
        _popen=popen,
        _owns_dir=owns_dir,
    )
    try:
        written = _wait_ready(server, popen, ready_timeout_s, need_token=token is None)
        server.token = token or written
    except BaseException:
        server.stop()
        raise
    return server


def _wait_ready(
    server: ServerProcess, popen: subprocess.Popen[bytes], timeout_s: float, *, need_token: bool = True
) -> str:
    token_file = server.data_dir / "admin-token"
    deadline = time.monotonic() + timeout_s
    with httpx.Client(base_url=server.url, timeout=2.0) as http:
        while time.monotonic() < deadline:
            if popen.poll() is not None:
                raise ServerStartError(
                    f"the service exited with code {popen.returncode} while starting:\n{log_tail(server.log_path)}"
                )
            try:
                ready = http.get("/readyz").status_code == 200
            except httpx.TransportError:
                ready = False
            if ready and (token_file.exists() or not need_token) and _listens(popen.pid, server.url):
                return token_file.read_text().strip() if need_token else ""
            time.sleep(0.25)
    raise ServerStartError(f"the service was not ready after {timeout_s:.0f} s:\n{log_tail(server.log_path)}")


def _listens(pid: int, url: str) -> bool:
    """True if our child (not some other process) is the one listening on the URL's port: the child
    itself or, with `serve --workers N`, one of its workers (they share its socket)."""
    port = int(url.rsplit(":", 1)[1])
    listening = find_listening_pid(port)
    if listening in (pid, None):
        return True
    try:
        return listening in {p.pid for p in psutil.Process(pid).children(recursive=True)}
    except psutil.Error:
        return False


def find_listening_pid(port: int) -> int | None:
    """The pid listening on a loopback TCP port, if this user may see it. With `serve --workers N` the
    parent and its workers share the socket (psutil names one of them): the topmost of them, the parent."""
    try:
        connections = psutil.net_connections(kind="tcp")
    except (psutil.AccessDenied, OSError):
        return None
    found = next(
        (
            int(c.pid)
            for c in connections
            if c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port and c.pid
        ),
        None,
    )
    while found is not None:
        try:
            parent = psutil.Process(found).parent()
            if parent is None or not _listens_on(parent, port):
                return found
            found = parent.pid
        except psutil.Error:
            return found
    return None


def _listens_on(proc: psutil.Process, port: int) -> bool:
    return any(
        c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port
        for c in proc.net_connections(kind="tcp")
    )

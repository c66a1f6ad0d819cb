"""kill -9 while a client streams: every acknowledged reading and the model version survive a restart.

Runs the real `python -m app serve` (migrations, uvicorn) in a subprocess and SIGKILLs it mid-stream."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import httpx
import pytest

pytestmark = pytest.mark.both_backends  # SQLite and PostgreSQL (tests/conftest.py)

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def start_server(
    data_dir: Path, port: int, log: Path, database_url: str | None = None
) -> subprocess.Popen[bytes]:
    env = {
        **os.environ,
        **({"RDSS_DATABASE_URL": database_url} if database_url else {}),
        "RDSS_DATA_DIR": str(data_dir),
        "RDSS_PORT": str(port),
        "RDSS_COMPUTE_WORKERS": "1",
        "RDSS_LOG_LEVEL": "warning",
        "RDSS_SOLVE_TIMEOUT_S": "60",
    }
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app", "serve"], cwd=REPO, env=env, stdout=out, stderr=out
        )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"server exited early:\n{log.read_text()}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise AssertionError(f"server did not become ready:\n{log.read_text()}")


def stop_server(proc: subprocess.Popen[bytes]) -> None:
    """SIGTERM (a graceful shutdown), SIGKILL after 30 s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=30)


def test_sigkill_mid_stream_loses_no_acknowledged_reading(tmp_path: Path, database_url: str | None) -> None:
    data_dir, port, log = tmp_path / "var", free_port(), tmp_path / "server.log"
    base = f"http://127.0.0.1:{port}"
    proc = start_server(data_dir, port, log, database_url)
    try:
        admin = {"Authorization": f"Bearer {(data_dir / 'admin-token').read_text().strip()}"}
        session = httpx.post(
            f"{base}/v1/sessions",
            json={"patient_label": "kill -9", "weight_kg": 40},
            headers=admin,
            timeout=30,
        ).json()
        url = f"{base}/v1/sessions/{session['id']}/readings"
        acknowledged: list[int] = []
        stop = threading.Event()

        def stream() -> None:
            seq = 0
            with httpx.Client(timeout=30) as http:
                while not stop.is_set():
                    now = datetime.now(UTC).isoformat()
                    body = {
                        "readings": [
                            {
                                "seq": seq,
                                "time": now,
                                "map_mmhg": 70.0 + seq % 5,
                                "delivered_rate_ml_min": 0.0,
                            }
                        ]
                    }
                    try:
                        if http.post(url, json=body, headers=admin).status_code == 200:
                            acknowledged.append(seq)
                    except httpx.HTTPError:
                        return  # the server died under us: this reading was never acknowledged
                    seq += 1

        client = threading.Thread(target=stream)
        client.start()
        deadline = time.monotonic() + 60
        while len(acknowledged) < 30 and time.monotonic() < deadline:  # past the warm-up: solves in flight
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)
        stop.set()
        client.join(timeout=60)
        assert len(acknowledged) >= 30
    finally:
        if proc.poll() is None:
            proc.kill()

    proc = start_server(data_dir, port, log, database_url)
    try:
        stored = httpx.get(f"{url}?limit=500", headers=admin, timeout=30).json()["items"]
        stored_seqs = [r["seq"] for r in stored]
        assert set(acknowledged) <= set(stored_seqs)
        assert stored_seqs == list(range(len(stored_seqs)))  # no holes, nothing half-written
        after = httpx.get(f"{base}/v1/sessions/{session['id']}", headers=admin, timeout=30).json()
        assert after["model_version"] == session["model_version"] and after["status"] == "open"
        assert after["last_seq"] == stored_seqs[-1]
    finally:
        stop_server(proc)

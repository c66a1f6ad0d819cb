"""Reliability suite (marker ``reliability``, not in the default run): ``pytest -m reliability``.

1. Repeated SIGKILL: the real ``python -m app serve`` is killed with SIGKILL 20 times while two sessions
   stream (one over HTTP, one over the WebSocket), 1000 readings in all; after each restart the clients
   resume after the stored last_seq. Required: no acknowledged reading lost, no duplicate, no hole, and
   ``PRAGMA integrity_check`` = ok.
2. Soak: 200 simulated patients (clients.loadtest) for RDSS_SOAK_S seconds (default 1200 = 20 min);
   prints the server's RSS growth and the error counts; requires 0 errors and no lost readings.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import threading
import time
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import httpx
import psutil
import pytest
from websockets.sync.client import connect as ws_connect

from tests.test_durability import free_port, start_server

pytestmark = pytest.mark.reliability

CYCLES = int(os.environ.get("RDSS_KILL_CYCLES", "20"))
READINGS = int(os.environ.get("RDSS_KILL_READINGS", "1000"))  # over both sessions
SOAK_S = float(os.environ.get("RDSS_SOAK_S", "1200"))
SOAK_PATIENTS = int(os.environ.get("RDSS_SOAK_PATIENTS", "200"))


def _reading(seq: int) -> dict[str, Any]:
    return {
        "seq": seq,
        "time": datetime.now(UTC).isoformat(),
        "map_mmhg": 65.0 + (seq * 7) % 11,
        "delivered_rate_ml_min": 0.0,
    }


class Stream:
    """One session's client: streams until told to stop or the server dies; records every ack."""

    def __init__(self, base: str, session_id: str, token: str, transport: str, target: int) -> None:
        self.base, self.session_id, self.token = base, session_id, token
        self.transport, self.target = transport, target
        self.acked: list[int] = []
        self.stop = threading.Event()

    def resume_from(self, admin: dict[str, str]) -> int:
        row = httpx.get(f"{self.base}/v1/sessions/{self.session_id}", headers=admin, timeout=30).json()
        return -1 if row["last_seq"] is None else int(row["last_seq"])

    def run(self, start_seq: int) -> None:
        """Send from start_seq on until the server is killed (or the session's share is sent)."""
        try:
            if self.transport == "http":
                self._http(start_seq)
            else:
                self._ws(start_seq)
        except Exception:
            return  # the server was killed under us: whatever was in flight was never acknowledged

    def _http(self, seq: int) -> None:
        url = f"{self.base}/v1/sessions/{self.session_id}/readings"
        headers = {"Authorization": f"Bearer {self.token}"}
        with httpx.Client(timeout=30) as http:
            while not self.stop.is_set() and seq < self.target:
                r = http.post(url, json={"readings": [_reading(seq)]}, headers=headers)
                if r.status_code != 200:
                    raise AssertionError(f"{r.status_code} {r.text}")
                self.acked.append(seq)
                seq += 1

    def _ws(self, seq: int) -> None:
        url = self.base.replace("http://", "ws://") + f"/v1/sessions/{self.session_id}/stream"
        with ws_connect(url, open_timeout=30) as ws:
            ws.send(json.dumps({"type": "auth", "token": self.token, "since_seq": None}))
            assert json.loads(ws.recv(timeout=30))["type"] == "ready"
            while not self.stop.is_set() and seq < self.target:
                ws.send(json.dumps({"type": "reading", **_reading(seq)}))
                while True:
                    frame = json.loads(ws.recv(timeout=30))
                    if frame["type"] == "ack" and frame["seq"] == seq:
                        break
                    if frame["type"] == "error":
                        raise AssertionError(frame)
                self.acked.append(seq)
                seq += 1


def _all_seqs(base: str, session_id: str, admin: dict[str, str]) -> list[int]:
    seqs: list[int] = []
    since = -1
    while True:
        page = httpx.get(
            f"{base}/v1/sessions/{session_id}/readings",
            params={"since_seq": since, "limit": 500},
            headers=admin,
            timeout=30,
        ).json()
        seqs += [r["seq"] for r in page["items"]]
        if page["next_since_seq"] is None:
            return seqs
        since = page["next_since_seq"]


@pytest.mark.timeout(3600)
def test_repeated_sigkill_loses_and_duplicates_nothing(tmp_path: Path) -> None:
    data_dir, port, log = tmp_path / "var", free_port(), tmp_path / "server.log"
    base = f"http://127.0.0.1:{port}"
    per_session = READINGS // 2
    per_cycle = max(1, per_session // CYCLES)
    proc = start_server(data_dir, port, log)
    admin = {"Authorization": f"Bearer {(data_dir / 'admin-token').read_text().strip()}"}
    token = admin["Authorization"].split()[1]
    ids = [
        httpx.post(
            f"{base}/v1/sessions",
            json={"patient_label": f"kill {t}", "weight_kg": 40},
            headers=admin,
            timeout=30,
        ).json()["id"]
        for t in ("http", "ws")
    ]
    streams = [
        Stream(base, ids[0], token, "http", per_session),
        Stream(base, ids[1], token, "ws", per_session),
    ]
    started = time.monotonic()
    try:
        for cycle in range(CYCLES):
            if cycle:
                proc = start_server(data_dir, port, log)
            goals = []
            threads = []
            for s in streams:
                s.stop.clear()
                start = s.resume_from(admin) + 1
                goals.append(len(s.acked) + min(per_cycle, max(0, per_session - start)))
                threads.append(threading.Thread(target=s.run, args=(start,)))
            for t in threads:
                t.start()
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and any(
                len(s.acked) < goal for s, goal in zip(streams, goals, strict=True)
            ):
                time.sleep(0.01)
            # Kill with readings in flight (the streams keep sending until the process is gone).
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=30)
            for s in streams:
                s.stop.set()
            for t in threads:
                t.join(timeout=60)
            assert all(len(s.acked) >= goal for s, goal in zip(streams, goals, strict=True)), cycle
        # After the last kill: resume once more and let both streams finish their share undisturbed.
        proc = start_server(data_dir, port, log)
        for s in streams:
            s.stop.clear()
            s.run(s.resume_from(admin) + 1)
        stored = {sid: _all_seqs(base, sid, admin) for sid in ids}
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            proc.wait(timeout=30)
    acked = sum(len(s.acked) for s in streams)
    lost = sum(len(set(s.acked) - set(stored[s.session_id])) for s in streams)
    duplicates = sum(len(seqs) - len(set(seqs)) for seqs in stored.values())
    duplicate_acks = sum(len(s.acked) - len(set(s.acked)) for s in streams)
    with sqlite3.connect(data_dir / "rdss.db") as db:
        integrity = db.execute("PRAGMA integrity_check").fetchone()[0]
        db_dups = db.execute(
            "SELECT COUNT(*) FROM (SELECT session_id, seq FROM readings GROUP BY 1, 2 HAVING COUNT(*) > 1)"
        ).fetchone()[0]
    print(
        f"\nSIGKILL cycles: {CYCLES}; acknowledged readings: {acked} (http {len(streams[0].acked)}, "
        f"ws {len(streams[1].acked)}); stored: {sum(len(v) for v in stored.values())}; lost: {lost}; "
        f"duplicates: {duplicates + db_dups}; integrity_check: {integrity}; "
        f"wall {time.monotonic() - started:.0f} s"
    )
    # Every reading was streamed and stored; a reading committed just before a kill may have lost its
    # ack (the client then resumes after the stored last_seq): stored, never acknowledged, not lost.
    assert sum(len(v) for v in stored.values()) == 2 * per_session
    assert lost == 0 and duplicates == 0 and db_dups == 0 and duplicate_acks == 0
    for seqs in stored.values():
        assert seqs == list(range(len(seqs)))  # no holes, nothing half-written
    assert integrity == "ok"


@pytest.mark.timeout(int(SOAK_S) + 1800)
def test_soak_200_patients(tmp_path: Path) -> None:
    from clients.loadtest.cli import _run
    from clients.loadtest.server import start_server as start_loadtest_server
    from clients.simulated_patient.driver import DriveConfig
    from clients.simulated_patient.patients import make_patients

    readings_per_patient = int(SOAK_S / 6.0) + 1
    config = DriveConfig(
        duration_min=30.0 + readings_per_patient * 0.1,
        start_min=30.0,
        accelerate=1.0,
        transport="http",
        controller="srbf",
        mode="closed_loop",
        record_infusions=False,
    )
    sims = make_patients(SOAK_PATIENTS, kind="cohort", scenarios=["1", "2", "3", "4"], seed=0)
    with start_loadtest_server(data_dir=tmp_path / "var") as server:
        proc = psutil.Process(server.pid)
        rss: list[tuple[float, float]] = []
        done = threading.Event()

        def sample() -> None:
            while not done.wait(5.0):
                rss.append((time.monotonic(), proc.memory_info().rss / 2**20))

        sampler = threading.Thread(target=sample, daemon=True)
        sampler.start()
        result = _run(
            sims,
            config,
            server.url,
            server.token,
            server.pid,
            SOAK_S,
            started_server=True,
            max_connections=100,
        )
        done.set()
        sampler.join(timeout=10)
        admin = {"Authorization": f"Bearer {server.token}"}
        stored = 0
        offset = 0
        while True:
            page = httpx.get(
                f"{server.url}/v1/sessions",
                params={"limit": 500, "offset": offset},
                headers=admin,
                timeout=60,
            ).json()
            stored += sum(s["readings_count"] for s in page["items"])
            offset += len(page["items"])
            if offset >= page["total"]:
                break
    # RSS growth over the timed phase: the first sample after the sessions were opened vs. the last.
    live = [mb for _, mb in rss[len(rss) // 10 :]] or [0.0]
    growth = live[-1] - live[0]
    print(
        f"\nsoak: {SOAK_PATIENTS} patients for {result['duration_s']} s; readings answered "
        f"{result['readings_answered']} ({result['throughput_readings_per_s']}/s), recommendations "
        f"{result['recommendations']}; errors {result['errors']} {result['errors_by_kind']}; missed ticks "
        f"{result['missed_readings']}; p99 {result['latency_ms']['p99_ms']} ms; server RSS "
        f"{live[0]:.0f} -> {live[-1]:.0f} MB (growth {growth:+.1f} MB, max {max(live):.0f} MB); stored "
        f"readings {stored}"
    )
    assert result["errors"] == 0, result["errors_by_kind"]
    assert stored >= result["readings_answered"]  # every answered reading is stored (none lost)

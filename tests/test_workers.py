"""`python -m app serve --workers 2` on the embedded SQLite default: one port, two worker processes.

One real server (temp data dir, nothing else running) for the module. Readings of one session go over
HTTP on a fresh connection each, so both workers take some (checked in the request log, which names the
process that answered); a WebSocket subscriber is on one of the two. Checked: no acknowledged reading
lost, none stored twice, seqs in order, every reading's recommendation stored and pushed to the
subscriber once and in order whichever worker computed it; an unacknowledged urgent alarm escalated once
per interval (one watchdog per database), each escalation frame reaching the subscriber once; the
workers go down with a SIGKILLed parent.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import httpx
import psutil
import pytest
from sqlalchemy import create_engine, select
from sqlalchemy.engine import Engine
from sqlalchemy.pool import NullPool
from websockets.sync.client import ClientConnection, connect

from app.db.tables import AlarmRow, AuditRow, ReadingRow, RecommendationRow
from clients.loadtest.server import find_listening_pid
from tests.conftest import T0, iso, wait_until
from tests.test_durability import REPO, free_port, stop_server

WORKERS = 2
WARM_UP = 20  # readings until the encoder window is full (the first recommendation at seq 19)
READINGS = 60
READINGS_CAP = 240  # more readings if one worker happened to take every connection so far
ESCALATE_AFTER_MIN = 0.05  # 3 s


@dataclass
class Server:
    proc: subprocess.Popen[bytes]
    base: str
    log: Path
    data_dir: Path
    token: str
    engine: Engine

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def workers(self) -> list[psutil.Process]:
        return [p for p in psutil.Process(self.proc.pid).children() if "spawn_main" in " ".join(p.cmdline())]

    def watchdog_owner(self) -> int | None:
        """The pid that took the watchdog lease (it logs that once, when it takes it); None before."""
        owners = [
            ln for ln in self.log.read_text().splitlines() if "runs the watchdog of this database" in ln
        ]
        assert len(owners) <= 1, owners  # one owner, kept: no hand-over while both workers live
        return int(json.loads(owners[0])["event"].split()[0].rsplit("/", 1)[1]) if owners else None

    def pid_of(self, request_id: str) -> int:
        """The worker that answered a request (its request event; logged as the response goes out)."""
        pids = wait_until(
            lambda: [int(e["pid"]) for e in self.request_events() if e.get("request_id") == request_id]
        )
        assert len(pids) == 1, (request_id, pids)
        return pids[0]

    def request_events(self) -> list[dict[str, Any]]:
        events = []
        for line in self.log.read_text().splitlines():
            try:
                event = json.loads(line)
            except ValueError:
                continue
            if isinstance(event, dict) and event.get("event") == "request":
                events.append(event)
        return events


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    tmp = tmp_path_factory.mktemp("workers")
    data_dir, port, log = tmp / "var", free_port(), tmp / "server.log"
    env = {
        **os.environ,
        "RDSS_DATA_DIR": str(data_dir),
        "RDSS_PORT": str(port),
        "RDSS_COMPUTE_WORKERS": "1",
        "RDSS_LOG_LEVEL": "info",  # the request events name the worker's pid
        "RDSS_SOLVE_TIMEOUT_S": "60",
        "RDSS_WATCHDOG_PERIOD_S": "0.2",
    }
    env.pop("RDSS_DATABASE_URL", None)  # the embedded SQLite default
    env.pop("RDSS_WORKERS", None)
    with log.open("ab") as out:
        proc = subprocess.Popen(
            [sys.executable, "-m", "app", "serve", "--workers", str(WORKERS)],
            cwd=REPO,
            env=env,
            stdout=out,
            stderr=out,
        )
    base = f"http://127.0.0.1:{port}"
    engine = create_engine(f"sqlite:///{data_dir / 'rdss.db'}", poolclass=NullPool)
    try:
        assert wait_until(lambda: _ready(proc, base, log), timeout_s=150, interval_s=0.3), log.read_text()
        # both workers up (each logs its start), not only the first to bind
        assert wait_until(lambda: log.read_text().count('"worker ') >= WORKERS, timeout_s=60), log.read_text()
        token = (data_dir / "admin-token").read_text().strip()
        yield Server(proc, base, log, data_dir, token, engine)
    finally:
        engine.dispose()
        stop_server(proc)


def _ready(proc: subprocess.Popen[bytes], base: str, log: Path) -> bool:
    if proc.poll() is not None:
        raise AssertionError(f"server exited early:\n{log.read_text()}")
    try:
        return httpx.get(f"{base}/readyz", timeout=1).status_code == 200
    except httpx.HTTPError:
        return False


@dataclass
class Subscriber:
    """A WebSocket on the session's stream, collecting every frame in a thread."""

    ws: ClientConnection
    frames: list[dict[str, Any]] = field(default_factory=list)
    thread: threading.Thread | None = None

    def run(self) -> None:
        try:
            for message in self.ws:
                self.frames.append(json.loads(message))
        except Exception:  # closed by the test
            return

    def of_type(self, kind: str) -> list[dict[str, Any]]:
        return [f for f in list(self.frames) if f["type"] == kind]


def subscribe(server: Server, session_id: str) -> Subscriber:
    url = server.base.replace("http://", "ws://") + f"/v1/sessions/{session_id}/stream"
    ws = connect(url, open_timeout=20)
    ws.send(json.dumps({"type": "auth", "token": server.token, "since_seq": None}))
    ready = json.loads(ws.recv(timeout=20))
    assert ready["type"] == "ready", ready
    sub = Subscriber(ws)
    sub.thread = threading.Thread(target=sub.run, daemon=True)
    sub.thread.start()
    return sub


def worker_of(server: Server, sub: Subscriber) -> int:
    """The worker process holding this WebSocket's TCP connection (its peer port is ours)."""
    port = sub.ws.socket.getsockname()[1]
    for proc in server.workers():
        if any(c.raddr and c.raddr[1] == port for c in proc.net_connections(kind="tcp")):
            return int(proc.pid)
    raise AssertionError(f"no worker holds the connection from port {port}")


def new_session(server: Server, **body: Any) -> str:
    response = httpx.post(
        f"{server.base}/v1/sessions",
        json={"patient_label": "workers bed", "weight_kg": 40.0, **body},
        headers=server.headers,
        timeout=30,
    )
    assert response.status_code == 201, response.text
    return str(response.json()["id"])


def post_reading(server: Server, session_id: str, seq: int, map_mmhg: float) -> tuple[dict[str, Any], str]:
    """One reading on a fresh connection (so the kernel hands it to either worker); a refused or broken
    connection is retried with the same seq (a stored one answers as a duplicate)."""
    body = {
        "readings": [
            {
                "seq": seq,
                "time": iso(T0 + timedelta(seconds=6 * seq)),
                "map_mmhg": map_mmhg,
                "delivered_rate_ml_min": 0.0,
            }
        ]
    }
    for _ in range(5):
        try:
            response = httpx.post(
                f"{server.base}/v1/sessions/{session_id}/readings",
                json=body,
                headers=server.headers,
                timeout=60,
            )
        except httpx.TransportError:
            time.sleep(0.2)
            continue
        assert response.status_code == 200, response.text  # never a 409: the workers keep the order
        return dict(response.json()), response.headers["x-request-id"]
    raise AssertionError(f"reading {seq} was never acknowledged")


def reading_pids(server: Server, session_id: str) -> set[int]:
    return {
        int(e["pid"])
        for e in server.request_events()
        if e.get("route") == "/v1/sessions/{session_id}/readings" and e.get("session_id") == session_id
    }


def test_readings_across_workers_stored_once_in_order_and_every_frame_reaches_the_socket(
    server: Server,
) -> None:
    sid = new_session(server, safety={"clock": "readings"})
    sub = subscribe(server, sid)
    ws_pid = worker_of(server, sub)
    acked: dict[int, dict[str, Any]] = {}
    request_ids: dict[int, str] = {}
    seq = 0
    while seq < READINGS or (len(reading_pids(server, sid)) < WORKERS and seq < READINGS_CAP):
        acked[seq], request_ids[seq] = post_reading(server, sid, seq, 70.0 + 0.5 * (seq % 5))
        if acked[seq]["recommendation"] is not None:
            # pushed to the socket before the next reading, whichever worker computed it (no gap fill:
            # that would only bring it with a later recommendation of the socket's own worker)
            assert wait_until(lambda s=seq: any(f["seq"] == s for f in sub.of_type("recommendation")), 10), (
                seq
            )
        seq += 1
    pids = {s: server.pid_of(r) for s, r in request_ids.items()}
    assert len(set(pids.values())) >= WORKERS, f"all {seq} readings went to one worker: {pids}"
    assert any(p != ws_pid for s, p in pids.items() if s >= WARM_UP - 1), "no frame crossed the workers"

    with server.engine.connect() as conn:
        stored = [int(s) for s in conn.scalars(select(ReadingRow.seq).where(ReadingRow.session_id == sid))]
        recs = conn.execute(
            select(RecommendationRow.id, RecommendationRow.after_seq)
            .where(RecommendationRow.session_id == sid)
            .order_by(RecommendationRow.after_seq)
        ).all()
    assert sorted(stored) == list(range(seq)) and len(stored) == len(set(stored))  # none lost, none twice
    rec_seqs = [int(r.after_seq) for r in recs]
    assert rec_seqs == list(range(WARM_UP - 1, seq))  # every reading's recommendation once the window is full
    for s, answer in acked.items():  # each acknowledged answer is the stored recommendation of its reading
        if s >= WARM_UP - 1:
            assert answer["recommendation"]["id"] == next(r.id for r in recs if r.after_seq == s)
        else:
            assert answer["recommendation"] is None

    # The subscriber got every recommendation once, in seq order.
    time.sleep(0.5)  # a duplicate would arrive right behind
    got = sub.of_type("recommendation")
    assert [f["seq"] for f in got] == rec_seqs
    assert [f["recommendation"]["id"] for f in got] == [r.id for r in recs]
    sub.ws.close()


def test_an_unacknowledged_urgent_alarm_is_escalated_once_per_interval_across_workers(server: Server) -> None:
    sid = new_session(server, safety={"clock": "readings", "escalate_after_min": ESCALATE_AFTER_MIN})
    owner = wait_until(server.watchdog_owner)
    for _ in range(40):  # the kernel hands each connection to either worker: take one off the owner
        sub = subscribe(server, sid)
        if worker_of(server, sub) != owner:
            break
        sub.ws.close()
    else:
        raise AssertionError("every WebSocket landed on the watchdog's worker")
    seq = 0
    while seq < WARM_UP or (len(reading_pids(server, sid)) < WORKERS and seq < READINGS_CAP):
        post_reading(server, sid, seq, 50.0 + 0.3 * (seq % 3))  # below the 60 mmHg floor: urgent
        seq += 1
    assert len(reading_pids(server, sid)) >= WORKERS  # both workers hold the session in their cache

    def urgent() -> list[Any]:
        with server.engine.connect() as conn:
            return list(
                conn.execute(
                    select(AlarmRow.id, AlarmRow.created_at).where(
                        AlarmRow.session_id == sid, AlarmRow.level == "urgent"
                    )
                ).all()
            )

    alarms = wait_until(urgent)
    assert alarms, "no urgent alarm below the floor"
    interval_s = 60.0 * ESCALATE_AFTER_MIN

    def escalations() -> list[tuple[str, int]]:
        with server.engine.connect() as conn:
            rows = conn.scalars(
                select(AuditRow.details).where(
                    AuditRow.session_id == sid, AuditRow.action == "alarm.escalate"
                )
            )
            return [(str(d["alarm_id"]), int(d["escalation"])) for d in rows]

    # Two intervals and a bit: each urgent alarm escalated with count 1 and 2, each exactly once.
    time.sleep(2 * interval_s + 1.5)
    ack_all = [
        httpx.post(
            f"{server.base}/v1/alarms/{a.id}/ack", json={"by": "dr. w"}, headers=server.headers, timeout=30
        )
        for a in alarms
    ]
    assert all(r.status_code == 200 for r in ack_all), [r.text for r in ack_all]
    after_ack = escalations()
    for alarm in alarms:
        counts = [c for a, c in after_ack if a == alarm.id]
        assert counts == list(range(1, len(counts) + 1)) and len(counts) >= 2, (alarm.id, counts)
    time.sleep(interval_s + 1.0)
    assert escalations() == after_ack  # acknowledged: no further escalation by any worker

    # The subscriber saw each escalation once, whichever worker runs the watchdog.
    def pushed() -> list[tuple[str, int]]:
        return [
            (f["alarm"]["id"], f["escalation"]["count"]) for f in sub.of_type("alarm") if "escalation" in f
        ]

    assert wait_until(lambda: len(pushed()) >= len(after_ack), timeout_s=10), (pushed(), after_ack)
    assert sorted(pushed()) == sorted(after_ack)
    sub.ws.close()
    assert server.watchdog_owner() == owner  # one watchdog for the database, kept


def test_a_token_revoked_on_one_worker_is_refused_by_every_worker(server: Server) -> None:
    sid = new_session(server)
    made = httpx.post(
        f"{server.base}/v1/tokens",
        json={"role": "device", "label": "workers device", "session_id": sid},
        headers=server.headers,
        timeout=30,
    )
    assert made.status_code == 201, made.text
    device = {"Authorization": f"Bearer {made.json()['token']}"}
    url = f"{server.base}/v1/sessions/{sid}"

    def answered_by(status: int) -> set[int]:
        """Fresh connections until both workers answered ``status`` (each caches the token on a 200)."""
        pids: set[int] = set()
        for _ in range(READINGS_CAP):
            response = httpx.get(url, headers=device, timeout=30)
            assert response.status_code == status, response.text
            pids.add(server.pid_of(response.headers["x-request-id"]))
            if len(pids) >= WORKERS:
                break
        return pids

    assert len(answered_by(200)) >= WORKERS  # the token is in both workers' caches
    revoked = httpx.delete(f"{server.base}/v1/tokens/{made.json()['id']}", headers=server.headers, timeout=30)
    assert revoked.status_code == 204, revoked.text
    time.sleep(0.2)  # the sibling's signal is a datagram away
    assert len(answered_by(401)) >= WORKERS  # refused by the worker that revoked it and by the other


def test_the_load_test_finds_the_parent_and_counts_the_workers(server: Server) -> None:
    """`clients.loadtest` measures the service's CPU: the listener it finds is the parent, whose process
    tree (the workers) the resource monitor sums."""
    port = int(server.base.rsplit(":", 1)[1])
    assert find_listening_pid(port) == server.proc.pid


def test_every_worker_froze_its_startup_heap_and_times_its_collections(server: Server) -> None:
    """`serve` processes freeze their startup heap (app/runtime/heap.py): each worker's /metrics shows
    the full collection of the freeze in rdss_gc_pause_seconds."""
    seen: dict[int, float] = {}
    for _ in range(READINGS_CAP):
        response = httpx.get(f"{server.base}/metrics", timeout=30)
        assert response.status_code == 200
        pid = server.pid_of(response.headers["x-request-id"])
        full = [
            line for line in response.text.splitlines()
            if line.startswith('rdss_gc_pause_seconds_count{generation="2"}')
        ]  # fmt: skip
        assert full, "no full-collection pauses measured"
        seen[pid] = float(full[0].split()[-1])
        if len(seen) >= WORKERS:
            break
    assert len(seen) >= WORKERS and all(count >= 1 for count in seen.values()), seen


def test_workers_go_down_with_a_sigkilled_parent(server: Server) -> None:
    """Last in the module: kill -9 of the parent leaves no worker serving the port (it is a crash, as
    with one process)."""
    workers = server.workers()
    assert len(workers) >= WORKERS, workers
    os.kill(server.proc.pid, signal.SIGKILL)
    server.proc.wait(timeout=10)

    _, alive = psutil.wait_procs(workers, timeout=10)
    assert not alive, alive
    with pytest.raises(httpx.TransportError):
        httpx.get(f"{server.base}/healthz", timeout=2)


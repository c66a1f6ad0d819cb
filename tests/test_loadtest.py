"""The load test: loopback-only, bounded, statistics; one real (slow) run against its own service."""

from __future__ import annotations

import asyncio
import contextlib
import importlib.util
import json
import math
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
import pytest
from typer.testing import CliRunner

from clients.loadtest.cli import _has_server_errors, app
from clients.loadtest.loopback import NotLoopbackError, free_loopback_port, require_loopback_url
from clients.loadtest.monitor import ResourceMonitor
from clients.loadtest.stats import LatencyRecorder, summarize_latencies


@pytest.mark.parametrize(
    "url", ["http://127.0.0.1:8000", "http://localhost:9/", "http://127.3.2.1:80", "https://[::1]:8443"]
)
def test_loopback_urls_are_accepted(url: str) -> None:
    assert require_loopback_url(url) == url.rstrip("/")


@pytest.mark.parametrize(
    "url",
    [
        "http://10.0.0.5:8000",
        "http://example.org",
        "http://0.0.0.0:8000",
        "http://[2001:db8::1]:80",
        "ftp://127.0.0.1",
    ],
)
def test_other_urls_are_refused(url: str) -> None:
    with pytest.raises(NotLoopbackError):
        require_loopback_url(url)


def test_free_port_is_bindable() -> None:
    port = free_loopback_port()
    assert 1024 <= port <= 65535


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--url", "http://192.168.1.10:8000", "--token", "t"], "only runs against loopback"),
        (["--patients", "0"], "--patients must be in 1..2000"),
        (["--patients", "5000"], "--patients must be in 1..2000"),
        (["--duration", "100000"], "--duration must be in 1..3600"),
        (["--url", "http://127.0.0.1:1"], "--url needs --token"),
        (["--scenarios", "9"], "unknown scenario"),
        (["--accelerate", "-1"], "--accelerate must be a positive number"),
        (["--duration", "10", "--ramp", "20"], "--ramp must be in 0..--duration (10) s"),
        (["--prime-readings", "0"], "--prime-readings must be in 1..600"),
    ],
)
def test_bad_options_fail_cleanly_before_any_load(args: list[str], message: str) -> None:
    result = CliRunner().invoke(app, [*args, "--patient-kind", "cohort"])
    assert result.exit_code == 2
    assert message in result.output
    assert "Traceback" not in result.output


def test_server_errors_are_recognised_by_status_whatever_the_step() -> None:
    assert _has_server_errors({"500:internal_error": 1})
    assert _has_server_errors({"prime:503:not_ready": 2})
    assert not _has_server_errors(
        {"409:seq_conflict": 1, "RequestTimeout": 3, "infusion:422:validation_error": 1}
    )


def test_latency_summary_percentiles() -> None:
    summary = summarize_latencies([float(v) for v in range(1, 101)])
    assert (summary.n, summary.p50_ms, summary.p95_ms, summary.p99_ms, summary.max_ms) == (
        100,
        50.5,
        95.05,
        99.01,
        100.0,
    )
    assert summarize_latencies([]).n == 0


def test_latency_by_window_splits_the_answers_by_when_they_came() -> None:
    from clients.loadtest.stats import latency_by_window

    at = [100.0 + t for t in (1.0, 2.0, 31.0, 32.0, 33.0, 95.0)]
    windows = latency_by_window(at, [10.0, 30.0, 5.0, 5.0, 5.0, 700.0], 100.0, 30.0)
    assert [(w["from_s"], w["n"]) for w in windows] == [(0.0, 2), (30.0, 3), (90.0, 1)]
    assert windows[0]["p50_ms"] == 20.0 and windows[2]["p99_ms"] == 700.0
    assert latency_by_window([], [], 0.0, 30.0) == []


def test_recorder_counts_answers_and_errors_by_kind() -> None:
    recorder = LatencyRecorder()
    recorder.record(12.0, got_recommendation=True)
    recorder.record(8.0, got_recommendation=False)
    recorder.record_error("409:seq_conflict")
    recorder.record_error("409:seq_conflict")
    recorder.record_error("RequestTimeout")
    assert (recorder.n_ok, recorder.recommendations, recorder.warming_up) == (2, 1, 1)
    assert recorder.errors == {"409:seq_conflict": 2, "RequestTimeout": 1} and recorder.n_errors == 3


def test_resource_monitor_reads_a_live_process() -> None:
    monitor = ResourceMonitor(os.getpid(), period_s=0.05)
    monitor.start()
    sum(i * i for i in range(300_000))  # some CPU to see
    time.sleep(0.3)
    monitor.stop()
    report = monitor.report()
    assert report["server"]["pid"] == os.getpid() and report["server"]["rss_mb_max"] > 10
    assert report["cores"] >= 1 and report["cpu_unit"] == "percent of one core"


def test_resource_monitor_counts_the_workers_of_a_server() -> None:
    """`serve --workers N`: the parent supervises, its children do the work; their CPU is the service's."""
    busy = "import time\nend = time.monotonic() + 20\nwhile time.monotonic() < end: pass"
    parent = subprocess.Popen(
        [sys.executable, "-c", f"import subprocess, sys; subprocess.run([sys.executable, '-c', {busy!r}])"]
    )
    try:
        time.sleep(0.5)  # the child is running
        monitor = ResourceMonitor(parent.pid, period_s=0.2)
        monitor.start()
        time.sleep(1.5)
        monitor.stop()
        report = monitor.report()
    finally:
        for child in psutil.Process(parent.pid).children(recursive=True):
            child.kill()
        parent.kill()
        parent.wait()
    assert report["server"]["cpu_pct_mean"] > 20, report  # the idle parent alone is ~0


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["http", "ws"])
def test_a_real_bounded_run_reports_and_stops_by_itself(transport: str) -> None:
    """20 patients at 3x speed for 20 s against a service the load test starts and stops itself."""
    out = subprocess.run(
        [sys.executable, "-m", "clients.loadtest", "--patients", "20", "--duration", "20", "--accelerate", "3",
         "--transport", transport, "--ramp", "4", "--json"],
        capture_output=True, text=True, timeout=400, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    result = json.loads(out.stdout)
    assert result["patients"] == 20 and result["transport"] == transport
    assert result["errors"] == 0, result["errors_by_kind"]
    # Primed windows: answers advise, except where the service went back into warm-up (a reading it
    # flagged and kept from the model, or a gap left by an answer slower than the cadence on this
    # shared machine), so only most of them are required to advise.
    assert result["readings_answered"] >= 60
    assert result["recommendations"] >= 0.5 * result["readings_answered"]
    assert result["latency_ms"]["p50_ms"] <= result["latency_ms"]["p99_ms"] <= result["latency_ms"]["max_ms"]
    assert result["resources"]["server"]["rss_mb_max"] > 50
    assert 15.0 <= result["duration_s"] <= 30.0


# --------------------------------------------------------------------------------------------------
# The lean generator (issue 14 item 6): vectorised patients, wire, CPU share, real short runs
# --------------------------------------------------------------------------------------------------


def test_vectorised_cohort_step_equals_the_scalar_patient() -> None:
    """Random subsets of 12 patients (4 scenarios) step together for 600 intervals at random rates: the
    batch gives the scalar model's measured and true MAP to 1e-9 mmHg (same noise streams)."""
    from clients.loadtest.patient_batch import CohortBatch, ScalarBatch
    from clients.simulated_patient.patients import make_patients

    sims = make_patients(12, kind="cohort", scenarios=["1", "2", "3", "4"], seed=3)
    vector = CohortBatch([s.patient for s in sims])
    scalar = ScalarBatch([s.patient for s in sims])
    np.testing.assert_allclose(vector.reset(), scalar.reset(), rtol=0, atol=1e-9)
    everyone = np.arange(12)
    for _ in range(250):  # the hemorrhage phase, every patient at once, no infusion
        np.testing.assert_allclose(vector.step(everyone, np.zeros(12)), scalar.step(everyone, np.zeros(12)),
                                   rtol=0, atol=1e-9)  # fmt: skip
    assert float(np.min(vector.map_hem)) < 70.0  # the bleeds did act
    rng = np.random.default_rng(0)
    for _ in range(400):  # then random subsets at random rates (past the 128-step noise block: refills)
        idx = np.sort(rng.choice(12, size=int(rng.integers(1, 13)), replace=False))
        rates = rng.uniform(0.0, 100.0, idx.size)
        np.testing.assert_allclose(vector.step(idx, rates), scalar.step(idx, rates), rtol=0, atol=1e-9)
        np.testing.assert_allclose(vector.map_true_mmhg(idx), scalar.map_true_mmhg(idx), rtol=0, atol=1e-9)
    assert vector.k.tolist() == [s.patient._k for s in sims]
    with pytest.raises(ValueError, match="finite"):
        vector.step(np.arange(2), np.array([1.0, math.nan]))


def test_make_batch_falls_back_to_scalar_for_other_kinds() -> None:
    from clients.loadtest.patient_batch import CohortBatch, ScalarBatch, make_batch
    from clients.simulated_patient.patients import make_patients

    cohort = make_patients(2, kind="cohort", scenarios=["1"], seed=0)
    assert isinstance(make_batch([s.patient for s in cohort]), CohortBatch)

    class Other:
        scenario = cohort[0].patient.scenario

    assert isinstance(make_batch([cohort[0].patient, Other()]), ScalarBatch)


def test_reading_json_is_the_wire_format_and_refuses_non_finite_values() -> None:
    from clients.loadtest.generator import reading_json

    data = json.loads(reading_json(301, 1_800_000_000.25, 61.234567890123, 25.0))
    assert data == {"seq": 301, "time": "2027-01-15T08:00:00.250000Z", "map_mmhg": 61.234567890123,
                    "delivered_rate_ml_min": 25.0}  # fmt: skip
    with pytest.raises(ValueError, match="not finite"):
        reading_json(1, 0.0, math.inf, 0.0)


def test_canned_answers_are_valid_answers_for_the_bedside_client() -> None:
    """The fake service replays real answers: the full client models accept them (so "before" runs of
    the old, model-validating generator against it measure the real parsing cost)."""
    from clients.bedside.types import IngestResult, Session

    FakeService = _fake_service_module().FakeService
    from clients.stream import frames

    fake = FakeService()
    result = IngestResult.from_json(fake.ingest("ses_x", [{"seq": 7, "time": "2026-12-17T10:00:00Z"}]))
    assert result.last_seq == 7 and result.recommendation is not None
    assert result.recommendation.after_seq == 7 and result.recommendation.session_id == "ses_x"
    assert Session.from_json(fake._session()).id.startswith("ses_fake")
    assert isinstance(frames.parse_frame(fake.canned["ws_recommendation"]), frames.RecommendationFrame)


async def _serve_then_drop(reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
    """Answers the first request of a connection, then closes on the second without answering."""
    served = 0
    while True:
        head = await reader.readuntil(b"\r\n\r\n")
        length = int(head.lower().split(b"content-length:")[1].split(b"\r\n")[0])
        await reader.readexactly(length)
        if served == 1:
            writer.close()
            return
        body = b'{"ok": true}'
        writer.write(b"HTTP/1.1 200 OK\r\ncontent-length: %d\r\n\r\n%s" % (len(body), body))
        served += 1


def test_http_pool_reuses_connections_and_retries_one_the_server_closed() -> None:
    from clients.loadtest.http_pool import HttpPool

    async def scenario() -> tuple[list[tuple[int, bytes, str | None]], int]:
        server = await asyncio.start_server(_serve_then_drop, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        pool = HttpPool("127.0.0.1", port, "t", max_connections=2)
        answers: list[tuple[int, bytes, str | None]] = []
        for _ in range(3):
            done = asyncio.get_running_loop().create_future()
            pool.request("POST", "/x", b"{}", lambda s, b, e, f=done: f.set_result((s, b, e)))
            answers.append(await asyncio.wait_for(done, 5))
        opened = pool.connections_opened
        pool.close()
        server.close()
        return answers, opened

    answers, opened = asyncio.run(scenario())
    # 1st on connection A; 2nd reuses A, which drops it -> retried on B; 3rd reuses B, dropped -> C
    assert answers == [(200, b'{"ok": true}', None)] * 3
    assert opened == 3


def test_http_pool_reports_a_refused_connection() -> None:
    from clients.loadtest.http_pool import HttpPool

    async def scenario() -> tuple[int, bytes, str | None]:
        pool = HttpPool("127.0.0.1", free_loopback_port(), "t")
        done = asyncio.get_running_loop().create_future()
        pool.request("GET", "/", b"", lambda s, b, e: done.set_result((s, b, e)))
        return await asyncio.wait_for(done, 5)

    status, _, error = asyncio.run(scenario())
    assert status == 0 and error == "ConnectionRefusedError"


FAKE_SERVICE = Path(__file__).resolve().parents[1] / "benchmarks" / "fake_service.py"


def _fake_service_module() -> Any:
    """benchmarks/fake_service.py (a script, not a package: clients never import the web layer)."""
    spec = importlib.util.spec_from_file_location("fake_service", FAKE_SERVICE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def fake_service() -> Iterator[str]:
    with _started_fake_service() as url:
        yield url


@contextlib.contextmanager
def _started_fake_service() -> Iterator[str]:
    port = free_loopback_port()
    proc = subprocess.Popen(
        [sys.executable, str(FAKE_SERVICE), "--port", str(port)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
    )  # fmt: skip
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                if httpx.get(f"{url}/readyz", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                time.sleep(0.2)
        yield url
    finally:
        proc.terminate()
        proc.wait(10)


def _loadtest(*args: str) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, "-m", "clients.loadtest", "--json", *args],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr[-2000:]
    result: dict[str, Any] = json.loads(out.stdout)
    return result


@pytest.mark.parametrize("transport", ["http", "ws"])
def test_against_the_fake_service_every_reading_is_answered_and_the_cpu_share_reported(
    fake_service: str, transport: str
) -> None:
    """30 patients, one reading each per second, 6 s: 5 live rounds of 30 (the first second primes)."""
    result = _loadtest("--url", fake_service, "--token", "x", "--patients", "30", "--duration", "6",
                       "--accelerate", "6", "--transport", transport, "--ramp", "0")  # fmt: skip
    assert result["errors"] == 0, result["errors_by_kind"]
    assert result["missed_readings"] == 0
    assert result["readings_answered"] == result["recommendations"] == 150
    gen = result["resources"]["generator"]
    assert gen["sessions_opened"] == 30 and gen["ticks"] == 30 * 6
    share = result["resources"]["generator_cpu_share_of_a_core"]
    assert share == result["generator_target"]["measured"]
    assert share == pytest.approx(gen["timed_phase"]["cpu_s"] / gen["timed_phase"]["wall_s"], abs=1e-3)
    assert 0.0 < share < 1.0 and 5.5 <= gen["timed_phase"]["wall_s"] <= 30.0


def test_each_patient_keeps_its_http_connection_with_affinity() -> None:
    """A bedside keeps its connection (and so its server worker): 30 patients on 5 connections."""
    with _started_fake_service() as url:  # its own: the counts are per service
        result = _loadtest("--url", url, "--token", "x", "--patients", "30", "--duration", "6", "--ramp", "0",
                           "--accelerate", "6", "--transport", "http", "--max-connections", "5")  # fmt: skip
        seen = httpx.get(f"{url}/fake/reading-connections", timeout=5).json()
    assert result["errors"] == 0 and result["readings_answered"] == 150
    assert result["http_connections"] == {"max": 5, "affinity": True}
    assert seen == {"sessions": 30, "max_per_session": 1}  # the priming batch and every live reading


def test_over_the_websocket_the_window_is_primed_on_the_stream_not_over_http() -> None:
    """The priming batch goes as one readings frame on the session's stream, so the worker holding the
    stream is the one that builds the runtime: no reading at all reaches the service over HTTP."""
    with _started_fake_service() as url:  # its own: the counts are per service
        result = _loadtest("--url", url, "--token", "x", "--patients", "10", "--duration", "3", "--ramp", "0",
                           "--accelerate", "6", "--transport", "ws")  # fmt: skip
        seen = httpx.get(f"{url}/fake/reading-connections", timeout=5).json()
    assert result["errors"] == 0 and result["missed_readings"] == 0
    assert result["readings_answered"] == result["recommendations"] == 20
    assert seen == {"sessions": 0, "max_per_session": 0}


def test_patients_are_split_over_several_instances_and_their_cpu_summed(fake_service: str) -> None:
    """--url a,b (two instances of one service): patient i goes to instance i % 2, every reading is
    answered, and the report carries both instances' CPU."""
    with _started_fake_service() as second:
        result = _loadtest("--url", f"{fake_service},{second}", "--token", "x", "--patients", "30",
                           "--duration", "6", "--accelerate", "6", "--ramp", "0")  # fmt: skip
    assert result["errors"] == 0 and result["missed_readings"] == 0
    assert result["readings_answered"] == result["recommendations"] == 150
    assert result["resources"]["generator"]["sessions_opened"] == 30
    assert result["url"] == f"{fake_service},{second}"
    assert len(result["resources"]["server"]["instances"]) == 2


@pytest.fixture(scope="module")
def real_service() -> Iterator[Any]:
    from clients.loadtest.server import start_server

    with start_server() as server:
        yield server


@pytest.mark.parametrize("transport", ["http", "ws"])
def test_a_short_real_run_with_5_patients(real_service: Any, transport: str) -> None:
    """5 patients at 3x speed (a reading every 2 s) for 8 s against the real service (shipped weights)."""
    result = _loadtest("--url", real_service.url, "--token", real_service.token,
                       "--server-pid", str(real_service.pid), "--patients", "5", "--duration", "8",
                       "--accelerate", "3", "--transport", transport, "--ramp", "0")  # fmt: skip
    summary = {k: result[k] for k in ("errors_by_kind", "readings_answered", "missed_readings", "latency_ms")}
    assert result["errors"] == 0, summary
    # 3 live rounds of 5 when the service keeps up; a slow first solve on a loaded machine costs a round
    assert result["readings_answered"] >= 5, summary
    assert result["recommendations"] >= 0.5 * result["readings_answered"]
    assert result["service_model_version"].startswith("uvae-ssm-")
    assert result["resources"]["server"]["cpu_pct_max"] > 0
    assert 0.0 < result["resources"]["generator_cpu_share_of_a_core"] < 1.0


class _SlowPrimeService:
    """A raw HTTP/1.1 service: sessions, and readings answered at once, except a batch (the priming
    window), answered after ``prime_delay_s``; it keeps every session's seqs in arrival order."""

    def __init__(self, prime_delay_s: float) -> None:
        self.prime_delay_s = prime_delay_s
        self.seqs: dict[str, list[int]] = {}
        self.primed_at: dict[str, float] = {}  # monotonic arrival of each session's priming batch

    async def handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                head = await reader.readuntil(b"\r\n\r\n")
                length = int(head.lower().split(b"content-length:")[1].split(b"\r\n")[0])
                payload = json.loads(await reader.readexactly(length))
                path = head.split(b" ")[1].decode()
                if path == "/v1/sessions":
                    status, answer = 201, {"id": f"ses_{len(self.seqs)}"}
                    self.seqs[answer["id"]] = []
                else:
                    sid, readings = path.split("/")[3], payload["readings"]
                    self.seqs[sid] += [r["seq"] for r in readings]
                    if len(readings) > 1:
                        self.primed_at[sid] = time.monotonic()
                        await asyncio.sleep(self.prime_delay_s)
                    rec = {"id": "rec", "rate_ml_min": 12.5}
                    status, answer = 200, {"status": "ok", "recommendation": rec}
                body = json.dumps(answer).encode()
                writer.write(b"HTTP/1.1 %d X\r\ncontent-length: %d\r\n\r\n%s" % (status, len(body), body))
        except (asyncio.IncompleteReadError, ConnectionError):
            writer.close()


def _drive_against(service: _SlowPrimeService, patients: int, **generator_options: Any) -> tuple[Any, Any, Any]:
    """3 s of readings every 0.5 s (12x the cadence, minute 30 on) from ``patients`` cohort patients
    against ``service`` on a loopback port: (the generator's result, the generator, its recorder)."""
    from clients.loadtest.generator import LoadGenerator
    from clients.simulated_patient.driver import DriveConfig
    from clients.simulated_patient.patients import make_patients

    recorder = LatencyRecorder()
    config = DriveConfig(duration_min=40.0, start_min=30.0, accelerate=12.0, transport="http",
                         mode="closed_loop", record_infusions=False)  # fmt: skip
    sims = make_patients(patients, kind="cohort", scenarios=["1", "2"], seed=0)

    async def scenario() -> Any:
        server = await asyncio.start_server(service.handle, "127.0.0.1", 0)
        port = server.sockets[0].getsockname()[1]
        generator = LoadGenerator(
            sims, config, base_url=f"http://127.0.0.1:{port}", token="t", recorder=recorder, **generator_options
        )
        try:
            return await generator.run(3.0), generator
        finally:
            server.close()

    result, generator = asyncio.run(scenario())
    return result, generator, recorder


def test_no_live_reading_overtakes_the_priming_window_and_a_late_answer_is_a_missed_reading() -> None:
    """Readings every 0.5 s; the priming batch is answered after 0.8 s: each patient misses its first
    live tick (the window is still in flight), sends every later one, and the service sees each
    session's seqs in order with the one missed seq left out."""
    service = _SlowPrimeService(prime_delay_s=0.8)
    result, generator, recorder = _drive_against(service, 3)
    assert recorder.errors == {}
    assert result.sessions_opened == 3 and result.missed_readings == 3
    for seqs in service.seqs.values():
        assert seqs[:20] == list(range(280, 300))  # the window: the 20 readings before minute 30
        assert seqs[20] == 301 and seqs[20:] == sorted(set(seqs[20:]))  # seq 300 was the missed tick
    assert recorder.n_ok == sum(len(s) - 20 for s in service.seqs.values())
    assert recorder.recommendations == recorder.n_ok
    assert np.all(generator.p.rate == 12.5)  # the answered rate runs (control starts at minute 30)
    assert 0.0 < result.cpu_share < 1.0


def test_the_priming_batch_holds_the_chosen_stretch_of_the_fast_forward() -> None:
    """--prime-readings 170 (the controller's history): the 170 readings before minute 30, then live."""
    service = _SlowPrimeService(prime_delay_s=0.0)
    result, _, recorder = _drive_against(service, 2, prime_readings=170)
    assert recorder.errors == {} and result.sessions_opened == 2
    for seqs in service.seqs.values():
        assert seqs[:170] == list(range(130, 300)) and seqs[170] == 300


def test_patients_join_over_the_ramp_one_share_per_interval() -> None:
    """--ramp: 12 patients over 3 intervals of 0.5 s: 4 priming batches per interval, each patient's live
    readings starting one interval after its own window, in seq order, with no reading missed."""
    from clients.loadtest.generator import ramp_interval_count

    assert ramp_interval_count(0.0, 6.0) == 1 and ramp_interval_count(30.0, 6.0) == 5
    assert ramp_interval_count(31.0, 6.0) == 6
    service = _SlowPrimeService(prime_delay_s=0.0)
    result, generator, recorder = _drive_against(service, 12, slots=2, ramp_intervals=3)
    assert recorder.errors == {} and result.missed_readings == 0
    interval = generator.config.interval_s
    first = min(service.primed_at.values())  # the first tick (the sessions were opened before it)
    joined = sorted(int((t - first) // interval) for t in service.primed_at.values())
    assert joined == [0] * 4 + [1] * 4 + [2] * 4
    for seqs in service.seqs.values():
        assert seqs[:20] == list(range(280, 300)) and seqs[20:] == list(range(300, 300 + len(seqs) - 20))
    # 6 intervals in 3 s: a patient joining in interval m answers 6 - m - 1 live readings
    assert recorder.n_ok == 4 * (5 + 4 + 3)

"""The load test: loopback-only, bounded, statistics; one real (slow) run against its own service."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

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


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["http", "ws"])
def test_a_real_bounded_run_reports_and_stops_by_itself(transport: str) -> None:
    """20 patients at 3x speed for 20 s against a service the load test starts and stops itself."""
    out = subprocess.run(
        [sys.executable, "-m", "clients.loadtest", "--patients", "20", "--duration", "20", "--accelerate", "3",
         "--transport", transport, "--json"],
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

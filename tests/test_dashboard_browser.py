"""The dashboard in a real headless Chromium (Debian's `chromium`, driven by Playwright for Python).

A real uvicorn server (subprocess) serves the page; a simulated patient (BNSSM virtual patient, scenario
1) streams MAP readings into it at a 1 s cadence while the page is open. The test checks that the
measured MAP, the predicted band and the numbers follow the stream over the WebSocket, that a cut
socket reconnects with replay, that an alarm is acknowledged from the page (and is acknowledged in the
API), that the server's JSON logs hold no token, and that a stopped stream is shown as stale. A
screenshot goes to the test's tmp dir, and to docs/dashboard_screenshot.png when RDSS_SAVE_SCREENSHOT
is set.

Chromium must be installed (`.ci/run` installs it): under CI a missing browser fails the test; outside
CI it is skipped with the reason.
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Any

import pytest

from clients.bedside import BedsideClient, ReadingIn
from clients.loadtest.server import ServerProcess, start_server
from models.simulation.patients import make_scenario_patient

CHROMIUM = Path(os.environ.get("RDSS_CHROMIUM", "/usr/bin/chromium"))
DOCS_SCREENSHOT = Path(__file__).resolve().parents[1] / "docs" / "dashboard_screenshot.png"
PRIME = 40  # readings posted at once before the live stream (INTERVAL_S apart, ending now)
MAX_LIVE = 90  # the live stream stops by itself after this many readings (the test stops it sooner)
INTERVAL_S = 2.0  # the session's sample interval: stale after 2 intervals, gaps over 3 reset the window


def _need_browser() -> Any:
    problem = None
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        problem = "playwright is not installed (pip install -e '.[dev]')"
    if problem is None and not CHROMIUM.exists():
        problem = f"{CHROMIUM} not found: apt-get install -y chromium (.ci/run does this)"
    if problem is not None:
        if os.environ.get("CI"):
            pytest.fail(f"the dashboard browser test needs Chromium: {problem}")
        pytest.skip(problem)
    return sync_playwright


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    data_dir = tmp_path_factory.mktemp("dashboard-server")
    env = {"RDSS_COMPUTE_WORKERS": "1", "RDSS_LOG_LEVEL": "info", "RDSS_FINE_TUNE_EPOCHS_CAP": "1"}
    with start_server(data_dir=data_dir, env=env, ready_timeout_s=240.0) as running:
        yield running


class Streamer:
    """The bedside side: a virtual patient whose readings go to the service every INTERVAL_S."""

    def __init__(self, client: BedsideClient, session_id: str) -> None:
        self.client, self.session_id = client, session_id
        self.patient = make_scenario_patient("1", "vpg", seed=5)
        self.map_mmhg = self.patient.reset()
        self.seq, self.rate = 0, 0.0
        self.errors: list[str] = []
        self.stop = threading.Event()

    def reading(self, time: datetime) -> ReadingIn:
        r = ReadingIn(self.seq, time, round(self.map_mmhg, 3), self.rate)
        self.seq += 1
        self.map_mmhg = self.patient.step(self.rate)
        return r

    def prime(self) -> None:
        now = datetime.now(UTC)
        batch = [self.reading(now - timedelta(seconds=INTERVAL_S * (PRIME - i))) for i in range(PRIME)]
        result = self.client.post_readings(self.session_id, batch)
        assert result.status == "ok" and result.recommendation is not None
        self.rate = result.recommendation.rate_ml_min

    def run(self) -> None:
        """One reading per interval on a fixed schedule (no drift), the recommended rate enacted."""
        start = time.monotonic()
        try:
            for k in range(1, MAX_LIVE + 1):
                if self.stop.wait(max(0.0, start + k * INTERVAL_S - time.monotonic())):
                    return
                result = self.client.post_readings(self.session_id, [self.reading(datetime.now(UTC))])
                if result.recommendation is not None:
                    self.rate = result.recommendation.rate_ml_min
                    self.client.record_infusion(
                        self.session_id, self.rate, by="pump", recommendation_id=result.recommendation.id
                    )
        except Exception as exc:  # reported by the test, not swallowed
            self.errors.append(repr(exc))


def test_dashboard_follows_a_live_patient(server: ServerProcess, tmp_path: Path) -> None:
    sync_playwright = _need_browser()
    client = BedsideClient(server.url, server.token)
    # floor 90 / target 100: the bled patient is below the floor, so a measured_below_floor alarm opens
    session = client.create_session(
        "dashboard bed 1", 40.0, sample_interval_s=INTERVAL_S, floor_map_mmhg=90.0, target_map_mmhg=100.0
    )
    streamer = Streamer(client, session.id)
    streamer.prime()  # includes the process's first (slow) solve
    thread = threading.Thread(target=streamer.run, daemon=True)
    thread.start()  # at once: a pause of more than 3 intervals would reset the encoder window

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 1100})
        console_errors: list[str] = []
        console: list[str] = []
        page.on("pageerror", lambda exc: console_errors.append(str(exc)))
        page.on("console", lambda msg: console.append(f"{msg.type}: {msg.text}"))
        try:
            page.goto(f"{server.url}/dashboard")
            page.fill("#token", server.token)
            page.fill("#ack-by", "dr. browser")
            page.click("#login-button")
            page.click(f"tr[data-session='{session.id}']")
            page.wait_for_selector("#detail:not([hidden])")
            page.wait_for_function(f"window.rdssDashboard.measuredPoints() >= {PRIME}", timeout=15_000)
            page.wait_for_function("document.querySelector('#stream-state').textContent === 'live'")
            assert page.text_content("#title") == "dashboard bed 1"
            assert page.evaluate("window.rdssDashboard.horizonPoints()") == 21  # the start + 20 steps
            seen_seq = int(page.text_content("#num-seq") or "-1")
            seen_points = page.evaluate("window.rdssDashboard.measuredPoints()")
            seen_rec = page.evaluate("window.rdssDashboard.state.cur.lastRecSeq")
            assert seen_seq >= PRIME - 1

            # The stream goes on: the numbers, the chart and the recommendation follow it.
            page.wait_for_function(
                f"Number(document.querySelector('#num-seq').textContent) >= {seen_seq + 3}"
            )
            page.wait_for_function(f"window.rdssDashboard.state.cur.lastRecSeq >= {seen_rec + 3}")
            assert page.evaluate("window.rdssDashboard.measuredPoints()") >= seen_points + 3
            assert page.evaluate("window.rdssDashboard.horizonPoints()") >= 20  # 20 steps (+ the start point)
            assert page.text_content("#num-rate") != "–" and page.text_content("#num-map") != "–"
            assert page.is_hidden("#stale-banner"), page.text_content("#stale-banner")

            # Cut the socket: it reconnects (since_seq replay) and keeps following the stream.
            page.evaluate("window.rdssDashboard.dropStream()")
            page.wait_for_function(
                "window.rdssDashboard.state.cur.reconnects >= 1 && window.rdssDashboard.state.cur.wsOpen"
            )
            before_drop = page.evaluate("window.rdssDashboard.state.cur.lastRecSeq")
            page.wait_for_function(f"window.rdssDashboard.state.cur.lastRecSeq >= {before_drop + 2}")
            recs = page.evaluate("[...window.rdssDashboard.state.cur.recs.keys()]")
            assert recs == sorted(set(recs)), "no recommendation twice after the replay"

            # Acknowledge the floor alarm from the page.
            row = page.locator("#alarms tr[data-alarm]", has_text="measured_below_floor").first
            row.locator("button.ack").click()
            page.wait_for_function(
                "[...document.querySelectorAll('#alarms tr[data-alarm]')].some("
                "r => r.textContent.includes('measured_below_floor') && r.textContent.includes('ack by dr. browser'))"
            )
            alarm_id = row.get_attribute("data-alarm")
            acked = [a for a in client.list_alarms(session.id).items if a.id == alarm_id]
            assert acked and acked[0].acknowledged_by == "dr. browser" and not acked[0].active

            # A fine-tune (1 epoch, the server's cap) shows up as a job event from its WebSocket frames.
            job = client.request_fine_tune(session.id, epochs=1, window_min=2.0)
            page.wait_for_function(
                "/SUCCEEDED|FAILED/.test(document.querySelector('#jobs').textContent)", timeout=120_000
            )
            finished = client.get_job(job.id)
            assert finished.status in page.text_content("#jobs") and finished.status == "SUCCEEDED", finished
            page.wait_for_timeout(500)  # let the chart draw the newest frame
            shot = tmp_path / "dashboard.png"
            page.screenshot(path=str(shot), full_page=True)
            assert shot.stat().st_size > 20_000
            if os.environ.get("RDSS_SAVE_SCREENSHOT"):
                shutil.copyfile(shot, DOCS_SCREENSHOT)
            print(f"dashboard screenshot: {shot}")

            # The stream stops: within two sample intervals the page says so plainly.
            streamer.stop.set()
            thread.join(timeout=30)
            page.wait_for_selector("#stale-banner:not([hidden])", timeout=10_000)
            assert "STALE" in (page.text_content("#stale-banner") or "")
            assert page.evaluate("document.querySelector('#numbers').classList.contains('stale')")
        except Exception:
            page.screenshot(path=str(tmp_path / "failure.png"), full_page=True)
            print(
                "page console:",
                *console,
                *console_errors,
                f"failure screenshot: {tmp_path / 'failure.png'}",
                sep="\n",
            )
            raise
        finally:
            streamer.stop.set()
            browser.close()
    assert streamer.errors == []
    assert console_errors == []

    # The service's log: JSON lines, one request event per request, never the token.
    log_text = server.log_path.read_text()
    assert server.token not in log_text
    events = [json.loads(line) for line in log_text.splitlines() if line.startswith("{")]
    requests = [e for e in events if e.get("event") == "request"]
    assert any(e["route"] == "/dashboard" and e["status"] == 200 for e in requests)
    assert any(e["kind"] == "websocket" and e["session_id"] == session.id for e in requests)
    client.close()

"""End to end: a real uvicorn server on a loopback port (subprocess, temp data dir) driven by the clients.

* three simulated patients (VPG and cohort-generator, scenarios 1, 4 and 2) in closed loop through the
  controller start at 30 min, with the client library; their recommendations and history exports;
* the WebSocket client against the real server, with the connection cut mid-stream;
* the bedside terminal program streaming a cohort-format CSV and exporting the history.

One server for the module: starting it (torch import, migrations) is the slow part.
"""

from __future__ import annotations

import asyncio
import csv
import io
import itertools
import json
import subprocess
import sys
import time
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from pathlib import Path

import pytest

from clients.bedside import AsyncBedsideClient, BedsideClient, ReadingIn
from clients.loadtest.server import ServerProcess, start_server
from clients.simulated_patient.driver import DriveConfig, drive_patients
from clients.simulated_patient.patients import make_patients
from clients.stream import RecommendationFrame, StreamClient

WINDOW = 20
START_MIN = 28.0  # fast-forwarded locally; the live phase crosses the controller start at 30 min
END_MIN = 31.0


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[ServerProcess]:
    data_dir = tmp_path_factory.mktemp("e2e-server")
    env = {"RDSS_COMPUTE_WORKERS": "2", "RDSS_FINE_TUNE_EPOCHS_CAP": "1"}
    with start_server(data_dir=data_dir, env=env, ready_timeout_s=240.0) as running:
        yield running


def test_three_simulated_patients_in_closed_loop_over_http(server: ServerProcess) -> None:
    patients = make_patients(3, kind="mixed", scenarios=("1", "4", "2"), seed=11)
    config = DriveConfig(
        duration_min=END_MIN,
        start_min=START_MIN,
        accelerate=float("inf"),
        transport="http",
        controller="srbf",
    )
    runs = asyncio.run(drive_patients(patients, config, base_url=server.url, token=server.token))
    with BedsideClient(server.url, server.token) as client:
        served_version = client.ready()["model_version"]
        for run in runs:
            assert run.errors == {}, run.errors
            n_live = round((END_MIN - START_MIN) / 0.1) + 1
            assert [s.seq for s in run.steps] == list(range(round(START_MIN / 0.1), round(END_MIN / 0.1) + 1))
            assert len(run.steps) == n_live
            for step in run.steps:
                rec = step.recommendation
                assert step.status == "ok" and rec is not None, "primed window: every live reading is advised"
                assert rec.after_seq == step.seq and rec.session_id == run.session_id
                assert 0.0 <= rec.rate_ml_min <= 100.0 and rec.model_version == served_version
                expected = 0.0 if step.time_min < 30.0 else rec.rate_ml_min  # no infusion before 30 min
                assert step.enacted_rate_ml_min == pytest.approx(expected)
                assert "gap_filled" not in rec.quality_flags  # the primed window and live cadence join up
            controlled = [s.enacted_rate_ml_min for s in run.steps if s.time_min >= 30.0]
            assert max(controlled) > 0.0, "after the bleed (MAP well below target) the controller infuses"

            assert run.session_id is not None
            history = client.history(run.session_id)
            assert len(history.readings) == WINDOW + n_live  # the prime window, then the live readings
            assert [r.seq for r in history.readings][-n_live:] == [s.seq for s in run.steps]
            by_seq = {r.seq: r for r in history.readings}
            for before, after in zip(run.steps, run.steps[1:], strict=False):
                # What the patient received over an interval is what the next reading reports.
                assert by_seq[after.seq].delivered_rate_ml_min == pytest.approx(before.enacted_rate_ml_min)
            live_rec_ids = [s.recommendation.id for s in run.steps if s.recommendation is not None]
            assert [r.id for r in history.recommendations][-n_live:] == live_rec_ids
            assert len(history.infusions) == run.infusions_recorded >= 1
            assert all(i.by == "simulated-pump" for i in history.infusions)

            rows = list(csv.DictReader(io.StringIO(client.history_text(run.session_id, "csv"))))
            kinds = [row["record_type"] for row in rows]
            assert kinds.count("reading") == len(history.readings)
            assert kinds.count("recommendation") == len(history.recommendations)
            assert kinds.count("infusion") == len(history.infusions)


def test_a_readings_clock_patient_runs_faster_than_real_time(server: ServerProcess) -> None:
    patients = make_patients(1, kind="mixed", scenarios=("2",), seed=12)
    config = DriveConfig(
        duration_min=END_MIN, start_min=START_MIN, accelerate=float("inf"), clock="readings", controller="q"
    )
    started = time.monotonic()
    (run,) = asyncio.run(drive_patients(patients, config, base_url=server.url, token=server.token))
    wall_s = time.monotonic() - started
    assert run.errors == {}, run.errors
    simulated_s = (END_MIN - START_MIN) * 60.0
    assert wall_s < simulated_s  # 3 simulated minutes in less wall time
    for step in run.steps:
        rec = step.recommendation
        assert step.status == "ok" and rec is not None and not rec.stale, step
        assert rec.fallback_reason != "stale_stream" and not rec.quality_flags, rec
    with BedsideClient(server.url, server.token) as client:
        readings = client.history(run.session_id).readings
    gaps = {(b.time - a.time).total_seconds() for a, b in itertools.pairwise(readings)}
    assert gaps == {6.0}  # stamped on simulated time


def test_stream_client_replays_after_a_cut_connection_without_duplicates(server: ServerProcess) -> None:
    t0 = datetime.now(UTC) - timedelta(seconds=WINDOW)

    def reading(seq: int) -> ReadingIn:
        # A gentle, noisy-looking signal: constant values would be flagged as a flat line.
        return ReadingIn(seq, t0 + timedelta(seconds=seq), 62.0 + (seq % 5) * 0.7, 10.0)

    async def body() -> tuple[list[int], list[int], int, list[int], int]:
        async with AsyncBedsideClient(server.url, server.token) as client:
            session = await client.create_session("stream bed", 40.0, sample_interval_s=1.0, controller="q")
            await client.post_readings(session.id, [reading(k) for k in range(WINDOW - 1)])
            stream = StreamClient(server.url, session.id, server.token, reconnect_initial_delay_s=0.05)
            await stream.start()
            queue = stream.subscribe()
            seqs = []
            for k in range(WINDOW - 1, WINDOW + 5):
                if k == WINDOW + 2:
                    assert stream._ws is not None
                    stream._ws.transport.abort()  # cut the connection under the client
                outcome = await stream.submit(reading(k), timeout_s=60.0)
                assert outcome.recommendation is not None
                seqs.append(outcome.recommendation.after_seq)
            await asyncio.sleep(0.2)
            reconnects, dropped = stream.reconnects, stream.duplicates_dropped
            await stream.close()
            delivered = []
            while (frame := queue.get_nowait()) is not None:
                if isinstance(frame, RecommendationFrame):
                    delivered.append(frame.seq)
            stored = [
                r.after_seq for r in (await client.list_recommendations(session.id, since_seq=-1)).items
            ]
            return seqs, delivered, reconnects, stored, dropped

    seqs, delivered, reconnects, stored, dropped = asyncio.run(body())
    assert reconnects == 1
    assert dropped >= 1  # the replay overlapped what had been seen, and the copy was dropped
    assert seqs == list(range(WINDOW - 1, WINDOW + 5))
    assert delivered == seqs  # each recommendation once, in order, none lost across the cut
    assert stored == seqs


def test_bedside_program_streams_a_cohort_csv_and_exports(server: ServerProcess, tmp_path: Path) -> None:
    rows = ["time_min,map_mmhg,infusion_ml_min,hemorrhage_ml_min"]
    rows += [
        f"{0.1 * k:.1f},{66.0 + (k % 4) * 0.9:.4f},{5.0 * (k % 3):.4f},0.0000" for k in range(WINDOW + 2)
    ]
    source = tmp_path / "subject.csv"
    source.write_text("\n".join(rows) + "\n")
    token_file = tmp_path / "token"
    token_file.write_text(server.token)
    base = [sys.executable, "-m", "clients.bedside", "--url", server.url, "--token-file", str(token_file)]
    streamed = subprocess.run(
        [*base, "stream", "--csv", str(source), "--label", "csv bed", "--weight", "41", "--speed", "0",
         "--enact", "--by", "nurse c", "--json"],
        capture_output=True, text=True, timeout=300, check=False,
    )  # fmt: skip
    assert streamed.returncode == 0, streamed.stderr
    lines = [json.loads(line) for line in streamed.stdout.splitlines()]
    assert [line["seq"] for line in lines] == list(range(WINDOW + 2))
    statuses = [line["result"]["status"] for line in lines]
    assert statuses[: WINDOW - 1] == ["warming_up"] * (WINDOW - 1) and statuses[WINDOW - 1 :] == ["ok"] * 3
    session_id = lines[-1]["result"]["recommendation"]["session_id"]
    assert all(line["enacted_ml_min"] is None for line in lines[: WINDOW - 1])
    assert lines[WINDOW - 1]["enacted_ml_min"] == lines[WINDOW - 1]["result"]["recommendation"]["rate_ml_min"]

    exported = subprocess.run(
        [*base, "export", session_id, "--format", "json"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert exported.returncode == 0, exported.stderr
    history = json.loads(exported.stdout)
    # The cohort column is the rate applied after each row; the service gets the one delivered before it.
    delivered = [r["delivered_rate_ml_min"] for r in history["readings"]]
    assert delivered == [0.0] + [5.0 * (k % 3) for k in range(WINDOW + 1)]
    assert len(history["infusions"]) >= 1 and history["infusions"][0]["by"] == "nurse c"

    missing = subprocess.run(
        [*base, "show", "ses_missing"], capture_output=True, text=True, timeout=60, check=False
    )
    assert missing.returncode == 2 and "not_found" in missing.stderr and "Traceback" not in missing.stderr

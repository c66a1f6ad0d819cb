"""``python -m clients.bedside``: create or join a session, stream readings, see and act on recommendations.

The service URL and token come from ``--url`` / ``--token`` (or ``--token-file``), or the environment
variables ``RDSS_URL`` / ``RDSS_TOKEN``. Calls that are safe to repeat (reads, and readings, which the
service stores once per seq) are retried with back-off (``--retries``; clients.bedside.retry).
"""

from __future__ import annotations

import contextlib
import json
import sys
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from enum import StrEnum
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import BaseModel
from rich.console import Console
from rich.live import Live
from rich.table import Table

from clients.bedside.client import BedsideClient
from clients.bedside.csv_input import CsvFormatError, iter_csv_readings
from clients.bedside.errors import BedsideError
from clients.bedside.retry import RetryPolicy
from clients.bedside.types import Alarm, ReadingIn, Session, parse_time
from clients.bedside.view import LiveView, Row, alarms_text, plain_line, recommendation_text
from clients.common.cli import fail

app = typer.Typer(
    name="bedside",
    help=(
        "Bedside client of the decision-support service: sessions, live readings, recommendations, alarms.\n\n"
        "Retries: reads (GET) and readings (idempotent by seq: a repeated batch is stored once) are retried "
        "with exponential back-off and jitter after a lost connection, a timeout, 429 (honouring "
        "Retry-After), 502, 503 or 504, up to --retries times. Other writes (infusions, sessions, mode, "
        "acknowledgements, fine-tunes) are sent once: they carry no idempotency key."
    ),
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)


class Controller(StrEnum):
    srbf = "srbf"
    sq = "sq"
    q = "q"


class Mode(StrEnum):
    advisory = "advisory"
    closed_loop = "closed_loop"


class ExportFormat(StrEnum):
    csv = "csv"
    json = "json"


@dataclass
class _State:
    url: str = "http://127.0.0.1:8000"
    fallback_urls: list[str] = field(default_factory=list)  # further instances from a comma-separated --url
    token: str | None = None
    timeout_s: float = 30.0
    retries: int = 4


STATE = _State()
err_console = Console(stderr=True)


@app.callback()
def main(
    url: Annotated[
        str,
        typer.Option(
            envvar="RDSS_URL",
            help="Service base URL; several instances of the service (one database) separated by commas, "
            "tried in order when one cannot be reached.",
        ),
    ] = "http://127.0.0.1:8000",
    token: Annotated[str | None, typer.Option(envvar="RDSS_TOKEN", help="Bearer token.")] = None,
    token_file: Annotated[
        Path | None, typer.Option(help="Read the bearer token from this file (e.g. <data_dir>/admin-token).")
    ] = None,
    timeout: Annotated[float, typer.Option(min=0.1, help="Seconds to wait for each answer.")] = 30.0,
    retries: Annotated[
        int,
        typer.Option(
            min=0,
            max=20,
            envvar="RDSS_RETRIES",
            help="Retries of safe calls (reads, readings) after a lost connection, timeout, 429, 502-504; "
            "exponential back-off with jitter. 0 = never retry.",
        ),
    ] = 4,
) -> None:
    STATE.retries = retries
    if token_file is not None:
        try:
            token = token_file.read_text().strip()
        except OSError as exc:
            fail(f"cannot read the token file {str(token_file)!r}: {exc.strerror or exc}")
    urls = [u.strip() for u in url.split(",") if u.strip()]
    for one in urls or [url]:
        if not one.startswith(("http://", "https://")):
            fail(f"--url must start with http:// or https://, got {one!r}")
    STATE.url, STATE.token, STATE.timeout_s = urls[0], token, timeout
    STATE.fallback_urls = urls[1:]


def _client() -> BedsideClient:
    if not STATE.token:
        fail("no token: pass --token, --token-file or set RDSS_TOKEN")
    retry = None
    if STATE.retries > 0:
        retry = RetryPolicy(attempts=STATE.retries + 1, on_retry=_say_retry)
    return BedsideClient(
        STATE.url, STATE.token, timeout_s=STATE.timeout_s, retry=retry, fallback_urls=STATE.fallback_urls
    )


def _say_retry(attempt: int, error: BaseException, wait_s: float) -> None:
    err_console.print(f"[yellow]attempt {attempt} failed ({error}); retrying in {wait_s:.1f} s[/yellow]")


def _jsonable(value: Any) -> Any:
    if isinstance(value, BaseModel):
        return _jsonable(value.model_dump())
    if isinstance(value, dict):
        return {k: _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, datetime):
        return value.isoformat().replace("+00:00", "Z")
    return value


def _emit_json(value: Any) -> None:
    sys.stdout.write(json.dumps(_jsonable(value), allow_nan=False) + "\n")
    sys.stdout.flush()


def _table(columns: tuple[str, ...], rows: Iterable[tuple[str, ...]]) -> Table:
    table = Table(header_style="bold")
    for name in columns:
        table.add_column(name)
    for row in rows:
        table.add_row(*row)
    return table


def _dash(value: int | None) -> str:
    return "-" if value is None else str(value)


def _session_table(sessions: list[Session]) -> Table:
    return _table(
        ("id", "label", "controller", "mode", "status", "readings", "last seq", "model version"),
        (
            (s.id, s.patient_label, s.controller, s.mode, s.status, str(s.readings_count), _dash(s.last_seq),
             s.model_version)
            for s in sessions
        ),
    )  # fmt: skip


@app.command()
def create(
    label: Annotated[str, typer.Option(help="Patient label shown at the bedside (no names).")],
    weight: Annotated[float, typer.Option(help="Body weight in kg.", min=0.001, max=300)],
    controller: Annotated[Controller, typer.Option(help="Controller.")] = Controller.srbf,
    target: Annotated[float, typer.Option(help="Target MAP, mmHg.")] = 80.0,
    floor: Annotated[float, typer.Option(help="MAP floor of the chance constraint, mmHg.")] = 60.0,
    mode: Annotated[Mode, typer.Option(help="advisory (a person enacts) or closed_loop.")] = Mode.advisory,
    as_json: Annotated[bool, typer.Option("--json", help="Print the session as JSON.")] = False,
) -> None:
    """Open a session and print its id."""
    with _client() as client:
        session = _call(
            lambda: client.create_session(
                label, weight, controller=controller.value, target_map_mmhg=target, floor_map_mmhg=floor,
                mode=mode.value,
            )
        )  # fmt: skip
    if as_json:
        _emit_json(session)
    else:
        typer.echo(session.id)


@app.command("sessions")
def list_sessions(
    status: Annotated[str | None, typer.Option(help="open or closed.")] = None,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """List the sessions this token may see."""
    if status not in (None, "open", "closed"):
        fail(f"--status must be open or closed, got {status!r}")
    with _client() as client:
        page = _call(lambda: client.list_sessions(status=status, limit=200))
    if as_json:
        _emit_json(page.items)
    else:
        Console().print(_session_table(page.items))


@app.command()
def show(session_id: str, as_json: Annotated[bool, typer.Option("--json")] = False) -> None:
    """Show one session."""
    with _client() as client:
        session = _call(lambda: client.get_session(session_id))
    if as_json:
        _emit_json(session)
    else:
        Console().print(_session_table([session]))


@app.command()
def latest(session_id: str, as_json: Annotated[bool, typer.Option("--json")] = False) -> None:
    """Show the latest recommendation of a session."""
    with _client() as client:
        rec = _call(lambda: client.latest_recommendation(session_id))
        alarms = _call(lambda: client.list_alarms(session_id, active_only=True).items)
    if as_json:
        _emit_json(rec)
        return
    when = rec.reading_time.isoformat() if rec.reading_time else "?"
    typer.echo(
        f"after seq {rec.after_seq} ({when}): {recommendation_text(rec)}  alarms: {alarms_text(alarms)}"
    )


@app.command()
def stream(
    csv_path: Annotated[
        str, typer.Option("--csv", help="CSV file in the cohort export format, or '-' for stdin.")
    ],
    session_id: Annotated[str | None, typer.Option("--session", help="Join this session.")] = None,
    label: Annotated[str | None, typer.Option(help="Create a session with this label.")] = None,
    weight: Annotated[float | None, typer.Option(help="Body weight (kg) of the new session.")] = None,
    controller: Annotated[Controller, typer.Option(help="Controller of the new session.")] = Controller.srbf,
    speed: Annotated[
        float,
        typer.Option(
            min=0,
            help="Replay speed for a file: 1 = the file's own times, 60 = a minute per s, 0 = no waiting.",
        ),
    ] = 1.0,
    start_time: Annotated[
        str | None,
        typer.Option(
            help="Stamp reading k with START_TIME + time_min (RFC 3339); default: the wall clock at sending."
        ),
    ] = None,
    first_seq: Annotated[
        int | None, typer.Option(min=0, help="Seq of the first reading (default: after the session's last).")
    ] = None,
    limit: Annotated[int | None, typer.Option(min=1, help="Stop after this many readings.")] = None,
    enact: Annotated[
        bool, typer.Option(help="Record each changed recommended rate as enacted (POST infusions).")
    ] = False,
    by: Annotated[str, typer.Option(help="Who enacts (recorded with each infusion).")] = "bedside",
    as_json: Annotated[
        bool, typer.Option("--json", help="One JSON object per reading on stdout (NDJSON).")
    ] = False,
) -> None:
    """Send readings one by one and show each recommendation as it comes (live table on a terminal)."""
    if (session_id is None) == (label is None):
        fail("give either --session ID (join) or --label and --weight (create)")
    if label is not None and weight is None:
        fail("--weight is needed to create a session")
    origin = None
    if start_time is not None:
        try:
            origin = parse_time(start_time, "--start-time")
        except BedsideError as exc:
            fail(str(exc))
    source = _open_csv(csv_path)
    with _client() as client:
        if session_id is not None:
            session = _call(lambda: client.get_session(session_id))
        else:
            assert label is not None and weight is not None
            session = _call(lambda: client.create_session(label, weight, controller=controller.value))
            err_console.print(f"created session {session.id}")
        seq = (
            first_seq if first_seq is not None else (0 if session.last_seq is None else session.last_seq + 1)
        )
        view = LiveView(session)
        live_display = sys.stdout.isatty() and not as_json
        count = 0
        last_enacted: float | None = None
        pacer = _Pacer(speed if csv_path != "-" else 0.0)
        try:
            with (
                Live(view.render(), refresh_per_second=4, transient=False)
                if live_display
                else contextlib.nullcontext() as live
            ):
                for row in iter_csv_readings(source):
                    pacer.wait_for(row.time_min)
                    stamp = origin + timedelta(minutes=row.time_min) if origin else datetime.now(UTC)
                    reading = ReadingIn(seq, stamp, row.map_mmhg, row.delivered_rate_ml_min)
                    result = _call(lambda r=reading: client.post_readings(session.id, [r]))
                    enacted = None
                    rec = result.recommendation
                    if (
                        enact
                        and rec is not None
                        and (last_enacted is None or abs(rec.rate_ml_min - last_enacted) >= 0.05)
                    ):
                        _call(
                            lambda rec=rec: client.record_infusion(
                                session.id, rec.rate_ml_min, by=by, recommendation_id=rec.id
                            )
                        )
                        enacted = last_enacted = rec.rate_ml_min
                    alarms = _call(lambda: client.list_alarms(session.id, active_only=True).items)
                    shown = Row(seq, row.time_min, row.map_mmhg, row.delivered_rate_ml_min, result, enacted)
                    if as_json:
                        _emit_json(
                            {
                                "seq": seq,
                                "time_min": row.time_min,
                                "map_mmhg": row.map_mmhg,
                                "result": result,
                                "enacted_ml_min": enacted,
                                "active_alarms": alarms,
                            }
                        )
                    elif live is not None:
                        view.add(shown, alarms)
                        live.update(view.render())
                    else:
                        typer.echo(plain_line(shown, alarms), nl=True)
                    seq += 1
                    count += 1
                    if limit is not None and count >= limit:
                        break
        except KeyboardInterrupt:
            err_console.print("stopped by the user")
        except CsvFormatError as exc:
            fail(f"{csv_path}: {exc}")
    err_console.print(f"sent {count} readings to session {session.id}")


@app.command("enact")
def enact_rate(
    session_id: str,
    rate: Annotated[float, typer.Argument(help="Rate actually started, ml/min.", min=0)],
    by: Annotated[str, typer.Option(help="Who started it.")],
    recommendation_id: Annotated[
        str | None, typer.Option(help="The recommendation it follows, if any.")
    ] = None,
) -> None:
    """Record an enacted infusion rate (what was actually started, kept apart from what was suggested)."""
    with _client() as client:
        infusion = _call(
            lambda: client.record_infusion(session_id, rate, by=by, recommendation_id=recommendation_id)
        )
    typer.echo(
        f"recorded {infusion.rate_ml_min:g} ml/min at {infusion.started_at.isoformat()} ({infusion.id})"
    )


@app.command()
def alarms(
    session_id: str,
    active: Annotated[bool, typer.Option(help="Only active (unacknowledged or unsilenced) alarms.")] = False,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """List a session's alarms."""
    with _client() as client:
        items = _call(lambda: client.list_alarms(session_id, active_only=active, limit=200).items)
    if as_json:
        _emit_json(items)
        return
    Console().print(_alarm_table(items))


def _alarm_table(items: list[Alarm]) -> Table:
    return _table(
        ("id", "type", "level", "after seq", "created", "message", "acknowledged by", "active"),
        (
            (a.id, a.type, a.level, _dash(a.after_seq), a.created_at.strftime("%H:%M:%S"), a.message,
             a.acknowledged_by or "-", "yes" if a.active else "no")
            for a in items
        ),
    )  # fmt: skip


@app.command()
def ack(
    alarm_id: str,
    by: Annotated[str, typer.Option(help="Who acknowledges.")],
    silence_min: Annotated[
        float, typer.Option(min=0, max=120, help="Silence this alarm type for N minutes.")
    ] = 0.0,
) -> None:
    """Acknowledge an alarm (optionally silencing its type for a while)."""
    with _client() as client:
        alarm = _call(lambda: client.acknowledge_alarm(alarm_id, by=by, silence_min=silence_min))
    typer.echo(f"acknowledged {alarm.id} ({alarm.type}) by {alarm.acknowledged_by}")


@app.command("export")
def export_history(
    session_id: str,
    fmt: Annotated[ExportFormat, typer.Option("--format", help="csv or json.")] = ExportFormat.csv,
    out: Annotated[Path | None, typer.Option(help="Write to this file instead of stdout.")] = None,
) -> None:
    """Export a session's whole history (readings, recommendations, infusions, jobs, alarms)."""
    with _client() as client:
        text = _call(lambda: client.history_text(session_id, fmt.value))
    if out is None:
        sys.stdout.write(text if text.endswith("\n") else text + "\n")
        return
    try:
        out.write_text(text)
    except OSError as exc:
        fail(f"cannot write {str(out)!r}: {exc.strerror or exc}")
    err_console.print(f"wrote {len(text)} characters to {out}")


@app.command()
def mode(
    session_id: str,
    new_mode: Annotated[Mode, typer.Argument(help="advisory or closed_loop.")],
    by: Annotated[str, typer.Option(help="Who changes the mode.")],
    reason: Annotated[str | None, typer.Option(help="Why (audited).")] = None,
) -> None:
    """Switch a session between advisory and closed-loop mode."""
    with _client() as client:
        session = _call(lambda: client.set_mode(session_id, new_mode.value, by=by, reason=reason))
    typer.echo(f"session {session.id} is now {session.mode}")


@app.command()
def close(session_id: str) -> None:
    """Close a session (later readings are refused)."""
    with _client() as client:
        session = _call(lambda: client.close_session(session_id))
    typer.echo(f"session {session.id} {session.status}")


# --------------------------------------------------------------------------------------------------


def _call(fn: Any) -> Any:
    """Run one client call; a service or connection problem becomes a clear message and exit 2."""
    try:
        return fn()
    except BedsideError as exc:
        fail(str(exc))


def _open_csv(path: str) -> Iterator[str]:
    if path == "-":
        return iter(sys.stdin)
    try:
        handle = open(path, newline="")  # noqa: SIM115 - read lazily while streaming, closed at exit
    except OSError as exc:
        fail(f"cannot read {path!r}: {exc.strerror or exc}")
    return iter(handle)


class _Pacer:
    """Waits so that rows go out at the file's own pace divided by ``speed`` (0: no waiting)."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self._origin: tuple[float, float] | None = None  # (time_min of the first row, monotonic time)

    def wait_for(self, time_min: float) -> None:
        if self.speed <= 0:
            return
        now = time.monotonic()
        if self._origin is None:
            self._origin = (time_min, now)
            return
        due = self._origin[1] + (time_min - self._origin[0]) * 60.0 / self.speed
        if due > now:
            time.sleep(due - now)

"""`python -m app serve | migrate | tokens create`: the service's command line (typer)."""

from __future__ import annotations

import os
from datetime import timedelta
from pathlib import Path
from typing import Annotated, Any

import typer
from pydantic import ValidationError

from app.settings import Settings
from models.cli.common import fail

cli = typer.Typer(
    name="app",
    help="The decision-support service.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
tokens = typer.Typer(help="Manage bearer tokens.", no_args_is_help=True)
cli.add_typer(tokens, name="tokens")


def _settings() -> Settings:
    try:
        return Settings()
    except ValidationError as exc:
        fail(f"bad RDSS_ setting: {exc.errors()[0]['loc'][0]}: {exc.errors()[0]['msg']}")


def _migrate(settings: Settings) -> None:
    from app.db.migrate import upgrade

    settings.data_dir.mkdir(parents=True, exist_ok=True)
    try:
        upgrade(settings.resolved_database_url())
    except Exception as exc:
        fail(f"cannot migrate the database: {exc}")


@cli.command()
def migrate() -> None:
    """Apply the database migrations (alembic upgrade head)."""
    settings = _settings()
    _migrate(settings)
    typer.echo(f"database at {settings.resolved_database_url()} is at head")


@cli.command()
def serve(
    host: Annotated[str | None, typer.Option(help="Override RDSS_HOST.")] = None,
    port: Annotated[int | None, typer.Option(help="Override RDSS_PORT.")] = None,
    workers: Annotated[
        int | None, typer.Option(min=1, max=64, help="Override RDSS_WORKERS (worker processes on one port).")
    ] = None,
) -> None:
    """Apply migrations, then serve with uvicorn: RDSS_WORKERS processes on one port (each its own cache
    of the sessions, checked against the database)."""
    import uvicorn

    from app.main import create_app
    from app.observability.logs import configure as configure_json_logs

    settings = _settings()
    count = workers if workers is not None else settings.workers
    if count > 1 and settings.shared_database is False:
        fail("RDSS_WORKERS > 1 needs RDSS_SHARED_DATABASE on (or unset): the workers share the database")
    _migrate(settings)
    configure_json_logs(settings.log_level)
    options: dict[str, Any] = {
        "host": host or settings.host,
        "port": port or settings.port,
        "log_level": settings.log_level.lower(),
        "log_config": None,  # keep the JSON handler configured above for uvicorn's loggers too
        "access_log": False,  # the app logs one JSON event per request (app.observability.logs)
        "timeout_keep_alive": settings.keep_alive_s,
    }
    if count == 1:
        uvicorn.run(create_app(settings, migrate=False, served=True), workers=1, **options)  # migrated just above
        return
    _serve_workers(settings, count, options)


def _serve_workers(settings: Settings, count: int, options: dict[str, Any]) -> None:
    """Once, here in the parent: migrations (done), failing a previous run's jobs, the admin token. Then
    uvicorn's supervisor starts ``count`` workers on one socket (each builds ``app.main:worker_app`` from
    the same environment) and restarts any that dies."""
    import shutil
    import tempfile

    import uvicorn

    from app.db.engine import Database, make_engine
    from app.main import prepare
    from app.runtime.clock import SystemClock
    from app.runtime.workers import PARENT_PID_ENV, WORKER_DIR_ENV

    db = Database(
        make_engine(settings.resolved_database_url(), busy_timeout_ms=settings.sqlite_busy_timeout_ms)
    )
    try:
        prepare(db, settings, SystemClock())
    finally:
        db.dispose()
    _remove_stale_fanout_dirs(Path(tempfile.gettempdir()))
    fanout = tempfile.mkdtemp(prefix=f"rdss-workers-{os.getpid()}-")  # 0700: the workers' fan-out sockets
    os.environ[WORKER_DIR_ENV] = fanout
    os.environ[PARENT_PID_ENV] = str(os.getpid())
    try:
        uvicorn.run("app.main:worker_app", factory=True, workers=count, **options)
    finally:
        shutil.rmtree(fanout, ignore_errors=True)


def _remove_stale_fanout_dirs(tmp: Path) -> None:
    """The fan-out directories of earlier `serve`s that were killed (SIGKILL skips their clean-up)."""
    import shutil

    for stale in tmp.glob("rdss-workers-*-*"):
        pid = stale.name.split("-")[2]
        if pid.isdigit() and not _alive(int(pid)) and stale.stat().st_uid == os.getuid():
            shutil.rmtree(stale, ignore_errors=True)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)  # signal 0: only whether the process exists
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's process
    return True


@tokens.command("create")
def tokens_create(
    role: Annotated[str, typer.Option(help="admin, clinician or device.")],
    session: Annotated[
        str | None, typer.Option("--session", help="Session id (required for device).")
    ] = None,
    label: Annotated[str, typer.Option(help="A name for the token.")] = "cli",
    expires_in_hours: Annotated[
        float | None, typer.Option(help="Refuse the token after this many hours (default: never).")
    ] = None,
) -> None:
    """Create a token and print it once (only its hash is stored)."""
    from app.db.engine import Database, make_engine
    from app.errors import ServiceError
    from app.runtime.clock import SystemClock
    from app.schemas.enums import ROLES
    from app.services.audit import record
    from app.services.tokens import create_token

    if role not in ROLES:
        fail(f"--role must be one of {', '.join(ROLES)}, got {role!r}")
    settings = _settings()
    _migrate(settings)
    db = Database(make_engine(settings.resolved_database_url()))
    now = SystemClock().now()
    expires = now + timedelta(hours=expires_in_hours) if expires_in_hours is not None else None
    try:
        with db.write() as s:
            row, raw = create_token(
                s, role=role, label=label, session_id=session, now=now, expires_at=expires
            )
            record(
                s,
                None,
                "token.create",
                at=row.created_at,
                session_id=session,
                details={"token_id": row.id, "role": role, "label": label, "via": "cli"},
            )
    except ServiceError as exc:
        fail(exc.detail)
    finally:
        db.dispose()
    typer.echo(raw)


if __name__ == "__main__":
    cli()

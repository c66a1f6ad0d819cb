"""Service configuration: environment variables with the ``RDSS_`` prefix (docs/API.md lists them all)."""

from __future__ import annotations

import os
import socket
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict
from sqlalchemy.engine import make_url


def _cores() -> int:
    return max(1, os.cpu_count() or 1)


def _usable_cores() -> int:
    """The cores this process may run on (a CPU affinity mask counts), at most the field's bound of 64."""
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):  # no sched_getaffinity outside Linux
        usable = _cores()
    return max(1, min(64, usable))


class Settings(BaseSettings):
    """Every field is one ``RDSS_<NAME>`` environment variable."""

    model_config = SettingsConfigDict(env_prefix="RDSS_", extra="forbid", validate_default=True)

    data_dir: Path = Field(
        default=Path("var"), description="Folder for the SQLite file and the bootstrap admin token."
    )
    database_url: str | None = Field(
        default=None,
        description=(
            "SQLAlchemy URL; default sqlite:///<data_dir>/rdss.db (the embedded default); "
            "PostgreSQL: postgresql+psycopg://user:password@host:5432/dbname."
        ),
    )
    host: str = Field(default="127.0.0.1", description="Interface `python -m app serve` binds to.")
    port: int = Field(default=8000, ge=1, le=65535, description="TCP port `python -m app serve` listens on.")
    log_level: str = Field(
        default="info", description="Log level for the app and uvicorn (debug, info, warning, error)."
    )
    checkpoint_path: Path | None = Field(
        default=None,
        description="UVAE-SSM checkpoint to serve; default the shipped weights in models/checkpoints/.",
    )
    bootstrap_admin_token: bool = Field(
        default=True,
        description="On start with no admin token, create one and write it to <data_dir>/admin-token (0600).",
    )
    compute_workers: int = Field(
        default_factory=_cores,
        ge=1,
        le=64,
        description="Threads for model and solver work (default: CPU cores).",
    )
    torch_threads: int = Field(
        default=1, ge=1, le=64, description="torch intra-op threads per worker (torch.set_num_threads)."
    )
    solve_timeout_s: float = Field(
        default=10.0,
        gt=0,
        le=300,
        description="A controller solve slower than this is abandoned and the fallback is used.",
    )
    job_workers: int = Field(
        default=1, ge=1, le=16, description="Threads running fine-tune jobs (bounded background worker)."
    )
    job_queue_max: int = Field(
        default=8, ge=1, le=1000, description="Most PENDING jobs at once; more get 429 job_queue_full."
    )
    fine_tune_epochs_cap: int | None = Field(
        default=None,
        ge=1,
        le=1000,
        description="Upper bound on fine-tune epochs for every job (tests and small machines).",
    )
    max_batch_readings: int = Field(
        default=600, ge=1, le=10000, description="Most readings in one POST .../readings batch."
    )
    max_body_bytes: int = Field(
        default=1_000_000, ge=1024, description="Largest request body accepted (413 above it)."
    )
    absolute_max_rate_ml_min: float = Field(
        default=100.0,
        gt=0,
        le=1000,
        description="System-wide infusion cap (ml/min, the paper's u_max); no session u_max may exceed it.",
    )
    future_tolerance_s: float = Field(
        default=10.0,
        ge=0,
        le=3600,
        description="Reading timestamps further than this ahead of the server clock are flagged.",
    )
    ws_auth_timeout_s: float = Field(
        default=5.0, gt=0, le=60, description="Seconds a WebSocket has to send its auth frame."
    )
    rate_limit_token_per_s: float = Field(
        default=500.0,
        gt=0,
        le=1e6,
        description="Requests per second one token may make (sustained; 429 with Retry-After above it).",
    )
    rate_limit_token_burst: int = Field(
        default=1000,
        ge=1,
        le=10**7,
        description="Requests one token may make at once before the per-token rate applies.",
    )
    rate_limit_global_per_s: float = Field(
        default=2000.0, gt=0, le=1e7, description="Requests per second the whole service admits (all tokens)."
    )
    rate_limit_global_burst: int = Field(
        default=4000,
        ge=1,
        le=10**8,
        description="Requests the service admits at once before the global rate applies.",
    )
    failed_auth_per_min: float = Field(
        default=30.0,
        gt=0,
        le=1e6,
        description="Failed authentications per minute from one client address (then 429 until it refills).",
    )
    sessions_per_token_per_min: float = Field(
        default=1000.0,
        gt=0,
        le=1e6,
        description="Sessions one token may create per minute (burst of the same size).",
    )
    max_open_sessions_per_token: int = Field(
        default=1000,
        ge=1,
        le=10**6,
        description="Open sessions one token may have created at once (429 above it).",
    )
    ws_send_timeout_s: float = Field(
        default=10.0,
        gt=0,
        le=300,
        description="A WebSocket frame the client has not taken in this long: too_slow, close 1013.",
    )
    ws_queue_frames: int = Field(
        default=256,
        ge=1,
        le=100000,
        description="Live frames buffered per WebSocket; a client further behind gets too_slow, close 1013.",
    )
    ws_replay_page: int = Field(
        default=100,
        ge=1,
        le=10000,
        description="Recommendations read per database page when a WebSocket replays since_seq.",
    )
    ws_token_recheck_s: float = Field(
        default=5.0,
        gt=0,
        le=3600,
        description="An open WebSocket re-checks its token this often (and on every frame); revoked: 1008.",
    )
    watchdog_period_s: float = Field(
        default=1.0,
        gt=0,
        le=60,
        description="How often the watchdog checks every open session for a stopped stream and due escalations.",
    )
    sqlite_busy_timeout_ms: int = Field(
        default=5000, ge=0, le=600000, description="SQLite busy_timeout for every connection."
    )
    db_pool_size: int = Field(
        default=10, ge=1, le=500, description="PostgreSQL only: connections kept open per instance."
    )
    db_max_overflow: int = Field(
        default=40,
        ge=0,
        le=1000,
        description="PostgreSQL only: connections opened above the pool at a peak (closed when idle).",
    )
    instance_id: str = Field(
        default_factory=socket.gethostname,
        min_length=1,
        max_length=120,
        description=(
            "Name of this service instance in job and watchdog leases (default: host name); unique per "
            "instance. Each worker of `serve --workers N` appends /<pid>."
        ),
    )
    shared_database: bool | None = Field(
        default=None,
        description=(
            "Other instances write this database too: every batch first checks this instance's cached "
            "session against the stored stamp (~0.6 ms). Default: yes on PostgreSQL, no on SQLite (one "
            "instance per SQLite file, the embedded default, where the check would find nothing). Always on "
            "in the workers of `serve --workers N` (N > 1), which share the database; false is refused there."
        ),
    )
    job_lease_s: float = Field(
        default=60.0,
        ge=5,
        le=3600,
        description="A job's lease, renewed every third of it; an expired one is another instance's to claim.",
    )

    workers: int = Field(
        default_factory=_usable_cores,
        ge=1,
        le=64,
        description=(
            "Worker processes of `python -m app serve` on one port (default: CPU cores). Each session's "
            "readings stay in order and once across them (the stored stamp check, RDSS_SHARED_DATABASE on); "
            "WebSocket frames reach a client whichever worker took the reading; one watchdog per database."
        ),
    )

    keep_alive_s: float = Field(
        default=65.0,
        ge=1,
        le=3600,
        description=(
            "How long an idle HTTP keep-alive connection stays open. Longer than the reading interval, so a "
            "bedside client keeps its connection (and its worker) from reading to reading; uvicorn's 5 s "
            "default made every reading at the 6-s cadence open a new one."
        ),
    )

    gc_young_threshold: int = Field(
        default=50_000,
        ge=100,
        le=10_000_000,
        description=(
            "Allocations between young garbage collections in a served process (Python's default: 700). "
            "Under load a request's objects outlive a few young collections at 700 and are promoted, and the "
            "promoted count is what triggers full collections, which stop a worker for 0.1-1 s at a few "
            "hundred sessions (`rdss_gc_pause_seconds`)."
        ),
    )
    gc_full_every: int = Field(
        default=100,
        ge=1,
        le=100_000,
        description=(
            "Middle-generation collections between two full collections at most (Python's default: 10)."
        ),
    )

    gil_switch_interval_ms: float = Field(
        default=1.0,
        gt=0,
        le=100,
        description=(
            "How long a served process's thread may hold the GIL while others wait (Python's default: 5 ms). "
            "A commit releases the GIL at every statement and must win it back from the solves each time, "
            "while it holds the database's write lock."
        ),
    )
    ws_fanout: Literal["local", "postgres"] = Field(
        default="local",
        description=(
            "WebSocket frames to this instance's sockets only (local; with `serve --workers N`, to the "
            "sockets of all its workers, over Unix datagram sockets), or to every instance and worker on "
            "the same PostgreSQL database (postgres: LISTEN/NOTIFY)."
        ),
    )

    @field_validator("database_url")
    @classmethod
    def _supported_database(cls, value: str | None) -> str | None:
        if value is None:
            return None
        try:
            name = make_url(value).get_backend_name()
        except Exception as exc:
            raise ValueError(f"not a database URL: {exc}") from None
        if name not in ("sqlite", "postgresql", "postgres"):
            raise ValueError("the service runs on sqlite:///... or postgresql+psycopg://...")
        return value

    def resolved_database_url(self) -> str:
        if self.database_url:
            return self.database_url
        return f"sqlite:///{(self.data_dir / 'rdss.db').resolve()}"

    @property
    def admin_token_file(self) -> Path:
        return self.data_dir / "admin-token"


def settings_table_markdown() -> str:
    """The configuration table of docs/API.md, generated from the fields above."""
    lines = ["| variable | default | description |", "|---|---|---|"]
    for name, field in Settings.model_fields.items():
        if field.default_factory is socket.gethostname:
            default = "host name"
        elif field.default_factory is not None:
            default = "CPU cores"  # _cores, or _usable_cores (the ones this process may use, at most 64)
        else:
            default = "null" if field.default is None else str(field.default)
        lines.append(f"| `RDSS_{name.upper()}` | `{default}` | {field.description} |")
    return "\n".join(lines)

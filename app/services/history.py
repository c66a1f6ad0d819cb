"""A session's whole record: the JSON export (``HistoryExport``) and its one-table CSV form."""

from __future__ import annotations

import csv
import io
import json
import math
from typing import Any

from app.db import repositories as repo
from app.schemas.admin import AlarmOut
from app.schemas.history import HistoryExport
from app.schemas.jobs import InfusionOut, JobOut, ModelVersionOut
from app.schemas.readings import ReadingOut
from app.schemas.recommendations import RecommendationOut
from app.services import audit, sessions
from app.services.auth import Principal, require_session_access
from app.services.context import ServiceContext
from app.services.session_clock import session_now


def export(ctx: ServiceContext, principal: Principal, session_id: str) -> HistoryExport:
    now = session_now(ctx, ctx.registry.get(session_id))
    with ctx.db.read() as db:
        require_session_access(db, principal, session_id, "admin", "clinician")
        data = repo.all_for_session(db, session_id)
        row = repo.get_session(db, session_id)
        assert row is not None
        versions = repo.session_model_versions(db, session_id, row.model_version_id)
        records = HistoryExport(
            session=sessions.session_out(ctx, db, row),
            readings=[ReadingOut.model_validate(r) for r in data["readings"]],
            recommendations=[RecommendationOut.from_row(r, now) for r in data["recommendations"]],
            infusions=[InfusionOut.model_validate(r) for r in data["infusions"]],
            jobs=[JobOut.model_validate(r) for r in data["jobs"]],
            model_versions=[ModelVersionOut.model_validate(r) for r in versions],
            alarms=[AlarmOut.from_row(r) for r in data["alarms"]],
        )
    audit.record_read(ctx, principal, "history.read", session_id, {"readings": len(records.readings)})
    return records


CSV_SECTIONS = (
    ("reading", "readings"),
    ("recommendation", "recommendations"),
    ("infusion", "infusions"),
    ("job", "jobs"),
    ("model_version", "model_versions"),
    ("alarm", "alarms"),
)


def to_csv(records: HistoryExport) -> str:
    """One table: record_type + the union of every record's fields; nested values as JSON, floats by repr."""
    export = records.model_dump(mode="json")
    columns: list[str] = []
    for _, key in CSV_SECTIONS:
        for record in export[key]:
            for name in record:
                if name not in columns:
                    columns.append(name)
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    writer.writerow(["record_type", *columns])
    for record_type, key in CSV_SECTIONS:
        for record in export[key]:
            writer.writerow([record_type, *(_cell(record.get(c)) for c in columns)])
    return out.getvalue()


def _cell(value: Any) -> str:
    """A JSON value as a cell: null (and a non-finite float) empty, booleans true/false, floats by repr."""
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, dict | list):
        return json.dumps(value, separators=(",", ":"), allow_nan=False)
    if isinstance(value, str):
        return neutralise_formula(value)
    return str(value)


# A spreadsheet runs a cell starting with one of these as a formula (a device-supplied `by` could be
# "=HYPERLINK(...)"); text cells get a leading apostrophe, numbers (written above) stay numbers.
_FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def neutralise_formula(text: str) -> str:
    return "'" + text if text.startswith(_FORMULA_START) else text

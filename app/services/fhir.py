"""FHIR R4 in and out (fhir.resources): MAP Observations as readings, the history as a Bundle.

fhir.resources' default models are R5; its ``R4B`` package is used, whose Observation, Bundle and
MedicationAdministration are the R4 definitions (R4B changed none of them).

In: an Observation, or a Bundle of Observations, of mean arterial pressure (LOINC 8478-0, UCUM mm[Hg],
``effectiveDateTime`` with a time zone). Each becomes a reading and goes through the same ingest path as
JSON readings, so it has the same validation and idempotency by (session, seq).

Which seq an Observation gets, deterministically, so that posting the same Bundle twice stores it once:
* an ``identifier`` with system ``urn:rdss:reading-seq`` gives the seq itself (what our export writes);
* otherwise the seq is the Observation's slot on the session's sample grid,
  ``round((effectiveDateTime - anchor) / sample_interval_s)``, with the anchor the session's first
  reading time (or, for a session with no readings yet, the earliest Observation of the post). A
  repeated post maps every Observation to the same seq with the same payload: a duplicate. Two
  Observations of one post on the same slot are refused (422), as are slots before the anchor.
The rate delivered since the previous reading has no LOINC code; it may ride along as a ``component``
coded ``urn:rdss:code|delivered-rate`` in UCUM mL/min (our export writes it), else it is null
(unknown: the last enacted rate is assumed, as for JSON readings without it).

Out: a ``collection`` Bundle with one Observation per stored reading (identifier = seq, quality flags
as notes) and one MedicationAdministration per enacted infusion (rate in mL/min, period until the
next infusion).
"""

from __future__ import annotations

import json
import math
from datetime import UTC, datetime
from decimal import Decimal
from typing import Any

from fhir.resources.R4B.bundle import Bundle
from fhir.resources.R4B.medicationadministration import MedicationAdministration
from fhir.resources.R4B.observation import Observation
from pydantic import ValidationError

from app.errors import Invalid
from app.schemas.history import HistoryExport
from app.schemas.jobs import InfusionOut
from app.schemas.readings import MAX_SEQ, IngestOut, ReadingIn, ReadingOut
from app.services import cache, ingest
from app.services.auth import Principal
from app.services.context import ServiceContext
from app.services.sessions import open_runtime_checked

LOINC = "http://loinc.org"
MAP_CODE = "8478-0"
UCUM = "http://unitsofmeasure.org"
MMHG_CODES = ("mm[Hg]",)
SEQ_SYSTEM = "urn:rdss:reading-seq"
RDSS_CODES = "urn:rdss:code"
DELIVERED_RATE = "delivered-rate"
SESSION_SYSTEM = "urn:rdss:session"
ACCEPTED_STATUS = ("final", "amended", "corrected", "preliminary")
BUNDLE_TYPES = ("collection", "batch", "transaction", "searchset")
FHIR_JSON = "application/fhir+json"


def _field(path: str, loc: tuple[Any, ...] = ()) -> str:
    return ".".join([path, *(str(p) for p in loc)]).strip(".")


def _parse(body: Any) -> list[tuple[str, Observation]]:
    """(field path, Observation) for each Observation of the body, or a 422 naming the bad field."""
    if not isinstance(body, dict):
        raise Invalid("the body must be a FHIR Observation or Bundle (a JSON object)", field=None)
    kind = body.get("resourceType")
    try:
        if kind == "Observation":
            return [("", Observation.model_validate(body))]
        if kind == "Bundle":
            bundle = Bundle.model_validate(body)
        else:
            raise Invalid(f"resourceType must be Observation or Bundle, not {kind!r}", field="resourceType")
    except (TypeError, ValueError) as exc:  # pydantic's ValidationError is a ValueError
        if not isinstance(exc, ValidationError):
            raise Invalid(f"not a valid FHIR resource: {exc}", field=None) from None
        first = exc.errors()[0]
        where = _field("", tuple(first.get("loc", ())))
        raise Invalid(f"{where or 'body'}: {first.get('msg', 'invalid')}", field=where or None) from None
    if bundle.type not in BUNDLE_TYPES:
        raise Invalid(f"Bundle.type must be one of {', '.join(BUNDLE_TYPES)}", field="type")
    entries = bundle.entry or []
    if not entries:
        raise Invalid("the Bundle has no entries", field="entry")
    out: list[tuple[str, Observation]] = []
    for i, entry in enumerate(entries):
        resource = entry.resource
        if not isinstance(resource, Observation):
            name = type(resource).__name__ if resource is not None else "nothing"
            raise Invalid(
                f"entry {i} holds {name}; only Observations are accepted", field=f"entry.{i}.resource"
            )
        out.append((f"entry.{i}.resource", resource))
    return out


def _check(path: str, obs: Observation) -> tuple[datetime, float, int | None, float | None]:
    """The Observation's time, MAP, explicit seq and delivered rate; a clear 422 for anything else."""
    at = (lambda name: _field(path, (name,))) if path else (lambda name: name)
    if obs.status not in ACCEPTED_STATUS:
        raise Invalid(
            f"status {obs.status!r} is not a usable measurement ({', '.join(ACCEPTED_STATUS)})",
            field=at("status"),
        )
    codings = (obs.code.coding or []) if obs.code is not None else []
    if not any(c.system == LOINC and c.code == MAP_CODE for c in codings):
        found = ", ".join(f"{c.system}|{c.code}" for c in codings) or "none"
        raise Invalid(
            f"code must include LOINC {MAP_CODE} (mean arterial pressure); found {found}", field=at("code")
        )
    quantity = obs.valueQuantity
    if quantity is None or quantity.value is None:
        raise Invalid("valueQuantity with a value in mm[Hg] is required", field=at("valueQuantity"))
    if quantity.system != UCUM or quantity.code not in MMHG_CODES:
        raise Invalid(
            f"valueQuantity must be UCUM mm[Hg]; got system {quantity.system!r}, code {quantity.code!r}",
            field=at("valueQuantity"),
        )
    value = float(quantity.value)
    if not math.isfinite(value) or not 0.0 <= value <= 400.0:
        raise Invalid("valueQuantity.value must be finite in [0, 400] mmHg", field=at("valueQuantity.value"))
    when = obs.effectiveDateTime
    if not isinstance(when, datetime) or when.tzinfo is None:
        raise Invalid(
            "effectiveDateTime must be a date and time with a time zone (RFC 3339)",
            field=at("effectiveDateTime"),
        )
    seq = None
    for ident in obs.identifier or []:
        if ident.system == SEQ_SYSTEM:
            try:
                seq = int(str(ident.value))
            except ValueError:
                raise Invalid(f"identifier {SEQ_SYSTEM} must be an integer", field=at("identifier")) from None
            if not 0 <= seq <= MAX_SEQ:
                raise Invalid(f"identifier {SEQ_SYSTEM} must be in [0, {MAX_SEQ}]", field=at("identifier"))
    return when.astimezone(UTC), value, seq, _delivered_rate(obs, at)


def _delivered_rate(obs: Observation, at: Any) -> float | None:
    for i, component in enumerate(obs.component or []):
        codings = component.code.coding or [] if component.code is not None else []
        if not any(c.system == RDSS_CODES and c.code == DELIVERED_RATE for c in codings):
            continue
        quantity = component.valueQuantity
        if quantity is None or quantity.value is None or quantity.system != UCUM or quantity.code != "mL/min":
            raise Invalid(
                "the delivered-rate component needs a valueQuantity in UCUM mL/min",
                field=at(f"component.{i}"),
            )
        rate = float(quantity.value)
        if not math.isfinite(rate) or not 0.0 <= rate <= 1000.0:
            raise Invalid("the delivered rate must be finite in [0, 1000] mL/min", field=at(f"component.{i}"))
        return rate
    return None


def to_readings(body: Any, anchor: datetime | None, sample_interval_s: float) -> list[ReadingIn]:
    """The readings of an Observation/Bundle, in seq order (pure: no database)."""
    checked = [(path, *_check(path, obs)) for path, obs in _parse(body)]
    if anchor is None:
        anchor = min(when for _, when, _, _, _ in checked)
    by_seq: dict[int, tuple[str, ReadingIn]] = {}
    for path, when, value, explicit, rate in checked:
        slot = explicit
        if slot is None:
            offset = (when - anchor).total_seconds() / sample_interval_s
            slot = round(offset)
            if slot < 0:
                raise Invalid(
                    "effectiveDateTime is before the session's first reading",
                    field=_field(path, ("effectiveDateTime",)),
                )
        if slot in by_seq:
            raise Invalid(
                f"two Observations map to reading seq {slot} (same sample slot or identifier)",
                field=_field(path, ("effectiveDateTime",)),
            )
        reading = ReadingIn(seq=slot, time=when, map_mmhg=value, delivered_rate_ml_min=rate)
        by_seq[slot] = (path, reading)
    return [reading for _, (_, reading) in sorted(by_seq.items())]


def ingest_observations(ctx: ServiceContext, principal: Principal, session_id: str, body: Any) -> IngestOut:
    runtime = open_runtime_checked(ctx, principal, session_id, *ingest.INGEST_ROLES)
    if runtime.first_reading_time is None:  # another instance may have stored the first readings
        with runtime.lock:
            cache.refresh(ctx, runtime)
    readings = to_readings(body, runtime.first_reading_time, runtime.settings.sample_interval_s)
    if len(readings) > ctx.settings.max_batch_readings:
        raise Invalid(f"at most {ctx.settings.max_batch_readings} Observations per post", field="entry")
    return ingest.ingest(ctx, principal, session_id, readings)


# ---------------------------------------------------------------- export


def _subject(session_id: str) -> dict[str, Any]:
    # The session id, never the patient label: the label is free text that may identify a person.
    return {"identifier": {"system": SESSION_SYSTEM, "value": session_id}}


def _time(moment: datetime) -> str:
    return moment.astimezone(UTC).isoformat().replace("+00:00", "Z")


def _quantity(value: float, unit: str, code: str) -> dict[str, Any]:
    """A UCUM quantity; the value a Decimal of the float's repr (exact in the JSON, no binary noise)."""
    return {"value": Decimal(repr(float(value))), "unit": unit, "system": UCUM, "code": code}


def reading_observation(session_id: str, reading: ReadingOut) -> dict[str, Any]:
    obs: dict[str, Any] = {
        "resourceType": "Observation",
        "id": f"reading-{reading.seq}",
        "identifier": [{"system": SEQ_SYSTEM, "value": str(reading.seq)}],
        "status": "final",
        "category": [
            {
                "coding": [
                    {
                        "system": "http://terminology.hl7.org/CodeSystem/observation-category",
                        "code": "vital-signs",
                    }
                ]
            }
        ],
        "code": {"coding": [{"system": LOINC, "code": MAP_CODE, "display": "Mean blood pressure"}]},
        "subject": _subject(session_id),
        "effectiveDateTime": _time(reading.time),
        "valueQuantity": _quantity(reading.map_mmhg, "mmHg", "mm[Hg]"),
    }
    if reading.delivered_rate_ml_min is not None:
        obs["component"] = [
            {
                "code": {
                    "coding": [
                        {
                            "system": RDSS_CODES,
                            "code": DELIVERED_RATE,
                            "display": "rate delivered since the previous reading",
                        }
                    ]
                },
                "valueQuantity": _quantity(reading.delivered_rate_ml_min, "mL/min", "mL/min"),
            }
        ]
    if reading.quality_flags:
        obs["note"] = [{"text": "quality flags: " + ", ".join(reading.quality_flags)}]
    return obs


def infusion_administration(session_id: str, infusion: InfusionOut, until: datetime | None) -> dict[str, Any]:
    period: dict[str, Any] = {"start": _time(infusion.started_at)}
    if until is not None:
        period["end"] = _time(until)
    admin: dict[str, Any] = {
        "resourceType": "MedicationAdministration",
        "id": "infusion-" + infusion.id.replace("_", "-"),  # FHIR ids: [A-Za-z0-9.-]
        "identifier": [{"system": "urn:rdss:infusion", "value": infusion.id}],
        "status": "completed" if until is not None else "in-progress",
        "medicationCodeableConcept": {"text": "resuscitation fluid (crystalloid), continuous infusion"},
        "subject": _subject(session_id),
        "effectivePeriod": period,
        "dosage": {
            "route": {"text": "intravenous"},
            "rateQuantity": _quantity(infusion.rate_ml_min, "mL/min", "mL/min"),
        },
    }
    if infusion.by:
        admin["performer"] = [{"actor": {"display": infusion.by}}]
    if infusion.recommendation_id:
        admin["note"] = [{"text": f"enacted recommendation {infusion.recommendation_id}"}]
    return admin


def history_bundle(export: HistoryExport, now: datetime) -> dict[str, Any]:
    """The history export (app.services.history) as a FHIR R4 collection Bundle, validated by fhir.resources."""
    session_id = export.session.id
    entries = [reading_observation(session_id, r) for r in export.readings]
    infusions = sorted(export.infusions, key=lambda i: i.started_at)
    for i, infusion in enumerate(infusions):
        until = infusions[i + 1].started_at if i + 1 < len(infusions) else None
        entries.append(infusion_administration(session_id, infusion, until))
    for resource in entries:  # fail here, not at the receiver, if a resource breaks R4
        kind = Observation if resource["resourceType"] == "Observation" else MedicationAdministration
        kind.model_validate(resource)
    bundle = Bundle.model_validate(
        {
            "resourceType": "Bundle",
            "type": "collection",
            "timestamp": _time(now),
            "identifier": {"system": SESSION_SYSTEM, "value": session_id},
            "entry": [{"fullUrl": f"urn:rdss:{r['id']}", "resource": r} for r in entries],
        }
    )
    return dict(json.loads(bundle.model_dump_json()))

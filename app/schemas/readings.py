"""Reading batches in, ingest results out."""

from __future__ import annotations

from datetime import datetime

from pydantic import Field

from app.schemas import examples as ex
from app.schemas.base import AwareDatetime, JsonInt, Out, Strict, with_examples
from app.schemas.enums import IngestStatus
from app.schemas.recommendations import RecommendationOut

MAX_SEQ = 2**53  # JSON-safe integer range


class ReadingIn(Strict):
    seq: JsonInt = Field(
        ge=0, le=MAX_SEQ, description="Client sequence number, strictly increasing per session."
    )
    time: AwareDatetime = Field(description="Measurement time (UTC, with zone).")
    map_mmhg: float = Field(
        ge=0,
        le=400,
        description="Mean arterial pressure; outside 30-200 it is stored but flagged and not modelled.",
    )
    delivered_rate_ml_min: float | None = Field(
        default=None,
        ge=0,
        le=1000,
        description="Rate actually delivered since the previous reading; null = unknown.",
    )

    model_config = with_examples(ex.READING_BATCH_ONE["readings"][0])


class ReadingBatch(Strict):
    readings: list[ReadingIn] = Field(
        min_length=1, max_length=10_000, description="1..RDSS_MAX_BATCH_READINGS (default 600) readings."
    )

    model_config = with_examples(ex.READING_BATCH_ONE, ex.READING_BATCH_BACKFILL)


class ReadingResult(Out):
    seq: int
    duplicate: bool
    quality_flags: list[str]


class IngestOut(Out):
    accepted: int = Field(description="New readings stored by this request.")
    duplicates: int = Field(description="Readings already stored with the same payload (not stored again).")
    last_seq: int
    status: IngestStatus
    readings_needed: int = Field(
        description="Usable readings still needed before the encoder window is full."
    )
    readings: list[ReadingResult]
    recommendation: RecommendationOut | None

    model_config = with_examples(ex.INGEST_WARMING_UP, ex.INGEST_OK)


class ReadingOut(Out):
    seq: int
    time: datetime
    map_mmhg: float
    delivered_rate_ml_min: float | None
    received_at: datetime
    quality_flags: list[str]
    used_by_model: bool

    model_config = with_examples(ex.READING, ex.READING_FLAGGED)


class ReadingPage(Out):
    items: list[ReadingOut]
    next_since_seq: int | None

    model_config = with_examples({"items": [ex.READING, ex.READING_FLAGGED], "next_since_seq": 20})

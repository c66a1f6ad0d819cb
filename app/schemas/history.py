"""The JSON history export: every record of a session, in the same shapes as the other routes."""

from __future__ import annotations

from app.schemas import examples as ex
from app.schemas.admin import AlarmOut
from app.schemas.base import Out, with_examples
from app.schemas.jobs import InfusionOut, JobOut, ModelVersionOut
from app.schemas.readings import ReadingOut
from app.schemas.recommendations import RecommendationOut
from app.schemas.sessions import SessionOut


class HistoryExport(Out):
    session: SessionOut
    readings: list[ReadingOut]
    recommendations: list[RecommendationOut]
    infusions: list[InfusionOut]
    jobs: list[JobOut]
    model_versions: list[ModelVersionOut]
    alarms: list[AlarmOut]

    model_config = with_examples(ex.HISTORY)

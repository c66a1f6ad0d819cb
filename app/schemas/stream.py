"""WebSocket frames in (auth, reading). Outgoing frames are documented in docs/API.md."""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import Field

from app.schemas import examples as ex
from app.schemas.base import JSON_INTEGER, Strict, with_examples
from app.schemas.readings import MAX_SEQ, ReadingIn


class AuthFrame(Strict):
    type: Literal["auth"]
    token: str = Field(min_length=1, max_length=200)
    since_seq: Annotated[int, Field(ge=-1, le=MAX_SEQ), JSON_INTEGER] | None = None

    model_config = with_examples({"type": "auth", "token": ex.TOKEN_CREATED["token"], "since_seq": 19})


class ReadingFrame(ReadingIn):
    type: Literal["reading"]

    model_config = with_examples({"type": "reading", **ex.READING_BATCH_ONE["readings"][0]})

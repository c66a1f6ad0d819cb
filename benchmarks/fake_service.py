"""A stand-in service that does almost nothing, to measure the load generator's own cost.

``python benchmarks/fake_service.py --port P`` serves, on loopback only, the few routes the load
test uses, each answered with a real answer of the service (``fake_service_answers.json``, captured once from
``python -m app serve``) carrying the request's session id and seq: ``GET /readyz``,
``POST /v1/sessions``, ``POST /v1/sessions/{id}/readings``, ``POST /v1/sessions/{id}/infusions`` and
the session WebSocket (auth -> ready; each reading -> ack + recommendation; a readings frame -> an ack
per reading + the recommendation). Any token is accepted.
It is a raw ASGI app under uvicorn (no framework, no database, no model), so nearly all the CPU a load
run costs on this side is the generator's. Never imports ``app``; it lives here, not in ``clients``,
because clients never import the web layer (``tests/test_clients_architecture.py``).
"""

from __future__ import annotations

import argparse
import itertools
import json
from collections.abc import Awaitable, Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

CANNED_PATH = Path(__file__).with_name("fake_service_answers.json")

Scope = dict[str, Any]
Message = dict[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]

_JSON_HEADERS = [(b"content-type", b"application/json")]


def load_canned(path: Path = CANNED_PATH) -> dict[str, Any]:
    data: dict[str, Any] = json.loads(path.read_text())
    return data


class FakeService:
    """The ASGI app: canned answers with the request's ids and seqs patched in."""

    def __init__(self, canned: dict[str, Any] | None = None) -> None:
        self.canned = canned or load_canned()
        self._ids = itertools.count()
        self.readings_answered = 0
        # the client connections (host, port) each session's readings came on: the load test's affinity
        self.reading_connections: dict[str, set[tuple[str, int]]] = {}

    def _session(self) -> dict[str, Any]:
        session = dict(self.canned["session"])
        session["id"] = f"ses_fake{next(self._ids):08d}"
        session["created_at"] = session["updated_at"] = _now()
        return session

    def ingest(self, session_id: str, readings: list[dict[str, Any]]) -> dict[str, Any]:
        last = readings[-1]
        answer = dict(self.canned["ingest"])
        answer["accepted"] = len(readings)
        answer["last_seq"] = last["seq"]
        answer["readings"] = [{"seq": r["seq"], "duplicate": False, "quality_flags": []} for r in readings]
        answer["recommendation"] = self._recommendation(session_id, last["seq"], last.get("time"))
        self.readings_answered += len(readings)
        return answer

    def _recommendation(self, session_id: str, seq: int, reading_time: str | None) -> dict[str, Any]:
        rec = dict(self.canned["ingest"]["recommendation"])
        rec["session_id"], rec["after_seq"] = session_id, seq
        rec["id"] = f"rec_fake{next(self._ids):08d}"
        rec["created_at"] = _now()
        if reading_time is not None:
            rec["reading_time"] = reading_time
        return rec

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            await self._http(scope, receive, send)
        elif scope["type"] == "websocket":
            await self._websocket(scope, receive, send)
        elif scope["type"] == "lifespan":
            while (await receive())["type"] != "lifespan.shutdown":
                await send({"type": "lifespan.startup.complete"})
            await send({"type": "lifespan.shutdown.complete"})

    async def _http(self, scope: Scope, receive: Receive, send: Send) -> None:
        body = b""
        while True:
            message = await receive()
            body += message.get("body", b"")
            if not message.get("more_body"):
                break
        method, parts = scope["method"], scope["path"].strip("/").split("/")
        answer: dict[str, Any]
        status, answer = 404, {"error": "not_found", "detail": "no such route", "field": None}
        if method == "GET" and parts == ["readyz"]:
            status, answer = 200, self.canned["readyz"]
        elif method == "GET" and parts == ["fake", "reading-connections"]:
            counts = [len(c) for c in self.reading_connections.values()]
            status, answer = 200, {"sessions": len(counts), "max_per_session": max(counts, default=0)}
        elif method == "POST" and parts == ["v1", "sessions"]:
            status, answer = 201, self._session()
        elif method == "POST" and len(parts) == 4 and parts[:2] == ["v1", "sessions"]:
            payload = json.loads(body)
            if parts[3] == "readings":
                client = scope.get("client") or ("", 0)
                self.reading_connections.setdefault(parts[2], set()).add((client[0], client[1]))
                status, answer = 200, self.ingest(parts[2], payload["readings"])
            elif parts[3] == "infusions":
                status = 201
                answer = {"id": f"inf_fake{next(self._ids):08d}", "session_id": parts[2],
                          "rate_ml_min": float(payload["rate_ml_min"]), "started_at": _now(),
                          "by": payload.get("by"), "recommendation_id": payload.get("recommendation_id"),
                          "created_at": _now()}  # fmt: skip
        raw = json.dumps(answer).encode()
        headers = [*_JSON_HEADERS, (b"content-length", str(len(raw)).encode())]
        await send({"type": "http.response.start", "status": status, "headers": headers})
        await send({"type": "http.response.body", "body": raw})

    async def _websocket(self, scope: Scope, receive: Receive, send: Send) -> None:
        session_id = scope["path"].strip("/").split("/")[2]
        if (await receive())["type"] != "websocket.connect":
            return
        await send({"type": "websocket.accept"})
        authed = False
        while True:
            message = await receive()
            if message["type"] == "websocket.disconnect":
                return
            frame = json.loads(message.get("text") or message.get("bytes") or b"{}")
            if not authed:
                if frame.get("type") != "auth":
                    await send({"type": "websocket.close", "code": 1008})
                    return
                authed = True
                ready = {
                    **self.canned["ws_ready"],
                    "session_id": session_id,
                    "last_seq": frame.get("since_seq"),
                }
                await send({"type": "websocket.send", "text": json.dumps(ready)})
                continue
            if frame.get("type") == "readings":  # a batch: an ack per reading, then the recommendation
                batch = frame["readings"]
            elif frame.get("type") == "reading":
                batch = [frame]
            else:
                continue
            for reading in batch:
                await send({"type": "websocket.send", "text": json.dumps({**self.canned["ws_ack"], "seq": reading["seq"]})})
            seq = batch[-1]["seq"]
            rec = {"type": "recommendation", "seq": seq,
                   "recommendation": self._recommendation(session_id, seq, batch[-1].get("time"))}  # fmt: skip
            self.readings_answered += len(batch)
            await send({"type": "websocket.send", "text": json.dumps(rec)})


def _now() -> str:
    return datetime.now(UTC).isoformat().replace("+00:00", "Z")


def main(argv: list[str] | None = None) -> None:
    import uvicorn

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--host", default="127.0.0.1", choices=["127.0.0.1", "localhost", "::1"])
    args = parser.parse_args(argv)
    uvicorn.run(FakeService(), host=args.host, port=args.port, log_level="warning", access_log=False,
                backlog=4096, ws_max_size=2**22)  # fmt: skip


if __name__ == "__main__":
    main()

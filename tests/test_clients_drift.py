"""The clients' models against the service's own schemas: a change on either side that breaks the wire fails here.

The clients keep models of their own (``clients/bedside/types.py``, ``clients/stream/frames.py``) so
they never import ``app``; this test may. It walks the client's call table (``clients/bedside/calls.py``)
and, for every call:

* the route and its query parameters exist in the served ``/openapi.json``, and the JSON body the
  client sends validates against the route's request schema;
* every field the client's answer model reads exists in the route's response schema, a field the
  client requires is required there, a field the service may send as null is accepted as null, and the
  values the schema allows (its types, enums, formats) are accepted by the client; nested records are
  followed the same way.

WebSocket frames are not in the OpenAPI document. Each client frame is checked the same way against
the service's frame model with the same ``type`` among what ``app/schemas/stream.py`` exports (a
model, or a union of models joined by ``type``, read through their JSON schema: the serialization
schema, or the declared one where a custom serializer hides the fields); a frame the server module does
not model (main before the typed frames) is checked against its field list in docs/API.md. The frames the client sends
(auth, reading) must validate against the server's frame schemas.
"""

from __future__ import annotations

import inspect
import json
import re
import tempfile
import typing
from collections.abc import Iterator
from datetime import UTC, datetime
from functools import cache
from pathlib import Path
from types import NoneType, UnionType
from typing import Annotated, Any

import pytest
from fastapi.testclient import TestClient
from jsonschema import Draft202012Validator
from pydantic import BaseModel, TypeAdapter, ValidationError
from pydantic.fields import FieldInfo

import app.schemas.stream as server_stream
from app.main import create_app
from app.settings import Settings
from clients.bedside import calls
from clients.bedside import types as client_types
from clients.bedside.calls import Call
from clients.bedside.types import ReadingIn, Wire
from clients.stream import client as stream_client
from clients.stream import frames as client_frames

Schema = dict[str, Any]
API_DOC = Path(__file__).resolve().parents[1] / "docs" / "API.md"
T0 = datetime(2026, 12, 13, 9, 0, tzinfo=UTC)

# One value per parameter name of the functions in clients/bedside/calls.py (each valid for the service).
PLACEHOLDERS: dict[str, Any] = {
    "session_id": "ses_1", "job_id": "job_1", "alarm_id": "alm_1", "token_id": "tok_1",
    "patient_label": "bed 4", "weight_kg": 40.0, "options": {"controller": "q", "target_map_mmhg": 75.0},
    "changes": {"target_map_mmhg": 75.0, "floor_map_mmhg": 55.0}, "mode": "closed_loop", "by": "dr. a",
    "reason": "pump attached", "readings": [ReadingIn(3, T0, 71.5, 20.0), ReadingIn(4, T0, 72.0, None)],
    "since_seq": 19, "limit": 10, "offset": 0, "status": "open", "rate_ml_min": 35.0,
    "recommendation_id": "rec_1", "started_at": T0, "epochs": 2, "window_min": 30.0, "active_only": True,
    "silence_min": 5.0, "fmt": "json", "role": "device", "label": "pump 3", "before_id": 5,
}  # fmt: skip


# --------------------------------------------------------------------------------------------------
# The server's schemas
# --------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def spec() -> Iterator[Schema]:
    app = create_app(Settings(data_dir=Path(tempfile.mkdtemp(prefix="rdss-drift-")) / "var"))
    response = TestClient(app).get("/openapi.json")  # the document as served (no lifespan needed)
    assert response.status_code == 200
    yield response.json()


def _resolve(schema: Schema, root: Schema) -> Schema:
    while "$ref" in schema:
        target: Any = root
        for part in schema["$ref"].removeprefix("#/").split("/"):
            target = target[part]
        schema = target
    if "allOf" in schema and len(schema["allOf"]) == 1:
        return _resolve(schema["allOf"][0], root)
    return schema


def _options(schema: Schema, root: Schema) -> list[Schema]:
    """The alternatives of a schema (anyOf / oneOf / a list of types), each resolved."""
    schema = _resolve(schema, root)
    for key in ("anyOf", "oneOf"):
        if key in schema:
            return [option for part in schema[key] for option in _options(part, root)]
    if isinstance(schema.get("type"), list):
        return [{**schema, "type": kind} for kind in schema["type"]]
    return [schema]


def _frame_tag(schema: Schema, root: Schema) -> str | None:
    tag = _resolve(schema.get("properties", {}).get("type", {}), root)  # a Literal, or a one-member enum
    if "const" in tag:
        return str(tag["const"])
    enum = tag.get("enum")
    return str(enum[0]) if isinstance(enum, list) and len(enum) == 1 else None


def _walk(node: Any) -> Iterator[Schema]:
    if isinstance(node, dict):
        yield node
        for value in node.values():
            yield from _walk(value)
    elif isinstance(node, list):
        for value in node:
            yield from _walk(value)


@cache
def _server_frames(mode: str) -> dict[str, tuple[Schema, Schema]]:
    """``type`` -> (frame schema, its root document) for every frame ``app.schemas.stream`` exports."""
    found: dict[str, tuple[Schema, Schema]] = {}
    for name, value in vars(server_stream).items():
        if name.startswith("_") or inspect.ismodule(value):
            continue
        try:
            if isinstance(value, type) and issubclass(value, BaseModel):
                document = value.model_json_schema(mode=mode)  # type: ignore[arg-type]
            elif isinstance(value, type):
                continue
            else:  # a union of frames (a type alias); anything else is no schema and is passed over
                document = TypeAdapter(value).json_schema(mode=mode)  # type: ignore[arg-type]
        except Exception:
            continue
        for node in _walk(document):
            tag = _frame_tag(node, document) if isinstance(node.get("properties"), dict) else None
            if tag is not None:
                found.setdefault(tag, (node, document))
    return found


# --------------------------------------------------------------------------------------------------
# Comparing a client model with a schema
# --------------------------------------------------------------------------------------------------


def _field_type(field: FieldInfo) -> Any:
    if not field.metadata:
        return field.annotation
    return Annotated[(field.annotation, *field.metadata)]  # type: ignore[valid-type]


def _core(tp: Any) -> Any:
    """The type under Annotated and without None (``Annotated[X | None, ...]`` -> ``X``)."""
    while typing.get_origin(tp) is Annotated:
        tp = typing.get_args(tp)[0]
    if typing.get_origin(tp) in (typing.Union, UnionType):
        rest = [arg for arg in typing.get_args(tp) if arg is not NoneType]
        if len(rest) == 1:
            return _core(rest[0])
    return tp


def _accepts(tp: Any, value: Any) -> bool:
    try:
        TypeAdapter(tp).validate_python(value)
    except ValidationError:
        return False
    return True


def _samples(schema: Schema) -> list[Any]:
    """JSON values the schema allows, one per kind it names (all enum members)."""
    if "const" in schema:
        return [schema["const"]]
    if "enum" in schema:
        return list(schema["enum"])
    kind = schema.get("type")
    if kind == "string":
        if schema.get("format") == "date-time":
            return ["2026-12-13T09:00:00Z", "2026-12-13T10:00:00.250000+01:00"]
        return ["text"]
    if kind == "integer":
        return [0, 41]
    if kind == "number":
        return [1.5, 40]  # a JSON number may be written as an integer
    if kind == "boolean":
        return [True, False]
    return ["text", 1, 2.5, True, {}, []]  # no type: anything


class Drift:
    def __init__(self, root: Schema) -> None:
        self.root = root
        self.problems: list[str] = []
        self.models: set[type[BaseModel]] = set()

    def model(self, model: type[BaseModel], schema: Schema, where: str) -> None:
        schema = _resolve(schema, self.root)
        for cls in model.__mro__:  # a parametrized generic (Page[Session]) counts for Page and its bases
            if isinstance(cls, type) and issubclass(cls, BaseModel) and cls is not BaseModel:
                self.models.add(cls.__pydantic_generic_metadata__["origin"] or cls)
        served = schema.get("properties")
        if schema.get("type") != "object" or served is None:
            self.problems.append(f"{where}: the client reads an object, the service sends {schema}")
            return
        required = set(schema.get("required", []))
        for name, field in model.model_fields.items():
            key = field.alias or name
            if key not in served:
                self.problems.append(f"{where}.{key}: read by the client, not in the service's schema")
                continue
            if field.is_required() and key not in required:
                self.problems.append(f"{where}.{key}: required by the client, optional in the service")
            self.value(_field_type(field), served[key], f"{where}.{key}")

    def value(self, tp: Any, schema: Schema, where: str) -> None:
        options = _options(schema, self.root)
        if any(option.get("type") == "null" for option in options) and not _accepts(tp, None):
            self.problems.append(f"{where}: the service may send null, the client refuses it")
        core = _core(tp)
        for option in (o for o in options if o.get("type") != "null"):
            if isinstance(core, type) and issubclass(core, BaseModel):
                self.model(core, option, where)
            elif typing.get_origin(core) is list:
                if option.get("type") != "array":
                    self.problems.append(f"{where}: the client reads a list, the service sends {option}")
                else:
                    self.value(typing.get_args(core)[0], option.get("items", {}), f"{where}[]")
            elif core is dict or typing.get_origin(core) is dict:
                if option.get("type") != "object":
                    self.problems.append(f"{where}: the client reads an object, the service sends {option}")
            else:
                refused = [v for v in _samples(option) if not _accepts(tp, v)]
                if refused:
                    self.problems.append(f"{where}: the service may send {refused!r}, the client refuses it")


def _invalid(payload: Any, schema: Schema, root: Schema) -> list[str]:
    document = {key: root[key] for key in ("$defs", "components") if key in root}
    validator = Draft202012Validator({**document, **schema})
    return [
        f"{'.'.join(map(str, e.absolute_path)) or '<root>'}: {e.message}"
        for e in validator.iter_errors(payload)
    ]


# --------------------------------------------------------------------------------------------------
# HTTP: every call of the client's call table
# --------------------------------------------------------------------------------------------------


def _client_calls() -> list[tuple[str, Call[Any], Any]]:
    """(name, the call with placeholder arguments, the type its answer is read as)."""
    out = []
    for name, fn in inspect.getmembers(calls, inspect.isfunction):
        if fn.__module__ != calls.__name__:
            continue
        hints = typing.get_type_hints(fn)
        if typing.get_origin(hints.get("return")) is not Call:
            continue
        missing = [p for p in inspect.signature(fn).parameters if p not in PLACEHOLDERS]
        assert not missing, f"calls.{name}: add a placeholder for {missing} to PLACEHOLDERS"
        kwargs = {p: PLACEHOLDERS[p] for p in inspect.signature(fn).parameters}
        out.append((name, fn(**kwargs), typing.get_args(hints["return"])[0]))
    return out


def _operation(spec: Schema, call: Call[Any]) -> tuple[str, Schema] | None:
    matches = [
        (template, ops[call.method.lower()])
        for template, ops in spec["paths"].items()
        if call.method.lower() in ops and re.fullmatch(re.sub(r"\{[^}]+\}", "[^/]+", template), call.path)
    ]
    return min(matches, key=lambda m: m[0].count("{")) if matches else None


def _json_answer(operation: Schema) -> Schema | None:
    for status, response in sorted(operation["responses"].items()):
        if status.startswith("2"):
            return response.get("content", {}).get("application/json", {}).get("schema")
    return None


def test_the_call_table_is_walked_whole() -> None:
    names = {name for name, _, _ in _client_calls()}
    assert {"create_session", "post_readings", "history_json", "audit", "create_token"} <= names
    assert len(names) >= 25


def test_every_call_exists_and_sends_what_the_service_accepts(spec: Schema) -> None:
    problems = []
    for name, call, _ in _client_calls():
        found = _operation(spec, call)
        if found is None:
            problems.append(f"calls.{name}: {call.method} {call.path} is not a route of the service")
            continue
        template, operation = found
        known = {p["name"] for p in operation.get("parameters", []) if p["in"] == "query"}
        problems += [
            f"calls.{name}: query parameter {q!r} unknown to {template}"
            for q in call.params
            if q not in known
        ]
        body = operation.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
        if call.json is not None and body is None:
            problems.append(f"calls.{name}: sends a body, {call.method} {template} takes none")
        elif body is not None:
            payload = json.loads(json.dumps(call.json if call.json is not None else {}))
            problems += [f"calls.{name} body {p}" for p in _invalid(payload, body, spec)]
    assert problems == [], "\n".join(problems)


def test_every_answer_model_matches_the_served_schema(spec: Schema) -> None:
    drift = Drift(spec)
    for name, call, answer in _client_calls():
        found = _operation(spec, call)
        schema = None if found is None else _json_answer(found[1])
        core = _core(answer)
        if typing.get_origin(core) is list:  # read from the answer's items
            core, schema = (
                typing.get_args(core)[0],
                _resolve(schema or {}, spec).get("properties", {}).get("items"),
            )
            schema = None if schema is None else _resolve(schema, spec).get("items")
        if isinstance(core, type) and issubclass(core, BaseModel):
            assert schema is not None, f"calls.{name}: no JSON answer schema for {call.method} {call.path}"
            drift.model(core, schema, f"calls.{name} -> {core.__name__}")
    assert drift.problems == [], "\n".join(drift.problems)
    records = {
        cls for cls in vars(client_types).values()
        if isinstance(cls, type) and issubclass(cls, Wire) and cls.__module__ == client_types.__name__
    }  # fmt: skip
    unchecked = sorted(cls.__name__ for cls in records - drift.models - {Wire, client_types.Coded})
    assert unchecked == [], f"client records no call reads (so never checked here): {unchecked}"


# --------------------------------------------------------------------------------------------------
# WebSocket frames
# --------------------------------------------------------------------------------------------------


def _documented_frames() -> dict[str, set[str]]:
    """``type`` -> field names of each frame in docs/API.md's WebSocket section."""
    text = API_DOC.read_text()
    section = text[text.index("## WebSocket") :]
    frames: dict[str, set[str]] = {}
    for match in re.finditer(r'\{"type": "(\w+)"(.*?)\}`', section):
        frames.setdefault(match.group(1), set()).update(re.findall(r'"(\w+)"', match.group(2)))
    return frames


def _component(spec: Schema, documented_type: str) -> Schema:
    return {"$ref": f"#/components/schemas/{documented_type}Out"}


def _served_out_frames() -> dict[str, tuple[Schema, Schema]]:
    """What the server sends: a frame's serialization schema, or its declared (validation) schema where
    a custom serializer hides the fields from the former."""
    return {**_server_frames("validation"), **_server_frames("serialization")}


def test_every_frame_the_client_reads_matches_the_server(spec: Schema) -> None:
    served = _served_out_frames()
    documented = _documented_frames()
    problems = []
    for tag, model in client_frames.FRAME_TYPES.items():
        if tag in served:
            schema, root = served[tag]
            drift = Drift(root)
            drift.model(model, schema, f"{model.__name__}")
            problems += drift.problems
            continue
        assert tag in documented, (
            f"frame {tag!r}: neither modelled in app/schemas/stream.py nor in docs/API.md"
        )
        fields = {field.alias or name for name, field in model.model_fields.items()} - {"type"}
        problems += [
            f"{model.__name__}.{f}: read by the client, not in docs/API.md" for f in fields - documented[tag]
        ]
        for name, field in model.model_fields.items():  # a nested record: the HTTP schema of the same name
            core = _core(_field_type(field))
            if isinstance(core, type) and issubclass(core, BaseModel):
                drift = Drift(spec)
                drift.model(core, _component(spec, core.__name__), f"{model.__name__}.{name}")
                problems += drift.problems
    assert problems == [], "\n".join(problems)


def test_the_frames_the_client_sends_validate_against_the_server() -> None:
    served = _server_frames("validation")
    sent = {
        "auth": [stream_client._auth_frame("tok", None), stream_client._auth_frame("tok", 41)],
        "reading": [
            stream_client._reading_frame(ReadingIn(7, T0, 71.5, 20.0)),
            stream_client._reading_frame(ReadingIn(8, T0, 72.0, None)),
        ],
    }
    problems = []
    for tag, frames in sent.items():
        assert tag in served, f"the server module models no {tag!r} frame"
        schema, root = served[tag]
        for frame in frames:
            problems += [f"{tag}: {p}" for p in _invalid(json.loads(frame), schema, root)]
    assert problems == [], "\n".join(problems)

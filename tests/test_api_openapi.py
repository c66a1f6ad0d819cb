"""The OpenAPI document: every operation documents examples, and every example matches its schema."""

from __future__ import annotations

import copy
import re
import tempfile
from collections.abc import Iterator
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from jsonschema import Draft202012Validator, FormatChecker

from app.api.openapi import _schema_models
from app.main import create_app
from app.runtime.clock import ManualClock
from app.settings import Settings
from tests.conftest import T0, new_session, post, reading

HTTP_METHODS = {"get", "post", "put", "patch", "delete"}
RFC3339_UTC = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d(\.\d+)?Z")
UTC_TIMES = FormatChecker(formats=())


@UTC_TIMES.checks("date-time")
def _rfc3339_utc(value: object) -> bool:
    """Example times are RFC 3339 in UTC with a trailing Z, as the service writes them."""
    return not isinstance(value, str) or RFC3339_UTC.fullmatch(value) is not None


@pytest.fixture(scope="module")
def spec() -> Iterator[dict[str, Any]]:
    app = create_app(Settings(data_dir=Path(tempfile.mkdtemp(prefix="rdss-openapi-")) / "var"))
    response = TestClient(app).get("/openapi.json")  # the document as served (no lifespan needed)
    assert response.status_code == 200
    yield response.json()


def operations(spec: dict[str, Any]) -> Iterator[tuple[str, dict[str, Any]]]:
    for path, item in spec["paths"].items():
        for method, operation in item.items():
            if method in HTTP_METHODS:
                yield f"{method.upper()} {path}", operation


def resolve(spec: dict[str, Any], schema: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in schema:
        schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    return schema


def media_examples(spec: dict[str, Any], media: dict[str, Any]) -> list[Any]:
    """What a reader of the document sees: named examples, a single example, or the schema's examples."""
    found = [named["value"] for named in media.get("examples", {}).values()]
    if "example" in media:
        found.append(media["example"])
    return found + list(resolve(spec, media.get("schema", {})).get("examples", []))


def validator(spec: dict[str, Any], schema: dict[str, Any]) -> Draft202012Validator:
    # "#/components/schemas/..." references resolve inside the validated document.
    return Draft202012Validator({**schema, "components": spec["components"]}, format_checker=UTC_TIMES)


def all_examples(spec: dict[str, Any]) -> Iterator[tuple[str, dict[str, Any], Any]]:
    """(where, schema, example) for every example in the document."""
    for name, component in spec["components"]["schemas"].items():
        for i, example in enumerate(component.get("examples", [])):
            yield f"components.{name}.examples[{i}]", {"$ref": f"#/components/schemas/{name}"}, example
    for where, operation in operations(spec):
        bodies = [("requestBody", operation.get("requestBody", {}))]
        bodies += [(f"responses.{status}", r) for status, r in operation["responses"].items()]
        for part, holder in bodies:
            for media_type, media in holder.get("content", {}).items():
                for i, example in enumerate(media_examples(spec, media)):
                    yield f"{where} {part} {media_type} [{i}]", media.get("schema", {}), example
        for param in operation.get("parameters", []):
            for key, named in param.get("examples", {}).items():
                yield f"{where} parameter {param['name']} {key}", param["schema"], named["value"]


def test_every_operation_documents_a_success_example(spec: dict[str, Any]) -> None:
    for where, operation in operations(spec):
        status = min(s for s in operation["responses"] if s.startswith("2"))
        content = operation["responses"][status].get("content", {})
        if status == "204":
            assert not content, where
            continue
        assert content, where
        for media_type, media in content.items():
            assert media_examples(spec, media), f"{where} {status} {media_type} has no example"


def test_every_request_body_and_parameter_has_an_example(spec: dict[str, Any]) -> None:
    bodies = 0
    for where, operation in operations(spec):
        for media_type, media in operation.get("requestBody", {}).get("content", {}).items():
            bodies += 1
            assert media_examples(spec, media), f"{where} {media_type} body has no example"
        for param in operation.get("parameters", []):
            assert param.get("examples"), f"{where} parameter {param['name']} has no example"
    assert bodies >= 9  # sessions (create, patch, mode, grants), readings, infusions, fine-tunes, ack, tokens


def test_every_error_response_shows_the_error_shape(spec: dict[str, Any]) -> None:
    error_schema = {"$ref": "#/components/schemas/ErrorBody"}
    for where, operation in operations(spec):
        documented = {s for s in operation["responses"] if s[0] in "45"}
        if where.startswith("GET /healthz") or where.startswith("GET /readyz"):
            continue  # no auth, no body: only readiness can fail, in its own Health shape
        assert {"401", "403", "404", "409", "422"} <= documented, where
        for status in documented:
            media = operation["responses"][status]["content"]["application/json"]
            assert media["schema"] == error_schema, (where, status)
            examples = [named["value"] for named in media["examples"].values()]
            assert examples, (where, status)
            for example in examples:
                assert set(example) == {"error", "detail", "field"}, (where, status)
                assert not list(validator(spec, error_schema).iter_errors(example)), (where, status)
    not_found = spec["paths"]["/v1/sessions/{session_id}"]["get"]["responses"]["404"]
    assert not_found["content"]["application/json"]["examples"]["not_found"]["value"]["error"] == "not_found"


def test_every_example_validates_against_its_schema(spec: dict[str, Any]) -> None:
    checked = 0
    for where, schema, example in all_examples(spec):
        if not schema:
            continue
        errors = [
            f"{'.'.join(map(str, e.absolute_path))}: {e.message}"
            for e in validator(spec, schema).iter_errors(example)
        ]
        assert not errors, f"{where}: {errors}"
        checked += 1
    assert checked > 100


def test_examples_keep_their_nulls_and_the_validator_catches_a_broken_one(spec: dict[str, Any]) -> None:
    session = spec["components"]["schemas"]["SessionOut"]["examples"][0]
    assert session["closed_at"] is None and session["safety"]["max_rate_ml_min"] is None
    schema = {"$ref": "#/components/schemas/SessionOut"}
    stripped = {k: v for k, v in session.items() if v is not None}  # what exclude_none would have served
    assert list(validator(spec, schema).iter_errors(stripped))
    wrong_time = {**session, "created_at": "2026-12-13T10:00:00+01:00"}
    assert list(validator(spec, schema).iter_errors(wrong_time))
    nan_map = copy.deepcopy(spec["components"]["schemas"]["ReadingBatch"]["examples"][0])
    nan_map["readings"][0]["map_mmhg"] = "NaN"
    assert list(validator(spec, {"$ref": "#/components/schemas/ReadingBatch"}).iter_errors(nan_map))


def test_examples_pass_the_models_cross_field_validators(spec: dict[str, Any]) -> None:
    """JSON Schema cannot say floor < target; the pydantic models can: every example passes them too."""
    models = {model.__name__: model for model in _schema_models()}
    checked = 0
    for _, schema, example in all_examples(spec):
        name = schema.get("$ref", "").rsplit("/", 1)[-1]
        if name in models:
            models[name].model_validate(example)
            checked += 1
    assert checked > 50
    session_create = spec["paths"]["/v1/sessions"]["post"]["requestBody"]["content"]["application/json"]
    full = session_create["examples"]["full"]["value"]
    assert (full["target_map_mmhg"], full["floor_map_mmhg"], full["confidence"]) == (80.0, 60.0, 0.95)
    assert (full["u_max_ml_min"], full["sample_interval_s"], full["fine_tune"]["epochs"]) == (100.0, 6.0, 12)


def test_a_served_history_export_matches_its_documented_schema(
    client: TestClient, admin: dict[str, str], clock: ManualClock, spec: dict[str, Any]
) -> None:
    """The history route returns a raw Response, so FastAPI never checks it: check it here, with nulls."""
    session = new_session(client, admin)
    clock.set(T0 + timedelta(seconds=6 * 19))  # the readings below are not in the future
    assert (
        post(client, session["id"], admin, [reading(i, 70.0 - 0.3 * i) for i in range(20)]).status_code == 200
    )
    infusion = {"rate_ml_min": 25.0, "by": "nurse b", "recommendation_id": None}
    assert (
        client.post(f"/v1/sessions/{session['id']}/infusions", json=infusion, headers=admin).status_code
        == 201
    )
    export = client.get(f"/v1/sessions/{session['id']}/history?format=json", headers=admin).json()
    assert export["recommendations"] and export["infusions"] and export["model_versions"]
    errors = list(validator(spec, {"$ref": "#/components/schemas/HistoryExport"}).iter_errors(export))
    assert not errors, [e.message for e in errors]


def test_every_bound_reaches_the_document_as_json_schema(spec: dict[str, Any]) -> None:
    """A pydantic bound that misses its type shows up as a raw "ge"/"le" key: clients and schemathesis
    cannot see it, and a schema-valid request is refused (it happened to fine_tune.seed)."""
    raw: list[str] = []

    def walk(node: Any, path: str) -> None:
        if isinstance(node, dict):
            raw.extend(f"{path}/{k}" for k in ("ge", "le", "gt", "lt") if k in node)
            for key, value in node.items():
                walk(value, f"{path}/{key}")
        elif isinstance(node, list):
            for i, value in enumerate(node):
                walk(value, f"{path}[{i}]")

    walk(spec, "")
    assert raw == []

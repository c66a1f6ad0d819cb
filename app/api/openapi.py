"""The OpenAPI document with its examples intact.

FastAPI serialises the document with ``exclude_none=True``, which also deletes every ``null`` inside an
example: a required nullable field (``closed_at``, ``recommendation``) then goes missing and the example
no longer matches its own schema. This puts the examples back exactly as written in app/schemas and on
the routes (tests/test_api_openapi.py validates each against its schema).
"""

from __future__ import annotations

from typing import Any

import fastapi.routing
from fastapi import FastAPI
from fastapi.encoders import jsonable_encoder
from fastapi.routing import APIRoute
from pydantic import BaseModel

from app.schemas.base import Out, Strict


def install(app: FastAPI) -> None:
    generate = app.openapi

    def openapi() -> dict[str, Any]:
        return restore_examples(app, generate())  # FastAPI caches the document; restoring is idempotent

    app.openapi = openapi  # type: ignore[method-assign]


def restore_examples(app: FastAPI, spec: dict[str, Any]) -> dict[str, Any]:
    _advertise_limits(app, spec)
    models = {model.__name__: model for model in _schema_models()}
    for component in spec.get("components", {}).get("schemas", {}).values():
        model = models.get(component.get("title", ""))
        examples = _model_examples(model) if model is not None else None
        if examples:
            component["examples"] = jsonable_encoder(examples)
    for route in _api_routes(app):
        if route.include_in_schema:
            for method in route.methods:
                _restore_operation(route, spec["paths"][route.path_format][method.lower()])
    return spec


def _advertise_limits(app: FastAPI, spec: dict[str, Any]) -> None:
    """The schema's static bound (10 000) is the ceiling; the document shows the limit this server applies."""
    settings = getattr(app.state, "settings", None)
    batch = spec.get("components", {}).get("schemas", {}).get("ReadingBatch")
    if settings is not None and batch is not None:
        batch["properties"]["readings"]["maxItems"] = settings.max_batch_readings


def _api_routes(app: FastAPI) -> list[Any]:
    """The HTTP routes with their effective (router-merged) responses, as FastAPI's own generator sees them."""
    iter_route_contexts = getattr(fastapi.routing, "iter_route_contexts", None)
    if iter_route_contexts is None:  # FastAPI before included routers became lazy
        return [route for route in app.routes if isinstance(route, APIRoute)]
    return [ctx for ctx in iter_route_contexts(app.routes) if isinstance(ctx.original_route, APIRoute)]


def _restore_operation(route: Any, operation: dict[str, Any]) -> None:
    for status, response in route.responses.items():
        for media, content in response.get("content", {}).items():
            if "examples" in content:
                target = operation["responses"][str(status)]["content"][media]
                target["examples"] = jsonable_encoder(content["examples"])
    body_examples = route.body_field.field_info.openapi_examples if route.body_field else None
    if body_examples:
        for content in operation["requestBody"]["content"].values():
            content["examples"] = jsonable_encoder(body_examples)


def _model_examples(model: type[BaseModel]) -> list[Any] | None:
    extra = model.model_config.get("json_schema_extra")
    return extra.get("examples") if isinstance(extra, dict) else None  # type: ignore[return-value]


def _schema_models() -> list[type[BaseModel]]:
    found: list[type[BaseModel]] = []
    pending: list[type[BaseModel]] = [Out, Strict]
    while pending:
        model = pending.pop()
        found.append(model)
        pending.extend(model.__subclasses__())
    return found

"""The OpenAPI document: bodies parsed by hand, and the answers that layers outside the routes give.

Routes whose bodies are "one item or a batch" take ``Request`` and decode the
body themselves (see :mod:`service.api.body`), so FastAPI cannot see their body
schema.  Each one declares its accepted models with :func:`body_of`, and
:func:`install` adds those models' JSON schemas to ``components.schemas``.

Some answers come from outside a route's own code, so FastAPI cannot list them
either; :func:`install` adds them to every operation they can happen on:

* 413 on every operation that takes a body (:class:`~service.api.middleware.BodyLimit`).

Routes declare the other two with the shared entries here: :data:`API_KEY`
(401, routes behind :func:`~service.api.auth.require_api_key`) and
:data:`STORE_UNAVAILABLE` (503, routes that read or write the store, whose
failures :mod:`service.api.errors` answers with 503).
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from service import wire

REF = "#/components/schemas/{model}"

#: ``responses=`` entry of every route that reads or writes the store
STORE_UNAVAILABLE: dict[int | str, dict[str, Any]] = {
    503: {
        "description": (
            "the store cannot answer: `store_unavailable` (I/O error, full disk) or `store_read_only` "
            "(a write while the database is not writable; reads go on); `Retry-After` says when to try again"
        )
    }
}
#: ``responses=`` entry of every route behind the API key
API_KEY: dict[int | str, dict[str, Any]] = {
    401: {"description": "`Authorization: Bearer <key>` missing or wrong (only when an API key is set)"}
}
_TOO_LARGE = {"description": "body over `api.max_body_bytes`"}

#: every model a hand-parsed body may be
BODY_MODELS: tuple[type[BaseModel], ...] = (
    wire.Observation,
    wire.ObservationBatch,
    wire.LocalizeQuery,
    wire.LocalizeBatch,
    wire.TrainRequest,
    wire.DistanceQuery,
)


def body_of(*models: type[BaseModel], required: bool = True) -> dict[str, Any]:
    """``openapi_extra`` declaring a JSON body that is one of ``models``."""
    refs = [{"$ref": REF.format(model=m.__name__)} for m in models]
    schema = refs[0] if len(refs) == 1 else {"oneOf": refs}
    return {"requestBody": {"required": required, "content": {"application/json": {"schema": schema}}}}


def install(app: FastAPI) -> None:
    """Make ``app.openapi()`` include the schemas of :data:`BODY_MODELS`."""

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            doc = get_openapi(title=app.title, version=app.version, description=app.description, routes=app.routes)
            _, defs = models_json_schema([(m, "validation") for m in BODY_MODELS], ref_template=REF)
            schemas = doc.setdefault("components", {}).setdefault("schemas", {})
            for name, schema in defs.get("$defs", {}).items():
                schemas.setdefault(name, schema)
            _add_outer_answers(doc)
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]


def _add_outer_answers(doc: dict[str, Any]) -> None:
    """Add 413 (body over the limit) to every operation of ``doc`` that takes a body."""
    for operations in doc["paths"].values():
        for operation in operations.values():
            if "requestBody" in operation:
                operation.setdefault("responses", {}).setdefault("413", _TOO_LARGE)

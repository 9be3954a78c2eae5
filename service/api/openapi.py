"""OpenAPI for routes whose bodies are parsed by hand ("one item or a batch").

Those routes take ``Request`` and decode the body themselves (see
:mod:`service.api.body`), so FastAPI cannot see their body schema.  Each one
declares its accepted models with :func:`body_of`, and :func:`install` adds
those models' JSON schemas to ``components.schemas`` of the generated document.
"""

from __future__ import annotations

from typing import Any

from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from pydantic import BaseModel
from pydantic.json_schema import models_json_schema

from service import wire

REF = "#/components/schemas/{model}"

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
            app.openapi_schema = doc
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]

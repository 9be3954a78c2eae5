"""Dependencies shared by the routes: the runtime's engine, and JSON responses from wire models."""

from __future__ import annotations

from fastapi import Request, Response
from pydantic import BaseModel

from service.engine import Engine


def get_engine(request: Request) -> Engine:
    """The engine of the runtime this app was built over."""
    engine: Engine = request.app.state.runtime.engine
    return engine


def json_response(model: BaseModel, status_code: int = 200) -> Response:
    """``model`` serialised by pydantic-core straight to bytes (no ``jsonable_encoder`` round trip)."""
    return Response(content=model.model_dump_json(), status_code=status_code, media_type="application/json")

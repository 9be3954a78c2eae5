"""Translate errors into HTTP answers, all in FastAPI's validation-error shape.

Every error body is ``{"detail": [{"loc": [where, *field], "msg": ..., "type": ...}]}``
so clients parse one shape: ``where`` is ``"path"`` or ``"query"`` when the
field at fault is a path or query parameter, else ``"body"``; ``field`` is the
core error's dotted field (``observations.3.bearings`` -> ``["observations", 3, "bearings"]``).
That holds for Starlette's own refusals too (404 no such route, 405 wrong
method) and for a bug (500 ``internal_error``, no internals in the body).

Error bodies are :class:`ErrorResponse`: JSON with every non-ASCII character
escaped, because an error may echo the client's input and a lone surrogate
(``"\\ud800"`` is legal JSON text, and not encodable as UTF-8) must not turn
a 422 into a 500.
"""

from __future__ import annotations

import json
import math
import re
from typing import Any

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.core.errors import BearlocError
from service.wire import errors_without_union_tags

_CAMEL = re.compile(r"(?<!^)(?=[A-Z])")


#: ``type`` of the error item for a Starlette refusal whose detail is plain text, by status
_HTTP_TYPES = {404: "not_found", 405: "method_not_allowed"}

#: headers of a 503 (the store cannot write now): try again in a few seconds
_RETRY_AFTER = {"Retry-After": "5"}


class ErrorResponse(JSONResponse):
    """A JSON error body, compact, with every non-ASCII character escaped (see the module docstring)."""

    def render(self, content: Any) -> bytes:
        return json.dumps(content, ensure_ascii=True, allow_nan=False, separators=(",", ":")).encode("ascii")


def error_type(exc: BearlocError) -> str:
    """``InvalidInputError`` -> ``"invalid_input"``: a stable machine-readable kind."""
    name = type(exc).__name__.removesuffix("Error")
    return _CAMEL.sub("_", name).lower()


def field_loc(field: str | None, request: Request) -> list[str | int]:
    """Where ``field`` lives in ``request``: ``["path", "version"]``, ``["body", "queries", 2, "bearings"]``..."""
    if not field:
        return ["body"]
    parts: list[str | int] = [int(p) if p.isdigit() else p for p in field.split(".")]
    root = str(parts[0])
    if root in request.path_params:
        return ["path", *parts]
    if root in request.query_params:
        return ["query", *parts]
    return ["body", *parts]


def detail(loc: list[str | int], msg: str, kind: str) -> dict[str, Any]:
    """The one error body shape."""
    return {"detail": [{"loc": loc, "msg": msg, "type": kind}]}


def validation_error(exc: ValidationError, *, prefix: tuple[str, ...] = ("body",)) -> RequestValidationError:
    """A pydantic error raised while parsing a body by hand, located under ``prefix`` like FastAPI's own."""
    errors = []
    for e in errors_without_union_tags(exc):
        item: dict[str, Any] = {"loc": (*prefix, *e["loc"]), "msg": e["msg"], "type": e["type"]}
        value = e.get("input")
        if isinstance(value, str | int | bool) or (isinstance(value, float) and math.isfinite(value)):
            item["input"] = value  # echo scalars only (never NaN, which JSON cannot carry)
        if "ctx" in e:
            item["ctx"] = {k: str(v) for k, v in e["ctx"].items()}
        errors.append(item)
    return RequestValidationError(errors)


async def request_validation_handler(request: Request, exc: Exception) -> JSONResponse:
    """A request that failed validation -> 422 with FastAPI's body, rendered safely (:class:`ErrorResponse`)."""
    assert isinstance(exc, RequestValidationError)
    return ErrorResponse({"detail": jsonable_encoder(exc.errors())}, status_code=422)


async def http_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """An ``HTTPException`` (ours: 401, 413; Starlette's: 404, 405) -> its status, detail in the one shape."""
    assert isinstance(exc, StarletteHTTPException)
    if isinstance(exc.detail, list):  # already the shape (raised by this service)
        content: dict[str, Any] = {"detail": exc.detail}
    else:
        content = detail(["path"], str(exc.detail), _HTTP_TYPES.get(exc.status_code, "http_error"))
    return ErrorResponse(content, status_code=exc.status_code, headers=exc.headers)


async def internal_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """A bug -> 500 ``internal_error`` in the one shape, without internals (the server logs the traceback)."""
    return ErrorResponse(detail(["body"], "internal error", "internal_error"), status_code=500)


async def bearloc_error_handler(request: Request, exc: Exception) -> JSONResponse:
    """A core error -> its status hint (422 / 404 / 409 / 503) with the field at fault; 503 says when to retry.

    The store's errors are of this family too: ``store_unavailable`` (disk full,
    I/O error) and ``store_read_only`` (file, folder or file system not
    writable; reads keep working and nothing changed), both 503 with
    ``Retry-After``: the store looks for write access again every second or so.
    """
    assert isinstance(exc, BearlocError)
    headers = _RETRY_AFTER if exc.status == 503 else None
    return ErrorResponse(
        detail(field_loc(exc.field, request), exc.message, error_type(exc)), status_code=exc.status, headers=headers
    )


def install(app: FastAPI) -> None:
    """Register the handlers on ``app``."""
    app.add_exception_handler(RequestValidationError, request_validation_handler)
    app.add_exception_handler(StarletteHTTPException, http_error_handler)
    app.add_exception_handler(Exception, internal_error_handler)
    app.add_exception_handler(BearlocError, bearloc_error_handler)

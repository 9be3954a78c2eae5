"""Errors a bearloc client raises, each carrying the server's own reason.

The service answers a refused request with the field at fault and a message
(HTTP: ``{"detail": [{"loc": [..., field], "msg": ...}]}`` or a
:class:`service.wire.ErrorReply`; zenoh: a ``reply_err`` whose body is an
``ErrorReply``).  The client turns both into one exception hierarchy keyed by
the status, so callers can ``except NotReadyError`` without caring which front door
answered.
"""

from __future__ import annotations

import json
from typing import Any

from pydantic import ValidationError

from service.wire import first_complaint


class BearlocClientError(Exception):
    """Base class of every error raised by :mod:`client`.

    Attributes:
        reason: the server's message (or what went wrong on the way).
        status: HTTP-style status code (``None`` when no server answered).
        field: name of the input field at fault, when the server named one.
    """

    def __init__(self, reason: str, *, status: int | None = None, field: str | None = None) -> None:
        super().__init__(reason)
        self.reason = reason
        self.status = status
        self.field = field

    def __str__(self) -> str:
        where = f"{self.field}: " if self.field else ""
        code = f" ({self.status})" if self.status is not None else ""
        return f"{where}{self.reason}{code}"


class TransportError(BearlocClientError):
    """No usable answer came back: connection refused, timeout, no zenoh replier, garbled body."""


class ServiceError(BearlocClientError):
    """The service answered and refused the request; ``status`` says why."""


class InvalidInputError(ServiceError):
    """422: the request was malformed (bad bearings, wrong length, out of range...)."""


class NotFoundError(ServiceError):
    """404: the named thing (model version, route) does not exist."""


class NotReadyError(ServiceError):
    """409: valid request, but the service cannot answer yet (no model trained, no graph)."""


class UnauthorizedError(ServiceError):
    """401/403: the route needs the API key (``Authorization: Bearer``) and it was missing or wrong."""


class PayloadTooLargeError(ServiceError):
    """413: the request body is over the service's size limit."""


_BY_STATUS: dict[int, type[ServiceError]] = {
    401: UnauthorizedError,
    403: UnauthorizedError,
    404: NotFoundError,
    409: NotReadyError,
    413: PayloadTooLargeError,
    422: InvalidInputError,
}


def service_error(status: int, reason: str, field: str | None = None) -> ServiceError:
    """The :class:`ServiceError` subclass for ``status`` (plain ``ServiceError`` for other codes)."""
    return _BY_STATUS.get(status, ServiceError)(reason, status=status, field=field)


def _field_from_loc(loc: Any) -> str | None:
    """The field name in a FastAPI error location such as ``["body", "bearings", 2]``."""
    if not isinstance(loc, list | tuple):
        return None
    parts = [str(p) for p in loc if p not in ("body", "query", "path")]
    return ".".join(parts) if parts else None


def from_body(status: int, body: bytes) -> ServiceError:
    """Parse an error body (any of the shapes the service sends) into a :class:`ServiceError`.

    Understood shapes: ``{"detail": [{"loc": [...], "msg": ...}, ...]}`` (validation),
    ``{"detail": "text"}`` (FastAPI HTTPException), and ``{"error": ..., "field": ...}``
    (:class:`service.wire.ErrorReply`).  Anything else is reported verbatim.
    """
    text = body.decode("utf-8", errors="replace")
    try:
        doc = json.loads(text)
    except ValueError:
        return service_error(status, text.strip() or f"HTTP {status}")
    if isinstance(doc, dict) and "error" in doc:
        field = doc.get("field")
        return service_error(int(doc.get("status", status)), str(doc["error"]), str(field) if field else None)
    detail = doc.get("detail") if isinstance(doc, dict) else None
    if isinstance(detail, list) and detail and isinstance(detail[0], dict):
        msgs = "; ".join(str(d.get("msg", d)) for d in detail)
        return service_error(status, msgs, _field_from_loc(detail[0].get("loc")))
    if isinstance(detail, str):
        return service_error(status, detail)
    return service_error(status, text.strip())


def from_validation_error(err: ValidationError) -> InvalidInputError:
    """The refusal of a request built here, before sending (the same wire models as the service): a 422
    :class:`InvalidInputError` naming the first field at fault, in one line."""
    field, message = first_complaint(err)
    return InvalidInputError(message, status=422, field=field)

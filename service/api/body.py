"""Parse "one item or a batch" JSON bodies by hand, fast and with FastAPI-shaped 422s.

``POST /localize`` takes a ``LocalizeQuery`` or ``{"queries": [...]}``,
``POST /observations`` an ``Observation`` or ``{"observations": [...]}``.  The
body is decoded once with :func:`json.loads` (which still accepts ``NaN``
literals, so the models' own ``allow_inf_nan=False`` can refuse them *naming
the field*), then validated against the single or the batch model depending
on whether the batch key is present.
"""

from __future__ import annotations

import json
from typing import Any, TypeVar

from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

from service.api.errors import validation_error

Single = TypeVar("Single", bound=BaseModel)
Batch = TypeVar("Batch", bound=BaseModel)


def decode_json(raw: bytes) -> Any:
    """The JSON document in ``raw``; a 422 ``json_invalid`` error located at the body when it is not JSON."""
    try:
        return json.loads(raw)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RequestValidationError(
            [{"loc": ("body",), "msg": f"JSON decode error: {exc}", "type": "json_invalid"}]
        ) from None


def parse_one_or_batch(raw: bytes, single: type[Single], batch: type[Batch], key: str) -> Single | Batch:
    """``batch`` when the document is an object with ``key``, else ``single``; 422 on any validation error."""
    doc = decode_json(raw)
    model: type[BaseModel] = batch if isinstance(doc, dict) and key in doc else single
    try:
        return model.model_validate(doc)  # type: ignore[return-value]
    except ValidationError as exc:
        raise validation_error(exc) from None


def parse_model(raw: bytes, model: type[Single], *, empty_ok: bool = False) -> Single:
    """``model`` from ``raw`` (an empty body counts as ``{}`` when ``empty_ok``); 422 on error."""
    doc = {} if empty_ok and not raw.strip() else decode_json(raw)
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        raise validation_error(exc) from None

"""Parse "one item or a batch" JSON bodies by hand, fast and with FastAPI-shaped 422s.

``POST /localize`` takes a ``LocalizeQuery`` or ``{"queries": [...]}``,
``POST /observations`` an ``Observation`` or ``{"observations": [...]}``.

Fast path: the body is validated straight from bytes by pydantic-core
(``model_validate_json``) against the batch model when the batch key occurs in
it, else the single one.  Only when that fails because the bytes are not
strict JSON (e.g. a ``NaN`` literal) is the body decoded with
:func:`json.loads`, which accepts ``NaN``, so that the models' own
``allow_inf_nan=False`` refuses it *naming the field*, as for any other 422.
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
    except RecursionError:
        raise RequestValidationError(
            [{"loc": ("body",), "msg": "JSON decode error: nested too deep", "type": "json_invalid"}]
        ) from None
    except ValueError as exc:  # JSONDecodeError, UnicodeDecodeError, an integer of more than 4300 digits
        raise RequestValidationError(
            [{"loc": ("body",), "msg": f"JSON decode error: {exc}", "type": "json_invalid"}]
        ) from None


def _is_json_error(exc: ValidationError) -> bool:
    return any(e["type"] == "json_invalid" for e in exc.errors(include_url=False))


def parse_one_or_batch(raw: bytes, single: type[Single], batch: type[Batch], key: str) -> Single | Batch:
    """``batch`` when the document is an object with ``key``, else ``single``; 422 on any validation error.

    The bytes only suggest the model (``"key"`` somewhere in them): when that
    guess fails, the decoded document decides, so a single item whose string
    value is the key (a robot called ``queries``) is still read as one item.
    """
    guess: type[Single] | type[Batch] = batch if f'"{key}"'.encode() in raw else single
    try:
        return guess.model_validate_json(raw)
    except ValidationError as exc:
        if guess is single and not _is_json_error(exc):
            raise validation_error(exc) from None
    # not strict JSON (decoded leniently to name the field, e.g. NaN, or to report the syntax error), or maybe not
    # a batch after all: the document decides
    doc = decode_json(raw)
    model = batch if isinstance(doc, dict) and key in doc else single
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        raise validation_error(exc) from None


def parse_model(raw: bytes, model: type[Single], *, empty_ok: bool = False) -> Single:
    """``model`` from ``raw`` (an empty body counts as ``{}`` when ``empty_ok``); 422 on error."""
    doc = {} if empty_ok and not raw.strip() else decode_json(raw)
    try:
        return model.model_validate(doc)
    except ValidationError as exc:
        raise validation_error(exc) from None

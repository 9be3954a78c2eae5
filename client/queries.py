"""Building wire queries from plain arguments, shared by the HTTP and zenoh clients."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from service import wire

from .errors import from_validation_error

_M = TypeVar("_M", bound=BaseModel)


def build(model: type[_M], **fields: Any) -> _M:
    """``model(**fields)``, validated here exactly as the service will; a refusal raises the client's 422
    :class:`~client.errors.InvalidInputError` (one line, the field named), not pydantic's own error."""
    try:
        return model(**fields)
    except ValidationError as e:
        raise from_validation_error(e) from None


def localize_query(
    bearings: Sequence[float | None] | wire.LocalizeQuery,
    unit: wire.Unit = "rad",
    metric: wire.Metric = "auto",
    robot_id: str | None = None,
) -> wire.LocalizeQuery:
    """``bearings`` as a :class:`wire.LocalizeQuery` (returned as is when it already is one).

    ``bearings`` holds one angle per landmark in ``unit`` (``None`` = unseen);
    the model validates it exactly as the service will.
    """
    if isinstance(bearings, wire.LocalizeQuery):
        return bearings
    return build(wire.LocalizeQuery, bearings=list(bearings), unit=unit, metric=metric, robot_id=robot_id)

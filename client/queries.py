"""Building wire queries from plain arguments, shared by the HTTP and zenoh clients."""

from __future__ import annotations

import re
from collections.abc import Mapping, Sequence
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

from service import wire

from .errors import InvalidInputError, from_validation_error

_M = TypeVar("_M", bound=BaseModel)

#: bearings as plain arguments: one per landmark in the site's order, or ``{landmark id: bearing}``
BearingsArg = Sequence[float | None] | Mapping[str, float | None]

#: a site id: one literal chunk of a URL path and of a zenoh key (the same pattern as robot and landmark ids)
_SITE_ID = re.compile(wire.ROBOT_ID_PATTERN)


def build(model: type[_M], **fields: Any) -> _M:
    """``model(**fields)``, validated here exactly as the service will; a refusal raises the client's 422
    :class:`~client.errors.InvalidInputError` (one line, the field named), not pydantic's own error."""
    try:
        return model(**fields)
    except ValidationError as e:
        raise from_validation_error(e) from None


def body_json(body: BaseModel) -> str:
    """The JSON of a request body built by :func:`build` (or given as a wire model).

    pydantic's serializer warns about the object form of bearings (``wire.BearingList`` is declared as a list; a
    dict it accepted is written out as the object it is, correctly): the body passed the wire model's validation
    already, so that warning says nothing here and would only end up on a command's stderr.
    """
    return body.model_dump_json(warnings=False)


def bearings_value(bearings: BearingsArg) -> list[float | None] | dict[str, float | None]:
    """``bearings`` as the wire's ``bearings`` field takes it: a list (array form) or a dict (object form, by
    landmark id), so a mapping is never flattened into its keys."""
    if isinstance(bearings, Mapping):
        return dict(bearings)
    return list(bearings)


def localize_query(
    bearings: BearingsArg | wire.LocalizeQuery,
    unit: wire.Unit = "rad",
    metric: wire.Metric = "auto",
    robot_id: str | None = None,
    frame: wire.Frame = "world",
) -> wire.LocalizeQuery:
    """``bearings`` as a :class:`wire.LocalizeQuery` (returned as is when it already is one).

    ``bearings`` holds one angle per landmark in ``unit`` (``None`` = unseen), or a
    mapping ``{landmark id: angle}`` (ids left out = unseen), in ``frame`` (``robot``: from the robot's own
    heading); the model validates it
    exactly as the service will (which landmark ids a site has, only the service knows).
    """
    if isinstance(bearings, wire.LocalizeQuery):
        return bearings
    return build(
        wire.LocalizeQuery, bearings=bearings_value(bearings), unit=unit, metric=metric, robot_id=robot_id, frame=frame
    )


def check_site_id(site: str | None) -> str | None:
    """``site`` when it is a valid site id (or ``None``: the service's default site); otherwise the client's 422
    :class:`~client.errors.InvalidInputError` naming ``site``, before anything is sent (an odd id would change the
    route or the key it is put into)."""
    if site is not None and not _SITE_ID.match(site):
        reason = f"site id must be 1-64 characters of [A-Za-z0-9_.-], got {site!r}"
        raise InvalidInputError(reason, status=422, field="site")
    return site

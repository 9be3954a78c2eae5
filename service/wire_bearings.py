"""The bearing checks and conversions of the wire models (part of the one wire schema, re-exported by
:mod:`service.wire`): range and "seen" checks raised as pydantic errors located at the field, and bearings to
radians wrapped to ``[-pi, pi)``."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ValidationError
from pydantic_core import InitErrorDetails, PydanticCustomError

#: the bearings of one vector, either form (an array in the site's order, or an object by landmark id)
Bearings = list[float | None] | dict[str, float | None]

#: the largest bearing magnitude accepted in each unit (anything larger is almost always degrees sent as radians)
LIMITS = {"rad": 2.0 * math.pi, "deg": 360.0}


def bearing_error(bearings: Bearings, unit: str, need_seen: bool) -> tuple[str, str] | None:
    """``(error type, why)`` when ``bearings`` are refused (out of range for ``unit``, or none seen when
    ``need_seen``), else ``None``."""
    limit = LIMITS[unit]
    items = bearings.items() if isinstance(bearings, dict) else enumerate(bearings)
    values = [b for _, b in items]
    if values.count(None) == len(values):
        return ("bearings_unseen", " must see at least one landmark (all bearings are null)") if need_seen else None
    for key, b in bearings.items() if isinstance(bearings, dict) else enumerate(bearings):
        if b is not None and abs(b) > limit:
            where = f".{key}" if isinstance(bearings, dict) else f"[{key}]"
            return "bearing_range", f"{where} = {b} is outside [-{limit:g}, {limit:g}] {unit}"
    return None


def seen_and_within(bearings: Any, limit: float) -> bool:
    """Whether every bearing is seen and within ``[-limit, limit]`` (the common case: one C-level pass each
    for ``None``, ``max`` and ``min``; ``max`` and ``min`` only run once ``None`` is ruled out)."""
    if isinstance(bearings, dict):
        bearings = list(bearings.values())
    return None not in bearings and max(bearings) <= limit and min(bearings) >= -limit


def raise_bearing_errors(model: BaseModel, unit: str, names: tuple[str, ...], *, need_seen: bool = False) -> None:
    """Raise a pydantic ValidationError located at each bearing field of ``model`` that is refused.

    Called after validation: a field whose every value is seen and within range
    (the common case) costs one C-level pass each for ``None``, ``max`` and ``min``.
    """
    limit = LIMITS[unit]
    errors: list[InitErrorDetails] = []
    for name in names:
        value = getattr(model, name)
        if seen_and_within(value, limit):
            continue
        refused = bearing_error(value, unit, need_seen)
        if refused is not None:
            kind, why = refused
            shown = dict(value) if isinstance(value, dict) else list(value)
            errors.append(InitErrorDetails(type=PydanticCustomError(kind, name + why), loc=(name,), input=shown))
    if errors:
        raise ValidationError.from_exception_data(type(model).__name__, errors)


def array_form(bearings: Bearings, name: str) -> list[float | None]:
    """``bearings`` as an array; the object form must first be put in a site's order (``Site.bearing_list``)."""
    if isinstance(bearings, dict):
        raise TypeError(f"{name}: bearings by landmark id have no order without their site")
    return bearings


def to_radians(bearings: Sequence[float | None], unit: str) -> NDArray[np.float64]:
    """Bearings as a float array in radians, wrapped to ``[-pi, pi)``, ``None`` -> NaN. Shape ``(n,)``."""
    a = np.array(bearings, dtype=np.float64)  # numpy turns None into NaN for a float dtype
    if unit == "deg":
        a = np.deg2rad(a)
    return np.mod(a + np.pi, 2 * np.pi) - np.pi


def rows_to_radians(rows: Sequence[Sequence[float | None]], units: Sequence[str]) -> NDArray[np.float64]:
    """Several bearing vectors of one length in one numpy pass: :func:`to_radians` of each row, stacked.

    ``rows`` holds ``m`` vectors of ``n`` bearings (``None`` = unseen) in the
    matching ``units``; returns ``(m, n)`` radians wrapped to ``[-pi, pi)``, NaN
    where unseen, equal bit for bit to stacking ``to_radians(row, unit)``.
    The caller checks that every row has the same length.
    """
    a = np.array(rows, dtype=np.float64).reshape(len(rows), -1)
    deg = [i for i, unit in enumerate(units) if unit == "deg"]
    if deg:
        a[deg] = np.deg2rad(a[deg])
    return np.mod(a + np.pi, 2 * np.pi) - np.pi

"""Validation errors of the wire models as clients should read them (field paths, one line, no union tags)."""

from __future__ import annotations

from typing import Any

from pydantic import ValidationError
from pydantic_core import ErrorDetails

_UNION_TAGS = ("list[", "dict[")


def errors_without_union_tags(err: ValidationError) -> list[ErrorDetails]:
    """``err.errors()`` as a client should see them: a bearings union's complaints located at ``bearings.i``
    (or ``bearings.<id>``), only those of the form that was sent (an array's, or an object's), one "a list or an
    object" complaint for a value that is neither."""
    out: list[ErrorDetails] = []
    shapes: dict[tuple[Any, ...], ErrorDetails] = {}
    for e in err.errors(include_url=False):
        loc = e["loc"]
        at = next((k for k, p in enumerate(loc) if isinstance(p, str) and p.startswith(_UNION_TAGS)), None)
        if at is None:
            out.append(e)
            continue
        if e["type"] in ("list_type", "dict_type") and at == len(loc) - 1:
            # the other form's "not a list" / "not an object": kept, once, only for a value that is neither
            if not isinstance(e["input"], list | dict):
                shapes.setdefault(loc[:at], {**e, "loc": loc[:at], "msg": "Input should be a list or an object"})
            continue
        out.append({**e, "loc": (*loc[:at], *loc[at + 1 :])})
    return out + list(shapes.values())


def first_complaint(err: ValidationError) -> tuple[str | None, str]:
    """``(dotted field or None, message)`` of the first complaint in ``err``, the message saying how many more
    there are: what a one-line refusal shows."""
    errors = errors_without_union_tags(err)
    if not errors:
        return None, str(err)
    first = errors[0]
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return ".".join(str(p) for p in first["loc"]) or None, f"{first['msg']}{more}"

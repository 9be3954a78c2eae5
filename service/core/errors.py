"""Typed errors born in the core, translated only at the edges.

Each error carries a ``status`` hint (an HTTP status code the REST layer can use
directly; the zenoh layer turns any of them into ``reply_err``) and the name of
the ``field`` at fault, so that a client learns *what* was wrong, not just that
something was.  The core never imports an adapter: the hint is a plain int.
"""

from __future__ import annotations


class BearlocError(ValueError):
    """Base class of every error the core raises on purpose.

    Attributes:
        status: suggested HTTP status code (422 invalid input, 404 unknown
            thing, 409 state conflict).
        field: dotted name of the offending input field, or ``None``.
    """

    status: int = 422

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.field = field

    def __str__(self) -> str:
        return f"{self.field}: {self.message}" if self.field else self.message


class InvalidInputError(BearlocError):
    """The caller sent data the core cannot use (shape, NaN, range, name)."""

    status = 422


class LabelMismatchError(InvalidInputError):
    """An observation's ``cell`` and ``position`` name different places: one of the two labels is wrong."""


class NotFoundError(BearlocError):
    """The caller named something that does not exist (a model version, a preset)."""

    status = 404


class NotReadyError(BearlocError):
    """The request is valid but the state cannot answer it yet (no model, no graph)."""

    status = 409

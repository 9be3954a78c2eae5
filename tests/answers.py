"""The engine's localize answers as :class:`wire.Estimate` models, through its public entry point."""

from __future__ import annotations

from collections.abc import Sequence

from service import wire
from service.core.errors import BearlocError
from service.engine import Engine
from service.localize import estimate_model


def localize_one(engine: Engine, q: wire.LocalizeQuery) -> wire.Estimate:
    """``q``'s estimate from ``engine.localize``; raises the query's error."""
    return localize_all(engine, [q])[0]


def localize_all(engine: Engine, queries: Sequence[wire.LocalizeQuery]) -> list[wire.Estimate]:
    """The estimates of ``queries`` from one ``engine.localize`` call; raises the first query's error."""
    out = []
    for answer in engine.localize(queries):
        if isinstance(answer, BearlocError):
            raise answer
        out.append(estimate_model(answer))
    return out

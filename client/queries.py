"""Building wire queries from plain arguments, shared by the HTTP and zenoh clients."""

from __future__ import annotations

from collections.abc import Sequence

from service import wire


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
    return wire.LocalizeQuery(bearings=list(bearings), unit=unit, metric=metric, robot_id=robot_id)

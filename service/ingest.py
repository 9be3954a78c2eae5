"""Ingest: observations checked and labelled for the store, and the tally of those a read-only store lost.

:func:`prepare` turns validated :class:`wire.Observation` messages into the
rows the store keeps (bearings in radians, the true cell from ``cell`` or
``position``), refusing one whose bearing count is not the world's or whose
labels disagree, with the field at fault.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from service import wire
from service.core.errors import BearlocError, InvalidInputError
from service.core.world import World
from service.localize import wrong_length
from service.store import NewObservation
from service.telemetry import Telemetry

log = logging.getLogger(__name__)


def _radians_of_fitting(observations: Sequence[wire.Observation], n: int) -> dict[int, NDArray[np.float64]]:
    """The bearings in radians of each observation with ``n`` bearings, by index, converted in one numpy pass
    (:func:`wire.rows_to_radians`, bit for bit each one's ``radians()``); rows of one read-only ``(m, n)`` array."""
    fitting = [i for i, obs in enumerate(observations) if len(obs.bearings) == n]
    if not fitting:
        return {}
    X = wire.rows_to_radians([observations[i].bearings for i in fitting], [observations[i].unit for i in fitting])
    X.setflags(write=False)
    return dict(zip(fitting, X, strict=True))


def _label(world: World, obs: wire.Observation, field: str) -> int | None:
    """The 1-based true cell of ``obs`` (:meth:`World.label <service.core.world.World.label>` of its cell and
    position), or ``None``; errors name ``field + "cell"`` or ``field + "position"``."""
    position = None if obs.position is None else (obs.position.x, obs.position.y)
    try:
        return world.label(obs.cell, position)
    except InvalidInputError as e:
        raise type(e)(e.message, field=field + (e.field or "")) from None


def prepare(
    world: World, observations: Sequence[wire.Observation], *, source: str, single: bool
) -> list[NewObservation | BearlocError]:
    """Each observation as the store keeps it, or the error that refuses it (fields named ``observations.i.*``,
    or without the prefix when ``single``)."""
    n = world.n_landmarks
    radians = _radians_of_fitting(observations, n)
    out: list[NewObservation | BearlocError] = []
    for i, obs in enumerate(observations):
        field = "" if single else f"observations.{i}."
        x = radians.get(i)
        if x is None:
            out.append(wrong_length(n, len(obs.bearings), field + "bearings"))
            continue
        try:
            cell = _label(world, obs, field)
        except BearlocError as e:
            out.append(e)
            continue
        out.append(
            NewObservation(
                robot_id=obs.robot_id,
                t=obs.t,
                bearings=x,
                position=None if obs.position is None else (obs.position.x, obs.position.y),
                cell=cell,
                source=source,
            )
        )
    return out


class UnstoredTally:
    """Counts observations a read-only store could not keep, and warns at most every 10 s with the tally."""

    def __init__(self, telemetry: Telemetry) -> None:
        self._telemetry = telemetry
        self._lock = threading.Lock()
        self._count = 0
        self._logged_at = -1e9

    def lost(self, n: int, source: str, reason: BaseException) -> None:
        """Count ``n`` observations from ``source`` answered but not stored because of ``reason``."""
        for _ in range(n):
            self._telemetry.count_bad_sample(source, "store_read_only")
        now = time.monotonic()
        with self._lock:
            self._count += n
            if now - self._logged_at < 10.0:
                return
            count, self._count, self._logged_at = self._count, 0, now
        log.warning("%d %s observations answered but not stored (lost): %s", count, source, reason)

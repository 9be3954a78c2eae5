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
from service.core.site import Site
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
    rows: list[Sequence[float | None]] = []
    for i in fitting:
        b = observations[i].bearings
        assert isinstance(b, list), "prepare() puts the object form in the site's order first"
        rows.append(b)
    X = wire.rows_to_radians(rows, [observations[i].unit for i in fitting])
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


def _in_site_order(site: Site, obs: wire.Observation, field: str) -> wire.Observation | BearlocError:
    """``obs`` with its bearings in the site's landmark order (the object form turned into the array form; an
    array as it is), or the refusal of a landmark id the site does not have (field ``{field}bearings.{id}``)."""
    if not isinstance(obs.bearings, dict):
        return obs
    try:
        return obs.model_copy(update={"bearings": site.bearing_list(obs.bearings, field + "bearings")})
    except InvalidInputError as e:
        return e


def prepare(
    site: Site, observations: Sequence[wire.Observation], *, source: str, single: bool
) -> list[tuple[wire.Observation, NewObservation] | BearlocError]:
    """Each observation in the array form with the row the store keeps for it, or the error that refuses it
    (fields named ``observations.i.*``, or without the prefix when ``single``)."""
    world = site.world
    n = world.n_landmarks
    fields = ["" if single else f"observations.{i}." for i in range(len(observations))]
    ordered = [_in_site_order(site, obs, field) for obs, field in zip(observations, fields, strict=True)]
    fitting = [o for o in ordered if not isinstance(o, BearlocError)]
    radians = _radians_of_fitting(fitting, n)
    out: list[tuple[wire.Observation, NewObservation] | BearlocError] = []
    k = 0
    for obs, field in zip(ordered, fields, strict=True):
        if isinstance(obs, BearlocError):
            out.append(obs)
            continue
        x = radians.get(k)
        k += 1
        if x is None:
            out.append(wrong_length(n, len(obs.bearings), field + "bearings"))
            continue
        try:
            cell = _label(world, obs, field)
        except BearlocError as e:
            out.append(e)
            continue
        position = None if obs.position is None else (obs.position.x, obs.position.y)
        out.append((obs, NewObservation(obs.robot_id, obs.t, x, position, cell, source, obs.frame, obs.heading)))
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

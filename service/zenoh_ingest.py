"""Ingest over zenoh: observation samples decoded, stored per site in one transaction each, estimates put back.

A sample on ``P/robot/{id}/observation`` belongs to the default site, one on
``P/sites/{site}/robot/{id}/observation`` to that site.  Each sample is decoded
on its own (its refusals counted and logged with their reasons); the good
observations of one batch are stored per site in one transaction, and each one's
estimate is put on the estimate key of the family it came on.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING

import zenoh

from service import wire
from service.localize import estimate_json
from service.zenoh_decode import RejectedInputError, decode_observations

if TYPE_CHECKING:
    from service.engine import Engine
    from service.sites import Sites

log = logging.getLogger("bearloc.zenoh")

#: telemetry ``source`` label of everything that arrives through zenoh
SOURCE = "zenoh"
#: most sites whose ingest transactions one batch runs at once
STORE_THREADS = 8


@dataclass
class _Group:
    """The observations of one batch for one site's engine, in order, and the prefix each estimate goes under."""

    observations: list[wire.Observation]
    prefixes: list[str]


class Ingest:
    """Stores the observation samples of the zenoh node's ingest workers.

    Args:
        sites: the service's sites.
        prefix: the zenoh prefix (``zenoh.prefix``).
        engine_of: a key's site (``None``: the default) -> its engine; raises RejectedInputError ``unknown_site``.
        drop: counts and logs a refused sample: ``drop(key, rejection)``.
        put: puts an estimate's bytes on a key (never raises).
    """

    def __init__(
        self,
        sites: Sites,
        prefix: str,
        engine_of: Callable[[str | None], Engine],
        drop: Callable[[str, RejectedInputError], None],
        put: Callable[[str, bytes], None],
    ) -> None:
        self._sites = sites
        self._prefix = prefix
        self._engine_of = engine_of
        self._drop = drop
        self._put = put
        self._pool: ThreadPoolExecutor | None = None

    def start(self) -> None:
        """Start the pool that stores the sites of one batch at once."""
        if self._pool is None:
            self._pool = ThreadPoolExecutor(STORE_THREADS, thread_name_prefix="zenoh-store")

    def close(self) -> None:
        """Wait for the stores in flight and stop the pool (a later batch stores its sites one after another)."""
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)

    def store_batch(self, samples: Sequence[zenoh.Sample]) -> None:
        """Decode, store (one transaction per site), publish the estimates.

        Each sample is decoded on its own: a refused one (or a refused observation
        of a batch) is counted and logged with its reason, and one that fails on a
        bug is logged with its traceback and counted as ``internal_error``; the
        others of the batch are stored either way.  The observations of each
        site's engine are stored together, in the order they came; when a batch
        holds several sites, their transactions run at once on the store pool
        (each site has its own SQLite file, so one commit's fsync need not wait
        for another's), and one site's failure loses no other site's observations.
        """
        groups: dict[Engine, _Group] = {}  # per site's engine: its observations, and each one's estimate prefix
        for sample in samples:
            key = str(sample.key_expr)
            site = wire.site_from_key(key, self._prefix)
            try:
                check_key_shape(key, self._prefix, site)
                engine = self._engine_of(site)
                good, rejected = decode_observations(key, sample.payload.to_bytes(), engine.site)
            except RejectedInputError as r:
                self._drop(key, r)
                continue
            except Exception:
                log.exception("zenoh: decoding a sample on %s failed", key)
                self._sites.telemetry.count_bad_sample(SOURCE, "internal_error")
                continue
            if good:
                group = groups.get(engine)
                if group is None:
                    group = groups[engine] = _Group([], [])
                group.observations.extend(good)
                prefix = self._prefix if site is None else wire.site_prefix(site, self._prefix)
                group.prefixes.extend([prefix] * len(good))
            for refused in rejected:
                self._drop(key, refused)
        if len(groups) == 1:
            ((engine, group),) = groups.items()
            self._store(engine, group)
        elif groups:
            pool = self._pool
            if pool is None:  # closing: store them one after the other
                for engine, group in groups.items():
                    self._store(engine, group)
            else:
                for done in [pool.submit(self._store, engine, group) for engine, group in groups.items()]:
                    done.result()

    def _store(self, engine: Engine, group: _Group) -> None:
        """``engine.observe_many`` of one site's observations in one transaction (anything it still refuses it
        skips and counts), then each estimate put under its observation's prefix (the legacy keys' or the site's).
        Never raises: a store failure is logged and each observation counted ``store_failed``.

        A read-only store still answers (estimates from the active model are
        published) but keeps nothing: counted as ``store_read_only`` drops.
        """
        observations = group.observations
        try:
            estimates = engine.observe_many(observations, source=SOURCE, on_invalid="skip", on_read_only="answer")
        except Exception:
            log.exception("zenoh: storing %d observations of site %s failed", len(observations), engine.site.id)
            for _ in observations:
                self._sites.telemetry.count_bad_sample(SOURCE, "store_failed")
            return
        for obs, est, prefix in zip(observations, estimates, group.prefixes, strict=True):
            if est is not None:
                self._put(wire.estimate_key(obs.robot_id, prefix), estimate_json(est))


def check_key_shape(key: str, prefix: str, site: str | None) -> None:
    """Refuse (reason ``bad_key``) an observation key that is neither ``{prefix}/robot/{id}/observation`` nor
    ``{prefix}/sites/{site}/robot/{id}/observation`` (the subscriber's ``**`` matches deeper keys too)."""
    depth = 3 if site is None else 5
    if key.count("/") != prefix.count("/") + depth:
        raise RejectedInputError("bad_key", f"{key!r} is not a robot's observation key", field="key")

"""Read-only mode: whether a store refuses writes now, why, and when to look again; shared by both backends.

The state machine (each backend says what "unwritable" and "a probe" are)::

    writable  --- enter(reason): a write found the store unwritable  --->  read-only
    read-only --- try_leave(probe), at most every probe_every_s: probe() commits a tiny write  --->  writable

While read-only the backend serves reads and refuses every write with :class:`StoreReadOnlyError` before the
database is asked to write (:meth:`ReadOnlyMode.require`).  Not thread-safe by itself: callers hold their
write lock around :meth:`enter`, :meth:`try_leave` and :meth:`require`.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

from service.store.errors import StoreReadOnlyError

log = logging.getLogger("service.store")


class ReadOnlyMode:
    """Why a store refuses writes (``reason``; ``None`` while writable) and the clock of its probes.

    Args:
        location: the store in words, for messages (a file's path, or server, database and schema).
        probe_every_s: at most how often a probe looks whether the store takes writes again, seconds.

    It starts writable; a store opened read-only sets ``reason`` (no warning: it says so when it opens).
    """

    def __init__(self, location: Path | str, probe_every_s: float) -> None:
        self.location = location
        self.reason: str | None = None
        self._probe_every_s = probe_every_s
        self._probed_at = time.monotonic()

    def enter(self, reason: str) -> None:
        """Refuse writes from now on, for ``reason`` (logged once on the way in); the probe clock restarts."""
        if self.reason is None:
            log.warning("store %s became read-only (%s): serving reads, refusing writes", self.location, reason)
        self.reason = reason
        self._probed_at = time.monotonic()

    def probe_due(self) -> bool:
        """True (and the clock restarted) when ``probe_every_s`` has passed since the last look."""
        now = time.monotonic()
        if now - self._probed_at < self._probe_every_s:
            return False
        self._probed_at = now
        return True

    def try_leave(self, probe: Callable[[], str | None]) -> None:
        """When read-only and a probe is due: ``probe()`` tries the backend's tiny write and returns ``None`` once it
        committed (writable again, logged), else why it failed (logged; a probe that learns a new cause of the
        read-only mode sets ``reason`` itself)."""
        if self.reason is None or not self.probe_due():
            return
        failed = probe()
        if failed is not None:
            log.info("store %s still read-only: %s", self.location, failed)
            return
        log.warning("store %s is writable again (was: %s): writes resume", self.location, self.reason)
        self.reason = None

    def require(self, probe: Callable[[], str | None]) -> None:
        """Raise :class:`StoreReadOnlyError` unless the store is writable (probing first when one is due)."""
        self.try_leave(probe)
        if self.reason is not None:
            raise StoreReadOnlyError(self.location, self.reason)

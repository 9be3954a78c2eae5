"""The store's errors: members of the core's :class:`~service.core.errors.BearlocError` family.

Every failure of SQLite (disk full, I/O error, a read-only file, a corrupt or
locked database) or of PostgreSQL (the server down or unreachable, a refused
statement, a lock timeout) is caught inside the store and raised again as one of these,
with the reason in words, so the front doors translate one family only:
REST answers ``status`` (503, with ``Retry-After``) and ``type`` (the class
name in snake case: ``store_unavailable``, ``store_read_only``), the zenoh
node a ``reply_err`` with the same status.  No caller needs ``sqlite3`` or ``psycopg``.
"""

from __future__ import annotations

import os
import sqlite3
from pathlib import Path

from service.core.errors import BearlocError


class StoreUnavailableError(BearlocError):
    """The store cannot do what was asked now (SQLite failed: disk full, I/O error, locked...; PostgreSQL: the
    server is down or refused the statement); worth a retry.

    Attributes:
        reason: what went wrong, in words (SQLite's or the PostgreSQL server's message).
    """

    status = 503

    def __init__(self, reason: str, *, message: str | None = None) -> None:
        super().__init__(message if message is not None else f"store unavailable: {reason}")
        self.reason = reason

    @classmethod
    def from_sqlite(cls, exc: sqlite3.Error) -> StoreUnavailableError:
        """The error for a failed SQLite call, its message as the reason."""
        return cls(str(exc) or type(exc).__name__)


class StoreReadOnlyError(StoreUnavailableError):
    """A write was refused because the store is in read-only mode (its file or folder cannot be written; or the
    PostgreSQL server takes no writes, e.g. a standby).

    Raised before SQLite is asked to write, so nothing in the file changes; REST
    answers it 503 ``store_read_only``, the zenoh node drops the sample (counted).

    Attributes:
        path: the database file (PostgreSQL: the store's location in words).
        reason: why it cannot be written (read-only file system, immutable file, a read-only server...).
    """

    def __init__(self, path: Path | str, reason: str) -> None:
        super().__init__(reason, message=f"store {path} is read-only ({reason}): reads are served, writes are refused")
        self.path = path


class StoreOpenError(StoreUnavailableError):
    """The store file cannot be opened at all (not for writing, nor read-only); the message says which file and why.
    (PostgreSQL: the server cannot be reached or refuses the store's schema; ``path`` is the location in words.)

    Raised by the :class:`~service.store.Store` constructors only: the service
    refuses to start with this one line.
    """

    def __init__(self, path: Path | str, cause: sqlite3.Error | str) -> None:
        hint = ""
        if isinstance(path, Path):
            where = path if path.exists() else path.parent
            hint = "" if os.access(where, os.W_OK) else f" ({where} is not writable: read-only file or file system?)"
        super().__init__(str(cause), message=f"cannot open the store {path}: {cause}{hint}")
        self.path = path

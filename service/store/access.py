"""Whether the SQLite file can be written now, and why not: the test behind the store's read-only mode."""

from __future__ import annotations

import os
from contextlib import suppress
from pathlib import Path


def describe_unwritable(target: Path) -> str:
    """Why ``target`` cannot be written: a read-only file system, or the file itself (immutable / permissions)."""
    folder = target if target.is_dir() else target.parent
    with suppress(OSError):
        if os.statvfs(folder).f_flag & os.ST_RDONLY:
            return f"{folder} is on a read-only file system"
    return f"{target} is not writable (immutable file or no write permission)"


def unwritable_reason(path: Path) -> str | None:
    """Why the SQLite file ``path`` cannot take writes now, or ``None`` when it can.

    ``os.access(W_OK)`` is a real check even for root: it fails on a read-only
    mount (EROFS) and on an immutable file (``chattr +i``, EPERM); root only
    skips the permission bits.  The ``-wal`` / ``-shm`` files must be writable
    when they exist; the folder must be writable when one of them is missing
    (SQLite creates them on open).  A missing database file counts as writable
    when its folder is.
    """
    if not path.exists():
        return None if os.access(path.parent, os.W_OK) else describe_unwritable(path.parent)
    if not os.access(path, os.W_OK):
        return describe_unwritable(path)
    missing = False
    for suffix in ("-wal", "-shm"):
        side = path.with_name(path.name + suffix)
        if side.exists():
            if not os.access(side, os.W_OK):
                return describe_unwritable(side)
        else:
            missing = True
    if missing and not os.access(path.parent, os.W_OK):
        return describe_unwritable(path.parent)
    return None

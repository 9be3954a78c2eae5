"""Resources stay bounded under churn: short-lived threads that read the store do not pile up connections.

Found by ``bench/soak.py``: the engine retrains in a new background thread
every ``graph.rebuild_every`` observations, and each new thread that read the
store got its own SQLite connection that was only closed with the store:
three file descriptors and a page cache more per retrain, without end.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import numpy as np

from service.store import NewObservation, Store


def open_fds() -> int:
    """File descriptors this process holds now."""
    return len(os.listdir("/proc/self/fd"))


def test_reads_from_many_short_lived_threads_keep_file_descriptors_bounded(tmp_path: Path) -> None:
    store = Store(tmp_path / "bearloc.db", synchronous="NORMAL")
    try:
        store.add_observations([NewObservation("r", 0.0, np.zeros(4), None, None, "rest")])
        counts: list[int] = []

        def read() -> None:
            counts.append(store.count_observations())

        read()  # this thread's own connection
        before = open_fds()
        for _ in range(60):  # one after the other, like background retrains
            t = threading.Thread(target=read)
            t.start()
            t.join()
        assert counts == [1] * 61
        assert open_fds() - before <= 6  # at most the last thread's connection (db + WAL + shm) and slack
    finally:
        store.close()

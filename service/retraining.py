"""Background retraining: a new version trained and activated every ``graph.rebuild_every`` observations.

The count starts at the newest training data of any stored version, not the
active one's: an operator who activates an older version (or rolls back) keeps
it until ``rebuild_every`` more observations arrive, restart or not.  With no
version yet, the count starts at the first observation, so a robot that only
walks (no labels) gets a SOM model without anyone asking.  Never two runs at
once; a run stores and activates a new version like ``POST /models/train``
while queries keep reading the old snapshot until the swap.  A failed run
(e.g. not enough data) is logged and tried again only after ``rebuild_every``
more observations.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)


class Retrainer:
    """Starts ``train`` on a thread of its own when enough observations arrived since the last run.

    Args:
        every: observations between runs (``graph.rebuild_every``); ``None`` never retrains.
        train: trains, stores and activates a version; returns a line for the log.
    """

    def __init__(self, every: int | None, train: Callable[[], str]) -> None:
        self._every = every
        self._train = train
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._tried_at = 0  # newest observation id when the last run started
        self._closed = False

    @property
    def running(self) -> bool:
        """Whether a run is in progress right now."""
        thread = self._thread
        return thread is not None and thread.is_alive()

    def observed(self, newest_id: int, trained_through: int) -> None:
        """Note that observations up to ``newest_id`` are stored; ``trained_through`` is the newest id any version
        (or the active one) was trained on.  Starts a run when ``every`` more arrived since it and the last try."""
        since = max(trained_through, self._tried_at)
        if self._every is None or self._closed or newest_id - since < self._every:
            return
        with self._lock:
            if self._closed or self.running:
                return
            self._tried_at = newest_id
            self._thread = threading.Thread(target=self._run, name="bearloc-retrain", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Start no further run and wait for the one in progress."""
        with self._lock:
            self._closed = True
            thread = self._thread
        if thread is not None:
            thread.join()

    def _run(self) -> None:
        try:
            log.info("background retrain: %s", self._train())
        except Exception:  # keep serving the current model; the next threshold crossing tries again
            log.exception("background retrain failed")

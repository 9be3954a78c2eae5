"""Online updates: labelled observations folded into the active model's statistics, published as snapshots.

The active model is always "trained version ``v`` plus every labelled
observation stored after its watermark".  :class:`OnlineUpdates` keeps those
observations' statistics in a private accumulator (``O(n_landmarks**2)`` per
row) and publishes a new snapshot of the same version, through the ``swap``
callback, at most every ``model.snapshot_every_n`` rows or
``model.snapshot_every_s`` seconds after the first unpublished one, whichever
comes first (a thread of its own checks the clock).  Installing a version
replays the observations stored after its watermark, so activation and
restart rebuild exactly the same statistics.

Writers serialise on :attr:`OnlineUpdates.lock` (the engine's write lock: an
observation is stored and folded in under it, and a version is installed under
it), so an observation is folded in exactly once even while a new version is
being activated; readers never take it.

Frames: the world-frame cell statistics take the world-frame rows; the
robot-frame cell part (when the version has one) takes the heading-invariant
features of every labelled row, whatever its frame.  The geometric measure is
not updated online: a new version learns it again.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import numpy as np

from service.core.bearing_frames import invariant_rows
from service.core.stats import CellStats
from service.settings import ModelSettings
from service.snapshot import RobotCells, Snapshot
from service.store import NewObservation, ObservationArrays


@dataclass
class _Accumulator:
    """Statistics not yet published, and how many rows they hold beyond the published snapshot."""

    base: Snapshot  # the published snapshot the statistics extend
    stats: CellStats
    robot_stats: CellStats | None  # the robot-frame cell part's (None: the version has none)
    pending: int = 0
    through: int = 0  # id of the newest observation folded in
    first_pending_at: float = 0.0


class OnlineUpdates:
    """The online accumulator of the active version and its snapshot publisher thread.

    Args:
        settings: ``online_updates`` (on/off), ``snapshot_every_n``, ``snapshot_every_s``.
        swap: makes a snapshot the one queries read (called with :attr:`lock` held).
    """

    def __init__(self, settings: ModelSettings, swap: Callable[[Snapshot], None]) -> None:
        self.lock = threading.Lock()
        self._settings = settings
        self._swap = swap
        self._acc: _Accumulator | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def enabled(self) -> bool:
        """Whether labelled observations update the active model (``model.online_updates``)."""
        return self._settings.online_updates

    def install(self, snap: Snapshot, newer: Iterable[ObservationArrays]) -> Snapshot:
        """The snapshot to make active for the trained ``snap``: with ``newer`` (the labelled rows stored after its
        watermark, oldest first, in chunks) folded in; the accumulator starts from it.  Caller holds :attr:`lock`."""
        stats = snap.stats
        part = snap.robot_cells
        robot_stats = None if part is None else part.stats
        if self.enabled:
            n_new, last = 0, 0
            for chunk in newer:  # bounded memory, same sums
                world = ~chunk.robot
                stats = stats.update(chunk.X[world], chunk.cells[world]) if world.any() else stats
                robot_stats = _fold(part, robot_stats, chunk.X, chunk.cells)
                n_new, last = n_new + len(chunk), int(chunk.ids[-1])
            if n_new:
                snap = snap.with_online(stats, n_new, last, robot_stats)
        self._acc = _Accumulator(snap, stats, robot_stats, through=max(snap.applied_through, snap.watermark))
        return snap

    def fold_in(self, rows: Sequence[NewObservation], ids: Sequence[int]) -> None:
        """Add the labelled ``rows`` (stored as ``ids``) to the accumulator; publish when ``snapshot_every_n`` rows
        are pending.  Caller holds :attr:`lock`."""
        acc = self._acc
        if acc is None or not self.enabled:
            return
        labelled = [(r, i) for r, i in zip(rows, ids, strict=True) if r.cell is not None and i > acc.through]
        if not labelled:
            return
        X = np.vstack([r.bearings for r, _ in labelled])
        cells = np.array([r.cell for r, _ in labelled], dtype=np.int64)
        world = np.array([r.frame == "world" for r, _ in labelled], dtype=np.bool_)
        if acc.pending == 0:
            acc.first_pending_at = time.monotonic()
        if world.any():
            acc.stats = acc.stats.update(X[world], cells[world])
        acc.robot_stats = _fold(acc.base.robot_cells, acc.robot_stats, X, cells)
        acc.pending += len(labelled)
        acc.through = labelled[-1][1]
        if acc.pending >= self._settings.snapshot_every_n:
            self.publish_pending()

    def publish_pending(self) -> None:
        """Publish the accumulator as a new snapshot of the same version.  Caller holds :attr:`lock`."""
        acc = self._acc
        if acc is None or acc.pending == 0:
            return
        acc.base = acc.base.with_online(acc.stats, acc.pending, acc.through, acc.robot_stats)
        acc.pending = 0
        self._swap(acc.base)

    def start(self) -> None:
        """Start the publisher thread (once)."""
        if self._thread is None:
            self._thread = threading.Thread(target=self._publish_loop, name="bearloc-snapshots", daemon=True)
            self._thread.start()

    def close(self) -> None:
        """Stop the publisher thread and publish what is pending."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
            self._thread = None
        with self.lock:
            self.publish_pending()

    def _publish_loop(self) -> None:
        """Publish pending statistics ``snapshot_every_s`` after the first unpublished observation."""
        period = self._settings.snapshot_every_s
        tick = min(period / 4.0, 0.25)
        while not self._stop.wait(tick):
            acc = self._acc
            if acc is None or acc.pending == 0 or time.monotonic() - acc.first_pending_at < period:
                continue
            with self.lock:
                self.publish_pending()


def _fold(part: RobotCells | None, stats: CellStats | None, X: np.ndarray, cells: np.ndarray) -> CellStats | None:
    """``stats`` of the robot-frame part with the features of rows ``X`` (either frame) added (``None`` stays)."""
    if part is None or stats is None:
        return stats
    F = part.features(X)
    ok = invariant_rows(F)
    return stats.update(F[ok], cells[ok]) if ok.any() else stats

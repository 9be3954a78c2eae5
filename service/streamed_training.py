"""Training and held-out evaluation over labelled rows streamed from the store in bounded chunks.

Why: a retrain runs every ``graph.rebuild_every`` observations, and reading
every labelled row stored so far into memory at once made each retrain's peak
(and the process's resident memory) grow with the data.  Cell statistics are
sufficient statistics (:class:`~service.core.stats.CellStats`: updating chunk
by chunk gives the same references and sums as one update over all rows), so
a pass over the store keeps only one chunk of rows and the ``O(n_cells *
n_landmarks**2)`` statistics in memory, whatever is stored.

The held-out split must then be decidable row by row, without seeing all rows
first: a row is held out when a seeded 64-bit hash of its **row id** (the
store's primary key), mapped to ``[0, 1)``, is below ``holdout_fraction``.  The
same ids, seed and fraction always give the same split (reports are
reproducible across runs, restarts and chunk sizes), and a row once held out
stays held out as more rows arrive.  The share held out is ``fraction`` in
expectation, not exactly ``round(m * fraction)`` as the former permutation of
all rows gave.  When the rule holds out no row, or every row, there is no
split: every row trains and no accuracy is reported (as before for too few rows).
"""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from service.core.classifier import CellClassifier
from service.core.evaluate import confusion
from service.core.stats import CellStats
from service.store import ObservationArrays

_MASK64 = (1 << 64) - 1
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)
_MIX1 = np.uint64(0xBF58476D1CE4E5B9)
_MIX2 = np.uint64(0x94D049BB133111EB)


def _splitmix64(x: NDArray[np.uint64]) -> NDArray[np.uint64]:
    """SplitMix64's finaliser of ``x + golden`` (wrapping uint64 arithmetic), element-wise."""
    z = x + _GOLDEN
    z = (z ^ (z >> np.uint64(30))) * _MIX1
    z = (z ^ (z >> np.uint64(27))) * _MIX2
    return z ^ (z >> np.uint64(31))


def held_out_mask(ids: NDArray[np.int64], fraction: float, seed: int) -> NDArray[np.bool_]:
    """Which rows are held out: ``(m,)`` booleans for row ids ``ids`` ``(m,)``.

    Row ``i`` is held out when ``splitmix64(ids[i] ^ splitmix64(seed)) / 2**64 < fraction``
    (the top 53 bits, so the comparison is exact in float64).  Depends only on
    the id, the seed and the fraction: any chunking of the rows gives the same mask.
    """
    key = _splitmix64(np.array([seed & _MASK64], dtype=np.uint64))[0]
    h = _splitmix64(np.asarray(ids).astype(np.uint64) ^ key)
    u = (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)
    return u < fraction


@dataclass(frozen=True)
class LabelledPass:
    """What one streamed pass over the labelled rows gathered.

    Attributes:
        stats: statistics of every row (the model that is served).
        train_stats: statistics of the rows not held out (the model that is evaluated).
        n_rows: labelled rows seen.
        n_held_out: of which held out by :func:`held_out_mask`.
    """

    stats: CellStats
    train_stats: CellStats
    n_rows: int
    n_held_out: int

    @property
    def has_split(self) -> bool:
        """Whether both sides of the split hold at least one row (otherwise no held-out accuracy)."""
        return 0 < self.n_held_out < self.n_rows


def accumulate(
    chunks: Iterable[ObservationArrays], n_cells: int, n_landmarks: int, *, fraction: float, seed: int
) -> LabelledPass:
    """Statistics of all rows and of the training side of the split, one chunk of labelled rows at a time.

    ``chunks`` yields labelled rows (``cells`` 1-based) oldest first; only one
    chunk is alive at a time.  Equal to one update over all rows: within
    :meth:`CellStats.update` rows are added in order, so chunking changes nothing.
    """
    stats = train = CellStats.empty(n_cells, n_landmarks)
    n_rows = n_held = 0
    for chunk in chunks:
        hold = held_out_mask(chunk.ids, fraction, seed)
        stats = stats.update(chunk.X, chunk.cells)
        keep = ~hold
        if keep.any():
            train = train.update(chunk.X[keep], chunk.cells[keep])
        n_rows += len(chunk)
        n_held += int(hold.sum())
    return LabelledPass(stats=stats, train_stats=train, n_rows=n_rows, n_held_out=n_held)


def held_out_confusion(
    clf: CellClassifier, chunks: Iterable[ObservationArrays], metrics: Iterable[str], *, fraction: float, seed: int
) -> dict[str, NDArray[np.int64]]:
    """Confusion counts ``(n_cells, n_cells)`` per measure (rows = true cell) over the held-out rows of ``chunks``.

    Accuracy per measure is the trace over the total.  Raises
    :class:`~service.core.errors.NotReadyError` when ``clf`` has no usable cell.
    """
    names = list(metrics)
    out = {m: np.zeros((clf.n_cells, clf.n_cells), dtype=np.int64) for m in names}
    for chunk in chunks:
        hold = held_out_mask(chunk.ids, fraction, seed)
        if not hold.any():
            continue
        X, cells = chunk.X[hold], chunk.cells[hold]
        for m in names:
            out[m] += confusion(clf, X, cells, m)
    return out

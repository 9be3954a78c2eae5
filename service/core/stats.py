"""Per-cell sufficient statistics of bearing vectors, wrap-safe and mergeable.

Bearings live on the circle, so a plain running sum of raw bearings breaks for
a cell whose bearings straddle +-pi.  Each cell therefore keeps a *reference*
bearing per landmark (the first value of that landmark seen in that cell) and
accumulates linear sums of residuals wrapped around it::

    r_j = wrap(x_j - ref_j)          # in [-pi, pi), small for a compact cell

Because missing bearings (NaN = "landmark not seen") must be marginalised, the
sums are kept per *pair* of landmarks over the rows in which both are seen:

* ``pair_count[k, j, l]``: rows of cell ``k`` with landmarks ``j`` and ``l`` seen
  (the diagonal is the per-landmark count);
* ``pair_sum[k, j, l]``: sum of ``r_j`` over those rows;
* ``outer_sum[k, j, l]``: sum of ``r_j * r_l`` over those rows.

From these, means (circular: ``ref + mean residual``), per-landmark variances
and pairwise-complete covariances follow exactly.  Updating costs
``O(n_landmarks**2)`` per row whatever the number of cells, and two statistics
merge by re-expressing one set of sums around the other's reference (a shift
``delta = wrap(ref_other - ref_self)``), so ``fit == partial_fit`` over any
chunking up to float rounding.  The re-expression is exact as long as every
cell's bearings of one landmark lie within half a circle of its reference,
which any cell smaller than the room it looks out of satisfies.

Objects are immutable: :meth:`CellStats.update` and :meth:`CellStats.merge`
return new statistics, which is what lets a service swap snapshots without
locks.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .angles import wrap
from .errors import InvalidInputError

#: names of the arrays :meth:`CellStats.to_arrays` writes, in order
ARRAY_NAMES: tuple[str, ...] = ("ref", "count", "pair_count", "pair_sum", "outer_sum")


def validate_bearings(X: ArrayLike, n_landmarks: int | None = None, *, field: str = "bearings") -> NDArray[np.float64]:
    """Check and wrap a batch of bearing vectors.

    Args:
        X: ``(m, n_landmarks)`` (or one vector ``(n_landmarks,)``) radians;
            NaN means "landmark not seen", infinities are refused.
        n_landmarks: the required vector length, or ``None`` to accept any.
        field: the field name reported in errors.

    Returns:
        ``(m, n_landmarks)`` float64 bearings wrapped to ``[-pi, pi)``.

    Raises:
        InvalidInputError: wrong shape or length, non-numeric or infinite values.
    """
    try:
        a = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError("bearings must be numbers (radians) or NaN for unseen", field=field) from None
    if a.ndim == 1:
        a = a[None, :]
    if a.ndim != 2 or a.shape[1] < 1:
        raise InvalidInputError(f"bearings must have shape (m, n_landmarks), got {a.shape}", field=field)
    if n_landmarks is not None and a.shape[1] != n_landmarks:
        raise InvalidInputError(f"expected {n_landmarks} bearings per vector, got {a.shape[1]}", field=field)
    if np.isinf(a).any():
        raise InvalidInputError("bearings must be finite (use NaN for an unseen landmark)", field=field)
    return wrap(a)


def validate_cells(cells: ArrayLike, n_cells: int, m: int) -> NDArray[np.int64]:
    """Check 1-based cell labels: ``(m,)`` integers in ``1..n_cells``; returns them 0-based."""
    c = np.asarray(cells)
    if c.ndim == 0:
        c = c[None]
    if c.ndim != 1 or c.shape[0] != m:
        raise InvalidInputError(f"cells must have shape ({m},), got {c.shape}", field="cells")
    if c.size and not (np.issubdtype(c.dtype, np.integer) or np.all(np.equal(np.mod(c, 1), 0))):
        raise InvalidInputError("cells must be integers (1-based cell numbers)", field="cells")
    c = c.astype(np.int64)
    if c.size and (c.min() < 1 or c.max() > n_cells):
        raise InvalidInputError(f"cells must lie in 1..{n_cells}, got {c.min()}..{c.max()}", field="cells")
    return c - 1


@dataclass(frozen=True)
class CellStats:
    """Sufficient statistics of the bearing vectors seen in each cell.

    Attributes (``K`` cells, ``L`` landmarks; cell ``k`` is cell number ``k + 1``):
        ref: ``(K, L)`` reference bearing per cell and landmark (radians, NaN
            until that landmark has been seen in that cell).
        count: ``(K,)`` rows (observations) per cell, seen landmarks or not.
        pair_count: ``(K, L, L)`` rows with both landmarks seen.
        pair_sum: ``(K, L, L)``; ``[k, j, l]`` sums ``r_j`` over rows with ``j``
            and ``l`` seen (``r`` = residual around ``ref``, radians).
        outer_sum: ``(K, L, L)`` sums of ``r_j * r_l`` over the same rows.
    """

    ref: NDArray[np.float64]
    count: NDArray[np.float64]
    pair_count: NDArray[np.float64]
    pair_sum: NDArray[np.float64]
    outer_sum: NDArray[np.float64]

    def __post_init__(self) -> None:
        ref = np.asarray(self.ref, dtype=np.float64)
        if ref.ndim != 2 or ref.shape[0] < 1 or ref.shape[1] < 1:
            raise InvalidInputError(f"ref must have shape (n_cells, n_landmarks), got {ref.shape}", field="stats")
        K, L = ref.shape
        shapes = {"count": (K,), "pair_count": (K, L, L), "pair_sum": (K, L, L), "outer_sum": (K, L, L)}
        for name, shape in shapes.items():
            arr = np.asarray(getattr(self, name), dtype=np.float64)
            if arr.shape != shape:
                raise InvalidInputError(f"{name} must have shape {shape}, got {arr.shape}", field="stats")
            if not np.all(np.isfinite(arr)):
                raise InvalidInputError(f"{name} must be finite", field="stats")
            arr = arr.copy()
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        ref = ref.copy()
        ref.setflags(write=False)
        object.__setattr__(self, "ref", ref)

    # -- construction ---------------------------------------------------------------

    @classmethod
    def empty(cls, n_cells: int, n_landmarks: int) -> CellStats:
        """Statistics of no data at all for ``n_cells`` cells and ``n_landmarks`` landmarks."""
        if n_cells < 1:
            raise InvalidInputError("n_cells must be at least 1", field="n_cells")
        if n_landmarks < 1:
            raise InvalidInputError("n_landmarks must be at least 1", field="n_landmarks")
        K, L = n_cells, n_landmarks
        zeros = np.zeros((K, L, L))
        return cls(np.full((K, L), np.nan), np.zeros(K), zeros, zeros, zeros)

    @classmethod
    def from_data(cls, X: ArrayLike, cells: ArrayLike, n_cells: int) -> CellStats:
        """Statistics of the rows ``X`` (``(m, L)`` radians) labelled ``cells`` (``(m,)``, 1-based)."""
        Xv = validate_bearings(X)
        return cls.empty(n_cells, Xv.shape[1]).update(Xv, cells)

    def to_arrays(self) -> dict[str, NDArray[Any]]:
        """Plain float arrays (see :data:`ARRAY_NAMES`); ``np.savez`` + ``np.load(allow_pickle=False)`` round-trips."""
        return {name: np.array(getattr(self, name)) for name in ARRAY_NAMES}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, NDArray[Any]]) -> CellStats:
        """Inverse of :meth:`to_arrays`; raises :class:`InvalidInputError` on missing or misshapen arrays."""
        missing = [name for name in ARRAY_NAMES if name not in arrays]
        if missing:
            raise InvalidInputError(f"statistics arrays missing: {missing}", field="stats")
        try:
            values = {name: np.asarray(arrays[name], dtype=np.float64) for name in ARRAY_NAMES}
        except (TypeError, ValueError):
            raise InvalidInputError("statistics arrays must be numeric", field="stats") from None
        return cls(**values)

    # -- shape ------------------------------------------------------------------------

    @property
    def n_cells(self) -> int:
        """Number of cells ``K``."""
        return int(self.ref.shape[0])

    @property
    def n_landmarks(self) -> int:
        """Number of landmarks ``L`` (length of a bearing vector)."""
        return int(self.ref.shape[1])

    @property
    def counts(self) -> NDArray[np.float64]:
        """Observations per cell, ``(n_cells,)``; cell number ``k + 1`` is entry ``k``."""
        return self.count

    @property
    def seen_counts(self) -> NDArray[np.float64]:
        """``(n_cells, n_landmarks)``: observations per cell in which each landmark was seen."""
        return np.diagonal(self.pair_count, axis1=1, axis2=2).copy()

    @property
    def n_samples(self) -> int:
        """Total number of observations."""
        return int(self.count.sum())

    # -- derived moments ---------------------------------------------------------------

    def means(self) -> NDArray[np.float64]:
        """Circular mean bearing per cell and landmark, ``(K, L)`` radians; NaN where never seen."""
        n = self.seen_counts
        s = np.diagonal(self.pair_sum, axis1=1, axis2=2)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n > 0, wrap(self.ref + s / np.where(n > 0, n, 1.0)), np.nan)

    def variances(self, ddof: int = 0) -> NDArray[np.float64]:
        """Per-landmark variance of the bearings in each cell, ``(K, L)`` rad²; NaN where ``n <= ddof``."""
        return np.diagonal(self.covariances(ddof), axis1=1, axis2=2).copy()

    def covariances(self, ddof: int = 0) -> NDArray[np.float64]:
        """Pairwise-complete covariance matrices, ``(K, L, L)`` rad².

        Entry ``[k, j, l]`` is the covariance of landmarks ``j`` and ``l`` over
        the rows of cell ``k`` in which both were seen, divided by
        ``n_jl - ddof``; NaN where ``n_jl <= ddof``.  With no missing bearings
        this is the ordinary sample covariance.
        """
        n = self.pair_count
        ok = n > ddof
        safe_n = np.where(n > 0, n, 1.0)
        centred = self.outer_sum - self.pair_sum * np.swapaxes(self.pair_sum, 1, 2) / safe_n
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(ok, centred / np.where(ok, n - ddof, 1.0), np.nan)

    # -- pure updates -----------------------------------------------------------------

    def update(self, X: ArrayLike, cells: ArrayLike) -> CellStats:
        """New statistics with the rows ``X`` (``(m, L)`` radians, NaN = unseen) of ``cells`` (1-based) added.

        Cost ``O(m * L**2)``, independent of the number of cells.  A landmark's
        reference in a cell is the first value of it seen there, so processing
        the same rows in any number of chunks gives the same references and,
        up to rounding, the same sums.
        """
        Xv = validate_bearings(X, self.n_landmarks)
        c = validate_cells(cells, self.n_cells, Xv.shape[0])
        if Xv.shape[0] == 0:
            return self
        ref = np.array(self.ref)
        seen = ~np.isnan(Xv)
        for j in range(self.n_landmarks):
            rows = np.flatnonzero(seen[:, j])
            if rows.size == 0:
                continue
            cell_j, first = np.unique(c[rows], return_index=True)
            unset = np.isnan(ref[cell_j, j])
            ref[cell_j[unset], j] = Xv[rows[first[unset]], j]
        r = np.where(seen, wrap(Xv - ref[c]), 0.0)
        s = seen.astype(np.float64)
        pair = s[:, :, None] * s[:, None, :]
        count = np.array(self.count)
        pair_count = np.array(self.pair_count)
        pair_sum = np.array(self.pair_sum)
        outer_sum = np.array(self.outer_sum)
        np.add.at(count, c, 1.0)
        np.add.at(pair_count, c, pair)
        np.add.at(pair_sum, c, r[:, :, None] * s[:, None, :])
        np.add.at(outer_sum, c, r[:, :, None] * r[:, None, :])
        return CellStats(ref, count, pair_count, pair_sum, outer_sum)

    def merge(self, other: CellStats) -> CellStats:
        """Statistics of the union of the data behind ``self`` and ``other``.

        ``other``'s sums are re-expressed around ``self``'s references (where
        ``self`` has none yet, ``other``'s reference is adopted unchanged).
        """
        if not isinstance(other, CellStats):
            raise InvalidInputError("can only merge CellStats with CellStats", field="stats")
        if other.ref.shape != self.ref.shape:
            raise InvalidInputError(
                f"cannot merge statistics of shape {other.ref.shape} into {self.ref.shape}", field="stats"
            )
        has_self = ~np.isnan(self.ref)
        ref = np.where(has_self, self.ref, other.ref)
        delta = np.where(has_self & ~np.isnan(other.ref), wrap(other.ref - ref), 0.0)  # (K, L)
        n_o, s_o = other.pair_count, other.pair_sum
        dj, dl = delta[:, :, None], delta[:, None, :]
        shifted_sum = s_o + n_o * dj
        shifted_outer = other.outer_sum + dl * s_o + dj * np.swapaxes(s_o, 1, 2) + n_o * dj * dl
        return CellStats(
            ref,
            self.count + other.count,
            self.pair_count + n_o,
            self.pair_sum + shifted_sum,
            self.outer_sum + shifted_outer,
        )

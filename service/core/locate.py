"""The locator: the service's one compiled per-query path, from bearings as sent to a localize answer.

A :class:`Locator` is made once per ``(measure, level)`` of a fitted classifier
(:meth:`CellClassifier.locator <service.core.classifier.CellClassifier.locator>`
makes and keeps it) and called per query or per small group of queries.  One
call of :func:`~service.core.chart_kernel.locate_rows` answers every row that
sees every landmark; rows missing landmarks take one more call per missing
pattern.  Each row's answer is computed in a fixed order from that row alone, so
it does not depend on the other rows of the call, bit for bit; it equals
``predict_proba``, its ``argmax`` and ``unknown`` of the numpy reference path
(:mod:`service.core.metrics`) up to rounding.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from .chart_kernel import locate_rows, pack_pattern
from .errors import InvalidInputError
from .metrics import GaussianCells

#: a missing pattern's weights as :func:`~service.core.chart_kernel.pack_pattern` packs them
Packed = tuple[NDArray[np.float64], NDArray[np.intp]]


#: the refusals of a vector with an infinity / seeing no landmark (also :func:`~service.core.classifier.check_query`'s)
NOT_FINITE = "bearings must be finite (use NaN for an unseen landmark)"
NONE_SEEN = "every bearing vector must see at least one landmark"


def row_fault(row: NDArray[np.float64]) -> InvalidInputError | None:
    """The error refusing one bearing vector ``row`` ``(L,)`` (field ``bearings``), or ``None`` if it is fine."""
    if np.isinf(row).any():
        return InvalidInputError(NOT_FINITE, field="bearings")
    if np.isnan(row).all():
        return InvalidInputError(NONE_SEEN, field="bearings")
    return None


def pack(measure: GaussianCells, mahalanobis: GaussianCells, seen: NDArray[np.bool_]) -> Packed:
    """The kernel's weights for rows seeing the landmarks flagged in ``seen`` ``(L,)``.

    The usable cells' rows of ``measure`` first, then (unless it is the Mahalanobis
    measure itself) those of ``mahalanobis``, for the unknown-place test.
    """
    m = measure.marginal(seen)
    h = mahalanobis.marginal(seen)
    cols = measure.cols
    parts = [m] if measure is mahalanobis else [m, h]
    return pack_pattern(
        m.idx,
        m.centre,
        m.bound,
        m.pairs,
        np.vstack([p.joint_weights_t for p in parts]),
        np.vstack([p.mean[cols] for p in parts]),
        np.concatenate([p.precision[cols] for p in parts]),
        np.concatenate([p.joint_const for p in parts]),
        0 if len(parts) == 1 else cols.size,
        cols,
        measure.n_cells,
    )


class Locator:
    """``locate(raw, deg, centres) -> out``: a localize answer per bearing vector, one compiled call.

    Args:
        measure: the measure whose posterior is answered.
        mahalanobis: the Mahalanobis measure (may be ``measure``): the unknown-place test's distance.
        thresholds: ``(L + 1,)`` squared distance beyond which a vector seeing ``s``
            landmarks is unknown (:func:`~service.core.classifier.unknown_thresholds`).

    Call arguments (``m`` rows, ``L`` landmarks, ``K`` cells, ``d`` centre coordinates):
        raw: ``(m, L)`` C-ordered float64 bearings as sent, NaN = unseen.
        deg: ``(m,)`` bool, whether each row is in degrees (else radians); converted
            and wrapped exactly as :func:`service.wire.to_radians` does.
        centres: ``(K, d)`` C-ordered float64 cell centres, metres.

    Returns ``out`` ``(m, K + d + 2)``: per row the posterior ``[:K]``, ``posterior @
    centres`` ``[K:K + d]`` (metres), the 0-based most probable cell ``[K + d]`` and
    the unknown flag (1.0 / 0.0) ``[K + d + 1]``.

    Raises :class:`InvalidInputError` (field ``bearings``) for a row of the wrong
    length, and for the first row with an infinity or that sees no landmark.
    """

    __slots__ = ("_all_seen", "_mahalanobis", "_measure", "_n_landmarks", "_patterns", "_thresholds")

    def __init__(self, measure: GaussianCells, mahalanobis: GaussianCells, thresholds: NDArray[np.float64]) -> None:
        if not (np.array_equal(measure.cols, mahalanobis.cols) and np.array_equal(measure.centre, mahalanobis.centre)):
            raise ValueError("a locator's measures must share their cells and chart centre")
        self._measure = measure
        self._mahalanobis = mahalanobis
        self._thresholds = thresholds
        self._n_landmarks = int(measure.mean.shape[1])
        self._all_seen = pack(measure, mahalanobis, np.ones(self._n_landmarks, dtype=np.bool_))
        # packed weights per missing pattern (key: the (L,) seen flags' bytes), made on first use
        self._patterns: dict[bytes, Packed] = {}

    def __call__(
        self, raw: NDArray[np.float64], deg: NDArray[np.bool_], centres: NDArray[np.float64]
    ) -> NDArray[np.float64]:
        n = self._n_landmarks
        if raw.ndim != 2 or raw.shape[1] != n:
            raise InvalidInputError(f"expected {n} bearings per vector, got {raw.shape[-1]}", field="bearings")
        width = centres.shape[0] + centres.shape[1] + 2
        out = np.empty((raw.shape[0], width))
        if locate_rows(*self._all_seen, self._thresholds, raw, deg, centres, out):
            self._missing(raw, deg, centres, out)
        return out

    def _missing(
        self, raw: NDArray[np.float64], deg: NDArray[np.bool_], centres: NDArray[np.float64], out: NDArray[np.float64]
    ) -> None:
        """Answer the rows the all-seen call left with cell ``-1`` (a NaN or an infinity): one call per pattern."""
        rows = np.flatnonzero(out[:, -2] < 0)
        for row in raw[rows]:
            fault = row_fault(row)
            if fault is not None:
                raise fault
        seen = ~np.isnan(raw[rows])
        groups: dict[bytes, list[int]] = {}
        for i, flags in zip(rows.tolist(), seen, strict=True):
            groups.setdefault(flags.tobytes(), []).append(i)
        for key, idx in groups.items():
            packed = self._patterns.get(key)
            if packed is None:
                flags = np.frombuffer(key, dtype=np.bool_).copy()
                packed = self._patterns[key] = pack(self._measure, self._mahalanobis, flags)
            block = np.empty((len(idx), out.shape[1]))
            locate_rows(*packed, self._thresholds, raw[idx], deg[idx], centres, block)
            out[idx] = block

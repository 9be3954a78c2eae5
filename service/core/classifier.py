"""CellClassifier: which cell of the ground a bearing vector was taken in.

The classifier keeps only :class:`~service.core.stats.CellStats` (sufficient
statistics, so ``fit`` equals many ``partial_fit`` calls) and derives from them,
lazily and once per change, a fitted *snapshot*: one
:class:`~service.core.metrics.GaussianCells` per measure.  Every measure gives
log-probabilities through the same path, modelled on scikit-learn's
``_BaseNB``: the joint log-likelihood ``log p(x | cell) + log prior`` is
computed once, then normalised with log-sum-exp.

Rules, decided here and documented once:

* **Too few samples.**  A cell is *usable* when every landmark, and every pair
  of landmarks, has been seen together in at least ``min_samples`` of its
  observations (default 10; a full covariance of ``n`` landmarks needs more
  than ``n``).  Other cells get probability 0 (log-probability ``-inf``) under
  every measure and are never predicted.  Predicting with no usable cell raises
  :class:`NotReadyError`.
* **Regularisation.**  ``reg`` (rad², default ``1e-12``) is added to every
  variance and covariance diagonal.  It is deliberately tiny: noise-free cell
  covariances are nearly rank 2 (condition numbers 1e3-1e4) and a ridge of
  ``1e-5`` already costs about half a point of accuracy.  A matrix still not
  positive definite gets the jitter rule of
  :func:`~service.core.metrics.factor_covariances`.
* **Estimator.**  Variances and covariances divide by ``n - ddof``; ``ddof=0``
  (default) is the maximum-likelihood estimate scikit-learn's GaussianNB uses,
  ``ddof=1`` the unbiased one (scikit-learn 1.9's QuadraticDiscriminantAnalysis divides by ``n`` too,
  older releases by ``n - 1``).
* **Euclidean probabilities** come from an isotropic Gaussian whose variance is
  the pooled within-cell variance (mean over usable cells and landmarks), so
  its ranking is exactly the Euclidean distance to the cell means.
* **Missing landmarks** (NaN) are marginalised by every measure; a vector with
  no landmark seen at all is refused.
* **Unknown place.**  :meth:`CellClassifier.unknown` flags a vector whose squared
  Mahalanobis distance to its best cell is improbable under the chi-square law
  with as many degrees of freedom as seen landmarks.

Inference is scikit-learn's (``predict``, ``predict_proba``, ``predict_log_proba``,
all through the numpy reference path of :mod:`service.core.metrics`) plus
``unknown`` and one compiled per-query path, :meth:`CellClassifier.locator`
(:mod:`service.core.locate`), which answers both at once from bearings as sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Literal, Self

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import chdtri

from .errors import InvalidInputError, NotReadyError
from .locate import NONE_SEEN, NOT_FINITE, Locator
from .metrics import GaussianCells, Output
from .stats import CellStats, validate_bearings

MEASURES: tuple[str, ...] = ("euclidean", "naive_bayes", "mahalanobis")

PriorRule = Literal["uniform", "counts"]

DEFAULT_REG = 1e-12
DEFAULT_MIN_SAMPLES = 10


def check_metric(metric: str) -> str:
    """``metric`` if it names a measure, else :class:`InvalidInputError` (field ``metric``) listing the choices."""
    if metric not in MEASURES:
        raise InvalidInputError(f"unknown metric {metric!r}; choose one of {list(MEASURES)}", field="metric")
    return metric


def check_level(level: float) -> float:
    """``level`` if it is a false-alarm rate in ``(0, 1)``, else :class:`InvalidInputError` (field ``level``)."""
    if not (0.0 < level < 1.0):
        raise InvalidInputError(f"level must lie in (0, 1), got {level!r}", field="level")
    return level


def check_query(X: ArrayLike, n_landmarks: int) -> tuple[NDArray[np.float64], bool]:
    """Validate query bearings: ``(m, n_landmarks)`` or ``(n_landmarks,)`` numbers, NaN = unseen.

    Returns the bearings as a float array ``(m, n_landmarks)`` and whether any is NaN.

    Values are not wrapped here (every residual is wrapped when scored).
    Raises :class:`InvalidInputError` (field ``bearings``) for a wrong shape,
    an infinity, or a vector with no landmark seen.
    """
    try:
        a = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError):
        raise InvalidInputError("bearings must be numbers (radians) or NaN for unseen", field="bearings") from None
    if a.ndim == 1:
        a = a.reshape(1, -1)
    if a.ndim != 2 or a.shape[1] != n_landmarks:
        got = a.shape[1] if a.ndim == 2 else a.shape
        raise InvalidInputError(f"expected {n_landmarks} bearings per vector, got {got}", field="bearings")
    if not np.isfinite(a).all():
        if np.isinf(a).any():
            raise InvalidInputError(NOT_FINITE, field="bearings")
        if np.isnan(a).all(axis=1).any():
            raise InvalidInputError(NONE_SEEN, field="bearings")
        return a, True
    return a, False


def unknown_thresholds(level: float, n_landmarks: int) -> tuple[float, ...]:
    """Squared distance beyond which a vector seeing ``s`` landmarks is unknown, for ``s = 0..n_landmarks``.

    ``P(chi2_s >= d²) < level`` exactly when ``d² > chdtri(s, level)`` (the chi-square
    survival function falls strictly), so the test is one comparison against this
    table (:class:`CellClassifier` keeps one per level): no special-function call per
    query.  Entry 0 (no landmark seen, never scored) is ``inf``.
    """
    return (math.inf, *(float(chdtri(s, level)) for s in range(1, n_landmarks + 1)))


@dataclass(frozen=True)
class FittedCells:
    """The immutable snapshot derived from statistics: one scorer per measure, plus priors (read-only for callers).

    Attributes (``K`` cells, ``L`` landmarks):
        means: ``(K, L)`` circular mean bearings, radians (NaN for unusable cells).
        variances: ``(K, L)`` per-landmark variances, rad² (Naive Bayes).
        covariances: ``(K, L, L)`` rad² (Mahalanobis).
        pooled_variance: the Euclidean measure's isotropic variance, rad².
        usable: ``(K,)`` cells with enough samples.
        log_prior: ``(K,)`` log prior probability of each cell (``-inf`` where unusable).
        scorers: measure name -> its :class:`GaussianCells`.
    """

    means: NDArray[np.float64]
    variances: NDArray[np.float64]
    covariances: NDArray[np.float64]
    pooled_variance: float
    usable: NDArray[np.bool_]
    log_prior: NDArray[np.float64]
    scorers: dict[str, GaussianCells]

    @property
    def any_usable(self) -> bool:
        """Whether at least one cell can be predicted."""
        return bool(self.scorers["mahalanobis"].cols.size)

    @classmethod
    def from_stats(cls, stats: CellStats, *, reg: float, min_samples: int, priors: PriorRule, ddof: int) -> FittedCells:
        """Derive the snapshot from ``stats`` under the rules of this module."""
        K, L = stats.n_cells, stats.n_landmarks
        usable = stats.pair_count.reshape(K, -1).min(axis=1) >= min_samples
        means = np.where(usable[:, None], stats.means(), np.nan)
        cov = np.where(usable[:, None, None], stats.covariances(ddof), np.nan)
        var = np.diagonal(cov, axis1=1, axis2=2).copy()
        pooled = float(np.mean(var[usable])) if usable.any() else 1.0
        if not pooled > 0:
            pooled = 1.0
        weight = np.where(usable, stats.counts, 0.0) if priors == "counts" else usable.astype(np.float64)
        with np.errstate(divide="ignore"):
            log_prior = np.log(weight / weight.sum()) if weight.sum() > 0 else np.full(K, -np.inf)
        diag_cov = np.zeros((K, L, L))
        diag_cov[:, np.arange(L), np.arange(L)] = var
        iso_cov = np.broadcast_to(pooled * np.eye(L), (K, L, L)).copy()
        scorers = {
            "euclidean": GaussianCells(means, iso_cov, usable, log_prior, reg),
            "naive_bayes": GaussianCells(means, diag_cov, usable, log_prior, reg),
            "mahalanobis": GaussianCells(means, cov, usable, log_prior, reg),
        }
        return cls(means, var, cov, pooled, usable, log_prior, scorers)


class CellClassifier:
    """Localise a bearing vector to a cell with the paper's three measures.

    Args:
        n_cells: number of cells; labels are ``1..n_cells``.
        reg: ridge added to variance/covariance diagonals, rad² (see module docs).
        min_samples: observations a cell needs to be usable (see module docs).
        priors: ``"uniform"`` over usable cells, or ``"counts"`` (proportional
            to each usable cell's observations).
        ddof: variances divide by ``n - ddof`` (0: maximum likelihood).

    Learned state (after ``fit``/``partial_fit``) ends in ``_``: ``stats_``,
    ``n_landmarks_``, and the derived ``means_``, ``variances_``,
    ``covariances_``, ``pooled_variance_``, ``usable_``, ``class_count_``
    (``fitted_`` is the snapshot they come from).

    Inference: :meth:`predict`, :meth:`predict_proba`, :meth:`predict_log_proba`
    and :meth:`unknown` (the numpy reference path, any number of vectors), and
    :meth:`locator` (the compiled per-query path, both answers at once).
    """

    stats_: CellStats
    n_landmarks_: int

    def __init__(
        self,
        n_cells: int,
        *,
        reg: float = DEFAULT_REG,
        min_samples: int = DEFAULT_MIN_SAMPLES,
        priors: PriorRule = "uniform",
        ddof: int = 0,
    ) -> None:
        if isinstance(n_cells, bool) or not isinstance(n_cells, int | np.integer) or n_cells < 1:
            raise InvalidInputError(f"n_cells must be a positive integer, got {n_cells!r}", field="n_cells")
        if not (np.isfinite(reg) and reg >= 0):
            raise InvalidInputError(f"reg must be a finite number >= 0, got {reg!r}", field="reg")
        if int(min_samples) < 2:
            raise InvalidInputError(f"min_samples must be at least 2, got {min_samples!r}", field="min_samples")
        if priors not in ("uniform", "counts"):
            raise InvalidInputError(f"priors must be 'uniform' or 'counts', got {priors!r}", field="priors")
        if int(ddof) not in (0, 1) or int(ddof) >= int(min_samples):
            raise InvalidInputError(f"ddof must be 0 or 1, got {ddof!r}", field="ddof")
        self.n_cells = int(n_cells)
        self.reg = float(reg)
        self.min_samples = int(min_samples)
        self.priors: PriorRule = priors
        self.ddof = int(ddof)
        self._fitted: FittedCells | None = None
        # unknown_thresholds per (level, n_landmarks_), made on first use
        self._thresholds: dict[tuple[float, int], NDArray[np.float64]] = {}
        # the locator per (metric, level) of the current fit, made on first use
        self._locators: dict[tuple[str, float], Locator] = {}

    def _unknown_thresholds(self, level: float) -> NDArray[np.float64]:
        """:func:`unknown_thresholds` of ``level`` for this classifier's landmarks ``(L + 1,)``, computed once per
        level (read-only)."""
        key = (level, self.n_landmarks_)
        table = self._thresholds.get(key)
        if table is None:
            table = np.array(unknown_thresholds(*key), dtype=np.float64)
            table.flags.writeable = False
            self._thresholds[key] = table
        return table

    # -- learning -------------------------------------------------------------------

    def fit(self, X: ArrayLike, cells: ArrayLike) -> Self:
        """Learn from scratch: ``X`` ``(m, n_landmarks)`` radians (NaN = unseen), ``cells`` ``(m,)`` 1-based."""
        Xv = validate_bearings(X)
        if Xv.shape[0] == 0:
            raise InvalidInputError("cannot fit on zero observations", field="bearings")
        self._set_stats(CellStats.empty(self.n_cells, Xv.shape[1]).update(Xv, cells))
        return self

    def partial_fit(self, X: ArrayLike, cells: ArrayLike) -> Self:
        """Add observations to what was learned; ``O(n_landmarks²)`` per row, whatever ``n_cells``."""
        stats = getattr(self, "stats_", None)
        if stats is None:
            Xv = validate_bearings(X)
            stats = CellStats.empty(self.n_cells, Xv.shape[1])
        else:
            Xv = validate_bearings(X, stats.n_landmarks)
        self._set_stats(stats.update(Xv, cells))
        return self

    @classmethod
    def from_stats(cls, stats: CellStats, **options: Any) -> CellClassifier:
        """A classifier over existing statistics (``options`` as for the constructor)."""
        if not isinstance(stats, CellStats):
            raise InvalidInputError("stats must be a CellStats", field="stats")
        clf = cls(stats.n_cells, **options)
        clf._set_stats(stats)
        return clf

    def _set_stats(self, stats: CellStats) -> None:
        self.stats_ = stats
        self.n_landmarks_ = stats.n_landmarks
        self._fitted = None
        self._locators = {}

    @property
    def fitted_(self) -> FittedCells:
        """The snapshot derived from ``stats_`` (built on first use after a change)."""
        if getattr(self, "stats_", None) is None:
            raise NotReadyError("the classifier has not been fitted", field="model")
        fitted = self._fitted
        if fitted is None:
            fitted = FittedCells.from_stats(
                self.stats_, reg=self.reg, min_samples=self.min_samples, priors=self.priors, ddof=self.ddof
            )
            self._fitted = fitted
        return fitted

    @property
    def means_(self) -> NDArray[np.float64]:
        """``(n_cells, n_landmarks)`` circular mean bearings, radians (NaN rows for unusable cells)."""
        return self.fitted_.means

    @property
    def variances_(self) -> NDArray[np.float64]:
        """``(n_cells, n_landmarks)`` per-landmark variances, rad²."""
        return self.fitted_.variances

    @property
    def covariances_(self) -> NDArray[np.float64]:
        """``(n_cells, n_landmarks, n_landmarks)`` covariances, rad²."""
        return self.fitted_.covariances

    @property
    def pooled_variance_(self) -> float:
        """Variance of the Euclidean measure's isotropic Gaussian, rad²."""
        return self.fitted_.pooled_variance

    @property
    def usable_(self) -> NDArray[np.bool_]:
        """``(n_cells,)`` whether each cell has enough samples to be predicted."""
        return self.fitted_.usable

    @property
    def class_count_(self) -> NDArray[np.float64]:
        """``(n_cells,)`` observations per cell."""
        return self.stats_.counts

    # -- inference -----------------------------------------------------------------

    def _ready(self, metric: str) -> FittedCells:
        """The snapshot, or a typed error for an unknown metric or no usable cell."""
        check_metric(metric)
        fitted = self.fitted_
        if not fitted.any_usable:
            raise NotReadyError(f"no cell has the {self.min_samples} samples it needs yet", field="model")
        return fitted

    def _score(self, X: ArrayLike, metric: str, output: Output) -> NDArray[np.float64]:
        """``output`` of ``metric`` for the bearing vectors ``X`` ``(m, n_cells)``, the numpy reference path."""
        scorer = self._ready(metric).scorers[metric]
        Xv, has_nan = check_query(X, self.n_landmarks_)
        return scorer.score(Xv, output, has_nan)

    def predict_log_proba(self, X: ArrayLike, metric: str) -> NDArray[np.float64]:
        """Log posterior of each cell, ``(m, n_cells)`` (``-inf`` for unusable cells).

        Args:
            X: ``(m, n_landmarks)`` (or one ``(n_landmarks,)``) bearings, radians, NaN = unseen.
            metric: one of :data:`MEASURES`.
        """
        return self._score(X, metric, "log_proba")

    def predict_proba(self, X: ArrayLike, metric: str) -> NDArray[np.float64]:
        """Posterior probability of each cell, ``(m, n_cells)``; rows sum to 1 (``X``, ``metric`` as for
        :meth:`predict_log_proba`)."""
        return self._score(X, metric, "proba")

    def predict(self, X: ArrayLike, metric: str) -> NDArray[np.int64]:
        """Most probable cell (1-based) of each vector, ``(m,)`` (``X``, ``metric`` as for
        :meth:`predict_log_proba`; ties go to the lower cell)."""
        return (np.argmax(self._score(X, metric, "joint"), axis=1) + 1).astype(np.int64)

    def unknown(self, X: ArrayLike, level: float = 1e-3) -> NDArray[np.bool_]:
        """Whether each vector is from no known place: ``(m,)`` bool.

        The best cell is the Mahalanobis prediction; the vector is *unknown*
        when ``P(chi2_s >= d²) < level``, ``d²`` its squared Mahalanobis
        distance to that cell (over its seen landmarks) and ``s`` the number of
        landmarks it sees.  ``level`` is the false-alarm rate for vectors truly
        drawn from a cell's Gaussian.

        Args:
            X: as for :meth:`predict_log_proba`.
            level: the false-alarm rate, in ``(0, 1)``.
        """
        check_level(level)
        scorer = self._ready("mahalanobis").scorers["mahalanobis"]
        Xv, has_nan = check_query(X, self.n_landmarks_)
        _, d2 = scorer.best_distance(Xv, has_nan)
        seen = np.count_nonzero(~np.isnan(Xv), axis=1) if has_nan else np.full(Xv.shape[0], self.n_landmarks_)
        return np.asarray(d2 > self._unknown_thresholds(level)[seen], dtype=np.bool_)

    def locator(self, metric: str, level: float) -> Locator:
        """The compiled per-query call answering under ``metric`` with the unknown test at ``level``.

        ``locate(raw, deg, centres) -> out``: ``raw`` ``(m, n_landmarks)`` C-ordered
        float64 bearings as sent (NaN = unseen), ``deg`` ``(m,)`` bool (each row in
        degrees, else radians; converted as :func:`service.wire.to_radians`),
        ``centres`` ``(n_cells, d)`` C-ordered cell centres in metres; ``out``
        ``(m, n_cells + d + 2)`` holds per row the posterior, ``posterior @ centres``,
        the 0-based most probable cell and the unknown flag (1.0 / 0.0).  See
        :class:`~service.core.locate.Locator`: a row's answer does not depend on the
        other rows, bit for bit, and equals :meth:`predict_proba`, its argmax and
        :meth:`unknown` of its radians up to rounding.

        Made once per ``(metric, level)`` of the current fit and kept.  Raises
        :class:`InvalidInputError` (field ``metric`` or ``level``) for an unknown
        measure or a level outside ``(0, 1)``, :class:`NotReadyError` when no cell
        is usable.
        """
        key = (metric, level)
        locate = self._locators.get(key)
        if locate is None:
            check_level(level)
            scorers = self._ready(metric).scorers
            locate = Locator(scorers[metric], scorers["mahalanobis"], self._unknown_thresholds(level))
            self._locators[key] = locate
        return locate

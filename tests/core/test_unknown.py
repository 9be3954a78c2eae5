"""The unknown-place test against the chi-square law it claims, with as many degrees of freedom as seen landmarks.

Three well separated cells of four landmarks, so a vector drawn near one cell has
that cell as its Mahalanobis best cell.  Vectors drawn from a fitted cell's own
Gaussian (its learned mean and covariance plus the ridge) have a squared
Mahalanobis distance that follows chi-square with ``s`` degrees of freedom, ``s``
the seen landmarks, whatever subset that is: so ``level`` of them are flagged,
and a vector just inside / outside ``chi2.isf(level, s)`` is kept / flagged.  A
threshold with ``s - 1`` or ``s + 1`` degrees of freedom fails both.
"""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.stats import chi2

from service.core.angles import wrap
from service.core.classifier import MEASURES, CellClassifier

CELL_MEANS = np.array([[-2.0, -1.0, 0.0, 1.0], [0.0, 1.5, -2.0, -0.5], [2.0, -2.5, 1.5, 2.5]])
SEEN_SETS = [(0, 1, 2, 3), (0, 2, 3), (1, 3), (2,)]


@pytest.fixture(scope="module")
def clf() -> CellClassifier:
    """Three cells with correlated spreads of about 0.05 rad, far apart against their spreads."""
    rng = np.random.default_rng(21)
    rows, cells = [], []
    for k, mean in enumerate(CELL_MEANS):
        A = rng.normal(0.0, 0.04, size=(4, 4))
        rows.append(wrap(mean + rng.normal(size=(3000, 4)) @ A.T + rng.normal(0.0, 0.01, size=(3000, 4))))
        cells.append(np.full(3000, k + 1))
    return CellClassifier(3).fit(np.vstack(rows), np.concatenate(cells))


def _cell_gaussian(clf: CellClassifier, cell: int, seen: tuple[int, ...]) -> tuple[NDArray[np.float64], ...]:
    """``(mean (s,), covariance (s, s))`` of the 0-based ``cell``'s Gaussian marginal over ``seen``, as learned."""
    idx = np.array(seen)
    cov = clf.covariances_[cell][np.ix_(idx, idx)] + clf.reg * np.eye(idx.size)
    return clf.means_[cell, idx], cov


def _vectors(seen: tuple[int, ...], values: NDArray[np.float64]) -> NDArray[np.float64]:
    """Full ``(m, 4)`` bearing vectors with ``values`` ``(m, s)`` at ``seen`` and NaN elsewhere."""
    X = np.full((values.shape[0], 4), np.nan)
    X[:, list(seen)] = wrap(values)
    return X


def _flags(clf: CellClassifier, X: NDArray[np.float64], level: float) -> list[NDArray[np.bool_]]:
    """The unknown flags of ``X`` from ``unknown`` and from every measure's locator (the same test, both paths)."""
    centres = np.zeros((3, 2))
    deg = np.zeros(X.shape[0], dtype=np.bool_)
    located = [clf.locator(metric, level)(np.ascontiguousarray(X), deg, centres)[:, -1] == 1.0 for metric in MEASURES]
    return [clf.unknown(X, level), *located]


@pytest.mark.parametrize("seen", SEEN_SETS)
@pytest.mark.parametrize("level", [0.05, 0.2])
def test_vectors_drawn_from_a_cell_are_flagged_at_the_level_rate(
    clf: CellClassifier, seen: tuple[int, ...], level: float
) -> None:
    rng = np.random.default_rng(22)
    n = 6000
    for cell in range(3):
        mean, cov = _cell_gaussian(clf, cell, seen)
        X = _vectors(seen, rng.multivariate_normal(mean, cov, size=n))
        assert (clf.predict(X, "mahalanobis") == cell + 1).all(), "the cells must not overlap"
        sd = np.sqrt(level * (1 - level) / n)
        for flags in _flags(clf, X, level):
            assert abs(flags.mean() - level) < 4.5 * sd, (cell, seen, flags.mean())


@pytest.mark.parametrize("seen", SEEN_SETS)
def test_the_threshold_is_the_chi_square_quantile_of_the_seen_landmarks(
    clf: CellClassifier, seen: tuple[int, ...]
) -> None:
    """Vectors at squared distance ``(1 -+ 1e-6) chi2.isf(level, s)`` from a cell are kept / flagged."""
    rng = np.random.default_rng(23)
    for level in (1e-3, 0.05, 0.5):
        for cell in range(3):
            mean, cov = _cell_gaussian(clf, cell, seen)
            precision = np.linalg.inv(cov)
            u = rng.normal(size=(20, len(seen)))
            unit = u / np.sqrt(np.einsum("mi,ij,mj->m", u, precision, u))[:, None]  # squared distance 1
            q = chi2.isf(level, df=len(seen))
            inside = _vectors(seen, mean + unit * np.sqrt(q * (1 - 1e-6)))
            outside = _vectors(seen, mean + unit * np.sqrt(q * (1 + 1e-6)))
            for flags in _flags(clf, inside, level):
                assert not flags.any(), (level, cell, seen)
            for flags in _flags(clf, outside, level):
                assert flags.all(), (level, cell, seen)

"""GaussianCells (the numpy reference path of the measures) and factor_covariances, through their public interface.

The cells here are made by hand (means, covariances, priors, a usable mask), so
every number the scorer returns can be checked against scipy's Gaussian
densities of the wrapped residuals, with the ridge added to each covariance.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.special import logsumexp
from scipy.stats import multivariate_normal

from service.core.angles import wrap
from service.core.metrics import BLOCK_ROWS, GaussianCells, Output, factor_covariances

REG = 1e-3  # large against nothing here, so a ridge subtracted or dropped shows

MEANS = np.array([[-2.0, -1.0, 0.5], [0.5, 1.5, -2.0], [2.0, -2.5, 3.0], [3.1, 0.0, -3.1]])
LOG_PRIOR = np.log(np.array([0.1, 0.2, 0.3, 0.4]))


def _covariances(K: int = 4, L: int = 3) -> NDArray[np.float64]:
    """``(K, L, L)`` correlated covariances with spreads of about 0.1 rad."""
    rng = np.random.default_rng(31)
    A = rng.normal(0.0, 0.08, size=(K, L, L))
    return A @ np.swapaxes(A, 1, 2) + 0.002 * np.eye(L)


def _cells(usable: NDArray[np.bool_] | None = None, log_prior: NDArray[np.float64] = LOG_PRIOR) -> GaussianCells:
    u = np.ones(4, dtype=np.bool_) if usable is None else usable
    mean = np.where(u[:, None], MEANS, np.nan)  # as the classifier passes them: NaN for unusable cells
    return GaussianCells(mean, _covariances(), u, log_prior, REG)


def _probes(m: int = 400, seed: int = 32) -> NDArray[np.float64]:
    """Vectors near each cell (cell 4 straddles +-pi), and some anywhere on the circle."""
    rng = np.random.default_rng(seed)
    near = wrap(MEANS[rng.integers(0, 4, m)] + rng.normal(0.0, 0.15, size=(m, 3)))
    near[: m // 4] = rng.uniform(-np.pi, np.pi, size=(m // 4, 3))
    return near


def _log_density(X: NDArray[np.float64], cells: list[int]) -> NDArray[np.float64]:
    """``(m, len(cells))`` scipy's ``log p(x | cell)`` over each row's seen landmarks, ridge included."""
    cov = _covariances() + REG * np.eye(3)
    out = np.empty((X.shape[0], len(cells)))
    for i, x in enumerate(X):
        seen = ~np.isnan(x)
        for c, k in enumerate(cells):
            r = wrap(x[seen] - MEANS[k, seen])
            out[i, c] = multivariate_normal(np.zeros(int(seen.sum())), cov[k][np.ix_(seen, seen)]).logpdf(r)
    return out


def test_joint_is_the_log_density_plus_the_log_prior_and_the_posterior_its_normalisation() -> None:
    X = _probes()
    X[::5, 1] = np.nan
    X[1::5, [0, 2]] = np.nan
    scorer = _cells()
    expected = _log_density(X, [0, 1, 2, 3]) + LOG_PRIOR
    np.testing.assert_allclose(scorer.score(X, "joint", True), expected, rtol=1e-9, atol=1e-8)
    log_post = expected - logsumexp(expected, axis=1, keepdims=True)
    shown = log_post > -600.0
    got_log = scorer.score(X, "log_proba", True)
    got = scorer.score(X, "proba", True)
    np.testing.assert_allclose(got_log[shown], log_post[shown], rtol=1e-9, atol=1e-8)
    np.testing.assert_allclose(got[shown], np.exp(log_post[shown]), rtol=1e-8, atol=1e-260)
    np.testing.assert_allclose(got.sum(axis=1), 1.0)


def test_unusable_cells_and_cells_without_prior_score_minus_infinity() -> None:
    """A cell flagged unusable (even with a finite prior) and a cell of zero prior (even if flagged usable) are
    never scored; the others' posterior is renormalised over the rest."""
    log_prior = LOG_PRIOR.copy()
    log_prior[3] = -np.inf
    scorer = _cells(np.array([True, False, True, True]), log_prior)
    np.testing.assert_array_equal(scorer.usable, [True, False, True, False])
    X = _probes()
    X[::3, 0] = np.nan
    joint = scorer.score(X, "joint", True)
    assert np.all(np.isneginf(joint[:, [1, 3]]))
    expected = _log_density(X, [0, 2]) + LOG_PRIOR[[0, 2]]
    np.testing.assert_allclose(joint[:, [0, 2]], expected, rtol=1e-9, atol=1e-8)
    proba = scorer.score(X, "proba", True)
    assert np.all(proba[:, [1, 3]] == 0.0)
    post = np.exp(expected - logsumexp(expected, axis=1, keepdims=True))
    np.testing.assert_allclose(proba[:, [0, 2]], post, rtol=1e-8, atol=1e-260)  # the clip: below 1e-260
    assert np.all(np.isneginf(scorer.score(X, "log_proba", True)[:, [1, 3]]))
    best, _ = scorer.best_distance(X, True)
    assert set(best.tolist()) <= {0, 2}


@pytest.mark.parametrize("output", ["joint", "log_proba", "proba"])
@pytest.mark.parametrize("usable", [None, np.array([True, True, False, True])])
def test_scores_are_column_major(output: Output, usable: NDArray[np.bool_] | None) -> None:
    """:meth:`GaussianCells.score` promises a Fortran-ordered result, with or without unusable cells or NaN."""
    scorer = _cells(usable)
    X = _probes(50)
    assert scorer.score(X, output, False).flags.f_contiguous
    X[::2, 2] = np.nan
    assert scorer.score(X, output, True).flags.f_contiguous


def test_far_rows_after_the_first_block_of_a_fully_seen_batch_get_their_true_posterior() -> None:
    """Rows far from every cell are normalised from their own maximum in every block of rows, not only the first."""
    scorer = _cells()
    rng = np.random.default_rng(33)
    n = 2 * BLOCK_ROWS + 100
    X = wrap(MEANS[rng.integers(0, 4, n)] + rng.normal(0.0, 0.1, size=(n, 3)))
    far = rng.random(n) < 0.05
    far[: BLOCK_ROWS + 1] = False  # every far row lies in the second or third block
    X[far] = wrap(X[far] + np.array([np.pi / 2, -np.pi / 2, np.pi / 2]))
    log_p = scorer.score(X, "log_proba", False)
    assert log_p[far].max(axis=1).mean() > -1.0, "the far rows must have a clear best cell"
    proba = scorer.score(X, "proba", False)
    shown = log_p > -600.0
    np.testing.assert_allclose(proba[shown], np.exp(log_p[shown]), rtol=1e-9, atol=1e-300)
    np.testing.assert_allclose(proba.sum(axis=1), 1.0)


def test_best_distance_is_the_best_cell_and_its_squared_mahalanobis_distance() -> None:
    scorer = _cells(np.array([True, True, False, True]))
    X = _probes()
    X[::4, 0] = np.nan
    best, d2 = scorer.best_distance(X, True)
    assert best.dtype.kind == "i"
    np.testing.assert_array_equal(best, np.argmax(scorer.score(X, "joint", True), axis=1))
    cov = _covariances() + REG * np.eye(3)
    for x, k, got in zip(X, MEANS[best], d2, strict=True):
        seen = ~np.isnan(x)
        r = wrap(x[seen] - k[seen])
        c = cov[MEANS.tolist().index(k.tolist())][np.ix_(seen, seen)]
        assert got == pytest.approx(float(r @ np.linalg.solve(c, r)), rel=1e-8, abs=1e-8)


def test_a_cell_whose_log_normaliser_is_beyond_exp_still_gets_its_posterior() -> None:
    """Variances of 1e-250 rad² give a log-normaliser of about 860 (exp overflows past 709): the posterior is
    still 1 at the cell's mean, for a row inside the chart's no-wrap band and for one outside it."""
    L = 3
    tight = 1e-250 * np.eye(L)
    mean = np.array([[0.5, -1.0, 2.0], [np.nan, np.nan, np.nan]])
    alone = GaussianCells(mean, np.stack([tight, np.eye(L)]), np.array([True, False]), np.log([0.5, 0.5]), 0.0)
    X = mean[:1].copy()  # at the chart centre: inside the band
    assert alone.score(X, "joint", False)[0, 0] > 709.0
    np.testing.assert_array_equal(alone.score(X, "proba", False), [[1.0, 0.0]])
    np.testing.assert_array_equal(alone.score(X, "log_proba", False), [[0.0, -np.inf]])
    # two cells far from the tight one pull the chart centre so far that its own mean lies outside the band
    mean = np.array([[0.0, 0.0, 0.0], [2.5, 2.5, 2.5], [2.6, 2.6, 2.6]])
    cov = np.stack([tight, 0.01 * np.eye(L), 0.01 * np.eye(L)])
    three = GaussianCells(mean, cov, np.ones(3, dtype=np.bool_), np.log(np.full(3, 1.0 / 3.0)), 0.0)
    np.testing.assert_allclose(three.score(mean[:1], "proba", False), [[1.0, 0.0, 0.0]], rtol=0.0, atol=1e-260)


def test_rows_just_past_the_antipode_of_the_chart_centre_are_scored_wrapped() -> None:
    """Cells close together leave a no-wrap band of nearly +-pi around their centre; a bearing a little more than
    half a turn from the centre lies inside the band on the other side and must be scored there."""
    means = np.array([[0.62, -0.38], [0.58, -0.42], [0.6, -0.4]])
    cov = np.array([[[0.01, 0.004], [0.004, 0.02]], [[0.02, -0.005], [-0.005, 0.01]], [[0.015, 0.0], [0.0, 0.015]]])
    log_prior = np.log(np.full(3, 1.0 / 3.0))
    scorer = GaussianCells(means, cov, np.ones(3, dtype=np.bool_), log_prior, 0.0)
    rng = np.random.default_rng(34)
    X = np.column_stack(
        [wrap(0.6 - np.pi - rng.uniform(0.06, 0.09, 50)), wrap(-0.4 + rng.normal(0.0, 0.1, 50))]
    )  # landmark 1 about pi + 0.08 below the centre
    expected = (
        np.column_stack([multivariate_normal(np.zeros(2), cov[k]).logpdf(wrap(X - means[k])) for k in range(3)])
        + log_prior
    )
    np.testing.assert_allclose(scorer.score(X, "joint", False), expected, rtol=1e-9, atol=1e-8)


def test_cells_all_around_the_circle_leave_no_band_and_every_residual_is_wrapped() -> None:
    """Means at 0 and +-2.1 rad: some cell lies about half a turn from the chart centre, so no row is safe from
    wrapping and every residual must be wrapped (a band of even 1 rad would score some rows unwrapped)."""
    means = np.array([[0.0, 0.3], [2.1, 0.2], [-2.1, -0.2]])
    cov = np.array([[[0.05, 0.01], [0.01, 0.04]], [[0.04, 0.0], [0.0, 0.05]], [[0.06, -0.01], [-0.01, 0.05]]])
    log_prior = np.log(np.array([0.2, 0.3, 0.5]))
    scorer = GaussianCells(means, cov, np.ones(3, dtype=np.bool_), log_prior, 0.0)
    X = np.random.default_rng(35).uniform(-np.pi, np.pi, size=(200, 2))
    expected = (
        np.column_stack([multivariate_normal(np.zeros(2), cov[k]).logpdf(wrap(X - means[k])) for k in range(3)])
        + log_prior
    )
    np.testing.assert_allclose(scorer.score(X, "joint", False), expected, rtol=1e-9, atol=1e-8)


def test_each_missing_pattern_is_factored_once() -> None:
    """:meth:`GaussianCells.marginal` gives the cached marginal for a pattern it has factored."""
    scorer = _cells()
    seen = np.array([True, False, True])
    first = scorer.marginal(seen)
    assert scorer.marginal(seen.copy()) is first
    X = _probes(20)
    X[:, 1] = np.nan
    scorer.score(X, "proba", True)
    assert scorer.marginal(seen) is first
    assert scorer.marginal(np.ones(3, dtype=np.bool_)) is scorer.marginal(np.ones(3, dtype=np.bool_))


def test_a_zero_covariance_gets_the_jitter_of_its_scale_of_one() -> None:
    """All variances 0: the jitter starts at ``1e-10 * 1.0`` (the scale of an all-zero diagonal is 1)."""
    precision, logdet = factor_covariances(np.zeros((1, 2, 2)), 0.0)
    np.testing.assert_allclose(precision[0], 1e10 * np.eye(2), rtol=1e-12)
    assert logdet[0] == pytest.approx(2.0 * math.log(1e-10), rel=1e-12)


def test_a_singular_covariance_gets_the_smallest_jitter_relative_to_its_variances() -> None:
    """A rank-1 matrix of variances ``s``: the first jitter, ``1e-10 * s``, already makes it factor."""
    s = 1e-4
    cov = s * np.ones((1, 2, 2))
    precision, logdet = factor_covariances(cov, 0.0)
    jittered = cov[0] + 1e-10 * s * np.eye(2)
    assert logdet[0] == pytest.approx(np.linalg.slogdet(jittered)[1], abs=1e-5)
    np.testing.assert_allclose(precision[0] @ jittered, np.eye(2), atol=1e-5)


def test_an_indefinite_matrix_gets_a_jitter_grown_tenfold_until_it_factors() -> None:
    """Eigenvalues 2.5 and -0.5, variances 1: jitters 1e-10, 1e-9, ... fail until 1.0, which factors."""
    cov = np.array([[[1.0, 1.5], [1.5, 1.0]], [[2.0, 0.0], [0.0, 3.0]]])
    precision, logdet = factor_covariances(cov, 0.0)
    fixed = cov[0] + np.eye(2)
    assert logdet[0] == pytest.approx(math.log(2.0 * 2.0 - 1.5 * 1.5), rel=1e-9)
    np.testing.assert_allclose(precision[0] @ fixed, np.eye(2), atol=1e-9)
    # the well-posed matrix beside it gets no jitter
    assert logdet[1] == pytest.approx(math.log(6.0), rel=1e-12)
    np.testing.assert_allclose(precision[1], np.diag([0.5, 1.0 / 3.0]), rtol=1e-12)


def test_the_ridge_is_added_to_every_covariance() -> None:
    cov = np.array([[[0.5, 0.1], [0.1, 0.2]]])
    precision, logdet = factor_covariances(cov, 0.25)
    np.testing.assert_allclose(precision[0], np.linalg.inv(cov[0] + 0.25 * np.eye(2)), rtol=1e-12)
    assert logdet[0] == pytest.approx(np.linalg.slogdet(cov[0] + 0.25 * np.eye(2))[1], rel=1e-12)

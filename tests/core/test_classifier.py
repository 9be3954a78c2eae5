"""CellClassifier: agreement with scikit-learn, wrap safety, marginalisation, rules and errors."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.special import logsumexp
from scipy.stats import chi2, multivariate_normal
from sklearn.discriminant_analysis import QuadraticDiscriminantAnalysis
from sklearn.naive_bayes import GaussianNB

from service.core.angles import wrap
from service.core.classifier import MEASURES, CellClassifier
from service.core.errors import InvalidInputError, NotReadyError
from service.core.stats import CellStats
from service.core.world import World

Data = tuple[NDArray[np.float64], NDArray[np.int64]]


def equal_priors(n: int) -> NDArray[np.float64]:
    return np.full(n, 1.0 / n)


def squared_distance(clf: CellClassifier, x: NDArray[np.float64], cell: int) -> float:
    """Squared Mahalanobis distance of ``x`` ``(L,)`` (NaN = unseen) to the 0-based ``cell``, over its seen landmarks,
    from the learned means and covariances (plus the ridge)."""
    seen = ~np.isnan(x)
    r = wrap(x[seen] - clf.means_[cell, seen])
    cov = clf.covariances_[cell][np.ix_(seen, seen)] + clf.reg * np.eye(int(seen.sum()))
    return float(r @ np.linalg.solve(cov, r))


def test_naive_bayes_equals_sklearn_gaussian_nb(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    assert np.all(np.abs(X) < 3.0), "the paper's bearings must not wrap for this comparison"
    ours = CellClassifier(15, reg=0.0).fit(X, cells)
    theirs = GaussianNB(var_smoothing=0.0, priors=equal_priors(15)).fit(X, cells)
    np.testing.assert_array_equal(ours.predict(XT, "naive_bayes"), theirs.predict(XT))
    np.testing.assert_allclose(ours.predict_log_proba(XT, "naive_bayes"), theirs.predict_log_proba(XT), atol=1e-6)


def test_mahalanobis_equals_sklearn_qda(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    ours = CellClassifier(15, reg=0.0).fit(X, cells)  # scikit-learn 1.9 QDA divides by n too
    theirs = QuadraticDiscriminantAnalysis(reg_param=0.0, tol=0.0, priors=equal_priors(15)).fit(X, cells)
    np.testing.assert_array_equal(ours.predict(XT, "mahalanobis"), theirs.predict(XT))
    np.testing.assert_allclose(ours.predict_proba(XT, "mahalanobis"), theirs.predict_proba(XT), atol=1e-6)


def test_euclidean_is_nearest_cell_mean_with_calibrated_probabilities(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    clf = CellClassifier(15).fit(X, cells)
    means = np.array([X[cells == k].mean(axis=0) for k in range(1, 16)])
    nearest = np.argmin(((XT[:, None, :] - means[None]) ** 2).sum(axis=2), axis=1) + 1
    np.testing.assert_array_equal(clf.predict(XT, "euclidean"), nearest)
    proba = clf.predict_proba(XT, "euclidean")
    np.testing.assert_allclose(proba.sum(axis=1), 1.0)
    sq = ((XT[:, None, :] - means[None]) ** 2).sum(axis=2)
    logits = -sq / (2 * clf.pooled_variance_)
    expected = np.exp(logits - logits.max(axis=1, keepdims=True))
    np.testing.assert_allclose(proba, expected / expected.sum(axis=1, keepdims=True), atol=1e-9)
    # Calibrated: the probability given to the predicted cell is not always ~1.
    assert 0.3 < proba.max(axis=1).mean() < 0.999


def test_paper_ordering_on_noise_free_data(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, cells_test = paper_test
    clf = CellClassifier(15).fit(X, cells)
    acc = {m: float(np.mean(clf.predict(XT, m) == cells_test)) for m in MEASURES}
    assert acc["euclidean"] < acc["naive_bayes"] < acc["mahalanobis"]
    assert acc["mahalanobis"] > 0.97


def test_circular_handling_beats_naive_when_a_landmark_sits_beside_the_room(paper: World) -> None:
    world = paper.with_landmarks([(-0.5, 2.5), (2.75, -1.75), (2.75, 6.75), (0.25, 6.75)])
    positions, cells = world.lattice_positions(8)
    X = world.bearings(positions)
    assert (X[:, 0] > 3.0).any() and (X[:, 0] < -3.0).any(), "landmark 1's bearings must straddle +-pi"
    test_positions, test_cells = world.random_positions(60, np.random.default_rng(7))
    XT = world.bearings(test_positions)
    clf = CellClassifier(15).fit(X, cells)
    ours = {m: float(np.mean(clf.predict(XT, m) == test_cells)) for m in MEASURES}
    # Naive linear handling of the same data: arithmetic means and unwrapped differences.
    linear_means = np.array([X[cells == k].mean(axis=0) for k in range(1, 16)])
    naive_euclid = np.argmin(((XT[:, None, :] - linear_means[None]) ** 2).sum(axis=2), axis=1) + 1
    naive_nb = GaussianNB(var_smoothing=0.0, priors=equal_priors(15)).fit(X, cells).predict(XT)
    naive_qda = QuadraticDiscriminantAnalysis(reg_param=0.0, tol=0.0, priors=equal_priors(15)).fit(X, cells)
    assert ours["euclidean"] - np.mean(naive_euclid == test_cells) > 0.10
    assert ours["naive_bayes"] - np.mean(naive_nb == test_cells) > 0.03
    assert ours["mahalanobis"] >= np.mean(naive_qda.predict(XT) == test_cells)


def test_a_cell_straddling_pi_gets_the_right_mean() -> None:
    rng = np.random.default_rng(0)
    centres = np.array([[np.pi - 0.01, 0.0], [0.0, 1.0]])
    cells = np.repeat([1, 2], 200)
    X = wrap(centres[cells - 1] + rng.normal(0.0, 0.03, size=(400, 2)))
    clf = CellClassifier(2).fit(X, cells)
    np.testing.assert_allclose(wrap(clf.means_ - centres), 0.0, atol=0.01)
    assert clf.variances_[0, 0] < 0.002  # not the ~pi² of a linear variance
    probe = np.array([[-np.pi + 0.01, 0.0], [np.pi - 0.05, 0.02]])
    for metric in MEASURES:
        np.testing.assert_array_equal(clf.predict(probe, metric), [1, 1])


@pytest.mark.parametrize("metric", MEASURES)
def test_marginalising_a_missing_landmark_equals_a_model_without_it(
    paper_train: Data, paper_test: Data, metric: str
) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    drop = 2
    full = CellClassifier(15).fit(X, cells)
    without = CellClassifier(15).fit(np.delete(X, drop, axis=1), cells)
    missing = XT.copy()
    missing[:, drop] = np.nan
    if metric == "euclidean":
        # The pooled variance is estimated over all landmarks, so only the ranking must agree.
        np.testing.assert_array_equal(
            full.predict(missing, metric), without.predict(np.delete(XT, drop, axis=1), metric)
        )
        return
    np.testing.assert_allclose(
        full.predict_log_proba(missing, metric),
        without.predict_log_proba(np.delete(XT, drop, axis=1), metric),
        atol=1e-7,
    )


def test_mixed_missing_patterns_in_one_batch_match_row_by_row(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT = paper_test[0][:200].copy()
    rng = np.random.default_rng(1)
    XT[rng.random(XT.shape) < 0.3] = np.nan
    XT[np.isnan(XT).all(axis=1), 0] = 0.5
    clf = CellClassifier(15).fit(X, cells)
    for metric in MEASURES:
        batch = clf.predict_log_proba(XT, metric)
        rows = np.vstack([clf.predict_log_proba(XT[i], metric) for i in range(0, 200, 17)])
        np.testing.assert_allclose(batch[::17], rows, atol=1e-9)


def test_chart_and_wrapping_rows_agree_with_scipy_densities(paper: World) -> None:
    """Posteriors equal scipy's wrapped-residual Gaussian densities, normalised, whether or not residuals wrap."""
    rng = np.random.default_rng(3)
    positions, cells = paper.random_positions(100, rng)
    X = wrap(paper.bearings(positions) + rng.normal(0.0, 0.4, size=(positions.shape[0], 4)))
    clf = CellClassifier(15, ddof=1).fit(X, cells)
    # Uniform bearings on the whole circle: many rows lie outside the chart's no-wrap band.
    probes = rng.uniform(-np.pi, np.pi, size=(300, 4))
    got = clf.predict_log_proba(probes, "mahalanobis")
    one_by_one = np.vstack([clf.predict_log_proba(p, "mahalanobis") for p in probes[:40]])
    np.testing.assert_allclose(one_by_one, got[:40], rtol=1e-9, atol=1e-7)
    log_pdf = np.column_stack(
        [
            multivariate_normal(np.zeros(4), clf.covariances_[k] + clf.reg * np.eye(4)).logpdf(
                wrap(probes - clf.means_[k])
            )
            for k in range(15)
        ]
    )
    expected = log_pdf - logsumexp(log_pdf, axis=1, keepdims=True)
    shown = expected > -600.0  # log posteriors below -700 are clipped (see metrics._normalise)
    assert shown.mean() > 0.9
    np.testing.assert_allclose(got[shown], expected[shown], rtol=1e-7, atol=1e-6)


def test_probabilities_are_normalised_and_consistent(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    clf = CellClassifier(15).fit(X, cells)
    for metric in MEASURES:
        log_p = clf.predict_log_proba(XT, metric)
        assert log_p.shape == (XT.shape[0], 15)
        np.testing.assert_allclose(np.exp(log_p).sum(axis=1), 1.0)
        np.testing.assert_array_equal(clf.predict(XT, metric), np.argmax(log_p, axis=1) + 1)
        proba = clf.predict_proba(XT, metric)
        shown = proba > 1e-250  # log posteriors are clipped at -700
        np.testing.assert_allclose(np.log(proba[shown]), log_p[shown], rtol=1e-9, atol=1e-9)
        single = clf.predict_proba(XT[0], metric)
        assert single.shape == (1, 15)


def test_far_rows_get_their_true_posterior_in_a_batch_of_several_blocks(paper_train: Data, paper_test: Data) -> None:
    """Rows far from every cell (every joint far below the best cell's ceiling) are normalised from their own
    maximum: their posterior is the true one, not a uniform spread of clipped values, in any block, missing
    pattern or with an unusable cell."""
    X, cells = paper_train
    XT = paper_test[0]
    keep = (cells != 8) | (np.arange(cells.size) % 64 < 5)
    for clf in (CellClassifier(15).fit(X, cells), CellClassifier(15, min_samples=10).fit(X[keep], cells[keep])):
        rng = np.random.default_rng(5)
        near = XT[rng.integers(0, XT.shape[0], 7000)]
        far = wrap(near + np.pi / 2)  # bearings a quarter turn off: hundreds of distance units from every cell
        batch = np.vstack([near, far])[rng.permutation(14000)]  # more rows than one block, far rows in each
        batch[::3, 1] = np.nan
        for metric in MEASURES:
            proba = clf.predict_proba(batch, metric)
            log_p = clf.predict_log_proba(batch, metric)
            np.testing.assert_allclose(proba.sum(axis=1), 1.0)
            shown = log_p > -600.0
            np.testing.assert_allclose(proba[shown], np.exp(log_p[shown]), rtol=1e-9, atol=1e-300)
            is_far = np.isin(batch[:, 0], far[:, 0])
            assert proba[is_far].max(axis=1).mean() > 0.5, "far rows must not come out as a uniform spread"
            assert np.all(proba[:, 7] == 0.0) or clf.usable_[7]


def test_partial_fit_equals_fit_for_predictions(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    order = np.random.default_rng(0).permutation(X.shape[0])
    whole = CellClassifier(15).fit(X[order], cells[order])
    online = CellClassifier(15)
    for chunk in np.array_split(order, 7):
        online.partial_fit(X[chunk], cells[chunk])
    for metric in MEASURES:
        np.testing.assert_allclose(online.predict_log_proba(XT, metric), whole.predict_log_proba(XT, metric), atol=1e-8)


def test_from_stats_rebuilds_the_same_classifier(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    clf = CellClassifier(15).fit(X, cells)
    again = CellClassifier.from_stats(CellStats.from_arrays(clf.stats_.to_arrays()))
    assert again.n_cells == 15 and again.n_landmarks_ == 4
    np.testing.assert_array_equal(again.predict(XT, "mahalanobis"), clf.predict(XT, "mahalanobis"))


def test_cells_with_too_few_samples_are_never_predicted(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    keep = (cells != 8) | (np.arange(cells.size) % 64 < 5)  # cell 8 keeps 5 samples < min_samples
    clf = CellClassifier(15, min_samples=10).fit(X[keep], cells[keep])
    assert not clf.usable_[7] and clf.usable_.sum() == 14
    partly_seen = XT.copy()
    partly_seen[::2, 0] = np.nan  # two missing patterns in one batch
    for metric in MEASURES:
        for batch in (XT, partly_seen):
            proba = clf.predict_proba(batch, metric)
            assert np.all(proba[:, 7] == 0.0)
            np.testing.assert_allclose(proba.sum(axis=1), 1.0)
            assert np.all(np.isneginf(clf.predict_log_proba(batch, metric)[:, 7]))
            assert not np.any(clf.predict(batch, metric) == 8)
    # With a lower threshold the cell comes back.
    assert CellClassifier(15, min_samples=5).fit(X[keep], cells[keep]).usable_[7]


def test_count_priors_shift_probability_towards_frequent_cells(paper_train: Data, paper_test: Data) -> None:
    X, cells = paper_train
    XT, _ = paper_test
    extra = cells == 2
    Xb, cb = np.vstack([X, X[extra], X[extra]]), np.concatenate([cells, cells[extra], cells[extra]])
    uniform = CellClassifier(15, priors="uniform").fit(Xb, cb).predict_proba(XT, "euclidean")
    counts = CellClassifier(15, priors="counts").fit(Xb, cb).predict_proba(XT, "euclidean")
    assert counts[:, 1].mean() > uniform[:, 1].mean()


def test_unknown_flags_far_away_vectors_and_keeps_in_room_ones(paper: World) -> None:
    rng = np.random.default_rng(5)
    positions, cells = paper.random_positions(200, rng)
    X = wrap(paper.bearings(positions) + rng.normal(0.0, 0.02, size=(positions.shape[0], 4)))
    clf = CellClassifier(15).fit(X, cells)
    inside_positions, _ = paper.random_positions(40, rng)
    inside = wrap(paper.bearings(inside_positions) + rng.normal(0.0, 0.02, size=(600, 4)))
    assert clf.unknown(inside, level=1e-3).mean() < 0.05
    outside = paper.bearings(np.array([[10.0, 2.5], [-6.0, 2.5], [1.5, 20.0], [1.5, -9.0]]))
    assert clf.unknown(outside, level=1e-3).all()
    # The rule itself: chi-square tail of d² to the Mahalanobis prediction, dof = seen landmarks.
    probes = np.vstack([inside[:50], outside])
    probes[::7, 1] = np.nan
    best = clf.predict(probes, "mahalanobis") - 1
    d2 = np.array([squared_distance(clf, x, k) for x, k in zip(probes, best, strict=True)])
    tail = chi2.sf(d2, np.sum(~np.isnan(probes), axis=1))
    np.testing.assert_array_equal(clf.unknown(probes, level=0.01), tail < 0.01)
    # A stricter level flags no more than a looser one.
    assert clf.unknown(inside, level=1e-6).sum() <= clf.unknown(inside, level=1e-1).sum()


def test_bad_input_raises_typed_errors(paper_train: Data) -> None:
    X, cells = paper_train
    clf = CellClassifier(15).fit(X, cells)
    with pytest.raises(InvalidInputError) as err:
        clf.predict(X[:, :3], "mahalanobis")
    assert err.value.field == "bearings"
    with pytest.raises(InvalidInputError) as err:
        clf.predict(np.array([[0.1, np.inf, 0.2, 0.3]]), "euclidean")
    assert err.value.field == "bearings"
    with pytest.raises(InvalidInputError) as err:
        clf.predict(np.full((1, 4), np.nan), "naive_bayes")
    assert err.value.field == "bearings"
    with pytest.raises(InvalidInputError) as err:
        clf.predict(X, "cosine")
    assert err.value.field == "metric"
    assert "mahalanobis" in str(err.value)
    with pytest.raises(InvalidInputError) as err:
        clf.unknown(X, level=0.0)
    assert err.value.field == "level"
    with pytest.raises(InvalidInputError) as err:
        CellClassifier(15).fit(np.empty((0, 4)), np.empty(0, dtype=int))
    assert err.value.field == "bearings"
    with pytest.raises(InvalidInputError) as err:
        CellClassifier(15).fit(X, cells + 1)
    assert err.value.field == "cells"
    with pytest.raises(InvalidInputError) as err:
        clf.partial_fit(X[:, :2], cells)
    assert err.value.field == "bearings"
    for bad in ({"reg": -1.0}, {"reg": float("nan")}, {"min_samples": 1}, {"priors": "flat"}, {"ddof": 3}):
        with pytest.raises(InvalidInputError):
            CellClassifier(15, **bad)
    with pytest.raises(InvalidInputError):
        CellClassifier(0)


def test_unfitted_or_empty_models_are_not_ready(paper_train: Data) -> None:
    X, cells = paper_train
    with pytest.raises(NotReadyError):
        CellClassifier(15).predict(X, "euclidean")
    few = CellClassifier(15).fit(X[:3], cells[:3])  # every cell below min_samples
    with pytest.raises(NotReadyError):
        few.predict(X, "mahalanobis")


def test_degenerate_covariances_are_factored_by_the_jitter_rule() -> None:
    rng = np.random.default_rng(0)
    base = rng.normal(0.0, 0.1, size=(30, 1))
    X = np.hstack([base, base, base + 0.5])  # rank-1 covariance
    other = rng.normal(0.0, 0.1, size=(30, 3)) + 1.0
    clf = CellClassifier(2, reg=0.0).fit(np.vstack([X, other]), np.repeat([1, 2], 30))
    scores = clf.predict_log_proba(X, "mahalanobis")
    assert np.all(np.isfinite(scores[:, 0]))
    np.testing.assert_array_equal(clf.predict(X, "mahalanobis"), 1)
    assert not clf.unknown(X, level=1e-3).any()  # its own rows lie in the degenerate cell's span

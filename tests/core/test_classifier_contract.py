"""CellClassifier at its edges: exact refusals, the smallest accepted settings, priors, the threshold table.

Written for the mutation audit (docs/mutation.md): each test pins behaviour
that ``make mutate`` found unpinned in service/core/classifier.py -- the message
and field of every refusal (they reach REST and zenoh clients), a classifier of
one cell or one usable cell, ``from_stats`` options, the priors a fit derives,
the chi-square threshold table, cells whose every observation is the same, no
numpy warning from a model that is not ready yet, and the locator's refusals.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable
from functools import partial
from typing import Any

import numpy as np
import pytest
from numpy.typing import NDArray
from scipy.stats import chi2

from service.core.classifier import MEASURES, CellClassifier, check_query, unknown_thresholds
from service.core.errors import InvalidInputError, NotReadyError
from service.core.locate import Locator
from service.core.stats import CellStats

Data = tuple[NDArray[np.float64], NDArray[np.int64]]


def _refusal(call: Callable[[], Any]) -> tuple[str | None, str]:
    with pytest.raises(InvalidInputError) as err:
        call()
    assert type(err.value) is InvalidInputError
    return err.value.field, err.value.message


def _two_cells(n: int = 30) -> Data:
    rng = np.random.default_rng(41)
    X = np.vstack([rng.normal(-1.0, 0.1, size=(n, 3)), rng.normal(1.0, 0.1, size=(n, 3))])
    return X, np.repeat([1, 2], n)


@pytest.mark.parametrize(
    ("options", "field", "message"),
    [
        ({"n_cells": 0}, "n_cells", "n_cells must be a positive integer, got 0"),
        ({"n_cells": True}, "n_cells", "n_cells must be a positive integer, got True"),
        ({"n_cells": 2.0}, "n_cells", "n_cells must be a positive integer, got 2.0"),
        ({"n_cells": "2"}, "n_cells", "n_cells must be a positive integer, got '2'"),
        ({"reg": -1.0}, "reg", "reg must be a finite number >= 0, got -1.0"),
        ({"reg": math.inf}, "reg", "reg must be a finite number >= 0, got inf"),
        ({"min_samples": 1}, "min_samples", "min_samples must be at least 2, got 1"),
        ({"priors": "flat"}, "priors", "priors must be 'uniform' or 'counts', got 'flat'"),
        ({"ddof": 2}, "ddof", "ddof must be 0 or 1, got 2"),
        ({"ddof": -1}, "ddof", "ddof must be 0 or 1, got -1"),
    ],
)
def test_bad_settings_are_refused_with_field_and_message(options: dict[str, Any], field: str, message: str) -> None:
    kwargs = {"n_cells": 3, **options}
    n_cells = kwargs.pop("n_cells")
    assert _refusal(lambda: CellClassifier(n_cells, **kwargs)) == (field, message)


def test_the_smallest_settings_are_accepted() -> None:
    """One cell, ``min_samples=2`` (with ``ddof=1``), ``reg=0`` and a numpy integer are all valid."""
    X, cells = _two_cells()
    one = CellClassifier(1, min_samples=2, ddof=1, reg=0.0).fit(X[:2], cells[:2])
    assert one.usable_.tolist() == [True]
    np.testing.assert_array_equal(one.predict(X, "euclidean"), 1)
    np.testing.assert_allclose(one.predict_proba(X, "mahalanobis"), 1.0, rtol=1e-15, atol=0.0)
    assert CellClassifier(np.int64(2)).fit(X, cells).n_cells == 2  # type: ignore[arg-type]


def test_refusals_of_fit_partial_fit_from_stats_and_queries() -> None:
    X, cells = _two_cells()
    clf = CellClassifier(2).fit(X, cells)
    assert _refusal(lambda: CellClassifier(2).fit(np.empty((0, 3)), np.empty(0, dtype=int))) == (
        "bearings",
        "cannot fit on zero observations",
    )
    assert _refusal(lambda: clf.partial_fit(X[:, :2], cells)) == ("bearings", "expected 3 bearings per vector, got 2")
    assert _refusal(lambda: CellClassifier.from_stats("stats")) == ("stats", "stats must be a CellStats")  # type: ignore[arg-type]
    assert _refusal(lambda: clf.predict(X[:, :2], "euclidean")) == ("bearings", "expected 3 bearings per vector, got 2")
    assert _refusal(lambda: clf.predict(X[:, :, None], "euclidean")) == (
        "bearings",
        "expected 3 bearings per vector, got (60, 3, 1)",
    )
    assert _refusal(lambda: clf.predict([["a", "b", "c"]], "euclidean")) == (
        "bearings",
        "bearings must be numbers (radians) or NaN for unseen",
    )
    assert _refusal(lambda: clf.predict([[0.1, -np.inf, np.nan]], "euclidean")) == (
        "bearings",
        "bearings must be finite (use NaN for an unseen landmark)",
    )
    assert _refusal(lambda: clf.predict([[0.1, 0.2, 0.3], [np.nan] * 3], "euclidean")) == (
        "bearings",
        "every bearing vector must see at least one landmark",
    )
    assert _refusal(lambda: clf.predict(X, "cosine")) == (
        "metric",
        "unknown metric 'cosine'; choose one of ['euclidean', 'naive_bayes', 'mahalanobis']",
    )
    for level in (0.0, 1.0):
        assert _refusal(partial(clf.unknown, X, level)) == (
            "level",
            f"level must lie in (0, 1), got {level!r}",
        )
        assert _refusal(partial(clf.locator, "mahalanobis", level)) == (
            "level",
            f"level must lie in (0, 1), got {level!r}",
        )


def test_check_query_reports_whether_any_bearing_is_unseen() -> None:
    a, has_nan = check_query([0.1, 0.2], 2)
    assert a.shape == (1, 2) and a.dtype == np.float64 and not has_nan
    a, has_nan = check_query([[0.1, np.nan], [0.3, 0.4]], 2)
    assert a.shape == (2, 2) and has_nan


def test_from_stats_applies_its_options() -> None:
    X, cells = _two_cells(8)
    stats = CellStats.empty(2, 3).update(X, cells)
    assert not CellClassifier.from_stats(stats).usable_.any()  # 8 < the default min_samples
    few = CellClassifier.from_stats(stats, min_samples=5, priors="counts", ddof=1, reg=0.5)
    assert few.usable_.all() and few.min_samples == 5 and few.priors == "counts" and few.ddof == 1
    assert few.reg == 0.5


def test_unknown_uses_a_false_alarm_rate_of_one_in_a_thousand_by_default() -> None:
    X, cells = _two_cells(200)
    clf = CellClassifier(2).fit(X, cells)
    probes = np.vstack([X[:50], X[:50] + 0.33, X[:50] + 0.5])
    flags = clf.unknown(probes, level=1e-3)
    assert 0 < flags.sum() < flags.size
    np.testing.assert_array_equal(clf.unknown(probes), flags)


def test_the_threshold_table_is_the_chi_square_quantile_per_number_of_seen_landmarks() -> None:
    for level in (1e-3, 0.05):
        table = unknown_thresholds(level, 4)
        assert len(table) == 5 and table[0] == math.inf
        np.testing.assert_allclose(table[1:], [chi2.isf(level, s) for s in range(1, 5)], rtol=1e-10)


def test_priors_are_uniform_or_proportional_to_counts_over_usable_cells() -> None:
    X, cells = _two_cells(30)
    X = np.vstack([X, X[:5] + 3.0])  # a third cell of 5 observations, below min_samples
    cells = np.concatenate([cells, np.full(5, 3)])
    X, cells = np.vstack([X, X[:20]]), np.concatenate([cells, cells[:20]])  # cell 1: 50 observations, cell 2: 30
    uniform = CellClassifier(3).fit(X, cells).fitted_.log_prior
    np.testing.assert_allclose(np.exp(uniform), [0.5, 0.5, 0.0])
    assert np.isneginf(uniform[2])
    counts = CellClassifier(3, priors="counts").fit(X, cells).fitted_.log_prior
    np.testing.assert_allclose(np.exp(counts), [50 / 80, 30 / 80, 0.0])
    assert np.isneginf(counts[2])
    none = CellClassifier(3).fit(X[:5], cells[:5]).fitted_.log_prior
    assert np.all(np.isneginf(none))


def test_one_usable_cell_is_predicted_with_certainty() -> None:
    X, cells = _two_cells(30)
    clf = CellClassifier(2).fit(X[:35], cells[:35])  # cell 2 has 5 observations
    assert clf.usable_.tolist() == [True, False]
    for metric in MEASURES:
        np.testing.assert_array_equal(clf.predict(X, metric), 1)
        np.testing.assert_allclose(clf.predict_proba(X, metric), np.tile([1.0, 0.0], (60, 1)), rtol=1e-15, atol=0.0)


def test_unusable_cells_have_nan_means_and_covariances() -> None:
    X, cells = _two_cells(30)
    clf = CellClassifier(2).fit(X[:35], cells[:35])
    for learned in (clf.means_, clf.variances_, clf.covariances_):
        assert learned.dtype == np.float64
        assert np.isnan(learned[1]).all() and np.isfinite(learned[0]).all()


def test_cells_without_spread_get_a_pooled_variance_of_one() -> None:
    """Every observation of each cell the same: the Euclidean measure falls back to a unit variance."""
    X = np.repeat([[0.5, -0.5], [-0.5, 0.5]], 12, axis=0)
    cells = np.repeat([1, 2], 12)
    clf = CellClassifier(2).fit(X, cells)
    assert clf.pooled_variance_ == 1.0
    probe = np.array([[0.3, -0.2]])
    d2 = ((probe - np.array([[0.5, -0.5], [-0.5, 0.5]])) ** 2).sum(axis=1)
    expected = np.exp(-d2 / 2.0) / np.exp(-d2 / 2.0).sum()
    np.testing.assert_allclose(clf.predict_proba(probe, "euclidean")[0], expected, rtol=1e-9)


def test_a_model_without_a_usable_cell_is_not_ready_and_warns_nothing() -> None:
    X, cells = _two_cells(30)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        few = CellClassifier(2).fit(X[:5], cells[:5])
        assert few.pooled_variance_ == 1.0
        for metric in MEASURES:
            with pytest.raises(NotReadyError):
                few.predict(X, metric)
        with pytest.raises(NotReadyError):
            few.unknown(X)
        # an unusable cell beside a usable one warns nothing either
        some = CellClassifier(2).fit(X[:35], cells[:35])
        some.predict_proba(X, "mahalanobis")
        CellClassifier(2, priors="counts").fit(X[:35], cells[:35]).predict_proba(X, "naive_bayes")


def test_not_ready_names_the_model_and_the_samples_a_cell_needs() -> None:
    X, cells = _two_cells(30)
    few = CellClassifier(2, min_samples=7).fit(X[:5], cells[:5])
    for call in (lambda: few.predict(X, "euclidean"), lambda: few.unknown(X), lambda: few.locator("mahalanobis", 0.01)):
        with pytest.raises(NotReadyError) as err:
            call()
        assert (err.value.field, err.value.message) == ("model", "no cell has the 7 samples it needs yet")


def test_a_locator_refuses_measures_of_other_cells_or_another_chart() -> None:
    X, cells = _two_cells(30)
    clf = CellClassifier(2).fit(X, cells)
    shifted = CellClassifier(2).fit(X + 0.2, cells)  # the same cells, usable, with another chart centre
    fewer = CellClassifier(2).fit(X[:35], cells[:35])  # one cell usable
    thresholds = np.array(unknown_thresholds(0.01, 3))
    own = clf.fitted_.scorers
    for other in (shifted.fitted_.scorers["mahalanobis"], fewer.fitted_.scorers["mahalanobis"]):
        with pytest.raises(ValueError) as err:
            Locator(own["euclidean"], other, thresholds)
        assert str(err.value) == "a locator's measures must share their cells and chart centre"
    Locator(own["euclidean"], own["mahalanobis"], thresholds)  # one fit's measures are accepted


def test_a_locator_refuses_a_row_of_the_wrong_length_or_shape() -> None:
    X, cells = _two_cells(30)
    locate = CellClassifier(2).fit(X, cells).locator("naive_bayes", 0.01)
    centres = np.zeros((2, 2))
    deg = np.zeros(1, dtype=np.bool_)
    for raw, got in ((np.array([0.1, 0.2]), 2), (np.zeros((1, 4)), 4), (np.zeros((1, 1, 3)), 3)):
        assert _refusal(partial(locate, raw, deg, centres)) == (
            "bearings",
            f"expected 3 bearings per vector, got {got}",
        )

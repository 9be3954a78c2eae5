"""The locator (the compiled per-query path) against the numpy reference path, through the public API only."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from service import wire
from service.core.angles import wrap
from service.core.chart_kernel import weighted_centres
from service.core.classifier import MEASURES, CellClassifier
from service.core.errors import InvalidInputError, NotReadyError
from service.core.world import World

LEVEL = 1e-3


def _model(paper: World, *, cells_seen: int | None = None) -> CellClassifier:
    """A classifier on noisy bearings of the paper room; ``cells_seen`` leaves the later cells unusable."""
    rng = np.random.default_rng(11)
    positions, cells = paper.random_positions(40, rng)
    X = wrap(paper.bearings(positions) + rng.normal(0.0, 0.05, size=(positions.shape[0], 4)))
    if cells_seen is not None:
        keep = cells <= cells_seen
        X, cells = X[keep], cells[keep]
    return CellClassifier(15).fit(X, cells)


def _probes(paper: World) -> NDArray[np.float64]:
    """In-room, far-away, wrapping (uniform on the circle) and partly unseen bearing vectors, ``(m, 4)``."""
    rng = np.random.default_rng(12)
    inside = wrap(paper.bearings(paper.random_positions(6, rng)[0]) + rng.normal(0.0, 0.05, size=(90, 4)))
    far = paper.bearings(rng.uniform((-8.0, -8.0), (12.0, 14.0), size=(40, 2)))
    anywhere = rng.uniform(-np.pi, np.pi, size=(40, 4))  # many of these lie outside the no-wrap band
    P = np.vstack([inside, far, anywhere])
    P[rng.random(P.shape) < 0.2] = np.nan
    P[np.isnan(P).all(axis=1), 2] = 0.5
    return P


def _centres(paper: World) -> NDArray[np.float64]:
    centres = paper.cell_centres()
    centres.setflags(write=False)  # as a snapshot holds them
    return centres


def _radians(P: NDArray[np.float64]) -> NDArray[np.bool_]:
    return np.zeros(P.shape[0], dtype=np.bool_)


@pytest.mark.parametrize("metric", MEASURES)
@pytest.mark.parametrize("cells_seen", [None, 9])
def test_locator_equals_predict_proba_argmax_and_unknown(paper: World, metric: str, cells_seen: int | None) -> None:
    """Over every missing pattern, probes that wrap or lie far outside the room, and (``cells_seen=9``) cells
    without data, whose probability is 0."""
    clf = _model(paper, cells_seen=cells_seen)
    centres = _centres(paper)
    K = centres.shape[0]
    P = np.ascontiguousarray(_probes(paper))
    out = clf.locator(metric, LEVEL)(P, _radians(P), centres)
    assert out.shape == (P.shape[0], K + 2 + 2)
    proba = clf.predict_proba(P, metric)
    np.testing.assert_allclose(out[:, :K], proba, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(out[:, K : K + 2], proba @ centres, rtol=1e-9, atol=1e-9)
    assert out[:, K : K + 2].tobytes() == weighted_centres(out[:, :K], centres).tobytes()
    np.testing.assert_array_equal(out[:, K + 2], out[:, :K].argmax(axis=1))
    np.testing.assert_array_equal(out[:, K + 2] + 1, clf.predict(P, metric))
    np.testing.assert_array_equal(out[:, K + 3], clf.unknown(P, LEVEL))
    assert 0 < out[:, K + 3].sum() < P.shape[0], "the probes must exercise both answers"
    if cells_seen is not None:
        assert (out[:, cells_seen:K] == 0.0).all()


@pytest.mark.parametrize("metric", MEASURES)
def test_a_rows_answer_does_not_depend_on_the_other_rows(paper: World, metric: str) -> None:
    """Alone, in groups of 13, or in the whole batch reversed: the same bytes for every row."""
    clf = _model(paper, cells_seen=12)
    centres = _centres(paper)
    locate = clf.locator(metric, LEVEL)
    P = np.ascontiguousarray(_probes(paper))
    whole = locate(P, _radians(P), centres)
    reversed_ = locate(np.ascontiguousarray(P[::-1]), _radians(P), centres)[::-1]
    assert whole.tobytes() == np.ascontiguousarray(reversed_).tobytes()
    for start in range(0, P.shape[0], 13):
        group = np.ascontiguousarray(P[start : start + 13])
        assert locate(group, _radians(group), centres).tobytes() == whole[start : start + 13].tobytes()
    for i in range(P.shape[0]):
        alone = locate(np.ascontiguousarray(P[i : i + 1]), _radians(P[:1]), centres)
        assert alone[0].tobytes() == whole[i].tobytes()


def test_the_locator_takes_degrees_and_radians_row_by_row(paper: World) -> None:
    """A row sent in degrees gets the answer of its radians (as wire.to_radians converts them), bit for bit."""
    clf = _model(paper)
    centres = _centres(paper)
    P = _probes(paper)[:40]
    degrees = np.rad2deg(P)
    radians = np.array([wire.to_radians(row.tolist(), "deg") for row in degrees])
    mixed = np.ascontiguousarray(np.where(np.arange(40)[:, None] % 2 == 0, degrees, radians))
    deg = np.arange(40) % 2 == 0
    locate = clf.locator("naive_bayes", LEVEL)
    got = locate(mixed, deg, centres)
    assert got.tobytes() == locate(radians, _radians(radians), centres).tobytes()


def test_the_locator_refuses_what_predict_proba_refuses(paper: World) -> None:
    clf = _model(paper)
    centres = _centres(paper)
    locate = clf.locator("euclidean", LEVEL)
    cases = [
        (np.array([[0.1, 0.2, 0.3, 0.4], [0.1, np.inf, 0.3, 0.4]]), "finite"),
        (np.array([[0.1, 0.2, 0.3, 0.4], [np.nan] * 4]), "at least one landmark"),
        (np.array([[np.nan, 0.2, 0.3, 0.4], [np.nan, np.nan, -np.inf, np.nan]]), "finite"),
        (np.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.3]]), "expected 4 bearings"),
    ]
    for X, reason in cases:
        with pytest.raises(InvalidInputError, match=reason) as fast:
            locate(X, _radians(X), centres)
        with pytest.raises(InvalidInputError) as slow:
            clf.predict_proba(X, "euclidean")
        assert (fast.value.message, fast.value.field) == (slow.value.message, slow.value.field)
        assert fast.value.field == "bearings"
    # the first row at fault decides the message
    X = np.array([[np.nan] * 4, [0.1, np.inf, 0.3, 0.4]])
    with pytest.raises(InvalidInputError, match="at least one landmark"):
        locate(X, _radians(X), centres)


def test_the_locator_follows_a_refit_and_refuses_bad_arguments_each_call(paper: World) -> None:
    """The locator kept per (metric, level) belongs to one fit: a partial_fit gets a new one; a bad
    metric or level is refused on every call, not only the first."""
    clf = _model(paper)
    centres = _centres(paper)
    P = np.ascontiguousarray(_probes(paper)[:30])
    locate = clf.locator("mahalanobis", LEVEL)
    assert clf.locator("mahalanobis", LEVEL) is locate  # made once, kept
    before = locate(P, _radians(P), centres)
    rng = np.random.default_rng(5)
    positions, cells = paper.random_positions(30, rng)
    clf.partial_fit(wrap(paper.bearings(positions) + rng.normal(0.0, 0.3, size=(positions.shape[0], 4))), cells)
    after = clf.locator("mahalanobis", LEVEL)(P, _radians(P), centres)
    fresh = CellClassifier.from_stats(clf.stats_).locator("mahalanobis", LEVEL)
    assert after.tobytes() == fresh(P, _radians(P), centres).tobytes()
    assert after.tobytes() != before.tobytes()
    for _ in range(2):
        for level in (0.0, 1.0, 1.5):
            with pytest.raises(InvalidInputError) as err:
                clf.locator("mahalanobis", level)
            assert err.value.field == "level"
        with pytest.raises(InvalidInputError) as err:
            clf.locator("manhattan", LEVEL)
        assert err.value.field == "metric"


def test_the_locator_is_not_ready_without_a_usable_cell(paper: World) -> None:
    X = paper.bearings(paper.random_positions(1, np.random.default_rng(0))[0])
    few = CellClassifier(15).fit(X[:3], np.arange(1, 4))
    with pytest.raises(NotReadyError):
        few.locator("euclidean", LEVEL)
    with pytest.raises(NotReadyError):
        CellClassifier(15).locator("euclidean", LEVEL)


@pytest.mark.parametrize("metric", MEASURES)
def test_one_vector_gets_its_row_of_the_batch_in_every_shape(paper: World, metric: str) -> None:
    """``(L,)``, ``(1, L)`` and a plain list: ``(1, K)`` / ``(1,)`` answers equal to the batch's row."""
    clf = _model(paper, cells_seen=12)
    P = _probes(paper)
    proba, log_proba = clf.predict_proba(P, metric), clf.predict_log_proba(P, metric)
    cell, unknown = clf.predict(P, metric), clf.unknown(P, 0.01)
    for i in range(0, P.shape[0], 3):
        for one in (P[i], P[i : i + 1], list(P[i])):
            p1, u1 = clf.predict_proba(one, metric), clf.unknown(one, 0.01)
            assert p1.shape == (1, 15) and u1.shape == (1,) and u1.dtype == np.bool_
            np.testing.assert_allclose(p1[0], proba[i], rtol=1e-9, atol=1e-12)
            np.testing.assert_allclose(clf.predict_log_proba(one, metric)[0], log_proba[i], rtol=1e-9, atol=1e-9)
            assert clf.predict(one, metric)[0] == cell[i] and u1[0] == unknown[i]


@pytest.mark.parametrize(
    ("bearings", "message"),
    [
        ([np.inf, 0.0, 0.0, 0.0], "finite"),
        ([np.nan, np.nan, -np.inf, np.nan], "finite"),
        ([np.nan] * 4, "at least one landmark"),
        ([0.0, 0.0, 0.0], "expected 4 bearings"),
    ],
)
def test_single_vector_faults_are_worded_as_for_a_batch(paper: World, bearings: list[float], message: str) -> None:
    clf = _model(paper)
    for X in (np.array(bearings), np.array([bearings])):
        for call in (clf.predict_proba, clf.predict_log_proba, clf.predict):
            with pytest.raises(InvalidInputError, match=message) as err:
                call(X, "euclidean")
            assert err.value.field == "bearings"
        with pytest.raises(InvalidInputError, match=message):
            clf.unknown(X, 0.01)
    with pytest.raises(InvalidInputError) as err:
        clf.unknown(np.zeros(4), level=1.0)
    assert err.value.field == "level"

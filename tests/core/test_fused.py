"""The fused localize scoring (one pass for the posterior and the unknown test) equals the separate calls."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.typing import NDArray

from service import wire
from service.core.angles import wrap
from service.core.chart_kernel import weighted_centres
from service.core.classifier import MEASURES, CellClassifier
from service.core.errors import InvalidInputError
from service.core.metrics import KERNEL_ROWS, FusedScorer
from service.core.world import World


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


@pytest.mark.parametrize("metric", MEASURES)
@pytest.mark.parametrize("cells_seen", [None, 9])
def test_fused_equals_predict_proba_and_unknown(paper: World, metric: str, cells_seen: int | None) -> None:
    clf = _model(paper, cells_seen=cells_seen)
    P = _probes(paper)
    proba, d2, dof = clf.predict_proba_distance(P, metric)
    np.testing.assert_allclose(proba, clf.predict_proba(P, metric), rtol=1e-9, atol=1e-12)
    best = clf.predict(P, "mahalanobis") - 1
    rows = np.arange(P.shape[0])
    np.testing.assert_allclose(d2, clf.mahalanobis_sq(P)[rows, best], rtol=1e-9)
    np.testing.assert_array_equal(dof, np.sum(~np.isnan(P), axis=1))
    for level in (1e-3, 0.2):
        fused_proba, unknown = clf.predict_proba_unknown(P, metric, level)
        np.testing.assert_array_equal(unknown, clf.unknown(P, level))
        np.testing.assert_array_equal(fused_proba, proba)
    assert 0 < clf.unknown(P, 1e-3).sum() < P.shape[0], "the probes must exercise both answers"


@pytest.mark.parametrize("metric", MEASURES)
def test_single_vector_path_equals_the_batch_path(paper: World, metric: str) -> None:
    clf = _model(paper, cells_seen=12)
    P = _probes(paper)
    proba, d2, _ = clf.predict_proba_distance(P, metric)
    fused = clf.fitted_.fused[metric]
    for i in range(P.shape[0]):
        one_proba, one_d2, one_dof = clf.predict_proba_distance(P[i], metric)
        assert one_proba.shape == (1, 15) and one_d2.shape == (1,) and one_dof.shape == (1,)
        np.testing.assert_allclose(one_proba[0], proba[i], rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(one_d2[0], d2[i], rtol=1e-9)
        scores = fused.score(P[i : i + 1], "joint")
        # absolute slack too: a joint log-likelihood near 0 is a difference of terms of order 10
        np.testing.assert_allclose(scores.scores[0], clf.joint_log_likelihood(P[i], metric)[0], rtol=1e-12, atol=1e-12)
        assert scores.best[0] == np.argmax(clf.joint_log_likelihood(P[i], "mahalanobis")[0])


@pytest.mark.parametrize("metric", MEASURES)
@pytest.mark.parametrize("output", ["joint", "log_proba", "proba"])
def test_small_groups_take_the_compiled_kernel_equal_to_numpy_and_row_by_row(
    paper: World, metric: str, output: str
) -> None:
    """Groups of at most KERNEL_ROWS rows (compiled) equal the numpy path up to rounding, and each row alone exactly."""
    fused = _model(paper, cells_seen=12).fitted_.fused[metric]
    P = _probes(paper)  # 170 rows: numpy products
    big = fused.score(P, output)  # type: ignore[arg-type]
    for start in range(0, P.shape[0], KERNEL_ROWS):  # groups by missing pattern, each small: the kernel
        small = fused.score(P[start : start + KERNEL_ROWS], output)  # type: ignore[arg-type]
        rows = slice(start, start + KERNEL_ROWS)
        np.testing.assert_allclose(small.scores, big.scores[rows], rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(small.best, big.best[rows])
        np.testing.assert_allclose(small.d2_best, big.d2_best[rows], rtol=1e-9, atol=1e-12)
        for i in range(start, min(start + KERNEL_ROWS, P.shape[0])):
            alone = fused.score(P[i : i + 1], output)  # type: ignore[arg-type]
            assert alone.scores[0].tobytes() == small.scores[i - start].tobytes()
            assert (alone.best[0], alone.d2_best[0]) == (small.best[i - start], small.d2_best[i - start])


@pytest.mark.parametrize("metric", MEASURES)
@pytest.mark.parametrize("cells_seen", [None, 9])
def test_locate_rows_equals_scores_argmax_and_weighted_centres_bit_for_bit(
    paper: World, metric: str, cells_seen: int | None
) -> None:
    """One compiled call per pattern gives exactly what score_rows, numpy.argmax and weighted_centres give.

    Over groups mixing every missing pattern, probes that wrap or lie far outside
    the room, and (``cells_seen=9``) cells without data, whose probability is 0.
    """
    clf = _model(paper, cells_seen=cells_seen)
    fused = clf.fitted_.fused[metric]
    centres = paper.cell_centres()
    centres.setflags(write=False)  # as a snapshot holds them
    K = centres.shape[0]
    P = _probes(paper)
    unknown = clf.unknown(P, 1e-3)
    for start in range(0, P.shape[0], 13):
        rows = slice(start, start + 13)
        raw = np.ascontiguousarray(P[rows])
        located = clf.locate_rows(raw, np.zeros(raw.shape[0], dtype=np.bool_), metric, 1e-3, centres)
        scores = fused.score_rows(raw.tolist(), "proba")
        assert located[:, :K].tobytes() == scores.scores.tobytes()
        assert located[:, K : K + 2].tobytes() == weighted_centres(scores.scores, centres).tobytes()
        np.testing.assert_array_equal(located[:, K + 2], scores.scores.argmax(axis=1))
        np.testing.assert_array_equal(located[:, K + 3], unknown[rows])
        for i in range(raw.shape[0]):
            alone = clf.locate_rows(raw[i : i + 1], np.zeros(1, dtype=np.bool_), metric, 1e-3, centres)
            assert alone[0].tobytes() == located[i].tobytes()
    if cells_seen is not None:
        assert (located[:, cells_seen:K] == 0.0).all()
    everything = clf.locate_rows(P, np.zeros(P.shape[0], dtype=np.bool_), metric, 1e-3, centres)
    np.testing.assert_allclose(everything[:, :K], clf.predict_proba(P, metric), rtol=1e-9, atol=1e-12)
    assert 0 < everything[:, K + 3].sum() < P.shape[0], "the probes must exercise both answers"


def test_locate_rows_takes_degrees_and_radians_row_by_row(paper: World) -> None:
    """A row sent in degrees gets the answer of its radians (as wire.to_radians converts them), bit for bit."""
    clf = _model(paper)
    centres = paper.cell_centres()
    P = _probes(paper)[:40]
    degrees = np.rad2deg(P)
    radians = np.array([wire.to_radians(row.tolist(), "deg") for row in degrees])
    mixed = np.where(np.arange(40)[:, None] % 2 == 0, degrees, radians)
    deg = np.arange(40) % 2 == 0
    got = clf.locate_rows(mixed, deg, "naive_bayes", 1e-3, centres)
    expected = clf.locate_rows(radians, np.zeros(40, dtype=np.bool_), "naive_bayes", 1e-3, centres)
    assert got.tobytes() == expected.tobytes()


def test_locate_rows_refuses_what_predict_proba_refuses(paper: World) -> None:
    clf = _model(paper)
    centres = paper.cell_centres()
    no = np.zeros(2, dtype=np.bool_)
    cases = [
        (np.array([[0.1, 0.2, 0.3, 0.4], [0.1, np.inf, 0.3, 0.4]]), "finite"),
        (np.array([[0.1, 0.2, 0.3, 0.4], [np.nan] * 4]), "at least one landmark"),
        (np.array([[0.1, 0.2, 0.3], [0.1, 0.2, 0.3]]), "expected 4 bearings"),
    ]
    for X, reason in cases:
        with pytest.raises(InvalidInputError, match=reason) as fast:
            clf.locate_rows(X, no, "euclidean", 1e-3, centres)
        with pytest.raises(InvalidInputError) as slow:
            clf.predict_proba(X, "euclidean")
        assert (fast.value.message, fast.value.field) == (slow.value.message, slow.value.field)
        assert fast.value.field == "bearings"


def test_locate_rows_follows_a_refit_and_checks_its_arguments_each_call(paper: World) -> None:
    """The compiled call kept per (metric, level) belongs to one fit: a partial_fit gets a new one; a bad
    metric or level is refused on every call, not only the first."""
    clf = _model(paper)
    centres = paper.cell_centres()
    P = np.ascontiguousarray(_probes(paper)[:30])
    no = np.zeros(P.shape[0], dtype=np.bool_)
    before = clf.locate_rows(P, no, "mahalanobis", 1e-3, centres)
    rng = np.random.default_rng(5)
    positions, cells = paper.random_positions(30, rng)
    clf.partial_fit(wrap(paper.bearings(positions) + rng.normal(0.0, 0.3, size=(positions.shape[0], 4))), cells)
    after = clf.locate_rows(P, no, "mahalanobis", 1e-3, centres)
    fresh = CellClassifier.from_stats(clf.stats_)
    assert after.tobytes() == fresh.locate_rows(P, no, "mahalanobis", 1e-3, centres).tobytes()
    assert after.tobytes() != before.tobytes()
    for _ in range(2):
        with pytest.raises(InvalidInputError, match="level"):
            clf.locate_rows(P, no, "mahalanobis", 1.5, centres)
        with pytest.raises(InvalidInputError, match="metric"):
            clf.locate_rows(P, no, "manhattan", 1e-3, centres)


def test_fused_log_proba_output(paper: World) -> None:
    clf = _model(paper)
    P = _probes(paper)
    fused = clf.fitted_.fused["naive_bayes"]
    expected = clf.predict_log_proba(P, "naive_bayes")
    np.testing.assert_allclose(fused.score(P, "log_proba").scores, expected, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(fused.score(P[:1], "log_proba").scores, expected[:1], rtol=1e-9, atol=1e-9)


def test_fused_scorer_refuses_scorers_of_other_cells(paper: World) -> None:
    a = _model(paper).fitted_.scorers
    b = _model(paper, cells_seen=9).fitted_.scorers
    with pytest.raises(ValueError, match="share"):
        FusedScorer(a["euclidean"], b["mahalanobis"])


def test_fused_refuses_a_bad_level(paper: World) -> None:
    clf = _model(paper)
    with pytest.raises(InvalidInputError) as err:
        clf.predict_proba_unknown(np.zeros(4), "euclidean", level=1.0)
    assert err.value.field == "level"


def test_single_vector_unknown_and_shapes_match_the_batch(paper: World) -> None:
    clf = _model(paper)
    P = _probes(paper)
    proba, unknown = clf.predict_proba_unknown(P, "mahalanobis", 0.01)
    for i in range(P.shape[0]):
        for one in (P[i], P[i : i + 1], list(P[i])):  # (L,), (1, L) and a plain list (the general path)
            p1, u1 = clf.predict_proba_unknown(one, "mahalanobis", 0.01)
            assert p1.shape == (1, 15) and u1.shape == (1,) and u1.dtype == np.bool_
            np.testing.assert_allclose(p1[0], proba[i], rtol=1e-9, atol=1e-12)
            assert u1[0] == unknown[i]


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
        for call in (clf.predict_proba_unknown, clf.predict_proba_distance, clf.predict_proba):
            with pytest.raises(InvalidInputError, match=message) as err:
                call(X, "euclidean")
            assert err.value.field == "bearings"

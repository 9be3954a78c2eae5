"""CellStats and its validators, at their edges: exact refusals, one landmark, one row, float64, read-only.

Written for the mutation audit (docs/mutation.md): each test pins behaviour
that ``make mutate`` found unpinned in service/core/stats.py -- the message and
field of every refusal (they reach REST and zenoh clients), single rows and
single landmarks, a batch whose first landmark is never seen, float64 storage
and read-only arrays, and NaN rather than a number where too few rows exist.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from service.core.errors import InvalidInputError
from service.core.stats import CellStats, validate_bearings, validate_cells

K, L = 3, 2


def _refusal(call: Callable[[], Any]) -> tuple[str | None, str]:
    with pytest.raises(InvalidInputError) as err:
        call()
    assert type(err.value) is InvalidInputError
    return err.value.field, err.value.message


GOOD = CellStats.empty(K, L).to_arrays()


@pytest.mark.parametrize(
    ("call", "field", "message"),
    [
        (lambda: validate_bearings([["a", "b"]]), "bearings", "bearings must be numbers (radians) or NaN for unseen"),
        (
            lambda: validate_bearings([["a"]], field="q.b"),
            "q.b",
            "bearings must be numbers (radians) or NaN for unseen",
        ),
        (
            lambda: validate_bearings(0.5),
            "bearings",
            "bearings must have shape (m, n_landmarks), got ()",
        ),
        (
            lambda: validate_bearings(np.zeros((2, 2, 2))),
            "bearings",
            "bearings must have shape (m, n_landmarks), got (2, 2, 2)",
        ),
        (
            lambda: validate_bearings(np.zeros((2, 0)), field="x"),
            "x",
            "bearings must have shape (m, n_landmarks), got (2, 0)",
        ),
        (lambda: validate_bearings(np.zeros((2, 3)), 2), "bearings", "expected 2 bearings per vector, got 3"),
        (lambda: validate_bearings(np.zeros((2, 3)), 2, field="y"), "y", "expected 2 bearings per vector, got 3"),
        (
            lambda: validate_bearings([[0.0, -np.inf]]),
            "bearings",
            "bearings must be finite (use NaN for an unseen landmark)",
        ),
        (
            lambda: validate_bearings([[np.inf]], field="z"),
            "z",
            "bearings must be finite (use NaN for an unseen landmark)",
        ),
        (lambda: validate_cells([1, 2], K, 3), "cells", "cells must have shape (3,), got (2,)"),
        (lambda: validate_cells([[1]], K, 1), "cells", "cells must have shape (1,), got (1, 1)"),
        (lambda: validate_cells([1.5], K, 1), "cells", "cells must be integers (1-based cell numbers)"),
        (lambda: validate_cells([1.0, 2.5], K, 2), "cells", "cells must be integers (1-based cell numbers)"),
        (lambda: validate_cells([0, 2], K, 2), "cells", "cells must lie in 1..3, got 0..2"),
        (lambda: validate_cells([1, 4], K, 2), "cells", "cells must lie in 1..3, got 1..4"),
        (lambda: CellStats.empty(0, L), "n_cells", "n_cells must be at least 1"),
        (lambda: CellStats.empty(K, 0), "n_landmarks", "n_landmarks must be at least 1"),
        (
            lambda: CellStats(np.zeros((0, L)), np.zeros(0), *[np.zeros((0, L, L))] * 3),
            "stats",
            "ref must have shape (n_cells, n_landmarks), got (0, 2)",
        ),
        (
            lambda: CellStats(np.zeros((K, 0)), np.zeros(K), *[np.zeros((K, 0, 0))] * 3),
            "stats",
            "ref must have shape (n_cells, n_landmarks), got (3, 0)",
        ),
        (
            lambda: CellStats(np.zeros(K), np.zeros(K), *[np.zeros((K, 1, 1))] * 3),
            "stats",
            "ref must have shape (n_cells, n_landmarks), got (3,)",
        ),
        (
            lambda: CellStats(np.zeros((K, L)), np.zeros(K + 1), *[np.zeros((K, L, L))] * 3),
            "stats",
            "count must have shape (3,), got (4,)",
        ),
        (
            lambda: CellStats(
                np.zeros((K, L)), np.zeros(K), np.zeros((K, L, L)), np.full((K, L, L), np.inf), np.zeros((K, L, L))
            ),
            "stats",
            "pair_sum must be finite",
        ),
        (
            lambda: CellStats.from_arrays({k: v for k, v in GOOD.items() if k not in ("ref", "count")}),
            "stats",
            "statistics arrays missing: ['ref', 'count']",
        ),
        (
            lambda: CellStats.from_arrays({**GOOD, "count": np.array(["a", "b", "c"])}),
            "stats",
            "statistics arrays must be numeric",
        ),
        (lambda: CellStats.empty(K, L).merge("stats"), "stats", "can only merge CellStats with CellStats"),  # type: ignore[arg-type]
        (
            lambda: CellStats.empty(K, L).merge(CellStats.empty(K, L + 1)),
            "stats",
            "cannot merge statistics of shape (3, 3) into (3, 2)",
        ),
    ],
)
def test_every_refusal_names_its_field_and_says_what_is_wrong(
    call: Callable[[], Any], field: str, message: str
) -> None:
    assert _refusal(call) == (field, message)


def test_one_vector_and_one_landmark_are_accepted() -> None:
    np.testing.assert_allclose(validate_bearings([0.1, 4.0]), [[0.1, 4.0 - 2 * np.pi]])  # one vector -> (1, L)
    np.testing.assert_allclose(validate_bearings([[0.3], [0.4]]), [[0.3], [0.4]])  # one landmark
    np.testing.assert_allclose(validate_bearings([[0.3]], 1), [[0.3]])
    assert validate_bearings([[np.nan, 0.0]]).dtype == np.float64
    one = CellStats.empty(2, 1)
    assert (one.n_cells, one.n_landmarks) == (2, 1)
    np.testing.assert_allclose(one.update([[0.2], [0.4]], [2, 2]).means(), [[np.nan], [0.3]])


def test_cells_one_scalar_integral_floats_and_zero_based_result() -> None:
    np.testing.assert_array_equal(validate_cells(2, K, 1), [1])  # a scalar is one label
    np.testing.assert_array_equal(validate_cells([1.0, 3.0], K, 2), [0, 2])  # integral floats are fine
    np.testing.assert_array_equal(validate_cells(np.array([3, 1], dtype=np.int32), K, 2), [2, 0])
    assert validate_cells([], K, 0).shape == (0,)


def test_a_single_row_is_learned() -> None:
    s = CellStats.empty(K, L).update([[0.5, -0.5]], [2])
    np.testing.assert_array_equal(s.counts, [0, 1, 0])
    np.testing.assert_allclose(s.means()[1], [0.5, -0.5])
    assert np.isnan(s.means()[[0, 2]]).all()
    s2 = s.update([0.7, -0.7], [2])  # and a single vector
    np.testing.assert_array_equal(s2.counts, [0, 2, 0])
    np.testing.assert_allclose(s2.means()[1], [0.6, -0.6])


def test_an_empty_batch_changes_nothing() -> None:
    s = CellStats.empty(K, L).update([[0.5, -0.5]], [2])
    same = s.update(np.zeros((0, L)), [])
    for name in ("ref", "count", "pair_count", "pair_sum", "outer_sum"):
        np.testing.assert_array_equal(getattr(same, name), getattr(s, name))


def test_a_landmark_never_seen_in_a_batch_does_not_stop_the_next_one() -> None:
    X = np.array([[np.nan, 0.2, 1.0], [np.nan, 0.4, 1.2]])
    s = CellStats.empty(K, 3).update(X, [1, 1])
    assert np.isnan(s.ref[0, 0])
    np.testing.assert_allclose(s.ref[0, 1:], [0.2, 1.0])
    np.testing.assert_allclose(s.means()[0], [np.nan, 0.3, 1.1])
    np.testing.assert_array_equal(s.seen_counts[0], [0, 2, 2])


def test_arrays_are_float64_copies_and_read_only() -> None:
    ref = np.zeros((K, L), dtype=np.int64)
    count = np.zeros(K, dtype=np.int64)
    sums = np.zeros((K, L, L), dtype=np.int32)
    s = CellStats(ref, count, sums, sums, sums)
    for name in ("ref", "count", "pair_count", "pair_sum", "outer_sum"):
        arr = getattr(s, name)
        assert arr.dtype == np.float64, name
        assert not arr.flags.writeable, name
        with pytest.raises(ValueError):
            arr.flat[0] = 1.0
    ref[0, 0] = 7  # the caller's arrays stay the caller's
    sums[0, 0, 0] = 7
    assert s.ref[0, 0] == 0.0 and s.pair_sum[0, 0, 0] == 0.0
    back = CellStats.from_arrays({k: v.astype(np.float32) for k, v in s.to_arrays().items()})
    assert all(getattr(back, n).dtype == np.float64 for n in ("ref", "count", "pair_count", "pair_sum", "outer_sum"))


def test_moments_are_nan_where_too_few_rows() -> None:
    s = CellStats.empty(K, L).update([[0.1, 0.2], [0.3, 0.6], [1.0, 1.0]], [1, 1, 2])
    np.testing.assert_allclose(s.means()[:2], [[0.2, 0.4], [1.0, 1.0]])  # one row is enough for a mean
    assert np.isnan(s.means()[2]).all()
    v0, v1, v2 = s.variances(0), s.variances(1), s.variances(2)
    np.testing.assert_allclose(v0[0], [0.01, 0.04])
    np.testing.assert_allclose(v1[0], [0.02, 0.08])
    np.testing.assert_allclose(v0[1], [0.0, 0.0])
    assert np.isnan(v1[1]).all()  # one row: no ddof=1 variance
    assert np.isnan(v2[0]).all()  # two rows: no ddof=2 variance (not a division by zero)
    assert np.isnan(v0[2]).all()  # no rows at all
    np.testing.assert_allclose(s.covariances(1)[0], [[0.02, 0.04], [0.04, 0.08]])

"""CellStats: wrap-safe sufficient statistics, pure updates and merges, array round-trips."""

from __future__ import annotations

import itertools
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from numpy.typing import NDArray

from service.core.angles import wrap
from service.core.errors import InvalidInputError
from service.core.stats import ARRAY_NAMES, CellStats

N_CELLS = 4
N_LANDMARKS = 3


def straddling_data(seed: int, m: int, p_unseen: float) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Bearings of ``m`` rows in 4 cells; cell 1 straddles +-pi on landmark 0, some bearings NaN."""
    rng = np.random.default_rng(seed)
    cells = rng.integers(1, N_CELLS + 1, size=m)
    centres = np.array([[np.pi - 0.01, 0.3, -1.0], [0.5, 1.0, 2.0], [-2.0, -0.5, 3.1], [1.5, -3.1, 0.0]])
    X = wrap(centres[cells - 1] + rng.normal(0.0, 0.05, size=(m, N_LANDMARKS)))
    X[rng.random(X.shape) < p_unseen] = np.nan
    return X, cells


def assert_stats_close(a: CellStats, b: CellStats) -> None:
    """Equal references and counts; sums equal to float tolerance."""
    np.testing.assert_array_equal(a.ref, b.ref)
    np.testing.assert_array_equal(a.count, b.count)
    np.testing.assert_array_equal(a.pair_count, b.pair_count)
    np.testing.assert_allclose(a.pair_sum, b.pair_sum, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(a.outer_sum, b.outer_sum, rtol=1e-10, atol=1e-10)


@settings(max_examples=40, deadline=None)
@given(
    seed=st.integers(0, 10_000),
    m=st.integers(1, 60),
    p_unseen=st.sampled_from([0.0, 0.2]),
    cuts=st.lists(st.integers(0, 60), max_size=6),
)
def test_fit_equals_partial_fit_over_any_chunking(seed: int, m: int, p_unseen: float, cuts: list[int]) -> None:
    X, cells = straddling_data(seed, m, p_unseen)
    whole = CellStats.from_data(X, cells, N_CELLS)
    bounds = [0, *sorted(min(c, m) for c in cuts), m]
    chunked = CellStats.empty(N_CELLS, N_LANDMARKS)
    for lo, hi in itertools.pairwise(bounds):
        chunked = chunked.update(X[lo:hi], cells[lo:hi])
    assert_stats_close(whole, chunked)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), m=st.integers(2, 60), cut=st.integers(0, 60))
def test_merge_of_two_parts_equals_fit_of_the_whole(seed: int, m: int, cut: int) -> None:
    X, cells = straddling_data(seed, m, 0.2)
    k = min(cut, m)
    whole = CellStats.from_data(X, cells, N_CELLS)
    first = CellStats.from_data(X[:k], cells[:k], N_CELLS)
    second = CellStats.from_data(X[k:], cells[k:], N_CELLS)
    merged = first.merge(second)
    assert_stats_close(whole, merged)
    # Merging in the other order gives other references but the same moments.
    swapped = second.merge(first)
    diff = wrap(swapped.means() - whole.means())
    np.testing.assert_array_equal(np.isnan(diff), np.isnan(whole.means()))
    np.testing.assert_allclose(np.nan_to_num(diff), 0.0, atol=1e-12)
    np.testing.assert_allclose(swapped.covariances(), whole.covariances(), atol=1e-12, equal_nan=True)


def test_moments_match_numpy_on_a_cell_straddling_pi() -> None:
    rng = np.random.default_rng(0)
    true_mean = np.array([np.pi - 0.02, -np.pi + 0.01, 1.0])
    linear = true_mean + rng.normal(0.0, 0.05, size=(500, 3))
    X = wrap(linear)
    assert (X[:, 0] < 0).any() and (X[:, 0] > 0).any(), "the cell must straddle +-pi"
    stats = CellStats.from_data(X, np.ones(500, dtype=int), 1)
    np.testing.assert_allclose(wrap(stats.means()[0] - linear.mean(axis=0)), 0.0, atol=1e-12)
    np.testing.assert_allclose(stats.covariances(ddof=1)[0], np.cov(linear.T), rtol=1e-9)
    np.testing.assert_allclose(stats.variances()[0], linear.var(axis=0), rtol=1e-9)


def test_pairwise_complete_covariance_with_missing_bearings() -> None:
    X, cells = straddling_data(3, 400, 0.3)
    stats = CellStats.from_data(X, cells, N_CELLS)
    k, j, l = 1, 0, 2  # cell 2 does not straddle, so linear numpy statistics apply
    rows = (cells == k + 1) & ~np.isnan(X[:, j]) & ~np.isnan(X[:, l])
    expected = np.cov(X[rows][:, [j, l]].T, ddof=0)[0, 1]
    assert stats.pair_count[k, j, l] == rows.sum()
    np.testing.assert_allclose(stats.covariances()[k, j, l], expected, rtol=1e-9)
    seen = (cells == k + 1) & ~np.isnan(X[:, j])
    np.testing.assert_allclose(stats.means()[k, j], X[seen, j].mean(), rtol=1e-12)
    assert stats.seen_counts[k, j] == seen.sum()


def test_counts_and_unseen_cells() -> None:
    X, cells = straddling_data(1, 30, 0.0)
    stats = CellStats.from_data(X, np.where(cells == 4, 3, cells), N_CELLS)
    assert stats.counts.shape == (N_CELLS,)
    assert stats.counts[3] == 0 and stats.counts.sum() == 30
    assert np.isnan(stats.means()[3]).all()


def test_update_and_merge_are_pure() -> None:
    X, cells = straddling_data(2, 20, 0.1)
    empty = CellStats.empty(N_CELLS, N_LANDMARKS)
    once = empty.update(X, cells)
    assert empty.counts.sum() == 0
    twice = once.merge(once)
    assert once.counts.sum() == 20 and twice.counts.sum() == 40
    with pytest.raises(ValueError):
        once.count[0] = 5.0  # read-only arrays


def test_arrays_round_trip_through_npz_without_pickle(tmp_path: Path) -> None:
    X, cells = straddling_data(4, 50, 0.2)
    stats = CellStats.from_data(X, cells, N_CELLS)
    arrays = stats.to_arrays()
    assert set(arrays) == set(ARRAY_NAMES)
    assert all(a.dtype.kind == "f" for a in arrays.values())
    path = tmp_path / "stats.npz"
    np.savez(path, **arrays)
    with np.load(path, allow_pickle=False) as loaded:
        back = CellStats.from_arrays(loaded)
    assert_stats_close(stats, back)


@pytest.mark.parametrize(
    ("X", "cells", "field"),
    [
        (np.zeros((3, 2)), [1, 2, 3], "bearings"),  # wrong length
        (np.array([[0.0, np.inf, 0.0]]), [1], "bearings"),
        (np.array([[0.0, 0.0, 0.0]]), [5], "cells"),
        (np.array([[0.0, 0.0, 0.0]]), [0], "cells"),
        (np.array([[0.0, 0.0, 0.0]]), [1.5], "cells"),
        (np.zeros((2, 3)), [1], "cells"),
        ([["a", "b", "c"]], [1], "bearings"),
    ],
)
def test_bad_updates_raise_typed_errors(X: object, cells: object, field: str) -> None:
    with pytest.raises(InvalidInputError) as err:
        CellStats.empty(N_CELLS, N_LANDMARKS).update(X, cells)  # type: ignore[arg-type]
    assert err.value.field == field


def test_bad_construction_and_merge_raise_typed_errors() -> None:
    with pytest.raises(InvalidInputError):
        CellStats.empty(0, 3)
    with pytest.raises(InvalidInputError):
        CellStats.empty(N_CELLS, N_LANDMARKS).merge(CellStats.empty(N_CELLS + 1, N_LANDMARKS))
    good = CellStats.empty(N_CELLS, N_LANDMARKS).to_arrays()
    with pytest.raises(InvalidInputError, match="missing"):
        CellStats.from_arrays({k: v for k, v in good.items() if k != "outer_sum"})
    with pytest.raises(InvalidInputError, match="shape"):
        CellStats.from_arrays({**good, "count": np.zeros(N_CELLS + 1)})
    with pytest.raises(InvalidInputError, match="finite"):
        CellStats.from_arrays({**good, "pair_sum": np.full((N_CELLS, 3, 3), np.nan)})

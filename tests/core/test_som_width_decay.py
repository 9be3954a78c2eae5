"""The SOM neighbourhood width shrinks over training (issue 19: a width that never decays went unnoticed).

Behaviour, not schedule internals: on points spread evenly along a line, a
1 x 4 map whose width decays to ``sigma_end`` ends as k-medoids / k-means
(each neuron at the centre of its own quarter, in order along the map), while
a width stuck at ``sigma_start`` keeps pulling the end neurons towards their
neighbours, so the outer two sit well inside their quarters.
"""

from __future__ import annotations

import numpy as np
import pytest

from service.core.som import EuclideanSOM, GeodesicSOM
from service.core.som_grid import widths

X_LINE = (np.arange(80) + 0.5) / 80
D_LINE = np.abs(X_LINE[:, None] - X_LINE[None, :])
QUARTER_CENTRES = np.array([0.125, 0.375, 0.625, 0.875])
#: a quarter is 0.25 wide; a map whose width never decays leaves its end neurons 0.12 to 0.25 inside
TOL = 0.03


def _in_order_at_quarter_centres(positions: np.ndarray) -> None:
    ordered = positions if positions[0] < positions[-1] else positions[::-1]  # either direction along the line
    assert np.all(np.diff(ordered) > 0), positions  # the map keeps its topological order
    np.testing.assert_allclose(ordered, QUARTER_CENTRES, atol=TOL)


@pytest.mark.parametrize("init", ["mds", "random"])
@pytest.mark.parametrize("seed", [0, 1])
def test_geodesic_som_ends_with_each_neuron_at_its_own_quarter(init: str, seed: int) -> None:
    som = GeodesicSOM(1, 4, density_k=0, init=init, random_seed=seed).fit(D_LINE)
    _in_order_at_quarter_centres(X_LINE[som.prototypes_])
    # each neuron's label region is about its own quarter: 20 of the 80 vertices apiece, give or take the medoid's step
    assert np.all(np.abs(np.bincount(som.labels_, minlength=5)[1:] - 20) <= 2), np.bincount(som.labels_)


@pytest.mark.parametrize("init", ["pca", "random"])
@pytest.mark.parametrize("seed", [0, 1])
def test_euclidean_som_ends_with_each_neuron_at_its_own_quarter(init: str, seed: int) -> None:
    X = np.column_stack((X_LINE, 0.5 * X_LINE))  # radians, far from the wrap
    som = EuclideanSOM(1, 4, init=init, random_seed=seed).fit(X)
    _in_order_at_quarter_centres(som.prototypes_[:, 0])


def test_a_width_held_at_its_start_value_shrinks_the_map() -> None:
    """The contrast the tests above rely on: no decay (end = start) leaves the end neurons far inside."""
    som = GeodesicSOM(1, 4, density_k=0, init="random", random_seed=0, sigma_end=2.0).fit(D_LINE)
    ends = np.sort(X_LINE[som.prototypes_])[[0, -1]]
    assert ends[0] > QUARTER_CENTRES[0] + 0.1 and ends[1] < QUARTER_CENTRES[-1] - 0.1


def test_width_schedule_runs_from_start_to_end_decreasing() -> None:
    w = widths(10, 4.0, 0.5)
    assert w.shape == (10,)
    assert w[0] == pytest.approx(4.0) and w[-1] == pytest.approx(0.5)
    assert np.all(np.diff(w) < 0)
    np.testing.assert_allclose(w[1:] / w[:-1], (0.5 / 4.0) ** (1 / 9))  # geometric
    np.testing.assert_allclose(widths(1, 3.0, 0.2), [3.0])

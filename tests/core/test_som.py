"""Geodesic and Euclidean SOMs: labels, reproducibility, options, persistence, unsupervised cells."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.core.errors import InvalidInputError, NotReadyError
from service.core.graph import GeodesicGraph, build_graph
from service.core.graph_eval import simulate_walk, som_scores
from service.core.som import EuclideanSOM, GeodesicSOM, area_weights, distinct_medians, neuron_classifier
from service.core.world import paper_world

STEP = 0.3


@pytest.fixture(scope="module")
def walk() -> tuple[np.ndarray, np.ndarray]:
    return simulate_walk(paper_world(), 600, STEP, 1.0, seed=2)


@pytest.fixture(scope="module")
def graph(walk: tuple[np.ndarray, np.ndarray]) -> GeodesicGraph:
    return build_graph(walk[0], step=STEP)


@pytest.fixture(scope="module")
def som(graph: GeodesicGraph) -> GeodesicSOM:
    return GeodesicSOM(5, 3, random_seed=0).fit(graph)


def test_labels_are_one_based_and_every_neuron_is_used(som: GeodesicSOM, graph: GeodesicGraph) -> None:
    assert som.labels_.shape == (graph.n_vertices,)
    assert set(np.unique(som.labels_)) == set(range(1, 16))
    assert len(set(som.prototypes_.tolist())) == 15


def test_neuron_of_vertices_matches_training_labels(som: GeodesicSOM, graph: GeodesicGraph) -> None:
    assert np.array_equal(som.neuron_of(graph.vertices), som.labels_)


def test_geodesic_som_spreads_better_than_euclidean(som: GeodesicSOM, walk: tuple[np.ndarray, np.ndarray]) -> None:
    X, P = walk
    world = paper_world()
    geo = som_scores(world, som.labels_, P)
    euc = som_scores(world, EuclideanSOM(5, 3, random_seed=0).fit(X).labels_, P)
    assert geo["spread"] < 0.35 and geo["purity"] > 0.65
    assert geo["spread"] < euc["spread"] and geo["purity"] > euc["purity"]


def test_random_init_is_reproducible_by_seed(graph: GeodesicGraph) -> None:
    a = GeodesicSOM(3, 3, init="random", random_seed=4).fit(graph)
    b = GeodesicSOM(3, 3, init="random", random_seed=4).fit(graph)
    c = GeodesicSOM(3, 3, init="random", random_seed=5, epochs=1).fit(graph)
    assert np.array_equal(a.prototypes_, b.prototypes_)
    assert not np.array_equal(a.prototypes_, c.prototypes_)


def test_options_are_checked_with_the_choices_listed() -> None:
    with pytest.raises(InvalidInputError) as e:
        GeodesicSOM(2, 2, neighborhood="mexican_hat")
    assert e.value.field == "neighborhood" and "gaussian" in str(e.value)
    with pytest.raises(InvalidInputError) as e:
        GeodesicSOM(2, 2, init="pca")
    assert e.value.field == "init" and "mds" in str(e.value)
    with pytest.raises(InvalidInputError):
        EuclideanSOM(2, 2, init="mds")
    with pytest.raises(NotReadyError):
        GeodesicSOM(2, 2).neuron_of(np.zeros((1, 4)))


def test_round_trip_through_npz(som: GeodesicSOM, walk: tuple[np.ndarray, np.ndarray], tmp_path: Path) -> None:
    X, _ = walk
    arrays: dict[str, Any] = som.to_arrays()
    assert all(np.asarray(v).dtype.kind in "if" for v in arrays.values())
    np.savez(tmp_path / "som.npz", **arrays)
    with np.load(tmp_path / "som.npz", allow_pickle=False) as f:
        back = GeodesicSOM.from_arrays(dict(f))
    assert np.array_equal(back.neuron_of(X[:50]), som.neuron_of(X[:50]))

    euc = EuclideanSOM(5, 3, random_seed=0).fit(X)
    euc_arrays: dict[str, Any] = euc.to_arrays()
    np.savez(tmp_path / "euc.npz", **euc_arrays)
    with np.load(tmp_path / "euc.npz", allow_pickle=False) as f:
        euc_back = EuclideanSOM.from_arrays(dict(f))
    assert np.array_equal(euc_back.neuron_of(X), euc.labels_)


def test_fit_on_a_bare_matrix(graph: GeodesicGraph, som: GeodesicSOM) -> None:
    bare = GeodesicSOM(5, 3, random_seed=0).fit(graph.distances_, bearings=graph.vertices)
    assert np.array_equal(bare.labels_, som.labels_)
    assert np.array_equal(bare.neuron_of(graph.vertices), som.labels_)
    with pytest.raises(NotReadyError):
        GeodesicSOM(5, 3).fit(graph.distances_).neuron_of(graph.vertices)
    with pytest.raises(InvalidInputError):
        GeodesicSOM(2, 2).fit(np.zeros((3, 4)))


def test_distinct_medians_never_share_a_vertex() -> None:
    cost = np.array([[1.0, 2.0, 3.0], [1.0, 5.0, 2.5], [0.5, 9.0, 9.0]])
    out = distinct_medians(cost)
    assert sorted(out.tolist()) == [0, 1, 2]
    assert out[2] == 0  # the neuron with the cheapest best vertex picks first


def test_area_weights_favour_sparse_regions() -> None:
    # points on a line: dense on the left, sparse on the right
    x = np.r_[np.linspace(0, 1, 50), np.linspace(1.1, 5, 10)]
    w = area_weights(np.abs(x[:, None] - x[None]), k=3)
    assert w[-5:].mean() > 5 * w[:20].mean()
    assert w.mean() == pytest.approx(1.0)


def test_neurons_give_three_measures_without_labels(som: GeodesicSOM, walk: tuple[np.ndarray, np.ndarray]) -> None:
    X, _ = walk
    clf = neuron_classifier(som, X)
    labels = som.neuron_of(X)
    for metric in ("euclidean", "naive_bayes", "mahalanobis"):
        proba = clf.predict_proba(X, metric)
        assert proba.shape == (len(X), 15)
        assert np.allclose(proba.sum(axis=1), 1.0)
    agree = np.mean(clf.predict(X, "mahalanobis") == labels)
    assert agree > 0.8

"""Geodesic graph: metric properties, reproducibility, queries and their attach rule, persistence, errors."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.core.angles import wrapped_residual
from service.core.errors import InvalidInputError
from service.core.graph import METHOD_NAMES, GeodesicGraph, build_graph
from service.core.graph_eval import simulate_walk
from service.core.world import paper_world

STEP = 0.2


@pytest.fixture(scope="module")
def walk() -> tuple[np.ndarray, np.ndarray]:
    """A 300-step noisy walk in the paper room: (bearings, positions)."""
    return simulate_walk(paper_world(), 300, STEP, 1.0, seed=3)


@pytest.fixture(scope="module")
def graphs(walk: tuple[np.ndarray, np.ndarray]) -> dict[str, GeodesicGraph]:
    X, P = walk
    return {m: build_graph(X, positions=P, method=m, step=STEP, rng=7) for m in METHOD_NAMES}


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_distances_are_symmetric_with_zero_diagonal(graphs: dict[str, GeodesicGraph], method: str) -> None:
    D = graphs[method].distances_
    assert np.array_equal(D, D.T)
    assert np.all(np.diag(D) == 0)
    assert np.all(D[~np.eye(len(D), dtype=bool)] > 0)


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_triangle_inequality_on_the_graph(graphs: dict[str, GeodesicGraph], method: str) -> None:
    D = graphs[method].distances_
    rng = np.random.default_rng(0)
    i, j, k = rng.integers(0, len(D), size=(3, 4000))
    lhs, rhs = D[i, k], D[i, j] + D[j, k]
    ok = np.isfinite(rhs)
    assert ok.any()
    assert np.all(lhs[ok] <= rhs[ok] * (1 + 1e-12) + 1e-12)


def test_paper_graph_is_reproducible_by_seed(walk: tuple[np.ndarray, np.ndarray]) -> None:
    X, _ = walk
    a = build_graph(X, method="paper", rng=11)
    b = build_graph(X, method="paper", rng=11)
    c = build_graph(X, method="paper", rng=12)
    assert np.array_equal(a.edges, b.edges) and np.array_equal(a.weights, b.weights)
    assert not np.array_equal(a.edges, c.edges)


def test_walk_graph_is_deterministic(walk: tuple[np.ndarray, np.ndarray]) -> None:
    X, _ = walk
    a, b = build_graph(X, step=STEP), build_graph(X, step=STEP)
    assert np.array_equal(a.edges, b.edges) and np.array_equal(a.weights, b.weights)


def test_walk_metric_tracks_ground_distance_better_than_euclidean(walk: tuple[np.ndarray, np.ndarray]) -> None:
    from scipy.stats import spearmanr

    X, P = walk
    D = build_graph(X, step=STEP).distances_
    iu = np.triu_indices(len(X), 1)
    ground = np.linalg.norm(P[:, None] - P[None], axis=2)[iu]
    euclid = np.linalg.norm(wrapped_residual(X[:, None], X[None]), axis=2)[iu]
    rho_walk = spearmanr(D[iu], ground).statistic
    rho_euclid = spearmanr(euclid, ground).statistic
    assert rho_walk > 0.9
    assert rho_walk > rho_euclid + 0.1


def test_positions_set_the_scale_only(walk: tuple[np.ndarray, np.ndarray]) -> None:
    X, P = walk
    unlabelled = build_graph(X)
    labelled = build_graph(X, positions=np.where(np.arange(len(X))[:, None] % 10 == 0, P, np.nan))
    assert unlabelled.unit == "steps" and labelled.unit == "m"
    assert np.array_equal(unlabelled.edges, labelled.edges)
    ratio = labelled.weights / unlabelled.weights
    assert np.allclose(ratio, ratio[0])
    # step-known metres and label-fitted metres agree on the scale
    by_step = build_graph(X, step=STEP)
    assert by_step.unit == "m"
    assert 0.7 < ratio[0] / (by_step.weights[0] / unlabelled.weights[0]) < 1.4


def test_vertex_queries_reproduce_graph_distances(graphs: dict[str, GeodesicGraph]) -> None:
    g = graphs["walk"]
    D = g.distances_
    far = np.argwhere(5 * np.median(g.weights) < D)[:20]
    for i, j in far:
        path = g.distance(g.vertices[i], g.vertices[j])
        assert path.distance == pytest.approx(D[i, j])
        assert path.vertex_ids[0] == i and path.vertex_ids[-1] == j
        assert path.unit == "m"


def test_query_distance_is_symmetric_and_zero_on_itself(
    graphs: dict[str, GeodesicGraph], walk: tuple[np.ndarray, np.ndarray]
) -> None:
    g = graphs["walk"]
    rng = np.random.default_rng(1)
    world = paper_world()
    for _ in range(10):
        a, b = world.bearings(rng.uniform((0, 0), (3, 5), size=(2, 2)))
        assert g.distance(a, b).distance == pytest.approx(g.distance(b, a).distance)
        assert g.distance(a, a).distance == 0.0


def test_attach_rule_nearest_vertices_under_their_metric(graphs: dict[str, GeodesicGraph]) -> None:
    g = graphs["walk"]
    x = paper_world().bearings(np.array((1.3, 2.2)))
    ids, lengths = g.attach(x)
    assert len(ids) == g.n_attach and np.all(np.diff(lengths) >= 0)
    r = wrapped_residual(x[None], g.vertices)
    own = np.einsum("ni,nij,nj->n", r, g.metrics, r)  # each vertex's own metric
    m_x = g.metrics[np.argmin(own)]  # the query borrows its nearest vertex's metric
    edge_rule = np.sqrt(0.5 * (own + np.einsum("ni,ij,nj->n", r, m_x, r)))
    assert np.allclose(lengths, np.sort(edge_rule)[: g.n_attach])
    assert np.allclose(lengths, edge_rule[ids])
    # a vertex's own bearings attach to it at length zero, and to its graph neighbours at their edge lengths
    ids, lengths = g.attach(g.vertices[17])
    assert ids[0] == 17 and lengths[0] == 0.0
    edge_len = {tuple(e): w for e, w in zip(g.edges.tolist(), g.weights, strict=True)}
    keys = [(min(17, int(v)), max(17, int(v))) for v in ids[1:]]
    matched = [(d, edge_len[key]) for d, key in zip(lengths[1:], keys, strict=True) if key in edge_len]
    assert matched
    assert all(d == pytest.approx(w) for d, w in matched)


def test_query_path_runs_along_edges_between_attach_vertices(graphs: dict[str, GeodesicGraph]) -> None:
    g = graphs["walk"]
    world = paper_world()
    a, b = world.bearings(np.array(((0.4, 0.5), (2.6, 4.5))))
    path = g.distance(a, b)
    ia, da = g.attach(a)
    ib, db = g.attach(b)
    assert path.vertex_ids[0] in ia and path.vertex_ids[-1] in ib
    edge_len = {tuple(e): w for e, w in zip(g.edges.tolist(), g.weights, strict=True)}
    hops = [edge_len[(min(u, v), max(u, v))] for u, v in zip(path.vertex_ids, path.vertex_ids[1:], strict=False)]
    ends = da[list(ia).index(path.vertex_ids[0])] + db[list(ib).index(path.vertex_ids[-1])]
    assert path.distance == pytest.approx(sum(hops) + ends)
    assert path.bearings.shape == (len(path.vertex_ids), 4)
    assert path.positions.shape == (len(path.vertex_ids), 2) and np.all(np.isfinite(path.positions))
    # ground sanity: the corners are about 4.5 m apart
    assert 3.0 < path.distance < 6.5


def test_close_vectors_take_the_direct_hop(graphs: dict[str, GeodesicGraph]) -> None:
    g = graphs["walk"]
    world = paper_world()
    a, b = world.bearings(np.array(((1.5, 2.5), (1.52, 2.5))))
    path = g.distance(a, b)
    assert path.vertex_ids == [] and path.bearings.shape == (0, 4)
    assert 0.0 < path.distance < 0.1


def test_unknown_positions_come_back_nan(walk: tuple[np.ndarray, np.ndarray]) -> None:
    X, _ = walk
    g = build_graph(X, step=STEP)
    path = g.distance(g.vertices[0], g.vertices[-1])
    assert path.positions.shape[0] == len(path.vertex_ids) > 0 and np.all(np.isnan(path.positions))


@pytest.mark.parametrize("method", METHOD_NAMES)
def test_arrays_round_trip_through_npz(graphs: dict[str, GeodesicGraph], method: str, tmp_path: Path) -> None:
    g = graphs[method]
    arrays: dict[str, Any] = g.to_arrays()
    assert all(np.asarray(v).dtype.kind in "if" for v in arrays.values())
    np.savez(tmp_path / "g.npz", **arrays)
    with np.load(tmp_path / "g.npz", allow_pickle=False) as f:
        back = GeodesicGraph.from_arrays(dict(f))
    assert back.method == g.method and back.unit == g.unit and back.n_vertices == g.n_vertices
    assert np.array_equal(back.distances_, g.distances_)
    a, b = g.vertices[3], g.vertices[200]
    assert back.distance(a, b).distance == g.distance(a, b).distance


def test_segments_keep_walks_apart(walk: tuple[np.ndarray, np.ndarray]) -> None:
    X, _ = walk
    seg = np.repeat([0, 1], len(X) // 2)
    g = build_graph(X, segments=seg, step=STEP)
    assert g.n_components == 1
    assert g.info["smooth"] > 0


def test_bad_inputs_name_their_field(graphs: dict[str, GeodesicGraph], walk: tuple[np.ndarray, np.ndarray]) -> None:
    g = graphs["walk"]
    X, _ = walk
    with pytest.raises(InvalidInputError) as e:
        g.distance(np.zeros(3), g.vertices[0])
    assert e.value.field == "a"
    with pytest.raises(InvalidInputError) as e:
        g.distance(g.vertices[0], np.array([0.1, np.nan, 0.2, 0.3]))
    assert e.value.field == "b"
    with pytest.raises(InvalidInputError) as e:
        build_graph(X, method="isomap")
    assert e.value.field == "method" and "walk" in str(e.value)
    with pytest.raises(InvalidInputError) as e:
        build_graph(X, method="knn", no_such_option=1)
    assert e.value.field == "options"
    with pytest.raises(InvalidInputError) as e:
        build_graph(X, segments=np.zeros(3, dtype=int))
    assert e.value.field == "segments"
    with pytest.raises(InvalidInputError) as e:
        build_graph(np.where(np.arange(len(X))[:, None] == 5, np.nan, X))
    assert e.value.field == "X"

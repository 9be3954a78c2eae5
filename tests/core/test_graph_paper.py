"""The paper's G_theta and annealed H: cycle enumeration, the no-op add rule, annealing on lattices."""

from __future__ import annotations

import numpy as np

from service.core.graph import build_graph
from service.core.graph_eval import simulate_walk
from service.core.graph_paper import (
    anneal,
    auto_theta,
    cycle_edges_to_add,
    degree_energy,
    four_cycles,
    theta_graph,
)
from service.core.graph_parts import unique_edges
from service.core.world import paper_world


def torus_lattice(side: int) -> tuple[int, np.ndarray]:
    """A side x side periodic lattice: every vertex has degree 4 and every face is a 4-cycle."""
    idx = np.arange(side * side).reshape(side, side)
    right = np.column_stack((idx.ravel(), np.roll(idx, -1, axis=1).ravel()))
    up = np.column_stack((idx.ravel(), np.roll(idx, -1, axis=0).ravel()))
    pairs = np.vstack((right, up))
    edges, _ = unique_edges(pairs[:, 0], pairs[:, 1], np.ones(len(pairs)))
    return side * side, edges


def test_four_cycles_of_small_graphs() -> None:
    rng = np.random.default_rng(0)
    square = np.array([[0, 1], [1, 2], [2, 3], [0, 3]])
    assert len(four_cycles(4, square, 100, rng)) == 1
    k4 = np.array([[i, j] for i in range(4) for j in range(i + 1, 4)])
    cycles = four_cycles(4, k4, 100, rng)
    assert len(cycles) == 3
    assert len({tuple(sorted(c)) for c in cycles.tolist()}) == 3
    n, torus = torus_lattice(5)
    assert len(four_cycles(n, torus, 10_000, rng)) == 25  # one per face
    assert len(four_cycles(n, torus, 7, rng)) == 7  # capped by random sampling


def test_adding_a_cycle_already_in_h_changes_nothing() -> None:
    cycle = np.array([0, 1, 2, 3])
    cover = np.array([1, 2, 1, 1, 0])
    assert len(cycle_edges_to_add(cover, cycle)) == 0
    cover[2] = 0
    assert cycle_edges_to_add(cover, cycle).tolist() == [2]


def test_annealing_finds_the_grid_on_a_torus() -> None:
    n, edges = torus_lattice(6)
    rng = np.random.default_rng(1)
    cycles = four_cycles(n, edges, 10_000, rng)
    selected, in_h = anneal(n, edges, cycles, rng, sweeps=200)
    deg = np.bincount(edges[in_h].ravel(), minlength=n)
    assert degree_energy(deg) == 0
    assert np.all(deg == 4)
    # H is exactly the union of the selected cycles' edges
    covered = np.zeros(len(edges), dtype=bool)
    covered[cycles[selected].ravel()] = True
    assert np.array_equal(covered, in_h)


def test_redundant_cycles_do_not_fill_h() -> None:
    # K6 has degree 5 everywhere; its best H is the octahedron (degree 4, 12 of 15 edges), a union of 4-cycles.
    # Were covered cycles selectable for free, they would pile up and pin every edge of K6 in H.
    k6 = np.array([[i, j] for i in range(6) for j in range(i + 1, 6)])
    rng = np.random.default_rng(2)
    cycles = four_cycles(6, k6, 1000, rng)
    selected, in_h = anneal(6, k6, cycles, rng, sweeps=300, t_start=1.0)
    deg = np.bincount(k6[in_h].ravel(), minlength=6)
    assert degree_energy(deg) == 0
    assert in_h.sum() == 12
    covered = np.zeros(len(k6), dtype=bool)
    covered[cycles[selected].ravel()] = True
    assert np.array_equal(covered, in_h)


def test_h_is_a_subgraph_of_g_theta_and_fragments_on_a_random_walk() -> None:
    X, _ = simulate_walk(paper_world(), 300, 0.2, 1.0, seed=5)
    theta = auto_theta(X)
    g_edges, _ = theta_graph(X, theta)
    graph = build_graph(X, method="paper", rng=0)
    assert graph.info["theta"] == theta
    g_set = {tuple(e) for e in g_edges.tolist()}
    assert all(tuple(e) in g_set for e in graph.edges.tolist())
    assert graph.n_components > 1  # what the README reports: H breaks apart


def test_annealing_on_walk_data_selects_few_redundant_cycles() -> None:
    # A grid-like H has about one face per two edges.  Letting covered cycles be "added" for free selects
    # ~1000 cycles here, H swells to ~680 edges and the degree energy to ~2400; the no-op rule gives ~155
    # cycles over ~500 edges and an energy under 1000.
    X, _ = simulate_walk(paper_world(), 300, 0.2, 1.0, seed=5)
    edges, _ = theta_graph(X, auto_theta(X))
    rng = np.random.default_rng(0)
    cycles = four_cycles(len(X), edges, 10**6, rng)
    selected, in_h = anneal(len(X), edges, cycles, rng)
    assert selected.sum() <= in_h.sum() / 2
    energy = degree_energy(np.bincount(edges[in_h].ravel(), minlength=len(X)))
    assert energy < degree_energy(np.zeros(len(X), dtype=np.int64)) / 3

"""Benchmark: walk-metric geodesic graph build and query latency, each against a baseline in the same run.

(1) Build time for N = 2000 (paper preset, 0.1 m steps, 2 degrees noise):
``build_graph(method="walk")`` plus its all-pairs distances, against the
Isomap-style kNN geodesic (``method="knn"``, same work: graph + all pairs).
Target: under 5 s absolute; the ratio says what the local metrics cost.

(2) Distance query for two *new* bearing vectors (attach both, best route,
path): ``GeodesicGraph.distance`` against the brute-force query that adds the
two vectors as extra vertices and runs Dijkstra from one of them.  Target:
under 5 ms absolute.

Also prints the noise-to-signal choice of the smoothing width on the paper
preset (the fit behind ``graph_walk.auto_smoothing``): the best fixed width
per step length by Spearman, next to the automatic one.

Run with ``.venv/bin/python -m bench.graph`` from the repository root (``--quick`` skips the
smoothing sweep); ``python bench/graph.py`` would put ``bench/`` first on the path, where
``bench/service.py`` shadows the ``service`` package.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
from scipy.sparse import coo_matrix, vstack
from scipy.sparse.csgraph import dijkstra
from scipy.stats import spearmanr

from service.core.angles import wrapped_residual
from service.core.graph import GeodesicGraph, build_graph
from service.core.graph_eval import random_pairs, simulate_walk
from service.core.world import paper_world

BUILD_TARGET_S = 5.0
QUERY_TARGET_S = 0.005


def best_of(fn: Callable[[], object], repeat: int) -> float:
    """Best seconds of one call over ``repeat`` calls (least disturbed by other load)."""
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def build_and_all_pairs(X: np.ndarray, method: str) -> GeodesicGraph:
    """A graph with its all-pairs distances computed (what the SOM needs)."""
    graph = build_graph(X, method=method, step=0.1)
    _ = graph.distances_
    return graph


def brute_force_distance(graph: GeodesicGraph, a: np.ndarray, b: np.ndarray) -> float:
    """Baseline query: add ``a`` and ``b`` as vertices joined by the attach rule, then Dijkstra from ``a``."""
    n = graph.n_vertices
    ia, da = graph.attach(a)
    ib, db = graph.attach(b)
    rows = np.r_[np.zeros(len(ia), dtype=np.int64), np.ones(len(ib), dtype=np.int64)]  # rows n, n + 1 below
    cols = np.r_[ia, ib]
    w = np.r_[da, db]
    extra = coo_matrix((np.maximum(w, 1e-12), (rows, cols)), shape=(2, n + 2))
    base = coo_matrix(graph.adjacency_)
    full = vstack((coo_matrix((base.data, (base.row, base.col)), shape=(n, n + 2)), extra)).tocsr()
    d = dijkstra(full, directed=False, indices=n)
    return float(d[n + 1])


def smoothing_sweep() -> None:
    """Spearman of the walk metric for fixed smoothing widths vs the automatic choice, per step length."""
    world = paper_world()
    print("\nsmoothing width (steps) vs Spearman, N=2000, 2 deg noise, seed 0:")
    for step in (0.05, 0.1, 0.3, 0.5):
        X, P = simulate_walk(world, 2000, step, 2.0, seed=0)
        i, j = random_pairs(len(X), 4000, np.random.default_rng(1))
        g = np.linalg.norm(P[i] - P[j], axis=1)
        row = []
        for width in (0.7, 1.0, 1.5, 2.0, 3.0, 4.0):
            D = build_graph(X, smooth=width).distances_
            row.append(f"{width:g}:{spearmanr(D[i, j], g).statistic:.3f}")
        auto = build_graph(X)
        rho = spearmanr(auto.distances_[i, j], g).statistic
        print(f"  step {step:<4} {' '.join(row)}   auto {auto.info['smooth']:.2f}:{rho:.3f}")


def main() -> int:
    """Run the benchmarks and print ratios; exit 1 if an absolute target is missed."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--quick", action="store_true", help="skip the smoothing sweep")
    args = parser.parse_args()

    X, _ = simulate_walk(paper_world(), 2000, 0.1, 2.0, seed=0)
    build_and_all_pairs(X[:300], "walk")  # warm imports and caches
    t_walk = best_of(lambda: build_and_all_pairs(X, "walk"), 3)
    t_knn = best_of(lambda: build_and_all_pairs(X, "knn"), 3)
    print("build, N=2000 (graph + all-pairs distances), best of 3:")
    print(f"  walk metric {t_walk:.3f} s   kNN geodesic {t_knn:.3f} s   walk/kNN = {t_walk / t_knn:.2f}x")
    print(f"  target: walk under {BUILD_TARGET_S:.0f} s -> {'met' if t_walk < BUILD_TARGET_S else 'MISSED'}")

    graph = build_and_all_pairs(X, "walk")
    world = paper_world()
    rng = np.random.default_rng(5)
    queries = world.bearings(rng.uniform((0, 0), (world.width, world.height), size=(200, 2)))
    queries = queries + rng.normal(0, np.deg2rad(2.0), queries.shape)
    pairs = [(queries[k], queries[k + 1]) for k in range(0, len(queries), 2)]
    for a, b in pairs[:5]:  # same answers, so the baseline is a fair one
        assert abs(graph.distance(a, b).distance - brute_force_distance(graph, a, b)) < 1e-9 or (
            float(np.linalg.norm(wrapped_residual(a, b))) < 0.05
        )

    def run_fast() -> None:
        for a, b in pairs:
            graph.distance(a, b)

    def run_brute() -> None:
        for a, b in pairs:
            brute_force_distance(graph, a, b)

    t_fast = best_of(run_fast, 3) / len(pairs)
    t_brute = best_of(run_brute, 3) / len(pairs)
    print(f"\nquery, two new vectors (distance + path), mean of {len(pairs)}, best of 3 rounds:")
    print(f"  GeodesicGraph.distance {t_fast * 1e3:.3f} ms   brute-force Dijkstra {t_brute * 1e3:.3f} ms")
    print(f"  speed-up {t_brute / t_fast:.1f}x")
    print(f"  target: under {QUERY_TARGET_S * 1e3:.0f} ms -> {'met' if t_fast < QUERY_TARGET_S else 'MISSED'}")

    if not args.quick:
        smoothing_sweep()
    return 0 if (t_walk < BUILD_TARGET_S and t_fast < QUERY_TARGET_S) else 1


if __name__ == "__main__":
    raise SystemExit(main())
